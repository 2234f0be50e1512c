"""Synthetic scenes: a deterministic, seeded renderer with full ground truth.

Every test, demo and benchmark of solargonio renders its data here. The
renderer ray-casts analytic primitives (sphere, finite cylinder, convex
polytope, finite plane) with vectorised NumPy and shades them with the
simplified Torrance–Sparrow model of the thesis (Sec 3.1, EQ27), per colour
band m::

    I_m = E_m [ K_D,m cos(theta_i) + K_S,m / cos(theta_r) exp(-alpha^2 / (2 sigma_alpha^2)) ]

with K_S,m = ks * illuminant_m for dielectrics (EQ30) and ks * metal colour *
illuminant_m for metals (which have no diffuse term).

Two rigs:

* `moving_light_scene` — the thesis's indoor rig (Sec 3.5): a distant point
  light moving in the camera's x–z plane, direction (sin a, 0, -cos a) in the
  OpenCV camera frame for light angle a, optionally through a spherical
  diffuser (EQ37) integrated numerically as an extended source.
* `sun_path_scene` — the outdoor case (Chapter 6): sun directions from
  pvlib's SPA for a site and date, plus what real timelapses have and the
  thesis left out: irradiance and colour that change with air mass, a bluish
  time-varying sky whose light depends on each pixel's normal and view of the
  sky, ground bounce lighting vertical faces, cast shadows between objects,
  one diffuse interreflection between objects, reflections of the sky in glossy
  surfaces, optionally passing clouds and auto exposure.

``reflectance="torrance_sparrow"`` adds Fresnel reflectance and the V-groove
masking of Torrance & Sparrow (1967) to EQ27's lobe, for tests of how methods
built on EQ27 cope with a fuller model.

Both end in the same sensor model: shot + read noise, saturation clipping
(recorded in ``saturated``), and quantization (12-bit linear or 8-bit sRGB).

Units and frames
----------------
* Camera frame: OpenCV (x right, y down, z forward). World frame: ENU
  (x east, y north, z up) for outdoor scenes; for indoor scenes the world
  frame *is* the camera frame.
* Lengths are in pixel units: for the orthographic camera one world unit is
  one pixel; for the pinhole camera one world unit is one pixel at the
  distance of the scene's centre.
* Normals point out of the surface (facing the camera => n_z < 0); light
  vectors point from the surface toward the light.
* ``irradiance`` is the light's band-mean irradiance in frame units: band m
  receives E_m = 3 * irradiance * illuminant_m (so a white light of
  irradiance E gives I = K_D E cos(theta_i) on a Lambertian surface).
* Angles are degrees at the API, radians inside (``sigma_alpha`` is in
  radians, as in the thesis).
"""

from __future__ import annotations

import csv
import datetime as _dt
import io as _io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from solargonio._atomic import OutputDir, atomic_write
from solargonio.errors import InputError

__all__ = [
    "Material",
    "MATERIALS",
    "SyntheticScene",
    "moving_light_scene",
    "sun_path_scene",
    "write_timelapse_folder",
    "write_rig_folder",
    "diffuser_profile",
    "diffuser_sigma_deg",
    "atmosphere",
    "camera_from_enu",
]

SHAPES = ("sphere", "cylinder", "plane", "prism", "composite")

_EPS = 1e-4  # ray offset [world units] to leave a surface without hitting it again
_MIN_COS_R = 0.02  # floor of cos(theta_r) in EQ27's 1/cos(theta_r) (grazing view)


# --------------------------------------------------------------------------- materials


@dataclass(frozen=True)
class Material:
    """Reflectance of one object (simplified Torrance–Sparrow, EQ27).

    Attributes
    ----------
    kd : tuple of 3 floats
        Diffuse (body) reflectance per band [unitless, 0..1]; zeros for metals.
    ks : float
        Specular strength K_S [unitless] (peak of the lobe for unit irradiance at
        normal view).
    sigma_alpha : float
        Facet-slope roughness sigma_alpha [rad].
    metal : bool
        Metals have no diffuse reflection and a coloured specular reflection.
    specular_color : tuple of 3 floats
        Multiplier of the illuminant colour in K_S (ones for dielectrics, EQ30;
        the metal's colour for metals).
    """

    kd: tuple[float, float, float]
    ks: float
    sigma_alpha: float
    metal: bool = False
    specular_color: tuple[float, float, float] = (1.0, 1.0, 1.0)


MATERIALS: dict[str, Material] = {
    # dielectrics: specular colour = illuminant colour
    "shiny": Material(kd=(0.62, 0.27, 0.14), ks=0.55, sigma_alpha=0.08),
    "matte": Material(kd=(0.22, 0.52, 0.20), ks=0.12, sigma_alpha=0.30),
    "plastic_blue": Material(kd=(0.12, 0.22, 0.62), ks=0.45, sigma_alpha=0.10),
    "lambertian": Material(kd=(0.60, 0.45, 0.30), ks=0.0, sigma_alpha=0.2),
    # metals: no diffuse, coloured specular (copper-like and aluminium-like)
    "metal": Material(
        kd=(0.0, 0.0, 0.0),
        ks=0.85,
        sigma_alpha=0.12,
        metal=True,
        specular_color=(0.96, 0.64, 0.54),
    ),
    "aluminium": Material(
        kd=(0.0, 0.0, 0.0), ks=0.8, sigma_alpha=0.15, metal=True, specular_color=(0.91, 0.92, 0.92)
    ),
    # surroundings
    "ground": Material(kd=(0.30, 0.27, 0.22), ks=0.02, sigma_alpha=0.45),
    "backdrop": Material(kd=(0.42, 0.40, 0.37), ks=0.03, sigma_alpha=0.40),
    "stone": Material(kd=(0.55, 0.50, 0.42), ks=0.06, sigma_alpha=0.35),
}

# Body colours of multicoloured objects: saturated enough that K_D is never
# parallel to a white K_S (grey patches would be unseparable by design).
_PALETTE = np.array(
    [
        [0.70, 0.16, 0.10],
        [0.16, 0.55, 0.20],
        [0.14, 0.22, 0.66],
        [0.74, 0.60, 0.10],
        [0.60, 0.16, 0.50],
        [0.10, 0.50, 0.56],
        [0.80, 0.42, 0.12],
        [0.40, 0.20, 0.70],
    ]
)


def _material(m: str | Material | dict) -> Material:
    if isinstance(m, Material):
        return m
    if isinstance(m, dict):
        return Material(**m)
    if m not in MATERIALS:
        raise InputError(f"material={m!r}: unknown; use one of {sorted(MATERIALS)} or a Material")
    return MATERIALS[m]


# --------------------------------------------------------------------------- primitives
# Each primitive answers intersect(o, d) -> (t, n) for N rays at once: the
# nearest hit distance t > _EPS (inf on a miss) and the outward unit normal there.


class _Sphere:
    def __init__(self, center, radius, material):
        self.c = np.asarray(center, float)
        self.r = float(radius)
        self.material = material
        self.bound = (self.c, self.r)

    def intersect(self, o, d):
        oc = o - self.c
        b = np.einsum("ij,ij->i", oc, d)
        cc = np.einsum("ij,ij->i", oc, oc) - self.r**2
        disc = b * b - cc
        hit = disc >= 0
        sq = np.sqrt(np.where(hit, disc, 0.0))
        t1, t2 = -b - sq, -b + sq
        t = np.where(t1 > _EPS, t1, np.where(t2 > _EPS, t2, np.inf))
        t = np.where(hit, t, np.inf)
        p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
        return t, (p - self.c) / self.r

    def describe(self, r, origin):
        return {"kind": "sphere", "center": r @ (self.c - origin), "radius": self.r}


class _Cylinder:
    """Finite solid cylinder: side surface plus two caps."""

    def __init__(self, center, axis, radius, half_length, material):
        self.c = np.asarray(center, float)
        self.a = np.asarray(axis, float) / np.linalg.norm(axis)
        self.r = float(radius)
        self.h = float(half_length)
        self.material = material
        self.bound = (self.c, math.hypot(self.r, self.h))

    def intersect(self, o, d):
        a = self.a
        oc = o - self.c
        da, oa = d @ a, oc @ a
        dp = d - da[:, None] * a
        op = oc - oa[:, None] * a
        qa = np.einsum("ij,ij->i", dp, dp)
        qb = 2 * np.einsum("ij,ij->i", dp, op)
        qc = np.einsum("ij,ij->i", op, op) - self.r**2
        disc = qb * qb - 4 * qa * qc
        ok = (disc >= 0) & (qa > 1e-12)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        den = np.where(ok, 2 * qa, 1.0)
        t_side = np.full(len(o), np.inf)
        for root in ((-qb - sq) / den, (-qb + sq) / den):
            good = ok & (root > _EPS) & (np.abs(oa + root * da) <= self.h) & (root < t_side)
            t_side = np.where(good, root, t_side)
        t_best, is_cap, cap_sign = t_side, np.zeros(len(o), bool), np.zeros(len(o))
        safe_da = np.where(np.abs(da) > 1e-12, da, 1.0)
        for sign in (1.0, -1.0):
            tc = (sign * self.h - oa) / safe_da
            pc = op + tc[:, None] * dp
            good = (
                (np.abs(da) > 1e-12)
                & (tc > _EPS)
                & (np.einsum("ij,ij->i", pc, pc) <= self.r**2)
                & (tc < t_best)
            )
            t_best = np.where(good, tc, t_best)
            is_cap |= good
            cap_sign = np.where(good, sign, cap_sign)
        tt = np.where(np.isfinite(t_best), t_best, 0.0)
        radial = op + tt[:, None] * dp
        n_side = radial / self.r
        n = np.where(is_cap[:, None], cap_sign[:, None] * a, n_side)
        return t_best, n

    def describe(self, r, origin):
        return {
            "kind": "cylinder",
            "center": r @ (self.c - origin),
            "axis": r @ self.a,
            "radius": self.r,
            "half_length": self.h,
        }


class _Polytope:
    """Convex polytope {p : n_k . p <= d_k for all k} (prisms, wedges, boxes)."""

    def __init__(self, normals, offsets, material, bound):
        self.n = np.asarray(normals, float)
        self.n /= np.linalg.norm(self.n, axis=1, keepdims=True)
        self.d = np.asarray(offsets, float)
        self.material = material
        self.bound = (np.asarray(bound[0], float), float(bound[1]))  # enclosing sphere

    def intersect(self, o, d):
        den = d @ self.n.T  # (N, K)
        num = self.d[None, :] - o @ self.n.T
        with np.errstate(divide="ignore", invalid="ignore"):
            tk = num / den
        entering = den < -1e-12
        exiting = den > 1e-12
        parallel_out = (~entering & ~exiting) & (num < 0)
        t_in_k = np.where(entering, tk, -np.inf)
        t_in = t_in_k.max(axis=1)
        k_in = t_in_k.argmax(axis=1)
        t_out = np.where(exiting, tk, np.inf).min(axis=1)
        hit = (t_in <= t_out) & ~parallel_out.any(axis=1) & (t_in > _EPS)
        t = np.where(hit, t_in, np.inf)
        return t, self.n[k_in]

    def describe(self, r, origin):
        return {"kind": "polytope", "normals": self.n @ r.T, "offsets": self.d - self.n @ origin}


class _Rect:
    """Finite plane patch (two-sided; the normal returned faces the ray)."""

    def __init__(self, center, normal, u_axis, half_u, half_v, material):
        self.c = np.asarray(center, float)
        self.nrm = np.asarray(normal, float) / np.linalg.norm(normal)
        u = np.asarray(u_axis, float)
        u = u - (u @ self.nrm) * self.nrm
        self.u = u / np.linalg.norm(u)
        self.v = np.cross(self.nrm, self.u)
        self.hu, self.hv = float(half_u), float(half_v)
        self.material = material
        self.bound = (self.c, math.hypot(self.hu, self.hv))

    def intersect(self, o, d):
        den = d @ self.nrm
        safe = np.where(np.abs(den) > 1e-12, den, 1.0)
        t = ((self.c - o) @ self.nrm) / safe
        p = o + t[:, None] * d - self.c
        hit = (
            (np.abs(den) > 1e-12)
            & (t > _EPS)
            & (np.abs(p @ self.u) <= self.hu)
            & (np.abs(p @ self.v) <= self.hv)
        )
        n = np.where((den < 0)[:, None], self.nrm, -self.nrm) * np.ones((len(o), 1))
        return np.where(hit, t, np.inf), n

    def describe(self, r, origin):
        return {
            "kind": "rect",
            "center": r @ (self.c - origin),
            "normal": r @ self.nrm,
            "u_axis": r @ self.u,
            "v_axis": r @ self.v,
            "half_u": self.hu,
            "half_v": self.hv,
        }


def _may_hit(prim, o, d):
    """Rays (N,) that pass through the primitive's enclosing sphere (cheap culling)."""
    c, r = prim.bound
    oc = o - c
    b = np.einsum("ij,ij->i", oc, d)
    cc = np.einsum("ij,ij->i", oc, oc) - (1.001 * r) ** 2
    return (b * b >= cc) & ((cc <= 0) | (b < 0))


