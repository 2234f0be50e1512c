"""Benchmark: height from normals and meshing on a 1 MP masked normal field.

One run, same data for every solver:

* the field: 1024 x 1024, a smooth surface with known height (two Gaussian
  hills, a ridge and a tilt, relief ~90 px), masked to a disc with two holes
  plus a separate island (two components), normals from the exact gradients
  with 0.5 degree of noise;
* ``solargonio.integrate`` with the multigrid-preconditioned CG (the default),
  the stand-alone multigrid V-cycles, and the Horn-Brooks relaxation (the
  thesis's method) — the relaxation cannot reach the same residual in
  reasonable time on 1 MP, so it runs a capped number of sweeps and its time
  to the CG's residual is extrapolated from the convergence rate over its last
  sweeps (a lower bound: the rate of the relaxation only slows down further). To show the
  extrapolation is honest, the relaxation is also run to the full residual on
  a 128 x 128 crop;
* SciPy's sparse direct solve (``scipy.sparse.linalg.spsolve``, SuperLU) on the
  identical normal equations (same edge weights and gradients, one pixel per
  component pinned), timed for the solve alone (assembly excluded, in its
  favour);
* a DCT Poisson solver on the rectangular case (full frame, no mask), the
  classic fast solver that needs a rectangle, against our PCG on the same
  rectangle and against ``method="auto"``, which takes its own DCT path there;
  the DCT diagonalises exactly our discrete operator on a rectangle.

* the shape of the outdoor pipeline's height stage: a seeded 1 MP fragmented
  domain (thousands of small holes, one-pixel cracks, hundreds of tiny islands,
  weights over four decades) and, with ``--pipeline-npz`` (``normals`` NaN
  unknown and ``confidence``, as the outdoor pipeline saves them;
  ``--pipeline-camera`` a pickled camera), the real thing; W-cycle (default)
  against V-cycle PCG at the pipeline's tolerance 1e-4 and at 1e-6: iterations,
  CPU and wall time, per-component rms height error (synthetic) or the
  difference to a 1e-10 reference solve (real).

Timings are medians of several runs (``--repeat``). RMSE is against the known
height after removing each component's mean. Meshing: grid vs adaptive mesh
(triangles, max vertical error checked independently with matplotlib, time).

Run: ``PYTHONPATH=python python bench/bench_integrate.py`` (add
``--pipeline-npz height_inputs.npz --pipeline-camera camera.pkl --only-cycles`` for
the real pipeline case alone).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import scipy.fft
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from solargonio.integrate import integrate
from solargonio.mesh import adaptive_mesh, grid_mesh

SIZE = 1024


def surface(size: int):
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    s = size / 1024.0
    g1 = 60 * np.exp(-((u - 400 * s) ** 2 + (v - 450 * s) ** 2) / (2 * (140 * s) ** 2))
    g2 = 25 * np.exp(-((u - 700 * s) ** 2 + (v - 620 * s) ** 2) / (2 * (60 * s) ** 2))
    ridge = 12 * np.sin(u / (45 * s)) * np.exp(-((v - 250 * s) ** 2) / (2 * (50 * s) ** 2))
    tilt = 0.03 * u - 0.02 * v
    h = g1 + g2 + ridge + tilt
    hu = (
        -g1 * (u - 400 * s) / (140 * s) ** 2
        - g2 * (u - 700 * s) / (60 * s) ** 2
        + 12 / (45 * s) * np.cos(u / (45 * s)) * np.exp(-((v - 250 * s) ** 2) / (2 * (50 * s) ** 2))
        + 0.03
    )
    hv = (
        -g1 * (v - 450 * s) / (140 * s) ** 2
        - g2 * (v - 620 * s) / (60 * s) ** 2
        - ridge * (v - 250 * s) / (50 * s) ** 2
        - 0.02
    )
    mask = (u - 480 * s) ** 2 + (v - 480 * s) ** 2 < (430 * s) ** 2
    mask &= (u - 650 * s) ** 2 + (v - 350 * s) ** 2 > (45 * s) ** 2
    mask &= (u - 300 * s) ** 2 + (v - 650 * s) ** 2 > (30 * s) ** 2
    island = (u - 930 * s) ** 2 + (v - 930 * s) ** 2 < (70 * s) ** 2
    return h, hu, hv, mask | island


def normals_from(hu, hv, noise_deg, seed=0):
    n = np.stack([-hu, -hv, -np.ones_like(hu)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    if noise_deg > 0:
        rng = np.random.default_rng(seed)
        n += rng.normal(0, np.deg2rad(noise_deg), n.shape)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n.astype(np.float32)


def rmse(height, truth, labels):
    err = []
    for lab in np.unique(labels[labels > 0]):
        c = labels == lab
        d = height[c].astype(np.float64) - truth[c]
        err.append(d - d.mean())
    e = np.concatenate(err)
    return float(np.sqrt(np.mean(e**2)))


def median_time(fn, repeat):
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def normal_equations(normals, mask):
    """The same system as the Rust kernel: L z = b on the 4-neighbour edges."""
    n = normals.astype(np.float64)
    p = n[..., 0] / n[..., 2]
    q = n[..., 1] / n[..., 2]
    h, w = mask.shape
    idx = -np.ones((h, w), np.int64)
    idx[mask] = np.arange(mask.sum())
    rows, cols, gs = [], [], []
    for di, dj, g in ((0, 1, p), (1, 0, q)):
        a = mask[: h - di, : w - dj] & mask[di:, dj:]
        i0 = idx[: h - di, : w - dj][a]
        i1 = idx[di:, dj:][a]
        rows.append(i0)
        cols.append(i1)
        gs.append(0.5 * (g[: h - di, : w - dj][a] + g[di:, dj:][a]))
    i0, i1, g = (np.concatenate(x) for x in (rows, cols, gs))
    m = mask.sum()
    ne = len(i0)
    d = sp.csr_matrix(
        (np.r_[-np.ones(ne), np.ones(ne)], (np.r_[np.arange(ne), np.arange(ne)], np.r_[i0, i1])),
        shape=(ne, m),
    )
    lap = (d.T @ d).tocsc()
    b = d.T @ g
    return lap, b, idx


def spsolve_height(lap, b, idx, labels):
    """Pin the first pixel of every component, solve, return the (H, W) height."""
    flat_labels = labels[idx >= 0]
    pins = [int(np.flatnonzero(flat_labels == lab)[0]) for lab in np.unique(flat_labels)]
    keep = np.ones(lap.shape[0], bool)
    keep[pins] = False
    sub = lap[keep][:, keep].tocsc()
    t = time.perf_counter()
    z_sub = spla.spsolve(sub, b[keep], permc_spec="MMD_AT_PLUS_A")  # best SuperLU order for SPD
    dt = time.perf_counter() - t
    z = np.zeros(lap.shape[0])
    z[keep] = z_sub
    out = np.full(idx.shape, np.nan)
    out[idx >= 0] = z[idx[idx >= 0]]
    return dt, out


def dct_poisson(normals):
    """Neumann Poisson solve on the full rectangle by DCT-II (exact for our operator)."""
    n = normals.astype(np.float64)
    p = n[..., 0] / n[..., 2]
    q = n[..., 1] / n[..., 2]
    gh = 0.5 * (p[:, :-1] + p[:, 1:])
    gv = 0.5 * (q[:-1, :] + q[1:, :])
    b = np.zeros_like(p)
    b[:, :-1] -= gh
    b[:, 1:] += gh
    b[:-1, :] -= gv
    b[1:, :] += gv
    h, w = p.shape
    bh = scipy.fft.dctn(b, type=2, norm="ortho", workers=-1)
    lam = (2 - 2 * np.cos(np.pi * np.arange(h) / h))[:, None] + (
        2 - 2 * np.cos(np.pi * np.arange(w) / w)
    )[None, :]
    lam[0, 0] = 1.0
    bh /= lam
    bh[0, 0] = 0.0
    return scipy.fft.idctn(bh, type=2, norm="ortho", workers=-1)


def relaxation_extrapolated(normals, mask, target, sweeps):
    """Capped Horn-Brooks run; sweeps/time to reach `target` extrapolated from its rate."""
    a, b = sweeps // 2, sweeps
    t = time.perf_counter()
    ra = integrate(normals, mask, method="relaxation", tol=1e-12, max_iterations=a)
    ta = time.perf_counter() - t
    t = time.perf_counter()
    rb = integrate(normals, mask, method="relaxation", tol=1e-12, max_iterations=b)
    tb = time.perf_counter() - t
    per_sweep = (tb - ta) / (b - a)
    rate = (rb.relative_residual / ra.relative_residual) ** (1.0 / (b - a))
    more = np.log(target / rb.relative_residual) / np.log(rate) if rate < 1 else np.inf
    total_sweeps = b + max(more, 0.0)
    return rb, tb, per_sweep, rate, total_sweeps, tb + max(more, 0.0) * per_sweep


def fragmented_scene(size: int, seed: int = 7):
    """A fragmented, strongly weighted 1 MP height problem like the pipeline's."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    s = size / 1024.0
    truth = 40 * np.sin(u / (90 * s)) * np.cos(v / (120 * s)) + 0.15 * u - 0.1 * v
    hu = 40 / (90 * s) * np.cos(u / (90 * s)) * np.cos(v / (120 * s)) + 0.15
    hv = -40 / (120 * s) * np.sin(u / (90 * s)) * np.sin(v / (120 * s)) - 0.1
    mask = (u - size / 2) ** 2 + (v - size / 2) ** 2 < (0.46 * size) ** 2
    n_holes = int(6000 * s * s)
    for ci, cj, r in zip(*rng.uniform(0, size, (2, n_holes)), rng.uniform(0.5, 3, n_holes)):
        i0, j0 = int(max(ci - 3, 0)), int(max(cj - 3, 0))
        sl = (slice(i0, i0 + 7), slice(j0, j0 + 7))
        mask[sl] &= (u[sl] - cj) ** 2 + (v[sl] - ci) ** 2 >= r * r
    for _ in range(int(40 * s)):  # one-pixel cracks
        i, j, a = *rng.uniform(0, size, 2), rng.uniform(0, np.pi)
        t = np.arange(size // 5)
        ii, jj = (i + t * np.sin(a)).astype(int), (j + t * np.cos(a)).astype(int)
        ok = (ii < size) & (jj < size)
        mask[ii[ok], jj[ok]] = False
    for i, j in rng.integers(1, size - 6, (int(300 * s * s), 2)):  # islands 1x1 .. 4x5 px
        li, lj = rng.integers(1, 5), rng.integers(1, 6)
        mask[i - 1 : i + li + 1, j - 1 : j + lj + 1] = False
        mask[i : i + li, j : j + lj] = True
    log_w = -2.0 * (1 + np.sin(9 * u / size + 2) * np.cos(7 * v / size)) - rng.uniform(
        0, 1, u.shape
    )
    w = 10.0**log_w
    w[rng.uniform(size=u.shape) < 0.02] = 2e-5
    normals = normals_from(hu, hv, 0.5, seed)
    normals[~mask] = np.nan
    return truth, normals, mask, w.astype(np.float32)


def timed_cpu(fn, repeat):
    """Median wall and CPU (process) time of `fn`, and its last output."""
    walls, cpus, out = [], [], None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus), out


