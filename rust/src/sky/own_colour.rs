//! The sky refinement's second round and per-pixel sky colour (the Python
//! `solargonio.outdoor._refine_sky_colour`), per pixel in parallel.
//!
//! After the first sky round `first` was removed from the frames, the refined normals give a
//! residual sky `second`, removed as [`subtract_sky`](super::subtract_sky) does with
//! `SkyBound::Residual(first)`. What is left in a pixel's own shadow frames is then fitted,
//! per channel, as a multiple `c` of the total sky term `S_f = first_f + second_f`
//! (`I_f - S_f = c S_f`, least squares over those frames), and `c S_f` is removed from every
//! frame where the data support it (a held-out test over all pixels, decided by the caller).
//!
//! Two kernels, two passes over the stack: [`own_colour_sums`] reads the shadow samples (with
//! the residual round applied on the fly, so the frames need not be written first) and gives
//! each pixel's scale and the held-out sums; [`apply_sky_rounds`] writes the residual round and
//! the correction in one sweep (frames and, e.g., the diffuse component).

use super::{check_len, invalid, PixelSky, SkyField, CHUNK, SUBTRACT_TILE};
use crate::error::KernelResult;
use rayon::prelude::*;
use std::ops::Range;

/// Which samples of each pixel are its own shadow frames.
#[derive(Clone, Copy)]
pub struct ShadowSamples<'a> {
    /// (F, P) frames in attached or cast shadow.
    pub shadow: &'a [bool],
    /// (F, P) clipped samples (never used), or None.
    pub saturated: Option<&'a [bool]>,
    /// (P,) pixels that take part.
    pub mask: &'a [bool],
}

/// The two sky rounds: `first` (already removed from the frames) and the residual `second`.
#[derive(Clone, Copy)]
pub struct SkyRounds<'a> {
    /// The first round's sky (its unbounded term bounds the residual).
    pub first: &'a SkyField<'a>,
    /// The residual sky of the second round.
    pub second: &'a SkyField<'a>,
    /// `Some(sigma)`: the residual round is still to be applied (noise level [frame units],
    /// the bound's 3 sigma); None: the frames already hold it.
    pub residual_sigma: Option<f32>,
}

impl SkyRounds<'_> {
    fn check(&self, frames: usize, pixels: usize) -> KernelResult<()> {
        for (name, s) in [("first", self.first), ("second", self.second)] {
            s.check()?;
            if s.frames != frames || s.pixels != pixels {
                return Err(invalid(format!(
                    "{name} sky: expected {frames} frames of {pixels} pixels, got {} of {}",
                    s.frames, s.pixels
                )));
            }
        }
        Ok(())
    }
}

/// The settings of [`own_colour_sums`].
#[derive(Clone, Copy)]
pub struct ColourParams {
    /// Fewest own shadow frames of a pixel that takes part.
    pub min_frames: usize,
    /// Bounds of the per-channel scale `c`.
    pub bounds: (f64, f64),
}

/// Result of [`own_colour_sums`].
pub struct ColourSums {
    /// (P, 3) per-channel scale `c` fitted on all the pixel's shadow frames; NaN where the
    /// pixel has fewer than `min_frames` (or is outside the mask).
    pub scale: Vec<f64>,
    /// Pixels with enough shadow frames.
    pub pixels: usize,
    /// Held-out sum of squares without the correction (the residuals' own).
    pub e0: f64,
    /// Held-out sum of squares with `c` fitted on alternate shadow frames and scored on the
    /// others.
    pub e1: f64,
}

/// The residual round's term at one sample: `subtract_sky`'s `SkyBound::Residual` bound.
#[inline(always)]
fn residual_term(t: f32, s1: f32, v: f32, three_sigma: f32) -> f32 {
    t.max(-s1 - three_sigma).min(v.max(0.0) + three_sigma)
}

