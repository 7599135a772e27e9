//! From track logs to scenes: the one path that `mtft prepare`, `mtft predict`,
//! `mtft eval` and the Python binding take.
//!
//! Each input is read ([`super::read_input_lenient`]: with
//! [`ReadOptions::skip_bad_rows`] a damaged MCAP gives what came before the damage and a
//! warning), every recording's prediction times are checked against its span, and its
//! scenes are built (resampled to the preset's grid by the builder). The counts of what
//! was read, skipped and dropped, and why, add up over the inputs in [`LoadStats`]; when
//! no input gave a scene the run ends with the typed [`NoScene`], whatever the caller.
//!
//! Inputs are read a group at a time in parallel and handed to the caller in input
//! order, so results never depend on the number of threads and memory holds one group.
//!
//! Recording names are unique within a run ([`recording_bases`], docs/formats.md): a
//! file given twice is read once ([`distinct`]); files of the same stem in different
//! folders are named by the end of their path (`a/1`, `b/1`); a name still shared (two
//! MCAP channels whose `recording` metadata is the same) is an error.

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::scene::{self, BuildOptions, BuildStats, FutureRule, Scene};
use super::{discover, read_input_lenient, DataError, DataResult, Format, Input, ReadOptions};
use super::{ReadStats, Recording};

/// The start of the message when no scene came out of the inputs.
pub const NO_SCENE: &str = "no scene could be built";

/// One input, read and built.
#[derive(Debug)]
pub struct Loaded {
    pub recordings: Vec<Recording>,
    /// `scenes[i]`: the scenes of `recordings[i]`, in builder order.
    pub scenes: Vec<Vec<Scene>>,
    pub read: ReadStats,
    pub build: BuildStats,
    /// Where a damaged MCAP stopped being read (only with `skip_bad_rows`).
    pub warning: Option<String>,
}

impl Loaded {
    /// All scenes, recording after recording.
    pub fn into_scenes(self) -> Vec<Scene> {
        self.scenes.into_iter().flatten().collect()
    }
}

/// The counts of a run over several inputs.
#[derive(Clone, Debug, Default)]
pub struct LoadStats {
    /// Inputs read (skipped ones included).
    pub inputs: usize,
    /// Inputs skipped as unusable ([`Pace::skip_unusable`]).
    pub skipped_inputs: usize,
    pub read: ReadStats,
    pub build: BuildStats,
    /// In input order: damaged MCAPs, skipped inputs.
    pub warnings: Vec<String>,
}

/// No input gave a scene. Holds the counts that say why.
#[derive(Clone, Debug)]
pub struct NoScene {
    /// The first input.
    pub path: PathBuf,
    pub stats: BuildStats,
    pub build: BuildOptions,
}

impl NoScene {
    /// Why no scene came out: with an optional future (forecasts), the observed steps a
    /// target lacked; with a required one, the steps needed and the target rule with the
    /// flags that change it.
    pub fn reason(&self) -> String {
        let (b, o) = (&self.stats, &self.build);
        if b.without_dataset_target > 0 && b.without_dataset_target == b.recordings {
            format!(
                "{} recordings have no dataset target (use --targets all)",
                b.without_dataset_target
            )
        } else if o.future == FutureRule::Optional {
            format!(
                "{} recordings, {} tracks, {} prediction times: no track has {} observed steps in a {}-step window",
                b.recordings,
                b.tracks,
                b.prediction_times,
                o.min_history_steps(),
                o.history_len
            )
        } else {
            format!(
                "{} recordings, {} prediction times: no track has {} history + {} future steps at {} Hz observed, \
                 or none meets the target rule `{}` (see --targets, --min-history)",
                b.recordings,
                b.prediction_times,
                o.history_len,
                o.future_len,
                o.preset.rate_hz(),
                o.targets
            )
        }
    }

    /// The message after the first input's path: [`NO_SCENE`] and the reason.
    fn message(&self) -> String {
        format!("{NO_SCENE}: {}", self.reason())
    }
}

/// The one text of "no scene could be built", whoever reports it (the CLI's commands,
/// the Python binding through [`DataError`]): the first input's path, [`NO_SCENE`], the
/// reason.
impl fmt::Display for NoScene {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.message())
    }
}

/// Why logs gave no scenes.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// An input could not be read or built (names the file, line, column).
    #[error(transparent)]
    Data(#[from] DataError),
    /// A prediction time of [`BuildOptions::at`] lies outside a recording.
    #[error("{}: at: {message}", path.display())]
    Time { path: PathBuf, message: String },
    #[error("{0}")]
    NoScene(Box<NoScene>),
}

