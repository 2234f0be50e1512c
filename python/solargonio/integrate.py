"""Height from normals: weighted least squares on any mask (thesis Sec 6.5, Horn & Brooks).

`integrate` turns a normal map into a height map by minimising

    E(z) = sum over valid pixels of w * ((z_x - p)^2 + (z_y - q)^2)

discretised on the edges between 4-neighbouring valid pixels, with the
gradients ``p, q`` from the normals. The solve runs in Rust
(`solargonio._core.integrate_normals`): conjugate gradients preconditioned by
an aggregation-multigrid W-cycle (``"pcg"``, the default), or the thesis's
Horn-Brooks relaxation (``"relaxation"``) as the reference; both reach the
same minimum.

Conventions (DESIGN.md): normals are unit vectors in the OpenCV camera frame
(x right, y down, z forward) pointing out of the surface, so a surface facing
the camera has ``n_z < 0``. The returned height points *toward the camera*
(``height = -z_cam`` up to an offset): in pixel units for the orthographic
model, in the depth unit (``reference_depth``) for a pinhole camera. The
ground truth ``SyntheticScene.height`` of `solargonio.synth` uses the same
convention, so the two compare directly after removing the mean.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from solargonio import _core
from solargonio.errors import DegenerateSceneError, InputError

__all__ = [
    "FLAG_DISCONTINUITY",
    "FLAG_INVALID_NORMAL",
    "FLAG_ISOLATED",
    "FLAG_OUTSIDE",
    "CameraModel",
    "Integration",
    "camera_model",
    "integrate",
]

#: Flag bit: the pixel is outside the given mask.
FLAG_OUTSIDE = 1
#: Flag bit: inside the mask but the normal is unusable (NaN, length outside [0.5, 1.5], facing
#: away from the camera or steeper than ``max_slope_deg``) or its weight is 0/NaN.
FLAG_INVALID_NORMAL = 2
#: Flag bit: usable but without a usable 4-neighbour (one-pixel component): height NaN.
FLAG_ISOLATED = 4
#: Flag bit: an edge at this pixel lost more than half its weight in the robust
#: reweighting (a likely depth discontinuity or wrong normal).
FLAG_DISCONTINUITY = 8

_METHODS = ("auto", "pcg", "multigrid", "relaxation", "dct")


@dataclass(frozen=True)
class CameraModel:
    """The camera geometry `integrate` and `solargonio.mesh` need.

    Attributes
    ----------
    kind : str
        ``"orthographic"`` or ``"pinhole"``.
    fx, fy, cx, cy : float or None
        Pinhole intrinsics [pixels] (``None`` for orthographic).
    pixel_pitch : float
        Orthographic: size of one pixel on the object [world units per pixel]; 1.0
        keeps pixel units.
    camera_from_enu : ndarray (3, 3) or None
        Rotation taking ENU vectors to the camera frame, if known.
    width, height : int or None
        Image size the intrinsics belong to [pixels], if known.
    """

    kind: str
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    pixel_pitch: float = 1.0
    camera_from_enu: np.ndarray | None = None
    width: int | None = None
    height: int | None = None

    @property
    def pinhole(self) -> tuple[float, float, float, float] | None:
        """``(fx, fy, cx, cy)`` for a pinhole camera, else ``None``."""
        if self.kind != "pinhole":
            return None
        return (float(self.fx), float(self.fy), float(self.cx), float(self.cy))


def _get(obj: Any, *names: str) -> Any:
    for name in names:
        if isinstance(obj, Mapping):
            if name in obj:
                return obj[name]
        elif hasattr(obj, name):
            value = getattr(obj, name)
            return value() if callable(value) and name.startswith("is_") else value
    return None


def camera_model(camera: Any) -> CameraModel:
    """Read a camera given as `solargonio.camera.Camera`, a dict, or a tuple.

    Accepted forms (duck typing, so any object with these attributes works):

    * ``None`` -> orthographic in pixel units;
    * a tuple/list ``(fx, fy, cx, cy)`` [pixels] -> pinhole;
    * a dict or object with ``fx, fy, cx, cy`` (optionally ``width``, ``height``,
      ``camera_from_enu``) -> pinhole, unless it says it is orthographic via
      ``orthographic=True``, ``is_orthographic``, or ``model``/``kind``/``projection``
      equal to ``"orthographic"``; an orthographic camera may give ``pixel_pitch``
      (or ``pixel_size``) [world units per pixel].

    Raises
    ------
    InputError
        If the intrinsics are missing, not finite or not positive.
    """
    if camera is None:
        return CameraModel(kind="orthographic")
    if isinstance(camera, CameraModel):
        return camera
    if isinstance(camera, Sequence) and not isinstance(camera, (str, bytes)):
        if len(camera) != 4:
            raise InputError(
                f"camera: a tuple must be (fx, fy, cx, cy) in pixels, got {len(camera)} values"
            )
        fx, fy, cx, cy = (float(v) for v in camera)
        return _checked_pinhole(fx, fy, cx, cy, None, None, None)
    kind = _get(camera, "model", "kind", "projection")
    ortho = _get(camera, "orthographic", "is_orthographic")
    width = _get(camera, "width")
    height = _get(camera, "height")
    rot = _get(camera, "camera_from_enu")
    rot = None if rot is None else np.asarray(rot, dtype=np.float64).reshape(3, 3)
    fx = _get(camera, "fx")
    # only a boolean counts: `solargonio.camera.Camera.orthographic` is a constructor
    ortho = bool(ortho) if isinstance(ortho, (bool, np.bool_)) else False
    is_ortho = ortho or (isinstance(kind, str) and kind.lower().startswith("ortho"))
    if not is_ortho and fx is None:
        raise InputError(
            "camera: give pinhole intrinsics fx, fy, cx, cy [pixels] or mark it orthographic"
        )
    if is_ortho:
        pitch = _get(camera, "pixel_pitch", "pixel_size")
        pitch = 1.0 if pitch is None else float(pitch)
        if not (np.isfinite(pitch) and pitch > 0):
            raise InputError(f"camera: pixel_pitch must be finite and > 0, got {pitch}")
        return CameraModel(
            kind="orthographic",
            pixel_pitch=pitch,
            camera_from_enu=rot,
            width=None if width is None else int(width),
            height=None if height is None else int(height),
        )
    fy, cx, cy = (_get(camera, k) for k in ("fy", "cx", "cy"))
    if fy is None or cx is None or cy is None:
        raise InputError("camera: pinhole intrinsics need all of fx, fy, cx, cy [pixels]")
    return _checked_pinhole(float(fx), float(fy), float(cx), float(cy), rot, width, height)


def _checked_pinhole(fx, fy, cx, cy, rot, width, height) -> CameraModel:
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise InputError(
            f"camera: fx, fy must be finite and > 0 and cx, cy finite; got {fx}, {fy}, {cx}, {cy}"
        )
    return CameraModel(
        kind="pinhole",
        fx=fx,
        fy=fy,
        cx=cx,
        cy=cy,
        camera_from_enu=rot,
        width=None if width is None else int(width),
        height=None if height is None else int(height),
    )


@dataclass
class Integration:
    """Result of `integrate`.

    Attributes
    ----------
    height : ndarray (H, W) float32
        Height toward the camera (``-z_cam`` up to an offset), each component
        shifted to mean zero. Orthographic: [pixels]. Pinhole:
        ``reference_depth - depth`` [depth units]. NaN outside the mask, at
        unusable normals and at isolated pixels.
    components : ndarray (H, W) int32
        Connected component per pixel, 1..n_components by decreasing size; 0 where
        no height was solved. Components are not connected to each other, so
        their relative offsets are unknown: each is pinned to mean zero.
    n_components : int
        Number of components.
    component_sizes : ndarray (n_components,) int64
        Pixels per component (index = label - 1).
    flags : ndarray (H, W) uint8
        Bits ``FLAG_OUTSIDE`` (1), ``FLAG_INVALID_NORMAL`` (2), ``FLAG_ISOLATED`` (4),
        ``FLAG_DISCONTINUITY`` (8).
    method : str
        Solver used (``"pcg"``, ``"dct"``, ``"multigrid"`` or ``"relaxation"``).
    iterations : int
        Iterations of the solver (CG iterations, W-cycles or relaxation sweeps;
        summed over robust rounds).
    residual_rms : float
        Weighted RMS of the gradient misfit ``z_j - z_i - g_ij`` over the edges
        [height units per pixel]: the normals' non-integrability plus noise.
    relative_residual : float
        ``||b - L z|| / ||b||`` of the normal equations at the end.
    converged : bool
        Whether ``relative_residual <= tol`` was reached.
    depth : ndarray (H, W) float32 or None
        Pinhole only: depth along the optical axis ``Z`` [depth units], each
        component scaled to mean ``reference_depth`` (normals fix the shape only
        up to scale); NaN where unknown. None for orthographic.
    camera : CameraModel or None
        The camera model used; None when none was given (orthographic, pixels).
    """

    height: np.ndarray
    components: np.ndarray
    n_components: int
    component_sizes: np.ndarray
    flags: np.ndarray
    method: str
    iterations: int
    residual_rms: float
    relative_residual: float
    converged: bool
    depth: np.ndarray | None
    camera: CameraModel | None
    reference_depth: float = 1.0

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: pixels with a solved height."""
        return self.components > 0


