//! highD recordings: `XX_tracks.csv` with `XX_tracksMeta.csv` and `XX_recordingMeta.csv`
//! beside it (all three are needed; the error names a missing one).
//!
//! * Time: `frame / frameRate` seconds (frameRate from the recording meta, 25 Hz).
//! * Position: the box centre `(x + width/2, y + height/2)` in metres (highD's `x, y` is
//!   the upper-left corner; `width` is the length along the road).
//! * Lanes: `laneId` per sample; driving direction from the tracks meta.
//! * Scene axes ([`crate::data::Track::axes`]): (lateral, longitudinal) = (y, x) for
//!   drivingDirection 2 (towards +x) and (-y, -x) for drivingDirection 1, so that motion is
//!   always towards +longitudinal, as in the CS-LSTM family. `log = origin + A * scene`
//!   with `A = [[0, 1], [1, 0]]` or `[[0, -1], [-1, 0]]`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::csvutil::{self, Cells};
use crate::data::{
    read_bytes, DataError, DataResult, Format, Location, ReadOptions, Recording, RecordingBuilder,
};

pub const AXES_TOWARDS_PLUS_X: [f64; 4] = [0.0, 1.0, 1.0, 0.0];
pub const AXES_TOWARDS_MINUS_X: [f64; 4] = [0.0, -1.0, -1.0, 0.0];

/// `XX` of `XX_tracks.csv`, when the name has that form.
pub fn recording_id(path: &Path) -> Option<String> {
    let name = path.file_name()?.to_str()?;
    name.strip_suffix("_tracks.csv").map(str::to_string)
}

/// The meta files beside a tracks file.
pub fn meta_paths(tracks: &Path) -> (PathBuf, PathBuf) {
    let id = recording_id(tracks).unwrap_or_default();
    let dir = tracks.parent().unwrap_or(Path::new(""));
    (
        dir.join(format!("{id}_tracksMeta.csv")),
        dir.join(format!("{id}_recordingMeta.csv")),
    )
}

/// True when the header is a highD tracks file's.
pub fn is_tracks_header(line: &[u8]) -> bool {
    csvutil::header_has(
        line,
        &["frame", "id", "x", "y", "width", "height", "laneId"],
    )
}

struct Meta {
    direction: i8,
    class: String,
}

/// The meta file's rows by track id; malformed rows skipped (with `skip_bad_rows`) are
/// counted in `skipped`, with the tracks file's.
fn read_tracks_meta(
    path: &Path,
    opts: &ReadOptions,
    skipped: &mut crate::data::ReadStats,
) -> DataResult<HashMap<Vec<u8>, Meta>> {
    let bytes = read_bytes(path)?;
    let (mut rdr, mut rec, h) = csvutil::open(path, &bytes, b',')?;
    let ci = h.require(path, "id", &["id"])?;
    let cd = h.require(path, "drivingDirection", &["drivingdirection"])?;
    let cc = h.find(&["class"]);
    let names = h.names.clone();
    let mut out = HashMap::new();
    csvutil::for_each_record(path, &mut rdr, &mut rec, |rec| {
        let cells = Cells::new(path, rec, &names);
        let row = (|| -> DataResult<_> {
            cells.expect_len(ci.max(cd).max(cc.unwrap_or(0)) + 1)?;
            let id = cells.id(ci)?.to_vec();
            let d = match cells.opt_int(cd)? {
                Some(1) => 1,
                Some(2) => 2,
                other => {
                    return Err(cells.err(
                        cd,
                        format!(
                            "expected 1 or 2, found {}",
                            other.map_or("nothing".into(), |v| v.to_string())
                        ),
                    ))
                }
            };
            let class = match cc {
                Some(c) => cells.str(c)?.to_string(),
                None => String::new(),
            };
            Ok((id, d, class))
        })();
        match row {
            Ok((id, direction, class)) => {
                out.insert(id, Meta { direction, class });
            }
            Err(e) => skipped.skip(opts, e)?,
        }
        Ok(())
    })?;
    Ok(out)
}

