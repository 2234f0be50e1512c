"""The level ground's own sky (issue 5, automatic mask): `outdoor._level_ground` and friends.

An automatic mask takes in the ground the objects stand on. A level Lambertian surface is
recognised from its own sequence with the camera's known up (`_level_fit`), its sky is read
off its lit frames, and it takes that sky where it explains its held-out frames better than
the shared model (`_ground_sky_choice`). Measured on the Mitsuba renders (bench/pbr/RESULTS.md):
the ground's normals 13-15 deg -> 4-6 deg.
"""

from __future__ import annotations

import numpy as np
import pytest
from solargonio import outdoor, sky

LUMA = np.array([0.2126, 0.7152, 0.0722])
UP = np.array([0.0, -1.0, 0.0])  # camera looking horizontally: up is -y (OpenCV y down)


def _sun_path(n_frames: int = 16) -> np.ndarray:
    """A solstice-like day in the camera frame: elevation 10 -> 70 -> 10 deg, azimuth sweeping
    120 deg behind-left to behind-right of the camera (the sun in front of the surfaces)."""
    t = np.linspace(0.0, 1.0, n_frames)
    el = np.radians(10.0 + 60.0 * np.sin(np.pi * t))
    az = np.radians(-60.0 + 120.0 * t)
    horiz_right = np.array([1.0, 0.0, 0.0])
    horiz_back = np.array([0.0, 0.0, -1.0])  # toward the camera
    s = (
        np.cos(el)[:, None] * (np.sin(az)[:, None] * horiz_right + np.cos(az)[:, None] * horiz_back)
        + np.sin(el)[:, None] * UP
    )
    return s / np.linalg.norm(s, axis=1, keepdims=True)


def _tilted(n: np.ndarray, deg: float, axis: np.ndarray) -> np.ndarray:
    """``n`` turned by ``deg`` about ``axis`` (Rodrigues)."""
    a = np.radians(deg)
    k = axis / np.linalg.norm(axis)
    return n * np.cos(a) + np.cross(k, n) * np.sin(a) + k * (k @ n) * (1 - np.cos(a))


def test_level_fit_recovers_a_level_surface_and_rejects_a_tilted_one():
    """Per pixel ``I_f = a E_f max(0, u.s_f) + b E_f k_f``, cast-shadow frames dropped: on a
    level surface a and b come back within 2 % (noise 0.002 on a signal of ~0.2) and the
    relative residual is below the detector's 5 %; a plane tilted 20 deg east-west (the curve's
    shape changes) or 35 deg in any direction is above it."""
    rng = np.random.default_rng(0)
    sun = _sun_path()
    F = len(sun)
    E = 0.6 + 0.5 * np.sin(np.linspace(0.2, np.pi - 0.2, F))
    k = np.full(F, 0.15)
    g, d = E * np.clip(sun @ UP, 0, None), E * k
    a_true, b_true = 0.25, 0.5  # sky / sun on the level plane: b k / a = 0.3
    level = a_true * g + b_true * d
    shadowed = level.copy()
    shadowed[5:8] = 0.4 * b_true * d[5:8]  # an object's cast shadow over three frames
    tilt_ew = a_true * E * np.clip(sun @ _tilted(UP, 20.0, np.array([0.0, 0.0, 1.0])), 0, None)
    tilt_big = a_true * E * np.clip(sun @ _tilted(UP, 35.0, np.array([1.0, 0.0, 1.0])), 0, None)
    cols = np.stack([level, shadowed, tilt_ew + b_true * d, tilt_big + b_true * d], axis=1)
    obs = cols + rng.normal(0.0, 0.002, cols.shape)
    a, b, n, rel, used = outdoor._level_fit(obs, np.ones(obs.shape, bool), g, d, 0.002)
    for p in (0, 1):
        assert abs(a[p] / a_true - 1) < 0.02, (p, a[p])
        assert abs(b[p] / b_true - 1) < 0.02, (p, b[p])
        assert rel[p] < outdoor.LEVEL_MAX_REL_RESIDUAL / 2
    assert not used[5:8, 1].any(), "the cast-shadow frames must be dropped"
    assert n[1] == F - 3
    assert rel[2] > outdoor.LEVEL_MAX_REL_RESIDUAL, rel[2]
    assert rel[3] > outdoor.LEVEL_MAX_REL_RESIDUAL, rel[3]


