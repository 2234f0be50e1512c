"""Outdoor timelapses rendered by an independent physically based renderer (Mitsuba 3).

Why this exists
---------------
`solargonio.synth` shares the pipeline's model assumptions (simplified Torrance-Sparrow, a
hand-made sky). The project is judged on scenes from an independent physically based renderer,
so this script renders the same kind of scene with Mitsuba 3's path tracer and nothing of ours
in the light transport:

* light: the ``sunsky`` emitter (Hosek-Wilkie 2012 sky + 2013 solar radiance), turbidity 3 by
  default: the sun's colour and irradiance change with elevation, the sky's brightness and
  colour with the sun's position (rendered by default as sunsky's sky baked into an envmap
  plus its sun as a directional light, see `frame_light`);
* sun directions: `solargonio.sun.sun_position` (NREL SPA, apparent = refracted) for the site,
  date and frame times, written into the folder so that `load_timelapse` finds the same sun.
  Mitsuba's own time/location mode (Blanco-Muriel PSA, no refraction) is compared in
  `ephemeris_difference`;
* geometry (ENU metres, z up, which is also the sunsky emitter's local frame): a ground plane
  (Lambertian, albedo ~0.2, slightly textured) that bounces light onto the objects; two spheres,
  a capped vertical cylinder and a rotated box close enough to cast shadows on each other and
  interreflect;
* materials: Mitsuba ``roughplastic`` with the GGX microfacet distribution (Fresnel, Smith
  masking, a dielectric coating over a diffuse base), deliberately not our Gaussian
  Torrance-Sparrow lobe; procedural multicoloured bitmap textures (numpy);
* camera: a pinhole placed with `solargonio.camera.Camera` conventions (azimuth/elevation/roll,
  horizontal fov edge to edge, principal point at the image centre). Mitsuba's camera frame is
  x left, y up, z forward; OpenCV's is x right, y down, z forward: the two differ by a 180 degree
  turn about the optical axis (`mitsuba_to_world`), checked by tests/test_pbr_fixture.py;
* sensor (numpy, after rendering): fixed exposure for the whole timelapse, shot noise (full
  well ``full_well`` electrons at saturation), read noise, 12-bit quantization, clipping at the
  saturation level 1.0.

Passes per frame: ``full`` (what the camera sees), ``diffuse`` (the same scene with the coating's
specular reflectance set to 0: exactly the body reflection of the full render, sky and bounce
included) and, with ``--components``, ``sun_diffuse`` (diffuse, sky off, all bounces) and
``sun_direct`` (diffuse, sky off, direct light only) from which the sky and the bounce terms
follow by difference (used by evaluate.py to diagnose).

Output, one timelapse folder per scene (the issue 3 contract, as
`solargonio.synth.write_timelapse_folder` writes it): ``frames/NNNN.exr`` (linear float, EXR
attributes capDate/utcOffset/latitude/longitude/altitude/saturationLevel), ``frames.csv``
(file,time), ``scene.toml`` ([site], [camera] fov_deg/azimuth_deg/elevation_deg/roll_deg,
[input] color = "linear") and ``ground_truth.npz`` (normals in the OpenCV camera frame, mask,
albedo, depth, shape ids, the noiseless passes, the sun per frame, timings).

Run (Mitsuba is the optional dependency ``pip install .[pbr]``)::

    python bench/pbr/render_outdoor.py --out /tmp/pbr --scenes lat40_solstice lat40_equinox
    python bench/pbr/render_outdoor.py --list

The LLVM variant (``llvm_ad_rgb``) needs libLLVM >= 16 (Debian 12's 14/15 fail to select
``fminimum``); the script points ``DRJIT_LIBLLVM_PATH`` at a newer one when it finds it and falls
back to ``scalar_rgb`` otherwise.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import glob
import io
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT / "python") not in sys.path:
    sys.path.insert(0, str(ROOT / "python"))

from solargonio._atomic import OutputDir  # noqa: E402
from solargonio.camera import Camera  # noqa: E402
from solargonio.io import write_exr  # noqa: E402
from solargonio.sun import sun_position, sun_vectors_enu  # noqa: E402

_mi = None  # the mitsuba module once a variant is set


def init_mitsuba(variant: str | None = None):
    """Import Mitsuba and set a variant (default: ``llvm_ad_rgb`` if it runs, else ``scalar_rgb``)."""
    global _mi
    if _mi is not None:
        return _mi
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        # the newest libLLVM on the system; Dr.Jit's default pick (LLVM 14/15 here) crashes
        libs = sorted(
            glob.glob("/usr/lib/x86_64-linux-gnu/libLLVM.so.*")
            + glob.glob("/lib/x86_64-linux-gnu/libLLVM.so.*")
            + glob.glob("/usr/lib/llvm-*/lib/libLLVM.so*"),
            key=lambda p: [int(x) for x in "".join(c if c.isdigit() else " " for c in p).split()],
        )
        if libs:
            os.environ["DRJIT_LIBLLVM_PATH"] = libs[-1]
    import mitsuba as mi

    wanted = [variant] if variant else ["llvm_ad_rgb", "scalar_rgb"]
    for v in wanted:
        try:
            mi.set_variant(v)
            if v.startswith("llvm"):
                import drjit as dr

                dr.eval(dr.sqrt(mi.Float([4.0, 9.0])))  # the JIT really works
            break
        except Exception:  # noqa: BLE001 - try the next variant
            if v == wanted[-1]:
                raise
    _mi = mi
    return mi


# --------------------------------------------------------------------------- scene description


@dataclass(frozen=True)
class SceneSpec:
    """One outdoor timelapse: site, day, camera, atmosphere, sampling, sensor."""

    name: str
    latitude: float
    longitude: float
    altitude: float = 250.0
    date: str = "2026-06-21"
    n_frames: int = 16
    min_elevation_deg: float = 10.0
    size: tuple = (64, 80)  # (H, W) [pixels]
    fov_deg: float = 42.0  # horizontal, edge to edge [deg]
    camera_elevation_deg: float = -22.0
    camera_azimuth_deg: float | None = None  # default: facing away from the noon sun
    camera_roll_deg: float = 0.0
    camera_distance_m: float = 4.6
    turbidity: float = 3.0
    ground_albedo: float = 0.2
    spp: int = 512
    max_depth: int = 8
    full_well: float = 20000.0  # electrons at saturation (shot noise)
    read_noise: float = 0.002  # [fraction of saturation]
    bit_depth: int = 12
    exposure_peak: float = 0.8  # 99th percentile of the object's body reflection -> this level
    seed: int = 0
    utc_offset_h: float | None = None  # default round(longitude / 15)


SCENES = {
    "lat40_solstice": SceneSpec("lat40_solstice", 40.44, -80.0, date="2026-06-21"),
    "lat40_equinox": SceneSpec("lat40_equinox", 40.44, -80.0, date="2026-03-20"),
    "lat0_solstice": SceneSpec("lat0_solstice", 0.0, 30.0, date="2026-06-21", seed=1),
    "lat0_equinox": SceneSpec("lat0_equinox", 0.0, 30.0, date="2026-03-20", seed=2),
    "lat65_solstice": SceneSpec("lat65_solstice", 65.0, 25.0, date="2026-06-21", seed=3),
    "lat65_equinox": SceneSpec("lat65_equinox", 65.0, 25.0, date="2026-03-20", seed=4),
}
# the committed fixture: small, few frames, float16
FIXTURE = replace(
    SCENES["lat40_solstice"], name="fixture_lat40_solstice", n_frames=14, size=(48, 64), spp=512
)


def frame_times(spec: SceneSpec) -> list[dt.datetime]:
    """``n_frames`` instants evenly spaced over the day's window with the sun above
    ``min_elevation_deg`` (the window containing the highest sun), timezone-aware."""
    off = spec.utc_offset_h if spec.utc_offset_h is not None else round(spec.longitude / 15.0)
    tz = dt.timezone(dt.timedelta(hours=off))
    day = dt.date.fromisoformat(spec.date)
    start = dt.datetime(day.year, day.month, day.day, tzinfo=tz)
    grid = [start + dt.timedelta(minutes=2 * k) for k in range(720)]
    el = np.asarray(
        sun_position(grid, spec.latitude, spec.longitude, spec.altitude).elevation_deg, float
    )
    up = el >= spec.min_elevation_deg
    if not up.any():
        raise ValueError(f"{spec.name}: the sun never rises above {spec.min_elevation_deg} deg")
    peak = int(np.argmax(el))
    lo = peak
    while lo > 0 and up[lo - 1]:
        lo -= 1
    hi = peak
    while hi < len(grid) - 1 and up[hi + 1]:
        hi += 1
    # keep a margin of one grid step inside the window so that every frame is above the limit
    t0, t1 = grid[min(lo + 1, peak)], grid[max(hi - 1, peak)]
    span = (t1 - t0).total_seconds()
    return [
        (t0 + dt.timedelta(seconds=span * k / max(spec.n_frames - 1, 1))).replace(microsecond=0)
        for k in range(spec.n_frames)
    ]


def scene_camera(spec: SceneSpec, sun_az_noon: float) -> Camera:
    """The `solargonio.camera.Camera` of the scene (pinhole, oriented, image size)."""
    h, w = spec.size
    az = spec.camera_azimuth_deg
    if az is None:
        az = (sun_az_noon + 180.0) % 360.0
    return Camera.pinhole(w, h, fov_deg=spec.fov_deg).oriented(
        az, spec.camera_elevation_deg, spec.camera_roll_deg
    )


def mitsuba_to_world(camera: Camera, position_enu) -> np.ndarray:
    """4x4 camera-to-world matrix for Mitsuba's perspective sensor.

    Mitsuba's sensor frame is x left, y up, z forward (film (0, 0) top-left); OpenCV's is
    x right, y down, z forward. So Mitsuba's local axes in ENU are (-right, -down, forward):
    a 180 degree turn about the optical axis, a proper rotation.
    """
    r = camera.camera_from_enu  # rows: right, down, forward in ENU
    m = np.eye(4)
    m[:3, 0] = -r[0]
    m[:3, 1] = -r[1]
    m[:3, 2] = r[2]
    m[:3, 3] = np.asarray(position_enu, float)
    return m


# --------------------------------------------------------------------------- textures


def _smooth_noise(shape, scale_px, rng, n_waves=12):
    """Band-limited noise in [-1, 1] over an (h, w) texture (sum of random plane waves)."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    out = np.zeros(shape)
    for _ in range(n_waves):
        ang = rng.uniform(0, 2 * np.pi)
        k = 2 * np.pi / (scale_px * rng.uniform(0.6, 1.6))
        # integer cycles across the texture so that it wraps seamlessly (u is periodic)
        ku = round(k * np.cos(ang) * w / (2 * np.pi)) * 2 * np.pi / w
        kv = k * np.sin(ang)
        out += np.cos(ku * xx + kv * yy + rng.uniform(0, 2 * np.pi))
    return out / np.abs(out).max()


