"""Ground-truth self-consistency of the synthetic renderer (solargonio.synth).

Expected values are computed here independently of the renderer (analytic
geometry, pvlib, brute-force ray marching), never taken from the code under test.
"""

from __future__ import annotations

import csv
import datetime as dt
import math

import numpy as np
import pytest
import tomllib
from solargonio import synth
from solargonio.errors import InputError

Q12 = 1.0 / 4095  # one 12-bit step at saturation 1.0


def _sphere_analytic(h, w, radius):
    """Unit normals and mask of an orthographic sphere centred in an h x w image."""
    v, u = np.mgrid[0:h, 0:w].astype(float)
    x = (u - (w - 1) / 2) / radius
    y = (v - (h - 1) / 2) / radius
    rr = x * x + y * y
    mask = rr < 1
    n = np.stack([x, y, -np.sqrt(np.clip(1 - rr, 0, None))], -1)
    return n, mask


@pytest.mark.parametrize("shape", ["sphere", "cylinder", "plane", "prism", "composite"])
@pytest.mark.parametrize("fov", [None, 45.0])
def test_normals_unit_and_facing_camera(shape, fov):
    s = synth.moving_light_scene(shape, (40, 48), angles_deg=[0.0], noise=0, fov_deg=fov)
    n = s.normals[s.mask]
    assert s.mask.mean() > 0.2
    # unit length to float32 precision
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    # the visible side faces the camera: n . (toward camera) > 0 (ortho: n_z < 0)
    facing = np.einsum("ij,ij->i", n, s.view[s.mask])
    assert np.all(facing > 0)
    if fov is None:
        assert np.all(n[:, 2] < 0)
    assert np.all(np.isnan(s.normals[~s.mask]))
    assert np.all(np.isnan(s.height[~s.mask]))


def test_sphere_normals_and_height_match_analytic():
    h, w = 48, 64
    s = synth.moving_light_scene("sphere", (h, w), angles_deg=[0.0], noise=0)
    radius = 0.42 * min(h, w)  # documented layout of the single sphere
    n_ref, mask_ref = _sphere_analytic(h, w, radius)
    # the silhouette may differ on boundary pixels only
    assert (s.mask != mask_ref).sum() <= 0.02 * mask_ref.sum()
    both = s.mask & mask_ref
    err = np.degrees(np.arccos(np.clip((s.normals[both] * n_ref[both]).sum(1), -1, 1)))
    # float32 normals: acos of a dot product near 1 resolves ~sqrt(2 * 6e-8) rad = 0.02 deg
    assert err.max() < 0.05
    # height toward the camera from the centre plane = radius * (-n_z)
    np.testing.assert_allclose(s.height[both], radius * -n_ref[both][:, 2], atol=1e-3)


def test_lambertian_sphere_image_is_kd_e_cos():
    h, w = 48, 64
    e = 0.7
    angles = [-60.0, -20.0, 0.0, 35.0, 80.0]
    s = synth.moving_light_scene(
        "sphere", (h, w), angles_deg=angles, material="lambertian", irradiance=e, noise=0
    )
    n_ref, mask_ref = _sphere_analytic(h, w, 0.42 * min(h, w))
    m = s.mask & mask_ref
    kd = np.array(synth.MATERIALS["lambertian"].kd)
    for f, a in enumerate(np.radians(angles)):
        light = np.array([np.sin(a), 0.0, -np.cos(a)])
        expected = kd * e * np.clip(n_ref[m] @ light, 0, None)[:, None]
        # 12-bit quantization: error at most half a step (+ float32 rounding)
        np.testing.assert_allclose(s.frames[f][m], expected, atol=0.5 * Q12 + 1e-6)
        np.testing.assert_allclose(s.light_dirs[f], light, atol=1e-6)
    assert not s.specular.any()
    assert not s.ambient.any()


def test_specular_peak_where_normal_is_half_vector():
    h, w = 96, 96
    for a_deg in (-40.0, 30.0):
        s = synth.moving_light_scene(
            "sphere", (h, w), angles_deg=[a_deg], noise=0, material="shiny"
        )
        spec = s.specular[0, ..., 1]
        iy, ix = np.unravel_index(np.argmax(spec), spec.shape)
        a = math.radians(a_deg)
        half = np.array([math.sin(a), 0, -math.cos(a)]) + np.array([0, 0, -1.0])
        half /= np.linalg.norm(half)
        ang = math.degrees(math.acos(np.clip(s.normals[iy, ix] @ half, -1, 1)))
        # the sphere (radius 40 px) spans ~1.5 degrees of normal per pixel here
        assert ang < 2.5, ang
        # specular colour is the illuminant's (white) for a dielectric
        pk = s.specular[0, iy, ix]
        np.testing.assert_allclose(pk / pk.sum(), s.illuminant[0], atol=1e-6)


