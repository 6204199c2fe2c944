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
mod files;
mod intake;
pub mod metrics;

use files::*;
use intake::*;

use std::collections::{HashMap, HashSet, VecDeque};
use std::io::Write as _;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use fairgne_config::TrainConfig;
use fairgne_core::dual::ConstraintAccumulator;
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
use coord::{Endpoint, LambdaView, Reporter, WatchShared, apply_lambda, coordinator_client};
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
        l.last_eval = fairgne_learner::tensorboard::eval_fields(m)
            .into_iter()
            .map(|(field, _, x)| (field, x))
            .collect();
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
            let t_env = self.trainer.progress.t_env;
            self.folder.lambda_update(t_env, v.version, v.lambda)?;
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
