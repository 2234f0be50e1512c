//! Illuminant colour from chromaticity lines (Sato 1997, Sec 3.3.2), automated.
//!
//! Under the dichromatic model a pixel's colour over the sequence is
//! m_f = g_D,f K_D + g_S,f K_S, so its chromaticity (r, g) = (R, G)/(R+G+B)
//! moves on the segment between the body colour's chromaticity and the
//! illuminant's. (Any projective chromaticity, the thesis's x-y included, maps
//! lines to lines; camera rg needs no camera-to-XYZ matrix.) Pixels of several
//! body colours give lines through one point: the illuminant.
//!
//! The thesis picked three pixels by hand. Here:
//! 1. every pixel's valid samples (not saturated, above the noise floor, in
//!    the mask) give a weighted principal-axis (total least squares) line fit;
//!    a pixel is a candidate when its chromaticity spread is elongated (thin
//!    across, long along) — a highlight moving over a coloured surface;
//! 2. the line is oriented towards its brightest samples (the highlight end):
//!    the illuminant must lie at or beyond them, a strong constraint against
//!    wrong intersections;
//! 3. RANSAC over pairs of non-parallel candidate lines (MSAC cost with each
//!    line's own uncertainty at the hypothesis), then an iteratively
//!    re-weighted least-squares intersection of the inliers;
//! 4. the answer is refused unless the inliers span several directions (more
//!    than one body colour) and the point is a valid chromaticity.

// `!(x > t)` is deliberate throughout: NaN must fail every check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::error::{KernelError, KernelResult};
use rayon::prelude::*;

/// Parameters of the estimator.
#[derive(Clone, Debug)]
pub struct IlluminantParams {
    /// Samples with R+G+B at or below this are not used [frame units].
    pub noise_floor: f32,
    /// Samples with any channel at or above this are saturated (INFINITY: none).
    pub saturation_level: f32,
    /// Minimum number of valid samples for a pixel's line.
    pub min_samples: usize,
    /// Minimum length of a line's bright samples along it [chromaticity units].
    pub min_extent: f32,
    /// Maximum (RMS thickness across) / (length along) of a line.
    pub max_thickness_ratio: f32,
    /// Lines of a RANSAC pair must differ by at least this angle [rad].
    pub min_line_angle_rad: f32,
    /// Absolute floor of a line's distance uncertainty [chromaticity units].
    pub distance_floor: f32,
    /// At most this many candidate lines (the best-defined) enter RANSAC.
    pub max_lines: usize,
    /// RANSAC hypotheses.
    pub iterations: usize,
    /// Minimum number of inlier lines.
    pub min_inliers: usize,
    /// Seed of the RANSAC sampler (results are deterministic).
    pub seed: u64,
}

impl Default for IlluminantParams {
    fn default() -> Self {
        IlluminantParams {
            noise_floor: 0.0,
            saturation_level: f32::INFINITY,
            min_samples: 6,
            min_extent: 0.02,
            max_thickness_ratio: 0.1,
            min_line_angle_rad: 10f32.to_radians(),
            distance_floor: 0.001,
            max_lines: 20000,
            iterations: 2000,
            min_inliers: 6,
            seed: 0x5EED,
        }
    }
}

/// One pixel's chromaticity line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ChromaLine {
    /// Pixel index (row * width + column).
    pub pixel: u32,
    /// Weighted centroid of the chromaticity samples (r, g).
    pub centroid: [f64; 2],
    /// Unit direction, pointing towards the highlight (brightest) end.
    pub direction: [f64; 2],
    /// Weighted RMS distance of the samples across the line.
    pub thickness: f64,
    /// Weighted variance of the samples along the line.
    pub spread: f64,
    /// Effective number of samples (Kish) of the weighted fit.
    pub n_eff: f64,
    /// Largest position along the line of a bright sample (from the centroid).
    pub t_high: f64,
    /// Smallest position along the line of a bright sample (from the centroid).
    pub t_low: f64,
}

