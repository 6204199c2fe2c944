//! A packing-free f32 gemm for the learner's products with a short inner dimension.
//!
//! `matrixmultiply` packs both operands into panels on every call. That pays off when the
//! inner dimension k is long, but most of a QMIX update is products with k = 64 or 192
//! (the GRU's per-step `h·W_hh` over ~100 rows, every layer applied to all timesteps):
//! there the copies cost about half as much as the arithmetic (`pack_avx512` was 19 % of an
//! update against 39 % in the kernel). With k this short a row panel of A and a column
//! panel of B are read straight from memory; B and C must be row-major (unit column stride),
//! A may have any strides (its elements are broadcast one at a time).
//!
//! Each output tile of `MR × NR` is kept in registers (6 × 32 on AVX-512: 12 zmm
//! accumulators; 6 × 16 on AVX2) and accumulated over p = 0..k in order with fused
//! multiply-adds, then written as `α·acc + β·C`. The result does not depend on the tiling,
//! so it is the same whichever tile width runs, for every thread count.

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use crate::strided::{Shape, Strided, StridedMut};

/// The inner dimension is cut into blocks of at most this many, so a tile's panel of B
/// stays in cache; each block after the first accumulates into C.
pub const MAX_K: usize = 256;

const MR: usize = 6;

/// The largest transposed B (k·n elements) copied to row-major for the direct kernel.
const MAX_TRANSPOSE: usize = 1 << 16;

/// The narrow tile's width: the columns past the last full `NR` panel are done by
/// 16-wide panels, and the last fewer than 16 through a zero-padded copy of their B and C.
const NARROW: usize = 16;

