"""Separate a folder of frames into diffuse and specular reflection, results to a folder.

The work behind ``solargonio separate``: read the frames (`solargonio.io`), obtain the
illuminant colour (given, or estimated with `solargonio.estimate_illuminant`, thesis
Sec 3.3.2), run the goniochromatic separation (`solargonio.separate`, Sec 3.2-3.4), and write
everything into one result directory at once (`solargonio._atomic.OutputDir`). Every check on
the inputs runs before anything is written, so bad input leaves no output behind.

Colour encoding of the frames: the ``color`` argument if given, else the ``[input] color`` of
the folder's ``scene.toml`` / ``rig.toml`` (the timelapse and rig folder contracts, issues 3
and 6), else ``"auto"`` (the format's metadata, see `solargonio.io`).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image as PILImage
from PIL import UnidentifiedImageError

from solargonio import io as sio
from solargonio._atomic import OutputDir, atomic_write
from solargonio.errors import InputError

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser, packaged
    import tomli as tomllib

__all__ = [
    "SeparationRun",
    "folder_color",
    "folder_illuminant",
    "jsonable",
    "parse_illuminant",
    "read_mask",
    "separate_folder",
    "summarise",
]

#: Folder description files whose ``[input] color`` says how the frames are encoded.
FOLDER_DESCRIPTIONS = ("scene.toml", "rig.toml")


@dataclass
class SeparationRun:
    """What `separate_folder` did.

    Attributes
    ----------
    summary : dict
        JSON-ready summary (see `summarise`); also written as ``summary.json``.
    separation : solargonio.Separation
        The separation itself (arrays), for callers that go on computing.
    stack : solargonio.io.ImageStack
        The frames read.
    mask : (H, W) bool or None
        The object mask used.
    """

    summary: dict
    separation: object
    stack: sio.ImageStack
    mask: np.ndarray | None = None
    outputs: list[str] = field(default_factory=list)


def parse_illuminant(text: str | Sequence[float], name: str = "--illuminant") -> np.ndarray:
    """Parse ``"R,G,B"`` (or three numbers) into a unit-sum float32 colour.

    Raises
    ------
    InputError
        Not three finite numbers, or a part that is zero or negative (a light colour has
        positive energy in every band; zero would make K_S parallel to a colour axis).
    """
    if isinstance(text, str):
        parts = [p for p in text.replace(";", ",").split(",") if p.strip()]
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise InputError(
                f"{name} {text!r}: give three numbers R,G,B, e.g. {name} 1.0,0.95,0.85"
            ) from None
    else:
        values = [float(v) for v in text]
    shown = text if isinstance(text, str) else ",".join(f"{v:g}" for v in values)
    if len(values) != 3:
        raise InputError(f"{name} {shown}: give exactly three numbers R,G,B, got {len(values)}")
    if not all(math.isfinite(v) for v in values):
        raise InputError(f"{name} {shown}: every part must be a finite number")
    if min(values) <= 0:
        raise InputError(
            f"{name} {shown}: every part must be > 0 (a light colour has energy in all three bands)"
        )
    rgb = np.asarray(values, dtype=np.float64)
    return (rgb / rgb.sum()).astype(np.float32)


def folder_color(folder: str | os.PathLike) -> str | None:
    """The ``[input] color`` of a folder's scene.toml / rig.toml, or None."""
    folder = Path(folder)
    for name in FOLDER_DESCRIPTIONS:
        path = folder / name
        if not path.is_file():
            continue
        try:
            data = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
            raise InputError(f"{path}: not valid TOML ({err})") from None
        color = data.get("input", {}).get("color")
        if color is not None:
            if not isinstance(color, (str, int, float)):
                raise InputError(f"{path}: [input] color must be a string or a number")
            return str(color)
    return None


def folder_illuminant(folder: str | os.PathLike) -> np.ndarray | None:
    """The light colour ``[light] illuminant`` of a folder's rig.toml (issue 6), or None."""
    path = Path(folder) / "rig.toml"
    if not path.is_file():
        return None
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: not valid TOML ({err})") from None
    raw = data.get("light", {}).get("illuminant")
    if raw is None:
        return None
    if not isinstance(raw, list) or not all(isinstance(v, (int, float)) for v in raw):
        raise InputError(f"{path}: [light] illuminant must be three numbers [R, G, B]")
    return parse_illuminant([float(v) for v in raw], name=f"{path}: [light] illuminant")


