//! EPyMARL's QMIX loss and its gradient, written out for this one architecture.
//!
//! Why hand-written: a QMIX update at the task's shapes (32 episodes × 51 steps
//! × 3 agents) is ~1.7 GFLOP of small matmuls; candle and burn spent 75–113 ms
//! on it (per-op overhead and autograd bookkeeping, `stack.md`) against ~18 ms
//! of matmul work. Here every feed-forward layer runs over all timesteps in one
//! gemm, the GRU recurrence does one gemm per step over all episodes × agents,
//! and backward reuses the forward's activations. The naive f64 reference in
//! `reference.rs` and finite differences (tests below) keep it honest.
//!
//! The agent network's batched forward/backward is `recurrent.rs` (shared with PPO), the
//! mixer `mixer.rs`; this file is the loss in four named phases: `forward`, `gather_q`,
//! `td_loss`, `backward`.
//!
//! Data layout: time-major. Agent rows are `(t·B + b)·n + a`, mixer rows are
//! `t·B + b`; `T` is the number of transitions (the batch is padded to its
//! longest episode), so observations have `T + 1` steps.

use fairgne_core::matrix::{View, add_col_sums};
use fairgne_core::qnet::{AgentDims, AgentLayout, Tensor, init_uniform};
use fairgne_core::real::Real;
use fairgne_core::rng::Rng;

use crate::mixer::{
    HyperCache, MixerDims, MixerLayout, hyper_backward, hyper_forward, hyper_input_grad, mix,
    mix_backward, shift_mixer,
};
use crate::recurrent::{
    AgentBack, AgentCache, Batch, Keep, Packed, agent_backward, agent_backward_input,
    agent_backward_rec, agent_forward, join, resize,
};
use crate::target_memo::TargetMemo;

/// The whole QMIX parameter vector: agent network first (so actors can take
/// the prefix `[0, agent.len())`), then the mixer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct QmixLayout {
    pub agent: AgentLayout,
    pub mixer: MixerLayout,
}

impl QmixLayout {
    pub fn new(
        agent: AgentDims,
        mixer_embed: usize,
        hypernet_embed: usize,
        state_dim: usize,
    ) -> Self {
        let agent = AgentLayout::new(agent, 0);
        let mixer = MixerLayout::new(
            MixerDims {
                n_agents: agent.dims.n_agents,
                state_dim,
                embed: mixer_embed,
                hypernet: hypernet_embed,
            },
            agent.end(),
        );
        Self { agent, mixer }
    }
    pub fn len(&self) -> usize {
        self.mixer.end()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn tensors(&self) -> Vec<&Tensor> {
        self.agent
            .tensors()
            .into_iter()
            .chain(self.mixer.tensors())
            .collect()
    }
    /// PyTorch-default initialisation of every tensor.
    pub fn init<T: Real>(&self, rng: &mut Rng) -> Vec<T> {
        let mut p = vec![T::ZERO; self.len()];
        init_uniform(&self.tensors(), &mut p, rng);
        p
    }
}

/// What the loss needs besides the batch.
#[derive(Debug, Clone, Copy)]
pub struct LossConfig {
    pub gamma: f64,
    pub double_q: bool,
    /// Run the online and target passes on two threads (same results).
    pub threads: usize,
}

/// Reusable buffers for one loss/gradient evaluation.
#[derive(Debug, Clone, Default)]
pub struct Workspace<T> {
    /// The batch without its padding (shared by the online and target passes and by backward).
    pub(crate) pk: Packed<T>,
    online: AgentCache<T>,
    target: AgentCache<T>,
    hyper_on: HyperCache<T>,
    hyper_tg: HyperCache<T>,
    /// The target pass's outputs per replayed episode, until the target weights change.
    pub(crate) memo: TargetMemo<T>,
    q_taken: Vec<T>,
    q_next: Vec<T>,
    /// Mixer hidden pre-activations, online and target: `M × E`.
    pre: Vec<T>,
    pre_next: Vec<T>,
    pub qtot: Vec<T>,
    pub qtot_next: Vec<T>,
    /// TD targets y = r̃ + γ(1 − terminated)·Q_tot′ in the padded batch's
    /// layout (`T × B`; 0 where the mask is 0).
    pub targets: Vec<T>,
    y: Vec<T>,
    dqtot: Vec<T>,
    dq_taken: Vec<T>,
    dw1: Vec<T>,
    dw2: Vec<T>,
    dhin: Vec<T>,
    dq: Vec<T>,
    dh: Vec<T>,
    dgi: Vec<T>,
    dgh: Vec<T>,
    dh_carry: Vec<T>,
    da1: Vec<T>,
    w_hh_t: Vec<T>,
}

/// Scalars of one loss evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossStats {
    pub loss: f64,
    pub mask_sum: f64,
    pub td_abs_mean: f64,
    pub q_taken_mean: f64,
    pub target_mean: f64,
}

