//! What `mtft predict` and `mtft eval` share: model flags and the default weights,
//! scene-builder flags, reading logs or batch files, progress bars and summaries.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use mtft_core::baselines::BaselineKind;
use mtft_core::data::load::{self, LoadError, LoadStats, Loaded, Pace};
use mtft_core::data::scene::{BuildOptions, BuildStats, NeighbourRule, TargetRule};
use mtft_core::data::{self, Format, Input, LengthUnit, ReadOptions, ReadStats};
use mtft_core::eval::Predictor;
use mtft_core::output::Unit;
use mtft_core::sniff::{self, Inputs};
use mtft_core::{default_weights, Batch, Config, Mtft, Preset};

use super::prepare::CsvArgs;
use super::ModelArgs;

/// An error that ends the run with an exit code of its own (printed like any other).
#[derive(Debug)]
pub struct Exit {
    pub code: u8,
    pub message: String,
}

impl Exit {
    /// A usage error found by a command's own checks (a bad flag value, an output that
    /// is one of the inputs, a time outside the log): 2, the code of clap's own.
    pub fn usage(message: impl Into<String>) -> Self {
        Exit {
            code: 2,
            message: message.into(),
        }
    }

    /// Nothing could be predicted or evaluated: no scene in the input. Exit code 3.
    pub fn no_scenes(message: impl Into<String>) -> Self {
        Exit {
            code: 3,
            message: message.into(),
        }
    }
}

impl std::fmt::Display for Exit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for Exit {}

/// The exit codes of every command, for their --help.
pub const EXIT_CODES: &str = "Exit codes: 0 success; 1 an error (named file, line, tensor or \
value); 2 a usage error (found before anything is read); 3 no scene could be built \
(predict, eval, prepare).";

/// Marks an error as a usage error (its whole message kept).
pub fn usage(e: anyhow::Error) -> anyhow::Error {
    Exit::usage(format!("{e:#}")).into()
}

/// How scenes are cut from logs (the options of `mtft prepare`).
#[derive(Debug, clap::Args)]
pub struct SceneArgs {
    /// Force the reader: csv, highd, ngsim, argoverse, interaction or mcap (default: detected).
    #[arg(long, value_name = "FORMAT")]
    pub format: Option<Format>,
    /// Targets: auto (the dataset's own, else all), dataset, all, incomplete, or track
    /// ids as ids:ID,ID,... (a comma list or a single number also works without `ids:`;
    /// any other word is taken for a rule). Default: all for `mtft predict`, auto for
    /// `mtft eval`.
    #[arg(long, value_name = "RULE")]
    pub targets: Option<TargetRule>,
    #[command(flatten)]
    pub rules: SceneRules,
    /// Grid steps between prediction times (default: one second's worth).
    #[arg(long, value_name = "STEPS")]
    pub stride: Option<usize>,
    /// Skip and count malformed rows (and read a damaged MCAP up to the damage).
    #[arg(long)]
    pub skip_bad_rows: bool,
    #[command(flatten)]
    pub csv: CsvArgs,
}

/// How a scene is built around a target at a prediction time (shared with `mtft stream`).
#[derive(Debug, clap::Args)]
pub struct SceneRules {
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
    /// Observed history steps a target needs in its window (default: all L when the
    /// future is required, 1 for a forecast).
    #[arg(long, value_name = "N")]
    pub min_history: Option<usize>,
    /// Resampling: how far (s) a sample may be from a grid step it stands for alone.
    #[arg(long, value_name = "SECONDS")]
    pub tolerance: Option<f64>,
    /// Resampling: the longest gap (s) between samples that is interpolated over.
    #[arg(long, value_name = "SECONDS")]
    pub max_gap: Option<f64>,
}

impl SceneRules {
    /// The builder's options of these flags (targets: the builder's default).
    pub fn build_options(
        &self,
        preset: Preset,
        history_len: usize,
        future_len: usize,
    ) -> Result<BuildOptions> {
        let mut b = BuildOptions::new(preset);
        b.history_len = history_len;
        b.future_len = future_len;
        b.neighbours = self.neighbours;
        b.max_neighbours = self.max_neighbours;
        b.radius = self.radius;
        b.longitudinal_range = self.longitudinal_range;
        b.lane_width = self.lane_width;
        b.min_history = self.min_history;
        b.tolerance = self.tolerance;
        b.max_gap = self.max_gap;
        b.validate()
            .map_err(|e| Exit::usage(format!("invalid scene options: {e}")))?;
        Ok(b)
    }
}

