//! Training (the release's recipe, `docs/model.md`): Adam without weight decay,
//! the learning rate halved every 25 epochs, batches of 256 scenes, random hiding of
//! target steps, MSE for the highway presets and, for the urban ones, the mean absolute
//! error plus the same at the last step with every scene rotated by a random angle.
//! Two choices about the hiding are ours ([`TrainOptions::hide_pattern`],
//! [`TrainOptions::origin`]); [`TrainOptions::released`] keeps the release's.
//!
//! Everything random (initial weights, shuffling, hiding, rotation, dropout) comes from
//! one seed through SplitMix64 streams, so a run is reproducible. The trainer's state
//! (weights, Adam moments, epoch, generator) can be saved and resumed.
//!
//! A step's gradients come from two halves ([`Trainer::gradients`]): the temporal encoder,
//! nearly all of the arithmetic, on [`crate::backprop`]'s buffers with its own backward
//! pass, and the rest (interaction, decoder, loss) as the candle graph of [`crate::model`].

use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{CpuStorage, DType, Device, InplaceOp1, Layout, Tensor, Var};
use candle_nn::VarBuilder;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::backprop;
use crate::batch::{write_tensors, Batch};
use crate::config::Config;
use crate::data::masking::{self, HidePattern};
use crate::data::origin::Origin;
use crate::error::{Error, Result};
use crate::model::heading;
use crate::model::nn::Mode;
use crate::rng::SplitMix64;
use crate::weights::{self, Storage};
use crate::{Inputs, Mtft};

/// The loss of each preset (the presets' table in `docs/model.md`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Loss {
    /// Mean squared error over all steps and both coordinates (highway presets).
    Mse,
    /// Mean absolute error over all steps and coordinates plus the same at the last
    /// step only (urban presets).
    L1Final,
    /// Mean Euclidean distance over the steps: the ADE itself, the metric the forecasts
    /// are judged by (L1 per coordinate pulls towards the median of each axis instead).
    Displacement,
}

/// Has candle run its element-wise ops on the thread that calls them, unless
/// `CANDLE_NUM_THREADS` says otherwise; for programs that train, called at the start of
/// `main` (it sets that variable, which candle reads once, at its first such op).
///
/// Candle hands every op of 64 K values or more to a pool of its own threads. A training
/// step's candle half is small tensors, but its backward pass adds up the gradient of each
/// LSTM weight (64 K values) once per decoder step, and each add then waits for a pool
/// thread to wake, which takes longer than the add. Matrix products keep their threads.
pub fn candle_ops_on_calling_thread() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

/// Training settings; [`TrainOptions::released`] is the recipe of the release.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainOptions {
    pub epochs: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    /// The learning rate is halved every this many epochs.
    pub halve_every: usize,
    pub loss: Loss,
    /// Rotate each training scene by a random angle about its origin.
    pub rotate: bool,
    /// Mirror each training scene with probability 1/2 ([`mirror_scenes`], after the
    /// rotation or the heading alignment; not in the release).
    #[serde(default)]
    pub mirror: bool,
    /// Random hiding of target steps: k uniform in `int(L*lo) .. int(L*hi) - 1`.
    pub hide_lo: f64,
    pub hide_hi: f64,
    /// Where the hidden steps are (the release: uniform).
    #[serde(default)]
    pub hide_pattern: HidePattern,
    /// Share of training scenes whose target is left as observed, not hidden (0: every
    /// scene drawn from the hiding rule, as in the release; not in the release). The
    /// validation pass keeps the rule alone, so its numbers compare across runs.
    #[serde(default)]
    pub observed_share: f64,
    /// The frame of a scene after hiding (the release: current, the true position at the
    /// prediction time even when hidden; `last-observed` re-centres, as a real gap is).
    #[serde(default)]
    pub origin: Origin,
    pub seed: u64,
    /// Scenes per epoch (default, and at most: all). Smaller epochs on a large set mean
    /// more frequent validation and checkpoints; the scenes are still drawn from one
    /// shuffled pass over the data, reshuffled when it is used up.
    #[serde(default)]
    pub epoch_scenes: Option<usize>,
    /// Added to the forget-gate rows of `dec_LT.bias_ih` at initialisation (0: PyTorch's
    /// initialisation, as in the release).
    #[serde(default)]
    pub forget_bias: f64,
    /// `enc_l1.weight` is initialised at this multiple of PyTorch's scale (1: as in the
    /// release). Positions run to tens of metres; at full scale `enc_l1(x)` swamps the
    /// positional encoding and bias, and the first layer norm keeps little but the
    /// direction of each position, so a model starts blind to speed.
    #[serde(default = "one")]
    pub embed_init_scale: f64,
    /// Scale the learning rate of each weight matrix with more than D inputs by
    /// D / inputs (not in the release). Adam moves every weight by about the learning
    /// rate, so a layer's output moves in proportion to its inputs: `enc_l3` has (L + H) * D
    /// of them, and at 1e-3 its output (a constant part swamping the rest) grows by
    /// metres per step while the 128-input layers barely move.
    #[serde(default)]
    pub lr_fan_in: bool,
    /// Start the last decoder layer (`dec_l3.weight`) at zero (not in the release). At
    /// PyTorch's initialisation the prediction varies across scenes at random, which
    /// only adds to the loss; the first thing training learns is then to make `v_tar` the
    /// same for every scene, and it never unlearns it. From zero, the readout grows along
    /// the features that do predict the future.
    #[serde(default)]
    pub zero_init_output: bool,
    /// Train the decoder only (`dec_*`: the LSTM and its MLP); every other weight stays
    /// as given (not in the release). With weights from an earlier run, a step then
    /// costs the encoder's forward pass but not its backward, about a third of a full
    /// step, so a new readout (for example the residual to a physics prior) gets more
    /// steps in the same time.
    #[serde(default)]
    pub freeze_encoder: bool,
    /// The learning rate of the readout (`dec_l3`) is this multiple of the others' (1: as
    /// in the release). Adam moves each weight by about the learning rate per step, and
    /// the readout's inputs are of order 0.1, so from zero it takes on the order of a
    /// thousand steps at 1e-3 before its output reaches the metres of a residual.
    #[serde(default = "one")]
    pub readout_lr_scale: f64,
    /// A run from given weights starts with the decoder's drawn afresh
    /// ([`Trainer::redraw_decoder`]; not in the release): the given features under a
    /// decoder that has not learnt to read them one way. Recorded; a resumed run keeps
    /// its own weights.
    #[serde(default)]
    pub fresh_decoder: bool,
}

