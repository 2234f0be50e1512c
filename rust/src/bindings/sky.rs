//! Bindings of the `sky` kernels (outdoor sky stage, Sec 6.3 and beyond).

use crate::bindings::common::{
    check_shape, contiguous, optional_shaped, stack_dims, to_numpy, to_py_err,
};
use crate::sky::own_colour::{
    apply_sky_rounds, own_colour_sums, ColourCorrection, ColourParams, ShadowSamples, SkyRounds,
};
use crate::sky::{self, NormalSky, ShadowInputs, SkyBound, SkyField, SkyLuminance};
use numpy::{PyReadonlyArrayDyn, PyReadwriteArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// The arrays of one sky field, borrowed from a dict (see `sky_subtract`).
struct FieldArrays<'py> {
    profile: PyReadonlyArrayDyn<'py, f32>,
    term: PyReadonlyArrayDyn<'py, f32>,
    model: Option<ModelArrays<'py>>,
}

struct ModelArrays<'py> {
    normals: PyReadonlyArrayDyn<'py, f32>,
    albedo: PyReadonlyArrayDyn<'py, f32>,
    scale: Option<PyReadonlyArrayDyn<'py, f32>>,
    coeffs: PyReadonlyArrayDyn<'py, f32>,
    use_model: PyReadonlyArrayDyn<'py, bool>,
    order: usize,
}

fn item<'py, T: FromPyObject<'py>>(d: &Bound<'py, PyDict>, key: &str) -> PyResult<Option<T>> {
    match d.get_item(key)? {
        Some(v) if !v.is_none() => {
            Ok(Some(v.extract().map_err(|e| {
                PyValueError::new_err(format!("sky field {key:?}: {e}"))
            })?))
        }
        _ => Ok(None),
    }
}

fn required<'py, T: FromPyObject<'py>>(d: &Bound<'py, PyDict>, key: &str) -> PyResult<T> {
    item(d, key)?.ok_or_else(|| PyValueError::new_err(format!("sky field: {key:?} missing")))
}

impl<'py> FieldArrays<'py> {
    fn from_dict(d: &Bound<'py, PyDict>, frames: usize, h: usize, w: usize) -> PyResult<Self> {
        let profile: PyReadonlyArrayDyn<f32> = required(d, "profile")?;
        check_shape("profile", profile.shape(), &[frames, 3])?;
        let term: PyReadonlyArrayDyn<f32> = required(d, "term")?;
        check_shape("term", term.shape(), &[h, w, 3])?;
        let model = match item::<PyReadonlyArrayDyn<f32>>(d, "coeffs")? {
            None => None,
            Some(coeffs) => {
                let order: usize = required(d, "order")?;
                let k = sky::sh_len(order).map_err(to_py_err)?;
                check_shape("coeffs", coeffs.shape(), &[frames, k, 3])?;
                let normals: PyReadonlyArrayDyn<f32> = required(d, "normals")?;
                check_shape("normals", normals.shape(), &[h, w, 3])?;
                let albedo: PyReadonlyArrayDyn<f32> = required(d, "albedo")?;
                check_shape("albedo", albedo.shape(), &[h, w, 3])?;
                let scale: Option<PyReadonlyArrayDyn<f32>> = item(d, "scale")?;
                if let Some(s) = &scale {
                    check_shape("scale", s.shape(), &[h, w])?;
                }
                let use_model: PyReadonlyArrayDyn<bool> = required(d, "use_model")?;
                check_shape("use_model", use_model.shape(), &[h, w])?;
                Some(ModelArrays {
                    normals,
                    albedo,
                    scale,
                    coeffs,
                    use_model,
                    order,
                })
            }
        };
        Ok(FieldArrays {
            profile,
            term,
            model,
        })
    }

    fn field(&self, frames: usize, pixels: usize) -> PyResult<SkyField<'_>> {
        let model = match &self.model {
            None => None,
            Some(m) => Some((
                NormalSky {
                    normals: contiguous("normals", &m.normals)?,
                    albedo: contiguous("albedo", &m.albedo)?,
                    scale: match &m.scale {
                        Some(s) => Some(contiguous("scale", s)?),
                        None => None,
                    },
                    coeffs: contiguous("coeffs", &m.coeffs)?,
                    order: m.order,
                },
                contiguous("use_model", &m.use_model)?,
            )),
        };
        Ok(SkyField {
            frames,
            pixels,
            profile: contiguous("profile", &self.profile)?,
            term: contiguous("term", &self.term)?,
            model,
        })
    }
}