def _as_normals(normals: Any) -> np.ndarray:
    arr = np.asarray(normals)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise InputError(f"normals: expected shape (H, W, 3), got {arr.shape}")
    if arr.shape[0] < 1 or arr.shape[1] < 1:
        raise InputError(f"normals: empty image of shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise InputError(f"normals: expected a float array, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=np.float32)


def integrate(
    normals: Any,
    mask: Any = None,
    weights: Any = None,
    camera: Any = None,
    method: str = "auto",
    *,
    tol: float = 1e-6,
    max_iterations: int | None = None,
    max_slope_deg: float = 85.0,
    robust: bool = False,
    robust_rounds: int = 4,
    reference_depth: float = 1.0,
    cycle: str = "W",
) -> Integration:
    """Integrate a normal map into a height map.

    Parameters
    ----------
    normals : array_like (H, W, 3) float
        Unit normals, OpenCV camera frame, facing the camera (``n_z < 0``); NaN
        where unknown (treated as holes).
    mask : array_like (H, W) bool, optional
        Object pixels; default every pixel with a finite normal.
    weights : array_like (H, W) float, optional
        Confidence per pixel (>= 0; 0 or NaN ignores the pixel). An edge between
        two pixels gets the smaller of their weights.
    camera : solargonio.camera.Camera, dict, tuple or None
        ``None`` or an orthographic camera: heights in pixel units. A pinhole
        camera (``fx, fy, cx, cy`` [pixels]) integrates the log depth
        (perspective normals). See `camera_model` for the accepted forms.
    method : {"auto", "pcg", "multigrid", "relaxation", "dct"}
        ``"auto"``: ``"dct"`` when the domain is the full rectangle (every pixel
        masked and usable) with uniform weights and no robust reweighting, else
        ``"pcg"``. ``"pcg"``: conjugate gradients with a multigrid W-cycle
        preconditioner, any mask (see bench/bench_integrate.py). ``"dct"``: the
        exact Neumann Poisson solve by discrete cosine transforms (scipy.fft), the
        same minimum in one step, rectangles only. ``"multigrid"``:
        V-cycles alone. ``"relaxation"``: Horn-Brooks relaxation (in-place sweeps in
        red-black order), the thesis's reference; very slow on large images.
    tol : float
        Relative residual of the normal equations to reach.
    max_iterations : int, optional
        Iteration cap (default 1000 for pcg/multigrid, 10 000 000 sweeps for
        relaxation).
    max_slope_deg : float
        Normals more than this from the viewing direction [degrees] are treated as
        holes (their gradients ``tan(slope)`` explode near 90).
    robust : bool
        Down-weight edges whose gradient misfit is far beyond the typical one
        (iteratively reweighted least squares with a Cauchy penalty, ``robust_rounds``
        rounds). Assumes the surface is continuous except along thin curves where
        the normals are inconsistent with their neighbours (occluding contours,
        steps, wrong normals); the step height across such a curve is not
        observable from normals, the solver only stops smoothing across it.
        Flagged pixels get ``FLAG_DISCONTINUITY``.
    robust_rounds : int
        Reweighting rounds when ``robust`` is True.
    reference_depth : float
        Pinhole only: mean depth each component is scaled to [depth units].
    cycle : {"W", "V"}
        Multigrid cycle of ``"pcg"`` and ``"multigrid"``. ``"W"`` (default) solves
        each coarse level by two cycles of the next: on fragmented domains with
        strongly varying weights (the outdoor pipeline's height stage) about 2x less
        CPU than ``"V"`` (bench/bench_integrate.py); ``"V"`` is kept as the baseline.

    Returns
    -------
    Integration
        Height (toward the camera, per component mean zero), components, flags and
        solver statistics.

    Raises
    ------
    InputError
        Bad shapes, dtypes, camera, method or weights.
    DegenerateSceneError
        An empty mask, NaN-only normals, or no two neighbouring usable pixels.

    Notes
    -----
    Orthographic gradients: ``h_u = n_x / n_z``, ``h_v = n_y / n_z`` (``u`` column,
    ``v`` row). Pinhole: with ``r = ((u - cx)/fx, (v - cy)/fy, 1)``, the log depth
    ``l = ln Z`` has ``l_u = -n_x / (fx n.r)``, ``l_v = -n_y / (fy n.r)``; the depth
    is ``Z = s exp(l)`` with ``s`` fixing the mean depth per component.

    References
    ----------
    B. K. P. Horn, M. J. Brooks, "The variational approach to shape from shading",
    CVGIP 33 (1986). Y. Sato, thesis (1997), Sec 6.5.
    """
    if method not in _METHODS:
        raise InputError(f"method: unknown {method!r}; use one of {', '.join(_METHODS)}")
    if cycle not in ("W", "V"):  # here, not in the kernel: the DCT path never reaches it
        raise InputError(f"cycle: unknown {cycle!r}; use 'W' or 'V'")
    solver = method
    n = _as_normals(normals)
    h, w = n.shape[:2]
    cam = camera_model(camera)
    if cam.width is not None and cam.height is not None and (cam.width, cam.height) != (w, h):
        raise InputError(
            f"camera: intrinsics are for {cam.width}x{cam.height} images, normals are {w}x{h}"
        )
    if mask is None:
        m = np.isfinite(n).all(axis=2)
    else:
        m = np.asarray(mask)
        if m.shape != (h, w):
            raise InputError(f"mask: expected shape {(h, w)} like the normals, got {m.shape}")
        m = np.ascontiguousarray(m.astype(bool, copy=False))
    wts = None
    if weights is not None:
        wts = np.asarray(weights, dtype=np.float32)
        if wts.shape != (h, w):
            raise InputError(f"weights: expected shape {(h, w)} like the normals, got {wts.shape}")
        if (wts < 0).any() or np.isposinf(wts).any():
            raise InputError("weights: must be finite and >= 0 (0 or NaN ignores a pixel)")
        wts = np.ascontiguousarray(wts)
    if not (np.isfinite(tol) and tol > 0):
        raise InputError(f"tol: must be > 0, got {tol}")
    if not (0 < max_slope_deg <= 90):
        raise InputError(f"max_slope_deg: must be in (0, 90] degrees, got {max_slope_deg}")
    if not (np.isfinite(reference_depth) and reference_depth > 0):
        raise InputError(f"reference_depth: must be finite and > 0, got {reference_depth}")
    if max_iterations is None:
        max_iterations = 10_000_000 if solver == "relaxation" else 1000
    if max_iterations < 1:
        raise InputError(f"max_iterations: must be >= 1, got {max_iterations}")
    out = None
    if method in ("auto", "dct"):
        uniform = wts is None or (np.isfinite(wts).all() and wts.min() == wts.max() > 0)
        if uniform and not robust and m.all():
            out = _dct_integrate(n, cam, max_slope_deg, reference_depth, tol)
        if out is None and method == "dct":
            raise InputError(
                "method: 'dct' needs the full rectangle (every pixel masked with a usable "
                "normal), uniform weights and robust=False; use 'auto' or 'pcg'"
            )
        solver = "dct" if out is not None else "pcg"
    if out is None:
        out = _pcg_or_relaxation(
            n, m, wts, cam, solver, tol, max_iterations, max_slope_deg, robust, robust_rounds,
            reference_depth, cycle,
        )  # fmt: skip
    return Integration(
        height=out["height"],
        components=out["components"],
        n_components=int(out["n_components"]),
        component_sizes=out["component_sizes"],
        flags=out["flags"],
        method=solver,
        iterations=int(out["iterations"]),
        residual_rms=float(out["residual_rms"]),
        relative_residual=float(out["relative_residual"]),
        converged=bool(out["converged"]),
        depth=out["depth"],
        camera=None if camera is None else cam,
        reference_depth=float(reference_depth),
    )


