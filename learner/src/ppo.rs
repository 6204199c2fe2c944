//! EPyMARL's MAPPO and IPPO update (`ppo_learner.py`; restated in
//! `shared/design/mappo.md` §4), written out the way QMIX's is.
//!
//! - **Policy**: QMIX's agent network (`obs ‖ one_hot(i)` → fc → ReLU → GRUCell → fc),
//!   shared by the agents, read as logits; actions outside the availability mask get
//!   probability exactly 0 (EPyMARL sets their logits to −1e10 before the softmax). The
//!   batched forward and backward through time are QMIX's own (`recurrent::agent_forward`,
//!   `agent_backward*`, on the same packed, time-major batch).
//! - **Critic**: a feed-forward in → H → ReLU → H → ReLU → 1 network evaluated at every
//!   observation step of every agent. MAPPO's (`cv_critic`) reads `state ‖ one_hot(i)`,
//!   IPPO's (`ac_critic`) `obs_i ‖ one_hot(i)`.
//! - **Targets**: n-step returns from a target critic V̄,
//!   `G_t = Σ_{k<n} γ^k r̃_{t+k} + γ^n V̄_{t+n}`, cut at the episode's end, where a terminal
//!   last transition adds nothing and a truncated one adds `γ^{L−t} V̄_L`. (EPyMARL also
//!   bootstraps from V̄ of the batch's last index whether or not the episode terminated,
//!   and from a zero padding state for shorter episodes, `mappo.md` §7 item 1: a bug, not
//!   reproduced.)
//! - **Losses**: critic `Σ m (G − V)² / Σ m`; policy `−Σ m (min(ρA, clip(ρ, 1 ± ε)A) +
//!   c·H) / Σ m` with `ρ = exp(log π(a) − log π_b(a))`, `A = G − V` detached (V before this
//!   epoch's critic step), `log π = ln(p + 1e-10)` and `H = −Σ_a p ln(p + 1e-10)` as
//!   EPyMARL writes them. Sums run over (episode, step, agent) entries with a transition.
//!
//! Everything is generic over [`Real`]: `f32` for training, `f64` for the finite-difference
//! and plain-loops checks (`ppo_tests.rs`). The softmax head is computed in `f64` in both.

use fairgne_core::action::{LOG_EPS, masked_softmax};
use fairgne_core::matrix::{View, ViewMut, add_col_sums, gemm, linear};
use fairgne_core::qnet::{AgentLayout, LayoutBuilder, Tensor, init_uniform};
use fairgne_core::real::Real;
use fairgne_core::rng::Rng;

use crate::recurrent::{
    AgentBack, AgentCache, Batch, Inputs, Packed, agent_backward, agent_backward_input,
    agent_backward_rec, agent_forward,
};

/// What the critic sees (EPyMARL's `critic_type`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CriticKind {
    /// MAPPO's `cv_critic`: V_i(s_t) from `state ‖ one_hot(i)`.
    Central,
    /// IPPO's `ac_critic`: V_i(o_i,t) from `obs_i ‖ one_hot(i)`.
    Local,
}

/// The critic's tensors in its own flat vector (it has its own optimiser).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CriticLayout {
    pub kind: CriticKind,
    /// Input width: (state or observation) + n_agents.
    pub input: usize,
    pub hidden: usize,
    pub fc1_w: Tensor,
    pub fc1_b: Tensor,
    pub fc2_w: Tensor,
    pub fc2_b: Tensor,
    pub fc3_w: Tensor,
    pub fc3_b: Tensor,
}

