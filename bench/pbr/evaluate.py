"""Evaluate solargonio's outdoor stages on the Mitsuba timelapses (and on synth's equivalents).

For each folder written by ``render_outdoor.py`` this prints one table row per method:

* ``outdoor``      `solargonio.outdoor.run_outdoor` (the full pipeline), given the object mask;
* ``fit_normals``  `solargonio.normals.fit_normals` on the raw luminance (when importable);
* ``lambert-raw``  the baseline a user tries first: per-pixel Lambertian least squares on the
  raw frames' luminance, frames above 2 % of the pixel's maximum and unsaturated;
* ``lambert-iter`` the same with iterative attached/cast-shadow rejection;

and the *oracle ladder*, which isolates each physical effect the pipeline's model leaves out:
Lambertian least squares with the true lit frames (true normal, true cast shadows) and the true
per-frame sun irradiance, fed successively with

1. ``sun_direct``  the sun's direct light on the body reflection only (no sky, no bounce, no
   highlight, no noise): what is left is the roughplastic body's departure from Lambert
   (Fresnel transmission in and out of the coating) and the sun's colour drift;
2. ``+bounce``     ... plus sun light bounced by the ground and the other objects;
3. ``+sky``        ... plus the sky (the whole specular-free render);
4. ``+specular``   the full noiseless render (the GGX highlights);
5. ``+sensor``     the frames as written (noise, 12 bits, clipping);
6. ``-irradiance`` as 5 with a constant sun irradiance (what ignoring the air-mass drift costs).

Columns: mean / median / 90th-percentile angular error [deg] over the ground-truth mask and the
coverage (finite normals / mask pixels). Separation: PSNR [dB] of `solargonio.separate`'s diffuse
(and of the pipeline's diffuse + sky) against the specular-free render, peak = saturation (1.0),
over the mask.

Run::

    python bench/pbr/evaluate.py /tmp/pbr/lat40_solstice /tmp/pbr/lat40_equinox [--synth]

``--synth`` also renders `solargonio.synth.sun_path_scene` at the same site, day, camera and
frame count and evaluates it the same way, so the gap between the two renderers is visible;
``--synth-coated`` the same with synth's glossy coating (the coat's image of sky and ground, the
body's grazing darkening); ``--skip-render`` evaluates only the synth equivalents.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT / "python") not in sys.path:
    sys.path.append(str(ROOT / "python"))  # after PYTHONPATH: a worktree's package may be tried

LUMA = np.array([0.2126, 0.7152, 0.0722])


def _optional(module: str):
    try:
        return importlib.import_module(module)
    except Exception:  # noqa: BLE001 - an area not landed yet
        return None


# --------------------------------------------------------------------------- metrics


def angular_error(est, gt, mask) -> dict:
    """Angular error statistics [deg] of unit normals ``est`` vs ``gt`` over ``mask``."""
    est = np.asarray(est, np.float64)
    gt = np.asarray(gt, np.float64)
    e, g = est[mask], gt[mask]
    ok = np.all(np.isfinite(e), -1) & np.all(np.isfinite(g), -1)
    if not ok.any():
        return {"mean": np.nan, "median": np.nan, "p90": np.nan, "coverage": 0.0, "n": 0}
    en = e[ok] / np.linalg.norm(e[ok], axis=-1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.sum(en * g[ok], -1), -1, 1)))
    return {"mean": float(ang.mean()), "median": float(np.median(ang)),
            "p90": float(np.percentile(ang, 90)), "coverage": float(ok.mean()),
            "n": int(ok.sum()), "errors": ang}  # fmt: skip


def psnr(est, ref, mask, peak: float = 1.0) -> float:
    """PSNR [dB] of (F, H, W, 3) ``est`` vs ``ref`` over the (H, W) mask, peak ``peak``."""
    e = np.asarray(est, np.float64)[:, mask]
    r = np.asarray(ref, np.float64)[:, mask]
    ok = np.isfinite(e)
    mse = float(np.mean((e[ok] - r[ok]) ** 2))
    return float(10 * np.log10(peak**2 / mse)) if mse > 0 else float("inf")


# --------------------------------------------------------------------------- baselines


def clear_sky_ratio(elevation_deg) -> np.ndarray:
    """Clear-sky DHI/DNI per frame from pvlib's simplified Solis model (no ground truth)."""
    import pvlib

    el = np.clip(np.asarray(elevation_deg, float), 1.0, 90.0)
    cs = pvlib.clearsky.simplified_solis(el)
    return np.asarray(cs["dhi"], float) / np.maximum(np.asarray(cs["dni"], float), 1e-6)


