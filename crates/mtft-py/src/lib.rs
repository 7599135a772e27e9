//! # mtft-py
//!
//! The native module `mtft._mtft` behind the Python package `mtft` (`python/mtft/`).
//! A thin layer over `mtft-core`; each file mirrors a core module:
//!
//! | file | core | Python |
//! | --- | --- | --- |
//! | [`model`] | `model`, `weights` | `mtft.Model` (`load`, `default`, `predict`, config properties) |
//! | [`batch`] | `batch` | `mtft.read_batch`, `mtft.write_batch` |
//! | [`data`] | `data` (readers, scene builder) | `mtft.prepare` |
//! | [`metrics`] | `metrics` | `mtft.metrics` |
//! | [`stream`] | `stream` | `mtft.Forecaster` (`update`, `forecast`) |
//! | [`error`] | `error`, `data::error` | every core error becomes a built-in Python exception |
//! | [`convert`] | | numpy arrays in (checked, converted to float32 C order) and out |
//!
//! Long calls (loading, the forward pass, reading logs) release the GIL.

// The core's error types are large (they carry the path and the expected and found
// shapes); boxing them is the core's call, not this layer's.
#![allow(clippy::result_large_err)]

use pyo3::prelude::*;

mod batch;
mod convert;
mod data;
mod error;
mod metrics;
mod model;
mod stream;

/// mimalloc keeps freed memory for reuse: with the system allocator every large tensor
/// of a forward pass came from fresh pages, and their page faults cost about a sixth of
/// the time of a one-scene prediction (issue 7).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[pymodule]
fn _mtft(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", mtft_core::VERSION)?;
    m.add_class::<model::Model>()?;
    m.add("NoSceneError", m.py().get_type::<error::NoSceneError>())?;
    m.add_class::<stream::Forecaster>()?;
    m.add_function(wrap_pyfunction!(batch::read_batch, m)?)?;
    m.add_function(wrap_pyfunction!(batch::write_batch, m)?)?;
    m.add_function(wrap_pyfunction!(data::prepare, m)?)?;
    m.add_function(wrap_pyfunction!(metrics::metrics, m)?)?;
    Ok(())
}
