//! Small building blocks shared by the layers: a Linear that flattens leading axes,
//! layer norm and the masked softmax ([`crate::model::fused`], one op each with its own backward
//! pass), and the seeded dropout.
//!
//! candle's fused `softmax_last_dim` and `layer_norm` have no backward pass: a gradient
//! through them silently vanishes (so they are not used here).

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::fused;
use crate::rng::SplitMix64;

/// Inference, or training with dropout drawn from a seeded stream.
#[derive(Debug)]
pub enum Mode<'a> {
    Eval,
    Train(&'a mut SplitMix64),
}

impl Mode<'_> {
    pub fn is_train(&self) -> bool {
        matches!(self, Mode::Train(_))
    }
}

/// `y = x W^T + b` over the last axis of an input of any rank.
#[derive(Clone, Debug)]
pub struct Linear {
    /// `W [out, in]` for weights being trained; `W^T [in, out]`, stored contiguously, for
    /// the others. candle's gemm wants the weight operand with unit row stride; `W.t()` of
    /// a row-major `W` has not, so every product would first copy (pack) the whole weight:
    /// at one scene that copy of `enc_l3` (5 M values) cost a third of the forward pass.
    /// Trained weights (`Var`s, updated in place) keep `W`, whose view follows the updates.
    weight: Tensor,
    transposed: bool,
    bias: Tensor,
}

impl Linear {
    pub fn new(vb: VarBuilder, in_dim: usize, out_dim: usize) -> Result<Self> {
        let weight = vb.get((out_dim, in_dim), "weight")?;
        let bias = vb.get(out_dim, "bias")?;
        let transposed = !weight.is_variable();
        let weight = if transposed {
            weight.t()?.contiguous()?
        } else {
            weight
        };
        Ok(Linear {
            weight,
            transposed,
            bias,
        })
    }

    /// Not a training variable (its values cannot change).
    pub fn is_frozen(&self) -> bool {
        self.transposed
    }

    /// The first `rows` output features only (head 0 of a multi-head projection).
    pub fn rows(&self, rows: usize) -> Result<Linear> {
        Ok(Linear {
            weight: self
                .weight
                .narrow(if self.transposed { 1 } else { 0 }, 0, rows)?,
            transposed: self.transposed,
            bias: self.bias.narrow(0, 0, rows)?,
        })
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let in_dim = dims[dims.len() - 1];
        let rows = x.elem_count() / in_dim.max(1);
        if !self.transposed {
            // A weight being trained: one op with its own backward pass.
            return fused::linear(x, &self.weight, &self.bias);
        }
        let weight_t = self.weight.clone();
        let y = x
            .reshape((rows, in_dim))?
            .matmul(&weight_t)?
            .broadcast_add(&self.bias)?;
        let mut out_dims = dims.to_vec();
        *out_dims.last_mut().expect("rank >= 1") = self.bias.dim(0)?;
        y.reshape(out_dims)
    }
}

/// Layer norm over the last axis (eps 1e-5, as torch.nn.LayerNorm).
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    pub const EPS: f32 = 1e-5;

    pub fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        Ok(LayerNorm {
            weight: vb.get(dim, "weight")?,
            bias: vb.get(dim, "bias")?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        fused::layer_norm(x, &self.weight, &self.bias, f64::from(Self::EPS))
    }
}

/// `softmax(scores * scale)` over the last axis with the scores at blocked places
/// (`blocked != 0`, u8 of the scores' shape) replaced by -1e9, as the released model's
/// `masked_fill_`: a row with every key blocked becomes uniform, never NaN.
pub fn masked_softmax(scores: &Tensor, blocked: &Tensor, scale: f64) -> Result<Tensor> {
    fused::masked_softmax(scores, blocked, scale)
}

pub fn leaky_relu(x: &Tensor) -> Result<Tensor> {
    candle_nn::ops::leaky_relu(x, 0.1)
}

/// Inverted dropout with a mask from the seeded stream (candle's CPU RNG cannot be
/// seeded); the identity in evaluation.
pub fn dropout(x: &Tensor, p: f64, mode: &mut Mode) -> Result<Tensor> {
    let Mode::Train(rng) = mode else {
        return Ok(x.clone());
    };
    if p <= 0.0 {
        return Ok(x.clone());
    }
    let keep = 1.0 / (1.0 - p);
    let mask: Vec<f32> = (0..x.elem_count())
        .map(|_| {
            if rng.next_unit() >= p {
                keep as f32
            } else {
                0.0
            }
        })
        .collect();
    let mask = Tensor::from_vec(mask, x.shape(), x.device())?.to_dtype(x.dtype())?;
    x.mul(&mask)
}

/// Converts a stored tensor (f32, f16 or bf16) to f32.
pub fn to_f32(t: &Tensor) -> Result<Tensor> {
    if t.dtype() == DType::F32 {
        Ok(t.clone())
    } else {
        t.to_dtype(DType::F32)
    }
}
