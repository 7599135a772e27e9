//! `mtft prepare` as a library call: logs in, batch files out.
//!
//! Inputs are discovered ([`super::discover`]), read and built by [`super::load`] in
//! parallel (in groups of a few files, so memory holds a few recordings and the scenes
//! waiting to be written, never the whole dataset), and their scenes appended, in input
//! order, to one buffer per split. A buffer that reaches `shard_scenes` is written as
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

use serde::Serialize;

use super::load::{self, LoadError, LoadStats, Pace};
use super::scene::{self, BuildOptions, BuildStats, Scene};
use super::split::{self, Fractions, SplitBy};
use super::{DataError, DataResult, Format, ReadOptions, ReadStats, Recording};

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

/// Each track's split (by vehicle), indexed like `rec.tracks`.
fn vehicle_splits(rec: &Recording, f: Fractions, seed: u64) -> Vec<u8> {
    let mut ids: Vec<(&str, usize)> = rec
        .tracks
        .iter()
        .enumerate()
        .map(|(i, t)| (t.id.as_str(), i))
        .collect();
    ids.sort();
    let a = split::assign(ids.len(), f, seed, &format!("split/vehicle/{}", rec.name));
    let mut by_track = vec![0u8; rec.tracks.len()];
    for (rank, &(_, i)) in ids.iter().enumerate() {
        by_track[i] = a[rank];
    }
    by_track
}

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
) -> Result<PrepareReport, LoadError> {
    opts.build
        .validate()
        .map_err(|e| DataError::file(Path::new("options"), e))?;
    let inputs = load::discover_all(&opts.inputs, opts.format)?;
    // A folder this run creates is removed again when the run fails (if still empty).
    let created = std::fs::metadata(&opts.out_dir).is_err();
    let forget = |e: LoadError| {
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
    let group = (rayon::current_num_threads() * 8).max(8);
    let shard = opts.shard_scenes.max(1);
    let pace = Pace {
        group,
        // With --skip-bad-rows, an input that gives nothing usable (empty, no usable
        // track, unreadable) is skipped and reported, not fatal.
        skip_unusable: opts.read.skip_bad_rows,
    };
    let result = (|| -> Result<LoadStats, LoadError> {
        let stats = load::for_each(
            &inputs,
            &opts.read,
            &opts.build,
            pace,
            &mut |done, total| progress(done, total),
            |i, _, loaded| -> Result<(), LoadError> {
                let seq_split = seq_splits[i];
                for (rec, scenes) in loaded.recordings.iter().zip(loaded.scenes) {
                    let vehicle_split = match (opts.split, seq_split) {
                        (Some(f), None) => Some(vehicle_splits(rec, f, opts.seed)),
                        _ => None,
                    };
                    for s in scenes {
                        let sp = match (&vehicle_split, seq_split) {
                            (Some(v), _) => v[s.target_index],
                            (None, Some(q)) => q,
                            (None, None) => 0,
                        } as usize;
                        w.buffers[sp].push(s);
                        if w.buffers[sp].len() >= shard {
                            w.flush(sp, false)?;
                        }
                    }
                }
                Ok(())
            },
        )?;
        for sp in 0..w.names.len() {
            w.flush(sp, true)?;
        }
        Ok(stats)
    })();
    let stats = match result {
        Ok(s) => s,
        Err(e) => {
            for f in &w.files {
                let _ = std::fs::remove_file(&f.path);
            }
            return Err(forget(e));
        }
    };
    let LoadStats {
        skipped_inputs,
        read,
        build,
        warnings,
        ..
    } = stats;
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
    let formats = load::formats(&inputs)
        .into_iter()
        .map(String::from)
        .collect();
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
