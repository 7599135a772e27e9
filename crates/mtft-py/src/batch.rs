//! Batch files (core `batch`): `mtft.read_batch`, `mtft.write_batch`, and the dict both
//! (and `mtft.prepare`) use for a batch.

use std::collections::BTreeMap;
use std::path::PathBuf;

use mtft_core::batch::PRESET_KEY;
use mtft_core::data::scene::keys;
use mtft_core::{Batch, Preset};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::convert::{array_out, f32_array, mask_array, shape_str, sizes_array, Array};
use crate::error::{to_py, value_error};

/// Checks and reads the three arrays of a batch. With `model`, L must be the model's.
pub fn checked_arrays(
    history: &Bound<'_, PyAny>,
    observed: &Bound<'_, PyAny>,
    scene_sizes: &Bound<'_, PyAny>,
    model: Option<(usize, Preset)>,
) -> PyResult<(Array<f32>, Array<u8>, Vec<usize>)> {
    let history = f32_array(history, "history")?;
    let hs = &history.shape;
    if hs.len() != 3 || hs[2] != 2 {
        let l = model.map_or("L".to_string(), |(l, _)| l.to_string());
        return Err(value_error(format!(
            "history must have shape [N, {l}, 2] (N vehicles, L history steps of x, y), got shape {}",
            shape_str(hs)
        )));
    }
    let (n, l) = (hs[0], hs[1]);
    if let Some((expected, preset)) = model {
        if l != expected {
            return Err(value_error(format!(
                "history has L = {l} steps (shape {}), the {preset} model expects L = {expected}",
                shape_str(hs)
            )));
        }
    }
    let observed = mask_array(observed, "observed")?;
    if observed.shape != [n, l] {
        return Err(value_error(format!(
            "observed must have shape [N, L] = {} like history, got shape {}",
            shape_str(&[n, l]),
            shape_str(&observed.shape)
        )));
    }
    let sizes = sizes_array(scene_sizes, "scene_sizes")?;
    if mtft_core::batch::total_rows(&sizes) != Some(n) {
        let total = mtft_core::batch::total_rows(&sizes)
            .map_or_else(|| "more than 2^64".to_string(), |t| t.to_string());
        return Err(value_error(format!(
            "scene_sizes sum to {total}, but history has N = {n} rows \
             (rows per scene, each scene's target first)"
        )));
    }
    Ok((history, observed, sizes))
}

/// The future `[B, T, 2]` of a batch of B scenes: returns values and T.
fn checked_future(future: &Bound<'_, PyAny>, scenes: usize) -> PyResult<(Vec<f32>, usize)> {
    let f = f32_array(future, "future")?;
    if f.shape.len() != 3 || f.shape[0] != scenes || f.shape[2] != 2 || f.shape[1] == 0 {
        return Err(value_error(format!(
            "future must have shape [B, T, 2] with B = {scenes} (one row per scene), got shape {}",
            shape_str(&f.shape)
        )));
    }
    let t = f.shape[1];
    Ok((f.data, t))
}

fn decode<T: serde::de::DeserializeOwned>(
    meta: &BTreeMap<String, String>,
    key: &str,
    scenes: usize,
    len: impl Fn(&T) -> usize,
    source: &str,
) -> PyResult<Option<T>> {
    let Some(text) = meta.get(key) else {
        return Ok(None);
    };
    let v: T = serde_json::from_str(text)
        .map_err(|e| value_error(format!("{source}: metadata `{key}`: {e}")))?;
    if len(&v) != scenes {
        return Err(value_error(format!(
            "{source}: metadata `{key}` has {} entries for {scenes} scenes",
            len(&v)
        )));
    }
    Ok(Some(v))
}