def _pcg_or_relaxation(
    n, m, wts, cam, solver, tol, max_iterations, max_slope_deg, robust, robust_rounds,
    reference_depth, cycle="W",
) -> dict:  # fmt: skip
    try:
        return _core.integrate_normals(
            n,
            m,
            wts,
            cam.pinhole,
            solver,
            float(tol),
            int(max_iterations),
            float(max_slope_deg),
            int(robust_rounds) if robust else 0,
            float(reference_depth),
            str(cycle),
        )
    except RuntimeError as err:  # kernel: the data allow no answer
        raise DegenerateSceneError(str(err)) from None
    except ValueError as err:
        raise InputError(str(err)) from None


def _dct_integrate(n, cam: CameraModel, max_slope_deg, reference_depth, tol) -> dict | None:
    """The same minimum on a full rectangle with uniform weights, by a DCT-II solve.

    There the normal equations are the grid Laplacian with Neumann boundaries,
    which the type-II DCT diagonalises exactly (eigenvalues
    ``2 - 2 cos(pi k / N)`` per axis): one forward and one inverse transform
    (scipy.fft) instead of iterations. Returns None when some pixel is unusable
    (the domain is then not a rectangle) or the image is thinner than 2 pixels.
    Gradients and edge averages are those of the Rust kernel.
    """
    import scipy.fft

    h, w = n.shape[:2]
    if h < 2 or w < 2:
        return None
    v = n.astype(np.float64)
    length = np.linalg.norm(v, axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        v = v / length[..., None]
        nx, ny, nz = v[..., 0], v[..., 1], v[..., 2]
        if cam.kind == "pinhole":
            vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
            rx, ry = (uu - cam.cx) / cam.fx, (vv - cam.cy) / cam.fy
            nr = nx * rx + ny * ry + nz
            p, q = -nx / (cam.fx * nr), -ny / (cam.fy * nr)
            cos_view = -nr / np.sqrt(rx * rx + ry * ry + 1.0)
        else:
            p, q, cos_view = nx / nz, ny / nz, -nz
    ok = (length > 0.5) & (length < 1.5) & np.isfinite(p) & np.isfinite(q)
    ok &= (cos_view >= np.cos(np.deg2rad(max_slope_deg))) & (cos_view > 1e-6)
    if not ok.all():
        return None
    gh = 0.5 * (p[:, :-1] + p[:, 1:])
    gv = 0.5 * (q[:-1, :] + q[1:, :])
    b = np.zeros((h, w))
    b[:, :-1] -= gh
    b[:, 1:] += gh
    b[:-1, :] -= gv
    b[1:, :] += gv
    lam = (2 - 2 * np.cos(np.pi * np.arange(h) / h))[:, None] + (
        2 - 2 * np.cos(np.pi * np.arange(w) / w)
    )[None, :]
    lam[0, 0] = 1.0
    bh = scipy.fft.dctn(b, type=2, norm="ortho", workers=-1)
    bh /= lam
    bh[0, 0] = 0.0  # the free constant: mean zero
    z = scipy.fft.idctn(bh, type=2, norm="ortho", workers=-1)
    z -= z.mean()
    # residual of the normal equations and the gradient misfit, as the kernel reports
    lz = np.zeros_like(z)
    dh = z[:, 1:] - z[:, :-1]
    dv = z[1:, :] - z[:-1, :]
    lz[:, :-1] -= dh
    lz[:, 1:] += dh
    lz[:-1, :] -= dv
    lz[1:, :] += dv
    bnorm = float(np.linalg.norm(b))
    rel = float(np.linalg.norm(b - lz) / bnorm) if bnorm > 0 else 0.0
    misfit = np.concatenate([(dh - gh).ravel(), (dv - gv).ravel()])
    depth = None
    if cam.kind == "pinhole":
        zz = np.exp(z)
        zz *= reference_depth / zz.mean()
        depth = zz.astype(np.float32)
        height = (reference_depth - zz).astype(np.float32)
    else:
        height = z.astype(np.float32)
    return {
        "height": height,
        "depth": depth,
        "components": np.ones((h, w), np.int32),
        "n_components": 1,
        "component_sizes": np.array([h * w], np.int64),
        "flags": np.zeros((h, w), np.uint8),
        "iterations": 0,
        "residual_rms": float(np.sqrt(np.mean(misfit**2))),
        "relative_residual": rel,
        "converged": rel <= max(tol, 1e-9),
    }