fn one() -> f64 {
    1.0
}

/// Scenes [`Trainer::set_skip_statistics`] reads (the first of the data).
const SKIP_STATISTICS_SCENES: usize = 8192;

/// The smallest standard deviation of a skip input: 1 cm, or a mask value seen 1 in 10,000
/// times.
const SKIP_STD_FLOOR: f32 = 0.01;

/// The decoder's weights: those [`TrainOptions::freeze_encoder`] trains.
pub fn is_decoder(name: &str) -> bool {
    name.starts_with("dec_")
}

impl TrainOptions {
    pub fn released(config: &Config) -> Self {
        let urban = !config.preset.is_highway();
        TrainOptions {
            epochs: 200,
            batch_size: 256,
            learning_rate: 6e-5,
            halve_every: 25,
            loss: if urban { Loss::L1Final } else { Loss::Mse },
            rotate: urban,
            mirror: false,
            hide_lo: 0.0,
            hide_hi: 0.9,
            hide_pattern: HidePattern::Uniform,
            observed_share: 0.0,
            origin: Origin::Current,
            seed: 0,
            epoch_scenes: None,
            forget_bias: 0.0,
            embed_init_scale: 1.0,
            lr_fan_in: false,
            zero_init_output: false,
            freeze_encoder: false,
            fresh_decoder: false,
            readout_lr_scale: 1.0,
        }
    }

    pub fn validate(&self) -> Result<()> {
        if self.batch_size == 0 || self.halve_every == 0 || self.epoch_scenes == Some(0) {
            return Err(Error::Config(
                "batch size and --halve-every must be positive".into(),
            ));
        }
        if !(self.readout_lr_scale > 0.0 && self.readout_lr_scale.is_finite()) {
            return Err(Error::Config(format!(
                "--readout-lr-scale {} must be positive",
                self.readout_lr_scale
            )));
        }
        if !(self.embed_init_scale > 0.0 && self.embed_init_scale.is_finite())
            || !self.forget_bias.is_finite()
        {
            return Err(Error::Config(format!(
                "--embed-init-scale {} must be positive and --forget-bias {} finite",
                self.embed_init_scale, self.forget_bias
            )));
        }
        if !(self.learning_rate > 0.0 && self.learning_rate.is_finite()) {
            return Err(Error::Config(format!(
                "learning rate {} must be positive",
                self.learning_rate
            )));
        }
        if !(0.0..=1.0).contains(&self.observed_share) {
            return Err(Error::Config(format!(
                "--observed-share {} must be within 0..=1",
                self.observed_share
            )));
        }
        if !(0.0 <= self.hide_lo && self.hide_lo <= self.hide_hi && self.hide_hi <= 1.0) {
            return Err(Error::Config(format!(
                "hiding interval ({}, {}) must satisfy 0 <= lo <= hi <= 1",
                self.hide_lo, self.hide_hi
            )));
        }
        Ok(())
    }

    /// The multiple of the learning rate a weight of shape `dims` takes
    /// ([`TrainOptions::lr_fan_in`], [`TrainOptions::readout_lr_scale`]).
    pub fn lr_scale(&self, hidden: usize, name: &str, dims: &[usize]) -> f64 {
        let fan_in = match dims {
            &[_, inputs] if self.lr_fan_in && inputs > hidden => hidden as f64 / inputs as f64,
            _ => 1.0,
        };
        let readout = if name.starts_with("dec_l3.") {
            self.readout_lr_scale
        } else {
            1.0
        };
        fan_in * readout
    }

    /// Learning rate of a (0-based) epoch.
    pub fn learning_rate_at(&self, epoch: usize) -> f64 {
        self.learning_rate * 0.5f64.powi((epoch / self.halve_every) as i32)
    }
}

/// One line of the training record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    pub learning_rate: f64,
    pub train_loss: f64,
    pub val_loss: f64,
    pub val_ade: f64,
    pub val_fde: f64,
    pub seconds: f64,
}

/// Validation numbers of one pass over a batch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Evaluation {
    pub loss: f64,
    pub ade: f64,
    pub fde: f64,
}

/// Adam as torch.optim.Adam (betas 0.9, 0.999, eps 1e-8, no weight decay), on plain
/// buffers: one pass over each weight, its gradient and its moments (as candle ops, the
/// update was a dozen passes, each allocating a new tensor the size of `enc_l3`).
#[derive(Debug)]
struct Adam {
    m: HashMap<String, Vec<f32>>,
    v: HashMap<String, Vec<f32>>,
    step: u64,
}

impl Adam {
    const B1: f64 = 0.9;
    const B2: f64 = 0.999;
    const EPS: f64 = 1e-8;