/// A batch as the dict of the Python API: the arrays, the raw metadata, and the scene
/// metadata of `mtft prepare` decoded (each `None` when the batch does not carry it).
pub fn batch_dict<'py>(py: Python<'py>, b: &Batch, source: &str) -> PyResult<Bound<'py, PyDict>> {
    let (n, l, s) = (b.num_rows(), b.history_len, b.num_scenes());
    let d = PyDict::new(py);
    d.set_item("history", array_out(py, b.history.clone(), &[n, l, 2])?)?;
    d.set_item("observed", array_out(py, b.observed.clone(), &[n, l])?)?;
    let sizes: Vec<i64> = b.scene_sizes.iter().map(|&x| x as i64).collect();
    d.set_item("scene_sizes", array_out(py, sizes, &[s])?)?;
    match &b.future {
        Some(f) => d.set_item("future", array_out(py, f.clone(), &[s, b.future_len, 2])?)?,
        None => d.set_item("future", py.None())?,
    }
    match &b.future_observed {
        Some(m) => d.set_item(
            "future_observed",
            array_out(py, m.clone(), &[s, b.future_len])?,
        )?,
        None => d.set_item("future_observed", py.None())?,
    }
    let m = &b.metadata;
    d.set_item("preset", m.get(PRESET_KEY))?;
    d.set_item(
        "target_ids",
        decode::<Vec<String>>(m, keys::TARGET_IDS, s, Vec::len, source)?,
    )?;
    match decode::<Vec<f64>>(m, keys::PREDICTION_TIMES, s, Vec::len, source)? {
        Some(t) => d.set_item("prediction_times", array_out(py, t, &[s])?)?,
        None => d.set_item("prediction_times", py.None())?,
    }
    d.set_item(
        "recordings",
        decode::<Vec<String>>(m, keys::RECORDINGS, s, Vec::len, source)?,
    )?;
    d.set_item(
        "row_ids",
        decode::<Vec<Vec<String>>>(m, keys::ROW_IDS, s, Vec::len, source)?,
    )?;
    match decode::<Vec<[f64; 6]>>(m, keys::SCENE_FRAMES, s, Vec::len, source)? {
        Some(f) => d.set_item("scene_frames", array_out(py, f.concat(), &[s, 6])?)?,
        None => d.set_item("scene_frames", py.None())?,
    }
    d.set_item("metadata", m.clone())?;
    Ok(d)
}

/// Reads a batch file (``mtft prepare`` output, or any file with ``history``,
/// ``observed`` and ``scene_sizes``).
///
/// Returns a dict: ``history`` float32 ``[N, L, 2]``, ``observed`` uint8 ``[N, L]``,
/// ``scene_sizes`` int64 ``[B]``, ``future`` float32 ``[B, T, 2]`` or None,
/// ``future_observed`` uint8 ``[B, T]`` (1 where the truth of a future step is known) or
/// None (every step known, or no future), ``preset``
/// (str or None), the scene metadata of ``mtft prepare`` when the file has it
/// (``target_ids``, ``prediction_times`` float64 ``[B]`` seconds, ``recordings``,
/// ``row_ids``, ``scene_frames`` float64 ``[B, 6]``; else None), and ``metadata``, every
/// metadata string of the file. ``OSError`` when the file cannot be read,
/// ``ValueError`` when it is not a valid batch file.
#[pyfunction]
pub fn read_batch<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let batch = py.detach(|| Batch::read(&path)).map_err(to_py)?;
    batch_dict(py, &batch, &path.display().to_string())
}

fn get<'py>(d: &Bound<'py, PyDict>, key: &str) -> PyResult<Option<Bound<'py, PyAny>>> {
    Ok(d.get_item(key)?.filter(|v| !v.is_none()))
}

fn metadata_map(obj: &Bound<'_, PyAny>) -> PyResult<BTreeMap<String, String>> {
    obj.extract::<BTreeMap<String, String>>()
        .map_err(|_| value_error("metadata must be a dict of str to str"))
}

