"""Frame loading speed: `solargonio.io.read_stack` against the naive NumPy/Pillow loop.

One run, 24 frames of 1 MP (1000 x 1000):
* 8-bit sRGB PNG: read_stack (code -> linear lookup table, one preallocated stack) against
  Pillow decode + float64 sRGB formula per frame + np.stack (what a user would write).
* 16-bit linear PNG (the synthetic timelapse format): read_stack via libpng (imagecodecs);
  Pillow has no baseline here, it truncates 16-bit RGB PNGs to 8 bits.
* float32 OpenEXR: read_stack against OpenEXR.File + np.stack.
Prints the median of 3 runs of each, the ratio, and the largest difference of the results.

    python bench/bench_io.py
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import imagecodecs
import numpy as np
import OpenEXR
from PIL import Image
from solargonio import io as sio

FRAMES, H, W, RUNS = 24, 1000, 1000, 3


def median_time(fn):
    times, result = [], None
    for _ in range(RUNS):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def naive_srgb_png(paths):
    frames = []
    for p in paths:
        v = np.asarray(Image.open(p).convert("RGB"), dtype=np.float64) / 255.0
        lin = np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)
        frames.append(lin.astype(np.float32))
    return np.stack(frames)


def naive_exr(paths):
    return np.stack([OpenEXR.File(str(p)).channels()["RGB"].pixels for p in paths])


def report(name, ours, base=None):
    t_ours, r_ours = ours
    line = f"{name:28s} read_stack {t_ours:7.3f} s ({FRAMES * H * W / t_ours / 1e6:6.1f} Mpx/s)"
    if base is not None:
        t_base, r_base = base
        diff = float(np.max(np.abs(r_ours.frames - r_base)))
        line += (
            f" | baseline {t_base:7.3f} s | ratio {t_base / t_ours:5.2f}x | max |diff| {diff:.2e}"
        )
    print(line)


def main():
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:H, 0:W]
    base = np.stack([xx / W, yy / H, 0.5 + 0.5 * np.sin(xx / 37.0)], axis=-1)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for kind in ("png8", "png16", "exr"):
            (tmp / kind).mkdir()
        for f in range(FRAMES):
            frame = np.clip(base * (0.5 + f / FRAMES) + rng.normal(0, 0.01, base.shape), 0, 1)
            Image.fromarray((frame * 255 + 0.5).astype(np.uint8)).save(
                tmp / "png8" / f"{f:04d}.png", compress_level=1
            )
            (tmp / "png16" / f"{f:04d}.png").write_bytes(
                imagecodecs.png_encode((frame * 65535 + 0.5).astype(np.uint16), level=1)
            )
            OpenEXR.File({}, {"RGB": frame.astype(np.float32)}).write(
                str(tmp / "exr" / f"{f:04d}.exr")
            )
        png8 = sio.list_frames(tmp / "png8")
        exr = sio.list_frames(tmp / "exr")
        print(f"{FRAMES} frames of {W}x{H}, median of {RUNS} runs")
        report(
            "8-bit sRGB PNG",
            median_time(lambda: sio.read_stack(png8, color="srgb")),
            median_time(lambda: naive_srgb_png(png8)),
        )
        report(
            "16-bit linear PNG", median_time(lambda: sio.read_stack(tmp / "png16", color="linear"))
        )
        report(
            "float32 OpenEXR",
            median_time(lambda: sio.read_stack(exr)),
            median_time(lambda: naive_exr(exr)),
        )


if __name__ == "__main__":
    main()