    fn new(vars: &BTreeMap<String, Var>) -> Self {
        let zeros = || -> HashMap<String, Vec<f32>> {
            vars.iter()
                .map(|(k, v)| (k.clone(), vec![0.0; v.elem_count()]))
                .collect()
        };
        Adam {
            m: zeros(),
            v: zeros(),
            step: 0,
        }
    }

    /// One step with the gradient `grads[name]` of each weight (a weight without one,
    /// as the unused `enc_l5`, stays as it is), each at the learning rate times
    /// `scale(name, dims)` ([`TrainOptions::lr_scale`]).
    fn update(
        &mut self,
        vars: &BTreeMap<String, Var>,
        grads: &HashMap<String, Vec<f32>>,
        lr: f64,
        scale: &dyn Fn(&str, &[usize]) -> f64,
    ) -> Result<()> {
        self.step += 1;
        // torch's order of operations: m and v updated in place, then
        // w -= (lr / c1) m / (sqrt(v) / sqrt(c2) + eps).
        let c1 = 1.0 - Self::B1.powi(self.step as i32);
        let c2_sqrt = (1.0 - Self::B2.powi(self.step as i32)).sqrt();
        for (name, var) in vars {
            let Some(g) = grads.get(name) else {
                continue;
            };
            if g.len() != var.elem_count() {
                return Err(Error::Input(format!(
                    "gradient of {name}: {} values for {:?}",
                    g.len(),
                    var.dims()
                )));
            }
            let m = self.m.get_mut(name).expect("moments of every weight");
            let v = self.v.get_mut(name).expect("moments of every weight");
            let op = AdamStep {
                grad: g,
                moments: RefCell::new((m, v)),
                step_size: (lr * scale(name, var.dims()) / c1) as f32,
                c2_sqrt: c2_sqrt as f32,
            };
            var.as_tensor().inplace_op1(&op)?;
        }
        Ok(())
    }
}

/// Adam's update of one weight, applied to the weight's storage in place (no copy out
/// and back), with its moments.
struct AdamStep<'a> {
    grad: &'a [f32],
    moments: RefCell<(&'a mut Vec<f32>, &'a mut Vec<f32>)>,
    step_size: f32,
    c2_sqrt: f32,
}

impl InplaceOp1 for AdamStep<'_> {
    fn name(&self) -> &'static str {
        "adam-step"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let (CpuStorage::F32(weights), Some((start, end))) = (storage, layout.contiguous_offsets())
        else {
            candle_core::bail!("Adam updates contiguous f32 weights only");
        };
        let w = &mut weights[start..end];
        let (m, v) = &mut *self.moments.borrow_mut();
        if w.len() != self.grad.len() || m.len() != w.len() || v.len() != w.len() {
            candle_core::bail!("Adam: {} weights, {} gradients", w.len(), self.grad.len());
        }
        let (b1, b2, eps) = (Adam::B1 as f32, Adam::B2 as f32, Adam::EPS as f32);
        let (step_size, c2_sqrt) = (self.step_size, self.c2_sqrt);
        // Element by element, so pieces on different threads give the same bits.
        const PIECE: usize = 1 << 14;
        w.par_chunks_mut(PIECE)
            .zip(m.par_chunks_mut(PIECE))
            .zip(v.par_chunks_mut(PIECE))
            .zip(self.grad.par_chunks(PIECE))
            .for_each(|(((w, m), v), g)| {
                for (((w, m), v), g) in w.iter_mut().zip(m).zip(v).zip(g) {
                    *m += (1.0 - b1) * (g - *m);
                    *v = *v * b2 + (1.0 - b2) * g * g;
                    *w -= step_size * *m / (v.sqrt() / c2_sqrt + eps);
                }
            });
        Ok(())
    }
}

/// A model being trained, with its optimiser and generator.
#[derive(Debug)]
pub struct Trainer {
    pub config: Config,
    pub options: TrainOptions,
    vars: BTreeMap<String, Var>,
    model: Mtft,
    adam: Adam,
    rng: SplitMix64,
    /// The current pass over the training scenes and how far it has got.
    order: Vec<usize>,
    cursor: usize,
    /// Epochs completed.
    pub epoch: usize,
    pub history: Vec<EpochRecord>,
    /// Best validation loss so far (None before the first validation).
    pub best_val_loss: Option<f64>,
    /// The encoder's buffers, kept from step to step.
    tape: backprop::Tape,
}

impl Trainer {
    /// A fresh model initialised from `options.seed`.
    pub fn new(config: &Config, options: TrainOptions) -> Result<Self> {
        let init = Trainer::initial_weights(config, &options)?;
        Trainer::from_tensors(config, options, init)
    }

    /// The decoder's weights of `tensors` (`dec_*`, but not the history skip's
    /// statistics, which are the data's) replaced by those a new model gets under
    /// `options` ([`Trainer::new`]: the seed, the forget bias, the readout from zero).
    pub fn redraw_decoder(
        config: &Config,
        options: &TrainOptions,
        tensors: &mut HashMap<String, Tensor>,
    ) -> Result<()> {
        let fresh = Trainer::initial_weights(config, options)?;
        tensors.extend(
            fresh
                .into_iter()
                .filter(|(k, _)| is_decoder(k) && !k.starts_with("dec_skip.input_")),
        );
        Ok(())
    }

