"""Tests of solargonio.sky against scenes built here from first principles (not by sky.py).

The scene: a camera looking straight down (orthographic) at a ground plane with a spherical cap
in the middle, lit by the sun of a real day (pvlib ephemeris) and a uniform sky dome; a box of
ground is in a permanent cast shadow (a wall out of view). Radiance per channel:
``albedo * (E_f * sun_rgb * max(n.s, 0) * lit + sky_rgb * a_f * (1 + n.up)/2)`` plus noise.
"""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

import numpy as np
import pandas as pd
import pvlib
import pytest
from solargonio import sky
from solargonio.errors import InputError

H, W = 48, 64
BOX = (4, 16, 4, 20)  # rows 4..15, cols 4..19: permanent cast shadow
# Camera looking down, image top = north: x_cam = east, y_cam = south, z_cam = down.
CAM_FROM_ENU = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], dtype=np.float64)
UP_CAM = CAM_FROM_ENU @ np.array([0.0, 0.0, 1.0])


def _sun(lat=40.0, day=(2026, 6, 21), n=16):
    t0 = datetime(*day, 5, 0, tzinfo=timezone.utc)
    times = pd.DatetimeIndex([t0 + timedelta(minutes=40 * k) for k in range(40)])
    sp = pvlib.solarposition.get_solarposition(times, lat, 0.0)
    el = sp["apparent_elevation"].to_numpy()
    az = sp["azimuth"].to_numpy()
    keep = np.flatnonzero(el > 12.0)
    keep = keep[np.linspace(0, len(keep) - 1, n).astype(int)]
    el, az = np.radians(el[keep]), np.radians(az[keep])
    enu = np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], axis=1)
    return enu @ CAM_FROM_ENU.T, np.degrees(el)


def _scene(textured=True, sky_on=True, noise=0.002, seed=0):
    rng = np.random.default_rng(seed)
    sun_cam, elev = _sun()
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    cy, cx, r = 28.0, 40.0, 16.0
    d2 = (yy - cy) ** 2 + (xx - cx) ** 2
    normals = np.zeros((H, W, 3))
    normals[..., 2] = -1.0  # ground faces up = toward the camera (-z_cam)
    cap = d2 < (0.95 * r) ** 2
    nz = np.sqrt(np.maximum(r**2 - d2, 0))
    normals[cap, 0] = (xx - cx)[cap] / r
    normals[cap, 1] = (yy - cy)[cap] / r
    normals[cap, 2] = -nz[cap] / r
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    base = np.array([0.55, 0.45, 0.35])
    if textured:
        tex = 0.6 + 0.4 * (np.sin(xx / 3.0) * np.cos(yy / 4.0) > 0)
        albedo = base[None, None] * tex[..., None]
    else:
        albedo = np.broadcast_to(base, (H, W, 3)).copy()
    E = np.sin(np.radians(elev)) ** 0.3  # dimmer low sun
    sun_rgb = np.array([1.0, 0.95, 0.85])
    sky_rgb = np.array([0.10, 0.13, 0.20]) if sky_on else np.zeros(3)
    a = 0.6 + 0.8 * np.sin(np.radians(elev))
    a = a / a.mean()
    cos = np.einsum("fk,hwk->fhw", sun_cam, normals)
    lit = cos > 0
    lit[:, BOX[0] : BOX[1], BOX[2] : BOX[3]] = False
    vs = 0.5 * (1 + normals @ UP_CAM)
    sky_term = albedo * sky_rgb[None, None] * vs[..., None]  # day-mean sky radiance (H, W, 3)
    frames = (
        albedo[None]
        * (E[:, None, None, None] * sun_rgb * np.clip(cos, 0, None)[..., None])
        * lit[..., None]
        + sky_term[None] * a[:, None, None, None]
    )
    frames = frames + rng.normal(0, noise, frames.shape)
    return dict(
        frames=frames.astype(np.float32),
        normals=normals.astype(np.float32),
        albedo=albedo.astype(np.float32),
        sun_cam=sun_cam.astype(np.float32),
        E=E,
        a=a,
        sky_term=sky_term.astype(np.float32),
        shadow=~lit,
        attached=cos <= 0,
    )


def test_find_shadow_region_finds_the_permanent_shadow():
    s = _scene(textured=False)
    reg = sky.find_shadow_region(s["frames"])
    assert reg is not None
    truth = np.zeros((H, W), bool)
    truth[BOX[0] : BOX[1], BOX[2] : BOX[3]] = True
    inter = (reg.mask & truth).sum()
    # Opening trims one-pixel rims: >= 60 % of the box and nothing outside it.
    assert inter >= 0.6 * truth.sum()
    assert (reg.mask & ~truth).sum() == 0
    assert reg.dynamic < 2.0  # the sky's own variation, a_max / a_median ~ 1.3


