//! One environment of the rollout: its random stream, GRU state and episode in progress,
//! stepped a round at a time into messages (`EnvRunner::step`) and closed into an episode
//! summary (`Ended`).

use std::rc::Rc;

use anyhow::Context as _;
use fairgne_core::action::ActionRule;
use fairgne_core::dual::{ConstraintAccumulator, EpisodeSummary};
use fairgne_core::qnet::{StepScratch, write_input};
use fairgne_core::rng::Rng;
use fairgne_hospital::{Hospital, Scenario, StepOutcome};

use fairgne_transport::wire::{Dims, N_ACTIONS, N_AGENTS, Transition, flags};

use super::*;

/// What one finished episode adds up to.
#[derive(Debug, Clone, PartialEq)]
pub struct Ended {
    pub summary: EpisodeSummary,
    /// Every round's outcome (for tests and the log line).
    pub outcomes: Vec<StepOutcome>,
}

pub(crate) struct Episode {
    pub(super) id: u64,
    pub(super) policy: Rc<Policy>,
    pub(super) rule: ActionRule,
    pub(super) lambda_version: u64,
    pub(super) acc: ConstraintAccumulator,
    pub(super) ret: f64,
    pub(super) outcomes: Vec<StepOutcome>,
    pub(super) last: Option<[usize; N_AGENTS]>,
}

/// One environment with its random stream, GRU state and episode in progress.
pub struct EnvRunner {
    pub(super) env: Hospital,
    pub(super) index: u32,
    pub(super) dims: Dims,
    pub(super) rng: Rng,
    pub(super) x: Vec<f32>,
    pub(super) h: Vec<f32>,
    pub(super) q: Vec<f32>,
    pub(super) scratch: StepScratch<f32>,
    pub(super) episode: Option<Episode>,
}

impl EnvRunner {
    pub fn new(scenario: Scenario, index: u32, rng: Rng) -> anyhow::Result<Self> {
        let dims = Dims::new(scenario.obs_dim(), scenario.state_dim())
            .context("the scenario's observation does not fit the wire message")?;
        let env = Hospital::new(scenario).context("creating the hospital environment")?;
        Ok(Self {
            env,
            index,
            dims,
            rng,
            x: Vec::new(),
            h: Vec::new(),
            q: vec![0.0; N_AGENTS * N_ACTIONS],
            scratch: StepScratch::default(),
            episode: None,
        })
    }

    pub fn dims(&self) -> Dims {
        self.dims
    }

    pub fn in_episode(&self) -> bool {
        self.episode.is_some()
    }

    /// Gives up the episode in progress (its messages already sent are discarded by the
    /// learner as incomplete).
    pub fn abandon(&mut self) -> bool {
        self.episode.take().is_some()
    }

    /// Starts episode `id` from reset under `policy` acting by `rule` (fixed ε, or sampling).
    pub fn begin(
        &mut self,
        id: u64,
        policy: Rc<Policy>,
        rule: ActionRule,
        lambda_version: u64,
        gamma: f64,
    ) {
        let d = policy.layout.dims;
        self.x.resize(N_AGENTS * d.input_dim(), 0.0);
        self.h.clear();
        self.h.resize(N_AGENTS * d.hidden, 0.0);
        self.env.reset();
        self.episode = Some(Episode {
            id,
            policy,
            rule,
            lambda_version,
            acc: ConstraintAccumulator::new(gamma),
            ret: 0.0,
            outcomes: Vec::new(),
            last: None,
        });
    }

    /// Appends a message with the observation, state and masks before the next round to
    /// `out`, written in place; returns its index.
    fn observe(&mut self, actor_id: u32, episode_id: u64, out: &mut Vec<Transition>) -> usize {
        out.push(Transition::new(
            actor_id,
            episode_id,
            self.env.t(),
            self.dims,
        ));
        let m = out.last_mut().expect("just pushed");
        m.env_index = self.index;
        for a in 0..N_AGENTS {
            self.env.write_obs(a, m.obs_mut(a));
            m.set_avail(a, &self.env.avail_actions(a));
        }
        self.env.write_state(m.state_mut());
        out.len() - 1
    }

    /// Plays one round of the episode in progress and appends its message to `msgs` — and,
    /// if the round ended the episode, the closing message too, and returns the summary.
    ///
    /// # Panics
    /// If no episode is in progress (call [`EnvRunner::begin`] first).
    pub fn step(&mut self, actor_id: u32, msgs: &mut Vec<Transition>) -> Option<Ended> {
        let ep_id = self.episode.as_ref().expect("an episode in progress").id;
        let at = self.observe(actor_id, ep_id, msgs);
        let ep = self.episode.as_mut().expect("an episode in progress");
        let policy = &ep.policy;
        let d = policy.layout.dims;
        let inp = d.input_dim();
        for a in 0..N_AGENTS {
            write_input(
                &d,
                msgs[at].obs(a),
                a,
                ep.last.map(|l| l[a]),
                &mut self.x[a * inp..(a + 1) * inp],
            );
        }
        let env = &self.env;
        let (actions, logp) = policy.act(
            &self.x,
            &mut self.h,
            &mut self.q,
            &mut self.scratch,
            |a| env.avail_actions(a),
            ep.rule,
            &mut self.rng,
        );
        let out = self
            .env
            .step(actions)
            .expect("masked actions are in range and the episode is running");
        let m = &mut msgs[at];
        m.policy_version = policy.version();
        m.lambda_version = ep.lambda_version;
        for (dst, &a) in m.actions.iter_mut().zip(&actions) {
            *dst = a as u8;
        }
        m.logp = logp;
        m.reward = out.reward;
        m.set_flag(flags::ACTIVE, out.active());
        write_outcome(m, &out);
        ep.acc.push(out.jfi, out.active());
        ep.ret += out.reward;
        ep.outcomes.push(out);
        ep.last = Some(actions);
        if !out.done() {
            return None;
        }
        Some(self.close(actor_id, msgs, &out))
    }

    /// Ends the episode whose last round was `out`: appends the closing message (the
    /// observation after the final round, for bootstrapping) to `msgs` and returns the
    /// episode's summary and outcomes.
    fn close(&mut self, actor_id: u32, msgs: &mut Vec<Transition>, out: &StepOutcome) -> Ended {
        let ep = self.episode.take().expect("an episode in progress");
        let at = self.observe(actor_id, ep.id, msgs);
        let m = &mut msgs[at];
        m.policy_version = ep.policy.version();
        m.lambda_version = ep.lambda_version;
        m.flags = flags::LAST;
        write_outcome(m, out);
        let length = ep.outcomes.len() as u32;
        let summary = ep.acc.finish(
            coordinator_actor_id(actor_id),
            ep.id,
            out.jfi,
            out.success,
            ep.ret,
            length,
            ep.lambda_version,
        );
        Ended {
            summary,
            outcomes: ep.outcomes,
        }
    }
}

/// The round's outcome fields a message carries, on both a step's message and the closing one.
pub(crate) fn write_outcome(m: &mut Transition, out: &StepOutcome) {
    m.jfi = out.jfi;
    m.gini = out.gini;
    m.workloads = out.workloads;
    m.set_flag(flags::TERMINATED, out.terminated);
    m.set_flag(flags::TRUNCATED, out.truncated);
    m.set_flag(flags::SUCCESS, out.success);
}
