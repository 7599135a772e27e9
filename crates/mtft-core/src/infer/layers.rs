//! The fast engine's layers: a dense layer with its weights transposed for gemm, and a
//! layer norm in the CPU's SIMD width; helpers that read weights out of candle tensors.

use candle_core::{DType, Storage};
use candle_nn::VarBuilder;
use pulp::Simd;

use crate::matmul::{matmul, Mat, MatMut};
use crate::model::nn::LayerNorm;

use super::simd::{squared_deviation, sum};

/// `y = x W^T + b` with `W^T [in, out]` stored row-major.
#[derive(Clone, Debug)]
pub(super) struct Dense {
    pub(super) w_t: Vec<f32>,
    pub(super) bias: Vec<f32>,
    pub(super) inputs: usize,
    pub(super) outputs: usize,
}

impl Dense {
    pub(super) fn load(
        vb: &VarBuilder,
        name: &str,
        inputs: usize,
        outputs: usize,
    ) -> candle_core::Result<Self> {
        let w_t = with_values(vb, (outputs, inputs), &format!("{name}.weight"), |w| {
            transpose(w, outputs, inputs)
        })?;
        Ok(Dense {
            w_t,
            bias: values(vb, outputs, &format!("{name}.bias"))?,
            inputs,
            outputs,
        })
    }

    /// Several layers with the same input side by side: `[in, out_1 + out_2 + ...]`.
    pub(super) fn concat(parts: &[Dense]) -> Dense {
        let inputs = parts[0].inputs;
        let outputs = parts.iter().map(|p| p.outputs).sum();
        let mut w_t = Vec::with_capacity(inputs * outputs);
        for r in 0..inputs {
            for p in parts {
                w_t.extend_from_slice(&p.w_t[r * p.outputs..(r + 1) * p.outputs]);
            }
        }
        Dense {
            w_t,
            bias: parts.iter().flat_map(|p| p.bias.iter().copied()).collect(),
            inputs,
            outputs,
        }
    }

    /// The first `n` outputs only.
    pub(super) fn first_outputs(&self, n: usize) -> Dense {
        Dense {
            w_t: self
                .w_t
                .chunks_exact(self.outputs)
                .flat_map(|row| row[..n].iter().copied())
                .collect(),
            bias: self.bias[..n].to_vec(),
            inputs: self.inputs,
            outputs: n,
        }
    }

    /// `y [rows, out] = x [rows, in] W^T + b`.
    #[inline(always)]
    pub(super) fn apply(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        self.apply_strided(x, rows, y, self.outputs);
    }

    /// `y [rows, out] = x [rows, in] W^T`, the bias left out: for a caller that adds it
    /// in a pass over `y` it makes anyway, instead of writing `y` once more first.
    pub(super) fn product(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        self.gemm(x, rows, y, self.outputs, false);
    }

    /// `y = x W^T + b` into rows `row_stride` apart (columns past `out` untouched).
    pub(super) fn apply_strided(&self, x: &[f32], rows: usize, y: &mut [f32], row_stride: usize) {
        for row in y.chunks_mut(row_stride).take(rows) {
            row[..self.outputs].copy_from_slice(&self.bias);
        }
        self.gemm(x, rows, y, row_stride, true);
    }

    /// The bias as one more input row of `W^T`: `[x, 1] W'^T = x W^T + b`, so a product
    /// whose inputs end in a column of ones needs no pass to set the bias first.
    pub(super) fn bias_as_input(mut self) -> Dense {
        self.w_t.extend_from_slice(&self.bias);
        self.inputs += 1;
        self.bias.iter_mut().for_each(|b| *b = 0.0);
        self
    }

    /// `y += x W^T` (no bias).
    pub(super) fn accumulate(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        self.gemm(x, rows, y, self.outputs, true);
    }