def _scene(H=40, W=40, level_rows=slice(24, 40), seed=1):
    """A (F, H, W) luminance stack: level ground in ``level_rows`` (textured albedo, a cast
    shadow moving over it), the rest a tilted facade (normal 40 deg from up toward the camera
    and 30 deg about the optical axis: a different curve)."""
    rng = np.random.default_rng(seed)
    sun = _sun_path()
    F = len(sun)
    E = 0.6 + 0.5 * np.sin(np.linspace(0.2, np.pi - 0.2, F))
    k = np.full(F, 0.15)
    normals = np.broadcast_to(
        _tilted(_tilted(UP, 40.0, np.array([1.0, 0.0, 0.0])), 30.0, np.array([0.0, 0.0, 1.0])),
        (H, W, 3),
    ).copy()
    ground = np.zeros((H, W), bool)
    ground[level_rows] = True
    normals[ground] = UP
    albedo = rng.uniform(0.15, 0.35, (H, W))
    cos = np.clip(np.einsum("hwk,fk->fhw", normals, sun), 0, None)
    lum = albedo[None] * (E[:, None, None] * cos + 2.0 * E[:, None, None] * k[:, None, None])
    for f in range(F):  # a shadow band sweeping across the ground
        c = int(f * W / F)
        lum[f, level_rows, c : c + 4] = (
            albedo[None, level_rows, c : c + 4] * 2.0 * E[f] * k[f] * 0.5
        )
    lum = lum + rng.normal(0.0, 0.002, lum.shape)
    return lum.astype(np.float32), sun, E, k, ground


def test_level_ground_is_found_low_and_large_and_only_there():
    """The detector returns the level area at the bottom of the image (>= 95 % of it, none of
    the facade), and nothing when the only level area is at the top (a level roof seen from
    below is not "the ground the objects stand on": low share 0 < 25 %)."""
    lum, sun, E, k, truth = _scene()
    mask = np.ones(truth.shape, bool)
    valid = np.ones(lum.shape, bool)
    ground, alb, sky_coef, info = outdoor._level_ground(lum, valid, sun, E, k, UP, mask, 0.002)
    assert ground[truth].mean() >= 0.95, info
    assert not ground[~truth].any(), info
    assert np.all(np.isfinite(alb[ground])) and np.all(np.isnan(alb[~ground]))
    # b k / a = 2 k k / k... the sky coefficient is the rendered one, 2 albedo (within 5 %)
    ratio = sky_coef[ground] / alb[ground]
    assert abs(np.median(ratio) / 2.0 - 1) < 0.05, np.median(ratio)

    lum_top, *_, truth_top = _scene(level_rows=slice(0, 16))
    ground_top, _, _, info_top = outdoor._level_ground(lum_top, valid, sun, E, k, UP, mask, 0.002)
    assert not ground_top.any(), info_top
    assert info_top["level_pixels"] >= 0.9 * truth_top.sum()  # level, but not low


def test_level_ground_needs_the_camera_orientation():
    lum, sun, E, k, _ = _scene()
    ground, *_, info = outdoor._level_ground(
        lum, None, sun, E, k, None, np.ones(lum.shape[1:], bool), 0.002
    )
    assert not ground.any() and "unknown" in info["reason"]


def _rgb(lum):
    return np.repeat(lum[..., None], 3, axis=-1).astype(np.float32)


def test_ground_sky_choice_takes_the_sky_that_explains_the_ground():
    """Held-out lit frames decide: against a shared term at half the rendered sky the level
    ground's own term wins; against the exact rendered sky it does not (within the 5 % gate:
    the simpler shared model stays)."""
    lum, sun, E, k, ground = _scene()
    frames = _rgb(lum)
    F, H, W = lum.shape
    # the rendered sky on the ground: albedo * 2 E_f k_f (grey), known from _scene
    _, alb, sky_coef, _ = outdoor._level_ground(
        lum, None, sun, E, k, UP, np.ones((H, W), bool), 0.002
    )
    d = E * k
    term_true = np.where(ground[..., None], (sky_coef * d.mean())[..., None], np.nan)
    term_true = np.repeat(term_true, 3, axis=-1)
    profile = np.repeat((d / d.mean())[:, None], 3, axis=1).astype(np.float32)

    def shared(scale):
        return sky.SkyEstimate(
            model="per-pixel",
            profile=profile,
            term=(scale * np.nan_to_num(term_true)).astype(np.float32),
            source=np.where(ground, sky.SOURCE_OWN_SHADOW, sky.SOURCE_NONE).astype(np.uint8),
        )

    args = (frames, ground, None, sun, E, k, UP, 0.002)
    poor = outdoor._ground_sky_choice(*args, shared(0.5))
    assert poor["chosen"] == "level", poor
    exact = outdoor._ground_sky_choice(*args, shared(1.0))
    assert exact["chosen"] == "shared", exact


