//! Track logs in, model inputs out.
//!
//! Readers turn the logs people bring into [`Recording`]s: tracks of timestamped
//! positions in metres, in the log's own frame. The [`scene`] builder resamples them to a
//! preset's rate, cuts history/future windows around prediction times, chooses targets
//! and neighbours, and produces [`crate::Batch`]es; [`split`] assigns vehicles (or
//! sequences) to train/val/test; [`masking`] is the release's missing-data protocol
//! (which steps are hidden) and [`origin`] the scene's frame once they are. [`load`] is
//! the one path from log files to scenes (read, build, count, the "no scene" rule) that
//! every command and the Python binding take; [`prepare`] writes its scenes to files.
//!
//! | module | format | rate, units |
//! | --- | --- | --- |
//! | [`generic`] | any CSV with time, track id, x, y (and optional type) columns | any; units by flag |
//! | [`highd`] | highD `XX_tracks.csv` + `XX_tracksMeta.csv` + `XX_recordingMeta.csv` | 25 Hz, m; box corner -> centre |
//! | [`ngsim`] | NGSIM 18-column text (no header), CSV with header, 25-column combined CSV | 10 Hz, ft -> m |
//! | [`argoverse`] | Argoverse 1 `TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME` | ~10 Hz, m |
//! | [`interaction`] | INTERACTION `track_id,frame_id,timestamp_ms,agent_type,x,y,...` | 10 Hz, m |
//! | [`mcap`] | our MCAP track schema (JSON frames, see that module) | any, m |
//!
//! ## Rules shared by every reader
//! * A malformed row is an error naming the file, the line and the column
//!   ([`DataError`]); with [`ReadOptions::skip_bad_rows`] it is skipped and counted in
//!   [`ReadStats::bad_rows`] instead.
//! * NaN, infinite or empty coordinates are missing observations: the row is dropped from
//!   its track and counted in [`ReadStats::non_finite`]. (A bad time or id is a bad row.)
//!   A finite coordinate (or size) beyond [`MAX_COORD`] is a malformed row: such a number
//!   is corruption, and relative to a scene's origin it would overflow the f32 the model
//!   reads into infinity.
//! * Duplicate (track, time) rows: the first row in file order with finite coordinates
//!   is kept, the others are dropped and counted in [`ReadStats::duplicates`]. Times are
//!   compared exactly after conversion to seconds (NGSIM `Global_Time` is integer ms, so
//!   this is the dedupe on Vehicle_ID, Global_Time, Location of the combined CSV).
//! * An empty file, a file with a header and no rows, and a file none of whose rows gives
//!   a usable position are errors that say so.

// `DataError` carries the file, line, column and offset: a large `Err` on a path that
// runs once per bad input, never per row, is the right trade.
#![allow(clippy::result_large_err)]

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

pub mod load;
pub mod masking;
pub mod origin;
pub mod prepare;
pub mod preset;
pub mod readers;
pub mod resample;
pub mod scene;
pub mod split;

pub use crate::error::data::{DataError, DataResult, Location};
pub use readers::detect::{detect_format, discover, Input};
pub use readers::generic::{CsvLayout, LengthUnit, TimeUnit};
use readers::{argoverse, generic, highd, interaction, mcap, ngsim};

/// Feet to metres (exact, by definition of the international foot).
pub const FEET: f64 = 0.3048;

/// The largest coordinate or size a reader accepts, in the log's length unit (10^8 m is
/// more than twice the Earth's circumference; projected coordinates stay far below).
pub const MAX_COORD: f64 = 1e8;

/// Marks a sample without a lane id.
pub const NO_LANE: i32 = i32::MIN;

/// The log formats this module reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Format {
    /// Generic CSV (columns chosen by [`CsvLayout`]).
    Csv,
    Highd,
    Ngsim,
    Argoverse,
    Interaction,
    Mcap,
}

impl Format {
    pub const ALL: [Format; 6] = [
        Format::Csv,
        Format::Highd,
        Format::Ngsim,
        Format::Argoverse,
        Format::Interaction,
        Format::Mcap,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Format::Csv => "csv",
            Format::Highd => "highd",
            Format::Ngsim => "ngsim",
            Format::Argoverse => "argoverse",
            Format::Interaction => "interaction",
            Format::Mcap => "mcap",
        }
    }
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Format {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Format::ALL
            .into_iter()
            .find(|f| f.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| {
                format!("unknown format `{s}` (expected csv, highd, ngsim, argoverse, interaction or mcap)")
            })
    }
}

/// How readers treat bad input.
#[derive(Clone, Debug, Default)]
pub struct ReadOptions {
    /// Skip and count malformed rows instead of failing on the first.
    pub skip_bad_rows: bool,
    /// Column names and units of generic CSV files.
    pub layout: CsvLayout,
}

