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
//! 2. the dichromatic plane (constant K_S): projected orthogonally to K_S, a
//!    sample g_D K_D + g_S K_S becomes g_D P(K_D), so every sample lies on one
//!    ray whatever its specular part. The plane is span(K_S, u), u the
//!    principal axis of the projected samples (a 2x2 eigenproblem from one
//!    pass), the plane through K_S closest to the samples; its small
//!    eigenvalue is the energy outside it, pure noise under the model. Samples
//!    whose angular noise exceeds `MAX_ANGULAR_NOISE` are dropped;
//! 3. a seed is the mean of the `seed_fraction` of valid samples farthest in
//!    angle from K_S (by a lower confidence bound of the angle);
//! 4. trimmed mean-shift on the angle inside the plane: K_D is the mean of the
//!    samples whose angle from K_S lies within [-`window_sigmas`, +max(3,
//!    1.5 `window_sigmas`)] angular noise deviations of K_D's own angle (and
//!    within the upper width out of the plane), iterated until the window no
//!    longer changes. It converges on the cluster of pure-diffuse samples
//!    without the upward bias of picking extremes of noisy angles; the tighter
//!    side towards K_S limits the pull of samples that still hold some
//!    specular light (rough surfaces: about `window_sigmas` deviations at
//!    worst, a trade-off measured on synthetic scenes). K_D is the mean of
//!    the final window in 3-D, so an error of the given K_S tilts the plane
//!    but does not bias K_D towards the highlights.
//!
//! ## One K_S per frame (`PerFrameModel`)
//! A per-frame K_S,f is the light's colour changing over the sequence (the
//! sun reddens with air mass), and that light lights the body too. In the
//! default `Tinted` model the camera's body colour in frame f is
//! K_D (x) E_f, E_f = k_f / k_ref componentwise (k_f the unit-sum K_S,f,
//! k_ref their mean): the diagonal (von Kries) model, exact where the colour
//! is rendered or sensed in three narrow bands. The dichromatic model
//! m_f = g_D K_D,f + g_S K_S,f is not invariant under a per-frame diagonal
//! rescale when K_D is held fixed, but with K_D,f tinted like K_S,f it is:
//! m_f / E_f = g_D K_D + g_S' k_ref, a constant-K_S problem. So each sample
//! is divided by E_f where the chunk is gathered (after the saturation test,
//! on the camera's values), the constant-K_S estimator and split run
//! unchanged with K_S = k_ref, and the components are multiplied back by
//! E_f as they are written (an unseparated pixel's diffuse is the camera's
//! own value, not a rounded round trip). `kd` is then the body colour under
//! the mean light colour; the angle, residual and confidence are measured in
//! that frame. On the synthetic sun path (sun colour drifting ~0.1 in red and
//! blue chromaticity, body tinted alike) it gains 3 dB of diffuse PSNR and
//! a quarter of the K_D error over the `FixedBody` model.
//!
//! `FixedBody` keeps K_D the same in every frame (EQ31 with a per-frame K_S
//! literally). Its samples are not coplanar: `estimate_pixel` seeds from the
//! angles to each frame's K_S (and to the mean K_S), measures the noise
//! outside the planes span(K_D, K_S,f) and runs the mean-shift in 3-D,
//! re-estimating the noise at each step; it is scalar, several times slower.
//!
//! ## Speed
//! Each worker gathers a chunk of ~340 consecutive pixels (24 frames) into
//! planes of R, G, B (L2-resident; a saturated sample is NaN there, so it is
//! invalid for the estimate and NaN in both outputs without a test of its
//! own), estimates K_D for 8 pixels at once, one per SIMD lane
//! (`estimate_group`, the same f32 operations in the same order as the
//! scalar reference `estimate_pixel_constant`, which also takes the rare
//! lanes the vector code cannot decide), then splits frame by frame and
//! writes the interleaved outputs with streaming stores (g broadcast to its
//! three channels times the interleaved K_D or K_S: no transpose). The
//! 8-lane vectors (`lanes8`) are plain arrays that LLVM vectorises; the
//! chunk kernel is compiled three times, for baseline x86-64, AVX2 and
//! AVX-512 (chosen at run time), so no `-C target-cpu` is needed. In the
//! AVX2 and AVX-512 builds the gather and the split, where LLVM's
//! vectoriser produced shuffles, lane reversals and stack spills, are
//! written with intrinsics (`gather_row_avx2`, `split_block_avx2`: the same
//! IEEE operations in the same order, so the bits match the portable build),
//! and the gather prefetches 3 KiB ahead of itself, across the 4 KiB page
//! boundaries where the hardware prefetchers stop. A tinted
//! per-frame K_S runs the same code (plus a multiply per sample at the gather
//! and per output value); a fixed-body one is estimated by the scalar
//! `estimate_pixel`.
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
    /// How a per-frame K_S relates to the body colour (ignored for a constant K_S).
    pub per_frame: PerFrameModel,
}

/// The model of a per-frame specular colour K_S,f (an illuminant of shape (F, 3)).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PerFrameModel {
    /// K_S,f is the colour of the light, which lights the body too: the
    /// camera's body colour in frame f is K_D,f = K_D (x) E_f with
    /// E_f = k_f / k_ref componentwise (k_f the unit-sum K_S,f, k_ref their
    /// mean), the diagonal (von Kries) model of a colour change of the light,
    /// exact for RGB rendering and for narrow-band sensors. Dividing each
    /// sample by E_f maps the stack exactly onto a constant-K_S problem with
    /// K_S = k_ref, so the 8-lane projected estimator runs; K_D is the body
    /// colour under the mean light colour, and the components are mapped
    /// back per frame (diffuse along K_D (x) E_f, specular along K_S,f).
    #[default]
    Tinted,
    /// K_D is the same in every frame and only K_S changes (EQ31 literally
    /// with a per-frame K_S): the samples are not coplanar, K_D comes from
    /// the scalar 3-D mean-shift (`estimate_pixel`), several times slower.
    FixedBody,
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
            per_frame: PerFrameModel::Tinted,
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
    /// K_D-K_S angle [rad] (tinted per-frame K_S: under the mean light colour;
    /// fixed body: the smallest over the frames); NaN where K_D is unknown.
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

/// Pixels estimated at once, one per SIMD lane: the K_D estimate runs on
/// `LANES` pixels in lock-step (structure of arrays) so that the compiler
/// vectorises across pixels instead of along one pixel's short sample list.
const LANES: usize = lanes8::N;

/// Per-worker scratch. Chunk arrays are frame-major within the chunk
/// (index `f * width + j`, j the pixel in the chunk); group arrays hold the
/// `LANES` pixels being estimated (index `f * LANES + l`), they stay in L1.
struct Scratch {
    /// Chunk width (pixels, a multiple of LANES).
    width: usize,
    /// The chunk's samples, NaN where saturated.
    red: Vec<f32>,
    green: Vec<f32>,
    blue: Vec<f32>,
    /// Per pixel of the chunk: unit K_D (0 where not split, NaN where masked).
    kd: [Vec<f32>; 3],
    /// The same, interleaved (r g b per pixel).
    kd_interleaved: Vec<f32>,
    /// The chunk's per-pixel maps, streamed out once the chunk is estimated.
    map_kd: Vec<f32>,
    map_confidence: Vec<f32>,
    map_angle: Vec<f32>,
    map_residual: Vec<f32>,
    map_flags: Vec<u8>,
    map_valid: Vec<u32>,
    /// Per pixel (constant K_S): K_D.K_S and 1 / (1 - (K_D.K_S)^2).
    split_c: Vec<f32>,
    split_inv_det: Vec<f32>,
    /// Per pixel, lane masks: not split (diffuse = observation, specular = 0).
    pass_through: Vec<u32>,
    /// Per block of LANES pixels: any pixel passes through.
    block_pass: Vec<bool>,
    /// Per pixel, lane masks: outside the mask (every output NaN).
    masked: Vec<u32>,
    /// Group arrays of the projected estimate: coordinates in the plane (a
    /// along u, b along K_S), out of it (d), norms, seed keys and window bounds.
    work_a: Vec<F8>,
    work_b: Vec<F8>,
    work_d: Vec<F8>,
    work_norm: Vec<F8>,
    work_key: Vec<F8>,
    work_lo: Vec<F8>,
    work_hi: Vec<F8>,
    /// One pixel's samples (pixel-major) for the scalar estimate.
    pixel_samples: Vec<f32>,
    pixel_saturated: Vec<bool>,
    valid: Vec<u32>,
    order: Vec<(f32, u32)>,
    beta: Vec<f32>,
    inv_norms: Vec<f32>,
    projected: Vec<[f32; 5]>,
}

impl Scratch {
    fn new(width: usize, frames: usize) -> Self {
        let chunk = || vec![0f32; width * frames];
        Scratch {
            width,
            red: chunk(),
            green: chunk(),
            blue: chunk(),
            kd: [vec![0.0; width], vec![0.0; width], vec![0.0; width]],
            kd_interleaved: vec![0.0; 3 * width],
            map_kd: vec![0.0; 3 * width],
            map_confidence: vec![0.0; width],
            map_angle: vec![0.0; width],
            map_residual: vec![0.0; width],
            map_flags: vec![0; width],
            map_valid: vec![0; width],
            split_c: vec![0.0; width],
            split_inv_det: vec![0.0; width],
            pass_through: vec![0; width],
            block_pass: vec![false; width / LANES],
            masked: vec![0; width],
            work_a: vec![F8::splat(0.0); frames],
            work_b: vec![F8::splat(0.0); frames],
            work_d: vec![F8::splat(0.0); frames],
            work_norm: vec![F8::splat(0.0); frames],
            work_key: vec![F8::splat(0.0); frames],
            work_lo: vec![F8::splat(0.0); frames],
            work_hi: vec![F8::splat(0.0); frames],
            pixel_samples: vec![0.0; frames * 3],
            pixel_saturated: vec![false; frames],
            valid: Vec::with_capacity(frames),
            order: Vec::with_capacity(frames),
            beta: Vec::with_capacity(frames),
            inv_norms: Vec::with_capacity(frames),
            projected: Vec::with_capacity(frames),
        }
    }
}

/// A constant K_S (unit) and an orthonormal basis of the plane orthogonal to it.
struct KsBasis {
    s: [f32; 3],
    e1: [f32; 3],
    e2: [f32; 3],
}

/// The per-frame light colour of the `Tinted` model: samples of frame f are
/// divided by `scale[f]` (multiplied by `inv_scale[f]`) into the frame of the
/// reference colour `reference` (unit length), where K_S is constant.
struct Tint {
    /// E_f = k_f / k_ref componentwise (unit-sum chromaticities).
    scale: Vec<[f32; 3]>,
    /// 1 / E_f, componentwise.
    inv_scale: Vec<[f32; 3]>,
    /// k_ref, the mean unit-sum K_S,f, at unit length.
    reference: [f32; 3],
}

