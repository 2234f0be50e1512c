//! Goniochromatic space analysis: per-pixel diffuse/specular separation
//! (Sato 1997, Sec 3.2-3.4).
//!
//! Per pixel the F observed colours m_f form the rows of the measurement
//! matrix M (F x 3). Under the dichromatic model M = G K (EQ31) with
//! K = [K_D; K_S]: K_S is the illuminant colour (given, constant or one per
//! frame), K_D the body colour, estimated here per pixel by a robust form of
//! EQ34. G follows from EQ33 with the physical constraint g_D, g_S >= 0 (an
//! exact two-variable non-negative least-squares solution per sample), and the
//! two components from EQ35 and EQ36.
//!
//! ## Robust K_D (EQ34)
//! The thesis takes the single observation farthest in angle from K_S. One
//! sample carries all its noise into every frame of the separation, so:
//! 1. valid samples are unsaturated, inside the pixel mask and brighter than the
//!    noise floor (R+G+B);
//! 2. a seed is the magnitude-weighted mean direction of the `seed_fraction`
//!    of valid samples farthest in angle from their frame's K_S (per frame, so
//!    a K_S that changes over the sequence is handled: a diffuse-only sample is
//!    parallel to K_D whatever K_S was in its frame);
//! 3. the per-sample noise is measured from the energy outside the dichromatic
//!    plane(s) span(K_D, K_S,f), which is pure noise under the model;
//! 4. trimmed mean-shift: K_D is the magnitude-weighted mean direction of the
//!    samples whose angle from K_S lies within [-`window_sigmas`, +max(3,
//!    1.5 `window_sigmas`)] angular noise deviations of K_D's own angle (and
//!    near the plane), iterated. It converges on the cluster of pure-diffuse
//!    samples without the upward bias of picking extremes of noisy angles;
//!    the tighter side towards K_S limits the pull of samples that still hold
//!    some specular light (rough surfaces: about `window_sigmas` deviations
//!    at worst, a trade-off measured on synthetic scenes).
//!
//! ## Outputs and flags
//! `kd` is the body colour with unit sum (its magnitude is confounded with
//! irradiance and shading), NaN where no valid sample exists. Pixels flagged
//! `UNSEPARATED` or without any valid sample are not split: diffuse = the
//! observation, specular = 0. Saturated samples are unknown (clipped): their
//! diffuse and specular are NaN. Pixels outside the mask are NaN everywhere.

// `!(x > t)` is deliberate throughout: NaN must fail every check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::error::{KernelError, KernelResult};
use rayon::prelude::*;

/// Samples whose angular noise (preliminary noise / |m|) exceeds this are not
/// used for K_D: their colour direction is noise [rad].
const MAX_ANGULAR_NOISE: f32 = 0.1;

/// Smallest eigenvalue of the symmetric 3x3 [xx, xy, xz, yy, yz, zz]
/// (trigonometric solution of the characteristic cubic).
fn sym3_min_eigenvalue(a: [f64; 6]) -> f64 {
    let [xx, xy, xz, yy, yz, zz] = a;
    let p1 = xy * xy + xz * xz + yz * yz;
    let q = (xx + yy + zz) / 3.0;
    if p1 <= 1e-30 * (q * q).max(1e-300) {
        return xx.min(yy).min(zz);
    }
    let p2 = (xx - q).powi(2) + (yy - q).powi(2) + (zz - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    if p <= 0.0 {
        return q;
    }
    let (bxx, byy, bzz) = ((xx - q) / p, (yy - q) / p, (zz - q) / p);
    let (bxy, bxz, byz) = (xy / p, xz / p, yz / p);
    let det = bxx * (byy * bzz - byz * byz) - bxy * (bxy * bzz - byz * bxz)
        + bxz * (bxy * byz - byy * bxz);
    let r = (det / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    // Eigenvalues q + 2p cos(phi + 2 pi k / 3); k = 1 gives the smallest.
    q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos()
}

/// Flag bits of the per-pixel `flags` map.
pub mod flags {
    /// Outside the pixel mask: not processed, every output NaN.
    pub const MASKED: u8 = 1;
    /// Fewer valid samples than `min_valid` (K_D from too few samples; confidence 0).
    pub const FEW_SAMPLES: u8 = 2;
    /// No unsaturated sample above the noise floor (never lit): K_D NaN, unseparated.
    pub const DARK: u8 = 4;
    /// At least one saturated sample: its diffuse and specular are NaN.
    pub const SATURATED: u8 = 8;
    /// K_D (nearly) parallel to K_S, or no K_D: not split (diffuse = observation).
    pub const UNSEPARATED: u8 = 16;
    /// Relative energy outside the dichromatic plane above `max_residual`.
    pub const HIGH_RESIDUAL: u8 = 32;
}

/// A frame-major stack (F, H, W, 3) of float32 linear radiance.
#[derive(Clone, Copy, Debug)]
pub struct StackView<'a> {
    pub data: &'a [f32],
    pub frames: usize,
    pub height: usize,
    pub width: usize,
}

impl StackView<'_> {
    pub fn pixels(&self) -> usize {
        self.height * self.width
    }
}

/// Parameters of the separation.
#[derive(Clone, Debug)]
pub struct SeparationParams {
    /// Samples with R+G+B at or below this are not used to estimate K_D [frame units].
    pub noise_floor: f32,
    /// Below this K_D-K_S angle a pixel is left unseparated [rad].
    pub min_angle_rad: f32,
    /// Fewer valid samples than this flag FEW_SAMPLES (confidence 0).
    pub min_valid: usize,
    /// Relative out-of-plane energy above which HIGH_RESIDUAL is set.
    pub max_residual: f32,
    /// Fraction of valid samples (largest angles to K_S) seeding K_D.
    pub seed_fraction: f32,
    /// Lower half-width of the mean-shift window in angular noise deviations
    /// (towards K_S; the upper and out-of-plane half-widths are max(3, 1.5 times it)).
    pub window_sigmas: f32,
    /// Samples with any channel at or above this are saturated (INFINITY: none),
    /// in addition to those marked in `saturated` [frame units].
    pub saturation_level: f32,
}

impl Default for SeparationParams {
    fn default() -> Self {
        SeparationParams {
            noise_floor: 0.0,
            min_angle_rad: 3.0f32.to_radians(),
            min_valid: 3,
            max_residual: 0.02,
            seed_fraction: 0.2,
            window_sigmas: 2.0,
            saturation_level: f32::INFINITY,
        }
    }
}

/// Inputs of the separation; `illuminant` is K_S, 3 values or 3 per frame.
#[derive(Clone, Copy, Debug)]
pub struct SeparationInputs<'a> {
    pub stack: StackView<'a>,
    pub illuminant: &'a [f32],
    /// (H*W) true = object pixel; None = all pixels.
    pub mask: Option<&'a [bool]>,
    /// (F*H*W) true = clipped sample; None = none.
    pub saturated: Option<&'a [bool]>,
}

