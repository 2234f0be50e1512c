"""Benchmark of the outdoor pipeline (issue 5): accuracy vs run time, and 1 MP end to end.

Part 1 — synthetic sun paths (equinox and solstice; latitudes 0, 40 and 65 degrees) rendered by
`solargonio.synth.sun_path_scene` with every realism option on (noise, quantisation, sky with
circumsolar and ground bounce, air mass, cast shadows, texture, several body colours, shiny
material), and one coated scene (lat 40 solstice with synth's ``coating``: the glossy coat's
image of the sky and ground and the body's grazing darkening, as a physically based renderer's
plastic has them). For each scene, in one run:

    (d) baseline: plain Lambertian least squares on the raw frames (what a user tries first:
        every frame above 5 % of the pixel's maximum, I = rho n.s, no sky, no separation);
    (a) the thesis method (Sec 6.5: peak of I over the path, two candidates; K_D^sun by
        the brightest-peak rule per body colour; candidates chosen by visibility and the
        whole sequence where decisive, by integrability elsewhere) on what the pipeline's
        normal stage sees (sky-free frames, highlight samples out);
    (a+) the same with (b)'s per-pixel albedo as K_D^sun: the thesis's construction
        without its uniform-albedo assumption (the scenes are textured, 35 % stripes);
    (b) robust least squares with per-frame irradiance (`fit_normals`) on the same, one pass
        (no second sky round);
    (c) the full pipeline `run_outdoor` end to end (sky, illuminant, separation, normals,
        ambiguity, height, mesh; no writing).

Mean angular error [deg] over the object pixels with a normal, coverage, the fraction of
two-fold pixels on the right candidate, and the time of each (median of ``--repeat`` runs).

Part 2 — 24 frames x 1 MP: a timelapse folder (EXR) is written from an upsampled synthetic
scene; then, each in a fresh subprocess, (i) just decoding the frames (`solargonio.io
.read_stack`) and (ii) `solargonio run` end to end with every output written. Reports both times
(median), their ratio (target <= 3) and the peak resident memory of each (ru_maxrss) against the
stack's size (target <= 3x).

Part 3 — skip logic: a Lambertian scene (no highlights) vs the same with highlights: time saved.

``--breakdown`` adds, per scene, the full pipeline's error by pixel category against ground
truth (unique / two-fold, right / wrong candidate, sunlit frames, cast shadows, uncertainty,
highlights, sky left over, object): where the mean's tail comes from.

Part 1b (``--seeds 7,8,9``) — the full pipeline (c) on every part-1 scene once per scene seed
(the seed draws the texture, the body colours and the noise; part 1 uses seed 7): the spread
that one seed's row hides.

Usage: ``python bench/bench_outdoor.py [--size 96] [--repeat 3] [--no-1mp | --only-1mp]
[--breakdown] [--seeds 7,8,9 [--only-seeds]]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np

os.environ.setdefault("SOLARGONIO_NO_PROGRESS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "python"))

from solargonio import synth  # noqa: E402
from solargonio.outdoor import input_from_scene, run_outdoor  # noqa: E402

SCENES = [
    (lat, label, date)
    for lat in (0.0, 40.0, 65.0)
    for label, date in (("equinox", "2026-03-20"), ("solstice", "2026-06-21"))
]


def angular_error_deg(n, truth, sel):
    d = np.clip(np.sum(n[sel] * truth[sel], axis=-1), -1.0, 1.0)
    return np.degrees(np.arccos(d))


def mirror(n, pole):
    """Mirror image of n about the plane with normal ``pole``."""
    return n - 2.0 * (n @ pole)[..., None] * pole


def score(n, scene, pole=None, ambiguous=None):
    truth = scene.normals
    ok = scene.mask & np.all(np.isfinite(n), -1) & np.all(np.isfinite(truth), -1)
    err = angular_error_deg(n, truth, ok)
    out = {
        "mae_deg": float(np.mean(err)) if err.size else float("nan"),
        "median_deg": float(np.median(err)) if err.size else float("nan"),
        "coverage": float(ok.sum() / max(scene.mask.sum(), 1)),
    }
    if pole is not None and ambiguous is not None:
        sel = ok & ambiguous
        if sel.any():
            e_this = angular_error_deg(n, truth, sel)
            e_mirror = angular_error_deg(mirror(n, pole), truth, sel)
            # Pixels whose mirror is nearly the same normal cannot be on a wrong candidate.
            far = angular_error_deg(n, mirror(n, pole), sel) > 5.0
            right = (e_this <= e_mirror) | ~far
            out["right_candidate"] = float(right.mean())
            out["ambiguous_pixels"] = int(sel.sum())
    return out


def baseline_lambertian(frames, sun_cam, mask):
    """Plain per-pixel least squares on the raw luminance (no sky, no separation, no E_f)."""
    lum = frames @ np.array([0.2126, 0.7152, 0.0722], np.float32)  # (F, H, W)
    w = (lum > 0.05 * lum.max(axis=0, keepdims=True)).astype(np.float64)
    S = np.asarray(sun_cam, np.float64)
    A = np.einsum("fhw,fi,fj->hwij", w, S, S)
    b = np.einsum("fhw,fhw,fi->hwi", w, lum, S)
    A += 1e-9 * np.eye(3)
    m = np.linalg.solve(A, b[..., None])[..., 0]
    n = m / np.linalg.norm(m, axis=-1, keepdims=True)
    n[~mask] = np.nan
    return n.astype(np.float32)


def median_time(fn, repeat):
    """Median run time of ``fn()`` over ``repeat`` runs and its last result; (nan, error
    message) when the method gives up on the scene (DegenerateSceneError)."""
    from solargonio.errors import DegenerateSceneError

    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        try:
            out = fn()
        except DegenerateSceneError as err:
            return float("nan"), f"failed: {err}"
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def _thesis_resolved(dlum, sun, mask, valid, irradiance, materials=None, kd_sun=None):
    """(a): the thesis's two candidates per pixel (K_D^sun by the brightest-peak rule per
    body colour), resolved by visibility and the sequence's evidence where decisive, by
    integrability (EQ51-53) elsewhere (`resolve_fit`)."""
    from solargonio.normals import thesis_normals

    pk = thesis_normals(
        dlum, sun, mask=mask, valid=valid, irradiance=irradiance, materials=materials, kd_sun=kd_sun
    )
    ok = mask & np.all(np.isfinite(pk.n1), -1) & np.all(np.isfinite(pk.n2), -1)
    try:
        from solargonio.ambiguity import resolve_fit
    except ImportError:  # the ambiguity stage not installed: n1 unresolved (said in the table)
        n = np.asarray(pk.n1, np.float32).copy()
        n[~ok] = np.nan
        return n
    r = resolve_fit(pk)
    n = np.asarray(r.normals, np.float32).copy()
    n[~ok] = np.nan
    return n


def _lsq(dlum, sun, mask, valid):
    """(b): robust least squares with the per-frame irradiance estimated jointly."""
    from solargonio.normals import fit_normals

    return fit_normals(dlum, sun, irradiance=None, mask=mask, valid=valid)


def _bench_scene(lat, date, size, seed=7, **scene_options):
    """The part-1 scene at ``lat`` on ``date``: every realism option on; ``seed`` draws the
    texture, the body colours and the noise (the geometry is the same for every seed);
    ``scene_options`` override or add `synth.sun_path_scene` options."""
    options = dict(
        n_frames=24,
        texture=True,
        multicolor=True,
        material="shiny",
        sky=True,
        ground_bounce=True,
        cast_shadows=True,
        airmass=True,
        noise=0.005,
    )
    options.update(scene_options)  # e.g. texture=False, coating=...
    return synth.sun_path_scene(
        latitude_deg=lat, longitude_deg=0.0, date=date, size=(size, size), seed=seed, **options
    )


def _one_scene(lat, label, date, size, repeat, objects_alone=False, **scene_options):
    scene = _bench_scene(lat, date, size, **scene_options)
    inp = input_from_scene(scene)
    mask = scene.mask
    t_d, n_d = median_time(partial(baseline_lambertian, inp.frames, inp.sun_cam, mask), repeat)
    t_c, res = median_time(partial(run_outdoor, inp, mesh="grid"), repeat)
    pole = res.geometry.pole
    amb = res.fit.ambiguous if res.fit is not None else None
    # (a) and (b) see what the pipeline's normal stage sees: the sky-free frames without the
    # samples the separation calls highlights (and without clipped ones).
    dlum = res.frames_no_sky @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    valid = res.fit_valid
    sun = res.sun_cam.astype(np.float32)
    from solargonio.normals import material_labels

    t_a, n_a = median_time(
        lambda: _thesis_resolved(
            dlum,
            sun,
            mask,
            valid,
            res.irradiance,
            materials=material_labels(res.frames_no_sky, mask, valid),
        ),
        repeat,
    )
    t_b, fit_b = median_time(partial(_lsq, dlum, sun, mask, valid), repeat)
    # (a+): the same peak construction with the per-pixel albedo of (b) as K_D^sun: what the
    # thesis method gives when its uniform-albedo assumption (Sec 6.5) is lifted.
    kd_map = (
        np.asarray(fit_b.albedo, np.float32) * np.mean(fit_b.irradiance) / np.mean(res.irradiance)
    )
    kd_map = np.where(np.isfinite(kd_map), kd_map, np.nan).astype(np.float32)
    t_a2, n_a2 = median_time(
        partial(_thesis_resolved, dlum, sun, mask, valid, res.irradiance, kd_sun=kd_map), repeat
    )
    rows = []
    if isinstance(n_a, str):
        print(f"  (a) on lat {lat:g} {label}: {n_a}", file=sys.stderr)
        n_a = np.full(mask.shape + (3,), np.nan, np.float32)
    for name, t, n, am in (
        ("(d) baseline Lambertian LSQ, raw frames", t_d, n_d, None),
        ("(a) thesis peak method + integrability", t_a, n_a, np.ones(mask.shape, bool)),
        ("(a+) thesis, K_D^sun = (b)'s albedo map", t_a2, n_a2, np.ones(mask.shape, bool)),
        ("(b) robust LSQ + per-frame irradiance", t_b, np.asarray(fit_b.normals), fit_b.ambiguous),
        ("(c) full pipeline", t_c, res.normals, amb),
    ):
        rows.append(
            {
                "scene": f"lat {lat:g} {label}",
                "method": name,
                "time_s": t,
                **score(n, scene, pole, am),
                "sky_model": res.report["statistics"]["sky_model"]
                if name.startswith("(c)")
                else "",
                "condition": res.geometry.condition,
            }
        )
    rows[-1]["breakdown"] = breakdown(res, scene)
    if objects_alone:
        rows += _ground_in_mask_rows(scene, inp, res, lat, label, repeat)
    return rows


def _ground_in_mask_rows(scene, inp, res, lat, label, repeat):
    """The objects' normals with the ground in the mask (the scene's mask, as an automatic mask
    takes it in) and with the objects' mask alone: what the ground does to the shared
    estimates (on the Mitsuba renders objects 10.6 vs 16.4 deg at lat 40 solstice;
    bench/pbr/RESULTS.md). The ground is the scene's last primitive."""
    objects = scene.mask & (scene.object_id != scene.object_id.max())
    alone = dataclasses.replace(inp, mask=objects)
    t_o, res_o = median_time(partial(run_outdoor, alone, mesh="grid"), repeat)
    scored = dataclasses.replace(scene, mask=objects)
    rows = []
    for name, t, r in (
        ("(c) objects, the ground in the mask", float("nan"), res),
        ("(c) objects, the objects' mask", t_o, res_o),
    ):
        rows.append(
            {
                "scene": f"lat {lat:g} {label}",
                "method": name,
                "time_s": t,
                **score(r.normals, scored),
                "sky_model": r.report["statistics"]["sky_model"],
                "condition": r.geometry.condition,
            }
        )
    return rows


