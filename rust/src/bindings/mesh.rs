//! Bindings of the `mesh` kernels.

use crate::bindings::common::to_py_err;
use crate::mesh::{adaptive_mesh, grid_mesh, vertex_normals, PixelMesh};
use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn to_dict<'py>(py: Python<'py>, m: PixelMesh) -> PyResult<Bound<'py, PyDict>> {
    let out = PyDict::new(py);
    let nf = m.faces.len();
    let flat: Vec<u32> = m.faces.into_iter().flatten().collect();
    out.set_item("vertex_pixels", PyArray1::from_vec(py, m.vertex_pixels))?;
    out.set_item("faces", PyArray1::from_vec(py, flat).reshape([nf, 3])?)?;
    out.set_item("max_error", m.max_error)?;
    out.set_item("covered_pixels", m.covered_pixels)?;
    Ok(out)
}

type Inputs<'a> = (&'a [f32], Option<&'a [bool]>, usize, usize);

fn slices<'a>(
    height: &'a PyReadonlyArray2<'_, f32>,
    mask: &'a Option<PyReadonlyArray2<'_, bool>>,
) -> PyResult<Inputs<'a>> {
    let shape = height.shape();
    let h = height
        .as_slice()
        .map_err(|_| PyValueError::new_err("height: array must be C-contiguous"))?;
    let m = match mask {
        Some(m) => Some(
            m.as_slice()
                .map_err(|_| PyValueError::new_err("mask: array must be C-contiguous"))?,
        ),
        None => None,
    };
    Ok((h, m, shape[1], shape[0]))
}

/// Grid mesh on pixel centres; returns dict(vertex_pixels, faces, max_error, covered_pixels).
#[pyfunction]
#[pyo3(signature = (height, mask=None))]
fn grid_mesh_pixels<'py>(
    py: Python<'py>,
    height: PyReadonlyArray2<'py, f32>,
    mask: Option<PyReadonlyArray2<'py, bool>>,
) -> PyResult<Bound<'py, PyDict>> {
    let (h, m, w, rows) = slices(&height, &mask)?;
    let mesh = py
        .allow_threads(|| grid_mesh(h, w, rows, m))
        .map_err(to_py_err)?;
    to_dict(py, mesh)
}

/// Adaptive constrained-Delaunay mesh within `max_error` (height units).
#[pyfunction]
#[pyo3(signature = (height, mask=None, max_error=0.5))]
fn adaptive_mesh_pixels<'py>(
    py: Python<'py>,
    height: PyReadonlyArray2<'py, f32>,
    mask: Option<PyReadonlyArray2<'py, bool>>,
    max_error: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let (h, m, w, rows) = slices(&height, &mask)?;
    let mesh = py
        .allow_threads(|| adaptive_mesh(h, w, rows, m, max_error))
        .map_err(to_py_err)?;
    to_dict(py, mesh)
}

/// Area-weighted unit vertex normals of a mesh: (V, 3) float32.
#[pyfunction]
fn mesh_vertex_normals<'py>(
    py: Python<'py>,
    vertices: PyReadonlyArray2<'py, f64>,
    faces: PyReadonlyArray2<'py, u32>,
) -> PyResult<Bound<'py, numpy::PyArray2<f32>>> {
    if vertices.shape()[1] != 3 || faces.shape()[1] != 3 {
        return Err(PyValueError::new_err(
            "vertices and faces: expected shapes (V, 3) and (T, 3)",
        ));
    }
    let v = vertices
        .as_slice()
        .map_err(|_| PyValueError::new_err("vertices: array must be C-contiguous"))?;
    let f = faces
        .as_slice()
        .map_err(|_| PyValueError::new_err("faces: array must be C-contiguous"))?;
    let v3: Vec<[f64; 3]> = v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let f3: Vec<[u32; 3]> = f.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let n = py
        .allow_threads(|| vertex_normals(&v3, &f3))
        .map_err(to_py_err)?;
    let nv = n.len();
    let flat: Vec<f32> = n.into_iter().flatten().collect();
    PyArray1::from_vec(py, flat).reshape([nv, 3])
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(grid_mesh_pixels, m)?)?;
    m.add_function(wrap_pyfunction!(adaptive_mesh_pixels, m)?)?;
    m.add_function(wrap_pyfunction!(mesh_vertex_normals, m)?)?;
    Ok(())
}
