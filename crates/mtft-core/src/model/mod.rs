//! The candle reference of the MTFT network (the released class `FMSTF`; see
//! `docs/model.md`): a differentiable graph, the one training runs.
//!
//! ```text
//! history -> enc_l1 + PE -> TemporalEncoder (4 passes, observation mask) -> R_m
//!   -> CRMF (continuity weights, MultiScaleFus) -> [F; R_c] -> enc_l3, enc_l4 -> e_temp
//!   -> Interaction (GlobalSocial, head 0, per scene) -> v_tar -> Decoder -> [B, T, 2]
//! ```
//! The ablations M-TF and V-TF replace CRMF by `enc_l2` on the last pass (see
//! [`Variant`]). With a physics prior ([`Config::prior`], ours) the decoder's output is
//! the residual to a baseline's path of the target. [`crate::Mtft`] wraps this graph with
//! the input checks and, for frozen weights, the fast engine ([`crate::infer`]).

pub mod attention;
pub mod crmf;
pub mod decoder;
pub mod encoder;
pub mod frame;
pub mod fused;
pub mod heading;
pub mod interaction;
pub mod masks;
pub mod nn;
pub mod skip;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;

use crate::config::{Config, Variant};
use crate::error::Result;
use crmf::{MultiScaleFusion, TemporalHead};
use decoder::Decoder;
use encoder::TemporalEncoder;
use interaction::{Interaction, SceneIndex};
use masks::{scale_mask, BatchMasks};
use nn::{Linear, Mode};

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
    /// The history skip's inputs `[B, F]` when the config has it ([`skip::features`]).
    pub skip: Option<Tensor>,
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

/// The network's layers as candle modules.
#[derive(Clone, Debug)]
pub struct Graph {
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
    skip: Option<skip::HistorySkip>,
}

impl Graph {
    /// Builds the layers from a VarBuilder whose names are the checkpoint keys.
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
        let positional = Tensor::from_vec(positional_encoding(l, d), (l, d), &device)?;
        Ok(Graph {
            enc_l1: Linear::new(vb.pp("enc_l1"), 2, d)?,
            positional: positional.to_dtype(dtype)?,
            scale_mask: scale_mask(h, l, config.variant.has_scale_masks()),
            encoder: TemporalEncoder::new(vb.clone(), d, h)?,
            fusion: match config.variant {
                Variant::Mtft => Some(MultiScaleFusion::new(vb.pp("MultiScaleFus"), d)?),
                Variant::MTf | Variant::VTf => None,
            },
            temporal_head: TemporalHead::new(vb.clone(), config.temporal_rows(), d)?,
            interaction: Interaction::new(vb.clone(), d, h)?,
            skip: match config.history_skip {
                true => Some(skip::HistorySkip::new(vb.clone(), config.skip_inputs(), d)?),
                false => None,
            },
            decoder: Decoder::new(vb, d, t, config.dropout)?,
            config: config.clone(),
            device,
            dtype,
        })
    }

    /// Whether the weights are constants (loaded), not variables being trained.
    pub fn is_frozen(&self) -> bool {
        // Both ends: training with a frozen encoder still trains the decoder.
        self.enc_l1.is_frozen() && self.decoder.is_frozen()
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The scale mask `[H, L, L]` (1 = blocked) of this config.
    pub fn scale_mask(&self) -> &[u8] {
        &self.scale_mask
    }

    /// [`Inputs`] from checked arrays: `filled` is the history `[N, L, 2]` with 0 at
    /// missing steps, `prior` the prior's paths `[B, T, 2]` when the config has one.
    pub fn inputs(
        &self,
        filled: Vec<f32>,
        observed: &[u8],
        scene_sizes: &[usize],
        prior: Option<Vec<f32>>,
    ) -> Result<Inputs> {
        let (l, h) = (self.config.history_len, self.config.heads);
        let n = filled.len() / (2 * l);
        let mut masks = BatchMasks::new(&self.scale_mask, observed, h, l, &self.device)?;
        masks.continuity = masks.continuity.to_dtype(self.dtype)?;
        let skip = match self.config.history_skip {
            true => {
                let f = skip::features(&filled, observed, scene_sizes, l, prior.as_deref());
                let shape = (scene_sizes.len(), self.config.skip_inputs());
                Some(Tensor::from_vec(f, shape, &self.device)?.to_dtype(self.dtype)?)
            }
            false => None,
        };
        let prior = match prior {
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
            skip,
        })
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
        self.forward_from(e_temp, inputs, mode)
    }

    /// The forward pass after the temporal encoder, from each vehicle's `e_temp [N, D]`
    /// however it was computed (training computes it on [`crate::backprop`]'s path).
    pub fn forward_from(
        &self,
        e_temp: Tensor,
        inputs: &Inputs,
        mode: &mut Mode,
    ) -> candle_core::Result<Outputs> {
        let mut v_tar = self.interaction.forward(&e_temp, &inputs.scenes)?;
        if let (Some(layer), Some(features)) = (&self.skip, &inputs.skip) {
            v_tar = layer.forward(&v_tar, features)?;
        }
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
}

/// `PE[p, j] = sin(p / 1000^(j/D))` for even j, `cos(p / 1000^((j-1)/D))` for odd j,
/// `[len, hidden]` row-major. The released model uses base 1000 (not the usual 10000).
pub fn positional_encoding(len: usize, hidden: usize) -> Vec<f32> {
    let mut pe = Vec::with_capacity(len * hidden);
    for p in 0..len {
        for j in 0..hidden {
            let angle = p as f64 / 1000f64.powf((j - j % 2) as f64 / hidden as f64);
            pe.push(if j % 2 == 0 { angle.sin() } else { angle.cos() } as f32);
        }
    }
    pe
}
