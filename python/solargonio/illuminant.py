"""Illuminant colour from a colour image sequence (Sato 1997, Sec 3.3.2), automated.

Under the dichromatic reflection model a surface point's colour over the sequence is a
non-negative mix of its body colour K_D and the illuminant colour K_S, so its chromaticity
``(r, g) = (R, G) / (R + G + B)`` moves on a line segment between the two. Points of
different body colours give lines that meet at the illuminant's chromaticity. The thesis
picked three pixels by hand; `estimate_illuminant` finds every pixel whose chromaticity moves
along a line (a highlight passing over a coloured surface), fits each line (total least
squares), and intersects them robustly (RANSAC over line pairs, then an iteratively
re-weighted least-squares intersection of the inliers).

Also here: the input checks shared with `solargonio.separation` (stack, mask, saturation,
noise floor, a given illuminant colour).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from solargonio import _core
from solargonio.errors import DegenerateSceneError, InputError

__all__ = ["IlluminantEstimate", "estimate_illuminant", "parse_illuminant"]

_GIVE_COLOUR = "give the light's colour with --illuminant R,G,B (illuminant= in Python)"


@dataclass(frozen=True)
class IlluminantEstimate:
    """The illuminant colour estimated from chromaticity lines.

    All chromaticities are camera rg: ``(r, g) = (R, G) / (R + G + B)`` of linear RGB.
    """

    rgb: np.ndarray
    """(3,) float64: illuminant colour, unit sum (r, g, b)."""
    chromaticity: np.ndarray
    """(2,) float64: (r, g) of the illuminant."""
    uncertainty: float
    """1-sigma radius of the chromaticity estimate: sqrt of the covariance's trace [chromaticity units]."""
    covariance: np.ndarray
    """(2, 2) float64: covariance of `chromaticity`, inflated by the lines' scatter beyond their own noise."""
    inliers: int
    """Number of pixel lines that agree on the intersection."""
    candidates: int
    """Number of candidate pixel lines that entered RANSAC."""
    rms_distance: float
    """RMS distance of the inlier lines from the intersection [chromaticity units]."""
    lines: np.ndarray = field(repr=False)
    """(N, 4) float64: inlier lines as (r, g) centroid and unit (dr, dg) direction towards the highlight."""
    line_pixels: np.ndarray = field(repr=False)
    """(N, 2) int64: (row, column) of each inlier line's pixel."""

    def to_dict(self) -> dict:
        """A JSON-ready summary (no per-line arrays)."""
        return {
            "rgb": [float(v) for v in self.rgb],
            "chromaticity": [float(v) for v in self.chromaticity],
            "uncertainty": float(self.uncertainty),
            "inliers": int(self.inliers),
            "candidates": int(self.candidates),
            "rms_distance": float(self.rms_distance),
        }


# ---------------------------------------------------------------- shared input checks


