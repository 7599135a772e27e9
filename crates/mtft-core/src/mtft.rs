//! The model as its users see it: [`Mtft`] checks a batch, puts each scene in the frame
//! the network was trained in (re-centred, heading-aligned, when the config says so), runs
//! one of the two engines on it (twice, on the scene and its mirror image, for a model
//! with mirror averaging) and adds the physics prior when the config has one; a model
//! with a still baseline forecasts a parked target by that baseline instead. A model
//! loaded from an ensemble file ([`crate::weights::load_networks`]) holds further
//! networks, each with its own config, and forecasts the step-by-step mean of all of
//! them: networks trained apart err apart.
//!
//! * [`Engine::Graph`]: the candle reference ([`crate::model::Graph`]), differentiable,
//!   the one training runs ([`Mtft::forward`]).
//! * [`Engine::Fast`]: the same function on plain f32 buffers ([`crate::infer::Plan`]),
//!   without candle's per-op costs, for frozen f32 weights (a loaded model).
//!
//! [`Mtft::predict`] runs the fast engine when the model has one; both engines are
//! checked against the NumPy reference.

use std::path::Path;
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use crate::baselines;
use crate::batch::Batch;
use crate::config::Config;
use crate::error::{Error, Result};
use crate::infer::Plan;
use crate::model::nn::Mode;
use crate::model::{frame, heading, skip};
use crate::model::{Graph, Inputs, Outputs};
use crate::weights::{self, LoadOptions};

/// Vehicles per forward pass in [`Mtft::predict`] (batches are cut into chunks of about
/// equal size, at most this plus one scene): large enough that the fixed cost of a pass
/// (reading `enc_l3`, by far the largest weights) is spread over many vehicles, small
/// enough that a pass's buffers stay near 45 MB. (Callers with large inputs go through
/// [`crate::eval::Predictor::predict`], which hands over pieces of
/// [`crate::eval::PREDICT_CHUNK`] scenes and reports progress between them.)
pub const PREDICT_CHUNK_ROWS: usize = 96;

/// Which engine [`Mtft::predict`] runs.
#[derive(Clone, Debug)]
pub enum Engine {
    /// The candle graph: weights being trained (a copy would not follow training's
    /// in-place updates), or f64 for gradient checks.
    Graph,
    /// The fast engine's copy of frozen f32 weights.
    Fast(Arc<Plan>),
}

#[derive(Clone, Debug)]
pub struct Mtft {
    config: Config,
    graph: Graph,
    engine: Engine,
    /// An ensemble file's networks after the first (none for a model file).
    members: Vec<Mtft>,
}

impl Mtft {
    /// Builds the model from a VarBuilder whose names are the checkpoint keys; frozen f32
    /// weights also get the fast engine.
    pub fn new(vb: VarBuilder, config: &Config) -> Result<Self> {
        let graph = Graph::new(vb.clone(), config)?;
        let engine = if graph.dtype() == DType::F32 && graph.is_frozen() {
            Engine::Fast(Arc::new(Plan::new(&vb, config)?))
        } else {
            Engine::Graph
        };
        Ok(Mtft {
            config: config.clone(),
            graph,
            engine,
            members: Vec::new(),
        })
    }

    /// Loads a safetensors file or a PyTorch `.pth` checkpoint (strict: every tensor
    /// present with its shape, nothing unexpected but `enc_l5`); an ensemble file gives
    /// a model with all its networks.
    pub fn load(path: impl AsRef<Path>, options: &LoadOptions) -> Result<Self> {
        let mut networks = weights::load_networks(path.as_ref(), options)?
            .into_iter()
            .map(|(config, tensors)| {
                let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
                Mtft::new(vb, &config)
            })
            .collect::<Result<Vec<_>>>()?;
        let mut model = networks.remove(0);
        model.members = networks;
        Ok(model)
    }

    /// The first network's config (an ensemble's other networks share its preset, L
    /// and T: [`Mtft::members`]).
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// An ensemble file's networks after the first, whose forecasts [`Mtft::predict`]
    /// averages with the first's (empty for a model file).
    pub fn members(&self) -> &[Mtft] {
        &self.members
    }