    /// `x W^T` into (or, `accumulate`, added to) rows of `y` `row_stride` apart.
    pub(super) fn gemm(
        &self,
        x: &[f32],
        rows: usize,
        y: &mut [f32],
        row_stride: usize,
        accumulate: bool,
    ) {
        let (i, o) = (self.inputs, self.outputs);
        matmul(
            MatMut::new(y, rows, o, row_stride),
            Mat::new(x, rows, i, i),
            Mat::new(&self.w_t, i, o, o),
            accumulate,
        );
    }
}

#[derive(Clone, Debug)]
pub(super) struct Norm {
    pub(super) weight: Vec<f32>,
    pub(super) bias: Vec<f32>,
}

impl Norm {
    pub(super) fn load(vb: &VarBuilder, name: &str, dim: usize) -> candle_core::Result<Self> {
        Ok(Norm {
            weight: values(vb, dim, &format!("{name}.weight"))?,
            bias: values(vb, dim, &format!("{name}.bias"))?,
        })
    }

    /// Layer norm of every row of `x` in place (biased variance, eps 1e-5).
    #[inline(always)]
    pub(super) fn apply<S: Simd>(&self, simd: S, x: &mut [f32]) {
        let d = self.weight.len();
        for row in x.chunks_exact_mut(d) {
            self.normalize(simd, row);
        }
    }

    /// `LN(x + shift)` of every row, `shift` added to each row just before its norm (one
    /// pass over `x`, not two).
    #[inline(always)]
    pub(super) fn apply_shifted<S: Simd>(&self, simd: S, x: &mut [f32], shift: &[f32]) {
        let d = self.weight.len();
        for row in x.chunks_exact_mut(d) {
            row.iter_mut().zip(shift).for_each(|(v, s)| *v += s);
            self.normalize(simd, row);
        }
    }

    #[inline(always)]
    pub(super) fn normalize<S: Simd>(&self, simd: S, row: &mut [f32]) {
        let d = self.weight.len();
        let mean = sum(simd, row) / d as f32;
        let var = squared_deviation(simd, row, mean) / d as f32;
        let inv = 1.0 / (var + LayerNorm::EPS).sqrt();
        for ((v, w), b) in row.iter_mut().zip(&self.weight).zip(&self.bias) {
            *v = (*v - mean) * inv * w + b;
        }
    }
}

/// A stored tensor as f32 values, row-major.
pub(super) fn values<S: Into<candle_core::Shape>>(
    vb: &VarBuilder,
    shape: S,
    name: &str,
) -> candle_core::Result<Vec<f32>> {
    with_values(vb, shape, name, <[f32]>::to_vec)
}

/// `f` of a checkpoint tensor's values, read in place where the tensor is already f32 on
/// the CPU (the big ones are tens of MB; a transient copy adds to the peak memory).
pub(super) fn with_values<S: Into<candle_core::Shape>, R>(
    vb: &VarBuilder,
    shape: S,
    name: &str,
    f: impl FnOnce(&[f32]) -> R,
) -> candle_core::Result<R> {
    let tensor = vb.get(shape, name)?.to_dtype(DType::F32)?.contiguous()?;
    {
        let (storage, layout) = tensor.storage_and_layout();
        if let (Storage::Cpu(cpu), Some((start, end))) = (&*storage, layout.contiguous_offsets()) {
            return Ok(f(&cpu.as_slice::<f32>()?[start..end]));
        }
    } // (the storage's lock is released before the copy below takes it again)
    Ok(f(&tensor.flatten_all()?.to_vec1::<f32>()?))
}

/// `[rows, cols]` -> `[cols, rows]`.
pub(super) fn transpose(w: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; w.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = w[r * cols + c];
        }
    }
    t
}

/// Every row of `y [rows, bias.len()]` set to `bias`.
#[inline(always)]
pub(super) fn fill_rows(y: &mut [f32], bias: &[f32], rows: usize) {
    for row in y[..rows * bias.len()].chunks_exact_mut(bias.len()) {
        row.copy_from_slice(bias);
    }
}
