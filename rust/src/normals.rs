//! Outdoor surface normals from the sun's path (thesis Sec 6.5, and beyond it).
//!
//! Two estimators of per-pixel normals from a diffuse image sequence lit by the
//! moving sun (after sky subtraction and highlight removal, EQ48-EQ49):
//!
//! * [`thesis_normals`]: the thesis's method (Sec 6.5, EQ50). Per pixel a
//!   quadratic is fitted to the intensity over the sun's path near its temporal
//!   peak, giving the peak sun direction `s*` and intensity `I*`. At the peak
//!   the derivative of `n . s(t)` along the path vanishes, so `n` lies on the
//!   great circle through `s*` perpendicular to the path's tangent, at
//!   `phi = acos(I* / K_D^sun)` from `s*`: two candidates mirrored about the
//!   path. `K_D^sun` (one albedo for the whole object, the thesis's
//!   assumption) comes from the brightest peaks.
//! * [`fit_normals`]: robust per-pixel least squares with the exact sun
//!   direction of every frame, `I_f = a E_f g(n; s_f)`, attached shadows by
//!   the model's `max(0, n . s_f)`, cast-shadow and outlier frames rejected
//!   iteratively (cast runs grown in time over dark and penumbra neighbours,
//!   `grow_cast_runs`), per-pixel albedo and angular uncertainty from the
//!   covariance, and the per-frame sun irradiance `E_f` estimated jointly over
//!   pixels by alternation. A likelihood-ratio test against the mirror image
//!   about the path plane says whether a pixel's normal is unique or two-fold.
//!
//! Why no free per-pixel offset: over one day every sun direction satisfies
//! `p . s_f = sin(delta)` (p the celestial pole), so `a E_f n . s_f =
//! a E_f (n_perp . s_f) + a (n . p) sin(delta) E_f`: an offset `c E_f` (or a
//! constant `c` when `E_f` is flat) is exactly the normal's component along
//! the pole. An ambient term must therefore come from the caller (measured
//! sky radiance, or a sky model whose weight depends on the normal).
//!
//! Frames: every vector is in the OpenCV camera frame (x right, y down, z
//! forward); sun vectors point from the surface toward the sun; unit normals
//! point out of the surface (facing the camera: `n . ray < 0`).

// Index loops read better than iterator chains in 3x3 linear algebra, and the
// negated comparisons are deliberate: `!(x > 0.0)` is also true for NaN.
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

use crate::error::{KernelError, KernelResult};
use rayon::prelude::*;

pub mod broad_lobe;
mod fit_lanes;
pub mod weak_pool;

/// A 3-vector of doubles.
pub type V3 = [f64; 3];
/// A symmetric 3x3 matrix stored row-major.
pub type M3 = [[f64; 3]; 3];

// ---------------------------------------------------------------------------
// Small linear algebra
// ---------------------------------------------------------------------------

#[inline]
pub(crate) fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
pub(crate) fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
#[inline]
pub(crate) fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}
#[inline]
pub(crate) fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
#[inline]
pub(crate) fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
#[inline]
pub(crate) fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
pub(crate) fn normalize(a: V3) -> Option<V3> {
    let n = norm(a);
    if n > 1e-300 && n.is_finite() {
        Some(scale(a, 1.0 / n))
    } else {
        None
    }
}
/// Angle between two unit vectors [rad], robust near 0 and pi.
pub(crate) fn angle_between(a: V3, b: V3) -> f64 {
    norm(cross(a, b)).atan2(dot(a, b))
}

fn det3(a: &M3) -> f64 {
    a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
        - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
}

/// Inverse of a 3x3 matrix, `None` when (numerically) singular.
pub(crate) fn inv3(a: &M3) -> Option<M3> {
    let d = det3(a);
    let scale_ = a.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    if !d.is_finite() || scale_ == 0.0 || d.abs() <= 1e-14 * scale_.powi(3) {
        return None;
    }
    let mut r = [[0.0; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            let (i1, i2) = ((j + 1) % 3, (j + 2) % 3);
            let (j1, j2) = ((i + 1) % 3, (i + 2) % 3);
            *v = (a[i1][j1] * a[i2][j2] - a[i1][j2] * a[i2][j1]) / d;
        }
    }
    Some(r)
}

fn matvec(a: &M3, v: V3) -> V3 {
    [dot(a[0], v), dot(a[1], v), dot(a[2], v)]
}

