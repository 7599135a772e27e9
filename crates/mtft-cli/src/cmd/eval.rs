//! `mtft eval`: the paper's protocol on logs or batch files, several models in one table.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use mtft_core::data::masking::{HidePattern, BUCKETS};
use mtft_core::data::origin::Origin;
use mtft_core::data::scene::{self, FutureRule, TargetRule};
use mtft_core::eval::metrics::DEFAULT_MISS_THRESHOLD_M;
use mtft_core::eval::{self, EvalOptions, Evaluator, MaskRule};
use mtft_core::output::SceneMeta;
use mtft_core::sniff::{self, Inputs};
use mtft_core::Batch;

use super::inputs::{self, SceneArgs};
use super::ModelArgs;

/// Evaluate models under the paper's missing-data protocol and print its tables.
///
/// For each row, every scene's target history is copied and steps are hidden (seeded,
/// --seed), every model predicts the same masked scenes, and the errors are accumulated:
///   as observed   the scenes' own gaps only (omit with --no-observed-row)
///   (0,30%] ...   one row per --buckets interval of the target's history
///   last step missing
///                 the masked scenes of all the rows above whose target's last history
///                 step is not observed (hidden or a real gap), pooled: the vehicle's
///                 position at the prediction time is unknown
/// Rules (--rule):
///   released      the released test code: k hidden steps drawn uniformly from
///                 int(L*lo) to int(L*hi)-1 (so its "(0,30%]" row hides 0-20% at L = 15);
///                 real gaps come on top
///   exact         the target's total missing share, real gaps included, lies in (lo, hi];
///                 scenes whose real gaps already exceed hi are left out of that row
/// Patterns (--hide-pattern), which steps the rule hides:
///   uniform       distinct steps drawn uniformly (the release)
///   contiguous    one run of consecutive steps at a uniformly drawn place
///   trailing      the last steps of the history, the prediction time included
///   mix           one of the three per scene, uniformly
/// Origin (--origin), the scenes' frame after hiding:
///   last-observed each scene is re-centred on its target's last observed position (its
///                 neighbours and future with it), as a real gap arrives
///   current       the origin stays at the true position at the prediction time, even
///                 when that step is hidden: the released protocol (with --rule released
///                 --hide-pattern uniform, the release's numbers)
/// Draws (--draws N): every scene is hidden N times in each bucket row, with independent
/// streams of the seed, and the copies pooled; the first draw is the single draw's.
/// Metrics: paper RMSE at 1..N s (cumulative over steps and both coordinates),
/// per-step RMSE at 1..N s (CS-LSTM: Euclidean error at that step), ADE, FDE and MR
/// (FDE > 2 m) over the whole future. 5 Hz presets: 1 s = 5 steps, up to 5 s;
/// 10 Hz: 1 s = 10 steps, up to 3 s.
///
/// Incomplete futures (--future optional, or batch files prepared so): every track with
/// history is a target, and each horizon scores the targets whose truth is known at its
/// last step, over their known steps; the table says how many it scored ("scored").
///
/// Models (--model, comma-separated): mtft (--weights, or the preset's default model),
/// cv, kf-cv, kf-ca (physics baselines: constant velocity; Kalman filters with a
/// constant-velocity or constant-acceleration state that predict through missing steps),
/// and NAME=FILE for other weights, e.g. m-tf=mtf.safetensors,v-tf=vtf.safetensors;
/// NAME=A+B+... averages the forecasts of several weight files (an ensemble).
///
/// The table goes to stdout; --output writes it as CSV or JSON (by extension). The same
/// inputs, options and seed give the same numbers, byte for byte.
///
/// Exit codes: 0 success; 1 an error (named file or value); 2 a usage error;
/// 3 no scene could be built from the input.
///
/// Examples:
///   mtft eval -i fixtures/logs/highd/01_tracks.csv --model cv,kf-cv,kf-ca
///   mtft eval -i prepared/ --weights model.safetensors --rule exact -o table.csv
///   mtft eval -i test.safetensors --predictions theirs.safetensors
///   mtft eval -i fixtures/logs/argoverse1 --targets all --future optional -m kf-cv,kf-ca
#[derive(Debug, clap::Args)]
#[command(verbatim_doc_comment)]
pub struct Args {
    /// Track logs, folders of logs, batch files, or a folder written by `mtft prepare`
    /// (its test split).
    #[arg(long, short = 'i', value_name = "PATH", required = true, num_args = 1..)]
    pub input: Vec<PathBuf>,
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
        default_value = "mtft,cv,kf-cv,kf-ca"
    )]
    pub models: Vec<String>,
    /// Hiding rule: released or exact.
    #[arg(long, value_name = "RULE", default_value = "released")]
    pub rule: MaskRule,
    /// Which steps are hidden: uniform, contiguous, trailing, leading or mix.
    #[arg(long, value_name = "PATTERN", default_value = "uniform")]
    pub hide_pattern: HidePattern,
    /// The scenes' frame after hiding: last-observed or current (the release).
    #[arg(long, value_name = "ORIGIN", default_value = "last-observed")]
    pub origin: Origin,
    /// Seed of the hiding.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Hide each scene this many times in every bucket (independent draws of the seed's
    /// stream) and pool the copies: the rows then average over which steps are hidden,
    /// which on a few hundred scenes moves a row by a point or two. The first draw is
    /// the one of --draws 1 (the default). Costs that many forecasts per bucket.
    #[arg(long, value_name = "N", default_value_t = 1, conflicts_with = "predictions",
          value_parser = clap::value_parser!(u16).range(1..))]
    pub draws: u16,
    /// Missing-rate buckets, percent of the history: LO-HI,LO-HI,... for (LO, HI].
    #[arg(long, value_name = "LIST", default_value = "0-30,30-60,60-90")]
    pub buckets: String,
    /// Leave out the "as observed" row.
    #[arg(long)]
    pub no_observed_row: bool,
    /// Horizons of the RMSE columns, seconds (default: 1, 2, ... up to the whole future).
    #[arg(long, value_name = "S,S,...", value_delimiter = ',')]
    pub horizons: Vec<f64>,
    /// Miss threshold of MR on FDE, metres.
    #[arg(long, value_name = "M", default_value_t = DEFAULT_MISS_THRESHOLD_M)]
    pub miss_threshold: f64,
    /// Whether a target needs its whole future in the log: required (default) or
    /// optional (every track with history at each time; the horizons score the known
    /// steps).
    #[arg(long, value_name = "RULE", default_value = "required")]
    pub future: FutureRule,
    /// Evaluate these predictions (`prediction` [B, T, 2], as written by
    /// `mtft predict -o x.safetensors`) against the one input batch file, as observed.
    #[arg(long, value_name = "FILE")]
    pub predictions: Option<PathBuf>,
    /// Also write the table: .csv or .json (written whole or not at all).
    #[arg(long, short = 'o', value_name = "FILE")]
    pub output: Option<PathBuf>,
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Print only the table (no progress, no summary).
    #[arg(long, short = 'q')]
    pub quiet: bool,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum TableFormat {
    Csv,
    Json,
}