impl CriticLayout {
    pub fn new(
        kind: CriticKind,
        obs_dim: usize,
        state_dim: usize,
        n_agents: usize,
        hidden: usize,
    ) -> Self {
        let input = n_agents
            + match kind {
                CriticKind::Central => state_dim,
                CriticKind::Local => obs_dim,
            };
        let (i, h) = (input, hidden);
        let mut b = LayoutBuilder::new(0);
        Self {
            kind,
            input,
            hidden,
            fc1_w: b.tensor("critic.fc1.weight", i, h, i),
            fc1_b: b.tensor("critic.fc1.bias", 1, h, i),
            fc2_w: b.tensor("critic.fc2.weight", h, h, h),
            fc2_b: b.tensor("critic.fc2.bias", 1, h, h),
            fc3_w: b.tensor("critic.fc3.weight", h, 1, h),
            fc3_b: b.tensor("critic.fc3.bias", 1, 1, h),
        }
    }
    pub fn tensors(&self) -> [&Tensor; 6] {
        [
            &self.fc1_w,
            &self.fc1_b,
            &self.fc2_w,
            &self.fc2_b,
            &self.fc3_w,
            &self.fc3_b,
        ]
    }
    pub fn len(&self) -> usize {
        self.fc3_b.offset + self.fc3_b.len()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// PyTorch's default `Linear` initialisation.
    pub fn init<T: Real>(&self, rng: &mut Rng) -> Vec<T> {
        let mut p = vec![T::ZERO; self.len()];
        init_uniform(&self.tensors(), &mut p, rng);
        p
    }
}

/// Policy (the agent network, at offset 0 of its own vector) and critic.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PpoLayout {
    pub agent: AgentLayout,
    pub critic: CriticLayout,
    pub state_dim: usize,
}

/// What the losses need besides the batch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PpoLossConfig {
    pub gamma: f64,
    /// n of the n-step returns (`q_nstep`).
    pub nstep: usize,
    /// PPO's ε (`eps_clip`).
    pub eps_clip: f64,
    pub entropy_coef: f64,
}

/// Critic activations over a set of rows.
#[derive(Debug, Clone, Default)]
struct CriticCache<T> {
    h1: Vec<T>,
    h2: Vec<T>,
    v: Vec<T>,
}

/// Reusable buffers of one update (a batch is prepared once, then every epoch reuses it).
#[derive(Debug, Clone, Default)]
pub struct PpoWorkspace<T> {
    pk: Packed<T>,
    /// Each packed episode's number of transitions, and whether its last one is terminal.
    lens: Vec<usize>,
    terminal: Vec<bool>,
    /// Critic inputs: IPPO's `obs ‖ id`, one row per packed agent row of every observation
    /// step; MAPPO's states, one row per (step, episode), shared by its agents (their ids
    /// enter fc1 as rows of its weight, see [`critic_fc1`]).
    cx: Vec<T>,
    /// MAPPO's fc1 applied to the state rows, before the ids and bias are added; its
    /// gradient in backward.
    sp: Vec<T>,
    /// Per agent row with a transition (rows `0..off[T]`): 1, else 0.
    tmask: Vec<T>,
    /// Behaviour log-probability of the action taken, per agent row.
    old_logp: Vec<T>,
    /// n-step targets G and advantages A per agent row (0 without a transition).
    pub returns: Vec<T>,
    pub adv: Vec<T>,
    target: CriticCache<T>,
    online: CriticCache<T>,
    policy: AgentCache<T>,
    dv: Vec<T>,
    dh1: Vec<T>,
    dh2: Vec<T>,
    dq: Vec<T>,
    dh: Vec<T>,
    dgi: Vec<T>,
    dgh: Vec<T>,
    dh_carry: Vec<T>,
    da1: Vec<T>,
    w_hh_t: Vec<T>,
}

/// Scalars of one policy-loss evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PolicyStats {
    pub loss: f64,
    /// Mean entropy of the policy over the entries.
    pub entropy: f64,
    /// Share of entries whose ratio lies outside [1 − ε, 1 + ε].
    pub clip_fraction: f64,
    /// Mean of log π_b − log π (an estimate of KL(π_b ‖ π)).
    pub approx_kl: f64,
    /// Entries (episode, step, agent) with a transition.
    pub entries: f64,
}

fn resize<T: Real>(v: &mut Vec<T>, n: usize) {
    v.resize(n, T::ZERO);
}

impl<T: Real> PpoWorkspace<T> {
    /// Agent row of packed episode `j`, agent `a`, observation step `t`.
    fn row(&self, t: usize, j: usize, a: usize, n: usize) -> usize {
        self.pk.off[t] + j * n + a
    }
}

