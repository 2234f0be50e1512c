"""Camera backends for unattended capture: one interface, several implementations.

Every backend writes one image file per `capture` call to the path it is given
(a hidden temporary path; the capture folder renames it once it is complete)
and returns what it knows of the exposure. Settings that matter for
radiometry (exposure, white balance) are locked where the backend allows and
recorded by `settings()`.

* `OpenCVCamera`  USB webcams, RTSP streams and video files (opencv-python, optional extra ``capture``).
* `GPhoto2Camera` tethered cameras through the ``gphoto2`` command line tool.
* `CommandCamera` any command, from a template such as ``libcamera-still -o {path}``.
* `SimulatedCamera` (in `solargonio.capture.simulated`) renders the synthetic
  scene at the real sun position for the site and the (injected) clock.
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from solargonio.errors import InputError


class CameraError(RuntimeError):
    """A capture failed (the loop retries, reconnects, or records the slot as missed)."""


@dataclass
class CaptureInfo:
    """What a backend knows about the frame it just wrote."""

    exposure_s: float | None = None
    """Exposure time [s], when the backend reports it."""
    metadata: dict = field(default_factory=dict)
    """Backend-specific settings in force for this frame (white balance, gain, ...)."""


class CameraBackend:
    """Interface of a capture backend.

    ``suffix`` is the file extension of the frames it writes (".png", ".jpg", ".exr").
    """

    name = "camera"
    suffix = ".png"

    def open(self) -> None:
        """Connect (again) to the camera; lock exposure and white balance if possible."""

    def capture(self, path: Path, when: datetime) -> CaptureInfo:
        """Take one frame and write it to ``path``; ``when`` is the capture time (UTC)."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the camera (best effort: it may be hung)."""

    def settings(self) -> dict:
        """Settings to record in scene.toml's [capture] table."""
        return {"backend": self.name}


# -- EXIF -------------------------------------------------------------------------


def _rational(value: float, denominator: int = 1000000) -> tuple[int, int]:
    return (int(round(value * denominator)), denominator)


def _dms(degrees: float) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
    degrees = abs(degrees)
    d = int(degrees)
    m = int((degrees - d) * 60)
    s = (degrees - d - m / 60) * 3600
    return ((d, 1), (m, 1), _rational(s, 10000))


def exif_bytes(
    when: datetime, site: tuple[float, float, float] | None, exposure_s: float | None
) -> bytes:
    """EXIF block (piexif) with the capture time in UTC (+00:00) and GPS position.

    The ingestion reads DateTimeOriginal + OffsetTimeOriginal (+ SubSecTimeOriginal)
    and the GPS tags back.
    """
    import piexif

    when = when.astimezone(timezone.utc)
    exif = {
        piexif.ExifIFD.DateTimeOriginal: when.strftime("%Y:%m:%d %H:%M:%S").encode(),
        piexif.ExifIFD.OffsetTimeOriginal: b"+00:00",
        piexif.ExifIFD.SubSecTimeOriginal: f"{when.microsecond // 1000:03d}".encode(),
    }
    if exposure_s is not None and exposure_s > 0:
        exif[piexif.ExifIFD.ExposureTime] = _rational(exposure_s)
    gps = {}
    if site is not None:
        lat, lon, alt = site
        gps = {
            piexif.GPSIFD.GPSLatitudeRef: b"N" if lat >= 0 else b"S",
            piexif.GPSIFD.GPSLatitude: _dms(lat),
            piexif.GPSIFD.GPSLongitudeRef: b"E" if lon >= 0 else b"W",
            piexif.GPSIFD.GPSLongitude: _dms(lon),
            piexif.GPSIFD.GPSAltitudeRef: 0 if alt >= 0 else 1,
            piexif.GPSIFD.GPSAltitude: _rational(abs(alt), 100),
        }
    return piexif.dump({"0th": {}, "Exif": exif, "GPS": gps, "1st": {}})


