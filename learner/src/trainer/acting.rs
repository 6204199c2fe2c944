//! Playing one episode with the team's agent network (`Actor::play`, on the one acting
//! rule `fairgne_core::action::act_team` that the actor process uses too), and several
//! independent episodes together (`Actor::play_batch`, batched evaluation).

use crate::replay::EpisodeRecorder;
use fairgne_core::action::{act_team, choose_team};
use fairgne_core::qnet::{AgentDims, AgentLayout, StepScratch, agent_step, write_input};
use fairgne_core::rng::Rng;
use fairgne_hospital::{Hospital, N_ACTIONS, N_AGENTS};

use super::*;

/// The outcome of one played episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Played {
    pub ret: f64,
    pub len: u32,
    pub success: bool,
    pub final_jfi: f64,
    /// The per-agent workloads w_T at the end of the episode.
    pub workloads: [u32; N_AGENTS],
}

/// Acting buffers: one agent network unroll for the three agents (or, in `play_batch`,
/// for the three agents of every episode still running).
#[derive(Debug, Clone, Default)]
pub struct Actor {
    obs: Vec<f32>,
    x: Vec<f32>,
    h: Vec<f32>,
    q: Vec<f32>,
    scratch: StepScratch<f32>,
}

/// One episode of a batch in flight: its running return and length, its last actions.
#[derive(Debug, Clone, Copy)]
struct InFlight {
    episode: usize,
    ret: f64,
    len: u32,
    last: Option<[usize; N_AGENTS]>,
}

impl Actor {
    /// Plays one episode from reset, choosing actions by `rule` among the available ones;
    /// `on_round` sees each round's outcome, `rec` records the episode.
    #[allow(clippy::too_many_arguments)]
    pub fn play(
        &mut self,
        env: &mut Hospital,
        layout: &AgentLayout,
        params: &[f32],
        rule: ActionRule,
        rng: &mut Rng,
        mut rec: Option<&mut EpisodeRecorder>,
        mut on_round: impl FnMut(&fairgne_hospital::StepOutcome),
    ) -> Played {
        let d = layout.dims;
        let (od, inp, hd) = (d.obs_dim, d.input_dim(), d.hidden);
        self.obs.resize(od, 0.0);
        self.x.resize(N_AGENTS * inp, 0.0);
        self.h.clear();
        self.h.resize(N_AGENTS * hd, 0.0);
        self.q.resize(N_AGENTS * N_ACTIONS, 0.0);
        env.reset();
        if let Some(r) = rec.as_deref_mut() {
            r.observe(env);
        }
        let mut last: Option<[usize; N_AGENTS]> = None;
        let (mut ret, mut len) = (0.0, 0u32);
        loop {
            team_input(env, &d, last, &mut self.obs, &mut self.x);
            let (acts, logp) = act_team(
                layout,
                params,
                &self.x,
                &mut self.h,
                &mut self.q,
                &mut self.scratch,
                |a| env.avail_actions(a),
                rule,
                rng,
            );
            let out = env
                .step(acts)
                .expect("actions are in range and the episode is running");
            ret += out.reward;
            len += 1;
            on_round(&out);
            if let Some(r) = rec.as_deref_mut() {
                if rule == ActionRule::Sample {
                    r.behaviour_logp(logp);
                }
                r.step(acts, &out);
                r.observe(env);
            }
            last = Some(acts);
            if out.done() {
                return Played {
                    ret,
                    len,
                    success: out.success,
                    final_jfi: out.jfi,
                    workloads: out.workloads,
                };
            }
        }
    }