thread_local! {
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// B's and C's last `< NARROW` columns, padded to `NARROW`.
    static PAD: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

static ENABLED: AtomicBool = AtomicBool::new(true);

/// The multiply-adds [`sgemm_sparse_a`] has skipped, process-wide (one relaxed add per
/// call), so a benchmark can count the FLOPs an update does.
static SKIPPED: AtomicU64 = AtomicU64::new(0);

/// The multiply-adds the products that skip zeros have left out so far, in this process.
pub fn skipped_fmas() -> u64 {
    SKIPPED.load(Ordering::Relaxed)
}

/// Turns the direct kernel on (the default) or off process-wide, so a benchmark can run
/// the `matrixmultiply`-only baseline in the same process.
pub fn set_enabled(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// One `R × NR` tile: `C[..R, ..NR] ← α·A[..R, :k]·B[:k, ..NR] + β·C`, its rows of A and C
/// at the element offsets `ar` and `cr`. The inner indices are `0..len` (`len` = k), or
/// where `INDEXED` the `len` ascending ones at `idx` (the chains skip the p where every
/// row of the tile's A is 0: [`panels_sparse`]). The kernel below [`blocked`] (the tile, the
/// panels and the [`Panels`] they are called through) takes its operands as scalars, not as
/// [`Strided`]: with the structs in the `#[target_feature]` function's signature LLVM kept
/// the accumulators in memory (a store per FMA, updates 1.6–1.9× slower, `ROOFLINE=only
/// cargo bench -p fairgne-learner --bench qmix_update`).
///
/// # Safety
/// Every index implied by the offsets, `len` (or `idx`) and the strides is inside its
/// allocation.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile<const R: usize, const NR: usize, const INDEXED: bool>(
    idx: *const u32,
    len: usize,
    alpha: f32,
    a: *const f32,
    ar: &[isize; MR],
    csa: isize,
    b: *const f32,
    rsb: isize,
    beta: f32,
    c: *mut f32,
    cr: &[isize; MR],
) {
    let mut acc = [[0.0f32; NR]; R];
    for q in 0..len {
        // SAFETY: q < len entries of `idx`, each a valid p.
        let p = if INDEXED {
            unsafe { *idx.add(q) as isize }
        } else {
            q as isize
        };
        let bp = unsafe { b.offset(p * rsb) };
        let mut brow = [0.0f32; NR];
        for (j, v) in brow.iter_mut().enumerate() {
            *v = unsafe { *bp.add(j) };
        }
        for (i, row) in acc.iter_mut().enumerate() {
            // SAFETY: row i of the tile and column p of A.
            let av = unsafe { *a.offset(ar[i] + p * csa) };
            for (acc, &bv) in row.iter_mut().zip(&brow) {
                *acc = av.mul_add(bv, *acc);
            }
        }
    }
    for (i, row) in acc.iter().enumerate() {
        // SAFETY: row i of the tile and j < NR columns of C.
        let cp = unsafe { c.offset(cr[i]) };
        for (j, &v) in row.iter().enumerate() {
            let out = unsafe { &mut *cp.add(j) };
            *out = if beta == 0.0 {
                alpha * v
            } else {
                alpha * v + beta * *out
            };
        }
    }
}

/// The inner indices p < k where one of the `rows` rows of A at the offsets `ar` is not 0,
/// ascending, into `idx`; returns how many. With unit column stride, 16 columns at a time:
/// a mask of the non-zero ones, then its set bits.
///
/// # Safety
/// The `rows × k` elements of those rows are inside A; `k ≤ MAX_K`.
#[inline(always)]
unsafe fn live_columns(
    rows: usize,
    k: usize,
    a: *const f32,
    ar: &[isize; MR],
    csa: isize,
    idx: &mut [u32; MAX_K],
) -> usize {
    const W: usize = 16;
    let mut len = 0;
    let mut p0 = 0;
    while p0 < k {
        let w = (k - p0).min(W);
        let mut mask = 0u32;
        for &off in &ar[..rows] {
            // SAFETY: a row of the tile, p0 + q < k.
            let row = unsafe { a.offset(off + p0 as isize * csa) };
            if csa == 1 && w == W {
                let mut m = 0u32;
                for q in 0..W {
                    m |= u32::from(unsafe { *row.add(q) } != 0.0) << q;
                }
                mask |= m;
            } else {
                for q in 0..w {
                    mask |= u32::from(unsafe { *row.offset(q as isize * csa) } != 0.0) << q;
                }
            }
        }
        while mask != 0 {
            idx[len] = (p0 + mask.trailing_zeros() as usize) as u32;
            len += 1;
            mask &= mask - 1;
        }
        p0 += w;
    }
    len
}

/// [`panels`] for an A that is mostly zeros: each row tile first lists the p where one of
/// its rows is not 0 ([`live_columns`]), then every panel runs [`tile`] over them. The
/// tiles take the rows in the order `order` (`m` row numbers, a permutation of `0..m`), or
/// in their own order where it is null. `k ≤ MAX_K`. Returns the number of columns done.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn panels_sparse<const NR: usize>(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: *const f32,
    rsb: isize,
    beta: f32,
    c: *mut f32,
    rsc: isize,
    order: *const u32,
) -> usize {
    let cols = n / NR * NR;
    let mut idx = [0u32; MAX_K];
    let (mut ar, mut cr) = ([0isize; MR], [0isize; MR]);
    let mut skipped = 0;
    let mut i = 0;
    while i < m && cols > 0 {
        let rows = (m - i).min(MR);
        for r in 0..rows {
            // SAFETY: i + r < m entries of `order`.
            let row = if order.is_null() {
                i + r
            } else {
                unsafe { *order.add(i + r) as usize }
            };
            (ar[r], cr[r]) = (row as isize * rsa, row as isize * rsc);
        }
        let len = unsafe { live_columns(rows, k, a, &ar, csa, &mut idx) };
        skipped += (k - len) * rows;
        let ix = idx.as_ptr();
        let mut j = 0;
        while j < cols {
            // SAFETY: the tile's rows of A and C and columns j..j + NR of B and C exist;
            // `idx` holds `len` valid p.
            unsafe {
                let (bj, cj) = (b.add(j), c.add(j));
                match rows {
                    6 => tile::<6, NR, true>(ix, len, alpha, a, &ar, csa, bj, rsb, beta, cj, &cr),
                    5 => tile::<5, NR, true>(ix, len, alpha, a, &ar, csa, bj, rsb, beta, cj, &cr),
                    4 => tile::<4, NR, true>(ix, len, alpha, a, &ar, csa, bj, rsb, beta, cj, &cr),
                    3 => tile::<3, NR, true>(ix, len, alpha, a, &ar, csa, bj, rsb, beta, cj, &cr),
                    2 => tile::<2, NR, true>(ix, len, alpha, a, &ar, csa, bj, rsb, beta, cj, &cr),
                    _ => tile::<1, NR, true>(ix, len, alpha, a, &ar, csa, bj, rsb, beta, cj, &cr),
                }
            }
            j += NR;
        }
        i += rows;
    }
    SKIPPED.fetch_add((skipped * cols) as u64, Ordering::Relaxed);
    cols
}