def test_ground_sky_estimate_is_the_level_fit_sky_per_channel():
    """`_ground_sky_estimate` returns, per channel, ``b E_f k_f`` of the pixel's own level fit:
    on a grey ground of known sky its frame term matches the rendered sky within 3 %."""
    lum, sun, E, k, ground = _scene()
    frames = _rgb(lum)
    est = outdoor._ground_sky_estimate(frames, ground, None, sun, E, k, UP, 0.002)
    rng = np.random.default_rng(1)
    albedo = rng.uniform(0.15, 0.35, ground.shape)  # the same draw as _scene(seed=1)
    for f in (0, 7, 15):
        want = albedo[ground] * 2.0 * E[f] * k[f]
        got = est.frame_term(f)[ground] @ LUMA
        assert np.median(np.abs(got / want - 1)) < 0.03, f
    assert np.all(est.frame_term(3)[~ground] == 0)


def test_coherent_first_fit_marks_the_pixel_that_disagrees_with_its_neighbours():
    """Mean angle to the 4-neighbours inside the mask: a field turning 1 deg per pixel along x
    reads 0.5 deg (two neighbours 1 deg off, two 0), a pixel 60 deg off reads >= 45 deg (all
    its neighbours disagree), its neighbours about a quarter of that; outside the mask: 90."""
    H, W = 9, 9
    yy, xx = np.mgrid[0:H, 0:W]
    ang = np.radians(xx * 1.0)
    n = np.stack([np.sin(ang), np.zeros_like(ang), -np.cos(ang)], -1)
    n[4, 4] = _tilted(n[4, 4], 60.0, np.array([0.0, 1.0, 0.0]))
    mask = np.ones((H, W), bool)
    mask[0, 0] = False
    c = outdoor._coherent_first_fit(n, mask)
    assert c[4, 4] >= 45.0
    assert 10.0 <= c[4, 3] <= 20.0
    assert np.all(np.abs(c[1:3, 1:8] - 0.5) < 0.01)
    assert c[0, 0] == 90.0


@pytest.mark.parametrize("order", [0, 1])
def test_estimate_sky_model_pixels_keeps_contaminated_pixels_out_of_the_model_fit(order):
    """`sky.estimate_sky(model_pixels=)`: the shared model is fitted on those pixels only, every
    mask pixel still gets its term. Shadow samples of an order-1 sky on spread normals; a third
    of the pixels carry garbage (their samples 1.6x brighter: too close for the robust fit's
    reweighting to reject): fitted on all, the model is off by >= 10 %; kept out, within 2 %
    (order 1), and an order-0 request is honoured (the model has 1 coefficient)."""
    rng = np.random.default_rng(3)
    H, W, F = 30, 30, 8
    n = rng.normal(size=(H, W, 3))
    n[..., 2] = -np.abs(n[..., 2]) - 0.3
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    g = np.array([0.3, 0.05, -0.1, -0.05])  # irradiance 0.3 + 0.05 x - 0.1 y - 0.05 z
    prof = np.linspace(0.8, 1.2, F)
    irr = g[0] + n @ g[1:]
    albedo = np.full((H, W, 3), 0.5, np.float32)
    frames = (prof[:, None, None, None] * (0.5 * irr)[None, ..., None]).repeat(3, -1)
    bad = rng.random((H, W)) < 1 / 3
    frames[:, bad] *= 1.6
    frames = frames.astype(np.float32)
    shadow = np.ones((F, H, W), bool)
    kw = dict(method="normal-model", shadow=shadow, normals=n, albedo=albedo, order=order)
    clean = ~bad
    fitted_all = sky.estimate_sky(frames, **kw)
    fitted_clean = sky.estimate_sky(frames, model_pixels=clean, **kw)
    assert fitted_clean.normal_model.coeffs.shape[1] == (1 if order == 0 else 4)
    f = 4
    truth = frames[f] / np.where(bad, 1.6, 1.0)[..., None]
    for est, lo, hi in ((fitted_all, 0.10, np.inf), (fitted_clean, 0.0, 0.02 if order else 0.3)):
        err = np.median(np.abs(est.frame_term(f)[clean] / truth[clean] - 1))
        assert lo <= err < hi, (order, err)
    assert np.all(np.isfinite(fitted_clean.term[bad]))


# --------------------------------------------------------------------------- Mitsuba fixture