impl Tint {
    /// From a validated (F x 3) illuminant (positive finite parts).
    fn new(illuminant: &[f32], frames: usize) -> Tint {
        let chroma: Vec<[f64; 3]> = (0..frames)
            .map(|f| {
                let k = &illuminant[3 * f..3 * f + 3];
                let sum = k[0] as f64 + k[1] as f64 + k[2] as f64;
                [k[0] as f64 / sum, k[1] as f64 / sum, k[2] as f64 / sum]
            })
            .collect();
        let mut mean = [0f64; 3];
        for k in &chroma {
            for c in 0..3 {
                mean[c] += k[c];
            }
        }
        // Rows all alike give E_f = 1 exactly (the mean of equal f64 values
        // is that value): the constant-K_S result to the bit.
        let reference_sum = mean.map(|v| (v / frames as f64) as f32);
        let scale: Vec<[f32; 3]> = chroma
            .iter()
            .map(|k| std::array::from_fn(|c| (k[c] as f32) / reference_sum[c]))
            .collect();
        let inv_scale = scale.iter().map(|e| e.map(|v| 1.0 / v)).collect();
        let reference = normalized(reference_sum.map(|v| v as f64)).expect("positive parts");
        Tint {
            scale,
            inv_scale,
            reference,
        }
    }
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
#[derive(Clone)]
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

/// Estimate K_D and the quality of one pixel from its F samples
/// (pixel-major) by the 3-D mean-shift: the estimator of a per-frame K_S.
/// With `ks_constant` it is the previous constant-K_S estimator, which the
/// tests hold the projected one (`estimate_pixel_constant`) against.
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

// ------------------------------------------------ projected estimate (constant K_S)

/// An orthonormal basis (e1, e2) of the plane orthogonal to unit `s`.
fn complement_basis(s: [f32; 3]) -> ([f32; 3], [f32; 3]) {
    // Cross with the coordinate axis least aligned with s (well conditioned).
    let a = [s[0].abs(), s[1].abs(), s[2].abs()];
    let axis = if a[0] <= a[1] && a[0] <= a[2] {
        [1.0, 0.0, 0.0]
    } else if a[1] <= a[2] {
        [0.0, 1.0, 0.0]
    } else {
        [0.0, 0.0, 1.0]
    };
    let c = cross(s, axis);
    let e1 = normalized([c[0] as f64, c[1] as f64, c[2] as f64]).expect("s is a unit vector");
    let c = cross(s, e1);
    let e2 = normalized([c[0] as f64, c[1] as f64, c[2] as f64]).expect("s is a unit vector");
    (e1, e2)
}

/// Principal axis of the samples projected orthogonally to K_S, from their
/// 2x2 scatter [xx xy; xy yy] and their sum (sx, sy) in the basis (e1, e2):
/// the unit (v0, v1) whose projection on the sum is positive, and the
/// smallest eigenvalue, which is the energy outside the plane through K_S
/// closest to the samples. None when there is no axis (every sample along K_S).
#[inline(always)]
fn projected_axis(xx: f32, xy: f32, yy: f32, sx: f32, sy: f32) -> Option<([f32; 2], f32)> {
    let (xx, xy, yy) = (xx as f64, xy as f64, yy as f64);
    let h = 0.5 * (xx - yy);
    let r = (h * h + xy * xy).sqrt();
    let l_max = 0.5 * (xx + yy) + r;
    // l_min = det / l_max: no cancellation (the products of f32 are exact in f64).
    let l_min = if l_max > 0.0 {
        ((xx * yy - xy * xy) / l_max).max(0.0)
    } else {
        0.0
    };
    let (mut v0, mut v1) = if r > 0.0 {
        if h >= 0.0 {
            (h + r, xy)
        } else {
            (xy, r - h)
        }
    } else {
        (sx as f64, sy as f64) // isotropic: the mean direction
    };
    if v0 * (sx as f64) + v1 * (sy as f64) < 0.0 {
        v0 = -v0;
        v1 = -v1;
    }
    let nv = (v0 * v0 + v1 * v1).sqrt();
    if !(nv > 0.0 && nv.is_finite()) {
        return None;
    }
    Some(([(v0 / nv) as f32, (v1 / nv) as f32], l_min as f32))
}

/// max with the maxps convention of `lanes8::F8::max` (the second operand on NaN).
#[inline(always)]
fn max_ps(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

/// Number of seed samples for `n` valid samples: ceil(seed_fraction n), at least 3, at most n.
#[inline(always)]
fn seed_count(seed_fraction: f32, n: u32) -> u32 {
    let x = seed_fraction * n as f32;
    let t = x as u32;
    let ceil = t + ((t as f32) < x) as u32;
    ceil.max(3).min(n)
}

/// The quality maps and mode of a pixel from its final K_D (unit, 3-D) and
/// the sums of the estimate; shared by the scalar and the 8-lane paths.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn finish_pixel(
    kd: [f32; 3],
    ks: [f32; 3],
    sigma: f32,
    window_weight2: f32,
    e_out: f32,
    e_all: f32,
    n: u32,
    mut fl: u8,
    p: &SeparationParams,
) -> PixelEstimate {
    let nl = n as usize;
    if nl < p.min_valid {
        fl |= flags::FEW_SAMPLES;
    }
    let cos = dot(kd, ks).clamp(-1.0, 1.0);
    let angle = acos_poly(cos);
    let residual = if e_all > 0.0 { e_out / e_all } else { f32::NAN };
    if residual > p.max_residual {
        fl |= flags::HIGH_RESIDUAL;
    }
    let sum = kd[0] + kd[1] + kd[2];
    if !(sum > 0.0) {
        return degenerate_kd(fl, nl);
    }
    let kd_unit_sum = [kd[0] / sum, kd[1] / sum, kd[2] / sum];
    let mut out = PixelEstimate {
        mode: PixelMode::Unseparated,
        kd_unit_sum,
        confidence: 0.0,
        angle,
        residual,
        flags: fl | flags::UNSEPARATED,
        valid: n,
    };
    if angle < p.min_angle_rad {
        return out;
    }
    // Confidence: expected relative error of the split (angular error of K_D
    // over the sine of the K_D-K_S angle), margin above the angle threshold,
    // model residual and sample count.
    let sigma_kd = if window_weight2 > 0.0 {
        sigma / window_weight2.sqrt()
    } else {
        f32::INFINITY
    };
    let split_error = sigma_kd / (1.0 - cos * cos).max(0.0).sqrt().max(1e-6);
    let rel = split_error / 0.01;
    let c_err = 1.0 / (1.0 + rel * rel);
    let c_angle = if p.min_angle_rad > 0.0 {
        ((angle - p.min_angle_rad) / p.min_angle_rad).clamp(0.0, 1.0)
    } else {
        1.0
    };
    let c_res = p.max_residual / (p.max_residual + residual.max(0.0));
    let c_n = if nl < p.min_valid {
        0.0
    } else {
        ((nl - p.min_valid + 1) as f32 / p.min_valid as f32).min(1.0)
    };
    out.confidence = (c_err * c_angle * c_res * c_n).clamp(0.0, 1.0);
    out.flags = fl;
    out.mode = PixelMode::Split(kd);
    out
}

/// Robust K_D of one pixel under a constant K_S (thesis Sec 3.4, EQ34): the
/// reference of the 8-lane `estimate_group`, which performs the same f32
/// operations in the same order (so the two agree to the bit). `samples` are
/// pixel-major RGB, NaN where saturated.
///
/// Projected orthogonally to K_S, a sample g_D K_D + g_S K_S becomes
/// g_D P(K_D): every sample, whatever its specular part, lies on one ray, so
/// the dichromatic plane is span(K_S, u) with u the principal axis of the
/// projected samples (one pass, a 2x2 eigenproblem; its small eigenvalue is
/// the out-of-plane noise). Inside that fixed plane, K_D's angle from K_S is
/// a 1-D robust problem: the seed is the mean of the `seed_fraction` samples
/// farthest in angle from K_S (by a lower confidence bound of the angle,
/// EQ34 from several samples), then the trimmed mean-shift of the module
/// docs, whose window is fixed per sample, converges on the pure-diffuse
/// cluster. K_D is the mean of the samples of the final window in 3-D, so an
/// error of the given K_S tilts the plane but not K_D.
fn estimate_pixel_constant(
    samples: &[f32],
    ks: [f32; 3],
    p: &SeparationParams,
    work: &mut Vec<[f32; 5]>,
) -> PixelEstimate {
    let frames = samples.len() / 3;
    let (e1, e2) = complement_basis(ks);
    let mut fl = 0u8;
    let mut any_unsaturated = false;
    // Pass 1: valid samples, their coordinates (x, y) orthogonal to K_S and
    // z along it, the projected scatter.
    work.clear();
    let (mut xx, mut xy, mut yy, mut sx, mut sy) = (0f32, 0f32, 0f32, 0f32, 0f32);
    let mut n0 = 0u32;
    for f in 0..frames {
        let m = [samples[3 * f], samples[3 * f + 1], samples[3 * f + 2]];
        if m[0].is_nan() {
            fl |= flags::SATURATED;
            continue;
        }
        any_unsaturated = true;
        let m2 = m[0] * m[0] + m[1] * m[1] + m[2] * m[2];
        if !(m[0] + m[1] + m[2] > p.noise_floor && m2 > 0.0) {
            continue;
        }
        let x = dot(m, e1);
        let y = dot(m, e2);
        let z = dot(m, ks);
        xx += x * x;
        xy += x * y;
        yy += y * y;
        sx += x;
        sy += y;
        n0 += 1;
        work.push([x, y, z, m2, 0.0]);
    }
    let no_sample = |fl: u8| PixelEstimate {
        mode: PixelMode::Unseparated,
        kd_unit_sum: [f32::NAN; 3],
        confidence: 0.0,
        angle: f32::NAN,
        residual: f32::NAN,
        flags: fl
            | flags::FEW_SAMPLES
            | flags::UNSEPARATED
            | if any_unsaturated { flags::DARK } else { 0 },
        valid: 0,
    };
    if n0 == 0 {
        return no_sample(fl);
    }
    let Some((v, l_min)) = projected_axis(xx, xy, yy, sx, sy) else {
        // Every valid sample lies along K_S: K_D is parallel to it.
        let mut e_all = 0f32;
        for w in work.iter() {
            e_all += w[3];
        }
        return finish_parallel(ks, e_all, n0, fl, p);
    };
    // Preliminary noise and the angular-noise cut (see estimate_pixel).
    let sigma_pre = (l_min / (n0.max(3) - 2) as f32).sqrt();
    let sp2 = sigma_pre * sigma_pre;
    let two_sp = 2.0 * sigma_pre;
    // Pass 2: in-plane coordinate a along u, out-of-plane d, noise, seed keys.
    let (mut e_out, mut e_all, mut n) = (0f32, 0f32, 0u32);
    work.retain_mut(|w| {
        let [x, y, z, m2, _] = *w;
        if !(sp2 <= MAX_ANGULAR_NOISE * MAX_ANGULAR_NOISE * m2) {
            return false;
        }
        let a = x * v[0] + y * v[1];
        let d = y * v[0] - x * v[1];
        e_out += d * d;
        e_all += m2;
        n += 1;
        let norm = m2.sqrt();
        let inv = 1.0 / norm;
        let cos_b = z * inv;
        let sin_b = max_ps(1.0 - cos_b * cos_b, 0.0).sqrt();
        let key = -(cos_b + two_sp * inv * sin_b);
        *w = [a, z, d, norm, key];
        true
    });
    if n == 0 {
        return no_sample(fl);
    }
    let sigma = (e_out / (n.max(3) - 2) as f32).sqrt();
    // Seed (EQ34): the samples whose keys are among the seed_count largest
    // (repeated maxima, so ties are all taken).
    let mut threshold = f32::INFINITY;
    for _ in 0..seed_count(p.seed_fraction, n) {
        let mut best = f32::NEG_INFINITY;
        for w in work.iter() {
            best = max_ps(
                best,
                if w[4] < threshold {
                    w[4]
                } else {
                    f32::NEG_INFINITY
                },
            );
        }
        threshold = best;
    }
    let (mut sa, mut sb) = (0f32, 0f32);
    for w in work.iter() {
        if w[4] >= threshold {
            sa += w[0];
            sb += w[1];
        }
    }
    // Fixed window per sample: [-lo, +hi] angular noise deviations in the
    // plane (as offsets times |m|), and within hi out of it.
    let lo = -p.window_sigmas;
    let hi = (1.5 * p.window_sigmas).max(3.0);
    let bounds = |w: &[f32; 5]| -> (f32, f32) {
        let sig = max_ps(sigma, 1e-4 * w[3]);
        let hs = hi * sig;
        let lo_w = if w[2].abs() <= hs {
            lo * sig
        } else {
            f32::INFINITY
        };
        (lo_w, hs)
    };
    let window = |k: [f32; 2]| -> (f32, f32, f32, f32) {
        let (mut a, mut b, mut d, mut w2) = (0f32, 0f32, 0f32, 0f32);
        for w in work.iter() {
            let (lo_w, hi_w) = bounds(w);
            // In-plane offset from K_D = (ka u + kb s), positive away from K_S.
            let d_in = w[0] * k[1] - w[1] * k[0];
            if d_in >= lo_w && d_in <= hi_w {
                a += w[0];
                b += w[1];
                d += w[2];
                w2 += w[3] * w[3];
            }
        }
        (a, b, d, w2)
    };
    let unit2 = |a: f32, b: f32| -> Option<[f32; 2]> {
        let nn = (a * a + b * b).sqrt();
        let inv = 1.0 / nn;
        (nn > 0.0 && nn < f32::INFINITY).then_some([a * inv, b * inv])
    };
    let farthest = || {
        let mut best = (f32::NEG_INFINITY, 0usize);
        for (i, w) in work.iter().enumerate() {
            if w[4] > best.0 {
                best = (w[4], i);
            }
        }
        unit2(work[best.1][0], work[best.1][1])
    };
    // Trimmed mean-shift; the same window gives the same K_D, so an
    // unchanged K_D has converged. An empty window (a mixed seed in
    // noise-free data) restarts once from the single farthest sample.
    let mut restarted = false;
    let mut k = match unit2(sa, sb) {
        Some(k) => k,
        None => {
            restarted = true;
            match farthest() {
                Some(k) => k,
                None => return degenerate_kd(fl, n as usize),
            }
        }
    };
    for _ in 0..40 {
        let (a, b, _, _) = window(k);
        match unit2(a, b) {
            Some(next) => {
                let same = next == k;
                k = next;
                if same {
                    break;
                }
            }
            None => {
                if restarted {
                    break;
                }
                restarted = true;
                match farthest() {
                    Some(next) => k = next,
                    None => break,
                }
            }
        }
    }
    // K_D: the mean of the final window in 3-D.
    let (a, b, d, w2) = window(k);
    let u = [
        v[0] * e1[0] + v[1] * e2[0],
        v[0] * e1[1] + v[1] * e2[1],
        v[0] * e1[2] + v[1] * e2[2],
    ];
    let nrm = [
        v[0] * e2[0] - v[1] * e1[0],
        v[0] * e2[1] - v[1] * e1[1],
        v[0] * e2[2] - v[1] * e1[2],
    ];
    let kd3 = [
        a * u[0] + b * ks[0] + d * nrm[0],
        a * u[1] + b * ks[1] + d * nrm[1],
        a * u[2] + b * ks[2] + d * nrm[2],
    ];
    let kd = unit3(kd3).unwrap_or([
        k[0] * u[0] + k[1] * ks[0],
        k[0] * u[1] + k[1] * ks[1],
        k[0] * u[2] + k[1] * ks[2],
    ]);
    finish_pixel(kd, ks, sigma, w2, e_out, e_all, n, fl, p)
}

/// f32 unit vector (the same operations as `normalized8`), None if the norm is 0 or not finite.
#[inline(always)]
fn unit3(a: [f32; 3]) -> Option<[f32; 3]> {
    let a2 = a[0] * a[0] + a[1] * a[1] + a[2] * a[2];
    let inv = 1.0 / a2.sqrt();
    (a2 > 0.0 && a2 < f32::INFINITY).then_some([a[0] * inv, a[1] * inv, a[2] * inv])
}

/// A pixel whose valid samples all lie along K_S: K_D is parallel to K_S,
/// so it is flagged and left unseparated.
fn finish_parallel(
    ks: [f32; 3],
    e_all: f32,
    n: u32,
    fl: u8,
    p: &SeparationParams,
) -> PixelEstimate {
    let sum = ks[0] + ks[1] + ks[2];
    PixelEstimate {
        mode: PixelMode::Unseparated,
        kd_unit_sum: [ks[0] / sum, ks[1] / sum, ks[2] / sum],
        confidence: 0.0,
        angle: 0.0,
        residual: if e_all > 0.0 { 0.0 } else { f32::NAN },
        flags: fl
            | flags::UNSEPARATED
            | if (n as usize) < p.min_valid {
                flags::FEW_SAMPLES
            } else {
                0
            },
        valid: n,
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

    // Chunk planes of ~8K samples (R, G, B: ~100 KB of scratch) stay in L2
    // from the gather to the split, with room to spare beside the other
    // worker's traffic; each frame's run (~4 KB at 24 frames) is read with
    // software prefetches ahead. 8K samples measured ~10 % less CPU per sample
    // than 32K, and 64K ~8 % more (bench scene, 24 frames, load 5-7).
    let chunk = ((8192 / frames) / LANES * LANES).clamp(4 * LANES, 4096);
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

    // The tinted per-frame model runs in the frame of the reference colour,
    // where K_S is constant (see `PerFrameModel::Tinted`).
    let tint = (!ks_constant && p.per_frame == PerFrameModel::Tinted)
        .then(|| Tint::new(inp.illuminant, frames));
    let ks = match &tint {
        Some(t) => vec![t.reference; frames],
        None => ks,
    };
    let basis = (ks_constant || tint.is_some()).then(|| {
        let (e1, e2) = complement_basis(ks[0]);
        KsBasis { s: ks[0], e1, e2 }
    });
    let ctx = ChunkContext {
        inp,
        p,
        ks: &ks,
        basis: basis.as_ref(),
        tint: tint.as_ref(),
    };
    chunks.into_par_iter().try_for_each_init(
        || Scratch::new(chunk, frames),
        |scr, mut ch| process_chunk(&ctx, scr, &mut ch),
    )
}

/// What every chunk of one separation shares.
struct ChunkContext<'a> {
    inp: &'a SeparationInputs<'a>,
    p: &'a SeparationParams,
    /// Unit K_S per frame (in the reference frame for `tint`: all `basis.s`).
    ks: &'a [[f32; 3]],
    /// The constant K_S and its complement (constant K_S or `tint`).
    basis: Option<&'a KsBasis>,
    /// The per-frame colour of the tinted model.
    tint: Option<&'a Tint>,
}

/// Portable 8-lane vectors for the per-pixel estimate: every operation is
/// an 8-iteration loop on a fixed array, which LLVM's SLP vectoriser turns
/// into one AVX2 instruction (two SSE2 ones in the baseline build), so the
/// code needs neither `std::arch` intrinsics in the math nor `-C target-cpu`.
mod lanes8 {
    use std::ops::{Add, AddAssign, BitAnd, BitOr, Div, Mul, Neg, Not, Sub};

    pub const N: usize = 8;

    #[derive(Clone, Copy, Debug)]
    #[repr(align(32))]
    pub struct F8(pub [f32; N]);

    /// Lane mask: all bits set (true) or zero (false).
    #[derive(Clone, Copy, Debug)]
    #[repr(align(32))]
    pub struct M8(pub [u32; N]);

    /// Lane counters.
    #[derive(Clone, Copy, Debug)]
    #[repr(align(32))]
    pub struct U8(pub [u32; N]);

    macro_rules! map {
        ($t:ident, |$l:ident| $e:expr) => {{
            let mut out = [Default::default(); N];
            for $l in 0..N {
                out[$l] = $e;
            }
            $t(out)
        }};
    }

    #[inline(always)]
    fn mask(b: bool) -> u32 {
        (b as u32).wrapping_neg()
    }