def test_constant_sky_is_the_regions_mean_colour():
    s = _scene(textured=False)
    c = sky.constant_sky(s["frames"], region=BOX)
    truth = s["sky_term"][BOX[0] : BOX[1], BOX[2] : BOX[3]].reshape(-1, 3).mean(axis=0)
    # Noise 0.002 over 192 px x 16 frames: mean is exact to ~1e-4; 2 % allows for nothing else.
    np.testing.assert_allclose(c.rgb, truth, rtol=0.02)
    np.testing.assert_allclose(c.profile[:, 1], s["a"], rtol=0.03)


def test_constant_sky_rejects_bad_regions():
    s = _scene()
    with pytest.raises(InputError):
        sky.constant_sky(s["frames"], region=(10, 5, 0, 4))
    with pytest.raises(InputError):
        sky.constant_sky(s["frames"], region=np.zeros((H, W), bool))


def test_shadow_frames_attached_from_true_normals():
    s = _scene()
    sh = sky.shadow_frames(s["normals"], s["sun_cam"], attached_margin_deg=3.0)
    cos = np.einsum("fk,hwk->fhw", s["sun_cam"], s["normals"])
    np.testing.assert_array_equal(sh, cos < -np.sin(np.radians(3.0)))
    # With the frames and true albedo, the permanent cast shadow is found too.
    # Luminance albedo of the sun-diffuse term (sun colour included), as a normal fit gives it.
    alb_l = (s["albedo"] * np.array([1.0, 0.95, 0.85])) @ np.array([0.2126, 0.7152, 0.0722])
    # The sky still in the frames is the region's constant (as the pipeline has it first).
    const = sky.constant_sky(s["frames"], region=BOX)
    sky_lum = float(const.rgb @ np.array([0.2126, 0.7152, 0.0722]))
    sh2 = sky.shadow_frames(
        s["normals"],
        s["sun_cam"],
        frames=s["frames"],
        albedo=alb_l,
        irradiance=s["E"],
        sky_luminance=sky_lum,
    )
    box = sh2[:, BOX[0] : BOX[1], BOX[2] : BOX[3]]
    cos_box = cos[:, BOX[0] : BOX[1], BOX[2] : BOX[3]]
    assert box[cos_box >= 0.2].all()
    # No false cast shadows on the lit, unshadowed ground (cos >= 0.2 there is clearly lit).
    lit_ground = ~s["shadow"] & (cos >= 0.2)
    assert (sh2 & lit_ground).sum() <= 0.002 * lit_ground.sum()


def test_per_pixel_sky_recovers_albedo_visibility_and_profile():
    s = _scene(textured=True)
    pp = sky.fit_per_pixel_sky(s["frames"], s["shadow"], min_frames=3)
    own = np.isfinite(pp.albedo_visibility[..., 0])
    assert own[BOX[0] : BOX[1], BOX[2] : BOX[3]].all()
    err = np.abs(pp.albedo_visibility[own] - s["sky_term"][own]) / s["sky_term"][own]
    # Noise 0.002 on a sky term ~0.02-0.1 averaged over >= 3 frames: median error < 5 %.
    assert np.median(err) < 0.05
    np.testing.assert_allclose(pp.profile[:, 2], s["a"], rtol=0.04)


@pytest.mark.parametrize(
    "textured,sky_on,expected",
    [
        (False, False, {"none"}),
        (True, True, {"normal-model", "per-pixel"}),
    ],
)
def test_estimate_sky_chooses_the_model_the_scene_needs(textured, sky_on, expected):
    s = _scene(textured=textured, sky_on=sky_on)
    est = sky.estimate_sky(
        s["frames"],
        shadow=s["shadow"],
        normals=s["normals"],
        albedo=s["albedo"],
    )
    assert est.model in expected, (est.model, est.scores)
    if sky_on:
        # The chosen term must match the truth on the object, not just fit the shadows.
        rel = np.abs(est.term - s["sky_term"]) / s["sky_term"]
        assert np.nanmedian(rel) < 0.06, est.scores
        assert est.scores["constant"] > 1.2 * est.scores[est.model]


