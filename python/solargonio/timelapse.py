"""Timelapse folders: frames, capture times, site, camera and exposure, read into one object.

`load_timelapse` reads a folder following the timelapse folder contract
(issue 3) and returns a `Timelapse`: the decoded stack (through
`solargonio.io`), tz-aware capture times, the sun's direction per frame in ENU
and in the camera frame, the camera, the site, relative exposures, per-frame
metadata, warnings and the frames it skipped.

The folder contract
-------------------
Images in ``frames/`` or at the folder's top level, natural order
(`solargonio.io.list_frames`), and optionally:

``scene.toml`` (TOML; unknown keys in the tables below are an error, other
tables are left to other tools)::

    [site]                  # optional when the frames carry location metadata
    latitude = 40.4406      # degrees north
    longitude = -79.9959    # degrees east
    altitude = 250.0        # metres
    pressure_pa = 98400     # optional, for refraction (default: standard atmosphere at altitude)
    temperature_c = 12.0    # optional, for refraction
    [camera]
    fov_deg = 40.0          # horizontal field of view; or fx, fy, cx, cy [pixels]; or orthographic = true
                            # (none of these: the EXIF focal length of the first frame is used)
    distortion = [-0.28, 0.09, 0.0, 0.0, 0.0]   # optional, OpenCV k1, k2, p1, p2[, k3]
    azimuth_deg = 0.0       # optical axis, clockwise from true north
    elevation_deg = -4.1    # optical axis above the horizon
    roll_deg = 0.0
    # or: look_at = { latitude = ..., longitude = ..., altitude = ... }
    [input]
    color = "linear"        # or "srgb", or a gamma value (default "auto": from the files)
    saturation = 0.98       # optional clip level [linear frame units]
    utc_offset = "+02:00"   # optional: offset or IANA zone for timestamps without one;
                            # a zone name also sets the zone local times are shown in

``frames.csv`` with a header row and columns ``file,time`` (ISO 8601 with
offset) and optionally ``exposure_s``; ``file`` is relative to the folder or to
``frames/``.

Where each quantity comes from (first source that has it wins; later sources
that disagree are reported in ``warnings``):

* time: frames.csv; OpenEXR ``capDate`` + ``utcOffset`` (OpenEXR's convention:
  UTC = local + utcOffset [s]); EXIF ``DateTimeOriginal`` +
  ``OffsetTimeOriginal`` (+ ``SubSecTimeOriginal``); the ``filename_pattern``.
* site: scene.toml [site]; OpenEXR ``latitude``/``longitude``/``altitude``; EXIF GPS.
* exposure: exposure time from frames.csv ``exposure_s``, EXR ``expTime`` or
  EXIF ``ExposureTime``; f-number from EXR ``aperture`` or EXIF ``FNumber``;
  ISO from EXR ``isoSpeed`` or EXIF ``ISOSpeedRatings``. A factor missing from
  every frame is taken as constant (noted); missing from some frames only is an
  error. Relative exposure ``t * ISO / N^2``, over the first kept frame's.

Frames with the sun below ``min_sun_elevation_deg`` are skipped (their pixels
are not read) and listed in ``skipped``.
"""

from __future__ import annotations

import csv
import datetime as _dt
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from solargonio.camera import Camera
from solargonio.errors import InputError
from solargonio.geo import Site, look_at
from solargonio.sun import (
    SunPathGeometry,
    SunPosition,
    parse_utc_offset,
    sun_path_geometry,
    sun_position,
)

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

__all__ = ["Timelapse", "FrameMetadata", "load_timelapse", "read_frame_metadata"]

_EXR_MAGIC = b"\x76\x2f\x31\x01"

# EXIF tag numbers (EXIF 2.32): IFD pointers, Exif IFD, GPS IFD.
_EXIF_IFD, _GPS_IFD = 0x8769, 0x8825
_TAG = {
    "DateTimeOriginal": 0x9003,
    "OffsetTimeOriginal": 0x9011,
    "SubSecTimeOriginal": 0x9291,
    "ExposureTime": 0x829A,
    "FNumber": 0x829D,
    "ISOSpeedRatings": 0x8827,
    "ExposureProgram": 0x8822,
    "ExposureMode": 0xA402,
    "WhiteBalance": 0xA403,
    "LightSource": 0x9208,
    "FocalLength": 0x920A,
    "FocalLengthIn35mmFilm": 0xA405,
    "FocalPlaneXResolution": 0xA20E,
    "FocalPlaneResolutionUnit": 0xA210,
    "PixelXDimension": 0xA002,
}
# FocalPlaneResolutionUnit -> millimetres per unit (EXIF 2.32: 2 inch, 3 cm; 4 mm, 5 um
# are common extensions).
_FOCAL_PLANE_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
# Diagonal of the 36 x 24 mm frame that "35 mm equivalent" focal lengths refer to.
_FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)
_IFD0 = {"Make": 0x010F, "Model": 0x0110, "Orientation": 0x0112}
_GPS = {
    "GPSLatitudeRef": 1,
    "GPSLatitude": 2,
    "GPSLongitudeRef": 3,
    "GPSLongitude": 4,
    "GPSAltitudeRef": 5,
    "GPSAltitude": 6,
}
_WHITE_BALANCE = {0: "auto", 1: "manual"}
_EXPOSURE_MODE = {0: "auto", 1: "manual", 2: "auto bracket"}
_EXPOSURE_PROGRAM = {0: "not defined", 1: "manual", 2: "normal program", 3: "aperture priority",
                     4: "shutter priority", 5: "creative", 6: "action", 7: "portrait",
                     8: "landscape"}  # fmt: skip

# Positions within this distance [m] count as one site.
_SITE_SPREAD_M = 100.0
# Time sources agreeing within this [s] are not reported as conflicting
# (EXIF stores whole seconds unless SubSecTimeOriginal is present).
_TIME_TOLERANCE_S = 1.0


# ----------------------------------------------------------------------------- results


