"""Diffuse/specular separation by goniochromatic space analysis (Sato 1997, Sec 3.2-3.4).

Per pixel, the F observed colours of an image sequence under a moving light are the rows of
the measurement matrix M (F x 3). The dichromatic model writes ``M = G K`` (EQ31) with
``K = [K_D; K_S]``: K_S is the illuminant's colour (given, or estimated by
`solargonio.illuminant.estimate_illuminant`), K_D the pixel's body colour, estimated by a robust
form of EQ34 (the direction of the samples farthest in angle from K_S, from several samples by
a mean-shift on the cluster of pure-diffuse samples, not one noisy extreme). Then
``G = M K^+`` (EQ33) with ``g_D, g_S >= 0`` and the two components ``g_D K_D`` (EQ35) and
``g_S K_S`` (EQ36). The work is done per pixel, in parallel, by the Rust kernel
``solargonio._core.separate_stack``; the stack is read in place.

Flag bits of `Separation.flags` (uint8, several may be set):

=====  ================  ==================================================================
bit    name              meaning
=====  ================  ==================================================================
1      ``MASKED``        outside the pixel mask: every output NaN
2      ``FEW_SAMPLES``   fewer than ``min_valid`` valid samples: confidence 0
4      ``DARK``          no unsaturated sample above the noise floor (never lit): kd NaN,
                         unseparated
8      ``SATURATED``     some samples clipped: their diffuse and specular are NaN
16     ``UNSEPARATED``   K_D (nearly) parallel to K_S (below ``min_angle_deg``) or no K_D:
                         not split, diffuse = observation, specular = 0, confidence 0
32     ``HIGH_RESIDUAL`` energy outside the dichromatic plane above ``max_residual``: the
                         model does not fit well (interreflection, ambient light, motion)
=====  ================  ==================================================================
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from solargonio import _core
from solargonio._atomic import OutputDir
from solargonio.errors import InputError
from solargonio.illuminant import (
    IlluminantEstimate,
    _kernel_call,
    as_mask,
    as_saturated,
    as_stack,
    default_noise_floor,
    estimate_illuminant,
    parse_illuminant,
    saturation_level,
)
from solargonio.progress import progress

__all__ = [
    "FLAG_DARK",
    "FLAG_FEW_SAMPLES",
    "FLAG_HIGH_RESIDUAL",
    "FLAG_MASKED",
    "FLAG_SATURATED",
    "FLAG_UNSEPARATED",
    "Separation",
    "separate",
]

_BITS = _core.separation_flag_bits()
FLAG_MASKED: int = _BITS["MASKED"]
FLAG_FEW_SAMPLES: int = _BITS["FEW_SAMPLES"]
FLAG_DARK: int = _BITS["DARK"]
FLAG_SATURATED: int = _BITS["SATURATED"]
FLAG_UNSEPARATED: int = _BITS["UNSEPARATED"]
FLAG_HIGH_RESIDUAL: int = _BITS["HIGH_RESIDUAL"]

_OUTPUTS = ("diffuse", "specular")


@dataclass
class Separation:
    """Result of `separate`: the two reflection components and per-pixel quality maps.

    Flag bits are the module's ``FLAG_*`` constants (see the module docstring).
    """

    diffuse: np.ndarray | None
    """(F, H, W, 3) float32 diffuse component g_D K_D (EQ35), None if not requested.
    NaN at masked pixels and saturated samples; the observation itself where unseparated."""
    specular: np.ndarray | None
    """(F, H, W, 3) float32 specular component g_S K_S (EQ36), None if not requested.
    NaN at masked pixels and saturated samples; 0 where unseparated."""
    kd: np.ndarray
    """(H, W, 3) float32 body colour K_D with unit sum (R+G+B = 1); NaN where unknown
    (masked, never lit). Its magnitude is not observable apart from shading and irradiance."""
    confidence: np.ndarray
    """(H, W) float32 in [0, 1]: how reliable the split is (K_D's angular uncertainty over the
    K_D-K_S angle, margin above ``min_angle_deg``, residual, sample count); NaN if masked."""
    angle_deg: np.ndarray
    """(H, W) float32 angle between K_D and K_S [degrees] (per-frame K_S: under the mean light
    colour for "tinted", the smallest over frames for "fixed"); NaN where K_D is unknown."""
    residual: np.ndarray
    """(H, W) float32 energy outside the dichromatic plane over total energy of the valid
    samples (0 = the model fits exactly); NaN where no valid sample."""
    flags: np.ndarray
    """(H, W) uint8 flag bits (``FLAG_*``)."""
    illuminant: np.ndarray
    """(F, 3) float32 specular colour K_S used per frame, unit sum."""
    valid_count: np.ndarray
    """(H, W) uint32 number of valid samples (unsaturated, above the noise floor) per pixel."""
    noise_floor: float = 0.0
    """Noise floor used on R+G+B [frame units]."""
    saturation_level: float = math.inf
    """Channel level treated as clipped (inf: none besides the given mask) [frame units]."""
    min_angle_deg: float = 3.0
    """K_D-K_S angle below which pixels are left unseparated [degrees]."""
    illuminant_estimate: IlluminantEstimate | None = field(default=None, repr=False)
    """The automatic estimate when no illuminant was given, else None."""
    per_frame_kd: str | None = None
    """Model of a per-frame illuminant ("tinted" or "fixed", see `separate`); None when the
    illuminant was one colour."""

    FLAG_BITS: ClassVar[dict[str, int]] = dict(_BITS)

    def summary(self) -> dict:
        """A JSON-ready summary: pixel counts per flag, confidence, illuminant."""
        inside = (self.flags & FLAG_MASKED) == 0
        n = int(inside.sum())
        counts = {
            name.lower(): int(((self.flags & bit) != 0).sum())
            for name, bit in self.FLAG_BITS.items()
        }
        separated = inside & ((self.flags & FLAG_UNSEPARATED) == 0)
        conf = self.confidence[inside]
        ill = self.illuminant
        constant = bool(np.allclose(ill, ill[0], atol=1e-7))
        out = {
            "frames": int(ill.shape[0]),
            "height": int(self.kd.shape[0]),
            "width": int(self.kd.shape[1]),
            "pixels": n,
            "separated_pixels": int(separated.sum()),
            "flag_counts": counts,
            "flag_bits": dict(self.FLAG_BITS),
            "median_confidence": float(np.median(conf)) if conf.size else math.nan,
            "illuminant_rgb": [float(v) for v in ill[0]] if constant else ill.tolist(),
            "illuminant_source": "estimated" if self.illuminant_estimate is not None else "given",
            "noise_floor": float(self.noise_floor),
            "saturation_level": None
            if math.isinf(self.saturation_level)
            else float(self.saturation_level),
            "min_angle_deg": float(self.min_angle_deg),
            "per_frame_kd": self.per_frame_kd,
        }
        if self.illuminant_estimate is not None:
            out["illuminant_estimate"] = self.illuminant_estimate.to_dict()
        return out

    def save(
        self,
        out: str | os.PathLike,
        *,
        frame_names: Sequence[str] | None = None,
        previews: int = 6,
    ) -> Path:
        """Write the result directory atomically (nothing half-written on failure).

        Layout::

            diffuse/<name>.exr, specular/<name>.exr   per frame, RGB float32 (if computed)
            kd.exr             body colour, unit sum (NaN unknown)
            confidence.exr     confidence in [0, 1]
            angle_deg.exr      K_D-K_S angle [degrees]
            residual.exr       relative out-of-plane energy
            flags.exr          flag bits (UINT channel "Y"), see separation.json
            separation.json    summary, flag bits, illuminant
            preview/           tone-mapped PNGs: kd, confidence, and up to `previews`
                               evenly spaced frames of diffuse and specular

        Parameters
        ----------
        out : path
            Result directory (created; files already there that are not written are kept).
        frame_names : sequence of str, optional
            File stems of the frames (e.g. the input file stems); default ``frame_0000`` ...
        previews : int
            Number of frames previewed as PNG per component.

        Returns
        -------
        Path
            `out`.
        """
        from solargonio.io import write_exr, write_png_preview

        frames = self.illuminant.shape[0]
        if frame_names is None:
            frame_names = [f"frame_{i:04d}" for i in range(frames)]
        frame_names = [Path(str(n)).stem for n in frame_names]
        if len(frame_names) != frames or len(set(frame_names)) != frames:
            raise InputError(
                f"frame_names: need {frames} distinct names, got {len(frame_names)} "
                f"({len(set(frame_names))} distinct)"
            )
        inside = (self.flags & FLAG_MASKED) == 0
        pick = sorted({round(i) for i in np.linspace(0, frames - 1, min(previews, frames))})
        if previews <= 0:
            pick = []
        with OutputDir(out) as stage:
            for comp in _OUTPUTS:
                data = getattr(self, comp)
                if data is None:
                    continue
                white = None
                if pick:
                    sample = data[pick][:, inside]
                    sample = sample[np.isfinite(sample) & (sample > 0)]
                    # One exposure for all previewed frames so they compare.
                    white = float(np.percentile(sample, 99.5)) if sample.size else 1.0
                for i in progress(range(frames), desc=f"writing {comp}", unit="frame"):
                    write_exr(stage / comp / f"{frame_names[i]}.exr", data[i])
                    if i in pick:
                        write_png_preview(
                            stage / "preview" / f"{comp}_{frame_names[i]}.png",
                            data[i],
                            white=white,
                            mask=inside,
                        )
            write_exr(stage / "kd.exr", self.kd)
            write_exr(stage / "confidence.exr", self.confidence)
            write_exr(stage / "angle_deg.exr", self.angle_deg)
            write_exr(stage / "residual.exr", self.residual)
            write_exr(stage / "flags.exr", self.flags.astype(np.uint32))
            write_png_preview(stage / "preview" / "kd.png", self.kd * 3.0, white=1.0, mask=inside)
            write_png_preview(
                stage / "preview" / "confidence.png",
                self.confidence,
                white=1.0,
                srgb=False,
                mask=inside,
            )
            summary = self.summary()
            summary["frame_names"] = list(frame_names)
            summary["files"] = {
                "diffuse": "diffuse/" if self.diffuse is not None else None,
                "specular": "specular/" if self.specular is not None else None,
                "kd": "kd.exr",
                "confidence": "confidence.exr",
                "angle_deg": "angle_deg.exr",
                "residual": "residual.exr",
                "flags": "flags.exr",
            }
            (stage / "separation.json").write_text(json.dumps(summary, indent=2) + "\n")
        return Path(out)


def _output_buffer(name: str, buf, requested: bool, stack: np.ndarray) -> np.ndarray | None:
    """Check a caller's output array: (F, H, W, 3) float32, C-contiguous, writable, apart."""
    if buf is None:
        return None
    if not requested:
        raise InputError(f"{name}: given, but that component is not in `outputs`")
    if not isinstance(buf, np.ndarray):
        raise InputError(f"{name}: expected a numpy array, got {type(buf).__name__}")
    if buf.dtype != np.float32:
        raise InputError(f"{name}: expected dtype float32, got {buf.dtype}")
    if buf.shape != stack.shape:
        raise InputError(f"{name}: expected shape {stack.shape} (the stack's), got {buf.shape}")
    if not buf.flags.c_contiguous:
        raise InputError(f"{name}: array must be C-contiguous (e.g. numpy.empty(shape, 'f4'))")
    if not buf.flags.writeable:
        raise InputError(f"{name}: array is read-only")
    if np.may_share_memory(buf, stack):
        raise InputError(f"{name}: overlaps the input stack; give a separate array")
    return buf