/// Packs `batch` (rewards already shaped and standardised), builds the critic inputs
/// and gathers the behaviour log-probabilities (`old_logp`, padded layout
/// `(t·B + b)·n + a`).
pub fn prepare<T: Real>(
    layout: &PpoLayout,
    batch: &Batch<T>,
    old_logp: &[T],
    ws: &mut PpoWorkspace<T>,
) {
    let d = layout.agent.dims;
    let (n, na, inp, od) = (d.n_agents, d.n_actions, d.input_dim(), d.obs_dim);
    let s = layout.state_dim;
    let cin = layout.critic.input;
    let b = batch.episodes;
    assert_eq!(
        old_logp.len(),
        batch.steps * b * n,
        "ppo: behaviour log-probs"
    );
    ws.pk.fill(batch, n, na, inp, s, false, 1);
    let tt = ws.pk.steps;
    let b_live = ws.pk.k.first().copied().unwrap_or(0);
    ws.lens.clear();
    ws.lens
        .extend((0..b_live).map(|j| (0..tt).filter(|&t| ws.pk.k[t + 1] > j).count()));
    ws.terminal.clear();
    for j in 0..b_live {
        let l = ws.lens[j];
        let last = l.checked_sub(1).map(|t| ws.pk.moff[t] + j);
        ws.terminal
            .push(last.is_some_and(|m| ws.pk.terminated[m] != T::ZERO));
    }
    let rows = ws.pk.off[tt + 1];
    let width = match layout.critic.kind {
        CriticKind::Central => s,
        CriticKind::Local => cin,
    };
    let cx_rows = match layout.critic.kind {
        CriticKind::Central => rows / n,
        CriticKind::Local => rows,
    };
    ws.cx.clear();
    ws.cx.resize(cx_rows * width, T::ZERO);
    let trows = ws.pk.off[tt];
    ws.tmask.clear();
    ws.tmask.resize(trows, T::ZERO);
    ws.old_logp.clear();
    ws.old_logp.resize(trows, T::ZERO);
    for t in 0..=tt {
        for j in 0..ws.pk.k[t] {
            let e = ws.pk.order[j];
            for a in 0..n {
                let r = ws.row(t, j, a, n);
                match layout.critic.kind {
                    CriticKind::Central if a == 0 => {
                        let (g, m) = (r / n, t * b + e);
                        ws.cx[g * s..(g + 1) * s]
                            .copy_from_slice(&batch.states[m * s..(m + 1) * s]);
                    }
                    CriticKind::Central => {}
                    CriticKind::Local => {
                        let x = &mut ws.cx[r * cin..(r + 1) * cin];
                        x[..od].copy_from_slice(&ws.pk.inputs[r * inp..r * inp + od]);
                        x[od + a] = T::ONE;
                    }
                }
                if t < tt && j < ws.pk.k[t + 1] {
                    ws.tmask[r] = T::ONE;
                    ws.old_logp[r] = old_logp[(t * b + e) * n + a];
                }
            }
        }
    }
}

/// fc1's pre-activation for the first `rows` agent rows into `h1`. MAPPO's input is
/// `state ‖ one_hot(a)` for each of the n agents of a (step, episode): the state's product
/// is done once per (step, episode) (a third of the work) and agent a's id adds row
/// `S + a` of the weight, which is what the one-hot input multiplies out to.
fn critic_fc1<T: Real>(
    cl: &CriticLayout,
    p: &[T],
    x: &[T],
    rows: usize,
    n: usize,
    sp: &mut Vec<T>,
    h1: &mut [T],
) {
    let h = cl.hidden;
    match cl.kind {
        CriticKind::Local => linear(
            View::new(&x[..rows * cl.input], rows, cl.input),
            cl.fc1_w.of(p),
            cl.fc1_b.of(p),
            ViewMut::new(h1, rows, h),
        ),
        CriticKind::Central => {
            let (s, groups) = (cl.input - n, rows / n);
            let w = cl.fc1_w.of(p);
            resize(sp, groups * h);
            gemm(
                T::ONE,
                View::new(&x[..groups * s], groups, s),
                View::new(&w[..s * h], s, h),
                T::ZERO,
                ViewMut::new(sp, groups, h),
            );
            let (ids, b) = (&w[s * h..], cl.fc1_b.of(p));
            for g in 0..groups {
                for a in 0..n {
                    let o = &mut h1[(g * n + a) * h..(g * n + a + 1) * h];
                    let (sp, id) = (&sp[g * h..(g + 1) * h], &ids[a * h..(a + 1) * h]);
                    for k in 0..h {
                        o[k] = sp[k] + id[k] + b[k];
                    }
                }
            }
        }
    }
}

