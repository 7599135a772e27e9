//! Matrix products on plain f32 buffers, for the inference path ([`crate::infer`]).
//!
//! They go to the same gemm crate (and AVX-512 kernels) that candle uses, called directly:
//! strided views let one call read a head's rows inside a packed Q/K/V buffer, or write
//! them into a head-interleaved output, with no copies, and the bias (or a residual) is
//! accumulated in place. Besides a prefetch hint in [`crate::infer::panels`], this is the crate's
//! only `unsafe`: every view is bounds-checked here before the pointers go to gemm.
#![allow(unsafe_code)]

/// A read-only matrix view: element (r, c) is `data[r * row_stride + c * col_stride]`.
#[derive(Clone, Copy, Debug)]
pub struct Mat<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a> Mat<'a> {
    /// Row-major rows of `cols` values, `row_stride` apart, starting at `data[0]`.
    pub fn new(data: &'a [f32], rows: usize, cols: usize, row_stride: usize) -> Self {
        let m = Mat {
            data,
            rows,
            cols,
            row_stride,
            col_stride: 1,
        };
        m.check();
        m
    }

    /// The transpose (a view; nothing moves).
    pub fn t(self) -> Self {
        Mat {
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
            ..self
        }
    }

    fn check(&self) {
        assert!(
            self.rows > 0 && self.cols > 0,
            "empty matrix {}x{}",
            self.rows,
            self.cols
        );
        let last = (self.rows - 1) * self.row_stride + (self.cols - 1) * self.col_stride;
        assert!(
            last < self.data.len(),
            "a {}x{} view with row stride {} needs {} values, the buffer has {}",
            self.rows,
            self.cols,
            self.row_stride,
            last + 1,
            self.data.len()
        );
    }
}

/// A writable row-major view: rows of `cols` values, `row_stride` apart.
#[derive(Debug)]
pub struct MatMut<'a> {
    data: &'a mut [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
}

impl<'a> MatMut<'a> {
    pub fn new(data: &'a mut [f32], rows: usize, cols: usize, row_stride: usize) -> Self {
        Mat::new(data, rows, cols, row_stride);
        MatMut {
            data,
            rows,
            cols,
            row_stride,
        }
    }
}

/// `c = a b`, or `c += a b` with `accumulate`. Single-threaded: the callers split work
/// between threads themselves.
pub fn matmul(c: MatMut, a: Mat, b: Mat, accumulate: bool) {
    matmul_on(c, a, b, accumulate, 1);
}

/// [`matmul`] with gemm sharing the product out between `threads` threads of the current
/// rayon pool (for callers that do not split the work themselves).
pub fn matmul_on(c: MatMut, a: Mat, b: Mat, accumulate: bool, threads: usize) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert!(
        b.rows == k && c.rows == m && c.cols == n,
        "matmul of {}x{} by {}x{} into {}x{}",
        a.rows,
        a.cols,
        b.rows,
        b.cols,
        c.rows,
        c.cols
    );
    // SAFETY: every index gemm reads or writes, (r * rs + col * cs) for r, col inside the
    // stated shape, was bounds-checked by the views' constructors; `c` is a unique borrow,
    // so it overlaps neither `a` nor `b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.data.as_mut_ptr(),
            1,
            c.row_stride as isize,
            accumulate,
            a.data.as_ptr(),
            a.col_stride as isize,
            a.row_stride as isize,
            b.data.as_ptr(),
            b.col_stride as isize,
            b.row_stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            if threads > 1 {
                gemm::Parallelism::Rayon(threads)
            } else {
                gemm::Parallelism::None
            },
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|p| a[i * k + p] * b[p * n + j]).sum();
            }
        }
        c
    }

    #[test]
    fn products_transposes_strides_and_accumulation() {
        let (m, k, n) = (3, 4, 5);
        let a: Vec<f32> = (0..m * k).map(|v| v as f32 * 0.5 - 2.0).collect();
        let b: Vec<f32> = (0..k * n).map(|v| (v % 7) as f32 - 3.0).collect();
        let want = naive(&a, &b, m, k, n);

        let mut c = vec![0.0; m * n];
        matmul(
            MatMut::new(&mut c, m, n, n),
            Mat::new(&a, m, k, k),
            Mat::new(&b, k, n, n),
            false,
        );
        assert_eq!(c, want);

        // b given as its transpose [n, k]; c written with row stride 7 into a wider buffer
        // holding 1.0, accumulated.
        let b_t: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
        let mut wide = vec![1.0; (m - 1) * 7 + n];
        matmul(
            MatMut::new(&mut wide, m, n, 7),
            Mat::new(&a, m, k, k),
            Mat::new(&b_t, n, k, k).t(),
            true,
        );
        for i in 0..m {
            for j in 0..n {
                assert_eq!(wide[i * 7 + j], want[i * n + j] + 1.0);
            }
            if i + 1 < m {
                assert!(wide[i * 7 + n..(i + 1) * 7].iter().all(|&v| v == 1.0));
            }
        }
    }

    #[test]
    #[should_panic(expected = "needs 12 values")]
    fn a_view_past_the_buffer_is_refused() {
        Mat::new(&[0.0; 11], 3, 4, 4);
    }
}