/// Cyclic Jacobi rotations of a symmetric 3x3 matrix until it is diagonal; the
/// rotations are accumulated into `v` only when `VECS` (the values are the same,
/// bit for bit, either way; skipping the vectors saves a third of the work).
fn jacobi_diagonalise<const VECS: bool>(m: &mut M3, v: &mut M3) {
    for _sweep in 0..50 {
        let off = m[0][1].abs() + m[0][2].abs() + m[1][2].abs();
        let diag = m[0][0].abs() + m[1][1].abs() + m[2][2].abs();
        if off <= 1e-15 * diag.max(1e-300) {
            break;
        }
        for (p, q) in [(0usize, 1usize), (0, 2), (1, 2)] {
            if m[p][q].abs() < 1e-300 {
                continue;
            }
            let theta = (m[q][q] - m[p][p]) / (2.0 * m[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            for k in 0..3 {
                let (mkp, mkq) = (m[k][p], m[k][q]);
                m[k][p] = c * mkp - s * mkq;
                m[k][q] = s * mkp + c * mkq;
            }
            for k in 0..3 {
                let (mpk, mqk) = (m[p][k], m[q][k]);
                m[p][k] = c * mpk - s * mqk;
                m[q][k] = s * mpk + c * mqk;
            }
            if VECS {
                for row in v.iter_mut() {
                    let (vkp, vkq) = (row[p], row[q]);
                    row[p] = c * vkp - s * vkq;
                    row[q] = s * vkp + c * vkq;
                }
            }
        }
    }
}

/// Eigen-decomposition of a symmetric 3x3 matrix by cyclic Jacobi rotations.
/// Returns eigenvalues ascending and the matching unit eigenvectors.
pub(crate) fn sym3_eigen(a: &M3) -> ([f64; 3], [V3; 3]) {
    let mut m = *a;
    let mut v: M3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    jacobi_diagonalise::<true>(&mut m, &mut v);
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&i, &j| m[i][i].total_cmp(&m[j][j]));
    let vals = [m[idx[0]][idx[0]], m[idx[1]][idx[1]], m[idx[2]][idx[2]]];
    let vecs = [
        [v[0][idx[0]], v[1][idx[0]], v[2][idx[0]]],
        [v[0][idx[1]], v[1][idx[1]], v[2][idx[1]]],
        [v[0][idx[2]], v[1][idx[2]], v[2][idx[2]]],
    ];
    (vals, vecs)
}

/// Eigenvalues (ascending) of a symmetric 3x3 matrix: `sym3_eigen`'s values
/// without the eigenvectors (the per-pixel fits need only the values).
pub(crate) fn sym3_eigenvalues(a: &M3) -> [f64; 3] {
    let mut m = *a;
    let mut unused: M3 = [[0.0; 3]; 3];
    jacobi_diagonalise::<false>(&mut m, &mut unused);
    let mut vals = [m[0][0], m[1][1], m[2][2]];
    vals.sort_by(|a, b| a.total_cmp(b));
    vals
}

/// Unit eigenvector of the symmetric `a` for its eigenvalue `lambda`, from the largest cross
/// product of two rows of `a - lambda I` (no iterations); for a tangent covariance whose two
/// tangent eigenvalues coincide (no weak axis), any unit tangent vector at `n` (`n x x`, or
/// `n x y` when `n` is near x). NaN when `a` is not finite.
pub(crate) fn top_eigenvector(a: &M3, lambda: f64, n: V3) -> V3 {
    let r = [
        [a[0][0] - lambda, a[0][1], a[0][2]],
        [a[1][0], a[1][1] - lambda, a[1][2]],
        [a[2][0], a[2][1], a[2][2] - lambda],
    ];
    let cands = [cross(r[0], r[1]), cross(r[0], r[2]), cross(r[1], r[2])];
    let best = cands
        .iter()
        .copied()
        .max_by(|x, y| norm(*x).total_cmp(&norm(*y)))
        .unwrap();
    let scale_ref = (a[0][0].abs() + a[1][1].abs() + a[2][2].abs()).max(1e-300);
    if !scale_ref.is_finite() {
        return [f64::NAN; 3];
    }
    if norm(best) > 1e-9 * scale_ref * scale_ref {
        return normalize(best).unwrap_or([f64::NAN; 3]);
    }
    let x = if n[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    normalize(cross(n, x)).unwrap_or([f64::NAN; 3])
}

/// Quantile of a slice by selection (`q` in [0, 1]); NaN for an empty slice.
pub(crate) fn quantile(values: &mut [f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let k = ((values.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
    let (_, v, _) = values.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *v
}

// ---------------------------------------------------------------------------
// The sun's path
// ---------------------------------------------------------------------------

/// Geometry of the sun's path in the camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathGeometry {
    /// Unit normal of the best-fit plane of the sun directions (the axis of
    /// the cone they lie on; for one day the celestial pole), oriented by the right-hand rule along the sun's motion (for
    /// a daily path: the south celestial pole, since the sun moves westward).
    pub pole: V3,
    /// Mean of `asin(pole . s_f)` [rad]: minus the declination for one day.
    pub offset: f64,
    /// Standard deviation of `asin(pole . s_f)` [rad]: ~0 for one day, larger
    /// for frames from several days.
    pub spread: f64,
    /// `sqrt(lambda_min / lambda_max)` of the scatter matrix `sum s s^T`: 0 for
    /// a great circle, larger when the directions span 3D.
    pub condition: f64,
}

/// Fit the plane of the sun's path (see [`PathGeometry`]).
pub fn path_geometry(sun: &[V3]) -> KernelResult<PathGeometry> {
    if sun.len() < 2 {
        return Err(KernelError::InvalidInput(
            "sun_cam: need at least 2 sun directions to define the sun's path".into(),
        ));
    }
    // The pole is the normal of the plane of best fit (not through the origin):
    // a daily path is a small circle whose plane is perpendicular to the pole.
    let nf = sun.len() as f64;
    let mean = scale(sun.iter().fold([0.0; 3], |acc, s| add(acc, *s)), 1.0 / nf);
    let mut scatter = [[0.0; 3]; 3];
    let mut covariance = [[0.0; 3]; 3];
    let mut motion = [0.0; 3];
    for (i, s) in sun.iter().enumerate() {
        let d = sub(*s, mean);
        for a in 0..3 {
            for b in 0..3 {
                scatter[a][b] += s[a] * s[b];
                covariance[a][b] += d[a] * d[b];
            }
        }
        if i + 1 < sun.len() {
            motion = add(motion, cross(*s, sun[i + 1]));
        }
    }
    let (_, vecs) = sym3_eigen(&covariance);
    let vals = sym3_eigenvalues(&scatter);
    let mut pole = vecs[0];
    if dot(pole, motion) < 0.0 {
        pole = scale(pole, -1.0);
    }
    let offs: Vec<f64> = sun
        .iter()
        .map(|s| dot(pole, *s).clamp(-1.0, 1.0).asin())
        .collect();
    let mean = offs.iter().sum::<f64>() / offs.len() as f64;
    let var = offs.iter().map(|o| (o - mean) * (o - mean)).sum::<f64>() / offs.len() as f64;
    Ok(PathGeometry {
        pole,
        offset: mean,
        spread: var.sqrt(),
        condition: (vals[0].max(0.0) / vals[2].max(1e-300)).sqrt(),
    })
}

fn check_sun(sun: &[V3]) -> KernelResult<()> {
    for (f, s) in sun.iter().enumerate() {
        let n = norm(*s);
        if !n.is_finite() || (n - 1.0).abs() > 1e-3 {
            return Err(KernelError::InvalidInput(format!(
                "sun_cam[{f}]: expected a unit vector toward the sun, got length {n}"
            )));
        }
    }
    Ok(())
}

fn check_len<T>(name: &str, v: &[T], expected: usize) -> KernelResult<()> {
    if v.len() != expected {
        return Err(KernelError::InvalidInput(format!(
            "{name}: expected {expected} values, got {}",
            v.len()
        )));
    }
    Ok(())
}

/// Per-pixel view rays (from the camera into the scene); orthographic when absent.
#[inline]
fn view_ray(view: Option<&[f32]>, p: usize) -> V3 {
    match view {
        Some(v) => [v[3 * p] as f64, v[3 * p + 1] as f64, v[3 * p + 2] as f64],
        None => [0.0, 0.0, 1.0],
    }
}

/// A normal faces away from the camera when `n . ray` exceeds this (about 3 degrees
/// beyond the silhouette, to tolerate noise at grazing views).
pub const FACING_AWAY_COS: f64 = 0.05;

/// `FitParams::mirror_min_direct` applies to readings within 15 deg of level (`n . up`).
pub const MIRROR_LEVEL_COS: f64 = 0.9659;

// ---------------------------------------------------------------------------
// (a) The thesis method, Sec 6.5
// ---------------------------------------------------------------------------

/// Flag bits of [`thesis_normals`] (uint16 per pixel).
pub mod thesis_flags {
    /// Not in the mask (or no finite sample): candidates NaN.
    pub const OUTSIDE_MASK: u16 = 1;
    /// Fewer than `min_lit` valid samples above the lit threshold: NaN.
    pub const TOO_FEW_LIT: u16 = 2;
    /// The brightest sample is the first or last valid frame: the true peak
    /// lies outside the sequence, `I*` is only a lower bound: NaN.
    pub const PEAK_AT_END: u16 = 4;
    /// `I* > K_D^sun`: `phi` clamped to 0 (normal taken as `s*`).
    pub const KD_EXCEEDED: u16 = 8;
    /// The quadratic is not concave (or its vertex falls outside the
    /// neighbouring frames): the sample maximum is used instead.
    pub const NO_CURVATURE: u16 = 16;
    /// Candidate n1 faces away from the camera.
    pub const N1_FACING_AWAY: u16 = 32;
    /// Candidate n2 faces away from the camera.
    pub const N2_FACING_AWAY: u16 = 64;
    /// Some samples were excluded (invalid / saturated / non-finite).
    pub const INVALID_SAMPLES: u16 = 128;
}

/// Parameters of [`thesis_normals`].
#[derive(Debug, Clone)]
pub struct ThesisParams {
    /// Half-width of the quadratic's window along the path around the peak [rad].
    pub window: f64,
    /// Minimum number of lit samples.
    pub min_lit: usize,
    /// Absolute lit threshold (same units as the intensity); `None`: 2% of the
    /// 99th percentile of the per-pixel maxima.
    pub lit_threshold: Option<f64>,
    /// Quantile range of the peak intensities whose mean is `K_D^sun`.
    pub kd_quantiles: (f64, f64),
}

impl Default for ThesisParams {
    fn default() -> Self {
        Self {
            window: 30f64.to_radians(),
            min_lit: 3,
            lit_threshold: None,
            kd_quantiles: (0.97, 0.995),
        }
    }
}

/// Where `K_D^sun` comes from.
#[derive(Debug, Clone, Copy)]
pub enum KdSource<'a> {
    /// Mean of the brightest peaks (the thesis's rule, made robust).
    Estimate,
    /// One value for the whole object.
    Scalar(f64),
    /// One value per pixel (e.g. an albedo map), length H*W.
    Map(&'a [f32]),
    /// The thesis's brightest-peak rule applied per material: one label per
    /// pixel (length H*W, e.g. clusters of diffuse chromaticity); label < 0 or a
    /// label with too few peaks falls back to the rule over all pixels.
    Labels(&'a [i32]),
}

/// Result of [`thesis_normals`]; per-pixel arrays are pixel-major, vectors interleaved.
#[derive(Debug, Clone)]
pub struct ThesisOutput {
    /// Candidate on the pole's side of the path plane (`n1 . pole >= 0`), P*3.
    pub n1: Vec<f32>,
    /// Its mirror image, P*3.
    pub n2: Vec<f32>,
    /// Peak intensity `I*` (after division by the irradiance if given), P.
    pub peak_intensity: Vec<f32>,
    /// Peak sun direction `s*`, P*3.
    pub peak_sun: Vec<f32>,
    /// `phi = acos(I*/K_D^sun)` [rad], P.
    pub phi: Vec<f32>,
    /// The `K_D^sun` used (NaN for a per-pixel map; the all-pixel value for labels).
    pub kd_sun: f64,
    /// Per-label `K_D^sun` (label order 0..; NaN where the fallback was used);
    /// empty unless [`KdSource::Labels`].
    pub kd_labels: Vec<f64>,
    /// The whole sequence's preference for `n1` over `n2`:
    /// `(RSS(n2) - RSS(n1)) / sigma^2` of `I_f - K_D^sun max(0, n . s_f)` over
    /// the valid frames, residuals truncated at 3 sigma (cast shadows and
    /// highlight residue cost both candidates alike). ~0 on a great-circle
    /// path (the thesis's case); decisive on a small circle (solstice). P.
    pub evidence: Vec<f32>,
    /// Noise sigma used for `evidence` (intensity units after the irradiance division).
    pub evidence_sigma: f64,
    /// Flag bits, see [`thesis_flags`].
    pub flags: Vec<u16>,
    /// Path geometry used for the candidates' order.
    pub path: PathGeometry,
}

/// Cumulative angle along the sun's path at each frame [rad].
fn path_arclength(sun: &[V3]) -> Vec<f64> {
    let mut out = Vec::with_capacity(sun.len());
    let mut acc = 0.0;
    for (i, s) in sun.iter().enumerate() {
        if i > 0 {
            acc += angle_between(sun[i - 1], *s);
        }
        out.push(acc);
    }
    out
}

/// Thesis Sec 6.5: two candidate normals per pixel from the intensity's peak over the sun's path.
///
/// `intensity` is frame-major (F, P) single-band diffuse intensity (EQ49);
/// `sun` the F unit sun vectors in time order; `irradiance` (F) divides the
/// intensity when given; `valid` (F, P) excludes samples; `view` (P*3) rays.
#[allow(clippy::too_many_arguments)]
pub fn thesis_normals(
    intensity: &[f32],
    frames: usize,
    pixels: usize,
    sun: &[V3],
    irradiance: Option<&[f64]>,
    mask: Option<&[bool]>,
    valid: Option<&[bool]>,
    view: Option<&[f32]>,
    kd: KdSource<'_>,
    params: &ThesisParams,
) -> KernelResult<ThesisOutput> {
    check_len("intensity", intensity, frames * pixels)?;
    check_len("sun_cam", sun, frames)?;
    check_sun(sun)?;
    if frames < 3 {
        return Err(KernelError::InvalidInput(
            "intensity: the thesis method needs at least 3 frames to fit a quadratic".into(),
        ));
    }
    if let Some(m) = mask {
        check_len("mask", m, pixels)?;
    }
    if let Some(v) = valid {
        check_len("valid", v, frames * pixels)?;
    }
    if let Some(v) = view {
        check_len("view", v, pixels * 3)?;
    }
    if let Some(e) = irradiance {
        check_len("irradiance", e, frames)?;
        if e.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
            return Err(KernelError::InvalidInput(
                "irradiance: every value must be finite and > 0".into(),
            ));
        }
    }
    if let KdSource::Map(m) = kd {
        check_len("kd_sun", m, pixels)?;
    }
    if let KdSource::Labels(l) = kd {
        check_len("materials", l, pixels)?;
    }
    if let KdSource::Scalar(k) = kd {
        if !(k.is_finite() && k > 0.0) {
            return Err(KernelError::InvalidInput(format!(
                "kd_sun: must be > 0, got {k}"
            )));
        }
    }
    let path = path_geometry(sun)?;
    let theta = path_arclength(sun);
    let sample = |f: usize, p: usize| -> Option<f64> {
        let v = intensity[f * pixels + p] as f64;
        let ok = valid.is_none_or(|m| m[f * pixels + p]) && v.is_finite();
        ok.then(|| v / irradiance.map_or(1.0, |e| e[f]))
    };
    let in_mask = |p: usize| mask.is_none_or(|m| m[p]);

    // Lit threshold from the per-pixel maxima.
    let lit_threshold = match params.lit_threshold {
        Some(t) => t,
        None => {
            let mut maxima: Vec<f64> = (0..pixels)
                .into_par_iter()
                .filter(|&p| in_mask(p))
                .filter_map(|p| {
                    (0..frames)
                        .filter_map(|f| sample(f, p))
                        .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))))
                })
                .collect();
            0.02 * quantile(&mut maxima, 0.99).max(0.0)
        }
    };

    // Pass 1: per-pixel peak by a quadratic over the path parameter.
    struct Peak {
        i_star: f64,
        s_star: V3,
        binormal: V3,
        flags: u16,
    }
    let peaks: Vec<Peak> = (0..pixels)
        .into_par_iter()
        .map(|p| {
            let mut flags = 0u16;
            let nan = Peak {
                i_star: f64::NAN,
                s_star: [f64::NAN; 3],
                binormal: [f64::NAN; 3],
                flags: 0,
            };
            if !in_mask(p) {
                return Peak {
                    flags: thesis_flags::OUTSIDE_MASK,
                    ..nan
                };
            }
            let ys: Vec<Option<f64>> = (0..frames).map(|f| sample(f, p)).collect();
            if ys.iter().any(|y| y.is_none()) {
                flags |= thesis_flags::INVALID_SAMPLES;
            }
            let lit = ys
                .iter()
                .filter(|y| y.is_some_and(|v| v > lit_threshold))
                .count();
            if lit < params.min_lit {
                return Peak {
                    flags: flags | thesis_flags::TOO_FEW_LIT,
                    ..nan
                };
            }
            let valid_idx: Vec<usize> = (0..frames).filter(|&f| ys[f].is_some()).collect();
            let (pos, &fmax) = valid_idx
                .iter()
                .enumerate()
                .max_by(|a, b| ys[*a.1].unwrap().total_cmp(&ys[*b.1].unwrap()))
                .unwrap();
            if pos == 0 || pos + 1 == valid_idx.len() {
                return Peak {
                    flags: flags | thesis_flags::PEAK_AT_END,
                    ..nan
                };
            }
            // Window: valid frames within `window` of the peak along the path,
            // at least the two neighbours.
            let t0 = theta[fmax];
            let mut win: Vec<usize> = valid_idx
                .iter()
                .copied()
                .filter(|&f| (theta[f] - t0).abs() <= params.window)
                .collect();
            for f in [valid_idx[pos - 1], valid_idx[pos + 1]] {
                if !win.contains(&f) {
                    win.push(f);
                }
            }
            // Least-squares quadratic in (theta - t0).
            let mut a = [[0.0; 3]; 3];
            let mut b = [0.0; 3];
            for &f in &win {
                let x = theta[f] - t0;
                let phi = [1.0, x, x * x];
                let y = ys[f].unwrap();
                for i in 0..3 {
                    for j in 0..3 {
                        a[i][j] += phi[i] * phi[j];
                    }
                    b[i] += phi[i] * y;
                }
            }
            let lo = theta[valid_idx[pos - 1]] - t0;
            let hi = theta[valid_idx[pos + 1]] - t0;
            let (x_star, i_star) = match inv3(&a).map(|ai| matvec(&ai, b)) {
                Some(c) if c[2] < 0.0 => {
                    let x = -c[1] / (2.0 * c[2]);
                    if x >= lo && x <= hi {
                        (x, c[0] + c[1] * x + c[2] * x * x)
                    } else {
                        flags |= thesis_flags::NO_CURVATURE;
                        (0.0, ys[fmax].unwrap())
                    }
                }
                _ => {
                    flags |= thesis_flags::NO_CURVATURE;
                    (0.0, ys[fmax].unwrap())
                }
            };
            // Interpolate the sun direction along the path at theta = t0 + x_star.
            let t = t0 + x_star;
            let seg = (0..frames - 1)
                .find(|&i| theta[i] <= t && t <= theta[i + 1])
                .unwrap_or(fmax.min(frames - 2));
            let (sa, sb) = (sun[seg], sun[seg + 1]);
            let span = theta[seg + 1] - theta[seg];
            let u = if span > 0.0 {
                (t - theta[seg]) / span
            } else {
                0.0
            };
            let s_star = if span > 1e-12 {
                let w0 = ((1.0 - u) * span).sin() / span.sin();
                let w1 = (u * span).sin() / span.sin();
                normalize(add(scale(sa, w0), scale(sb, w1))).unwrap_or(sa)
            } else {
                sa
            };
            // Tangent of the path at s*: the segment's direction, made orthogonal to s*.
            let d = sub(sb, sa);
            let tangent = normalize(sub(d, scale(s_star, dot(d, s_star))));
            let binormal = tangent.and_then(|tg| normalize(cross(s_star, tg)));
            match binormal {
                Some(bn) => Peak {
                    i_star,
                    s_star,
                    binormal: bn,
                    flags,
                },
                None => Peak {
                    flags: flags | thesis_flags::NO_CURVATURE,
                    ..nan
                },
            }
        })
        .collect();

    // K_D^sun: mean of the peak intensities within the configured quantile range
    // (the thesis's "brightest pixels"), over all pixels or per material label.
    let brightest = |vals: &mut Vec<f64>| -> f64 {
        vals.sort_by(|a, b| a.total_cmp(b));
        let n = vals.len();
        let lo = ((n - 1) as f64 * params.kd_quantiles.0).round() as usize;
        let hi = (((n - 1) as f64 * params.kd_quantiles.1).round() as usize).max(lo);
        vals[lo..=hi].iter().sum::<f64>() / (hi - lo + 1) as f64
    };
    let peak_ok = |pk: &Peak| pk.i_star.is_finite() && pk.flags & thesis_flags::NO_CURVATURE == 0;
    let kd_scalar = match kd {
        KdSource::Scalar(k) => k,
        KdSource::Map(_) => f64::NAN,
        KdSource::Estimate | KdSource::Labels(_) => {
            let mut vals: Vec<f64> = peaks
                .iter()
                .filter(|pk| peak_ok(pk))
                .map(|pk| pk.i_star)
                .collect();
            if vals.is_empty() {
                return Err(KernelError::Degenerate(
                    "intensity: no pixel has an interior temporal peak; cannot estimate K_D^sun \
                     (give kd_sun, or frames that cover the peak)"
                        .into(),
                ));
            }
            brightest(&mut vals)
        }
    };
    // Per label: a material needs enough interior peaks for its brightest 3% to
    // mean something (a few dozen pixels), else the all-pixel value is used.
    const MIN_LABEL_PEAKS: usize = 30;
    let kd_labels: Vec<f64> = match kd {
        KdSource::Labels(labels) => {
            let n_labels = labels
                .iter()
                .copied()
                .max()
                .map_or(0, |m| (m + 1).max(0) as usize);
            let mut per: Vec<Vec<f64>> = vec![Vec::new(); n_labels];
            for (p, pk) in peaks.iter().enumerate() {
                if labels[p] >= 0 && peak_ok(pk) {
                    per[labels[p] as usize].push(pk.i_star);
                }
            }
            per.iter_mut()
                .map(|v| {
                    if v.len() >= MIN_LABEL_PEAKS {
                        brightest(v)
                    } else {
                        f64::NAN
                    }
                })
                .collect()
        }
        _ => Vec::new(),
    };
    let kd_of = |p: usize| -> f64 {
        match kd {
            KdSource::Map(m) => m[p] as f64,
            KdSource::Labels(l) => {
                let v = if l[p] >= 0 {
                    kd_labels[l[p] as usize]
                } else {
                    f64::NAN
                };
                if v.is_finite() {
                    v
                } else {
                    kd_scalar
                }
            }
            _ => kd_scalar,
        }
    };

    let mut out = ThesisOutput {
        n1: vec![f32::NAN; pixels * 3],
        n2: vec![f32::NAN; pixels * 3],
        peak_intensity: vec![f32::NAN; pixels],
        peak_sun: vec![f32::NAN; pixels * 3],
        phi: vec![f32::NAN; pixels],
        kd_sun: kd_scalar,
        kd_labels: kd_labels.clone(),
        evidence: vec![f32::NAN; pixels],
        evidence_sigma: f64::NAN,
        flags: vec![0; pixels],
        path,
    };
    out.n1
        .par_chunks_mut(3)
        .zip(out.n2.par_chunks_mut(3))
        .zip(out.peak_intensity.par_iter_mut())
        .zip(out.peak_sun.par_chunks_mut(3))
        .zip(out.phi.par_iter_mut())
        .zip(out.flags.par_iter_mut())
        .enumerate()
        .for_each(|(p, (((((n1, n2), ip), ps), phi_out), fl))| {
            let pk = &peaks[p];
            *fl = pk.flags;
            if !pk.i_star.is_finite() {
                return;
            }
            *ip = pk.i_star as f32;
            for k in 0..3 {
                ps[k] = pk.s_star[k] as f32;
            }
            let kd_p = kd_of(p);
            if !(kd_p.is_finite() && kd_p > 0.0) {
                *fl |= thesis_flags::TOO_FEW_LIT;
                return;
            }
            let ratio = pk.i_star / kd_p;
            if ratio > 1.0 {
                *fl |= thesis_flags::KD_EXCEEDED;
            }
            let phi = ratio.clamp(-1.0, 1.0).acos();
            *phi_out = phi as f32;
            let base = scale(pk.s_star, phi.cos());
            let off = scale(pk.binormal, phi.sin());
            let (mut a, mut b) = (add(base, off), sub(base, off));
            if dot(a, path.pole) < dot(b, path.pole) {
                std::mem::swap(&mut a, &mut b);
            }
            let ray = view_ray(view, p);
            if dot(a, ray) > FACING_AWAY_COS {
                *fl |= thesis_flags::N1_FACING_AWAY;
            }
            if dot(b, ray) > FACING_AWAY_COS {
                *fl |= thesis_flags::N2_FACING_AWAY;
            }
            for k in 0..3 {
                n1[k] = a[k] as f32;
                n2[k] = b[k] as f32;
            }
        });

    // Beyond the thesis: the whole sequence's verdict on the two candidates. They
    // give the same brightness only over a great-circle path; over a small circle
    // (declination far from 0) the mirror image about the great circle through s*
    // is lit in different frames. Residuals of `I_f - K max(0, n . s_f)`.
    let candidate = |v: &[f32], p: usize| -> Option<V3> {
        let c = [v[3 * p] as f64, v[3 * p + 1] as f64, v[3 * p + 2] as f64];
        c[0].is_finite().then_some(c)
    };
    let residuals = |p: usize, c: V3, kd_p: f64, out_r: &mut Vec<f64>| {
        out_r.clear();
        for f in 0..frames {
            if let Some(y) = sample(f, p) {
                out_r.push(y - kd_p * dot(c, sun[f]).max(0.0));
            }
        }
    };
    // Noise sigma: median over pixels of the better candidate's robust residual scale.
    let mut scales: Vec<f64> = (0..pixels)
        .into_par_iter()
        .filter_map(|p| {
            let (c1, c2) = (candidate(&out.n1, p)?, candidate(&out.n2, p)?);
            let kd_p = kd_of(p);
            let mut r = Vec::with_capacity(frames);
            let mut best = f64::INFINITY;
            for c in [c1, c2] {
                residuals(p, c, kd_p, &mut r);
                let mut a: Vec<f64> = r.iter().map(|v| v.abs()).collect();
                best = best.min(1.4826 * median_abs(&mut a));
            }
            best.is_finite().then_some(best)
        })
        .collect();
    let sigma = quantile(&mut scales, 0.5).max(1e-6 * kd_scalar.abs().max(1e-12));
    out.evidence_sigma = sigma;
    let clip = (3.0 * sigma).powi(2);
    out.evidence.par_iter_mut().enumerate().for_each(|(p, ev)| {
        let (Some(c1), Some(c2)) = (candidate(&out.n1, p), candidate(&out.n2, p)) else {
            return;
        };
        let kd_p = kd_of(p);
        let mut r = Vec::with_capacity(frames);
        let mut rss = [0.0; 2];
        for (k, c) in [c1, c2].into_iter().enumerate() {
            residuals(p, c, kd_p, &mut r);
            rss[k] = r.iter().map(|v| (v * v).min(clip)).sum();
        }
        *ev = ((rss[1] - rss[0]) / (sigma * sigma)) as f32;
    });
    Ok(out)
}

// ---------------------------------------------------------------------------
// (b) Robust least squares with the exact sun directions, joint irradiance
// ---------------------------------------------------------------------------

/// Flag bits of [`fit_normals`] (uint16 per pixel).
pub mod fit_flags {
    /// Not in the mask: NaN.
    pub const OUTSIDE_MASK: u16 = 1;
    /// Fewer than `min_lit` lit inlier frames (never lit, mostly cast shadow,
    /// too many invalid samples): NaN.
    pub const TOO_FEW_LIT: u16 = 2;
    /// The data cannot tell the normal from its mirror image about the path
    /// plane (likelihood-ratio test): `n1`, `n2` are the two candidates.
    pub const AMBIGUOUS: u16 = 4;
    /// Angular uncertainty above `max_uncertainty_deg` (kept, low confidence);
    /// above `nan_uncertainty_deg` the normal is NaN.
    pub const ILL_CONDITIONED: u16 = 8;
    /// The brightest sample is below `low_signal` times the noise: unreliable.
    pub const LOW_SIGNAL: u16 = 16;
    /// At least one frame rejected as cast shadow (far below the model).
    pub const CAST_SHADOW: u16 = 32;
    /// The iterations did not converge.
    pub const NOT_CONVERGED: u16 = 64;
    /// The fitted normal faces away from the camera: NaN (unique) or that
    /// candidate dropped (ambiguous).
    pub const FACING_AWAY: u16 = 128;
    /// Albedo / candidates from the albedo prior (ambiguous pixel).
    pub const ALBEDO_FROM_PRIOR: u16 = 256;
    /// Ambiguity resolved because one candidate faces away from the camera.
    pub const RESOLVED_BY_VISIBILITY: u16 = 512;
    /// Some samples were excluded (invalid / saturated / non-finite).
    pub const INVALID_SAMPLES: u16 = 1024;
    /// At least one frame rejected as a bright outlier (highlight residue).
    pub const BRIGHT_OUTLIER: u16 = 2048;
    /// Ambiguous pixel whose projection onto the path plane exceeds the albedo
    /// prior: the two candidates coincide in the plane (prior too low).
    pub const PRIOR_EXCEEDED: u16 = 4096;
    /// Unique fit whose mirror image about the path plane explains the samples
    /// as well through the sky / ground-bounce model alone (the sun never
    /// reaches the mirror: see `FitParams::mirror_min_direct`); the normal is
    /// the directly lit reading, and the caller may decide between the two with
    /// the neighbours (`solargonio.outdoor`'s first fit does).
    pub const BOUNCE_MIRROR: u16 = 8192;
}

