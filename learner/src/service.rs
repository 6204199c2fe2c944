//! The learner service: transitions in over iceoryx2, episodes assembled and trained on
//! (one update per completed episode, shaped at sample time with the newest λ), weights out
//! on the policy service, and the run folder written exactly as `run_in_process` writes it
//! (TensorBoard files included, with the coordinator's λ at each version it publishes).
//!
//! Everything that touches the iceoryx2 ports runs on the one training thread (the ports
//! are not `Send`); the λ watch, the metrics endpoint and the dead-node cleanup have threads
//! of their own and talk to it through shared state and a channel.

pub mod assemble;
pub mod coord;
pub mod metrics;

use std::collections::{HashMap, HashSet, VecDeque};
use std::io::Write as _;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use fairgne_config::TrainConfig;
use fairgne_core::dual::{ConstraintAccumulator, DualController, DualState};
use fairgne_core::shutdown::Shutdown;
use fairgne_learner::checkpoint::write_atomic;
use fairgne_learner::run::{MissingCheckpoint, RunFolder, open_trainer};
use fairgne_learner::trainer::{EvalMetrics, Trainer};
use fairgne_transport::claims::Claims;
use fairgne_transport::grpc::{self, RemoteEvent, RemoteIntake};
use fairgne_transport::shm::{
    self, PolicyPublisher, ShmConfig, TransitionSubscriber, parse_actor_node_name,
};
use fairgne_transport::wire::{ACT_EPSILON_GREEDY, ACT_SAMPLE, Dims, PolicyHeader, Transition};

use assemble::{Assembler, Completed, Discarded};
pub use assemble::{DEFAULT_MAX_OPEN, DEFAULT_MAX_OPEN_PER_ACTOR};
use coord::{Endpoint, LambdaView, Reporter, WatchShared};
use metrics::Stats;

/// The node name of the learner.
pub const NODE_NAME: &str = "fairgne-learner";
/// Holds the number of times a learner started on this run folder (policy version epochs).
pub const EPOCH_FILE: &str = "learner.epoch";
/// Policy versions are `epoch · POLICY_EPOCH + seq`, so they only grow across restarts.
pub const POLICY_EPOCH: u64 = 1_000_000_000;

/// The coordinator's actor id for transition actor id `n` (how actors report themselves).
pub fn coordinator_actor_id(n: u32) -> String {
    format!("actor-{n}")
}

#[derive(Debug, Clone)]
pub struct Options {
    /// The config to start a fresh run with (ignored with `resume`: the run folder's is used).
    pub config: Option<TrainConfig>,
    pub run_dir: PathBuf,
    pub resume: bool,
    pub coordinator: Option<Endpoint>,
    pub shm: ShmConfig,
    pub lockstep: bool,
    pub metrics_addr: Option<SocketAddr>,
    pub metrics_addr_file: Option<PathBuf>,
    /// A partial episode with no message for this long is discarded.
    pub episode_timeout: Duration,
    /// Complete episodes buffered ahead of training before the learner stops reading the
    /// stream (and actors block on backpressure).
    pub max_queue: usize,
    /// Open-episode limits: per actor id, in total.
    pub max_open: (usize, usize),
    /// One JSON line per episode outcome (trained / discarded), for audits and tests.
    pub episode_log: Option<PathBuf>,
    /// Also serve the network transport (`transport::grpc`) here, for remote actors.
    pub grpc_addr: Option<SocketAddr>,
    pub grpc_addr_file: Option<PathBuf>,
    /// TLS and bearer token of the network transport.
    pub grpc_security: grpc::ServerSecurity,
    /// Its connection and stream limits.
    pub grpc_limits: grpc::ServerLimits,
}

/// How the service ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Reached t_max and wrote the final evaluation and checkpoint.
    Finished,
    /// A shutdown request; a checkpoint was written.
    Interrupted,
}

/// The trainer of the run folder (`run::open_trainer`, the rule both modes share): a
/// service restarted with `--resume` before its first checkpoint starts the run over.
fn load_trainer(opts: &Options) -> anyhow::Result<(Trainer, bool)> {
    let (trainer, resumed) = open_trainer(
        &opts.run_dir,
        opts.resume,
        opts.config.clone(),
        MissingCheckpoint::StartOver,
    )
    .with_context(|| format!("run folder {}", opts.run_dir.display()))?;
    Ok((trainer, resumed))
}