impl SceneArgs {
    pub fn read_options(&self) -> ReadOptions {
        ReadOptions {
            skip_bad_rows: self.skip_bad_rows,
            layout: self.csv.layout(),
        }
    }

    /// The builder's options; `targets`: the command's default target rule.
    pub fn build_options(
        &self,
        preset: Preset,
        history_len: usize,
        future_len: usize,
        targets: TargetRule,
    ) -> Result<BuildOptions> {
        let mut b = self.rules.build_options(preset, history_len, future_len)?;
        b.targets = self.targets.clone().unwrap_or(targets);
        b.stride = self.stride;
        // Again with the stride, which the shared rules leave out.
        b.validate()
            .map_err(|e| Exit::usage(format!("invalid scene options: {e}")))?;
        Ok(b)
    }
}

/// `--future optional` with a rule that selects targets by their future (incomplete,
/// challenging) is a usage error: those rules need the whole future to judge a track.
pub fn check_future_rule(build: &BuildOptions) -> Result<()> {
    let rule = build.target_rule(false);
    if build.future == data::scene::FutureRule::Optional
        && matches!(rule, TargetRule::Incomplete | TargetRule::Challenging)
    {
        return Err(Exit::usage(format!(
            "--future optional: the {rule} rule needs complete futures"
        ))
        .into());
    }
    Ok(())
}

/// One `--model` entry.
#[derive(Clone, Debug, PartialEq)]
pub enum ModelSpec {
    /// `mtft`: the weights of --weights, or the default model of the preset.
    Mtft,
    Baseline(BaselineKind),
    /// `NAME=FILE`: weights from FILE (any variant), labelled NAME; `NAME=A+B+...`: the
    /// mean forecast of several weight files (an ensemble).
    Named(String, Vec<PathBuf>),
}

impl ModelSpec {
    pub fn name(&self) -> String {
        match self {
            ModelSpec::Mtft => "mtft".into(),
            ModelSpec::Baseline(k) => k.name().into(),
            ModelSpec::Named(n, _) => n.clone(),
        }
    }
}

/// Parses `--model` values: comma lists of `mtft`, `cv`, `kf-cv`, `kf-ca`, `NAME=FILE`.
/// A bad value is a usage error.
pub fn parse_models(values: &[String]) -> Result<Vec<ModelSpec>> {
    model_specs(values).map_err(usage)
}

fn model_specs(values: &[String]) -> Result<Vec<ModelSpec>> {
    let mut out: Vec<ModelSpec> = Vec::new();
    for v in values {
        for item in v.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let spec = match item.split_once('=') {
                Some((name, file)) => {
                    let name = name.trim();
                    if name.is_empty() || file.trim().is_empty() {
                        bail!("--model `{item}`: expected NAME=FILE");
                    }
                    ModelSpec::Named(name.to_string(), weight_files(file.trim())?)
                }
                None if item.eq_ignore_ascii_case("mtft") => ModelSpec::Mtft,
                None => match item.parse::<BaselineKind>() {
                    Ok(k) => ModelSpec::Baseline(k),
                    Err(_) => bail!(
                        "--model `{item}`: expected mtft, cv, kf-cv, kf-ca, or NAME=FILE for other weights (e.g. m-tf=ablation.safetensors)"
                    ),
                },
            };
            if out.iter().any(|o| o.name() == spec.name()) {
                bail!("--model: `{}` is given twice", spec.name());
            }
            out.push(spec);
        }
    }
    if out.is_empty() {
        bail!("--model: no model given");
    }
    Ok(out)
}

