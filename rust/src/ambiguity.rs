//! Two-fold normal ambiguity resolved by integrability (thesis Sec 6.5, EQ51-53,
//! after Onn & Bruckstein).
//!
//! Every ambiguous pixel has two candidate normals `n1`, `n2` (mirror images
//! about the sun's path plane) that explain its intensities equally well. The
//! correct set is integrable: in gradient form `p = dz/dx`, `q = dz/dy` the curl
//! `dp/dy - dq/dx` vanishes. The method:
//!
//! 1. boundary: pixels where `angle(n1, n2) < tau` (the two sets agree there),
//!    thinned to one pixel (Zhang-Suen skeleton, the thesis's medial axis);
//! 2. regions: 4-connected components of the ambiguous pixels off the thin
//!    boundary; inside a region the right choice is the same everywhere;
//! 3. per region, the integrability integrals `sum_R (dp/dy - dq/dx)^2`
//!    (EQ52, EQ53) with the region in set 1 or set 2 and every other pixel at
//!    its known (unambiguous) or neutral (boundary) value; keep the smaller,
//!    margin `|E1 - E2| / (E1 + E2)`. A tiny margin is flagged: it is the
//!    failure case `z = F(x) + G(y)` (both sets integrable) or a flat region;
//! 4. refinement (beyond the thesis): a region merged with its neighbour
//!    through a gap in the boundary is split into tiles; a tile whose own
//!    integrability prefers the other set with a clear margin is flipped; then
//!    iterated conditional modes on boundary pixels, small and undecided
//!    regions and along choice seams pick per pixel the candidate that
//!    minimises the curl of its four cells given its neighbours.
//!
//! Gradients use the orthographic form of the OpenCV camera frame: a surface
//! `z_cam = Z(x, y)` has outward normal `(Z_x, Z_y, -1)`, so `p = -n_x/n_z`,
//! `q = -n_y/n_z` (clipped at `max_slope`). Under a pinhole camera with a
//! moderate field of view this is the usual approximation.

// Index loops over the pixel grid are clearer than iterator chains here; the
// negated comparisons are deliberate (`!(x > 0)` is also true for NaN); the
// thinning conditions are written as in Zhang & Suen (1984).
#![allow(
    clippy::needless_range_loop,
    clippy::neg_cmp_op_on_partial_ord,
    clippy::nonminimal_bool,
    clippy::collapsible_match
)]

use crate::error::{KernelError, KernelResult};
use rayon::prelude::*;

/// Row bands of the per-region integrability sums (fixed, so the sums' order is too).
const INTEGRAL_BANDS: usize = 32;

/// Per-pixel flag bits of [`resolve`] (uint8).
pub mod flags {
    /// Outside the mask or a candidate is not finite: normal NaN.
    pub const OUTSIDE: u8 = 1;
    /// Not ambiguous: the given normal is kept.
    pub const FIXED: u8 = 2;
    /// On the thinned boundary.
    pub const BOUNDARY: u8 = 4;
    /// In the wide boundary (`angle(n1, n2) < tau`).
    pub const WIDE_BOUNDARY: u8 = 8;
    /// The region's margin is below `margin_tol` (e.g. `z = F(x) + G(y)`, flat).
    pub const UNDECIDED: u8 = 16;
    /// The region has fewer than `min_region` pixels.
    pub const SMALL_REGION: u8 = 32;
    /// The refinement changed this pixel's choice from its region's.
    pub const REFINED: u8 = 64;
    /// The pixel's tile was flipped against its region's choice (gap mended).
    pub const TILE_FLIPPED: u8 = 128;
}

/// Parameters of [`resolve`].
#[derive(Debug, Clone)]
pub struct AmbiguityParams {
    /// Boundary threshold on `angle(n1, n2)` [rad].
    pub tau: f64,
    /// Regions smaller than this are flagged and left to the refinement.
    pub min_region: usize,
    /// Margin below which a region is undecided.
    pub margin_tol: f64,
    /// Slope clip for the gradients (|p|, |q| <= max_slope).
    pub max_slope: f64,
    /// Run the tile and per-pixel refinement.
    pub refine: bool,
    /// Tile size [pixels] of the gap-mending step.
    pub tile: usize,
    /// Iterated-conditional-modes sweeps.
    pub icm_sweeps: usize,
    /// The boundary threshold is raised to this quantile of `angle(n1, n2)` over
    /// the ambiguous pixels when that is larger than `tau`: a biased albedo prior
    /// keeps the candidates apart on the path plane, but the boundary is still
    /// the valley of smallest separation.
    pub band_fraction: f64,
    /// A region whose integrability margin is below `strong_margin` follows
    /// the summed data evidence when that is decisive (|sum| >= `evidence_min`).
    pub strong_margin: f64,
    pub evidence_min: f64,
    /// A region whose paired significance is below this is undecided.
    pub min_significance: f64,
}