    /// PyTorch's initialisation from `options.seed`, then the initialisation options.
    fn initial_weights(config: &Config, options: &TrainOptions) -> Result<HashMap<String, Tensor>> {
        let mut init = weights::init(config, options.seed)?;
        if options.forget_bias != 0.0 {
            let d = config.hidden;
            let bias = &init["dec_LT.bias_ih"];
            let shift = Tensor::cat(
                &[
                    Tensor::zeros(d, DType::F32, &Device::Cpu)?,
                    Tensor::full(options.forget_bias as f32, d, &Device::Cpu)?,
                    Tensor::zeros(2 * d, DType::F32, &Device::Cpu)?,
                ],
                0,
            )?;
            let shifted = (bias + shift)?;
            init.insert("dec_LT.bias_ih".into(), shifted);
        }
        if options.embed_init_scale != 1.0 {
            let scaled = (&init["enc_l1.weight"] * options.embed_init_scale)?;
            init.insert("enc_l1.weight".into(), scaled);
        }
        if options.zero_init_output {
            let zeros = init["dec_l3.weight"].zeros_like()?;
            init.insert("dec_l3.weight".into(), zeros);
        }
        Ok(init)
    }

    /// Starts from given weights (fine-tuning, or a resumed run).
    pub fn from_tensors(
        config: &Config,
        options: TrainOptions,
        tensors: HashMap<String, Tensor>,
    ) -> Result<Self> {
        options.validate()?;
        config.validate()?;
        let vars: BTreeMap<String, Var> = tensors
            .into_iter()
            .map(|(k, t)| Ok((k, Var::from_tensor(&t.to_dtype(DType::F32)?)?)))
            .collect::<Result<_>>()?;
        // A frozen weight enters the graph detached: no gradient is kept for it, and the
        // backward pass stops at the decoder.
        let as_tensors = vars
            .iter()
            .map(|(k, v)| {
                let t = v.as_tensor();
                let frozen = options.freeze_encoder && !is_decoder(k);
                (k.clone(), if frozen { t.detach() } else { t.clone() })
            })
            .collect();
        let model = Mtft::new(
            VarBuilder::from_tensors(as_tensors, DType::F32, &Device::Cpu),
            config,
        )?;
        Ok(Trainer {
            config: config.clone(),
            adam: Adam::new(&vars),
            rng: SplitMix64::named(options.seed, "training"),
            options,
            vars,
            model,
            order: Vec::new(),
            cursor: 0,
            epoch: 0,
            history: Vec::new(),
            best_val_loss: None,
            tape: backprop::Tape::default(),
        })
    }

    /// Sets the history skip's fixed statistics (`dec_skip.input_mean`, `input_std`;
    /// [`Config::history_skip`]) from `data` as training sees it: the scenes hidden with
    /// the training's rule (from their own seed), re-centred and aligned. Without the
    /// skip, nothing to do.
    pub fn set_skip_statistics(&mut self, data: &Batch) -> Result<()> {
        if !self.config.history_skip {
            return Ok(());
        }
        self.check_data(data, "training")?;
        let mut rng = SplitMix64::named(self.options.seed, "skip statistics");
        let ranges = data.scene_ranges();
        let scenes: Vec<usize> = (0..data.num_scenes().min(SKIP_STATISTICS_SCENES)).collect();
        let share = self.options.observed_share;
        let (_, inputs) = self.as_seen(data, &ranges, &scenes, share, &mut rng)?;
        let features = inputs
            .skip
            .expect("a model with the history skip has its inputs")
            .flatten_all()?
            .to_vec1::<f32>()?;
        let f = self.config.skip_inputs();
        let (mean, std) = crate::model::skip::statistics(&features, f, SKIP_STD_FLOOR);
        for (name, values) in [("dec_skip.input_mean", mean), ("dec_skip.input_std", std)] {
            self.vars[name].set(&Tensor::from_vec(values, f, &Device::Cpu)?)?;
        }
        Ok(())
    }

    /// The `chosen` scenes of `data` as training sees them, without rotation: hidden by
    /// the training's rule (drawing from `rng`; `observed_share` of them left as
    /// observed), re-centred, aligned; and the model's inputs for them.
    fn as_seen(
        &self,
        data: &Batch,
        ranges: &[std::ops::Range<usize>],
        chosen: &[usize],
        observed_share: f64,
        rng: &mut SplitMix64,
    ) -> Result<(Batch, Inputs)> {
        let mut sub = gather(data, ranges, chosen);
        hide_target_steps(&mut sub, &self.options, observed_share, rng)?;
        if self.config.align_heading {
            align_scenes(&mut sub);
        }
        let inputs = self
            .model
            .inputs(&sub.history, &sub.observed, &sub.scene_sizes)?;
        Ok((sub, inputs))
    }

    pub fn model(&self) -> &Mtft {
        &self.model
    }

    /// One epoch over `train` in shuffled batches; `progress(done, total, loss)` after
    /// each batch. Returns the mean training loss.
    pub fn train_epoch(
        &mut self,
        train: &Batch,
        progress: &mut dyn FnMut(usize, usize, f64),
    ) -> Result<f64> {
        self.check_data(train, "training")?;
        let lr = self.options.learning_rate_at(self.epoch);
        let order = self.next_scenes(train.num_scenes());
        let ranges = train.scene_ranges();
        let (mut sum, mut count) = (0.0, 0);
        for chunk in order.chunks(self.options.batch_size) {
            let mut sub = gather(train, &ranges, chunk);
            let share = self.options.observed_share;
            hide_target_steps(&mut sub, &self.options, share, &mut self.rng)?;
            if self.config.align_heading {
                align_scenes(&mut sub);
            } else if self.options.rotate {
                rotate_scenes(&mut sub, &mut self.rng);
            }
            if self.options.mirror {
                mirror_scenes(&mut sub, &mut self.rng);
            }
            let value = self.step(&sub, lr)?;
            sum += value * chunk.len() as f64;
            count += chunk.len();
            progress(count, order.len(), sum / count as f64);
        }
        self.epoch += 1;
        Ok(sum / count.max(1) as f64)
    }