/// Per-pixel output maps, each H*W long (kd: H*W*3).
pub struct PixelMaps<'a> {
    /// Body colour K_D with unit sum; NaN where unknown.
    pub kd: &'a mut [f32],
    /// Confidence in [0, 1].
    pub confidence: &'a mut [f32],
    /// Smallest K_D-K_S angle over the frames [rad]; NaN where K_D is unknown.
    pub angle: &'a mut [f32],
    /// Energy outside the dichromatic plane / total energy, valid samples; NaN if none.
    pub residual: &'a mut [f32],
    /// Bits of [`flags`].
    pub flags: &'a mut [u8],
    /// Number of valid samples used for K_D.
    pub valid_count: &'a mut [u32],
}

/// Owned results (for callers without preallocated buffers).
#[derive(Clone, Debug)]
pub struct Separation {
    pub diffuse: Option<Vec<f32>>,
    pub specular: Option<Vec<f32>>,
    pub kd: Vec<f32>,
    pub confidence: Vec<f32>,
    pub angle: Vec<f32>,
    pub residual: Vec<f32>,
    pub flags: Vec<u8>,
    pub valid_count: Vec<u32>,
}

#[inline]
fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline]
fn normalized(a: [f64; 3]) -> Option<[f32; 3]> {
    let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    if n > 0.0 && n.is_finite() {
        Some([(a[0] / n) as f32, (a[1] / n) as f32, (a[2] / n) as f32])
    } else {
        None
    }
}

/// Exact solution of min |m - g_d kd - g_s ks|^2 s.t. g_d, g_s >= 0 for unit
/// kd, ks with c = kd.ks (< 1). Returns (g_d, g_s). Active set of a convex
/// two-variable problem: the unconstrained optimum if feasible, else the
/// better of the two one-variable (clamped) optima.
#[inline]
pub fn nnls2(m: [f32; 3], kd: [f32; 3], ks: [f32; 3], c: f32) -> (f32, f32) {
    nnls2_pre(m, kd, ks, c, 1.0 / (1.0 - c * c))
}

/// `nnls2` with 1 / (1 - c^2) precomputed (one division per pixel, not per sample).
#[inline(always)]
fn nnls2_pre(m: [f32; 3], kd: [f32; 3], ks: [f32; 3], c: f32, inv_det: f32) -> (f32, f32) {
    let b0 = dot(kd, m);
    let b1 = dot(ks, m);
    let gd = (b0 - c * b1) * inv_det;
    let gs = (b1 - c * b0) * inv_det;
    if gd >= 0.0 && gs >= 0.0 {
        return (gd, gs);
    }
    // Objective |m|^2 - b^2 for a single unit vector with g = b > 0.
    let bd = b0.max(0.0);
    let bs = b1.max(0.0);
    if bd >= bs {
        (bd, 0.0)
    } else {
        (0.0, bs)
    }
}

/// Per-pixel state handed from the K_D estimate to the per-frame split.
#[derive(Clone, Copy)]
enum PixelMode {
    Masked,
    /// Not split: diffuse = observation, specular = 0.
    Unseparated,
    /// Split with this unit K_D.
    Split([f32; 3]),
}

struct Scratch {
    samples: Vec<f32>,
    saturated: Vec<bool>,
    valid: Vec<u32>,
    order: Vec<(f32, u32)>,
    beta: Vec<f32>,
    inv_norms: Vec<f32>,
    modes: Vec<PixelMode>,
    /// Per pixel (constant K_S): K_D.K_S and 1 / (1 - (K_D.K_S)^2).
    split_c: Vec<f32>,
    split_inv_det: Vec<f32>,
}

/// Unit K_S per frame (F x 3), validated.
fn unit_illuminant(illuminant: &[f32], frames: usize) -> KernelResult<Vec<[f32; 3]>> {
    let per_frame = if illuminant.len() == 3 {
        false
    } else if illuminant.len() == 3 * frames {
        true
    } else {
        return Err(KernelError::InvalidInput(format!(
            "illuminant: expected 3 values or {frames} x 3 (one per frame), got {} values",
            illuminant.len()
        )));
    };
    let mut out = Vec::with_capacity(frames);
    for f in 0..frames {
        let k = if per_frame {
            &illuminant[3 * f..3 * f + 3]
        } else {
            &illuminant[0..3]
        };
        if !k.iter().all(|v| v.is_finite() && *v > 0.0) {
            return Err(KernelError::InvalidInput(format!(
                "illuminant{}: parts must be finite and positive, got ({}, {}, {})",
                if per_frame {
                    format!(" of frame {f}")
                } else {
                    String::new()
                },
                k[0],
                k[1],
                k[2]
            )));
        }
        let u = normalized([k[0] as f64, k[1] as f64, k[2] as f64]).expect("positive parts");
        out.push(u);
    }
    Ok(out)
}

fn check_inputs(inp: &SeparationInputs, p: &SeparationParams) -> KernelResult<()> {
    let s = inp.stack;
    if s.frames == 0 || s.height == 0 || s.width == 0 {
        return Err(KernelError::InvalidInput(format!(
            "stack: needs at least one frame and one pixel, got shape ({}, {}, {}, 3)",
            s.frames, s.height, s.width
        )));
    }
    if s.data.len() != s.frames * s.pixels() * 3 {
        return Err(KernelError::InvalidInput(format!(
            "stack: {} values do not match shape ({}, {}, {}, 3)",
            s.data.len(),
            s.frames,
            s.height,
            s.width
        )));
    }
    if let Some(m) = inp.mask {
        if m.len() != s.pixels() {
            return Err(KernelError::InvalidInput(format!(
                "mask: expected {} x {} values, got {}",
                s.height,
                s.width,
                m.len()
            )));
        }
    }
    if let Some(sat) = inp.saturated {
        if sat.len() != s.frames * s.pixels() {
            return Err(KernelError::InvalidInput(format!(
                "saturated: expected ({}, {}, {}) values, got {}",
                s.frames,
                s.height,
                s.width,
                sat.len()
            )));
        }
    }
    if !(p.noise_floor.is_finite() && p.noise_floor >= 0.0) {
        return Err(KernelError::InvalidInput(format!(
            "noise_floor: must be finite and >= 0, got {}",
            p.noise_floor
        )));
    }
    if !(p.min_angle_rad.is_finite() && p.min_angle_rad >= 0.0 && p.min_angle_rad < 1.5) {
        return Err(KernelError::InvalidInput(format!(
            "min_angle: must be in [0, 85] degrees, got {} degrees",
            p.min_angle_rad.to_degrees()
        )));
    }
    if p.min_valid == 0 {
        return Err(KernelError::InvalidInput("min_valid: must be >= 1".into()));
    }
    if !(p.max_residual.is_finite() && p.max_residual > 0.0) {
        return Err(KernelError::InvalidInput(format!(
            "max_residual: must be finite and > 0, got {}",
            p.max_residual
        )));
    }
    if !(p.seed_fraction > 0.0 && p.seed_fraction <= 1.0) {
        return Err(KernelError::InvalidInput(format!(
            "seed_fraction: must be in (0, 1], got {}",
            p.seed_fraction
        )));
    }
    if p.saturation_level.is_nan() || p.saturation_level <= 0.0 {
        return Err(KernelError::InvalidInput(format!(
            "saturation: level must be > 0 (or infinite for none), got {}",
            p.saturation_level
        )));
    }
    if !(p.window_sigmas.is_finite() && p.window_sigmas > 0.0) {
        return Err(KernelError::InvalidInput(format!(
            "window_sigmas: must be finite and > 0, got {}",
            p.window_sigmas
        )));
    }
    Ok(())
}

