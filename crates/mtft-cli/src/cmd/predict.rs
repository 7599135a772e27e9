//! `mtft predict`: track logs (or batch files) in, predictions in the log's frame out.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use mtft_core::data::scene::{self, FutureRule, PredictionTime, TargetRule};
use mtft_core::data::{load, Recording};
use mtft_core::output::plot::{self, PlotOptions};
use mtft_core::output::{self, Predictions, SceneMeta, Unit};
use mtft_core::sniff::{self, Inputs};
use mtft_core::{batch, Batch};

use super::inputs::{self, SceneArgs};
use super::ModelArgs;

/// Forecast where vehicles drive next, from track logs or batch files.
///
/// INPUT is a track log (highD XX_tracks.csv, NGSIM, Argoverse 1, INTERACTION, a generic
/// CSV, or our MCAP track schema), a folder of logs, or a batch file of prepared scenes.
///
/// Prediction times: every --stride steps through each log up to and including its last
/// timestamp (the future need not be in the log), or the times of --at (`end`: the log's
/// last timestamp). Targets at a time t: every track with at least --min-history (1)
/// observed steps in the L-step window ending at t, whatever its gaps, also one that is
/// occluded at t. Its frame is its last observed position; the prediction is the T steps
/// after t. Neighbours: the tracks observed in the window near it (as `mtft prepare`).
/// Where the log holds the future, the truth is written beside the prediction.
/// `--targets dataset` (or auto, incomplete) uses the replay rules of `mtft prepare` and
/// `mtft eval` instead: the dataset's own target and time (Argoverse's AGENT at 2 s),
/// complete futures only.
///
/// Predictions are written in the log's own frame and units: metres, or feet for NGSIM
/// logs (and generic CSVs read with --length-unit ft); highD positions are box centres.
/// Times are seconds on the log's clock. The format follows the extension of --output:
///   .csv          recording,target_id,prediction_time,model,step,time,x,y,true_x,true_y
///                 (true_x, true_y: the real future where the log has it, else empty);
///                 `-` = stdout, also a device or FIFO without an extension (/dev/null)
///   .json         per scene: history, truth, times and each model's points
///   .mcap         the input tracks, the predictions (schema mtft.PredictionFrame) and
///                 foxglove.SceneUpdate lines and boxes, one of each per prediction time:
///                 open it in Foxglove, whose timeline plays the forecasts (metres)
///   .safetensors  `prediction` [B, T, 2] in each scene's frame (metres, relative to the
///                 target's last observed position), with the batch's metadata
///
/// Models (--model, comma-separated, one or more): mtft (the weights of --weights, or the
/// default model of the preset: models/PRESET.safetensors), cv, kf-cv, kf-ca (physics
/// baselines, no weights), or NAME=FILE for other weights (e.g. m-tf=ablation.safetensors);
/// NAME=A+B+... averages the forecasts of several weight files (an ensemble).
///
/// Exit codes: 0 success; 1 an error (unreadable or malformed input, weights missing or
/// not matching the input, output not writable), named with its file; 2 a usage error;
/// 3 no scene could be built from the input (nothing is written).
///
/// Examples:
///   mtft predict -i fixtures/logs/argoverse1/1.csv --at end -o forecast.csv --plot f.svg
///   mtft predict -i tracks.mcap --stride 5 -o forecasts.mcap --weights model.safetensors
///   mtft predict -i fixtures/logs/argoverse1 --targets dataset -m mtft,kf-cv -o replay.csv
///   mtft predict -i 01_tracks.csv -o p.json --model cv,kf-ca --plot p.svg --plot-targets 1,7
#[derive(Debug, clap::Args)]
#[command(verbatim_doc_comment)]
pub struct Args {
    /// Track logs, folders of logs, or batch files.
    #[arg(long, short = 'i', value_name = "PATH", required = true, num_args = 1..)]
    pub input: Vec<PathBuf>,
    /// Output file: .csv, .json, .mcap or .safetensors (written whole or not at all);
    /// `-` writes CSV to stdout.
    #[arg(long, short = 'o', value_name = "FILE")]
    pub output: PathBuf,
    #[command(flatten)]
    pub weights: ModelArgs,
    /// One forward pass per forecast: a model file's network without the mirror
    /// averaging it may record (the mean over the scene and its mirror image, twice the
    /// cost), an ensemble file's first network alone; faster, a little less accurate.
    #[arg(long)]
    pub single_pass: bool,
    /// Models: mtft, cv, kf-cv, kf-ca, NAME=FILE or NAME=A+B (an ensemble), comma-separated.
    #[arg(
        long = "model",
        short = 'm',
        value_name = "MODEL",
        default_value = "mtft"
    )]
    pub models: Vec<String>,
    /// Unit of positions in CSV and JSON: log (the log's own: ft for NGSIM), m or ft.
    #[arg(long, value_name = "UNIT", default_value = "log", value_parser = ["log", "m", "ft"])]
    pub units: String,
    /// Also draw the predictions as an SVG file (`-`: to stdout, when --output is a file).
    #[arg(long, value_name = "FILE.svg")]
    pub plot: Option<PathBuf>,
    /// Target ids to plot (default: the first scenes).
    #[arg(long, value_name = "IDS", value_delimiter = ',')]
    pub plot_targets: Vec<String>,
    /// At most this many panels in the plot.
    #[arg(long, value_name = "N", default_value_t = 12)]
    pub plot_max: usize,
    /// Prediction times instead of every --stride steps: seconds on the log's clock, or
    /// `end` (each log's last timestamp), comma-separated.
    #[arg(long, value_name = "TIMES", value_delimiter = ',')]
    pub at: Vec<PredictionTime>,
    /// Whether a target needs its whole future in the log: optional (a forecast; default
    /// with --targets all or ids) or required (default with dataset, auto, incomplete).
    #[arg(long, value_name = "RULE")]
    pub future: Option<FutureRule>,
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Print nothing but errors (no progress, no summary).
    #[arg(long, short = 'q')]
    pub quiet: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum OutputKind {
    Csv,
    Json,
    Mcap,
    Safetensors,
}

