//! Per-pixel kernels of the outdoor sky stage (thesis Sec 6.3, EQ45-EQ47, and beyond).
//!
//! `solargonio.sky` chooses and fits the sky models; these kernels do the per-pixel,
//! per-frame work over the whole stack that NumPy would do with (F, H, W, ...) temporaries:
//!
//! * [`subtract_sky`]: evaluate a sky term frame by frame and subtract it from the stack in
//!   place, bounded by what light allows (`0 <= S <= I + 3 sigma`) or, for a second round, as
//!   a residual bounded by the first round's term.
//! * [`own_scale`]: the per-pixel visibility of the normal-dependent sky model from the
//!   pixel's own shadow frames (least squares, one robust pass).
//! * [`shadow_frames`]: which frames of each pixel are in attached or cast shadow of the sun.
//! * [`luminance_time_stats`]: per-pixel peak, mean and quantiles of the luminance over time.
//! * [`lit_colour_sums`]: per-pixel colour sums over clearly lit frames (the RGB albedo the
//!   normal-dependent sky needs).
//! * [`own_colour`]: the sky refinement's residual round and per-pixel sky colour.
//!
//! Layout: stacks are (F, P, 3) float32 with P = H W pixels, frame-major (the (F, H, W, 3)
//! C-contiguous convention); per-sample masks are (F, P); per-pixel maps (P) or (P, 3).
//! Normals are unit vectors in the OpenCV camera frame, sun vectors point toward the sun.

use crate::error::{KernelError, KernelResult};
use rayon::prelude::*;

pub mod own_colour;

/// Rec. 709 luminance weights (the Python side's `_LUMA`).
pub const LUMA: [f32; 3] = [0.2126, 0.7152, 0.0722];

/// Pixels per rayon task.
const CHUNK: usize = 4096;
/// Pixels per cache tile of [`subtract_sky`] (their prepared terms, ~110 bytes each, and the
/// first round's stay in L1/L2 while the tile is swept frame by frame).
const SUBTRACT_TILE: usize = 256;

fn invalid(msg: String) -> KernelError {
    KernelError::InvalidInput(msg)
}

fn check_len(name: &str, len: usize, expected: usize) -> KernelResult<()> {
    if len != expected {
        return Err(invalid(format!(
            "{name}: expected {expected} values, got {len}"
        )));
    }
    Ok(())
}

#[inline]
fn luminance(rgb: &[f32]) -> f32 {
    rgb[0] * LUMA[0] + rgb[1] * LUMA[1] + rgb[2] * LUMA[2]
}

/// Number of spherical-harmonic terms of `order` (0, 1 or 2): 1, 4 or 9.
pub fn sh_len(order: usize) -> KernelResult<usize> {
    match order {
        0 => Ok(1),
        1 => Ok(4),
        2 => Ok(9),
        _ => Err(invalid(format!(
            "order: spherical-harmonic order must be 0, 1 or 2, got {order}"
        ))),
    }
}

/// Unnormalised real spherical-harmonic basis of irradiance (the Python `sh_basis`):
/// `[1]`, then `[x, y, z]`, then `[xy, yz, xz, x^2 - y^2, 3 z^2 - 1]`.
#[inline]
pub fn sh_basis(n: [f64; 3], order: usize) -> [f64; 9] {
    let [x, y, z] = n;
    let mut out = [0.0; 9];
    out[0] = 1.0;
    if order >= 1 {
        out[1] = x;
        out[2] = y;
        out[3] = z;
    }
    if order >= 2 {
        out[4] = x * y;
        out[5] = y * z;
        out[6] = x * z;
        out[7] = x * x - y * y;
        out[8] = 3.0 * z * z - 1.0;
    }
    out
}

#[inline]
fn finite_or_zero(v: f64) -> f64 {
    if v.is_finite() {
        v
    } else {
        0.0
    }
}

/// The normal-dependent sky model evaluated at pixels:
/// `S(f, p, c) = albedo(p, c) scale(p) sum_k coeffs[f, k, c] Y_k(n_p)`.
#[derive(Clone, Copy)]
pub struct NormalSky<'a> {
    /// (P, 3) unit normals; NaN is read as 0 (as the Python side's `nan_to_num`).
    pub normals: &'a [f32],
    /// (P, 3) albedo per channel.
    pub albedo: &'a [f32],
    /// (P,) per-pixel multiplier, or None for 1.
    pub scale: Option<&'a [f32]>,
    /// (F, K, 3) irradiance coefficients per frame.
    pub coeffs: &'a [f32],
    /// Spherical-harmonic order (K = 1, 4 or 9).
    pub order: usize,
}

impl NormalSky<'_> {
    fn check(&self, frames: usize, pixels: usize) -> KernelResult<()> {
        let k = sh_len(self.order)?;
        check_len("normals", self.normals.len(), pixels * 3)?;
        check_len("albedo", self.albedo.len(), pixels * 3)?;
        if let Some(s) = self.scale {
            check_len("scale", s.len(), pixels)?;
        }
        check_len("coeffs", self.coeffs.len(), frames * k * 3)
    }

    /// What the model needs of pixel `p` for every frame: its basis and albedo x scale.
    #[inline]
    fn prepare(&self, p: usize) -> PixelBasis {
        let n = &self.normals[3 * p..3 * p + 3];
        let y = sh_basis(
            [
                finite_or_zero(n[0] as f64),
                finite_or_zero(n[1] as f64),
                finite_or_zero(n[2] as f64),
            ],
            self.order,
        );
        let scale = self.scale.map_or(1.0, |s| s[p] as f64);
        let a = &self.albedo[3 * p..3 * p + 3];
        PixelBasis {
            y,
            k: sh_len(self.order).unwrap_or(1),
            gain: [
                a[0] as f64 * scale,
                a[1] as f64 * scale,
                a[2] as f64 * scale,
            ],
        }
    }

    /// Sky at frame `f` of a prepared pixel (without NaN clean-up).
    #[inline]
    fn eval(&self, f: usize, px: &PixelBasis) -> [f64; 3] {
        let k = px.k;
        let co = &self.coeffs[f * k * 3..(f + 1) * k * 3];
        let mut irr = [0.0f64; 3];
        for j in 0..k {
            let yj = px.y[j];
            irr[0] += yj * co[3 * j] as f64;
            irr[1] += yj * co[3 * j + 1] as f64;
            irr[2] += yj * co[3 * j + 2] as f64;
        }
        [
            px.gain[0] * irr[0],
            px.gain[1] * irr[1],
            px.gain[2] * irr[2],
        ]
    }
}

impl NormalSky<'_> {
    /// Frame `f`'s coefficients as f64 (exact conversions), once per frame for
    /// [`NormalSky::eval_fast`].
    #[inline]
    fn frame_co(&self, f: usize) -> [f64; 27] {
        let k = sh_len(self.order).unwrap_or(1);
        let mut co = [0.0f64; 27];
        for (dst, &src) in co.iter_mut().zip(&self.coeffs[f * k * 3..(f + 1) * k * 3]) {
            *dst = src as f64;
        }
        co
    }

    /// [`NormalSky::eval`] with the frame's coefficients at hand: the same arithmetic in the
    /// same order (the same bits), the sum unrolled for the pixel's K.
    #[inline]
    fn eval_fast(co: &[f64; 27], px: &PixelBasis) -> [f64; 3] {
        match px.k {
            1 => model_sum::<1>(px, co),
            4 => model_sum::<4>(px, co),
            _ => model_sum::<9>(px, co),
        }
    }
}

/// One pixel's spherical-harmonic basis and albedo x scale (see `NormalSky::prepare`).
#[derive(Clone, Copy)]
struct PixelBasis {
    y: [f64; 9],
    k: usize,
    gain: [f64; 3],
}

/// One pixel of a [`SkyField`] ready for evaluation at every frame.
#[derive(Clone, Copy)]
enum PixelSky {
    Model(PixelBasis),
    Term([f32; 3]),
}

/// A sky term over the stack: `profile[f] * term[p]` channel-wise, replaced by a
/// [`NormalSky`] at the pixels where `use_model` is true (the Python `SkyEstimate`).
#[derive(Clone, Copy)]
pub struct SkyField<'a> {
    /// F.
    pub frames: usize,
    /// P = H W.
    pub pixels: usize,
    /// (F, 3) sky intensity profile.
    pub profile: &'a [f32],
    /// (P, 3) day-mean sky term; NaN is read as 0.
    pub term: &'a [f32],
    /// The normal-dependent model and the (P,) pixels that take it.
    pub model: Option<(NormalSky<'a>, &'a [bool])>,
}

impl SkyField<'_> {
    /// Check every slice's length against F and P.
    pub fn check(&self) -> KernelResult<()> {
        check_len("profile", self.profile.len(), self.frames * 3)?;
        check_len("term", self.term.len(), self.pixels * 3)?;
        if let Some((m, use_model)) = &self.model {
            m.check(self.frames, self.pixels)?;
            check_len("use_model", use_model.len(), self.pixels)?;
        }
        Ok(())
    }

    #[inline]
    fn prepare(&self, p: usize) -> PixelSky {
        if let Some((m, use_model)) = &self.model {
            if use_model[p] {
                return PixelSky::Model(m.prepare(p));
            }
        }
        let t = &self.term[3 * p..3 * p + 3];
        let clean = |v: f32| if v.is_finite() { v } else { 0.0 };
        PixelSky::Term([clean(t[0]), clean(t[1]), clean(t[2])])
    }

    #[inline]
    fn value_prepared(&self, f: usize, px: &PixelSky) -> [f32; 3] {
        match px {
            PixelSky::Model(b) => {
                let m = &self.model.as_ref().expect("model pixel without a model").0;
                let v = m.eval(f, b);
                [
                    finite_or_zero(v[0]) as f32,
                    finite_or_zero(v[1]) as f32,
                    finite_or_zero(v[2]) as f32,
                ]
            }
            PixelSky::Term(t) => {
                let pr = &self.profile[3 * f..3 * f + 3];
                [t[0] * pr[0], t[1] * pr[1], t[2] * pr[2]]
            }
        }
    }

    /// Sky at frame `f`, pixel `p` [frame units]; 0 where unknown (never NaN).
    #[inline]
    pub fn value(&self, f: usize, p: usize) -> [f32; 3] {
        self.value_prepared(f, &self.prepare(p))
    }

    /// What [`SkyField::value_prepared`] reads of frame `f`, once per frame: the profile and
    /// the model's coefficients as f64 (exact conversions).
    #[inline]
    fn frame_terms(&self, f: usize) -> FrameTerms {
        let co = match &self.model {
            Some((m, _)) => m.frame_co(f),
            None => [0.0; 27],
        };
        let pr = &self.profile[3 * f..3 * f + 3];
        FrameTerms {
            co,
            profile: [pr[0], pr[1], pr[2]],
        }
    }

    /// [`SkyField::value_prepared`] with the frame's terms at hand (the same arithmetic in the
    /// same order, so the same bits; the sums unrolled for the model's K).
    #[inline]
    fn value_fast(&self, ft: &FrameTerms, px: &PixelSky) -> [f32; 3] {
        match px {
            PixelSky::Model(b) => {
                let v = NormalSky::eval_fast(&ft.co, b);
                [
                    finite_or_zero(v[0]) as f32,
                    finite_or_zero(v[1]) as f32,
                    finite_or_zero(v[2]) as f32,
                ]
            }
            PixelSky::Term(t) => {
                let pr = &ft.profile;
                [t[0] * pr[0], t[1] * pr[1], t[2] * pr[2]]
            }
        }
    }
}