impl ChromaLine {
    fn normal(&self) -> [f64; 2] {
        [-self.direction[1], self.direction[0]]
    }
    /// Signed distance of x from the line.
    fn distance(&self, x: [f64; 2]) -> f64 {
        let n = self.normal();
        n[0] * (x[0] - self.centroid[0]) + n[1] * (x[1] - self.centroid[1])
    }
    /// Position of x along the line (from the centroid).
    fn along(&self, x: [f64; 2]) -> f64 {
        self.direction[0] * (x[0] - self.centroid[0])
            + self.direction[1] * (x[1] - self.centroid[1])
    }
    /// Variance of the line's distance at x: offset and tilt of a TLS line
    /// fit (the lever arm grows with the distance from the centroid), plus a
    /// floor for model error.
    fn distance_variance(&self, x: [f64; 2], floor: f64) -> f64 {
        let t = self.along(x);
        let s2 = self.thickness * self.thickness;
        s2 / self.n_eff * (1.0 + t * t / self.spread.max(1e-12)) + floor * floor
    }
    /// Whether x lies at or beyond the highlight end (within `slack`).
    fn beyond_highlight(&self, x: [f64; 2], slack: f64) -> bool {
        self.along(x) >= self.t_high - slack
    }
}

/// Result of the estimator.
#[derive(Clone, Debug)]
pub struct IlluminantResult {
    /// Illuminant chromaticity (r, g).
    pub chromaticity: [f64; 2],
    /// Covariance of the chromaticity (2 x 2, row-major).
    pub covariance: [f64; 4],
    /// Inlier lines.
    pub lines: Vec<ChromaLine>,
    /// Number of candidate lines that entered RANSAC.
    pub candidates: usize,
    /// RMS of the inliers' distances from the point [chromaticity units].
    pub rms_distance: f64,
}

/// Stack inputs (frame-major (F, H, W, 3)), as in the separation.
#[derive(Clone, Copy, Debug)]
pub struct IlluminantInputs<'a> {
    pub data: &'a [f32],
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    pub mask: Option<&'a [bool]>,
    pub saturated: Option<&'a [bool]>,
}

/// Eigen-decomposition of the symmetric 2x2 [[a, b], [b, c]]: (l1 >= l2, unit v1).
fn sym2_eig(a: f64, b: f64, c: f64) -> (f64, f64, [f64; 2]) {
    let tr = a + c;
    let disc = (((a - c) * 0.5).powi(2) + b * b).sqrt();
    let l1 = tr * 0.5 + disc;
    let l2 = tr * 0.5 - disc;
    let v1 = [l1 - c, b];
    let v2 = [b, l1 - a];
    let n1 = v1[0].hypot(v1[1]);
    let n2 = v2[0].hypot(v2[1]);
    let v = if n1 >= n2 && n1 > 0.0 {
        [v1[0] / n1, v1[1] / n1]
    } else if n2 > 0.0 {
        [v2[0] / n2, v2[1] / n2]
    } else {
        [1.0, 0.0]
    };
    (l1, l2, v)
}

/// Square root (symmetric, as [xx, xy, yy]) of the shape of chromaticity noise
/// at chromaticity c, for RGB noise with covariance I/3 + diag(rgb) (read + shot).
fn noise_shape_sqrt(c: [f64; 2]) -> [f64; 3] {
    let rgb = [c[0], c[1], (1.0 - c[0] - c[1]).max(0.0)];
    let var = [1.0 / 3.0 + rgb[0], 1.0 / 3.0 + rgb[1], 1.0 / 3.0 + rgb[2]];
    // Jacobian rows of (r, g) w.r.t. (R, G, B) at unit sum.
    let j = [[1.0 - c[0], -c[0], -c[0]], [-c[1], 1.0 - c[1], -c[1]]];
    let mut s = [0.0; 3];
    for k in 0..3 {
        s[0] += j[0][k] * j[0][k] * var[k];
        s[1] += j[0][k] * j[1][k] * var[k];
        s[2] += j[1][k] * j[1][k] * var[k];
    }
    let (l1, l2, v) = sym2_eig(s[0], s[1], s[2]);
    let (r1, r2) = (l1.max(1e-12).sqrt(), l2.max(1e-12).sqrt());
    let w = [-v[1], v[0]];
    [
        r1 * v[0] * v[0] + r2 * w[0] * w[0],
        r1 * v[0] * v[1] + r2 * w[0] * w[1],
        r1 * v[1] * v[1] + r2 * w[1] * w[1],
    ]
}

