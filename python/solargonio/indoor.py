"""The indoor moving-light rig (thesis Chapter 3, Sec 3.5): shape and reflectance per pixel.

A fixed camera, a light moved in a plane through the viewing direction (optionally
behind a spherical diffuser, EQ37). Per pixel the colour sequence is separated into
its diffuse and specular components (goniochromatic space analysis, Sec 3.2-3.4,
`solargonio.separation`), and the two curves of EQ39 and EQ40 are fitted by
Levenberg-Marquardt in Rust (`solargonio._core.indoor_fit_separated`):

    diffuse   A1 cos(theta - A2)            A2 = normal angle phi
    specular  B1 exp(-(theta - B2)^2 / B3)   B2 = 2 phi,  B3 = 2 (2 sigma_alpha)^2 + 2 sigma_e^2

giving the in-plane normal angle (A2 and B2/2 combined by their variances), the
diffuse colour K_D, the specular strength K_S and the roughness sigma_alpha, with
uncertainties from the fits' covariances. The joint fit of both curves to the
unseparated intensity, the thesis's point of comparison, is run beside it
(`IndoorResult.joint`) and used for pixels that cannot be separated (K_D
parallel to K_S: grey objects under white light, metals).

What the data do and do not give (the thesis's 2-D limit)
---------------------------------------------------------
With the light in one plane, only the normal's component in that plane is
observed: a normal tilted out of the plane by psi gives the same curves with
A1 scaled by cos(psi). `normals` therefore holds the in-plane unit normal
``n = sin(phi) u + cos(phi) (0, 0, -1)`` (``u`` = (1, 0, 0) for a light in the
camera x-z plane) with the out-of-plane component set to 0 - an assumption,
exact for cylinders and prisms whose axes are perpendicular to the light's
plane - and K_D is really ``K_D cos(psi)``. The height map integrates these
normals with `solargonio.integrate`; along the light's plane it follows the
data, across it (zero slope by the assumption) it is the assumption.

Cameras: orthographic by default (the thesis). A pinhole rig ([camera] fov_deg)
gives each pixel its own view direction: the diffuse curve does not change, the
highlight moves to ``B2 = 2 phi - delta`` (delta = the pixel's in-plane view
angle) and theta_r = phi - delta; the view's out-of-plane angle psi lowers the
lobe's peak by ``exp(-(psi/2)^2 / (2 sigma_alpha^2))``, which K_S undoes. The
height map is then integrated with the pinhole model (relative depth units).

Separated vs joint (the thesis's comparison, bench/bench_indoor.py)
------------------------------------------------------------------
The thesis argues that separating first is more reliable; on synthetic
cylinders it is. Failures (no normal, or an error above 5 deg) at 0.5 % noise:
separated 0 % (shiny) and 0.1 % (matte), joint fit of the summed colour 1.7 %
and 14 % (3 % and 14 % with the naive single start), growing with noise. Where
the joint fit works its median error is about half the separated one
(separation spreads the sensor noise over two anti-correlated components), but
without colour it cannot tell a broad lobe near the diffuse peak from the
cosine, and it gives no K_D colour. Here the joint fit is the fallback where
separation is impossible (K_D parallel to K_S, coloured metals) and a per-pixel
model check.

Known limits: roughness under an extended source is biased low when the
source is much wider than the lobe (sigma_e = 15 deg, 2 sigma_alpha = 9 deg:
about -12 %), because the lit cap of EQ37 is not a Gaussian; normals and
materials are unaffected.

Units: K_D and K_S are in frame units (the radiance a surface facing the light
would show, EQ27's K_D,m and K_S of the summed colour), sigma_alpha in radians,
angles in degrees at this API.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from solargonio import _core
from solargonio.errors import DegenerateSceneError, InputError
from solargonio.progress import stage_bar
from solargonio.rig import Diffuser, Rig, load_rig

__all__ = [
    "IndoorResult",
    "IndoorFit",
    "run_indoor",
    "FLAG_BITS",
    "MATERIALS",
    "FLAG_SEPARATION_DEGENERATE",
    "FLAG_OUTSIDE",
]

#: Pixel was not separable (K_D parallel to K_S, or separation gave no result):
#: its fit is the joint fit of the unseparated intensity.
FLAG_SEPARATION_DEGENERATE = 512
#: Outside the object mask (never fitted).
FLAG_OUTSIDE = 1024

#: Flag bits of `IndoorFit.flags` (also written to report.json).
FLAG_BITS = {
    "no_data": int(_core.INDOOR_FLAG_NO_DATA),
    "dark": int(_core.INDOOR_FLAG_DARK),
    "diffuse_absent": int(_core.INDOOR_FLAG_DIFFUSE_ABSENT),
    "specular_absent": int(_core.INDOOR_FLAG_SPECULAR_ABSENT),
    "specular_out_of_range": int(_core.INDOOR_FLAG_SPECULAR_OUT_OF_RANGE),
    "saturated": int(_core.INDOOR_FLAG_SATURATED),
    "inconsistent": int(_core.INDOOR_FLAG_INCONSISTENT),
    "roughness_unresolved": int(_core.INDOOR_FLAG_ROUGHNESS_UNRESOLVED),
    "fit_failed": int(_core.INDOOR_FLAG_FIT_FAILED),
    "separation_degenerate": FLAG_SEPARATION_DEGENERATE,
    "outside": FLAG_OUTSIDE,
}

#: Material codes of `IndoorFit.material`: "dielectric" = both components seen;
#: "metal" = a highlight but no diffuse component; "matte" = no highlight seen
#: although an in-plane normal would show one inside the sweep (a normal tilted
#: out of the light's plane, e.g. on a sphere, also hides its highlight: the 2-D
#: limit); "unknown" = no answer, or the highlight would fall outside the sweep.
MATERIALS = {
    int(_core.INDOOR_MATERIAL_UNKNOWN): "unknown",
    int(_core.INDOOR_MATERIAL_DIELECTRIC): "dielectric",
    int(_core.INDOOR_MATERIAL_MATTE): "matte",
    int(_core.INDOOR_MATERIAL_METAL): "metal",
}

_FLAG_DESCRIPTIONS = {
    "no_data": "fewer than 3 usable frames (one frame, saturated or masked throughout)",
    "dark": "no significant signal: never lit; normal unknown",
    "diffuse_absent": "no significant diffuse component (metal, or only a highlight)",
    "specular_absent": "no significant specular component seen",
    "specular_out_of_range": "highlight at or beyond the ends of the light's sweep (B2 not used)",
    "saturated": "some frames excluded as saturated",
    "inconsistent": "A2 and B2/2 disagree beyond 4 sigma; uncertainty inflated",
    "roughness_unresolved": "lobe not wider than the source, or B3 ill-determined: sigma_alpha NaN",
    "fit_failed": "a Levenberg-Marquardt run hit its iteration cap",
    "separation_degenerate": "K_D parallel to K_S (or no separation): joint fit used",
    "outside": "outside the object mask",
}

_CHUNK = 4096  # pixels per kernel call (progress granularity)


@dataclass
class IndoorFit:
    """Per-pixel results of one fitting method (separated, or joint).

    Attributes
    ----------
    angle_deg, angle_std_deg : (H, W) float32
        In-plane normal angle phi from the view direction, positive toward the
        light's positive direction, and its standard deviation [degrees]; NaN unknown.
    normals : (H, W, 3) float32
        In-plane unit normals, OpenCV camera frame (out-of-plane component 0 by
        assumption, see the module notes); NaN unknown.
    kd, kd_std : (H, W, 3) float32
        Diffuse colour K_D,m [frame units] and its std; NaN where no diffuse.
    ks, ks_std : (H, W) float32
        Specular strength K_S (sum over the bands) [frame units] and its std.
    sigma_alpha, sigma_alpha_std : (H, W) float32
        Roughness [rad] and its std; NaN where unresolved or no specular.
    a1, a2_deg, b1, b2_deg, b3 : (H, W) float32
        The raw curve parameters of EQ39 and EQ40 (B3 in [rad^2]).
    material : (H, W) uint8
        Codes of `MATERIALS`.
    flags : (H, W) uint16
        Bits of `FLAG_BITS`.
    leak : (H, W) float32
        Multiple of the diffuse curve found in the separated specular component
        (a K_D estimate slightly toward K_S) and returned to A1 and K_D; 0 for
        the joint fit.
    """

    angle_deg: np.ndarray
    angle_std_deg: np.ndarray
    normals: np.ndarray
    kd: np.ndarray
    kd_std: np.ndarray
    ks: np.ndarray
    ks_std: np.ndarray
    sigma_alpha: np.ndarray
    sigma_alpha_std: np.ndarray
    a1: np.ndarray
    a2_deg: np.ndarray
    b1: np.ndarray
    b2_deg: np.ndarray
    b3: np.ndarray
    material: np.ndarray
    flags: np.ndarray
    leak: np.ndarray

    def summary(self) -> dict:
        """Counts per material and flag, median uncertainties (JSON-friendly)."""
        ok = np.isfinite(self.angle_deg)
        inside = (self.flags & FLAG_OUTSIDE) == 0
        return {
            "pixels_with_normal": int(ok.sum()),
            "materials": {
                name: int(((self.material == code) & inside).sum())
                for code, name in MATERIALS.items()
            },
            "flags": {
                name: int(((self.flags & bit) != 0).sum()) for name, bit in FLAG_BITS.items()
            },
            "median_angle_std_deg": _nanmedian(self.angle_std_deg),
            "median_sigma_alpha": _nanmedian(self.sigma_alpha),
        }


def _nanmedian(a: np.ndarray) -> float | None:
    a = np.asarray(a)
    a = a[np.isfinite(a)]
    return float(np.median(a)) if a.size else None


@dataclass
class IndoorResult:
    """Result of `run_indoor`.

    Attributes
    ----------
    fit : IndoorFit
        The separated fits (EQ39, EQ40): the answer.
    joint : IndoorFit or None
        The joint fit without separation (the thesis's comparison).
    height : (H, W) float32
        Height toward the camera [pixels] from ``fit.normals`` (see module
        notes); NaN where unknown.
    mask : (H, W) bool
        Pixels fitted.
    angles_deg : (F,) float64
        Light angles.
    illuminant : (3,) float64
        Light colour used for the separation (unit sum).
    illuminant_source : str
        ``"given"`` or ``"estimated"``.
    noise : float
        Estimated noise of the summed colour signal [frame units].
    rig : Rig or None
        The rig description (when read from a folder).
    frames, saturated, diffuse, specular
        The inputs and separated components (for plots; not saved).
    probes : list of dict
        Per probe pixel: position, curves and fitted parameters.
    timings : dict
        Seconds per stage.
    warnings : list of str
    """

    fit: IndoorFit
    joint: IndoorFit | None
    height: np.ndarray
    mask: np.ndarray
    angles_deg: np.ndarray
    illuminant: np.ndarray
    illuminant_source: str
    noise: float
    sigma_e_deg: float
    diffuse_gain: float
    rig: Rig | None
    frames: np.ndarray
    saturated: np.ndarray
    diffuse: np.ndarray
    specular: np.ndarray
    probes: list[dict] = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def normals(self) -> np.ndarray:
        """In-plane unit normals of the separated fit (H, W, 3), camera frame."""
        return self.fit.normals

    def report(self) -> dict:
        """The content of report.json."""
        rep = {
            "pipeline": "indoor (thesis Sec 3.5)",
            "frames": int(self.frames.shape[0]),
            "size": [int(self.frames.shape[2]), int(self.frames.shape[1])],
            "angles_deg": [float(a) for a in self.angles_deg],
            "illuminant": [float(x) for x in self.illuminant],
            "illuminant_source": self.illuminant_source,
            "noise_estimate": self.noise,
            "sigma_e_deg": self.sigma_e_deg,
            "diffuse_gain": self.diffuse_gain,
            "mask_pixels": int(self.mask.sum()),
            "separated": self.fit.summary(),
            "joint": None if self.joint is None else self.joint.summary(),
            "separated_vs_joint_median_abs_diff_deg": None,
            "height_pixels": int(np.isfinite(self.height).sum()),
            "flag_bits": {
                name: {"bit": bit, "meaning": _FLAG_DESCRIPTIONS[name]}
                for name, bit in FLAG_BITS.items()
            },
            "materials": {str(k): v for k, v in MATERIALS.items()},
            "units": {
                "angle": "degrees from the view direction, positive toward the light's + direction",
                "kd": "frame units per band (EQ27 K_D,m; the light's colour included)",
                "ks": "frame units, summed over bands (EQ27 K_S; colour = illuminant)",
                "sigma_alpha": "radians",
                "height": "orthographic: pixels toward the camera, per component mean zero; "
                "pinhole: reference depth (1) minus depth, shape up to scale",
            },
            "normals_out_of_plane": (
                "not observed: the light moves in one plane, so normals.exr holds the in-plane "
                "unit normal with the out-of-plane component set to 0 (the thesis's 2-D limit); "
                "height.exr follows the data along the light's plane only"
            ),
            "probes": [
                {k: v for k, v in p.items() if k in ("x", "y", "separated", "joint")}
                for p in self.probes
            ],
            "timings_s": self.timings,
            "warnings": self.warnings,
        }
        if self.rig is not None:
            rep["rig"] = self.rig.to_dict()
        if self.joint is not None:
            both = np.isfinite(self.fit.angle_deg) & np.isfinite(self.joint.angle_deg)
            if both.any():
                rep["separated_vs_joint_median_abs_diff_deg"] = float(
                    np.median(np.abs(self.fit.angle_deg[both] - self.joint.angle_deg[both]))
                )
        return rep

    def save(self, out: str | Path) -> Path:
        """Write the result directory atomically.

        Files: ``normals.exr`` (X, Y, Z camera frame), ``params.exr`` (KD.R, KD.G,
        KD.B, KS, sigma_alpha [rad], angle [deg], material, flags),
        ``uncertainty.exr`` (angle_std [deg], KD_std.R/G/B, KS_std,
        sigma_alpha_std), ``height.exr`` (Z [pixels]), ``joint.exr`` (joint fit:
        angle, KS, sigma_alpha, material, flags), ``report.json``, ``report.html``.
        """
        from solargonio._atomic import OutputDir
        from solargonio.io import write_exr

        out = Path(out)
        f = self.fit
        header = {"solargonio": "indoor", "frame": "OpenCV camera (x right, y down, z forward)"}
        with OutputDir(out) as stage:
            write_exr(stage / "normals.exr", f.normals, channels=["X", "Y", "Z"], header=header)
            write_exr(
                stage / "params.exr",
                {
                    "KD.R": f.kd[..., 0],
                    "KD.G": f.kd[..., 1],
                    "KD.B": f.kd[..., 2],
                    "KS": f.ks,
                    "sigma_alpha": f.sigma_alpha,
                    "angle": f.angle_deg,
                    "material": f.material.astype(np.uint32),
                    "flags": f.flags.astype(np.uint32),
                },
                header=header,
            )
            write_exr(
                stage / "uncertainty.exr",
                {
                    "angle_std": f.angle_std_deg,
                    "KD_std.R": f.kd_std[..., 0],
                    "KD_std.G": f.kd_std[..., 1],
                    "KD_std.B": f.kd_std[..., 2],
                    "KS_std": f.ks_std,
                    "sigma_alpha_std": f.sigma_alpha_std,
                },
                header=header,
            )
            write_exr(stage / "height.exr", self.height.astype(np.float32), channels=["Z"])
            if self.joint is not None:
                j = self.joint
                write_exr(
                    stage / "joint.exr",
                    {
                        "angle": j.angle_deg,
                        "angle_std": j.angle_std_deg,
                        "KS": j.ks,
                        "sigma_alpha": j.sigma_alpha,
                        "material": j.material.astype(np.uint32),
                        "flags": j.flags.astype(np.uint32),
                    },
                    header=header,
                )
            text = json.dumps(
                _clean_json(self.report()), indent=2, default=_json_default, allow_nan=False
            )
            (stage / "report.json").write_text(text + "\n", encoding="utf-8")
            build_html(self).save(stage / "report.html")
        return out


def _json_default(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)


def _clean_json(obj):
    """Replace non-finite floats by None (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: _clean_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean_json(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


# ----------------------------------------------------------------------------- helpers


def estimate_noise(signal: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Noise std of a (F, H, W) signal from second differences along the frames.

    For white noise of std s the second difference ``x[f-1] - 2 x[f] + x[f+1]``
    has std ``sqrt(6) s``; smooth reflectance curves contribute little when the
    light steps are small, and the median absolute deviation ignores the
    highlights' curvature. Pixels outside ``mask`` are ignored.
    """
    if signal.shape[0] < 3:
        return float("nan")
    d2 = signal[:-2] - 2.0 * signal[1:-1] + signal[2:]
    if mask is not None:
        d2 = d2[:, mask]
    d2 = d2[np.isfinite(d2)]
    if d2.size == 0:
        return float("nan")
    med = np.median(d2)
    return float(1.4826 * np.median(np.abs(d2 - med)) / math.sqrt(6.0))


def _parse_source(source, angles_deg, saturated, color):
    """Frames, saturation, angles and rig from a folder, an array or a scene object."""
    rig = None
    if isinstance(source, (str, Path)):
        from solargonio.io import read_stack

        rig = load_rig(source)
        stack = read_stack(rig.frame_files, color=rig.color if color is None else color)
        frames, sat = stack.frames, stack.saturated
        if angles_deg is not None:
            raise InputError(
                "angles_deg: the rig folder's rig.toml gives the angles; do not pass both"
            )
        angles = rig.angles_deg
    elif hasattr(source, "frames"):
        frames = np.asarray(source.frames)
        # A synthetic scene carries its rig: diffuser, light plane, camera.
        dif = getattr(source, "diffuser", None)
        fov = getattr(source, "fov_deg", None)
        params = getattr(source, "params", None) or {}
        plane = params.get("light_plane", "xz") if isinstance(params, dict) else "xz"
        rig = Rig(
            angles_deg=np.asarray(
                [] if source.light_angles_deg is None else source.light_angles_deg, float
            )
            if hasattr(source, "light_angles_deg")
            else np.zeros(0),
            diffuser=None if dif is None else Diffuser.from_geometry(*dif),
            plane=plane,
            orthographic=fov is None,
            fov_deg=fov,
        )
        sat = getattr(source, "saturated", None) if saturated is None else saturated
        angles = angles_deg if angles_deg is not None else getattr(source, "light_angles_deg", None)
    else:
        frames = np.asarray(source)
        sat = saturated
        angles = angles_deg
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise InputError(f"frames: expected (F, H, W, 3), got shape {frames.shape}")
    if angles is None:
        raise InputError("angles_deg: give the light angle of every frame [degrees]")
    angles = np.asarray(angles, dtype=np.float64).ravel()
    if angles.size != frames.shape[0]:
        raise InputError(f"angles_deg: {angles.size} angles for {frames.shape[0]} frames")
    if not np.all(np.isfinite(angles)):
        raise InputError("angles_deg: must be finite")
    if angles.size > 1:
        d = np.diff(angles)
        if not (np.all(d > 0) or np.all(d < 0)):
            raise InputError("angles_deg: must be strictly monotonic in frame order")
    frames = np.ascontiguousarray(frames, dtype=np.float32)
    if sat is None:
        sat = np.zeros(frames.shape[:3], dtype=bool)
    sat = np.ascontiguousarray(np.asarray(sat, dtype=bool))
    if sat.shape != frames.shape[:3]:
        raise InputError(f"saturated: expected shape {frames.shape[:3]}, got {sat.shape}")
    return frames, sat, angles, rig


def _run_kernel(kernel, theta, arrays, valid, sat, opts, desc, views=None):
    """Call a fit kernel on chunks of pixels with a progress bar; concatenate."""
    n = valid.shape[1]
    parts: list[dict] = []
    with stage_bar(desc, total=n, unit="px") as bar:
        for start in range(0, n, _CHUNK):
            sl = slice(start, min(n, start + _CHUNK))
            args = [np.ascontiguousarray(a[:, sl]) for a in arrays]
            extra = {} if views is None else {"view_angles": np.ascontiguousarray(views[sl])}
            parts.append(
                kernel(
                    theta,
                    *args,
                    np.ascontiguousarray(valid[:, sl]),
                    np.ascontiguousarray(sat[:, sl]),
                    **opts,
                    **extra,
                )
            )
            bar.update(sl.stop - sl.start)
    if not parts:
        return {}
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _to_maps(
    cols: dict,
    idx: np.ndarray,
    shape: tuple[int, int],
    kd_dir: np.ndarray,
    gain: float,
    axis: np.ndarray,
    extra_flags: np.ndarray | None = None,
) -> IndoorFit:
    """Scatter per-pixel kernel columns (N,) back into (H, W) maps."""
    h, w = shape

    def scatter(values, fill=np.nan, dtype=np.float32):
        out = np.full(h * w, fill, dtype=dtype)
        out[idx] = values
        return out.reshape(h, w)

    angle = cols["angle"]
    a1 = cols["a1"] / gain
    kd = np.full((h * w, 3), np.nan, np.float32)
    kd[idx] = a1[:, None] * kd_dir
    kd_std = np.full((h * w, 3), np.nan, np.float32)
    kd_std[idx] = (cols["a1_std"] / gain)[:, None] * kd_dir
    normals = np.full((h * w, 3), np.nan, np.float32)
    normals[idx] = np.sin(angle)[:, None] * axis + np.cos(angle)[:, None] * np.array(
        [0.0, 0.0, -1.0]
    )
    flags = scatter(cols["flags"].astype(np.uint16), FLAG_OUTSIDE, np.uint16)
    if extra_flags is not None:
        flags.reshape(-1)[idx] |= extra_flags
    return IndoorFit(
        angle_deg=scatter(np.degrees(angle)),
        angle_std_deg=scatter(np.degrees(cols["angle_std"])),
        normals=normals.reshape(h, w, 3),
        kd=kd.reshape(h, w, 3),
        kd_std=kd_std.reshape(h, w, 3),
        ks=scatter(cols["ks"]),
        ks_std=scatter(cols["ks_std"]),
        sigma_alpha=scatter(cols["sigma_alpha"]),
        sigma_alpha_std=scatter(cols["sigma_alpha_std"]),
        a1=scatter(cols["a1"]),
        a2_deg=scatter(np.degrees(cols["a2"])),
        b1=scatter(cols["b1"]),
        b2_deg=scatter(np.degrees(cols["b2"])),
        b3=scatter(cols["b3"]),
        material=scatter(cols["material"].astype(np.uint8), 0, np.uint8),
        flags=flags,
        leak=scatter(cols["leak"]),
    )


def _model_rms(theta, signal, valid, cols, *, joint: bool) -> np.ndarray:
    """RMS misfit (N,) of the fitted curves to the summed colour over valid frames."""
    t = theta[:, None]
    a1 = np.nan_to_num(cols["a1"])[None, :]
    phi = np.nan_to_num(cols["a2"])[None, :]
    d = a1 * np.clip(np.cos(t - phi), 0.0, None)
    b1 = np.nan_to_num(cols["b1"])[None, :]
    b2 = np.nan_to_num(cols["b2"])[None, :]
    b3 = np.where(np.isfinite(cols["b3"]), cols["b3"], 1.0)[None, :]
    pred = d + b1 * np.exp(-((t - b2) ** 2) / b3)
    r = np.where(valid, signal - pred, 0.0)
    n = np.maximum(valid.sum(axis=0), 1)
    out = np.sqrt((r**2).sum(axis=0) / n)
    if joint:
        out = np.where(np.isfinite(cols["angle"]), out, np.nan)
    return out


def _merge(sep_cols: dict, joint_cols: dict, use_joint: np.ndarray) -> dict:
    """Per-pixel choice between separated and joint columns."""
    return {k: np.where(use_joint, joint_cols[k], sep_cols[k]) for k in sep_cols}


# ----------------------------------------------------------------------------- pipeline


def run_indoor(
    source: Any,
    *,
    angles_deg: np.ndarray | None = None,
    illuminant: Any = None,
    mask: np.ndarray | None = None,
    saturated: np.ndarray | None = None,
    sigma_e_deg: float | None = None,
    diffuse_gain: float | None = None,
    probes: list[tuple[int, int]] | tuple = (),
    joint: bool = True,
    detect_sigma: float = 5.0,
    min_color_angle_deg: float = 3.0,
    terminator_margin_deg: float = 5.0,
    color: str | float | None = None,
) -> IndoorResult:
    """Shape and reflectance from an indoor moving-light sequence (Sec 3.5).

    Parameters
    ----------
    source : path, array (F, H, W, 3) or scene
        A rig folder (frames + rig.toml, see `solargonio.rig`), a float32 linear
        stack, or an object with ``.frames`` (``.saturated`` and
        ``.light_angles_deg`` are used when present, e.g. a
        `solargonio.synth.SyntheticScene`).
    angles_deg : (F,) array, optional
        Light angle per frame [degrees] (arrays only; a folder's rig.toml gives them).
    illuminant : (3,) array, optional
        The light's colour; default the rig file's, else estimated from the
        frames (`solargonio.illuminant.estimate_illuminant`, via `separate`).
    mask : (H, W) bool, optional
        Object pixels; default every pixel that is lit in some frame.
    saturated : (F, H, W) bool, optional
        Clipped samples (arrays only; read from the images otherwise).
    sigma_e_deg : float, optional
        Extended source width [degrees]; default the rig's diffuser (0 without).
    diffuse_gain : float, optional
        ``<cos>`` of the extended source (A1 = K_D * gain); default the rig's.
    probes : list of (x, y)
        Pixels whose curves go into the report (figs 28-32 of the thesis);
        default: up to three chosen automatically (one per material found).
    joint : bool
        Also run the joint fit without separation (always used for pixels
        that cannot be separated).
    detect_sigma : float
        Significance [standard deviations] for a component to count as present.
    min_color_angle_deg : float
        Pixels whose diffuse colour is within this angle of the illuminant's
        cannot be separated (K_D parallel to K_S) and use the joint fit.
    terminator_margin_deg : float
        Frames within this angle of the terminator are left out of the diffuse fit.
    color : str or float, optional
        Transfer function of the frames when reading a folder (`solargonio.io`);
        default the rig's [input] color, else "auto".

    Returns
    -------
    IndoorResult

    Raises
    ------
    InputError
        Bad rig folder, shapes or arguments.
    DegenerateSceneError
        The illuminant cannot be estimated (give it).
    """
    from solargonio.separation import separate

    timings: dict[str, float] = {}
    warnings: list[str] = []
    t0 = time.perf_counter()
    frames, sat, angles, rig = _parse_source(source, angles_deg, saturated, color)
    timings["read"] = time.perf_counter() - t0
    n_frames, h, w, _ = frames.shape
    for x, y in probes:  # checked before the work, not after it
        if not (0 <= x < w and 0 <= y < h):
            raise InputError(f"--probe {x},{y}: outside the {w}x{h} image")
    if detect_sigma <= 0:
        raise InputError("detect_sigma: must be > 0")

    if sigma_e_deg is None:
        sigma_e_deg = 0.0 if rig is None or rig.diffuser is None else rig.diffuser.sigma_e_deg
        if diffuse_gain is None and rig is not None and rig.diffuser is not None:
            diffuse_gain = rig.diffuser.diffuse_gain
    if not (math.isfinite(sigma_e_deg) and 0 <= sigma_e_deg < 45):
        raise InputError(f"sigma_e_deg: must be in [0, 45) degrees, got {sigma_e_deg}")
    if diffuse_gain is None:
        # Isotropic Gaussian patch of per-axis width s: <cos> = exp(-s^2).
        diffuse_gain = math.exp(-(math.radians(sigma_e_deg) ** 2))

    illuminant_source = "given"
    if illuminant is None and rig is not None and rig.illuminant is not None:
        illuminant = rig.illuminant
    if illuminant is not None:
        illuminant = np.asarray(illuminant, dtype=np.float64).ravel()
        if illuminant.size != 3 or not np.all(np.isfinite(illuminant)) or np.any(illuminant < 0):
            raise InputError("illuminant: expected three non-negative numbers R,G,B")
        if illuminant.sum() <= 0:
            raise InputError("illuminant: must not be all zero")
        illuminant = illuminant / illuminant.sum()
    else:
        illuminant_source = "estimated"

    total = frames.sum(axis=-1)  # (F, H, W) summed colour
    valid_px = ~sat & np.all(np.isfinite(frames), axis=-1)
    if mask is None:
        noise0 = estimate_noise(np.where(valid_px, total, np.nan))
        peak = np.nanmax(np.where(valid_px, total, np.nan), axis=0) if n_frames else None
        level = detect_sigma * (noise0 if math.isfinite(noise0) and noise0 > 0 else 0.0)
        mask = np.nan_to_num(peak, nan=0.0) > max(level, 1e-6)
        # A pixel saturated in every frame is still the object (flagged no data).
        mask |= sat.all(axis=0)
    else:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (h, w):
            raise InputError(f"mask: expected shape {(h, w)}, got {mask.shape}")
    if not mask.any():
        raise DegenerateSceneError(
            "no pixel is lit in any frame: check the exposure or give a mask"
        )

    t0 = time.perf_counter()
    sepn = separate(frames, illuminant=illuminant, mask=mask, saturated=sat)
    timings["separation"] = time.perf_counter() - t0
    illum = np.asarray(sepn.illuminant, dtype=np.float64)
    illum_mean = illum.reshape(-1, 3).mean(axis=0)
    illum_mean = illum_mean / illum_mean.sum()
    diffuse = np.asarray(sepn.diffuse, dtype=np.float32)
    specular = np.asarray(sepn.specular, dtype=np.float32)

    noise = estimate_noise(np.where(valid_px, total, np.nan), mask)
    if not (math.isfinite(noise) and noise > 0):
        noise = 1e-4 * float(np.nanmax(np.where(valid_px, total, np.nan)) or 1.0)
        warnings.append("noise could not be estimated from the frames; using 1e-4 of the peak")

    idx = np.flatnonzero(mask.reshape(-1))
    theta = np.radians(angles).astype(np.float64)
    gd = diffuse.sum(axis=-1).reshape(n_frames, -1)[:, idx]
    gs = specular.sum(axis=-1).reshape(n_frames, -1)[:, idx]
    gi = total.reshape(n_frames, -1)[:, idx].astype(np.float32)
    sat_f = sat.reshape(n_frames, -1)[:, idx]
    valid = valid_px.reshape(n_frames, -1)[:, idx] & np.isfinite(gd) & np.isfinite(gs)
    valid_joint = valid_px.reshape(n_frames, -1)[:, idx]

    # Pixels that cannot be separated: K_D (nearly) parallel to K_S or no K_D.
    kd_sep = np.asarray(sepn.kd, dtype=np.float64).reshape(-1, 3)[idx]
    kd_norm = np.linalg.norm(kd_sep, axis=1)
    cosang = (kd_sep @ illum_mean) / (np.maximum(kd_norm, 1e-30) * np.linalg.norm(illum_mean))
    color_angle = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    unseparable = ~np.isfinite(color_angle) | (color_angle < min_color_angle_deg) | (kd_norm <= 0)
    unseparable |= ~np.any(np.isfinite(gd) & np.isfinite(gs), axis=0)
    sep_flags = getattr(sepn, "flags", None)
    unsep_bit = getattr(sys.modules[type(sepn).__module__], "FLAG_UNSEPARATED", None)
    if sep_flags is not None and unsep_bit is not None:
        unseparable |= (np.asarray(sep_flags).reshape(-1)[idx] & int(unsep_bit)) != 0
    # Ill-conditioned separation (K_D nearly parallel to K_S): the components
    # come out large with opposite signs instead of adding up to the data.
    spread = np.nansum(np.abs(gd) + np.abs(gs), axis=0)
    unseparable |= spread > 1.5 * np.nansum(np.abs(gi), axis=0) + 10 * noise
    gd = np.where(np.isfinite(gd), gd, 0).astype(np.float32)
    gs = np.where(np.isfinite(gs), gs, 0).astype(np.float32)

    opts = {
        "sigma_e": math.radians(sigma_e_deg),
        "noise_floor": float(noise),
        "detect_sigma": float(detect_sigma),
        "terminator_margin": math.radians(terminator_margin_deg),
        "ks_gain_power": 2.0,
    }
    t0 = time.perf_counter()
    views = None if rig is None else rig.view_angles(h, w)
    if views is not None:
        views = np.ascontiguousarray(views.reshape(-1)[idx], dtype=np.float64)
    sep_cols = _run_kernel(
        _core.indoor_fit_separated,
        theta,
        [gd, gs],
        valid,
        sat_f,
        opts,
        "fitting EQ39/EQ40",
        views,
    )
    timings["fit_separated"] = time.perf_counter() - t0
    # The joint fit runs on every pixel: it is the comparison and the fallback.
    t0 = time.perf_counter()
    joint_cols = _run_kernel(
        _core.indoor_fit_joint, theta, [gi], valid_joint, sat_f, opts, "joint fit", views
    )
    timings["fit_joint"] = time.perf_counter() - t0
    # Model check on the summed colour: where the separated curves (EQ39 +
    # EQ40) explain the data far worse than the joint fit, the pixel is not
    # dichromatic with K_S = illuminant (a coloured metal: its "diffuse" is a
    # lobe) or was separated badly; the joint fit is used there.
    rms_sep = _model_rms(theta, gi, valid_joint, sep_cols, joint=False)
    rms_joint = _model_rms(theta, gi, valid_joint, joint_cols, joint=True)
    mismatch = np.isfinite(rms_joint) & (
        ~np.isfinite(rms_sep) | (rms_sep > np.maximum(2.0 * rms_joint, 3.0 * noise))
    )
    mismatch &= np.isfinite(joint_cols["angle"])
    unseparable |= mismatch
    kd_dir = np.where(
        (np.isfinite(kd_sep).all(axis=1) & (kd_sep.sum(axis=1) > 0))[:, None],
        kd_sep / np.where(kd_sep.sum(axis=1) > 0, kd_sep.sum(axis=1), 1.0)[:, None],
        illum_mean,
    )
    kd_dir[unseparable] = illum_mean
    axis = rig.in_plane_axis if rig is not None else np.array([1.0, 0.0, 0.0])
    extra = np.where(unseparable, FLAG_SEPARATION_DEGENERATE, 0).astype(np.uint16)
    cols = _merge(sep_cols, joint_cols, unseparable)
    psi = None if rig is None else rig.view_out_of_plane(h, w)
    if psi is not None:
        # Pinhole: a pixel's view leaves the light's plane by psi, which tilts the
        # half vector out of the plane by psi/2 and lowers the lobe's peak by
        # exp(-(psi/2)^2 / (2 sigma_alpha^2)) (EQ27); undo it where sigma_alpha is known.
        psi_px = psi.reshape(-1)[idx]
        for c in (sep_cols, joint_cols):
            sa = c["sigma_alpha"]
            gain = np.exp(psi_px**2 / (8.0 * sa**2))
            c["ks"] = c["ks"] * gain
            # sigma_alpha's uncertainty enters through d ln(gain) / d sigma_alpha.
            rel = np.hypot(
                c["ks_std"] / np.where(c["ks"] != 0, c["ks"] / gain, np.nan),
                psi_px**2 / (4.0 * sa**3) * c["sigma_alpha_std"],
            )
            c["ks_std"] = np.abs(c["ks"]) * rel
        cols = _merge(sep_cols, joint_cols, unseparable)
    fit = _to_maps(cols, idx, (h, w), kd_dir, diffuse_gain, axis, extra)
    joint_fit = None
    if joint:
        joint_fit = _to_maps(joint_cols, idx, (h, w), illum_mean[None, :], diffuse_gain, axis)
        # The joint fit sees no colour: its K_D is the summed colour along the
        # illuminant's direction only; keep the amplitude, drop the colour claim.
        joint_fit.kd[:] = np.nan
        joint_fit.kd_std[:] = np.nan

    t0 = time.perf_counter()
    height = np.full((h, w), np.nan, np.float32)
    good = np.isfinite(fit.angle_deg)
    if good.sum() >= 2:
        from solargonio.integrate import integrate

        wts = 1.0 / (np.nan_to_num(fit.angle_std_deg, nan=np.inf) ** 2 + 0.01)
        try:
            integ = integrate(
                fit.normals,
                mask=good,
                weights=np.where(good, wts, 0.0),
                camera=None if rig is None else rig.pinhole(h, w),
            )
            height = np.asarray(integ.height, dtype=np.float32)
        except DegenerateSceneError as err:
            warnings.append(f"height not integrated: {err}")
    timings["integrate"] = time.perf_counter() - t0

    result = IndoorResult(
        fit=fit,
        joint=joint_fit,
        height=height,
        mask=mask,
        angles_deg=angles,
        illuminant=illum_mean,
        illuminant_source=illuminant_source,
        noise=float(noise),
        sigma_e_deg=float(sigma_e_deg),
        diffuse_gain=float(diffuse_gain),
        rig=rig,
        frames=frames,
        saturated=sat,
        diffuse=diffuse,
        specular=specular,
        timings=timings,
        warnings=warnings,
    )
    result.probes = _probes(result, list(probes))
    return result


def _auto_probes(result: IndoorResult) -> list[tuple[int, int]]:
    """Up to three pixels: a shiny dielectric, a metal, a matte one (if present)."""
    f = result.fit
    picks = []
    for code in (1, 3, 2):
        sel = (f.material == code) & np.isfinite(f.angle_deg)
        if not sel.any():
            continue
        ys, xs = np.nonzero(sel)
        if code == 1:
            # The one with the strongest highlight relative to its uncertainty.
            score = np.nan_to_num(f.b1[ys, xs]) / (
                np.nan_to_num(f.angle_std_deg[ys, xs], nan=1e9) + 1e-3
            )
            k = int(np.argmax(score))
        else:
            k = len(ys) // 2
        picks.append((int(xs[k]), int(ys[k])))
    return picks


def _probes(result: IndoorResult, probes: list[tuple[int, int]]) -> list[dict]:
    h, w = result.mask.shape
    for x, y in probes:
        if not (0 <= x < w and 0 <= y < h):
            raise InputError(f"--probe {x},{y}: outside the {w}x{h} image")
    if not probes:
        probes = _auto_probes(result)
    out = []
    for x, y in probes:
        entry: dict = {"x": int(x), "y": int(y)}
        for name, fit in (("separated", result.fit), ("joint", result.joint)):
            if fit is None:
                continue
            entry[name] = _clean_json(
                {
                    "angle_deg": float(fit.angle_deg[y, x]),
                    "angle_std_deg": float(fit.angle_std_deg[y, x]),
                    "A1": float(fit.a1[y, x]),
                    "A2_deg": float(fit.a2_deg[y, x]),
                    "B1": float(fit.b1[y, x]),
                    "B2_deg": float(fit.b2_deg[y, x]),
                    "B3": float(fit.b3[y, x]),
                    "kd": [float(v) for v in fit.kd[y, x]],
                    "ks": float(fit.ks[y, x]),
                    "sigma_alpha": float(fit.sigma_alpha[y, x]),
                    "leak": float(fit.leak[y, x]),
                    "material": MATERIALS[int(fit.material[y, x])],
                    "flags": [n for n, b in FLAG_BITS.items() if fit.flags[y, x] & b],
                }
            )
        out.append(entry)
    return out


# ----------------------------------------------------------------------------- report.html


def _probe_curves(result: IndoorResult, x: int, y: int) -> dict:
    """Measured, separated and fitted curves of one pixel (for the plots)."""
    f = result.fit
    theta = result.angles_deg
    rgb = result.frames[:, y, x, :]
    ok = ~result.saturated[:, y, x]
    gd = result.diffuse[:, y, x, :].sum(-1)
    gs = result.specular[:, y, x, :].sum(-1)
    t = np.linspace(theta.min(), theta.max(), 400)
    tr = np.radians(t)
    fd = fs = None
    leak = float(np.nan_to_num(f.leak[y, x]))
    if np.isfinite(f.a1[y, x]):
        # As fitted to the separated diffuse: A1 before the leak went back into it.
        fd = f.a1[y, x] / (1 + leak) * np.clip(np.cos(tr - np.radians(f.a2_deg[y, x])), 0, None)
    if np.isfinite(f.b1[y, x]):
        fs = f.b1[y, x] * np.exp(-((tr - np.radians(f.b2_deg[y, x])) ** 2) / f.b3[y, x])
        if fd is not None:
            fs = fs + leak * fd
    fj = None
    if result.joint is not None and np.isfinite(result.joint.angle_deg[y, x]):
        j = result.joint
        phi = np.radians(j.angle_deg[y, x])
        lit = np.abs(tr - phi) < np.pi / 2
        fj = np.where(lit, np.nan_to_num(j.a1[y, x]) * np.cos(tr - phi), 0.0)
        if np.isfinite(j.b1[y, x]):
            fj = fj + j.b1[y, x] * np.exp(-((tr - 2 * phi) ** 2) / j.b3[y, x]) * lit
    return {
        "theta": theta,
        "rgb": rgb,
        "ok": ok,
        "gd": gd,
        "gs": gs,
        "t": t,
        "fd": fd,
        "fs": fs,
        "fj": fj,
    }


def build_html(result: IndoorResult):
    """The report page: summary, probe curves (thesis figs 28-32), needle and depth maps."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from solargonio.report import HtmlReport, needle_figure

    rep = HtmlReport("solargonio indoor: shape and reflectance from a moving light")
    summary = _clean_json(result.report())
    rep.heading("Inputs")
    rep.table(
        {
            "frames": summary["frames"],
            "size (W x H)": f"{summary['size'][0]} x {summary['size'][1]}",
            "light angles [deg]": f"{result.angles_deg[0]:g} .. {result.angles_deg[-1]:g}",
            "illuminant (unit sum)": ", ".join(f"{v:.4f}" for v in result.illuminant)
            + f" ({result.illuminant_source})",
            "extended source sigma_e [deg]": f"{result.sigma_e_deg:.3f}",
            "noise estimate [frame units, summed colour]": f"{result.noise:.3g}",
            "object pixels": summary["mask_pixels"],
        }
    )
    rep.heading("Results")
    sep = summary["separated"]
    rows = [
        {
            "method": "separated (EQ39, EQ40)",
            "normals": sep["pixels_with_normal"],
            **sep["materials"],
            "median angle std [deg]": sep["median_angle_std_deg"],
            "median sigma_alpha [rad]": sep["median_sigma_alpha"],
        }
    ]
    if summary["joint"] is not None:
        jo = summary["joint"]
        rows.append(
            {
                "method": "joint, no separation",
                "normals": jo["pixels_with_normal"],
                **jo["materials"],
                "median angle std [deg]": jo["median_angle_std_deg"],
                "median sigma_alpha [rad]": jo["median_sigma_alpha"],
            }
        )
    rep.table(rows)
    if summary["separated_vs_joint_median_abs_diff_deg"] is not None:
        rep.paragraph(
            "Median |separated - joint| normal angle: "
            f"{summary['separated_vs_joint_median_abs_diff_deg']:.3f} deg."
        )
    rep.paragraph(summary["normals_out_of_plane"])
    rep.table({k: v for k, v in sep["flags"].items()})
    for msg in result.warnings:
        rep.paragraph(msg, css_class="warn")

    for probe in result.probes:
        x, y = probe["x"], probe["y"]
        c = _probe_curves(result, x, y)
        rep.heading(f"Probe pixel x={x}, y={y}", level=3)
        fig = plt.figure(figsize=(15, 4))
        ax = fig.add_subplot(1, 3, 1, projection="3d")
        ax.plot(c["rgb"][:, 0], c["rgb"][:, 1], c["theta"], "k.-", ms=3, lw=0.6, label="measured")
        dsep = result.diffuse[:, y, x, :]
        ssep = result.specular[:, y, x, :]
        ax.plot(dsep[:, 0], dsep[:, 1], c["theta"], "-", color="tab:green", label="diffuse")
        ax.plot(ssep[:, 0], ssep[:, 1], c["theta"], "-", color="tab:orange", label="specular")
        ax.set_xlabel("R")
        ax.set_ylabel("G")
        ax.set_zlabel("theta [deg]")
        ax.set_title("goniochromatic space (blue omitted; figs 28, 30)")
        ax.legend(fontsize=7)
        ax3 = fig.add_subplot(1, 3, 3)
        ok3 = c["ok"]
        ax3.plot(c["rgb"][ok3, 0], c["rgb"][ok3, 1], "k.", ms=3, label="measured")
        ax3.plot(dsep[ok3, 0], dsep[ok3, 1], ".", ms=4, color="tab:green", label="diffuse")
        ax3.plot(ssep[ok3, 0], ssep[ok3, 1], ".", ms=4, color="tab:orange", label="specular")
        ax3.set_xlabel("R")
        ax3.set_ylabel("G")
        ax3.set_title("reflection planes seen along theta (fig 31)")
        ax3.legend(fontsize=7)
        ax2 = fig.add_subplot(1, 3, 2)
        ok = c["ok"]
        ax2.plot(
            c["theta"][ok], c["gd"][ok], "o", ms=3, color="tab:green", label="diffuse (separated)"
        )
        ax2.plot(
            c["theta"][ok], c["gs"][ok], "s", ms=3, color="tab:orange", label="specular (separated)"
        )
        tot = c["rgb"].sum(-1)
        ax2.plot(c["theta"], tot, ".", ms=2, color="0.5", label="measured (R+G+B)")
        if (~ok).any():
            ax2.plot(c["theta"][~ok], tot[~ok], "x", color="red", label="saturated (excluded)")
        if c["fd"] is not None:
            ax2.plot(c["t"], c["fd"], "-", color="darkgreen", label="EQ39 fit")
        if c["fs"] is not None:
            ax2.plot(c["t"], c["fs"], "-", color="darkorange", label="EQ40 fit (+ leak)")
        if c["fj"] is not None:
            ax2.plot(c["t"], c["fj"], "--", color="0.3", lw=0.8, label="joint fit")
        ax2.set_xlabel("light angle theta [deg]")
        ax2.set_ylabel("intensity [frame units, summed colour]")
        ax2.set_title("decomposed components and fits (figs 29, 32)")
        ax2.legend(fontsize=7)
        fig.tight_layout()
        rep.figure(
            fig,
            caption=f"pixel ({x}, {y}): measured colours in the goniochromatic space (R, G, theta) "
            "and the separated components with the fitted EQ39/EQ40 curves",
        )
        rep.table(probe.get("separated", {}))

    rep.heading("Needle map and depth map (figs 41, 42)")
    shade = np.nanmax(result.frames.sum(-1), axis=0)
    shade = shade / (np.nanmax(shade) or 1.0)
    rep.figure(needle_figure(result.fit.normals, background=shade), caption="needle map")
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    im = axes[0].imshow(result.height, cmap="viridis")
    fig.colorbar(im, ax=axes[0], label="height [pixels]")
    axes[0].set_title("depth map (height toward the camera)")
    im = axes[1].imshow(result.fit.angle_std_deg, cmap="magma")
    fig.colorbar(im, ax=axes[1], label="[deg]")
    axes[1].set_title("normal angle uncertainty")
    for a in axes:
        a.set_axis_off()
    fig.tight_layout()
    rep.figure(fig, caption="depth map and uncertainty")

    rep.heading("Reflectance maps")
    f = result.fit
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.6))
    kd = np.nan_to_num(f.kd)
    axes[0].imshow(np.clip(kd / (np.percentile(kd, 99.5) or 1.0), 0, 1))
    axes[0].set_title("K_D (diffuse colour)")
    im = axes[1].imshow(f.ks, cmap="gray")
    fig.colorbar(im, ax=axes[1])
    axes[1].set_title("K_S")
    im = axes[2].imshow(f.sigma_alpha, cmap="viridis")
    fig.colorbar(im, ax=axes[2])
    axes[2].set_title("sigma_alpha [rad]")
    im = axes[3].imshow(f.material, cmap="tab10", vmin=0, vmax=9, interpolation="nearest")
    axes[3].set_title("material: 0 unknown 1 dielectric 2 matte 3 metal")
    for a in axes:
        a.set_axis_off()
    fig.tight_layout()
    rep.figure(fig, caption="K_D, K_S, roughness, material")
    rep.heading("report.json", level=3)
    rep.json_block({k: v for k, v in summary.items() if k not in ("angles_deg",)})
    return rep
