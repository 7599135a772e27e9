//! Core errors as the built-in Python exceptions users already catch, with the message
//! the CLI prints (`error: MESSAGE`):
//!
//! * a file that cannot be opened, read or written: `OSError`, or its subclass for the
//!   cause (`FileNotFoundError`, `PermissionError`, `IsADirectoryError`, ...);
//! * everything else about the input (bad arrays or shapes, a file that is not a batch
//!   or weight file, a tensor of the wrong shape, a malformed log row, an unknown preset):
//!   `ValueError`;
//! * an input too large for the memory available: `MemoryError`;
//! * a failure inside the tensor library: `RuntimeError`;
//! * no scene could be built from the logs: `mtft.NoSceneError`, a `ValueError`, so a
//!   caller that tells "nothing to forecast" from a bad log tells them by type, not by
//!   the message (which holds the log's path).
//!
//! Messages have their control characters escaped
//! ([`mtft_core::error::printable`]), as the CLI prints them.

use mtft_core::data::load::LoadError;
use mtft_core::data::DataError;
use mtft_core::error::printable;
use mtft_core::Error;
use pyo3::exceptions::{
    PyFileExistsError, PyFileNotFoundError, PyIsADirectoryError, PyMemoryError,
    PyNotADirectoryError, PyOSError, PyPermissionError, PyRuntimeError, PyValueError,
};
use pyo3::PyErr;

// Module `mtft`, as `mtft.Model`: the exception pickles (Ray sends it between
// processes) and reads as `mtft.NoSceneError`.
pyo3::create_exception!(
    mtft,
    NoSceneError,
    PyValueError,
    "No scene could be built from the logs (`mtft predict` exits 3): nothing to forecast, \
     not a malformed log."
);

/// Converts an error of `mtft-core`.
pub fn to_py(e: Error) -> PyErr {
    let message = printable(&e.to_string()).into_owned();
    match e {
        Error::Io { ref source, .. } => io_error(source, message),
        Error::Data(d) => data_to_py(d),
        Error::Candle(_) => PyRuntimeError::new_err(message),
        Error::Memory { .. } => PyMemoryError::new_err(message),
        _ => PyValueError::new_err(message),
    }
}

/// Converts an error of the track-log readers and the scene builder.
pub fn data_to_py(e: DataError) -> PyErr {
    let io = e
        .source
        .as_deref()
        .and_then(|s| s.downcast_ref::<std::io::Error>());
    let message = printable(&e.to_string()).into_owned();
    match io {
        Some(io) => io_error(io, message),
        None => PyValueError::new_err(message),
    }
}

/// Converts an error of reading logs and building their scenes.
pub fn load_to_py(e: LoadError) -> PyErr {
    match e {
        LoadError::NoScene(n) => NoSceneError::new_err(printable(&n.to_string()).into_owned()),
        other => data_to_py(other.into()),
    }
}

/// A `ValueError` about an argument.
pub fn value_error(message: impl Into<String>) -> PyErr {
    PyValueError::new_err(printable(&message.into()).into_owned())
}

fn io_error(e: &std::io::Error, message: String) -> PyErr {
    use std::io::ErrorKind;
    match e.kind() {
        ErrorKind::NotFound => PyFileNotFoundError::new_err(message),
        ErrorKind::PermissionDenied => PyPermissionError::new_err(message),
        ErrorKind::AlreadyExists => PyFileExistsError::new_err(message),
        ErrorKind::IsADirectory => PyIsADirectoryError::new_err(message),
        ErrorKind::NotADirectory => PyNotADirectoryError::new_err(message),
        _ => PyOSError::new_err(message),
    }
}