/// Inverse of a symmetric 2x2 [xx, xy, yy].
fn inv2(m: [f64; 3]) -> Option<[f64; 3]> {
    let det = m[0] * m[2] - m[1] * m[1];
    (det.abs() > 1e-300).then(|| [m[2] / det, -m[1] / det, m[0] / det])
}

/// A C A for symmetric 2x2 A and C, as [xx, xy, yy].
fn congruence(a: [f64; 3], c: [f64; 3]) -> [f64; 3] {
    let am = [[a[0], a[1]], [a[1], a[2]]];
    let cm = [[c[0], c[1]], [c[1], c[2]]];
    let mut t = [[0.0; 2]; 2];
    for i in 0..2 {
        for k in 0..2 {
            t[i][k] = am[i][0] * cm[0][k] + am[i][1] * cm[1][k];
        }
    }
    let mut r = [[0.0; 2]; 2];
    for i in 0..2 {
        for k in 0..2 {
            r[i][k] = t[i][0] * am[0][k] + t[i][1] * am[1][k];
        }
    }
    [r[0][0], r[0][1], r[1][1]]
}

/// Fit one pixel's chromaticity line, or None if it is not a candidate.
fn fit_line(
    inp: &IlluminantInputs,
    p: &IlluminantParams,
    pixel: usize,
    buf: &mut Vec<([f64; 2], f64)>,
) -> Option<ChromaLine> {
    let npix = inp.height * inp.width;
    buf.clear();
    for f in 0..inp.frames {
        if inp.saturated.is_some_and(|s| s[f * npix + pixel]) {
            continue;
        }
        let o = (f * npix + pixel) * 3;
        let m = &inp.data[o..o + 3];
        if m[0].max(m[1]).max(m[2]) >= p.saturation_level {
            continue;
        }
        let s = (m[0] + m[1] + m[2]) as f64;
        if !(s > p.noise_floor as f64) || m[0] < 0.0 || m[1] < 0.0 || m[2] < 0.0 {
            continue;
        }
        buf.push(([m[0] as f64 / s, m[1] as f64 / s], s));
    }
    if buf.len() < p.min_samples {
        return None;
    }
    // Weights s^2: chromaticity noise falls as 1/s for additive noise.
    let (mut sw, mut sw2, mut mx, mut my) = (0.0, 0.0, 0.0, 0.0);
    let mut s_max = 0f64;
    for &(c, s) in buf.iter() {
        let w = s * s;
        sw += w;
        sw2 += w * w;
        mx += w * c[0];
        my += w * c[1];
        s_max = s_max.max(s);
    }
    let (mx, my) = (mx / sw, my / sw);
    let (mut cxx, mut cxy, mut cyy) = (0.0, 0.0, 0.0);
    for &(c, s) in buf.iter() {
        let w = s * s;
        let (dx, dy) = (c[0] - mx, c[1] - my);
        cxx += w * dx * dx;
        cxy += w * dx * dy;
        cyy += w * dy * dy;
    }
    let (cxx, cxy, cyy) = (cxx / sw, cxy / sw, cyy / sw);
    // Generalised TLS: the chromaticity noise of a sample is anisotropic
    // (Jacobian of (R,G)/(R+G+B)); a plain TLS on a short line would tilt it
    // towards the noise's long axis, the same way for every pixel of a body
    // colour (a bias that averaging does not remove). Whiten with the noise
    // shape at the centroid (RGB noise half read, half shot), fit, map back.
    let sqrt_noise = noise_shape_sqrt([mx, my]);
    let inv = inv2(sqrt_noise)?;
    let white = congruence(inv, [cxx, cxy, cyy]);
    let (_, _, e) = sym2_eig(white[0], white[1], white[2]);
    let dv = [
        sqrt_noise[0] * e[0] + sqrt_noise[1] * e[1],
        sqrt_noise[1] * e[0] + sqrt_noise[2] * e[1],
    ];
    let dn = (dv[0] * dv[0] + dv[1] * dv[1]).sqrt();
    if !(dn > 0.0) {
        return None;
    }
    let mut d = [dv[0] / dn, dv[1] / dn];
    let l1 = d[0] * d[0] * cxx + 2.0 * d[0] * d[1] * cxy + d[1] * d[1] * cyy;
    let l2 = (d[1] * d[1] * cxx - 2.0 * d[0] * d[1] * cxy + d[0] * d[0] * cyy).max(0.0);
    if !(l1 > 0.0) {
        return None;
    }
    // Orient towards the highlight: covariance of position along and brightness.
    let s_mean = buf.iter().map(|&(_, s)| s * s * s).sum::<f64>() / sw;
    let cov_ts: f64 = buf
        .iter()
        .map(|&(c, s)| s * s * ((c[0] - mx) * d[0] + (c[1] - my) * d[1]) * (s - s_mean))
        .sum();
    if cov_ts < 0.0 {
        d = [-d[0], -d[1]];
    }
    // Extent over bright samples (dim ones are too noisy to mark the ends).
    let (mut t_hi, mut t_lo) = (f64::MIN, f64::MAX);
    for &(c, s) in buf.iter() {
        if s >= 0.25 * s_max {
            let t = (c[0] - mx) * d[0] + (c[1] - my) * d[1];
            t_hi = t_hi.max(t);
            t_lo = t_lo.min(t);
        }
    }
    let extent = t_hi - t_lo;
    let thickness = l2.sqrt();
    // Long, thin, and elongated beyond what noise gives a round blob of
    // samples (the RMS spread along must exceed 1/ratio times the spread across).
    if !(extent >= p.min_extent as f64)
        || thickness > p.max_thickness_ratio as f64 * extent
        || thickness > 2.0 * p.max_thickness_ratio as f64 * l1.sqrt()
    {
        return None;
    }
    Some(ChromaLine {
        pixel: pixel as u32,
        centroid: [mx, my],
        direction: d,
        thickness,
        spread: l1,
        n_eff: sw * sw / sw2,
        t_high: t_hi,
        t_low: t_lo,
    })
}