/// numpy's `maximum` / `minimum` (NaN propagates), for the colour bound.
#[inline(always)]
fn np_max(a: f32, b: f32) -> f32 {
    if a.is_nan() || b.is_nan() {
        f32::NAN
    } else {
        a.max(b)
    }
}

#[inline(always)]
fn np_min(a: f32, b: f32) -> f32 {
    if a.is_nan() || b.is_nan() {
        f32::NAN
    } else {
        a.min(b)
    }
}

/// `clip(num / den if den > 0 else 0, lo, hi)`.
#[inline(always)]
fn clipped_ratio(num: f64, den: f64, (lo, hi): (f64, f64)) -> f64 {
    let c = if den > 0.0 { num / den } else { 0.0 };
    c.max(lo).min(hi)
}

/// Per pixel, the fold sums `r.S`, `S.S`, `r.r` (per channel) over its own shadow frames
/// (alternate frames in the two folds, by time rank), `r` the frame after both sky rounds,
/// then the scale and the held-out sums.
///
/// `frames` is (F, P, 3); the residual round is applied on the fly where
/// `rounds.residual_sigma` is given (the frames are only read).
pub fn own_colour_sums(
    frames: &[f32],
    samples: &ShadowSamples,
    rounds: &SkyRounds,
    params: &ColourParams,
) -> KernelResult<ColourSums> {
    let (nf, np) = (rounds.first.frames, rounds.first.pixels);
    rounds.check(nf, np)?;
    check_len("frames", frames.len(), nf * np * 3)?;
    check_len("shadow", samples.shadow.len(), nf * np)?;
    if let Some(s) = samples.saturated {
        check_len("saturated", s.len(), nf * np)?;
    }
    check_len("mask", samples.mask.len(), np)?;
    let three_sigma = rounds.residual_sigma.map(|s| 3.0 * s);
    let mut scale = vec![f64::NAN; np * 3];
    let parts: Vec<(usize, f64, f64)> = scale
        .par_chunks_mut(CHUNK * 3)
        .enumerate()
        .map(|(k, out)| {
            let p0 = k * CHUNK;
            let len = out.len() / 3;
            let (mut pixels, mut e0, mut e1) = (0usize, 0.0f64, 0.0f64);
            for t0 in (0..len).step_by(SUBTRACT_TILE) {
                let t1 = (t0 + SUBTRACT_TILE).min(len);
                let n = t1 - t0;
                let prep = |s: &SkyField| -> Vec<PixelSky> {
                    (p0 + t0..p0 + t1).map(|p| s.prepare(p)).collect()
                };
                let (px1, px2) = (prep(rounds.first), prep(rounds.second));
                // [fold][r.S, S.S, r.r][channel] per pixel
                let mut sums = vec![[[[0.0f64; 3]; 3]; 2]; n];
                let mut fold = vec![false; n];
                let mut count = vec![0usize; n];
                for f in 0..nf {
                    let ft1 = rounds.first.frame_terms(f);
                    let ft2 = rounds.second.frame_terms(f);
                    let row = f * np + p0;
                    for i in 0..n {
                        let p = p0 + t0 + i;
                        if !samples.mask[p]
                            || !samples.shadow[row + t0 + i]
                            || samples.saturated.is_some_and(|s| s[row + t0 + i])
                        {
                            continue;
                        }
                        let s1 = rounds.first.value_fast(&ft1, &px1[i]);
                        let s2 = rounds.second.value_fast(&ft2, &px2[i]);
                        let v = &frames[3 * (f * np + p)..3 * (f * np + p) + 3];
                        let acc = &mut sums[i][fold[i] as usize];
                        for c in 0..3 {
                            let r = match three_sigma {
                                Some(ts) => v[c] - residual_term(s2[c], s1[c], v[c], ts),
                                None => v[c],
                            } as f64;
                            let t = (s1[c] + s2[c]) as f64;
                            acc[0][c] += r * t;
                            acc[1][c] += t * t;
                            acc[2][c] += r * r;
                        }
                        fold[i] = !fold[i];
                        count[i] += 1;
                    }
                }
                for i in 0..n {
                    if count[i] < params.min_frames {
                        continue;
                    }
                    pixels += 1;
                    let s = &sums[i];
                    for c in 0..3 {
                        let (rt, tt, rr) = (
                            [s[0][0][c], s[1][0][c]],
                            [s[0][1][c], s[1][1][c]],
                            [s[0][2][c], s[1][2][c]],
                        );
                        out[3 * (t0 + i) + c] =
                            clipped_ratio(rt[0] + rt[1], tt[0] + tt[1], params.bounds);
                        e0 += rr[0] + rr[1];
                        for k in 0..2 {
                            let ck = clipped_ratio(rt[k], tt[k], params.bounds);
                            let o = 1 - k;
                            e1 += rr[o] - 2.0 * ck * rt[o] + ck * ck * tt[o];
                        }
                    }
                }
            }
            (pixels, e0, e1)
        })
        .collect();
    let (pixels, e0, e1) = parts
        .iter()
        .fold((0, 0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1, a.2 + b.2));
    Ok(ColourSums {
        scale,
        pixels,
        e0,
        e1,
    })
}

