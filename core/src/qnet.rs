//! The agent Q-network (EPyMARL's `RNNAgent`): its flat parameter layout, the
//! one-step forward pass actors use to act, and the small numeric kernels the
//! learner's batched forward/backward is built from.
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

use std::fmt::Debug;
use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

use crate::rng::Rng;

/// The floating-point types the networks run in: `f32` for training and
/// acting, `f64` for gradient checks against finite differences.
pub trait Real:
    Copy
    + Default
    + PartialOrd
    + Debug
    + Send
    + Sync
    + 'static
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
{
    const ZERO: Self;
    const ONE: Self;
    fn from_f64(x: f64) -> Self;
    fn to_f64(self) -> f64;
    /// `e^x`; for `f32` a branch-free polynomial (≈1 ulp) that the compiler
    /// vectorises, because libm's `expf`/`tanhf` calls dominated the GRU.
    fn exp(self) -> Self;
    fn sqrt(self) -> Self;
    fn abs(self) -> Self;
    /// # Safety
    /// Same contract as `matrixmultiply::sgemm`: every index implied by the
    /// dimensions and strides must be inside the allocations.
    unsafe fn gemm_raw(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: *const Self,
        rsa: isize,
        csa: isize,
        b: *const Self,
        rsb: isize,
        csb: isize,
        beta: Self,
        c: *mut Self,
        rsc: isize,
        csc: isize,
    );

    #[inline(always)]
    fn max(self, other: Self) -> Self {
        if self > other { self } else { other }
    }
    #[inline(always)]
    fn sigmoid(self) -> Self {
        Self::ONE / (Self::ONE + (-self).exp())
    }
    #[inline(always)]
    fn tanh(self) -> Self {
        // 1 − 2/(e^{2x} + 1): exact in exact arithmetic, saturates cleanly.
        let two = Self::ONE + Self::ONE;
        Self::ONE - two / ((two * self).exp() + Self::ONE)
    }
}

