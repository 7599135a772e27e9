//! NGSIM trajectory files (US-101, I-80, ...): feet, 10 Hz.
//!
//! Three layouts are read, told apart by the first line:
//! * the original text files: 18 whitespace-separated columns, no header
//!   (Vehicle_ID, Frame_ID, Total_Frames, Global_Time, Local_X, Local_Y, Global_X, Global_Y,
//!   v_Length, v_Width, v_Class, v_Vel, v_Acc, Lane_ID, Preceding, Following,
//!   Space_Headway, Time_Headway);
//! * the same as CSV with a header (columns found by name);
//! * the 25-column combined open-data CSV, which adds `Location` (and zones, direction,
//!   ...): each location becomes its own recording (`file#location`), and its duplicate
//!   rows are dropped by the shared rule (same Vehicle_ID and Global_Time within a
//!   location: first kept, counted).
//!
//! Time is `Global_Time` (ms) in seconds; positions are (Local_X, Local_Y) in metres
//! (feet x 0.3048): x lateral, y longitudinal, the CS-LSTM convention, so scene axes are
//! the identity. Sizes (v_Length, v_Width) in metres; `Lane_ID` per sample; `v_Class`
//! (1 motorcycle, 2 auto, 3 truck) as the type.

use std::collections::BTreeMap;
use std::path::Path;

use csv::ByteRecord;

use super::csvutil::{self, Cells};
use crate::data::{
    read_bytes, stem, DataError, DataResult, Format, ReadOptions, Recording, RecordingBuilder, FEET,
};

/// Column names of the 18-column layout, in order.
pub const COLUMNS: [&str; 18] = [
    "Vehicle_ID",
    "Frame_ID",
    "Total_Frames",
    "Global_Time",
    "Local_X",
    "Local_Y",
    "Global_X",
    "Global_Y",
    "v_Length",
    "v_Width",
    "v_Class",
    "v_Vel",
    "v_Acc",
    "Lane_ID",
    "Preceding",
    "Following",
    "Space_Headway",
    "Time_Headway",
];

/// True when the first line is an NGSIM CSV header.
pub fn is_header(line: &[u8]) -> bool {
    let l = String::from_utf8_lossy(line).to_ascii_lowercase();
    l.contains("vehicle_id") && l.contains("global_time") && l.contains("local_x")
}

/// True when the first line looks like an 18-column header-less NGSIM row.
pub fn is_headerless_row(line: &[u8]) -> bool {
    let fields = split_fields(line);
    fields.len() == 18
        && fields
            .iter()
            .all(|f| std::str::from_utf8(f).is_ok_and(|s| s.parse::<f64>().is_ok()))
}

/// The fields of a header-less line: comma-separated when it has a comma, else
/// separated by runs of whitespace (the original text files).
fn split_fields(line: &[u8]) -> Vec<&[u8]> {
    if line.contains(&b',') {
        line.split(|&c| c == b',').map(|f| f.trim_ascii()).collect()
    } else {
        line.split(|c| c.is_ascii_whitespace())
            .filter(|f| !f.is_empty())
            .collect()
    }
}

#[derive(Clone, Copy)]
struct Cols {
    id: usize,
    time: usize,
    x: usize,
    y: usize,
    length: usize,
    width: usize,
    class: usize,
    lane: usize,
}

const FIXED: Cols = Cols {
    id: 0,
    time: 3,
    x: 4,
    y: 5,
    length: 8,
    width: 9,
    class: 10,
    lane: 13,
};

fn row(
    b: &mut RecordingBuilder,
    cells: &Cells,
    c: Cols,
    needed: usize,
    opts: &ReadOptions,
) -> DataResult<()> {
    b.stats.rows += 1;
    let parsed = (|| -> DataResult<_> {
        cells.expect_len(needed)?;
        let id = cells.id(c.id)?;
        let t = cells.finite(c.time)? / 1000.0;
        let x = cells.coord(c.x)? * FEET;
        let y = cells.coord(c.y)? * FEET;
        let l = cells.coord(c.length)? * FEET;
        let w = cells.coord(c.width)? * FEET;
        let class = cells.str(c.class)?.as_bytes();
        let lane = cells.opt_int(c.lane)?.map_or(crate::data::NO_LANE, |v| {
            v.clamp(-1_000_000, 1_000_000) as i32
        });
        Ok((id, t, x, y, [l, w], class, lane))
    })();
    match parsed {
        Ok((id, t, x, y, size, class, lane)) => {
            let tr = b.track(id, class);
            let info = &mut b.tracks[tr as usize];
            if info.size.is_none() && size.iter().all(|v| v.is_finite()) {
                info.size = Some(size);
            }
            b.push(tr, t, x, y, lane);
            Ok(())
        }
        Err(e) => b.stats.skip(opts, e),
    }
}