def circumsolar(scene, aerosol_depth=0.10):
    """The circumsolar part of ``scene.ambient`` (F, H, W, 3) of a `sun_path_scene`.

    The renderer shades the circumsolar sky like the sun (same direction, same cast shadows,
    irradiance ``circumsolar_h / sin(elevation)`` per band), so it is the direct component
    (diffuse + specular) times ``circumsolar_h / (sin(el) beam)`` per frame and band, from
    `synth.atmosphere` at the scene's sun elevations (the bench renders with the default
    aerosol depth).
    """
    el = np.degrees(np.arcsin(np.clip(scene.sun_enu[:, 2], -1.0, 1.0)))
    atm = synth.atmosphere(el, scene.site[2], aerosol_depth)
    sin_el = np.clip(np.sin(np.radians(el)), 1e-3, None)[:, None]
    ratio = np.where(
        atm["beam"] > 0, atm["circumsolar_h"] / (sin_el * np.maximum(atm["beam"], 1e-12)), 0.0
    )
    return (scene.diffuse + scene.specular) * ratio[:, None, None, :].astype(np.float32)


def breakdown(res, scene):
    """Where the full pipeline's error comes from, by pixel category, with ground truth.

    Rows: (name, pixels, share of the scored pixels, MAE, share of the summed error).
    Categories: unique vs two-fold (the fit's verdict); right vs wrong candidate (the
    mirror about the path plane is closer to the truth by > 2 deg); truly sunlit frames
    (``scene.shadow``); near a cast-shadow boundary (the truth has >= 1 cast frame); the
    fit's uncertainty; highlight pixels (rendered specular > 20 % of the direct diffuse
    at some lit frame); the sky left in the sky-free frames, or at the equinox in what the
    equinox stage's own per-pixel sky leaves of the frames (its day sum over the direct
    diffuse's, from the rendered ambient less its circumsolar part, which is shadowed with
    the sun and taken by the fit's E_f); the object.
    """
    from solargonio.normals import FitFlag

    luma = np.array([0.2126, 0.7152, 0.0722], np.float32)
    n, truth, mask = res.normals, scene.normals, scene.mask
    ok = mask & np.all(np.isfinite(n), -1) & np.all(np.isfinite(truth), -1)
    err = np.full(mask.shape, np.nan)
    err[ok] = angular_error_deg(n, truth, ok)
    pole = res.geometry.pole
    e_mirror = np.full(mask.shape, np.nan)
    e_mirror[ok] = angular_error_deg(mirror(n, pole), truth, ok)
    fit = res.fit
    amb = np.asarray(fit.ambiguous, bool)
    ns = np.einsum("fk,hwk->fhw", res.sun_cam, np.nan_to_num(truth))
    sunlit = ((ns > 0) & ~scene.shadow).sum(axis=0)
    cast = ((ns > 0) & scene.shadow).any(axis=0)
    unc = np.asarray(fit.uncertainty_deg)
    direct = scene.diffuse @ luma
    spec = scene.specular @ luma
    highlight = ((spec > 0.2 * np.maximum(direct, 1e-6)) & (direct > 0)).any(axis=0)
    # The rendered ambient holds the circumsolar sky, which is shadowed with the sun and
    # belongs to its irradiance (the fit's E_f takes it): not sky left over.
    removed = (scene.frames - res.frames_no_sky) @ luma
    albedo_stage = res.stage("albedo")
    if albedo_stage is not None and albedo_stage.status == "run":
        # Near a great circle the normals come from the equinox stage's in-plane fit of the
        # frames *with* their sky, which takes its own sky c g_f per pixel (res.sky holds its
        # day mean c mean(g)): that is the sky the normals saw, not the sky stage's.
        g = np.asarray(albedo_stage.stats["sky_profile"], np.float64)
        day = np.nan_to_num(res.sky @ luma)
        removed = day[None] * (g / max(float(g.mean()), 1e-12))[:, None, None]
    left = (scene.ambient - circumsolar(scene)) @ luma - removed
    left_ratio = left.sum(axis=0) / np.maximum(direct.sum(axis=0), 1e-6)
    total = np.nansum(err[ok])
    cats = [
        ("all", ok),
        ("unique (fit)", ~amb),
        ("two-fold (fit)", amb),
        ("wrong candidate (mirror closer by > 2 deg)", e_mirror + 2 < err),
        ("sunlit frames < 6", sunlit < 6),
        ("sunlit frames 6-11", (sunlit >= 6) & (sunlit < 12)),
        ("sunlit frames >= 12", sunlit >= 12),
        ("cast shadow in some frame", cast),
        ("no cast shadow", ~cast),
        ("fit uncertainty < 3 deg", unc < 3),
        ("fit uncertainty 3-10 deg", (unc >= 3) & (unc < 10)),
        ("fit uncertainty >= 10 deg", unc >= 10),
        ("fit rejected a bright outlier", (fit.flags & FitFlag.BRIGHT_OUTLIER) != 0),
        ("highlight pixel (specular > 20 % direct)", highlight),
        ("sky left over > +10 % of direct", left_ratio > 0.1),
        ("sky over-subtracted < -10 % of direct", left_ratio < -0.1),
        ("sky left within +-10 %", np.abs(left_ratio) <= 0.1),
    ]
    for o in np.unique(scene.object_id[mask]):
        cats.append((f"object {o}", scene.object_id == o))
    out = []
    for name, sel in cats:
        sel = sel & ok
        k = int(sel.sum())
        mae = float(np.nanmean(err[sel])) if k else float("nan")
        out.append((name, k, k / max(ok.sum(), 1), mae, float(np.nansum(err[sel])) / total))
    return out