def write_8bit_with_exif(path: Path, rgb: np.ndarray, when: datetime, site, exposure_s) -> None:
    """Write an 8-bit RGB array as PNG or JPEG (by suffix) with an EXIF block."""
    from PIL import Image

    image = Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8), mode="RGB")
    fmt = "JPEG" if path.suffix.lower() in (".jpg", ".jpeg") else "PNG"
    options = {"quality": 95} if fmt == "JPEG" else {}
    image.save(path, format=fmt, exif=exif_bytes(when, site, exposure_s), **options)


# -- OpenCV -----------------------------------------------------------------------


class OpenCVCamera(CameraBackend):
    """A camera opened with OpenCV's ``VideoCapture``: a device index, an RTSP URL or a file.

    Parameters
    ----------
    source : int or str
        Device index (``0``), URL (``rtsp://...``) or video file.
    fmt : {"png", "jpg"}
        Frame format; PNG is lossless and is the default.
    exposure : float, optional
        Manual exposure in the backend's units (V4L2: 100 us steps); with it,
        auto exposure and auto white balance are switched off.
    site : (lat, lon, alt), optional
        Written to each frame's EXIF GPS tags.
    """

    name = "opencv"

    def __init__(
        self, source: int | str, fmt: str = "png", exposure: float | None = None, site=None
    ):
        self.source = source
        self.suffix = "." + fmt.lower().lstrip(".")
        self.exposure = exposure
        self.site = site
        self._cap = None
        self._locked: dict = {}

    def open(self) -> None:
        try:
            import cv2
        except ImportError as err:
            raise InputError(
                "--camera opencv needs OpenCV: pip install 'solargonio[capture]'"
            ) from err
        self.close()
        cap = cv2.VideoCapture(self.source)
        if not cap.isOpened():
            raise CameraError(f"OpenCV could not open camera source {self.source!r}")
        if self.exposure is not None:
            # 0.25 selects manual exposure on V4L2; other backends ignore it.
            self._locked["auto_exposure"] = bool(cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 0.25))
            self._locked["exposure"] = bool(cap.set(cv2.CAP_PROP_EXPOSURE, float(self.exposure)))
            self._locked["auto_wb"] = bool(cap.set(cv2.CAP_PROP_AUTO_WB, 0))
        self._cap = cap

    def capture(self, path: Path, when: datetime) -> CaptureInfo:
        import cv2

        if self._cap is None:
            raise CameraError("camera not open")
        ok, frame = self._cap.read()
        if not ok or frame is None:
            raise CameraError(f"OpenCV returned no frame from {self.source!r}")
        if frame.ndim != 3 or frame.shape[2] != 3:
            raise CameraError(f"OpenCV returned a frame of shape {frame.shape}, expected colour")
        rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        write_8bit_with_exif(path, rgb, when, self.site, None)
        return CaptureInfo(
            exposure_s=None,
            metadata={
                "exposure_raw": float(self._cap.get(cv2.CAP_PROP_EXPOSURE)),
                "white_balance_raw": float(self._cap.get(cv2.CAP_PROP_WB_TEMPERATURE)),
            },
        )

    def close(self) -> None:
        if self._cap is not None:
            try:
                self._cap.release()
            finally:
                self._cap = None

    def settings(self) -> dict:
        return {
            "backend": self.name,
            "source": str(self.source),
            "exposure": self.exposure,
            **{f"locked_{k}": v for k, v in self._locked.items()},
        }


# -- subprocess backends --------------------------------------------------------------


def _run(argv: list[str], timeout_s: float, what: str) -> None:
    try:
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, check=False)
    except FileNotFoundError as err:
        raise CameraError(f"{what}: command not found: {argv[0]}") from err
    except subprocess.TimeoutExpired as err:
        # subprocess.run kills the child on timeout, so nothing is left hanging.
        raise CameraError(f"{what}: no answer within {timeout_s:g} s (child killed)") from err
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout or "").strip().splitlines()[-1:] or [""]
        raise CameraError(f"{what}: exit code {proc.returncode}: {tail[0]}")


