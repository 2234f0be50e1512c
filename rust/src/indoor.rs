//! Indoor rig (thesis Sec 3.5): per-pixel fits of the separated reflection
//! components to the light angle, and the joint fit without separation.
//!
//! The light moves in a plane through the viewing direction; `theta` is the
//! angle between the direction toward the camera and the direction toward the
//! light (radians here). For a surface whose normal makes the in-plane angle
//! `phi` with the view direction, the reflection model of EQ38 becomes, after
//! separation (EQ39, EQ40),
//!
//! ```text
//! diffuse:   g_D(theta) = A1 cos(theta - A2)                (lit frames, |theta - A2| < 90 deg)
//! specular:  g_S(theta) = B1 exp(-(theta - B2)^2 / B3)
//! ```
//!
//! with `A2 = phi` and `B2 = 2 phi` (the half vector bisects view and light).
//!
//! ## Roughness from B3
//! The Torrance-Sparrow lobe is `exp(-alpha^2 / (2 sigma_alpha^2))` with
//! `alpha = theta/2 - phi` for an in-plane normal, i.e.
//! `exp(-(theta - 2 phi)^2 / (2 (2 sigma_alpha)^2))`: as a function of the
//! light angle the lobe is a Gaussian of standard deviation `2 sigma_alpha` (the
//! factor 2 comes from the half angle). An extended source whose angular
//! distribution has standard deviation `sigma_e` convolves it; variances add, so
//! the observed lobe has variance `s^2 = (2 sigma_alpha)^2 + sigma_e^2` and
//!
//! ```text
//! B3 = 2 s^2 = 2 (2 sigma_alpha)^2 + 2 sigma_e^2 = 8 sigma_alpha^2 + 2 sigma_e^2
//! sigma_alpha = 1/2 sqrt(B3/2 - sigma_e^2)
//! ```
//!
//! (The thesis's text writes `4(2 sigma_alpha + sigma_e)^2`-like expressions;
//! adding the widths linearly is only a bound; variances add exactly under
//! convolution, hence the form above.) A source of unit total energy spreads the
//! lobe without changing its integral, so the in-plane peak drops by
//! `2 sigma_alpha / s`; an isotropic patch (the diffuser's cap) spreads it out
//! of plane by the same factor again. With `theta_r = phi` the specular
//! reflectance of EQ38 is `K_S = B1 cos(phi) (s / (2 sigma_alpha))^q`, q = 1 for
//! a line source in the plane, 2 for an isotropic patch (just `B1 cos(phi)` for a
//! point source).
//!
//! ## Fitting
//! Levenberg-Marquardt with analytic Jacobians on a handful of parameters, with
//! the bounds `A1 >= 0`, `B1 >= 0`, `B3 >= B3_MIN > 0` kept by projecting each
//! trial step onto the box. Initial guesses: the diffuse one from a linear least
//! squares fit `g = a cos(theta) + b sin(theta)` over clearly lit frames (exact
//! for a noiseless cosine, so LM only polishes it); the specular one from the
//! peak frame and a parabola through the logarithm of its neighbours. Frames in
//! attached shadow (outside `|theta - A2| < 90 deg - margin`) and frames marked
//! invalid (saturated, masked) are excluded; frames much darker than predicted
//! (cast shadow) are rejected once. Covariances are `s^2 (J^T J)^-1` with the
//! residual variance `s^2` floored by the noise floor.

// Small dense matrix code reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

use crate::error::{KernelError, KernelResult};
use rayon::prelude::*;

/// Fewer usable frames than the fit needs (one frame, all saturated or masked).
pub const FLAG_NO_DATA: u16 = 1;
/// No significant signal at all: the pixel is never lit (normal unknown).
pub const FLAG_DARK: u16 = 2;
/// No significant diffuse component (metal, or separation gave none).
pub const FLAG_DIFFUSE_ABSENT: u16 = 4;
/// No significant specular component was seen.
pub const FLAG_SPECULAR_ABSENT: u16 = 8;
/// The specular peak lies at or beyond the ends of the light's sweep: B2 not
/// trusted; "no specular seen" then says nothing about the material.
pub const FLAG_SPECULAR_OUT_OF_RANGE: u16 = 16;
/// Some frames were excluded because the pixel was saturated in them.
pub const FLAG_SATURATED: u16 = 32;
/// The diffuse (A2) and specular (B2/2) normal angles disagree beyond their
/// uncertainties; the angle is their weighted mean with an inflated uncertainty.
pub const FLAG_INCONSISTENT: u16 = 64;
/// Roughness not resolved: the lobe is no wider than the diffuser's spread or
/// B3 is ill-determined (sigma_alpha and K_S are NaN).
pub const FLAG_ROUGHNESS_UNRESOLVED: u16 = 128;
/// A fit did not converge or its normal matrix was singular.
pub const FLAG_FIT_FAILED: u16 = 256;

/// Material label: no answer.
pub const MATERIAL_UNKNOWN: u8 = 0;
/// Both components seen (dielectric with a highlight).
pub const MATERIAL_DIELECTRIC: u8 = 1;
/// Diffuse only, although a highlight would have been inside the sweep.
pub const MATERIAL_MATTE: u8 = 2;
/// Specular only (no diffuse component): metal.
pub const MATERIAL_METAL: u8 = 3;

/// Smallest B3 [rad^2] the specular fit may take (keeps the lobe finite).
const B3_MIN: f64 = 1e-6;

/// Options of the per-pixel fits.
#[derive(Debug, Clone, Copy)]
pub struct FitOptions {
    /// Angular standard deviation of the extended source [rad] (0: point light).
    pub sigma_e: f64,
    /// Absolute noise floor of the fitted signals [frame units]; detection
    /// thresholds and covariances never go below it.
    pub noise_floor: f64,
    /// A component is "present" when its amplitude exceeds this many standard
    /// deviations (of the amplitude and of the noise).
    pub detect_sigma: f64,
    /// Frames within this angle of the terminator are not used in the
    /// diffuse fit [rad] (soft shadow edge of an extended source, grazing light).
    pub terminator_margin: f64,
    /// Iteration cap of each Levenberg-Marquardt run.
    pub max_iter: usize,
    /// How the extended source spreads the lobe's energy: 1 for a line source
    /// in the light's plane (the lobe widens in-plane only), 2 for an isotropic
    /// patch such as the diffuser's cap (it also widens out of plane, which
    /// lowers the in-plane peak once more). K_S = B1 cos(phi) (s / 2 sigma_alpha)^power.
    pub ks_gain_power: f64,
    /// Joint fit: several starts (true, the default) or only the naive one that
    /// reads the brightest frame as the highlight (for the comparison in bench/).
    pub joint_multistart: bool,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            sigma_e: 0.0,
            noise_floor: 1e-4,
            detect_sigma: 5.0,
            terminator_margin: 5f64.to_radians(),
            max_iter: 100,
            ks_gain_power: 2.0,
            joint_multistart: true,
        }
    }
}

/// The fit of one pixel. Angles in radians; NaN where unknown.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelFit {
    /// In-plane normal angle phi from the view direction [rad].
    pub angle: f64,
    /// Its standard deviation [rad].
    pub angle_std: f64,
    /// Diffuse amplitude A1 and its standard deviation.
    pub a1: f64,
    pub a1_std: f64,
    /// Diffuse phase A2 [rad] and its standard deviation.
    pub a2: f64,
    pub a2_std: f64,
    /// Specular amplitude B1, centre B2 [rad], width B3 [rad^2] and their stds.
    pub b1: f64,
    pub b1_std: f64,
    pub b2: f64,
    pub b2_std: f64,
    pub b3: f64,
    pub b3_std: f64,
    /// Specular reflectance K_S of EQ38 (see module notes) and its std.
    pub ks: f64,
    pub ks_std: f64,
    /// Roughness sigma_alpha [rad] and its std.
    pub sigma_alpha: f64,
    pub sigma_alpha_std: f64,
    /// Frames used by the diffuse and the specular fit.
    pub n_diffuse: u32,
    pub n_specular: u32,
    /// FLAG_* bits.
    pub flags: u16,
    /// MATERIAL_* label.
    pub material: u8,
    /// Fraction of the diffuse curve found in the specular component (and
    /// added back to A1), see `fit_specular`; 0 when not fitted.
    pub leak: f64,
}

impl PixelFit {
    fn unknown(flags: u16) -> Self {
        let nan = f64::NAN;
        PixelFit {
            angle: nan,
            angle_std: nan,
            a1: nan,
            a1_std: nan,
            a2: nan,
            a2_std: nan,
            b1: nan,
            b1_std: nan,
            b2: nan,
            b2_std: nan,
            b3: nan,
            b3_std: nan,
            ks: nan,
            ks_std: nan,
            sigma_alpha: nan,
            sigma_alpha_std: nan,
            n_diffuse: 0,
            n_specular: 0,
            flags,
            material: MATERIAL_UNKNOWN,
            leak: 0.0,
        }
    }
}

// ---------------------------------------------------------------------------
// Small dense linear algebra and Levenberg-Marquardt
// ---------------------------------------------------------------------------

