//! Multi-scale attention (the paper's MAH; layer 2 of `docs/model.md`).
//!
//! H heads of width D each (the projections are D -> H*D, not D -> D split H ways);
//! scores at blocked places are replaced by -1e9; the output is `LN(ctx + Q)`, the
//! residual being the projected query of each head.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::fused;
use crate::model::nn::{masked_softmax, LayerNorm, Linear};

#[derive(Clone, Debug)]
pub struct MultiScaleAttention {
    w_q: Linear,
    w_k: Linear,
    w_v: Linear,
    layer_norm: LayerNorm,
    heads: usize,
    hidden: usize,
}

impl MultiScaleAttention {
    pub fn new(vb: VarBuilder, hidden: usize, heads: usize) -> Result<Self> {
        Ok(MultiScaleAttention {
            w_q: Linear::new(vb.pp("W_Q"), hidden, heads * hidden)?,
            w_k: Linear::new(vb.pp("W_K"), hidden, heads * hidden)?,
            w_v: Linear::new(vb.pp("W_V"), hidden, heads * hidden)?,
            layer_norm: LayerNorm::new(vb.pp("layer_norm"), hidden)?,
            heads,
            hidden,
        })
    }

    /// `x [N, S, D]`, `blocked` u8 `[N, H, S, S]` -> `[N, H, S, D]`.
    pub fn forward(&self, x: &Tensor, blocked: &Tensor) -> Result<Tensor> {
        let q = self.w_q.forward(x)?;
        let k = self.w_k.forward(x)?;
        let v = self.w_v.forward(x)?;
        let ctx_q = fused::attention(&q, &k, &v, blocked, self.heads)?;
        self.layer_norm.forward(&ctx_q)
    }

    /// Head 0 only, for one query row per group: `query [B, D]`, `keys [B, S, D]`,
    /// `blocked` u8 `[B, 1, S]` -> `[B, D]`. Equal to head 0 of [`Self::forward`] at
    /// the query row, since heads do not mix before the layer norm.
    pub fn forward_head0(&self, query: &Tensor, keys: &Tensor, blocked: &Tensor) -> Result<Tensor> {
        let d = self.hidden;
        let q = self.w_q.rows(d)?.forward(query)?.unsqueeze(1)?; // [B, 1, D]
        let k_t = self
            .w_k
            .rows(d)?
            .forward(keys)?
            .transpose(1, 2)?
            .contiguous()?; // [B, D, S]
        let v = self.w_v.rows(d)?.forward(keys)?; // [B, S, D]
        let attn = masked_softmax(&q.matmul(&k_t)?, blocked, 1.0 / (d as f64).sqrt())?;
        let ctx = attn.matmul(&v)?;
        self.layer_norm.forward(&(ctx + q)?)?.squeeze(1)
    }
}