def _fresnel_rs_rp(cos_i, n=1.5):
    """Unpolarised Fresnel reflectance from the s and p amplitudes (Snell's law)."""
    sin_t = np.sqrt(1 - cos_i**2) / n
    cos_t = np.sqrt(1 - sin_t**2)
    rs = (cos_i - n * cos_t) / (cos_i + n * cos_t)
    rp = (cos_t - n * cos_i) / (cos_t + n * cos_i)
    return 0.5 * (rs**2 + rp**2)


def test_torrance_sparrow_option_adds_fresnel_and_masking():
    kw = dict(angles_deg=[0.0, 70.0, 140.0], noise=0, material="shiny")
    eq = synth.moving_light_scene("sphere", (64, 64), **kw)
    ts = synth.moving_light_scene("sphere", (64, 64), reflectance="torrance_sparrow", **kw)
    np.testing.assert_array_equal(eq.diffuse, ts.diffuse)
    v = np.array([0.0, 0.0, -1.0])
    for f, a in enumerate(np.radians([0.0, 70.0, 140.0])):
        light = np.array([np.sin(a), 0.0, -np.cos(a)])
        h = (light + v) / np.linalg.norm(light + v)
        n = eq.normals[eq.mask].astype(float)
        sel = eq.specular[f][eq.mask][:, 1] > 1e-4
        cos_a, cos_r, cos_i, cos_d = n[sel] @ h, n[sel] @ v, n[sel] @ light, light @ h
        g = np.minimum(1, np.minimum(2 * cos_a * cos_r / cos_d, 2 * cos_a * cos_i / cos_d))
        expected = g * _fresnel_rs_rp(cos_d) / _fresnel_rs_rp(1.0)
        ratio = ts.specular[f][eq.mask][sel][:, 1] / eq.specular[f][eq.mask][sel][:, 1]
        np.testing.assert_allclose(ratio, expected, rtol=1e-4)
    # last frame: theta_d = 70 degrees, Fresnel about 4x its normal-incidence value
    assert ratio.max() > 2.5
    # metals whiten toward grazing (Schlick): chromaticity closer to white than ks_color
    m0 = synth.moving_light_scene(
        "sphere",
        (48, 48),
        angles_deg=[80.0],
        noise=0,
        material="metal",
        reflectance="torrance_sparrow",
    )
    spec = m0.specular[0][m0.mask]
    peak = spec[np.argmax(spec[:, 1])]
    colour = np.array(synth.MATERIALS["metal"].specular_color)
    assert np.ptp(peak / peak.sum()) < np.ptp(colour / colour.sum())


def test_per_frame_irradiance_and_clouds():
    irr = [0.5, 0.8, 0.65]
    s = synth.moving_light_scene(
        "sphere",
        (32, 32),
        angles_deg=[0.0, 0.0, 0.0],
        noise=0,
        irradiance=irr,
        material="lambertian",
    )
    np.testing.assert_allclose(s.irradiance, irr, rtol=1e-6)
    c = s.mask
    np.testing.assert_allclose(s.diffuse[1][c] / 0.8, s.diffuse[0][c] / 0.5, rtol=1e-5, atol=1e-7)
    clear = synth.sun_path_scene(size=(16, 16), n_frames=6, noise=0)
    cloudy = synth.sun_path_scene(size=(16, 16), n_frames=6, noise=0, cloudiness=1.0)
    t = cloudy.irradiance / clear.irradiance
    assert np.all((t >= 0.05 - 1e-6) & (t <= 0.6 + 1e-6))
    assert np.all(cloudy.sky_irradiance > clear.sky_irradiance)
    np.testing.assert_allclose(cloudy.illuminant, clear.illuminant, atol=1e-6)


def _inside_or_crossed(prim, p_prev, p):
    """Brute-force occupancy test of one primitive for march points (independent of synth)."""
    k = prim["kind"]
    if k == "sphere":
        return np.linalg.norm(p - prim["center"], axis=1) < prim["radius"]
    if k == "cylinder":
        q = p - prim["center"]
        along = q @ prim["axis"]
        radial = np.linalg.norm(q - along[:, None] * prim["axis"], axis=1)
        return (radial < prim["radius"]) & (np.abs(along) < prim["half_length"])
    if k == "polytope":
        return np.all(p @ prim["normals"].T < prim["offsets"], axis=1)
    if k == "rect":
        d0 = (p_prev - prim["center"]) @ prim["normal"]
        d1 = (p - prim["center"]) @ prim["normal"]
        q = p - prim["center"]
        inside = (np.abs(q @ prim["u_axis"]) < prim["half_u"]) & (
            np.abs(q @ prim["v_axis"]) < prim["half_v"]
        )
        return (np.sign(d0) != np.sign(d1)) & inside
    raise AssertionError(k)


