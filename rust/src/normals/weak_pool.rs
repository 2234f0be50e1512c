//! The weak component of each normal pooled over the neighbours that agree with it: a
//! piecewise-smooth prior applied only along the direction the pixel's own data leave
//! undetermined.
//!
//! Over one day every sun direction satisfies `p . s_f = sin(delta)` (`p` the celestial
//! pole), so a pixel's fit sees its normal's component along (the tangent projection of)
//! `p` through a nearly constant regressor: the unit normal's covariance is long along that
//! weak axis `w` and short across it (`s = n x w`). Sensor noise goes mostly into the weak
//! component; the strong one is well measured. Here, per pixel, the weak component of the
//! neighbours (a window of `radius` pixels) is read in the pixel's tangent plane, a weighted
//! local plane `t = b0 + bx dx + by dy` is fitted to it (weights = inverse variances along
//! `w`; a plane of normals stays a plane, a linear change of the weak component is not
//! flattened, and one-sided neighbourhoods at outlines are not biased), and `b0` is fused
//! with the pixel's own reading by their variances (the prior's own tolerance `prior_deg`
//! added to the pool's): `t = (b0 / V_pool) / (1 / v_own + 1 / V_pool)`, variance
//! `1 / (1 / v_own + 1 / V_pool)`. A well-conditioned pixel keeps its reading; an
//! ill-conditioned one takes the neighbours'.
//!
//! Edges: a neighbour takes part only if its *strong* component agrees with the pixel's
//! within `strong_sigmas` of their combined sd plus `strong_slope_deg` per pixel of distance
//! (a crease or an outline shows in the strong component, which the data measure); a
//! neighbour whose weak component is off the fitted plane by more than `weak_sigmas` sd is
//! dropped and the plane refitted (a crease along the weak axis, an outlier; the first fit
//! takes only the neighbours within `weak_sigmas` combined sd of the pixel's own reading); a pixel whose
//! own reading is more than `consistency_sigmas` from the pool is left alone (it is not the
//! neighbours' surface). Only the weak component moves; the strong one is the pixel's.
//!
//! Uncertainty: the pool's variance is `(M^-1)_00` of the weighted plane fit, `M = X^T W X`
//! (exact for independent pixel noise with `W` the inverse variances), plus `prior_deg^2`;
//! the fused variance is what the pixel's weak sd becomes. Where the neighbours scatter
//! about their plane more than their stated variances allow (reduced chi-square above 1:
//! the fit's sd misses a part of the error), both readings' variances are scaled up by it
//! first, so the reported sd follows the scatter actually seen (capped at the pixel's own
//! stated sd: pooling never makes a pixel less certain than its own fit says). Pixels are read from the input
//! only (one Jacobi sweep), so the result does not depend on the order of the pixels.

use crate::error::{KernelError, KernelResult};
use crate::normals::{cross, dot, normalize};
use rayon::prelude::*;

/// Parameters of [`pool_weak_component`].
#[derive(Debug, Clone, Copy)]
pub struct WeakPoolParams {
    /// Half-size of the square window [px].
    pub radius: usize,
    /// Strong-component gate: this many combined sd ...
    pub strong_sigmas: f64,
    /// ... plus this much per pixel of distance [deg] (the surface's own smooth bending).
    pub strong_slope_deg: f64,
    /// Robust gate on the weak component's residual from the fitted plane [sd].
    pub weak_sigmas: f64,
    /// The prior's own tolerance: the weak component's sd about the local plane [deg].
    pub prior_deg: f64,
    /// A pixel whose own reading is farther from the pool than this [sd] is left alone.
    pub consistency_sigmas: f64,
    /// Fewest neighbours for a pool.
    pub min_neighbours: usize,
    /// Neighbours whose normal is farther than this from the pixel's never take part [deg].
    pub max_angle_deg: f64,
    /// The local model: a quadratic in image position (unbiased where the surface curves,
    /// at about 4x the variance of a plane's value at the pixel) instead of a plane.
    pub quadratic: bool,
}

