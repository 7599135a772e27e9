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

use std::fmt;
use std::path::PathBuf;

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
    let (recordings, warning) = read_input_lenient(input, read)?;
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
    for (g, chunk) in inputs.chunks(group).enumerate() {
        let loaded: Vec<Result<Loaded, LoadError>> = if group == 1 {
            chunk.iter().map(|i| load_input(i, read, build)).collect()
        } else {
            chunk
                .par_iter()
                .map(|i| load_input(i, read, build))
                .collect()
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
            stats.read.add(&l.read);
            stats.build.add(&l.build);
            stats.warnings.extend(l.warning.clone());
            each(g * group + k, input, l)?;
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

/// Every input the paths stand for (a folder: its logs), in order.
pub fn discover_all(paths: &[PathBuf], format: Option<Format>) -> DataResult<Vec<Input>> {
    let mut inputs = Vec::new();
    for p in paths {
        inputs.extend(discover(p, format)?);
    }
    Ok(inputs)
}

/// The formats of the inputs, sorted, each once.
pub fn formats(inputs: &[Input]) -> Vec<&'static str> {
    let mut f: Vec<&'static str> = inputs.iter().map(|i| i.format.name()).collect();
    f.sort_unstable();
    f.dedup();
    f
}
