"""Image input and output: frames in, float32 linear radiance out; EXR results and PNG previews.

Readers turn PNG and TIFF (8 and 16 bit, TIFF also float), JPEG and OpenEXR (half and float)
into ``(H, W, 3)`` float32 *linear* radiance with a per-pixel saturation mask, decoding the
transfer curve the user names or the one the file's metadata states. Writers produce EXR results
(float32 or half, named channels, extra header attributes) and tone-mapped 8-bit sRGB PNG
previews; both write atomically (`solargonio._atomic.atomic_write`).

The codecs are libraries': Pillow (JPEG, PNG metadata), imagecodecs (PNG pixels, because Pillow
truncates 16-bit RGB PNGs to 8 bit), tifffile (TIFF) and OpenEXR. This module only decides what
the decoded numbers mean.

Colour encodings (the ``color`` argument)
-----------------------------------------
``"auto"``
    From the format and its metadata:

    * OpenEXR: linear (scene-referred by definition).
    * PNG: an embedded ICC profile whose name is recognised (sRGB / Display P3 -> sRGB curve,
      Adobe RGB -> gamma 563/256, ProPhoto/ROMM -> gamma 1.8, a name containing "linear" ->
      linear); else the sRGB chunk -> sRGB; else a gAMA chunk -> ``value ** (1 / file_gamma)``
      (gAMA 1.0 is linear); else sRGB. An ICC profile that is not recognised and not backed by
      an sRGB or gAMA chunk is an `InputError` asking for an explicit ``color``.
    * TIFF and JPEG: integer samples sRGB, or the curve of a recognised ICC profile as for PNG
      (an unrecognised one is an `InputError` asking for ``color``); floating-point TIFF
      samples linear.
``"linear"``
    Code values divided by the format's maximum code (255, 65535; floats as stored).
``"srgb"``
    The IEC 61966-2-1 curve: ``v / 12.92`` for ``v <= 0.04045``, else ``((v + 0.055) / 1.055) ** 2.4``.
a number ``g`` (or its string, e.g. ``"2.2"``)
    A pure power law of encoding gamma ``g``: ``linear = v ** g``.

Only the transfer curve is decoded; primaries are not converted (separation works in the
camera's RGB, whatever its primaries).

Saturation
----------
A pixel is marked saturated when any channel is at the format's top code (255 / 65535); for JPEG
at or above code 250, because lossy compression rings around a clipped highlight and decodes it
to 250-255. EXR and float TIFF have no top code: pass ``saturation=`` (a linear level), or the
EXR header attribute ``saturationLevel`` (float, linear units, written by `write_exr` callers
such as the synthetic renderer) is used. An explicit ``saturation`` level (linear units) applies
to every format and replaces the default rule.

Rejected inputs (`InputError`, message names the file)
------------------------------------------------------
Greyscale images (colour is what goniochromatic analysis measures), images with an alpha channel
that is not fully opaque (alpha that is 1 everywhere is dropped), NaN or infinite samples,
unsupported sample types, and unreadable, truncated or non-image files.

EXIF orientation is not applied: pixels are returned in stored (sensor) order, which is the
order the camera model and all frames of a fixed camera share.
"""

from __future__ import annotations

import contextlib
import functools
import io as _stdio
import json
import math
import os
import sys
import tempfile
import threading
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import date, datetime
from pathlib import Path

import imagecodecs
import numpy as np
import OpenEXR
import tifffile
from natsort import natsorted, ns
from PIL import Image as PILImage
from PIL import ImageCms, PngImagePlugin, UnidentifiedImageError

from solargonio._atomic import atomic_write
from solargonio.errors import InputError
from solargonio.progress import progress

__all__ = [
    "IMAGE_SUFFIXES",
    "Image",
    "ImageStack",
    "list_frames",
    "read_image",
    "read_stack",
    "read_exr",
    "write_exr",
    "write_png_preview",
    "srgb_to_linear",
    "linear_to_srgb",
]

#: File name suffixes (lower case) that `list_frames` treats as image frames.
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".exr")

#: JPEG code value at or above which a sample counts as saturated (see module notes).
JPEG_SATURATION_CODE = 250

#: Colour shown for NaN (unknown) pixels in PNG previews: magenta, absent from natural scenes.
NAN_PREVIEW_RGB = (255, 0, 255)

#: Adobe RGB (1998) encoding gamma, exactly as its specification gives it.
ADOBE_RGB_GAMMA = 563.0 / 256.0


# ----------------------------------------------------------------------------- data types


@dataclass
class Image:
    """One decoded colour frame.

    Attributes
    ----------
    pixels : (H, W, 3) float32
        Linear radiance [relative units: 1.0 is the format's top code for integer formats, the
        stored value for EXR / float TIFF].
    saturated : (H, W) bool
        Pixels with at least one channel at the sensor's clip level (see module notes).
    path : Path
        The file read.
    bit_depth : int
        Bits per sample as stored: 8, 16 (integer or half float) or 32 (float).
    color_encoding : str
        The transfer curve decoded: ``"linear"``, ``"srgb"`` or ``"gamma G"``.
    color_source : str
        Why that curve: ``"argument"``, or the metadata / default that decided it.
    format : str
        ``"png"``, ``"tiff"``, ``"jpeg"`` or ``"exr"``.
    """

    pixels: np.ndarray
    saturated: np.ndarray
    path: Path
    bit_depth: int
    color_encoding: str
    color_source: str
    format: str

    @property
    def height(self) -> int:
        return int(self.pixels.shape[0])

    @property
    def width(self) -> int:
        return int(self.pixels.shape[1])


