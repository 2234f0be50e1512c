"""Geodesy (solargonio.geo) and cameras (solargonio.camera): hand-checked look-ats,
projection round trips, and the sun's projection against a rendered sky and mirror."""

from __future__ import annotations

import numpy as np
import pytest
from geographiclib.constants import Constants
from solargonio.camera import (
    Camera,
    azimuth_elevation_roll_from_rotation,
    rotation_from_azimuth_elevation_roll,
)
from solargonio.errors import InputError
from solargonio.geo import enu_offset, geodesic_distance, look_at
from solargonio.sun import sun_vectors_enu

A = Constants.WGS84_a


# ----------------------------------------------------------------------------- geo


def test_look_at_along_the_equator_hand_checked():
    # The equator is a circle of radius a. From (0, 0, 0) to (0, 1 deg, h):
    # azimuth 90 (due east), back azimuth 270; geodesic length a * pi / 180;
    # chord from (a, 0) to ((a+h) cos t, (a+h) sin t) in the equatorial plane,
    # with "up" along x and "east" along y at the observer, so
    # elevation = atan2((a+h) cos t - a, (a+h) sin t): -0.5 deg exactly for h = 0.
    t = np.radians(1.0)
    for h in (0.0, 1000.0, 25000.0):
        la = look_at((0.0, 0.0, 0.0), (0.0, 1.0, h))
        assert abs(la.azimuth_deg - 90.0) < 1e-9
        assert abs(la.back_azimuth_deg - 270.0) < 1e-9
        assert abs(la.surface_distance_m - A * t) < 1e-6
        up, east = (A + h) * np.cos(t) - A, (A + h) * np.sin(t)
        assert abs(la.elevation_deg - np.degrees(np.arctan2(up, east))) < 1e-9
        assert abs(la.slant_distance_m - np.hypot(up, east)) < 1e-6
    assert abs(look_at((0, 0, 0), (0, 1, 0)).elevation_deg - -0.5) < 1e-9


def test_look_at_short_range_curvature_and_refraction():
    # 10 km due north at equal altitude: the target drops s^2/(2R) ~ 7.8 m below the
    # horizontal, i.e. the elevation is about -s/(2R) = -0.045 deg. Refraction
    # k = 0.13 lifts the apparent line by k s / (2R).
    obs = (45.0, 7.0, 300.0)
    la = look_at(obs, (45.0 + 10000.0 / 111132.0, 7.0, 300.0))
    r_mean = A * (3 - Constants.WGS84_f) / 3
    s = la.surface_distance_m
    assert abs(s - 10000.0) < 15.0  # 1 deg of latitude ~ 111.13 km at 45 N
    assert abs(la.azimuth_deg) < 1e-9 or abs(la.azimuth_deg - 360) < 1e-9
    # The meridian radius at 45 N differs from R by 0.3%, so compare to 1%.
    assert abs(la.elevation_deg - -np.degrees(s / (2 * r_mean))) < 0.01 * np.degrees(
        s / (2 * r_mean)
    )
    lr = look_at(obs, (45.0 + 10000.0 / 111132.0, 7.0, 300.0), refraction_coefficient=0.13)
    assert abs((lr.elevation_deg - la.elevation_deg) - np.degrees(0.13 * s / (2 * r_mean))) < 1e-12
    # The geodesic azimuth agrees with the chord's ENU azimuth (normal section).
    la = look_at((40.44, -79.99, 250.0), (40.47, -79.95, 400.0))
    chord_az = np.degrees(np.arctan2(la.enu[0], la.enu[1])) % 360
    assert abs(la.azimuth_deg - chord_az) < 1e-4
    assert abs(geodesic_distance((40.44, -79.99), (40.47, -79.95)) - la.surface_distance_m) < 1e-6
    with pytest.raises(InputError, match="coincides"):
        look_at((1.0, 2.0, 3.0), (1.0, 2.0, 3.0))


def test_enu_offset_straight_up():
    e = enu_offset((12.0, 34.0, 0.0), (12.0, 34.0, 500.0))
    assert np.allclose(e, [0.0, 0.0, 500.0], atol=1e-6)


# ----------------------------------------------------------------------------- rotations


