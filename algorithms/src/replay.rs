//! Episodes, the episode replay buffer, and batch assembly with reward shaping
//! at sample time.
//!
//! An episode holds T transitions and T + 1 observation steps (like EPyMARL's
//! `EpisodeBatch`): the observation, state and mask *after* the last round are
//! kept so a truncated episode can bootstrap. Rewards are stored raw, with
//! F(w_t), G(w_t) and active_t = Σw_t > 0, so the learner shapes with the
//! newest λ whenever it samples.

use std::sync::atomic::{AtomicU64, Ordering};

use fairgne_core::constraint::Cost;
use fairgne_core::qnet::{AgentDims, write_input};
use fairgne_core::rng::Rng;
use fairgne_hospital::{Hospital, HospitalError, N_ACTIONS, N_AGENTS, Scenario, StepOutcome};

use crate::recurrent::{Batch, Packed, join};

/// One complete episode.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Episode {
    /// Transitions T.
    pub len: usize,
    /// `(T+1) × n × obs_dim`.
    pub obs: Vec<f32>,
    /// `(T+1) × state_dim`.
    pub state: Vec<f32>,
    /// `(T+1) × n × A`.
    pub avail: Vec<bool>,
    /// `T × n`.
    pub actions: Vec<u8>,
    /// Raw team reward r_t, F(w_t), G(w_t), Σw_t > 0 after each round.
    pub reward: Vec<f64>,
    pub jfi: Vec<f64>,
    pub gini: Vec<f64>,
    pub active: Vec<bool>,
    /// The last round reached the goal (otherwise the episode was truncated).
    pub terminated: bool,
    /// `T × n` log-probabilities of the actions under the policy that chose them
    /// (MAPPO/IPPO; empty for QMIX's ε-greedy episodes).
    pub logp: Vec<f32>,
}

/// Builds an [`Episode`] while it is played.
#[derive(Debug, Clone)]
pub struct EpisodeRecorder {
    ep: Episode,
    obs_dim: usize,
    state_dim: usize,
}

impl EpisodeRecorder {
    pub fn new(scenario: &Scenario) -> Self {
        let ep = Episode::default();
        Self {
            ep,
            obs_dim: scenario.obs_dim(),
            state_dim: scenario.state_dim(),
        }
    }

    /// Records the environment's current observation step.
    pub fn observe(&mut self, env: &Hospital) {
        let e = &mut self.ep;
        let o = e.obs.len();
        e.obs.resize(o + N_AGENTS * self.obs_dim, 0.0);
        for a in 0..N_AGENTS {
            env.write_obs(
                a,
                &mut e.obs[o + a * self.obs_dim..o + (a + 1) * self.obs_dim],
            );
            e.avail.extend_from_slice(&env.avail_actions(a));
        }
        let s = e.state.len();
        e.state.resize(s + self.state_dim, 0.0);
        env.write_state(&mut e.state[s..]);
    }

    /// Records the behaviour policy's log-probabilities of the round's actions (before
    /// [`EpisodeRecorder::step`]).
    pub fn behaviour_logp(&mut self, logp: [f32; N_AGENTS]) {
        self.ep.logp.extend_from_slice(&logp);
    }

    /// Records one round's actions and outcome.
    pub fn step(&mut self, actions: [usize; N_AGENTS], out: &StepOutcome) {
        let e = &mut self.ep;
        e.len += 1;
        e.actions.extend(actions.iter().map(|&a| a as u8));
        e.reward.push(out.reward);
        e.jfi.push(out.jfi);
        e.gini.push(out.gini);
        e.active.push(out.active());
        e.terminated = out.terminated;
    }

    pub fn finish(self) -> Episode {
        debug_assert_eq!(self.ep.state.len(), (self.ep.len + 1) * self.state_dim);
        self.ep
    }
}

