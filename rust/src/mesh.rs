//! Triangle meshes from height maps: a full-resolution grid mesh and an
//! adaptive constrained-Delaunay mesh (spade) refined until the vertical error
//! is below a bound.
//!
//! Both work on pixel centres `(x, y) = (column, row)` and return, per vertex,
//! the pixel it sits on; the caller turns pixels and heights into world
//! coordinates (camera model) and looks up per-vertex normals and colours.
//!
//! The meshed *region* is the union of the grid triangles: every 2x2 block of
//! pixels with four valid pixels gives two triangles (split along the diagonal
//! whose end heights differ least, the better linear fit), a block with three
//! gives one. The adaptive mesh meshes exactly this region: its boundary edges
//! (including holes) are inserted as constraint edges, faces outside are
//! dropped, and the worst-fitting pixel of every face whose vertical error
//! exceeds the bound is inserted (Garland-Heckbert style greedy insertion,
//! batched per round) until no face exceeds it. The bound therefore holds at
//! every valid pixel centre the grid mesh covers.
//!
//! Faces are oriented clockwise in image coordinates (rows down), i.e.
//! counter-clockwise as seen from the camera: with the OpenCV camera frame the
//! right-hand face normal then points toward the camera, like the normals.

use crate::error::{KernelError, KernelResult};
use rayon::prelude::*;
use spade::{ConstrainedDelaunayTriangulation, Point2, Triangulation};
use std::collections::{HashMap, HashSet};

/// A triangle mesh on pixel centres.
#[derive(Debug, Clone)]
pub struct PixelMesh {
    /// Pixel of each vertex, as the flat index `row * width + column`.
    pub vertex_pixels: Vec<u32>,
    /// Triangles (indices into `vertex_pixels`), clockwise in image coordinates.
    pub faces: Vec<[u32; 3]>,
    /// Largest |height - mesh| over the valid pixel centres the region covers.
    pub max_error: f64,
    /// Valid pixel centres inside the meshed region.
    pub covered_pixels: usize,
}

/// Local corner offsets (dx, dy) of a 2x2 block: a, b (right), c (below), d.
const CORNER: [(usize, usize); 4] = [(0, 0), (1, 0), (0, 1), (1, 1)];

/// Grid triangles of every 2x2 block, as corner triples (a=0, b=1, c=2, d=3).
struct Region {
    width: usize,
    height: usize,
    /// Per block (top-left pixel index), up to two triangles.
    blocks: Vec<[Option<[u8; 3]>; 2]>,
}

impl Region {
    fn new(h: &[f32], width: usize, height: usize, valid: &[bool]) -> Self {
        let bw = width.saturating_sub(1);
        let bh = height.saturating_sub(1);
        let mut blocks = vec![[None, None]; bw * bh];
        blocks
            .par_chunks_mut(bw.max(1))
            .enumerate()
            .for_each(|(i, row)| {
                if i >= bh {
                    return;
                }
                for (j, blk) in row.iter_mut().enumerate() {
                    let k = i * width + j;
                    let idx = [k, k + 1, k + width, k + width + 1];
                    let ok = idx.map(|p| valid[p]);
                    *blk = match ok {
                        [true, true, true, true] => {
                            let dad = (h[idx[0]] - h[idx[3]]).abs();
                            let dbc = (h[idx[1]] - h[idx[2]]).abs();
                            if dad <= dbc {
                                [Some([0, 3, 1]), Some([0, 2, 3])]
                            } else {
                                [Some([0, 2, 1]), Some([1, 2, 3])]
                            }
                        }
                        [false, true, true, true] => [Some([1, 2, 3]), None],
                        [true, false, true, true] => [Some([0, 2, 3]), None],
                        [true, true, false, true] => [Some([0, 3, 1]), None],
                        [true, true, true, false] => [Some([0, 2, 1]), None],
                        _ => [None, None],
                    };
                }
            });
        Self {
            width,
            height,
            blocks,
        }
    }

    fn corner_pixel(&self, block: usize, corner: u8) -> usize {
        let bw = self.width - 1;
        let (i, j) = (block / bw, block % bw);
        let (dx, dy) = CORNER[corner as usize];
        (i + dy) * self.width + j + dx
    }

