"""``solargonio run``: a timelapse folder under the sun -> normals, albedo, height, mesh, report.

Calls `solargonio.outdoor.run_outdoor`; holds no algorithm of its own. Bad input (a folder the
ingestion rejects, no sun above the horizon, the sun behind every surface, too few lit frames)
ends with a one-line message and exit code 2, and nothing is written to OUT.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from solargonio.errors import InputError


def _rgb(text: str) -> tuple[float, float, float]:
    parts = [p for p in text.replace(" ", "").split(",") if p]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(np.isfinite(v) and v > 0 for v in vals):
        raise argparse.ArgumentTypeError(
            f"--illuminant {text!r}: give three positive numbers R,G,B, e.g. 1.0,0.95,0.85"
        )
    return vals  # type: ignore[return-value]


def _box(text: str) -> tuple[int, int, int, int]:
    try:
        vals = tuple(int(p) for p in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 4:
        raise argparse.ArgumentTypeError(
            f"--sky-region {text!r}: give a box ROW0,ROW1,COL0,COL1 in pixels"
        )
    return vals  # type: ignore[return-value]


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "run",
        help="recover normals, albedo, height and a mesh from a timelapse under the sun",
        description=(
            "Run the outdoor pipeline (sky removal, highlight separation with the sun's colour, "
            "normals with per-frame irradiance, sun-path ambiguity, height, mesh) on a "
            "timelapse FOLDER (frames/ + frames.csv + scene.toml) and write OUT: normals.exr, "
            "albedo.exr, confidence.exr, flags.exr, sky.exr, height.exr, mesh.ply, diffuse/, "
            "specular/, report.json, report.html. An optional FOLDER/mask.png (white = object) "
            "restricts the object."
        ),
    )
    p.add_argument("folder", type=Path, metavar="FOLDER")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.add_argument(
        "--illuminant",
        type=_rgb,
        default=None,
        metavar="R,G,B",
        help="the sun's colour K_S (default: estimated from the highlights)",
    )
    p.add_argument(
        "--sky",
        default="auto",
        choices=["auto", "constant", "per-pixel", "normal-model", "none"],
        help="sky term: chosen by held-out residual (auto), the thesis's constant, "
        "per-pixel from shadow frames, normal-dependent, or none",
    )
    p.add_argument(
        "--sky-region",
        type=_box,
        default=None,
        metavar="R0,R1,C0,C1",
        help="box of a region in shadow for the constant sky [pixels]",
    )
    p.add_argument(
        "--min-sun-elevation",
        type=float,
        default=5.0,
        metavar="DEG",
        help="drop frames with the sun lower than this [degrees] (default 5)",
    )
    p.add_argument(
        "--per-frame-illuminant",
        default="auto",
        choices=["auto", "yes", "no"],
        help="follow the sun's colour frame by frame (auto: when the data show a drift)",
    )
    p.add_argument(
        "--normals",
        default="least-squares",
        choices=["least-squares", "thesis", "both"],
        help="normal method: robust least squares (default), the thesis's peak method, or both",
    )
    p.add_argument(
        "--highlights",
        default="auto",
        choices=["auto", "on", "off"],
        help="highlight separation: when highlights are detected (auto), always, or never",
    )
    p.add_argument(
        "--normals-input",
        default="frames",
        choices=["frames", "masked", "diffuse"],
        help="what the normal fit sees: sky-free frames (default), without the highlight "
        "samples, or the separated diffuse component (thesis EQ48)",
    )
    p.add_argument(
        "--no-ground-prior",
        dest="ground_prior",
        action="store_false",
        help="near the equinox, do not give the level ground at the bottom of the image the "
        "zenith as its normal (the level-ground prior, flag GROUND_PRIOR, is on by default "
        "and applied only where the data agree with a level plane)",
    )
    p.add_argument(
        "--no-ground-sky",
        dest="separate_ground_sky",
        action="store_false",
        help="do not give the level ground found in the mask its own sky (on by default: where "
        "its held-out lit frames prefer it; flag LEVEL_GROUND_SKY, report.json "
        "stages.shadows.level_ground)",
    )
    p.add_argument("--min-lit-frames", type=int, default=4, help="fewest lit frames per normal")
    p.add_argument("--mesh", default="grid", choices=["grid", "adaptive", "none"])
    p.add_argument("--no-html", action="store_true", help="skip report.html")
    p.set_defaults(func=run)


def run(args) -> int:
    from solargonio.outdoor import run_outdoor

    if not args.folder.exists():
        raise InputError(f"{args.folder}: folder not found")
    if args.min_lit_frames < 3:
        raise InputError(f"--min-lit-frames {args.min_lit_frames}: must be at least 3")
    if not np.isfinite(args.min_sun_elevation) or not -5.0 <= args.min_sun_elevation < 90.0:
        raise InputError(f"--min-sun-elevation {args.min_sun_elevation}: give degrees in [-5, 90)")
    result = run_outdoor(
        args.folder,
        args.out,
        sky_model=args.sky,
        sky_region=args.sky_region,
        illuminant=args.illuminant,
        per_frame_illuminant=args.per_frame_illuminant,
        highlights=args.highlights,
        normals_input=args.normals_input,
        min_sun_elevation_deg=args.min_sun_elevation,
        normals_method=args.normals,
        min_lit_frames=args.min_lit_frames,
        ground_prior=args.ground_prior,
        separate_ground_sky=args.separate_ground_sky,
        mesh=args.mesh,
        html=not args.no_html,
    )
    summary = result.summary()
    summary["out"] = str(args.out)
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        st = summary["statistics"]
        print(
            f"solargonio run: {st['pixels_with_normal']} of {st['pixels_mask']} pixels with a "
            f"normal ({100 * st['coverage']:.1f} %), sky model {st['sky_model']}, "
            f"{st['ambiguity_regions']} ambiguity regions -> {args.out}",
        )
        for s in summary["stages"]:
            if s["status"] == "skipped":
                print(f"  skipped {s['name']}: {s['reason']}")
    return 0