/// Cholesky factor of a symmetric P x P matrix (lower); None if not positive definite.
fn cholesky<const P: usize>(a: &[[f64; P]; P]) -> Option<[[f64; P]; P]> {
    let mut l = [[0.0; P]; P];
    for i in 0..P {
        for j in 0..=i {
            let mut s = a[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            if i == j {
                if s <= 0.0 || !s.is_finite() {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    Some(l)
}

fn cholesky_solve<const P: usize>(l: &[[f64; P]; P], b: &[f64; P]) -> [f64; P] {
    let mut y = [0.0; P];
    for i in 0..P {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i][k] * y[k];
        }
        y[i] = s / l[i][i];
    }
    let mut x = [0.0; P];
    for i in (0..P).rev() {
        let mut s = y[i];
        for k in i + 1..P {
            s -= l[k][i] * x[k];
        }
        x[i] = s / l[i][i];
    }
    x
}

/// Inverse of a symmetric positive definite matrix; None if singular or badly
/// conditioned (ratio of extreme Cholesky pivots beyond 1e-7, i.e. condition
/// number beyond ~1e14).
fn spd_inverse<const P: usize>(a: &[[f64; P]; P]) -> Option<[[f64; P]; P]> {
    let l = cholesky(a)?;
    let (mut dmin, mut dmax) = (f64::INFINITY, 0.0f64);
    for (i, row) in l.iter().enumerate() {
        dmin = dmin.min(row[i]);
        dmax = dmax.max(row[i]);
    }
    if dmin < 1e-7 * dmax {
        return None;
    }
    let mut inv = [[0.0; P]; P];
    for j in 0..P {
        let mut e = [0.0; P];
        e[j] = 1.0;
        let col = cholesky_solve(&l, &e);
        for i in 0..P {
            inv[i][j] = col[i];
        }
    }
    Some(inv)
}

/// Result of one Levenberg-Marquardt run.
#[derive(Debug, Clone, Copy)]
pub struct LmFit<const P: usize> {
    /// Parameters at the minimum.
    pub params: [f64; P],
    /// `(J^T J)^-1` at the minimum (multiply by the residual variance).
    pub jtj_inv: [[f64; P]; P],
    /// Residual sum of squares.
    pub rss: f64,
    /// Samples used.
    pub n: usize,
    /// Iterations taken.
    pub iterations: usize,
    /// Whether the step or cost change fell below tolerance.
    pub converged: bool,
}

impl<const P: usize> LmFit<P> {
    /// Parameter covariance with the residual variance floored at `noise_floor^2`.
    pub fn covariance(&self, noise_floor: f64) -> [[f64; P]; P] {
        let dof = self.n.saturating_sub(P).max(1) as f64;
        let s2 = (self.rss / dof).max(noise_floor * noise_floor);
        let mut c = self.jtj_inv;
        for row in c.iter_mut() {
            for v in row.iter_mut() {
                *v *= s2;
            }
        }
        c
    }
}

/// Minimise `sum (y_i - f(x_i; p))^2` over `lower <= p <= upper` by
/// Levenberg-Marquardt with Marquardt's diagonal scaling; `model(x, p)`
/// returns the value and the analytic gradient with respect to `p`. Bounds are
/// kept by projecting every trial point onto the box. Returns None when there
/// are fewer samples than parameters or the normal matrix at the minimum is
/// singular (the parameters are not determined by the data).
pub fn levenberg_marquardt<const P: usize, M>(
    xs: &[f64],
    ys: &[f64],
    p0: [f64; P],
    lower: [f64; P],
    upper: [f64; P],
    max_iter: usize,
    model: M,
) -> Option<LmFit<P>>
where
    M: Fn(f64, &[f64; P]) -> (f64, [f64; P]),
{
    let n = xs.len();
    if n < P || ys.len() != n {
        return None;
    }
    let project = |p: &mut [f64; P]| {
        for k in 0..P {
            p[k] = p[k].clamp(lower[k], upper[k]);
        }
    };
    let normal_eqs = |p: &[f64; P]| {
        let mut jtj = [[0.0; P]; P];
        let mut jtr = [0.0; P];
        let mut rss = 0.0;
        for (&x, &y) in xs.iter().zip(ys) {
            let (f, g) = model(x, p);
            let r = y - f;
            rss += r * r;
            for i in 0..P {
                jtr[i] += g[i] * r;
                for j in 0..=i {
                    jtj[i][j] += g[i] * g[j];
                }
            }
        }
        for i in 0..P {
            for j in 0..i {
                jtj[j][i] = jtj[i][j];
            }
        }
        (jtj, jtr, rss)
    };
    let mut p = p0;
    project(&mut p);
    let (mut jtj, mut jtr, mut rss) = normal_eqs(&p);
    if !rss.is_finite() {
        return None;
    }
    let mut lambda = 1e-3;
    let mut converged = false;
    let mut iterations = 0;
    while iterations < max_iter {
        iterations += 1;
        let mut a = jtj;
        for (i, row) in a.iter_mut().enumerate() {
            // Marquardt scaling with a floor so that a parameter with a zero
            // column (e.g. an amplitude at its bound) still gets damped.
            row[i] += lambda * jtj[i][i].max(1e-12);
        }
        let Some(l) = cholesky(&a) else {
            lambda *= 10.0;
            if lambda > 1e12 {
                break;
            }
            continue;
        };
        let delta = cholesky_solve(&l, &jtr);
        let mut trial = p;
        for k in 0..P {
            trial[k] += delta[k];
        }
        project(&mut trial);
        // One pass over the data gives the trial's cost and, if it is
        // accepted, its normal equations (most steps are accepted).
        let (jtj_t, jtr_t, rss_trial) = normal_eqs(&trial);
        if rss_trial.is_finite() && rss_trial <= rss {
            let step: f64 = (0..P)
                .map(|k| ((trial[k] - p[k]) / (p[k].abs() + 1e-6)).powi(2))
                .sum::<f64>()
                .sqrt();
            let gain = rss - rss_trial;
            p = trial;
            (jtj, jtr, rss) = (jtj_t, jtr_t, rss_trial);
            lambda = (lambda * 0.2).max(1e-12);
            // Relative tolerances near the float32 resolution of the data:
            // polishing further changes nothing a user could see.
            if step < 1e-8 || gain <= 1e-10 * rss.max(1e-300) {
                converged = true;
                break;
            }
        } else {
            lambda *= 10.0;
            if lambda > 1e8 {
                // No descent direction left: at a (possibly bounded) minimum.
                converged = true;
                break;
            }
        }
    }
    let jtj_inv = spd_inverse(&jtj)?;
    Some(LmFit {
        params: p,
        jtj_inv,
        rss,
        n,
        iterations,
        converged,
    })
}

// ---------------------------------------------------------------------------
// Models (EQ39, EQ40 and their sum)
// ---------------------------------------------------------------------------

/// EQ39: `A1 cos(theta - A2)`, params `[A1, A2]`.
#[inline]
fn diffuse_model(t: f64, p: &[f64; 2]) -> (f64, [f64; 2]) {
    let (s, c) = (t - p[1]).sin_cos();
    (p[0] * c, [c, p[0] * s])
}

/// EQ40: `B1 exp(-(theta - B2)^2 / B3)`, params `[B1, B2, B3]`.
#[inline]
fn specular_model(t: f64, p: &[f64; 3]) -> (f64, [f64; 3]) {
    let d = t - p[1];
    let e = (-d * d / p[2]).exp();
    let f = p[0] * e;
    (f, [e, f * 2.0 * d / p[2], f * d * d / (p[2] * p[2])])
}

/// Sum of both with one normal angle (B2 = 2 phi - delta, delta the in-plane
/// view angle; 0 for an orthographic camera): params `[A1, phi, B1, B3]`.
#[inline]
fn joint_model_at(t: f64, p: &[f64; 4], delta: f64) -> (f64, [f64; 4]) {
    let (s, c) = (t - p[1]).sin_cos();
    let d = t - 2.0 * p[1] + delta;
    let e = (-d * d / p[3]).exp();
    let fs = p[2] * e;
    (
        p[0] * c + fs,
        [
            c,
            p[0] * s + fs * 4.0 * d / p[3],
            e,
            fs * d * d / (p[3] * p[3]),
        ],
    )
}

#[cfg(test)]
fn joint_model(t: f64, p: &[f64; 4]) -> (f64, [f64; 4]) {
    joint_model_at(t, p, 0.0)
}

// ---------------------------------------------------------------------------
// Per-component fits
// ---------------------------------------------------------------------------

/// A fitted diffuse component.
#[derive(Debug, Clone, Copy)]
pub struct DiffuseFit {
    pub a1: f64,
    pub a2: f64,
    pub a1_std: f64,
    pub a2_std: f64,
    pub n: usize,
    pub converged: bool,
}

/// A fitted specular component.
#[derive(Debug, Clone, Copy)]
pub struct SpecularFit {
    pub b1: f64,
    pub b2: f64,
    pub b3: f64,
    /// Covariance of (B1, B2, B3).
    pub cov: [[f64; 3]; 3],
    pub n: usize,
    pub converged: bool,
}

fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mid = values.len() / 2;
    values.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    values[mid]
}

/// Robust noise scale of a mostly-zero signal: 1.4826 MAD, floored.
fn robust_scale(ys: &[f64], floor: f64) -> f64 {
    let mut v: Vec<f64> = ys.to_vec();
    let m = median(&mut v);
    let mut dev: Vec<f64> = ys.iter().map(|y| (y - m).abs()).collect();
    (1.4826 * median(&mut dev)).max(floor)
}

/// Linear LS fit of `a cos t + b sin t` -> (A1, A2).
fn cosine_guess(ts: &[f64], ys: &[f64]) -> Option<(f64, f64)> {
    let (mut cc, mut cs, mut ss, mut yc, mut ys_) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (&t, &y) in ts.iter().zip(ys) {
        let (s, c) = t.sin_cos();
        cc += c * c;
        cs += c * s;
        ss += s * s;
        yc += y * c;
        ys_ += y * s;
    }
    let det = cc * ss - cs * cs;
    if det.abs() < 1e-12 * (cc * ss).max(1e-300) {
        return None;
    }
    let a = (yc * ss - ys_ * cs) / det;
    let b = (ys_ * cc - yc * cs) / det;
    let amp = a.hypot(b);
    if !amp.is_finite() || amp <= 0.0 {
        return None;
    }
    Some((amp, b.atan2(a)))
}

/// Fit EQ39 to a diffuse signal. `valid[f]` false excludes frame f. Frames in
/// attached shadow are excluded iteratively from the current A2, and frames
/// far darker than the model (cast shadow) rejected once. Returns None if
/// fewer than 3 frames remain or the fit is singular.
pub fn fit_diffuse(
    theta: &[f64],
    g: &[f64],
    valid: &[bool],
    opts: &FitOptions,
) -> Option<DiffuseFit> {
    let usable: Vec<usize> = (0..theta.len())
        .filter(|&f| valid[f] && g[f].is_finite())
        .collect();
    if usable.len() < 3 {
        return None;
    }
    let gmax = usable
        .iter()
        .map(|&f| g[f])
        .fold(f64::NEG_INFINITY, f64::max);
    let lit_thr = (0.1 * gmax).max(opts.detect_sigma * opts.noise_floor);
    let (lt, ly): (Vec<f64>, Vec<f64>) = usable
        .iter()
        .filter(|&&f| g[f] > lit_thr)
        .map(|&f| (theta[f], g[f]))
        .unzip();
    if lt.len() < 2 {
        return None;
    }
    let (mut a1, mut a2) = cosine_guess(&lt, &ly)?;
    // A visible surface faces the camera: |phi| < 90 deg.
    let half_pi = std::f64::consts::FRAC_PI_2;
    a2 = a2.clamp(-half_pi, half_pi);
    let half_window = std::f64::consts::FRAC_PI_2 - opts.terminator_margin;
    // Cast shadows: frames that the guess (from clearly lit frames only, so
    // dark frames do not bias it) predicts lit but that are far darker.
    let resid: Vec<f64> = lt
        .iter()
        .zip(&ly)
        .map(|(&t, &y)| y - diffuse_model(t, &[a1, a2]).0)
        .collect();
    let scale = robust_scale(&resid, opts.noise_floor);
    let rejected: Vec<bool> = (0..theta.len())
        .map(|f| {
            let pred = diffuse_model(theta[f], &[a1, a2]).0;
            (theta[f] - a2).abs() < half_window && g[f] - pred < -6.0 * scale && g[f] < 0.5 * pred
        })
        .collect();
    let mut fit: Option<LmFit<2>> = None;
    let mut previous_window: Vec<usize> = Vec::new();
    for _pass in 0..2 {
        let window: Vec<usize> = usable
            .iter()
            .copied()
            .filter(|&f| !rejected[f] && (theta[f] - a2).abs() < half_window)
            .collect();
        if fit.is_some() && window == previous_window {
            break; // the attached-shadow window did not move: done
        }
        let ts: Vec<f64> = window.iter().map(|&f| theta[f]).collect();
        let ys: Vec<f64> = window.iter().map(|&f| g[f]).collect();
        previous_window = window;
        let r = levenberg_marquardt(
            &ts,
            &ys,
            [a1, a2],
            [0.0, -half_pi],
            [f64::INFINITY, half_pi],
            opts.max_iter,
            diffuse_model,
        )?;
        a1 = r.params[0];
        a2 = r.params[1];
        fit = Some(r);
    }
    let r = fit?;
    if r.n < 3 {
        return None;
    }
    let cov = r.covariance(opts.noise_floor);
    Some(DiffuseFit {
        a1: r.params[0],
        a2: r.params[1],
        a1_std: cov[0][0].sqrt(),
        a2_std: cov[1][1].sqrt(),
        n: r.n,
        converged: r.converged,
    })
}

/// The diffuse curve a leak is proportional to: `A1 max(cos(theta - A2), 0)`.
#[derive(Debug, Clone, Copy)]
pub struct LeakModel {
    pub a1: f64,
    pub a2: f64,
}

impl LeakModel {
    #[inline]
    fn at(&self, t: f64) -> f64 {
        self.a1 * (t - self.a2).cos().max(0.0)
    }
}

/// Least-squares multiple of the diffuse curve in `g` (no lobe).
fn leak_only(ts: &[f64], ys: &[f64], leak: &LeakModel) -> f64 {
    let (mut dd, mut dy) = (0.0, 0.0);
    for (&t, &y) in ts.iter().zip(ys) {
        let d = leak.at(t);
        dd += d * d;
        dy += d * y;
    }
    if dd > 0.0 {
        dy / dd
    } else {
        0.0
    }
}

/// Fit EQ40 to a specular signal. Returns None when no significant peak is
/// seen (fewer than 2 frames above `detect_sigma` noise) or the fit fails.
///
/// With `leak = Some(diffuse curve)` the model is
/// `B1 exp(-(theta - B2)^2 / B3) + c A1 max(cos(theta - A2), 0)`: a diffuse
/// colour estimated slightly toward (or away from) K_S (Sec 3.4 takes the
/// purest-looking sample, which may hold a little specular) moves a multiple
/// `c` of the diffuse curve into the specular component; fitting `c` undoes it.
/// The second value returned is `c` (also when no lobe is found).
pub fn fit_specular(
    theta: &[f64],
    g: &[f64],
    valid: &[bool],
    leak: Option<&LeakModel>,
    opts: &FitOptions,
) -> (Option<SpecularFit>, f64) {
    let usable: Vec<usize> = (0..theta.len())
        .filter(|&f| valid[f] && g[f].is_finite())
        .collect();
    if usable.len() < 4 {
        return (None, 0.0);
    }
    let ts_all: Vec<f64> = usable.iter().map(|&f| theta[f]).collect();
    let raw: Vec<f64> = usable.iter().map(|&f| g[f]).collect();
    let c0 = leak.map_or(0.0, |l| leak_only(&ts_all, &raw, l));
    let ys_all: Vec<f64> = ts_all
        .iter()
        .zip(&raw)
        .map(|(&t, &y)| y - leak.map_or(0.0, |l| c0 * l.at(t)))
        .collect();
    // Noise from first differences (1.4826 MAD / sqrt 2): a broad lobe that
    // covers most of the sweep would inflate the MAD of the values themselves.
    let diffs: Vec<f64> = ys_all.windows(2).map(|w| w[1] - w[0]).collect();
    let noise = (robust_scale(&diffs, 0.0) / std::f64::consts::SQRT_2).max(opts.noise_floor);
    let thr = opts.detect_sigma * noise;
    let Some((k, &peak)) = ys_all.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)) else {
        return (None, c0);
    };
    if peak <= thr || ys_all.iter().filter(|&&y| y > 0.5 * thr).count() < 2 {
        return (None, c0);
    }
    // Parabola through log g at the peak and its usable neighbours.
    let t0 = ts_all[k];
    let mut b2 = t0;
    let step = (ts_all[ts_all.len() - 1] - ts_all[0]).abs() / (ts_all.len() - 1) as f64;
    let mut b3 = (2.0 * step * step).max(B3_MIN * 10.0);
    if k > 0 && k + 1 < usable.len() {
        let (ym, yp) = (ys_all[k - 1], ys_all[k + 1]);
        if ym > 0.05 * peak && yp > 0.05 * peak {
            let (tm, tp) = (ts_all[k - 1], ts_all[k + 1]);
            let (lm, l0, lp) = (ym.ln(), peak.ln(), yp.ln());
            // Divided differences of a parabola through three points.
            let d1 = (l0 - lm) / (t0 - tm);
            let d2 = (lp - l0) / (tp - t0);
            let c2 = (d2 - d1) / (tp - tm);
            if c2 < 0.0 {
                let c1 = d1 - c2 * (t0 + tm);
                let centre = -c1 / (2.0 * c2);
                if (centre - t0).abs() < step {
                    b2 = centre;
                }
                b3 = (-1.0 / c2).max(B3_MIN * 10.0);
            }
        } else if ym > 0.05 * peak || yp > 0.05 * peak {
            let (t1, y1) = if ym > yp {
                (ts_all[k - 1], ym)
            } else {
                (ts_all[k + 1], yp)
            };
            let ratio = (peak / y1).ln();
            if ratio > 0.0 {
                b3 = ((t1 - t0).powi(2) / ratio).max(B3_MIN * 10.0);
            }
        }
    }
    let (lo_t, hi_t) = (
        ts_all[0].min(ts_all[ts_all.len() - 1]),
        ts_all[0].max(ts_all[ts_all.len() - 1]),
    );
    let span = hi_t - lo_t + step;
    let result = match leak {
        None => {
            let mut p = [peak, b2, b3];
            let mut fit: Option<LmFit<3>> = None;
            for _pass in 0..2 {
                // +-4 lobe widths plus two frame steps around the centre.
                let half = 4.0 * (p[2] / 2.0).sqrt() + 2.0 * step;
                let (ts, ys): (Vec<f64>, Vec<f64>) = ts_all
                    .iter()
                    .zip(&raw)
                    .filter(|(&t, _)| (t - p[1]).abs() <= half)
                    .map(|(&t, &y)| (t, y))
                    .unzip();
                if ts.len() < 4 {
                    return (None, 0.0);
                }
                let Some(r) = levenberg_marquardt(
                    &ts,
                    &ys,
                    p,
                    [0.0, lo_t - span, B3_MIN],
                    [f64::INFINITY, hi_t + span, 10.0],
                    opts.max_iter,
                    specular_model,
                ) else {
                    return (None, 0.0);
                };
                p = r.params;
                fit = Some(r);
            }
            fit.map(|r| {
                (
                    SpecularFit {
                        b1: p[0],
                        b2: p[1],
                        b3: p[2],
                        cov: r.covariance(opts.noise_floor),
                        n: r.n,
                        converged: r.converged,
                    },
                    0.0,
                )
            })
        }
        Some(l) => {
            // All usable frames: the leak needs the whole diffuse curve.
            let l = *l;
            let model = move |t: f64, p: &[f64; 4]| -> (f64, [f64; 4]) {
                let (f, g) = specular_model(t, &[p[0], p[1], p[2]]);
                let d = l.at(t);
                (f + p[3] * d, [g[0], g[1], g[2], d])
            };
            levenberg_marquardt(
                &ts_all,
                &raw,
                [peak, b2, b3, c0],
                [0.0, lo_t - span, B3_MIN, -1.0],
                [f64::INFINITY, hi_t + span, 10.0, 1.0],
                opts.max_iter,
                model,
            )
            .map(|r| {
                let c = r.covariance(opts.noise_floor);
                let p = r.params;
                (
                    SpecularFit {
                        b1: p[0],
                        b2: p[1],
                        b3: p[2],
                        cov: [
                            [c[0][0], c[0][1], c[0][2]],
                            [c[1][0], c[1][1], c[1][2]],
                            [c[2][0], c[2][1], c[2][2]],
                        ],
                        n: r.n,
                        converged: r.converged,
                    },
                    p[3],
                )
            })
        }
    };
    match result {
        Some((fit, c)) => (Some(fit), c),
        None => (None, c0),
    }
}

