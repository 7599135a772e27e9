//! INTERACTION dataset track files:
//! `track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width`
//! (10 Hz, metres). Time is `timestamp_ms` in seconds; `agent_type` is the type; length
//! and width are kept as the size. Pedestrian/bicycle files (`P` ids, no size) read too.

use std::path::Path;

use super::csvutil::{self, Cells};
use crate::data::{
    read_bytes, stem, DataResult, Format, ReadOptions, Recording, RecordingBuilder, NO_LANE,
};

/// True when the header is an INTERACTION track file's.
pub fn is_header(line: &[u8]) -> bool {
    csvutil::header_has(
        line,
        &[
            "track_id",
            "frame_id",
            "timestamp_ms",
            "agent_type",
            "x",
            "y",
        ],
    )
}

pub fn read(path: &Path, opts: &ReadOptions) -> DataResult<Recording> {
    let bytes = read_bytes(path)?;
    read_from(path, &bytes, opts)
}

pub(crate) fn read_from(path: &Path, bytes: &[u8], opts: &ReadOptions) -> DataResult<Recording> {
    let (mut rdr, mut rec, h) = csvutil::open(path, bytes, b',')?;
    let ci = h.require(path, "track_id", &["track_id"])?;
    let ct = h.require(path, "timestamp_ms", &["timestamp_ms"])?;
    let ck = h.require(path, "agent_type", &["agent_type"])?;
    let cx = h.require(path, "x", &["x"])?;
    let cy = h.require(path, "y", &["y"])?;
    let cl = h.find(&["length"]);
    let cw = h.find(&["width"]);
    let needed = [ci, ct, ck, cx, cy].into_iter().max().unwrap_or(0) + 1;
    let names = h.names.clone();
    let mut b = RecordingBuilder::default();
    csvutil::for_each_record(path, &mut rdr, &mut rec, |rec| {
        b.stats.rows += 1;
        let cells = Cells::new(path, &rec, &names);
        let row = (|| -> DataResult<_> {
            cells.expect_len(needed)?;
            let id = cells.id(ci)?;
            let t = cells.finite(ct)? / 1000.0;
            let kind = cells.str(ck)?.as_bytes();
            let (x, y) = (cells.coord(cx)?, cells.coord(cy)?);
            let size = match (cl, cw) {
                (Some(l), Some(w)) if rec.len() > l.max(w) => {
                    let (l, w) = (cells.coord(l)?, cells.coord(w)?);
                    (l.is_finite() && w.is_finite()).then_some([l, w])
                }
                _ => None,
            };
            Ok((id, t, kind, x, y, size))
        })();
        match row {
            Ok((id, t, kind, x, y, size)) => {
                let tr = b.track(id, kind);
                let info = &mut b.tracks[tr as usize];
                if info.size.is_none() {
                    info.size = size;
                }
                b.push(tr, t, x, y, NO_LANE);
            }
            Err(e) => b.stats.skip(opts, e)?,
        }
        Ok(())
    })?;
    let mut r = b.finish(
        path,
        stem(path),
        Format::Interaction,
        vec![path.to_path_buf()],
    )?;
    r.frame_period = Some(0.1);
    Ok(r)
}