def lambertian_ls(intensity, sun, weights, irradiance=None, oracle_normals=None):
    """Per-pixel Lambertian least squares ``I_f / E_f = b . s_f`` (b = albedo * n).

    intensity (F, H, W); sun (F, 3) unit, camera frame; weights (F, H, W) bool (frames used);
    irradiance (F,) or None (constant). Returns normals (H, W, 3) (NaN with < 3 frames or a
    singular system) and albedo (H, W).

    ``oracle_normals`` (H, W, 3): for the oracle ladder only. Where the frames' sun directions
    are (nearly) coplanar (an equinox day: the system has rank 2), b's component along the
    null direction is unknown; it is completed from the true normal's share of the fitted
    in-plane part (albedo known) and the sign closer to the truth (ambiguity resolved).
    """
    f, h, w = intensity.shape
    e = np.ones(f) if irradiance is None else np.asarray(irradiance, float)
    y = np.where(weights, intensity / e[:, None, None], 0.0).reshape(f, -1)
    wt = weights.reshape(f, -1).astype(np.float64)
    a = np.einsum("fp,fi,fj->pij", wt, sun, sun)
    rhs = np.einsum("fp,fi->pi", y, sun)
    enough = wt.sum(0) >= 3
    good = enough & (np.linalg.cond(a) < 1e6)
    b = np.full((h * w, 3), np.nan)
    b[good] = np.linalg.solve(a[good], rhs[good][..., None])[..., 0]
    if oracle_normals is not None:
        rank2 = enough & ~good
        if rank2.any():
            vals, vecs = np.linalg.eigh(a[rank2])  # ascending: vecs[..., 0] spans the null
            u3 = vecs[..., :, 0]
            inv = np.where(vals[:, 1:] > 1e-9 * vals[:, 2:3], 1.0 / np.maximum(vals[:, 1:],
                           1e-30), 0.0)  # fmt: skip
            proj = np.einsum("pij,pj->pi", vecs[..., :, 1:].transpose(0, 2, 1), rhs[rank2])
            b2 = np.einsum("pij,pj->pi", vecs[..., :, 1:], proj * inv)
            n_true = np.nan_to_num(oracle_normals.reshape(-1, 3)[rank2])
            n_in = n_true - np.sum(n_true * u3, -1, keepdims=True) * u3
            rho = np.sum(b2 * n_in, -1) / np.maximum(np.sum(n_in * n_in, -1), 1e-9)
            t = np.sqrt(np.clip(rho**2 - np.sum(b2 * b2, -1), 0, None))
            sign = np.sign(np.sum(n_true * u3, -1))
            b[rank2] = b2 + (sign * t)[:, None] * u3
    rho = np.linalg.norm(b, axis=-1)
    n = b / rho[:, None]
    return n.reshape(h, w, 3), rho.reshape(h, w)


def lambert_raw(frames, saturated, sun, mask):
    """The baseline a user tries first: all frames above 2 % of the pixel's max, unsaturated."""
    lum = frames @ LUMA
    wts = (~saturated) & (lum > 0.02 * lum.max(0, keepdims=True)) & mask[None]
    return lambertian_ls(lum, sun, wts)[0]


def lambert_iter(frames, saturated, sun, mask, irradiance=None, iters=4):
    """Lambertian LS with iterative attached-shadow (b.s <= 0) and cast-shadow / highlight
    rejection (observation below 50 % or above 150 % of the prediction)."""
    lum = frames @ LUMA
    wts = (~saturated) & (lum > 0.02 * lum.max(0, keepdims=True)) & mask[None]
    for _ in range(iters):
        n, rho = lambertian_ls(lum, sun, wts, irradiance)
        e = np.ones(len(sun)) if irradiance is None else irradiance
        pred = np.einsum("hwk,fk->fhw", n * rho[..., None], sun) * e[:, None, None]
        with np.errstate(invalid="ignore"):
            wts = (~saturated) & mask[None] & (pred > 0.05 * np.nanmax(pred, 0)) \
                & (lum > 0.5 * pred) & (lum < 1.5 * pred)  # fmt: skip
    return lambertian_ls(lum, sun, wts, irradiance)[0]