def test_estimate_sky_constant_on_uniform_flat_scene():
    # A uniform flat ground: every pixel's sky is the region's, the constant is enough.
    s = _scene(textured=False)
    flat = s["normals"].copy()
    flat[...] = (0, 0, -1)
    F = s["frames"].shape[0]
    albedo = s["albedo"]
    sky_rgb = np.array([0.10, 0.13, 0.20])
    cos = np.einsum("fk,hwk->fhw", s["sun_cam"], flat)
    lit = np.ones((F, H, W), bool)
    lit[:, BOX[0] : BOX[1], BOX[2] : BOX[3]] = False
    lit[:, 30:40, 40:60] = np.arange(F)[:, None, None] % 3 == 0  # a moving cast shadow
    frames = (
        albedo[None] * (s["E"][:, None, None, None] * cos[..., None] * lit[..., None])
        + (albedo * sky_rgb)[None] * s["a"][:, None, None, None]
    )
    frames += np.random.default_rng(3).normal(0, 0.002, frames.shape)
    est = sky.estimate_sky(frames.astype(np.float32), shadow=~lit, normals=flat, albedo=albedo)
    assert est.model == "constant", est.scores
    np.testing.assert_allclose(est.term[0, 0], albedo[0, 0] * sky_rgb, rtol=0.03)


def test_subtract_removes_the_sky():
    s = _scene(textured=True)
    est = sky.estimate_sky(
        s["frames"], shadow=s["shadow"], normals=s["normals"], albedo=s["albedo"]
    )
    clean = est.subtract(s["frames"])
    # In shadow only the sky was there: what is left is noise (0.002) plus fit error.
    left = clean[s["shadow"]]
    assert np.sqrt(np.mean(left**2)) < 0.006


def test_pixels_without_a_normal_take_the_nearest_term_when_the_constant_is_poor():
    # A band of the cap's flank has no first normal. The shadow box's constant is ground under
    # the full sky dome (visibility 1) while the flank sees half of it: the constant is ~94 %
    # off there and its held-out RMS is >10x the normal model's, so the nearest pixel with a
    # term of its own is used instead.
    s = _scene(textured=True)
    normals = s["normals"].copy()
    yy, xx = np.mgrid[0:H, 0:W]
    d = np.hypot(yy - 28.0, xx - 40.0)
    hole = (d > 10) & (d < 14) & (xx > 44)
    normals[hole] = np.nan
    est = sky.estimate_sky(s["frames"], shadow=s["shadow"], normals=normals, albedo=s["albedo"])
    assert est.scores["constant"] > 3.0 * est.scores[est.model], est.scores
    assert (est.source[hole] == sky.SOURCE_NEAREST).all()
    assert est.summary()["pixels_by_source"]["nearest_pixel"] == int(hole.sum())
    rel = np.abs(est.term[hole] - s["sky_term"][hole]) / s["sky_term"][hole]
    # The neighbour's texture cell (3-4 px checker) differs from the pixel's at some band
    # pixels (band 4 px wide, nearest neighbour <= 2 px away): median within 15 % (measured
    # 6 %; the constant gives 94 %).
    assert np.median(rel) < 0.15


