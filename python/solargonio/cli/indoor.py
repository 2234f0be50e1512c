"""``solargonio indoor``: a moving-light rig folder -> normals, reflectance, height, report.

Calls `solargonio.indoor.run_indoor` and `IndoorResult.save`; holds no algorithm of its own.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from solargonio.errors import InputError


def _probe(text: str) -> tuple[int, int]:
    try:
        x, y = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give a pixel as x,y (integers)") from None
    return x, y


def _rgb(text: str) -> tuple[float, float, float]:
    try:
        r, g, b = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give the light colour as R,G,B") from None
    return r, g, b


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "indoor",
        help="indoor moving-light rig (thesis Sec 3.5): normals, K_D, K_S, roughness, height",
        description=(
            "Fit the Torrance-Sparrow model per pixel to a sequence taken with a light "
            "moving in a plane through the viewing direction (FOLDER: frames + rig.toml). "
            "Writes OUT/normals.exr, params.exr, uncertainty.exr, height.exr, joint.exr, "
            "report.json and report.html. Normals are in-plane only (the thesis's 2-D limit)."
        ),
    )
    p.add_argument("folder", type=Path, metavar="FOLDER")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument(
        "--probe",
        type=_probe,
        action="append",
        default=[],
        metavar="X,Y",
        help="pixel whose curves go into the report (repeatable; default: chosen automatically)",
    )
    p.add_argument(
        "--illuminant",
        type=_rgb,
        default=None,
        metavar="R,G,B",
        help="the light's colour (default: rig.toml's, else estimated from the frames)",
    )
    p.add_argument(
        "--detect-sigma",
        type=float,
        default=5.0,
        help="significance for a reflection component to count as present [std devs]",
    )
    p.add_argument(
        "--color",
        default=None,
        help="transfer function of the frames: auto, linear, srgb or a gamma (default: rig.toml)",
    )
    p.add_argument("--json", action="store_true", help="print report.json's summary on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from solargonio.indoor import run_indoor

    color = args.color
    if color is not None and color not in ("auto", "linear", "srgb"):
        try:
            color = float(color)
        except ValueError:
            raise InputError(
                f"--color {args.color!r}: give auto, linear, srgb or a gamma"
            ) from None
    result = run_indoor(
        args.folder,
        illuminant=args.illuminant,
        probes=args.probe,
        detect_sigma=args.detect_sigma,
        color=color,
    )
    result.save(args.out)
    rep = json.loads((args.out / "report.json").read_text())
    if args.json:
        summary = {k: v for k, v in rep.items() if k not in ("angles_deg", "flag_bits", "rig")}
        summary["out"] = str(args.out)
        json.dump(summary, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        sep = rep["separated"]
        print(
            f"{args.out}: normals at {sep['pixels_with_normal']} of {rep['mask_pixels']} object "
            f"pixels; materials {sep['materials']}; illuminant {rep['illuminant_source']}"
        )
    return 0
