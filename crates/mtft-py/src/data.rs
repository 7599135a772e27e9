//! Track logs to scenes (core `data`): `mtft.prepare`, the readers and the scene builder
//! of `mtft prepare`, in memory.
//!
//! The scenes are those `mtft prepare INPUT --preset P --split none` writes to
//! `all.safetensors`, in the same order (inputs in discovery order, recordings in file
//! order, scenes in builder order), with the same metadata.

use std::collections::BTreeSet;
use std::path::PathBuf;

use mtft_core::data::load::{self, LoadError, Pace};
use mtft_core::data::scene::{
    self, BuildOptions, FutureRule, NeighbourRule, PredictionTime, TargetRule,
};
use mtft_core::data::{CsvLayout, Format, LengthUnit, ReadOptions, TimeUnit};
use mtft_core::Preset;
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyInt, PyString};

use crate::batch::{batch_dict, str_list};
use crate::error::{load_to_py, to_py, value_error};

fn parse<T: std::str::FromStr<Err = String>>(value: Option<&str>) -> PyResult<Option<T>> {
    value
        .map(|v| v.parse::<T>().map_err(value_error))
        .transpose()
}

/// A count or length argument: a whole number that fits in `usize`, else a `ValueError`
/// naming it (where pyo3 would raise `OverflowError` or `TypeError`). None stays None.
pub(crate) fn size_arg(name: &str, value: Option<&Bound<'_, PyAny>>) -> PyResult<Option<usize>> {
    let Some(v) = value.filter(|v| !v.is_none()) else {
        return Ok(None);
    };
    if v.is_instance_of::<PyBool>() || !v.is_instance_of::<PyInt>() {
        let kind = v.get_type().name()?;
        return Err(value_error(format!(
            "{name} must be an integer, got {kind}"
        )));
    }
    match v
        .extract::<u64>()
        .ok()
        .and_then(|n| usize::try_from(n).ok())
    {
        Some(n) => Ok(Some(n)),
        None => Err(value_error(format!(
            "{name} {v} is out of range: expected a whole number from 0 to {}",
            usize::MAX
        ))),
    }
}

/// `path` as one path or a list of them.
fn paths(obj: &Bound<'_, PyAny>) -> PyResult<Vec<PathBuf>> {
    if let Ok(p) = obj.extract::<PathBuf>() {
        return Ok(vec![p]);
    }
    let list: Vec<PathBuf> = obj
        .extract()
        .map_err(|_| value_error("path must be a path (str or os.PathLike) or a list of paths"))?;
    if list.is_empty() {
        return Err(value_error(
            "path is an empty list: give at least one log file or folder",
        ));
    }
    Ok(list)
}

/// `targets` as a rule name (`auto`, `dataset`, `all`, `ids:7,12`) or a list of ids.
fn targets(obj: &Bound<'_, PyAny>) -> PyResult<TargetRule> {
    if let Ok(s) = obj.cast::<PyString>() {
        return s.to_cow()?.parse::<TargetRule>().map_err(value_error);
    }
    let ids: Vec<String> = obj.extract().map_err(|_| {
        value_error(
            "targets must be auto, dataset, all, ids:ID,ID,... or a list of track ids (str)",
        )
    })?;
    let ids: BTreeSet<String> = ids.into_iter().collect();
    if ids.is_empty() {
        return Err(value_error("targets is an empty list of ids"));
    }
    Ok(TargetRule::Ids(ids))
}