    /// One optimiser step on a batch as given (already hidden, rotated or aligned):
    /// forward in training mode, backward, Adam at learning rate `lr`. Returns the loss.
    pub fn step(&mut self, batch: &Batch, lr: f64) -> Result<f64> {
        let (value, mut grads) = self.gradients(batch)?;
        if !value.is_finite() {
            return Err(Error::Input(format!(
                "the training loss became {value} at epoch {}; lower the learning rate",
                self.epoch + 1
            )));
        }
        self.apply_gradients(&grads, lr)?;
        self.tape.recycle(&mut grads);
        Ok(value)
    }

    /// One Adam step with given gradients by tensor name (a weight not named stays as it
    /// is), also for checks against other implementations of the optimiser.
    pub fn apply_gradients(&mut self, grads: &HashMap<String, Vec<f32>>, lr: f64) -> Result<()> {
        let (options, hidden) = (&self.options, self.config.hidden);
        let scale = |name: &str, dims: &[usize]| options.lr_scale(hidden, name, dims);
        self.adam.update(&self.vars, grads, lr, &scale)
    }

    /// The training loss of a batch as given and its gradient with respect to every
    /// weight being trained, by tensor name (weights that get no gradient, such as the
    /// unused `enc_l5` or a frozen encoder, are left out). Training mode: dropout draws
    /// from the trainer's generator. The encoder runs on [`backprop`]'s buffers, the rest
    /// as the candle graph, whose gradient of `e_temp` the encoder's backward pass takes.
    pub fn gradients(&mut self, batch: &Batch) -> Result<(f64, HashMap<String, Vec<f32>>)> {
        let inputs = self
            .model
            .inputs(&batch.history, &batch.observed, &batch.scene_sizes)?;
        let names = backprop::Weights::names(&self.config);
        // The encoder reads the weights where they are: the storages stay locked for
        // reading (as candle's forward also does) until the gradients are out.
        let stored: Vec<_> = names
            .iter()
            .map(|k| self.vars[k].as_tensor().storage_and_layout())
            .collect();
        let values: HashMap<&str, &[f32]> = names
            .iter()
            .zip(&stored)
            .map(|(k, (storage, layout))| Ok((k.as_str(), f32_values(storage, layout, k)?)))
            .collect::<Result<_>>()?;
        let weights = backprop::Weights::new(&self.config, |k| values[k]);
        let history = inputs.history.flatten_all()?.to_vec1::<f32>()?;
        let continuity = inputs.masks.continuity.flatten_all()?.to_vec1::<f32>()?;
        let vehicles = backprop::Vehicles {
            history: &history,
            observed: &batch.observed,
            continuity: &continuity,
        };
        let scale_mask = self.model.scale_mask();
        let chunks = rayon::current_num_threads();
        let tape = &mut self.tape;
        let e_temp = backprop::forward(&self.config, &weights, scale_mask, vehicles, chunks, tape);
        let shape = (
            batch.observed.len() / self.config.history_len,
            self.config.hidden,
        );
        let e_temp = Var::from_vec(e_temp, shape, &Device::Cpu)?;
        let train_encoder = !self.options.freeze_encoder;
        let input = match train_encoder {
            true => e_temp.as_tensor().clone(),
            false => e_temp.as_tensor().detach(),
        };
        let out = self
            .model
            .forward_from(input, &inputs, &mut Mode::Train(&mut self.rng))?;
        let loss = batch_loss(self.options.loss, &out.prediction, batch)?;
        let value = f64::from(loss.to_scalar::<f32>()?);
        let store = loss.backward()?;
        let mut named = HashMap::new();
        for (name, var) in &self.vars {
            if let Some(g) = store.get(var.as_tensor()) {
                named.insert(name.clone(), g.flatten_all()?.to_vec1::<f32>()?);
            }
        }
        if train_encoder {
            let d_e_temp = match store.get(e_temp.as_tensor()) {
                Some(g) => g.flatten_all()?.to_vec1::<f32>()?,
                None => vec![0.0; shape.0 * shape.1],
            };
            named.extend(backprop::backward(
                &self.config,
                &weights,
                scale_mask,
                &mut self.tape,
                &d_e_temp,
            ));
        }
        Ok((value, named))
    }

    /// The scenes of the next epoch: the next `epoch_scenes` of the current shuffled
    /// pass, starting a new pass when it is used up (or the data changed).
    fn next_scenes(&mut self, scenes: usize) -> Vec<usize> {
        let want = self.options.epoch_scenes.unwrap_or(scenes).min(scenes);
        let mut chosen = Vec::with_capacity(want);
        while chosen.len() < want {
            if self.order.len() != scenes || self.cursor == scenes {
                self.order = (0..scenes).collect();
                self.rng.shuffle(&mut self.order);
                self.cursor = 0;
            }
            let take = (want - chosen.len()).min(scenes - self.cursor);
            chosen.extend_from_slice(&self.order[self.cursor..self.cursor + take]);
            self.cursor += take;
        }
        chosen
    }