def oracle_ladder(gt, frames, saturated, sun_cam, mask) -> dict:
    """Lambertian LS with the true lit frames and true irradiance on successively fuller light."""
    n_true = gt["normals"]
    sun_rgb = gt["sun_rgb"]
    e_sun = sun_rgb @ LUMA
    cos = np.einsum("hwk,fk->fhw", np.nan_to_num(n_true), sun_cam)
    lit = (cos > 0.05) & mask[None]
    out = {}
    if "shadow" in gt:  # synth: attached or cast shadow of the sun, exactly
        lit &= ~gt["shadow"]
    if "pass_sun_direct" in gt:
        direct = gt["pass_sun_direct"].astype(np.float64) @ LUMA
        if "shadow" not in gt:
            # cast shadow: the direct sun delivers < 30 % of its unshadowed value
            alb = gt["albedo"].astype(np.float64) @ LUMA
            unshadowed = alb[None] * e_sun[:, None, None] * np.clip(cos, 0, None) / np.pi
            lit &= direct > 0.3 * unshadowed
        out["sun_direct"] = lambertian_ls(direct, sun_cam, lit, e_sun, n_true)[0]
    if "pass_sun_diffuse" in gt:
        sun_diffuse = gt["pass_sun_diffuse"].astype(np.float64) @ LUMA
        out["+bounce"] = lambertian_ls(sun_diffuse, sun_cam, lit, e_sun, n_true)[0]
    diffuse = gt["pass_diffuse"].astype(np.float64) @ LUMA
    out["+sky"] = lambertian_ls(diffuse, sun_cam, lit, e_sun, n_true)[0]
    if "pass_full" in gt:
        full = gt["pass_full"].astype(np.float64) @ LUMA
        out["+specular"] = lambertian_ls(full, sun_cam, lit & ~saturated, e_sun, n_true)[0]
    lum = frames.astype(np.float64) @ LUMA
    out["+sensor"] = lambertian_ls(lum, sun_cam, lit & ~saturated, e_sun, n_true)[0]
    out["-irradiance"] = lambertian_ls(lum, sun_cam, lit & ~saturated, None, n_true)[0]
    return out


def component_budget(gt, mask) -> dict:
    """Where the specular-free light on the object comes from, on sunlit samples (true normal
    facing the sun, not in cast shadow) and on shadowed ones, and how far the body
    reflection of the direct sun departs from Lambert."""
    if "pass_sun_diffuse" not in gt:
        return {}
    lum = lambda k: gt[k].astype(np.float64) @ LUMA  # noqa: E731
    direct, sun_diff, diff = lum("pass_sun_direct"), lum("pass_sun_diffuse"), lum("pass_diffuse")
    n = np.nan_to_num(gt["normals"])
    cos = np.einsum("hwk,fk->fhw", n, gt["sun_cam"])
    alb = gt["albedo"].astype(np.float64) @ LUMA
    pred = alb[None] * (gt["sun_rgb"] @ LUMA)[:, None, None] * np.clip(cos, 0, None) / np.pi
    sunlit = mask[None] & (cos > 0.05) & (direct > 0.3 * pred)
    shadow = mask[None] & ~sunlit
    out = {}
    for name, m in (("sunlit", sunlit), ("shadowed", shadow)):
        tot = diff[m].sum()
        out[name] = {"direct": float(direct[m].sum() / tot),
                     "bounce": float((sun_diff - direct)[m].sum() / tot),
                     "sky": float((diff - sun_diff)[m].sum() / tot), "samples": int(m.sum())}  # fmt: skip
    # per-frame sky on sunlit samples relative to the day mean: the sky is not constant
    sky = diff - sun_diff
    per_frame = np.array([sky[f][sunlit[f] | shadow[f]].mean() for f in range(len(sky))])
    out["sky_per_frame_rel"] = np.round(per_frame / per_frame.mean(), 3).tolist()
    ok = mask[None] & (cos > 0.1) & (direct > 0.3 * pred)
    ratio = direct[ok] / pred[ok]
    c = cos[ok]
    bins = [(0.1, 0.3), (0.3, 0.6), (0.6, 0.85), (0.85, 1.01)]
    out["direct_over_lambert_median"] = float(np.median(ratio))
    out["direct_over_lambert_by_cos"] = {
        f"{a:.2f}-{b:.2f}": round(float(np.median(ratio[(c >= a) & (c < b)])), 3)
        for a, b in bins if ((c >= a) & (c < b)).any()
    }  # fmt: skip
    return out