/// The QMIX TD loss `Σ mask·(Q_tot(s_t, u_t) − y_t)² / Σ mask` with
/// `y_t = r̃_t + γ(1 − terminated_t)·Q_tot^target(s_{t+1}, u*)`, and its gradient
/// with respect to `params` written into `grad` (overwritten). `u*` is the
/// online network's argmax over the available actions at s_{t+1} (double Q) or
/// the target's own masked max. Padding (mask 0) is dropped before anything is
/// computed, so it costs nothing and cannot leak into the result.
pub fn loss_and_grad<T: Real>(
    layout: &QmixLayout,
    params: &[T],
    target: &[T],
    batch: &Batch<T>,
    cfg: &LossConfig,
    ws: &mut Workspace<T>,
    grad: Option<&mut [T]>,
) -> LossStats {
    let ad = layout.agent.dims;
    let (n, na, s) = (ad.n_agents, ad.n_actions, layout.mixer.dims.state_dim);
    ws.pk
        .fill(batch, n, na, ad.input_dim(), s, false, cfg.threads);
    loss_and_grad_packed(layout, params, target, cfg, ws, grad, None)
}

/// [`loss_and_grad`] on the batch already packed into `ws` (`replay::pack_episodes`). With
/// `keys` (episode `e`'s is `keys[e]`, unique to its contents: `ReplayBuffer::key`) the
/// target pass comes from `ws.memo` where it holds the episode, the same bits.
pub(crate) fn loss_and_grad_packed<T: Real>(
    layout: &QmixLayout,
    params: &[T],
    target: &[T],
    cfg: &LossConfig,
    ws: &mut Workspace<T>,
    grad: Option<&mut [T]>,
    keys: Option<&[u64]>,
) -> LossStats {
    forward(layout, params, target, cfg, ws, keys);
    gather_q(&layout.agent.dims, cfg.double_q, ws);
    let stats = td_loss(layout, cfg, ws);
    if let Some(grad) = grad {
        backward(layout, params, cfg, ws, grad);
    }
    stats
}

/// Phase 1: the agent networks over every packed step from h = 0, and the hypernetworks
/// (which depend only on the state): online on s_t, target on s_{t+1} (from the memo
/// where `keys` are given and it holds the episode).
fn forward<T: Real>(
    layout: &QmixLayout,
    params: &[T],
    target: &[T],
    cfg: &LossConfig,
    ws: &mut Workspace<T>,
    keys: Option<&[u64]>,
) {
    let (al, ml) = (&layout.agent, &layout.mixer);
    let Workspace {
        pk,
        online,
        target: tgc,
        hyper_on,
        hyper_tg,
        memo,
        ..
    } = ws;
    let pk = &*pk;
    let mrows = pk.moff[pk.steps]; // mixer rows: one per transition
    let (xs, ss, ss_next) = pk.inputs(al.dims.input_dim(), ml.dims.state_dim);
    let (xs, ss, ss_next) = (&xs, &ss, &ss_next);
    join(
        cfg.threads,
        || {
            agent_forward(al, params, xs, pk, online, Keep::All);
            hyper_forward(ml, params, ss, 0, mrows, hyper_on);
        },
        || match keys {
            Some(keys) => memo.forward(layout, target, pk, keys, &mut tgc.q, hyper_tg),
            None => {
                agent_forward(al, target, xs, pk, tgc, Keep::Q);
                hyper_forward(ml, target, ss_next, 0, mrows, hyper_tg);
            }
        },
    );
}

