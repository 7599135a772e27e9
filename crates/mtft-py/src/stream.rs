//! `mtft.Forecaster`: live forecasting, a frame at a time (core `stream`).

use std::path::PathBuf;
use std::sync::Mutex;

use mtft_core::data::scene::BuildOptions;
use mtft_core::eval::Predictor;
use mtft_core::stream::{Forecaster as Core, StreamOptions};
use mtft_core::{LoadOptions, Mtft, Preset};
use numpy::PyReadonlyArray2;
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::batch::str_list;
use crate::convert::array_out;
use crate::error::{to_py, value_error};
use crate::model::Model;

/// Forecasts live: give it each frame of tracks with :meth:`update`, ask for the
/// forecast at the latest frame with :meth:`forecast`.
///
/// It keeps each track's observations of the last history window (L steps of the
/// model's preset; missing steps are gaps, as in a log) and drops a track not seen for
/// that long, so memory stays bounded on an endless stream. A forecast is that of
/// ``mtft predict --at T`` (and :func:`mtft.forecast` with ``at=T``) on the log up to
/// the latest frame at T: same resampling, targets, neighbours and frames.
///
/// ``model``: a :class:`Model`, a weights file, or None for the default model of
/// ``preset`` (default ``"argoverse"``). A target needs ``min_history`` observed steps
/// in the window. The GIL is released while it forecasts.
#[pyclass(module = "mtft", name = "Forecaster", frozen)]
#[derive(Debug)]
pub struct Forecaster {
    inner: Mutex<Core>,
}

impl Forecaster {
    /// Runs `f` on the forecaster without the GIL: the lock is taken after the GIL is
    /// released, so a thread waiting for it never holds the GIL that the thread holding
    /// it needs to return.
    fn with<R: Send>(&self, py: Python<'_>, f: impl FnOnce(&mut Core) -> R + Send) -> PyResult<R> {
        py.detach(|| match self.inner.lock() {
            Ok(mut core) => Ok(f(&mut core)),
            Err(_) => Err(()),
        })
        .map_err(|()| {
            pyo3::exceptions::PyRuntimeError::new_err(
                "the forecaster is poisoned by an earlier panic",
            )
        })
    }
}

fn ids_of(ids: &Bound<'_, PyAny>) -> PyResult<Vec<String>> {
    let mut out = Vec::new();
    for item in ids.try_iter()? {
        out.push(item?.str()?.to_string());
    }
    Ok(out)
}

#[pymethods]
impl Forecaster {
    #[new]
    #[pyo3(signature = (model=None, *, preset=None, min_history=1))]
    fn new(
        py: Python<'_>,
        model: Option<&Bound<'_, PyAny>>,
        preset: Option<&str>,
        min_history: usize,
    ) -> PyResult<Self> {
        let preset = preset
            .map(|p| p.parse::<Preset>().map_err(to_py))
            .transpose()?;
        let mtft: Mtft = match model {
            Some(m) if m.is_instance_of::<Model>() => m.cast::<Model>()?.get().mtft().clone(),
            Some(m) => {
                let path: PathBuf = m.extract().map_err(|_| {
                    value_error("model must be an mtft.Model, a weights file path, or None")
                })?;
                let options = LoadOptions {
                    preset,
                    variant: None,
                };
                py.detach(|| Mtft::load(&path, &options)).map_err(to_py)?
            }
            None => Model::default(py, preset.unwrap_or(Preset::Argoverse).name())?
                .mtft()
                .clone(),
        };
        let c = mtft.config().clone();
        if let Some(p) = preset {
            if !c.preset.compatible(p) {
                return Err(value_error(format!(
                    "the model is a {} model, not {p}",
                    c.preset
                )));
            }
        }
        let mut build = BuildOptions::new(preset.unwrap_or(c.preset));
        build.history_len = c.history_len;
        build.future_len = c.future_len;
        build.min_history = Some(min_history);
        let predictors = vec![Predictor::Model {
            name: "mtft".into(),
            model: Box::new(mtft),
        }];
        let inner = Core::new(predictors, StreamOptions::new(build)).map_err(to_py)?;
        Ok(Forecaster {
            inner: Mutex::new(inner),
        })
    }

