//! Bindings of the `albedo` kernel (in-plane shading and sky offset on a
//! near-great-circle sun path); the Python face is `solargonio.albedo`.

use crate::albedo::{fit_in_plane, InPlaneInput, InPlaneParams};
use crate::bindings::common::{check_shape, contiguous, optional_shaped, to_numpy, to_py_err};
use crate::normals::V3;
use numpy::{PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// Robust per-pixel `y_f = E_f max(0, m . s_f) + c g_f` with `m` in the path plane;
/// see `solargonio.albedo.fit_in_plane`.
#[pyfunction]
#[pyo3(signature = (intensity, sun_cam, irradiance, sky_profile, pole, mask=None, valid=None,
                    bounce_profile=None, bounce=None, noise_sigma=0.0, min_lit=4, cast_sigmas=4.0, cast_fraction=0.25,
                    bright_sigmas=6.0, bright_fraction=0.1, max_iterations=15))]
#[allow(clippy::too_many_arguments)]
fn fit_in_plane_core<'py>(
    py: Python<'py>,
    intensity: PyReadonlyArrayDyn<'py, f32>,
    sun_cam: PyReadonlyArrayDyn<'py, f64>,
    irradiance: PyReadonlyArrayDyn<'py, f64>,
    sky_profile: PyReadonlyArrayDyn<'py, f64>,
    pole: PyReadonlyArrayDyn<'py, f64>,
    mask: Option<PyReadonlyArrayDyn<'py, bool>>,
    valid: Option<PyReadonlyArrayDyn<'py, bool>>,
    bounce_profile: Option<PyReadonlyArrayDyn<'py, f64>>,
    bounce: Option<PyReadonlyArrayDyn<'py, f32>>,
    noise_sigma: f64,
    min_lit: usize,
    cast_sigmas: f64,
    cast_fraction: f64,
    bright_sigmas: f64,
    bright_fraction: f64,
    max_iterations: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let shape = intensity.shape().to_vec();
    let (f, h, w) = match shape.as_slice() {
        [f, h, w] => (*f, *h, *w),
        _ => {
            return Err(PyValueError::new_err(format!(
                "intensity: expected shape (F, H, W), got {shape:?}"
            )))
        }
    };
    check_shape("sun_cam", sun_cam.shape(), &[f, 3])?;
    check_shape("irradiance", irradiance.shape(), &[f])?;
    check_shape("sky_profile", sky_profile.shape(), &[f])?;
    check_shape("pole", pole.shape(), &[3])?;
    let sun: Vec<V3> = contiguous("sun_cam", &sun_cam)?
        .chunks(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    let p = contiguous("pole", &pole)?;
    let bounce_s = match (
        optional_shaped("bounce_profile", &bounce_profile, &[f])?,
        optional_shaped("bounce", &bounce, &[h, w])?,
    ) {
        (Some(hp), Some(b)) => Some((hp, b)),
        (None, None) => None,
        _ => {
            return Err(PyValueError::new_err(
                "bounce and bounce_profile: give both or neither",
            ))
        }
    };
    let input = InPlaneInput {
        intensity: contiguous("intensity", &intensity)?,
        sun: &sun,
        irradiance: contiguous("irradiance", &irradiance)?,
        sky_profile: contiguous("sky_profile", &sky_profile)?,
        pole: [p[0], p[1], p[2]],
        mask: optional_shaped("mask", &mask, &[h, w])?,
        valid: optional_shaped("valid", &valid, &[f, h, w])?,
        noise_sigma,
        bounce: bounce_s,
    };
    let params = InPlaneParams {
        min_lit,
        cast_sigmas,
        cast_fraction,
        bright_sigmas,
        bright_fraction,
        max_iterations,
        ..InPlaneParams::default()
    };
    let out = py
        .allow_threads(|| fit_in_plane(&input, &params))
        .map_err(to_py_err)?;
    let d = PyDict::new(py);
    d.set_item("m", to_numpy(py, out.m, &[h, w, 3])?)?;
    d.set_item("sky", to_numpy(py, out.sky, &[h, w])?)?;
    d.set_item("cov", to_numpy(py, out.cov, &[h, w, 6])?)?;
    d.set_item("rms", to_numpy(py, out.rms, &[h, w])?)?;
    d.set_item("lit", to_numpy(py, out.lit, &[h, w])?)?;
    d.set_item("sky_samples", to_numpy(py, out.sky_samples, &[h, w])?)?;
    d.set_item("flags", to_numpy(py, out.flags, &[h, w])?)?;
    d.set_item("states", to_numpy(py, out.states, &[f, h, w])?)?;
    d.set_item("e1", out.e1.to_vec())?;
    d.set_item("e2", out.e2.to_vec())?;
    Ok(d)
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(fit_in_plane_core, m)?)?;
    Ok(())
}
