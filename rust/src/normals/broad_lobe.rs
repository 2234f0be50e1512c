//! Broad-highlight normal refit with the thesis's reflection model (EQ27).
//!
//! Per pixel, the simplified Torrance-Sparrow model on the luminance the
//! normal fit saw,
//! `I_f = a E_f max(0, n.s_f) + b E_f exp(-alpha_f^2 / (2 sigma^2)) / max(v.n, 0.05)`,
//! `alpha_f` the angle between `n` and the half vector of `s_f` and the view
//! `v`, parametrised by `(theta, phi, a, b)` (`n = (sin t cos p, sin t sin p,
//! cos t)`), fitted by robust Levenberg-Marquardt (Huber weights at 3 noise
//! sigma, analytic Jacobian, lambda 1e-3 scaled by 0.3 on a lower cost and by
//! 10 otherwise) from the normal fit's normal and albedo, once per lobe width;
//! the lowest robust cost wins. The fit's cast-shadow frames (below half its
//! Lambertian prediction) stay out. The port of the NumPy reference
//! `solargonio.outdoor._broad_lobe_fit_numpy`; f64 throughout.

use super::V3;
use crate::error::{KernelError, KernelResult};
use rayon::prelude::*;

/// The per-pixel data of the refit, pixel-major.
pub struct BroadLobeInput<'a> {
    /// Frames per pixel.
    pub frames: usize,
    /// Luminance `(N, F)`.
    pub luminance: &'a [f32],
    /// Frames the fit used `(N, F)`.
    pub valid: &'a [bool],
    /// The fit's normals `(N, 3)` (the start, and the answer where the refit fails).
    pub normals: &'a [f64],
    /// The fit's albedo `(N,)` (the start of `a`).
    pub albedo: &'a [f64],
    /// Per-frame irradiance `(F,)` in the albedo's units.
    pub irradiance: &'a [f64],
    /// Sun vectors `(F,)` toward the sun (normalised here).
    pub sun: &'a [V3],
    /// Unit view vectors toward the camera `(N, 3)`, or None for `(0, 0, -1)`.
    pub view: Option<&'a [f64]>,
}

/// The settings of the refit.
pub struct BroadLobeParams<'a> {
    /// Lobe widths sigma_alpha tried [rad].
    pub sigmas: &'a [f64],
    /// Levenberg-Marquardt iterations per width.
    pub iterations: usize,
    /// Image noise sigma (the Huber threshold is 3 of it).
    pub noise_sigma: f64,
}

/// Pixels per rayon task.
const CHUNK: usize = 64;

/// The refitted unit normals `(N, 3)` (float32, the fit's where the refit fails).
pub fn broad_lobe_normals(
    input: &BroadLobeInput<'_>,
    params: &BroadLobeParams<'_>,
) -> KernelResult<Vec<f32>> {
    let f = input.frames;
    let n = input.albedo.len();
    let bad = |what: &str| Err(KernelError::InvalidInput(what.to_string()));
    if input.luminance.len() != n * f || input.valid.len() != n * f {
        return bad("luminance, valid: expected (N, F) with N the albedo's length");
    }
    if input.normals.len() != 3 * n {
        return bad("normals: expected (N, 3)");
    }
    if input.irradiance.len() != f || input.sun.len() != f {
        return bad("irradiance, sun: expected F entries");
    }
    if input.view.is_some_and(|v| v.len() != 3 * n) {
        return bad("view: expected (N, 3)");
    }
    if params.sigmas.is_empty() || params.sigmas.iter().any(|s| !(*s > 0.0)) {
        return bad("sigmas: expected positive lobe widths");
    }
    let sun: Vec<V3> = input
        .sun
        .iter()
        .map(|s| {
            let l = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
            [s[0] / l, s[1] / l, s[2] / l]
        })
        .collect();
    let mut out = vec![0f32; 3 * n];
    out.par_chunks_mut(3 * CHUNK)
        .enumerate()
        .for_each(|(ci, chunk)| {
            let mut scratch = Scratch::new(f);
            for (k, o) in chunk.chunks_mut(3).enumerate() {
                let i = ci * CHUNK + k;
                let nn = refit_pixel(input, params, &sun, i, &mut scratch);
                o.copy_from_slice(&nn);
            }
        });
    Ok(out)
}

