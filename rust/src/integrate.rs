//! Height from a normal map: weighted least squares on an arbitrary mask.
//!
//! Minimises, over the valid pixels of each connected component,
//!
//! ```text
//!     E(z) = sum over 4-neighbour edges (i, j) of w_ij * (z_j - z_i - g_ij)^2
//! ```
//!
//! the edge form of the Horn-Brooks functional `sum w ((z_x - p)^2 + (z_y - q)^2)`
//! (thesis Sec 6.5 step "height from normals", after Horn & Brooks 1986). The
//! edge gradient `g_ij` is the mean of the two pixels' gradients (trapezoid rule,
//! second-order accurate on smooth surfaces), `w_ij = min(w_i, w_j)` so that one
//! unreliable end is enough to down-weight an edge. The normal equations are a
//! weighted graph Laplacian `L z = b`, singular by one constant per connected
//! component: each component is pinned to mean zero (its offset is not
//! observable from normals) and reported with its own label.
//!
//! Gradients from unit normals in the OpenCV camera frame (x right, y down,
//! z forward; a surface facing the camera has `n_z < 0`):
//! - orthographic: the height `h` points toward the camera (`h = -z_cam` up to
//!   an offset), in pixel units; `h_u = n_x / n_z`, `h_v = n_y / n_z` with `u`
//!   the column and `v` the row index;
//! - pinhole (fx, fy, cx, cy): the unknown is the log depth `l = ln Z`; with the
//!   ray `r = ((u - cx)/fx, (v - cy)/fy, 1)`, `l_u = -n_x / (fx n.r)` and
//!   `l_v = -n_y / (fy n.r)`.
//!
//! Solvers: [`Method::Relaxation`] is the Horn-Brooks scheme (each height
//! replaced by the weighted mean of its neighbours corrected by the gradients,
//! in place in red-black order: Gauss-Seidel on `L z = b`), the reference. [`Method::Pcg`] is
//! conjugate gradients preconditioned by one W-cycle of an aggregation
//! multigrid: 2x2 aggregates keep every coarse level a weighted 4-neighbour
//! grid Laplacian (the exact Galerkin product of piecewise-constant
//! prolongation), smoothed by red-black Gauss-Seidel in parallel (rayon).
//! Both reach the same minimum; `Pcg` needs a few tens of iterations where the
//! relaxation needs millions on a megapixel.

use crate::error::{KernelError, KernelResult};
use rayon::prelude::*;

/// Pixel flag: outside the given mask.
pub const FLAG_OUTSIDE: u8 = 1;
/// Pixel flag: inside the mask but its normal is unusable (NaN, length outside [0.5, 1.5],
/// facing away or steeper than `max_slope_deg`) or its weight is 0/NaN.
pub const FLAG_INVALID_NORMAL: u8 = 2;
/// Pixel flag: valid but without a valid 4-neighbour, so no gradient fixes its
/// height (a one-pixel component): height NaN.
pub const FLAG_ISOLATED: u8 = 4;
/// Pixel flag: an edge at this pixel was down-weighted below half its weight
/// by the robust (discontinuity) reweighting.
pub const FLAG_DISCONTINUITY: u8 = 8;

/// Camera model that turns normals into gradients.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Projection {
    /// Parallel projection; heights in pixel units toward the camera.
    Orthographic,
    /// Pinhole camera with focal lengths and principal point [pixels].
    Pinhole { fx: f64, fy: f64, cx: f64, cy: f64 },
}

/// Linear solver.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// Horn-Brooks relaxation (red-black Gauss-Seidel on the normal equations).
    Relaxation,
    /// Conjugate gradients with an aggregation-multigrid W-cycle preconditioner.
    Pcg,
    /// Stand-alone multigrid W-cycles (same hierarchy as `Pcg`, no Krylov).
    Multigrid,
}

/// Options of [`integrate`].
#[derive(Debug, Clone, Copy)]
pub struct IntegrateOptions {
    pub method: Method,
    /// Stop when `||b - L z|| <= tol ||b||` (Euclidean norms over valid pixels).
    pub tol: f64,
    /// Iteration cap (relaxation sweeps, CG iterations or W-cycles).
    pub max_iterations: usize,
    /// Normals tilted more than this from the viewing ray are treated as holes [rad].
    pub max_slope: f64,
    /// Iteratively reweighted least squares rounds for discontinuities (0 = off).
    pub robust_rounds: usize,
    /// Pinhole only: arithmetic mean depth each component is scaled to.
    pub reference_depth: f64,
    /// Multigrid cycles on each coarser level per visit: 2 = W-cycle (default,
    /// see `COARSE_VISITS`), 1 = V-cycle.
    pub coarse_visits: usize,
}

impl Default for IntegrateOptions {
    fn default() -> Self {
        Self {
            method: Method::Pcg,
            tol: 1e-6,
            max_iterations: 1000,
            max_slope: 85f64.to_radians(),
            robust_rounds: 0,
            reference_depth: 1.0,
            coarse_visits: COARSE_VISITS,
        }
    }
}

/// Output of [`integrate`].
#[derive(Debug, Clone)]
pub struct IntegrationResult {
    /// Height toward the camera, per component mean zero; NaN where unknown.
    /// Orthographic: pixel units. Pinhole: `reference_depth - depth`.
    pub height: Vec<f32>,
    /// Pinhole only: depth along the optical axis `Z`, per component
    /// scaled so that its mean is `reference_depth`; NaN where unknown.
    pub depth: Option<Vec<f32>>,
    /// Component label per pixel: 1..=n (largest first), 0 = not solved.
    pub components: Vec<i32>,
    pub n_components: usize,
    /// Pixels per component, index = label - 1.
    pub component_sizes: Vec<usize>,
    /// Bit flags per pixel (`FLAG_*`).
    pub flags: Vec<u8>,
    /// Iterations of the last solve (summed over robust rounds).
    pub iterations: usize,
    /// Weighted RMS of the gradient misfit `z_j - z_i - g_ij` over edges
    /// (height units per pixel): how far the normals are from integrable.
    pub residual_rms: f64,
    /// Final `||b - L z|| / ||b||` of the linear system.
    pub relative_residual: f64,
    pub converged: bool,
    pub method: Method,
}

/// The weighted 4-neighbour grid Laplacian of one multigrid level.
#[derive(Debug, Clone)]
pub struct GridLaplacian {
    pub nx: usize,
    pub ny: usize,
    /// Weight of the edge (i, j)-(i, j+1), row-major; 0 in the last column.
    pub ew_h: Vec<f64>,
    /// Weight of the edge (i, j)-(i+1, j); 0 in the last row.
    pub ew_v: Vec<f64>,
    /// Sum of incident edge weights.
    pub diag: Vec<f64>,
}

/// A raw pointer that rayon tasks may share; used only where the tasks write
/// disjoint cells (one colour of a red-black sweep) and read the other colour.
#[derive(Clone, Copy)]
struct SharedMut(*mut f64);
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}

impl SharedMut {
    /// Accessor so closures capture the whole (Sync) wrapper, not the raw field.
    fn get(self) -> *mut f64 {
        self.0
    }
}

/// Rows per rayon task so that each task has a few thousand cells (coarse
/// levels are tiny; one task per row would cost more than the work).
fn rows_per_task(nx: usize) -> usize {
    (8192 / nx.max(1)).max(1)
}

