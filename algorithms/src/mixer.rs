//! QMIX's monotonic mixer (EPyMARL's `QMixer`, `hypernet_layers = 2`): its parameter
//! layout, the hypernetworks on the state, `Q_tot = ELU(q·|W1| + b1)·|W2| + V(s)`, and
//! their backward.

use fairgne_core::matrix::{View, ViewMut, add_col_sums, gemm, linear, relu_backward};
use fairgne_core::qnet::{LayoutBuilder, Tensor};
use fairgne_core::real::Real;

use crate::qmix::QmixLayout;
use crate::recurrent::{Inputs, resize};

/// Shapes of the mixer (EPyMARL `QMixer` with `hypernet_layers = 2`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MixerDims {
    pub n_agents: usize,
    pub state_dim: usize,
    /// `mixing_embed_dim` (32).
    pub embed: usize,
    /// `hypernet_embed` (64).
    pub hypernet: usize,
}

impl MixerDims {
    /// Width of the fused first hypernetwork layer (see [`MixerLayout`]).
    pub fn hyper_in_width(&self) -> usize {
        2 * self.hypernet + 2 * self.embed
    }
}

/// Named offsets of the mixer's tensors.
///
/// The four hypernetworks read the same state, so their first layers are one
/// `S × (64 + 32 + 64 + 32)` matrix (one gemm forward, one backward) whose column
/// blocks are, in order: `hyper_w_1.0` (then ReLU), `hyper_b_1` (no activation),
/// `hyper_w_final.0` (ReLU), `V.0` (ReLU). Each block has fan-in S, so the
/// default init is the same as for four separate `Linear(S, ·)`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MixerLayout {
    pub dims: MixerDims,
    pub hyper_in_w: Tensor,
    pub hyper_in_b: Tensor,
    pub w1_w: Tensor,
    pub w1_b: Tensor,
    pub w2_w: Tensor,
    pub w2_b: Tensor,
    pub v_w: Tensor,
    pub v_b: Tensor,
}

impl MixerLayout {
    pub fn new(dims: MixerDims, base: usize) -> Self {
        let (s, e, h, n) = (dims.state_dim, dims.embed, dims.hypernet, dims.n_agents);
        let mut b = LayoutBuilder::new(base);
        Self {
            dims,
            hyper_in_w: b.tensor("mixer.hyper_in.weight", s, dims.hyper_in_width(), s),
            hyper_in_b: b.tensor("mixer.hyper_in.bias", 1, dims.hyper_in_width(), s),
            w1_w: b.tensor("mixer.hyper_w_1.2.weight", h, n * e, h),
            w1_b: b.tensor("mixer.hyper_w_1.2.bias", 1, n * e, h),
            w2_w: b.tensor("mixer.hyper_w_final.2.weight", h, e, h),
            w2_b: b.tensor("mixer.hyper_w_final.2.bias", 1, e, h),
            v_w: b.tensor("mixer.V.2.weight", e, 1, e),
            v_b: b.tensor("mixer.V.2.bias", 1, 1, e),
        }
    }
    pub fn tensors(&self) -> [&Tensor; 8] {
        [
            &self.hyper_in_w,
            &self.hyper_in_b,
            &self.w1_w,
            &self.w1_b,
            &self.w2_w,
            &self.w2_b,
            &self.v_w,
            &self.v_b,
        ]
    }
    pub fn end(&self) -> usize {
        self.v_b.offset + self.v_b.len()
    }
    /// Column offsets of the fused first layer's blocks: (w1, b1, w2, v).
    fn blocks(&self) -> (usize, usize, usize, usize) {
        let (e, h) = (self.dims.embed, self.dims.hypernet);
        (0, h, h + e, 2 * h + e)
    }
}

/// Hypernetwork outputs for a set of states.
#[derive(Debug, Clone, Default)]
pub(crate) struct HyperCache<T> {
    /// Fused first layer, after its activations: `M × W_in`.
    hin: Vec<T>,
    /// Raw (pre-abs) W1: `M × n·E`.
    w1: Vec<T>,
    /// Raw (pre-abs) W2: `M × E`.
    w2: Vec<T>,
    /// V(s): `M`.
    v: Vec<T>,
}

