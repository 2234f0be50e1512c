"""The indoor rig description (thesis Sec 3.5): ``rig.toml`` beside the frames.

A fixed camera looks at the object; a point light moves in a plane through the
viewing direction, optionally behind a spherical diffuser. The file::

    [light]
    angles_deg = [-70.0, -65.0, ...]   # one per frame, in frame order
    # or: start_deg = -70.0  and  step_deg = 5.0
    # or: a light_deg column in frames.csv
    illuminant = [1.0, 1.0, 1.0]       # optional: the light's colour (estimated when absent)
    plane = "xz"                       # optional: "xz" (default) or "yz"
    [camera]
    orthographic = true                # the default, as in the thesis
    # or: orthographic = false and fov_deg = 40.0 (pinhole, horizontal field of view)
    [input]                            # optional
    color = "linear"                   # transfer function of the frames: "auto", "linear",
                                       # "srgb" or a gamma number (see solargonio.io)
    [diffuser]                         # optional
    radius = 10.0                      # R
    distance = 5.0                     # H, from the point light to the diffuser's surface
    # or: sigma_deg = 3.0              # a measured angular width instead of R and H

A light angle ``a`` is the angle between the direction toward the camera and the
direction toward the light, positive toward the camera's +x (image right): in
the OpenCV camera frame the light direction is ``(sin a, 0, -cos a)``; with
``plane = "yz"`` it is ``(0, sin a, -cos a)`` (positive toward image down).

Reading a bad file raises `solargonio.errors.InputError` naming the file and field.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from solargonio.errors import InputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = ["Diffuser", "Rig", "load_rig", "parse_rig", "diffuser_profile"]

IMAGE_SUFFIXES = (".exr", ".png", ".tif", ".tiff", ".jpg", ".jpeg")

_KNOWN = {
    "light": {"angles_deg", "start_deg", "step_deg", "illuminant", "plane"},
    "camera": {"orthographic", "fov_deg"},
    "diffuser": {"radius", "distance", "sigma_deg"},
    "input": {"color"},
}


def diffuser_profile(phi: np.ndarray, radius: float, distance: float) -> np.ndarray:
    """EQ37: the diffuser's radiance toward the object at angle ``phi`` from its axis.

    ``L(phi) = [(R+H) cos(phi) - R] / [(R+H - R cos(phi))^2 + (R sin(phi))^2]^(3/2)``
    for ``|phi| < eps = acos(R / (R+H))``, zero outside (unnormalised, C = 1).

    Parameters
    ----------
    phi : array [rad]
        Angle seen from the object (at the diffuser's centre) from the direction
        of the point light.
    radius, distance : float
        R, the diffuser's radius, and H, the distance from the point light to
        the diffuser's surface (same length unit).
    """
    phi = np.asarray(phi, dtype=np.float64)
    r, d = float(radius), float(radius) + float(distance)
    num = d * np.cos(phi) - r
    den = ((d - r * np.cos(phi)) ** 2 + (r * np.sin(phi)) ** 2) ** 1.5
    out = num / den
    eps = math.acos(r / d)
    return np.where(np.abs(phi) < eps, np.maximum(out, 0.0), 0.0)


@dataclass(frozen=True)
class Diffuser:
    """A spherical light diffuser (EQ37) and the Gaussian widths derived from it.

    Attributes
    ----------
    radius, distance : float
        R and H (NaN when the width was given directly as ``sigma_deg``).
    epsilon_deg : float
        Maximum dispersion angle ``acos(R/(R+H))`` [degrees].
    sigma_e_deg : float
        The width used by the fits [degrees]: the standard deviation, along the
        light's plane, of the lit cap of the diffuser as seen from the object.
    sigma_e_profile_deg : float
        The thesis's number: standard deviation of the 1-D profile ``L(phi)``
        of EQ37 [degrees] (for comparison).
    sigma_e_gaussfit_deg : float
        Width of the least-squares Gaussian fitted to ``L(phi)`` [degrees]
        (the "very similar profile" of Sec 3.5; for comparison).
    diffuse_gain : float
        ``<cos phi>`` over the cap: the diffuse amplitude A1 equals
        ``K_D * diffuse_gain`` (unit source energy).

    Notes
    -----
    The diffuser is taken as Lambertian: its radiance toward the object is
    proportional to the irradiance of EQ37, a function of ``phi`` only, so the
    extended source is a rotationally symmetric cap of angular radius
    ``epsilon`` around the light's direction. Under convolution variances add
    exactly, so the width that enters ``B3`` is the second moment of the cap's
    in-plane marginal, ``sigma_e^2 = (1/2) int phi^2 L sin(phi) dphi / int L sin(phi) dphi``
    (small-angle marginal of an isotropic 2-D patch), integrated numerically
    on 20001 points. The 1-D profile moment the thesis quotes and a
    least-squares Gaussian fit are reported beside it; the fit is what the
    thesis calls the Gaussian approximation, the moment is what convolution
    needs.
    """

    radius: float
    distance: float
    epsilon_deg: float
    sigma_e_deg: float
    sigma_e_profile_deg: float
    sigma_e_gaussfit_deg: float
    diffuse_gain: float

    @classmethod
    def from_geometry(cls, radius: float, distance: float) -> Diffuser:
        """Widths of the diffuser of radius R at distance H (EQ37), numerically."""
        from scipy.optimize import curve_fit

        eps = math.acos(radius / (radius + distance))
        phi = np.linspace(-eps, eps, 20001)
        lum = diffuser_profile(phi, radius, distance)
        dphi = phi[1] - phi[0]
        norm_1d = lum.sum() * dphi
        sigma_profile = math.sqrt(float((phi**2 * lum).sum() * dphi / norm_1d))
        pos = phi >= 0
        p, lp = phi[pos], lum[pos]
        weight = lp * np.sin(p)  # solid angle of the ring at phi
        total = weight.sum()
        sigma_cap = math.sqrt(0.5 * float((p**2 * weight).sum() / total))
        gain = float((np.cos(p) * weight).sum() / total)
        try:
            (amp, sig), _ = curve_fit(
                lambda x, a, s: a * np.exp(-(x**2) / (2 * s * s)),
                phi,
                lum,
                p0=(lum.max(), sigma_profile),
            )
            sigma_fit = abs(float(sig))
        except RuntimeError:  # pragma: no cover - curve_fit did not converge
            sigma_fit = float("nan")
        return cls(
            radius=float(radius),
            distance=float(distance),
            epsilon_deg=math.degrees(eps),
            sigma_e_deg=math.degrees(sigma_cap),
            sigma_e_profile_deg=math.degrees(sigma_profile),
            sigma_e_gaussfit_deg=math.degrees(sigma_fit),
            diffuse_gain=gain,
        )

    @classmethod
    def from_width(cls, sigma_deg: float) -> Diffuser:
        """A diffuser described by a measured in-plane width [degrees]."""
        s = math.radians(sigma_deg)
        # Isotropic Gaussian patch: <cos phi> = E[cos x cos y] = exp(-s^2).
        return cls(
            radius=float("nan"),
            distance=float("nan"),
            epsilon_deg=float("nan"),
            sigma_e_deg=float(sigma_deg),
            sigma_e_profile_deg=float(sigma_deg),
            sigma_e_gaussfit_deg=float(sigma_deg),
            diffuse_gain=math.exp(-s * s),
        )


@dataclass(frozen=True)
class Rig:
    """A parsed rig description.

    Attributes
    ----------
    angles_deg : (F,) float64
        Light angle per frame [degrees], strictly monotonic.
    illuminant : (3,) float64 or None
        The light's colour, scaled to unit sum; None = estimate it.
    plane : str
        ``"xz"`` or ``"yz"``: the camera plane the light moves in.
    orthographic : bool
        True (the default, as the thesis): one view direction for all pixels.
    fov_deg : float or None
        Pinhole camera: horizontal field of view [degrees], principal point at
        the image centre; each pixel then has its own view direction.
    diffuser : Diffuser or None
    path : Path or None
        The rig.toml read (for messages).
    frame_files : list of Path
        The frames in order (from frames.csv when it lists them).
    color : str or float
        Transfer function of the frames ([input] color; default "auto").
    """

    angles_deg: np.ndarray
    illuminant: np.ndarray | None = None
    plane: str = "xz"
    orthographic: bool = True
    fov_deg: float | None = None
    diffuser: Diffuser | None = None
    path: Path | None = None
    frame_files: list[Path] = field(default_factory=list)
    color: str | float = "auto"

    @property
    def in_plane_axis(self) -> np.ndarray:
        """Unit camera-frame vector of positive angles ((1,0,0) for "xz")."""
        return np.array([1.0, 0.0, 0.0]) if self.plane == "xz" else np.array([0.0, 1.0, 0.0])

    @property
    def light_dirs(self) -> np.ndarray:
        """(F, 3) unit vectors toward the light, OpenCV camera frame."""
        a = np.radians(self.angles_deg)
        return np.sin(a)[:, None] * self.in_plane_axis + np.cos(a)[:, None] * np.array(
            [0.0, 0.0, -1.0]
        )

    def view_angles(self, height: int, width: int) -> np.ndarray | None:
        """(H, W) in-plane angle of each pixel's view direction [rad], or None (orthographic).

        The view direction toward the camera is ``(sin d, 0, -cos d)`` in the light's
        plane (same sign convention as the light angles); pixel centres at integer
        coordinates, principal point ``((W-1)/2, (H-1)/2)``, focal length
        ``(W/2) / tan(fov/2)`` [pixels].
        """
        if self.fov_deg is None:
            return None
        f = (width / 2) / math.tan(math.radians(self.fov_deg) / 2)
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        offset = (u - (width - 1) / 2) if self.plane == "xz" else (v - (height - 1) / 2)
        return -np.arctan(offset / f)

    def view_out_of_plane(self, height: int, width: int) -> np.ndarray | None:
        """(H, W) angle of each pixel's view direction out of the light's plane [rad], or None."""
        if self.fov_deg is None:
            return None
        f = (width / 2) / math.tan(math.radians(self.fov_deg) / 2)
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        du, dv = u - (width - 1) / 2, v - (height - 1) / 2
        across, along = (dv, du) if self.plane == "xz" else (du, dv)
        return np.arctan2(np.abs(across), np.hypot(f, along))

    def pinhole(self, height: int, width: int) -> tuple[float, float, float, float] | None:
        """(fx, fy, cx, cy) [pixels] of a pinhole rig, None when orthographic."""
        if self.fov_deg is None:
            return None
        f = (width / 2) / math.tan(math.radians(self.fov_deg) / 2)
        return (f, f, (width - 1) / 2, (height - 1) / 2)

    @property
    def sigma_e_rad(self) -> float:
        """The extended source's in-plane width [rad] (0 without a diffuser)."""
        return 0.0 if self.diffuser is None else math.radians(self.diffuser.sigma_e_deg)

    def to_dict(self) -> dict:
        """JSON-friendly summary (for report.json)."""
        d = {
            "angles_deg": [float(a) for a in self.angles_deg],
            "illuminant": None if self.illuminant is None else [float(x) for x in self.illuminant],
            "plane": self.plane,
            "orthographic": self.orthographic,
            "fov_deg": self.fov_deg,
            "diffuser": None,
            "path": None if self.path is None else str(self.path),
        }
        if self.diffuser is not None:
            d["diffuser"] = {k: float(v) for k, v in self.diffuser.__dict__.items()}
        return d


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _check_angles(angles: np.ndarray, where: str) -> None:
    if angles.size == 0:
        raise InputError(f"{where}: no light angles; give one per frame")
    if np.any(np.abs(angles) >= 180.0):
        raise InputError(f"{where}: light angles must lie in (-180, 180) degrees")
    if angles.size > 1:
        d = np.diff(angles)
        if not (np.all(d > 0) or np.all(d < 0)):
            bad = (
                int(np.nonzero(d <= 0)[0][0] + 1) if d[0] > 0 else int(np.nonzero(d >= 0)[0][0] + 1)
            )
            raise InputError(
                f"{where}: light angles must be strictly monotonic in frame order "
                f"(frame {bad}: {angles[bad]:g} after {angles[bad - 1]:g}); fix the order or the angles"
            )


def _frames_csv(folder: Path) -> tuple[list[Path], np.ndarray | None]:
    """Frame files and the optional light_deg column of FOLDER/frames.csv."""
    path = folder / "frames.csv"
    if not path.is_file():
        return [], None
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise InputError(f"{path}: unreadable CSV ({err}); rewrite it") from err
    if not rows:
        return [], None
    files: list[Path] = []
    if "file" in rows[0]:
        for i, row in enumerate(rows):
            name = (row.get("file") or "").strip()
            if not name:
                raise InputError(f"{path}: row {i + 2} has an empty 'file' field")
            cand = folder / name
            if not cand.is_file() and (folder / "frames" / name).is_file():
                cand = folder / "frames" / name
            if not cand.is_file():
                raise InputError(f"{path}: row {i + 2}: frame file {name!r} not found")
            files.append(cand)
    angles = None
    if "light_deg" in rows[0]:
        vals = []
        for i, row in enumerate(rows):
            try:
                vals.append(float(row["light_deg"]))
            except (TypeError, ValueError) as err:
                raise InputError(
                    f"{path}: row {i + 2}: light_deg {row.get('light_deg')!r} is not a number"
                ) from err
        angles = np.asarray(vals, dtype=np.float64)
        if not np.all(np.isfinite(angles)):
            raise InputError(f"{path}: light_deg must be finite")
    return files, angles


def _list_images(folder: Path) -> list[Path]:
    try:
        from solargonio.io import list_frames
    except ImportError:  # io not available: same rule (frames/ or top level, natural order)
        from natsort import natsorted

        base = folder / "frames" if (folder / "frames").is_dir() else folder
        return natsorted(
            (p for p in base.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
            key=lambda p: p.name,
        )
    return list(list_frames(folder))


def parse_rig(
    text: str,
    *,
    path: Path | str = "rig.toml",
    n_frames: int | None = None,
    csv_angles: np.ndarray | None = None,
    csv_path: Path | str = "frames.csv",
) -> Rig:
    """Parse and validate rig.toml text.

    Parameters
    ----------
    text : str
        The TOML text.
    path : path
        Name used in error messages.
    n_frames : int, optional
        Number of frames the angles must match.
    csv_angles : (F,) array, optional
        The light_deg column of frames.csv, used when [light] gives no angles.

    Raises
    ------
    InputError
        Malformed TOML, a missing or bad field, angles that are not strictly
        monotonic or do not match the frame count, R or H not positive.
    """
    path = Path(path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{path}: malformed TOML ({err}); fix the syntax") from err
    for section, value in doc.items():
        if section not in _KNOWN:
            raise InputError(
                f"{path}: unknown section [{section}] (known: light, camera, diffuser, input)"
            )
        if not isinstance(value, dict):
            raise InputError(f"{path}: {section} must be a [{section}] table")
        unknown = set(value) - _KNOWN[section]
        if unknown:
            raise InputError(
                f"{path}: unknown key(s) {sorted(unknown)} in [{section}] "
                f"(known: {', '.join(sorted(_KNOWN[section]))})"
            )
    light = doc.get("light", {})

    # Angles: exactly one source.
    has_list = "angles_deg" in light
    has_step = "start_deg" in light or "step_deg" in light
    if has_list and has_step:
        raise InputError(
            f"{path}: [light] give either angles_deg or start_deg + step_deg, not both"
        )
    if has_list:
        raw = light["angles_deg"]
        if not isinstance(raw, list):
            raise InputError(f"{path}: [light] angles_deg must be a list of numbers")
        angles = np.array(
            [_number(v, f"{path}: [light] angles_deg[{i}]") for i, v in enumerate(raw)]
        )
        where = f"{path}: [light] angles_deg"
    elif has_step:
        if "start_deg" not in light or "step_deg" not in light:
            raise InputError(f"{path}: [light] start_deg and step_deg go together; give both")
        start = _number(light["start_deg"], f"{path}: [light] start_deg")
        step = _number(light["step_deg"], f"{path}: [light] step_deg")
        if step == 0:
            raise InputError(f"{path}: [light] step_deg must not be 0")
        if n_frames is None:
            raise InputError(f"{path}: [light] start_deg + step_deg need the frame count")
        angles = start + step * np.arange(n_frames, dtype=np.float64)
        where = f"{path}: [light] start_deg + step_deg"
    elif csv_angles is not None:
        angles = np.asarray(csv_angles, dtype=np.float64)
        where = f"{csv_path}: light_deg"
    else:
        raise InputError(
            f"{path}: [light] has no light angles; give angles_deg, or start_deg + step_deg, "
            "or a light_deg column in frames.csv"
        )
    _check_angles(angles, where)
    if n_frames is not None and angles.size != n_frames:
        raise InputError(
            f"{where}: {angles.size} angles but {n_frames} frames; give one angle per frame"
        )

    illuminant = None
    if "illuminant" in light:
        raw = light["illuminant"]
        if not isinstance(raw, list) or len(raw) != 3:
            raise InputError(f"{path}: [light] illuminant must be [R, G, B]")
        rgb = np.array([_number(v, f"{path}: [light] illuminant[{i}]") for i, v in enumerate(raw)])
        if np.any(rgb < 0) or rgb.sum() <= 0:
            raise InputError(f"{path}: [light] illuminant must be non-negative and not all zero")
        illuminant = rgb / rgb.sum()

    plane = light.get("plane", "xz")
    if plane not in ("xz", "yz"):
        raise InputError(f'{path}: [light] plane must be "xz" or "yz", got {plane!r}')

    camera = doc.get("camera", {})
    ortho = camera.get("orthographic", True)
    if not isinstance(ortho, bool):
        raise InputError(f"{path}: [camera] orthographic must be true or false")
    fov = None
    if ortho and "fov_deg" in camera:
        raise InputError(
            f"{path}: [camera] fov_deg is for a pinhole camera; set orthographic = false or drop it"
        )
    if not ortho:
        if "fov_deg" not in camera:
            raise InputError(
                f"{path}: [camera] orthographic = false needs fov_deg (horizontal field of view)"
            )
        fov = _number(camera["fov_deg"], f"{path}: [camera] fov_deg")
        if not 0 < fov < 170:
            raise InputError(f"{path}: [camera] fov_deg must be in (0, 170) degrees, got {fov:g}")

    color: str | float = "auto"
    if "color" in doc.get("input", {}):
        raw = doc["input"]["color"]
        if isinstance(raw, str) and raw in ("auto", "linear", "srgb"):
            color = raw
        elif isinstance(raw, (int, float)) and not isinstance(raw, bool) and 0.2 <= raw <= 5:
            color = float(raw)
        else:
            raise InputError(
                f'{path}: [input] color must be "auto", "linear", "srgb" or a gamma '
                f"number in [0.2, 5], got {raw!r}"
            )

    diffuser = None
    if "diffuser" in doc:
        dif = doc["diffuser"]
        if "sigma_deg" in dif:
            if "radius" in dif or "distance" in dif:
                raise InputError(
                    f"{path}: [diffuser] give radius + distance or sigma_deg, not both"
                )
            sig = _number(dif["sigma_deg"], f"{path}: [diffuser] sigma_deg")
            if not 0 <= sig < 45:
                raise InputError(f"{path}: [diffuser] sigma_deg must be in [0, 45) degrees")
            diffuser = Diffuser.from_width(sig)
        else:
            for key in ("radius", "distance"):
                if key not in dif:
                    raise InputError(f"{path}: [diffuser] {key} is missing (R and H go together)")
            r = _number(dif["radius"], f"{path}: [diffuser] radius")
            h = _number(dif["distance"], f"{path}: [diffuser] distance")
            if r <= 0:
                raise InputError(f"{path}: [diffuser] radius must be > 0, got {r:g}")
            if h <= 0:
                raise InputError(f"{path}: [diffuser] distance must be > 0, got {h:g}")
            diffuser = Diffuser.from_geometry(r, h)

    return Rig(
        angles_deg=angles,
        illuminant=illuminant,
        plane=plane,
        orthographic=ortho,
        fov_deg=fov,
        diffuser=diffuser,
        path=path,
        color=color,
    )


def load_rig(folder: str | Path) -> Rig:
    """Read FOLDER/rig.toml, check it against the frames in FOLDER.

    The frames are those listed in FOLDER/frames.csv (column ``file``) or, without
    one, the images in FOLDER/frames/ (or FOLDER) in natural order.

    Raises
    ------
    InputError
        No folder, no rig.toml, no frames, or any problem `parse_rig` reports.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder; give the rig folder (frames + rig.toml)")
    rig_path = folder / "rig.toml"
    if not rig_path.is_file():
        raise InputError(
            f"{rig_path}: missing; describe the light angles in rig.toml (issue 6 format)"
        )
    try:
        text = rig_path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{rig_path}: unreadable ({err})") from err
    files, csv_angles = _frames_csv(folder)
    if not files:
        files = _list_images(folder)
    if not files:
        raise InputError(f"{folder}: no frames found (frames/ or images beside rig.toml)")
    rig = parse_rig(
        text,
        path=rig_path,
        n_frames=len(files),
        csv_angles=csv_angles,
        csv_path=folder / "frames.csv",
    )
    return dataclasses.replace(rig, frame_files=files)