    fn triangles(&self) -> impl Iterator<Item = [usize; 3]> + '_ {
        self.blocks.iter().enumerate().flat_map(move |(b, tris)| {
            tris.iter()
                .flatten()
                .map(move |t| t.map(|c| self.corner_pixel(b, c)))
        })
    }

    /// Whether the point (x, y) lies in a grid triangle (boundary included).
    fn contains(&self, x: f64, y: f64) -> bool {
        if self.width < 2 || self.height < 2 {
            return false;
        }
        if x < 0.0 || y < 0.0 || x > (self.width - 1) as f64 || y > (self.height - 1) as f64 {
            return false;
        }
        let j = (x.floor() as usize).min(self.width - 2);
        let i = (y.floor() as usize).min(self.height - 2);
        let b = i * (self.width - 1) + j;
        let (lx, ly) = (x - j as f64, y - i as f64);
        self.blocks[b].iter().flatten().any(|t| {
            let p = t.map(|c| {
                let (dx, dy) = CORNER[c as usize];
                (dx as f64, dy as f64)
            });
            in_triangle(p, lx, ly, 1e-9)
        })
    }
}

fn orient(a: (f64, f64), b: (f64, f64), c: (f64, f64)) -> f64 {
    (b.0 - a.0) * (c.1 - a.1) - (b.1 - a.1) * (c.0 - a.0)
}

fn in_triangle(p: [(f64, f64); 3], x: f64, y: f64, eps: f64) -> bool {
    let area = orient(p[0], p[1], p[2]);
    if area == 0.0 {
        return false;
    }
    let s = area.signum();
    let q = (x, y);
    let tol = -eps * area.abs();
    s * orient(p[0], p[1], q) >= tol
        && s * orient(p[1], p[2], q) >= tol
        && s * orient(p[2], p[0], q) >= tol
}

fn check_inputs(
    h: &[f32],
    width: usize,
    height: usize,
    mask: Option<&[bool]>,
) -> KernelResult<Vec<bool>> {
    if width == 0 || height == 0 || h.len() != width * height {
        return Err(KernelError::InvalidInput(format!(
            "height: expected {} values for a {height}x{width} map, got {}",
            width * height,
            h.len()
        )));
    }
    if let Some(m) = mask {
        if m.len() != h.len() {
            return Err(KernelError::InvalidInput(format!(
                "mask: expected shape ({height}, {width}) like the height map, got {} values",
                m.len()
            )));
        }
    }
    Ok(h.iter()
        .enumerate()
        .map(|(k, v)| v.is_finite() && mask.is_none_or(|m| m[k]))
        .collect())
}

fn no_triangle_error() -> KernelError {
    KernelError::Degenerate(
        "height: no three mutually neighbouring valid pixels (mask and finite height); nothing to mesh"
            .into(),
    )
}

/// Number of distinct pixels that are vertices of grid triangles.
fn region_pixels(region: &Region) -> usize {
    let mut used = vec![false; region.width * region.height];
    for t in region.triangles() {
        for p in t {
            used[p] = true;
        }
    }
    used.iter().filter(|u| **u).count()
}

/// Compact the used pixels into vertex indices (in order of first use).
fn compact(faces_px: &[[usize; 3]], n_pixels: usize) -> (Vec<u32>, Vec<[u32; 3]>) {
    let mut index = vec![u32::MAX; n_pixels];
    let mut pixels = Vec::new();
    let faces = faces_px
        .iter()
        .map(|t| {
            t.map(|p| {
                if index[p] == u32::MAX {
                    index[p] = pixels.len() as u32;
                    pixels.push(p as u32);
                }
                index[p]
            })
        })
        .collect();
    (pixels, faces)
}

/// Full-resolution grid mesh: one vertex per valid pixel that belongs to a
/// triangle, two triangles per fully valid 2x2 block, one per block with three.
pub fn grid_mesh(
    h: &[f32],
    width: usize,
    height: usize,
    mask: Option<&[bool]>,
) -> KernelResult<PixelMesh> {
    let valid = check_inputs(h, width, height, mask)?;
    let region = Region::new(h, width, height, &valid);
    let tris: Vec<[usize; 3]> = region.triangles().collect();
    if tris.is_empty() {
        return Err(no_triangle_error());
    }
    let (vertex_pixels, faces) = compact(&tris, width * height);
    let covered = region_pixels(&region);
    Ok(PixelMesh {
        vertex_pixels,
        faces,
        max_error: 0.0,
        covered_pixels: covered,
    })
}

