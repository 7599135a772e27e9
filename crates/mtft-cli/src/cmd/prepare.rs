//! `mtft prepare`: track logs (CSV, MCAP) into batch files for training and evaluation.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use mtft_core::data::load::LoadError;
use mtft_core::data::prepare::{prepare, PrepareOptions};
use mtft_core::data::scene::{BuildOptions, FutureRule, NeighbourRule, TargetRule};
use mtft_core::data::split::{Fractions, SplitBy};
use mtft_core::data::{CsvLayout, DataError, Format, LengthUnit, ReadOptions, TimeUnit};
use mtft_core::Preset;

/// Column names and units of generic CSV logs (defaults in `mtft_core::data::readers::generic`).
#[derive(Debug, clap::Args)]
pub struct CsvArgs {
    /// Time column of a generic CSV (default: timestamp, time, t, timestamp_ms, frame, ...).
    #[arg(long, value_name = "NAME")]
    pub time_column: Option<String>,
    /// Track-id column (default: track_id, id, object_id, vehicle_id, agent_id).
    #[arg(long, value_name = "NAME")]
    pub id_column: Option<String>,
    /// x column (default: x, position_x).
    #[arg(long, value_name = "NAME")]
    pub x_column: Option<String>,
    /// y column (default: y, position_y).
    #[arg(long, value_name = "NAME")]
    pub y_column: Option<String>,
    /// Object-type column (default: object_type, type, agent_type, class).
    #[arg(long, value_name = "NAME")]
    pub type_column: Option<String>,
    /// Unit of the time column: s, ms, us, ns or frame (default: from the column's name).
    #[arg(long, value_name = "UNIT")]
    pub time_unit: Option<TimeUnit>,
    /// Frames per second, when the time column counts frames.
    #[arg(long, value_name = "HZ")]
    pub frame_rate: Option<f64>,
    /// Unit of positions and sizes of a generic CSV: m or ft.
    #[arg(long, value_name = "UNIT", default_value = "m")]
    pub length_unit: LengthUnit,
}

impl CsvArgs {
    pub fn layout(&self) -> CsvLayout {
        CsvLayout {
            time_column: self.time_column.clone(),
            id_column: self.id_column.clone(),
            x_column: self.x_column.clone(),
            y_column: self.y_column.clone(),
            type_column: self.type_column.clone(),
            time_unit: self.time_unit,
            frame_rate: self.frame_rate,
            length_unit: self.length_unit,
        }
    }
}