/// The critic over the first `rows` agent rows.
fn critic_forward<T: Real>(
    cl: &CriticLayout,
    p: &[T],
    x: &[T],
    rows: usize,
    n: usize,
    sp: &mut Vec<T>,
    c: &mut CriticCache<T>,
) {
    let h = cl.hidden;
    resize(&mut c.h1, rows * h);
    resize(&mut c.h2, rows * h);
    resize(&mut c.v, rows);
    critic_fc1(cl, p, x, rows, n, sp, &mut c.h1);
    for v in &mut c.h1 {
        *v = v.max(T::ZERO);
    }
    linear(
        View::new(&c.h1, rows, h),
        cl.fc2_w.of(p),
        cl.fc2_b.of(p),
        ViewMut::new(&mut c.h2, rows, h),
    );
    for v in &mut c.h2 {
        *v = v.max(T::ZERO);
    }
    linear(
        View::new(&c.h2, rows, h),
        cl.fc3_w.of(p),
        cl.fc3_b.of(p),
        ViewMut::new(&mut c.v, rows, 1),
    );
}

/// Backward of [`critic_forward`] from `dv` (`rows`) into `g` (overwritten).
#[allow(clippy::too_many_arguments)]
fn critic_backward<T: Real>(
    cl: &CriticLayout,
    p: &[T],
    x: &[T],
    rows: usize,
    n: usize,
    c: &CriticCache<T>,
    dv: &[T],
    scratch: [&mut Vec<T>; 3],
    g: &mut [T],
) {
    let [dh1, dh2, dsp] = scratch;
    let h = cl.hidden;
    g.fill(T::ZERO);
    let dv = View::new(&dv[..rows], rows, 1);
    gemm(
        T::ONE,
        View::new(&c.h2, rows, h).t(),
        dv,
        T::ZERO,
        ViewMut::new(&mut g[cl.fc3_w.range()], h, 1),
    );
    add_col_sums(dv, &mut g[cl.fc3_b.range()]);
    resize(dh2, rows * h);
    gemm(
        T::ONE,
        dv,
        View::new(cl.fc3_w.of(p), h, 1).t(),
        T::ZERO,
        ViewMut::new(dh2, rows, h),
    );
    for (d, &a) in dh2.iter_mut().zip(&c.h2) {
        if a <= T::ZERO {
            *d = T::ZERO;
        }
    }
    gemm(
        T::ONE,
        View::new(&c.h1, rows, h).t(),
        View::new(dh2, rows, h),
        T::ZERO,
        ViewMut::new(&mut g[cl.fc2_w.range()], h, h),
    );
    add_col_sums(View::new(dh2, rows, h), &mut g[cl.fc2_b.range()]);
    resize(dh1, rows * h);
    gemm(
        T::ONE,
        View::new(dh2, rows, h),
        View::new(cl.fc2_w.of(p), h, h).t(),
        T::ZERO,
        ViewMut::new(dh1, rows, h),
    );
    for (d, &a) in dh1.iter_mut().zip(&c.h1) {
        if a <= T::ZERO {
            *d = T::ZERO;
        }
    }
    add_col_sums(View::new(dh1, rows, h), &mut g[cl.fc1_b.range()]);
    critic_fc1_grad(cl, x, rows, n, dh1, dsp, &mut g[cl.fc1_w.range()]);
}