@dataclass
class ImageStack:
    """Frames of one sequence, decoded into one C-contiguous array.

    Attributes
    ----------
    frames : (F, H, W, 3) float32
        Linear radiance, frame-major, C-contiguous.
    saturated : (F, H, W) bool
        Per-frame saturation masks.
    paths : list[Path]
        The files, in frame order.
    color_encodings : list[str]
        Transfer curve decoded for each frame.
    bit_depths : list[int]
        Stored bits per sample of each frame.
    """

    frames: np.ndarray
    saturated: np.ndarray
    paths: list[Path]
    color_encodings: list[str] = field(default_factory=list)
    bit_depths: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.frames.shape[0])


# ----------------------------------------------------------------------------- transfer curves


def srgb_to_linear(values: np.ndarray) -> np.ndarray:
    """Decode sRGB-encoded values in [0, 1] to linear (IEC 61966-2-1).

    Parameters
    ----------
    values : array_like
        Encoded values [0-1]; negative values are mirrored (extended sRGB).

    Returns
    -------
    numpy.ndarray
        Linear values, float32.
    """
    v = np.asarray(values, dtype=np.float64)
    a = np.abs(v)
    lin = np.where(a <= 0.04045, a / 12.92, ((a + 0.055) / 1.055) ** 2.4)
    return (np.sign(v) * lin).astype(np.float32)


def linear_to_srgb(values: np.ndarray) -> np.ndarray:
    """Encode linear values in [0, 1] with the sRGB curve (IEC 61966-2-1), float32."""
    v = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
    enc = np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1.0 / 2.4) - 0.055)
    return enc.astype(np.float32)


def _parse_color(color: str | float) -> str | float:
    """Normalise the ``color`` argument to "auto" | "linear" | "srgb" | gamma (float > 0)."""
    if isinstance(color, bool):
        raise InputError(f"color={color!r}: give 'auto', 'linear', 'srgb' or a gamma number")
    if isinstance(color, (int, float)):
        gamma = float(color)
    else:
        text = str(color).strip().lower()
        if text in ("auto", "linear", "srgb"):
            return text
        if text.startswith("gamma"):
            text = text[5:].strip(" =:")
        try:
            gamma = float(text)
        except ValueError:
            raise InputError(
                f"color={color!r}: unknown colour encoding; give 'auto', 'linear', 'srgb' "
                "or a gamma number such as 2.2"
            ) from None
    if not math.isfinite(gamma) or gamma <= 0:
        raise InputError(f"color={color!r}: a gamma must be a finite number > 0, e.g. 2.2")
    if gamma == 1.0:
        return "linear"
    return gamma


def _encoding_name(encoding: str | float) -> str:
    return encoding if isinstance(encoding, str) else f"gamma {encoding:g}"


@functools.lru_cache(maxsize=16)
def _decode_lut(encoding: str | float, max_code: int) -> np.ndarray:
    """Float32 lookup table code -> linear value for integer samples (cached, read-only)."""
    codes = np.arange(max_code + 1, dtype=np.float64) / max_code
    if encoding == "linear":
        lut = codes.astype(np.float32)
    elif encoding == "srgb":
        lut = srgb_to_linear(codes)
    else:
        lut = (codes**encoding).astype(np.float32)
    lut.setflags(write=False)
    return lut


def _decode_float(values: np.ndarray, encoding: str | float) -> np.ndarray:
    if encoding == "linear":
        return values.astype(np.float32, copy=False)
    if encoding == "srgb":
        return srgb_to_linear(values)
    return (np.sign(values) * np.abs(values) ** encoding).astype(np.float32)


def _icc_transfer(icc: bytes | None) -> tuple[str | float | None, str]:
    """Transfer curve implied by an embedded ICC profile's name; (None, name) if unrecognised."""
    if not icc:
        return None, ""
    try:
        profile = ImageCms.ImageCmsProfile(_stdio.BytesIO(icc)).profile
        name = (profile.profile_description or "").strip()
    except Exception:  # a broken profile is no information, not a broken image
        return None, "unreadable ICC profile"
    low = name.lower()
    if "linear" in low or "scrgb" in low:
        return "linear", name
    if "srgb" in low or "display p3" in low or "p3" in low.split():
        return "srgb", name
    if "adobe rgb" in low or "adobergb" in low:
        return ADOBE_RGB_GAMMA, name
    if "prophoto" in low or "romm" in low:
        return 1.8, name
    return None, name


# ----------------------------------------------------------------------------- folders


