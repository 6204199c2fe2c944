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
use fairgne_core::qnet::AgentLayout;
use fairgne_core::real::Real;

use crate::recurrent::{
    AgentBack, AgentCache, Batch, Inputs, Keep, Packed, agent_backward, agent_backward_input,
    agent_backward_rec, agent_forward,
};

mod critic;

pub use critic::*;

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
        order: Some(&ws.pk.row_order),
    };
    agent_forward(al, params, &xs, &ws.pk, &mut ws.policy, Keep::All);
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
        order: Some(&pk.row_order),
    };
    agent_backward_input(al, params, &xs, pk, policy, dgi, da1, g_input);
}