/// The frames' and the optional `extra` stack's data as writeable slices, `extra` checked
/// against `extra_shape`.
fn writable_stacks<'a>(
    frames: &'a mut PyReadwriteArrayDyn<'_, f32>,
    extra: &'a mut Option<PyReadwriteArrayDyn<'_, f32>>,
    extra_shape: &[usize],
) -> PyResult<(&'a mut [f32], Option<&'a mut [f32]>)> {
    if let Some(e) = extra.as_ref() {
        check_shape("extra", e.shape(), extra_shape)?;
    }
    let data = frames
        .as_slice_mut()
        .map_err(|_| PyValueError::new_err("frames: array must be C-contiguous and writeable"))?;
    let extra_slice = match extra.as_mut() {
        Some(e) => Some(e.as_slice_mut().map_err(|_| {
            PyValueError::new_err("extra: array must be C-contiguous and writeable")
        })?),
        None => None,
    };
    Ok((data, extra_slice))
}

/// Subtract a sky field from a stack (F, H, W, 3) float32 in place.
///
/// `sky` and `previous` are dicts: profile (F, 3), term (H, W, 3), and for the
/// normal-dependent model coeffs (F, K, 3), order, normals, albedo (H, W, 3), scale (H, W)
/// or None, use_model (H, W) bool. Without `previous` the term is bounded to
/// [0, max(I + 3 sigma, 0)]; with it, as a residual to [-S1 - 3 sigma, max(I, 0) + 3 sigma].
/// `extra` (same shape, another array) has the same term subtracted.
#[pyfunction]
#[pyo3(signature = (frames, sky, *, previous=None, extra=None, noise_sigma=0.0))]
fn sky_subtract<'py>(
    py: Python<'py>,
    mut frames: PyReadwriteArrayDyn<'py, f32>,
    sky: &Bound<'py, PyDict>,
    previous: Option<&Bound<'py, PyDict>>,
    extra: Option<PyReadwriteArrayDyn<'py, f32>>,
    noise_sigma: f32,
) -> PyResult<()> {
    let (nf, h, w) = stack_dims(frames.shape())?;
    let arrays = FieldArrays::from_dict(sky, nf, h, w)?;
    let field = arrays.field(nf, h * w)?;
    let prev_arrays = match previous {
        Some(d) => Some(FieldArrays::from_dict(d, nf, h, w)?),
        None => None,
    };
    let prev_field = match &prev_arrays {
        Some(a) => Some(a.field(nf, h * w)?),
        None => None,
    };
    let mut extra = extra;
    let (data, extra_slice) = writable_stacks(&mut frames, &mut extra, &[nf, h, w, 3])?;
    let bound = match &prev_field {
        Some(p) => SkyBound::Residual(p),
        None => SkyBound::Light,
    };
    py.allow_threads(|| sky::subtract_sky(data, extra_slice, &field, bound, noise_sigma))
        .map_err(to_py_err)
}

/// Per-pixel multiplier (H, W) float64 of the normal-dependent sky model from each pixel's
/// own shadow samples `obs` (F, H, W); NaN where fewer than `min_frames`.
#[pyfunction]
#[pyo3(signature = (frames, obs, normals, albedo, coeffs, order, min_frames))]
#[allow(clippy::too_many_arguments)]
fn sky_own_scale<'py>(
    py: Python<'py>,
    frames: PyReadonlyArrayDyn<'py, f32>,
    obs: PyReadonlyArrayDyn<'py, bool>,
    normals: PyReadonlyArrayDyn<'py, f32>,
    albedo: PyReadonlyArrayDyn<'py, f32>,
    coeffs: PyReadonlyArrayDyn<'py, f32>,
    order: usize,
    min_frames: usize,
) -> PyResult<Bound<'py, numpy::PyArrayDyn<f64>>> {
    let (nf, h, w) = stack_dims(frames.shape())?;
    check_shape("obs", obs.shape(), &[nf, h, w])?;
    check_shape("normals", normals.shape(), &[h, w, 3])?;
    check_shape("albedo", albedo.shape(), &[h, w, 3])?;
    let k = sky::sh_len(order).map_err(to_py_err)?;
    check_shape("coeffs", coeffs.shape(), &[nf, k, 3])?;
    let model = NormalSky {
        normals: contiguous("normals", &normals)?,
        albedo: contiguous("albedo", &albedo)?,
        scale: None,
        coeffs: contiguous("coeffs", &coeffs)?,
        order,
    };
    let fr = contiguous("frames", &frames)?;
    let ob = contiguous("obs", &obs)?;
    let out = py
        .allow_threads(|| sky::own_scale(fr, ob, nf, h * w, &model, min_frames))
        .map_err(to_py_err)?;
    to_numpy(py, out, &[h, w])
}