impl Default for AmbiguityParams {
    fn default() -> Self {
        Self {
            tau: 10f64.to_radians(),
            min_region: 20,
            margin_tol: 0.1,
            max_slope: 80f64.to_radians().tan(),
            refine: true,
            tile: 16,
            icm_sweeps: 10,
            band_fraction: 0.1,
            strong_margin: 0.5,
            evidence_min: 9.0,
            min_significance: 3.0,
        }
    }
}

/// Integrability statistics of one region.
#[derive(Debug, Clone, PartialEq)]
pub struct RegionStat {
    /// Region label (1-based, as in `regions`).
    pub label: i32,
    pub pixels: usize,
    /// 2x2 cells touching the region.
    pub cells: usize,
    /// Integrability integral with the region in set 1 (EQ52) and set 2 (EQ53).
    pub e1: f64,
    pub e2: f64,
    /// 1 or 2.
    pub choice: i8,
    /// `|E1 - E2| / (E1 + E2)` in [0, 1] (0 when both vanish).
    pub margin: f64,
    /// `|E1 - E2| / sqrt(sum_cells (e1_c - e2_c)^2)`: paired significance.
    pub significance: f64,
    pub undecided: bool,
    pub small: bool,
    /// Sum of the data evidence over the region (positive favours set 1; NaN
    /// when none was given) and whether it decided the region.
    pub evidence: f64,
    pub by_evidence: bool,
}

/// Result of [`resolve`]; per-pixel arrays row-major, normals interleaved.
#[derive(Debug, Clone)]
pub struct AmbiguityOutput {
    pub normals: Vec<f32>,
    /// 1 or 2 = candidate chosen, 0 = not ambiguous (given normal), -1 = outside.
    pub choice: Vec<i8>,
    /// Region label (1..), 0 = boundary or not ambiguous, -1 = outside.
    pub regions: Vec<i32>,
    pub flags: Vec<u8>,
    pub stats: Vec<RegionStat>,
    /// Pixels whose choice the refinement changed (tiles and per pixel).
    pub refined_pixels: usize,
    pub flipped_tiles: usize,
    /// The boundary threshold used [rad] (>= `tau`, see `band_fraction`).
    pub tau_used: f64,
}

type V3 = [f64; 3];

fn load(v: &[f32], i: usize) -> V3 {
    [v[3 * i] as f64, v[3 * i + 1] as f64, v[3 * i + 2] as f64]
}

fn unit(a: V3) -> Option<V3> {
    let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    (n > 1e-12 && n.is_finite()).then(|| [a[0] / n, a[1] / n, a[2] / n])
}

/// Gradient (p, q) of an outward normal in the OpenCV frame, slopes clipped.
fn gradient(n: V3, max_slope: f64) -> (f64, f64) {
    // A normal at or beyond the silhouette (n_z >= 0) gets the steepest slope.
    let nz = n[2].min(-1e-6);
    let p = (-n[0] / nz).clamp(-max_slope, max_slope);
    let q = (-n[1] / nz).clamp(-max_slope, max_slope);
    (p, q)
}