/// fc1's weight gradient `gw` from its output gradient `dh1`: IPPO's local input times
/// `dh1`; MAPPO's state rows once per (step, episode) (the agents' rows summed) and each id
/// row from its agent's rows.
fn critic_fc1_grad<T: Real>(
    cl: &CriticLayout,
    x: &[T],
    rows: usize,
    n: usize,
    dh1: &[T],
    dsp: &mut Vec<T>,
    gw: &mut [T],
) {
    let h = cl.hidden;
    match cl.kind {
        CriticKind::Local => {
            let i = cl.input;
            gemm(
                T::ONE,
                View::new(&x[..rows * i], rows, i).t(),
                View::new(dh1, rows, h),
                T::ZERO,
                ViewMut::new(gw, i, h),
            );
        }
        CriticKind::Central => {
            // The state rows' gradient sums over their agents; id row a sums agent a's rows.
            let (s, groups) = (cl.input - n, rows / n);
            resize(dsp, groups * h);
            let (gs, gids) = gw.split_at_mut(s * h);
            for gr in 0..groups {
                let d = &mut dsp[gr * h..(gr + 1) * h];
                d.fill(T::ZERO);
                for a in 0..n {
                    let src = &dh1[(gr * n + a) * h..(gr * n + a + 1) * h];
                    let gid = &mut gids[a * h..(a + 1) * h];
                    for k in 0..h {
                        d[k] += src[k];
                        gid[k] += src[k];
                    }
                }
            }
            gemm(
                T::ONE,
                View::new(&x[..groups * s], groups, s).t(),
                View::new(dsp, groups, h),
                T::ZERO,
                ViewMut::new(gs, s, h),
            );
        }
    }
}

/// The target critic's values at every observation step, then the n-step targets G
/// for every agent row with a transition (the rewards are the batch's, as prepared).
pub fn compute_returns<T: Real>(
    layout: &PpoLayout,
    target: &[T],
    cfg: &PpoLossConfig,
    ws: &mut PpoWorkspace<T>,
) {
    let n = layout.agent.dims.n_agents;
    let tt = ws.pk.steps;
    let rows = ws.pk.off[tt + 1];
    critic_forward(
        &layout.critic,
        target,
        &ws.cx,
        rows,
        n,
        &mut ws.sp,
        &mut ws.target,
    );
    let trows = ws.pk.off[tt];
    ws.returns.clear();
    ws.returns.resize(trows, T::ZERO);
    let nstep = cfg.nstep.max(1);
    for j in 0..ws.lens.len() {
        let l = ws.lens[j];
        for t in 0..l {
            let end = (t + nstep).min(l);
            let mut disc = 1.0;
            let mut g = 0.0;
            for u in t..end {
                g += disc * ws.pk.rewards[ws.pk.moff[u] + j].to_f64();
                disc *= cfg.gamma;
            }
            for a in 0..n {
                let boot = if t + nstep < l {
                    disc * ws.target.v[ws.row(t + nstep, j, a, n)].to_f64()
                } else if !ws.terminal[j] {
                    disc * ws.target.v[ws.row(l, j, a, n)].to_f64()
                } else {
                    0.0
                };
                let r = ws.row(t, j, a, n);
                ws.returns[r] = T::from_f64(g + boot);
            }
        }
    }
}

/// The critic loss `Σ m (G − V)² / Σ m` with the current critic, and its gradient into
/// `grad` (overwritten) when given. Leaves V for [`advantages`].
pub fn critic_loss_and_grad<T: Real>(
    layout: &PpoLayout,
    params: &[T],
    ws: &mut PpoWorkspace<T>,
    grad: Option<&mut [T]>,
) -> f64 {
    let trows = ws.pk.off[ws.pk.steps];
    let n = layout.agent.dims.n_agents;
    critic_forward(
        &layout.critic,
        params,
        &ws.cx,
        trows,
        n,
        &mut ws.sp,
        &mut ws.online,
    );
    let count: f64 = ws.tmask.iter().map(|m| m.to_f64()).sum();
    let denom = count.max(1.0);
    resize(&mut ws.dv, trows);
    let mut sq = 0.0;
    let two_over = T::from_f64(2.0 / denom);
    for r in 0..trows {
        let delta = (ws.online.v[r] - ws.returns[r]) * ws.tmask[r];
        sq += delta.to_f64() * delta.to_f64();
        ws.dv[r] = two_over * delta;
    }
    if let Some(g) = grad {
        let PpoWorkspace {
            cx,
            sp,
            online,
            dv,
            dh1,
            dh2,
            ..
        } = ws;
        critic_backward(
            &layout.critic,
            params,
            cx,
            trows,
            n,
            online,
            dv,
            [dh1, dh2, sp],
            g,
        );
    }
    sq / denom
}