struct Scratch {
    y: Vec<f64>,
    w: Vec<f64>,
    h: Vec<V3>,
    r: Vec<f64>,
    j: Vec<[f64; 4]>,
    r_q: Vec<f64>,
    j_q: Vec<[f64; 4]>,
}

impl Scratch {
    fn new(f: usize) -> Self {
        Scratch {
            y: vec![0.0; f],
            w: vec![0.0; f],
            h: vec![[0.0; 3]; f],
            r: vec![0.0; f],
            j: vec![[0.0; 4]; f],
            r_q: vec![0.0; f],
            j_q: vec![[0.0; 4]; f],
        }
    }
}

fn dot(a: &V3, b: &V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `n`, `dn/dtheta`, `dn/dphi`.
fn frame(theta: f64, phi: f64) -> (V3, V3, V3) {
    let (st, ct) = theta.sin_cos();
    let (sp, cp) = phi.sin_cos();
    (
        [st * cp, st * sp, ct],
        [ct * cp, ct * sp, -st],
        [-st * sp, st * cp, 0.0],
    )
}

/// Residuals `y - pred` into `r` and the Jacobian of `pred` into `j`.
#[allow(clippy::too_many_arguments)]
fn model(
    p: &[f64; 4],
    sigma: f64,
    sun: &[V3],
    e: &[f64],
    h: &[V3],
    v: &V3,
    y: &[f64],
    r: &mut [f64],
    j: &mut [[f64; 4]],
) {
    let (n, n_t, n_p) = frame(p[0], p[1]);
    let vn = dot(v, &n);
    let cos_r = vn.max(0.05);
    let two_s2 = 2.0 * sigma * sigma;
    let d_cos_r = if vn > 0.05 {
        [dot(v, &n_t), dot(v, &n_p)]
    } else {
        [0.0, 0.0]
    };
    for fi in 0..sun.len() {
        let s = &sun[fi];
        let ns = dot(s, &n);
        let lit = ns > 0.0;
        let c = dot(&h[fi], &n).clamp(-1.0, 1.0);
        let alpha = c.acos();
        let lobe = (-(alpha * alpha) / two_s2).exp() / cos_r;
        let ef = e[fi];
        let ns_lit = if lit { ns } else { 0.0 };
        r[fi] = y[fi] - (p[2] * ef * ns_lit + p[3] * ef * lobe);
        let sin_a = (1.0 - c * c).max(0.0).sqrt();
        let a_over_sin = if sin_a > 1e-6 {
            alpha / sin_a.max(1e-300)
        } else {
            1.0
        };
        let jr = &mut j[fi];
        for (k, dn) in [&n_t, &n_p].into_iter().enumerate() {
            let d_ns = if lit { dot(s, dn) } else { 0.0 };
            let d_alpha2 = -2.0 * a_over_sin * dot(&h[fi], dn);
            let d_lobe = lobe * (-d_alpha2 / two_s2 - d_cos_r[k] / cos_r);
            jr[k] = p[2] * ef * d_ns + p[3] * ef * d_lobe;
        }
        jr[2] = ef * ns_lit;
        jr[3] = ef * lobe;
    }
}

fn huber_cost(r: &[f64], w: &[f64], huber: f64) -> f64 {
    r.iter()
        .zip(w)
        .map(|(&ri, &wi)| {
            let a = ri.abs();
            wi * if a <= huber {
                0.5 * ri * ri
            } else {
                huber * (a - 0.5 * huber)
            }
        })
        .sum()
}

/// Solves the 4x4 system by Gaussian elimination with partial pivoting (LAPACK gesv's
/// LU); a singular matrix gives non-finite steps, which the cost test rejects.
fn solve4(mut a: [[f64; 4]; 4], mut b: [f64; 4]) -> [f64; 4] {
    for col in 0..4 {
        let mut piv = col;
        for row in col + 1..4 {
            if a[row][col].abs() > a[piv][col].abs() {
                piv = row;
            }
        }
        a.swap(col, piv);
        b.swap(col, piv);
        for row in col + 1..4 {
            let m = a[row][col] / a[col][col];
            for k in col..4 {
                a[row][k] -= m * a[col][k];
            }
            b[row] -= m * b[col];
        }
    }
    let mut x = [0.0; 4];
    for row in (0..4).rev() {
        let mut acc = b[row];
        for k in row + 1..4 {
            acc -= a[row][k] * x[k];
        }
        x[row] = acc / a[row][row];
    }
    x
}

fn refit_pixel(
    input: &BroadLobeInput<'_>,
    params: &BroadLobeParams<'_>,
    sun: &[V3],
    i: usize,
    sc: &mut Scratch,
) -> [f32; 3] {
    let f = input.frames;
    let e = input.irradiance;
    let n0 = [
        input.normals[3 * i],
        input.normals[3 * i + 1],
        input.normals[3 * i + 2],
    ];
    let a0 = input.albedo[i];
    let v = match input.view {
        Some(vs) => [vs[3 * i], vs[3 * i + 1], vs[3 * i + 2]],
        None => [0.0, 0.0, -1.0],
    };
    for fi in 0..f {
        let y = input.luminance[i * f + fi] as f64;
        let pred0 = a0 * e[fi] * dot(&sun[fi], &n0).max(0.0);
        let cast = pred0 > 0.0 && y < 0.5 * pred0; // the fit's cast shadows stay out
        sc.y[fi] = y;
        sc.w[fi] = if input.valid[i * f + fi] && !cast {
            1.0
        } else {
            0.0
        };
        let s = &sun[fi];
        let hv = [s[0] + v[0], s[1] + v[1], s[2] + v[2]];
        let l = dot(&hv, &hv).sqrt().max(1e-12);
        sc.h[fi] = [hv[0] / l, hv[1] / l, hv[2] / l];
    }
    let huber = 3.0 * params.noise_sigma;
    let start = [n0[2].clamp(-1.0, 1.0).acos(), n0[1].atan2(n0[0]), a0, 0.0];
    let mut best = start;
    let mut best_cost = f64::INFINITY;
    for &sigma in params.sigmas {
        let mut p = start;
        let mut lam = 1e-3;
        model(&p, sigma, sun, e, &sc.h, &v, &sc.y, &mut sc.r, &mut sc.j);
        let mut c = huber_cost(&sc.r, &sc.w, huber);
        for _ in 0..params.iterations {
            let mut a = [[0.0; 4]; 4];
            let mut g = [0.0; 4];
            for fi in 0..f {
                let r = sc.r[fi];
                let ar = r.abs();
                let wr = sc.w[fi]
                    * if ar <= huber {
                        1.0
                    } else {
                        huber / ar.max(1e-300)
                    };
                let jf = &sc.j[fi];
                for k in 0..4 {
                    let jw = jf[k] * wr;
                    for m in k..4 {
                        a[k][m] += jw * jf[m];
                    }
                    g[k] += jw * r;
                }
            }
            for k in 0..4 {
                for m in 0..k {
                    a[k][m] = a[m][k];
                }
                a[k][k] += lam * a[k][k] + 1e-12;
            }
            let dp = solve4(a, g);
            let mut q = [p[0] + dp[0], p[1] + dp[1], p[2] + dp[2], p[3] + dp[3]];
            for qk in &mut q[2..] {
                // np.maximum keeps NaN (f64::max would not)
                if *qk < 0.0 {
                    *qk = 0.0;
                }
            }
            model(
                &q,
                sigma,
                sun,
                e,
                &sc.h,
                &v,
                &sc.y,
                &mut sc.r_q,
                &mut sc.j_q,
            );
            let c_q = huber_cost(&sc.r_q, &sc.w, huber);
            if c_q < c {
                p = q;
                c = c_q;
                std::mem::swap(&mut sc.r, &mut sc.r_q);
                std::mem::swap(&mut sc.j, &mut sc.j_q);
                lam *= 0.3;
            } else {
                lam *= 10.0;
            }
        }
        if c < best_cost {
            best = p;
            best_cost = c;
        }
    }
    let (n, _, _) = frame(best[0], best[1]);
    let ok = n.iter().all(|x| x.is_finite()) && best[2].is_finite() && best[2] > 0.0;
    let chosen = if ok { n } else { n0 };
    [chosen[0] as f32, chosen[1] as f32, chosen[2] as f32]
}

use crate::separation::nan_to_num;
use crate::sky::LUMA;

/// The luminance `rgb . LUMA` as numpy's float32 `matmul` gives it on this platform: a
/// fused multiply-add per term, `fma(b, Lb, fma(g, Lg, r Lr))` (checked bit for bit against
/// `stack @ _LUMA` on the 1 MP bench stack, 75 M samples).
#[inline(always)]
fn luminance_fma(rgb: &[f32]) -> f32 {
    rgb[2].mul_add(LUMA[2], rgb[1].mul_add(LUMA[1], rgb[0] * LUMA[0]))
}

/// One chunk of pixels of [`broad_highlight_counts`].
struct CountChunk<'a> {
    luminance: &'a [f32],
    valid: &'a [bool],
    diffuse: &'a [f32],
    frames: usize,
    np: usize,
    width: usize,
    p0: usize,
    i0: usize,
    bright_share: f32,
    specular_level: f32,
}