/// Specular reflectance and roughness from (B1, B3) and the normal angle, with
/// first-order standard deviations. Returns (ks, ks_std, sigma_alpha, sigma_alpha_std, resolved).
fn specular_params(
    sp: &SpecularFit,
    angle: f64,
    angle_std: f64,
    sigma_e: f64,
    power: f64,
) -> (f64, f64, f64, f64, bool) {
    let (b1, b3) = (sp.b1, sp.b3);
    let var_b1 = sp.cov[0][0];
    let var_b3 = sp.cov[2][2];
    let cov_13 = sp.cov[0][2];
    let u = b3 / 2.0 - sigma_e * sigma_e; // (2 sigma_alpha)^2
    let u_std = var_b3.sqrt() / 2.0;
    // Resolved: the intrinsic lobe variance is positive beyond 2 std and B3
    // is determined to better than 50 %.
    let resolved = u > 2.0 * u_std && var_b3.sqrt() < 0.5 * b3;
    if !resolved {
        return (f64::NAN, f64::NAN, f64::NAN, f64::NAN, false);
    }
    let sigma_alpha = 0.5 * u.sqrt();
    let dsa_db3 = 1.0 / (8.0 * u.sqrt());
    let sigma_alpha_std = dsa_db3 * var_b3.sqrt();
    // ks = B1 cos(phi) ((B3/2) / u)^(power/2)
    let gain = ((b3 / 2.0) / u).powf(power / 2.0);
    let ks = b1 * angle.cos() * gain;
    // d ln ks / d B1 = 1/B1 ; d ln ks / d B3 = power (1/(2 B3) - 1/(4 u)) ; d ln ks / d phi = -tan(phi)
    let g1 = 1.0 / b1;
    let g3 = power * (1.0 / (2.0 * b3) - 1.0 / (4.0 * u));
    let gp = -angle.tan();
    let rel_var = g1 * g1 * var_b1
        + g3 * g3 * var_b3
        + 2.0 * g1 * g3 * cov_13
        + gp * gp * angle_std * angle_std;
    (
        ks,
        ks.abs() * rel_var.max(0.0).sqrt(),
        sigma_alpha,
        sigma_alpha_std,
        true,
    )
}