impl GridLaplacian {
    fn from_edges(nx: usize, ny: usize, ew_h: Vec<f64>, ew_v: Vec<f64>) -> Self {
        let mut diag = vec![0.0; nx * ny];
        diag.par_chunks_mut(nx)
            .enumerate()
            .with_min_len(rows_per_task(nx))
            .for_each(|(i, row)| {
                for (j, d) in row.iter_mut().enumerate() {
                    let k = i * nx + j;
                    let mut s = ew_h[k] + ew_v[k];
                    if j > 0 {
                        s += ew_h[k - 1];
                    }
                    if i > 0 {
                        s += ew_v[k - nx];
                    }
                    *d = s;
                }
            });
        Self {
            nx,
            ny,
            ew_h,
            ew_v,
            diag,
        }
    }

    /// Sum of the neighbours' values weighted by the edge weights, at cell (i, j).
    #[inline(always)]
    fn neighbour_sum(&self, x: &[f64], i: usize, j: usize) -> f64 {
        let nx = self.nx;
        let k = i * nx + j;
        let mut s = 0.0;
        if j + 1 < nx {
            s += self.ew_h[k] * x[k + 1];
        }
        if j > 0 {
            s += self.ew_h[k - 1] * x[k - 1];
        }
        if i + 1 < self.ny {
            s += self.ew_v[k] * x[k + nx];
        }
        if i > 0 {
            s += self.ew_v[k - nx] * x[k - nx];
        }
        s
    }

    /// y = L x.
    pub fn apply(&self, x: &[f64], y: &mut [f64]) {
        let nx = self.nx;
        y.par_chunks_mut(nx)
            .enumerate()
            .with_min_len(rows_per_task(nx))
            .for_each(|(i, row)| {
                for (j, yv) in row.iter_mut().enumerate() {
                    let k = i * nx + j;
                    *yv = if self.diag[k] > 0.0 {
                        self.diag[k] * x[k] - self.neighbour_sum(x, i, j)
                    } else {
                        0.0
                    };
                }
            });
    }

    /// r = b - L x.
    fn residual(&self, b: &[f64], x: &[f64], r: &mut [f64]) {
        let nx = self.nx;
        r.par_chunks_mut(nx)
            .enumerate()
            .with_min_len(rows_per_task(nx))
            .for_each(|(i, row)| {
                for (j, rv) in row.iter_mut().enumerate() {
                    let k = i * nx + j;
                    *rv = if self.diag[k] > 0.0 {
                        b[k] - (self.diag[k] * x[k] - self.neighbour_sum(x, i, j))
                    } else {
                        0.0
                    };
                }
            });
    }

    /// Gauss-Seidel update of the cells of one colour ((i + j) % 2 == colour).
    fn gs_colour(&self, b: &[f64], x: &mut [f64], colour: usize) {
        let nx = self.nx;
        let ptr = SharedMut(x.as_mut_ptr());
        let len = x.len();
        (0..self.ny)
            .into_par_iter()
            .with_min_len(rows_per_task(nx))
            .for_each(|i| {
                // SAFETY: this task writes only cells of row i with (i + j) % 2 ==
                // colour and reads only their 4-neighbours, which have the other
                // colour and are never written in this pass; no two tasks write
                // the same cell, and all indices are < len.
                let x = unsafe { std::slice::from_raw_parts_mut(ptr.get(), len) };
                let start = (i + colour) % 2;
                let mut j = start;
                while j < nx {
                    let k = i * nx + j;
                    let d = self.diag[k];
                    if d > 0.0 {
                        x[k] = (b[k] + self.neighbour_sum(x, i, j)) / d;
                    }
                    j += 2;
                }
            });
    }

    /// Symmetric pair of sweeps: red then black (forward) or black then red.
    fn smooth(&self, b: &[f64], x: &mut [f64], forward: bool) {
        if forward {
            self.gs_colour(b, x, 0);
            self.gs_colour(b, x, 1);
        } else {
            self.gs_colour(b, x, 1);
            self.gs_colour(b, x, 0);
        }
    }

    /// Galerkin coarse operator for 2x2 piecewise-constant aggregation.
    fn coarsen(&self) -> GridLaplacian {
        let (nx, ny) = (self.nx, self.ny);
        let cnx = nx.div_ceil(2);
        let cny = ny.div_ceil(2);
        let mut ew_h = vec![0.0; cnx * cny];
        let mut ew_v = vec![0.0; cnx * cny];
        ew_h.par_chunks_mut(cnx)
            .zip(ew_v.par_chunks_mut(cnx))
            .enumerate()
            .for_each(|(ci, (hrow, vrow))| {
                for cj in 0..cnx {
                    // Fine edges from column 2cj+1 to 2cj+2 in rows 2ci, 2ci+1.
                    let fj = 2 * cj + 1;
                    if fj + 1 < nx {
                        let mut s = 0.0;
                        for fi in [2 * ci, 2 * ci + 1] {
                            if fi < ny {
                                s += self.ew_h[fi * nx + fj];
                            }
                        }
                        hrow[cj] = s;
                    }
                    // Fine edges from row 2ci+1 to 2ci+2 in columns 2cj, 2cj+1.
                    let fi = 2 * ci + 1;
                    if fi + 1 < ny {
                        let mut s = 0.0;
                        for fj in [2 * cj, 2 * cj + 1] {
                            if fj < nx {
                                s += self.ew_v[fi * nx + fj];
                            }
                        }
                        vrow[cj] = s;
                    }
                }
            });
        GridLaplacian::from_edges(cnx, cny, ew_h, ew_v)
    }
}

/// Aggregation multigrid hierarchy used as solver or preconditioner.
struct Multigrid<'a> {
    /// The finest level (borrowed: a megapixel operator is not copied).
    fine: &'a GridLaplacian,
    /// Levels 1.. (coarser and coarser, down to at most 2x2 cells).
    coarse: Vec<GridLaplacian>,
    /// Factor on the coarse-grid correction.
    scale: f64,
    /// Cycles on each coarser level per visit (`COARSE_VISITS`).
    visits: usize,
    /// Scratch per level: right-hand side, solution, residual.
    rhs: Vec<Vec<f64>>,
    sol: Vec<Vec<f64>>,
    res: Vec<Vec<f64>>,
}

/// Pre- and post-smoothing sweep pairs per level.
const SMOOTH_STEPS: usize = 1;
/// Symmetric sweep pairs on the coarsest level (at most 2x2 cells).
const COARSEST_STEPS: usize = 8;
/// Scaling of the coarse-grid correction: piecewise-constant prolongation
/// under-estimates smooth errors' energy, a factor near 2 compensates
/// (Braess 1995, "Towards algebraic multigrid for elliptic problems of second
/// order"). Measured PCG iterations to 1e-6 on a 1 MP disc
/// (`coarse_scale_sweep`): 1.0: 79, 1.6: 19, 1.8: 12, 1.9: 10, 2.0: 8, 2.2: 12.
/// 1.9 keeps the coarse correction's error factor (1 - scale) inside (-1, 1)
/// with margin, so the cycle stays a contraction and the preconditioner SPD.
const COARSE_SCALE: f64 = 1.9;

