//! The temporal encoder (layer 3 of `docs/model.md`): one `TempEL` layer, MHA then FFN, applied
//! four times with the same weights. Passes 1-3 merge the heads per step with `enc_l2`;
//! pass 4 keeps them apart as the multi-scale motion representation `R_m [N, H, L, D]`.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::attention::MultiScaleAttention;
use crate::model::nn::{LayerNorm, Linear};

/// Passes of the shared encoder layer.
pub const PASSES: usize = 4;

#[derive(Clone, Debug)]
struct FeedForward {
    linear1: Linear,
    linear2: Linear,
    layer_norm: LayerNorm,
}

impl FeedForward {
    fn new(vb: VarBuilder, hidden: usize) -> Result<Self> {
        Ok(FeedForward {
            linear1: Linear::new(vb.pp("Linear1"), hidden, 2 * hidden)?,
            linear2: Linear::new(vb.pp("Linear2"), 2 * hidden, hidden)?,
            layer_norm: LayerNorm::new(vb.pp("layer_norm"), hidden)?,
        })
    }

    /// `LN(Linear2(relu(Linear1(y))) + y)`.
    fn forward(&self, y: &Tensor) -> Result<Tensor> {
        let z = self.linear2.forward(&self.linear1.forward(y)?.relu()?)?;
        self.layer_norm.forward(&(z + y)?)
    }
}

#[derive(Clone, Debug)]
pub struct TemporalEncoder {
    self_attn: MultiScaleAttention,
    ffn: FeedForward,
    /// `enc_l2`: merges the H heads of a step (`H*D -> D`).
    merge: Linear,
}

impl TemporalEncoder {
    /// `vb` at the model root: the layer is `TempEL.*`, the merge `enc_l2`.
    pub fn new(vb: VarBuilder, hidden: usize, heads: usize) -> Result<Self> {
        Ok(TemporalEncoder {
            self_attn: MultiScaleAttention::new(
                vb.pp("TempEL").pp("enc_self_attn"),
                hidden,
                heads,
            )?,
            ffn: FeedForward::new(vb.pp("TempEL").pp("ffn"), hidden)?,
            merge: Linear::new(vb.pp("enc_l2"), heads * hidden, hidden)?,
        })
    }

    /// Embedded history `[N, L, D]` and observation mask `[N, H, L, L]` -> `R_m [N, H, L, D]`.
    pub fn forward(&self, embedded: &Tensor, observation: &Tensor) -> Result<Tensor> {
        let mut x = embedded.clone();
        for _ in 1..PASSES {
            x = self.merge_heads(&self.layer(&x, observation)?)?;
        }
        self.layer(&x, observation)
    }

    /// One pass of `TempEL`: `[N, L, D]` -> `[N, H, L, D]`.
    fn layer(&self, x: &Tensor, observation: &Tensor) -> Result<Tensor> {
        self.ffn.forward(&self.self_attn.forward(x, observation)?)
    }

    /// `[N, H, L, D]` -> `enc_l2` of the heads concatenated per step (head-major) -> `[N, L, D]`.
    pub fn merge_heads(&self, y: &Tensor) -> Result<Tensor> {
        let (n, h, l, d) = y.dims4()?;
        let per_step = y.transpose(1, 2)?.contiguous()?.reshape((n, l, h * d))?;
        self.merge.forward(&per_step)
    }
}