def test_rotation_axes_hand_checked():
    r = rotation_from_azimuth_elevation_roll(0.0, 0.0, 0.0)  # facing north
    assert np.allclose(r, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-15)
    r = rotation_from_azimuth_elevation_roll(90.0, 0.0, 0.0)  # facing east: right is south
    assert np.allclose(r, [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=1e-15)
    r = rotation_from_azimuth_elevation_roll(180.0, -90.0, 0.0)  # looking straight down
    assert np.allclose(r[2], [0, 0, -1], atol=1e-15)
    # Positive roll: clockwise from behind, so the camera's right axis dips.
    r = rotation_from_azimuth_elevation_roll(0.0, 0.0, 10.0)
    assert np.allclose(r[0], [np.cos(np.radians(10)), 0, -np.sin(np.radians(10))], atol=1e-15)


def test_rotation_round_trip_and_orthonormal():
    rng = np.random.default_rng(0)
    for _ in range(50):
        az, el, roll = rng.uniform(0, 360), rng.uniform(-89, 89), rng.uniform(-179, 179)
        r = rotation_from_azimuth_elevation_roll(az, el, roll)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-12) and np.linalg.det(r) > 0
        az2, el2, roll2 = azimuth_elevation_roll_from_rotation(r)
        assert abs((az2 - az + 180) % 360 - 180) < 1e-9
        assert abs(el2 - el) < 1e-9 and abs((roll2 - roll + 180) % 360 - 180) < 1e-9


# ----------------------------------------------------------------------------- camera


def test_pinhole_from_fov_and_rays():
    cam = Camera.pinhole(64, 48, fov_deg=90.0)
    assert abs(cam.fx - 32.0) < 1e-12 and cam.fy == cam.fx
    assert (cam.cx, cam.cy) == (31.5, 23.5)
    # The left and right image edges (u = -0.5, W - 0.5) are 45 deg off axis.
    rays = cam.pixel_rays([-0.5, 63.5], [23.5, 23.5])
    assert np.allclose(np.degrees(np.arccos(rays[:, 2])), 45.0, atol=1e-12)
    vr = cam.view_rays()
    assert vr.shape == (48, 64, 3) and vr.dtype == np.float32 and vr.flags.c_contiguous
    assert np.allclose(np.linalg.norm(vr, axis=-1), 1.0, atol=1e-6)
    # Rays point down-right in the bottom-right corner (OpenCV: x right, y down).
    assert vr[-1, -1, 0] > 0 and vr[-1, -1, 1] > 0
    assert abs(cam.horizontal_fov_deg - 90.0) < 1e-12
    cam2 = Camera.pinhole(64, 48, fx=50.0, fy=52.0, cx=30.0, cy=20.0)
    assert np.allclose(cam2.pixel_rays(30.0, 20.0), [0, 0, 1])
    with pytest.raises(InputError, match="fov_deg"):
        Camera.pinhole(64, 48, fov_deg=190.0)
    with pytest.raises(InputError):
        Camera.pinhole(64, 48)


def test_project_and_back_project_agree():
    rng = np.random.default_rng(5)
    cam = Camera.pinhole(128, 96, fx=110.0, fy=108.0, cx=60.3, cy=50.1).oriented(37.0, -12.0, 4.0)
    pts = rng.uniform([-5, -4, 1], [5, 4, 30], size=(200, 3))
    uv = cam.project_points(pts)
    rays = cam.pixel_rays(uv[:, 0], uv[:, 1])
    unit = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    assert np.max(np.linalg.norm(rays - unit, axis=1)) < 1e-12
    # Directions through ENU: project_direction of a ray's ENU direction gives its pixel.
    d_enu = cam.camera_to_enu(rays)
    assert np.allclose(cam.project_direction(d_enu), uv, atol=1e-9)
    # A direction behind the camera has no image.
    assert np.all(np.isnan(cam.project_direction(-d_enu[:3])))
    ortho = Camera.orthographic(64, 48, pixel_size=0.01)
    assert np.allclose(ortho.view_rays(), [0, 0, 1])
    assert np.all(np.isnan(ortho.project_direction([0.0, 1.0, 0.0])))
    assert np.allclose(ortho.project_points([[0.1, -0.05, 3.0]]), [[31.5 + 10, 23.5 - 5]])


