//! The interaction layer (`GlobalSocial`, layer 6 of `docs/model.md`): multi-head attention over
//! the vehicles of each scene, of which only head 0 at the target's row is used.
//!
//! The released code attends over the whole batch with an N x N block mask and
//! computes all H heads. Here each scene's rows are gathered into a padded `[B, S, D]`
//! block (S the largest scene) and only head 0 of the target's query is computed:
//! the same numbers (padding is blocked with the same -1e9 fill, whose weight
//! underflows to exactly 0 since the target itself is always a visible key), a
//! fraction of the work.

use candle_core::{Device, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::attention::MultiScaleAttention;

/// Where each scene's rows are in the batch, as index tensors built once per batch.
#[derive(Clone, Debug)]
pub struct SceneIndex {
    /// Row of each scene's target, u32 `[B]`.
    pub targets: Tensor,
    /// Rows of each scene padded to the largest scene, u32 `[B * S]`.
    pub members: Tensor,
    /// 1 at padding, u8 `[B, 1, S]`.
    pub padding: Tensor,
    pub scenes: usize,
    pub max_size: usize,
}

impl SceneIndex {
    pub fn new(scene_sizes: &[usize], device: &Device) -> Result<Self> {
        let b = scene_sizes.len();
        let s = scene_sizes.iter().copied().max().unwrap_or(1);
        let mut targets = Vec::with_capacity(b);
        let mut members = Vec::with_capacity(b * s);
        let mut padding = Vec::with_capacity(b * s);
        let mut start = 0u32;
        for &size in scene_sizes {
            targets.push(start);
            for j in 0..s {
                let real = j < size;
                // Padding points at the target row; it is blocked anyway.
                members.push(if real { start + j as u32 } else { start });
                padding.push(u8::from(!real));
            }
            start += size as u32;
        }
        Ok(SceneIndex {
            targets: Tensor::from_vec(targets, b, device)?,
            members: Tensor::from_vec(members, b * s, device)?,
            padding: Tensor::from_vec(padding, (b, 1, s), device)?,
            scenes: b,
            max_size: s,
        })
    }
}

#[derive(Clone, Debug)]
pub struct Interaction {
    attention: MultiScaleAttention,
}

impl Interaction {
    pub fn new(vb: VarBuilder, hidden: usize, heads: usize) -> Result<Self> {
        Ok(Interaction {
            attention: MultiScaleAttention::new(vb.pp("GlobalSocial"), hidden, heads)?,
        })
    }

    /// Temporal features `e_temp [N, D]` -> `v_tar [B, D]`.
    pub fn forward(&self, e_temp: &Tensor, index: &SceneIndex) -> Result<Tensor> {
        let d = e_temp.dim(1)?;
        let query = e_temp.index_select(&index.targets, 0)?;
        let keys =
            e_temp
                .index_select(&index.members, 0)?
                .reshape((index.scenes, index.max_size, d))?;
        self.attention.forward_head0(&query, &keys, &index.padding)
    }
}
