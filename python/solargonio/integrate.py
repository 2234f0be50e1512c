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
    "GroundPlacement",
    "Integration",
    "camera_model",
    "integrate",
    "integrate_on_ground",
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


#: `integrate_on_ground`: an object's offset (orthographic) or scale (pinhole) is the
#: ``CONTACT_PERCENTILE``-th percentile of what each of its boundary pixels allows (the object
#: in front of, or touching, the ground it borders) rather than the extreme, which a single
#: noisy silhouette pixel sets. Measured on a first version (ground pieces made coplanar, all
#: border pairs; bench scene, lat 40 solstice, 96 px, true normals): rms height error 4.7 px at
#: the 90th, 9.9 at the 98th, 12.5 at the maximum; with the pipeline's normals 16.4 / 13.6 /
#: 13.2. With the true object outlines, 2.7 / 2.3 / 2.2 px at the 90th / 95th / 99th.
CONTACT_PERCENTILE = 95.0
#: ... and needs at least this many ground-object pixel pairs; fewer: the component keeps its
#: own mean-zero height (listed as not placed).
MIN_CONTACT_PAIRS = 3
#: ... and at least this times the square root of its size (a contact seen over a length
#: that fits the object, not a few border pixels beside it). 96 px bench, rms height [px] at
#: 0 / 0.3 / 0.5 / 0.8: lat 0 solstice seed 10 41.0 / 23.9 / 23.9 / 24.8, seed 7 7.1 / 7.1 /
#: 11.2 / 11.2, lat 40 seed 11 22.8 / 22.4 / 22.4 / 32.8; the rest of seeds 7-11 and the
#: Mitsuba renders equal at 0.3.
CONTACT_PER_ROOT = 0.3
#: ... counting only pairs whose ground pixel lies within acos(FRONT_COSINE) = 60 deg of the
#: direction in which the ground plane comes nearer the camera (given a ground normal).
FRONT_COSINE = 0.5


@dataclass
class GroundPlacement:
    """How `integrate_on_ground` set one non-ground component on the ground.

    Attributes
    ----------
    component : int
        Label in the returned `Integration.components`.
    pixels : int
        Its size.
    ground_component : int or None
        Label of the ground component it borders most (None: no contact, not placed).
    contact_pairs : int
        Ground-object 4-neighbour pixel pairs on that border.
    shift : float or None
        Orthographic: height added to the component [pixels]. Pinhole: factor its depth
        was scaled by. None when not placed.
    spread : float or None
        How far the border is from touching everywhere: orthographic, the median of what
        the pairs allow minus the shift [pixels] (0 for an object resting on the ground
        along its whole border, large for one seen in front of far ground); pinhole, the
        same as a ratio minus 1.
    lifted : float
        How far the ground plane moved it forward after that (an object is in front of the
        plane along every ray): orthographic, height added [pixels]; pinhole, the depth
        ratio minus 1. 0 when it already was in front.
    on_plane : bool
        Not placed and not joined to the ground by the one solve of the whole mask either:
        its height relative to the ground is unknown, and it was set to touch the ground
        plane (``lifted`` may then be negative): the guess that it rests on the ground.
    """

    component: int
    pixels: int
    ground_component: int | None
    contact_pairs: int
    shift: float | None
    spread: float | None
    lifted: float = 0.0
    on_plane: bool = False

    def as_dict(self) -> dict:
        """JSON-ready fields."""
        return {
            "component": self.component,
            "pixels": self.pixels,
            "ground_component": self.ground_component,
            "contact_pairs": self.contact_pairs,
            "shift": None if self.shift is None else round(float(self.shift), 6),
            "spread": None if self.spread is None else round(float(self.spread), 6),
            "lifted": round(float(self.lifted), 6),
            "on_plane": bool(self.on_plane),
        }


def _contact_need(pixels: int) -> int:
    """How many contact pairs a component of ``pixels`` needs to be placed (and how many of
    its pixels may lie behind the ground plane)."""
    return max(MIN_CONTACT_PAIRS, int(np.ceil(CONTACT_PER_ROOT * np.sqrt(pixels))))


