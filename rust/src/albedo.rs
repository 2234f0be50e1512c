//! In-plane shading and per-pixel sky offset on a near-great-circle sun path.
//!
//! At the equinox every sun direction of the day lies in a plane through the
//! origin (pole `p`, `p . s_f = sin(delta) ~ 0`). A Lambertian pixel then shows
//!
//! ```text
//!     y_f = E_f max(0, m . s_f) + c g_f,    m = rho n_perp  (in the path plane)
//! ```
//!
//! with `E_f` the sun's irradiance, `g_f` the sky's irradiance profile and `c`
//! the pixel's sky coefficient (its albedo times its view of the sky and the
//! ground). The normal's component along `p` has no effect on the shading, so
//! a free per-pixel sky offset is *not* confounded with the normal here (it is
//! on any other day, see DESIGN.md): `m` (2 unknowns) and `c` (1) are fitted per
//! pixel by robust linear least squares, frames in attached shadow (`m . s_f <=
//! 0`) and cast shadow (far below the model while lit) counting as sky-only
//! samples, bright outliers (highlights) rejected. What the kernel cannot give
//! is `|n_p| = sqrt(1 - |m|^2 / rho^2)` and its sign: that is the job of
//! `solargonio.albedo` (albedo evidence, visibility, integrability).
//!
//! Frames: vectors in the OpenCV camera frame; data frame-major `(F, P)`.

use crate::error::{KernelError, KernelResult};
use crate::normals::{cross, dot, normalize, scale, sub, V3};
use rayon::prelude::*;

/// Per-sample state of the in-plane fit.
pub mod sample_state {
    /// Invalid (clipped, masked out or non-finite): unused.
    pub const INVALID: u8 = 0;
    /// Lit by the sun and consistent with the model.
    pub const LIT: u8 = 1;
    /// In attached shadow (`m . s <= 0`): sky only.
    pub const ATTACHED: u8 = 2;
    /// Lit by the model but far below it: a cast shadow, sky only.
    pub const CAST: u8 = 3;
    /// Far above the model (highlight residue): rejected.
    pub const BRIGHT: u8 = 4;
}

/// Flag bits of `InPlaneFit::flags`.
pub mod inplane_flags {
    /// Outside the mask.
    pub const OUTSIDE: u16 = 1;
    /// Fewer than `min_lit` lit samples: unknown.
    pub const TOO_FEW_LIT: u16 = 2;
    /// No sky-only sample: the sky coefficient rests on the lit frames alone.
    pub const NO_SKY_SAMPLE: u16 = 4;
    /// The sample states did not settle within the iterations.
    pub const NOT_CONVERGED: u16 = 8;
    /// The brightest valid sample is below `low_signal` noise sigmas.
    pub const LOW_SIGNAL: u16 = 16;
    /// The unconstrained sky coefficient was negative; refitted with `c = 0`.
    pub const SKY_CLAMPED: u16 = 32;
}

/// Tuning of `fit_in_plane`.
#[derive(Debug, Clone)]
pub struct InPlaneParams {
    /// Fewest lit samples for an answer (>= 2; 3 for a usable sky coefficient).
    pub min_lit: usize,
    /// Cast shadow: residual below `-cast_sigmas` sigma and below
    /// `-cast_fraction` of the sun prediction.
    pub cast_sigmas: f64,
    pub cast_fraction: f64,
    /// Bright outlier: residual above `bright_sigmas` sigma and above
    /// `bright_fraction` of the sun prediction.
    pub bright_sigmas: f64,
    pub bright_fraction: f64,
    /// Samples below this fraction of the pixel's maximum start as sky-only.
    pub init_lit_fraction: f64,
    /// Maximum re-assignment rounds.
    pub max_iterations: usize,
    /// Low-signal threshold [noise sigmas].
    pub low_signal: f64,
}

impl Default for InPlaneParams {
    fn default() -> Self {
        Self {
            min_lit: 4,
            cast_sigmas: 4.0,
            cast_fraction: 0.25,
            bright_sigmas: 6.0,
            bright_fraction: 0.1,
            init_lit_fraction: 0.25,
            max_iterations: 15,
            low_signal: 5.0,
        }
    }
}

