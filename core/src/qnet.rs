//! The agent Q-network (EPyMARL's `RNNAgent`): its flat parameter layout and the
//! one-step forward pass actors use to act (the learner's batched forward/backward is in
//! `fairgne-learner`; the kernels both use are in [`crate::matrix`]).
//!
//! Network, parameters shared by all agents (PyTorch semantics):
//! `x = obs ‖ one_hot(agent) [‖ one_hot(last action)]` → `fc1` (64) → ReLU →
//! `GRUCell` (64) → `fc2` (n_actions).
//!
//! Parameters live in one flat `[T]` so that the learner can publish them as a
//! single `[f32]` over shared memory and the optimiser can treat them as one
//! vector. Weight matrices are stored **input-major** (`[fan_in][fan_out]`,
//! i.e. PyTorch's `weight.T`) so that a row-major activation matrix times the
//! weight is a plain row-major gemm. The GRU's gate blocks are in PyTorch's
//! order `r, z, n`.

use crate::matrix::linear_small;
use crate::multiversion;
use crate::real::Real;
use crate::rng::Rng;

/// One tensor of a flat parameter vector.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tensor {
    pub name: &'static str,
    pub offset: usize,
    pub rows: usize,
    pub cols: usize,
    /// PyTorch's default init draws U(−1/√fan_in, 1/√fan_in) for Linear and
    /// GRUCell weights and biases alike (GRUCell's fan_in is its hidden size).
    pub fan_in: usize,
}

impl Tensor {
    pub fn len(&self) -> usize {
        self.rows * self.cols
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len()
    }
    pub fn of<'a, T>(&self, params: &'a [T]) -> &'a [T] {
        &params[self.range()]
    }
}

/// Appends tensors one after another from a base offset.
#[derive(Debug)]
pub struct LayoutBuilder {
    next: usize,
}

impl LayoutBuilder {
    pub fn new(base: usize) -> Self {
        Self { next: base }
    }
    pub fn tensor(
        &mut self,
        name: &'static str,
        rows: usize,
        cols: usize,
        fan_in: usize,
    ) -> Tensor {
        let t = Tensor {
            name,
            offset: self.next,
            rows,
            cols,
            fan_in,
        };
        self.next += rows * cols;
        t
    }
    pub fn end(&self) -> usize {
        self.next
    }
}

/// Fills every tensor with U(−1/√fan_in, 1/√fan_in), in layout order.
pub fn init_uniform<T: Real>(tensors: &[&Tensor], params: &mut [T], rng: &mut Rng) {
    for t in tensors {
        let bound = 1.0 / (t.fan_in as f64).sqrt();
        for p in &mut params[t.range()] {
            *p = T::from_f64((2.0 * rng.next_f64() - 1.0) * bound);
        }
    }
}

/// Shapes of the agent network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct AgentDims {
    pub obs_dim: usize,
    pub n_agents: usize,
    pub n_actions: usize,
    pub hidden: usize,
    /// EPyMARL's `obs_last_action`: append the one-hot of the agent's previous
    /// action (zeros at t = 0).
    pub last_action: bool,
}

impl AgentDims {
    pub fn input_dim(&self) -> usize {
        self.obs_dim + self.n_agents + if self.last_action { self.n_actions } else { 0 }
    }
}

/// Named offsets of the agent network inside a flat parameter vector.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AgentLayout {
    pub dims: AgentDims,
    pub fc1_w: Tensor,
    pub fc1_b: Tensor,
    pub w_ih: Tensor,
    pub b_ih: Tensor,
    pub w_hh: Tensor,
    pub b_hh: Tensor,
    pub fc2_w: Tensor,
    pub fc2_b: Tensor,
}

