//! `mtft train`: train a model on prepared scenes, keeping the best checkpoint.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use mtft_core::baselines::BaselineKind;
use mtft_core::data::masking::HidePattern;
use mtft_core::data::origin::Origin;
use mtft_core::train::{self, EpochRecord, Loss, TrainOptions, Trainer};
use mtft_core::{weights, Batch, Config, Preset, Storage, Variant};

/// Train MTFT (or an ablation) on batch files made by `mtft prepare`.
///
/// Defaults are the released recipe: Adam, learning rate 6e-5 halved every 25 epochs,
/// 200 epochs, batches of 256 scenes, random hiding of 0 to 90% of each target's
/// history, MSE for highway presets, L1 + final-step L1 with random rotation for urban
/// ones. On a CPU, a higher learning rate and fewer epochs are the usual change.
/// Two defaults are not the release's, so that hiding looks like real occlusion: the
/// hidden steps are uniform, one run, or the last ones, one of the three per scene
/// (--hide-pattern mix), and each scene is then re-centred on its target's last observed
/// position (--origin last-observed). The release: --hide-pattern uniform --origin current.
///
/// Every epoch ends with a validation pass (hiding drawn from a fixed seed); the model
/// with the lowest validation loss is written to --output, with its config and training
/// record in the metadata. The full state (weights, Adam moments, generator) goes to
/// --state after every epoch, for --resume.
///
/// Example:
///   mtft prepare /data/argoverse1 --preset argoverse -o prepared/
///   mtft train --data prepared/ -o model.safetensors --batch-size 8 --lr 1e-3 \
///     --align-heading --forget-bias 2 --lr-fan-in --embed-init-scale 0.05 --zero-init-output
///     (the CPU-budget options: see the README, "On a CPU budget"; --init keeps the
///     file's config and weights, so the initialisation options do not apply to it)
///   mtft train --data prepared/ -o model.safetensors --resume model.state.safetensors --epochs 60
#[derive(Debug, clap::Args)]
#[command(after_help = super::inputs::EXIT_CODES)]
#[command(verbatim_doc_comment)]
pub struct Args {
    /// Folder written by `mtft prepare` (uses train*.safetensors and val*.safetensors).
    #[arg(long, value_name = "DIR", required_unless_present = "train")]
    pub data: Option<PathBuf>,
    /// Training batch files (instead of --data).
    #[arg(long, value_name = "FILE", num_args = 1.., conflicts_with = "data", requires = "val")]
    pub train: Vec<PathBuf>,
    /// Validation batch files (instead of --data).
    #[arg(long, value_name = "FILE", num_args = 1..)]
    pub val: Vec<PathBuf>,
    /// Where the best model goes.
    #[arg(long, short = 'o', value_name = "FILE")]
    pub output: PathBuf,
    /// Preset (default: the one recorded in the batch files).
    #[arg(long)]
    pub preset: Option<Preset>,
    #[arg(long, default_value = "mtft")]
    pub variant: Variant,
    /// Hidden size D (the released model uses 128).
    #[arg(long, default_value_t = 128)]
    pub hidden: usize,
    /// Epochs in all (default 200; a resumed run keeps its own unless given).
    #[arg(long)]
    pub epochs: Option<usize>,
    #[arg(long, default_value_t = 256)]
    pub batch_size: usize,
    #[arg(long, default_value_t = 6e-5)]
    pub lr: f64,
    /// Halve the learning rate every this many epochs.
    #[arg(long, default_value_t = 25)]
    pub halve_every: usize,
    /// Loss (default: mse for highway presets, l1-final for urban ones; displacement is
    /// the mean Euclidean error, the ADE).
    #[arg(long, value_parser = parse_loss)]
    pub loss: Option<Loss>,
    /// Random rotation of training scenes: on/off (default: on for urban presets).
    #[arg(long, value_parser = clap::builder::BoolishValueParser::new())]
    pub rotate: Option<bool>,
    /// Mirror each training scene (y -> -y in its frame, after the rotation or the
    /// heading alignment) with probability 1/2. Not in the release.
    #[arg(long, conflicts_with = "resume")]
    pub mirror: bool,
    /// Record test-time mirror averaging in the model's config: every later forecast is
    /// the mean of the network on the scene and on its mirror image (y -> -y after the
    /// heading alignment), at twice the cost (`--single-pass` on predict, eval and
    /// stream turns it off for a run). Training and its validation pass are unchanged.
    /// Not in the release.
    #[arg(long, conflicts_with = "resume")]
    pub mirror_average: bool,
    /// Record in the model's config that a target slower than 0.5 m/s over its observed
    /// history (parked, queued) is forecast by this baseline (cv, kf-cv or kf-ca) instead
    /// of the network, in every later forecast. For models trained on moving targets
    /// only (Argoverse's AGENT), which send a parked car off as if it drove. Training is
    /// unchanged. Not in the release.
    #[arg(long, value_name = "BASELINE", conflicts_with = "resume")]
    pub still_baseline: Option<BaselineKind>,
    /// Random hiding of target steps: k from int(L*lo) to int(L*hi)-1.
    #[arg(long, default_value_t = 0.0)]
    pub hide_lo: f64,
    #[arg(long, default_value_t = 0.9)]
    pub hide_hi: f64,
    /// Which steps are hidden: uniform (the release), contiguous (one run), trailing
    /// (the last k steps), leading (the first k) or mix (one of the first three per scene).
    #[arg(long, value_name = "PATTERN", default_value = "mix")]
    pub hide_pattern: HidePattern,
    /// Share of training scenes whose target is not hidden at all (0-1; 0: every scene
    /// hidden by the rule above, as in the release). Validation hides every scene, so
    /// its numbers compare across runs. Not in the release.
    #[arg(long, value_name = "SHARE", default_value_t = 0.0)]
    pub observed_share: f64,
    /// The scene's frame after hiding: last-observed (re-centred on the target's last
    /// observed position, as a real gap) or current (the release: the true position at
    /// the prediction time, even when hidden).
    #[arg(long, value_name = "ORIGIN", default_value = "last-observed")]
    pub origin: Origin,
    /// Rotate every scene to its target's heading, in training and in every later
    /// prediction of the model (recorded in its config). Not in the release: it makes
    /// an urban model learnable on a CPU budget, where random rotation alone leaves it
    /// predicting the mean future. Replaces --rotate.
    #[arg(long)]
    pub align_heading: bool,
    /// Initial bias of the decoder LSTM's forget gate (dec_LT.bias_ih, rows D..2D).
    /// 0 is PyTorch's initialisation, as in the release; a positive value keeps more
    /// of v_tar over the T steps at the start of training.
    #[arg(long, default_value_t = 0.0)]
    pub forget_bias: f64,
    /// Initialise enc_l1.weight at this multiple of PyTorch's scale (1: the release).
    /// Below 1 (e.g. 0.05) positions of tens of metres no longer swamp the positional
    /// encoding before the first layer norm, which otherwise keeps only their direction.
    #[arg(long, default_value_t = 1.0)]
    pub embed_init_scale: f64,
    /// Scale each weight matrix's learning rate by D / inputs when it has more than D
    /// inputs (enc_l3: (L + H) * D). Not in the release: at CPU learning rates Adam otherwise
    /// grows enc_l3's output into a constant that drowns the per-scene part.
    #[arg(long)]
    pub lr_fan_in: bool,
    /// Start the last decoder layer (dec_l3.weight) at zero. Not in the release: from
    /// PyTorch's random start, training first makes every scene's v_tar the same and
    /// then predicts the mean future whatever the input.
    #[arg(long)]
    pub zero_init_output: bool,
    /// The network predicts the residual to this baseline's path of the target (cv,
    /// kf-cv or kf-ca; recorded in the model's config, so every later prediction adds
    /// it). Not in the release: with --zero-init-output a model starts as the baseline
    /// and training only has to learn where physics is wrong.
    /// With --init (and --zero-init-output, so that the weights' own output is not
    /// counted twice) the file's network is kept and learns the residual from there.
    #[arg(long, value_name = "BASELINE", conflicts_with = "resume")]
    pub prior: Option<BaselineKind>,
    /// Train the decoder only (dec_*: its LSTM, its MLP and the history skip), keeping
    /// every other weight as --init gives it. Not in the release: a step then skips the encoder's backward
    /// pass, so a new readout, such as the residual to --prior, gets about three times
    /// the steps.
    #[arg(long, requires = "init", conflicts_with = "resume")]
    pub freeze_encoder: bool,
    /// Draw the decoder's weights (dec_*) afresh from --seed, as a new model's (with
    /// --forget-bias and --zero-init-output), keeping the rest of --init: the file's
    /// features under a decoder that has not learnt to read them one way. Not in the
    /// release.
    #[arg(long, requires = "init", conflicts_with = "resume")]
    pub fresh_decoder: bool,
    /// Learning rate of the readout (dec_l3) as a multiple of --lr. Not in the release:
    /// from --zero-init-output, Adam takes about a thousand steps at 1e-3 before the
    /// readout's output reaches the metres of a residual; 10-30 shortens that.
    #[arg(long, value_name = "X", default_value_t = 1.0)]
    pub readout_lr_scale: f64,
    /// The target's own history and the prior's path reach the decoder directly: a
    /// linear layer on them (standardised by statistics of the training data) is added
    /// to v_tar. Not in the release; recorded in the model's config. With --init the
    /// file's network is kept and the new layer added.
    #[arg(long, conflicts_with = "resume")]
    pub history_skip: bool,
    /// Seed of initialisation, shuffling, hiding, rotation and dropout.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scenes per epoch (default, and at most: all the training scenes); validation and
    /// checkpoints come every epoch.
    #[arg(long, value_name = "N")]
    pub epoch_scenes: Option<usize>,
    /// Start from these weights (a model file) with a fresh optimiser, e.g. to continue
    /// the shipped default on more data; its config replaces --preset/--variant/--hidden.
    #[arg(long, value_name = "FILE", conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// Resume from a state file written by an earlier run (--epochs may extend it).
    #[arg(long, value_name = "FILE")]
    pub resume: Option<PathBuf>,
    /// The resumable state (default: OUTPUT with extension .state.safetensors).
    #[arg(long, value_name = "FILE")]
    pub state: Option<PathBuf>,
    /// The loss curves as CSV (default: OUTPUT with extension .csv).
    #[arg(long, value_name = "FILE")]
    pub log: Option<PathBuf>,
    /// Store the best model as f16.
    #[arg(long)]
    pub f16: bool,
    /// Print nothing but errors (no progress, no epoch lines; the curves still go to
    /// --log).
    #[arg(long, short = 'q')]
    pub quiet: bool,
}