/// What a reader saw, for the report of `mtft prepare`.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ReadStats {
    /// Data rows (or MCAP objects) read, bad ones included.
    pub rows: u64,
    /// Malformed rows skipped (only with `skip_bad_rows`).
    pub bad_rows: u64,
    /// The first few skipped rows' errors.
    pub bad_row_examples: Vec<String>,
    /// Duplicate (track, time) rows dropped.
    pub duplicates: u64,
    /// Rows whose coordinates were NaN, infinite or empty (missing observations).
    pub non_finite: u64,
    /// MCAP messages on channels of other schemas, ignored.
    pub ignored_messages: u64,
}

impl ReadStats {
    pub fn add(&mut self, o: &ReadStats) {
        self.rows += o.rows;
        self.bad_rows += o.bad_rows;
        self.duplicates += o.duplicates;
        self.non_finite += o.non_finite;
        self.ignored_messages += o.ignored_messages;
        for e in &o.bad_row_examples {
            if self.bad_row_examples.len() < MAX_EXAMPLES {
                self.bad_row_examples.push(e.clone());
            }
        }
    }

    /// Records a skipped row, or returns the error when rows may not be skipped.
    pub(crate) fn skip(&mut self, opts: &ReadOptions, e: DataError) -> DataResult<()> {
        if !opts.skip_bad_rows {
            return Err(e);
        }
        self.bad_rows += 1;
        if self.bad_row_examples.len() < MAX_EXAMPLES {
            self.bad_row_examples.push(e.to_string());
        }
        Ok(())
    }
}

const MAX_EXAMPLES: usize = 5;

/// One vehicle's (or object's) track, time-sorted, without duplicate times.
#[derive(Clone, Debug, PartialEq)]
pub struct Track {
    /// The log's own id, as text.
    pub id: String,
    /// Object type or class as the log spells it (`AGENT`, `Car`, `2`, ...); may be empty.
    pub kind: String,
    /// The dataset's own prediction target (Argoverse AGENT, MCAP `"target": true`).
    pub target: bool,
    /// Driving direction (highD 1 or 2), 0 when unknown. Highway neighbours must share it.
    pub direction: i8,
    /// Axes of the scene frame in the log frame, row-major 2x2 `A`: a scene built around
    /// this track maps back by `log = origin + A * scene`. Identity except for highD,
    /// whose scenes are (lateral, longitudinal) with motion towards +longitudinal.
    pub axes: [f64; 4],
    /// Length and width in metres, when the log gives them.
    pub size: Option<[f64; 2]>,
    /// Seconds on the log's clock, strictly increasing.
    pub t: Vec<f64>,
    /// Metres, log frame.
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// Lane id per sample ([`NO_LANE`] when unknown); empty when the log has no lanes.
    pub lane: Vec<i32>,
}

pub const IDENTITY: [f64; 4] = [1.0, 0.0, 0.0, 1.0];

/// How far scene axes may be from orthonormal: each column's length from 1, their dot
/// product from 0 (rounding in a writer's cos/sin stays far below).
pub const AXES_TOLERANCE: f64 = 1e-6;

/// Checks scene axes (row-major 2x2 `A`, [`Track::axes`]): finite and orthonormal within
/// [`AXES_TOLERANCE`], so that a scene's frame is a rotation (or a reflection) of the
/// log's and no distance changes. The error says what is wrong.
pub fn check_axes(a: &[f64; 4]) -> Result<(), String> {
    if a.iter().any(|v| !v.is_finite()) {
        return Err(format!("axes {a:?} are not finite"));
    }
    let (c0, c1) = ([a[0], a[2]], [a[1], a[3]]);
    let len = |c: [f64; 2]| c[0].hypot(c[1]);
    let dot = c0[0] * c1[0] + c0[1] * c1[1];
    for (i, c) in [c0, c1].into_iter().enumerate() {
        if (len(c) - 1.0).abs() > AXES_TOLERANCE {
            return Err(format!(
                "axes {a:?} are not orthonormal: column {i} has length {}, not 1",
                len(c)
            ));
        }
    }
    // Unit columns at right angles: |det A| = 1 follows.
    if dot.abs() > AXES_TOLERANCE {
        return Err(format!(
            "axes {a:?} are not orthonormal: its columns' dot product is {dot}, not 0"
        ));
    }
    Ok(())
}