def texture_patches(shape, palette, rng, n_cells=14, noise=0.12):
    """Multicoloured texture: Voronoi cells of palette colours (seamless in u) times smooth
    brightness noise. Linear reflectance (H, W, 3) float32 in [0.02, 0.9]."""
    h, w = shape
    pts = np.stack([rng.uniform(0, w, n_cells), rng.uniform(0, h, n_cells)], -1)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    best = np.full((h, w), np.inf)
    label = np.zeros((h, w), int)
    for i, (px, py) in enumerate(pts):
        dx = np.abs(xx - px)
        dx = np.minimum(dx, w - dx)  # periodic in u
        d = dx**2 + (yy - py) ** 2
        closer = d < best
        best[closer] = d[closer]
        label[closer] = i
    pal = np.asarray(palette, float)
    tex = pal[label % len(pal)]
    tex *= (1.0 + noise * _smooth_noise(shape, w / 6.0, rng))[..., None]
    return np.clip(tex, 0.02, 0.9).astype(np.float32)


def texture_stripes(shape, palette, rng, n_stripes=6, noise=0.1):
    """Vertical stripes (along v) of palette colours with brightness noise."""
    h, w = shape
    idx = (np.arange(w) * n_stripes // w) % len(palette)
    tex = np.asarray(palette, float)[idx][None, :, :].repeat(h, 0)
    tex *= (1.0 + noise * _smooth_noise(shape, w / 5.0, rng))[..., None]
    return np.clip(tex, 0.02, 0.9).astype(np.float32)


# --------------------------------------------------------------------------- scene building

_OBJECTS = ("sphere_a", "sphere_b", "cylinder", "cylinder_cap", "box")


def _bitmap(mi, tex, to_uv=None):
    d = {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(tex, np.float32)),
         "raw": True, "filter_type": "bilinear", "wrap_mode": "repeat"}  # fmt: skip
    if to_uv is not None:
        d["to_uv"] = to_uv
    return d


