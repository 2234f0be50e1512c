"""What the equinox magnitude |n_p| costs, albedo by albedo: an oracle ladder on the bench scenes.

At the equinox a pixel's in-plane part ``m = rho n_perp`` is measured; its out-of-plane part
``|n_p| = sqrt(1 - r^2)``, ``r = |m| / rho``, needs the albedo ``rho`` at that pixel. This
runs the full pipeline (`run_outdoor`) on the bench's synthetic equinox scene (seeds as
``equinox_seeds.py``), takes the equinox stage's in-plane fit and segments, and on the curved
pixels (not planar, not the level ground, with an albedo) prints the **best-of-mirror** error
[deg] (each pixel's candidate nearer the truth: the choice is taken from the truth, only the
magnitude is measured) with the albedo taken as

* ``used``: the pipeline's (the segment's envelope, or its material's);
* ``oracle``: the truth's ``|m| / |n_perp|`` per pixel (what the fit's noise alone leaves);
* ``seg-median``: the best one number per segment (the median of the truth's): what any
  per-segment albedo, however well estimated, leaves under a texture;
* ``sky(true n)``: the sky coefficient's per-pixel albedo ``c / V(n)`` (the texture scales
  ``c`` as it scales ``|m|``), with the true normal in the sky-view model ``V`` and one scale
  per segment from the envelope of ``|m| V / c``;
* ``smooth |m|``: ``|m|`` smoothed within its segment (Gaussian, ``--sigma`` px) over its
  envelope (a texture averaged out, the smooth shading kept);

and the pixels whose ``r`` is clipped at 1 (``|m|`` above the albedo used: the normal put in
the path plane) with their true ``|n_p|``. ``--no-texture`` renders the scenes without the
albedo texture (what the texture costs). The truth is used only to diagnose.

Usage: ``python bench/equinox_albedo_ladder.py [--lat 40 65] [--seeds 7 8 9 10 11]
[--sigma 2.5] [--no-texture]`` (about 4 s per scene on the 2-core machine).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("SOLARGONIO_NO_PROGRESS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from solargonio import albedo  # noqa: E402
from solargonio.outdoor import input_from_scene, run_outdoor  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_outdoor import _bench_scene  # noqa: E402


def _ang(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


def _scene(lat: float, seed: int, texture: bool):
    """The equinox scene of ``bench_outdoor.py`` (optionally without its texture)."""
    return _bench_scene(lat, "2026-03-20", 96, seed=seed, texture=texture)


def _envelope(v) -> float:
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan")
    try:
        return albedo._robust_upper(v, 0.95)
    except ValueError:  # all equal: the histogram has no width
        return float(np.max(v))


def ladder(lat: float, seed: int, sigma: float, texture: bool) -> dict:
    """Best-of-mirror errors [deg] per albedo of the ladder on one scene."""
    from scipy import ndimage

    sc = _scene(lat, seed, texture)
    cap = {}
    solve = albedo._solve

    def capture(fit, m_, material, segment, p, up, ray, o, scale_segment=None):
        out = solve(fit, m_, material, segment, p, up, ray, o, scale_segment)
        cap.update(fit=fit, segment=segment, p=p, up=up, out=out, o=o)
        return out

    albedo._solve = capture
    try:
        run_outdoor(input_from_scene(sc), mesh="none", html=False)
    finally:
        albedo._solve = solve
    fit, seg, p, up, out = cap["fit"], cap["segment"], cap["p"], cap["up"], cap["out"]
    m = fit.m.astype(np.float64)
    mag = np.linalg.norm(m, axis=-1)
    mhat = m / np.maximum(mag, 1e-300)[..., None]
    truth = sc.normals.astype(np.float64)
    t_perp = np.linalg.norm(truth - (truth @ p)[..., None] * p, axis=-1)
    rho_true = mag / np.maximum(t_perp, 1e-3)
    c = fit.sky.astype(np.float64)
    planar = (out.flags & albedo.EquinoxFlag.PLANAR) != 0
    ground = np.asarray(out.ground, bool)
    sel = np.isfinite(out.albedo) & ~planar & ~ground & sc.mask & np.isfinite(mag) & (c > 0)

    def best(r):
        n1, n2 = albedo._candidates(mhat, np.clip(r, 0.0, 1.0), p)
        return float(np.minimum(_ang(n1, truth), _ang(n2, truth))[sel].mean())

    with np.errstate(divide="ignore", invalid="ignore"):
        r_used = mag / out.albedo
        q_sky = mag * albedo.sky_view(np.nan_to_num(truth), up, out.report["ground_albedo"]) / c
    r_seg = np.full(mag.shape, np.nan)
    r_sky = np.full(mag.shape, np.nan)
    r_smooth = np.full(mag.shape, np.nan)
    for lab in np.unique(seg[sel]):
        q = sel & (seg == lab)
        r_seg[q] = mag[q] / np.median(rho_true[q])
        r_sky[q] = q_sky[q] / _envelope(q_sky[q])
        w = ndimage.gaussian_filter(q.astype(float), sigma)
        sm = ndimage.gaussian_filter(np.where(q, mag, 0.0), sigma) / np.maximum(w, 1e-12)
        r_smooth[q] = sm[q] / _envelope(sm[q])
    clipped = sel & (r_used >= 1.0)
    return {
        "pixels": int(sel.sum()),
        "used": best(r_used),
        "oracle": best(t_perp),
        "seg-median": best(r_seg),
        "sky(true n)": best(r_sky),
        "smooth |m|": best(r_smooth),
        "clipped": int(clipped.sum()),
        "clipped true |n_p|": float(np.abs(truth @ p)[clipped].mean()) if clipped.any() else 0.0,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lat", type=float, nargs="+", default=[40.0, 65.0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[7, 8, 9, 10, 11])
    ap.add_argument("--sigma", type=float, default=2.5, help="smoothing of |m| [px]")
    ap.add_argument("--no-texture", action="store_true")
    args = ap.parse_args()
    keys = ["used", "oracle", "seg-median", "sky(true n)", "smooth |m|"]
    print(
        "best-of-mirror error [deg] on the curved pixels per albedo; clipped: r >= 1 pixels"
        + (" (no texture)" if args.no_texture else "")
    )
    print(f"{'scene':18s} {'px':>5s} " + " ".join(f"{k:>12s}" for k in keys) + "  clipped")
    for lat in args.lat:
        rows = []
        for seed in args.seeds:
            s = ladder(lat, seed, args.sigma, not args.no_texture)
            rows.append(s)
            print(
                f"{lat:g} N seed {seed:<6d} {s['pixels']:5d} "
                + " ".join(f"{s[k]:12.2f}" for k in keys)
                + f"  {s['clipped']} px, true |n_p| {s['clipped true |n_p|']:.2f}"
            )
        mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
        print(
            f"{lat:g} N, mean of {len(rows):<3d} {'':5s} "
            + " ".join(f"{mean[k]:12.2f}" for k in keys)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
