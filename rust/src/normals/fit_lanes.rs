//! `fit_normals`'s robust per-pixel fit, eight pixels at once.
//!
//! The Gauss-Newton iterations of [`super::fit_pixel`] (residuals, the robust scale as the
//! median absolute residual, the sample classification, the growth of cast-shadow runs,
//! the Huber-weighted normal equations) run in structure-of-arrays form: every per-frame
//! quantity is an `[f64; 8]` (or `[u64; 8]`) over eight pixels, each pixel in its own lane,
//! so that LLVM turns the frame loops into vector code (AVX-512 or AVX2 where the CPU has
//! them, chosen at run time). A lane leaves as soon as its pixel has converged, failed or
//! used its iterations, and the next pixel takes it at once: the lanes stay full although
//! the pixels need 1 to 20 iterations.
//!
//! The arithmetic is the scalar fit's, operation for operation (no fused multiply-adds,
//! the same summation order, selects instead of skipped terms), so the results are the
//! same bits; `tests::lanes_match_the_scalar_fit_bitwise` checks it. The start of each
//! fit (the linear fit on the bright frames), its 3x3 solve and its final statistics stay
//! scalar: they run once per pixel or per lane and iteration, not per frame. A pixel whose
//! residuals turn non-finite (where the scalar median takes another path) is fitted again
//! by the scalar reference.

use super::{
    fit_pixel, fit_prepare, fit_statistics, inv3, matvec, norm, scale, sub, FitParams, FrameTerm,
    PixelFit, PixelWork, S_BRIGHT, S_CAST, S_INLIER, S_INVALID, V3,
};

/// Pixels per lane group.
pub(super) const LANES: usize = 8;

/// Eight lanes of f64; every operation is a plain loop over the lanes that LLVM vectorises
/// (one IEEE operation per lane, as the scalar code does).
#[derive(Clone, Copy, Debug)]
#[repr(align(64))]
struct F8([f64; LANES]);

/// Eight lanes of u64: sample states, counters, and masks (all ones = true).
#[derive(Clone, Copy, Debug)]
#[repr(align(64))]
struct U8([u64; LANES]);

macro_rules! lanes {
    ($t:ident, |$l:ident| $e:expr) => {{
        let mut out = [Default::default(); LANES];
        for $l in 0..LANES {
            out[$l] = $e;
        }
        $t(out)
    }};
}

#[inline(always)]
fn mask(b: bool) -> u64 {
    (b as u64).wrapping_neg()
}

impl F8 {
    #[inline(always)]
    fn splat(v: f64) -> Self {
        F8([v; LANES])
    }
    #[inline(always)]
    fn max0(self) -> Self {
        lanes!(F8, |l| self.0[l].max(0.0))
    }
    #[inline(always)]
    fn max(self, o: Self) -> Self {
        lanes!(F8, |l| self.0[l].max(o.0[l]))
    }
    #[inline(always)]
    fn min(self, o: Self) -> Self {
        lanes!(F8, |l| self.0[l].min(o.0[l]))
    }
    #[inline(always)]
    fn abs(self) -> Self {
        lanes!(F8, |l| self.0[l].abs())
    }
    #[inline(always)]
    fn lt(self, o: Self) -> U8 {
        lanes!(U8, |l| mask(self.0[l] < o.0[l]))
    }
    #[inline(always)]
    fn le(self, o: Self) -> U8 {
        lanes!(U8, |l| mask(self.0[l] <= o.0[l]))
    }
    #[inline(always)]
    fn gt(self, o: Self) -> U8 {
        lanes!(U8, |l| mask(self.0[l] > o.0[l]))
    }
    /// `self` where `m`, else `o` (a blend: the bits of one or the other).
    #[inline(always)]
    fn select(m: U8, a: Self, o: Self) -> Self {
        lanes!(F8, |l| f64::from_bits(
            (a.0[l].to_bits() & m.0[l]) | (o.0[l].to_bits() & !m.0[l])
        ))
    }
}

