//! Transitions in, episodes out: the assembler fed from shared memory and from the gRPC
//! stream, the episodes waiting to be trained on, and what tells the service an actor died.

use super::*;

/// Samples per `poll` call.
pub(super) const POLL_MAX: usize = 1024;
pub(super) const LIVENESS_EVERY: Duration = Duration::from_millis(250);

/// Transitions in, episodes out: the assembler, the episodes waiting to be trained on, and
/// what tells a dead actor (the cleaner's reports, and the node listing).
pub(super) struct Intake {
    pub(super) prefix: String,
    pub(super) asm: Assembler,
    pub(super) queue: VecDeque<Completed>,
    pub(super) done_buf: Vec<Completed>,
    pub(super) gone_buf: Vec<Discarded>,
    pub(super) firsts: Vec<u64>,
    pub(super) dead_rx: std::sync::mpsc::Receiver<String>,
    pub(super) dead_actors: u64,
    pub(super) last_liveness: Instant,
    /// Actors absent from the last node listing (gone if absent from the next too).
    pub(super) missing: HashSet<u32>,
    /// Valid step messages (env steps) received over shared memory.
    pub(super) shm_env_steps: u64,
    /// Open gRPC streams per remote actor id: these actors have no iceoryx2 node, so the
    /// node listing must not take them for dead.
    pub(super) remote_streams: HashMap<u32, u32>,
    /// Actor nodes of this run alive at the last listing.
    pub(super) shm_actors: u64,
    /// Who holds each actor id (with a network transport): the ids this thread holds for
    /// shared-memory actors, and their messages dropped because a stream holds the id.
    pub(super) claims: Option<Arc<Claims>>,
    pub(super) shm_held: HashSet<u32>,
    pub(super) shm_spoken_for: u64,
}

impl Intake {
    /// The intake of a run: an empty assembler, or on `--resume` one that remembers the
    /// episodes handed on before the restart (so their replays are refused).
    pub(super) fn new(
        opts: &Options,
        cfg: &TrainConfig,
        dims: Dims,
        dead_rx: std::sync::mpsc::Receiver<String>,
        claims: Option<Arc<Claims>>,
    ) -> anyhow::Result<Self> {
        let mut asm = Assembler::new(dims.obs_dim, dims.state_dim, cfg.scenario.episode_limit)
            .keeping_logp(cfg.algorithm.kind.is_policy_gradient())
            .open_limits(opts.max_open.0, opts.max_open.1);
        if opts.resume
            && let Some(done) = read_handed_on(&opts.run_dir)?
        {
            tracing::info!(
                actors = done.len(),
                "episodes handed on before the restart: replays of them are refused"
            );
            asm.restore_handed_on(done);
        }
        Ok(Self {
            prefix: opts.shm.prefix.clone(),
            asm,
            queue: VecDeque::new(),
            done_buf: Vec::new(),
            gone_buf: Vec::new(),
            firsts: Vec::new(),
            dead_rx,
            dead_actors: 0,
            last_liveness: Instant::now(),
            missing: HashSet::new(),
            shm_env_steps: 0,
            remote_streams: HashMap::new(),
            shm_actors: 0,
            claims,
            shm_held: HashSet::new(),
            shm_spoken_for: 0,
        })
    }

    /// Discards the open episodes of actors whose node died.
    pub(super) fn reap_dead(&mut self) {
        while let Ok(name) = self.dead_rx.try_recv() {
            if let Some(id) = parse_actor_node_name(&self.prefix, &name) {
                self.dead_actors += 1;
                tracing::warn!(actor = id, node = %name, "actor node died");
                self.asm.actor_gone(id, &mut self.gone_buf);
            }
        }
    }

    /// Any process may be the one that cleans a dead node up (actors run the cleanup too),
    /// so [`Intake::reap_dead`] can miss a death: also look for actors whose node is gone.
    /// Absent twice in a row, 250 ms apart, so one unreadable listing is no death.
    pub(super) fn check_liveness(&mut self) {
        if self.last_liveness.elapsed() < LIVENESS_EVERY
            || (self.asm.open_episodes() == 0 && self.shm_held.is_empty())
        {
            return;
        }
        self.last_liveness = Instant::now();
        let alive: HashSet<u32> = shm::list_nodes()
            .into_iter()
            .filter(|n| n.alive)
            .filter_map(|n| parse_actor_node_name(&self.prefix, &n.name))
            .collect();
        self.shm_actors = alive.len() as u64;
        self.release_gone_shm(&alive);
        for id in self.asm.open_actor_ids() {
            if alive.contains(&id) || self.remote_streams.contains_key(&id) {
                self.missing.remove(&id);
            } else if !self.missing.insert(id) {
                self.missing.remove(&id);
                self.dead_actors += 1;
                tracing::warn!(actor = id, "actor node gone");
                self.asm.actor_gone(id, &mut self.gone_buf);
            }
        }
    }