/// `e^x` for `f32`: Cody–Waite range reduction and a degree-7 Taylor
/// polynomial on |r| ≤ ln2/2 (truncation error < 1e-8 relative).
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round x·log2(e) to the nearest integer n with the 1.5·2^23 trick: the sum's
    // low mantissa bits *are* n, so no (scalar, saturating) float→int cast is needed.
    let t = x * std::f32::consts::LOG2_E + 12_582_912.0;
    let n = t - 12_582_912.0;
    let ni = (t.to_bits() as i32).wrapping_sub(0x4B40_0000);
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    let scale = f32::from_bits(((ni + 127) << 23) as u32);
    p * scale
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    #[inline(always)]
    fn from_f64(x: f64) -> Self {
        x as f32
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn exp(self) -> Self {
        exp_f32(self)
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    #[inline(always)]
    fn abs(self) -> Self {
        f32::abs(self)
    }
    unsafe fn gemm_raw(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: *const Self,
        rsa: isize,
        csa: isize,
        b: *const Self,
        rsb: isize,
        csb: isize,
        beta: Self,
        c: *mut Self,
        rsc: isize,
        csc: isize,
    ) {
        // SAFETY: forwarded contract; the direct kernel wrote the leading `done` columns,
        // `matrixmultiply` takes the rest (offsets stay inside B's and C's columns).
        unsafe {
            let done = crate::sgemm::sgemm_direct(
                m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc,
            );
            if done < n {
                let (b, c) = (b.offset(done as isize * csb), c.offset(done as isize * csc));
                matrixmultiply::sgemm(
                    m,
                    k,
                    n - done,
                    alpha,
                    a,
                    rsa,
                    csa,
                    b,
                    rsb,
                    csb,
                    beta,
                    c,
                    rsc,
                    csc,
                )
            }
        }
    }
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    #[inline(always)]
    fn from_f64(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
    #[inline(always)]
    fn exp(self) -> Self {
        f64::exp(self)
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    #[inline(always)]
    fn abs(self) -> Self {
        f64::abs(self)
    }
    #[inline(always)]
    fn tanh(self) -> Self {
        f64::tanh(self)
    }
    unsafe fn gemm_raw(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: *const Self,
        rsa: isize,
        csa: isize,
        b: *const Self,
        rsb: isize,
        csb: isize,
        beta: Self,
        c: *mut Self,
        rsc: isize,
        csc: isize,
    ) {
        // SAFETY: forwarded contract.
        unsafe {
            matrixmultiply::dgemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc)
        }
    }
}

/// Defines `fn name<T: Real>(..)` whose body is compiled three times — for
/// AVX-512, AVX2 and the baseline — and picks the best one the CPU has at run
/// time. Used for the element-wise loops (GRU gates, sparse layers), which the
/// baseline x86-64 target only vectorises 4 wide. Rust never contracts `a·b + c`
/// into an FMA, so every variant computes bit-identical results.
#[macro_export]
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident<$t:ident: Real>($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        $vis fn $name<$t: $crate::qnet::Real>($($arg: $ty),*) {
            #[inline(always)]
            fn imp<$t: $crate::qnet::Real>($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                unsafe fn avx512<$t: $crate::qnet::Real>($($arg: $ty),*) {
                    imp($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2<$t: $crate::qnet::Real>($($arg: $ty),*) {
                    imp($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                {
                    // SAFETY: the CPU has the features (checked just above).
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            imp($($arg),*)
        }
    };
}

/// A read-only strided matrix view.
#[derive(Debug, Clone, Copy)]
pub struct View<'a, T> {
    pub data: &'a [T],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl<'a, T> View<'a, T> {
    /// Row-major `rows × cols` at the start of `data`.
    pub fn new(data: &'a [T], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }
    /// Row-major with an explicit row stride (a column block of a wider matrix).
    pub fn strided(data: &'a [T], rows: usize, cols: usize, rs: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs,
            cs: 1,
        }
    }
    /// The transpose (free: swaps the strides).
    pub fn t(self) -> Self {
        Self {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }
}

/// A mutable strided matrix view.
#[derive(Debug)]
pub struct ViewMut<'a, T> {
    pub data: &'a mut [T],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl<'a, T> ViewMut<'a, T> {
    pub fn new(data: &'a mut [T], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }
    pub fn strided(data: &'a mut [T], rows: usize, cols: usize, rs: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs,
            cs: 1,
        }
    }
}

fn span(rows: usize, cols: usize, rs: usize, cs: usize) -> usize {
    if rows == 0 || cols == 0 {
        0
    } else {
        (rows - 1) * rs + (cols - 1) * cs + 1
    }
}

/// `C ← α·A·B + β·C` (β = 0 means C is not read). Panics on mismatched
/// shapes or views that do not fit their slices: those are programming errors.
pub fn gemm<T: Real>(alpha: T, a: View<'_, T>, b: View<'_, T>, beta: T, c: ViewMut<'_, T>) {
    assert_eq!(a.cols, b.rows, "gemm: inner dimensions differ");
    assert_eq!(
        (a.rows, b.cols),
        (c.rows, c.cols),
        "gemm: output shape differs"
    );
    assert!(
        span(a.rows, a.cols, a.rs, a.cs) <= a.data.len(),
        "gemm: A out of bounds"
    );
    assert!(
        span(b.rows, b.cols, b.rs, b.cs) <= b.data.len(),
        "gemm: B out of bounds"
    );
    assert!(
        span(c.rows, c.cols, c.rs, c.cs) <= c.data.len(),
        "gemm: C out of bounds"
    );
    if c.rows == 0 || c.cols == 0 {
        return;
    }
    // SAFETY: the spans were checked against the slices above.
    unsafe {
        T::gemm_raw(
            a.rows,
            a.cols,
            b.cols,
            alpha,
            a.data.as_ptr(),
            a.rs as isize,
            a.cs as isize,
            b.data.as_ptr(),
            b.rs as isize,
            b.cs as isize,
            beta,
            c.data.as_mut_ptr(),
            c.rs as isize,
            c.cs as isize,
        );
    }
}

/// `out[r, :] = x[r, :]·W + b` for row-major `x` (`rows × k`), `W` (`k × n`).
pub fn linear<T: Real>(x: View<'_, T>, w: &[T], b: &[T], out: ViewMut<'_, T>) {
    let n = b.len();
    let (rows, rs) = (out.rows, out.rs);
    let data = out.data;
    gemm(
        T::ONE,
        x,
        View::new(w, x.cols, n),
        T::ZERO,
        ViewMut::strided(data, rows, n, rs),
    );
    add_bias(&mut data[..], rows, rs, b);
}

multiversion! {
/// `out[r, :n] += b` for `rows` rows of stride `rs`.
pub fn add_bias<T: Real>(out: &mut [T], rows: usize, rs: usize, b: &[T]) {
    let n = b.len();
    for r in 0..rows {
        for (o, &bj) in out[r * rs..r * rs + n].iter_mut().zip(b) {
            *o += bj;
        }
    }
}
}

/// `db[j] += Σ_r g[r, j]`.
pub fn add_col_sums<T: Real>(g: View<'_, T>, db: &mut [T]) {
    for r in 0..g.rows {
        let row = &g.data[r * g.rs..];
        for j in 0..g.cols {
            db[j] += row[j * g.cs];
        }
    }
}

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

/// A row-compressed sparse matrix. Observations and states are mostly 0/1
/// one-hot groups (~27% non-zero), so the input layers (fc1 and the fused
/// hypernetwork layer) multiply only the non-zeros.
#[derive(Debug, Clone, Default)]
pub struct Csr<T> {
    pub rows: usize,
    pub cols: usize,
    pub row_ptr: Vec<u32>,
    pub col: Vec<u32>,
    pub val: Vec<T>,
}

impl<T: Real> Csr<T> {
    /// Rebuilds from a dense row-major `rows × cols` matrix (reusing the buffers).
    pub fn fill_from_dense(&mut self, data: &[T], rows: usize, cols: usize) {
        self.rows = rows;
        self.cols = cols;
        self.row_ptr.clear();
        self.row_ptr.push(0);
        // Branch-free: write every entry, advance only past non-zeros (27%
        // random density would mispredict a branch half the time).
        self.col.resize(rows * cols, 0);
        self.val.resize(rows * cols, T::ZERO);
        let mut nnz = 0;
        for r in 0..rows {
            for (c, &v) in data[r * cols..(r + 1) * cols].iter().enumerate() {
                self.col[nnz] = c as u32;
                self.val[nnz] = v;
                nnz += (v != T::ZERO) as usize;
            }
            self.row_ptr.push(nnz as u32);
        }
        self.col.truncate(nnz);
        self.val.truncate(nnz);
    }

    /// `out[r, :] = b + Σ_k x[r0 + r, k]·W[k, :]` for `r` in `0..out_rows`
    /// (`W` is `cols × n`, `out` is `out_rows × n`).
    pub fn linear_rows(&self, r0: usize, out_rows: usize, w: &[T], b: &[T], out: &mut [T]) {
        csr_linear_rows(&self.row_ptr, &self.col, &self.val, r0, out_rows, w, b, out);
    }

    /// `dW[k, :] += Σ_r x[r0 + r, k]·dy[r, :]` (the weight gradient `Xᵀ·dY`).
    pub fn accumulate_xt_dy(&self, r0: usize, dy_rows: usize, dy: &[T], dw: &mut [T]) {
        csr_accumulate(&self.row_ptr, &self.col, &self.val, r0, dy_rows, dy, dw);
    }
}

multiversion! {
fn csr_linear_rows<T: Real>(
    row_ptr: &[u32],
    col: &[u32],
    val: &[T],
    r0: usize,
    out_rows: usize,
    w: &[T],
    b: &[T],
    out: &mut [T],
) {
    let n = b.len();
    for r in 0..out_rows {
        let o = &mut out[r * n..(r + 1) * n];
        o.copy_from_slice(b);
        let (s, e) = (row_ptr[r0 + r] as usize, row_ptr[r0 + r + 1] as usize);
        for (&k, &v) in col[s..e].iter().zip(&val[s..e]) {
            let wr = &w[k as usize * n..(k as usize + 1) * n];
            for (oj, &wj) in o.iter_mut().zip(wr) {
                *oj += v * wj;
            }
        }
    }
}
}

multiversion! {
fn csr_accumulate<T: Real>(
    row_ptr: &[u32],
    col: &[u32],
    val: &[T],
    r0: usize,
    dy_rows: usize,
    dy: &[T],
    dw: &mut [T],
) {
    let n = dy.len() / dy_rows.max(1);
    for r in 0..dy_rows {
        let d = &dy[r * n..(r + 1) * n];
        let (s, e) = (row_ptr[r0 + r] as usize, row_ptr[r0 + r + 1] as usize);
        for (&k, &v) in col[s..e].iter().zip(&val[s..e]) {
            let g = &mut dw[k as usize * n..(k as usize + 1) * n];
            for (gj, &dj) in g.iter_mut().zip(d) {
                *gj += v * dj;
            }
        }
    }
}
}

multiversion! {
/// `out = x·W + b` for a handful of rows (acting): row-by-row axpy over the
/// non-zero inputs, which beats a packed gemm at this size.
pub fn linear_small<T: Real>(x: &[T], k: usize, w: &[T], b: &[T], out: &mut [T]) {
    let n = b.len();
    let rows = x.len() / k;
    for r in 0..rows {
        let o = &mut out[r * n..(r + 1) * n];
        o.copy_from_slice(b);
        for (i, &v) in x[r * k..(r + 1) * k].iter().enumerate() {
            if v != T::ZERO {
                for (oj, &wj) in o.iter_mut().zip(&w[i * n..(i + 1) * n]) {
                    *oj += v * wj;
                }
            }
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

/// Greedy action among the available ones (first maximum on ties, like
/// `torch.argmax`); action 0 (noop) if none is marked available.
pub fn greedy<T: Real>(q: &[T], avail: &[bool]) -> usize {
    let mut best: Option<(usize, T)> = None;
    for (a, (&v, &ok)) in q.iter().zip(avail).enumerate() {
        if ok && best.is_none_or(|(_, b)| v > b) {
            best = Some((a, v));
        }
    }
    best.map_or(0, |(a, _)| a)
}

/// EPyMARL's ε-greedy selector for one agent: one uniform draw; below ε a
/// uniformly random *available* action, otherwise the masked argmax.
pub fn epsilon_greedy<T: Real>(q: &[T], avail: &[bool], epsilon: f64, rng: &mut Rng) -> usize {
    if rng.next_f64() < epsilon {
        rng.choose_set(avail).unwrap_or(0)
    } else {
        greedy(q, avail)
    }
}

/// The `1e-10` inside EPyMARL's `log(p + ·)` (log-probabilities and entropy).
pub const LOG_EPS: f64 = 1e-10;

/// A softmax over the available actions (the policy head of MAPPO/IPPO): unavailable
/// actions get probability exactly 0, as with EPyMARL's logits of −1e10. With none
/// available the distribution is uniform over all (EPyMARL's softmax of all −1e10).
pub fn masked_softmax<T: Real>(logits: &[T], avail: &[bool], p: &mut [f64]) {
    let max = logits
        .iter()
        .zip(avail)
        .filter(|&(_, &ok)| ok)
        .map(|(&z, _)| z.to_f64())
        .fold(f64::NEG_INFINITY, f64::max);
    if max == f64::NEG_INFINITY {
        p.fill(1.0 / p.len() as f64);
        return;
    }
    let mut sum = 0.0;
    for ((pi, &z), &ok) in p.iter_mut().zip(logits).zip(avail) {
        *pi = if ok { (z.to_f64() - max).exp() } else { 0.0 };
        sum += *pi;
    }
    for pi in p.iter_mut() {
        *pi /= sum;
    }
}

/// One draw from the masked softmax of `logits` (one uniform, inverse CDF) and the drawn
/// action's `ln(p + 1e-10)`: how MAPPO/IPPO actors act (EPyMARL's `soft_policies`, no ε).
pub fn sample_policy<T: Real>(logits: &[T], avail: &[bool], rng: &mut Rng) -> (usize, f64) {
    let mut p = [0.0f64; 32];
    assert!(logits.len() <= p.len(), "sample_policy: at most 32 actions");
    let p = &mut p[..logits.len()];
    masked_softmax(logits, avail, p);
    let u = rng.next_f64();
    let mut acc = 0.0;
    let mut pick = None;
    for (a, &pa) in p.iter().enumerate() {
        if pa > 0.0 {
            acc += pa;
            pick = Some(a);
            if u < acc {
                break;
            }
        }
    }
    let a = pick.unwrap_or(0);
    (a, (p[a] + LOG_EPS).ln())
}

/// How an episode's actions are chosen from the agent network's outputs: one rule for the
/// in-process trainer and the actors, so the two draw the same actions from the same stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ActionRule {
    /// QMIX: ε-greedy over the available actions' Q-values.
    EpsilonGreedy(f64),
    /// MAPPO/IPPO: one draw from the masked softmax of the logits; the drawn action's
    /// log-probability is recorded with the episode (the behaviour policy's).
    Sample,
    /// The highest available output (the most probable action of a policy).
    Greedy,
}

impl ActionRule {
    /// One agent's action from its outputs `q` and availability `avail`, and the action's
    /// behaviour log-probability (0 unless [`ActionRule::Sample`]). ε-greedy and sampling
    /// draw exactly one uniform from `rng` (ε-greedy a second one when it explores);
    /// greedy draws none.
    pub fn choose<T: Real>(self, q: &[T], avail: &[bool], rng: &mut Rng) -> (usize, f32) {
        match self {
            ActionRule::EpsilonGreedy(epsilon) => (epsilon_greedy(q, avail, epsilon, rng), 0.0),
            ActionRule::Sample => {
                let (a, logp) = sample_policy(q, avail, rng);
                (a, logp as f32)
            }
            ActionRule::Greedy => (greedy(q, avail), 0.0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_softmax_on_hand_made_logits() {
        let mut p = [0.0; 4];
        // ln 1, ln 3 available; the large logit is masked out.
        masked_softmax(
            &[0.0f64, 3f64.ln(), 50.0, 1.0],
            &[true, true, false, false],
            &mut p,
        );
        assert!(
            (p[0] - 0.25).abs() < 1e-15 && (p[1] - 0.75).abs() < 1e-15,
            "{p:?}"
        );
        assert_eq!((p[2], p[3]), (0.0, 0.0));
        masked_softmax(&[1.0f64, 2.0, 3.0, 4.0], &[false; 4], &mut p);
        assert_eq!(p, [0.25; 4]);
    }

    #[test]
    fn sampling_draws_only_available_actions_at_their_probabilities() {
        let logits = [0.0f32, 3f32.ln(), 9.0, 0.0];
        let avail = [true, true, false, false];
        let mut rng = Rng::derive(7, 0);
        let mut counts = [0u32; 4];
        for _ in 0..40_000 {
            let (a, logp) = sample_policy(&logits, &avail, &mut rng);
            counts[a] += 1;
            let want = if a == 0 { 0.25f64 } else { 0.75 };
            assert!((logp - (want + LOG_EPS).ln()).abs() < 1e-6, "{a} {logp}");
        }
        assert_eq!((counts[2], counts[3]), (0, 0));
        let share = counts[1] as f64 / 40_000.0;
        assert!((share - 0.75).abs() < 0.01, "{counts:?}");
    }

    #[test]
    fn fast_exp_matches_std_to_a_few_ulp() {
        let mut x = -80.0f32;
        while x < 80.0 {
            let (got, want) = (exp_f32(x) as f64, (x as f64).exp());
            assert!(
                ((got - want) / want).abs() < 4e-7,
                "exp({x}) = {got}, want {want}"
            );
            x += 0.0137;
        }
        assert!((0.3f32.tanh() as f64 - <f32 as Real>::tanh(0.3) as f64).abs() < 1e-7);
    }

    #[test]
    fn gemm_handles_transposes_and_strides() {
        // A = [[1,2,3],[4,5,6]], B = [[1,0],[0,1],[1,1]] → A·B = [[4,5],[10,11]]
        let a = [1.0f64, 2.0, 3.0, 4.0, 5.0, 6.0];
        let b = [1.0f64, 0.0, 0.0, 1.0, 1.0, 1.0];
        let mut c = [0.0f64; 4];
        gemm(
            1.0,
            View::new(&a, 2, 3),
            View::new(&b, 3, 2),
            0.0,
            ViewMut::new(&mut c, 2, 2),
        );
        assert_eq!(c, [4.0, 5.0, 10.0, 11.0]);
        // Aᵀ·A (3×3) via the transposed view: first row = [17, 22, 27].
        let mut d = [0.0f64; 9];
        gemm(
            1.0,
            View::new(&a, 2, 3).t(),
            View::new(&a, 2, 3),
            0.0,
            ViewMut::new(&mut d, 3, 3),
        );
        assert_eq!(&d[..3], &[17.0, 22.0, 27.0]);
        // Accumulate into a column block of a wider matrix (row stride 3).
        let mut e = [1.0f64; 6];
        gemm(
            1.0,
            View::new(&a, 2, 3),
            View::new(&b, 3, 2),
            1.0,
            ViewMut::strided(&mut e, 2, 2, 3),
        );
        assert_eq!(e, [5.0, 6.0, 1.0, 11.0, 12.0, 1.0]);
    }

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

    #[test]
    fn greedy_respects_the_mask_and_epsilon_explores_only_available() {
        let q = [5.0f32, 9.0, 1.0, 7.0];
        assert_eq!(greedy(&q, &[true, false, true, true]), 3);
        assert_eq!(greedy(&q, &[false, false, false, false]), 0);
        let mut rng = Rng::seed_from_u64(4);
        let avail = [true, false, true, false];
        let mut seen = [0; 4];
        for _ in 0..400 {
            seen[epsilon_greedy(&q, &avail, 1.0, &mut rng)] += 1;
        }
        assert_eq!((seen[1], seen[3]), (0, 0));
        assert!(seen[0] > 150 && seen[2] > 150, "{seen:?}");
        assert_eq!(
            epsilon_greedy(&q, &[false, true, true, false], 0.0, &mut rng),
            1
        );
    }
}
