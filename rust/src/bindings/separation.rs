//! Bindings of the `separation` kernels (Sec 3.2-3.4).

use crate::bindings::common::{
    check_shape, contiguous, optional_shaped, stack_dims, to_numpy, to_py_err,
};
use crate::separation::{
    self, Output, PerFrameModel, SeparationInputs, SeparationParams, StackView,
};
use numpy::{
    PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyReadwriteArrayDyn, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// A caller's output buffer, borrowed writable after checking its shape and
/// layout (a ValueError names the argument).
fn output_buffer<'py>(
    name: &str,
    arr: &Option<Bound<'py, PyArrayDyn<f32>>>,
    want: bool,
    shape: &[usize],
) -> PyResult<Option<PyReadwriteArrayDyn<'py, f32>>> {
    let Some(a) = arr else { return Ok(None) };
    if !want {
        return Err(PyValueError::new_err(format!(
            "{name}: given, but that component is not requested"
        )));
    }
    check_shape(name, a.shape(), shape)?;
    if !a.is_c_contiguous() {
        return Err(PyValueError::new_err(format!(
            "{name}: array must be C-contiguous"
        )));
    }
    a.try_readwrite().map(Some).map_err(|e| {
        PyValueError::new_err(format!(
            "{name}: array is not writable or overlaps another argument ({e})"
        ))
    })
}

/// The kernel's destination for one component.
fn output_target<'a>(buf: &'a mut Option<PyReadwriteArrayDyn<'_, f32>>, want: bool) -> Output<'a> {
    match buf {
        Some(b) => Output::Into(b.as_slice_mut().expect("checked C-contiguous")),
        None if want => Output::Allocate,
        None => Output::Skip,
    }
}

/// Per-pixel goniochromatic separation of a stack (F, H, W, 3).
///
/// Returns a dict with diffuse and specular (F, H, W, 3) or None, kd (H, W, 3),
/// confidence, angle_rad, residual (H, W) float32, flags (H, W) uint8 and
/// valid_count (H, W) uint32. `diffuse_out` / `specular_out`: float32
/// (F, H, W, 3) C-contiguous arrays to write into (returned as the results).
/// `per_frame_kd` ("tinted" or "fixed"): the model of an (F, 3) illuminant
/// (`separation::PerFrameModel`).
#[pyfunction]
#[pyo3(signature = (
    stack, illuminant, mask=None, saturated=None, *, noise_floor=0.0, min_angle_deg=3.0,
    min_valid=3, max_residual=0.02, seed_fraction=0.2, window_sigmas=2.0,
    saturation_level=f32::INFINITY, want_diffuse=true, want_specular=true,
    diffuse_out=None, specular_out=None, per_frame_kd="tinted"
))]
#[allow(clippy::too_many_arguments)]
fn separate_stack<'py>(
    py: Python<'py>,
    stack: PyReadonlyArrayDyn<'py, f32>,
    illuminant: PyReadonlyArrayDyn<'py, f32>,
    mask: Option<PyReadonlyArrayDyn<'py, bool>>,
    saturated: Option<PyReadonlyArrayDyn<'py, bool>>,
    noise_floor: f32,
    min_angle_deg: f32,
    min_valid: usize,
    max_residual: f32,
    seed_fraction: f32,
    window_sigmas: f32,
    saturation_level: f32,
    want_diffuse: bool,
    want_specular: bool,
    diffuse_out: Option<Bound<'py, PyArrayDyn<f32>>>,
    specular_out: Option<Bound<'py, PyArrayDyn<f32>>>,
    per_frame_kd: &str,
) -> PyResult<Bound<'py, PyDict>> {
    let per_frame = match per_frame_kd {
        "tinted" => PerFrameModel::Tinted,
        "fixed" => PerFrameModel::FixedBody,
        other => {
            return Err(PyValueError::new_err(format!(
                "per_frame_kd: expected \"tinted\" or \"fixed\", got {other:?}"
            )))
        }
    };
    let (frames, height, width) = stack_dims(stack.shape())?;
    let data = contiguous("stack", &stack)?;
    let ks = contiguous("illuminant", &illuminant)?;
    let ishape = illuminant.shape();
    if !(ishape == [3] || ishape == [frames, 3]) {
        return Err(PyValueError::new_err(format!(
            "illuminant: expected shape (3,) or ({frames}, 3), got {ishape:?}"
        )));
    }
    let mask_slice = optional_shaped("mask", &mask, &[height, width])?;
    let sat_slice = optional_shaped("saturated", &saturated, &[frames, height, width])?;
    let params = SeparationParams {
        noise_floor,
        min_angle_rad: min_angle_deg.to_radians(),
        min_valid,
        max_residual,
        seed_fraction,
        window_sigmas,
        saturation_level,
        per_frame,
    };
    let inputs = SeparationInputs {
        stack: StackView {
            data,
            frames,
            height,
            width,
        },
        illuminant: ks,
        mask: mask_slice,
        saturated: sat_slice,
    };
    let stack_shape = [frames, height, width, 3];
    let mut d_buf = output_buffer("diffuse_out", &diffuse_out, want_diffuse, &stack_shape)?;
    let mut s_buf = output_buffer("specular_out", &specular_out, want_specular, &stack_shape)?;
    let d_target = output_target(&mut d_buf, want_diffuse);
    let s_target = output_target(&mut s_buf, want_specular);
    let result = py
        .allow_threads(|| separation::separate_to(&inputs, &params, d_target, s_target))
        .map_err(to_py_err)?;
    drop((d_buf, s_buf));

    let out = PyDict::new(py);
    match (result.diffuse, diffuse_out) {
        (Some(d), _) => out.set_item("diffuse", to_numpy(py, d, &stack_shape)?)?,
        (None, Some(given)) => out.set_item("diffuse", given)?,
        (None, None) => out.set_item("diffuse", py.None())?,
    }
    match (result.specular, specular_out) {
        (Some(s), _) => out.set_item("specular", to_numpy(py, s, &stack_shape)?)?,
        (None, Some(given)) => out.set_item("specular", given)?,
        (None, None) => out.set_item("specular", py.None())?,
    }
    out.set_item("kd", to_numpy(py, result.kd, &[height, width, 3])?)?;
    out.set_item(
        "confidence",
        to_numpy(py, result.confidence, &[height, width])?,
    )?;
    out.set_item("angle_rad", to_numpy(py, result.angle, &[height, width])?)?;
    out.set_item("residual", to_numpy(py, result.residual, &[height, width])?)?;
    out.set_item("flags", to_numpy(py, result.flags, &[height, width])?)?;
    out.set_item(
        "valid_count",
        to_numpy(py, result.valid_count, &[height, width])?,
    )?;
    Ok(out)
}