/// Directed boundary edges of the region: edges of grid triangles that no
/// other grid triangle shares (found per block, without hashing all edges).
fn boundary_edges(region: &Region) -> Vec<(usize, usize)> {
    let bw = region.width - 1;
    let bh = region.height - 1;
    let has_edge = |block: usize, a: usize, b: usize| -> bool {
        region.blocks[block].iter().flatten().any(|t| {
            let px = t.map(|c| region.corner_pixel(block, c));
            px.contains(&a) && px.contains(&b)
        })
    };
    (0..region.blocks.len())
        .into_par_iter()
        .flat_map_iter(|b| {
            let (bi, bj) = (b / bw, b % bw);
            let tris = region.blocks[b];
            let full = tris[1].is_some();
            let mut out = Vec::new();
            for t in tris.iter().flatten() {
                for e in 0..3 {
                    let (ca, cb) = (t[e], t[(e + 1) % 3]);
                    let (a, bpx) = (region.corner_pixel(b, ca), region.corner_pixel(b, cb));
                    let (da, db) = (CORNER[ca as usize], CORNER[cb as usize]);
                    let interior = if da.0 != db.0 && da.1 != db.1 {
                        full // the diagonal is shared by the block's two triangles
                    } else if da.1 == db.1 {
                        // horizontal side: top (row 0) or bottom (row 1) of the block
                        if da.1 == 0 {
                            bi > 0 && has_edge(b - bw, a, bpx)
                        } else {
                            bi + 1 < bh && has_edge(b + bw, a, bpx)
                        }
                    } else if da.0 == 0 {
                        bj > 0 && has_edge(b - 1, a, bpx)
                    } else {
                        bj + 1 < bw && has_edge(b + 1, a, bpx)
                    };
                    if !interior {
                        out.push((a, bpx));
                    }
                }
            }
            out.into_iter()
        })
        .collect()
}

/// Boundary of the region as constraint segments between lattice points;
/// straight runs through vertices of boundary degree two are merged.
fn boundary_segments(region: &Region) -> (Vec<usize>, Vec<[usize; 2]>) {
    let boundary = boundary_edges(region);
    let mut out: HashMap<usize, Vec<usize>> = HashMap::new();
    let mut inn: HashMap<usize, Vec<usize>> = HashMap::new();
    for (a, b) in &boundary {
        out.entry(*a).or_default().push(*b);
        inn.entry(*b).or_default().push(*a);
    }
    let w = region.width as i64;
    let dir = |a: usize, b: usize| {
        let (ax, ay) = (a as i64 % w, a as i64 / w);
        let (bx, by) = (b as i64 % w, b as i64 / w);
        (bx - ax, by - ay)
    };
    let removable = |v: usize| -> bool {
        match (out.get(&v), inn.get(&v)) {
            (Some(o), Some(i)) if o.len() == 1 && i.len() == 1 => dir(i[0], v) == dir(v, o[0]),
            _ => false,
        }
    };
    let mut keep: Vec<usize> = out.keys().copied().filter(|v| !removable(*v)).collect();
    keep.sort_unstable();
    let index: HashMap<usize, usize> = keep.iter().enumerate().map(|(i, v)| (*v, i)).collect();
    let mut segments = Vec::new();
    for &start in &keep {
        for &next in &out[&start] {
            let mut cur = next;
            // A closed loop cannot be straight throughout, so this ends at a kept vertex.
            while removable(cur) {
                cur = out[&cur][0];
            }
            segments.push([index[&start], index[&cur]]);
        }
    }
    (keep, segments)
}

/// Status of a face seen in a refinement round.
#[derive(Clone, Copy)]
enum FaceCheck {
    Outside,
    Good { error: f64 },
    Refine { pixel: usize },
}

