//! Bindings of the `indoor` kernels (per-pixel EQ39/EQ40 fits).

use crate::bindings::common::{contiguous, to_py_err};
use crate::indoor::{self, FitOptions, PixelFit};
use numpy::{IntoPyArray, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn options(
    sigma_e: f64,
    noise_floor: f64,
    detect_sigma: f64,
    terminator_margin: f64,
    max_iter: usize,
    ks_gain_power: f64,
    joint_multistart: bool,
) -> PyResult<FitOptions> {
    if !(0.0..=2.0).contains(&ks_gain_power) {
        return Err(PyValueError::new_err("ks_gain_power: must be in [0, 2]"));
    }
    if !(sigma_e.is_finite() && sigma_e >= 0.0) {
        return Err(PyValueError::new_err(
            "sigma_e: must be finite and >= 0 [rad]",
        ));
    }
    if !(noise_floor.is_finite() && noise_floor > 0.0) {
        return Err(PyValueError::new_err("noise_floor: must be finite and > 0"));
    }
    if !(detect_sigma.is_finite() && detect_sigma > 0.0) {
        return Err(PyValueError::new_err("detect_sigma: must be > 0"));
    }
    if !(0.0..1.5).contains(&terminator_margin) {
        return Err(PyValueError::new_err(
            "terminator_margin: must be in [0, 1.5) [rad]",
        ));
    }
    if max_iter == 0 {
        return Err(PyValueError::new_err("max_iter: must be >= 1"));
    }
    Ok(FitOptions {
        sigma_e,
        noise_floor,
        detect_sigma,
        terminator_margin,
        max_iter,
        ks_gain_power,
        joint_multistart,
    })
}

fn view_slice<'a>(views: &'a Option<PyReadonlyArray1<'a, f64>>) -> PyResult<&'a [f64]> {
    match views {
        None => Ok(&[]),
        Some(v) => v
            .as_slice()
            .map_err(|_| PyValueError::new_err("view_angles: expected a contiguous (N,) array")),
    }
}

/// Convert per-pixel fits to a dict of (N,) arrays.
fn to_dict<'py>(py: Python<'py>, fits: Vec<PixelFit>) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    macro_rules! column {
        ($name:ident) => {
            d.set_item(
                stringify!($name),
                fits.iter()
                    .map(|f| f.$name)
                    .collect::<Vec<_>>()
                    .into_pyarray(py),
            )?;
        };
    }
    column!(angle);
    column!(angle_std);
    column!(a1);
    column!(a1_std);
    column!(a2);
    column!(a2_std);
    column!(b1);
    column!(b1_std);
    column!(b2);
    column!(b2_std);
    column!(b3);
    column!(b3_std);
    column!(ks);
    column!(ks_std);
    column!(sigma_alpha);
    column!(sigma_alpha_std);
    column!(n_diffuse);
    column!(n_specular);
    column!(flags);
    column!(material);
    column!(leak);
    Ok(d)
}

/// Per-pixel fits of EQ39 (diffuse) and EQ40 (specular) to separated components.
#[pyfunction]
#[pyo3(signature = (theta, diffuse, specular, valid, saturated, *, view_angles=None, sigma_e=0.0, noise_floor=1e-4,
                    detect_sigma=5.0, terminator_margin=0.0873, max_iter=100, ks_gain_power=2.0))]
#[allow(clippy::too_many_arguments)]
fn indoor_fit_separated<'py>(
    py: Python<'py>,
    theta: PyReadonlyArray1<'py, f64>,
    diffuse: PyReadonlyArray2<'py, f32>,
    specular: PyReadonlyArray2<'py, f32>,
    valid: PyReadonlyArray2<'py, bool>,
    saturated: PyReadonlyArray2<'py, bool>,
    view_angles: Option<PyReadonlyArray1<'py, f64>>,
    sigma_e: f64,
    noise_floor: f64,
    detect_sigma: f64,
    terminator_margin: f64,
    max_iter: usize,
    ks_gain_power: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let opts = options(
        sigma_e,
        noise_floor,
        detect_sigma,
        terminator_margin,
        max_iter,
        ks_gain_power,
        true,
    )?;
    let theta_s = theta
        .as_slice()
        .map_err(|_| PyValueError::new_err("theta: expected a contiguous (F,) array"))?;
    let n = diffuse.shape()[1];
    let (d, s, v, sat) = (
        contiguous("diffuse", &diffuse)?,
        contiguous("specular", &specular)?,
        contiguous("valid", &valid)?,
        contiguous("saturated", &saturated)?,
    );
    let views = view_slice(&view_angles)?;
    let fits = py
        .allow_threads(|| indoor::fit_separated(theta_s, d, s, v, sat, views, n, &opts))
        .map_err(to_py_err)?;
    to_dict(py, fits)
}

/// Joint per-pixel fit of both components to the unseparated intensity
/// (`multistart=false`: only the naive start, for comparisons).
#[pyfunction]
#[pyo3(signature = (theta, intensity, valid, saturated, *, view_angles=None, sigma_e=0.0, noise_floor=1e-4,
                    detect_sigma=5.0, terminator_margin=0.0873, max_iter=100, ks_gain_power=2.0,
                    multistart=true))]
#[allow(clippy::too_many_arguments)]
fn indoor_fit_joint<'py>(
    py: Python<'py>,
    theta: PyReadonlyArray1<'py, f64>,
    intensity: PyReadonlyArray2<'py, f32>,
    valid: PyReadonlyArray2<'py, bool>,
    saturated: PyReadonlyArray2<'py, bool>,
    view_angles: Option<PyReadonlyArray1<'py, f64>>,
    sigma_e: f64,
    noise_floor: f64,
    detect_sigma: f64,
    terminator_margin: f64,
    max_iter: usize,
    ks_gain_power: f64,
    multistart: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let opts = options(
        sigma_e,
        noise_floor,
        detect_sigma,
        terminator_margin,
        max_iter,
        ks_gain_power,
        multistart,
    )?;
    let theta_s = theta
        .as_slice()
        .map_err(|_| PyValueError::new_err("theta: expected a contiguous (F,) array"))?;
    let n = intensity.shape()[1];
    let (i, v, sat) = (
        contiguous("intensity", &intensity)?,
        contiguous("valid", &valid)?,
        contiguous("saturated", &saturated)?,
    );
    let views = view_slice(&view_angles)?;
    let fits = py
        .allow_threads(|| indoor::fit_joint(theta_s, i, v, sat, views, n, &opts))
        .map_err(to_py_err)?;
    to_dict(py, fits)
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(indoor_fit_separated, m)?)?;
    m.add_function(wrap_pyfunction!(indoor_fit_joint, m)?)?;
    macro_rules! constant {
        ($name:ident) => {
            m.add(concat!("INDOOR_", stringify!($name)), indoor::$name)?;
        };
    }
    constant!(FLAG_NO_DATA);
    constant!(FLAG_DARK);
    constant!(FLAG_DIFFUSE_ABSENT);
    constant!(FLAG_SPECULAR_ABSENT);
    constant!(FLAG_SPECULAR_OUT_OF_RANGE);
    constant!(FLAG_SATURATED);
    constant!(FLAG_INCONSISTENT);
    constant!(FLAG_ROUGHNESS_UNRESOLVED);
    constant!(FLAG_FIT_FAILED);
    constant!(MATERIAL_UNKNOWN);
    constant!(MATERIAL_DIELECTRIC);
    constant!(MATERIAL_MATTE);
    constant!(MATERIAL_METAL);
    Ok(())
}