# The coated scene: lat 40 solstice with the objects' dielectrics as a glossy coating over
# the body (synth ``coating``: the coat mirrors the sky and ground, Fresnel-weighted and
# blurred, and darkens the body at grazing angles), as Mitsuba's roughplastic renders them
# (bench/pbr/RESULTS.md): the renderer gap, every run. The sun's highlight stays EQ27's and
# the ground keeps its own (uncoated) gloss, as in the other rows.
COATED_SCENE = (40.0, "solstice+coat", "2026-06-21")
COATED_OPTIONS = dict(coating=True)


def part1(size, repeat):
    rows = []
    for lat, label, date in SCENES:
        rows += _one_scene(lat, label, date, size, repeat)
        print(f"  done lat {lat:g} {label}", file=sys.stderr)
    lat, label, date = COATED_SCENE
    rows += _one_scene(lat, label, date, size, repeat, objects_alone=True, **COATED_OPTIONS)
    print(f"  done lat {lat:g} {label}", file=sys.stderr)
    return rows


def height_rms_px(height, truth) -> float:
    """RMS of the height map against the true height [px] over the pixels known in both,
    after the one free offset (the median difference); NaN without a height map."""
    if height is None:
        return float("nan")
    h, t = np.asarray(height, float), np.asarray(truth, float)
    ok = np.isfinite(h) & np.isfinite(t)
    if not ok.any():
        return float("nan")
    d = h[ok] - t[ok]
    return float(np.sqrt(np.mean((d - np.median(d)) ** 2)))