def test_look_at_camera_axis_points_at_target():
    # Camera at 40.44 N 79.99 W, 250 m, aimed at a mast 3.2 km away and 180 m higher.
    site, target = (40.44, -79.99, 250.0), (40.465, -79.975, 430.0)
    cam = Camera.pinhole(64, 48, fov_deg=40.0).looking_at(site, target, roll_deg=0.0)
    axis = cam.camera_to_enu([0.0, 0.0, 1.0])
    enu = enu_offset(site, target)
    angle = np.degrees(np.arccos(axis @ enu / np.linalg.norm(enu)))
    assert angle < 1e-4
    # ... so the target's direction projects onto the principal point.
    assert np.allclose(cam.project_direction(enu), [cam.cx, cam.cy], atol=1e-3)


def test_from_config_contract():
    cam = Camera.from_config({"fov_deg": 40.0, "azimuth_deg": 10.0, "elevation_deg": -4.1}, 64, 48)
    az, el, roll = cam.orientation_deg
    assert abs(az - 10) < 1e-9 and abs(el + 4.1) < 1e-9 and abs(roll) < 1e-9
    cam = Camera.from_config(
        {"orthographic": True, "pixel_size": 0.002, "azimuth_deg": 0.0, "elevation_deg": -90.0},
        64, 48,
    )  # fmt: skip
    assert cam.model == "orthographic" and cam.pixel_size == 0.002
    cam = Camera.from_config(
        {"fx": 80.0, "look_at": {"latitude": 40.45, "longitude": -79.99, "altitude": 250.0}},
        64, 48, site=(40.44, -79.99, 250.0),
    )  # fmt: skip
    assert abs(cam.orientation_deg[0]) < 1e-6 or abs(cam.orientation_deg[0] - 360) < 1e-6
    with pytest.raises(InputError, match=r"scene.toml: \[camera\] missing elevation_deg"):
        Camera.from_config({"fov_deg": 40.0, "azimuth_deg": 10.0}, 64, 48)
    with pytest.raises(InputError, match="unknown key"):
        Camera.from_config({"fov": 40.0, "azimuth_deg": 1.0, "elevation_deg": 0.0}, 64, 48)
    with pytest.raises(InputError, match="look_at needs"):
        Camera.from_config({"fov_deg": 40.0, "look_at": {"latitude": 1, "longitude": 2}}, 64, 48)
    with pytest.raises(InputError, match="must be a number"):
        Camera.from_config({"fov_deg": "wide", "azimuth_deg": 1.0, "elevation_deg": 0.0}, 64, 48)


# ----------------------------------------------------------------------------- rendered check


def _render_sky_and_mirror(width, height, fx, az, el, roll, sun_enu, rng):
    """Independent render: each pixel's ray in ENU from the stated convention
    (forward = optical axis; right and down from azimuth/elevation/roll by
    hand trigonometry), the sun as a Gaussian glow of 1.2 deg in the sky, and a
    flat mirror (still water) below the horizon reflecting it. 12-bit noisy
    sensor with a dim sky gradient."""
    a, e, r = np.radians([az, el, roll])
    fwd = np.array([np.sin(a) * np.cos(e), np.cos(a) * np.cos(e), np.sin(e)])
    right0 = np.array([np.cos(a), -np.sin(a), 0.0])
    up0 = np.array([-np.sin(a) * np.sin(e), -np.cos(a) * np.sin(e), np.cos(e)])  # image up
    right = np.cos(r) * right0 - np.sin(r) * up0
    down = -(np.sin(r) * right0 + np.cos(r) * up0)
    cx, cy = (width - 1) / 2, (height - 1) / 2
    vv, uu = np.mgrid[0:height, 0:width].astype(float)
    rays = fwd + ((uu - cx) / fx)[..., None] * right + ((vv - cy) / fx)[..., None] * down
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    sigma = np.radians(1.2)
    sky = 0.1 + 0.05 * rays[..., 2]
    glow = np.exp(-(np.arccos(np.clip(rays @ sun_enu, -1, 1)) ** 2) / (2 * sigma**2))
    mirrored = rays * np.array([1.0, 1.0, -1.0])
    glint = 0.8 * np.exp(-(np.arccos(np.clip(mirrored @ sun_enu, -1, 1)) ** 2) / (2 * sigma**2))
    img = np.where(rays[..., 2] > 0, sky + glow, 0.05 + glint)
    img = img + rng.normal(0, 0.003, img.shape)
    return np.round(np.clip(img, 0, 1) * 4095) / 4095, rays