/// One frame's profile and model coefficients (f64) for [`SkyField::value_fast`].
struct FrameTerms {
    co: [f64; 27],
    profile: [f32; 3],
}

/// `NormalSky::eval` with K fixed at compile time: `gain * sum_j y_j co_j`, j ascending.
#[inline(always)]
fn model_sum<const K: usize>(b: &PixelBasis, co: &[f64; 27]) -> [f64; 3] {
    let mut irr = [0.0f64; 3];
    for j in 0..K {
        let yj = b.y[j];
        irr[0] += yj * co[3 * j];
        irr[1] += yj * co[3 * j + 1];
        irr[2] += yj * co[3 * j + 2];
    }
    [b.gain[0] * irr[0], b.gain[1] * irr[1], b.gain[2] * irr[2]]
}

/// How [`subtract_sky`] bounds the term it removes.
#[derive(Clone, Copy)]
pub enum SkyBound<'a> {
    /// `0 <= S <= max(I + 3 sigma, 0)`: the sun only adds light, so no pixel holds more sky
    /// than it shows (the Python `SkyEstimate.bounded_frame_term`).
    Light,
    /// A second-round residual: `-S1 - 3 sigma <= S <= max(I, 0) + 3 sigma`, S1 the first
    /// round's term (never remove less than nothing, never more than the pixel shows).
    Residual(&'a SkyField<'a>),
}

/// Subtract `sky` from `frames` (F, P, 3) in place, frame by frame, bounded by `bound`;
/// the same term is subtracted from `extra` (e.g. the diffuse component) when given.
///
/// `noise_sigma` is the frames' noise level [frame units].
pub fn subtract_sky(
    frames: &mut [f32],
    extra: Option<&mut [f32]>,
    sky: &SkyField,
    bound: SkyBound,
    noise_sigma: f32,
) -> KernelResult<()> {
    sky.check()?;
    let (nf, np) = (sky.frames, sky.pixels);
    check_len("frames", frames.len(), nf * np * 3)?;
    if let Some(e) = extra.as_deref() {
        check_len("extra", e.len(), nf * np * 3)?;
    }
    if let SkyBound::Residual(prev) = bound {
        prev.check()?;
        if prev.frames != nf || prev.pixels != np {
            return Err(invalid(format!(
                "previous sky: expected {nf} frames of {np} pixels, got {} of {}",
                prev.frames, prev.pixels
            )));
        }
    }
    let three_sigma = 3.0 * noise_sigma;
    // Pixel chunks across all frames, so that each pixel's basis is computed once: gather
    // the chunk's slice of every frame (disjoint borrows of the stack).
    let nchunks = np.div_ceil(CHUNK);
    let mut chunks: Vec<Vec<&mut [f32]>> = (0..nchunks).map(|_| Vec::with_capacity(nf)).collect();
    for fr in frames.chunks_mut(np * 3) {
        for (k, c) in fr.chunks_mut(CHUNK * 3).enumerate() {
            chunks[k].push(c);
        }
    }
    let mut extra_chunks: Vec<Vec<&mut [f32]>> = (0..nchunks).map(|_| Vec::new()).collect();
    if let Some(e) = extra {
        for fr in e.chunks_mut(np * 3) {
            for (k, c) in fr.chunks_mut(CHUNK * 3).enumerate() {
                extra_chunks[k].push(c);
            }
        }
    }
    chunks
        .into_par_iter()
        .zip(extra_chunks.into_par_iter())
        .enumerate()
        .for_each(|(k, (mut frs, mut exs))| {
            let p0 = k * CHUNK;
            let len = frs.first().map_or(0, |c| c.len() / 3);
            // Tiles of the chunk: each pixel's basis once, then frame by frame over the tile
            // (streaming access), the prepared tile small enough to stay in cache across the
            // frames (a whole chunk's, ~0.9 MB with the first round's, did not).
            for t0 in (0..len).step_by(SUBTRACT_TILE) {
                let t1 = (t0 + SUBTRACT_TILE).min(len);
                let px: Vec<PixelSky> = (p0 + t0..p0 + t1).map(|p| sky.prepare(p)).collect();
                let prev: Option<(&SkyField, Vec<PixelSky>)> = match bound {
                    SkyBound::Residual(s1) => {
                        Some((s1, (p0 + t0..p0 + t1).map(|p| s1.prepare(p)).collect()))
                    }
                    SkyBound::Light => None,
                };
                for (f, fr) in frs.iter_mut().enumerate() {
                    let mut ex = exs.get_mut(f);
                    let ft = sky.frame_terms(f);
                    let ft1 = prev.as_ref().map(|(s1, _)| s1.frame_terms(f));
                    for i in t0..t1 {
                        let t = sky.value_fast(&ft, &px[i - t0]);
                        let s1 = prev
                            .as_ref()
                            .zip(ft1.as_ref())
                            .map(|((s1, pp), ft1)| s1.value_fast(ft1, &pp[i - t0]));
                        let v = &mut fr[3 * i..3 * i + 3];
                        for c in 0..3 {
                            let tc = match s1 {
                                None => t[c].max(0.0).min((v[c] + three_sigma).max(0.0)),
                                Some(s1) => t[c]
                                    .max(-s1[c] - three_sigma)
                                    .min(v[c].max(0.0) + three_sigma),
                            };
                            v[c] -= tc;
                            if let Some(e) = ex.as_deref_mut() {
                                e[3 * i + c] -= tc;
                            }
                        }
                    }
                }
            }
        });
    Ok(())
}

/// Median of `v` (reordered), the mean of the two middle values for an even count
/// (numpy's `median`); NaN for an empty slice.
fn median(v: &mut [f64]) -> f64 {
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    let (_, hi, _) = v.select_nth_unstable_by(n / 2, |a, b| a.total_cmp(b));
    let hi = *hi;
    if n % 2 == 1 {
        return hi;
    }
    let lo = v[..n / 2].iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (lo + hi) / 2.0
}

/// `1.4826 MAD` of the finite values (the Python `_robust_sigma`); 0 when none is finite.
pub fn robust_sigma(values: &[f64]) -> f64 {
    robust_sigma_owned(values.to_vec())
}

/// [`robust_sigma`] reusing the buffer (no copy of millions of residuals).
fn robust_sigma_owned(mut v: Vec<f64>) -> f64 {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return 0.0;
    }
    let med = median(&mut v);
    for x in v.iter_mut() {
        *x = (*x - med).abs();
    }
    1.4826 * median(&mut v)
}

/// Solve the small dense system `a x = b` (n x n row-major, n <= 9) by Gaussian
/// elimination with partial pivoting (LAPACK's gesv, as numpy's `linalg.solve`);
/// None when singular.
fn solve_small(a: &mut [f64], b: &mut [f64], n: usize) -> Option<()> {
    for col in 0..n {
        let piv = (col..n)
            .max_by(|&i, &j| a[i * n + col].abs().total_cmp(&a[j * n + col].abs()))
            .unwrap_or(col);
        let pivot = a[piv * n + col].abs();
        if pivot.is_nan() || pivot == 0.0 {
            return None;
        }
        if piv != col {
            for k in 0..n {
                a.swap(piv * n + k, col * n + k);
            }
            b.swap(piv, col);
        }
        let d = a[col * n + col];
        for row in col + 1..n {
            let factor = a[row * n + col] / d;
            if factor != 0.0 {
                for k in col..n {
                    a[row * n + k] -= factor * a[col * n + k];
                }
                b[row] -= factor * b[col];
            }
        }
    }
    for col in (0..n).rev() {
        let mut s = b[col];
        for k in col + 1..n {
            s -= a[col * n + k] * b[k];
        }
        b[col] = s / a[col * n + col];
    }
    b.iter().all(|v| v.is_finite()).then_some(())
}

/// Tukey biweight of residual `r` at robust scale `scale` (c = 4.685, the Python `_tukey`).
#[inline]
fn tukey(r: f64, scale: f64) -> f64 {
    let u = r / (scale * 4.685).max(1e-12);
    if u.abs() < 1.0 {
        let t = 1.0 - u * u;
        t * t
    } else {
        0.0
    }
}

/// Shadow samples for [`fit_normal_sky`]: N samples, frame-major (`frame` sorted).
pub struct SkySamples<'a> {
    /// (N, 3) observed colour of each sample [frame units].
    pub colour: &'a [f64],
    /// (N, 3) albedo of the sample's pixel, times its scale (visibility) when given.
    pub albedo: &'a [f64],
    /// (N, 3) unit normal of the sample's pixel (camera frame).
    pub normals: &'a [f64],
    /// (N,) frame index, non-decreasing.
    pub frame: &'a [usize],
}

/// Result of [`fit_normal_sky`].
pub struct NormalSkyFit {
    /// (F, K, 3) per-frame irradiance coefficients per channel.
    pub coeffs: Vec<f64>,
    /// Robust RMS (1.4826 MAD) of all channels' residuals [frame units].
    pub residual_rms: f64,
}

