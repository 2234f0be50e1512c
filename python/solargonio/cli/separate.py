"""``solargonio separate``: diffuse/specular separation of a folder of frames (thesis Ch. 3)."""

from __future__ import annotations

import argparse
import json
import sys

from solargonio.errors import InputError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "separate",
        help="split a frame sequence into diffuse and specular reflection",
        description=(
            "Separate the diffuse and specular reflection of every pixel of a colour image "
            "sequence (goniochromatic space analysis). Writes diffuse/ and specular/ frames "
            "(EXR), K_D, confidence and quality maps (EXR), PNG previews and summary.json."
        ),
    )
    p.add_argument("folder", help="folder with the frames (in frames/ or at its top level)")
    p.add_argument("--out", required=True, help="result directory (written all at once)")
    light = p.add_mutually_exclusive_group()
    light.add_argument(
        "--illuminant",
        metavar="R,G,B",
        help="the light's colour, three positive numbers (any scale), e.g. 1,0.95,0.85",
    )
    light.add_argument(
        "--estimate-illuminant",
        action="store_true",
        help="estimate the light's colour from highlights (the default without --illuminant, "
        "unless the folder's rig.toml gives [light] illuminant)",
    )
    p.add_argument("--mask", metavar="PNG", help="object mask: nonzero pixels are the object")
    p.add_argument(
        "--color",
        default=None,
        help="frame encoding: auto, linear, srgb or a gamma (default: the folder's "
        "scene.toml/rig.toml [input] color, else auto from the file metadata)",
    )
    p.add_argument(
        "--saturation",
        type=float,
        default=None,
        metavar="LEVEL",
        help="linear clip level of the sensor (default: the format's top code value)",
    )
    p.add_argument("--no-previews", action="store_true", help="skip the PNG previews")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from solargonio.separate_folder import jsonable, separate_folder

    if args.saturation is not None and not args.saturation > 0:
        raise InputError(f"--saturation {args.saturation}: give a level > 0 (linear units)")
    result = separate_folder(
        args.folder,
        args.out,
        illuminant=args.illuminant,
        mask=args.mask,
        color=args.color,
        saturation=args.saturation,
        previews=not args.no_previews,
        estimate=args.estimate_illuminant,
    )
    s = result.summary
    if args.json:
        json.dump(jsonable(s), sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    ill = s["illuminant"]
    rgb = ", ".join(f"{v:.4f}" for v in ill["rgb"])
    how = ill["source"]
    if how == "estimated":
        extra = []
        if ill.get("inliers") is not None:
            extra.append(f"{ill['inliers']} inlier lines")
        if ill.get("uncertainty") is not None:
            extra.append(f"uncertainty {ill['uncertainty']:.4f}")
        if extra:
            how += " (" + ", ".join(extra) + ")"
    print(f"separated {s['frames']} frames of {s['width']}x{s['height']} into {s['output']}")
    print(
        f"  pixels: {s['pixels']}, separated {100 * s['separated_fraction']:.1f}%, "
        f"median confidence {s['median_confidence']:.3f} "
        f"({s['median_confidence_separated']:.3f} over separated pixels), "
        f"saturated samples {100 * s['saturated_fraction']:.2f}%"
    )
    print(f"  illuminant (unit sum): {rgb}, {how}")
    print(f"  frames decoded as {', '.join(s['color_encodings'])}; {s['seconds']:.2f} s")
    return 0