def list_frames(folder: str | os.PathLike) -> list[Path]:
    """Image frames of a sequence folder, in natural order.

    Parameters
    ----------
    folder : path
        A folder holding the frames either in a ``frames/`` subfolder (the timelapse folder
        contract, issue 3) or at its top level. When ``frames/`` exists it is used.

    Returns
    -------
    list[Path]
        Files with a suffix in `IMAGE_SUFFIXES` (any case), hidden files (``.name``) skipped,
        sorted naturally (``frame2`` before ``frame10``).

    Raises
    ------
    InputError
        The folder does not exist, is not a folder, or holds no image frames.
    """
    folder = Path(folder)
    if not folder.exists():
        raise InputError(f"{folder}: no such folder; give the folder that holds the frames")
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder; give the folder that holds the frames")
    where = folder / "frames" if (folder / "frames").is_dir() else folder
    files = [
        p
        for p in where.iterdir()
        if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_SUFFIXES
    ]
    if not files:
        raise InputError(
            f"{where}: no image frames ({', '.join(IMAGE_SUFFIXES)}) found; "
            "put the frames in FOLDER/frames/ or at the folder's top level"
        )
    return natsorted(files, key=lambda p: p.name, alg=ns.IGNORECASE)


# ----------------------------------------------------------------------------- readers