def separate(
    stack,
    illuminant=None,
    mask=None,
    *,
    saturated=None,
    noise_floor: float | None = None,
    min_angle_deg: float = 3.0,
    outputs: Sequence[str] = ("diffuse", "specular"),
    saturation="auto",
    max_residual: float = 0.02,
    min_valid: int = 3,
    diffuse_out: np.ndarray | None = None,
    specular_out: np.ndarray | None = None,
    per_frame_kd: str = "tinted",
) -> Separation:
    """Separate the diffuse and specular reflection of an image sequence, per pixel.

    Parameters
    ----------
    stack : (F, H, W, 3) array or ImageStack
        Linear radiance, frame-major (float32 is read in place; other dtypes are converted
        once). An (H, W, 3) image is a one-frame stack.
    illuminant : (3,) or (F, 3) array, "R,G,B" string, IlluminantEstimate, or None
        The specular colour K_S (= the light's colour, EQ30), one for the sequence or one per
        frame (the sun's colour changes over a day). Parts must be finite and positive; only
        the direction matters. None: estimated with
        `solargonio.illuminant.estimate_illuminant` (raises DegenerateSceneError if the
        scene does not allow it).
    mask : (H, W) bool, optional
        Pixels to process (default all); others are NaN in every output.
    saturated : (F, H, W) bool, optional
        Clipped samples (default ``stack.saturated`` for an ImageStack); never used for K_D,
        NaN in the components.
    noise_floor : float, optional
        Samples with R+G+B at or below are not used for K_D [frame units]; default 2 % of the
        99th percentile of R+G+B.
    min_angle_deg : float
        Pixels whose K_D is closer than this to K_S are left unseparated and flagged
        [degrees]: the split would be noise (grey objects under white light).
    outputs : sequence of {"diffuse", "specular"}
        Components to compute; the per-pixel maps are always computed. Memory use is the
        input plus the requested components plus O(H W).
    saturation : "auto", float or None
        Channel level treated as clipped besides `saturated`; "auto" (used only when no
        `saturated` mask is given) detects a pile-up of values at the stack's maximum;
        None: only `saturated`.
    max_residual : float
        Relative out-of-plane energy above which a pixel is flagged HIGH_RESIDUAL.
    min_valid : int
        Pixels with fewer valid samples are flagged FEW_SAMPLES (confidence 0).
    diffuse_out, specular_out : (F, H, W, 3) float32 C-contiguous writable arrays, optional
        Write the component into this array instead of a new one (it becomes
        ``Separation.diffuse`` / ``.specular``). Separating many stacks into the same
        buffers saves allocating and first touching (page-faulting) fresh memory each time.
        Must not overlap the stack or each other; the component must be in `outputs`.
    per_frame_kd : {"tinted", "fixed"}
        How a per-frame illuminant (F, 3) relates to the body colour (ignored for one colour).
        "tinted" (default): K_S,f is the light's colour, which lights the body too, so the
        camera sees the body colour ``K_D * E_f`` in frame f with ``E_f = k_f / k_ref``
        componentwise (``k_f`` the unit-sum K_S,f, ``k_ref`` their mean; the diagonal model of
        a change of the light's colour, as the sun reddens). Each sample is divided by E_f,
        which makes K_S constant (= k_ref): the fast constant-K_S estimator runs, ``kd`` is the
        body colour under the mean light colour, the diffuse component of frame f lies along
        ``kd * E_f`` and the specular one along K_S,f. "fixed": K_D the same in every frame
        and only K_S changing (EQ31 literally with a per-frame K_S, e.g. a specular colour
        that changes while the body's light does not); several times slower.

    Returns
    -------
    Separation

    Raises
    ------
    InputError
        Wrong shapes, NaN/Inf in the stack (the message gives frame and pixel), an
        illuminant with zero, negative or non-finite parts, an unknown output name.
    DegenerateSceneError
        ``illuminant=None`` and the illuminant cannot be estimated from the scene.

    Notes
    -----
    K_D is estimated per pixel (Sec 3.4, EQ34, robust form): the mean direction of the
    samples farthest in angle from their frame's K_S seeds a mean-shift whose window is a few
    angular noise deviations wide (noise measured from the energy outside the dichromatic
    plane); it converges on the pure-diffuse samples. With a constant K_S the dichromatic plane
    is fixed first, as the plane through K_S closest to the samples (projected orthogonally to
    K_S every sample lies on one ray, whatever its specular part), and the mean-shift runs on
    the angle inside it; K_D is the mean of its final window. A tinted per-frame K_S becomes
    a constant one once each sample is divided by its frame's E_f, and runs the same way
    (as fast as a constant K_S; a fixed-body one uses a scalar 3-D mean-shift on the samples
    as given). The split per sample is the exact
    non-negative least-squares solution of ``m = g_D K_D + g_S K_S``. A pixel must see at
    least one sample free of specular reflection; where the highlight covers every frame
    (very rough surfaces) K_D is biased towards K_S.

    References
    ----------
    Y. Sato, *Object Shape and Reflectance Modeling from Color Image Sequence*, CMU-RI, 1997,
    Sec 3.2-3.4, EQ31-EQ36.
    """
    frames, sat_attr = as_stack(stack)
    if saturated is None:
        saturated = sat_attr
    f, h, w, _ = frames.shape
    if isinstance(outputs, str):
        outputs = (outputs,)
    unknown = [o for o in outputs if o not in _OUTPUTS]
    if unknown:
        raise InputError(f"outputs: unknown component(s) {unknown}; choose from {list(_OUTPUTS)}")
    d_buf = _output_buffer("diffuse_out", diffuse_out, "diffuse" in outputs, frames)
    s_buf = _output_buffer("specular_out", specular_out, "specular" in outputs, frames)
    if d_buf is not None and s_buf is not None and np.may_share_memory(d_buf, s_buf):
        raise InputError("specular_out: overlaps diffuse_out; give two separate arrays")
    mask_arr = as_mask(mask, (h, w))
    sat_arr = as_saturated(saturated, (f, h, w))
    try:
        min_angle_deg = float(min_angle_deg)
    except (TypeError, ValueError) as exc:
        raise InputError(f"min_angle_deg: expected a number, got {min_angle_deg!r}") from exc
    if not (0.0 <= min_angle_deg < 85.0):
        raise InputError(f"min_angle_deg: must be in [0, 85) degrees, got {min_angle_deg}")
    # "auto" only looks for clipping when the caller gave no per-sample mask.
    level = saturation_level(
        frames, None if (saturation == "auto" and sat_arr is not None) else saturation
    )
    if noise_floor is None:
        floor = default_noise_floor(frames, mask_arr)
    else:
        try:
            floor = float(noise_floor)
        except (TypeError, ValueError) as exc:
            raise InputError(f"noise_floor: expected a number, got {noise_floor!r}") from exc
        if not (math.isfinite(floor) and floor >= 0):
            raise InputError(f"noise_floor: must be finite and >= 0, got {noise_floor}")

    estimate = None
    if illuminant is None:
        estimate = estimate_illuminant(
            frames, mask_arr, sat_arr, noise_floor=floor, saturation=level
        )
        ks = np.ascontiguousarray(estimate.rgb, dtype=np.float32)
    else:
        ks = parse_illuminant(illuminant, frames=f)
    if per_frame_kd not in ("tinted", "fixed"):
        raise InputError(f"per_frame_kd: expected 'tinted' or 'fixed', got {per_frame_kd!r}")

    r = _kernel_call(
        _core.separate_stack,
        frames,
        ks,
        mask_arr,
        sat_arr,
        noise_floor=floor,
        min_angle_deg=min_angle_deg,
        min_valid=int(min_valid),
        max_residual=float(max_residual),
        saturation_level=level,
        want_diffuse="diffuse" in outputs,
        want_specular="specular" in outputs,
        diffuse_out=d_buf,
        specular_out=s_buf,
        per_frame_kd=per_frame_kd,
    )
    ks_rows = np.broadcast_to(ks / ks.sum(axis=-1, keepdims=True), (f, 3)).astype(np.float32)
    return Separation(
        diffuse=r["diffuse"],
        specular=r["specular"],
        kd=r["kd"],
        confidence=r["confidence"],
        angle_deg=np.degrees(r["angle_rad"]).astype(np.float32),
        residual=r["residual"],
        flags=r["flags"],
        illuminant=ks_rows,
        valid_count=r["valid_count"],
        noise_floor=floor,
        saturation_level=level,
        min_angle_deg=min_angle_deg,
        illuminant_estimate=estimate,
        per_frame_kd=per_frame_kd if ks.ndim == 2 else None,
    )
