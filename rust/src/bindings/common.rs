//! Helpers shared by the binding files.

use crate::error::KernelError;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::PyErr;

/// Map a kernel error to a Python exception: bad input is a `ValueError`,
/// data that allow no answer a `RuntimeError`; the message is kept as is.
pub(crate) fn to_py_err(err: KernelError) -> PyErr {
    match err {
        KernelError::InvalidInput(msg) => PyValueError::new_err(msg),
        KernelError::Degenerate(msg) => PyRuntimeError::new_err(msg),
    }
}
