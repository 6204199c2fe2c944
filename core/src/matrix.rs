//! The numeric kit the networks are built from: strided matrix views (`View`, `ViewMut`:
//! a transpose or a column block is a view, not a copy), `gemm` and the layer products
//! (`linear`, `linear_small`, `add_bias`, `add_col_sums`).

use crate::multiversion;
use crate::real::Real;
use crate::strided::{Shape, Strided, StridedMut};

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
    // SAFETY: `gemm_checked` passes views it checked.
    gemm_checked(alpha, a, b, beta, c, |d, al, a, b, be, c| unsafe {
        T::gemm_raw(d, al, a, b, be, c)
    });
}

/// [`gemm`] for an A that is mostly zeros (the observations' and states' binary groups):
/// the same bits, without the terms whose A entries are 0 where a kernel can skip them.
/// `order`, a permutation of A's rows, groups them into the kernel's tiles (rows alike
/// together leave fewer terms); panics if it is not one.
pub fn gemm_sparse_a<T: Real>(
    alpha: T,
    a: View<'_, T>,
    b: View<'_, T>,
    beta: T,
    c: ViewMut<'_, T>,
    order: Option<&[u32]>,
) {
    if let Some(order) = order {
        let mut seen = vec![false; a.rows];
        assert_eq!(order.len(), a.rows, "gemm: the row order is not A's rows");
        for &r in order {
            let slot = seen
                .get_mut(r as usize)
                .expect("gemm: a row in the order past A");
            assert!(!*slot, "gemm: a row twice in the order");
            *slot = true;
        }
    }
    // SAFETY: `gemm_checked` passes views it checked; `order` is a permutation of 0..m.
    gemm_checked(alpha, a, b, beta, c, |d, al, a, b, be, c| unsafe {
        T::gemm_sparse_a_raw(d, al, a, b, be, c, order)
    });
}

/// The views' shapes and bounds checked, then `raw` on them (not called when C is empty).
fn gemm_checked<T: Real>(
    alpha: T,
    a: View<'_, T>,
    b: View<'_, T>,
    beta: T,
    c: ViewMut<'_, T>,
    raw: impl FnOnce(Shape, T, Strided<T>, Strided<T>, T, StridedMut<T>),
) {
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
    raw(
        Shape {
            m: a.rows,
            k: a.cols,
            n: b.cols,
        },
        alpha,
        Strided::new(a.data.as_ptr(), a.rs as isize, a.cs as isize),
        Strided::new(b.data.as_ptr(), b.rs as isize, b.cs as isize),
        beta,
        StridedMut::new(c.data.as_mut_ptr(), c.rs as isize, c.cs as isize),
    );
}

/// `out[r, :] = x[r, :]·W + b` for row-major `x` (`rows × k`), `W` (`k × n`).
pub fn linear<T: Real>(x: View<'_, T>, w: &[T], b: &[T], out: ViewMut<'_, T>) {
    let wv = View::new(w, x.cols, b.len());
    with_bias(out, b, |c| gemm(T::ONE, x, wv, T::ZERO, c));
}

/// [`linear`] for an `x` that is mostly zeros ([`gemm_sparse_a`], its rows grouped in
/// `order`): the same bits.
pub fn linear_sparse_x<T: Real>(
    x: View<'_, T>,
    w: &[T],
    b: &[T],
    out: ViewMut<'_, T>,
    order: Option<&[u32]>,
) {
    let wv = View::new(w, x.cols, b.len());
    with_bias(out, b, |c| gemm_sparse_a(T::ONE, x, wv, T::ZERO, c, order));
}

/// `product` into `out`'s first `b.len()` columns, then `b` added to each row.
fn with_bias<T: Real>(out: ViewMut<'_, T>, b: &[T], product: impl FnOnce(ViewMut<'_, T>)) {
    let n = b.len();
    let (rows, rs) = (out.rows, out.rs);
    let data = out.data;
    product(ViewMut::strided(data, rows, n, rs));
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

/// `db[j] += Σ_r g[r, j]`, summed over r in order (a contiguous row is added as a whole,
/// which vectorises; the sums are the same).
pub fn add_col_sums<T: Real>(g: View<'_, T>, db: &mut [T]) {
    if g.cs == 1 {
        add_rows(g.data, g.rows, g.rs, &mut db[..g.cols]);
        return;
    }
    for r in 0..g.rows {
        let row = &g.data[r * g.rs..];
        for j in 0..g.cols {
            db[j] += row[j * g.cs];
        }
    }
}

multiversion! {
/// `acc += data[r * rs..][..acc.len()]` for r in 0..rows, in order.
fn add_rows<T: Real>(data: &[T], rows: usize, rs: usize, acc: &mut [T]) {
    let n = acc.len();
    for r in 0..rows {
        for (a, &v) in acc.iter_mut().zip(&data[r * rs..r * rs + n]) {
            *a += v;
        }
    }
}
}

multiversion! {
/// A ReLU's backward: `d[i] ← 0` where its input `pre[i] ≤ 0`, `d[i]` kept elsewhere
/// (NaN kept, as `≤` is false for it). A select, not a branch, so it vectorises.
pub fn relu_backward<T: Real>(d: &mut [T], pre: &[T]) {
    for (d, &a) in d.iter_mut().zip(pre) {
        *d = if a <= T::ZERO { T::ZERO } else { *d };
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