/// Attached and cast shadow frames (F, H, W) bool of each pixel (see `solargonio.sky
/// .shadow_frames`). The sky still in `frames` is `sky_luminance` (F, H, W) or the low-rank
/// `sky_u (F, J) x sky_v (H, W, J)`, or none.
#[pyfunction]
#[pyo3(signature = (
    normals, sun, consider, margin_sin, irradiance, *, frames=None, albedo=None,
    sky_luminance=None, sky_u=None, sky_v=None, saturated=None, noise=0.0, max_over_sky=3.0,
    cast_ratio=0.3, min_lit_cos=0.2
))]
#[allow(clippy::too_many_arguments)]
fn sky_shadow_frames<'py>(
    py: Python<'py>,
    normals: PyReadonlyArrayDyn<'py, f32>,
    sun: PyReadonlyArrayDyn<'py, f32>,
    consider: PyReadonlyArrayDyn<'py, bool>,
    margin_sin: PyReadonlyArrayDyn<'py, f32>,
    irradiance: PyReadonlyArrayDyn<'py, f32>,
    frames: Option<PyReadonlyArrayDyn<'py, f32>>,
    albedo: Option<PyReadonlyArrayDyn<'py, f32>>,
    sky_luminance: Option<PyReadonlyArrayDyn<'py, f32>>,
    sky_u: Option<PyReadonlyArrayDyn<'py, f32>>,
    sky_v: Option<PyReadonlyArrayDyn<'py, f32>>,
    saturated: Option<PyReadonlyArrayDyn<'py, bool>>,
    noise: f32,
    max_over_sky: f32,
    cast_ratio: f32,
    min_lit_cos: f32,
) -> PyResult<Bound<'py, numpy::PyArrayDyn<bool>>> {
    let nshape = normals.shape();
    if nshape.len() != 3 || nshape[2] != 3 {
        return Err(PyValueError::new_err(format!(
            "normals: expected shape (H, W, 3), got {nshape:?}"
        )));
    }
    let (h, w) = (nshape[0], nshape[1]);
    let nf = sun.shape()[0];
    check_shape("sun", sun.shape(), &[nf, 3])?;
    check_shape("consider", consider.shape(), &[h, w])?;
    check_shape("margin_sin", margin_sin.shape(), &[h, w])?;
    check_shape("irradiance", irradiance.shape(), &[nf])?;
    let frames_slice = match &frames {
        Some(f) => {
            check_shape("frames", f.shape(), &[nf, h, w, 3])?;
            Some(contiguous("frames", f)?)
        }
        None => None,
    };
    let albedo_slice = match &albedo {
        Some(a) => {
            check_shape("albedo", a.shape(), &[h, w])?;
            Some(contiguous("albedo", a)?)
        }
        None => None,
    };
    let saturated_slice = match &saturated {
        Some(s) => {
            check_shape("saturated", s.shape(), &[nf, h, w])?;
            Some(contiguous("saturated", s)?)
        }
        None => None,
    };
    let sky = match (&sky_luminance, &sky_u, &sky_v) {
        (Some(d), None, None) => {
            check_shape("sky_luminance", d.shape(), &[nf, h, w])?;
            SkyLuminance::Dense(contiguous("sky_luminance", d)?)
        }
        (None, Some(u), Some(v)) => {
            let rank = u.shape().get(1).copied().unwrap_or(0);
            check_shape("sky_u", u.shape(), &[nf, rank])?;
            check_shape("sky_v", v.shape(), &[h, w, rank])?;
            SkyLuminance::Factors {
                u: contiguous("sky_u", u)?,
                v: contiguous("sky_v", v)?,
                rank,
            }
        }
        (None, None, None) => SkyLuminance::None,
        _ => {
            return Err(PyValueError::new_err(
                "sky: give sky_luminance, or both sky_u and sky_v, or neither",
            ))
        }
    };
    let inp = ShadowInputs {
        frames_n: nf,
        pixels: h * w,
        normals: contiguous("normals", &normals)?,
        sun: contiguous("sun", &sun)?,
        consider: contiguous("consider", &consider)?,
        margin_sin: contiguous("margin_sin", &margin_sin)?,
        frames: frames_slice,
        albedo: albedo_slice,
        irradiance: contiguous("irradiance", &irradiance)?,
        sky,
        saturated: saturated_slice,
        noise,
        max_over_sky,
        cast_ratio,
        min_lit_cos,
    };
    let out = py
        .allow_threads(|| sky::shadow_frames(&inp))
        .map_err(to_py_err)?;
    to_numpy(py, out, &[nf, h, w])
}