def _format_of(path: Path) -> str:
    """Format from the file's magic bytes (the suffix may lie); InputError if none."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except OSError as err:
        raise InputError(f"{path}: cannot read the file ({err.strerror or err})") from None
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "tiff"
    if head.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if head.startswith(b"\x76\x2f\x31\x01"):
        return "exr"
    if not head:
        raise InputError(f"{path}: empty file (0 bytes); re-export or remove the frame")
    raise InputError(
        f"{path}: not a PNG, TIFF, JPEG or OpenEXR image (unrecognised file signature)"
    )


def _require_colour(path: Path, samples: np.ndarray, alpha_max: float) -> np.ndarray:
    """(H, W, C) samples -> (H, W, 3): reject grey and non-opaque alpha, drop opaque alpha."""
    if samples.ndim == 2 or (samples.ndim == 3 and samples.shape[2] in (1, 2)):
        raise InputError(
            f"{path}: greyscale image; solargonio needs colour (RGB) frames to separate "
            "diffuse from specular reflection"
        )
    if samples.ndim != 3 or samples.shape[2] not in (3, 4):
        raise InputError(
            f"{path}: unsupported image layout {samples.shape}; expected RGB or RGBA samples"
        )
    if samples.shape[2] == 4:
        alpha = samples[..., 3]
        transparent = int(np.count_nonzero(alpha != alpha_max))
        if transparent:
            raise InputError(
                f"{path}: RGBA image with {transparent} non-opaque pixels; solargonio needs "
                "opaque RGB frames (flatten the image or remove its alpha channel)"
            )
        samples = samples[..., :3]
    return samples


def _any_channel_at_least(samples: np.ndarray, level) -> np.ndarray:
    """(H, W) bool: any of the 3 channels >= level (10x faster than ``.any(axis=2)``)."""
    out = samples[..., 0] >= level
    out |= samples[..., 1] >= level
    out |= samples[..., 2] >= level
    return out


def _integer_result(
    path: Path,
    fmt: str,
    codes: np.ndarray,
    encoding: str | float,
    source: str,
    saturation: float | None,
) -> Image:
    if codes.dtype == np.uint8:
        max_code, bits = 255, 8
    elif codes.dtype == np.uint16:
        max_code, bits = 65535, 16
    else:
        raise InputError(
            f"{path}: unsupported sample type {codes.dtype}; use 8- or 16-bit integer "
            "or 32-bit float samples"
        )
    if encoding == "linear":
        # A division is 3x faster than a 65536-entry table lookup; same (correctly rounded) floats.
        pixels = np.divide(codes, np.float32(max_code), dtype=np.float32)
    else:
        pixels = np.ascontiguousarray(_decode_lut(encoding, max_code)[codes])
    if saturation is not None:
        saturated = _any_channel_at_least(pixels, np.float32(saturation))
    else:
        clip_code = JPEG_SATURATION_CODE if fmt == "jpeg" else max_code
        saturated = _any_channel_at_least(codes, clip_code)
    return Image(pixels, saturated, path, bits, _encoding_name(encoding), source, fmt)


def _float_result(
    path: Path,
    fmt: str,
    values: np.ndarray,
    encoding: str | float,
    source: str,
    saturation: float | None,
    bits: int,
) -> Image:
    finite = np.isfinite(values)
    if not finite.all():
        bad = values.size - int(np.count_nonzero(finite))
        first = np.argwhere(~finite)[0]
        raise InputError(
            f"{path}: {bad} NaN or infinite samples (first at row {first[0]}, column "
            f"{first[1]}); solargonio needs finite radiance in every frame"
        )
    pixels = np.ascontiguousarray(_decode_float(values, encoding), dtype=np.float32)
    if saturation is not None:
        saturated = _any_channel_at_least(pixels, np.float32(saturation))
    else:
        saturated = np.zeros(pixels.shape[:2], dtype=bool)
    return Image(pixels, saturated, path, bits, _encoding_name(encoding), source, fmt)


def _unrecognised_icc(path: Path, name: str) -> InputError:
    # Decoding with a guessed curve would bend every chromaticity line: ask instead.
    return InputError(
        f"{path}: embedded ICC profile '{name}' is not one solargonio recognises; "
        "give the encoding explicitly (color / --color: srgb, linear or a gamma)"
    )


def _read_png(path: Path, color: str | float, saturation: float | None) -> Image:
    data = path.read_bytes()
    try:
        with PILImage.open(path) as pil:  # metadata only; pixels come from libpng below
            info = dict(pil.info)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise InputError(f"{path}: unreadable PNG file ({err}); re-export the frame") from None
    try:
        samples = imagecodecs.png_decode(data)
    except Exception as err:  # imagecodecs.PngError: truncated or corrupt stream
        raise InputError(
            f"{path}: truncated or corrupt PNG file ({err}); re-export the frame"
        ) from None
    top = 255 if samples.dtype == np.uint8 else 65535
    samples = _require_colour(path, samples, top)
    if color != "auto":
        encoding, source = color, "argument"
    else:
        icc_curve, icc_name = _icc_transfer(info.get("icc_profile"))
        if icc_curve is not None:
            encoding, source = icc_curve, f"PNG ICC profile '{icc_name}'"
        elif "srgb" in info:
            encoding, source = "srgb", "PNG sRGB chunk"
        elif "gamma" in info and float(info["gamma"]) > 0:
            file_gamma = float(info["gamma"])
            encoding = "linear" if abs(file_gamma - 1.0) < 1e-4 else 1.0 / file_gamma
            source = f"PNG gAMA chunk ({file_gamma:g})"
        elif info.get("icc_profile"):
            raise _unrecognised_icc(path, icc_name)
        else:
            encoding, source = "srgb", "PNG default (no colour chunks)"
    return _integer_result(path, "png", samples, encoding, source, saturation)


def _read_tiff(path: Path, color: str | float, saturation: float | None) -> Image:
    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            photometric = int(page.photometric)
            icc = page.tags.get(34675)  # InterColorProfile
            icc_bytes = bytes(icc.value) if icc is not None else None
            samples = page.asarray()
    except InputError:
        raise
    except Exception as err:  # tifffile raises several types for truncated/corrupt data
        raise InputError(
            f"{path}: truncated or corrupt TIFF file ({err}); re-export the frame"
        ) from None
    if photometric in (0, 1):  # MINISWHITE, MINISBLACK
        raise InputError(
            f"{path}: greyscale image; solargonio needs colour (RGB) frames to separate "
            "diffuse from specular reflection"
        )
    if photometric not in (2, 3):  # RGB, PALETTE (tifffile expands the palette)
        raise InputError(
            f"{path}: TIFF photometric interpretation {photometric} is not RGB; "
            "convert the frames to RGB"
        )
    if samples.ndim == 3 and samples.shape[0] in (3, 4) and samples.shape[2] not in (3, 4):
        samples = np.moveaxis(samples, 0, -1)  # planar configuration "separate"
    is_float = samples.dtype.kind == "f"
    top = 1.0 if is_float else (255 if samples.dtype == np.uint8 else 65535)
    samples = _require_colour(path, samples, top)
    if color != "auto":
        encoding, source = color, "argument"
    elif is_float:
        encoding, source = "linear", "TIFF float samples"
    else:
        icc_curve, icc_name = _icc_transfer(icc_bytes)
        if icc_curve is not None:
            encoding, source = icc_curve, f"TIFF ICC profile '{icc_name}'"
        elif icc_bytes:
            raise _unrecognised_icc(path, icc_name)
        else:
            encoding, source = "srgb", "TIFF default"
    if is_float:
        bits = samples.dtype.itemsize * 8
        return _float_result(path, "tiff", samples, encoding, source, saturation, bits)
    return _integer_result(path, "tiff", samples, encoding, source, saturation)


def _read_jpeg(path: Path, color: str | float, saturation: float | None) -> Image:
    try:
        with PILImage.open(path) as pil:
            pil.load()
            mode = pil.mode
            icc_bytes = pil.info.get("icc_profile")
            samples = np.asarray(pil)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise InputError(
            f"{path}: truncated or corrupt JPEG file ({err}); re-export the frame"
        ) from None
    if mode in ("L", "LA", "I", "I;16", "F", "1"):
        raise InputError(
            f"{path}: greyscale image; solargonio needs colour (RGB) frames to separate "
            "diffuse from specular reflection"
        )
    if mode != "RGB":
        raise InputError(f"{path}: JPEG colour mode {mode} is not RGB; convert the frames to RGB")
    if color != "auto":
        encoding, source = color, "argument"
    else:
        icc_curve, icc_name = _icc_transfer(icc_bytes)
        if icc_curve is not None:
            encoding, source = icc_curve, f"JPEG ICC profile '{icc_name}'"
        elif icc_bytes:
            raise _unrecognised_icc(path, icc_name)
        else:
            encoding, source = "srgb", "JPEG default"
    return _integer_result(path, "jpeg", samples, encoding, source, saturation)


class _CCapture:
    """The process-wide redirection of fds 1 and 2 (and ``sys.stdout``/``sys.stderr``) behind
    `_captured_c_output`, shared by the threads inside it at once: the first one in redirects,
    the last one out restores. A thread's lines are what reached the sink while it was inside
    (with concurrent writers, theirs too: the text is only used for error messages)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.depth = 0
        self.sink = None
        self.saved: list[tuple[int, int]] = []
        self.python_side = None
        self.old_streams = None

    def enter(self) -> tuple[int, int]:
        with self.lock:
            if self.depth == 0:
                sys.stdout.flush()
                sys.stderr.flush()
                self.sink = tempfile.TemporaryFile(mode="w+b")
                self.saved = []
                try:
                    for fd in (1, 2):
                        self.saved.append((fd, os.dup(fd)))
                        os.dup2(self.sink.fileno(), fd)
                except OSError:  # no real fds (embedded interpreter): just run
                    self._restore_fds()
                # pybind11's py::print goes through sys.stdout
                self.python_side = _stdio.StringIO()
                self.old_streams = (sys.stdout, sys.stderr)
                sys.stdout = sys.stderr = self.python_side
            self.depth += 1
            return os.fstat(self.sink.fileno()).st_size, len(self.python_side.getvalue())

    def leave(self, mark: tuple[int, int]) -> list[str]:
        with self.lock:
            self.depth -= 1
            fd_text = b""
            size = os.fstat(self.sink.fileno()).st_size
            if size > mark[0]:
                fd_text = os.pread(self.sink.fileno(), size - mark[0], mark[0])
            py_text = self.python_side.getvalue()[mark[1] :]
            if self.depth == 0:
                sys.stdout, sys.stderr = self.old_streams
                self._restore_fds()
                self.sink.close()
                self.sink = self.python_side = self.old_streams = None
        text = fd_text.decode("utf-8", "replace") + "\n" + py_text
        return [line.strip() for line in text.splitlines() if line.strip()]

    def _restore_fds(self) -> None:
        for fd, copy in self.saved:
            os.dup2(copy, fd)
            os.close(copy)
        self.saved = []


