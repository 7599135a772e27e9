//! The assembled MTFT model (the released class `FMSTF`; see `docs/model.md`).
//!
//! ```text
//! history -> enc_l1 + PE -> TemporalEncoder (4 passes, observation mask) -> R_m
//!   -> CRMF (continuity weights, MultiScaleFus) -> [F; R_c] -> enc_l3, enc_l4 -> e_temp
//!   -> Interaction (GlobalSocial, head 0, per scene) -> v_tar -> Decoder -> [B, T, 2]
//! ```
//! The ablations M-TF and V-TF replace CRMF by `enc_l2` on the last pass (see
//! [`Variant`]). With a physics prior ([`Config::prior`], ours) the decoder's output is
//! the residual to a baseline's path of the target. Training runs [`Mtft::forward`] (a
//! candle graph, differentiable; [`Mode`] picks training or evaluation).
//! [`Mtft::predict`] runs the same function on plain buffers ([`crate::infer`], without
//! candle's per-op costs) when the weights are frozen f32;
//! both are checked against the NumPy reference.

use std::path::Path;
use std::sync::Arc;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;

use crate::baselines;
use crate::batch::Batch;
use crate::config::{Config, Variant};
use crate::crmf::{MultiScaleFusion, TemporalHead};
use crate::decoder::Decoder;
use crate::encoder::TemporalEncoder;
use crate::error::{Error, Result};
use crate::heading;
use crate::infer::Plan;
use crate::interaction::{Interaction, SceneIndex};
use crate::masks::{scale_mask, BatchMasks};
use crate::nn::{Linear, Mode};
use crate::weights::{self, LoadOptions};

/// Vehicles per forward pass in [`Mtft::predict`] (batches are cut into chunks of about
/// equal size, at most this plus one scene): large enough that the fixed cost of a pass
/// (reading `enc_l3`'s 20 MB) is spread over many vehicles, small enough that a pass's
/// buffers stay near 45 MB.
pub const PREDICT_CHUNK_ROWS: usize = 96;

/// Below twice this many vehicles a forward pass runs on one thread.
const MIN_SPLIT_ROWS: usize = 16;

/// A batch turned into model inputs: zero-filled history, masks and scene indices,
/// built once and shared by every layer.
#[derive(Clone, Debug)]
pub struct Inputs {
    /// f32 `[N, L, 2]`, 0 at missing steps.
    pub history: Tensor,
    pub masks: BatchMasks,
    pub scenes: SceneIndex,
    /// The physics prior's path of each target, `[B, T, 2]`, when the config has one
    /// ([`Config::prior`]): the decoder's output is added to it.
    pub prior: Option<Tensor>,
}

/// The forward pass's outputs.
#[derive(Clone, Debug)]
pub struct Outputs {
    /// f32 `[B, T, 2]`, metres in each scene's frame.
    pub prediction: Tensor,
    /// Temporal feature of every vehicle, f32 `[N, D]`.
    pub e_temp: Tensor,
    /// Interaction output at each target, f32 `[B, D]`.
    pub v_tar: Tensor,
}

#[derive(Clone, Debug)]
pub struct Mtft {
    config: Config,
    device: Device,
    /// f32 for use; f64 for gradient checks.
    dtype: DType,
    enc_l1: Linear,
    /// Positional encoding `[L, D]`.
    positional: Tensor,
    /// Scale mask `[H, L, L]` of this L (all zeros for V-TF).
    scale_mask: Vec<u8>,
    encoder: TemporalEncoder,
    fusion: Option<MultiScaleFusion>,
    temporal_head: TemporalHead,
    interaction: Interaction,
    decoder: Decoder,
    /// The inference path's copy of the weights, for frozen f32 models (loaded, not
    /// being trained: a copy would not follow training's in-place updates).
    plan: Option<Arc<Plan>>,
}