def _brute_force_cast_shadow(scene, pts, light, step=0.1, length=200.0):
    blocked = np.zeros(len(pts), bool)
    prev = pts + 0.3 * light  # leave the surface
    for t in np.arange(0.3 + step, length, step):
        cur = pts + t * light
        for prim in scene.primitives:
            blocked |= _inside_or_crossed(prim, prev, cur)
        prev = cur
    return blocked


@pytest.mark.parametrize("kind", ["indoor", "outdoor"])
def test_shadow_mask_agrees_with_brute_force_rays(kind):
    rng = np.random.default_rng(5)
    if kind == "indoor":
        s = synth.moving_light_scene(
            "composite", (48, 64), angles_deg=[-65.0, 50.0], noise=0, multicolor=True
        )
    else:
        s = synth.sun_path_scene(size=(48, 64), n_frames=3, noise=0)
    ys, xs = np.nonzero(s.mask)
    pick = rng.choice(len(ys), 250, replace=False)
    ys, xs = ys[pick], xs[pick]
    n_cast = 0
    for f in range(s.n_frames):
        light = s.light_dirs[f].astype(float)
        light /= np.linalg.norm(light)
        n = s.normals[ys, xs].astype(float)
        attached = n @ light <= 0
        pts = s.points[ys, xs].astype(float)
        cast = _brute_force_cast_shadow(s, pts, light)
        expected = attached | cast
        n_cast += int((cast & ~attached).sum())
        # march step 0.1 px: a few grazing rays may disagree
        agree = (s.shadow[f, ys, xs] == expected).mean()
        assert agree >= 0.98, (f, agree)
    assert n_cast >= 10  # the test saw real cast shadows


def test_sun_directions_match_pvlib():
    import pandas as pd
    import pvlib

    lat, lon, alt = -33.9, 18.4, 30.0
    s = synth.sun_path_scene(
        lat,
        lon,
        alt,
        date="2026-12-21",
        n_frames=9,
        size=(16, 16),
        tz="Africa/Johannesburg",
        min_elevation_deg=8.0,
        noise=0,
    )
    assert all(t.tzinfo is not None for t in s.times)
    ref = pvlib.solarposition.get_solarposition(pd.DatetimeIndex(s.times), lat, lon, altitude=alt)
    el = np.degrees(np.arcsin(np.clip(s.sun_enu[:, 2], -1, 1)))
    az = np.degrees(np.arctan2(s.sun_enu[:, 0], s.sun_enu[:, 1])) % 360
    np.testing.assert_allclose(el, ref["apparent_elevation"].to_numpy(), atol=2e-3)
    daz = (az - ref["azimuth"].to_numpy() + 180) % 360 - 180
    assert np.abs(daz).max() < 5e-3
    # first and last frames at the requested minimum elevation, none below
    assert el.min() >= 8.0 - 0.01
    assert abs(el[0] - 8.0) < 0.3 and abs(el[-1] - 8.0) < 0.3
    # camera rotation: orthonormal, forward axis from azimuth/elevation, sun in camera frame
    r = s.camera_from_enu.astype(float)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)
    azc, elc = math.radians(s.camera_azimuth_deg), math.radians(s.camera_elevation_deg)
    fwd = [math.sin(azc) * math.cos(elc), math.cos(azc) * math.cos(elc), math.sin(elc)]
    np.testing.assert_allclose(r[2], fwd, atol=1e-6)
    np.testing.assert_allclose(r[0, 2], 0.0, atol=1e-7)  # no roll: image x horizontal
    np.testing.assert_allclose(s.light_dirs, s.sun_enu @ r.T, atol=1e-6)


def test_camera_matches_solargonio_camera_and_formula():
    s = synth.sun_path_scene(
        size=(20, 30), n_frames=2, fov_deg=60.0, camera_azimuth_deg=200.0,
        camera_elevation_deg=-25.0, camera_roll_deg=7.0, noise=0,
    )  # fmt: skip
    az, el, roll = np.radians([200.0, -25.0, 7.0])
    fwd = np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])
    right0 = np.array([np.cos(az), -np.sin(az), 0.0])
    down0 = np.cross(fwd, right0)
    right = np.cos(roll) * right0 + np.sin(roll) * down0
    np.testing.assert_allclose(s.camera_from_enu[0], right, atol=1e-6)
    np.testing.assert_allclose(s.camera_from_enu[2], fwd, atol=1e-6)
    # per-pixel view vectors: the pinhole of solargonio.camera, reversed (surface -> camera)
    rays = s.camera.view_rays()
    np.testing.assert_allclose(s.view[s.mask], -rays[s.mask], atol=1e-5)
    # the points lie on their pixels' rays
    unit = s.points / np.linalg.norm(s.points, axis=-1, keepdims=True)
    np.testing.assert_allclose(unit[s.mask], rays[s.mask], atol=1e-5)