/// The files of `FILE` or `A+B+...`: a `+` joins the members of an ensemble, unless
/// the whole text names an existing file.
fn weight_files(text: &str) -> Result<Vec<PathBuf>> {
    if !text.contains('+') || Path::new(text).exists() {
        return Ok(vec![PathBuf::from(text)]);
    }
    let files: Vec<PathBuf> = text.split('+').map(|f| PathBuf::from(f.trim())).collect();
    if files.iter().any(|f| f.as_os_str().is_empty()) {
        bail!("--model `{text}`: expected FILE+FILE+... (an empty file name)");
    }
    Ok(files)
}

/// Sorts the inputs (kept in `classified`) and the preset they call for: the logs'
/// (core `data::preset`), or the one the first batch file records.
pub fn input_preset(
    paths: &[PathBuf],
    format: Option<Format>,
    read: &ReadOptions,
    classified: &mut Option<Inputs>,
) -> Result<Preset> {
    let i = sniff::classify(paths, format)?;
    let p = match &i {
        Inputs::Logs(logs) => data::preset::of_inputs(logs, read)?,
        Inputs::Batches(files) => match batch_preset(&files[0])? {
            Some(p) => p,
            None => bail!("{} records no preset: give --preset", files[0].display()),
        },
    };
    *classified = Some(i);
    Ok(p)
}

/// Unit of the logs' positions: feet when every input is NGSIM (or a generic CSV read
/// with --length-unit ft), else metres.
pub fn log_unit(inputs: &[Input], read: &ReadOptions) -> (Unit, Option<String>) {
    let feet: Vec<bool> = inputs
        .iter()
        .map(|i| {
            i.format == Format::Ngsim
                || (i.format == Format::Csv && read.layout.length_unit == LengthUnit::Feet)
        })
        .collect();
    if feet.iter().all(|&f| f) {
        (Unit::Feet, None)
    } else if feet.iter().any(|&f| f) {
        (
            Unit::Metres,
            Some("inputs mix feet and metres: positions are written in metres".into()),
        )
    } else {
        (Unit::Metres, None)
    }
}

/// Folders searched for `PRESET.safetensors`, in order (core `default_weights`, with the
/// folders beside this program).
pub fn model_dirs() -> Vec<PathBuf> {
    let installed = std::env::current_exe()
        .map(|exe| default_weights::beside_program(&exe))
        .unwrap_or_default();
    default_weights::search_dirs(installed)
}

/// The default weights of a preset, or an error saying which are needed and how to get them.
pub fn default_weights(preset: Preset) -> Result<PathBuf> {
    let name = default_weights::file_name(preset);
    let dirs = model_dirs();
    if let Some(p) = default_weights::find(preset, &dirs) {
        return Ok(p);
    }
    let searched = dirs
        .iter()
        .map(|d| tidy(d).display().to_string())
        .collect::<Vec<_>>()
        .join(", ");
    // The repository's models/ holds trained argoverse and iargoverse defaults (keep this
    // in step with it); the other presets need weights of one's own.
    let shipped = match preset {
        Preset::Argoverse | Preset::Iargoverse => format!(
            "A trained {preset} model ships with mtft as models/{name} in the repository, but it is in none of those places."
        ),
        _ => format!(
            "No trained {preset} model ships with mtft (trained ones ship for argoverse and iargoverse)."
        ),
    };
    bail!(
        "no weights for the {preset} preset: give --weights FILE, or put {name} in one of: {searched} (or set MTFT_MODELS). \
         {shipped} Train one (`mtft prepare LOGS --preset {preset} -o prepared/` then `mtft train --data prepared/ -o models/{name}`), \
         or import the authors' checkpoint (`mtft import FMSTF.pth --preset {preset} -o models/{name}`). \
         Without a model, --model cv (or kf-cv, kf-ca) predicts with a physics baseline."
    )
}

/// `a/b/../c` -> `a/c` (lexically, for messages).
fn tidy(p: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            std::path::Component::ParentDir if out.file_name().is_some() => {
                out.pop();
            }
            std::path::Component::CurDir => {}
            c => out.push(c),
        }
    }
    out
}

/// `1 input`, `2 inputs`.
pub fn plural(n: usize, what: &str) -> String {
    if n == 1 {
        format!("1 {what}")
    } else {
        format!("{n} {what}s")
    }
}

/// Loads weights, naming the file in the error.
pub fn load(path: &Path, args: &ModelArgs) -> Result<Mtft> {
    load_as(path, args, args.preset)
}

