//! MCAP track logs: a schema of our own, simple enough that a perception stack can log
//! it directly, and its reader and writer (`mtft convert`).
//!
//! ## The schema
//! * Channel: topic `/mtft/tracks` (any topic is read), message encoding `json`, schema
//!   `mtft.TrackFrame` with encoding `jsonschema` ([`SCHEMA_JSON`]).
//! * One message per frame: `{"timestamp": 12.3, "objects": [{"id": "7", "x": 1.5,
//!   "y": -2.0, "type": "car", "length": 4.5, "width": 1.8, "lane": 2}]}`. Seconds on the
//!   log's clock, metres in the log's frame. `id` is a string or an integer; `x` and `y`
//!   may be `null` (a missing observation); `type`, `length`, `width`, `lane`, `target`
//!   (the dataset's own prediction target), `direction` (highD driving direction) and
//!   `axes` (the scene axes, row-major 2x2, see [`crate::data::Track::axes`]) are optional.
//!   Axes must be finite and orthonormal ([`crate::data::check_axes`]); others make the
//!   message a malformed row.
//! * The message's `log_time` is the timestamp in nanoseconds (clamped to 0..2^64); the
//!   JSON `timestamp` is authoritative.
//! * Each channel is one recording. Channel metadata: `recording` (its name),
//!   optionally `prediction_time` and `frame_period` (seconds), `source_format`.
//!
//! ## Reading damaged files
//! The reader walks the file's records itself, so every error names a byte offset.
//! A truncated or corrupted file gives the messages before the damage
//! ([`McapRead::recordings`]) and an error saying where it stopped ([`McapRead::error`]).
//! Chunks compressed with zstd or lz4 are read; a chunk claiming more than 1 GiB
//! uncompressed, or more than 2048 times its compressed size plus 1 MiB, is refused
//! rather than allocated. Every CRC the file carries is checked (a zero CRC is one the
//! writer did not compute): each chunk's (before its records are read), each
//! attachment's, the data section's and the summary's.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::csvutil::check_coord;
use crate::data::{
    check_axes, read_bytes, stem, DataError, DataResult, Format, Location, ReadOptions, Recording,
    RecordingBuilder, IDENTITY, NO_LANE,
};

pub const TOPIC: &str = "/mtft/tracks";
pub const SCHEMA_NAME: &str = "mtft.TrackFrame";

/// The JSON schema of one message.
pub const SCHEMA_JSON: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "mtft.TrackFrame",
  "description": "The tracked objects of one frame. Seconds on the log's clock, metres in the log's frame.",
  "type": "object",
  "required": ["timestamp", "objects"],
  "properties": {
    "timestamp": {"type": "number", "description": "Time of the frame, seconds"},
    "objects": {
      "type": "array",
      "items": {
        "type": "object",
        "required": ["id", "x", "y"],
        "properties": {
          "id": {"type": ["string", "integer"], "description": "Track id, stable across frames"},
          "x": {"type": ["number", "null"], "description": "metres; null when not observed"},
          "y": {"type": ["number", "null"], "description": "metres; null when not observed"},
          "type": {"type": "string", "description": "Object type or class"},
          "length": {"type": "number", "description": "metres"},
          "width": {"type": "number", "description": "metres"},
          "lane": {"type": "integer", "description": "Lane id"},
          "target": {"type": "boolean", "description": "The dataset's own prediction target"},
          "direction": {"type": "integer", "description": "Driving direction (highD: 1 or 2)"},
          "axes": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4,
                   "description": "Scene axes in the log frame, row-major 2x2: log = origin + A scene"}
        }
      }
    }
  }
}"#;

const MAGIC: &[u8] = b"\x89MCAP0\r\n";
const MAX_CHUNK: u64 = 1 << 30;
/// A chunk may claim at most this many times its compressed size (plus 1 MiB).
const MAX_RATIO: u64 = 2048;

#[derive(Debug, Serialize, Deserialize)]
struct FrameMsg {
    timestamp: f64,
    #[serde(default)]
    objects: Vec<ObjectMsg>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(untagged)]
enum Id {
    Text(String),
    Int(i64),
    UInt(u64),
}

