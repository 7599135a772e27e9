//! Generic CSV track logs: one row per (time, track) with a position.
//!
//! Columns are found by name (case-insensitive) unless [`CsvLayout`] names them:
//!
//! | what | default names | notes |
//! | --- | --- | --- |
//! | time | `timestamp`, `time`, `t`, `timestamp_s`, `time_s`; `timestamp_ms`, `time_ms` (ms); `frame`, `frame_id` (frames, needs a frame rate) | unit by [`CsvLayout::time_unit`] |
//! | track id | `track_id`, `id`, `object_id`, `vehicle_id`, `agent_id` | any text |
//! | x, y | `x`, `y` (also `position_x`, `position_y`) | unit by [`CsvLayout::length_unit`] |
//! | type (optional) | `object_type`, `type`, `agent_type`, `class` | |
//! | length, width (optional) | `length`, `width` | same unit as x, y |
//! | lane (optional) | `lane`, `lane_id` | integer |
//! | target (optional) | `target` | 1/true marks the dataset's own target |
//! | direction (optional) | `direction` | driving direction, highD's convention: 1 towards -x, 2 towards +x; sets the highway scene axes as for highD |
//! | recording (optional) | `recording` | splits the file into several recordings |
//!
//! The delimiter is a comma, or a tab or semicolon when the header has those and no comma.
//! [`write`] produces this layout (columns `timestamp,track_id,object_type,x,y`, then the
//! optional ones the data has), in seconds and metres: `mtft convert` uses it.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use std::str::FromStr;

use super::csvutil::{self, Cells, Header};
use crate::data::{
    read_bytes, stem, DataError, DataResult, Format, Location, ReadOptions, Recording,
    RecordingBuilder, NO_LANE,
};

/// Unit of the time column.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TimeUnit {
    Seconds,
    Millis,
    Micros,
    Nanos,
    /// Frame numbers; needs [`CsvLayout::frame_rate`].
    Frames,
}

impl FromStr for TimeUnit {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s.to_ascii_lowercase().as_str() {
            "s" | "sec" | "seconds" => TimeUnit::Seconds,
            "ms" | "millis" | "milliseconds" => TimeUnit::Millis,
            "us" | "micros" | "microseconds" => TimeUnit::Micros,
            "ns" | "nanos" | "nanoseconds" => TimeUnit::Nanos,
            "frame" | "frames" => TimeUnit::Frames,
            _ => {
                return Err(format!(
                    "unknown time unit `{s}` (expected s, ms, us, ns or frame)"
                ))
            }
        })
    }
}

/// Unit of positions and sizes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum LengthUnit {
    #[default]
    Metres,
    Feet,
}

impl LengthUnit {
    pub fn to_metres(self) -> f64 {
        match self {
            LengthUnit::Metres => 1.0,
            LengthUnit::Feet => crate::data::FEET,
        }
    }
}

impl FromStr for LengthUnit {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "m" | "metres" | "meters" => Ok(LengthUnit::Metres),
            "ft" | "feet" => Ok(LengthUnit::Feet),
            _ => Err(format!("unknown length unit `{s}` (expected m or ft)")),
        }
    }
}

/// Which columns of a generic CSV hold what, and in which units.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CsvLayout {
    pub time_column: Option<String>,
    pub id_column: Option<String>,
    pub x_column: Option<String>,
    pub y_column: Option<String>,
    pub type_column: Option<String>,
    /// Overrides the unit implied by the time column's name.
    pub time_unit: Option<TimeUnit>,
    /// Frames per second, for a frame-number time column.
    pub frame_rate: Option<f64>,
    pub length_unit: LengthUnit,
}

const TIME_S: &[&str] = &["timestamp", "time", "t", "timestamp_s", "time_s"];
const TIME_MS: &[&str] = &["timestamp_ms", "time_ms"];
const FRAME: &[&str] = &["frame", "frame_id"];
const ID: &[&str] = &["track_id", "id", "object_id", "vehicle_id", "agent_id"];
const X: &[&str] = &["x", "position_x"];
const Y: &[&str] = &["y", "position_y"];
const KIND: &[&str] = &["object_type", "type", "agent_type", "class"];