/// Wrap an angle to (-pi, pi].
fn wrap(a: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    let mut x = a % two_pi;
    if x > std::f64::consts::PI {
        x -= two_pi;
    } else if x <= -std::f64::consts::PI {
        x += two_pi;
    }
    x
}

/// Fit one pixel from its separated components (EQ39, EQ40) and combine the
/// two normal angle estimates. `diffuse`, `specular`: the scalar component
/// magnitudes per frame; `valid[f]`: frame usable (not saturated, not masked);
/// `saturated[f]`: frame excluded for saturation (only sets FLAG_SATURATED).
pub fn fit_pixel_separated(
    theta: &[f64],
    diffuse: &[f64],
    specular: &[f64],
    valid: &[bool],
    any_saturated: bool,
    opts: &FitOptions,
) -> PixelFit {
    fit_pixel_separated_at(theta, diffuse, specular, valid, any_saturated, 0.0, opts)
}

/// `fit_pixel_separated` for a pixel whose view direction makes the in-plane
/// angle `view_angle` [rad] with the optical axis (pinhole camera; same sign
/// convention as the light angles). The diffuse curve does not depend on the
/// view; the highlight is where the half vector meets the normal,
/// `B2 = 2 phi - view_angle`, and `theta_r = phi - view_angle`.
pub fn fit_pixel_separated_at(
    theta: &[f64],
    diffuse: &[f64],
    specular: &[f64],
    valid: &[bool],
    any_saturated: bool,
    view_angle: f64,
    opts: &FitOptions,
) -> PixelFit {
    let delta = view_angle;
    let mut flags = if any_saturated { FLAG_SATURATED } else { 0 };
    let n_valid = valid.iter().filter(|&&v| v).count();
    if n_valid < 3 {
        return PixelFit::unknown(flags | FLAG_NO_DATA);
    }
    let (tmin, tmax) = sweep_range(theta, valid);

    let dfit = fit_diffuse(theta, diffuse, valid, opts);
    let diffuse_ok = match &dfit {
        Some(d) => {
            d.a1.is_finite()
                && d.a1 > opts.detect_sigma * d.a1_std.max(opts.noise_floor)
                && d.a2_std.is_finite()
        }
        None => false,
    };
    let leak_model = match (&dfit, diffuse_ok) {
        (Some(d), true) => Some(LeakModel { a1: d.a1, a2: d.a2 }),
        _ => None,
    };
    let (sfit, leak) = fit_specular(theta, specular, valid, leak_model.as_ref(), opts);
    let mut spec_in_range = false;
    let specular_ok = match &sfit {
        Some(s) => {
            let b1_std = s.cov[0][0].sqrt();
            let b2_std = s.cov[1][1].sqrt();
            // The centre must be inside the sweep by half a lobe width:
            // a peak at the sweep's end fixes neither B2 nor B3.
            let margin = 0.5 * (s.b3 / 2.0).sqrt();
            spec_in_range = s.b2 > tmin + margin && s.b2 < tmax - margin;
            s.b1 > opts.detect_sigma * b1_std.max(opts.noise_floor)
                && b2_std.is_finite()
                && spec_in_range
        }
        None => false,
    };
    if sfit.is_some() && !spec_in_range {
        flags |= FLAG_SPECULAR_OUT_OF_RANGE;
    }
    let mut out = PixelFit::unknown(0);
    if let (Some(d), true) = (&dfit, diffuse_ok) {
        // The leaked part of the diffuse curve belongs to the diffuse amplitude.
        out.leak = leak;
        out.a1 = d.a1 * (1.0 + leak);
        out.a1_std = d.a1_std * (1.0 + leak).abs();
        out.a2 = wrap(d.a2);
        out.a2_std = d.a2_std;
        out.n_diffuse = d.n as u32;
        if !d.converged {
            flags |= FLAG_FIT_FAILED;
        }
    } else {
        flags |= FLAG_DIFFUSE_ABSENT;
    }
    if let (Some(s), true) = (&sfit, specular_ok) {
        out.b1 = s.b1;
        out.b1_std = s.cov[0][0].sqrt();
        out.b2 = s.b2;
        out.b2_std = s.cov[1][1].sqrt();
        out.b3 = s.b3;
        out.b3_std = s.cov[2][2].sqrt();
        out.n_specular = s.n as u32;
        if !s.converged {
            flags |= FLAG_FIT_FAILED;
        }
    } else {
        flags |= FLAG_SPECULAR_ABSENT;
    }

    // Normal angle: inverse-variance mean of A2 and B2/2.
    match (diffuse_ok, specular_ok) {
        (true, true) => {
            let (pd, vd) = (out.a2, out.a2_std * out.a2_std);
            let (ps, vs) = ((out.b2 + delta) / 2.0, out.b2_std * out.b2_std / 4.0);
            let w = 1.0 / vd + 1.0 / vs;
            out.angle = (pd / vd + ps / vs) / w;
            let mut var = 1.0 / w;
            let diff = pd - ps;
            if diff.abs() > 4.0 * (vd + vs).sqrt() {
                flags |= FLAG_INCONSISTENT;
                var = var.max(diff * diff / 4.0);
            }
            out.angle_std = var.sqrt();
            out.material = MATERIAL_DIELECTRIC;
        }
        (true, false) => {
            out.angle = out.a2;
            out.angle_std = out.a2_std;
            // Matte only if the highlight (at 2 phi) would have been inside the sweep.
            let expected = 2.0 * out.angle - delta;
            if expected > tmin && expected < tmax && flags & FLAG_SPECULAR_OUT_OF_RANGE == 0 {
                out.material = MATERIAL_MATTE;
            }
        }
        (false, true) => {
            out.angle = (out.b2 + delta) / 2.0;
            out.angle_std = out.b2_std / 2.0;
            // Metal only when the diffuse fit had light to work with: the
            // surface faced the light in enough frames (not a dark pixel).
            out.material = MATERIAL_METAL;
        }
        (false, false) => {
            flags |= FLAG_DARK;
            out.flags = flags;
            out.material = MATERIAL_UNKNOWN;
            return out;
        }
    }
    if specular_ok {
        let s = sfit.as_ref().unwrap();
        let theta_r = out.angle - delta;
        let (ks, ks_std, sa, sa_std, resolved) =
            specular_params(s, theta_r, out.angle_std, opts.sigma_e, opts.ks_gain_power);
        if !resolved {
            flags |= FLAG_ROUGHNESS_UNRESOLVED;
            if opts.sigma_e == 0.0 {
                // A point source gives K_S without the roughness.
                out.ks = s.b1 * theta_r.cos();
                out.ks_std = out.ks.abs()
                    * ((out.b1_std / s.b1).powi(2) + (theta_r.tan() * out.angle_std).powi(2))
                        .sqrt();
            }
        } else {
            out.ks = ks;
            out.ks_std = ks_std;
            out.sigma_alpha = sa;
            out.sigma_alpha_std = sa_std;
        }
    }
    out.flags = flags;
    out
}