def read_mask(path: str | os.PathLike, shape: tuple[int, int]) -> np.ndarray:
    """Read an object mask image: nonzero (or, with alpha, opaque) pixels are the object.

    Parameters
    ----------
    path : path
        A PNG (or any Pillow-readable image), greyscale, RGB or with alpha. With an alpha
        channel that is not all opaque, alpha > 0 selects the object; otherwise any nonzero
        channel does.
    shape : (H, W)
        The frames' size; the mask must match it.

    Raises
    ------
    InputError
        Missing or unreadable file, a size other than the frames', or no pixel selected.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"--mask {path}: no such file")
    try:
        with PILImage.open(path) as pil:
            pil.load()
            data = np.asarray(pil)
            mode = pil.mode
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise InputError(f"--mask {path}: unreadable image ({err})") from None
    if data.shape[:2] != tuple(shape):
        raise InputError(
            f"--mask {path}: mask size {data.shape[1]}x{data.shape[0]} differs from the frames' "
            f"{shape[1]}x{shape[0]} (width x height)"
        )
    if (
        data.ndim == 3
        and mode in ("RGBA", "LA")
        and not (data[..., -1] == data[..., -1].max()).all()
    ):
        mask = data[..., -1] > 0
    elif data.ndim == 3:
        channels = data.shape[2] - (1 if mode in ("RGBA", "LA") else 0)
        mask = (data[..., :channels] > 0).any(axis=2)
    else:
        mask = data > 0
    if not mask.any():
        raise InputError(f"--mask {path}: the mask selects no pixel (all zero)")
    return np.ascontiguousarray(mask, dtype=bool)


def summarise(
    separation,
    stack: sio.ImageStack,
    mask: np.ndarray | None,
    illuminant_info: dict,
    color: str,
) -> dict:
    """JSON-ready numbers about a separation (what the CLI prints).

    ``separated_fraction``: share of the (masked) pixels that were actually split, i.e. not
    flagged unseparated (K_D parallel to K_S, too few valid samples, dark, ...).
    ``median_confidence``: median of the confidence map over the same pixels, NaN ignored
    (unseparated pixels have confidence 0); ``median_confidence_separated``: over the split
    pixels only.
    """
    frames, height, width = stack.frames.shape[:3]
    inside = np.ones((height, width), bool) if mask is None else mask
    pixels = int(inside.sum())
    unseparated = _unseparated(separation)
    separated = inside & ~unseparated
    confidence_map = np.asarray(separation.confidence, dtype=np.float64)
    confidence = confidence_map[inside]
    confidence = confidence[np.isfinite(confidence)]
    confidence_separated = confidence_map[separated]
    confidence_separated = confidence_separated[np.isfinite(confidence_separated)]
    encodings = sorted(set(stack.color_encodings))
    return {
        "frames": int(frames),
        "width": int(width),
        "height": int(height),
        "pixels": pixels,
        "separated_pixels": int(separated.sum()),
        "separated_fraction": float(separated.sum() / pixels) if pixels else 0.0,
        "median_confidence": float(np.median(confidence)) if confidence.size else float("nan"),
        "median_confidence_separated": float(np.median(confidence_separated))
        if confidence_separated.size
        else float("nan"),
        "saturated_fraction": float(stack.saturated[:, inside].mean()) if pixels else 0.0,
        "illuminant": illuminant_info,
        "color": color,
        "color_encodings": encodings,
        "bit_depths": sorted(set(stack.bit_depths)),
    }


def _unseparated(separation) -> np.ndarray:
    """(H, W) bool: pixels the separation left unsplit (its documented flag bit)."""
    from solargonio.separation import FLAG_UNSEPARATED

    return (np.asarray(separation.flags) & FLAG_UNSEPARATED) != 0


def separate_folder(
    folder: str | os.PathLike,
    out: str | os.PathLike,
    *,
    illuminant: str | Sequence[float] | np.ndarray | None = None,
    mask: str | os.PathLike | np.ndarray | None = None,
    color: str | float | None = None,
    saturation: float | None = None,
    previews: bool = True,
    estimate: bool = False,
) -> SeparationRun:
    """Read a folder of frames, separate diffuse from specular reflection, write the results.

    Parameters
    ----------
    folder : path
        Frames in ``folder/frames/`` or at its top level (`solargonio.io.list_frames`).
    out : path
        Result directory; written all at once when everything succeeded.
    illuminant : "R,G,B", (3,) or (F, 3) array, optional
        The light's colour (K_S direction). None: the folder's rig.toml ``[light]
        illuminant`` if it has one, else estimated from the frames (Sec 3.3.2); when the
        scene does not allow that, a `DegenerateSceneError` says to give it.
    mask : path or (H, W) bool array, optional
        Object pixels; others are left out (NaN / flagged in the outputs).
    color : str or float, optional
        Colour encoding of the frames (see module notes for the default).
    saturation : float, optional
        Linear clip level [frame units] (see `solargonio.io.read_image`).
    previews : bool
        Also write PNG previews (``preview/``, see `solargonio.Separation.save`).
    estimate : bool
        Estimate the colour from the frames even when rig.toml gives one (not with
        ``illuminant``).

    Returns
    -------
    SeparationRun
    """
    import solargonio

    folder = Path(folder)
    out = Path(out)
    started = time.perf_counter()
    if illuminant is None:
        known = None
    elif isinstance(illuminant, np.ndarray) and illuminant.ndim == 2:
        known = np.asarray(illuminant, dtype=np.float64)
        if known.shape[1] != 3 or not (np.isfinite(known).all() and (known > 0).all()):
            raise InputError(
                "illuminant: per-frame colours must be (F, 3) with every part finite and > 0"
            )
        known = (known / known.sum(axis=1, keepdims=True)).astype(np.float32)
    else:
        known = parse_illuminant(illuminant)
    if known is not None and estimate:
        raise InputError("give either --illuminant or --estimate-illuminant, not both")
    paths = sio.list_frames(folder)
    source = "given"
    if known is None and not estimate:
        known = folder_illuminant(folder)
        source = "rig.toml [light] illuminant"
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    if out.resolve() in {folder.resolve(), paths[0].parent.resolve()}:
        raise InputError(
            f"--out {out}: is the input folder; write the results to a folder of their own"
        )
    if color is None:
        color = folder_color(folder) or "auto"
    stack = sio.read_stack(paths, color=color, saturation=saturation)
    height, width = stack.frames.shape[1:3]
    if known is not None and known.ndim == 2 and known.shape[0] != len(stack):
        raise InputError(f"illuminant: {known.shape[0]} per-frame colours for {len(stack)} frames")
    if mask is None:
        mask_array = None
    elif isinstance(mask, np.ndarray):
        if mask.shape != (height, width):
            raise InputError(f"mask: shape {mask.shape} differs from the frames' {(height, width)}")
        mask_array = np.ascontiguousarray(mask, dtype=bool)
    else:
        mask_array = read_mask(mask, (height, width))

    if known is None:
        estimate = solargonio.estimate_illuminant(
            stack.frames, mask=mask_array, saturated=stack.saturated
        )
        rgb = np.asarray(estimate.rgb, dtype=np.float32)
        illuminant_info = {"source": "estimated", **estimate.to_dict()}
        illuminant_info["rgb"] = [float(v) for v in rgb]
    else:
        rgb = known
        mean = rgb if rgb.ndim == 1 else rgb.mean(axis=0)
        illuminant_info = {
            "rgb": [float(v) for v in mean / mean.sum()],
            "source": source if rgb.ndim == 1 else "given per frame",
        }
    separation = solargonio.separate(
        stack.frames, illuminant=rgb, mask=mask_array, saturated=stack.saturated
    )
    summary = summarise(separation, stack, mask_array, illuminant_info, str(color))
    summary["input"] = str(folder)
    summary["flag_counts"] = separation.summary()["flag_counts"]
    with OutputDir(out) as staging:
        separation.save(
            staging, frame_names=[p.stem for p in stack.paths], previews=6 if previews else 0
        )
        outputs = sorted(str(p.relative_to(staging)) for p in staging.rglob("*") if p.is_file())
        summary["output"] = str(out)
        summary["outputs"] = len(outputs) + 1
        summary["seconds"] = round(time.perf_counter() - started, 3)
        with atomic_write(staging / "summary.json") as tmp:
            tmp.write_text(json.dumps(jsonable(summary), indent=2) + "\n")
    return SeparationRun(summary, separation, stack, mask_array, outputs + ["summary.json"])


def jsonable(value):
    """Plain JSON types; non-finite floats become None (JSON has no NaN)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(float(value)) else None
    if isinstance(value, Path):
        return str(value)
    return value