fn load_as(path: &Path, args: &ModelArgs, preset: Option<Preset>) -> Result<Mtft> {
    Mtft::load(path, &args.options_with(preset))
        .with_context(|| format!("loading weights {}", path.display()))
}

/// The models of a run, the preset scenes are built with, and their L and T.
#[derive(Debug)]
pub struct Resolved {
    pub predictors: Vec<Predictor>,
    pub preset: Preset,
    pub history_len: usize,
    pub future_len: usize,
}

/// Loads the models of `specs` (each with one forward pass a forecast when
/// `single_pass`). Weights named on the command line are loaded first, so
/// their errors come before any input is read; `input_preset` is called (once) only when
/// no flag or weight file fixes the preset, or for a `.pth` checkpoint without --preset.
pub fn resolve(
    specs: &[ModelSpec],
    args: &ModelArgs,
    single_pass: bool,
    input_preset: impl FnOnce() -> Result<Preset>,
) -> Result<Resolved> {
    // The input's preset, asked for at most once.
    let mut ask = Some(input_preset);
    let mut from_input: Option<Preset> = None;
    let mut input = move || -> Result<Preset> {
        if let Some(f) = ask.take() {
            from_input = Some(f()?);
        }
        from_input.context("the input's preset")
    };
    // Each loaded file with the index of its spec (an ensemble's members share one)
    // and its label in messages.
    let mut loaded: Vec<(usize, String, Mtft)> = Vec::new();
    for (i, s) in specs.iter().enumerate() {
        let paths: Vec<&Path> = match s {
            ModelSpec::Mtft => args.weights.as_deref().into_iter().collect(),
            ModelSpec::Named(_, w) => w.iter().map(PathBuf::as_path).collect(),
            ModelSpec::Baseline(_) => Vec::new(),
        };
        let ensemble = paths.len() > 1;
        for path in paths {
            // A .pth checkpoint without --preset takes the input's.
            let preset = match args.preset {
                None if sniff::is_pth(path) && std::fs::metadata(path).is_ok() => Some(input()?),
                p => p,
            };
            let label = match ensemble {
                true => format!("`{}` ({})", s.name(), path.display()),
                false => format!("`{}`", s.name()),
            };
            loaded.push((i, label, load_as(path, args, preset)?));
        }
    }
    let preset = match (args.preset, loaded.first()) {
        (Some(p), _) => p,
        (None, Some((_, _, m))) => m.config().preset,
        (None, None) => input()?,
    };
    if specs.contains(&ModelSpec::Mtft) && args.weights.is_none() {
        let i = specs
            .iter()
            .position(|s| *s == ModelSpec::Mtft)
            .unwrap_or(0);
        let path = default_weights(preset)?;
        loaded.push((i, "`mtft`".into(), load(&path, args)?));
    }
    loaded.sort_by_key(|(i, _, _)| *i);
    let (history_len, future_len) = match loaded.first() {
        Some((_, _, m)) => (m.config().history_len, m.config().future_len),
        None => {
            let c = Config::preset(preset);
            (c.history_len, c.future_len)
        }
    };
    for (_, label, m) in &loaded {
        let c = m.config();
        if !c.preset.compatible(preset) {
            bail!(
                "model {label} is a {} model ({} Hz), but the scenes are built for the {preset} preset ({} Hz)",
                c.preset,
                c.preset.rate_hz(),
                preset.rate_hz()
            );
        }
        if (c.history_len, c.future_len) != (history_len, future_len) {
            bail!(
                "model {label} has L = {}, T = {}, but {} has L = {history_len}, T = {future_len}",
                c.history_len,
                c.future_len,
                loaded[0].1
            );
        }
    }
    let mut predictors = Vec::with_capacity(specs.len());
    let mut loaded = loaded.into_iter().peekable();
    for (i, s) in specs.iter().enumerate() {
        if let ModelSpec::Baseline(kind) = s {
            predictors.push(Predictor::Baseline {
                kind: *kind,
                rate_hz: preset.rate_hz(),
            });
            continue;
        }
        let mut members = Vec::new();
        while let Some((_, _, m)) = loaded.next_if(|(j, _, _)| *j == i) {
            members.push(if single_pass { m.single_pass() } else { m });
        }
        let name = s.name();
        predictors.push(match members.len() {
            0 => bail!("model `{name}` not loaded"),
            1 => Predictor::Model {
                name,
                model: Box::new(members.remove(0)),
            },
            _ => Predictor::Ensemble {
                name,
                models: members,
            },
        });
    }
    Ok(Resolved {
        predictors,
        preset,
        history_len,
        future_len,
    })
}

