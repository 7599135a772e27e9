//! Argoverse 1.1 motion-forecasting sequences: one CSV per 5 s sequence,
//! `TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME`, seconds and metres (city frame).
//!
//! * The AGENT track is the dataset's target ([`crate::data::Track::target`]).
//! * The prediction time is the sequence's 20th distinct timestamp (2 s observed, then
//!   30 future frames), kept in [`crate::data::Recording::prediction_time`]. A sequence with
//!   fewer than 20 timestamps has none (the builder then falls back to its grid).
//! * Timestamps are irregular (not exactly 0.1 s apart, and a few sequences are sampled
//!   far slower): the scene builder resamples by time, not by row index.
//! * OTHERS tracks are often partial or vanish and reappear: those gaps become
//!   `observed = 0` at the resampled steps they cover.

use std::path::Path;

use super::csvutil::{self, Cells};
use crate::data::{
    read_bytes, stem, DataResult, Format, ReadOptions, Recording, RecordingBuilder, NO_LANE,
};

/// Number of observed frames of an Argoverse 1 sequence.
pub const OBSERVED_FRAMES: usize = 20;

/// True when the header is Argoverse 1's.
pub fn is_header(line: &[u8]) -> bool {
    csvutil::header_has(line, &["TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y"])
}

pub fn read(path: &Path, opts: &ReadOptions) -> DataResult<Recording> {
    let bytes = read_bytes(path)?;
    read_from(path, &bytes, opts)
}

pub(crate) fn read_from(path: &Path, bytes: &[u8], opts: &ReadOptions) -> DataResult<Recording> {
    let (mut rdr, mut rec, h) = csvutil::open(path, bytes, b',')?;
    let ct = h.require(path, "TIMESTAMP", &["timestamp"])?;
    let ci = h.require(path, "TRACK_ID", &["track_id"])?;
    let ck = h.require(path, "OBJECT_TYPE", &["object_type"])?;
    let cx = h.require(path, "X", &["x"])?;
    let cy = h.require(path, "Y", &["y"])?;
    let needed = ct.max(ci).max(ck).max(cx).max(cy) + 1;
    let names: Vec<String> = h.names.iter().map(|n| n.to_ascii_uppercase()).collect();
    let mut b = RecordingBuilder::default();
    let mut times: Vec<f64> = Vec::with_capacity(64);
    csvutil::for_each_record(path, &mut rdr, &mut rec, |rec| {
        b.stats.rows += 1;
        let cells = Cells::new(path, &rec, &names);
        let row = (|| -> DataResult<_> {
            cells.expect_len(needed)?;
            let t = cells.finite(ct)?;
            let id = cells.id(ci)?;
            let kind = cells.str(ck)?.as_bytes();
            let x = cells.coord(cx)?;
            let y = cells.coord(cy)?;
            Ok((t, id, kind, x, y))
        })();
        match row {
            Ok((t, id, kind, x, y)) => {
                let tr = b.track(id, kind);
                if kind == b"AGENT" {
                    b.tracks[tr as usize].target = true;
                }
                if times.last() != Some(&t) {
                    times.push(t);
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
        Format::Argoverse,
        vec![path.to_path_buf()],
    )?;
    times.sort_by(f64::total_cmp);
    times.dedup();
    r.prediction_time = times.get(OBSERVED_FRAMES - 1).copied();
    r.time_source = Some("column `TIMESTAMP`, read as seconds".into());
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn agent_is_the_target_and_the_20th_timestamp_the_prediction_time() {
        let mut s = String::from("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n");
        for i in 0..50 {
            let t = 100.0 + i as f64 * 0.1;
            s += &format!("{t},a,AGENT,{i},0,PIT\n{t},o,OTHERS,0,{i},PIT\n");
        }
        let r = read_from(Path::new("s.csv"), s.as_bytes(), &ReadOptions::default()).unwrap();
        assert!(r.track("a").unwrap().target);
        assert!(!r.track("o").unwrap().target);
        assert_eq!(r.prediction_time, Some(100.0 + 19.0 * 0.1));
    }
}
