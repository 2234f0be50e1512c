"""Benchmark: Rust goniochromatic separation vs a vectorized NumPy implementation of the same math.

24 frames x 1 MP (1000 x 1000) of a textured, multicoloured scene under a moving light
(solargonio.synth, 0.5 % noise, 12-bit quantization, clipped highlights), tiled from a
250 x 250 render so that the scene renders in seconds. Prints, each the median of several
runs: the machine's copy bandwidth (single-threaded np.copyto of a buffer the size of the
stack into a preallocated target), the Rust kernel's time and effective bandwidth (bytes read
+ written / time) as a fraction of the copy bandwidth, the NumPy implementation's time, the
ratio, and the diffuse PSNR of both against the renderer's ground truth.

The Rust kernel is timed twice: with fresh outputs (it allocates the 2 x 288 MB diffuse and
specular arrays on every call, so the time includes the kernel zeroing those pages on first
touch) and with reused outputs (``diffuse_out=`` / ``specular_out=``: a user separating many
stacks writes into the same buffers). The reused case is the fair comparison with copyto,
whose target is preallocated too; the copy is single-threaded, the kernel uses every core.
Two more rows time the per-frame illuminant path ((F, 3)) on the same scene lit by a light
whose colour drifts over the sequence like the sun's (red and blue chromaticity +-0.05 about
the mean; the frames and the true diffuse tinted per frame, the stack's own values x E_f): the
default "tinted" model (samples divided by E_f, the 8-lane constant-K_S estimator) and the
"fixed" body model (the scalar 3-D estimator, the only per-frame path before), with their
ratio and their PSNR against the tinted truth.

Run: ``python bench/bench_separation.py [--repeats N] [--size 1000] [--frames 24]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

os.environ.setdefault("SOLARGONIO_NO_PROGRESS", "1")

from solargonio import _core, synth  # noqa: E402
from solargonio.illuminant import default_noise_floor  # noqa: E402


def timed(fn, repeats):
    """Median wall time, median CPU time (all threads) and the last result."""
    walls, cpus, result = [], [], None
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        result = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus), result


def alternating(fn_a, fn_b, repeats):
    """Median wall and CPU times of two functions run in turn (a, b, a, b, ...): under a
    load that changes (other jobs on the machine) their ratio stays fair."""
    times = {"a": ([], []), "b": ([], [])}
    for _ in range(repeats):
        for key, fn in (("a", fn_a), ("b", fn_b)):
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            times[key][0].append(time.perf_counter() - t0)
            times[key][1].append(time.process_time() - c0)
    return {k: (statistics.median(w), statistics.median(c)) for k, (w, c) in times.items()}


def make_scene(size: int, frames: int):
    tile = 250
    sc = synth.moving_light_scene(
        "sphere",
        (tile, tile),
        np.linspace(-70, 70, frames),
        multicolor=True,
        texture=True,
        illuminant=(1.0, 0.9, 0.75),
        noise=0.005,
        seed=7,
    )
    reps = -(-size // tile)

    def tiled(a, spatial_axes):
        shape = [1] * a.ndim
        for ax in spatial_axes:
            shape[ax] = reps
        out = np.tile(a, shape)
        index = [slice(None)] * a.ndim
        for ax in spatial_axes:
            index[ax] = slice(0, size)
        return np.ascontiguousarray(out[tuple(index)])

    return dict(
        frames=tiled(sc.frames, (1, 2)),
        saturated=tiled(sc.saturated, (1, 2)),
        mask=tiled(sc.mask, (0, 1)),
        diffuse=tiled(sc.diffuse, (1, 2)),
        illuminant=np.ascontiguousarray(sc.illuminant[0], dtype=np.float32),
    )


# ------------------------------------------------------------------ NumPy reference


def _normalize(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / n


def _complement_basis(s):
    """Orthonormal e1, e2 orthogonal to unit s (as the Rust kernel builds them)."""
    axis = np.zeros(3)
    axis[int(np.argmin(np.abs(s)))] = 1.0  # first of the least aligned axes
    e1 = np.cross(s, axis)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(s, e1)
    return e1, e2 / np.linalg.norm(e2)


def numpy_separate(
    stack, ks, mask, saturated, noise_floor, min_angle_deg=3.0, window_sigmas=2.0, chunk=65536
):
    """Same math as rust/src/separation.rs (constant K_S), vectorized over pixel chunks.

    Per pixel: valid samples; coordinates orthogonal to K_S (x, y) and along it (z); the
    dichromatic plane span(K_S, u) with u the principal axis of the projected samples (2x2
    scatter, closed form), its small eigenvalue the preliminary noise; samples with angular
    noise above 0.1 rad dropped; seed = mean of the 20 % (>= 3) farthest in angle from K_S by a
    lower confidence bound; noise from the energy outside the plane; trimmed mean-shift on the
    in-plane angle with fixed per-sample windows [-lo, +hi] noise deviations (and hi out of the
    plane), up to 40 iterations until every pixel's K_D stops changing; K_D = the 3-D mean of
    the final window; NNLS split per sample. (The Rust kernel's restart from the single
    farthest sample when the window empties never triggers on noisy data.)
    """
    F, H, W, _ = stack.shape
    npix = H * W
    flat = stack.reshape(F, npix, 3)
    sat_flat = saturated.reshape(F, npix)
    mask_flat = mask.reshape(npix)
    ksn = (ks / np.linalg.norm(ks)).astype(np.float64)
    e1, e2 = _complement_basis(ksn)
    diffuse = np.empty_like(stack)
    specular = np.empty_like(stack)
    kd_out = np.full((npix, 3), np.nan, np.float32)
    dflat = diffuse.reshape(F, npix, 3)
    sflat = specular.reshape(F, npix, 3)
    lo, hi = window_sigmas, max(3.0, 1.5 * window_sigmas)
    min_angle = np.radians(min_angle_deg)
    for p0 in range(0, npix, chunk):
        p1 = min(npix, p0 + chunk)
        M = np.ascontiguousarray(flat[:, p0:p1].transpose(1, 0, 2))  # (P, F, 3)
        sat = sat_flat[:, p0:p1].T
        inside = mask_flat[p0:p1]
        norm2 = (M * M).sum(-1)
        valid = ~sat & (M.sum(-1) > noise_floor) & (norm2 > 0) & inside[:, None]
        # Coordinates orthogonal to K_S and along it; the projected 2x2 scatter.
        x = np.where(valid, M @ e1, 0)
        y = np.where(valid, M @ e2, 0)
        z = np.where(valid, M @ ksn, 0)
        xx, xy, yy = (x * x).sum(1), (x * y).sum(1), (y * y).sum(1)
        sx, sy = x.sum(1), y.sum(1)
        h = 0.5 * (xx - yy)
        r = np.hypot(h, xy)
        l_max = 0.5 * (xx + yy) + r
        with np.errstate(invalid="ignore", divide="ignore"):
            l_min = np.where(l_max > 0, np.maximum((xx * yy - xy * xy) / l_max, 0), 0)
        v0 = np.where(r > 0, np.where(h >= 0, h + r, xy), sx)
        v1 = np.where(r > 0, np.where(h >= 0, xy, r - h), sy)
        flip = v0 * sx + v1 * sy < 0
        v0, v1 = np.where(flip, -v0, v0), np.where(flip, -v1, v1)
        nv = np.hypot(v0, v1)
        with np.errstate(invalid="ignore", divide="ignore"):
            v0, v1 = v0 / nv, v1 / nv
        n0 = valid.sum(1)
        sigma_pre = np.sqrt(l_min / (np.maximum(n0, 3) - 2))
        valid &= sigma_pre[:, None] ** 2 <= 0.01 * norm2
        n = valid.sum(1)
        a = np.where(valid, x * v0[:, None] + y * v1[:, None], 0)
        d = np.where(valid, y * v0[:, None] - x * v1[:, None], 0)
        b = np.where(valid, z, 0)
        sigma = np.sqrt((d * d).sum(1) / (np.maximum(n, 3) - 2))
        norm = np.sqrt(norm2)
        with np.errstate(invalid="ignore", divide="ignore"):
            cos_b = z / norm
            sin_b = np.sqrt(np.maximum(1 - cos_b**2, 0))
            key = -(cos_b + 2 * sigma_pre[:, None] / norm * sin_b)  # lower bound of the angle
        key = np.where(valid, key, -np.inf)
        seed_n = np.minimum(np.clip(np.ceil(0.2 * n), 3, None), n)
        rank = np.argsort(np.argsort(-key, axis=1), axis=1)
        seed = valid & (rank < seed_n[:, None])
        sig = np.maximum(sigma[:, None], 1e-4 * norm)
        hs = hi * sig
        lo_w = np.where(valid & (np.abs(d) <= hs), -lo * sig, np.inf)

        def unit2(p, q):
            nn = np.hypot(p, q)
            with np.errstate(invalid="ignore", divide="ignore"):
                return p / nn, q / nn, nn > 0

        ka, kb, active = unit2((a * seed).sum(1), (b * seed).sum(1))
        for _ in range(40):
            d_in = a * kb[:, None] - b * ka[:, None]
            win = (d_in >= lo_w) & (d_in <= hs)
            na, nb, ok = unit2((a * win).sum(1), (b * win).sum(1))
            ok &= active
            same = (na == ka) & (nb == kb)
            ka, kb = np.where(ok, na, ka), np.where(ok, nb, kb)
            active = ok & ~same
            if not active.any():
                break
        # K_D: the mean of the final window in 3-D.
        d_in = a * kb[:, None] - b * ka[:, None]
        win = (d_in >= lo_w) & (d_in <= hs)
        u = v0[:, None] * e1 + v1[:, None] * e2
        nrm = v0[:, None] * e2 - v1[:, None] * e1
        kd = (
            (a * win).sum(1)[:, None] * u
            + (b * win).sum(1)[:, None] * ksn
            + (d * win).sum(1)[:, None] * nrm
        )
        kd = _normalize(kd)
        cos_a = kd @ ksn
        angle = np.arccos(np.clip(cos_a, -1, 1))
        split = (n > 0) & (angle >= min_angle)
        kd_sum = kd.sum(-1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            kd_out[p0:p1] = np.where((n > 0)[:, None], kd / kd_sum, np.nan)
        # NNLS per sample (EQ33 with g >= 0), then EQ35/EQ36.
        c = cos_a[:, None]
        b0 = (M * kd[:, None]).sum(-1)
        b1 = M @ ksn
        det = 1 - c * c
        with np.errstate(invalid="ignore", divide="ignore"):
            gd = (b0 - c * b1) / det
            gs = (b1 - c * b0) / det
        infeasible = (gd < 0) | (gs < 0)
        bd, bs = np.maximum(b0, 0), np.maximum(b1, 0)
        pick_d = bd >= bs
        gd = np.where(infeasible, np.where(pick_d, bd, 0), gd)
        gs = np.where(infeasible, np.where(pick_d, 0, bs), gs)
        D = gd[..., None] * kd[:, None]
        S = gs[..., None] * ksn
        D = np.where(split[:, None, None], D, M)
        S = np.where(split[:, None, None], S, 0)
        unknown = sat | ~inside[:, None]
        D[unknown] = np.nan
        S[unknown] = np.nan
        dflat[:, p0:p1] = D.transpose(1, 0, 2)
        sflat[:, p0:p1] = S.transpose(1, 0, 2)
    return diffuse, specular, kd_out.reshape(H, W, 3)


def psnr(estimate, truth, select):
    peak = float(truth[select].max())
    err = estimate[select] - truth[select]
    return 10 * np.log10(peak**2 / float(np.mean(err.astype(np.float64) ** 2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1000, help="image side [pixels]")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--repeats", type=int, default=5, help="runs of the Rust kernel and copy")
    ap.add_argument("--numpy-repeats", type=int, default=3)
    args = ap.parse_args()

    t0 = time.perf_counter()
    sc = make_scene(args.size, args.frames)
    stack, sat, mask, ks = sc["frames"], sc["saturated"], sc["mask"], sc["illuminant"]
    F, H, W, _ = stack.shape
    floor = default_noise_floor(stack, mask)
    print(
        f"scene: {F} frames x {H} x {W} ({stack.nbytes / 1e6:.0f} MB), rendered in "
        f"{time.perf_counter() - t0:.1f} s; threads: {os.cpu_count()}"
    )

    # Copy bandwidth: read + write of a buffer the size of the stack.
    target = np.empty_like(stack)

    def copy(target=target):
        np.copyto(target, stack)

    t_copy, c_copy, _ = timed(copy, args.repeats)
    copy_bw = 2 * stack.nbytes / t_copy
    del target

    def rust():
        return _core.separate_stack(stack, ks, mask, sat, noise_floor=floor)

    rust()  # warm up (thread pool)
    t_rust, c_rust, r = timed(rust, args.repeats)
    d_buf, s_buf = np.empty_like(stack), np.empty_like(stack)

    def rust_reused():
        return _core.separate_stack(
            stack, ks, mask, sat, noise_floor=floor, diffuse_out=d_buf, specular_out=s_buf
        )

    rust_reused()  # first touch of the buffers
    t_reuse, c_reuse, r_reuse = timed(rust_reused, args.repeats)
    assert r_reuse["diffuse"] is d_buf
    same = np.array_equal(r_reuse["diffuse"], r["diffuse"], equal_nan=True)
    moved = (
        stack.nbytes
        + sat.nbytes
        + mask.nbytes  # read
        + r["diffuse"].nbytes
        + r["specular"].nbytes  # written
        + sum(
            r[k].nbytes
            for k in ("kd", "confidence", "angle_rad", "residual", "flags", "valid_count")
        )
    )
    rust_bw = moved / t_rust
    reuse_bw = moved / t_reuse
    select = mask[None] & ~sat
    psnr_rust = psnr(r["diffuse"], sc["diffuse"], select)
    del r, r_reuse
    # The per-frame K_S path (illuminant (F, 3)): the light's colour drifts like the sun's
    # and tints the whole frame (body and highlights alike).
    t_lin = np.linspace(-1.0, 1.0, F)
    tint = np.stack([1 + 0.15 * t_lin, np.ones(F), 1 - 0.15 * t_lin], axis=1).astype(np.float32)
    stack_t = stack * tint[:, None, None, :]
    ks_frames = np.ascontiguousarray(ks[None] * tint)
    truth_t = sc["diffuse"] * tint[:, None, None, :]

    def rust_per_frame(model):
        return _core.separate_stack(
            stack_t,
            ks_frames,
            mask,
            sat,
            noise_floor=floor,
            diffuse_out=d_buf,
            specular_out=s_buf,
            per_frame_kd=model,
        )

    pf_repeats = max(1, args.repeats // 2)
    rust_per_frame("tinted")  # warm up
    t_pf, c_pf, r_pf = timed(lambda: rust_per_frame("tinted"), args.repeats)
    psnr_pf = psnr(r_pf["diffuse"], truth_t, select)
    turns = alternating(rust_reused, lambda: rust_per_frame("tinted"), args.repeats)
    t_fix, c_fix, r_fix = timed(lambda: rust_per_frame("fixed"), pf_repeats)
    psnr_fix = psnr(r_fix["diffuse"], truth_t, select)
    del r_pf, r_fix
    stack_t = truth_t = None  # free 576 MB before the NumPy run

    t_np, c_np, (d_np, _, _) = timed(
        lambda: numpy_separate(stack, ks, mask, sat, floor), args.numpy_repeats
    )
    psnr_np = psnr(d_np, sc["diffuse"], select)

    load = os.getloadavg()[0]
    print(f"load average {load:.1f} on {os.cpu_count()} cores (wall-time medians; CPU time in [])")
    print(
        f"copy (np.copyto)      {t_copy * 1e3:8.1f} ms [{c_copy * 1e3:7.1f}]   "
        f"{copy_bw / 1e9:6.2f} GB/s (read+write)"
    )
    print(
        f"rust, fresh outputs   {t_rust * 1e3:8.1f} ms [{c_rust * 1e3:7.1f}]   "
        f"{rust_bw / 1e9:6.2f} GB/s = {100 * rust_bw / copy_bw:5.1f} % of copy   "
        f"diffuse PSNR {psnr_rust:5.2f} dB"
    )
    print(
        f"rust, reused outputs  {t_reuse * 1e3:8.1f} ms [{c_reuse * 1e3:7.1f}]   "
        f"{reuse_bw / 1e9:6.2f} GB/s = {100 * reuse_bw / copy_bw:5.1f} % of copy   "
        f"same result: {same}"
    )
    print(
        f"rust, per-frame K_S   {t_pf * 1e3:8.1f} ms [{c_pf * 1e3:7.1f}]   "
        f"{moved / t_pf / 1e9:6.2f} GB/s = {100 * moved / t_pf / copy_bw:5.1f} % of copy   "
        f"diffuse PSNR {psnr_pf:5.2f} dB (tinted, 8 lanes; reused outputs)"
    )
    print(
        f"rust, per-frame fixed {t_fix * 1e3:8.1f} ms [{c_fix * 1e3:7.1f}]   "
        f"{moved / t_fix / 1e9:6.2f} GB/s = {100 * moved / t_fix / copy_bw:5.1f} % of copy   "
        f"diffuse PSNR {psnr_fix:5.2f} dB (fixed body, scalar path; reused outputs)"
    )
    print(
        f"per-frame speed-up    {t_fix / t_pf:8.1f} x wall, {c_fix / c_pf:.1f} x CPU "
        f"(tinted vs the fixed-body scalar path)"
    )
    (ta, ca), (tb, cb) = turns["a"], turns["b"]
    print(
        f"tinted / constant K_S {tb / ta:8.2f} x wall, {cb / ca:.2f} x CPU "
        f"(reused outputs, runs in turn: {tb * 1e3:.1f} vs {ta * 1e3:.1f} ms)"
    )
    print(
        f"numpy (same math)     {t_np * 1e3:8.1f} ms [{c_np * 1e3:7.1f}]   "
        f"{' ' * 31}diffuse PSNR {psnr_np:5.2f} dB"
    )
    print(
        f"speed-up rust/numpy   {t_np / t_rust:8.1f} x wall, {c_np / c_rust:.1f} x CPU (fresh); "
        f"{t_np / t_reuse:.1f} x wall (reused)   (targets: >= 30 x, >= 40 % of copy)"
    )


if __name__ == "__main__":
    main()