impl Episode {
    /// Re-plays recorded actions through the (deterministic) simulator: how a
    /// checkpoint restores the replay buffer from a few bytes per round.
    pub fn replay(scenario: &Scenario, actions: &[u8]) -> Result<Self, HospitalError> {
        let mut env = Hospital::new(*scenario)?;
        let mut rec = EpisodeRecorder::new(scenario);
        rec.observe(&env);
        for round in actions.chunks_exact(N_AGENTS) {
            let mut acts = [0usize; N_AGENTS];
            for (a, &u) in acts.iter_mut().zip(round) {
                *a = u as usize;
            }
            let out = env.step(acts)?;
            rec.step(acts, &out);
            rec.observe(&env);
        }
        Ok(rec.finish())
    }
}

/// Reward shaping applied when a batch is assembled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shaper {
    None,
    /// r − λ·G(w_t)·active_t
    Gini {
        lambda: f64,
    },
    /// r − λ·c_t, c_t the constraint's cost of the round (`constraint::Cost::step`; the
    /// paper's: (τ − F(w_t))·active_t)
    FairGne {
        lambda: f64,
        cost: Cost,
    },
    /// r − λ·max(0, c_t) (diagnostic: only the violation is charged)
    FairGnePenalty {
        lambda: f64,
        cost: Cost,
    },
}

impl Shaper {
    /// The shaped reward of one round (`last`: the episode's last transition, where a
    /// terminal cost is charged).
    pub fn shape(&self, r: f64, jfi: f64, gini: f64, active: bool, last: bool) -> f64 {
        let act = if active { 1.0 } else { 0.0 };
        match *self {
            Shaper::None => r,
            Shaper::Gini { lambda } => r - lambda * gini * act,
            Shaper::FairGne { lambda, cost } => r - lambda * cost.step(jfi, active, last),
            Shaper::FairGnePenalty { lambda, cost } => {
                r - lambda * cost.step(jfi, active, last).max(0.0)
            }
        }
    }

    /// The constraint's cost of a round with λ = 1 (what a cost critic learns), 0 for
    /// shapings without a dual.
    pub fn cost(&self, jfi: f64, active: bool, last: bool) -> f64 {
        match *self {
            Shaper::FairGne { cost, .. } => cost.step(jfi, active, last),
            Shaper::FairGnePenalty { cost, .. } => cost.step(jfi, active, last).max(0.0),
            Shaper::None | Shaper::Gini { .. } => 0.0,
        }
    }
}

/// Episodic constraint shaping (MAPPO/IPPO, `ppo.constraint_shaping = "episodic"`): the
/// discounted sum of the stepwise charges, `Σ_t γ^t (r_t − shaper.shape(r_t))` = `Σ_t γ^t
/// λ·c_t`, is subtracted once from each episode's last reward in `out` (assembled with
/// `Shaper::None`). With γ the dual's discount this is λ times the episode's discounted
/// constraint cost, the quantity the dual step (eq. 13) reads.
pub fn charge_episodic(episodes: &[&Episode], shaper: Shaper, gamma: f64, out: &mut Batch<f32>) {
    let b = out.episodes;
    for (e, ep) in episodes.iter().enumerate() {
        let Some(last) = ep.len.checked_sub(1) else {
            continue;
        };
        let mut disc = 1.0;
        let mut charge = 0.0;
        for t in 0..ep.len {
            let r = ep.reward[t];
            let shaped = shaper.shape(r, ep.jfi[t], ep.gini[t], ep.active[t], t == last);
            charge += disc * (r - shaped);
            disc *= gamma;
        }
        let m = last * b + e;
        out.rewards[m] = (out.rewards[m] as f64 - charge) as f32;
    }
}

/// The constraint's cost c_t of every transition (λ = 1, `Shaper::cost`) in a batch's padded
/// layout `t·B + b` (0 on padding): what a cost critic learns.
pub fn costs(episodes: &[&Episode], shaper: Shaper, out: &mut Vec<f32>) {
    let b = episodes.len();
    let tt = episodes.iter().map(|e| e.len).max().unwrap_or(0);
    out.clear();
    out.resize(tt * b, 0.0);
    for (e, ep) in episodes.iter().enumerate() {
        for t in 0..ep.len {
            out[t * b + e] = shaper.cost(ep.jfi[t], ep.active[t], t + 1 == ep.len) as f32;
        }
    }
}