def test_normal_sky_model_recovers_known_coefficients_despite_outliers():
    # Shadow samples built here from an order-1 irradiance I_c(n) = g0 + g . n per channel,
    # varying over the day as a known profile, times each pixel's albedo; 3 % of the samples
    # are lit samples mis-detected as shadow (+0.5). The robust fit must return the
    # coefficients; noise 1e-4 on ~1200 samples per frame gives errors ~1e-5.
    rng = np.random.default_rng(3)
    F, h, w = 6, 40, 50
    n = rng.normal(size=(h, w, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    alb = rng.uniform(0.2, 0.8, size=(h, w, 3))
    g = np.array(
        [[0.30, 0.32, 0.36], [0.05, 0.04, 0.03], [-0.02, -0.01, 0.0], [-0.10, -0.12, -0.15]]
    )
    profile = np.linspace(0.6, 1.4, F)[:, None] * np.ones(3)
    truth = profile[:, None, :] * g[None]  # (F, 4, 3)
    basis = np.concatenate([np.ones((h, w, 1)), n], axis=-1)  # [1, x, y, z]
    frames = np.einsum("hwk,fkc->fhwc", basis, truth) * alb[None]
    frames += rng.normal(scale=1e-4, size=frames.shape)
    shadow = rng.random((F, h, w)) < 0.6
    frames[shadow & (rng.random((F, h, w)) < 0.03)] += 0.5
    m = sky.fit_normal_sky_model(
        frames.astype(np.float32), shadow, n.astype(np.float32), alb, order=1, profile=profile
    )
    assert m.order == 1 and m.coeffs.shape == (F, 4, 3)
    np.testing.assert_allclose(m.coeffs, truth, atol=2e-4)
    # The residual scale is the noise (1e-4), not the outliers.
    assert m.residual_rms < 3e-4


def test_frame_term_at_matches_frame_term_on_its_pixels():
    """`SkyEstimate.frame_term_at` (the sky at a subset of pixels, for per-pixel passes over the
    frames) must give `frame_term`'s values there, for every source of the term (constant, own
    shadow frames, the normal model with its per-pixel scale)."""
    rng = np.random.default_rng(4)
    F, H, W = 5, 6, 7
    normals = rng.normal(size=(H, W, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    normals[0, 0] = np.nan  # unknown normal: the model gives 0 there
    model = sky.NormalSkyModel(
        coeffs=rng.uniform(0.0, 0.1, (F, 4, 3)).astype(np.float32), order=1, residual_rms=0.0
    )
    source = rng.integers(0, 4, (H, W)).astype(np.uint8)
    est = sky.SkyEstimate(
        model="per-pixel",
        profile=rng.uniform(0.5, 1.5, (F, 3)).astype(np.float32),
        term=rng.uniform(0.0, 0.1, (H, W, 3)).astype(np.float32),
        source=source,
        normal_model=model,
        scale=rng.uniform(0.5, 2.0, (H, W)).astype(np.float32),
    )
    est.term[1, 1] = np.nan
    est._normals = normals
    est._albedo = rng.uniform(0.1, 0.9, (H, W, 3)).astype(np.float32)
    idx = np.flatnonzero(rng.random(H * W) < 0.6)
    at = est.frame_term_at(idx)
    rows = np.flatnonzero(rng.random(idx.size) < 0.5)  # a frame's shadow samples, say
    for f in range(F):
        want = est.frame_term(f).reshape(-1, 3)[idx]
        np.testing.assert_allclose(at(f), want, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(at(f, rows), want[rows], rtol=1e-6, atol=1e-9)


def test_noise_sigma_is_the_numpy_version_bitwise():
    # `_noise_sigma`'s medians run in Rust; the result must be the NumPy version's to the bit
    # (float32 medians of the horizontal differences, the mean of the two middle values for
    # an even count): scenes with texture and noise, odd and even difference counts, masks,
    # NaN and saturated samples, a mask with no horizontal pair.
    from solargonio.sky import _noise_sigma, _noise_sigma_numpy

    rng = np.random.default_rng(8)
    for F, H, W in ((24, 40, 57), (3, 33, 40), (2, 5, 2)):
        frames = (
            rng.uniform(0.0, 1.0, (F, H, W, 3)) * rng.uniform(0.5, 1.5, (1, H, W, 1))
            + rng.normal(0.0, 0.01, (F, H, W, 3))
        ).astype(np.float32)
        frames[:, 1, 1] = np.nan
        frames[0, 1, :] = 1.0  # a clipped row: ties
        for mask in (np.ones((H, W), bool), rng.uniform(size=(H, W)) < 0.6):
            want = _noise_sigma_numpy(frames, mask)
            got = _noise_sigma(frames, mask)
            assert got == want and want > 0.0, (F, H, W, got, want)
    lonely = np.zeros((6, 6), bool)
    lonely[::2, ::2] = True  # no two horizontal neighbours
    frames = rng.uniform(0.0, 1.0, (4, 6, 6, 3)).astype(np.float32)
    assert _noise_sigma(frames, lonely) == _noise_sigma_numpy(frames, lonely) == 0


def test_norm3_is_numpys_row_norm_bitwise():
    # `sky._norm3` replaces np.linalg.norm(x, axis=-1) on (N, 3) float32 rows: the same bits
    # (the other association of the three squares differs in ~10 % of rows, so this can fail).
    from solargonio.sky import _norm3

    rng = np.random.default_rng(2)
    x = (rng.normal(size=(200_000, 3)) * rng.uniform(0, 10, (200_000, 1))).astype(np.float32)
    x[:5] = [[np.nan, 1, 2], [np.inf, 0, 0], [0, 0, 0], [-0.0, 1e-30, 3e18], [1, 1, 1]]
    want = np.linalg.norm(x, axis=-1)
    got = _norm3(x)
    assert got.dtype == want.dtype
    assert np.array_equal(got, want, equal_nan=True)