fn read_frame_rate(path: &Path) -> DataResult<f64> {
    let bytes = read_bytes(path)?;
    let (mut rdr, mut rec, h) = csvutil::open(path, &bytes, b',')?;
    let cf = h.require(path, "frameRate", &["framerate"])?;
    if !csvutil::next_record(path, &mut rdr, &mut rec)? {
        return Err(DataError::new(
            path,
            Location::line(2),
            "no data row after the header",
        ));
    }
    let cells = Cells::new(path, &rec, &h.names);
    let r = cells.finite(cf)?;
    if r <= 0.0 {
        return Err(cells.err(cf, format!("frame rate must be positive, found {r}")));
    }
    Ok(r)
}

/// Reads one recording from its tracks file (the meta files are found beside it).
pub fn read(tracks: &Path, opts: &ReadOptions) -> DataResult<Recording> {
    let (meta_path, rec_path) = meta_paths(tracks);
    for p in [&meta_path, &rec_path] {
        if !p.exists() {
            return Err(DataError::file(
                tracks,
                format!(
                    "highD tracks file without its meta file: {} does not exist",
                    p.display()
                ),
            ));
        }
    }
    let mut meta_skipped = crate::data::ReadStats::default();
    let meta = read_tracks_meta(&meta_path, opts, &mut meta_skipped)?;
    let rate = read_frame_rate(&rec_path)?;
    let bytes = read_bytes(tracks)?;
    let path = tracks;
    let (mut rdr, mut rec, h) = csvutil::open(path, &bytes, b',')?;
    let cf = h.require(path, "frame", &["frame"])?;
    let ci = h.require(path, "id", &["id"])?;
    let cx = h.require(path, "x", &["x"])?;
    let cy = h.require(path, "y", &["y"])?;
    let cw = h.require(path, "width", &["width"])?;
    let ch = h.require(path, "height", &["height"])?;
    let cl = h.require(path, "laneId", &["laneid"])?;
    let needed = [cf, ci, cx, cy, cw, ch, cl].into_iter().max().unwrap_or(0) + 1;
    let names = h.names.clone();
    let mut b = RecordingBuilder {
        has_lanes: true,
        ..RecordingBuilder::default()
    };
    // The meta file's skipped rows are reported with the tracks file's.
    b.stats.bad_rows = meta_skipped.bad_rows;
    b.stats.bad_row_examples = meta_skipped.bad_row_examples;
    csvutil::for_each_record(path, &mut rdr, &mut rec, |rec| {
        b.stats.rows += 1;
        let cells = Cells::new(path, &rec, &names);
        let row = (|| -> DataResult<_> {
            cells.expect_len(needed)?;
            let frame = cells.finite(cf)?;
            let id = cells.id(ci)?;
            let (x, y) = (cells.coord(cx)?, cells.coord(cy)?);
            let (w, hh) = (cells.coord(cw)?, cells.coord(ch)?);
            let lane = cells.opt_int(cl)?.map_or(crate::data::NO_LANE, |v| {
                v.clamp(-1_000_000, 1_000_000) as i32
            });
            let Some(m) = meta.get(id) else {
                return Err(cells.err(
                    ci,
                    format!(
                        "track id `{}` is not in {}",
                        String::from_utf8_lossy(id),
                        meta_path.display()
                    ),
                ));
            };
            Ok((
                frame / rate,
                id,
                x + w / 2.0,
                y + hh / 2.0,
                [w, hh],
                lane,
                m,
            ))
        })();
        match row {
            Ok((t, id, x, y, size, lane, m)) => {
                let tr = b.track(id, m.class.as_bytes());
                let info = &mut b.tracks[tr as usize];
                if info.direction == 0 {
                    info.direction = m.direction;
                    info.axes = if m.direction == 1 {
                        AXES_TOWARDS_MINUS_X
                    } else {
                        AXES_TOWARDS_PLUS_X
                    };
                }
                if info.size.is_none() && size.iter().all(|v| v.is_finite()) {
                    info.size = Some(size);
                }
                b.push(tr, t, x, y, lane);
            }
            Err(e) => b.stats.skip(opts, e)?,
        }
        Ok(())
    })?;
    let name = recording_id(tracks).unwrap_or_else(|| crate::data::stem(tracks));
    let mut r = b.finish(
        path,
        name,
        Format::Highd,
        vec![tracks.to_path_buf(), meta_path, rec_path],
    )?;
    r.frame_period = Some(1.0 / rate);
    Ok(r)
}