/// The episodes' behaviour log-probabilities in a batch's padded layout `(t·B + b)·n + a`
/// (0 on padding). Every episode must carry them (played with [`ActionRule::Sample`]).
///
/// [`ActionRule::Sample`]: fairgne_core::action::ActionRule::Sample
pub fn behaviour_logp(episodes: &[&Episode], out: &mut Vec<f32>) {
    let b = episodes.len();
    let tt = episodes.iter().map(|e| e.len).max().unwrap_or(0);
    out.clear();
    out.resize(tt * b * N_AGENTS, 0.0);
    for (e, ep) in episodes.iter().enumerate() {
        assert_eq!(
            ep.logp.len(),
            ep.len * N_AGENTS,
            "a policy-gradient episode carries one log-probability per agent and round"
        );
        for t in 0..ep.len {
            let dst = (t * b + e) * N_AGENTS;
            out[dst..dst + N_AGENTS].copy_from_slice(&ep.logp[t * N_AGENTS..(t + 1) * N_AGENTS]);
        }
    }
}

/// A ring buffer of whole episodes.
#[derive(Debug, Clone)]
pub struct ReplayBuffer {
    capacity: usize,
    episodes: Vec<Episode>,
    /// Each slot's [`ReplayBuffer::key`].
    keys: Vec<u64>,
    /// Slot the next episode overwrites once the buffer is full.
    next: usize,
}

/// The next episode key, process-wide (so two buffers never share one).
static NEXT_KEY: AtomicU64 = AtomicU64::new(0);

fn fresh_key() -> u64 {
    NEXT_KEY.fetch_add(1, Ordering::Relaxed)
}

impl ReplayBuffer {
    pub fn new(capacity: usize) -> Self {
        assert!(capacity > 0, "replay capacity must be positive");
        Self {
            capacity,
            episodes: Vec::with_capacity(capacity.min(1 << 16)),
            keys: Vec::with_capacity(capacity.min(1 << 16)),
            next: 0,
        }
    }
    pub fn len(&self) -> usize {
        self.episodes.len()
    }
    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    pub fn next_slot(&self) -> usize {
        self.next
    }
    pub fn get(&self, i: usize) -> &Episode {
        &self.episodes[i]
    }
    /// Slot `i`'s episode's key: given at its push, never given again in this process, so
    /// the same key is the same episode (what the QMIX learner's target memo goes by). Not
    /// checkpointed: a restored buffer's episodes get fresh keys.
    pub fn key(&self, i: usize) -> u64 {
        self.keys[i]
    }
    /// Inserts, overwriting the oldest episode once full.
    pub fn push(&mut self, ep: Episode) {
        if self.episodes.len() < self.capacity {
            self.episodes.push(ep);
            self.keys.push(fresh_key());
        } else {
            self.episodes[self.next] = ep;
            self.keys[self.next] = fresh_key();
        }
        self.next = (self.next + 1) % self.capacity;
    }
    /// `k` distinct slots, uniformly (EPyMARL's `uniform_sample` without replacement).
    pub fn sample(&self, rng: &mut Rng, k: usize) -> Vec<usize> {
        rng.sample_without_replacement(self.episodes.len(), k)
    }
    /// Rebuilds a buffer from its slots' recorded actions (checkpoint restore).
    pub fn restore(capacity: usize, next: usize, slots: Vec<Episode>) -> Self {
        Self {
            capacity,
            keys: slots.iter().map(|_| fresh_key()).collect(),
            episodes: slots,
            next,
        }
    }
}