impl U8 {
    #[inline(always)]
    fn splat(v: u64) -> Self {
        U8([v; LANES])
    }
    #[inline(always)]
    fn eq(self, o: Self) -> U8 {
        lanes!(U8, |l| mask(self.0[l] == o.0[l]))
    }
    #[inline(always)]
    fn ne(self, o: Self) -> U8 {
        lanes!(U8, |l| mask(self.0[l] != o.0[l]))
    }
    #[inline(always)]
    fn select(m: U8, a: Self, o: Self) -> Self {
        lanes!(U8, |l| (a.0[l] & m.0[l]) | (o.0[l] & !m.0[l]))
    }
    /// 1 where the mask is set (a counter's increment).
    #[inline(always)]
    fn ones(self) -> Self {
        lanes!(U8, |l| self.0[l] & 1)
    }
    #[inline(always)]
    fn any(self) -> bool {
        self.0.iter().fold(0, |a, &b| a | b) != 0
    }
}

macro_rules! binop {
    ($t:ident, $tr:ident, $f:ident, $op:tt) => {
        impl std::ops::$tr for $t {
            type Output = $t;
            #[inline(always)]
            fn $f(self, o: $t) -> $t {
                lanes!($t, |l| self.0[l] $op o.0[l])
            }
        }
    };
}
binop!(F8, Add, add, +);
binop!(F8, Sub, sub, -);
binop!(F8, Mul, mul, *);
binop!(F8, Div, div, /);
binop!(U8, Add, add, +);
binop!(U8, BitAnd, bitand, &);
binop!(U8, BitOr, bitor, |);

impl std::ops::Not for U8 {
    type Output = U8;
    #[inline(always)]
    fn not(self) -> U8 {
        lanes!(U8, |l| !self.0[l])
    }
}

/// Up to this many frames the lanes run (the sorting network indexes frames with u8); above,
/// the scalar fit.
pub(super) const MAX_LANE_FRAMES: usize = 256;

const INVALID: u64 = S_INVALID as u64;
const INLIER: u64 = S_INLIER as u64;
const CAST: u64 = S_CAST as u64;
const BRIGHT: u64 = S_BRIGHT as u64;

/// What an iteration left a lane with.
const GO_ON: u8 = 0;
const CONVERGED: u8 = 1;
/// The scalar fit returns `None` here (too few lit inliers, a singular system).
const FAILED: u8 = 2;
/// A non-finite inlier residual: the pixel is fitted again by the scalar reference.
const SCALAR: u8 = 3;

/// Which build of the lane iteration runs: 0 the best the CPU has, 1 at most AVX2,
/// 2 the portable build, 3 the scalar fit (tests compare them).
#[cfg(test)]
pub(super) static ISA_CAP: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(0);

#[derive(Clone, Copy, PartialEq)]
enum Isa {
    Scalar,
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

fn best_isa() -> Isa {
    #[cfg(test)]
    let cap = ISA_CAP.load(std::sync::atomic::Ordering::Relaxed);
    #[cfg(not(test))]
    let cap = 0u8;
    if cap >= 3 {
        return Isa::Scalar;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if cap == 0
            && std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512dq")
        {
            return Isa::Avx512;
        }
        if cap <= 1 && std::arch::is_x86_feature_detected!("avx2") {
            return Isa::Avx2;
        }
    }
    Isa::Portable
}

/// Eight pixels' data and iteration state, frame by frame.
struct Lanes {
    frames: usize,
    y: Vec<F8>,
    /// Sample states (`S_*`).
    st: Vec<U8>,
    /// The states at the start of the iteration.
    entry: Vec<U8>,
    r: Vec<F8>,
    w: Vec<F8>,
    ms: Vec<F8>,
    /// `|r|` of the inliers, +inf elsewhere (the median's input), and sorted.
    abs_r: Vec<F8>,
    sorted: Vec<F8>,
    /// The comparators of a sorting network over `frames` values.
    network: Vec<(u8, u8)>,
    m: [F8; 3],
    sigma: F8,
    sigma_floor: F8,
    /// All ones where no valid frame has a sky / bounce term.
    sky_free: U8,
}

impl Lanes {
    fn new(frames: usize) -> Self {
        let z = vec![F8::splat(0.0); frames];
        Self {
            frames,
            y: z.clone(),
            st: vec![U8::splat(INVALID); frames],
            entry: vec![U8::splat(INVALID); frames],
            r: z.clone(),
            w: z.clone(),
            ms: z.clone(),
            abs_r: z.clone(),
            sorted: z,
            network: sorting_network(frames),
            m: [F8::splat(1.0); 3],
            sigma: F8::splat(1.0),
            sigma_floor: F8::splat(1.0),
            sky_free: U8::splat(0),
        }
    }