@dataclass(frozen=True)
class FrameMetadata:
    """What one frame's files said about it (one entry per frame found)."""

    path: Path
    """The image file."""
    time: _dt.datetime | None
    """Capture time (tz-aware) chosen by the source order, or None."""
    time_source: str | None
    """Where it came from: ``frames.csv``, ``EXR capDate``, ``EXIF DateTimeOriginal``
    or ``filename pattern``."""
    times_by_source: dict = field(default_factory=dict)
    """Every time found, by source (tz-aware datetimes)."""
    exposure_time_s: float | None = None
    """Exposure time [s] and below its source."""
    exposure_time_source: str | None = None
    f_number: float | None = None
    """Aperture f-number N."""
    f_number_source: str | None = None
    iso: float | None = None
    """ISO speed."""
    iso_source: str | None = None
    white_balance: str | None = None
    """EXIF WhiteBalance ("auto"/"manual"), or EXR whiteBalance/adoptedNeutral text."""
    light_source: int | None = None
    """EXIF LightSource code (white-balance preset)."""
    exposure_mode: str | None = None
    """EXIF ExposureMode ("auto", "manual", "auto bracket")."""
    exposure_program: str | None = None
    """EXIF ExposureProgram."""
    orientation: int | None = None
    """EXIF Orientation (1 = as stored; solargonio never rotates pixels)."""
    site: tuple | None = None
    """(lat [deg], lon [deg], alt [m] or None) from EXR attributes or EXIF GPS."""
    site_source: str | None = None
    camera_model: str | None = None
    """EXIF Make + Model, or EXR owner/comments when present."""
    focal_length_mm: float | None = None
    """EXIF FocalLength [mm]."""
    focal_length_35mm: float | None = None
    """EXIF FocalLengthIn35mmFilm [mm]."""
    focal_plane_px_per_mm: float | None = None
    """EXIF FocalPlaneXResolution in pixels per mm (of ``pixel_x_dimension`` wide images)."""
    pixel_x_dimension: int | None = None
    """EXIF PixelXDimension [pixels]."""
    problems: dict = field(default_factory=dict)
    """Time sources that were present but unusable (source -> message), when
    another source gave the time."""

    def to_dict(self) -> dict:
        """JSON-ready view (times as ISO 8601 strings)."""
        out = {}
        for key, value in self.__dict__.items():
            if isinstance(value, Path):
                value = str(value)
            elif isinstance(value, _dt.datetime):
                value = value.isoformat()
            elif key == "times_by_source":
                value = {k: v.isoformat() for k, v in value.items()}
            out[key] = value
        return out


@dataclass
class Timelapse:
    """A timelapse read from a folder: frames, times, sun, camera, site, exposure.

    F is the number of frames kept (the sun above the minimum elevation), in
    time order.
    """

    folder: Path
    """The folder read."""
    frames: np.ndarray | None
    """(F, H, W, 3) float32 linear radiance, divided by ``exposure`` when
    normalised (then in units of the first kept frame's exposure); None when
    loaded with ``pixels=False``."""
    saturated: np.ndarray | None
    """(F, H, W) bool: samples clipped at the sensor's level (from `solargonio.io`)."""
    image_shape: tuple
    """(H, W) of the frames [pixels]."""
    times: list
    """F tz-aware datetimes (in the source's offset, or the scene's zone)."""
    times_utc: np.ndarray
    """(F,) datetime64[us] UTC."""
    sun: SunPosition
    """Sun position per frame (azimuth, elevation, declination ...)."""
    sun_enu: np.ndarray
    """(F, 3) unit vectors toward the sun, ENU."""
    sun_cam: np.ndarray
    """(F, 3) unit vectors toward the sun, camera frame (NaN without a camera)."""
    exposure: np.ndarray
    """(F,) relative exposure t ISO / N^2 over the first kept frame's (ones when unknown)."""
    exposure_normalized: bool
    """Whether ``frames`` were divided by ``exposure``."""
    camera: Camera | None
    """The camera (None only with ``require_camera=False`` and no [camera])."""
    site: Site
    """The site (latitude, longitude, altitude); unpacks as a tuple."""
    site_source: str
    """Where the site came from."""
    paths: list
    """(F,) the frame files kept, in time order."""
    metadata: list
    """(F,) `FrameMetadata` of the kept frames."""
    path_geometry: SunPathGeometry | None
    """Sun-path plane, offset and conditioning of the kept frames' sun
    directions (camera frame when there is a camera, else ENU); None for F < 3."""
    color: str | float
    """The colour encoding asked of the reader (``"auto"`` = from the files)."""
    color_encodings: list = field(default_factory=list)
    """Transfer curve decoded per frame."""
    warnings: list = field(default_factory=list)
    """Things to check (conflicting sources, white-balance or exposure-mode changes ...)."""
    notes: list = field(default_factory=list)
    """Informational remarks (assumptions made)."""
    skipped: list = field(default_factory=list)
    """(path, reason) for frames not used."""
    skipped_metadata: list = field(default_factory=list)
    """`FrameMetadata` of the skipped frames (same order as ``skipped``)."""
    scene_config: dict = field(default_factory=dict)
    """scene.toml as parsed (empty when absent)."""

    def __len__(self) -> int:
        return len(self.paths)

    @property
    def sun_azimuth_deg(self) -> np.ndarray:
        """(F,) sun azimuth [deg], clockwise from true north."""
        return self.sun.azimuth_deg

    @property
    def sun_elevation_deg(self) -> np.ndarray:
        """(F,) sun elevation [deg] (apparent, refraction included)."""
        return self.sun.elevation_deg

    @property
    def sun_pixels(self) -> np.ndarray:
        """(F, 2) where the sun's direction projects in the image [px] (NaN when
        behind the camera or without a pinhole camera); may lie outside the frame."""
        if self.camera is None:
            return np.full((len(self), 2), np.nan)
        return self.camera.project_direction(self.sun_enu)


# ----------------------------------------------------------------------------- scene.toml

_SITE_KEYS = {"latitude", "longitude", "altitude", "pressure_pa", "temperature_c"}
_INPUT_KEYS = {"color", "saturation", "utc_offset"}