/// An optional normal-dependent sky and ground-bounce model, relative to the sun.
///
/// With `k_f` the diffuse sky irradiance on a horizontal plane divided by the
/// direct normal irradiance, `u` the up vector (camera frame) and `rho` the
/// ground albedo, a surface of normal `n` receives (isotropic sky and ground):
/// `E_f [max(0, n.s_f) + k_f (1 + n.u)/2 + rho (max(0, u.s_f) + k_f) (1 - n.u)/2]`.
#[derive(Debug, Clone)]
pub struct SkyModel {
    /// `k_f` per frame (>= 0).
    pub ratio: Vec<f64>,
    /// Up (zenith) unit vector in the camera frame.
    pub up: V3,
    /// Ground albedo `rho` (0 = no bounce).
    pub ground_albedo: f64,
}

/// Where the albedo of ambiguous pixels comes from.
#[derive(Debug, Clone, Copy)]
pub enum AlbedoPrior<'a> {
    /// Uniform albedo (the thesis's assumption), estimated as the mean of the
    /// largest in-plane magnitudes `|m_perp|` (quantile range `kd_quantiles`).
    Estimate,
    /// One albedo for the whole object (in fit units: E scaled by convention).
    Scalar(f64),
    /// One albedo per pixel, length P.
    Map(&'a [f32]),
}

/// Parameters of [`fit_normals`].
#[derive(Debug, Clone)]
pub struct FitParams {
    /// Gauss-Newton / reweighting iterations per pixel.
    pub max_iter: usize,
    /// Minimum lit inlier frames.
    pub min_lit: usize,
    /// Noise standard deviation of the intensity (same units); `None`: the
    /// median of the per-pixel residual scales.
    pub noise_sigma: Option<f64>,
    /// A lit frame is a cast shadow when its residual is below
    /// `-cast_sigmas * sigma` and below `-cast_fraction * direct prediction`.
    pub cast_sigmas: f64,
    pub cast_fraction: f64,
    /// A cast shadow covers a run of consecutive frames (the occluder's shadow
    /// sweeps over the pixel as the sun moves). A lit-or-attached inlier next
    /// in time to a cast frame joins the run when it is still shadow-like:
    /// below the model by more than `cast_grow_sigmas * sigma` (a penumbra
    /// edge), or no brighter than the model's sky-only part plus
    /// `cast_dark_sigmas * sigma` (dark: it cannot tell an attached shadow
    /// from the occlusion, so it must not pull the terminator). Infinite
    /// values turn the growth off. Frames must be in time order. Applied in
    /// the final per-pixel pass, not in the joint irradiance rounds.
    pub cast_grow_sigmas: f64,
    pub cast_dark_sigmas: f64,
    /// Frames above the model by more than this many sigma are rejected
    /// (highlight residue); Huber weights (k = 1.345) below.
    pub bright_sigmas: f64,
    /// Likelihood-ratio threshold (in sigma^2) under which the mirror image
    /// fits as well: ambiguous.
    pub ambiguity_chi2: f64,
    /// The mirror hypothesis counts only when the mirrored normal is lit by the
    /// sun (`n' . s_f > 0`) in at least this many of the fit's inlier frames.
    /// With a sky / ground-bounce model a mirror that the sun never reaches can
    /// still explain the samples through the bounce alone (an up-facing pixel lit
    /// by the sun and sky, read as a downward face lit by the ground with a
    /// ~1/(rho (1 - n.u)/2) times larger albedo): that is not the path's two-fold
    /// ambiguity, its albedo-prior candidates are meaningless, and the free fit's
    /// (directly lit) answer is kept and the pixel flagged `BOUNCE_MIRROR`
    /// (only for a level reading, within 15 deg of up: an object's underside reads
    /// up-ish, not level; and only where the mirror faces the camera). 0 = off.
    pub mirror_min_direct: usize,
    /// Uncertainty flagged ill-conditioned above this [deg].
    pub max_uncertainty_deg: f64,
    /// Uncertainty above this makes the normal NaN [deg].
    pub nan_uncertainty_deg: f64,
    /// Estimate E_f jointly (true), or keep the given/flat E fixed (false).
    pub estimate_irradiance: bool,
    /// Alternation rounds and relative tolerance on E.
    pub irradiance_iters: usize,
    pub irradiance_tol: f64,
    /// Pixels used in the alternation (regular subsample of the mask).
    pub irradiance_sample: usize,
    /// Quantile range for the uniform albedo prior.
    pub kd_quantiles: (f64, f64),
    /// Brightest sample below `low_signal * sigma`: flag LOW_SIGNAL.
    pub low_signal: f64,
    /// A pixel whose lit sun directions have `sqrt(lambda_min/lambda_max)` of
    /// `sum E^2 s s^T` below this is ambiguous whatever its residuals say: the
    /// component along the weak direction is then set by the smallest model
    /// error (irradiance, sky residue), not by the data.
    pub min_condition: f64,
    /// Relative model error (fraction of the pixel's brightest sample) added in
    /// quadrature to the noise for the mirror test and the uncertainty.
    pub model_error: f64,
}

impl Default for FitParams {
    fn default() -> Self {
        Self {
            max_iter: 20,
            min_lit: 3,
            noise_sigma: None,
            cast_sigmas: 4.0,
            cast_fraction: 0.25,
            cast_grow_sigmas: 2.5,
            cast_dark_sigmas: 3.0,
            bright_sigmas: 6.0,
            ambiguity_chi2: 9.0,
            mirror_min_direct: 0,
            max_uncertainty_deg: 10.0,
            nan_uncertainty_deg: 45.0,
            estimate_irradiance: true,
            irradiance_iters: 15,
            irradiance_tol: 1e-4,
            irradiance_sample: 30000,
            kd_quantiles: (0.97, 0.995),
            low_signal: 5.0,
            min_condition: 0.02,
            model_error: 0.005,
        }
    }
}

/// Inputs of [`fit_normals`].
#[derive(Debug, Clone, Copy)]
pub struct FitInput<'a> {
    /// Frame-major intensity (F, P, C), C = 1 or 3.
    pub intensity: &'a [f32],
    pub frames: usize,
    pub pixels: usize,
    pub channels: usize,
    /// F unit sun vectors, camera frame.
    pub sun: &'a [V3],
    /// F irradiance values (prior or fixed), `None` = flat start.
    pub irradiance: Option<&'a [f64]>,
    pub mask: Option<&'a [bool]>,
    /// (F, P) sample validity (false = saturated / invalid).
    pub valid: Option<&'a [bool]>,
    /// P*3 view rays, `None` = orthographic (0, 0, 1).
    pub view: Option<&'a [f32]>,
    /// Ambient radiance to subtract: (P, C) or (F, P, C) (`ambient_per_frame`).
    pub ambient: Option<&'a [f32]>,
    pub ambient_per_frame: bool,
    pub sky: Option<&'a SkyModel>,
    pub albedo_prior: AlbedoPrior<'a>,
    /// Image width (pixels are row-major), for the local albedo prior; 0 = none.
    pub width: usize,
}

/// Result of [`fit_normals`]; per-pixel arrays pixel-major, vectors interleaved.
#[derive(Debug, Clone)]
pub struct FitOutput {
    /// Best normal (unique fit, or the candidate on the free fit's side), P*3.
    pub normals: Vec<f32>,
    /// Albedo per pixel and channel (P*C), in intensity units per unit E.
    pub albedo: Vec<f32>,
    /// 1-sigma angular uncertainty along the worst direction [deg], P.
    pub uncertainty_deg: Vec<f32>,
    /// That worst direction (the weak axis): the unit tangent vector at the normal along
    /// which the unit normal's covariance is largest, P*3; NaN where the pixel is
    /// ambiguous or unknown. Over one day it is close to the celestial pole's tangent
    /// projection (`p . s_f` is the same for every frame: see the module's notes).
    pub weak_axis: Vec<f32>,
    /// 1-sigma angular uncertainty across the weak axis (the tangent direction
    /// `n x weak_axis`) [deg], P; NaN where `weak_axis` is.
    pub strong_uncertainty_deg: Vec<f32>,
    /// Lit inlier frames, P.
    pub lit_count: Vec<u16>,
    /// Candidates: n1 on the pole's side (`n1 . pole >= 0`), n2 its mirror;
    /// both equal `normals` where the pixel is not ambiguous. P*3.
    pub n1: Vec<f32>,
    pub n2: Vec<f32>,
    pub ambiguous: Vec<bool>,
    pub flags: Vec<u16>,
    /// RMS residual of the inlier frames (intensity units), P.
    pub residual_rms: Vec<f32>,
    /// Confidence in [0, 1]: `1 / (1 + (uncertainty/5deg)^2)`, halved where
    /// ambiguous, 0 where NaN.
    pub confidence: Vec<f32>,
    /// Ambiguous pixels: the data's own (weak) preference for `n1` over `n2`,
    /// `(RSS(n2) - RSS(n1)) / sigma^2` with the albedo fixed to the prior (a
    /// log-likelihood ratio x2; summed over a region it becomes decisive). NaN elsewhere.
    pub evidence: Vec<f32>,
    /// Per-frame irradiance E_f used (estimated or given), F.
    pub irradiance: Vec<f64>,
    /// Whether E was estimated, and the alternation rounds run.
    pub irradiance_estimated: bool,
    pub irradiance_rounds: usize,
    /// Noise sigma used (given or estimated).
    pub noise_sigma: f64,
    /// Albedo prior used for ambiguous pixels (NaN for a map or none needed).
    pub albedo_prior: f64,
    pub path: PathGeometry,
}

/// Per-frame model constants: irradiance, sun vector, sky coefficients.
#[derive(Debug, Clone, Copy)]
struct FrameTerm {
    s: V3,
    e: f64,
    /// Coefficient of `|m|` (isotropic part of sky + bounce).
    c: f64,
    /// Coefficient of `m . u` (sky minus bounce).
    d: f64,
}

fn frame_terms(sun: &[V3], e: &[f64], sky: Option<&SkyModel>) -> Vec<FrameTerm> {
    sun.iter()
        .enumerate()
        .map(|(f, &s)| {
            let (c, d) = match sky {
                Some(m) => {
                    let k = m.ratio[f];
                    let ground = m.ground_albedo * (dot(m.up, s).max(0.0) + k);
                    ((k + ground) / 2.0, (k - ground) / 2.0)
                }
                None => (0.0, 0.0),
            };
            FrameTerm { s, e: e[f], c, d }
        })
        .collect()
}

/// Unit-albedo shading of normal `n` in frame `t` (without E).
#[inline]
fn shading(n: V3, t: &FrameTerm, up: V3) -> f64 {
    dot(n, t.s).max(0.0) + t.c + t.d * dot(n, up)
}

/// Sample state of a frame in a pixel's fit.
const S_INVALID: u8 = 0;
const S_INLIER: u8 = 1;
const S_CAST: u8 = 2;
const S_BRIGHT: u8 = 3;

/// One pixel's data and scratch.
struct PixelWork {
    y: Vec<f64>,
    state: Vec<u8>,
    w: Vec<f64>,
    r: Vec<f64>,
    tmp: Vec<f64>,
    /// Scratch of `fit_pixel` (kept here so the per-pixel loop does not allocate):
    /// the valid frames, the frames by decreasing y, the initial set, `m . s_f`.
    valid: Vec<usize>,
    order: Vec<usize>,
    init: Vec<usize>,
    ms: Vec<f64>,
    /// The sample states at the start of a fit iteration (`fit_pixel_from`).
    entry_state: Vec<u8>,
}

impl PixelWork {
    fn new(frames: usize) -> Self {
        Self {
            y: vec![0.0; frames],
            state: vec![S_INVALID; frames],
            w: vec![0.0; frames],
            r: vec![0.0; frames],
            tmp: Vec::with_capacity(frames),
            valid: Vec::with_capacity(frames),
            order: Vec::with_capacity(frames),
            init: Vec::with_capacity(frames),
            ms: vec![0.0; frames],
            entry_state: vec![S_INVALID; frames],
        }
    }
}

/// A pixel's robust fit.
#[derive(Debug, Clone, Copy)]
struct PixelFit {
    /// m = albedo * normal.
    m: V3,
    rss: f64,
    sigma: f64,
    n_inliers: usize,
    lit: usize,
    cast: usize,
    bright: usize,
    converged: bool,
    /// J^T W J at the solution.
    normal_matrix: M3,
    ymax: f64,
}

/// `m` with its frame-independent parts (`|m|`, `m/|m|`, `m . u`) computed once: `predict`
/// and `jacobian` at one `m` over many frames, with the same arithmetic (bit for bit) and
/// no square root and division per frame.
#[derive(Clone, Copy)]
struct ModelPoint {
    m: V3,
    norm: f64,
    m_hat: V3,
    mu: f64,
}

impl ModelPoint {
    #[inline]
    fn new(m: V3, up: V3) -> Self {
        let mn = norm(m);
        Self {
            m,
            norm: mn,
            m_hat: scale(m, 1.0 / mn.max(1e-300)),
            mu: dot(m, up),
        }
    }

    #[inline]
    fn predict(&self, t: &FrameTerm) -> f64 {
        t.e * (dot(self.m, t.s).max(0.0) + self.norm * t.c + t.d * self.mu)
    }

    #[inline]
    fn jacobian(&self, t: &FrameTerm, up: V3) -> V3 {
        let lit = if dot(self.m, t.s) > 0.0 { 1.0 } else { 0.0 };
        let mut j = [0.0; 3];
        for k in 0..3 {
            j[k] = t.e * (lit * t.s[k] + t.c * self.m_hat[k] + t.d * up[k]);
        }
        j
    }
}

fn median_abs(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let k = values.len() / 2;
    if values.len() <= 48 && values.iter().all(|v| !v.is_nan()) {
        // A frame count's worth: the element of rank k by branch-free counting
        // (no data-dependent branches to mispredict, unlike a sort or introselect);
        // the same element as the selection below.
        for &v in values.iter() {
            let (mut below, mut at_most) = (0usize, 0usize);
            for &u in values.iter() {
                below += (u < v) as usize;
                at_most += (u <= v) as usize;
            }
            if below <= k && k < at_most {
                return v;
            }
        }
    }
    let (_, v, _) = values.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *v
}

/// Stable insertion sort (`less(a, b)`: a before b); for the short per-pixel lists.
#[inline]
fn insertion_sort_by<T: Copy>(v: &mut [T], less: impl Fn(&T, &T) -> bool) {
    for i in 1..v.len() {
        let x = v[i];
        let mut j = i;
        while j > 0 && less(&x, &v[j - 1]) {
            v[j] = v[j - 1];
            j -= 1;
        }
        v[j] = x;
    }
}

/// Robust per-pixel fit of `y_f = E_f (max(0, m.s_f) + |m| c_f + (m.u) d_f)`.
/// `work.state` on entry: S_INVALID for excluded samples, S_INLIER for the others.
/// The scalar reference of the eight-lane fit (`fit_lanes`), which gives the same bits.
fn fit_pixel(
    work: &mut PixelWork,
    terms: &[FrameTerm],
    up: V3,
    noise: f64,
    params: &FitParams,
    reject_bright: bool,
    pole_ridge: Option<(V3, f64)>,
) -> Option<PixelFit> {
    let start = fit_prepare(work, terms, noise, params)?;
    let valid = std::mem::take(&mut work.valid);
    let out = fit_pixel_from(
        work,
        &valid,
        &start,
        terms,
        up,
        params,
        reject_bright,
        pole_ridge,
    );
    work.valid = valid;
    out
}

/// Where a pixel's robust fit starts (`fit_prepare`).
#[derive(Debug, Clone, Copy)]
struct FitStart {
    /// The linear fit on the bright frames.
    m: V3,
    ymax: f64,
    /// Floor of the robust scale: the noise and the relative model error.
    sigma_floor: f64,
    /// No sky / bounce term in any valid frame.
    sky_free: bool,
}

/// The robust fit's start: the valid frames (into `work.valid`), the linear fit on the
/// bright frames and the sample states of the first iteration (that set inliers, the other
/// valid frames not yet). `None`: too few valid frames, nothing positive, a singular start.
fn fit_prepare(
    work: &mut PixelWork,
    terms: &[FrameTerm],
    noise: f64,
    params: &FitParams,
) -> Option<FitStart> {
    let frames = terms.len();
    let mut valid = std::mem::take(&mut work.valid);
    valid.clear();
    valid.extend((0..frames).filter(|&f| work.state[f] != S_INVALID));
    let out = fit_prepare_on(work, &valid, terms, noise, params);
    work.valid = valid;
    out
}