    /// The same model with one forward pass per forecast: its first network alone, with
    /// mirror averaging ([`Config::mirror_average`]) off; the fastest forecast a file
    /// gives. The weights are shared.
    pub fn single_pass(&self) -> Mtft {
        let mut model = self.clone();
        model.config.mirror_average = false;
        model.members.clear();
        model
    }

    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// The fast engine [`Mtft::predict`] runs on, when the model is frozen f32.
    pub fn plan(&self) -> Option<&Plan> {
        match &self.engine {
            Engine::Fast(plan) => Some(plan),
            Engine::Graph => None,
        }
    }

    /// Checks a batch's arrays and turns them into the graph's [`Inputs`].
    pub fn inputs(
        &self,
        history: &[f32],
        observed: &[u8],
        scene_sizes: &[usize],
    ) -> Result<Inputs> {
        let filled = self.inputs_check(history, observed, scene_sizes)?;
        let prior = self.prior_paths(&filled, observed, scene_sizes);
        self.graph.inputs(filled, observed, scene_sizes, prior)
    }

    /// The candle graph's forward pass ([`Graph::forward`]).
    pub fn forward(&self, inputs: &Inputs, mode: &mut Mode) -> candle_core::Result<Outputs> {
        self.graph.forward(inputs, mode)
    }

    /// The forward pass from given temporal features ([`Graph::forward_from`]).
    pub fn forward_from(
        &self,
        e_temp: Tensor,
        inputs: &Inputs,
        mode: &mut Mode,
    ) -> candle_core::Result<Outputs> {
        self.graph.forward_from(e_temp, inputs, mode)
    }