/// `A = m·(G − V)` from the values of the last [`critic_loss_and_grad`] (EPyMARL takes V
/// before the critic's step of the same epoch); not normalised.
pub fn advantages<T: Real>(ws: &mut PpoWorkspace<T>) {
    let trows = ws.returns.len();
    ws.adv.clear();
    ws.adv
        .extend((0..trows).map(|r| ws.tmask[r] * (ws.returns[r] - ws.online.v[r])));
}

/// The Lagrangian advantage of `ppo.constraint_shaping = "advantage"`:
/// `A ← (A_r − λ·A_c)/(1 + λ)` row by row, `A_c` from a cost critic's workspace prepared on
/// the same batch (OmniSafe PPOLag's `(adv_r − λ·adv_c)/(1 + λ)`: the 1/(1 + λ) keeps the
/// step size from growing with λ).
pub fn lagrangian_advantages<T: Real>(
    ws: &mut PpoWorkspace<T>,
    cost: &PpoWorkspace<T>,
    lambda: f64,
) {
    assert_eq!(ws.adv.len(), cost.adv.len(), "ppo: cost advantages");
    let scale = 1.0 / (1.0 + lambda);
    for (a, &c) in ws.adv.iter_mut().zip(&cost.adv) {
        *a = T::from_f64((a.to_f64() - lambda * c.to_f64()) * scale);
    }
}

/// `H = −Σ p ln(p + 1e-10)` (EPyMARL's entropy term).
pub fn entropy(p: &[f64]) -> f64 {
    -p.iter().map(|&q| q * (q + LOG_EPS).ln()).sum::<f64>()
}

/// One entry of the policy loss: its value (before the 1/Σm), and `d(value)/d logits`
/// written into `dz`. `value = −(min(ρA, clip(ρ)A) + c·H)`.
struct Entry {
    value: f64,
    entropy: f64,
    clipped: bool,
    kl: f64,
}

#[allow(clippy::too_many_arguments)]
fn policy_entry(
    logits: &[f64],
    avail: &[bool],
    action: usize,
    old_logp: f64,
    adv: f64,
    cfg: &PpoLossConfig,
    p: &mut [f64],
    dz: &mut [f64],
) -> Entry {
    masked_softmax(logits, avail, p);
    let pa = p[action];
    let logp = (pa + LOG_EPS).ln();
    let ratio = (logp - old_logp).exp();
    let (lo, hi) = (1.0 - cfg.eps_clip, 1.0 + cfg.eps_clip);
    let clipped_ratio = ratio.clamp(lo, hi);
    let (s1, s2) = (ratio * adv, clipped_ratio * adv);
    let surr = s1.min(s2);
    // d surr / d ratio: the unclipped branch when it is the minimum (ties give the
    // same value either way inside the range), else the clamp's slope (1 inside).
    let dsurr = if s1 <= s2 || (lo..=hi).contains(&ratio) {
        adv
    } else {
        0.0
    };
    let h = entropy(p);
    // d log(p_a + ε) / dz_k = p_a/(p_a + ε) (δ_ak − p_k).
    let dlogp_scale = dsurr * ratio * pa / (pa + LOG_EPS);
    // dH/dp_j = −ln(p_j + ε) − p_j/(p_j + ε); dH/dz_k = p_k (g_k − Σ_j p_j g_j).
    let gbar: f64 = p
        .iter()
        .map(|&q| q * (-(q + LOG_EPS).ln() - q / (q + LOG_EPS)))
        .sum();
    for (k, d) in dz.iter_mut().enumerate() {
        let pk = p[k];
        if !avail[k] && pk == 0.0 {
            *d = 0.0;
            continue;
        }
        let delta = if k == action { 1.0 } else { 0.0 };
        let dlogp = dlogp_scale * (delta - pk);
        let gk = -(pk + LOG_EPS).ln() - pk / (pk + LOG_EPS);
        let dh = pk * (gk - gbar);
        *d = -(dlogp + cfg.entropy_coef * dh);
    }
    Entry {
        value: -(surr + cfg.entropy_coef * h),
        entropy: h,
        clipped: !(lo..=hi).contains(&ratio),
        kl: old_logp - logp,
    }
}