impl std::fmt::Display for Id {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Id::Text(s) => f.write_str(s),
            Id::Int(v) => write!(f, "{v}"),
            Id::UInt(v) => write!(f, "{v}"),
        }
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct ObjectMsg {
    id: Id,
    x: Option<f64>,
    y: Option<f64>,
    #[serde(rename = "type", default, skip_serializing_if = "Option::is_none")]
    kind: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    length: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    width: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    lane: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    target: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    direction: Option<i8>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    axes: Option<[f64; 4]>,
}

/// One `mtft.TrackFrame` message, parsed and checked ([`parse_frame`]).
#[derive(Clone, Debug, PartialEq)]
pub struct TrackFrame {
    /// Seconds on the log's clock (finite).
    pub timestamp: f64,
    pub objects: Vec<TrackObject>,
}

/// One object of a [`TrackFrame`]; every coordinate is within the readers' range.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackObject {
    pub id: String,
    /// Metres; `None` when not observed (`null`, or only one of the two given).
    pub xy: Option<[f64; 2]>,
    pub kind: Option<String>,
    /// Length and width, metres, when both are given.
    pub size: Option<[f64; 2]>,
    pub lane: Option<i32>,
    pub target: bool,
    pub direction: Option<i8>,
    /// Only finite axes are kept.
    pub axes: Option<[f64; 4]>,
}

/// Why a message is not a usable `mtft.TrackFrame`.
#[derive(Clone, Debug, PartialEq)]
pub enum FrameError {
    /// Not JSON of the schema (serde's message).
    Json(String),
    /// The timestamp is NaN or infinite.
    Timestamp,
    /// A coordinate or size out of range (the message names the value).
    Coordinate(String),
}

impl std::fmt::Display for FrameError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameError::Json(e) => write!(f, "not a valid {SCHEMA_NAME}: {e}"),
            FrameError::Timestamp => f.write_str("the timestamp is not finite"),
            FrameError::Coordinate(m) => f.write_str(m),
        }
    }
}

/// Parses one `mtft.TrackFrame` message (the body of an MCAP message, or one line of a
/// JSON-lines stream) and checks its timestamp and coordinates.
pub fn parse_frame(data: &[u8]) -> Result<TrackFrame, FrameError> {
    let frame: FrameMsg =
        serde_json::from_slice(data).map_err(|e| FrameError::Json(e.to_string()))?;
    if !frame.timestamp.is_finite() {
        return Err(FrameError::Timestamp);
    }
    // Ids of bounded length, finite coordinates in range, orthonormal axes.
    let out_of_range = frame.objects.iter().find_map(|o| {
        let long_id = match &o.id {
            Id::Text(s) => super::csvutil::check_id(s.as_bytes()).err(),
            _ => None,
        };
        long_id.or_else(|| {
            [o.x, o.y, o.length, o.width]
                .into_iter()
                .flatten()
                .find_map(|v| check_coord(v).err())
                .or_else(|| {
                    let a = o.axes.as_ref()?;
                    check_axes(a)
                        .err()
                        .map(|e| format!("object `{}`: {e}", o.id))
                })
        })
    });
    if let Some(m) = out_of_range {
        return Err(FrameError::Coordinate(m));
    }
    let objects = frame
        .objects
        .into_iter()
        .map(|o| TrackObject {
            id: match o.id {
                Id::Text(s) => s,
                Id::Int(v) => v.to_string(),
                Id::UInt(v) => v.to_string(),
            },
            xy: o.x.zip(o.y).map(|(x, y)| [x, y]),
            kind: o.kind,
            size: o.length.zip(o.width).map(|(l, w)| [l, w]),
            lane: o.lane.map(|l| l.clamp(-1_000_000, 1_000_000) as i32),
            target: o.target.unwrap_or(false),
            direction: o.direction,
            axes: o.axes,
        })
        .collect();
    Ok(TrackFrame {
        timestamp: frame.timestamp,
        objects,
    })
}