/// Phase 2: the chosen action's online Q at t, and the bootstrap action's target Q at t+1
/// (the online argmax with double Q, else the target's own).
fn gather_q<T: Real>(ad: &AgentDims, double_q: bool, ws: &mut Workspace<T>) {
    let (n, na) = (ad.n_agents, ad.n_actions);
    let pk = &ws.pk;
    let (tt, mrows) = (pk.steps, pk.moff[pk.steps]);
    resize(&mut ws.q_taken, mrows * n);
    resize(&mut ws.q_next, mrows * n);
    for t in 0..tt {
        for j in 0..pk.k[t + 1] {
            let m = pk.moff[t] + j;
            for a in 0..n {
                let r = pk.off[t] + j * n + a;
                let u = pk.actions[m * n + a] as usize;
                ws.q_taken[m * n + a] = ws.online.q[r * na + u];
                let nr = pk.off[t + 1] + j * n + a;
                let avail = &pk.avail[nr * na..(nr + 1) * na];
                let q_sel = if double_q { &ws.online.q } else { &ws.target.q };
                let u_star = fairgne_core::action::greedy(&q_sel[nr * na..(nr + 1) * na], avail);
                ws.q_next[m * n + a] = ws.target.q[nr * na + u_star];
            }
        }
    }
}

/// Phase 3: the mixer on both sides, the TD targets `y` and the loss over the real
/// transitions; leaves dL/dQ_tot for [`backward`] and the targets in the padded layout.
fn td_loss<T: Real>(layout: &QmixLayout, cfg: &LossConfig, ws: &mut Workspace<T>) -> LossStats {
    let ml = &layout.mixer;
    let pk = &ws.pk;
    let mrows = pk.moff[pk.steps];
    let md = ml.dims;
    resize(&mut ws.qtot, mrows);
    resize(&mut ws.qtot_next, mrows);
    resize(&mut ws.pre, mrows * md.embed);
    resize(&mut ws.pre_next, mrows * md.embed);
    {
        let Workspace {
            hyper_on,
            hyper_tg,
            q_taken,
            q_next,
            qtot,
            qtot_next,
            pre,
            pre_next,
            ..
        } = ws;
        join(
            cfg.threads,
            || mix(&md, hyper_on, q_taken, qtot, pre),
            || mix(&md, hyper_tg, q_next, qtot_next, pre_next),
        );
    }
    resize(&mut ws.y, mrows);
    resize(&mut ws.dqtot, mrows);
    let gamma = T::from_f64(cfg.gamma);
    let mask_sum = mrows as f64;
    let denom = mask_sum.max(1.0);
    let (mut sq, mut abs, mut qsum, mut ysum) = (0.0, 0.0, 0.0, 0.0);
    let two_over = T::from_f64(2.0 / denom);
    for m in 0..mrows {
        let y = pk.rewards[m] + gamma * (T::ONE - pk.terminated[m]) * ws.qtot_next[m];
        ws.y[m] = y;
        let delta = ws.qtot[m] - y;
        ws.dqtot[m] = two_over * delta;
        sq += delta.to_f64() * delta.to_f64();
        abs += delta.to_f64().abs();
        qsum += ws.qtot[m].to_f64();
        ysum += y.to_f64();
    }
    ws.targets.clear();
    ws.targets.resize(pk.steps * pk.order.len(), T::ZERO);
    for (m, &i) in pk.padded_index.iter().enumerate() {
        ws.targets[i] = ws.y[m];
    }
    LossStats {
        loss: sq / denom,
        mask_sum,
        td_abs_mean: abs / denom,
        q_taken_mean: qsum / denom,
        target_mean: ysum / denom,
    }
}