impl From<LoadError> for DataError {
    fn from(e: LoadError) -> Self {
        match e {
            LoadError::Data(d) => d,
            LoadError::Time { path, message } => DataError::file(&path, format!("at: {message}")),
            LoadError::NoScene(n) => DataError::file(&n.path, n.message()),
        }
    }
}

/// How a run goes through its inputs.
#[derive(Clone, Copy, Debug)]
pub struct Pace {
    /// Inputs read in parallel before the first of them is handed on (1: one by one on
    /// the calling thread).
    pub group: usize,
    /// An input that cannot be read or built is skipped with a warning instead of
    /// ending the run (`mtft prepare --skip-bad-rows`).
    pub skip_unusable: bool,
}

impl Pace {
    /// One input at a time, on the calling thread.
    pub const SEQUENTIAL: Pace = Pace {
        group: 1,
        skip_unusable: false,
    };
}

/// Reads one input and builds its scenes.
pub fn load_input(
    input: &Input,
    read: &ReadOptions,
    build: &BuildOptions,
) -> Result<Loaded, LoadError> {
    load_named(input, None, read, build)
}

/// [`load_input`], its recordings named from `base` (see [`recording_bases`]) instead
/// of the file's own stem.
fn load_named(
    input: &Input,
    base: Option<&str>,
    read: &ReadOptions,
    build: &BuildOptions,
) -> Result<Loaded, LoadError> {
    let (mut recordings, warning) = read_input_lenient(input, read)?;
    if let Some(base) = base {
        let own = base_name(input);
        for rec in &mut recordings {
            // `1` or `1#location`, not the `10` of an MCAP channel's own name.
            match rec.name.strip_prefix(own.as_str()) {
                Some(rest) if rest.is_empty() || rest.starts_with('#') => {
                    rec.name = format!("{base}{rest}");
                }
                _ => {}
            }
        }
    }
    let mut loaded = Loaded {
        scenes: Vec::with_capacity(recordings.len()),
        recordings: Vec::new(),
        read: ReadStats::default(),
        build: BuildStats::default(),
        warning,
    };
    for rec in &recordings {
        scene::check_times(rec, build).map_err(|message| LoadError::Time {
            path: input.path.clone(),
            message,
        })?;
        loaded.read.add(&rec.stats);
        let (scenes, stats) = scene::build_scenes(rec, build)?;
        loaded.build.add(&stats);
        loaded.scenes.push(scenes);
    }
    loaded.recordings = recordings;
    Ok(loaded)
}

/// What a reader names an input's recordings after: the file stem, or `XX` of highD's
/// `XX_tracks.csv`.
fn base_name(input: &Input) -> String {
    let name = input.path.file_name().map(|n| n.to_string_lossy());
    match name.as_deref().and_then(|n| n.strip_suffix("_tracks.csv")) {
        Some(id) if input.format == Format::Highd => id.to_string(),
        _ => super::stem(&input.path),
    }
}

/// The inputs without repeats: a file given twice (also as another spelling of its
/// path, through a link, or once alone and once in its folder) is read once, where it
/// first comes.
pub fn distinct(inputs: Vec<Input>) -> Vec<Input> {
    let mut seen = std::collections::HashSet::new();
    inputs
        .into_iter()
        .filter(|i| seen.insert(std::fs::canonicalize(&i.path).unwrap_or_else(|_| i.path.clone())))
        .collect()
}

/// Per input, the name its recordings start with when it is not the reader's own
/// ([`base_name`]: the file stem): `None` for a stem no other input has. Inputs of the
/// same stem are named by their last folders (of the absolute path), as few as tell them
/// apart (`a/1`, `b/1`; `x/a/1`, `y/a/1`), then with the file's extension (`d/1.csv`,
/// `d/1.mcap`).
pub fn recording_bases(inputs: &[Input]) -> Vec<Option<String>> {
    let bases: Vec<String> = inputs.iter().map(base_name).collect();
    let mut groups: HashMap<&str, Vec<usize>> = HashMap::new();
    for (i, b) in bases.iter().enumerate() {
        groups.entry(b.as_str()).or_default().push(i);
    }
    let mut out = vec![None; inputs.len()];
    for (base, members) in groups {
        if members.len() < 2 {
            continue;
        }
        let folders: Vec<Vec<String>> = members.iter().map(|&i| folders(&inputs[i].path)).collect();
        let deepest = folders.iter().map(Vec::len).max().unwrap_or(0);
        let label = |k: usize, d: usize, with_ext: bool| {
            let f = &folders[k];
            let mut parts: Vec<String> = f[f.len().saturating_sub(d)..].to_vec();
            parts.push(match with_ext {
                true => inputs[members[k]]
                    .path
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_else(|| base.to_string()),
                false => base.to_string(),
            });
            parts.join("/")
        };
        let mut chosen = None;
        'search: for with_ext in [false, true] {
            for d in 1..=deepest.max(1) {
                let labels: Vec<String> =
                    (0..members.len()).map(|k| label(k, d, with_ext)).collect();
                let mut sorted = labels.clone();
                sorted.sort_unstable();
                sorted.dedup();
                if sorted.len() == labels.len() {
                    chosen = Some(labels);
                    break 'search;
                }
            }
        }
        // Different files whose paths still read alike: their place in the input list.
        let labels = chosen.unwrap_or_else(|| {
            (0..members.len())
                .map(|k| format!("{}~{}", label(k, deepest, true), k + 1))
                .collect()
        });
        for (k, l) in labels.into_iter().enumerate() {
            out[members[k]] = Some(l);
        }
    }
    out
}