struct Columns {
    time: usize,
    /// Time values are divided by this to give seconds.
    per_second: f64,
    /// The column and its unit, for messages (see [`Recording::time_source`]).
    time_source: String,
    id: usize,
    x: usize,
    y: usize,
    kind: Option<usize>,
    length: Option<usize>,
    width: Option<usize>,
    lane: Option<usize>,
    target: Option<usize>,
    direction: Option<usize>,
    recording: Option<usize>,
}

fn columns(path: &Path, h: &Header, layout: &CsvLayout) -> DataResult<Columns> {
    let named = |name: &Option<String>, what: &str, defaults: &[&str]| -> DataResult<usize> {
        match name {
            Some(n) => h.require(path, what, &[n.as_str()]),
            None => h.require(path, what, defaults),
        }
    };
    let (time, implied) = match &layout.time_column {
        Some(n) => {
            let i = h.require(path, "time", &[n.as_str()])?;
            let implied = if TIME_MS.iter().any(|m| m.eq_ignore_ascii_case(n)) {
                TimeUnit::Millis
            } else if FRAME.iter().any(|m| m.eq_ignore_ascii_case(n)) {
                TimeUnit::Frames
            } else {
                TimeUnit::Seconds
            };
            (i, implied)
        }
        None => {
            if let Some(i) = h.find(TIME_S) {
                (i, TimeUnit::Seconds)
            } else if let Some(i) = h.find(TIME_MS) {
                (i, TimeUnit::Millis)
            } else if let Some(i) = h.find(FRAME) {
                (i, TimeUnit::Frames)
            } else {
                let all: Vec<&str> = TIME_S.iter().chain(TIME_MS).chain(FRAME).copied().collect();
                return Err(h.require(path, "time", &all).unwrap_err());
            }
        }
    };
    let unit = layout.time_unit.unwrap_or(implied);
    let unit_name = match unit {
        TimeUnit::Seconds => "seconds".to_string(),
        TimeUnit::Millis => "milliseconds".to_string(),
        TimeUnit::Micros => "microseconds".to_string(),
        TimeUnit::Nanos => "nanoseconds".to_string(),
        TimeUnit::Frames => format!("frames at {} Hz", layout.frame_rate.unwrap_or(0.0)),
    };
    let per_second = match unit {
        TimeUnit::Seconds => 1.0,
        TimeUnit::Millis => 1e3,
        TimeUnit::Micros => 1e6,
        TimeUnit::Nanos => 1e9,
        TimeUnit::Frames => match layout.frame_rate {
            Some(r) if r.is_finite() && r > 0.0 => r,
            _ => {
                return Err(DataError::new(
                    path,
                    Location::cell(1, time + 1, csvutil::truncate(&h.names[time])),
                    "the time column counts frames: give the frame rate (--frame-rate HZ)",
                ))
            }
        },
    };
    Ok(Columns {
        time,
        per_second,
        time_source: format!(
            "column `{}`, read as {unit_name}",
            csvutil::truncate(&h.names[time])
        ),
        id: named(&layout.id_column, "track id", ID)?,
        x: named(&layout.x_column, "x", X)?,
        y: named(&layout.y_column, "y", Y)?,
        kind: match &layout.type_column {
            Some(n) => Some(h.require(path, "type", &[n.as_str()])?),
            None => h.find(KIND),
        },
        length: h.find(&["length"]),
        width: h.find(&["width"]),
        lane: h.find(&["lane", "lane_id"]),
        target: h.find(&["target"]),
        direction: h.find(&["direction"]),
        recording: h.find(&["recording"]),
    })
}

/// Picks the delimiter from the header line.
pub(crate) fn sniff_delimiter(line: &[u8]) -> u8 {
    if line.contains(&b',') {
        b','
    } else if line.contains(&b'\t') {
        b'\t'
    } else if line.contains(&b';') {
        b';'
    } else {
        b','
    }
}