/// The preset recorded in a batch file, if any.
pub fn batch_preset(path: &Path) -> Result<Option<Preset>> {
    let b = Batch::read(path)?;
    match b.preset() {
        Some(p) => Ok(Some(
            p.with_context(|| format!("reading {}", path.display()))?,
        )),
        None => Ok(None),
    }
}

/// Reads each log and builds its scenes (core `data::load`), one by one, handing them to
/// `each` in input order. No scene at all exits with 3, an `--at` time outside a log is
/// a usage error.
pub fn for_each_log(
    inputs: &[Input],
    build: &BuildOptions,
    read: &ReadOptions,
    bar: &ProgressBar,
    mut each: impl FnMut(&Input, Loaded) -> Result<()>,
) -> Result<LoadStats> {
    load::for_each(
        inputs,
        read,
        build,
        Pace::SEQUENTIAL,
        &mut |done, _| bar.set_position(done as u64),
        |_, input, loaded| each(input, loaded),
    )
    .map_err(|e| match e.downcast::<LoadError>() {
        Ok(LoadError::NoScene(n)) => {
            bar.finish_and_clear();
            Exit::no_scenes(n.to_string()).into()
        }
        Ok(LoadError::Time { path, message }) => {
            Exit::usage(format!("--at: {}: {message}", path.display())).into()
        }
        Ok(LoadError::Data(d)) => d.into(),
        Err(e) => e,
    })
}

/// Why targets were skipped, for the summary line (empty when none were).
pub fn skipped(b: &BuildStats, read: &ReadStats) -> String {
    let reasons = [
        (
            b.without_dataset_target,
            "recordings without a dataset target (try --targets all)",
        ),
        (
            b.target_unobserved,
            "targets unobserved in the history window",
        ),
        (
            b.future_incomplete,
            "targets whose future runs past the track's end",
        ),
        (b.outside_windows, "tracks observed in no prediction window"),
        (
            b.few_observed,
            "tracks with fewer than --min-history observed steps in every window",
        ),
        (read.bad_rows, "malformed rows"),
    ];
    let parts: Vec<String> = reasons
        .iter()
        .filter(|(n, _)| *n > 0)
        .map(|(n, why)| format!("{n} {why}"))
        .collect();
    if parts.is_empty() {
        "none".into()
    } else {
        parts.join(", ")
    }
}

/// A progress bar on stderr, hidden when stderr is not a terminal or with --quiet.
pub fn progress(len: u64, what: &str, quiet: bool) -> ProgressBar {
    if quiet || !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr());
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg} ({elapsed})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_prefix(what.to_string());
    bar
}

/// Writes `bytes` to `path` whole or not at all; `-` is stdout.
pub fn write_output(path: &Path, bytes: &[u8]) -> Result<()> {
    if path.as_os_str() == "-" {
        return write_stdout(bytes).context("writing stdout");
    }
    mtft_core::batch::write_atomically(path, bytes)
        .with_context(|| format!("writing {}", path.display()))
}

/// Writes `bytes` to stdout; a closed stdout or a closed pipe is an error (the run
/// then exits 1), not a silent loss of the output.
fn write_stdout(bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    if stdout_was_closed() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::BrokenPipe,
            "stdout is closed: nothing can be written to it",
        ));
    }
    let mut out = std::io::stdout().lock();
    out.write_all(bytes)?;
    out.flush()
}

