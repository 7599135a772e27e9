//! numpy arrays in and out.
//!
//! Arguments are taken as any array-like. They are checked by dtype *kind* first (so a
//! string or object array is refused instead of being parsed), then converted with
//! `astype` (float64, float16, ints, big-endian: all to native float32) and read in
//! logical row-major order through their strides: Fortran-ordered, transposed or sliced
//! arrays give the same values as their C-ordered copy, never their raw memory.
//! Every error is a `ValueError` naming the argument.

use numpy::{
    Element, PyArray1, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyList, PyString};

use crate::error::{to_py, value_error};

/// An argument copied into row-major memory, with its shape.
#[derive(Debug)]
pub struct Array<T> {
    pub data: Vec<T>,
    pub shape: Vec<usize>,
}

/// `obj` as a numpy array (lists go through `numpy.asarray`).
fn ndarray<'py>(obj: &Bound<'py, PyAny>, name: &str) -> PyResult<Bound<'py, PyUntypedArray>> {
    if let Ok(a) = obj.cast::<PyUntypedArray>() {
        return Ok(a.clone());
    }
    let np = obj.py().import("numpy")?;
    let a = np
        .call_method1("asarray", (obj,))
        .map_err(|e| value_error(format!("{name} is not an array: {e}")))?;
    a.cast_into::<PyUntypedArray>()
        .map_err(|_| value_error(format!("{name} is not an array")))
}

fn dtype_name(a: &Bound<'_, PyUntypedArray>) -> String {
    a.dtype().to_string()
}

/// `a.astype(dtype)` as a typed array.
fn astype<'py, T: Element>(
    a: &Bound<'py, PyUntypedArray>,
    dtype: &str,
) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    Ok(a.call_method1("astype", (dtype,))?
        .cast_into::<PyArrayDyn<T>>()?)
}

/// Copies a typed array in logical (C) order (`MemoryError` when the copy does not fit).
fn read<T: Element + Copy>(a: &Bound<'_, PyArrayDyn<T>>) -> PyResult<Array<T>> {
    let ro = a.readonly();
    let shape = ro.shape().to_vec();
    let mut data =
        mtft_core::error::reserve(ro.len(), "a copy of an input array").map_err(to_py)?;
    match ro.as_slice() {
        // `as_slice` also accepts Fortran order (raw memory): only C order is read so.
        Ok(s) if ro.is_c_contiguous() => data.extend_from_slice(s),
        _ => data.extend(ro.as_array().iter().copied()),
    }
    Ok(Array { data, shape })
}