/// Reads a generic CSV: one recording, or one per value of a `recording` column.
pub fn read(path: &Path, opts: &ReadOptions) -> DataResult<Vec<Recording>> {
    let bytes = read_bytes(path)?;
    read_bytes_as(path, &bytes, opts)
}

pub(crate) fn read_bytes_as(
    path: &Path,
    bytes: &[u8],
    opts: &ReadOptions,
) -> DataResult<Vec<Recording>> {
    let delim = sniff_delimiter(csvutil::first_line(bytes));
    let (mut rdr, mut rec, header) = csvutil::open(path, bytes, delim)?;
    let cols = columns(path, &header, &opts.layout)?;
    let metres = opts.layout.length_unit.to_metres();
    let mut needed = cols.time.max(cols.id).max(cols.x).max(cols.y);
    for c in [
        cols.kind,
        cols.length,
        cols.width,
        cols.lane,
        cols.target,
        cols.direction,
        cols.recording,
    ]
    .into_iter()
    .flatten()
    {
        needed = needed.max(c);
    }
    let mut builders: BTreeMap<Vec<u8>, (usize, RecordingBuilder)> = BTreeMap::new();
    let mut order = 0usize;
    csvutil::for_each_record(path, &mut rdr, &mut rec, |rec| {
        let key = cols
            .recording
            .and_then(|i| rec.get(i))
            .unwrap_or_default()
            .to_vec();
        let entry = builders.entry(key).or_insert_with(|| {
            order += 1;
            (order, RecordingBuilder::default())
        });
        let b = &mut entry.1;
        b.stats.rows += 1;
        b.has_lanes |= cols.lane.is_some();
        let cells = Cells::new(path, &rec, &header.names);
        let row = (|| -> DataResult<_> {
            cells.expect_len(needed + 1)?;
            let t = cells.finite(cols.time)? / cols.per_second;
            let id = cells.id(cols.id)?;
            let x = cells.coord(cols.x)? * metres;
            let y = cells.coord(cols.y)? * metres;
            let kind = match cols.kind {
                Some(k) => cells.str(k)?.as_bytes(),
                None => b"",
            };
            let lane = match cols.lane {
                Some(l) => cells.opt_int(l)?.map_or(NO_LANE, |v| {
                    v.clamp(i32::MIN as i64 + 1, i32::MAX as i64) as i32
                }),
                None => NO_LANE,
            };
            let target = match cols.target {
                Some(c) => match cells.str(c)?.to_ascii_lowercase().as_str() {
                    "" | "0" | "false" | "no" => false,
                    "1" | "true" | "yes" => true,
                    other => {
                        return Err(cells.err(
                            c,
                            format!(
                                "expected 0/1 or true/false, found `{}`",
                                csvutil::truncate(other)
                            ),
                        ))
                    }
                },
                None => false,
            };
            let size = match (cols.length, cols.width) {
                (Some(l), Some(w)) => {
                    let (l, w) = (cells.coord(l)? * metres, cells.coord(w)? * metres);
                    (l.is_finite() && w.is_finite()).then_some([l, w])
                }
                _ => None,
            };
            let direction = match cols.direction {
                Some(c) => match cells.opt_int(c)? {
                    None | Some(0) => 0,
                    Some(1) => 1,
                    Some(2) => 2,
                    Some(v) => {
                        return Err(cells.err(c, format!("expected 1 or 2 (or empty), found {v}")))
                    }
                },
                None => 0,
            };
            Ok((t, id, x, y, kind, lane, target, size, direction))
        })();
        match row {
            Ok((t, id, x, y, kind, lane, target, size, direction)) => {
                let tr = b.track(id, kind);
                let info = &mut b.tracks[tr as usize];
                info.target |= target;
                if direction != 0 && info.direction == 0 {
                    info.direction = direction;
                    info.axes = if direction == 1 {
                        super::highd::AXES_TOWARDS_MINUS_X
                    } else {
                        super::highd::AXES_TOWARDS_PLUS_X
                    };
                }
                if info.size.is_none() {
                    info.size = size;
                }
                b.push(tr, t, x, y, lane);
            }
            Err(e) => b.stats.skip(opts, e)?,
        }
        Ok(())
    })?;
    if builders.is_empty() {
        return Err(DataError::file(
            path,
            "no data rows (the file has only a header)",
        ));
    }
    let base = stem(path);
    let multi = builders.len() > 1 || cols.recording.is_some();
    let mut out: Vec<(usize, Recording)> = Vec::with_capacity(builders.len());
    for (key, (ord, b)) in builders {
        let name = if multi {
            format!("{base}#{}", String::from_utf8_lossy(&key))
        } else {
            base.clone()
        };
        let mut r = b.finish(path, name, Format::Csv, vec![path.to_path_buf()])?;
        r.time_source = Some(cols.time_source.clone());
        out.push((ord, r));
    }
    out.sort_by_key(|(o, _)| *o);
    Ok(out.into_iter().map(|(_, r)| r).collect())
}