/// Whether descriptor 1 was closed when the program started. Rust's runtime then opens
/// /dev/null read-write in its place (writes would vanish with success); a shell's
/// `> /dev/null` opens it write-only, which is a wish to discard the output.
#[cfg(target_os = "linux")]
fn stdout_was_closed() -> bool {
    let to_null = std::fs::read_link("/proc/self/fd/1").is_ok_and(|p| p == Path::new("/dev/null"));
    let flags = std::fs::read_to_string("/proc/self/fdinfo/1")
        .ok()
        .and_then(|t| {
            t.lines()
                .find_map(|l| l.strip_prefix("flags:"))
                .and_then(|v| u32::from_str_radix(v.trim(), 8).ok())
        });
    // O_ACCMODE == O_RDWR.
    to_null && flags.is_some_and(|f| f & 0o3 == 0o2)
}

#[cfg(not(target_os = "linux"))]
fn stdout_was_closed() -> bool {
    false
}

/// The file stem, for the recording name of a batch file without metadata.
pub fn stem(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// `1.23 s` or `45 ms`.
pub fn elapsed(d: std::time::Duration) -> String {
    let s = d.as_secs_f64();
    if s >= 1.0 {
        format!("{s:.2} s")
    } else {
        format!("{:.0} ms", s * 1e3)
    }
}

/// Refuses, before anything is read, outputs that would replace an input (the same
/// file, also through a link or another spelling of its path; or a log file inside an
/// input folder, which would be read as an input next time) or each other. `-`
/// (stdout), devices and FIFOs are never refused: they are written into, not replaced.
pub fn check_outputs(inputs: &[&Path], outputs: &[(&str, &Path)]) -> Result<()> {
    let same = |a: &Path, b: &Path| match (std::fs::metadata(a), std::fs::metadata(b)) {
        (Ok(x), Ok(y)) => same_file(&x, &y),
        _ => false,
    };
    // A highD recording is read from three files.
    let mut all: Vec<PathBuf> = inputs.iter().map(|p| p.to_path_buf()).collect();
    for p in inputs {
        let name = p.file_name().map(|n| n.to_string_lossy().into_owned());
        if let Some(prefix) = name.as_deref().and_then(|n| n.strip_suffix("_tracks.csv")) {
            all.push(p.with_file_name(format!("{prefix}_tracksMeta.csv")));
            all.push(p.with_file_name(format!("{prefix}_recordingMeta.csv")));
        }
    }
    let mut seen: Vec<(&str, PathBuf)> = Vec::new();
    for &(flag, out) in outputs {
        if out.as_os_str() == "-" {
            continue;
        }
        let meta = std::fs::metadata(out).ok();
        if meta.as_ref().is_some_and(|m| !m.is_file() && !m.is_dir()) {
            continue;
        }
        for input in &all {
            let input = input.as_path();
            let inside = meta.as_ref().is_some_and(|m| m.is_file())
                && std::fs::metadata(input).is_ok_and(|m| m.is_dir())
                && data::readers::detect::is_log_name(out)
                && canonical(out).starts_with(canonical(input));
            if same(out, input) || inside {
                return Err(Exit::usage(format!(
                    "{flag} {}: {} the input {}; give another output path",
                    out.display(),
                    if inside { "is a log inside" } else { "is" },
                    input.display()
                ))
                .into());
            }
        }
        let key = canonical(out);
        if let Some((other, _)) = seen.iter().find(|(_, k)| *k == key) {
            return Err(Exit::usage(format!(
                "{flag} {}: the same file as the {other} output",
                out.display()
            ))
            .into());
        }
        seen.push((flag, key));
    }
    Ok(())
}

#[cfg(unix)]
fn same_file(a: &std::fs::Metadata, b: &std::fs::Metadata) -> bool {
    use std::os::unix::fs::MetadataExt;
    a.dev() == b.dev() && a.ino() == b.ino()
}

#[cfg(not(unix))]
fn same_file(_: &std::fs::Metadata, _: &std::fs::Metadata) -> bool {
    false
}

/// `path` with links resolved, also when the file does not exist yet (its folder's).
fn canonical(path: &Path) -> PathBuf {
    if let Ok(p) = std::fs::canonicalize(path) {
        return p;
    }
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    match (std::fs::canonicalize(dir), path.file_name()) {
        (Ok(d), Some(name)) => d.join(name),
        _ => path.to_path_buf(),
    }
}