    /// Frees the ids of shared-memory actors whose node is gone and that have no episode
    /// open, for a network stream to claim.
    pub(super) fn release_gone_shm(&mut self, alive: &HashSet<u32>) {
        let Some(claims) = &self.claims else {
            return;
        };
        let open = self.asm.open_actor_ids();
        self.shm_held.retain(|id| {
            let keep = alive.contains(id) || open.contains(id);
            if !keep {
                claims.release_shm(*id);
            }
            keep
        });
    }

    /// Reads what the actors sent (unless enough episodes wait already); returns the
    /// samples read.
    ///
    /// iceoryx2's receive() serves publishers in a fixed order (the first connection with
    /// data wins), so reading only a little per turn would starve an actor whose connection
    /// comes after others that never run dry. So it reads up to what all connections can
    /// hold (one buffer of samples per actor); a learner that reads faster than actors write
    /// (any release build) then empties every connection each turn. The budget keeps actors
    /// that write faster than that from burying training.
    pub(super) fn poll(
        &mut self,
        sub: &mut TransitionSubscriber,
        svc: &mut Service,
    ) -> anyhow::Result<usize> {
        if self.queue.len() >= svc.opts.max_queue {
            return Ok(0);
        }
        let lambda = svc.trainer.lambda();
        let now = Instant::now();
        let budget = svc.opts.shm.buffer_size * (self.asm.open_actor_ids().len() + 1);
        let mut received = 0;
        while received < budget {
            let want = POLL_MAX.min(budget - received);
            let (asm, firsts) = (&mut self.asm, &mut self.firsts);
            let (done, gone) = (&mut self.done_buf, &mut self.gone_buf);
            let steps = &mut self.shm_env_steps;
            let (claims, held) = (self.claims.as_deref(), &mut self.shm_held);
            let spoken_for = &mut self.shm_spoken_for;
            let got = sub
                .poll(want, |m: &Transition| {
                    if let Some(c) = claims
                        && !held.contains(&m.actor_id)
                    {
                        if !c.hold_shm(m.actor_id) {
                            *spoken_for += 1;
                            return;
                        }
                        held.insert(m.actor_id);
                    }
                    if m.is_first() {
                        firsts.push(m.policy_version);
                    }
                    *steps += u64::from(!m.is_last());
                    asm.push(m, now, lambda, done, gone)
                })
                .context("receiving transitions")?;
            received += got.samples;
            svc.first_uses(&self.firsts, Instant::now());
            self.firsts.clear();
            if got.samples < want {
                break; // every connection is empty
            }
        }
        let remote_drained = self.poll_remote(svc, budget, now, lambda);
        // Only when every connection was emptied: a message still waiting in shared memory
        // (or in the network transport's queue) must not count as silence.
        if received < budget && remote_drained {
            self.asm
                .expire(now, svc.opts.episode_timeout, &mut self.gone_buf);
        }
        svc.local.episodes_assembled += self.done_buf.len() as u64;
        svc.local.shm_transitions_spoken_for = self.shm_spoken_for;
        self.queue.extend(self.done_buf.drain(..));
        Ok(received)
    }
}

impl Intake {
    /// Takes up to `budget` of what remote actors sent (transition batches and stream
    /// ends) into the assembler; true if their queue was emptied.
    pub(super) fn poll_remote(
        &mut self,
        svc: &mut Service,
        budget: usize,
        now: Instant,
        lambda: f64,
    ) -> bool {
        let Some(remote) = svc.remote.as_mut() else {
            return true;
        };
        for _ in 0..budget {
            let Ok(event) = remote.events.try_recv() else {
                svc.first_uses(&self.firsts, Instant::now());
                self.firsts.clear();
                return true;
            };
            match event {
                RemoteEvent::Opened { actor_id } => {
                    *self.remote_streams.entry(actor_id).or_default() += 1;
                }
                RemoteEvent::Transitions { msgs, .. } => {
                    for m in &msgs {
                        if m.is_first() {
                            self.firsts.push(m.policy_version);
                        }
                        self.asm
                            .push(m, now, lambda, &mut self.done_buf, &mut self.gone_buf);
                    }
                }
                RemoteEvent::Ended {
                    actor_id,
                    open,
                    why,
                } => {
                    tracing::info!(
                        actor = actor_id,
                        open = open.len(),
                        why,
                        "remote actor's stream ended"
                    );
                    if let Some(n) = self.remote_streams.get_mut(&actor_id) {
                        *n -= 1;
                        if *n == 0 {
                            self.remote_streams.remove(&actor_id);
                        }
                    }
                    if !open.is_empty() {
                        self.dead_actors += 1;
                    }
                    for episode in open {
                        self.asm.episode_gone(actor_id, episode, &mut self.gone_buf);
                    }
                }
            }
        }
        svc.first_uses(&self.firsts, Instant::now());
        self.firsts.clear();
        false
    }
}
