//! `mtft.Model`: a loaded MTFT model (core `model` and `weights`).

use std::path::{Path, PathBuf};

use mtft_core::{default_weights, Config, LoadOptions, Mtft, Preset, Variant};
use numpy::{PyArray1, PyArray3, PyArrayMethods};
use pyo3::exceptions::PyFileNotFoundError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::batch::checked_arrays;
use crate::convert::json_to_py;
use crate::error::to_py;

/// A loaded MTFT model (or one of the paper's ablations), ready to predict.
///
/// Load one with :meth:`Model.load` (a safetensors file written by ``mtft``, or the
/// authors' PyTorch ``.pth`` checkpoint) or :meth:`Model.default` (the weights shipped
/// with the package). A model is immutable and safe to share between threads: the
/// forward pass releases the GIL, so a thread pool calling :meth:`predict` runs in
/// parallel.
#[pyclass(module = "mtft", name = "Model", frozen)]
#[derive(Debug)]
pub struct Model {
    inner: Mtft,
    path: PathBuf,
}

fn parse_preset(preset: Option<&str>) -> PyResult<Option<Preset>> {
    preset
        .map(|p| p.parse::<Preset>().map_err(to_py))
        .transpose()
}

fn parse_variant(variant: Option<&str>) -> PyResult<Option<Variant>> {
    variant
        .map(|v| v.parse::<Variant>().map_err(to_py))
        .transpose()
}

fn config_dict<'py>(py: Python<'py>, config: &Config) -> PyResult<Bound<'py, PyDict>> {
    let value = serde_json::to_value(config)
        .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(e.to_string()))?;
    Ok(json_to_py(py, &value)?.cast_into::<PyDict>()?)
}

impl Model {
    /// Every network's config, the first first.
    fn networks_configs(&self) -> impl Iterator<Item = &Config> {
        std::iter::once(self.inner.config()).chain(self.inner.members().iter().map(Mtft::config))
    }

    /// The loaded weights (a `Forecaster` keeps its own copy).
    pub(crate) fn mtft(&self) -> &Mtft {
        &self.inner
    }

    fn open(py: Python<'_>, path: &Path, options: LoadOptions) -> PyResult<Self> {
        let inner = py.detach(|| Mtft::load(path, &options)).map_err(to_py)?;
        Ok(Model {
            inner,
            path: path.to_path_buf(),
        })
    }
}

/// The released checkpoint of each preset, for the error of `Model.default`.
fn released_checkpoint(preset: Preset) -> &'static str {
    match preset {
        Preset::Highd => "FMSTF_54.pth",
        Preset::Ngsim => "FMSTF_50.pth",
        Preset::Argoverse => "FMSTF_189.pth",
        Preset::Iargoverse => "FMSTF_176.pth",
    }
}

#[pymethods]
impl Model {
    /// Loads weights from ``path``: a safetensors file written by ``mtft`` (its config is
    /// in the metadata) or a PyTorch ``.pth`` state dict of the released model.
    ///
    /// ``preset`` (highd, ngsim, argoverse, iargoverse) is required for files that do not
    /// record it (``.pth`` checkpoints) and must agree with the file otherwise;
    /// ``variant`` (mtft, m-tf, v-tf) likewise. Loading is strict: a missing, unexpected
    /// or misshapen tensor raises ``ValueError`` naming it; an unreadable file raises
    /// ``OSError`` (``FileNotFoundError``, ...).
    #[staticmethod]
    #[pyo3(signature = (path, preset=None, variant=None))]
    fn load(
        py: Python<'_>,
        path: PathBuf,
        preset: Option<&str>,
        variant: Option<&str>,
    ) -> PyResult<Self> {
        let options = LoadOptions {
            preset: parse_preset(preset)?,
            variant: parse_variant(variant)?,
        };
        Model::open(py, &path, options)
    }

    /// The default model of ``preset``: ``<preset>.safetensors`` in the folder named by
    /// the ``MTFT_MODELS`` environment variable, in ``./models`` (a checkout of the
    /// repository; the same folders, in the same order, as the ``mtft`` command), or
    /// shipped in the package as ``mtft/models/<preset>.safetensors`` (the wheel includes
    /// the repository's ``models/`` when it has them at build time).
    ///
    /// Raises ``FileNotFoundError`` saying which weights are needed and how to make them
    /// (``mtft train``, ``mtft import``) when there are none.
    #[staticmethod]
    pub(crate) fn default(py: Python<'_>, preset: &str) -> PyResult<Self> {
        let preset = preset.parse::<Preset>().map_err(to_py)?;
        let file = default_weights::file_name(preset);
        // The core's folders, then the weights shipped inside the package.
        let package: PathBuf = py.import("mtft")?.getattr("__file__")?.extract()?;
        let dirs = default_weights::search_dirs(package.parent().map(|d| d.join("models")));
        if let Some(found) = default_weights::find(preset, &dirs) {
            let options = LoadOptions {
                preset: Some(preset),
                variant: None,
            };
            return Model::open(py, &found, options);
        }
        let searched = dirs
            .iter()
            .map(|d| d.display().to_string())
            .collect::<Vec<_>>()
            .join(", ");
        Err(PyFileNotFoundError::new_err(format!(
            "no default weights for the {preset} preset: put {file} in one of: {searched} \
             (or set MTFT_MODELS), or use mtft.Model.load(path). This mtft package ships none \
             for {preset} (a wheel includes the repository's models/{file} when it is there at \
             build time). Train one (`mtft prepare LOGS --preset {preset} -o prepared/` then \
             `mtft train --data prepared/ -o models/{file}`), or import the authors' checkpoint \
             (`mtft import {ckpt} --preset {preset} -o models/{file}`).",
            ckpt = released_checkpoint(preset),
        )))
    }