def seed_spread(size, seeds):
    """The full pipeline (c) on every part-1 scene once per scene seed: how much of a row of
    part 1 (seed 7) is that seed's texture, colours and noise. Returns rows of (scene, per-seed
    scores, mean MAE, worst MAE)."""
    scenes = [(lat, label, date, {}) for lat, label, date in SCENES]
    scenes.append((*COATED_SCENE, COATED_OPTIONS))
    rows = []
    for lat, label, date, options in scenes:
        per_seed = []
        for seed in seeds:
            scene = _bench_scene(lat, date, size, seed=seed, **options)
            res = run_outdoor(input_from_scene(scene), mesh="none")
            amb = res.fit.ambiguous if res.fit is not None else None
            per_seed.append(score(res.normals, scene, res.geometry.pole, amb))
            per_seed[-1]["height_rms_px"] = height_rms_px(res.height, scene.height)
        maes = [r["mae_deg"] for r in per_seed]
        rows.append((f"lat {lat:g} {label}", per_seed, float(np.mean(maes)), float(np.max(maes))))
        print(f"  done seeds, lat {lat:g} {label}", file=sys.stderr)
    return rows


def _print_seed_spread(size, seeds):
    print(f"\n# Part 1b: the full pipeline (c) over scene seeds {seeds} (texture, colours, noise)")
    print(
        f"{'scene':28s} "
        + " ".join(f"{'seed ' + str(s):>24s}" for s in seeds)
        + "  mean MAE  worst"
    )
    rows = seed_spread(size, seeds)
    for name, per_seed, mean, worst in rows:
        cells = []
        for r in per_seed:
            right = r.get("right_candidate")
            rt = "" if right is None else f" r{right:.3f}"
            cells.append(f"{r['mae_deg']:5.2f}/{r['coverage']:.3f}{rt}".rjust(24))
        print(f"{name:28s} " + " ".join(cells) + f"  {mean:8.2f}  {worst:5.2f}")
    print("(cells: MAE deg / coverage, r = fraction of two-fold pixels on the right candidate)")
    print(
        f"\n{'height rms [px] vs truth':28s} "
        + " ".join(f"{'seed ' + str(s):>8s}" for s in seeds)
        + "      mean"
    )
    for name, per_seed, _, _ in rows:
        hs = [r["height_rms_px"] for r in per_seed]
        print(f"{name:28s} " + " ".join(f"{h:8.1f}" for h in hs) + f"  {np.nanmean(hs):8.1f}")
    print("(the height map against the true height after its one free offset; relief ~150-220 px)")