/// Build batch files (train/val/test) from track logs: highD, NGSIM, Argoverse 1,
/// INTERACTION, generic CSV or MCAP, files or folders.
#[derive(Debug, clap::Args)]
#[command(after_help = super::inputs::EXIT_CODES)]
pub struct Args {
    /// Log files or folders (a folder stands for its .csv, .txt and .mcap files).
    #[arg(required = true, value_name = "INPUT")]
    pub inputs: Vec<PathBuf>,
    /// Output folder for the batch files and manifest.json.
    #[arg(long, short = 'o', value_name = "DIR")]
    pub out: PathBuf,
    /// Preset: its rate, history and future lengths (highd, ngsim, argoverse, iargoverse).
    #[arg(long, value_name = "PRESET")]
    pub preset: Preset,
    /// Force the reader: csv, highd, ngsim, argoverse, interaction or mcap (default: detected).
    #[arg(long, value_name = "FORMAT")]
    pub format: Option<Format>,
    /// Targets: auto (incomplete with --preset iargoverse; else the dataset's own, else
    /// all), dataset, all, incomplete, challenging, or ids:ID,ID,...
    ///
    /// incomplete (IArgoverse, the paper's rule): OTHERS tracks (not AGENT/AV/EGO, not
    /// the dataset target) whose L-step history ending at the prediction time misses
    /// some but not all steps (real gaps, no random hiding), whose T future steps are
    /// all observed, and that within the T steps move laterally more than
    /// --min-lateral-m or change longitudinal speed more than --min-speed-change-kmh.
    /// Heading: from the last observed history position back to the earliest observed
    /// one within 5 steps before it (else the previous observed one), which also gives
    /// the speed at the prediction time. Below 1 m/s (stationary) the heading is
    /// undefined: the lateral test is off and future speeds are speed magnitudes; with a
    /// single observed history step the speed change is the range of the future speeds.
    /// Future speeds over 5-step windows. Details: the mtft_core::data::scene docs.
    ///
    /// challenging: the same without the OTHERS and the gap tests: every track with a
    /// complete future that does something hard, complete histories included (hard
    /// cases to train a model for real gaps on, with --hide-pattern leading).
    #[arg(long, value_name = "RULE", default_value = "auto")]
    pub targets: TargetRule,
    /// Neighbour rule: auto (lanes on highway presets, radius otherwise), lanes or radius.
    #[arg(long, value_name = "RULE", default_value = "auto")]
    pub neighbours: NeighbourRule,
    /// At most K neighbours per scene.
    #[arg(long, short = 'k', value_name = "K", default_value_t = 12)]
    pub max_neighbours: usize,
    /// Radius of the radius rule, metres.
    #[arg(long, value_name = "M", default_value_t = 30.0)]
    pub radius: f64,
    /// Longitudinal range of the lanes rule, metres (default 90 ft).
    #[arg(long, value_name = "M", default_value_t = 27.432)]
    pub longitudinal_range: f64,
    /// Lane width used by the lanes rule when the log has no lane ids, metres.
    #[arg(long, value_name = "M", default_value_t = 3.7)]
    pub lane_width: f64,
    /// Grid steps between prediction times (default: one second's worth).
    #[arg(long, value_name = "STEPS")]
    pub stride: Option<usize>,
    /// Observed history steps an `all` target needs (default: all L).
    #[arg(long, value_name = "N")]
    pub min_history: Option<usize>,
    /// incomplete and challenging targets: lateral displacement (m, from the heading line at the
    /// prediction time) a challenging target must exceed within the future.
    #[arg(long, value_name = "M", default_value_t = 5.0)]
    pub min_lateral_m: f64,
    /// incomplete and challenging targets: change of longitudinal speed (km/h, from the speed at the
    /// prediction time) a challenging target must exceed within the future.
    #[arg(long, value_name = "KMH", default_value_t = 20.0)]
    pub min_speed_change_kmh: f64,
    /// History steps L (default: the preset's).
    #[arg(long, value_name = "L")]
    pub history_len: Option<usize>,
    /// Future steps T (default: the preset's).
    #[arg(long, value_name = "T")]
    pub future_len: Option<usize>,
    /// Resampling: how far (s) a sample may be from a grid step it stands for alone
    /// (default: min(step/4, p/2), p = the log's frame period).
    #[arg(long, value_name = "SECONDS")]
    pub tolerance: Option<f64>,
    /// Resampling: the longest gap (s) between samples that is interpolated over
    /// (default: 1.5 p).
    #[arg(long, value_name = "SECONDS")]
    pub max_gap: Option<f64>,
    /// Split fractions train/val/test, or `none` for one `all` file.
    #[arg(long, value_name = "A/B/C", default_value = "70/10/20")]
    pub split: String,
    /// What a split keeps apart: auto (sequence for Argoverse, else vehicle), vehicle, sequence.
    #[arg(long, value_name = "KEY", default_value = "auto")]
    pub split_by: SplitBy,
    /// Seed of the split.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scenes per batch file at most (larger splits are written in shards).
    #[arg(long, value_name = "N", default_value_t = 50_000)]
    pub shard_scenes: usize,
    /// Skip and count malformed rows, read a damaged MCAP up to the damage, and skip
    /// (with a warning) inputs that give nothing usable.
    #[arg(long)]
    pub skip_bad_rows: bool,
    /// Write the missing-share histogram of the selected incomplete targets (the
    /// paper's Fig. 4) to this SVG file (`--targets incomplete` / `--preset iargoverse`).
    #[arg(long, value_name = "FILE.svg")]
    pub plot: Option<PathBuf>,
    /// Whether a target needs its whole future in the log: required (default) or
    /// optional (scenes up to each log's end, the truth kept where the log holds it, as
    /// `future_observed`; `mtft train` masks its loss to those steps, `mtft eval` scores
    /// the known steps).
    #[arg(long, value_name = "RULE", default_value = "required")]
    pub future: FutureRule,
    /// Print nothing but errors.
    #[arg(long, short = 'q')]
    pub quiet: bool,
    #[command(flatten)]
    pub csv: CsvArgs,
}