def _group_by_label(labels: np.ndarray, n: int) -> list[np.ndarray]:
    """Flat indices of the pixels of each label 1..n (index 0: label 0), from one sort."""
    flat = labels.ravel()
    order = np.argsort(flat, kind="stable")
    bounds = np.searchsorted(flat[order], np.arange(n + 2))
    return [order[bounds[k] : bounds[k + 1]] for k in range(n + 1)]


def _border_pairs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices ``(ia, ib)`` of the 4-neighbour pixel pairs with ``a[ia]`` and ``b[ib]``."""
    h, w = a.shape
    idx = np.arange(h * w).reshape(h, w)
    ia, ib = [], []
    for sa, sb in (
        ((slice(None), slice(0, -1)), (slice(None), slice(1, None))),
        ((slice(0, -1), slice(None)), (slice(1, None), slice(None))),
    ):
        for s1, s2 in ((sa, sb), (sb, sa)):
            sel = a[s1] & b[s2]
            ia.append(idx[s1][sel])
            ib.append(idx[s2][sel])
    return np.concatenate(ia), np.concatenate(ib)


def _plane_ground(
    normals: np.ndarray, ground: np.ndarray, up: np.ndarray, camera: Any, reference_depth: float
) -> tuple[Integration, float, np.ndarray | None]:
    """The ground part of `integrate_on_ground` without a solve: the heights of the plane with
    normal ``up`` (camera frame) on every ``ground`` pixel, its connected pieces as components.
    Orthographic: mean height zero; pinhole: mean depth ``reference_depth``. Also returns the
    median angle between the ground's own normals and ``up`` [deg] (how level it reads), and
    the plane's height (orthographic) or depth (pinhole) on every pixel, float64, where a ray
    meets it in front of the camera (NaN elsewhere; None when it is seen edge-on).

    The plane rather than the ground's integrated normals: the level test found these pixels
    level, so their heights follow from the up direction alone, while integrating adds each
    normal's error up over the ground's depth (a 1 deg tilt is 4 px over 222 px) and leaves
    the pieces the objects cut it into at unknown offsets. 96 px bench, lat 40 solstice,
    seeds 7-9, the ground's rms height error: integrated with its pieces coplanar 5.9-7.8 px,
    the plane 4.5-10.8; Mitsuba lat 40 / 65 / 0 solstice depth rms 17.2 / 18.8 / 25.3 ->
    15.9 / 14.9 / 15.3 %."""
    from scipy import ndimage

    cam = camera_model(camera)
    h, w = ground.shape
    up = up / np.linalg.norm(up)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    pinhole = cam is not None and cam.kind == "pinhole"
    height = np.full((h, w), np.nan, np.float32)
    depth = None
    keep = ground.copy()
    plane = None
    if pinhole:
        # A plane up.X = d with X = Z r(u, v): Z (up.r) is the same everywhere on it.
        r_up = up[0] * (uu - cam.cx) / cam.fx + up[1] * (vv - cam.cy) / cam.fy + up[2]
        inv = np.where(keep, r_up, np.nan)
        side = np.sign(np.nanmedian(inv)) if keep.any() else 1.0
        in_front = np.sign(r_up) == side  # rays that meet the plane in front of the camera
        keep &= in_front
        plane = np.where(in_front, side / np.where(r_up == 0, np.nan, r_up), np.nan)
        if keep.any():
            plane *= reference_depth / np.mean(plane[keep])
        z = np.where(keep, plane, np.nan)
        depth = z.astype(np.float32)
        height = np.where(keep, reference_depth - z, np.nan).astype(np.float32)
    elif abs(up[2]) < 1e-6:  # the plane seen edge-on: its heights are not a function of (u, v)
        keep[:] = False
    else:
        plane = (up[0] * uu + up[1] * vv) / up[2]
        if keep.any():
            plane -= np.mean(plane[keep])
        height = np.where(keep, plane, np.nan).astype(np.float32)
    labels, n_lab = ndimage.label(keep)
    sizes = np.bincount(labels.ravel())[1:]
    order = np.argsort(-sizes, kind="stable")
    relabel = np.zeros(n_lab + 1, np.int32)
    relabel[order + 1] = np.arange(1, n_lab + 1, dtype=np.int32)
    components = relabel[labels]
    flags = np.where(keep, 0, FLAG_OUTSIDE).astype(np.uint8)
    nz = normals[keep].astype(np.float64)
    tilt = (
        float(np.degrees(np.median(np.arccos(np.clip(nz @ up, -1.0, 1.0)))))
        if len(nz)
        else float("nan")
    )
    part = Integration(
        height=height,
        components=components,
        n_components=int(n_lab),
        component_sizes=sizes[order].astype(np.int64),
        flags=flags,
        method="plane",
        iterations=0,
        residual_rms=0.0,
        relative_residual=0.0,
        converged=True,
        depth=depth,
        camera=cam,
        reference_depth=float(reference_depth),
    )
    return part, tilt, plane


def _plane_nearness(shape, up: np.ndarray, cam: CameraModel | None, pinhole: bool) -> np.ndarray:
    """Per pixel, how near the camera the plane with normal ``up`` (camera frame) is there, up
    to a positive factor and an offset: larger is nearer. Orthographic: its height
    ``(up_x u + up_y v) / up_z``; pinhole: ``-up.r(u, v)`` (the depth on it is ``-d / up.r``)."""
    h, w = shape
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    up = up / np.linalg.norm(up)
    if pinhole:
        return -(up[0] * (uu - cam.cx) / cam.fx + up[1] * (vv - cam.cy) / cam.fy + up[2])
    if abs(up[2]) < 1e-6:
        return np.zeros((h, w))
    return (up[0] * uu + up[1] * vv) / up[2]


def integrate_on_ground(
    normals: Any,
    ground: Any,
    mask: Any = None,
    weights: Any = None,
    camera: Any = None,
    *,
    ground_normal: Any = None,
    contact_percentile: float = CONTACT_PERCENTILE,
    **options: Any,
) -> tuple[Integration, list[GroundPlacement]]:
    """Integrate a scene of objects on a ground: the ground and the rest apart, then each
    object set on the ground it borders.

    Normals cannot see a depth step: where an object's top edge meets the ground behind it
    (a cylinder's cap against the far ground, both facing up) one `integrate` solve runs the
    surfaces into each other and bends the ground by tens of pixels (bench scene, lat 40
    solstice, 96 px: rms 38 px against the truth even with the true normals, 44 with the
    Cauchy reweighting). Here the ``ground`` pixels and the others are solved as separate
    problems (the ground on its plane when ``ground_normal`` is given), and each other
    component is shifted (orthographic) or scaled (pinhole) so that it lies in front of, or
    on, the ground along its border with it (an object seen against the ground occludes it
    or rests on it): the `contact_percentile`-th percentile of what the border pixels allow
    (``CONTACT_PERCENTILE``). An object resting on the ground then touches it; one standing
    in front of far ground is put as close to it as its border allows, which is a lower bound
    on its height. With ``ground_normal``, every component ends in front of the ground plane
    along every ray (an object stands on or above it), up to its contact count of pixels: one
    that the contact or the one solve put behind the plane is moved forward to it. 96 px
    bench, rms height [px], seeds 7-11, without / with that: lat 0 solstice 15.2 / 13.1, lat
    40 equinox 19.4 / 15.2, coated 17.0 / 13.8, no seed worse by more than 0.1; Mitsuba depth
    rms relative to the mean, solstice lat 40 / 65 / 0 16.2 / 15.0 / 16.5 -> 6.5 / 6.4 /
    6.7 %, equinox lat 40 / 65 16.9 / 25.6 -> 7.0 / 6.1 %.

    Parameters
    ----------
    normals, mask, weights, camera
        As `integrate`.
    ground : array_like (H, W) bool
        The ground's pixels (e.g. the outdoor pipeline's level ground).
    ground_normal : array_like (3,), optional
        The ground plane's unit normal, camera frame (e.g. the up direction for level
        ground). Given, the ground is not integrated: its heights are those of the plane
        with that normal (objects in front cut it into pieces whose relative offsets would
        otherwise be unknown), and an object is set only on the ground in front of it (nearer
        the camera on the plane, within 60 deg of that direction: ``FRONT_COSINE``); an object
        with fewer such pairs than ``MIN_CONTACT_PAIRS`` or ``CONTACT_PER_ROOT`` sqrt(its
        size) (its contact unknown) keeps where the one solve of the whole mask puts it
        relative to the ground, or, where that solve does not join it to the ground either,
        is set to touch the ground plane (``GroundPlacement.on_plane``; 96 px bench, rms
        height [px], seeds 7-11, its mean zero in that solve / touching: lat 0 equinox 38.8 /
        21.7, lat 65 equinox 23.7 / 23.5, the rest within 0.1; Mitsuba equinox lat 40 / 65
        depth rms 7.0 / 6.1 -> 6.3 / 5.6 %, solstice within 0.2). Touching for every
        unplaced piece instead: equinox lat 0 / 40 / 65 17.1 / 10.9 / 17.7 px, but solstice
        lat 0 / 40 / 65 16.4 / 17.0 / 15.7 (from 13.2 / 14.2 / 14.0): a sphere's lowest seen
        pixels are far above its contact (lat 40 seed 8: -39 px).
    contact_percentile : float
        In [50, 100].
    **options
        Passed to both `integrate` calls (``robust``, ``tol``, ``max_iterations``, ...).

    Returns
    -------
    (Integration, list of GroundPlacement, float or None)
        The combined result: components relabelled 1..n by decreasing size (ground and
        others alike; placed components stay separate components, so a mesh built with
        them does not join an object to the ground across a step); ``iterations`` summed,
        ``residual_rms`` pixel-weighted, ``relative_residual`` the larger, ``converged``
        both. One `GroundPlacement` per non-ground component. With ``ground_normal``, the
        median angle between the ground's normals and it [deg] (how level the ground reads),
        else None.

    Raises
    ------
    InputError, DegenerateSceneError
        As `integrate` (bad arguments; nothing to integrate at all).
    """
    if not (50.0 <= contact_percentile <= 100.0):
        raise InputError(f"contact_percentile: must be in [50, 100], got {contact_percentile}")
    n = _as_normals(normals)
    h, w = n.shape[:2]
    m = np.isfinite(n).all(axis=2) if mask is None else np.asarray(mask).astype(bool)
    g = np.asarray(ground)
    if g.shape != (h, w) or m.shape != (h, w):
        raise InputError(f"ground, mask: expected shape {(h, w)} like the normals")
    g = g.astype(bool) & m
    parts = []
    ground_tilt = None
    plane = None
    for part in (g, m & ~g):
        if part is g and ground_normal is not None:
            rg, ground_tilt, plane = _plane_ground(
                n, g, np.asarray(ground_normal, np.float64), camera,
                float(options.get("reference_depth", 1.0)),
            )  # fmt: skip
            if rg.n_components or not g.any():
                parts.append(rg if rg.n_components else None)
                continue
            # the plane seen edge-on (orthographic): the ground's own normals, integrated
        try:
            parts.append(integrate(n, mask=part, weights=weights, camera=camera, **options))
        except DegenerateSceneError:  # nothing solvable in this part: the other one alone
            parts.append(None)
    rg, ro = parts
    if rg is None and ro is None:
        raise DegenerateSceneError("no two neighbouring pixels with a usable normal")
    if rg is None or ro is None:
        return (rg if ro is None else ro), [], ground_tilt
    pinhole = rg.depth is not None
    ref = rg.reference_depth
    placements: list[GroundPlacement] = []
    comp_g = rg.components.ravel()
    comp_o = ro.components.ravel()
    if pinhole:
        value_g, value_o = rg.depth.astype(np.float64).ravel(), ro.depth.astype(np.float64).ravel()
    else:
        value_g, value_o = (
            rg.height.astype(np.float64).ravel(),
            ro.height.astype(np.float64).ravel(),
        )
    value_o = value_o.copy()
    ia, ib = _border_pairs(ro.components > 0, rg.components > 0)
    if ground_normal is not None:
        # Only the ground in front of an object (nearer the camera on the plane: below it in
        # the image for a camera looking down) can be where it rests: the ground beside and
        # behind it is seen past its outline, where any step is allowed. An object whose
        # front border is unknown (its contact never lit) is then not placed.
        near = _plane_nearness((h, w), np.asarray(ground_normal, np.float64), rg.camera, pinhole)
        gv, gu = np.gradient(near)
        norm = np.hypot(gu, gv).ravel() + 1e-300
        step = ib - ia  # 4-neighbour pairs: +-1 along a row, +-w along a column
        du = np.where(np.abs(step) == 1, step, 0)
        dv = np.where(np.abs(step) == 1, 0, np.sign(step))
        front = (du * gu.ravel()[ia] + dv * gv.ravel()[ia]) / norm[ia] > FRONT_COSINE
        ia, ib = ia[front], ib[front]
    # Each component's pixels and border pairs as index slices (one sort), not a full-image
    # comparison per component: 1 MP has hundreds of components (the loops took 1.7 s).
    n_o = ro.n_components
    pixels_of = _group_by_label(comp_o, n_o)
    pair_order = np.argsort(comp_o[ia], kind="stable")
    ia, ib = ia[pair_order], ib[pair_order]
    pair_start = np.searchsorted(comp_o[ia], np.arange(1, n_o + 2))
    for k in range(1, n_o + 1):
        pixels = int(ro.component_sizes[k - 1])
        pk = slice(pair_start[k - 1], pair_start[k])
        gk = comp_g[ib[pk]]
        need = _contact_need(pixels)
        if gk.size < need:
            placements.append(GroundPlacement(k, pixels, None, int(gk.size), None, None))
            continue
        best = int(np.bincount(gk).argmax())
        sel = gk == best
        if int(sel.sum()) < need:
            placements.append(GroundPlacement(k, pixels, None, int(sel.sum()), None, None))
            continue
        vg, vo = value_g[ib[pk][sel]], value_o[ia[pk][sel]]
        in_k = pixels_of[k]
        if pinhole:
            # in front: s Z_o <= Z_g, so s <= Z_g / Z_o at every pair: a low percentile
            allowed = vg / vo
            shift = float(np.percentile(allowed, 100.0 - contact_percentile))
            spread = float(np.median(allowed) / shift - 1.0)
            value_o[in_k] *= shift
        else:
            # in front: h_o + shift >= h_g, so shift >= h_g - h_o at every pair: a high one
            allowed = vg - vo
            shift = float(np.percentile(allowed, contact_percentile))
            spread = float(shift - np.median(allowed))
            value_o[in_k] += shift
        placements.append(GroundPlacement(k, pixels, best, int(sel.sum()), shift, spread))
    unplaced = [p.component for p in placements if p.shift is None]
    # Not placed on the ground: where the one solve of the whole mask puts them relative to
    # the ground (the median over each), rather than at an arbitrary mean zero. A piece that
    # the whole mask does not join to the ground (each component of a solve is mean zero on
    # its own) has no relation to it at all: it is set to touch the ground plane below.
    unrelated = set(unplaced)
    if unplaced:
        try:
            whole = integrate(n, mask=m, weights=weights, camera=camera, **options)
        except DegenerateSceneError:
            whole = None
        if whole is not None:
            if pinhole:
                v_all = np.log(whole.depth.astype(np.float64).ravel())
                v_g, v_o = np.log(value_g), np.log(value_o)
            else:
                v_all, v_g, v_o = whole.height.astype(np.float64).ravel(), value_g, value_o
            whole_comp = whole.components.ravel()
            on_g = (comp_g > 0) & np.isfinite(v_all)
            joined = np.zeros(whole.n_components + 1, bool)
            joined[np.unique(whole_comp[on_g])] = True
            joined[0] = False
            if on_g.any():
                v_all = v_all + np.median(v_g[on_g] - v_all[on_g])
                for k in unplaced:
                    in_k = pixels_of[k]
                    known = in_k[np.isfinite(v_all[in_k]) & joined[whole_comp[in_k]]]
                    if known.size * 2 > in_k.size:
                        off = float(np.median(v_all[known] - v_o[known]))
                        if pinhole:
                            value_o[in_k] *= np.exp(off)
                        else:
                            value_o[in_k] += off
                        unrelated.discard(k)
    if plane is not None:
        # Every object stands on or above the ground plane, so along every ray it is in front
        # of the plane: a component that the contact or the one solve put (partly) behind it
        # is moved forward until no more than its contact count of pixels is.
        plane_v = plane.ravel()
        for p in placements:
            in_k = pixels_of[p.component]
            on_plane = in_k[np.isfinite(plane_v[in_k])]
            need = _contact_need(p.pixels)
            if on_plane.size <= need:
                continue
            touch = p.component in unrelated
            if pinhole:
                allowed = plane_v[on_plane] / value_o[on_plane]  # s Z_o <= Z_plane
                limit = float(np.partition(allowed, need)[need])
                if limit < 1.0 or touch:
                    value_o[in_k] *= limit
                    p.lifted = 1.0 / limit - 1.0
            else:
                allowed = plane_v[on_plane] - value_o[on_plane]  # h_o + shift >= h_plane
                limit = float(np.partition(allowed, -1 - need)[-1 - need])
                if limit > 0.0 or touch:
                    value_o[in_k] += limit
                    p.lifted = limit
            p.on_plane = touch
    # One label map, by decreasing size; placements follow their components' new labels.
    sizes = np.concatenate([rg.component_sizes, ro.component_sizes])
    order = np.argsort(-sizes, kind="stable")
    new_label = np.empty(sizes.size, np.int32)
    new_label[order] = np.arange(1, sizes.size + 1, dtype=np.int32)
    components = np.zeros(h * w, np.int32)
    components[comp_g > 0] = new_label[comp_g[comp_g > 0] - 1]
    components[comp_o > 0] = new_label[rg.n_components + comp_o[comp_o > 0] - 1]
    for p in placements:
        p.component = int(new_label[rg.n_components + p.component - 1])
        if p.ground_component is not None:
            p.ground_component = int(new_label[p.ground_component - 1])
    depth = None
    if pinhole:
        z = np.where(comp_g > 0, value_g, np.where(comp_o > 0, value_o, np.nan))
        depth = z.reshape(h, w).astype(np.float32)
        height = (ref - depth).astype(np.float32)
    else:
        height = np.where(comp_g > 0, value_g, np.where(comp_o > 0, value_o, np.nan))
        height = height.reshape(h, w).astype(np.float32)
    n_g, n_o = int(rg.component_sizes.sum()), int(ro.component_sizes.sum())
    if rg.method == "plane":  # the plane fits its own gradients exactly: the objects' misfit
        rms = float(ro.residual_rms)
    else:
        rms = float(
            np.sqrt((n_g * rg.residual_rms**2 + n_o * ro.residual_rms**2) / max(n_g + n_o, 1))
        )
    # The ground's OUTSIDE flag where the other part has pixels is not "outside the mask".
    flags = np.where(g, rg.flags, ro.flags).astype(np.uint8)
    combined = Integration(
        height=height,
        components=components.reshape(h, w),
        n_components=int(sizes.size),
        component_sizes=sizes[order].astype(np.int64),
        flags=flags,
        method=ro.method if ro.method == rg.method else f"{rg.method}+{ro.method}",
        iterations=int(rg.iterations + ro.iterations),
        residual_rms=rms,
        relative_residual=max(rg.relative_residual, ro.relative_residual),
        converged=bool(rg.converged and ro.converged),
        depth=depth,
        camera=rg.camera,
        reference_depth=ref,
    )
    return combined, placements, ground_tilt