fn table_format(path: &Path) -> Result<TableFormat> {
    match path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("csv") => Ok(TableFormat::Csv),
        Some("json") => Ok(TableFormat::Json),
        _ => bail!(
            "{}: cannot tell the table format from the extension: use .csv or .json",
            path.display()
        ),
    }
}

/// `0-30,30-60` -> `[(0.0, 0.3), (0.3, 0.6)]`.
fn parse_buckets(s: &str) -> Result<Vec<(f64, f64)>> {
    if s.eq_ignore_ascii_case("paper") {
        return Ok(BUCKETS.to_vec());
    }
    if s.eq_ignore_ascii_case("none") {
        return Ok(Vec::new());
    }
    s.split(',')
        .map(str::trim)
        .filter(|x| !x.is_empty())
        .map(|item| {
            let (a, b) = item
                .trim_end_matches('%')
                .split_once('-')
                .with_context(|| {
                    format!("--buckets `{item}`: expected LO-HI in percent, e.g. 0-30")
                })?;
            let lo: f64 = a
                .trim()
                .parse()
                .with_context(|| format!("--buckets `{item}`: `{a}` is not a number"))?;
            let hi: f64 = b
                .trim()
                .parse()
                .with_context(|| format!("--buckets `{item}`: `{b}` is not a number"))?;
            if !(0.0 <= lo && lo < hi && hi < 100.0) {
                bail!("--buckets `{item}`: expected 0 <= LO < HI < 100");
            }
            Ok((lo / 100.0, hi / 100.0))
        })
        .collect()
}