/// Cycles on level `l + 1` per visit of level `l` (1 = V-cycle, 2 = W-cycle).
/// Plain 2x2 aggregation loses accuracy level after level (each coarse
/// problem solved by one cycle of the next is a poor solve), and much more
/// on a fragmented domain with strongly varying weights than on a disc: on
/// the pipeline's real 1 MP height problem (253 components, weights from
/// 2e-5 to 1) PCG needs 93 iterations to 1e-6 with V-cycles and 38 with
/// W-cycles, for about 2x less CPU in all (a W-cycle costs ~1.1-1.3 V-cycles:
/// level `l` is visited `2^l` times but has `4^-l` of the cells). Three
/// visits: 35 iterations but more CPU. Measured with `COARSE_SCALE` 1.5 / 1.8
/// / 1.9 / 2.0: 46 / 40 / 38 / 37 iterations. On the bench's seeded 1 MP
/// fragmented scene (295 components, 2 % of the pixels at weight 2e-5) the
/// gain is smaller: 130 -> 85 iterations to 1e-6, 1.16x less CPU
/// (bench/bench_integrate.py). Tried and not kept: an energy-minimising step
/// length on each coarse correction instead of the fixed scale (with flexible
/// CG): 114 iterations (V) / 48 (W); f32 edge weights with the diagonal
/// recomputed per pass: 20 % more CPU (the passes are not bandwidth bound here).
const COARSE_VISITS: usize = 2;

/// Level `l` of a hierarchy (0 = the fine operator).
fn lvl<'b>(fine: &'b GridLaplacian, coarse: &'b [GridLaplacian], l: usize) -> &'b GridLaplacian {
    if l == 0 {
        fine
    } else {
        &coarse[l - 1]
    }
}

impl<'a> Multigrid<'a> {
    fn new(fine: &'a GridLaplacian, scale: f64, visits: usize) -> Self {
        let mut coarse: Vec<GridLaplacian> = Vec::new();
        loop {
            let last = coarse.last().unwrap_or(fine);
            if last.nx <= 2 && last.ny <= 2 {
                break;
            }
            let c = last.coarsen();
            coarse.push(c);
        }
        let sizes: Vec<usize> = std::iter::once(fine)
            .chain(coarse.iter())
            .map(|l| l.nx * l.ny)
            .collect();
        let rhs = sizes.iter().map(|n| vec![0.0; *n]).collect();
        let sol = sizes.iter().map(|n| vec![0.0; *n]).collect();
        let res = sizes.iter().map(|n| vec![0.0; *n]).collect();
        Self {
            fine,
            coarse,
            scale,
            visits,
            rhs,
            sol,
            res,
        }
    }

    /// z = M^{-1} r: one symmetric W-cycle from a zero initial guess.
    fn precondition(&mut self, r: &[f64], z: &mut [f64]) {
        self.rhs[0].copy_from_slice(r);
        self.sol[0].iter_mut().for_each(|v| *v = 0.0);
        self.vcycle(0);
        z.copy_from_slice(&self.sol[0]);
    }

    fn vcycle(&mut self, l: usize) {
        let last = self.coarse.len();
        if l == last {
            let level = &lvl(self.fine, &self.coarse, l);
            for _ in 0..COARSEST_STEPS {
                level.smooth(&self.rhs[l], &mut self.sol[l], true);
            }
            for _ in 0..COARSEST_STEPS {
                level.smooth(&self.rhs[l], &mut self.sol[l], false);
            }
            return;
        }
        {
            let level = &lvl(self.fine, &self.coarse, l);
            for _ in 0..SMOOTH_STEPS {
                level.smooth(&self.rhs[l], &mut self.sol[l], true);
            }
            level.residual(&self.rhs[l], &self.sol[l], &mut self.res[l]);
        }
        // Restrict: sum the 2x2 residuals into the coarse right-hand side.
        {
            let (nx, ny) = (
                lvl(self.fine, &self.coarse, l).nx,
                lvl(self.fine, &self.coarse, l).ny,
            );
            let cnx = lvl(self.fine, &self.coarse, l + 1).nx;
            let res = &self.res[l];
            let (lo, hi) = self.rhs.split_at_mut(l + 1);
            let _ = lo;
            hi[0]
                .par_chunks_mut(cnx)
                .enumerate()
                .with_min_len(rows_per_task(cnx))
                .for_each(|(ci, row)| {
                    for (cj, v) in row.iter_mut().enumerate() {
                        let mut s = 0.0;
                        for fi in [2 * ci, 2 * ci + 1] {
                            if fi >= ny {
                                continue;
                            }
                            for fj in [2 * cj, 2 * cj + 1] {
                                if fj < nx {
                                    s += res[fi * nx + fj];
                                }
                            }
                        }
                        *v = s;
                    }
                });
            self.sol[l + 1].iter_mut().for_each(|v| *v = 0.0);
        }
        // W-cycle: the next level is solved by `COARSE_VISITS` cycles of its own
        // (the coarsest level by its own sweeps, once).
        let visits = if l + 1 == self.coarse.len() {
            1
        } else {
            self.visits
        };
        for _ in 0..visits {
            self.vcycle(l + 1);
        }
        // Prolong: add the (scaled) coarse correction to every fine cell.
        {
            let nx = lvl(self.fine, &self.coarse, l).nx;
            let cnx = lvl(self.fine, &self.coarse, l + 1).nx;
            let scale = self.scale;
            let (lo, hi) = self.sol.split_at_mut(l + 1);
            let coarse = &hi[0];
            let diag = &lvl(self.fine, &self.coarse, l).diag;
            lo[l]
                .par_chunks_mut(nx)
                .enumerate()
                .with_min_len(rows_per_task(nx))
                .for_each(|(i, row)| {
                    let crow = &coarse[(i / 2) * cnx..(i / 2 + 1) * cnx];
                    for (j, v) in row.iter_mut().enumerate() {
                        if diag[i * nx + j] > 0.0 {
                            *v += scale * crow[j / 2];
                        }
                    }
                });
        }
        let level = &lvl(self.fine, &self.coarse, l);
        for _ in 0..SMOOTH_STEPS {
            level.smooth(&self.rhs[l], &mut self.sol[l], false);
        }
    }
}

/// Dot product, the same bits on every run: rayon's `sum` adds the chunks'
/// partial sums in whatever tree work stealing made (the 1 MP height map
/// differed by up to 0.009 between identical runs), so the partials are
/// collected in chunk order and added sequentially (256 of them at 1 MP).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let partial: Vec<f64> = a
        .par_chunks(4096)
        .zip(b.par_chunks(4096))
        .map(|(x, y)| x.iter().zip(y).map(|(p, q)| p * q).sum::<f64>())
        .collect();
    partial.iter().sum()
}

fn axpy(alpha: f64, x: &[f64], y: &mut [f64]) {
    y.par_chunks_mut(4096)
        .zip(x.par_chunks(4096))
        .for_each(|(yc, xc)| yc.iter_mut().zip(xc).for_each(|(yv, xv)| *yv += alpha * xv));
}

/// Outcome of a linear solve.
#[derive(Debug, Clone, Copy)]
pub struct SolveStats {
    pub iterations: usize,
    pub relative_residual: f64,
    pub converged: bool,
}

/// Solve `L x = b` by conjugate gradients with a multigrid W-cycle
/// preconditioner; `x` is the initial guess and the result.
pub fn solve_pcg(
    lap: &GridLaplacian,
    b: &[f64],
    x: &mut [f64],
    tol: f64,
    max_iter: usize,
) -> SolveStats {
    solve_pcg_scaled(lap, b, x, tol, max_iter, COARSE_SCALE, COARSE_VISITS)
}