    /// Loss, ADE and FDE on `data` with the hiding drawn from `seed` (the same each
    /// epoch, so epochs compare), no rotation, no dropout.
    pub fn evaluate(&self, data: &Batch, seed: u64) -> Result<Evaluation> {
        self.check_data(data, "validation")?;
        let mut rng = SplitMix64::named(seed, "validation");
        let ranges = data.scene_ranges();
        let order: Vec<usize> = (0..data.num_scenes()).collect();
        let (mut loss_sum, mut ade_sum, mut fde_sum) = (0.0, 0.0, 0.0);
        let (mut ade_count, mut fde_count) = (0usize, 0usize);
        let t = self.config.future_len;
        for chunk in order.chunks(self.options.batch_size) {
            let (sub, inputs) = self.as_seen(data, &ranges, chunk, 0.0, &mut rng)?;
            let out = self.model.forward(&inputs, &mut Mode::Eval)?;
            loss_sum += f64::from(
                batch_loss(self.options.loss, &out.prediction, &sub)?.to_scalar::<f32>()?,
            ) * chunk.len() as f64;
            let pred = out.prediction.flatten_all()?.to_vec1::<f32>()?;
            let fut = sub.future.as_deref().unwrap_or_default();
            // Over the known steps: ADE per scene with any, FDE where the last is known.
            for (scene, (p, f)) in pred
                .chunks_exact(t * 2)
                .zip(fut.chunks_exact(t * 2))
                .enumerate()
            {
                let err = |k: usize| {
                    f64::from(p[2 * k] - f[2 * k]).hypot(f64::from(p[2 * k + 1] - f[2 * k + 1]))
                };
                let known: Vec<usize> = (0..t).filter(|&k| sub.future_known(scene, k)).collect();
                if !known.is_empty() {
                    ade_sum += known.iter().map(|&k| err(k)).sum::<f64>() / known.len() as f64;
                    ade_count += 1;
                }
                if sub.future_known(scene, t - 1) {
                    fde_sum += err(t - 1);
                    fde_count += 1;
                }
            }
        }
        let n = data.num_scenes() as f64;
        Ok(Evaluation {
            loss: loss_sum / n,
            ade: ade_sum / ade_count.max(1) as f64,
            fde: fde_sum / fde_count.max(1) as f64,
        })
    }

    /// The weights as a map from checkpoint key to tensor.
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect()
    }

    /// Writes the model with its config and training record in the metadata.
    pub fn save_model(&self, path: &Path, storage: Storage) -> Result<()> {
        let mut extra = BTreeMap::new();
        extra.insert("mtft.training.options".into(), to_json(&self.options)?);
        extra.insert("mtft.training.record".into(), to_json(&self.history)?);
        weights::save(path, &self.tensors(), &self.config, &extra, storage)
    }

    /// Writes everything needed to resume: weights, Adam moments, epoch, generator.
    pub fn save_state(&self, path: &Path) -> Result<()> {
        let mut raw = Vec::new();
        let le_bytes = |v: &[f32]| v.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>();
        for (name, var) in &self.vars {
            let dims = var.dims().to_vec();
            let w = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            for (prefix, data) in [
                ("weight", le_bytes(&w)),
                ("adam_m", le_bytes(&self.adam.m[name])),
                ("adam_v", le_bytes(&self.adam.v[name])),
            ] {
                raw.push((
                    format!("{prefix}/{name}"),
                    safetensors::Dtype::F32,
                    dims.clone(),
                    data,
                ));
            }
        }
        raw.sort_by(|a, b| a.0.cmp(&b.0));
        let state = ResumeState {
            config: self.config.clone(),
            options: self.options.clone(),
            epoch: self.epoch,
            adam_step: self.adam.step,
            rng: self.rng.state(),
            order: self.order.clone(),
            cursor: self.cursor,
            history: self.history.clone(),
            best_val_loss: self.best_val_loss,
        };
        let metadata = [("mtft.training.state".to_string(), to_json(&state)?)].into();
        write_tensors(path, raw, &metadata)
    }

    /// Resumes from [`Trainer::save_state`]'s file. `epochs` may extend the run.
    pub fn resume(path: &Path, epochs: Option<usize>) -> Result<Self> {
        let bytes = crate::files::read_regular(path).map_err(|e| Error::io(path, e))?;
        let bad = |reason: String| Error::Safetensors {
            path: path.into(),
            reason,
        };
        let (_, meta) =
            safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
        let json = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get("mtft.training.state"))
            .ok_or_else(|| {
                bad("no `mtft.training.state` metadata: not a training state file".into())
            })?;
        let state: ResumeState = serde_json::from_str(json).map_err(|e| bad(e.to_string()))?;
        let all = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)?;
        let part = |prefix: &str| -> HashMap<String, Tensor> {
            all.iter()
                .filter_map(|(k, v)| k.strip_prefix(prefix).map(|n| (n.to_string(), v.clone())))
                .collect()
        };
        let mut options = state.options;
        if let Some(e) = epochs {
            options.epochs = e;
        }
        let weights = part("weight/");
        weights::check(path, &weights, &state.config)?;
        let mut trainer = Trainer::from_tensors(&state.config, options, weights)?;
        for (prefix, moments) in [
            ("adam_m/", &mut trainer.adam.m),
            ("adam_v/", &mut trainer.adam.v),
        ] {
            for (name, t) in part(prefix) {
                let expected = moments.get(&name).map(Vec::len);
                if expected != Some(t.elem_count()) {
                    return Err(bad(format!(
                        "{prefix}{name}: not a moment of the model's weights"
                    )));
                }
                moments.insert(
                    name,
                    t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?,
                );
            }
        }
        trainer.adam.step = state.adam_step;
        trainer.rng = SplitMix64::new(state.rng);
        trainer.order = state.order;
        trainer.cursor = state.cursor;
        trainer.epoch = state.epoch;
        trainer.history = state.history;
        trainer.best_val_loss = state.best_val_loss;
        Ok(trainer)
    }

    fn check_data(&self, data: &Batch, what: &str) -> Result<()> {
        if data.history_len != self.config.history_len
            || data.future_len != self.config.future_len
            || data.future.is_none()
        {
            return Err(Error::Input(format!(
                "the {what} data has L = {}, T = {}{}; the {} model needs L = {}, T = {} and the future",
                data.history_len,
                data.future_len,
                if data.future.is_none() { " and no future" } else { "" },
                self.config.preset,
                self.config.history_len,
                self.config.future_len
            )));
        }
        if data.num_scenes() == 0 {
            return Err(Error::Input(format!("the {what} data has no scenes")));
        }
        Ok(())
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct ResumeState {
    config: Config,
    options: TrainOptions,
    epoch: usize,
    adam_step: u64,
    rng: u64,
    order: Vec<usize>,
    cursor: usize,
    history: Vec<EpochRecord>,
    best_val_loss: Option<f64>,
}

fn to_json<T: Serialize>(v: &T) -> Result<String> {
    serde_json::to_string(v).map_err(|e| Error::Config(e.to_string()))
}

/// The loss between predictions and ground truth, both `[B, T, 2]`.
pub fn loss(kind: Loss, prediction: &Tensor, future: &Tensor) -> candle_core::Result<Tensor> {
    let diff = (prediction - future)?;
    match kind {
        Loss::Mse => diff.sqr()?.mean_all(),
        Loss::L1Final => {
            let t = diff.dim(1)?;
            diff.abs()?.mean_all()? + diff.narrow(1, t - 1, 1)?.abs()?.mean_all()?
        }
        Loss::Displacement => distances(&diff)?.mean_all(),
    }
}

/// Euclidean length of each step of `diff` `[B, T, 2]`, as `[B, T]`. The small constant
/// under the root keeps the gradient finite where a prediction is exact.
fn distances(diff: &Tensor) -> candle_core::Result<Tensor> {
    (diff.sqr()?.sum(2)? + DISTANCE_EPS)?.sqrt()
}

/// Square metres added under the distance's root (a millimetre's square).
const DISTANCE_EPS: f64 = 1e-6;

/// The values of a weight kept as contiguous f32 on the CPU, as the trainer keeps all.
fn f32_values<'a>(
    storage: &'a candle_core::Storage,
    layout: &Layout,
    name: &str,
) -> Result<&'a [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (candle_core::Storage::Cpu(CpuStorage::F32(values)), Some((start, end))) => {
            Ok(&values[start..end])
        }
        _ => Err(Error::Input(format!(
            "weight {name}: the trainer keeps contiguous f32 weights on the CPU"
        ))),
    }
}