impl OutputKind {
    fn of(path: &Path) -> Result<Self> {
        if path.as_os_str() == "-" {
            return Ok(OutputKind::Csv);
        }
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        Ok(match ext.as_deref() {
            Some("csv") => OutputKind::Csv,
            Some("json") => OutputKind::Json,
            Some("mcap") => OutputKind::Mcap,
            Some("safetensors") => OutputKind::Safetensors,
            // A device or FIFO without an extension (/dev/null, /dev/stdout) takes CSV, as `-`.
            _ if std::fs::metadata(path).is_ok_and(|m| !m.is_file() && !m.is_dir()) => {
                OutputKind::Csv
            }
            _ => bail!(
                "{}: cannot tell the output format from the extension: use .csv, .json, .mcap or .safetensors",
                path.display()
            ),
        })
    }
}

/// The scenes of the run, as one batch with the builder's metadata.
struct Loaded {
    batch: Batch,
    recordings: Vec<Recording>,
    unit: Unit,
    name: String,
    summary: String,
    warnings: Vec<String>,
}

pub fn run(args: Args) -> Result<()> {
    let start = Instant::now();
    let specs = inputs::parse_models(&args.models)?;
    let kind = OutputKind::of(&args.output).map_err(inputs::usage)?;
    check_paths(&args, &specs)?;
    let read = args.scene.read_options();
    let mut classified: Option<Inputs> = None;
    let resolved = inputs::resolve(&specs, &args.weights, args.single_pass, || {
        inputs::input_preset(&args.input, args.scene.format, &read, &mut classified)
    })?;
    if kind == OutputKind::Safetensors && specs.len() != 1 {
        bail!(
            "{}: a safetensors output holds one model's predictions; give one --model",
            args.output.display()
        );
    }
    let classified = match classified {
        Some(c) => c,
        None => sniff::classify(&args.input, args.scene.format)?,
    };
    let preset = resolved.preset;
    let (l, t) = (resolved.history_len, resolved.future_len);
    let loaded = match classified {
        Inputs::Batches(files) => {
            if files.len() != 1 && kind == OutputKind::Safetensors {
                bail!(
                    "a safetensors output takes one input batch file, not {}",
                    files.len()
                );
            }
            let mut batches = Vec::new();
            for f in &files {
                let b = Batch::read(f)?;
                let expected = resolved
                    .predictors
                    .iter()
                    .find_map(|m| m.model())
                    .map(|m| m.config().preset)
                    .unwrap_or(preset);
                let other = b
                    .incompatible_preset(expected)
                    .with_context(|| format!("reading {}", f.display()))?;
                if let Some(p) = other {
                    bail!("{} was prepared for the {p} preset, but the weights are a {expected} model", f.display());
                }
                if b.history_len != l {
                    bail!(
                        "{}: the batch has {} history steps, the {preset} models expect {l}",
                        f.display(),
                        b.history_len
                    );
                }
                batches.push(b);
            }
            let scenes: usize = batches.iter().map(Batch::num_scenes).sum();
            if scenes == 0 {
                return Err(inputs::Exit::no_scenes("no scene: the batch files hold none").into());
            }
            let batch = if batches.len() == 1 {
                batches.pop().context("one batch")?
            } else {
                let mut metas = Vec::new();
                for (b, f) in batches.iter().zip(&files) {
                    metas.push(
                        SceneMeta::of(b, &inputs::stem(f))
                            .with_context(|| format!("reading {}", f.display()))?,
                    );
                }
                output::concat_with_metadata(batches, &metas)
                    .context("concatenating the batch files")?
            };
            Loaded {
                summary: format!(
                    "{} ({} vehicles) from {}",
                    inputs::plural(scenes, "scene"),
                    batch.num_rows(),
                    inputs::plural(files.len(), "batch file")
                ),
                batch,
                recordings: Vec::new(),
                unit: Unit::Metres,
                name: inputs::stem(&files[0]),
                warnings: Vec::new(),
            }
        }
        Inputs::Logs(logs) => {
            let mut build = args.scene.build_options(preset, l, t, TargetRule::All)?;
            build.future = args.future.unwrap_or(match build.targets {
                TargetRule::All | TargetRule::Ids(_) => FutureRule::Optional,
                _ => FutureRule::Required,
            });
            inputs::check_future_rule(&build)?;
            build.at = args.at.clone();
            let (unit, unit_warning) = inputs::log_unit(&logs, &read);
            let bar = inputs::progress(logs.len() as u64, "reading", args.quiet);
            let keep = kind == OutputKind::Mcap;
            let mut scenes = Vec::new();
            let mut recordings = Vec::new();
            let stats = inputs::for_each_log(&logs, &build, &read, &bar, |_, loaded| {
                if keep {
                    recordings.extend(loaded.recordings);
                }
                scenes.extend(loaded.scenes.into_iter().flatten());
                Ok(())
            })?;
            bar.finish_and_clear();
            let formats = load::formats(&logs);
            let batch = scene::to_batch(&scenes, &build, "predict");
            let mut warnings = stats.warnings;
            warnings.extend(unit_warning);
            let tracks = if build.future == FutureRule::Optional {
                format!(
                    "; tracks: {} seen, {} predicted",
                    stats.build.tracks, stats.build.target_tracks
                )
            } else {
                String::new()
            };
            Loaded {
                summary: format!(
                    "{} at {} from {} ({}, {}, {preset} preset){tracks}; skipped: {}",
                    inputs::plural(scenes.len(), "scene"),
                    inputs::plural(distinct_times(&scenes), "prediction time"),
                    inputs::plural(logs.len(), "input"),
                    formats.join(", "),
                    inputs::plural(stats.build.recordings as usize, "recording"),
                    inputs::skipped(&stats.build, &stats.read)
                ),
                batch,
                recordings,
                unit,
                name: String::new(),
                warnings,
            }
        }
    };
    let future_len = if resolved.predictors.iter().any(|p| p.model().is_some())
        || loaded.batch.future_len == 0
    {
        t
    } else {
        loaded.batch.future_len
    };
    let b = loaded.batch.num_scenes();
    let bar = inputs::progress(
        (resolved.predictors.len() * b) as u64,
        "predicting",
        args.quiet,
    );
    let mut outputs = Vec::with_capacity(resolved.predictors.len());
    for (i, p) in resolved.predictors.iter().enumerate() {
        bar.set_message(p.name().to_string());
        let pred = p
            .predict_with_progress(&loaded.batch, future_len, &mut |done, _| {
                bar.set_position((i * b + done) as u64)
            })
            .with_context(|| format!("predicting with `{}`", p.name()))?;
        outputs.push((p.name().to_string(), pred));
    }
    bar.finish_and_clear();
    let mut predictions = Predictions::from_batch(
        &loaded.batch,
        &outputs,
        preset.rate_hz(),
        &loaded.name,
        args.plot.is_some(),
    )?;
    if predictions.preset.is_empty() {
        predictions.preset = preset.to_string();
    }
    predictions.unit = match args.units.as_str() {
        "m" => Unit::Metres,
        "ft" => Unit::Feet,
        _ => loaded.unit,
    };
    let out = &args.output;
    match kind {
        OutputKind::Csv => inputs::write_output(out, predictions.to_csv().as_bytes())?,
        OutputKind::Json => inputs::write_output(out, predictions.to_json().as_bytes())?,
        OutputKind::Mcap => {
            let bytes = predictions.to_mcap(&loaded.recordings)?;
            inputs::write_output(out, &bytes)?;
        }
        OutputKind::Safetensors => {
            let mut metadata = loaded.batch.metadata.clone();
            metadata.insert(batch::PRESET_KEY.into(), preset.to_string());
            let variant = resolved.predictors[0].model().map_or_else(
                || resolved.predictors[0].name().to_string(),
                |m| m.config().variant.to_string(),
            );
            metadata.insert("mtft.variant".into(), variant);
            metadata.insert(
                "mtft.model".into(),
                resolved.predictors[0].name().to_string(),
            );
            batch::write_prediction(out, &outputs[0].1, future_len, &metadata)
                .with_context(|| format!("writing {}", out.display()))?;
        }
    }
    if let Some(svg_path) = &args.plot {
        let opts = PlotOptions {
            targets: args.plot_targets.clone(),
            max_panels: args.plot_max,
            ..PlotOptions::default()
        };
        // Without chosen targets, the forecast of each recording's last prediction time.
        let latest;
        let shown = if args.plot_targets.is_empty() {
            latest = predictions.at_last_times();
            &latest
        } else {
            &predictions
        };
        let svg =
            plot::svg(shown, &opts).with_context(|| format!("plotting {}", svg_path.display()))?;
        inputs::write_output(svg_path, svg.as_bytes())?;
    }
    if !args.quiet {
        for w in &loaded.warnings {
            eprintln!("warning: {}", mtft_core::error::printable(w));
        }
        let models: Vec<&str> = resolved.predictors.iter().map(|p| p.name()).collect();
        let dest = if out.as_os_str() == "-" {
            "stdout".to_string()
        } else {
            out.display().to_string()
        };
        eprintln!(
            "predicted {} in {}; models {}; {} -> {dest}{} ({})",
            inputs::plural(predictions.num_targets(), "target"),
            loaded.summary,
            models.join(", "),
            inputs::elapsed(start.elapsed()),
            args.plot
                .as_ref()
                .map(|p| match p.as_os_str() == "-" {
                    true => ", stdout".to_string(),
                    false => format!(", {}", p.display()),
                })
                .unwrap_or_default(),
            match kind {
                OutputKind::Mcap => "m".to_string(),
                OutputKind::Safetensors => "m, scene frames".to_string(),
                _ => predictions.unit.to_string(),
            }
        );
    }
    Ok(())
}