fn parse_loss(s: &str) -> Result<Loss, String> {
    match s {
        "mse" => Ok(Loss::Mse),
        "l1-final" => Ok(Loss::L1Final),
        "displacement" => Ok(Loss::Displacement),
        _ => Err(format!(
            "unknown loss `{s}` (expected mse, l1-final or displacement)"
        )),
    }
}

fn sibling(path: &Path, suffix: &str) -> PathBuf {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!("{stem}{suffix}"))
}

/// The split's batch files in a prepared folder: `SPLIT.safetensors` or its shards.
fn split_files(dir: &Path, split: &str) -> Result<Vec<PathBuf>> {
    let files = mtft_core::sniff::split_files(dir, split)
        .with_context(|| format!("reading {}", dir.display()))?;
    if files.is_empty() {
        bail!("{} has no {split}.safetensors (is it a folder written by `mtft prepare` with a split?)", dir.display());
    }
    Ok(files)
}

/// Scenes prepared with `--future optional` may have no known future step at all.
fn known_future(data: Batch, what: &str, quiet: bool) -> Batch {
    if data.future_observed.is_none() {
        return data;
    }
    let (kept, dropped) = train::with_known_future(&data);
    if dropped > 0 && !quiet {
        eprintln!("{what} data: {dropped} scenes with no known future step left out");
    }
    kept
}