pub fn run(args: Args) -> Result<()> {
    let start = Instant::now();
    let format = args
        .output
        .as_deref()
        .map(table_format)
        .transpose()
        .map_err(inputs::usage)?;
    let buckets = parse_buckets(&args.buckets).map_err(inputs::usage)?;
    if !(args.miss_threshold.is_finite() && args.miss_threshold >= 0.0) {
        return Err(inputs::usage(anyhow::anyhow!(
            "--miss-threshold {}: expected a number of metres >= 0",
            args.miss_threshold
        )));
    }
    let mut ins: Vec<&Path> = args.input.iter().map(PathBuf::as_path).collect();
    ins.extend(args.weights.weights.as_deref());
    ins.extend(args.predictions.as_deref());
    let outs: Vec<(&str, &Path)> = args
        .output
        .iter()
        .map(|o| ("--output", o.as_path()))
        .collect();
    inputs::check_outputs(&ins, &outs)?;
    let read = args.scene.read_options();

    if let Some(pred_path) = &args.predictions {
        return run_fixed(&args, pred_path, format, start);
    }

    let specs = inputs::parse_models(&args.models)?;
    let mut classified: Option<Inputs> = None;
    let resolved = inputs::resolve(&specs, &args.weights, args.single_pass, || {
        inputs::input_preset(&args.input, args.scene.format, &read, &mut classified)
    })?;
    let classified = match classified {
        Some(c) => c,
        None => sniff::classify(&args.input, args.scene.format)?,
    };
    let preset = resolved.preset;
    let rate = preset.rate_hz();
    let (l, t) = (resolved.history_len, resolved.future_len);
    let opts = EvalOptions {
        rule: args.rule,
        pattern: args.hide_pattern,
        origin: args.origin,
        seed: args.seed,
        buckets,
        as_observed: !args.no_observed_row,
        horizons_s: if args.horizons.is_empty() {
            eval::default_horizons(t, rate)
        } else {
            args.horizons.clone()
        },
        miss_threshold_m: args.miss_threshold,
        draws: usize::from(args.draws),
        ..EvalOptions::paper(t, rate)
    };
    for &h in &opts.horizons_s {
        mtft_core::eval::metrics::horizon_steps(h, rate)
            .with_context(|| format!("--horizons {h}"))?;
    }
    let n_models = resolved.predictors.len();
    let mut evaluator = Evaluator::new(opts, resolved.predictors, l, t, rate)?;
    let mut targets: BTreeSet<(String, String)> = BTreeSet::new();
    let (n_inputs, skipped) = match classified {
        Inputs::Logs(logs) => {
            let mut build = args.scene.build_options(preset, l, t, TargetRule::Auto)?;
            build.future = args.future;
            inputs::check_future_rule(&build)?;
            let bar = inputs::progress(logs.len() as u64, "evaluating", args.quiet);
            let stats = inputs::for_each_log(&logs, &build, &read, &bar, |input, loaded| {
                let scenes = loaded.into_scenes();
                if scenes.is_empty() {
                    return Ok(());
                }
                for s in &scenes {
                    targets.insert((s.recording.clone(), s.rows[0].clone()));
                }
                let batch = scene::to_batch(&scenes, &build, "eval");
                add(&mut evaluator, &batch, &bar)
                    .with_context(|| format!("evaluating {}", input.path.display()))
            })?;
            bar.finish_and_clear();
            if !args.quiet {
                for w in &stats.warnings {
                    eprintln!("warning: {}", mtft_core::error::printable(w));
                }
            }
            (logs.len(), inputs::skipped(&stats.build, &stats.read))
        }
        Inputs::Batches(files) => {
            let bar = inputs::progress(files.len() as u64, "evaluating", args.quiet);
            for f in &files {
                let b = Batch::read(f)?;
                check_batch(&b, f, preset, l, t)?;
                let meta = SceneMeta::of(&b, &inputs::stem(f))?;
                targets.extend(meta.recordings.into_iter().zip(meta.target_ids));
                add(&mut evaluator, &b, &bar)
                    .with_context(|| format!("evaluating {}", f.display()))?;
                bar.inc(1);
            }
            bar.finish_and_clear();
            (files.len(), "none".to_string())
        }
    };
    let scenes = evaluator.scenes();
    let mut table = evaluator.finish()?;
    table.preset = Some(preset.to_string());
    table.inputs = args.input.iter().map(|p| p.display().to_string()).collect();
    finish(&args, &table, format)?;
    if !args.quiet {
        eprintln!(
            "evaluated {} ({}) from {}, {} x {}, rule {}, pattern {}, origin {}, seed {}; skipped: {skipped}; {}{}",
            inputs::plural(scenes as usize, "scene"),
            inputs::plural(targets.len(), "target"),
            inputs::plural(n_inputs, "input"),
            inputs::plural(n_models, "model"),
            inputs::plural(table.rows.len() / n_models.max(1), "row"),
            args.rule,
            args.hide_pattern,
            args.origin,
            args.seed,
            inputs::elapsed(start.elapsed()),
            args.output
                .as_ref()
                .map(|p| format!(" -> {}", p.display()))
                .unwrap_or_default()
        );
    }
    Ok(())
}