    impl F8 {
        #[inline(always)]
        pub fn splat(v: f32) -> Self {
            F8([v; N])
        }
        #[inline(always)]
        pub fn load(s: &[f32], at: usize) -> Self {
            F8(s[at..at + N].try_into().expect("8 lanes"))
        }
        #[inline(always)]
        pub fn store(self, s: &mut [f32], at: usize) {
            s[at..at + N].copy_from_slice(&self.0);
        }
        #[inline(always)]
        pub fn sqrt(self) -> Self {
            map!(F8, |l| self.0[l].sqrt())
        }
        #[inline(always)]
        pub fn abs(self) -> Self {
            map!(F8, |l| self.0[l].abs())
        }
        /// max without NaN care (maxps semantics: the second operand on NaN).
        #[inline(always)]
        pub fn max(self, o: Self) -> Self {
            map!(F8, |l| if self.0[l] > o.0[l] {
                self.0[l]
            } else {
                o.0[l]
            })
        }
        #[inline(always)]
        pub fn min(self, o: Self) -> Self {
            map!(F8, |l| if self.0[l] < o.0[l] {
                self.0[l]
            } else {
                o.0[l]
            })
        }
        #[inline(always)]
        pub fn lt(self, o: Self) -> M8 {
            map!(M8, |l| mask(self.0[l] < o.0[l]))
        }
        #[inline(always)]
        pub fn le(self, o: Self) -> M8 {
            map!(M8, |l| mask(self.0[l] <= o.0[l]))
        }
        #[inline(always)]
        pub fn gt(self, o: Self) -> M8 {
            map!(M8, |l| mask(self.0[l] > o.0[l]))
        }
        #[inline(always)]
        pub fn ge(self, o: Self) -> M8 {
            map!(M8, |l| mask(self.0[l] >= o.0[l]))
        }
        /// Equal (false where either is NaN).
        #[inline(always)]
        pub fn eq(self, o: Self) -> M8 {
            map!(M8, |l| mask(self.0[l] == o.0[l]))
        }
        /// Lanes of `self` where `m`, else 0 (a bitwise and: no blend).
        #[inline(always)]
        pub fn keep(self, m: M8) -> Self {
            map!(F8, |l| f32::from_bits(self.0[l].to_bits() & m.0[l]))
        }
        #[inline(always)]
        pub fn is_finite(self) -> M8 {
            map!(M8, |l| mask(self.0[l].abs() < f32::INFINITY))
        }
        /// Split 8 interleaved triples (r g b r g b ...) into three vectors.
        #[inline(always)]
        pub fn deinterleave3(v: &[f32; 3 * N]) -> [F8; 3] {
            [
                map!(F8, |l| v[3 * l]),
                map!(F8, |l| v[3 * l + 1]),
                map!(F8, |l| v[3 * l + 2]),
            ]
        }
        /// `deinterleave3` with AVX2 blends and one permute per channel.
        ///
        /// # Safety
        /// The CPU must support AVX2 (call only from AVX2-enabled code).
        #[cfg(target_arch = "x86_64")]
        #[inline(always)]
        pub unsafe fn deinterleave3_avx2(v: &[f32; 3 * N]) -> [F8; 3] {
            use std::arch::x86_64::*;
            // Lane k of channel c is element 3k + c. Blending the three
            // loads puts every wanted element of a channel in a distinct
            // lane; one permute orders them.
            let a = _mm256_loadu_ps(v.as_ptr());
            let b = _mm256_loadu_ps(v.as_ptr().add(8));
            let c = _mm256_loadu_ps(v.as_ptr().add(16));
            let x = _mm256_blend_ps::<0x24>(_mm256_blend_ps::<0x92>(a, b), c);
            let y = _mm256_blend_ps::<0x49>(_mm256_blend_ps::<0x24>(a, b), c);
            let z = _mm256_blend_ps::<0x92>(_mm256_blend_ps::<0x49>(a, b), c);
            let x = _mm256_permutevar8x32_ps(x, _mm256_setr_epi32(0, 3, 6, 1, 4, 7, 2, 5));
            let y = _mm256_permutevar8x32_ps(y, _mm256_setr_epi32(1, 4, 7, 2, 5, 0, 3, 6));
            let z = _mm256_permutevar8x32_ps(z, _mm256_setr_epi32(2, 5, 0, 3, 6, 1, 4, 7));
            let mut out = [F8([0.0; N]); 3];
            _mm256_storeu_ps(out[0].0.as_mut_ptr(), x);
            _mm256_storeu_ps(out[1].0.as_mut_ptr(), y);
            _mm256_storeu_ps(out[2].0.as_mut_ptr(), z);
            out
        }

        /// `interleave3` with AVX2 (the inverse of `deinterleave3_avx2`).
        ///
        /// # Safety
        /// The CPU must support AVX2 (call only from AVX2-enabled code).
        #[cfg(target_arch = "x86_64")]
        #[inline(always)]
        pub unsafe fn interleave3_avx2(v: [F8; 3]) -> [f32; 3 * N] {
            use std::arch::x86_64::*;
            let x = _mm256_loadu_ps(v[0].0.as_ptr());
            let y = _mm256_loadu_ps(v[1].0.as_ptr());
            let z = _mm256_loadu_ps(v[2].0.as_ptr());
            let x = _mm256_permutevar8x32_ps(x, _mm256_setr_epi32(0, 3, 6, 1, 4, 7, 2, 5));
            let y = _mm256_permutevar8x32_ps(y, _mm256_setr_epi32(5, 0, 3, 6, 1, 4, 7, 2));
            let z = _mm256_permutevar8x32_ps(z, _mm256_setr_epi32(2, 5, 0, 3, 6, 1, 4, 7));
            let a = _mm256_blend_ps::<0x24>(_mm256_blend_ps::<0x92>(x, y), z);
            let b = _mm256_blend_ps::<0x49>(_mm256_blend_ps::<0x24>(x, y), z);
            let c = _mm256_blend_ps::<0x92>(_mm256_blend_ps::<0x49>(x, y), z);
            let mut out = [0f32; 3 * N];
            _mm256_storeu_ps(out.as_mut_ptr(), a);
            _mm256_storeu_ps(out.as_mut_ptr().add(8), b);
            _mm256_storeu_ps(out.as_mut_ptr().add(16), c);
            out
        }

        /// Each lane repeated three times: g0 g0 g0 g1 g1 g1 ... (24 floats).
        #[inline(always)]
        pub fn broadcast3(self) -> [F8; 3] {
            [
                map!(F8, |l| self.0[l / 3]),
                map!(F8, |l| self.0[(l + N) / 3]),
                map!(F8, |l| self.0[(l + 2 * N) / 3]),
            ]
        }

        /// `broadcast3` with one AVX2 permute per output vector.
        ///
        /// # Safety
        /// The CPU must support AVX2 (call only from AVX2-enabled code).
        #[cfg(target_arch = "x86_64")]
        #[inline(always)]
        pub unsafe fn broadcast3_avx2(self) -> [F8; 3] {
            use std::arch::x86_64::*;
            let g = _mm256_loadu_ps(self.0.as_ptr());
            let x = _mm256_permutevar8x32_ps(g, _mm256_setr_epi32(0, 0, 0, 1, 1, 1, 2, 2));
            let y = _mm256_permutevar8x32_ps(g, _mm256_setr_epi32(2, 3, 3, 3, 4, 4, 4, 5));
            let z = _mm256_permutevar8x32_ps(g, _mm256_setr_epi32(5, 5, 6, 6, 6, 7, 7, 7));
            let mut out = [F8([0.0; N]); 3];
            _mm256_storeu_ps(out[0].0.as_mut_ptr(), x);
            _mm256_storeu_ps(out[1].0.as_mut_ptr(), y);
            _mm256_storeu_ps(out[2].0.as_mut_ptr(), z);
            out
        }

        /// Interleave three vectors into 8 triples.
        #[inline(always)]
        pub fn interleave3(v: [F8; 3]) -> [f32; 3 * N] {
            let mut out = [0f32; 3 * N];
            for l in 0..N {
                for c in 0..3 {
                    out[3 * l + c] = v[c].0[l];
                }
            }
            out
        }
    }

    impl M8 {
        #[inline(always)]
        pub fn load(s: &[u32], at: usize) -> Self {
            M8(s[at..at + N].try_into().expect("8 lanes"))
        }
        #[inline(always)]
        pub fn store(self, s: &mut [u32], at: usize) {
            s[at..at + N].copy_from_slice(&self.0);
        }
        #[inline(always)]
        pub fn all(self) -> bool {
            self.0.iter().fold(u32::MAX, |a, &m| a & m) != 0
        }
        #[inline(always)]
        pub fn from_bools(b: &[bool], at: usize) -> Self {
            let b: &[bool; N] = b[at..at + N].try_into().expect("8 lanes");
            map!(M8, |l| mask(b[l]))
        }
        #[inline(always)]
        pub fn splat(b: bool) -> Self {
            M8([mask(b); N])
        }
        #[inline(always)]
        pub fn select(self, a: F8, b: F8) -> F8 {
            map!(F8, |l| f32::from_bits(
                (a.0[l].to_bits() & self.0[l]) | (b.0[l].to_bits() & !self.0[l])
            ))
        }
        #[inline(always)]
        pub fn any(self) -> bool {
            self.0.iter().fold(0, |a, &m| a | m) != 0
        }
        #[inline(always)]
        pub fn lane(self, l: usize) -> bool {
            self.0[l] != 0
        }
        /// 1 in true lanes (for counting).
        #[inline(always)]
        pub fn ones(self) -> U8 {
            map!(U8, |l| self.0[l] & 1)
        }
        /// `v` in true lanes, 0 elsewhere.
        #[inline(always)]
        pub fn pick(self, v: u32) -> U8 {
            map!(U8, |l| self.0[l] & v)
        }
    }

    macro_rules! binop {
        ($t:ident, $tr:ident, $f:ident, $op:tt) => {
            impl $tr for $t {
                type Output = $t;
                #[inline(always)]
                fn $f(self, o: $t) -> $t {
                    map!($t, |l| self.0[l] $op o.0[l])
                }
            }
        };
    }
    binop!(F8, Add, add, +);
    binop!(F8, Sub, sub, -);
    binop!(F8, Mul, mul, *);
    binop!(F8, Div, div, /);
    binop!(M8, BitAnd, bitand, &);
    binop!(M8, BitOr, bitor, |);

    impl Mul<F8> for f32 {
        type Output = F8;
        #[inline(always)]
        fn mul(self, o: F8) -> F8 {
            F8::splat(self) * o
        }
    }
    impl Neg for F8 {
        type Output = F8;
        #[inline(always)]
        fn neg(self) -> F8 {
            map!(F8, |l| -self.0[l])
        }
    }
    impl Not for M8 {
        type Output = M8;
        #[inline(always)]
        fn not(self) -> M8 {
            map!(M8, |l| !self.0[l])
        }
    }
    impl AddAssign for F8 {
        #[inline(always)]
        fn add_assign(&mut self, o: F8) {
            *self = *self + o;
        }
    }
    impl AddAssign for U8 {
        #[inline(always)]
        fn add_assign(&mut self, o: U8) {
            *self = map!(U8, |l| self.0[l].wrapping_add(o.0[l]));
        }
    }
}

use lanes8::{F8, M8, U8};

// ---------------------------------------------------------------- chunk kernel

/// `LANES` consecutive values of `s` from `start`, as a fixed-size array
/// (one bounds check, then the lane loops compile to vector code).
#[inline(always)]
fn lanes<T>(s: &[T], start: usize) -> &[T; LANES] {
    s[start..start + LANES].try_into().expect("LANES values")
}

/// arccos on [-1, 1] without a library call, so that it vectorises:
/// Abramowitz & Stegun 4.4.46, acos(x) = sqrt(1 - x) P7(x) for x >= 0,
/// |error| <= 2e-8 rad (plus float32 rounding).
#[inline(always)]
fn acos_poly(x: f32) -> f32 {
    let a = x.abs();
    let p = std::f32::consts::FRAC_PI_2
        + a * (-0.214_598_8
            + a * (0.088_978_99
                + a * (-0.050_174_3
                    + a * (0.030_891_88
                        + a * (-0.017_088_126 + a * (0.006_670_09 + a * -0.001_262_491))))));
    let r = (1.0 - a).max(0.0).sqrt() * p;
    if x < 0.0 {
        std::f32::consts::PI - r
    } else {
        r
    }
}

/// Per-lane results of the vectorised K_D estimate (constant K_S).
struct GroupEstimate {
    /// Lanes the vector path could not decide (no projected axis, an empty
    /// window): they are estimated again by the scalar reference.
    fallback: [bool; LANES],
    /// The maps of `PixelEstimate`, one lane per pixel.
    kd_unit_sum: [F8; 3],
    confidence: F8,
    angle: F8,
    residual: F8,
    flags: [u8; LANES],
    valid: [u32; LANES],
    /// The split's unit K_D (0 where not split, NaN where masked).
    split_kd: [F8; 3],
    /// Not split: diffuse = observation, specular = 0.
    pass: M8,
}

impl GroupEstimate {
    /// Every lane left to the scalar path.
    fn undecided() -> Self {
        let zero = F8::splat(0.0);
        GroupEstimate {
            fallback: [true; LANES],
            kd_unit_sum: [zero; 3],
            confidence: zero,
            angle: zero,
            residual: zero,
            flags: [0; LANES],
            valid: [0; LANES],
            split_kd: [zero; 3],
            pass: M8([0; LANES]),
        }
    }

    /// Every lane outside the pixel mask (as `estimate_lane` gives it).
    fn masked() -> Self {
        let nan = F8::splat(f32::NAN);
        GroupEstimate {
            fallback: [false; LANES],
            kd_unit_sum: [nan; 3],
            confidence: nan,
            angle: nan,
            residual: nan,
            flags: [flags::MASKED; LANES],
            valid: [0; LANES],
            split_kd: [nan; 3],
            pass: M8([0; LANES]),
        }
    }