/// The PPO policy loss over the prepared batch with the advantages in `ws.adv`, and its
/// gradient into `grad` (overwritten) when given.
pub fn policy_loss_and_grad<T: Real>(
    layout: &PpoLayout,
    params: &[T],
    cfg: &PpoLossConfig,
    ws: &mut PpoWorkspace<T>,
    grad: Option<&mut [T]>,
) -> PolicyStats {
    let al = &layout.agent;
    let d = al.dims;
    let (n, na, inp) = (d.n_agents, d.n_actions, d.input_dim());
    let xs = Inputs {
        data: &ws.pk.inputs,
        cols: inp,
    };
    agent_forward(al, params, &xs, &ws.pk, &mut ws.policy);
    let tt = ws.pk.steps;
    let trows = ws.pk.off[tt];
    let count: f64 = ws.tmask.iter().map(|m| m.to_f64()).sum();
    let denom = count.max(1.0);
    resize(&mut ws.dq, trows * na);
    ws.dq.fill(T::ZERO);
    let (mut logits, mut p, mut dz) = (vec![0.0; na], vec![0.0; na], vec![0.0; na]);
    let mut stats = PolicyStats {
        entries: count,
        ..PolicyStats::default()
    };
    for t in 0..tt {
        for j in 0..ws.pk.k[t + 1] {
            let m = ws.pk.moff[t] + j;
            for a in 0..n {
                let r = ws.row(t, j, a, n);
                for (z, &q) in logits.iter_mut().zip(&ws.policy.q[r * na..(r + 1) * na]) {
                    *z = q.to_f64();
                }
                let e = policy_entry(
                    &logits,
                    &ws.pk.avail[r * na..(r + 1) * na],
                    ws.pk.actions[m * n + a] as usize,
                    ws.old_logp[r].to_f64(),
                    ws.adv[r].to_f64(),
                    cfg,
                    &mut p,
                    &mut dz,
                );
                stats.loss += e.value;
                stats.entropy += e.entropy;
                stats.clip_fraction += e.clipped as u8 as f64;
                stats.approx_kl += e.kl;
                for (o, &g) in ws.dq[r * na..(r + 1) * na].iter_mut().zip(&dz) {
                    *o = T::from_f64(g / denom);
                }
            }
        }
    }
    stats.loss /= denom;
    stats.entropy /= denom;
    stats.clip_fraction /= denom;
    stats.approx_kl /= denom;
    if let Some(grad) = grad {
        policy_backward(layout, params, ws, grad);
    }
    stats
}

/// The policy's gradient from the logits' `dq` [`policy_loss_and_grad`] left in `ws`: back
/// through fc2 and time, then the recurrence's and the input layers' weights (`grad` is
/// overwritten).
fn policy_backward<T: Real>(
    layout: &PpoLayout,
    params: &[T],
    ws: &mut PpoWorkspace<T>,
    grad: &mut [T],
) {
    let al = &layout.agent;
    let inp = al.dims.input_dim();
    grad.fill(T::ZERO);
    let PpoWorkspace {
        pk,
        policy,
        dq,
        dh,
        dgi,
        dgh,
        dh_carry,
        da1,
        w_hh_t,
        ..
    } = ws;
    let pk = &*pk;
    let mut back = AgentBack {
        dq: &dq[..],
        w_hh_t,
        dh,
        dgi,
        dgh,
        dh_carry,
    };
    let (g_input, g_rest) = grad.split_at_mut(al.w_ih.offset);
    let (g_rec, g_fc2) = g_rest.split_at_mut(al.fc2_w.offset - al.w_ih.offset);
    agent_backward(al, params, pk, policy, &mut back, g_fc2);
    let (dgi, dgh) = (&back.dgi[..], &back.dgh[..]);
    agent_backward_rec(al, pk, policy, dgi, dgh, g_rec);
    let xs = Inputs {
        data: &pk.inputs,
        cols: inp,
    };
    agent_backward_input(al, params, &xs, pk, policy, dgi, da1, g_input);
}
