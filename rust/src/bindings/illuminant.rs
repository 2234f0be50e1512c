//! Bindings of the `illuminant` kernels (Sec 3.3.2).

use crate::bindings::common::{contiguous, optional_shaped, stack_dims, to_numpy, to_py_err};
use crate::illuminant::{self, IlluminantInputs, IlluminantParams};
use numpy::{PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// Illuminant chromaticity from the chromaticity lines of a stack (F, H, W, 3).
///
/// Returns a dict: chromaticity (2,) float64 (r, g), covariance (2, 2),
/// candidates (int), rms_distance (float), and the inlier lines as
/// line_pixel (N,) int64 (row * W + column), line_centroid (N, 2),
/// line_direction (N, 2) float64. Raises RuntimeError when the scene does not
/// allow an estimate.
#[pyfunction]
#[pyo3(signature = (
    stack, mask=None, saturated=None, *, noise_floor=0.0, saturation_level=f32::INFINITY,
    min_samples=6, min_extent=0.02, max_thickness_ratio=0.1, min_line_angle_deg=10.0,
    distance_floor=0.001, max_lines=20000, iterations=2000, min_inliers=6, seed=0x5EED
))]
#[allow(clippy::too_many_arguments)]
fn estimate_illuminant_lines<'py>(
    py: Python<'py>,
    stack: PyReadonlyArrayDyn<'py, f32>,
    mask: Option<PyReadonlyArrayDyn<'py, bool>>,
    saturated: Option<PyReadonlyArrayDyn<'py, bool>>,
    noise_floor: f32,
    saturation_level: f32,
    min_samples: usize,
    min_extent: f32,
    max_thickness_ratio: f32,
    min_line_angle_deg: f32,
    distance_floor: f32,
    max_lines: usize,
    iterations: usize,
    min_inliers: usize,
    seed: u64,
) -> PyResult<Bound<'py, PyDict>> {
    let (frames, height, width) = stack_dims(stack.shape())?;
    let data = contiguous("stack", &stack)?;
    let mask_slice = optional_shaped("mask", &mask, &[height, width])?;
    let sat_slice = optional_shaped("saturated", &saturated, &[frames, height, width])?;
    if max_lines < 2 || iterations == 0 || min_samples < 3 {
        return Err(PyValueError::new_err(
            "max_lines must be >= 2, iterations >= 1 and min_samples >= 3",
        ));
    }
    let params = IlluminantParams {
        noise_floor,
        saturation_level,
        min_samples,
        min_extent,
        max_thickness_ratio,
        min_line_angle_rad: min_line_angle_deg.to_radians(),
        distance_floor,
        max_lines,
        iterations,
        min_inliers,
        seed,
    };
    let inputs = IlluminantInputs {
        data,
        frames,
        height,
        width,
        mask: mask_slice,
        saturated: sat_slice,
    };
    let r = py
        .allow_threads(|| illuminant::estimate(&inputs, &params))
        .map_err(to_py_err)?;
    let out = PyDict::new(py);
    out.set_item("chromaticity", to_numpy(py, r.chromaticity.to_vec(), &[2])?)?;
    out.set_item("covariance", to_numpy(py, r.covariance.to_vec(), &[2, 2])?)?;
    out.set_item("candidates", r.candidates)?;
    out.set_item("rms_distance", r.rms_distance)?;
    let n = r.lines.len();
    let pix: Vec<i64> = r.lines.iter().map(|l| l.pixel as i64).collect();
    let cen: Vec<f64> = r.lines.iter().flat_map(|l| l.centroid).collect();
    let dir: Vec<f64> = r.lines.iter().flat_map(|l| l.direction).collect();
    out.set_item("line_pixel", to_numpy(py, pix, &[n])?)?;
    out.set_item("line_centroid", to_numpy(py, cen, &[n, 2])?)?;
    out.set_item("line_direction", to_numpy(py, dir, &[n, 2])?)?;
    Ok(out)
}

/// Every candidate chromaticity line of a stack (diagnostics): a dict of
/// pixel (N,), centroid (N, 2), direction (N, 2), thickness, spread, n_eff,
/// t_high, t_low (N,).
#[pyfunction]
#[pyo3(signature = (stack, mask=None, *, noise_floor=0.0, min_extent=0.02, max_thickness_ratio=0.1))]
fn illuminant_candidate_lines<'py>(
    py: Python<'py>,
    stack: PyReadonlyArrayDyn<'py, f32>,
    mask: Option<PyReadonlyArrayDyn<'py, bool>>,
    noise_floor: f32,
    min_extent: f32,
    max_thickness_ratio: f32,
) -> PyResult<Bound<'py, PyDict>> {
    let shape = stack.shape().to_vec();
    if shape.len() != 4 || shape[3] != 3 {
        return Err(PyValueError::new_err(format!(
            "stack: expected shape (F, H, W, 3), got {shape:?}"
        )));
    }
    let data = contiguous("stack", &stack)?;
    let mask_slice = match &mask {
        Some(m) => Some(contiguous("mask", m)?),
        None => None,
    };
    let inputs = IlluminantInputs {
        data,
        frames: shape[0],
        height: shape[1],
        width: shape[2],
        mask: mask_slice,
        saturated: None,
    };
    let params = IlluminantParams {
        noise_floor,
        min_extent,
        max_thickness_ratio,
        ..Default::default()
    };
    let lines = py
        .allow_threads(|| illuminant::candidate_lines(&inputs, &params))
        .map_err(to_py_err)?;
    let n = lines.len();
    let out = PyDict::new(py);
    let col =
        |f: &dyn Fn(&illuminant::ChromaLine) -> f64| lines.iter().map(f).collect::<Vec<f64>>();
    out.set_item(
        "pixel",
        to_numpy(py, lines.iter().map(|l| l.pixel as i64).collect(), &[n])?,
    )?;
    out.set_item(
        "centroid",
        to_numpy(py, lines.iter().flat_map(|l| l.centroid).collect(), &[n, 2])?,
    )?;
    out.set_item(
        "direction",
        to_numpy(
            py,
            lines.iter().flat_map(|l| l.direction).collect(),
            &[n, 2],
        )?,
    )?;
    out.set_item("thickness", to_numpy(py, col(&|l| l.thickness), &[n])?)?;
    out.set_item("spread", to_numpy(py, col(&|l| l.spread), &[n])?)?;
    out.set_item("n_eff", to_numpy(py, col(&|l| l.n_eff), &[n])?)?;
    out.set_item("t_high", to_numpy(py, col(&|l| l.t_high), &[n])?)?;
    out.set_item("t_low", to_numpy(py, col(&|l| l.t_low), &[n])?)?;
    Ok(out)
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(estimate_illuminant_lines, m)?)?;
    m.add_function(wrap_pyfunction!(illuminant_candidate_lines, m)?)?;
    Ok(())
}