def _plastic(mi, tex, alpha):
    return {
        "type": "roughplastic",
        "distribution": "ggx",
        "alpha": float(alpha),
        "int_ior": 1.5,
        "diffuse_reflectance": _bitmap(mi, tex),
        "specular_reflectance": {"type": "rgb", "value": [1.0, 1.0, 1.0]},
    }


def build_scene_dict(spec: SceneSpec, camera: Camera, light: dict) -> tuple[dict, dict]:
    """Mitsuba scene dictionary (ENU metres) and a description of what is in it.

    ``light`` from `frame_light`: the sky and sun of one frame.
    """
    mi = init_mitsuba()
    T = mi.ScalarTransform4f
    rng = np.random.default_rng(spec.seed)
    fwd = camera.camera_from_enu[2]
    toward = -np.array([fwd[0], fwd[1], 0.0])
    toward /= np.linalg.norm(toward)  # horizontal, from the objects toward the camera
    lateral = np.array([camera.camera_from_enu[0][0], camera.camera_from_enu[0][1], 0.0])
    lateral /= np.linalg.norm(lateral)  # horizontal, image right

    def at(a, b, z):
        return (a * lateral + b * toward + np.array([0.0, 0.0, z])).tolist()

    target = np.array([0.0, 0.0, 0.45])
    cam_pos = target - spec.camera_distance_m * fwd
    warm = [(0.75, 0.25, 0.15), (0.85, 0.7, 0.2), (0.3, 0.55, 0.2), (0.2, 0.35, 0.7),
            (0.7, 0.3, 0.55), (0.8, 0.5, 0.35), (0.25, 0.6, 0.6)]  # fmt: skip
    cool = [(0.15, 0.45, 0.75), (0.7, 0.75, 0.3), (0.55, 0.2, 0.2), (0.35, 0.7, 0.4)]
    tex_a = texture_patches((128, 256), warm, rng)
    tex_b = texture_patches((64, 128), cool, rng, n_cells=8)
    tex_c = texture_stripes((64, 128), [(0.7, 0.35, 0.25), (0.3, 0.5, 0.75), (0.75, 0.7, 0.3)], rng)
    tex_box = texture_patches((64, 64), [(0.45, 0.6, 0.3), (0.7, 0.45, 0.3)], rng, n_cells=5)
    tex_ground = np.clip(
        spec.ground_albedo * (1 + 0.1 * _smooth_noise((64, 64), 24, rng))[..., None]
        * np.array([1.05, 1.0, 0.92]), 0.0, 1.0,
    ).astype(np.float32)  # fmt: skip
    d = {
        "type": "scene",
        "sensor": {
            "type": "perspective",
            "fov": float(spec.fov_deg),
            "fov_axis": "x",
            "near_clip": 0.05,
            "far_clip": 1000.0,
            "to_world": T(mitsuba_to_world(camera, cam_pos).tolist()),
            "film": {
                "type": "hdrfilm",
                "width": camera.width,
                "height": camera.height,
                "rfilter": {"type": "box"},
                "pixel_format": "rgb",
            },  # fmt: skip
            # stratified pixel positions: texture and silhouette integrals converge far faster
            "sampler": {"type": "multijitter", "sample_count": int(spec.spp)},
        },
        **light_dict(mi, light),
        "ground": {
            "type": "rectangle",
            "to_world": T().scale([60.0, 60.0, 1.0]),
            "bsdf": {
                "type": "diffuse",
                "reflectance": _bitmap(mi, tex_ground, T().scale([40.0, 40.0, 1.0])),
            },  # fmt: skip
        },
        "sphere_a": {
            "type": "sphere",
            "center": at(0.0, 0.0, 0.55),
            "radius": 0.55,
            "bsdf": _plastic(mi, tex_a, 0.12),
        },  # fmt: skip
        "sphere_b": {
            "type": "sphere",
            "center": at(1.05, 0.45, 0.3),
            "radius": 0.3,
            "bsdf": _plastic(mi, tex_b, 0.25),
        },  # fmt: skip
        "cylinder": {
            "type": "cylinder",
            "p0": at(-1.05, 0.2, 0.0),
            "p1": at(-1.05, 0.2, 1.1),
            "radius": 0.28,
            "bsdf": _plastic(mi, tex_c, 0.2),
        },  # fmt: skip
        "cylinder_cap": {
            "type": "disk",
            "to_world": T().translate(at(-1.05, 0.2, 1.1)).scale(0.28),
            "bsdf": _plastic(mi, tex_c, 0.2),
        },
        "box": {
            "type": "cube",
            "to_world": T()
            .translate(at(0.95, -0.85, 0.3))
            .rotate([0, 0, 1], 35.0)
            .scale([0.4, 0.28, 0.3]),
            "bsdf": _plastic(mi, tex_box, 0.3),
        },  # fmt: skip
    }
    info = {
        "camera_position_enu": cam_pos.tolist(),
        "objects": {
            "sphere_a": "sphere r=0.55 m, roughplastic GGX alpha 0.12, multicolour cells",
            "sphere_b": "sphere r=0.30 m, roughplastic GGX alpha 0.25, multicolour cells",
            "cylinder": "vertical cylinder r=0.28 m h=1.1 m + disk cap, GGX alpha 0.20, stripes",
            "box": "box 0.8x0.56x0.6 m rotated 35 deg, GGX alpha 0.30, two-colour cells",
            "ground": f"Lambertian plane, albedo {spec.ground_albedo} +-10 % texture",
        },
    }
    return d, info


