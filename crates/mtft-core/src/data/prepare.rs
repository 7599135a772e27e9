//! `mtft prepare` as a library call: logs in, batch files out.
//!
//! Inputs are discovered ([`super::discover`]), read and built in parallel (rayon, in
//! groups of a few files, so memory holds a few recordings and the scenes waiting to be
//! written, never the whole dataset), and their scenes appended, in input order, to one
//! buffer per split. A buffer that reaches `shard_scenes` is written as
//! `SPLIT-NNNNN.safetensors`; a split that fits in one file is `SPLIT.safetensors`.
//! Split names are `train`, `val`, `test`, or `all` without a split. Every file is
//! written whole or not at all; on an error, the files this run wrote are removed.
//! With `skip_bad_rows`, malformed rows are skipped and counted by the readers, and an
//! input that yields nothing usable at all (empty, no usable track, a damaged MCAP with
//! no message before the damage) is skipped with a warning instead of ending the run.
//! `manifest.json`, written last, lists the files, counts and options, and marks a
//! complete run; stale batch files of an earlier run in the folder are removed.
//!
//! The output is a pure function of the inputs and options: the same input always gives
//! byte-identical files, whatever the number of threads.

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::Serialize;

use super::scene::{self, BuildOptions, BuildStats, Scene};
use super::split::{self, Fractions, SplitBy};
use super::{discover, read_input, DataError, DataResult, Format, Input, ReadOptions, ReadStats};

/// Everything `prepare` needs.
#[derive(Clone, Debug)]
pub struct PrepareOptions {
    pub inputs: Vec<PathBuf>,
    pub format: Option<Format>,
    pub read: ReadOptions,
    pub build: BuildOptions,
    /// `None`: one `all` split.
    pub split: Option<Fractions>,
    pub split_by: SplitBy,
    pub seed: u64,
    pub out_dir: PathBuf,
    /// Scenes per batch file at most.
    pub shard_scenes: usize,
}

impl PrepareOptions {
    pub fn new(inputs: Vec<PathBuf>, out_dir: PathBuf, build: BuildOptions) -> Self {
        PrepareOptions {
            inputs,
            format: None,
            read: ReadOptions::default(),
            build,
            split: Some(Fractions::default()),
            split_by: SplitBy::Auto,
            seed: 0,
            out_dir,
            shard_scenes: 50_000,
        }
    }
}

/// One batch file written.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct OutputFile {
    /// The file's name in the output folder (the manifest lists names, not paths, so that
    /// the folder can move).
    pub file: String,
    #[serde(skip)]
    pub path: PathBuf,
    pub split: String,
    pub scenes: usize,
    pub rows: usize,
}

/// What a run did.
#[derive(Clone, Debug, Serialize)]
pub struct PrepareReport {
    pub inputs: usize,
    /// Inputs skipped as unusable (only with `skip_bad_rows`).
    pub skipped_inputs: usize,
    pub formats: Vec<String>,
    pub split_by: String,
    pub rows: u64,
    pub bad_rows: u64,
    pub duplicates: u64,
    pub non_finite: u64,
    pub ignored_messages: u64,
    pub build: BuildStats,
    /// Scenes per split, in the order train, val, test (or all).
    pub scenes: Vec<(String, usize)>,
    pub files: Vec<OutputFile>,
    pub warnings: Vec<String>,
    #[serde(skip)]
    pub read: ReadStats,
}

struct Unit {
    scenes: Vec<(u8, Scene)>,
    read: ReadStats,
    build: BuildStats,
    warnings: Vec<String>,
}

fn process(input: &Input, seq_split: Option<u8>, opts: &PrepareOptions) -> DataResult<Unit> {
    let recordings = if input.format == Format::Mcap && opts.read.skip_bad_rows {
        let r = super::readers::mcap::read_lenient(&input.path, &opts.read)?;
        let mut w = Vec::new();
        if let Some(e) = r.error {
            if r.recordings.is_empty() {
                return Err(e);
            }
            w.push(format!("{e} (kept the {} messages before it)", r.messages));
        }
        (r.recordings, w)
    } else {
        (read_input(input, &opts.read)?, Vec::new())
    };
    let (recordings, warnings) = recordings;
    let mut unit = Unit {
        scenes: Vec::new(),
        read: ReadStats::default(),
        build: BuildStats::default(),
        warnings,
    };
    for rec in &recordings {
        unit.read.add(&rec.stats);
        let (scenes, stats) = scene::build_scenes(rec, &opts.build)?;
        unit.build.add(&stats);
        let vehicle_split = match (opts.split, seq_split) {
            (Some(f), None) => {
                let mut ids: Vec<(&str, usize)> = rec
                    .tracks
                    .iter()
                    .enumerate()
                    .map(|(i, t)| (t.id.as_str(), i))
                    .collect();
                ids.sort();
                let a = split::assign(
                    ids.len(),
                    f,
                    opts.seed,
                    &format!("split/vehicle/{}", rec.name),
                );
                let mut by_track = vec![0u8; rec.tracks.len()];
                for (rank, &(_, i)) in ids.iter().enumerate() {
                    by_track[i] = a[rank];
                }
                Some(by_track)
            }
            _ => None,
        };
        for s in scenes {
            let sp = match (&vehicle_split, seq_split) {
                (Some(v), _) => v[s.target_index],
                (None, Some(q)) => q,
                (None, None) => 0,
            };
            unit.scenes.push((sp, s));
        }
    }
    Ok(unit)
}