/// Inputs of `fit_in_plane`.
pub struct InPlaneInput<'a> {
    /// Intensity, frame-major `(F, P)`.
    pub intensity: &'a [f32],
    /// Unit sun vectors, `F`.
    pub sun: &'a [V3],
    /// Sun irradiance per frame `E_f`, `F`.
    pub irradiance: &'a [f64],
    /// Sky irradiance profile per frame `g_f`, `F` (any scale, >= 0).
    pub sky_profile: &'a [f64],
    /// Unit pole of the path plane.
    pub pole: V3,
    /// Pixels to fit, `P` (None: all).
    pub mask: Option<&'a [bool]>,
    /// Valid samples, frame-major `(F, P)` (None: all finite samples).
    pub valid: Option<&'a [bool]>,
    /// Noise sigma of the intensity (a floor for the robust scale).
    pub noise_sigma: f64,
    /// Known light bounced off the sunlit ground: `b_p h_f` is removed from every
    /// sample, `h_f = E_f max(0, u . s_f)` (`bounce_profile`, F) and `b_p`
    /// (`bounce`, P) = albedo x ground albedo x (1 - n . u) / 2 of the current
    /// normal estimate. At the equinox `u . s_f` lies in the path plane, so in
    /// lit frames this light is indistinguishable from `m`; it must come from a model.
    pub bounce: Option<(&'a [f64], &'a [f32])>,
}

/// Result of `fit_in_plane`; NaN where unknown.
pub struct InPlaneFit {
    /// `m = rho n_perp` in the camera frame, `P*3`.
    pub m: Vec<f32>,
    /// Sky coefficient `c`, `P`.
    pub sky: Vec<f32>,
    /// Covariance of `(m . e1, m . e2, c)`, upper triangle `(00, 01, 02, 11, 12, 22)`, `P*6`.
    pub cov: Vec<f32>,
    /// RMS residual of the used samples, `P`.
    pub rms: Vec<f32>,
    /// Lit samples, `P`.
    pub lit: Vec<u16>,
    /// Sky-only samples (attached + cast), `P`.
    pub sky_samples: Vec<u16>,
    /// Flag bits (`inplane_flags`), `P`.
    pub flags: Vec<u16>,
    /// Sample states (`sample_state`), frame-major `(F, P)`.
    pub states: Vec<u8>,
    /// In-plane basis used for `cov`.
    pub e1: V3,
    pub e2: V3,
}