/// The folders of `path`, made absolute and with `..` taken back (`mtft.ray` names
/// logs from the same absolute paths).
fn folders(path: &Path) -> Vec<String> {
    use std::path::Component;
    let abs = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
    let mut out: Vec<String> = Vec::new();
    for c in abs.parent().map(Path::components).into_iter().flatten() {
        match c {
            Component::Normal(n) => out.push(n.to_string_lossy().into_owned()),
            Component::ParentDir => {
                out.pop();
            }
            _ => {}
        }
    }
    out
}

/// Loads every input and hands it, with its index, to `each` in input order;
/// `progress(done, total)` follows each group. Ends with [`LoadError::NoScene`] when no
/// scene was built.
pub fn for_each<E: From<LoadError>>(
    inputs: &[Input],
    read: &ReadOptions,
    build: &BuildOptions,
    pace: Pace,
    progress: &mut dyn FnMut(usize, usize),
    mut each: impl FnMut(usize, &Input, Loaded) -> Result<(), E>,
) -> Result<LoadStats, E> {
    let mut stats = LoadStats::default();
    let group = pace.group.max(1);
    let bases = recording_bases(inputs);
    // Recording name -> the input it came from.
    let mut names: HashMap<String, usize> = HashMap::new();
    for (g, chunk) in inputs.chunks(group).enumerate() {
        let first = g * group;
        let load =
            |(k, i): (usize, &Input)| load_named(i, bases[first + k].as_deref(), read, build);
        let loaded: Vec<Result<Loaded, LoadError>> = if group == 1 {
            chunk.iter().enumerate().map(load).collect()
        } else {
            chunk.par_iter().enumerate().map(load).collect()
        };
        for (k, (input, l)) in chunk.iter().zip(loaded).enumerate() {
            stats.inputs += 1;
            let l = match l {
                Ok(l) => l,
                Err(LoadError::Data(e)) if pace.skip_unusable => {
                    stats.skipped_inputs += 1;
                    stats.warnings.push(format!("skipped input: {e}"));
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
            for rec in &l.recordings {
                if let Some(&other) = names.get(&rec.name) {
                    let also = match other == first + k {
                        true => "another recording of this file".to_string(),
                        false => format!("a recording of {}", inputs[other].path.display()),
                    };
                    return Err(LoadError::Data(DataError::file(
                        &input.path,
                        format!(
                            "recording `{}` is also the name of {also}: recording names must be unique \
                             (an MCAP channel's `recording` metadata names its recording)",
                            rec.name
                        ),
                    ))
                    .into());
                }
                names.insert(rec.name.clone(), first + k);
            }
            stats.read.add(&l.read);
            stats.build.add(&l.build);
            stats.warnings.extend(l.warning.clone());
            each(first + k, input, l)?;
        }
        progress(g * group + chunk.len(), inputs.len());
    }
    if stats.build.scenes == 0 {
        return Err(LoadError::NoScene(Box::new(NoScene {
            path: inputs.first().map(|i| i.path.clone()).unwrap_or_default(),
            stats: stats.build.clone(),
            build: build.clone(),
        }))
        .into());
    }
    Ok(stats)
}

/// Every input the paths stand for (a folder: its logs), in order; a file given twice
/// is one input ([`distinct`]).
pub fn discover_all(paths: &[PathBuf], format: Option<Format>) -> DataResult<Vec<Input>> {
    let mut inputs = Vec::new();
    for p in paths {
        inputs.extend(discover(p, format)?);
    }
    Ok(distinct(inputs))
}

/// The formats of the inputs, sorted, each once.
pub fn formats(inputs: &[Input]) -> Vec<&'static str> {
    let mut f: Vec<&'static str> = inputs.iter().map(|i| i.format.name()).collect();
    f.sort_unstable();
    f.dedup();
    f
}