/// Assembles a training batch (time-major, padded to the longest episode) and
/// shapes the rewards with `shaper`. Padding steps have zero inputs and only
/// noop available (so the argmax is defined) and mask 0.
pub fn assemble(
    dims: &AgentDims,
    state_dim: usize,
    episodes: &[&Episode],
    shaper: Shaper,
    truncation_as_terminal: bool,
    out: &mut Batch<f32>,
) {
    let (n, na, od) = (dims.n_agents, dims.n_actions, dims.obs_dim);
    debug_assert_eq!((n, na), (N_AGENTS, N_ACTIONS));
    let inp = dims.input_dim();
    let b = episodes.len();
    let tt = episodes.iter().map(|e| e.len).max().unwrap_or(0);
    let t1 = tt + 1;
    out.episodes = b;
    out.steps = tt;
    out.inputs.clear();
    out.inputs.resize(t1 * b * n * inp, 0.0);
    out.states.clear();
    out.states.resize(t1 * b * state_dim, 0.0);
    out.avail.clear();
    out.avail.resize(t1 * b * n * na, false);
    out.actions.clear();
    out.actions.resize(tt * b * n, 0);
    for v in [&mut out.rewards, &mut out.terminated, &mut out.mask] {
        v.clear();
        v.resize(tt * b, 0.0);
    }
    for (e, ep) in episodes.iter().enumerate() {
        for t in 0..t1 {
            let row0 = (t * b + e) * n;
            if t <= ep.len {
                for a in 0..n {
                    let row = row0 + a;
                    let obs = &ep.obs[(t * n + a) * od..(t * n + a + 1) * od];
                    let last = if t > 0 {
                        Some(ep.actions[(t - 1) * n + a] as usize)
                    } else {
                        None
                    };
                    write_input(
                        dims,
                        obs,
                        a,
                        last,
                        &mut out.inputs[row * inp..(row + 1) * inp],
                    );
                    out.avail[row * na..(row + 1) * na]
                        .copy_from_slice(&ep.avail[(t * n + a) * na..(t * n + a + 1) * na]);
                }
                let m = t * b + e;
                out.states[m * state_dim..(m + 1) * state_dim]
                    .copy_from_slice(&ep.state[t * state_dim..(t + 1) * state_dim]);
            } else {
                for a in 0..n {
                    out.avail[(row0 + a) * na] = true;
                }
            }
            if t < ep.len {
                let m = t * b + e;
                for a in 0..n {
                    out.actions[row0 + a] = ep.actions[t * n + a] as u32;
                }
                (out.rewards[m], out.terminated[m]) =
                    reward_and_end(ep, t, shaper, truncation_as_terminal);
                out.mask[m] = 1.0;
            }
        }
    }
}

/// Transition t's shaped reward r̃_t and its `terminated` flag (1 at the last transition
/// when the episode reached the goal, or at a time limit taken as terminal).
fn reward_and_end(
    ep: &Episode,
    t: usize,
    shaper: Shaper,
    truncation_as_terminal: bool,
) -> (f32, f32) {
    let last = t + 1 == ep.len;
    let r = shaper.shape(ep.reward[t], ep.jfi[t], ep.gini[t], ep.active[t], last) as f32;
    let end = last && (ep.terminated || truncation_as_terminal);
    (r, if end { 1.0 } else { 0.0 })
}