fn sweep_range(theta: &[f64], valid: &[bool]) -> (f64, f64) {
    theta
        .iter()
        .zip(valid)
        .filter(|(_, &v)| v)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), (&t, _)| {
            (lo.min(t), hi.max(t))
        })
}

/// Joint fit of both components to the unseparated intensity (the thesis's
/// point of comparison): `A1 cos(theta - phi) + B1 exp(-(theta - 2 phi)^2 / B3)`
/// over the frames where the surface is lit. Several starts (diffuse-dominated
/// and specular-dominated readings of the brightest frame, the linear cosine
/// fit); the lowest residual wins. Component presence, material and roughness
/// are decided as in the separated fit.
pub fn fit_pixel_joint(
    theta: &[f64],
    intensity: &[f64],
    valid: &[bool],
    any_saturated: bool,
    opts: &FitOptions,
) -> PixelFit {
    fit_pixel_joint_at(theta, intensity, valid, any_saturated, 0.0, opts)
}

/// `fit_pixel_joint` for a pixel with in-plane view angle `view_angle` [rad]
/// (see `fit_pixel_separated_at`).
pub fn fit_pixel_joint_at(
    theta: &[f64],
    intensity: &[f64],
    valid: &[bool],
    any_saturated: bool,
    view_angle: f64,
    opts: &FitOptions,
) -> PixelFit {
    let delta = view_angle;
    let joint_model = move |t: f64, p: &[f64; 4]| joint_model_at(t, p, delta);
    let mut flags = if any_saturated { FLAG_SATURATED } else { 0 };
    let usable: Vec<usize> = (0..theta.len())
        .filter(|&f| valid[f] && intensity[f].is_finite())
        .collect();
    if usable.len() < 5 {
        return PixelFit::unknown(flags | FLAG_NO_DATA);
    }
    let (tmin, tmax) = sweep_range(theta, valid);
    let ys_all: Vec<f64> = usable.iter().map(|&f| intensity[f]).collect();
    let (k, &peak) = ys_all
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .unwrap();
    if peak <= opts.detect_sigma * opts.noise_floor {
        return PixelFit::unknown(flags | FLAG_DARK);
    }
    let tpeak = theta[usable[k]];
    let step = (tmax - tmin) / (usable.len() - 1).max(1) as f64;
    let b3_0 = (2.0 * (2.0 * step).powi(2)).max(1e-4);
    let mut starts: Vec<[f64; 4]> = if opts.joint_multistart {
        vec![
            [0.5 * peak, tpeak, 0.5 * peak, b3_0],
            [0.1 * peak, (tpeak + delta) / 2.0, 0.9 * peak, b3_0],
            [0.9 * peak, tpeak, 0.1 * peak, 4.0 * b3_0],
        ]
    } else {
        vec![[0.5 * peak, (tpeak + delta) / 2.0, 0.5 * peak, b3_0]]
    };
    let lit: (Vec<f64>, Vec<f64>) = usable
        .iter()
        .filter(|&&f| intensity[f] > 0.1 * peak)
        .map(|&f| (theta[f], intensity[f]))
        .unzip();
    let half_window = std::f64::consts::FRAC_PI_2 - opts.terminator_margin;
    let mut usable = usable;
    if let Some((a, ph)) = cosine_guess(&lit.0, &lit.1) {
        if opts.joint_multistart {
            starts.push([a, ph, 0.1 * a, b3_0]);
        }
        // Cast shadows: black frames (indoors there is no ambient light) where
        // the lit frames' cosine predicts a clearly lit surface. The highlight
        // can only make the cosine too bright, so the test keeps to black frames.
        let black = (opts.detect_sigma * opts.noise_floor).max(0.02 * peak);
        usable.retain(|&f| {
            let pred = a * (theta[f] - ph).cos();
            !((theta[f] - ph).abs() < half_window && intensity[f] < black && pred > 0.2 * peak)
        });
        if usable.len() < 5 {
            return PixelFit::unknown(flags | FLAG_NO_DATA);
        }
    }
    let usable = usable;
    let window = |p: &[f64; 4]| -> (Vec<f64>, Vec<f64>) {
        usable
            .iter()
            .filter(|&&f| (theta[f] - p[1]).abs() < half_window)
            .map(|&f| (theta[f], intensity[f]))
            .unzip()
    };
    let lower = [0.0, -std::f64::consts::FRAC_PI_2, 0.0, B3_MIN];
    let upper = [
        f64::INFINITY,
        std::f64::consts::FRAC_PI_2,
        f64::INFINITY,
        10.0,
    ];
    // Residual variance (windows may differ between starts).
    let score = |r: &LmFit<4>| r.rss / (r.n.saturating_sub(4).max(1)) as f64;
    // A short run from every start, then the best one polished in its own window.
    let mut best: Option<LmFit<4>> = None;
    for p0 in starts {
        let (ts, ys) = window(&p0);
        if let Some(r) = levenberg_marquardt(&ts, &ys, p0, lower, upper, 15, joint_model) {
            if best.as_ref().is_none_or(|b| score(&r) < score(b)) {
                best = Some(r);
            }
        }
    }
    if let Some(b) = best {
        let (ts, ys) = window(&b.params);
        best = levenberg_marquardt(&ts, &ys, b.params, lower, upper, opts.max_iter, joint_model);
    }
    let Some(r) = best else {
        // No lobe to identify (B1 at 0 leaves B3 undetermined, a singular
        // normal matrix): the intensity is the diffuse curve alone.
        return joint_diffuse_only(theta, intensity, valid, tmin, tmax, delta, flags, opts);
    };
    // Parsimony: without colour, a broad lobe centred near the diffuse peak
    // looks like a cosine (exp(-x^2/2) ~ cos x). Keep the lobe only if it
    // explains the data significantly better than EQ39 alone on the same
    // frames (F statistic of the two extra parameters above detect_sigma^2 / 2).
    {
        let (ts, ys) = window(&r.params);
        let rss_j: f64 = ts
            .iter()
            .zip(&ys)
            .map(|(&t, &y)| (y - joint_model(t, &r.params).0).powi(2))
            .sum();
        let d0 = [r.params[0].max(1e-12) + r.params[2], r.params[1]];
        let rss_d = levenberg_marquardt(
            &ts,
            &ys,
            d0,
            [0.0, -std::f64::consts::FRAC_PI_2],
            [f64::INFINITY, std::f64::consts::FRAC_PI_2],
            opts.max_iter,
            diffuse_model,
        )
        .map_or(f64::INFINITY, |d| d.rss);
        let dof = ts.len().saturating_sub(4).max(1) as f64;
        let s2 = (rss_j / dof).max(opts.noise_floor * opts.noise_floor);
        if (rss_d - rss_j) / 2.0 < 0.5 * opts.detect_sigma * opts.detect_sigma * s2 {
            return joint_diffuse_only(theta, intensity, valid, tmin, tmax, delta, flags, opts);
        }
    }
    let cov = r.covariance(opts.noise_floor);
    let p = r.params;
    let mut out = PixelFit::unknown(0);
    out.angle = p[1];
    out.angle_std = cov[1][1].sqrt();
    out.n_diffuse = r.n as u32;
    out.n_specular = r.n as u32;
    if !r.converged {
        flags |= FLAG_FIT_FAILED;
    }
    let diffuse_ok = p[0] > opts.detect_sigma * cov[0][0].sqrt().max(opts.noise_floor);
    let margin = 0.5 * (p[3] / 2.0).sqrt();
    let centre = 2.0 * p[1] - delta;
    let spec_in_range = centre > tmin + margin && centre < tmax - margin;
    let specular_ok =
        p[2] > opts.detect_sigma * cov[2][2].sqrt().max(opts.noise_floor) && spec_in_range;
    if diffuse_ok {
        out.a1 = p[0];
        out.a1_std = cov[0][0].sqrt();
        out.a2 = p[1];
        out.a2_std = out.angle_std;
    } else {
        flags |= FLAG_DIFFUSE_ABSENT;
    }
    if !spec_in_range {
        flags |= FLAG_SPECULAR_OUT_OF_RANGE;
    }
    if specular_ok {
        out.b1 = p[2];
        out.b1_std = cov[2][2].sqrt();
        out.b2 = centre;
        out.b2_std = 2.0 * out.angle_std;
        out.b3 = p[3];
        out.b3_std = cov[3][3].sqrt();
        let sp = SpecularFit {
            b1: p[2],
            b2: centre,
            b3: p[3],
            cov: [
                [cov[2][2], 2.0 * cov[2][1], cov[2][3]],
                [2.0 * cov[1][2], 4.0 * cov[1][1], 2.0 * cov[1][3]],
                [cov[3][2], 2.0 * cov[3][1], cov[3][3]],
            ],
            n: r.n,
            converged: r.converged,
        };
        let (ks, ks_std, sa, sa_std, resolved) = specular_params(
            &sp,
            out.angle - delta,
            out.angle_std,
            opts.sigma_e,
            opts.ks_gain_power,
        );
        if resolved {
            out.ks = ks;
            out.ks_std = ks_std;
            out.sigma_alpha = sa;
            out.sigma_alpha_std = sa_std;
        } else {
            flags |= FLAG_ROUGHNESS_UNRESOLVED;
        }
    } else {
        flags |= FLAG_SPECULAR_ABSENT;
    }
    out.material = match (diffuse_ok, specular_ok) {
        (true, true) => MATERIAL_DIELECTRIC,
        (true, false) => {
            let expected = centre;
            if expected > tmin && expected < tmax {
                MATERIAL_MATTE
            } else {
                MATERIAL_UNKNOWN
            }
        }
        (false, true) => MATERIAL_METAL,
        (false, false) => {
            flags |= FLAG_DARK;
            out.angle = f64::NAN;
            out.angle_std = f64::NAN;
            MATERIAL_UNKNOWN
        }
    };
    out.flags = flags;
    out
}