impl Default for WeakPoolParams {
    fn default() -> Self {
        Self {
            radius: 3,
            strong_sigmas: 3.0,
            strong_slope_deg: 1.5,
            weak_sigmas: 2.0,
            prior_deg: 0.5,
            consistency_sigmas: 3.0,
            min_neighbours: 6,
            max_angle_deg: 30.0,
            quadratic: false,
        }
    }
}

/// Inputs of [`pool_weak_component`]; pixel-major (row-major image), vectors interleaved.
#[derive(Debug, Clone, Copy)]
pub struct WeakPoolInput<'a> {
    pub height: usize,
    pub width: usize,
    /// Unit normals, P*3 (NaN = unknown).
    pub normals: &'a [f32],
    /// Unit weak axes (tangent at the normal), P*3; NaN = none (the pixel neither pools
    /// nor takes part).
    pub weak_axis: &'a [f32],
    /// 1-sigma sd along the weak axis [deg], P.
    pub weak_sd_deg: &'a [f32],
    /// 1-sigma sd across it [deg], P.
    pub strong_sd_deg: &'a [f32],
    /// Pixels that take part (as pool and as source), P.
    pub active: &'a [bool],
}

/// Result of [`pool_weak_component`], P-long maps.
#[derive(Debug, Clone)]
pub struct WeakPoolOutput {
    /// Normals with the weak component fused (inactive pixels copied), P*3.
    pub normals: Vec<f32>,
    /// The weak sd after the fusion [deg] (unchanged where not pooled), P.
    pub weak_sd_deg: Vec<f32>,
    /// The pool's weight in the fused weak component, in [0, 1) (0 = the pixel's own), P.
    pub prior_share: Vec<f32>,
    /// Neighbours in the final plane fit (0 where not pooled), P.
    pub neighbours: Vec<u16>,
}

/// One neighbour read in the pixel's tangent frame.
#[derive(Clone, Copy)]
struct Sample {
    dx: f64,
    dy: f64,
    /// Weak coordinate (gnomonic: `w . n_j / n . n_j`) and its variance [rad^2].
    t: f64,
    var: f64,
}

/// The local model's regressors at `(dx, dy)`: 1, dx, dy (a plane), then dx^2, dx dy, dy^2.
#[inline]
fn regressors(dx: f64, dy: f64) -> [f64; 6] {
    [1.0, dx, dy, dx * dx, dx * dy, dy * dy]
}

/// A local model fitted to the kept samples: its coefficients (the first `terms` of
/// [`regressors`]) and the variance of its value at the pixel (`b[0]`).
#[derive(Clone, Copy)]
struct LocalFit {
    b: [f64; 6],
    terms: usize,
    var_b0: f64,
}

impl LocalFit {
    fn predict(&self, dx: f64, dy: f64) -> f64 {
        let x = regressors(dx, dy);
        (0..self.terms).map(|i| self.b[i] * x[i]).sum()
    }
}

/// The kept samples' scatter about `fit` against their stated variances (reduced
/// chi-square, `dof` = kept - terms); 1 without spare samples.
fn reduced_chi2(samples: &[Sample], keep: &[bool], fit: &LocalFit) -> f64 {
    let (mut chi, mut k) = (0.0, 0usize);
    for (s, &kk) in samples.iter().zip(keep) {
        if kk {
            let r = s.t - fit.predict(s.dx, s.dy);
            chi += r * r / s.var;
            k += 1;
        }
    }
    if k > fit.terms {
        chi / (k - fit.terms) as f64
    } else {
        1.0
    }
}

