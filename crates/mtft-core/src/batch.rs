//! The batch file: the project's interchange format for prepared scenes.
//!
//! A safetensors file with
//! * `history` f32 `[N, L, 2]`: positions in metres, relative to each scene's target,
//! * `observed` u8 `[N, L]`: 1 where the position was observed,
//! * `scene_sizes` i64 `[B]`: rows per scene; row 0 of each scene is its target,
//! * optionally `future` f32 `[B, T, 2]`: the targets' ground truth,
//! * optionally `future_observed` u8 `[B, T]` (only with `future`): 1 where the truth of
//!   that step is known; absent means every step is known. A forecast at a log's end
//!   knows little or none of its future; unknown steps hold 0 in `future`,
//!
//! and string metadata; `mtft.preset` names the preset the scenes were built for.
//! Predictions are written the same way with a single tensor `prediction` f32 `[B, T, 2]`.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::Path;

use safetensors::{Dtype, SafeTensors};

use crate::config::Preset;
use crate::error::{Error, Result};

/// Metadata key holding the preset name.
pub const PRESET_KEY: &str = "mtft.preset";

/// Prepared scenes in memory (plain row-major data, no tensors).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch {
    /// `[N, L, 2]`
    pub history: Vec<f32>,
    /// `[N, L]`, 0 or 1.
    pub observed: Vec<u8>,
    /// `[B]`, each at least 1, summing to N.
    pub scene_sizes: Vec<usize>,
    /// History steps L.
    pub history_len: usize,
    /// `[B, T, 2]` when the ground truth is known (of some steps at least).
    pub future: Option<Vec<f32>>,
    /// `[B, T]`, 0 or 1: which steps of `future` are known (`None`: all of them).
    pub future_observed: Option<Vec<u8>>,
    /// Future steps T (0 when there is no future).
    pub future_len: usize,
    /// Free-form string metadata (preset, sources, target ids, ...).
    pub metadata: BTreeMap<String, String>,
}

impl Batch {
    /// Vehicles N over all scenes (saturating: a sum past `usize::MAX` fails
    /// [`Batch::validate`]).
    pub fn num_rows(&self) -> usize {
        total_rows(&self.scene_sizes).unwrap_or(usize::MAX)
    }

    /// Scenes B.
    pub fn num_scenes(&self) -> usize {
        self.scene_sizes.len()
    }

    /// Row range of each scene; the first row of each is its target.
    pub fn scene_ranges(&self) -> Vec<Range<usize>> {
        let mut start = 0;
        self.scene_sizes
            .iter()
            .map(|&s| {
                let r = start..start + s;
                start += s;
                r
            })
            .collect()
    }

    pub fn preset(&self) -> Option<Result<Preset>> {
        self.metadata.get(PRESET_KEY).map(|p| p.parse())
    }

    /// The preset the batch records when its scenes do not go with `preset` (another
    /// rate or kind of road, [`Preset::compatible`]); `None` when it records none or a
    /// compatible one. Models run only on batches of a compatible preset.
    pub fn incompatible_preset(&self, preset: Preset) -> Result<Option<Preset>> {
        match self.preset() {
            Some(p) => {
                let p = p?;
                Ok((!p.compatible(preset)).then_some(p))
            }
            None => Ok(None),
        }
    }

    /// Whether step `k` of scene `i`'s future is known.
    pub fn future_known(&self, scene: usize, k: usize) -> bool {
        self.future.is_some()
            && self
                .future_observed
                .as_ref()
                .is_none_or(|m| m[scene * self.future_len + k] == 1)
    }

    /// Whether every step of scene `i`'s future is known.
    pub fn future_complete(&self, scene: usize) -> bool {
        (0..self.future_len).all(|k| self.future_known(scene, k))
    }

    /// Scoring and training need the whole truth: an error naming the first scene whose
    /// future is not known at every step (`what`: what needs it).
    pub fn require_complete_future(&self, what: &str) -> Result<()> {
        match (0..self.num_scenes()).find(|&i| !self.future_complete(i)) {
            None => Ok(()),
            Some(i) => Err(Error::Input(format!(
                "scene {i} has future steps with no ground truth (future_observed is 0 there): \
                 {what} needs the whole future of every scene"
            ))),
        }
    }