    /// Adds one frame: ``time`` in seconds, ``ids`` (N track ids, str or int) and ``xy``
    /// ``[N, 2]`` positions in metres. Raises ``ValueError`` (and keeps nothing of the
    /// frame) for a frame not newer than the last one, an id twice, a NaN or
    /// out-of-range position, or shapes that do not match.
    fn update(&self, time: f64, ids: &Bound<'_, PyAny>, xy: &Bound<'_, PyAny>) -> PyResult<()> {
        let ids = ids_of(ids)?;
        let np = xy.py().import("numpy")?;
        let arr = np.call_method1("asarray", (xy, "float64"))?;
        let n = ids.len();
        let points: Vec<[f64; 2]> = if n == 0 && arr.len().unwrap_or(0) == 0 {
            Vec::new()
        } else {
            let a: PyReadonlyArray2<f64> = arr.extract().map_err(|_| {
                value_error(format!(
                    "xy must be an [N, 2] array of positions, N = {n} ids"
                ))
            })?;
            let a = a.as_array();
            let shape = a.shape();
            if shape != [n, 2] {
                return Err(value_error(format!(
                    "xy has shape [{}], expected [{n}, 2] for {n} ids",
                    shape
                        .iter()
                        .map(|s| s.to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                )));
            }
            (0..n).map(|i| [a[[i, 0]], a[[i, 1]]]).collect()
        };
        self.with(xy.py(), |c| c.update(time, &ids, &points))?
            .map_err(|e| value_error(format!("frame at {time} s: {e}")))
    }

    /// The forecast at the latest frame of every track (or of ``ids``) with
    /// ``min_history`` observed steps in the window: ``(ids, prediction, times)``, with
    /// ``prediction`` float64 ``[N, T, 2]`` in the log's frame (metres) and ``times``
    /// float64 ``[T]`` the seconds of its steps. Ids not kept, or with too few observed
    /// steps, are left out. Before the first frame: no ids, ``[0, T, 2]`` and ``[0]``.
    #[pyo3(signature = (ids=None))]
    fn forecast<'py>(
        &self,
        py: Python<'py>,
        ids: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        let ids = ids.map(ids_of).transpose()?;
        let (t, f) = self.with(py, |c| {
            (c.options().build.future_len, c.forecast(ids.as_deref()))
        })?;
        let f = f.map_err(to_py)?;
        let (names, points, times) = match &f {
            None => (Vec::new(), Vec::new(), Vec::new()),
            Some(f) => {
                let p = &f.predictions;
                let names: Vec<String> = p.scenes.iter().map(|s| s.target_id.clone()).collect();
                let points: Vec<f64> = p
                    .scenes
                    .iter()
                    .flat_map(|s| s.predicted[0].iter().flat_map(|q| [q[0], q[1]]))
                    .collect();
                let rate = p.rate_hz;
                let times = (1..=t).map(|k| f.time + k as f64 / rate).collect();
                (names, points, times)
            }
        };
        let n = names.len();
        let nt = times.len();
        PyTuple::new(
            py,
            [
                str_list(py, &names)?.into_any(),
                array_out(py, points, &[n, t, 2])?,
                array_out(py, times, &[nt])?,
            ],
        )
    }

    /// Tracks kept now.
    #[getter]
    fn num_tracks(&self, py: Python<'_>) -> PyResult<usize> {
        self.with(py, |c| c.num_tracks())
    }

    /// Time of the latest frame (None before the first).
    #[getter]
    fn time(&self, py: Python<'_>) -> PyResult<Option<f64>> {
        self.with(py, |c| c.latest_time())
    }

    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        self.with(py, |c| {
            format!(
                "Forecaster(preset={}, tracks={}, time={:?})",
                c.options().build.preset,
                c.num_tracks(),
                c.latest_time()
            )
        })
    }
}