def _child(mode: str, *args: str) -> None:
    """Run in a fresh process: print seconds, peak RSS [bytes] and one more number."""
    if mode == "decode":
        from solargonio.io import list_frames, read_stack

        t = time.perf_counter()
        st = read_stack(list_frames(args[0]))
        t = time.perf_counter() - t
        extra = st.frames.nbytes
    elif mode == "run":
        from solargonio.cli import main as cli_main

        t = time.perf_counter()
        with open(os.devnull, "w") as null:
            old, sys.stdout = sys.stdout, null
            try:
                extra = cli_main(["run", args[0], "--out", args[1], "--json"])
            finally:
                sys.stdout = old
        t = time.perf_counter() - t
    else:  # "idle": the interpreter with the package imported
        import solargonio.io  # noqa: F401
        import solargonio.outdoor  # noqa: F401

        t, extra = 0.0, 0
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print(f"RESULT {t} {_peak_rss_bytes()} {extra} {ru.ru_utime + ru.ru_stime}")


def _peak_rss_bytes() -> int:
    """Peak resident memory of this process [bytes]: VmHWM on Linux (ru_maxrss survives
    execve, so a child of this big bench process would report at least the parent's size)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _spawn(mode: str, *args) -> tuple[float, int, int, float]:
    res = subprocess.run(
        [sys.executable, __file__, "--child", mode, *map(str, args)],
        capture_output=True,
        text=True,
        env=dict(os.environ, SOLARGONIO_NO_PROGRESS="1"),
    )
    line = [ln for ln in res.stdout.splitlines() if ln.startswith("RESULT")]
    if not line:
        raise RuntimeError(res.stderr[-3000:])
    _, t, rss, extra, cpu = line[-1].split()
    return float(t), int(rss), int(extra), float(cpu)


def part2(repeat):
    base = synth.sun_path_scene(
        latitude_deg=40.0,
        longitude_deg=0.0,
        date="2026-06-21",
        n_frames=24,
        size=(256, 256),
        texture=True,
        multicolor=True,
        material="shiny",
        noise=0.005,
        seed=3,
    )
    k = 4  # 256 -> 1024: 24 frames x 1 MP (the render is the slow part; timing needs only size)

    def up(a):  # (..., H, W) or (H, W, 3) / (F, H, W, 3): repeat the two image axes
        ax = (0, 1) if a.ndim == 2 or (a.ndim == 3 and a.shape[-1] == 3) else (1, 2)
        return np.repeat(np.repeat(a, k, axis=ax[0]), k, axis=ax[1])

    big = dataclasses.replace(
        base, frames=up(base.frames), saturated=up(base.saturated), mask=up(base.mask)
    )
    with tempfile.TemporaryDirectory() as tmp:
        folder = synth.write_timelapse_folder(big, Path(tmp) / "tl", fmt="exr")
        del base, big  # the children's memory is what is measured, not this process's
        dec = [_spawn("decode", folder) for _ in range(repeat)]
        runs = [_spawn("run", folder, Path(tmp) / f"out{i}") for i in range(repeat)]
        report0 = json.loads((Path(tmp) / "out0" / "report.json").read_text())
        stage_s = report0["timings_s"]
        stage_peak_mb = report0.get("peak_rss_mb", {})
        base_rss = _spawn("idle")[1]
    t_dec = statistics.median(d[0] for d in dec)
    nbytes = dec[0][2]
    t_run = statistics.median(r[0] for r in runs)
    rss_run = max(r[1] for r in runs)
    return {
        "frames x size": "24 x 1024 x 1024",
        "stack_MB": nbytes / 2**20,
        "decode_s (median)": t_dec,
        "run_s (median, all outputs written)": t_run,
        "run / decode": t_run / t_dec,
        # the child process's CPU seconds (all threads; the machine is shared, so wall times
        # move with the load far more than these)
        "decode_cpu_s (median)": statistics.median(d[3] for d in dec),
        "run_cpu_s (median)": statistics.median(r[3] for r in runs),
        "decode_peak_MB": max(d[1] for d in dec) / 2**20,
        "run_peak_MB": rss_run / 2**20,
        "interpreter_MB": base_rss / 2**20,
        "run_peak / stack": rss_run / nbytes,
        "(run_peak - interpreter) / stack": (rss_run - base_rss) / nbytes,
        "exit_codes": [r[2] for r in runs],
        "stage_s": stage_s,
        "stage_peak_rss_MB (process peak so far, run 0)": stage_peak_mb,
        "load_average_1min": os.getloadavg()[0],
    }


def part3(size, repeat):
    out = {}
    for mat in ("lambertian", "shiny"):
        scene = synth.sun_path_scene(
            latitude_deg=40.0,
            longitude_deg=0.0,
            date="2026-06-21",
            n_frames=24,
            size=(size, size),
            texture=True,
            material=mat,
            noise=0.005,
            seed=5,
        )
        inp = input_from_scene(scene)
        if mat == "lambertian":
            # The synthetic surroundings keep some gloss even with a Lambertian object, so the
            # highlight-free scene takes the rendered specular component out of the frames
            # (noise, sky and shadows kept), as tests/test_outdoor.py does.
            exposure = np.ones(len(inp.frames)) if scene.exposure is None else scene.exposure
            spec = scene.specular * np.asarray(exposure)[:, None, None, None]
            inp.frames = (inp.frames - spec).astype(np.float32)
        t, res = median_time(lambda inp=inp: run_outdoor(inp, mesh="none"), repeat)
        out[mat] = {
            "time_s": t,
            "skipped": {s.name: s.reason for s in res.stages if s.status == "skipped"},
            "stage_s": {s.name: s.seconds for s in res.stages},
            "mae_deg": score(res.normals, scene)["mae_deg"],
        }
    return out


def _print_part2(repeat):
    print("\n# Part 2: 24 frames x 1 MP end to end (solargonio run, all outputs written)")
    p2 = part2(max(1, min(repeat, 2)))
    for k, v in p2.items():
        print(f"{k:40s} {v if not isinstance(v, float) else round(v, 3)}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=96, help="image size of part 1 [pixels]")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-1mp", action="store_true", help="skip part 2")
    ap.add_argument("--only-1mp", action="store_true", help="run part 2 alone")
    ap.add_argument(
        "--breakdown", action="store_true", help="error of (c) by pixel category (part 1)"
    )
    ap.add_argument(
        "--seeds",
        default="",
        help="comma-separated scene seeds: adds part 1b, the full pipeline once per seed "
        "(e.g. 7,8,9; part 1 uses seed 7)",
    )
    ap.add_argument("--only-seeds", action="store_true", help="run part 1b alone (needs --seeds)")
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(*args.child)
        return

    import importlib.util

    seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
    if args.only_1mp:
        _print_part2(args.repeat)
        return
    if args.only_seeds:
        if not seeds:
            ap.error("--only-seeds needs --seeds, e.g. --seeds 7,8,9")
        _print_seed_spread(args.size, seeds)
        return
    print(f"# Part 1: accuracy vs time, {args.size}x{args.size}, 24 frames, all realism on")
    if importlib.util.find_spec("solargonio.ambiguity") is None:
        print(
            "# (solargonio.ambiguity not installed: two-fold pixels are NOT resolved in (a), (c))"
        )
    rows = part1(args.size, args.repeat)
    hdr = f"{'scene':22s} {'method':42s} {'time s':>8s} {'MAE deg':>8s} {'median':>7s} {'cover':>6s} {'right':>6s} {'sky':>12s}"
    print(hdr)
    for r in rows:
        right = r.get("right_candidate")
        print(
            f"{r['scene']:22s} {r['method']:42s} {r['time_s']:8.3f} {r['mae_deg']:8.2f} "
            f"{r['median_deg']:7.2f} {r['coverage']:6.3f} "
            f"{'' if right is None else f'{right:6.3f}':>6s} {r['sky_model']:>12s}"
        )
    if args.breakdown:
        for r in rows:
            if "breakdown" not in r:
                continue
            print(f"\n# (c) error by pixel category, {r['scene']} (ground truth)")
            print(f"{'category':44s} {'pixels':>7s} {'share':>6s} {'MAE':>7s} {'of error':>8s}")
            for name, k, share, mae, contrib in r["breakdown"]:
                print(f"{name:44s} {k:7d} {share:6.3f} {mae:7.2f} {contrib:8.3f}")
    if seeds:
        _print_seed_spread(args.size, seeds)
    print("\n# Part 3: skip logic (time saved when a scene needs less)")
    p3 = part3(args.size, args.repeat)
    for k, v in p3.items():
        print(f"{k:12s} {v['time_s']:.3f} s  MAE {v['mae_deg']:.2f} deg  skipped: {v['skipped']}")
    # The end-to-end difference is within the machine's noise when the skipped stage is cheap,
    # so the saving is also given as the shiny run's own time in the stages the other skipped.
    skipped_only = set(p3["lambertian"]["skipped"]) - set(p3["shiny"]["skipped"])
    in_stages = sum(p3["shiny"]["stage_s"][name] for name in skipped_only)
    print(
        f"time saved by skipping: {p3['shiny']['time_s'] - p3['lambertian']['time_s']:.3f} s "
        f"end to end ({100 * (1 - p3['lambertian']['time_s'] / p3['shiny']['time_s']):.0f} %); "
        f"the shiny run spent {in_stages:.3f} s in the skipped stage(s) {sorted(skipped_only)} "
        f"({100 * in_stages / p3['shiny']['time_s']:.0f} % of its time)"
    )
    if not args.no_1mp:
        _print_part2(args.repeat)
    print(
        f"\n(peak RSS of this process {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB)"
    )


if __name__ == "__main__":
    main()