/// The start of the error when no scene came out of the inputs (the CLI's exit code 3).
pub const NO_SCENE: &str = "no scene could be built";

struct Writer<'a> {
    opts: &'a PrepareOptions,
    names: Vec<&'static str>,
    buffers: Vec<Vec<Scene>>,
    shards: Vec<usize>,
    files: Vec<OutputFile>,
}

impl Writer<'_> {
    fn flush(&mut self, split: usize, last: bool) -> DataResult<()> {
        let scenes = std::mem::take(&mut self.buffers[split]);
        if scenes.is_empty() {
            return Ok(());
        }
        let name = self.names[split];
        let file = if last && self.shards[split] == 0 {
            format!("{name}.safetensors")
        } else {
            format!("{name}-{:05}.safetensors", self.shards[split])
        };
        self.shards[split] += 1;
        let path = self.opts.out_dir.join(file);
        let batch = scene::to_batch(&scenes, &self.opts.build, name);
        batch
            .write(&path)
            .map_err(|e| DataError::file(&path, format!("cannot write the batch: {e}")))?;
        self.files.push(OutputFile {
            file: path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            path,
            split: name.to_string(),
            scenes: scenes.len(),
            rows: batch.num_rows(),
        });
        Ok(())
    }
}

fn is_batch_name(name: &str) -> bool {
    let Some(stem) = name.strip_suffix(".safetensors") else {
        return false;
    };
    let (base, shard) = match stem.split_once('-') {
        Some((b, s)) => (b, Some(s)),
        None => (stem, None),
    };
    ["train", "val", "test", "all"].contains(&base)
        && shard.is_none_or(|s| s.len() == 5 && s.bytes().all(|c| c.is_ascii_digit()))
}