def _surround(prim):
    """Mark a primitive as surroundings (ground, backdrop): no colour patches on it."""
    prim.surround = True
    return prim


def _trace(prims, o, d):
    """Nearest hit over primitives: t (N,), normal (N,3), primitive index (N,) (-1 = miss)."""
    t_best = np.full(len(o), np.inf)
    n_best = np.zeros((len(o), 3))
    idx = np.full(len(o), -1)
    for k, prim in enumerate(prims):
        sel = np.flatnonzero(_may_hit(prim, o, d))
        if sel.size == 0:
            continue
        t, n = prim.intersect(o[sel], d[sel])
        closer = t < t_best[sel]
        which = sel[closer]
        t_best[which] = t[closer]
        n_best[which] = n[closer]
        idx[which] = k
    return t_best, n_best, idx


def _occluded(prims, p, d, own=None):
    """True where the ray p + t d (t > 0) hits any primitive (a cast shadow).

    p (N,3); d (N,3) or one direction (3,); own (N,) index of the primitive each
    point lies on: every primitive is convex, so it cannot shadow its own points
    beyond their attached shadow, and is skipped for them.
    """
    blocked = np.zeros(len(p), bool)
    for k, prim in enumerate(prims):
        todo = ~blocked if own is None else ~blocked & (own != k)
        todo = np.flatnonzero(todo)
        if todo.size == 0:
            continue
        dk = np.broadcast_to(d, (todo.size, 3)) if d.ndim == 1 else d[todo]
        keep = _may_hit(prim, p[todo], dk)
        todo, dk = todo[keep], dk[keep]
        if todo.size == 0:
            continue
        t, _ = prim.intersect(p[todo], dk)
        blocked[todo[np.isfinite(t)]] = True
    return blocked


# --------------------------------------------------------------------------- camera