/// All full `NR`-wide column panels of C, row tiles of [`MR`] (the last one shorter).
/// Returns the number of columns done.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn panels<const NR: usize>(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: *const f32,
    rsb: isize,
    beta: f32,
    c: *mut f32,
    rsc: isize,
) -> usize {
    let cols = n / NR * NR;
    let (ar, cr): ([isize; MR], [isize; MR]) = (
        std::array::from_fn(|r| r as isize * rsa),
        std::array::from_fn(|r| r as isize * rsc),
    );
    let none = std::ptr::null();
    let mut i = 0;
    while i < m {
        let rows = (m - i).min(MR);
        // SAFETY: rows i..i + rows of A and C exist (i + rows ≤ m).
        let (ai, ci) = unsafe { (a.offset(i as isize * rsa), c.offset(i as isize * rsc)) };
        let mut j = 0;
        while j < cols {
            // SAFETY: columns j..j + NR of B and C exist (j + NR ≤ cols ≤ n).
            unsafe {
                let (bj, cij) = (b.add(j), ci.add(j));
                match rows {
                    6 => {
                        tile::<6, NR, false>(none, k, alpha, ai, &ar, csa, bj, rsb, beta, cij, &cr)
                    }
                    5 => {
                        tile::<5, NR, false>(none, k, alpha, ai, &ar, csa, bj, rsb, beta, cij, &cr)
                    }
                    4 => {
                        tile::<4, NR, false>(none, k, alpha, ai, &ar, csa, bj, rsb, beta, cij, &cr)
                    }
                    3 => {
                        tile::<3, NR, false>(none, k, alpha, ai, &ar, csa, bj, rsb, beta, cij, &cr)
                    }
                    2 => {
                        tile::<2, NR, false>(none, k, alpha, ai, &ar, csa, bj, rsb, beta, cij, &cr)
                    }
                    _ => {
                        tile::<1, NR, false>(none, k, alpha, ai, &ar, csa, bj, rsb, beta, cij, &cr)
                    }
                }
            }
            j += NR;
        }
        i += rows;
    }
    cols
}

/// One tile of `R` rows × the first `w < 16` columns with AVX-512 masked loads and stores:
/// [`tile`]'s arithmetic (one FMA chain per element over p in order, then `α·acc + β·C`)
/// without padding B and C into scratch. Lanes past `w` are never read or written.
///
/// # Safety
/// As [`tile`], on a CPU with AVX-512F, and `w < 16`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_masked<const R: usize>(
    k: usize,
    w: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: *const f32,
    rsb: isize,
    beta: f32,
    c: *mut f32,
    rsc: isize,
) {
    use std::arch::x86_64::{
        _mm512_add_ps, _mm512_fmadd_ps, _mm512_mask_storeu_ps, _mm512_maskz_loadu_ps,
        _mm512_mul_ps, _mm512_set1_ps, _mm512_setzero_ps,
    };
    let mask = ((1u32 << w) - 1) as u16;
    // SAFETY (all below): the masked lanes stay inside B's and C's first w columns; rows
    // i < R and p < k are inside A, B and C by the caller's contract.
    unsafe {
        let mut acc = [_mm512_setzero_ps(); R];
        for p in 0..k {
            let bv = _mm512_maskz_loadu_ps(mask, b.offset(p as isize * rsb));
            for (i, acc) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*a.offset(i as isize * rsa + p as isize * csa));
                *acc = _mm512_fmadd_ps(av, bv, *acc);
            }
        }
        let al = _mm512_set1_ps(alpha);
        for (i, &v) in acc.iter().enumerate() {
            let cp = c.offset(i as isize * rsc);
            let out = if beta == 0.0 {
                _mm512_mul_ps(al, v)
            } else {
                let old = _mm512_maskz_loadu_ps(mask, cp);
                _mm512_add_ps(
                    _mm512_mul_ps(al, v),
                    _mm512_mul_ps(_mm512_set1_ps(beta), old),
                )
            };
            _mm512_mask_storeu_ps(cp, mask, out);
        }
    }
}