    fn load(&mut self, l: usize, work: &PixelWork, start: &super::FitStart) {
        for f in 0..self.frames {
            self.y[f].0[l] = work.y[f];
            self.st[f].0[l] = work.state[f] as u64;
        }
        for k in 0..3 {
            self.m[k].0[l] = start.m[k];
        }
        self.sigma.0[l] = start.sigma_floor;
        self.sigma_floor.0[l] = start.sigma_floor;
        self.sky_free.0[l] = mask(start.sky_free);
    }

    /// Lane `l`'s states, residuals and weights into `work` (as the scalar fit leaves them).
    fn store(&self, l: usize, work: &mut PixelWork) {
        for f in 0..self.frames {
            let st = self.st[f].0[l];
            work.state[f] = st as u8;
            if st != INVALID {
                work.r[f] = self.r[f].0[l];
                work.w[f] = self.w[f].0[l];
            }
        }
    }

    fn m_of(&self, l: usize) -> V3 {
        [self.m[0].0[l], self.m[1].0[l], self.m[2].0[l]]
    }
}

/// Comparators `(i, j)`, `i < j`, of Batcher's odd-even merge sort over `n` values: applied
/// in order (min to `i`, max to `j`) they sort any input. Built for the next power of two;
/// comparators that touch the padding (+inf, which never moves) are left out.
fn sorting_network(n: usize) -> Vec<(u8, u8)> {
    assert!(n <= 256, "sorting network: at most 256 values");
    let size = n.next_power_of_two();
    let mut out = Vec::new();
    let mut p = 1;
    while p < size {
        let mut k = p;
        while k >= 1 {
            let mut j = k % p;
            while j + k < size {
                for i in 0..k.min(size - j - k) {
                    let (a, b) = (i + j, i + j + k);
                    if a / (2 * p) == b / (2 * p) && b < n {
                        out.push((a as u8, b as u8));
                    }
                }
                j += 2 * k;
            }
            k /= 2;
        }
        p *= 2;
    }
    out
}

/// One pixel of [`fit_pixels`]: its index among the jobs, and the scratch it was gathered in.
pub(super) struct Job<'w> {
    pub index: usize,
    pub work: &'w mut PixelWork,
}