    /// Concatenates batches of the same L and T (metadata of the first is kept).
    pub fn concat(batches: Vec<Batch>) -> Result<Batch> {
        let mut iter = batches.into_iter();
        let Some(mut out) = iter.next() else {
            return Err(Error::Input("no batches to concatenate".into()));
        };
        for b in iter {
            if b.history_len != out.history_len
                || b.future_len != out.future_len
                || b.future.is_some() != out.future.is_some()
            {
                return Err(Error::Input(format!(
                    "cannot concatenate batches with L = {}, T = {} and L = {}, T = {} \
                     (or with and without future)",
                    out.history_len, out.future_len, b.history_len, b.future_len
                )));
            }
            if out.future_observed.is_some() || b.future_observed.is_some() {
                let t = out.future_len;
                let mask = out
                    .future_observed
                    .get_or_insert_with(|| vec![1; out.scene_sizes.len() * t]);
                match b.future_observed {
                    Some(m) => mask.extend(m),
                    None => mask.extend(std::iter::repeat_n(1, b.scene_sizes.len() * t)),
                }
            }
            out.history.extend(b.history);
            out.observed.extend(b.observed);
            out.scene_sizes.extend(b.scene_sizes);
            if let (Some(f), Some(g)) = (out.future.as_mut(), b.future) {
                f.extend(g);
            }
        }
        Ok(out)
    }

    /// Checks that all arrays agree in shape and that `observed` is 0/1.
    pub fn validate(&self) -> Result<()> {
        let l = self.history_len;
        if l == 0 {
            return Err(Error::Input("history has 0 steps".into()));
        }
        if let Some(i) = self.scene_sizes.iter().position(|&s| s == 0) {
            return Err(Error::Input(format!(
                "scene {i} has no rows (scene_sizes[{i}] = 0)"
            )));
        }
        let Some(n) = total_rows(&self.scene_sizes) else {
            return Err(Error::Input(
                "scene_sizes sum to more than 2^64 rows".into(),
            ));
        };
        if n.checked_mul(l * 2) != Some(self.history.len()) {
            return Err(Error::Input(format!(
                "history has {} values, expected N*L*2 = {n}*{l}*2 (N = sum of scene_sizes)",
                self.history.len()
            )));
        }
        if n.checked_mul(l) != Some(self.observed.len()) {
            return Err(Error::Input(format!(
                "observed has {} values, expected N*L = {n}*{l}",
                self.observed.len()
            )));
        }
        if let Some(i) = self.observed.iter().position(|&o| o > 1) {
            return Err(Error::Input(format!(
                "observed[{}, {}] = {}, expected 0 or 1",
                i / l,
                i % l,
                self.observed[i]
            )));
        }

        if let Some(f) = &self.future {
            let (b, t) = (self.num_scenes(), self.future_len);
            if t == 0 || f.len() != b * t * 2 {
                return Err(Error::Input(format!(
                    "future has {} values, expected B*T*2 with B = {b}, T = {t}",
                    f.len()
                )));
            }
        }
        if let Some(m) = &self.future_observed {
            let (b, t) = (self.num_scenes(), self.future_len);
            if self.future.is_none() {
                return Err(Error::Input(
                    "future_observed is given without future".into(),
                ));
            }
            if m.len() != b * t {
                return Err(Error::Input(format!(
                    "future_observed has {} values, expected B*T with B = {b}, T = {t}",
                    m.len()
                )));
            }
            if let Some(i) = m.iter().position(|&o| o > 1) {
                return Err(Error::Input(format!(
                    "future_observed[{}, {}] = {}, expected 0 or 1",
                    i / t,
                    i % t,
                    m[i]
                )));
            }
        }
        Ok(())
    }

    /// Checks that every observed position is one (finite, within [`MAX_POSITION`]):
    /// what the model refuses is neither read from nor written to a batch file.
    pub fn check_positions(&self) -> Result<()> {
        let l = self.history_len;
        for (i, (&o, xy)) in self
            .observed
            .iter()
            .zip(self.history.chunks_exact(2))
            .enumerate()
        {
            if let Some(e) = (o == 1).then(|| position_error(i, l, xy)).flatten() {
                return Err(Error::Input(e));
            }
        }
        Ok(())
    }

