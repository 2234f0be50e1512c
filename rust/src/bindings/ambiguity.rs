//! Bindings of the `ambiguity` kernels (EQ51-53).

use crate::ambiguity::{resolve, AmbiguityParams};
use crate::bindings::common::{contiguous, to_numpy, to_py_err};
use numpy::{PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// Integrability-based choice between two candidate normal sets; see
/// `solargonio.ambiguity.resolve_ambiguity`.
#[pyfunction]
#[pyo3(signature = (n1, n2, mask=None, ambiguous=None, normals=None, evidence=None,
                    tau_deg=10.0, min_region=20, margin_tol=0.1, max_slope_deg=80.0, refine=true,
                    tile=16, icm_sweeps=10, band_fraction=0.1, strong_margin=0.5,
                    evidence_min=9.0, min_significance=3.0))]
#[allow(clippy::too_many_arguments)]
fn resolve_ambiguity_core<'py>(
    py: Python<'py>,
    n1: PyReadonlyArrayDyn<'py, f32>,
    n2: PyReadonlyArrayDyn<'py, f32>,
    mask: Option<PyReadonlyArrayDyn<'py, bool>>,
    ambiguous: Option<PyReadonlyArrayDyn<'py, bool>>,
    normals: Option<PyReadonlyArrayDyn<'py, f32>>,
    evidence: Option<PyReadonlyArrayDyn<'py, f32>>,
    tau_deg: f64,
    min_region: usize,
    margin_tol: f64,
    max_slope_deg: f64,
    refine: bool,
    tile: usize,
    icm_sweeps: usize,
    band_fraction: f64,
    strong_margin: f64,
    evidence_min: f64,
    min_significance: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let shape = n1.shape().to_vec();
    if shape.len() != 3 || shape[2] != 3 {
        return Err(PyValueError::new_err(format!(
            "n1: expected shape (H, W, 3), got {shape:?}"
        )));
    }
    let (h, w) = (shape[0], shape[1]);
    if n2.shape() != shape.as_slice() {
        return Err(PyValueError::new_err(format!(
            "n2: expected shape {shape:?} (as n1), got {:?}",
            n2.shape()
        )));
    }
    let check2 = |name: &str, s: &[usize]| -> PyResult<()> {
        if s != [h, w] {
            return Err(PyValueError::new_err(format!(
                "{name}: expected shape {:?}, got {s:?}",
                [h, w]
            )));
        }
        Ok(())
    };
    let a = contiguous("n1", &n1)?;
    let b = contiguous("n2", &n2)?;
    let m = match &mask {
        Some(x) => {
            check2("mask", x.shape())?;
            Some(contiguous("mask", x)?)
        }
        None => None,
    };
    let amb = match &ambiguous {
        Some(x) => {
            check2("ambiguous", x.shape())?;
            Some(contiguous("ambiguous", x)?)
        }
        None => None,
    };
    let fixed = match &normals {
        Some(x) => {
            if x.shape() != shape.as_slice() {
                return Err(PyValueError::new_err(format!(
                    "normals: expected shape {shape:?}, got {:?}",
                    x.shape()
                )));
            }
            Some(contiguous("normals", x)?)
        }
        None => None,
    };
    let ev = match &evidence {
        Some(x) => {
            check2("evidence", x.shape())?;
            Some(contiguous("evidence", x)?)
        }
        None => None,
    };
    let params = AmbiguityParams {
        tau: tau_deg.to_radians(),
        min_region,
        margin_tol,
        max_slope: max_slope_deg.clamp(1.0, 89.9).to_radians().tan(),
        refine,
        tile,
        icm_sweeps,
        band_fraction,
        strong_margin,
        evidence_min,
        min_significance,
    };
    let out = py
        .allow_threads(|| resolve(a, b, w, h, m, amb, fixed, ev, &params))
        .map_err(to_py_err)?;
    let d = PyDict::new(py);
    d.set_item("normals", to_numpy(py, out.normals, &[h, w, 3])?)?;
    d.set_item("choice", to_numpy(py, out.choice, &[h, w])?)?;
    d.set_item("regions", to_numpy(py, out.regions, &[h, w])?)?;
    d.set_item("flags", to_numpy(py, out.flags, &[h, w])?)?;
    let n = out.stats.len();
    let col = |f: &dyn Fn(&crate::ambiguity::RegionStat) -> f64| -> Vec<f64> {
        out.stats.iter().map(f).collect()
    };
    d.set_item(
        "region_pixels",
        to_numpy(py, col(&|s| s.pixels as f64), &[n])?,
    )?;
    d.set_item(
        "region_cells",
        to_numpy(py, col(&|s| s.cells as f64), &[n])?,
    )?;
    d.set_item("region_e1", to_numpy(py, col(&|s| s.e1), &[n])?)?;
    d.set_item("region_e2", to_numpy(py, col(&|s| s.e2), &[n])?)?;
    d.set_item(
        "region_choice",
        to_numpy(py, col(&|s| s.choice as f64), &[n])?,
    )?;
    d.set_item("region_margin", to_numpy(py, col(&|s| s.margin), &[n])?)?;
    d.set_item(
        "region_undecided",
        to_numpy(py, col(&|s| s.undecided as u8 as f64), &[n])?,
    )?;
    d.set_item(
        "region_small",
        to_numpy(py, col(&|s| s.small as u8 as f64), &[n])?,
    )?;
    d.set_item(
        "region_significance",
        to_numpy(py, col(&|s| s.significance), &[n])?,
    )?;
    d.set_item("region_evidence", to_numpy(py, col(&|s| s.evidence), &[n])?)?;
    d.set_item(
        "region_by_evidence",
        to_numpy(py, col(&|s| s.by_evidence as u8 as f64), &[n])?,
    )?;
    d.set_item("tau_used_deg", out.tau_used.to_degrees())?;
    d.set_item("refined_pixels", out.refined_pixels)?;
    d.set_item("flipped_tiles", out.flipped_tiles)?;
    Ok(d)
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(resolve_ambiguity_core, m)?)?;
    Ok(())
}