fn fit_prepare_on(
    work: &mut PixelWork,
    valid: &[usize],
    terms: &[FrameTerm],
    noise: f64,
    params: &FitParams,
) -> Option<FitStart> {
    if valid.len() < params.min_lit {
        return None;
    }
    let ymax = valid.iter().map(|&f| work.y[f]).fold(f64::MIN, f64::max);
    if !(ymax > 0.0) {
        return None;
    }
    // Initial linear fit on the bright frames (surely lit, not cast-shadowed), by
    // decreasing y (the sums' order). The bright frames are picked, then sorted: a stable
    // sort of them is the same sequence as picking them from the sorted frames.
    let mut order = std::mem::take(&mut work.order);
    let mut init = std::mem::take(&mut work.init);
    let by_y_desc = |y: &[f64], v: &mut [usize]| {
        insertion_sort_by(v, |&a, &b| y[a].total_cmp(&y[b]).is_gt());
    };
    init.clear();
    init.extend(valid.iter().copied().filter(|&f| work.y[f] >= 0.5 * ymax));
    by_y_desc(&work.y, &mut init);
    if init.len() < 3 {
        order.clear();
        order.extend_from_slice(valid);
        by_y_desc(&work.y, &mut order);
        init.clear();
        init.extend(order.iter().copied().take(3));
    }
    let out = fit_start(work, valid, &init, ymax, terms, noise, params);
    work.order = order;
    work.init = init;
    out
}

fn fit_start(
    work: &mut PixelWork,
    valid: &[usize],
    init: &[usize],
    ymax: f64,
    terms: &[FrameTerm],
    noise: f64,
    params: &FitParams,
) -> Option<FitStart> {
    // Scale floor: the noise and a relative model error (irradiance colour,
    // sky residue), so that a 1% misfit is not mistaken for an outlier.
    let sigma_floor = noise.hypot(params.model_error * ymax);
    let m = {
        let mut a = [[0.0; 3]; 3];
        let mut b = [0.0; 3];
        let mut tr = 0.0;
        for &f in init {
            let t = &terms[f];
            let j = scale(t.s, t.e);
            for i in 0..3 {
                for k in 0..3 {
                    a[i][k] += j[i] * j[k];
                }
                b[i] += j[i] * work.y[f];
            }
            tr += dot(j, j);
        }
        for (i, row) in a.iter_mut().enumerate() {
            row[i] += 1e-6 * tr;
        }
        matvec(&inv3(&a)?, b)
    };
    if !(norm(m) > 0.0) {
        return None;
    }
    // States: start with the init set as inliers for the first scale estimate.
    for &f in valid {
        work.state[f] = S_CAST; // placeholder "not yet inlier"
    }
    for &f in init {
        work.state[f] = S_INLIER;
    }
    // Without a sky / bounce model an attached-shadow frame's Jacobian is zero (skipped in
    // the Gauss-Newton sums: the same sums, bit for bit, without the frames that add 0).
    let sky_free = valid
        .iter()
        .all(|&f| terms[f].c == 0.0 && terms[f].d == 0.0);
    Some(FitStart {
        m,
        ymax,
        sigma_floor,
        sky_free,
    })
}

/// The robust fit's iterations from `start` (Gauss-Newton with Huber weights, the sample
/// states re-decided each iteration), then `fit_statistics`.
#[allow(clippy::too_many_arguments)]
fn fit_pixel_from(
    work: &mut PixelWork,
    valid: &[usize],
    start: &FitStart,
    terms: &[FrameTerm],
    up: V3,
    params: &FitParams,
    reject_bright: bool,
    pole_ridge: Option<(V3, f64)>,
) -> Option<PixelFit> {
    let FitStart {
        mut m,
        ymax,
        sigma_floor,
        sky_free,
    } = *start;
    let bright_sigmas = if reject_bright {
        params.bright_sigmas
    } else {
        f64::INFINITY
    };
    let mut converged = false;
    let mut sigma = sigma_floor;
    for _iter in 0..params.max_iter {
        // Residuals and robust scale from the current inliers. `m` is fixed in the
        // iteration: |m|, m.u and m.s_f are computed once (as `predict` and
        // `jacobian` would, so the arithmetic is the same).
        let mn = norm(m);
        // d|m|/dm, once per iteration (a division per frame and component was the
        // fit's most expensive line).
        let m_hat = scale(m, 1.0 / mn.max(1e-300));
        let mu = dot(m, up);
        work.tmp.clear();
        for &f in valid {
            let t = &terms[f];
            let ms = dot(m, t.s);
            work.ms[f] = ms;
            work.r[f] = work.y[f] - t.e * (ms.max(0.0) + mn * t.c + t.d * mu);
            if work.state[f] == S_INLIER {
                work.tmp.push(work.r[f].abs());
            }
        }
        sigma = (1.4826 * median_abs(&mut work.tmp)).max(sigma_floor);
        // Classify, then accumulate the Gauss-Newton system of the new inliers.
        let mut changed = false;
        let mut any_cast = false;
        if reject_bright {
            work.entry_state.copy_from_slice(&work.state);
        }
        for &f in valid {
            let t = &terms[f];
            let direct = t.e * work.ms[f].max(0.0);
            let r = work.r[f];
            let st = if direct > 0.0
                && r < -params.cast_sigmas * sigma
                && r < -params.cast_fraction * direct
            {
                any_cast = true;
                S_CAST
            } else if r > bright_sigmas * sigma {
                S_BRIGHT
            } else {
                S_INLIER
            };
            if st != work.state[f] {
                changed = true;
                work.state[f] = st;
            }
        }
        // Not in the joint irradiance rounds (`reject_bright` false there): runs grown from
        // their provisional fits took frames unevenly off the ends of the day and biased E
        // (bench, 40 deg N solstice: pixels without a cast shadow 4.10 -> 4.67 deg).
        if any_cast && reject_bright && grow_cast_runs(work, valid, terms, mn, mu, sigma, params) {
            // What changed is the states' net change over the iteration: the
            // classification can free a frame that the run growth then takes back
            // each time (`m` settled, the states unchanged), and counting that as a
            // change ran 13 % of the pixels of a 1 MP scene to `max_iter` (bench_outdoor
            // part 2: 127 638 of the 132 908 fits that did). Stopping them moved the
            // normals by < 0.1 deg at all but 22 of the 1 M pixels (at most 0.84 deg)
            // and cut the fit's CPU time by 10 %; the bench table is unchanged.
            changed = valid.iter().any(|&f| work.state[f] != work.entry_state[f]);
        }
        let mut a = [[0.0; 3]; 3];
        let mut b = [0.0; 3];
        let mut tr = 0.0;
        let mut lit = 0;
        let huber = 1.345 * sigma;
        for &f in valid {
            let t = &terms[f];
            let ms = work.ms[f];
            let r = work.r[f];
            if work.state[f] != S_INLIER {
                work.w[f] = 0.0;
                continue;
            }
            let w = if r.abs() <= huber {
                1.0
            } else {
                huber / r.abs()
            };
            work.w[f] = w;
            let litf = if ms > 0.0 {
                lit += 1;
                1.0
            } else {
                0.0
            };
            if sky_free && litf == 0.0 {
                continue; // j = 0: the frame adds nothing to the system
            }
            let mut j = [0.0; 3];
            for k in 0..3 {
                j[k] = t.e * (litf * t.s[k] + t.c * m_hat[k] + t.d * up[k]);
            }
            // The upper triangle only (the system is symmetric; mirrored below).
            for i in 0..3 {
                let wj = w * j[i];
                for k in i..3 {
                    a[i][k] += wj * j[k];
                }
                b[i] += wj * r;
            }
            tr += w * dot(j, j);
        }
        if lit < params.min_lit {
            return None;
        }
        for i in 1..3 {
            for k in 0..i {
                a[i][k] = a[k][i];
            }
        }
        for (i, row) in a.iter_mut().enumerate() {
            row[i] += 1e-9 * tr;
        }
        if let Some((pole, weight)) = pole_ridge {
            // Tikhonov on the component along the pole (toward 0): keeps the
            // valley of a near-great-circle path from drifting.
            let mp = dot(m, pole);
            for i in 0..3 {
                for k in 0..3 {
                    a[i][k] += weight * tr * pole[i] * pole[k];
                }
                b[i] -= weight * tr * mp * pole[i];
            }
        }
        let step = matvec(&inv3(&a)?, b);
        let mut m_new = add(m, step);
        // Keep the albedo positive: a step through the origin is halved.
        let mut tries = 0;
        while norm(m_new) < 0.05 * norm(m) && tries < 10 {
            m_new = add(m, scale(step, 0.5f64.powi(tries + 1)));
            tries += 1;
        }
        let small = norm(sub(m_new, m)) <= 1e-5 * norm(m);
        m = m_new;
        if small && !changed {
            converged = true;
            break;
        }
    }
    fit_statistics(work, valid, terms, up, m, sigma, converged, ymax, params)
}

/// A robust fit's result at `m`: residuals of the inliers (into `work.r`), their RSS and
/// scale, the sample counts and `J^T J`. `sigma`: the robust scale of the last iteration.
#[allow(clippy::too_many_arguments)]
fn fit_statistics(
    work: &mut PixelWork,
    valid: &[usize],
    terms: &[FrameTerm],
    up: V3,
    m: V3,
    sigma: f64,
    converged: bool,
    ymax: f64,
    params: &FitParams,
) -> Option<PixelFit> {
    let mut a = [[0.0; 3]; 3];
    let (mut rss, mut n_in, mut lit, mut cast, mut bright) = (0.0, 0usize, 0usize, 0usize, 0usize);
    let at = ModelPoint::new(m, up);
    for &f in valid {
        let t = &terms[f];
        match work.state[f] {
            S_INLIER => {
                let r = work.y[f] - at.predict(t);
                work.r[f] = r;
                rss += r * r;
                n_in += 1;
                if dot(m, t.s) > 0.0 {
                    lit += 1;
                }
                let j = at.jacobian(t, up);
                for i in 0..3 {
                    for k in 0..3 {
                        a[i][k] += j[i] * j[k];
                    }
                }
            }
            S_CAST => cast += 1,
            S_BRIGHT => bright += 1,
            _ => {}
        }
    }
    if lit < params.min_lit {
        return None;
    }
    let dof = n_in.saturating_sub(3);
    let sigma_px = if dof > 0 {
        (rss / dof as f64).sqrt()
    } else {
        sigma
    };
    Some(PixelFit {
        m,
        rss,
        sigma: sigma_px,
        n_inliers: n_in,
        lit,
        cast,
        bright,
        converged,
        normal_matrix: a,
        ymax,
    })
}

/// Whether `sqrt(lambda_min / lambda_max) >= min_condition` for the positive semi-definite
/// `a`, settled without its eigenvalues: `lambda_min / lambda_max >= 4 det / tr^3` (as
/// `lambda_2 lambda_3 <= (tr/2)^2` and `lambda_3 <= tr`). The bound is asked to clear
/// `min_condition^2` twice over, far beyond the rounding of `det` and of the eigenvalues,
/// so a `true` here is the eigenvalues' verdict; `false` (a weak or near-degenerate
/// path) leaves it to them. Saves most pixels' eigen-decomposition.
fn surely_conditioned(a: &M3, min_condition: f64) -> bool {
    let tr = a[0][0] + a[1][1] + a[2][2];
    let det = det3(a);
    det > 0.0 && tr > 0.0 && 4.0 * det >= 2.0 * min_condition * min_condition * tr.powi(3)
}

/// Extends each run of cast-shadow frames (`S_CAST`) into the neighbouring
/// inlier frames (in time order over `valid`) that are still shadow-like: far
/// below the model (`cast_grow_sigmas`, a penumbra) or dark, i.e. no brighter
/// than the model's sky-only part `E_f (|m| c_f + d_f m.u)` plus
/// `cast_dark_sigmas` sigma. Such a frame is equally an attached shadow of a
/// tilted normal or part of the occlusion; kept as an inlier it drags the
/// terminator onto the shadow's edge. `r` holds the residuals at `m` (norm
/// `mn`, `m . up = mu`). Returns whether any state changed.
#[allow(clippy::too_many_arguments)]
fn grow_cast_runs(
    work: &mut PixelWork,
    valid: &[usize],
    terms: &[FrameTerm],
    mn: f64,
    mu: f64,
    sigma: f64,
    params: &FitParams,
) -> bool {
    let grow = params.cast_grow_sigmas * sigma;
    let dark = params.cast_dark_sigmas * sigma;
    if !(grow.is_finite() || dark.is_finite()) {
        return false;
    }
    let shadow_like = |work: &PixelWork, f: usize| -> bool {
        let t = &terms[f];
        work.r[f] < -grow || (dark.is_finite() && work.y[f] - t.e * (mn * t.c + t.d * mu) < dark)
    };
    let mut changed = false;
    // A forward sweep carries runs later in time, a backward sweep earlier.
    for i in 1..valid.len() {
        let (prev, f) = (valid[i - 1], valid[i]);
        if work.state[prev] == S_CAST && work.state[f] == S_INLIER && shadow_like(work, f) {
            work.state[f] = S_CAST;
            changed = true;
        }
    }
    for i in (0..valid.len().saturating_sub(1)).rev() {
        let (next, f) = (valid[i + 1], valid[i]);
        if work.state[next] == S_CAST && work.state[f] == S_INLIER && shadow_like(work, f) {
            work.state[f] = S_CAST;
            changed = true;
        }
    }
    changed
}

/// Best RSS of the mirror hypothesis: start from the reflection of `m` about the
/// path plane, refit the albedo, then a few Gauss-Newton steps on the same
/// inlier frames, staying on the mirror's side of the plane.
fn mirror_rss(work: &PixelWork, terms: &[FrameTerm], up: V3, m: V3, pole: V3) -> (f64, V3) {
    let n = match normalize(m) {
        Some(n) => n,
        None => return (f64::INFINITY, m),
    };
    let side = dot(n, pole);
    let nm = sub(n, scale(pole, 2.0 * side));
    // The inlier frames, as an iterator (a vector per pixel was an allocation per pixel).
    let inl = || (0..terms.len()).filter(|&f| work.state[f] == S_INLIER);
    // Albedo for the fixed mirrored direction.
    let (mut num, mut den) = (0.0, 0.0);
    for f in inl() {
        let g = terms[f].e * shading(nm, &terms[f], up);
        num += g * work.y[f];
        den += g * g;
    }
    if !(den > 0.0) || !(num > 0.0) {
        return (f64::INFINITY, nm);
    }
    let mut mm = scale(nm, num / den);
    let rss_of = |mm: V3| -> f64 {
        let at = ModelPoint::new(mm, up);
        inl()
            .map(|f| {
                let r = work.y[f] - at.predict(&terms[f]);
                r * r
            })
            .sum()
    };
    let mut best = rss_of(mm);
    for _ in 0..5 {
        let mut a = [[0.0; 3]; 3];
        let mut b = [0.0; 3];
        let mut tr = 0.0;
        let at = ModelPoint::new(mm, up);
        for f in inl() {
            let j = at.jacobian(&terms[f], up);
            let r = work.y[f] - at.predict(&terms[f]);
            for i in 0..3 {
                for k in 0..3 {
                    a[i][k] += j[i] * j[k];
                }
                b[i] += j[i] * r;
            }
            tr += dot(j, j);
        }
        for (i, row) in a.iter_mut().enumerate() {
            row[i] += 1e-9 * tr;
        }
        let Some(ai) = inv3(&a) else { break };
        let cand = add(mm, matvec(&ai, b));
        // Stay on the mirror's side (or on the plane).
        let cand = if dot(cand, pole) * side > 0.0 {
            sub(cand, scale(pole, dot(cand, pole)))
        } else {
            cand
        };
        let r = rss_of(cand);
        if r < best {
            best = r;
            mm = cand;
        } else {
            break;
        }
    }
    (best, mm)
}

/// Gather one pixel's (reduced) samples into `work`: y_f = sum_c (I - ambient),
/// state = S_INLIER or S_INVALID. Returns whether any sample was excluded.
fn gather(input: &FitInput<'_>, p: usize, work: &mut PixelWork) -> bool {
    let (pixels, c) = (input.pixels, input.channels);
    let mut excluded = false;
    for f in 0..input.frames {
        let base = (f * pixels + p) * c;
        let mut y = 0.0;
        let mut ok = input.valid.is_none_or(|v| v[f * pixels + p]);
        for k in 0..c {
            let mut v = input.intensity[base + k] as f64;
            if let Some(amb) = input.ambient {
                let idx = if input.ambient_per_frame {
                    base + k
                } else {
                    p * c + k
                };
                v -= amb[idx] as f64;
            }
            if !v.is_finite() {
                ok = false;
            }
            y += v;
        }
        work.y[f] = y;
        work.state[f] = if ok { S_INLIER } else { S_INVALID };
        excluded |= !ok;
    }
    excluded
}