_C_CAPTURE = _CCapture()


@contextlib.contextmanager
def _captured_c_output() -> Iterator[list[str]]:
    """Capture what C++ code prints on fds 1 and 2 (OpenEXR prints warnings there).

    Yields a list that receives the captured lines after the block. Without this, a corrupt
    EXR would print two stray lines, one onto stdout (which would break ``--json`` output).
    Thread-safe: threads reading or writing EXR files at once share one redirection.
    """
    lines: list[str] = []
    mark = _C_CAPTURE.enter()
    try:
        yield lines
    finally:
        lines.extend(_C_CAPTURE.leave(mark))


def _open_exr(path: Path, header_only: bool = False) -> OpenEXR.File:
    with _captured_c_output() as printed:
        try:
            exr = OpenEXR.File(str(path), separate_channels=True, header_only=header_only)
            error = None
        except Exception as err:  # RuntimeError / ValueError from the binding
            exr, error = None, err
    if error is not None:
        detail = next((line for line in printed if "EXR_ERR" in line), None)
        detail = (detail or (printed[-1] if printed else str(error))).replace(f"{path}: ", "")
        raise InputError(
            f"{path}: truncated or corrupt OpenEXR file ({detail}); re-export the frame"
        ) from None
    failures = [
        line
        for line in printed
        if any(word in line.lower() for word in ("error", "exr_err", "exception"))
    ]
    if failures:
        # OpenEXR reported a failure but did not raise: some pixel data could not be read.
        raise InputError(
            f"{path}: truncated or corrupt OpenEXR file ({failures[-1]}); re-export the frame"
        )
    for line in printed:  # harmless library notes go to stderr, never stdout
        print(f"OpenEXR: {line}", file=sys.stderr)
    return exr


def _exr_rgb_channels(path: Path, channels: Mapping[str, object]) -> tuple[list[str], str | None]:
    """Names of the R, G, B (and A) channels to use; one layer (e.g. 'diffuse.') at most."""
    names = list(channels)
    layers: dict[str, dict[str, str]] = {}
    for name in names:
        prefix, _, base = name.rpartition(".")
        if base in ("R", "G", "B", "A"):
            layers.setdefault(prefix, {})[base] = name
    complete = {k: v for k, v in layers.items() if all(c in v for c in "RGB")}
    if "" in complete:
        chosen = complete[""]
    elif len(complete) == 1:
        chosen = next(iter(complete.values()))
    else:
        if not complete and ("Y" in names or any(n.endswith(".Y") for n in names)):
            raise InputError(
                f"{path}: greyscale (Y) OpenEXR image; solargonio needs colour (RGB) frames "
                "to separate diffuse from specular reflection"
            )
        listed = ", ".join(sorted(names)) or "none"
        raise InputError(
            f"{path}: no single R, G, B channel set in the OpenEXR file (channels: {listed}); "
            "write the frame with R, G and B channels"
        )
    return [chosen["R"], chosen["G"], chosen["B"]], chosen.get("A")