/// Writes recordings as a generic CSV (seconds, metres), rows ordered by recording, time,
/// then track order. Numbers are written in the shortest form that reads back exactly.
/// Scene axes other than the identity and highD's two are not kept (MCAP keeps them).
/// The file is written whole or not at all.
pub fn write(recordings: &[Recording], path: &Path) -> DataResult<()> {
    let text = to_csv_string(recordings);
    crate::data::write_file(path, text.as_bytes())
}

/// The CSV text [`write`] writes.
pub fn to_csv_string(recordings: &[Recording]) -> String {
    let tracks = || recordings.iter().flat_map(|r| r.tracks.iter());
    let with_size = tracks().any(|t| t.size.is_some());
    let with_lane = tracks().any(|t| !t.lane.is_empty());
    let with_target = tracks().any(|t| t.target);
    let with_direction = tracks().any(|t| t.direction != 0);
    let with_recording = recordings.len() > 1;
    let mut s = String::from("timestamp,track_id,object_type,x,y");
    if with_size {
        s.push_str(",length,width");
    }
    if with_lane {
        s.push_str(",lane");
    }
    if with_target {
        s.push_str(",target");
    }
    if with_direction {
        s.push_str(",direction");
    }
    if with_recording {
        s.push_str(",recording");
    }
    s.push('\n');
    for rec in recordings {
        for (ti, i) in frame_order(rec) {
            let tr = &rec.tracks[ti];
            let _ = write!(
                s,
                "{},{},{},{},{}",
                tr.t[i],
                quote(&tr.id),
                quote(&tr.kind),
                tr.x[i],
                tr.y[i]
            );
            if with_size {
                match tr.size {
                    Some([l, w]) => {
                        let _ = write!(s, ",{l},{w}");
                    }
                    None => s.push_str(",,"),
                }
            }
            if with_lane {
                match tr.lane.get(i) {
                    Some(&l) if l != NO_LANE => {
                        let _ = write!(s, ",{l}");
                    }
                    _ => s.push(','),
                }
            }
            if with_target {
                s.push_str(if tr.target { ",1" } else { ",0" });
            }
            if with_direction {
                if tr.direction == 0 {
                    s.push(',');
                } else {
                    let _ = write!(s, ",{}", tr.direction);
                }
            }
            if with_recording {
                let name = rec
                    .name
                    .rsplit_once('#')
                    .map_or(rec.name.as_str(), |(_, n)| n);
                s.push(',');
                s.push_str(&quote(name));
            }
            s.push('\n');
        }
    }
    s
}

/// (track index, sample index) of every sample, by time, then track order.
pub(crate) fn frame_order(rec: &Recording) -> Vec<(usize, usize)> {
    let mut all: Vec<(f64, usize, usize)> = rec
        .tracks
        .iter()
        .enumerate()
        .flat_map(|(ti, t)| t.t.iter().enumerate().map(move |(i, &time)| (time, ti, i)))
        .collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    all.into_iter().map(|(_, ti, i)| (ti, i)).collect()
}