/// Flag bits of `separate_stack` as a dict name -> bit.
#[pyfunction]
fn separation_flag_bits<'py>(py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
    use separation::flags;
    let d = PyDict::new(py);
    d.set_item("MASKED", flags::MASKED)?;
    d.set_item("FEW_SAMPLES", flags::FEW_SAMPLES)?;
    d.set_item("DARK", flags::DARK)?;
    d.set_item("SATURATED", flags::SATURATED)?;
    d.set_item("UNSEPARATED", flags::UNSEPARATED)?;
    d.set_item("HIGH_RESIDUAL", flags::HIGH_RESIDUAL)?;
    Ok(d)
}

/// Two float32 arrays returned to Python.
type FloatPair<'py> = (Bound<'py, PyArrayDyn<f32>>, Bound<'py, PyArrayDyn<f32>>);

/// One frame's specular component and per-pixel specular energy for the writer of
/// specular/NNNN.exr (`separation::specular_frame`): `no_sky` and `diffuse` (H, W, 3)
/// float32, `mask` (H, W) bool. Returns (spec (H, W, 3), energy (H, W)).
#[pyfunction]
#[pyo3(signature = (no_sky, diffuse, mask, separated))]
fn specular_frame<'py>(
    py: Python<'py>,
    no_sky: PyReadonlyArrayDyn<'py, f32>,
    diffuse: PyReadonlyArrayDyn<'py, f32>,
    mask: PyReadonlyArrayDyn<'py, bool>,
    separated: bool,
) -> PyResult<FloatPair<'py>> {
    let (h, w) = match mask.shape() {
        [h, w] => (*h, *w),
        other => {
            return Err(PyValueError::new_err(format!(
                "mask: expected an (H, W) array, got {} dimensions",
                other.len()
            )))
        }
    };
    check_shape("no_sky", no_sky.shape(), &[h, w, 3])?;
    check_shape("diffuse", diffuse.shape(), &[h, w, 3])?;
    let ns = contiguous("no_sky", &no_sky)?;
    let df = contiguous("diffuse", &diffuse)?;
    let mk = contiguous("mask", &mask)?;
    let (spec, energy) = py
        .allow_threads(|| separation::specular_frame(ns, df, mk, separated))
        .map_err(to_py_err)?;
    Ok((
        to_numpy(py, spec, &[h, w, 3])?,
        to_numpy(py, energy, &[h, w])?,
    ))
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(separate_stack, m)?)?;
    m.add_function(wrap_pyfunction!(separation_flag_bits, m)?)?;
    m.add_function(wrap_pyfunction!(specular_frame, m)?)?;
    Ok(())
}