/// Results of the K_D estimate of one pixel.
struct PixelEstimate {
    mode: PixelMode,
    kd_unit_sum: [f32; 3],
    confidence: f32,
    angle: f32,
    residual: f32,
    flags: u8,
    valid: u32,
}

/// In-plane tangent at kd pointing away from ks, and the unit normal of
/// span(kd, ks); None if they are (nearly) parallel. For a unit m near kd,
/// m.t and m.n are the sines of its angular offsets in and out of the plane.
#[inline]
fn frame_basis(kd: [f32; 3], ks: [f32; 3]) -> Option<([f32; 3], [f32; 3])> {
    let c = dot(kd, ks);
    let cr = cross(kd, ks);
    let s = dot(cr, cr).sqrt();
    if !(s > 1e-6) {
        return None;
    }
    let inv = 1.0 / s;
    Some((
        [
            (kd[0] * c - ks[0]) * inv,
            (kd[1] * c - ks[1]) * inv,
            (kd[2] * c - ks[2]) * inv,
        ],
        [cr[0] * inv, cr[1] * inv, cr[2] * inv],
    ))
}

/// Unit normal of span(kd, ks) or None if they are parallel.
#[inline]
fn plane_normal(kd: [f32; 3], ks: [f32; 3]) -> Option<[f32; 3]> {
    let c = cross(kd, ks);
    normalized([c[0] as f64, c[1] as f64, c[2] as f64]).filter(|_| {
        let n2 = dot(c, c);
        n2 > 1e-12
    })
}

/// Energy of m outside span(kd, ks) (in the plane's normal direction, or
/// perpendicular to kd when kd is parallel to ks).
#[inline]
fn out_of_plane2(m: [f32; 3], kd: [f32; 3], normal: Option<[f32; 3]>) -> f32 {
    match normal {
        Some(n) => {
            let d = dot(n, m);
            d * d
        }
        None => {
            let d = dot(kd, m);
            (dot(m, m) - d * d).max(0.0) * 0.5
        }
    }
}

