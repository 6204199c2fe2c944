//! The floating-point types the networks run in (`Real`: `f32` for training and acting,
//! `f64` for gradient checks), the fast `exp`, and `multiversion!`, which compiles an
//! element-wise loop for each x86-64 feature level and picks one at run time.

use std::fmt::Debug;

use crate::strided::{Shape, Strided, StridedMut};
use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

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
        d: Shape,
        alpha: Self,
        a: Strided<Self>,
        b: Strided<Self>,
        beta: Self,
        c: StridedMut<Self>,
    );

    /// [`Real::gemm_raw`] for an A that is mostly zeros: the same result, the terms whose
    /// A entries are 0 skipped where a kernel can (`sgemm::sgemm_sparse_a` for `f32`, its
    /// tiles taking the rows in `order`, a permutation of `0..m`).
    ///
    /// # Safety
    /// As [`Real::gemm_raw`], and `order` (if any) holds `m` distinct rows below m.
    unsafe fn gemm_sparse_a_raw(
        d: Shape,
        alpha: Self,
        a: Strided<Self>,
        b: Strided<Self>,
        beta: Self,
        c: StridedMut<Self>,
        order: Option<&[u32]>,
    ) {
        let _ = order;
        // SAFETY: forwarded contract.
        unsafe { Self::gemm_raw(d, alpha, a, b, beta, c) }
    }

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
        d: Shape,
        alpha: Self,
        a: Strided<Self>,
        b: Strided<Self>,
        beta: Self,
        c: StridedMut<Self>,
    ) {
        // SAFETY: forwarded contract; the direct kernel wrote the leading `done` columns,
        // `matrixmultiply` takes the rest (offsets stay inside B's and C's columns).
        unsafe {
            let done = crate::sgemm::sgemm_direct(d, alpha, a, b, beta, c);
            if done < d.n {
                let (b, c) = (b.at(0, done), c.at(0, done));
                matrixmultiply::sgemm(
                    d.m,
                    d.k,
                    d.n - done,
                    alpha,
                    a.ptr,
                    a.rs,
                    a.cs,
                    b.ptr,
                    b.rs,
                    b.cs,
                    beta,
                    c.ptr,
                    c.rs,
                    c.cs,
                )
            }
        }
    }
    unsafe fn gemm_sparse_a_raw(
        d: Shape,
        alpha: Self,
        a: Strided<Self>,
        b: Strided<Self>,
        beta: Self,
        c: StridedMut<Self>,
        order: Option<&[u32]>,
    ) {
        // SAFETY: forwarded contract; the sparse kernel wrote the leading `done` columns,
        // the dense path the rest (offsets stay inside B's and C's columns).
        unsafe {
            let done = crate::sgemm::sgemm_sparse_a(d, alpha, a, b, beta, c, order);
            if done < d.n {
                let rest = Shape { n: d.n - done, ..d };
                Self::gemm_raw(rest, alpha, a, b.at(0, done), beta, c.at(0, done));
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
        d: Shape,
        alpha: Self,
        a: Strided<Self>,
        b: Strided<Self>,
        beta: Self,
        c: StridedMut<Self>,
    ) {
        // SAFETY: forwarded contract.
        unsafe {
            let Shape { m, k, n } = d;
            matrixmultiply::dgemm(
                m, k, n, alpha, a.ptr, a.rs, a.cs, b.ptr, b.rs, b.cs, beta, c.ptr, c.rs, c.cs,
            )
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
        $vis fn $name<$t: $crate::real::Real>($($arg: $ty),*) {
            #[inline(always)]
            fn imp<$t: $crate::real::Real>($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                unsafe fn avx512<$t: $crate::real::Real>($($arg: $ty),*) {
                    imp($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2<$t: $crate::real::Real>($($arg: $ty),*) {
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