impl Mtft {
    /// Builds the model from a VarBuilder whose names are the checkpoint keys.
    pub fn new(vb: VarBuilder, config: &Config) -> Result<Self> {
        config.validate()?;
        let Config {
            history_len: l,
            future_len: t,
            hidden: d,
            heads: h,
            ..
        } = *config;
        let (device, dtype) = (vb.device().clone(), vb.dtype());
        let enc_l1 = Linear::new(vb.pp("enc_l1"), 2, d)?;
        let plan = if dtype == DType::F32 && enc_l1.is_frozen() {
            Some(Arc::new(Plan::new(&vb, config)?))
        } else {
            None
        };
        Ok(Mtft {
            enc_l1,
            positional: positional_encoding(l, d, &device)?.to_dtype(dtype)?,
            scale_mask: scale_mask(h, l, config.variant.has_scale_masks()),
            encoder: TemporalEncoder::new(vb.clone(), d, h)?,
            fusion: match config.variant {
                Variant::Mtft => Some(MultiScaleFusion::new(vb.pp("MultiScaleFus"), d)?),
                Variant::MTf | Variant::VTf => None,
            },
            temporal_head: TemporalHead::new(vb.clone(), config.temporal_rows(), d)?,
            interaction: Interaction::new(vb.clone(), d, h)?,
            decoder: Decoder::new(vb, d, t, config.dropout)?,
            plan,
            config: config.clone(),
            device,
            dtype,
        })
    }