# --------------------------------------------------------------------------- ground truth


def ground_truth(scene, spec: SceneSpec, camera: Camera, cam_pos, sub: int = 4) -> dict:
    """Per-pixel ground truth from ``sub x sub`` rays per pixel (the box filter's footprint).

    A pixel is in the mask when every sub-ray hits the same object (not the ground); its
    normal is the mean shading normal of the sub-rays, renormalised, in the OpenCV camera
    frame; depth is the mean z_cam [m]; albedo the mean diffuse reflectance.
    """
    mi = init_mitsuba()
    import drjit as dr

    h, w = spec.size
    sensor = scene.sensors()[0]
    jj, ii, sy, sx = np.meshgrid(np.arange(h), np.arange(w), np.arange(sub), np.arange(sub),
                                 indexing="ij")  # fmt: skip
    fx = ((ii + (sx + 0.5) / sub) / w).ravel()
    fy = ((jj + (sy + 0.5) / sub) / h).ravel()
    n = fx.size
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(mi.Float(fx), mi.Float(fy)),
                               mi.Point2f(0.5, 0.5))  # fmt: skip
    si = scene.ray_intersect(ray)
    valid = np.array(si.is_valid(), bool)
    shape_ids = np.array(dr.reinterpret_array(mi.UInt32, si.shape), np.int64)
    names = [s.id() for s in scene.shapes()]
    ids = np.array(dr.reinterpret_array(mi.UInt32, scene.shapes_dr()), np.int64)
    label_of = {int(i): k + 1 for k, i in enumerate(ids)}  # 0 = nothing (sky)
    label = np.array([label_of.get(int(s), 0) for s in shape_ids]) * valid
    sh_n = np.stack([np.array(c) for c in (si.sh_frame.n.x, si.sh_frame.n.y, si.sh_frame.n.z)], -1)
    geo_n = np.stack([np.array(c) for c in (si.n.x, si.n.y, si.n.z)], -1)
    pos = np.stack([np.array(c) for c in (si.p.x, si.p.y, si.p.z)], -1)
    bsdf = si.bsdf(ray)
    alb = bsdf.eval_diffuse_reflectance(si, si.is_valid())
    albedo = np.stack([np.array(alb[k]) for k in range(3)], -1)
    d = np.stack([np.array(c) for c in (ray.d.x, ray.d.y, ray.d.z)], -1)
    # orient normals toward the viewer (a one-sided disk cap or plane seen from its back)
    flip = np.sum(sh_n * d, -1) > 0
    sh_n[flip] *= -1
    geo_n[np.sum(geo_n * d, -1) > 0] *= -1
    r = camera.camera_from_enu
    shape = (h, w, sub * sub)
    label = label.reshape(shape)
    ground_label = names.index("ground") + 1
    obj = (label > 0) & (label != ground_label)
    same = np.all(label == label[..., :1], -1)
    mask = same & obj[..., 0]
    cam_n = (sh_n @ r.T).reshape(shape + (3,)).mean(2)
    cam_n /= np.linalg.norm(cam_n, axis=-1, keepdims=True)
    cam_g = (geo_n @ r.T).reshape(shape + (3,)).mean(2)
    cam_g /= np.linalg.norm(cam_g, axis=-1, keepdims=True)
    p_cam = ((pos - np.asarray(cam_pos)) @ r.T).reshape(shape + (3,))
    depth = np.where(valid.reshape(shape), p_cam[..., 2], np.nan).mean(2)
    pos_enu = np.where(valid.reshape(shape)[..., None], pos.reshape(shape + (3,)), np.nan).mean(2)
    albedo = albedo.reshape(shape + (3,)).mean(2)
    majority = np.apply_along_axis(lambda v: np.bincount(v, minlength=len(names) + 1).argmax(),
                                   -1, label)  # fmt: skip
    nan = np.float32(np.nan)
    return {
        "mask": mask,
        "normals": np.where(mask[..., None], cam_n, nan).astype(np.float32),
        "geometric_normals": np.where(mask[..., None], cam_g, nan).astype(np.float32),
        "depth": depth.astype(np.float32),
        "position_enu": pos_enu.astype(np.float32),
        "albedo": albedo.astype(np.float32),
        "shape_label": majority.astype(np.int16),
        "shape_names": np.array(["sky"] + names),
        "object_fraction": obj.mean(2).astype(np.float32),
        "n_rays": n,
    }