fn solve_pcg_scaled(
    lap: &GridLaplacian,
    b: &[f64],
    x: &mut [f64],
    tol: f64,
    max_iter: usize,
    scale: f64,
    visits: usize,
) -> SolveStats {
    let bnorm = dot(b, b).sqrt();
    let n = b.len();
    let mut r = vec![0.0; n];
    lap.residual(b, x, &mut r);
    if bnorm == 0.0 {
        return SolveStats {
            iterations: 0,
            relative_residual: 0.0,
            converged: true,
        };
    }
    let mut rel = dot(&r, &r).sqrt() / bnorm;
    if rel <= tol {
        return SolveStats {
            iterations: 0,
            relative_residual: rel,
            converged: true,
        };
    }
    let mut mg = Multigrid::new(lap, scale, visits);
    let mut z = vec![0.0; n];
    mg.precondition(&r, &mut z);
    let mut p = z.clone();
    let mut rz = dot(&r, &z);
    let mut ap = vec![0.0; n];
    let mut it = 0;
    while it < max_iter {
        lap.apply(&p, &mut ap);
        let pap = dot(&p, &ap);
        if pap <= 0.0 || !pap.is_finite() {
            break;
        }
        let alpha = rz / pap;
        axpy(alpha, &p, x);
        axpy(-alpha, &ap, &mut r);
        it += 1;
        rel = dot(&r, &r).sqrt() / bnorm;
        if rel <= tol {
            break;
        }
        mg.precondition(&r, &mut z);
        let rz_new = dot(&r, &z);
        let beta = rz_new / rz;
        rz = rz_new;
        p.par_chunks_mut(4096)
            .zip(z.par_chunks(4096))
            .for_each(|(pc, zc)| {
                pc.iter_mut()
                    .zip(zc)
                    .for_each(|(pv, zv)| *pv = zv + beta * *pv)
            });
    }
    // The recursively updated residual drifts slightly; report the true one.
    lap.residual(b, x, &mut r);
    rel = dot(&r, &r).sqrt() / bnorm;
    SolveStats {
        iterations: it,
        relative_residual: rel,
        converged: rel <= tol * 1.5,
    }
}

/// Solve `L x = b` by stand-alone W-cycles.
pub fn solve_multigrid(
    lap: &GridLaplacian,
    b: &[f64],
    x: &mut [f64],
    tol: f64,
    max_iter: usize,
) -> SolveStats {
    solve_multigrid_cycles(lap, b, x, tol, max_iter, COARSE_VISITS)
}

fn solve_multigrid_cycles(
    lap: &GridLaplacian,
    b: &[f64],
    x: &mut [f64],
    tol: f64,
    max_iter: usize,
    visits: usize,
) -> SolveStats {
    let bnorm = dot(b, b).sqrt();
    let n = b.len();
    let mut r = vec![0.0; n];
    let mut e = vec![0.0; n];
    lap.residual(b, x, &mut r);
    if bnorm == 0.0 {
        return SolveStats {
            iterations: 0,
            relative_residual: 0.0,
            converged: true,
        };
    }
    let mut rel = dot(&r, &r).sqrt() / bnorm;
    let mut mg = Multigrid::new(lap, COARSE_SCALE, visits);
    let mut it = 0;
    while rel > tol && it < max_iter {
        mg.precondition(&r, &mut e);
        axpy(1.0, &e, x);
        lap.residual(b, x, &mut r);
        rel = dot(&r, &r).sqrt() / bnorm;
        it += 1;
    }
    SolveStats {
        iterations: it,
        relative_residual: rel,
        converged: rel <= tol,
    }
}

/// Horn-Brooks relaxation: sweeps replacing every height by
/// `x_i <- (b_i + sum_j w_ij x_j) / d_i`, the weighted mean of its neighbours
/// corrected by the gradients. Updates are in place in red-black order
/// (Gauss-Seidel): the simultaneous (Jacobi) form never damps the checkerboard
/// mode of a pixel grid (an eigenvalue of -1 of its iteration matrix, the grid
/// graph being bipartite), and in-place sweeps converge twice as fast. The
/// residual is checked every 25 sweeps.
pub fn solve_relaxation(
    lap: &GridLaplacian,
    b: &[f64],
    x: &mut [f64],
    tol: f64,
    max_iter: usize,
) -> SolveStats {
    let bnorm = dot(b, b).sqrt();
    let n = b.len();
    let mut r = vec![0.0; n];
    if bnorm == 0.0 {
        return SolveStats {
            iterations: 0,
            relative_residual: 0.0,
            converged: true,
        };
    }
    let check_every = 25;
    let mut it = 0;
    lap.residual(b, x, &mut r);
    let mut rel = dot(&r, &r).sqrt() / bnorm;
    while rel > tol && it < max_iter {
        let steps = check_every.min(max_iter - it);
        for _ in 0..steps {
            lap.smooth(b, x, true);
        }
        it += steps;
        lap.residual(b, x, &mut r);
        rel = dot(&r, &r).sqrt() / bnorm;
    }
    SolveStats {
        iterations: it,
        relative_residual: rel,
        converged: rel <= tol,
    }
}

/// Per-pixel gradients and validity.
struct Gradients {
    p: Vec<f64>,
    q: Vec<f64>,
    w: Vec<f64>,
    valid: Vec<bool>,
    flags: Vec<u8>,
}

fn gradients(
    normals: &[f32],
    width: usize,
    height: usize,
    mask: Option<&[bool]>,
    weights: Option<&[f32]>,
    proj: Projection,
    max_slope: f64,
) -> Gradients {
    let n = width * height;
    let cos_max = max_slope.cos();
    let mut p = vec![0.0; n];
    let mut q = vec![0.0; n];
    let mut w = vec![0.0; n];
    let mut valid = vec![false; n];
    let mut flags = vec![0u8; n];
    p.par_chunks_mut(width)
        .zip(q.par_chunks_mut(width))
        .zip(w.par_chunks_mut(width))
        .zip(valid.par_chunks_mut(width))
        .zip(flags.par_chunks_mut(width))
        .enumerate()
        .for_each(|(i, ((((pr, qr), wr), vr), fr))| {
            for j in 0..width {
                let k = i * width + j;
                if let Some(m) = mask {
                    if !m[k] {
                        fr[j] = FLAG_OUTSIDE;
                        continue;
                    }
                }
                let wk = weights.map_or(1.0, |ws| ws[k] as f64);
                let (nx, ny, nz) = (
                    normals[3 * k] as f64,
                    normals[3 * k + 1] as f64,
                    normals[3 * k + 2] as f64,
                );
                let len = (nx * nx + ny * ny + nz * nz).sqrt();
                let ok_basic =
                    wk.is_finite() && wk > 0.0 && len.is_finite() && len > 0.5 && len < 1.5;
                if !ok_basic {
                    fr[j] = FLAG_INVALID_NORMAL;
                    continue;
                }
                let (nx, ny, nz) = (nx / len, ny / len, nz / len);
                let (gp, gq, cos_view) = match proj {
                    Projection::Orthographic => (nx / nz, ny / nz, -nz),
                    Projection::Pinhole { fx, fy, cx, cy } => {
                        let rx = (j as f64 - cx) / fx;
                        let ry = (i as f64 - cy) / fy;
                        let nr = nx * rx + ny * ry + nz;
                        let rlen = (rx * rx + ry * ry + 1.0).sqrt();
                        (-nx / (fx * nr), -ny / (fy * nr), -nr / rlen)
                    }
                };
                if !(cos_view >= cos_max && cos_view > 1e-6 && gp.is_finite() && gq.is_finite()) {
                    fr[j] = FLAG_INVALID_NORMAL;
                    continue;
                }
                pr[j] = gp;
                qr[j] = gq;
                wr[j] = wk;
                vr[j] = true;
            }
        });
    Gradients {
        p,
        q,
        w,
        valid,
        flags,
    }
}

