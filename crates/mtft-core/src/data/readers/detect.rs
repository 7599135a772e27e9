//! Which reader a file (or folder) needs.
//!
//! A file is MCAP when it starts with the MCAP magic; otherwise its first line decides:
//! the Argoverse 1 header, the highD tracks header, the INTERACTION header, an NGSIM
//! header or an 18-number NGSIM row; anything else is a generic CSV (whose reader then
//! says which column it could not find). A folder stands for its `.csv`, `.txt` and
//! `.mcap` files (recursively, hidden ones skipped, in natural name order so `2.csv`
//! comes before `10.csv`); highD meta files are read with their tracks file, not alone.
//! `--format` forces a reader for every file. An empty or unreadable file is handed to
//! the generic reader, whose error names it. A folder's entry with a log name that is
//! not a regular file (a FIFO, a socket, a device; links are followed) is an error
//! naming it.

use std::path::{Path, PathBuf};

use super::{argoverse, csvutil, highd, interaction, ngsim};
use crate::data::{DataError, DataResult, Format};

/// One file to read and the reader for it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Input {
    pub path: PathBuf,
    pub format: Format,
}

/// Detects the format of one file from its first bytes.
pub fn detect_format(path: &Path) -> DataResult<Format> {
    let head = crate::files::read_head(path, 65536).map_err(|e| DataError::io(path, e))?;
    if head.is_empty() {
        return Err(DataError::file(path, "the file is empty"));
    }
    Ok(detect_bytes(&head))
}

pub(crate) fn detect_bytes(head: &[u8]) -> Format {
    if head.starts_with(b"\x89MCAP") {
        return Format::Mcap;
    }
    let line = csvutil::first_line(head);
    if argoverse::is_header(line) {
        Format::Argoverse
    } else if highd::is_tracks_header(line) {
        Format::Highd
    } else if interaction::is_header(line) {
        Format::Interaction
    } else if ngsim::is_header(line) || ngsim::is_headerless_row(line) {
        Format::Ngsim
    } else {
        Format::Csv
    }
}

/// The detected format; a file that cannot be read or is empty is left to the generic
/// reader, whose error then names it (so that `--skip-bad-rows` can skip it).
fn detect_or_csv(path: &Path) -> Format {
    detect_format(path).unwrap_or(Format::Csv)
}

fn is_highd_meta(path: &Path) -> bool {
    path.file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n.ends_with("_tracksMeta.csv") || n.ends_with("_recordingMeta.csv"))
}

/// The inputs a path stands for, in a stable order.
pub fn discover(path: &Path, forced: Option<Format>) -> DataResult<Vec<Input>> {
    let meta = std::fs::metadata(path).map_err(|e| DataError::io(path, e))?;
    if !meta.is_dir() {
        if is_highd_meta(path) && forced.is_none() {
            return Err(DataError::file(
                path,
                "a highD meta file: give the recording's XX_tracks.csv (its meta files are read with it)",
            ));
        }
        let format = forced.unwrap_or_else(|| detect_or_csv(path));
        return Ok(vec![Input {
            path: path.to_path_buf(),
            format,
        }]);
    }
    let mut files = Vec::new();
    collect(path, &mut files)?;
    files.sort_by_cached_key(|p| natural_key(p));
    let mut out = Vec::new();
    for f in files {
        if is_highd_meta(&f) {
            continue;
        }
        let format = forced.unwrap_or_else(|| detect_or_csv(&f));
        out.push(Input { path: f, format });
    }
    if out.is_empty() {
        return Err(DataError::file(
            path,
            "the folder holds no .csv, .txt or .mcap file",
        ));
    }
    Ok(out)
}

/// Whether a folder's file is read as a log: `.csv`, `.txt` or `.mcap`.
pub fn is_log_name(path: &Path) -> bool {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    matches!(ext.as_str(), "csv" | "txt" | "mcap")
}

fn collect(dir: &Path, out: &mut Vec<PathBuf>) -> DataResult<()> {
    let entries = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        let p = entry.path();
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.starts_with('.') {
            continue;
        }
        let ft = entry.file_type().map_err(|e| DataError::io(&p, e))?;
        if ft.is_dir() {
            collect(&p, out)?;
        } else if is_log_name(&p) {
            // A FIFO or device named like a log would block or never end: refuse it by
            // name rather than skip it, so that no log of the folder goes unread unseen.
            crate::files::check_regular(&p).map_err(|e| {
                let mut d = DataError::io(&p, e);
                d.message += "; remove it from the folder or give the logs one by one";
                d
            })?;
            out.push(p);
        }
    }
    Ok(())
}

/// Sorts `a2` before `a10`: runs of digits compare as numbers.
fn natural_key(p: &Path) -> Vec<(String, u128)> {
    let s = p.to_string_lossy();
    let mut key = Vec::new();
    let mut text = String::new();
    let mut chars = s.chars().peekable();
    while let Some(&c) = chars.peek() {
        if c.is_ascii_digit() {
            let mut n: u128 = 0;
            while let Some(&d) = chars.peek() {
                if !d.is_ascii_digit() {
                    break;
                }
                n = n
                    .saturating_mul(10)
                    .saturating_add(u128::from(d as u8 - b'0'));
                chars.next();
            }
            key.push((std::mem::take(&mut text), n));
        } else {
            text.push(c);
            chars.next();
        }
    }
    key.push((text, u128::MAX));
    key
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detects_each_layout_from_its_first_line() {
        assert_eq!(
            detect_bytes(b"TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n1,2"),
            Format::Argoverse
        );
        assert_eq!(
            detect_bytes(b"frame,id,x,y,width,height,xVelocity,laneId\n"),
            Format::Highd
        );
        assert_eq!(
            detect_bytes(b"track_id,frame_id,timestamp_ms,agent_type,x,y,vx\n"),
            Format::Interaction
        );
        assert_eq!(
            detect_bytes(b"Vehicle_ID,Frame_ID,Total_Frames,Global_Time,Local_X,Local_Y\n"),
            Format::Ngsim
        );
        assert_eq!(
            detect_bytes(b"1 12 884 1118846980200 16.884 48.213 6042842.1 2133118.0 14.3 6.4 2 12.5 0 2 0 0 0 0\n"),
            Format::Ngsim
        );
        assert_eq!(detect_bytes(b"\x89MCAP0\r\n..."), Format::Mcap);
        assert_eq!(detect_bytes(b"time,id,x,y\n"), Format::Csv);
    }

    #[test]
    fn natural_order() {
        let mut v = vec![
            PathBuf::from("d/10.csv"),
            PathBuf::from("d/2.csv"),
            PathBuf::from("d/1.csv"),
        ];
        v.sort_by_cached_key(|p| natural_key(p));
        assert_eq!(
            v,
            vec![
                PathBuf::from("d/1.csv"),
                PathBuf::from("d/2.csv"),
                PathBuf::from("d/10.csv")
            ]
        );
    }
}
