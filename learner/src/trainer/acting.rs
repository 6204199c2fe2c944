//! Playing one episode with the team's agent network (`Actor::play`, on the one acting
//! rule `fairgne_core::action::act_team` that the actor process uses too).

use crate::replay::EpisodeRecorder;
use fairgne_core::action::act_team;
use fairgne_core::qnet::{AgentLayout, StepScratch, write_input};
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

/// Acting buffers: one agent network unroll for the three agents.
#[derive(Debug, Clone, Default)]
pub struct Actor {
    obs: Vec<f32>,
    x: Vec<f32>,
    h: Vec<f32>,
    q: Vec<f32>,
    scratch: StepScratch<f32>,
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
            for a in 0..N_AGENTS {
                env.write_obs(a, &mut self.obs);
                write_input(
                    &d,
                    &self.obs,
                    a,
                    last.map(|l| l[a]),
                    &mut self.x[a * inp..(a + 1) * inp],
                );
            }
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
}
