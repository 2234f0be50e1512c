"""Triangle meshes from height maps: full-resolution grid and adaptive Delaunay meshes.

`grid_mesh` puts a vertex on every valid pixel and two triangles on every fully
valid 2x2 block (one on a block with three valid pixels). `adaptive_mesh`
triangulates the same region with spade's constrained Delaunay triangulation
(the mask's outline and holes are constraint edges, faces outside are removed)
and inserts the worst-fitting pixel of every face until the vertical error is
below ``max_error`` at every covered pixel: few triangles where the surface is
flat, full detail where it bends. Both run in Rust (`solargonio._core`).

Vertices get world coordinates from the camera model when one is given:
pinhole back-projection ``Z * ((u - cx)/fx, (v - cy)/fy, 1)`` from the depth,
or ``pixel_pitch * (u, v, -height)`` for an orthographic camera, in the OpenCV
camera frame (``frame="camera"``) or rotated into ENU (``frame="enu"``, needs
``camera_from_enu``; the camera is the origin). Without a camera the frame is
``"image"``: ``(u, -v, height)`` in pixel units, right-handed, z toward the
viewer, so that common viewers show the object upright and front-facing.
Per-vertex normals come from the normal map (falling back to the mesh's own
where a normal is missing), per-vertex colours from an albedo image.

`Mesh.save` writes binary little-endian PLY (the layout plyfile reads), or Wavefront OBJ
through the small writer in this module: no well-kept OBJ writer is among the
dependencies, and meshio (the candidate) does not write per-vertex colours; OBJ
is a plain text format of three record types, tested by reading it back.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from solargonio import _core
from solargonio._atomic import atomic_write
from solargonio.errors import DegenerateSceneError, InputError
from solargonio.integrate import CameraModel, Integration, camera_model

__all__ = ["Mesh", "adaptive_mesh", "grid_mesh", "read_obj"]

_FRAMES = ("image", "camera", "enu")


@dataclass
class Mesh:
    """A triangle mesh with optional per-vertex normals and colours.

    Attributes
    ----------
    vertices : ndarray (V, 3) float64
        Vertex positions in ``frame`` [``units``].
    faces : ndarray (T, 3) int32
        Vertex indices per triangle, counter-clockwise seen from outside (the side
        the normals point to, i.e. toward the camera).
    normals : ndarray (V, 3) float32 or None
        Unit vertex normals in ``frame``.
    colors : ndarray (V, 3) float32 or None
        Linear RGB per vertex (e.g. diffuse albedo), as given.
    pixels : ndarray (V, 2) int32
        ``(row, column)`` of the pixel each vertex sits on.
    frame : str
        ``"image"``, ``"camera"`` (OpenCV) or ``"enu"``.
    units : str
        ``"pixels"`` or ``"camera units"`` (those of the depth / pixel pitch).
    max_error : float
        Largest vertical error |height - mesh| over the covered valid pixels
        [height units]; 0 for a grid mesh.
    covered_pixels : int
        Valid pixels inside the meshed region.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None
    colors: np.ndarray | None
    pixels: np.ndarray
    frame: str
    units: str
    max_error: float
    covered_pixels: int

    @property
    def n_vertices(self) -> int:
        """Number of vertices."""
        return int(self.vertices.shape[0])

    @property
    def n_triangles(self) -> int:
        """Number of triangles."""
        return int(self.faces.shape[0])

    def face_normals(self) -> np.ndarray:
        """(T, 3) unit normals of the triangles by the right-hand rule."""
        v = self.vertices
        f = self.faces
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        n = np.cross(b - a, c - a)
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.where(length > 0, length, 1.0)

    def save(self, path: str | os.PathLike, *, color_scale: float | None = None) -> Path:
        """Write the mesh to ``path`` (``.ply``: binary PLY, ``.obj``: Wavefront OBJ).

        Parameters
        ----------
        path : path
            Output file; written atomically (nothing half-written on failure).
        color_scale : float, optional
            Linear colours are divided by this before sRGB encoding to 8 bits. Default:
            1, or the 99.5th percentile of the brightest channel when colours exceed 1
            (albedo in radiance units), so that viewers show them unclipped.

        Returns
        -------
        Path
            ``path``.
        """
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix not in (".ply", ".obj"):
            raise InputError(f"{path}: mesh files must end in .ply or .obj")
        rgb8 = None if self.colors is None else _srgb8(self.colors, color_scale)
        with atomic_write(path) as tmp:
            if suffix == ".ply":
                _write_ply(tmp, self, rgb8)
            else:
                _write_obj(tmp, self, rgb8)
        return path