/// [`loss`] over the future steps whose truth the batch holds: with an incomplete
/// future (`future_observed`), each term is the mean over the known steps only (a
/// batch with no known last step has no final-step term).
fn batch_loss(kind: Loss, prediction: &Tensor, batch: &Batch) -> candle_core::Result<Tensor> {
    let (b, t) = (batch.num_scenes(), batch.future_len);
    let mut future = batch.future.clone().unwrap_or_default();
    let complete = (0..b).all(|s| batch.future_complete(s));
    if complete {
        let future = Tensor::from_vec(future, (b, t, 2), prediction.device())?;
        return loss(kind, prediction, &future.to_dtype(prediction.dtype())?);
    }
    let mut known = vec![0f32; b * t];
    for (i, k) in known.iter_mut().enumerate() {
        if batch.future_known(i / t, i % t) {
            *k = 1.0;
        } else {
            // Whatever an unknown step holds, it must not reach the loss (0 * NaN).
            future[2 * i] = 0.0;
            future[2 * i + 1] = 0.0;
        }
    }
    let steps = known.iter().sum::<f32>();
    let last = (0..b).map(|s| known[s * t + t - 1]).sum::<f32>();
    let known =
        Tensor::from_vec(known, (b, t, 1), prediction.device())?.to_dtype(prediction.dtype())?;
    let future =
        Tensor::from_vec(future, (b, t, 2), prediction.device())?.to_dtype(prediction.dtype())?;
    let diff = (prediction - future)?.broadcast_mul(&known)?;
    // Means over known coordinates: two per known step.
    let mean = |x: Tensor, count: f32| {
        x.sum_all()?
            .affine(1.0 / f64::from(2.0 * count.max(1.0)), 0.0)
    };
    match kind {
        Loss::Mse => mean(diff.sqr()?, steps),
        Loss::L1Final => mean(diff.abs()?, steps)? + mean(diff.narrow(1, t - 1, 1)?.abs()?, last)?,
        // `mean` halves for two coordinates a step; a distance is one value a step.
        Loss::Displacement => distances(&diff)?
            .broadcast_mul(&known.squeeze(2)?)?
            .sum_all()?
            .affine(1.0 / f64::from(steps.max(1.0)), 0.0),
    }
}

/// `data` without the scenes whose future has no known step (they carry no loss), and
/// how many were left out. Metadata other than the preset is dropped.
pub fn with_known_future(data: &Batch) -> (Batch, usize) {
    let keep: Vec<usize> = (0..data.num_scenes())
        .filter(|&s| (0..data.future_len).any(|k| data.future_known(s, k)))
        .collect();
    let dropped = data.num_scenes() - keep.len();
    let mut sub = gather(data, &data.scene_ranges(), &keep);
    if let Some(preset) = data.metadata.get(crate::batch::PRESET_KEY) {
        sub.metadata
            .insert(crate::batch::PRESET_KEY.into(), preset.clone());
    }
    (sub, dropped)
}