impl TrackFrame {
    /// The frame as an `mtft.TrackFrame` message again (ids as strings): what
    /// [`parse_frame`] reads back to the same frame.
    pub fn to_json(&self) -> String {
        let frame = FrameMsg {
            timestamp: self.timestamp,
            objects: self
                .objects
                .iter()
                .map(|o| ObjectMsg {
                    id: Id::Text(o.id.clone()),
                    x: o.xy.map(|p| p[0]),
                    y: o.xy.map(|p| p[1]),
                    kind: o.kind.clone(),
                    length: o.size.map(|s| s[0]),
                    width: o.size.map(|s| s[1]),
                    lane: o.lane.map(i64::from),
                    target: o.target.then_some(true),
                    direction: o.direction,
                    axes: o.axes,
                })
                .collect(),
        };
        // Finite numbers and strings only: serialising cannot fail.
        serde_json::to_string(&frame).unwrap_or_default()
    }
}

/// What [`read_lenient`] got from a file: the recordings read before any damage, and the
/// error where reading stopped.
#[derive(Debug)]
pub struct McapRead {
    pub recordings: Vec<Recording>,
    /// Messages of the track schema read.
    pub messages: u64,
    pub error: Option<DataError>,
}

/// Reads an MCAP file strictly: any damage is an error (it says how many messages came
/// before it).
pub fn read(path: &Path, opts: &ReadOptions) -> DataResult<(Vec<Recording>, u64)> {
    let r = read_lenient(path, opts)?;
    match r.error {
        Some(mut e) => {
            e.message = format!("{} ({} messages read before it)", e.message, r.messages);
            Err(e)
        }
        None => Ok((r.recordings, r.messages)),
    }
}

/// Reads what can be read. Errors only when nothing could be (unreadable, not MCAP).
pub fn read_lenient(path: &Path, opts: &ReadOptions) -> DataResult<McapRead> {
    let bytes = read_bytes(path)?;
    read_from(path, &bytes, opts)
}

struct ChannelState {
    name: String,
    metadata: BTreeMap<String, String>,
    builder: RecordingBuilder,
    order: usize,
}

struct Walker<'a> {
    path: &'a Path,
    opts: &'a ReadOptions,
    /// schema id -> is ours
    schemas: BTreeMap<u16, bool>,
    channels: BTreeMap<u16, Option<ChannelState>>,
    messages: u64,
    ignored: u64,
    base: String,
}