def test_explicit_times_are_all_rendered():
    tz = dt.timezone(dt.timedelta(hours=-4))
    times = [dt.datetime(2026, 6, 21, h, 0, tzinfo=tz) for h in (3, 7, 12)]  # 3 am: night
    s = synth.sun_path_scene(times=times, size=(16, 16), noise=0)
    assert s.times == times
    el = np.degrees(np.arcsin(s.sun_enu[:, 2]))
    assert el[0] < 0 < el[1] < el[2]
    assert s.irradiance[0] == 0 and not s.diffuse[0].any() and s.irradiance[2] > 0
    assert np.all(np.isfinite(s.illuminant)) and s.illuminant[0, 0] > s.illuminant[2, 0]


def test_every_interval_and_timezone():
    s = synth.sun_path_scene(n_frames=0, every=dt.timedelta(hours=1), size=(8, 8), noise=0)
    gaps = {(b - a) for a, b in zip(s.times[:-1], s.times[1:], strict=True)}
    assert gaps == {dt.timedelta(hours=1)}
    assert s.times[0].utcoffset() == dt.timedelta(hours=-5)  # whole-hour zone of lon -80


def test_airmass_irradiance_ratio_and_reddening():
    atm = synth.atmosphere([15.0, 70.0])
    beam = atm["beam"]
    ratio = beam[0].mean() / beam[1].mean()
    # clear-sky measurements give roughly 0.5 (DESIGN.md, issue 5)
    assert 0.4 <= ratio <= 0.65, ratio
    red_over_blue = beam[:, 0] / beam[:, 2]
    assert red_over_blue[0] > 1.2 * red_over_blue[1]
    # the sky is bluish: more blue than red in its light
    assert atm["sky_iso_h"][1, 2] > 1.3 * atm["sky_iso_h"][1, 0]
    # air mass: Kasten-Young at 15 degrees is about 3.8
    assert abs(atm["airmass"][0] - 3.81) < 0.05


def test_scene_irradiance_follows_elevation():
    s = synth.sun_path_scene(n_frames=11, size=(8, 8), noise=0, min_elevation_deg=12.0)
    el = s.params["sun_elevation_deg"]
    order = np.argsort(el)
    assert np.all(np.diff(s.irradiance[order]) > -1e-6)
    i_lo, i_hi = s.irradiance[order[0]], s.irradiance[order[-1]]
    assert i_lo < 0.75 * i_hi
    # redder when low
    c_lo, c_hi = s.illuminant[order[0]], s.illuminant[order[-1]]
    assert c_lo[0] / c_lo[2] > c_hi[0] / c_hi[2]
    np.testing.assert_allclose(s.illuminant.sum(1), 1.0, atol=1e-6)


def _up_cam(s):
    return s.camera_from_enu.astype(float) @ np.array([0.0, 0.0, 1.0])


def test_sky_light_depends_on_normal():
    """Lambertian sphere, no occluders: in attached shadow, ambient = kd E_sky (1 + n.up) / 2."""
    s = synth.sun_path_scene(
        shape="sphere",
        size=(40, 40),
        n_frames=4,
        material="lambertian",
        ground_bounce=False,
        noise=0,
    )
    up = _up_cam(s)
    for f in range(s.n_frames):
        n = s.normals[s.mask].astype(float)
        dark = n @ s.light_dirs[f] < -0.05  # no direct or circumsolar light
        expected = s.kd[s.mask][dark] * s.sky_irradiance[f] * ((1 + n[dark] @ up) / 2)[:, None]
        np.testing.assert_allclose(s.ambient[f][s.mask][dark], expected, rtol=1e-4, atol=1e-7)
    # and it is not a per-pixel constant: top vs bottom of the sphere differ a lot
    amb = s.ambient[0][s.mask][:, 2] / np.maximum(s.kd[s.mask][:, 2], 1e-6)
    assert amb.max() > 3 * amb.min()