/// `a n_perp` of an ambiguous pixel by linear least squares in the path plane
/// (basis e1, e2), over the inlier frames lit according to the free fit `m`.
fn in_plane_fit(
    work: &PixelWork,
    terms: &[FrameTerm],
    up: V3,
    m: V3,
    pole: V3,
    e1: V3,
    e2: V3,
) -> V3 {
    let (mut a, mut b) = ([[0.0; 2]; 2], [0.0; 2]);
    let mn = norm(m);
    for (f, t) in terms.iter().enumerate() {
        if work.state[f] != S_INLIER || dot(m, t.s) <= 0.0 {
            continue;
        }
        // Sky terms of the free fit are kept fixed (they depend on |m| and m.u).
        let y = work.y[f] - t.e * (mn * t.c + t.d * dot(m, up));
        let j = [t.e * dot(t.s, e1), t.e * dot(t.s, e2)];
        for i in 0..2 {
            for k in 0..2 {
                a[i][k] += j[i] * j[k];
            }
            b[i] += j[i] * (y - t.e * dot(m, pole) * dot(t.s, pole));
        }
    }
    let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
    if !(det > 1e-12 * (a[0][0] + a[1][1]).powi(2)) {
        return sub(m, scale(pole, dot(m, pole)));
    }
    let u1 = (a[1][1] * b[0] - a[0][1] * b[1]) / det;
    let u2 = (a[0][0] * b[1] - a[1][0] * b[0]) / det;
    add(scale(e1, u1), scale(e2, u2))
}

