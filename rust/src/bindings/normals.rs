//! Bindings of the `normals` kernels (thesis Sec 6.5 and the robust fit).
//!
//! The Python face (`solargonio.normals`) validates dtypes and shapes and makes
//! arrays C-contiguous; these functions still check and say which argument is wrong.

use crate::bindings::common::{check_shape, contiguous, optional_shaped, to_numpy, to_py_err};
use crate::normals::broad_lobe::{
    broad_highlight_counts, broad_lobe_normals, BroadLobeInput, BroadLobeParams,
};
use crate::normals::weak_pool::{pool_weak_component, WeakPoolInput, WeakPoolParams};
use crate::normals::{
    fit_normals, thesis_normals, AlbedoPrior, FitInput, FitParams, KdSource, SkyModel,
    ThesisParams, V3,
};
use numpy::{PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn sun_vectors(sun: &PyReadonlyArrayDyn<'_, f64>, frames: usize) -> PyResult<Vec<V3>> {
    check_shape("sun_cam", sun.shape(), &[frames, 3])?;
    let s = contiguous("sun_cam", sun)?;
    Ok(s.chunks(3).map(|c| [c[0], c[1], c[2]]).collect())
}

/// Thesis Sec 6.5 kernel; see `solargonio.normals.thesis_normals`.
#[pyfunction]
#[pyo3(signature = (intensity, sun_cam, irradiance=None, mask=None, valid=None, view=None,
                    kd_scalar=None, kd_map=None, materials=None, window_deg=30.0, min_lit=3,
                    lit_threshold=None, kd_quantiles=(0.97, 0.995)))]
#[allow(clippy::too_many_arguments)]
fn thesis_normals_core<'py>(
    py: Python<'py>,
    intensity: PyReadonlyArrayDyn<'py, f32>,
    sun_cam: PyReadonlyArrayDyn<'py, f64>,
    irradiance: Option<PyReadonlyArrayDyn<'py, f64>>,
    mask: Option<PyReadonlyArrayDyn<'py, bool>>,
    valid: Option<PyReadonlyArrayDyn<'py, bool>>,
    view: Option<PyReadonlyArrayDyn<'py, f32>>,
    kd_scalar: Option<f64>,
    kd_map: Option<PyReadonlyArrayDyn<'py, f32>>,
    materials: Option<PyReadonlyArrayDyn<'py, i32>>,
    window_deg: f64,
    min_lit: usize,
    lit_threshold: Option<f64>,
    kd_quantiles: (f64, f64),
) -> PyResult<Bound<'py, PyDict>> {
    let shape = intensity.shape().to_vec();
    if shape.len() != 3 {
        return Err(PyValueError::new_err(format!(
            "intensity: expected shape (F, H, W), got {shape:?}"
        )));
    }
    let (f, h, w) = (shape[0], shape[1], shape[2]);
    let sun = sun_vectors(&sun_cam, f)?;
    let inten = contiguous("intensity", &intensity)?;
    let irr = optional_shaped("irradiance", &irradiance, &[f])?;
    let mask_s = optional_shaped("mask", &mask, &[h, w])?;
    let valid_s = optional_shaped("valid", &valid, &[f, h, w])?;
    let view_s = optional_shaped("view", &view, &[h, w, 3])?;
    let kd_map_s = optional_shaped("kd_sun", &kd_map, &[h, w])?;
    let labels_s = optional_shaped("materials", &materials, &[h, w])?;
    let kd = match (kd_scalar, kd_map_s, labels_s) {
        (Some(k), _, _) => KdSource::Scalar(k),
        (None, Some(m), _) => KdSource::Map(m),
        (None, None, Some(l)) => KdSource::Labels(l),
        (None, None, None) => KdSource::Estimate,
    };
    let params = ThesisParams {
        window: window_deg.to_radians(),
        min_lit,
        lit_threshold,
        kd_quantiles,
    };
    let out = py
        .allow_threads(|| {
            thesis_normals(
                inten,
                f,
                h * w,
                &sun,
                irr,
                mask_s,
                valid_s,
                view_s,
                kd,
                &params,
            )
        })
        .map_err(to_py_err)?;
    let d = PyDict::new(py);
    d.set_item("n1", to_numpy(py, out.n1, &[h, w, 3])?)?;
    d.set_item("n2", to_numpy(py, out.n2, &[h, w, 3])?)?;
    d.set_item("peak_intensity", to_numpy(py, out.peak_intensity, &[h, w])?)?;
    d.set_item("peak_sun", to_numpy(py, out.peak_sun, &[h, w, 3])?)?;
    let phi_deg: Vec<f32> = out.phi.iter().map(|v| v.to_degrees()).collect();
    d.set_item("phi_deg", to_numpy(py, phi_deg, &[h, w])?)?;
    d.set_item("flags", to_numpy(py, out.flags, &[h, w])?)?;
    d.set_item("kd_sun", out.kd_sun)?;
    d.set_item("kd_labels", out.kd_labels)?;
    d.set_item("evidence", to_numpy(py, out.evidence, &[h, w])?)?;
    d.set_item("evidence_sigma", out.evidence_sigma)?;
    d.set_item("pole", out.path.pole.to_vec())?;
    d.set_item("path_offset_deg", out.path.offset.to_degrees())?;
    d.set_item("path_spread_deg", out.path.spread.to_degrees())?;
    d.set_item("path_condition", out.path.condition)?;
    Ok(d)
}

