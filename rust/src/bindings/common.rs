//! Helpers shared by the binding files.

use crate::error::KernelError;
use numpy::ndarray::{Array, Dimension, IxDyn};
use numpy::{IntoPyArray, PyArrayDyn, PyReadonlyArray, PyUntypedArrayMethods};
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

/// A shape as Python prints a tuple: `(3, 5)`, `(3,)`.
fn tuple(shape: &[usize]) -> String {
    let parts: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    if parts.len() == 1 {
        format!("({},)", parts[0])
    } else {
        format!("({})", parts.join(", "))
    }
}

/// A ValueError naming the argument unless `shape == expected`.
pub(crate) fn check_shape(name: &str, shape: &[usize], expected: &[usize]) -> PyResult<()> {
    if shape != expected {
        return Err(PyValueError::new_err(format!(
            "{name}: expected shape {}, got {}",
            tuple(expected),
            tuple(shape)
        )));
    }
    Ok(())
}

/// An optional array's data after checking its shape; None stays None.
pub(crate) fn optional_shaped<'a, T: numpy::Element, D: Dimension>(
    name: &str,
    arr: &'a Option<PyReadonlyArray<'_, T, D>>,
    expected: &[usize],
) -> PyResult<Option<&'a [T]>> {
    match arr {
        Some(a) => {
            check_shape(name, a.shape(), expected)?;
            Ok(Some(contiguous(name, a)?))
        }
        None => Ok(None),
    }
}

/// (F, H, W) of a colour stack, or a ValueError unless its shape is (F, H, W, 3).
pub(crate) fn stack_dims(shape: &[usize]) -> PyResult<(usize, usize, usize)> {
    match shape {
        [f, h, w, 3] => Ok((*f, *h, *w)),
        _ => Err(PyValueError::new_err(format!(
            "stack: expected shape (F, H, W, 3), got {}",
            tuple(shape)
        ))),
    }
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