    /// Predicts each scene's target: ``[B, T, 2]`` float32, metres, in each scene's
    /// frame (relative to its target's last observed position).
    ///
    /// ``history`` ``[N, L, 2]`` (positions; values at missing steps are ignored, NaN
    /// allowed), ``observed`` ``[N, L]`` (1 observed, 0 missing), ``scene_sizes`` ``[B]``
    /// (rows per scene, summing to N; the first row of each scene is its target), as in
    /// the batch file. float32 C-ordered arrays are read without conversion; float64,
    /// integer, non-contiguous or Fortran-ordered arrays are converted (same answer), and
    /// ``observed`` may be bool. A wrong shape or dtype raises ``ValueError`` naming the
    /// argument. The GIL is released during the forward pass.
    #[pyo3(signature = (history, observed, scene_sizes))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        history: &Bound<'py, PyAny>,
        observed: &Bound<'py, PyAny>,
        scene_sizes: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let config = self.inner.config();
        let (history, observed, sizes) = checked_arrays(
            history,
            observed,
            scene_sizes,
            Some((config.history_len, config.preset)),
        )?;
        let model = &self.inner;
        let prediction = py
            .detach(|| model.predict(&history.data, &observed.data, &sizes))
            .map_err(to_py)?;
        PyArray1::from_vec(py, prediction).reshape([sizes.len(), config.future_len, 2])
    }

    /// The same model with one forward pass per forecast: for a model whose config has
    /// ``mirror_average`` (each forecast the mean over the scene and its mirror image),
    /// half the cost and a little less accurate; for an ensemble file (``mtft
    /// ensemble``), its first network alone. The weights are shared, not copied.
    fn single_pass(&self) -> Model {
        Model {
            inner: self.inner.single_pass(),
            path: self.path.clone(),
        }
    }

    /// Preset name: highd, ngsim, argoverse or iargoverse.
    #[getter]
    fn preset(&self) -> &'static str {
        self.inner.config().preset.name()
    }

    /// Variant: mtft (the released model), m-tf or v-tf (the paper's ablations).
    #[getter]
    fn variant(&self) -> &'static str {
        self.inner.config().variant.name()
    }

    /// History steps L the model reads.
    #[getter(L)]
    fn l(&self) -> usize {
        self.inner.config().history_len
    }

    /// History steps L (same as ``L``).
    #[getter]
    fn history_len(&self) -> usize {
        self.inner.config().history_len
    }

    /// Future steps T the model predicts.
    #[getter(T)]
    fn t(&self) -> usize {
        self.inner.config().future_len
    }

    /// Future steps T (same as ``T``).
    #[getter]
    fn future_len(&self) -> usize {
        self.inner.config().future_len
    }

    /// Hidden size D (128 for the released models).
    #[getter]
    fn hidden(&self) -> usize {
        self.inner.config().hidden
    }

    /// Number of scales (attention heads) H.
    #[getter]
    fn heads(&self) -> usize {
        self.inner.config().heads
    }

    /// Sampling rate of history and future, Hz (5 for highd/ngsim, 10 for argoverse).
    #[getter]
    fn rate_hz(&self) -> f64 {
        self.inner.config().preset.rate_hz()
    }

    /// Number of parameters, of every network together for an ensemble file.
    #[getter]
    fn parameter_count(&self) -> usize {
        self.networks_configs().map(Config::parameter_count).sum()
    }

    /// Each network's config as a dict, the first first: one for a model file, several
    /// for an ensemble file (``mtft ensemble``), whose forecast is their mean. ``config``,
    /// ``hidden`` and ``heads`` are the first network's.
    #[getter]
    fn networks<'py>(&self, py: Python<'py>) -> PyResult<Vec<Bound<'py, PyDict>>> {
        self.networks_configs()
            .map(|c| config_dict(py, c))
            .collect()
    }

    /// The file the weights came from.
    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }

    /// The whole config as a dict (as recorded in ``mtft.config`` of weight files); for an
    /// ensemble file, its first network's (``networks`` has them all).
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        config_dict(py, self.inner.config())
    }

    fn __repr__(&self) -> String {
        let c = self.inner.config();
        let networks = match self.inner.members().len() {
            0 => String::new(),
            n => format!(", networks={}", n + 1),
        };
        format!(
            "Model(preset='{}', variant='{}', L={}, T={}, D={}, H={}{networks}, path='{}')",
            c.preset,
            c.variant,
            c.history_len,
            c.future_len,
            c.hidden,
            c.heads,
            self.path.display()
        )
    }
}
