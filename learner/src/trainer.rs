//! The in-process Fair-GNE loop (Algorithm 1): play a training episode with the current
//! agent network, feed its constraint summary to the dual controller, and learn from it
//! with the algorithm: QMIX stores it and does one update on a replay batch shaped with the
//! newest λ; MAPPO/IPPO collect `ppo.batch_size` episodes of the current policy, then do one
//! PPO update on them (shaped stepwise or episodically with the newest λ). Evaluate every
//! `eval_every` env steps.
//!
//! Everything random draws from seeded streams of `fairgne_core::rng::Rng`
//! (initialisation, acting, replay sampling, evaluation), and the update is
//! deterministic, so a seeded run is reproducible bit for bit.

use fairgne_core::dual::{ConstraintAccumulator, DualController, DualState};
use fairgne_core::qnet::AgentLayout;
use fairgne_core::rng::Rng;
use fairgne_core::shutdown::Shutdown;
use fairgne_hospital::{Hospital, N_AGENTS};
use serde::{Deserialize, Serialize};

use crate::algorithm::{Inputs, Learned, Scratch};
use crate::qmix_learner::QmixLearner;
use crate::replay::{Episode, EpisodeRecorder, ReplayBuffer, Shaper};
use fairgne_config::{EvalStreams, Shaping, TrainConfig};

pub use crate::algorithm::Algorithm;
pub use fairgne_core::action::ActionRule;

mod acting;
mod eval;

pub use acting::*;
pub use eval::*;

/// Evaluation episodes played together at most (`run.eval_streams = "per_episode"`): the
/// envs and acting buffers of one batch stay a few hundred kilobytes however many
/// episodes `run.eval_episodes` asks for.
pub const EVAL_BATCH: usize = 64;

/// Counters and random streams: what a checkpoint must carry besides weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub t_env: u64,
    pub episodes: u64,
    /// Updates (QMIX) or PPO steps left out because their loss or gradient was not finite.
    #[serde(default, skip_serializing_if = "fairgne_core::skip::is_zero")]
    pub updates_skipped: u64,
    pub evals: u64,
    pub next_eval: u64,
    pub next_checkpoint: u64,
    pub act_rng: Rng,
    pub sample_rng: Rng,
    pub eval_rng: Rng,
}

/// Training-episode statistics since the last evaluation (checkpointed, so a run stopped
/// between evaluations reports the same training statistics at the next one).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct Window {
    episodes: u64,
    success: f64,
    jfi: f64,
    ret: f64,
    len: f64,
    lambda: f64,
    updates: u64,
    loss: f64,
    grad_norm: f64,
    t_env_start: u64,
    wall_start: f64,
    /// Sums over the PPO updates of the window (zero under QMIX).
    #[serde(default)]
    ppo: PpoMetrics,
}

impl Window {
    /// Counts one update's statistics.
    fn add_update(&mut self, l: &Learned) {
        self.updates += 1;
        self.loss += l.loss;
        self.grad_norm += l.grad_norm;
        let p = &mut self.ppo;
        p.critic_loss += l.ppo.critic_loss;
        p.entropy += l.ppo.entropy;
        p.clip_fraction += l.ppo.clip_fraction;
        p.approx_kl += l.ppo.approx_kl;
        p.cost_critic_loss += l.ppo.cost_critic_loss;
    }
}

/// The whole in-process trainer.
#[derive(Debug)]
pub struct Trainer {
    pub cfg: TrainConfig,
    pub algorithm: Algorithm,
    pub dual: DualController,
    pub progress: Progress,
    env: Hospital,
    eval_env: Hospital,
    /// `run.eval_streams = "per_episode"`: the batch's envs (up to [`EVAL_BATCH`]).
    eval_envs: Vec<Hospital>,
    actor: Actor,
    scratch: Scratch,
    window: Window,
    clock: std::time::Instant,
    /// Wall time of earlier sessions of this run (resumed runs).
    pub wall_offset: f64,
    /// (env steps, version, λ) of every in-process dual update that changed λ since the caller last
    /// took them (`take_dual_updates`): TensorBoard's per-update λ curve. Not checkpointed.
    dual_updates: Vec<(u64, u64, f64)>,
}

