//! A matrix operand behind a raw pointer, with its row and column strides: the form the
//! gemm kernels take (`real::Real::gemm_raw`, `sgemm`). `matrix::View` checks its bounds
//! against its slice and hands one over, so the kernels' unsafe contract is one sentence:
//! every index the [`Shape`] implies is inside the operand's allocation.

/// A product's dimensions: `m × k` times `k × n`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shape {
    pub m: usize,
    pub k: usize,
    pub n: usize,
}

/// A read-only strided operand: element (i, j) is at `ptr + i·rs + j·cs`.
#[derive(Debug, Clone, Copy)]
pub struct Strided<T> {
    pub ptr: *const T,
    pub rs: isize,
    pub cs: isize,
}

/// A writable strided operand.
#[derive(Debug, Clone, Copy)]
pub struct StridedMut<T> {
    pub ptr: *mut T,
    pub rs: isize,
    pub cs: isize,
}

/// `i·rs + j·cs`.
#[inline(always)]
fn offset(i: usize, j: usize, rs: isize, cs: isize) -> isize {
    i as isize * rs + j as isize * cs
}

impl<T> Strided<T> {
    pub fn new(ptr: *const T, rs: isize, cs: isize) -> Self {
        Self { ptr, rs, cs }
    }

    /// The operand whose (0, 0) is this one's (i, j).
    ///
    /// # Safety
    /// (i, j) is inside the allocation.
    #[inline(always)]
    pub unsafe fn at(self, i: usize, j: usize) -> Self {
        // SAFETY: the caller's contract.
        let ptr = unsafe { self.ptr.offset(offset(i, j, self.rs, self.cs)) };
        Self { ptr, ..self }
    }

    /// Element (i, j).
    ///
    /// # Safety
    /// (i, j) is inside the allocation.
    #[inline(always)]
    pub unsafe fn get(self, i: usize, j: usize) -> T
    where
        T: Copy,
    {
        // SAFETY: the caller's contract.
        unsafe { *self.ptr.offset(offset(i, j, self.rs, self.cs)) }
    }
}

impl<T> StridedMut<T> {
    pub fn new(ptr: *mut T, rs: isize, cs: isize) -> Self {
        Self { ptr, rs, cs }
    }

    /// The operand whose (0, 0) is this one's (i, j).
    ///
    /// # Safety
    /// (i, j) is inside the allocation.
    #[inline(always)]
    pub unsafe fn at(self, i: usize, j: usize) -> Self {
        // SAFETY: the caller's contract.
        let ptr = unsafe { self.ptr.offset(offset(i, j, self.rs, self.cs)) };
        Self { ptr, ..self }
    }
}