/// Per-pixel luminance peak (H, W), mean (H, W) and quantiles (H, W, Q) over time of a
/// stack (F, H, W, 3) float32 (numpy's linear quantile interpolation).
#[pyfunction]
fn sky_time_stats<'py>(
    py: Python<'py>,
    frames: PyReadonlyArrayDyn<'py, f32>,
    quantiles: Vec<f64>,
) -> PyResult<Bound<'py, PyDict>> {
    let (nf, h, w) = stack_dims(frames.shape())?;
    let fr = contiguous("frames", &frames)?;
    let (peak, mean, q) = py
        .allow_threads(|| sky::luminance_time_stats(fr, nf, h * w, &quantiles))
        .map_err(to_py_err)?;
    let out = PyDict::new(py);
    out.set_item("peak", to_numpy(py, peak, &[h, w])?)?;
    out.set_item("mean", to_numpy(py, mean, &[h, w])?)?;
    out.set_item("quantiles", to_numpy(py, q, &[h, w, quantiles.len()])?)?;
    Ok(out)
}

/// Median absolute deviation (float32, numpy's median) of the horizontal neighbour
/// differences of (K, H, W) float32 luminance images where the (H, W) mask holds at both
/// pixels, the finite ones; None when there is none.
#[pyfunction]
fn sky_horizontal_mad(
    py: Python<'_>,
    luminance: PyReadonlyArrayDyn<'_, f32>,
    mask: PyReadonlyArrayDyn<'_, bool>,
) -> PyResult<Option<f32>> {
    let shape = luminance.shape().to_vec();
    if shape.len() != 3 {
        return Err(PyValueError::new_err(format!(
            "luminance: expected (K, H, W), got shape {shape:?}"
        )));
    }
    check_shape("mask", mask.shape(), &shape[1..])?;
    let (lu, ma) = (
        contiguous("luminance", &luminance)?,
        contiguous("mask", &mask)?,
    );
    py.allow_threads(|| sky::horizontal_difference_mad(lu, shape[0], shape[1], shape[2], ma))
        .map_err(to_py_err)
}

/// Per-pixel colour sums over the valid samples of a stack: lit_sum (H, W, 3) over the
/// frames with `n . s > min_cos`, all_sum (H, W, 3) and lit_count (H, W) int32.
#[pyfunction]
#[pyo3(signature = (frames, valid, normals, sun, min_cos=0.3))]
fn sky_lit_colour_sums<'py>(
    py: Python<'py>,
    frames: PyReadonlyArrayDyn<'py, f32>,
    valid: PyReadonlyArrayDyn<'py, bool>,
    normals: PyReadonlyArrayDyn<'py, f32>,
    sun: PyReadonlyArrayDyn<'py, f32>,
    min_cos: f32,
) -> PyResult<Bound<'py, PyDict>> {
    let (nf, h, w) = stack_dims(frames.shape())?;
    check_shape("valid", valid.shape(), &[nf, h, w])?;
    check_shape("normals", normals.shape(), &[h, w, 3])?;
    check_shape("sun", sun.shape(), &[nf, 3])?;
    let (fr, va, no, su) = (
        contiguous("frames", &frames)?,
        contiguous("valid", &valid)?,
        contiguous("normals", &normals)?,
        contiguous("sun", &sun)?,
    );
    let (lit, all, count) = py
        .allow_threads(|| sky::lit_colour_sums(fr, va, no, su, nf, h * w, min_cos))
        .map_err(to_py_err)?;
    let out = PyDict::new(py);
    out.set_item("lit_sum", to_numpy(py, lit, &[h, w, 3])?)?;
    out.set_item("all_sum", to_numpy(py, all, &[h, w, 3])?)?;
    out.set_item("lit_count", to_numpy(py, count, &[h, w])?)?;
    Ok(out)
}