impl Walker<'_> {
    fn record(&mut self, rec: ::mcap::records::Record<'_>, at: &Location) -> DataResult<()> {
        use ::mcap::records::Record;
        match rec {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, header.name == SCHEMA_NAME);
            }
            Record::Channel(ch) => {
                if self.channels.contains_key(&ch.id) {
                    return Ok(());
                }
                let ours = self.schemas.get(&ch.schema_id).copied().unwrap_or(false)
                    && ch.message_encoding == "json";
                let state = ours.then(|| {
                    let order = self.channels.values().filter(|c| c.is_some()).count();
                    let name = ch
                        .metadata
                        .get("recording")
                        .cloned()
                        .unwrap_or_else(|| format!("{}#{}", self.base, ch.topic));
                    ChannelState {
                        name,
                        metadata: ch.metadata.clone(),
                        builder: RecordingBuilder::default(),
                        order,
                    }
                });
                self.channels.insert(ch.id, state);
            }
            Record::Message { header, data } => match self.channels.get_mut(&header.channel_id) {
                Some(Some(state)) => {
                    self.messages += 1;
                    let b = &mut state.builder;
                    b.stats.rows += 1;
                    let frame = match parse_frame(&data) {
                        Ok(frame) => frame,
                        Err(e) => {
                            let message = match e {
                                FrameError::Json(e) => format!(
                                    "message {} is not a valid {SCHEMA_NAME}: {e}",
                                    header.sequence
                                ),
                                FrameError::Timestamp => "message timestamp is not finite".into(),
                                FrameError::Coordinate(m) => {
                                    format!("message {}: {m}", header.sequence)
                                }
                            };
                            b.stats
                                .skip(self.opts, DataError::new(self.path, at.clone(), message))?;
                            return Ok(());
                        }
                    };
                    b.stats.rows += frame.objects.len().saturating_sub(1) as u64;
                    for o in frame.objects {
                        let tr =
                            b.track(o.id.as_bytes(), o.kind.as_deref().unwrap_or("").as_bytes());
                        let info = &mut b.tracks[tr as usize];
                        info.target |= o.target;
                        if let Some(d) = o.direction {
                            info.direction = d;
                        }
                        if let Some(a) = o.axes {
                            info.axes = a;
                        }
                        if info.size.is_none() {
                            info.size = o.size;
                        }
                        if o.lane.is_some() {
                            b.has_lanes = true;
                        }
                        let [x, y] = o.xy.unwrap_or([f64::NAN; 2]);
                        b.push(tr, frame.timestamp, x, y, o.lane.unwrap_or(NO_LANE));
                    }
                }
                Some(None) => self.ignored += 1,
                None => {
                    return Err(DataError::new(
                        self.path,
                        at.clone(),
                        format!(
                            "message on channel {} which was never defined",
                            header.channel_id
                        ),
                    ))
                }
            },
            _ => {}
        }
        Ok(())
    }

    fn chunk(
        &mut self,
        header: ::mcap::records::ChunkHeader,
        data: &[u8],
        offset: u64,
    ) -> DataResult<()> {
        let at = Location::offset(offset);
        let path = self.path;
        let limit = MAX_CHUNK.min(MAX_RATIO * data.len() as u64 + (1 << 20));
        if header.uncompressed_size > limit {
            return Err(DataError::new(
                path,
                at,
                format!(
                    "chunk claims {} bytes uncompressed from {} compressed, more than the limit of {limit}",
                    header.uncompressed_size,
                    data.len()
                ),
            ));
        }
        let size = header.uncompressed_size as usize;
        let plain: std::borrow::Cow<[u8]> = match header.compression.as_str() {
            "" => {
                if size != data.len() {
                    return Err(DataError::new(
                        path,
                        at,
                        format!(
                            "uncompressed chunk claims {size} bytes but holds {}",
                            data.len()
                        ),
                    ));
                }
                std::borrow::Cow::Borrowed(data)
            }
            "zstd" => {
                std::borrow::Cow::Owned(zstd::bulk::decompress(data, size).map_err(|e| {
                    DataError::new(path, at.clone(), format!("bad zstd chunk: {e}"))
                })?)
            }
            "lz4" => {
                use std::io::Read;
                let mut out = Vec::with_capacity(size);
                lz4::Decoder::new(data)
                    .and_then(|d| d.take(size as u64 + 1).read_to_end(&mut out))
                    .map_err(|e| DataError::new(path, at.clone(), format!("bad lz4 chunk: {e}")))?;
                std::borrow::Cow::Owned(out)
            }
            other => {
                return Err(DataError::new(
                    path,
                    at,
                    format!("chunk compressed with unsupported `{other}`"),
                ))
            }
        };
        if plain.len() != size {
            return Err(DataError::new(
                path,
                at,
                format!(
                    "chunk decompresses to {} bytes, its header says {size}",
                    plain.len()
                ),
            ));
        }
        // Zero means the writer computed no CRC.
        if header.uncompressed_crc != 0 {
            let crc = crc32fast::hash(&plain);
            if crc != header.uncompressed_crc {
                return Err(DataError::new(
                    path,
                    at,
                    format!(
                        "chunk CRC mismatch: its data has CRC32 {crc:#010x}, its header says {:#010x} (the chunk is damaged)",
                        header.uncompressed_crc
                    ),
                ));
            }
        }
        // The chunk's records, with the same bounds checks as the top level.
        let mut pos = 0usize;
        let mut n = 0usize;
        while pos < plain.len() {
            n += 1;
            let mut inner = at.clone();
            inner.column_name = Some(format!("chunk record {n}"));
            let Some((opcode, body)) = record_at(&plain, pos) else {
                return Err(DataError::new(
                    path,
                    inner,
                    "chunk ends in the middle of a record",
                ));
            };
            pos += 9 + body.len();
            if matches!(
                opcode,
                ::mcap::records::op::SCHEMA
                    | ::mcap::records::op::CHANNEL
                    | ::mcap::records::op::MESSAGE
            ) {
                let rec = ::mcap::read::parse_record(opcode, body).map_err(|e| {
                    DataError::new(
                        path,
                        inner.clone(),
                        format!("malformed record (opcode {opcode:#04x}): {e}"),
                    )
                })?;
                self.record(rec, &inner)?;
            }
        }
        Ok(())
    }
}