impl CountChunk<'_> {
    /// The counts of pixels `p0 + i0 ..` into `nb`, `ns` (their length).
    #[inline(always)]
    fn count(&self, nb: &mut [i32], ns: &mut [i32]) {
        let (frames, np, width, i0) = (self.frames, self.np, self.width, self.i0);
        let len = nb.len();
        let mut peak = vec![f32::NEG_INFINITY; len];
        for f in 0..frames {
            let row = &self.luminance[f * np + self.p0 + i0..][..len];
            for (pk, &v) in peak.iter_mut().zip(row) {
                // numpy's max: NaN wins
                if v.is_nan() || v > *pk {
                    *pk = if pk.is_nan() { *pk } else { v };
                }
            }
        }
        for f in 0..frames {
            let base = f * np + self.p0 + i0;
            let lum = &self.luminance[base..base + len];
            let ok = &self.valid[base..base + len];
            let d = &self.diffuse[3 * (f * width + i0)..3 * (f * width + i0 + len)];
            for i in 0..len {
                let bright = ok[i] && lum[i] > self.bright_share * peak[i];
                if !bright {
                    continue;
                }
                nb[i] += 1;
                let rgb = [
                    nan_to_num(d[3 * i]),
                    nan_to_num(d[3 * i + 1]),
                    nan_to_num(d[3 * i + 2]),
                ];
                let spec = lum[i] - luminance_fma(&rgb);
                if spec > self.specular_level * lum[i].abs() {
                    ns[i] += 1;
                }
            }
        }
    }

    /// [`CountChunk::count`] with the CPU's fused multiply-add instruction (without it
    /// `mul_add` is a library call; the same correctly rounded result either way).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "fma")]
    unsafe fn count_fma(&self, nb: &mut [i32], ns: &mut [i32]) {
        self.count(nb, ns)
    }
}