/// Robust least-squares kernel; see `solargonio.normals.fit_normals`.
#[pyfunction]
#[pyo3(signature = (intensity, sun_cam, irradiance=None, mask=None, valid=None, view=None,
                    ambient=None, sky_ratio=None, up_cam=None, ground_albedo=0.0,
                    albedo_prior_scalar=None, albedo_prior_map=None, estimate_irradiance=true,
                    noise_sigma=None, min_lit=3, max_iter=20, ambiguity_chi2=9.0, mirror_min_direct=0,
                    max_uncertainty_deg=10.0, nan_uncertainty_deg=45.0, cast_sigmas=4.0,
                    cast_fraction=0.25, cast_grow_sigmas=2.5, cast_dark_sigmas=3.0,
                    bright_sigmas=6.0, irradiance_iters=15,
                    irradiance_sample=30000, kd_quantiles=(0.97, 0.995),
                    min_condition=0.02, model_error=0.005))]
#[allow(clippy::too_many_arguments)]
fn fit_normals_core<'py>(
    py: Python<'py>,
    intensity: PyReadonlyArrayDyn<'py, f32>,
    sun_cam: PyReadonlyArrayDyn<'py, f64>,
    irradiance: Option<PyReadonlyArrayDyn<'py, f64>>,
    mask: Option<PyReadonlyArrayDyn<'py, bool>>,
    valid: Option<PyReadonlyArrayDyn<'py, bool>>,
    view: Option<PyReadonlyArrayDyn<'py, f32>>,
    ambient: Option<PyReadonlyArrayDyn<'py, f32>>,
    sky_ratio: Option<PyReadonlyArrayDyn<'py, f64>>,
    up_cam: Option<PyReadonlyArrayDyn<'py, f64>>,
    ground_albedo: f64,
    albedo_prior_scalar: Option<f64>,
    albedo_prior_map: Option<PyReadonlyArrayDyn<'py, f32>>,
    estimate_irradiance: bool,
    noise_sigma: Option<f64>,
    min_lit: usize,
    max_iter: usize,
    ambiguity_chi2: f64,
    mirror_min_direct: usize,
    max_uncertainty_deg: f64,
    nan_uncertainty_deg: f64,
    cast_sigmas: f64,
    cast_fraction: f64,
    cast_grow_sigmas: f64,
    cast_dark_sigmas: f64,
    bright_sigmas: f64,
    irradiance_iters: usize,
    irradiance_sample: usize,
    kd_quantiles: (f64, f64),
    min_condition: f64,
    model_error: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let shape = intensity.shape().to_vec();
    let (f, h, w, c) = match shape.as_slice() {
        [f, h, w] => (*f, *h, *w, 1usize),
        [f, h, w, c] => (*f, *h, *w, *c),
        _ => {
            return Err(PyValueError::new_err(format!(
                "intensity: expected shape (F, H, W) or (F, H, W, C), got {shape:?}"
            )))
        }
    };
    let sun = sun_vectors(&sun_cam, f)?;
    let inten = contiguous("intensity", &intensity)?;
    let irr = optional_shaped("irradiance", &irradiance, &[f])?;
    let mask_s = optional_shaped("mask", &mask, &[h, w])?;
    let valid_s = optional_shaped("valid", &valid, &[f, h, w])?;
    let view_s = optional_shaped("view", &view, &[h, w, 3])?;
    let chan_shape = |lead: &[usize]| -> Vec<usize> {
        let mut v = lead.to_vec();
        if shape.len() == 4 {
            v.push(c);
        }
        v
    };
    let (ambient_s, per_frame) = match &ambient {
        Some(a) => {
            let s = a.shape().to_vec();
            if s == chan_shape(&[h, w]) {
                (Some(contiguous("ambient", a)?), false)
            } else if s == chan_shape(&[f, h, w]) {
                (Some(contiguous("ambient", a)?), true)
            } else {
                return Err(PyValueError::new_err(format!(
                    "ambient: expected shape {:?} or {:?}, got {s:?}",
                    chan_shape(&[h, w]),
                    chan_shape(&[f, h, w])
                )));
            }
        }
        None => (None, false),
    };
    let sky = match (&sky_ratio, &up_cam) {
        (Some(k), Some(u)) => {
            check_shape("sky_ratio", k.shape(), &[f])?;
            check_shape("up_cam", u.shape(), &[3])?;
            let us = contiguous("up_cam", u)?;
            Some(SkyModel {
                ratio: contiguous("sky_ratio", k)?.to_vec(),
                up: [us[0], us[1], us[2]],
                ground_albedo,
            })
        }
        (None, Some(u)) if ground_albedo > 0.0 => {
            check_shape("up_cam", u.shape(), &[3])?;
            let us = contiguous("up_cam", u)?;
            Some(SkyModel {
                ratio: vec![0.0; f],
                up: [us[0], us[1], us[2]],
                ground_albedo,
            })
        }
        (Some(_), None) => {
            return Err(PyValueError::new_err(
                "sky_ratio: the sky model needs up_cam (the zenith in the camera frame)",
            ))
        }
        (None, None) if ground_albedo > 0.0 => return Err(PyValueError::new_err(
            "ground_albedo: the ground-bounce model needs up_cam (the zenith in the camera frame)",
        )),
        _ => None,
    };
    let prior_map_s = optional_shaped("albedo_prior", &albedo_prior_map, &[h, w])?;
    let albedo_prior = match (albedo_prior_scalar, prior_map_s) {
        (Some(a), _) => AlbedoPrior::Scalar(a),
        (None, Some(m)) => AlbedoPrior::Map(m),
        (None, None) => AlbedoPrior::Estimate,
    };
    let input = FitInput {
        intensity: inten,
        frames: f,
        pixels: h * w,
        channels: c,
        sun: &sun,
        irradiance: irr,
        mask: mask_s,
        valid: valid_s,
        view: view_s,
        ambient: ambient_s,
        ambient_per_frame: per_frame,
        sky: sky.as_ref(),
        albedo_prior,
        width: w,
    };
    let params = FitParams {
        max_iter,
        min_lit,
        noise_sigma,
        cast_sigmas,
        cast_fraction,
        cast_grow_sigmas,
        cast_dark_sigmas,
        bright_sigmas,
        ambiguity_chi2,
        mirror_min_direct,
        max_uncertainty_deg,
        nan_uncertainty_deg,
        estimate_irradiance,
        irradiance_iters,
        irradiance_tol: 1e-4,
        irradiance_sample,
        kd_quantiles,
        low_signal: 5.0,
        min_condition,
        model_error,
    };
    let out = py
        .allow_threads(|| fit_normals(&input, &params))
        .map_err(to_py_err)?;
    let d = PyDict::new(py);
    d.set_item("normals", to_numpy(py, out.normals, &[h, w, 3])?)?;
    d.set_item("albedo", to_numpy(py, out.albedo, &chan_shape(&[h, w]))?)?;
    d.set_item(
        "uncertainty_deg",
        to_numpy(py, out.uncertainty_deg, &[h, w])?,
    )?;
    d.set_item("weak_axis", to_numpy(py, out.weak_axis, &[h, w, 3])?)?;
    d.set_item(
        "strong_uncertainty_deg",
        to_numpy(py, out.strong_uncertainty_deg, &[h, w])?,
    )?;
    d.set_item("lit_count", to_numpy(py, out.lit_count, &[h, w])?)?;
    d.set_item("n1", to_numpy(py, out.n1, &[h, w, 3])?)?;
    d.set_item("n2", to_numpy(py, out.n2, &[h, w, 3])?)?;
    d.set_item("ambiguous", to_numpy(py, out.ambiguous, &[h, w])?)?;
    d.set_item("flags", to_numpy(py, out.flags, &[h, w])?)?;
    d.set_item("residual_rms", to_numpy(py, out.residual_rms, &[h, w])?)?;
    d.set_item("confidence", to_numpy(py, out.confidence, &[h, w])?)?;
    d.set_item("evidence", to_numpy(py, out.evidence, &[h, w])?)?;
    d.set_item("irradiance", to_numpy(py, out.irradiance, &[f])?)?;
    d.set_item("irradiance_estimated", out.irradiance_estimated)?;
    d.set_item("irradiance_rounds", out.irradiance_rounds)?;
    d.set_item("noise_sigma", out.noise_sigma)?;
    d.set_item("albedo_prior", out.albedo_prior)?;
    d.set_item("pole", out.path.pole.to_vec())?;
    d.set_item("path_offset_deg", out.path.offset.to_degrees())?;
    d.set_item("path_spread_deg", out.path.spread.to_degrees())?;
    d.set_item("path_condition", out.path.condition)?;
    Ok(d)
}

