//! The rollout thread: hospital environments stepped with the newest policy, every round
//! published as a [`Transition`], every finished episode summarised for the coordinator.
//!
//! Acting is exactly the in-process trainer's (`fairgne_learner::trainer::Actor::play`):
//! the GRU state starts at zero each episode, the action rule the weights' header names
//! (ε-greedy, with ε fixed for a whole episode at the env step count it started at, as
//! EPyMARL does; or sampling from the masked softmax, for MAPPO/IPPO), and each agent in
//! turn draws from the environment's own random stream. So one actor with one environment in lockstep mode (a new policy
//! after every episode, carrying the learner's t_env) draws the same actions as an
//! in-process run with the same seed.
//!
//! A new policy is taken up at the next episode start of each environment, so one episode
//! runs under one policy version (the version every one of its transitions carries).

use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use fairgne_core::action::{ActionRule, act_team};
use fairgne_core::qnet::{AgentLayout, StepScratch};
use fairgne_core::rng::Rng;
use fairgne_core::shutdown::Shutdown;
use fairgne_hospital::Scenario;
use fairgne_transport::grpc::{self, PolicyWatcher, TransitionSender};
use fairgne_transport::shm::{
    self, PolicySubscriber, ReceivedPolicy, ShmConfig, ShmNode, TransitionPublisher,
};

use crate::link::{Policies, Sent, Transitions, Transport};
use fairgne_transport::wire::{Dims, N_ACTIONS, N_AGENTS, PolicyHeader, Transition};

use crate::coordinator::{LambdaState, ReportQueue};

/// The coordinator's actor id for actor `n` (the learner reports lockstep episodes under
/// the same name, so duplicates are recognised).
pub fn coordinator_actor_id(n: u32) -> String {
    format!("actor-{n}")
}

/// The random stream of environment `env` of actor `actor`: `(0, 0)` gets stream 1, the
/// in-process trainer's acting stream, so a lockstep run draws what the in-process run
/// draws; every other pair gets a stream far from the trainer's 0–3.
pub fn act_stream(actor: u32, env: u32) -> u64 {
    1 + (u64::from(actor) << 20) + 16 * u64::from(env)
}

/// Weights in use, with what ε needs.
#[derive(Debug, Clone)]
pub struct Policy {
    pub header: PolicyHeader,
    pub layout: AgentLayout,
    pub params: Vec<f32>,
    /// This actor's env steps when the weights arrived: ε runs on
    /// `t_env + (steps now − steps then)` until the next weights.
    pub steps_at_arrival: u64,
}

impl Policy {
    pub fn new(received: ReceivedPolicy, params: Vec<f32>, steps_at_arrival: u64) -> Self {
        Self {
            header: received.header,
            layout: received.layout,
            params,
            steps_at_arrival,
        }
    }

    pub fn version(&self) -> u64 {
        self.header.policy_version
    }

    /// One round's joint action and its behaviour log-probabilities: the seam where an
    /// algorithm's acting plugs in (see ARCHITECTURE.md, "Seams"). This policy's weights
    /// through [`act_team`], the step the in-process trainer takes too: the agent network's
    /// forward over the agents' inputs `x` (its GRU state `h` carried from round to round),
    /// then `rule` over each agent's available actions — ε-greedy (QMIX) or one draw from
    /// the masked softmax (MAPPO/IPPO, whose log-probabilities the transition carries; 0
    /// otherwise).
    #[allow(clippy::too_many_arguments)]
    pub fn act(
        &self,
        x: &[f32],
        h: &mut [f32],
        q: &mut [f32],
        scratch: &mut StepScratch<f32>,
        avail: impl Fn(usize) -> [bool; N_ACTIONS],
        rule: ActionRule,
        rng: &mut Rng,
    ) -> ([usize; N_AGENTS], [f32; N_AGENTS]) {
        act_team(
            &self.layout,
            &self.params,
            x,
            h,
            q,
            scratch,
            avail,
            rule,
            rng,
        )
    }

    /// The action rule of an episode starting when this actor has taken `steps` env steps
    /// (ε-greedy at ε of `t_env + (steps − steps at arrival)`, or sampling).
    pub fn rule(&self, steps: u64) -> ActionRule {
        let t_env = self.header.t_env + steps.saturating_sub(self.steps_at_arrival);
        self.header.rule(t_env)
    }
}