impl AgentLayout {
    /// The agent network's tensors, starting at `base` in the flat vector.
    pub fn new(dims: AgentDims, base: usize) -> Self {
        let (i, h, a) = (dims.input_dim(), dims.hidden, dims.n_actions);
        let mut b = LayoutBuilder::new(base);
        Self {
            dims,
            fc1_w: b.tensor("agent.fc1.weight", i, h, i),
            fc1_b: b.tensor("agent.fc1.bias", 1, h, i),
            w_ih: b.tensor("agent.rnn.weight_ih", h, 3 * h, h),
            b_ih: b.tensor("agent.rnn.bias_ih", 1, 3 * h, h),
            w_hh: b.tensor("agent.rnn.weight_hh", h, 3 * h, h),
            b_hh: b.tensor("agent.rnn.bias_hh", 1, 3 * h, h),
            fc2_w: b.tensor("agent.fc2.weight", h, a, h),
            fc2_b: b.tensor("agent.fc2.bias", 1, a, h),
        }
    }
    pub fn tensors(&self) -> [&Tensor; 8] {
        [
            &self.fc1_w,
            &self.fc1_b,
            &self.w_ih,
            &self.b_ih,
            &self.w_hh,
            &self.b_hh,
            &self.fc2_w,
            &self.fc2_b,
        ]
    }
    pub fn start(&self) -> usize {
        self.fc1_w.offset
    }
    pub fn end(&self) -> usize {
        self.fc2_b.offset + self.fc2_b.len()
    }
    pub fn len(&self) -> usize {
        self.end() - self.start()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Writes one agent's network input: `obs ‖ one_hot(agent) [‖ one_hot(last)]`.
pub fn write_input<T: Real>(
    dims: &AgentDims,
    obs: &[T],
    agent: usize,
    last_action: Option<usize>,
    out: &mut [T],
) {
    debug_assert_eq!(out.len(), dims.input_dim());
    out[..dims.obs_dim].copy_from_slice(obs);
    let ids = &mut out[dims.obs_dim..dims.obs_dim + dims.n_agents];
    ids.fill(T::ZERO);
    ids[agent] = T::ONE;
    if dims.last_action {
        let la = &mut out[dims.obs_dim + dims.n_agents..];
        la.fill(T::ZERO);
        if let Some(a) = last_action {
            la[a] = T::ONE;
        }
    }
}

multiversion! {
/// PyTorch `GRUCell` on a batch of rows, from the two bias-free projections
/// `gi = x·W_ih`, `gh = h·W_hh` (each `rows × 3H`, blocks r, z, n):
/// `r = σ(gi_r + b_ir + gh_r + b_hr)`, `z = σ(gi_z + b_iz + gh_z + b_hz)`,
/// `n = tanh(gi_n + b_in + r ⊙ (gh_n + b_hn))`, `h' = (1 − z) ⊙ n + z ⊙ h`.
/// Writes `r`, `z`, `n` (`rows × H`) for backward. The biases are added here,
/// not by the gemms, so no separate pass copies them into every row.
pub fn gru_combine<T: Real>(
    hidden: usize,
    gi: &[T],
    b_ih: &[T],
    gh: &[T],
    b_hh: &[T],
    h_prev: &[T],
    h_out: &mut [T],
    r_out: &mut [T],
    z_out: &mut [T],
    n_out: &mut [T],
) {
    let h = hidden;
    let rows = h_prev.len() / h;
    let (bir, biz, bin) = (&b_ih[..h], &b_ih[h..2 * h], &b_ih[2 * h..3 * h]);
    let (bhr, bhz, bhn) = (&b_hh[..h], &b_hh[h..2 * h], &b_hh[2 * h..3 * h]);
    for row in 0..rows {
        let gi = &gi[row * 3 * h..(row + 1) * 3 * h];
        let gh = &gh[row * 3 * h..(row + 1) * 3 * h];
        let (gir, giz, gin) = (&gi[..h], &gi[h..2 * h], &gi[2 * h..3 * h]);
        let (ghr, ghz, ghn) = (&gh[..h], &gh[h..2 * h], &gh[2 * h..3 * h]);
        let hp = &h_prev[row * h..(row + 1) * h];
        let ho = &mut h_out[row * h..(row + 1) * h];
        let ro = &mut r_out[row * h..(row + 1) * h];
        let zo = &mut z_out[row * h..(row + 1) * h];
        let no = &mut n_out[row * h..(row + 1) * h];
        for j in 0..h {
            let r = (gir[j] + bir[j] + ghr[j] + bhr[j]).sigmoid();
            let z = (giz[j] + biz[j] + ghz[j] + bhz[j]).sigmoid();
            let n = (gin[j] + bin[j] + r * (ghn[j] + bhn[j])).tanh();
            ro[j] = r;
            zo[j] = z;
            no[j] = n;
            ho[j] = (T::ONE - z) * n + z * hp[j];
        }
    }
}
}

/// Scratch buffers for [`agent_step`], sized for `rows` agents.
#[derive(Debug, Clone, Default)]
pub struct StepScratch<T> {
    a1: Vec<T>,
    gi: Vec<T>,
    gh: Vec<T>,
    h_new: Vec<T>,
    r: Vec<T>,
    z: Vec<T>,
    n: Vec<T>,
    zeros: Vec<T>,
}

/// One forward step of the agent network for `rows` agents at once (the
/// acting path): `x` is `rows × input_dim`, `h` (`rows × H`) is updated in
/// place, `q` (`rows × n_actions`) receives the Q-values.
pub fn agent_step<T: Real>(
    layout: &AgentLayout,
    params: &[T],
    x: &[T],
    h: &mut [T],
    q: &mut [T],
    scratch: &mut StepScratch<T>,
) {
    let d = layout.dims;
    let (hd, i) = (d.hidden, d.input_dim());
    let rows = x.len() / i;
    assert_eq!(x.len(), rows * i, "agent_step: input length");
    assert_eq!(h.len(), rows * hd, "agent_step: hidden length");
    assert_eq!(q.len(), rows * d.n_actions, "agent_step: q length");
    let s = scratch;
    s.a1.resize(rows * hd, T::ZERO);
    s.gi.resize(rows * 3 * hd, T::ZERO);
    s.gh.resize(rows * 3 * hd, T::ZERO);
    s.zeros.resize(3 * hd, T::ZERO);
    for v in [&mut s.h_new, &mut s.r, &mut s.z, &mut s.n] {
        v.resize(rows * hd, T::ZERO);
    }
    linear_small(
        x,
        i,
        layout.fc1_w.of(params),
        layout.fc1_b.of(params),
        &mut s.a1,
    );
    for v in &mut s.a1 {
        *v = v.max(T::ZERO);
    }
    linear_small(&s.a1, hd, layout.w_ih.of(params), &s.zeros, &mut s.gi);
    linear_small(h, hd, layout.w_hh.of(params), &s.zeros, &mut s.gh);
    gru_combine(
        hd,
        &s.gi,
        layout.b_ih.of(params),
        &s.gh,
        layout.b_hh.of(params),
        h,
        &mut s.h_new,
        &mut s.r,
        &mut s.z,
        &mut s.n,
    );
    h.copy_from_slice(&s.h_new);
    linear_small(h, hd, layout.fc2_w.of(params), layout.fc2_b.of(params), q);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_contiguous_with_named_tensors() {
        let dims = AgentDims {
            obs_dim: 73,
            n_agents: 3,
            n_actions: 10,
            hidden: 64,
            last_action: false,
        };
        let l = AgentLayout::new(dims, 0);
        assert_eq!(dims.input_dim(), 76);
        let mut next = 0;
        for t in l.tensors() {
            assert_eq!(t.offset, next, "{}", t.name);
            next += t.len();
        }
        assert_eq!(l.len(), 76 * 64 + 64 + 2 * (64 * 192 + 192) + 64 * 10 + 10);
        let with_last = AgentDims {
            last_action: true,
            ..dims
        };
        assert_eq!(with_last.input_dim(), 86);
    }

    #[test]
    fn gru_step_matches_hand_computation() {
        // hidden 1, input 1: weights chosen so every gate is computable by hand.
        let dims = AgentDims {
            obs_dim: 0,
            n_agents: 1,
            n_actions: 2,
            hidden: 1,
            last_action: false,
        };
        let l = AgentLayout::new(dims, 0);
        let mut p = vec![0.0f64; l.len()];
        p[l.fc1_w.offset] = 1.0; // a1 = relu(1·1 + 0) = 1
        p[l.w_ih.range()].copy_from_slice(&[0.5, -0.5, 1.0]); // gi = [0.5, −0.5, 1]
        p[l.w_hh.range()].copy_from_slice(&[1.0, 1.0, 2.0]); // gh = h·[1,1,2]
        p[l.fc2_w.range()].copy_from_slice(&[1.0, -1.0]);
        p[l.fc2_b.range()].copy_from_slice(&[0.0, 0.25]);
        let x = [1.0];
        let mut h = [0.5];
        let mut q = [0.0; 2];
        agent_step(&l, &p, &x, &mut h, &mut q, &mut StepScratch::default());
        let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
        let r = sig(0.5 + 0.5);
        let z = sig(-0.5 + 0.5);
        let n = (1.0 + r * 1.0).tanh();
        let want = (1.0 - z) * n + z * 0.5;
        assert!((h[0] - want).abs() < 1e-12);
        assert!((q[0] - want).abs() < 1e-12 && (q[1] - (0.25 - want)).abs() < 1e-12);
    }
}