def camera_from_enu(azimuth_deg: float, elevation_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """Rotation ENU -> OpenCV camera frame for a camera's optical-axis orientation.

    Parameters
    ----------
    azimuth_deg : float
        Optical axis azimuth [degrees], clockwise from true north (0 = north, 90 = east).
    elevation_deg : float
        Optical axis elevation above the horizon [degrees] (negative looks down).
    roll_deg : float
        Rotation of the camera about its optical axis [degrees], right-handed about
        the forward axis (positive turns the image's x axis toward its y axis).

    Returns
    -------
    (3, 3) ndarray
        R with v_cam = R @ v_enu; its rows are the camera's x (right), y (down) and
        z (forward) axes expressed in ENU.
    """
    from solargonio.camera import rotation_from_azimuth_elevation_roll

    # one convention for the whole package: solargonio.camera's
    return np.asarray(
        rotation_from_azimuth_elevation_roll(azimuth_deg, elevation_deg, roll_deg), float
    )


@dataclass
class _Camera:
    height: int
    width: int
    cam_from_world: np.ndarray  # (3,3)
    target: np.ndarray  # world point at the image centre
    fov_deg: float | None  # None = orthographic
    distance: float  # camera centre to target [world units]

    @property
    def focal(self) -> float | None:
        if self.fov_deg is None:
            return None
        return (self.width / 2) / math.tan(math.radians(self.fov_deg) / 2)

    def rays(self):
        """World-frame ray origins and unit directions (H*W, 3), row-major pixels."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(float)
        cx, cy = (self.width - 1) / 2, (self.height - 1) / 2
        r_wc = self.cam_from_world.T
        fwd = r_wc[:, 2]
        centre = self.target - self.distance * fwd
        if self.fov_deg is None:
            o_cam = np.stack([u - cx, v - cy, np.zeros_like(u)], -1).reshape(-1, 3)
            d_cam = np.broadcast_to([0.0, 0.0, 1.0], o_cam.shape)
            o = centre + o_cam @ r_wc.T
            d = np.ascontiguousarray(d_cam @ r_wc.T)
        else:
            f = self.focal
            d_cam = np.stack([(u - cx) / f, (v - cy) / f, np.ones_like(u)], -1).reshape(-1, 3)
            d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
            o = np.broadcast_to(centre, d_cam.shape).copy()
            d = d_cam @ r_wc.T
        return o, d


# --------------------------------------------------------------------------- scene layout


def _layout(
    shape,
    size,
    *,
    outdoor,
    up,
    toward,
    lateral,
    mat,
    ground,
    prism_facets_deg,
    plane_tilt_deg,
    ground_mat=None,
):
    """Primitives of a scene in world coordinates and the image-centre target.

    ``up``: normal of the supporting surface (ground/backdrop); ``toward``: unit
    vector from the scene toward the camera projected off ``axis``; ``lateral``:
    camera right. Objects with an axis (cylinder, prism) are parallel to
    ``axis`` = the image-vertical direction (up outdoors, image y indoors).
    """
    up, toward, lateral = (np.asarray(a, float) for a in (up, toward, lateral))
    if ground_mat is None:
        ground_mat = MATERIALS["ground" if outdoor else "backdrop"]
    h_img, w_img = size
    s = float(min(h_img, w_img))
    # axis of cylinders/prisms: vertical in the image
    axis = up if outdoor else np.cross(toward, lateral)  # indoor: image y (down)
    axis = axis / np.linalg.norm(axis)
    prims: list = []

    def prism(center, radius, half_len, facets_deg):
        normals, offsets = [], []
        for th in np.radians(facets_deg):
            nk = np.cos(th) * toward + np.sin(th) * lateral
            normals.append(nk)
            offsets.append(nk @ center + radius)
        normals += [-toward, axis, -axis]
        offsets += [
            -toward @ center + 0.35 * radius,
            axis @ center + half_len,
            -axis @ center + half_len,
        ]
        return _Polytope(normals, offsets, mat, (center, math.hypot(3 * radius, half_len)))

    if shape == "composite":
        mat_b = ground_mat
        r1, r2, rc = 0.2 * s, 0.11 * s, 0.13 * s
        if outdoor:
            base = np.zeros(3)
            target = base + 0.2 * s * up
            prims.append(_Sphere(base - 0.22 * s * lateral + r1 * up, r1, mat))
            prims.append(
                _Cylinder(
                    base + 0.22 * s * lateral + 0.28 * s * up,
                    up,
                    rc,
                    0.28 * s,
                    MATERIALS["plastic_blue"],
                )
            )
            prims.append(
                _Sphere(
                    base + 0.02 * s * lateral + 0.3 * s * toward + r2 * up, r2, MATERIALS["matte"]
                )
            )
            prims.append(_surround(_Rect(base, up, lateral, 1.6 * s, 1.6 * s, mat_b)))
        else:
            back = np.zeros(3)  # backdrop plane through the origin, facing the camera
            target = back + 0.2 * s * up
            prims.append(_Sphere(back - 0.2 * s * lateral + r1 * up, r1, mat))
            prims.append(
                _Cylinder(
                    back + 0.24 * s * lateral + rc * up,
                    axis,
                    rc,
                    0.36 * h_img,
                    MATERIALS["plastic_blue"],
                )
            )
            prims.append(
                _Sphere(
                    back - 0.05 * s * lateral + 0.3 * h_img * axis + r2 * up, r2, MATERIALS["matte"]
                )
            )
            prims.append(_surround(_Rect(back, up, lateral, 2.0 * w_img, 2.0 * h_img, mat_b)))
        return prims, target

    center = np.zeros(3)
    if shape == "sphere":
        r = 0.42 * s
        if outdoor:
            center = r * up
        prims.append(_Sphere(center, r, mat))
    elif shape == "cylinder":
        r = 0.3 * s
        half = (0.34 * s) if outdoor else 0.75 * h_img
        if outdoor:
            center = half * up
        prims.append(_Cylinder(center, axis, r, half, mat))
    elif shape == "prism":
        r = 0.3 * s
        half = (0.34 * s) if outdoor else 0.75 * h_img
        if outdoor:
            center = half * up
        prims.append(prism(center, r, half, prism_facets_deg))
    elif shape == "plane":
        ax, ay = np.radians(plane_tilt_deg)
        nrm = (
            np.cos(ax) * np.cos(ay) * toward
            + np.sin(ax) * lateral
            + np.sin(ay) * np.cross(lateral, toward)
        )
        nrm /= np.linalg.norm(nrm)
        if outdoor:
            center = 0.3 * s * up
        prims.append(_Rect(center, nrm, lateral, 0.42 * w_img, 0.42 * h_img, mat))
    else:
        raise InputError(f"shape={shape!r}: unknown; use one of {list(SHAPES)}")
    if ground:
        g_mat = ground_mat
        if outdoor:
            prims.append(_surround(_Rect(np.zeros(3), up, lateral, 1.6 * s, 1.6 * s, g_mat)))
        else:
            behind = -0.45 * s * toward  # backdrop just behind the object
            prims.append(_surround(_Rect(behind, up, lateral, 2.0 * w_img, 2.0 * h_img, g_mat)))
    return prims, center


# --------------------------------------------------------------------------- albedo


def _noise_params(scale, rng, n_waves=10):
    """Random plane waves of a smooth band-limited noise (wavelengths scale/4..scale)."""
    k_dir = rng.normal(size=(n_waves, 3))
    k_dir /= np.linalg.norm(k_dir, axis=1, keepdims=True)
    k_mag = 2 * np.pi * rng.uniform(1.0, 4.0, n_waves) / scale
    phase = rng.uniform(0, 2 * np.pi, n_waves)
    amp = rng.uniform(0.5, 1.0, n_waves) / np.arange(1, n_waves + 1) ** 0.3
    return k_dir * k_mag[:, None], phase, amp / math.sqrt((amp**2).sum() / 2)


def _noise(params, points):
    """The noise of `_noise_params` at 3D points: unit std."""
    k, phase, amp = params
    return np.sin(points @ k.T + phase) @ amp


class _AlbedoField:
    """Reflectance as a function of surface position, fixed when the scene is built.

    Multicolour patches are 3D Voronoi cells whose seeds are visible points of
    each object; the texture (smooth noise, soft stripes, gloss variation) is a
    field in 3D, so any point of a surface (seen by the camera or reached by an
    interreflection ray) gets the same reflectance.
    """

    def __init__(self, prims, rng, scale, multicolor, texture, vis_points, vis_idx):
        self.prims = prims
        self.patches = {}
        for k, prim in enumerate(prims):
            sel = np.flatnonzero(vis_idx == k)
            m = prim.material
            is_object = not getattr(prim, "surround", False)
            if multicolor and is_object and not m.metal and sel.size > 8:
                n_patch = 5
                seeds = vis_points[rng.choice(sel, n_patch, replace=False)]
                colours = _PALETTE[rng.permutation(len(_PALETTE))[:n_patch]]
                self.patches[k] = (seeds, colours)
        self.texture = None
        if texture:
            lum = _noise_params(scale, rng)
            chroma = [_noise_params(scale, rng) for _ in range(3)]
            stripe_dir = rng.normal(size=3)
            stripe_dir /= np.linalg.norm(stripe_dir)
            period = scale * rng.uniform(0.12, 0.2)
            gloss = _noise_params(scale, rng)
            self.texture = (lum, chroma, stripe_dir, period, gloss)

    def __call__(self, points, prim_idx):
        """K_D (N,3), ks (N,), sigma (N,), specular colour (N,3), metal (N,) at points."""
        n = len(points)
        kd = np.zeros((n, 3))
        ks = np.zeros(n)
        sig = np.full(n, np.nan)
        ksc = np.ones((n, 3))
        metal = np.zeros(n, bool)
        for k, prim in enumerate(self.prims):
            sel = prim_idx == k
            m = prim.material
            kd[sel] = m.kd
            ks[sel] = m.ks
            sig[sel] = m.sigma_alpha
            ksc[sel] = m.specular_color
            metal[sel] = m.metal
            if k in self.patches and sel.any():
                seeds, colours = self.patches[k]
                dist = np.linalg.norm(points[sel][:, None, :] - seeds[None], axis=2)
                kd[sel] = colours[dist.argmin(axis=1)]
        if self.texture is not None:
            lum, chroma, stripe_dir, period, gloss = self.texture
            # multiplicative albedo texture fixed to the surface: smooth noise + soft stripes
            stripes = 0.5 * (1 + np.tanh(4 * np.sin(2 * np.pi * (points @ stripe_dir) / period)))
            chroma_v = np.stack([_noise(c, points) for c in chroma], -1)
            factor = (
                (1 + 0.22 * _noise(lum, points))[:, None]
                * (1 + 0.08 * chroma_v)
                * (1 - 0.35 * stripes)[:, None]
            )
            kd = np.clip(kd * np.clip(factor, 0.25, 1.8), 0.0, 0.95)
            # gloss varies too, more gently (wear, coating thickness)
            g = _noise(gloss, points)
            ks = ks * np.clip(1 + 0.12 * g, 0.6, 1.4)
            sig = sig * np.clip(1 - 0.08 * g, 0.7, 1.3)
        return kd, ks, sig, ksc, metal


# --------------------------------------------------------------------------- light sources


def diffuser_profile(radius: float, distance: float, n: int = 256):
    """Angular radiance profile of the thesis's spherical diffuser (EQ37).

    Parameters
    ----------
    radius : float
        Diffuser radius R [any length unit].
    distance : float
        Distance H from the point light to the diffuser's surface [same unit].
    n : int
        Number of samples over [0, epsilon).

    Returns
    -------
    phi : (n,) ndarray
        Angles from the source's centre direction [rad], up to epsilon = acos(R / (R + H)).
    radiance : (n,) ndarray
        L(phi) of EQ37 with C = 1, normalised to L(0) = 1 [unitless].
    """
    if not (radius > 0 and distance > 0):
        raise InputError(f"diffuser radius={radius}, distance={distance}: both must be > 0")
    r, h = float(radius), float(distance)
    eps = math.acos(r / (r + h))
    phi = (np.arange(n) + 0.5) / n * eps
    num = (r + h) * np.cos(phi) - r
    den = ((r + h - r * np.cos(phi)) ** 2 + (r * np.sin(phi)) ** 2) ** 1.5
    lum = np.clip(num, 0, None) / den
    return phi, lum / lum.max()


def diffuser_sigma_deg(radius: float, distance: float) -> float:
    """Standard deviation sigma_e of the diffuser's profile along one axis [degrees].

    Computed numerically from EQ37 as the second moment of the source's radiance
    over the disc of directions, projected on one axis (the quantity that adds to
    the specular lobe's width in EQ38).
    """
    phi, lum = diffuser_profile(radius, distance, 2048)
    w = lum * np.sin(phi)  # solid-angle weight of a ring
    return math.degrees(math.sqrt(((phi**2) * w).sum() / w.sum() / 2))


def _extended_source(center_dir, radius, distance, n_rings=10):
    """Directions (K,3) and weights (K,) (sum 1) sampling EQ37 around ``center_dir``."""
    c = np.asarray(center_dir, float)
    c /= np.linalg.norm(c)
    helper = np.array([0.0, 1.0, 0.0]) if abs(c[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(c, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(c, e1)
    r, h = float(radius), float(distance)
    eps = math.acos(r / (r + h))
    dirs, weights = [], []
    edges = np.linspace(0, eps, n_rings + 1)
    for i in range(n_rings):
        phi = 0.5 * (edges[i] + edges[i + 1])
        num = (r + h) * math.cos(phi) - r
        den = ((r + h - r * math.cos(phi)) ** 2 + (r * math.sin(phi)) ** 2) ** 1.5
        lum = max(num, 0.0) / den
        n_az = max(1, 6 * i + 4)
        ring_w = lum * (math.cos(edges[i]) - math.cos(edges[i + 1])) * 2 * math.pi
        for j in range(n_az):
            psi = 2 * math.pi * (j + 0.5 * (i % 2)) / n_az
            dirs.append(
                math.cos(phi) * c + math.sin(phi) * (math.cos(psi) * e1 + math.sin(psi) * e2)
            )
            weights.append(ring_w / n_az)
    w = np.array(weights)
    return np.array(dirs), w / w.sum()


# --------------------------------------------------------------------------- atmosphere

# Effective wavelengths of the camera's R, G, B bands [micrometres].
_BAND_UM = np.array([0.610, 0.540, 0.465])
# Ozone (Chappuis band) optical depth per band for ~300 DU.
_OZONE_TAU = np.array([0.035, 0.030, 0.010])


def atmosphere(
    elevation_deg,
    altitude_m: float = 0.0,
    aerosol_depth: float = 0.10,
    angstrom: float = 1.3,
):
    """Clear-sky direct sun and sky irradiance per band from air mass.

    A small spectral clear-sky model: Kasten–Young (1989) relative air mass
    (via pvlib), pressure-corrected for altitude; per band extinction by Rayleigh
    scattering (tau ~ 0.0088 lambda^-4.05), aerosol (Angstrom law) and ozone.
    The light scattered out of the beam feeds the sky: half of the Rayleigh
    part and 72 % of the aerosol part (single-scattering albedo 0.9, 80 %
    forward) reach the ground, the aerosol half of it as a circumsolar
    brightening around the sun. The camera is white-balanced to the zenith
    sun, so the beam at zenith is (1, 1, 1).

    Parameters
    ----------
    elevation_deg : array_like
        Apparent sun elevation [degrees]. Below 0 gives zeros.
    altitude_m : float
        Site altitude [m].
    aerosol_depth : float
        Aerosol optical depth at 550 nm [unitless] (0.05 very clear .. 0.3 hazy).
    angstrom : float
        Angstrom exponent of the aerosol [unitless].

    Returns
    -------
    dict of ndarrays, each (N, 3) per band [relative irradiance, zenith beam = 1]:
        ``beam`` normal-incidence direct sun; ``sky_iso_h`` isotropic sky on a
        horizontal surface; ``circumsolar_h`` circumsolar sky on a horizontal
        surface; ``global_h`` total on a horizontal surface; and ``airmass`` (N,).
    """
    import pvlib

    el = np.atleast_1d(np.asarray(elevation_deg, float))
    pressure = pvlib.atmosphere.alt2pres(altitude_m) / 101325.0
    zen = np.clip(90.0 - el, 0.0, 90.0)
    am_rel = np.asarray(pvlib.atmosphere.get_relative_airmass(zen, model="kastenyoung1989"), float)
    am = am_rel * pressure  # absolute air mass (Rayleigh scales with pressure)
    tau_r = 0.0088 * _BAND_UM**-4.05
    tau_a = aerosol_depth * (_BAND_UM / 0.55) ** -angstrom
    tau = tau_r + tau_a + _OZONE_TAU
    e0 = np.exp(tau)  # white balance: beam at zenith (air mass 1, sea level) = 1
    trans = np.exp(-tau[None, :] * am[:, None])
    up = el > 0
    sin_el = np.where(up, np.sin(np.radians(el)), 0.0)[:, None]
    beam = np.where(up[:, None], e0 * trans, 0.0)
    lost = e0 * (1 - trans) * sin_el
    sky_r = 0.5 * (tau_r / tau) * lost
    sky_a = 0.72 * (tau_a / tau) * lost
    sky_iso = sky_r + 0.5 * sky_a
    circ = 0.5 * sky_a
    return {
        "beam": beam,
        "sky_iso_h": np.where(up[:, None], sky_iso, 0.0),
        "circumsolar_h": np.where(up[:, None], circ, 0.0),
        "global_h": beam * sin_el + sky_iso + circ,
        "airmass": np.where(up, am, np.nan),
    }


SKY_MODELS = ("isotropic", "horizon")
_SKY_HORIZON = 1.5  # horizon brightening of the "horizon" sky: L(90 deg) / L(zenith) = 2.5


def _sky_shape(cos_up, model):
    """Relative sky radiance by direction, normalised so a horizontal surface gets pi.

    "isotropic": 1. "horizon": (1 + a (1 - mu)^4) / (1 + a / 15), mu = d . up, the
    clear sky's brightening toward the horizon (the circumsolar part is separate).
    """
    mu = np.clip(cos_up, 0, 1)
    if model == "isotropic":
        return np.ones_like(mu)
    if model == "horizon":
        return (1 + _SKY_HORIZON * (1 - mu) ** 4) / (1 + _SKY_HORIZON / 15)
    raise InputError(f"sky_model={model!r}: use one of {list(SKY_MODELS)}")


def _fibonacci_sphere(n):
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    phi = np.pi * (3 - math.sqrt(5)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


@dataclass
class _Environment:
    """What each pixel's hemisphere sees, for the sky, the ground and interreflection.

    v_sky, v_rest : (N,) cosine-weighted solid angles [sr] of the open sky and of
        the ground / anything not resolved; with v_obj they sum to pi.
    pair_pixel : (P,) pixel (index into the hit arrays) of each interreflection pair.
    pair_normal : (P,3) world normal of the other object's point seen along the pair.
    pair_kdw : (P,3) that point's K_D times the pair's cosine-weighted solid angle / pi.
    bounce_sky, bounce_ground : (N,3) sums over a pixel's pairs of pair_kdw (1 +- n.up) / 2:
        times the sky's (ground's) horizontal irradiance, the irradiance reflected to
        the pixel by other objects from the sky (ground).
    """

    v_sky: np.ndarray
    v_rest: np.ndarray
    pair_pixel: np.ndarray
    pair_normal: np.ndarray
    pair_kdw: np.ndarray
    bounce_sky: np.ndarray
    bounce_ground: np.ndarray


def _environment(
    prims,
    albedo,
    points,
    normals,
    up,
    own=None,
    n_dirs=192,
    interreflection=True,
    sky_model="isotropic",
    chunk=16384,
):
    """Ray-cast each pixel's hemisphere over a Fibonacci set of directions.

    The open sky's factor is applied as a ratio to the analytic pi (1 + n.up) / 2,
    so unoccluded pixels get the exact value. Directions that meet another
    object (not the ground or backdrop) become interreflection pairs: that
    point's diffuse radiance replaces the ground's. Only (pixel, direction) pairs
    inside a primitive's bounding cone are ray-cast; every primitive is convex,
    so a pixel's own primitive is skipped.
    """
    dirs = _fibonacci_sphere(n_dirs)
    is_sky = dirs @ up > 0
    analytic = np.pi * (1 + normals @ up) / 2
    v_sky = analytic.copy()
    v_obj = np.zeros(len(points))
    pairs_pix, pairs_n, pairs_kdw = [], [], []
    is_object = np.array([not getattr(p, "surround", False) for p in prims], bool)
    for i0 in range(0, len(points), chunk):
        sl = slice(i0, i0 + chunk)
        n, p = normals[sl], points[sl] + normals[sl] * (10 * _EPS)
        cos_nd = np.clip(n @ dirs.T, 0, None)  # (c, K)
        t_best = np.full(cos_nd.shape, np.inf)
        hit_k = np.full(cos_nd.shape, -1, np.int16)
        for k, prim in enumerate(prims):
            c, r = prim.bound
            oc = c - p
            dist = np.linalg.norm(oc, axis=1)
            inside = dist <= r * 1.001
            cos_cone = np.sqrt(np.clip(1 - (r * 1.001 / np.maximum(dist, 1e-12)) ** 2, 0, 1))
            toward = oc / np.maximum(dist, 1e-12)[:, None]
            cand = (inside[:, None] | ((toward @ dirs.T) >= cos_cone[:, None])) & (cos_nd > 0)
            if not (interreflection and is_object[k]):
                cand &= is_sky[None, :]  # only occlusion of the sky matters
            if own is not None:
                cand &= (own[sl] != k)[:, None]
            ii, kk = np.nonzero(cand)
            if ii.size == 0:
                continue
            t, _ = prim.intersect(p[ii], dirs[kk])
            closer = t < t_best[ii, kk]
            t_best[ii[closer], kk[closer]] = t[closer]
            hit_k[ii[closer], kk[closer]] = k
        total = cos_nd.sum(axis=1)
        safe_total = np.where(total > 0, total, 1.0)
        open_sky = is_sky & (hit_k < 0)
        # ratio estimator: the analytic isotropic factor times (shape-weighted open sky) /
        # (whole sky) over the same directions, so quadrature errors largely cancel
        shape = _sky_shape(dirs @ up, sky_model)
        sky_total = (cos_nd * is_sky).sum(axis=1)
        sky_seen = (cos_nd * open_sky * shape).sum(axis=1)
        ratio = np.where(sky_total > 0, sky_seen / np.where(sky_total > 0, sky_total, 1), 1)
        v_sky[sl] *= ratio
        if interreflection and is_object.any():
            obj_hit = (hit_k >= 0) & is_object[np.maximum(hit_k, 0)]
            v_obj[sl] += (cos_nd * obj_hit).sum(axis=1) * np.pi / safe_total
            # the bounce is smooth: every other direction (an interleaved Fibonacci
            # spiral) with twice the weight carries it at half the cost
            obj_hit[:, 1::2] = False
            ii, kk = np.nonzero(obj_hit)
            if ii.size:
                w = 2 * cos_nd[ii, kk] / safe_total[ii]  # (solid-angle weight) / pi
                hp = p[ii] + t_best[ii, kk][:, None] * dirs[kk]
                hk = hit_k[ii, kk].astype(int)
                hn = np.zeros((ii.size, 3))
                for k in np.unique(hk):
                    sel = hk == k
                    _, hn[sel] = prims[k].intersect(p[ii[sel]], dirs[kk[sel]])
                kd_hit = albedo(hp, hk)[0]
                pairs_pix.append(ii + i0)
                pairs_n.append(hn.astype(np.float32))
                pairs_kdw.append((kd_hit * w[:, None]).astype(np.float32))
    v_rest = np.clip(np.pi - v_sky - v_obj, 0, None)

    def cat(parts, shape):
        return np.concatenate(parts) if parts else np.zeros(shape, np.float32)

    pix = cat(pairs_pix, (0,)).astype(np.int64)
    pn, kdw = cat(pairs_n, (0, 3)), cat(pairs_kdw, (0, 3))
    nu = pn @ up
    bounce = []
    for sign in (1, -1):
        part = kdw * ((1 + sign * nu) / 2)[:, None]
        bounce.append(
            np.stack(
                [np.bincount(pix, weights=part[:, m], minlength=len(points)) for m in range(3)],
                -1,
            )
        )
    return _Environment(v_sky, v_rest, pix, pn, kdw, bounce[0], bounce[1])


# --------------------------------------------------------------------------- shading


_IOR_DIELECTRIC = 1.5  # refractive index of the dielectrics' interface (plastics, paint)


def _fresnel_dielectric(c, n_ior=_IOR_DIELECTRIC):
    """Unpolarised Fresnel reflectance for cos(theta_d) = c from air into index n_ior."""
    c = np.clip(c, 1e-6, 1.0)
    g = np.sqrt(n_ior**2 - 1 + c * c)
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1) / (c * (g - c) + 1)
    return 0.5 * a * a * (1 + b * b)


def _coat_transmission(c):
    """Body light through a glossy dielectric coating at cos(theta) = c, 1 at normal incidence.

    sqrt((1 - F(theta)) / (1 - F(0))), F the smooth interface's Fresnel reflectance
    (IOR 1.5). A rough interface transmits more evenly than a smooth one; Mitsuba's
    ``roughplastic`` (GGX alpha 0.12-0.3, tabulated rough transmittance) measures
    0.72 / 0.81 / 0.87 / 0.92 / 0.98 at cos(i) 0.1 / 0.2 / 0.3 / 0.43 / 0.6 relative to
    normal incidence (bench/pbr/RESULTS.md); the smooth factor gives 0.45 / 0.69 / 0.84 /
    0.92 / 0.98 there, its square root 0.67 / 0.83 / 0.92 / 0.96 / 0.99.
    """
    f0 = _fresnel_dielectric(np.ones(1))
    return np.sqrt(np.clip((1 - _fresnel_dielectric(c)) / (1 - f0), 0, None))


# cosine-weighted hemispherical mean of _coat_transmission: the factor of the body's
# share of light that arrives from all directions (sky, ground, other objects)
_COAT_DIFFUSE_IN = float(
    2 * np.mean(_coat_transmission((np.arange(2000) + 0.5) / 2000) * (np.arange(2000) + 0.5) / 2000)
)

# Unit 2D Gaussian samples (K, 2) for the blur of the coating's mirror image: radii at
# the quantiles of a Rayleigh law, golden-angle azimuths (deterministic, no noise)
_LOBE_K = 32
_LOBE_RHO = np.sqrt(-2 * np.log(1 - (np.arange(_LOBE_K) + 0.5) / _LOBE_K))
_LOBE_PHI = np.pi * (3 - math.sqrt(5)) * np.arange(_LOBE_K)


def _coat_environment(prims, points, normals, views, sig, up, own, sky_model, chunk=4096):
    """How much of the coating's mirror image of a pixel is open sky, and how much ground.

    The sky and ground reflected by a glossy coating, blurred by its roughness: the
    facet normals spread with width sigma around n, so the mirror direction
    r = reflect(-v, n) spreads with width 2 sigma. Per pixel, `_LOBE_K` directions
    around r (Gaussian of width 2 sigma); each that stays above the surface's tangent
    plane sees the sky (weighted by its angular shape) when it points above the horizon
    and no primitive blocks it, ground-like radiance otherwise (the ground, or another
    object, below or in the way). Directions under the tangent plane see nothing (the
    lobe's masking at grazing view).

    Returns
    -------
    sky_gain, ground_gain : (N,) fractions of the lobe [unitless]; the reflected
        radiance is sky_gain L_sky + ground_gain L_ground.
    """
    n_pix = len(points)
    sky_gain = np.zeros(n_pix)
    ground_gain = np.zeros(n_pix)
    for i0 in range(0, n_pix, chunk):
        sl = slice(i0, i0 + chunk)
        n, v = normals[sl], views[sl]
        r = 2 * (n * v).sum(1, keepdims=True) * n - v
        # an orthonormal pair perpendicular to r
        helper = np.where(np.abs(r[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
        t1 = np.cross(r, helper)
        t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
        t2 = np.cross(r, t1)
        theta = np.clip(2 * sig[sl, None] * _LOBE_RHO[None, :], 0, np.pi / 2)  # (c, K)
        off = (
            np.cos(_LOBE_PHI)[None, :, None] * t1[:, None]
            + np.sin(_LOBE_PHI)[None, :, None] * t2[:, None]
        )
        d = np.cos(theta)[..., None] * r[:, None] + np.sin(theta)[..., None] * off  # (c, K, 3)
        front = np.einsum("ckx,cx->ck", d, n) > 0
        cos_up = d @ up
        open_sky = front & (cos_up > 0)
        if prims:
            ii, kk = np.nonzero(open_sky)
            p = points[sl][ii] + n[ii] * (10 * _EPS)
            blocked = _occluded(prims, p, d[ii, kk], None if own is None else own[sl][ii])
            open_sky[ii[blocked], kk[blocked]] = False
        sky_gain[sl] = (open_sky * _sky_shape(cos_up, sky_model)).mean(axis=1)
        ground_gain[sl] = (front & ~open_sky).mean(axis=1)
    return sky_gain, ground_gain


def _shade(
    n, v, dirs, weights, vis, kd, ks, sig, ksc, metal, band_irr, model="eq27", coat_body=None
):
    """Diffuse and specular (N,3) for a set of weighted directional sources.

    n, v: (N,3) unit normal and view (toward the camera); dirs (K,3); weights (K,);
    vis (N,K) bool (not cast-shadowed); band_irr (3,) per-band irradiance.
    ``model`` "eq27": the thesis's simplified Torrance–Sparrow (Fresnel and
    geometric attenuation constant); "torrance_sparrow": the same Gaussian facet
    lobe times Fresnel F(theta_d) / F(0) (exact for dielectrics of index 1.5,
    Schlick with F0 = the metal's colour) and the V-groove masking-shadowing G of
    Torrance & Sparrow (1967), so ks and K_S keep their normal-incidence meaning.
    ``coat_body`` (N,) bool: those pixels' body light passes a glossy coating (incidence
    factor `_coat_transmission` per source direction; the view factor is the caller's).
    Works in pixel chunks so that memory stays O(chunk x K).
    """
    chunk = max(1, 1_000_000 // len(dirs))
    if len(n) > chunk:
        parts = [
            _shade(
                n[i : i + chunk],
                v[i : i + chunk],
                dirs,
                weights,
                vis[i : i + chunk],
                kd[i : i + chunk],
                ks[i : i + chunk],
                sig[i : i + chunk],
                ksc[i : i + chunk],
                metal[i : i + chunk],
                band_irr,
                model,
                None if coat_body is None else coat_body[i : i + chunk],
            )
            for i in range(0, len(n), chunk)
        ]
        return np.concatenate([a for a, _ in parts]), np.concatenate([b for _, b in parts])
    cos_i = n @ dirs.T  # (N,K)
    lit = (cos_i > 0) & vis
    w = weights[None, :] * lit
    cos_body = np.clip(cos_i, 0, None)
    if coat_body is not None and coat_body.any():
        cos_body = np.where(coat_body[:, None], cos_body * _coat_transmission(cos_body), cos_body)
    diffuse = (w * cos_body).sum(axis=1)[:, None] * kd * ~metal[:, None]
    if len(dirs) > 1 and np.ptp(v, axis=0).max() < 1e-9:
        # one view vector (orthographic): K half vectors instead of N x K
        half_k = dirs + v[0]
        half_k /= np.linalg.norm(half_k, axis=1, keepdims=True) + 1e-12
        half = np.broadcast_to(half_k, (len(n),) + half_k.shape)
        cos_a = np.clip(n @ half_k.T, -1, 1)
    else:
        half = dirs[None, :, :] + v[:, None, :]
        half /= np.linalg.norm(half, axis=2, keepdims=True) + 1e-12
        cos_a = np.clip(np.einsum("nkc,nc->nk", half, n), -1, 1)
    if len(dirs) > 1:
        # many source directions: alpha^2 = 2(1-c) + (1-c)^2/3 + O(alpha^6) (error < 1e-3
        # relative at alpha = 0.5 rad, where the lobe is already negligible), in float32
        one_c = (1 - cos_a).astype(np.float32)
        alpha2 = 2 * one_c + one_c * one_c / 3
        lobe = np.exp(-alpha2 / (2 * sig[:, None] ** 2).astype(np.float32))
    else:
        lobe = np.exp(-(np.arccos(cos_a) ** 2) / (2 * sig[:, None] ** 2))
    cos_r_raw = np.einsum("nc,nc->n", n, v)
    cos_r = np.clip(cos_r_raw, _MIN_COS_R, None)
    if model == "eq27":
        spec = (w * lobe).sum(axis=1) * ks / cos_r
        specular = spec[:, None] * ksc
    elif model == "torrance_sparrow":
        cos_d = np.clip(np.einsum("nkc,nc->nk", half, v), 1e-6, 1)  # = s . h
        g = np.minimum(
            1.0,
            np.minimum(
                2 * cos_a * np.clip(cos_r_raw, 0, None)[:, None] / cos_d,
                2 * cos_a * np.clip(cos_i, 0, None) / cos_d,
            ),
        )
        base = w * lobe * g  # (N,K)
        f_diel = _fresnel_dielectric(cos_d) / _fresnel_dielectric(np.ones(1))
        schlick = (1 - cos_d) ** 5
        spec_d = (base * f_diel).sum(axis=1)[:, None] * ksc  # dielectric: colour unchanged
        # metal: F0 + (1 - F0)(1 - c)^5 per band, normal incidence = ksc
        spec_m = (base.sum(axis=1)[:, None] * ksc) + (base * schlick).sum(axis=1)[:, None] * (
            1 - ksc
        )
        specular = np.where(metal[:, None], spec_m, spec_d) * (ks / cos_r)[:, None]
    else:
        raise InputError(f"reflectance={model!r}: use 'eq27' or 'torrance_sparrow'")
    return diffuse * band_irr, specular * band_irr


# --------------------------------------------------------------------------- sensor


def _srgb_encode(x):
    return np.where(
        x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.clip(x, 0.0031308, None), 1 / 2.4) - 0.055
    )


def _srgb_decode(y):
    return np.where(
        y <= 0.04045, y / 12.92, np.power((np.clip(y, 0.04045, None) + 0.055) / 1.055, 2.4)
    )


def _sensor(clean, rng, *, noise, shot_fraction, saturation, bit_depth, encoding):
    """Shot + read noise, clipping and quantization. Returns (frames float32, saturated)."""
    if not 0 <= shot_fraction <= 1:
        raise InputError(f"shot_fraction={shot_fraction}: must be within [0, 1]")
    if noise < 0:
        raise InputError(f"noise={noise}: must be >= 0 (a fraction of the saturation level)")
    sig0 = noise * saturation
    var = sig0**2 * (
        (1 - shot_fraction) + shot_fraction * np.clip(clean, 0, None) / (0.5 * saturation)
    )
    raw = clean + np.sqrt(var) * rng.standard_normal(clean.shape)
    saturated_sample = raw >= saturation
    raw = np.clip(raw, 0.0, saturation)
    if encoding == "linear":
        levels = 2**bit_depth - 1
        out = np.round(raw / saturation * levels) / levels * saturation
    elif encoding == "srgb":
        levels = 2**bit_depth - 1
        code = np.round(_srgb_encode(raw / saturation) * levels)
        out = _srgb_decode(code / levels) * saturation
    else:
        raise InputError(f"encoding={encoding!r}: use 'linear' or 'srgb'")
    return out.astype(np.float32), saturated_sample.any(axis=-1)


# --------------------------------------------------------------------------- the scene


@dataclass
class SyntheticScene:
    """A rendered image sequence with its ground truth.

    Shapes: F frames, H x W pixels. Vectors are in the OpenCV camera frame unless
    said otherwise. Radiance is linear, in frame units (the sensor saturates at
    ``saturation``; a white Lambertian surface facing a light of irradiance E
    shows E, i.e. frame units are pi x radiance).

    Invariant: ``frames ~= exposure * (diffuse + specular + ambient)`` up to noise,
    clipping and quantization (`clean` is the right-hand side). Outside ``mask``
    diffuse and specular are 0 and ``ambient`` holds the background seen directly
    (the sky outdoors; black indoors).

    For dielectrics the specular colour K_S is ``ks * illuminant``; for metals
    (``metal``) it is ``ks * ks_color * illuminant`` and ``kd`` is 0.
    """

    #: (F,H,W,3) float32 observed linear radiance: noise, quantization, clipping.
    frames: np.ndarray
    #: (F,H,W) bool: a band of the sample reached ``saturation`` (clipped).
    saturated: np.ndarray
    #: Sensor saturation level [frame units].
    saturation: float
    #: (H,W) bool object pixels (False = background).
    mask: np.ndarray
    #: (H,W,3) float32 unit outward normals, camera frame, NaN outside ``mask``.
    normals: np.ndarray
    #: (H,W) float32 height toward the camera (-z_cam) above the scene's reference plane
    #: [pixel units; pinhole: pixels at the scene centre's distance], NaN outside ``mask``.
    #: Reference: the object's centre plane (single objects indoors), the backdrop
    #: (indoor composite) or the plane through the image centre's target (outdoor).
    height: np.ndarray
    #: (H,W,3) float32 diffuse reflectance K_D per band (0 for metals and background).
    kd: np.ndarray
    #: (H,W) float32 specular strength (0 on background).
    ks: np.ndarray
    #: (H,W) float32 roughness sigma_alpha [rad], NaN on background.
    sigma_alpha: np.ndarray
    #: (F,3) float32 colour of the direct light, unit sum (K_S direction for dielectrics).
    illuminant: np.ndarray
    #: (F,) float32 band-mean irradiance of the direct light [frame units]; band m
    #: receives 3 * irradiance * illuminant_m.
    irradiance: np.ndarray
    #: (F,3) float32 unit vectors toward the light (an extended light's centre), camera frame.
    light_dirs: np.ndarray
    #: (F,H,W,3) float32 noiseless diffuse component of the direct light (before exposure).
    diffuse: np.ndarray
    #: (F,H,W,3) float32 noiseless specular component of the direct light (before exposure).
    specular: np.ndarray
    #: (F,H,W,3) float32 sky + circumsolar + ground bounce incl. their specular
    #: reflections (zeros indoors); background radiance outside ``mask``.
    ambient: np.ndarray
    #: (F,H,W) bool attached or cast shadow of the direct light's (centre) direction.
    shadow: np.ndarray
    #: (F,H,W,3) float32 outdoor ``coating=True``: the part of ``ambient`` the specular
    #: lobe reflects (the coating's image of the sky and ground, the circumsolar
    #: highlight); ``ambient - ambient_specular`` is the body's. None otherwise.
    ambient_specular: np.ndarray | None = None
    #: (F,) indoor light angles a [deg]; light direction (sin a, 0, -cos a).
    light_angles_deg: np.ndarray | None = None
    #: Outdoor: tz-aware frame times.
    times: list[_dt.datetime] | None = None
    #: Outdoor: (latitude [deg N], longitude [deg E], altitude [m]).
    site: tuple[float, float, float] | None = None
    #: (F,3) outdoor: unit sun vectors (apparent, refracted), ENU.
    sun_enu: np.ndarray | None = None
    #: (3,3) outdoor: rotation ENU -> camera (v_cam = R @ v_enu).
    camera_from_enu: np.ndarray | None = None
    # --- additions beyond INTERFACES.md ---
    #: (H,W,3) specular colour multiplier (1 for dielectrics; the metal's colour).
    ks_color: np.ndarray | None = None
    #: (H,W) bool metal pixels (no diffuse reflection).
    metal: np.ndarray | None = None
    #: (H,W) int16 index of the primitive seen at each pixel (-1 background).
    object_id: np.ndarray | None = None
    #: (H,W) float32 z_cam of the surface point [pixel units], NaN outside ``mask``.
    depth: np.ndarray | None = None
    #: (H,W,3) float32 surface points, camera frame (camera centre at the origin).
    points: np.ndarray | None = None
    #: (H,W,3) float32 unit vectors from the surface toward the camera, camera frame.
    view: np.ndarray | None = None
    #: (F,) float32 relative exposure applied to the frames (ones unless auto exposure).
    exposure: np.ndarray | None = None
    #: (F,) float32 exposure times [s] (written to frames.csv) when the exposure varies.
    exposure_s: np.ndarray | None = None
    #: The scene's analytic primitives (dicts), camera frame, camera centre at the origin.
    primitives: list | None = None
    #: solargonio.camera.Camera of the frames (orthographic: 1 world unit per pixel).
    camera: object | None = None
    #: (F,3) isotropic sky irradiance on a horizontal surface [frame units].
    sky_irradiance: np.ndarray | None = None
    #: (F,3) global irradiance of the (horizontal) ground [frame units].
    ground_irradiance: np.ndarray | None = None
    #: Camera optical axis azimuth (clockwise from north) [deg].
    camera_azimuth_deg: float | None = None
    #: Camera optical axis elevation [deg].
    camera_elevation_deg: float | None = None
    #: Camera roll about the optical axis [deg].
    camera_roll_deg: float | None = None
    #: Horizontal field of view [deg]; None = orthographic.
    fov_deg: float | None = None
    #: Quantization bits of the frames.
    bit_depth: int = 12
    #: "linear" or "srgb": how the quantized codes relate to radiance.
    encoding: str = "linear"
    #: (radius R, distance H) of the EQ37 diffuser, indoor.
    diffuser: tuple[float, float] | None = None
    #: Seed of the scene's random generator.
    seed: int = 0
    #: Every rendering option (and the sun's azimuth/elevation outdoors), for reports.
    params: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def clean(self) -> np.ndarray:
        """(F,H,W,3) noiseless radiance before clipping, in frame units."""
        e = 1.0 if self.exposure is None else self.exposure[:, None, None, None]
        return ((self.diffuse + self.specular + self.ambient) * e).astype(np.float32)


def _render(
    prims,
    cam: _Camera,
    frames_light,
    *,
    up,
    rng,
    multicolor,
    texture,
    outdoor_light=None,
    cast_shadows=True,
    diffuser=None,
    reflectance="eq27",
    interreflection=False,
    sky_model="isotropic",
    coating=False,
    progress_desc="render",
):
    """Render geometry and per-frame direct (and sky) light. Returns dict of arrays.

    ``coating`` (outdoor): the objects' (not the surroundings') dielectrics carry a glossy
    coating: body light through `_coat_transmission` at incidence and at view, and the
    coating's image of the sky and ground blurred by its roughness (`_coat_environment`)
    and Fresnel-weighted at the mirror angle.
    """
    from solargonio.progress import progress

    h, w = cam.height, cam.width
    o, d = cam.rays()
    t, n, idx = _trace(prims, o, d)
    hit = idx >= 0
    pts = o + np.where(hit, t, 0)[:, None] * d
    v = -d
    scale = float(min(h, w))
    albedo = _AlbedoField(prims, rng, scale, multicolor, texture, pts[hit], idx[hit])
    kd, ks, sig, ksc, metal = albedo(pts[hit], idx[hit])
    hn, hp, hv = n[hit], pts[hit], v[hit]
    own = idx[hit]
    p_off = hp + hn * (10 * _EPS * scale)
    multi = cast_shadows and len(prims) > 1
    n_f = len(frames_light)
    diffuse = np.zeros((n_f, h * w, 3), np.float32)
    specular = np.zeros((n_f, h * w, 3), np.float32)
    ambient = np.zeros((n_f, h * w, 3), np.float32)
    # the ambient light's specular part (circumsolar highlight, the sky's and ground's
    # reflection), kept only for coated scenes: the coat's share of the frames
    ambient_specular = np.zeros((n_f, h * w, 3), np.float32) if coating else None
    shadow = np.zeros((n_f, h * w), bool)
    coat_body = None  # (N,) bool: pixels whose body light passes a coating (outdoor ``coating``)
    if outdoor_light is not None:
        env = _environment(
            prims if multi else [],
            albedo,
            hp,
            hn,
            up,
            own,
            interreflection=interreflection,
            sky_model=sky_model,
        )
        v_sky, v_rest = env.v_sky, env.v_rest
        # mirror direction for the sky's reflection in glossy surfaces
        refl = 2 * (hn * hv).sum(1, keepdims=True) * hn - hv
        above_weight = 0.5 * (1 + np.tanh((refl @ up) / 0.08))
        sky_weight = above_weight.copy()
        sky_weight = sky_weight * _sky_shape(refl @ up, sky_model)  # radiance in that direction
        # the sky's and ground's reflection in the specular lobe: a lobe of width sigma
        # integrates to 8 pi sigma^2 over source directions (small-sigma limit of EQ27)
        lobe_integral = np.minimum(8 * np.pi * sig**2, 2 * np.pi) * ks
        colour = ksc
        if reflectance == "torrance_sparrow":  # Fresnel at the mirror angle theta_d = theta_r
            c_r = np.clip((hn * hv).sum(1), 1e-6, 1)
            f_d = (_fresnel_dielectric(c_r) / _fresnel_dielectric(np.ones(1)))[:, None] * ksc
            f_m = ksc + ((1 - c_r) ** 5)[:, None] * (1 - ksc)
            colour = np.where(metal[:, None], f_m, f_d)
        env_gain = lobe_integral[:, None] * colour
        if coating:
            is_object = np.array([not getattr(p, "surround", False) for p in prims], bool)
            coated = is_object[own] & ~metal
            coat_body = coated
            # the coating's mirror image: blurred by the lobe, masked at grazing view,
            # Fresnel-weighted at the mirror angle (theta_d = theta_r) for dielectrics
            # (normal incidence = ks: the lobe's meaning kept), Schlick for metals
            coat_sky, coat_ground = _coat_environment(
                prims if multi else [], hp, hn, hv, sig, up, own, sky_model
            )
            c_r = np.clip((hn * hv).sum(1), 1e-6, 1)
            f_d = (_fresnel_dielectric(c_r) / _fresnel_dielectric(np.ones(1)))[:, None] * ksc
            f_m = ksc + ((1 - c_r) ** 5)[:, None] * (1 - ksc)
            coat_gain = lobe_integral[:, None] * np.where(metal[:, None], f_m, f_d)
            # the surroundings (ground, backdrop) keep their uncoated reflection
            env_gain = np.where(is_object[own][:, None], coat_gain, env_gain)
            sky_weight = np.where(is_object[own], coat_sky, sky_weight)
            above_weight = np.where(is_object[own], 1 - coat_ground, above_weight)
            # body: out through the coating toward the camera; in from the whole hemisphere
            # for the ambient light (the sun's incidence factor is `_shade`'s)
            body_view = np.where(coated, _coat_transmission(c_r), 1.0)[:, None]
            body_ambient = body_view * np.where(coated, _COAT_DIFFUSE_IN, 1.0)[:, None]
    if diffuser is not None:
        # ring spacing at most 2/3 of the narrowest lobe: ripples about 0.5 % of the peak
        eps = math.acos(diffuser[0] / (diffuser[0] + diffuser[1]))
        sig_min = float(np.nanmin(sig)) if sig.size else 0.3
        diffuser_rings = int(np.clip(math.ceil(1.5 * eps / max(sig_min, 1e-3)), 8, 24))
    for f in progress(range(n_f), desc=progress_desc, unit="frame"):
        s_world, band_irr = frames_light[f]
        if diffuser is not None:
            dirs, wts = _extended_source(s_world, *diffuser, n_rings=diffuser_rings)
        else:
            dirs, wts = s_world[None, :], np.ones(1)
        if multi:
            vis = np.ones((len(hn), len(dirs)), bool)
            # cast shadows from a subset of source directions (all of them for a point source)
            step = max(1, len(dirs) // 24)
            for k0 in range(0, len(dirs), step):
                front = (hn @ dirs[k0]) > 0
                occ = np.zeros(len(hn), bool)
                if front.any():
                    ii = np.flatnonzero(front)
                    occ[ii] = _occluded(prims, p_off[ii], dirs[k0], own[ii])
                vis[:, k0 : k0 + step] = ~occ[:, None]
            centre_occ = ~vis[:, 0] if diffuser is None else _occluded(prims, p_off, s_world, own)
        else:
            vis = np.ones((len(hn), len(dirs)), bool)
            centre_occ = np.zeros(len(hn), bool)
        dif, spe = _shade(
            hn, hv, dirs, wts, vis, kd, ks, sig, ksc, metal, band_irr, reflectance, coat_body
        )
        if coat_body is not None:
            dif = dif * body_view
        diffuse[f, hit] = dif
        specular[f, hit] = spe
        shadow[f, hit] = (hn @ s_world <= 0) | centre_occ
        shadow[f, ~hit] = False
        if outdoor_light is not None:
            sky = outdoor_light[f]
            l_sky = sky["sky_iso_h"] / np.pi  # isotropic sky radiance per band
            l_gnd = sky["ground_albedo"] * sky["global_h"] / np.pi
            irr_amb = v_sky[:, None] * l_sky + v_rest[:, None] * l_gnd
            if env.pair_pixel.size:
                # one bounce off other objects: their diffuse radiance from the direct sun
                # (with its attached shadow; their cast shadows ignored), sky and ground
                irr_amb += env.bounce_sky * sky["sky_iso_h"] + env.bounce_ground * (np.pi * l_gnd)
                sun_part = np.clip(env.pair_normal @ s_world, 0, None)
                for m in range(3):
                    irr_amb[:, m] += band_irr[m] * np.bincount(
                        env.pair_pixel, weights=sun_part * env.pair_kdw[:, m], minlength=len(hn)
                    )
            diff_amb = kd * ~metal[:, None] * irr_amb
            cs_dif, cs_spe = _shade(
                hn,
                hv,
                dirs[:1],
                np.ones(1),
                vis[:, :1],
                kd,
                ks,
                sig,
                ksc,
                metal,
                sky["circumsolar_n"],
                reflectance,
                coat_body,
            )
            if coat_body is not None:
                diff_amb = diff_amb * body_ambient
                cs_dif = cs_dif * body_view
            l_env = sky_weight[:, None] * l_sky + (1 - above_weight[:, None]) * l_gnd
            env_spec = env_gain * l_env
            ambient[f, hit] = diff_amb + cs_dif + cs_spe + env_spec
            if ambient_specular is not None:
                ambient_specular[f, hit] = cs_spe + env_spec
            # background: the sky seen directly, brighter toward the sun; ground below the horizon
            bd = d[~hit]
            cos_sun = np.clip(bd @ s_world, -1, 1)
            glow = 1 + 4 * np.exp(-(np.arccos(cos_sun) ** 2) / (2 * 0.25**2))
            above = (bd @ up > 0)[:, None]
            # frame units are pi x radiance (a white Lambertian surface under E shows E)
            ambient[f, ~hit] = np.pi * np.where(
                above, l_sky * _sky_shape(bd @ up, sky_model)[:, None] * glow[:, None], l_gnd
            )
    out = {
        "hit": hit.reshape(h, w),
        "normals_world": np.where(hit[:, None], n, np.nan).reshape(h, w, 3),
        "points_world": np.where(hit[:, None], pts, np.nan).reshape(h, w, 3),
        "view_world": np.where(hit[:, None], v, np.nan).reshape(h, w, 3),
        "object_id": idx.reshape(h, w).astype(np.int16),
        "diffuse": diffuse.reshape(n_f, h, w, 3),
        "specular": specular.reshape(n_f, h, w, 3),
        "ambient": ambient.reshape(n_f, h, w, 3),
        "ambient_specular": None
        if ambient_specular is None
        else ambient_specular.reshape(n_f, h, w, 3),
        "shadow": shadow.reshape(n_f, h, w),
    }
    for name, arr, fill in (
        ("kd", kd, 0.0),
        ("ks", ks, 0.0),
        ("sigma_alpha", sig, np.nan),
        ("ks_color", ksc, 0.0),
        ("metal", metal, False),
    ):
        full = np.full((h * w,) + arr.shape[1:], fill, dtype=arr.dtype)
        full[hit] = arr
        out[name] = full.reshape((h, w) + arr.shape[1:])
    return out


def _finish(
    geo,
    cam: _Camera,
    prims,
    *,
    ref_point,
    rng,
    noise,
    shot_fraction,
    saturation,
    bit_depth,
    encoding,
    exposure,
):
    """Camera-frame ground truth and the sensor; returns a dict of SyntheticScene fields."""
    r = cam.cam_from_world
    centre = cam.target - cam.distance * r[2]
    hit = geo["hit"]
    normals = (geo["normals_world"] @ r.T).astype(np.float32)
    points = ((geo["points_world"] - centre) @ r.T).astype(np.float32)
    view = (geo["view_world"] @ r.T).astype(np.float32)
    depth = points[..., 2]
    ref_depth = float((ref_point - centre) @ r[2])
    height = np.where(hit, ref_depth - depth, np.nan).astype(np.float32)
    n_f = geo["diffuse"].shape[0]
    expo = np.ones(n_f) if exposure is None else np.asarray(exposure, float)
    # frame by frame: same random stream as one (F,H,W,3) draw, a fraction of the memory
    frames = np.empty(geo["diffuse"].shape, np.float32)
    saturated = np.empty(geo["diffuse"].shape[:3], bool)
    for f in range(n_f):
        clean = (
            geo["diffuse"][f].astype(np.float64) + geo["specular"][f] + geo["ambient"][f]
        ) * expo[f]
        frames[f], saturated[f] = _sensor(
            clean,
            rng,
            noise=noise,
            shot_fraction=shot_fraction,
            saturation=saturation,
            bit_depth=bit_depth,
            encoding=encoding,
        )
    return dict(
        frames=np.ascontiguousarray(frames),
        saturated=saturated,
        saturation=float(saturation),
        mask=hit,
        normals=normals,
        height=height,
        kd=geo["kd"].astype(np.float32),
        ks=geo["ks"].astype(np.float32),
        sigma_alpha=geo["sigma_alpha"].astype(np.float32),
        diffuse=geo["diffuse"],
        specular=geo["specular"],
        ambient=geo["ambient"],
        ambient_specular=geo.get("ambient_specular"),
        shadow=geo["shadow"],
        ks_color=geo["ks_color"].astype(np.float32),
        metal=geo["metal"],
        object_id=geo["object_id"],
        depth=np.where(hit, depth, np.nan).astype(np.float32),
        points=points,
        view=view,
        exposure=expo.astype(np.float32),
        camera=_public_camera(cam),
        primitives=[dict(p.describe(r, centre), material=p.material) for p in prims],
    )


def _public_camera(cam: _Camera):
    from solargonio.camera import Camera

    if cam.fov_deg is None:
        return Camera.orthographic(cam.width, cam.height, camera_from_enu=cam.cam_from_world)
    return Camera.pinhole(
        cam.width, cam.height, fov_deg=cam.fov_deg, camera_from_enu=cam.cam_from_world
    )


def _check_size(size):
    try:
        h, w = (int(x) for x in size)
    except (TypeError, ValueError):
        raise InputError(f"size={size!r}: give (height, width) in pixels") from None
    if h < 4 or w < 4:
        raise InputError(f"size={size!r}: height and width must be >= 4 pixels")
    return h, w


def _colour(c, name):
    c = np.asarray(c, float).reshape(-1)
    if c.shape != (3,) or not np.all(np.isfinite(c)) or np.any(c <= 0):
        raise InputError(f"{name}={c.tolist()}: give three positive numbers R,G,B")
    return c / c.sum()


def moving_light_scene(
    shape: str = "sphere",
    size: tuple[int, int] = (64, 64),
    angles_deg: Sequence[float] | np.ndarray | None = None,
    *,
    light_plane: str = "xz",
    material: str | Material | dict = "shiny",
    multicolor: bool = False,
    texture: bool = False,
    illuminant: Sequence[float] = (1.0, 1.0, 1.0),
    irradiance: float = 0.8,
    diffuser: tuple[float, float] | None = None,
    fov_deg: float | None = None,
    ground: bool | None = None,
    cast_shadows: bool = True,
    reflectance: str = "eq27",
    prism_facets_deg: Sequence[float] = (-35.0, 0.0, 30.0),
    plane_tilt_deg: tuple[float, float] = (20.0, -10.0),
    noise: float = 0.005,
    shot_fraction: float = 0.8,
    saturation: float = 1.0,
    bit_depth: int = 12,
    encoding: str = "linear",
    seed: int = 0,
) -> SyntheticScene:
    """Render the thesis's indoor rig: a light moving in the camera's x–z plane (Sec 3.5).

    Parameters
    ----------
    shape : {"sphere", "cylinder", "plane", "prism", "composite"}
        "cylinder" and "prism" have their axis along the image's vertical (camera
        y) and fill the image's height, as the thesis's objects; "plane" is a
        tilted rectangle; "composite" is two spheres and a cylinder resting on a
        backdrop that receives their cast shadows.
    size : (H, W)
        Image size [pixels].
    angles_deg : sequence of float, optional
        Light angle a per frame [degrees]; the light direction is
        (sin a, 0, -cos a) in the camera frame (a = 0: light at the camera).
        Default -70..70 in 5 degree steps (29 frames).
    light_plane : {"xz", "yz"}
        Camera plane the light moves in; "yz" gives (0, sin a, -cos a).
    material : str or Material
        A key of `MATERIALS` ("shiny", "matte", "metal", ...) or a Material.
    multicolor : bool
        Patches of several body colours (3D Voronoi cells on the surface).
    texture : bool
        Albedo texture fixed to the surface: smooth noise and soft stripes.
    illuminant : (3,) float
        Light colour (normalised to unit sum).
    irradiance : float or (F,) sequence
        Band-mean irradiance of the light [frame units], or one per frame (a lamp
        whose output or distance changes).
    diffuser : (R, H), optional
        Spherical diffuser radius R and light-to-diffuser distance H (EQ37): the
        light becomes an extended source integrated numerically over its profile.
    fov_deg : float, optional
        Horizontal field of view of a pinhole camera [degrees]; default orthographic.
    ground : bool, optional
        Add a backdrop behind the object (default: only for "composite").
    cast_shadows : bool
        Ray-cast shadows between primitives (scenes of one convex object have none).
    reflectance : {"eq27", "torrance_sparrow"}
        "eq27": the thesis's simplified model. "torrance_sparrow": the same lobe
        with Fresnel reflectance and V-groove masking (stronger highlights at
        grazing angles, metals whitening toward grazing), ``ks`` and ``ks_color``
        keeping their normal-incidence meaning.
    prism_facets_deg : sequence of float
        Prism facet normal angles in the x–z plane [degrees], same convention as
        the light angles.
    plane_tilt_deg : (tx, ty)
        Tilt of the plane's normal toward +x and -y [degrees].
    noise : float
        Noise std at half the saturation level, as a fraction of ``saturation``;
        ``shot_fraction`` of that variance is shot noise (proportional to the
        signal), the rest read noise.
    saturation : float
        Sensor saturation level [frame units].
    bit_depth : int
        Quantization levels 2**bit_depth - 1 (12 linear, or 8 with "srgb").
    encoding : {"linear", "srgb"}
        Code values linear in radiance or sRGB-encoded (PNG/JPEG-like).
    seed : int
        Seed of numpy.random.default_rng: same seed, same bytes.

    Returns
    -------
    SyntheticScene
        ``ambient`` is zero; height is measured toward the camera from the plane
        through the object's centre (from the backdrop for "composite").
    """
    h, w = _check_size(size)
    if angles_deg is None:
        angles_deg = np.arange(-70.0, 70.1, 5.0)
    angles = np.asarray(angles_deg, float).reshape(-1)
    if angles.size == 0 or not np.all(np.isfinite(angles)):
        raise InputError("angles_deg: give at least one finite light angle in degrees")
    irr = np.broadcast_to(np.asarray(irradiance, float).reshape(-1), angles.shape)
    if irr.shape != angles.shape or not np.all(irr > 0):
        raise InputError(
            f"irradiance={irradiance!r}: give one positive value or one per frame ({angles.size})"
        )
    illum = _colour(illuminant, "illuminant")
    mat = _material(material)
    rng = np.random.default_rng(seed)
    if ground is None:
        ground = shape == "composite"
    # indoor world frame = camera frame; the supporting surface faces the camera
    up = np.array([0.0, 0.0, -1.0])
    prims, target = _layout(
        shape,
        (h, w),
        outdoor=False,
        up=up,
        toward=up,
        lateral=np.array([1.0, 0.0, 0.0]),
        mat=mat,
        ground=ground,
        prism_facets_deg=prism_facets_deg,
        plane_tilt_deg=plane_tilt_deg,
    )
    focal_dist = (w / 2) / math.tan(math.radians(fov_deg) / 2) if fov_deg else 4.0 * max(h, w)
    cam = _Camera(h, w, np.eye(3), np.zeros(3), fov_deg, focal_dist)
    a = np.radians(angles)
    if light_plane == "xz":
        light_dirs = np.stack([np.sin(a), np.zeros_like(a), -np.cos(a)], -1)
    elif light_plane == "yz":
        light_dirs = np.stack([np.zeros_like(a), np.sin(a), -np.cos(a)], -1)
    else:
        raise InputError(f"light_plane={light_plane!r}: use 'xz' or 'yz'")
    band_irr = 3 * irr[:, None] * illum
    geo = _render(
        prims,
        cam,
        [(light_dirs[f], band_irr[f]) for f in range(len(angles))],
        up=up,
        rng=rng,
        multicolor=multicolor,
        texture=texture,
        cast_shadows=cast_shadows,
        diffuser=diffuser,
        reflectance=reflectance,
        progress_desc="synth indoor",
    )
    ref = np.zeros(3)
    fields = _finish(
        geo,
        cam,
        prims,
        ref_point=ref,
        rng=rng,
        noise=noise,
        shot_fraction=shot_fraction,
        saturation=saturation,
        bit_depth=bit_depth,
        encoding=encoding,
        exposure=None,
    )
    n_f = len(angles)
    return SyntheticScene(
        **fields,
        illuminant=np.tile(illum, (n_f, 1)).astype(np.float32),
        irradiance=irr.astype(np.float32),
        light_dirs=light_dirs.astype(np.float32),
        light_angles_deg=angles.astype(np.float32),
        fov_deg=fov_deg,
        bit_depth=bit_depth,
        encoding=encoding,
        diffuser=None if diffuser is None else (float(diffuser[0]), float(diffuser[1])),
        seed=seed,
        params=dict(
            shape=shape,
            material=mat,
            multicolor=multicolor,
            texture=texture,
            noise=noise,
            reflectance=reflectance,
            light_plane=light_plane,
        ),
    )


def _parse_dates(date):
    if isinstance(date, (str, _dt.date)):
        date = [date]
    out = []
    for d in date:
        if isinstance(d, _dt.datetime):
            out.append(d.date())
        elif isinstance(d, _dt.date):
            out.append(d)
        else:
            try:
                out.append(_dt.date.fromisoformat(str(d)))
            except ValueError:
                raise InputError(f"date={d!r}: give an ISO date like 2026-06-21") from None
    return out


def _tzinfo(tz, longitude_deg):
    if tz is None:
        # standard time of the site's nominal zone (whole hours from the longitude)
        return _dt.timezone(_dt.timedelta(hours=round(longitude_deg / 15.0)))
    if isinstance(tz, _dt.tzinfo):
        return tz
    from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

    try:
        return ZoneInfo(str(tz))
    except (ZoneInfoNotFoundError, ValueError):
        raise InputError(
            f"tz={tz!r}: unknown time zone; use an IANA name like 'Europe/Berlin'"
        ) from None


def _solar_position(times, lat, lon, alt):
    import pandas as pd
    import pvlib

    idx = pd.DatetimeIndex(times)
    # refraction for the standard atmosphere at the site (as solargonio.sun does)
    pressure = pvlib.atmosphere.alt2pres(alt)
    sp = pvlib.solarposition.spa_python(
        idx, lat, lon, altitude=alt, pressure=pressure, temperature=12.0
    )
    return sp["azimuth"].to_numpy(float), sp["apparent_elevation"].to_numpy(float)


def _day_times(day, tz, lat, lon, alt, n_frames, every, min_el):
    """Frame times of one day with the sun above ``min_el`` [degrees]."""
    start = _dt.datetime.combine(day, _dt.time(0, 0), tzinfo=tz)
    grid = [start + _dt.timedelta(minutes=m) for m in range(0, 24 * 60 + 1, 2)]
    _, el = _solar_position(grid, lat, lon, alt)
    above = np.flatnonzero(el >= min_el)
    if above.size == 0:
        raise InputError(
            f"date={day.isoformat()}: the sun never rises {min_el} degrees above the horizon at "
            f"latitude {lat}, longitude {lon}; choose another date or lower min_elevation_deg"
        )

    # refine the crossing times to the second by interpolation on the 2-minute grid
    def crossing(i_in, i_out):
        if i_out < 0 or i_out >= len(grid):
            return grid[i_in]
        frac = (min_el - el[i_out]) / (el[i_in] - el[i_out])
        return grid[i_out] + (grid[i_in] - grid[i_out]) * frac

    t0 = crossing(above[0], above[0] - 1)
    t1 = crossing(above[-1], above[-1] + 1)
    t0 = t0 + _dt.timedelta(seconds=30)
    t1 = t1 - _dt.timedelta(seconds=30)
    if every is not None:
        step = every if isinstance(every, _dt.timedelta) else _dt.timedelta(minutes=float(every))
        if step.total_seconds() <= 0:
            raise InputError(f"every={every!r}: must be a positive interval")
        times, t = [], t0
        while t <= t1:
            times.append(t)
            t += step
    else:
        span = (t1 - t0).total_seconds()
        times = [
            t0 + _dt.timedelta(seconds=span * k / max(n_frames - 1, 1)) for k in range(n_frames)
        ]
    return [t.replace(microsecond=0) for t in times]


def sun_path_scene(
    latitude_deg: float = 40.4406,
    longitude_deg: float = -79.9959,
    altitude_m: float = 250.0,
    date: str | _dt.date | Sequence = "2026-06-21",
    n_frames: int = 24,
    *,
    times: Sequence[_dt.datetime] | None = None,
    every: _dt.timedelta | float | None = None,
    tz: str | _dt.tzinfo | None = None,
    min_elevation_deg: float = 10.0,
    shape: str = "composite",
    size: tuple[int, int] = (64, 64),
    camera_azimuth_deg: float | None = None,
    camera_elevation_deg: float = -20.0,
    camera_roll_deg: float = 0.0,
    fov_deg: float | None = None,
    material: str | Material | dict = "shiny",
    multicolor: bool = False,
    texture: bool = False,
    ground: bool | None = None,
    airmass: bool = True,
    sky: bool = True,
    ground_bounce: bool = True,
    cast_shadows: bool = True,
    ground_albedo: Sequence[float] | float = (0.22, 0.20, 0.17),
    aerosol_depth: float = 0.10,
    cloudiness: float = 0.0,
    interreflection: bool = True,
    sky_model: str = "isotropic",
    reflectance: str = "eq27",
    coating: bool = False,
    sun_scale: float = 0.65,
    auto_exposure: bool = False,
    base_exposure_s: float = 1 / 500,
    prism_facets_deg: Sequence[float] = (-50.0, -10.0, 30.0, 70.0),
    plane_tilt_deg: tuple[float, float] = (20.0, -10.0),
    noise: float = 0.005,
    shot_fraction: float = 0.8,
    saturation: float = 1.0,
    bit_depth: int = 12,
    encoding: str = "linear",
    seed: int = 0,
) -> SyntheticScene:
    """Render a timelapse of objects under the moving sun (thesis Chapter 6, and beyond).

    Parameters
    ----------
    latitude_deg, longitude_deg : float
        Site [degrees north, degrees east].
    altitude_m : float
        Site altitude [m] (air pressure for refraction and air mass).
    date : str, date or sequence of them
        Day(s) of the timelapse; ``n_frames`` frames per day.
    n_frames : int
        Frames per day, evenly spaced from when the sun rises above
        ``min_elevation_deg`` to when it sinks below it (ignored with ``every``).
    times : sequence of datetime, optional
        Explicit timezone-aware frame instants instead of ``date``/``n_frames``/``every``
        (the sun may be at any elevation; below the horizon only sky and bounce remain).
    every : timedelta or float, optional
        Frame interval instead (a float is minutes).
    tz : str or tzinfo, optional
        Time zone of the frame times (default: the longitude's whole-hour offset).
    min_elevation_deg : float
        Lowest apparent sun elevation of a frame [degrees].
    shape : str
        "composite" (default: sphere, small sphere and cylinder on a ground plane,
        with cast shadows), or "sphere", "cylinder", "prism", "plane" (standing on
        the ground when ``ground``).
    size : (H, W)
        Image size [pixels].
    camera_azimuth_deg : float, optional
        Optical axis azimuth, clockwise from north [degrees]. Default: looking away
        from the noon sun, so the visible faces are sunlit around noon.
    camera_elevation_deg, camera_roll_deg : float
        Optical axis above the horizon, rotation about it [degrees].
    fov_deg : float, optional
        Pinhole horizontal field of view [degrees]; default orthographic.
    airmass : bool
        Sun irradiance and colour from air mass (`atmosphere`); else constant white.
    sky : bool
        Isotropic + circumsolar sky light, per pixel by its (occluded) view of the sky.
    ground_bounce : bool
        Light reflected by the ground (albedo ``ground_albedo``) from below the horizon.
    cast_shadows : bool
        Ray-cast shadows between primitives.
    aerosol_depth : float
        Aerosol optical depth at 550 nm (haze).
    sky_model : {"isotropic", "horizon"}
        Angular distribution of the sky's diffuse radiance (besides the circumsolar
        part): uniform, so a surface gets E_sky (1 + n.up) / 2; or brightening
        toward the horizon (2.5x at the horizon), which lights vertical faces more.
        Both give the same horizontal irradiance.
    interreflection : bool
        One diffuse bounce between objects (composite scenes): light reflected by
        the other objects replaces the ground's in the directions they fill.
    cloudiness : float
        Probability [0..1] that a frame's sun is behind a passing cloud (beam
        transmittance 5-60 %, part of the lost light added to the diffuse sky).
        Default 0: a clear day.
    reflectance : {"eq27", "torrance_sparrow"}
        Specular model, as in `moving_light_scene`.
    coating : bool
        The objects' dielectrics as a glossy coating over a diffuse body (paint,
        plastic, what Mitsuba's ``roughplastic`` renders), with its two effects beyond
        EQ27: the coating's image of the sky and ground, blurred by the lobe's
        roughness (width 2 sigma_alpha around the mirror direction, other objects
        blocking the sky) and Fresnel-weighted at the mirror angle (4x at 70 degrees
        of view, 14x at 84), so grazing and upward views mirror much more sky; and the
        body's grazing darkening, ``sqrt((1 - F(theta)) / (1 - F(0)))`` at incidence
        and at view (IOR 1.5; ``_coat_transmission``). Off (default): EQ27's body
        (Lambertian) and the sky reflected unblurred at constant strength. The
        ambient's specular part is returned in ``ambient_specular``.
    sun_scale : float
        Frame units of a unit (zenith-sun) beam: sets the exposure.
    auto_exposure : bool
        Vary the exposure per frame like a camera in auto mode (steps of 1/3 stop);
        recorded in ``exposure`` and ``exposure_s``.
    noise, shot_fraction, saturation, bit_depth, encoding, seed
        Sensor, as in `moving_light_scene`.

    Returns
    -------
    SyntheticScene
        With ``times``, ``site``, ``sun_enu``, ``camera_from_enu``,
        ``sky_irradiance`` and ``ground_irradiance``. Height is measured toward
        the camera from the plane through the scene centre perpendicular to the
        optical axis.

    Notes
    -----
    The sun is treated as a point source (its 0.53 degree disc is far below the
    specular lobes' widths). Interreflection between objects is approximated:
    sky directions blocked by another object see ground-like radiance.
    """
    h, w = _check_size(size)
    if not -90 <= latitude_deg <= 90 or not -180 <= longitude_deg <= 180:
        raise InputError(
            f"site ({latitude_deg}, {longitude_deg}): latitude in [-90, 90], longitude in [-180, 180]"
        )
    if every is None and (int(n_frames) < 1):
        raise InputError(f"n_frames={n_frames}: must be >= 1")
    if sky_model not in SKY_MODELS:
        raise InputError(f"sky_model={sky_model!r}: use one of {list(SKY_MODELS)}")
    mat = _material(material)
    rng = np.random.default_rng(seed)
    tzinfo = _tzinfo(tz, longitude_deg)
    explicit_times = times is not None
    if explicit_times:
        # explicit instants (the simulated capture camera renders one at a time)
        times = list(times)
        if not times or any(t.tzinfo is None for t in times):
            raise InputError("times: give a non-empty list of timezone-aware datetimes")
    else:
        times = []
    for day in [] if times else _parse_dates(date):
        times += _day_times(
            day,
            tzinfo,
            latitude_deg,
            longitude_deg,
            altitude_m,
            int(n_frames),
            every,
            min_elevation_deg,
        )
    az, el = _solar_position(times, latitude_deg, longitude_deg, altitude_m)
    keep = el >= min_elevation_deg - 1e-6  # a daylight window wrapping around local midnight
    if not explicit_times and not keep.all():
        times = [t for t, k in zip(times, keep, strict=True) if k]
        az, el = az[keep], el[keep]
    azr, elr = np.radians(az), np.radians(el)
    sun_enu = np.stack([np.sin(azr) * np.cos(elr), np.cos(azr) * np.cos(elr), np.sin(elr)], -1)
    if camera_azimuth_deg is None:
        noon = int(np.argmax(el))
        camera_azimuth_deg = float((az[noon] + 180.0) % 360.0)
    r_ce = camera_from_enu(camera_azimuth_deg, camera_elevation_deg, camera_roll_deg)
    up = np.array([0.0, 0.0, 1.0])
    fwd = r_ce[2]
    toward = -(fwd - (fwd @ up) * up)
    toward /= np.linalg.norm(toward)
    lateral = r_ce[0]
    if ground is None:
        ground = shape == "composite"
    albedo_g = np.broadcast_to(np.asarray(ground_albedo, float), (3,))
    if albedo_g.min() < 0 or albedo_g.max() > 1:
        raise InputError(f"ground_albedo={ground_albedo!r}: give values within [0, 1]")
    ground_mat = Material(kd=tuple(albedo_g), ks=0.02, sigma_alpha=0.45)  # bounce = visible ground
    prims, target = _layout(
        shape,
        (h, w),
        ground_mat=ground_mat,
        outdoor=True,
        up=up,
        toward=toward,
        lateral=lateral,
        mat=mat,
        ground=ground,
        prism_facets_deg=prism_facets_deg,
        plane_tilt_deg=plane_tilt_deg,
    )
    focal_dist = (w / 2) / math.tan(math.radians(fov_deg) / 2) if fov_deg else 6.0 * max(h, w)
    cam = _Camera(h, w, r_ce, target, fov_deg, focal_dist)

    atm = atmosphere(el, altitude_m, aerosol_depth)
    if not airmass:
        atm["beam"] = np.ones_like(atm["beam"])
    beam = atm["beam"] * sun_scale
    sky_h = atm["sky_iso_h"] * sun_scale * sky
    circ_h = atm["circumsolar_h"] * sun_scale * sky
    sin_el = np.clip(np.sin(elr), 1e-3, None)[:, None]
    if not 0 <= cloudiness <= 1:
        raise InputError(f"cloudiness={cloudiness}: give a probability within [0, 1]")
    cloud = np.ones(len(times))
    if cloudiness > 0:
        # passing clouds: with probability `cloudiness` a frame's sun is behind a cloud
        # of transmittance 5-60 %; about 40 % of the light it removes reaches the ground
        # as (white) diffuse light; a separate stream keeps the rest of the scene unchanged
        crng = np.random.default_rng([seed, 7])
        covered = crng.random(len(times)) < cloudiness
        cloud = np.where(covered, crng.uniform(0.05, 0.6, len(times)), 1.0)
        sky_h = sky_h + (0.4 * (1 - cloud))[:, None] * beam * sin_el * sky
        beam = beam * cloud[:, None]
    global_h = beam * sin_el + sky_h + circ_h
    outdoor = []
    for f in range(len(times)):
        outdoor.append(
            dict(
                sky_iso_h=sky_h[f],
                circumsolar_n=circ_h[f] / sin_el[f],
                global_h=global_h[f],
                ground_albedo=albedo_g * ground_bounce,
            )
        )
    lights = [(sun_enu[f], beam[f]) for f in range(len(times))]
    geo = _render(
        prims,
        cam,
        lights,
        up=up,
        rng=rng,
        multicolor=multicolor,
        texture=texture,
        outdoor_light=outdoor,
        cast_shadows=cast_shadows,
        reflectance=reflectance,
        interreflection=interreflection,
        sky_model=sky_model,
        coating=coating,
        progress_desc="synth sun path",
    )
    exposure = None
    exposure_s = None
    if auto_exposure:
        # meter on the mean global irradiance, in 1/3-stop steps, like a camera's auto mode
        meter = global_h.mean(axis=1)
        stops = np.round(3 * np.log2(meter.max() / meter)) / 3
        exposure = 2.0**stops
        exposure_s = base_exposure_s * exposure
    fields = _finish(
        geo,
        cam,
        prims,
        ref_point=target,
        rng=rng,
        noise=noise,
        shot_fraction=shot_fraction,
        saturation=saturation,
        bit_depth=bit_depth,
        encoding=encoding,
        exposure=exposure,
    )
    irr = beam.mean(axis=1)
    # colour of the direct sun; for a sun below the horizon (no beam) that of the
    # sun just above it, so that K_S stays defined
    low = atmosphere(np.full(len(times), 0.5), altitude_m, aerosol_depth)["beam"]
    colour = np.where(beam.sum(axis=1, keepdims=True) > 0, beam, low if airmass else 1.0)
    illum = colour / colour.sum(axis=1, keepdims=True)
    return SyntheticScene(
        **fields,
        illuminant=illum.astype(np.float32),
        irradiance=irr.astype(np.float32),
        light_dirs=(sun_enu @ r_ce.T).astype(np.float32),
        times=times,
        site=(float(latitude_deg), float(longitude_deg), float(altitude_m)),
        sun_enu=sun_enu.astype(np.float32),
        camera_from_enu=r_ce.astype(np.float32),
        exposure_s=None if exposure_s is None else exposure_s.astype(np.float32),
        sky_irradiance=sky_h.astype(np.float32),
        ground_irradiance=global_h.astype(np.float32),
        camera_azimuth_deg=float(camera_azimuth_deg),
        camera_elevation_deg=float(camera_elevation_deg),
        camera_roll_deg=float(camera_roll_deg),
        fov_deg=fov_deg,
        bit_depth=bit_depth,
        encoding=encoding,
        seed=seed,
        params=dict(
            shape=shape,
            material=mat,
            multicolor=multicolor,
            texture=texture,
            noise=noise,
            airmass=airmass,
            cloudiness=cloudiness,
            cloud_transmittance=cloud,
            interreflection=interreflection,
            sky_model=sky_model,
            reflectance=reflectance,
            coating=coating,
            sky=sky,
            ground_bounce=ground_bounce,
            aerosol_depth=aerosol_depth,
            sun_azimuth_deg=az,
            sun_elevation_deg=el,
        ),
    )


# --------------------------------------------------------------------------- folder writers
# EXR through solargonio.io.write_exr; PNG pixels through imagecodecs (Pillow cannot write
# 16-bit RGB PNG) with a gAMA or sRGB chunk so that readers know the encoding; TIFF through
# tifffile; JPEG through Pillow.


def _codes(scene: SyntheticScene, frame: np.ndarray, fmt: str):
    """Integer code values of a frame and their bit depth.

    JPEG, and PNG/TIFF of an "srgb" scene: 8-bit sRGB codes (the scene's own
    quantization when it is 8-bit sRGB). Otherwise 16-bit codes linear in
    radiance, 0..65535 spanning 0..saturation.
    """
    x = np.clip(frame / scene.saturation, 0, 1)
    if fmt == "jpg" or scene.encoding == "srgb":
        return np.round(_srgb_encode(x) * 255).astype(np.uint8), 8
    return np.round(x * 65535).astype(np.uint16), 16


def _png_with_chunk(png: bytes, tag: bytes, payload: bytes) -> bytes:
    """Insert one ancillary chunk right after IHDR (8-byte signature + 25-byte IHDR)."""
    import struct
    import zlib

    crc = struct.pack(">I", zlib.crc32(tag + payload) & 0xFFFFFFFF)
    chunk = struct.pack(">I", len(payload)) + tag + payload + crc
    return png[:33] + chunk + png[33:]


def _exr_attributes(scene: SyntheticScene, f: int) -> dict:
    """OpenEXR standard attributes of frame f (capDate, utcOffset, site, expTime)."""
    attrs: dict = {"saturationLevel": float(scene.saturation)}
    if scene.times is not None:
        t = scene.times[f]
        attrs["capDate"] = t.strftime("%Y:%m:%d %H:%M:%S")
        # OpenEXR convention: UTC = local time + utcOffset [s]
        attrs["utcOffset"] = float(-t.utcoffset().total_seconds())
    if scene.site is not None:
        attrs["latitude"], attrs["longitude"], attrs["altitude"] = (float(v) for v in scene.site)
    if scene.exposure_s is not None:
        attrs["expTime"] = float(scene.exposure_s[f])
    return attrs


def _write_frame(path: Path, scene: SyntheticScene, f: int, fmt: str):
    frame = scene.frames[f]
    if fmt == "exr":
        from solargonio.io import write_exr

        write_exr(path, np.ascontiguousarray(frame, np.float32), header=_exr_attributes(scene, f))
        return
    code, bits = _codes(scene, frame, fmt)
    with atomic_write(path) as tmp:
        if fmt == "tiff":
            import tifffile

            tifffile.imwrite(tmp, code, photometric="rgb")
        elif fmt == "png":
            import imagecodecs

            png = bytes(imagecodecs.png_encode(code, level=6))
            if bits == 16:  # linear codes: gAMA 1.0 (stored as 100000)
                png = _png_with_chunk(png, b"gAMA", (100000).to_bytes(4, "big"))
            else:  # sRGB codes: sRGB chunk, perceptual intent
                png = _png_with_chunk(png, b"sRGB", b"\x00")
            Path(tmp).write_bytes(png)
        elif fmt == "jpg":
            from PIL import Image

            Image.fromarray(code, "RGB").save(tmp, format="JPEG", quality=95, subsampling=0)
        else:
            raise InputError(f"fmt={fmt!r}: use 'exr', 'png', 'tiff' or 'jpg'")


def _frame_color(scene: SyntheticScene, fmt: str) -> str:
    if fmt == "exr":
        return "linear"
    if fmt == "jpg" or scene.encoding == "srgb":
        return "srgb"
    return "linear"


def _check_fmt(fmt):
    fmt = fmt.lower().lstrip(".")
    fmt = {"tif": "tiff", "jpeg": "jpg"}.get(fmt, fmt)
    if fmt not in ("exr", "png", "tiff", "jpg"):
        raise InputError(f"fmt={fmt!r}: use 'exr', 'png', 'tiff' or 'jpg'")
    return fmt


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, (float, np.floating)) else str(int(v))


def _toml(sections: dict) -> str:
    lines = []
    for name, table in sections.items():
        lines.append(f"[{name}]")
        for k, v in table.items():
            lines.append(f"{k} = {_toml_value(v)}")
        lines.append("")
    return "\n".join(lines)


def _write_frames(staging: Path, scene: SyntheticScene, fmt: str):
    from solargonio.progress import progress

    ext = {"exr": "exr", "png": "png", "tiff": "tif", "jpg": "jpg"}[fmt]
    names = []
    for f in progress(range(scene.n_frames), desc="write frames", unit="frame"):
        name = f"frames/{f:04d}.{ext}"
        _write_frame(staging / name, scene, f, fmt)
        names.append(name)
    return names


def write_timelapse_folder(scene: SyntheticScene, folder, fmt: str = "exr") -> Path:
    """Write an outdoor scene as a timelapse folder (issue 3 contract), atomically.

    Layout: ``frames/NNNN.ext``; ``frames.csv`` with ``file,time[,exposure_s]``
    (ISO 8601 times with offset); ``scene.toml`` with [site], [camera]
    (``fov_deg`` or ``orthographic = true``, ``azimuth_deg``, ``elevation_deg``,
    ``roll_deg``) and [input] ``color``.

    Parameters
    ----------
    scene : SyntheticScene
        From `sun_path_scene` (needs ``times``, ``site`` and the camera angles).
    folder : path
        Output folder (created; replaced files only when everything is written).
    fmt : {"exr", "png", "tiff", "jpg"}
        EXR float32 linear (frame units); PNG/TIFF 16-bit linear (or 8-bit sRGB
        PNG for an "srgb" scene); JPEG 8-bit sRGB, quality 95.

    Returns
    -------
    Path
        The folder.
    """
    fmt = _check_fmt(fmt)
    if scene.times is None or scene.site is None or scene.camera_azimuth_deg is None:
        raise InputError("scene: write_timelapse_folder needs an outdoor scene from sun_path_scene")
    folder = Path(folder)
    with OutputDir(folder) as staging:
        names = _write_frames(staging, scene, fmt)
        buf = _io.StringIO()
        wr = csv.writer(buf, lineterminator="\n")
        has_exp = scene.exposure_s is not None
        wr.writerow(["file", "time"] + (["exposure_s"] if has_exp else []))
        for f, name in enumerate(names):
            row = [name, scene.times[f].isoformat()]
            if has_exp:
                row.append(f"{float(scene.exposure_s[f]):.9g}")
            wr.writerow(row)
        (staging / "frames.csv").write_text(buf.getvalue())
        cam = {}
        if scene.fov_deg is None:
            cam["orthographic"] = True
        else:
            cam["fov_deg"] = float(scene.fov_deg)
        cam.update(
            azimuth_deg=float(scene.camera_azimuth_deg),
            elevation_deg=float(scene.camera_elevation_deg),
            roll_deg=float(scene.camera_roll_deg or 0.0),
        )
        lat, lon, alt = scene.site
        text = f"# written by solargonio.synth (synthetic scene, seed {scene.seed})\n"
        text += _toml(
            {
                "site": {"latitude": lat, "longitude": lon, "altitude": alt},
                "camera": cam,
                "input": {"color": _frame_color(scene, fmt)},
            }
        )
        (staging / "scene.toml").write_text(text)
    return folder


def write_rig_folder(scene: SyntheticScene, folder, fmt: str = "exr") -> Path:
    """Write an indoor scene as a rig folder (issue 6 contract), atomically.

    Layout: ``frames/NNNN.ext`` and ``rig.toml`` with [light] ``angles_deg`` and
    ``illuminant``, [camera] ``orthographic`` (or ``fov_deg``), [input] ``color``
    and, when the scene has one, [diffuser] ``radius`` and ``distance``.

    Parameters
    ----------
    scene : SyntheticScene
        From `moving_light_scene` (needs ``light_angles_deg``).
    folder : path
        Output folder.
    fmt : {"exr", "png", "tiff", "jpg"}
        As in `write_timelapse_folder`.

    Returns
    -------
    Path
        The folder.
    """
    fmt = _check_fmt(fmt)
    if scene.light_angles_deg is None:
        raise InputError("scene: write_rig_folder needs an indoor scene from moving_light_scene")
    folder = Path(folder)
    with OutputDir(folder) as staging:
        _write_frames(staging, scene, fmt)
        cam = (
            {"orthographic": True}
            if scene.fov_deg is None
            else {"orthographic": False, "fov_deg": float(scene.fov_deg)}
        )
        sections = {
            "light": {
                "angles_deg": [float(a) for a in scene.light_angles_deg],
                "illuminant": [float(c) for c in scene.illuminant[0]],
                "plane": scene.params.get("light_plane", "xz"),
            },
            "camera": cam,
            "input": {"color": _frame_color(scene, fmt)},
        }
        if scene.diffuser is not None:
            sections["diffuser"] = {"radius": scene.diffuser[0], "distance": scene.diffuser[1]}
        text = f"# written by solargonio.synth (synthetic scene, seed {scene.seed})\n"
        (staging / "rig.toml").write_text(text + _toml(sections))
    return folder