/// The record (opcode, body) starting at `pos`, when it fits in `bytes`.
fn record_at(bytes: &[u8], pos: usize) -> Option<(u8, &[u8])> {
    let opcode = *bytes.get(pos)?;
    let len = u64::from_le_bytes(bytes.get(pos + 1..pos + 9)?.try_into().ok()?);
    let len = usize::try_from(len).ok()?;
    let body = bytes.get(pos + 9..(pos + 9).checked_add(len)?)?;
    Some((opcode, body))
}

pub(crate) fn read_from(path: &Path, bytes: &[u8], opts: &ReadOptions) -> DataResult<McapRead> {
    if !bytes.starts_with(MAGIC) {
        return Err(DataError::new(
            path,
            Location::offset(0),
            "not an MCAP file (no MCAP magic at the start)",
        ));
    }
    let mut w = Walker {
        path,
        opts,
        schemas: BTreeMap::new(),
        channels: BTreeMap::new(),
        messages: 0,
        ignored: 0,
        base: stem(path),
    };
    let error = walk(&mut w, bytes).err();
    let mut states: Vec<ChannelState> = std::mem::take(&mut w.channels)
        .into_values()
        .flatten()
        .collect();
    states.sort_by_key(|s| s.order);
    let mut recordings = Vec::new();
    let mut error = error;
    for s in states {
        if s.builder.stats.rows == 0 {
            continue;
        }
        match s
            .builder
            .finish(path, s.name, Format::Mcap, vec![path.to_path_buf()])
        {
            Ok(mut r) => {
                r.prediction_time = s
                    .metadata
                    .get("prediction_time")
                    .and_then(|v| v.parse().ok());
                r.frame_period = s.metadata.get("frame_period").and_then(|v| v.parse().ok());
                r.time_source = Some("message field `timestamp`, read as seconds".into());
                r.stats.ignored_messages = w.ignored;
                recordings.push(r);
            }
            Err(e) => {
                if error.is_none() {
                    error = Some(e);
                }
            }
        }
    }
    if recordings.is_empty() && error.is_none() {
        error = Some(DataError::file(
            path,
            if w.ignored > 0 {
                format!(
                    "no `{SCHEMA_NAME}` messages ({} messages of other schemas ignored)",
                    w.ignored
                )
            } else {
                format!("no `{SCHEMA_NAME}` messages")
            },
        ));
    }
    Ok(McapRead {
        recordings,
        messages: w.messages,
        error,
    })
}

/// Walks the top-level records; stops at the footer or at the first damage.
fn walk(w: &mut Walker, bytes: &[u8]) -> DataResult<()> {
    use ::mcap::records::{op, Record};
    let path = w.path;
    let len = bytes.len() as u64;
    let mut pos = MAGIC.len() as u64;
    loop {
        if pos == len {
            return Err(DataError::new(
                path,
                Location::offset(pos),
                "the file ends without the MCAP footer (truncated?)",
            ));
        }
        if len - pos < 9 {
            return Err(DataError::new(
                path,
                Location::offset(pos),
                format!(
                    "truncated: {} bytes left, a record header needs 9",
                    len - pos
                ),
            ));
        }
        let p = pos as usize;
        let opcode = bytes[p];
        let mut l = [0u8; 8];
        l.copy_from_slice(&bytes[p + 1..p + 9]);
        let rlen = u64::from_le_bytes(l);
        if rlen > len - pos - 9 {
            return Err(DataError::new(
                path,
                Location::offset(pos),
                format!(
                    "truncated: record (opcode {opcode:#04x}) claims {rlen} bytes, only {} remain",
                    len - pos - 9
                ),
            ));
        }
        let body = &bytes[p + 9..p + 9 + rlen as usize];
        let at = Location::offset(pos);
        let bad = |e: ::mcap::McapError| {
            DataError::new(
                path,
                Location::offset(pos),
                format!("malformed record (opcode {opcode:#04x}): {e}"),
            )
        };
        match opcode {
            op::SCHEMA | op::CHANNEL | op::MESSAGE => {
                let rec = ::mcap::read::parse_record(opcode, body).map_err(bad)?;
                w.record(rec, &at)?;
            }
            op::CHUNK => match ::mcap::read::parse_record(opcode, body).map_err(bad)? {
                Record::Chunk { header, data } => w.chunk(header, &data, pos)?,
                _ => return Err(DataError::new(path, at, "malformed chunk record")),
            },
            // The CRC32 at the end of an attachment covers the rest of its record.
            op::ATTACHMENT if body.len() >= 4 => {
                let (covered, crc) = body.split_at(body.len() - 4);
                check_crc(path, pos, "attachment", covered, crc)?;
            }
            // Every message is read by now, but a file cut inside its summary (or one
            // whose footer is not followed by the closing magic) is still damaged.
            op::DATA_END | op::FOOTER => {
                if opcode == op::DATA_END && body.len() >= 4 {
                    // The data section: everything before this record.
                    check_crc(path, pos, "data section", &bytes[..p], &body[..4])?;
                }
                return check_end(path, bytes, pos);
            }
            _ => {}
        }
        pos += 9 + rlen;
    }
}

