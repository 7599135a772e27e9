//! What a path holds, from its first bytes: a batch file (safetensors), the authors'
//! PyTorch checkpoint, a folder written by `mtft prepare`, or track logs. `mtft predict`
//! and `mtft eval` take any of them as input and decide here which reader applies.

use std::path::{Path, PathBuf};

use crate::data::{discover, DataError, Format, Input, Location};

/// A safetensors file: by its extension, else by its header (an 8-byte little-endian
/// header length, then `{"`).
pub fn is_safetensors(path: &Path) -> bool {
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("safetensors"))
    {
        return true;
    }
    crate::files::read_head(path, 10)
        .ok()
        .and_then(|h| <[u8; 10]>::try_from(h).ok())
        .is_some_and(|head| {
            head[8] == b'{'
                && head[9] == b'"'
                && u64::from_le_bytes(head[..8].try_into().unwrap_or_default()) < 100_000_000
        })
}

/// A PyTorch checkpoint (a zip archive): it records no preset.
pub fn is_pth(path: &Path) -> bool {
    crate::files::read_head(path, 2).is_ok_and(|head| head == b"PK")
}

/// The inputs of a run.
#[derive(Debug)]
pub enum Inputs {
    /// Batch files (prepared scenes).
    Batches(Vec<PathBuf>),
    /// Track logs.
    Logs(Vec<Input>),
}

/// Why inputs could not be sorted.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// A path that cannot be read, or a log folder without logs (names the path).
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("give either batch files or track logs, not both")]
    Mixed,
}

/// `path: what`, caused by the OS error.
fn io(path: &Path, what: &str, e: std::io::Error) -> DataError {
    DataError {
        path: path.to_path_buf(),
        at: Location::default(),
        message: what.to_string(),
        source: Some(Box::new(e)),
    }
}

/// The batch files of one split in a folder written by `mtft prepare`:
/// `SPLIT.safetensors` or its shards `SPLIT-*.safetensors`, sorted (none: empty).
pub fn split_files(dir: &Path, split: &str) -> std::io::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for e in std::fs::read_dir(dir)? {
        let Ok(e) = e else { continue };
        let name = e.file_name().to_string_lossy().into_owned();
        if name == format!("{split}.safetensors")
            || (name.starts_with(&format!("{split}-")) && name.ends_with(".safetensors"))
        {
            files.push(e.path());
        }
    }
    files.sort();
    Ok(files)
}

/// Sorts inputs into batch files (files, or a folder written by `mtft prepare`: its test
/// split, or `all`) and logs (files or folders; `format` forces the reader, and with it
/// a file is never taken for a batch). Mixing the two is refused.
pub fn classify(paths: &[PathBuf], format: Option<Format>) -> Result<Inputs, InputError> {
    let mut batches = Vec::new();
    let mut logs = Vec::new();
    for p in paths {
        let meta = std::fs::metadata(p).map_err(|e| io(p, "cannot read", e))?;
        if meta.is_dir() && p.join("manifest.json").is_file() {
            let mut files: Vec<PathBuf> = Vec::new();
            for split in ["test", "all"] {
                let f = split_files(p, split).map_err(|e| io(p, "cannot list", e))?;
                if !f.is_empty() {
                    files = f;
                    break;
                }
            }
            if files.is_empty() {
                return Err(DataError::file(
                    p,
                    "a folder of `mtft prepare` without test*.safetensors or all*.safetensors",
                )
                .into());
            }
            batches.extend(files);
        } else if meta.is_file() && format.is_none() && is_safetensors(p) {
            batches.push(p.clone());
        } else {
            logs.extend(discover(p, format)?);
        }
    }
    match (batches.is_empty(), logs.is_empty()) {
        (false, false) => Err(InputError::Mixed),
        (false, true) => {
            // A batch file given twice is read once, as a log is.
            let mut seen = std::collections::HashSet::new();
            batches.retain(|b| seen.insert(std::fs::canonicalize(b).unwrap_or_else(|_| b.clone())));
            Ok(Inputs::Batches(batches))
        }
        _ => Ok(Inputs::Logs(crate::data::load::distinct(logs))),
    }
}