def coat_budget(gt, mask, view, up_cam) -> dict:
    """The glossy coat's share and its image of the environment (full - specular-free pass).

    On the shadow samples (true normal away from the sun or no direct light) the coat shows
    only its image of the sky and ground: its ratio to the sky's horizontal irradiance
    (estimated from the body's sky on upward pixels: specular-free minus sun+bounce pass, per
    albedo and (1 + n.up) / 2; reads ~15 % low, the body being ~0.85 of Lambert at normal view)
    by cos(theta_r) and by whether the mirror direction r = reflect(-v, n) is above the
    horizon; its colour and day profile; and the coat's share of the sunlit object light.
    """
    if "pass_full" not in gt or "pass_diffuse" not in gt or "pass_sun_diffuse" not in gt:
        return {}
    n = np.nan_to_num(gt["normals"]).astype(np.float64)
    v = np.asarray(view, np.float64)
    cos_r = np.einsum("hwk,hwk->hw", n, v)
    r = 2 * cos_r[..., None] * n - v
    r_up = r @ up_cam
    n_up = n @ up_cam
    full, dif = gt["pass_full"].astype(np.float64), gt["pass_diffuse"].astype(np.float64)
    coat = (full - dif) @ LUMA
    sky_body = (dif - gt["pass_sun_diffuse"]) @ LUMA
    alb = gt["albedo"].astype(np.float64) @ LUMA
    cos_i = np.einsum("hwk,fk->fhw", n, gt["sun_cam"])
    pred = alb[None] * (gt["sun_rgb"] @ LUMA)[:, None, None] * np.clip(cos_i, 0, None) / np.pi
    direct = gt["pass_sun_direct"].astype(np.float64) @ LUMA
    shadow = mask[None] & ((cos_i < -0.05) | (direct < 0.05 * pred))
    lit = mask[None] & ~shadow
    upward = mask & (n_up > 0.3)
    if not upward.any() or not shadow.any():
        return {}
    e_sky = np.array([
        np.median((sky_body[f] / np.maximum(alb * (1 + n_up) / 2, 1e-3))[upward])
        for f in range(len(coat))
    ])  # fmt: skip
    ratio = coat / np.maximum(e_sky, 1e-9)[:, None, None]
    out = {"share_of_sunlit_light": float(coat[lit].sum() / (full @ LUMA)[lit].sum())}
    by = {}
    for lo, hi in ((0.0, 0.3), (0.3, 0.5), (0.5, 0.7), (0.7, 0.85), (0.85, 1.01)):
        for label, above in (("below", False), ("above", True)):
            sel = shadow & ((cos_r >= lo) & (cos_r < hi) & ((r_up > 0) == above))[None]
            if sel.sum() >= 10:
                by[f"cos_r {lo:.2f}-{hi:.2f}, mirror {label} horizon"] = round(
                    float(np.median(ratio[sel])), 4)  # fmt: skip
    out["coat_over_sky_irradiance_in_shadow"] = by
    rgb = (full - dif)[shadow].sum(axis=0)
    out["shadow_coat_chromaticity"] = np.round(rgb / rgb.sum(), 3).tolist()
    # the image alone (shadow samples: no highlight), per frame, relative to its day mean
    prof = np.array([coat[f][shadow[f]].mean() if shadow[f].any() else np.nan
                     for f in range(len(coat))])  # fmt: skip
    out["shadow_coat_per_frame_rel"] = np.round(prof / np.nanmean(prof), 2).tolist()
    return out