mod env;

pub use env::*;

/// Counters shared with the async side for the log line.
#[derive(Debug, Default)]
pub struct Stats {
    pub steps: AtomicU64,
    pub episodes: AtomicU64,
    pub abandoned: AtomicU64,
    pub undelivered: AtomicU64,
    pub policy_version: AtomicU64,
    pub policy_refused: AtomicU64,
}

/// The rollout thread's settings.
#[derive(Debug, Clone)]
pub struct RolloutOptions {
    pub actor_id: u32,
    pub envs: u32,
    pub seed: u64,
    pub scenario: Scenario,
    pub shm: ShmConfig,
    /// Shared memory, or gRPC to a learner on another host.
    pub transport: Transport,
    pub lockstep: bool,
    /// Stop after this many finished episodes.
    pub max_episodes: Option<u64>,
    /// The first episode id; later ones count up from it.
    pub episode_id_base: u64,
    /// This process's run id (`fairgne_proto::client::new_incarnation`): the coordinator
    /// counts episodes per (id, incarnation), the learner's stream holds the id for it.
    pub incarnation: u64,
    /// γ until the coordinator sends one (also when there is no coordinator).
    pub gamma: f64,
    /// Wait for a first λ from the coordinator before the first transition.
    pub wait_for_lambda: bool,
    /// Hand finished episodes to the reporter.
    pub report: bool,
}

/// How often a waiting loop looks again, and how often it says that it waits.
const WAIT_TICK: Duration = Duration::from_millis(1);
const WAIT_LOG: Duration = Duration::from_secs(5);

struct Rollout<'a> {
    stop: &'a Shutdown,
    stats: &'a Stats,
    policy_sub: Policies,
    params_buf: Vec<f32>,
    latest: Option<Rc<Policy>>,
    steps: u64,
}

impl Rollout<'_> {
    /// Takes the newest valid weights if any arrived; true if they did.
    fn poll_policy(&mut self) -> anyhow::Result<bool> {
        let Some(received) = self.policy_sub.try_latest(&mut self.params_buf)? else {
            let refused = self.policy_sub.invalid();
            if refused > self.stats.policy_refused.swap(refused, Ordering::Relaxed) {
                tracing::warn!(
                    refused,
                    reason = %self.policy_sub.last_invalid().map(|e| e.to_string()).unwrap_or_default(),
                    "weights refused"
                );
            }
            return Ok(false);
        };
        let version = received.header.policy_version;
        let policy = Policy::new(received, std::mem::take(&mut self.params_buf), self.steps);
        tracing::debug!(version, t_env = policy.header.t_env, "new weights");
        self.stats.policy_version.store(version, Ordering::Relaxed);
        self.latest = Some(Rc::new(policy));
        Ok(true)
    }

    /// Waits until weights newer than `than` (any, for `None`) are here; false on stop.
    fn wait_policy(&mut self, than: Option<u64>) -> anyhow::Result<bool> {
        let mut said = Instant::now();
        loop {
            self.poll_policy()?;
            if let Some(p) = &self.latest
                && than.is_none_or(|v| p.version() > v)
            {
                return Ok(true);
            }
            if self.stop.is_requested() {
                return Ok(false);
            }
            if said.elapsed() >= WAIT_LOG {
                tracing::info!(newer_than = than, "waiting for the learner's weights");
                said = Instant::now();
            }
            std::thread::sleep(WAIT_TICK);
        }
    }
}