def bench_cycles(label, normals, mask, weights, camera, repeat, truth=None, ref=None):
    """W-cycle against V-cycle PCG, as the outdoor pipeline calls it."""

    def run(cycle, tol):
        return integrate(
            normals, mask, weights=weights, camera=camera, robust=False, tol=tol,
            max_iterations=500, cycle=cycle,
        )  # fmt: skip

    big = None
    for tol in (1e-4, 1e-6):
        rows = {}
        for cycle in ("V", "W"):
            wall, cpu, res = timed_cpu(lambda c=cycle, t=tol: run(c, t), repeat)
            if big is None:
                sizes = res.component_sizes
                big = [lab + 1 for lab in range(len(sizes)) if sizes[lab] >= 1000][:3]
            if truth is not None:
                acc = "rms vs truth per component " + " / ".join(
                    f"{rmse(res.height, truth, np.where(res.components == lab, lab, 0)):.6f}"
                    for lab in big
                )
            else:
                d = res.height - ref
                acc = (
                    f"|h - ref(1e-10)| max {np.nanmax(np.abs(d)):.3g} "
                    f"rms {np.sqrt(np.nanmean(d**2)):.3g}"
                )
            rows[cycle] = (wall, cpu, res)
            print(
                f"  {label} tol {tol:.0e} {cycle}-cycle: {res.iterations} it, CPU {cpu:.2f} s, "
                f"wall {wall:.2f} s, {res.n_components} components; {acc}"
            )
        (wv, cv, rv), (ww, cw, rw) = rows["V"], rows["W"]
        print(
            f"  {label} tol {tol:.0e}: V / W iterations {rv.iterations / rw.iterations:.2f}x, "
            f"CPU {cv / cw:.2f}x, wall {wv / ww:.2f}x"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--relax-sweeps", type=int, default=2000)
    ap.add_argument("--noise-deg", type=float, default=0.5)
    ap.add_argument("--size", type=int, default=SIZE, help="side [px] (1024 = 1 MP)")
    ap.add_argument(
        "--pipeline-npz", default=None, help="real height-stage inputs (normals, confidence)"
    )
    ap.add_argument("--pipeline-camera", default=None, help="pickled camera for --pipeline-npz")
    ap.add_argument("--only-cycles", action="store_true", help="run only the W/V-cycle part")
    args = ap.parse_args()
    size = args.size

    print("height stage shape: W-cycle vs V-cycle PCG (as outdoor.py calls it)")
    f_truth, f_normals, f_mask, f_w = fragmented_scene(size)
    bench_cycles("synthetic fragmented", f_normals, f_mask, f_w, None, args.repeat, truth=f_truth)
    if args.pipeline_npz:
        import os
        import pickle

        if os.path.exists(args.pipeline_npz):
            d = np.load(args.pipeline_npz)
            pn = np.ascontiguousarray(d["normals"], dtype=np.float32)
            pm = np.all(np.isfinite(pn), axis=-1)
            pw = np.nan_to_num(d["confidence"]).astype(np.float32)
            cam = None
            if args.pipeline_camera:
                with open(args.pipeline_camera, "rb") as fh:
                    cam = pickle.load(fh)
            ref = integrate(pn, pm, weights=pw, camera=cam, tol=1e-10, max_iterations=2000)
            bench_cycles("pipeline 1 MP", pn, pm, pw, cam, args.repeat, ref=ref.height)
        else:
            print(f"  --pipeline-npz {args.pipeline_npz}: not found, skipped")
    if args.only_cycles:
        return

    truth, hu, hv, mask = surface(size)
    normals = normals_from(hu, hv, args.noise_deg)
    normals[~mask] = np.nan
    print(f"field: {size}x{size}, {mask.sum()} masked pixels, normal noise {args.noise_deg} deg")

    t_pcg, res = median_time(lambda: integrate(normals, mask, method="pcg"), args.repeat)
    e_pcg = rmse(res.height, truth, res.components)
    print(
        f"pcg (multigrid-preconditioned CG): {t_pcg:.3f} s, {res.iterations} it, "
        f"rel.res {res.relative_residual:.2e}, RMSE {e_pcg:.4f} px, components {res.n_components}"
    )
    t_mg, res_mg = median_time(lambda: integrate(normals, mask, method="multigrid"), args.repeat)
    e_mg = rmse(res_mg.height, truth, res_mg.components)
    print(
        f"multigrid V-cycles:                {t_mg:.3f} s, {res_mg.iterations} cycles, "
        f"rel.res {res_mg.relative_residual:.2e}, RMSE {e_mg:.4f} px"
    )

    t0 = time.perf_counter()
    lap, b, idx = normal_equations(normals, mask)
    t_asm = time.perf_counter() - t0
    sp_times, z_sp = [], None
    for _ in range(max(1, args.repeat - 1)):
        dt, z_sp = spsolve_height(lap, b, idx, res.components)
        sp_times.append(dt)
    t_sp = statistics.median(sp_times)
    e_sp = rmse(z_sp, truth, res.components)
    diff = rmse(res.height, z_sp, res.components)
    print(
        f"scipy spsolve (SuperLU):           {t_sp:.3f} s (+{t_asm:.2f} s assembly, not counted), "
        f"RMSE {e_sp:.4f} px; |pcg - spsolve| RMS {diff:.2e} px"
    )

    rb, tb, per_sweep, rate, total, t_relax = relaxation_extrapolated(
        normals, mask, res.relative_residual, args.relax_sweeps
    )
    e_rb = rmse(rb.height, truth, rb.components)
    print(
        f"Horn-Brooks relaxation: {args.relax_sweeps} sweeps in {tb:.2f} s "
        f"({per_sweep * 1e3:.2f} ms/sweep), rel.res {rb.relative_residual:.2e}, RMSE {e_rb:.3f} px "
        f"(not converged); rate/sweep {rate:.6f} -> >= {total:.3g} sweeps, "
        f">= {t_relax:.3g} s to rel.res {res.relative_residual:.1e} (extrapolated, lower bound)"
    )

    # the relaxation run to the full residual on a 128 x 128 crop (same field)
    c0, c1 = int(380 * size / 1024), int(330 * size / 1024)
    crop = (slice(c0, c0 + 128), slice(c1, c1 + 128))
    nc, mc = np.ascontiguousarray(normals[crop]), np.ascontiguousarray(mask[crop])
    t_cp, rc_p = median_time(lambda: integrate(nc, mc, method="pcg", tol=1e-6), args.repeat)
    t = time.perf_counter()
    rc_r = integrate(nc, mc, method="relaxation", tol=rc_p.relative_residual)
    t_cr = time.perf_counter() - t
    print(
        f"128x128 crop, to rel.res {rc_p.relative_residual:.1e}: relaxation {rc_r.iterations} sweeps "
        f"{t_cr:.3f} s vs pcg {rc_p.iterations} it {t_cp * 1e3:.1f} ms: {t_cr / t_cp:.0f}x "
        f"(RMSE {rmse(rc_r.height, truth[crop], rc_r.components):.4f} vs "
        f"{rmse(rc_p.height, truth[crop], rc_p.components):.4f} px)"
    )

    # rectangular case: DCT vs ours on the full frame
    full = normals_from(hu, hv, args.noise_deg)
    ones = np.ones((size, size), bool)
    t_dct, z_dct = median_time(lambda: dct_poisson(full), args.repeat)
    t_rect, r_rect = median_time(lambda: integrate(full, ones, method="pcg"), args.repeat)
    t_auto, r_auto = median_time(lambda: integrate(full, ones), args.repeat)
    lab1 = np.ones((size, size), np.int32)
    e_dct = rmse(z_dct, truth, lab1)
    e_rect = rmse(r_rect.height, truth, lab1)
    e_auto = rmse(r_auto.height, truth, lab1)
    print(
        f"rectangle {size}x{size}: DCT Poisson (bench's own) {t_dct:.3f} s RMSE {e_dct:.4f} px; "
        f"pcg {t_rect:.3f} s ({r_rect.iterations} it) RMSE {e_rect:.4f} px; "
        f"integrate(method='auto') -> {r_auto.method} {t_auto:.3f} s RMSE {e_auto:.4f} px"
    )

    print("\nratios (masked field):")
    print(
        f"  spsolve / pcg time {t_sp / t_pcg:.1f}x (target >= 5), "
        f"pcg / spsolve RMSE {e_pcg / e_sp:.4f} (target <= 1.05)"
    )
    print(f"  relaxation / pcg time >= {t_relax / t_pcg:.0f}x (target >= 50), extrapolated")
    print(f"  multigrid / pcg time {t_mg / t_pcg:.2f}x")
    print(f"  rectangle: pcg / DCT time {t_rect / t_dct:.2f}x, RMSE ratio {e_rect / e_dct:.4f}")
    print(f"  rectangle: auto ({r_auto.method}) / DCT time {t_auto / t_dct:.2f}x")

    # meshing
    from matplotlib.tri import LinearTriInterpolator, Triangulation

    print("\nmeshing the integrated height (masked field):")
    hmap = res.height
    t_grid, gm = median_time(lambda: grid_mesh(res), args.repeat)
    print(f"  grid mesh: {gm.n_triangles} triangles, {gm.n_vertices} vertices, {t_grid:.3f} s")
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    for bound in (0.5, 0.1):
        t_ad, am = median_time(lambda b=bound: adaptive_mesh(res, max_error=b), args.repeat)
        tri = Triangulation(am.pixels[:, 1].astype(float), am.pixels[:, 0].astype(float), am.faces)
        zi = LinearTriInterpolator(tri, hmap[am.pixels[:, 0], am.pixels[:, 1]].astype(float))(u, v)
        zi = np.ma.filled(zi.astype(float), np.nan)
        covered = np.isfinite(zi)
        err = float(np.nanmax(np.abs(zi - hmap)[covered]))
        print(
            f"  adaptive max_error {bound}: {am.n_triangles} triangles "
            f"({gm.n_triangles / am.n_triangles:.0f}x fewer), {am.n_vertices} vertices, {t_ad:.3f} s, "
            f"max error {err:.4f} px (independent check), covered {covered.sum()} px "
            f"vs grid {gm.covered_pixels}"
        )


if __name__ == "__main__":
    main()