def _check_written(path: Path, what: str) -> None:
    if not path.exists() or path.stat().st_size == 0:
        raise CameraError(f"{what} reported success but wrote no image to {path}")


def _exif_exposure(path: Path) -> float | None:
    """ExposureTime from a JPEG/TIFF the camera wrote itself, if present."""
    try:
        import piexif

        tags = piexif.load(str(path)).get("Exif", {})
        value = tags.get(piexif.ExifIFD.ExposureTime)
        if value and value[1]:
            return value[0] / value[1]
    except Exception:  # not every format carries EXIF; absence is not an error
        return None
    return None


class CommandCamera(CameraBackend):
    """Any capture command, from a template with ``{path}`` (e.g. ``libcamera-still -n -o {path}``).

    The command must write the image to ``{path}`` and exit 0. It runs without
    a shell; the template is split like a shell command line.
    """

    name = "command"

    def __init__(self, template: str, fmt: str = "jpg", timeout_s: float = 60.0):
        if "{path}" not in template:
            raise InputError(
                "--camera-command: the template must contain {path}, e.g. 'libcamera-still -n -o {path}'"
            )
        self.template = template
        self.suffix = "." + fmt.lower().lstrip(".")
        self.timeout_s = timeout_s

    def capture(self, path: Path, when: datetime) -> CaptureInfo:
        argv = [part.replace("{path}", str(path)) for part in shlex.split(self.template)]
        _run(argv, self.timeout_s, "capture command")
        _check_written(path, "capture command")
        return CaptureInfo(exposure_s=_exif_exposure(path))

    def settings(self) -> dict:
        return {"backend": self.name, "template": self.template}


class GPhoto2Camera(CameraBackend):
    """A tethered camera driven by the ``gphoto2`` command line tool (libgphoto2).

    Parameters
    ----------
    port : str, optional
        gphoto2 ``--port`` (e.g. ``usb:001,004``); the first camera found by default.
    config : dict, optional
        Settings applied with ``--set-config`` at each (re)connect, e.g.
        ``{"/main/capturesettings/shutterspeed": "1/250", "/main/imgsettings/whitebalance": "Daylight"}``
        to lock exposure and white balance.
    """

    name = "gphoto2"

    def __init__(
        self,
        port: str | None = None,
        config: dict | None = None,
        fmt: str = "jpg",
        timeout_s: float = 60.0,
    ):
        self.port = port
        self.config = dict(config or {})
        self.suffix = "." + fmt.lower().lstrip(".")
        self.timeout_s = timeout_s

    def _base(self) -> list[str]:
        exe = shutil.which("gphoto2")
        if exe is None:
            raise InputError("--camera gphoto2 needs the gphoto2 command (apt-get install gphoto2)")
        return [exe] + (["--port", self.port] if self.port else [])

    def open(self) -> None:
        base = self._base()
        _run(base + ["--auto-detect"], self.timeout_s, "gphoto2 --auto-detect")
        for key, value in self.config.items():
            _run(
                base + ["--set-config", f"{key}={value}"],
                self.timeout_s,
                f"gphoto2 --set-config {key}",
            )

    def capture(self, path: Path, when: datetime) -> CaptureInfo:
        argv = self._base() + [
            "--capture-image-and-download",
            "--force-overwrite",
            "--filename",
            str(path),
        ]
        _run(argv, self.timeout_s, "gphoto2 capture")
        _check_written(path, "gphoto2")
        return CaptureInfo(exposure_s=_exif_exposure(path), metadata=dict(self.config))

    def close(self) -> None:
        # After a hang the camera often needs a USB reset to answer again.
        try:
            _run(self._base() + ["--reset"], 15.0, "gphoto2 --reset")
        except (CameraError, InputError):
            pass

    def settings(self) -> dict:
        return {
            "backend": self.name,
            "port": self.port or "auto",
            **{k.rsplit("/", 1)[-1]: v for k, v in self.config.items()},
        }