/// Broad-highlight normal refit (EQ27); see `solargonio.outdoor._broad_highlight_refit`.
#[pyfunction]
#[pyo3(signature = (luminance, valid, normals, albedo, irradiance, sun_cam, view, noise_sigma,
                    sigmas, iterations))]
#[allow(clippy::too_many_arguments)]
fn broad_lobe_normals_core<'py>(
    py: Python<'py>,
    luminance: PyReadonlyArrayDyn<'py, f32>,
    valid: PyReadonlyArrayDyn<'py, bool>,
    normals: PyReadonlyArrayDyn<'py, f64>,
    albedo: PyReadonlyArrayDyn<'py, f64>,
    irradiance: PyReadonlyArrayDyn<'py, f64>,
    sun_cam: PyReadonlyArrayDyn<'py, f64>,
    view: Option<PyReadonlyArrayDyn<'py, f64>>,
    noise_sigma: f64,
    sigmas: Vec<f64>,
    iterations: usize,
) -> PyResult<Bound<'py, numpy::PyArrayDyn<f32>>> {
    let shape = luminance.shape().to_vec();
    if shape.len() != 2 {
        return Err(PyValueError::new_err(format!(
            "luminance: expected shape (N, F), got {shape:?}"
        )));
    }
    let (n, f) = (shape[0], shape[1]);
    check_shape("valid", valid.shape(), &[n, f])?;
    check_shape("normals", normals.shape(), &[n, 3])?;
    check_shape("albedo", albedo.shape(), &[n])?;
    check_shape("irradiance", irradiance.shape(), &[f])?;
    let sun = sun_vectors(&sun_cam, f)?;
    let view_s = optional_shaped("view", &view, &[n, 3])?;
    let input = BroadLobeInput {
        frames: f,
        luminance: contiguous("luminance", &luminance)?,
        valid: contiguous("valid", &valid)?,
        normals: contiguous("normals", &normals)?,
        albedo: contiguous("albedo", &albedo)?,
        irradiance: contiguous("irradiance", &irradiance)?,
        sun: &sun,
        view: view_s,
    };
    let params = BroadLobeParams {
        sigmas: &sigmas,
        iterations,
        noise_sigma,
    };
    let out = py
        .allow_threads(|| broad_lobe_normals(&input, &params))
        .map_err(to_py_err)?;
    to_numpy(py, out, &[n, 3])
}