/// Adds scenes to the evaluator, the bar's message counting those evaluated.
fn add(evaluator: &mut Evaluator, batch: &Batch, bar: &indicatif::ProgressBar) -> Result<()> {
    evaluator.add_with_progress(batch, &mut |done| bar.set_message(format!("{done} scenes")))?;
    Ok(())
}

fn check_batch(
    b: &Batch,
    path: &Path,
    preset: mtft_core::Preset,
    l: usize,
    t: usize,
) -> Result<()> {
    let other = b
        .incompatible_preset(preset)
        .with_context(|| format!("reading {}", path.display()))?;
    if let Some(p) = other {
        bail!(
            "{} was prepared for the {p} preset, but the models are {preset} models",
            path.display()
        );
    }
    if b.future.is_none() {
        bail!(
            "{}: the batch has no ground truth (`future`) to evaluate against",
            path.display()
        );
    }
    if (b.history_len, b.future_len) != (l, t) {
        bail!(
            "{}: the batch has L = {}, T = {}; the models expect L = {l}, T = {t}",
            path.display(),
            b.history_len,
            b.future_len
        );
    }
    Ok(())
}

fn finish(args: &Args, table: &eval::EvalTable, format: Option<TableFormat>) -> Result<()> {
    // Through a locked stdout: a closed pipe is an error main treats as a clean exit.
    std::io::Write::write_all(&mut std::io::stdout().lock(), table.to_text().as_bytes())?;
    if let (Some(path), Some(f)) = (&args.output, format) {
        let text = match f {
            TableFormat::Csv => table.to_csv(),
            TableFormat::Json => table.to_json(),
        };
        inputs::write_output(path, text.as_bytes())?;
    }
    Ok(())
}

/// `--predictions`: someone else's predictions against one batch file.
fn run_fixed(
    args: &Args,
    pred_path: &Path,
    format: Option<TableFormat>,
    start: Instant,
) -> Result<()> {
    let files = match sniff::classify(&args.input, None)? {
        Inputs::Batches(f) if f.len() == 1 => f,
        _ => bail!("--predictions takes exactly one input batch file (with `future`)"),
    };
    let b = Batch::read(&files[0])?;
    let preset = match (args.weights.preset, b.preset()) {
        (Some(p), _) => p,
        (None, Some(p)) => p.with_context(|| format!("reading {}", files[0].display()))?,
        (None, None) => bail!(
            "{} records no preset (its rate fixes the horizons): give --preset",
            files[0].display()
        ),
    };
    let (pred, t) = mtft_core::batch::read_prediction(pred_path)?;
    if b.future.is_none() {
        bail!(
            "{}: the batch has no ground truth (`future`) to evaluate against",
            files[0].display()
        );
    }
    if t != b.future_len || pred.len() != b.num_scenes() * t * 2 {
        bail!(
            "{}: prediction has {} scenes of {t} steps; {} has {} scenes of {}",
            pred_path.display(),
            pred.len() / (2 * t.max(1)),
            files[0].display(),
            b.num_scenes(),
            b.future_len
        );
    }
    let rate = preset.rate_hz();
    let opts = EvalOptions {
        rule: args.rule,
        pattern: args.hide_pattern,
        origin: args.origin,
        seed: args.seed,
        horizons_s: if args.horizons.is_empty() {
            eval::default_horizons(t, rate)
        } else {
            args.horizons.clone()
        },
        miss_threshold_m: args.miss_threshold,
        ..EvalOptions::paper(t, rate)
    };
    let name = inputs::stem(pred_path);
    let mut table =
        eval::evaluate_predictions(&b, &name, &pred, &opts, rate).with_context(|| {
            format!(
                "evaluating {} against {}",
                pred_path.display(),
                files[0].display()
            )
        })?;
    table.preset = Some(preset.to_string());
    table.inputs = vec![
        files[0].display().to_string(),
        pred_path.display().to_string(),
    ];
    finish(args, &table, format)?;
    if !args.quiet {
        eprintln!(
            "evaluated {} scenes of {} against {}; {}{}",
            b.num_scenes(),
            pred_path.display(),
            files[0].display(),
            inputs::elapsed(start.elapsed()),
            args.output
                .as_ref()
                .map(|p| format!(" -> {}", p.display()))
                .unwrap_or_default()
        );
    }
    Ok(())
}