/// Zhang-Suen thinning of a binary image (8-connected skeleton).
pub fn thin(img: &[bool], w: usize, h: usize) -> Vec<bool> {
    let mut a = img.to_vec();
    let at = |a: &[bool], x: isize, y: isize| -> bool {
        x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h && a[y as usize * w + x as usize]
    };
    loop {
        let mut changed = false;
        for step in 0..2 {
            let mut del = Vec::new();
            for y in 0..h as isize {
                for x in 0..w as isize {
                    if !a[y as usize * w + x as usize] {
                        continue;
                    }
                    // Neighbours P2..P9 clockwise from north.
                    let nb = [
                        at(&a, x, y - 1),
                        at(&a, x + 1, y - 1),
                        at(&a, x + 1, y),
                        at(&a, x + 1, y + 1),
                        at(&a, x, y + 1),
                        at(&a, x - 1, y + 1),
                        at(&a, x - 1, y),
                        at(&a, x - 1, y - 1),
                    ];
                    let b = nb.iter().filter(|&&v| v).count();
                    if !(2..=6).contains(&b) {
                        continue;
                    }
                    let transitions = (0..8).filter(|&i| !nb[i] && nb[(i + 1) % 8]).count();
                    if transitions != 1 {
                        continue;
                    }
                    let (p2, p4, p6, p8) = (nb[0], nb[2], nb[4], nb[6]);
                    let ok = if step == 0 {
                        !(p2 && p4 && p6) && !(p4 && p6 && p8)
                    } else {
                        !(p2 && p4 && p8) && !(p2 && p6 && p8)
                    };
                    if ok {
                        del.push(y as usize * w + x as usize);
                    }
                }
            }
            if !del.is_empty() {
                changed = true;
                for i in del {
                    a[i] = false;
                }
            }
        }
        if !changed {
            return a;
        }
    }
}

/// 4-connected components of `sel`; labels 1.. (0 = not selected). Returns (labels, count).
pub fn components(sel: &[bool], w: usize, h: usize) -> (Vec<i32>, usize) {
    let mut lab = vec![0i32; w * h];
    let mut next = 0i32;
    let mut stack = Vec::new();
    for start in 0..w * h {
        if !sel[start] || lab[start] != 0 {
            continue;
        }
        next += 1;
        lab[start] = next;
        stack.push(start);
        while let Some(i) = stack.pop() {
            let (x, y) = (i % w, i / w);
            let mut visit = |j: usize| {
                if sel[j] && lab[j] == 0 {
                    lab[j] = next;
                    stack.push(j);
                }
            };
            if x > 0 {
                visit(i - 1);
            }
            if x + 1 < w {
                visit(i + 1);
            }
            if y > 0 {
                visit(i - w);
            }
            if y + 1 < h {
                visit(i + w);
            }
        }
    }
    (lab, next as usize)
}

/// Curl of the 2x2 cell with top-left corner (x, y) from corner gradients
/// ordered (x,y), (x+1,y), (x,y+1), (x+1,y+1).
#[inline]
fn curl(g: &[(f64, f64); 4]) -> f64 {
    let dp_dy = 0.5 * ((g[2].0 + g[3].0) - (g[0].0 + g[1].0));
    let dq_dx = 0.5 * ((g[1].1 + g[3].1) - (g[0].1 + g[2].1));
    dp_dy - dq_dx
}