/// A per-pixel count map returned to Python.
type Counts<'py> = Bound<'py, numpy::PyArrayDyn<i32>>;

/// Broad-highlight detection counts (see `solargonio.outdoor._broad_highlight_counts`):
/// `luminance` (F, H, W) float32, `valid` (F, H, W) bool, `diffuse` (F, rows, W, 3) float32
/// for the image rows `rows` (default all). Returns `(n_bright, n_spec)`, (rows, W) int32.
#[pyfunction]
#[pyo3(signature = (luminance, valid, diffuse, *, rows=None, bright_share=0.2, specular_level=0.1))]
fn broad_highlight_counts_core<'py>(
    py: Python<'py>,
    luminance: PyReadonlyArrayDyn<'py, f32>,
    valid: PyReadonlyArrayDyn<'py, bool>,
    diffuse: PyReadonlyArrayDyn<'py, f32>,
    rows: Option<(usize, usize)>,
    bright_share: f32,
    specular_level: f32,
) -> PyResult<(Counts<'py>, Counts<'py>)> {
    let shape = luminance.shape().to_vec();
    let (f, h, w) = match shape.as_slice() {
        [f, h, w] => (*f, *h, *w),
        _ => {
            return Err(PyValueError::new_err(format!(
                "luminance: expected shape (F, H, W), got {shape:?}"
            )))
        }
    };
    check_shape("valid", valid.shape(), &[f, h, w])?;
    let (r0, r1) = rows.unwrap_or((0, h));
    if r0 > r1 || r1 > h {
        return Err(PyValueError::new_err(format!(
            "rows: expected 0 <= r0 <= r1 <= {h}, got ({r0}, {r1})"
        )));
    }
    check_shape("diffuse", diffuse.shape(), &[f, r1 - r0, w, 3])?;
    let (lum, ok, d) = (
        contiguous("luminance", &luminance)?,
        contiguous("valid", &valid)?,
        contiguous("diffuse", &diffuse)?,
    );
    let (nb, ns) = py
        .allow_threads(|| {
            broad_highlight_counts(lum, ok, d, f, r0 * w..r1 * w, bright_share, specular_level)
        })
        .map_err(to_py_err)?;
    Ok((
        to_numpy(py, nb, &[r1 - r0, w])?,
        to_numpy(py, ns, &[r1 - r0, w])?,
    ))
}

