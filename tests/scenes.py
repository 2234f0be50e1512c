"""Scenes and stage calls that several test files share (imported as ``scenes``: pytest puts
this folder on ``sys.path``)."""

from __future__ import annotations

import numpy as np
from solargonio import synth
from solargonio.albedo import equinox_normals
from solargonio.outdoor import clear_sky_irradiance, clear_sky_ratio, input_from_scene


def composite_scene(lat: float, date: str, size: int, *, seed: int = 7, realism: bool = True):
    """`synth.sun_path_scene`'s composite scene (textured, multicolour, shiny, 0.5 % noise, 24
    frames) at latitude ``lat`` [deg N] on ``date``, ``size`` x ``size`` pixels; ``realism``
    adds the sky, ground bounce, cast shadows and air mass (bench/bench_outdoor.py's scene)."""
    extra = dict(sky=True, ground_bounce=True, cast_shadows=True, airmass=True) if realism else {}
    return synth.sun_path_scene(
        latitude_deg=lat,
        longitude_deg=0.0,
        date=date,
        n_frames=24,
        size=(size, size),
        texture=True,
        multicolor=True,
        material="shiny",
        noise=0.005,
        seed=seed,
        **extra,
    )


def equinox_stage(scene, **options):
    """`albedo.equinox_normals` on ``scene``'s frames as the pipeline calls it without a sky
    stage: the clear-sky irradiance and sky profile (pvlib), the camera's up, the unclipped
    samples valid; ``options`` go to `equinox_normals`."""
    inp = input_from_scene(scene)
    dni, _ = clear_sky_irradiance(inp.sun_elevation_deg)
    return equinox_normals(
        inp.frames,
        inp.sun_cam,
        mask=scene.mask,
        valid=~inp.saturated,
        irradiance=dni,
        sky_profile=clear_sky_ratio(inp.sun_elevation_deg) * dni / np.mean(dni),
        up_cam=inp.up_cam(),
        **options,
    )


def height_rms_px(height, truth) -> float:
    """RMS of a height map against the true height [px] over the pixels known in both, after
    the one free offset (the median difference)."""
    h, t = np.asarray(height, float), np.asarray(truth, float)
    ok = np.isfinite(h) & np.isfinite(t)
    d = h[ok] - t[ok]
    return float(np.sqrt(np.mean((d - np.median(d)) ** 2)))


#: Rows of camera_from_enu for a camera looking north, 30 deg down (OpenCV: x east, y down, z
#: forward).
_C30, _S30 = np.cos(np.radians(30.0)), np.sin(np.radians(30.0))
CAM_NORTH_30_FROM_ENU = np.array([[1.0, 0.0, 0.0], [0.0, -_S30, -_C30], [0.0, _C30, -_S30]])


def turned(n: np.ndarray, deg: float, axis: np.ndarray) -> np.ndarray:
    """``n`` rotated by ``deg`` [deg] about ``axis`` (Rodrigues)."""
    a = np.radians(deg)
    k = axis / np.linalg.norm(axis)
    return n * np.cos(a) + np.cross(k, n) * np.sin(a) + k * (k @ n) * (1 - np.cos(a))


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between unit vectors along the last axis [deg]."""
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


def solstice_day(cam_from_enu, lat: float = 40.0, decl: float = 23.44, n_frames: int = 24):
    """Sun directions (camera frame, rows) of one day at ``lat`` [deg N] and declination
    ``decl`` [deg] above 8 deg of elevation, on the cone ``p . s = sin(decl)`` about the
    celestial pole p, and the pole (camera frame); ``cam_from_enu`` (3, 3) maps ENU to camera."""
    phi, dec = np.radians(lat), np.radians(decl)
    pole = np.array([0.0, np.cos(phi), np.sin(phi)])  # ENU
    east = np.array([1.0, 0.0, 0.0])
    south_up = np.cross(pole, east)  # in the meridian plane, perpendicular to the pole
    hours = np.linspace(-np.pi, np.pi, 721)
    s = (
        np.cos(dec) * (-np.cos(hours)[:, None] * south_up - np.sin(hours)[:, None] * east)
        + np.sin(dec) * pole
    )
    s = s[s[:, 2] > np.sin(np.radians(8.0))]
    s = s[np.linspace(0, len(s) - 1, n_frames).round().astype(int)]
    return s @ np.asarray(cam_from_enu).T, np.asarray(cam_from_enu) @ pole