def _read_exr_image(path: Path, color: str | float, saturation: float | None) -> Image:
    exr = _open_exr(path)
    try:
        header = exr.header()
        channels = exr.channels()
    except Exception as err:
        raise InputError(
            f"{path}: truncated or corrupt OpenEXR file ({err}); re-export the frame"
        ) from None
    rgb_names, alpha_name = _exr_rgb_channels(path, channels)
    planes = [np.asarray(channels[n].pixels) for n in rgb_names]
    half = all(p.dtype == np.float16 for p in planes)
    values = np.stack([p.astype(np.float32, copy=False) for p in planes], axis=-1)
    if alpha_name is not None:
        alpha = np.asarray(channels[alpha_name].pixels).astype(np.float32)
        transparent = int(np.count_nonzero(alpha != 1.0))
        if transparent:
            raise InputError(
                f"{path}: RGBA image with {transparent} non-opaque pixels; solargonio needs "
                "opaque RGB frames (flatten the image or remove its alpha channel)"
            )
    if color != "auto":
        encoding, source = color, "argument"
    else:
        encoding, source = "linear", "OpenEXR (scene-linear)"
    if saturation is None and "saturationLevel" in header:
        try:
            saturation = float(header["saturationLevel"])
        except (TypeError, ValueError):
            raise InputError(
                f"{path}: header attribute saturationLevel={header['saturationLevel']!r} is "
                "not a number"
            ) from None
    return _float_result(path, "exr", values, encoding, source, saturation, 16 if half else 32)


_READERS = {"png": _read_png, "tiff": _read_tiff, "jpeg": _read_jpeg, "exr": _read_exr_image}


def read_image(
    path: str | os.PathLike, color: str | float = "auto", saturation: float | None = None
) -> Image:
    """Read one colour frame as float32 linear radiance.

    Parameters
    ----------
    path : path
        A PNG, TIFF, JPEG or OpenEXR file (the format is taken from the file's signature).
    color : {"auto", "linear", "srgb"} or float
        Transfer curve of the stored values, or ``"auto"`` to take it from the format's
        metadata (see the module notes for the rules).
    saturation : float, optional
        Linear level [frame units] at or above which a sample counts as clipped; by default the
        format's top code (JPEG: code 250) or an EXR's ``saturationLevel`` attribute.

    Returns
    -------
    Image

    Raises
    ------
    InputError
        Unreadable, truncated or non-image file; greyscale or non-opaque RGBA image; NaN or
        infinite samples; an unsupported sample type; a bad ``color``. The message names the file.
    """
    path = Path(path)
    encoding = _parse_color(color)
    if saturation is not None and not (math.isfinite(saturation) and saturation > 0):
        raise InputError(f"saturation={saturation!r}: give a finite level > 0 (linear units)")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not an image file")
    fmt = _format_of(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tifffile/Pillow chatter; real problems raise
        return _READERS[fmt](path, encoding, saturation)


def read_stack(
    paths_or_folder: str | os.PathLike | Iterable[str | os.PathLike],
    color: str | float = "auto",
    saturation: float | None = None,
) -> ImageStack:
    """Read a sequence of frames into one (F, H, W, 3) float32 array, with a progress bar.

    Parameters
    ----------
    paths_or_folder : path or iterable of paths
        A folder (frames found by `list_frames`) or the frame files in order.
    color, saturation
        As for `read_image`, applied to every frame.

    Returns
    -------
    ImageStack

    Raises
    ------
    InputError
        No frames; a frame that `read_image` rejects; frames of different sizes (the message
        names the first offending file, its size and the first frame's).
    """
    if isinstance(paths_or_folder, (str, os.PathLike)):
        paths = list_frames(paths_or_folder)
    else:
        paths = [Path(p) for p in paths_or_folder]
        if not paths:
            raise InputError("no frames given; pass at least one image file")
    frames: np.ndarray | None = None
    saturated: np.ndarray | None = None
    encodings: list[str] = []
    depths: list[int] = []
    for index, path in enumerate(progress(paths, desc="reading frames", unit="frame")):
        image = read_image(path, color=color, saturation=saturation)
        if frames is None:
            # One allocation for the whole stack; each frame is copied in once.
            frames = np.empty((len(paths), *image.pixels.shape), dtype=np.float32)
            saturated = np.empty((len(paths), *image.pixels.shape[:2]), dtype=bool)
        elif image.pixels.shape != frames.shape[1:]:
            raise InputError(
                f"{path}: frame size {image.width}x{image.height} differs from "
                f"{paths[0].name}'s {frames.shape[2]}x{frames.shape[1]} (width x height); "
                "all frames of a sequence must have one size"
            )
        frames[index] = image.pixels
        saturated[index] = image.saturated
        encodings.append(image.color_encoding)
        depths.append(image.bit_depth)
    return ImageStack(frames, saturated, paths, encodings, depths)


def read_exr(path: str | os.PathLike) -> tuple[np.ndarray, dict]:
    """Read an OpenEXR file's first part as it is stored (no checks on the values).

    Parameters
    ----------
    path : path
        An OpenEXR file.

    Returns
    -------
    array : numpy.ndarray
        ``(H, W)`` for a single channel; ``(H, W, 3)`` for R, G, B and ``(H, W, 4)`` for
        R, G, B, A (of the unnamed layer); otherwise ``(H, W, C)`` with channels in sorted
        name order. float32 for HALF/FLOAT channels, uint32 for UINT channels.
    header : dict
        The header attributes as the OpenEXR package returns them, except ``"channels"``,
        which is the list of channel names in the array's last-axis order.

    Raises
    ------
    InputError
        Missing, truncated or corrupt file.
    """
    path = Path(path)
    if _format_of(path) != "exr":
        raise InputError(f"{path}: not an OpenEXR file")
    exr = _open_exr(path)
    try:
        header = dict(exr.header())
        channels = exr.channels()
    except Exception as err:
        raise InputError(f"{path}: truncated or corrupt OpenEXR file ({err})") from None
    names = sorted(channels)
    if all(c in channels for c in "RGB"):
        names = ["R", "G", "B"] + (["A"] if "A" in channels else [])
        names += sorted(n for n in channels if n not in names)
    planes = []
    for name in names:
        plane = np.asarray(channels[name].pixels)
        planes.append(plane if plane.dtype == np.uint32 else plane.astype(np.float32))
    if len({p.dtype for p in planes}) > 1:
        planes = [p.astype(np.float32) for p in planes]
    array = planes[0].copy() if len(planes) == 1 else np.stack(planes, axis=-1)
    header["channels"] = names
    return array, header


# ----------------------------------------------------------------------------- writers


def _header_value(key: str, value: object) -> object:
    """Convert a Python value to a type the OpenEXR package stores as an attribute."""
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, str):
        return value
    if isinstance(value, (datetime, date)):
        return value.isoformat()
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "f":
            return value.astype(np.float32 if value.ndim == 2 else np.float64)
        if value.dtype.kind in "iu":
            return value.astype(np.int32)
    if isinstance(value, (list, tuple)):
        if all(isinstance(v, str) for v in value):
            return list(value)
        if all(isinstance(v, (int, float, np.integer, np.floating)) for v in value):
            if len(value) in (2, 3):  # OpenEXR v2f / v3f
                return np.asarray(value, dtype=np.float64)
            return [float(v) for v in value]  # floatvector
    if isinstance(value, Mapping):
        return json.dumps(value, default=str)
    raise TypeError(f"EXR header attribute {key!r}: cannot store a {type(value).__name__}")


