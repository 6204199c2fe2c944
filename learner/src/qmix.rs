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
//! Data layout: time-major. Agent rows are `(t·B + b)·n + a`, mixer rows are
//! `t·B + b`; `T` is the number of transitions (the batch is padded to its
//! longest episode), so observations have `T + 1` steps.

use fairgne_core::matrix::{View, ViewMut, add_col_sums, gemm, linear};
use fairgne_core::qnet::{
    AgentDims, AgentLayout, LayoutBuilder, Tensor, gru_combine, init_uniform,
};
use fairgne_core::real::Real;
use fairgne_core::rng::Rng;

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

/// A training batch, time-major, padded to its longest episode.
#[derive(Debug, Clone, Default)]
pub struct Batch<T> {
    /// Episodes B.
    pub episodes: usize,
    /// Transitions T (observations have T + 1 steps).
    pub steps: usize,
    /// Agent inputs (obs ‖ id [‖ last action]): `(T+1) × B × n × input_dim`.
    pub inputs: Vec<T>,
    /// Global states: `(T+1) × B × S`.
    pub states: Vec<T>,
    /// Available actions: `(T+1) × B × n × A` (padding: only noop).
    pub avail: Vec<bool>,
    /// Actions taken: `T × B × n`.
    pub actions: Vec<u32>,
    /// Shaped rewards r̃: `T × B`.
    pub rewards: Vec<T>,
    /// 1 where the transition ended the episode by reaching the goal: `T × B`.
    pub terminated: Vec<T>,
    /// 1 where the transition exists (not padding): `T × B`.
    pub mask: Vec<T>,
}

/// What the loss needs besides the batch.
#[derive(Debug, Clone, Copy)]
pub struct LossConfig {
    pub gamma: f64,
    pub double_q: bool,
    /// Run the online and target passes on two threads (same results).
    pub threads: usize,
}

/// A batch's agent inputs or states: row-major, `cols` wide.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Inputs<'a, T> {
    pub(crate) data: &'a [T],
    pub(crate) cols: usize,
}

impl<T: Real> Inputs<'_, T> {
    /// `out[r, :] = b + x[r0 + r, :]·W` for `rows` rows.
    fn linear_rows(&self, r0: usize, rows: usize, w: &[T], b: &[T], out: &mut [T]) {
        let (cols, n) = (self.cols, b.len());
        linear(
            View::new(&self.data[r0 * cols..], rows, cols),
            w,
            b,
            ViewMut::new(out, rows, n),
        );
    }
    /// `dW += x[r0.., :]ᵀ·dy` over `rows` rows.
    fn accumulate_xt_dy(&self, r0: usize, rows: usize, dy: &[T], dw: &mut [T]) {
        let (cols, n) = (self.cols, dy.len() / rows.max(1));
        gemm(
            T::ONE,
            View::new(&self.data[r0 * cols..], rows, cols).t(),
            View::new(dy, rows, n),
            T::ONE,
            ViewMut::new(dw, cols, n),
        );
    }
}

/// The batch without its padding. Episodes are sorted longest first, so the
/// episodes still running at observation step t are a prefix `0..k[t]`: every
/// per-step block is contiguous, the recurrence at step t reads the first
/// `k[t]·n` rows of step t−1, and nothing is computed for padding (a batch of
/// short episodes with one long one costs its real length, not 32 × the longest).
#[derive(Debug, Clone, Default)]
pub(crate) struct Packed<T> {
    /// Packed episode j is the batch's episode `order[j]`.
    pub(crate) order: Vec<usize>,
    /// Transitions of the longest episode.
    pub(crate) steps: usize,
    /// Live episodes at observation step t (`t` in `0..=steps`).
    pub(crate) k: Vec<usize>,
    /// First agent row of observation step t (`n·Σ_{t'<t} k[t']`), `steps + 2` entries.
    pub(crate) off: Vec<usize>,
    /// First transition of step t (`Σ_{t'<t} k[t'+1]`), `steps + 1` entries.
    pub(crate) moff: Vec<usize>,
    /// Agent inputs and availability, packed agent rows.
    pub(crate) inputs: Vec<T>,
    pub(crate) avail: Vec<bool>,
    /// Per transition: s_t, s_{t+1}, actions (n each), r̃, terminated, and its
    /// index `t·B + b` in the padded batch.
    pub(crate) states_cur: Vec<T>,
    pub(crate) states_next: Vec<T>,
    pub(crate) actions: Vec<u32>,
    pub(crate) rewards: Vec<T>,
    pub(crate) terminated: Vec<T>,
    pub(crate) padded_index: Vec<usize>,
}