# --------------------------------------------------------------------------- runs


def breakdown(est, gt, mask, tl) -> dict:
    """Mean angular error [deg] per object and per normal elevation (angle above horizon)."""
    st = angular_error(est, gt["normals"], mask)
    if st["n"] == 0:
        return {}
    err = np.full(mask.shape, np.nan)
    e = est[mask]
    ok = np.all(np.isfinite(e), -1)
    vals = np.full(ok.shape, np.nan)
    vals[ok] = st["errors"]
    err[mask] = vals
    out = {}
    if "shape_label" in gt:
        names = [str(x) for x in gt["shape_names"]]
        for lab in np.unique(gt["shape_label"][mask]):
            sel = mask & (gt["shape_label"] == lab)
            out[names[lab]] = round(float(np.nanmean(err[sel])), 2)
    up = tl.camera.enu_to_camera(np.array([0.0, 0.0, 1.0]))
    elev = np.degrees(np.arcsin(np.clip(np.nan_to_num(gt["normals"]) @ up, -1, 1)))
    for a, b in ((-90, -20), (-20, 20), (20, 60), (60, 91)):
        sel = mask & (elev >= a) & (elev < b)
        if sel.any():
            out[f"normal elev {a}..{b}"] = round(float(np.nanmean(err[sel])), 2)
    return out


def _with_frames(case: dict, tmp: Path, frames) -> Path:
    """A copy of the case's folder with other frames (NaN -> 0, clipped at 0)."""
    import shutil

    from solargonio.io import read_exr, write_exr

    src = Path(case["folder"])
    dst = tmp / src.name
    shutil.copytree(src, dst)
    for f, path in enumerate(case["tl"].paths):
        _, header = read_exr(path)
        keep = {k: header[k] for k in ("capDate", "utcOffset", "latitude", "longitude",
                                       "altitude", "saturationLevel") if k in header}  # fmt: skip
        img = np.clip(np.nan_to_num(frames[f]), 0, None).astype(np.float32)
        write_exr(dst / Path(path).relative_to(src), img, header=keep)
    return dst


def _without_true_sky(case: dict, tmp: Path) -> Path:
    """A copy of the folder whose frames have the true diffuse sky light removed."""
    gt = case["gt"]
    sky = np.nan_to_num(gt["pass_diffuse"].astype(np.float64) - gt["pass_sun_diffuse"])
    return _with_frames(case, tmp, case["tl"].frames.astype(np.float64) - sky)


def load_case(folder: Path) -> dict:
    from solargonio.timelapse import load_timelapse

    tl = load_timelapse(folder)
    gt = dict(np.load(folder / "ground_truth.npz"))
    meta = json.loads((folder / "render.json").read_text()) if (folder / "render.json").exists() \
        else {}  # fmt: skip
    return {"name": folder.name, "folder": folder, "tl": tl, "gt": gt, "meta": meta}


def synth_case(meta: dict, workdir: Path, coated: bool = False) -> dict:
    """The equivalent `solargonio.synth` scene: same site, day, frames, camera, image size.

    ``coated``: the objects as a glossy coating over the body (synth ``coating=True``), as
    Mitsuba's roughplastic."""
    from solargonio import synth
    from solargonio.timelapse import load_timelapse

    spec = meta["spec"]
    h, w = spec["size"]
    times = [__import__("datetime").datetime.fromisoformat(t) for t in meta["times"]]
    cam = meta["camera"]
    sc = synth.sun_path_scene(
        latitude_deg=spec["latitude"], longitude_deg=spec["longitude"],
        altitude_m=spec["altitude"], times=times, shape="composite", size=(h, w),
        camera_azimuth_deg=cam["azimuth_deg"], camera_elevation_deg=cam["elevation_deg"],
        fov_deg=spec["fov_deg"], multicolor=True, texture=True, ground_albedo=spec["ground_albedo"],
        min_elevation_deg=spec["min_elevation_deg"] - 1, seed=spec["seed"],
        **(dict(coating=True) if coated else {}),
    )  # fmt: skip
    prefix = "synth_coated_" if coated else "synth_"
    folder = workdir / (prefix + spec["name"])
    synth.write_timelapse_folder(sc, folder)
    tl = load_timelapse(folder)
    gt = {
        "normals": sc.normals, "mask": sc.mask,
        # specular-free: the coat's image of the environment out too when it is known
        "pass_diffuse": (sc.diffuse + sc.ambient - (0 if sc.ambient_specular is None
                                                    else sc.ambient_specular)).astype(np.float32),
        "pass_full": (sc.diffuse + sc.specular + sc.ambient).astype(np.float32),
        "pass_sun_direct": sc.diffuse.astype(np.float32),
        "sun_cam": sc.light_dirs, "sun_rgb": (sc.illuminant * sc.irradiance[:, None] * 3),
        "albedo": sc.kd, "shadow": sc.shadow,
    }  # fmt: skip
    return {"name": prefix + spec["name"], "folder": folder, "tl": tl, "gt": gt,
            "meta": {}, "scene": sc}  # fmt: skip