/// The episodes handed on whole, per actor id (`Assembler::handed_on`), saved with each
/// checkpoint so that exactly-once holds across a restart.
const HANDED_ON: &str = "episodes-handed-on.json";

/// What [`HANDED_ON`] holds in `dir`, if it is there.
fn read_handed_on(dir: &Path) -> anyhow::Result<Option<HashMap<u32, assemble::Done>>> {
    let path = dir.join(HANDED_ON);
    match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map(Some)
            .with_context(|| format!("reading {}", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// Bumps and returns this run folder's learner epoch.
fn next_epoch(dir: &Path) -> anyhow::Result<u64> {
    let path = dir.join(EPOCH_FILE);
    let prev = match std::fs::read_to_string(&path) {
        Ok(s) => s
            .trim()
            .parse::<u64>()
            .with_context(|| format!("{} does not hold a number", path.display()))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let epoch = prev + 1;
    write_atomic(&path, format!("{epoch}\n").as_bytes())?;
    Ok(epoch)
}

/// Sets the trainer's multiplier to the coordinator's (the shaping and the metrics read it).
fn apply_lambda(t: &mut Trainer, v: LambdaView) {
    let cur = t.dual.state();
    if cur.version == v.version && cur.lambda == v.lambda && cur.tau == v.tau {
        return;
    }
    let state = DualState {
        lambda: v.lambda,
        version: v.version,
        tau: v.tau,
        pending_tau: None,
        pending: Vec::new(),
        // The controller's integrator lives in the coordinator; keep the field in range.
        integral: v.lambda.min(t.cfg.dual.lambda_max),
        ema_error: None,
        updates: v.updates,
        // The warm-up is counted by the coordinator too; the learner only shapes.
        warmup_seen: cur.warmup_seen,
    };
    match DualController::from_state(t.cfg.dual.clone(), state) {
        Ok(d) => t.dual = d,
        Err(e) => {
            tracing::warn!(error = %e, lambda = v.lambda, "coordinator lambda does not fit this run's dual config; kept the old one")
        }
    }
}

struct Service {
    opts: Options,
    trainer: Trainer,
    stats: metrics::Shared,
    stop: Shutdown,
    epoch: u64,
    seq: u64,
    folder: RunFolder,
    /// The newest coordinator version written to TensorBoard.
    tb_lambda_version: Option<u64>,
    episode_log: Option<std::fs::File>,
    watch: Option<Arc<WatchShared>>,
    reporter: Option<Reporter>,
    local: Stats,
    /// The evaluation at t_max is written: the run is complete. (`Trainer::done` alone is
    /// already true before it when t_max is not a multiple of `eval_every`.)
    final_evaluated: bool,
    /// Recent publications, newest last: for the publish → first use latency, and for a
    /// policy-gradient learner's staleness bound (how many updates old an episode's weights
    /// are).
    published: VecDeque<Publication>,
    /// Versions whose first use was measured already.
    used: HashSet<u64>,
    /// The network transport's end, when the learner serves remote actors.
    remote: Option<RemoteIntake>,
    /// Recent publish → first-use latencies, seconds.
    use_latency: VecDeque<f64>,
}

/// How many publications and latencies the first-use measurement keeps.
const USE_WINDOW: usize = 1024;

#[derive(Debug, Clone, Copy)]
struct Publication {
    version: u64,
    at: Instant,
    /// The trainer's update count the weights are the result of.
    updates: u64,
}

impl Service {
    fn policy_version(&self) -> u64 {
        self.epoch * POLICY_EPOCH + self.seq
    }

    fn publish(&mut self, publisher: &PolicyPublisher) -> anyhow::Result<()> {
        // Never weights an actor would refuse (the update guard keeps them finite; this is
        // the last line): the actors keep the last good ones.
        if !self.trainer.agent_params().iter().all(|x| x.is_finite()) {
            self.local.publications_refused += 1;
            tracing::error!("non-finite policy weights: not published");
            return Ok(());
        }
        let t0 = Instant::now();
        self.seq += 1;
        let q = &self.trainer.cfg.qmix;
        let action_rule = if self.trainer.cfg.algorithm.kind.is_policy_gradient() {
            ACT_SAMPLE
        } else {
            ACT_EPSILON_GREEDY
        };
        let header = PolicyHeader::for_agent(
            self.trainer.agent_layout(),
            self.policy_version(),
            self.trainer.progress.t_env,
            (q.epsilon_start, q.epsilon_finish, q.epsilon_anneal_time),
            action_rule,
        );
        let reached = publisher
            .publish(&header, self.trainer.agent_params())
            .context("publishing the policy")?;
        if let Some(r) = &self.remote {
            r.publish(&header, self.trainer.agent_params());
        }
        self.local.policy_subscribers = reached as u64;
        if self.published.len() >= USE_WINDOW {
            self.published.pop_front();
        }
        self.published.push_back(Publication {
            version: self.policy_version(),
            at: Instant::now(),
            updates: self.trainer.updates(),
        });
        self.local.policy_version = self.policy_version();
        self.local.policy_publications += 1;
        self.local.secs_publish += t0.elapsed().as_secs_f64();
        Ok(())
    }

    fn log_episode(&mut self, line: serde_json::Value) {
        if let Some(f) = self.episode_log.as_mut()
            && let Err(e) = writeln!(f, "{line}")
        {
            tracing::warn!(error = %e, "episode log write failed");
        }
    }

    fn discarded(&mut self, d: &[Discarded]) {
        for x in d {
            self.local.discarded[x.reason as usize] += 1;
            tracing::info!(
                actor = x.actor_id,
                episode = x.episode_id,
                reason = x.reason.name(),
                messages = x.messages,
                "episode discarded"
            );
            self.log_episode(serde_json::json!({
                "outcome": "discarded", "actor": x.actor_id, "episode": x.episode_id,
                "reason": x.reason.name(), "messages": x.messages,
            }));
        }
    }

    fn write_metrics(&mut self, m: &EvalMetrics) -> anyhow::Result<()> {
        self.folder.write_eval(m)?;
        let l = &mut self.local;
        l.evals += 1;
        l.eval_success = m.success;
        l.eval_jfi = m.jfi;
        l.eval_constraint_sat = m.constraint_sat;
        l.eval_kkt_sat = m.kkt_sat;
        l.eval_return = m.ret;
        tracing::info!(
            env_steps = m.env_steps,
            episodes = m.episodes,
            updates = m.updates,
            success = m.success,
            jfi = m.jfi,
            lambda = m.lambda,
            constraint_sat = m.constraint_sat,
            kkt_sat = m.kkt_sat,
            "evaluation"
        );
        Ok(())
    }

    /// λ at each coordinator version not written yet (a reconnect resends the current one).
    fn lambda_to_tensorboard(&mut self, views: &[LambdaView]) -> anyhow::Result<()> {
        let mut wrote = false;
        for v in views {
            if self.tb_lambda_version.is_some_and(|last| v.version <= last) {
                continue;
            }
            self.tb_lambda_version = Some(v.version);
            self.folder.lambda_update(v.version, v.lambda)?;
            wrote = true;
        }
        if wrote {
            self.folder.flush_tensorboard()?;
        }
        Ok(())
    }

    /// The checkpoint, and first the episodes handed on (`HANDED_ON`): written before, so
    /// after a crash between the two every episode the checkpoint trained on is refused as
    /// a replay (at most once; an episode handed on after the checkpoint is lost, as the
    /// model that trained on it is).
    fn checkpoint(&mut self, asm: &Assembler) -> anyhow::Result<()> {
        let t0 = Instant::now();
        let done =
            serde_json::to_vec(asm.handed_on()).context("serialising the episodes handed on")?;
        write_atomic(&self.opts.run_dir.join(HANDED_ON), &done)?;
        self.folder.checkpoint(&self.trainer)?;
        self.local.secs_checkpoint += t0.elapsed().as_secs_f64();
        tracing::info!(
            t_env = self.trainer.progress.t_env,
            updates = self.trainer.updates(),
            "checkpoint written"
        );
        Ok(())
    }

    /// Evaluates (and checkpoints when due) if an evaluation is due.
    fn maybe_evaluate(&mut self, asm: &Assembler) -> anyhow::Result<bool> {
        if self.final_evaluated || !self.trainer.eval_due() {
            return Ok(false);
        }
        let t0 = Instant::now();
        let m = self.trainer.evaluate_now();
        self.local.secs_eval += t0.elapsed().as_secs_f64();
        self.write_metrics(&m)?;
        self.final_evaluated = self.trainer.progress.t_env >= self.trainer.cfg.run.t_max;
        if self.trainer.checkpoint_due() {
            self.checkpoint(asm)?;
        }
        Ok(true)
    }

    fn sync_stats(&mut self, sub: &TransitionSubscriber, asm: &Assembler, queued: usize) {
        let t = &self.trainer;
        let l = &mut self.local;
        l.t_env = t.progress.t_env;
        l.t_max = t.cfg.run.t_max;
        l.episodes = t.progress.episodes;
        l.updates = t.updates();
        l.updates_skipped = t.progress.updates_skipped;
        l.lambda = t.lambda();
        l.lambda_version = t.dual.version();
        l.tau = t.dual.tau();
        let s = sub.stats();
        l.transitions_received = s.received;
        l.transition_samples = s.samples;
        l.transitions_valid = s.valid;
        l.transitions_invalid = s.invalid;
        l.handshakes_accepted = s.handshakes_accepted;
        l.handshakes_refused = s.handshakes_refused;
        l.orphan_messages = asm.orphan_messages;
        if let Some(r) = &self.remote {
            let load = |x: &std::sync::atomic::AtomicU64| x.load(Ordering::Relaxed);
            let g = &r.stats;
            l.grpc_streams_open = load(&g.streams_open);
            l.grpc_streams_total = load(&g.streams_total);
            l.grpc_streams_refused = load(&g.streams_refused);
            l.grpc_unauthenticated = load(&g.unauthenticated);
            l.grpc_transitions_valid = load(&g.transitions_valid);
            l.grpc_transitions_invalid = load(&g.transitions_invalid);
            l.grpc_env_steps = load(&g.env_steps);
            l.grpc_watchers = load(&g.watchers);
            l.grpc_streams_claim_refused = load(&g.streams_claim_refused);
            l.grpc_streams_superseded = load(&g.streams_superseded);
            l.grpc_transitions_lost_in_flight = load(&g.transitions_lost_in_flight);
            l.grpc_messages_oversized = load(&g.messages_oversized);
            l.grpc_connections = g.connections.outcomes();
            l.grpc_connections_open = load(&g.connections.open);
        }
        l.open_episodes = asm.open_episodes() as u64;
        l.queued_episodes = queued as u64;
        l.wall_s = t.wall_s();
        if let Some(w) = &self.watch {
            l.coordinator_connected = w.connected.load(Ordering::Relaxed);
            l.coordinator_reconnects = w.reconnects.load(Ordering::Relaxed);
        }
        if let Some(r) = &self.reporter {
            l.coordinator_reconnects = r.reconnects;
        }
        if !self.use_latency.is_empty() {
            let mut xs: Vec<f64> = self.use_latency.iter().copied().collect();
            xs.sort_by(f64::total_cmp);
            let q = |p: f64| xs[((xs.len() - 1) as f64 * p).round() as usize];
            l.policy_use_p50 = q(0.5);
            l.policy_use_p99 = q(0.99);
        }
        *self.stats.lock().unwrap_or_else(|e| e.into_inner()) = l.clone();
    }

    /// The first episode played with each version: how long after its publication the
    /// learner saw that episode's first message. An upper bound on publish → actor use (it
    /// adds the time the message waited while the learner trained).
    fn first_uses(&mut self, versions: &[u64], now: Instant) {
        for &v in versions {
            if self.used.len() >= 4 * USE_WINDOW {
                self.used.clear();
            }
            if !self.used.insert(v) {
                continue;
            }
            if let Some(p) = self.published.iter().find(|p| p.version == v) {
                if self.use_latency.len() >= USE_WINDOW {
                    self.use_latency.pop_front();
                }
                self.use_latency
                    .push_back(now.duration_since(p.at).as_secs_f64());
            }
        }
    }

    /// How many updates old the weights published as `version` are; `None` for weights this
    /// learner did not publish lately (an earlier learner's, before a restart, or older
    /// than the publications kept).
    fn update_lag(&self, version: u64) -> Option<u64> {
        let p = self.published.iter().rev().find(|p| p.version == version)?;
        Some(self.trainer.updates().saturating_sub(p.updates))
    }

    /// MAPPO/IPPO's staleness bound: `Err` (the episode is dropped and counted) when the
    /// episode's weights are more than `ppo.max_policy_lag` updates old or unknown; the
    /// lag otherwise. QMIX (off-policy, any age) passes with `None`.
    fn admit(&mut self, c: &Completed) -> Result<Option<u64>, ()> {
        if !self.trainer.cfg.algorithm.kind.is_policy_gradient() {
            return Ok(None);
        }
        let lag = self.update_lag(c.policy_version);
        match lag {
            Some(lag) if lag <= self.trainer.cfg.ppo.max_policy_lag => {
                self.local.update_lag[(lag as usize).min(metrics::UPDATE_LAG_BUCKETS - 1)] += 1;
                Ok(Some(lag))
            }
            _ => {
                self.local.episodes_stale += 1;
                tracing::debug!(
                    actor = c.actor_id,
                    episode = c.episode_id,
                    policy_version = c.policy_version,
                    update_lag = lag,
                    "stale episode dropped"
                );
                self.log_episode(serde_json::json!({
                    "outcome": "stale", "actor": c.actor_id, "episode": c.episode_id,
                    "policy_version": c.policy_version, "update_lag": lag,
                }));
                Err(())
            }
        }
    }

    /// Trains on one complete episode (unless a policy-gradient learner finds it stale).
    fn learn(&mut self, c: Completed) -> anyhow::Result<bool> {
        let Ok(update_lag) = self.admit(&c) else {
            return Ok(false);
        };
        let fair = self.trainer.cfg.shaping.uses_dual();
        if self.opts.lockstep && fair {
            // Shape with exactly the λ after this episode's report, as the in-process loop
            // does after its dual step.
            let t0 = Instant::now();
            let mut acc = ConstraintAccumulator::new(self.trainer.cfg.dual.gamma);
            for (&f, &a) in c.episode.jfi.iter().zip(&c.episode.active) {
                acc.push(f, a);
            }
            let summary = acc.finish(
                coordinator_actor_id(c.actor_id),
                c.episode_id,
                c.played.final_jfi,
                c.played.success,
                c.played.ret,
                c.played.len,
                c.lambda_version,
            );
            let reporter = self
                .reporter
                .as_mut()
                .expect("lockstep fair_gne has a reporter");
            let Some((lambda, version)) = reporter.report(&summary, &self.stop)? else {
                return Ok(false);
            };
            let tau = self.trainer.dual.tau();
            let updates = self.trainer.dual.state().updates;
            let view = LambdaView {
                lambda,
                version,
                tau,
                updates,
            };
            apply_lambda(&mut self.trainer, view);
            self.lambda_to_tensorboard(&[view])?;
            self.local.secs_report += t0.elapsed().as_secs_f64();
        }
        let (actor, episode, len, played_with) =
            (c.actor_id, c.episode_id, c.played.len, c.policy_version);
        let cur = self.policy_version();
        // Lag in publications of this learner; weights of an earlier learner (before a
        // restart) have no common scale and are left out.
        if c.policy_version / POLICY_EPOCH == self.epoch {
            self.local.policy_lag_sum += cur.saturating_sub(c.policy_version);
        }
        self.local.lambda_lag_sum += self.trainer.dual.version().saturating_sub(c.lambda_version);
        let t0 = Instant::now();
        let updated = self
            .trainer
            .learn_from(c.episode, c.played, c.lambda_at_start);
        self.local.secs_update += t0.elapsed().as_secs_f64();
        self.log_episode(serde_json::json!({
            "outcome": "trained", "actor": actor, "episode": episode, "len": len,
            "t_env": self.trainer.progress.t_env, "updates": self.trainer.updates(),
            "policy_version": played_with, "update_lag": update_lag,
        }));
        Ok(updated)
    }
}

/// Samples per `poll` call.
const POLL_MAX: usize = 1024;
const LIVENESS_EVERY: Duration = Duration::from_millis(250);

/// Runs the service until t_max or `stop`.
/// The run folder's files the service appends to.
struct RunFiles {
    epoch: u64,
    folder: RunFolder,
    episode_log: Option<std::fs::File>,
}

fn open_run_files(opts: &Options, trainer: &Trainer, resumed: bool) -> anyhow::Result<RunFiles> {
    let dir = &opts.run_dir;
    let folder = RunFolder::open(dir, trainer, resumed)?;
    let epoch = next_epoch(dir)?;
    let append = |p: &Path| {
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(p)
            .with_context(|| format!("opening {}", p.display()))
    };
    Ok(RunFiles {
        epoch,
        folder,
        episode_log: opts.episode_log.as_deref().map(append).transpose()?,
    })
}

/// The coordinator side: a λ watcher (asynchronous) or, in lockstep, a reporter that
/// returns λ after each episode; neither without λ shaping.
fn coordinator_client(
    opts: &Options,
    fair: bool,
    stop: &Shutdown,
    seed: u64,
) -> anyhow::Result<(Option<Arc<WatchShared>>, Option<Reporter>)> {
    Ok(match (&opts.coordinator, fair, opts.lockstep) {
        (Some(ep), true, false) => {
            let shared = Arc::new(WatchShared::default());
            coord::spawn_watcher(ep.clone(), stop.clone(), shared.clone(), seed)?;
            (Some(shared), None)
        }
        (Some(ep), true, true) => (None, Some(Reporter::new(ep.clone(), seed)?)),
        _ => (None, None),
    })
}

/// Transitions in, episodes out: the assembler, the episodes waiting to be trained on, and
/// what tells a dead actor (the cleaner's reports, and the node listing).
struct Intake {
    prefix: String,
    asm: Assembler,
    queue: VecDeque<Completed>,
    done_buf: Vec<Completed>,
    gone_buf: Vec<Discarded>,
    firsts: Vec<u64>,
    dead_rx: std::sync::mpsc::Receiver<String>,
    dead_actors: u64,
    last_liveness: Instant,
    /// Actors absent from the last node listing (gone if absent from the next too).
    missing: HashSet<u32>,
    /// Valid step messages (env steps) received over shared memory.
    shm_env_steps: u64,
    /// Open gRPC streams per remote actor id: these actors have no iceoryx2 node, so the
    /// node listing must not take them for dead.
    remote_streams: HashMap<u32, u32>,
    /// Actor nodes of this run alive at the last listing.
    shm_actors: u64,
    /// Who holds each actor id (with a network transport): the ids this thread holds for
    /// shared-memory actors, and their messages dropped because a stream holds the id.
    claims: Option<Arc<Claims>>,
    shm_held: HashSet<u32>,
    shm_spoken_for: u64,
}

impl Intake {
    /// The intake of a run: an empty assembler, or on `--resume` one that remembers the
    /// episodes handed on before the restart (so their replays are refused).
    fn new(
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
    fn reap_dead(&mut self) {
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
    fn check_liveness(&mut self) {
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
    fn release_gone_shm(&mut self, alive: &HashSet<u32>) {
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
    fn poll(&mut self, sub: &mut TransitionSubscriber, svc: &mut Service) -> anyhow::Result<usize> {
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
    fn poll_remote(&mut self, svc: &mut Service, budget: usize, now: Instant, lambda: f64) -> bool {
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

impl Service {
    /// The newest λ from the watcher, and every value since the last turn to TensorBoard.
    fn follow_lambda(&mut self) -> anyhow::Result<()> {
        let Some(w) = self.watch.clone() else {
            return Ok(());
        };
        let latest = *w.latest.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(v) = latest {
            apply_lambda(&mut self.trainer, v);
        }
        let seen = std::mem::take(&mut *w.history.lock().unwrap_or_else(|e| e.into_inner()));
        if !seen.is_empty() {
            self.lambda_to_tensorboard(&seen)?;
        }
        Ok(())
    }

    /// Trains on the oldest waiting episode, evaluates when due, publishes new weights.
    /// `None` when a stop request arrived meanwhile.
    fn train_one(
        &mut self,
        c: Completed,
        intake: &mut Intake,
        publisher: &PolicyPublisher,
    ) -> anyhow::Result<Option<()>> {
        let updated = self.learn(c)?;
        if self.stop.is_requested() {
            return Ok(None);
        }
        let evaluated = self.maybe_evaluate(&intake.asm)?;
        // Lockstep: the actor waits for a new version after every episode.
        if updated || self.opts.lockstep || self.final_evaluated {
            self.publish(publisher)?;
        }
        if evaluated {
            intake.asm.touch_all(Instant::now());
        }
        Ok(Some(()))
    }

    /// The last line of a session: on stdout (the launcher and tests read it) and logged.
    fn say_stopped(&self, outcome: Outcome, sub: &TransitionSubscriber) {
        let p = &self.trainer.progress;
        tracing::info!(
            t_env = p.t_env, updates = self.trainer.updates(),
            episodes = p.episodes, outcome = ?outcome, "learner stopped"
        );
        println!(
            "{} t_env {} updates {} episodes {} invalid {} discarded {} transitions {} samples {}",
            if outcome == Outcome::Finished {
                "finished"
            } else {
                "stopped"
            },
            p.t_env,
            self.trainer.updates(),
            p.episodes,
            sub.stats().invalid,
            self.local.discarded.iter().sum::<u64>(),
            sub.stats().received,
            sub.stats().samples
        );
    }
}

/// One turn after another until the final evaluation or a stop request.
fn serve(
    svc: &mut Service,
    intake: &mut Intake,
    sub: &mut TransitionSubscriber,
    publisher: &PolicyPublisher,
) -> anyhow::Result<Outcome> {
    let mut last_sync = Instant::now();
    if svc.maybe_evaluate(&intake.asm)? {
        intake.asm.touch_all(Instant::now());
    }
    loop {
        if svc.final_evaluated {
            return Ok(Outcome::Finished);
        }
        if svc.stop.is_requested() {
            return Ok(Outcome::Interrupted);
        }
        intake.reap_dead();
        intake.check_liveness();
        let t0 = Instant::now();
        let received = intake.poll(sub, svc)?;
        publisher
            .update_connections()
            .context("policy connections")?;
        svc.local.secs_poll += t0.elapsed().as_secs_f64();
        if !intake.gone_buf.is_empty() {
            let gone = std::mem::take(&mut intake.gone_buf);
            svc.discarded(&gone);
        }
        svc.local.dead_actors = intake.dead_actors;
        svc.local.shm_env_steps = intake.shm_env_steps;
        svc.local.shm_actors = intake.shm_actors;
        svc.follow_lambda()?;
        if let Some(c) = intake.queue.pop_front() {
            if svc.train_one(c, intake, publisher)?.is_none() {
                return Ok(Outcome::Interrupted);
            }
        } else if received == 0 {
            let t0 = Instant::now();
            std::thread::sleep(Duration::from_micros(200));
            svc.local.secs_idle += t0.elapsed().as_secs_f64();
        }
        if last_sync.elapsed() >= Duration::from_millis(100) {
            svc.sync_stats(sub, &intake.asm, intake.queue.len());
            last_sync = Instant::now();
        }
    }
}

/// The gRPC transport on `addr`, announced on stdout (and in `--grpc-addr-file`).
fn serve_grpc(
    opts: &Options,
    addr: SocketAddr,
    dims: Dims,
    stop: &Shutdown,
) -> anyhow::Result<RemoteIntake> {
    let security = opts.grpc_security.clone();
    let r = grpc::serve(addr, dims, security, opts.grpc_limits, stop.clone())
        .context("the gRPC transport")?;
    announce(opts.grpc_addr_file.as_deref(), "grpc", r.bound)?;
    Ok(r)
}

/// A bound address: written to `file` (atomically) first, then printed as `WHAT on ADDR`.
fn announce(file: Option<&Path>, what: &str, addr: SocketAddr) -> anyhow::Result<()> {
    if let Some(f) = file {
        write_atomic(f, format!("{addr}\n").as_bytes())?;
    }
    println!("{what} on {addr}");
    Ok(())
}

/// The iceoryx2 cleaner: the names of dead actor nodes it cleans up arrive on the receiver
/// (their episodes in progress are then discarded).
fn watch_dead_nodes(
    opts: &Options,
    stop: &Shutdown,
) -> anyhow::Result<(
    std::sync::mpsc::Receiver<String>,
    std::thread::JoinHandle<()>,
)> {
    let (dead_tx, dead_rx) = std::sync::mpsc::channel::<String>();
    let cleaner = shm::spawn_cleaner(opts.shm.cleanup_interval(), stop.clone(), move |dead| {
        for name in dead.names {
            let _ = dead_tx.send(name);
        }
    })
    .context("spawning the dead-node cleaner")?;
    Ok((dead_rx, cleaner))
}

pub fn run(opts: Options, stop: Shutdown) -> anyhow::Result<Outcome> {
    let (trainer, resumed) = load_trainer(&opts)?;
    let cfg = trainer.cfg.clone();
    let fair = cfg.shaping.uses_dual();
    if fair && opts.coordinator.is_none() {
        bail!(
            "shaping mode fair_gne takes λ from the dual coordinator: pass --coordinator or --coordinator-addr-file"
        );
    }
    let files = open_run_files(&opts, &trainer, resumed)?;

    let dims = Dims::new(cfg.scenario.obs_dim(), cfg.scenario.state_dim())
        .context("the scenario's dims do not fit the wire format")?;
    let node = shm::create_node(NODE_NAME).context("iceoryx2 node")?;
    let mut sub =
        TransitionSubscriber::open(&node, &opts.shm, dims).context("transition service")?;
    let publisher = PolicyPublisher::open(&node, &opts.shm, trainer.agent_params().len())
        .context("policy service")?;
    let (dead_rx, _cleaner) = watch_dead_nodes(&opts, &stop)?;

    let remote = opts
        .grpc_addr
        .map(|addr| serve_grpc(&opts, addr, dims, &stop))
        .transpose()?;
    let stats: metrics::Shared = Default::default();
    if let Some(addr) = opts.metrics_addr {
        let bound = metrics::serve(addr, stats.clone(), stop.clone())?;
        announce(opts.metrics_addr_file.as_deref(), "metrics", bound)?;
    }

    let seed = cfg.run.seed ^ (files.epoch << 32) ^ 0x6c65_6172;
    let (watch, reporter) = coordinator_client(&opts, fair, &stop, seed)?;
    tracing::info!(
        dir = %opts.run_dir.display(), shaping = cfg.shaping.name(), lockstep = opts.lockstep,
        t_env = trainer.progress.t_env, t_max = cfg.run.t_max, epoch = files.epoch,
        prefix = %opts.shm.prefix, "learner up"
    );
    let trainer_done_at_start = trainer.progress.t_env >= cfg.run.t_max;
    let claims = remote.as_ref().map(|r| r.claims.clone());
    let mut intake = Intake::new(&opts, &cfg, dims, dead_rx, claims)?;
    let mut svc = Service {
        opts,
        trainer,
        stats,
        stop: stop.clone(),
        epoch: files.epoch,
        seq: 0,
        folder: files.folder,
        tb_lambda_version: None,
        episode_log: files.episode_log,
        watch,
        reporter,
        local: Stats::default(),
        // A checkpoint at or past t_max is only written after the final evaluation.
        final_evaluated: trainer_done_at_start,
        published: VecDeque::new(),
        used: HashSet::new(),
        use_latency: VecDeque::new(),
        remote,
    };
    svc.publish(&publisher)?;
    svc.sync_stats(&sub, &Assembler::new(1, 1, 1), 0);
    println!("ready");
    let _ = std::io::stdout().flush();

    let outcome = serve(&mut svc, &mut intake, &mut sub, &publisher)?;
    if outcome == Outcome::Interrupted {
        // progress.evals matches the metrics lines written, so this resumes cleanly.
        svc.checkpoint(&intake.asm)?;
    }
    svc.local.done = outcome == Outcome::Finished;
    svc.sync_stats(&sub, &intake.asm, intake.queue.len());
    stop.request();
    svc.say_stopped(outcome, &sub);
    Ok(outcome)
}