impl<T: Real> Packed<T> {
    /// The agent inputs (`input_dim` wide), and the states `s_t` and `s_{t+1}` of every
    /// transition (`state_dim` wide).
    pub(crate) fn inputs(
        &self,
        input_dim: usize,
        state_dim: usize,
    ) -> (Inputs<'_, T>, Inputs<'_, T>, Inputs<'_, T>) {
        let rows = |data, cols| Inputs { data, cols };
        (
            rows(&self.inputs[..], input_dim),
            rows(&self.states_cur[..], state_dim),
            rows(&self.states_next[..], state_dim),
        )
    }

    /// Packs `batch`; an episode's length is its number of unmasked transitions
    /// (the mask is a prefix of ones), or the batch's full length if `full`.
    pub(crate) fn fill(
        &mut self,
        batch: &Batch<T>,
        n: usize,
        n_actions: usize,
        input_dim: usize,
        state_dim: usize,
        full: bool,
        threads: usize,
    ) {
        let (b, tp) = (batch.episodes, batch.steps);
        let lens: Vec<usize> = (0..b)
            .map(|e| {
                if full {
                    tp
                } else {
                    (0..tp)
                        .filter(|&t| batch.mask[t * b + e] != T::ZERO)
                        .count()
                }
            })
            .collect();
        self.order.clear();
        self.order.extend(0..b);
        self.order.sort_by_key(|&e| std::cmp::Reverse(lens[e]));
        let tt = self.order.first().map_or(0, |&e| lens[e]);
        self.steps = tt;
        self.k.clear();
        self.k
            .extend((0..=tt).map(|t| lens.iter().filter(|&&l| l >= t).count()));
        self.off.clear();
        self.off.push(0);
        for t in 0..=tt {
            let last = *self.off.last().expect("non-empty");
            self.off.push(last + self.k[t] * n);
        }
        self.moff.clear();
        self.moff.push(0);
        for t in 0..tt {
            let last = *self.moff.last().expect("non-empty");
            self.moff.push(last + self.k[t + 1]);
        }
        let (rows, m) = (self.off[tt + 1], self.moff[tt]);
        let Self {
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
        } = self;
        let (order, k) = (&order[..], &k[..]);
        // Agent rows on one thread, mixer rows on the other (disjoint buffers).
        join(
            threads,
            || {
                inputs.clear();
                inputs.reserve(rows * input_dim);
                avail.clear();
                avail.reserve(rows * n_actions);
                for t in 0..=tt {
                    for &e in &order[..k[t]] {
                        let r = (t * b + e) * n;
                        inputs.extend_from_slice(&batch.inputs[r * input_dim..(r + n) * input_dim]);
                        avail.extend_from_slice(&batch.avail[r * n_actions..(r + n) * n_actions]);
                    }
                }
            },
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
                states_cur.reserve(m * state_dim);
                states_next.reserve(m * state_dim);
                for t in 0..tt {
                    for &e in &order[..k[t + 1]] {
                        let (cur, next) = (t * b + e, (t + 1) * b + e);
                        states_cur.extend_from_slice(
                            &batch.states[cur * state_dim..(cur + 1) * state_dim],
                        );
                        states_next.extend_from_slice(
                            &batch.states[next * state_dim..(next + 1) * state_dim],
                        );
                        actions.extend_from_slice(&batch.actions[cur * n..(cur + 1) * n]);
                        rewards.push(batch.rewards[cur]);
                        terminated.push(batch.terminated[cur]);
                        padded_index.push(cur);
                    }
                }
            },
        );
    }
}

/// Forward activations of the agent network over a packed batch.
#[derive(Debug, Clone, Default)]
pub(crate) struct AgentCache<T> {
    pub(crate) a1: Vec<T>,
    pub(crate) gi: Vec<T>,
    pub(crate) gh: Vec<T>,
    /// h_{t−1} for each packed row of step t (zeros at t = 0).
    pub(crate) hp: Vec<T>,
    /// h_t for each packed row.
    pub(crate) hs: Vec<T>,
    pub(crate) r: Vec<T>,
    pub(crate) z: Vec<T>,
    pub(crate) n: Vec<T>,
    pub(crate) q: Vec<T>,
}