/// The numeric core of the Python `fit_normal_sky_model`: per channel, (1) a day-constant
/// environment `G` times the sky `profile` (F, 3) by least squares over every sample, with
/// three robust passes (Tukey weights at the MAD scale); (2) per frame, ridge regression of
/// that frame's samples (same weights) toward `profile[f] G` with weight
/// `ridge * mean(albedo^2)`. `order` 0, 1 or 2 (K = 1, 4, 9). The same arithmetic as the
/// Python it replaces (numpy medians, pivoted solves), up to summation order.
pub fn fit_normal_sky(
    samples: &SkySamples<'_>,
    profile: &[f64],
    frames: usize,
    order: usize,
    ridge: f64,
) -> KernelResult<NormalSkyFit> {
    let k = sh_len(order)?;
    let n = samples.frame.len();
    check_len("colour", samples.colour.len(), n * 3)?;
    check_len("albedo", samples.albedo.len(), n * 3)?;
    check_len("normals", samples.normals.len(), n * 3)?;
    check_len("profile", profile.len(), frames * 3)?;
    if samples.frame.iter().any(|&f| f >= frames) {
        return Err(invalid("frame: index beyond the frame count".into()));
    }
    if samples.frame.windows(2).any(|w| w[0] > w[1]) {
        return Err(invalid(
            "frame: samples must be frame-major (sorted)".into(),
        ));
    }
    // Basis rows once for all channels.
    let basis: Vec<[f64; 9]> = (0..n)
        .map(|i| {
            let q = &samples.normals[i * 3..i * 3 + 3];
            sh_basis([q[0], q[1], q[2]], order)
        })
        .collect();
    let mut bounds = vec![0usize; frames + 1];
    {
        let mut i = 0;
        for (f, b) in bounds.iter_mut().enumerate().skip(1) {
            while i < n && samples.frame[i] < f {
                i += 1;
            }
            *b = i;
        }
        bounds[frames] = n;
    }
    let fit = SkyChannelFit {
        samples,
        profile,
        basis: &basis,
        bounds: &bounds,
        frames,
        ridge,
    };
    // K as a constant: the normal equations in fixed-size arrays, the loops unrolled (the same
    // operations in the same order as with K at run time: the same bits).
    let per_channel: Vec<(Vec<f64>, Vec<f64>)> = (0..3)
        .into_par_iter()
        .map(|c| match k {
            1 => fit.channel::<1>(c),
            4 => fit.channel::<4>(c),
            _ => fit.channel::<9>(c),
        })
        .collect();
    let mut coeffs = vec![0.0; frames * k * 3];
    for (c, (cf, _)) in per_channel.iter().enumerate() {
        for f in 0..frames {
            for j in 0..k {
                coeffs[(f * k + j) * 3 + c] = cf[f * k + j];
            }
        }
    }
    let all: Vec<f64> = per_channel.into_iter().flat_map(|(_, r)| r).collect();
    Ok(NormalSkyFit {
        coeffs,
        residual_rms: robust_sigma_owned(all),
    })
}

/// One channel of [`fit_normal_sky`] (its samples' basis rows and frame bounds made once).
struct SkyChannelFit<'a> {
    samples: &'a SkySamples<'a>,
    profile: &'a [f64],
    basis: &'a [[f64; 9]],
    bounds: &'a [usize],
    frames: usize,
    ridge: f64,
}

impl SkyChannelFit<'_> {
    /// Channel `c`'s per-frame coefficients (F, K) and residuals (N,).
    fn channel<const K: usize>(&self, c: usize) -> (Vec<f64>, Vec<f64>) {
        let (samples, profile, basis) = (self.samples, self.profile, self.basis);
        let n = samples.frame.len();
        let y: Vec<f64> = (0..n).map(|i| samples.colour[i * 3 + c]).collect();
        let w_alb: Vec<f64> = (0..n).map(|i| samples.albedo[i * 3 + c]).collect();
        // Row i of A is w_alb[i] * Y_i; of A1, that times profile[frame_i, c].
        let a1 = |i: usize, j: usize| w_alb[i] * basis[i][j] * profile[samples.frame[i] * 3 + c];
        let mut wts = vec![1.0; n];
        let mut g = vec![0.0; K];
        let mut r = vec![0.0; n];
        for _ in 0..3 {
            let mut lhs = [[0.0; K]; K];
            let mut rhs = [0.0; K];
            for i in 0..n {
                let wi = wts[i];
                if wi == 0.0 {
                    continue;
                }
                let row: [f64; K] = std::array::from_fn(|j| a1(i, j));
                for p in 0..K {
                    let wp = wi * row[p];
                    for q in 0..K {
                        lhs[p][q] += wp * row[q];
                    }
                    rhs[p] += wp * y[i];
                }
            }
            let tr: f64 = (0..K).map(|p| lhs[p][p]).sum();
            for (p, row) in lhs.iter_mut().enumerate() {
                row[p] += 1e-12 * tr;
            }
            if solve_small(lhs.as_flattened_mut(), &mut rhs, K).is_none() {
                rhs.iter_mut().for_each(|v| *v = f64::NAN);
            }
            g = rhs.to_vec();
            for i in 0..n {
                r[i] = y[i] - (0..K).map(|j| a1(i, j) * g[j]).sum::<f64>();
            }
            let s = robust_sigma(&r);
            if s.is_nan() || s <= 0.0 {
                break;
            }
            for i in 0..n {
                wts[i] = tukey(r[i], s);
            }
        }
        let lam = self.ridge * w_alb.iter().map(|v| v * v).sum::<f64>() / n.max(1) as f64;
        let mut coeffs = vec![0.0; self.frames * K];
        let mut res = vec![0.0; n];
        for f in 0..self.frames {
            let prior: [f64; K] = std::array::from_fn(|j| profile[f * 3 + c] * g[j]);
            let (lo, hi) = (self.bounds[f], self.bounds[f + 1]);
            if lo == hi {
                coeffs[f * K..(f + 1) * K].copy_from_slice(&prior);
                continue;
            }
            let mut lhs = [[0.0; K]; K];
            let mut rhs = [0.0; K];
            for i in lo..hi {
                let row: [f64; K] = std::array::from_fn(|j| w_alb[i] * basis[i][j]);
                for p in 0..K {
                    let wp = wts[i] * row[p];
                    for q in 0..K {
                        lhs[p][q] += wp * row[q];
                    }
                    rhs[p] += wp * y[i];
                }
            }
            for p in 0..K {
                lhs[p][p] += lam;
                rhs[p] += lam * prior[p];
            }
            if solve_small(lhs.as_flattened_mut(), &mut rhs, K).is_none() {
                rhs.iter_mut().for_each(|v| *v = f64::NAN);
            }
            for i in lo..hi {
                let pred: f64 = (0..K).map(|j| w_alb[i] * basis[i][j] * rhs[j]).sum();
                res[i] = y[i] - pred;
            }
            coeffs[f * K..(f + 1) * K].copy_from_slice(&rhs);
        }
        (coeffs, res)
    }
}

/// Per-pixel multiplier of a [`NormalSky`] (its own `scale` ignored) from the pixel's own
/// shadow samples: `scale = sum I P / sum P^2` over the pixel's samples and channels, P the
/// model's prediction. One robust pass drops samples whose channel-summed residual is beyond
/// 3 sigma (sigma the MAD of all samples' residuals), then the fit is repeated; a pixel
/// whose first pass an outlier ruined loses every sample there and gets no scale.
///
/// `frames` (F, P, 3), `obs` (F, P) the samples to use. Returns (P,) in [0, 3]; NaN where the
/// pixel has fewer than `min_frames` samples or no prediction (the Python `_own_scale`).
pub fn own_scale(
    frames: &[f32],
    obs: &[bool],
    nframes: usize,
    npixels: usize,
    model: &NormalSky,
    min_frames: usize,
) -> KernelResult<Vec<f64>> {
    let model = NormalSky {
        scale: None,
        ..*model
    };
    model.check(nframes, npixels)?;
    check_len("frames", frames.len(), nframes * npixels * 3)?;
    check_len("obs", obs.len(), nframes * npixels)?;
    let ranges = chunk_ranges(npixels);
    // One chunk's fit over its pixels' samples, frame by frame (streaming access): all
    // samples, or with `keep = (first-pass scales, limit)` those whose residual is within it.
    let fit = |p0: usize, len: usize, keep: Option<(&[f64], f64)>| -> Vec<f64> {
        let basis: Vec<PixelBasis> = (p0..p0 + len).map(|p| model.prepare(p)).collect();
        let mut num = vec![0.0f64; len];
        let mut den = vec![0.0f64; len];
        let mut cnt = vec![0usize; len];
        for f in 0..nframes {
            let ob = &obs[f * npixels + p0..f * npixels + p0 + len];
            let co = model.frame_co(f);
            for i in (0..len).filter(|&i| ob[i]) {
                let pred = NormalSky::eval_fast(&co, &basis[i]);
                let q = (f * npixels + p0 + i) * 3;
                let px = &frames[q..q + 3];
                if let Some((first, limit)) = keep {
                    let r: f64 = (0..3).map(|c| px[c] as f64 - first[p0 + i] * pred[c]).sum();
                    // Kept when |r| <= limit; NaN (no first-pass scale) never is.
                    let kept = matches!(
                        r.abs().partial_cmp(&limit),
                        Some(std::cmp::Ordering::Less | std::cmp::Ordering::Equal)
                    );
                    if !kept {
                        continue;
                    }
                }
                num[i] += (0..3).map(|c| px[c] as f64 * pred[c]).sum::<f64>();
                den[i] += pred.iter().map(|v| v * v).sum::<f64>();
                cnt[i] += 1;
            }
        }
        (0..len)
            .map(|i| {
                if den[i] > 0.0 && cnt[i] >= min_frames {
                    num[i] / den[i]
                } else {
                    f64::NAN
                }
            })
            .collect()
    };
    // The first fit and the residuals of every sample at its pixel's first-pass scale (for one
    // global sigma) in one traversal of each chunk, its samples' predictions kept for the
    // residuals: the same values as a second pass over the stack (`own_scale_two_pass` in the
    // tests), 1 MP: one read of the frames fewer per call.
    let parts: Vec<(Vec<f64>, Vec<f64>)> = ranges
        .par_iter()
        .map(|&(p0, len)| {
            let basis: Vec<PixelBasis> = (p0..p0 + len).map(|p| model.prepare(p)).collect();
            let mut num = vec![0.0f64; len];
            let mut den = vec![0.0f64; len];
            let mut cnt = vec![0usize; len];
            let mut seen: Vec<(u32, [f64; 3], [f32; 3])> = Vec::new();
            for f in 0..nframes {
                let ob = &obs[f * npixels + p0..f * npixels + p0 + len];
                let co = model.frame_co(f);
                for i in (0..len).filter(|&i| ob[i]) {
                    let pred = NormalSky::eval_fast(&co, &basis[i]);
                    let q = (f * npixels + p0 + i) * 3;
                    let px = [frames[q], frames[q + 1], frames[q + 2]];
                    num[i] += (0..3).map(|c| px[c] as f64 * pred[c]).sum::<f64>();
                    den[i] += pred.iter().map(|v| v * v).sum::<f64>();
                    cnt[i] += 1;
                    seen.push((i as u32, pred, px));
                }
            }
            let first: Vec<f64> = (0..len)
                .map(|i| {
                    if den[i] > 0.0 && cnt[i] >= min_frames {
                        num[i] / den[i]
                    } else {
                        f64::NAN
                    }
                })
                .collect();
            let residuals = seen
                .iter()
                .map(|&(i, pred, px)| {
                    (0..3)
                        .map(|c| px[c] as f64 - first[i as usize] * pred[c])
                        .sum::<f64>()
                })
                .collect();
            (first, residuals)
        })
        .collect();
    let mut first = Vec::with_capacity(npixels);
    let mut residuals = Vec::with_capacity(parts.iter().map(|(_, r)| r.len()).sum());
    for (f, r) in parts {
        first.extend_from_slice(&f);
        residuals.extend_from_slice(&r);
    }
    if residuals.is_empty() {
        return Ok(vec![f64::NAN; npixels]);
    }
    let limit = 3.0 * robust_sigma_owned(residuals).max(1e-12);
    Ok(ranges
        .par_iter()
        .flat_map_iter(|&(p0, len)| fit(p0, len, Some((&first, limit))))
        .map(|v| v.clamp(0.0, 3.0))
        .collect())
}