def _read_scene(path: Path) -> dict:
    if not path.exists():
        return {}
    try:
        with open(path, "rb") as fh:
            config = tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{path}: not valid TOML ({err}); fix the file") from None
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err.strerror})") from None
    for table, keys in (("site", _SITE_KEYS), ("input", _INPUT_KEYS)):
        if table in config:
            if not isinstance(config[table], dict):
                raise InputError(f"{path}: [{table}] must be a table")
            unknown = sorted(set(config[table]) - keys)
            if unknown:
                raise InputError(
                    f"{path}: [{table}] has unknown key(s) {', '.join(unknown)}; "
                    f"known: {', '.join(sorted(keys))}"
                )
    if "camera" in config and not isinstance(config["camera"], dict):
        raise InputError(f"{path}: [camera] must be a table")
    return config


def _number(table: dict, key: str, where: str, default=None):
    if key not in table:
        return default
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{where} {key} = {value!r} must be a finite number")
    return float(value)


# ----------------------------------------------------------------------------- frames.csv


def _read_frames_csv(path: Path, folder: Path, tz) -> dict:
    """{resolved frame path: (time | None, exposure_s | None)} from frames.csv."""
    if not path.exists():
        return {}
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot read ({err})") from None
    reader = csv.DictReader(text.splitlines())
    fields = [f.strip() for f in (reader.fieldnames or [])]
    reader.fieldnames = fields
    for needed in ("file", "time"):
        if needed not in fields:
            raise InputError(
                f"{path}: missing column '{needed}'; the header must be file,time[,exposure_s]"
            )
    rows = {}
    frames_dir = folder / "frames"
    for line, row in enumerate(reader, start=2):
        name = (row.get("file") or "").strip()
        if not name:
            raise InputError(f"{path}: line {line}: empty 'file'")
        candidates = [folder / name, frames_dir / name]
        target = next((c for c in candidates if c.is_file()), None)
        if target is None:
            raise InputError(f"{path}: line {line}: file {name!r} not found in {folder}")
        stamp = (row.get("time") or "").strip()
        when = None
        if stamp:
            when = _parse_iso(stamp, tz, f"{path}: line {line}: time")
        exposure = None
        raw = (row.get("exposure_s") or "").strip()
        if raw:
            try:
                exposure = float(raw)
            except ValueError:
                exposure = float("nan")
            if not (math.isfinite(exposure) and exposure > 0):
                raise InputError(
                    f"{path}: line {line}: exposure_s {raw!r} must be a positive number of seconds"
                )
        key = target.resolve()
        if key in rows:
            raise InputError(f"{path}: line {line}: {name!r} listed twice")
        rows[key] = (when, exposure)
    return rows


def _parse_iso(stamp: str, tz, what: str) -> _dt.datetime:
    text = stamp.strip()
    if text.endswith(("Z", "z")):
        text = text[:-1] + "+00:00"
    try:
        when = _dt.datetime.fromisoformat(text)
    except ValueError:
        raise InputError(
            f"{what} {stamp!r} is not ISO 8601; write e.g. 2026-06-21T12:00:00+02:00"
        ) from None
    return _aware(when, tz, what)


def _aware(when: _dt.datetime, tz, what: str) -> _dt.datetime:
    if when.tzinfo is not None and when.utcoffset() is not None:
        return when
    if tz is None:
        raise InputError(
            f"{what} {when.isoformat()} has no UTC offset; add one, or give the offset "
            "(scene.toml [input] utc_offset, or --utc-offset)"
        )
    from solargonio.sun import _localize

    return _localize(when, tz)


# ----------------------------------------------------------------------------- EXR header