fn check_face(
    p: [(f64, f64); 3],
    h: &[f32],
    valid: &[bool],
    region: &Region,
    max_error: f64,
) -> FaceCheck {
    let cx = (p[0].0 + p[1].0 + p[2].0) / 3.0;
    let cy = (p[0].1 + p[1].1 + p[2].1) / 3.0;
    if !region.contains(cx, cy) {
        return FaceCheck::Outside;
    }
    let w = region.width;
    let hv = p.map(|(x, y)| h[y as usize * w + x as usize] as f64);
    // Plane z = a x + b y + c through the three vertices.
    let det = orient(p[0], p[1], p[2]);
    let (x0, y0) = p[0];
    let (dx1, dy1, dz1) = (p[1].0 - x0, p[1].1 - y0, hv[1] - hv[0]);
    let (dx2, dy2, dz2) = (p[2].0 - x0, p[2].1 - y0, hv[2] - hv[0]);
    let a = (dz1 * dy2 - dz2 * dy1) / det;
    let b = (dx1 * dz2 - dx2 * dz1) / det;
    let ymin = p.iter().map(|q| q.1).fold(f64::INFINITY, f64::min) as usize;
    let ymax = p.iter().map(|q| q.1).fold(f64::NEG_INFINITY, f64::max) as usize;
    let mut worst = 0.0;
    let mut worst_px = usize::MAX;
    // Scanline: on each pixel row, the x-interval the triangle covers (inclusive).
    for y in ymin..=ymax {
        let yf = y as f64;
        let (mut xl, mut xr) = (f64::INFINITY, f64::NEG_INFINITY);
        for e in 0..3 {
            let (a, b) = (p[e], p[(e + 1) % 3]);
            if (yf < a.1.min(b.1)) || (yf > a.1.max(b.1)) {
                continue;
            }
            if a.1 == b.1 {
                xl = xl.min(a.0.min(b.0));
                xr = xr.max(a.0.max(b.0));
            } else {
                let x = a.0 + (yf - a.1) * (b.0 - a.0) / (b.1 - a.1);
                xl = xl.min(x);
                xr = xr.max(x);
            }
        }
        if xl > xr {
            continue;
        }
        let xs = (xl - 1e-9).ceil().max(0.0) as usize;
        let xe = ((xr + 1e-9).floor() as usize).min(w - 1);
        for x in xs..=xe {
            let k = y * w + x;
            if !valid[k] {
                continue;
            }
            let e = (h[k] as f64 - (hv[0] + a * (x as f64 - x0) + b * (yf - y0))).abs();
            if e > worst {
                worst = e;
                worst_px = k;
            }
        }
    }
    if worst > max_error && worst_px != usize::MAX {
        FaceCheck::Refine { pixel: worst_px }
    } else {
        FaceCheck::Good { error: worst }
    }
}