/// Intersection of two lines, None if (nearly) parallel.
fn intersect(a: &ChromaLine, b: &ChromaLine, min_sin: f64) -> Option<[f64; 2]> {
    let cross = a.direction[0] * b.direction[1] - a.direction[1] * b.direction[0];
    if cross.abs() < min_sin {
        return None;
    }
    // a.c + s a.d = b.c + u b.d
    let dx = b.centroid[0] - a.centroid[0];
    let dy = b.centroid[1] - a.centroid[1];
    let s = (dx * b.direction[1] - dy * b.direction[0]) / cross;
    Some([
        a.centroid[0] + s * a.direction[0],
        a.centroid[1] + s * a.direction[1],
    ])
}

struct SplitMix(u64);
impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

const CHI2_CUT: f64 = 9.0; // 3 sigma

/// Weighted least-squares point closest to the lines, with each line's
/// distance variance evaluated at x0 (fixed weights: re-evaluating them at the
/// moving point lets the lever-arm term pull it away), and its covariance.
fn refine(lines: &[&ChromaLine], x0: [f64; 2], floor: f64) -> Option<([f64; 2], [f64; 4], f64)> {
    let (mut a00, mut a01, mut a11, mut b0, mut b1) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for l in lines {
        let n = l.normal();
        let w = 1.0 / l.distance_variance(x0, floor);
        let c = n[0] * l.centroid[0] + n[1] * l.centroid[1];
        a00 += w * n[0] * n[0];
        a01 += w * n[0] * n[1];
        a11 += w * n[1] * n[1];
        b0 += w * n[0] * c;
        b1 += w * n[1] * c;
    }
    let det = a00 * a11 - a01 * a01;
    if !(det > 0.0) {
        return None;
    }
    let x = [(a11 * b0 - a01 * b1) / det, (a00 * b1 - a01 * b0) / det];
    let cov = [a11 / det, -a01 / det, -a01 / det, a00 / det];
    let chi2 = lines
        .iter()
        .map(|l| l.distance(x).powi(2) / l.distance_variance(x0, floor))
        .sum::<f64>();
    Some((x, cov, chi2))
}