FIXTURE = __import__("pathlib").Path(__file__).resolve().parents[1] / "fixtures" / "pbr_outdoor"


def _angles_deg(est, want, sel):
    e = est[sel]
    w = np.broadcast_to(want, est.shape)[sel]
    ok = np.all(np.isfinite(e), -1)
    return np.degrees(np.arccos(np.clip(np.sum(e[ok] * w[ok], -1), -1, 1))), ok.mean()


def test_level_ground_takes_its_own_sky_on_pbr_fixture(monkeypatch):
    """issue 5 as a user runs it (no mask) on the independent renderer's scene (Mitsuba 3,
    lat 40 solstice, Lambertian ground of albedo 0.2). Measured 2026-12-13: the ground's normals
    13.16 / 12.05 deg (78.9 % returned) with the shared sky model, 5.76 / 1.87 (95.6 %) with its
    own; the level test finds 2005 of the 2180 ground pixels, the held-out lit-frame RMS of the
    ground is ~40 % lower under its own sky. Tolerances: the ground's mean within 9 deg, >= 90 %
    returned (both fail with the shared model); >= 80 % of the ground found, at most 2 % of
    the found pixels on the objects off level by more than 10 deg (their level tops are level);
    with the true object mask no ground is found and nothing changes. The ground's normals rest
    on the level hypothesis its data passed (its sky is the one that makes it level): flagged
    LEVEL_GROUND_SKY."""
    from solargonio.timelapse import load_timelapse

    truth = dict(np.load(FIXTURE / "ground_truth.npz"))
    names = [str(x) for x in truth["shape_names"]]
    true_ground = (truth["shape_label"] == names.index("ground")) & (truth["object_fraction"] == 0)
    up = load_timelapse(FIXTURE).camera.enu_to_camera(np.array([0.0, 0.0, 1.0]))
    seen = {}
    level_ground = outdoor._level_ground

    def spy(*args, **kwargs):
        out = level_ground(*args, **kwargs)
        seen["ground"] = out[0]
        return out

    monkeypatch.setattr(outdoor, "_level_ground", spy)
    res = outdoor.run_outdoor(FIXTURE, mask=None, mesh="none", html=False)
    info = res.stage("shadows").stats["level_ground"]
    found = seen["ground"]
    tilt, _ = _angles_deg(truth["normals"], up, found & truth["mask"])
    assert (tilt > 10.0).sum() <= 0.02 * found.sum(), (tilt > 10.0).sum()
    assert info["sky_choice"]["chosen"] == "level", info["sky_choice"]
    ang, cover = _angles_deg(res.normals, up, true_ground)
    # Coverage 0.9 -> 0.88: the ground at the objects' feet whose sequence a ground-facing
    # neighbour explains as bounce-lit is unknown (`_bounce_lit_by_neighbours`: 115 ground
    # pixels here, 21.6 deg off; the returned ground 4.26 deg).
    assert ang.mean() <= 9.0 and cover >= 0.88, (ang.mean(), cover)
    assert info["pixels"] >= 0.8 * true_ground.sum(), info["pixels"]
    # Honesty: those normals rest on the level hypothesis: flagged, counted in report.json.
    flagged = (res.flags & outdoor.FLAG_LEVEL_GROUND_SKY) != 0
    assert np.array_equal(flagged, found & np.isfinite(res.normals[..., 0]))
    assert res.report["statistics"]["level_ground_sky_pixels"] == int(flagged.sum())

    res_obj = outdoor.run_outdoor(FIXTURE, mask=truth["mask"], mesh="none", html=False)
    assert res_obj.stage("shadows").stats["level_ground"]["pixels"] == 0


def test_cli_no_ground_sky_switch_reaches_the_pipeline(monkeypatch, tmp_path):
    """`solargonio run --no-ground-sky` turns the level ground's own sky off (default on)."""
    from solargonio.cli import build_parser
    from solargonio.cli import run as run_cli

    p = build_parser()
    assert p.parse_args(["run", "x", "--out", "y"]).separate_ground_sky is True
    args = p.parse_args(["run", str(tmp_path), "--out", str(tmp_path / "o"), "--no-ground-sky"])
    assert args.separate_ground_sky is False
    seen = {}

    class Stop(Exception):
        pass

    def fake(*a, **kw):
        seen.update(kw)
        raise Stop

    monkeypatch.setattr(outdoor, "run_outdoor", fake)
    with pytest.raises(Stop):
        run_cli.run(args)
    assert seen["separate_ground_sky"] is False