impl Trainer {
    /// A fresh run.
    pub fn new(cfg: TrainConfig) -> Result<Self, crate::TrainError> {
        cfg.validate()?;
        let seed = cfg.run.seed;
        let mut init_rng = Rng::derive(seed, 0);
        let algorithm = Algorithm::new(&cfg, &mut init_rng);
        let dual = DualController::new(cfg.dual.clone())?;
        let progress = Progress {
            t_env: 0,
            episodes: 0,
            updates_skipped: 0,
            evals: 0,
            next_eval: 0,
            next_checkpoint: cfg.run.checkpoint_every.max(1),
            act_rng: Rng::derive(seed, 1),
            sample_rng: Rng::derive(seed, 2),
            eval_rng: Rng::derive(seed, 3),
        };
        Self::assemble_parts(cfg, algorithm, dual, progress)
    }

    pub(crate) fn assemble_parts(
        cfg: TrainConfig,
        algorithm: Algorithm,
        dual: DualController,
        progress: Progress,
    ) -> Result<Self, crate::TrainError> {
        let env = Hospital::new(cfg.scenario)?;
        let eval_env = Hospital::new(cfg.scenario)?;
        Ok(Self {
            window: Window {
                t_env_start: progress.t_env,
                ..Window::default()
            },
            cfg,
            algorithm,
            dual,
            progress,
            env,
            eval_env,
            eval_envs: Vec::new(),
            actor: Actor::default(),
            scratch: Scratch::default(),
            clock: std::time::Instant::now(),
            wall_offset: 0.0,
            dual_updates: Vec::new(),
        })
    }

    /// After a resume: the statistics window starts now, at the restored wall time.
    pub(crate) fn window(&self) -> &Window {
        &self.window
    }

    /// A resumed run's statistics since its last evaluation; the rates restart their clock.
    pub(crate) fn restore_window(&mut self, w: Window) {
        self.window = Window {
            t_env_start: self.progress.t_env,
            wall_start: self.wall_s(),
            ..w
        };
    }

    pub(crate) fn reset_window_clock(&mut self) {
        self.window = Window {
            t_env_start: self.progress.t_env,
            wall_start: self.wall_s(),
            ..Window::default()
        };
    }

    /// The QMIX learner and its replay buffer (`None` under MAPPO/IPPO).
    pub fn qmix(&self) -> Option<(&QmixLearner, &ReplayBuffer)> {
        self.algorithm.qmix()
    }

    pub fn qmix_mut(&mut self) -> Option<&mut QmixLearner> {
        self.algorithm.qmix_mut()
    }

    /// The agent network's layout and parameters (what actors act with).
    pub fn agent_layout(&self) -> &AgentLayout {
        self.algorithm.agent().0
    }

    pub fn agent_params(&self) -> &[f32] {
        self.algorithm.agent().1
    }

    /// Learner updates done so far.
    pub fn updates(&self) -> u64 {
        self.algorithm.updates()
    }

    pub fn wall_s(&self) -> f64 {
        self.wall_offset + self.clock.elapsed().as_secs_f64()
    }

    /// The λ the shaping uses now (the fixed one for `gini`).
    pub fn lambda(&self) -> f64 {
        match self.cfg.shaping {
            Shaping::None => 0.0,
            Shaping::Gini { lambda } => lambda,
            Shaping::FairGne | Shaping::FairGnePenalty => self.dual.lambda(),
        }
    }