/// `(start, length)` of the pixel chunks of `npixels`.
fn chunk_ranges(npixels: usize) -> Vec<(usize, usize)> {
    (0..npixels)
        .step_by(CHUNK)
        .map(|p0| (p0, CHUNK.min(npixels - p0)))
        .collect()
}

/// Expected sky luminance per sample for [`shadow_frames`].
#[derive(Clone, Copy)]
pub enum SkyLuminance<'a> {
    /// No sky in the frames.
    None,
    /// (F, P) values.
    Dense(&'a [f32]),
    /// `sum_j u[f, j] v[p, j]` with u (F, J) and v (P, J): a low-rank model (e.g. an
    /// isotropic sky plus ground bounce) without an (F, P) array.
    Factors {
        /// (F, J).
        u: &'a [f32],
        /// (P, J).
        v: &'a [f32],
        /// J.
        rank: usize,
    },
}

impl SkyLuminance<'_> {
    #[inline]
    fn at(&self, f: usize, p: usize, npixels: usize) -> Option<f32> {
        match self {
            SkyLuminance::None => None,
            SkyLuminance::Dense(d) => Some(d[f * npixels + p]),
            SkyLuminance::Factors { u, v, rank } => {
                let mut s = 0.0f32;
                for j in 0..*rank {
                    s += u[f * rank + j] * v[p * rank + j];
                }
                Some(s)
            }
        }
    }
}

/// Inputs of [`shadow_frames`].
pub struct ShadowInputs<'a> {
    /// F.
    pub frames_n: usize,
    /// P.
    pub pixels: usize,
    /// (P, 3) unit normals (NaN read as 0; such pixels should be out of `consider`).
    pub normals: &'a [f32],
    /// (F, 3) unit vectors toward the sun.
    pub sun: &'a [f32],
    /// (P,) pixels to consider.
    pub consider: &'a [bool],
    /// (P,) sine of the attached-shadow margin below the terminator.
    pub margin_sin: &'a [f32],
    /// (F, P, 3) observed radiance, for the sky bound and the cast-shadow test.
    pub frames: Option<&'a [f32]>,
    /// (P,) sun-diffuse luminance albedo (luminance = albedo E[f] n.s), for cast shadows.
    pub albedo: Option<&'a [f32]>,
    /// (F,) sun irradiance per frame.
    pub irradiance: &'a [f32],
    /// Sky still in `frames`.
    pub sky: SkyLuminance<'a>,
    /// (F, P) clipped samples (never shadow frames).
    pub saturated: Option<&'a [bool]>,
    /// Noise level of the frames [frame units].
    pub noise: f32,
    /// A shadow sample brighter than this many times the expected sky (+ 3 noise) is lit.
    pub max_over_sky: f32,
    /// Observed / predicted luminance under which a lit frame is a cast shadow.
    pub cast_ratio: f32,
    /// Smallest `n . s` at which a cast shadow is tested.
    pub min_lit_cos: f32,
}

/// Frames of each pixel in attached or cast shadow of the sun, (F, P) (the Python
/// `solargonio.sky.shadow_frames`).
///
/// Attached: `n . s < -margin_sin[p]`, and with a sky and frames, the observed luminance at
/// most `max_over_sky` times the expected sky plus 3 noise. Cast (with frames and albedo):
/// `n . s >= min_lit_cos` while the sky-free luminance is below `cast_ratio` of the predicted
/// sun-diffuse luminance. Clipped samples never count.
pub fn shadow_frames(inp: &ShadowInputs) -> KernelResult<Vec<bool>> {
    let (nf, np) = (inp.frames_n, inp.pixels);
    check_len("normals", inp.normals.len(), np * 3)?;
    check_len("sun", inp.sun.len(), nf * 3)?;
    check_len("consider", inp.consider.len(), np)?;
    check_len("margin_sin", inp.margin_sin.len(), np)?;
    check_len("irradiance", inp.irradiance.len(), nf)?;
    if let Some(fr) = inp.frames {
        check_len("frames", fr.len(), nf * np * 3)?;
    }
    if let Some(a) = inp.albedo {
        check_len("albedo", a.len(), np)?;
    }
    if let Some(s) = inp.saturated {
        check_len("saturated", s.len(), nf * np)?;
    }
    match inp.sky {
        SkyLuminance::None => {}
        SkyLuminance::Dense(d) => check_len("sky_luminance", d.len(), nf * np)?,
        SkyLuminance::Factors { u, v, rank } => {
            check_len("sky factors u", u.len(), nf * rank)?;
            check_len("sky factors v", v.len(), np * rank)?;
        }
    }
    let mut out = vec![false; nf * np];
    let three_noise = 3.0 * inp.noise;
    for f in 0..nf {
        let s = &inp.sun[3 * f..3 * f + 3];
        let e = inp.irradiance[f];
        out[f * np..(f + 1) * np]
            .par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(k, chunk)| {
                for (i, o) in chunk.iter_mut().enumerate() {
                    let p = k * CHUNK + i;
                    if !inp.consider[p] {
                        continue;
                    }
                    if let Some(sat) = inp.saturated {
                        if sat[f * np + p] {
                            continue;
                        }
                    }
                    let n = &inp.normals[3 * p..3 * p + 3];
                    let nz = |v: f32| if v.is_nan() { 0.0 } else { v };
                    let cos = s[0] * nz(n[0]) + s[1] * nz(n[1]) + s[2] * nz(n[2]);
                    let lum = inp
                        .frames
                        .map(|fr| luminance(&fr[(f * np + p) * 3..(f * np + p) * 3 + 3]));
                    let sky = inp.sky.at(f, p, np);
                    let mut shadow = cos < -inp.margin_sin[p];
                    if let (Some(l), Some(sk)) = (lum, sky) {
                        // NaN sky (unknown albedo) is no evidence of shadow, as in NumPy.
                        let sk = if sk.is_nan() { sk } else { sk.max(0.0) };
                        shadow &= l <= inp.max_over_sky * sk + three_noise;
                    }
                    if let (Some(l), Some(alb)) = (lum, inp.albedo) {
                        let pred = alb[p] * e * cos.max(0.0);
                        let l = l - sky.unwrap_or(0.0);
                        if cos >= inp.min_lit_cos && pred.is_finite() && l < inp.cast_ratio * pred {
                            shadow = true;
                        }
                    }
                    *o = shadow;
                }
            });
    }
    Ok(out)
}

/// Pixels per tile of `luminance_time_stats`: a tile's keys (F x 256 x 4 bytes, 24 KiB at 24
/// frames) stay in the L1 cache through the sorting network.
const TIME_STATS_TILE: usize = 256;

/// `f32::total_cmp`'s order as an `i32` key (and back: the map is its own inverse): sorting
/// the keys sorts the values by `total_cmp`, with branchless integer min / max.
#[inline(always)]
fn total_order_key(v: f32) -> i32 {
    let b = v.to_bits() as i32;
    b ^ (((b >> 31) as u32) >> 1) as i32
}

#[inline(always)]
fn from_total_order_key(k: i32) -> f32 {
    f32::from_bits((k ^ (((k >> 31) as u32) >> 1) as i32) as u32)
}

/// Compare-exchange pairs `(a, b)`, `a < b`, of Batcher's odd-even merge sort for `n`
/// elements (any `n`): applied in order, each putting the smaller at `a`, they sort.
pub(crate) fn sorting_network(n: usize) -> Vec<(usize, usize)> {
    let mut pairs = Vec::new();
    let mut p = 1;
    while p < n {
        let mut k = p;
        while k >= 1 {
            let mut j = k % p;
            while j + k < n {
                for i in 0..k.min(n - j - k) {
                    if (i + j) / (2 * p) == (i + j + k) / (2 * p) {
                        pairs.push((i + j, i + j + k));
                    }
                }
                j += 2 * k;
            }
            k /= 2;
        }
        p *= 2;
    }
    pairs
}

/// numpy's `median` of float32 values (no NaN): the middle order statistic, or for an even
/// count the float32 mean of the two middle ones, `(lo + hi) / 2`.
fn median_f32(v: &mut [f32]) -> f32 {
    let n = v.len();
    let (_, hi, _) = v.select_nth_unstable_by(n / 2, |a, b| a.total_cmp(b));
    let hi = *hi;
    if n % 2 == 1 {
        return hi;
    }
    let lo = v[..n / 2].iter().copied().fold(f32::NEG_INFINITY, f32::max);
    (lo + hi) / 2.0
}