def _is_exr(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            return fh.read(4) == _EXR_MAGIC
    except OSError:
        return False


def _exr_header(path: Path) -> dict:
    import OpenEXR

    try:
        with OpenEXR.File(str(path), header_only=True) as exr:
            return dict(exr.header())
    except Exception as err:  # the binding raises RuntimeError / ValueError
        raise InputError(
            f"{path}: cannot read the OpenEXR header ({err}); re-export the frame"
        ) from None


def _exr_float(header: dict, key: str, path: Path) -> float | None:
    if key not in header:
        return None
    value = header[key]
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{path}: EXR attribute {key} = {value!r} is not a number") from None
    if not math.isfinite(out):
        raise InputError(f"{path}: EXR attribute {key} = {value!r} is not finite")
    return out


def _exif_datetime(text: str, what: str) -> _dt.datetime:
    """'YYYY:MM:DD HH:MM:SS' (EXIF / OpenEXR capDate) -> naive datetime."""
    clean = str(text).strip().rstrip("\x00").strip()
    try:
        return _dt.datetime.strptime(clean, "%Y:%m:%d %H:%M:%S")
    except ValueError:
        raise InputError(f"{what} {text!r} is malformed; expected 'YYYY:MM:DD HH:MM:SS'") from None


# ----------------------------------------------------------------------------- EXIF


def _exif_tags(path: Path) -> tuple[dict, dict, dict]:
    """(IFD0, Exif IFD, GPS IFD) tag dicts via Pillow; empty when the file has none."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            exif = im.getexif()
            return dict(exif), dict(exif.get_ifd(_EXIF_IFD)), dict(exif.get_ifd(_GPS_IFD))
    except UnidentifiedImageError:
        return {}, {}, {}
    except Exception as err:  # corrupt EXIF block
        raise InputError(f"{path}: cannot read EXIF metadata ({err})") from None


def _exif_text(value) -> str:
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    return str(value).strip().rstrip("\x00").strip()


def _exif_number(value, what: str) -> float:
    if isinstance(value, (tuple, list)):
        if not value:
            raise InputError(f"{what} is empty")
        value = value[0]
    try:
        out = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        raise InputError(f"{what} = {value!r} is not a number") from None
    if not math.isfinite(out):
        raise InputError(f"{what} = {value!r} is not finite (zero denominator?)")
    return out


def _exif_int(value) -> int | None:
    if isinstance(value, bytes):
        return value[0] if value else None
    if isinstance(value, (tuple, list)):
        value = value[0] if value else None
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


def _gps_coordinate(gps: dict, key: str, ref_key: str, negative: str, path: Path) -> float | None:
    if _GPS[key] not in gps:
        return None
    what = f"{path}: EXIF {key}"
    value = gps[_GPS[key]]
    if not isinstance(value, (tuple, list)) or len(value) != 3:
        raise InputError(f"{what} = {value!r} must be three rationals (degrees, minutes, seconds)")
    deg, minutes, seconds = (_exif_number(v, what) for v in value)
    if _GPS[ref_key] not in gps:
        raise InputError(f"{path}: EXIF {key} without {ref_key} (hemisphere); fix the GPS tags")
    ref = _exif_text(gps[_GPS[ref_key]]).upper()
    if ref not in ("N", "S", "E", "W"):
        raise InputError(f"{path}: EXIF {ref_key} = {ref!r} must be N/S or E/W")
    out = deg + minutes / 60.0 + seconds / 3600.0
    return -out if ref == negative else out


# ----------------------------------------------------------------------------- per frame


def _compile_pattern(pattern: str) -> tuple[re.Pattern, set]:
    """strftime-like pattern -> regex searched in the file name.

    Directives: %Y %m %d %H %M %S, %f (fraction, 1-6 digits), %z (+HHMM, +HH:MM,
    Z), %s (Unix seconds, UTC), %j (day of year), %%; ``*`` matches anything.
    """
    directives = {
        "Y": r"(?P<Y>\d{4})", "m": r"(?P<m>\d{2})", "d": r"(?P<d>\d{2})",
        "H": r"(?P<H>\d{2})", "M": r"(?P<M>\d{2})", "S": r"(?P<S>\d{2})",
        "f": r"(?P<f>\d{1,6})", "z": r"(?P<z>Z|[+-]\d{2}:?\d{2})", "s": r"(?P<s>\d{9,11})",
        "j": r"(?P<j>\d{3})",
    }  # fmt: skip
    out, used, i = [], set(), 0
    while i < len(pattern):
        ch = pattern[i]
        if ch == "%":
            if i + 1 >= len(pattern):
                raise InputError(f"filename pattern {pattern!r} ends with a lone %")
            code = pattern[i + 1]
            if code == "%":
                out.append("%")
            elif code in directives:
                if code in used:
                    raise InputError(f"filename pattern {pattern!r} repeats %{code}")
                out.append(directives[code])
                used.add(code)
            else:
                raise InputError(
                    f"filename pattern {pattern!r}: %{code} unsupported; use %Y %m %d %H %M %S "
                    "%f %z %s %j"
                )
            i += 2
            continue
        out.append(".*?" if ch == "*" else re.escape(ch))
        i += 1
    if "s" not in used and not ({"Y", "H", "M"} <= used and ({"m", "d"} <= used or "j" in used)):
        raise InputError(
            f"filename pattern {pattern!r} needs at least %Y, %m, %d (or %j), %H, %M (or %s)"
        )
    return re.compile("".join(out)), used


def _pattern_time(name: str, compiled, tz, pattern: str, path: Path) -> _dt.datetime | None:
    regex, used = compiled
    match = regex.search(name)
    if match is None:
        return None
    g = match.groupdict()
    try:
        if "s" in used:
            when = _dt.datetime.fromtimestamp(int(g["s"]), _dt.timezone.utc)
        else:
            year = int(g["Y"])
            if "j" in used:
                base = _dt.datetime(year, 1, 1) + _dt.timedelta(days=int(g["j"]) - 1)
                month, day = base.month, base.day
            else:
                month, day = int(g["m"]), int(g["d"])
            micro = int(g["f"].ljust(6, "0")) if g.get("f") else 0
            when = _dt.datetime(year, month, day, int(g["H"]), int(g["M"]),
                                int(g.get("S") or 0), micro)  # fmt: skip
            if g.get("z"):
                when = when.replace(tzinfo=parse_utc_offset(g["z"]))
    except ValueError as err:
        raise InputError(
            f"{path}: file name does not give a valid time for {pattern!r} ({err})"
        ) from None
    return _aware(when, tz, f"{path}: time from the file name")


def read_frame_metadata(path, *, csv_row=None, pattern=None, utc_offset=None) -> FrameMetadata:
    """What one frame's files say: time, exposure, white balance, site.

    Parameters
    ----------
    path : path
        The image.
    csv_row : (time | None, exposure_s | None), optional
        This frame's frames.csv row.
    pattern : str, optional
        Filename pattern (see `load_timelapse`).
    utc_offset : optional
        Offset or zone for timestamps without one (see `solargonio.sun.parse_utc_offset`).

    Returns
    -------
    FrameMetadata

    Raises
    ------
    InputError
        When the chosen time source is malformed or lacks an offset, or no
        source gives a time; malformed exposure or GPS fields. The message
        names the file and the field.
    """
    path = Path(path)
    tz = parse_utc_offset(utc_offset) if utc_offset is not None else None
    # Each source: a time, or the error it would raise if it were the one used.
    times: dict[str, _dt.datetime] = {}
    errors: dict[str, str] = {}
    order = ["frames.csv", "EXR capDate", "EXIF DateTimeOriginal", "filename pattern"]
    info: dict = {}
    if csv_row is not None:
        if csv_row[0] is not None:
            times["frames.csv"] = csv_row[0]
        if csv_row[1] is not None:
            info["exposure_time_s"], info["exposure_time_source"] = csv_row[1], "frames.csv"

    def attempt(source, fn):
        try:
            value = fn()
        except InputError as err:
            errors[source] = str(err)
            return
        if value is not None:
            times[source] = value

    if _is_exr(path):
        header = _exr_header(path)

        def exr_time():
            if "capDate" not in header:
                if "utcOffset" in header:
                    raise InputError(f"{path}: EXR attribute utcOffset present but capDate missing")
                return None
            local = _exif_datetime(header["capDate"], f"{path}: EXR attribute capDate")
            if "utcOffset" in header:
                # OpenEXR standard attribute: UTC == local time + utcOffset [s].
                seconds = _exr_float(header, "utcOffset", path)
                if abs(seconds) >= 86400:
                    raise InputError(f"{path}: EXR attribute utcOffset = {seconds} s out of range")
                # (a 32-bit float attribute: whole seconds are exact up to 2^24 s)
                return local.replace(tzinfo=_dt.timezone(_dt.timedelta(seconds=-round(seconds))))
            return _aware(local, tz, f"{path}: EXR capDate (no utcOffset attribute)")

        attempt("EXR capDate", exr_time)
        for key, name in (("expTime", "exposure_time_s"), ("aperture", "f_number"),
                          ("isoSpeed", "iso")):  # fmt: skip
            value = _exr_float(header, key, path)
            if value is not None and name not in info:
                if value <= 0:
                    raise InputError(f"{path}: EXR attribute {key} = {value} must be positive")
                info[name], info[name.replace("_s", "") + "_source"] = value, f"EXR {key}"
        lat = _exr_float(header, "latitude", path)
        lon = _exr_float(header, "longitude", path)
        if (lat is None) != (lon is None):
            missing = "longitude" if lon is None else "latitude"
            raise InputError(f"{path}: EXR attribute {missing} missing (the other one is set)")
        if lat is not None:
            info["site"] = (lat, lon, _exr_float(header, "altitude", path))
            info["site_source"] = "EXR latitude/longitude"
        for key in ("whiteBalance", "adoptedNeutral"):
            if key in header:
                value = header[key]
                info["white_balance"] = (
                    ",".join(f"{float(v):.4f}" for v in np.ravel(value))
                    if not isinstance(value, str) else value
                )  # fmt: skip
                break
        if "owner" in header:
            info["camera_model"] = str(header["owner"])
    else:
        ifd0, exif, gps = _exif_tags(path)

        def exif_time():
            if _TAG["DateTimeOriginal"] not in exif:
                return None
            local = _exif_datetime(
                _exif_text(exif[_TAG["DateTimeOriginal"]]), f"{path}: EXIF DateTimeOriginal"
            )
            if _TAG["SubSecTimeOriginal"] in exif:
                digits = _exif_text(exif[_TAG["SubSecTimeOriginal"]])
                if not digits.isdigit():
                    raise InputError(
                        f"{path}: EXIF SubSecTimeOriginal {digits!r} must be decimal digits"
                    )
                local = local.replace(microsecond=int(digits[:6].ljust(6, "0")))
            if _TAG["OffsetTimeOriginal"] in exif:
                text = _exif_text(exif[_TAG["OffsetTimeOriginal"]])
                try:
                    zone = parse_utc_offset(text)
                except InputError:
                    raise InputError(
                        f"{path}: EXIF OffsetTimeOriginal {text!r} is malformed; expected +HH:MM"
                    ) from None
                return local.replace(tzinfo=zone)
            return _aware(local, tz, f"{path}: EXIF DateTimeOriginal (no OffsetTimeOriginal)")

        attempt("EXIF DateTimeOriginal", exif_time)
        for tag, name, label in ((_TAG["ExposureTime"], "exposure_time_s", "ExposureTime"),
                                 (_TAG["FNumber"], "f_number", "FNumber"),
                                 (_TAG["ISOSpeedRatings"], "iso", "ISOSpeedRatings")):  # fmt: skip
            if tag in exif and name not in info:
                value = _exif_number(exif[tag], f"{path}: EXIF {label}")
                if value <= 0:
                    raise InputError(f"{path}: EXIF {label} = {value} must be positive")
                info[name], info[name.replace("_s", "") + "_source"] = value, f"EXIF {label}"
        wb = _exif_int(exif.get(_TAG["WhiteBalance"]))
        if wb is not None:
            info["white_balance"] = _WHITE_BALANCE.get(wb, f"code {wb}")
        info["light_source"] = _exif_int(exif.get(_TAG["LightSource"]))
        mode = _exif_int(exif.get(_TAG["ExposureMode"]))
        if mode is not None:
            info["exposure_mode"] = _EXPOSURE_MODE.get(mode, f"code {mode}")
        program = _exif_int(exif.get(_TAG["ExposureProgram"]))
        if program is not None:
            info["exposure_program"] = _EXPOSURE_PROGRAM.get(program, f"code {program}")
        info["orientation"] = _exif_int(ifd0.get(_IFD0["Orientation"]))
        for key, name in (("FocalLength", "focal_length_mm"),
                          ("FocalLengthIn35mmFilm", "focal_length_35mm")):  # fmt: skip
            if _TAG[key] in exif:
                value = _exif_number(exif[_TAG[key]], f"{path}: EXIF {key}")
                if value > 0:  # 0 means unknown in EXIF
                    info[name] = value
        if _TAG["FocalPlaneXResolution"] in exif:
            res = _exif_number(
                exif[_TAG["FocalPlaneXResolution"]], f"{path}: EXIF FocalPlaneXResolution"
            )
            unit = _exif_int(exif.get(_TAG["FocalPlaneResolutionUnit"], 2))
            if res > 0 and unit in _FOCAL_PLANE_UNIT_MM:
                info["focal_plane_px_per_mm"] = res / _FOCAL_PLANE_UNIT_MM[unit]
        info["pixel_x_dimension"] = _exif_int(exif.get(_TAG["PixelXDimension"]))
        make = " ".join(_exif_text(ifd0[t]) for t in (_IFD0["Make"], _IFD0["Model"]) if t in ifd0)
        if make:
            info["camera_model"] = make
        lat = _gps_coordinate(gps, "GPSLatitude", "GPSLatitudeRef", "S", path)
        lon = _gps_coordinate(gps, "GPSLongitude", "GPSLongitudeRef", "W", path)
        if (lat is None) != (lon is None):
            missing = "GPSLongitude" if lon is None else "GPSLatitude"
            raise InputError(f"{path}: EXIF {missing} missing (the other coordinate is set)")
        if lat is not None:
            alt = None
            if _GPS["GPSAltitude"] in gps:
                alt = _exif_number(gps[_GPS["GPSAltitude"]], f"{path}: EXIF GPSAltitude")
                if _exif_int(gps.get(_GPS["GPSAltitudeRef"])) == 1:
                    alt = -alt  # below sea level
            info["site"], info["site_source"] = (lat, lon, alt), "EXIF GPS"
    if pattern is not None:
        compiled = _compile_pattern(pattern) if isinstance(pattern, str) else pattern
        text = pattern if isinstance(pattern, str) else compiled[0].pattern
        attempt("filename pattern", lambda: _pattern_time(path.name, compiled, tz, text, path))
    chosen = next((s for s in order if s in times), None)
    if chosen is None:
        first_error = next((errors[s] for s in order if s in errors), None)
        if first_error:
            raise InputError(first_error)
    return FrameMetadata(
        path=path,
        time=times.get(chosen) if chosen else None,
        time_source=chosen,
        times_by_source=times,
        problems={s: e for s, e in errors.items() if s != chosen},
        **info,
    )


def exif_focal_length_px(meta: FrameMetadata, width: int, height: int) -> tuple[float, str] | None:
    """Focal length [pixels] of a ``width`` x ``height`` frame from its EXIF, or None.

    From FocalLength [mm] times the focal-plane resolution (rescaled when the
    image was resized from PixelXDimension), else from FocalLengthIn35mmFilm
    (referred to the 43.27 mm diagonal of a 36 x 24 mm frame). Returns (fx, how).
    """
    if meta.focal_length_mm and meta.focal_plane_px_per_mm:
        scale = width / meta.pixel_x_dimension if meta.pixel_x_dimension else 1.0
        fx = meta.focal_length_mm * meta.focal_plane_px_per_mm * scale
        return fx, f"EXIF FocalLength {meta.focal_length_mm:g} mm and FocalPlaneXResolution"
    if meta.focal_length_35mm:
        fx = meta.focal_length_35mm * math.hypot(width, height) / _FULL_FRAME_DIAGONAL_MM
        return fx, f"EXIF FocalLengthIn35mmFilm {meta.focal_length_35mm:g} mm"
    return None


# ----------------------------------------------------------------------------- loader


def _resolve_site(config, scene_path, metas, folder, warnings, notes) -> tuple[Site, str]:
    if "site" in config:
        table = config["site"]
        where = f"{scene_path}: [site]"
        missing = [k for k in ("latitude", "longitude") if k not in table]
        if missing:
            raise InputError(f"{where} missing {' and '.join(missing)}")
        lat = _number(table, "latitude", where)
        lon = _number(table, "longitude", where)
        alt = _number(table, "altitude", where, None)
        if alt is None:
            alt = 0.0
            notes.append(f"{scene_path}: [site] has no altitude; 0 m assumed")
        try:
            site = Site(lat, lon, alt)
        except InputError as err:
            raise InputError(f"{where}: {err}") from None
        source = "scene.toml"
        others = [m for m in metas if m.site is not None]
        if others:
            far = max(_distance(site, m.site) for m in others)
            if far > _SITE_SPREAD_M:
                warnings.append(
                    f"scene.toml [site] is {far:.0f} m from the frames' {others[0].site_source} "
                    "position; using scene.toml"
                )
        return site, source
    located = [m for m in metas if m.site is not None]
    if not located:
        raise InputError(
            f"{folder}: no site: scene.toml has no [site] and the frames carry no EXR "
            "latitude/longitude or EXIF GPS tags; add [site] latitude, longitude, altitude "
            "to scene.toml"
        )
    # Source order within the frames: EXR attributes before EXIF GPS.
    exr = [m for m in located if m.site_source.startswith("EXR")]
    chosen = exr if exr else located
    first = chosen[0]
    lat, lon, alt = first.site
    if alt is None:
        alts = [m.site[2] for m in chosen if m.site[2] is not None]
        alt = float(np.median(alts)) if alts else 0.0
        if not alts:
            notes.append(f"{first.path.name}: {first.site_source} has no altitude; 0 m assumed")
    site = Site(lat, lon, alt)
    far = max(_distance(site, m.site) for m in chosen)
    if far > _SITE_SPREAD_M:
        warnings.append(
            f"frame positions ({first.site_source}) spread over {far:.0f} m; using "
            f"{first.path.name}'s (camera moved, or GPS noise?)"
        )
    if len(located) < len(metas):
        notes.append(f"site from {len(located)} of {len(metas)} frames' {first.site_source}")
    return site, first.site_source


def _distance(site: Site, other: tuple) -> float:
    from solargonio.geo import geodesic_distance

    return geodesic_distance(site, (other[0], other[1]))


def _exposures(metas, notes) -> np.ndarray:
    """Relative exposure t ISO / N^2 per frame, over the first frame's."""
    factor = np.ones(len(metas))
    parts = (("exposure_time_s", "exposure time", 1.0),
             ("iso", "ISO", 1.0), ("f_number", "f-number", -2.0))  # fmt: skip
    for attr, label, power in parts:
        values = [getattr(m, attr) for m in metas]
        have = [v is not None for v in values]
        if not any(have):
            notes.append(f"no {label} in any frame: taken as constant")
            continue
        if not all(have):
            first = metas[have.index(False)]
            source = next(getattr(m, attr.replace("_s", "") + "_source") for m in metas
                          if getattr(m, attr) is not None)  # fmt: skip
            raise InputError(
                f"{first.path}: no {label} ({source.split(' ', 1)[-1]}) although other frames "
                f"have one; give exposure_s in frames.csv or fix the metadata"
            )
        arr = np.asarray(values, dtype=np.float64)
        factor *= arr**power
        if np.ptp(arr) > 0:
            notes.append(f"{label} varies from {arr.min():.6g} to {arr.max():.6g}")
    return factor / factor[0]


def _change_warnings(metas, warnings) -> None:
    def changes(attr, label, hint):
        values = [getattr(m, attr) for m in metas]
        known = [(m, v) for m, v in zip(metas, values, strict=True) if v is not None]
        if len({v for _, v in known}) > 1:
            first = known[0]
            other = next((m, v) for m, v in known if v != first[1])
            warnings.append(
                f"{label} changes across frames ({first[0].path.name}: {first[1]}, "
                f"{other[0].path.name}: {other[1]}); {hint}"
            )

    changes("white_balance", "white balance", "colours are not comparable between frames")
    changes("light_source", "white-balance preset (EXIF LightSource)",
            "colours are not comparable between frames")  # fmt: skip
    changes("exposure_mode", "exposure mode", "check the exposure normalisation")
    changes("exposure_program", "exposure program", "check the exposure normalisation")
    changes("orientation", "EXIF orientation", "pixels are used as stored, not rotated")
    changes("focal_length_mm", "focal length (EXIF FocalLength)",
            "the lens zoomed: one camera model cannot fit every frame")  # fmt: skip
    autos = [m for m in metas if m.white_balance == "auto"]
    if autos:
        warnings.append(
            f"auto white balance in {len(autos)} of {len(metas)} frames "
            f"(e.g. {autos[0].path.name}): the camera may re-balance colours per frame; "
            "fix the white balance for goniochromatic separation"
        )


def load_timelapse(
    folder,
    *,
    filename_pattern: str | None = None,
    min_sun_elevation_deg: float = 5.0,
    color=None,
    utc_offset=None,
    saturation: float | None = None,
    normalize_exposure: bool = True,
    require_camera: bool = True,
    refraction: bool = True,
    pixels: bool = True,
) -> Timelapse:
    """Read a timelapse folder (see the module docstring for the contract).

    Parameters
    ----------
    folder : path
        The timelapse folder.
    filename_pattern : str, optional
        Last-resort time source, searched in each file name: strftime-like with
        %Y %m %d %H %M %S %f %z %s %j and ``*`` for any text, e.g.
        ``"IMG_%Y%m%d_%H%M%S"``.
    min_sun_elevation_deg : float, default 5
        Frames with the sun lower [deg] are skipped (listed in ``skipped``).
    color : {"auto", "linear", "srgb"} or float, optional
        Transfer curve of the frames; default scene.toml [input] color, else "auto".
    utc_offset : optional
        Offset or zone for timestamps that carry none (overrides scene.toml
        [input] utc_offset).
    saturation : float, optional
        Clip level [linear frame units] (overrides scene.toml [input] saturation).
    normalize_exposure : bool, default True
        Divide each frame by its relative exposure.
    require_camera : bool, default True
        Raise when scene.toml has no [camera]; with False, ``camera`` is None
        and ``sun_cam`` NaN (enough for inspecting times and sun positions).
    refraction : bool, default True
        Include atmospheric refraction in the sun's elevation.
    pixels : bool, default True
        Read the frames' pixels; False reads metadata only (the first kept frame
        is decoded for its size), leaving ``frames`` and ``saturated`` None.

    Returns
    -------
    Timelapse

    Raises
    ------
    InputError
        Missing folder or frames; unreadable or malformed scene.toml,
        frames.csv or metadata; no time for a frame; no site; no camera; all
        frames with the sun too low. Messages name the file and the field.
    """
    from solargonio.io import list_frames, read_image, read_stack

    folder = Path(folder)
    paths = list_frames(folder)
    scene_path = folder / "scene.toml"
    config = _read_scene(scene_path)
    inp = config.get("input", {})
    if utc_offset is None and "utc_offset" in inp:
        try:
            utc_offset = parse_utc_offset(inp["utc_offset"])
        except InputError as err:
            raise InputError(f"{scene_path}: [input] utc_offset: {err}") from None
    tz = parse_utc_offset(utc_offset) if utc_offset is not None else None
    if color is None:
        color = inp.get("color", "auto")
    if saturation is None:
        saturation = _number(inp, "saturation", f"{scene_path}: [input]")
    if not np.isfinite(min_sun_elevation_deg) or not -90 <= min_sun_elevation_deg < 90:
        raise InputError(f"min_sun_elevation_deg {min_sun_elevation_deg!r} must be in [-90, 90)")

    rows = _read_frames_csv(folder / "frames.csv", folder, tz)
    compiled = _compile_pattern(filename_pattern) if filename_pattern else None
    warnings: list[str] = []
    notes: list[str] = []
    metas = []
    for path in paths:
        row = rows.get(path.resolve())
        meta = read_frame_metadata(path, csv_row=row, pattern=compiled, utc_offset=tz)
        if meta.time is None:
            looked = ["frames.csv" + ("" if rows else " (absent)")]
            looked += ["EXR capDate/utcOffset" if _is_exr(path) else "EXIF DateTimeOriginal"]
            looked += ["a filename pattern" + ("" if filename_pattern else " (none given)")]
            raise InputError(
                f"{path}: no capture time (looked in {', '.join(looked)}); list the frame in "
                "frames.csv (file,time) or give --filename-pattern"
            )
        metas.append(meta)
    _conflict_warnings(metas, warnings)
    if rows and len(rows) < len(paths):
        notes.append(f"frames.csv lists {len(rows)} of {len(paths)} frames")

    site, site_source = _resolve_site(config, scene_path, metas, folder, warnings, notes)
    site_table = config.get("site", {})
    pressure = _number(site_table, "pressure_pa", f"{scene_path}: [site]")
    temperature = _number(site_table, "temperature_c", f"{scene_path}: [site]", 12.0)

    # Time order (the sun-path geometry and the pipelines rely on it).
    utc_all = np.array([np.datetime64(m.time.astimezone(_dt.timezone.utc).replace(tzinfo=None),
                                      "us") for m in metas])  # fmt: skip
    order = np.argsort(utc_all, kind="stable")
    if np.any(order != np.arange(len(order))):
        warnings.append("frames are not in time order by name; sorted by capture time")
    metas = [metas[i] for i in order]
    utc_all = utc_all[order]
    dup = np.flatnonzero(np.diff(utc_all.astype(np.int64)) == 0)
    if dup.size:
        warnings.append(
            f"{dup.size} frame(s) share a capture time with the previous one "
            f"(e.g. {metas[dup[0]].path.name} and {metas[dup[0] + 1].path.name})"
        )

    sun_all = sun_position(
        utc_all, *site.as_tuple(), pressure=pressure, temperature=temperature,
        refraction=refraction, utc_offset=0,
    )  # fmt: skip
    keep = sun_all.elevation_deg >= min_sun_elevation_deg
    skipped = [
        (
            m.path,
            f"sun at {sun_all.elevation_deg[i]:.2f} deg elevation, below "
            f"min_sun_elevation_deg = {min_sun_elevation_deg:g}",
        )  # fmt: skip
        for i, m in enumerate(metas)
        if not keep[i]
    ]
    if not keep.any():
        raise InputError(
            f"{folder}: the sun is below {min_sun_elevation_deg:g} deg in every frame "
            f"(highest {np.nanmax(sun_all.elevation_deg):.2f} deg); check the times, the "
            "site or lower --min-sun-elevation"
        )
    kept = [m for i, m in enumerate(metas) if keep[i]]
    idx = np.flatnonzero(keep)
    sun = SunPosition(
        times_utc=sun_all.times_utc[idx], azimuth_deg=sun_all.azimuth_deg[idx],
        elevation_deg=sun_all.elevation_deg[idx],
        geometric_elevation_deg=sun_all.geometric_elevation_deg[idx],
        refraction_deg=sun_all.refraction_deg[idx], declination_deg=sun_all.declination_deg[idx],
        hour_angle_deg=sun_all.hour_angle_deg[idx],
        equation_of_time_min=sun_all.equation_of_time_min[idx],
        earth_sun_distance_au=sun_all.earth_sun_distance_au[idx],
        delta_t_s=sun_all.delta_t_s[idx], refraction=sun_all.refraction,
        latitude_deg=sun_all.latitude_deg[idx], longitude_deg=sun_all.longitude_deg[idx],
    )  # fmt: skip

    exposure = _exposures(kept, notes)
    _change_warnings(kept, warnings)

    if pixels:
        stack = read_stack([m.path for m in kept], color=color, saturation=saturation)
        frames, saturated, encodings = stack.frames, stack.saturated, list(stack.color_encodings)
        if normalize_exposure and np.any(exposure != 1.0):
            frames /= exposure.astype(np.float32)[:, None, None, None]
    else:
        first = read_image(kept[0].path, color=color, saturation=saturation)
        frames, saturated, encodings = None, None, [first.color_encoding]
    height, width = frames.shape[1:3] if frames is not None else first.pixels.shape[:2]

    camera = None
    if "camera" in config:
        table = dict(config["camera"])
        if not any(k in table for k in ("fov_deg", "fx", "orthographic")):
            # Intrinsics not given: the lens's EXIF focal length, when it is there.
            found = exif_focal_length_px(kept[0], width, height)
            if found is not None:
                table["fx"] = found[0]
                notes.append(
                    f"camera focal length {found[0]:.1f} px (horizontal field of view "
                    f"{math.degrees(2 * math.atan(width / (2 * found[0]))):.2f} deg) from "
                    f"{found[1]} of {kept[0].path.name}; give fov_deg in scene.toml to override"
                )
        camera = Camera.from_config(table, width, height, site=site,
                                    source=str(scene_path))  # fmt: skip
    elif require_camera:
        raise InputError(
            f"{scene_path}: no [camera] table; give fov_deg (or fx, or orthographic = true), "
            "azimuth_deg and elevation_deg (or look_at)"
        )
    else:
        notes.append("no [camera] in scene.toml: sun directions in the camera frame unknown")
    sun_enu = sun.enu
    sun_cam = camera.enu_to_camera(sun_enu) if camera is not None else np.full_like(sun_enu, np.nan)
    geometry = None
    if len(kept) >= 3:
        geometry = sun_path_geometry(sun_cam if camera is not None else sun_enu)
    if camera is not None and "look_at" in config.get("camera", {}):
        la = look_at(site, config["camera"]["look_at"])
        notes.append(
            f"camera aimed by look_at: azimuth {la.azimuth_deg:.3f} deg, elevation "
            f"{la.elevation_deg:.3f} deg, target {la.slant_distance_m:.0f} m away"
        )
    display_tz = tz if isinstance(tz, _dt.tzinfo) and not isinstance(tz, _dt.timezone) else None
    times = [m.time.astimezone(display_tz) if display_tz else m.time for m in kept]
    return Timelapse(
        folder=folder, frames=frames, saturated=saturated, image_shape=(int(height), int(width)),
        times=times,
        times_utc=sun.times_utc, sun=sun, sun_enu=sun_enu, sun_cam=sun_cam,
        exposure=exposure, exposure_normalized=bool(normalize_exposure and pixels),
        camera=camera,
        site=site, site_source=site_source, paths=[m.path for m in kept], metadata=kept,
        path_geometry=geometry, color=color, color_encodings=encodings,
        warnings=warnings, notes=notes, skipped=skipped,
        skipped_metadata=[m for i, m in enumerate(metas) if not keep[i]], scene_config=config,
    )  # fmt: skip


def _conflict_warnings(metas, warnings) -> None:
    """Summarise frames whose time sources disagree (the first source is used)
    and lower-priority time fields that could not be read."""
    unreadable: dict[str, list] = {}
    for m in metas:
        for source, message in m.problems.items():
            unreadable.setdefault(source, []).append(message)
    for source, messages in unreadable.items():
        warnings.append(
            f"{source} unusable in {len(messages)} frame(s) ({messages[0]}); "
            "another time source was used"
        )
    worst: dict[tuple[str, str], tuple[float, int, str]] = {}
    for m in metas:
        for source, when in m.times_by_source.items():
            if source == m.time_source:
                continue
            gap = abs((when - m.time).total_seconds())
            if gap > _TIME_TOLERANCE_S:
                key = (m.time_source, source)
                prev = worst.get(key, (0.0, 0, m.path.name))
                worst[key] = (max(prev[0], gap), prev[1] + 1,
                              prev[2] if prev[1] else m.path.name)  # fmt: skip
    for (used, other), (gap, count, example) in worst.items():
        warnings.append(
            f"{other} disagrees with {used} by up to {gap:.0f} s in {count} frame(s) "
            f"(e.g. {example}); using {used} (camera clock or time zone off?)"
        )
