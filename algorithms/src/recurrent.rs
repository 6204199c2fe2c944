//! The recurrent agent network over a whole batch, shared by QMIX and MAPPO/IPPO: the
//! batch (`Batch`, time-major and padded as it is assembled) and its packed form (`Packed`:
//! episodes sorted longest first, so the episodes still running at a step are a prefix and
//! padding costs nothing), the forward over every step (`agent_forward`: every feed-forward
//! layer in one gemm, the GRU one gemm per step) and the backward through time
//! (`agent_backward`, then the weight gradients `agent_backward_rec` and
//! `agent_backward_input`). Checked against the plain-loops f64 reference and finite
//! differences in `qmix_tests.rs` and `ppo_tests.rs`.

use fairgne_core::matrix::{
    View, ViewMut, add_col_sums, gemm, linear, linear_sparse_x, relu_backward,
};
use fairgne_core::qnet::{AgentLayout, Tensor, gru_combine};
use fairgne_core::real::Real;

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

/// A batch's agent inputs or states: row-major, `cols` wide; `order`, a permutation of
/// the rows that puts rows alike together (one episode's consecutive steps), for the
/// products that skip zeros.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Inputs<'a, T> {
    pub(crate) data: &'a [T],
    pub(crate) cols: usize,
    pub(crate) order: Option<&'a [u32]>,
}

impl<T: Real> Inputs<'_, T> {
    /// `out[r, :] = b + x[r0 + r, :]·W` for `rows` rows. Observations and states are mostly
    /// 0 (one-hot groups): the product skips the zero terms, the same bits
    /// (`fairgne_core::sgemm::sgemm_sparse_a`).
    pub(crate) fn linear_rows(&self, r0: usize, rows: usize, w: &[T], b: &[T], out: &mut [T]) {
        let (cols, n) = (self.cols, b.len());
        let order = self.order.filter(|o| r0 == 0 && o.len() == rows);
        linear_sparse_x(
            View::new(&self.data[r0 * cols..], rows, cols),
            w,
            b,
            ViewMut::new(out, rows, n),
            order,
        );
    }
    /// `dW += x[r0.., :]ᵀ·dy` over `rows` rows (dense: a tile of 6 features has a non-zero
    /// in most rows, and skipping measured slower).
    pub(crate) fn accumulate_xt_dy(&self, r0: usize, rows: usize, dy: &[T], dw: &mut [T]) {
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
    /// The agent rows and the transitions episode by episode, step by step: the order the
    /// products that skip zeros take them in (rows alike together).
    pub(crate) row_order: Vec<u32>,
    pub(crate) transition_order: Vec<u32>,
}

impl<T: Real> Packed<T> {
    /// The agent inputs (`input_dim` wide), and the states `s_t` and `s_{t+1}` of every
    /// transition (`state_dim` wide).
    pub(crate) fn inputs(
        &self,
        input_dim: usize,
        state_dim: usize,
    ) -> (Inputs<'_, T>, Inputs<'_, T>, Inputs<'_, T>) {
        let (rows, moves) = (Some(&self.row_order[..]), Some(&self.transition_order[..]));
        (
            Inputs {
                data: &self.inputs[..],
                cols: input_dim,
                order: rows,
            },
            Inputs {
                data: &self.states_cur[..],
                cols: state_dim,
                order: moves,
            },
            Inputs {
                data: &self.states_next[..],
                cols: state_dim,
                order: moves,
            },
        )
    }

    /// The packed order (longest first) and offsets of episodes with `lens` transitions
    /// and `n` agents.
    pub(crate) fn set_shape(&mut self, lens: &[usize], n: usize) {
        self.order.clear();
        self.order.extend(0..lens.len());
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
        self.set_orders(n);
    }