/// Adaptive mesh: constrained Delaunay triangulation of the grid region,
/// refined until every covered valid pixel is within `max_error` of the mesh
/// (in height units). See the module documentation.
pub fn adaptive_mesh(
    h: &[f32],
    width: usize,
    height: usize,
    mask: Option<&[bool]>,
    max_error: f64,
) -> KernelResult<PixelMesh> {
    if !(max_error.is_finite() && max_error >= 0.0) {
        return Err(KernelError::InvalidInput(format!(
            "max_error: must be finite and >= 0, got {max_error}"
        )));
    }
    let valid = check_inputs(h, width, height, mask)?;
    let region = Region::new(h, width, height, &valid);
    if region.triangles().next().is_none() {
        return Err(no_triangle_error());
    }
    let (keep, segments) = boundary_segments(&region);
    let points: Vec<Point2<f64>> = keep
        .iter()
        .map(|k| Point2::new((k % width) as f64, (k / width) as f64))
        .collect();
    let mut conflicts = 0usize;
    let mut cdt: ConstrainedDelaunayTriangulation<Point2<f64>> =
        ConstrainedDelaunayTriangulation::try_bulk_load_cdt(points, segments, |_| conflicts += 1)
            .map_err(|e| KernelError::Degenerate(format!("mesh: triangulation failed ({e:?})")))?;
    if conflicts > 0 {
        return Err(KernelError::Degenerate(format!(
            "mesh: {conflicts} boundary segments of the mask intersect; cannot build a constrained mesh"
        )));
    }
    let key = |p: [(f64, f64); 3]| {
        let mut k = p.map(|(x, y)| y as u32 * width as u32 + x as u32);
        k.sort_unstable();
        k
    };
    // Faces already found outside or within the bound keep their status while
    // their three vertices stay a face (insertions elsewhere do not change them).
    let mut settled: HashMap<[u32; 3], FaceCheck> = HashMap::new();
    loop {
        let faces: Vec<[(f64, f64); 3]> = cdt
            .inner_faces()
            .map(|f| f.vertices().map(|v| (v.position().x, v.position().y)))
            .collect();
        let todo: Vec<[(f64, f64); 3]> = faces
            .iter()
            .filter(|p| !settled.contains_key(&key(**p)))
            .copied()
            .collect();
        let checks: Vec<FaceCheck> = todo
            .par_iter()
            .map(|p| check_face(*p, h, &valid, &region, max_error))
            .collect();
        let mut inserts: HashSet<usize> = HashSet::new();
        for (p, c) in todo.iter().zip(&checks) {
            match c {
                FaceCheck::Refine { pixel } => {
                    inserts.insert(*pixel);
                }
                other => {
                    settled.insert(key(*p), *other);
                }
            }
        }
        if inserts.is_empty() {
            // Every face is settled: collect the inside ones.
            let mut faces_px = Vec::new();
            let mut max_err: f64 = 0.0;
            for p in &faces {
                if let Some(FaceCheck::Good { error }) = settled.get(&key(*p)) {
                    max_err = max_err.max(*error);
                    let mut t = p.map(|(x, y)| y as usize * width + x as usize);
                    if orient(p[0], p[1], p[2]) > 0.0 {
                        t.swap(1, 2);
                    }
                    faces_px.push(t);
                }
            }
            let (vertex_pixels, faces) = compact(&faces_px, width * height);
            // The region's lattice points are exactly the grid triangles' vertices.
            let covered = region_pixels(&region);
            return Ok(PixelMesh {
                vertex_pixels,
                faces,
                max_error: max_err,
                covered_pixels: covered,
            });
        }
        let mut inserts: Vec<usize> = inserts.into_iter().collect();
        inserts.sort_unstable();
        for k in inserts {
            cdt.insert(Point2::new((k % width) as f64, (k / width) as f64))
                .map_err(|e| KernelError::Degenerate(format!("mesh: insertion failed ({e:?})")))?;
        }
    }
}