/// The joint fit's fallback when no specular lobe is identifiable: EQ39 on the
/// unseparated intensity.
#[allow(clippy::too_many_arguments)]
fn joint_diffuse_only(
    theta: &[f64],
    intensity: &[f64],
    valid: &[bool],
    tmin: f64,
    tmax: f64,
    delta: f64,
    mut flags: u16,
    opts: &FitOptions,
) -> PixelFit {
    flags |= FLAG_SPECULAR_ABSENT;
    let Some(d) = fit_diffuse(theta, intensity, valid, opts) else {
        return PixelFit::unknown(flags | FLAG_FIT_FAILED);
    };
    if !(d.a1 > opts.detect_sigma * d.a1_std.max(opts.noise_floor) && d.a2_std.is_finite()) {
        return PixelFit::unknown(flags | FLAG_DARK | FLAG_DIFFUSE_ABSENT);
    }
    let mut out = PixelFit::unknown(0);
    out.angle = d.a2;
    out.angle_std = d.a2_std;
    out.a1 = d.a1;
    out.a1_std = d.a1_std;
    out.a2 = d.a2;
    out.a2_std = d.a2_std;
    out.n_diffuse = d.n as u32;
    if !d.converged {
        flags |= FLAG_FIT_FAILED;
    }
    let expected = 2.0 * d.a2 - delta;
    out.material = if expected > tmin && expected < tmax {
        MATERIAL_MATTE
    } else {
        flags |= FLAG_SPECULAR_OUT_OF_RANGE;
        MATERIAL_UNKNOWN
    };
    out.flags = flags;
    out
}

// ---------------------------------------------------------------------------
// Whole-image drivers (rayon over pixels)
// ---------------------------------------------------------------------------

fn check_layout(theta: &[f64], len: usize, n_pixels: usize, what: &str) -> KernelResult<()> {
    if theta.is_empty() {
        return Err(KernelError::InvalidInput(
            "theta: need at least one light angle".into(),
        ));
    }
    if len != theta.len() * n_pixels {
        return Err(KernelError::InvalidInput(format!(
            "{what}: expected {} x {} = {} values (frames x pixels), got {len}",
            theta.len(),
            n_pixels,
            theta.len() * n_pixels
        )));
    }
    if theta.iter().any(|t| !t.is_finite()) {
        return Err(KernelError::InvalidInput(
            "theta: light angles must be finite".into(),
        ));
    }
    Ok(())
}

/// Per-pixel in-plane view angles: empty (orthographic) or one per pixel.
fn check_views(view_angles: &[f64], n_pixels: usize) -> KernelResult<()> {
    if !view_angles.is_empty() && view_angles.len() != n_pixels {
        return Err(KernelError::InvalidInput(format!(
            "view_angles: expected none (orthographic) or {n_pixels} values, got {}",
            view_angles.len()
        )));
    }
    if view_angles.iter().any(|v| !v.is_finite() || v.abs() >= 1.5) {
        return Err(KernelError::InvalidInput(
            "view_angles: must be finite and within +-1.5 rad".into(),
        ));
    }
    Ok(())
}

/// Gather pixel `i`'s samples from frame-major (F, N) arrays.
fn gather(src: &[f32], f_count: usize, n: usize, i: usize, out: &mut [f64]) {
    for f in 0..f_count {
        out[f] = src[f * n + i] as f64;
    }
}

/// Fit every pixel from separated components. `diffuse`, `specular`: (F, N)
/// frame-major scalar magnitudes; `valid`, `saturated`: (F, N) masks (a frame
/// is used where `valid`; `saturated` only sets FLAG_SATURATED).
#[allow(clippy::too_many_arguments)]
pub fn fit_separated(
    theta: &[f64],
    diffuse: &[f32],
    specular: &[f32],
    valid: &[bool],
    saturated: &[bool],
    view_angles: &[f64],
    n_pixels: usize,
    opts: &FitOptions,
) -> KernelResult<Vec<PixelFit>> {
    check_views(view_angles, n_pixels)?;
    check_layout(theta, diffuse.len(), n_pixels, "diffuse")?;
    check_layout(theta, specular.len(), n_pixels, "specular")?;
    check_layout(theta, valid.len(), n_pixels, "valid")?;
    check_layout(theta, saturated.len(), n_pixels, "saturated")?;
    let f_count = theta.len();
    let out = (0..n_pixels)
        .into_par_iter()
        .with_min_len(64)
        .map_init(
            || (vec![0.0; f_count], vec![0.0; f_count], vec![false; f_count]),
            |(gd, gs, vd), i| {
                gather(diffuse, f_count, n_pixels, i, gd);
                gather(specular, f_count, n_pixels, i, gs);
                let mut any_sat = false;
                for f in 0..f_count {
                    vd[f] = valid[f * n_pixels + i];
                    any_sat |= saturated[f * n_pixels + i];
                }
                let view = view_angles.get(i).copied().unwrap_or(0.0);
                fit_pixel_separated_at(theta, gd, gs, vd, any_sat, view, opts)
            },
        )
        .collect();
    Ok(out)
}