/// All of C's `n < 16` columns in row tiles of [`MR`], through [`tile_masked`]: the
/// [`Panels`] for the last columns on AVX-512. Returns `n`.
///
/// # Safety
/// As [`panels`], with `n < 16`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn panels_avx512_masked(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: *const f32,
    rsb: isize,
    beta: f32,
    c: *mut f32,
    rsc: isize,
) -> usize {
    let mut i = 0;
    while i < m {
        let rows = (m - i).min(MR);
        // SAFETY: rows i..i + rows of A and C exist; n < 16 columns of B and C.
        unsafe {
            let (ai, ci) = (a.offset(i as isize * rsa), c.offset(i as isize * rsc));
            match rows {
                6 => tile_masked::<6>(k, n, alpha, ai, rsa, csa, b, rsb, beta, ci, rsc),
                5 => tile_masked::<5>(k, n, alpha, ai, rsa, csa, b, rsb, beta, ci, rsc),
                4 => tile_masked::<4>(k, n, alpha, ai, rsa, csa, b, rsb, beta, ci, rsc),
                3 => tile_masked::<3>(k, n, alpha, ai, rsa, csa, b, rsb, beta, ci, rsc),
                2 => tile_masked::<2>(k, n, alpha, ai, rsa, csa, b, rsb, beta, ci, rsc),
                _ => tile_masked::<1>(k, n, alpha, ai, rsa, csa, b, rsb, beta, ci, rsc),
            }
        }
        i += rows;
    }
    n
}

/// [`panels`] compiled for one instruction set, with its tile width.
macro_rules! panels_for {
    ($name:ident, $features:literal, $nr:literal) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        #[allow(clippy::too_many_arguments)]
        unsafe fn $name(
            m: usize,
            k: usize,
            n: usize,
            alpha: f32,
            a: *const f32,
            rsa: isize,
            csa: isize,
            b: *const f32,
            rsb: isize,
            beta: f32,
            c: *mut f32,
            rsc: isize,
        ) -> usize {
            // SAFETY: forwarded contract.
            unsafe { panels::<$nr>(m, k, n, alpha, a, rsa, csa, b, rsb, beta, c, rsc) }
        }
    };
}

panels_for!(panels_avx512, "avx512f,avx512vl,avx2,fma", 32);
panels_for!(panels_avx512_narrow, "avx512f,avx512vl,avx2,fma", 16);
panels_for!(panels_avx2, "avx2,fma", 16);
/// [`panels_sparse`] compiled for one instruction set, with its tile width.
macro_rules! sparse_for {
    ($name:ident, $features:literal, $nr:literal) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        #[allow(clippy::too_many_arguments)]
        unsafe fn $name(
            m: usize,
            k: usize,
            n: usize,
            alpha: f32,
            a: *const f32,
            rsa: isize,
            csa: isize,
            b: *const f32,
            rsb: isize,
            beta: f32,
            c: *mut f32,
            rsc: isize,
            order: *const u32,
        ) -> usize {
            // SAFETY: forwarded contract.
            unsafe {
                panels_sparse::<$nr>(m, k, n, alpha, a, rsa, csa, b, rsb, beta, c, rsc, order)
            }
        }
    };
}

sparse_for!(sparse_avx512, "avx512f,avx512vl,avx2,fma", 32);
sparse_for!(sparse_avx2, "avx2,fma", 16);

/// [`panels_sparse`] for one instruction set.
type SparsePanels = unsafe fn(
    usize,
    usize,
    usize,
    f32,
    *const f32,
    isize,
    isize,
    *const f32,
    isize,
    f32,
    *mut f32,
    isize,
    *const u32,
) -> usize;