def _centroid(img, region):
    w = np.where(region, img, 0.0)
    w = np.clip(w - 0.5 * w.max(), 0, None)
    vv, uu = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    return np.array([(w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()])


def test_sun_projection_matches_rendered_sun_and_mirror_glint():
    rng = np.random.default_rng(8)
    width, height, fx = 128, 96, 120.0
    az, el, roll = 200.0, 1.0, 6.0
    cam = Camera.pinhole(width, height, fx=fx).oriented(az, el, roll)
    sun = sun_vectors_enu([212.0], [9.0])[0]
    img, rays = _render_sky_and_mirror(width, height, fx, az, el, roll, sun, rng)
    # The camera's own rays agree with the independent ones.
    assert np.max(np.abs(cam.view_rays("enu") - rays)) < 1e-6
    sky = rays[..., 2] > 0
    uv_sun = cam.project_direction(sun)
    uv_glint = cam.project_direction(sun * np.array([1.0, 1.0, -1.0]))  # specular mirror direction
    assert cam.in_image(uv_sun) and cam.in_image(uv_glint)
    # Centroids of symmetric glows sit within ~0.1 px of the true image points
    # (perspective stretches the glow slightly; 12-bit noise adds ~0.02 px).
    assert np.linalg.norm(_centroid(img, sky) - uv_sun) < 0.15
    assert np.linalg.norm(_centroid(img, ~sky) - uv_glint) < 0.15


def test_lens_distortion_hand_checked_and_round_trip():
    # OpenCV model by hand at x = 0.3, y = -0.2 (r^2 = 0.13), k1 = -0.2, p1 = 0.01:
    # radial = 1 - 0.2 * 0.13 = 0.974; x'' = 0.3 * 0.974 + 2 * 0.01 * 0.3 * -0.2 = 0.2910,
    # y'' = -0.2 * 0.974 + 0.01 * (0.13 + 2 * 0.04) = -0.1927.
    cam = Camera.pinhole(128, 96, fx=100.0, fy=100.0, cx=64.0, cy=48.0,
                         distortion=(-0.2, 0.0, 0.01, 0.0))  # fmt: skip
    uv = cam.project_points([[0.3, -0.2, 1.0]])[0]
    assert np.allclose(uv, [64.0 + 100 * 0.2910, 48.0 - 100 * 0.1927], atol=1e-9)
    # Typical wide-angle coefficients: project and back-project agree over the frame.
    cam = Camera.pinhole(128, 96, fx=90.0, distortion=(-0.28, 0.09, 0.001, -0.0005, -0.01))
    cam = cam.oriented(10.0, 5.0, 2.0)
    vv, uu = np.mgrid[0:96:7, 0:128:7].astype(float)
    rays = cam.pixel_rays(uu, vv)
    assert np.all(np.isfinite(rays))
    back = cam.project_points(rays)
    assert np.max(np.abs(back - np.stack([uu, vv], -1))) < 1e-6
    assert np.allclose(cam.project_direction(cam.camera_to_enu(rays)), np.stack([uu, vv], -1),
                       atol=1e-6)  # fmt: skip
    # Distortion bends edge rays: the corner ray differs from the undistorted one.
    plain = Camera.pinhole(128, 96, fx=90.0)
    assert np.degrees(np.arccos(cam.pixel_rays(0, 0) @ plain.pixel_rays(0, 0))) > 1.0
    cam = Camera.from_config({"fx": 90.0, "distortion": [-0.28, 0.09, 0.001, -0.0005],
                              "azimuth_deg": 0.0, "elevation_deg": 0.0}, 128, 96)  # fmt: skip
    assert cam.distortion == (-0.28, 0.09, 0.001, -0.0005)
    with pytest.raises(InputError, match="distortion"):
        Camera.pinhole(128, 96, fx=90.0, distortion=(0.1, 0.2))
    with pytest.raises(InputError, match="distortion must be"):
        Camera.from_config({"fx": 90.0, "distortion": "barrel", "azimuth_deg": 0.0,
                            "elevation_deg": 0.0}, 128, 96)  # fmt: skip