    /// The scale mask `[H, L, L]` (1 = blocked).
    pub fn scale_mask(&self) -> &[u8] {
        self.graph.scale_mask()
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
        let mut filled = crate::error::reserve(history.len(), "the history's copy")?;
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

    /// Predictions `[B, T, 2]` (row-major) for a batch given as plain arrays.
    ///
    /// Around the network the config's frame options apply, in this order: re-centring
    /// on each target's last observed position ([`Config::recentre`]), heading alignment
    /// ([`Config::align_heading`]), and the mean over the scene and its mirror image
    /// ([`Config::mirror_average`]); see [`crate::model::frame`]. With
    /// [`Config::still_baseline`] a still target's forecast is that baseline's, and the
    /// network runs on the other scenes only.
    ///
    /// Scenes are run in chunks of at most about [`PREDICT_CHUNK_ROWS`] vehicles, so memory stays
    /// bounded whatever the batch size (scenes are independent: the result is the same).
    ///
    /// An ensemble's forecast is the step-by-step mean of its networks', each with its
    /// own options.
    pub fn predict(
        &self,
        history: &[f32],
        observed: &[u8],
        scene_sizes: &[usize],
    ) -> Result<Vec<f32>> {
        let mut prediction = self.predict_alone(history, observed, scene_sizes)?;
        if self.members.is_empty() {
            return Ok(prediction);
        }
        for member in &self.members {
            let other = member.predict_alone(history, observed, scene_sizes)?;
            prediction.iter_mut().zip(other).for_each(|(p, q)| *p += q);
        }
        let n = (1 + self.members.len()) as f32;
        prediction.iter_mut().for_each(|p| *p /= n);
        Ok(prediction)
    }

    /// [`Mtft::predict`] of this network alone.
    fn predict_alone(
        &self,
        history: &[f32],
        observed: &[u8],
        scene_sizes: &[usize],
    ) -> Result<Vec<f32>> {
        // Check the whole batch first, so that errors name rows of the caller's batch;
        // both paths then read this copy, with 0 at missing steps.
        let filled = self.inputs_check(history, observed, scene_sizes)?;
        let (l, t) = (self.config.history_len, self.config.future_len);
        // Still targets' baseline paths, in the caller's frame (before any frame change).
        let still = match self.config.still_baseline {
            Some(kind) => frame::still_forecasts(
                kind.build().as_ref(),
                &filled,
                observed,
                scene_sizes,
                l,
                self.config.preset.rate_hz(),
                t,
            ),
            None => vec![None; scene_sizes.len()],
        };
        let prediction = if still.iter().all(Option::is_none) {
            self.network_forecast(filled, observed, scene_sizes)?
        } else {
            // The network sees only the other scenes: on a real log about half of the
            // targets stand still, and their network forecast would be thrown away.
            let moving =
                frame::keep_scenes(&filled, observed, scene_sizes, l, |b| still[b].is_none());
            let moved = if moving.scene_sizes.is_empty() {
                Vec::new()
            } else {
                self.network_forecast(moving.history, &moving.observed, &moving.scene_sizes)?
            };
            frame::merge_forecasts(still, &moved, t)
        };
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

    /// The network's forecast with the frame options around it, on checked inputs (0 at
    /// missing steps) in the caller's frame.
    fn network_forecast(
        &self,
        mut filled: Vec<f32>,
        observed: &[u8],
        scene_sizes: &[usize],
    ) -> Result<Vec<f32>> {
        let l = self.config.history_len;
        let offsets = self
            .config
            .recentre
            .then(|| frame::recentre(&mut filled, observed, scene_sizes, l));
        // A heading-aligned model sees each scene turned to its target's heading (which
        // reads observed steps only).
        let headings = self
            .config
            .align_heading
            .then(|| heading::align(&mut filled, observed, scene_sizes, l, None));
        let mut prediction = self.network_pass(&filled, observed, scene_sizes)?;
        if self.config.mirror_average {
            frame::mirror(&mut filled);
            let mut mirrored = self.network_pass(&filled, observed, scene_sizes)?;
            frame::mirror(&mut mirrored);
            prediction
                .iter_mut()
                .zip(mirrored)
                .for_each(|(p, q)| *p = 0.5 * (*p + q));
        }
        if let Some(headings) = &headings {
            heading::restore(&mut prediction, headings);
        }
        if let Some(offsets) = &offsets {
            frame::restore_offsets(&mut prediction, offsets);
        }
        Ok(prediction)
    }

    /// The network and its prior on checked inputs (0 at missing steps) in the frame
    /// the network sees: predictions `[B, T, 2]` in that frame.
    fn network_pass(
        &self,
        filled: &[f32],
        observed: &[u8],
        scene_sizes: &[usize],
    ) -> Result<Vec<f32>> {
        let (l, t) = (self.config.history_len, self.config.future_len);
        let mut prediction =
            crate::error::reserve(scene_sizes.len().saturating_mul(t * 2), "the predictions")?;
        // Chunks of about equal size (a pass has a fixed cost, so no small last chunk).
        let total: usize = scene_sizes.iter().sum();
        let chunk_rows = total.div_ceil(total.div_ceil(PREDICT_CHUNK_ROWS));
        let mut chunks = Vec::new(); // (scenes, rows)
        let (mut first_scene, mut first_row) = (0, 0);
        while first_scene < scene_sizes.len() {
            let (mut end, mut rows) = (first_scene, 0);
            while end < scene_sizes.len() && rows < chunk_rows {
                rows += scene_sizes[end];
                end += 1;
            }
            chunks.push((first_scene..end, first_row..first_row + rows));
            (first_scene, first_row) = (end, first_row + rows);
        }
        let inputs = |rows: &std::ops::Range<usize>| {
            (
                &filled[rows.start * l * 2..rows.end * l * 2],
                &observed[rows.start * l..rows.end * l],
            )
        };
        if let Engine::Fast(plan) = &self.engine {
            // The chunks run side by side, one per thread (each pass still splits its own
            // work, which an idle thread takes over): inside a chunk the threads meet at
            // every layer, and its scalar parts (the prior, the interaction, the decoder)
            // would leave the other thread waiting. The result is the same either way.
            let parts: Vec<Vec<f32>> = chunks
                .par_iter()
                .map(|(scenes, rows)| {
                    let sizes = &scene_sizes[scenes.clone()];
                    let (history, observed) = inputs(rows);
                    let prior = self.prior_paths(history, observed, sizes);
                    let skip = self
                        .config
                        .history_skip
                        .then(|| skip::features(history, observed, sizes, l, prior.as_deref()));
                    let mut out = plan
                        .forward(history, observed, sizes, skip.as_deref())
                        .prediction;
                    if let Some(prior) = prior {
                        out.iter_mut().zip(prior).for_each(|(p, q)| *p += q);
                    }
                    out
                })
                .collect();
            parts.into_iter().for_each(|part| prediction.extend(part));
        } else {
            for (scenes, rows) in &chunks {
                let (history, observed) = inputs(rows);
                let inputs = self.inputs(history, observed, &scene_sizes[scenes.clone()])?;
                let out = Device::Cpu.with_context(|| self.forward(&inputs, &mut Mode::Eval))?;
                prediction.extend(
                    out.prediction
                        .to_dtype(DType::F32)?
                        .flatten_all()?
                        .to_vec1::<f32>()?,
                );
            }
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