/// The noise level's core (the Python `sky._noise_sigma`): over `images` luminance images
/// (K, H, W) the horizontal neighbour differences `y[r, c + 1] - y[r, c]` where `mask` holds at
/// both pixels, the finite ones; returns their median absolute deviation
/// `median(|d - median(d)|)` as numpy computes it in float32 (selection instead of numpy's
/// partition of copies: the same order statistics, the same bits), None when no difference
/// is finite.
pub fn horizontal_difference_mad(
    lum: &[f32],
    images: usize,
    height: usize,
    width: usize,
    mask: &[bool],
) -> KernelResult<Option<f32>> {
    check_len("luminance", lum.len(), images * height * width)?;
    check_len("mask", mask.len(), height * width)?;
    let mut d: Vec<f32> = Vec::new();
    for img in lum.chunks_exact((height * width).max(1)).take(images) {
        for (row, m) in img
            .chunks_exact(width.max(1))
            .zip(mask.chunks_exact(width.max(1)))
        {
            for c in 0..width.saturating_sub(1) {
                if m[c] && m[c + 1] {
                    let v = row[c + 1] - row[c];
                    if v.is_finite() {
                        d.push(v);
                    }
                }
            }
        }
    }
    if d.is_empty() {
        return Ok(None);
    }
    let med = median_f32(&mut d);
    d.iter_mut().for_each(|x| *x = (*x - med).abs());
    Ok(Some(median_f32(&mut d)))
}

/// Per-pixel luminance statistics over time of a stack (F, P, 3): `(peak, mean, quantiles)`
/// with quantiles (P, Q) by numpy's default linear interpolation between order statistics.
///
/// Pixels go through in tiles of `TIME_STATS_TILE`, frame-major (the frames' rows are read
/// in order), and each tile's sequences are sorted at once by a sorting network on
/// `total_cmp` keys, one compare-exchange over the whole tile at a time (vector code):
/// the same order statistics as sorting each pixel's sequence (1 MP x 24: a pdqsort per pixel
/// was most of the kernel's time). The mean sums in frame order as before, so every output
/// is the same bits (`time_stats_match_the_per_pixel_sort_bitwise`) but where a sample is NaN:
/// it sorts last here (numpy's order), whatever sign the arithmetic gave it.
pub fn luminance_time_stats(
    frames: &[f32],
    nframes: usize,
    npixels: usize,
    quantiles: &[f64],
) -> KernelResult<(Vec<f32>, Vec<f32>, Vec<f32>)> {
    check_len("frames", frames.len(), nframes * npixels * 3)?;
    if nframes == 0 {
        return Err(invalid("frames: need at least one frame".into()));
    }
    if let Some(q) = quantiles.iter().find(|q| !(0.0..=1.0).contains(*q)) {
        return Err(invalid(format!("quantiles: must be in [0, 1], got {q}")));
    }
    let nq = quantiles.len();
    let network = sorting_network(nframes);
    let mut peak = vec![0.0f32; npixels];
    let mut mean = vec![0.0f32; npixels];
    let mut qout = vec![0.0f32; npixels * nq];
    const T: usize = TIME_STATS_TILE;
    peak.par_chunks_mut(CHUNK)
        .zip(mean.par_chunks_mut(CHUNK))
        .zip(qout.par_chunks_mut(CHUNK * nq.max(1)))
        .enumerate()
        .for_each(|(k, ((pk, mn), qo))| {
            let (p0, len) = (k * CHUNK, pk.len());
            // keys[f * T + i]: frame f of the tile's pixel i
            let mut keys = vec![0i32; nframes * T];
            let mut sums = [0.0f64; T];
            for t0 in (0..len).step_by(T) {
                let n = T.min(len - t0);
                for f in 0..nframes {
                    let at = (f * npixels + p0 + t0) * 3;
                    let row = &mut keys[f * T..f * T + n];
                    for (i, (key, px)) in row
                        .iter_mut()
                        .zip(frames[at..at + n * 3].chunks_exact(3))
                        .enumerate()
                    {
                        // A NaN sample as +NaN: it sorts last whatever sign the arithmetic
                        // gave it (numpy's order), so the statistics do not hang on the sign.
                        let v = luminance(px);
                        let v = if v.is_nan() { f32::NAN } else { v };
                        // f64 sum in frame order (`Iterator::sum` starts from -0.0: v0 exactly)
                        sums[i] = if f == 0 { v as f64 } else { sums[i] + v as f64 };
                        *key = total_order_key(v);
                    }
                }
                for &(a, b) in &network {
                    let (head, tail) = keys.split_at_mut(b * T);
                    let (ra, rb) = (&mut head[a * T..a * T + n], &mut tail[..n]);
                    for (x, y) in ra.iter_mut().zip(rb.iter_mut()) {
                        let (u, v) = (*x, *y);
                        *x = u.min(v);
                        *y = u.max(v);
                    }
                }
                for i in 0..n {
                    let seq = |j: usize| from_total_order_key(keys[j * T + i]);
                    let px = t0 + i;
                    mn[px] = (sums[i] / nframes as f64) as f32;
                    pk[px] = seq(nframes - 1);
                    for (j, &q) in quantiles.iter().enumerate() {
                        let pos = q * (nframes - 1) as f64;
                        let lo = pos.floor() as usize;
                        let hi = (lo + 1).min(nframes - 1);
                        let t = pos - lo as f64;
                        let (a, b) = (seq(lo) as f64, seq(hi) as f64);
                        // numpy's _lerp: from the nearer end, exact at both.
                        let v = if t >= 0.5 {
                            b - (b - a) * (1.0 - t)
                        } else {
                            a + (b - a) * t
                        };
                        qo[px * nq + j] = v as f32;
                    }
                }
            }
        });
    Ok((peak, mean, qout))
}

