//! Dense layers and layer norms, forward and backward, on row-major f32 buffers. Products go
//! to gemm ([`crate::matmul`]) single-threaded: the caller gives each thread its own rows.

use rayon::prelude::*;

use pulp::{Arch, Simd, WithSimd};

use crate::infer::simd;
use crate::matmul::{matmul, Mat, MatMut};

/// torch.nn.LayerNorm's epsilon, as the released model uses.
const LN_EPS: f32 = 1e-5;

/// A dense layer's weights as stored in a checkpoint: `W [out, in]` row-major, `b [out]`.
#[derive(Clone, Copy, Debug)]
pub struct Dense<'a> {
    pub weight: &'a [f32],
    pub bias: &'a [f32],
}

impl Dense<'_> {
    pub fn outputs(&self) -> usize {
        self.bias.len()
    }

    pub fn inputs(&self) -> usize {
        self.weight.len() / self.bias.len()
    }

    /// `y [rows, out] = x [rows, in] W^T + b`; `x` rows are `x_stride` apart.
    pub fn forward(&self, x: &[f32], rows: usize, x_stride: usize, y: &mut [f32]) {
        let (i, o) = (self.inputs(), self.outputs());
        for row in y[..rows * o].chunks_exact_mut(o) {
            row.copy_from_slice(self.bias);
        }
        matmul(
            MatMut::new(y, rows, o, o),
            Mat::new(x, rows, i, x_stride),
            Mat::new(self.weight, o, i, i).t(),
            true,
        );
    }

    /// [`Dense::forward`] for a few rows of a wide layer (a chunk's vehicles into
    /// `enc_l3`), computed as `W x^T`: gemm's tiles are 64 rows tall, which `out` rows fill
    /// and a few dozen do not. `scratch` holds the product before it is transposed.
    pub fn forward_few(
        &self,
        x: &[f32],
        rows: usize,
        x_stride: usize,
        y: &mut [f32],
        scratch: &mut Vec<f32>,
    ) {
        let (i, o) = (self.inputs(), self.outputs());
        let yt = sized(scratch, o * rows);
        matmul(
            MatMut::new(yt, o, rows, rows),
            Mat::new(self.weight, o, i, i),
            Mat::new(x, rows, i, x_stride).t(),
            false,
        );
        for (r, row) in y[..rows * o].chunks_exact_mut(o).enumerate() {
            for (j, (y, b)) in row.iter_mut().zip(self.bias).enumerate() {
                *y = yt[j * rows + r] + b;
            }
        }
    }

    /// `dx [rows, in] (+)= dy W`.
    pub fn backward_input(&self, dy: &[f32], rows: usize, dx: &mut [f32], accumulate: bool) {
        let (i, o) = (self.inputs(), self.outputs());
        matmul(
            MatMut::new(dx, rows, i, i),
            Mat::new(dy, rows, o, o),
            Mat::new(self.weight, o, i, i),
            accumulate,
        );
    }
}

/// Gradients of a dense layer, summed over every use of it.
#[derive(Clone, Debug)]
pub struct DenseGrad {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

impl DenseGrad {
    pub fn zeros(inputs: usize, outputs: usize) -> Self {
        DenseGrad {
            weight: vec![0.0; inputs * outputs],
            bias: vec![0.0; outputs],
        }
    }

    /// `dW += dy^T x`, `db += sum of the rows of dy`, for `y = x W^T + b` over `rows` rows.
    pub fn accumulate(&mut self, x: &[f32], x_stride: usize, dy: &[f32], rows: usize) {
        let o = self.bias.len();
        let i = self.weight.len() / o;
        matmul(
            MatMut::new(&mut self.weight, o, i, i),
            Mat::new(dy, rows, o, o).t(),
            Mat::new(x, rows, i, x_stride),
            true,
        );
        add_rows(&mut self.bias, dy);
    }

    pub fn clear(&mut self) {
        self.weight.fill(0.0);
        self.bias.fill(0.0);
    }

