"""The built-in demo: a synthetic outdoor timelapse, every stage that exists, ground-truth errors.

`run_demo` renders a day of a multicoloured, textured scene under the moving sun with
`solargonio.synth.sun_path_scene` (sky, air-mass dependent sun colour, ground bounce, cast
shadows, sensor noise, 16-bit quantization, clipping), writes it as a timelapse folder under
``DIR/input`` (the issue 3 contract: ``frames/``, ``frames.csv``, ``scene.toml``) with its
ground truth under ``DIR/ground_truth``, then runs each stage of `STAGES` in order. Stage
``name`` writes its results to ``DIR/<name>/`` and returns its summary and its errors against
the ground truth; ``DIR/demo.json`` collects them all.

Adding a stage (outdoor pipeline, meshing, indoor ...) takes a function and one line::

    def _my_stage(ctx: DemoContext, out: Path) -> dict:
        result = solargonio.something(ctx.input_dir, out)        # writes out/ atomically
        ctx.artifacts["something"] = result                        # for later stages
        return {"summary": {...}, "ground_truth": {"normal_error_deg_median": ...}}

    STAGES.append(Stage("something", "what it does", _my_stage))

A stage whose module has not landed yet declares ``requires=("solargonio.module",)`` and is
skipped (listed under ``skipped`` in demo.json) rather than failing. A stage that raises
`InputError` (e.g. `DegenerateSceneError`: the data do not allow its answer) is listed under
``failed`` with its message, the others still run, and ``solargonio demo`` exits with 1.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from solargonio import io as sio
from solargonio._atomic import OutputDir, atomic_write
from solargonio.errors import InputError
from solargonio.progress import stage_bar
from solargonio.separate_folder import jsonable

__all__ = [
    "DEFAULT_SIZE",
    "DemoContext",
    "Stage",
    "STAGES",
    "demo_scene",
    "run_demo",
    "diffuse_psnr",
    "chromaticity_error",
]

#: Default image size [pixels] of the demo scene (square): the whole demo takes about 20 s on
#: 2 shared cores. (At 128 the automatic illuminant estimate of this scene currently fails:
#: "lines meet outside the range of valid chromaticities"; reported to the separation area.)
DEFAULT_SIZE = 96

#: Frames of the demo day.
DEFAULT_FRAMES = 24


@dataclass
class DemoContext:
    """What a stage gets: the scene, where its input is, and what earlier stages produced.

    Attributes
    ----------
    out : Path
        The demo's output directory.
    input_dir : Path
        The timelapse folder (``out/input``).
    scene : solargonio.synth.SyntheticScene
        The rendered scene with its ground truth.
    results : dict
        Each finished stage's returned dict, by stage name.
    artifacts : dict
        In-memory results earlier stages chose to share (e.g. a Separation).
    """

    out: Path
    input_dir: Path
    scene: object
    results: dict = field(default_factory=dict)
    artifacts: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Stage:
    """One step of the demo.

    Attributes
    ----------
    name : str
        Also the subdirectory of the demo output it writes (``DIR/<name>/``).
    description : str
        One line for the printed report.
    run : callable (DemoContext, Path) -> dict
        Does the work, writes into the given directory (atomically), returns a dict with
        ``"summary"`` and ``"ground_truth"`` (errors against the truth, plain numbers).
    requires : tuple of str
        Modules that must be importable; otherwise the stage is skipped.
    """

    name: str
    description: str
    run: Callable[[DemoContext, Path], dict]
    requires: tuple[str, ...] = ()

    def available(self) -> bool:
        return all(importlib.util.find_spec(m) is not None for m in self.requires)


# ----------------------------------------------------------------------------- metrics


def diffuse_psnr(estimate: np.ndarray, truth: np.ndarray, valid: np.ndarray, peak: float) -> float:
    """PSNR [dB] of a diffuse image sequence over ``valid`` samples, peak = sensor clip level.

    Parameters
    ----------
    estimate, truth : (F, H, W, 3)
        Diffuse radiance [frame units]; NaN in ``estimate`` counts as an error of ``peak``
        (unknown is not free).
    valid : (F, H, W) bool
        Samples to score.
    peak : float
        Signal peak [frame units] (the saturation level).
    """
    est = estimate[valid]
    ref = truth[valid]
    if est.size == 0:
        return float("nan")
    err = np.where(np.isfinite(est), est - ref, peak)
    mse = float(np.mean(np.square(err, dtype=np.float64)))
    return float("inf") if mse == 0 else 10.0 * math.log10(peak * peak / mse)


def chromaticity_error(rgb: Sequence[float], truth: Sequence[float]) -> float:
    """Distance between two colours' rg-chromaticities (r = R/(R+G+B), g = G/(R+G+B)) [unitless]."""
    a = np.asarray(rgb, np.float64)
    b = np.asarray(truth, np.float64)
    a, b = a / a.sum(), b / b.sum()
    return float(np.hypot(a[0] - b[0], a[1] - b[1]))