/// Reads an NGSIM file: one recording, or one per location of the combined CSV.
pub fn read(path: &Path, opts: &ReadOptions) -> DataResult<Vec<Recording>> {
    let bytes = read_bytes(path)?;
    read_from(path, &bytes, opts)
}

pub(crate) fn read_from(
    path: &Path,
    bytes: &[u8],
    opts: &ReadOptions,
) -> DataResult<Vec<Recording>> {
    let first = csvutil::first_line(bytes);
    let mut builders: BTreeMap<Vec<u8>, (usize, RecordingBuilder)> = BTreeMap::new();
    let mut order = 0usize;
    let mut has_location = false;
    if is_header(first) {
        let (mut rdr, mut rec, h) = csvutil::open(path, bytes, b',')?;
        let c = Cols {
            id: h.require(path, "Vehicle_ID", &["vehicle_id"])?,
            time: h.require(path, "Global_Time", &["global_time"])?,
            x: h.require(path, "Local_X", &["local_x"])?,
            y: h.require(path, "Local_Y", &["local_y"])?,
            length: h.require(path, "v_Length", &["v_length"])?,
            width: h.require(path, "v_Width", &["v_width"])?,
            class: h.require(path, "v_Class", &["v_class"])?,
            lane: h.require(path, "Lane_ID", &["lane_id"])?,
        };
        let loc = h.find(&["location"]);
        has_location = loc.is_some();
        let needed = [
            c.id,
            c.time,
            c.x,
            c.y,
            c.length,
            c.width,
            c.class,
            c.lane,
            loc.unwrap_or(0),
        ]
        .into_iter()
        .max()
        .unwrap_or(0)
            + 1;
        let names: Vec<String> = h
            .names
            .iter()
            .map(|n| {
                COLUMNS
                    .iter()
                    .find(|c| c.eq_ignore_ascii_case(n))
                    .map_or_else(|| n.clone(), |c| c.to_string())
            })
            .collect();
        csvutil::for_each_record(path, &mut rdr, &mut rec, |rec| {
            let key = loc.and_then(|i| rec.get(i)).unwrap_or_default().to_vec();
            let entry = builders.entry(key).or_insert_with(|| {
                order += 1;
                (order, lanes())
            });
            row(
                &mut entry.1,
                &Cells::new(path, &rec, &names),
                c,
                needed,
                opts,
            )?;
            Ok(())
        })?;
    } else {
        let names: Vec<String> = COLUMNS.iter().map(|c| c.to_string()).collect();
        let mut b = lanes();
        let mut rec = ByteRecord::new();
        let mut lines = csvutil::Lines::new(bytes, split_fields);
        csvutil::for_each_record(path, &mut lines, &mut rec, |rec| {
            row(&mut b, &Cells::new(path, rec, &names), FIXED, 18, opts)
        })?;
        builders.insert(Vec::new(), (1, b));
    }
    if builders.values().all(|(_, b)| b.stats.rows == 0) {
        return Err(DataError::file(
            path,
            "no data rows (the file is empty or has only a header)",
        ));
    }
    let base = stem(path);
    let mut out = Vec::new();
    for (key, (ord, b)) in builders {
        let name = if has_location {
            format!("{base}#{}", String::from_utf8_lossy(&key))
        } else {
            base.clone()
        };
        let mut r = b.finish(path, name, Format::Ngsim, vec![path.to_path_buf()])?;
        r.frame_period = Some(0.1);
        out.push((ord, r));
    }
    out.sort_by_key(|(o, _)| *o);
    Ok(out.into_iter().map(|(_, r)| r).collect())
}

fn lanes() -> RecordingBuilder {
    RecordingBuilder {
        has_lanes: true,
        ..RecordingBuilder::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_layout_in_feet_becomes_metres() {
        let text = "1 10 100 1118846980200 10.0 100.0 0 0 15.0 6.0 2 30.0 0 3 0 0 0 0\n\
                    1 11 100 1118846980300 10.0 103.0 0 0 15.0 6.0 2 30.0 0 3 0 0 0 0\n";
        let r = read_from(Path::new("t.txt"), text.as_bytes(), &ReadOptions::default()).unwrap();
        let t = &r[0].tracks[0];
        assert_eq!(t.t, vec![1118846980.2, 1118846980.3]);
        assert!((t.y[1] - 103.0 * FEET).abs() < 1e-12);
        assert_eq!(t.lane, vec![3, 3]);
        assert_eq!(t.kind, "2");
        let bad = text.replace("103.0", "1o3.0");
        let e = read_from(Path::new("t.txt"), bad.as_bytes(), &ReadOptions::default()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "t.txt:2:6 (column `Local_Y`): not a number: `1o3.0`"
        );
    }
}