/// Joint fit of every pixel to its unseparated intensity (F, N).
pub fn fit_joint(
    theta: &[f64],
    intensity: &[f32],
    valid: &[bool],
    saturated: &[bool],
    view_angles: &[f64],
    n_pixels: usize,
    opts: &FitOptions,
) -> KernelResult<Vec<PixelFit>> {
    check_views(view_angles, n_pixels)?;
    check_layout(theta, intensity.len(), n_pixels, "intensity")?;
    check_layout(theta, valid.len(), n_pixels, "valid")?;
    check_layout(theta, saturated.len(), n_pixels, "saturated")?;
    let f_count = theta.len();
    let out = (0..n_pixels)
        .into_par_iter()
        .with_min_len(64)
        .map_init(
            || (vec![0.0; f_count], vec![false; f_count]),
            |(gi, vd), i| {
                gather(intensity, f_count, n_pixels, i, gi);
                let mut any_sat = false;
                for f in 0..f_count {
                    vd[f] = valid[f * n_pixels + i];
                    any_sat |= saturated[f * n_pixels + i];
                }
                let view = view_angles.get(i).copied().unwrap_or(0.0);
                fit_pixel_joint_at(theta, gi, vd, any_sat, view, opts)
            },
        )
        .collect();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Light angles -80..80 deg in 4 deg steps (41 frames).
    fn sweep() -> Vec<f64> {
        (0..41)
            .map(|i| (-80.0 + 4.0 * i as f64).to_radians())
            .collect()
    }

    /// Deterministic pseudo-random normal deviates (xorshift + Box-Muller).
    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
        fn normal(&mut self) -> f64 {
            let u1 = self.uniform().max(1e-300);
            let u2 = self.uniform();
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        }
    }

    /// Noiseless components of a surface with in-plane normal angle phi.
    fn components(
        theta: &[f64],
        phi: f64,
        kd: f64,
        ks: f64,
        sigma_alpha: f64,
    ) -> (Vec<f64>, Vec<f64>) {
        let d = theta
            .iter()
            .map(|&t| kd * (t - phi).cos().max(0.0))
            .collect();
        let s = theta
            .iter()
            .map(|&t| {
                let alpha = t / 2.0 - phi;
                ks / phi.cos() * (-alpha * alpha / (2.0 * sigma_alpha * sigma_alpha)).exp()
            })
            .collect();
        (d, s)
    }

    #[test]
    fn cholesky_inverse_matches_identity() {
        let a = [[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]];
        let inv = spd_inverse(&a).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                let v: f64 = (0..3).map(|k| a[i][k] * inv[k][j]).sum();
                assert!((v - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
        assert!(spd_inverse(&[[1.0, 1.0], [1.0, 1.0]]).is_none());
    }

    #[test]
    fn analytic_jacobians_match_finite_differences() {
        let h = 1e-6;
        let pj = [0.7, 0.3, 1.5, 0.02];
        for &t in &[-0.5, 0.1, 0.55, 0.9] {
            let (_, g) = joint_model(t, &pj);
            for k in 0..4 {
                let (mut a, mut b) = (pj, pj);
                a[k] += h;
                b[k] -= h;
                let fd = (joint_model(t, &a).0 - joint_model(t, &b).0) / (2.0 * h);
                assert!((fd - g[k]).abs() < 1e-5 * (1.0 + g[k].abs()), "joint d{k}");
            }
            let ps = [1.5, 0.6, 0.02];
            let (_, g) = specular_model(t, &ps);
            for k in 0..3 {
                let (mut a, mut b) = (ps, ps);
                a[k] += h;
                b[k] -= h;
                let fd = (specular_model(t, &a).0 - specular_model(t, &b).0) / (2.0 * h);
                assert!(
                    (fd - g[k]).abs() < 1e-5 * (1.0 + g[k].abs()),
                    "specular d{k}"
                );
            }
            let pd = [0.8, 0.2];
            let (_, g) = diffuse_model(t, &pd);
            for k in 0..2 {
                let (mut a, mut b) = (pd, pd);
                a[k] += h;
                b[k] -= h;
                let fd = (diffuse_model(t, &a).0 - diffuse_model(t, &b).0) / (2.0 * h);
                assert!((fd - g[k]).abs() < 1e-6, "diffuse d{k}");
            }
        }
    }

    #[test]
    fn noiseless_shiny_pixel_recovers_all_parameters() {
        let theta = sweep();
        let phi = 20f64.to_radians();
        let (d, s) = components(&theta, phi, 0.6, 0.3, 0.06);
        let valid = vec![true; theta.len()];
        let fit = fit_pixel_separated(&theta, &d, &s, &valid, false, &FitOptions::default());
        assert_eq!(fit.material, MATERIAL_DIELECTRIC);
        assert!((fit.angle - phi).abs() < 1e-6, "angle {}", fit.angle);
        assert!((fit.a1 - 0.6).abs() < 1e-6);
        // B3 = 8 sigma_alpha^2 for a point source.
        assert!((fit.b3 - 8.0 * 0.06f64.powi(2)).abs() < 1e-6);
        assert!((fit.sigma_alpha - 0.06).abs() < 1e-6);
        assert!((fit.ks - 0.3).abs() < 1e-6);
        assert_eq!(
            fit.flags & (FLAG_DIFFUSE_ABSENT | FLAG_SPECULAR_ABSENT | FLAG_INCONSISTENT),
            0
        );
    }

    #[test]
    fn diffuser_width_is_removed_from_roughness() {
        // Specular lobe convolved with a Gaussian source of std sigma_e (unit
        // energy): variance (2 sa)^2 + se^2, peak scaled by 2 sa / s.
        let theta = sweep();
        let (phi, sa, se, ks) = (0.1f64, 0.05f64, 0.08f64, 0.4f64);
        let s2 = (2.0 * sa).powi(2) + se * se;
        let spec: Vec<f64> = theta
            .iter()
            .map(|&t| {
                ks / phi.cos() * (2.0 * sa) / s2.sqrt()
                    * (-(t - 2.0 * phi).powi(2) / (2.0 * s2)).exp()
            })
            .collect();
        let diff: Vec<f64> = theta
            .iter()
            .map(|&t| 0.5 * (t - phi).cos().max(0.0))
            .collect();
        let opts = FitOptions {
            sigma_e: se,
            ks_gain_power: 1.0,
            ..FitOptions::default()
        };
        let fit = fit_pixel_separated(&theta, &diff, &spec, &vec![true; theta.len()], false, &opts);
        assert!(
            (fit.sigma_alpha - sa).abs() < 1e-6,
            "sa {}",
            fit.sigma_alpha
        );
        assert!((fit.ks - ks).abs() < 1e-6, "ks {}", fit.ks);
    }

    #[test]
    fn noisy_pixels_normal_error_and_uncertainty_are_consistent() {
        // 0.5 % noise (of the diffuse amplitude): the angle error must be within
        // 0.5 deg, and the reported std must explain the errors (z-scores rms < 2).
        let theta = sweep();
        let mut rng = Rng(0x9e3779b97f4a7c15);
        let mut z2 = 0.0;
        let trials = 200;
        let mut worst: f64 = 0.0;
        for k in 0..trials {
            let phi = (-35.0 + 70.0 * (k as f64) / trials as f64).to_radians();
            let (mut d, mut s) = components(&theta, phi, 0.5, 0.25, 0.08);
            for v in d.iter_mut().chain(s.iter_mut()) {
                *v += 0.0025 * rng.normal();
            }
            let opts = FitOptions {
                noise_floor: 1e-4,
                ..FitOptions::default()
            };
            let fit = fit_pixel_separated(&theta, &d, &s, &vec![true; theta.len()], false, &opts);
            assert!(fit.angle.is_finite());
            let err = fit.angle - phi;
            worst = worst.max(err.abs());
            z2 += (err / fit.angle_std).powi(2);
        }
        assert!(worst.to_degrees() < 0.5, "worst {}", worst.to_degrees());
        let z_rms = (z2 / trials as f64).sqrt();
        assert!(z_rms < 2.0 && z_rms > 0.3, "z rms {z_rms}");
    }

    #[test]
    fn matte_metal_and_dark_pixels_are_labelled() {
        let theta = sweep();
        let valid = vec![true; theta.len()];
        let opts = FitOptions::default();
        let phi = 0.15;
        let (d, s) = components(&theta, phi, 0.5, 0.3, 0.05);
        let zeros = vec![0.0; theta.len()];
        let matte = fit_pixel_separated(&theta, &d, &zeros, &valid, false, &opts);
        assert_eq!(matte.material, MATERIAL_MATTE);
        assert!(matte.flags & FLAG_SPECULAR_ABSENT != 0);
        assert!(matte.sigma_alpha.is_nan() && matte.ks.is_nan());
        assert!((matte.angle - phi).abs() < 1e-6);
        let metal = fit_pixel_separated(&theta, &zeros, &s, &valid, false, &opts);
        assert_eq!(metal.material, MATERIAL_METAL);
        assert!(metal.flags & FLAG_DIFFUSE_ABSENT != 0);
        assert!((metal.angle - phi).abs() < 1e-6);
        assert!(metal.a1.is_nan());
        let dark = fit_pixel_separated(&theta, &zeros, &zeros, &valid, false, &opts);
        assert!(dark.angle.is_nan() && dark.flags & FLAG_DARK != 0);
        assert_eq!(dark.material, MATERIAL_UNKNOWN);
        // One frame only.
        let one = fit_pixel_separated(&theta[..1], &d[..1], &s[..1], &valid[..1], false, &opts);
        assert!(one.angle.is_nan() && one.flags & FLAG_NO_DATA != 0);
    }

    #[test]
    fn highlight_outside_the_sweep_is_not_called_matte() {
        // phi = 50 deg: the highlight would be at 100 deg, beyond the 80 deg sweep.
        let theta = sweep();
        let phi = 50f64.to_radians();
        let (d, s) = components(&theta, phi, 0.5, 0.3, 0.05);
        let fit = fit_pixel_separated(
            &theta,
            &d,
            &s,
            &vec![true; theta.len()],
            false,
            &FitOptions::default(),
        );
        assert_eq!(fit.material, MATERIAL_UNKNOWN);
        assert!(fit.flags & FLAG_SPECULAR_ABSENT != 0);
        assert!((fit.angle - phi).abs() < 1e-6);
    }

    #[test]
    fn saturated_peak_frames_are_excluded() {
        let theta = sweep();
        let phi = 0.2;
        let (d, mut s) = components(&theta, phi, 0.5, 0.3, 0.07);
        let mut valid = vec![true; theta.len()];
        // Corrupt the two frames nearest the peak (as clipping would) and mark them.
        let mut idx: Vec<usize> = (0..theta.len()).collect();
        idx.sort_by(|&a, &b| {
            (theta[a] - 2.0 * phi)
                .abs()
                .total_cmp(&(theta[b] - 2.0 * phi).abs())
        });
        for &f in &idx[..2] {
            s[f] = 0.1;
            valid[f] = false;
        }
        let fit = fit_pixel_separated(&theta, &d, &s, &valid, true, &FitOptions::default());
        assert!(fit.flags & FLAG_SATURATED != 0);
        assert!((fit.angle - phi).abs() < 1e-4, "angle {}", fit.angle);
        assert!((fit.sigma_alpha - 0.07).abs() < 1e-4);
    }

    #[test]
    fn cast_shadow_frames_are_rejected() {
        let theta = sweep();
        let phi = -0.1;
        let (mut d, s) = components(&theta, phi, 0.5, 0.3, 0.05);
        for v in d.iter_mut().skip(30).take(4) {
            *v = 0.0;
        }
        let fit = fit_pixel_separated(
            &theta,
            &d,
            &s,
            &vec![true; theta.len()],
            false,
            &FitOptions::default(),
        );
        assert!((fit.a2 - phi).abs() < 1e-6, "a2 {}", fit.a2);
        assert!((fit.a1 - 0.5).abs() < 1e-6);
    }

    #[test]
    fn joint_fit_recovers_noiseless_sum_and_metal() {
        let theta = sweep();
        let phi = 15f64.to_radians();
        let (d, s) = components(&theta, phi, 0.5, 0.3, 0.06);
        let sum: Vec<f64> = d.iter().zip(&s).map(|(a, b)| a + b).collect();
        let valid = vec![true; theta.len()];
        let fit = fit_pixel_joint(&theta, &sum, &valid, false, &FitOptions::default());
        assert_eq!(fit.material, MATERIAL_DIELECTRIC);
        assert!(
            (fit.angle - phi).abs() < 1e-6,
            "angle {}",
            fit.angle.to_degrees()
        );
        assert!((fit.sigma_alpha - 0.06).abs() < 1e-5);
        let metal = fit_pixel_joint(&theta, &s, &valid, false, &FitOptions::default());
        assert_eq!(metal.material, MATERIAL_METAL);
        assert!((metal.angle - phi).abs() < 1e-6);
    }

    #[test]
    fn diffuse_leaked_into_the_specular_component_is_undone() {
        // A diffuse colour estimated 8 % toward K_S moves 8 % of the diffuse
        // curve into the specular component (and removes it from the diffuse).
        let theta = sweep();
        let (phi, kd, ks, sa) = (0.3f64, 0.5, 0.3, 0.1);
        let (d, s) = components(&theta, phi, kd, ks, sa);
        let c = 0.08;
        let d_obs: Vec<f64> = d.iter().map(|v| v * (1.0 - c)).collect();
        let s_obs: Vec<f64> = s.iter().zip(&d).map(|(a, b)| a + c * b).collect();
        let fit = fit_pixel_separated(
            &theta,
            &d_obs,
            &s_obs,
            &vec![true; theta.len()],
            false,
            &FitOptions::default(),
        );
        assert!((fit.leak - c / (1.0 - c)).abs() < 1e-6, "leak {}", fit.leak);
        assert!((fit.a1 - kd).abs() < 1e-6, "a1 {}", fit.a1);
        assert!((fit.sigma_alpha - sa).abs() < 1e-6);
        assert!((fit.ks - ks).abs() < 1e-6);
        assert!((fit.angle - phi).abs() < 1e-7);
    }

    #[test]
    fn isotropic_patch_source_lowers_the_peak_twice() {
        // A 2-D Gaussian patch of per-axis width se: in-plane width grows as
        // in the line case, and the out-of-plane spread lowers the in-plane
        // peak by another 2 sa / s (ks_gain_power = 2).
        let theta = sweep();
        let (phi, sa, se, ks) = (-0.1f64, 0.06f64, 0.05f64, 0.5f64);
        let s2 = (2.0 * sa).powi(2) + se * se;
        let spec: Vec<f64> = theta
            .iter()
            .map(|&t| {
                ks / phi.cos() * (2.0 * sa).powi(2) / s2
                    * (-(t - 2.0 * phi).powi(2) / (2.0 * s2)).exp()
            })
            .collect();
        let diff: Vec<f64> = theta
            .iter()
            .map(|&t| 0.4 * (t - phi).cos().max(0.0))
            .collect();
        let opts = FitOptions {
            sigma_e: se,
            ks_gain_power: 2.0,
            ..FitOptions::default()
        };
        let fit = fit_pixel_separated(&theta, &diff, &spec, &vec![true; theta.len()], false, &opts);
        assert!(
            (fit.sigma_alpha - sa).abs() < 1e-6 && (fit.ks - ks).abs() < 1e-6,
            "{fit:?}"
        );
    }

    #[test]
    fn perspective_view_angle_moves_the_highlight_not_the_diffuse() {
        // Pixel seen at in-plane view angle delta: half vector at (a + delta)/2,
        // highlight at a = 2 phi - delta, theta_r = phi - delta.
        let theta = sweep();
        let (phi, delta, ks, sa) = (0.2f64, -0.15f64, 0.3, 0.07);
        let d: Vec<f64> = theta
            .iter()
            .map(|&t| 0.5 * (t - phi).cos().max(0.0))
            .collect();
        let s: Vec<f64> = theta
            .iter()
            .map(|&t| {
                let alpha = (t + delta) / 2.0 - phi;
                ks / (phi - delta).cos() * (-alpha * alpha / (2.0 * sa * sa)).exp()
            })
            .collect();
        let valid = vec![true; theta.len()];
        let opts = FitOptions::default();
        let fit = fit_pixel_separated_at(&theta, &d, &s, &valid, false, delta, &opts);
        assert!((fit.angle - phi).abs() < 1e-7 && fit.flags & FLAG_INCONSISTENT == 0);
        assert!((fit.ks - ks).abs() < 1e-6 && (fit.sigma_alpha - sa).abs() < 1e-6);
        let sum: Vec<f64> = d.iter().zip(&s).map(|(a, b)| a + b).collect();
        let joint = fit_pixel_joint_at(&theta, &sum, &valid, false, delta, &opts);
        assert!((joint.angle - phi).abs() < 1e-6, "{}", joint.angle);
        // Ignoring the view angle makes the two estimates disagree.
        let ortho = fit_pixel_separated(&theta, &d, &s, &valid, false, &opts);
        assert!(ortho.flags & FLAG_INCONSISTENT != 0);
    }

    #[test]
    fn image_driver_matches_per_pixel_and_checks_shapes() {
        let theta = sweep();
        let f = theta.len();
        let n = 3;
        let phis = [-0.3, 0.0, 0.25];
        let mut dif = vec![0f32; f * n];
        let mut spe = vec![0f32; f * n];
        for (i, &phi) in phis.iter().enumerate() {
            let (d, s) = components(&theta, phi, 0.5, 0.3, 0.06);
            for k in 0..f {
                dif[k * n + i] = d[k] as f32;
                spe[k * n + i] = s[k] as f32;
            }
        }
        let valid = vec![true; f * n];
        let sat = vec![false; f * n];
        let out = fit_separated(
            &theta,
            &dif,
            &spe,
            &valid,
            &sat,
            &[],
            n,
            &FitOptions::default(),
        )
        .unwrap();
        for (i, &phi) in phis.iter().enumerate() {
            assert!((out[i].angle - phi).abs() < 1e-5, "pixel {i}");
        }
        assert!(fit_separated(
            &theta,
            &dif[1..],
            &spe,
            &valid,
            &sat,
            &[],
            n,
            &FitOptions::default()
        )
        .is_err());
    }
}