    /// Plays one episode from reset in each of `envs`, episode `i` choosing by `rule` from
    /// its own stream `rngs[i]`, all of them together: each round is one forward pass of
    /// the agent network over the agents of every episode still running. The network's
    /// rows are independent and each episode draws only from its own stream, so episode
    /// `i`'s outcome is exactly what [`Self::play`] gives for `envs[i]` and `rngs[i]` alone.
    pub fn play_batch(
        &mut self,
        envs: &mut [Hospital],
        layout: &AgentLayout,
        params: &[f32],
        rule: ActionRule,
        rngs: &mut [Rng],
    ) -> Vec<Played> {
        assert_eq!(envs.len(), rngs.len(), "play_batch: one stream per episode");
        let sizes = TeamSizes::of(&layout.dims);
        self.start_batch(envs, &layout.dims, sizes);
        let mut running: Vec<InFlight> = (0..envs.len())
            .map(|episode| InFlight {
                episode,
                ret: 0.0,
                len: 0,
                last: None,
            })
            .collect();
        let mut played = vec![None; envs.len()];
        while !running.is_empty() {
            let rows = running.len() * sizes.x;
            for (slot, e) in running.iter().enumerate() {
                let x = &mut self.x[slot * sizes.x..(slot + 1) * sizes.x];
                team_input(&envs[e.episode], &layout.dims, e.last, &mut self.obs, x);
            }
            let live = running.len();
            agent_step(
                layout,
                params,
                &self.x[..rows],
                &mut self.h[..live * sizes.h],
                &mut self.q[..live * sizes.q],
                &mut self.scratch,
            );
            self.step_round(envs, rule, rngs, sizes, &mut running, &mut played);
        }
        played
            .into_iter()
            .map(|p| p.expect("every episode ends"))
            .collect()
    }

    /// Sizes the buffers for `envs.len()` teams (GRU states zeroed) and resets every env.
    fn start_batch(&mut self, envs: &mut [Hospital], d: &AgentDims, sizes: TeamSizes) {
        let n = envs.len();
        self.obs.resize(d.obs_dim, 0.0);
        self.x.resize(n * sizes.x, 0.0);
        self.h.clear();
        self.h.resize(n * sizes.h, 0.0);
        self.q.resize(n * sizes.q, 0.0);
        for env in envs.iter_mut() {
            env.reset();
        }
    }

    /// One round of every running episode on this round's outputs: actions from the
    /// episode's own stream, the env stepped; an episode that ends goes to `played`, the
    /// others stay in order, their GRU states compacted with them.
    fn step_round(
        &mut self,
        envs: &mut [Hospital],
        rule: ActionRule,
        rngs: &mut [Rng],
        sizes: TeamSizes,
        running: &mut Vec<InFlight>,
        played: &mut [Option<Played>],
    ) {
        let mut kept = 0;
        for slot in 0..running.len() {
            let mut e = running[slot];
            let env = &mut envs[e.episode];
            let q = &self.q[slot * sizes.q..(slot + 1) * sizes.q];
            let (acts, _) = choose_team(q, |a| env.avail_actions(a), rule, &mut rngs[e.episode]);
            let out = env
                .step(acts)
                .expect("actions are in range and the episode is running");
            (e.ret, e.len, e.last) = (e.ret + out.reward, e.len + 1, Some(acts));
            if out.done() {
                played[e.episode] = Some(Played {
                    ret: e.ret,
                    len: e.len,
                    success: out.success,
                    final_jfi: out.jfi,
                    workloads: out.workloads,
                });
            } else {
                running[kept] = e;
                let h = slot * sizes.h..(slot + 1) * sizes.h;
                self.h.copy_within(h, kept * sizes.h);
                kept += 1;
            }
        }
        running.truncate(kept);
    }
}

/// One team's share of the acting buffers: its input, GRU state and output lengths.
#[derive(Debug, Clone, Copy)]
struct TeamSizes {
    x: usize,
    h: usize,
    q: usize,
}

impl TeamSizes {
    fn of(d: &AgentDims) -> Self {
        Self {
            x: N_AGENTS * d.input_dim(),
            h: N_AGENTS * d.hidden,
            q: N_AGENTS * N_ACTIONS,
        }
    }
}

/// One team's agent-network input for this round, agent after agent, into `x`
/// (`N_AGENTS × input_dim`); `obs` is scratch for one observation.
fn team_input(
    env: &Hospital,
    d: &AgentDims,
    last: Option<[usize; N_AGENTS]>,
    obs: &mut [f32],
    x: &mut [f32],
) {
    let inp = d.input_dim();
    for a in 0..N_AGENTS {
        env.write_obs(a, obs);
        write_input(
            d,
            obs,
            a,
            last.map(|l| l[a]),
            &mut x[a * inp..(a + 1) * inp],
        );
    }
}