    /// Lane `l` from a scalar estimate.
    fn set_lane(&mut self, l: usize, e: &PixelEstimate) {
        for c in 0..3 {
            self.kd_unit_sum[c].0[l] = e.kd_unit_sum[c];
        }
        self.confidence.0[l] = e.confidence;
        self.angle.0[l] = e.angle;
        self.residual.0[l] = e.residual;
        self.flags[l] = e.flags;
        self.valid[l] = e.valid;
        // Masked pixels get NaN (every output NaN), pixels left unseparated
        // pass through (diffuse = observation).
        let (kd, pass) = match e.mode {
            PixelMode::Split(kd) => (kd, false),
            PixelMode::Unseparated => ([0.0; 3], true),
            PixelMode::Masked => ([f32::NAN; 3], false),
        };
        for (plane, v) in self.split_kd.iter_mut().zip(kd) {
            plane.0[l] = v;
        }
        self.pass.0[l] = (pass as u32).wrapping_neg();
    }
}

/// `acos_poly` on 8 lanes (the same operations).
#[inline(always)]
fn acos_poly8(x: F8) -> F8 {
    let a = x.abs();
    let c = F8::splat;
    let p = c(std::f32::consts::FRAC_PI_2)
        + a * (c(-0.214_598_8)
            + a * (c(0.088_978_99)
                + a * (c(-0.050_174_3)
                    + a * (c(0.030_891_88)
                        + a * (c(-0.017_088_126)
                            + a * (c(0.006_670_09) + a * c(-0.001_262_491)))))));
    let zero = F8::splat(0.0);
    let r = (F8::splat(1.0) - a).max(zero).sqrt() * p;
    x.lt(zero).select(c(std::f32::consts::PI) - r, r)
}

/// f32::clamp on 8 lanes (NaN stays NaN).
#[inline(always)]
fn clamp8(x: F8, lo: f32, hi: f32) -> F8 {
    let (lo, hi) = (F8::splat(lo), F8::splat(hi));
    let x = x.lt(lo).select(lo, x);
    x.gt(hi).select(hi, x)
}

#[inline(always)]
fn dot8(a: [F8; 3], b: [F8; 3]) -> F8 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Unit vectors per lane and where the norm is positive and finite.
#[inline(always)]
fn normalized8(a: [F8; 3]) -> ([F8; 3], M8) {
    let a2 = dot8(a, a);
    let inv = F8::splat(1.0) / a2.sqrt();
    let ok = a2.gt(F8::splat(0.0)) & a2.lt(F8::splat(f32::INFINITY));
    ([a[0] * inv, a[1] * inv, a[2] * inv], ok)
}

/// The projected K_D estimate of `estimate_pixel_constant` for the `LANES`
/// pixels of the chunk from `l0`, in lock-step, with the same f32 operations
/// in the same order. Invalid samples are zeroed in the group's arrays and
/// get an empty window, so every sample loop is branch-free. Lanes marked
/// `fallback` (no projected axis, an empty window) are left to the scalar
/// reference.
#[inline(always)]
#[allow(clippy::needless_range_loop)]
fn estimate_group(
    scr: &mut Scratch,
    l0: usize,
    frames: usize,
    basis: &KsBasis,
    p: &SeparationParams,
) -> GroupEstimate {
    const L: usize = LANES;
    let w = scr.width;
    // The group's arrays, one vector per frame (exact lengths: no bounds checks in the loops).
    let (red, green, blue) = (&scr.red[..], &scr.green[..], &scr.blue[..]);
    let wa = &mut scr.work_a[..frames];
    let wb = &mut scr.work_b[..frames];
    let wd = &mut scr.work_d[..frames];
    let wn = &mut scr.work_norm[..frames];
    let wk = &mut scr.work_key[..frames];
    let wlo = &mut scr.work_lo[..frames];
    let whi = &mut scr.work_hi[..frames];
    let zero = F8::splat(0.0);
    let one = F8::splat(1.0);
    let ks = basis.s;
    let sv = [F8::splat(ks[0]), F8::splat(ks[1]), F8::splat(ks[2])];
    let e1 = [
        F8::splat(basis.e1[0]),
        F8::splat(basis.e1[1]),
        F8::splat(basis.e1[2]),
    ];
    let e2 = [
        F8::splat(basis.e2[0]),
        F8::splat(basis.e2[1]),
        F8::splat(basis.e2[2]),
    ];
    let floor = F8::splat(p.noise_floor);
    let mut sat_any = M8::splat(false);
    let mut unsat_any = M8::splat(false);
    let (mut xx, mut xy, mut yy, mut sx, mut sy) = (zero, zero, zero, zero, zero);
    let mut n0 = U8([0; L]);
    // Pass 1: validity, coordinates orthogonal to (x, y) and along (z) K_S,
    // the projected scatter.
    for f in 0..frames {
        let at = f * w + l0;
        let m = [F8::load(red, at), F8::load(green, at), F8::load(blue, at)];
        let known = m[0].eq(m[0]); // NaN = saturated
        sat_any = sat_any | !known;
        unsat_any = unsat_any | known;
        let m2 = dot8(m, m);
        let v0 = (m[0] + m[1] + m[2]).gt(floor) & m2.gt(zero);
        let x = dot8(m, e1).keep(v0);
        let y = dot8(m, e2).keep(v0);
        xx += x * x;
        xy += x * y;
        yy += y * y;
        sx += x;
        sy += y;
        n0 += v0.ones();
        wa[f] = x;
        wd[f] = y;
        wb[f] = dot8(m, sv).keep(v0);
        wn[f] = m2.keep(v0);
    }
    let mut fallback = [false; L];
    let mut v = [[0f32; L]; 2];
    let mut sigma_pre = [0f32; L];
    for l in 0..L {
        if n0.0[l] == 0 {
            continue;
        }
        match projected_axis(xx.0[l], xy.0[l], yy.0[l], sx.0[l], sy.0[l]) {
            Some((axis, l_min)) => {
                v[0][l] = axis[0];
                v[1][l] = axis[1];
                sigma_pre[l] = (l_min / (n0.0[l].max(3) - 2) as f32).sqrt();
            }
            None => fallback[l] = true,
        }
    }
    // Pass 2: the angular-noise cut, in-plane (a) and out-of-plane (d)
    // coordinates, noise energy, seed keys.
    let (v0, v1) = (F8(v[0]), F8(v[1]));
    let sp = F8(sigma_pre);
    let sp2 = sp * sp;
    let two_sp = F8::splat(2.0) * sp;
    let noise2 = F8::splat(MAX_ANGULAR_NOISE * MAX_ANGULAR_NOISE);
    let neg_inf = F8::splat(f32::NEG_INFINITY);
    let (mut e_out, mut e_all) = (zero, zero);
    let mut n = U8([0; L]);
    for f in 0..frames {
        let x = wa[f];
        let y = wd[f];
        let z = wb[f];
        let m2 = wn[f];
        let valid = m2.gt(zero) & sp2.le(noise2 * m2);
        let a = x * v0 + y * v1;
        let d = y * v0 - x * v1;
        e_out += (d * d).keep(valid);
        e_all += m2.keep(valid);
        n += valid.ones();
        let norm = m2.sqrt();
        let inv = one / norm;
        let cos_b = z * inv;
        let sin_b = (one - cos_b * cos_b).max(zero).sqrt();
        let key = -(cos_b + two_sp * inv * sin_b);
        wk[f] = valid.select(key, neg_inf);
        wa[f] = a.keep(valid);
        wd[f] = d.keep(valid);
        wb[f] = z.keep(valid);
        wn[f] = norm.keep(valid);
    }
    let mut dof = [0f32; L];
    let mut seed_n = [0u32; L];
    for l in 0..L {
        dof[l] = (n.0[l].max(3) - 2) as f32;
        seed_n[l] = seed_count(p.seed_fraction, n.0[l]);
    }
    let sigma = (e_out / F8(dof)).sqrt();
    // Seed (EQ34): the seed_n largest keys, found as the seed_n-th largest
    // key by repeated maxima below the previous one (ties are all taken).
    let rounds = seed_n.iter().copied().max().unwrap_or(0);
    let mut threshold = F8::splat(f32::INFINITY);
    for round in 0..rounds {
        let mut best = neg_inf;
        for f in 0..frames {
            let key = wk[f];
            best = best.max(key.lt(threshold).select(key, neg_inf));
        }
        let mut update = M8([0; L]);
        for l in 0..L {
            update.0[l] = ((round < seed_n[l]) as u32).wrapping_neg();
        }
        threshold = update.select(best, threshold);
    }
    // Pass 3: the seed's sums and each sample's fixed window.
    let lo = F8::splat(-p.window_sigmas);
    let hi = F8::splat((1.5 * p.window_sigmas).max(3.0));
    let floor4 = F8::splat(1e-4);
    let inf = F8::splat(f32::INFINITY);
    let (mut sa, mut sb) = (zero, zero);
    for f in 0..frames {
        let a = wa[f];
        let b = wb[f];
        let d = wd[f];
        let norm = wn[f];
        let sel = wk[f].ge(threshold);
        sa += a.keep(sel);
        sb += b.keep(sel);
        let sig = sigma.max(floor4 * norm);
        let hs = hi * sig;
        let inside_plane = d.abs().le(hs) & norm.gt(zero);
        wlo[f] = inside_plane.select(lo * sig, inf);
        whi[f] = hs;
    }
    let mut some = M8([0; L]);
    for l in 0..L {
        some.0[l] = ((n.0[l] > 0 && !fallback[l]) as u32).wrapping_neg();
    }
    let (mut k, ok_seed) = unit2_8(sa, sb);
    let mut lost = some & !ok_seed;
    let mut active = some & ok_seed;
    // Trimmed mean-shift (see estimate_pixel_constant).
    for _ in 0..40 {
        if !active.any() {
            break;
        }
        let (mut a_sum, mut b_sum) = (zero, zero);
        for f in 0..frames {
            let a = wa[f];
            let b = wb[f];
            let d_in = a * k[1] - b * k[0];
            let inside = d_in.ge(wlo[f]) & d_in.le(whi[f]);
            a_sum += a.keep(inside);
            b_sum += b.keep(inside);
        }
        let (next, ok) = unit2_8(a_sum, b_sum);
        lost = lost | (active & !ok);
        let update = active & ok;
        let same = next[0].eq(k[0]) & next[1].eq(k[1]);
        k[0] = update.select(next[0], k[0]);
        k[1] = update.select(next[1], k[1]);
        active = update & !same;
    }
    // The final window, in 3-D.
    let (mut a_sum, mut b_sum, mut d_sum, mut w2) = (zero, zero, zero, zero);
    for f in 0..frames {
        let a = wa[f];
        let b = wb[f];
        let d_in = a * k[1] - b * k[0];
        let inside = d_in.ge(wlo[f]) & d_in.le(whi[f]);
        let norm = wn[f];
        a_sum += a.keep(inside);
        b_sum += b.keep(inside);
        d_sum += wd[f].keep(inside);
        w2 += (norm * norm).keep(inside);
    }
    let u = [
        v0 * e1[0] + v1 * e2[0],
        v0 * e1[1] + v1 * e2[1],
        v0 * e1[2] + v1 * e2[2],
    ];
    let nrm = [
        v0 * e2[0] - v1 * e1[0],
        v0 * e2[1] - v1 * e1[1],
        v0 * e2[2] - v1 * e1[2],
    ];
    let kd3 = [
        a_sum * u[0] + b_sum * sv[0] + d_sum * nrm[0],
        a_sum * u[1] + b_sum * sv[1] + d_sum * nrm[1],
        a_sum * u[2] + b_sum * sv[2] + d_sum * nrm[2],
    ];
    let (kd, ok_kd) = normalized8(kd3);
    lost = lost | (some & !ok_kd);

    // The quality maps and mode of each lane: `finish_pixel` on 8 lanes
    // (the same f32 operations), the lanes without a valid sample apart.
    let nan = F8::splat(f32::NAN);
    let cos = clamp8(dot8(kd, sv), -1.0, 1.0);
    let angle = acos_poly8(cos);
    let residual = e_all.gt(zero).select(e_out / e_all, nan);
    let high_residual = residual.gt(F8::splat(p.max_residual));
    let sum = kd[0] + kd[1] + kd[2];
    let good = sum.gt(zero);
    let split = good & !angle.lt(F8::splat(p.min_angle_rad));
    let sigma_kd = w2.gt(zero).select(sigma / w2.sqrt(), inf);
    let split_error = sigma_kd / (one - cos * cos).max(zero).sqrt().max(F8::splat(1e-6));
    let rel = split_error / F8::splat(0.01);
    let c_err = one / (one + rel * rel);
    let c_angle = if p.min_angle_rad > 0.0 {
        let min_angle = F8::splat(p.min_angle_rad);
        clamp8((angle - min_angle) / min_angle, 0.0, 1.0)
    } else {
        one
    };
    let max_residual = F8::splat(p.max_residual);
    let c_res = max_residual / (max_residual + residual.max(zero));
    let mut c_n = [0f32; L];
    for l in 0..L {
        let nl = n.0[l] as usize;
        c_n[l] = if nl < p.min_valid {
            0.0
        } else {
            ((nl - p.min_valid + 1) as f32 / p.min_valid as f32).min(1.0)
        };
    }
    let confidence = clamp8(c_err * c_angle * c_res * F8(c_n), 0.0, 1.0);
    let none = n.0.map(|v| (v == 0) as u32 * u32::MAX);
    let none = M8(none);
    let mut out = GroupEstimate {
        fallback,
        kd_unit_sum: [0, 1, 2].map(|c| (good & !none).select(kd[c] / sum, nan)),
        confidence: (split & !none).select(confidence, zero),
        angle: (good & !none).select(angle, nan),
        residual: (good & !none).select(residual, nan),
        flags: [0; L],
        valid: n.0,
        split_kd: [0, 1, 2].map(|c| kd[c].keep(split & !none)),
        pass: !(split & !none),
    };
    for l in 0..L {
        if lost.lane(l) {
            out.fallback[l] = true;
        }
        let mut fl = if sat_any.lane(l) { flags::SATURATED } else { 0 };
        if none.lane(l) {
            fl |= flags::FEW_SAMPLES | flags::UNSEPARATED;
            if unsat_any.lane(l) {
                fl |= flags::DARK;
            }
        } else {
            if (n.0[l] as usize) < p.min_valid {
                fl |= flags::FEW_SAMPLES;
            }
            if high_residual.lane(l) {
                fl |= flags::HIGH_RESIDUAL;
            }
            if !split.lane(l) {
                fl |= flags::UNSEPARATED;
            }
        }
        out.flags[l] = fl;
    }
    out
}

/// Unit 2-D vectors per lane (as `unit2` of the scalar path) and where the norm is positive and finite.
#[inline(always)]
fn unit2_8(a: F8, b: F8) -> ([F8; 2], M8) {
    let nn = (a * a + b * b).sqrt();
    let inv = F8::splat(1.0) / nn;
    let ok = nn.gt(F8::splat(0.0)) & nn.lt(F8::splat(f32::INFINITY));
    ([a * inv, b * inv], ok)
}

/// The scalar estimate of pixel j of the chunk (masked, per-frame K_S, or a
/// lane the vector path could not decide).
fn estimate_lane(
    scr: &mut Scratch,
    j: usize,
    masked: bool,
    frames: usize,
    ks: &[[f32; 3]],
    basis: Option<&KsBasis>,
    p: &SeparationParams,
) -> PixelEstimate {
    if masked {
        return PixelEstimate {
            mode: PixelMode::Masked,
            kd_unit_sum: [f32::NAN; 3],
            confidence: f32::NAN,
            angle: f32::NAN,
            residual: f32::NAN,
            flags: flags::MASKED,
            valid: 0,
        };
    }
    let w = scr.width;
    for f in 0..frames {
        scr.pixel_samples[3 * f] = scr.red[f * w + j];
        scr.pixel_samples[3 * f + 1] = scr.green[f * w + j];
        scr.pixel_samples[3 * f + 2] = scr.blue[f * w + j];
        scr.pixel_saturated[f] = scr.red[f * w + j].is_nan();
    }
    if let Some(b) = basis {
        return estimate_pixel_constant(&scr.pixel_samples, b.s, p, &mut scr.projected);
    }
    estimate_pixel(
        &scr.pixel_samples,
        &scr.pixel_saturated,
        ks,
        false,
        p,
        &mut scr.valid,
        &mut scr.order,
        &mut scr.beta,
        &mut scr.inv_norms,
    )
}

/// Gather, estimate and split one chunk; AVX-512 or AVX2 code where the CPU
/// has it (the same source, compiled three times: `-C target-cpu` is not
/// needed and the library runs on any x86-64).
fn process_chunk(ctx: &ChunkContext, scr: &mut Scratch, ch: &mut Chunk) -> KernelResult<()> {
    #[cfg(target_arch = "x86_64")]
    {
        // Tests cap the instruction set to compare the builds (0: the best).
        #[cfg(test)]
        let cap = tests::ISA_CAP.load(std::sync::atomic::Ordering::Relaxed);
        #[cfg(not(test))]
        let cap = 0u8;
        if cap == 0 && has_avx512() {
            // SAFETY: the CPU supports AVX-512 F/VL/BW/DQ (checked just above).
            return unsafe { process_chunk_avx512(ctx, scr, ch) };
        }
        if cap <= 1 && std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { process_chunk_avx2(ctx, scr, ch) };
        }
    }
    process_chunk_impl::<false>(ctx, scr, ch)
}

/// AVX-512 F, VL, BW and DQ: the chunk kernel's third build.
#[cfg(target_arch = "x86_64")]
fn has_avx512() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512vl")
        && std::arch::is_x86_feature_detected!("avx512bw")
        && std::arch::is_x86_feature_detected!("avx512dq")
}

/// The AVX2 source with AVX-512 enabled: the 8-lane vectors stay 256 bits
/// wide, but compares go to mask registers (blends and masked moves instead
/// of and/or chains) and 32 vector registers spill less (about 9 % less
/// CPU per sample than the AVX2 build on the benchmark; identical bits, as
/// neither build fuses multiply-adds).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,avx512f,avx512vl,avx512bw,avx512dq")]
unsafe fn process_chunk_avx512(
    ctx: &ChunkContext,
    scr: &mut Scratch,
    ch: &mut Chunk,
) -> KernelResult<()> {
    process_chunk_impl::<true>(ctx, scr, ch)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn process_chunk_avx2(
    ctx: &ChunkContext,
    scr: &mut Scratch,
    ch: &mut Chunk,
) -> KernelResult<()> {
    process_chunk_impl::<true>(ctx, scr, ch)
}

/// Three vectors (r, g, b of 8 pixels) interleaved into 24 floats (r g b r g b ...).
#[inline(always)]
fn interleave<const AVX2: bool>(v: [F8; 3]) -> [F8; 3] {
    let a = if AVX2 {
        // SAFETY: AVX2 is true only in the AVX2 and AVX-512 builds (CPU checked).
        unsafe { F8::interleave3_avx2(v) }
    } else {
        F8::interleave3(v)
    };
    [
        F8::load(&a, 0),
        F8::load(&a, LANES),
        F8::load(&a, 2 * LANES),
    ]
}

/// Each lane of `g` repeated three times (g0 g0 g0 g1 g1 g1 ...), 24 floats.
#[inline(always)]
fn broadcast3<const AVX2: bool>(g: F8) -> [F8; 3] {
    if AVX2 {
        // SAFETY: AVX2 is true only in the AVX2 and AVX-512 builds (CPU checked).
        unsafe { F8::broadcast3_avx2(g) }
    } else {
        F8::broadcast3(g)
    }
}

/// Write one block of 8 pixels' interleaved colours (or the first
/// dst.len() / 3 of them) into `dst`; fixed-size stores for whole blocks (a
/// variable length would call memcpy).
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn put_block<const AVX2: bool>(dst: &mut [f32], v: [F8; 3]) {
    if dst.len() == 3 * LANES {
        #[cfg(target_arch = "x86_64")]
        if AVX2 && (dst.as_ptr() as usize).is_multiple_of(16) {
            // Streaming stores: the outputs are not read again here, and
            // bypassing the cache saves reading each line before writing it.
            // SAFETY: AVX2 (hence SSE) is available (process_chunk_avx2);
            // dst holds 24 floats from a 16-byte (or 32-byte) aligned address.
            unsafe {
                use std::arch::x86_64::*;
                let d = dst.as_mut_ptr();
                if (d as usize).is_multiple_of(32) {
                    for q in 0..3 {
                        _mm256_stream_ps(d.add(LANES * q), _mm256_loadu_ps(v[q].0.as_ptr()));
                    }
                } else {
                    for q in 0..3 {
                        let h = v[q].0.as_ptr();
                        _mm_stream_ps(d.add(LANES * q), _mm_loadu_ps(h));
                        _mm_stream_ps(d.add(LANES * q + 4), _mm_loadu_ps(h.add(4)));
                    }
                }
            }
            return;
        }
        for q in 0..3 {
            v[q].store(dst, LANES * q);
        }
    } else {
        let mut all = [0f32; 3 * LANES];
        for q in 0..3 {
            v[q].store(&mut all, LANES * q);
        }
        let n = dst.len();
        dst.copy_from_slice(&all[..n]);
    }
}

/// Floats ahead of the gather to prefetch (3 KiB): the hardware prefetchers
/// stop at each 4 KiB page and restart on the next chunk's row.
const PREFETCH_AHEAD: usize = 768;

/// Prefetch the stack `PREFETCH_AHEAD` floats beyond offset `at` of the
/// chunk's row starting at `row_start` (`row_len` floats); past the row's
/// end, the same offset into the next frame's row (`frame_len` floats on).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn prefetch_ahead(data: &[f32], row_start: usize, row_len: usize, frame_len: usize, at: usize) {
    let ahead = at + PREFETCH_AHEAD;
    let target = if ahead < row_len {
        row_start + ahead
    } else {
        row_start + frame_len + (ahead - row_len)
    };
    if target < data.len() {
        // SAFETY: SSE is part of x86-64; the address lies inside `data`
        // (a prefetch never faults in any case).
        unsafe {
            use std::arch::x86_64::*;
            _mm_prefetch::<_MM_HINT_T0>(data.as_ptr().add(target) as *const i8);
        }
    }
}