/// A numeric array (float, int) as float32.
pub fn f32_array(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Array<f32>> {
    let a = ndarray(obj, name)?;
    if !matches!(a.dtype().kind(), b'f' | b'i' | b'u') {
        return Err(value_error(format!(
            "{name} must be an array of numbers (float32 preferred), got dtype {}",
            dtype_name(&a)
        )));
    }
    let typed = match a.cast::<PyArrayDyn<f32>>() {
        Ok(t) => t.clone(),
        Err(_) => astype::<f32>(&a, "float32")?,
    };
    read(&typed)
}

/// A 0/1 mask (bool, or any integer or float array holding only 0 and 1) as u8. Other
/// values are refused, not wrapped (256 as uint8 would read as 0).
pub fn mask_array(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Array<u8>> {
    let a = ndarray(obj, name)?;
    let out = match a.dtype().kind() {
        b'b' => read(&astype::<u8>(&a, "uint8")?)?,
        b'u' | b'i' | b'f' => match a.cast::<PyArrayDyn<u8>>() {
            Ok(t) => read(t)?,
            Err(_) => {
                let f = read(&astype::<f64>(&a, "float64")?)?;
                if let Some(i) = f.data.iter().position(|&v| v != 0.0 && v != 1.0) {
                    return Err(not_01(name, i, &f.shape, f.data[i]));
                }
                Array {
                    data: f.data.iter().map(|&v| v as u8).collect(),
                    shape: f.shape,
                }
            }
        },
        _ => {
            return Err(value_error(format!(
                "{name} must be an array of 0 and 1 (uint8 or bool), got dtype {}",
                dtype_name(&a)
            )))
        }
    };
    if let Some(i) = out.data.iter().position(|&v| v > 1) {
        return Err(not_01(name, i, &out.shape, out.data[i]));
    }
    Ok(out)
}

fn not_01(name: &str, i: usize, shape: &[usize], v: impl std::fmt::Display) -> PyErr {
    value_error(format!(
        "{name}[{}] = {v}, expected 0 or 1 (1 where the position was observed)",
        index(i, shape)
    ))
}

/// A 1-D array of positive integers (scene sizes).
pub fn sizes_array(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<usize>> {
    let a = ndarray(obj, name)?;
    if a.ndim() != 1 {
        return Err(value_error(format!(
            "{name} must be 1-D [B] (rows per scene), got shape {}",
            shape_str(a.shape())
        )));
    }
    if a.len() == 0 {
        return Err(value_error(format!(
            "{name} is empty: a batch needs at least one scene"
        )));
    }
    if !matches!(a.dtype().kind(), b'i' | b'u') {
        return Err(value_error(format!(
            "{name} must be an array of integers (int64 preferred), got dtype {}",
            dtype_name(&a)
        )));
    }
    // Unsigned arrays are read as such: through int64, 2**64 - 1 would read as -1.
    let values: Vec<i128> = if a.dtype().kind() == b'u' {
        read(&astype::<u64>(&a, "uint64")?)?
            .data
            .into_iter()
            .map(i128::from)
            .collect()
    } else {
        read(&astype::<i64>(&a, "int64")?)?
            .data
            .into_iter()
            .map(i128::from)
            .collect()
    };
    values
        .iter()
        .enumerate()
        .map(|(i, &s)| {
            usize::try_from(s).ok().filter(|&s| s > 0).ok_or_else(|| {
                value_error(format!(
                    "{name}[{i}] = {s}, expected a positive number of rows"
                ))
            })
        })
        .collect()
}

/// `(4, 15, 2)`, as numpy prints shapes.
pub fn shape_str(shape: &[usize]) -> String {
    match shape {
        [d] => format!("({d},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// The multi-index of flat position `flat` in a C-ordered array of `shape`: `2, 3`.
pub fn index(flat: usize, shape: &[usize]) -> String {
    let mut idx = vec![0; shape.len()];
    let mut rest = flat;
    for (i, &d) in shape.iter().enumerate().rev() {
        if d > 0 {
            idx[i] = rest % d;
            rest /= d;
        }
    }
    idx.iter()
        .map(|i| i.to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// A new numpy array of `shape` owning `data` (row-major).
pub fn array_out<'py, T: Element>(
    py: Python<'py>,
    data: Vec<T>,
    shape: &[usize],
) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, data)
        .reshape(shape.to_vec())?
        .into_any())
}

/// JSON (a serialised core report) as Python dicts, lists, numbers and strings.
pub fn json_to_py<'py>(py: Python<'py>, v: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    use serde_json::Value;
    Ok(match v {
        Value::Null => py.None().into_bound(py),
        Value::Bool(b) => PyBool::new(py, *b).to_owned().into_any(),
        Value::Number(n) => match (n.as_i64(), n.as_u64()) {
            (Some(i), _) => i.into_pyobject(py)?.into_any(),
            (None, Some(u)) => u.into_pyobject(py)?.into_any(),
            _ => n.as_f64().unwrap_or(f64::NAN).into_pyobject(py)?.into_any(),
        },
        Value::String(s) => PyString::new(py, s).into_any(),
        Value::Array(items) => {
            let list = PyList::empty(py);
            for item in items {
                list.append(json_to_py(py, item)?)?;
            }
            list.into_any()
        }
        Value::Object(map) => {
            let dict = PyDict::new(py);
            for (k, item) in map {
                dict.set_item(k, json_to_py(py, item)?)?;
            }
            dict.into_any()
        }
    })
}