/// Cholesky solve of the `k x k` leading block of the symmetric `m` for `r`, and
/// `(m^-1)_00`; `None` when a pivot is not clearly positive (the positions do not pin the
/// model down).
fn cholesky_solve(m: &[[f64; 6]; 6], r: &[f64; 6], k: usize) -> Option<([f64; 6], f64)> {
    let mut l = [[0.0f64; 6]; 6];
    for i in 0..k {
        for j in 0..=i {
            let mut v = m[i][j];
            for q in 0..j {
                v -= l[i][q] * l[j][q];
            }
            if i == j {
                if !(v > 1e-9 * m[i][i].abs().max(1e-300)) {
                    return None;
                }
                l[i][i] = v.sqrt();
            } else {
                l[i][j] = v / l[j][j];
            }
        }
    }
    let forward = |rhs: &[f64; 6]| {
        let mut z = [0.0f64; 6];
        for i in 0..k {
            let mut v = rhs[i];
            for q in 0..i {
                v -= l[i][q] * z[q];
            }
            z[i] = v / l[i][i];
        }
        z
    };
    let back = |z: &[f64; 6]| {
        let mut x = [0.0f64; 6];
        for i in (0..k).rev() {
            let mut v = z[i];
            for q in i + 1..k {
                v -= l[q][i] * x[q];
            }
            x[i] = v / l[i][i];
        }
        x
    };
    let b = back(&forward(r));
    let mut e0 = [0.0f64; 6];
    e0[0] = 1.0;
    let z = forward(&e0);
    let var0: f64 = (0..k).map(|i| z[i] * z[i]).sum();
    Some((b, var0))
}

/// Weighted least squares of the kept samples' `t` on the first `terms` regressors
/// (weights = inverse variances), falling back to fewer terms (quadratic -> plane ->
/// constant) when the positions do not pin the model down; `None` when nothing is kept.
fn local_fit(samples: &[Sample], keep: &[bool], terms: usize) -> Option<LocalFit> {
    let mut m = [[0.0f64; 6]; 6];
    let mut r = [0.0f64; 6];
    let mut any = false;
    for (s, &k) in samples.iter().zip(keep) {
        if !k {
            continue;
        }
        any = true;
        let wgt = 1.0 / s.var;
        let x = regressors(s.dx, s.dy);
        for i in 0..terms {
            r[i] += wgt * x[i] * s.t;
            for j in 0..=i {
                m[i][j] += wgt * x[i] * x[j];
            }
        }
    }
    if !any {
        return None;
    }
    for i in 0..terms {
        for j in 0..i {
            m[j][i] = m[i][j];
        }
    }
    let mut k = terms;
    loop {
        if let Some((b, var_b0)) = cholesky_solve(&m, &r, k) {
            return Some(LocalFit {
                b,
                terms: k,
                var_b0,
            });
        }
        k = match k {
            6 => 3,
            3 => 1,
            _ => return None,
        };
    }
}