/// One frame row of a chunk's samples, as the AVX2 gather reads it.
#[cfg(target_arch = "x86_64")]
struct GatherRow<'a> {
    /// The row's interleaved samples (pixels x 3).
    src: &'a [f32],
    /// Per pixel: flagged saturated by the caller.
    saturated: Option<&'a [bool]>,
    /// Samples with any channel at or above this are saturated.
    level: f32,
    /// The tint's 1 / E_f of the frame.
    inv_e: Option<[f32; 3]>,
    /// The whole stack, where the row starts in it and the length of a
    /// frame (floats): the gather prefetches ahead, into the next frame's row.
    stack: &'a [f32],
    row_start: usize,
    frame_len: usize,
}

/// The gather of the first `blocks` blocks of 8 pixels of one frame row
/// into the R, G, B planes (NaN where saturated, times 1 / E_f in the
/// tinted model), with AVX2 intrinsics: the same values as the portable
/// loop, which LLVM compiled into about 110 instructions per block (the
/// deinterleave rebuilt from scalar inserts). Returns the finiteness
/// accumulator: 0 in every lane if every value was finite.
///
/// # Safety
/// The CPU must support AVX2 (call only from AVX2-enabled code).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn gather_row_avx2(row: &GatherRow, blocks: usize, planes: [&mut [f32]; 3]) -> F8 {
    use std::arch::x86_64::*;
    let src = &row.src[..3 * LANES * blocks];
    let [red, green, blue] = planes;
    let (red, green, blue) = (
        &mut red[..LANES * blocks],
        &mut green[..LANES * blocks],
        &mut blue[..LANES * blocks],
    );
    let level = _mm256_set1_ps(row.level);
    let nan = _mm256_set1_ps(f32::NAN);
    let inv_e = row.inv_e.map(|e| {
        [
            _mm256_set1_ps(e[0]),
            _mm256_set1_ps(e[1]),
            _mm256_set1_ps(e[2]),
        ]
    });
    let mut finite = _mm256_setzero_ps();
    // Lane k of channel c is element 3k + c: blends put every wanted element
    // of a channel in a distinct lane, one permute orders them.
    let order = [
        _mm256_setr_epi32(0, 3, 6, 1, 4, 7, 2, 5),
        _mm256_setr_epi32(1, 4, 7, 2, 5, 0, 3, 6),
        _mm256_setr_epi32(2, 5, 0, 3, 6, 1, 4, 7),
    ];
    for bi in 0..blocks {
        prefetch_ahead(
            row.stack,
            row.row_start,
            row.src.len(),
            row.frame_len,
            3 * LANES * bi,
        );
        let blk: &[f32; 3 * LANES] = src[3 * LANES * bi..3 * LANES * (bi + 1)]
            .try_into()
            .expect("one block");
        let a = _mm256_loadu_ps(blk.as_ptr());
        let b = _mm256_loadu_ps(blk.as_ptr().add(LANES));
        let c = _mm256_loadu_ps(blk.as_ptr().add(2 * LANES));
        // x - x is 0 for a finite x and NaN otherwise (the sum's order is immaterial).
        finite = _mm256_add_ps(
            finite,
            _mm256_add_ps(
                _mm256_add_ps(_mm256_sub_ps(a, a), _mm256_sub_ps(b, b)),
                _mm256_sub_ps(c, c),
            ),
        );
        let r = _mm256_blend_ps::<0x24>(_mm256_blend_ps::<0x92>(a, b), c);
        let g = _mm256_blend_ps::<0x49>(_mm256_blend_ps::<0x24>(a, b), c);
        let bl = _mm256_blend_ps::<0x92>(_mm256_blend_ps::<0x49>(a, b), c);
        let r = _mm256_permutevar8x32_ps(r, order[0]);
        let g = _mm256_permutevar8x32_ps(g, order[1]);
        let bl = _mm256_permutevar8x32_ps(bl, order[2]);
        // maxps as F8::max (the values are finite here or the chunk fails).
        let mut sat = _mm256_cmp_ps::<_CMP_GE_OQ>(_mm256_max_ps(_mm256_max_ps(r, g), bl), level);
        if let Some(fl) = row.saturated {
            let fl: &[bool; LANES] = fl[LANES * bi..LANES * (bi + 1)]
                .try_into()
                .expect("8 lanes");
            // bool is one byte, 0 or 1.
            let bytes = _mm_loadl_epi64(fl.as_ptr() as *const __m128i);
            let flagged = _mm256_cmpgt_epi32(_mm256_cvtepu8_epi32(bytes), _mm256_setzero_si256());
            sat = _mm256_or_ps(sat, _mm256_castsi256_ps(flagged));
        }
        let [r, g, bl] = match inv_e {
            Some(e) => [
                _mm256_mul_ps(r, e[0]),
                _mm256_mul_ps(g, e[1]),
                _mm256_mul_ps(bl, e[2]),
            ],
            None => [r, g, bl],
        };
        let at = LANES * bi;
        for (plane, v) in [(&mut *red, r), (&mut *green, g), (&mut *blue, bl)] {
            let p: &mut [f32; LANES] = (&mut plane[at..at + LANES]).try_into().expect("8 lanes");
            _mm256_storeu_ps(p.as_mut_ptr(), _mm256_blendv_ps(v, nan, sat));
        }
    }
    let mut acc = F8::splat(0.0);
    _mm256_storeu_ps(acc.0.as_mut_ptr(), finite);
    acc
}

/// One frame row of a chunk, as the AVX2 split reads it.
#[cfg(target_arch = "x86_64")]
struct SplitRow<'a> {
    /// The samples (R, G, B planes; NaN where saturated, in the tinted
    /// model divided by E_f).
    m: [&'a [f32]; 3],
    /// Unit K_D per pixel (R, G, B planes) and interleaved.
    kd: [&'a [f32]; 3],
    kd_il: &'a [f32],
    /// Constant K_S: K_D.K_S and 1 / (1 - (K_D.K_S)^2) per pixel (else
    /// computed from `kv`).
    c_inv: Option<(&'a [f32], &'a [f32])>,
    /// Unit K_S of the frame (in the reference frame of a tint).
    kv: [f32; 3],
    /// K_S in the camera's colours, interleaved over 8 pixels.
    ks_il: [F8; 3],
    /// The tint E_f interleaved over 8 pixels.
    e_il: Option<[F8; 3]>,
}

/// The split of one block of 8 pixels none of which passes through, with
/// AVX2 intrinsics: the same IEEE operations in the same order as the
/// portable lanes (`nnls2_pre`), so the bits are identical; the outputs go
/// out interleaved (g broadcast to its three channels times the interleaved
/// K_D or K_S) with streaming stores. Written out because LLVM's vectoriser
/// turned the portable version into lane reversals and stack spills (about
/// 740 instructions per block instead of about 80).
///
/// # Safety
/// The CPU must support AVX2 (call only from AVX2-enabled code).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn split_block_avx2(
    row: &SplitRow,
    j0: usize,
    out_d: Option<&mut [f32; 3 * LANES]>,
    out_s: Option<&mut [f32; 3 * LANES]>,
) {
    use std::arch::x86_64::*;
    // Macros, not closures: a closure is not inlined into the AVX2 code
    // (its intrinsics would become calls).
    macro_rules! load {
        ($s:expr, $at:expr) => {{
            let v: &[f32; LANES] = $s[$at..$at + LANES].try_into().expect("8 lanes");
            _mm256_loadu_ps(v.as_ptr())
        }};
    }
    macro_rules! dot {
        ($a:expr, $b:expr) => {
            _mm256_add_ps(
                _mm256_add_ps(_mm256_mul_ps($a[0], $b[0]), _mm256_mul_ps($a[1], $b[1])),
                _mm256_mul_ps($a[2], $b[2]),
            )
        };
    }
    let m = [
        load!(row.m[0], j0),
        load!(row.m[1], j0),
        load!(row.m[2], j0),
    ];
    let kd = [
        load!(row.kd[0], j0),
        load!(row.kd[1], j0),
        load!(row.kd[2], j0),
    ];
    let kv = [
        _mm256_set1_ps(row.kv[0]),
        _mm256_set1_ps(row.kv[1]),
        _mm256_set1_ps(row.kv[2]),
    ];
    let one = _mm256_set1_ps(1.0);
    let (c, inv_det) = match row.c_inv {
        Some((c, inv)) => (load!(c, j0), load!(inv, j0)),
        None => {
            let c = dot!(kd, kv);
            (
                c,
                _mm256_div_ps(one, _mm256_sub_ps(one, _mm256_mul_ps(c, c))),
            )
        }
    };
    let b0 = dot!(kd, m);
    let b1 = dot!(kv, m);
    let gd = _mm256_mul_ps(_mm256_sub_ps(b0, _mm256_mul_ps(c, b1)), inv_det);
    let gs = _mm256_mul_ps(_mm256_sub_ps(b1, _mm256_mul_ps(c, b0)), inv_det);
    // NaN (unknown samples, masked pixels) is "feasible": it stays NaN.
    let zero = _mm256_setzero_ps();
    let infeasible = _mm256_or_ps(
        _mm256_cmp_ps::<_CMP_LT_OQ>(gd, zero),
        _mm256_cmp_ps::<_CMP_LT_OQ>(gs, zero),
    );
    // maxps returns the second operand unless the first is greater (F8::max).
    let bd = _mm256_max_ps(b0, zero);
    let bs = _mm256_max_ps(b1, zero);
    let pick_d = _mm256_cmp_ps::<_CMP_GE_OQ>(bd, bs);
    let gd = _mm256_blendv_ps(gd, _mm256_and_ps(bd, pick_d), infeasible);
    let gs = _mm256_blendv_ps(gs, _mm256_andnot_ps(pick_d, bs), infeasible);
    let spread = [
        _mm256_setr_epi32(0, 0, 0, 1, 1, 1, 2, 2),
        _mm256_setr_epi32(2, 3, 3, 3, 4, 4, 4, 5),
        _mm256_setr_epi32(5, 5, 6, 6, 6, 7, 7, 7),
    ];
    if let Some(out) = out_d {
        let mut d = [zero; 3];
        for q in 0..3 {
            let g3 = _mm256_permutevar8x32_ps(gd, spread[q]);
            d[q] = _mm256_mul_ps(g3, load!(row.kd_il, 3 * j0 + LANES * q));
            if let Some(e) = &row.e_il {
                d[q] = _mm256_mul_ps(d[q], _mm256_loadu_ps(e[q].0.as_ptr()));
            }
        }
        stream_block_avx2(out, d);
    }
    if let Some(out) = out_s {
        let mut sp = [zero; 3];
        for q in 0..3 {
            let g3 = _mm256_permutevar8x32_ps(gs, spread[q]);
            sp[q] = _mm256_mul_ps(g3, _mm256_loadu_ps(row.ks_il[q].0.as_ptr()));
        }
        stream_block_avx2(out, sp);
    }
}

/// 24 floats to `dst`: streaming stores where it is 16-byte aligned (the
/// outputs are not read again here, and bypassing the cache saves reading
/// each line before writing it), plain stores otherwise (as `put_block`).
///
/// # Safety
/// The CPU must support AVX2 (call only from AVX2-enabled code).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::needless_range_loop)]
unsafe fn stream_block_avx2(dst: &mut [f32; 3 * LANES], v: [std::arch::x86_64::__m256; 3]) {
    use std::arch::x86_64::*;
    let d = dst.as_mut_ptr();
    // SAFETY (of the stores): dst holds 24 floats; the streaming forms get
    // the alignment they need.
    if (d as usize).is_multiple_of(32) {
        for q in 0..3 {
            _mm256_stream_ps(d.add(LANES * q), v[q]);
        }
    } else if (d as usize).is_multiple_of(16) {
        for q in 0..3 {
            _mm_stream_ps(d.add(LANES * q), _mm256_castps256_ps128(v[q]));
            _mm_stream_ps(d.add(LANES * q + 4), _mm256_extractf128_ps::<1>(v[q]));
        }
    } else {
        for q in 0..3 {
            _mm256_storeu_ps(d.add(LANES * q), v[q]);
        }
    }
}