/// Runs the whole preparation. `progress(done, total)` is called after each group.
pub fn prepare(
    opts: &PrepareOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> DataResult<PrepareReport> {
    opts.build
        .validate()
        .map_err(|e| DataError::file(Path::new("options"), e))?;
    let mut inputs = Vec::new();
    for p in &opts.inputs {
        inputs.extend(discover(p, opts.format)?);
    }
    // A folder this run creates is removed again when the run fails (if still empty).
    let created = std::fs::metadata(&opts.out_dir).is_err();
    let forget = |e: DataError| {
        if created {
            let _ = std::fs::remove_dir(&opts.out_dir);
        }
        e
    };
    std::fs::create_dir_all(&opts.out_dir).map_err(|e| DataError::io(&opts.out_dir, e))?;
    let split_by = match opts.split_by {
        SplitBy::Auto if inputs.iter().all(|i| i.format == Format::Argoverse) => SplitBy::Sequence,
        SplitBy::Auto => SplitBy::Vehicle,
        s => s,
    };
    let seq_splits: Vec<Option<u8>> = match (opts.split, split_by) {
        (Some(f), SplitBy::Sequence) => split::assign(inputs.len(), f, opts.seed, "split/sequence")
            .into_iter()
            .map(Some)
            .collect(),
        (None, _) => vec![Some(0); inputs.len()],
        _ => vec![None; inputs.len()],
    };
    let names: Vec<&'static str> = if opts.split.is_some() {
        split::NAMES.to_vec()
    } else {
        vec!["all"]
    };
    let mut w = Writer {
        opts,
        buffers: names.iter().map(|_| Vec::new()).collect(),
        shards: vec![0; names.len()],
        names,
        files: Vec::new(),
    };
    let mut read = ReadStats::default();
    let mut build = BuildStats::default();
    let mut warnings = Vec::new();
    let mut skipped_inputs = 0usize;
    let group = (rayon::current_num_threads() * 8).max(8);
    let shard = opts.shard_scenes.max(1);
    let result = (|| -> DataResult<()> {
        let mut done = 0;
        for (chunk, splits) in inputs.chunks(group).zip(seq_splits.chunks(group)) {
            let units: Vec<DataResult<Unit>> = chunk
                .par_iter()
                .zip(splits.par_iter())
                .map(|(input, &sp)| process(input, sp, opts))
                .collect();
            for u in units {
                let u = match u {
                    Ok(u) => u,
                    // With --skip-bad-rows, an input that gives nothing usable (empty, no
                    // usable track, unreadable) is skipped and reported, not fatal.
                    Err(e) if opts.read.skip_bad_rows => {
                        skipped_inputs += 1;
                        warnings.push(format!("skipped input: {e}"));
                        continue;
                    }
                    Err(e) => return Err(e),
                };
                read.add(&u.read);
                build.add(&u.build);
                warnings.extend(u.warnings);
                for (sp, s) in u.scenes {
                    let sp = sp as usize;
                    w.buffers[sp].push(s);
                    if w.buffers[sp].len() >= shard {
                        w.flush(sp, false)?;
                    }
                }
            }
            done += chunk.len();
            progress(done, inputs.len());
        }
        for sp in 0..w.names.len() {
            w.flush(sp, true)?;
        }
        Ok(())
    })();
    if let Err(e) = result {
        for f in &w.files {
            let _ = std::fs::remove_file(&f.path);
        }
        return Err(forget(e));
    }
    if build.scenes == 0 {
        let why = if build.without_dataset_target > 0 {
            format!(
                "{} recordings have no dataset target (use --targets all)",
                build.without_dataset_target
            )
        } else {
            format!(
                "{} recordings, {} prediction times: no track is long enough for {} history + {} future steps at {} Hz, or none meets the target rule",
                build.recordings,
                build.prediction_times,
                opts.build.history_len,
                opts.build.future_len,
                opts.build.preset.rate_hz()
            )
        };
        return Err(forget(DataError::file(
            inputs.first().map_or(Path::new(""), |i| i.path.as_path()),
            format!("{NO_SCENE}: {why}"),
        )));
    }
    // Remove batch files of earlier runs that this run did not write.
    let written: Vec<&Path> = w.files.iter().map(|f| f.path.as_path()).collect();
    if let Ok(entries) = std::fs::read_dir(&opts.out_dir) {
        for e in entries.flatten() {
            let p = e.path();
            let name = e.file_name().to_string_lossy().into_owned();
            if is_batch_name(&name) && !written.contains(&p.as_path()) {
                let _ = std::fs::remove_file(&p);
            }
        }
    }
    let mut formats: Vec<String> = inputs.iter().map(|i| i.format.name().to_string()).collect();
    formats.sort();
    formats.dedup();
    let scenes = w
        .names
        .iter()
        .map(|n| {
            (
                n.to_string(),
                w.files
                    .iter()
                    .filter(|f| f.split == *n)
                    .map(|f| f.scenes)
                    .sum(),
            )
        })
        .collect();
    let report = PrepareReport {
        inputs: inputs.len(),
        skipped_inputs,
        formats,
        split_by: match split_by {
            SplitBy::Sequence => "sequence",
            _ => "vehicle",
        }
        .to_string(),
        rows: read.rows,
        bad_rows: read.bad_rows,
        duplicates: read.duplicates,
        non_finite: read.non_finite,
        ignored_messages: read.ignored_messages,
        build,
        scenes,
        files: w.files,
        warnings,
        read,
    };
    write_manifest(opts, &report)?;
    Ok(report)
}

fn write_manifest(opts: &PrepareOptions, report: &PrepareReport) -> DataResult<()> {
    #[derive(Serialize)]
    struct Manifest<'a> {
        mtft_version: &'a str,
        inputs: Vec<String>,
        split: Option<String>,
        seed: u64,
        builder: serde_json::Value,
        report: &'a PrepareReport,
    }
    let path = opts.out_dir.join("manifest.json");
    let m = Manifest {
        mtft_version: crate::VERSION,
        inputs: opts
            .inputs
            .iter()
            .map(|p| p.display().to_string())
            .collect(),
        split: opts.split.map(|f| f.to_string()),
        seed: opts.seed,
        builder: serde_json::from_str(&opts.build.to_json()).unwrap_or_default(),
        report,
    };
    let text =
        serde_json::to_string_pretty(&m).map_err(|e| DataError::file(&path, e.to_string()))?;
    super::write_file(&path, format!("{text}\n").as_bytes())
}