/// The links to the learner over the configured transport (and the iceoryx2 node that
/// holds a shared-memory actor's ports, and makes it visible to the learner as alive).
fn open_links(
    opts: &RolloutOptions,
    envs: usize,
    dims: Dims,
    stop: &Shutdown,
) -> anyhow::Result<(Transitions, Policies, Option<ShmNode>)> {
    match &opts.transport {
        Transport::Shm => {
            let node = shm::create_node(&shm::actor_node_name(&opts.shm.prefix, opts.actor_id))
                .context("iceoryx2 node")?;
            // A round holds up to two messages per environment (a step and an episode's last).
            let max_batch = (2 * envs).min(shm::MAX_BATCH);
            let publisher =
                TransitionPublisher::open(&node, &opts.shm, opts.actor_id, max_batch, stop.clone())
                    .context("opening the transition service")?;
            let policy = PolicySubscriber::open(&node, &opts.shm, dims.obs_dim)
                .context("opening the policy service")?;
            Ok((
                Transitions::Shm(publisher),
                Policies::Shm(policy),
                Some(node),
            ))
        }
        Transport::Grpc(remote) => {
            let rt = grpc::client_runtime()?;
            let sender = TransitionSender::new(
                rt.clone(),
                (**remote).clone(),
                opts.actor_id,
                opts.incarnation,
                stop.clone(),
            );
            let watcher = PolicyWatcher::spawn(
                &rt,
                (**remote).clone(),
                dims.obs_dim,
                u64::from(opts.actor_id),
                stop.clone(),
            );
            Ok((
                Transitions::Grpc(Box::new(sender)),
                Policies::Grpc(watcher),
                None,
            ))
        }
    }
}