/// Normal on one side (`sign`) of the path plane with the albedo fixed to
/// `albedo`: `n = m_perp/albedo + sign sqrt(1 - |m_perp|^2/albedo^2) pole`,
/// `m_perp` refined by damped Gauss-Newton (numerical Jacobian) over the inlier
/// frames. Returns (normal, rss, m_perp).
#[allow(clippy::too_many_arguments)]
fn candidate_fit(
    work: &PixelWork,
    terms: &[FrameTerm],
    up: V3,
    albedo: f64,
    sign: f64,
    m_perp0: V3,
    pole: V3,
    e1: V3,
    e2: V3,
) -> (V3, f64, V3) {
    let normal_of = |u: [f64; 2]| -> V3 {
        let mut ip = add(scale(e1, u[0]), scale(e2, u[1]));
        let mut r = norm(ip) / albedo;
        if r > 0.9999 {
            ip = scale(ip, 0.9999 / r);
            r = 0.9999;
        }
        add(
            scale(ip, 1.0 / albedo),
            scale(pole, sign * (1.0 - r * r).sqrt()),
        )
    };
    let inl: Vec<usize> = (0..terms.len())
        .filter(|&f| work.state[f] == S_INLIER)
        .collect();
    let resid = |u: [f64; 2], out: &mut Vec<f64>| {
        let n = normal_of(u);
        out.clear();
        for &f in &inl {
            out.push(work.y[f] - albedo * terms[f].e * shading(n, &terms[f], up));
        }
    };
    let mut u = [dot(m_perp0, e1), dot(m_perp0, e2)];
    let r0 = norm([u[0], u[1], 0.0]) / albedo;
    if r0 > 0.9999 {
        u = [u[0] * 0.9999 / r0, u[1] * 0.9999 / r0];
    }
    let (mut r, mut rp) = (Vec::new(), Vec::new());
    resid(u, &mut r);
    let mut rss: f64 = r.iter().map(|v| v * v).sum();
    let h = 1e-6 * albedo;
    let mut lambda = 1e-3;
    for _ in 0..8 {
        let mut jac = vec![[0.0; 2]; inl.len()];
        for k in 0..2 {
            let mut uk = u;
            uk[k] += h;
            resid(uk, &mut rp);
            for i in 0..inl.len() {
                jac[i][k] = (r[i] - rp[i]) / h; // d(prediction)/du
            }
        }
        let (mut a, mut b) = ([[0.0; 2]; 2], [0.0; 2]);
        for i in 0..inl.len() {
            for k in 0..2 {
                for l in 0..2 {
                    a[k][l] += jac[i][k] * jac[i][l];
                }
                b[k] += jac[i][k] * r[i];
            }
        }
        let mut improved = false;
        for _ in 0..4 {
            let (a00, a11) = (a[0][0] * (1.0 + lambda), a[1][1] * (1.0 + lambda));
            let det = a00 * a11 - a[0][1] * a[1][0];
            if !(det > 0.0) {
                break;
            }
            let du = [
                (a11 * b[0] - a[0][1] * b[1]) / det,
                (a00 * b[1] - a[1][0] * b[0]) / det,
            ];
            let un = [u[0] + du[0], u[1] + du[1]];
            resid(un, &mut rp);
            let rn: f64 = rp.iter().map(|v| v * v).sum();
            if rn < rss {
                u = un;
                std::mem::swap(&mut r, &mut rp);
                let gain = rss - rn;
                rss = rn;
                lambda = (lambda / 3.0).max(1e-9);
                improved = gain > 1e-12 * rss.max(1e-300);
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    (normal_of(u), rss, add(scale(e1, u[0]), scale(e2, u[1])))
}

/// Mode of the upper 30% of sorted values at resolution `sd` (smoothed
/// histogram). `|m_perp| = a sqrt(1 - n_p^2)` piles up just below `a` (its
/// density is singular there), so this estimates a uniform albedo `a`; upper
/// quantiles would be biased high by the noise.
fn upper_mode(sorted: &[f64], sd: f64) -> f64 {
    let n = sorted.len();
    let lo = sorted[((n - 1) as f64 * 0.7).round() as usize];
    let hi = sorted[n - 1];
    if !(hi > lo) {
        return hi;
    }
    let bin = sd.max((hi - lo) / 200.0).max(1e-12);
    let nb = (((hi - lo) / bin).ceil() as usize).clamp(1, 400);
    let bin = (hi - lo) / nb as f64;
    let mut hist = vec![0.0f64; nb + 2];
    for &x in sorted.iter().filter(|&&x| x >= lo) {
        let k = (((x - lo) / bin) as usize).min(nb - 1);
        hist[k + 1] += 1.0;
    }
    let mut best = (0usize, f64::MIN);
    for k in 1..=nb {
        let c = hist[k - 1] + 2.0 * hist[k] + hist[k + 1];
        if c > best.1 {
            best = (k - 1, c);
        }
    }
    lo + (best.0 as f64 + 0.5) * bin
}

/// Solve `(H + mu e e^T / |e|^2) x = b` (the scale of E is a gauge: `H e = 0`)
/// by Gaussian elimination with partial pivoting; `None` when singular.
fn solve_gauge_fixed(h: &[f64], b: &[f64], e: &[f64], n: usize) -> Option<Vec<f64>> {
    let tr: f64 = (0..n).map(|i| h[i * n + i]).sum::<f64>().max(1e-300);
    let mu = tr / n as f64;
    let e2: f64 = e.iter().map(|v| v * v).sum::<f64>().max(1e-300);
    let mut a = vec![0.0; n * (n + 1)];
    for i in 0..n {
        for j in 0..n {
            a[i * (n + 1) + j] = h[i * n + j] + mu * e[i] * e[j] / e2;
        }
        a[i * (n + 1) + i] += 1e-10 * mu;
        a[i * (n + 1) + n] = b[i];
    }
    let w = n + 1;
    for col in 0..n {
        let piv =
            (col..n).max_by(|&i, &j| a[i * w + col].abs().total_cmp(&a[j * w + col].abs()))?;
        if a[piv * w + col].abs() < 1e-14 * mu {
            return None;
        }
        if piv != col {
            for k in 0..w {
                a.swap(col * w + k, piv * w + k);
            }
        }
        for i in col + 1..n {
            let fct = a[i * w + col] / a[col * w + col];
            if fct != 0.0 {
                for k in col..w {
                    a[i * w + k] -= fct * a[col * w + k];
                }
            }
        }
    }
    let mut x = vec![0.0; n];
    for i in (0..n).rev() {
        let mut s = a[i * w + n];
        for k in i + 1..n {
            s -= a[i * w + k] * x[k];
        }
        x[i] = s / a[i * w + i];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// Pixels per parallel task of the per-pixel fits (lane groups of `fit_lanes`).
const LANE_CHUNK: usize = 256;

/// Below this path condition (`sqrt(lambda_min/lambda_max)` of the sun directions) a
/// given irradiance prior is kept rather than estimated (see [`fit_normals`]).
pub const IRRADIANCE_MIN_CONDITION: f64 = 0.1;

/// Thesis-free, robust per-pixel normals with joint per-frame irradiance (see module docs).
pub fn fit_normals(input: &FitInput<'_>, params: &FitParams) -> KernelResult<FitOutput> {
    let (frames, pixels, channels) = (input.frames, input.pixels, input.channels);
    if channels != 1 && channels != 3 {
        return Err(KernelError::InvalidInput(format!(
            "intensity: expected 1 or 3 channels, got {channels}"
        )));
    }
    check_len("intensity", input.intensity, frames * pixels * channels)?;
    check_len("sun_cam", input.sun, frames)?;
    check_sun(input.sun)?;
    if frames < params.min_lit.max(3) {
        return Err(KernelError::InvalidInput(format!(
            "intensity: need at least {} frames to fit a normal, got {frames}",
            params.min_lit.max(3)
        )));
    }
    if let Some(m) = input.mask {
        check_len("mask", m, pixels)?;
    }
    if let Some(v) = input.valid {
        check_len("valid", v, frames * pixels)?;
    }
    if let Some(v) = input.view {
        check_len("view", v, pixels * 3)?;
    }
    if let Some(a) = input.ambient {
        let n = if input.ambient_per_frame {
            frames * pixels * channels
        } else {
            pixels * channels
        };
        check_len("ambient", a, n)?;
    }
    if let Some(e) = input.irradiance {
        check_len("irradiance", e, frames)?;
        if e.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
            return Err(KernelError::InvalidInput(
                "irradiance: every value must be finite and > 0".into(),
            ));
        }
    }
    if let Some(s) = input.sky {
        check_len("sky_ratio", &s.ratio, frames)?;
        if s.ratio.iter().any(|x| !(x.is_finite() && *x >= 0.0)) {
            return Err(KernelError::InvalidInput(
                "sky_ratio: every value must be finite and >= 0".into(),
            ));
        }
        if (norm(s.up) - 1.0).abs() > 1e-3 {
            return Err(KernelError::InvalidInput(
                "up_cam: expected a unit vector".into(),
            ));
        }
        if !(0.0..=1.0).contains(&s.ground_albedo) {
            return Err(KernelError::InvalidInput(
                "ground_albedo: expected a value in [0, 1]".into(),
            ));
        }
    }
    match input.albedo_prior {
        AlbedoPrior::Map(m) => check_len("albedo_prior", m, pixels)?,
        AlbedoPrior::Scalar(a) if !(a.is_finite() && a > 0.0) => {
            return Err(KernelError::InvalidInput(format!(
                "albedo_prior: must be > 0, got {a}"
            )))
        }
        _ => {}
    }
    let path = path_geometry(input.sun)?;
    let up = input.sky.map_or([0.0; 3], |s| s.up);
    let in_mask = |p: usize| input.mask.is_none_or(|m| m[p]);

    let mut e: Vec<f64> = input.irradiance.map_or(vec![1.0; frames], |v| v.to_vec());
    let prior_mean = e.iter().sum::<f64>() / frames as f64;

    // Global scale floor for the robust scale before a noise estimate exists.
    let sample_pixels: Vec<usize> = {
        let masked: Vec<usize> = (0..pixels).filter(|&p| in_mask(p)).collect();
        let step = masked
            .len()
            .div_ceil(params.irradiance_sample.max(1))
            .max(1);
        masked.into_iter().step_by(step).collect()
    };
    if sample_pixels.is_empty() {
        return Err(KernelError::InvalidInput("mask: no pixel selected".into()));
    }
    let global_max = {
        let mut maxima: Vec<f64> = sample_pixels
            .par_iter()
            .map_init(
                || PixelWork::new(frames),
                |w, &p| {
                    gather(input, p, w);
                    (0..frames)
                        .filter(|&f| w.state[f] == S_INLIER)
                        .map(|f| w.y[f])
                        .fold(0.0, f64::max)
                },
            )
            .collect();
        quantile(&mut maxima, 0.99)
    };
    if !(global_max > 0.0) {
        return Err(KernelError::Degenerate(
            "intensity: no positive sample in the mask; nothing is lit".into(),
        ));
    }
    let mut noise = params.noise_sigma.unwrap_or(1e-3 * global_max);

    // Joint estimation of E on the subsample: the per-pixel fits given E, then a
    // Gauss-Newton step on E with the normals eliminated (variable projection;
    // a plain alternation crawls because the normals absorb most of a change in
    // E). The scale of E is a gauge, fixed by the convention below.
    let mut rounds = 0;
    // On a near-great-circle path (the equinox) a smooth change of E over the day is
    // partly taken up by the normals' component along the pole, which the data leave
    // free: on a realistic scene (sky residue, highlights, cast shadows) the joint
    // estimate then drifts from a good prior (bench_outdoor equinox lat 0: 53 -> 38 deg
    // MAE, coverage 0.44 -> 0.61 when the clear-sky prior is kept). A given prior is
    // therefore kept there; without one (a flat start, surely wrong) E is estimated.
    // `irradiance_estimated` says which happened.
    let do_estimate = params.estimate_irradiance
        && (input.irradiance.is_none() || path.condition >= IRRADIANCE_MIN_CONDITION);
    let iters = if do_estimate {
        params.irradiance_iters.max(1)
    } else {
        1
    };
    // Levenberg-Marquardt on E: the last accepted point (E, H, b, cost) and the damping.
    type LmPoint = (Vec<f64>, Vec<f64>, Vec<f64>, f64);
    let mut accepted: Option<LmPoint> = None;
    let mut lambda = 1e-3;
    let normalise = |e: &mut Vec<f64>| {
        // Scale convention: max E = 1 without a prior, the prior's mean with one.
        let s = match input.irradiance {
            Some(_) => prior_mean / (e.iter().sum::<f64>() / frames as f64),
            None => 1.0 / e.iter().cloned().fold(0.0, f64::max),
        };
        e.iter_mut().for_each(|v| *v *= s);
    };
    // A damped, bounded step from E along the reduced normal equations.
    let lm_step = |e: &[f64], h: &[f64], b: &[f64], lambda: f64| -> Option<(Vec<f64>, f64)> {
        let mut hd = h.to_vec();
        for f in 0..frames {
            hd[f * frames + f] += lambda * h[f * frames + f].max(1e-300);
        }
        let step = solve_gauge_fixed(&hd, b, e, frames)?;
        let mut out = e.to_vec();
        let mut change: f64 = 0.0;
        for f in 0..frames {
            // At most halve or double a frame's irradiance per step.
            let v = (e[f] + step[f]).clamp(0.5 * e[f], 2.0 * e[f]);
            change = change.max((v - e[f]).abs() / e[f].abs().max(1e-12));
            out[f] = v;
        }
        normalise(&mut out);
        Some((out, change))
    };
    let ridge = if do_estimate && path.condition < IRRADIANCE_MIN_CONDITION {
        Some((path.pole, 1e-4))
    } else {
        None
    };
    for round in 0..iters {
        let terms = frame_terms(input.sun, &e, input.sky);
        type Sample = (PixelFit, Vec<u8>, Vec<f64>, Vec<f64>);
        let mut fits: Vec<Option<Sample>> = vec![None; sample_pixels.len()];
        fits.par_chunks_mut(LANE_CHUNK)
            .zip(sample_pixels.par_chunks(LANE_CHUNK))
            .for_each(|(out, chunk)| {
                fit_lanes::fit_pixels(
                    chunk.len(),
                    &terms,
                    up,
                    noise,
                    params,
                    // No bright-outlier rejection while E is being estimated: a
                    // frame whose E is too low would otherwise reject its own evidence.
                    !do_estimate,
                    ridge,
                    |j, w| {
                        gather(input, chunk[j], w);
                        true
                    },
                    |job, fit| {
                        let w = job.work;
                        out[job.index] =
                            fit.map(|fit| (fit, w.state.clone(), w.w.clone(), w.y.clone()));
                    },
                );
            });
        let ok: Vec<&Sample> = fits.iter().flatten().collect();
        if params.noise_sigma.is_none() && !ok.is_empty() {
            let mut s: Vec<f64> = ok
                .iter()
                .filter(|x| x.0.n_inliers > 3)
                .map(|x| x.0.sigma)
                .collect();
            if !s.is_empty() {
                noise = quantile(&mut s, 0.5).max(1e-6 * global_max);
            }
        }
        rounds = round + 1;
        if !do_estimate || ok.is_empty() {
            break;
        }
        // Trap guard: a frame whose E is far off has most of its lit samples
        // rejected (as cast shadow or outliers) and so no say in the step. Where
        // fewer than half the model-lit samples of a frame are inliers, rescale
        // that frame by the median observed/predicted ratio and refit.
        {
            let mut ratios: Vec<Vec<f64>> = vec![Vec::new(); frames];
            let mut inl = vec![0usize; frames];
            for x in &ok {
                let (fit, state, y) = (&x.0, &x.1, &x.3);
                let at = ModelPoint::new(fit.m, up);
                for f in 0..frames {
                    if state[f] == S_INVALID {
                        continue;
                    }
                    let pred = at.predict(&terms[f]);
                    if terms[f].e * dot(fit.m, terms[f].s) > 0.1 * fit.ymax && pred > 0.0 {
                        ratios[f].push(y[f] / pred);
                        if state[f] == S_INLIER {
                            inl[f] += 1;
                        }
                    }
                }
            }
            let mut rescaled = false;
            for f in 0..frames {
                if ratios[f].len() >= 10 && 2 * inl[f] < ratios[f].len() {
                    let r = quantile(&mut ratios[f], 0.5);
                    if r.is_finite() && r > 0.0 {
                        e[f] *= r.clamp(0.05, 20.0);
                        rescaled = true;
                    }
                }
            }
            if rescaled {
                normalise(&mut e);
                accepted = None;
                continue;
            }
        }
        // Balance the normals: a large flat region (the ground) would otherwise
        // dominate, and one normal alone cannot separate E from the shading.
        // Each ~10 degree bin of normal directions gets the same total weight.
        let bins: Vec<usize> = ok
            .iter()
            .map(|x| {
                let n = normalize(x.0.m).unwrap_or([0.0, 0.0, 1.0]);
                let theta = n[2].clamp(-1.0, 1.0).acos();
                let phi = n[1].atan2(n[0]) + std::f64::consts::PI;
                let i = ((theta / std::f64::consts::PI * 18.0) as usize).min(17);
                let j = ((phi / (2.0 * std::f64::consts::PI) * 36.0) as usize).min(35);
                i * 36 + j
            })
            .collect();
        let mut counts = vec![0usize; 18 * 36];
        bins.iter().for_each(|&b| counts[b] += 1);
        let occupied = counts.iter().filter(|&&c| c > 0).count().max(1);
        let balance: Vec<f64> = bins
            .iter()
            .map(|&b| ok.len() as f64 / (occupied as f64 * counts[b] as f64))
            .collect();
        let cost: f64 = ok
            .iter()
            .zip(&balance)
            .map(|(x, wb)| wb * x.0.rss)
            .sum::<f64>();
        if let Some((e_acc, h_acc, b_acc, cost_acc)) = &accepted {
            if cost > cost_acc * (1.0 + 1e-12) {
                // Rejected: more damping from the accepted point.
                lambda *= 10.0;
                if lambda > 1e8 {
                    e = e_acc.clone();
                    break;
                }
                match lm_step(e_acc, h_acc, b_acc, lambda) {
                    // Converged: the damped step from the accepted point has shrunk
                    // below the tolerance on E (the test an accepted step passes)
                    // without lowering the robust cost (piecewise in E: samples change
                    // class), so the accepted point is the minimum to that precision.
                    // Without this test the loop ran to the round cap raising the
                    // damping (1 MP bench: 14-15 rounds, the last 4-5 on steps below
                    // 1e-4). A looser 1e-3 saves 2-3 rounds more but moved the 96-px
                    // bench's lat 65 solstice MAE by 0.25 deg.
                    Some((_, change)) if change < params.irradiance_tol => {
                        e = e_acc.clone();
                        break;
                    }
                    Some((e_new, _)) => e = e_new,
                    None => {
                        e = e_acc.clone();
                        break;
                    }
                }
                continue;
            }
        }
        lambda = (lambda / 3.0).max(1e-7);
        // Reduced normal equations H dE = b. Partial sums over fixed chunks of
        // pixels, added in chunk order: rayon's fold/reduce tree depends on work
        // stealing, and its different summation order flipped thresholds in a few
        // pixels from one run to the next.
        const REDUCE_CHUNK: usize = 512;
        let partials: Vec<(Vec<f64>, Vec<f64>)> = ok
            .par_chunks(REDUCE_CHUNK)
            .zip(balance.par_chunks(REDUCE_CHUNK))
            .map(|(xs, wbs)| {
                let mut h = vec![0.0; frames * frames];
                let mut b = vec![0.0; frames];
                for (x, wb) in xs.iter().zip(wbs).filter(|(x, _)| x.0.lit > params.min_lit) {
                    let (fit, state, hw, y) = (&x.0, &x.1, &x.2, &x.3);
                    let inv_var = wb / fit.sigma.max(noise).powi(2);
                    let inl: Vec<usize> = (0..frames).filter(|&f| state[f] == S_INLIER).collect();
                    let mut a = [[0.0; 3]; 3];
                    let mut tr = 0.0;
                    let mut js = Vec::with_capacity(inl.len());
                    let at = ModelPoint::new(fit.m, up);
                    for &f in &inl {
                        let t = &terms[f];
                        let j = at.jacobian(t, up);
                        let wf = hw[f] * inv_var;
                        for i in 0..3 {
                            for k in 0..3 {
                                a[i][k] += wf * j[i] * j[k];
                            }
                        }
                        tr += wf * dot(j, j);
                        let g = at.predict(t) / t.e;
                        let r = y[f] - at.predict(t);
                        h[f * frames + f] += wf * g * g;
                        b[f] += wf * g * r;
                        js.push(scale(j, wf * g));
                    }
                    for (i, row) in a.iter_mut().enumerate() {
                        row[i] += 1e-9 * tr;
                    }
                    if let Some(ai) = inv3(&a) {
                        let aj: Vec<V3> = js.iter().map(|u| matvec(&ai, *u)).collect();
                        for (x1, &f) in inl.iter().enumerate() {
                            for (x2, &g) in inl.iter().enumerate() {
                                h[f * frames + g] -= dot(js[x1], aj[x2]);
                            }
                        }
                    }
                }
                (h, b)
            })
            .collect();
        let mut h = vec![0.0; frames * frames];
        let mut b = vec![0.0; frames];
        for (hp, bp) in &partials {
            h.iter_mut().zip(hp).for_each(|(a, v)| *a += v);
            b.iter_mut().zip(bp).for_each(|(a, v)| *a += v);
        }
        let Some((e_new, change)) = lm_step(&e, &h, &b, lambda) else {
            break;
        };
        accepted = Some((e.clone(), h, b, cost));
        if change < params.irradiance_tol {
            break;
        }
        e = e_new;
        if round + 1 == iters {
            // Out of rounds: the last step is untested; keep the accepted point.
            e = accepted.as_ref().unwrap().0.clone();
        }
    }

    // Full pass with the final E.
    let terms = frame_terms(input.sun, &e, input.sky);
    let pole = path.pole;
    struct Px {
        m: V3,
        ambiguous: bool,
        flags: u16,
        unc: f64,
        /// The unit normal's weak axis and the sd across it [deg] (unique fits).
        weak: V3,
        unc_strong: f64,
        cov_perp: [[f64; 2]; 2],
        rms: f64,
        lit: u16,
        ok: bool,
        /// Ambiguous pixels: `a n_perp` refitted in the path plane (the free
        /// fit's component along a weak direction leaks into its projection).
        m_perp: V3,
    }
    let e1 = {
        // An in-plane basis for the ambiguous candidates' covariance.
        let a = if pole[0].abs() < 0.9 {
            [1.0, 0.0, 0.0]
        } else {
            [0.0, 1.0, 0.0]
        };
        normalize(sub(a, scale(pole, dot(a, pole)))).unwrap()
    };
    let e2 = cross(pole, e1);
    // Per-frame sample states of each pixel's fit (inlier / cast / bright / invalid), pixel
    // by pixel in one buffer: a vector per pixel was a million allocations at 1 MP (and
    // ~56 bytes a pixel, against `frames` here).
    let mut states = vec![S_INVALID; pixels * frames];
    let px_empty = |p: usize| Px {
        m: [f64::NAN; 3],
        ambiguous: false,
        flags: if in_mask(p) {
            0
        } else {
            fit_flags::OUTSIDE_MASK
        },
        unc: f64::NAN,
        weak: [f64::NAN; 3],
        unc_strong: f64::NAN,
        cov_perp: [[f64::NAN; 2]; 2],
        rms: f64::NAN,
        lit: 0,
        ok: false,
        m_perp: [f64::NAN; 3],
    };
    // One pixel's verdicts from its fit; `w` holds its samples and the fit's sample states.
    let finish_pixel =
        |p: usize, w: &mut PixelWork, fit: Option<PixelFit>, px_states: &mut [u8]| -> Px {
            let mut px = px_empty(p);
            // (the samples `gather` excluded keep S_INVALID through the fit)
            if w.state.contains(&S_INVALID) {
                px.flags |= fit_flags::INVALID_SAMPLES;
            }
            let Some(fit) = fit else {
                px.flags |= fit_flags::TOO_FEW_LIT;
                return px;
            };
            px.ok = true;
            px_states.copy_from_slice(&w.state);
            px.m = fit.m;
            px.lit = fit.lit.min(u16::MAX as usize) as u16;
            px.rms = (fit.rss / fit.n_inliers.max(1) as f64).sqrt();
            if fit.cast > 0 {
                px.flags |= fit_flags::CAST_SHADOW;
            }
            if fit.bright > 0 {
                px.flags |= fit_flags::BRIGHT_OUTLIER;
            }
            if !fit.converged {
                px.flags |= fit_flags::NOT_CONVERGED;
            }
            let sig0 = fit.sigma.max(noise);
            if fit.ymax < params.low_signal * sig0 {
                px.flags |= fit_flags::LOW_SIGNAL;
            }
            let sig = sig0.hypot(params.model_error * fit.ymax);
            // Conditioning of the lit sun directions.
            let mut sdir = [[0.0; 3]; 3];
            for f in 0..frames {
                let t = &terms[f];
                if w.state[f] == S_INLIER && dot(fit.m, t.s) > 0.0 {
                    for i in 0..3 {
                        for k in 0..3 {
                            sdir[i][k] += t.e * t.e * t.s[i] * t.s[k];
                        }
                    }
                }
            }
            let ill_conditioned = !surely_conditioned(&sdir, params.min_condition) && {
                let sv = sym3_eigenvalues(&sdir);
                let kappa = (sv[0].max(0.0) / sv[2].max(1e-300)).sqrt();
                kappa < params.min_condition
            };
            // Mirror test (likelihood ratio with the same inlier frames).
            let (rss_m, m_mirror) = mirror_rss(w, &terms, up, fit.m, pole);
            let mirror_direct = (0..frames)
                .filter(|&f| w.state[f] == S_INLIER && dot(m_mirror, terms[f].s) > 0.0)
                .count();
            let mirror_rss_close = rss_m - fit.rss < params.ambiguity_chi2 * sig * sig;
            // A bounce-only mirror of a level reading (the ground and its texture; an
            // object's underside reads up-ish but not level, and keeps the usual
            // candidates) that the camera could see (one facing away is no reading).
            let bounce_only = mirror_direct < params.mirror_min_direct
                && dot(fit.m, up) >= MIRROR_LEVEL_COS * norm(fit.m)
                && dot(m_mirror, view_ray(input.view, p)) < 0.0;
            let mirror_fits = mirror_rss_close && !bounce_only;
            let a = norm(fit.m);
            let n = scale(fit.m, 1.0 / a);
            let mut reg = fit.normal_matrix;
            let tr = reg[0][0] + reg[1][1] + reg[2][2];
            for (i, row) in reg.iter_mut().enumerate() {
                row[i] += 1e-12 * tr;
            }
            if let Some(ai) = inv3(&reg) {
                // Cov of n = P Cov_m P / a^2, P = I - n n^T.
                let mut proj = [[0.0; 3]; 3];
                for i in 0..3 {
                    for k in 0..3 {
                        proj[i][k] = if i == k { 1.0 } else { 0.0 } - n[i] * n[k];
                    }
                }
                let mut cov = [[0.0; 3]; 3];
                for i in 0..3 {
                    for k in 0..3 {
                        let mut s = 0.0;
                        for u in 0..3 {
                            for v in 0..3 {
                                s += proj[i][u] * ai[u][v] * proj[v][k];
                            }
                        }
                        cov[i][k] = s * sig * sig / (a * a);
                    }
                }
                let vals = sym3_eigenvalues(&cov);
                px.unc = vals[2]
                    .max(0.0)
                    .sqrt()
                    .min(std::f64::consts::PI)
                    .to_degrees();
                px.unc_strong = vals[1]
                    .max(0.0)
                    .sqrt()
                    .min(std::f64::consts::PI)
                    .to_degrees();
                px.weak = top_eigenvector(&cov, vals[2], n);
            } else {
                px.unc = 180.0;
            }
            // Ambiguous: the path's directions are too close to a plane, or the
            // mirror image fits as well -- unless it is within the uncertainty
            // of the fit itself (normal near the path plane: both are right).
            let mirror_angle = (2.0 * dot(n, pole).abs().min(1.0).asin()).to_degrees();
            let close = mirror_angle <= (3.0 * px.unc).max(2.0);
            px.ambiguous = ill_conditioned || (mirror_fits && !close);
            if mirror_rss_close && !mirror_fits && !close && !px.ambiguous {
                px.flags |= fit_flags::BOUNCE_MIRROR;
            }
            if px.ambiguous {
                px.m_perp = in_plane_fit(w, &terms, up, fit.m, pole, e1, e2);
            }
            // Conditional covariance of the in-plane part (p-component fixed).
            let b = [e1, e2];
            let mut a2 = [[0.0; 2]; 2];
            for i in 0..2 {
                for k in 0..2 {
                    a2[i][k] = dot(b[i], matvec(&fit.normal_matrix, b[k]));
                }
            }
            let det = a2[0][0] * a2[1][1] - a2[0][1] * a2[1][0];
            if det > 0.0 {
                let s2 = sig * sig / det;
                px.cov_perp = [
                    [a2[1][1] * s2, -a2[0][1] * s2],
                    [-a2[1][0] * s2, a2[0][0] * s2],
                ];
            }
            px
        };
    let mut pxs: Vec<Px> = (0..pixels).map(px_empty).collect();
    pxs.par_chunks_mut(LANE_CHUNK)
        .zip(states.par_chunks_mut(LANE_CHUNK * frames))
        .enumerate()
        .for_each(|(c, (px_out, st_out))| {
            let p0 = c * LANE_CHUNK;
            fit_lanes::fit_pixels(
                px_out.len(),
                &terms,
                up,
                noise,
                params,
                true,
                None,
                |j, w| {
                    let inside = in_mask(p0 + j);
                    if inside {
                        gather(input, p0 + j, w);
                    }
                    inside
                },
                |job, fit| {
                    let j = job.index;
                    let px_states = &mut st_out[j * frames..(j + 1) * frames];
                    px_out[j] = finish_pixel(p0 + j, job.work, fit, px_states);
                },
            );
        });

    // Albedo prior for ambiguous pixels: with enough unique pixels, the median
    // albedo of the unique, well-determined pixels in the surrounding blocks
    // (piecewise-constant albedo), else one value for the object.
    let unique_ok = |x: &Px| x.ok && !x.ambiguous && x.unc <= params.max_uncertainty_deg;
    let n_ok = pxs.iter().filter(|x| x.ok).count();
    let n_unique = pxs.iter().filter(|x| unique_ok(x)).count();
    let use_unique = n_unique >= 50 && n_unique * 10 >= n_ok;
    const BLOCK: usize = 16;
    let local_prior: Option<(usize, usize, Vec<f64>)> = if use_unique
        && input.width > 0
        && pixels % input.width == 0
        && matches!(input.albedo_prior, AlbedoPrior::Estimate)
    {
        let (w, h) = (input.width, pixels / input.width);
        let (bw, bh) = (w.div_ceil(BLOCK), h.div_ceil(BLOCK));
        let mut vals: Vec<Vec<f64>> = vec![Vec::new(); bw * bh];
        for (p, x) in pxs.iter().enumerate() {
            if unique_ok(x) {
                vals[(p / w / BLOCK) * bw + (p % w) / BLOCK].push(norm(x.m));
            }
        }
        let med: Vec<f64> = vals
            .iter_mut()
            .map(|v| {
                if v.len() >= 4 {
                    quantile(v, 0.5)
                } else {
                    f64::NAN
                }
            })
            .collect();
        Some((bw, bh, med))
    } else {
        None
    };
    let local_prior_at = |p: usize| -> f64 {
        let Some((bw, bh, med)) = &local_prior else {
            return f64::NAN;
        };
        let w = input.width;
        let (bx, by) = ((p % w) / BLOCK, (p / w) / BLOCK);
        // The pixel's block, else the median of the nearest ring that has data.
        if med[by * bw + bx].is_finite() {
            return med[by * bw + bx];
        }
        for r in 1..(*bw).max(*bh) as isize {
            let mut ring = Vec::new();
            for dy in -r..=r {
                for dx in -r..=r {
                    if dx.abs() != r && dy.abs() != r {
                        continue;
                    }
                    let (x, y) = (bx as isize + dx, by as isize + dy);
                    if x >= 0 && y >= 0 && (x as usize) < *bw && (y as usize) < *bh {
                        let v = med[y as usize * bw + x as usize];
                        if v.is_finite() {
                            ring.push(v);
                        }
                    }
                }
            }
            if !ring.is_empty() {
                return quantile(&mut ring, 0.5);
            }
        }
        f64::NAN
    };
    let prior_scalar = match input.albedo_prior {
        AlbedoPrior::Scalar(a) => a,
        AlbedoPrior::Map(_) => f64::NAN,
        AlbedoPrior::Estimate if use_unique => {
            let mut v: Vec<f64> = pxs
                .iter()
                .filter(|x| unique_ok(x))
                .map(|x| norm(x.m))
                .collect();
            quantile(&mut v, 0.5)
        }
        AlbedoPrior::Estimate => {
            // The best-determined half of the ambiguous pixels (by the in-plane
            // covariance): the upper quantiles of noisy magnitudes are biased high.
            let cands: Vec<(f64, f64)> = pxs
                .iter()
                .filter(|x| x.ok && x.ambiguous)
                .map(|x| (norm(x.m_perp), (x.cov_perp[0][0] + x.cov_perp[1][1]).sqrt()))
                .filter(|v| v.0.is_finite() && v.1.is_finite())
                .collect();
            let mut sd: Vec<f64> = cands.iter().map(|c| c.1).collect();
            let sd_med = quantile(&mut sd, 0.5);
            let mut v: Vec<f64> = cands
                .iter()
                .filter(|c| c.1 <= sd_med)
                .map(|c| c.0)
                .collect();
            if v.is_empty() {
                f64::NAN
            } else {
                v.sort_by(|a, b| a.total_cmp(b));
                let n = v.len();
                let lo = ((n - 1) as f64 * params.kd_quantiles.0).round() as usize;
                let hi = (((n - 1) as f64 * params.kd_quantiles.1).round() as usize).max(lo);
                let upper = v[lo..=hi].iter().sum::<f64>() / (hi - lo + 1) as f64;
                upper_mode(&v, sd_med).min(upper)
            }
        }
    };

    let mut out = FitOutput {
        normals: vec![f32::NAN; pixels * 3],
        albedo: vec![f32::NAN; pixels * channels],
        uncertainty_deg: vec![f32::NAN; pixels],
        weak_axis: vec![f32::NAN; pixels * 3],
        strong_uncertainty_deg: vec![f32::NAN; pixels],
        lit_count: vec![0; pixels],
        n1: vec![f32::NAN; pixels * 3],
        n2: vec![f32::NAN; pixels * 3],
        ambiguous: vec![false; pixels],
        flags: vec![0; pixels],
        residual_rms: vec![f32::NAN; pixels],
        confidence: vec![0.0; pixels],
        evidence: vec![f32::NAN; pixels],
        irradiance: e.clone(),
        irradiance_estimated: do_estimate,
        irradiance_rounds: rounds,
        noise_sigma: noise,
        albedo_prior: prior_scalar,
        path,
    };
    out.normals
        .par_chunks_mut(3)
        .zip(out.n1.par_chunks_mut(3))
        .zip(out.n2.par_chunks_mut(3))
        .zip(out.albedo.par_chunks_mut(channels))
        .zip(out.uncertainty_deg.par_iter_mut())
        .zip(out.lit_count.par_iter_mut())
        .zip(out.ambiguous.par_iter_mut())
        .zip(out.flags.par_iter_mut())
        .zip(out.residual_rms.par_iter_mut())
        .zip(out.confidence.par_iter_mut())
        .zip(out.evidence.par_iter_mut())
        .zip(out.weak_axis.par_chunks_mut(3))
        .zip(out.strong_uncertainty_deg.par_iter_mut())
        .enumerate()
        .for_each(
            |(
                p,
                ((((((((((((nrm, o1), o2), alb), unc), lc), amb), fl), rms), conf), evid), wk), us),
            )| {
                let px = &pxs[p];
                let px_states = &states[p * frames..(p + 1) * frames];
                *fl = px.flags;
                if !px.ok {
                    return;
                }
                *lc = px.lit;
                *rms = px.rms as f32;
                let ray = view_ray(input.view, p);
                let a = norm(px.m);
                let n_fit = scale(px.m, 1.0 / a);
                let mut chosen;
                let mut uncertainty = px.unc;
                let (mut c1, mut c2);
                if px.ambiguous {
                    let prior = match input.albedo_prior {
                        AlbedoPrior::Map(m) => m[p] as f64,
                        _ => {
                            let local = local_prior_at(p);
                            if local.is_finite() {
                                local
                            } else {
                                prior_scalar
                            }
                        }
                    };
                    if !(prior.is_finite() && prior > 0.0) {
                        *fl |= fit_flags::TOO_FEW_LIT;
                        return;
                    }
                    *fl |= fit_flags::AMBIGUOUS | fit_flags::ALBEDO_FROM_PRIOR;
                    // Two candidates, each fitted with the albedo fixed to the prior
                    // on its own side of the path plane; the better one is `normals`.
                    let mut wk = PixelWork::new(frames);
                    gather(input, p, &mut wk);
                    wk.state.copy_from_slice(px_states);
                    let plus = candidate_fit(&wk, &terms, up, prior, 1.0, px.m_perp, pole, e1, e2);
                    let minus =
                        candidate_fit(&wk, &terms, up, prior, -1.0, px.m_perp, pole, e1, e2);
                    let m_perp = scale(add(plus.2, minus.2), 0.5);
                    let r = norm(m_perp) / prior;
                    let np = if r >= 1.0 { 0.0 } else { (1.0 - r * r).sqrt() };
                    if r >= 0.999 {
                        *fl |= fit_flags::PRIOR_EXCEEDED;
                    }
                    c1 = plus.0;
                    c2 = minus.0;
                    chosen = if plus.1 <= minus.1 { c1 } else { c2 };
                    let sig2 = noise.max(px.rms).powi(2).max(1e-300);
                    *evid = ((minus.1 - plus.1) / sig2) as f32;
                    // Uncertainty given the prior: propagate the in-plane covariance
                    // through n = m_perp/a0 + sqrt(1 - |m_perp|^2/a0^2) pole.
                    let npf = np.max(0.05);
                    let mp = [dot(m_perp, e1), dot(m_perp, e2)];
                    let mut jac = [[0.0; 2]; 3]; // dn/d(mp) in 3D
                    for k in 0..2 {
                        let bk = if k == 0 { e1 } else { e2 };
                        for i in 0..3 {
                            jac[i][k] = bk[i] / prior - pole[i] * mp[k] / (prior * prior * npf);
                        }
                    }
                    let mut cov = [[0.0; 3]; 3];
                    for i in 0..3 {
                        for k in 0..3 {
                            let mut s = 0.0;
                            for u in 0..2 {
                                for v in 0..2 {
                                    s += jac[i][u] * px.cov_perp[u][v] * jac[k][v];
                                }
                            }
                            cov[i][k] = s;
                        }
                    }
                    let vals = sym3_eigenvalues(&cov);
                    uncertainty = if vals[2].is_finite() {
                        vals[2]
                            .max(0.0)
                            .sqrt()
                            .min(std::f64::consts::PI)
                            .to_degrees()
                    } else {
                        180.0
                    };
                    // Visibility: a candidate facing away from the camera is impossible.
                    let away1 = dot(c1, ray) > FACING_AWAY_COS;
                    let away2 = dot(c2, ray) > FACING_AWAY_COS;
                    if away1 && away2 {
                        *fl |= fit_flags::FACING_AWAY;
                        return;
                    } else if away1 || away2 {
                        chosen = if away1 { c2 } else { c1 };
                        *fl &= !fit_flags::AMBIGUOUS;
                        *fl |= fit_flags::RESOLVED_BY_VISIBILITY;
                        c1 = chosen;
                        c2 = chosen;
                    } else {
                        *amb = true;
                    }
                } else {
                    chosen = n_fit;
                    if dot(chosen, ray) > FACING_AWAY_COS {
                        *fl |= fit_flags::FACING_AWAY;
                        return;
                    }
                    c1 = chosen;
                    c2 = chosen;
                }
                if uncertainty > params.max_uncertainty_deg {
                    *fl |= fit_flags::ILL_CONDITIONED;
                }
                if !(uncertainty <= params.nan_uncertainty_deg) {
                    *amb = false;
                    return;
                }
                // Per-channel albedo by least squares for the chosen normal, over
                // the fit's inlier frames (cast shadows and outliers excluded).
                let (mut den, mut num) = (0.0, [0.0f64; 3]);
                for f in 0..frames {
                    if px_states[f] != S_INLIER {
                        continue;
                    }
                    let t = &terms[f];
                    let g = t.e * shading(chosen, t, up);
                    den += g * g;
                    let base = (f * pixels + p) * channels;
                    for k in 0..channels {
                        let mut v = input.intensity[base + k] as f64;
                        if let Some(amb_arr) = input.ambient {
                            let idx = if input.ambient_per_frame {
                                base + k
                            } else {
                                p * channels + k
                            };
                            v -= amb_arr[idx] as f64;
                        }
                        num[k] += g * v;
                    }
                }
                if !(den > 0.0) {
                    *fl |= fit_flags::TOO_FEW_LIT;
                    *amb = false;
                    return;
                }
                for k in 0..channels {
                    alb[k] = (num[k] / den) as f32;
                }
                for k in 0..3 {
                    nrm[k] = chosen[k] as f32;
                    o1[k] = c1[k] as f32;
                    o2[k] = c2[k] as f32;
                }
                *unc = uncertainty as f32;
                if !px.ambiguous && !*amb {
                    for k in 0..3 {
                        wk[k] = px.weak[k] as f32;
                    }
                    *us = px.unc_strong as f32;
                }
                let mut cf = 1.0 / (1.0 + (uncertainty / 5.0).powi(2));
                if *amb {
                    cf *= 0.5;
                }
                *conf = cf as f32;
            },
        );
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tests that set `fit_lanes::ISA_CAP` run one at a time.
    static ISA_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

    /// A clear day's relative sun irradiance over `frames` frames: 1 at noon, 0.5 at
    /// the ends (air mass), as a parabola in time.
    fn air_mass_day(frames: usize) -> Vec<f64> {
        (0..frames)
            .map(|i| {
                let t = i as f64 / (frames - 1) as f64 * 2.0 - 1.0;
                1.0 - 0.5 * t * t
            })
            .collect()
    }

    /// A single-channel fit input over a `width`-wide sphere image, with no view,
    /// ambient, sky or valid-sample arrays.
    fn sphere_input<'a>(
        img: &'a [f32],
        sun: &'a [V3],
        mask: &'a [bool],
        width: usize,
        irradiance: Option<&'a [f64]>,
        albedo_prior: AlbedoPrior<'a>,
    ) -> FitInput<'a> {
        FitInput {
            intensity: img,
            frames: sun.len(),
            pixels: mask.len(),
            channels: 1,
            sun,
            irradiance,
            mask: Some(mask),
            valid: None,
            view: None,
            ambient: None,
            ambient_per_frame: false,
            sky: None,
            albedo_prior,
            width,
        }
    }

    /// Sun directions of one day at declination `delta` seen by a camera looking
    /// north at latitude 40 (x east, y down, z north), hour angles -h..h [rad].
    fn daily_path(delta: f64, h: f64, frames: usize) -> Vec<V3> {
        let lat = 40f64.to_radians();
        // North celestial pole and the noon direction on the equator.
        let north = [0.0, -lat.sin(), lat.cos()];
        let a = [0.0, -lat.cos(), -lat.sin()];
        let west = [-1.0, 0.0, 0.0];
        (0..frames)
            .map(|i| {
                let t = -h + 2.0 * h * i as f64 / (frames - 1) as f64;
                let inplane = add(scale(a, t.cos()), scale(west, t.sin()));
                normalize(add(scale(inplane, delta.cos()), scale(north, delta.sin()))).unwrap()
            })
            .collect()
    }

    /// Hemisphere normals facing the camera (n_z < 0) on a grid.
    fn sphere_normals(size: usize) -> (Vec<V3>, Vec<bool>) {
        let mut n = Vec::new();
        let mut mask = Vec::new();
        for i in 0..size {
            for j in 0..size {
                let x = (j as f64 + 0.5) / size as f64 * 2.0 - 1.0;
                let y = (i as f64 + 0.5) / size as f64 * 2.0 - 1.0;
                let r2 = x * x + y * y;
                if r2 < 0.9 {
                    n.push([x, y, -(1.0 - r2).sqrt()]);
                    mask.push(true);
                } else {
                    n.push([f64::NAN; 3]);
                    mask.push(false);
                }
            }
        }
        (n, mask)
    }

    fn render(normals: &[V3], mask: &[bool], sun: &[V3], e: &[f64], albedo: f64) -> Vec<f32> {
        let p = normals.len();
        let mut out = vec![0.0f32; sun.len() * p];
        for (f, s) in sun.iter().enumerate() {
            for i in 0..p {
                if mask[i] {
                    out[f * p + i] = (albedo * e[f] * dot(normals[i], *s).max(0.0)) as f32;
                }
            }
        }
        out
    }

    fn mean_angle_deg(est: &[f32], truth: &[V3], mask: &[bool]) -> (f64, usize) {
        let (mut s, mut n) = (0.0, 0);
        for i in 0..truth.len() {
            if !mask[i] || !est[3 * i].is_finite() {
                continue;
            }
            let e = [
                est[3 * i] as f64,
                est[3 * i + 1] as f64,
                est[3 * i + 2] as f64,
            ];
            s += angle_between(e, truth[i]).to_degrees();
            n += 1;
        }
        (s / n.max(1) as f64, n)
    }

    #[test]
    fn eigen_of_diagonal_and_rotated() {
        let a = [[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 5.0]];
        let (vals, vecs) = sym3_eigen(&a);
        assert_eq!(sym3_eigenvalues(&a), vals);
        assert!(
            (vals[0] - 1.0).abs() < 1e-12
                && (vals[1] - 3.0).abs() < 1e-12
                && (vals[2] - 5.0).abs() < 1e-12
        );
        for (k, v) in vecs.iter().enumerate() {
            let av = matvec(&a, *v);
            for i in 0..3 {
                assert!((av[i] - vals[k] * v[i]).abs() < 1e-10);
            }
        }
    }

    #[test]
    fn conditioning_bound_agrees_with_the_eigenvalues() {
        // Sums of e^2 s s^T (the fit's matrix) over random directions, from a near plane
        // to 3D: where the bound says "conditioned", the eigenvalues must say so too, and
        // it must say so for most well-spread sets (else it saves nothing).
        let mut seed = 3u64;
        let mut uniform = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let (mut claimed, mut conditioned) = (0, 0);
        for trial in 0..20000 {
            let flat = [1.0, 0.3, 0.1, 0.03, 0.01, 0.001][trial % 6];
            let mut a = [[0.0; 3]; 3];
            for _ in 0..(3 + trial % 20) {
                let s = normalize([uniform(), uniform(), flat * uniform()]).unwrap();
                let e = 0.5 + uniform();
                for i in 0..3 {
                    for k in 0..3 {
                        a[i][k] += e * e * s[i] * s[k];
                    }
                }
            }
            let v = sym3_eigenvalues(&a);
            let kappa = (v[0].max(0.0) / v[2].max(1e-300)).sqrt();
            let ok = kappa >= 0.02;
            if surely_conditioned(&a, 0.02) {
                assert!(ok, "bound claimed kappa >= 0.02, eigenvalues {v:?}");
                claimed += 1;
            }
            conditioned += ok as usize;
        }
        assert!(
            claimed * 10 >= conditioned * 8,
            "{claimed} of {conditioned}"
        );
    }

    #[test]
    fn path_pole_and_declination() {
        let sun = daily_path(23.4f64.to_radians(), 1.2, 20);
        let g = path_geometry(&sun).unwrap();
        // The sun moves westward: the right-hand axis is the south celestial pole.
        let lat = 40f64.to_radians();
        let south = [0.0, lat.sin(), -lat.cos()];
        assert!(
            angle_between(g.pole, south).to_degrees() < 1e-6,
            "{:?}",
            g.pole
        );
        // p . s = sin(-delta) for the south pole.
        assert!(
            (g.offset.to_degrees() + 23.4).abs() < 1e-6,
            "{}",
            g.offset.to_degrees()
        );
        assert!(g.spread < 1e-9);
    }

    #[test]
    fn thesis_exact_on_noise_free_uniform_albedo() {
        // Noise-free, constant irradiance: the peak construction is exact up to the
        // quadratic's vertex error; 48 frames over 150 degrees -> error < 1 deg.
        let sun = daily_path(20f64.to_radians(), 75f64.to_radians(), 48);
        let (normals, mask) = sphere_normals(40);
        let e = vec![1.0; sun.len()];
        let img = render(&normals, &mask, &sun, &e, 0.8);
        let out = thesis_normals(
            &img,
            sun.len(),
            normals.len(),
            &sun,
            None,
            Some(&mask),
            None,
            None,
            KdSource::Scalar(0.8),
            &ThesisParams::default(),
        )
        .unwrap();
        // The right candidate per pixel (the ambiguity step's job) is the closer one.
        let mut errs = Vec::new();
        for i in 0..normals.len() {
            if !out.n1[3 * i].is_finite() {
                continue;
            }
            let a = [
                out.n1[3 * i] as f64,
                out.n1[3 * i + 1] as f64,
                out.n1[3 * i + 2] as f64,
            ];
            let b = [
                out.n2[3 * i] as f64,
                out.n2[3 * i + 1] as f64,
                out.n2[3 * i + 2] as f64,
            ];
            errs.push(
                angle_between(a, normals[i])
                    .min(angle_between(b, normals[i]))
                    .to_degrees(),
            );
        }
        assert!(
            errs.len() > 300,
            "too few pixels with an interior peak: {}",
            errs.len()
        );
        let mae = errs.iter().sum::<f64>() / errs.len() as f64;
        assert!(mae < 1.0, "thesis MAE {mae} deg");
    }

    #[test]
    fn fit_unique_at_solstice_recovers_normals_and_irradiance() {
        // Declination 23.4 deg: the path is far from a great circle and the
        // normal is unique. Irradiance varies 2x over the day (air mass).
        let sun = daily_path(23.4f64.to_radians(), 80f64.to_radians(), 24);
        let (normals, mask) = sphere_normals(32);
        let f = sun.len();
        let e_true = air_mass_day(f);
        let img = render(&normals, &mask, &sun, &e_true, 0.7);
        let input = sphere_input(&img, &sun, &mask, 32, None, AlbedoPrior::Estimate);
        let params = FitParams {
            noise_sigma: Some(1e-4),
            irradiance_iters: 40,
            ..FitParams::default()
        };
        let out = fit_normals(&input, &params).unwrap();
        let (mae, n) = mean_angle_deg(&out.normals, &normals, &mask);
        let masked = mask.iter().filter(|&&m| m).count();
        assert!(n as f64 > 0.8 * masked as f64, "coverage {n}/{masked}");
        assert!(mae < 0.5, "MAE {mae} deg");
        // E up to the scale convention (max = 1): the truth's max is 1.
        for i in 0..f {
            assert!(
                (out.irradiance[i] - e_true[i] / 0.999054820415879).abs() < 0.005,
                "E[{i}] {} vs {}",
                out.irradiance[i],
                e_true[i]
            );
        }
        let amb = out.ambiguous.iter().filter(|&&a| a).count();
        assert!(amb * 20 < n, "{amb} ambiguous of {n} at the solstice");
    }

    #[test]
    fn cast_runs_grow_over_dark_and_penumbra_frames_only() {
        // Eight frames, no sky model: y and residuals r at a fit; frames 5 and 6 were
        // classified cast. Frame 4 is dark (attached or cast, the data cannot say) and
        // frame 7 half-lit (a penumbra, far below the model): both join the run. Frame 3
        // is lit and fits: the run stops there; frame 0 is dark but not next to the run.
        let frames = 8;
        let terms: Vec<FrameTerm> = (0..frames)
            .map(|_| FrameTerm {
                s: [0.0, 0.0, -1.0],
                e: 1.0,
                c: 0.0,
                d: 0.0,
            })
            .collect();
        let mut w = PixelWork::new(frames);
        w.y = vec![0.001, 0.5, 0.6, 0.7, 0.002, 0.0, 0.0, 0.3];
        w.r = vec![0.001, 0.0, 0.01, -0.01, -0.02, -0.7, -0.7, -0.3];
        w.state = vec![S_INLIER; frames];
        w.state[5] = S_CAST;
        w.state[6] = S_CAST;
        let valid: Vec<usize> = (0..frames).collect();
        let params = FitParams::default();
        let sigma = 0.01;
        assert!(grow_cast_runs(
            &mut w, &valid, &terms, 1.0, 0.0, sigma, &params
        ));
        let cast: Vec<usize> = (0..frames).filter(|&f| w.state[f] == S_CAST).collect();
        assert_eq!(cast, vec![4, 5, 6, 7]);
        // Off: infinite thresholds change nothing.
        w.state = vec![S_INLIER; frames];
        w.state[5] = S_CAST;
        let off = FitParams {
            cast_grow_sigmas: f64::INFINITY,
            cast_dark_sigmas: f64::INFINITY,
            ..FitParams::default()
        };
        assert!(!grow_cast_runs(
            &mut w, &valid, &terms, 1.0, 0.0, sigma, &off
        ));
        assert_eq!((0..frames).filter(|&f| w.state[f] == S_CAST).count(), 1);
    }

    #[test]
    fn joint_irradiance_stops_when_damped_steps_are_below_tolerance() {
        // Noisy samples (sigma 0.5 % of the peak, a fixed LCG) make the robust cost
        // piecewise in E: once at its minimum, Levenberg-Marquardt steps are rejected and
        // damped. The estimate must stop there (at the accepted point), not run to the
        // round cap raising the damping, and still recover E and the normals.
        let sun = daily_path(23.4f64.to_radians(), 80f64.to_radians(), 24);
        let (normals, mask) = sphere_normals(40);
        let f = sun.len();
        let e_true = air_mass_day(f);
        let mut img = render(&normals, &mask, &sun, &e_true, 0.7);
        let mut state = 12345u64;
        for v in img.iter_mut() {
            // Sum of 4 uniforms: near-Gaussian, sd 1 after scaling.
            let mut u = 0.0;
            for _ in 0..4 {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                u += (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
            }
            *v += (0.0035 * u * 3f64.sqrt()) as f32;
        }
        let input = sphere_input(&img, &sun, &mask, 40, None, AlbedoPrior::Estimate);
        let params = FitParams::default();
        let out = fit_normals(&input, &params).unwrap();
        assert!(
            out.irradiance_rounds < params.irradiance_iters,
            "{} rounds: ran to the cap",
            out.irradiance_rounds
        );
        let (mae, n) = mean_angle_deg(&out.normals, &normals, &mask);
        let masked = mask.iter().filter(|&&m| m).count();
        // The sphere's limb is lit by few frames at grazing incidence: noise makes those
        // normals unknown (80 % at sigma 0.35 % of the peak).
        assert!(n as f64 > 0.7 * masked as f64, "coverage {n}/{masked}");
        // Noise 0.5 % of the peak: about 0.5 deg per pixel near the centre, several
        // degrees at the limb (1.45 deg measured on the whole disc).
        assert!(mae < 2.0, "MAE {mae} deg");
        let scale = out.irradiance.iter().cloned().fold(0.0, f64::max);
        for i in 0..f {
            // 1 %: E's error from 0.5 % noise on ~1000 pixels is far smaller.
            assert!(
                (out.irradiance[i] / scale - e_true[i]).abs() < 0.01,
                "E[{i}] {} vs {}",
                out.irradiance[i] / scale,
                e_true[i]
            );
        }
    }

    /// Camera looking north, pitched down 20 deg (x east, y down, z forward), from ENU.
    fn enu_to_tilted_cam(v: V3) -> V3 {
        let (s, c) = 20f64.to_radians().sin_cos();
        [v[0], -s * v[1] - c * v[2], c * v[1] - s * v[2]]
    }

    #[test]
    fn bounce_only_mirror_is_not_an_ambiguity() {
        // 65 deg N at the solstice: an up-facing ground pixel's mirror about the path plane
        // faces the ground and the sun never reaches it; with the sky + ground-bounce model it
        // still explains dark pixels (the bounce follows the ground's irradiance, which follows
        // the sun). That is no two-fold ambiguity: the directly lit reading stays.
        let (lat, dec) = (65f64.to_radians(), 23.44f64.to_radians());
        let mut sun = Vec::new();
        for i in 0..48 {
            let t = (-180.0 + 7.5 * i as f64).to_radians();
            let enu = [
                -dec.cos() * t.sin(),
                lat.cos() * dec.sin() - lat.sin() * dec.cos() * t.cos(),
                lat.sin() * dec.sin() + lat.cos() * dec.cos() * t.cos(),
            ];
            if enu[2] > 10f64.to_radians().sin() {
                sun.push(enu_to_tilted_cam(enu));
            }
        }
        let f = sun.len();
        let up = enu_to_tilted_cam([0.0, 0.0, 1.0]);
        let sky = SkyModel {
            ratio: vec![0.12; f],
            up,
            ground_albedo: 0.2,
        };
        let e = air_mass_day(f);
        let terms = frame_terms(&sun, &e, Some(&sky));
        // Dark texture (albedo 0.04-0.08) with noise sigma 0.003 (a fixed pseudo-random
        // sequence), 64 pixels.
        let p = 64;
        let mut img = vec![0.0f32; f * p];
        let mut seed = 12345u64;
        let mut gauss = || {
            let mut acc = 0.0;
            for _ in 0..12 {
                seed = seed
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                acc += (seed >> 11) as f64 / (1u64 << 53) as f64;
            }
            acc - 6.0
        };
        for i in 0..p {
            let a = 0.04 + 0.04 * (i % 8) as f64 / 7.0;
            for (k, t) in terms.iter().enumerate() {
                img[k * p + i] = (a * t.e * shading(up, t, up) + 0.0025 * gauss()) as f32;
            }
        }
        let mask = vec![true; p];
        let mut input = sphere_input(&img, &sun, &mask, 8, Some(&e), AlbedoPrior::Estimate);
        input.sky = Some(&sky);
        let run = |min_direct: usize| {
            let params = FitParams {
                noise_sigma: Some(0.0025),
                estimate_irradiance: false,
                mirror_min_direct: min_direct,
                ..FitParams::default()
            };
            let out = fit_normals(&input, &params).unwrap();
            let mut right = 0;
            let mut bounce = 0;
            for i in 0..p {
                let n = [
                    out.normals[3 * i] as f64,
                    out.normals[3 * i + 1] as f64,
                    out.normals[3 * i + 2] as f64,
                ];
                if n[0].is_finite() && angle_between(n, up).to_degrees() < 5.0 {
                    right += 1;
                }
                if out.flags[i] & fit_flags::BOUNCE_MIRROR != 0 {
                    // The directly lit reading, unique (measured: within 6 deg of up).
                    bounce += 1;
                    assert!(!out.ambiguous[i]);
                    assert!(angle_between(n, up).to_degrees() < 10.0, "pixel {i}");
                }
            }
            (right, bounce)
        };
        let (right_off, bounce_off) = run(0);
        let (right_on, bounce_on) = run(3);
        assert_eq!(bounce_off, 0);
        // Off: the mirror test calls most of these dark pixels two-fold and the albedo prior
        // builds wrong candidates for them (measured: 12 of 64 within 5 deg of up).
        assert!(right_off <= 20, "rule off: {right_off} of {p} within 5 deg");
        // On: the bounce-only mirrors are flagged and the directly lit reading kept (measured:
        // 22 flagged, 32 within 5 deg; the rest have a mirror the sun reaches after its
        // refit, a genuine two-fold reading, or too little signal).
        assert!(bounce_on >= 15, "{bounce_on} flagged");
        assert!(
            right_on >= right_off + 15,
            "rule on: {right_on}, off: {right_off}"
        );
    }

    #[test]
    fn fit_great_circle_is_ambiguous_with_right_candidates() {
        let sun = daily_path(0.0, 80f64.to_radians(), 24);
        let (normals, mask) = sphere_normals(32);
        let f = sun.len();
        let e = vec![1.0; f];
        let img = render(&normals, &mask, &sun, &e, 0.6);
        let input = sphere_input(&img, &sun, &mask, 32, Some(&e), AlbedoPrior::Scalar(0.6));
        let params = FitParams {
            noise_sigma: Some(1e-4),
            estimate_irradiance: false,
            ..FitParams::default()
        };
        let out = fit_normals(&input, &params).unwrap();
        let mut n_amb = 0;
        let mut n_total = 0;
        let mut best = Vec::new();
        for i in 0..normals.len() {
            if !out.n1[3 * i].is_finite() {
                continue;
            }
            n_total += 1;
            if out.ambiguous[i] || out.flags[i] & fit_flags::RESOLVED_BY_VISIBILITY != 0 {
                n_amb += 1;
            }
            let a = [
                out.n1[3 * i] as f64,
                out.n1[3 * i + 1] as f64,
                out.n1[3 * i + 2] as f64,
            ];
            let b = [
                out.n2[3 * i] as f64,
                out.n2[3 * i + 1] as f64,
                out.n2[3 * i + 2] as f64,
            ];
            best.push(
                angle_between(a, normals[i])
                    .min(angle_between(b, normals[i]))
                    .to_degrees(),
            );
        }
        // On a great circle every pixel is two-fold unless a candidate faces away
        // (or the normal lies on the path plane, where both coincide).
        assert!(
            n_amb as f64 > 0.9 * n_total as f64,
            "{n_amb} of {n_total} ambiguous"
        );
        let mae = best.iter().sum::<f64>() / best.len() as f64;
        assert!(mae < 1.0, "best-candidate MAE {mae}");
    }

    /// Every output of `fit_normals`, bit for bit (NaN payloads included).
    fn fit_bits(out: &FitOutput) -> Vec<u64> {
        let mut v: Vec<u64> = Vec::new();
        for a in [
            &out.normals,
            &out.albedo,
            &out.uncertainty_deg,
            &out.weak_axis,
            &out.strong_uncertainty_deg,
            &out.n1,
            &out.n2,
            &out.residual_rms,
            &out.confidence,
            &out.evidence,
        ] {
            v.extend(a.iter().map(|x| x.to_bits() as u64));
        }
        v.extend(out.irradiance.iter().map(|x| x.to_bits()));
        v.extend(out.flags.iter().map(|&x| x as u64));
        v.extend(out.lit_count.iter().map(|&x| x as u64));
        v.extend(out.ambiguous.iter().map(|&x| x as u64));
        v.extend([
            out.noise_sigma.to_bits(),
            out.albedo_prior.to_bits(),
            out.irradiance_rounds as u64,
        ]);
        v
    }

    #[test]
    fn lanes_match_the_scalar_fit_bitwise() {
        // The eight-lane fit (`fit_lanes`, each instruction-set build) against the scalar
        // reference `fit_pixel` on scenes that take every branch of the fit: noise, a 2x
        // irradiance change (joint estimate: no bright rejection in the rounds), cast-shadow
        // runs with penumbra frames (run growth), highlight spikes (bright outliers), invalid
        // samples, the sky + ground-bounce model (no skipped attached frames), and a
        // great-circle path (the pole ridge, ambiguous pixels). Same arithmetic in the same
        // order: the outputs must be identical bits, not merely close.
        let _guard = ISA_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        let (normals, mask) = sphere_normals(40);
        let pixels = normals.len();
        for (scene, delta) in [("solstice", 23.4f64), ("equinox", 0.0)] {
            let sun = daily_path(delta.to_radians(), 80f64.to_radians(), 24);
            let f = sun.len();
            let e_true = air_mass_day(f);
            let mut img = render(&normals, &mask, &sun, &e_true, 0.7);
            let mut seed = 99u64;
            let mut uniform = || {
                seed = seed
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (seed >> 11) as f64 / (1u64 << 53) as f64
            };
            let mut valid = vec![true; f * pixels];
            for p in 0..pixels {
                // A cast shadow over frames 9-13 of every 5th pixel, half-lit at its ends.
                if p % 5 == 0 {
                    for k in 9..=13 {
                        let keep = if k == 9 || k == 13 { 0.5 } else { 0.02 };
                        img[k * pixels + p] *= keep;
                    }
                }
                // A highlight spike in every 7th pixel.
                if p % 7 == 3 {
                    img[16 * pixels + p] += 0.5;
                }
                for k in 0..f {
                    img[k * pixels + p] += (0.004 * (uniform() - 0.5)) as f32;
                    if uniform() < 0.03 {
                        valid[k * pixels + p] = false;
                    }
                }
            }
            let up = normalize([0.0, -0.8, -0.3]).unwrap();
            let sky = SkyModel {
                ratio: (0..f).map(|i| 0.1 + 0.002 * i as f64).collect(),
                up,
                ground_albedo: 0.2,
            };
            for with_sky in [false, true] {
                let mut input = sphere_input(&img, &sun, &mask, 40, None, AlbedoPrior::Estimate);
                input.valid = Some(&valid);
                if with_sky {
                    input.sky = Some(&sky);
                }
                let params = FitParams::default();
                let run = |cap: u8| {
                    fit_lanes::ISA_CAP.store(cap, std::sync::atomic::Ordering::Relaxed);
                    let out = fit_normals(&input, &params).unwrap();
                    fit_lanes::ISA_CAP.store(0, std::sync::atomic::Ordering::Relaxed);
                    out
                };
                let scalar = run(3);
                let reference = fit_bits(&scalar);
                // The scenes do reach the branches (else the comparison proves little).
                let count = |bit: u16| scalar.flags.iter().filter(|&&x| x & bit != 0).count();
                // (measured: solstice 272 / 74 cast, 201 / 104 bright without / with the sky
                // model; equinox 589 / 102 ambiguous; 568 with invalid samples)
                assert!(count(fit_flags::INVALID_SAMPLES) > 500, "{scene}: invalid");
                if delta == 0.0 {
                    assert!(
                        scalar.ambiguous.iter().filter(|&&a| a).count() > 50,
                        "{scene}"
                    );
                } else {
                    assert!(count(fit_flags::CAST_SHADOW) > 50, "{scene}: cast");
                    assert!(count(fit_flags::BRIGHT_OUTLIER) > 50, "{scene}: bright");
                }
                for cap in [0u8, 1, 2] {
                    let lanes = fit_bits(&run(cap));
                    let first = reference.iter().zip(&lanes).position(|(a, b)| a != b);
                    assert!(
                        first.is_none() && lanes.len() == reference.len(),
                        "{scene} sky {with_sky} build {cap}: first difference at {first:?}"
                    );
                }
            }
        }
    }
}