/// Estimate K_D and the quality of one pixel from its F samples (pixel-major).
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
fn estimate_pixel(
    samples: &[f32],
    saturated: &[bool],
    ks: &[[f32; 3]],
    ks_constant: bool,
    p: &SeparationParams,
    valid: &mut Vec<u32>,
    order: &mut Vec<(f32, u32)>,
    beta: &mut Vec<f32>,
    inv_norms: &mut Vec<f32>,
) -> PixelEstimate {
    let frames = ks.len();
    let sample = |f: usize| [samples[3 * f], samples[3 * f + 1], samples[3 * f + 2]];
    let mut flags = 0u8;
    let mut any_unsaturated = false;
    valid.clear();
    for f in 0..frames {
        if saturated[f] {
            flags |= flags::SATURATED;
            continue;
        }
        any_unsaturated = true;
        let m = sample(f);
        if m[0] + m[1] + m[2] > p.noise_floor && dot(m, m) > 0.0 {
            valid.push(f as u32);
        }
    }
    // Preliminary noise: the energy outside the best plane through the origin
    // (smallest eigenvalue of the samples' scatter). Samples whose angular
    // noise would exceed MAX_ANGULAR_NOISE (dim, shadowed frames) carry no
    // colour direction and, with their wide windows, could hold K_D away from
    // the lit samples: they are not used for K_D.
    let sigma_pre = {
        let mut sc = [0f64; 6];
        for &f in valid.iter() {
            let m = sample(f as usize);
            let (a, b, c) = (m[0] as f64, m[1] as f64, m[2] as f64);
            sc[0] += a * a;
            sc[1] += a * b;
            sc[2] += a * c;
            sc[3] += b * b;
            sc[4] += b * c;
            sc[5] += c * c;
        }
        let dof = valid.len().saturating_sub(2).max(1) as f64;
        (sym3_min_eigenvalue(sc).max(0.0) / dof).sqrt() as f32
    };
    // With one K_S per frame the samples are not coplanar, so the plane's
    // residual overstates the noise: there, a relative floor (2 % of the
    // brightest valid sample) stands in, and seeds rank by plain angle.
    let sigma_rank = if ks_constant { sigma_pre } else { 0.0 };
    let max2 = valid.iter().fold(0f32, |a, &f| {
        let m = sample(f as usize);
        a.max(dot(m, m))
    });
    valid.retain(|&f| {
        let m = sample(f as usize);
        let m2 = dot(m, m);
        if ks_constant {
            sigma_pre * sigma_pre <= MAX_ANGULAR_NOISE * MAX_ANGULAR_NOISE * m2
        } else {
            m2 >= 4e-4 * max2
        }
    });
    let n = valid.len();
    let nan3 = [f32::NAN; 3];
    if n == 0 {
        flags |= flags::FEW_SAMPLES | flags::UNSEPARATED;
        if any_unsaturated {
            flags |= flags::DARK;
        }
        return PixelEstimate {
            mode: PixelMode::Unseparated,
            kd_unit_sum: nan3,
            confidence: 0.0,
            angle: f32::NAN,
            residual: f32::NAN,
            flags,
            valid: 0,
        };
    }
    if n < p.min_valid {
        flags |= flags::FEW_SAMPLES;
    }

    // Seed (EQ34): the samples farthest in angle from K_S. With one K_S per
    // frame, two seeds: by the angle to the frame's own K_S, and by the angle to
    // the mean K_S (a diffuse sample's angle to K_S,f varies with f, so neither
    // is always right); the one whose refined K_D fits the samples better wins.
    beta.clear();
    inv_norms.clear();
    for &f in valid.iter() {
        let m = sample(f as usize);
        let inv_norm = 1.0 / dot(m, m).sqrt();
        // -cos(angle to K_S): ordered like the angle, without an arccos.
        beta.push(-dot(m, ks[f as usize]) * inv_norm);
        inv_norms.push(inv_norm);
    }
    let seed_n = ((p.seed_fraction * n as f32).ceil() as usize).max(3).min(n);
    // Seeds rank samples by a lower confidence bound of their angle from K_S,
    // cos(beta - 2 sigma_f) ~ cos(beta) + 2 sigma_f sin(beta) (beta holds -cos):
    // a dim sample's extreme angle is mostly noise.
    let lcb = |k: usize| -> f32 {
        let cos_b = -beta[k];
        let sin_b = (1.0 - cos_b * cos_b).max(0.0).sqrt();
        -(cos_b + 2.0 * sigma_rank * inv_norms[k] * sin_b)
    };
    let mut seed_from = |angles: &dyn Fn(usize, u32) -> f32| -> Option<[f32; 3]> {
        order.clear();
        for (k, &f) in valid.iter().enumerate() {
            order.push((angles(k, f), f));
        }
        if seed_n < n {
            order.select_nth_unstable_by(seed_n - 1, |a, b| b.0.total_cmp(&a.0));
        }
        let mut acc = [0f64; 3];
        for &(_, f) in order[..seed_n].iter() {
            let m = sample(f as usize);
            for c in 0..3 {
                acc[c] += m[c] as f64;
            }
        }
        normalized(acc)
    };
    let seed_own = seed_from(&|k, _| lcb(k));
    let seed_mean = if ks_constant {
        None
    } else {
        let mut acc = [0f64; 3];
        for k in ks.iter() {
            for c in 0..3 {
                acc[c] += k[c] as f64;
            }
        }
        let ks_mean = normalized(acc).expect("positive K_S");
        seed_from(&|k, f| {
            let cos_b = dot(sample(f as usize), ks_mean) * inv_norms[k];
            let sin_b = (1.0 - cos_b * cos_b).max(0.0).sqrt();
            -(cos_b + 2.0 * sigma_rank * inv_norms[k] * sin_b)
        })
    };

    // Noise from the energy outside the dichromatic plane(s).
    let noise_sigma = |kd: [f32; 3]| -> f32 {
        let normal0 = if ks_constant {
            plane_normal(kd, ks[0])
        } else {
            None
        };
        let mut e = 0f64;
        for &f in valid.iter() {
            let m = sample(f as usize);
            let nrm = if ks_constant {
                normal0
            } else {
                plane_normal(kd, ks[f as usize])
            };
            e += out_of_plane2(m, kd, nrm) as f64;
        }
        ((e / (n.saturating_sub(2).max(1)) as f64).sqrt()) as f32
    };

    // Trimmed mean-shift towards the diffuse end: K_D is the mean direction
    // of the samples whose angle from K_S is within [-lo, +hi] noise
    // deviations of K_D's own angle, and which lie in the plane (within hi).
    // The window is asymmetric: samples farther from K_S than K_D can only be
    // noise, samples nearer may hold specular reflection, so the lower side is
    // tighter. Where no sample is free of specular light (rough surfaces) this
    // stays near the diffuse end instead of sliding to the densest cluster.
    let lo = p.window_sigmas;
    let hi = (1.5 * p.window_sigmas).max(3.0);
    let mean_shift = |mut kd: [f32; 3]| -> ([f32; 3], f64, f32) {
        let mut sigma = noise_sigma(kd);
        let mut window_weight2 = 0f64;
        // The window's membership (count, index checksum): the same set gives
        // the same K_D, so an unchanged set has converged.
        let mut prev_set = (usize::MAX, 0u64);
        let mut restarted = false;
        for _ in 0..40 {
            let mut acc = [0f32; 3];
            let mut count = 0usize;
            let mut checksum = 0u64;
            let mut w2 = 0f32;
            // Out-of-plane energy about the current K_D: the next noise estimate.
            let mut e_out = 0f32;
            let basis0 = if ks_constant {
                frame_basis(kd, ks[0])
            } else {
                None
            };
            for (k, &f) in valid.iter().enumerate() {
                let m = sample(f as usize);
                let inv_norm = inv_norms[k];
                let sig = (sigma * inv_norm).max(1e-4);
                let basis = if ks_constant {
                    basis0
                } else {
                    frame_basis(kd, ks[f as usize])
                };
                let inside = match basis {
                    // In-plane angular offset from K_D (positive = away from K_S)
                    // and out-of-plane offset, both to first order (sines).
                    Some((t, n)) => {
                        let d_in = dot(m, t) * inv_norm;
                        let d_out = dot(m, n);
                        e_out += d_out * d_out;
                        let d_out = d_out.abs() * inv_norm;
                        d_in >= -lo * sig && d_in <= hi * sig && d_out <= hi * sig
                    }
                    None => {
                        let d = dot(m, kd);
                        let perp2 = (dot(m, m) - d * d).max(0.0);
                        e_out += 0.5 * perp2;
                        perp2 * inv_norm * inv_norm <= (hi * sig) * (hi * sig)
                    }
                };
                if inside {
                    for c in 0..3 {
                        acc[c] += m[c];
                    }
                    count += 1;
                    checksum =
                        checksum.wrapping_add((f as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
                    w2 += inv_norm.recip() * inv_norm.recip();
                }
            }
            let Some(next) = normalized([acc[0] as f64, acc[1] as f64, acc[2] as f64]) else {
                // Empty window (a mixed seed in noise-free data): restart once
                // from the single farthest sample, EQ34 literally (by the
                // lower confidence bound of its angle).
                if restarted {
                    break;
                }
                restarted = true;
                let far = (0..valid.len())
                    .max_by(|&a, &b| lcb(a).total_cmp(&lcb(b)))
                    .map(|k| sample(valid[k] as usize));
                match far.and_then(|m| normalized([m[0] as f64, m[1] as f64, m[2] as f64])) {
                    Some(v) => kd = v,
                    None => break,
                }
                sigma = noise_sigma(kd);
                prev_set = (usize::MAX, 0);
                continue;
            };
            sigma = (e_out / n.saturating_sub(2).max(1) as f32).sqrt();
            kd = next;
            window_weight2 = w2 as f64;
            if (count, checksum) == prev_set {
                break;
            }
            prev_set = (count, checksum);
        }
        (kd, window_weight2, sigma)
    };
    // Misfit of the non-negative split with this K_D (chooses between seeds).
    let misfit = |kd: [f32; 3]| -> f64 {
        valid
            .iter()
            .map(|&f| {
                let m = sample(f as usize);
                let k = ks[f as usize];
                let c = dot(kd, k);
                if c > 0.999_999 {
                    return dot(m, m) as f64;
                }
                let (gd, gs) = nnls2(m, kd, k, c);
                let r = [
                    m[0] - gd * kd[0] - gs * k[0],
                    m[1] - gd * kd[1] - gs * k[1],
                    m[2] - gd * kd[2] - gs * k[2],
                ];
                dot(r, r) as f64
            })
            .sum()
    };
    let (kd, window_weight2, sigma) = match (seed_own, seed_mean) {
        (None, None) => return degenerate_kd(flags, n),
        (Some(a), None) | (None, Some(a)) => mean_shift(a),
        (Some(a), Some(b)) => {
            let ra = mean_shift(a);
            let rb = mean_shift(b);
            if misfit(rb.0) < misfit(ra.0) {
                rb
            } else {
                ra
            }
        }
    };

    // Angle to K_S (smallest over frames), residual outside the plane(s).
    let mut max_cos = f32::MIN;
    if ks_constant {
        max_cos = dot(kd, ks[0]);
    } else {
        for k in ks.iter() {
            max_cos = max_cos.max(dot(kd, *k));
        }
    }
    let angle = max_cos.clamp(-1.0, 1.0).acos();
    let mut e_out = 0f64;
    let mut e_all = 0f64;
    let normal0 = if ks_constant {
        plane_normal(kd, ks[0])
    } else {
        None
    };
    for &f in valid.iter() {
        let m = sample(f as usize);
        let nrm = if ks_constant {
            normal0
        } else {
            plane_normal(kd, ks[f as usize])
        };
        e_out += out_of_plane2(m, kd, nrm) as f64;
        e_all += dot(m, m) as f64;
    }
    let residual = if e_all > 0.0 {
        (e_out / e_all) as f32
    } else {
        f32::NAN
    };
    if residual > p.max_residual {
        flags |= flags::HIGH_RESIDUAL;
    }

    let sum = kd[0] + kd[1] + kd[2];
    let kd_unit_sum = if sum > 0.0 {
        [kd[0] / sum, kd[1] / sum, kd[2] / sum]
    } else {
        nan3
    };
    if !(sum > 0.0) {
        return degenerate_kd(flags, n);
    }

    if angle < p.min_angle_rad {
        flags |= flags::UNSEPARATED;
        return PixelEstimate {
            mode: PixelMode::Unseparated,
            kd_unit_sum,
            confidence: 0.0,
            angle,
            residual,
            flags,
            valid: n as u32,
        };
    }

    // Confidence: expected relative error of the split (angular error of K_D
    // over the sine of the K_D-K_S angle), margin above the angle threshold,
    // model residual and sample count.
    let sigma_kd = if window_weight2 > 0.0 {
        sigma as f64 / window_weight2.sqrt()
    } else {
        f64::INFINITY
    };
    let split_error = sigma_kd / (angle as f64).sin().max(1e-6);
    let c_err = 1.0 / (1.0 + (split_error / 0.01).powi(2));
    let c_angle = if p.min_angle_rad > 0.0 {
        ((angle - p.min_angle_rad) / p.min_angle_rad).clamp(0.0, 1.0) as f64
    } else {
        1.0
    };
    let c_res = p.max_residual as f64 / (p.max_residual as f64 + residual.max(0.0) as f64);
    let c_n = if n < p.min_valid {
        0.0
    } else {
        ((n - p.min_valid + 1) as f64 / p.min_valid as f64).min(1.0)
    };
    let confidence = (c_err * c_angle * c_res * c_n).clamp(0.0, 1.0) as f32;

    PixelEstimate {
        mode: PixelMode::Split(kd),
        kd_unit_sum,
        confidence,
        angle,
        residual,
        flags,
        valid: n as u32,
    }
}

fn degenerate_kd(flags: u8, n: usize) -> PixelEstimate {
    PixelEstimate {
        mode: PixelMode::Unseparated,
        kd_unit_sum: [f32::NAN; 3],
        confidence: 0.0,
        angle: f32::NAN,
        residual: f32::NAN,
        flags: flags | flags::UNSEPARATED,
        valid: n as u32,
    }
}

/// One chunk of consecutive pixels: its per-pixel maps and, per frame, its
/// slice of the diffuse and specular outputs.
struct Chunk<'a> {
    first_pixel: usize,
    pixels: usize,
    kd: &'a mut [f32],
    confidence: &'a mut [f32],
    angle: &'a mut [f32],
    residual: &'a mut [f32],
    flags: &'a mut [u8],
    valid_count: &'a mut [u32],
    diffuse: Vec<&'a mut [f32]>,
    specular: Vec<&'a mut [f32]>,
}

/// Split `out` (F x HW*3) into per-chunk vectors of F frame slices each.
fn frame_slices<'a>(
    out: Option<&'a mut [f32]>,
    frames: usize,
    pixels: usize,
    chunk: usize,
    n_chunks: usize,
) -> Vec<Vec<&'a mut [f32]>> {
    let mut per_chunk: Vec<Vec<&'a mut [f32]>> = (0..n_chunks).map(|_| Vec::new()).collect();
    if let Some(out) = out {
        for frame in out.chunks_mut(pixels * 3).take(frames) {
            for (c, piece) in frame.chunks_mut(chunk * 3).enumerate() {
                per_chunk[c].push(piece);
            }
        }
    }
    per_chunk
}