    fn shaper(&self) -> Shaper {
        match self.cfg.shaping {
            Shaping::None => Shaper::None,
            Shaping::Gini { lambda } => Shaper::Gini { lambda },
            Shaping::FairGne => Shaper::FairGne {
                lambda: self.dual.lambda(),
                cost: self.dual.config().cost_at(self.dual.tau()),
            },
            Shaping::FairGnePenalty => Shaper::FairGnePenalty {
                lambda: self.dual.lambda(),
                cost: self.dual.config().cost_at(self.dual.tau()),
            },
        }
    }

    /// The dual updates that changed λ since the last call, oldest first.
    pub fn take_dual_updates(&mut self) -> Vec<(u64, u64, f64)> {
        std::mem::take(&mut self.dual_updates)
    }

    pub fn dual_state(&self) -> &DualState {
        self.dual.state()
    }

    pub fn done(&self) -> bool {
        self.progress.t_env >= self.cfg.run.t_max && self.progress.next_eval > self.progress.t_env
    }

    /// Runs until the next evaluation is due and performs it; `None` once the
    /// run is complete. The caller writes metrics and checkpoints in between.
    pub fn next_eval(&mut self) -> Option<EvalMetrics> {
        self.next_eval_unless(&Shutdown::new())
    }

    /// [`Trainer::next_eval`], unless `stop` is requested first: it is checked between
    /// training episodes, so a stopped run is left whole between two episodes, ready for a
    /// checkpoint.
    pub fn next_eval_unless(&mut self, stop: &Shutdown) -> Option<EvalMetrics> {
        if self.done() {
            return None;
        }
        let t_max = self.cfg.run.t_max;
        while self.progress.t_env < self.progress.next_eval.min(t_max) {
            if stop.is_requested() {
                return None;
            }
            self.train_episode();
        }
        Some(self.evaluate())
    }

    /// Whether a checkpoint is due after the evaluation just done.
    pub fn checkpoint_due(&mut self) -> bool {
        let p = &mut self.progress;
        let due = p.t_env >= p.next_checkpoint || p.t_env >= self.cfg.run.t_max;
        if due {
            let every = self.cfg.run.checkpoint_every.max(1);
            while p.next_checkpoint <= p.t_env {
                p.next_checkpoint += every;
            }
        }
        due
    }

    /// Whether an evaluation is due now (the condition that ends `next_eval`'s
    /// training loop; true at the start of a fresh run).
    pub fn eval_due(&self) -> bool {
        self.progress.t_env >= self.progress.next_eval.min(self.cfg.run.t_max)
    }

    /// Learns from an episode played elsewhere (the distributed learner service):
    /// the same counters, window statistics, replay insert and single update as
    /// `train_episode`, without acting and without the dual step (the coordinator
    /// owns λ there; set `self.dual` to its newest value before calling). `lambda`
    /// is the λ in force when the episode was played. Returns whether an update
    /// was done. (It shares `count_episode` and `store_and_update` with `train_episode`.)
    pub fn learn_from(&mut self, ep: crate::replay::Episode, played: Played, lambda: f64) -> bool {
        self.count_episode(&played, lambda);
        self.store_and_update(ep)
    }

    /// The counters and evaluation-window statistics of one training episode.
    fn count_episode(&mut self, played: &Played, lambda: f64) {
        self.progress.t_env += played.len as u64;
        self.progress.episodes += 1;
        let w = &mut self.window;
        w.episodes += 1;
        w.success += played.success as u8 as f64;
        w.jfi += played.final_jfi;
        w.ret += played.ret;
        w.len += played.len as f64;
        w.lambda += lambda;
    }

    /// Hands the episode to the algorithm, which updates when it has a batch
    /// (`Algorithm::learn`), and counts the update in the statistics window. Returns
    /// whether it updated.
    fn store_and_update(&mut self, ep: Episode) -> bool {
        let inputs = Inputs {
            shaper: self.shaper(),
            lambda: self.lambda(),
            dual_gamma: self.dual.config().gamma,
            t_env: self.progress.t_env,
            cfg: &self.cfg,
            sample_rng: &mut self.progress.sample_rng,
        };
        let learned = self.algorithm.learn(ep, inputs, &mut self.scratch);
        self.progress.updates_skipped += learned.skipped;
        if learned.updated {
            self.window.add_update(&learned);
        }
        learned.updated
    }

