"""The outdoor pipeline (thesis Chapter 6 and beyond): a timelapse under the sun to shape.

Stages, in order (each is timed, and recorded as run or skipped with the reason):

1. ``inputs``     — frames, saturation, sun directions (camera frame); rejects bad input.
2. ``mask``       — object pixels: given, ``mask.png`` in the folder, or every pixel with
                    signal that is not clipped most of the time.
3. ``shadows``    — a first robust normal fit on the raw luminance, only to learn each pixel's
                    attached/cast shadow frames (the evidence the per-pixel sky needs).
4. ``sky``        — `solargonio.sky.estimate_sky`: none / constant (thesis Sec 6.3) /
                    normal-model / per-pixel, chosen by held-out residual on the shadow frames,
                    then subtracted from the frames (before the separation, as EQ47 requires).
5. ``illuminant`` — the sun's colour K_S (given, or `estimate_illuminant`) and, where the data
                    allow, its per-frame drift from the diffuse colour of sunlit pixels.
6. ``highlights`` — `solargonio.separate` with K_S (thesis Sec 6.4, EQ48); skipped when no
                    pixel shows a highlight.
7. ``normals``    — least squares with per-frame irradiance (`solargonio.normals.fit_normals`)
                    and/or the thesis's peak method (`thesis_normals`, Sec 6.5).
8. ``ambiguity``  — `solargonio.ambiguity.resolve_ambiguity` (EQ51-53) where the sun's path
                    leaves two candidates; skipped for a well-conditioned path.
9. ``height``     — `solargonio.integrate.integrate`, weighted by confidence.
10. ``mesh``      — `solargonio.mesh.grid_mesh`.

Results: `OutdoorResult` (``.save(dir)`` writes the output contract of issue 5); entry point
`run_outdoor`. Flag bits of ``OutdoorResult.flags`` are the ``FLAG_*`` constants below.

Conventions: frames (F, H, W, 3) float32 linear radiance; normals unit vectors in the OpenCV
camera frame (x right, y down, z forward), pointing out of the surface; unknown = NaN.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from solargonio import progress, sky
from solargonio._atomic import OutputDir
from solargonio._blas import single_threaded_blas
from solargonio._spill import SpilledArrays, SpilledStack
from solargonio.errors import DegenerateSceneError, InputError
from solargonio.sun import clear_sky_solis

__all__ = [
    "FLAG_AMBIGUOUS",
    "FLAG_BITS",
    "FLAG_DARK",
    "FLAG_FEW_LIT",
    "FLAG_FIT_FAILED",
    "FLAG_GRAZING_ONLY",
    "FLAG_GROUND_PRIOR",
    "FLAG_LEVEL_GROUND_SKY",
    "FLAG_PRIOR_ONLY",
    "FLAG_ILL_CONDITIONED",
    "FLAG_LOW_MARGIN",
    "FLAG_NEVER_LIT",
    "FLAG_OUTSIDE",
    "FLAG_SATURATED",
    "FLAG_SKY_FALLBACK",
    "FLAG_UNSEPARATED",
    "OutdoorInput",
    "OutdoorResult",
    "StageRecord",
    "input_from_arrays",
    "input_from_scene",
    "run_outdoor",
]

#: Not an object pixel (background, or excluded by the mask).
FLAG_OUTSIDE = 1
#: The sun never reaches the pixel: no sun signal above the noise and the sky (normal NaN).
FLAG_NEVER_LIT = 2
#: Fewer lit, unclipped frames than ``min_lit_frames`` (normal NaN).
FLAG_FEW_LIT = 4
#: Two-fold ambiguous per pixel; the candidate was chosen by integrability (EQ51-53).
FLAG_AMBIGUOUS = 8
#: ... and the choice's integrability margin for its region was small (< 20 %).
FLAG_LOW_MARGIN = 16
#: Normal uncertainty above ``max_uncertainty_deg`` (ill-conditioned lit directions).
FLAG_ILL_CONDITIONED = 32
#: More than a third of the pixel's lit frames were clipped.
FLAG_SATURATED = 64
#: Albedo within a few noise levels of zero: a near-black pixel.
FLAG_DARK = 128
#: The separation could not split the pixel (K_D parallel to K_S); raw frames used.
FLAG_UNSEPARATED = 256
#: The normal fit returned no answer inside the mask.
FLAG_FIT_FAILED = 512
#: The pixel's sky term is a fallback (constant or nearest pixel's), not its own or its normal's.
#: Where it is the nearest pixel's (the first fit gave the pixel no normal, so neither its own
#: shadow frames nor its normal gave it a sky) the normal is unknown (NaN): measured
#: (bench/pbr/RESULTS.md), such pixels were 2-3x worse than the rest on every synthetic and
#: Mitsuba solstice scene (e.g. 14.4 vs 5.0 deg at 0 deg N, 28.0 vs 10.8 on Mitsuba's lat0).
#: Near a great circle the equinox stage's own per-pixel sky replaces it: the normal is kept.
FLAG_SKY_FALLBACK = 1024
#: The fitted normal sees the sun only at grazing incidence (n.s < 0.35 in every valid frame)
#: and needs an albedo far above the scene's: a reading the data do not support (normal NaN).
FLAG_GRAZING_ONLY = 2048
#: Near a great-circle sun path: the normal is the zenith by the level-ground prior (the large
#: flat surface at the bottom of the image whose data agree with a level plane; see
#: `solargonio.albedo._ground_prior`). ``run_outdoor(ground_prior=False)`` turns it off.
FLAG_GROUND_PRIOR = 4096
#: The pixel is on the level ground that took its own sky (`_level_ground`,
#: `_ground_sky_choice`): that sky is the one under which its sequence is a level Lambertian
#: surface's, so its normal comes out near the zenith by that hypothesis (which its data
#: passed at 5 % residual), not by an independent measurement; a plane tilted within about
#: +-15 deg toward or away from the pole passes the test too (the offset the sky absorbs).
#: Also set on the level ground whose sky is the shared model's once the level ground's pole
#: gauge (`_level_ground_gauge`) has set that sky's level: the ground's mean tilt along the
#: pole is then zero by the same hypothesis (its scatter about it is measured).
FLAG_LEVEL_GROUND_SKY = 8192
#: A well-conditioned sun path (not near a great circle), yet the pixel's own samples could not
#: tell its normal from the mirror image about the path plane (`normals.FitFlag.AMBIGUOUS`): its
#: component along the pole would come only from the normals kernel's albedo prior (the median
#: albedo of the unique pixels around it; `FitFlag.ALBEDO_FROM_PRIOR`), its sign from
#: visibility or integrability. Measured (bench/pbr/RESULTS.md): such pixels were 24-31 deg off
#: on the synthetic solstice scenes (the rest 3.1-5.5) and 2-7x worse than the rest on the
#: Mitsuba renders; the data do not determine them, so the normal is unknown (NaN). Near a
#: great circle the equinox stage decides them instead and this flag is not used.
FLAG_PRIOR_ONLY = 16384
#: The normal's weak component (along the fit's weak axis, `normals.NormalsFit.weak_axis`:
#: over one day close to the pole's tangent direction, which a pixel's own data fix worst) is
#: mostly its neighbours' (`normals.pool_weak_component`: the pool's weight above
#: ``WEAK_POOL_FLAG_SHARE``): a piecewise-smooth prior, not the pixel's own measurement. Its
#: uncertainty and confidence are the fused ones.
FLAG_WEAK_POOLED = 32768

FLAG_BITS = {
    "OUTSIDE": FLAG_OUTSIDE,
    "NEVER_LIT": FLAG_NEVER_LIT,
    "FEW_LIT": FLAG_FEW_LIT,
    "AMBIGUOUS": FLAG_AMBIGUOUS,
    "LOW_MARGIN": FLAG_LOW_MARGIN,
    "ILL_CONDITIONED": FLAG_ILL_CONDITIONED,
    "SATURATED": FLAG_SATURATED,
    "DARK": FLAG_DARK,
    "UNSEPARATED": FLAG_UNSEPARATED,
    "FIT_FAILED": FLAG_FIT_FAILED,
    "SKY_FALLBACK": FLAG_SKY_FALLBACK,
    "GRAZING_ONLY": FLAG_GRAZING_ONLY,
    "GROUND_PRIOR": FLAG_GROUND_PRIOR,
    "LEVEL_GROUND_SKY": FLAG_LEVEL_GROUND_SKY,
    "PRIOR_ONLY": FLAG_PRIOR_ONLY,
    "WEAK_POOLED": FLAG_WEAK_POOLED,
}

_LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)

#: Compression of the per-frame diffuse/ and specular/ EXRs. Measured on 1 MP float32 frames
#: with sensor-like noise (bench_outdoor part 2 data): none 31 ms / 12.0 MB, RLE 63 ms / 11.6 MB
#: (diffuse) and 6.5 MB (specular, half zeros), ZIPS 187 ms, ZIP 224 ms / 11.2 and 6.4 MB.
#: Noisy float mantissas do not deflate, so ZIP costs 3.5x the time of RLE for 3-7 % smaller
#: files; RLE still packs the zero and NaN runs (specular, background). Lossless either way.
FRAME_COMPRESSION = "rle"

#: Relative residual at which the height stage's PCG solve stops (see the height stage).
HEIGHT_TOLERANCE = 1e-4

#: Threads writing the per-frame EXRs in `OutdoorResult.save`. OpenEXR's Python binding
#: releases the GIL for part of a write and ``fsync`` for all of it: 24 x 2 frames of 1 MP
#: (RLE) took 10.75 s on one thread and 9.71 s on two (median of 3, load average 8 on the
#: 2-core machine, so the overlap had little CPU to use).
FRAME_WRITE_THREADS = 2

#: ``spill="auto"`` keeps the diffuse stack and the sky-free frames on disk from this size of
#: one stack up [bytes]: 24 frames of about 0.2 MP. Below it they stay in memory (plain arrays).
SPILL_MIN_BYTES = 64 * 2**20


# ---------------------------------------------------------------------------------------------
# Input
# ---------------------------------------------------------------------------------------------


@dataclass
class OutdoorInput:
    """What the pipeline needs of a timelapse (a `Timelapse` or arrays).

    Attributes
    ----------
    frames : (F, H, W, 3) float32
        Linear radiance, exposure-normalised.
    sun_cam : (F, 3) float
        Unit vectors toward the sun, camera frame.
    saturated : (F, H, W) bool
        Clipped samples.
    sun_elevation_deg : (F,) float or None
        Apparent sun elevation [degrees] (air mass, clear-sky prior).
    camera_from_enu : (3, 3) or None
        Rotation ENU -> camera (world up in the camera frame for the sky model).
    camera : object or None
        A `solargonio.camera.Camera` (pinhole integration) or None (orthographic).
    mask : (H, W) bool or None
        Object pixels if known.
    times : list of datetime or None
    site : tuple or None
        (latitude [deg], longitude [deg], altitude [m]).
    source : str
        Folder path or "arrays".
    warnings : list of str
    owns_frames : bool
        True when ``frames`` may be modified in place (not the caller's array).
    """

    frames: np.ndarray
    sun_cam: np.ndarray
    saturated: np.ndarray
    sun_elevation_deg: np.ndarray | None = None
    camera_from_enu: np.ndarray | None = None
    camera: Any = None
    mask: np.ndarray | None = None
    times: list | None = None
    site: tuple | None = None
    source: str = "arrays"
    warnings: list = field(default_factory=list)
    owns_frames: bool = False

    @property
    def n_frames(self) -> int:
        """Number of frames F."""
        return int(self.frames.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) [pixels]."""
        return int(self.frames.shape[1]), int(self.frames.shape[2])

    def up_cam(self) -> np.ndarray | None:
        """World up (ENU z) in the camera frame, or None if the orientation is unknown."""
        if self.camera_from_enu is None:
            return None
        return np.asarray(self.camera_from_enu, float) @ np.array([0.0, 0.0, 1.0])


def input_from_arrays(
    frames,
    sun_cam,
    *,
    saturated=None,
    sun_elevation_deg=None,
    camera_from_enu=None,
    camera=None,
    mask=None,
    times=None,
    site=None,
) -> OutdoorInput:
    """Build the pipeline input from arrays (the Python API without a folder).

    Parameters
    ----------
    frames : (F, H, W, 3) float
        Linear radiance [frame units]; not modified (the pipeline copies it once).
    sun_cam : (F, 3) float
        Unit vectors toward the sun, OpenCV camera frame.
    saturated : (F, H, W) bool, optional
    sun_elevation_deg : (F,), optional
        [degrees]; default from ``sun_cam`` and ``camera_from_enu`` when given.
    camera_from_enu : (3, 3), optional
    camera : solargonio.camera.Camera, optional
    mask : (H, W) bool, optional
    times, site : optional
        Recorded in the report.
    """
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise InputError(f"frames: expected a (F, H, W, 3) stack, got shape {frames.shape}")
    F, H, W, _ = frames.shape
    sun = np.asarray(sun_cam, dtype=np.float64)
    if sun.shape != (F, 3):
        raise InputError(f"sun_cam: expected shape ({F}, 3), got {sun.shape}")
    norm = np.linalg.norm(sun, axis=1)
    if not np.all(np.isfinite(norm)) or np.any(norm < 1e-6):
        raise InputError("sun_cam: every frame needs a finite, non-zero sun vector")
    sun = sun / norm[:, None]
    if saturated is None:
        saturated = np.zeros((F, H, W), dtype=bool)
    saturated = np.asarray(saturated, dtype=bool)
    if saturated.shape != (F, H, W):
        raise InputError(f"saturated: expected shape {(F, H, W)}, got {saturated.shape}")
    if camera_from_enu is None and camera is not None:
        camera_from_enu = getattr(camera, "camera_from_enu", None)
    if sun_elevation_deg is None and camera_from_enu is not None:
        up = np.asarray(camera_from_enu, float) @ np.array([0.0, 0.0, 1.0])
        sun_elevation_deg = np.degrees(np.arcsin(np.clip(sun @ up, -1, 1)))
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (H, W):
            raise InputError(f"mask: expected shape {(H, W)}, got {mask.shape}")
    return OutdoorInput(
        frames=frames,
        sun_cam=sun,
        saturated=saturated,
        sun_elevation_deg=None
        if sun_elevation_deg is None
        else np.asarray(sun_elevation_deg, float),
        camera_from_enu=None if camera_from_enu is None else np.asarray(camera_from_enu, float),
        camera=camera,
        mask=mask,
        times=list(times) if times is not None else None,
        site=tuple(site) if site is not None else None,
        source="arrays",
        owns_frames=False,
    )


def input_from_scene(scene, *, with_mask: bool = True) -> OutdoorInput:
    """Pipeline input from a `solargonio.synth.SyntheticScene` (outdoor), exposure removed."""
    frames = np.asarray(scene.frames, dtype=np.float32)
    exp = getattr(scene, "exposure", None)
    if exp is not None and not np.allclose(exp, 1.0):
        frames = (frames / np.asarray(exp, np.float32)[:, None, None, None]).astype(np.float32)
    elev = None
    if getattr(scene, "sun_enu", None) is not None:
        elev = np.degrees(np.arcsin(np.clip(np.asarray(scene.sun_enu)[:, 2], -1, 1)))
    inp = input_from_arrays(
        frames,
        scene.light_dirs,
        saturated=scene.saturated,
        sun_elevation_deg=elev,
        camera_from_enu=getattr(scene, "camera_from_enu", None),
        camera=getattr(scene, "camera", None),
        mask=scene.mask if with_mask else None,
        times=getattr(scene, "times", None),
        site=getattr(scene, "site", None),
    )
    return inp


def _from_timelapse(tl, source: str) -> OutdoorInput:
    frames = np.asarray(tl.frames, dtype=np.float32)
    cam = getattr(tl, "camera", None)
    inp = OutdoorInput(
        frames=np.ascontiguousarray(frames),
        sun_cam=np.asarray(tl.sun_cam, dtype=np.float64),
        saturated=np.asarray(tl.saturated, dtype=bool),
        sun_elevation_deg=np.asarray(getattr(tl, "sun_elevation_deg", None), float)
        if getattr(tl, "sun_elevation_deg", None) is not None
        else None,
        camera_from_enu=getattr(cam, "camera_from_enu", None) if cam is not None else None,
        camera=cam,
        mask=getattr(tl, "mask", None),
        times=list(getattr(tl, "times", []) or []) or None,
        site=tuple(tl.site) if getattr(tl, "site", None) is not None else None,
        source=source,
        warnings=list(getattr(tl, "warnings", []) or []),
        # A Timelapse the caller passed stays theirs (copied before the in-place sky removal);
        # `_load` marks a timelapse it read from a folder itself as owned.
        owns_frames=frames is not tl.frames,
    )
    return inp


def _load(timelapse_or_folder, min_sun_elevation_deg: float) -> OutdoorInput:
    obj = timelapse_or_folder
    if isinstance(obj, OutdoorInput):
        return obj
    if isinstance(obj, (str, os.PathLike)):
        folder = Path(obj)
        if not folder.is_dir():
            raise InputError(
                f"{folder}: not a folder; give a timelapse folder (frames/ + frames.csv)"
            )
        from solargonio.timelapse import load_timelapse

        tl = load_timelapse(folder, min_sun_elevation_deg=min_sun_elevation_deg)
        inp = _from_timelapse(tl, str(folder))
        inp.owns_frames = True
        mask_file = folder / "mask.png"
        if inp.mask is None and mask_file.is_file():
            from PIL import Image

            m = np.asarray(Image.open(mask_file).convert("L")) > 127
            if m.shape != inp.shape:
                raise InputError(
                    f"{mask_file}: size {m.shape[::-1]} differs from the frames' {inp.shape[::-1]}"
                )
            inp.mask = m
        return inp
    if hasattr(obj, "light_dirs") and hasattr(obj, "normals") and hasattr(obj, "kd"):
        return input_from_scene(obj)
    if hasattr(obj, "frames") and hasattr(obj, "sun_cam"):
        return _from_timelapse(obj, "timelapse")
    raise InputError(
        "run_outdoor: give a timelapse folder, a Timelapse, a SyntheticScene or input_from_arrays(...)"
    )


# ---------------------------------------------------------------------------------------------
# Result
# ---------------------------------------------------------------------------------------------


@dataclass
class StageRecord:
    """One pipeline stage in report.json: ``status`` is "run" or "skipped"."""

    name: str
    status: str
    reason: str = ""
    seconds: float = 0.0
    stats: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {
            "name": self.name,
            "status": self.status,
            "reason": self.reason,
            "seconds": round(self.seconds, 4),
            "stats": _jsonable(self.stats),
        }


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if hasattr(obj, "isoformat"):
        return obj.isoformat()
    return obj


@dataclass
class OutdoorResult:
    """Everything `run_outdoor` recovers, with `save` writing issue 5's output contract.

    Attributes
    ----------
    normals : (H, W, 3) float32
        Unit normals, OpenCV camera frame, NaN where unknown.
    albedo : (H, W, 3) float32
        Sun-diffuse reflectance K_D^sun per band [frame units at the mean sun irradiance],
        NaN where unknown.
    confidence : (H, W) float32
        In [0, 1]; NaN outside the mask. Product of a conditioning term
        ``1 / (1 + (uncertainty_deg / 5)^2)``, a lit-frames term ``min(1, lit / (2 min_lit))``,
        a model-fit term ``1 / (1 + (residual_rms / (3 sigma))^2)`` (sigma the fit's typical
        residual: the uncertainty assumes the Lambertian model holds, the residual says where
        it does not), 0.5 where the normal rests on the albedo prior (two-fold pixel), 0.5 for
        a low ambiguity margin, 0.5 for an unseparated or saturated pixel; 0 where the normal
        is unknown.
    flags : (H, W) uint16
        ``FLAG_*`` bits.
    sky : (H, W, 3) float32
        The day-mean sky term removed per pixel [frame units] (0 when none); NaN outside.
    height : (H, W) float32 or None
        Height toward the camera [pixel units orthographic], NaN where unknown.
    mesh : solargonio.mesh.Mesh or None
    diffuse : (F, H, W, 3) float32 ndarray or numpy.memmap
        Sun-diffuse component (sky removed, highlights removed); NaN outside the mask. A
        ``numpy.memmap`` of an anonymous temporary file when the run spilled its stacks (see
        ``spill`` in `run_outdoor`): read it like an array (``result.diffuse[f]``); it is not
        in memory until read, and ``np.array(result.diffuse)`` loads all of it. Writing into it
        changes what `save` writes. The file is deleted with the result.
    frames_no_sky : (F, H, W, 3) float32 ndarray or numpy.memmap
        The frames with the sky removed (specular = frames_no_sky - diffuse); spilled like
        ``diffuse``.
    illuminant : (F, 3) float32
        Sun colour per frame (unit sum) used as K_S.
    irradiance : (F,) float32
        Relative sun irradiance per frame (mean 1).
    sun_cam : (F, 3) float
    stages : list of StageRecord
    report : dict
        report.json content.
    sky_estimate, separation, fit, thesis, ambiguity, integration
        The stage results (None when skipped).
    fit_valid : (F, H, W) bool
        The samples the normal fit used (unclipped, not called highlights): with
        ``frames_no_sky`` it is exactly what the normal stage saw.
    """

    normals: np.ndarray
    albedo: np.ndarray
    confidence: np.ndarray
    flags: np.ndarray
    sky: np.ndarray
    height: np.ndarray | None
    mesh: Any
    diffuse: np.ndarray
    frames_no_sky: np.ndarray
    illuminant: np.ndarray
    irradiance: np.ndarray
    sun_cam: np.ndarray
    mask: np.ndarray
    stages: list
    report: dict
    sky_estimate: Any = None
    separation: Any = None
    fit: Any = None
    thesis: Any = None
    ambiguity: Any = None
    integration: Any = None
    geometry: Any = None
    fit_valid: np.ndarray | None = None
    spills: dict = field(default_factory=dict, repr=False)
    """The `solargonio._spill.SpilledStack` behind each spilled stack attribute (by name)."""

    def stage(self, name: str) -> StageRecord | None:
        """The record of stage ``name``."""
        return next((s for s in self.stages if s.name == name), None)

    def frame_of(self, name: str, f: int) -> np.ndarray:
        """Frame ``f`` (H, W, 3) of the stack attribute ``name`` ("diffuse" or
        "frames_no_sky") as an in-memory array. A spilled stack is read from its file without
        mapping it, so reading every frame in turn keeps one frame in memory."""
        arr = getattr(self, name)
        spill = self.spills.get(name)
        if spill is not None and spill.backs(arr):
            return spill.read_frame(f)
        return np.asarray(arr[f])

    def pixel_of(self, name: str, y: int, x: int) -> np.ndarray:
        """The (F, 3) sequence of pixel (row ``y``, column ``x``) of the stack attribute
        ``name``, read like `frame_of` (a spilled stack is not mapped)."""
        arr = getattr(self, name)
        spill = self.spills.get(name)
        if spill is not None and spill.backs(arr):
            return spill.read_pixel(y, x)
        return np.array(arr[:, y, x])

    def specular_frame(self, f: int) -> np.ndarray:
        """Specular component of frame ``f`` (H, W, 3): sky-free frame minus diffuse."""
        return self._specular(self.frame_of("frames_no_sky", f), self.frame_of("diffuse", f))

    def _specular(self, no_sky: np.ndarray, diffuse: np.ndarray) -> np.ndarray:
        return self._specular_of_difference(no_sky - np.nan_to_num(diffuse, nan=0.0))

    def _specular_of_difference(self, spec: np.ndarray) -> np.ndarray:
        """`_specular` from ``no_sky - nan_to_num(diffuse)`` (modified in place)."""
        spec[~self.mask] = np.nan
        if self.separation is None:
            spec[self.mask] = 0.0
        return spec.astype(np.float32, copy=False)

    def _specular_and_energy(self, no_sky: np.ndarray, diffuse: np.ndarray):
        """One frame's `_specular` (H, W, 3) and its specular energy per pixel (H, W), the
        channel sum of ``no_sky - nan_to_num(diffuse)`` with NaN as 0 (what `_sample_pixels`
        ranks pixels by), in one pass of `_core.specular_frame` on float32 C-contiguous frames
        (the five NumPy passes of `_specular_and_energy_numpy` cost the writer threads
        ~70 ms CPU a 1 MP frame; the same bits)."""
        if all(a.dtype == np.float32 and a.flags.c_contiguous for a in (no_sky, diffuse)):
            from solargonio import _core

            return _core.specular_frame(
                no_sky,
                diffuse,
                np.ascontiguousarray(self.mask, dtype=bool),
                self.separation is not None,
            )
        return self._specular_and_energy_numpy(no_sky, diffuse)

    def _specular_and_energy_numpy(self, no_sky: np.ndarray, diffuse: np.ndarray):
        """`_specular_and_energy` in NumPy (any dtype; the reference of its tests)."""
        difference = no_sky - np.nan_to_num(diffuse, nan=0.0)
        energy = np.nansum(difference, axis=-1)
        return self._specular_of_difference(difference), energy

    def save(
        self,
        out,
        *,
        html: bool = True,
        per_frame: bool = True,
        frame_compression: str = FRAME_COMPRESSION,
        frame_threads: int | None = None,
    ) -> Path:
        """Write the output contract into ``out`` atomically (nothing half-written).

        Files: normals.exr (RGB = xyz), albedo.exr, confidence.exr, flags.exr, sky.exr,
        height.exr, mesh.ply, diffuse/NNNN.exr, specular/NNNN.exr, report.json, report.html.
        Every map has the frames' width and height. Maps are ZIP-compressed; the per-frame
        files use ``frame_compression`` (any `solargonio.io.write_exr` compression; default
        `FRAME_COMPRESSION`, lossless). ``frame_threads`` writes the per-frame files on that
        many threads (default `FRAME_WRITE_THREADS`).
        """
        out = Path(out)
        t0 = time.perf_counter()
        _release_freed_memory()
        workers = FRAME_WRITE_THREADS if frame_threads is None else int(frame_threads)
        pool = None
        if workers > 1:
            from concurrent.futures import ThreadPoolExecutor

            pool = ThreadPoolExecutor(workers)
        with single_threaded_blas(), OutputDir(out) as stage:
            try:
                # The files go to the writer threads (OpenEXR's encoding and the disk release
                # the GIL) while this thread draws the report's figures: at 1 MP the writes
                # and the figures were each ~3 s one after the other.
                jobs = self._write_files(stage, pool, per_frame, frame_compression)
                spec_energy = jobs.pop("spec_energy")
                report_html = _html_report(self, spec_energy) if html else None
                if not html:
                    spec_energy()  # the frames' writes, waited for
                for job in jobs.values():
                    job.result()
            finally:
                if pool is not None:
                    pool.shutdown()
            rep = dict(self.report)
            rep["files"] = (
                sorted(str(p.relative_to(stage)) for p in stage.rglob("*") if p.is_file())
                + ["report.json"]
                + (["report.html"] if html else [])
            )
            rep["timings_s"] = dict(
                rep.get("timings_s", {}), save=round(time.perf_counter() - t0, 4)
            )
            peak = _peak_rss_mb()
            if peak is not None:
                rep["peak_rss_mb"] = dict(rep.get("peak_rss_mb", {}), save=round(peak, 1))
            (stage / "report.json").write_text(json.dumps(_jsonable(rep), indent=2))
            if report_html is not None:
                report_html.save(stage / "report.html")
        return out

    def _write_files(self, stage: Path, pool, per_frame: bool, frame_compression: str) -> dict:
        """Start writing the maps, the mesh and the per-frame files into ``stage`` on ``pool``
        (a thread pool, or None to write here and now). Returns the jobs (futures with a
        ``result()``) by name and, under ``"spec_energy"``, a function that waits for the
        frames and returns the specular energy per pixel the report picks pixels by (summed
        in frame order as the frames come; None without ``per_frame``)."""
        from solargonio.io import write_exr

        class _Done:  # a job run at once (no pool)
            def result(self):
                return None

        def submit(fn, *args, **kwargs):
            if pool is None:
                fn(*args, **kwargs)
                return _Done()
            return pool.submit(fn, *args, **kwargs)

        H, W = self.mask.shape
        height = self.height if self.height is not None else np.full((H, W), np.nan, np.float32)
        maps = {
            "normals.exr": (self.normals, {"frame": "opencv-camera"}),
            "albedo.exr": (self.albedo, None),
            "confidence.exr": (self.confidence, None),
            "flags.exr": (self.flags.astype(np.uint32), {"flag_bits": FLAG_BITS}),
            "sky.exr": (self.sky, None),
            "height.exr": (height.astype(np.float32), None),
        }
        jobs = {
            name: submit(write_exr, stage / name, array, header=header)
            for name, (array, header) in maps.items()
        }
        if self.mesh is not None:
            jobs["mesh.ply"] = submit(self.mesh.save, stage / "mesh.ply")
        if not per_frame:
            jobs["spec_energy"] = lambda: None
            return jobs
        (stage / "diffuse").mkdir()
        (stage / "specular").mkdir()

        def write_frame(f: int) -> np.ndarray:
            diffuse = self.frame_of("diffuse", f)
            write_exr(stage / "diffuse" / f"{f:04d}.exr", diffuse, compression=frame_compression)
            # The report's specular energy per pixel (`_sample_pixels`) with the specular file,
            # while the frame is at hand: no second pass over the stacks.
            specular, energy = self._specular_and_energy(self.frame_of("frames_no_sky", f), diffuse)
            diffuse = None
            write_exr(stage / "specular" / f"{f:04d}.exr", specular, compression=frame_compression)
            return energy

        frames = range(self.diffuse.shape[0])
        # The bar counts finished frames (its text may be held back while the writers silence
        # OpenEXR's output on the process's stderr).
        done = (map if pool is None else pool.map)(write_frame, frames)
        bar = progress.progress(done, "writing frames", len(frames), "frame")

        def spec_energy() -> np.ndarray:
            # Summed as the frames come (in frame order, as `_sample_pixels` sums): a list of
            # all frames' energies was 96 MB at 1 MP.
            total = np.zeros(self.mask.shape, np.float32)
            for e in bar:
                total += e
            return total

        jobs["spec_energy"] = spec_energy
        return jobs

    def summary(self) -> dict:
        """The ``--json`` summary: statistics and stages."""
        return _jsonable(
            {
                "stages": [s.to_dict() for s in self.stages],
                "statistics": self.report.get("statistics", {}),
            }
        )


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


def _luminance(stack: np.ndarray) -> np.ndarray:
    return np.tensordot(stack, _LUMA, axes=([-1], [0])).astype(np.float32, copy=False)


def _masked_luminance(stack: np.ndarray, valid: np.ndarray, out=None):
    """``(lum, valid & isfinite(lum))`` with ``lum`` 0 at the invalid samples, frame by frame
    (F, H, W) float32 and bool; ``out`` (a previous ``lum``) is reused: no stack-sized
    temporaries besides the result."""
    F = stack.shape[0]
    lum = np.empty(stack.shape[:3], np.float32) if out is None else out
    ok = np.empty(stack.shape[:3], bool)
    for f in range(F):
        np.matmul(stack[f], _LUMA, out=lum[f])
        np.isfinite(lum[f], out=ok[f])
        ok[f] &= valid[f]
        lum[f][~ok[f]] = 0.0
    return lum, ok


def _lit_counts(normals, sun_cam, valid, saturated, min_cos=0.05):
    """Per pixel, frames with ``n . s > min_cos`` that are valid / saturated: ((H, W), (H, W))
    int32, frame by frame (no (F, H, W) cosine array)."""
    n = np.nan_to_num(np.asarray(normals, np.float32))
    sun = np.asarray(sun_cam, np.float32)
    lit_valid = np.zeros(n.shape[:2], np.int32)
    lit_sat = np.zeros(n.shape[:2], np.int32)
    for f in range(sun.shape[0]):
        lit = (n @ sun[f]) > min_cos
        lit_valid += lit & valid[f]
        lit_sat += lit & saturated[f]
    return lit_valid, lit_sat


def _noise_sigma(frames: np.ndarray, mask: np.ndarray) -> float:
    return sky._noise_sigma(frames, mask)


def clear_sky_irradiance(elevation_deg) -> tuple[np.ndarray, np.ndarray]:
    """Relative clear-sky direct-normal and diffuse irradiance (pvlib simplified Solis).

    Returns ``(dni, dhi)``, each normalised to mean 1 over the frames; NaN-free (elevations at
    or below 0 give 0). Used as priors: the data decide (the pipeline re-estimates the
    per-frame irradiance from the pixels). pvlib's model without importing pvlib
    (`solargonio.sun.clear_sky_solis`: the same bits, a second less per run).
    """
    el = np.asarray(elevation_deg, dtype=float)
    cs = clear_sky_solis(np.clip(el, 0.5, 90.0))
    dni = np.where(el > 0, np.asarray(cs["dni"], float), 0.0)
    dhi = np.where(el > 0, np.asarray(cs["dhi"], float), 0.0)
    dni = dni / max(dni.mean(), 1e-12)
    dhi = dhi / max(dhi.mean(), 1e-12)
    return np.nan_to_num(dni), np.nan_to_num(dhi)


#: Ground albedo assumed by the first-pass fit's ground-bounce term (typical grass/soil/asphalt
#: 0.1-0.3); only used to find shadow frames, the sky stage then measures the real environment.
FIRST_PASS_GROUND_ALBEDO = 0.2


#: The first-pass fit does not grow cast-shadow runs over neighbouring dark frames (the final
#: fit does, `fit_normals`'s ``cast_grow_sigmas``): its data still hold the sky, which its
#: clear-sky model only approximates, so "dark" is ill defined there. Measured on the bench
#: scenes (solstice, 4 seeds): growing in the first pass too made the pixels without a cast
#: shadow worse at 0 deg N (4.83 -> 5.22 deg mean) through the sky stage.
FIRST_PASS_CAST_RUNS = {"cast_grow_sigmas": math.inf, "cast_dark_sigmas": math.inf}


def clear_sky_ratio(elevation_deg) -> np.ndarray:
    """Clear-sky diffuse-horizontal over direct-normal irradiance, DHI/DNI (pvlib simplified
    Solis, `solargonio.sun.clear_sky_solis`), per frame [-]; the sky's strength relative to the
    sun for the first-pass fit."""
    el = np.clip(np.asarray(elevation_deg, dtype=float), 0.5, 90.0)
    cs = clear_sky_solis(el)
    dni = np.maximum(np.asarray(cs["dni"], float), 1e-6)
    return np.nan_to_num(np.asarray(cs["dhi"], float) / dni)


def _call_fit(
    intensity, sun_cam, irradiance, mask, valid, view=None, min_lit=4, max_unc=10.0, **extra
):
    """`solargonio.normals.fit_normals` with the per-frame irradiance estimated jointly.

    The clear-sky irradiance is the starting point and sets the scale; the data decide
    (``estimate_irradiance=True``).
    """
    from solargonio import normals as normals_mod

    return normals_mod.fit_normals(
        np.ascontiguousarray(intensity, dtype=np.float32),
        np.ascontiguousarray(sun_cam, dtype=np.float32),
        irradiance=None if irradiance is None else np.asarray(irradiance, np.float64),
        mask=mask,
        valid=valid,
        view=view,
        estimate_irradiance=extra.pop("estimate_irradiance", True),
        min_lit=max(3, int(min_lit)),
        max_uncertainty_deg=float(max_unc),
        **extra,
    )


#: The first-pass fit (only for shadow frames) runs on blocks of pixels when the image has
#: more than this many: its normals are needed to a few degrees, not per pixel.
FIRST_PASS_MAX_PIXELS = 150_000


#: The first fit's sky + ground-bounce model lets a ground-facing normal that the sun never
#: reaches explain an up-facing pixel's samples (the bounce follows the ground's irradiance,
#: which follows the sun): that mirror image makes a pixel "ambiguous" only when the sun lights
#: it in at least this many frames (``fit_normals(mirror_min_direct=)``); otherwise the pixel
#: is flagged ``BOUNCE_MIRROR`` and `_decide_bounce_readings` picks the reading. Measured
#: (bench_outdoor scenes, 0/40/65 deg N solstice): the dark stripes of the ground's texture
#: were read as bounce-lit undersides, given a sky ~6x too large and lost (65 deg N coverage
#: 0.65).
FIRST_PASS_MIRROR_MIN_DIRECT = 3

#: Neighbour decision between the two readings of a ``BOUNCE_MIRROR`` pixel of the first fit
#: (`_decide_bounce_readings`): a reading continues a decided 8-neighbour at the cost
#: ``(angle / BOUNCE_NORMAL_SCALE_DEG)^2 + (ln(albedo ratio) / BOUNCE_ALBEDO_SCALE)^2``: the
#: scales of a smooth surface (a few degrees per pixel) and of texture (ln 2); the two readings
#: differ by far more (~100-150 deg, and a ~1/(rho (1 - n.u)/2) ~ 5x albedo).
BOUNCE_NORMAL_SCALE_DEG = 20.0
BOUNCE_ALBEDO_SCALE = math.log(2.0)


def _bounce_reading(fit, lum, valid, sun_cam, kwargs) -> tuple[np.ndarray, np.ndarray]:
    """The ground-facing reading of every pixel: the fit's normal mirrored about the path plane,
    its albedo refitted on the valid samples under the kernel's sky + ground model
    ``E_f (max(0, n.s_f) + k_f (1 + n.u)/2 + rho (max(0, u.s_f) + k_f) (1 - n.u)/2)``."""
    n = np.nan_to_num(np.asarray(fit.normals, np.float64))
    pole = np.asarray(fit.pole_cam, np.float64)
    nb = n - 2.0 * (n @ pole)[..., None] * pole
    up = np.asarray(kwargs["up_cam"], np.float64)
    k = np.asarray(kwargs["sky_ratio"], np.float64)
    rho = float(kwargs.get("ground_albedo", 0.0))
    E = np.asarray(fit.irradiance, np.float64)
    S = np.asarray(sun_cam, np.float64)
    ground = rho * (np.clip(S @ up, 0.0, None) + k)
    nu = nb @ up
    num = np.zeros(nu.shape)
    den = np.zeros(nu.shape)
    for f in range(S.shape[0]):  # frame by frame: no (F, H, W) float64 temporaries
        g = E[f] * (np.clip(nb @ S[f], 0.0, None) + k[f] * (1 + nu) / 2 + ground[f] * (1 - nu) / 2)
        num += np.where(valid[f], g * lum[f], 0.0)
        den += np.where(valid[f], g * g, 0.0)
    alb = np.where(den > 0, num / np.maximum(den, 1e-300), np.nan)
    return nb.astype(np.float32), np.where(alb > 0, alb, np.nan).astype(np.float32)


def _shifted(x: np.ndarray, dy: int, dx: int, fill) -> np.ndarray:
    """``x`` moved so that ``out[y, x] = x[y + dy, x + dx]`` (``fill`` off the image)."""
    H, W = x.shape[:2]
    out = np.full_like(x, fill)
    ys, yd = (
        (slice(dy, None), slice(None, H - dy)) if dy >= 0 else (slice(None, dy), slice(-dy, None))
    )
    xs, xd = (
        (slice(dx, None), slice(None, W - dx)) if dx >= 0 else (slice(None, dx), slice(-dx, None))
    )
    out[yd, xd] = x[ys, xs]
    return out


def _decide_bounce_readings(fit, lum, valid, sun_cam, kwargs, max_unc):
    """Normals and albedo of the first fit with each ``BOUNCE_MIRROR`` pixel set to the reading
    (directly lit, or ground-facing and lit by the bounce alone) that continues its neighbours.

    One pixel's samples cannot tell the two apart (both follow the ground's irradiance); the
    surface around it can: a dark stripe of the ground's texture continues the up-facing ground
    beside it with a similar albedo, an object's underside continues the object's lower side
    (whose normals the sun determines) with the object's albedo. Pixels are decided in rings
    grown from the determined ones (unique fit within ``max_unc``), each by its cheapest decided
    8-neighbour (``BOUNCE_*_SCALE``); pixels no ring reaches keep the directly lit reading.

    Returns ``(normals, albedo, bounce)``: (H, W, 3), (H, W) and the (H, W) bool map of the
    pixels set to the ground-facing reading.
    """
    from solargonio.normals import FitFlag

    n = np.array(fit.normals, np.float32)
    a = np.array(_albedo_of(fit), np.float32)
    pending = (np.asarray(fit.flags) & int(FitFlag.BOUNCE_MIRROR)) != 0
    chose_bounce = np.zeros(pending.shape, bool)
    if not pending.any() or "up_cam" not in kwargs or "sky_ratio" not in kwargs:
        return n, a, chose_bounce
    nb, ab = _bounce_reading(fit, lum, valid, sun_cam, kwargs)
    unc = np.nan_to_num(np.asarray(fit.uncertainty_deg, np.float32), nan=np.inf)
    finite = np.all(np.isfinite(n), -1) & (np.nan_to_num(a) > 0)
    decided = ~pending & ~np.asarray(fit.ambiguous, bool) & finite & (unc <= max_unc)
    pending &= finite
    cands = ((n, a), (nb, ab))
    scale = math.radians(BOUNCE_NORMAL_SCALE_DEG)
    offsets = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    while True:
        near = [_shifted(decided, dy, dx, False) for dy, dx in offsets]
        front = pending & np.any(near, axis=0)
        if not front.any():
            break
        best = np.full((2,) + pending.shape, np.inf)
        for (dy, dx), dq in zip(offsets, near, strict=True):
            dq = dq & front
            if not dq.any():
                continue
            nq = _shifted(n, dy, dx, np.nan)
            aq = _shifted(a, dy, dx, np.nan)
            for c, (nc, ac) in enumerate(cands):
                ang = np.arccos(np.clip(np.sum(nc * nq, -1), -1.0, 1.0)) / scale
                la = np.log(np.maximum(ac, 1e-12) / np.maximum(aq, 1e-12)) / BOUNCE_ALBEDO_SCALE
                cost = np.nan_to_num(ang * ang + la * la, nan=np.inf)
                best[c] = np.where(dq, np.minimum(best[c], cost), best[c])
        to_bounce = front & (best[1] < best[0])
        n[to_bounce] = nb[to_bounce]
        a[to_bounce] = ab[to_bounce]
        chose_bounce |= to_bounce
        decided |= front
        pending &= ~front
    return n, a, chose_bounce


def _block_reduce(a: np.ndarray, b: int, how: str) -> np.ndarray:
    """Means ("mean") or all-true ("all") of the b x b blocks of a 2-D array (the last partial
    rows and columns dropped)."""
    h, w = a.shape[0] // b, a.shape[1] // b
    r = a[: h * b, : w * b].reshape(h, b, w, b)
    return r.mean(axis=(1, 3)) if how == "mean" else r.all(axis=(1, 3))


def _first_pass_blocks(lum, valid, mask):
    """The first pass's b x b blocks (b as `_first_fit`'s; None when b is 1): the luminance's
    block means (F, h, w) float32, the blocks whose samples are all valid (F, h, w) bool (None
    without ``valid``) and whose pixels are all in the mask (h, w). Made once for `_first_fit`
    and `_level_ground_blocks`, which had each made the same (0.2-0.4 s CPU at 1 MP)."""
    F, H, W = lum.shape
    b = max(1, int(math.ceil(math.sqrt(H * W / FIRST_PASS_MAX_PIXELS))))
    if b == 1:
        return None
    # frame by frame: the cropped stack would be copied whole to reshape
    lum_b = np.stack([_block_reduce(lum[f], b, "mean") for f in range(F)])
    valid_b = None if valid is None else np.stack([_block_reduce(v, b, "all") for v in valid])
    return np.ascontiguousarray(lum_b, dtype=np.float32), valid_b, _block_reduce(mask, b, "all")


def _first_fit(lum, sun_cam, E_prior, mask, valid, view, min_lit, max_unc, kwargs, blocked=None):
    """First-pass fit for shadow frames, on b x b blocks of a large image (upsampled back).

    Returns ``(fit, normals, albedo, uncertainty_deg, residual_rms)`` at full resolution, the
    ``BOUNCE_MIRROR`` pixels decided by their neighbours (`_decide_bounce_readings`).
    ``blocked`` is `_first_pass_blocks` of the same inputs if already made.
    """
    F, H, W = lum.shape
    b = max(1, int(math.ceil(math.sqrt(H * W / FIRST_PASS_MAX_PIXELS))))
    if b == 1:
        fit = _call_fit(lum, sun_cam, E_prior, mask, valid, view, min_lit, max_unc, **kwargs)
        rr = getattr(fit, "residual_rms", None)
        n, alb, _ = _decide_bounce_readings(fit, lum, valid, sun_cam, kwargs, max_unc)
        return (
            fit,
            n,
            alb,
            getattr(fit, "uncertainty_deg", None),
            None if rr is None else np.asarray(rr, float),
        )
    h, w = H // b, W // b

    def blocks(a, how):
        if a.ndim == 3:  # frame by frame: the cropped stack would be copied whole to reshape
            return np.stack([blocks(a[f], how) for f in range(a.shape[0])])
        r = a[: h * b, : w * b].reshape(h, b, w, b)
        return r.mean(axis=(1, 3)) if how == "mean" else r.all(axis=(1, 3))

    if blocked is None:
        blocked = _first_pass_blocks(lum, valid, mask)
    lum_b, valid_b, mask_b = blocked
    kw = dict(kwargs)
    if "ambient" in kw:
        kw["ambient"] = blocks(kw["ambient"][None], "mean")[0].astype(np.float32)
    view_b = None if view is None else np.ascontiguousarray(view[b // 2 :: b, b // 2 :: b][:h, :w])
    fit = _call_fit(lum_b, sun_cam, E_prior, mask_b, valid_b, view_b, min_lit, max_unc, **kw)

    def up(a):
        a = np.repeat(np.repeat(np.asarray(a), b, axis=0), b, axis=1)
        pad = [(0, H - a.shape[0]), (0, W - a.shape[1])] + [(0, 0)] * (a.ndim - 2)
        return np.pad(a, pad, mode="edge")

    n_b, alb_b, _ = _decide_bounce_readings(fit, lum_b, valid_b, sun_cam, kw, max_unc)
    n = up(n_b).astype(np.float32)
    alb = up(alb_b).astype(np.float32)
    n[~mask] = np.nan
    alb[~mask] = np.nan
    unc = getattr(fit, "uncertainty_deg", None)
    rr = getattr(fit, "residual_rms", None)
    return (
        fit,
        n,
        alb,
        None if unc is None else up(unc).astype(np.float32),
        None if rr is None else up(rr).astype(float),
    )


#: Level-ground sky (`_level_ground`): a pixel's sequence is that of a level Lambertian surface
#: when ``I_f = a E_f max(0, u.s_f) + b E_f k_f`` (sun on a level plane plus the clear-sky
#: profile) explains its lit frames within this fraction of their mean sun level ...
LEVEL_MAX_REL_RESIDUAL = 0.05
#: ... in at least this share of the frames (cast-shadow frames are dropped robustly) ...
LEVEL_MIN_LIT_SHARE = 1.0 / 3.0
#: ... with a sky-to-sun ratio ``b k / a`` (mean k) in this range: physical skies give
#: 0.05-0.5 on a level surface (Mitsuba's Hosek-Wilkie renders: 0.24-0.36 open ground).
LEVEL_SKY_RATIO = (-0.02, 0.6)
#: A level area is the ground when it is large (this share of the mask, at least
#: `LEVEL_MIN_PIXELS`) and low in the image (this share of the mask's lowest tenth along the
#: image's "down", the zenith's projection reversed): level tops of objects are small and high.
LEVEL_MIN_FRACTION = 0.1
LEVEL_MIN_PIXELS = 200
LEVEL_MIN_LOW_SHARE = 0.25
#: Pixels per chunk of the level test (bounds its (F, chunk) float64 temporaries).
LEVEL_CHUNK = 16384


def _level_fit(lum, valid, g, d, noise, iters: int = 4):
    """Per-pixel robust fit of ``I_f = a g_f + b d_f`` on (F, P) samples.

    Frames darker than the fit by more than max(3 sigma, a quarter of the pixel's sun term)
    (cast shadow) or brighter by as much are dropped, four rounds. Returns ``(a, b, n_used,
    relative residual RMS, used)``: (P,) each and the (F, P) frames used; the residual is
    relative to the mean sun term ``a g_f`` over the frames used (inf where undefined).
    """
    # float32 samples, the normal equations' sums as (F,) @ (F, P) products in float64:
    # `_level_ground` on a 256 x 256 x 24 synth scene 0.52 -> 0.33 s against float64 sums.
    obs = np.asarray(lum, np.float32)
    sun_frames = valid & (g[:, None] > 0.05 * float(g.max()))
    w = sun_frames.copy()
    g64, d64 = np.asarray(g, np.float64), np.asarray(d, np.float64)
    gg, dd = g64.astype(np.float32)[:, None], d64.astype(np.float32)[:, None]
    gsq, gd, dsq = g64 * g64, g64 * d64, d64 * d64
    noise3 = np.float32(3.0 * noise)
    a = b = None
    for it in range(iters):
        wf = w.astype(np.float32)
        wobs = (wf * obs).astype(np.float64)
        wf = wf.astype(np.float64)
        a11, a12, a22 = gsq @ wf, gd @ wf, dsq @ wf
        r1, r2 = g64 @ wobs, d64 @ wobs
        det = a11 * a22 - a12 * a12
        ok = det > 1e-12 * np.maximum(a11 * a22, 1e-300)
        with np.errstate(invalid="ignore", divide="ignore"):
            a_new = np.where(ok, (a22 * r1 - a12 * r2) / det, np.nan)
            b_new = np.where(ok, (a11 * r2 - a12 * r1) / det, np.nan)
        if a is not None:  # a round that lost its frames keeps the previous estimate
            keep = ~np.isfinite(a_new)
            a_new[keep], b_new[keep] = a[keep], b[keep]
        a, b = a_new, b_new
        a32, b32 = a.astype(np.float32), b.astype(np.float32)
        resid = obs - (a32[None] * gg + b32[None] * dd)
        tol = np.maximum(noise3, np.float32(0.25) * np.abs(a32)[None] * gg)
        # The first two rounds drop only frames below the fit: a start dragged down by
        # cast-shadow frames (sun term near 0, sky term large) has every lit frame above it.
        w = sun_frames & (resid >= -tol)
        if it >= 2:
            w &= resid <= tol
    n = w.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        wf = w.astype(np.float64)
        rms = np.sqrt(((resid.astype(np.float64) ** 2) * wf).sum(0) / np.maximum(n, 1))
        level = a * (g64 @ wf) / np.maximum(n, 1)
        rel = np.where((n > 0) & (level > 0), rms / level, np.inf)
    return a, b, n, np.nan_to_num(rel, nan=np.inf), w


def _level_ground(lum, valid, sun_cam, irradiance, sky_ratio, up_cam, mask, noise, view=None):
    """The level ground the objects stand on, (H, W) bool; its sun albedo ``a`` and sky
    coefficient ``b`` (H, W, NaN elsewhere) and a report.

    With the ground in the mask (the automatic mask takes it in) the shared sky model of the
    objects is fitted mostly on the ground's shadow samples, whose first-fit normals are poor
    (the sky on an upward surface is the offset the pole component absorbs); the ground's own
    sky is then wrong too. A level Lambertian surface is recognised from its own sequence with
    the camera's known up ``u`` (no normal to fit): ``I_f = a E_f max(0, u.s_f) + b E_f k_f``
    must explain the lit frames (`LEVEL_MAX_REL_RESIDUAL`, `LEVEL_MIN_LIT_SHARE`,
    `LEVEL_SKY_RATIO`; a plane tilted east-west changes the curve's shape, one tilted in the
    meridian mostly its offset, which the sky ratio bounds), the camera must look down at it,
    and the connected area must be large and low in the image (`LEVEL_MIN_FRACTION`,
    `LEVEL_MIN_PIXELS`, `LEVEL_MIN_LOW_SHARE`). Without such an area nothing is returned as
    ground (a user's object mask normally has none).
    """
    from scipy import ndimage

    F, H, W = lum.shape
    info: dict = {"pixels": 0}
    ground = np.zeros((H, W), bool)
    albedo = np.full((H, W), np.nan, np.float32)
    if up_cam is None or sky_ratio is None:
        info["reason"] = "camera orientation or site unknown"
        return ground, albedo, albedo.copy(), info
    up = np.asarray(up_cam, np.float64)
    us = np.clip(np.asarray(sun_cam, np.float64) @ up, 0, None)
    k = np.asarray(sky_ratio, np.float64)
    cand = mask.copy()
    if view is not None:
        cand &= np.asarray(view, np.float64) @ up < 0.0  # the ray goes down: a level plane's top
    idx = np.flatnonzero(cand)
    k_mean = float(np.mean(sky_ratio))
    lum2 = lum.reshape(F, -1)
    val2 = None if valid is None else valid.reshape(F, -1)
    lo, hi = LEVEL_SKY_RATIO
    E = np.asarray(irradiance, np.float64)
    E = E / max(float(E.mean()), 1e-12)
    for round_ in range(2):
        # Round 2 with the day's irradiance read off the level pixels of round 1 (the median
        # of I_f / (a u.s_f + b k_f) over their fitted frames): the test holds on a day whose
        # sun differs from the clear-sky curve it starts from.
        g, d = E * us, E * k
        level = np.zeros(H * W, bool)
        alb = np.full(H * W, np.nan)
        sky_coef = np.full(H * W, np.nan)
        ratios: list[list[np.ndarray]] = [[] for _ in range(F)]
        for c0 in range(0, idx.size, LEVEL_CHUNK):
            ii = idx[c0 : c0 + LEVEL_CHUNK]
            v = np.ones((F, ii.size), bool) if val2 is None else val2[:, ii]
            obs = lum2[:, ii]
            a, b, n, rel, used = _level_fit(obs, v, g, d, noise)
            with np.errstate(invalid="ignore", divide="ignore"):
                ratio = b * k_mean / a
            ok = (
                (a > 0)
                & (n >= max(4, int(math.ceil(LEVEL_MIN_LIT_SHARE * F))))
                & (rel <= LEVEL_MAX_REL_RESIDUAL)
                & (ratio >= lo)
                & (ratio <= hi)
            )
            level[ii] = ok
            alb[ii] = np.where(ok, a, np.nan)
            sky_coef[ii] = np.where(ok, b, np.nan)
            if round_ == 0 and ok.any():
                # the irradiance's medians from at most ~50 000 level pixels (a regular subset)
                sel = np.flatnonzero(ok)[:: max(1, idx.size // 50_000)]
                unit = a[sel][None] * us[:, None] + b[sel][None] * k[:, None]  # (F, n), E = 1
                with np.errstate(invalid="ignore", divide="ignore"):
                    r = np.asarray(obs[:, sel], np.float64) / unit
                for f in range(F):
                    rf = r[f][used[f, sel] & (unit[f] > 0)]
                    ratios[f].append(rf[np.isfinite(rf)])
        if round_ == 1 or level.sum() < LEVEL_MIN_PIXELS:
            break
        E_new = np.array(
            [
                np.median(np.concatenate(rf)) if sum(x.size for x in rf) >= 10 else np.nan
                for rf in ratios
            ]
        )
        if not np.all(np.isfinite(E_new) & (E_new > 0)):
            break
        E = E_new / E_new.mean()
    level = level.reshape(H, W)
    info["level_pixels"] = int(level.sum())
    yy, xx = np.mgrid[0:H, 0:W]
    down = -up[:2]
    if (
        np.linalg.norm(down) > 0.2 and mask.any()
    ):  # "low" has a sense when not looking straight down
        t = (xx * down[0] + yy * down[1]) / np.linalg.norm(down)
        lowest = mask & (t >= np.percentile(t[mask], 90))
    else:
        lowest = mask.copy()
    lab, n_lab = ndimage.label(level, structure=np.ones((3, 3), bool))
    sizes = np.bincount(lab.ravel(), minlength=n_lab + 1)
    min_px = max(LEVEL_MIN_PIXELS, int(LEVEL_MIN_FRACTION * mask.sum()))
    n_low = max(int(lowest.sum()), 1)
    areas = []
    large = []
    for k in np.flatnonzero(sizes[1:] >= min_px) + 1:
        sel = lab == k
        low_share = float((lowest & sel).sum() / n_low)
        accepted = low_share >= LEVEL_MIN_LOW_SHARE
        areas.append(
            {"pixels": int(sizes[k]), "low_share": round(low_share, 3), "accepted": accepted}
        )
        large.append(sel)
        if accepted:
            ground |= sel
    if ground.any():
        # Once the ground is found, the other large level areas are ground too (the ground
        # beyond the objects that cut it). Measured on synth (lat 40 solstice, 96 px): left in
        # the objects' model, that far ground's normals went 3.29 -> 5.37 deg.
        for row, sel in zip(areas, large, strict=True):
            if not row["accepted"]:
                row.update(accepted=True, joined="level area besides the ground")
                ground |= sel
    if ground.any() and (mask & ~ground).sum() < LEVEL_MIN_PIXELS:
        info["reason"] = "the mask is nearly all level ground: one sky model for all"
        ground[:] = False
    albedo = np.where(ground, alb.reshape(H, W), np.nan).astype(np.float32)
    sky_coef = np.where(ground, sky_coef.reshape(H, W), np.nan).astype(np.float32)
    info.update(pixels=int(ground.sum()), areas=areas, irradiance=np.round(E, 4).tolist())
    return ground, albedo, sky_coef, info


def _level_ground_blocks(
    lum, valid, sun_cam, irradiance, sky_ratio, up_cam, mask, noise, view, blocked=None
):
    """`_level_ground` on b x b block means of a large image (as `_first_fit`: at most
    `FIRST_PASS_MAX_PIXELS` blocks), the maps repeated back to full size (a block is level
    when all its pixels are valid and in the mask and its mean sequence passes the test; the
    noise of a mean of b^2 pixels is sigma / b). Small images: per pixel. ``blocked`` is
    `_first_pass_blocks` of the same inputs if already made."""
    F, H, W = lum.shape
    b = max(1, int(math.ceil(math.sqrt(H * W / FIRST_PASS_MAX_PIXELS))))
    if b == 1:
        return _level_ground(lum, valid, sun_cam, irradiance, sky_ratio, up_cam, mask, noise, view)
    h, w = H // b, W // b
    if blocked is None:
        blocked = _first_pass_blocks(lum, valid, mask)
    lum_b, valid_b, mask_b = blocked
    view_b = None if view is None else np.ascontiguousarray(view[b // 2 :: b, b // 2 :: b][:h, :w])
    ground, alb, coef, info = _level_ground(
        lum_b, valid_b, sun_cam, irradiance, sky_ratio, up_cam, mask_b, noise / b, view_b
    )

    def up(a, fill):
        a = np.repeat(np.repeat(a, b, axis=0), b, axis=1)
        return np.pad(a, [(0, H - a.shape[0]), (0, W - a.shape[1])], constant_values=fill)

    ground = up(ground, False) & mask
    info["block_px"] = b
    info["pixels"] = int(ground.sum())
    if ground.any() and (mask & ~ground).sum() < LEVEL_MIN_PIXELS:
        ground[:] = False
        info["pixels"] = 0
    alb = np.where(ground, up(alb, np.nan), np.nan).astype(np.float32)
    coef = np.where(ground, up(coef, np.nan), np.nan).astype(np.float32)
    return ground, alb, coef, info


#: A first-fit pixel gives no shadow frames when its residual RMS is more than this many times
#: the mask's median both as it is and relative to its albedo (see `_reliable_first_fit`).
FIRST_PASS_RELIABLE_RATIO = 3.0


def _reliable_first_fit(residual_rms, albedo, mask) -> np.ndarray:
    """Pixels whose first fit is good enough to say which frames are in shadow, (H, W) bool.

    A fit is poor when its residual RMS is far above the typical one, `FIRST_PASS_RELIABLE_RATIO`
    times the mask's median, both in frame units *and relative to the pixel's albedo*. The
    absolute test alone takes its "typical" from the largest surface in the mask: a large dark
    matte ground (the automatic mask takes it in) fits the first pass's model closely, while the
    first fit's model error on glossy objects scales with their brightness. Measured on the
    Mitsuba renders, lat40 solstice with the ground in the mask: 39 % of the object pixels
    passed the absolute test (95 % without the ground), the median residual of the objects'
    fits was 3.9x the ground's, relative to albedo 1.7x; the pixels that lost their shadow
    frames took the shared sky model's term and came back 28.6 deg off (8.7 with the objects
    alone). A pixel far off in both terms is still out.
    """
    if residual_rms is None:
        return mask.copy()
    # Unknown is +inf: it counts in the median as the worst fit (as measured, see above), and
    # not as nan_to_num's default largest float, whose median overflows when it is the middle.
    rr = np.nan_to_num(np.asarray(residual_rms, np.float64), nan=np.inf, posinf=np.inf)
    alb = np.asarray(albedo, np.float64)
    alb = alb @ _LUMA if alb.ndim == 3 else alb
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.nan_to_num(np.where(alb > 0, rr / alb, np.inf), nan=np.inf, posinf=np.inf)

    def within(x):
        typical = float(np.median(x[mask])) if mask.any() else np.inf
        return x <= FIRST_PASS_RELIABLE_RATIO * typical

    return mask & (within(rr) | within(rel))


#: `solargonio.separation.Separation` maps (parked on disk during the normal fits, spill mode).
_SEPARATION_MAPS = ("kd", "confidence", "angle_deg", "residual", "flags", "valid_count")

#: `NormalsFit` maps the sky refinement does not read (parked on disk meanwhile, spill mode).
_FIT_MAPS_PARKED = (
    "n1",
    "n2",
    "ambiguous",
    "flags",
    "confidence",
    "residual_rms",
    "evidence",
    "lit_count",
)


def _is_array(a) -> bool:
    return isinstance(a, np.ndarray) and a.ndim >= 2


def _merge_fits(base, new, where):
    """``base`` with the per-pixel maps of ``new`` where ``where`` (same type as ``base``)."""
    import dataclasses

    fields = {}
    for name in (
        "normals",
        "albedo",
        "uncertainty_deg",
        "weak_axis",
        "strong_uncertainty_deg",
        "lit_count",
        "n1",
        "n2",
        "ambiguous",
        "flags",
        "confidence",
        "residual_rms",
    ):
        a = getattr(base, name, None)
        b = getattr(new, name, None)
        if a is None or b is None:
            continue
        a = np.asarray(a)
        if not a.flags.writeable:  # the fits' maps are ours: update in place where we can
            a = a.copy()
        a[where] = np.asarray(b)[where]
        fields[name] = a
    if dataclasses.is_dataclass(base):
        return dataclasses.replace(base, **fields)
    for k, v in fields.items():
        setattr(base, k, v)
    return base


def _fit_irradiance(fit) -> np.ndarray | None:
    v = getattr(fit, "irradiance", None)
    return None if v is None else np.asarray(v, dtype=np.float64)


def _albedo_of(fit) -> np.ndarray:
    a = np.asarray(fit.albedo, dtype=np.float32)
    return a if a.ndim == 2 else _luminance(a)


def _nanmedian0(x: np.ndarray) -> np.ndarray:
    """Median over axis 0 ignoring NaN (NaN where all are NaN), without numpy's slow masked path.

    ``np.sort`` puts NaN last, so the median of the n finite values sits at index (n-1)//2 and
    n//2 of the sorted column.
    """
    srt = np.sort(x, axis=0)
    n = np.isfinite(x).sum(axis=0)
    lo = np.clip((n - 1) // 2, 0, x.shape[0] - 1)
    hi = np.clip(n // 2, 0, x.shape[0] - 1)
    a = np.take_along_axis(srt, lo[None], axis=0)[0]
    b = np.take_along_axis(srt, hi[None], axis=0)[0]
    return np.where(n > 0, 0.5 * (a + b), np.nan).astype(np.float32)


def _illuminant_drift(frames, mask, saturated, lit, noise) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame change of the sun's colour from the diffuse colour of sunlit pixels.

    A sunlit Lambertian pixel's colour at frame f is ``K_D (x) c_f`` (c_f the sun's colour), so
    its colour divided by its own day-median colour is ``c_f / median(c)`` up to noise; the
    median over pixels ignores highlights and cast-shadow edges. Returns ``(drift (F,3),
    uncertainty (F,))`` with drift of unit mean per channel and the uncertainty as the standard
    error of the chromaticity [-].
    """
    F = frames.shape[0]
    lum = _luminance(frames)
    use = lit & mask[None] & ~saturated & (lum > 50.0 * max(noise, 1e-6))
    rgb = frames / np.maximum(frames.sum(axis=-1, keepdims=True), 1e-12)
    ref = np.full(frames.shape[1:], np.nan, np.float32)
    for c in range(3):
        ch = np.where(use, rgb[..., c], np.nan)
        with np.errstate(all="ignore"):
            ref[..., c] = _nanmedian0(ch)
    drift = np.ones((F, 3))
    unc = np.full(F, np.inf)
    for f in range(F):
        sel = use[f] & np.isfinite(ref[..., 0])
        if sel.sum() < 20:
            continue
        ratio = rgb[f][sel] / np.maximum(ref[sel], 1e-6)
        drift[f] = np.median(ratio, axis=0)
        mad = np.median(np.abs(ratio - drift[f]), axis=0) * 1.4826
        unc[f] = float(np.max(mad) / math.sqrt(sel.sum()) / 3.0)
    drift /= drift.mean(axis=0, keepdims=True)
    return drift, unc


def _highlight_evidence(frames, mask, saturated, lit, noise, drift) -> dict:
    """Pixels whose colour moves away from their diffuse colour while brightening (highlights).

    Colours are first divided by the sun's per-frame drift. A sample is highlight-like when
    its chromatic angle from the pixel's median colour exceeds ``4 deg`` (the noise angle of a
    sample at 50 sigma is about 1 deg) and it is brighter than the pixel's median lit sample.
    Clipped samples in the mask count as highlights too. Highlights are "present" when at least
    one pixel in 10 000 (and at least one) shows them.
    """
    lum = _luminance(frames)
    use = lit & mask[None] & ~saturated & (lum > 50.0 * max(noise, 1e-6))
    col = frames / drift[:, None, None, :].astype(np.float32)
    col = col / np.maximum(np.linalg.norm(col, axis=-1, keepdims=True), 1e-12)
    ref = np.zeros(frames.shape[1:], np.float32)
    lum_med = np.zeros(frames.shape[1:3], np.float32)
    has = use.sum(axis=0) >= 3
    with np.errstate(all="ignore"):
        for c in range(3):
            ref[..., c] = _nanmedian0(np.where(use, col[..., c], np.nan))
        lum_med = _nanmedian0(np.where(use, lum, np.nan))
    ref = ref / np.maximum(np.linalg.norm(ref, axis=-1, keepdims=True), 1e-12)
    cosang = np.clip(np.einsum("fhwc,hwc->fhw", col, np.nan_to_num(ref)), -1, 1)
    ang = np.degrees(np.arccos(cosang))
    hl = use & has[None] & (ang > 4.0) & (lum > np.nan_to_num(lum_med)[None])
    pix = hl.any(axis=0)
    sat_pix = (saturated & mask[None]).any(axis=0)
    n_mask = max(int(mask.sum()), 1)
    return {
        "highlight_pixels": int(pix.sum()),
        "saturated_pixels": int(sat_pix.sum()),
        "fraction": float((pix | sat_pix).sum() / n_mask),
        # Biased toward running the separation: skipping it where highlights exist costs
        # accuracy, running it where none exist only time.
        "present": bool((pix | sat_pix).sum() >= max(1, 1e-4 * n_mask)),
    }


# ---------------------------------------------------------------------------------------------
# The pipeline
# ---------------------------------------------------------------------------------------------


def _peak_rss_mb() -> float | None:
    """Peak resident memory of this process so far [MiB] (None where unknown).

    Linux: VmHWM of /proc/self/status (ru_maxrss survives execve, so a process started by a
    big parent would report the parent's size); elsewhere ru_maxrss.
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 2**10  # kB
    except OSError:
        pass
    try:
        import resource
        import sys

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / 2**20 if sys.platform == "darwin" else peak / 2**10  # bytes vs KiB
    except (ImportError, OSError):  # pragma: no cover - not POSIX
        return None


_malloc_trim = None


def _release_freed_memory() -> None:
    """Hand the C heap's free memory back to the system (glibc ``malloc_trim``).

    Arrays below glibc's mmap threshold (which rises to 32 MB after the first large frees)
    and the kernels' buffers live on the heap; freed, they stay resident for reuse, and at
    1 MP the pipeline left 100-250 MB so between stages. A no-op where there is no glibc.
    """
    global _malloc_trim
    if _malloc_trim is None:
        try:
            import ctypes

            _malloc_trim = ctypes.CDLL(None).malloc_trim
            _malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):  # not glibc (musl, macOS, Windows)
            _malloc_trim = False
    if _malloc_trim:
        _malloc_trim(0)


class _Stages:
    """Times stages and records them (and the process's peak memory so far); drives the
    progress bar. Freed heap memory is handed back to the system before each stage."""

    def __init__(self, names):
        self.records: list[StageRecord] = []
        self.peak_rss_mb: dict[str, float] = {}
        self.bar = progress.stage_bar("outdoor pipeline", total=len(names), unit="stage")
        self._t = None

    def start(self, name: str) -> None:
        self.bar.set_description(f"outdoor: {name}")
        self._t = time.perf_counter()
        _release_freed_memory()
        self._name = name

    def done(self, status="run", reason="", **stats) -> StageRecord:
        rec = StageRecord(self._name, status, reason, time.perf_counter() - self._t, stats)
        self.records.append(rec)
        peak = _peak_rss_mb()
        if peak is not None:
            self.peak_rss_mb[self._name] = round(peak, 1)
        self.bar.update(1)
        return rec

    def close(self):
        self.bar.close()


_STAGE_NAMES = (
    "inputs",
    "mask",
    "shadows",
    "sky",
    "illuminant",
    "highlights",
    "normals",
    "albedo",
    "ambiguity",
    "confidence",
    "height",
    "mesh",
)


def run_outdoor(
    timelapse_or_folder,
    out=None,
    *,
    mask=None,
    sky_model: str = "auto",
    sky_region=None,
    illuminant=None,
    per_frame_illuminant: str = "auto",
    highlights: str = "auto",
    normals_input: str = "frames",
    min_sun_elevation_deg: float = 5.0,
    normals_method: str = "least-squares",
    min_lit_frames: int = 4,
    max_uncertainty_deg: float = 10.0,
    ambiguity_tau_deg: float | None = None,
    ground_bounce: bool = True,
    ground_prior: bool = True,
    separate_ground_sky: bool = True,
    mesh: str = "grid",
    html: bool = True,
    spill="auto",
) -> OutdoorResult:
    """Run the outdoor pipeline: timelapse -> sky -> highlights -> normals -> height -> mesh.

    Parameters
    ----------
    timelapse_or_folder : path, Timelapse, SyntheticScene or OutdoorInput
        A timelapse folder (read with `solargonio.timelapse.load_timelapse`), a loaded
        timelapse, a synthetic outdoor scene, or `input_from_arrays(...)`.
    out : path, optional
        Write the outputs there (`OutdoorResult.save`).
    mask : (H, W) bool, optional
        Object pixels (overrides the input's and ``mask.png``).
    sky_model : {"auto", "constant", "per-pixel", "normal-model", "none"}
        Sky term (see `solargonio.sky.estimate_sky`).
    sky_region : mask or (row0, row1, col0, col1) box, optional
        Shadow region for the constant sky; default found automatically.
    illuminant : (3,) RGB, optional
        The sun's colour K_S; default estimated from the highlights.
    per_frame_illuminant : {"auto", "yes", "no"}
        Whether to follow the sun's colour per frame ("auto": when the measured drift is above
        its uncertainty).
    highlights : {"auto", "on", "off"}
        Run the separation when highlights are detected ("auto"), always, or never (the
        normal fit's bright-outlier rejection then handles highlights).
    normals_input : {"frames", "masked", "diffuse"}
        What the normal fit sees after the sky removal: the sky-free frames with only clipped
        samples out, the fit's own bright-outlier rejection taking the highlights ("frames",
        default); the same without the samples the separation calls highlights ("masked"); or
        the separated diffuse component (the thesis's EQ48, "diffuse"). Measured on synth
        scenes with every realism option and on the Mitsuba fixture (true sky removed): mean
        error 5.6 / 6.0 / 11.1 deg (synth) and 9.7 / 17.4 / - deg (Mitsuba) for frames /
        masked / diffuse: a pixel's K_D estimate errs more often than a highlight survives
        the fit's rejection. The separation still produces diffuse/ and specular/.
    min_sun_elevation_deg : float
        Frames with the sun lower are dropped [degrees].
    normals_method : {"least-squares", "thesis", "both"}
        Primary normals from least squares (default) or the thesis's peak method (Sec 6.5);
        "both" also computes the other for comparison (``result.thesis``).
    min_lit_frames : int
        Fewest lit frames for a normal.
    max_uncertainty_deg : float
        Above this the pixel is flagged ILL_CONDITIONED [degrees].
    ambiguity_tau_deg : float, optional
        Boundary threshold angle(n1, n2) < tau for the ambiguity regions [degrees].
    ground_bounce : bool
        Include the ground-bounce term in the normal-dependent sky model.
    ground_prior : bool
        Near a great-circle sun path (the equinox), give the large flat surface at the bottom
        of the image the zenith as its normal where its data agree with a level plane (flag
        GROUND_PRIOR; `solargonio.albedo.equinox_normals`). Needs the camera's orientation.
    separate_ground_sky : bool
        Away from a great-circle path, find the level ground in the mask from its own
        sequences (`_level_ground`: the camera's up is its normal; an automatic mask takes the
        ground in) and give it its own sky from its lit frames where that explains its held-out
        frames better than the shared model (`_ground_sky_choice`; report.json
        ``stages.shadows.level_ground``). Needs the camera's orientation and the site.
    mesh : {"grid", "adaptive", "none"}
    html : bool
        Write report.html with ``out``.
    spill : "auto", bool or path
        Keep the two stack-sized results (``diffuse`` and ``frames_no_sky``) in anonymous
        temporary files instead of memory: the separation writes the diffuse component row
        block by row block, the later passes over it go block by block, and the sky-free frames
        follow once the last stage that reads them is done. The result's stacks are then
        ``numpy.memmap`` arrays and ``save`` reads them frame by frame. A path names the
        folder for the files; True and "auto" use ``out``'s parent folder when ``out`` is given,
        else the system's temporary folder (choose a disk, not a RAM-backed tmpfs). "auto"
        spills stacks of `SPILL_MIN_BYTES` and more; False keeps everything in memory. Results
        are bit-identical either way. Only the default ``normals_input="frames"`` spills (the
        others read the whole diffuse stack in the normal fit).

    Returns
    -------
    OutdoorResult

    Raises
    ------
    InputError
        Unreadable folder, no sun above ``min_sun_elevation_deg``, the sun behind every visible
        surface, too few lit frames, bad arguments.
    """
    if sky_model not in ("auto", *sky.SKY_MODELS):
        raise InputError(
            f"sky model {sky_model!r}: use auto, constant, per-pixel, normal-model or none"
        )
    if normals_method not in ("least-squares", "thesis", "both"):
        raise InputError(f"normals method {normals_method!r}: use least-squares, thesis or both")
    if per_frame_illuminant not in ("auto", "yes", "no"):
        raise InputError(f"per-frame illuminant {per_frame_illuminant!r}: use auto, yes or no")
    if normals_input not in ("frames", "masked", "diffuse"):
        raise InputError(f"normals input {normals_input!r}: use frames, masked or diffuse")
    if highlights not in ("auto", "on", "off"):
        raise InputError(f"highlights {highlights!r}: use auto, on or off")
    if mesh not in ("grid", "adaptive", "none"):
        raise InputError(f"mesh {mesh!r}: use grid, adaptive or none")
    if spill in (True, "auto"):
        spill_dir = Path(out).resolve().parent if out is not None else None
        if spill_dir is not None:
            spill_dir.mkdir(parents=True, exist_ok=True)
    elif spill is False or spill is None:
        spill_dir = None
    else:
        spill_dir = Path(spill)
        if not spill_dir.is_dir():
            raise InputError(f"spill {spill_dir}: not a folder; give an existing folder or False")
    spill_mode = "auto" if isinstance(spill, str) and spill == "auto" else spill is not False
    if spill is None or normals_input != "frames":
        spill_mode = False
    t_total = time.perf_counter()
    st = _Stages(_STAGE_NAMES)
    with single_threaded_blas():  # thin products: one BLAS thread is faster (solargonio._blas)
        try:
            result = _run(
                st,
                timelapse_or_folder,
                mask,
                sky_model,
                sky_region,
                illuminant,
                per_frame_illuminant,
                min_sun_elevation_deg,
                normals_method,
                min_lit_frames,
                max_uncertainty_deg,
                ambiguity_tau_deg,
                ground_bounce,
                mesh,
                highlights,
                normals_input,
                (spill_mode, spill_dir),
                ground_prior,
                separate_ground_sky,
            )
        finally:
            st.close()
    result.report["timings_s"]["total"] = round(time.perf_counter() - t_total, 4)
    if out is not None:
        result.save(out, html=html)
    return result


def _run(
    st,
    src,
    mask_arg,
    sky_model,
    sky_region,
    illuminant,
    per_frame_ill,
    min_elev,
    normals_method,
    min_lit,
    max_unc,
    tau,
    ground_bounce,
    mesh_kind,
    highlights_mode="auto",
    normals_input="frames",
    spill_arg=(False, None),
    ground_prior=True,
    separate_ground_sky=True,
) -> OutdoorResult:
    # ---------------------------------------------------------------- 1. inputs
    st.start("inputs")
    inp = _load(src, min_elev)
    frames = inp.frames
    if not inp.owns_frames:
        frames = np.array(frames, dtype=np.float32, copy=True)  # never modify the caller's array
    elif frames.dtype != np.float32 or not frames.flags.c_contiguous:
        frames = np.ascontiguousarray(frames, dtype=np.float32)
    F, H, W, _ = frames.shape
    sun_cam = np.asarray(inp.sun_cam, dtype=np.float64)
    saturated = inp.saturated
    keep = np.ones(F, bool)
    dropped = []
    if inp.sun_elevation_deg is not None:
        keep &= inp.sun_elevation_deg >= min_elev
        if not keep.any():
            raise InputError(
                f"{inp.source}: no frame has the sun above {min_elev:g} deg "
                f"(highest {np.max(inp.sun_elevation_deg):.1f} deg); lower --min-sun-elevation "
                "or check the frame times and site"
            )
    # The sun "behind every surface": the visible hemisphere (n_z < 0) lit by s is a lune of
    # (180 - angle(s, -z)) / 180 of it; below 5 % in every frame, nothing useful is lit.
    toward_cam = -sun_cam[:, 2]
    behind = np.degrees(np.arccos(np.clip(toward_cam, -1, 1))) > 171.0
    if np.all(behind | ~keep):
        raise InputError(
            f"{inp.source}: the sun is behind every surface the camera sees in every frame "
            "(camera looks toward the sun); check the camera orientation in scene.toml"
        )
    keep &= ~behind
    bad_frame = next((f for f in range(F) if not np.isfinite(frames[f]).all()), None)
    if bad_frame is not None:  # frame by frame: no (F, H, W, 3) bool temporary
        bad = (bad_frame, *np.argwhere(~np.isfinite(frames[bad_frame]))[0])
        raise InputError(
            f"{inp.source}: frame {bad[0]} pixel (row {bad[1]}, col {bad[2]}) is not finite; "
            "fix or drop the frame"
        )
    if keep.sum() < F:
        dropped = [int(i) for i in np.flatnonzero(~keep)]
        frames = np.ascontiguousarray(frames[keep])
        sun_cam = sun_cam[keep]
        saturated = saturated[keep]
        F = frames.shape[0]
    if F < max(4, min_lit):
        raise InputError(
            f"{inp.source}: only {F} frames with the sun above {min_elev:g} deg; "
            f"need at least {max(4, min_lit)} lit frames"
        )
    elev = None if inp.sun_elevation_deg is None else inp.sun_elevation_deg[keep]
    # Stack-sized results on disk instead of in memory (see ``spill`` in `run_outdoor`).
    spill_mode, spill_dir = spill_arg
    spilling = spill_mode is True or (spill_mode == "auto" and frames.nbytes >= SPILL_MIN_BYTES)
    times = None
    if inp.times is not None:
        times = [t for t, k in zip(inp.times, keep, strict=True) if k]
    inputs_info = {
        "source": inp.source,
        "frames": F,
        "width": W,
        "height": H,
        "dropped_frames": dropped,
        "sun_elevation_deg": None if elev is None else [round(float(v), 3) for v in elev],
        "times": None if times is None else [t.isoformat() for t in times],
        "site": inp.site,
        "warnings": inp.warnings,
    }
    st.done(
        reason="", **{k: v for k, v in inputs_info.items() if k in ("frames", "dropped_frames")}
    )

    # ---------------------------------------------------------------- 2. mask
    st.start("mask")
    lum = _luminance(frames)  # (F, H, W)
    noise = _noise_sigma(frames, np.ones((H, W), bool))
    sat_frac = saturated.mean(axis=0)
    if mask_arg is not None:
        mask = np.asarray(mask_arg, bool)
        if mask.shape != (H, W):
            raise InputError(f"mask: expected shape {(H, W)}, got {mask.shape}")
        mask_source = "argument"
    elif inp.mask is not None:
        mask = np.asarray(inp.mask, bool)
        mask_source = "input"
    else:
        mask = np.ones((H, W), bool)
        mask_source = "automatic"
    peak = lum.max(axis=0)
    excluded_dark = mask & (peak <= 5.0 * noise)
    excluded_clipped = mask & (sat_frac > 0.5)
    mask = mask & ~excluded_dark & ~excluded_clipped
    if mask.sum() < 4:
        raise InputError(
            f"{inp.source}: fewer than 4 usable pixels (object mask empty, or everything dark or "
            "clipped); check the exposure and the mask"
        )
    st.done(
        source=mask_source,
        pixels=int(mask.sum()),
        excluded_dark=int(excluded_dark.sum()),
        excluded_clipped=int(excluded_clipped.sum()),
        noise_sigma=noise,
    )
    del peak, sat_frac, excluded_dark, excluded_clipped

    # Clear-sky priors (pvlib) for the sun's irradiance and the sky's profile.
    if elev is not None:
        E_prior, sky_prior = clear_sky_irradiance(elev)
        E_prior = np.where(E_prior > 0, E_prior, 1e-3)
    else:
        E_prior, sky_prior = np.ones(F), None
    valid = ~saturated
    view = None
    if inp.camera is not None and getattr(inp.camera, "model", "") == "pinhole":
        view = inp.camera.view_rays()

    # ---------------------------------------------------------------- 3. shadows (first fit)
    from solargonio.sun import sun_path_geometry

    st.start("shadows")
    shadow = None
    fit0 = n0 = None
    ground = None  # the level ground whose sky is estimated apart (`_level_ground`)
    level_ground_px = None  # the level ground found (`_level_ground`), whichever sky it takes
    ground_info: dict = {"pixels": 0, "reason": "no first fit"}
    level_inputs = None  # the sky stage's inputs with the level ground as level (normal up)
    separate_ground = separate_ground_sky and not sun_path_geometry(sun_cam).ambiguous
    albedo0_rgb = None
    need_joint_sky = sky_model in ("auto", "per-pixel", "normal-model")
    if need_joint_sky:
        # The sky is still in these frames. A plain fit would read it as shape (a pixel in
        # attached shadow is not dark), so this first fit carries the normals kernel's own
        # isotropic sky + ground model with the clear-sky DHI/DNI ratio (pvlib) when the camera
        # orientation is known, else half the pixel's darkest level as a rough ambient.
        up_cam = inp.up_cam()
        k_sky, rho = None, 0.0
        kwargs = {}
        if up_cam is not None and elev is not None:
            k_sky = clear_sky_ratio(elev)
            rho = FIRST_PASS_GROUND_ALBEDO if ground_bounce else 0.0
            kwargs = dict(
                sky_ratio=k_sky,
                up_cam=up_cam,
                ground_albedo=rho,
                mirror_min_direct=FIRST_PASS_MIRROR_MIN_DIRECT,
            )
        else:
            kwargs = dict(ambient=0.5 * lum.min(axis=0))
        kwargs.update(FIRST_PASS_CAST_RUNS)
        t_sub = time.perf_counter()
        blocked = _first_pass_blocks(lum, valid, mask)  # shared with the level-ground test
        fit0, n0, a0, unc0, rr0 = _first_fit(
            lum, sun_cam, E_prior, mask, valid, view, min_lit, max_unc, kwargs, blocked
        )
        first_fit_s = time.perf_counter() - t_sub
        E0 = _fit_irradiance(fit0)
        E0 = E_prior if E0 is None else E0
        if k_sky is not None and separate_ground:
            # The level ground, from its own sequence (the normal is the known up); whether it
            # takes its own sky is decided in the sky stage (`_ground_sky_choice`).
            ground, ground_alb, ground_sky_coef, ground_info = _level_ground_blocks(
                lum, valid, sun_cam, E_prior, k_sky, up_cam, mask, noise, view, blocked
            )
            # (kept whatever sky it takes: the bounce-lit test does not grow into it)
            level_ground_px = ground & mask
            ground = ground if ground.any() else None
        blocked = None
        if not sun_path_geometry(sun_cam).ambiguous:
            lum = None  # only the equinox stage reads the luminance with its sky again

        def first_round_shadows(n, a, level, valid=valid, rr0=rr0, unc0=unc0, E0=E0):
            """Shadow frames and RGB albedo from the first fit; with ``level`` the level ground
            enters with its normal (up), its level-fit albedo and sky, and as reliable."""
            if level:
                n = np.array(n, np.float32, copy=True)
                a = np.array(a, np.float32, copy=True)
                n[ground] = up_cam.astype(np.float32)
                a[ground] = ground_alb[ground]
            sky_lum, sky_factors = None, None
            if k_sky is not None:
                # The kernel's isotropic sky + ground bounce, E_f a (k_f (1 + n.u) / 2 +
                # rho (u.s_f + k_f) (1 - n.u) / 2), as a rank-2 product: no (F, H, W) array.
                nu = np.nan_to_num(n) @ up_cam.astype(np.float32)
                us = np.clip(sun_cam @ up_cam, 0, None)
                u = np.stack([E0 * k_sky / 2, E0 * rho * (us + k_sky) / 2], axis=1)
                v = np.stack([a * (1 + nu), a * (1 - nu)], axis=-1)
                if level:  # the level ground's own sky coefficient b (E_f k_f b), no bounce
                    v[ground, 0] = 2.0 * ground_sky_coef[ground]
                    v[ground, 1] = 0.0
                sky_factors = (u.astype(np.float32), v.astype(np.float32))
            elif "ambient" in kwargs:
                sky_lum = kwargs["ambient"]
            # Pixels whose first fit is poor (residual far above the typical) give no shadow
            # frames; the level ground's model explained its pixels (`_level_ground`).
            reliable = _reliable_first_fit(rr0, a, mask)
            if level:
                reliable |= ground
            shadow = sky.shadow_frames(
                n,
                sun_cam,
                frames=frames,
                albedo=a,
                irradiance=E0,
                mask=reliable,
                saturated=saturated,
                sky_luminance=sky_lum,
                sky_luminance_factors=sky_factors,
                uncertainty_deg=unc0,
            )
            # RGB albedo for the normal-dependent sky: the mean colour over clearly lit frames.
            return n, shadow, _rgb_albedo(a, n, sun_cam, frames, valid & mask[None])

        n0_first = n0
        n0, shadow, albedo0_rgb = first_round_shadows(n0_first, a0, False)
        if ground is not None:  # made only if the sky stage gives the ground its own sky
            level_inputs = functools.partial(first_round_shadows, n0_first, a0, True)
        n0_first = None
        st.done(
            shadow_samples=int(shadow.sum()),
            pixels_with_shadow=int(shadow.any(axis=0).sum()),
            level_ground=ground_info,
            first_fit_s=round(first_fit_s, 4),
            first_fit_pixels=int(
                np.asarray(fit0.normals).shape[0] * np.asarray(fit0.normals).shape[1]
            ),
        )
    else:
        st.done("skipped", f"sky model {sky_model!r} needs no shadow frames")

    # Near a great-circle path the albedo stage refits the frames *with* their sky.
    lum_with_sky = colour_with_sky = None
    if sun_path_geometry(sun_cam).ambiguous:
        from solargonio.albedo import lit_colour

        lum_with_sky, colour_with_sky = lum, lit_colour(frames, valid)
    del lum  # the sky-free luminance is computed below where it is needed
    # The first fit's maps needed later: its irradiance (the normal fit's start) and normals
    # (lit frames of the illuminant stage); the rest goes after the sky stage.
    fit0_irradiance = _fit_irradiance(fit0) if fit0 is not None else None
    fit0 = a0 = unc0 = rr0 = None
    valid = None  # ~saturated, made again where needed
    # ---------------------------------------------------------------- 4. sky
    st.start("sky")
    sky_est = None
    ground_sky = None  # the level ground's own sky estimate (`_ground_sky_estimate`)
    level_sky_px = None  # the pixels that took it (flag LEVEL_GROUND_SKY)
    if sky_model == "none":
        sky_term = np.where(mask[..., None], np.zeros((H, W, 3), np.float32), np.nan).astype(
            np.float32
        )
        st.done("skipped", "sky model 'none' requested")
    else:
        sky_kwargs = dict(
            method=sky_model,
            region=sky_region,
            mask=mask,
            saturated=saturated,
            shadow=shadow,
            normals=n0,
            albedo=albedo0_rgb,
            prior_profile=sky_prior,
        )
        sky_est = sky.estimate_sky(frames, **sky_kwargs)
        if ground is not None:
            # The level ground's sky from its own lit frames (`_ground_sky_estimate`) against
            # the shared model's: the one under which the ground's held-out lit frames are
            # best explained by a level Lambertian surface is used (`_ground_sky_choice`).
            # the level ground's data, the same for its held-out choice and its own sky
            level_args = (
                frames,
                ground,
                saturated,
                sun_cam,
                ground_info["irradiance"],
                k_sky,
                up_cam,
                noise,
            )
            choice = _ground_sky_choice(*level_args, sky_est)
            ground_info["sky_choice"] = choice
            if choice["chosen"] == "level":
                # The shared model failed the ground, the largest surface: pixels that are
                # neither the level ground nor coherent with their neighbours poisoned it
                # (mixed silhouette pixels, the shadowed ground next to the objects the level
                # test misses: `FIRST_PASS_COHERENCE_DEG`). It is fitted again without them,
                # the level ground with its normal (up) and its shadow frames from its level fit.
                coherent = _coherent_first_fit(n0, mask & ~ground) <= FIRST_PASS_COHERENCE_DEG
                n0, shadow_l, albedo_l = level_inputs()
                sky_kwargs.update(shadow=shadow_l, normals=n0, albedo=albedo_l)
                shadow_l = albedo_l = None
                sky_est = sky.estimate_sky(frames, **sky_kwargs, model_pixels=coherent | ground)
                ground_info["model_fit_pixels"] = int(((coherent | ground) & mask).sum())
                ground_sky = _ground_sky_estimate(*level_args)
                # the shared estimate leaves the ground to its own term
                sky_est.term[ground] = np.nan
                sky_est.source[ground] = sky.SOURCE_NONE
                ground_sky.subtract(frames, out=frames)
                level_sky_px = ground & mask
            else:
                ground = None  # the ground stays in the shared estimate (and its second round)
        if sky_est.model == "none":
            sky_term = np.where(mask[..., None], np.zeros((H, W, 3), np.float32), np.nan).astype(
                np.float32
            )
            if ground_sky is not None:
                sky_term[ground] = np.nan_to_num(ground_sky.term[ground])
            st.done(
                "skipped",
                f"no sky term to remove: {sky_est.reason}",
                **_without(sky_est.summary(), "reason"),
                level_ground_sky=ground_info.get("sky_choice"),
            )
        else:
            sky_est.subtract(frames, out=frames)  # in place: frames is ours
            sky_term = np.where(mask[..., None], sky_est.term, np.nan).astype(np.float32)
            if ground_sky is not None:
                sky_term[ground] = np.nan_to_num(ground_sky.term[ground])
            st.done(
                reason=sky_est.reason,
                **_without(sky_est.summary(), "reason"),
                level_ground_sky=ground_info.get("sky_choice"),
            )
    # only the sky needed them (``level_args`` holds the frames: kept, it pinned a second
    # stack-sized array once the normal stage parks the frames on disk and reads them back)
    # (as does ``first_round_shadows``: its defaults hold the first fit's valid samples)
    shadow = albedo0_rgb = level_inputs = sky_kwargs = level_args = first_round_shadows = None

    # ---------------------------------------------------------------- 5. illuminant
    st.start("illuminant")
    # Both are global answers: a regular subsample of at most ~60 000 pixels is plenty.
    step = max(1, int(math.ceil(math.sqrt(H * W / 60_000))))
    sub = (slice(None), slice(step // 2, None, step), slice(step // 2, None, step))
    fr_s, m_s, sat_s = frames[sub], mask[sub[1:]], saturated[sub]
    if n0 is not None:  # lit by the first fit's normals, on the subsample only
        n0_s = np.nan_to_num(n0[sub[1:]])
        lit_s = np.einsum("fk,hwk->fhw", sun_cam.astype(np.float32), n0_s) > 0.3
    else:
        lum_s = _luminance(fr_s)
        lit_s = lum_s > 0.3 * lum_s.max(axis=0, keepdims=True)
    drift, drift_unc = _illuminant_drift(fr_s, m_s, sat_s, lit_s, noise)
    drift_chroma = drift / drift.sum(axis=1, keepdims=True)
    dev = float(np.max(np.abs(drift_chroma - drift_chroma.mean(axis=0, keepdims=True))))
    unc = (
        float(np.nanmedian(drift_unc[np.isfinite(drift_unc)]))
        if np.isfinite(drift_unc).any()
        else math.inf
    )
    use_drift = {
        "yes": np.isfinite(unc),
        "no": False,
        "auto": dev > max(0.004, 3.0 * unc),
    }[per_frame_ill]
    hl = _highlight_evidence(
        fr_s, m_s, sat_s, lit_s, noise, drift if use_drift else np.ones((F, 3))
    )
    hl["pixel_step"] = step
    ks_source = "given"
    ill_est = None
    no_ks_reason = ""  # set when the highlight stage cannot run for want of a sun colour
    if illuminant is not None:
        ks = np.asarray(illuminant, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(ks)) or np.any(ks <= 0):
            raise InputError(f"illuminant {tuple(ks)}: give three positive numbers R,G,B")
    elif hl["present"]:
        from solargonio.illuminant import estimate_illuminant

        try:
            ill_est = estimate_illuminant(frames, mask=mask, saturated=saturated)
        except DegenerateSceneError as err:
            # No usable highlight lines (e.g. a specular-free or direct-sun-only sequence whose
            # "highlight" evidence is a few noisy pixels): without a sun colour there is nothing
            # to separate; the normal fit's bright-outlier rejection takes any residue.
            if highlights_mode == "on":
                raise
            ks = np.ones(3)
            ks_source = "not estimable; white assumed"
            no_ks_reason = f"the sun's colour cannot be estimated from the highlights ({err})"
        else:
            ks = np.asarray(ill_est.rgb, dtype=np.float64)
            ks_source = "estimated from highlights (chromaticity lines, Sec 3.3.2)"
    else:
        ks = np.ones(3)
        ks_source = "not needed (no highlights); white assumed"
    ks = ks / ks.sum()
    if use_drift:
        ill_frames = ks[None] * drift
        ill_reason = (
            f"per frame: sun colour drift {dev:.4f} in chromaticity (uncertainty {unc:.4f}) "
            "measured from sunlit pixels"
        )
    else:
        ill_frames = np.repeat(ks[None], F, axis=0)
        ill_reason = (
            f"constant: measured drift {dev:.4f} is within max(0.004, 3 x uncertainty {unc:.4f})"
            if per_frame_ill == "auto"
            else "constant (per-frame illuminant off)"
        )
    ill_frames = (ill_frames / ill_frames.sum(axis=1, keepdims=True)).astype(np.float32)
    n0 = fr_s = None  # the first fit is done with; fr_s is a view of the frames
    st.done(
        reason=ill_reason,
        k_s=ks.tolist(),
        k_s_source=ks_source,
        per_frame=bool(use_drift),
        drift_max=dev,
        drift_uncertainty=unc,
    )

    # ---------------------------------------------------------------- 6. highlights
    st.start("highlights")
    separation = None
    run_sep = {"auto": hl["present"] and not no_ks_reason, "on": True, "off": False}[
        highlights_mode
    ]
    if run_sep:
        from solargonio.separation import separate

        if spilling:
            # Row block by row block into a file: the diffuse stack is never whole in memory.
            separation, diffuse = _separate_spilled(frames, ill_frames, mask, saturated, spill_dir)
            unsep = _unseparated_mask(separation)
        else:
            separation = separate(
                frames, illuminant=ill_frames, mask=mask, saturated=saturated, outputs=("diffuse",)
            )
            diffuse = separation.diffuse
            unsep = _unseparated_mask(separation)
            if unsep.any():
                # K_D parallel to K_S: the split is noise; keep the sky-free frames there. The
                # kernel already passes such a pixel's observation through except at its
                # saturated samples (NaN): only those are copied (the whole-pixel copy took as
                # long as the separation at 1 MP, 0.73 s).
                clipped = saturated & unsep[None]
                diffuse[clipped] = frames[clipped]
        st.done(
            reason="highlights found" if highlights_mode == "auto" else "separation requested",
            **hl,
            unseparated_pixels=int(unsep.sum()),
        )
    else:
        diffuse = frames  # shared, no copy: nothing to separate
        unsep = np.zeros((H, W), bool)
        if highlights_mode != "auto":
            skip_reason = "highlight separation off (requested)"
        elif no_ks_reason:
            skip_reason = (
                f"{no_ks_reason}: separation skipped, bright outliers rejected by the normal fit"
            )
        else:
            skip_reason = (
                "no highlights anywhere (no chromatic excursion toward the sun's colour, "
                "no clipped sample)"
            )
        st.done("skipped", skip_reason, **hl)
    # What the normal fit sees (see ``normals_input`` in `run_outdoor` for the measurements
    # behind the default "frames").
    fit_stack = diffuse if normals_input == "diffuse" else frames
    highlight = None
    if separation is not None and normals_input == "masked":
        obs_l = _luminance(frames)
        spec_l = obs_l - _luminance(np.nan_to_num(diffuse))
        highlight = spec_l > np.maximum(3.0 * noise, 0.15 * np.abs(obs_l))
        # A highlight is brief (frames near the mirror direction); a pixel "highlighted" in
        # most of its bright frames is a separation failure (K_D mistaken), not a highlight:
        # keep all its samples there.
        bright = obs_l > 0.2 * obs_l.max(axis=0, keepdims=True)
        share = highlight.sum(axis=0) / np.maximum(bright.sum(axis=0), 1)
        highlight &= (share <= 0.4)[None]
        fit_stack = frames
    dlum, dvalid = _masked_luminance(
        fit_stack, ~saturated if highlight is None else ~saturated & ~highlight
    )

    # Spill mode: the sky-free frames go to disk for good once nothing changes them any more
    # (after the sky refinement) and no stage reads them (the thesis method and the equinox
    # stage do); everything after runs without them in memory.
    frames_disk = None
    frames_needed_late = normals_method in ("thesis", "both") or lum_with_sky is not None

    def park_frames() -> None:
        nonlocal frames, fit_stack, diffuse, frames_disk
        if not spilling or frames_disk is not None:
            return
        frames_disk = SpilledStack.from_array(frames, spill_dir)
        if diffuse is frames:  # nothing separated: the diffuse output is the frames
            diffuse = frames_disk
        frames = fit_stack = None
        if not isinstance(src, OutdoorInput):
            inp.frames = None  # our own copy of the caller's data: nothing else refers to it

    # ---------------------------------------------------------------- 7. normals
    st.start("normals")
    from solargonio import normals as normals_mod

    fit = None
    thesis = None
    irr_info: dict = {}
    irr_info_gauge = None
    normals_parts_s: dict = {}
    if normals_method in ("least-squares", "both"):
        E_start = E_prior if fit0_irradiance is None else fit0_irradiance
        t_sub = time.perf_counter()
        parked = None
        maps_parked = None
        if spilling:
            # Nothing in this stage reads the separation's maps or the sky term until the end.
            maps = {"sky_term": sky_term}
            if separation is not None:
                maps.update({k: getattr(separation, k) for k in _SEPARATION_MAPS})
            maps_parked = SpilledArrays(maps, spill_dir)
            sky_term = None
            if separation is not None:
                separation = dataclasses.replace(separation, **dict.fromkeys(_SEPARATION_MAPS))
            del maps
            # The fit reads only the luminance: the frames wait on disk meanwhile.
            parked = SpilledStack.from_array(frames, spill_dir)
            sep_free = diffuse is frames
            frames = fit_stack = None
            if sep_free:
                diffuse = None
            if not isinstance(src, OutdoorInput):
                inp.frames = None
        fit = _call_fit(dlum, sun_cam, E_start, mask, dvalid, view, min_lit, max_unc)
        normals_parts_s = {"fit": time.perf_counter() - t_sub, "fit_pixels": int(mask.sum())}
        t_sub = time.perf_counter()
        if parked is not None:
            # dlum is made again from the frames below, as the sky refinement may change them;
            # freed first, it is not resident next to the frames read back (the stage's peak)
            dlum = None
            frames = fit_stack = parked.read_all()
            if sep_free:
                diffuse = frames
            parked = None
        fit_parked = None
        refine_valid = dvalid
        if spilling:
            # The sky refinement reads only the fit's normals, albedo and uncertainty: the other
            # maps wait on disk, and the fit's valid samples (made again below) go once used.
            fit_parked = SpilledArrays(
                {k: getattr(fit, k) for k in _FIT_MAPS_PARKED if _is_array(getattr(fit, k, None))},
                spill_dir,
            )
            fit = dataclasses.replace(fit, **dict.fromkeys(fit_parked.names))
            refine_valid, dvalid = [dvalid], None
            _release_freed_memory()
        refine = _refine_sky(
            fit,
            frames,
            diffuse,
            separation is not None,
            sun_cam,
            mask,
            saturated,
            sky_est,
            refine_valid,
            ground=ground,
        )
        refine_valid = None
        if fit_parked is not None:
            _release_freed_memory()  # the refinement's temporaries, before the maps come back
            fit = dataclasses.replace(fit, **fit_parked.restore())
            fit_parked = None
        normals_parts_s["sky_refinement"] = time.perf_counter() - t_sub
        if not frames_needed_late:
            # The refit and all after need only the luminance (read back frame by frame).
            _release_freed_memory()
            park_frames()
            fit_stack = frames_disk if spilling else fit_stack
        if refine is not None or dlum is None:
            # Again from the frames: the sky refinement changed them (or, spilling, the fit's
            # input was freed and the frames are as it saw them).
            dlum, dvalid = _masked_luminance(
                fit_stack, ~saturated if highlight is None else ~saturated & ~highlight, out=dlum
            )
        if maps_parked is not None:
            maps = maps_parked.restore()
            sky_term = maps.pop("sky_term")
            if separation is not None:
                separation = dataclasses.replace(separation, **maps)
            maps_parked = maps = None
        if refine is not None:
            est2, refine_stats = refine
            # (0 on a level ground that took no second round)
            resid_term = np.nan_to_num(est2.term)
            sky_term = sky_term + np.where(mask[..., None], resid_term, np.nan).astype(np.float32)
            # Refit only where the residual sky matters (above 1 % of the pixel's sun-diffuse
            # peak or 2 noise sigma), with the irradiance of the first fit: the rest keep it.
            resid = np.abs(resid_term @ _LUMA)
            changed = mask & (resid > np.maximum(0.01 * dlum.max(axis=0), 2.0 * noise))
            t_sub = time.perf_counter()
            if changed.any():
                fit2 = _call_fit(
                    dlum,
                    sun_cam,
                    _fit_irradiance(fit),
                    changed,
                    dvalid,
                    view,
                    min_lit,
                    max_unc,
                    estimate_irradiance=False,
                )
                fit = _merge_fits(fit, fit2, changed)
            normals_parts_s["refit"] = time.perf_counter() - t_sub
            normals_parts_s["refit_pixels"] = int(changed.sum())
            refine_stats["refit_pixels"] = int(changed.sum())
            irr_info_refine = refine_stats
            # Only the residual term (added to sky_term above) is kept of the second round.
            refine = est2 = fit2 = resid = resid_term = changed = None
        else:
            irr_info_refine = None
        broad_px = 0
        if (
            separation is not None
            and normals_input == "frames"
            and BROAD_SPECULAR_SHARE < 1.0
            and not sun_path_geometry(sun_cam).ambiguous
        ):
            # Broad highlights: the separation's specular in most bright frames of a pixel.
            t_sub = time.perf_counter()
            n_bright, n_spec = _broad_highlight_counts(dlum, dvalid, diffuse)
            share = n_spec / np.maximum(n_bright, 1)
            broad = mask & np.all(np.isfinite(np.asarray(fit.normals)), -1)
            broad &= (share > BROAD_SPECULAR_SHARE) & (n_bright >= min_lit)
            if level_ground_px is not None:
                broad &= ~level_ground_px
            refit = _broad_highlight_refit(
                fit, dlum, dvalid, sun_cam, view, broad, float(fit.noise_sigma)
            )
            if refit is not None:
                # The normals only: the albedo stays the Lambertian reading, the scale every
                # later test reads it on (with the lobe's share taken out, the diffuse albedo of
                # 192-207 good pixels at 65 N fell under the never-lit test's dark reading).
                n_new = np.array(fit.normals, np.float32, copy=True)
                n_new[broad] = refit
                fit = dataclasses.replace(fit, normals=n_new)
                broad_px = int(broad.sum())
            normals_parts_s["broad_highlights"] = time.perf_counter() - t_sub
            normals_parts_s["broad_highlight_pixels"] = broad_px
        if (
            GROUND_GAUGE != "off"
            and level_ground_px is not None
            and not sun_path_geometry(sun_cam).ambiguous
        ):
            # The level ground's tilt along the pole is the sky left in its lit frames: read
            # it as one gauge and take that sky out (`_level_ground_gauge`).
            t_sub = time.perf_counter()
            shared_px = None
            if level_sky_px is None and sky_est is not None and sky_est.source is not None:
                # the ground's sky is the shared model's: its error is every such pixel's
                shared_px = mask & (sky_est.source == sky.SOURCE_NORMAL_MODEL)
            fit, gauge_px, gauge_stats = _apply_level_ground_gauge(
                fit,
                level_ground_px,
                shared_px,
                sky_term,
                sun_cam,
                inp.up_cam(),
                [frames, None if diffuse is frames else diffuse]
                if frames is not None
                else [frames_disk, None if diffuse is frames_disk else diffuse],
            )
            if gauge_px is not None:
                sky_term = gauge_px
                # their mean pole component is now the level hypothesis's (flag it)
                gauged = level_ground_px & np.all(np.isfinite(np.asarray(fit.normals)), -1)
                level_sky_px = gauged if level_sky_px is None else level_sky_px | gauged
            normals_parts_s["level_ground_gauge"] = time.perf_counter() - t_sub
            irr_info_gauge = gauge_stats
        irradiance_raw = np.asarray(fit.irradiance, np.float64)  # the albedo's units
        irradiance = irradiance_raw / max(float(np.mean(irradiance_raw)), 1e-12)
        irr_info = {
            "source": "estimated jointly with the normals"
            if getattr(fit, "irradiance_estimated", True)
            else "given",
            "prior": "pvlib simplified Solis clear-sky DNI" if elev is not None else "flat",
            "max_change_vs_prior": float(
                np.max(np.abs(irradiance / (E_prior / E_prior.mean()) - 1.0))
            ),
        }
    else:
        irradiance = E_prior / E_prior.mean()
        irradiance_raw = irradiance
        irr_info = {
            "source": "clear-sky prior (pvlib simplified Solis)" if elev is not None else "constant"
        }
    if normals_method in ("thesis", "both"):
        # K_D^sun by the thesis's brightest-peak rule per body colour (Sec 6.5 assumes one).
        thesis = normals_mod.thesis_normals(
            dlum,
            sun_cam.astype(np.float32),
            mask=mask,
            valid=dvalid,
            irradiance=irradiance,
            materials=normals_mod.material_labels(fit_stack, mask, dvalid),
            view=view,
            min_lit=max(3, min_lit),
        )
    st.done(
        irradiance=np.round(irradiance, 4).tolist(),
        irradiance_info=irr_info,
        method=normals_method,
        sky_refinement=irr_info_refine if normals_method != "thesis" else None,
        level_ground_gauge=irr_info_gauge,
        # Where the stage's time goes [s] (and how many pixels each fit saw).
        parts_s={k: round(v, 4) if isinstance(v, float) else v for k, v in normals_parts_s.items()},
    )

    if lum_with_sky is None:
        park_frames()  # the thesis method read them; the equinox stage will not run
    # ---------------------------------------------------------------- 7b. albedo (equinox)
    st.start("albedo")
    equinox = None
    if fit is not None and lum_with_sky is not None:
        from solargonio.albedo import equinox_stage

        equinox = equinox_stage(
            fit,
            lum_with_sky,
            frames,
            sun_cam,
            mask,
            dvalid,
            up_cam=inp.up_cam(),
            view=view,
            irradiance_prior=E_prior if elev is not None else None,
            sky_ratio=clear_sky_ratio(elev) if elev is not None else None,
            chroma=colour_with_sky,
            noise_sigma=noise,
            min_lit=min_lit,
            tau_deg=tau,
            ground_prior=ground_prior,
        )
        fit = equinox.fit
        dlum = np.where(dvalid, equinox.sun_luminance, 0.0).astype(np.float32)
        old = np.nan_to_num(sky_term) @ _LUMA
        tint = np.where(
            (old > 0)[..., None], np.nan_to_num(sky_term) / np.maximum(old, 1e-12)[..., None], 1.0
        )
        new = np.isfinite(equinox.sky_luminance) & mask
        sky_term[new] = (tint * np.nan_to_num(equinox.sky_luminance)[..., None])[new]
        # The outputs' sky is the one the normals saw: frames_no_sky and diffuse/ lose the
        # equinox stage's per-pixel sky c g_f instead of the sky stage's (whose day mean sky.exr
        # no longer holds), in the sky term's colour.
        _equinox_sky_in_frames(frames, diffuse, lum_with_sky, equinox.result.fit, tint, new)
        st.done(
            reason="sun path near a great circle: albedo evidence decides |n_p|", **equinox.stats
        )
    else:
        st.done("skipped", "sun path not near a great circle (or no least-squares fit)")

    park_frames()  # the equinox stage read them last (spill mode)
    # ---------------------------------------------------------------- 8. ambiguity
    st.start("ambiguity")

    geometry = sun_path_geometry(sun_cam)
    geo_stats = {
        "condition": geometry.condition,
        "offset_deg": geometry.offset_deg,
        "ambiguous_path": bool(geometry.ambiguous),
        "arc_deg": getattr(geometry, "arc_deg", None),
    }
    amb = None
    if fit is not None:
        normals = np.array(fit.normals, dtype=np.float32)
        n1 = getattr(fit, "n1", None)
        n2 = getattr(fit, "n2", None)
        amb_mask = np.asarray(getattr(fit, "ambiguous", np.zeros((H, W), bool)), bool) & mask
    else:
        normals = np.array(thesis.n1, dtype=np.float32)
        n1, n2 = thesis.n1, thesis.n2
        amb_mask = mask & np.all(np.isfinite(n2), -1)
    try:
        from solargonio.ambiguity import resolve_ambiguity
    except ImportError:  # pragma: no cover - until the ambiguity stage is installed
        resolve_ambiguity = None
    if amb_mask.any() and n1 is not None and n2 is not None and resolve_ambiguity is None:
        st.done(
            "skipped",
            f"{int(amb_mask.sum())} pixels have two candidates but solargonio.ambiguity is not "
            "available: the fit's candidate is kept and flagged AMBIGUOUS with low confidence",
            **geo_stats,
            ambiguous_pixels=int(amb_mask.sum()),
        )
    elif amb_mask.any() and n1 is not None and n2 is not None and equinox is None:
        import inspect

        kwargs = {} if tau is None else {"tau_deg": tau}
        accepted = inspect.signature(resolve_ambiguity).parameters
        if fit is not None and "ambiguous" in accepted and "normals" in accepted:
            # The unique pixels are known neighbours of the two-fold regions.
            kwargs.update(ambiguous=amb_mask, normals=np.asarray(fit.normals, np.float32))
        amb = resolve_ambiguity(
            np.asarray(n1, np.float32),
            np.asarray(n2, np.float32),
            mask & np.all(np.isfinite(n1), -1),
            **kwargs,
        )
        normals[amb_mask] = np.asarray(amb.normals)[amb_mask]
        margins = np.asarray(getattr(amb, "margins", []), float)
        st.done(
            reason=f"{int(amb_mask.sum())} pixels have two candidates"
            + (" (sun path ill-conditioned)" if geometry.ambiguous else ""),
            **geo_stats,
            ambiguous_pixels=int(amb_mask.sum()),
            regions=int(len(getattr(amb, "margins", []))),
            median_margin=float(np.median(margins)) if margins.size else None,
        )
    else:
        st.done(
            "skipped",
            (
                "two-fold pixels decided in the albedo stage "
                if equinox is not None
                else "sun path well conditioned: per-pixel normals are unique "
            )
            + f"(condition {geometry.condition:.3f})",
            **geo_stats,
        )
    ground_prior_px = None
    if equinox is not None:  # its regions and undecided pixels feed the flags below
        amb, amb_mask = equinox.region_resolution(), equinox.two_fold
        ground_prior_px = equinox.ground & mask
    if thesis is not None and fit is not None:
        thesis_normals_resolved = _resolve_thesis(thesis, mask, tau)
    else:
        thesis_normals_resolved = normals if fit is None else None

    # ---------------------------------------------------------------- 9. confidence and flags
    st.start("confidence")
    flags = np.zeros((H, W), np.uint16)
    flags[~mask] |= FLAG_OUTSIDE
    src_fit = fit if fit is not None else thesis
    unc_deg = np.asarray(getattr(src_fit, "uncertainty_deg", np.full((H, W), 2.0)), np.float32)
    lit_frames, sat_lit = _lit_counts(normals, sun_cam, dvalid, saturated, 0.05)
    lit_count = np.asarray(getattr(src_fit, "lit_count", lit_frames), np.int32)
    if fit is not None:
        alb_l = _albedo_of(fit)
    else:  # the thesis's K_D^sun: one value from the brightest pixels (Sec 6.5)
        alb_l = np.broadcast_to(np.asarray(thesis.kd_sun, np.float32), (H, W)).copy()
    known = mask & np.all(np.isfinite(normals), -1)
    flags[mask & ~known] |= FLAG_FIT_FAILED
    few = mask & (lit_count < min_lit)
    if fit is not None:
        # The fit's own verdicts (solargonio.normals.FitFlag) map onto ours.
        from solargonio.normals import FitFlag

        fflags = np.asarray(fit.flags).astype(np.int64)
        few |= mask & ((fflags & int(FitFlag.TOO_FEW_LIT)) != 0)
        flags[mask & ((fflags & int(FitFlag.ILL_CONDITIONED)) != 0)] |= FLAG_ILL_CONDITIONED
        flags[mask & ((fflags & int(FitFlag.LOW_SIGNAL)) != 0)] |= FLAG_NEVER_LIT
        if equinox is None and not geometry.ambiguous:
            flags[mask & ((fflags & int(FitFlag.ALBEDO_FROM_PRIOR)) != 0)] |= FLAG_PRIOR_ONLY
    flags[few] |= FLAG_FEW_LIT
    # Sun signal: the brightest sun-diffuse sample above noise and the sky's own level.
    sun_peak = dlum.max(axis=0)
    sky_l = np.nan_to_num(sky_term) @ _LUMA
    never = mask & (sun_peak < np.maximum(5.0 * noise, 0.5 * sky_l))
    never |= _no_direct_sun_evidence(
        dlum, dvalid, sun_cam, irradiance_raw, inp.up_cam(), alb_l, mask & known, noise, normals
    )
    bounce_lit = np.zeros((H, W), bool)
    if equinox is None and not geometry.ambiguous:  # (the equinox stage decides its own)
        bounce_lit = _bounce_lit_by_neighbours(
            dlum,
            dvalid,
            sun_cam,
            irradiance_raw,
            inp.up_cam(),
            alb_l,
            mask & known,
            normals,
            level=level_ground_px,
        )
    never |= bounce_lit
    flags[never] |= FLAG_NEVER_LIT
    grazing = _grazing_only_evidence(
        normals,
        sun_cam,
        dvalid,
        alb_l,
        mask & known,
        local=equinox is None and not geometry.ambiguous,
    )
    flags[grazing] |= FLAG_GRAZING_ONLY
    # Near-black: even the brightest sun of the day would leave it within 5 noise sigma.
    alb_peak = np.asarray(alb_l, np.float64) * float(np.max(irradiance_raw))
    dark = mask & np.isfinite(alb_peak) & (alb_peak < 5.0 * noise)
    flags[dark] |= FLAG_DARK
    flags[mask & (unc_deg > max_unc)] |= FLAG_ILL_CONDITIONED
    flags[mask & (sat_lit * 3 > np.maximum(lit_frames, 1))] |= FLAG_SATURATED
    flags[unsep & mask] |= FLAG_UNSEPARATED
    if sky_est is not None:
        flags[
            mask
            & np.isin(sky_est.source, (sky.SOURCE_CONSTANT, sky.SOURCE_NEAREST))
            & (sky_est.model in ("per-pixel", "normal-model"))
        ] |= FLAG_SKY_FALLBACK
        # (near a great circle the equinox stage refits the frames with their sky: not used)
        borrowed_sky = (
            mask
            & (sky_est.source == sky.SOURCE_NEAREST)
            & (sky_est.model in ("per-pixel", "normal-model"))
            & (equinox is None and not geometry.ambiguous)
        )
    else:
        borrowed_sky = np.zeros((H, W), bool)
    low_margin = np.zeros((H, W), bool)
    if amb is None and amb_mask.any():
        # Unresolved two-fold pixels: the candidate is a coin toss, say so.
        flags[amb_mask] |= FLAG_AMBIGUOUS | FLAG_LOW_MARGIN
        low_margin = amb_mask.copy()
    if amb is not None:
        flags[amb_mask] |= FLAG_AMBIGUOUS
        margins = np.asarray(getattr(amb, "margins", []), float)
        regions = np.asarray(amb.regions)
        if margins.size:
            reg_margin = np.concatenate([[np.inf], margins])
            low_margin = amb_mask & (reg_margin[np.clip(regions, 0, margins.size)] < 0.2)
        und = getattr(amb, "undecided", None)
        if und is not None:
            low_margin |= amb_mask & np.asarray(und, bool)
        flags[low_margin] |= FLAG_LOW_MARGIN
    unknown = (
        flags
        & (
            FLAG_OUTSIDE
            | FLAG_FIT_FAILED
            | FLAG_FEW_LIT
            | FLAG_NEVER_LIT
            | FLAG_DARK
            | FLAG_GRAZING_ONLY
            | FLAG_PRIOR_ONLY
        )
    ) != 0
    unknown |= borrowed_sky
    normals[unknown] = np.nan
    if ground_prior_px is not None:  # where the normal survived the checks above
        flags[ground_prior_px & ~unknown] |= FLAG_GROUND_PRIOR
    if level_sky_px is not None:
        flags[level_sky_px & ~unknown] |= FLAG_LEVEL_GROUND_SKY
    weak_pool_stats = None
    if WEAK_POOL and fit is not None and equinox is None and not geometry.ambiguous:
        # The weak component of each normal (the pole's direction, over one day) pooled over
        # the neighbours that agree on the strong one (`_pool_weak_components`).
        t_sub = time.perf_counter()
        normals, unc_deg, pooled_px, weak_pool_stats = _pool_weak_components(
            fit, normals, unc_deg, mask & ~unknown
        )
        flags[pooled_px] |= FLAG_WEAK_POOLED
        weak_pool_stats["seconds"] = round(time.perf_counter() - t_sub, 4)
    conf = 1.0 / (1.0 + (np.nan_to_num(unc_deg, nan=90.0) / 5.0) ** 2)
    conf *= np.minimum(1.0, lit_count / (2.0 * min_lit))
    conf *= _model_fit_confidence(fit)
    if fit is not None:
        # A normal resting on the albedo prior (two-fold per pixel: the data give only its
        # in-plane part) is halved, as the normals kernel's own confidence is: its uncertainty
        # is conditional on the prior. Measured (bench/pbr/RESULTS.md): such pixels are worse
        # than the others in 9 of 10 scenes, and at the equinox (most pixels) the rank
        # correlation of confidence with error was positive (lat65: +0.72 -> +0.22).
        prior_based = (fflags & int(FitFlag.ALBEDO_FROM_PRIOR)) != 0
        conf = np.where(prior_based, 0.5 * conf, conf)
    conf = np.where(low_margin, 0.5 * conf, conf)
    conf = np.where((flags & (FLAG_UNSEPARATED | FLAG_SATURATED)) != 0, 0.5 * conf, conf)
    conf = np.where(unknown, 0.0, conf)
    conf = np.where(mask, conf, np.nan).astype(np.float32)
    # RGB albedo: the luminance albedo times the pixel's diffuse chromaticity.
    if separation is not None:
        kd = np.asarray(separation.kd, np.float32)
        kd_l = np.maximum(kd @ _LUMA, 1e-12)
        chroma = kd / kd_l[..., None]
        bad = ~np.all(np.isfinite(chroma), -1)
    else:
        bad = np.ones((H, W), bool)
        chroma = np.zeros((H, W, 3), np.float32)
    if bad.any():
        # Sum of the diffuse colour over each pixel's clearly lit valid frames (NaN as 0).
        cs = _lit_colour_sums(diffuse, dvalid, np.nan_to_num(normals), sun_cam, 0.3)["lit_sum"]
        alt = cs / np.maximum(cs @ _LUMA, 1e-12)[..., None]
        chroma[bad] = alt[bad]
    albedo = (chroma * np.nan_to_num(alb_l)[..., None]).astype(np.float32)
    albedo[unknown] = np.nan
    lit_mask = mask & ~unknown
    st.done(
        coverage=float(lit_mask.sum() / max(mask.sum(), 1)),
        flag_counts={k: int(((flags & v) != 0).sum()) for k, v in FLAG_BITS.items()},
        median_confidence=float(np.nanmedian(conf[mask])) if mask.any() else None,
        median_uncertainty_deg=float(np.nanmedian(unc_deg[lit_mask])) if lit_mask.any() else None,
        weak_pool=weak_pool_stats,
    )

    # The fit's (F, H, W) luminance and the unclipped-sample mask are done with: free them
    # before the height and mesh stages (their solvers are the next memory peak).
    del dlum, valid, lum_with_sky, colour_with_sky
    lit_frames = sat_lit = lit_count = alb_l = known = few = sun_peak = sky_l = never = None
    alb_peak = dark = low_margin = kd = kd_l = chroma = bad = cs = alt = fflags = None
    park_frames()  # no stage reads the frames from here on (spill mode)

    # ---------------------------------------------------------------- 10. height
    st.start("height")
    integration = None
    height = None
    if lit_mask.sum() >= 2:
        from scipy import ndimage

        from solargonio.integrate import integrate, integrate_on_ground

        # The level ground (found in the shadows stage, or set level by the equinox stage's
        # prior) and the objects on it are integrated apart, the ground on its plane, the
        # objects then set on it (`integrate_on_ground`): one solve bends the ground into the
        # objects across the depth steps that normals cannot see. 96 px bench, rms height
        # error [px], one solve -> apart: lat 40 solstice seeds 7-11 36.8 / 41.3 / 39.1 /
        # 37.4 / 37.0 -> 14.0 / 11.3 / 8.6 / 24.3 / 22.9, lat 0 seeds 7 / 9 44.7 / 52.4 ->
        # 7.1 / 25.9, lat 40 / 65 equinox 54.0 / 48.9 -> 39.4 / 30.6; Mitsuba depth rms
        # relative to the mean, solstice lat 40 / 65 / 0 17.5 / 24.9 / 18.9 -> 15.9 / 14.9 /
        # 15.3 %, equinox lat 40 / 65 59.5 / 58.6 -> 17.2 / 25.6 %.
        on_ground = (flags & FLAG_GROUND_PRIOR) != 0
        if level_ground_px is not None:
            on_ground |= level_ground_px
        if on_ground.any():
            # ... grown through the pixels whose fitted normals are within HEIGHT_GROUND_GROW_DEG
            # of the up direction (the level test leaves much of the ground out where the sun
            # stays low: at lat 65 it found 1928 of ~3750 ground pixels).
            up_unit = inp.up_cam() / np.linalg.norm(inp.up_cam())
            near_level = lit_mask & (
                np.nan_to_num(normals @ up_unit) > np.cos(np.radians(HEIGHT_GROUND_GROW_DEG))
            )
            on_ground |= ndimage.binary_propagation(on_ground & near_level, mask=near_level)
        on_ground = _open_ground(on_ground & lit_mask, mask)
        ground_colour = _ground_materials(albedo, on_ground, lit_mask, mask)
        on_ground &= ground_colour
        if on_ground.any():
            # ... and the ground the level area missed between the objects: pieces within
            # HEIGHT_GROUND_GROW_DEG of up in the ground's colours, not connected to it through
            # such pixels (so not grown into), of at least HEIGHT_GROUND_PIECE_PER_ROOT
            # sqrt(mask size) pixels; left out, they join the objects around them into one
            # piece with steps inside. This takes back the enclosed level pieces that
            # `_open_ground` dropped when they are in the ground's colours: the colour, not
            # the enclosure, now tells a cap from the ground (a level top in the ground's own
            # colour is then taken as ground).
            up_unit = inp.up_cam() / np.linalg.norm(inp.up_cam())
            missed = (
                lit_mask
                & ground_colour
                & ~on_ground
                & (np.nan_to_num(normals @ up_unit) > np.cos(np.radians(HEIGHT_GROUND_GROW_DEG)))
            )
            pieces, n_pieces = ndimage.label(missed)
            if n_pieces:
                large = np.bincount(pieces.ravel()) >= HEIGHT_GROUND_PIECE_PER_ROOT * np.sqrt(
                    lit_mask.sum()
                )
                large[0] = False
                on_ground |= large[pieces]
        split = on_ground.sum() >= LEVEL_MIN_PIXELS and (lit_mask & ~on_ground).sum() >= 2
        if split:
            # The ground must outweigh what is set on it: where little of it was found level
            # (lat 65 solstice: 1928 px against one 4243 px piece of objects and undetected
            # ground), the rest is not an object on it, and one solve is better.
            pieces, n_pieces = ndimage.label(lit_mask & ~on_ground)
            largest = np.bincount(pieces.ravel())[1:].max() if n_pieces else 0
            split = bool(on_ground.sum() > largest)
        try:
            # One weighted solve: the confidence already down-weights doubtful normals. No
            # robust (Cauchy) reweighting: it cuts the ground's narrow strips beside the
            # objects rather than the objects' outlines and bends the ground (96 px bench,
            # rms height error against the truth [px], robust / plain: lat 40 solstice seeds
            # 7-11 54.5-75.4 / 36.8-41.3, lat 0 50.8-59.1 / 44.7-52.4, lat 65 55.0-64.1 /
            # 36.7-39.3, equinox 48.7-51.6 / 48.9-54.0; Mitsuba solstice lat 40 / 65 / 0 depth
            # rms 17.5 / 24.1 / 22.9 % vs 17.5 / 24.9 / 18.9 %),
            # and it cost 4 solves (259 s of 443 s at 1 MP). Relative residual
            # 1e-4, not the solver's default 1e-6: the solver's error is then far below the
            # normals' (256 px synth, lat 40 solstice: rms height error against the truth
            # 127.1606 at 1e-6, 127.1605 at 1e-4), in half the PCG iterations (1 MP: 93 ->
            # 46, 8.1 -> 4.1 s CPU; the gradient misfit equal to 4 digits).
            solve = dict(
                mask=lit_mask,
                weights=_height_weights(conf, unc_deg, equinox),
                camera=inp.camera,
                tol=HEIGHT_TOLERANCE,
                max_iterations=500,
            )
            placements = None
            if split:
                integration, placements, ground_tilt = integrate_on_ground(
                    normals, on_ground, ground_normal=inp.up_cam(), **solve
                )
            else:
                integration = integrate(normals, **solve)
            height = integration.height
            on_ground_info = (
                {"applied": False, "reason": "no level ground found"}
                if not split
                else {
                    "applied": True,
                    "ground_pixels": int(on_ground.sum()),
                    # the ground's heights are the level plane's; how level its normals read
                    "ground_tilt_deg_median": None if ground_tilt is None else float(ground_tilt),
                    "placed": sum(p.shift is not None for p in placements),
                    "not_placed": sum(p.shift is None for p in placements),
                    "components": [p.as_dict() for p in placements[:50]],
                }
            )
            st.done(
                on_ground=on_ground_info,
                components=integration.n_components,
                residual_rms=integration.residual_rms,
                method=integration.method,
                iterations=integration.iterations,
                converged=bool(integration.converged),
                robust=False,
            )
        except DegenerateSceneError as err:
            st.done("skipped", f"cannot integrate: {err}")
    else:
        st.done("skipped", "fewer than 2 pixels with a known normal")

    # ---------------------------------------------------------------- 11. mesh
    st.start("mesh")
    mesh_obj = None
    if mesh_kind == "none":
        st.done("skipped", "mesh 'none' requested")
    elif height is None or not np.isfinite(height).any():
        st.done("skipped", "no height map")
    else:
        from solargonio import mesh as mesh_mod

        colours = np.clip(albedo / max(np.nanpercentile(albedo, 99), 1e-12), 0, 1)
        valid_h = np.isfinite(height)
        if mesh_kind == "adaptive":
            mesh_obj = mesh_mod.adaptive_mesh(
                height, mask=valid_h, normals=normals, colors=colours, camera=inp.camera
            )
        else:
            mesh_obj = mesh_mod.grid_mesh(
                height,
                mask=valid_h,
                normals=normals,
                colors=colours,
                camera=inp.camera,
                components=integration.components,
            )
        st.done(
            vertices=int(len(mesh_obj.vertices)), faces=int(len(mesh_obj.faces)), kind=mesh_kind
        )

    # ---------------------------------------------------------------- report
    stats = {
        "coverage": float(lit_mask.sum() / max(mask.sum(), 1)),
        "pixels_mask": int(mask.sum()),
        "pixels_with_normal": int(lit_mask.sum()),
        "ambiguity_regions": int(len(getattr(amb, "margins", []))) if amb is not None else 0,
        "ambiguous_pixels": int(amb_mask.sum()),
        # Normals from the level-ground prior (equinox stage; flag GROUND_PRIOR).
        "ground_prior_pixels": int(((flags & FLAG_GROUND_PRIOR) != 0).sum()),
        # Level ground whose sky is its own (flag LEVEL_GROUND_SKY).
        "level_ground_sky_pixels": int(((flags & FLAG_LEVEL_GROUND_SKY) != 0).sum()),
        # Two-fold pixels on a well-conditioned path: unknown (flag PRIOR_ONLY).
        "prior_only_pixels": int(((flags & FLAG_PRIOR_ONLY) != 0).sum()),
        # Sky borrowed from the nearest pixel (no first-fit normal): unknown (flag SKY_FALLBACK).
        "borrowed_sky_pixels": int(borrowed_sky.sum()),
        # Up-facing readings a ground-facing neighbour explains as bounce-lit (flag NEVER_LIT).
        "bounce_lit_pixels": int(bounce_lit.sum()),
        "conditioning": geo_stats,
        "sky_model": sky_est.model if sky_est is not None else "none",
        "sky_reason": sky_est.reason if sky_est is not None else "sky model 'none' requested",
        "illuminant_per_frame": bool(use_drift),
        "highlights": hl,
        "median_uncertainty_deg": float(np.nanmedian(unc_deg[lit_mask]))
        if lit_mask.any()
        else None,
    }
    report = {
        "solargonio": _version(),
        "pipeline": "outdoor",
        "inputs": inputs_info,
        "options": {
            "sky_model": sky_model,
            "illuminant": None if illuminant is None else list(map(float, np.ravel(illuminant))),
            "per_frame_illuminant": per_frame_ill,
            "min_sun_elevation_deg": min_elev,
            "normals_method": normals_method,
            "min_lit_frames": min_lit,
            "mesh": mesh_kind,
        },
        "stages": [s.to_dict() for s in st.records],
        "skipped": {s.name: s.reason for s in st.records if s.status == "skipped"},
        "timings_s": {s.name: round(s.seconds, 4) for s in st.records},
        # ru_maxrss after each stage: the process's peak so far, so a rise names the stage.
        "peak_rss_mb": dict(st.peak_rss_mb),
        "statistics": stats,
        "flag_bits": FLAG_BITS,
        "illuminant_rgb": ill_frames.tolist(),
        "irradiance": irradiance.tolist(),
        "sun_cam": sun_cam.tolist(),
    }
    spills: dict = {}
    if spilling:
        frames_out, diffuse_out, spills = _spilled_outputs(
            frames_disk, diffuse, separation, mask, spill_dir
        )
        memory = {"spilled": True, "spill_folder": str(spill_dir or "system temporary")}
        memory["spill_MB"] = round(sum(v.nbytes for v in set(spills.values())) / 2**20, 1)
    elif separation is None and mask.all():
        frames_out = frames
        diffuse_out = diffuse  # the sky-free frames themselves: no copy of the stack
        memory = {"spilled": False}
    elif separation is None:
        frames_out = frames
        diffuse_out = np.where(mask[None, ..., None], diffuse, np.nan).astype(np.float32)
        memory = {"spilled": False}
    else:
        frames_out = frames
        diffuse_out = diffuse
        diffuse_out[:, ~mask] = np.nan
        memory = {"spilled": False}
    report["memory"] = memory
    res = OutdoorResult(
        normals=normals,
        albedo=albedo,
        confidence=conf,
        flags=flags,
        sky=sky_term,
        height=height,
        mesh=mesh_obj,
        diffuse=diffuse_out,
        frames_no_sky=frames_out,
        illuminant=ill_frames,
        irradiance=np.asarray(irradiance, np.float32),
        sun_cam=sun_cam,
        mask=mask,
        stages=st.records,
        report=report,
        sky_estimate=sky_est,
        separation=separation,
        fit=fit,
        thesis=thesis,
        ambiguity=amb,
        integration=integration,
        geometry=geometry,
        fit_valid=dvalid,
        spills=spills,
    )
    res.thesis_normals = thesis_normals_resolved
    return res


def _separate_spilled(frames, ill_frames, mask, saturated, directory):
    """`solargonio.separation.separate` row block by row block into a `SpilledStack`.

    Each block is separated on its own (the kernel works per pixel; the noise floor, the one
    quantity it takes from the whole stack, is computed once here as `separate` would), K_D
    parallel to K_S keeps the sky-free frames as in the in-memory path. Returns
    ``(Separation with .diffuse the spill's memmap, SpilledStack)``.
    """
    from solargonio.illuminant import default_noise_floor
    from solargonio.separation import separate

    disk = SpilledStack(frames.shape, directory)
    floor = default_noise_floor(frames, mask)
    parts = []
    for r0, r1 in _masked_row_blocks(disk, mask):
        block = np.ascontiguousarray(frames[:, r0:r1])
        part = separate(
            block,
            illuminant=ill_frames,
            mask=mask[r0:r1],
            saturated=saturated[:, r0:r1],
            outputs=("diffuse",),
            noise_floor=floor,
        )
        d = part.diffuse
        unsep = _unseparated_mask(part)
        if unsep.any():
            d[:, unsep] = block[:, unsep]
        disk.write_rows(r0, d)
        parts.append(dataclasses.replace(part, diffuse=None))
        del block, d, part
    maps = {
        name: np.concatenate([getattr(p, name) for p in parts])
        for name in ("kd", "confidence", "angle_deg", "residual", "flags", "valid_count")
    }
    return dataclasses.replace(parts[0], diffuse=disk.array, **maps), disk


def _masked_row_blocks(disk: SpilledStack, mask: np.ndarray) -> list[tuple[int, int]]:
    """`SpilledStack.row_blocks`, each with at least one mask pixel (empty ones merged into
    a neighbour): `separate` refuses an empty mask."""
    rows_used = mask.any(axis=1)
    blocks: list[list[int]] = []
    for r0, r1 in disk.row_blocks():
        if blocks and not rows_used[blocks[-1][0] : blocks[-1][1]].any():
            blocks[-1][1] = r1  # the previous block had no mask pixel: grow it
        else:
            blocks.append([r0, r1])
    if len(blocks) > 1 and not rows_used[blocks[-1][0] : blocks[-1][1]].any():
        last = blocks.pop()
        blocks[-1][1] = last[1]
    return [(a, b) for a, b in blocks]


def _lit_colour_sums(stack, valid, normals, sun_cam, min_cos: float) -> dict:
    """`solargonio._core.sky_lit_colour_sums` of an in-memory or spilled stack (per pixel, so
    row blocks give the same sums)."""
    from solargonio import _core

    sun = np.ascontiguousarray(sun_cam, dtype=np.float32)
    if not isinstance(stack, SpilledStack):
        return _core.sky_lit_colour_sums(
            np.ascontiguousarray(stack, dtype=np.float32),
            np.ascontiguousarray(valid, dtype=bool),
            np.ascontiguousarray(normals, dtype=np.float32),
            sun,
            min_cos,
        )
    parts = [
        _core.sky_lit_colour_sums(
            stack.read_rows(r0, r1),
            np.ascontiguousarray(valid[:, r0:r1], dtype=bool),
            np.ascontiguousarray(normals[r0:r1], dtype=np.float32),
            sun,
            min_cos,
        )
        for r0, r1 in stack.row_blocks()
    ]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


#: Row block of the sky refinement's pass over a spilled diffuse component (`_refine_sky_colour`)
#: [bytes of stack]: the block read back sits on the normal stage's memory plateau.
RESIDUAL_BLOCK_BYTES = 8 * 2**20


def _spilled_outputs(frames_disk, diffuse, separation, mask, directory):
    """The result's two stacks on disk: ``(frames_no_sky, diffuse, spills)``, as the
    in-memory path makes them (diffuse NaN outside the mask; the sky-free frames themselves
    where nothing was separated)."""
    spills = {"frames_no_sky": frames_disk}
    if separation is not None:
        outside = ~mask
        if outside.any():
            for r0, r1 in diffuse.row_blocks():
                d = diffuse.read_rows(r0, r1)
                d[:, outside[r0:r1]] = np.nan
                diffuse.write_rows(r0, d)
        spills["diffuse"] = diffuse
    elif mask.all():
        spills["diffuse"] = frames_disk  # the sky-free frames themselves
    else:
        d_disk = SpilledStack(frames_disk.shape, directory)
        for f in range(frames_disk.shape[0]):
            d_disk.write_frame(f, np.where(mask[..., None], frames_disk.read_frame(f), np.nan))
        spills["diffuse"] = d_disk
    return frames_disk.array, spills["diffuse"].array, spills


def _rgb_albedo(albedo_lum, normals, sun_cam, stack, valid) -> np.ndarray:
    """RGB albedo: the luminance albedo times the pixel's colour over its clearly lit frames.

    Lit = ``n . s > 0.3`` by the given normals; a pixel with no such frame (a failed normal)
    takes its colour over all valid frames. NaN where the luminance albedo is unknown.
    """
    # One pass over the stack per pixel (Rust): no per-frame (H, W, 3) temporaries.
    sums = _lit_colour_sums(stack, valid, normals, sun_cam, 0.3)
    none_lit = (sums["lit_count"] == 0)[..., None]
    colsum = np.where(none_lit, sums["all_sum"], sums["lit_sum"])
    lum = colsum @ _LUMA
    chroma = np.where((lum > 0)[..., None], colsum / np.maximum(lum, 1e-12)[..., None], 1.0)
    # An ill-conditioned fit can return an absurd albedo; the sky model scales with it.
    a = np.asarray(albedo_lum, np.float32)
    fin = np.isfinite(a)
    if fin.any():
        a = np.where(fin, np.clip(a, 0.0, 3.0 * np.percentile(a[fin], 99)), np.nan)
    return (chroma * a[..., None]).astype(np.float32)


#: When the level ground takes its own sky (`_ground_sky_choice`: the shared model failed it),
#: the shared model is fitted again on the ground and the pixels whose first-fit normal is
#: within this mean angle of its 4-neighbours' [degrees] (`_coherent_first_fit`). Measured on
#: the Mitsuba solstice renders (automatic mask; medians): objects 6-10, the shadowed ground
#: next to them that the level test misses 20-38 (its first fits 18-64 deg off), mixed
#: silhouette pixels 29-32. Objects' normals (lat40 / lat65 / lat0 / fixture) without the
#: refit 14.89 / 10.49 / 14.45 / 14.63 deg, with it (20) 14.53 / 11.04 / 12.21 / 15.87, the
#: ground 6.35 / 6.64 / 3.90 / 7.21 -> 5.68 / 6.46 / 4.48 / 4.33. Always (not only then) it
#: cost synth (lat 40 solstice, all pixels) 3.67 -> 4.56 deg, and with a user's object mask
#: 10.55 -> 12.18 (lat40) and 11.48 -> 13.73 (lat0): there the limb pixels carry sky evidence.
FIRST_PASS_COHERENCE_DEG = 20.0


def _coherent_first_fit(normals, mask) -> np.ndarray:
    """Mean angle [degrees] between each pixel's normal and its 4-neighbours' inside ``mask``,
    (H, W); 90 where the pixel has no such neighbour or no normal."""
    n = np.nan_to_num(np.asarray(normals, np.float64))
    ok = mask & np.all(np.isfinite(normals), -1)
    H, W = ok.shape
    n_pad = np.pad(n, ((1, 1), (1, 1), (0, 0)))
    ok_pad = np.pad(ok, 1)
    total = np.zeros((H, W))
    count = np.zeros((H, W))
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb = n_pad[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
        nb_ok = ok_pad[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W] & ok
        ang = np.degrees(np.arccos(np.clip(np.sum(n * nb, -1), -1.0, 1.0)))
        total += np.where(nb_ok, ang, 0.0)
        count += nb_ok
    return np.where(count > 0, total / np.maximum(count, 1), 90.0)


def _level_regressors(sun_cam, irradiance, sky_ratio, up_cam) -> tuple[np.ndarray, np.ndarray]:
    """The level surface's two per-frame regressors (`_level_fit`): the sun term
    ``g_f = E_f max(0, u.s_f)`` with u the camera's up, and the sky term ``d_f = E_f k_f``."""
    E = np.asarray(irradiance, np.float64)
    up = np.asarray(up_cam, np.float64)
    g = E * np.clip(np.asarray(sun_cam, np.float64) @ up, 0, None)
    return g, E * np.asarray(sky_ratio, np.float64)


def _ground_sky_estimate(frames, ground, saturated, sun_cam, irradiance, sky_ratio, up_cam, noise):
    """The level ground's sky (`_level_ground`), apart from the objects', from each pixel's
    own lit frames: per channel ``I_f = a E_f max(0, u.s_f) + b E_f k_f`` (`_level_fit`; the
    normal is the camera's up, so the sky coefficient ``b`` is not confounded with a normal's
    pole component) gives the term ``b E_f k_f``, a rank-1 per-pixel sky (`sky.SkyEstimate`,
    model "per-pixel", profile ``E_f k_f``). Not from the ground's shadow samples: those lie in
    the objects' cast shadows, where the objects hide part of the sky and all of the
    circumsolar sky (measured on synth, lat 40 solstice: a model fitted on them gave the open
    ground 0.55-0.7 of its true sky, its normals 2.69 -> 4.04 deg)."""
    F, H, W, _ = frames.shape
    g, d = _level_regressors(sun_cam, irradiance, sky_ratio, up_cam)
    idx = np.flatnonzero(ground)
    term = np.full((H * W, 3), np.nan, np.float32)
    valid = None if saturated is None else ~np.asarray(saturated, bool).reshape(F, -1)
    for c0 in range(0, idx.size, LEVEL_CHUNK):
        ii = idx[c0 : c0 + LEVEL_CHUNK]
        v = np.ones((F, ii.size), bool) if valid is None else valid[:, ii]
        rows = np.asarray(frames).reshape(F, -1, 3)[:, ii]  # (F, chunk, 3)
        for c in range(3):
            _, b, _, _, _ = _level_fit(rows[..., c], v, g, d, noise)
            term[ii, c] = np.clip(np.nan_to_num(b), 0.0, None) * float(d.mean())
    term = term.reshape(H, W, 3)
    profile = np.repeat((d / max(float(d.mean()), 1e-12))[:, None], 3, axis=1)
    return sky.SkyEstimate(
        model="per-pixel",
        profile=profile.astype(np.float32),
        term=term,
        source=np.where(ground, sky.SOURCE_OWN_SHADOW, sky.SOURCE_NONE).astype(np.uint8),
        reason="level ground: sky from each pixel's own sequence with the known up",
        noise_sigma=float(noise),
    )


def _height_weights(conf, unc_deg, equinox):
    """The height solve's weights (H, W): the confidence, except that at the equinox its
    uncertainty term is the fit's noise alone (`EquinoxNormals.noise_uncertainty_deg`), not
    the albedo's spread within a segment (`solargonio.albedo._albedo_spread`). That spread
    ranks the normals' error (Spearman over the bench's seeds 7-11 at 40 N -0.40 -> -0.69) but,
    as a weight, reshapes each object along its albedo's r: synth equinox height rms over seeds
    7-11 40 N 15.2 -> 16.3 px, 65 N 23.5 -> 24.6 (bench/pbr/RESULTS.md, eq5)."""
    w = np.nan_to_num(np.asarray(conf, np.float64))
    noise = None if equinox is None else equinox.result.noise_uncertainty_deg
    if noise is None:
        return w.astype(np.float32)
    unc = np.asarray(unc_deg, np.float64)
    noise = np.asarray(noise, np.float64)
    ok = np.isfinite(unc) & np.isfinite(noise)
    swap = (1.0 + (np.where(ok, unc, 0.0) / 5.0) ** 2) / (
        1.0 + (np.where(ok, noise, 0.0) / 5.0) ** 2
    )
    return np.where(ok, w * swap, w).astype(np.float32)


def _open_ground(level: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The pieces of the level area ``level`` that are ground for the height stage: those
    that reach the image's edge or the mask's outside (the ground runs on behind and beside
    the objects). A level piece the mask encloses, such as a cylinder's cap, is the top of
    an object: set on the ground plane, it would pull the object down to it."""
    from scipy import ndimage

    lab, n_lab = ndimage.label(level)
    if n_lab == 0:
        return level
    outside = ~mask
    outside[0, :] = outside[-1, :] = outside[:, 0] = outside[:, -1] = True
    touching = ndimage.binary_dilation(outside) & level
    keep = np.zeros(n_lab + 1, bool)
    keep[np.unique(lab[touching])] = True
    keep[0] = False
    return keep[lab]


#: The height stage's ground: the level ground grown through the connected pixels whose normals
#: are within this angle of the up direction [deg]. 96 px bench, rms height [px], not grown /
#: 6 / 12 deg: lat 65 solstice seeds 7 / 9 / 11 38.3 / 41.6 / 27.9 -> 9.4 / 22.6 / 12.0 (8.8 /
#: 22.6 / 11.8), lat 40 seeds 7-11 13.7 / 11.1 / 10.1 / 24.1 / 20.0 -> 13.5 / 7.3 / 8.5 / 23.6
#: / 18.3 (seed 8 23.8 at 12), lat 0 seeds 7 / 9 / 10 7.1 / 25.9 / 24.0 -> 9.0 / 25.4 / 22.6;
#: equinox and the Mitsuba renders equal (Mitsuba lat 65 15.0 / 15.0 / 15.2 %).
HEIGHT_GROUND_GROW_DEG = 6.0
#: ... and joined by the pieces within that angle in the ground's colours that are not connected
#: to it, of at least this times sqrt(the mask's size) pixels (speckle stays out). 96 px bench,
#: rms height [px], seeds 7-11, without / with: solstice lat 0 / 40 / 65 6.2 / 11.3 / 10.7 ->
#: 6.2 / 9.6 / 6.5 (lat 65 seed 9 22.6 -> 3.9), coated 11.1 -> 9.5, equinox lat 0 / 40 / 65
#: 21.7 / 13.1 / 24.6 -> 21.2 / 13.1 / 25.0; Mitsuba equal. Without the size floor single
#: pixels cut thin bridges: lat 65 solstice seed 10 5.2 -> 9.8, lat 0 equinox seed 8 25 -> 40.
HEIGHT_GROUND_PIECE_PER_ROOT = 0.3
#: `_ground_materials`: a colour (material) belongs to the ground when at least this share of
#: its pixels is in the level area.
GROUND_MATERIAL_SHARE = 0.5
#: ... and a mostly level colour none of whose pieces reaches the image's edge still is when this
#: share of the pixels around it is the edge-reaching ground's. 96 px bench and Mitsuba: caps
#: 0.08-0.14, patches of the ground 0.45-0.74.
GROUND_COLOUR_SURROUNDED = 0.3
#: ... colours clustered to this RMS spread (rg chromaticity; `albedo.material_segments`'s) on
#: at most this many pixels.
_GROUND_COLOUR_TOL = 0.035
_GROUND_COLOUR_SAMPLES = 20000


def _ground_materials(
    albedo: np.ndarray, level: np.ndarray, mask: np.ndarray, scene: np.ndarray | None = None
) -> np.ndarray:
    """Pixels whose colour is the ground's: a level piece in an object's colour (a cylinder's
    cap, level like the ground and touching it at its ends) is the object's top.

    A colour is the ground's when most of its pixels are level and, given the scene's mask
    ``scene``, some piece of its level pixels (connected within the colour) reaches the
    image's edge (or, when no colour does, the outside of ``scene``), or its pieces are
    mostly surrounded by such ground (``GROUND_COLOUR_SURROUNDED``): a cap in a colour of its
    own is level throughout but enclosed by its object, the ground behind it and the
    background. 96 px bench, rms height [px] without / with the test: lat 40 solstice seed 10
    23.6 / 9.2, lat 0 seeds 9 / 10 25.5 / 22.8 -> 6.4 / 6.9, lat 65 seed 10 21.7 / 5.2, lat 40
    equinox seed 10 22.4 / 7.3, every other seed and the Mitsuba renders equal.

    Colours are `albedo.material_segments`' clusters of the rg chromaticity (its tolerance),
    found on at most ``_GROUND_COLOUR_SAMPLES`` pixels and then given to every pixel by the
    nearest cluster mean: labelling all pixels for every trial cluster count took 7.9 s and
    277 MB at 1 MP."""
    from solargonio.albedo import _cluster_chroma

    ok = mask & np.all(np.isfinite(albedo), -1)
    total = albedo.sum(-1, dtype=np.float32)
    ok &= total > 0
    if not ok.any():
        return np.ones_like(level)
    rg = (albedo[ok][:, :2] / total[ok][:, None]).astype(np.float32)
    step = max(1, rg.shape[0] // _GROUND_COLOUR_SAMPLES)
    sub = rg[::step]
    sub_labels = _cluster_chroma(sub.astype(np.float64), _GROUND_COLOUR_TOL, 10)
    means = np.stack([sub[sub_labels == k].mean(0) for k in np.unique(sub_labels)])
    # the nearest mean by scipy's vector quantiser (C; the per-mean NumPy loop took 0.4 s at 1 MP)
    from scipy.cluster.vq import vq

    colour, _ = vq(rg, means.astype(np.float32), check_finite=False)
    on_level = np.bincount(colour[level[ok]], minlength=len(means))
    counts = np.bincount(colour, minlength=len(means))
    ground_colours = on_level >= GROUND_MATERIAL_SHARE * np.maximum(counts, 1)
    if scene is not None:
        colour_map = np.full(level.shape, -1, np.int32)
        colour_map[ok] = colour
        candidates = np.flatnonzero(ground_colours)
        everywhere = np.ones_like(scene)
        pieces = [level & (colour_map == k) for k in candidates]
        # The image's edge first: a tall object's cap may also meet the scene's outside
        # where it is seen against the background above the ground.
        at_edge = [_open_ground(piece, everywhere).any() for piece in pieces]
        if not any(at_edge):  # the ground cropped by the scene's mask: its outside instead
            at_edge = [_open_ground(piece, scene).any() for piece in pieces]
        from scipy import ndimage

        open_ground = np.zeros_like(level)
        for piece, keep in zip(pieces, at_edge):
            if keep:
                open_ground |= piece
        for i, piece in enumerate(pieces):
            # ... or is mostly surrounded by that ground (a patch of the ground's texture)
            if not at_edge[i] and piece.any():
                around = ndimage.binary_dilation(piece) & ~piece & scene
                share = (around & open_ground).sum() / max(around.sum(), 1)
                at_edge[i] = bool(share >= GROUND_COLOUR_SURROUNDED)
        ground_colours[candidates] = at_edge
    out = np.zeros_like(level)
    out[ok] = ground_colours[colour]
    return out


#: The level ground's own sky term replaces the shared model's there only when it explains
#: the ground's held-out lit frames better by this factor (RMS ratio; `_ground_sky_choice`).
GROUND_SKY_GATE = 0.9
#: ... scored on a regular subset of at most this many ground pixels.
GROUND_SKY_CHOICE_PIXELS = 20_000


def _ground_sky_choice(
    frames, ground, saturated, sun_cam, irradiance, sky_ratio, up_cam, noise, shared
):
    """Which sky the level ground takes: its own (`_ground_sky_estimate`) or the shared model's.

    A level Lambertian surface under the sky ``S`` shows ``I_f - S_f = a E_f max(0, u.s_f)``
    in its sunlit frames, whatever its albedo: the better sky leaves the smaller residual. Per
    ground pixel, on alternate sunlit frames (luminance): the level fit's ``(a, b)`` on one half
    (its sky ``b E_f k_f``) or ``a`` alone on the frames minus the shared term, each scored on
    the other half (cast-shadow frames dropped as in `_level_fit`). Returns the held-out RMS of
    both and ``chosen`` ("level" when below `GROUND_SKY_GATE` times the shared one's).
    """
    F = frames.shape[0]
    g, d = _level_regressors(sun_cam, irradiance, sky_ratio, up_cam)
    sums = {"level": [0.0, 0], "shared": [0.0, 0]}
    flat = np.asarray(frames).reshape(F, -1, 3)
    sat = None if saturated is None else np.asarray(saturated, bool).reshape(F, -1)
    all_idx = np.flatnonzero(ground)
    # A global answer: a regular subset of at most `GROUND_SKY_CHOICE_PIXELS` ground pixels, in
    # chunks ((F, chunk) temporaries, never (F, ground pixels) at 1 MP).
    all_idx = all_idx[:: max(1, all_idx.size // GROUND_SKY_CHOICE_PIXELS)]
    for c0 in range(0, all_idx.size, LEVEL_CHUNK):
        idx = all_idx[c0 : c0 + LEVEL_CHUNK]
        at = shared.frame_term_at(idx)
        obs = (flat[:, idx].astype(np.float32) @ _LUMA.astype(np.float32)).astype(np.float64)
        S = np.stack([at(f) @ _LUMA for f in range(F)]).astype(np.float64)
        valid = np.ones(obs.shape, bool) if sat is None else ~sat[:, idx]
        sun = valid & (g[:, None] > 0.05 * float(g.max()))
        order = np.cumsum(sun, axis=0)
        halves = (sun & (order % 2 == 0), sun & (order % 2 == 1))
        for h in (0, 1):
            fit_w, test_w = halves[h], halves[1 - h]
            a, b, _, _, _ = _level_fit(obs, fit_w, g, d, noise)
            pred_level = a[None] * g[:, None] + b[None] * d[:, None]
            # a alone on the frames minus the shared sky (robust as `_level_fit`)
            R = obs - S
            w = fit_w.copy()
            for _ in range(4):
                wf = w.astype(np.float64)
                with np.errstate(invalid="ignore", divide="ignore"):
                    a_s = (wf * g[:, None] * R).sum(0) / (wf * g[:, None] ** 2).sum(0)
                tol = np.maximum(3.0 * noise, 0.25 * np.abs(a_s)[None] * g[:, None])
                w = fit_w & (np.abs(R - a_s[None] * g[:, None]) <= tol)
            pred_shared = a_s[None] * g[:, None] + S
            ok = np.isfinite(pred_level) & np.isfinite(pred_shared) & test_w
            # Cast-shadow frames are far below either prediction: each squared residual is
            # capped at the level of a quarter of the pixel's sun term (the same cap for both).
            cap = (0.25 * np.nan_to_num(np.abs(a))[None] * g[:, None] + 3.0 * noise) ** 2
            for name, pred in (("level", pred_level), ("shared", pred_shared)):
                r2 = np.minimum(np.nan_to_num(obs - pred) ** 2, cap)
                sums[name][0] += float(np.sum(np.where(ok, r2, 0.0)))
                sums[name][1] += int(ok.sum())
    rms = {k: math.sqrt(v[0] / v[1]) if v[1] else math.inf for k, v in sums.items()}
    chosen = "level" if rms["level"] < GROUND_SKY_GATE * rms["shared"] else "shared"
    return {"heldout_rms": {k: round(v, 6) for k, v in rms.items()}, "chosen": chosen}


def _refine_sky(
    fit,
    frames,
    diffuse,
    separated,
    sun_cam,
    mask,
    saturated,
    sky_est,
    dvalid,
    ground=None,
):
    """Second sky round with the (much better) normals of the fit on sky-free frames.

    The first round's shadow frames come from a fit that still had the sky in its data; pixels
    whose first normal was poor got none and took the shared model. With the refitted normals
    the shadow frames are found again on the sky-free frames, the residual sky is estimated with
    the same model family and removed from the frames and the diffuse component (in place);
    last, each pixel's own shadow frames give its sky term a per-channel scale where that
    pays on held-out frames (`_refine_sky_colour`: the sky's colour a glossy coat changes).
    A level ``ground`` whose sky came from its own sequence (`_ground_sky_estimate`) takes no
    second round (one from shadow samples would bring back the bias that estimate avoids): the
    round runs on the rest of the mask.
    Returns ``(estimate, stats)`` or None when the first round found no pixel-dependent sky.
    """
    if sky_est is None or sky_est.model not in ("normal-model", "per-pixel"):
        return None
    n1 = np.asarray(fit.normals, np.float32)
    a1 = _albedo_of(fit)
    E1 = np.asarray(fit.irradiance, np.float64)
    shadow2 = sky.shadow_frames(
        n1,
        sun_cam,
        frames=frames,
        albedo=a1,
        irradiance=E1,
        mask=mask,
        saturated=saturated,
        uncertainty_deg=getattr(fit, "uncertainty_deg", None),
    )
    if not shadow2.any():
        return None
    if isinstance(dvalid, list):  # the caller's only reference: free it once used
        dvalid = dvalid.pop()
    alb_rgb = _rgb_albedo(a1, n1, sun_cam, diffuse, dvalid & mask[None])
    dvalid = None
    _release_freed_memory()  # the estimate's gathers are the stage's memory peak
    objects = mask if ground is None else mask & ~ground
    order = sky_est.normal_model.order if sky_est.normal_model is not None else 1
    est2 = sky.estimate_sky(
        frames,
        method=sky_est.model,
        mask=objects,
        saturated=saturated,
        shadow=shadow2,
        normals=n1,
        albedo=alb_rgb,
        order=order,
    )
    if est2.model == "none":
        return None
    shadow_stats = {
        "shadow_samples": int(shadow2.sum()),
        "pixels_with_shadow": int(shadow2.any(axis=0).sum()),
    }
    # The colour step reads the shadow frames once and frees them (a list: no reference here).
    shadow_box, shadow2 = [shadow2], None
    # The estimate's freed temporaries back to the system first.
    _release_freed_memory()
    # The residual round (may be negative: round 1 removed too much; never below minus what
    # round 1 removed, never more than the pixel shows) and the per-pixel sky colour, in one
    # pass over the frames and the diffuse component (per pixel in Rust, in place).
    colour_stats = _refine_sky_colour(
        frames,
        diffuse if separated else None,
        shadow_box,
        saturated,
        objects,
        sky_est,
        est2,
        residual=True,
    )
    return est2, {
        **shadow_stats,
        "residual_sky_mean": float(np.nanmean(est2.term[objects] @ _LUMA)),
        "model": est2.model,
        "own_colour": colour_stats,
    }


#: The level ground's pole gauge (`_level_ground_gauge`, `_apply_level_ground_gauge`): "off",
#: "ground" (the level ground only) or "shared" (also every pixel whose sky is the shared
#: model's, in proportion to it, when the ground's sky is that model's). Measured over seeds
#: 7-11 (bench/pbr/RESULTS.md): synth solstice means lat 0 / 40 / 65 / coated 4.59 / 3.72 /
#: 2.84 / 5.15 -> "ground" 4.30 / 3.23 / 2.56 / 3.88 -> "shared" 4.27 / 3.19 / 2.46 / 3.76 deg.
GROUND_GAUGE = "shared"
#: At least this many level-ground pixels with a normal, and the pole at least this far (sine)
#: from the up direction (near it, a level surface has no pole tilt to read).
GROUND_GAUGE_MIN_PIXELS = 200
GROUND_GAUGE_WINDOW = 0
GROUND_GAUGE_MIN_POLE_SINE = 0.2


def _level_ground_gauge(normals, albedo, level, up, pole):
    """The sky gauge read off the level ground: the tilt along the pole a sky error makes.

    Over one day ``p . s_f = sin(delta)`` for every frame, so a sky term left in (or removed
    too much from) a pixel's lit frames in proportion to the irradiance, ``c E_f``, fits as
    ``E_f (m + c p / sin(delta)) . s_f``: the albedo-normal ``m`` gains a component along the
    pole p and nothing else (DESIGN.md, the sun-path note). On the level ground (found from its
    own sequence, `_level_ground`) the true ``m`` is ``a u``, so ``m = a u + beta p + e w``
    (w = u x p: the part no sky error makes) gives each pixel's ``beta / a``, the sky left per
    unit albedo and irradiance (over sin(delta)); the median over the ground is one number for
    the scene (a sky term scales with the albedo). Returns ``(k, stats)``: subtracting
    ``k a p`` from a level pixel's ``m`` is the refit with ``k a E_f sin(delta)`` more sky
    removed from its lit frames (exactly, in the frames the fit keeps); None when not readable.
    """
    up = np.asarray(up, np.float64)
    pole = np.asarray(pole, np.float64)
    if np.linalg.norm(np.cross(up, pole)) < GROUND_GAUGE_MIN_POLE_SINE:
        return None, {"reason": "pole within the up direction"}
    n = np.asarray(normals)
    a = np.asarray(albedo, np.float64)
    sel = level & np.all(np.isfinite(n), -1) & np.isfinite(a) & (a > 0)
    if sel.sum() < GROUND_GAUGE_MIN_PIXELS:
        return None, {"reason": f"{int(sel.sum())} level pixels with a normal"}
    m = n[sel].astype(np.float64) * a[sel][:, None]
    # least squares m = a_g u + beta p for every pixel at once: (N, 3) @ pinv(basis).T
    coef = m @ np.linalg.pinv(np.stack([up, pole], axis=1)).T  # (N, 2): a_g, beta
    a_g = coef[:, 0]
    ok = a_g > 0
    ratio = coef[ok, 1] / a_g[ok]
    k = float(np.median(ratio))
    w = np.cross(up, pole)
    w /= np.linalg.norm(w)
    tilt_pole = np.degrees(
        np.arctan(k * np.linalg.norm(np.cross(up, pole)) / (1 + k * (up @ pole)))
    )
    side = np.degrees(np.arctan(np.median((m @ w)[ok] / a_g[ok])))
    stats = {
        "pixels": int(sel.sum()),
        "k": k,
        "pole_tilt_deg": round(float(tilt_pole), 3),
        "side_tilt_deg": round(float(side), 3),
    }
    return k, stats


#: The level ground's gauge is applied only when the sky it adds (or takes back) on the level
#: ground is at most this share of the sky already removed there (a tilt that would need more
#: is the surface's own: a plane tilted toward the pole passes the level test). Measured on the
#: synthetic solstice scenes (seeds 7-11): -0.05 to +0.60 of it (the shared model left 0.6 of
#: the lit ground's true ambient, and the jointly fitted E_f absorbs part of that error, which
#: the gauge takes back with it); a 25 deg tilt at 40 N needs 1.6.
GROUND_GAUGE_MAX_SKY_SHARE = 1.0


def _subtract_lit_rank1(stacks, irradiance, extra, normals, sun_cam) -> None:
    """``stack[f] -= E_f extra`` where the pixel's normal faces the sun in frame f, for each of
    ``stacks`` (in place; arrays or `SpilledStack`s, None skipped; ``extra`` (H, W, 3), zero where
    nothing changes). Row blocks that hold no change are not touched (read or written). The
    stacks of one kind share the lit test of each block and frame (the frames and the diffuse
    component: half the matmuls of a test per stack), the same arithmetic per stack."""
    stacks = [st for st in stacks if st is not None]
    rows_changed = np.flatnonzero(np.any(extra != 0, axis=(1, 2)))
    if rows_changed.size == 0 or not stacks:
        return
    sun = sun_cam.astype(np.float32)
    n = np.asarray(normals, np.float32)  # NaN where unknown: never "lit", its extra is 0
    lo, hi = int(rows_changed[0]), int(rows_changed[-1]) + 1
    e32 = [np.float32(e) for e in irradiance]

    def apply(blocks, r0, r1):  # blocks: (F, r1 - r0, W, 3) of each stack
        for f in range(blocks[0].shape[0]):
            lit = (n[r0:r1] @ sun[f]) > 0
            for block in blocks:
                block[f] -= (e32[f] * lit)[..., None] * extra[r0:r1]

    spilled = [st for st in stacks if isinstance(st, SpilledStack)]
    if spilled:
        shapes = {st.shape for st in spilled}
        groups = [spilled] if len(shapes) == 1 else [[st] for st in spilled]
        for group in groups:
            for r0, r1 in group[0].row_blocks(RESIDUAL_BLOCK_BYTES):
                r0, r1 = max(r0, lo), min(r1, hi)
                if r0 >= r1:
                    continue
                blocks = [st.read_rows(r0, r1) for st in group]
                apply(blocks, r0, r1)
                for st, block in zip(group, blocks):
                    st.write_rows(r0, block)
    in_memory = [st for st in stacks if not isinstance(st, SpilledStack)]
    if in_memory:
        apply([st[:, lo:hi] for st in in_memory], lo, hi)


def _apply_level_ground_gauge(fit, level, shared, sky_term, sun_cam, up, stacks):
    """Take out the sky the level ground's tilt along the pole says is left (the gauge of
    `_level_ground_gauge`), from the level ground and, when its sky is the shared model's, from
    every pixel whose sky is that model's, in proportion to its sky per unit albedo against the
    ground's (the shared model's error at the ground scales its prediction everywhere).

    The normals change as the refit with that sky removed would give them (the albedo stays
    the fit's reading); the sky term (day mean) gains that sky and the frames (and the diffuse
    stack) lose it in the frames where the pixel faces the sun. Returns ``(fit, sky_term or
    None, stats)``.
    """
    from solargonio.sun import sun_path_geometry

    if up is None:
        return fit, None, {"applied": False, "reason": "no camera orientation"}
    pole = np.asarray(sun_path_geometry(sun_cam).pole, np.float64)
    up = np.asarray(up, np.float64)
    n = np.asarray(fit.normals)
    a = np.asarray(_albedo_of(fit))
    k, stats = _level_ground_gauge(n, a, level, up, pole)
    if k is None:
        return fit, None, {"applied": False, **stats}
    E = np.asarray(fit.irradiance, np.float64)
    sin_d = float(np.mean(sun_cam @ pole))
    sky_l = np.nan_to_num(np.asarray(sky_term, np.float32) @ _LUMA)  # (H, W) luminance
    good = np.all(np.isfinite(n), -1) & np.isfinite(a) & (a > 0)
    lv = level & good & (sky_l > 0)
    if not lv.any():
        return (
            fit,
            None,
            {"applied": False, "reason": "no sky removed on the level ground", **stats},
        )
    # the sky this adds on the level ground (luminance, day mean over lit frames ~ mean E)
    share = float(np.median(k * sin_d * a[lv] * np.mean(E) / sky_l[lv]))
    stats["sky_share"] = round(share, 4)
    if abs(share) > GROUND_GAUGE_MAX_SKY_SHARE:
        return (
            fit,
            None,
            {
                "applied": False,
                "reason": f"the tilt would need {share:+.2f} of the ground's sky: the surface's own",
                **stats,
            },
        )
    # Everything below on the candidate pixels only (1-D), not on (H, W, 3) maps.
    cand = good & (level if shared is None else level | shared)
    idx = np.flatnonzero(cand)
    is_level = level.reshape(-1)[idx]
    # float32 throughout (the normals' own precision): at 1 MP these are the stage's temporaries
    a_c = a.reshape(-1)[idx].astype(np.float32)
    m0 = n.reshape(-1, 3)[idx].astype(np.float32) * a_c[:, None]
    pole32 = pole.astype(np.float32)
    sky_c_l = sky_l.reshape(-1)[idx]
    ref_px = is_level & (sky_c_l > 0)
    mp = m0 @ pole32
    mm = np.einsum("ij,ij->i", m0, m0)
    a_true = a_c
    for _ in range(3 if shared is not None else 1):
        # the sky per unit albedo is read against the corrected albedo (the fit's own carries
        # the tilt: 1.10x on a level pixel 6 deg off at 40 N), so the weights are iterated
        per_alb = np.maximum(sky_c_l, 0.0) / a_true
        ref = max(float(np.median(per_alb[ref_px])), 1e-12)
        weight = np.where(is_level, 1.0, per_alb / ref)
        # The fit's m is a (n + lam p), lam = k weight: its albedo a solves |m - lam a p| = a.
        lam = (np.float32(k) * weight).astype(np.float32)
        lam[np.abs(lam) >= 0.9] = 0.0
        a_true = (-lam * mp + np.sqrt((lam * mp) ** 2 + (1 - lam**2) * mm)) / (1 - lam**2)
    m0 -= (lam * a_true)[:, None] * pole32[None]
    m0 /= np.maximum(a_true, 1e-12)[:, None]
    normals = np.array(n, np.float32, copy=True)
    normals.reshape(-1, 3)[idx] = m0
    m0 = mp = mm = None
    # The normals only: the albedo stays the fit's reading, the scale every later test reads
    # (with the gauge's albedo, 1-10 % lower on the tilted ground, the never-lit test took 21
    # ground pixels of a 64 px scene instead of 8).
    fit = dataclasses.replace(fit, normals=normals)
    # the sky removed in addition, per unit irradiance, in the sky term's colour
    sky_c = np.nan_to_num(np.asarray(sky_term, np.float32).reshape(-1, 3)[idx])
    lum_c = sky_l.reshape(-1)[idx]
    tint = np.where((lum_c > 0)[:, None], sky_c / np.maximum(lum_c, 1e-12)[:, None], 1.0)
    extra_c = (np.float32(sin_d) * lam * a_true)[:, None] * tint.astype(np.float32)  # (N, 3)
    # day mean of E_f over the frames the pixel faces the sun (in chunks: no (N, F) floats)
    lit_e = np.empty(idx.size, np.float32)
    n_c = normals.reshape(-1, 3)
    sun32 = sun_cam.astype(np.float32)
    for c0 in range(0, idx.size, 65536):
        c1 = min(idx.size, c0 + 65536)
        lit_e[c0:c1] = ((n_c[idx[c0:c1]] @ sun32.T) > 0) @ E.astype(np.float32) / E.size
    sky_new = np.array(sky_term, np.float32, copy=True)
    sky_new.reshape(-1, 3)[idx] += lit_e[:, None] * extra_c
    if any(st is not None for st in stacks):
        extra = np.zeros(sky_l.shape + (3,), np.float32)
        extra.reshape(-1, 3)[idx] = extra_c
        _subtract_lit_rank1(stacks, E, extra, normals, sun_cam)
    stats.update(
        applied=True,
        level_pixels=int(is_level.sum()),
        shared_model_pixels=int((~is_level).sum()),
    )
    return fit, sky_new, stats


#: Broad highlights (`_broad_highlight_refit`): a pixel whose separated specular is above this
#: share of the sample ...
BROAD_SPECULAR_LEVEL = 0.1
#: ... in more than this share of its bright frames (above 0.2 of its peak) carries a highlight
#: in most of its sequence: the fit's bright-outlier rejection cannot take it, and the
#: separation's K_D (its most diffuse sample) is not diffuse there.
BROAD_SPECULAR_SHARE = 0.3
#: Lobe widths sigma_alpha tried [rad] (EQ27), the best by the robust residual, and the
#: Levenberg-Marquardt iterations per width. Measured on the bench scenes (96 px, seed 7):
#: (0.1, 0.2, 0.3, 0.45) x 8 iterations 4.39 / 2.81 / 2.95 / 4.13 deg (lat 0 / 40 / 65 /
#: coated) at 3.7x the cost of these, which give 4.40 / 2.86 / 2.82 / 4.20 (256 px synth:
#: 0.47 s for 4417 pixels against the main fit's 7.8 s).
BROAD_LOBE_SIGMAS = (0.12, 0.3)
BROAD_LOBE_ITERATIONS = 6
#: Pixels per chunk of the refit.
BROAD_LOBE_CHUNK = 8192


def _broad_highlight_counts(dlum, dvalid, diffuse) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, its valid frames brighter than 0.2 of its peak luminance and those of them
    whose separated specular (``dlum - lum(diffuse)``) is above `BROAD_SPECULAR_LEVEL` of
    the luminance: ``(n_bright, n_spec)`` (H, W) int32, the broad-highlight detection.

    One pass per pixel in Rust (`solargonio._core.broad_highlight_counts_core`; a spilled
    diffuse block by block); `_broad_highlight_counts_numpy` is the frame loop it replaced,
    the reference of its test (equal counts: the kernel's luminance is numpy's float32
    ``matmul``, a fused multiply-add per term).
    """
    from solargonio import _core

    lum = np.ascontiguousarray(dlum, dtype=np.float32)
    ok = np.ascontiguousarray(dvalid, dtype=bool)
    kw = dict(bright_share=0.2, specular_level=float(BROAD_SPECULAR_LEVEL))
    if not isinstance(diffuse, SpilledStack):
        d = np.ascontiguousarray(diffuse, dtype=np.float32)
        return _core.broad_highlight_counts_core(lum, ok, d, **kw)
    H, W = lum.shape[1:]
    n_bright = np.empty((H, W), np.int32)
    n_spec = np.empty((H, W), np.int32)
    for r0, r1 in diffuse.row_blocks():
        b, sp = _core.broad_highlight_counts_core(
            lum, ok, diffuse.read_rows(r0, r1), rows=(r0, r1), **kw
        )
        n_bright[r0:r1], n_spec[r0:r1] = b, sp
    return n_bright, n_spec


def _broad_highlight_counts_numpy(dlum, dvalid, diffuse) -> tuple[np.ndarray, np.ndarray]:
    """`_broad_highlight_counts` frame by frame in NumPy (the reference of its test)."""
    F, H, W = dlum.shape
    peak = dlum.max(axis=0)
    n_bright = np.zeros((H, W), np.int32)
    n_spec = np.zeros((H, W), np.int32)
    for f in range(F):
        bright = dvalid[f] & (dlum[f] > 0.2 * peak)
        spec = dlum[f] - np.nan_to_num(np.asarray(diffuse[f]) @ _LUMA)
        n_bright += bright
        n_spec += bright & (spec > BROAD_SPECULAR_LEVEL * np.abs(dlum[f]))
    return n_bright, n_spec


def _broad_highlight_refit(fit, dlum, dvalid, sun_cam, view, sel, noise):
    """Normals of pixels with a broad highlight, refitted with the thesis's reflection model.

    Per pixel (``sel``), the simplified Torrance-Sparrow model (EQ27) on the luminance the fit
    saw: ``I_f = a E_f max(0, n.s_f) + b E_f exp(-alpha_f^2 / (2 sigma^2)) / cos(theta_r)``,
    alpha_f the angle between n and the half vector of s_f and the view, by robust
    Levenberg-Marquardt (Huber at 3 noise sigma, analytic Jacobian; the fit's cast-shadow
    frames, far below its diffuse prediction, stay out) from the fit's normal and albedo, over
    the widths `BROAD_LOBE_SIGMAS` (the smallest robust residual wins). Returns the (N, 3)
    normals of the pixels of ``sel`` (the fit's where the refit fails) or None. In chunks of
    `BROAD_LOBE_CHUNK` pixels: the temporaries are (F, chunk) float64 (at 1 MP the whole set
    at once raised the run's peak from 3.0x to 3.5x the stack).
    """
    idx = np.flatnonzero(sel.ravel())
    if idx.size == 0:
        return None
    out = np.empty((idx.size, 3), np.float32)
    for c0 in range(0, idx.size, BROAD_LOBE_CHUNK):
        ii = idx[c0 : c0 + BROAD_LOBE_CHUNK]
        out[c0 : c0 + ii.size] = _broad_lobe_fit(fit, dlum, dvalid, sun_cam, view, ii, noise)
    return out


def _broad_lobe_fit(fit, dlum, dvalid, sun_cam, view, idx, noise) -> np.ndarray:
    """`_broad_highlight_refit` on the flat pixel indices ``idx``: (N, 3) float32.

    The Rust kernel `solargonio._core.broad_lobe_normals_core` (per pixel, in parallel);
    `_broad_lobe_fit_numpy` is the same math, kept as the reference its test compares
    against. Measured at 1 MP (56 170 pixels, 24 frames, 2 cores at load 1.4, the same run):
    the broad_highlights part (with the detection) 4.86 s in NumPy -> 1.09 s, the normals
    within 5.3e-8 rad of NumPy's.
    """
    from solargonio import _core

    F = dlum.shape[0]
    y = np.ascontiguousarray(dlum.reshape(F, -1)[:, idx].T, dtype=np.float32)
    w = np.ascontiguousarray(np.asarray(dvalid).reshape(F, -1)[:, idx].T, dtype=bool)
    # gathered before the float64 conversion (not the whole image per chunk)
    n0 = np.asarray(fit.normals).reshape(-1, 3)[idx].astype(np.float64)
    a0 = np.asarray(_albedo_of(fit)).ravel()[idx].astype(np.float64)
    v = None
    if view is not None:  # the camera's rays point into the scene: the view is their opposite
        v = -np.asarray(view).reshape(-1, 3)[idx].astype(np.float64)
        v = np.ascontiguousarray(v / np.linalg.norm(v, axis=1, keepdims=True))
    return _core.broad_lobe_normals_core(
        y,
        w,
        n0,
        a0,
        np.ascontiguousarray(fit.irradiance, np.float64),
        np.ascontiguousarray(sun_cam, np.float64),
        v,
        float(noise),
        [float(s) for s in BROAD_LOBE_SIGMAS],
        int(BROAD_LOBE_ITERATIONS),
    )


def _broad_lobe_fit_numpy(fit, dlum, dvalid, sun_cam, view, idx, noise) -> np.ndarray:
    """`_broad_lobe_fit` in NumPy (the reference of the Rust kernel's test): (N, 3) float32."""
    F = dlum.shape[0]
    y = dlum.reshape(F, -1)[:, idx].astype(np.float64)
    w0 = np.asarray(dvalid).reshape(F, -1)[:, idx].astype(np.float64)
    n0 = np.asarray(fit.normals, np.float64).reshape(-1, 3)[idx]
    a0 = np.asarray(_albedo_of(fit), np.float64).ravel()[idx]
    E = np.asarray(fit.irradiance, np.float64)[:, None]
    S = np.asarray(sun_cam, np.float64)
    S = S / np.linalg.norm(S, axis=1, keepdims=True)
    if view is None:
        v = np.broadcast_to(np.array([0.0, 0.0, -1.0]), (idx.size, 3))
    else:  # the camera's rays point into the scene: the view vector is their opposite
        v = -np.asarray(view, np.float64).reshape(-1, 3)[idx]
        v = v / np.linalg.norm(v, axis=1, keepdims=True)
    h = S[:, None, :] + v[None]  # (F, N, 3) half vectors
    h /= np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-12)
    pred0 = a0[None] * E * np.clip(S @ n0.T, 0.0, None)
    w0 = w0 * ~((pred0 > 0) & (y < 0.5 * pred0))  # the fit's cast shadows stay out
    huber = 3.0 * float(noise)

    def frame(theta, phi):
        st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
        n = np.stack([st * cp, st * sp, ct], -1)
        n_t = np.stack([ct * cp, ct * sp, -st], -1)
        n_p = np.stack([-st * sp, st * cp, np.zeros_like(st)], -1)
        return n, n_t, n_p

    def model(p, sigma, jac=False):
        n, n_t, n_p = frame(p[0], p[1])
        ns = S @ n.T  # (F, N)
        lit = ns > 0
        vn = np.sum(v * n, -1)
        cos_r = np.maximum(vn, 0.05)
        c = np.clip(np.einsum("fnk,nk->fn", h, n), -1.0, 1.0)
        alpha = np.arccos(c)
        lobe = np.exp(-(alpha**2) / (2.0 * sigma * sigma)) / cos_r[None]
        pred = p[2][None] * E * np.where(lit, ns, 0.0) + p[3][None] * E * lobe
        if not jac:
            return pred
        sin_a = np.sqrt(np.maximum(1.0 - c * c, 0.0))
        a_over_sin = np.where(sin_a > 1e-6, alpha / np.maximum(sin_a, 1e-300), 1.0)
        J = np.empty((4,) + pred.shape)
        for k, dn in enumerate((n_t, n_p)):
            d_ns = S @ dn.T
            d_alpha2 = -2.0 * a_over_sin * np.einsum("fnk,nk->fn", h, dn)
            d_cos_r = np.where(vn > 0.05, np.sum(v * dn, -1), 0.0)
            d_lobe = lobe * (-d_alpha2 / (2.0 * sigma * sigma) - (d_cos_r / cos_r)[None])
            J[k] = p[2][None] * E * np.where(lit, d_ns, 0.0) + p[3][None] * E * d_lobe
        J[2] = E * np.where(lit, ns, 0.0)
        J[3] = E * lobe
        return pred, J

    def cost(r):
        a = np.abs(r)
        return np.sum(w0 * np.where(a <= huber, 0.5 * r * r, huber * (a - 0.5 * huber)), 0)

    start = np.stack(
        [
            np.arccos(np.clip(n0[:, 2], -1.0, 1.0)),
            np.arctan2(n0[:, 1], n0[:, 0]),
            a0,
            np.zeros(idx.size),
        ]
    )
    best_cost = np.full(idx.size, np.inf)
    best = start.copy()
    eye = np.eye(4)
    for sigma in BROAD_LOBE_SIGMAS:
        p = start.copy()
        lam = np.full(idx.size, 1e-3)
        pred, J = model(p, sigma, jac=True)
        r = y - pred
        c = cost(r)
        for _ in range(BROAD_LOBE_ITERATIONS):
            a = np.abs(r)
            wr = w0 * np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-300))
            Jw = J * wr[None]
            A = np.empty((idx.size, 4, 4))
            for i in range(4):
                for j in range(i, 4):
                    A[:, i, j] = A[:, j, i] = np.sum(Jw[i] * J[j], axis=0)
            g = np.sum(Jw * r[None], axis=1).T  # (N, 4)
            diag = np.einsum("nii->ni", A)
            A = A + (lam[:, None] * diag + 1e-12)[:, :, None] * eye
            dp = np.linalg.solve(A, g[..., None])[..., 0].T  # (4, N)
            q = p + dp
            q[2:] = np.maximum(q[2:], 0.0)
            pred_q, J_q = model(q, sigma, jac=True)
            r_q = y - pred_q
            c_q = cost(r_q)
            better = c_q < c
            p = np.where(better[None], q, p)
            r = np.where(better[None], r_q, r)
            J = np.where(better[None, None], J_q, J)
            c = np.where(better, c_q, c)
            lam = np.where(better, lam * 0.3, lam * 10.0)
        take = c < best_cost
        best = np.where(take[None], p, best)
        best_cost = np.where(take, c, best_cost)
    n = frame(best[0], best[1])[0]
    ok = np.all(np.isfinite(n), -1) & np.isfinite(best[2]) & (best[2] > 0)
    return np.where(ok[:, None], n, n0).astype(np.float32)


#: Per-pixel sky colour (`_refine_sky_colour`): pixels need this many own shadow frames ...
SKY_COLOUR_MIN_FRAMES = 3
#: ... the correction must lower the held-out residual of those frames below this fraction ...
SKY_COLOUR_GATE = 0.98
#: ... and each channel's sky term changes by a factor within these bounds. (Shrinking the
#: factor toward 0 with a Gaussian prior of width 0.25 gave less: fixture 10.54 -> 10.64,
#: lat40 10.47 -> 10.54, lat0 11.53 -> 11.66 deg; measured, RESULTS.md.)
SKY_COLOUR_BOUNDS = (-0.5, 1.0)
#: Pixels per block of the step's float64 arithmetic on its sums (bounds its temporaries).
SKY_COLOUR_BLOCK = 65536


def _refine_sky_colour(
    frames, diffuse, shadow, saturated, mask, sky_est, est2, residual: bool = False
) -> dict:
    """Per-pixel, per-channel scale of the sky term from the pixel's own shadow frames.

    The sky models' per-pixel terms are albedo-coloured (body reflection of the sky, scaled
    by one number per pixel for its visibility); a glossy coating adds its image of the sky
    and the sunlit ground, which is not (measured on Mitsuba's roughplastic: neutral in shadow
    frames, ~10 % of the light; bench/pbr/RESULTS.md). What is left in a pixel's own shadow
    frames after the two sky rounds is fitted, per channel, as a multiple c of the total sky
    term S_f: ``I_f - S_f = c S_f`` (least squares over those frames), and ``c S_f`` is removed
    from every frame (and from the diffuse component), never taking a sample below minus 3
    noise sigma. Only where the pixel has at least
    `SKY_COLOUR_MIN_FRAMES` shadow frames; c within `SKY_COLOUR_BOUNDS`; and only when, with c
    fitted on alternate shadow frames and scored on the others, the residual's sum of squares
    over all such pixels falls below `SKY_COLOUR_GATE` times that of no correction (the data
    decide). Frames, diffuse (in memory or spilled) and ``est2.term`` (the residual sky term
    the refit and report.json see) are updated in place.

    With ``residual`` the second round itself (``est2`` as a residual of ``sky_est``,
    `solargonio.sky.SkyEstimate.subtract_residual`) is still to be removed: it is, in the same
    pass. Per pixel in Rust (`solargonio._core.sky_own_colour_sums`, then
    `solargonio._core.sky_apply_rounds`): two passes over the stack instead of the residual
    subtraction's and this step's frame loops over gathered rows (`_refine_sky_colour_numpy`,
    the reference of tests/test_sky_colour.py). The sky terms are evaluated in float64 and the
    sums accumulated in float64 (NumPy: a float32 basis and float32 sums), so the results
    differ from the reference in the last bits; measured at 1 MP below.

    Returns
    -------
    dict
        ``pixels`` (with enough shadow frames), ``heldout_ratio`` (residual RMS with / without),
        ``applied`` (bool) and ``median_scale`` (per channel, over those pixels).
    """
    from solargonio import _core

    F, H, W, _ = frames.shape
    if isinstance(shadow, list):  # the caller's only reference: freed once read
        shadow = shadow.pop()
    first, second = sky_est.kernel_field(), est2.kernel_field()
    residual_sigma = float(est2.noise_sigma) if residual and est2.model != "none" else None
    scale, pixels, e0, e1 = _core.sky_own_colour_sums(
        frames,
        np.ascontiguousarray(shadow, dtype=bool),
        np.ascontiguousarray(mask, dtype=bool),
        first,
        second,
        saturated=None if saturated is None else np.ascontiguousarray(saturated, dtype=bool),
        residual_sigma=residual_sigma,
        min_frames=int(SKY_COLOUR_MIN_FRAMES),
        bounds=tuple(float(b) for b in SKY_COLOUR_BOUNDS),
    )
    shadow = None
    stats = {"pixels": int(pixels), "heldout_ratio": None, "applied": False}
    ratio = math.sqrt(max(e1, 0.0) / e0) if e0 > 0 else None
    stats["heldout_ratio"] = None if ratio is None else round(ratio, 4)
    applied = ratio is not None and ratio < SKY_COLOUR_GATE
    cand = np.isfinite(scale[..., 0])
    colour: dict = {}
    if applied:
        stats["median_scale"] = np.round(np.median(scale[cand], axis=0), 4).tolist()
        colour = {
            "scale": np.where(cand[..., None], scale, 0.0).astype(np.float32),
            "apply": cand,
            "floor": -3.0 * float(getattr(est2, "noise_sigma", 0.0) or 0.0),
        }
    scale = None
    if residual_sigma is None and not applied:
        return stats
    kw = dict(residual_sigma=residual_sigma, **colour)
    if isinstance(diffuse, SpilledStack):
        total = np.empty((H, W, 3), np.float64)
        for r0, r1 in diffuse.row_blocks(RESIDUAL_BLOCK_BYTES):
            d = diffuse.read_rows(r0, r1)
            total[r0:r1] = _core.sky_apply_rounds(
                frames, first, second, rows=(r0, r1), extra=d, **kw
            )
            diffuse.write_rows(r0, d)
    else:
        extra = diffuse if diffuse is not None and diffuse is not frames else None
        total = _core.sky_apply_rounds(frames, first, second, extra=extra, **kw)
    if applied:
        colour = None
        term = np.where(mask[..., None], np.nan_to_num(est2.term), np.nan).astype(np.float32)
        term[cand] = (term[cand].astype(np.float64) + total[cand] / F).astype(np.float32)
        est2.term = term
        stats["applied"] = True
    return stats


def _refine_sky_colour_numpy(frames, diffuse, shadow, saturated, mask, sky_est, est2) -> dict:
    """`_refine_sky_colour` (without the residual round) in NumPy: the reference of its test."""
    F, H, W, _ = frames.shape
    if isinstance(shadow, list):  # the caller's only reference: freed once read
        shadow = shadow.pop()

    def observed(f):  # the pixels' own shadow samples of frame f, (H * W,) bool
        o = np.asarray(shadow[f], bool) & mask
        if saturated is not None:
            o &= ~np.asarray(saturated[f], bool)
        return o.reshape(-1)

    # Only pixels with enough own shadow frames take part (the others keep scale 0), so every
    # pass below runs on them alone: at 1 MP the full-image version spent 26 s in frame terms
    # and ~350 MB in (H, W)-sized temporaries. Frame by frame: no (F, H, W) temporaries (this
    # step's passes were the normal stage's memory peak).
    count = np.zeros(H * W, np.int32)
    for f in range(F):
        count += observed(f)
    cand = mask & (count.reshape(H, W) >= SKY_COLOUR_MIN_FRAMES)
    del count
    stats = {"pixels": int(cand.sum()), "heldout_ratio": None, "applied": False}
    if not cand.any():
        return stats
    idx = np.flatnonzero(cand)
    obs_c = np.stack([observed(f)[idx] for f in range(F)])  # (F, P)
    shadow = None
    term_a, term_b = sky_est.frame_term_at(idx), est2.frame_term_at(idx)

    def total_term(f, rows=None):
        return (term_a(f, rows) + term_b(f, rows)).astype(np.float32)

    def frame_flat(f):  # frame f as (H * W, 3) rows, a view where the stack allows
        return np.asarray(frames[f], np.float32).reshape(-1, 3)

    # sums per fold (alternate shadow frames of each pixel): r.S, S.S, r.r; frame by frame, the
    # sky term evaluated at the frame's shadow samples alone (a quarter of the candidates at
    # 1 MP: the whole term twice per frame was half of this step's time)
    P = idx.size
    sums = np.zeros((2, 3, P, 3), np.float32)
    fold = np.zeros(P, bool)
    for f in range(F):
        o = obs_c[f]
        pos = np.flatnonzero(o)
        if pos.size == 0:
            continue
        t = total_term(f, pos)
        r = sky.take_rows(frame_flat(f), idx[pos])
        in_fold1 = fold[pos]
        for k, part in ((0, ~in_fold1), (1, in_fold1)):
            at = pos[part]  # distinct pixels: each row is added to once
            tk, rk = t[part], r[part]
            for i, prod in enumerate((rk * tk, tk * tk, rk * rk)):
                acc = sums[k, i]
                sky.put_rows(acc, at, sky.take_rows(acc, at) + prod)
        fold ^= o
    del obs_c
    # The held-out test and the per-pixel scale, a block of pixels at a time: whole-array
    # float64 copies of the sums were the run's memory peak (~200 MB above the step's start at
    # 1 MP). Per pixel the arithmetic is as before; only e0 and e1 are summed block by block.
    lo, hi = SKY_COLOUR_BOUNDS
    e0 = e1 = 0.0
    c_p = np.empty((P, 3), np.float64)  # the scale fitted on all the pixel's shadow frames
    for b0 in range(0, P, SKY_COLOUR_BLOCK):
        blk = slice(b0, b0 + SKY_COLOUR_BLOCK)
        rt, tt, rr = (sums[:, i, blk].astype(np.float64) for i in range(3))  # (2, block, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            c_fold = np.clip(np.where(tt > 0, rt / tt, 0.0), lo, hi)
            tot = tt.sum(axis=0)
            c_p[blk] = np.clip(np.where(tot > 0, rt.sum(axis=0) / tot, 0.0), lo, hi)
        e0 += float(rr.sum())
        e1 += float(sum((rr[1 - k] - 2 * c_fold[k] * rt[1 - k] + c_fold[k] ** 2 * tt[1 - k]).sum()
                        for k in (0, 1)))  # fmt: skip
    del sums, rt, tt, rr, c_fold, tot
    ratio = math.sqrt(max(e1, 0.0) / e0) if e0 > 0 else None
    stats["heldout_ratio"] = None if ratio is None else round(ratio, 4)
    if ratio is None or ratio >= SKY_COLOUR_GATE:
        return stats
    scale = c_p.astype(np.float32)
    median_scale = np.round(np.median(c_p, axis=0), 4).tolist()
    del c_p
    mean_corr = np.zeros((P, 3), np.float64)
    floor = -3.0 * float(getattr(est2, "noise_sigma", 0.0) or 0.0)
    rows, cols = np.divmod(idx, W)
    for f in range(F):
        corr = scale * total_term(f)
        # as the sky's own bound (`SkyEstimate.bounded_frame_term`): no pixel is left with
        # less than minus 3 noise sigma (where it was above), no more light than it showed
        fr = frame_flat(f)
        fr_rows = sky.take_rows(fr, idx)
        corr = np.minimum(corr, np.maximum(fr_rows - floor, 0.0))
        if np.may_share_memory(fr, frames):  # a view: the flat rows are the frame's
            sky.put_rows(fr, idx, fr_rows - corr)
        else:
            frames[f][rows, cols] -= corr
        fr_rows = None
        if isinstance(diffuse, SpilledStack):
            d = diffuse.read_frame(f).reshape(-1, 3)
            sky.put_rows(d, idx, sky.take_rows(d, idx) - corr)
            diffuse.write_frame(f, d.reshape(H, W, 3))
        elif diffuse is not None and diffuse is not frames:
            dflat = diffuse[f].reshape(-1, 3)
            if np.may_share_memory(dflat, diffuse):
                sky.put_rows(dflat, idx, sky.take_rows(dflat, idx) - corr)
            else:
                diffuse[f][rows, cols] -= corr
        mean_corr += corr
    # the sky terms' gathers (~100 MB at 1 MP) go before the full-size term is made
    term_a = term_b = corr = scale = None
    term = np.where(mask[..., None], np.nan_to_num(est2.term), np.nan).astype(np.float32)
    term[rows, cols] = (term[rows, cols].astype(np.float64) + mean_corr / F).astype(np.float32)
    est2.term = term
    stats.update(applied=True, median_scale=median_scale)
    return stats


def _equinox_sky_in_frames(frames, diffuse, lum_with_sky, in_plane_fit, tint, sel) -> None:
    """Replace, in place, the sky the sky stage took out of ``frames`` (and ``diffuse``) by the
    equinox stage's ``c g_f`` on the pixels ``sel`` (H, W): per frame the removed luminance is
    ``lum_with_sky - lum(frames)``; the difference to ``c g_f`` goes back in ``tint``'s colour
    (the sky term's, unit luminance), so the sky-free luminance is the equinox stage's
    ``sun_luminance`` and the specular component (frames - diffuse) does not change. Not
    bounded at zero: the normals saw these values. ``diffuse`` may be the frames themselves, a
    separate array or a `SpilledStack`."""
    if not sel.any():
        return
    # Frame by frame, float32 (H, W) temporaries only: the stage sits near the memory peak.
    c = np.where(sel, np.nan_to_num(np.asarray(in_plane_fit.sky, np.float32)), 0.0)
    g = np.asarray(in_plane_fit.sky_profile, np.float64)
    t = np.where(sel[..., None], np.asarray(tint, np.float32), 0.0).astype(np.float32)
    for f in range(frames.shape[0]):
        removed = lum_with_sky[f] - frames[f] @ _LUMA
        delta = t * np.where(sel, removed - c * np.float32(g[f]), 0.0).astype(np.float32)[..., None]
        frames[f] += delta
        if isinstance(diffuse, SpilledStack):
            diffuse.write_frame(f, diffuse.read_frame(f) + delta)
        elif diffuse is not None and diffuse is not frames:
            diffuse[f] += delta


#: Never-sunlit test, second reading (see `_no_direct_sun_evidence`): the ground's irradiance
#: curve explains the sequence within this factor of the sun fit's own residual RMS ...
NEVER_LIT_RESIDUAL_RATIO = 3.0
#: ... the albedo is below this fraction of the scene's median (a surface lit by the ground,
#: albedo ~0.2, shows ~0.2-0.35 of its albedo under the sun reading) ...
NEVER_LIT_ALBEDO_RATIO = 0.4
#: ... and the sun reading's normal faces the sky (n.u above this): the curve it mimics is the
#: ground's irradiance, max(0, u.s_f), so the normal it gets is near the zenith.
NEVER_LIT_MIN_UP = 0.3
#: Dark pixels per chunk of the never-sunlit test (bounds its (F, chunk) temporaries).
NEVER_LIT_CHUNK = 65536
#: Grazing-only test (`_grazing_only_evidence`): the largest n.s over the valid frames ...
GRAZING_MAX_COS = 0.35
#: ... and an albedo above this many times the scene's 95th percentile.
GRAZING_ALBEDO_RATIO = 1.5
#: Its local reading (well-conditioned paths): n.s below this at best ...
GRAZING_LOCAL_MAX_COS = 0.5
#: ... and an albedo above this many times the mean of the known pixels in a window of this
#: size around it (its own surface: a multicolour scene's 95th percentile is another
#: material's).
GRAZING_LOCAL_ALBEDO_RATIO = 2.0
GRAZING_LOCAL_WINDOW = 9


def _no_direct_sun_evidence(
    dlum, valid, sun_cam, irradiance, up_cam, albedo, known, noise, normals=None
):
    """Pixels whose sequence shows no evidence of direct sun (never sunlit): (H, W) bool.

    A pixel the sun never reaches (the underside of a sphere, lit by the ground bounce and the
    sky) follows the ground's irradiance ``E_f max(0, u.s_f)``: exactly the curve of an
    upward-facing, darker surface in the sun, so the fit returns it with a confident normal
    100-150 deg off (bench/pbr/RESULTS.md, error source 4). Per pixel the two readings are
    confounded; the evidence that decides is that bounce + a constant explains the sequence
    (least squares on ``[E_f max(0, u.s_f), 1]``) about as well as the sun does, and that the
    albedo the sun reading needs is what a surface lit by the ground shows. Two readings of
    "explains" and "dark", either suffices:

    * residual RMS within 3 noise sigma, or below 0.2x the sequence's own spread about its
      median, and the fitted albedo below 0.5x the median of the scene's known pixels;
    * (with ``normals``) residual RMS within ``NEVER_LIT_RESIDUAL_RATIO`` x the sun fit's own
      residual on the same frames, the albedo below ``NEVER_LIT_ALBEDO_RATIO`` x the median,
      and the sun reading's normal facing the sky (``n.u > NEVER_LIT_MIN_UP``). On the Mitsuba
      renders (object masks) this second reading finds 2-17 more never-sunlit pixels per scene
      (96 % of them with 30-150 deg errors) and no pixel with an error below 15 deg.

    No direct-sun evidence: the normal is unknown (flagged NEVER_LIT, NaN, confidence 0). A
    dark, upward-facing sunlit pixel meets both too and is lost: unknown is the honest answer
    for a reading the data cannot decide.
    """
    H, W = dlum.shape[1:]
    out = np.zeros((H, W), bool)
    alb = np.asarray(albedo, np.float64)
    ok = known & np.isfinite(alb)
    if up_cam is None or ok.sum() < 16:
        return out
    up = np.asarray(up_cam, np.float64)
    e = np.asarray(irradiance, np.float64)
    sun = np.asarray(sun_cam, np.float64)
    ground = e * np.clip(sun @ up, 0.0, None)
    med = float(np.median(alb[ok]))
    low = ok & (alb < 0.5 * med)
    if not low.any():
        return out
    x = np.stack([ground, np.ones_like(ground)], axis=1)  # (F, 2)
    low_idx = np.flatnonzero(low.ravel())
    flat_lum = dlum.reshape(dlum.shape[0], -1)
    flat_valid = np.asarray(valid).reshape(dlum.shape[0], -1)
    flat_n = None if normals is None else np.asarray(normals, np.float64).reshape(-1, 3)
    alb_flat = alb.ravel()
    verdict = np.zeros(low_idx.size, bool)
    # Chunks of the dark pixels: (F, chunk) float64 temporaries, never (F, H, W).
    for start in range(0, low_idx.size, NEVER_LIT_CHUNK):
        idx = low_idx[start : start + NEVER_LIT_CHUNK]
        y = flat_lum[:, idx].astype(np.float64)  # (F, N)
        w = flat_valid[:, idx].astype(np.float64)
        coef, rms_bounce, n_used = _bounce_curve_fit(y, w, x)
        spread = (y - np.median(y, axis=0, keepdims=True)) * w
        rms_flat = np.sqrt((spread**2).sum(axis=0) / n_used)
        explained = (rms_bounce <= 3.0 * noise) | (rms_bounce <= 0.2 * rms_flat)
        if flat_n is not None:
            n = np.nan_to_num(flat_n[idx])  # (N, 3)
            direct = alb_flat[idx][None] * e[:, None] * np.clip(sun @ n.T, 0.0, None)  # (F, N)
            rms_sun = np.sqrt((((y - direct) * w) ** 2).sum(axis=0) / np.maximum(n_used - 1.0, 1.0))
            explained |= (
                (rms_bounce <= NEVER_LIT_RESIDUAL_RATIO * rms_sun)
                & (alb_flat[idx] < NEVER_LIT_ALBEDO_RATIO * med)
                & (n @ up > NEVER_LIT_MIN_UP)
            )
        verdict[start : start + idx.size] = explained & (coef[:, 0] > 0)
    out.ravel()[low_idx] = verdict
    return out


def _bounce_curve_fit(y, w, x):
    """Least squares of (F, N) samples ``y`` (weights ``w``) on the (F, 2) regressors ``x``
    (the ground's irradiance curve and a constant): ``(coef (N, 2), residual RMS (N,), degrees
    of freedom (N,))``."""
    a = np.einsum("fn,fi,fj->nij", w, x, x) + 1e-12 * np.eye(2)
    b = np.einsum("fn,fi,fn->ni", w, x, y)
    coef = np.linalg.solve(a, b[..., None])[..., 0]  # (N, 2)
    n_used = np.maximum(w.sum(axis=0) - 2.0, 1.0)
    rms = np.sqrt((((y - x @ coef.T) * w) ** 2).sum(axis=0) / n_used)
    return coef, rms, n_used


#: Bounce-lit reading continued by a neighbour (`_bounce_lit_by_neighbours`): neighbours within
#: this many pixels (a (2r+1)^2 window) ...
BOUNCE_NEIGHBOUR_RADIUS = 3
#: ... facing the ground (n.u below this; the sun determines their normal) ...
BOUNCE_NEIGHBOUR_MAX_UP = -0.1
#: ... whose albedo is within this factor of the one the pixel would need if it had the
#: neighbour's normal and were lit by the ground's bounce alone.
BOUNCE_NEIGHBOUR_ALBEDO_FACTOR = 2.0
#: A bounce-lit verdict carries to an 8-neighbour that reads as level (n.u above this: lit by
#: the bounce alone a surface shows the ground's curve exactly, so its sun reading is the level
#: plane's; measured: the undersides missed read 0.91-1.0, the sunlit pixels such growth took
#: on the Mitsuba renders 0.3-0.8) ...
BOUNCE_GROW_MIN_UP = 0.9
#: ... whose sequence the ground's curve explains as well, whose albedo is within this factor
#: of the verdict's pixel ...
BOUNCE_GROW_ALBEDO_FACTOR = 1.3
#: ... and which is not the level ground found from its own sequences (`_level_ground`; it holds
#: no underside: 0-1 pixel with a true n.u < 0 on the bench's solstice scenes), for at most this
#: many steps (pixels) from the pixels the neighbour test found. Measured (bench/pbr/RESULTS.md,
#: solstice3): an underside's own neighbours are mostly unknown already (the rest of the
#: underside, NEVER_LIT), so the ground-facing pixel the test needs is often beyond its window
#: (coated synth lat 40: 23 undersides returned 143 deg off); growth without these bounds ran
#: along the textured ground (lat 0: coverage 0.89 -> 0.75).
BOUNCE_GROW_STEPS = 4


def _bounce_lit_by_neighbours(
    dlum, valid, sun_cam, irradiance, up_cam, albedo, known, normals, level=None
):
    """Up-facing sun readings that a ground-facing neighbour explains as bounce-lit: (H, W) bool.

    A surface the sun never reaches but the ground lights (an object's underside) shows
    ``A rho E_f (max(0, u.s_f) + k_f) (1 - n.u) / 2``: the curve of an up-facing surface of
    albedo ~``A rho (1 - n.u) / 2`` in the sun, so its fit comes back near the zenith with a
    few-times-darker albedo and 100-150 deg off. Per pixel both readings explain the sequence
    (the ground's curve + a constant within ``NEVER_LIT_RESIDUAL_RATIO`` x the sun fit's
    residual, as in `_no_direct_sun_evidence`); the surface around it decides, as the first
    fit's `_decide_bounce_readings` does: a known neighbour facing the ground (n.u below
    ``BOUNCE_NEIGHBOUR_MAX_UP``) whose albedo is within ``BOUNCE_NEIGHBOUR_ALBEDO_FACTOR`` of
    ``a / (rho (1 - n_q.u) / 2)`` (rho = ``FIRST_PASS_GROUND_ALBEDO``) continues the
    bounce-lit reading, and the sun reading is not supported: the normal is unknown (NaN, flag
    NEVER_LIT). The global albedo test of `_no_direct_sun_evidence` misses these where the
    scene's median albedo is low (a dark ground): measured (bench/pbr/RESULTS.md) the
    undersides of 0 deg N came back 110-150 deg off at 0.46-0.66x the median albedo. A dark
    ground pixel at the foot of a bright object meets the test too: its sequence is the same
    curve, so unknown is the honest answer there as well.

    With ``level`` (the level ground found from its own sequences, `_level_ground`; (H, W)
    bool) the verdict then carries, for ``BOUNCE_GROW_STEPS`` pixels, to neighbours that read
    as level (``BOUNCE_GROW_MIN_UP``), whose albedo continues it (``BOUNCE_GROW_ALBEDO_FACTOR``),
    whose sequence is the ground's curve as well and which are not in ``level``: the rest of an
    underside whose own neighbours are unknown already. Without ``level`` (the level test did
    not run) nothing tells the ground at the objects' feet from an underside: no growth.
    """
    H, W = dlum.shape[1:]
    out = np.zeros((H, W), bool)
    alb = np.asarray(albedo, np.float64)
    n = np.nan_to_num(np.asarray(normals, np.float64))
    ok = known & np.isfinite(alb) & (alb > 0)
    if up_cam is None or ok.sum() < 16:
        return out
    up = np.asarray(up_cam, np.float64)
    nu = n @ up
    cand = ok & (nu > NEVER_LIT_MIN_UP)
    neighbour = ok & (nu < BOUNCE_NEIGHBOUR_MAX_UP)
    if not cand.any() or not neighbour.any():
        return out
    # Candidates that a ground-facing neighbour's albedo continues (cheap, per offset) ...
    rho = FIRST_PASS_GROUND_ALBEDO
    tol = math.log(BOUNCE_NEIGHBOUR_ALBEDO_FACTOR)
    log_a = np.log(np.where(ok, alb, 1.0)).astype(np.float32)
    # Pixel p lit by the bounce alone with neighbour q's normal needs the albedo
    # a_p / (rho (1 - n_q.u) / 2); it continues q when that is within the factor of a_q, i.e.
    # |log a_p - (log a_q + log(rho (1 - n_q.u) / 2))| < tol. The bracket per neighbour, once:
    ref = np.where(
        neighbour, log_a + np.log(rho * np.maximum(1.0 - nu, 1e-6) / 2.0), np.nan
    ).astype(np.float32)
    r = BOUNCE_NEIGHBOUR_RADIUS
    ref = np.pad(ref, r, constant_values=np.nan)
    continued = np.zeros((H, W), bool)
    with np.errstate(invalid="ignore"):
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                if dy or dx:  # a view of the padded map: q = p + (dy, dx)
                    q = ref[r + dy : r + dy + H, r + dx : r + dx + W]
                    continued |= np.abs(q - log_a) < tol
    cand &= continued
    if not cand.any():
        return out
    # ... and whose sequence the ground's curve explains as well as the sun does.
    out = _ground_curve_explains(cand, dlum, valid, sun_cam, irradiance, up, alb, n)
    if level is None or not out.any() or BOUNCE_GROW_STEPS <= 0:
        return out
    # The verdict carries to the rest of the same underside: up-facing neighbours of a verdict
    # whose reading continues it (albedo within BOUNCE_GROW_ALBEDO_FACTOR) and whose own
    # sequence is the ground's curve too, a few steps at most (the ground at an object's foot
    # is the same curve and its texture a smooth albedo field: growth must not run along it).
    from scipy import ndimage

    rest = ok & (nu > BOUNCE_GROW_MIN_UP) & ~out & ~np.asarray(level, bool)
    ring = rest & ndimage.binary_dilation(out, np.ones((3, 3), bool), BOUNCE_GROW_STEPS)
    curve = _ground_curve_explains(ring, dlum, valid, sun_cam, irradiance, up, alb, n)
    grow_tol = math.log(BOUNCE_GROW_ALBEDO_FACTOR)
    offsets = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    with np.errstate(invalid="ignore"):
        for _ in range(BOUNCE_GROW_STEPS):
            lq_out = np.where(out, log_a, np.nan)
            new = np.zeros((H, W), bool)
            for dy, dx in offsets:
                new |= np.abs(_shifted(lq_out, dy, dx, np.nan) - log_a) < grow_tol
            new &= curve & ~out
            if not new.any():
                break
            out |= new
    return out


def _ground_curve_explains(sel, dlum, valid, sun_cam, irradiance, up, alb, n) -> np.ndarray:
    """Pixels of ``sel`` whose sequence the ground's irradiance curve ``E_f max(0, u.s_f)``
    plus a constant explains within ``NEVER_LIT_RESIDUAL_RATIO`` x the residual of their own
    sun reading (normal ``n``, albedo ``alb``) on the same frames: (H, W) bool."""
    H, W = sel.shape
    out = np.zeros((H, W), bool)
    e = np.asarray(irradiance, np.float64)
    sun = np.asarray(sun_cam, np.float64)
    x = np.stack([e * np.clip(sun @ up, 0.0, None), np.ones(sun.shape[0])], axis=1)
    idx_all = np.flatnonzero(sel.ravel())
    flat_lum = dlum.reshape(dlum.shape[0], -1)
    flat_valid = np.asarray(valid).reshape(dlum.shape[0], -1)
    flat_n = n.reshape(-1, 3)
    alb_flat = alb.ravel()
    for start in range(0, idx_all.size, NEVER_LIT_CHUNK):
        idx = idx_all[start : start + NEVER_LIT_CHUNK]
        y = flat_lum[:, idx].astype(np.float64)
        w = flat_valid[:, idx].astype(np.float64)
        coef, rms_bounce, n_used = _bounce_curve_fit(y, w, x)
        direct = alb_flat[idx][None] * e[:, None] * np.clip(sun @ flat_n[idx].T, 0.0, None)
        rms_sun = np.sqrt((((y - direct) * w) ** 2).sum(axis=0) / np.maximum(n_used - 1.0, 1.0))
        out.ravel()[idx] = (rms_bounce <= NEVER_LIT_RESIDUAL_RATIO * rms_sun) & (coef[:, 0] > 0)
    return out


def _grazing_only_evidence(normals, sun_cam, valid, albedo, known, local=False):
    """Pixels whose fitted normal sees the sun only at grazing incidence with an implausible
    albedo: (H, W) bool (flagged GRAZING_ONLY, normal NaN).

    ``max_f n.s_f < GRAZING_MAX_COS`` over the pixel's valid frames, and an albedo above
    ``GRAZING_ALBEDO_RATIO`` x the 95th percentile of the scene's known pixels. That pair is
    the fit trading a large albedo for the angle: a pixel as bright as its sun-facing
    neighbours read as a very bright surface seen edge-on by the sun, where real bodies are
    also 20-40 % darker than Lambert (Fresnel transmission, roughness) and a Lambertian fit
    has least support. On the Mitsuba renders 14 of the 16 pixels this flags have errors of
    45-65 deg (true n.s up to 0.9-0.99), none below 15 deg; on the synthetic scenes it flags
    none. Frame by frame: no (F, H, W) temporary.

    With ``local`` a second reading, against the pixel's own surface: ``max_f n.s_f`` below
    ``GRAZING_LOCAL_MAX_COS`` and an albedo above ``GRAZING_LOCAL_ALBEDO_RATIO`` x the mean of
    the known pixels in a ``GRAZING_LOCAL_WINDOW`` square window (measured, bench/pbr/RESULTS.md:
    on the synthetic and Mitsuba solstice scenes the 0-13 pixels it adds per scene were 20-61 deg
    off, 37 of 41 of them above 20 deg).
    """
    n = np.nan_to_num(np.asarray(normals, np.float32))
    sun = np.asarray(sun_cam, np.float32)
    max_cos = np.full(n.shape[:2], -1.0, np.float32)
    for f in range(sun.shape[0]):
        np.maximum(max_cos, np.where(valid[f], n @ sun[f], -1.0), out=max_cos)
    alb = np.asarray(albedo, np.float64)
    ok = known & np.isfinite(alb)
    if ok.sum() < 16:
        return np.zeros(n.shape[:2], bool)
    bright = alb > GRAZING_ALBEDO_RATIO * float(np.percentile(alb[ok], 95))
    out = ok & (max_cos < GRAZING_MAX_COS) & bright
    if local:
        from scipy import ndimage

        size = GRAZING_LOCAL_WINDOW
        total = ndimage.uniform_filter(np.where(ok, alb, 0.0), size, mode="constant")
        count = ndimage.uniform_filter(ok.astype(np.float64), size, mode="constant")
        local_mean = total / np.maximum(count, 1e-9)
        out |= (
            ok & (max_cos < GRAZING_LOCAL_MAX_COS) & (alb > GRAZING_LOCAL_ALBEDO_RATIO * local_mean)
        )
    return out


#: Pool each normal's weak component over its agreeing neighbours (`_pool_weak_components`).
WEAK_POOL = True
#: `normals.pool_weak_component`'s window half-size [px] and gates (see there). Measured on
#: the 96 px bench, seeds 7-11 (bench/pbr/RESULTS.md, sol5).
WEAK_POOL_RADIUS = 4
WEAK_POOL_OPTIONS = dict(
    strong_sigmas=3.0,
    strong_slope_deg=1.5,
    weak_sigmas=2.0,
    prior_deg=0.5,
    consistency_sigmas=3.0,
    min_neighbours=6,
    max_angle_deg=30.0,
)
#: A pooled pixel whose fused weak component is more than this share the neighbours' is
#: flagged WEAK_POOLED.
WEAK_POOL_FLAG_SHARE = 0.5


def _pool_weak_components(fit, normals, unc_deg, known):
    """The normals with each weak component pooled over the agreeing neighbours.

    Over one day ``p . s_f = sin(delta)`` for every frame: a pixel's component along the
    pole's tangent direction comes from a nearly constant regressor and carries most of its
    sensor noise (lat 40 seed 8: the ground's per-pixel pole sd 3.75 deg, 2.32 without noise).
    `normals.pool_weak_component` fuses it with a local plane fitted to the neighbours' weak
    components (only those whose strong component agrees: creases and outlines stay), by
    their variances. Only pixels with a unique fit and a known normal take part; unknown
    pixels stay unknown. Returns ``(normals, uncertainty_deg, flagged, stats)``: the
    uncertainty of a pooled pixel is ``max(fused weak sd, strong sd)``.
    """
    from solargonio.normals import pool_weak_component

    weak = getattr(fit, "weak_axis", None)
    strong = getattr(fit, "strong_uncertainty_deg", None)
    none = np.zeros(known.shape, bool)
    if weak is None or strong is None:
        return normals, unc_deg, none, {"pooled_pixels": 0, "reason": "no weak axis"}
    weak = np.asarray(weak, np.float32)
    active = known & np.all(np.isfinite(weak), -1) & ~np.asarray(fit.ambiguous, bool)
    if not active.any():
        return normals, unc_deg, none, {"pooled_pixels": 0, "reason": "no unique pixel"}
    pool = pool_weak_component(
        normals,
        weak,
        np.asarray(fit.uncertainty_deg, np.float32),
        np.asarray(strong, np.float32),
        active,
        radius=WEAK_POOL_RADIUS,
        **WEAK_POOL_OPTIONS,
    )
    pooled = pool.pooled & active
    unc = np.array(unc_deg, np.float32, copy=True)
    unc[pooled] = np.maximum(pool.weak_sd_deg, np.asarray(strong, np.float32))[pooled]
    out = np.where(pooled[..., None], pool.normals, normals).astype(np.float32)
    flagged = pooled & (pool.prior_share > WEAK_POOL_FLAG_SHARE)
    share = pool.prior_share[pooled]
    stats = {
        "pooled_pixels": int(pooled.sum()),
        "flagged_pixels": int(flagged.sum()),
        "candidates": int(active.sum()),
        "median_prior_share": float(np.median(share)) if share.size else None,
        "median_weak_sd_deg_before": float(np.median(np.asarray(fit.uncertainty_deg)[pooled]))
        if pooled.any()
        else None,
        "median_weak_sd_deg_after": float(np.median(pool.weak_sd_deg[pooled]))
        if pooled.any()
        else None,
        "radius_px": WEAK_POOL_RADIUS,
    }
    return out, unc, flagged, stats


#: Residual RMS, in units of the fit's typical residual, at which the model-fit term of the
#: confidence is 0.5 (`_model_fit_confidence`).
CONFIDENCE_RESIDUAL_SCALE = 3.0


def _model_fit_confidence(fit) -> np.ndarray | float:
    """The model-fit term of the confidence: ``1 / (1 + (rms / (3 sigma))^2)``, (H, W) or 1.0.

    ``rms`` is the pixel's inlier residual RMS and ``sigma`` the fit's noise scale (the median
    of the per-pixel residual scales). The angular uncertainty comes from the conditioning of
    the lit directions and assumes the model holds; a residual far above the typical one says
    it does not (highlight residue, sky left over, interreflection, a wrong shadow decision).
    Measured on the Mitsuba solstice renders (bench/pbr/RESULTS.md): Spearman correlation of
    confidence with angular error -0.64 / -0.42 / -0.36 / -0.59 -> -0.68 / -0.48 / -0.42 /
    -0.68 (fixture, lat40, lat65, lat0), mean error of the most confident half 5.9 / 8.2 / 5.3
    / 6.8 -> 5.2 / 7.7 / 5.1 / 6.2 deg; synthetic scenes -0.43 / -0.21 -> -0.43 / -0.25.
    """
    if fit is None:
        return 1.0
    rr = getattr(fit, "residual_rms", None)
    sigma = float(getattr(fit, "noise_sigma", float("nan")))
    if rr is None or not (np.isfinite(sigma) and sigma > 0):
        return 1.0
    ratio = np.nan_to_num(np.asarray(rr, np.float64), nan=0.0) / (CONFIDENCE_RESIDUAL_SCALE * sigma)
    return 1.0 / (1.0 + ratio**2)


def _without(d: dict, *keys) -> dict:
    return {k: v for k, v in d.items() if k not in keys}


def _unseparated_mask(separation) -> np.ndarray:
    from solargonio import separation as sep_mod

    bit = getattr(sep_mod, "FLAG_UNSEPARATED", 0)
    return (np.asarray(separation.flags) & bit) != 0


def _resolve_thesis(thesis, mask, tau) -> np.ndarray:
    """The thesis's two candidates resolved (for comparison): visibility and the whole
    sequence's evidence where decisive, integrability (EQ51-53) elsewhere."""
    try:
        from solargonio.ambiguity import resolve_fit
    except ImportError:  # pragma: no cover
        return np.asarray(thesis.n1, np.float32)

    n1 = np.asarray(thesis.n1, np.float32)
    n2 = np.asarray(thesis.n2, np.float32)
    ok = mask & np.all(np.isfinite(n1), -1) & np.all(np.isfinite(n2), -1)
    if ok.sum() < 4:
        return n1
    kwargs = {} if tau is None else {"tau_deg": tau}
    amb = resolve_fit(thesis, **kwargs)
    out = np.asarray(amb.normals, np.float32).copy()
    out[~ok] = np.nan
    return out


def _version() -> str:
    try:
        from solargonio import __version__

        return __version__
    except Exception:  # pragma: no cover - import cycles during build
        return "unknown"


# ---------------------------------------------------------------------------------------------
# report.html
# ---------------------------------------------------------------------------------------------


def _sample_pixels(res: OutdoorResult, n: int = 4, spec_energy=None) -> list[tuple[int, int]]:
    """A few pixels to plot: the most specular, a bright diffuse one, a steep one, a shadowed one."""
    ok = np.isfinite(res.normals[..., 0])
    picks: list[tuple[int, int]] = []
    if not ok.any():
        return picks
    if spec_energy is None:
        spec_energy = np.zeros(ok.shape, np.float32)
        for f in range(res.frames_no_sky.shape[0]):  # frame by frame: no (F, H, W, 3) temporary
            d = res.frame_of("frames_no_sky", f) - np.nan_to_num(res.frame_of("diffuse", f))
            spec_energy += np.nansum(d, axis=-1)
    else:
        spec_energy = np.array(spec_energy, np.float32)
    spec_energy[~ok] = -np.inf
    picks.append(tuple(int(v) for v in np.unravel_index(np.argmax(spec_energy), ok.shape)))
    # float32 maps and no (N, 2) index array: the report runs at the pipeline's memory peak.
    conf = np.where(ok, np.nan_to_num(res.confidence), np.float32(-1))
    picks.append(tuple(int(v) for v in np.unravel_index(np.argmax(conf), ok.shape)))
    steep = np.where(ok, np.abs(np.nan_to_num(res.normals[..., 2])), np.float32(9))
    picks.append(tuple(int(v) for v in np.unravel_index(np.argmin(steep), ok.shape)))
    del conf, steep
    cumulative = np.cumsum(ok.ravel(), dtype=np.int32)
    middle = int(np.searchsorted(cumulative, cumulative[-1] // 2 + 1))
    picks.append(tuple(int(v) for v in np.unravel_index(middle, ok.shape)))
    uniq = []
    for p in picks:
        if p not in uniq:
            uniq.append(p)
    return uniq[:n]


def _html_report(res: OutdoorResult, spec_energy=None):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from solargonio.report import (
        HtmlReport,
        figure_to_png,
        fixed_layout,
        needle_figure,
        normal_map_rgb,
    )

    # The maps first: they need nothing of the frame writers, which `OutdoorResult.save` runs
    # meanwhile; the sample pixels wait for the frames' specular energy (``spec_energy`` may be
    # a function that returns it). Placed in the page in the usual order.
    # Maps, drawn from every k-th pixel: a figure panel shows ~400 pixels across, and
    # matplotlib's resampling of full 1 MP maps cost 6 s of the save (bench_outdoor part 2).
    k = max(1, int(math.ceil(max(res.mask.shape) / 512)))

    def shown(a):
        return np.asarray(a)[::k, ::k]

    # Fixed margins, not the constrained layout (half the drawing time: `fixed_layout`), set
    # before the colorbars take their share of the panels.
    fig, axes = plt.subplots(2, 3, figsize=(13, 8))
    fixed_layout(fig, left=0.05, right=0.45, bottom=0.05, top=0.35, wspace=0.1, hspace=0.1)
    axes[0, 0].imshow(normal_map_rgb(shown(res.normals)))
    axes[0, 0].set_title("normals ((n+1)/2)")
    alb = shown(res.albedo) / max(np.nanpercentile(shown(res.albedo), 99), 1e-12)
    axes[0, 1].imshow(np.clip(np.nan_to_num(alb, nan=0.5), 0, 1))
    axes[0, 1].set_title("albedo")
    im = axes[0, 2].imshow(shown(res.confidence), vmin=0, vmax=1, cmap="magma")
    axes[0, 2].set_title("confidence")
    fig.colorbar(im, ax=axes[0, 2], fraction=0.046)
    if res.height is not None:
        im = axes[1, 0].imshow(shown(res.height), cmap="viridis")
        fig.colorbar(im, ax=axes[1, 0], fraction=0.046)
    axes[1, 0].set_title("height (toward the camera)")
    skyl = shown(res.sky) @ _LUMA
    im = axes[1, 1].imshow(skyl, cmap="Blues")
    fig.colorbar(im, ax=axes[1, 1], fraction=0.046)
    axes[1, 1].set_title(f"sky term ({res.report['statistics']['sky_model']})")
    if res.ambiguity is not None:
        axes[1, 2].imshow(shown(res.ambiguity.regions), cmap="tab20", interpolation="nearest")
        axes[1, 2].set_title("ambiguity regions")
    else:
        axes[1, 2].imshow(shown((res.flags & FLAG_AMBIGUOUS) != 0), cmap="gray")
        axes[1, 2].set_title("ambiguity regions (none: unique normals)")
    for ax in axes.ravel():
        ax.set_axis_off()
    maps_png = figure_to_png(fig)
    needle_png = figure_to_png(
        needle_figure(shown(res.normals), title="needle map (image-plane part of the normals)")
    )

    rep = HtmlReport("solargonio outdoor run")
    r = res.report
    rep.heading("Inputs")
    inputs = r["inputs"]
    rep.table(
        {k: inputs[k] for k in ("source", "frames", "width", "height", "site", "dropped_frames")}
    )
    rep.heading("Stages")
    rep.table(
        [
            {
                "stage": s.name,
                "status": s.status,
                "seconds": round(s.seconds, 3),
                "reason": s.reason,
            }
            for s in res.stages
        ]
    )
    rep.heading("Statistics")
    rep.table({k: v for k, v in r["statistics"].items() if k != "highlights"})

    # Sun path (camera frame, seen along the optical axis) and irradiance / colour.
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    fixed_layout(fig, left=0.55, right=0.15, bottom=0.55, top=0.35, wspace=0.2)
    s = res.sun_cam
    axes[0].plot(s[:, 0], -s[:, 1], "o-", color="orange")
    for f in (0, len(s) - 1):
        axes[0].annotate(str(f), (s[f, 0], -s[f, 1]))
    axes[0].add_artist(plt.Circle((0, 0), 1.0, fill=False, color="grey"))
    axes[0].set_aspect("equal")
    axes[0].set_xlim(-1.05, 1.05)
    axes[0].set_ylim(-1.05, 1.05)
    axes[0].set_title("sun path in the camera frame (x right, up = -y)")
    axes[1].plot(res.irradiance, "k-", label="sun irradiance (relative)")
    for c, col in enumerate("rgb"):
        axes[1].plot(res.illuminant[:, c] * 3, color=col, label=f"K_S {col} x3")
    axes[1].set_xlabel("frame")
    axes[1].legend(fontsize=8, loc="upper right")
    axes[1].set_title("per-frame sun irradiance and colour")
    rep.figure(fig, "Sun path and per-frame irradiance/colour used")

    # Goniochromatic plots and fitted curves for sample pixels.
    if callable(spec_energy):
        spec_energy = spec_energy()
    picks = _sample_pixels(res, spec_energy=spec_energy)
    if picks:
        fig, axes = plt.subplots(len(picks), 2, figsize=(10, 2.8 * len(picks)), squeeze=False)
        fixed_layout(fig, left=0.65, right=0.3, bottom=0.5, top=0.3, wspace=0.25, hspace=0.45)
        for i, (y, x) in enumerate(picks):
            obs = res.pixel_of("frames_no_sky", y, x)
            dif = np.nan_to_num(res.pixel_of("diffuse", y, x))
            spec = obs - dif
            ax = axes[i, 0]
            for c, col in enumerate("rgb"):
                ax.plot(obs[:, c], color=col, lw=1, label=f"observed {col}" if i == 0 else None)
                ax.plot(dif[:, c], color=col, lw=1, ls="--")
            n = res.normals[y, x]
            if np.all(np.isfinite(n)):
                model = res.irradiance * np.clip(res.sun_cam @ n, 0, None)
                ax.plot(model * float(res.albedo[y, x] @ _LUMA), "k:", label="fit (luminance)")
            ax.set_title(
                f"pixel (row {y}, col {x}): observed (solid), diffuse (dashed)", fontsize=9
            )
            ax.set_xlabel("frame")
            ax.legend(fontsize=7, loc="upper left")  # "best" searches every line
            ax = axes[i, 1]
            # Goniochromatic space: observed colours and the two basis colours K_D, K_S.
            ax.scatter(dif @ _LUMA, spec @ _LUMA, s=8, c=np.arange(len(obs)), cmap="viridis")
            ax.set_xlabel("diffuse luminance g_D")
            ax.set_ylabel("specular luminance g_S")
            ax.set_title("goniochromatic coefficients (EQ33) per frame", fontsize=9)
        rep.figure(fig, "Sample pixels: sequences, separation and the fitted Lambertian curve")

    rep.image_png(maps_png, "Normal, albedo, confidence, height, sky and ambiguity maps")
    rep.image_png(needle_png, "Needle map")
    rep.heading("Flag bits")
    rep.table({k: v for k, v in FLAG_BITS.items()})
    rep.heading("report.json")
    rep.json_block({k: v for k, v in r.items() if k not in ("sun_cam", "illuminant_rgb")})
    return rep