/// Distinct (recording, prediction time) pairs.
fn distinct_times(scenes: &[scene::Scene]) -> usize {
    let mut seen: Vec<(&str, u64)> = scenes
        .iter()
        .map(|s| (s.recording.as_str(), s.time.to_bits()))
        .collect();
    seen.sort_unstable();
    seen.dedup();
    seen.len()
}

/// The outputs may replace neither an input nor each other.
fn check_paths(args: &Args, specs: &[inputs::ModelSpec]) -> Result<()> {
    let mut ins: Vec<&Path> = args.input.iter().map(PathBuf::as_path).collect();
    ins.extend(args.weights.weights.as_deref());
    ins.extend(specs.iter().flat_map(|s| match s {
        inputs::ModelSpec::Named(_, files) => files.as_slice(),
        _ => &[],
    }).map(PathBuf::as_path));
    if args.output.as_os_str() == "-" && args.plot.as_deref() == Some(Path::new("-")) {
        return Err(inputs::Exit::usage(
            "--plot -: stdout already takes the --output CSV; give the plot a file name",
        )
        .into());
    }
    let mut outs = vec![("--output", args.output.as_path())];
    outs.extend(args.plot.as_deref().map(|p| ("--plot", p)));
    inputs::check_outputs(&ins, &outs)
}