    /// How training episodes act (`Algorithm::train_rule`).
    fn train_rule(&self) -> ActionRule {
        self.algorithm.train_rule(&self.cfg, self.progress.t_env)
    }

    /// How evaluation episodes act (`Algorithm::eval_rule`).
    fn eval_rule(&self) -> ActionRule {
        self.algorithm.eval_rule(&self.cfg)
    }

    /// Evaluates now and advances the evaluation schedule (the learner service
    /// calls it when `eval_due`).
    pub fn evaluate_now(&mut self) -> EvalMetrics {
        self.evaluate()
    }

    fn train_episode(&mut self) {
        let rule = self.train_rule();
        let lambda = self.lambda();
        let mut rec = EpisodeRecorder::new(&self.cfg.scenario);
        let mut acc = ConstraintAccumulator::new(self.dual.config().gamma);
        let (layout, params) = self.algorithm.agent();
        let played = self.actor.play(
            &mut self.env,
            layout,
            params,
            rule,
            &mut self.progress.act_rng,
            Some(&mut rec),
            |out| acc.push(out.jfi, out.active()),
        );
        self.count_episode(&played, lambda);
        // The dual step (eq. 13) from this process's own training episodes.
        if self.cfg.shaping.uses_dual() {
            let summary = acc.finish(
                "in-process",
                self.progress.episodes,
                played.final_jfi,
                played.success,
                played.ret,
                played.len,
                self.dual.version(),
            );
            if summary.validate().is_ok() {
                if let Some(u) = self.dual.observe(&summary) {
                    if u.changed {
                        let t = self.progress.t_env;
                        self.dual_updates.push((t, u.version, u.lambda));
                    }
                    tracing::debug!(
                        lambda = u.lambda,
                        version = u.version,
                        g_bar = u.g_bar,
                        "dual update"
                    );
                }
            } else {
                tracing::warn!(
                    episode = self.progress.episodes,
                    "episode summary refused by the dual controller"
                );
            }
        }
        self.store_and_update(rec.finish());
    }

    fn evaluate(&mut self) -> EvalMetrics {
        let lambda_now = self.lambda();
        let episodes = self.play_evaluation();
        let m = self.eval_metrics(episodes, lambda_now);
        self.advance_eval_schedule();
        m
    }

    /// The evaluation's `run.eval_episodes` episodes by the evaluation rule: one after
    /// another from the run's evaluation stream, or each from its own stream and played
    /// together (`run.eval_streams`).
    fn play_evaluation(&mut self) -> EvalEpisodes {
        match self.cfg.run.eval_streams {
            EvalStreams::Shared => self.play_evaluation_shared(),
            EvalStreams::PerEpisode => self.play_evaluation_batched(),
        }
    }

    /// `shared`: the episodes one after another, each continuing the evaluation stream.
    fn play_evaluation_shared(&mut self) -> EvalEpisodes {
        let rule = self.eval_rule();
        let (layout, params) = self.algorithm.agent();
        let mut episodes = EvalEpisodes::default();
        for _ in 0..self.cfg.run.eval_episodes {
            let p = self.actor.play(
                &mut self.eval_env,
                layout,
                params,
                rule,
                &mut self.progress.eval_rng,
                None,
                |_| {},
            );
            episodes.push(&p);
        }
        episodes
    }