def test_horizon_sky_lights_vertical_faces_more():
    """The "horizon" sky: in attached shadow, ambient = kd E_sky * integral of the sky's shape."""
    kw = dict(shape="sphere", size=(40, 40), n_frames=3, material="lambertian", noise=0,
              ground_bounce=False)  # fmt: skip
    s = synth.sun_path_scene(**kw, sky_model="horizon")
    up = _up_cam(s)
    # independent quadrature of (1 + 1.5 (1 - mu)^4) / (1 + 1.5 / 15) * (n . d) over the open sky
    m = 40000
    i = np.arange(m) + 0.5
    z = 1 - 2 * i / m
    r = np.sqrt(1 - z * z)
    phi = np.pi * (3 - np.sqrt(5)) * i
    d_local = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)  # uniform sphere, z = up
    e = np.cross(up, [1.0, 0, 0])
    e /= np.linalg.norm(e)
    d = d_local @ np.stack([e, np.cross(up, e), up])
    mu = np.clip(d @ up, 0, None)
    shape = (1 + 1.5 * (1 - mu) ** 4) / (1 + 1.5 / 15) * (mu > 0)
    n = s.normals[s.mask].astype(float)
    dark = n @ s.light_dirs[0] < -0.05
    sub = np.flatnonzero(dark)[::7]
    factor = np.array([(shape * np.clip(d @ n[j], 0, None)).sum() * 4 * np.pi / m for j in sub])
    expected = s.kd[s.mask][sub] * s.sky_irradiance[0] * factor[:, None] / np.pi
    # the renderer's 96 sky directions (ratio estimator): measured <= 1.7 % per pixel
    np.testing.assert_allclose(s.ambient[0][s.mask][sub], expected, rtol=0.04)
    # a vertical face gets more than half of a horizontal one's sky light (isotropic: half)
    side = np.abs(n[sub] @ up) < 0.15
    assert side.any() and np.all(factor[side] > 0.55 * np.pi)
    with pytest.raises(InputError, match="sky_model"):
        synth.sun_path_scene(size=(8, 8), n_frames=2, sky_model="perez")


def test_ground_bounce_lights_from_below():
    s = synth.sun_path_scene(
        shape="sphere",
        size=(40, 40),
        n_frames=3,
        material="lambertian",
        sky=False,
        noise=0,
        ground_albedo=0.2,
    )
    up = _up_cam(s)
    for f in range(s.n_frames):
        n = s.normals[s.mask].astype(float)
        dark = n @ s.light_dirs[f] < -0.05
        expected = (
            s.kd[s.mask][dark] * 0.2 * s.ground_irradiance[f] * ((1 - n[dark] @ up) / 2)[:, None]
        )
        np.testing.assert_allclose(s.ambient[f][s.mask][dark], expected, rtol=1e-4, atol=1e-7)


def test_interreflection_matches_brute_force_integral():
    """Light bounced off a sphere onto the ground next to it, against a fine quadrature."""
    kw = dict(shape="sphere", ground=True, size=(48, 64), n_frames=2, noise=0,
              material="lambertian")  # fmt: skip
    on = synth.sun_path_scene(**kw)
    off = synth.sun_path_scene(**kw, interreflection=False)
    sphere = on.primitives[0]
    assert sphere["kind"] == "sphere"
    ground = on.object_id == 1
    pts = on.points[ground].astype(float)
    gap = np.linalg.norm(pts - sphere["center"], axis=1) - sphere["radius"]
    pick = np.argsort(gap)[:8]  # ground pixels closest to the sphere
    p, n = pts[pick], on.normals[ground][pick].astype(float)
    up = _up_cam(on)
    kd_sphere = np.array(synth.MATERIALS["lambertian"].kd)
    albedo_g = np.array([0.22, 0.20, 0.17])
    # fine hemisphere quadrature (independent of the renderer's 192 directions)
    m = 20000
    i = np.arange(m) + 0.5
    z = 1 - i / m  # uniform in solid angle over the hemisphere around +z
    r = np.sqrt(1 - z * z)
    phi = np.pi * (3 - np.sqrt(5)) * i
    local = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)
    for f in range(on.n_frames):
        beam = 3 * on.irradiance[f] * on.illuminant[f]
        l_gnd = albedo_g * on.ground_irradiance[f] / np.pi
        got = (on.ambient[f][ground][pick] - off.ambient[f][ground][pick]) / on.kd[ground][pick]
        want = np.zeros((len(pick), 3))
        scale = np.zeros((len(pick), 3))  # magnitude of the two terms that are differenced
        for j in range(len(pick)):
            t1 = np.cross(n[j], [1.0, 0, 0] if abs(n[j][0]) < 0.9 else [0, 1.0, 0])
            t1 /= np.linalg.norm(t1)
            d = local @ np.stack([t1, np.cross(n[j], t1), n[j]])
            oc = p[j] - sphere["center"]
            b = d @ oc
            disc = b * b - (oc @ oc - sphere["radius"] ** 2)
            hits = (disc > 0) & (-b - np.sqrt(np.clip(disc, 0, None)) > 0)
            q = p[j] + (-b - np.sqrt(np.clip(disc, 0, None)))[:, None] * d
            nq = (q - sphere["center"]) / sphere["radius"]
            nu = nq @ up
            rad = (
                kd_sphere
                * (
                    np.clip(nq @ on.light_dirs[f], 0, None)[:, None] * beam
                    + ((1 + nu) / 2)[:, None] * on.sky_irradiance[f]
                    + ((1 - nu) / 2)[:, None] * np.pi * l_gnd
                )
                / np.pi
            )
            w = (d @ n[j]) * (2 * np.pi / m)
            want[j] = ((rad - l_gnd) * (w * hits)[:, None]).sum(0)
            scale[j] = ((rad + l_gnd) * (w * hits)[:, None]).sum(0)
        assert np.abs(want).mean() > 1e-3  # the sphere really matters here
        # the renderer's 96 bounce directions against 20000: a few % of the terms' size
        err = np.abs(got.mean(0) - want.mean(0))
        assert np.all(err <= 0.05 * scale.mean(0)), (got.mean(0), want.mean(0), scale.mean(0))