/// [`panels`] for one instruction set.
type Panels = unsafe fn(
    usize,
    usize,
    usize,
    f32,
    *const f32,
    isize,
    isize,
    *const f32,
    isize,
    f32,
    *mut f32,
    isize,
) -> usize;

/// The tile kernels this CPU runs (FMA with AVX-512 or AVX2), detected once: the widest,
/// and the [`NARROW`]-wide one for the columns past its last full panel.
#[derive(Clone, Copy)]
struct Kernels {
    wide: Panels,
    narrow: Panels,
    /// The last fewer than [`NARROW`] columns in place (AVX-512's masked loads and
    /// stores); without it they go through [`padded`].
    last: Option<Panels>,
    /// The wide panels through [`panels_sparse`].
    sparse: SparsePanels,
}

fn kernel() -> Option<Kernels> {
    static KERNEL: OnceLock<Option<Kernels>> = OnceLock::new();
    *KERNEL.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx512f") && has!("avx512vl") && has!("fma") {
                return Some(Kernels {
                    wide: panels_avx512,
                    narrow: panels_avx512_narrow,
                    last: Some(panels_avx512_masked),
                    sparse: sparse_avx512,
                });
            }
            if has!("avx2") && has!("fma") {
                return Some(Kernels {
                    wide: panels_avx2,
                    narrow: panels_avx2,
                    last: None,
                    sparse: sparse_avx2,
                });
            }
        }
        None
    })
}

/// `C ← α·A·B + β·C` on a CPU with FMA, for C with unit column stride and B either
/// row-major (unit column stride) or the transpose of a small row-major matrix. Returns
/// how many leading columns it wrote: all of them, or 0 when it does not apply (the caller
/// does the rest).
///
/// Every element is one FMA chain over p in order, in blocks of [`MAX_K`], then
/// `α·acc + β·C` (two roundings): the same bits as `matrixmultiply` for α = 1 (every
/// product here) in the full tiles and the narrow ones alike.
///
/// # Safety
/// Same contract as `matrixmultiply::sgemm`: every index implied by the dimensions and
/// strides is inside its allocation, and C does not overlap A or B.
pub unsafe fn sgemm_direct(
    d: Shape,
    alpha: f32,
    a: Strided<f32>,
    b: Strided<f32>,
    beta: f32,
    c: StridedMut<f32>,
) -> usize {
    if d.k == 0 || d.m == 0 || c.cs != 1 || !enabled() {
        return 0;
    }
    let Some(kernels) = kernel() else {
        return 0;
    };
    if b.cs == 1 {
        // SAFETY: the caller's contract.
        return unsafe { all_columns(kernels, d, alpha, a, b, beta, c) };
    }
    let (k, n) = (d.k, d.n);
    if b.rs != 1 || k * n > MAX_TRANSPOSE {
        return 0;
    }
    // B is the transpose of a row-major matrix (a weight used as Wᵀ): copy it row-major
    // once, k·n reads against the product's m·k·n.
    SCRATCH.with(|cell| {
        let mut bt = cell.borrow_mut();
        bt.clear();
        // SAFETY: (p, j) is inside B by the caller's contract.
        bt.extend((0..k * n).map(|i| unsafe { b.get(i / n, i % n) }));
        let b = Strided::new(bt.as_ptr(), n as isize, 1);
        // SAFETY: `bt` is k × n row-major; A and C as the caller promised.
        unsafe { all_columns(kernels, d, alpha, a, b, beta, c) }
    })
}

