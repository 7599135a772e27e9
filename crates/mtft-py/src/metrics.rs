//! The paper's metrics (core `metrics`): `mtft.metrics`.

use mtft_core::eval::metrics::MetricsAccumulator;
use mtft_core::Preset;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::convert::{f32_array, json_to_py, shape_str};
use crate::error::{to_py, value_error};

/// The metrics of predictions against ground truth, both ``[B, T, 2]`` metres.
///
/// The future's rate comes from ``preset`` or ``rate_hz``. ``horizons`` are seconds
/// (default 1, 2, ... up to T / rate: 1-5 s at 5 Hz with T = 25, 1-3 s at 10 Hz with
/// T = 30); each must be a whole number of steps. Returns a dict::
///
///     {"samples": B, "rate_hz": ..., "future_len": T, "miss_threshold_m": 2.0,
///      "overall": {"paper_rmse", "per_step_rmse", "ade", "fde", "miss_rate", "samples",
///                  "known_steps"},
///      "horizons": [{"seconds": 1.0, "steps": 5, "metrics": {...}}, ...]}
///
/// ``paper_rmse`` is the paper's RMSE (cumulative over steps 1..k, per coordinate);
/// ``per_step_rmse`` the CS-LSTM convention (Euclidean error at step k); ``ade``, ``fde``
/// and ``miss_rate`` (FDE above ``miss_threshold`` metres) as on Argoverse, within each
/// horizon. A horizon longer than the future has no ``metrics``. Non-finite values or
/// mismatched shapes raise ``ValueError``.
#[pyfunction]
#[pyo3(signature = (prediction, future, *, preset=None, rate_hz=None, horizons=None, miss_threshold=2.0))]
pub fn metrics<'py>(
    py: Python<'py>,
    prediction: &Bound<'py, PyAny>,
    future: &Bound<'py, PyAny>,
    preset: Option<&str>,
    rate_hz: Option<f64>,
    horizons: Option<Vec<f64>>,
    miss_threshold: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let p = f32_array(prediction, "prediction")?;
    let f = f32_array(future, "future")?;
    if p.shape.len() != 3 || p.shape[2] != 2 || p.shape[1] == 0 {
        return Err(value_error(format!(
            "prediction must have shape [B, T, 2], got shape {}",
            shape_str(&p.shape)
        )));
    }
    if f.shape != p.shape {
        return Err(value_error(format!(
            "future must have the shape of prediction {}, got shape {}",
            shape_str(&p.shape),
            shape_str(&f.shape)
        )));
    }
    let rate =
        match (preset, rate_hz) {
            (None, None) => return Err(value_error(
                "give preset= or rate_hz= (the sampling rate of the future, to place the horizons)",
            )),
            (None, Some(r)) => r,
            (Some(name), r) => {
                let from_preset = name.parse::<Preset>().map_err(to_py)?.rate_hz();
                if r.is_some_and(|r| r != from_preset) {
                    return Err(value_error(format!(
                        "rate_hz = {} disagrees with the {name} preset ({from_preset} Hz)",
                        r.unwrap_or_default()
                    )));
                }
                from_preset
            }
        };
    let t = p.shape[1];
    let horizons = horizons.unwrap_or_else(|| {
        let whole = (t as f64 / rate).floor().max(0.0) as usize;
        (1..=whole).map(|s| s as f64).collect()
    });
    let report = py
        .detach(|| {
            let mut acc = MetricsAccumulator::new(t, rate, &horizons, miss_threshold)?;
            acc.add(&p.data, &f.data)?;
            acc.finish()
        })
        .map_err(to_py)?;
    let value = serde_json::to_value(&report)
        .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(e.to_string()))?;
    Ok(json_to_py(py, &value)?.cast_into::<PyDict>()?)
}