/// Hypernetwork outputs for a set of states.
#[derive(Debug, Clone, Default)]
struct HyperCache<T> {
    /// Fused first layer, after its activations: `M × W_in`.
    hin: Vec<T>,
    /// Raw (pre-abs) W1: `M × n·E`.
    w1: Vec<T>,
    /// Raw (pre-abs) W2: `M × E`.
    w2: Vec<T>,
    /// V(s): `M`.
    v: Vec<T>,
}

/// Reusable buffers for one loss/gradient evaluation.
#[derive(Debug, Clone, Default)]
pub struct Workspace<T> {
    /// The batch without its padding (shared by the online and target passes and by backward).
    pk: Packed<T>,
    online: AgentCache<T>,
    target: AgentCache<T>,
    hyper_on: HyperCache<T>,
    hyper_tg: HyperCache<T>,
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

fn resize<T: Real>(v: &mut Vec<T>, n: usize) {
    v.resize(n, T::ZERO);
}

/// Agent network over all observation steps of a packed batch, from h₋₁ = 0.
pub(crate) fn agent_forward<T: Real>(
    l: &AgentLayout,
    p: &[T],
    xs: &Inputs<'_, T>,
    pk: &Packed<T>,
    c: &mut AgentCache<T>,
) {
    let d = l.dims;
    let (h, a) = (d.hidden, d.n_actions);
    let t1 = pk.steps + 1;
    let rows = pk.off[t1];
    for v in [
        &mut c.a1, &mut c.hp, &mut c.hs, &mut c.r, &mut c.z, &mut c.n,
    ] {
        resize(v, rows * h);
    }
    resize(&mut c.gi, rows * 3 * h);
    resize(&mut c.gh, rows * 3 * h);
    resize(&mut c.q, rows * a);
    // Feed-forward parts over every timestep at once.
    xs.linear_rows(0, rows, l.fc1_w.of(p), l.fc1_b.of(p), &mut c.a1);
    for v in &mut c.a1 {
        *v = v.max(T::ZERO);
    }
    // Bias-free input projection; GRUCell adds b_ih and b_hh in `gru_combine`.
    gemm(
        T::ONE,
        View::new(&c.a1, rows, h),
        View::new(l.w_ih.of(p), h, 3 * h),
        T::ZERO,
        ViewMut::new(&mut c.gi, rows, 3 * h),
    );
    // The recurrence: one gemm per step over the live episodes × agents.
    let (b_ih, b_hh) = (l.b_ih.of(p), l.b_hh.of(p));
    for t in 0..t1 {
        let (r0, r1) = (pk.off[t], pk.off[t + 1]);
        let nr = r1 - r0;
        if t == 0 {
            c.hp[..r1 * h].fill(T::ZERO);
        } else {
            let prev = pk.off[t - 1];
            let (src, dst) = (prev * h..(prev + nr) * h, r0 * h);
            let (hs, hp) = (&c.hs, &mut c.hp);
            hp[dst..dst + nr * h].copy_from_slice(&hs[src]);
        }
        let gh = &mut c.gh[r0 * 3 * h..r1 * 3 * h];
        gemm(
            T::ONE,
            View::new(&c.hp[r0 * h..r1 * h], nr, h),
            View::new(l.w_hh.of(p), h, 3 * h),
            T::ZERO,
            ViewMut::new(gh, nr, 3 * h),
        );
        let o = r0 * h..r1 * h;
        gru_combine(
            h,
            &c.gi[r0 * 3 * h..r1 * 3 * h],
            b_ih,
            gh,
            b_hh,
            &c.hp[o.clone()],
            &mut c.hs[o.clone()],
            &mut c.r[o.clone()],
            &mut c.z[o.clone()],
            &mut c.n[o],
        );
    }
    linear(
        View::new(&c.hs, rows, h),
        l.fc2_w.of(p),
        l.fc2_b.of(p),
        ViewMut::new(&mut c.q, rows, a),
    );
}

/// Backward of [`agent_forward`] through fc2 and time, over the observation
/// steps that have a transition (Q at s_{t+1} for the double-Q argmax is
/// detached). `dq` is `off[steps] × A`. Accumulates fc2's gradient into `g`
/// (the fc2 slice) and leaves the gate gradients `dgi`, `dgh` for
/// [`agent_backward_rec`] and [`agent_backward_input`].
pub(crate) fn agent_backward<T: Real>(
    l: &AgentLayout,
    p: &[T],
    pk: &Packed<T>,
    c: &AgentCache<T>,
    ws: &mut AgentBack<'_, T>,
    g: &mut [T],
) {
    let d = l.dims;
    let (h, a) = (d.hidden, d.n_actions);
    let tg = pk.steps;
    let rows = pk.off[tg];
    let dq = &ws.dq[..rows * a];
    // fc2: q = h·W2 + b2 (`g` is the fc2 slice of the gradient).
    let (g_w2, g_b2) = g.split_at_mut(l.fc2_w.len());
    gemm(
        T::ONE,
        View::new(&c.hs[..rows * h], rows, h).t(),
        View::new(dq, rows, a),
        T::ONE,
        ViewMut::new(g_w2, h, a),
    );
    add_col_sums(View::new(dq, rows, a), g_b2);
    resize(ws.dh, rows * h);
    gemm(
        T::ONE,
        View::new(dq, rows, a),
        View::new(l.fc2_w.of(p), h, a).t(),
        T::ZERO,
        ViewMut::new(ws.dh, rows, h),
    );
    // GRU backward through time; the carry holds dh_{t−1} from step t's hidden side.
    resize(ws.dgi, rows * 3 * h);
    resize(ws.dgh, rows * 3 * h);
    resize(ws.dh_carry, pk.k[0] * d.n_agents * h);
    ws.dh_carry.fill(T::ZERO);
    // W_hhᵀ once, so the per-step gemm below reads a row-major B.
    resize(ws.w_hh_t, 3 * h * h);
    let w_hh = l.w_hh.of(p);
    for i in 0..h {
        for j in 0..3 * h {
            ws.w_hh_t[j * h + i] = w_hh[i * 3 * h + j];
        }
    }
    let bhn = &l.b_hh.of(p)[2 * h..3 * h];
    for t in (0..tg).rev() {
        let (r0, r1) = (pk.off[t], pk.off[t + 1]);
        let nr = r1 - r0;
        // Rows past the live episodes of step t+1 have no carry: they were never written.
        let (o, go) = (r0 * h..r1 * h, r0 * 3 * h..r1 * 3 * h);
        gru_backward_step(
            h,
            &c.r[o.clone()],
            &c.z[o.clone()],
            &c.n[o.clone()],
            &c.hp[o.clone()],
            &c.gh[go.clone()],
            bhn,
            &ws.dh[o],
            &mut ws.dh_carry[..nr * h],
            &mut ws.dgi[go.clone()],
            &mut ws.dgh[go.clone()],
        );
        // dh_{t−1} += dgh_t · W_hhᵀ
        gemm(
            T::ONE,
            View::new(&ws.dgh[go], nr, 3 * h),
            View::new(ws.w_hh_t, 3 * h, h),
            T::ONE,
            ViewMut::new(&mut ws.dh_carry[..nr * h], nr, h),
        );
    }
}

/// After [`agent_backward`]: the recurrence's weight gradients (`W_ih`, `b_ih`,
/// `W_hh`, `b_hh`) over all steps at once. `g` is the gradient slice that
/// starts at `l.w_ih.offset` and ends before `fc2`.
pub(crate) fn agent_backward_rec<T: Real>(
    l: &AgentLayout,
    pk: &Packed<T>,
    c: &AgentCache<T>,
    dgi: &[T],
    dgh: &[T],
    g: &mut [T],
) {
    let h = l.dims.hidden;
    let rows = pk.off[pk.steps];
    let base = l.w_ih.offset;
    let at = |t: &Tensor| t.offset - base..t.offset - base + t.len();
    gemm(
        T::ONE,
        View::new(&c.hp[..rows * h], rows, h).t(),
        View::new(dgh, rows, 3 * h),
        T::ONE,
        ViewMut::new(&mut g[at(&l.w_hh)], h, 3 * h),
    );
    add_col_sums(View::new(dgh, rows, 3 * h), &mut g[at(&l.b_hh)]);
    gemm(
        T::ONE,
        View::new(&c.a1[..rows * h], rows, h).t(),
        View::new(dgi, rows, 3 * h),
        T::ONE,
        ViewMut::new(&mut g[at(&l.w_ih)], h, 3 * h),
    );
    add_col_sums(View::new(dgi, rows, 3 * h), &mut g[at(&l.b_ih)]);
}

/// After [`agent_backward`]: back through the input projection and fc1 (its
/// ReLU and weights). `g` is the gradient slice `[0, l.w_ih.offset)`.
pub(crate) fn agent_backward_input<T: Real>(
    l: &AgentLayout,
    p: &[T],
    xs: &Inputs<'_, T>,
    pk: &Packed<T>,
    c: &AgentCache<T>,
    dgi: &[T],
    da1: &mut Vec<T>,
    g: &mut [T],
) {
    let h = l.dims.hidden;
    let rows = pk.off[pk.steps];
    resize(da1, rows * h);
    gemm(
        T::ONE,
        View::new(dgi, rows, 3 * h),
        View::new(l.w_ih.of(p), h, 3 * h).t(),
        T::ZERO,
        ViewMut::new(da1, rows, h),
    );
    for (d, &a1) in da1.iter_mut().zip(&c.a1[..rows * h]) {
        if a1 <= T::ZERO {
            *d = T::ZERO;
        }
    }
    xs.accumulate_xt_dy(0, rows, da1, &mut g[l.fc1_w.range()]);
    add_col_sums(View::new(da1, rows, h), &mut g[l.fc1_b.range()]);
}

fairgne_core::multiversion! {
/// GRUCell backward for one step of all rows: from dh (from the output layer
/// plus the carry from step t+1) to the gate pre-activation gradients `dgi`
/// (input side) and `dgh` (hidden side, `r ⊙ ·` on the n block); `carry`
/// becomes the direct part `dh ⊙ z` of dh_{t−1}.
fn gru_backward_step<T: Real>(
    h: usize,
    r: &[T],
    z: &[T],
    n: &[T],
    hp: &[T],
    gh: &[T],
    bhn: &[T],
    dh_in: &[T],
    carry: &mut [T],
    dgi: &mut [T],
    dgh: &mut [T],
) {
    let one = T::ONE;
    let rows = r.len() / h;
    let bhn = &bhn[..h];
    for row in 0..rows {
        let o = row * h;
        let go = row * 3 * h;
        let (r, z, n, hp) = (&r[o..o + h], &z[o..o + h], &n[o..o + h], &hp[o..o + h]);
        let ghn = &gh[go + 2 * h..go + 3 * h];
        let dh_in = &dh_in[o..o + h];
        let carry = &mut carry[o..o + h];
        let (dgi_r, rest) = dgi[go..go + 3 * h].split_at_mut(h);
        let (dgi_z, dgi_n) = rest.split_at_mut(h);
        let (dgh_r, rest) = dgh[go..go + 3 * h].split_at_mut(h);
        let (dgh_z, dgh_n) = rest.split_at_mut(h);
        for j in 0..h {
            let dh = dh_in[j] + carry[j];
            let dn = dh * (one - z[j]);
            let dz = dh * (hp[j] - n[j]);
            let dan = dn * (one - n[j] * n[j]);
            let dar = dan * (ghn[j] + bhn[j]) * r[j] * (one - r[j]);
            let daz = dz * z[j] * (one - z[j]);
            dgi_r[j] = dar;
            dgi_z[j] = daz;
            dgi_n[j] = dan;
            dgh_r[j] = dar;
            dgh_z[j] = daz;
            dgh_n[j] = dan * r[j];
            carry[j] = dh * z[j];
        }
    }
}
}

/// Borrowed scratch of the agent backward (split off the workspace so it can
/// run on one thread while the hypernetwork backward runs on another).
pub(crate) struct AgentBack<'a, T> {
    pub(crate) dq: &'a [T],
    pub(crate) w_hh_t: &'a mut Vec<T>,
    pub(crate) dh: &'a mut Vec<T>,
    pub(crate) dgi: &'a mut Vec<T>,
    pub(crate) dgh: &'a mut Vec<T>,
    pub(crate) dh_carry: &'a mut Vec<T>,
}