impl Track {
    pub fn len(&self) -> usize {
        self.t.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
}

/// One recording: the unit of resampling, scene building and of the memory bound.
/// An Argoverse sequence, a highD recording, an NGSIM period file (or one location of
/// the combined NGSIM CSV), one channel of an MCAP file.
#[derive(Clone, Debug, PartialEq)]
pub struct Recording {
    /// Unique within a run: the file stem, plus `#location` or `#channel` where needed.
    pub name: String,
    pub sources: Vec<PathBuf>,
    pub format: Format,
    /// Ordered by first sample time, ties by first appearance in the file.
    pub tracks: Vec<Track>,
    /// The dataset's own prediction time (Argoverse: the 20th timestamp), seconds.
    pub prediction_time: Option<f64>,
    /// The log's nominal frame period in seconds, when the format fixes one.
    pub frame_period: Option<f64>,
    /// Where the times were read from and in which unit, for messages about them
    /// (`column `timestamp`, read as seconds`); None when the format fixes both.
    pub time_source: Option<String>,
    pub stats: ReadStats,
}

impl Recording {
    pub fn num_samples(&self) -> usize {
        self.tracks.iter().map(Track::len).sum()
    }

    pub fn track(&self, id: &str) -> Option<&Track> {
        self.tracks.iter().find(|t| t.id == id)
    }

    /// Earliest and latest sample time.
    pub fn time_span(&self) -> Option<(f64, f64)> {
        let lo = self
            .tracks
            .iter()
            .filter_map(|t| t.t.first())
            .copied()
            .reduce(f64::min)?;
        let hi = self
            .tracks
            .iter()
            .filter_map(|t| t.t.last())
            .copied()
            .reduce(f64::max)?;
        Some((lo, hi))
    }
}

/// A parsed row before grouping into tracks.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RawRow {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub track: u32,
    pub lane: i32,
}

/// Per-track facts a reader knows beyond the rows.
#[derive(Clone, Debug)]
pub(crate) struct TrackInfo {
    pub id: String,
    pub kind: String,
    pub target: bool,
    pub direction: i8,
    pub axes: [f64; 4],
    pub size: Option<[f64; 2]>,
}

/// Collects rows, interning track ids, and groups them into a [`Recording`].
#[derive(Debug, Default)]
pub(crate) struct RecordingBuilder {
    ids: HashMap<Box<[u8]>, u32>,
    pub tracks: Vec<TrackInfo>,
    pub rows: Vec<RawRow>,
    pub stats: ReadStats,
    pub has_lanes: bool,
}

impl RecordingBuilder {
    /// The index of track `id`, created (with kind `kind`) on first sight.
    pub fn track(&mut self, id: &[u8], kind: &[u8]) -> u32 {
        if let Some(&i) = self.ids.get(id) {
            return i;
        }
        let i = self.tracks.len() as u32;
        self.ids.insert(id.into(), i);
        self.tracks.push(TrackInfo {
            id: String::from_utf8_lossy(id).into_owned(),
            kind: String::from_utf8_lossy(kind).into_owned(),
            target: false,
            direction: 0,
            axes: IDENTITY,
            size: None,
        });
        i
    }

    pub fn push(&mut self, track: u32, t: f64, x: f64, y: f64, lane: i32) {
        self.rows.push(RawRow {
            t,
            x,
            y,
            track,
            lane,
        });
    }

    /// Groups, sorts and de-duplicates; fails when no usable position remains.
    pub fn finish(
        mut self,
        path: &Path,
        name: String,
        format: Format,
        sources: Vec<PathBuf>,
    ) -> DataResult<Recording> {
        if self.rows.is_empty() {
            return Err(DataError::file(
                path,
                match self.stats {
                    ReadStats { rows: 0, .. } => {
                        "no data rows (the file is empty or has only a header)".to_string()
                    }
                    ReadStats { rows, bad_rows, .. } if bad_rows == rows => {
                        format!("no usable row ({rows} rows, all malformed and skipped)")
                    }
                    ReadStats {
                        rows,
                        bad_rows,
                        non_finite,
                        ..
                    } => format!(
                        "no position to use ({rows} rows or messages: {bad_rows} malformed and \
                         skipped, {non_finite} with missing coordinates, the rest empty)"
                    ),
                },
            ));
        }
        // Stable: rows of the same (track, time) keep their file order.
        self.rows
            .sort_by(|a, b| a.track.cmp(&b.track).then(a.t.total_cmp(&b.t)));
        let mut tracks: Vec<Track> = Vec::new();
        let mut stats = self.stats;
        let mut i = 0;
        let rows = &self.rows;
        while i < rows.len() {
            let tr = rows[i].track;
            let mut j = i;
            while j < rows.len() && rows[j].track == tr {
                j += 1;
            }
            let info = &self.tracks[tr as usize];
            let mut track = Track {
                id: info.id.clone(),
                kind: info.kind.clone(),
                target: info.target,
                direction: info.direction,
                axes: info.axes,
                size: info.size,
                t: Vec::with_capacity(j - i),
                x: Vec::with_capacity(j - i),
                y: Vec::with_capacity(j - i),
                lane: Vec::new(),
            };
            let mut k = i;
            while k < j {
                // Rows [k, m) share one time.
                let mut m = k;
                while m < j && rows[m].t == rows[k].t {
                    m += 1;
                }
                let group = &rows[k..m];
                let finite = group
                    .iter()
                    .filter(|r| r.x.is_finite() && r.y.is_finite())
                    .count();
                stats.non_finite += (group.len() - finite) as u64;
                if let Some(r) = group.iter().find(|r| r.x.is_finite() && r.y.is_finite()) {
                    stats.duplicates += (finite - 1) as u64;
                    track.t.push(r.t);
                    track.x.push(r.x);
                    track.y.push(r.y);
                    if self.has_lanes {
                        track.lane.push(r.lane);
                    }
                }
                k = m;
            }
            if !track.is_empty() {
                tracks.push(track);
            }
            i = j;
        }
        if tracks.is_empty() {
            return Err(DataError::file(
                path,
                format!(
                    "no usable track: all {} rows have NaN, infinite or empty coordinates",
                    stats.rows
                ),
            ));
        }
        // Tracks by first sample time, ties in order of first appearance in the file: an
        // order that a conversion (which writes frame by frame) preserves.
        tracks.sort_by(|a, b| a.t[0].total_cmp(&b.t[0]));
        Ok(Recording {
            name,
            sources,
            format,
            tracks,
            prediction_time: None,
            frame_period: None,
            time_source: None,
            stats,
        })
    }
}