# ----------------------------------------------------------------------------- the scene


def demo_scene(size: int = DEFAULT_SIZE, n_frames: int = DEFAULT_FRAMES, seed: int = 0):
    """The demo's outdoor scene: a multicoloured, textured composite on a summer day.

    Pittsburgh (the thesis's site), 21 June, ``n_frames`` frames from sun elevation 10 degrees
    to 10 degrees, glossy objects, 0.5 % noise, 12-bit linear sensor, exposure such that the
    cores of the brightest highlights clip.
    """
    from solargonio import synth

    if not (isinstance(size, int) and 24 <= size <= 2048):
        raise InputError(f"--size {size}: give an image size between 24 and 2048 pixels")
    if not (isinstance(n_frames, int) and 3 <= n_frames <= 500):
        raise InputError(f"--frames {n_frames}: give between 3 and 500 frames")
    return synth.sun_path_scene(
        size=(size, size),
        n_frames=n_frames,
        multicolor=True,
        texture=True,
        # Exposed like a real timelapse: the cores of the brightest highlights clip.
        sun_scale=0.85,
        seed=seed,
    )


def _write_ground_truth(scene, where: Path) -> None:
    """The truth a user compares results with: mask, normals, height, K_D, illuminant."""
    sio.write_png_preview(where / "mask.png", scene.mask.astype(np.float32), white=1.0, srgb=False)
    sio.write_exr(where / "normals.exr", scene.normals, channels=["X", "Y", "Z"])
    sio.write_exr(where / "height.exr", scene.height, channels=["Z"])
    sio.write_exr(where / "kd.exr", scene.kd)
    sio.write_png_preview(where / "kd.png", scene.kd, mask=scene.mask)
    truth = {
        "illuminant_per_frame": np.asarray(scene.illuminant, float).round(6).tolist(),
        "irradiance_per_frame": np.asarray(scene.irradiance, float).round(6).tolist(),
        "saturation": float(scene.saturation),
        "object_pixels": int(scene.mask.sum()),
    }
    with atomic_write(where / "truth.json") as tmp:
        tmp.write_text(json.dumps(truth, indent=2) + "\n")


# ----------------------------------------------------------------------------- stages


def _separation_truth(ctx: DemoContext, run) -> dict:
    """Errors of a separation against the scene's truth.

    Diffuse reference: everything but the direct sun's specular term, i.e. exposure x
    (diffuse + ambient): GSA with K_S = the sun's colour leaves the sky light in the diffuse
    part (thesis Sec 6.3-6.4). Scored over object pixels the separation split, on samples
    that are not saturated. On raw outdoor frames the sky's colour (body x sky in shadow,
    mixed with body x sun in sunlight) is a third colour the dichromatic model lacks, so the
    split reads part of it as specular (the ``observed_as_diffuse`` score can be higher): the
    outdoor stage removes the sky first (see `_outdoor_diffuse_truth`).
    """
    scene = ctx.scene
    sep = run.separation
    exposure = (
        np.ones(scene.n_frames, np.float32)
        if scene.exposure is None
        else np.asarray(scene.exposure, np.float32)
    )
    e = exposure[:, None, None, None]
    diffuse_truth = (scene.diffuse + scene.ambient) * e
    specular_truth = scene.specular * e
    from solargonio.separate_folder import _unseparated

    separated = scene.mask & ~_unseparated(sep)
    valid = separated[None] & ~run.stack.saturated
    # One colour for a day whose sun colour moves with air mass: the reference is the
    # irradiance-weighted mean (bright, high-sun frames dominate the highlights), and the day's
    # spread around it says how far apart the frames' own colours are.
    per_frame = np.asarray(scene.illuminant, np.float64)
    weights = np.asarray(scene.irradiance, np.float64)
    truth_ill = (per_frame * weights[:, None]).sum(axis=0) / weights.sum()
    out = {}
    if run.summary["illuminant"]["source"] == "estimated":
        out["illuminant_chromaticity_error"] = chromaticity_error(
            run.summary["illuminant"]["rgb"], truth_ill
        )
    out |= {
        "illuminant_day_spread": max(chromaticity_error(c, truth_ill) for c in per_frame),
        "separated_fraction_of_object": float(separated.sum() / max(1, scene.mask.sum())),
    }
    if sep.diffuse is not None:
        out["diffuse_psnr_db"] = diffuse_psnr(
            np.asarray(sep.diffuse), diffuse_truth, valid, float(scene.saturation)
        )
        observed_psnr = diffuse_psnr(
            run.stack.frames, diffuse_truth, valid, float(scene.saturation)
        )
        # What leaving the frames unseparated would score: the gain is the separation's.
        out["observed_as_diffuse_psnr_db"] = observed_psnr
    if sep.specular is not None:
        true_energy = float(specular_truth[valid].sum())
        got = np.asarray(sep.specular)[valid]
        out["specular_energy_ratio"] = (
            float(np.nansum(got) / true_energy) if true_energy > 0 else float("nan")
        )
    return out


