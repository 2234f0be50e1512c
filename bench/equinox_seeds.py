"""The equinox stage on both renderers in one short run: synth seeds and the Mitsuba renders.

The bench's equinox rows (``bench_outdoor.py``, part 1) are one draw of the scene (seed 7:
texture, colours, noise); a change to the equinox stage moves them by a few pieces of regions
at a time, in either direction, and other seeds can go the other way. This runs the full
pipeline (`run_outdoor`, (c) of the bench) on

* the bench's synthetic equinox scene (96 px composite, 24 frames, texture, several body
  colours, shiny, sky, bounce, cast shadows, air mass, noise) at each latitude and seed;
* the Mitsuba equinox renders of ``bench/pbr/render_outdoor.py`` when their folders exist
  (``--pbr DIR``: ``DIR/lat{0,40,65}_equinox``), with the true object mask and with the
  pipeline's automatic mask (scored on the true mask, as ``bench/pbr/evaluate.py`` does),

and prints per scene the normals' mean / median angular error [deg] and coverage of the mask,
on synth the share of the returned two-fold pixels on the right candidate (the mirror about the
path plane is not closer to the truth by more than 5 deg apart) and the Spearman rank
correlation of the confidence with the error (negative: confidence ranks the error) and the MAE
of the more confident half of the returned pixels ("half"), then the mean over seeds per
latitude.

Usage: ``python bench/equinox_seeds.py [--lat 0 40 65] [--seeds 7 8 9 10 11] [--pbr /tmp/pbr]``
(about 4 s per synthetic scene and 2 s per render on the 2-core machine).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("SOLARGONIO_NO_PROGRESS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from solargonio.outdoor import input_from_scene, run_outdoor  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_outdoor import _bench_scene, mirror  # noqa: E402


def _ang(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


def scene(lat: float, seed: int, size: int = 96):
    """The equinox scene of ``bench_outdoor.py`` at latitude ``lat`` with scene seed ``seed``."""
    return _bench_scene(lat, "2026-03-20", size, seed=seed)


def score(normals, truth, mask, confidence=None, pole=None, two_fold=None) -> dict:
    """Mean / median error [deg], coverage, right share and Spearman(confidence, error)."""
    from scipy.stats import spearmanr

    fin = mask & np.all(np.isfinite(normals), -1)
    e = _ang(normals, truth)
    out = {"mae": float("nan"), "median": float("nan"), "coverage": float(fin.mean() / mask.mean())}
    if fin.any():
        out.update(mae=float(e[fin].mean()), median=float(np.median(e[fin])))
    if pole is not None and two_fold is not None:
        em = _ang(mirror(normals, pole), truth)
        apart = _ang(normals, mirror(normals, pole)) > 5.0
        sel = two_fold & fin
        out["right"] = float(((e <= em) | ~apart)[sel].mean()) if sel.any() else float("nan")
    if confidence is not None and fin.sum() > 10:
        conf = np.asarray(confidence)[fin]
        out["spearman"] = float(spearmanr(conf, e[fin]).statistic)
        # The MAE of the more confident half of the returned pixels (what a user who trusts
        # the confidence map keeps).
        out["half"] = float(e[fin][conf >= np.median(conf)].mean())
    return out


def _row(name, s) -> str:
    right = f" right {s['right']:.3f}" if "right" in s else ""
    rho = f" rho {s['spearman']:+.2f}" if "spearman" in s else ""
    half = f" half {s['half']:.2f}" if "half" in s else ""
    return (
        f"{name:28s} {s['mae']:6.2f} / {s['median']:6.2f} / {s['coverage']:.3f}{right}{rho}{half}"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lat", type=float, nargs="+", default=[0.0, 40.0, 65.0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[7, 8, 9, 10, 11])
    ap.add_argument("--pbr", type=Path, default=Path("/tmp/pbr"))
    args = ap.parse_args()
    print("scene                        mean / median [deg] / coverage")
    per_lat = {}
    for lat in args.lat:
        for seed in args.seeds:
            t0 = time.perf_counter()
            sc = scene(lat, seed)
            res = run_outdoor(input_from_scene(sc), mesh="none", html=False)
            s = score(
                res.normals,
                sc.normals,
                sc.mask,
                res.confidence,
                res.geometry.pole,
                np.asarray(res.fit.ambiguous),
            )
            per_lat.setdefault(lat, []).append(s)
            print(_row(f"synth {lat:g} N seed {seed}", s), f"({time.perf_counter() - t0:.1f} s)")
    for lat, rows in per_lat.items():
        mean = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}
        print(_row(f"synth {lat:g} N, mean of {len(rows)}", mean))
    for lat in (40, 65, 0):
        folder = args.pbr / f"lat{lat}_equinox"
        if not (folder / "ground_truth.npz").exists():
            continue
        gt = dict(np.load(folder / "ground_truth.npz"))
        mask = gt["mask"].astype(bool)
        for label, kw in (("true mask", {"mask": mask}), ("automatic mask", {})):
            res = run_outdoor(folder, mesh="none", html=False, **kw)
            s = score(res.normals, gt["normals"], mask, res.confidence)
            print(_row(f"mitsuba lat{lat} {label}", s))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