# --------------------------------------------------------------------------- rendering


ENV_SIZE = (256, 512)  # (H, W) of the baked sky: 0.7 deg texels
# Mitsuba's envmap is y-up: uv = (atan2(x, -z) / 2 pi, acos(y) / pi) in its local frame. Local
# (x, y, z) -> ENU (east, up, -north), a proper rotation; checked in `frame_light`.
_ENV_TO_ENU = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _envmap_directions() -> np.ndarray:
    """ENU unit directions (H, W, 3) of the baked sky's texel centres."""
    h, w = ENV_SIZE
    phi = 2 * np.pi * (np.arange(w) + 0.5) / w
    theta = np.pi * (np.arange(h) + 0.5) / h
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    local = np.stack([np.sin(ph) * np.sin(th), np.cos(th), -np.cos(ph) * np.sin(th)], -1)
    return local @ _ENV_TO_ENU.T


def _eval_emitter(emitter, dirs) -> np.ndarray:
    """RGB radiance (N, 3) of an environment emitter seen along world directions (N, 3)."""
    mi = init_mitsuba()
    import drjit as dr

    dirs = np.asarray(dirs, np.float64).reshape(-1, 3)
    si = dr.zeros(mi.SurfaceInteraction3f, len(dirs))
    si.wi = mi.Vector3f(*(mi.Float(-dirs[:, k]) for k in range(3)))
    rad = emitter.eval(si)
    return np.stack([np.array(rad[k]) for k in range(3)], -1)


def sunsky_source(spec: SceneSpec, sun_enu, part: str):
    """A stand-alone ``sunsky`` emitter (``part`` = "sky": sun off; "sun": sky off).

    A fresh one per frame: loading (~0.2 s) is faster than changing a loaded one's sun.
    """
    mi = init_mitsuba()
    return mi.load_dict({
        "type": "sunsky", "sun_direction": [float(x) for x in sun_enu],
        "turbidity": float(spec.turbidity), "albedo": float(spec.ground_albedo),
        "sun_scale": 1.0 if part == "sun" else 0.0, "sky_scale": 1.0 if part == "sky" else 0.0,
    })  # fmt: skip