def evaluate(case: dict, quiet: bool = False) -> dict:
    tl, gt = case["tl"], case["gt"]
    mask = gt["mask"].astype(bool)
    frames = tl.frames.astype(np.float64)
    sat = tl.saturated
    sun = tl.sun_cam.astype(np.float64)
    rows, notes = {}, {}
    timings = {}

    est_normals = {}

    def add(name, normals, t=None):
        st = angular_error(normals, gt["normals"], mask)
        st.pop("errors", None)
        rows[name] = st
        est_normals[name] = np.asarray(normals)
        if t is not None:
            timings[name] = t

    outdoor = _optional("solargonio.outdoor")
    if outdoor is not None:
        t0 = time.perf_counter()
        try:
            res = outdoor.run_outdoor(case["folder"], mask=mask, mesh="none", html=False)
            add("outdoor", res.normals, time.perf_counter() - t0)
            case["outdoor_result"] = res
            rep = res.report
            notes["outdoor_report"] = {k: rep.get(k) for k in ("stages_run", "stages_skipped",
                                                               "statistics") if k in rep}  # fmt: skip
        except Exception as err:  # noqa: BLE001 - report and continue with the other methods
            notes["outdoor_error"] = f"{type(err).__name__}: {err}"
            if not quiet:
                traceback.print_exc()
        # as a user runs it: no mask given (the pipeline finds its own), also on the ground
        t0 = time.perf_counter()
        try:
            res_auto = outdoor.run_outdoor(case["folder"], mesh="none", html=False)
            add("outdoor, automatic mask", res_auto.normals, time.perf_counter() - t0)
            if "shape_label" in gt:
                names = [str(x) for x in gt["shape_names"]]
                ground = (gt["shape_label"] == names.index("ground")) & (gt["object_fraction"] == 0)
                up = tl.camera.enu_to_camera(np.array([0.0, 0.0, 1.0]))
                st = angular_error(res_auto.normals, np.broadcast_to(up, mask.shape + (3,)), ground)
                st.pop("errors", None)
                rows["outdoor, automatic mask: ground"] = st
        except Exception as err:  # noqa: BLE001
            notes["outdoor_auto_mask_error"] = f"{type(err).__name__}: {err}"
        # the pipeline ladder: the pipeline itself on noiseless passes with less physics
        for pname, label in (("pass_sun_direct", "outdoor on direct-sun pass"),
                             ("pass_sun_diffuse", "outdoor on sun+bounce pass"),
                             ("pass_diffuse", "outdoor on specular-free pass"),
                             ("pass_full", "outdoor on noiseless full pass")):  # fmt: skip
            if pname not in gt:
                continue
            t0 = time.perf_counter()
            try:
                with tempfile.TemporaryDirectory() as tmp:
                    folder = _with_frames(case, Path(tmp), gt[pname].astype(np.float64))
                    res2 = outdoor.run_outdoor(folder, mask=mask, mesh="none", html=False)
                add(label, res2.normals, time.perf_counter() - t0)
            except Exception as err:  # noqa: BLE001
                notes[label + " error"] = f"{type(err).__name__}: {err}"
        if "pass_sun_diffuse" in gt:
            # the pipeline with the true diffuse sky removed beforehand (sky model "none"):
            # how much of its error is the sky estimate's
            t0 = time.perf_counter()
            try:
                with tempfile.TemporaryDirectory() as tmp:
                    folder = _without_true_sky(case, Path(tmp))
                    res2 = outdoor.run_outdoor(folder, mask=mask, sky_model="none", mesh="none",
                                               html=False)  # fmt: skip
                add("outdoor, true sky removed", res2.normals, time.perf_counter() - t0)
            except Exception as err:  # noqa: BLE001
                notes["outdoor_true_sky_error"] = f"{type(err).__name__}: {err}"
    else:
        notes["outdoor"] = "solargonio.outdoor not importable (not landed)"
    normals_mod = _optional("solargonio.normals")
    if normals_mod is not None and hasattr(normals_mod, "fit_normals"):
        view = tl.camera.view_rays()
        up_cam = tl.camera.enu_to_camera(np.array([0.0, 0.0, 1.0]))
        ratio = clear_sky_ratio(tl.sun_elevation_deg)
        lum32 = (frames @ LUMA).astype(np.float32)
        variants = {
            "fit_normals raw": dict(intensity=lum32),
            "fit_normals raw+sky model": dict(
                intensity=lum32, sky_ratio=ratio, up_cam=up_cam, ground_albedo=0.2
            ),  # fmt: skip
        }
        if "pass_diffuse" in gt:
            variants["fit_normals spec-free+sky model"] = dict(
                intensity=(gt["pass_diffuse"].astype(np.float64) @ LUMA).astype(np.float32),
                sky_ratio=ratio, up_cam=up_cam, ground_albedo=0.2)  # fmt: skip
        for name, kw in variants.items():
            t0 = time.perf_counter()
            try:
                fit = normals_mod.fit_normals(sun_cam=sun, mask=mask, valid=~sat, view=view, **kw)
                add(name, fit.normals, time.perf_counter() - t0)
            except Exception as err:  # noqa: BLE001
                notes[name + " error"] = f"{type(err).__name__}: {err}"
    t0 = time.perf_counter()
    add("lambert-raw", lambert_raw(frames, sat, sun, mask), time.perf_counter() - t0)
    t0 = time.perf_counter()
    add("lambert-iter", lambert_iter(frames, sat, sun, mask), time.perf_counter() - t0)
    for k, v in oracle_ladder(gt, frames, sat, sun, mask).items():
        add("oracle " + k, v)
    geo = _optional("solargonio.sun")
    if geo is not None and geo.sun_path_geometry(tl.sun_enu).ambiguous:
        notes["oracle"] = ("sun path nearly a great circle (rank-2 per pixel): the oracle rows "
                           "take the missing component from the truth and measure the in-plane "
                           "error only; the baselines return NaN (honest: not determined)")  # fmt: skip
    # separation
    sep_rows = {}
    sepmod = _optional("solargonio.separation")
    if sepmod is not None and "pass_diffuse" in gt:
        ill = (gt["sun_rgb"] / gt["sun_rgb"].sum(1, keepdims=True)).astype(np.float32)
        for name, kw in (("separate (est. illuminant)", {}),
                         ("separate (true per-frame sun)", {"illuminant": ill}),
                         ("separate (true mean sun)", {"illuminant": ill.mean(0)})):  # fmt: skip
            try:
                t0 = time.perf_counter()
                s = sepmod.separate(tl.frames, mask=mask, saturated=sat, **kw)
                sep_rows[name] = psnr(s.diffuse, gt["pass_diffuse"], mask)
                timings[name] = time.perf_counter() - t0
            except Exception as err:  # noqa: BLE001
                notes[name + " error"] = f"{type(err).__name__}: {err}"
    if "pass_diffuse" in gt:
        sep_rows["no separation (frames as diffuse)"] = psnr(tl.frames, gt["pass_diffuse"], mask)
    if "outdoor_result" in case and "pass_diffuse" in gt:
        res = case["outdoor_result"]
        # the pipeline's diffuse has the sky removed: add its sky back (frames - frames_no_sky)
        sky_term = tl.frames - res.frames_no_sky
        sep_rows["outdoor diffuse + its sky"] = psnr(res.diffuse + sky_term, gt["pass_diffuse"],
                                                     mask)  # fmt: skip
        # irradiance and colour the pipeline recovered vs the true sun
        e_true = gt["sun_rgb"] @ LUMA
        e_true = e_true / e_true.mean()
        notes["irradiance_true_rel"] = np.round(e_true, 3).tolist()
        notes["irradiance_est_rel"] = np.round(np.asarray(res.irradiance, float), 3).tolist()
        ill_true = gt["sun_rgb"] / gt["sun_rgb"].sum(1, keepdims=True)
        notes["illuminant_err_max"] = float(np.abs(np.asarray(res.illuminant) - ill_true).max())
    budget = component_budget(gt, mask)
    if budget:
        coat = coat_budget(gt, mask, -tl.camera.view_rays().astype(np.float64),
                           tl.camera.enu_to_camera(np.array([0.0, 0.0, 1.0])))  # fmt: skip
        if coat:
            budget["coat"] = coat
    best = (
        "outdoor"
        if "outdoor" in est_normals
        else next(
            (k for k in ("fit_normals raw+sky model", "lambert-iter") if k in est_normals), None
        )
    )
    if best is not None:
        notes[f"breakdown ({best})"] = breakdown(est_normals[best], gt, mask, tl)
    return {"name": case["name"], "rows": rows, "separation": sep_rows, "notes": notes,
            "budget": budget, "timings": timings,
            "n_frames": int(frames.shape[0]), "mask_px": int(mask.sum())}  # fmt: skip


