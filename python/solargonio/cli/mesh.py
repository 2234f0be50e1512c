"""``solargonio mesh``: normal map (EXR) -> height map -> mesh (PLY/OBJ).

Calls `solargonio.integrate.integrate` and `solargonio.mesh.adaptive_mesh` (or
`grid_mesh`); holds no algorithm of its own.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from solargonio._atomic import atomic_write
from solargonio.errors import InputError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "mesh",
        help="integrate a normal map into a height map and a triangle mesh",
        description=(
            "Integrate NORMALS.exr (unit normals in the OpenCV camera frame, channels "
            "R,G,B or X,Y,Z; NaN where unknown) into a height map and write a mesh "
            "(.ply binary or .obj). Heights point toward the camera, in pixels for the "
            "orthographic model."
        ),
    )
    p.add_argument("normals", type=Path, metavar="NORMALS.exr")
    p.add_argument("--out", type=Path, required=True, help="output mesh, .ply or .obj")
    p.add_argument(
        "--mask",
        type=Path,
        help="mask image (PNG/TIFF/EXR): nonzero = object (default: finite normals)",
    )
    p.add_argument(
        "--weights", type=Path, help="confidence image (EXR/TIFF, one channel, >= 0) per pixel"
    )
    p.add_argument("--colors", type=Path, help="albedo image (EXR linear RGB) for vertex colours")
    p.add_argument(
        "--max-error",
        type=float,
        default=None,
        help="vertical error bound of the adaptive mesh [height units; default 0.5 px]",
    )
    p.add_argument("--grid", action="store_true", help="full-resolution grid mesh instead")
    p.add_argument(
        "--camera",
        type=str,
        default=None,
        metavar="FX,FY,CX,CY",
        help="pinhole intrinsics [pixels]: integrate log depth, back-project vertices",
    )
    p.add_argument(
        "--reference-depth",
        type=float,
        default=1.0,
        help="pinhole: mean object depth (sets the mesh's scale) [camera units]",
    )
    p.add_argument("--robust", action="store_true", help="down-weight discontinuities")
    p.add_argument("--method", default="auto", choices=["auto", "pcg", "multigrid", "relaxation"])
    p.add_argument("--height-out", type=Path, help="also write the height map (.exr, channel Y)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.set_defaults(func=run)


def _read_exr(path: Path) -> np.ndarray:
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        from solargonio.io import read_exr
    except ImportError:
        read_exr = None
    if read_exr is not None:
        arr, _ = read_exr(path)
        return np.asarray(arr, dtype=np.float32)
    import OpenEXR

    try:
        channels = OpenEXR.File(str(path), separate_channels=True).channels()
    except Exception as err:
        raise InputError(f"{path}: not a readable OpenEXR file ({err})") from None
    names = sorted(channels)
    for trio in (["R", "G", "B"], ["X", "Y", "Z"]):
        if all(c in channels for c in trio):
            names = trio
    planes = [np.asarray(channels[n].pixels, dtype=np.float32) for n in names]
    return planes[0] if len(planes) == 1 else np.stack(planes, axis=-1)


def _read_plane(path: Path, what: str) -> np.ndarray:
    """A single-channel image (mask or weights); RGB(A) files use their first channel."""
    if path.suffix.lower() == ".exr":
        arr = _read_exr(path)
    else:
        if not path.is_file():
            raise InputError(f"{path}: file not found")
        try:
            if path.suffix.lower() in (".tif", ".tiff"):
                import tifffile

                arr = tifffile.imread(path)
            else:
                from PIL import Image

                with Image.open(path) as im:
                    arr = np.asarray(im)
        except Exception as err:
            raise InputError(f"{path}: cannot read the {what} image ({err})") from None
    arr = np.asarray(arr)
    if arr.ndim == 3:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise InputError(f"{path}: the {what} must be a single-channel image")
    return arr


def _write_height(path: Path, height: np.ndarray) -> None:
    if path.suffix.lower() != ".exr":
        raise InputError(f"--height-out {path}: must end in .exr")
    try:
        from solargonio.io import write_exr
    except ImportError:
        write_exr = None
    if write_exr is not None:
        write_exr(path, height.astype(np.float32), channels=["Y"])
        return
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_write(path) as tmp:
        OpenEXR.File(header, {"Y": np.ascontiguousarray(height, dtype=np.float32)}).write(str(tmp))


def run(args: argparse.Namespace) -> int:
    from solargonio.integrate import integrate
    from solargonio.mesh import adaptive_mesh, grid_mesh

    if args.out.suffix.lower() not in (".ply", ".obj"):
        raise InputError(f"--out {args.out}: must end in .ply or .obj")
    if args.height_out is not None and args.height_out.suffix.lower() != ".exr":
        raise InputError(f"--height-out {args.height_out}: must end in .exr")
    camera = None
    if args.camera is not None:
        try:
            camera = tuple(float(v) for v in args.camera.split(","))
        except ValueError:
            raise InputError(f"--camera {args.camera!r}: give FX,FY,CX,CY in pixels") from None
    normals = _read_exr(args.normals)
    if normals.ndim != 3 or normals.shape[2] < 3:
        raise InputError(
            f"{args.normals}: expected a 3-channel normal map (R,G,B or X,Y,Z), got shape {normals.shape}"
        )
    normals = normals[..., :3]
    shape = normals.shape[:2]
    mask = None
    if args.mask is not None:
        m = _read_plane(args.mask, "mask")
        if m.shape != shape:
            raise InputError(f"{args.mask}: mask is {m.shape}, the normals are {shape}")
        mask = m > 0
    weights = None
    if args.weights is not None:
        weights = _read_plane(args.weights, "weights").astype(np.float32)
        if weights.shape != shape:
            raise InputError(
                f"{args.weights}: weights are {weights.shape}, the normals are {shape}"
            )
    colors = None
    if args.colors is not None:
        colors = _read_exr(args.colors)
        if colors.ndim != 3 or colors.shape[:2] != shape:
            raise InputError(f"{args.colors}: expected an RGB image of size {shape}")
        colors = colors[..., :3]

    t0 = time.perf_counter()
    result = integrate(
        normals,
        mask,
        weights=weights,
        camera=camera,
        method=args.method,
        robust=args.robust,
        reference_depth=args.reference_depth,
    )
    t1 = time.perf_counter()
    if args.grid:
        mesh = grid_mesh(result, normals=normals, colors=colors)
    else:
        mesh = adaptive_mesh(result, max_error=args.max_error, normals=normals, colors=colors)
    t2 = time.perf_counter()
    # Both outputs are complete in memory before either file is written.
    if args.height_out is not None:
        _write_height(args.height_out, result.height)
    mesh.save(args.out)
    summary = {
        "mesh": str(args.out),
        "height": None if args.height_out is None else str(args.height_out),
        "vertices": mesh.n_vertices,
        "triangles": mesh.n_triangles,
        "max_error": mesh.max_error,
        "frame": mesh.frame,
        "n_components": result.n_components,
        "component_sizes": [int(s) for s in result.component_sizes],
        "method": result.method,
        "iterations": result.iterations,
        "converged": result.converged,
        "residual_rms": result.residual_rms,
        "integrate_s": round(t1 - t0, 4),
        "mesh_s": round(t2 - t1, 4),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"{args.out}: {mesh.n_triangles} triangles, {mesh.n_vertices} vertices, "
            f"max error {mesh.max_error:.3g}; {result.n_components} component(s), "
            f"{result.method} {result.iterations} iterations",
            file=sys.stderr,
        )
    return 0