/// Directional spread of a set of lines: the smaller eigenvalue share of the
/// (unweighted) scatter of their normals, sin^2(phi/2) for two directions phi apart.
fn direction_spread(lines: &[&ChromaLine]) -> f64 {
    let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
    for l in lines {
        let n = l.normal();
        a += n[0] * n[0];
        b += n[0] * n[1];
        c += n[1] * n[1];
    }
    let tr = a + c;
    if tr <= 0.0 {
        return 0.0;
    }
    let disc = (((a - c) * 0.5).powi(2) + b * b).sqrt();
    ((tr * 0.5 - disc) / tr).max(0.0)
}

fn degenerate(reason: &str) -> KernelError {
    KernelError::Degenerate(format!("cannot estimate the illuminant colour: {reason}"))
}

/// Candidate chromaticity lines of every pixel (parallel over pixels).
pub fn candidate_lines(
    inp: &IlluminantInputs,
    p: &IlluminantParams,
) -> KernelResult<Vec<ChromaLine>> {
    let npix = inp.height * inp.width;
    if inp.data.len() != inp.frames * npix * 3 || npix == 0 {
        return Err(KernelError::InvalidInput(format!(
            "stack: {} values do not match shape ({}, {}, {}, 3)",
            inp.data.len(),
            inp.frames,
            inp.height,
            inp.width
        )));
    }
    if inp.mask.is_some_and(|m| m.len() != npix) {
        return Err(KernelError::InvalidInput(format!(
            "mask: expected {} x {} values",
            inp.height, inp.width
        )));
    }
    if inp.saturated.is_some_and(|s| s.len() != inp.frames * npix) {
        return Err(KernelError::InvalidInput(format!(
            "saturated: expected ({}, {}, {}) values",
            inp.frames, inp.height, inp.width
        )));
    }
    if let Some(bad) = inp.data.par_iter().position_any(|v| !v.is_finite()) {
        let pix = (bad / 3) % npix;
        return Err(KernelError::InvalidInput(format!(
            "stack: non-finite value (NaN or Inf) at frame {}, pixel (row {}, column {}); \
             replace or mask invalid samples",
            bad / 3 / npix,
            pix / inp.width,
            pix % inp.width
        )));
    }
    let lines: Vec<ChromaLine> = (0..npix)
        .into_par_iter()
        .with_min_len(256)
        .map_init(
            || Vec::with_capacity(inp.frames),
            |buf, pixel| {
                if inp.mask.is_some_and(|m| !m[pixel]) {
                    return None;
                }
                fit_line(inp, p, pixel, buf)
            },
        )
        .flatten()
        .collect();
    Ok(lines)
}