/// The scenes `chosen` of `data` as a batch of their own.
fn gather(data: &Batch, ranges: &[std::ops::Range<usize>], chosen: &[usize]) -> Batch {
    let (l, t) = (data.history_len, data.future_len);
    let mut sub = Batch {
        history_len: l,
        future_len: t,
        future: Some(Vec::with_capacity(chosen.len() * t * 2)),
        ..Batch::default()
    };
    if data.future_observed.is_some() {
        sub.future_observed = Some(Vec::with_capacity(chosen.len() * t));
    }
    let future = data.future.as_deref().unwrap_or_default();
    for &s in chosen {
        let r = &ranges[s];
        sub.history
            .extend_from_slice(&data.history[r.start * l * 2..r.end * l * 2]);
        sub.observed
            .extend_from_slice(&data.observed[r.start * l..r.end * l]);
        sub.scene_sizes.push(r.len());
        if let Some(f) = sub.future.as_mut() {
            f.extend_from_slice(&future[s * t * 2..(s + 1) * t * 2]);
        }
        if let (Some(m), Some(all)) = (sub.future_observed.as_mut(), &data.future_observed) {
            m.extend_from_slice(&all[s * t..(s + 1) * t]);
        }
    }
    sub
}

/// The release's count rule ([`masking::hide_released`]) with the options' pattern on
/// every scene's target but a share `observed_share` left as observed, drawing from the
/// trainer's own stream, then the options' origin.
fn hide_target_steps(
    batch: &mut Batch,
    o: &TrainOptions,
    observed_share: f64,
    rng: &mut SplitMix64,
) -> Result<()> {
    let l = batch.history_len;
    for range in batch.scene_ranges() {
        // No draw at share 0, so runs without the option keep their streams.
        if observed_share > 0.0 && rng.next_unit() < observed_share {
            continue;
        }
        let row = range.start;
        let observed = &mut batch.observed[row * l..(row + 1) * l];
        masking::hide_released(rng, observed, o.hide_lo, o.hide_hi, o.hide_pattern);
    }
    o.origin.apply(batch)
}

/// Rotates every scene (history and future) to its target's heading, as
/// [`Mtft::predict`] does for a model with `align_heading` (random rotation would be
/// undone by it, so it is not applied on top).
fn align_scenes(batch: &mut Batch) {
    let Batch {
        history,
        observed,
        scene_sizes,
        future,
        history_len,
        ..
    } = batch;
    heading::align(
        history,
        observed,
        scene_sizes,
        *history_len,
        future.as_deref_mut(),
    );
}

/// Mirrors each scene (history and future, every row) across the x axis of its frame with
/// probability 1/2: `y -> -y`. A heading-aligned scene stays aligned, and a left turn
/// becomes a right one; without a map nothing in a scene says which side is which, so
/// this doubles the shapes of motion that training sees.
pub fn mirror_scenes(batch: &mut Batch, rng: &mut SplitMix64) {
    map_scene_points(batch, || {
        (rng.next_unit() < 0.5).then_some(|xy: &mut [f32]| xy[1] = -xy[1])
    });
}

/// Rotates every scene (history and future) by its own random angle about the origin,
/// the target's last observed position.
fn rotate_scenes(batch: &mut Batch, rng: &mut SplitMix64) {
    map_scene_points(batch, || {
        let angle = rng.next_unit() * std::f64::consts::TAU;
        let (sin, cos) = (angle.sin() as f32, angle.cos() as f32);
        Some(move |xy: &mut [f32]| {
            let (x, y) = (xy[0], xy[1]);
            xy[0] = cos * x - sin * y;
            xy[1] = sin * x + cos * y;
        })
    });
}

/// Applies to every point of each scene (its rows' history and its future), scene by
/// scene, the map that `choose` returns for it (None: the scene stays as it is).
fn map_scene_points<F: Fn(&mut [f32])>(batch: &mut Batch, mut choose: impl FnMut() -> Option<F>) {
    let (l, t) = (batch.history_len, batch.future_len);
    let mut start = 0;
    for (s, &size) in batch.scene_sizes.iter().enumerate() {
        if let Some(map) = choose() {
            batch.history[start * l * 2..(start + size) * l * 2]
                .chunks_exact_mut(2)
                .for_each(&map);
            if let Some(f) = batch.future.as_mut() {
                f[s * t * 2..(s + 1) * t * 2]
                    .chunks_exact_mut(2)
                    .for_each(&map);
            }
        }
        start += size;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 400 one-vehicle scenes of L = 20, every step observed.
    fn observed_scenes() -> Batch {
        let (l, n) = (20, 400);
        Batch {
            history_len: l,
            future_len: 1,
            history: vec![0.0; n * l * 2],
            observed: vec![1; n * l],
            scene_sizes: vec![1; n],
            future: Some(vec![0.0; n * 2]),
            ..Batch::default()
        }
    }

    /// Scenes whose target kept every step.
    fn untouched(b: &Batch) -> usize {
        b.observed
            .chunks_exact(b.history_len)
            .filter(|o| o.iter().all(|&x| x == 1))
            .count()
    }

    #[test]
    fn the_observed_share_of_scenes_is_left_unhidden() {
        let mut o = TrainOptions::released(&Config::preset(crate::Preset::Argoverse));
        (o.hide_lo, o.hide_hi) = (0.5, 0.9); // at least 10 of 20 steps hidden otherwise
        for (share, lo, hi) in [(0.0, 0, 0), (1.0, 400, 400), (0.33, 100, 165)] {
            let mut b = observed_scenes();
            let mut rng = SplitMix64::new(7);
            hide_target_steps(&mut b, &o, share, &mut rng).unwrap();
            let kept = untouched(&b);
            assert!(
                (lo..=hi).contains(&kept),
                "share {share}: {kept} of 400 untouched"
            );
        }
        // The validation pass ignores the share: every scene is hidden.
        let mut opts = o.clone();
        opts.observed_share = 1.0;
        assert!(opts.validate().is_ok());
        opts.observed_share = 1.5;
        assert!(opts.validate().is_err());
    }
}