    /// [`Packed::row_order`] and [`Packed::transition_order`] from the offsets: packed
    /// episode j is live at observation step t while `j < k[t]`, and has a transition at t
    /// while `j < k[t + 1]`.
    fn set_orders(&mut self, n: usize) {
        let (k, tt) = (&self.k, self.steps);
        self.row_order.clear();
        self.transition_order.clear();
        for j in 0..k[0] {
            for t in (0..=tt).take_while(|&t| j < k[t]) {
                let first = self.off[t] + j * n;
                self.row_order.extend((first..first + n).map(|r| r as u32));
                if t < tt && j < k[t + 1] {
                    self.transition_order.push((self.moff[t] + j) as u32);
                }
            }
        }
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
        let b = batch.episodes;
        self.set_shape(&episode_lengths(batch, full), n);
        let tt = self.steps;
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

/// Each episode's number of transitions: its unmasked ones (the mask is a prefix of ones),
/// or the batch's full length if `full`.
fn episode_lengths<T: Real>(batch: &Batch<T>, full: bool) -> Vec<usize> {
    let (b, tp) = (batch.episodes, batch.steps);
    (0..b)
        .map(|e| {
            if full {
                tp
            } else {
                (0..tp)
                    .filter(|&t| batch.mask[t * b + e] != T::ZERO)
                    .count()
            }
        })
        .collect()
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

pub(crate) fn resize<T: Real>(v: &mut Vec<T>, n: usize) {
    v.resize(n, T::ZERO);
}

/// What [`agent_forward`] keeps: every activation (for the backward), or only the hidden
/// states and Q (the target network: its gates and `h_{t−1}` rows go through per-step
/// scratch, not the full-batch arrays).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Keep {
    All,
    Q,
}

/// Agent network over all observation steps of a packed batch, from h₋₁ = 0.
pub(crate) fn agent_forward<T: Real>(
    l: &AgentLayout,
    p: &[T],
    xs: &Inputs<'_, T>,
    pk: &Packed<T>,
    c: &mut AgentCache<T>,
    keep: Keep,
) {
    let d = l.dims;
    let (h, a) = (d.hidden, d.n_actions);
    let t1 = pk.steps + 1;
    let rows = pk.off[t1];
    // The largest step (step 0: every episode is live) sizes the per-step scratch.
    let kept = if keep == Keep::All { rows } else { pk.off[1] };
    for v in [&mut c.a1, &mut c.hs] {
        resize(v, rows * h);
    }
    for v in [&mut c.hp, &mut c.r, &mut c.z, &mut c.n] {
        resize(v, kept * h);
    }
    resize(&mut c.gi, rows * 3 * h);
    resize(&mut c.gh, kept * 3 * h);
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
    for t in 0..t1 {
        match keep {
            Keep::All => recurrence_step(l, p, pk, c, t),
            Keep::Q => recurrence_step_lean(l, p, pk, c, t),
        }
    }
    linear(
        View::new(&c.hs, rows, h),
        l.fc2_w.of(p),
        l.fc2_b.of(p),
        ViewMut::new(&mut c.q, rows, a),
    );
}

/// Step t of the recurrence, one gemm over the live episodes × agents, keeping
/// `h_{t−1}`, the gates and `W_hh·h` for the backward.
fn recurrence_step<T: Real>(
    l: &AgentLayout,
    p: &[T],
    pk: &Packed<T>,
    c: &mut AgentCache<T>,
    t: usize,
) {
    let h = l.dims.hidden;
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
    let (o, go) = (r0 * h..r1 * h, r0 * 3 * h..r1 * 3 * h);
    let AgentCache {
        gi,
        gh,
        hp,
        hs,
        r,
        z,
        n,
        ..
    } = c;
    let gates = Gates {
        gh: &mut gh[go.clone()],
        r: &mut r[o.clone()],
        z: &mut z[o.clone()],
        n: &mut n[o.clone()],
    };
    gru_step(l, p, &hp[o.clone()], &gi[go], gates, &mut hs[o]);
}

/// One step's gate buffers: `W_hh·h_{t−1}` and r, z, n, for that step's rows.
struct Gates<'a, T> {
    gh: &'a mut [T],
    r: &'a mut [T],
    z: &'a mut [T],
    n: &'a mut [T],
}

/// `h_t` of one step's rows from `h_{t−1}` and their input projection `gi`: one gemm
/// through `W_hh`, then the GRU's gates.
fn gru_step<T: Real>(
    l: &AgentLayout,
    p: &[T],
    h_prev: &[T],
    gi: &[T],
    g: Gates<'_, T>,
    h_out: &mut [T],
) {
    let h = l.dims.hidden;
    let nr = h_prev.len() / h;
    gemm(
        T::ONE,
        View::new(h_prev, nr, h),
        View::new(l.w_hh.of(p), h, 3 * h),
        T::ZERO,
        ViewMut::new(g.gh, nr, 3 * h),
    );
    gru_combine(
        h,
        gi,
        l.b_ih.of(p),
        g.gh,
        l.b_hh.of(p),
        h_prev,
        h_out,
        g.r,
        g.z,
        g.n,
    );
}

/// [`recurrence_step`] keeping only `h_t`: `h_{t−1}` is read where step t−1 wrote it (its
/// live rows are the prefix of that step's), zeros at t = 0, and the gates go through the
/// first rows of the scratch. The same arithmetic on the same values.
fn recurrence_step_lean<T: Real>(
    l: &AgentLayout,
    p: &[T],
    pk: &Packed<T>,
    c: &mut AgentCache<T>,
    t: usize,
) {
    let h = l.dims.hidden;
    let (r0, r1) = (pk.off[t], pk.off[t + 1]);
    let nr = r1 - r0;
    let AgentCache {
        gi,
        gh,
        hp,
        hs,
        r,
        z,
        n,
        ..
    } = c;
    let (done, now) = hs.split_at_mut(r0 * h);
    let h_prev: &[T] = if t == 0 {
        hp[..nr * h].fill(T::ZERO);
        &hp[..nr * h]
    } else {
        let prev = pk.off[t - 1];
        &done[prev * h..(prev + nr) * h]
    };
    let gates = Gates {
        gh: &mut gh[..nr * 3 * h],
        r: &mut r[..nr * h],
        z: &mut z[..nr * h],
        n: &mut n[..nr * h],
    };
    gru_step(
        l,
        p,
        h_prev,
        &gi[r0 * 3 * h..r1 * 3 * h],
        gates,
        &mut now[..nr * h],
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
    relu_backward(da1, &c.a1[..rows * h]);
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

/// Runs two closures, on two threads if `threads > 1`.
pub(crate) fn join<A: Send, B: Send>(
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
        order: Some(&pk.row_order),
    };
    agent_forward(layout, params, &xs, &pk, &mut c, Keep::All);
    c.q
}