/// Phase 4a: back through the mixer, from dL/dQ_tot to the raw hypernetwork outputs
/// (`dhin`'s b1 block, `dw1`, `dw2`) and to dq, the agent Q-values' gradient (the taken
/// action's entry of each row of `off[steps] × A`; zero elsewhere).
fn dq_from_mixer<T: Real>(layout: &QmixLayout, ws: &mut Workspace<T>) {
    let ad = layout.agent.dims;
    let md = layout.mixer.dims;
    let (n, na) = (ad.n_agents, ad.n_actions);
    let pk = &ws.pk;
    let (tt, mrows) = (pk.steps, pk.moff[pk.steps]);
    let win = md.hyper_in_width();
    resize(&mut ws.dq_taken, mrows * n);
    resize(&mut ws.dw1, mrows * n * md.embed);
    resize(&mut ws.dw2, mrows * md.embed);
    resize(&mut ws.dhin, mrows * win);
    mix_backward(
        &md,
        &ws.hyper_on,
        &ws.q_taken,
        &ws.pre,
        &ws.dqtot,
        &mut ws.dq_taken,
        &mut ws.dhin,
        &mut ws.dw1,
        &mut ws.dw2,
    );
    let grad_rows = pk.off[tt];
    resize(&mut ws.dq, grad_rows * na);
    ws.dq[..grad_rows * na].fill(T::ZERO);
    for t in 0..tt {
        for j in 0..pk.k[t + 1] {
            let m = pk.moff[t] + j;
            for a in 0..n {
                let r = pk.off[t] + j * n + a;
                ws.dq[r * na + pk.actions[m * n + a] as usize] = ws.dq_taken[m * n + a];
            }
        }
    }
}

/// Phase 4: the gradient (`grad` is overwritten): back through the mixer
/// ([`dq_from_mixer`]), then the agent through time beside the hypernetworks' backward,
/// then the agent's and the hypernetworks' input-layer weight gradients, split over two
/// threads.
fn backward<T: Real>(
    layout: &QmixLayout,
    params: &[T],
    cfg: &LossConfig,
    ws: &mut Workspace<T>,
    grad: &mut [T],
) {
    let (al, ml) = (&layout.agent, &layout.mixer);
    let (inp, s) = (al.dims.input_dim(), ml.dims.state_dim);
    let win = ml.dims.hyper_in_width();
    let mrows = ws.pk.moff[ws.pk.steps];
    grad.fill(T::ZERO);
    dq_from_mixer(layout, ws);
    let (g_agent, g_mixer) = grad.split_at_mut(ml.hyper_in_w.offset);
    let Workspace {
        pk,
        online,
        hyper_on,
        dqtot,
        dw1,
        dw2,
        dhin,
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
    let (xs, ss, _) = pk.inputs(inp, s);
    let (xs, ss) = (&xs, &ss);
    let mut back = AgentBack {
        dq: &dq[..],
        w_hh_t,
        dh,
        dgi,
        dgh,
        dh_carry,
    };
    // Phase 1: back through time (the agent's long sequential part) beside the
    // hypernetworks' backward. Phase 2: the agent's weight gradients, split in two.
    let (g_input, g_rest) = g_agent.split_at_mut(al.w_ih.offset);
    let (g_rec, g_fc2) = g_rest.split_at_mut(al.fc2_w.offset - al.w_ih.offset);
    // The mixer's gradient slice is offset: the mixer backward sees a layout that starts
    // where the mixer starts, with shifted tensors.
    let shifted = shift_mixer(ml);
    join(
        cfg.threads,
        || agent_backward(al, params, pk, online, &mut back, g_fc2),
        || {
            let p_mixer = &params[ml.hyper_in_w.offset..];
            hyper_backward(
                &shifted, p_mixer, mrows, hyper_on, dw1, dw2, dqtot, dhin, g_mixer,
            )
        },
    );
    let (dgi, dgh, online) = (&back.dgi[..], &back.dgh[..], &*online);
    // The hypernetworks' input-layer gradient (the largest product of the mixer's
    // backward) is split by state rows over the two sides of phase 2.
    let (g_hyper_w, g_rest) = g_mixer.split_at_mut(shifted.hyper_in_w.len());
    let g_hyper_b = &mut g_rest[..shifted.hyper_in_b.len()];
    let split = s / 2;
    let (g_hw_a, g_hw_b) = g_hyper_w.split_at_mut(split * win);
    let dhin = &dhin[..];
    join(
        cfg.threads,
        || {
            agent_backward_rec(al, pk, online, dgi, dgh, g_rec);
            hyper_input_grad(ss, mrows, dhin, win, 0..split, g_hw_a);
        },
        || {
            agent_backward_input(al, params, xs, pk, online, dgi, da1, g_input);
            hyper_input_grad(ss, mrows, dhin, win, split..s, g_hw_b);
            add_col_sums(View::new(dhin, mrows, win), g_hyper_b);
        },
    );
}
