"""Benchmark of the indoor rig fits (issue 6): Rust Levenberg-Marquardt vs SciPy.

One synthetic scene (`solargonio.synth.moving_light_scene`, shiny cylinder, 0.5 %
noise) is separated once (`solargonio.separation.separate`); both fitters then
get the same separated components per pixel and solve the same problem:

* EQ39 ``A1 cos(theta - A2)`` on the lit frames (initial guess: linear least
  squares on clearly lit frames, attached-shadow window re-selected once);
* EQ40 ``B1 exp(-(theta - B2)^2 / B3)`` plus the leaked multiple of the diffuse
  curve, on every valid frame (initial guess: peak frame);
* normal angle = inverse-variance mean of A2 and B2/2.

SciPy: ``scipy.optimize.least_squares`` (trust-region reflective with the same
bounds and analytic Jacobians), called per pixel from Python. SciPy runs on a
random subsample of pixels and its rate is extrapolated (pixels per second);
the Rust kernel runs on every pixel. Times are medians of several runs. The
normal error of both is measured on the same subsample against the renderer's
ground truth.

Then: median normal error against noise level, separated (EQ39 + EQ40 after
GSA) vs the joint fit of both curves to the unseparated intensity.

Run: ``python bench/bench_indoor.py`` (about a minute).
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
from scipy.optimize import least_squares
from solargonio import _core, synth
from solargonio.indoor import run_indoor

SIZE = (96, 128)
ANGLES = np.arange(-80.0, 80.1, 4.0)
SUBSAMPLE = 300
REPEATS = 5


def gt_angle(scene):
    n = scene.normals
    return np.arctan2(n[..., 0], -n[..., 2])


MARGIN = math.radians(5.0)  # terminator margin, as the kernel's default


def scipy_pixel(theta, gd, gs, valid, margin=MARGIN):
    """The same per-pixel problem solved with scipy.optimize.least_squares."""
    t, d, s = theta[valid], gd[valid], gs[valid]
    if t.size < 4:
        return np.nan
    lit = d > 0.1 * d.max()
    if lit.sum() < 2:
        return np.nan
    a = np.linalg.lstsq(np.stack([np.cos(t[lit]), np.sin(t[lit])], 1), d[lit], rcond=None)[0]
    p = np.array([math.hypot(*a), float(np.clip(math.atan2(a[1], a[0]), -1.57, 1.57))])

    def fd(q, tt, yy):
        return q[0] * np.cos(tt - q[1]) - yy

    def jd(q, tt, yy):
        return np.stack([np.cos(tt - q[1]), q[0] * np.sin(tt - q[1])], 1)

    res = None
    for _ in range(2):
        win = np.abs(t - p[1]) < math.pi / 2 - margin
        if win.sum() < 3:
            return np.nan
        res = least_squares(
            fd,
            p,
            jac=jd,
            bounds=([0, -math.pi / 2], [np.inf, math.pi / 2]),
            args=(t[win], d[win]),
            method="trf",
        )
        p = res.x
    dof = max(res.fun.size - 2, 1)
    cov = np.linalg.pinv(res.jac.T @ res.jac) * max(2 * res.cost / dof, 1e-12)
    a1, a2 = p
    var_d = cov[1, 1]
    # Specular with the leak term, all valid frames.
    base = a1 * np.clip(np.cos(t - a2), 0, None)
    c0 = float(base @ s / max(base @ base, 1e-30))
    r = s - c0 * base
    k = int(np.argmax(r))
    step = abs(t[-1] - t[0]) / max(t.size - 1, 1)
    q0 = np.array([max(r[k], 1e-6), t[k], 2 * step * step, c0])

    def fs(q):
        return q[0] * np.exp(-((t - q[1]) ** 2) / q[2]) + q[3] * base - s

    def js(q):
        e = np.exp(-((t - q[1]) ** 2) / q[2])
        f = q[0] * e
        return np.stack([e, f * 2 * (t - q[1]) / q[2], f * (t - q[1]) ** 2 / q[2] ** 2, base], 1)

    span = t.max() - t.min() + step
    try:
        rs = least_squares(
            fs,
            q0,
            jac=js,
            method="trf",
            bounds=([0, t.min() - span, 1e-6, -1], [np.inf, t.max() + span, 10, 1]),
        )
    except ValueError:
        return a2
    dof = max(rs.fun.size - 4, 1)
    cov_s = np.linalg.pinv(rs.jac.T @ rs.jac) * max(2 * rs.cost / dof, 1e-12)
    b1, b2 = rs.x[0], rs.x[1]
    sig_b1 = math.sqrt(max(cov_s[0, 0], 0))
    if b1 > 5 * sig_b1 and t.min() < b2 < t.max():
        var_s = cov_s[1, 1] / 4
        return (a2 / var_d + b2 / 2 / var_s) / (1 / var_d + 1 / var_s)
    return a2


def fit_inputs(result, scene):
    """Separated magnitudes (F, N) of the object pixels, as run_indoor feeds the kernel."""
    f = result.frames.shape[0]
    idx = np.flatnonzero(scene.mask.reshape(-1))
    gd = result.diffuse.sum(-1).reshape(f, -1)[:, idx]
    gs = result.specular.sum(-1).reshape(f, -1)[:, idx]
    valid = (~result.saturated.reshape(f, -1)[:, idx]) & np.isfinite(gd) & np.isfinite(gs)
    gd = np.ascontiguousarray(np.nan_to_num(gd), dtype=np.float32)
    gs = np.ascontiguousarray(np.nan_to_num(gs), dtype=np.float32)
    return idx, gd, gs, np.ascontiguousarray(valid)


def main() -> None:
    os.environ.setdefault("SOLARGONIO_NO_PROGRESS", "1")
    scene = synth.moving_light_scene(
        "cylinder", size=SIZE, angles_deg=ANGLES, material="shiny", noise=0.005, seed=5
    )
    result = run_indoor(scene, illuminant=scene.illuminant[0], joint=False)
    idx, gd, gs, valid = fit_inputs(result, scene)
    theta = np.radians(ANGLES)
    truth = gt_angle(scene).reshape(-1)[idx]
    n = idx.size
    sat = np.zeros_like(valid)
    opts = dict(noise_floor=result.noise, detect_sigma=5.0, terminator_margin=math.radians(5.0))

    times = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        out = _core.indoor_fit_separated(theta, gd, gs, valid, sat, **opts)
        times.append(time.perf_counter() - t0)
    t_rust = float(np.median(times))
    rate_rust = n / t_rust

    rng = np.random.default_rng(0)
    sub = rng.choice(n, size=min(SUBSAMPLE, n), replace=False)
    gd64, gs64 = gd.astype(np.float64), gs.astype(np.float64)
    sp_times, sp_angles = [], None
    for _ in range(3):
        t0 = time.perf_counter()
        ang = np.array([scipy_pixel(theta, gd64[:, i], gs64[:, i], valid[:, i]) for i in sub])
        sp_times.append(time.perf_counter() - t0)
        sp_angles = ang
    t_sp = float(np.median(sp_times))
    rate_sp = sub.size / t_sp

    err_rust_all = np.degrees(np.abs(out["angle"] - truth))
    err_rust = err_rust_all[sub]
    err_sp = np.degrees(np.abs(sp_angles - truth[sub]))
    threads = os.environ.get("RAYON_NUM_THREADS", str(os.cpu_count()))
    print(
        f"scene: shiny cylinder {SIZE[1]}x{SIZE[0]}, {len(ANGLES)} frames, 0.5 % noise, "
        f"{n} object pixels; rayon threads: {threads}"
    )
    print(f"{'fitter':<34}{'px/s':>12}{'median err [deg]':>18}{'p95 err':>10}{'NaN':>6}")
    print(
        f"{'Rust LM (all pixels)':<34}{rate_rust:>12.0f}{np.nanmedian(err_rust_all):>18.4f}"
        f"{np.nanpercentile(err_rust_all, 95):>10.3f}{int(np.isnan(err_rust_all).sum()):>6}"
    )
    print(
        f"{'Rust LM (subsample)':<34}{'':>12}{np.nanmedian(err_rust):>18.4f}"
        f"{np.nanpercentile(err_rust, 95):>10.3f}{int(np.isnan(err_rust).sum()):>6}"
    )
    print(
        f"{'scipy least_squares (subsample)':<34}{rate_sp:>12.0f}{np.nanmedian(err_sp):>18.4f}"
        f"{np.nanpercentile(err_sp, 95):>10.3f}{int(np.isnan(err_sp).sum()):>6}"
    )
    print(
        f"speed ratio Rust / SciPy: {rate_rust / rate_sp:.0f}x  (Rust {t_rust * 1e3:.1f} ms for "
        f"{n} px, median of {REPEATS}; SciPy {t_sp:.2f} s for {sub.size} px, median of 3, "
        "extrapolated per pixel)"
    )

    print("\nnormal error vs noise: separated (EQ39 + EQ40 after GSA) vs joint fit of the sum")
    print("(joint: multi-start as run_indoor does; 1 start: only the brightest frame read as the")
    print(" highlight, the naive guess). med = median error [deg]; fail = % of object pixels with")
    print(" no normal or an error above 5 deg)")
    head = f"{'material':>9}{'noise':>8}"
    for name in ("separated", "joint", "joint 1 start"):
        head += f"{name + ' med':>19}{'fail %':>8}"
    print(head)
    for material in ("shiny", "matte"):
        for noise in (0.0025, 0.005, 0.01, 0.02, 0.04):
            sc = synth.moving_light_scene(
                "cylinder",
                size=(48, 64),
                angles_deg=ANGLES,
                material=material,
                noise=noise,
                seed=7,
            )
            r = run_indoor(sc, illuminant=sc.illuminant[0])
            g = np.degrees(gt_angle(sc))
            f = r.frames.shape[0]
            idx_s = np.flatnonzero(sc.mask.reshape(-1))
            total = np.ascontiguousarray(r.frames.sum(-1).reshape(f, -1)[:, idx_s])
            ok = np.ascontiguousarray(~r.saturated.reshape(f, -1)[:, idx_s])
            one = _core.indoor_fit_joint(
                theta, total, ok, np.zeros_like(ok), noise_floor=r.noise, multistart=False
            )
            one_deg = np.full(g.size, np.nan)
            one_deg[idx_s] = np.degrees(one["angle"])
            row = f"{material:>9}{noise:>8.4f}"
            for est in (r.fit.angle_deg, r.joint.angle_deg, one_deg.reshape(g.shape)):
                e = np.abs(est - g)[sc.mask]
                fail = 100 * np.mean(~np.isfinite(e) | (np.nan_to_num(e, nan=99) > 5))
                row += f"{np.nanmedian(e):>19.3f}{fail:>8.1f}"
            print(row)


if __name__ == "__main__":
    main()