    /// Loads a safetensors file or a PyTorch `.pth` checkpoint (strict: every tensor
    /// present with its shape, nothing unexpected but `enc_l5`).
    pub fn load(path: impl AsRef<Path>, options: &LoadOptions) -> Result<Self> {
        let (config, tensors) = weights::load(path.as_ref(), options)?;
        let vb = VarBuilder::from_tensors(tensors, candle_core::DType::F32, &Device::Cpu);
        Mtft::new(vb, &config)
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The inference path [`Mtft::predict`] runs on, when the model is frozen f32.
    pub fn plan(&self) -> Option<&Plan> {
        self.plan.as_deref()
    }

    /// Checks a batch's arrays and turns them into [`Inputs`].
    pub fn inputs(
        &self,
        history: &[f32],
        observed: &[u8],
        scene_sizes: &[usize],
    ) -> Result<Inputs> {
        let filled = self.inputs_check(history, observed, scene_sizes)?;
        let (l, h) = (self.config.history_len, self.config.heads);
        let n = filled.len() / (2 * l);
        let mut masks = BatchMasks::new(&self.scale_mask, observed, h, l, &self.device)?;
        masks.continuity = masks.continuity.to_dtype(self.dtype)?;
        let prior = match self.prior_paths(&filled, observed, scene_sizes) {
            Some(path) => {
                let shape = (scene_sizes.len(), self.config.future_len, 2);
                Some(Tensor::from_vec(path, shape, &self.device)?.to_dtype(self.dtype)?)
            }
            None => None,
        };
        Ok(Inputs {
            history: Tensor::from_vec(filled, (n, l, 2), &self.device)?.to_dtype(self.dtype)?,
            masks,
            scenes: SceneIndex::new(scene_sizes, &self.device)?,
            prior,
        })
    }

    /// The prior's path `[B, T, 2]` of each scene's target from checked arrays (None
    /// without a prior).
    fn prior_paths(
        &self,
        history: &[f32],
        observed: &[u8],
        scene_sizes: &[usize],
    ) -> Option<Vec<f32>> {
        let kind = self.config.prior?;
        Some(baselines::target_paths(
            kind.build().as_ref(),
            history,
            observed,
            scene_sizes,
            self.config.history_len,
            self.config.preset.rate_hz(),
            self.config.future_len,
        ))
    }

    /// Checks shapes and values; returns the history with 0 at missing steps.
    fn inputs_check(
        &self,
        history: &[f32],
        observed: &[u8],
        scene_sizes: &[usize],
    ) -> Result<Vec<f32>> {
        let l = self.config.history_len;
        let Some(n) = crate::batch::total_rows(scene_sizes) else {
            return Err(Error::Input(
                "scene_sizes sum to more than 2^64 rows".into(),
            ));
        };
        if scene_sizes.is_empty() {
            return Err(Error::Input("the batch has no scenes".into()));
        }
        if let Some(i) = scene_sizes.iter().position(|&s| s == 0) {
            return Err(Error::Input(format!("scene {i} has no rows")));
        }
        if n.checked_mul(l * 2) != Some(history.len()) || n.checked_mul(l) != Some(observed.len()) {
            return Err(Error::Input(format!(
                "the model expects history [N, {l}, 2] and observed [N, {l}] with N = {n} \
                 (the sum of scene_sizes); got {} and {} values",
                history.len(),
                observed.len()
            )));
        }
        let mut filled = Vec::with_capacity(history.len());
        for (i, (&obs, xy)) in observed.iter().zip(history.chunks_exact(2)).enumerate() {
            match obs {
                0 => filled.extend([0.0, 0.0]),
                1 => match crate::batch::position_error(i, l, xy) {
                    None => filled.extend_from_slice(xy),
                    Some(e) => return Err(Error::Input(e)),
                },
                v => {
                    return Err(Error::Input(format!(
                        "observed[{}, {}] = {v}, expected 0 or 1",
                        i / l,
                        i % l
                    )))
                }
            }
        }
        Ok(filled)
    }

    pub fn forward(&self, inputs: &Inputs, mode: &mut Mode) -> candle_core::Result<Outputs> {
        let (history, masks) = (&inputs.history, &inputs.masks);
        let n = history.dim(0)?;
        // Everything up to e_temp is per vehicle. At inference the vehicles are split
        // between two threads: the matrix products of a small batch (one scene: 9
        // vehicles) are too small for gemm to share out itself (issue 7).
        let parallel = !mode.is_train()
            && candle_core::utils::get_num_threads() > 1
            && n >= 2 * MIN_SPLIT_ROWS;
        let e_temp = if parallel {
            let half = n / 2;
            let part = |start: usize, len: usize| {
                self.temporal(
                    &history.narrow(0, start, len)?,
                    &masks.observation.narrow(0, start, len)?,
                    &masks.continuity.narrow(0, start, len)?,
                )
            };
            let (a, b) = rayon::join(|| part(0, half), || part(half, n - half));
            Tensor::cat(&[a?, b?], 0)?
        } else {
            self.temporal(history, &masks.observation, &masks.continuity)?
        };
        let v_tar = self.interaction.forward(&e_temp, &inputs.scenes)?;
        let mut prediction = self.decoder.forward(&v_tar, mode)?;
        if let Some(prior) = &inputs.prior {
            prediction = (prediction + prior)?;
        }
        Ok(Outputs {
            prediction,
            e_temp,
            v_tar,
        })
    }

    /// The temporal feature `e_temp [N, D]` of each vehicle: embedding, the four encoder
    /// passes, CRMF (or the ablations' merge) and `enc_l3`/`enc_l4`.
    fn temporal(
        &self,
        history: &Tensor,
        observation: &Tensor,
        continuity: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let embedded = self
            .enc_l1
            .forward(history)?
            .broadcast_add(&self.positional)?;
        let r_m = self.encoder.forward(&embedded, observation)?;
        let rows = match &self.fusion {
            Some(fusion) => fusion.forward(&r_m, continuity)?,
            None => self.encoder.merge_heads(&r_m)?,
        };
        self.temporal_head.forward(&rows)
    }

    /// Predictions `[B, T, 2]` (row-major) for a batch given as plain arrays.
    ///
    /// Scenes are run in chunks of at most about [`PREDICT_CHUNK_ROWS`] vehicles, so memory stays
    /// bounded whatever the batch size (scenes are independent: the result is the same).
    pub fn predict(
        &self,
        history: &[f32],
        observed: &[u8],
        scene_sizes: &[usize],
    ) -> Result<Vec<f32>> {
        // Check the whole batch first, so that errors name rows of the caller's batch;
        // both paths then read this copy, with 0 at missing steps.
        let mut filled = self.inputs_check(history, observed, scene_sizes)?;
        let (l, t) = (self.config.history_len, self.config.future_len);
        // A heading-aligned model sees each scene turned to its target's heading (which
        // reads observed steps only).
        let headings = self
            .config
            .align_heading
            .then(|| heading::align(&mut filled, observed, scene_sizes, l, None));
        let mut prediction = Vec::with_capacity(scene_sizes.len() * t * 2);
        // Chunks of about equal size (a pass has a fixed cost, so no small last chunk).
        let total: usize = scene_sizes.iter().sum();
        let chunk_rows = total.div_ceil(total.div_ceil(PREDICT_CHUNK_ROWS));
        let (mut first_scene, mut first_row) = (0, 0);
        while first_scene < scene_sizes.len() {
            let (mut end, mut rows) = (first_scene, 0);
            while end < scene_sizes.len() && rows < chunk_rows {
                rows += scene_sizes[end];
                end += 1;
            }
            let range = first_row..first_row + rows;
            let sizes = &scene_sizes[first_scene..end];
            let observed = &observed[range.start * l..range.end * l];
            let history = &filled[range.start * l * 2..range.end * l * 2];
            if let Some(plan) = &self.plan {
                let mut out = plan.forward(history, observed, sizes).prediction;
                if let Some(prior) = self.prior_paths(history, observed, sizes) {
                    out.iter_mut().zip(prior).for_each(|(p, q)| *p += q);
                }
                prediction.extend(out);
            } else {
                let inputs = self.inputs(history, observed, sizes)?;
                let out = Device::Cpu.with_context(|| self.forward(&inputs, &mut Mode::Eval))?;
                prediction.extend(
                    out.prediction
                        .to_dtype(DType::F32)?
                        .flatten_all()?
                        .to_vec1::<f32>()?,
                );
            }
            (first_scene, first_row) = (end, range.end);
        }
        if let Some(headings) = &headings {
            heading::restore(&mut prediction, headings);
        }
        // The last guard: no caller (Python included) gets a NaN back as a prediction.
        if let Some(i) = prediction.iter().position(|v| !v.is_finite()) {
            return Err(Error::Input(format!(
                "the model predicted a non-finite value for scene {} at step {} \
                 (an input or weight out of range)",
                i / (2 * t),
                i % (2 * t) / 2 + 1
            )));
        }
        Ok(prediction)
    }

    /// Predictions for a batch file's scenes; its L (and preset, when recorded) must
    /// match the model's.
    pub fn predict_batch(&self, batch: &Batch) -> Result<Vec<f32>> {
        if batch.history_len != self.config.history_len {
            return Err(Error::Input(format!(
                "the batch has {} history steps, the {} model expects {}",
                batch.history_len, self.config.preset, self.config.history_len
            )));
        }
        self.predict(&batch.history, &batch.observed, &batch.scene_sizes)
    }
}

/// `PE[p, j] = sin(p / 1000^(j/D))` for even j, `cos(p / 1000^((j-1)/D))` for odd j.
/// The released model uses base 1000 (not the usual 10000).
pub fn positional_encoding(
    len: usize,
    hidden: usize,
    device: &Device,
) -> candle_core::Result<Tensor> {
    let mut pe = Vec::with_capacity(len * hidden);
    for p in 0..len {
        for j in 0..hidden {
            let angle = p as f64 / 1000f64.powf((j - j % 2) as f64 / hidden as f64);
            pe.push(if j % 2 == 0 { angle.sin() } else { angle.cos() } as f32);
        }
    }
    Tensor::from_vec(pe, (len, hidden), device)
}