def _stage_separate_estimated(ctx: DemoContext, out: Path) -> dict:
    from solargonio.separate_folder import separate_folder

    run = separate_folder(ctx.input_dir, out)
    ctx.artifacts["separation_estimated"] = run
    return {"summary": run.summary, "ground_truth": _separation_truth(ctx, run)}


def _stage_separate_known(ctx: DemoContext, out: Path) -> dict:
    from solargonio.separate_folder import separate_folder

    # The sun's true colour per frame (it changes with air mass during the day).
    run = separate_folder(ctx.input_dir, out, illuminant=np.asarray(ctx.scene.illuminant))
    ctx.artifacts["separation_known"] = run
    return {"summary": run.summary, "ground_truth": _separation_truth(ctx, run)}


def _stage_shape_from_true_normals(ctx: DemoContext, out: Path) -> dict:
    """Height and mesh from the ground-truth normals: integration (Horn-Brooks) and meshing.

    Isolates the shape stages from normal estimation: the errors here are those of
    integrating exact normals over this scene's occluding contours. The outdoor pipeline
    (issue 5) adds the same from its estimated normals.
    """
    from solargonio.integrate import integrate
    from solargonio.mesh import adaptive_mesh

    scene = ctx.scene
    result = integrate(scene.normals, mask=scene.mask, robust=True)
    known = ctx.artifacts.get("separation_known")
    colors = None if known is None else np.asarray(known.separation.kd)
    surface = adaptive_mesh(result.height, mask=result.valid, normals=scene.normals, colors=colors)
    with OutputDir(out) as staging:
        sio.write_exr(staging / "height.exr", result.height, channels=["Z"])
        sio.write_exr(
            staging / "components.exr", result.components.astype(np.uint32), channels=["Y"]
        )
        surface.save(staging / "mesh.ply")
    # Heights are known up to one offset per component: compare after removing it.
    errors = []
    for label in range(1, result.n_components + 1):
        sel = (result.components == label) & np.isfinite(scene.height)
        if sel.sum() < 10:
            continue
        diff = result.height[sel].astype(np.float64) - scene.height[sel]
        errors.append(diff - np.median(diff))
    err = np.concatenate(errors) if errors else np.array([np.nan])
    extent = float(np.nanmax(scene.height) - np.nanmin(scene.height))
    return {
        "summary": {
            "components": int(result.n_components),
            "method": result.method,
            "iterations": int(result.iterations),
            "residual_rms": float(result.residual_rms),
            "vertices": int(len(surface.vertices)),
            "faces": int(len(surface.faces)),
        },
        "ground_truth": {
            "height_error_median_px": float(np.median(np.abs(err))),
            "height_error_rms_px": float(np.sqrt(np.mean(err**2))),
            "height_extent_px": extent,
            "solved_fraction_of_object": float(result.valid[scene.mask].mean()),
        },
    }


#: The demo's stages, run in this order (see the module docstring to add one).
STAGES: list[Stage] = [
    Stage(
        "separate_estimated",
        "diffuse/specular separation, sun colour estimated from the highlights",
        _stage_separate_estimated,
        requires=("solargonio.separation",),
    ),
    Stage(
        "separate_known",
        "diffuse/specular separation with the true per-frame sun colour",
        _stage_separate_known,
        requires=("solargonio.separation",),
    ),
    Stage(
        "shape_from_true_normals",
        "height map and mesh integrated from the ground-truth normals",
        _stage_shape_from_true_normals,
        requires=("solargonio.integrate", "solargonio.mesh"),
    ),
]