impl<T: Real> HyperCache<T> {
    /// Floats of one row's mix inputs, the only part of the cache [`mix`] reads: the b1
    /// block of the fused first layer, raw W1, raw W2 and V.
    pub(crate) fn mix_row_len(md: &MixerDims) -> usize {
        md.embed + md.n_agents * md.embed + md.embed + 1
    }
    /// Room for `m` rows (their values unspecified until written).
    pub(crate) fn resize_rows(&mut self, md: &MixerDims, m: usize) {
        let (e, n) = (md.embed, md.n_agents);
        resize(&mut self.hin, m * md.hyper_in_width());
        resize(&mut self.w1, m * n * e);
        resize(&mut self.w2, m * e);
        resize(&mut self.v, m);
    }
    /// Appends row `m`'s mix inputs ([`HyperCache::mix_row_len`] floats) to `out`.
    pub(crate) fn read_mix_row(&self, md: &MixerDims, m: usize, out: &mut Vec<T>) {
        let (e, n, win, bb1) = (md.embed, md.n_agents, md.hyper_in_width(), md.hypernet);
        out.extend_from_slice(&self.hin[m * win + bb1..m * win + bb1 + e]);
        out.extend_from_slice(&self.w1[m * n * e..(m + 1) * n * e]);
        out.extend_from_slice(&self.w2[m * e..(m + 1) * e]);
        out.push(self.v[m]);
    }
    /// Writes row `m`'s mix inputs from `src` (as [`HyperCache::read_mix_row`] gave them);
    /// the rest of the row's first layer is left as it was (no [`mix`] reads it).
    pub(crate) fn write_mix_row(&mut self, md: &MixerDims, m: usize, src: &[T]) {
        let (e, n, win, bb1) = (md.embed, md.n_agents, md.hyper_in_width(), md.hypernet);
        let (b1, rest) = src.split_at(e);
        let (w1, rest) = rest.split_at(n * e);
        let (w2, v) = rest.split_at(e);
        self.hin[m * win + bb1..m * win + bb1 + e].copy_from_slice(b1);
        self.w1[m * n * e..(m + 1) * n * e].copy_from_slice(w1);
        self.w2[m * e..(m + 1) * e].copy_from_slice(w2);
        self.v[m] = v[0];
    }
}

/// Hypernetworks for the `m` states starting at row `r0` of `states`.
pub(crate) fn hyper_forward<T: Real>(
    ml: &MixerLayout,
    p: &[T],
    states: &Inputs<'_, T>,
    r0: usize,
    m: usize,
    c: &mut HyperCache<T>,
) {
    let md = ml.dims;
    let (e, hy, n) = (md.embed, md.hypernet, md.n_agents);
    let win = md.hyper_in_width();
    let (bw1, bb1, bw2, bv) = ml.blocks();
    resize(&mut c.hin, m * win);
    resize(&mut c.w1, m * n * e);
    resize(&mut c.w2, m * e);
    resize(&mut c.v, m);
    states.linear_rows(r0, m, ml.hyper_in_w.of(p), ml.hyper_in_b.of(p), &mut c.hin);
    for row in c.hin.chunks_exact_mut(win) {
        // ReLU on the hidden layers of hyper_w_1, hyper_w_final and V; hyper_b_1 is linear.
        for v in &mut row[bw1..bb1] {
            *v = v.max(T::ZERO);
        }
        for v in &mut row[bw2..] {
            *v = v.max(T::ZERO);
        }
    }
    linear(
        View::strided(&c.hin[bw1..], m, hy, win),
        ml.w1_w.of(p),
        ml.w1_b.of(p),
        ViewMut::new(&mut c.w1, m, n * e),
    );
    linear(
        View::strided(&c.hin[bw2..], m, hy, win),
        ml.w2_w.of(p),
        ml.w2_b.of(p),
        ViewMut::new(&mut c.w2, m, e),
    );
    linear(
        View::strided(&c.hin[bv..], m, e, win),
        ml.v_w.of(p),
        ml.v_b.of(p),
        ViewMut::new(&mut c.v, m, 1),
    );
}