def print_report(r: dict) -> None:
    print(f"\n== {r['name']}: {r['n_frames']} frames, {r['mask_px']} object pixels")
    print(f"  {'method':28s} {'mean':>6s} {'median':>7s} {'p90':>6s} {'cover':>6s} {'time s':>7s}")
    for k, st in r["rows"].items():
        t = r["timings"].get(k)
        print(f"  {k:28s} {st['mean']:6.2f} {st['median']:7.2f} {st['p90']:6.2f} "
              f"{st['coverage'] * 100:5.1f}% {'' if t is None else f'{t:7.2f}'}")  # fmt: skip
    for k, v in r["separation"].items():
        print(f"  separation PSNR {k:36s} {v:6.2f} dB")
    if r["budget"]:
        b = r["budget"]
        for part in ("sunlit", "shadowed"):
            q = b[part]
            print(f"  light on {part} object samples ({q['samples']}): direct {q['direct']:.1%}, "
                  f"bounce {q['bounce']:.1%}, sky {q['sky']:.1%}")  # fmt: skip
        print(f"  sky per frame / day mean: {b['sky_per_frame_rel']}")
        print(
            f"  direct sun body reflection / Lambert (albedo E cos/pi): median "
            f"{b['direct_over_lambert_median']:.3f}, by cos(i) {b['direct_over_lambert_by_cos']}"
        )
        if "coat" in b:
            c = b["coat"]
            print(f"  coat (full - specular-free): {c['share_of_sunlit_light']:.1%} of the sunlit "
                  f"light; in shadow, colour {c['shadow_coat_chromaticity']}, per frame "
                  f"{c['shadow_coat_per_frame_rel']}")  # fmt: skip
            for k, val in c["coat_over_sky_irradiance_in_shadow"].items():
                print(f"    coat / E_sky_h (shadow), {k}: {val}")
    for k, v in r["notes"].items():
        print(f"  {k}: {v}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--synth", action="store_true", help="also evaluate synth's equivalent scene")
    ap.add_argument(
        "--synth-coated",
        action="store_true",
        help="also evaluate synth's equivalent with a glossy coating (synth coating=True)",
    )
    ap.add_argument(
        "--skip-render",
        action="store_true",
        help="evaluate only the synth equivalents, not the folders' own frames",
    )
    ap.add_argument("--json", type=Path, default=None, help="write all results here")
    args = ap.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for folder in args.folders:
            case = load_case(folder)
            if not args.skip_render:
                r = evaluate(case)
                print_report(r)
                results.append(r)
            for wanted, coated in ((args.synth, False), (args.synth_coated, True)):
                if wanted and case["meta"]:
                    sr = evaluate(synth_case(case["meta"], Path(tmp), coated=coated))
                    print_report(sr)
                    results.append(sr)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