/// Edge weights and gradients: horizontal edge k = (k, k+1), vertical (k, k+width).
struct Edges {
    wh: Vec<f64>,
    wv: Vec<f64>,
    gh: Vec<f64>,
    gv: Vec<f64>,
}

fn edges(g: &Gradients, width: usize, height: usize) -> Edges {
    let n = width * height;
    let mut wh = vec![0.0; n];
    let mut wv = vec![0.0; n];
    let mut gh = vec![0.0; n];
    let mut gv = vec![0.0; n];
    wh.par_chunks_mut(width)
        .zip(wv.par_chunks_mut(width))
        .zip(gh.par_chunks_mut(width))
        .zip(gv.par_chunks_mut(width))
        .enumerate()
        .for_each(|(i, (((whr, wvr), ghr), gvr))| {
            for j in 0..width {
                let k = i * width + j;
                if !g.valid[k] {
                    continue;
                }
                if j + 1 < width && g.valid[k + 1] {
                    whr[j] = g.w[k].min(g.w[k + 1]);
                    ghr[j] = 0.5 * (g.p[k] + g.p[k + 1]);
                }
                if i + 1 < height && g.valid[k + width] {
                    wvr[j] = g.w[k].min(g.w[k + width]);
                    gvr[j] = 0.5 * (g.q[k] + g.q[k + width]);
                }
            }
        });
    Edges { wh, wv, gh, gv }
}

/// Right-hand side `b = D^T W g` of the normal equations.
fn rhs(e: &Edges, wh: &[f64], wv: &[f64], width: usize, height: usize) -> Vec<f64> {
    let mut b = vec![0.0; width * height];
    b.par_chunks_mut(width).enumerate().for_each(|(i, row)| {
        for (j, v) in row.iter_mut().enumerate() {
            let k = i * width + j;
            // Tail of the edges to the right and below, head of those from the left and above.
            let mut s = -wh[k] * e.gh[k] - wv[k] * e.gv[k];
            if j > 0 {
                s += wh[k - 1] * e.gh[k - 1];
            }
            if i > 0 {
                s += wv[k - width] * e.gv[k - width];
            }
            *v = s;
        }
    });
    b
}

/// Connected components of the edge graph (4-connectivity through edges of
/// positive weight); labels 1..=n by decreasing size, 0 for pixels without edges.
pub fn label_components(
    wh: &[f64],
    wv: &[f64],
    width: usize,
    height: usize,
) -> (Vec<i32>, Vec<usize>) {
    let n = width * height;
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn find(parent: &mut [u32], mut a: u32) -> u32 {
        while parent[a as usize] != a {
            let up = parent[parent[a as usize] as usize];
            parent[a as usize] = up;
            a = up;
        }
        a
    }
    let mut has_edge = vec![false; n];
    for k in 0..n {
        let link = |a: usize, b: usize, parent: &mut [u32]| {
            let ra = find(parent, a as u32);
            let rb = find(parent, b as u32);
            if ra != rb {
                let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
                parent[hi as usize] = lo;
            }
        };
        if wh[k] > 0.0 {
            link(k, k + 1, &mut parent);
            has_edge[k] = true;
            has_edge[k + 1] = true;
        }
        if wv[k] > 0.0 {
            link(k, k + width, &mut parent);
            has_edge[k] = true;
            has_edge[k + width] = true;
        }
    }
    let _ = height;
    let mut root_size = std::collections::HashMap::new();
    let mut roots = vec![u32::MAX; n];
    for k in 0..n {
        if has_edge[k] {
            let r = find(&mut parent, k as u32);
            roots[k] = r;
            *root_size.entry(r).or_insert(0usize) += 1;
        }
    }
    let mut order: Vec<(u32, usize)> = root_size.into_iter().collect();
    order.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    let mut label_of = std::collections::HashMap::new();
    let mut sizes = Vec::with_capacity(order.len());
    for (idx, (r, s)) in order.iter().enumerate() {
        label_of.insert(*r, idx as i32 + 1);
        sizes.push(*s);
    }
    let labels = roots
        .iter()
        .map(|r| if *r == u32::MAX { 0 } else { label_of[r] })
        .collect();
    (labels, sizes)
}

fn solve(lap: &GridLaplacian, b: &[f64], x: &mut [f64], opts: &IntegrateOptions) -> SolveStats {
    match opts.method {
        Method::Relaxation => solve_relaxation(lap, b, x, opts.tol, opts.max_iterations),
        Method::Pcg => solve_pcg_scaled(
            lap,
            b,
            x,
            opts.tol,
            opts.max_iterations,
            COARSE_SCALE,
            opts.coarse_visits.max(1),
        ),
        Method::Multigrid => solve_multigrid_cycles(
            lap,
            b,
            x,
            opts.tol,
            opts.max_iterations,
            opts.coarse_visits.max(1),
        ),
    }
}

/// Weighted RMS of the edge misfits and the misfits themselves.
fn edge_misfit(
    x: &[f64],
    e: &Edges,
    wh: &[f64],
    wv: &[f64],
    width: usize,
) -> (Vec<f64>, Vec<f64>, f64) {
    let n = x.len();
    let mut rh = vec![0.0; n];
    let mut rv = vec![0.0; n];
    for k in 0..n {
        if wh[k] > 0.0 {
            rh[k] = x[k + 1] - x[k] - e.gh[k];
        }
        if wv[k] > 0.0 {
            rv[k] = x[k + width] - x[k] - e.gv[k];
        }
    }
    let mut sw = 0.0;
    let mut swr = 0.0;
    for k in 0..n {
        sw += wh[k] + wv[k];
        swr += wh[k] * rh[k] * rh[k] + wv[k] * rv[k] * rv[k];
    }
    let rms = if sw > 0.0 {
        (swr / sw).sqrt()
    } else {
        f64::NAN
    };
    (rh, rv, rms)
}