    /// `per_episode`: episode `i` draws from `Rng::derive(base, i)`, `base` one draw of the
    /// evaluation stream (so a checkpoint's stream state covers it); the episodes are played
    /// [`EVAL_BATCH`] at a time by `Actor::play_batch`, in episode order.
    fn play_evaluation_batched(&mut self) -> EvalEpisodes {
        let rule = self.eval_rule();
        let n = self.cfg.run.eval_episodes as usize;
        let base = self.progress.eval_rng.next_u64();
        let mut rngs: Vec<Rng> = (0..n as u64).map(|i| Rng::derive(base, i)).collect();
        let width = n.min(EVAL_BATCH);
        self.eval_envs.resize(width, self.eval_env.clone());
        let (layout, params) = self.algorithm.agent();
        let mut episodes = EvalEpisodes::default();
        for streams in rngs.chunks_mut(width) {
            let envs = &mut self.eval_envs[..streams.len()];
            for p in self.actor.play_batch(envs, layout, params, rule, streams) {
                episodes.push(&p);
            }
        }
        episodes
    }

    /// An evaluation's metrics: its episodes' means (summed in episode order) beside the
    /// training window since the last evaluation, which it closes.
    fn eval_metrics(&mut self, episodes: EvalEpisodes, lambda_now: f64) -> EvalMetrics {
        let (n, kkt_eps) = (self.cfg.run.eval_episodes, self.cfg.run.kkt_epsilon);
        let tau = self.dual.tau();
        let (mut succ, mut jfi, mut ret, mut len) = (0.0, 0.0, 0.0, 0.0);
        let mut workloads = [0.0; N_AGENTS];
        for i in 0..episodes.final_jfi.len() {
            succ += episodes.success[i] as u8 as f64;
            jfi += episodes.final_jfi[i];
            ret += episodes.ret[i];
            len += episodes.length[i] as f64;
            for (sum, &w) in workloads.iter_mut().zip(&episodes.workloads[i]) {
                *sum += w as f64;
            }
        }
        let tally = episodes.tally(lambda_now, tau, kkt_eps);
        let nf = n as f64;
        let wall = self.wall_s();
        let w = std::mem::take(&mut self.window);
        let we = w.episodes.max(1) as f64;
        let dt = (wall - w.wall_start).max(1e-9);
        let m = EvalMetrics {
            env_steps: self.progress.t_env,
            episodes: self.progress.episodes,
            updates: self.algorithm.updates(),
            success: succ / nf,
            jfi: jfi / nf,
            lambda: if w.episodes > 0 {
                w.lambda / we
            } else {
                lambda_now
            },
            lambda_now,
            lambda_version: self.dual.version(),
            tau,
            constraint_sat: tally.constraint_sat(),
            kkt_sat: tally.kkt_sat(),
            ret: ret / nf,
            length: len / nf,
            epsilon: self.algorithm.epsilon(&self.cfg, self.progress.t_env),
            train_episodes: w.episodes,
            train_success: w.success / we,
            train_jfi: w.jfi / we,
            train_return: w.ret / we,
            train_length: w.len / we,
            loss: w.loss / w.updates.max(1) as f64,
            grad_norm: w.grad_norm / w.updates.max(1) as f64,
            updates_per_s: w.updates as f64 / dt,
            env_steps_per_s: (self.progress.t_env - w.t_env_start) as f64 / dt,
            wall_s: wall,
            updates_skipped: self.progress.updates_skipped,
            workloads: workloads.map(|w| w / nf),
            eval: episodes,
            ppo: self.algorithm.is_policy_gradient().then(|| {
                let u = w.updates.max(1) as f64;
                PpoMetrics {
                    critic_loss: w.ppo.critic_loss / u,
                    entropy: w.ppo.entropy / u,
                    clip_fraction: w.ppo.clip_fraction / u,
                    approx_kl: w.ppo.approx_kl / u,
                    cost_critic_loss: w.ppo.cost_critic_loss / u,
                }
            }),
        };
        self.window = Window {
            t_env_start: self.progress.t_env,
            wall_start: wall,
            ..Window::default()
        };
        m
    }

    /// Counts the evaluation and moves the next one past this env step.
    fn advance_eval_schedule(&mut self) {
        self.progress.evals += 1;
        let every = self.cfg.run.eval_every;
        while self.progress.next_eval <= self.progress.t_env {
            self.progress.next_eval += every;
        }
    }
}