fn quote(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) || s.starts_with(' ') || s.ends_with(' ') {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read_str(text: &str, opts: &ReadOptions) -> DataResult<Vec<Recording>> {
        read_bytes_as(Path::new("mem.csv"), text.as_bytes(), opts)
    }

    #[test]
    fn reads_defaults_and_sorts_tracks() {
        let r = read_str(
            "time,id,x,y\n0.2,a,1,2\n0.1,a,0,1\n0.1,b,5,5\n",
            &ReadOptions::default(),
        )
        .unwrap();
        assert_eq!(r.len(), 1);
        let a = &r[0].tracks[0];
        assert_eq!(
            (a.id.as_str(), a.t.clone(), a.x.clone()),
            ("a", vec![0.1, 0.2], vec![0.0, 1.0])
        );
        assert_eq!(r[0].tracks[1].id, "b");
    }

    #[test]
    fn bad_cell_names_line_and_column() {
        let e = read_str(
            "time,id,x,y\n0.1,a,0,1\n0.2,a,zz,1\n",
            &ReadOptions::default(),
        )
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "mem.csv:3:3 (column `x`): not a number: `zz`"
        );
        let e = read_str("time,id,x,y\n0.1,a,0\n", &ReadOptions::default()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "mem.csv:2:4 (column `y`): the row has 3 fields, expected 4"
        );
    }

    #[test]
    fn skip_bad_rows_counts_them() {
        let opts = ReadOptions {
            skip_bad_rows: true,
            ..ReadOptions::default()
        };
        let r = read_str("time,id,x,y\n0.1,a,0,1\nnope,a,0,1\n0.3,a,1,1\n", &opts).unwrap();
        assert_eq!(r[0].stats.bad_rows, 1);
        assert_eq!(r[0].tracks[0].len(), 2);
        assert!(r[0].stats.bad_row_examples[0].contains("mem.csv:3:1"));
    }

    #[test]
    fn nan_is_missing_and_duplicates_keep_the_first() {
        let r = read_str(
            "t,id,x,y\n0,a,1,1\n0,a,9,9\n1,a,nan,2\n2,a,inf,1\n3,a,3,3\n",
            &ReadOptions::default(),
        )
        .unwrap();
        let a = &r[0].tracks[0];
        assert_eq!(a.t, vec![0.0, 3.0]);
        assert_eq!(a.x, vec![1.0, 3.0]);
        assert_eq!((r[0].stats.duplicates, r[0].stats.non_finite), (1, 2));
    }

    #[test]
    fn empty_and_unusable_files_say_so() {
        let e = read_str("time,id,x,y\n", &ReadOptions::default()).unwrap_err();
        assert!(e.to_string().contains("only a header"), "{e}");
        let e = read_str("time,id,x,y\n0,a,nan,1\n", &ReadOptions::default()).unwrap_err();
        assert!(e.to_string().contains("no usable track"), "{e}");
        let e = read_str("when,id,x,y\n0,a,0,1\n", &ReadOptions::default()).unwrap_err();
        assert!(e.to_string().contains("no time column"), "{e}");
    }

    #[test]
    fn units_and_frames() {
        let opts = ReadOptions {
            layout: CsvLayout {
                frame_rate: Some(25.0),
                length_unit: LengthUnit::Feet,
                ..CsvLayout::default()
            },
            ..ReadOptions::default()
        };
        let r = read_str("frame,vehicle_id,x,y\n50,7,10,0\n", &opts).unwrap();
        let t = &r[0].tracks[0];
        assert_eq!(t.t, vec![2.0]);
        assert!((t.x[0] - 3.048).abs() < 1e-12);
        let e = read_str("frame,vehicle_id,x,y\n50,7,10,0\n", &ReadOptions::default()).unwrap_err();
        assert!(e.to_string().contains("--frame-rate"), "{e}");
    }

    #[test]
    fn writer_output_reads_back_identically() {
        let text = "timestamp,track_id,object_type,x,y,lane,target\n0.1,a,car,1.5,2.25,3,1\n0.1,\"b,c\",,0.1,0.30000000000000004,,0\n";
        let r = read_str(text, &ReadOptions::default()).unwrap();
        assert_eq!(to_csv_string(&r), text);
    }
}