/// Runs until `stop`, `max_episodes` or an error. Finished episodes go to `reports`.
pub fn run(
    opts: RolloutOptions,
    stop: Shutdown,
    lambda: tokio::sync::watch::Receiver<Option<LambdaState>>,
    reports: Arc<ReportQueue>,
    stats: Arc<Stats>,
) -> anyhow::Result<()> {
    let envs = (0..opts.envs)
        .map(|e| {
            EnvRunner::new(
                opts.scenario,
                e,
                Rng::derive(opts.seed, act_stream(opts.actor_id, e)),
            )
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let dims = envs[0].dims();
    let (publisher, policy_sub, _node) = open_links(&opts, envs.len(), dims, &stop)?;
    let mut acting = Acting {
        opts: &opts,
        lambda: &lambda,
        reports: &reports,
        r: Rollout {
            stop: &stop,
            stats: &stats,
            policy_sub,
            params_buf: Vec::new(),
            latest: None,
            steps: 0,
        },
        ended_now: Vec::with_capacity(envs.len()),
        round: Vec::with_capacity(2 * envs.len()),
        envs,
        publisher,
        dims,
        next_id: opts.episode_id_base,
        finished: 0,
        open: 0,
    };
    if !acting.start()? {
        return Ok(());
    }
    acting.play()?;
    acting.stopped();
    Ok(())
}

/// An actor's rounds: its environments, its links and the episodes' books.
struct Acting<'a> {
    opts: &'a RolloutOptions,
    lambda: &'a tokio::sync::watch::Receiver<Option<LambdaState>>,
    reports: &'a ReportQueue,
    r: Rollout<'a>,
    envs: Vec<EnvRunner>,
    publisher: Transitions,
    dims: Dims,
    /// The id the next episode begun takes.
    next_id: u64,
    /// Episodes whose last message was published, and episodes begun but not yet ended.
    finished: u64,
    open: u64,
    /// Episodes whose last message is in this round: finished once the round is published.
    ended_now: Vec<Ended>,
    /// The round's messages, written in place by the environments (two each at most).
    round: Vec<Transition>,
}

impl Acting<'_> {
    /// Whether `max_episodes` leaves room for another episode beside `open` running ones.
    fn quota_left(&self, open: u64) -> bool {
        self.opts
            .max_episodes
            .is_none_or(|n| self.finished + open < n)
    }

    /// A (re)started actor acts only with the current weights and λ, after the handshake;
    /// false if stopped first.
    fn start(&mut self) -> anyhow::Result<bool> {
        if !self.r.wait_policy(None)? {
            return Ok(false);
        }
        if self.opts.wait_for_lambda && !wait_lambda(self.lambda, self.r.stop) {
            return Ok(false);
        }
        if !handshake(&mut self.publisher, self.dims)? {
            return Ok(false);
        }
        tracing::info!(
            policy_version = self.r.latest.as_ref().map(|p| p.version()),
            envs = self.opts.envs,
            obs_dim = self.dims.obs_dim,
            transport = self.opts.transport.name(),
            "acting"
        );
        Ok(true)
    }

    /// Rounds until `stop`, the episode quota or an error.
    fn play(&mut self) -> anyhow::Result<()> {
        while !self.r.stop.is_requested() && self.quota_left(0) {
            self.r.poll_policy()?;
            self.play_round();
            // The round's messages are published together before anything else (no message
            // waits past its round), as one sample or, with more than MAX_BATCH / 2
            // environments, several.
            match self.publisher.send_round(&self.round)? {
                Sent::Delivered => {}
                Sent::Nowhere => {
                    if self.learner_gone()? {
                        continue;
                    }
                    return Ok(());
                }
                Sent::Stopped => return Ok(()),
            }
            if !self.close_episodes()? {
                return Ok(());
            }
        }
        Ok(())
    }

    /// One round: every environment plays one step (beginning an episode first where it has
    /// none and the quota allows) and writes its messages into `round`.
    fn play_round(&mut self) {
        self.round.clear();
        for e in 0..self.envs.len() {
            if !self.envs[e].in_episode() {
                if !self.quota_left(self.open) {
                    continue; // the other environments finish theirs
                }
                let policy = self
                    .r
                    .latest
                    .clone()
                    .expect("weights before the first episode");
                let (lambda_version, gamma) = match *self.lambda.borrow() {
                    Some(l) => (l.version, l.gamma),
                    None => (0, self.opts.gamma),
                };
                let rule = policy.rule(self.r.steps);
                self.envs[e].begin(self.next_id, policy, rule, lambda_version, gamma);
                self.next_id += 1;
                self.open += 1;
            }
            let ended = self.envs[e].step(self.opts.actor_id, &mut self.round);
            self.ended_now.extend(ended);
            self.r.steps += 1;
            self.r.stats.steps.store(self.r.steps, Ordering::Relaxed);
        }
    }

    /// The learner is gone: what is being played now can never be trained on. Abandons it
    /// and waits for a learner's handshake; false if stopped meanwhile.
    fn learner_gone(&mut self) -> anyhow::Result<bool> {
        self.ended_now.clear();
        let abandoned: u64 = self.envs.iter_mut().map(|e| u64::from(e.abandon())).sum();
        self.open = 0;
        let stats = self.r.stats;
        stats
            .undelivered
            .store(self.publisher.counts().1, Ordering::Relaxed);
        stats.abandoned.fetch_add(abandoned, Ordering::Relaxed);
        tracing::warn!(abandoned, "no learner connected; waiting for one");
        if !handshake(&mut self.publisher, self.dims)? {
            return Ok(false);
        }
        tracing::info!("learner connected again");
        Ok(true)
    }

    /// The episodes the published round ended: counted, reported and, in lockstep, waited on
    /// until the policy trained on them arrives; false if stopped meanwhile.
    fn close_episodes(&mut self) -> anyhow::Result<bool> {
        let mut ended = std::mem::take(&mut self.ended_now);
        for end in ended.drain(..) {
            self.finished += 1;
            self.open -= 1;
            self.r
                .stats
                .episodes
                .store(self.finished, Ordering::Relaxed);
            tracing::debug!(
                episode = end.summary.episode_id,
                len = end.summary.length,
                ret = end.summary.ret,
                success = end.summary.success,
                final_jfi = end.summary.final_jfi,
                "episode finished"
            );
            if self.opts.report {
                self.reports.push(end.summary);
            }
            // Lockstep has one environment: wait for the policy trained on this episode.
            if self.opts.lockstep && self.quota_left(self.open) {
                let used = self.r.latest.as_ref().map(|p| p.version());
                if !self.r.wait_policy(used)? {
                    return Ok(false);
                }
            }
        }
        self.ended_now = ended;
        Ok(true)
    }

    fn stopped(&self) {
        let (sent, undelivered) = self.publisher.counts();
        self.r
            .stats
            .undelivered
            .store(undelivered, Ordering::Relaxed);
        tracing::info!(
            sent,
            undelivered,
            episodes = self.finished,
            "rollout stopped"
        );
    }
}