/// The robust fit of `count` pixels (`fit_pixel` with these arguments, the same bits):
/// `prepare(j, work)` gathers job `j` into `work` (returns false to skip it: `done` is
/// then not called), `done(job, fit)` takes each result, in no particular order.
#[allow(clippy::too_many_arguments)]
pub(super) fn fit_pixels(
    count: usize,
    terms: &[FrameTerm],
    up: V3,
    noise: f64,
    params: &FitParams,
    reject_bright: bool,
    pole_ridge: Option<(V3, f64)>,
    mut prepare: impl FnMut(usize, &mut PixelWork) -> bool,
    mut done: impl FnMut(Job<'_>, Option<PixelFit>),
) {
    let frames = terms.len();
    let isa = best_isa();
    if isa == Isa::Scalar || frames > MAX_LANE_FRAMES || params.max_iter == 0 {
        let mut work = PixelWork::new(frames);
        for j in 0..count {
            if prepare(j, &mut work) {
                let fit = fit_pixel(
                    &mut work,
                    terms,
                    up,
                    noise,
                    params,
                    reject_bright,
                    pole_ridge,
                );
                done(
                    Job {
                        index: j,
                        work: &mut work,
                    },
                    fit,
                );
            }
        }
        return;
    }
    let mut works: Vec<PixelWork> = (0..LANES).map(|_| PixelWork::new(frames)).collect();
    let mut lanes = Lanes::new(frames);
    const FREE: usize = usize::MAX;
    let mut job = [FREE; LANES];
    let mut iters = [0usize; LANES];
    let mut ymax = [0.0f64; LANES];
    let mut next = 0;
    loop {
        for l in 0..LANES {
            while job[l] == FREE && next < count {
                let j = next;
                next += 1;
                let work = &mut works[l];
                if !prepare(j, work) {
                    continue;
                }
                match fit_prepare(work, terms, noise, params) {
                    None => done(Job { index: j, work }, None),
                    Some(start) => {
                        lanes.load(l, work, &start);
                        job[l] = j;
                        iters[l] = 0;
                        ymax[l] = start.ymax;
                    }
                }
            }
        }
        if job.iter().all(|&j| j == FREE) {
            return;
        }
        let outcome = iterate(
            isa,
            &mut lanes,
            terms,
            up,
            params,
            reject_bright,
            pole_ridge,
        );
        for l in 0..LANES {
            if job[l] == FREE {
                continue;
            }
            iters[l] += 1;
            if outcome[l] == GO_ON && iters[l] < params.max_iter {
                continue;
            }
            let index = std::mem::replace(&mut job[l], FREE);
            let work = &mut works[l];
            let fit = match outcome[l] {
                FAILED => None,
                SCALAR => {
                    // The states at entry again (`fit_prepare` kept the valid frames).
                    work.state.iter_mut().for_each(|s| *s = S_INVALID);
                    for &f in &work.valid {
                        work.state[f] = S_INLIER;
                    }
                    fit_pixel(work, terms, up, noise, params, reject_bright, pole_ridge)
                }
                _ => {
                    lanes.store(l, work);
                    let valid = std::mem::take(&mut work.valid);
                    let fit = fit_statistics(
                        work,
                        &valid,
                        terms,
                        up,
                        lanes.m_of(l),
                        lanes.sigma.0[l],
                        outcome[l] == CONVERGED,
                        ymax[l],
                        params,
                    );
                    work.valid = valid;
                    fit
                }
            };
            done(Job { index, work }, fit);
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn iterate(
    isa: Isa,
    lanes: &mut Lanes,
    terms: &[FrameTerm],
    up: V3,
    params: &FitParams,
    reject_bright: bool,
    pole_ridge: Option<(V3, f64)>,
) -> [u8; LANES] {
    match isa {
        // SAFETY: `best_isa` chose these builds only where the CPU has the features.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe {
            iterate_avx512(lanes, terms, up, params, reject_bright, pole_ridge)
        },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { iterate_avx2(lanes, terms, up, params, reject_bright, pole_ridge) },
        _ => iterate_lanes(lanes, terms, up, params, reject_bright, pole_ridge),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,avx512f,avx512vl,avx512dq")]
unsafe fn iterate_avx512(
    lanes: &mut Lanes,
    terms: &[FrameTerm],
    up: V3,
    params: &FitParams,
    reject_bright: bool,
    pole_ridge: Option<(V3, f64)>,
) -> [u8; LANES] {
    iterate_lanes(lanes, terms, up, params, reject_bright, pole_ridge)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn iterate_avx2(
    lanes: &mut Lanes,
    terms: &[FrameTerm],
    up: V3,
    params: &FitParams,
    reject_bright: bool,
    pole_ridge: Option<(V3, f64)>,
) -> [u8; LANES] {
    iterate_lanes(lanes, terms, up, params, reject_bright, pole_ridge)
}

/// One iteration of `fit_pixel_from`'s loop in every lane (a lane without a pixel computes
/// on its last one; the caller ignores it).
#[inline(always)]
fn iterate_lanes(
    ln: &mut Lanes,
    terms: &[FrameTerm],
    up: V3,
    params: &FitParams,
    reject_bright: bool,
    pole_ridge: Option<(V3, f64)>,
) -> [u8; LANES] {
    let frames = ln.frames;
    let terms = &terms[..frames];
    let bright_sigmas = F8::splat(if reject_bright {
        params.bright_sigmas
    } else {
        f64::INFINITY
    });
    let [m0, m1, m2] = ln.m;
    let sp = F8::splat;
    let (inlier, invalid, cast_st, bright_st) = (
        U8::splat(INLIER),
        U8::splat(INVALID),
        U8::splat(CAST),
        U8::splat(BRIGHT),
    );
    // |m|, m/|m| and m.u once per iteration, as the scalar fit.
    let mn = lanes!(F8, |l| ((m0.0[l] * m0.0[l] + m1.0[l] * m1.0[l])
        + m2.0[l] * m2.0[l])
        .sqrt());
    let inv = lanes!(F8, |l| 1.0 / mn.0[l].max(1e-300));
    let m_hat = [m0 * inv, m1 * inv, m2 * inv];
    let mu = (m0 * sp(up[0]) + m1 * sp(up[1])) + m2 * sp(up[2]);
    let up8 = [sp(up[0]), sp(up[1]), sp(up[2])];
    // Residuals; the inliers' |r| for the robust scale.
    let mut non_finite = U8::splat(0);
    let mut n_inl = U8::splat(0);
    for (f, t) in terms.iter().enumerate() {
        let (s0, s1, s2, e, c, d) = (
            sp(t.s[0]),
            sp(t.s[1]),
            sp(t.s[2]),
            sp(t.e),
            sp(t.c),
            sp(t.d),
        );
        let ms = (m0 * s0 + m1 * s1) + m2 * s2;
        let r = ln.y[f] - e * ((ms.max0() + mn * c) + d * mu);
        ln.ms[f] = ms;
        ln.r[f] = r;
        let inl = ln.st[f].eq(inlier);
        let a = r.abs();
        non_finite = non_finite | (inl & !a.lt(sp(f64::INFINITY)));
        n_inl = n_inl + inl.ones();
        ln.abs_r[f] = F8::select(inl, a, sp(f64::INFINITY));
    }
    // Median of the inliers' |r| (`median_abs`): the value of rank n/2 of each lane, by a
    // sorting network over the frames, eight lanes at once (non-inliers hold +inf, above
    // every finite value; min and max move values, so the median has the scalar's bits).
    ln.sorted.copy_from_slice(&ln.abs_r);
    for &(i, j) in &ln.network {
        let (a, b) = (ln.sorted[i as usize], ln.sorted[j as usize]);
        ln.sorted[i as usize] = a.min(b);
        ln.sorted[j as usize] = a.max(b);
    }
    let mut median = sp(0.0);
    for l in 0..LANES {
        let half = (n_inl.0[l] / 2) as usize;
        if n_inl.0[l] > 0 {
            median.0[l] = ln.sorted[half].0[l];
        }
    }
    let sigma = (sp(1.4826) * median).max(ln.sigma_floor);
    // Classify (cast shadow / bright outlier / inlier).
    if reject_bright {
        ln.entry.copy_from_slice(&ln.st);
    }
    let mut changed = U8::splat(0);
    let mut any_cast = U8::splat(0);
    let cast_lim = sp(-params.cast_sigmas) * sigma;
    let bright_lim = bright_sigmas * sigma;
    for (f, t) in terms.iter().enumerate() {
        let st = ln.st[f];
        let direct = sp(t.e) * ln.ms[f].max0();
        let r = ln.r[f];
        let cast = direct.gt(sp(0.0)) & r.lt(cast_lim) & r.lt(sp(-params.cast_fraction) * direct);
        let bright = r.gt(bright_lim);
        let new = U8::select(cast, cast_st, U8::select(bright, bright_st, inlier));
        let valid = st.ne(invalid);
        let new = U8::select(valid, new, st);
        changed = changed | new.ne(st);
        any_cast = any_cast | (valid & cast);
        ln.st[f] = new;
    }
    if reject_bright {
        grow_cast_runs(ln, terms, mn, mu, sigma, any_cast, params, &mut changed);
    }
    // The Gauss-Newton system of the new inliers (upper triangle), Huber weights. A frame
    // the scalar fit skips adds nothing here: a blend keeps the sum's bits.
    let huber = sp(1.345) * sigma;
    let z = sp(0.0);
    let (mut a00, mut a01, mut a02, mut a11, mut a12, mut a22) = (z, z, z, z, z, z);
    let (mut b0, mut b1, mut b2, mut tr) = (z, z, z, z);
    let mut lit = U8::splat(0);
    for (f, t) in terms.iter().enumerate() {
        let inl = ln.st[f].eq(inlier);
        let r = ln.r[f];
        let ra = r.abs();
        let w = F8::select(ra.le(huber), sp(1.0), huber / ra);
        ln.w[f] = F8::select(inl, w, z);
        let lit_f = ln.ms[f].gt(z);
        lit = lit + (inl & lit_f).ones();
        let litf = F8::select(lit_f, sp(1.0), z);
        let take = inl & !(ln.sky_free & !lit_f);
        let (e, c, d) = (sp(t.e), sp(t.c), sp(t.d));
        let j0 = e * ((litf * sp(t.s[0]) + c * m_hat[0]) + d * up8[0]);
        let j1 = e * ((litf * sp(t.s[1]) + c * m_hat[1]) + d * up8[1]);
        let j2 = e * ((litf * sp(t.s[2]) + c * m_hat[2]) + d * up8[2]);
        let (wj0, wj1, wj2) = (w * j0, w * j1, w * j2);
        a00 = F8::select(take, a00 + wj0 * j0, a00);
        a01 = F8::select(take, a01 + wj0 * j1, a01);
        a02 = F8::select(take, a02 + wj0 * j2, a02);
        a11 = F8::select(take, a11 + wj1 * j1, a11);
        a12 = F8::select(take, a12 + wj1 * j2, a12);
        a22 = F8::select(take, a22 + wj2 * j2, a22);
        b0 = F8::select(take, b0 + wj0 * r, b0);
        b1 = F8::select(take, b1 + wj1 * r, b1);
        b2 = F8::select(take, b2 + wj2 * r, b2);
        tr = F8::select(take, tr + w * ((j0 * j0 + j1 * j1) + j2 * j2), tr);
    }
    // The step, lane by lane (a 3x3 solve per lane and iteration: scalar code).
    let mut outcome = [GO_ON; LANES];
    for l in 0..LANES {
        if non_finite.0[l] != 0 {
            outcome[l] = SCALAR;
            continue;
        }
        if (lit.0[l] as usize) < params.min_lit {
            outcome[l] = FAILED;
            continue;
        }
        let trl = tr.0[l];
        let mut a = [
            [a00.0[l], a01.0[l], a02.0[l]],
            [a01.0[l], a11.0[l], a12.0[l]],
            [a02.0[l], a12.0[l], a22.0[l]],
        ];
        let mut b = [b0.0[l], b1.0[l], b2.0[l]];
        for (i, row) in a.iter_mut().enumerate() {
            row[i] += 1e-9 * trl;
        }
        let m_l = ln.m_of(l);
        if let Some((pole, weight)) = pole_ridge {
            let mp = super::dot(m_l, pole);
            for i in 0..3 {
                for k in 0..3 {
                    a[i][k] += weight * trl * pole[i] * pole[k];
                }
                b[i] -= weight * trl * mp * pole[i];
            }
        }
        let Some(ai) = inv3(&a) else {
            outcome[l] = FAILED;
            continue;
        };
        let step = matvec(&ai, b);
        let mut m_new = super::add(m_l, step);
        let mut tries = 0;
        while norm(m_new) < 0.05 * norm(m_l) && tries < 10 {
            m_new = super::add(m_l, scale(step, 0.5f64.powi(tries + 1)));
            tries += 1;
        }
        let small = norm(sub(m_new, m_l)) <= 1e-5 * norm(m_l);
        for k in 0..3 {
            ln.m[k].0[l] = m_new[k];
        }
        ln.sigma.0[l] = sigma.0[l];
        if small && changed.0[l] == 0 {
            outcome[l] = CONVERGED;
        }
    }
    outcome
}

/// `super::grow_cast_runs` in every lane (where the classification found a cast shadow),
/// and `changed` then the states' net change over the iteration, as the scalar fit.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn grow_cast_runs(
    ln: &mut Lanes,
    terms: &[FrameTerm],
    mn: F8,
    mu: F8,
    sigma: F8,
    any_cast: U8,
    params: &FitParams,
    changed: &mut U8,
) {
    let sp = F8::splat;
    let grow = sp(params.cast_grow_sigmas) * sigma;
    let dark = sp(params.cast_dark_sigmas) * sigma;
    let dark_on = dark.abs().lt(sp(f64::INFINITY));
    let on = any_cast & (grow.abs().lt(sp(f64::INFINITY)) | dark_on);
    if !on.any() {
        return;
    }
    let neg_grow = lanes!(F8, |l| -grow.0[l]);
    let (inlier, invalid, cast) = (U8::splat(INLIER), U8::splat(INVALID), U8::splat(CAST));
    // Shadow-like: far below the model (a penumbra) or no brighter than its sky-only part.
    let mut shadow = vec![U8::splat(0); ln.frames];
    for (f, t) in terms.iter().enumerate() {
        let sky_only = ln.y[f] - sp(t.e) * (mn * sp(t.c) + sp(t.d) * mu);
        shadow[f] = on & (ln.r[f].lt(neg_grow) | (dark_on & sky_only.lt(dark)));
    }
    let mut grew = U8::splat(0);
    // A forward sweep carries runs later in time, a backward sweep earlier; `prev`: the
    // previous (next) valid frame is cast.
    let mut prev = U8::splat(0);
    for f in 0..ln.frames {
        let st = ln.st[f];
        let join = prev & st.eq(inlier) & shadow[f];
        let st = U8::select(join, cast, st);
        grew = grew | join;
        ln.st[f] = st;
        prev = U8::select(st.ne(invalid), st.eq(cast), prev);
    }
    let mut next = U8::splat(0);
    for f in (0..ln.frames).rev() {
        let st = ln.st[f];
        let join = next & st.eq(inlier) & shadow[f];
        let st = U8::select(join, cast, st);
        grew = grew | join;
        ln.st[f] = st;
        next = U8::select(st.ne(invalid), st.eq(cast), next);
    }
    let mut net = U8::splat(0);
    for (st, entry) in ln.st.iter().zip(&ln.entry) {
        net = net | (*st).ne(*entry);
    }
    *changed = U8::select(grew, net, *changed);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sorting_network_sorts() {
        // Every 0/1 input of up to 12 values (the 0-1 principle: then it sorts any input of
        // that size), and pseudo-random inputs with ties of every size up to 64.
        for n in 1..=12usize {
            let net = sorting_network(n);
            for bits in 0u32..(1 << n) {
                let mut v: Vec<u32> = (0..n).map(|i| (bits >> i) & 1).collect();
                for &(i, j) in &net {
                    let (a, b) = (v[i as usize], v[j as usize]);
                    v[i as usize] = a.min(b);
                    v[j as usize] = a.max(b);
                }
                assert!(v.windows(2).all(|w| w[0] <= w[1]), "n {n} input {bits:b}");
            }
        }
        let mut seed = 7u64;
        for n in 1..=MAX_LANE_FRAMES {
            let net = sorting_network(n);
            for _ in 0..50 {
                let mut v: Vec<u64> = (0..n)
                    .map(|_| {
                        seed = seed
                            .wrapping_mul(6364136223846793005)
                            .wrapping_add(1442695040888963407);
                        (seed >> 40) % 16
                    })
                    .collect();
                let mut want = v.clone();
                want.sort();
                for &(i, j) in &net {
                    let (a, b) = (v[i as usize], v[j as usize]);
                    v[i as usize] = a.min(b);
                    v[j as usize] = a.max(b);
                }
                assert_eq!(v, want, "n {n}");
            }
        }
    }
}