/// Estimate the illuminant chromaticity from the stack's chromaticity lines.
pub fn estimate(inp: &IlluminantInputs, p: &IlluminantParams) -> KernelResult<IlluminantResult> {
    if inp.frames < 3 {
        return Err(degenerate(&format!(
            "{} frame(s) show no chromaticity change (needs a sequence under a moving light)",
            inp.frames
        )));
    }
    let mut lines = candidate_lines(inp, p)?;
    if lines.len() < 2 {
        return Err(degenerate(&format!(
            "{} pixel(s) have chromaticity moving along a line (no highlights on coloured surfaces)",
            lines.len()
        )));
    }
    // Keep the best-defined lines: long and thin.
    if lines.len() > p.max_lines {
        let score = |l: &ChromaLine| -((l.t_high - l.t_low) / (l.thickness + 1e-6));
        lines.select_nth_unstable_by(p.max_lines - 1, |a, b| score(a).total_cmp(&score(b)));
        lines.truncate(p.max_lines);
        lines.sort_by_key(|l| l.pixel);
    }
    let n = lines.len();
    let min_sin = (p.min_line_angle_rad as f64).sin();
    let floor = p.distance_floor as f64;
    let slack = |l: &ChromaLine, x: [f64; 2]| 3.0 * l.distance_variance(x, floor).sqrt();

    let cost_of = |x: [f64; 2]| -> f64 {
        lines
            .iter()
            .map(|l| {
                if !l.beyond_highlight(x, slack(l, x)) {
                    return CHI2_CUT;
                }
                (l.distance(x).powi(2) / l.distance_variance(x, floor)).min(CHI2_CUT)
            })
            .sum()
    };
    let valid_point = |x: [f64; 2]| x[0] > 0.0 && x[1] > 0.0 && x[0] + x[1] < 1.0;

    // The hypotheses first (the sampler's sequence does not depend on their costs), then
    // their costs in parallel, each summed over the lines in order, and the first of the
    // lowest kept: the answer of scoring them one after the other (1 MP: 2000 hypotheses x
    // 20 000 lines, a third of the kernel's time, was serial).
    let mut rng = SplitMix(p.seed);
    let mut hypotheses: Vec<[f64; 2]> = Vec::with_capacity(p.iterations);
    for _ in 0..p.iterations * 4 {
        if hypotheses.len() >= p.iterations {
            break;
        }
        let i = rng.below(n);
        let j = rng.below(n);
        if i == j {
            continue;
        }
        let Some(x) = intersect(&lines[i], &lines[j], min_sin) else {
            continue;
        };
        if !valid_point(x)
            || !lines[i].beyond_highlight(x, slack(&lines[i], x))
            || !lines[j].beyond_highlight(x, slack(&lines[j], x))
        {
            continue;
        }
        hypotheses.push(x);
    }
    let costs: Vec<f64> = hypotheses.par_iter().map(|&x| cost_of(x)).collect();
    let mut best: Option<([f64; 2], f64)> = None;
    for (&x, &c) in hypotheses.iter().zip(&costs) {
        if best.is_none_or(|(_, bc)| c < bc) {
            best = Some((x, c));
        }
    }
    let Some((mut x, _)) = best else {
        return Err(degenerate(
            "the chromaticity lines are nearly parallel or do not meet beyond their highlights \
             (one body colour, or no highlights)",
        ));
    };

    // Re-weighted least squares on the inliers, re-selecting them as x moves;
    // a step is kept only if it lowers the robust cost RANSAC minimised.
    let mut result = None;
    let mut best_cost = cost_of(x);
    for _ in 0..6 {
        let inliers: Vec<&ChromaLine> = lines
            .iter()
            .filter(|l| {
                l.beyond_highlight(x, slack(l, x))
                    && l.distance(x).powi(2) <= CHI2_CUT * l.distance_variance(x, floor)
            })
            .collect();
        if inliers.len() < 2 {
            break;
        }
        let Some((nx, cov, chi2)) = refine(&inliers, x, floor) else {
            break;
        };
        result = Some((inliers.iter().map(|l| **l).collect::<Vec<_>>(), cov, chi2));
        let c = cost_of(nx);
        if c < best_cost {
            x = nx;
            best_cost = c;
        } else {
            break;
        }
    }
    let Some((inliers, cov, chi2)) = result else {
        return Err(degenerate(
            "too few chromaticity lines agree on one intersection",
        ));
    };
    if inliers.len() < p.min_inliers {
        return Err(degenerate(&format!(
            "only {} chromaticity lines agree on one intersection (need {})",
            inliers.len(),
            p.min_inliers
        )));
    }
    let refs: Vec<&ChromaLine> = inliers.iter().collect();
    let spread = direction_spread(&refs);
    let need = (p.min_line_angle_rad as f64 * 0.5).sin().powi(2) * 0.25;
    if spread < need {
        return Err(degenerate(
            "the agreeing chromaticity lines are nearly parallel (one body colour)",
        ));
    }
    if !valid_point(x) {
        return Err(degenerate(
            "the lines meet outside the range of valid chromaticities",
        ));
    }
    // Scale the covariance by the reduced chi^2 when the lines scatter more
    // than their own uncertainties say (model error, correlated pixels).
    let dof = (inliers.len() as f64 - 2.0).max(1.0);
    let scale = (chi2 / dof).max(1.0);
    let covariance = [
        cov[0] * scale,
        cov[1] * scale,
        cov[2] * scale,
        cov[3] * scale,
    ];
    let rms_distance =
        (inliers.iter().map(|l| l.distance(x).powi(2)).sum::<f64>() / inliers.len() as f64).sqrt();
    Ok(IlluminantResult {
        chromaticity: x,
        covariance,
        lines: inliers,
        candidates: n,
        rms_distance,
    })
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;

    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self) -> f64 {
            let mut s = SplitMix(self.0);
            let v = s.next();
            self.0 = s.0;
            ((v >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
        fn normal(&mut self) -> f64 {
            let (u, v) = (self.uniform(), self.uniform());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        }
    }

    /// (F, 1, W, 3) stack: W pixels of the given body colours, a light
    /// sweeping with a highlight passing each pixel at a different frame.
    fn scene(
        colours: &[[f64; 3]],
        ks: [f64; 3],
        width: usize,
        frames: usize,
        noise: f64,
    ) -> Vec<f32> {
        let mut rng = Rng(42);
        let mut out = vec![0f32; frames * width * 3];
        for x in 0..width {
            let kd = colours[x % colours.len()];
            let peak = (x as f64 * 0.37).fract() * 1.4 - 0.7;
            for f in 0..frames {
                let t = (f as f64 + 0.5) / frames as f64 * 2.0 - 1.0;
                let shade = 0.5 * (1.0 - 0.5 * t * t);
                let spec = 0.6 * (-(t - peak).powi(2) / (2.0 * 0.1f64.powi(2))).exp();
                for c in 0..3 {
                    let v = shade * kd[c] + spec * ks[c] + noise * rng.normal();
                    out[(f * width + x) * 3 + c] = v as f32;
                }
            }
        }
        out
    }

    fn inputs(data: &[f32], frames: usize, width: usize) -> IlluminantInputs<'_> {
        IlluminantInputs {
            data,
            frames,
            height: 1,
            width,
            mask: None,
            saturated: None,
        }
    }

    #[test]
    fn finds_the_illuminant_of_a_multicoloured_scene() {
        let ks = [0.40, 0.34, 0.26];
        let colours = [
            [0.7, 0.2, 0.1],
            [0.1, 0.6, 0.2],
            [0.15, 0.25, 0.7],
            [0.6, 0.5, 0.1],
        ];
        let (frames, width) = (24, 400);
        let data = scene(&colours, ks, width, frames, 0.003);
        let r = estimate(&inputs(&data, frames, width), &IlluminantParams::default()).unwrap();
        let s: f64 = ks.iter().sum();
        let truth = [ks[0] / s, ks[1] / s];
        let err = ((r.chromaticity[0] - truth[0]).powi(2) + (r.chromaticity[1] - truth[1]).powi(2))
            .sqrt();
        assert!(
            err < 0.003,
            "chromaticity error {err}: {:?} vs {truth:?}",
            r.chromaticity
        );
        assert!(r.lines.len() >= 50, "inliers {}", r.lines.len());
        // The stated uncertainty must cover the error (3 sigma).
        let sd = (r.covariance[0] + r.covariance[3]).sqrt();
        assert!(err < 3.0 * sd + 1e-4, "error {err} vs sigma {sd}");
    }

    #[test]
    fn estimate_is_the_same_on_one_thread_and_on_several() {
        // The hypotheses' costs are computed in parallel: the estimate must not depend on it.
        let ks = [0.40, 0.34, 0.26];
        let colours = [[0.7, 0.2, 0.1], [0.1, 0.6, 0.2], [0.15, 0.25, 0.7]];
        let (frames, width) = (24, 600);
        let data = scene(&colours, ks, width, frames, 0.004);
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| estimate(&inputs(&data, frames, width), &IlluminantParams::default()))
                .unwrap()
        };
        let (a, b) = (run(1), run(3));
        assert_eq!(a.chromaticity[0].to_bits(), b.chromaticity[0].to_bits());
        assert_eq!(a.chromaticity[1].to_bits(), b.chromaticity[1].to_bits());
        assert_eq!(a.lines.len(), b.lines.len());
        assert!(a
            .covariance
            .iter()
            .zip(&b.covariance)
            .all(|(x, y)| x.to_bits() == y.to_bits()));
    }

    #[test]
    fn one_body_colour_is_degenerate() {
        let data = scene(&[[0.7, 0.2, 0.1]], [0.33, 0.33, 0.34], 200, 24, 0.002);
        let e = estimate(&inputs(&data, 24, 200), &IlluminantParams::default()).unwrap_err();
        assert!(matches!(e, KernelError::Degenerate(_)), "{e}");
        assert!(
            e.to_string().contains("parallel") || e.to_string().contains("agree"),
            "{e}"
        );
    }

    #[test]
    fn no_highlight_is_degenerate() {
        // Matte: chromaticity constant apart from noise.
        let mut data = scene(
            &[[0.7, 0.2, 0.1], [0.1, 0.6, 0.2]],
            [0.33, 0.33, 0.34],
            100,
            24,
            0.0,
        );
        let mut rng = Rng(3);
        for f in 0..24 {
            for x in 0..100 {
                let t = (f as f64 + 0.5) / 24.0 * 2.0 - 1.0;
                let kd = if x % 2 == 0 {
                    [0.7, 0.2, 0.1]
                } else {
                    [0.1, 0.6, 0.2]
                };
                for c in 0..3 {
                    data[(f * 100 + x) * 3 + c] =
                        (0.5 * (1.0 - 0.5 * t * t) * kd[c] + 0.002 * rng.normal()) as f32;
                }
            }
        }
        let r = estimate(&inputs(&data, 24, 100), &IlluminantParams::default());
        let e = r.unwrap_err();
        assert!(e.to_string().contains("no highlights"), "{e}");
    }

    #[test]
    fn lines_with_wrong_orientation_are_not_intersected() {
        let l = ChromaLine {
            pixel: 0,
            centroid: [0.5, 0.3],
            direction: [-1.0, 0.0],
            thickness: 0.001,
            spread: 0.01,
            n_eff: 10.0,
            t_high: 0.05,
            t_low: -0.05,
        };
        assert!(l.beyond_highlight([0.3, 0.3], 0.0));
        assert!(!l.beyond_highlight([0.6, 0.3], 0.0));
        assert!((l.distance([0.3, 0.32]).abs() - 0.02).abs() < 1e-12);
    }
}