fn read_all(files: &[PathBuf]) -> Result<Batch> {
    let batches = files
        .iter()
        .map(Batch::read)
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Batch::concat(batches)?)
}

pub fn run(args: Args) -> Result<()> {
    let (train_files, val_files) = match &args.data {
        Some(dir) => (split_files(dir, "train")?, split_files(dir, "val")?),
        None => (args.train.clone(), args.val.clone()),
    };
    let state_path = args
        .state
        .clone()
        .unwrap_or_else(|| sibling(&args.output, ".state.safetensors"));
    let log_path = args
        .log
        .clone()
        .unwrap_or_else(|| sibling(&args.output, ".csv"));
    // The data may not be replaced (a resumed state is read whole before it is rewritten).
    let data: Vec<&Path> = train_files
        .iter()
        .chain(&val_files)
        .map(PathBuf::as_path)
        .collect();
    super::inputs::check_outputs(
        &data,
        &[
            ("--output", &args.output),
            ("--state", &state_path),
            ("--log", &log_path),
        ],
    )?;
    let train = known_future(read_all(&train_files)?, "training", args.quiet);
    let val = known_future(read_all(&val_files)?, "validation", args.quiet);

    let mut trainer = match &args.resume {
        Some(path) => Trainer::resume(path, args.epochs)
            .with_context(|| format!("resuming from {}", path.display()))?,
        None => {
            let preset = match (args.preset, train.preset().transpose()?) {
                (Some(p), Some(q)) if p != q => {
                    bail!("the data was prepared for {q}, but --preset {p} was given")
                }
                (Some(p), _) | (None, Some(p)) => p,
                (None, None) => bail!("the batch files do not record a preset: give --preset"),
            };
            let (config, init) = match &args.init {
                Some(path) => {
                    // The file's own config; a file without one (an imported .pth) is read
                    // as the data's preset.
                    let as_data = mtft_core::LoadOptions {
                        preset: Some(preset),
                        variant: None,
                    };
                    let (mut config, tensors) =
                        weights::load(path, &mtft_core::LoadOptions::default())
                            .or_else(|e| match e {
                                mtft_core::Error::Metadata { ref key, .. }
                                    if key == mtft_core::batch::PRESET_KEY =>
                                {
                                    weights::load(path, &as_data)
                                }
                                e => Err(e),
                            })
                            .with_context(|| format!("loading --init {}", path.display()))?;
                    // A model of another preset with the same L and T (argoverse and
                    // iargoverse) is fine-tuned as the data's preset, with its dropout.
                    let wanted = Config::preset(preset);
                    if config.preset != preset {
                        if (config.history_len, config.future_len)
                            != (wanted.history_len, wanted.future_len)
                        {
                            bail!(
                                "--init {} is a {} model (L = {}, T = {}); the data is {preset} (L = {}, T = {})",
                                path.display(),
                                config.preset,
                                config.history_len,
                                config.future_len,
                                wanted.history_len,
                                wanted.future_len
                            );
                        }
                        config.preset = preset;
                        config.dropout = wanted.dropout;
                    }
                    let mut tensors = tensors;
                    if let Some(prior) = args.prior {
                        if !args.zero_init_output {
                            return Err(super::inputs::Exit::usage(
                                "--prior with --init needs --zero-init-output: the weights' \
                                 own prediction would be added to the prior's path",
                            )
                            .into());
                        }
                        if config.prior.is_some_and(|p| p != prior) {
                            bail!(
                                "--init {} already predicts the residual to {}",
                                path.display(),
                                config.prior.map_or("", |p| p.name())
                            );
                        }
                        config.prior = Some(prior);
                        // The readout starts at zero: the model starts as the prior, with
                        // the file's features.
                        for name in ["dec_l3.weight", "dec_l3.bias"] {
                            let zeros = tensors[name].zeros_like()?;
                            tensors.insert(name.to_string(), zeros);
                        }
                    }
                    if args.history_skip && !config.history_skip {
                        config.history_skip = true;
                        let fresh = mtft_core::weights::init(&config, args.seed)?;
                        tensors
                            .extend(fresh.into_iter().filter(|(k, _)| k.starts_with("dec_skip")));
                    }
                    (config, Some(tensors))
                }
                None => (
                    Config::preset(preset)
                        .with_variant(args.variant)
                        .with_hidden(args.hidden)
                        .with_align_heading(args.align_heading)
                        .with_prior(args.prior)
                        .with_history_skip(args.history_skip),
                    None,
                ),
            };
            // How later forecasts place a scene: a model trained with the origin at the
            // last observed position re-centres every scene there; the mirror mean and
            // the baseline for still targets are asked for.
            let config = config
                .with_recentre(args.origin == Origin::LastObserved)
                .with_mirror_average(args.mirror_average)
                .with_still_baseline(args.still_baseline);
            let mut options = TrainOptions::released(&config);
            options.epochs = args.epochs.unwrap_or(options.epochs);
            options.batch_size = args.batch_size;
            options.learning_rate = args.lr;
            options.halve_every = args.halve_every;
            options.loss = args.loss.unwrap_or(options.loss);
            options.rotate = args.rotate.unwrap_or(options.rotate);
            options.mirror = args.mirror;
            options.hide_lo = args.hide_lo;
            options.hide_hi = args.hide_hi;
            options.observed_share = args.observed_share;
            options.hide_pattern = args.hide_pattern;
            options.origin = args.origin;
            options.seed = args.seed;
            options.epoch_scenes = args.epoch_scenes;
            options.forget_bias = args.forget_bias;
            options.embed_init_scale = args.embed_init_scale;
            options.lr_fan_in = args.lr_fan_in;
            options.zero_init_output = args.zero_init_output;
            options.freeze_encoder = args.freeze_encoder;
            options.readout_lr_scale = args.readout_lr_scale;
            options.fresh_decoder = args.fresh_decoder;
            let mut trainer = match init {
                Some(mut tensors) => {
                    if options.fresh_decoder {
                        Trainer::redraw_decoder(&config, &options, &mut tensors)?;
                    }
                    Trainer::from_tensors(&config, options, tensors)?
                }
                None => Trainer::new(&config, options)?,
            };
            if args.history_skip {
                trainer.set_skip_statistics(&train)?;
            }
            trainer
        }
    };
    let epochs = trainer.options.epochs;
    let quiet = args.quiet;
    if !quiet {
        eprintln!(
        "training {} ({}, D = {}, {} parameters) on {} scenes ({} vehicles), validating on {}; epochs {}..{}; hiding {}, origin {}",
        trainer.config.preset,
        trainer.config.variant,
        trainer.config.hidden,
        trainer.config.parameter_count(),
        train.num_scenes(),
        train.num_rows(),
        val.num_scenes(),
        trainer.epoch + 1,
        epochs,
        trainer.options.hide_pattern,
        trainer.options.origin
    );
    }
    if trainer.epoch == 0 || !log_path.exists() {
        std::fs::write(
            &log_path,
            "epoch,learning_rate,train_loss,val_loss,val_ade,val_fde,seconds\n",
        )
        .with_context(|| format!("writing {}", log_path.display()))?;
    }
    let storage = if args.f16 { Storage::F16 } else { Storage::F32 };
    let per_epoch = trainer
        .options
        .epoch_scenes
        .unwrap_or(train.num_scenes())
        .min(train.num_scenes());
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(per_epoch as u64)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "epoch {prefix} [{bar:30}] {pos}/{len} scenes, loss {msg}, {per_sec}, ETA {eta}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    while trainer.epoch < epochs {
        let started = std::time::Instant::now();
        let epoch = trainer.epoch;
        bar.set_prefix(format!("{}/{epochs}", epoch + 1));
        bar.reset();
        // Without a terminal the bar is hidden: log a line every ~5% of the epoch instead.
        let (hidden, step) = (bar.is_hidden(), (per_epoch / 20).max(1));
        let mut next_line = step;
        let train_loss = trainer.train_epoch(&train, &mut |done, total, loss| {
            bar.set_position(done as u64);
            bar.set_message(format!("{loss:.4}"));
            if hidden && !quiet && (done >= next_line || done == total) {
                eprintln!(
                    "  epoch {}: {done}/{total} scenes, loss {loss:.4}, {:.0} s",
                    epoch + 1,
                    started.elapsed().as_secs_f64()
                );
                next_line = done + step;
            }
        })?;
        let eval = trainer.evaluate(&val, trainer.options.seed)?;
        let record = EpochRecord {
            epoch: epoch + 1,
            learning_rate: trainer.options.learning_rate_at(epoch),
            train_loss,
            val_loss: eval.loss,
            val_ade: eval.ade,
            val_fde: eval.fde,
            seconds: started.elapsed().as_secs_f64(),
        };
        trainer.history.push(record.clone());
        let improved = trainer.best_val_loss.is_none_or(|b| eval.loss < b);
        if improved {
            trainer.best_val_loss = Some(eval.loss);
            trainer.save_model(&args.output, storage)?;
        }
        trainer.save_state(&state_path)?;
        let mut log = std::fs::OpenOptions::new().append(true).open(&log_path)?;
        writeln!(
            log,
            "{},{},{:.6},{:.6},{:.6},{:.6},{:.1}",
            record.epoch,
            record.learning_rate,
            record.train_loss,
            record.val_loss,
            record.val_ade,
            record.val_fde,
            record.seconds
        )?;
        bar.suspend(|| {
            if quiet {
                return;
            }
            eprintln!(
                "epoch {}/{epochs}: train loss {train_loss:.4}, val loss {:.4}, ADE {:.3} m, FDE {:.3} m, {:.0} s ({:.1} scenes/s){}",
                record.epoch,
                eval.loss,
                eval.ade,
                eval.fde,
                record.seconds,
                per_epoch as f64 / record.seconds,
                if improved { " *best" } else { "" }
            )
        });
    }
    bar.finish_and_clear();
    if quiet {
        return Ok(());
    }
    eprintln!(
        "best model -> {} (state {}, curves {})",
        args.output.display(),
        state_path.display(),
        log_path.display()
    );
    Ok(())
}