/// Separate a stack into diffuse and specular components, writing into
/// caller-provided buffers. `diffuse` / `specular` (F*H*W*3, frame-major) are
/// optional; the per-pixel maps are always written.
///
/// The stack is read in place: each worker gathers a chunk of consecutive
/// pixels (all frames) into a small pixel-major scratch buffer, estimates K_D
/// per pixel, then writes each frame's slice of the outputs contiguously.
pub fn separate_into(
    inp: &SeparationInputs,
    p: &SeparationParams,
    maps: PixelMaps,
    diffuse: Option<&mut [f32]>,
    specular: Option<&mut [f32]>,
) -> KernelResult<()> {
    check_inputs(inp, p)?;
    let s = inp.stack;
    let (frames, npix) = (s.frames, s.pixels());
    let ks = unit_illuminant(inp.illuminant, frames)?;
    let ks_constant = inp.illuminant.len() == 3;
    let expect = |name: &str, len: usize, want: usize| -> KernelResult<()> {
        if len != want {
            return Err(KernelError::InvalidInput(format!(
                "{name}: output buffer has {len} values, expected {want}"
            )));
        }
        Ok(())
    };
    expect("kd", maps.kd.len(), npix * 3)?;
    expect("confidence", maps.confidence.len(), npix)?;
    expect("angle", maps.angle.len(), npix)?;
    expect("residual", maps.residual.len(), npix)?;
    expect("flags", maps.flags.len(), npix)?;
    expect("valid_count", maps.valid_count.len(), npix)?;
    if let Some(d) = diffuse.as_deref() {
        expect("diffuse", d.len(), frames * npix * 3)?;
    }
    if let Some(d) = specular.as_deref() {
        expect("specular", d.len(), frames * npix * 3)?;
    }

    // ~64K floats of scratch per chunk: stays in L2 while it is used twice.
    let chunk = (16384 / frames).clamp(16, 1024);
    let n_chunks = npix.div_ceil(chunk);
    let mut diffuse_slices = frame_slices(diffuse, frames, npix, chunk, n_chunks);
    let mut specular_slices = frame_slices(specular, frames, npix, chunk, n_chunks);
    let mut chunks = Vec::with_capacity(n_chunks);
    {
        let mut kd = maps.kd.chunks_mut(chunk * 3);
        let mut conf = maps.confidence.chunks_mut(chunk);
        let mut ang = maps.angle.chunks_mut(chunk);
        let mut res = maps.residual.chunks_mut(chunk);
        let mut fl = maps.flags.chunks_mut(chunk);
        let mut vc = maps.valid_count.chunks_mut(chunk);
        for c in 0..n_chunks {
            let first = c * chunk;
            chunks.push(Chunk {
                first_pixel: first,
                pixels: chunk.min(npix - first),
                kd: kd.next().unwrap(),
                confidence: conf.next().unwrap(),
                angle: ang.next().unwrap(),
                residual: res.next().unwrap(),
                flags: fl.next().unwrap(),
                valid_count: vc.next().unwrap(),
                diffuse: std::mem::take(&mut diffuse_slices[c]),
                specular: std::mem::take(&mut specular_slices[c]),
            });
        }
    }

    chunks.into_par_iter().try_for_each_init(
        || Scratch {
            samples: vec![0.0; chunk * frames * 3],
            saturated: vec![false; chunk * frames],
            valid: Vec::with_capacity(frames),
            order: Vec::with_capacity(frames),
            beta: Vec::with_capacity(frames),
            inv_norms: Vec::with_capacity(frames),
            modes: Vec::with_capacity(chunk),
            split_c: Vec::with_capacity(chunk),
            split_inv_det: Vec::with_capacity(chunk),
        },
        |scr, mut ch| process_chunk(inp, p, &ks, ks_constant, scr, &mut ch),
    )
}

