"""The ``solargonio`` command line: argument parsing, progress, exit codes; no algorithms.

Each subcommand lives in its own module here with two functions:
``add_parser(subparsers)`` registers its arguments and ``run(args) -> int``
does the work by calling the pipelines. Exit codes: 0 success, 2 bad input
(one-line message on stderr), 1 an unexpected internal error.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from solargonio import progress
from solargonio.errors import InputError


def _command_modules() -> list[str]:
    """Every module of this package but this one is a subcommand (sorted)."""
    import pkgutil

    return sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_"))


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand registered."""
    from solargonio import __version__

    parser = argparse.ArgumentParser(
        prog="solargonio",
        description="Shape and reflectance from colour image sequences under the moving sun.",
    )
    parser.add_argument("--version", action="version", version=f"solargonio {__version__}")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="worker threads for the Rust kernels (default: all cores)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in _command_modules():
        module = importlib.import_module(f"solargonio.cli.{name}")
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "json", False):
        progress.set_enabled(False)
    if args.threads is not None:
        if args.threads < 1:
            print("solargonio: error: --threads must be >= 1", file=sys.stderr)
            return 2
        # Read by rayon when its global pool starts (first kernel call).
        os.environ["RAYON_NUM_THREADS"] = str(args.threads)
    try:
        return int(args.func(args) or 0)
    except InputError as err:
        print(f"solargonio: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("solargonio: interrupted", file=sys.stderr)
        return 130