/// [`assemble`] and `Packed::fill` in one pass: the sampled episodes straight into `pk`,
/// without the padded batch between them (its zeroed padding and a second copy of every
/// input). The same arrays as packing the assembled batch (`packing_episodes_directly_…`).
pub(crate) fn pack_episodes(
    pk: &mut Packed<f32>,
    dims: &AgentDims,
    state_dim: usize,
    episodes: &[&Episode],
    shaper: Shaper,
    truncation_as_terminal: bool,
    threads: usize,
) {
    let n = dims.n_agents;
    let lens: Vec<usize> = episodes.iter().map(|e| e.len).collect();
    pk.set_shape(&lens, n);
    let tt = pk.steps;
    let Packed {
        order,
        k,
        inputs,
        avail,
        states_cur,
        states_next,
        actions,
        rewards,
        terminated,
        padded_index,
        ..
    } = pk;
    let (order, k) = (&order[..], &k[..]);
    // Agent rows on one thread, mixer rows on the other (disjoint buffers).
    join(
        threads,
        || pack_agent_rows(dims, episodes, order, k, tt, inputs, avail),
        || {
            for v in [
                &mut *states_cur,
                &mut *states_next,
                &mut *rewards,
                &mut *terminated,
            ] {
                v.clear();
            }
            actions.clear();
            padded_index.clear();
            let b = episodes.len();
            for t in 0..tt {
                for &e in &order[..k[t + 1]] {
                    let ep = episodes[e];
                    let s = |t: usize| &ep.state[t * state_dim..(t + 1) * state_dim];
                    states_cur.extend_from_slice(s(t));
                    states_next.extend_from_slice(s(t + 1));
                    actions.extend(ep.actions[t * n..(t + 1) * n].iter().map(|&u| u32::from(u)));
                    let (r, end) = reward_and_end(ep, t, shaper, truncation_as_terminal);
                    rewards.push(r);
                    terminated.push(end);
                    padded_index.push(t * b + e);
                }
            }
        },
    );
}