// Index loops over frames and pixels read clearer than zipped iterators here.
#[allow(clippy::needless_range_loop)]
fn process_chunk(
    inp: &SeparationInputs,
    p: &SeparationParams,
    ks: &[[f32; 3]],
    ks_constant: bool,
    scr: &mut Scratch,
    ch: &mut Chunk,
) -> KernelResult<()> {
    let s = inp.stack;
    let (frames, npix) = (s.frames, s.pixels());
    let (p0, np) = (ch.first_pixel, ch.pixels);

    // Gather frame by frame (contiguous reads) into pixel-major scratch.
    for f in 0..frames {
        let src = &s.data[(f * npix + p0) * 3..(f * npix + p0 + np) * 3];
        // Branch-free finiteness test of the whole slice (vectorises); the
        // offending sample is located only on failure.
        let all_finite = src.iter().fold(true, |ok, v| ok & v.is_finite());
        if !all_finite {
            let bad = src.iter().position(|v| !v.is_finite()).unwrap_or(0) / 3;
            let pix = p0 + bad;
            return Err(KernelError::InvalidInput(format!(
                "stack: non-finite value (NaN or Inf) at frame {f}, pixel (row {}, column {}); \
                 replace or mask invalid samples before separating",
                pix / s.width,
                pix % s.width
            )));
        }
        let level = p.saturation_level;
        for (j, v) in src.chunks_exact(3).enumerate() {
            let dst = (j * frames + f) * 3;
            scr.samples[dst..dst + 3].copy_from_slice(v);
            scr.saturated[j * frames + f] = v[0].max(v[1]).max(v[2]) >= level;
        }
        if let Some(sat) = inp.saturated {
            let src = &sat[f * npix + p0..f * npix + p0 + np];
            for (j, &flag) in src.iter().enumerate() {
                scr.saturated[j * frames + f] |= flag;
            }
        }
    }

    // K_D and quality per pixel.
    scr.modes.clear();
    scr.split_c.clear();
    scr.split_inv_det.clear();
    for j in 0..np {
        let masked = inp.mask.is_some_and(|m| !m[p0 + j]);
        let est = if masked {
            PixelEstimate {
                mode: PixelMode::Masked,
                kd_unit_sum: [f32::NAN; 3],
                confidence: f32::NAN,
                angle: f32::NAN,
                residual: f32::NAN,
                flags: flags::MASKED,
                valid: 0,
            }
        } else {
            estimate_pixel(
                &scr.samples[j * frames * 3..(j + 1) * frames * 3],
                &scr.saturated[j * frames..(j + 1) * frames],
                ks,
                ks_constant,
                p,
                &mut scr.valid,
                &mut scr.order,
                &mut scr.beta,
                &mut scr.inv_norms,
            )
        };
        ch.kd[3 * j..3 * j + 3].copy_from_slice(&est.kd_unit_sum);
        ch.confidence[j] = est.confidence;
        ch.angle[j] = est.angle;
        ch.residual[j] = est.residual;
        ch.flags[j] = est.flags;
        ch.valid_count[j] = est.valid;
        let (c, inv_det) = match est.mode {
            PixelMode::Split(kd) => {
                let c = dot(kd, ks[0]);
                (c, 1.0 / (1.0 - c * c))
            }
            _ => (0.0, 0.0),
        };
        scr.split_c.push(c);
        scr.split_inv_det.push(inv_det);
        scr.modes.push(est.mode);
    }

    // Per frame: G = M K^+ with g >= 0 (EQ33), then EQ35 and EQ36.
    let want_d = !ch.diffuse.is_empty();
    let want_s = !ch.specular.is_empty();
    if !(want_d || want_s) {
        return Ok(());
    }
    for f in 0..frames {
        let k = ks[f];
        for j in 0..np {
            let src = (j * frames + f) * 3;
            let m = [scr.samples[src], scr.samples[src + 1], scr.samples[src + 2]];
            let (d, sp) = if scr.saturated[j * frames + f] {
                ([f32::NAN; 3], [f32::NAN; 3])
            } else {
                match scr.modes[j] {
                    PixelMode::Masked => ([f32::NAN; 3], [f32::NAN; 3]),
                    PixelMode::Unseparated => (m, [0.0; 3]),
                    PixelMode::Split(kd) => {
                        let (gd, gs) = if ks_constant {
                            nnls2_pre(m, kd, k, scr.split_c[j], scr.split_inv_det[j])
                        } else {
                            nnls2(m, kd, k, dot(kd, k))
                        };
                        (
                            [gd * kd[0], gd * kd[1], gd * kd[2]],
                            [gs * k[0], gs * k[1], gs * k[2]],
                        )
                    }
                }
            };
            if want_d {
                ch.diffuse[f][3 * j..3 * j + 3].copy_from_slice(&d);
            }
            if want_s {
                ch.specular[f][3 * j..3 * j + 3].copy_from_slice(&sp);
            }
        }
    }
    Ok(())
}

/// A zeroed buffer for a large output. On Linux the kernel is asked to back it
/// with transparent huge pages before it is first touched: writing a fresh
/// 4 KiB-paged buffer costs a page fault per 4 KiB, which measured 3x the
/// time of the writes themselves on the benchmark machine.
pub fn large_zeroed(len: usize) -> Vec<f32> {
    let v = vec![0f32; len];
    #[cfg(target_os = "linux")]
    {
        const HUGE: usize = 2 << 20;
        let start = v.as_ptr() as usize;
        let end = start + len * std::mem::size_of::<f32>();
        let first = start.div_ceil(HUGE) * HUGE;
        let last = end / HUGE * HUGE;
        if last > first {
            // SAFETY: the range lies inside the allocation; MADV_HUGEPAGE only
            // changes how the kernel backs pages, not their contents.
            unsafe {
                libc::madvise(
                    first as *mut libc::c_void,
                    last - first,
                    libc::MADV_HUGEPAGE,
                );
            }
        }
    }
    v
}