def sun_irradiance(sun_emitter, sun_enu, n: int = 24) -> np.ndarray:
    """Normal-incidence RGB irradiance of the sunsky sun disc [Mitsuba units]: mean radiance
    over the 0.5338 degree disc (limb darkening included) times its solid angle."""
    s = np.asarray(sun_enu, float) / np.linalg.norm(sun_enu)
    a = np.cross(s, [0, 0, 1.0]) if abs(s[2]) < 0.99 else np.cross(s, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(s, a)
    half = math.radians(0.5338 / 2)
    g = (np.arange(n) + 0.5) / n * 2 - 1
    gx, gy = np.meshgrid(g, g)
    inside = gx**2 + gy**2 <= 1
    off = np.stack([gx[inside], gy[inside]], -1) * math.tan(half) * 0.999
    dirs = s + off[:, :1] * a + off[:, 1:] * b
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    rgb = _eval_emitter(sun_emitter, dirs).mean(0)
    return rgb * 2 * math.pi * (1 - math.cos(half))


def frame_light(spec: SceneSpec, sun_enu, mode: str = "baked") -> dict:
    """The light of one frame, from Mitsuba's Hosek-Wilkie ``sunsky``.

    ``mode="native"`` puts the sunsky emitter itself in the scene. ``"baked"`` (default, used
    for the committed fixture) represents the same light: the sky as a 512x256 lat-long
    ``envmap`` evaluated from sunsky (sun off; texels agree with sunsky to 0.3 % median,
    checked every frame by `check_baked_sky`), the sun as a ``directional`` emitter carrying
    the sunsky disc's RGB irradiance (penumbrae narrower than 0.27 deg are lost). Measured on
    lat40 solstice, 48x64, 64 spp: mean object radiance of the two modes within 0.6 % per
    frame, Monte Carlo sigma 0.0103 (baked) vs 0.0091 (native). (What made the first renders
    noisy was the ``independent`` sampler, not the emitter: ``multijitter`` cut it ~3x.)
    """
    sun_src = sunsky_source(spec, sun_enu, "sun")
    sun_rgb = sun_irradiance(sun_src, sun_enu)
    light = {"mode": mode, "sun_enu": np.asarray(sun_enu, float), "sun_rgb": sun_rgb,
             "turbidity": spec.turbidity, "ground_albedo": spec.ground_albedo}  # fmt: skip
    if mode == "baked":
        sky_src = sunsky_source(spec, sun_enu, "sky")
        dirs = _envmap_directions()
        sky = _eval_emitter(sky_src, dirs).reshape(dirs.shape).astype(np.float32)
        sky[dirs[..., 2] < 0] = 0.0  # sunsky is black below the horizon; the ground covers it
        light["sky_bitmap"] = np.clip(sky, 0.0, None)
        light["_sky_src"] = sky_src
    return light


def light_dict(mi, light: dict) -> dict:
    """Scene-dictionary entries (``sky`` [, ``sun``]) for `frame_light`'s light."""
    s = [float(x) for x in light["sun_enu"]]
    if light["mode"] == "native":
        return {"sky": {"type": "sunsky", "sun_direction": s, "turbidity": light["turbidity"],
                        "albedo": light["ground_albedo"]}}  # fmt: skip
    to_world = np.eye(4)
    to_world[:3, :3] = _ENV_TO_ENU
    return {
        "sky": {
            "type": "envmap",
            "bitmap": mi.Bitmap(light["sky_bitmap"]),
            "to_world": mi.ScalarTransform4f(to_world.tolist()),
            "scale": 1.0,
        },  # fmt: skip
        "sun": {
            "type": "directional",
            "to_world": _sun_to_world(mi, s),
            "irradiance": {"type": "rgb", "value": [float(x) for x in light["sun_rgb"]]},
        },
    }


def _sun_to_world(mi, sun_enu):
    # a directional emitter shines along its local +z mapped by to_world
    d = -np.asarray(sun_enu, float)
    up = [0.0, 0.0, 1.0] if abs(d[2]) < 0.99 else [1.0, 0.0, 0.0]
    return mi.ScalarTransform4f().look_at(origin=[0.0, 0.0, 0.0], target=d.tolist(), up=up)


def update_light(mi, params, light: dict) -> None:
    """Put another frame's `frame_light` into a loaded scene's parameters."""
    s = [float(x) for x in light["sun_enu"]]
    if light["mode"] == "native":
        params["sky.sun_direction"] = mi.ScalarVector3f(*s)
    else:
        sky = light["sky_bitmap"]
        padded = np.concatenate([sky[:, -1:], sky, sky[:, :1]], axis=1)  # envmap's wrap columns
        params["sky.data"] = mi.TensorXf(np.ascontiguousarray(padded, np.float32))
        params["sun.irradiance.value"] = [float(x) for x in light["sun_rgb"]]
        params["sun.to_world"] = _sun_to_world(mi, light["sun_enu"])
    params.update()


def check_baked_sky(scene, light, n: int = 4000, seed: int = 0) -> float:
    """Median relative difference between the scene's baked sky and sunsky on random
    upper-hemisphere directions more than 5 deg from the sun (catches a wrong mapping)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.05
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d @ light["sun_enu"] < math.cos(math.radians(5))]
    env = scene.emitters()[[i for i, e in enumerate(scene.emitters()) if e.is_environment()][0]]
    got = _eval_emitter(env, d)
    ref = _eval_emitter(light["_sky_src"], d)
    return float(np.median(np.abs(got - ref).sum(1) / ref.sum(1)))


def ephemeris_difference(spec: SceneSpec, times, sun_enu) -> dict:
    """Angle between our sun (SPA, refracted) and Mitsuba's own ephemeris (PSA, no refraction),
    located as the radiance centroid of the sun disc of a time/location sunsky emitter."""
    mi = init_mitsuba()
    import drjit as dr

    out = []
    for t, s in zip(times, sun_enu):
        off = t.utcoffset().total_seconds() / 3600.0
        em = mi.load_dict({"type": "sunsky", "latitude": spec.latitude,
                           "longitude": spec.longitude, "timezone": off, "year": t.year,
                           "month": t.month, "day": t.day, "hour": float(t.hour),
                           "minute": float(t.minute), "second": float(t.second),
                           "turbidity": spec.turbidity})  # fmt: skip
        s = np.asarray(s, float)
        a = np.cross(s, [0, 0, 1.0])
        a /= np.linalg.norm(a)
        b = np.cross(s, a)
        g = np.radians(np.linspace(-1.5, 1.5, 121))
        gx, gy = np.meshgrid(g, g)
        dirs = s + gx.ravel()[:, None] * a + gy.ravel()[:, None] * b
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        si = dr.zeros(mi.SurfaceInteraction3f, len(dirs))
        si.wi = mi.Vector3f(*(mi.Float(-dirs[:, k]) for k in range(3)))
        lum = np.array(em.eval(si)[1])
        lum = np.where(lum > 0.5 * lum.max(), lum, 0.0)  # the disc, not the aureole
        c = (dirs * lum[:, None]).sum(0)
        c /= np.linalg.norm(c)
        ang = math.degrees(math.acos(np.clip(c @ s, -1, 1)))
        el_m = math.degrees(math.asin(c[2]))
        el_o = math.degrees(math.asin(s[2]))
        out.append((ang, el_o - el_m))
    out = np.asarray(out)
    return {"max_angle_deg": float(out[:, 0].max()), "mean_angle_deg": float(out[:, 0].mean()),
            "elevation_ours_minus_mitsuba_deg": out[:, 1].round(4).tolist()}  # fmt: skip


def sensor_model(clean: np.ndarray, spec: SceneSpec, rng) -> tuple[np.ndarray, np.ndarray]:
    """Shot + read noise, quantization to ``bit_depth`` bits, clipping at 1.0 (saturation)."""
    x = np.clip(clean, 0.0, None).astype(np.float64)
    shot = rng.normal(size=x.shape) * np.sqrt(x / spec.full_well)
    read = rng.normal(size=x.shape) * spec.read_noise
    levels = 2**spec.bit_depth - 1
    y = np.round(np.clip(x + shot + read, 0.0, 1.0) * levels) / levels
    return y.astype(np.float32), y >= 1.0


def render_scene(spec: SceneSpec, components: bool = False, mode: str = "baked",
                 verbose: bool = True) -> dict:  # fmt: skip
    """Render every frame and pass of a scene; returns arrays and metadata (no files)."""
    mi = init_mitsuba()
    times = frame_times(spec)
    sp = sun_position(times, spec.latitude, spec.longitude, spec.altitude)
    az, el = np.asarray(sp.azimuth_deg, float), np.asarray(sp.elevation_deg, float)
    sun_enu = sun_vectors_enu(az, el)
    camera = scene_camera(spec, float(az[int(np.argmax(el))]))
    integ_full = mi.load_dict({"type": "path", "max_depth": int(spec.max_depth)})
    integ_direct = mi.load_dict({"type": "path", "max_depth": 2})
    passes = ["full", "diffuse"] + (["sun_diffuse", "sun_direct"] if components else [])
    h, w = spec.size
    out = {p: np.zeros((len(times), h, w, 3), np.float32) for p in passes}
    sun_rgb = np.zeros((len(times), 3))
    t_frames, t_light, sky_check = [], [], []
    f_mc = int(np.argmax(el))
    again = None
    scene = params = info = None
    for f in range(len(times)):
        tl = time.perf_counter()
        light = frame_light(spec, sun_enu[f], mode)
        sun_rgb[f] = light["sun_rgb"]
        if scene is None:
            d, info = build_scene_dict(spec, camera, light)
            scene = mi.load_dict(d)
            params = mi.traverse(scene)
        else:
            # update the light in place: a new scene would recompile every kernel (~9 s)
            update_light(mi, params, light)
        sky_key = "sky.scale" if mode == "baked" else "sky.sky_scale"
        params[sky_key] = 1.0  # the previous frame's last pass turned the sky off
        params.update()
        if mode == "baked":
            sky_check.append(check_baked_sky(scene, light, seed=f))
        t_light.append(time.perf_counter() - tl)
        spec_keys = [k for k in params.keys() if k.endswith("specular_reflectance.value")]
        tf = time.perf_counter()
        for p in passes:
            specular = 1.0 if p == "full" else 0.0
            for k in spec_keys:
                params[k] = [specular] * 3
            params[sky_key] = 0.0 if p.startswith("sun_") else 1.0
            params.update()
            integ = integ_direct if p == "sun_direct" else integ_full
            img = mi.render(scene, params, integrator=integ, spp=spec.spp,
                            seed=spec.seed * 100003 + f * 7 + passes.index(p))  # fmt: skip
            out[p][f] = np.asarray(img, np.float32)[..., :3]
        t_frames.append(time.perf_counter() - tf)
        if f == f_mc:  # Monte Carlo noise: the highest-sun frame again with another seed
            for k in spec_keys:
                params[k] = [1.0] * 3
            params[sky_key] = 1.0
            params.update()
            again = np.asarray(mi.render(scene, params, integrator=integ_full, spp=spec.spp,
                                         seed=987654 + spec.seed), np.float32)[..., :3]  # fmt: skip
        if f == len(times) - 1:
            for k in spec_keys:  # leave the scene as the camera sees it
                params[k] = [1.0] * 3
            params[sky_key] = 1.0
            params.update()
            gt = ground_truth(scene, spec, camera, info["camera_position_enu"])
        if verbose:
            print(f"  {spec.name} frame {f + 1}/{len(times)} el {el[f]:5.1f} deg "
                  f"{t_frames[-1]:.1f} s", flush=True)  # fmt: skip
    # fixed exposure: the body reflection's 99th percentile over the object -> exposure_peak
    m = gt["mask"]
    scale = spec.exposure_peak / float(np.percentile(out["diffuse"][:, m].reshape(-1), 99.0))
    mc_sigma = float(np.std((again - out["full"][f_mc])[m]) / math.sqrt(2) * scale)
    mc_mad = float(1.4826 * np.median(np.abs(again - out["full"][f_mc])[m]) / math.sqrt(2) * scale)
    level = float(np.median(out["full"][f_mc][m]) * scale)
    sensor_sigma = math.sqrt(level / spec.full_well + spec.read_noise**2)
    rng = np.random.default_rng([spec.seed, 12345])
    frames, saturated = sensor_model(out["full"] * scale, spec, rng)
    return dict(
        spec=spec, times=times, azimuth_deg=az, elevation_deg=el, sun_enu=sun_enu,
        camera=camera, info=info, frames=frames, saturated=saturated,
        passes={k: v * scale for k, v in out.items()}, gt=gt, exposure_scale=scale,
        sun_rgb=sun_rgb * scale,
        timing=dict(per_frame_s=t_frames, light_s=t_light, spp=spec.spp, passes=passes,
                    variant=mi.variant(), light_mode=mode),
        mc_noise=dict(mc_sigma=mc_sigma, mc_sigma_robust=mc_mad,
                      sensor_sigma_at_median=sensor_sigma, median_level=level, frame=f_mc),
        baked_sky_rel_error=float(np.max(sky_check)) if sky_check else None,
    )  # fmt: skip


# --------------------------------------------------------------------------- folder writer


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(float(v))


def write_folder(result: dict, folder, *, half: bool = False, store_passes=None) -> Path:
    """Write a rendered scene as a timelapse folder (issue 3 contract) + ground_truth.npz."""
    spec: SceneSpec = result["spec"]
    camera: Camera = result["camera"]
    folder = Path(folder)
    az_c, el_c, roll_c = camera.orientation_deg
    with OutputDir(folder) as staging:
        names = []
        for f, t in enumerate(result["times"]):
            name = f"frames/{f:04d}.exr"
            header = {
                "saturationLevel": 1.0,
                "capDate": t.strftime("%Y:%m:%d %H:%M:%S"),
                "utcOffset": float(-t.utcoffset().total_seconds()),  # UTC = local + utcOffset
                "latitude": float(spec.latitude),
                "longitude": float(spec.longitude),
                "altitude": float(spec.altitude),
            }
            write_exr(staging / name, np.ascontiguousarray(result["frames"][f]), header=header,
                      half=half)  # fmt: skip
            names.append(name)
        buf = io.StringIO()
        wr = csv.writer(buf, lineterminator="\n")
        wr.writerow(["file", "time"])
        for name, t in zip(names, result["times"]):
            wr.writerow([name, t.isoformat()])
        (staging / "frames.csv").write_text(buf.getvalue())
        lines = [f"# rendered by bench/pbr/render_outdoor.py with Mitsuba 3 "
                 f"({result['timing']['variant']}), scene {spec.name}, seed {spec.seed}"]  # fmt: skip
        sections = {
            "site": {
                "latitude": spec.latitude,
                "longitude": spec.longitude,
                "altitude": spec.altitude,
            },  # fmt: skip
            "camera": {
                "fov_deg": spec.fov_deg,
                "azimuth_deg": round(az_c, 9),
                "elevation_deg": round(el_c, 9),
                "roll_deg": round(roll_c, 9),
            },  # fmt: skip
            "input": {"color": "linear"},
        }
        for sec, table in sections.items():
            lines.append(f"[{sec}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
            lines.append("")
        (staging / "scene.toml").write_text("\n".join(lines))
        gt = result["gt"]
        dtype = np.float16 if half else np.float32
        keep = store_passes if store_passes is not None else list(result["passes"])
        arrays = {k: v for k, v in gt.items() if isinstance(v, np.ndarray)}
        outside = ~gt["mask"] if half else np.zeros_like(gt["mask"])
        for k in keep:  # the small fixture keeps the passes on the object only (NaN elsewhere)
            arrays[f"pass_{k}"] = np.where(outside[None, ..., None], np.nan,
                                           result["passes"][k]).astype(dtype)  # fmt: skip
        arrays.update(
            sun_enu=result["sun_enu"].astype(np.float32),
            sun_cam=camera.enu_to_camera(result["sun_enu"]).astype(np.float32),
            sun_rgb=result["sun_rgb"].astype(np.float32),
            sun_elevation_deg=result["elevation_deg"].astype(np.float32),
            sun_azimuth_deg=result["azimuth_deg"].astype(np.float32),
            camera_from_enu=camera.camera_from_enu.astype(np.float64),
            saturated=result["saturated"],
        )
        np.savez_compressed(staging / "ground_truth.npz", **arrays)
        meta = {
            "spec": asdict(spec),
            "exposure_scale": result["exposure_scale"],
            "timing": result["timing"],
            "mc_noise": result["mc_noise"],
            "info": result["info"],
            "baked_sky_median_rel_error": result.get("baked_sky_rel_error"),
            "ephemeris": result.get("ephemeris"),
            "camera": camera.to_dict(),
            "times": [t.isoformat() for t in result["times"]],
        }
        (staging / "render.json").write_text(json.dumps(meta, indent=1, default=float))
    return folder


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/solargonio_pbr"))
    ap.add_argument("--scenes", nargs="*", default=["lat40_solstice", "lat40_equinox"])
    ap.add_argument("--list", action="store_true", help="list the scenes and exit")
    ap.add_argument("--spp", type=int, default=None)
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--size", type=str, default=None, help="HxW, e.g. 64x80")
    ap.add_argument("--components", action="store_true",
                    help="also render sun-only passes (sky and bounce by difference)")  # fmt: skip
    ap.add_argument("--fixture", type=Path, default=None,
                    help="render the small committed fixture (float16) into this folder")  # fmt: skip
    ap.add_argument("--variant", default=None)
    ap.add_argument(
        "--native-sunsky",
        action="store_true",
        help="put the sunsky emitter itself in the scene (noisier; for checks)",
    )
    args = ap.parse_args(argv)
    if args.list:
        for k, s in SCENES.items():
            print(f"{k:16s} lat {s.latitude:6.2f} lon {s.longitude:7.2f} {s.date}")
        return 0
    init_mitsuba(args.variant)
    jobs = []
    if args.fixture is not None:
        jobs.append((FIXTURE, args.fixture, True))
    else:
        for name in args.scenes:
            spec = SCENES[name]
            if args.spp:
                spec = replace(spec, spp=args.spp)
            if args.frames:
                spec = replace(spec, n_frames=args.frames)
            if args.size:
                hh, ww = (int(x) for x in args.size.lower().split("x"))
                spec = replace(spec, size=(hh, ww))
            jobs.append((spec, args.out / name, False))
    for spec, folder, half in jobs:
        t0 = time.perf_counter()
        res = render_scene(
            spec,
            components=args.components or half,
            mode="native" if args.native_sunsky else "baked",
        )
        res["ephemeris"] = ephemeris_difference(spec, res["times"], res["sun_enu"])
        write_folder(res, folder, half=half,
                     store_passes=["diffuse", "sun_diffuse", "sun_direct"] if half else None)  # fmt: skip
        tf = res["timing"]["per_frame_s"]
        print(f"{spec.name}: {len(tf)} frames {spec.size[1]}x{spec.size[0]} spp {spec.spp} "
              f"({', '.join(res['timing']['passes'])}): median {np.median(tf):.2f} s/frame, "
              f"total {time.perf_counter() - t0:.1f} s; MC sigma {res['mc_noise']['mc_sigma']:.4f}"
              f" vs sensor sigma {res['mc_noise']['sensor_sigma_at_median']:.4f} at the median; "
              f"ephemeris vs Mitsuba PSA max {res['ephemeris']['max_angle_deg']:.3f} deg -> {folder}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