    pub fn add(&mut self, other: &DenseGrad) {
        add(&mut self.weight, &other.weight);
        add(&mut self.bias, &other.bias);
    }
}

/// `acc += x`, elementwise (in parallel pieces when long: the sum of two chunks' gradients
/// of `enc_l3` is 5 M values).
pub fn add(acc: &mut [f32], x: &[f32]) {
    const PIECE: usize = 1 << 16;
    let piece = |(acc, x): (&mut [f32], &[f32])| {
        for (a, b) in acc.iter_mut().zip(x) {
            *a += b;
        }
    };
    if acc.len() > PIECE {
        acc.par_chunks_mut(PIECE)
            .zip(x.par_chunks(PIECE))
            .for_each(piece);
    } else {
        piece((acc, x));
    }
}

/// `acc[j] += sum over rows of rows[r, j]`.
pub fn add_rows(acc: &mut [f32], rows: &[f32]) {
    for row in rows.chunks_exact(acc.len()) {
        add(acc, row);
    }
}

/// What a layer norm's backward pass needs: the normalised input and each row's
/// reciprocal standard deviation.
#[derive(Clone, Debug, Default)]
pub struct NormTape {
    pub normalised: Vec<f32>,
    pub rstd: Vec<f32>,
}

/// Layer norm over rows of `gamma.len()` values (biased variance, as torch): `x` in,
/// the output written to `y`; `tape` keeps `(x - mean) * rstd` and `rstd`.
pub fn layer_norm(x: &[f32], gamma: &[f32], beta: &[f32], y: &mut [f32], tape: &mut NormTape) {
    let d = gamma.len();
    sized(&mut tape.normalised, x.len());
    sized(&mut tape.rstd, x.len() / d);
    Arch::new().dispatch(NormForward {
        x,
        gamma,
        beta,
        y,
        tape,
    });
}

struct NormForward<'a> {
    x: &'a [f32],
    gamma: &'a [f32],
    beta: &'a [f32],
    y: &'a mut [f32],
    tape: &'a mut NormTape,
}

impl WithSimd for NormForward<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        let NormForward {
            x,
            gamma,
            beta,
            y,
            tape,
        } = self;
        let d = gamma.len();
        for (((x, y), xhat), rstd) in x
            .chunks_exact(d)
            .zip(y.chunks_exact_mut(d))
            .zip(tape.normalised.chunks_exact_mut(d))
            .zip(tape.rstd.iter_mut())
        {
            let mean = simd::sum(simd, x) / d as f32;
            *rstd = 1.0 / (simd::squared_deviation(simd, x, mean) / d as f32 + LN_EPS).sqrt();
            for j in 0..d {
                xhat[j] = (x[j] - mean) * *rstd;
                y[j] = xhat[j] * gamma[j] + beta[j];
            }
        }
    }
}

/// `buf` resized to `len` values, kept from the step before: for buffers written in full
/// before they are read. Reusing them spares a fresh allocation's page faults each step.
pub fn sized(buf: &mut Vec<f32>, len: usize) -> &mut [f32] {
    buf.resize(len, 0.0);
    buf
}

/// `buf` resized to `len` zeros, for buffers that are accumulated into.
pub fn zeroed(buf: &mut Vec<f32>, len: usize) -> &mut [f32] {
    buf.clear();
    buf.resize(len, 0.0);
    buf
}

/// The backward pass of [`layer_norm`]: `dy` in, `dx` written; `dgamma`, `dbeta` summed.
pub fn layer_norm_backward(
    tape: &NormTape,
    gamma: &[f32],
    dy: &[f32],
    dx: &mut [f32],
    grad: &mut NormGrad,
) {
    Arch::new().dispatch(NormBackward {
        tape,
        gamma,
        dy,
        dx,
        grad,
    });
}

struct NormBackward<'a> {
    tape: &'a NormTape,
    gamma: &'a [f32],
    dy: &'a [f32],
    dx: &'a mut [f32],
    grad: &'a mut NormGrad,
}

impl WithSimd for NormBackward<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        let NormBackward {
            tape,
            gamma,
            dy,
            dx,
            grad,
        } = self;
        let d = gamma.len();
        let (dgamma, dbeta) = (&mut grad.gamma[..d], &mut grad.beta[..d]);
        for (((dy, dx), xhat), &rstd) in dy
            .chunks_exact(d)
            .zip(dx.chunks_exact_mut(d))
            .zip(tape.normalised.chunks_exact(d))
            .zip(&tape.rstd)
        {
            // dx = rstd (g - mean(g) - xhat mean(g xhat)), g = dy * gamma, kept in dx.
            for j in 0..d {
                dx[j] = dy[j] * gamma[j];
                dgamma[j] += dy[j] * xhat[j];
                dbeta[j] += dy[j];
            }
            let mean_g = simd::sum(simd, dx) / d as f32;
            let mean_gx = simd::dot(simd, dx, xhat) / d as f32;
            for j in 0..d {
                dx[j] = rstd * (dx[j] - mean_g - xhat[j] * mean_gx);
            }
        }
    }
}

/// Gradients of a layer norm's affine weights.
#[derive(Clone, Debug)]
pub struct NormGrad {
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
}

impl NormGrad {
    pub fn zeros(d: usize) -> Self {
        NormGrad {
            gamma: vec![0.0; d],
            beta: vec![0.0; d],
        }
    }

    pub fn clear(&mut self) {
        self.gamma.fill(0.0);
        self.beta.fill(0.0);
    }

    pub fn add(&mut self, other: &NormGrad) {
        add(&mut self.gamma, &other.gamma);
        add(&mut self.beta, &other.beta);
    }
}