/// Separate a stack, allocating the outputs (`want_diffuse`, `want_specular`).
pub fn separate(
    inp: &SeparationInputs,
    p: &SeparationParams,
    want_diffuse: bool,
    want_specular: bool,
) -> KernelResult<Separation> {
    let s = inp.stack;
    let npix = s.pixels();
    let total = s.frames * npix * 3;
    let mut diffuse = want_diffuse.then(|| large_zeroed(total));
    let mut specular = want_specular.then(|| large_zeroed(total));
    let mut kd = vec![0f32; npix * 3];
    let mut confidence = vec![0f32; npix];
    let mut angle = vec![0f32; npix];
    let mut residual = vec![0f32; npix];
    let mut flags = vec![0u8; npix];
    let mut valid_count = vec![0u32; npix];
    separate_into(
        inp,
        p,
        PixelMaps {
            kd: &mut kd,
            confidence: &mut confidence,
            angle: &mut angle,
            residual: &mut residual,
            flags: &mut flags,
            valid_count: &mut valid_count,
        },
        diffuse.as_deref_mut(),
        specular.as_deref_mut(),
    )?;
    Ok(Separation {
        diffuse,
        specular,
        kd,
        confidence,
        angle,
        residual,
        flags,
        valid_count,
    })
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;

    /// Deterministic normal deviates (splitmix64 + Box-Muller).
    struct Rng(u64);
    impl Rng {
        fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }
        fn uniform(&mut self) -> f64 {
            ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
        fn normal(&mut self) -> f64 {
            let (u, v) = (self.uniform(), self.uniform());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        }
    }

    /// One pixel lit by a light sweeping over it: diffuse cos-shading, a
    /// narrow specular lobe, optional shadowed frames; returns (M, D, S).
    fn pixel_sequence(
        frames: usize,
        kd: [f32; 3],
        ks: &[[f32; 3]],
        spec_peak: f32,
        noise: f64,
        rng: &mut Rng,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let mut m = vec![0f32; frames * 3];
        let mut d = vec![0f32; frames * 3];
        let mut s = vec![0f32; frames * 3];
        for f in 0..frames {
            let t = (f as f32 + 0.5) / frames as f32 * 2.0 - 1.0; // -1..1
            let shade = (1.2 * t).cos().max(0.0) * 0.6;
            let spec = spec_peak * (-(t - 0.1).powi(2) / (2.0 * 0.08f32.powi(2))).exp();
            let k = if ks.len() == 1 { ks[0] } else { ks[f] };
            for c in 0..3 {
                d[3 * f + c] = shade * kd[c];
                s[3 * f + c] = spec * k[c];
                m[3 * f + c] = d[3 * f + c] + s[3 * f + c] + (noise * rng.normal()) as f32;
            }
        }
        (m, d, s)
    }

    /// Stack (F, 1, W, 3) from W pixel sequences.
    fn to_stack(seqs: &[Vec<f32>], frames: usize) -> Vec<f32> {
        let w = seqs.len();
        let mut out = vec![0f32; frames * w * 3];
        for (x, seq) in seqs.iter().enumerate() {
            for f in 0..frames {
                out[(f * w + x) * 3..(f * w + x) * 3 + 3].copy_from_slice(&seq[3 * f..3 * f + 3]);
            }
        }
        out
    }

    fn run(
        stack: &[f32],
        frames: usize,
        width: usize,
        ks: &[f32],
        mask: Option<&[bool]>,
        sat: Option<&[bool]>,
        p: &SeparationParams,
    ) -> Separation {
        let inp = SeparationInputs {
            stack: StackView {
                data: stack,
                frames,
                height: 1,
                width,
            },
            illuminant: ks,
            mask,
            saturated: sat,
        };
        separate(&inp, p, true, true).unwrap()
    }

    #[test]
    fn smallest_eigenvalue_of_3x3() {
        // diag(1, 2, 5) rotated: eigenvalues are kept.
        let (c, s) = (0.6f64, 0.8f64);
        let r = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let d = [1.0, 2.0, 5.0];
        let m = |i: usize, j: usize| (0..3).map(|k| r[i][k] * d[k] * r[j][k]).sum::<f64>();
        let a = [m(0, 0), m(0, 1), m(0, 2), m(1, 1), m(1, 2), m(2, 2)];
        assert!((sym3_min_eigenvalue(a) - 1.0).abs() < 1e-12);
        assert!((sym3_min_eigenvalue([3.0, 0.0, 0.0, 2.0, 0.0, 4.0]) - 2.0).abs() < 1e-12);
        // Rank 2 (samples in a plane): zero.
        let a = [1.0, 1.0, 0.0, 1.0, 0.0, 1.0];
        assert!(sym3_min_eigenvalue(a).abs() < 1e-12);
    }

    #[test]
    fn nnls2_matches_brute_force() {
        let mut rng = Rng(7);
        for _ in 0..2000 {
            let kd = normalized([rng.uniform(), rng.uniform(), rng.uniform()]).unwrap();
            let ks = normalized([rng.uniform(), rng.uniform(), rng.uniform()]).unwrap();
            let c = dot(kd, ks);
            if c > 0.999 {
                continue;
            }
            let m = [
                rng.normal() as f32,
                rng.normal() as f32,
                rng.normal() as f32,
            ];
            let (gd, gs) = nnls2(m, kd, ks, c);
            assert!(gd >= 0.0 && gs >= 0.0);
            let obj = |a: f32, b: f32| {
                let r = [
                    m[0] - a * kd[0] - b * ks[0],
                    m[1] - a * kd[1] - b * ks[1],
                    m[2] - a * kd[2] - b * ks[2],
                ];
                dot(r, r)
            };
            let best = obj(gd, gs);
            // Grid search over the feasible quadrant around the solution.
            for i in 0..40 {
                for k in 0..40 {
                    let a = i as f32 * 0.1;
                    let b = k as f32 * 0.1;
                    assert!(
                        obj(a, b) >= best - 1e-4,
                        "not optimal: {best} vs {}",
                        obj(a, b)
                    );
                }
            }
        }
    }

    #[test]
    fn exact_pixel_is_separated_exactly() {
        let frames = 24;
        let kd = [0.7f32, 0.25, 0.1];
        let ks = [[0.36f32, 0.33, 0.31]];
        let mut rng = Rng(1);
        let (m, d, s) = pixel_sequence(frames, kd, &ks, 0.8, 0.0, &mut rng);
        let stack = to_stack(&[m], frames);
        let r = run(
            &stack,
            frames,
            1,
            &ks[0],
            None,
            None,
            &SeparationParams::default(),
        );
        let diff = r.diffuse.unwrap();
        let spec = r.specular.unwrap();
        for i in 0..frames * 3 {
            assert!(
                (diff[i] - d[i]).abs() < 1e-5,
                "diffuse {i}: {} vs {}",
                diff[i],
                d[i]
            );
            assert!(
                (spec[i] - s[i]).abs() < 1e-5,
                "specular {i}: {} vs {}",
                spec[i],
                s[i]
            );
        }
        let sum: f32 = kd.iter().sum();
        for c in 0..3 {
            assert!((r.kd[c] - kd[c] / sum).abs() < 1e-5);
        }
        assert_eq!(r.flags[0], 0);
        assert!(r.residual[0] < 1e-8);
        assert!(r.confidence[0] > 0.9, "confidence {}", r.confidence[0]);
    }

    #[test]
    fn noisy_pixels_give_accurate_kd_and_diffuse() {
        // 0.5 % noise: the robust K_D must be far better than one extreme sample.
        let frames = 24;
        let ks = [[0.34f32, 0.33, 0.33]];
        let mut rng = Rng(3);
        let colours = [
            [0.7f32, 0.25, 0.1],
            [0.1, 0.6, 0.3],
            [0.2, 0.3, 0.8],
            [0.6, 0.55, 0.2],
        ];
        let mut seqs = Vec::new();
        let mut truth = Vec::new();
        for i in 0..400 {
            let kd = colours[i % 4];
            let (m, d, _) = pixel_sequence(frames, kd, &ks, 0.7, 0.005, &mut rng);
            seqs.push(m);
            truth.push(d);
        }
        let w = seqs.len();
        let stack = to_stack(&seqs, frames);
        let r = run(
            &stack,
            frames,
            w,
            &ks[0],
            None,
            None,
            &SeparationParams::default(),
        );
        let diff = r.diffuse.unwrap();
        let mut se = 0f64;
        for (x, d) in truth.iter().enumerate() {
            for f in 0..frames {
                for c in 0..3 {
                    let e = diff[(f * w + x) * 3 + c] - d[3 * f + c];
                    se += (e * e) as f64;
                }
            }
        }
        let rmse = (se / (w * frames * 3) as f64).sqrt();
        // Peak diffuse is 0.6*0.8 = 0.42; 40 dB of a unit peak is RMSE 0.01.
        // Per-sample noise alone is 0.005, the split must not add much to it.
        assert!(rmse < 0.006, "diffuse RMSE {rmse}");
        // K_D chromaticity error: robust estimate vs the literal EQ34 (the one
        // sample farthest in angle from K_S), on the same pixels.
        let (mut err_robust, mut err_eq34) = (0f64, 0f64);
        for (x, seq) in seqs.iter().enumerate() {
            let kd = colours[x % 4];
            let s: f32 = kd.iter().sum();
            let ksn = normalized([0.34, 0.33, 0.33]).unwrap();
            let far = (0..frames)
                .map(|f| [seq[3 * f], seq[3 * f + 1], seq[3 * f + 2]])
                .filter(|m| m[0] + m[1] + m[2] > 0.0)
                .min_by(|a, b| {
                    (dot(*a, ksn) / dot(*a, *a).sqrt())
                        .total_cmp(&(dot(*b, ksn) / dot(*b, *b).sqrt()))
                })
                .unwrap();
            let fs = far[0] + far[1] + far[2];
            for c in 0..3 {
                err_robust += ((r.kd[3 * x + c] - kd[c] / s) as f64).powi(2);
                err_eq34 += ((far[c] / fs - kd[c] / s) as f64).powi(2);
            }
        }
        let rms_robust = (err_robust / (3 * w) as f64).sqrt();
        let rms_eq34 = (err_eq34 / (3 * w) as f64).sqrt();
        // Measured: robust 0.0023, literal EQ34 0.018; require 3x better and 0.004 absolute.
        assert!(
            rms_robust < 0.004,
            "K_D chromaticity RMS error {rms_robust}"
        );
        assert!(
            rms_robust * 3.0 < rms_eq34,
            "robust {rms_robust} vs EQ34 {rms_eq34}"
        );
    }

    #[test]
    fn per_frame_illuminant_is_used() {
        let frames = 30;
        let kd = [0.2f32, 0.5, 0.7];
        let ks: Vec<[f32; 3]> = (0..frames)
            .map(|f| {
                let t = f as f32 / frames as f32;
                [0.45 - 0.1 * t, 0.33, 0.22 + 0.1 * t]
            })
            .collect();
        let mut rng = Rng(5);
        let (m, d, s) = pixel_sequence(frames, kd, &ks, 0.9, 0.0, &mut rng);
        let stack = to_stack(&[m], frames);
        let flat: Vec<f32> = ks.iter().flatten().copied().collect();
        let r = run(
            &stack,
            frames,
            1,
            &flat,
            None,
            None,
            &SeparationParams::default(),
        );
        let diff = r.diffuse.unwrap();
        let spec = r.specular.unwrap();
        for i in 0..frames * 3 {
            assert!(
                (diff[i] - d[i]).abs() < 1e-4,
                "diffuse {i}: {} vs {}",
                diff[i],
                d[i]
            );
            assert!(
                (spec[i] - s[i]).abs() < 1e-4,
                "specular {i}: {} vs {}",
                spec[i],
                s[i]
            );
        }
    }

    #[test]
    fn grey_pixel_is_left_unseparated() {
        let frames = 20;
        let ks = [[1.0f32, 1.0, 1.0]];
        let mut rng = Rng(9);
        let (m, _, _) = pixel_sequence(frames, [0.5, 0.5, 0.5], &ks, 0.5, 0.001, &mut rng);
        let stack = to_stack(std::slice::from_ref(&m), frames);
        let r = run(
            &stack,
            frames,
            1,
            &ks[0],
            None,
            None,
            &SeparationParams::default(),
        );
        assert!(r.flags[0] & flags::UNSEPARATED != 0);
        assert_eq!(r.confidence[0], 0.0);
        let diff = r.diffuse.unwrap();
        let spec = r.specular.unwrap();
        assert_eq!(diff, m, "unseparated pixel: diffuse = observation");
        assert!(spec.iter().all(|v| *v == 0.0));
    }

    #[test]
    fn dark_masked_saturated_and_single_frame() {
        let frames = 10;
        let ks = [0.33f32, 0.33, 0.34];
        let mut rng = Rng(11);
        let (lit, _, _) = pixel_sequence(frames, [0.6, 0.3, 0.1], &[ks], 0.6, 0.0, &mut rng);
        let dark = vec![1e-4f32; frames * 3];
        let stack = to_stack(&[lit.clone(), dark, lit.clone()], frames);
        let mask = [true, true, false];
        let mut sat = vec![false; frames * 3];
        sat[4 * 3] = true; // frame 4 of pixel 0
        let p = SeparationParams {
            noise_floor: 0.01,
            ..Default::default()
        };
        let r = run(&stack, frames, 3, &ks, Some(&mask), Some(&sat), &p);
        let diff = r.diffuse.unwrap();
        // Pixel 0: saturated sample unknown, others finite.
        assert!(r.flags[0] & flags::SATURATED != 0);
        assert!(diff[(4 * 3) * 3].is_nan());
        assert!(diff[(3 * 3) * 3].is_finite());
        assert!(r.kd[0].is_finite());
        // Pixel 1: dark, K_D unknown, unseparated.
        assert!(r.flags[1] & flags::DARK != 0 && r.flags[1] & flags::UNSEPARATED != 0);
        assert!(r.kd[3].is_nan());
        assert_eq!(diff[3], 1e-4);
        // Pixel 2: masked, NaN everywhere.
        assert_eq!(r.flags[2], flags::MASKED);
        assert!(r.kd[6].is_nan() && diff[6].is_nan() && r.confidence[2].is_nan());

        // A single frame: K_D = the sample, flagged, all diffuse.
        let one = &lit[9..12];
        let r = run(one, 1, 1, &ks, None, None, &SeparationParams::default());
        assert!(r.flags[0] & flags::FEW_SAMPLES != 0);
        assert_eq!(r.confidence[0], 0.0);
        let diff = r.diffuse.unwrap();
        for c in 0..3 {
            assert!((diff[c] - one[c]).abs() < 1e-6);
        }
    }

    #[test]
    fn bad_inputs_are_rejected() {
        let stack = vec![0.5f32; 2 * 4 * 3];
        let mk = |data: &[f32], ks: &[f32]| {
            let inp = SeparationInputs {
                stack: StackView {
                    data,
                    frames: 2,
                    height: 2,
                    width: 2,
                },
                illuminant: ks,
                mask: None,
                saturated: None,
            };
            separate(&inp, &SeparationParams::default(), true, false)
        };
        let e = mk(&stack, &[1.0, 0.0, 1.0]).unwrap_err();
        assert!(e.to_string().contains("illuminant"), "{e}");
        let e = mk(&stack, &[1.0, 1.0]).unwrap_err();
        assert!(e.to_string().contains("illuminant"), "{e}");
        let mut bad = stack.clone();
        bad[3 * 5 + 1] = f32::NAN; // frame 1, pixel 1
        let e = mk(&bad, &[1.0, 1.0, 1.0]).unwrap_err();
        assert!(
            e.to_string().contains("frame 1, pixel (row 0, column 1)"),
            "{e}"
        );
        let e = mk(&stack[..10], &[1.0, 1.0, 1.0]).unwrap_err();
        assert!(e.to_string().contains("stack"), "{e}");
    }
}
