//! CRMF, the continuity-representation-guided multi-scale fusion (layers 4-5 of `docs/model.md`),
//! and the temporal feature `e_temp` built from it. The ablations (M-TF, V-TF) skip
//! the fusion and flatten the merged last pass instead (see [`crate::config::Variant`]).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::nn::{leaky_relu, Linear};

/// `MultiScaleFus`: fuses the H scales of each step, guided by the continuity
/// representation `R_c`.
#[derive(Clone, Debug)]
pub struct MultiScaleFusion {
    w_q: Linear,
    w_k: Linear,
    w_v: Linear,
    hidden: usize,
}

impl MultiScaleFusion {
    pub fn new(vb: VarBuilder, hidden: usize) -> Result<Self> {
        Ok(MultiScaleFusion {
            w_q: Linear::new(vb.pp("W_Q"), hidden, hidden)?,
            w_k: Linear::new(vb.pp("W_K"), hidden, hidden)?,
            w_v: Linear::new(vb.pp("W_V"), hidden, hidden)?,
            hidden,
        })
    }

    /// `R_m [N, H, L, D]` and the continuity weights `[N, H, 1, L]` -> `[F; R_c]`,
    /// `[N, L + H, D]`.
    pub fn forward(&self, r_m: &Tensor, continuity: &Tensor) -> Result<Tensor> {
        // Continuity representation: R_c[n, h] = sum_a w[n, h, a] R_m[n, h, a].
        let r_c = continuity.matmul(r_m)?.squeeze(2)?; // [N, H, D]
        let q = self.w_q.forward(&r_c)?.unsqueeze(3)?; // [N, H, D, 1]
        let k = self.w_k.forward(r_m)?; // [N, H, L, D]
        let v = self.w_v.forward(r_m)?;
        // score[n, h, a] = <Q[h], K[h, a]> / sqrt(D); softmax over the H scales.
        let scores = (k.matmul(&q)? / (self.hidden as f64).sqrt())?; // [N, H, L, 1]
        let alpha = candle_nn::ops::softmax(&scores, 1)?;
        let fused = alpha.broadcast_mul(&v)?.sum(1)?; // F [N, L, D]
        Tensor::cat(&[&fused, &r_c], 1)
    }
}

/// `enc_l4(leaky_relu(enc_l3(flatten(rows))))`: the temporal feature of each vehicle.
#[derive(Clone, Debug)]
pub struct TemporalHead {
    enc_l3: Linear,
    enc_l4: Linear,
}

impl TemporalHead {
    /// `vb` at the model root; `rows` rows of width `hidden` are flattened.
    pub fn new(vb: VarBuilder, rows: usize, hidden: usize) -> Result<Self> {
        let flat = rows * hidden;
        Ok(TemporalHead {
            enc_l3: Linear::new(vb.pp("enc_l3"), flat, flat / 2)?,
            enc_l4: Linear::new(vb.pp("enc_l4"), flat / 2, hidden)?,
        })
    }

    /// `[N, rows, D]` flattened row by row -> `e_temp [N, D]`.
    pub fn forward(&self, rows: &Tensor) -> Result<Tensor> {
        let flat = rows.flatten_from(1)?;
        self.enc_l4
            .forward(&leaky_relu(&self.enc_l3.forward(&flat)?)?)
    }
}
