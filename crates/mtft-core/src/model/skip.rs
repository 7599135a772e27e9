//! The history skip (ours, not the release's; [`crate::config::Config::history_skip`]):
//! the target's own history and the prior's path, standardised, through one linear layer
//! `dec_skip`, added to `v_tar` before the decoder.
//!
//! Why: the released network sees the target's history only through the temporal
//! encoder, the multi-scale fusion and the interaction layer, which a CPU budget does not
//! train far; a direct path lets the decoder use speed and curvature from the first steps.
//! The standardisation (`dec_skip.input_mean`, `dec_skip.input_std`, fixed statistics of
//! the training data, not trained) matters: positions early in the history spread over
//! tens of metres, the last ones over centimetres.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::nn::Linear;

#[derive(Clone, Debug)]
pub struct HistorySkip {
    linear: Linear,
    mean: Tensor,
    std: Tensor,
}

impl HistorySkip {
    pub fn new(vb: VarBuilder, inputs: usize, hidden: usize) -> Result<Self> {
        let linear = Linear::new(vb.pp("dec_skip"), inputs, hidden)?;
        // Statistics, not weights: no gradient reaches them.
        let mean = vb.get(inputs, "dec_skip.input_mean")?.detach();
        let std = vb.get(inputs, "dec_skip.input_std")?.detach();
        Ok(HistorySkip { linear, mean, std })
    }

    /// `v_tar [B, D]` plus the layer on the skip inputs `[B, F]` ([`features`]).
    pub fn forward(&self, v_tar: &Tensor, features: &Tensor) -> Result<Tensor> {
        let standard = features
            .broadcast_sub(&self.mean)?
            .broadcast_div(&self.std)?;
        v_tar + self.linear.forward(&standard)?
    }
}

/// The skip inputs of each scene's target (row 0), `[B, F]` row-major: its L positions
/// (x, y; 0 at missing steps), its L mask values (1 observed, 0 missing), then the
/// prior's T positions when given (`prior [B, T, 2]`).
pub fn features(
    filled: &[f32],
    observed: &[u8],
    scene_sizes: &[usize],
    l: usize,
    prior: Option<&[f32]>,
) -> Vec<f32> {
    let b = scene_sizes.len();
    let t2 = prior.map_or(0, |p| p.len() / b.max(1));
    let mut out = Vec::with_capacity(b * (3 * l + t2));
    let mut row = 0;
    for (s, &size) in scene_sizes.iter().enumerate() {
        out.extend_from_slice(&filled[row * l * 2..(row + 1) * l * 2]);
        out.extend(
            observed[row * l..(row + 1) * l]
                .iter()
                .map(|&o| f32::from(o != 0)),
        );
        if let Some(p) = prior {
            out.extend_from_slice(&p[s * t2..(s + 1) * t2]);
        }
        row += size;
    }
    out
}

/// Mean and standard deviation of each skip input over the rows of `features` (`[B, F]`),
/// the deviation at least `floor` (an input constant over the data, such as the mask of
/// the last step when it is never hidden, would otherwise divide by zero).
pub fn statistics(features: &[f32], inputs: usize, floor: f32) -> (Vec<f32>, Vec<f32>) {
    let rows = (features.len() / inputs.max(1)).max(1) as f64;
    let mut mean = vec![0f64; inputs];
    let mut square = vec![0f64; inputs];
    for row in features.chunks_exact(inputs) {
        for (j, &x) in row.iter().enumerate() {
            mean[j] += f64::from(x);
            square[j] += f64::from(x) * f64::from(x);
        }
    }
    let mean: Vec<f64> = mean.iter().map(|m| m / rows).collect();
    let std = square
        .iter()
        .zip(&mean)
        .map(|(q, m)| ((q / rows - m * m).max(0.0).sqrt() as f32).max(floor))
        .collect();
    (mean.iter().map(|&m| m as f32).collect(), std)
}
