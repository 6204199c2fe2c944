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
use std::sync::atomic::{AtomicBool, Ordering};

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

/// Turns the direct kernel on (the default) or off process-wide, so a benchmark can run
/// the `matrixmultiply`-only baseline in the same process.
pub fn set_enabled(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// One `R × NR` tile: `C[..R, ..NR] ← α·A[..R, :k]·B[:k, ..NR] + β·C`. The kernel below
/// [`blocked`] (the tile, [`panels`] and the [`Panels`] it is called through) takes its
/// operands as scalars, not as [`Strided`]: with the structs in the `#[target_feature]`
/// function's signature LLVM kept the accumulators in memory (a store per FMA, updates
/// 1.6–1.9× slower, `ROOFLINE=only cargo bench -p fairgne-learner --bench qmix_update`).
///
/// # Safety
/// Every index implied by the dimensions and strides is inside its allocation.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile<const R: usize, const NR: usize>(
    k: usize,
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
    let mut acc = [[0.0f32; NR]; R];
    for p in 0..k {
        // SAFETY: p < k and j < NR stay inside B's rows and this tile's columns.
        let bp = unsafe { b.offset(p as isize * rsb) };
        let mut brow = [0.0f32; NR];
        for (j, v) in brow.iter_mut().enumerate() {
            *v = unsafe { *bp.add(j) };
        }
        for (i, row) in acc.iter_mut().enumerate() {
            // SAFETY: i < R rows and p < k columns of A.
            let av = unsafe { *a.offset(i as isize * rsa + p as isize * csa) };
            for (acc, &bv) in row.iter_mut().zip(&brow) {
                *acc = av.mul_add(bv, *acc);
            }
        }
    }
    for (i, row) in acc.iter().enumerate() {
        // SAFETY: i < R rows and j < NR columns of C.
        let cp = unsafe { c.offset(i as isize * rsc) };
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
                    6 => tile::<6, NR>(k, alpha, ai, rsa, csa, bj, rsb, beta, cij, rsc),
                    5 => tile::<5, NR>(k, alpha, ai, rsa, csa, bj, rsb, beta, cij, rsc),
                    4 => tile::<4, NR>(k, alpha, ai, rsa, csa, bj, rsb, beta, cij, rsc),
                    3 => tile::<3, NR>(k, alpha, ai, rsa, csa, bj, rsb, beta, cij, rsc),
                    2 => tile::<2, NR>(k, alpha, ai, rsa, csa, bj, rsb, beta, cij, rsc),
                    _ => tile::<1, NR>(k, alpha, ai, rsa, csa, bj, rsb, beta, cij, rsc),
                }
            }
            j += NR;
        }
        i += rows;
    }
    cols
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
                });
            }
            if has!("avx2") && has!("fma") {
                return Some(Kernels {
                    wide: panels_avx2,
                    narrow: panels_avx2,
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
        unsafe { padded(kernels.narrow, d, done, alpha, a, b, beta, c) };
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