/// Whether `bytes` end as an MCAP file must: a footer record (opcode, length 20 and
/// its 20 bytes), then the magic. `from` is the offset of the data-end or footer record.
fn check_end(path: &Path, bytes: &[u8], from: u64) -> DataResult<()> {
    const FOOTER_LEN: usize = 1 + 8 + 20;
    let n = bytes.len();
    let ok = n >= FOOTER_LEN + MAGIC.len()
        && bytes.ends_with(MAGIC)
        && bytes[n - MAGIC.len() - FOOTER_LEN] == ::mcap::records::op::FOOTER
        && bytes[n - MAGIC.len() - FOOTER_LEN + 1..n - MAGIC.len() - 20] == 20u64.to_le_bytes();
    if ok {
        // The summary CRC covers the summary section and the footer up to the CRC.
        let footer = n - MAGIC.len() - FOOTER_LEN;
        let field = |i: usize| &bytes[footer + 9 + i..];
        let summary_start = u64::from_le_bytes(field(0)[..8].try_into().unwrap_or_default());
        let start = if summary_start == 0 {
            footer as u64
        } else {
            summary_start
        };
        if start > footer as u64 {
            return Err(DataError::new(
                path,
                Location::offset(footer as u64),
                format!("the footer's summary start {summary_start} lies beyond the footer"),
            ));
        }
        return check_crc(
            path,
            footer as u64,
            "summary",
            &bytes[start as usize..footer + 9 + 16],
            &field(16)[..4],
        );
    }
    Err(DataError::new(
        path,
        Location::offset(from),
        "the file is cut after its messages: the summary or footer that follows is \
         truncated (every message before it was read)",
    ))
}

/// Checks a little-endian CRC32 field against `covered` (a zero field: none written).
fn check_crc(path: &Path, at: u64, what: &str, covered: &[u8], field: &[u8]) -> DataResult<()> {
    let saved = u32::from_le_bytes(field.try_into().unwrap_or_default());
    let crc = crc32fast::hash(covered);
    if saved == 0 || saved == crc {
        return Ok(());
    }
    Err(DataError::new(
        path,
        Location::offset(at),
        format!("{what} CRC mismatch: its bytes have CRC32 {crc:#010x}, the file says {saved:#010x} (the file is damaged)"),
    ))
}

/// The metadata of a recording's tracks channel: its name, source format, and prediction
/// time and frame period when known (shared by the track and prediction writers).
pub(crate) fn channel_metadata(rec: &Recording) -> BTreeMap<String, String> {
    let mut meta = BTreeMap::new();
    meta.insert("recording".to_string(), rec.name.clone());
    meta.insert("source_format".to_string(), rec.format.name().to_string());
    if let Some(t) = rec.prediction_time {
        meta.insert("prediction_time".to_string(), format!("{t:?}"));
    }
    if let Some(p) = rec.frame_period {
        meta.insert("frame_period".to_string(), format!("{p:?}"));
    }
    meta
}