/// The detection of broad highlights (the Python `_broad_highlight_counts`), per pixel of
/// `pixels` (a range of the P = H W pixels): over its valid frames (`valid`, (F, P)) brighter
/// than `bright_share` of its peak luminance (`luminance`, (F, P), 0 where invalid), how many
/// (`n_bright`) and how many of those with the separated specular `lum - lum(diffuse)` above
/// `specular_level |lum|` (`n_spec`). `diffuse` is (F, pixels.len(), 3) (NaN read as 0).
/// Returns `(n_bright, n_spec)`, each `pixels.len()` long.
pub fn broad_highlight_counts(
    luminance: &[f32],
    valid: &[bool],
    diffuse: &[f32],
    frames: usize,
    pixels: std::ops::Range<usize>,
    bright_share: f32,
    specular_level: f32,
) -> KernelResult<(Vec<i32>, Vec<i32>)> {
    let np = luminance.len().checked_div(frames).unwrap_or(0);
    if luminance.len() != frames * np || valid.len() != frames * np {
        return Err(KernelError::InvalidInput(format!(
            "luminance / valid: expected {frames} frames of equal size, got {} and {} samples",
            luminance.len(),
            valid.len()
        )));
    }
    if pixels.start > pixels.end || pixels.end > np {
        return Err(KernelError::InvalidInput(format!(
            "pixels: range {}..{} outside 0..{np}",
            pixels.start, pixels.end
        )));
    }
    let width = pixels.end - pixels.start;
    if diffuse.len() != frames * width * 3 {
        return Err(KernelError::InvalidInput(format!(
            "diffuse: expected {} values ({frames} frames x {width} pixels x 3), got {}",
            frames * width * 3,
            diffuse.len()
        )));
    }
    let mut n_bright = vec![0i32; width];
    let mut n_spec = vec![0i32; width];
    const CHUNK: usize = 4096;
    #[cfg(target_arch = "x86_64")]
    let fma = std::arch::is_x86_feature_detected!("fma");
    n_bright
        .par_chunks_mut(CHUNK)
        .zip(n_spec.par_chunks_mut(CHUNK))
        .enumerate()
        .for_each(|(k, (nb, ns))| {
            let chunk = CountChunk {
                luminance,
                valid,
                diffuse,
                frames,
                np,
                width,
                p0: pixels.start,
                i0: k * CHUNK,
                bright_share,
                specular_level,
            };
            #[cfg(target_arch = "x86_64")]
            if fma {
                // SAFETY: `fma` is true only where the CPU reports FMA.
                unsafe { chunk.count_fma(nb, ns) };
                return;
            }
            chunk.count(nb, ns);
        });
    Ok((n_bright, n_spec))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pixel rendered with the model itself (no noise): the refit from a normal 8 deg
    /// off finds the true normal (the model is exact, so within 1e-4 rad after 6
    /// LM steps per width) and the failure path returns the fit's normal.
    #[test]
    fn recovers_a_rendered_lobe() {
        let frames = 24;
        let sun: Vec<V3> = (0..frames)
            .map(|k| {
                let az = -1.2 + 2.4 * k as f64 / (frames - 1) as f64;
                let el: f64 = 0.5;
                [el.cos() * az.sin(), -el.sin(), -el.cos() * az.cos()]
            })
            .collect();
        let e: Vec<f64> = (0..frames).map(|k| 1.0 + 0.01 * k as f64).collect();
        let (n_true, _, _) = frame(2.6, 1.9);
        let v = [0.0, 0.0, -1.0];
        let sigma = 0.3;
        let (a, b) = (0.6, 0.3);
        let lum: Vec<f32> = (0..frames)
            .map(|k| {
                let s = sun[k];
                let hv = [s[0] + v[0], s[1] + v[1], s[2] + v[2]];
                let l = dot(&hv, &hv).sqrt();
                let c = (dot(&hv, &n_true) / l).clamp(-1.0, 1.0);
                let lobe = (-(c.acos().powi(2)) / (2.0 * sigma * sigma)).exp()
                    / dot(&v, &n_true).max(0.05);
                (a * e[k] * dot(&s, &n_true).max(0.0) + b * e[k] * lobe) as f32
            })
            .collect();
        let (n_start, _, _) = frame(2.6 + 0.1, 1.9 + 0.1);
        let valid = vec![true; frames];
        let input = BroadLobeInput {
            frames,
            luminance: &lum,
            valid: &valid,
            normals: &n_start,
            albedo: &[a],
            irradiance: &e,
            sun: &sun,
            view: None,
        };
        let params = BroadLobeParams {
            sigmas: &[0.12, 0.3],
            iterations: 6,
            noise_sigma: 1e-3,
        };
        let out = broad_lobe_normals(&input, &params).unwrap();
        let got = [out[0] as f64, out[1] as f64, out[2] as f64];
        let ang = dot(&got, &n_true).clamp(-1.0, 1.0).acos();
        assert!(ang < 1e-4, "angle {ang}");
        // a zero albedo start with no signal: the fit's normal comes back
        let zero = vec![0f32; frames];
        let input0 = BroadLobeInput {
            luminance: &zero,
            albedo: &[0.0],
            ..input
        };
        let out0 = broad_lobe_normals(&input0, &params).unwrap();
        for k in 0..3 {
            assert_eq!(out0[k], n_start[k] as f32);
        }
    }

    #[test]
    fn broad_highlight_counts_count_bright_specular_frames() {
        // 2 pixels x 4 frames: pixel 0 peaks at 1.0 (bright above 0.2: frames 1-3), its
        // diffuse explains frame 1 only; pixel 1 has an invalid frame and a NaN diffuse.
        let lum = [0.1f32, 0.5, 0.5, 0.5, 1.0, 0.5, 0.3, 0.0];
        let valid = [true, true, true, true, true, false, true, true];
        // frames-major (F, 2, 3): grey diffuse of luminance v is (v, v, v)
        let grey = |v: f32| [v, v, v];
        let mut diffuse = Vec::new();
        for px in [
            grey(0.1),
            grey(0.5),
            grey(0.5),
            grey(0.1),
            grey(0.2),
            grey(f32::NAN),
            grey(0.3),
            grey(0.0),
        ] {
            diffuse.extend(px);
        }
        // frame-major layout: frame f holds pixels 0 and 1
        let lum_fm: Vec<f32> = (0..4).flat_map(|f| [lum[f], lum[4 + f]]).collect();
        let valid_fm: Vec<bool> = (0..4).flat_map(|f| [valid[f], valid[4 + f]]).collect();
        let diffuse_fm: Vec<f32> = (0..4)
            .flat_map(|f| {
                diffuse[3 * f..3 * f + 3]
                    .iter()
                    .chain(&diffuse[12 + 3 * f..12 + 3 * f + 3])
                    .copied()
                    .collect::<Vec<_>>()
            })
            .collect();
        let (nb, ns) =
            broad_highlight_counts(&lum_fm, &valid_fm, &diffuse_fm, 4, 0..2, 0.2, 0.1).unwrap();
        // pixel 0: peak 1.0 -> bright: frames 1, 2, 3 (0.5 > 0.2); specular above 0.1 |lum|:
        // frame 3 (0.5 - 0.1); frame 1 and 2 are explained by the diffuse.
        // pixel 1: peak 1.0 (frame 0) -> bright: frame 0 (1.0, diffuse 0.2: specular), frame
        // 2 (0.3, explained); frame 1 invalid, frame 3 dark.
        assert_eq!(nb, vec![3, 2]);
        assert_eq!(ns, vec![1, 1]);
        let (nb1, ns1) =
            broad_highlight_counts(&lum_fm, &valid_fm, &diffuse_fm[..0], 4, 1..1, 0.2, 0.1)
                .unwrap();
        assert!(nb1.is_empty() && ns1.is_empty());
        assert!(
            broad_highlight_counts(&lum_fm, &valid_fm, &diffuse_fm, 4, 0..3, 0.2, 0.1).is_err()
        );
    }
}