/// [`sgemm_direct`] for an A that is mostly zeros (the binary observation and state
/// groups): each tile of [`MR`] rows of C runs its chains only over the p where one of its
/// rows of A is not 0. A skipped term adds `0·b` to a chain, which leaves it as it was for
/// finite b, so the result is [`sgemm_direct`]'s bit for bit. `order`, a permutation of
/// `0..m`, groups the rows into tiles (rows alike together have fewer live p); each row's
/// arithmetic is its own, so it changes nothing else. Does the full wide column panels and
/// returns how many columns that is (0 when it does not apply: k over [`MAX_K`], B not
/// row-major, no FMA); the caller does the rest.
///
/// # Safety
/// As [`sgemm_direct`], and `order` (if any) holds `m` distinct rows below m.
pub unsafe fn sgemm_sparse_a(
    d: Shape,
    alpha: f32,
    a: Strided<f32>,
    b: Strided<f32>,
    beta: f32,
    c: StridedMut<f32>,
    order: Option<&[u32]>,
) -> usize {
    if d.k == 0 || d.m == 0 || d.k > MAX_K || c.cs != 1 || b.cs != 1 || !enabled() {
        return 0;
    }
    let Some(kernels) = kernel() else {
        return 0;
    };
    let order = order.map_or(std::ptr::null(), <[u32]>::as_ptr);
    // SAFETY: the caller's contract; k ≤ MAX_K; the CPU has the kernel's features.
    unsafe {
        (kernels.sparse)(
            d.m, d.k, d.n, alpha, a.ptr, a.rs, a.cs, b.ptr, b.rs, beta, c.ptr, c.rs, order,
        )
    }
}

/// Every column of C: the wide kernel's full panels, then [`NARROW`]-wide panels, then the
/// last columns (fewer than [`NARROW`]) through a zero-padded copy of B's and C's, whose
/// padding is computed and dropped. Each column's arithmetic is its own, so cutting C by
/// columns changes nothing. Returns `d.n`.
///
/// # Safety
/// As [`sgemm_direct`], with B row-major.
unsafe fn all_columns(
    kernels: Kernels,
    d: Shape,
    alpha: f32,
    a: Strided<f32>,
    b: Strided<f32>,
    beta: f32,
    c: StridedMut<f32>,
) -> usize {
    // SAFETY (all three): columns `done..` of B and C exist; the caller's contract.
    let mut done = unsafe { blocked(kernels.wide, d, alpha, a, b, beta, c) };
    if d.n - done >= NARROW {
        let rest = Shape { n: d.n - done, ..d };
        done += unsafe {
            blocked(
                kernels.narrow,
                rest,
                alpha,
                a,
                b.at(0, done),
                beta,
                c.at(0, done),
            )
        };
    }
    if done < d.n {
        match kernels.last {
            Some(last) => unsafe {
                let rest = Shape { n: d.n - done, ..d };
                blocked(last, rest, alpha, a, b.at(0, done), beta, c.at(0, done));
            },
            None => unsafe { padded(kernels.narrow, d, done, alpha, a, b, beta, c) },
        }
    }
    d.n
}

/// Columns `from..d.n` of C (fewer than [`NARROW`]): B's and C's columns copied into
/// `NARROW`-wide scratch (B's padding 0), one narrow panel, C's columns copied back.
///
/// # Safety
/// As [`sgemm_direct`], with B row-major and `d.n - from < NARROW`.
#[allow(clippy::too_many_arguments)]
unsafe fn padded(
    narrow: Panels,
    d: Shape,
    from: usize,
    alpha: f32,
    a: Strided<f32>,
    b: Strided<f32>,
    beta: f32,
    c: StridedMut<f32>,
) {
    let (m, k, w) = (d.m, d.k, d.n - from);
    PAD.with(|cell| {
        let (bp, cp) = &mut *cell.borrow_mut();
        bp.clear();
        bp.resize(k * NARROW, 0.0);
        cp.clear();
        cp.resize(m * NARROW, 0.0);
        for p in 0..k {
            for j in 0..w {
                // SAFETY: (p, from + j) is inside B.
                bp[p * NARROW + j] = unsafe { b.get(p, from + j) };
            }
        }
        if beta != 0.0 {
            for i in 0..m {
                for j in 0..w {
                    // SAFETY: (i, from + j) is inside C.
                    cp[i * NARROW + j] = unsafe { *c.at(i, from + j).ptr };
                }
            }
        }
        let shape = Shape { m, k, n: NARROW };
        let bs = Strided::new(bp.as_ptr(), NARROW as isize, 1);
        let cs = StridedMut::new(cp.as_mut_ptr(), NARROW as isize, 1);
        // SAFETY: the scratch is k × NARROW and m × NARROW row-major; A as the caller promised.
        unsafe { blocked(narrow, shape, alpha, a, bs, beta, cs) };
        for i in 0..m {
            for j in 0..w {
                // SAFETY: (i, from + j) is inside C.
                unsafe { *c.at(i, from + j).ptr = cp[i * NARROW + j] };
            }
        }
    });
}

