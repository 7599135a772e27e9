//! Where the default weights of a preset are found: `PRESET.safetensors` in
//! `$MTFT_MODELS`, then `./models` (a checkout of the repository), then the places the
//! caller was installed with (the `mtft` command: beside its binary; the Python package:
//! inside it). The command and the binding search the same folders in the same order.

use std::path::{Path, PathBuf};

use crate::Preset;

/// The file name of a preset's default weights.
pub fn file_name(preset: Preset) -> String {
    format!("{preset}.safetensors")
}

/// The folders searched, in order: `$MTFT_MODELS` (when set and not empty), `./models`,
/// then `installed`.
pub fn search_dirs(installed: impl IntoIterator<Item = PathBuf>) -> Vec<PathBuf> {
    let mut dirs = Vec::new();
    if let Some(d) = std::env::var_os("MTFT_MODELS").filter(|d| !d.is_empty()) {
        dirs.push(PathBuf::from(d));
    }
    dirs.push(PathBuf::from("models"));
    dirs.extend(installed);
    dirs
}

/// The models folders of a program installed at `exe`: `target/release/mtft` -> the
/// repository's `models/`; `bin/mtft` -> `share/mtft/models`.
pub fn beside_program(exe: &Path) -> Vec<PathBuf> {
    match exe.parent() {
        Some(dir) => vec![dir.join("../../models"), dir.join("../share/mtft/models")],
        None => Vec::new(),
    }
}

/// The first `PRESET.safetensors` in `dirs`.
pub fn find(preset: Preset, dirs: &[PathBuf]) -> Option<PathBuf> {
    let name = file_name(preset);
    dirs.iter().map(|d| d.join(&name)).find(|p| p.is_file())
}
