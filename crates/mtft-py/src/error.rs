//! Core errors as the built-in Python exceptions users already catch, with the message
//! the CLI prints (`error: MESSAGE`):
//!
//! * a file that cannot be opened, read or written: `OSError`, or its subclass for the
//!   cause (`FileNotFoundError`, `PermissionError`, `IsADirectoryError`, ...);
//! * everything else about the input (bad arrays or shapes, a file that is not a batch
//!   or weight file, a tensor of the wrong shape, a malformed log row, an unknown preset):
//!   `ValueError`;
//! * an input too large for the memory available: `MemoryError`;
//! * a failure inside the tensor library: `RuntimeError`.

use mtft_core::data::DataError;
use mtft_core::Error;
use pyo3::exceptions::{
    PyFileExistsError, PyFileNotFoundError, PyIsADirectoryError, PyMemoryError,
    PyNotADirectoryError, PyOSError, PyPermissionError, PyRuntimeError, PyValueError,
};
use pyo3::PyErr;

/// Converts an error of `mtft-core`.
pub fn to_py(e: Error) -> PyErr {
    match e {
        Error::Io { ref source, .. } => io_error(source, e.to_string()),
        Error::Data(d) => data_to_py(d),
        Error::Candle(_) => PyRuntimeError::new_err(e.to_string()),
        Error::Memory { .. } => PyMemoryError::new_err(e.to_string()),
        _ => PyValueError::new_err(e.to_string()),
    }
}

/// Converts an error of the track-log readers and the scene builder.
pub fn data_to_py(e: DataError) -> PyErr {
    let io = e
        .source
        .as_deref()
        .and_then(|s| s.downcast_ref::<std::io::Error>());
    match io {
        Some(io) => io_error(io, e.to_string()),
        None => PyValueError::new_err(e.to_string()),
    }
}

/// A `ValueError` about an argument.
pub fn value_error(message: impl Into<String>) -> PyErr {
    PyValueError::new_err(message.into())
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