fn wait_lambda(
    lambda: &tokio::sync::watch::Receiver<Option<LambdaState>>,
    stop: &Shutdown,
) -> bool {
    let mut said = Instant::now();
    while lambda.borrow().is_none() {
        if stop.is_requested() {
            return false;
        }
        if said.elapsed() >= WAIT_LOG {
            tracing::info!("waiting for λ from the coordinator");
            said = Instant::now();
        }
        std::thread::sleep(WAIT_TICK);
    }
    true
}

/// The transition link's handshake (a reconnection for gRPC); false on stop.
fn handshake(link: &mut Transitions, dims: Dims) -> anyhow::Result<bool> {
    let mut said = Instant::now();
    link.handshake(dims, |why| {
        if said.elapsed() >= WAIT_LOG {
            tracing::info!(why, "waiting for the learner's handshake");
            said = Instant::now();
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use fairgne_config::QmixConfig;
    use fairgne_hospital::Hospital;
    use fairgne_learner::qmix_learner::QmixLearner;
    use fairgne_learner::replay::EpisodeRecorder;
    use fairgne_learner::trainer::Actor as InProcessActor;
    use fairgne_transport::wire::{self, agent_layout_hash};

    fn policy(scenario: &Scenario, t_env: u64) -> Policy {
        policy_acting(scenario, t_env, wire::ACT_EPSILON_GREEDY)
    }

    fn policy_acting(scenario: &Scenario, t_env: u64, action_rule: u32) -> Policy {
        let learner = QmixLearner::new(&QmixConfig::default(), scenario, &mut Rng::derive(5, 0));
        let layout = learner.layout.agent.clone();
        let params = learner.agent_params().to_vec();
        let header = PolicyHeader::for_agent(&layout, 1, t_env, (1.0, 0.05, 50_000), action_rule);
        assert_eq!(header.layout_hash, agent_layout_hash(&layout));
        Policy {
            header,
            layout,
            params,
            steps_at_arrival: 0,
        }
    }

    fn play(runner: &mut EnvRunner, actor: u32) -> (Ended, Vec<Transition>) {
        let mut msgs = Vec::new();
        loop {
            if let Some(e) = runner.step(actor, &mut msgs) {
                return (e, msgs);
            }
        }
    }

    /// Plays three episodes with the actor's runner and with the in-process trainer's
    /// `Actor::play` from the same stream, and checks they agree round by round — the
    /// behaviour log-probabilities on the wire included.
    fn agrees_with_the_in_process_trainer(p: Rc<Policy>, rule: ActionRule) {
        let scenario = Scenario::default();
        let mut theirs_env = Hospital::new(scenario).unwrap();
        let mut theirs_rng = Rng::derive(9, act_stream(0, 0));
        let mut runner = EnvRunner::new(scenario, 0, Rng::derive(9, act_stream(0, 0))).unwrap();
        let mut in_process = InProcessActor::default();
        for episode in 0..3 {
            let mut theirs = Vec::new();
            let mut rec = EpisodeRecorder::new(&scenario);
            let played = in_process.play(
                &mut theirs_env,
                &p.layout,
                &p.params,
                rule,
                &mut theirs_rng,
                Some(&mut rec),
                |o| theirs.push(*o),
            );
            let recorded = rec.finish();
            runner.begin(episode, p.clone(), rule, 0, 0.99);
            let (ended, msgs) = play(&mut runner, 0);
            assert_eq!(ended.outcomes, theirs, "episode {episode}");
            let s = &ended.summary;
            assert_eq!(
                (s.ret, s.length, s.success, s.final_jfi),
                (played.ret, played.len, played.success, played.final_jfi)
            );
            let sent: Vec<f32> = msgs[..msgs.len() - 1].iter().flat_map(|m| m.logp).collect();
            if rule == ActionRule::Sample {
                assert_eq!(sent, recorded.logp, "episode {episode}");
                assert!(sent.iter().all(|&l| l <= 0.0));
            } else {
                assert!(recorded.logp.is_empty() && sent.iter().all(|&l| l == 0.0));
            }
        }
    }

    #[test]
    fn acts_exactly_like_the_in_process_trainer() {
        let scenario = Scenario::default();
        let p = Rc::new(policy(&scenario, 20_000));
        // ε(20k) = 1 − 0.95·0.4 = 0.62: both the random and the greedy branch are taken.
        let rule = p.rule(0);
        assert_eq!(rule, ActionRule::EpsilonGreedy(1.0 - 0.95 * 0.4));
        agrees_with_the_in_process_trainer(p, rule);
        // The streams of (actor 0, env 0) and the in-process acting stream are one.
        assert_eq!(act_stream(0, 0), 1);
        assert_ne!(act_stream(0, 1), act_stream(1, 0));
    }

    #[test]
    fn samples_exactly_like_the_in_process_trainer() {
        let scenario = Scenario::default();
        let p = Rc::new(policy_acting(&scenario, 20_000, wire::ACT_SAMPLE));
        assert_eq!(p.rule(0), ActionRule::Sample);
        agrees_with_the_in_process_trainer(p, ActionRule::Sample);
    }

    #[test]
    fn streams_an_episode_of_t_rounds_as_t_plus_one_valid_messages() {
        let scenario = Scenario {
            extras: false,
            episode_limit: 12,
            ..Scenario::default()
        };
        let p = Rc::new(policy(&scenario, 0));
        let mut runner = EnvRunner::new(scenario, 2, Rng::seed_from_u64(3)).unwrap();
        let gamma = 0.9;
        runner.begin(77, p.clone(), ActionRule::EpsilonGreedy(1.0), 5, gamma);
        let (ended, msgs) = play(&mut runner, 4);
        let t_rounds = ended.outcomes.len();
        assert_eq!(msgs.len(), t_rounds + 1);
        let dims = Dims::new(58, 174).unwrap();
        let mut disc = (0.0, 0.0, 1.0);
        for (t, m) in msgs.iter().enumerate() {
            assert_eq!(m.validate(dims), Ok(()), "message {t}");
            assert_eq!((m.actor_id, m.episode_id, m.t), (4, 77, t as u32));
            assert_eq!((m.policy_version, m.lambda_version, m.env_index), (1, 5, 2));
            assert_eq!(m.is_first(), t == 0);
            assert_eq!(m.is_last(), t == t_rounds);
            if t < t_rounds {
                let o = &ended.outcomes[t];
                assert_eq!(
                    (m.reward, m.jfi, m.workloads),
                    (o.reward, o.jfi, o.workloads)
                );
                assert_eq!(m.active(), o.active());
                assert_eq!(m.has(wire::flags::ENDED), t == t_rounds - 1);
                if m.active() {
                    disc.0 += disc.2 * m.jfi;
                    disc.1 += disc.2;
                }
                disc.2 *= gamma;
            }
        }
        // Random play does not save the patient in 12 rounds: truncated.
        let last = msgs.last().unwrap();
        assert!(last.truncated() && !last.terminated() && !last.success());
        assert_eq!(last.actions, [0; N_AGENTS]);
        assert_eq!(last.jfi, ended.summary.final_jfi);
        // The closing message carries the observation after the final round.
        let mut after = vec![0.0; 58];
        runner.env.write_obs(1, &mut after);
        assert_eq!(last.obs(1), &after[..]);
        let s = &ended.summary;
        assert_eq!(
            (s.actor_id.as_str(), s.episode_id, s.length),
            ("actor-4", 77, 12)
        );
        assert!((s.disc_f_active - disc.0).abs() < 1e-12);
        assert!((s.disc_active - disc.1).abs() < 1e-12);
        assert_eq!(s.lambda_version, 5);
        assert!(s.validate().is_ok());
        assert!(!runner.in_episode());
    }

    #[test]
    fn epsilon_follows_t_env_plus_own_steps_since_the_weights() {
        let scenario = Scenario::default();
        let mut p = policy(&scenario, 10_000);
        p.steps_at_arrival = 500;
        // t_env 10000 + (3000 − 500) own steps = 12500: 1 − 0.95·0.25 = 0.7625
        let ActionRule::EpsilonGreedy(eps) = p.rule(3000) else {
            panic!("QMIX weights act ε-greedily")
        };
        assert!((eps - 0.7625).abs() < 1e-12);
        assert_eq!(
            p.rule(500),
            ActionRule::EpsilonGreedy(p.header.epsilon(10_000))
        );
    }
}
