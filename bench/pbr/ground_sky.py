"""The level ground's own sky, before / after in one run (issue 5, automatic mask).

`solargonio run FOLDER` without a mask takes the ground in. For each timelapse folder (the
Mitsuba renders of render_outdoor.py, or fixtures/pbr_outdoor) this runs `run_outdoor` with
no mask twice, ``separate_ground_sky=False`` (the shared sky model for all pixels) and True
(the default: `outdoor._level_ground` + `outdoor._ground_sky_choice`), and prints the angular
error [deg] of the objects (the ground truth's object mask) and of the ground (``shape_label``
"ground", no object in the pixel; its normal is the zenith), mean / median (coverage), the run
time, and what the level-ground stage found and chose.

    python bench/pbr/ground_sky.py /tmp/pbr/lat40_solstice /tmp/pbr/lat65_solstice \\
        /tmp/pbr/lat0_solstice fixtures/pbr_outdoor
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np


def _angles(est, want, sel):
    e = est[sel]
    w = np.broadcast_to(want, est.shape)[sel]
    ok = np.all(np.isfinite(e), -1)
    d = np.degrees(np.arccos(np.clip(np.sum(e[ok] * w[ok], -1), -1, 1)))
    if not d.size:
        return float("nan"), float("nan"), 0.0
    return float(d.mean()), float(np.median(d)), float(ok.mean())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    args = ap.parse_args(argv)
    os.environ.setdefault("SOLARGONIO_NO_PROGRESS", "1")
    from solargonio.outdoor import run_outdoor
    from solargonio.timelapse import load_timelapse

    print(f"load average {os.getloadavg()[0]:.2f}")
    print(f"{'scene':22s} {'ground sky':11s} {'objects [deg]':>24s} {'ground [deg]':>24s}  time")
    for folder in args.folders:
        gt = np.load(folder / "ground_truth.npz")
        names = [str(x) for x in gt["shape_names"]]
        objects = gt["mask"].astype(bool)
        ground = (gt["shape_label"] == names.index("ground")) & (gt["object_fraction"] == 0)
        up = load_timelapse(folder).camera.enu_to_camera(np.array([0.0, 0.0, 1.0]))
        for separate in (False, True):
            t0 = time.perf_counter()
            res = run_outdoor(
                folder, mask=None, mesh="none", html=False, separate_ground_sky=separate
            )
            dt = time.perf_counter() - t0
            o = _angles(res.normals, gt["normals"], objects)
            g = _angles(res.normals, up, ground)
            info = res.stage("shadows").stats.get("level_ground", {})
            choice = (info.get("sky_choice") or {}).get("chosen", "-")
            print(
                f"{folder.name:22s} {'own' if separate else 'shared':11s} "
                f"{o[0]:7.2f} / {o[1]:5.2f} ({o[2]:.1%}) {g[0]:7.2f} / {g[1]:5.2f} ({g[2]:.1%})"
                f"  {dt:5.2f} s  level ground {info.get('pixels', 0)} px, chosen: {choice}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