/// The normal-dependent sky model's coefficients (F, K, 3) float64 and robust residual RMS
/// from shadow samples (see `solargonio.sky.fit_normal_sky_model`): `colour`, `albedo` (times
/// the scale) and `normals` (N, 3) float64, `frame` (N,) int64 non-decreasing, `profile`
/// (F, 3) float64.
#[pyfunction]
#[pyo3(signature = (colour, albedo, normals, frame, profile, order, ridge))]
#[allow(clippy::too_many_arguments)]
fn sky_fit_normal_model<'py>(
    py: Python<'py>,
    colour: PyReadonlyArrayDyn<'py, f64>,
    albedo: PyReadonlyArrayDyn<'py, f64>,
    normals: PyReadonlyArrayDyn<'py, f64>,
    frame: PyReadonlyArrayDyn<'py, i64>,
    profile: PyReadonlyArrayDyn<'py, f64>,
    order: usize,
    ridge: f64,
) -> PyResult<(Bound<'py, numpy::PyArrayDyn<f64>>, f64)> {
    let n = frame.shape().first().copied().unwrap_or(0);
    check_shape("frame", frame.shape(), &[n])?;
    check_shape("colour", colour.shape(), &[n, 3])?;
    check_shape("albedo", albedo.shape(), &[n, 3])?;
    check_shape("normals", normals.shape(), &[n, 3])?;
    let nf = profile.shape().first().copied().unwrap_or(0);
    check_shape("profile", profile.shape(), &[nf, 3])?;
    let k = sky::sh_len(order).map_err(to_py_err)?;
    let fr: Vec<usize> = contiguous("frame", &frame)?
        .iter()
        .map(|&f| usize::try_from(f))
        .collect::<Result<_, _>>()
        .map_err(|_| PyValueError::new_err("frame: expected non-negative frame indices"))?;
    let samples = sky::SkySamples {
        colour: contiguous("colour", &colour)?,
        albedo: contiguous("albedo", &albedo)?,
        normals: contiguous("normals", &normals)?,
        frame: &fr,
    };
    let prof = contiguous("profile", &profile)?;
    let out = py
        .allow_threads(|| sky::fit_normal_sky(&samples, prof, nf, order, ridge))
        .map_err(to_py_err)?;
    Ok((to_numpy(py, out.coeffs, &[nf, k, 3])?, out.residual_rms))
}

/// The sky refinement's per-pixel sky colour sums (see `solargonio.outdoor._refine_sky_colour`):
/// over each pixel's own shadow samples (`shadow` & `mask` & ~`saturated`), the frames after
/// both rounds against the total term `first + second`. With `residual_sigma` the residual
/// round (`second` bounded by `first`) is applied on the fly. Returns the scale (H, W, 3)
/// float64 (NaN where fewer than `min_frames`), the pixel count and the held-out sums e0, e1.
#[pyfunction]
#[pyo3(signature = (
    frames, shadow, mask, first, second, *, saturated=None, residual_sigma=None, min_frames=3,
    bounds=(-0.5, 1.0)
))]
#[allow(clippy::too_many_arguments)]
fn sky_own_colour_sums<'py>(
    py: Python<'py>,
    frames: PyReadonlyArrayDyn<'py, f32>,
    shadow: PyReadonlyArrayDyn<'py, bool>,
    mask: PyReadonlyArrayDyn<'py, bool>,
    first: &Bound<'py, PyDict>,
    second: &Bound<'py, PyDict>,
    saturated: Option<PyReadonlyArrayDyn<'py, bool>>,
    residual_sigma: Option<f32>,
    min_frames: usize,
    bounds: (f64, f64),
) -> PyResult<(Bound<'py, numpy::PyArrayDyn<f64>>, usize, f64, f64)> {
    let (nf, h, w) = stack_dims(frames.shape())?;
    check_shape("shadow", shadow.shape(), &[nf, h, w])?;
    check_shape("mask", mask.shape(), &[h, w])?;
    let sat = optional_shaped("saturated", &saturated, &[nf, h, w])?;
    let (a1, a2) = (
        FieldArrays::from_dict(first, nf, h, w)?,
        FieldArrays::from_dict(second, nf, h, w)?,
    );
    let (f1, f2) = (a1.field(nf, h * w)?, a2.field(nf, h * w)?);
    let samples = ShadowSamples {
        shadow: contiguous("shadow", &shadow)?,
        saturated: sat,
        mask: contiguous("mask", &mask)?,
    };
    let rounds = SkyRounds {
        first: &f1,
        second: &f2,
        residual_sigma,
    };
    let params = ColourParams { min_frames, bounds };
    let fr = contiguous("frames", &frames)?;
    let out = py
        .allow_threads(|| own_colour_sums(fr, &samples, &rounds, &params))
        .map_err(to_py_err)?;
    Ok((
        to_numpy(py, out.scale, &[h, w, 3])?,
        out.pixels,
        out.e0,
        out.e1,
    ))
}