def as_stack(stack, name: str = "stack") -> tuple[np.ndarray, np.ndarray | None]:
    """A float32 C-contiguous (F, H, W, 3) array (copied once only if needed).

    Accepts an array or an object with ``.frames`` (and optionally ``.saturated``), e.g.
    `solargonio.io.ImageStack` or a synthetic scene; returns ``(frames, saturated or None)``.
    """
    saturated = None
    if hasattr(stack, "frames") and not isinstance(stack, np.ndarray):
        saturated = getattr(stack, "saturated", None)
        stack = stack.frames
    try:
        arr = np.asarray(stack)
    except Exception as exc:  # ragged lists and the like
        raise InputError(f"{name}: not an array of numbers ({exc})") from exc
    if arr.dtype == object or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        raise InputError(f"{name}: expected numbers, got dtype {arr.dtype}")
    if arr.ndim == 3 and arr.shape[-1] == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise InputError(
            f"{name}: expected shape (F, H, W, 3) (frames of RGB images), got {arr.shape}"
        )
    if min(arr.shape[:3]) == 0:
        raise InputError(f"{name}: empty stack of shape {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    return arr, saturated


def as_mask(mask, shape: tuple[int, int], name: str = "mask") -> np.ndarray | None:
    """(H, W) bool mask or None."""
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.ndim == 3 and m.shape[-1] in (1, 3, 4):
        m = m[..., 0]
    if m.shape != tuple(shape):
        raise InputError(f"{name}: expected shape {tuple(shape)} (H, W), got {m.shape}")
    if m.dtype != bool:
        if not np.issubdtype(m.dtype, np.number):
            raise InputError(f"{name}: expected booleans or numbers, got dtype {m.dtype}")
        m = m != 0
    if not m.any():
        raise InputError(f"{name}: no pixel is selected (all False); pass mask=None for all")
    return np.ascontiguousarray(m)


def as_saturated(saturated, shape: tuple[int, int, int]) -> np.ndarray | None:
    """(F, H, W) bool per-sample saturation or None."""
    if saturated is None:
        return None
    s = np.asarray(saturated)
    if s.shape != tuple(shape):
        raise InputError(f"saturated: expected shape {tuple(shape)} (F, H, W), got {s.shape}")
    return np.ascontiguousarray(s, dtype=bool)


def saturation_level(stack: np.ndarray, saturation) -> float:
    """Level at or above which a sample is saturated (``inf``: none).

    ``"auto"`` detects clipping as a pile-up of values at the stack's maximum (at least
    1e-5 of all values and 16 of them equal to it); a number is the level itself.
    """
    if saturation is None:
        return math.inf
    if isinstance(saturation, str):
        if saturation != "auto":
            raise InputError(f"saturation: expected 'auto', a number or None, got {saturation!r}")
        top = max(float(np.max(frame)) for frame in stack)
        if not math.isfinite(top) or top <= 0:
            return math.inf
        count = sum(int(np.count_nonzero(frame >= top)) for frame in stack)
        if count >= max(16, 1e-5 * stack.size):
            return top
        return math.inf
    try:
        level = float(saturation)
    except (TypeError, ValueError) as exc:
        raise InputError(
            f"saturation: expected 'auto', a number or None, got {saturation!r}"
        ) from exc
    if not level > 0:
        raise InputError(f"saturation: level must be > 0, got {level}")
    return level


def default_noise_floor(stack: np.ndarray, mask: np.ndarray | None) -> float:
    """Noise floor on R+G+B: 2 % of the 99th percentile of the (sub-sampled) sums.

    Samples darker than this carry chromaticity noise too large to locate colour
    directions; the floor is relative so it needs no noise model of the camera.
    """
    frames, height, width, _ = stack.shape
    flat = stack.reshape(frames, height * width, 3)
    step = max(1, (frames * height * width) // 400_000)
    sums = []
    # Sub-sample the pixel index before gathering: gathering every masked pixel of every frame
    # first cost more than the separation kernel itself at 24 x 1 MP. Same samples either way.
    idx = np.flatnonzero(mask.reshape(-1))[::step] if mask is not None else None
    for f in range(frames):
        pix = flat[f, ::step] if idx is None else flat[f, idx]
        sums.append(pix.sum(axis=1))
    s = np.concatenate(sums)
    s = s[np.isfinite(s) & (s > 0)]
    if s.size == 0:
        return 0.0
    return 0.02 * float(np.percentile(s, 99.0))


def parse_illuminant(illuminant, frames: int | None = None) -> np.ndarray:
    """Validate a given illuminant colour: ``(3,)`` or ``(F, 3)`` finite positive parts.

    Accepts a sequence, an array or a string ``"R,G,B"``. Returns float32 with unit-sum rows
    ((3,) or (F, 3)).
    """
    if isinstance(illuminant, str):
        parts = [p for p in illuminant.replace(",", " ").split() if p]
        try:
            values = np.array([float(p) for p in parts], dtype=np.float64)
        except ValueError as exc:
            raise InputError(
                f"illuminant: {illuminant!r} is not three numbers; give it as R,G,B"
            ) from exc
    elif isinstance(illuminant, IlluminantEstimate):
        values = np.asarray(illuminant.rgb, dtype=np.float64)
    else:
        try:
            values = np.asarray(illuminant, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(f"illuminant: not numbers ({exc}); give it as R,G,B") from exc
    if values.shape == (3,):
        rows = values[None]
    elif values.ndim == 2 and values.shape[1] == 3:
        if frames is not None and values.shape[0] != frames:
            raise InputError(
                f"illuminant: {values.shape[0]} per-frame colours for a stack of {frames} frames"
            )
        rows = values
    else:
        raise InputError(
            f"illuminant: expected three parts R,G,B (or one per frame, shape (F, 3)), "
            f"got shape {values.shape}"
        )
    bad = ~(np.isfinite(rows).all(axis=1) & (rows > 0).all(axis=1))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        where = "" if values.ndim == 1 else f" of frame {i}"
        r = rows[i]
        raise InputError(
            f"illuminant{where}: parts must be finite and positive, got "
            f"({r[0]:g}, {r[1]:g}, {r[2]:g}); give the light's colour as three positive numbers R,G,B"
        )
    rows = rows / rows.sum(axis=1, keepdims=True)
    out = rows[0] if values.ndim == 1 else rows
    return np.ascontiguousarray(out, dtype=np.float32)


def _kernel_call(fn, *args, **kwargs):
    """Call a compiled kernel; its ValueError is bad input (InputError)."""
    try:
        return fn(*args, **kwargs)
    except ValueError as exc:
        raise InputError(str(exc)) from exc


# ------------------------------------------------------------------------ estimator


def estimate_illuminant(
    stack,
    mask=None,
    saturated=None,
    *,
    noise_floor: float | None = None,
    saturation="auto",
    min_extent: float = 0.02,
    min_line_angle_deg: float = 10.0,
    min_inliers: int = 6,
    max_lines: int = 20000,
    iterations: int = 2000,
    seed: int = 0x5EED,
) -> IlluminantEstimate:
    """Estimate the illuminant colour from the chromaticity lines of highlights.

    Parameters
    ----------
    stack : (F, H, W, 3) array or ImageStack
        Linear radiance, frame-major, under a moving light of constant colour.
    mask : (H, W) bool, optional
        Pixels to use (default all).
    saturated : (F, H, W) bool, optional
        Clipped samples (taken from ``stack.saturated`` when `stack` is an ImageStack).
    noise_floor : float, optional
        Samples with R+G+B at or below are ignored [frame units]; default 2 % of the
        99th percentile of R+G+B.
    saturation : "auto", float or None
        Level at or above which a channel counts as clipped, besides `saturated`; "auto"
        (used only when no `saturated` mask is given) detects a pile-up at the stack's
        maximum.
    min_extent : float
        Minimum length of a pixel's line [chromaticity units].
    min_line_angle_deg : float
        Pairs of lines must differ by at least this angle [degrees]; the inliers must
        spread over directions accordingly (several body colours).
    min_inliers : int
        Minimum number of agreeing lines.
    max_lines, iterations, seed : int
        Candidate cap (best-defined lines kept), RANSAC hypotheses and sampler seed
        (deterministic).

    Returns
    -------
    IlluminantEstimate

    Raises
    ------
    DegenerateSceneError
        When the scene does not allow an estimate: a single frame, no highlights, one body
        colour (all lines parallel), lines meeting outside the chromaticity triangle. The
        message says to give the colour instead.
    InputError
        Wrong shapes, NaN/Inf in the stack.

    Notes
    -----
    Assumes one illuminant colour over the sequence; with a colour that drifts (the sun over
    a day) the estimate is a weighted mean of the frames' colours. The chromaticity is camera
    rg rather than CIE x-y: lines map to lines under any such projective map, so the
    construction of Sec 3.3.2 holds without a camera-to-XYZ matrix.

    References
    ----------
    Y. Sato, *Object Shape and Reflectance Modeling from Color Image Sequence*, CMU-RI, 1997,
    Sec 3.3.2; H.-C. Lee, "Method for computing the scene-illuminant chromaticity from
    specular highlights", JOSA A 3(10), 1986.
    """
    frames, sat_attr = as_stack(stack)
    if saturated is None:
        saturated = sat_attr
    f, h, w, _ = frames.shape
    mask_arr = as_mask(mask, (h, w))
    sat_arr = as_saturated(saturated, (f, h, w))
    # "auto" only looks for clipping when the caller gave no per-sample mask.
    level = saturation_level(
        frames, None if (saturation == "auto" and sat_arr is not None) else saturation
    )
    floor = default_noise_floor(frames, mask_arr) if noise_floor is None else float(noise_floor)
    if not (math.isfinite(floor) and floor >= 0):
        raise InputError(f"noise_floor: must be finite and >= 0, got {noise_floor}")
    if not (0 < min_line_angle_deg < 90):
        raise InputError(f"min_line_angle_deg: must be in (0, 90), got {min_line_angle_deg}")
    try:
        r = _kernel_call(
            _core.estimate_illuminant_lines,
            frames,
            mask_arr,
            sat_arr,
            noise_floor=floor,
            saturation_level=level,
            min_extent=float(min_extent),
            min_line_angle_deg=float(min_line_angle_deg),
            max_lines=int(max_lines),
            iterations=int(iterations),
            min_inliers=int(min_inliers),
            seed=int(seed),
        )
    except RuntimeError as exc:
        raise DegenerateSceneError(f"{exc}; {_GIVE_COLOUR}") from exc
    chroma = np.asarray(r["chromaticity"], dtype=np.float64)
    rgb = np.array([chroma[0], chroma[1], 1.0 - chroma[0] - chroma[1]])
    cov = np.asarray(r["covariance"], dtype=np.float64)
    pix = np.asarray(r["line_pixel"])
    lines = np.concatenate([r["line_centroid"], r["line_direction"]], axis=1)
    return IlluminantEstimate(
        rgb=rgb,
        chromaticity=chroma,
        uncertainty=float(math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0))),
        covariance=cov,
        inliers=int(pix.size),
        candidates=int(r["candidates"]),
        rms_distance=float(r["rms_distance"]),
        lines=lines,
        line_pixels=np.stack([pix // w, pix % w], axis=1),
    )