    /// Reads a batch file, checking names, dtypes, shapes and observed positions.
    pub fn read(path: impl AsRef<Path>) -> Result<Batch> {
        let path = path.as_ref();
        let bytes = crate::files::read_regular(path).map_err(|e| Error::io(path, e))?;
        let st = SafeTensors::deserialize(&bytes).map_err(|e| Error::Safetensors {
            path: path.into(),
            reason: e.to_string(),
        })?;
        let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| Error::Safetensors {
            path: path.into(),
            reason: e.to_string(),
        })?;
        let metadata: BTreeMap<String, String> = meta
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();

        let history = tensor(path, &st, "history", Dtype::F32, 3)?;
        let (n, l) = (history.0[0], history.0[1]);
        if history.0[2] != 2 {
            return Err(shape_error(path, "history", "[N, L, 2]", &history.0));
        }
        let observed = tensor(path, &st, "observed", Dtype::U8, 2)?;
        if observed.0 != [n, l] {
            return Err(shape_error(
                path,
                "observed",
                &format!("[{n}, {l}]"),
                &observed.0,
            ));
        }
        let sizes = tensor(path, &st, "scene_sizes", Dtype::I64, 1)?;
        let scene_sizes = sizes
            .1
            .chunks_exact(8)
            .enumerate()
            .map(|(i, c)| {
                let v = i64::from_le_bytes(c.try_into().expect("chunk of 8"));
                usize::try_from(v).ok().filter(|&v| v > 0).ok_or_else(|| {
                    Error::Input(format!(
                        "{}: scene_sizes[{i}] = {v}, expected > 0",
                        path.display()
                    ))
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let (future, future_len) = if st.names().contains(&"future") {
            let f = tensor(path, &st, "future", Dtype::F32, 3)?;
            if f.0[0] != scene_sizes.len() || f.0[2] != 2 {
                return Err(shape_error(
                    path,
                    "future",
                    &format!("[{}, T, 2]", scene_sizes.len()),
                    &f.0,
                ));
            }
            (Some(f32s(&f.1)), f.0[1])
        } else {
            (None, 0)
        };
        let future_observed = if st.names().contains(&"future_observed") {
            let m = tensor(path, &st, "future_observed", Dtype::U8, 2)?;
            if future.is_none() || m.0 != [scene_sizes.len(), future_len] {
                return Err(shape_error(
                    path,
                    "future_observed",
                    &format!("[{}, {future_len}] (with future)", scene_sizes.len()),
                    &m.0,
                ));
            }
            Some(m.1.to_vec())
        } else {
            None
        };
        let batch = Batch {
            history: f32s(&history.1),
            observed: observed.1.to_vec(),
            scene_sizes,
            history_len: l,
            future,
            future_observed,
            future_len,
            metadata,
        };
        match total_rows(&batch.scene_sizes) {
            Some(rows) if rows == n => {}
            rows => {
                return Err(Error::Input(format!(
                    "{}: scene_sizes sum to {}, but history has N = {n} rows",
                    path.display(),
                    rows.map_or_else(|| "more than 2^64".to_string(), |r| r.to_string())
                )))
            }
        }
        batch
            .validate()
            .and_then(|()| batch.check_positions())
            .map_err(|e| Error::Input(format!("{}: {e}", path.display())))?;
        Ok(batch)
    }

    /// Writes the batch whole or not at all (a temporary file renamed into place).
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        self.validate()?;
        self.check_positions()?;
        let (n, l) = (self.num_rows(), self.history_len);
        let sizes: Vec<u8> = self
            .scene_sizes
            .iter()
            .flat_map(|&s| (s as i64).to_le_bytes())
            .collect();
        let mut tensors = vec![
            (
                "history".to_string(),
                Dtype::F32,
                vec![n, l, 2],
                f32_bytes(&self.history),
            ),
            (
                "observed".to_string(),
                Dtype::U8,
                vec![n, l],
                self.observed.clone(),
            ),
            (
                "scene_sizes".to_string(),
                Dtype::I64,
                vec![self.num_scenes()],
                sizes,
            ),
        ];
        if let Some(f) = &self.future {
            tensors.push((
                "future".to_string(),
                Dtype::F32,
                vec![self.num_scenes(), self.future_len, 2],
                f32_bytes(f),
            ));
        }
        if let Some(m) = &self.future_observed {
            tensors.push((
                "future_observed".to_string(),
                Dtype::U8,
                vec![self.num_scenes(), self.future_len],
                m.clone(),
            ));
        }
        write_tensors(path.as_ref(), tensors, &self.metadata)
    }
}

/// The largest observed position a batch may hold, metres from its scene's origin.
/// Beyond it a value is no position on Earth but a forged or corrupted number, whose
/// square (or the model's first layer) would overflow f32 into a NaN prediction.
pub const MAX_POSITION: f32 = 1e9;

/// Why the observed position `xy` of flat step `i` (row `i / l`, step `i % l`) is not
/// usable, if it is not.
pub fn position_error(i: usize, l: usize, xy: &[f32]) -> Option<String> {
    let (row, step) = (i / l, i % l);
    if !xy.iter().all(|v| v.is_finite()) {
        Some(format!(
            "history[{row}, {step}] = ({:?}, {:?}) is observed but not finite \
             (mark it missing with observed = 0)",
            xy[0], xy[1]
        ))
    } else if xy.iter().any(|v| v.abs() > MAX_POSITION) {
        Some(format!(
            "history[{row}, {step}] = ({:?}, {:?}) is observed but more than {MAX_POSITION:e} m \
             from the scene's origin: not a position",
            xy[0], xy[1]
        ))
    } else {
        None
    }
}

/// The rows N of scenes of these sizes, or `None` when the sum overflows (a forged
/// `scene_sizes` such as `[2^63-1, 2^63-1, 11]` must not wrap around to a small N).
pub fn total_rows(scene_sizes: &[usize]) -> Option<usize> {
    scene_sizes
        .iter()
        .try_fold(0usize, |a, &s| a.checked_add(s))
}

/// Writes `prediction` f32 `[B, T, 2]` with the given metadata.
pub fn write_prediction(
    path: impl AsRef<Path>,
    prediction: &[f32],
    future_len: usize,
    metadata: &BTreeMap<String, String>,
) -> Result<()> {
    let b = prediction.len() / (future_len * 2).max(1);
    write_tensors(
        path.as_ref(),
        vec![(
            "prediction".to_string(),
            Dtype::F32,
            vec![b, future_len, 2],
            f32_bytes(prediction),
        )],
        metadata,
    )
}

/// Reads `prediction` f32 `[B, T, 2]` back: returns the values and T.
pub fn read_prediction(path: impl AsRef<Path>) -> Result<(Vec<f32>, usize)> {
    let path = path.as_ref();
    let bytes = crate::files::read_regular(path).map_err(|e| Error::io(path, e))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| Error::Safetensors {
        path: path.into(),
        reason: e.to_string(),
    })?;
    let (shape, data) = tensor(path, &st, "prediction", Dtype::F32, 3)?;
    Ok((f32s(data), shape[1]))
}

/// Serialises named raw tensors to `path` through a temporary file in the same folder.
pub(crate) fn write_tensors(
    path: &Path,
    tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>,
    metadata: &BTreeMap<String, String>,
) -> Result<()> {
    let views = tensors
        .iter()
        .map(|(name, dtype, shape, data)| {
            safetensors::tensor::TensorView::new(*dtype, shape.clone(), data)
                .map(|v| (name.clone(), v))
                .map_err(|e| Error::Input(format!("tensor `{name}`: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let meta = (!metadata.is_empty()).then(|| metadata.clone().into_iter().collect());
    let bytes = safetensors::tensor::serialize(views, meta).map_err(|e| Error::Safetensors {
        path: path.into(),
        reason: e.to_string(),
    })?;
    write_atomically(path, &canonical_header(bytes))
}

/// safetensors serialises the metadata from a `HashMap`, in a different order on every
/// run. Rewrites the JSON header with sorted keys, so that the same batch always gives
/// the same bytes (the data offsets are relative to the data section: unchanged).
fn canonical_header(bytes: Vec<u8>) -> Vec<u8> {
    type Header = BTreeMap<String, serde_json::Value>;
    let Some(n) = bytes
        .get(..8)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map(|b| u64::from_le_bytes(b) as usize)
    else {
        return bytes;
    };
    let Some(Ok(mut header)) = bytes.get(8..8 + n).map(serde_json::from_slice::<Header>) else {
        return bytes;
    };
    if let Some(meta) = header.remove("__metadata__") {
        let sorted: BTreeMap<String, serde_json::Value> = match meta {
            serde_json::Value::Object(m) => m.into_iter().collect(),
            _ => return bytes,
        };
        header.insert("__metadata__".into(), serde_json::json!(sorted));
    }
    let Ok(mut text) = serde_json::to_vec(&header) else {
        return bytes;
    };
    text.resize(text.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - n);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

/// Writes `bytes` to a temporary file beside `path`, then renames it into place, so a
/// reader never sees a half-written file. What is at `path` decides how:
/// * a device, FIFO or socket (`/dev/null`, `/dev/stdout`) is written into, never
///   replaced by a regular file;
/// * a symbolic link stays: its target is replaced, by a temporary file in the target's
///   own folder (a rename across folders is not atomic);
/// * an existing file keeps its permission bits (a private 0600 file stays private);
/// * a read-only file is refused (the rename would replace it despite its bits).
///
/// The temporary has a short name of its own ([`crate::tempfiles::name_in`]) and is
/// registered while it exists, so a signal handler can remove it
/// ([`crate::tempfiles::remove_all`]).
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    match std::fs::metadata(path) {
        Ok(m) if !m.is_file() && !m.is_dir() => {
            let result = std::fs::OpenOptions::new()
                .write(true)
                .open(path)
                .and_then(|mut f| f.write_all(bytes).and_then(|()| f.flush()));
            return result.map_err(|e| Error::io(path, e));
        }
        _ => {}
    }
    let target = link_target(path).map_err(|e| Error::io(path, e))?;
    let path = target.as_path();
    let existing = std::fs::metadata(path).ok().filter(|m| m.is_file());
    if let Some(m) = &existing {
        // Also root, whom the bits do not stop, is told: the user marked it read-only.
        let denied = m.permissions().readonly()
            || std::fs::OpenOptions::new()
                .write(true)
                .open(path)
                .is_err_and(|e| e.kind() == std::io::ErrorKind::PermissionDenied);
        if denied {
            return Err(Error::io(
                path,
                std::io::Error::new(
                    std::io::ErrorKind::PermissionDenied,
                    "the file is read-only: not replaced",
                ),
            ));
        }
    }
    let mode = existing.map(|m| m.permissions());
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let name = path.file_name().unwrap_or_default();
    let result = (|| {
        let (tmp, mut f) =
            crate::tempfiles::Temporary::create(crate::tempfiles::name_in(dir, name))?;
        // Before any byte is written: the data is never readable under looser bits.
        if let Some(mode) = &mode {
            f.set_permissions(mode.clone())?;
        }
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        tmp.rename_to(path)
    })();
    result.map_err(|e| Error::io(path, e))
}

/// The file a chain of symbolic links at `path` ends at (`path` itself when it is not
/// a link; the dangling end of a broken chain, which is then created).
fn link_target(path: &Path) -> std::io::Result<std::path::PathBuf> {
    let mut p = path.to_path_buf();
    for _ in 0..40 {
        match std::fs::symlink_metadata(&p) {
            Ok(m) if m.file_type().is_symlink() => {
                let next = std::fs::read_link(&p)?;
                p = match p.parent() {
                    Some(dir) if next.is_relative() => dir.join(next),
                    _ => next,
                };
            }
            _ => return Ok(p),
        }
    }
    Err(std::io::Error::other("too many levels of symbolic links"))
}

fn tensor<'a>(
    path: &Path,
    st: &SafeTensors<'a>,
    name: &str,
    dtype: Dtype,
    rank: usize,
) -> Result<(Vec<usize>, &'a [u8])> {
    let view = st.tensor(name).map_err(|_| Error::MissingTensor {
        path: path.into(),
        name: name.into(),
        expected: vec![],
    })?;
    if view.dtype() != dtype {
        return Err(Error::WrongDtype {
            path: path.into(),
            name: name.into(),
            expected: format!("{dtype:?}"),
            found: format!("{:?}", view.dtype()),
        });
    }
    if view.shape().len() != rank {
        return Err(Error::WrongShape {
            path: path.into(),
            name: name.into(),
            expected: vec![0; rank],
            found: view.shape().to_vec(),
        });
    }
    Ok((view.shape().to_vec(), view.data()))
}

fn shape_error(path: &Path, name: &str, expected: &str, found: &[usize]) -> Error {
    Error::Input(format!(
        "{}: tensor `{name}` has shape {found:?}, expected {expected}",
        path.display()
    ))
}

fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("chunk of 4")))
        .collect()
}

fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Batch {
        Batch {
            history: (0..3 * 4 * 2).map(|i| i as f32 * 0.5).collect(),
            observed: vec![1, 0, 1, 1, 1, 1, 1, 1, 0, 0, 0, 1],
            scene_sizes: vec![1, 2],
            history_len: 4,
            future: Some(vec![0.25; 2 * 3 * 2]),
            future_observed: None,
            future_len: 3,
            metadata: [(PRESET_KEY.to_string(), "argoverse".to_string())].into(),
        }
    }

    #[test]
    fn a_batch_of_another_rate_or_road_names_its_preset() {
        let mut b = sample();
        assert_eq!(b.incompatible_preset(Preset::Argoverse).unwrap(), None);
        assert_eq!(b.incompatible_preset(Preset::Iargoverse).unwrap(), None);
        assert_eq!(
            b.incompatible_preset(Preset::Highd).unwrap(),
            Some(Preset::Argoverse)
        );
        b.metadata.insert(PRESET_KEY.into(), "nonsense".into());
        assert!(b.incompatible_preset(Preset::Highd).is_err());
        b.metadata.clear();
        assert_eq!(b.incompatible_preset(Preset::Highd).unwrap(), None);
    }

    #[test]
    fn unknown_future_steps_round_trip_and_are_refused_for_scoring() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("b.safetensors");
        let mut b = sample();
        b.require_complete_future("evaluation").unwrap();
        b.future_observed = Some(vec![1, 1, 1, 1, 0, 0]);
        b.write(&p).unwrap();
        let back = Batch::read(&p).unwrap();
        assert_eq!(back, b);
        assert!(back.future_complete(0) && !back.future_complete(1));
        assert!(back.future_known(1, 0) && !back.future_known(1, 1));
        let e = back
            .require_complete_future("evaluation")
            .unwrap_err()
            .to_string();
        assert!(e.contains("scene 1") && e.contains("evaluation"), "{e}");
        // Concatenated with a batch that knows all of its future: the mask covers both.
        let all = Batch::concat(vec![sample(), back]).unwrap();
        assert_eq!(
            all.future_observed,
            Some(vec![1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0])
        );
        b.future_observed = Some(vec![1, 1, 2, 1, 0, 0]);
        assert!(b
            .validate()
            .unwrap_err()
            .to_string()
            .contains("future_observed[0, 2] = 2"));
        b.future_observed = Some(vec![1; 5]);
        assert!(b.validate().is_err());
    }

    #[test]
    fn round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("b.safetensors");
        let b = sample();
        b.write(&p).unwrap();
        assert_eq!(Batch::read(&p).unwrap(), b);
        assert_eq!(b.scene_ranges(), vec![0..1, 1..3]);
    }

    #[test]
    fn inconsistent_shapes_are_refused() {
        let mut b = sample();
        b.scene_sizes = vec![1, 3];
        assert!(b
            .validate()
            .unwrap_err()
            .to_string()
            .contains("history has 24 values"));
        let mut b = sample();
        b.observed[5] = 2;
        assert!(b
            .validate()
            .unwrap_err()
            .to_string()
            .contains("observed[1, 1] = 2"));
    }

    #[test]
    fn garbage_file_names_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("junk.safetensors");
        std::fs::write(&p, b"not a tensor file").unwrap();
        let e = Batch::read(&p).unwrap_err().to_string();
        assert!(e.contains("junk.safetensors"), "{e}");
    }
}