# --- indoor (issue 6) ---
def _stage_indoor(ctx: DemoContext, out: Path) -> dict:
    """The thesis's indoor rig (Sec 3.5) on its own synthetic scene: a light swept in the
    camera's x-z plane over a multicoloured, textured shiny cylinder; rig folder under
    ``DIR/indoor_input``, `solargonio.indoor.run_indoor` results under ``DIR/indoor``."""
    from solargonio import synth
    from solargonio.indoor import run_indoor

    size = max(32, ctx.scene.frames.shape[1] // 2)
    scene = synth.moving_light_scene(
        "cylinder",
        size=(size, (4 * size) // 3),
        angles_deg=np.arange(-80.0, 80.1, 4.0),
        material="plastic_blue",
        multicolor=True,
        texture=True,
        seed=1,
    )
    folder = synth.write_rig_folder(scene, ctx.out / "indoor_input", fmt="exr")
    result = run_indoor(folder)
    result.save(out)
    n = scene.normals
    truth = np.degrees(np.arctan2(n[..., 0], -n[..., 2]))
    err = np.abs(result.fit.angle_deg - truth)[scene.mask]
    err_joint = np.abs(result.joint.angle_deg - truth)[scene.mask]
    die = (result.fit.material == 1) & scene.mask
    sa = result.fit.sigma_alpha[die]
    return {
        "summary": result.fit.summary(),
        "ground_truth": {
            "normal_angle_error_median_deg": float(np.nanmedian(err)),
            "normal_angle_error_p95_deg": float(np.nanpercentile(err, 95)),
            "joint_normal_angle_error_median_deg": float(np.nanmedian(err_joint)),
            "normal_coverage_of_object": float(np.isfinite(err).mean()),
            "sigma_alpha_median": float(np.nanmedian(sa)) if np.isfinite(sa).any() else None,
            "sigma_alpha_true": float(np.nanmedian(scene.sigma_alpha[scene.mask])),
        },
    }


STAGES.append(
    Stage(
        "indoor",
        "indoor rig (thesis Sec 3.5): per-pixel EQ39/EQ40 fits on a moving-light sequence",
        _stage_indoor,
        requires=("solargonio.separation", "solargonio.indoor"),
    )
)


# --- outdoor (issue 5) ---
def _stage_outdoor(ctx: DemoContext, out: Path) -> dict:
    """The whole outdoor pipeline (`solargonio run`) on the demo timelapse, against the truth."""
    from solargonio.outdoor import run_outdoor

    scene = ctx.scene
    res = run_outdoor(ctx.input_dir, out)
    n = res.normals
    sel = scene.mask & np.all(np.isfinite(n), -1) & np.all(np.isfinite(scene.normals), -1)
    ang = np.degrees(np.arccos(np.clip(np.sum(n[sel] * scene.normals[sel], -1), -1, 1)))
    return {
        "summary": res.summary()["statistics"],
        "ground_truth": {
            "normal_error_mean_deg": float(ang.mean()) if ang.size else math.nan,
            "normal_error_median_deg": float(np.median(ang)) if ang.size else math.nan,
            "coverage_of_object": float(sel.sum() / max(1, scene.mask.sum())),
            **_outdoor_diffuse_truth(scene, res),
        },
    }


def _outdoor_diffuse_truth(scene, res) -> dict:
    """The pipeline's diffuse/ frames against the sun-diffuse truth, and what each step adds.

    Outdoors the frames hold sky light, which the dichromatic model (the ``separate_*``
    stages) has no term for; ``run`` removes its sky estimate first and separates what is
    left. Scored on unsaturated object samples where the diffuse output is known:
    ``diffuse_psnr_db`` against the true sun-diffuse light (sky and highlights removed);
    ``sky_free_as_diffuse_psnr_db``: the sky-free frames as they are (no separation);
    ``separation_psnr_db`` / ``sky_free_unseparated_psnr_db``: the separation alone, against
    its own input minus the true highlights, and that input unseparated (the separation's
    gain, free of the sky estimate's error); ``sky_residual_rms``: what the sky stage left
    [frame units].
    """
    exposure = (
        np.ones(scene.n_frames, np.float32)
        if scene.exposure is None
        else np.asarray(scene.exposure, np.float32)
    )[:, None, None, None]
    diffuse = np.asarray(res.diffuse)
    no_sky = np.asarray(res.frames_no_sky)
    specular_truth = scene.specular * exposure
    truth = scene.diffuse * exposure
    valid = scene.mask[None] & ~scene.saturated & np.all(np.isfinite(diffuse), -1)
    peak = float(scene.saturation)
    own_input = no_sky - specular_truth
    left = (no_sky - truth - specular_truth)[valid]
    return {
        "diffuse_psnr_db": diffuse_psnr(diffuse, truth, valid, peak),
        "sky_free_as_diffuse_psnr_db": diffuse_psnr(no_sky, truth, valid, peak),
        "separation_psnr_db": diffuse_psnr(diffuse, own_input, valid, peak),
        "sky_free_unseparated_psnr_db": diffuse_psnr(no_sky, own_input, valid, peak),
        "sky_residual_rms": float(np.sqrt(np.mean(np.square(left, dtype=np.float64))))
        if left.size
        else math.nan,
    }


STAGES.append(
    Stage(
        "outdoor",
        "outdoor pipeline: sky, highlights, normals, ambiguity, height, mesh (solargonio run)",
        _stage_outdoor,
        requires=("solargonio.normals", "solargonio.separation"),
    )
)


# ----------------------------------------------------------------------------- driver


def run_demo(
    out: str | os.PathLike,
    size: int = DEFAULT_SIZE,
    *,
    n_frames: int = DEFAULT_FRAMES,
    seed: int = 0,
    fmt: str = "png",
    stages: Sequence[Stage] | None = None,
) -> dict:
    """Render the demo scene, run every available stage, write ``out/demo.json``.

    Parameters
    ----------
    out : path
        Demo directory: ``input/``, ``ground_truth/``, one folder per stage, ``demo.json``.
    size : int
        Image width and height [pixels].
    n_frames : int
        Frames over the day.
    seed : int
        Seed of the renderer (noise, colours, texture).
    fmt : {"png", "exr", "tiff", "jpg"}
        Format of the input frames (PNG/TIFF: 16-bit linear; JPEG: 8-bit sRGB; EXR: float).
    stages : sequence of Stage, optional
        Default `STAGES`.

    Returns
    -------
    dict
        What ``demo.json`` holds.
    """
    from solargonio import synth

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    started = time.perf_counter()
    stages = list(STAGES if stages is None else stages)
    scene = demo_scene(size, n_frames, seed)
    input_dir = out / "input"
    synth.write_timelapse_folder(scene, input_dir, fmt=fmt)
    with OutputDir(out / "ground_truth") as staging:
        _write_ground_truth(scene, staging)
    ctx = DemoContext(out=out, input_dir=input_dir, scene=scene)
    report: dict = {
        "size": size,
        "frames": n_frames,
        "seed": seed,
        "format": fmt,
        "scene": {
            "kind": "sun_path_scene",
            "site": list(scene.site) if scene.site is not None else None,
            "first_frame": scene.times[0].isoformat() if scene.times else None,
            "last_frame": scene.times[-1].isoformat() if scene.times else None,
            "object_pixels": int(scene.mask.sum()),
            "saturated_fraction": float(scene.saturated[:, scene.mask].mean()),
        },
        "input": str(input_dir),
        "stages": {},
        "skipped": [],
        "failed": [],
    }
    render_seconds = time.perf_counter() - started
    report["render_seconds"] = round(render_seconds, 3)
    bar = stage_bar("demo stages", total=len(stages), unit="stage")
    try:
        for stage in stages:
            bar.set_postfix_str(stage.name)
            if not stage.available():
                report["skipped"].append(
                    {"stage": stage.name, "reason": f"needs {', '.join(stage.requires)}"}
                )
                bar.update(1)
                continue
            t0 = time.perf_counter()
            try:
                result = stage.run(ctx, out / stage.name)
            except InputError as err:
                # The data defeat this stage (e.g. no illuminant estimate possible): record
                # it and go on; stages after it that need its results skip what they miss.
                report["failed"].append({"stage": stage.name, "error": str(err)})
                bar.update(1)
                continue
            result = dict(result)
            result["seconds"] = round(time.perf_counter() - t0, 3)
            result["description"] = stage.description
            ctx.results[stage.name] = result
            report["stages"][stage.name] = jsonable(result)
            bar.update(1)
    finally:
        bar.close()
    report["seconds"] = round(time.perf_counter() - started, 3)
    with atomic_write(out / "demo.json") as tmp:
        tmp.write_text(json.dumps(report, indent=2) + "\n")
    return report