def _srgb8(colors: np.ndarray, scale: float | None) -> np.ndarray:
    c = np.nan_to_num(np.asarray(colors, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    if scale is None:
        peak = float(np.quantile(c.max(axis=1), 0.995)) if c.size else 1.0
        scale = peak if peak > 1.0 else 1.0
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(f"color_scale: must be finite and > 0, got {scale}")
    c = np.clip(c / scale, 0.0, 1.0)
    enc = np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)
    return np.round(enc * 255).astype(np.uint8)


def _write_ply(path: Path, mesh: Mesh, rgb8: np.ndarray | None) -> None:
    """Binary little-endian PLY, the layout plyfile writes (and reads back).

    Written with numpy, not plyfile: plyfile encodes the face list property row by row in
    Python, 20 s for the 2 M triangles of a 1 MP grid mesh (bench/bench_outdoor.py part 2)
    against 0.1 s for one packed record array.
    """
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if mesh.normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if rgb8 is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(mesh.n_vertices, dtype=fields)  # packed (align=False), as PLY stores it
    vert["x"], vert["y"], vert["z"] = np.asarray(mesh.vertices).T
    if mesh.normals is not None:
        vert["nx"], vert["ny"], vert["nz"] = np.asarray(mesh.normals).T
    if rgb8 is not None:
        vert["red"], vert["green"], vert["blue"] = rgb8.T
    face = np.empty(mesh.n_triangles, dtype=[("n", "u1"), ("vertex_indices", "<i4", (3,))])
    face["n"] = 3
    face["vertex_indices"] = mesh.faces
    ply_type = {"<f4": "float", "u1": "uchar"}
    header = [
        "ply",
        "format binary_little_endian 1.0",
        f"comment solargonio mesh, frame {mesh.frame}",
    ]
    header.append(f"element vertex {mesh.n_vertices}")
    header += [f"property {ply_type[t]} {name}" for name, t in fields]
    header.append(f"element face {mesh.n_triangles}")
    header += ["property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())


def _write_obj(path: Path, mesh: Mesh, rgb8: np.ndarray | None) -> None:
    with open(path, "w", encoding="ascii") as fh:
        fh.write(f"# solargonio mesh, frame {mesh.frame}, units {mesh.units}\n")
        fh.write(f"# {mesh.n_vertices} vertices, {mesh.n_triangles} triangles\n")
        if rgb8 is not None:
            # "v x y z r g b" (colours in [0, 1]): read by MeshLab, Blender, Open3D.
            data = np.hstack([mesh.vertices, rgb8.astype(np.float64) / 255.0])
            np.savetxt(fh, data, fmt="v %.7g %.7g %.7g %.4f %.4f %.4f")
        else:
            np.savetxt(fh, mesh.vertices, fmt="v %.7g %.7g %.7g")
        one = mesh.faces.astype(np.int64) + 1  # OBJ indices are 1-based
        if mesh.normals is not None:
            np.savetxt(fh, mesh.normals, fmt="vn %.6f %.6f %.6f")
            np.savetxt(fh, np.repeat(one, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
        else:
            np.savetxt(fh, one, fmt="f %d %d %d")


def read_obj(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read back what `Mesh.save` writes to OBJ: ``(vertices, faces, normals or None)``.

    Only the subset this module writes (``v``, ``vn``, triangular ``f``) is understood.
    """
    verts, norms, faces = [], [], []
    with open(path, encoding="ascii") as fh:
        for line in fh:
            parts = line.split()
            if not parts or parts[0].startswith("#"):
                continue
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
            elif parts[0] == "vn":
                norms.append([float(x) for x in parts[1:4]])
            elif parts[0] == "f":
                faces.append([int(p.split("/")[0]) - 1 for p in parts[1:4]])
    return (
        np.asarray(verts, dtype=np.float64).reshape(-1, 3),
        np.asarray(faces, dtype=np.int64).reshape(-1, 3),
        np.asarray(norms, dtype=np.float64).reshape(-1, 3) if norms else None,
    )


def _inputs(height, mask, camera, depth, reference_depth):
    """Unpack an Integration or a height array; returns arrays and the camera model."""
    if isinstance(height, Integration):
        integ = height
        h = integ.height
        if camera is None:
            camera = integ.camera
        if depth is None:
            depth = integ.depth
        if reference_depth is None:
            reference_depth = integ.reference_depth
    else:
        h = height
    h = np.asarray(h)
    if h.ndim != 2 or h.shape[0] < 2 or h.shape[1] < 2:
        raise InputError(f"height: expected an (H, W) map with H, W >= 2, got shape {h.shape}")
    if not np.issubdtype(h.dtype, np.floating):
        raise InputError(f"height: expected a float array, got dtype {h.dtype}")
    h = np.ascontiguousarray(h, dtype=np.float32)
    m = None
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != h.shape:
            raise InputError(f"mask: expected shape {h.shape} like the height map, got {m.shape}")
        m = np.ascontiguousarray(m.astype(bool, copy=False))
    cam = camera_model(camera) if camera is not None else None
    if depth is not None:
        depth = np.asarray(depth, dtype=np.float64)
        if depth.shape != h.shape:
            raise InputError(f"depth: expected shape {h.shape} like the height map")
    return h, m, cam, depth, (1.0 if reference_depth is None else float(reference_depth))


def _assemble(
    out: dict, h, cam: CameraModel | None, depth, reference_depth, normals, colors, frame
) -> Mesh:
    hh, ww = h.shape
    pix = out["vertex_pixels"].astype(np.int64)
    rows, cols = pix // ww, pix % ww
    faces = out["faces"].astype(np.int32)
    if frame is None:
        frame = "camera" if cam is not None else "image"
    if frame not in _FRAMES:
        raise InputError(f"frame: unknown {frame!r}; use one of {', '.join(_FRAMES)}")
    u, v = cols.astype(np.float64), rows.astype(np.float64)
    hv = h[rows, cols].astype(np.float64)
    units = "pixels"
    if cam is not None and cam.kind == "pinhole":
        z = depth[rows, cols] if depth is not None else reference_depth - hv
        if not (np.isfinite(z).all() and (z > 0).all()):
            raise InputError(
                "depth: pinhole back-projection needs a finite depth > 0 at every vertex; "
                "give depth= or a reference_depth larger than the heights"
            )
        cam_xyz = np.stack([z * (u - cam.cx) / cam.fx, z * (v - cam.cy) / cam.fy, z], axis=1)
        units = "camera units"
    else:
        pitch = cam.pixel_pitch if cam is not None else 1.0
        cam_xyz = pitch * np.stack([u, v, -hv], axis=1)
        units = "pixels" if pitch == 1.0 else "camera units"
    # Rotation from the camera frame to the output frame (proper: det = +1).
    if frame == "camera":
        rot = np.eye(3)
    elif frame == "image":
        rot = np.diag([1.0, -1.0, -1.0])
    else:
        if cam is None or cam.camera_from_enu is None:
            raise InputError("frame: 'enu' needs a camera with camera_from_enu")
        rot = np.asarray(cam.camera_from_enu, dtype=np.float64).T
    xyz = cam_xyz @ rot.T
    vn = None
    if normals is not None:
        nmap = np.asarray(normals, dtype=np.float64)
        if nmap.shape != (hh, ww, 3):
            raise InputError(f"normals: expected shape {(hh, ww, 3)}, got {nmap.shape}")
        vn = nmap[rows, cols] @ rot.T
    mesh = Mesh(
        vertices=xyz,
        faces=faces,
        normals=None,
        colors=None,
        pixels=np.stack([rows, cols], axis=1).astype(np.int32),
        frame=frame,
        units=units,
        max_error=float(out["max_error"]),
        covered_pixels=int(out["covered_pixels"]),
    )
    # Area-weighted normals of the mesh itself where the map has none.
    if vn is None:
        vn = _core.mesh_vertex_normals(np.ascontiguousarray(xyz), out["faces"])
    else:
        length = np.linalg.norm(vn, axis=1)
        bad = ~np.isfinite(length) | (length < 0.5)
        vn = vn / np.where(bad, 1.0, length)[:, None]
        if bad.any():
            own = _core.mesh_vertex_normals(np.ascontiguousarray(xyz), out["faces"])
            vn[bad] = own[bad]
    mesh.normals = vn.astype(np.float32)
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != (hh, ww, 3):
            raise InputError(f"colors: expected shape {(hh, ww, 3)}, got {c.shape}")
        if c.dtype == np.uint8:  # display-encoded sRGB: decode to linear
            f = c.astype(np.float64) / 255.0
            c = np.where(f <= 0.04045, f / 12.92, ((f + 0.055) / 1.055) ** 2.4)
        mesh.colors = np.asarray(c, dtype=np.float32)[rows, cols]
    return mesh


def _call(fn, *args):
    try:
        return fn(*args)
    except RuntimeError as err:
        raise DegenerateSceneError(str(err)) from None
    except ValueError as err:
        raise InputError(str(err)) from None


def grid_mesh(
    height: Any,
    mask: Any = None,
    normals: Any = None,
    colors: Any = None,
    camera: Any = None,
    *,
    frame: str | None = None,
    depth: Any = None,
    reference_depth: float | None = None,
    components: Any = None,
) -> Mesh:
    """Full-resolution grid mesh of a height map.

    Parameters
    ----------
    height : ndarray (H, W) float or Integration
        Height toward the camera (NaN = no surface) [pixels, or depth units for a
        pinhole camera]. An `Integration` also supplies camera, depth and
        reference depth.
    mask : ndarray (H, W) bool, optional
        Pixels to mesh (default: every finite height).
    normals : ndarray (H, W, 3), optional
        Unit normals, OpenCV camera frame, for the vertex normals.
    colors : ndarray (H, W, 3), optional
        Linear RGB (float) or sRGB (uint8) per pixel, e.g. the diffuse albedo.
    camera : Camera, dict, tuple or None
        See `solargonio.integrate.camera_model`. Pinhole: vertices are back-projected
        from the depth; orthographic: scaled by its pixel pitch.
    frame : {"image", "camera", "enu"}, optional
        Output frame; default "camera" with a camera, else "image".
    depth : ndarray (H, W), optional
        Pinhole depth ``Z`` [depth units]; default ``reference_depth - height``.
    reference_depth : float, optional
        Mean depth the heights are relative to (default that of the Integration, or 1).
    components : ndarray (H, W) int, optional
        Surface labels (e.g. `Integration.components`): no triangle joins pixels of two
        labels, so a depth step between separately integrated surfaces (an object set on the
        ground behind it) stays open instead of a wall of stretched triangles.

    Returns
    -------
    Mesh
    """
    h, m, cam, depth, ref = _inputs(height, mask, camera, depth, reference_depth)
    out = _call(_core.grid_mesh_pixels, h, m)
    if components is not None:
        labels = np.asarray(components)
        if labels.shape != h.shape:
            raise InputError(f"components: expected shape {h.shape} like the height map")
        lab = labels.ravel()[out["vertex_pixels"].astype(np.int64)]
        f = out["faces"]
        same = (lab[f[:, 0]] == lab[f[:, 1]]) & (lab[f[:, 1]] == lab[f[:, 2]])
        out = dict(out, faces=np.ascontiguousarray(f[same]))
    return _assemble(out, h, cam, depth, ref, normals, colors, frame)


def adaptive_mesh(
    height: Any,
    mask: Any = None,
    max_error: float | None = None,
    normals: Any = None,
    colors: Any = None,
    camera: Any = None,
    *,
    frame: str | None = None,
    depth: Any = None,
    reference_depth: float | None = None,
) -> Mesh:
    """Adaptive mesh: constrained Delaunay triangulation refined to ``max_error``.

    Parameters are those of `grid_mesh`, plus:

    max_error : float, optional
        Bound on the vertical error |height - mesh| at every covered valid pixel
        [height units]. Default: half a pixel's footprint, i.e. 0.5 for orthographic
        heights in pixels, ``0.5 * mean depth / fx`` for a pinhole camera.

    Returns
    -------
    Mesh
        With ``max_error`` the largest error actually left (<= the bound).

    Notes
    -----
    The mask's outline and holes are constraint edges of the triangulation and
    faces outside the mask are removed, so no triangle bridges a hole or cuts a
    concave outline. The error is measured on the height map (vertical, along the
    camera axis), before any back-projection.
    """
    h, m, cam, depth, ref = _inputs(height, mask, camera, depth, reference_depth)
    if max_error is None:
        if cam is not None and cam.kind == "pinhole":
            zmean = float(np.nanmean(depth)) if depth is not None else ref
            max_error = 0.5 * zmean / cam.fx
        else:
            max_error = 0.5
    if not (np.isfinite(max_error) and max_error >= 0):
        raise InputError(f"max_error: must be finite and >= 0, got {max_error}")
    out = _call(_core.adaptive_mesh_pixels, h, m, float(max_error))
    return _assemble(out, h, cam, depth, ref, normals, colors, frame)