// Index loops over frames and pixels read clearer than zipped iterators
// here; x - x is deliberate (0 if x is finite, NaN otherwise).
#[allow(clippy::needless_range_loop, clippy::eq_op)]
#[inline(always)]
fn process_chunk_impl<const AVX2: bool>(
    ctx: &ChunkContext,
    scr: &mut Scratch,
    ch: &mut Chunk,
) -> KernelResult<()> {
    let ChunkContext {
        inp,
        p,
        ks,
        basis,
        tint,
    } = *ctx;
    let s = inp.stack;
    let (frames, npix) = (s.frames, s.pixels());
    let (p0, np) = (ch.first_pixel, ch.pixels);
    let w = scr.width;

    // Gather frame by frame (contiguous reads) into the chunk's planes. A
    // saturated sample (at the level or flagged) becomes NaN in all three
    // planes: it is then invalid for every estimate and NaN in both outputs
    // without a test of its own. Finiteness of the input: x - x is 0 for a
    // finite x and NaN otherwise, summed over the frame (the offending
    // sample is located only on failure).
    // The tinted per-frame model divides each sample by its frame's E_f
    // after the saturation test (on the camera's values) and before
    // anything else, so that every later step sees a constant K_S.
    let level = F8::splat(p.saturation_level);
    let nan = F8::splat(f32::NAN);
    let blocks = np / LANES;
    for f in 0..frames {
        let src = &s.data[(f * npix + p0) * 3..(f * npix + p0 + np) * 3];
        let flags_in = inp
            .saturated
            .map(|fl| &fl[f * npix + p0..f * npix + p0 + np]);
        let row = f * w;
        let inv_e = tint.map(|t| t.inv_scale[f]);
        let inv_e8 = inv_e.map(|e| e.map(F8::splat));
        let mut finite = F8::splat(0.0);
        // The AVX2 and AVX-512 builds gather with intrinsics (same values).
        let vector_gather = AVX2 && cfg!(target_arch = "x86_64");
        #[cfg(target_arch = "x86_64")]
        if vector_gather {
            let rows = GatherRow {
                src,
                saturated: flags_in,
                level: p.saturation_level,
                inv_e,
                stack: s.data,
                row_start: (f * npix + p0) * 3,
                frame_len: npix * 3,
            };
            let planes = [
                &mut scr.red[row..row + w],
                &mut scr.green[row..row + w],
                &mut scr.blue[row..row + w],
            ];
            // SAFETY: AVX2 is true only in the AVX2 and AVX-512 builds (CPU checked).
            finite = unsafe { gather_row_avx2(&rows, blocks, planes) };
        }
        for bi in 0..if vector_gather { 0 } else { blocks } {
            let blk: &[f32; 3 * LANES] = src[3 * LANES * bi..3 * LANES * (bi + 1)]
                .try_into()
                .expect("one block");
            let [r, g, b] = if AVX2 {
                // SAFETY: AVX2 is true only in the AVX2 and AVX-512 builds (CPU checked).
                unsafe { F8::deinterleave3_avx2(blk) }
            } else {
                F8::deinterleave3(blk)
            };
            finite += (r - r) + (g - g) + (b - b);
            let mut sat = r.max(g).max(b).ge(level);
            if let Some(fl) = flags_in {
                sat = sat | M8::from_bools(fl, LANES * bi);
            }
            let at = row + LANES * bi;
            let [r, g, b] = match inv_e8 {
                Some([er, eg, eb]) => [r * er, g * eg, b * eb],
                None => [r, g, b],
            };
            sat.select(nan, r).store(&mut scr.red, at);
            sat.select(nan, g).store(&mut scr.green, at);
            sat.select(nan, b).store(&mut scr.blue, at);
        }
        let mut tail_finite = true;
        for j in LANES * blocks..w {
            let v = if j < np {
                [src[3 * j], src[3 * j + 1], src[3 * j + 2]]
            } else {
                [0.0; 3] // padding lanes of the last chunk (masked below)
            };
            tail_finite &= v.iter().all(|x| x.is_finite());
            let sat = j < np
                && (v[0].max(v[1]).max(v[2]) >= p.saturation_level
                    || flags_in.is_some_and(|fl| fl[j]));
            let v = match (sat, inv_e) {
                (true, _) => [f32::NAN; 3],
                (false, Some(e)) => [v[0] * e[0], v[1] * e[1], v[2] * e[2]],
                (false, None) => v,
            };
            scr.red[row + j] = v[0];
            scr.green[row + j] = v[1];
            scr.blue[row + j] = v[2];
        }
        if !(finite.eq(F8::splat(0.0)).all() && tail_finite) {
            let bad = src.iter().position(|v| !v.is_finite()).unwrap_or(0) / 3;
            let pix = p0 + bad;
            return Err(KernelError::InvalidInput(format!(
                "stack: non-finite value (NaN or Inf) at frame {f}, pixel (row {}, column {}); \
                 replace or mask invalid samples before separating",
                pix / s.width,
                pix % s.width
            )));
        }
    }
    for j in 0..w {
        let masked = j >= np || inp.mask.is_some_and(|m| !m[p0 + j]);
        scr.masked[j] = (masked as u32).wrapping_neg();
    }

    // K_D and quality per pixel, LANES at a time.
    for l0 in (0..w).step_by(LANES) {
        let mut group_masked = [false; LANES];
        for (g, &m) in group_masked.iter_mut().zip(lanes(&scr.masked, l0)) {
            *g = m != 0;
        }
        let all_masked = group_masked.iter().all(|&m| m);
        let mut est = match basis {
            _ if all_masked => GroupEstimate::masked(),
            Some(b) => estimate_group(scr, l0, frames, b, p),
            None => GroupEstimate::undecided(),
        };
        for l in 0..LANES {
            if est.fallback[l] || (group_masked[l] && !all_masked) {
                let j = l0 + l;
                let e = estimate_lane(scr, j, group_masked[l] || j >= np, frames, ks, basis, p);
                est.set_lane(l, &e);
            }
        }
        // The maps, into the chunk's scratch (whole blocks: padding lanes too).
        let kd_il = interleave::<AVX2>(est.kd_unit_sum);
        for q in 0..3 {
            kd_il[q].store(&mut scr.map_kd, 3 * l0 + LANES * q);
        }
        est.confidence.store(&mut scr.map_confidence, l0);
        est.angle.store(&mut scr.map_angle, l0);
        est.residual.store(&mut scr.map_residual, l0);
        scr.map_flags[l0..l0 + LANES].copy_from_slice(&est.flags);
        scr.map_valid[l0..l0 + LANES].copy_from_slice(&est.valid);
        let kd = est.split_kd;
        let pass_lanes = est.pass;
        // The group's split coefficients, 8 lanes at once.
        let ks0 = [
            F8::splat(ks[0][0]),
            F8::splat(ks[0][1]),
            F8::splat(ks[0][2]),
        ];
        let c = dot8(kd, ks0);
        let one = F8::splat(1.0);
        for c2 in 0..3 {
            kd[c2].store(&mut scr.kd[c2], l0);
        }
        let kd_il = interleave::<AVX2>(kd);
        for q in 0..3 {
            kd_il[q].store(&mut scr.kd_interleaved, 3 * l0 + LANES * q);
        }
        c.store(&mut scr.split_c, l0);
        (one / (one - c * c)).store(&mut scr.split_inv_det, l0);
        pass_lanes.store(&mut scr.pass_through, l0);
        scr.block_pass[l0 / LANES] = pass_lanes.any();
    }

    // The maps out in one pass each: fresh pages (the maps are new arrays),
    // written with streaming stores that do not read each line first.
    stream_copy(ch.kd, &scr.map_kd[..3 * np]);
    stream_copy(ch.confidence, &scr.map_confidence[..np]);
    stream_copy(ch.angle, &scr.map_angle[..np]);
    stream_copy(ch.residual, &scr.map_residual[..np]);
    stream_copy(ch.valid_count, &scr.map_valid[..np]);
    ch.flags.copy_from_slice(&scr.map_flags[..np]);
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE is part of x86-64; orders the streaming stores before the
    // chunk is reported done to other threads.
    unsafe {
        std::arch::x86_64::_mm_sfence()
    };

    // Per frame: G = M K^+ with g >= 0 (EQ33, the exact non-negative
    // solution of nnls2), then EQ35 and EQ36; LANES pixels at a time.
    let want_d = !ch.diffuse.is_empty();
    let want_s = !ch.specular.is_empty();
    if !(want_d || want_s) {
        return Ok(());
    }
    let zero = F8::splat(0.0);
    let one = F8::splat(1.0);
    let ks_constant = basis.is_some();
    for f in 0..frames {
        let kv = [
            F8::splat(ks[f][0]),
            F8::splat(ks[f][1]),
            F8::splat(ks[f][2]),
        ];
        // A colour repeated over 8 pixels, interleaved (r g b r g b ...).
        let pattern = |colour: [f32; 3]| {
            let mut pat = [0f32; 3 * LANES];
            for (i, v) in pat.iter_mut().enumerate() {
                *v = colour[i % 3];
            }
            [
                F8::load(&pat, 0),
                F8::load(&pat, LANES),
                F8::load(&pat, 2 * LANES),
            ]
        };
        // The tinted model's E_f maps the components back to the camera's
        // colours: diffuse (g_D K_D) (x) E_f, specular g_S (K_S (x) E_f).
        let e_f = tint.map(|t| t.scale[f]);
        let e_il = e_f.map(pattern);
        let e_planar = e_f.map(|e| e.map(F8::splat));
        // K_S interleaved for the specular output (in the camera's colours).
        let ks_camera = match e_f {
            Some(e) => [ks[f][0] * e[0], ks[f][1] * e[1], ks[f][2] * e[2]],
            None => ks[f],
        };
        let ks_il = pattern(ks_camera);
        let ks_e = ks_camera.map(F8::splat);
        let row = f * w;
        // Hoisted views (the loop then reloads no pointer from the scratch).
        let (red, green, blue) = (
            &scr.red[row..row + w],
            &scr.green[row..row + w],
            &scr.blue[row..row + w],
        );
        let (kd_r, kd_g, kd_b) = (&scr.kd[0][..w], &scr.kd[1][..w], &scr.kd[2][..w]);
        let (split_c, split_inv_det) = (&scr.split_c[..w], &scr.split_inv_det[..w]);
        let kd_il = &scr.kd_interleaved[..3 * w];
        let (pass_through, block_pass) = (&scr.pass_through[..w], &scr.block_pass[..]);
        let mut out_d = ch.diffuse.get_mut(f).map(|d| &mut **d);
        let mut out_s = ch.specular.get_mut(f).map(|d| &mut **d);
        #[cfg(target_arch = "x86_64")]
        let split_row = SplitRow {
            m: [red, green, blue],
            kd: [kd_r, kd_g, kd_b],
            c_inv: ks_constant.then_some((split_c, split_inv_det)),
            kd_il,
            kv: ks[f],
            ks_il,
            e_il,
        };
        for j0 in (0..np).step_by(LANES) {
            #[cfg(target_arch = "x86_64")]
            if AVX2 && np - j0 >= LANES && !block_pass[j0 / LANES] {
                let span = 3 * j0..3 * j0 + 3 * LANES;
                let d = out_d.as_deref_mut().map(|o| {
                    <&mut [f32; 3 * LANES]>::try_from(&mut o[span.clone()]).expect("one block")
                });
                let sp = out_s.as_deref_mut().map(|o| {
                    <&mut [f32; 3 * LANES]>::try_from(&mut o[span.clone()]).expect("one block")
                });
                // SAFETY: AVX2 is true only in the AVX2 and AVX-512 builds (CPU checked).
                unsafe { split_block_avx2(&split_row, j0, d, sp) };
                continue;
            }
            let m = [F8::load(red, j0), F8::load(green, j0), F8::load(blue, j0)];
            let kd = [F8::load(kd_r, j0), F8::load(kd_g, j0), F8::load(kd_b, j0)];
            let (c, inv_det) = if ks_constant {
                (F8::load(split_c, j0), F8::load(split_inv_det, j0))
            } else {
                let c = dot8(kd, kv);
                (c, one / (one - c * c))
            };
            let b0 = dot8(kd, m);
            let b1 = dot8(kv, m);
            let gd = (b0 - c * b1) * inv_det;
            let gs = (b1 - c * b0) * inv_det;
            // NaN (unknown samples, masked pixels) is "feasible": it stays NaN.
            let infeasible = gd.lt(zero) | gs.lt(zero);
            let bd = b0.max(zero);
            let bs = b1.max(zero);
            let pick_d = bd.ge(bs);
            let gd = infeasible.select(bd.keep(pick_d), gd);
            let gs = infeasible.select(bs.keep(!pick_d), gs);
            let n = 3 * (np - j0).min(LANES);
            if block_pass[j0 / LANES] {
                // Some pixels pass through: diffuse = observation, specular 0
                // (NaN where the observation is unknown).
                let pass = M8::load(pass_through, j0);
                let (obs, d_split, s_split) = match e_planar {
                    None => (
                        m,
                        [gd * kd[0], gd * kd[1], gd * kd[2]],
                        [gs * kv[0], gs * kv[1], gs * kv[2]],
                    ),
                    Some(e) => {
                        // The camera's own values (m (x) E_f would round), NaN where unknown.
                        let at = (f * npix + p0 + j0) * 3;
                        let src = &s.data[at..at + n];
                        let mut raw = [0f32; 3 * LANES];
                        raw[..n].copy_from_slice(src);
                        let r = F8::deinterleave3(&raw);
                        (
                            [
                                r[0] + (m[0] - m[0]),
                                r[1] + (m[1] - m[1]),
                                r[2] + (m[2] - m[2]),
                            ],
                            [gd * kd[0] * e[0], gd * kd[1] * e[1], gd * kd[2] * e[2]],
                            [gs * ks_e[0], gs * ks_e[1], gs * ks_e[2]],
                        )
                    }
                };
                let d = [
                    pass.select(obs[0], d_split[0]),
                    pass.select(obs[1], d_split[1]),
                    pass.select(obs[2], d_split[2]),
                ];
                let sp = [
                    pass.select(m[0] - m[0], s_split[0]),
                    pass.select(m[1] - m[1], s_split[1]),
                    pass.select(m[2] - m[2], s_split[2]),
                ];
                if let Some(out) = out_d.as_deref_mut() {
                    put_block::<AVX2>(&mut out[3 * j0..3 * j0 + n], interleave::<AVX2>(d));
                }
                if let Some(out) = out_s.as_deref_mut() {
                    put_block::<AVX2>(&mut out[3 * j0..3 * j0 + n], interleave::<AVX2>(sp));
                }
            } else {
                // Interleaved outputs straight from g broadcast to its three
                // channels times the interleaved K_D / K_S (no transpose).
                if let Some(out) = out_d.as_deref_mut() {
                    let g3 = broadcast3::<AVX2>(gd);
                    let k3 = [
                        F8::load(kd_il, 3 * j0),
                        F8::load(kd_il, 3 * j0 + LANES),
                        F8::load(kd_il, 3 * j0 + 2 * LANES),
                    ];
                    let d = [g3[0] * k3[0], g3[1] * k3[1], g3[2] * k3[2]];
                    let d = match e_il {
                        Some(e) => [d[0] * e[0], d[1] * e[1], d[2] * e[2]],
                        None => d,
                    };
                    put_block::<AVX2>(&mut out[3 * j0..3 * j0 + n], d);
                }
                if let Some(out) = out_s.as_deref_mut() {
                    let g3 = broadcast3::<AVX2>(gs);
                    put_block::<AVX2>(
                        &mut out[3 * j0..3 * j0 + n],
                        [g3[0] * ks_il[0], g3[1] * ks_il[1], g3[2] * ks_il[2]],
                    );
                }
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    if AVX2 {
        // SAFETY: SSE is available; orders the streaming stores before the
        // chunk is reported done to other threads.
        unsafe { std::arch::x86_64::_mm_sfence() };
    }
    Ok(())
}

/// Plain 4-byte values (f32, u32): any bit pattern is valid for them.
trait Plain4: Copy {}
impl Plain4 for f32 {}
impl Plain4 for u32 {}

/// `dst.copy_from_slice(src)` with streaming stores for the 16-byte aligned
/// body of `dst` (plain copies for its ends) on x86-64.
#[inline(always)]
fn stream_copy<T: Plain4>(dst: &mut [T], src: &[T]) {
    assert_eq!(dst.len(), src.len(), "stream_copy: lengths");
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        let n = dst.len();
        let head = ((16 - dst.as_ptr() as usize % 16) % 16 / 4).min(n);
        let body = (n - head) / 4 * 4;
        dst[..head].copy_from_slice(&src[..head]);
        for k in (head..head + body).step_by(4) {
            let s: &[T; 4] = src[k..k + 4].try_into().expect("4 values");
            let d: &mut [T; 4] = (&mut dst[k..k + 4]).try_into().expect("4 values");
            // SAFETY: SSE2 is part of x86-64; d is 16-byte aligned (head
            // skipped to it) and holds 16 bytes, s 16 bytes (unaligned load).
            unsafe {
                _mm_stream_si128(
                    d.as_mut_ptr() as *mut __m128i,
                    _mm_loadu_si128(s.as_ptr() as *const __m128i),
                );
            }
        }
        dst[head + body..].copy_from_slice(&src[head + body..]);
    }
    #[cfg(not(target_arch = "x86_64"))]
    dst.copy_from_slice(src);
}

/// A zeroed buffer for a large output. On Linux the kernel is asked to back it
/// with transparent huge pages before it is first touched: writing a fresh
/// 4 KiB-paged buffer costs a page fault per 4 KiB, which measured 3x the
/// time of the writes themselves on the benchmark machine.
pub fn large_zeroed<T: Copy + Default>(len: usize) -> Vec<T> {
    // T::default() is zero for the numeric types used: the allocation is
    // then zeroed by the kernel (fresh pages), not written here.
    let v = vec![T::default(); len];
    #[cfg(target_os = "linux")]
    {
        const HUGE: usize = 2 << 20;
        let start = v.as_ptr() as usize;
        let end = start + len * std::mem::size_of::<T>();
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

/// Where a component (diffuse or specular) goes.
pub enum Output<'a> {
    /// Not computed.
    Skip,
    /// Into a new buffer, returned in [`Separation`].
    Allocate,
    /// Into the caller's buffer (F*H*W*3, frame-major): reusing one buffer
    /// over many stacks saves the page faults of fresh memory.
    Into(&'a mut [f32]),
}

/// Separate a stack, allocating the outputs (`want_diffuse`, `want_specular`).
pub fn separate(
    inp: &SeparationInputs,
    p: &SeparationParams,
    want_diffuse: bool,
    want_specular: bool,
) -> KernelResult<Separation> {
    let pick = |want: bool| if want { Output::Allocate } else { Output::Skip };
    separate_to(inp, p, pick(want_diffuse), pick(want_specular))
}

/// Separate a stack into the given outputs; the per-pixel maps are allocated.
/// `Separation::diffuse` / `specular` hold only allocated components.
pub fn separate_to(
    inp: &SeparationInputs,
    p: &SeparationParams,
    diffuse: Output,
    specular: Output,
) -> KernelResult<Separation> {
    let s = inp.stack;
    let npix = s.pixels();
    let total = s.frames * npix * 3;
    let mut owned_d = matches!(diffuse, Output::Allocate).then(|| large_zeroed(total));
    let mut owned_s = matches!(specular, Output::Allocate).then(|| large_zeroed(total));
    let diffuse_buf = match diffuse {
        Output::Into(b) => Some(b),
        _ => owned_d.as_deref_mut(),
    };
    let specular_buf = match specular {
        Output::Into(b) => Some(b),
        _ => owned_s.as_deref_mut(),
    };
    // The maps too (29 MB at 1 MP): first-touch faults of 4 KiB pages were
    // a few per cent of the kernel's time.
    let mut kd = large_zeroed::<f32>(npix * 3);
    let mut confidence = large_zeroed::<f32>(npix);
    let mut angle = large_zeroed::<f32>(npix);
    let mut residual = large_zeroed::<f32>(npix);
    let mut flags = large_zeroed::<u8>(npix);
    let mut valid_count = large_zeroed::<u32>(npix);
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
        diffuse_buf,
        specular_buf,
    )?;
    Ok(Separation {
        diffuse: owned_d,
        specular: owned_s,
        kd,
        confidence,
        angle,
        residual,
        flags,
        valid_count,
    })
}

/// `numpy.nan_to_num` of one f32: NaN -> 0, +-inf -> +-f32::MAX (also the broad-lobe counts').
#[inline]
pub(crate) fn nan_to_num(v: f32) -> f32 {
    if v.is_nan() {
        0.0
    } else if v.is_infinite() {
        f32::MAX.copysign(v)
    } else {
        v
    }
}

/// One frame of the specular component as `solargonio.outdoor.OutdoorResult.save` writes it
/// (specular/NNNN.exr), with the per-pixel specular energy the report ranks pixels by, in one
/// pass (the NumPy version made five frame-sized passes and temporaries on each writer thread).
///
/// `d = no_sky - nan_to_num(diffuse)` per sample; `energy[p] = (d0 + d1) + d2` with NaN samples
/// counted as 0, the order `numpy.nansum(d, axis=-1)` adds a pixel's three values in float32;
/// `spec = d` inside `mask` (0 there when `separated` is false: no separation ran) and NaN
/// outside. `no_sky` and `diffuse` (P, 3), `mask` (P,); returns (spec (P, 3), energy (P,)).
pub fn specular_frame(
    no_sky: &[f32],
    diffuse: &[f32],
    mask: &[bool],
    separated: bool,
) -> KernelResult<(Vec<f32>, Vec<f32>)> {
    let npix = mask.len();
    if no_sky.len() != npix * 3 || diffuse.len() != npix * 3 {
        return Err(KernelError::InvalidInput(format!(
            "specular_frame: no_sky and diffuse must hold 3 x {npix} values (the mask's \
             pixels), got {} and {}",
            no_sky.len(),
            diffuse.len()
        )));
    }
    const CHUNK: usize = 16_384;
    let mut spec = vec![0.0f32; npix * 3];
    let mut energy = vec![0.0f32; npix];
    spec.par_chunks_mut(CHUNK * 3)
        .zip(energy.par_chunks_mut(CHUNK))
        .enumerate()
        .for_each(|(c, (sp, en))| {
            let p0 = c * CHUNK;
            for (i, e) in en.iter_mut().enumerate() {
                let q = 3 * (p0 + i);
                let d: [f32; 3] =
                    std::array::from_fn(|k| no_sky[q + k] - nan_to_num(diffuse[q + k]));
                let z = |v: f32| if v.is_nan() { 0.0 } else { v };
                *e = (z(d[0]) + z(d[1])) + z(d[2]);
                let out = &mut sp[3 * i..3 * i + 3];
                if !mask[p0 + i] {
                    out.fill(f32::NAN);
                } else if separated {
                    out.copy_from_slice(&d);
                }
            }
        });
    Ok((spec, energy))
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;

    #[test]
    fn specular_frame_matches_the_numpy_definition() {
        // no_sky - nan_to_num(diffuse), NaN outside the mask, 0 inside without a separation;
        // energy = (d0 + d1) + d2 with NaN as 0 (numpy's order, tests/test_save_kernels.py).
        // Values chosen so the two summation orders differ in float32: (1e8 - 1e8) + 1 = 1 but
        // 1e8 + (-1e8 + 1) = 0.
        let no_sky = [
            1.0e8,
            -1.0e8,
            1.0, // pixel 0: order-sensitive sum
            0.5,
            f32::NAN,
            0.25, // pixel 1: a NaN observation (energy skips it)
            2.0,
            3.0,
            4.0, // pixel 2: outside the mask
            1.0,
            1.0,
            1.0, // pixel 3: infinite diffuse samples
        ];
        let diffuse = [
            0.0,
            0.0,
            0.0, //
            f32::NAN,
            0.125,
            0.0, //
            1.0,
            1.0,
            1.0, //
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ];
        let mask = [true, true, false, true];
        let (spec, energy) = specular_frame(&no_sky, &diffuse, &mask, true).unwrap();
        assert_eq!(&spec[0..3], &[1.0e8, -1.0e8, 1.0]);
        assert_eq!(energy[0], 1.0, "(d0 + d1) + d2 in float32");
        assert_eq!(spec[3], 0.5);
        assert!(spec[4].is_nan());
        assert_eq!(spec[5], 0.25);
        assert_eq!(energy[1], 0.75);
        assert!(
            spec[6..9].iter().all(|v| v.is_nan()),
            "outside the mask: NaN"
        );
        assert_eq!(energy[2], 6.0, "energy is taken before the mask");
        assert_eq!(&spec[9..12], &[1.0 - f32::MAX, 1.0 + f32::MAX, 1.0]);
        let (spec0, energy0) = specular_frame(&no_sky, &diffuse, &mask, false).unwrap();
        assert_eq!(energy0, energy);
        assert!(
            spec0[0..6].iter().all(|&v| v == 0.0),
            "no separation: 0 in the mask"
        );
        assert!(spec0[6..9].iter().all(|v| v.is_nan()));
        assert!(specular_frame(&no_sky[..9], &diffuse, &mask, true).is_err());
    }

    /// Caps the build of the chunk kernel: 0 the best the CPU has, 1 AVX2
    /// at most, 2 the portable one.
    pub(super) static ISA_CAP: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(0);

    #[test]
    fn portable_avx2_and_avx512_builds_agree_bitwise() {
        // The same IEEE operations in the same order (Rust never fuses
        // multiply-adds): the two builds must give identical bits.
        let frames = 17;
        let ks = [0.4f32, 0.33, 0.27];
        let mut rng = Rng(41);
        let seqs: Vec<Vec<f32>> = (0..301)
            .map(|i| {
                let kd = [
                    0.1 + 0.8 * rng.uniform() as f32,
                    0.3,
                    0.2 + 0.5 * (i % 3) as f32 / 3.0,
                ];
                pixel_sequence(frames, kd, &[ks], 0.7, 0.004, &mut rng).0
            })
            .collect();
        let stack = to_stack(&seqs, frames);
        let w = seqs.len();
        let mask: Vec<bool> = (0..w).map(|x| x % 11 != 3).collect();
        let p = SeparationParams {
            noise_floor: 0.01,
            ..Default::default()
        };
        // Samples flagged saturated by the caller (the gathers read the flags).
        let flagged: Vec<bool> = (0..frames * w).map(|i| i % 23 == 7).collect();
        let with_cap = |cap: u8| {
            ISA_CAP.store(cap, std::sync::atomic::Ordering::Relaxed);
            let r = run(&stack, frames, w, &ks, Some(&mask), Some(&flagged), &p);
            ISA_CAP.store(0, std::sync::atomic::Ordering::Relaxed);
            r
        };
        // And the tinted per-frame path (its own gather and split).
        let ks_frames = reddening_sun(frames);
        let with_cap_tinted = |cap: u8| {
            ISA_CAP.store(cap, std::sync::atomic::Ordering::Relaxed);
            let r = run(&stack, frames, w, &ks_frames, Some(&mask), None, &p);
            ISA_CAP.store(0, std::sync::atomic::Ordering::Relaxed);
            r
        };
        let best = with_cap(0);
        let best_tinted = with_cap_tinted(0);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for cap in [1, 2] {
            let other = with_cap_tinted(cap);
            assert_eq!(
                bits(best_tinted.diffuse.as_ref().unwrap()),
                bits(other.diffuse.as_ref().unwrap())
            );
            assert_eq!(
                bits(best_tinted.specular.as_ref().unwrap()),
                bits(other.specular.as_ref().unwrap())
            );
            assert_eq!(bits(&best_tinted.kd), bits(&other.kd));
            assert_eq!(best_tinted.flags, other.flags);
            let other = with_cap(cap);
            assert_eq!(
                bits(best.diffuse.as_ref().unwrap()),
                bits(other.diffuse.as_ref().unwrap())
            );
            assert_eq!(
                bits(best.specular.as_ref().unwrap()),
                bits(other.specular.as_ref().unwrap())
            );
            assert_eq!(bits(&best.kd), bits(&other.kd));
            assert_eq!(bits(&best.confidence), bits(&other.confidence));
            assert_eq!(best.flags, other.flags);
        }
    }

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
    fn projected_axis_matches_angle_scan() {
        // The principal axis and smallest energy of samples projected
        // orthogonally to K_S, against a brute-force scan of directions.
        let mut rng = Rng(21);
        let ks = normalized([0.4, 0.35, 0.25]).unwrap();
        let (e1, e2) = complement_basis(ks);
        assert!(dot(e1, ks).abs() < 1e-6 && dot(e2, ks).abs() < 1e-6 && dot(e1, e2).abs() < 1e-6);
        for trial in 0..300 {
            let noise = [1e-4, 1e-3, 1e-2, 0.1][trial % 4];
            let kd = normalized([rng.uniform(), rng.uniform(), rng.uniform()]).unwrap();
            let (mut xx, mut xy, mut yy, mut sx, mut sy) = (0f32, 0f32, 0f32, 0f32, 0f32);
            let mut proj = Vec::new();
            for _ in 0..24 {
                let (gd, gs) = (rng.uniform() as f32, 2.0 * rng.uniform() as f32);
                let m: [f32; 3] = std::array::from_fn(|c| {
                    gd * kd[c] + gs * ks[c] + (noise * rng.normal()) as f32
                });
                let (x, y) = (dot(m, e1), dot(m, e2));
                xx += x * x;
                xy += x * y;
                yy += y * y;
                sx += x;
                sy += y;
                proj.push((x as f64, y as f64));
            }
            let (v, l_min) = projected_axis(xx, xy, yy, sx, sy).unwrap();
            let energy = |t: f64| -> f64 {
                proj.iter()
                    .map(|(x, y)| (x * t.cos() + y * t.sin()).powi(2))
                    .sum()
            };
            let steps = 20000;
            let (mut best, mut lowest) = ((f64::MIN, 0.0), f64::MAX);
            for i in 0..steps {
                let t = std::f64::consts::PI * i as f64 / steps as f64;
                let e = energy(t);
                if e > best.0 {
                    best = (e, t);
                }
                lowest = lowest.min(e);
            }
            // Axis to the scan's step (1.6e-4 rad) up to sign; the sign
            // points along the samples' projected mean.
            let (bx, by) = (best.1.cos(), best.1.sin());
            let cross = (v[0] as f64 * by - v[1] as f64 * bx).abs();
            assert!(cross < 1e-3, "trial {trial}: axis off by {cross}");
            assert!(v[0] * sx + v[1] * sy > 0.0);
            // Smallest energy: the scan's minimum is within 1e-6 relative of
            // the true one at this step; f32 sums add about 1e-6 of the largest.
            let scale = energy(best.1);
            assert!(
                (l_min as f64 - lowest).abs() <= 1e-3 * lowest + 1e-5 * scale,
                "trial {trial}: {l_min} vs {lowest}"
            );
        }
        // Every sample along K_S: no axis.
        assert!(projected_axis(0.0, 0.0, 0.0, 0.0, 0.0).is_none());
    }

    #[test]
    fn stream_copy_copies_every_alignment_and_length() {
        // Unaligned heads, streamed bodies and tails: every offset and length.
        let src: Vec<u32> = (0..64).map(|i| 1000 + i).collect();
        for offset in 0..4 {
            for len in 0..40 {
                let mut dst = vec![7u32; 64];
                stream_copy(&mut dst[offset..offset + len], &src[..len]);
                assert_eq!(&dst[offset..offset + len], &src[..len]);
                assert!(dst[..offset]
                    .iter()
                    .chain(&dst[offset + len..])
                    .all(|&v| v == 7));
            }
        }
    }

    #[test]
    fn polynomial_arccos_is_accurate() {
        for i in 0..=20000 {
            let x = -1.0 + i as f64 / 10000.0;
            let x = x as f32;
            let err = (acos_poly(x) as f64 - (x as f64).acos()).abs();
            // A&S 4.4.46 is good to 2e-8; float32 rounding adds up to ~3e-7.
            assert!(err < 5e-7, "acos({x}): error {err}");
        }
    }

    #[test]
    fn interleave_shuffles_match_portable_code() {
        let v: [f32; 24] = std::array::from_fn(|i| i as f32);
        let [r, g, b] = F8::deinterleave3(&v);
        for l in 0..LANES {
            assert_eq!(
                [r.0[l], g.0[l], b.0[l]],
                [v[3 * l], v[3 * l + 1], v[3 * l + 2]]
            );
        }
        assert_eq!(F8::interleave3([r, g, b]), v);
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 checked just above.
            let [r2, g2, b2] = unsafe { F8::deinterleave3_avx2(&v) };
            assert_eq!((r2.0, g2.0, b2.0), (r.0, g.0, b.0));
            assert_eq!(unsafe { F8::interleave3_avx2([r, g, b]) }, v);
            let b2 = unsafe { r.broadcast3_avx2() };
            let b1 = r.broadcast3();
            for q in 0..3 {
                assert_eq!(b2[q].0, b1[q].0);
            }
        }
        // broadcast3: each lane three times.
        let b1 = r.broadcast3();
        for i in 0..3 * LANES {
            assert_eq!(b1[i / LANES].0[i % LANES], r.0[i / 3]);
        }
    }

    /// 203 pixel sequences for the vector-vs-reference tests: random body colours, every
    /// 17th one `grey` (K_D parallel to K_S), noise 0 to 0.02, every 13th pixel dark
    /// (x 1e-3); `sequence(kd, noise, rng)` renders one pixel.
    fn mixed_pixels(
        grey: [f32; 3],
        rng: &mut Rng,
        mut sequence: impl FnMut([f32; 3], f64, &mut Rng) -> Vec<f32>,
    ) -> Vec<Vec<f32>> {
        (0..203)
            .map(|i| {
                let kd = [
                    0.05 + 0.9 * rng.uniform() as f32,
                    0.05 + 0.9 * rng.uniform() as f32,
                    0.05 + 0.9 * rng.uniform() as f32,
                ];
                let kd = if i % 17 == 0 { grey } else { kd };
                let noise = [0.0, 0.002, 0.005, 0.02][i % 4];
                let mut m = sequence(kd, noise, rng);
                if i % 13 == 0 {
                    m.iter_mut().for_each(|v| *v *= 1e-3);
                }
                m
            })
            .collect()
    }

    /// The vector-vs-reference tests' parameters: samples at 0.9 and above saturate.
    fn reference_params() -> SeparationParams {
        SeparationParams {
            noise_floor: 0.01,
            saturation_level: 0.9,
            ..Default::default()
        }
    }

    #[test]
    fn vector_estimate_matches_scalar_reference() {
        // Noisy pixels of many colours, some dark, some saturated, some grey:
        // the 8-lane estimate must agree with estimate_pixel_constant (the reference)
        // to float32 rounding on K_D, flags, angle and confidence.
        let frames = 24;
        let ks = [0.4f32, 0.35, 0.25];
        let mut rng = Rng(31);
        let seqs = mixed_pixels(ks, &mut rng, |kd, noise, rng| {
            pixel_sequence(frames, kd, &[ks], 0.8, noise, rng).0
        });
        let (w, stack, p) = (seqs.len(), to_stack(&seqs, frames), reference_params());
        let r = run(&stack, frames, w, &ks, None, None, &p);
        let ksu = unit_illuminant(&ks, frames).unwrap()[0];
        let mut work = vec![];
        let mut agree = 0;
        for (x, seq) in seqs.iter().enumerate() {
            // The reference takes saturated samples as NaN (as the chunk planes hold them).
            let mut seq = seq.clone();
            for f in 0..frames {
                if seq[3 * f..3 * f + 3].iter().any(|&v| v >= 0.9) {
                    seq[3 * f..3 * f + 3].fill(f32::NAN);
                }
            }
            let e = estimate_pixel_constant(&seq, ksu, &p, &mut work);
            let same_flags = e.flags == r.flags[x];
            let close =
                |a: f32, b: f32, tol: f32| (a.is_nan() && b.is_nan()) || (a - b).abs() <= tol;
            let same = same_flags
                && (0..3).all(|c| close(e.kd_unit_sum[c], r.kd[3 * x + c], 1e-4))
                && close(e.angle, r.angle[x], 1e-4)
                && close(e.confidence, r.confidence[x], 1e-3)
                && close(e.residual, r.residual[x], 1e-4 * e.residual.abs().max(1e-3))
                && e.valid == r.valid_count[x];
            agree += same as usize;
        }
        // Rounding may flip a window membership on a rare pixel.
        assert!(agree * 100 >= 98 * w, "{agree} of {w} pixels agree");
    }

    #[test]
    fn projected_estimate_agrees_with_3d_mean_shift() {
        // The projected estimator (fixed plane, 1-D mean-shift) against the
        // 3-D mean-shift it replaced for a constant K_S, on noisy pixels of
        // many colours and highlight strengths: the same flags, and K_D
        // chromaticities within a fraction of the estimation noise.
        let frames = 24;
        let ks = [0.4f32, 0.35, 0.25];
        let ksu = unit_illuminant(&ks, frames).unwrap();
        let mut rng = Rng(77);
        let p = SeparationParams {
            noise_floor: 0.01,
            ..Default::default()
        };
        let (mut valid, mut order, mut beta, mut inv, mut work) =
            (vec![], vec![], vec![], vec![], vec![]);
        let (mut same_flags, mut se, mut count) = (0, 0f64, 0);
        let pixels = 400;
        for i in 0..pixels {
            let kd = [
                0.05 + 0.9 * rng.uniform() as f32,
                0.05 + 0.9 * rng.uniform() as f32,
                0.05 + 0.9 * rng.uniform() as f32,
            ];
            let spec = [0.2, 0.8, 2.0][i % 3];
            let (m, _, _) = pixel_sequence(frames, kd, &[ks], spec, 0.005, &mut rng);
            let sat = vec![false; frames];
            let old = estimate_pixel(
                &m, &sat, &ksu, true, &p, &mut valid, &mut order, &mut beta, &mut inv,
            );
            let new = estimate_pixel_constant(&m, ksu[0], &p, &mut work);
            same_flags += (old.flags == new.flags) as usize;
            if old.flags & flags::UNSEPARATED == 0 {
                for c in 0..3 {
                    se += ((old.kd_unit_sum[c] - new.kd_unit_sum[c]) as f64).powi(2);
                }
                count += 3;
            }
        }
        let rms = (se / count as f64).sqrt();
        // Measured: flags identical on every pixel, RMS 0.0006 (the
        // estimates' own error against the truth is about 0.002 at this noise).
        assert!(same_flags * 100 >= 98 * pixels, "{same_flags} of {pixels}");
        assert!(rms < 0.001, "K_D chromaticity RMS difference {rms}");
    }

    #[test]
    fn kd_is_robust_to_a_wrong_illuminant() {
        // K_S given 1 degree off the true illuminant: the highlights then
        // leave the plane through the given K_S, and K_D must still come from
        // the diffuse samples (the mean of the final window in 3-D), not be
        // pulled towards the highlights.
        let frames = 24;
        let ks_true = normalized([0.4, 0.35, 0.25]).unwrap();
        let off = normalized([0.2, -0.5, 0.3]).unwrap();
        let tilt = 1f32.to_radians();
        let ks_given: [f32; 3] =
            std::array::from_fn(|c| ks_true[c] + tilt * (off[c] - dot(off, ks_true) * ks_true[c]));
        let mut rng = Rng(13);
        let p = SeparationParams::default();
        let mut work = vec![];
        let mut se = 0f64;
        let pixels = 200;
        for i in 0..pixels {
            let kd = [
                0.1 + 0.8 * rng.uniform() as f32,
                0.1 + 0.8 * rng.uniform() as f32,
                0.1 + 0.8 * rng.uniform() as f32,
            ];
            let spec = [0.8, 2.0][i % 2];
            let (m, _, _) = pixel_sequence(frames, kd, &[ks_true], spec, 0.002, &mut rng);
            let e = estimate_pixel_constant(&m, normalized_f32(ks_given), &p, &mut work);
            let s: f32 = kd.iter().sum();
            for c in 0..3 {
                se += ((e.kd_unit_sum[c] - kd[c] / s) as f64).powi(2);
            }
        }
        let rms = (se / (3 * pixels) as f64).sqrt();
        // Measured 0.0009; K_D taken inside the fitted plane instead (pulled
        // by the highlights, up to 2x the diffuse peak and 1 degree off it)
        // measured 0.0022.
        assert!(rms < 0.002, "K_D chromaticity RMS error {rms}");
    }

    fn normalized_f32(a: [f32; 3]) -> [f32; 3] {
        normalized([a[0] as f64, a[1] as f64, a[2] as f64]).unwrap()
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
        // Data of the fixed-body model (K_D the same in every frame).
        let p = SeparationParams {
            per_frame: PerFrameModel::FixedBody,
            ..Default::default()
        };
        let r = run(&stack, frames, 1, &flat, None, None, &p);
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

    /// A sun reddening over the sequence (F x 3, unit-sum rows flattened):
    /// blue and red chromaticities drift by about 0.1, as in the synthetic
    /// sun path from noon to 10 degrees of elevation.
    fn reddening_sun(frames: usize) -> Vec<f32> {
        (0..frames)
            .flat_map(|f| {
                let t = f as f32 / (frames - 1).max(1) as f32;
                let k = [0.30 + 0.10 * t, 0.33, 0.37 - 0.10 * t];
                let sum: f32 = k.iter().sum();
                k.map(|v| v / sum)
            })
            .collect()
    }

    /// One pixel under a light whose colour changes per frame (`ks` flattened,
    /// F x 3), of the tinted model: diffuse shade K_D (x) E_f, specular along
    /// K_S,f; returns (M, D, S).
    fn tinted_sequence(
        frames: usize,
        kd: [f32; 3],
        ks: &[f32],
        spec_peak: f32,
        noise: f64,
        rng: &mut Rng,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let tint = Tint::new(ks, frames);
        let (mut m, mut d, mut s) = pixel_sequence(frames, kd, &[[1.0; 3]], spec_peak, 0.0, rng);
        for f in 0..frames {
            let k = &ks[3 * f..3 * f + 3];
            let norm = dot([k[0], k[1], k[2]], [k[0], k[1], k[2]]).sqrt();
            for c in 0..3 {
                d[3 * f + c] *= tint.scale[f][c];
                // pixel_sequence's specular is spec x (1, 1, 1): rescale to K_S,f of unit length.
                s[3 * f + c] *= k[c] / norm;
                m[3 * f + c] = d[3 * f + c] + s[3 * f + c] + (noise * rng.normal()) as f32;
            }
        }
        (m, d, s)
    }

    #[test]
    fn tinted_per_frame_pixel_is_separated_exactly() {
        // Noise-free data of the tinted model: diffuse along K_D (x) E_f, specular
        // along K_S,f; the split must recover both per frame, and K_D under the
        // mean light colour.
        let frames = 30;
        let ks = reddening_sun(frames);
        let mut rng = Rng(15);
        let kds = [[0.2f32, 0.5, 0.7], [0.7, 0.25, 0.1], [0.3, 0.6, 0.2]];
        let mut seqs = Vec::new();
        let mut truth = Vec::new();
        for kd in kds {
            let (m, d, s) = tinted_sequence(frames, kd, &ks, 0.9, 0.0, &mut rng);
            seqs.push(m);
            truth.push((d, s));
        }
        let w = seqs.len();
        let stack = to_stack(&seqs, frames);
        let r = run(
            &stack,
            frames,
            w,
            &ks,
            None,
            None,
            &SeparationParams::default(),
        );
        let diff = r.diffuse.unwrap();
        let spec = r.specular.unwrap();
        for (x, (d, s)) in truth.iter().enumerate() {
            for f in 0..frames {
                for c in 0..3 {
                    let i = (f * w + x) * 3 + c;
                    // As the fixed-body test: on noise-free data the window's floor
                    // (1e-4 of |m|) admits samples with a specular part below it.
                    assert!((diff[i] - d[3 * f + c]).abs() < 1e-4, "diffuse {x} {f} {c}");
                    assert!(
                        (spec[i] - s[3 * f + c]).abs() < 1e-4,
                        "specular {x} {f} {c}"
                    );
                }
            }
            // K_D: the body colour under the mean light colour (unit sum).
            let kd = kds[x];
            let sum: f32 = kd.iter().sum();
            for c in 0..3 {
                assert!((r.kd[3 * x + c] - kd[c] / sum).abs() < 1e-4, "kd {x} {c}");
            }
            assert_eq!(r.flags[x], 0);
        }

        // A body of the light's own colour (K_D parallel to K_S in every frame)
        // is left unseparated: diffuse = the camera's observation to the bit
        // (not m / E_f x E_f), specular 0, NaN where saturated.
        let tint = Tint::new(&ks, frames);
        let grey = tint.reference.map(|v| 0.9 * v);
        let (m, _, _) = tinted_sequence(frames, grey, &ks, 0.9, 0.001, &mut rng);
        let mut sat = vec![false; frames];
        sat[3] = true;
        let stack = to_stack(std::slice::from_ref(&m), frames);
        let r = run(
            &stack,
            frames,
            1,
            &ks,
            None,
            Some(&sat),
            &SeparationParams::default(),
        );
        assert!(r.flags[0] & flags::UNSEPARATED != 0, "flags {}", r.flags[0]);
        let diff = r.diffuse.unwrap();
        let spec = r.specular.unwrap();
        for i in 0..frames * 3 {
            if i / 3 == 3 {
                assert!(diff[i].is_nan() && spec[i].is_nan());
            } else {
                assert_eq!(diff[i].to_bits(), m[i].to_bits(), "diffuse {i}");
                assert_eq!(spec[i], 0.0);
            }
        }
    }

    #[test]
    fn tinted_vector_estimate_matches_scalar_reference() {
        // The tinted per-frame path runs the 8-lane estimator on samples
        // divided by E_f: it must agree to the bit with the scalar reference
        // estimate_pixel_constant on the same f32 products (K_S = the
        // reference colour), on noisy, dark, saturated and grey pixels.
        let frames = 24;
        let ks = reddening_sun(frames);
        let tint = Tint::new(&ks, frames);
        let mut rng = Rng(37);
        let seqs = mixed_pixels(tint.reference, &mut rng, |kd, noise, rng| {
            tinted_sequence(frames, kd, &ks, 0.8, noise, rng).0
        });
        let (w, stack, p) = (seqs.len(), to_stack(&seqs, frames), reference_params());
        let r = run(&stack, frames, w, &ks, None, None, &p);
        let mut work = vec![];
        for (x, seq) in seqs.iter().enumerate() {
            // Saturated (on the camera's values) -> NaN, then divided by E_f.
            let mut seq = seq.clone();
            for f in 0..frames {
                let px = &mut seq[3 * f..3 * f + 3];
                if px.iter().any(|&v| v >= 0.9) {
                    px.fill(f32::NAN);
                }
                for c in 0..3 {
                    px[c] *= tint.inv_scale[f][c];
                }
            }
            let e = estimate_pixel_constant(&seq, tint.reference, &p, &mut work);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&e.kd_unit_sum),
                bits(&r.kd[3 * x..3 * x + 3]),
                "pixel {x}"
            );
            assert_eq!(e.flags, r.flags[x], "pixel {x}");
            assert_eq!(e.valid, r.valid_count[x], "pixel {x}");
            assert_eq!(e.angle.to_bits(), r.angle[x].to_bits(), "pixel {x}");
            assert_eq!(
                e.confidence.to_bits(),
                r.confidence[x].to_bits(),
                "pixel {x}"
            );
            assert_eq!(e.residual.to_bits(), r.residual[x].to_bits(), "pixel {x}");
        }
    }

    #[test]
    fn per_frame_rows_alike_give_the_constant_result() {
        // An (F, 3) illuminant with the same colour in every frame: E_f = 1
        // exactly, so the tinted path reproduces the constant-K_S one to the bit.
        let frames = 20;
        let ks = [0.4f32, 0.35, 0.25];
        let mut rng = Rng(43);
        let seqs: Vec<Vec<f32>> = (0..77)
            .map(|i| {
                let kd = [0.2 + 0.6 * rng.uniform() as f32, 0.4, 0.1 + 0.02 * i as f32];
                pixel_sequence(frames, kd, &[ks], 0.7, 0.004, &mut rng).0
            })
            .collect();
        let stack = to_stack(&seqs, frames);
        let w = seqs.len();
        let rows: Vec<f32> = (0..frames).flat_map(|_| ks).collect();
        let p = SeparationParams::default();
        let a = run(&stack, frames, w, &ks, None, None, &p);
        let b = run(&stack, frames, w, &rows, None, None, &p);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(a.diffuse.as_ref().unwrap()),
            bits(b.diffuse.as_ref().unwrap())
        );
        assert_eq!(
            bits(a.specular.as_ref().unwrap()),
            bits(b.specular.as_ref().unwrap())
        );
        assert_eq!(bits(&a.kd), bits(&b.kd));
        assert_eq!(bits(&a.confidence), bits(&b.confidence));
        assert_eq!(a.flags, b.flags);
    }

    #[test]
    fn tinted_model_beats_fixed_body_on_tinted_data() {
        // Noisy pixels lit by a reddening light (diffuse tinted like the
        // highlights): the tinted model recovers the diffuse images to the
        // noise; the fixed-body model, whose samples then leave every
        // dichromatic plane, does worse. Both must stay usable.
        let frames = 24;
        let ks = reddening_sun(frames);
        let mut rng = Rng(53);
        let mut seqs = Vec::new();
        let mut truth = Vec::new();
        // Body colours well away from the light's (greyish ones are left
        // unseparated by either model, their highlights kept in the diffuse).
        let colours = [
            [0.7f32, 0.25, 0.1],
            [0.1, 0.6, 0.3],
            [0.2, 0.3, 0.8],
            [0.6, 0.55, 0.2],
        ];
        for i in 0..160 {
            let kd = colours[i % 4];
            let spec = [0.3, 0.9][(i / 4) % 2];
            let (m, d, _) = tinted_sequence(frames, kd, &ks, spec, 0.003, &mut rng);
            seqs.push(m);
            truth.push(d);
        }
        let w = seqs.len();
        let stack = to_stack(&seqs, frames);
        let rmse = |model: PerFrameModel| {
            let p = SeparationParams {
                per_frame: model,
                ..Default::default()
            };
            let r = run(&stack, frames, w, &ks, None, None, &p);
            let diff = r.diffuse.unwrap();
            let mut se = 0f64;
            for (x, d) in truth.iter().enumerate() {
                for f in 0..frames {
                    for c in 0..3 {
                        se += ((diff[(f * w + x) * 3 + c] - d[3 * f + c]) as f64).powi(2);
                    }
                }
            }
            (se / (w * frames * 3) as f64).sqrt()
        };
        let tinted = rmse(PerFrameModel::Tinted);
        let fixed = rmse(PerFrameModel::FixedBody);
        // Measured: tinted 0.0033 (the per-sample noise is 0.003: the split adds
        // little), fixed body 0.017.
        assert!(tinted < 0.004, "tinted diffuse RMSE {tinted}");
        assert!(
            3.0 * tinted < fixed,
            "tinted {tinted} vs fixed body {fixed}"
        );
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