/// `at` as `"end"`, seconds, or a list of them.
fn times(obj: &Bound<'_, PyAny>) -> PyResult<Vec<PredictionTime>> {
    let one = |o: &Bound<'_, PyAny>| -> PyResult<PredictionTime> {
        if let Ok(s) = o.cast::<PyString>() {
            return s.to_cow()?.parse::<PredictionTime>().map_err(value_error);
        }
        match o.extract::<f64>() {
            Ok(t) if t.is_finite() => Ok(PredictionTime::Seconds(t)),
            _ => Err(value_error(
                "at must be \"end\", a number of seconds, or a list of them",
            )),
        }
    };
    if obj.cast::<PyString>().is_ok() || obj.extract::<f64>().is_ok() {
        return Ok(vec![one(obj)?]);
    }
    let items: Vec<Bound<'_, PyAny>> = obj
        .extract()
        .map_err(|_| value_error("at must be \"end\", a number of seconds, or a list of them"))?;
    if items.is_empty() {
        return Err(value_error("at is an empty list of prediction times"));
    }
    items.iter().map(one).collect()
}

/// Reads track logs and builds the scenes ``mtft prepare`` would, in memory.
///
/// ``path`` is a log file, a folder (its ``.csv``, ``.txt`` and ``.mcap`` files) or a
/// list of them: highD (``XX_tracks.csv`` with its meta files), NGSIM, Argoverse 1,
/// INTERACTION, generic CSV or MCAP, detected from the content (or forced with
/// ``format``). ``preset`` fixes the rate and the history and future lengths; the other
/// options are those of ``mtft prepare`` (same names, same defaults). ``targets`` may
/// also be a list of track ids.
///
/// ``future="optional"`` builds forecasts, as ``mtft predict`` does: prediction times run
/// every ``stride`` steps up to each log's last timestamp (or are the times of ``at``:
/// seconds on the log's clock, or ``"end"``), targets need ``min_history`` (default 1)
/// observed steps in their window whatever their gaps (``targets`` defaults to ``all``),
/// and ``future_observed`` marks the future steps the log holds.
///
/// Returns the dict of :func:`read_batch` (``history``, ``observed``, ``scene_sizes``,
/// ``future``, ``future_observed``, ``target_ids``, ``prediction_times``, ``recordings``, ``row_ids``,
/// ``scene_frames``, ``preset``, ``metadata``) plus ``stats`` (counts of rows read,
/// skipped and dropped, scenes built) and ``warnings``. The arrays equal those of
/// ``mtft prepare PATH --preset PRESET --split none`` (``all.safetensors``).
#[pyfunction]
#[pyo3(signature = (
    path, preset, *, format=None, targets=None, neighbours="auto", max_neighbours=None,
    radius=30.0, longitudinal_range=27.432, lane_width=3.7, stride=None, min_history=None,
    history_len=None, future_len=None, tolerance=None, max_gap=None, skip_bad_rows=false,
    time_column=None, id_column=None, x_column=None, y_column=None, type_column=None,
    time_unit=None, frame_rate=None, length_unit="m", future="required", at=None
))]
#[allow(clippy::too_many_arguments)]
pub fn prepare<'py>(
    py: Python<'py>,
    path: &Bound<'py, PyAny>,
    preset: &str,
    format: Option<&str>,
    targets: Option<&Bound<'py, PyAny>>,
    neighbours: &str,
    max_neighbours: Option<&Bound<'py, PyAny>>,
    radius: f64,
    longitudinal_range: f64,
    lane_width: f64,
    stride: Option<&Bound<'py, PyAny>>,
    min_history: Option<&Bound<'py, PyAny>>,
    history_len: Option<&Bound<'py, PyAny>>,
    future_len: Option<&Bound<'py, PyAny>>,
    tolerance: Option<f64>,
    max_gap: Option<f64>,
    skip_bad_rows: bool,
    time_column: Option<String>,
    id_column: Option<String>,
    x_column: Option<String>,
    y_column: Option<String>,
    type_column: Option<String>,
    time_unit: Option<&str>,
    frame_rate: Option<f64>,
    length_unit: &str,
    future: &str,
    at: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyDict>> {
    let inputs_given = paths(path)?;
    let preset = preset.parse::<Preset>().map_err(to_py)?;
    let mut build = BuildOptions::new(preset);
    build.future = future.parse::<FutureRule>().map_err(value_error)?;
    if build.future == FutureRule::Optional {
        build.targets = TargetRule::All;
    }
    if let Some(at) = at {
        build.at = times(at)?;
    }
    if let Some(l) = size_arg("history_len", history_len)? {
        build.history_len = l;
    }
    if let Some(t) = size_arg("future_len", future_len)? {
        build.future_len = t;
    }
    if let Some(t) = targets {
        build.targets = self::targets(t)?;
    }
    build.neighbours = neighbours.parse::<NeighbourRule>().map_err(value_error)?;
    if let Some(k) = size_arg("max_neighbours", max_neighbours)? {
        build.max_neighbours = k;
    }
    build.radius = radius;
    build.longitudinal_range = longitudinal_range;
    build.lane_width = lane_width;
    build.stride = size_arg("stride", stride)?;
    build.min_history = size_arg("min_history", min_history)?;
    build.tolerance = tolerance;
    build.max_gap = max_gap;
    build
        .validate()
        .map_err(|e| value_error(format!("invalid options: {e}")))?;
    let read = ReadOptions {
        skip_bad_rows,
        layout: CsvLayout {
            time_column,
            id_column,
            x_column,
            y_column,
            type_column,
            time_unit: parse::<TimeUnit>(time_unit)?,
            frame_rate,
            length_unit: length_unit.parse::<LengthUnit>().map_err(value_error)?,
        },
    };
    let format = parse::<Format>(format)?;

    let result = py.detach(|| -> Result<_, LoadError> {
        let inputs = load::discover_all(&inputs_given, format)?;
        // All inputs at once, in parallel (scenes in input order).
        let pace = Pace {
            group: inputs.len(),
            skip_unusable: false,
        };
        let mut scenes = Vec::new();
        let stats = load::for_each(
            &inputs,
            &read,
            &build,
            pace,
            &mut |_, _| {},
            |_, _, loaded| -> Result<(), LoadError> {
                scenes.extend(loaded.into_scenes());
                Ok(())
            },
        )?;
        let formats: Vec<String> = load::formats(&inputs)
            .into_iter()
            .map(String::from)
            .collect();
        let batch = scene::to_batch(&scenes, &build, "all");
        Ok((
            batch,
            inputs.len(),
            formats,
            stats.read,
            stats.build,
            stats.warnings,
        ))
    });
    let (batch, inputs, formats, read_stats, build_stats, warnings) = result.map_err(load_to_py)?;
    let out = batch_dict(py, &batch, "prepare")?;
    let stats = PyDict::new(py);
    stats.set_item("inputs", inputs)?;
    stats.set_item("formats", str_list(py, &formats)?)?;
    stats.set_item("rows", read_stats.rows)?;
    stats.set_item("bad_rows", read_stats.bad_rows)?;
    stats.set_item(
        "bad_row_examples",
        str_list(py, &read_stats.bad_row_examples)?,
    )?;
    stats.set_item("duplicates", read_stats.duplicates)?;
    stats.set_item("non_finite", read_stats.non_finite)?;
    stats.set_item("ignored_messages", read_stats.ignored_messages)?;
    let b = &build_stats;
    for (key, value) in [
        ("recordings", b.recordings),
        ("tracks", b.tracks),
        ("prediction_times", b.prediction_times),
        ("scenes", b.scenes),
        ("without_dataset_target", b.without_dataset_target),
        ("target_unobserved", b.target_unobserved),
        ("future_incomplete", b.future_incomplete),
        ("future_filled", b.future_filled),
        ("target_tracks", b.target_tracks),
        ("outside_windows", b.outside_windows),
        ("few_observed", b.few_observed),
        ("future_unknown", b.future_unknown),
    ] {
        stats.set_item(key, value)?;
    }
    out.set_item("stats", stats)?;
    out.set_item("warnings", str_list(py, &warnings)?)?;
    Ok(out)
}