/// Resolve the two-fold ambiguity of `n1`/`n2` (both (H*W)*3, row-major) by
/// integrability; see the module docs. `ambiguous` marks the two-fold pixels
/// (default: every valid pixel); the others keep `fixed` (default `n1`).
#[allow(clippy::too_many_arguments)]
pub fn resolve(
    n1: &[f32],
    n2: &[f32],
    w: usize,
    h: usize,
    mask: Option<&[bool]>,
    ambiguous: Option<&[bool]>,
    fixed: Option<&[f32]>,
    evidence: Option<&[f32]>,
    params: &AmbiguityParams,
) -> KernelResult<AmbiguityOutput> {
    let np = w * h;
    for (name, v, len) in [("n1", n1, 3 * np), ("n2", n2, 3 * np)] {
        if v.len() != len {
            return Err(KernelError::InvalidInput(format!(
                "{name}: expected {len} values (H*W*3), got {}",
                v.len()
            )));
        }
    }
    if let Some(m) = mask {
        if m.len() != np {
            return Err(KernelError::InvalidInput(format!(
                "mask: expected {np} values, got {}",
                m.len()
            )));
        }
    }
    if let Some(m) = ambiguous {
        if m.len() != np {
            return Err(KernelError::InvalidInput(format!(
                "ambiguous: expected {np} values, got {}",
                m.len()
            )));
        }
    }
    if let Some(f) = fixed {
        if f.len() != 3 * np {
            return Err(KernelError::InvalidInput(format!(
                "normals: expected {} values, got {}",
                3 * np,
                f.len()
            )));
        }
    }
    if let Some(e) = evidence {
        if e.len() != np {
            return Err(KernelError::InvalidInput(format!(
                "evidence: expected {np} values, got {}",
                e.len()
            )));
        }
    }
    if !(params.tau > 0.0) || !(params.max_slope > 0.0) || params.tile == 0 {
        return Err(KernelError::InvalidInput(
            "tau_deg, max_slope_deg and tile must be > 0".into(),
        ));
    }

    // Candidates, validity and the fixed normals.
    let cand: Vec<Option<(V3, V3)>> = (0..np)
        .into_par_iter()
        .map(|i| {
            if !mask.is_none_or(|m| m[i]) {
                return None;
            }
            let a = unit(load(n1, i))?;
            let b = unit(load(n2, i))?;
            Some((a, b))
        })
        .collect();
    let is_amb: Vec<bool> = (0..np)
        .map(|i| cand[i].is_some() && ambiguous.is_none_or(|m| m[i]))
        .collect();
    let fixed_n: Vec<Option<V3>> = (0..np)
        .map(|i| {
            let c = cand[i]?;
            if is_amb[i] {
                return None;
            }
            match fixed {
                Some(f) => unit(load(f, i)).or(Some(c.0)),
                None => Some(c.0),
            }
        })
        .collect();
    let neutral = |i: usize| -> Option<V3> {
        let (a, b) = cand[i]?;
        unit([a[0] + b[0], a[1] + b[1], a[2] + b[2]]).or(Some(a))
    };

    let mut fl = vec![0u8; np];
    let sep: Vec<f64> = (0..np)
        .map(|i| match cand[i] {
            Some((a, b)) if is_amb[i] => (a[0] * b[0] + a[1] * b[1] + a[2] * b[2])
                .clamp(-1.0, 1.0)
                .acos(),
            _ => f64::NAN,
        })
        .collect();
    let tau = {
        let mut v: Vec<f64> = sep.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() || params.band_fraction <= 0.0 {
            params.tau
        } else {
            let k = ((v.len() - 1) as f64 * params.band_fraction.min(1.0)).round() as usize;
            let (_, q, _) = v.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
            params.tau.max(*q)
        }
    };
    let wide: Vec<bool> = (0..np).map(|i| sep[i] < tau).collect();
    let boundary = thin(&wide, w, h);
    // Regions are separated by the wide band (a thinned line can stop short of
    // the mask's edge and leak); they then grow into the band up to the thin
    // boundary (multi-source breadth-first, nearest region first), so that only
    // the medial axis stays undecided, as in the thesis.
    let region_sel: Vec<bool> = (0..np).map(|i| is_amb[i] && !wide[i]).collect();
    let (mut regions, n_regions) = components(&region_sel, w, h);
    {
        let mut queue: std::collections::VecDeque<usize> =
            (0..np).filter(|&i| regions[i] > 0).collect();
        while let Some(i) = queue.pop_front() {
            let (x, y) = (i % w, i / w);
            for (nx, ny) in [
                (x.wrapping_sub(1), y),
                (x + 1, y),
                (x, y.wrapping_sub(1)),
                (x, y + 1),
            ] {
                if nx < w && ny < h {
                    let j = ny * w + nx;
                    if wide[j] && !boundary[j] && regions[j] == 0 {
                        regions[j] = regions[i];
                        queue.push_back(j);
                    }
                }
            }
        }
    }
    for i in 0..np {
        if cand[i].is_none() {
            fl[i] |= flags::OUTSIDE;
            regions[i] = -1;
        } else if !is_amb[i] {
            fl[i] |= flags::FIXED;
        }
        if wide[i] {
            fl[i] |= flags::WIDE_BOUNDARY;
        }
        if boundary[i] {
            fl[i] |= flags::BOUNDARY;
        }
    }
    let ms = params.max_slope;
    // Gradients of both sets and the neutral value: fixed pixels keep their one
    // normal, two-fold pixels take the candidate `pick` chooses.
    let gradients = |pick: &dyn Fn(usize, (V3, V3)) -> V3| -> Vec<(f64, f64)> {
        (0..np)
            .map(|i| match (fixed_n[i], cand[i]) {
                (Some(n), _) => gradient(n, ms),
                (None, Some(pair)) => gradient(pick(i, pair), ms),
                _ => (f64::NAN, f64::NAN),
            })
            .collect()
    };
    let g1 = gradients(&|_, (a, _)| a);
    let g2 = gradients(&|_, (_, b)| b);
    let g0 = gradients(&|i, _| neutral(i).unwrap());

    // Cell weights, the same for both sets: the smaller n_z^2 of the two
    // candidates (cos^2 of the slope). Steep and grazing cells, where sampled
    // analytic gradients are least integrable and the clip bites, count little;
    // a cell where a candidate faces away does not count.
    let zweight: Vec<f64> = (0..np)
        .map(|i| match (fixed_n[i], cand[i]) {
            (Some(n), _) => {
                if n[2] < 0.0 {
                    n[2] * n[2]
                } else {
                    0.0
                }
            }
            (None, Some((a, b))) => {
                let z = a[2].max(b[2]);
                if z < 0.0 {
                    z * z
                } else {
                    0.0
                }
            }
            _ => 0.0,
        })
        .collect();
    let corners = |x: usize, y: usize| {
        [
            y * w + x,
            y * w + x + 1,
            (y + 1) * w + x,
            (y + 1) * w + x + 1,
        ]
    };
    let cell_weight =
        |c: &[usize; 4]| -> f64 { c.iter().map(|&i| zweight[i]).fold(f64::INFINITY, f64::min) };
    // Per-region integrability integrals (EQ52, EQ53), plus the sum of squared
    // per-cell differences for a paired significance of E1 - E2.
    type Acc = (Vec<f64>, Vec<f64>, Vec<usize>, Vec<f64>);
    let zero = || -> Acc {
        (
            vec![0.0; n_regions + 1],
            vec![0.0; n_regions + 1],
            vec![0usize; n_regions + 1],
            vec![0.0; n_regions + 1],
        )
    };
    let (e1, e2, cells, dd) = if h >= 2 && w >= 2 {
        // Fixed bands of cell rows, their sums added in band order: the same bits on every
        // run (a rayon fold/reduce groups the rows as work stealing happens to split them).
        let band_rows = (h - 1).div_ceil(INTEGRAL_BANDS);
        let bands: Vec<_> = (0..h - 1)
            .step_by(band_rows)
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(|y0| {
                let (mut e1, mut e2, mut cells, mut dd) = zero();
                for y in y0..(y0 + band_rows).min(h - 1) {
                    for x in 0..w - 1 {
                        let c = corners(x, y);
                        if c.iter().any(|&i| cand[i].is_none()) {
                            continue;
                        }
                        let mut seen = [0i32; 4];
                        let mut ns = 0;
                        for &i in &c {
                            let r = regions[i];
                            if r > 0 && !seen[..ns].contains(&r) {
                                seen[ns] = r;
                                ns += 1;
                            }
                        }
                        for &r in &seen[..ns] {
                            let pick = |set: &[(f64, f64)]| -> [(f64, f64); 4] {
                                let mut g = [(0.0, 0.0); 4];
                                for k in 0..4 {
                                    g[k] = if regions[c[k]] == r {
                                        set[c[k]]
                                    } else {
                                        g0[c[k]]
                                    };
                                }
                                g
                            };
                            let cw = cell_weight(&c);
                            let a = curl(&pick(&g1));
                            let b = curl(&pick(&g2));
                            let (ea, eb) = (cw * a * a, cw * b * b);
                            e1[r as usize] += ea;
                            e2[r as usize] += eb;
                            dd[r as usize] += (ea - eb) * (ea - eb);
                            cells[r as usize] += 1;
                        }
                    }
                }
                (e1, e2, cells, dd)
            })
            .collect();
        bands.into_iter().fold(
            zero(),
            |(mut a1, mut a2, mut a3, mut a4), (b1, b2, b3, b4)| {
                for r in 0..=n_regions {
                    a1[r] += b1[r];
                    a2[r] += b2[r];
                    a3[r] += b3[r];
                    a4[r] += b4[r];
                }
                (a1, a2, a3, a4)
            },
        )
    } else {
        zero()
    };
    let mut sizes = vec![0usize; n_regions + 1];
    let mut evid_sum = vec![0.0f64; n_regions + 1];
    for (i, &r) in regions.iter().enumerate() {
        if r > 0 {
            sizes[r as usize] += 1;
            if let Some(e) = evidence {
                if e[i].is_finite() {
                    evid_sum[r as usize] += e[i] as f64;
                }
            }
        }
    }
    let stats: Vec<RegionStat> = (1..=n_regions)
        .map(|r| {
            let (a, b) = (e1[r], e2[r]);
            let margin = if a + b > 0.0 {
                (a - b).abs() / (a + b)
            } else {
                0.0
            };
            // Paired significance of the difference over the cells: a margin made
            // by a few noisy cells is not a decision.
            let z = if dd[r] > 0.0 {
                (a - b).abs() / dd[r].sqrt()
            } else {
                0.0
            };
            let weak = margin < params.margin_tol || z < params.min_significance;
            let ev = evid_sum[r];
            let by_evidence =
                (weak || margin < params.strong_margin) && ev.abs() >= params.evidence_min;
            let choice = if by_evidence {
                if ev > 0.0 {
                    1
                } else {
                    2
                }
            } else if a <= b {
                1
            } else {
                2
            };
            RegionStat {
                label: r as i32,
                pixels: sizes[r],
                cells: cells[r],
                e1: a,
                e2: b,
                choice,
                margin,
                undecided: weak && !by_evidence,
                significance: z,
                small: sizes[r] < params.min_region,
                evidence: if evidence.is_some() { ev } else { f64::NAN },
                by_evidence,
            }
        })
        .collect();

    // Current choice per pixel: 1/2 in regions, 0 neutral (boundary), fixed = 0.
    let mut choice = vec![0i8; np];
    for i in 0..np {
        if cand[i].is_none() {
            choice[i] = -1;
        } else if regions[i] > 0 {
            let st = &stats[regions[i] as usize - 1];
            choice[i] = st.choice;
            if st.undecided {
                fl[i] |= flags::UNDECIDED;
            }
            if st.small {
                fl[i] |= flags::SMALL_REGION;
            }
        }
    }
    let grad_of = |choice: &[i8], i: usize| -> (f64, f64) {
        match choice[i] {
            1 => g1[i],
            2 => g2[i],
            _ => g0[i],
        }
    };
    let cell_energy =
        |choice: &[i8], x: usize, y: usize, over: Option<(usize, i8)>| -> Option<f64> {
            let c = corners(x, y);
            if c.iter().any(|&i| cand[i].is_none()) {
                return None;
            }
            let mut g = [(0.0, 0.0); 4];
            for k in 0..4 {
                g[k] = match over {
                    Some((i, s)) if i == c[k] => {
                        if s == 1 {
                            g1[i]
                        } else {
                            g2[i]
                        }
                    }
                    _ => grad_of(choice, c[k]),
                };
            }
            let v = curl(&g);
            Some(cell_weight(&c) * v * v)
        };

    let mut refined = 0usize;
    let mut flipped_tiles = 0usize;
    if params.refine && w >= 2 && h >= 2 {
        // (a) Tiles: a region merged through a gap has parts preferring the other set.
        let t = params.tile;
        let tw = w.div_ceil(t);
        let mut tiles: std::collections::HashMap<(i32, usize), Vec<usize>> = Default::default();
        for i in 0..np {
            let r = regions[i];
            if r > 0 && !stats[r as usize - 1].small {
                tiles
                    .entry((r, (i / w / t) * tw + (i % w) / t))
                    .or_default()
                    .push(i);
            }
        }
        let mut keys: Vec<(i32, usize)> = tiles.keys().copied().collect();
        keys.sort();
        for key in keys {
            let pix = &tiles[&key];
            if pix.len() * 4 < t * t {
                continue;
            }
            let region_choice = stats[key.0 as usize - 1].choice;
            let other = 3 - region_choice;
            let in_tile: std::collections::HashSet<usize> = pix.iter().copied().collect();
            // Cells touching the tile, with the tile at the region's choice or flipped.
            let mut cells_set = std::collections::HashSet::new();
            for &i in pix {
                let (x, y) = (i % w, i / w);
                for (dx, dy) in [(0usize, 0usize), (1, 0), (0, 1), (1, 1)] {
                    if x >= dx && y >= dy && x - dx + 1 < w && y - dy + 1 < h {
                        cells_set.insert((x - dx, y - dy));
                    }
                }
            }
            let (mut keep, mut flip) = (0.0, 0.0);
            for &(x, y) in &cells_set {
                let c = corners(x, y);
                if c.iter().any(|&i| cand[i].is_none()) {
                    continue;
                }
                let mut gk = [(0.0, 0.0); 4];
                let mut gf = [(0.0, 0.0); 4];
                for k in 0..4 {
                    let i = c[k];
                    gk[k] = grad_of(&choice, i);
                    gf[k] = if in_tile.contains(&i) {
                        if other == 1 {
                            g1[i]
                        } else {
                            g2[i]
                        }
                    } else {
                        gk[k]
                    };
                }
                let (a, b) = (curl(&gk), curl(&gf));
                let cw = cell_weight(&c);
                keep += cw * a * a;
                flip += cw * b * b;
            }
            let margin = if keep + flip > 0.0 {
                (keep - flip) / (keep + flip)
            } else {
                0.0
            };
            if margin > 2.0 * params.margin_tol {
                flipped_tiles += 1;
                for &i in pix {
                    choice[i] = other;
                    fl[i] |= flags::TILE_FLIPPED;
                    refined += 1;
                }
            }
        }
        // (b) Iterated conditional modes on uncertain pixels and along seams.
        let seam = |choice: &[i8], i: usize| -> bool {
            let (x, y) = (i % w, i / w);
            let c = choice[i];
            let mut diff = false;
            for (nx, ny) in [
                (x.wrapping_sub(1), y),
                (x + 1, y),
                (x, y.wrapping_sub(1)),
                (x, y + 1),
            ] {
                if nx < w && ny < h {
                    let cj = choice[ny * w + nx];
                    if cj > 0 && c > 0 && cj != c {
                        diff = true;
                    }
                }
            }
            diff
        };
        let region_choice: Vec<i8> = choice.clone();
        for _sweep in 0..params.icm_sweeps {
            let mut changed = 0usize;
            for i in 0..np {
                if !is_amb[i] {
                    continue;
                }
                let candidate = boundary[i]
                    || fl[i] & (flags::UNDECIDED | flags::SMALL_REGION) != 0
                    || choice[i] == 0
                    || seam(&choice, i);
                if !candidate {
                    continue;
                }
                let (x, y) = (i % w, i / w);
                let mut en = [0.0f64; 2];
                for (k, s) in [1i8, 2].iter().enumerate() {
                    for (dx, dy) in [(0usize, 0usize), (1, 0), (0, 1), (1, 1)] {
                        if x >= dx && y >= dy && x - dx + 1 < w && y - dy + 1 < h {
                            if let Some(e) = cell_energy(&choice, x - dx, y - dy, Some((i, *s))) {
                                en[k] += e;
                            }
                        }
                    }
                }
                let best = if en[0] <= en[1] { 1 } else { 2 };
                if choice[i] != best {
                    choice[i] = best;
                    changed += 1;
                }
            }
            if changed == 0 {
                break;
            }
        }
        for i in 0..np {
            if is_amb[i] && regions[i] > 0 && choice[i] != region_choice[i] {
                fl[i] |= flags::REFINED;
                refined += 1;
            }
        }
    }

    // Outputs. Boundary pixels left neutral (no refinement) take the mean.
    let mut normals = vec![f32::NAN; 3 * np];
    for i in 0..np {
        let n = match (fixed_n[i], cand[i], choice[i]) {
            (Some(n), _, _) => Some(n),
            (None, Some((a, _)), 1) => Some(a),
            (None, Some((_, b)), 2) => Some(b),
            (None, Some(_), _) => neutral(i),
            _ => None,
        };
        if let Some(n) = n {
            for k in 0..3 {
                normals[3 * i + k] = n[k] as f32;
            }
        }
        if fixed_n[i].is_some() {
            choice[i] = 0;
        }
    }
    Ok(AmbiguityOutput {
        normals,
        choice,
        regions: regions
            .iter()
            .map(|&r| if r < 0 { -1 } else { r })
            .collect(),
        flags: fl,
        stats,
        refined_pixels: refined,
        flipped_tiles,
        tau_used: tau,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sphere-cap normals (facing the camera) and their mirror images about the
    /// plane with normal `pole`.
    fn sphere_pair(size: usize, pole: V3) -> (Vec<f32>, Vec<f32>, Vec<bool>, Vec<V3>) {
        let (mut a, mut b, mut m, mut t) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for y in 0..size {
            for x in 0..size {
                let u = (x as f64 + 0.5) / size as f64 * 2.0 - 1.0;
                let v = (y as f64 + 0.5) / size as f64 * 2.0 - 1.0;
                let r2 = u * u + v * v;
                if r2 < 0.8 {
                    let n = [u, v, -(1.0 - r2).sqrt()];
                    let d = n[0] * pole[0] + n[1] * pole[1] + n[2] * pole[2];
                    let mir = [
                        n[0] - 2.0 * d * pole[0],
                        n[1] - 2.0 * d * pole[1],
                        n[2] - 2.0 * d * pole[2],
                    ];
                    // n1 on the pole's side.
                    let (p1, p2) = if d >= 0.0 { (n, mir) } else { (mir, n) };
                    a.extend(p1.iter().map(|&v| v as f32));
                    b.extend(p2.iter().map(|&v| v as f32));
                    m.push(true);
                    t.push(n);
                } else {
                    a.extend([f32::NAN; 3]);
                    b.extend([f32::NAN; 3]);
                    m.push(false);
                    t.push([f64::NAN; 3]);
                }
            }
        }
        (a, b, m, t)
    }

    #[test]
    fn thinning_keeps_a_one_pixel_line() {
        let (w, h) = (20, 9);
        let mut img = vec![false; w * h];
        for y in 3..6 {
            for x in 2..18 {
                img[y * w + x] = true;
            }
        }
        let t = thin(&img, w, h);
        for x in 4..16 {
            let col: usize = (0..h).filter(|&y| t[y * w + x]).count();
            assert_eq!(col, 1, "column {x}");
        }
    }

    #[test]
    fn sphere_resolved_on_both_sides() {
        // Pole tilted in the image: the boundary (n . pole = 0) crosses the sphere.
        let pole = unit([0.3, 0.9, 0.3]).unwrap();
        let size = 48;
        let (a, b, m, truth) = sphere_pair(size, pole);
        let out = resolve(
            &a,
            &b,
            size,
            size,
            Some(&m),
            None,
            None,
            None,
            &AmbiguityParams::default(),
        )
        .unwrap();
        let (mut right, mut total) = (0, 0);
        for i in 0..size * size {
            if !m[i] {
                assert!(out.normals[3 * i].is_nan());
                continue;
            }
            total += 1;
            // Right: within 1 degree of the truth, or where the two candidates are
            // within 5 degrees of each other (the boundary, where either will do).
            let n = load(&out.normals, i);
            let dot = |u: V3, v: V3| u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
            let close = dot(load(&a, i), load(&b, i)) > 5f64.to_radians().cos();
            if dot(n, truth[i]) > 1f64.to_radians().cos() || close {
                right += 1;
            }
        }
        assert!(right as f64 >= 0.99 * total as f64, "{right}/{total}");
        let big: Vec<&RegionStat> = out.stats.iter().filter(|s| s.pixels > 100).collect();
        assert!(big.len() >= 2, "{:?}", out.stats);
        // The wrong set of a sphere has curl ~ xy in the pole-aligned frame: weak
        // in regions near its axes, but still clearly non-zero.
        assert!(big.iter().all(|s| s.margin > 0.2), "{big:?}");
        // Both candidates chosen somewhere: the two halves need different sets.
        assert!(big.iter().any(|s| s.choice == 1) && big.iter().any(|s| s.choice == 2));
    }

    #[test]
    fn separable_surface_is_undecided() {
        // z = F(x) + G(y) with the mirror about the x-z plane (p, q) -> (p, -q):
        // both sets integrable, the margin must be tiny and flagged.
        let size = 40;
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for y in 0..size {
            for x in 0..size {
                let (u, v) = (x as f64 / size as f64, y as f64 / size as f64);
                let (p, q) = (0.8 * (3.0 * u).cos(), 0.6 * (2.0 * v).sin() + 0.3);
                // n ~ (p, q, -1) and its mirror (p, -q, -1).
                let n = unit([p, q, -1.0]).unwrap();
                let mirror = unit([p, -q, -1.0]).unwrap();
                a.extend(n.iter().map(|&v| v as f32));
                b.extend(mirror.iter().map(|&v| v as f32));
            }
        }
        let params = AmbiguityParams {
            refine: false,
            ..Default::default()
        };
        let out = resolve(&a, &b, size, size, None, None, None, None, &params).unwrap();
        let big: Vec<&RegionStat> = out.stats.iter().filter(|s| s.pixels > 50).collect();
        assert!(!big.is_empty());
        assert!(big.iter().all(|s| s.undecided), "{big:?}");
    }
}