/// Hypernetworks for the `m` states starting at row `r0` of `states`.
fn hyper_forward<T: Real>(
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
fn mix<T: Real>(md: &MixerDims, c: &HyperCache<T>, q: &[T], qtot: &mut [T], pre: &mut [T]) {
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
fn mix_backward<T: Real>(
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
fn hyper_backward<T: Real>(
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
        for j in (bw1..bb1).chain(bw2..win) {
            if h[j] <= T::ZERO {
                d[j] = T::ZERO;
            }
        }
    }
}

/// After [`hyper_backward`]: the fused hypernetwork input layer's weight gradient
/// `dW[r0..r1, :] += S[:, r0..r1]ᵀ·dhin` for the state rows `rows` of W (`g_rows` is that
/// block of the gradient, contiguous), so two threads can take one half each.
fn hyper_input_grad<T: Real>(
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

/// Runs two closures, on two threads if `threads > 1`.
fn join<A: Send, B: Send>(
    threads: usize,
    a: impl FnOnce() -> A + Send,
    b: impl FnOnce() -> B + Send,
) -> (A, B) {
    if threads > 1 {
        std::thread::scope(|s| {
            let hb = s.spawn(b);
            let ra = a();
            (ra, hb.join().expect("qmix worker thread panicked"))
        })
    } else {
        (a(), b())
    }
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
    let (al, ml) = (&layout.agent, &layout.mixer);
    let ad = al.dims;
    let (n, na, s) = (ad.n_agents, ad.n_actions, ml.dims.state_dim);
    let inp = ad.input_dim();
    ws.pk.fill(batch, n, na, inp, s, false, cfg.threads);
    let pk = &ws.pk;
    let tt = pk.steps;
    let mrows = pk.moff[tt]; // mixer rows: one per transition

    // 1. Agent networks over the whole episode from h = 0, and the hypernetworks
    //    (which depend only on the state): online on s_t, target on s_{t+1}.
    {
        let Workspace {
            online,
            target: tgc,
            hyper_on,
            hyper_tg,
            ..
        } = ws;
        let (xs, ss, ss_next) = pk.inputs(inp, s);
        let (xs, ss, ss_next) = (&xs, &ss, &ss_next);
        join(
            cfg.threads,
            || {
                agent_forward(al, params, xs, pk, online);
                hyper_forward(ml, params, ss, 0, mrows, hyper_on);
            },
            || {
                agent_forward(al, target, xs, pk, tgc);
                hyper_forward(ml, target, ss_next, 0, mrows, hyper_tg);
            },
        );
    }

    // 2. Chosen-action Q (online) at t, and the bootstrap action's target Q at t+1.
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
                let q_sel = if cfg.double_q {
                    &ws.online.q
                } else {
                    &ws.target.q
                };
                let u_star = fairgne_core::action::greedy(&q_sel[nr * na..(nr + 1) * na], avail);
                ws.q_next[m * n + a] = ws.target.q[nr * na + u_star];
            }
        }
    }

    // 3. Mix, targets, TD error over the real transitions.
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
    ws.targets.resize(batch.steps * batch.episodes, T::ZERO);
    for (m, &i) in pk.padded_index.iter().enumerate() {
        ws.targets[i] = ws.y[m];
    }
    let stats = LossStats {
        loss: sq / denom,
        mask_sum,
        td_abs_mean: abs / denom,
        q_taken_mean: qsum / denom,
        target_mean: ysum / denom,
    };
    let Some(grad) = grad else { return stats };

    // 4. Backward: mixer → dq (agent) and hypernetwork outputs; then in parallel.
    grad.fill(T::ZERO);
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
    stats
}

/// The mixer layout re-based at offset 0 (for the split gradient slice).
fn shift_mixer(ml: &MixerLayout) -> MixerLayout {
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

/// Q-values of the online agent network for every step of a batch, padding
/// included (`(T+1)·B·n × A`), for tests that compare against step-by-step acting.
pub fn agent_q_all<T: Real>(layout: &AgentLayout, params: &[T], batch: &Batch<T>) -> Vec<T> {
    let d = layout.dims;
    let mut pk = Packed::default();
    // Every episode at full length: the packed layout is then the padded one.
    pk.fill(batch, d.n_agents, d.n_actions, d.input_dim(), 0, true, 1);
    let mut c = AgentCache::default();
    let xs = Inputs {
        data: &pk.inputs,
        cols: d.input_dim(),
    };
    agent_forward(layout, params, &xs, &pk, &mut c);
    c.q
}
