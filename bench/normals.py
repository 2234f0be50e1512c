"""Speed and accuracy of the normal kernels at 24 frames x 1 MP (issue 5, stages 3-4).

Compares, in one run: plain Lambertian least squares with numpy (the baseline a
user would try first: n a = pinv(S) I over all frames, no shadows, no irradiance),
the thesis method (`thesis_normals`), the robust joint fit (`fit_normals`), and the
ambiguity resolution (`resolve_fit`). The 1 MP stack is a 64x64 synthetic sun-path
scene tiled to 1024x1024 (timing), accuracy is measured on the 64x64 original.
Prints the median of several runs, the ratio to the baseline and the MAE.
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

os.environ.setdefault("SOLARGONIO_NO_PROGRESS", "1")

from solargonio import synth  # noqa: E402
from solargonio.ambiguity import resolve_fit  # noqa: E402
from solargonio.normals import fit_normals, thesis_normals  # noqa: E402


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))


def baseline(intensity, sun):
    f, h, w = intensity.shape
    m = np.linalg.pinv(sun) @ intensity.reshape(f, -1)
    n = (m / np.linalg.norm(m, axis=0, keepdims=True)).T.reshape(h, w, 3)
    return n


def timed(fn, repeats):
    times = []
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main():
    for date in ("2026-06-21", "2026-03-20"):
        run_case(date)


def run_case(date):
    if True:
        sc = synth.sun_path_scene(
            latitude_deg=40, date=date, shape="composite", size=(64, 64), material="matte"
        )
        rng = np.random.default_rng(0)
        small = (sc.diffuse.sum(-1) + rng.normal(0, 0.003, sc.diffuse.shape[:3])).astype(np.float32)
        m = sc.mask
        view = -sc.view
        # Accuracy on the original scene.
        fit = fit_normals(small, sc.light_dirs, mask=m, view=view)
        res = resolve_fit(fit)
        th = thesis_normals(small, sc.light_dirs, mask=m, view=view)
        base = baseline(small, sc.light_dirs)
        acc = {
            "baseline": angle_deg(base, sc.normals)[m].mean(),
            "thesis (best of 2)": np.nanmean(
                np.minimum(angle_deg(th.n1, sc.normals), angle_deg(th.n2, sc.normals))[m]
            ),
            "fit_normals": np.nanmean(angle_deg(fit.normals, sc.normals)[m]),
            "fit + resolve_fit": np.nanmean(angle_deg(res.normals, sc.normals)[m]),
        }
        # Timing on 1 MP.
        big = np.ascontiguousarray(np.tile(small, (1, 16, 16)))
        big_mask = np.tile(m, (16, 16))
        big_view = np.ascontiguousarray(np.tile(view, (16, 16, 1)))
        print(f"\n{date}: {big.shape[0]} frames x {big.shape[1]}x{big.shape[2]} px")
        t_base, _ = timed(lambda: baseline(big, sc.light_dirs), 3)
        t_th, _ = timed(lambda: thesis_normals(big, sc.light_dirs, mask=big_mask), 3)
        t_fit, bigfit = timed(
            lambda: fit_normals(big, sc.light_dirs, mask=big_mask, view=big_view), 3
        )
        t_res, _ = timed(lambda: resolve_fit(bigfit), 3)
        rows = [
            ("baseline (numpy pinv LS)", t_base, acc["baseline"]),
            ("thesis_normals", t_th, acc["thesis (best of 2)"]),
            ("fit_normals", t_fit, acc["fit_normals"]),
            ("resolve_fit", t_res, acc["fit + resolve_fit"]),
        ]
        print(f"{'method':28s} {'time [s]':>9s} {'x baseline':>11s} {'MAE [deg]':>10s}")
        for name, t, e in rows:
            print(f"{name:28s} {t:9.2f} {t / t_base:11.1f} {e:10.2f}")


if __name__ == "__main__":
    main()