/// Reads every recording of one input (a file, or a highD triple).
pub fn read_input(input: &Input, opts: &ReadOptions) -> DataResult<Vec<Recording>> {
    match input.format {
        Format::Csv => generic::read(&input.path, opts),
        Format::Highd => highd::read(&input.path, opts).map(|r| vec![r]),
        Format::Ngsim => ngsim::read(&input.path, opts),
        Format::Argoverse => argoverse::read(&input.path, opts).map(|r| vec![r]),
        Format::Interaction => interaction::read(&input.path, opts).map(|r| vec![r]),
        Format::Mcap => mcap::read(&input.path, opts).map(|(recs, _)| recs),
    }
}

/// [`read_input`], except that with [`ReadOptions::skip_bad_rows`] a damaged MCAP gives
/// the messages before the damage and a warning saying where it stopped (an error still
/// when nothing could be read).
pub fn read_input_lenient(
    input: &Input,
    opts: &ReadOptions,
) -> DataResult<(Vec<Recording>, Option<String>)> {
    if input.format != Format::Mcap || !opts.skip_bad_rows {
        return read_input(input, opts).map(|r| (r, None));
    }
    let r = mcap::read_lenient(&input.path, opts)?;
    match r.error {
        Some(e) if r.recordings.is_empty() => Err(e),
        Some(e) => Ok((
            r.recordings,
            Some(format!("{e} (kept the {} messages before it)", r.messages)),
        )),
        None => Ok((r.recordings, None)),
    }
}

/// Parses in-memory bytes as `format`; `path` only names the source in errors and
/// recording names. highD needs its meta files and is read from disk only.
pub fn read_from_bytes(
    format: Format,
    path: &Path,
    bytes: &[u8],
    opts: &ReadOptions,
) -> DataResult<Vec<Recording>> {
    if bytes.is_empty() {
        return Err(DataError::file(path, "the file is empty"));
    }
    match format {
        Format::Csv => generic::read_bytes_as(path, bytes, opts),
        Format::Ngsim => ngsim::read_from(path, bytes, opts),
        Format::Argoverse => argoverse::read_from(path, bytes, opts).map(|r| vec![r]),
        Format::Interaction => interaction::read_from(path, bytes, opts).map(|r| vec![r]),
        Format::Mcap => {
            let r = mcap::read_from(path, bytes, opts)?;
            match r.error {
                Some(e) => Err(e),
                None => Ok(r.recordings),
            }
        }
        Format::Highd => Err(DataError::file(
            path,
            "highD is read from its three files on disk",
        )),
    }
}

/// Reads a whole file into memory, naming it in the error.
pub(crate) fn read_bytes(path: &Path) -> DataResult<Vec<u8>> {
    let bytes = crate::files::read_regular(path).map_err(|e| DataError::io(path, e))?;
    if bytes.is_empty() {
        return Err(DataError::file(path, "the file is empty"));
    }
    Ok(bytes)
}

/// Writes `bytes` whole or not at all (temporary file renamed into place).
pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> DataResult<()> {
    crate::batch::write_atomically(path, bytes).map_err(|e| match e {
        crate::Error::Io { path, source } => DataError::io(&path, source),
        other => DataError::file(path, other.to_string()),
    })
}

/// The file stem, for recording names.
pub(crate) fn stem(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string())
}