/// Pools each active pixel's weak normal component over its agreeing neighbours (see the
/// module notes). Errors on inconsistent lengths or invalid parameters.
pub fn pool_weak_component(
    input: &WeakPoolInput<'_>,
    params: &WeakPoolParams,
) -> KernelResult<WeakPoolOutput> {
    let (h, w) = (input.height, input.width);
    let p_total = h * w;
    for (name, len, want) in [
        ("normals", input.normals.len(), 3 * p_total),
        ("weak_axis", input.weak_axis.len(), 3 * p_total),
        ("weak_sd_deg", input.weak_sd_deg.len(), p_total),
        ("strong_sd_deg", input.strong_sd_deg.len(), p_total),
        ("active", input.active.len(), p_total),
    ] {
        if len != want {
            return Err(KernelError::InvalidInput(format!(
                "{name}: expected {want} values for a {h} x {w} image, got {len}"
            )));
        }
    }
    let positive = [
        ("strong_sigmas", params.strong_sigmas),
        ("weak_sigmas", params.weak_sigmas),
        ("consistency_sigmas", params.consistency_sigmas),
        ("max_angle_deg", params.max_angle_deg),
    ];
    for (name, v) in positive {
        if !(v.is_finite() && v > 0.0) {
            return Err(KernelError::InvalidInput(format!(
                "{name}: expected a finite value > 0, got {v}"
            )));
        }
    }
    for (name, v) in [
        ("strong_slope_deg", params.strong_slope_deg),
        ("prior_deg", params.prior_deg),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(KernelError::InvalidInput(format!(
                "{name}: expected a finite value >= 0, got {v}"
            )));
        }
    }
    if params.radius == 0 || params.radius > 32 {
        return Err(KernelError::InvalidInput(format!(
            "radius: expected 1 to 32 pixels, got {}",
            params.radius
        )));
    }
    let rad = |deg: f64| deg.to_radians();
    // Per pixel, packed for the neighbour loop (one 32-byte record a pixel): the normal, the
    // weak axis and the two variances [rad^2]; `vw` NaN where the pixel takes no part.
    #[derive(Clone, Copy)]
    struct Packed {
        n: [f32; 3],
        w: [f32; 3],
        vw: f32,
        vs: f32,
    }
    let packed: Vec<Packed> = (0..p_total)
        .into_par_iter()
        .map(|p| {
            let n = [
                input.normals[3 * p],
                input.normals[3 * p + 1],
                input.normals[3 * p + 2],
            ];
            let wv = [
                input.weak_axis[3 * p],
                input.weak_axis[3 * p + 1],
                input.weak_axis[3 * p + 2],
            ];
            let (sw, ss) = (input.weak_sd_deg[p], input.strong_sd_deg[p]);
            let ok = input.active[p]
                && n.iter().chain(wv.iter()).all(|x| x.is_finite())
                && sw.is_finite()
                && sw > 0.0
                && ss.is_finite()
                && ss >= 0.0;
            Packed {
                n,
                w: wv,
                vw: if ok {
                    sw.to_radians().powi(2)
                } else {
                    f32::NAN
                },
                vs: ss.to_radians().powi(2),
            }
        })
        .collect();
    let f3 = |a: [f32; 3]| [a[0] as f64, a[1] as f64, a[2] as f64];
    let mut out = WeakPoolOutput {
        normals: input.normals.to_vec(),
        weak_sd_deg: input.weak_sd_deg.to_vec(),
        prior_share: vec![0.0; p_total],
        neighbours: vec![0; p_total],
    };
    let r = params.radius as isize;
    let cos_max = rad(params.max_angle_deg).cos();
    let prior_var = rad(params.prior_deg).powi(2);
    let slope = rad(params.strong_slope_deg);
    out.normals
        .par_chunks_mut(3 * w.max(1))
        .zip(out.weak_sd_deg.par_chunks_mut(w.max(1)))
        .zip(out.prior_share.par_chunks_mut(w.max(1)))
        .zip(out.neighbours.par_chunks_mut(w.max(1)))
        .enumerate()
        .for_each(|(y, (((n_row, sd_row), share_row), cnt_row))| {
            let mut samples: Vec<Sample> = Vec::with_capacity(((2 * r + 1) * (2 * r + 1)) as usize);
            let mut keep: Vec<bool> = Vec::with_capacity(samples.capacity());
            for x in 0..w {
                let p = y * w + x;
                let me = packed[p];
                if me.vw.is_nan() {
                    continue;
                }
                let n = f3(me.n);
                // The weak axis made exactly tangent and unit; the strong axis across it.
                let w_in = f3(me.w);
                let wa = match normalize(crate::normals::sub(
                    w_in,
                    crate::normals::scale(n, dot(n, w_in)),
                )) {
                    Some(v) => v,
                    None => continue,
                };
                let sa = cross(n, wa);
                let var_own = me.vw as f64;
                let var_strong_own = me.vs as f64;
                samples.clear();
                keep.clear();
                for dy in -r..=r {
                    let yy = y as isize + dy;
                    if yy < 0 || yy >= h as isize {
                        continue;
                    }
                    for dx in -r..=r {
                        let xx = x as isize + dx;
                        if xx < 0 || xx >= w as isize || (dx == 0 && dy == 0) {
                            continue;
                        }
                        let nb = packed[yy as usize * w + xx as usize];
                        if nb.vw.is_nan() {
                            continue;
                        }
                        let nq = f3(nb.n);
                        let c = dot(n, nq);
                        if c < cos_max {
                            continue;
                        }
                        // Gnomonic coordinates of the neighbour in the pixel's tangent plane.
                        let t = dot(wa, nq) / c;
                        let u = dot(sa, nq) / c;
                        // The neighbour's covariance along the pixel's two axes (its two
                        // tangent variances split by the angle between the weak axes).
                        let (vw, vs) = (nb.vw as f64, nb.vs as f64);
                        let var_t = vs + (vw - vs) * dot(wa, f3(nb.w)).powi(2);
                        let var_u = (vw + vs - var_t).max(0.0);
                        let dist = ((dx * dx + dy * dy) as f64).sqrt();
                        let gate =
                            params.strong_sigmas * (var_strong_own + var_u).sqrt() + slope * dist;
                        if u.abs() > gate || !(var_t > 0.0) {
                            continue;
                        }
                        samples.push(Sample {
                            dx: dx as f64,
                            dy: dy as f64,
                            t,
                            var: var_t,
                        });
                        // The first fit's samples: weak components within `weak_sigmas` of the
                        // pixel's own reading (both sds, the prior's tolerance and the slope
                        // allowed), so a surface that differs only along the weak axis does
                        // not bend the first plane and pass the robust gate after it.
                        let tol = params.weak_sigmas * (var_own + var_t + prior_var).sqrt()
                            + slope * dist;
                        keep.push(t.abs() <= tol);
                    }
                }
                if keep.iter().filter(|&&k| k).count() < params.min_neighbours {
                    continue;
                }
                // The local model, then the samples off it by more than `weak_sigmas` out, refitted.
                let terms = if params.quadratic { 6 } else { 3 };
                let mut fit = local_fit(&samples, &keep, terms);
                for _ in 0..2 {
                    let Some(f) = fit else { break };
                    let mut changed = false;
                    for (s, k) in samples.iter().zip(keep.iter_mut()) {
                        let res = s.t - f.predict(s.dx, s.dy);
                        let ok = res * res <= params.weak_sigmas.powi(2) * (s.var + prior_var);
                        if ok != *k {
                            *k = ok;
                            changed = true;
                        }
                    }
                    if !changed {
                        break;
                    }
                    if keep.iter().filter(|&&k| k).count() < params.min_neighbours {
                        fit = None;
                        break;
                    }
                    fit = local_fit(&samples, &keep, terms);
                }
                let Some(f) = fit else { continue };
                let b0 = f.b[0];
                // Stated variances too small for the scatter the neighbours show about their
                // model (a model error they share): both readings' variances grow by it.
                let inflate = reduced_chi2(&samples, &keep, &f).max(1.0);
                let var_own = var_own * inflate;
                let var_pool = f.var_b0 * inflate + prior_var;
                // The pixel's own reading is t = 0 in its own frame.
                if b0 * b0 > params.consistency_sigmas.powi(2) * (var_own + var_pool) {
                    continue;
                }
                let info = 1.0 / var_own + 1.0 / var_pool;
                let t_new = (b0 / var_pool) / info;
                let var_new = 1.0 / info;
                let moved =
                    match normalize(crate::normals::add(n, crate::normals::scale(wa, t_new))) {
                        Some(v) => v,
                        None => continue,
                    };
                for k in 0..3 {
                    n_row[3 * x + k] = moved[k] as f32;
                }
                // (never above the pixel's own stated sd: where the scatter scaled both up,
                // the fused sd may exceed it, and the pixel's neighbours that were not pooled
                // keep their stated sds)
                sd_row[x] = (var_new.sqrt().to_degrees() as f32).min(input.weak_sd_deg[p]);
                share_row[x] = ((1.0 / var_pool) / info) as f32;
                cnt_row[x] = keep.iter().filter(|&&k| k).count().min(u16::MAX as usize) as u16;
            }
        });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::normals::V3;

    /// A deterministic normal deviate (Box-Muller on a 64-bit LCG).
    struct Gauss(u64);
    impl Gauss {
        fn uniform(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
        fn next(&mut self) -> f64 {
            let (u1, u2) = (self.uniform(), self.uniform());
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        }
    }

    /// An image of normals `truth(x, y)` read with noise `sd_weak` along the weak axis
    /// `axis` (tangent-projected) and `sd_strong` across it.
    #[allow(clippy::type_complexity)]
    fn noisy(
        h: usize,
        w: usize,
        truth: &dyn Fn(usize, usize) -> V3,
        axis: V3,
        sd_weak: f64,
        sd_strong: f64,
        seed: u64,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>, Vec<V3>) {
        let mut g = Gauss(seed);
        let (mut nn, mut wa, mut sw, mut ss, mut tr) = (vec![], vec![], vec![], vec![], vec![]);
        for y in 0..h {
            for x in 0..w {
                let n = truth(x, y);
                let wv = normalize(crate::normals::sub(
                    axis,
                    crate::normals::scale(n, dot(n, axis)),
                ))
                .unwrap();
                let sv = cross(n, wv);
                let (a, b) = (
                    g.next() * sd_weak.to_radians(),
                    g.next() * sd_strong.to_radians(),
                );
                let m = normalize(crate::normals::add(
                    n,
                    crate::normals::add(crate::normals::scale(wv, a), crate::normals::scale(sv, b)),
                ))
                .unwrap();
                nn.extend(m.iter().map(|&v| v as f32));
                // the axis the fit would report: at the noisy normal
                let wm = normalize(crate::normals::sub(
                    axis,
                    crate::normals::scale(m, dot(m, axis)),
                ))
                .unwrap();
                wa.extend(wm.iter().map(|&v| v as f32));
                sw.push(sd_weak as f32);
                ss.push(sd_strong as f32);
                tr.push(n);
            }
        }
        (nn, wa, sw, ss, tr)
    }

    fn component_sd(est: &[f32], truth: &[V3], axis: V3, sel: &dyn Fn(usize) -> bool) -> f64 {
        let mut acc = (0.0, 0usize);
        for (p, t) in truth.iter().enumerate() {
            if !sel(p) {
                continue;
            }
            let wv = normalize(crate::normals::sub(
                axis,
                crate::normals::scale(*t, dot(*t, axis)),
            ))
            .unwrap();
            let e = [
                est[3 * p] as f64,
                est[3 * p + 1] as f64,
                est[3 * p + 2] as f64,
            ];
            let d = dot(wv, e) / dot(*t, e);
            acc.0 += d * d;
            acc.1 += 1;
        }
        (acc.0 / acc.1 as f64).sqrt().to_degrees()
    }

    /// A plane read with 4 deg weak noise: the pool of a 7 x 7 window (48 neighbours) cuts
    /// the weak component's error by about sqrt(49) = 7 in the interior; the strong
    /// component is untouched; the reported sd drops to about what the pool justifies.
    #[test]
    fn plane_weak_error_drops_by_the_pooling_factor() {
        let (h, w) = (40, 40);
        let up = normalize([0.0, -0.8, -0.6]).unwrap();
        let pole = normalize([0.1, -0.9, 0.4]).unwrap();
        let (nn, wa, sw, ss, tr) = noisy(h, w, &|_, _| up, pole, 4.0, 0.5, 11);
        let active = vec![true; h * w];
        let params = WeakPoolParams {
            prior_deg: 0.0,
            ..Default::default()
        };
        let input = WeakPoolInput {
            height: h,
            width: w,
            normals: &nn,
            weak_axis: &wa,
            weak_sd_deg: &sw,
            strong_sd_deg: &ss,
            active: &active,
        };
        let out = pool_weak_component(&input, &params).unwrap();
        let interior = |p: usize| {
            let (y, x) = (p / w, p % w);
            (4..h - 4).contains(&y) && (4..w - 4).contains(&x)
        };
        let before = component_sd(&nn, &tr, pole, &interior);
        let after = component_sd(&out.normals, &tr, pole, &interior);
        // 7x is the ideal (equal weights, 49 readings); the 2-sd robust gates drop ~10 % of
        // the neighbours on Gaussian noise (and those far from the pixel's own reading when
        // its own error is large): measured 5.0x, asserted at least 4.5x.
        assert!(before > 3.5 && before < 4.5, "before {before}");
        assert!(after < before / 4.5, "weak sd {before} -> {after}");
        // the strong component unchanged to float precision
        let strong_axis = cross(
            up,
            normalize(crate::normals::sub(
                pole,
                crate::normals::scale(up, dot(up, pole)),
            ))
            .unwrap(),
        );
        let s_before = component_sd(&nn, &tr, strong_axis, &interior);
        let s_after = component_sd(&out.normals, &tr, strong_axis, &interior);
        assert!(
            (s_after - s_before).abs() < 0.02 * s_before,
            "{s_before} -> {s_after}"
        );
        // reported sd: 4 deg / sqrt(1 + 48 * (share of the plane fit's information)) ~ 0.6
        let mut sds: Vec<f32> = (0..h * w)
            .filter(|&p| interior(p))
            .map(|p| out.weak_sd_deg[p])
            .collect();
        sds.sort_by(|a, b| a.total_cmp(b));
        let med = sds[sds.len() / 2] as f64;
        assert!(med > 0.45 && med < 0.75, "median reported weak sd {med}");
        // and it is honest: the actual error is within 1.5x of the reported sd
        assert!(
            after < 1.5 * med && after > med / 1.5,
            "actual {after}, reported {med}"
        );
    }

    /// Two planes meeting at a crease (normals 40 deg apart, mostly in the strong
    /// component): the pixels next to the crease keep their own plane's weak component
    /// (no blur across), the error next to the crease as low as in the interior.
    #[test]
    fn crease_is_kept_sharp() {
        let (h, w) = (30, 40);
        let left = normalize([0.3, -0.6, -0.74]).unwrap();
        let right = normalize([-0.35, -0.6, -0.72]).unwrap();
        let pole = normalize([0.05, -0.95, 0.3]).unwrap();
        let truth = move |x: usize, _y: usize| if x < 20 { left } else { right };
        let (nn, wa, sw, ss, tr) = noisy(h, w, &truth, pole, 4.0, 0.5, 5);
        let active = vec![true; h * w];
        let input = WeakPoolInput {
            height: h,
            width: w,
            normals: &nn,
            weak_axis: &wa,
            weak_sd_deg: &sw,
            strong_sd_deg: &ss,
            active: &active,
        };
        let out = pool_weak_component(&input, &WeakPoolParams::default()).unwrap();
        let edge = |p: usize| {
            let (y, x) = (p / w, p % w);
            (4..h - 4).contains(&y) && (18..22).contains(&x)
        };
        let mut worst: f64 = 0.0;
        let mut mean = (0.0, 0usize);
        for p in (0..h * w).filter(|&p| edge(p)) {
            let e = [
                out.normals[3 * p] as f64,
                out.normals[3 * p + 1] as f64,
                out.normals[3 * p + 2] as f64,
            ];
            let a = crate::normals::angle_between(e, tr[p]).to_degrees();
            worst = worst.max(a);
            mean.0 += a;
            mean.1 += 1;
        }
        let mean = mean.0 / mean.1 as f64;
        let before = component_sd(&nn, &tr, pole, &edge);
        let after = component_sd(&out.normals, &tr, pole, &edge);
        // a blur would pull each side 20 deg toward the other; a one-sided pool still gains
        assert!(
            mean < 1.5,
            "mean error next to the crease {mean} deg (worst {worst})"
        );
        assert!(
            after < before / 2.5,
            "weak sd next to the crease {before} -> {after}"
        );
    }

    /// A noise-free sphere of radius 20 px (normals 3-10 deg apart per pixel toward its
    /// outline): a correct reading must not move. The quadratic model is unbiased there up to
    /// the third-order terms at the outline; the plane carries the curvature's second-order term (the normal's angle along the
    /// weak axis bends as (1/2) theta'' <dy^2>, up to ~0.5 deg per px^2 at 53 deg from the
    /// view), bounded here by what it is measured to be.
    #[test]
    fn curved_surface_is_not_flattened() {
        let (h, w) = (48, 48);
        let (cx, cy, rr) = (24.0, 24.0, 20.0);
        let pole = normalize([0.0, -0.8, 0.6]).unwrap();
        let (mut nn, mut wa, mut tr, mut active) = (vec![], vec![], vec![], vec![]);
        for y in 0..h {
            for x in 0..w {
                let (u, v) = ((x as f64 - cx) / rr, (y as f64 - cy) / rr);
                let z2 = 1.0 - u * u - v * v;
                // up to 78 deg from the view (|n_z| > 0.2)
                let ok = z2 > 0.04;
                let n = if ok {
                    [u, v, -z2.sqrt()]
                } else {
                    [f64::NAN; 3]
                };
                active.push(ok);
                tr.push(n);
                nn.extend(n.iter().map(|&c| c as f32));
                let wv = if ok {
                    normalize(crate::normals::sub(
                        pole,
                        crate::normals::scale(n, dot(n, pole)),
                    ))
                    .unwrap()
                } else {
                    [f64::NAN; 3]
                };
                wa.extend(wv.iter().map(|&c| c as f32));
            }
        }
        let sw = vec![4.0f32; h * w];
        let ss = vec![0.5f32; h * w];
        let input = WeakPoolInput {
            height: h,
            width: w,
            normals: &nn,
            weak_axis: &wa,
            weak_sd_deg: &sw,
            strong_sd_deg: &ss,
            active: &active,
        };
        let moved = |quadratic: bool| {
            let params = WeakPoolParams {
                quadratic,
                radius: if quadratic { 4 } else { 3 },
                ..Default::default()
            };
            let out = pool_weak_component(&input, &params).unwrap();
            let (mut worst, mut sum, mut k) = (0.0f64, 0.0, 0usize);
            for p in (0..h * w).filter(|&p| active[p]) {
                let e = [
                    out.normals[3 * p] as f64,
                    out.normals[3 * p + 1] as f64,
                    out.normals[3 * p + 2] as f64,
                ];
                let a = crate::normals::angle_between(e, tr[p]).to_degrees();
                worst = worst.max(a);
                sum += a;
                k += 1;
            }
            (worst, sum / k as f64)
        };
        let (worst_q, mean_q) = moved(true);
        let (worst_p, mean_p) = moved(false);
        // (measured: quadratic worst 0.98 at the outline, mean 0.10; plane 2.18 / 0.45)
        assert!(
            worst_q < 1.2 && mean_q < 0.15,
            "quadratic: worst {worst_q}, mean {mean_q}"
        );
        assert!(
            worst_p < 2.5 && mean_p < 0.5,
            "plane: worst {worst_p}, mean {mean_p}"
        );
    }

    #[test]
    fn rejects_bad_lengths_and_parameters() {
        let z = vec![0.0f32; 12];
        let a = vec![true; 4];
        let s = vec![1.0f32; 4];
        let input = WeakPoolInput {
            height: 2,
            width: 2,
            normals: &z,
            weak_axis: &z[..9],
            weak_sd_deg: &s,
            strong_sd_deg: &s,
            active: &a,
        };
        assert!(pool_weak_component(&input, &WeakPoolParams::default()).is_err());
        let input = WeakPoolInput {
            weak_axis: &z,
            ..input
        };
        let bad = WeakPoolParams {
            radius: 0,
            ..Default::default()
        };
        assert!(pool_weak_component(&input, &bad).is_err());
        // all-zero normals are not usable: copied through
        let out = pool_weak_component(&input, &WeakPoolParams::default()).unwrap();
        assert_eq!(out.neighbours, vec![0; 4]);
    }
}
