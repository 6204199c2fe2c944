//! The critic (EPyMARL's MAPPO/IPPO `ac_critic`): its layouts (`CriticKind`, `CriticLayout`),
//! forward and backward, the n-step returns it regresses on, and its loss and gradient.

use fairgne_core::matrix::{View, ViewMut, add_col_sums, gemm, linear, relu_backward};
use fairgne_core::qnet::{LayoutBuilder, Tensor, init_uniform};
use fairgne_core::real::Real;
use fairgne_core::rng::Rng;

use super::*;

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

/// Critic activations over a set of rows.
#[derive(Debug, Clone, Default)]
pub(crate) struct CriticCache<T> {
    h1: Vec<T>,
    h2: Vec<T>,
    pub(super) v: Vec<T>,
}

/// fc1's pre-activation for the first `rows` agent rows into `h1`. MAPPO's input is
/// `state ‖ one_hot(a)` for each of the n agents of a (step, episode): the state's product
/// is done once per (step, episode) (a third of the work) and agent a's id adds row
/// `S + a` of the weight, which is what the one-hot input multiplies out to.
pub(crate) fn critic_fc1<T: Real>(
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
pub(crate) fn critic_forward<T: Real>(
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
pub(crate) fn critic_backward<T: Real>(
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
    relu_backward(dh2, &c.h2);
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
    relu_backward(dh1, &c.h1);
    add_col_sums(View::new(dh1, rows, h), &mut g[cl.fc1_b.range()]);
    critic_fc1_grad(cl, x, rows, n, dh1, dsp, &mut g[cl.fc1_w.range()]);
}

/// fc1's weight gradient `gw` from its output gradient `dh1`: IPPO's local input times
/// `dh1`; MAPPO's state rows once per (step, episode) (the agents' rows summed) and each id
/// row from its agent's rows.
pub(crate) fn critic_fc1_grad<T: Real>(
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