/// Writes a batch file that ``mtft predict`` (and :func:`read_batch`) read.
///
/// Give the arrays (``history`` ``[N, L, 2]``, ``observed`` ``[N, L]``, ``scene_sizes``
/// ``[B]``, optionally ``future`` ``[B, T, 2]`` and ``future_observed`` ``[B, T]``, 1
/// where a future step is known), or one dict as returned by
/// :func:`read_batch` or :func:`prepare` in place of ``history``. ``metadata`` (str to
/// str) is stored in the file; ``preset`` sets ``mtft.preset``. The file is written whole
/// or not at all.
#[pyfunction]
#[pyo3(signature = (path, history, observed=None, scene_sizes=None, future=None, *, future_observed=None, metadata=None, preset=None))]
#[allow(clippy::too_many_arguments)]
pub fn write_batch(
    py: Python<'_>,
    path: PathBuf,
    history: &Bound<'_, PyAny>,
    observed: Option<&Bound<'_, PyAny>>,
    scene_sizes: Option<&Bound<'_, PyAny>>,
    future: Option<&Bound<'_, PyAny>>,
    future_observed: Option<&Bound<'_, PyAny>>,
    metadata: Option<&Bound<'_, PyAny>>,
    preset: Option<&str>,
) -> PyResult<()> {
    let mut meta = BTreeMap::new();
    let (history, observed, scene_sizes, future, future_observed) = match history.cast::<PyDict>() {
        Ok(d) => {
            if observed.is_some()
                || scene_sizes.is_some()
                || future.is_some()
                || future_observed.is_some()
            {
                return Err(value_error(
                    "give either a batch dict or the arrays history, observed, scene_sizes, not both",
                ));
            }
            let need = |key: &str| {
                get(d, key)?.ok_or_else(|| value_error(format!("the batch dict has no `{key}`")))
            };
            if let Some(m) = get(d, "metadata")? {
                meta = metadata_map(&m)?;
            }
            if let Some(p) = get(d, "preset")? {
                meta.insert(PRESET_KEY.to_string(), p.extract::<String>()?);
            }
            (
                need("history")?,
                need("observed")?,
                need("scene_sizes")?,
                get(d, "future")?,
                get(d, "future_observed")?,
            )
        }
        Err(_) => {
            let missing = |name: &str| value_error(format!("write_batch needs `{name}`"));
            (
                history.clone(),
                observed.ok_or_else(|| missing("observed"))?.clone(),
                scene_sizes.ok_or_else(|| missing("scene_sizes"))?.clone(),
                future.cloned(),
                future_observed.cloned(),
            )
        }
    };
    if let Some(m) = metadata {
        meta.extend(metadata_map(m)?);
    }
    if let Some(p) = preset {
        let p = p.parse::<Preset>().map_err(to_py)?;
        meta.insert(PRESET_KEY.to_string(), p.name().to_string());
    }
    let (h, o, sizes) = checked_arrays(&history, &observed, &scene_sizes, None)?;
    let (future, future_len) = match future {
        Some(f) => {
            let (v, t) = checked_future(&f, sizes.len())?;
            (Some(v), t)
        }
        None => (None, 0),
    };
    let future_observed = match future_observed {
        Some(m) => {
            let m = mask_array(&m, "future_observed")?;
            if future.is_none() || m.shape != [sizes.len(), future_len] {
                return Err(value_error(format!(
                    "future_observed must have shape [B, T] = {} like future, got shape {}",
                    shape_str(&[sizes.len(), future_len]),
                    shape_str(&m.shape)
                )));
            }
            Some(m.data)
        }
        None => None,
    };
    let batch = Batch {
        history_len: h.shape[1],
        history: h.data,
        observed: o.data,
        scene_sizes: sizes,
        future,
        future_observed,
        future_len,
        metadata: meta,
    };
    py.detach(|| batch.write(&path)).map_err(to_py)
}

/// A list of str as a Python list (for the prepare report).
pub fn str_list<'py>(py: Python<'py>, items: &[String]) -> PyResult<Bound<'py, PyList>> {
    PyList::new(py, items)
}