pub fn run(args: Args) -> Result<()> {
    let start = Instant::now();
    let ins: Vec<&std::path::Path> = args.inputs.iter().map(PathBuf::as_path).collect();
    let outs: Vec<(&str, &std::path::Path)> =
        args.plot.iter().map(|p| ("--plot", p.as_path())).collect();
    super::inputs::check_outputs(&ins, &outs)?;
    let mut build = BuildOptions::new(args.preset);
    if let Some(l) = args.history_len {
        build.history_len = l;
    }
    if let Some(t) = args.future_len {
        build.future_len = t;
    }
    build.targets = args.targets.clone();
    build.neighbours = args.neighbours;
    build.max_neighbours = args.max_neighbours;
    build.radius = args.radius;
    build.longitudinal_range = args.longitudinal_range;
    build.lane_width = args.lane_width;
    build.stride = args.stride;
    build.min_history = args.min_history;
    build.tolerance = args.tolerance;
    build.max_gap = args.max_gap;
    build.min_lateral_m = args.min_lateral_m;
    build.min_speed_change_kmh = args.min_speed_change_kmh;
    build.future = args.future;
    build
        .validate()
        .map_err(|e| super::inputs::Exit::usage(format!("invalid options: {e}")))?;
    let incomplete = match build.targets {
        TargetRule::Incomplete | TargetRule::Challenging => true,
        TargetRule::Auto => args.preset == Preset::Iargoverse,
        _ => false,
    };
    super::inputs::check_future_rule(&build)?;
    if args.plot.is_some() && !incomplete {
        bail!("--plot draws the missing shares of incomplete targets: use it with --preset iargoverse or --targets incomplete");
    }
    let split = if args.split.eq_ignore_ascii_case("none") {
        None
    } else {
        Some(
            args.split
                .parse::<Fractions>()
                .map_err(anyhow::Error::msg)?,
        )
    };
    let opts = PrepareOptions {
        inputs: args.inputs.clone(),
        format: args.format,
        read: ReadOptions {
            skip_bad_rows: args.skip_bad_rows,
            layout: args.csv.layout(),
        },
        build,
        split,
        split_by: args.split_by,
        seed: args.seed,
        out_dir: args.out.clone(),
        shard_scenes: args.shard_scenes,
    };
    let quiet = args.quiet;
    let bar = (!quiet).then(|| {
        let b = indicatif::ProgressBar::new(0);
        b.set_draw_target(indicatif::ProgressDrawTarget::stderr());
        b
    });
    let progress = |done: usize, total: usize| {
        if let Some(b) = &bar {
            b.set_length(total as u64);
            b.set_position(done as u64);
        }
    };
    let report = match prepare(&opts, &progress) {
        Ok(r) => r,
        Err(LoadError::NoScene(n)) => {
            return Err(super::inputs::Exit::no_scenes(n.to_string()).into())
        }
        Err(e) => return Err(DataError::from(e).into()),
    };
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    let sel = &report.build.selection;
    if let Some(path) = &args.plot {
        let labels: Vec<String> = (0..10)
            .map(|i| format!("{}-{}%", i * 10, i * 10 + 10))
            .collect();
        let title = format!(
            "Missing share of the selected incomplete targets ({} tracks examined)",
            sel.examined()
        );
        let svg = mtft_core::output::plot::histogram_svg(
            &title,
            &labels,
            &sel.share_histogram(opts.build.history_len),
        );
        mtft_core::batch::write_atomically(path, svg.as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if !quiet {
        let secs = start.elapsed().as_secs_f64();
        eprintln!(
            "{} inputs ({}), {} rows in {secs:.2} s",
            report.inputs,
            report.formats.join(", "),
            report.rows
        );
        if report.skipped_inputs > 0 {
            eprintln!(
                "{} inputs skipped as unusable (see the warnings below)",
                report.skipped_inputs
            );
        }
        eprintln!(
            "rows: {} skipped as malformed, {} duplicates dropped, {} with NaN/inf/empty coordinates (missing)",
            report.bad_rows, report.duplicates, report.non_finite
        );
        for e in &report.read.bad_row_examples {
            eprintln!("  skipped: {e}");
        }
        let b = &report.build;
        eprintln!(
            "{} recordings, {} tracks, {} prediction times, {} scenes ({} future steps interpolated)",
            b.recordings, b.tracks, b.prediction_times, b.scenes, b.future_filled
        );
        if b.without_dataset_target + b.target_unobserved + b.future_incomplete > 0 {
            eprintln!(
                "dropped: {} recordings without a dataset target, {} targets unobserved in the window, {} futures past the track's end",
                b.without_dataset_target, b.target_unobserved, b.future_incomplete
            );
        }
        if sel.examined() > 0 {
            eprintln!(
                "{} targets: {} selected of {} tracks examined ({} with an undefined heading); rejected: {} not OTHERS, {} history empty, {} history complete, {} future incomplete, {} not challenging (lateral <= {} m and speed change <= {} km/h)",
                opts.build.target_rule(false),
                sel.selected,
                sel.examined(),
                sel.heading_undefined,
                sel.not_others,
                sel.history_empty,
                sel.history_complete,
                sel.future_incomplete,
                sel.not_challenging,
                opts.build.min_lateral_m,
                opts.build.min_speed_change_kmh
            );
            let hist = sel.share_histogram(opts.build.history_len);
            let max = hist.iter().copied().max().unwrap_or(0).max(1);
            eprintln!("missing share of the selected histories:");
            for (i, &c) in hist.iter().enumerate() {
                let pct = 100.0 * c as f64 / sel.selected.max(1) as f64;
                let bar = "#".repeat((c * 50).div_ceil(max) as usize);
                eprintln!(
                    "  {:>3}-{:<3}% {c:>7} {pct:5.1}% {bar}",
                    i * 10,
                    i * 10 + 10
                );
            }
        }
        eprintln!(
            "split by {}: {}",
            report.split_by,
            report
                .scenes
                .iter()
                .map(|(n, c)| format!("{n} {c}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        for f in &report.files {
            eprintln!(
                "  {} ({} scenes, {} rows)",
                f.path.display(),
                f.scenes,
                f.rows
            );
        }
        for w in &report.warnings {
            eprintln!("warning: {}", mtft_core::error::printable(w));
        }
    }
    Ok(())
}