/// An orthonormal basis (e1, e2) of the plane perpendicular to `pole`.
pub fn plane_basis(pole: V3) -> KernelResult<(V3, V3)> {
    let p = normalize(pole).ok_or_else(|| {
        KernelError::InvalidInput("pole: must be a finite, non-zero vector".into())
    })?;
    let a = if p[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let e1 = normalize(sub(a, scale(p, dot(a, p)))).unwrap();
    Ok((e1, cross(p, e1)))
}

fn solve3(a: &[[f64; 3]; 3], b: [f64; 3]) -> Option<([f64; 3], [[f64; 3]; 3])> {
    let inv = crate::normals::inv3(a)?;
    let mut x = [0.0; 3];
    for i in 0..3 {
        x[i] = inv[i][0] * b[0] + inv[i][1] * b[1] + inv[i][2] * b[2];
    }
    Some((x, inv))
}

struct PixelFit {
    u: [f64; 3],
    inv: [[f64; 3]; 3],
    rms: f64,
    lit: usize,
    sky_samples: usize,
    flags: u16,
}

/// Least squares with the given states; `free_sky = false` fixes `c = 0`.
fn solve_states(
    y: &[f64],
    x: &[[f64; 2]],
    g: &[f64],
    state: &[u8],
    free_sky: bool,
) -> Option<([f64; 3], [[f64; 3]; 3])> {
    let mut a = [[0.0; 3]; 3];
    let mut b = [0.0; 3];
    for f in 0..y.len() {
        let r = match state[f] {
            sample_state::LIT => [x[f][0], x[f][1], g[f]],
            sample_state::ATTACHED | sample_state::CAST => [0.0, 0.0, g[f]],
            _ => continue,
        };
        for i in 0..3 {
            for k in 0..3 {
                a[i][k] += r[i] * r[k];
            }
            b[i] += r[i] * y[f];
        }
    }
    let tr = a[0][0] + a[1][1] + a[2][2];
    if tr.is_nan() || tr <= 0.0 {
        return None;
    }
    if !free_sky || a[2][2].is_nan() || a[2][2] <= 1e-9 * tr {
        // c fixed at 0: a 2x2 problem, embedded in 3x3 with a unit diagonal.
        a[0][2] = 0.0;
        a[1][2] = 0.0;
        a[2][0] = 0.0;
        a[2][1] = 0.0;
        a[2][2] = 1.0;
        b[2] = 0.0;
    }
    for (i, row) in a.iter_mut().enumerate() {
        row[i] += 1e-12 * tr;
    }
    solve3(&a, b)
}

fn fit_pixel(
    y: &[f64],
    ok: &[bool],
    x: &[[f64; 2]],
    g: &[f64],
    noise: f64,
    params: &InPlaneParams,
    state: &mut [u8],
) -> Option<PixelFit> {
    let frames = y.len();
    let ymax = (0..frames)
        .filter(|&f| ok[f])
        .map(|f| y[f])
        .fold(f64::NEG_INFINITY, f64::max);
    if !ymax.is_finite() {
        return None;
    }
    let mut flags = 0u16;
    if ymax < params.low_signal * noise {
        flags |= inplane_flags::LOW_SIGNAL;
    }
    for f in 0..frames {
        state[f] = if !ok[f] {
            sample_state::INVALID
        } else if y[f] >= params.init_lit_fraction * ymax {
            sample_state::LIT
        } else {
            sample_state::ATTACHED
        };
    }
    let mut converged = false;
    let mut sol = None;
    let mut next = vec![0u8; frames];
    for _ in 0..params.max_iterations {
        let lit_now = state.iter().filter(|&&s| s == sample_state::LIT).count();
        if lit_now < params.min_lit.max(2) {
            return None;
        }
        let mut s = solve_states(y, x, g, state, true)?;
        if s.0[2] < 0.0 {
            s = solve_states(y, x, g, state, false)?;
            flags |= inplane_flags::SKY_CLAMPED;
        } else {
            flags &= !inplane_flags::SKY_CLAMPED;
        }
        let u = s.0;
        // Robust scale from the used samples.
        let mut res: Vec<f64> = (0..frames)
            .filter_map(|f| {
                let sun = u[0] * x[f][0] + u[1] * x[f][1];
                match state[f] {
                    sample_state::LIT => Some((y[f] - sun - u[2] * g[f]).abs()),
                    sample_state::ATTACHED | sample_state::CAST => Some((y[f] - u[2] * g[f]).abs()),
                    _ => None,
                }
            })
            .collect();
        let sig = if res.is_empty() {
            noise
        } else {
            (1.4826 * crate::normals::quantile(&mut res, 0.5)).max(noise)
        };
        for f in 0..frames {
            if !ok[f] {
                next[f] = sample_state::INVALID;
                continue;
            }
            let sun = u[0] * x[f][0] + u[1] * x[f][1];
            let r = y[f] - sun - u[2] * g[f];
            next[f] = if sun <= 0.0 {
                sample_state::ATTACHED
            } else if r < -(params.cast_sigmas * sig).max(params.cast_fraction * sun) {
                sample_state::CAST
            } else if r > (params.bright_sigmas * sig).max(params.bright_fraction * sun) {
                sample_state::BRIGHT
            } else {
                sample_state::LIT
            };
        }
        sol = Some(s);
        if next[..] == state[..] {
            converged = true;
            break;
        }
        state.copy_from_slice(&next);
    }
    let (u, inv) = sol?;
    if !converged {
        flags |= inplane_flags::NOT_CONVERGED;
    }
    let (mut rss, mut n_used, mut lit, mut sky_n) = (0.0, 0usize, 0usize, 0usize);
    for f in 0..frames {
        let sun = u[0] * x[f][0] + u[1] * x[f][1];
        let r = match state[f] {
            sample_state::LIT => {
                lit += 1;
                y[f] - sun - u[2] * g[f]
            }
            sample_state::ATTACHED | sample_state::CAST => {
                sky_n += 1;
                y[f] - u[2] * g[f]
            }
            _ => continue,
        };
        rss += r * r;
        n_used += 1;
    }
    if lit < params.min_lit.max(2) {
        return None;
    }
    if sky_n == 0 {
        flags |= inplane_flags::NO_SKY_SAMPLE;
    }
    let dof = n_used.saturating_sub(3).max(1) as f64;
    Some(PixelFit {
        u,
        inv,
        rms: (rss / dof).sqrt(),
        lit,
        sky_samples: sky_n,
        flags,
    })
}

/// Robust per-pixel fit of `y_f = E_f max(0, m . s_f) + c g_f`, `m` in the path plane.
pub fn fit_in_plane(input: &InPlaneInput<'_>, params: &InPlaneParams) -> KernelResult<InPlaneFit> {
    let frames = input.sun.len();
    if frames < 3 {
        return Err(KernelError::InvalidInput(format!(
            "sun_cam: need at least 3 frames, got {frames}"
        )));
    }
    if input.irradiance.len() != frames || input.sky_profile.len() != frames {
        return Err(KernelError::InvalidInput(format!(
            "irradiance and sky_profile: expected {frames} values each, got {} and {}",
            input.irradiance.len(),
            input.sky_profile.len()
        )));
    }
    if !input.intensity.len().is_multiple_of(frames) {
        return Err(KernelError::InvalidInput(
            "intensity: length is not a multiple of the frame count".into(),
        ));
    }
    let pixels = input.intensity.len() / frames;
    if let Some(m) = input.mask {
        if m.len() != pixels {
            return Err(KernelError::InvalidInput(format!(
                "mask: expected {pixels} pixels, got {}",
                m.len()
            )));
        }
    }
    if let Some(v) = input.valid {
        if v.len() != frames * pixels {
            return Err(KernelError::InvalidInput(format!(
                "valid: expected {} samples, got {}",
                frames * pixels,
                v.len()
            )));
        }
    }
    if let Some((h, b)) = input.bounce {
        if h.len() != frames || b.len() != pixels {
            return Err(KernelError::InvalidInput(format!(
                "bounce: expected a profile of {frames} and a map of {pixels}, got {} and {}",
                h.len(),
                b.len()
            )));
        }
    }
    if params.min_lit < 2 {
        return Err(KernelError::InvalidInput(format!(
            "min_lit: must be >= 2, got {}",
            params.min_lit
        )));
    }
    if !input
        .irradiance
        .iter()
        .chain(input.sky_profile)
        .all(|v| v.is_finite() && *v >= 0.0)
    {
        return Err(KernelError::InvalidInput(
            "irradiance and sky_profile: every value must be finite and >= 0".into(),
        ));
    }
    let (e1, e2) = plane_basis(input.pole)?;
    let x: Vec<[f64; 2]> = input
        .sun
        .iter()
        .zip(input.irradiance)
        .map(|(s, e)| [e * dot(*s, e1), e * dot(*s, e2)])
        .collect();
    let g = input.sky_profile;
    let noise = if input.noise_sigma.is_finite() && input.noise_sigma > 0.0 {
        input.noise_sigma
    } else {
        1e-6
    };
    struct Out {
        m: [f32; 3],
        sky: f32,
        cov: [f32; 6],
        rms: f32,
        lit: u16,
        sky_n: u16,
        flags: u16,
        states: Vec<u8>,
    }
    let results: Vec<Out> = (0..pixels)
        .into_par_iter()
        .map(|p| {
            let mut o = Out {
                m: [f32::NAN; 3],
                sky: f32::NAN,
                cov: [f32::NAN; 6],
                rms: f32::NAN,
                lit: 0,
                sky_n: 0,
                flags: 0,
                states: vec![sample_state::INVALID; frames],
            };
            if input.mask.is_some_and(|m| !m[p]) {
                o.flags = inplane_flags::OUTSIDE;
                return o;
            }
            let mut y = vec![0.0; frames];
            let mut ok = vec![false; frames];
            for f in 0..frames {
                let mut v = input.intensity[f * pixels + p] as f64;
                if let Some((h, b)) = input.bounce {
                    if b[p].is_finite() {
                        v -= b[p] as f64 * h[f];
                    }
                }
                y[f] = v;
                ok[f] = v.is_finite() && input.valid.is_none_or(|m| m[f * pixels + p]);
            }
            let mut state = vec![sample_state::INVALID; frames];
            match fit_pixel(&y, &ok, &x, g, noise, params, &mut state) {
                None => {
                    o.flags |= inplane_flags::TOO_FEW_LIT;
                }
                Some(fit) => {
                    let m = [
                        fit.u[0] * e1[0] + fit.u[1] * e2[0],
                        fit.u[0] * e1[1] + fit.u[1] * e2[1],
                        fit.u[0] * e1[2] + fit.u[1] * e2[2],
                    ];
                    o.m = [m[0] as f32, m[1] as f32, m[2] as f32];
                    o.sky = fit.u[2] as f32;
                    let s2 = fit.rms.max(noise).powi(2);
                    let iv = fit.inv;
                    o.cov = [
                        (iv[0][0] * s2) as f32,
                        (iv[0][1] * s2) as f32,
                        (iv[0][2] * s2) as f32,
                        (iv[1][1] * s2) as f32,
                        (iv[1][2] * s2) as f32,
                        (iv[2][2] * s2) as f32,
                    ];
                    o.rms = fit.rms as f32;
                    o.lit = fit.lit.min(u16::MAX as usize) as u16;
                    o.sky_n = fit.sky_samples.min(u16::MAX as usize) as u16;
                    o.flags |= fit.flags;
                    o.states = state;
                }
            }
            o
        })
        .collect();
    let mut out = InPlaneFit {
        m: vec![f32::NAN; pixels * 3],
        sky: vec![f32::NAN; pixels],
        cov: vec![f32::NAN; pixels * 6],
        rms: vec![f32::NAN; pixels],
        lit: vec![0; pixels],
        sky_samples: vec![0; pixels],
        flags: vec![0; pixels],
        states: vec![sample_state::INVALID; frames * pixels],
        e1,
        e2,
    };
    for (p, o) in results.into_iter().enumerate() {
        out.m[p * 3..p * 3 + 3].copy_from_slice(&o.m);
        out.sky[p] = o.sky;
        out.cov[p * 6..p * 6 + 6].copy_from_slice(&o.cov);
        out.rms[p] = o.rms;
        out.lit[p] = o.lit;
        out.sky_samples[p] = o.sky_n;
        out.flags[p] = o.flags;
        for f in 0..frames {
            out.states[f * pixels + p] = o.states[f];
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An equinox-like path: great circle with pole `pole`, hour angles over +-75 deg.
    fn path(pole: V3, frames: usize) -> Vec<V3> {
        let (e1, e2) = plane_basis(pole).unwrap();
        (0..frames)
            .map(|f| {
                let h = (-75.0 + 150.0 * f as f64 / (frames - 1) as f64).to_radians();
                [
                    h.sin() * e1[0] + h.cos() * e2[0],
                    h.sin() * e1[1] + h.cos() * e2[1],
                    h.sin() * e1[2] + h.cos() * e2[2],
                ]
            })
            .collect()
    }

    #[test]
    fn recovers_in_plane_part_and_sky_with_shadows() {
        let pole = normalize([0.1, -0.8, 0.5]).unwrap();
        let frames = 24;
        let sun = path(pole, frames);
        let e: Vec<f64> = (0..frames)
            .map(|f| 0.6 + 0.5 * (std::f64::consts::PI * f as f64 / 23.0).sin())
            .collect();
        let g: Vec<f64> = (0..frames)
            .map(|f| 0.1 + 0.05 * (std::f64::consts::PI * f as f64 / 23.0).sin())
            .collect();
        // Three pixels: two lit part of the day, one with a cast shadow and a highlight.
        let (e1, e2) = plane_basis(pole).unwrap();
        let mix = |a: f64, b: f64, c: f64| {
            normalize([
                a * e1[0] + b * e2[0] + c * pole[0],
                a * e1[1] + b * e2[1] + c * pole[1],
                a * e1[2] + b * e2[2] + c * pole[2],
            ])
            .unwrap()
        };
        let normals = [mix(0.6, 0.5, 0.4), mix(-0.5, 0.7, -0.3), mix(0.1, 0.9, 0.6)];
        let (albedo, skyc) = ([0.5, 0.3, 0.4], [0.4, 0.2, 0.35]);
        let pixels = normals.len();
        let mut y = vec![0.0f32; frames * pixels];
        for f in 0..frames {
            for p in 0..pixels {
                let mut v = albedo[p] * e[f] * dot(normals[p], sun[f]).max(0.0) + skyc[p] * g[f];
                if p == 2 && (8..11).contains(&f) {
                    v = skyc[p] * g[f]; // cast shadow
                }
                if p == 2 && f == 14 {
                    v += 0.3; // highlight
                }
                y[f * pixels + p] = v as f32;
            }
        }
        let input = InPlaneInput {
            intensity: &y,
            sun: &sun,
            irradiance: &e,
            sky_profile: &g,
            pole,
            mask: None,
            valid: None,
            noise_sigma: 1e-4,
            bounce: None,
        };
        let out = fit_in_plane(&input, &InPlaneParams::default()).unwrap();
        for p in 0..pixels {
            let n_perp = sub(normals[p], scale(pole, dot(normals[p], pole)));
            for (k, &n_k) in n_perp.iter().enumerate() {
                let want = albedo[p] * n_k;
                assert!(
                    (out.m[p * 3 + k] as f64 - want).abs() < 1e-3,
                    "pixel {p} m[{k}] {} vs {want}",
                    out.m[p * 3 + k]
                );
            }
            assert!(
                (out.sky[p] as f64 - skyc[p]).abs() < 2e-3,
                "pixel {p} sky {}",
                out.sky[p]
            );
            // m lies in the path plane
            let m = [
                out.m[p * 3] as f64,
                out.m[p * 3 + 1] as f64,
                out.m[p * 3 + 2] as f64,
            ];
            assert!(dot(m, pole).abs() < 1e-5);
        }
        assert_eq!(out.states[8 * pixels + 2], sample_state::CAST);
        assert_eq!(out.states[14 * pixels + 2], sample_state::BRIGHT);
    }

    #[test]
    fn rejects_bad_inputs_and_flags_unlit() {
        let pole = [0.0, -1.0, 0.0];
        let sun = path(pole, 6);
        let e = vec![1.0; 6];
        let g = vec![0.1; 5];
        let y = vec![0.0f32; 6];
        let input = InPlaneInput {
            intensity: &y,
            sun: &sun,
            irradiance: &e,
            sky_profile: &g,
            pole,
            mask: None,
            valid: None,
            noise_sigma: 0.01,
            bounce: None,
        };
        assert!(fit_in_plane(&input, &InPlaneParams::default()).is_err());
        let g = vec![0.1; 6];
        let input = InPlaneInput {
            sky_profile: &g,
            ..input
        };
        let out = fit_in_plane(&input, &InPlaneParams::default()).unwrap();
        assert!(out.flags[0] & inplane_flags::TOO_FEW_LIT != 0);
        assert!(out.m[0].is_nan());
    }
}