/// [`pack_episodes`]' agent rows: each live (step, episode) pair's n inputs (obs ‖ id
/// [‖ last action]) and available actions, step by step.
fn pack_agent_rows(
    dims: &AgentDims,
    episodes: &[&Episode],
    order: &[usize],
    k: &[usize],
    tt: usize,
    inputs: &mut Vec<f32>,
    avail: &mut Vec<bool>,
) {
    let (n, na, od, inp) = (
        dims.n_agents,
        dims.n_actions,
        dims.obs_dim,
        dims.input_dim(),
    );
    inputs.clear();
    avail.clear();
    for t in 0..=tt {
        for &e in &order[..k[t]] {
            let ep = episodes[e];
            for a in 0..n {
                let obs = &ep.obs[(t * n + a) * od..(t * n + a + 1) * od];
                let last = (t > 0).then(|| usize::from(ep.actions[(t - 1) * n + a]));
                let start = inputs.len();
                inputs.resize(start + inp, 0.0);
                write_input(dims, obs, a, last, &mut inputs[start..]);
                avail.extend_from_slice(&ep.avail[(t * n + a) * na..(t * n + a + 1) * na]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny_dims() -> AgentDims {
        AgentDims {
            obs_dim: 2,
            n_agents: N_AGENTS,
            n_actions: N_ACTIONS,
            hidden: 4,
            last_action: false,
        }
    }

    fn tiny_episode(len: usize, tag: f32) -> Episode {
        Episode {
            len,
            obs: vec![tag; (len + 1) * N_AGENTS * 2],
            state: vec![tag; (len + 1) * 6],
            avail: vec![true; (len + 1) * N_AGENTS * N_ACTIONS],
            actions: (0..len * N_AGENTS).map(|i| (i % N_ACTIONS) as u8).collect(),
            reward: vec![1.0; len],
            jfi: vec![0.5; len],
            gini: vec![0.25; len],
            active: (0..len).map(|t| t > 0).collect(),
            terminated: true,
            logp: Vec::new(),
        }
    }

    #[test]
    fn sampling_is_without_replacement_and_uniform() {
        let mut buf = ReplayBuffer::new(10);
        for i in 0..10 {
            buf.push(tiny_episode(1, i as f32));
        }
        let mut rng = Rng::seed_from_u64(9);
        let mut counts = [0u32; 10];
        for _ in 0..2000 {
            let mut s = buf.sample(&mut rng, 4);
            assert_eq!(s.len(), 4);
            for &i in &s {
                counts[i] += 1;
            }
            s.sort_unstable();
            s.dedup();
            assert_eq!(s.len(), 4, "a slot was drawn twice in one batch");
        }
        // Each slot is in a batch with probability 4/10: 800 of 2000 expected.
        assert!(
            counts.iter().all(|&c| (700..900).contains(&c)),
            "{counts:?}"
        );
        // A full batch of the whole buffer is a permutation.
        let mut all = buf.sample(&mut rng, 10);
        all.sort_unstable();
        assert_eq!(all, (0..10).collect::<Vec<_>>());
    }

    #[test]
    fn full_buffer_overwrites_the_oldest_episode() {
        let mut buf = ReplayBuffer::new(3);
        for i in 0..5 {
            buf.push(tiny_episode(1, i as f32));
        }
        assert_eq!(buf.len(), 3);
        let tags: Vec<f32> = (0..3).map(|i| buf.get(i).obs[0]).collect();
        assert_eq!(tags, [3.0, 4.0, 2.0]);
        assert_eq!(buf.next_slot(), 2);
    }

    /// Episodes of mixed lengths (ties included) with distinct values everywhere.
    fn varied_episodes(rng: &mut Rng) -> Vec<Episode> {
        [7usize, 3, 7, 1, 5, 3]
            .iter()
            .enumerate()
            .map(|(e, &len)| {
                let mut ep = tiny_episode(len, e as f32);
                for v in ep.obs.iter_mut().chain(&mut ep.state) {
                    *v = rng.next_f32();
                }
                for v in &mut ep.avail {
                    *v = rng.next_f64() < 0.6;
                }
                for r in &mut ep.reward {
                    *r = rng.next_f64();
                }
                ep.terminated = e % 2 == 0;
                ep
            })
            .collect()
    }

    /// Packing sampled episodes directly gives the arrays of packing their assembled batch,
    /// with and without the last action in the inputs, terminal or not at the time limit.
    #[test]
    fn packing_episodes_directly_equals_packing_their_assembled_batch() {
        let mut rng = Rng::seed_from_u64(4);
        let eps = varied_episodes(&mut rng);
        let refs: Vec<&Episode> = eps.iter().collect();
        let shaper = Shaper::Gini { lambda: 2.0 };
        for (last_action, truncation_as_terminal) in [(false, true), (true, false)] {
            let dims = AgentDims {
                last_action,
                ..tiny_dims()
            };
            let mut batch = Batch::default();
            assemble(&dims, 6, &refs, shaper, truncation_as_terminal, &mut batch);
            let mut want = Packed::default();
            want.fill(&batch, N_AGENTS, N_ACTIONS, dims.input_dim(), 6, false, 1);
            for threads in [1, 2] {
                let mut got = Packed::default();
                pack_episodes(
                    &mut got,
                    &dims,
                    6,
                    &refs,
                    shaper,
                    truncation_as_terminal,
                    threads,
                );
                assert_eq!(
                    (&got.order, got.steps, &got.k, &got.off, &got.moff),
                    (&want.order, want.steps, &want.k, &want.off, &want.moff)
                );
                assert_eq!((&got.inputs, &got.avail), (&want.inputs, &want.avail));
                assert_eq!(
                    (&got.states_cur, &got.states_next, &got.actions),
                    (&want.states_cur, &want.states_next, &want.actions)
                );
                assert_eq!(
                    (&got.rewards, &got.terminated, &got.padded_index),
                    (&want.rewards, &want.terminated, &want.padded_index)
                );
                assert_eq!(
                    (&got.row_order, &got.transition_order),
                    (&want.row_order, &want.transition_order)
                );
            }
        }
    }

    #[test]
    fn assembly_pads_shapes_and_marks_terminals() {
        let dims = tiny_dims();
        let long = tiny_episode(3, 1.0);
        let mut short = tiny_episode(1, 2.0);
        short.terminated = false; // truncated
        let mut b = Batch::default();
        let shaper = Shaper::FairGne {
            lambda: 2.0,
            cost: Cost::stepwise(0.85),
        };
        assemble(&dims, 6, &[&long, &short], shaper, false, &mut b);
        assert_eq!((b.episodes, b.steps), (2, 3));
        // t=0 is inactive (Σw = 0): no penalty; t=1: 1 − 2·(0.85 − 0.5) = 0.3.
        assert_eq!(b.rewards[0], 1.0);
        assert!((b.rewards[2] - 0.3).abs() < 1e-6);
        assert_eq!(b.mask, [1.0, 1.0, 1.0, 0.0, 1.0, 0.0]);
        // The long episode terminated at its last step; the short one was truncated.
        assert_eq!(b.terminated, [0.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        let mut bt = Batch::default();
        assemble(&dims, 6, &[&long, &short], shaper, true, &mut bt);
        assert_eq!(bt.terminated, [0.0, 1.0, 0.0, 0.0, 1.0, 0.0]);
        // Inputs: obs ‖ agent one-hot; the short episode's s_1 is stored, s_2.. are padding.
        let inp = dims.input_dim();
        let row = |t: usize, e: usize, a: usize| ((t * 2 + e) * N_AGENTS + a) * inp;
        assert_eq!(
            &b.inputs[row(1, 1, 2)..row(1, 1, 2) + inp],
            &[2.0, 2.0, 0.0, 0.0, 1.0]
        );
        assert!(
            b.inputs[row(2, 1, 0)..row(2, 1, 0) + inp]
                .iter()
                .all(|&x| x == 0.0)
        );
        let pad_avail = &b.avail[(2 * 2 + 1) * N_AGENTS * N_ACTIONS..][..N_ACTIONS];
        assert!(pad_avail[0] && pad_avail[1..].iter().all(|&x| !x));
        let pen = Shaper::FairGnePenalty {
            lambda: 2.0,
            cost: Cost::stepwise(0.85),
        };
        assert!((pen.shape(1.0, 0.5, 0.0, true, false) - 0.3).abs() < 1e-12);
        assert_eq!(
            pen.shape(1.0, 0.95, 0.0, true, false),
            1.0,
            "no bonus above tau"
        );
        assert!(
            (Shaper::FairGne {
                lambda: 2.0,
                cost: Cost::stepwise(0.85),
            }
            .shape(1.0, 0.95, 0.0, true, false)
                - 1.2)
                .abs()
                < 1e-12
        );
        let gini = Shaper::Gini { lambda: 10.0 };
        assert!((gini.shape(1.0, 0.5, 0.25, true, false) + 1.5).abs() < 1e-12);
        assert_eq!(gini.shape(1.0, 0.5, 0.25, false, false), 1.0);
    }

    /// The terminal costs and the idle rule by hand, through batch assembly: λ = 2, τ = 0.8,
    /// episodes of 3 rounds (F = 0.5, active from round 1 on) and of 2 idle rounds.
    #[test]
    fn terminal_costs_and_idle_rounds_are_charged_as_configured() {
        use fairgne_core::constraint::{CostKind, IdleRule};
        let dims = tiny_dims();
        let worked = tiny_episode(3, 0.5);
        let mut idle = tiny_episode(2, 0.25);
        idle.active = vec![false; 2];
        idle.jfi = vec![1.0; 2];
        let eps = [&worked, &idle];
        let shaped = |kind, idle_rule| {
            let cost = Cost {
                kind,
                idle: idle_rule,
                tau: 0.8,
                delta: 0.1,
            };
            let mut b = Batch::default();
            let shaper = Shaper::FairGne { lambda: 2.0, cost };
            assemble(&dims, 6, &eps, shaper, true, &mut b);
            let mut c = Vec::new();
            costs(&eps, shaper, &mut c);
            // Time-major t·B + e; episode 1 ends at t = 1, t = 2 is its padding.
            (b.rewards.iter().map(|&r| r as f64).collect::<Vec<_>>(), c)
        };
        let close = |got: &[f64], want: [f64; 6]| {
            for (g, w) in got.iter().zip(want) {
                assert!((g - w).abs() < 1e-6, "{got:?} vs {want:?}");
            }
        };
        // Terminal, idle free: τ − F at each last transition only; the idle end has F = 1.
        let (r, c) = shaped(CostKind::Terminal, IdleRule::Free);
        close(
            &r,
            [1.0, 1.0, 1.0, 1.0 - 2.0 * (0.8 - 1.0), 1.0 - 2.0 * 0.3, 0.0],
        );
        assert_eq!(c.len(), 6);
        close(
            &c.iter().map(|&x| x as f64).collect::<Vec<_>>(),
            [0.0, 0.0, 0.0, -0.2, 0.3, 0.0],
        );
        // Terminal, idle violation: the idle end is charged τ − 0.
        let (r, _) = shaped(CostKind::Terminal, IdleRule::Violation);
        close(&r, [1.0, 1.0, 1.0, 1.0 - 1.6, 0.4, 0.0]);
        // Chance δ = 0.1: 1[F < τ] − δ, and F(0) = 1 ≥ τ unless idle counts.
        let (r, _) = shaped(CostKind::Chance, IdleRule::Free);
        close(&r, [1.0, 1.0, 1.0, 1.0 + 0.2, 1.0 - 1.8, 0.0]);
        let (r, _) = shaped(CostKind::Chance, IdleRule::Violation);
        close(&r, [1.0, 1.0, 1.0, 1.0 - 1.8, 1.0 - 1.8, 0.0]);
        // Stepwise with idle violation: every idle round costs λτ.
        let (r, _) = shaped(CostKind::Stepwise, IdleRule::Violation);
        close(&r, [1.0 - 1.6, 1.0 - 1.6, 0.4, 1.0 - 1.6, 0.4, 0.0]);
        // The paper's: idle rounds free.
        let (r, _) = shaped(CostKind::Stepwise, IdleRule::Free);
        close(&r, [1.0, 1.0, 0.4, 1.0, 0.4, 0.0]);
    }

    /// Episodic shaping by hand: episode of 3 rounds, F = 0.5, active from round 1 on
    /// (`tiny_episode`), λ = 2, τ = 0.8, γ = 0.5: the charge is
    /// λ(τ − F)·(γ¹ + γ²) = 2·0.3·0.75 = 0.45, taken once from the last reward.
    #[test]
    fn episodic_charge_is_the_discounted_stepwise_charge_on_the_last_reward() {
        let dims = tiny_dims();
        let (a, b) = (tiny_episode(3, 0.5), tiny_episode(2, 0.25));
        let eps = [&a, &b];
        let mut batch = Batch::default();
        assemble(&dims, 6, &eps, Shaper::None, true, &mut batch);
        let raw = batch.rewards.clone();
        let shaper = Shaper::FairGne {
            lambda: 2.0,
            cost: Cost::stepwise(0.8),
        };
        charge_episodic(&eps, shaper, 0.5, &mut batch);
        // Batch is time-major (t·B + e): episode 0 ends at t = 2, episode 1 at t = 1.
        let want = |t: usize, e: usize| match (t, e) {
            (2, 0) => 1.0 - 0.45,
            (1, 1) => 1.0 - 2.0 * 0.3 * 0.5,
            _ => raw[t * 2 + e] as f64,
        };
        for t in 0..3 {
            for e in 0..2 {
                let got = batch.rewards[t * 2 + e] as f64;
                assert!((got - want(t, e)).abs() < 1e-6, "t {t} e {e}: {got}");
            }
        }
        // The behaviour log-probs land in the same padded layout, zeros on padding.
        let mut a = a;
        a.logp = (0..9).map(|i| i as f32).collect();
        let mut b = b;
        b.logp = (0..6).map(|i| 10.0 + i as f32).collect();
        let mut logp = Vec::new();
        behaviour_logp(&[&a, &b], &mut logp);
        assert_eq!(logp.len(), 3 * 2 * N_AGENTS);
        assert_eq!(&logp[..6], &[0.0, 1.0, 2.0, 10.0, 11.0, 12.0]);
        assert_eq!(&logp[12..], &[6.0, 7.0, 8.0, 0.0, 0.0, 0.0]);
    }
}