def test_noise_std_matches_requested_level():
    # a Lambertian plane under a distant light has one clean value everywhere
    for shot_fraction in (0.0, 0.8, 1.0):
        s = synth.moving_light_scene(
            "plane",
            (64, 64),
            angles_deg=[10.0],
            material="lambertian",
            noise=0.01,
            shot_fraction=shot_fraction,
            irradiance=0.9,
            seed=3,
        )
        vals = s.frames[0][s.mask][:, 1]
        clean = float(s.diffuse[0][s.mask][0, 1])
        assert np.ptp(s.diffuse[0][s.mask][:, 1]) < 1e-6
        expected = 0.01 * math.sqrt((1 - shot_fraction) + shot_fraction * clean / 0.5)
        assert abs(vals.std() / expected - 1) < 0.1, (shot_fraction, vals.std(), expected)
        assert abs(vals.mean() - clean) < 3 * expected / math.sqrt(vals.size) + Q12


def test_saturation_is_clipped_and_flagged():
    s = synth.moving_light_scene(
        "sphere", (48, 48), angles_deg=[0.0, 20.0], irradiance=1.2, noise=0.002, saturation=1.0
    )
    assert s.saturated.any()
    assert s.frames.max() <= 1.0
    clean = s.clean
    # flagged exactly where a band of the noisy signal reached the level: clean well above -> flagged
    assert np.all(s.saturated[(clean > 1.02).any(-1)])
    assert not np.any(s.saturated[(clean < 0.98).all(-1)])
    assert np.all(np.isclose(s.frames[s.saturated].max(-1), 1.0))


def test_srgb_quantization_lattice():
    s = synth.moving_light_scene(
        "sphere", (32, 32), angles_deg=[0.0], bit_depth=8, encoding="srgb", noise=0.003
    )
    codes = synth._srgb_encode(s.frames.astype(float)) * 255
    assert np.abs(codes - np.round(codes)).max() < 1e-3


def test_determinism():
    kw = dict(
        shape="composite",
        size=(32, 40),
        angles_deg=[-30.0, 30.0],
        multicolor=True,
        texture=True,
        noise=0.01,
    )
    a = synth.moving_light_scene(**kw, seed=11)
    b = synth.moving_light_scene(**kw, seed=11)
    c = synth.moving_light_scene(**kw, seed=12)
    assert a.frames.tobytes() == b.frames.tobytes()
    assert a.kd.tobytes() == b.kd.tobytes()
    assert a.frames.tobytes() != c.frames.tobytes()
    assert a.kd.tobytes() != c.kd.tobytes()


def test_components_add_up_to_frames():
    s = synth.sun_path_scene(size=(32, 40), n_frames=5, noise=0, texture=True, auto_exposure=True)
    ok = ~s.saturated
    err = np.abs(s.frames - s.clean)[ok]
    assert err.max() <= 0.5 * Q12 + 1e-6
    assert s.exposure_s is not None and len(set(np.round(s.exposure, 4))) > 1


def test_metal_has_coloured_specular_and_no_diffuse():
    s = synth.moving_light_scene(
        "prism", (32, 48), angles_deg=[0.0, -70.0], material="metal", noise=0
    )
    assert not s.diffuse.any()
    assert s.metal[s.mask].all()
    spec = s.specular[s.specular.sum(-1) > 1e-3]
    colour = np.array(synth.MATERIALS["metal"].specular_color)
    chroma = spec / spec.sum(1, keepdims=True)
    np.testing.assert_allclose(
        chroma, np.broadcast_to(colour / colour.sum(), chroma.shape), atol=1e-5
    )