/// Integrate a normal map (see the module documentation).
///
/// `normals` is (height, width, 3) row-major, `mask` and `weights` (height, width).
/// Errors: wrong lengths, negative weights, bad camera parameters, or no
/// valid pixel with a valid neighbour (`Degenerate`).
pub fn integrate(
    normals: &[f32],
    width: usize,
    height: usize,
    mask: Option<&[bool]>,
    weights: Option<&[f32]>,
    proj: Projection,
    opts: &IntegrateOptions,
) -> KernelResult<IntegrationResult> {
    let n = width * height;
    if width == 0 || height == 0 {
        return Err(KernelError::InvalidInput(
            "normals: empty image (0 rows or columns)".into(),
        ));
    }
    if normals.len() != 3 * n {
        return Err(KernelError::InvalidInput(format!(
            "normals: expected {} values for a {}x{}x3 map, got {}",
            3 * n,
            height,
            width,
            normals.len()
        )));
    }
    if let Some(m) = mask {
        if m.len() != n {
            return Err(KernelError::InvalidInput(format!(
                "mask: expected shape ({height}, {width}) like the normals, got {} values",
                m.len()
            )));
        }
    }
    if let Some(ws) = weights {
        if ws.len() != n {
            return Err(KernelError::InvalidInput(format!(
                "weights: expected shape ({height}, {width}) like the normals, got {} values",
                ws.len()
            )));
        }
        if ws.iter().any(|v| *v < 0.0 || *v == f32::INFINITY) {
            return Err(KernelError::InvalidInput(
                "weights: must be finite and >= 0 (0 or NaN marks a pixel to ignore)".into(),
            ));
        }
    }
    if let Projection::Pinhole { fx, fy, cx, cy } = proj {
        if !(fx.is_finite()
            && fy.is_finite()
            && fx > 0.0
            && fy > 0.0
            && cx.is_finite()
            && cy.is_finite())
        {
            return Err(KernelError::InvalidInput(format!(
                "camera: focal lengths must be finite and > 0 and the principal point finite, got fx={fx}, fy={fy}, cx={cx}, cy={cy}"
            )));
        }
        if !(opts.reference_depth.is_finite() && opts.reference_depth > 0.0) {
            return Err(KernelError::InvalidInput(format!(
                "reference_depth: must be finite and > 0, got {}",
                opts.reference_depth
            )));
        }
    }
    if !(opts.tol.is_finite() && opts.tol > 0.0) {
        return Err(KernelError::InvalidInput(format!(
            "tol: must be > 0, got {}",
            opts.tol
        )));
    }
    if !(opts.max_slope > 0.0 && opts.max_slope <= std::f64::consts::FRAC_PI_2) {
        return Err(KernelError::InvalidInput(
            "max_slope_deg: must be in (0, 90] degrees".into(),
        ));
    }

    let grads = gradients(normals, width, height, mask, weights, proj, opts.max_slope);
    let mut flags = grads.flags.clone();
    let e = edges(&grads, width, height);
    let (labels, sizes) = label_components(&e.wh, &e.wv, width, height);
    for k in 0..n {
        if grads.valid[k] && labels[k] == 0 {
            flags[k] |= FLAG_ISOLATED;
        }
    }
    if sizes.is_empty() {
        let n_valid = grads.valid.iter().filter(|v| **v).count();
        let n_mask = mask.map_or(n, |m| m.iter().filter(|v| **v).count());
        let msg = if n_mask == 0 {
            "mask: no pixel selected; give a mask with at least two neighbouring object pixels"
                .to_string()
        } else if n_valid == 0 {
            format!(
                "normals: none of the {n_mask} masked pixels has a usable normal and weight (normal NaN, of length outside [0.5, 1.5], facing away or steeper than max_slope_deg, or weight 0/NaN)"
            )
        } else {
            format!(
                "normals: the {n_valid} usable pixels are all isolated (no usable 4-neighbour); heights cannot be integrated"
            )
        };
        return Err(KernelError::Degenerate(msg));
    }

    let mut wh = e.wh.clone();
    let mut wv = e.wv.clone();
    let mut x = vec![0.0; n];
    let mut total_iters = 0;
    let mut stats;
    let mut round = 0;
    loop {
        let lap = GridLaplacian::from_edges(width, height, wh.clone(), wv.clone());
        let b = rhs(&e, &wh, &wv, width, height);
        stats = solve(&lap, &b, &mut x, opts);
        total_iters += stats.iterations;
        if round >= opts.robust_rounds {
            break;
        }
        round += 1;
        // Robust reweighting (IRLS with a Cauchy penalty): edges whose misfit
        // is far beyond the typical one are taken for depth discontinuities or
        // wrong normals and lose weight, so the surface may bend there.
        let (rh, rv, _) = edge_misfit(&x, &e, &e.wh, &e.wv, width);
        let mut mags: Vec<f64> = (0..n)
            .flat_map(|k| {
                let a = if e.wh[k] > 0.0 {
                    Some(rh[k].abs())
                } else {
                    None
                };
                let c = if e.wv[k] > 0.0 {
                    Some(rv[k].abs())
                } else {
                    None
                };
                a.into_iter().chain(c)
            })
            .collect();
        if mags.is_empty() {
            break;
        }
        let mid = mags.len() / 2;
        mags.select_nth_unstable_by(mid, |a, b| a.partial_cmp(b).unwrap());
        // Scale floor: misfits below ~0.01 px/px are noise-level for unit normals.
        let sigma = (1.4826 * mags[mid]).max(1e-2);
        let c = 2.385 * sigma;
        for k in 0..n {
            if e.wh[k] > 0.0 {
                wh[k] = e.wh[k] / (1.0 + (rh[k] / c).powi(2));
            }
            if e.wv[k] > 0.0 {
                wv[k] = e.wv[k] / (1.0 + (rv[k] / c).powi(2));
            }
        }
    }
    if opts.robust_rounds > 0 {
        for k in 0..n {
            if e.wh[k] > 0.0 && wh[k] < 0.5 * e.wh[k] {
                flags[k] |= FLAG_DISCONTINUITY;
                flags[k + 1] |= FLAG_DISCONTINUITY;
            }
            if e.wv[k] > 0.0 && wv[k] < 0.5 * e.wv[k] {
                flags[k] |= FLAG_DISCONTINUITY;
                flags[k + width] |= FLAG_DISCONTINUITY;
            }
        }
    }
    let (_, _, residual_rms) = edge_misfit(&x, &e, &e.wh, &e.wv, width);

    // Pin every component to mean zero (orthographic) or mean depth (pinhole).
    let nc = sizes.len();
    let mut sum = vec![0.0; nc];
    for k in 0..n {
        if labels[k] > 0 {
            sum[(labels[k] - 1) as usize] += x[k];
        }
    }
    let mean: Vec<f64> = sum.iter().zip(&sizes).map(|(s, c)| s / *c as f64).collect();
    let mut height_map = vec![f32::NAN; n];
    let mut depth_map = None;
    match proj {
        Projection::Orthographic => {
            for k in 0..n {
                if labels[k] > 0 {
                    height_map[k] = (x[k] - mean[(labels[k] - 1) as usize]) as f32;
                }
            }
        }
        Projection::Pinhole { .. } => {
            // Z = s_c exp(l - mean_c), with s_c making the mean depth reference_depth.
            let mut zsum = vec![0.0; nc];
            for k in 0..n {
                if labels[k] > 0 {
                    let c = (labels[k] - 1) as usize;
                    zsum[c] += (x[k] - mean[c]).exp();
                }
            }
            let scale: Vec<f64> = zsum
                .iter()
                .zip(&sizes)
                .map(|(s, c)| opts.reference_depth * (*c as f64) / s)
                .collect();
            let mut depth = vec![f32::NAN; n];
            for k in 0..n {
                if labels[k] > 0 {
                    let c = (labels[k] - 1) as usize;
                    let z = scale[c] * (x[k] - mean[c]).exp();
                    depth[k] = z as f32;
                    height_map[k] = (opts.reference_depth - z) as f32;
                }
            }
            depth_map = Some(depth);
        }
    }
    Ok(IntegrationResult {
        height: height_map,
        depth: depth_map,
        components: labels,
        n_components: nc,
        component_sizes: sizes,
        flags,
        iterations: total_iters,
        residual_rms,
        relative_residual: stats.relative_residual,
        converged: stats.converged,
        method: opts.method,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Unit normals (OpenCV frame, facing the camera) of the height field h(u, v)
    /// given its gradients, orthographic: n ∝ (h_u, h_v, -1) ... with
    /// h_u = n_x / n_z, i.e. n = (-h_u, -h_v, 1) * (-1) / len.
    fn normals_from_gradients(hu: &[f64], hv: &[f64]) -> Vec<f32> {
        let mut out = Vec::with_capacity(hu.len() * 3);
        for (a, b) in hu.iter().zip(hv) {
            let len = (a * a + b * b + 1.0).sqrt();
            out.push((-a / len) as f32);
            out.push((-b / len) as f32);
            out.push((-1.0 / len) as f32);
        }
        out
    }

    fn sphere(width: usize, height: usize, radius: f64) -> (Vec<f32>, Vec<bool>, Vec<f64>) {
        let (cu, cv) = (width as f64 / 2.0 - 0.5, height as f64 / 2.0 - 0.5);
        let mut hu = vec![0.0; width * height];
        let mut hv = vec![0.0; width * height];
        let mut mask = vec![false; width * height];
        let mut h = vec![f64::NAN; width * height];
        for i in 0..height {
            for j in 0..width {
                let k = i * width + j;
                let (du, dv) = (j as f64 - cu, i as f64 - cv);
                let r2 = du * du + dv * dv;
                if r2 < (0.8 * radius).powi(2) {
                    let s = (radius * radius - r2).sqrt();
                    h[k] = s;
                    hu[k] = -du / s;
                    hv[k] = -dv / s;
                    mask[k] = true;
                }
            }
        }
        (normals_from_gradients(&hu, &hv), mask, h)
    }

    fn rmse_to_truth(res: &IntegrationResult, truth: &[f64]) -> f64 {
        let mut pairs = vec![];
        for (a, b) in res.height.iter().zip(truth) {
            if a.is_finite() && b.is_finite() {
                pairs.push((*a as f64, *b));
            }
        }
        let ma = pairs.iter().map(|p| p.0).sum::<f64>() / pairs.len() as f64;
        let mb = pairs.iter().map(|p| p.1).sum::<f64>() / pairs.len() as f64;
        (pairs
            .iter()
            .map(|p| (p.0 - ma - p.1 + mb).powi(2))
            .sum::<f64>()
            / pairs.len() as f64)
            .sqrt()
    }

    #[test]
    fn sphere_cap_pcg_matches_truth() {
        let (w, h) = (96, 80);
        let (n, m, truth) = sphere(w, h, 35.0);
        let opts = IntegrateOptions::default();
        let res = integrate(&n, w, h, Some(&m), None, Projection::Orthographic, &opts).unwrap();
        assert!(res.converged);
        assert_eq!(res.n_components, 1);
        // Trapezoid discretisation error on a cap of slope up to 53 deg: well below 0.1 px.
        let e = rmse_to_truth(&res, &truth);
        assert!(e < 0.1, "rmse {e}");
        assert!(res.iterations < 40, "iterations {}", res.iterations);
    }

    /// Tuning run for `COARSE_SCALE` (not a check): `cargo test --release
    /// coarse_scale_sweep -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn coarse_scale_sweep() {
        let (w, h) = (1024, 1024);
        let (n, m, _) = sphere(w, h, 600.0);
        let g = gradients(&n, w, h, Some(&m), None, Projection::Orthographic, 1.5);
        let e = edges(&g, w, h);
        let lap = GridLaplacian::from_edges(w, h, e.wh.clone(), e.wv.clone());
        let b = rhs(&e, &e.wh, &e.wv, w, h);
        for scale in [1.0, 1.6, 1.8, 1.9, 2.0, 2.2] {
            let mut x = vec![0.0; w * h];
            let t = std::time::Instant::now();
            let s = solve_pcg_scaled(&lap, &b, &mut x, 1e-6, 500, scale, COARSE_VISITS);
            println!(
                "scale {scale}: {} iterations, {:?}",
                s.iterations,
                t.elapsed()
            );
        }
    }

    /// A fragmented, strongly weighted domain like the pipeline's height
    /// problem: a disc with 1200 seeded holes (1-5 px), 300 islands of 1-6 px
    /// and thin cracks, weights spanning four decades (smooth log field times
    /// per-pixel noise, some pixels at 1e-4).
    fn fragmented(w: usize, h: usize) -> (Vec<f32>, Vec<bool>, Vec<f32>) {
        let mut state: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut rnd = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let (cu, cv) = (w as f64 / 2.0, h as f64 / 2.0);
        let rad = 0.45 * w.min(h) as f64;
        let mut mask = vec![false; w * h];
        for i in 0..h {
            for j in 0..w {
                let (du, dv) = (j as f64 - cu, i as f64 - cv);
                mask[i * w + j] = du * du + dv * dv < rad * rad;
            }
        }
        for _ in 0..1200 {
            let (ci, cj, r) = (rnd() * h as f64, rnd() * w as f64, 0.5 + 2.0 * rnd());
            let (i0, j0) = ((ci - 3.0).max(0.0) as usize, (cj - 3.0).max(0.0) as usize);
            for i in i0..(i0 + 7).min(h) {
                for j in j0..(j0 + 7).min(w) {
                    let (du, dv) = (j as f64 - cj, i as f64 - ci);
                    if du * du + dv * dv < r * r {
                        mask[i * w + j] = false;
                    }
                }
            }
        }
        for _ in 0..12 {
            // a crack: a one-pixel line across a sixth of the image
            let (mut fi, mut fj) = (rnd() * h as f64, rnd() * w as f64);
            let a = rnd() * std::f64::consts::PI;
            for _ in 0..w / 6 {
                let (i, j) = (fi as usize, fj as usize);
                if i < h && j < w {
                    mask[i * w + j] = false;
                }
                fi += a.sin();
                fj += a.cos();
            }
        }
        for _ in 0..300 {
            let (i, j) = ((rnd() * h as f64) as usize, (rnd() * w as f64) as usize);
            let (li, lj) = (1 + (rnd() * 2.0) as usize, 1 + (rnd() * 3.0) as usize);
            for a in i.saturating_sub(1)..(i + li + 1).min(h) {
                for b in j.saturating_sub(1)..(j + lj + 1).min(w) {
                    mask[a * w + b] = a >= i && a < i + li && b >= j && b < j + lj;
                }
            }
        }
        let mut hu = vec![0.0; w * h];
        let mut hv = vec![0.0; w * h];
        let mut wt = vec![0f32; w * h];
        for i in 0..h {
            for j in 0..w {
                let (u, v) = (j as f64 / w as f64, i as f64 / h as f64);
                let k = i * w + j;
                hu[k] = 0.8 * (6.0 * u).cos() * (4.0 * v).sin();
                hv[k] = 0.5 * (6.0 * u).sin() * (4.0 * v).cos() - 0.2;
                let log_w = -2.0 * (1.0 + (9.0 * u + 2.0).sin() * (7.0 * v).cos()) - rnd();
                wt[k] = if rnd() < 0.02 {
                    1e-4
                } else {
                    10f64.powf(log_w) as f32
                };
            }
        }
        (normals_from_gradients(&hu, &hv), mask, wt)
    }

    #[test]
    fn fragmented_weighted_domain_converges_in_few_w_cycles() {
        let (w, h) = (512, 512);
        let (n, m, wt) = fragmented(w, h);
        let g = gradients(&n, w, h, Some(&m), Some(&wt), Projection::Orthographic, 1.5);
        let e = edges(&g, w, h);
        let (_, sizes) = label_components(&e.wh, &e.wv, w, h);
        assert!(
            sizes.len() > 50,
            "fixture should be fragmented: {}",
            sizes.len()
        );
        let lap = GridLaplacian::from_edges(w, h, e.wh.clone(), e.wv.clone());
        let b = rhs(&e, &e.wh, &e.wv, w, h);
        let tol = 1e-6;
        let mut xv = vec![0.0; w * h];
        let v = solve_pcg_scaled(&lap, &b, &mut xv, tol, 500, COARSE_SCALE, 1);
        let mut xw = vec![0.0; w * h];
        let s = solve_pcg_scaled(&lap, &b, &mut xw, tol, 500, COARSE_SCALE, COARSE_VISITS);
        println!(
            "V-cycle {} iterations, W-cycle {}",
            v.iterations, s.iterations
        );
        assert!(v.converged && s.converged);
        // The true residual, recomputed here, meets the tolerance.
        let mut r = vec![0.0; w * h];
        lap.residual(&b, &xw, &mut r);
        let rel = dot(&r, &r).sqrt() / dot(&b, &b).sqrt();
        assert!(rel <= 1.5 * tol, "relative residual {rel}");
        // Measured 32 W / 45 V iterations; the bounds leave room for rounding,
        // not for losing the W-cycle's gain.
        assert!(s.iterations <= 36, "W-cycle iterations {}", s.iterations);
        assert!(
            (s.iterations as f64) < 0.8 * v.iterations as f64,
            "W {} vs V {}",
            s.iterations,
            v.iterations
        );
    }

    #[test]
    fn relaxation_and_multigrid_reach_the_pcg_minimum() {
        let (w, h) = (40, 36);
        let (n, m, _) = sphere(w, h, 16.0);
        let mut opts = IntegrateOptions {
            tol: 1e-9,
            ..Default::default()
        };
        let a = integrate(&n, w, h, Some(&m), None, Projection::Orthographic, &opts).unwrap();
        opts.method = Method::Relaxation;
        opts.max_iterations = 200_000;
        let b = integrate(&n, w, h, Some(&m), None, Projection::Orthographic, &opts).unwrap();
        opts.method = Method::Multigrid;
        opts.max_iterations = 2000;
        let c = integrate(&n, w, h, Some(&m), None, Projection::Orthographic, &opts).unwrap();
        assert!(b.converged && c.converged);
        for k in 0..w * h {
            if a.height[k].is_finite() {
                assert!((a.height[k] - b.height[k]).abs() < 1e-4);
                assert!((a.height[k] - c.height[k]).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn two_components_get_own_labels_and_zero_means() {
        let (w, h) = (30, 20);
        let mut hu = vec![0.0; w * h];
        let hv = vec![0.0; w * h];
        let mut mask = vec![false; w * h];
        for i in 0..h {
            for j in 0..w {
                if j < 10 {
                    mask[i * w + j] = true;
                    hu[i * w + j] = 0.5;
                } else if j >= 15 && i < 8 {
                    mask[i * w + j] = true;
                    hu[i * w + j] = -0.25;
                }
            }
        }
        let n = normals_from_gradients(&hu, &hv);
        let res = integrate(
            &n,
            w,
            h,
            Some(&mask),
            None,
            Projection::Orthographic,
            &IntegrateOptions::default(),
        )
        .unwrap();
        assert_eq!(res.n_components, 2);
        assert_eq!(res.component_sizes, vec![200, 120]);
        for label in 1..=2 {
            let vals: Vec<f64> = (0..w * h)
                .filter(|k| res.components[*k] == label)
                .map(|k| res.height[k] as f64)
                .collect();
            let mean = vals.iter().sum::<f64>() / vals.len() as f64;
            assert!(mean.abs() < 1e-4);
        }
        // Plane slopes recovered exactly: h(j+1) - h(j) = 0.5 in the first component.
        let d = res.height[5 * w + 4] - res.height[5 * w + 3];
        assert!((d - 0.5).abs() < 1e-4);
        let d = res.height[2 * w + 20] - res.height[2 * w + 19];
        assert!((d + 0.25).abs() < 1e-4);
    }

    #[test]
    fn empty_and_isolated_inputs_are_reported() {
        let (w, h) = (8, 8);
        let n = [0.0f32, 0.0, -1.0].repeat(w * h);
        let empty = vec![false; w * h];
        let err = integrate(
            &n,
            w,
            h,
            Some(&empty),
            None,
            Projection::Orthographic,
            &IntegrateOptions::default(),
        );
        assert!(matches!(err, Err(KernelError::Degenerate(_))));
        let nan = vec![f32::NAN; 3 * w * h];
        let err = integrate(
            &nan,
            w,
            h,
            None,
            None,
            Projection::Orthographic,
            &IntegrateOptions::default(),
        );
        assert!(matches!(err, Err(KernelError::Degenerate(_))));
        let mut m = vec![false; w * h];
        m[0] = true;
        m[1] = true;
        m[5 * w + 5] = true;
        let res = integrate(
            &n,
            w,
            h,
            Some(&m),
            None,
            Projection::Orthographic,
            &IntegrateOptions::default(),
        )
        .unwrap();
        assert_eq!(res.n_components, 1);
        assert!(res.height[5 * w + 5].is_nan());
        assert_eq!(res.flags[5 * w + 5] & FLAG_ISOLATED, FLAG_ISOLATED);
        assert_eq!(res.height[0], 0.0);
    }

    #[test]
    fn pinhole_plane_depth_is_recovered() {
        // Plane Z = 5 + 0.3 * X (metric), camera f = 100: depth along rays.
        let (w, h) = (64, 48);
        let (fx, fy, cx, cy) = (100.0, 100.0, 31.5, 23.5);
        let nrm = {
            let v = [0.3f64, 0.0, -1.0];
            let l = (v[0] * v[0] + 1.0f64).sqrt();
            [v[0] / l, v[1], v[2] / l]
        };
        let n: Vec<f32> = (0..w * h)
            .flat_map(|_| nrm.iter().map(|v| *v as f32))
            .collect();
        let mut truth = vec![0.0; w * h];
        for i in 0..h {
            for j in 0..w {
                let rx = (j as f64 - cx) / fx;
                // Z = 5 + 0.3 Z rx  =>  Z = 5 / (1 - 0.3 rx)
                truth[i * w + j] = 5.0 / (1.0 - 0.3 * rx);
                let _ = i as f64 - cy;
            }
        }
        let mean = truth.iter().sum::<f64>() / truth.len() as f64;
        let opts = IntegrateOptions {
            reference_depth: mean,
            tol: 1e-10,
            ..Default::default()
        };
        let res = integrate(
            &n,
            w,
            h,
            None,
            None,
            Projection::Pinhole { fx, fy, cx, cy },
            &opts,
        )
        .unwrap();
        let depth = res.depth.unwrap();
        for k in 0..w * h {
            assert!((depth[k] as f64 - truth[k]).abs() < 1e-4 * truth[k]);
        }
    }
}