/// The per-channel colour correction `c S_f` of [`apply_sky_rounds`].
#[derive(Clone, Copy)]
pub struct ColourCorrection<'a> {
    /// (P, 3) the scale `c` per pixel and channel.
    pub scale: &'a [f32],
    /// (P,) pixels that take the correction.
    pub apply: &'a [bool],
    /// The lowest value a corrected sample may reach (where it was above) [frame units]:
    /// minus 3 noise sigma.
    pub floor: f32,
}

/// Apply the residual round (where `rounds.residual_sigma` is given) and the colour
/// correction (where given) to the pixels `pixels` of `frames` (F, P, 3) in place, frame by
/// frame; the same is subtracted from `extra` (F, pixels.len(), 3) when given (e.g. the
/// diffuse component, or a row block of it read from disk).
///
/// The correction `c S_f` is bounded as the sky's own bound: never more than the sample
/// shows above `floor`, `min(c S_f, max(I_f - floor, 0))` (numpy's NaN rules).
/// Returns (pixels.len(), 3): the sum over frames of the correction removed (0 where none).
pub fn apply_sky_rounds(
    frames: &mut [f32],
    extra: Option<&mut [f32]>,
    pixels: Range<usize>,
    rounds: &SkyRounds,
    colour: Option<&ColourCorrection>,
) -> KernelResult<Vec<f64>> {
    let (nf, np) = (rounds.first.frames, rounds.first.pixels);
    rounds.check(nf, np)?;
    check_len("frames", frames.len(), nf * np * 3)?;
    if pixels.start > pixels.end || pixels.end > np {
        return Err(invalid(format!(
            "pixels: range {}..{} outside 0..{np}",
            pixels.start, pixels.end
        )));
    }
    let width = pixels.end - pixels.start;
    if let Some(e) = extra.as_deref() {
        check_len("extra", e.len(), nf * width * 3)?;
    }
    if let Some(c) = colour {
        check_len("scale", c.scale.len(), np * 3)?;
        check_len("apply", c.apply.len(), np)?;
    }
    let three_sigma = rounds.residual_sigma.map(|s| 3.0 * s);
    let mut total = vec![0.0f64; width * 3];
    if width == 0 || nf == 0 {
        return Ok(total);
    }
    // Pixel chunks across all frames (disjoint borrows of each frame's range).
    let nchunks = width.div_ceil(CHUNK);
    let mut chunks: Vec<Vec<&mut [f32]>> = (0..nchunks).map(|_| Vec::with_capacity(nf)).collect();
    for fr in frames.chunks_mut(np * 3) {
        for (k, c) in fr[3 * pixels.start..3 * pixels.end]
            .chunks_mut(CHUNK * 3)
            .enumerate()
        {
            chunks[k].push(c);
        }
    }
    let mut extra_chunks: Vec<Vec<&mut [f32]>> = (0..nchunks).map(|_| Vec::new()).collect();
    if let Some(e) = extra {
        for fr in e.chunks_mut(width * 3) {
            for (k, c) in fr.chunks_mut(CHUNK * 3).enumerate() {
                extra_chunks[k].push(c);
            }
        }
    }
    chunks
        .into_par_iter()
        .zip(extra_chunks.into_par_iter())
        .zip(total.par_chunks_mut(CHUNK * 3))
        .enumerate()
        .for_each(|(k, ((mut frs, mut exs), tot))| {
            let p0 = pixels.start + k * CHUNK;
            let len = tot.len() / 3;
            for t0 in (0..len).step_by(SUBTRACT_TILE) {
                let t1 = (t0 + SUBTRACT_TILE).min(len);
                let prep = |s: &SkyField| -> Vec<PixelSky> {
                    (p0 + t0..p0 + t1).map(|p| s.prepare(p)).collect()
                };
                let (px1, px2) = (prep(rounds.first), prep(rounds.second));
                for (f, fr) in frs.iter_mut().enumerate() {
                    let mut ex = exs.get_mut(f);
                    let ft1 = rounds.first.frame_terms(f);
                    let ft2 = rounds.second.frame_terms(f);
                    for i in t0..t1 {
                        let p = p0 + i;
                        let corrected = colour.filter(|c| c.apply[p]);
                        if three_sigma.is_none() && corrected.is_none() {
                            continue;
                        }
                        let s1 = rounds.first.value_fast(&ft1, &px1[i - t0]);
                        let s2 = rounds.second.value_fast(&ft2, &px2[i - t0]);
                        let v = &mut fr[3 * i..3 * i + 3];
                        for c in 0..3 {
                            if let Some(ts) = three_sigma {
                                let tc = residual_term(s2[c], s1[c], v[c], ts);
                                v[c] -= tc;
                                if let Some(e) = ex.as_deref_mut() {
                                    e[3 * i + c] -= tc;
                                }
                            }
                            if let Some(cc) = corrected {
                                let corr = cc.scale[3 * p + c] * (s1[c] + s2[c]);
                                let corr = np_min(corr, np_max(v[c] - cc.floor, 0.0));
                                v[c] -= corr;
                                if let Some(e) = ex.as_deref_mut() {
                                    e[3 * i + c] -= corr;
                                }
                                tot[3 * i + c] += corr as f64;
                            }
                        }
                    }
                }
            }
        });
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::super::NormalSky;
    use super::*;

    /// A field of `np` pixels over `nf` frames: odd pixels take an order-1 normal model.
    struct FieldData {
        profile: Vec<f32>,
        term: Vec<f32>,
        normals: Vec<f32>,
        albedo: Vec<f32>,
        coeffs: Vec<f32>,
        use_model: Vec<bool>,
    }

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64) / ((1u64 << 53) as f64)
    }

    fn field_data(nf: usize, np: usize, level: f64, seed: &mut u64) -> FieldData {
        let profile = (0..nf * 3)
            .map(|i| (0.6 + 0.8 * ((i / 3) as f64 / nf as f64)) as f32)
            .collect();
        let term = (0..np * 3)
            .map(|_| (level * (0.5 + lcg(seed))) as f32)
            .collect();
        let mut normals = Vec::with_capacity(np * 3);
        for _ in 0..np {
            let (x, y) = (lcg(seed) - 0.5, lcg(seed) - 0.5);
            let z = -(1.0 - x * x - y * y).sqrt();
            normals.extend([x as f32, y as f32, z as f32]);
        }
        let albedo = (0..np * 3)
            .map(|_| (0.2 + 0.5 * lcg(seed)) as f32)
            .collect();
        let coeffs = (0..nf * 4 * 3)
            .map(|i| {
                (level
                    * if i % 12 < 3 {
                        1.0
                    } else {
                        0.2 * (lcg(seed) - 0.5)
                    }) as f32
            })
            .collect();
        let use_model = (0..np).map(|p| p % 2 == 1).collect();
        FieldData {
            profile,
            term,
            normals,
            albedo,
            coeffs,
            use_model,
        }
    }

    fn field(d: &FieldData, nf: usize, np: usize) -> SkyField<'_> {
        SkyField {
            frames: nf,
            pixels: np,
            profile: &d.profile,
            term: &d.term,
            model: Some((
                NormalSky {
                    normals: &d.normals,
                    albedo: &d.albedo,
                    scale: None,
                    coeffs: &d.coeffs,
                    order: 1,
                },
                &d.use_model,
            )),
        }
    }

    #[test]
    fn recovers_a_known_scale_and_removes_it_everywhere() {
        // frames = sun light (lit frames only) + c_true S_f: the sums must give c_true, the
        // held-out test must pass, and the correction must leave the sun's light alone.
        let (nf, np) = (10, 5000);
        let mut seed = 7;
        let d1 = field_data(nf, np, 0.05, &mut seed);
        let d2 = field_data(nf, np, 0.0, &mut seed); // no residual
        let (f1, f2) = (field(&d1, nf, np), field(&d2, nf, np));
        let c_true: Vec<f32> = (0..np * 3)
            .map(|_| (0.4 * lcg(&mut seed) - 0.1) as f32)
            .collect();
        let shadow: Vec<bool> = (0..nf * np).map(|i| (i / np) % 3 == (i % np) % 3).collect();
        let mut frames = vec![0.0f32; nf * np * 3];
        let mut sun = vec![0.0f32; nf * np * 3];
        for f in 0..nf {
            for p in 0..np {
                let (a, b) = (f1.value(f, p), f2.value(f, p));
                for c in 0..3 {
                    let i = 3 * (f * np + p) + c;
                    sun[i] = if shadow[f * np + p] { 0.0 } else { 0.3 };
                    frames[i] = sun[i] + c_true[3 * p + c] * (a[c] + b[c]);
                }
            }
        }
        let mask = vec![true; np];
        let samples = ShadowSamples {
            shadow: &shadow,
            saturated: None,
            mask: &mask,
        };
        let rounds = SkyRounds {
            first: &f1,
            second: &f2,
            residual_sigma: None,
        };
        let params = ColourParams {
            min_frames: 3,
            bounds: (-0.5, 1.0),
        };
        let sums = own_colour_sums(&frames, &samples, &rounds, &params).unwrap();
        assert_eq!(sums.pixels, np); // every pixel has 3-4 shadow frames of 10
        for (a, b) in sums.scale.iter().zip(&c_true) {
            assert!((a - *b as f64).abs() < 1e-5, "{a} vs {b}");
        }
        // an exact model: the held-out residual is ~0 against the residual's own
        assert!(sums.e1 < 1e-6 * sums.e0, "{} vs {}", sums.e1, sums.e0);
        let scale: Vec<f32> = sums.scale.iter().map(|&s| s as f32).collect();
        let colour = ColourCorrection {
            scale: &scale,
            apply: &mask,
            floor: -1e-3,
        };
        let mut extra = frames.clone();
        let tot =
            apply_sky_rounds(&mut frames, Some(&mut extra), 0..np, &rounds, Some(&colour)).unwrap();
        for (i, (v, s)) in frames.iter().zip(&sun).enumerate() {
            assert!((v - s).abs() < 1e-5, "sample {i}: {v} vs {s}");
        }
        assert_eq!(frames, extra);
        // the totals are the correction summed over the frames
        let p = 17;
        let want: f64 = (0..nf)
            .map(|f| (c_true[3 * p] * (f1.value(f, p)[0] + f2.value(f, p)[0])) as f64)
            .sum();
        assert!((tot[3 * p] - want).abs() < 1e-5, "{} vs {want}", tot[3 * p]);
    }

    #[test]
    fn the_residual_round_matches_subtract_sky_and_ranges_compose() {
        // With the residual round and no correction, applying block by block must give the
        // bits of `subtract_sky` with the residual bound on the whole stack.
        let (nf, np) = (6, 9000);
        let mut seed = 11;
        let d1 = field_data(nf, np, 0.05, &mut seed);
        let d2 = field_data(nf, np, 0.01, &mut seed);
        let (f1, f2) = (field(&d1, nf, np), field(&d2, nf, np));
        let frames: Vec<f32> = (0..nf * np * 3)
            .map(|_| (lcg(&mut seed) - 0.1) as f32)
            .collect();
        let mut want = frames.clone();
        let mut want_extra = frames.clone();
        super::super::subtract_sky(
            &mut want,
            Some(&mut want_extra),
            &f2,
            super::super::SkyBound::Residual(&f1),
            1e-3,
        )
        .unwrap();
        let rounds = SkyRounds {
            first: &f1,
            second: &f2,
            residual_sigma: Some(1e-3),
        };
        let mut got = frames.clone();
        for (a, b) in [(0, 4000), (4000, 4001), (4001, np)] {
            let mut ex: Vec<f32> = (0..nf)
                .flat_map(|f| frames[3 * (f * np + a)..3 * (f * np + b)].to_vec())
                .collect();
            let tot = apply_sky_rounds(&mut got, Some(&mut ex), a..b, &rounds, None).unwrap();
            assert!(tot.iter().all(|&t| t == 0.0));
            for f in 0..nf {
                assert_eq!(
                    &ex[3 * f * (b - a)..3 * (f + 1) * (b - a)],
                    &want_extra[3 * (f * np + a)..3 * (f * np + b)]
                );
            }
        }
        assert_eq!(got, want);
        assert!(apply_sky_rounds(&mut got, None, 5..np + 1, &rounds, None).is_err());
    }

    #[test]
    fn sums_on_the_fly_equal_sums_after_the_residual_round() {
        let (nf, np) = (8, 3000);
        let mut seed = 5;
        let d1 = field_data(nf, np, 0.05, &mut seed);
        let d2 = field_data(nf, np, 0.01, &mut seed);
        let (f1, f2) = (field(&d1, nf, np), field(&d2, nf, np));
        let frames: Vec<f32> = (0..nf * np * 3)
            .map(|_| (0.1 * lcg(&mut seed)) as f32)
            .collect();
        let shadow: Vec<bool> = (0..nf * np).map(|_| lcg(&mut seed) < 0.5).collect();
        let saturated: Vec<bool> = (0..nf * np).map(|_| lcg(&mut seed) < 0.05).collect();
        let mask: Vec<bool> = (0..np).map(|p| p % 7 != 0).collect();
        let samples = ShadowSamples {
            shadow: &shadow,
            saturated: Some(&saturated),
            mask: &mask,
        };
        let params = ColourParams {
            min_frames: 3,
            bounds: (-0.5, 1.0),
        };
        let on_the_fly = SkyRounds {
            first: &f1,
            second: &f2,
            residual_sigma: Some(2e-3),
        };
        let a = own_colour_sums(&frames, &samples, &on_the_fly, &params).unwrap();
        let mut after = frames.clone();
        apply_sky_rounds(&mut after, None, 0..np, &on_the_fly, None).unwrap();
        let done = SkyRounds {
            residual_sigma: None,
            ..on_the_fly
        };
        let b = own_colour_sums(&after, &samples, &done, &params).unwrap();
        assert_eq!((a.pixels, a.e0, a.e1), (b.pixels, b.e0, b.e1));
        assert_eq!(
            a.scale.iter().map(|s| s.to_bits()).collect::<Vec<_>>(),
            b.scale.iter().map(|s| s.to_bits()).collect::<Vec<_>>()
        );
        // masked-out pixels and those with too few samples have no scale
        assert!(a.scale[0].is_nan());
        assert!(a.pixels > 0 && a.pixels < np);
    }
}