/// Writes recordings to an MCAP file of this schema (zstd chunks), one channel per
/// recording, one message per distinct timestamp. Written whole or not at all.
pub fn write(recordings: &[Recording], path: &Path) -> DataResult<()> {
    let bytes = to_bytes(recordings)
        .map_err(|e| DataError::file(path, format!("cannot write MCAP: {e}")))?;
    crate::data::write_file(path, &bytes)
}

/// The bytes [`write`] writes.
pub fn to_bytes(recordings: &[Recording]) -> Result<Vec<u8>, ::mcap::McapError> {
    to_bytes_with(recordings, Some(::mcap::Compression::Zstd), None)
}

/// [`to_bytes`] with a choice of chunk compression and chunk size (bytes; the mcap
/// crate's default when `None`).
pub fn to_bytes_with(
    recordings: &[Recording],
    compression: Option<::mcap::Compression>,
    chunk_size: Option<u64>,
) -> Result<Vec<u8>, ::mcap::McapError> {
    let mut opts = ::mcap::WriteOptions::new().compression(compression);
    if chunk_size.is_some() {
        opts = opts.chunk_size(chunk_size);
    }
    let mut w = opts
        .profile("")
        .library(format!("mtft {}", crate::VERSION))
        .create(Cursor::new(Vec::new()))?;
    let schema = w.add_schema(SCHEMA_NAME, "jsonschema", SCHEMA_JSON.as_bytes())?;
    for rec in recordings {
        let channel = w.add_channel(schema, TOPIC, "json", &channel_metadata(rec))?;
        for (seq, (t, data)) in frame_messages(rec).enumerate() {
            let ns = (t * 1e9).clamp(0.0, u64::MAX as f64) as u64;
            w.write_to_known_channel(
                &::mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: seq as u32,
                    log_time: ns,
                    publish_time: ns,
                },
                data.as_bytes(),
            )?;
        }
    }
    w.finish()?;
    Ok(w.into_inner().into_inner())
}

/// The `mtft.TrackFrame` messages of a recording, one per distinct timestamp in time
/// order, as JSON: what [`write`] stores and `mtft convert LOG out.jsonl` prints.
pub fn frame_messages(rec: &Recording) -> impl Iterator<Item = (f64, String)> + '_ {
    let order = super::generic::frame_order(rec);
    let mut i = 0;
    std::iter::from_fn(move || {
        let &(ti, si) = order.get(i)?;
        let t = rec.tracks[ti].t[si];
        let mut objects = Vec::new();
        while i < order.len() && rec.tracks[order[i].0].t[order[i].1] == t {
            let (ti, si) = order[i];
            let tr = &rec.tracks[ti];
            objects.push(ObjectMsg {
                id: Id::Text(tr.id.clone()),
                x: Some(tr.x[si]),
                y: Some(tr.y[si]),
                kind: (!tr.kind.is_empty()).then(|| tr.kind.clone()),
                length: tr.size.map(|s| s[0]),
                width: tr.size.map(|s| s[1]),
                lane: tr
                    .lane
                    .get(si)
                    .copied()
                    .filter(|&l| l != NO_LANE)
                    .map(i64::from),
                target: tr.target.then_some(true),
                direction: (tr.direction != 0).then_some(tr.direction),
                axes: (tr.axes != IDENTITY).then_some(tr.axes),
            });
            i += 1;
        }
        // Plain data: serialisation cannot fail.
        let json = serde_json::to_string(&FrameMsg {
            timestamp: t,
            objects,
        })
        .unwrap_or_default();
        Some((t, json))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_written_as_json_reads_back_the_same() {
        let text = br#"{"timestamp": 12.5, "objects": [
            {"id": 7, "x": 1.5, "y": -2.0, "type": "car", "length": 4.2, "width": 1.9,
             "lane": 3, "target": true, "direction": 1, "axes": [0, 1, -1, 0]},
            {"id": "b", "x": null, "y": 4.0}]}"#;
        let frame = parse_frame(text).unwrap();
        assert_eq!(frame.objects[0].id, "7");
        assert_eq!(frame.objects[1].xy, None, "one coordinate is not a position");
        let json = frame.to_json();
        assert_eq!(parse_frame(json.as_bytes()).unwrap(), frame, "{json}");
        assert!(!json.contains("\"target\":false"), "{json}");
    }
}