/// Apply the sky refinement's rounds to rows `rows` (default all) of `frames` (F, H, W, 3)
/// float32 in place: the residual round (`second` bounded by `first`, with `residual_sigma`)
/// and the colour correction `scale * (first + second)` (H, W, 3) float32 at the pixels
/// `apply` (H, W), floored at `floor`; `extra` (F, rows, W, 3) gets the same subtracted.
/// Returns (rows, W, 3) float64: the correction summed over the frames.
#[pyfunction]
#[pyo3(signature = (
    frames, first, second, *, rows=None, extra=None, residual_sigma=None, scale=None,
    apply=None, floor=0.0
))]
#[allow(clippy::too_many_arguments)]
fn sky_apply_rounds<'py>(
    py: Python<'py>,
    mut frames: PyReadwriteArrayDyn<'py, f32>,
    first: &Bound<'py, PyDict>,
    second: &Bound<'py, PyDict>,
    rows: Option<(usize, usize)>,
    extra: Option<PyReadwriteArrayDyn<'py, f32>>,
    residual_sigma: Option<f32>,
    scale: Option<PyReadonlyArrayDyn<'py, f32>>,
    apply: Option<PyReadonlyArrayDyn<'py, bool>>,
    floor: f32,
) -> PyResult<Bound<'py, numpy::PyArrayDyn<f64>>> {
    let (nf, h, w) = stack_dims(frames.shape())?;
    let (r0, r1) = rows.unwrap_or((0, h));
    if r0 > r1 || r1 > h {
        return Err(PyValueError::new_err(format!(
            "rows: expected 0 <= r0 <= r1 <= {h}, got ({r0}, {r1})"
        )));
    }
    let (a1, a2) = (
        FieldArrays::from_dict(first, nf, h, w)?,
        FieldArrays::from_dict(second, nf, h, w)?,
    );
    let (f1, f2) = (a1.field(nf, h * w)?, a2.field(nf, h * w)?);
    let rounds = SkyRounds {
        first: &f1,
        second: &f2,
        residual_sigma,
    };
    let sc = optional_shaped("scale", &scale, &[h, w, 3])?;
    let ap = optional_shaped("apply", &apply, &[h, w])?;
    let colour = match (sc, ap) {
        (Some(scale), Some(apply)) => Some(ColourCorrection {
            scale,
            apply,
            floor,
        }),
        (None, None) => None,
        _ => {
            return Err(PyValueError::new_err(
                "give both scale and apply, or neither",
            ))
        }
    };
    let mut extra = extra;
    let (data, extra_slice) = writable_stacks(&mut frames, &mut extra, &[nf, r1 - r0, w, 3])?;
    let out = py
        .allow_threads(|| {
            apply_sky_rounds(data, extra_slice, r0 * w..r1 * w, &rounds, colour.as_ref())
        })
        .map_err(to_py_err)?;
    to_numpy(py, out, &[r1 - r0, w, 3])
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(sky_subtract, m)?)?;
    m.add_function(wrap_pyfunction!(sky_own_scale, m)?)?;
    m.add_function(wrap_pyfunction!(sky_fit_normal_model, m)?)?;
    m.add_function(wrap_pyfunction!(sky_shadow_frames, m)?)?;
    m.add_function(wrap_pyfunction!(sky_time_stats, m)?)?;
    m.add_function(wrap_pyfunction!(sky_horizontal_mad, m)?)?;
    m.add_function(wrap_pyfunction!(sky_lit_colour_sums, m)?)?;
    m.add_function(wrap_pyfunction!(sky_own_colour_sums, m)?)?;
    m.add_function(wrap_pyfunction!(sky_apply_rounds, m)?)?;
    Ok(())
}
