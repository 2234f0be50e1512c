//! Helpers shared by the binding files.

use crate::error::KernelError;
use numpy::ndarray::{Array, Dimension, IxDyn};
use numpy::{IntoPyArray, PyArrayDyn, PyReadonlyArray};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::PyErr;

/// The C-contiguous data of a numpy array, or a ValueError naming the argument.
pub(crate) fn contiguous<'a, T: numpy::Element, D: Dimension>(
    name: &str,
    arr: &'a PyReadonlyArray<'_, T, D>,
) -> PyResult<&'a [T]> {
    arr.as_slice().map_err(|_| {
        PyValueError::new_err(format!(
            "{name}: array must be C-contiguous (use numpy.ascontiguousarray)"
        ))
    })
}

/// Move a Rust buffer into a numpy array of the given shape (no copy).
pub(crate) fn to_numpy<'py, T: numpy::Element>(
    py: Python<'py>,
    data: Vec<T>,
    shape: &[usize],
) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    let arr = Array::from_shape_vec(IxDyn(shape), data)
        .map_err(|e| PyValueError::new_err(format!("internal shape error: {e}")))?;
    Ok(arr.into_pyarray(py))
}

/// Map a kernel error to a Python exception: bad input is a `ValueError`,
/// data that allow no answer a `RuntimeError`; the message is kept as is.
pub(crate) fn to_py_err(err: KernelError) -> PyErr {
    match err {
        KernelError::InvalidInput(msg) => PyValueError::new_err(msg),
        KernelError::Degenerate(msg) => PyRuntimeError::new_err(msg),
    }
}