/// The weak normal component pooled over agreeing neighbours; see
/// `solargonio.normals.pool_weak_component`. Returns a dict of "normals" (H, W, 3),
/// "weak_sd_deg", "prior_share" (H, W) float32 and "neighbours" (H, W) uint16.
#[pyfunction]
#[pyo3(signature = (normals, weak_axis, weak_sd_deg, strong_sd_deg, active, *, radius=3,
                    strong_sigmas=3.0, strong_slope_deg=1.5, weak_sigmas=2.0, prior_deg=0.5,
                    consistency_sigmas=3.0, min_neighbours=6, max_angle_deg=30.0,
                    quadratic=false))]
#[allow(clippy::too_many_arguments)]
fn pool_weak_component_core<'py>(
    py: Python<'py>,
    normals: PyReadonlyArrayDyn<'py, f32>,
    weak_axis: PyReadonlyArrayDyn<'py, f32>,
    weak_sd_deg: PyReadonlyArrayDyn<'py, f32>,
    strong_sd_deg: PyReadonlyArrayDyn<'py, f32>,
    active: PyReadonlyArrayDyn<'py, bool>,
    radius: usize,
    strong_sigmas: f64,
    strong_slope_deg: f64,
    weak_sigmas: f64,
    prior_deg: f64,
    consistency_sigmas: f64,
    min_neighbours: usize,
    max_angle_deg: f64,
    quadratic: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let shape = normals.shape().to_vec();
    let (h, w) = match shape.as_slice() {
        [h, w, 3] => (*h, *w),
        _ => {
            return Err(PyValueError::new_err(format!(
                "normals: expected shape (H, W, 3), got {shape:?}"
            )))
        }
    };
    check_shape("weak_axis", weak_axis.shape(), &[h, w, 3])?;
    check_shape("weak_sd_deg", weak_sd_deg.shape(), &[h, w])?;
    check_shape("strong_sd_deg", strong_sd_deg.shape(), &[h, w])?;
    check_shape("active", active.shape(), &[h, w])?;
    let input = WeakPoolInput {
        height: h,
        width: w,
        normals: contiguous("normals", &normals)?,
        weak_axis: contiguous("weak_axis", &weak_axis)?,
        weak_sd_deg: contiguous("weak_sd_deg", &weak_sd_deg)?,
        strong_sd_deg: contiguous("strong_sd_deg", &strong_sd_deg)?,
        active: contiguous("active", &active)?,
    };
    let params = WeakPoolParams {
        radius,
        strong_sigmas,
        strong_slope_deg,
        weak_sigmas,
        prior_deg,
        consistency_sigmas,
        min_neighbours,
        max_angle_deg,
        quadratic,
    };
    let out = py
        .allow_threads(|| pool_weak_component(&input, &params))
        .map_err(to_py_err)?;
    let d = PyDict::new(py);
    d.set_item("normals", to_numpy(py, out.normals, &[h, w, 3])?)?;
    d.set_item("weak_sd_deg", to_numpy(py, out.weak_sd_deg, &[h, w])?)?;
    d.set_item("prior_share", to_numpy(py, out.prior_share, &[h, w])?)?;
    d.set_item("neighbours", to_numpy(py, out.neighbours, &[h, w])?)?;
    Ok(d)
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(pool_weak_component_core, m)?)?;
    m.add_function(wrap_pyfunction!(broad_lobe_normals_core, m)?)?;
    m.add_function(wrap_pyfunction!(broad_highlight_counts_core, m)?)?;
    m.add_function(wrap_pyfunction!(thesis_normals_core, m)?)?;
    m.add_function(wrap_pyfunction!(fit_normals_core, m)?)?;
    Ok(())
}