def test_prism_facets_are_planar_at_given_angles():
    s = synth.moving_light_scene(
        "prism", (32, 64), angles_deg=[0.0], noise=0, prism_facets_deg=(-35.0, 0.0, 30.0)
    )
    n = s.normals[s.mask]
    angles = np.degrees(np.arctan2(n[:, 0], -n[:, 2]))
    found = np.unique(np.round(angles, 3))
    np.testing.assert_allclose(found, [-35.0, 0.0, 30.0], atol=1e-3)


def test_diffuser_widens_specular_lobe():
    def lobe_area(diffuser):
        s = synth.moving_light_scene(
            "sphere", (64, 64), angles_deg=[20.0], noise=0, diffuser=diffuser
        )
        spec = s.specular[0, ..., 1]
        return (spec > 0.5 * spec.max()).sum(), spec.max()

    area0, peak0 = lobe_area(None)
    area1, peak1 = lobe_area((10.0, 5.0))
    assert area1 > 3 * area0 and peak1 < peak0
    # EQ37: the extended source's extent and its Gaussian width
    eps = math.degrees(math.acos(10 / 15))
    sig = synth.diffuser_sigma_deg(10.0, 5.0)
    assert 0.1 * eps < sig < 0.6 * eps


def test_multicolor_and_texture_vary_albedo():
    plain = synth.moving_light_scene("sphere", (40, 40), angles_deg=[0.0], noise=0)
    multi = synth.moving_light_scene("sphere", (40, 40), angles_deg=[0.0], noise=0, multicolor=True)
    tex = synth.moving_light_scene("sphere", (40, 40), angles_deg=[0.0], noise=0, texture=True)
    assert len(np.unique(plain.kd[plain.mask], axis=0)) == 1
    assert len(np.unique(multi.kd[multi.mask], axis=0)) >= 4
    kd_t = tex.kd[tex.mask]
    assert kd_t.std(0).min() > 0.02
    # chromaticities of the patches are not parallel to white (separable)
    chroma = multi.kd[multi.mask] / multi.kd[multi.mask].sum(1, keepdims=True)
    assert np.abs(chroma - 1 / 3).max(1).min() > 0.05


def test_bad_arguments_raise_input_error():
    with pytest.raises(InputError, match="shape"):
        synth.moving_light_scene("teapot")
    with pytest.raises(InputError, match="illuminant"):
        synth.moving_light_scene(illuminant=(1, 0, 1))
    with pytest.raises(InputError, match="date"):
        synth.sun_path_scene(date="tomorrow")
    with pytest.raises(InputError, match="never rises"):
        synth.sun_path_scene(latitude_deg=80.0, date="2026-12-21")
    with pytest.raises(InputError, match="diffuser"):
        synth.diffuser_profile(-1.0, 2.0)


def _read_exr(path):
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        return f.channels()["RGB"].pixels.copy()