/// Per-pixel colour sums over a stack (F, P, 3): `(lit_sum (P, 3), all_sum (P, 3),
/// lit_count (P))` where a sample counts when `valid[f, p]` and, for `lit_sum`, also
/// `n_p . s_f > min_cos`. NaN samples count as 0 and NaN normals as 0 (never lit).
pub fn lit_colour_sums(
    frames: &[f32],
    valid: &[bool],
    normals: &[f32],
    sun: &[f32],
    nframes: usize,
    npixels: usize,
    min_cos: f32,
) -> KernelResult<(Vec<f32>, Vec<f32>, Vec<i32>)> {
    check_len("frames", frames.len(), nframes * npixels * 3)?;
    check_len("valid", valid.len(), nframes * npixels)?;
    check_len("normals", normals.len(), npixels * 3)?;
    check_len("sun", sun.len(), nframes * 3)?;
    let mut lit = vec![0.0f32; npixels * 3];
    let mut all = vec![0.0f32; npixels * 3];
    let mut count = vec![0i32; npixels];
    lit.par_chunks_mut(CHUNK * 3)
        .zip(all.par_chunks_mut(CHUNK * 3))
        .zip(count.par_chunks_mut(CHUNK))
        .enumerate()
        .for_each(|(k, ((lit_c, all_c), cnt_c))| {
            let (p0, len) = (k * CHUNK, cnt_c.len());
            let nz = |v: f32| if v.is_nan() { 0.0 } else { v };
            for f in 0..nframes {
                let s = &sun[3 * f..3 * f + 3];
                let va = &valid[f * npixels + p0..f * npixels + p0 + len];
                let fr = &frames[(f * npixels + p0) * 3..(f * npixels + p0 + len) * 3];
                for i in (0..len).filter(|&i| va[i]) {
                    let n = &normals[3 * (p0 + i)..3 * (p0 + i) + 3];
                    let cos = nz(n[0]) * s[0] + nz(n[1]) * s[1] + nz(n[2]) * s[2];
                    let is_lit = cos > min_cos;
                    for c in 0..3 {
                        let v = nz(fr[3 * i + c]);
                        all_c[3 * i + c] += v;
                        if is_lit {
                            lit_c[3 * i + c] += v;
                        }
                    }
                    cnt_c[i] += is_lit as i32;
                }
            }
        });
    Ok((lit, all, count))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(v: [f64; 3]) -> [f32; 3] {
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        [(v[0] / n) as f32, (v[1] / n) as f32, (v[2] / n) as f32]
    }

    #[test]
    fn sh_basis_matches_the_polynomials() {
        let y = sh_basis([0.6, 0.0, -0.8], 2);
        let want = [1.0, 0.6, 0.0, -0.8, 0.0, 0.0, -0.48, 0.36, 3.0 * 0.64 - 1.0];
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        assert!(sh_len(3).is_err());
    }

    #[test]
    fn median_and_robust_sigma_follow_numpy() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        // MAD of 1..=5 is 1 (|x - 3| = 2 1 0 1 2 -> median 1).
        let s = robust_sigma(&[1.0, 2.0, 3.0, 4.0, 5.0, f64::NAN]);
        assert!((s - 1.4826).abs() < 1e-12);
        assert_eq!(robust_sigma(&[f64::NAN]), 0.0);
    }

    /// Two pixels, two frames: pixel 0 takes the normal model, pixel 1 the profile x term.
    fn field<'a>(
        normals: &'a [f32],
        albedo: &'a [f32],
        coeffs: &'a [f32],
        use_model: &'a [bool],
        profile: &'a [f32],
        term: &'a [f32],
    ) -> SkyField<'a> {
        SkyField {
            frames: 2,
            pixels: 2,
            profile,
            term,
            model: Some((
                NormalSky {
                    normals,
                    albedo,
                    scale: None,
                    coeffs,
                    order: 1,
                },
                use_model,
            )),
        }
    }

    #[test]
    fn fit_normal_sky_recovers_coefficients_and_rejects_outliers() {
        // Samples of an order-1 irradiance g0 + g . n per channel, times a day profile and
        // the albedo, with every 25th sample an outlier (+0.5, a lit sample mis-detected).
        let frames = 4;
        let g = [
            [0.3, 0.32, 0.36],
            [0.05, 0.04, 0.03],
            [-0.02, -0.01, 0.0],
            [-0.1, -0.12, -0.15],
        ];
        let profile: Vec<f64> = (0..frames)
            .flat_map(|f| [0.6 + 0.2 * f as f64; 3])
            .collect();
        let (mut colour, mut albedo, mut normals, mut frame) = (vec![], vec![], vec![], vec![]);
        let mut state = 7u64;
        let mut rnd = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        for f in 0..frames {
            for i in 0..500 {
                let z = 2.0 * rnd() - 1.0;
                let phi = 2.0 * std::f64::consts::PI * rnd();
                let r = (1.0 - z * z).sqrt();
                let n = [r * phi.cos(), r * phi.sin(), z];
                let a = [0.2 + 0.6 * rnd(), 0.2 + 0.6 * rnd(), 0.2 + 0.6 * rnd()];
                for c in 0..3 {
                    let irr = g[0][c] + g[1][c] * n[0] + g[2][c] * n[1] + g[3][c] * n[2];
                    let out = if i % 25 == 0 { 0.5 } else { 0.0 };
                    colour.push(a[c] * irr * profile[f * 3 + c] + out + 1e-5 * (rnd() - 0.5));
                }
                albedo.extend_from_slice(&a);
                normals.extend_from_slice(&n);
                frame.push(f);
            }
        }
        let samples = SkySamples {
            colour: &colour,
            albedo: &albedo,
            normals: &normals,
            frame: &frame,
        };
        let fit = fit_normal_sky(&samples, &profile, frames, 1, 5.0).unwrap();
        for f in 0..frames {
            for (j, gj) in g.iter().enumerate() {
                for c in 0..3 {
                    let truth = profile[f * 3 + c] * gj[c];
                    let got = fit.coeffs[(f * 4 + j) * 3 + c];
                    assert!(
                        (got - truth).abs() < 1e-5,
                        "f {f} k {j} c {c}: {got} vs {truth}"
                    );
                }
            }
        }
        assert!(fit.residual_rms < 1e-5, "rms {}", fit.residual_rms);
        // Unsorted frames are refused.
        let bad = [1usize, 0];
        let s2 = SkySamples {
            colour: &colour[..6],
            albedo: &albedo[..6],
            normals: &normals[..6],
            frame: &bad,
        };
        assert!(fit_normal_sky(&s2, &profile, frames, 1, 5.0).is_err());
    }

    #[test]
    fn sky_field_evaluates_model_and_profile() {
        let normals = [0.0, 0.0, -1.0, f32::NAN, f32::NAN, f32::NAN];
        let albedo = [0.5, 0.4, 0.3, 1.0, 1.0, 1.0];
        // Frame 0: constant 1 in every channel; frame 1: 2 - z (z = -1 -> 3).
        let mut coeffs = vec![0.0f32; 2 * 4 * 3];
        for c in 0..3 {
            coeffs[c] = 1.0;
            coeffs[12 + c] = 2.0;
            coeffs[12 + 9 + c] = -1.0;
        }
        let use_model = [true, false];
        let profile = [1.0, 1.0, 1.0, 0.5, 2.0, 1.0];
        let term = [0.1, 0.2, f32::NAN, 0.1, 0.2, 0.3];
        let sky = field(&normals, &albedo, &coeffs, &use_model, &profile, &term);
        sky.check().unwrap();
        let v = sky.value(1, 0);
        assert!(
            (v[0] - 1.5).abs() < 1e-6 && (v[2] - 0.9).abs() < 1e-6,
            "{v:?}"
        );
        let v = sky.value(1, 1);
        assert!((v[0] - 0.05).abs() < 1e-7 && (v[1] - 0.4).abs() < 1e-7 && v[2] == 0.3);
    }

    #[test]
    fn subtract_bounds_by_light_and_by_the_first_round() {
        let profile = [1.0f32; 3];
        let term = [0.5, 0.5, 0.5, 0.5, 0.5, 0.5];
        let sky = SkyField {
            frames: 1,
            pixels: 2,
            profile: &profile,
            term: &term,
            model: None,
        };
        // Pixel 0 shows more than the sky, pixel 1 less (bounded to I + 3 sigma).
        let mut frames = vec![1.0, 1.0, 1.0, 0.2, 0.2, 0.2];
        subtract_sky(&mut frames, None, &sky, SkyBound::Light, 0.01).unwrap();
        assert!((frames[0] - 0.5).abs() < 1e-7);
        assert!((frames[3] - -0.03).abs() < 1e-6, "{}", frames[3]);
        // Residual round: a negative term down to -S1 - 3 sigma, subtracted from `extra` too.
        let neg = [-2.0f32, -2.0, -2.0, 0.1, 0.1, 0.1];
        let resid = SkyField { term: &neg, ..sky };
        let mut frames = vec![1.0, 1.0, 1.0, 0.2, 0.2, 0.2];
        let mut extra = vec![0.0f32; 6];
        subtract_sky(
            &mut frames,
            Some(&mut extra),
            &resid,
            SkyBound::Residual(&sky),
            0.01,
        )
        .unwrap();
        assert!((frames[0] - 1.53).abs() < 1e-6, "{}", frames[0]);
        assert!((extra[0] - 0.53).abs() < 1e-6 && (frames[3] - 0.1).abs() < 1e-6);
        let mut short = vec![0.0f32; 3];
        assert!(subtract_sky(&mut short, None, &sky, SkyBound::Light, 0.0).is_err());
    }

    /// The two-pass `own_scale` this module had (the first fit, then a second traversal for the
    /// residuals): the reference of `own_scale_matches_the_two_pass_version_bitwise`.
    fn own_scale_two_pass(
        frames: &[f32],
        obs: &[bool],
        nframes: usize,
        npixels: usize,
        model: &NormalSky,
        min_frames: usize,
    ) -> KernelResult<Vec<f64>> {
        let model = NormalSky {
            scale: None,
            ..*model
        };
        model.check(nframes, npixels)?;
        check_len("frames", frames.len(), nframes * npixels * 3)?;
        check_len("obs", obs.len(), nframes * npixels)?;
        let ranges = chunk_ranges(npixels);
        // One chunk's fit over its pixels' samples, frame by frame (streaming access): all
        // samples, or with `keep = (first-pass scales, limit)` those whose residual is within it.
        let fit = |p0: usize, len: usize, keep: Option<(&[f64], f64)>| -> Vec<f64> {
            let basis: Vec<PixelBasis> = (p0..p0 + len).map(|p| model.prepare(p)).collect();
            let mut num = vec![0.0f64; len];
            let mut den = vec![0.0f64; len];
            let mut cnt = vec![0usize; len];
            for f in 0..nframes {
                let ob = &obs[f * npixels + p0..f * npixels + p0 + len];
                let co = model.frame_co(f);
                for i in (0..len).filter(|&i| ob[i]) {
                    let pred = NormalSky::eval_fast(&co, &basis[i]);
                    let q = (f * npixels + p0 + i) * 3;
                    let px = &frames[q..q + 3];
                    if let Some((first, limit)) = keep {
                        let r: f64 = (0..3).map(|c| px[c] as f64 - first[p0 + i] * pred[c]).sum();
                        // Kept when |r| <= limit; NaN (no first-pass scale) never is.
                        let kept = matches!(
                            r.abs().partial_cmp(&limit),
                            Some(std::cmp::Ordering::Less | std::cmp::Ordering::Equal)
                        );
                        if !kept {
                            continue;
                        }
                    }
                    num[i] += (0..3).map(|c| px[c] as f64 * pred[c]).sum::<f64>();
                    den[i] += pred.iter().map(|v| v * v).sum::<f64>();
                    cnt[i] += 1;
                }
            }
            (0..len)
                .map(|i| {
                    if den[i] > 0.0 && cnt[i] >= min_frames {
                        num[i] / den[i]
                    } else {
                        f64::NAN
                    }
                })
                .collect()
        };
        let first: Vec<f64> = ranges
            .par_iter()
            .flat_map_iter(|&(p0, len)| fit(p0, len, None))
            .collect();
        // Residuals of every sample at its pixel's first-pass scale, for one global sigma.
        let residuals: Vec<f64> = ranges
            .par_iter()
            .flat_map_iter(|&(p0, len)| {
                let mut out = Vec::new();
                let basis: Vec<PixelBasis> = (p0..p0 + len).map(|p| model.prepare(p)).collect();
                for f in 0..nframes {
                    let ob = &obs[f * npixels + p0..f * npixels + p0 + len];
                    let co = model.frame_co(f);
                    for i in (0..len).filter(|&i| ob[i]) {
                        let pred = NormalSky::eval_fast(&co, &basis[i]);
                        let q = (f * npixels + p0 + i) * 3;
                        let px = &frames[q..q + 3];
                        out.push(
                            (0..3)
                                .map(|c| px[c] as f64 - first[p0 + i] * pred[c])
                                .sum::<f64>(),
                        );
                    }
                }
                out
            })
            .collect();
        if residuals.is_empty() {
            return Ok(vec![f64::NAN; npixels]);
        }
        let limit = 3.0 * robust_sigma_owned(residuals).max(1e-12);
        Ok(ranges
            .par_iter()
            .flat_map_iter(|&(p0, len)| fit(p0, len, Some((&first, limit))))
            .map(|v| v.clamp(0.0, 3.0))
            .collect())
    }

    #[test]
    fn own_scale_matches_the_two_pass_version_bitwise() {
        // Random stack, observation mask, normals (some NaN), albedo and an order-2 model
        // over several chunks (CHUNK pixels each, the last one partial), and an outlier.
        let (nf, np) = (7usize, 2 * CHUNK + 123);
        let mut state = 0x1234_5678_9abc_def0u64;
        let mut next = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) as f32
        };
        let mut normals = vec![0.0f32; np * 3];
        for p in 0..np {
            let v = [next() - 0.5, next() - 0.5, -next()];
            let r = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-3);
            normals[3 * p..3 * p + 3].copy_from_slice(&[v[0] / r, v[1] / r, v[2] / r]);
        }
        normals[3 * 5] = f32::NAN;
        let albedo: Vec<f32> = (0..np * 3).map(|_| 0.1 + next()).collect();
        let coeffs: Vec<f32> = (0..nf * 9 * 3).map(|_| next() - 0.3).collect();
        let mut frames: Vec<f32> = (0..nf * np * 3).map(|_| next()).collect();
        frames[3 * (2 * np + 17)] = 50.0;
        let obs: Vec<bool> = (0..nf * np).map(|_| next() < 0.6).collect();
        let model = NormalSky {
            normals: &normals,
            albedo: &albedo,
            scale: None,
            coeffs: &coeffs,
            order: 2,
        };
        for min_frames in [1usize, 3, 6] {
            let a = own_scale(&frames, &obs, nf, np, &model, min_frames).unwrap();
            let b = own_scale_two_pass(&frames, &obs, nf, np, &model, min_frames).unwrap();
            assert_eq!(a.len(), b.len());
            assert!(
                a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
                "min_frames {min_frames}: scales differ"
            );
            assert!(a.iter().any(|v| v.is_finite()) && a.iter().any(|v| v.is_nan()));
        }
    }

    #[test]
    fn own_scale_recovers_a_visibility_and_drops_an_outlier() {
        // One pixel, six shadow frames of an order-0 sky that changes per frame; the pixel
        // sees 0.6 of it, one frame is a mis-detected lit sample (far too bright).
        let nf = 6;
        let normals = [0.0f32, 0.0, -1.0];
        let albedo = [0.5f32, 0.5, 0.5];
        let coeffs: Vec<f32> = (0..nf).flat_map(|f| [1.0 + f as f32 * 0.1; 3]).collect();
        let model = NormalSky {
            normals: &normals,
            albedo: &albedo,
            scale: None,
            coeffs: &coeffs,
            order: 0,
        };
        // Several pixels so the global sigma is meaningful: copies with small noise.
        let np = 8;
        let normals_p: Vec<f32> = normals.repeat(np);
        let albedo_p: Vec<f32> = albedo.repeat(np);
        let model_p = NormalSky {
            normals: &normals_p,
            albedo: &albedo_p,
            ..model
        };
        let mut frames = vec![0.0f32; nf * np * 3];
        for f in 0..nf {
            for p in 0..np {
                let noise = 0.002 * (((f * 7 + p * 3) % 5) as f32 - 2.0);
                let v = 0.6 * 0.5 * (1.0 + f as f32 * 0.1) + noise;
                for c in 0..3 {
                    frames[(f * np + p) * 3 + c] = v;
                }
            }
        }
        for c in 0..3 {
            frames[(2 * np) * 3 + c] = 5.0; // pixel 0, frame 2: lit after all
        }
        let obs = vec![true; nf * np];
        let s = own_scale(&frames, &obs, nf, np, &model_p, 3).unwrap();
        for (p, v) in s.iter().enumerate().skip(1) {
            assert!((v - 0.6).abs() < 0.01, "pixel {p}: {v}");
        }
        // The outlier ruins pixel 0's first pass, so every one of its samples is beyond
        // 3 sigma of the scene's residuals: no scale (the model's own prediction is used).
        assert!(s[0].is_nan(), "{}", s[0]);
        // Too few samples: NaN.
        let few: Vec<bool> = (0..nf * np).map(|i| i / np < 2).collect();
        assert!(own_scale(&frames, &few, nf, np, &model_p, 3).unwrap()[0].is_nan());
    }

    #[test]
    fn shadow_frames_attached_cast_and_sky_bound() {
        // Pixel 0 faces +x; pixel 1 faces -z (the camera). Frame 0: sun from +x (both lit,
        // pixel 1 grazing: cos 0); frame 1: sun from -x (pixel 0 in attached shadow).
        let normals = [1.0f32, 0.0, 0.0, 0.0, 0.0, -1.0];
        let s = unit([-1.0, 0.0, -1.0]);
        let sun = [1.0f32, 0.0, 0.0, s[0], s[1], s[2]];
        let consider = [true, true];
        let margin = [0.05f32, 0.05];
        // Frame 0: pixel 0 is dark although lit (cast shadow); frame 1: pixel 0 shows sky.
        let frames = [
            0.01f32, 0.01, 0.01, 0.2, 0.2, 0.2, 0.02, 0.02, 0.02, 0.5, 0.5, 0.5,
        ];
        let albedo = [1.0f32, 1.0];
        let irr = [1.0f32, 1.0];
        let mut inp = ShadowInputs {
            frames_n: 2,
            pixels: 2,
            normals: &normals,
            sun: &sun,
            consider: &consider,
            margin_sin: &margin,
            frames: Some(&frames),
            albedo: Some(&albedo),
            irradiance: &irr,
            sky: SkyLuminance::None,
            saturated: None,
            noise: 0.001,
            max_over_sky: 3.0,
            cast_ratio: 0.3,
            min_lit_cos: 0.2,
        };
        assert_eq!(shadow_frames(&inp).unwrap(), vec![true, false, true, false]);
        // A sky of 0.001 makes frame 1's 0.02 far too bright for shadow: lit after all.
        let u = [1.0f32, 1.0];
        let v = [0.001f32, 0.001];
        inp.sky = SkyLuminance::Factors {
            u: &u,
            v: &v,
            rank: 1,
        };
        assert_eq!(
            shadow_frames(&inp).unwrap(),
            vec![true, false, false, false]
        );
        let sat = [true, false, false, false];
        inp.saturated = Some(&sat);
        assert_eq!(shadow_frames(&inp).unwrap(), vec![false; 4]);
    }

    /// The kernel before its sorting network (a pdqsort per pixel): the reference. It sorted
    /// a NaN luminance by the sign its arithmetic gave it (-NaN first, inf - inf either way);
    /// here, as in the kernel, every NaN is +NaN, last, as numpy sorts it.
    fn luminance_time_stats_sorted(
        frames: &[f32],
        nframes: usize,
        npixels: usize,
        quantiles: &[f64],
    ) -> KernelResult<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        check_len("frames", frames.len(), nframes * npixels * 3)?;
        if nframes == 0 {
            return Err(invalid("frames: need at least one frame".into()));
        }
        if let Some(q) = quantiles.iter().find(|q| !(0.0..=1.0).contains(*q)) {
            return Err(invalid(format!("quantiles: must be in [0, 1], got {q}")));
        }
        let nq = quantiles.len();
        let mut peak = vec![0.0f32; npixels];
        let mut mean = vec![0.0f32; npixels];
        let mut qout = vec![0.0f32; npixels * nq];
        peak.par_chunks_mut(CHUNK)
            .zip(mean.par_chunks_mut(CHUNK))
            .zip(qout.par_chunks_mut(CHUNK * nq.max(1)))
            .enumerate()
            .for_each(|(k, ((pk, mn), qo))| {
                let (p0, len) = (k * CHUNK, pk.len());
                // Gather the chunk's luminance frame by frame (streaming), then per pixel.
                let mut lum = vec![0.0f32; len * nframes];
                for f in 0..nframes {
                    let fr = &frames[(f * npixels + p0) * 3..(f * npixels + p0 + len) * 3];
                    for (i, px) in fr.chunks_exact(3).enumerate() {
                        // (the kernel's one change: NaN as +NaN, sorted last)
                        let v = luminance(px);
                        lum[i * nframes + f] = if v.is_nan() { f32::NAN } else { v };
                    }
                }
                for (i, seq) in lum.chunks_exact_mut(nframes).enumerate() {
                    let sum: f64 = seq.iter().map(|&v| v as f64).sum();
                    mn[i] = (sum / nframes as f64) as f32;
                    seq.sort_unstable_by(|a, b| a.total_cmp(b));
                    pk[i] = seq[nframes - 1];
                    for (j, &q) in quantiles.iter().enumerate() {
                        let pos = q * (nframes - 1) as f64;
                        let lo = pos.floor() as usize;
                        let hi = (lo + 1).min(nframes - 1);
                        let t = pos - lo as f64;
                        let (a, b) = (seq[lo] as f64, seq[hi] as f64);
                        // numpy's _lerp: from the nearer end, exact at both.
                        let v = if t >= 0.5 {
                            b - (b - a) * (1.0 - t)
                        } else {
                            a + (b - a) * t
                        };
                        qo[i * nq + j] = v as f32;
                    }
                }
            });
        Ok((peak, mean, qout))
    }

    #[test]
    fn sorting_network_sorts() {
        // Every 0-1 sequence up to 14 elements (the 0-1 principle: then it sorts anything),
        // and random sequences with ties up to 70.
        for n in 0..=14usize {
            let net = sorting_network(n);
            assert!(net.iter().all(|&(a, b)| a < b && b < n));
            for bits in 0u32..(1 << n) {
                let mut v: Vec<u8> = (0..n).map(|i| ((bits >> i) & 1) as u8).collect();
                for &(a, b) in &net {
                    if v[a] > v[b] {
                        v.swap(a, b);
                    }
                }
                assert!(v.windows(2).all(|w| w[0] <= w[1]), "n {n} bits {bits:b}");
            }
        }
        let mut state = 7u64;
        for n in [15usize, 16, 17, 23, 24, 25, 31, 33, 48, 70] {
            let net = sorting_network(n);
            for _ in 0..200 {
                let mut v: Vec<u64> = (0..n)
                    .map(|_| {
                        state = state
                            .wrapping_mul(6364136223846793005)
                            .wrapping_add(1442695040888963407);
                        (state >> 59) % 9
                    })
                    .collect();
                let mut want = v.clone();
                want.sort();
                for &(a, b) in &net {
                    if v[a] > v[b] {
                        v.swap(a, b);
                    }
                }
                assert_eq!(v, want, "n {n}");
            }
        }
    }

    #[test]
    fn time_stats_match_the_per_pixel_sort_bitwise() {
        // Random radiance with the values that order differently: NaN, +-0, +-inf,
        // negatives, ties; pixel counts across the tile and chunk boundaries.
        let mut state = 11u64;
        let mut next = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            state >> 11
        };
        let specials = [
            f32::NAN,
            -f32::NAN,
            0.0,
            -0.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            1e-30,
        ];
        for (nframes, npixels) in [
            (1usize, 5usize),
            (2, 300),
            (3, 257),
            (5, 4097),
            (24, 9000),
            (37, 700),
        ] {
            let frames: Vec<f32> = (0..nframes * npixels * 3)
                .map(|_| {
                    let r = next();
                    match r % 16 {
                        0 => specials[(r / 16 % specials.len() as u64) as usize],
                        1 => -((r % 1000) as f32) / 997.0,
                        2 => 0.25,
                        _ => (r % 100_000) as f32 / 7919.0,
                    }
                })
                .collect();
            let qs = [0.0, 0.05, 0.3, 0.5, 0.95, 1.0];
            let got = luminance_time_stats(&frames, nframes, npixels, &qs).unwrap();
            let want = luminance_time_stats_sorted(&frames, nframes, npixels, &qs).unwrap();
            // (a NaN's sign out of an addition is the hardware's choice, in either version)
            let bits = |v: &Vec<f32>| {
                v.iter()
                    .map(|x| if x.is_nan() { u32::MAX } else { x.to_bits() })
                    .collect::<Vec<u32>>()
            };
            assert_eq!(bits(&got.0), bits(&want.0), "peak, {nframes} frames");
            assert_eq!(bits(&got.1), bits(&want.1), "mean, {nframes} frames");
            assert_eq!(bits(&got.2), bits(&want.2), "quantiles, {nframes} frames");
        }
    }

    /// `fit_normal_sky` with K at run time (before its const-K version): the reference.
    fn fit_normal_sky_reference(
        samples: &SkySamples<'_>,
        profile: &[f64],
        frames: usize,
        order: usize,
        ridge: f64,
    ) -> KernelResult<NormalSkyFit> {
        let k = sh_len(order)?;
        let n = samples.frame.len();
        check_len("colour", samples.colour.len(), n * 3)?;
        check_len("albedo", samples.albedo.len(), n * 3)?;
        check_len("normals", samples.normals.len(), n * 3)?;
        check_len("profile", profile.len(), frames * 3)?;
        if samples.frame.iter().any(|&f| f >= frames) {
            return Err(invalid("frame: index beyond the frame count".into()));
        }
        if samples.frame.windows(2).any(|w| w[0] > w[1]) {
            return Err(invalid(
                "frame: samples must be frame-major (sorted)".into(),
            ));
        }
        // Basis rows once for all channels.
        let basis: Vec<[f64; 9]> = (0..n)
            .map(|i| {
                let q = &samples.normals[i * 3..i * 3 + 3];
                sh_basis([q[0], q[1], q[2]], order)
            })
            .collect();
        let mut bounds = vec![0usize; frames + 1];
        {
            let mut i = 0;
            for (f, b) in bounds.iter_mut().enumerate().skip(1) {
                while i < n && samples.frame[i] < f {
                    i += 1;
                }
                *b = i;
            }
            bounds[frames] = n;
        }
        let channel = |c: usize| -> (Vec<f64>, Vec<f64>) {
            let y: Vec<f64> = (0..n).map(|i| samples.colour[i * 3 + c]).collect();
            let w_alb: Vec<f64> = (0..n).map(|i| samples.albedo[i * 3 + c]).collect();
            // Row i of A is w_alb[i] * Y_i; of A1, that times profile[frame_i, c].
            let a1 =
                |i: usize, j: usize| w_alb[i] * basis[i][j] * profile[samples.frame[i] * 3 + c];
            let mut wts = vec![1.0; n];
            let mut g = vec![0.0; k];
            let mut r = vec![0.0; n];
            for _ in 0..3 {
                let mut lhs = vec![0.0; k * k];
                let mut rhs = vec![0.0; k];
                for i in 0..n {
                    let wi = wts[i];
                    if wi == 0.0 {
                        continue;
                    }
                    let row: [f64; 9] = std::array::from_fn(|j| if j < k { a1(i, j) } else { 0.0 });
                    for p in 0..k {
                        let wp = wi * row[p];
                        for q in 0..k {
                            lhs[p * k + q] += wp * row[q];
                        }
                        rhs[p] += wp * y[i];
                    }
                }
                let tr: f64 = (0..k).map(|p| lhs[p * k + p]).sum();
                for p in 0..k {
                    lhs[p * k + p] += 1e-12 * tr;
                }
                if solve_small(&mut lhs, &mut rhs, k).is_none() {
                    rhs.iter_mut().for_each(|v| *v = f64::NAN);
                }
                g = rhs;
                for i in 0..n {
                    r[i] = y[i] - (0..k).map(|j| a1(i, j) * g[j]).sum::<f64>();
                }
                let s = robust_sigma(&r);
                if s.is_nan() || s <= 0.0 {
                    break;
                }
                for i in 0..n {
                    wts[i] = tukey(r[i], s);
                }
            }
            let lam = ridge * w_alb.iter().map(|v| v * v).sum::<f64>() / n.max(1) as f64;
            let mut coeffs = vec![0.0; frames * k];
            let mut res = vec![0.0; n];
            for f in 0..frames {
                let prior: Vec<f64> = g.iter().map(|v| profile[f * 3 + c] * v).collect();
                let (lo, hi) = (bounds[f], bounds[f + 1]);
                if lo == hi {
                    coeffs[f * k..(f + 1) * k].copy_from_slice(&prior);
                    continue;
                }
                let mut lhs = vec![0.0; k * k];
                let mut rhs = vec![0.0; k];
                for i in lo..hi {
                    let row: [f64; 9] =
                        std::array::from_fn(|j| if j < k { w_alb[i] * basis[i][j] } else { 0.0 });
                    for p in 0..k {
                        let wp = wts[i] * row[p];
                        for q in 0..k {
                            lhs[p * k + q] += wp * row[q];
                        }
                        rhs[p] += wp * y[i];
                    }
                }
                for p in 0..k {
                    lhs[p * k + p] += lam;
                    rhs[p] += lam * prior[p];
                }
                if solve_small(&mut lhs, &mut rhs, k).is_none() {
                    rhs.iter_mut().for_each(|v| *v = f64::NAN);
                }
                for i in lo..hi {
                    let pred: f64 = (0..k).map(|j| w_alb[i] * basis[i][j] * rhs[j]).sum();
                    res[i] = y[i] - pred;
                }
                coeffs[f * k..(f + 1) * k].copy_from_slice(&rhs);
            }
            (coeffs, res)
        };
        let per_channel: Vec<(Vec<f64>, Vec<f64>)> = (0..3).into_par_iter().map(channel).collect();
        let mut coeffs = vec![0.0; frames * k * 3];
        for (c, (cf, _)) in per_channel.iter().enumerate() {
            for f in 0..frames {
                for j in 0..k {
                    coeffs[(f * k + j) * 3 + c] = cf[f * k + j];
                }
            }
        }
        let all: Vec<f64> = per_channel.into_iter().flat_map(|(_, r)| r).collect();
        Ok(NormalSkyFit {
            coeffs,
            residual_rms: robust_sigma_owned(all),
        })
    }

    #[test]
    fn fit_normal_sky_matches_the_run_time_k_version_bitwise() {
        // Random shadow samples (frame-major, some frames empty, outliers), orders 0, 1, 2:
        // the const-K fit gives the same bits as the version with K at run time.
        let mut state = 5u64;
        let mut next = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64) / (1u64 << 53) as f64
        };
        let (frames, n) = (7usize, 3000usize);
        let mut frame: Vec<usize> = (0..n)
            .map(|_| ((next() * frames as f64) as usize).min(frames - 1))
            .collect();
        frame.retain(|&f| f != 3); // an empty frame
        frame.sort();
        let n = frame.len();
        let mut normals = Vec::with_capacity(n * 3);
        for _ in 0..n {
            let v = [next() - 0.5, next() - 0.5, next() - 0.5];
            let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            normals.extend(v.iter().map(|x| x / l));
        }
        let albedo: Vec<f64> = (0..n * 3).map(|_| 0.2 + next()).collect();
        let colour: Vec<f64> = (0..n * 3)
            .map(|_| {
                if next() < 0.03 {
                    5.0 * next()
                } else {
                    0.1 * next()
                }
            })
            .collect();
        let profile: Vec<f64> = (0..frames * 3).map(|_| 0.5 + next()).collect();
        let samples = SkySamples {
            colour: &colour,
            albedo: &albedo,
            normals: &normals,
            frame: &frame,
        };
        for order in 0..=2 {
            let got = fit_normal_sky(&samples, &profile, frames, order, 5.0).unwrap();
            let want = fit_normal_sky_reference(&samples, &profile, frames, order, 5.0).unwrap();
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<u64>>();
            assert_eq!(bits(&got.coeffs), bits(&want.coeffs), "order {order}");
            assert_eq!(
                got.residual_rms.to_bits(),
                want.residual_rms.to_bits(),
                "order {order}"
            );
        }
    }

    #[test]
    fn horizontal_difference_mad_is_the_sorted_median_of_deviations() {
        // Against medians by a full sort (numpy's definition: the mean of the two middle
        // values for an even count, in float32), odd and even counts, NaN / inf samples and
        // masked pixels left out, and no finite difference at all.
        let mut state = 3u64;
        let mut next = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32) / (1u64 << 24) as f32
        };
        let sorted_median = |v: &mut Vec<f32>| {
            v.sort_by(|a, b| a.total_cmp(b));
            let n = v.len();
            if n % 2 == 1 {
                v[n / 2]
            } else {
                (v[n / 2 - 1] + v[n / 2]) / 2.0
            }
        };
        for (images, h, w) in [(1usize, 3usize, 4usize), (4, 17, 9), (3, 20, 20), (2, 1, 1)] {
            let lum: Vec<f32> = (0..images * h * w)
                .map(|_| {
                    let r = next();
                    if r < 0.02 {
                        f32::NAN
                    } else if r < 0.03 {
                        f32::INFINITY
                    } else {
                        (r * 1000.0).round() / 100.0
                    }
                })
                .collect();
            let mask: Vec<bool> = (0..h * w).map(|_| next() < 0.8).collect();
            let mut d = Vec::new();
            for k in 0..images {
                for r in 0..h {
                    for c in 0..w.saturating_sub(1) {
                        let (i, j) = (k * h * w + r * w + c, r * w + c);
                        let v = lum[i + 1] - lum[i];
                        if mask[j] && mask[j + 1] && v.is_finite() {
                            d.push(v);
                        }
                    }
                }
            }
            let got = horizontal_difference_mad(&lum, images, h, w, &mask).unwrap();
            if d.is_empty() {
                assert!(got.is_none());
                continue;
            }
            let med = sorted_median(&mut d.clone());
            let mut dev: Vec<f32> = d.iter().map(|x| (x - med).abs()).collect();
            assert_eq!(got.unwrap().to_bits(), sorted_median(&mut dev).to_bits());
        }
        assert!(horizontal_difference_mad(&[0.0; 5], 1, 2, 3, &[true; 6]).is_err());
    }

    #[test]
    fn time_stats_match_linear_quantiles() {
        // One pixel, grey values 0..=4 over five frames (luminance = value).
        let frames: Vec<f32> = [3.0f32, 0.0, 4.0, 1.0, 2.0]
            .iter()
            .flat_map(|v| [*v; 3])
            .collect();
        let (peak, mean, q) = luminance_time_stats(&frames, 5, 1, &[0.0, 0.05, 0.5, 0.95]).unwrap();
        assert!((peak[0] - 4.0).abs() < 1e-5 && (mean[0] - 2.0).abs() < 1e-5);
        let want = [0.0, 0.2, 2.0, 3.8];
        for (a, b) in q.iter().zip(want) {
            assert!((*a as f64 - b).abs() < 1e-5, "{a} vs {b}");
        }
        assert!(luminance_time_stats(&frames, 5, 1, &[1.5]).is_err());
    }

    #[test]
    fn lit_colour_sums_count_lit_frames() {
        let normals = [0.0f32, 0.0, -1.0];
        let sun = [0.0f32, 0.0, -1.0, 1.0, 0.0, 0.0];
        let frames = [0.2f32, 0.4, 0.6, 1.0, f32::NAN, 1.0];
        let valid = [true, true];
        let (lit, all, n) = lit_colour_sums(&frames, &valid, &normals, &sun, 2, 1, 0.3).unwrap();
        assert_eq!(n, vec![1]);
        assert_eq!(lit, vec![0.2, 0.4, 0.6]);
        assert_eq!(all, vec![1.2, 0.4, 1.6]);
    }
}