def _channel_plane(array: np.ndarray, half: bool) -> np.ndarray:
    if array.dtype.kind == "b" or array.dtype.kind == "u" or array.dtype.kind == "i":
        if array.dtype.kind == "i" and array.size and array.min() < 0:
            return np.ascontiguousarray(array, dtype=np.float32)
        return np.ascontiguousarray(array, dtype=np.uint32)  # flags and counts stay exact
    return np.ascontiguousarray(array, dtype=np.float16 if half else np.float32)


def write_exr(
    path: str | os.PathLike,
    array: np.ndarray | Mapping[str, np.ndarray],
    channels: Sequence[str] | None = None,
    header: Mapping[str, object] | None = None,
    *,
    half: bool = False,
    compression: str = "zip",
) -> Path:
    """Write an array to an OpenEXR file atomically.

    Parameters
    ----------
    path : path
        Destination (``.exr``); parent folders are created.
    array : numpy.ndarray or mapping name -> (H, W) array
        ``(H, W)``: one channel, named ``"Y"`` unless `channels` says otherwise;
        ``(H, W, 3)``: ``R, G, B`` by default; ``(H, W, C)``: `channels` must name the C
        channels. A mapping gives each channel by name. Float data are written as FLOAT
        (or HALF with ``half=True``); bool and unsigned/non-negative integer data as UINT,
        so flag bits and counts survive exactly. NaN is written as NaN (unknown).
    channels : sequence of str, optional
        Channel names for the last axis.
    header : mapping, optional
        Extra header attributes: str, int, float, datetime (ISO string), sequences of 2 or 3
        numbers (v2f/v3f), other number sequences (float vectors), lists of str, 3x3/4x4
        float arrays (matrices), mappings (stored as a JSON string).
    half : bool
        Store float channels as 16-bit half floats.
    compression : {"zip", "zips", "piz", "none", "rle", "pxr24", "dwaa", "dwab"}
        Lossless unless pxr24/dwa*.

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    if isinstance(array, Mapping):
        planes = {str(k): np.asarray(v) for k, v in array.items()}
        if channels is not None:
            raise TypeError("write_exr: give channel names either as mapping keys or channels=")
    else:
        data = np.asarray(array)
        if data.ndim == 2:
            names = list(channels) if channels is not None else ["Y"]
            if len(names) != 1:
                raise ValueError(f"write_exr: a 2-D array is one channel, got names {names}")
            planes = {names[0]: data}
        elif data.ndim == 3:
            count = data.shape[2]
            if channels is None:
                if count != 3:
                    raise ValueError(
                        f"write_exr: an (H, W, {count}) array needs channels= with {count} names"
                    )
                channels = ["R", "G", "B"]
            names = list(channels)
            if len(names) != count:
                raise ValueError(
                    f"write_exr: {len(names)} channel names for {count} channels: {names}"
                )
            planes = {name: data[..., i] for i, name in enumerate(names)}
        else:
            raise ValueError(f"write_exr: expected an (H, W) or (H, W, C) array, got {data.shape}")
    shapes = {p.shape for p in planes.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"write_exr: channels must be 2-D and of one size, got {shapes}")
    if len(planes) != len(set(planes)):
        raise ValueError("write_exr: duplicate channel names")
    compressions = {
        "none": OpenEXR.NO_COMPRESSION,
        "zip": OpenEXR.ZIP_COMPRESSION,
        "zips": OpenEXR.ZIPS_COMPRESSION,
        "piz": OpenEXR.PIZ_COMPRESSION,
        "rle": OpenEXR.RLE_COMPRESSION,
        "pxr24": OpenEXR.PXR24_COMPRESSION,
        "dwaa": OpenEXR.DWAA_COMPRESSION,
        "dwab": OpenEXR.DWAB_COMPRESSION,
    }
    if compression not in compressions:
        raise ValueError(
            f"write_exr: compression={compression!r}; choose one of {sorted(compressions)}"
        )
    exr_header: dict[str, object] = {
        "compression": compressions[compression],
        "type": OpenEXR.scanlineimage,
    }
    for key, value in (header or {}).items():
        exr_header[str(key)] = _header_value(str(key), value)
    if (
        not half
        and not isinstance(array, Mapping)
        and list(planes) == ["R", "G", "B"]
        and data.dtype == np.float32
        and data.flags.c_contiguous
    ):
        # The binding reads an interleaved (H, W, 3) array as R, G, B itself: the same file
        # bytes without three plane copies (a 1 MP frame is 12 MB of temporaries).
        exr_channels = {"RGB": data}
    else:
        exr_channels = {name: _channel_plane(plane, half) for name, plane in planes.items()}
    with atomic_write(path) as tmp:
        with _captured_c_output() as printed:
            try:
                OpenEXR.File(exr_header, exr_channels).write(str(tmp))
                error = None
            except Exception as err:
                error = err
        if error is not None:
            detail = printed[-1] if printed else str(error)
            raise OSError(f"{path}: writing the OpenEXR file failed ({detail})") from error
    return path


def write_png_preview(
    path: str | os.PathLike,
    image: np.ndarray,
    *,
    white: float | None = None,
    percentile: float = 99.5,
    srgb: bool = True,
    mask: np.ndarray | None = None,
) -> Path:
    """Write a tone-mapped 8-bit sRGB PNG preview of a linear image, atomically.

    Parameters
    ----------
    path : path
        Destination (``.png``); parent folders are created.
    image : (H, W) or (H, W, 3) array
        Linear values; negative values show as black.
    white : float, optional
        The linear value shown as white. By default the `percentile` of the finite values
        (over `mask` if given), so a few hot pixels or highlights do not darken the preview.
        Maps of known range (confidence in [0, 1]) should pass ``white=1.0``.
    percentile : float
        Percentile [0-100] used for `white` when it is not given.
    srgb : bool
        Encode with the sRGB curve (True, for radiance) or linearly (False, for data maps).
    mask : (H, W) bool, optional
        Pixels outside are shown black and ignored for the exposure.

    Returns
    -------
    Path
        ``path``.

    Notes
    -----
    NaN (unknown) pixels are shown in magenta (`NAN_PREVIEW_RGB`), never as a plausible value.
    The PNG carries an sRGB chunk when ``srgb`` is True and a gAMA of 1.0 otherwise.
    """
    path = Path(path)
    data = np.asarray(image, dtype=np.float32)
    if data.ndim == 2:
        data = data[..., None]
    if data.ndim != 3 or data.shape[2] not in (1, 3):
        raise ValueError(f"write_png_preview: expected (H, W) or (H, W, 3), got {image.shape}")
    unknown = ~np.isfinite(data).all(axis=2)
    inside = np.ones(data.shape[:2], dtype=bool) if mask is None else np.asarray(mask, bool)
    if inside.shape != data.shape[:2]:
        raise ValueError(f"write_png_preview: mask shape {inside.shape} != image {data.shape[:2]}")
    if white is None:
        sample = data[inside & ~unknown]
        sample = sample[sample > 0]
        white = float(np.percentile(sample, percentile)) if sample.size else 1.0
        if not white > 0:
            white = 1.0
    scaled = np.clip(np.nan_to_num(data / np.float32(white), nan=0.0, posinf=1.0), 0.0, 1.0)
    encoded = linear_to_srgb(scaled) if srgb else scaled
    codes = np.round(encoded * 255.0).astype(np.uint8)
    if codes.shape[2] == 1:
        codes = np.repeat(codes, 3, axis=2)
    codes[~inside] = 0
    codes[unknown & inside] = NAN_PREVIEW_RGB
    pil = PILImage.fromarray(np.ascontiguousarray(codes))
    info = PngImagePlugin.PngInfo()
    if srgb:
        info.add(b"sRGB", b"\x00")
    else:
        info.add(b"gAMA", (100000).to_bytes(4, "big"))
    with atomic_write(path) as tmp:
        pil.save(tmp, format="PNG", pnginfo=info)
    return path
