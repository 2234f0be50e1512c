//! Bindings of the `integrate` kernels.

use crate::bindings::common::{contiguous, to_py_err};
use crate::integrate::{integrate, IntegrateOptions, Method, Projection};
use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// Integrate a normal map; returns a dict of arrays (see `solargonio.integrate`).
#[pyfunction]
#[pyo3(signature = (normals, mask=None, weights=None, pinhole=None, method="pcg", tol=1e-6,
                    max_iterations=1000, max_slope_deg=85.0, robust_rounds=0, reference_depth=1.0,
                    cycle="W"))]
#[allow(clippy::too_many_arguments)]
fn integrate_normals<'py>(
    py: Python<'py>,
    normals: PyReadonlyArray3<'py, f32>,
    mask: Option<PyReadonlyArray2<'py, bool>>,
    weights: Option<PyReadonlyArray2<'py, f32>>,
    pinhole: Option<(f64, f64, f64, f64)>,
    method: &str,
    tol: f64,
    max_iterations: usize,
    max_slope_deg: f64,
    robust_rounds: usize,
    reference_depth: f64,
    cycle: &str,
) -> PyResult<Bound<'py, PyDict>> {
    let shape = normals.shape();
    if shape[2] != 3 {
        return Err(PyValueError::new_err(format!(
            "normals: expected shape (H, W, 3), got {shape:?}"
        )));
    }
    let (h, w) = (shape[0], shape[1]);
    let method = match method {
        "pcg" => Method::Pcg,
        "multigrid" => Method::Multigrid,
        "relaxation" => Method::Relaxation,
        other => {
            return Err(PyValueError::new_err(format!(
                "method: unknown {other:?}; use 'pcg', 'multigrid' or 'relaxation'"
            )))
        }
    };
    let coarse_visits = match cycle {
        "W" | "w" => 2,
        "V" | "v" => 1,
        other => {
            return Err(PyValueError::new_err(format!(
                "cycle: unknown {other:?}; use 'W' or 'V'"
            )))
        }
    };
    let n_slice = contiguous("normals", &normals)?;
    let m_slice = match &mask {
        Some(m) => Some(contiguous("mask", m)?),
        None => None,
    };
    let w_slice = match &weights {
        Some(a) => Some(contiguous("weights", a)?),
        None => None,
    };
    let proj = match pinhole {
        Some((fx, fy, cx, cy)) => Projection::Pinhole { fx, fy, cx, cy },
        None => Projection::Orthographic,
    };
    let opts = IntegrateOptions {
        method,
        tol,
        max_iterations,
        max_slope: max_slope_deg.to_radians(),
        robust_rounds,
        reference_depth,
        coarse_visits,
    };
    let res = py
        .allow_threads(|| integrate(n_slice, w, h, m_slice, w_slice, proj, &opts))
        .map_err(to_py_err)?;
    let out = PyDict::new(py);
    out.set_item(
        "height",
        PyArray1::from_vec(py, res.height).reshape([h, w])?,
    )?;
    if let Some(d) = res.depth {
        out.set_item("depth", PyArray1::from_vec(py, d).reshape([h, w])?)?;
    } else {
        out.set_item("depth", py.None())?;
    }
    out.set_item(
        "components",
        PyArray1::from_vec(py, res.components).reshape([h, w])?,
    )?;
    out.set_item("flags", PyArray1::from_vec(py, res.flags).reshape([h, w])?)?;
    let sizes: Vec<i64> = res.component_sizes.iter().map(|s| *s as i64).collect();
    out.set_item("component_sizes", PyArray1::from_vec(py, sizes))?;
    out.set_item("n_components", res.n_components)?;
    out.set_item("iterations", res.iterations)?;
    out.set_item("residual_rms", res.residual_rms)?;
    out.set_item("relative_residual", res.relative_residual)?;
    out.set_item("converged", res.converged)?;
    Ok(out)
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(integrate_normals, m)?)?;
    Ok(())
}