/// Area-weighted vertex normals (right-hand rule on each face), unit length;
/// zero for vertices without a non-degenerate face.
pub fn vertex_normals(vertices: &[[f64; 3]], faces: &[[u32; 3]]) -> KernelResult<Vec<[f32; 3]>> {
    let nv = vertices.len();
    if let Some(bad) = faces.iter().flatten().find(|i| **i as usize >= nv) {
        return Err(KernelError::InvalidInput(format!(
            "faces: vertex index {bad} out of range for {nv} vertices"
        )));
    }
    let mut acc = vec![[0f64; 3]; nv];
    for f in faces {
        let [a, b, c] = f.map(|i| vertices[i as usize]);
        let e1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let e2 = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let n = [
            e1[1] * e2[2] - e1[2] * e2[1],
            e1[2] * e2[0] - e1[0] * e2[2],
            e1[0] * e2[1] - e1[1] * e2[0],
        ];
        for i in f {
            let v = &mut acc[*i as usize];
            v[0] += n[0];
            v[1] += n[1];
            v[2] += n[2];
        }
    }
    Ok(acc
        .par_iter()
        .map(|v| {
            let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            if l > 0.0 {
                [(v[0] / l) as f32, (v[1] / l) as f32, (v[2] / l) as f32]
            } else {
                [0.0; 3]
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bump(width: usize, height: usize) -> Vec<f32> {
        let mut h = vec![0f32; width * height];
        for i in 0..height {
            for j in 0..width {
                let (x, y) = (j as f64 - 30.0, i as f64 - 20.0);
                h[i * width + j] = (12.0 * (-(x * x + y * y) / 150.0).exp()) as f32;
            }
        }
        h
    }

    /// Max |h - mesh| over every valid pixel, by rasterising the output faces.
    fn brute_error(m: &PixelMesh, h: &[f32], width: usize, valid: &[bool]) -> (f64, usize) {
        let mut worst: f64 = 0.0;
        let mut seen = HashSet::new();
        for f in &m.faces {
            let p = f.map(|v| {
                let k = m.vertex_pixels[v as usize] as usize;
                ((k % width) as f64, (k / width) as f64)
            });
            assert!(
                orient(p[0], p[1], p[2]) < 0.0,
                "face not clockwise in image coords"
            );
            let hv = f.map(|v| h[m.vertex_pixels[v as usize] as usize] as f64);
            let det = orient(p[0], p[1], p[2]);
            for y in 0..60usize {
                for x in 0..width {
                    let q = (x as f64, y as f64);
                    if !in_triangle(p, q.0, q.1, 1e-12) {
                        continue;
                    }
                    assert!(
                        valid[y * width + x],
                        "a face covers the invalid pixel ({x}, {y})"
                    );
                    let l0 = orient(p[1], p[2], q) / det;
                    let l1 = orient(p[2], p[0], q) / det;
                    let l2 = 1.0 - l0 - l1;
                    let z = l0 * hv[0] + l1 * hv[1] + l2 * hv[2];
                    worst = worst.max((z - h[y * width + x] as f64).abs());
                    seen.insert(y * width + x);
                }
            }
        }
        (worst, seen.len())
    }

    #[test]
    fn grid_mesh_counts() {
        let (w, h) = (5, 4);
        let hm = vec![0f32; w * h];
        let m = grid_mesh(&hm, w, h, None).unwrap();
        assert_eq!(m.vertex_pixels.len(), 20);
        assert_eq!(m.faces.len(), 2 * 4 * 3);
        let mut mask = vec![true; w * h];
        mask[0] = false;
        let m = grid_mesh(&hm, w, h, Some(&mask)).unwrap();
        assert_eq!(m.faces.len(), 23);
        assert!(grid_mesh(&hm, w, h, Some(&vec![false; w * h])).is_err());
    }

    #[test]
    fn adaptive_mesh_respects_bound_and_hole() {
        let (w, h) = (64, 48);
        let hm = bump(w, h);
        let mut mask = vec![true; w * h];
        for i in 0..h {
            for j in 0..w {
                let (x, y) = (j as f64 - 45.0, i as f64 - 30.0);
                if x * x + y * y < 36.0 {
                    mask[i * w + j] = false;
                }
            }
        }
        let bound = 0.05;
        let m = adaptive_mesh(&hm, w, h, Some(&mask), bound).unwrap();
        let grid = grid_mesh(&hm, w, h, Some(&mask)).unwrap();
        assert!(
            m.faces.len() < grid.faces.len() / 2,
            "{} vs {}",
            m.faces.len(),
            grid.faces.len()
        );
        let (err, covered) = brute_error(&m, &hm, w, &mask);
        assert!(err <= bound + 1e-9, "max error {err}");
        // Same covered pixels as the grid mesh (its vertices are the covered pixels).
        assert_eq!(covered, grid.vertex_pixels.len());
        assert_eq!(m.covered_pixels, covered);
    }

    #[test]
    fn vertex_normals_of_a_tilted_square() {
        // z = 0.5 x, faces counter-clockwise seen from +z
        let v = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.5],
            [1.0, 1.0, 0.5],
            [0.0, 1.0, 0.0],
        ];
        let n = vertex_normals(&v, &[[0, 1, 2], [0, 2, 3]]).unwrap();
        let l = (1.0f64 + 0.25).sqrt();
        for k in n {
            assert!((k[0] as f64 + 0.5 / l).abs() < 1e-6 && k[1].abs() < 1e-6);
            assert!((k[2] as f64 - 1.0 / l).abs() < 1e-6);
        }
        assert!(vertex_normals(&v, &[[0, 1, 7]]).is_err());
    }

    #[test]
    fn flat_region_needs_only_its_boundary() {
        let (w, h) = (40, 30);
        let hm = vec![1.5f32; w * h];
        let m = adaptive_mesh(&hm, w, h, None, 0.01).unwrap();
        // A rectangle: 4 corners, 2 triangles.
        assert_eq!(m.vertex_pixels.len(), 4);
        assert_eq!(m.faces.len(), 2);
    }
}