/// ELU(x) and its derivative, both sides computed and one selected (no branch to
/// mispredict on the sign of a pre-activation, and the loops over the embedding vectorise).
#[inline(always)]
fn elu_and_grad<T: Real>(x: T) -> (T, T) {
    let ex = (if x < T::ZERO { x } else { T::ZERO }).exp();
    if x > T::ZERO {
        (x, T::ONE)
    } else {
        (ex - T::ONE, ex)
    }
}

fairgne_core::multiversion! {
/// `Q_tot = ELU(q·|W1| + b1)·|W2| + V` per row; writes the pre-activations into `pre`
/// (`M × E`).
pub(crate) fn mix<T: Real>(md: &MixerDims, c: &HyperCache<T>, q: &[T], qtot: &mut [T], pre: &mut [T]) {
    let (e, n) = (md.embed, md.n_agents);
    let win = md.hyper_in_width();
    let bb1 = md.hypernet;
    for m in 0..qtot.len() {
        let w1 = &c.w1[m * n * e..(m + 1) * n * e];
        let w2 = &c.w2[m * e..(m + 1) * e];
        let pre = &mut pre[m * e..(m + 1) * e];
        pre.copy_from_slice(&c.hin[m * win + bb1..m * win + bb1 + e]);
        for a in 0..n {
            let qa = q[m * n + a];
            for (p, &w) in pre.iter_mut().zip(&w1[a * e..(a + 1) * e]) {
                *p += qa * w.abs();
            }
        }
        // ELU in blocks of 16 (vectorised), then the sum in order.
        let mut acc = c.v[m];
        for (pre, w2) in pre.chunks(16).zip(w2.chunks(16)) {
            let mut hid = [T::ZERO; 16];
            for (h, &p) in hid.iter_mut().zip(pre) {
                *h = elu_and_grad(p).0;
            }
            for (&h, &w) in hid.iter().zip(w2) {
                acc += h * w.abs();
            }
        }
        qtot[m] = acc;
    }
}
}

fn sign<T: Real>(x: T) -> T {
    // d|x|/dx as PyTorch defines it: sign(x), 0 at 0.
    if x > T::ZERO {
        T::ONE
    } else if x < T::ZERO {
        -T::ONE
    } else {
        T::ZERO
    }
}

fairgne_core::multiversion! {
/// Backward of [`mix`]: from dQ_tot to dq (agent Q-values) and to the raw
/// hypernetwork outputs (written into `dhin`'s b1 block, `dw1`, `dw2`; dV into `dv`).
pub(crate) fn mix_backward<T: Real>(
    md: &MixerDims,
    c: &HyperCache<T>,
    q: &[T],
    pre: &[T],
    dqtot: &[T],
    dq: &mut [T],
    dhin: &mut [T],
    dw1: &mut [T],
    dw2: &mut [T],
) {
    let (e, n) = (md.embed, md.n_agents);
    let win = md.hyper_in_width();
    let bb1 = md.hypernet;
    for m in 0..dqtot.len() {
        let g = dqtot[m];
        let w1 = &c.w1[m * n * e..(m + 1) * n * e];
        let w2 = &c.w2[m * e..(m + 1) * e];
        let dpre = &mut dhin[m * win + bb1..m * win + bb1 + e]; // d b1
        let dw2 = &mut dw2[m * e..(m + 1) * e];
        for k in 0..e {
            let (hid, dact) = elu_and_grad(pre[m * e + k]);
            dw2[k] = g * hid * sign(w2[k]);
            dpre[k] = g * w2[k].abs() * dact;
        }
        for a in 0..n {
            let qa = q[m * n + a];
            let w1a = &w1[a * e..(a + 1) * e];
            let dw1a = &mut dw1[m * n * e + a * e..m * n * e + (a + 1) * e];
            let mut acc = T::ZERO;
            for k in 0..e {
                dw1a[k] = dpre[k] * qa * sign(w1a[k]);
                acc += dpre[k] * w1a[k].abs();
            }
            dq[m * n + a] = acc;
        }
    }
}
}