@pytest.mark.parametrize("fmt", ["exr", "png", "tiff", "jpg"])
def test_timelapse_folder_round_trip(tmp_path, fmt):
    import imagecodecs
    import tifffile
    from PIL import Image
    from solargonio import io

    s = synth.sun_path_scene(
        size=(24, 32), n_frames=4, fov_deg=50.0, auto_exposure=True, sun_scale=1.1, seed=4
    )
    assert s.saturated.any()  # the round trip must carry clipped samples too
    out = synth.write_timelapse_folder(s, tmp_path / "tl", fmt=fmt)
    ext = {"tiff": "tif"}.get(fmt, fmt)
    files = sorted((out / "frames").iterdir())
    assert [f.name for f in files] == [f"{i:04d}.{ext}" for i in range(4)]
    codes16 = np.round(np.clip(s.frames / s.saturation, 0, 1) * 65535)
    for i, path in enumerate(files):
        if fmt == "exr":
            np.testing.assert_array_equal(_read_exr(path), s.frames[i])
            img = io.read_image(path)  # linear by format; saturationLevel attribute
            np.testing.assert_array_equal(img.pixels, s.frames[i])
            np.testing.assert_array_equal(img.saturated, s.saturated[i])
        elif fmt == "tiff":
            np.testing.assert_array_equal(tifffile.imread(path), codes16[i])
        elif fmt == "png":
            np.testing.assert_array_equal(imagecodecs.png_decode(path.read_bytes()), codes16[i])
            with Image.open(path) as im:
                assert im.info["gamma"] == pytest.approx(1.0)
            img = io.read_image(path)  # "auto": the gAMA 1.0 chunk says linear
            np.testing.assert_allclose(img.pixels, s.frames[i], atol=0.51 / 65535)
            np.testing.assert_array_equal(img.saturated, s.saturated[i])
        else:
            with Image.open(path) as im:
                code = np.asarray(im).astype(float)
            ref = synth._srgb_encode(np.clip(s.frames[i] / s.saturation, 0, 1)) * 255
            # JPEG at quality 95 smooths the noise: a few codes per sample, no bias
            assert np.abs(code - ref).mean() < 3.0
            assert abs((code - ref).mean()) < 0.5
    with open(out / "frames.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["file"] for r in rows] == [f"frames/{i:04d}.{ext}" for i in range(4)]
    assert [dt.datetime.fromisoformat(r["time"]) for r in rows] == s.times
    assert all(("+" in r["time"][10:]) or ("-" in r["time"][10:]) for r in rows)
    np.testing.assert_allclose([float(r["exposure_s"]) for r in rows], s.exposure_s, rtol=1e-6)
    cfg = tomllib.loads((out / "scene.toml").read_text())
    assert cfg["site"] == {"latitude": 40.4406, "longitude": -79.9959, "altitude": 250.0}
    assert cfg["camera"]["fov_deg"] == 50.0
    assert cfg["camera"]["azimuth_deg"] == pytest.approx(s.camera_azimuth_deg)
    assert cfg["camera"]["elevation_deg"] == -20.0
    assert cfg["camera"]["roll_deg"] == 0.0
    assert cfg["input"]["color"] == ("srgb" if fmt == "jpg" else "linear")
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no staging left


def test_timelapse_folder_loads_with_solargonio_timelapse(tmp_path):
    from solargonio.timelapse import load_timelapse

    s = synth.sun_path_scene(
        size=(24, 32), n_frames=5, fov_deg=45.0, auto_exposure=True, min_elevation_deg=12.0
    )
    tl = load_timelapse(synth.write_timelapse_folder(s, tmp_path / "tl", fmt="exr"))
    assert tl.times == s.times and not tl.skipped
    # sun in the camera frame: same ephemeris and camera conventions (0.01 deg)
    a, b = tl.sun_cam.astype(float), s.light_dirs.astype(float)
    ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), (a * b).sum(1)))
    assert ang.max() < 0.01, ang
    np.testing.assert_allclose(tl.camera.camera_from_enu, s.camera_from_enu, atol=1e-6)
    # exposure normalisation: frames / relative exposure, relative to the first frame
    rel = s.exposure / s.exposure[0]
    np.testing.assert_allclose(tl.exposure, rel, rtol=1e-5)
    np.testing.assert_allclose(tl.frames, s.frames / rel[:, None, None, None], rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(tl.saturated, s.saturated)


def test_rig_folder_round_trip(tmp_path):
    from solargonio import io

    s = synth.moving_light_scene(
        "cylinder",
        (24, 32),
        angles_deg=[-40.0, 0.0, 40.0],
        diffuser=(10.0, 5.0),
        illuminant=(1.0, 0.9, 0.8),
    )
    out = synth.write_rig_folder(s, tmp_path / "rig", fmt="exr")
    for i in range(3):
        np.testing.assert_array_equal(_read_exr(out / "frames" / f"{i:04d}.exr"), s.frames[i])
    stack = io.read_stack(out)
    np.testing.assert_array_equal(stack.frames, s.frames)
    cfg = tomllib.loads((out / "rig.toml").read_text())
    assert cfg["light"]["angles_deg"] == [-40.0, 0.0, 40.0]
    np.testing.assert_allclose(cfg["light"]["illuminant"], np.array([1, 0.9, 0.8]) / 2.7, rtol=1e-6)
    assert cfg["camera"]["orthographic"] is True
    assert cfg["diffuser"] == {"radius": 10.0, "distance": 5.0}
    from solargonio.rig import load_rig

    rig = load_rig(out)
    np.testing.assert_array_equal(rig.angles_deg, [-40.0, 0.0, 40.0])
    np.testing.assert_allclose(rig.illuminant, s.illuminant[0], rtol=1e-6)
    assert rig.orthographic and len(rig.frame_files) == 3 and rig.color == "linear"
    assert (rig.diffuser.radius, rig.diffuser.distance) == (10.0, 5.0)
    assert rig.plane == "xz"
    yz = synth.moving_light_scene("sphere", (16, 16), angles_deg=[30.0], light_plane="yz")
    np.testing.assert_allclose(yz.light_dirs[0], [0, 0.5, -math.sqrt(3) / 2], atol=1e-6)
    assert load_rig(synth.write_rig_folder(yz, tmp_path / "yz")).plane == "yz"
    with pytest.raises(InputError, match="sun_path_scene"):
        synth.write_timelapse_folder(s, tmp_path / "x")
    assert not (tmp_path / "x").exists()