/// `panels` over blocks of at most [`MAX_K`] along k, accumulated into C (β for the first
/// block only). Returns the columns done.
///
/// # Safety
/// As [`sgemm_direct`], with B row-major.
unsafe fn blocked(
    panels: Panels,
    d: Shape,
    alpha: f32,
    a: Strided<f32>,
    b: Strided<f32>,
    beta: f32,
    c: StridedMut<f32>,
) -> usize {
    let mut done = 0;
    let mut p0 = 0;
    while p0 < d.k {
        let kc = (d.k - p0).min(MAX_K);
        let beta = if p0 == 0 { beta } else { 1.0 };
        // SAFETY: columns p0..p0 + kc of A and rows p0..p0 + kc of B exist; the CPU has the
        // kernel's features (`kernel`).
        done = unsafe {
            let (a, b) = (a.at(0, p0), b.at(p0, 0));
            panels(
                d.m, kc, d.n, alpha, a.ptr, a.rs, a.cs, b.ptr, b.rs, beta, c.ptr, c.rs,
            )
        };
        p0 += kc;
    }
    done
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The sparse kernel on A with zeros in every pattern (whole tiles, single rows, whole
    /// columns, −0, none): bit for bit the dense kernel's result, for every remainder of m
    /// and n, β 0 and 1.
    #[test]
    fn sparse_a_is_the_dense_kernel_bit_for_bit() {
        if kernel().is_none() {
            return;
        }
        let mut rng = crate::rng::Rng::seed_from_u64(5);
        for &(m, k, n, density) in &[
            (1, 1, 32, 0.5),
            (7, 76, 64, 0.3),
            (96, 219, 192, 0.25),
            (13, 64, 200, 0.0),
            (37, 256, 40, 1.0),
            (6, 5, 16, 0.5),
            (50, 100, 10, 0.3),
        ] {
            let a: Vec<f32> = (0..m * k)
                .map(|i| {
                    let u = rng.next_f64();
                    if i % 11 == 3 {
                        -0.0
                    } else if u < density {
                        rng.next_f32() - 0.5
                    } else if u < density + 0.1 {
                        1.0
                    } else {
                        0.0
                    }
                })
                .collect();
            let b: Vec<f32> = (0..k * n).map(|_| rng.next_f32() - 0.5).collect();
            // Rows in their order, and grouped into tiles in a shuffled one.
            let mut shuffled: Vec<u32> = (0..m as u32).collect();
            for i in (1..m).rev() {
                shuffled.swap(i, rng.next_u64() as usize % (i + 1));
            }
            for (beta, order) in [
                (0.0f32, None),
                (1.0, None),
                (0.0, Some(shuffled.clone())),
                (1.0, Some(shuffled)),
            ] {
                let c0: Vec<f32> = (0..m * n).map(|_| rng.next_f32()).collect();
                let (mut dense, mut sparse) = (c0.clone(), c0.clone());
                let d = Shape { m, k, n };
                let (av, bv) = (
                    Strided::new(a.as_ptr(), k as isize, 1),
                    Strided::new(b.as_ptr(), n as isize, 1),
                );
                // SAFETY: A, B and C are row-major m × k, k × n and m × n.
                let (full, cols) = unsafe {
                    (
                        sgemm_direct(
                            d,
                            1.0,
                            av,
                            bv,
                            beta,
                            StridedMut::new(dense.as_mut_ptr(), n as isize, 1),
                        ),
                        sgemm_sparse_a(
                            d,
                            1.0,
                            av,
                            bv,
                            beta,
                            StridedMut::new(sparse.as_mut_ptr(), n as isize, 1),
                            order.as_deref(),
                        ),
                    )
                };
                assert_eq!(full, n);
                assert!(
                    cols % 16 == 0 && n - cols < 32,
                    "({m},{k},{n}): the full wide panels"
                );
                for i in 0..m {
                    for j in 0..n {
                        let (x, y) = (dense[i * n + j], sparse[i * n + j]);
                        let want = if j < cols { x } else { c0[i * n + j] };
                        assert_eq!(
                            y.to_bits(),
                            want.to_bits(),
                            "({m},{k},{n}) β {beta} at ({i},{j})"
                        );
                    }
                }
            }
        }
    }

    fn naive(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], beta: f32, c: &mut [f32]) {
        for i in 0..m {
            for j in 0..n {
                let mut s = 0.0f64;
                for p in 0..k {
                    s += a[i * k + p] as f64 * b[p * n + j] as f64;
                }
                c[i * n + j] = (s + beta as f64 * c[i * n + j] as f64) as f32;
            }
        }
    }

    /// Every remainder of m, k (blocks of [`MAX_K`]) and n (wide, narrow and padded
    /// columns), both layouts of B, β 0 and 1: close to the f64 product, and bit for bit
    /// `matrixmultiply`'s result at α = 1 (what every product in the learner uses), so moving
    /// a shape from one to the other leaves seeded runs unchanged.
    #[test]
    fn direct_matches_naive_and_is_matrixmultiply_bit_for_bit() {
        let mut rng = crate::rng::Rng::seed_from_u64(3);
        for &(m, k, n, transposed) in &[
            (1, 1, 32, false),
            (7, 5, 64, false),
            (13, 64, 192, false),
            (96, 192, 64, true),
            (5, 256, 33, false),
            (11, 600, 48, false),
            (9, 300, 40, true),
            (37, 64, 10, false),
            (64, 600, 10, false),
            (33, 32, 1, false),
            (7, 5, 17, false),
            (13, 64, 31, false),
            (20, 64, 10, true),
        ] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.next_f32() - 0.5).collect();
            let b: Vec<f32> = (0..k * n).map(|_| rng.next_f32() - 0.5).collect();
            // The same B stored as the transpose of an n × k row-major matrix.
            let bt: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
            let (bp, rsb, csb) = if transposed {
                (bt.as_ptr(), 1, k as isize)
            } else {
                (b.as_ptr(), n as isize, 1)
            };
            for beta in [0.0f32, 1.0] {
                let c0: Vec<f32> = (0..m * n).map(|_| rng.next_f32()).collect();
                let mut want = c0.clone();
                naive(m, k, n, &a, &b, beta, &mut want);
                let mut bits = c0.clone();
                let mut got = c0.clone();
                // SAFETY: A and C are row-major m × k and m × n; B is k × n at (rsb, csb).
                let cols = unsafe {
                    matrixmultiply::sgemm(
                        m,
                        k,
                        n,
                        1.0,
                        a.as_ptr(),
                        k as isize,
                        1,
                        bp,
                        rsb,
                        csb,
                        beta,
                        bits.as_mut_ptr(),
                        n as isize,
                        1,
                    );
                    sgemm_direct(
                        Shape { m, k, n },
                        1.0,
                        Strided::new(a.as_ptr(), k as isize, 1),
                        Strided::new(bp, rsb, csb),
                        beta,
                        StridedMut::new(got.as_mut_ptr(), n as isize, 1),
                    )
                };
                if kernel().is_some() {
                    assert_eq!(cols, n, "({m},{k},{n}): every column done");
                }
                for i in 0..m {
                    for j in 0..n {
                        let idx = i * n + j;
                        let at = format!(
                            "({m},{k},{n}, transposed {transposed}) beta {beta} at ({i},{j})"
                        );
                        if j < cols {
                            assert!(
                                (got[idx] - want[idx]).abs() <= 1e-5 * (1.0 + want[idx].abs()),
                                "{at}: {} vs {}",
                                got[idx],
                                want[idx]
                            );
                            assert_eq!(
                                got[idx].to_bits(),
                                bits[idx].to_bits(),
                                "{at}: matrixmultiply"
                            );
                        } else {
                            assert_eq!(
                                got[idx], c0[idx],
                                "column {j} past the panels is untouched"
                            );
                        }
                    }
                }
            }
        }
    }
}