/// Backward of [`hyper_forward`]; `dhin`'s b1 block is already filled by
/// [`mix_backward`], `dv` is dQ_tot (∂Q_tot/∂V = 1). Leaves `dhin` (after the ReLU) for
/// [`hyper_input_grad`].
pub(crate) fn hyper_backward<T: Real>(
    ml: &MixerLayout,
    p: &[T],
    m: usize,
    c: &HyperCache<T>,
    dw1: &[T],
    dw2: &[T],
    dv: &[T],
    dhin: &mut [T],
    g: &mut [T],
) {
    let md = ml.dims;
    let (e, hy, n) = (md.embed, md.hypernet, md.n_agents);
    let win = md.hyper_in_width();
    let (bw1, bb1, bw2, bv) = ml.blocks();
    let second = [
        (bw1, hy, &ml.w1_w, &ml.w1_b, dw1, n * e),
        (bw2, hy, &ml.w2_w, &ml.w2_b, dw2, e),
        (bv, e, &ml.v_w, &ml.v_b, dv, 1),
    ];
    for (col, width, w, b, dout, nout) in second {
        gemm(
            T::ONE,
            View::strided(&c.hin[col..], m, width, win).t(),
            View::new(dout, m, nout),
            T::ONE,
            ViewMut::new(&mut g[w.range()], width, nout),
        );
        add_col_sums(View::new(dout, m, nout), &mut g[b.range()]);
        gemm(
            T::ONE,
            View::new(dout, m, nout),
            View::new(w.of(p), width, nout).t(),
            T::ZERO,
            ViewMut::strided(&mut dhin[col..], m, width, win),
        );
    }
    for (d, h) in dhin.chunks_exact_mut(win).zip(c.hin.chunks_exact(win)) {
        relu_backward(&mut d[bw1..bb1], &h[bw1..bb1]);
        relu_backward(&mut d[bw2..win], &h[bw2..win]);
    }
}

/// After [`hyper_backward`]: the fused hypernetwork input layer's weight gradient
/// `dW[r0..r1, :] += S[:, r0..r1]ᵀ·dhin` for the state rows `rows` of W (`g_rows` is that
/// block of the gradient, contiguous), so two threads can take one half each.
pub(crate) fn hyper_input_grad<T: Real>(
    states: &Inputs<'_, T>,
    m: usize,
    dhin: &[T],
    win: usize,
    rows: std::ops::Range<usize>,
    g_rows: &mut [T],
) {
    if rows.is_empty() {
        return;
    }
    gemm(
        T::ONE,
        View::strided(&states.data[rows.start..], m, rows.len(), states.cols).t(),
        View::new(dhin, m, win),
        T::ONE,
        ViewMut::new(g_rows, rows.len(), win),
    );
}

/// The mixer layout re-based at offset 0 (for the split gradient slice).
pub(crate) fn shift_mixer(ml: &MixerLayout) -> MixerLayout {
    MixerLayout::new(ml.dims, 0)
}

/// Monotonicity check helper: `∂Q_tot/∂q_a` for every mixer row, by the
/// analytic backward (used by tests and diagnostics).
pub fn mixer_dq<T: Real>(
    layout: &QmixLayout,
    params: &[T],
    states: &[T],
    q: &[T],
) -> (Vec<T>, Vec<T>) {
    let ml = &layout.mixer;
    let md = ml.dims;
    let m = q.len() / md.n_agents;
    let mut c = HyperCache::default();
    let ss = Inputs {
        data: states,
        cols: md.state_dim,
        order: None,
    };
    hyper_forward(ml, params, &ss, 0, m, &mut c);
    let mut qtot = vec![T::ZERO; m];
    let mut pre = vec![T::ZERO; m * md.embed];
    mix(&md, &c, q, &mut qtot, &mut pre);
    let ones = vec![T::ONE; m];
    let mut dq = vec![T::ZERO; m * md.n_agents];
    let mut dhin = vec![T::ZERO; m * md.hyper_in_width()];
    let mut dw1 = vec![T::ZERO; m * md.n_agents * md.embed];
    let mut dw2 = vec![T::ZERO; m * md.embed];
    mix_backward(
        &md, &c, q, &pre, &ones, &mut dq, &mut dhin, &mut dw1, &mut dw2,
    );
    (qtot, dq)
}
