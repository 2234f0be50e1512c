"""``solargonio demo``: render a synthetic timelapse and run every stage on it."""

from __future__ import annotations

import argparse
import json
import sys


def add_parser(subparsers) -> None:
    from solargonio.demo import DEFAULT_FRAMES, DEFAULT_SIZE

    p = subparsers.add_parser(
        "demo",
        help="run every stage on a built-in synthetic outdoor timelapse",
        description=(
            "Render a synthetic timelapse of glossy multicoloured objects under the moving sun "
            "(with sky, noise and clipping), write it to DIR/input, run every stage that exists "
            "on it and report each one's accuracy against the ground truth (DIR/demo.json)."
        ),
    )
    p.add_argument("--out", required=True, help="demo directory")
    p.add_argument(
        "--size",
        type=int,
        default=DEFAULT_SIZE,
        help=f"image size in pixels (default {DEFAULT_SIZE})",
    )
    p.add_argument(
        "--frames",
        type=int,
        default=DEFAULT_FRAMES,
        help=f"frames over the day (default {DEFAULT_FRAMES})",
    )
    p.add_argument("--seed", type=int, default=0, help="renderer seed (default 0)")
    p.add_argument(
        "--format",
        default="png",
        choices=("png", "exr", "tiff", "jpg"),
        help="format of the input frames (default png: 16-bit linear)",
    )
    p.add_argument("--json", action="store_true", help="print demo.json on stdout")
    p.set_defaults(func=run)


def _fmt(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def run(args: argparse.Namespace) -> int:
    from solargonio.demo import run_demo

    report = run_demo(args.out, args.size, n_frames=args.frames, seed=args.seed, fmt=args.format)
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 1 if report["failed"] else 0
    scene = report["scene"]
    print(
        f"demo scene: {report['frames']} frames of {report['size']}x{report['size']}, "
        f"{scene['first_frame']} .. {scene['last_frame']}, input in {report['input']}"
    )
    for name, result in report["stages"].items():
        truth = result.get("ground_truth", {})
        parts = []
        for key, value in truth.items():
            if isinstance(value, float) or value is None:
                parts.append(f"{key.replace('_', ' ')} {_fmt(value, '.4g')}")
        print(f"  {name} ({result['seconds']:.1f} s): {result['description']}")
        if parts:
            print("    " + "; ".join(parts))
    for skipped in report["skipped"]:
        print(f"  {skipped['stage']}: skipped ({skipped['reason']})")
    for failed in report["failed"]:
        print(f"  {failed['stage']}: FAILED: {failed['error']}")
    print(f"total {report['seconds']:.1f} s; details in {args.out}/demo.json")
    return 1 if report["failed"] else 0
