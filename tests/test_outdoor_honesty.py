"""Outdoor pipeline: scenes that need less (no highlights), sky fallbacks, never-lit pixels.

Defects found on Mitsuba renders (bench/pbr/RESULTS.md): these tests use the Mitsuba fixture
(fixtures/pbr_outdoor, see tests/test_pbr_fixture.py) and the synthetic sun path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from solargonio import outdoor

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "fixtures" / "pbr_outdoor"


def _angles(est, gt, sel):
    e, g = est[sel], gt[sel]
    ok = np.all(np.isfinite(e), -1)
    e = e[ok] / np.linalg.norm(e[ok], axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(e * g[ok], -1), -1, 1))), ok


@pytest.fixture(scope="module")
def pbr():
    from solargonio.timelapse import load_timelapse

    return load_timelapse(FIXTURE), dict(np.load(FIXTURE / "ground_truth.npz"))


def _pbr_input(tl, frames):
    return outdoor.input_from_arrays(
        np.ascontiguousarray(np.clip(np.nan_to_num(frames), 0, None), dtype=np.float32),
        tl.sun_cam,
        saturated=np.zeros(np.shape(frames)[:3], bool),
        sun_elevation_deg=tl.sun_elevation_deg,
        camera_from_enu=tl.camera.camera_from_enu,
        camera=tl.camera,
        times=tl.times,
        site=tl.site,
    )


def test_direct_sun_only_sequence_skips_highlights_instead_of_raising(pbr):
    # Mitsuba's direct-sun pass (body reflection only, noiseless): a few pixels look like
    # highlights but there are no highlight lines, so the sun's colour cannot be estimated. That must not abort the run: no sun colour is needed when there is nothing to
    # separate. The highlight stage is skipped and report.json says why.
    tl, gt = pbr
    mask = gt["mask"].astype(bool)
    res = outdoor.run_outdoor(
        _pbr_input(tl, gt["pass_sun_direct"]), mask=mask, mesh="none", html=False
    )
    hl = res.stage("highlights")
    assert hl.status == "skipped"
    assert "cannot be estimated" in hl.reason
    err, ok = _angles(res.normals, gt["normals"], mask)
    # Median on this fixture's full frames is ~9 deg (RESULTS.md); the direct-sun pass is
    # easier. 15 deg catches a broken fallback (garbage normals), not a small regression.
    assert ok.mean() > 0.6
    assert np.median(err) < 15.0


def test_never_sunlit_pixels_are_unknown_not_garbage():
    # The composite scene's sphere undersides are lit by the ground bounce and the sky only;
    # their sequence looks like an upward-facing dark surface in the sun, and the fit returned
    # 23 of its 114 pixels with < 4 sunlit frames at ~140 deg error and confidence ~0.5 before
    # the direct-sun evidence test. Ground truth: scene.shadow (attached or cast) per frame.
    from solargonio import synth

    sc = synth.sun_path_scene(size=(64, 80), n_frames=14)
    res = outdoor.run_outdoor(outdoor.input_from_scene(sc), mesh="none", html=False)
    sunlit = (~sc.shadow).sum(axis=0)
    few = sc.mask & (sunlit < 4)
    assert few.sum() > 50  # the scene has never-lit pixels to test
    known = np.all(np.isfinite(res.normals), -1)
    conf = np.nan_to_num(res.confidence)
    # NaN or low confidence: at most 2 % of them may come back with confidence >= 0.1.
    assert (few & known & (conf >= 0.1)).sum() <= 0.02 * few.sum()
    assert np.all(conf[few & ~known] == 0)
    # The rest keeps its accuracy and coverage: median 1.74 deg measured (1.75 before the
    # test); 2.0 deg leaves room for noise draws. Coverage of the well-lit pixels: 96.8 %, then
    # 94.6 % since the pixels with a borrowed sky (100, fit 24.9 deg mean) and the two-fold ones
    # (flag PRIOR_ONLY, 78, 25.6 deg) are unknown too (returned: 3.00 deg mean).
    rest = sc.mask & ~few
    err, ok = _angles(res.normals, sc.normals, rest)
    assert np.median(err) < 2.0
    assert ok.mean() > 0.93


def test_given_illuminant_with_auto_sky_and_no_shadow_region_falls_back_and_says_why():
    # No uniform region in shadow in this textured scene: the thesis's constant sky is impossible. With
    # the sun's colour given, the default (auto) sky must pick among the other models and the
    # report must say why the constant was not used, not raise "no uniform region in shadow".
    from solargonio import synth
    from solargonio.sky import find_shadow_region

    sc = synth.sun_path_scene(size=(48, 64), n_frames=12, multicolor=True, texture=True)
    assert find_shadow_region(sc.frames, mask=sc.mask, saturated=sc.saturated) is None
    res = outdoor.run_outdoor(
        outdoor.input_from_scene(sc), illuminant=tuple(sc.illuminant.mean(0)), mesh="none"
    )
    st = res.stage("sky")
    assert st.status == "run" and st.stats["model"] in ("per-pixel", "normal-model")
    assert "constant K_sky was not a candidate" in st.reason
    assert "no uniform region" in st.reason


def _day_sun(frames=14):
    """Unit sun vectors of a solstice day at 40 deg N (ENU, east-west arc, noon to the south)."""
    h = np.linspace(-1.3, 1.3, frames)  # hour angle [rad]
    dec, lat = np.radians(23.4), np.radians(40.0)
    el = np.arcsin(np.sin(lat) * np.sin(dec) + np.cos(lat) * np.cos(dec) * np.cos(h))
    az = np.arctan2(-np.sin(h), np.tan(dec) * np.cos(lat) - np.sin(lat) * np.cos(h))
    return np.stack([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)], axis=1)


def test_bounce_lit_pixel_read_as_upward_surface_is_never_lit(monkeypatch):
    # A never-sunlit pixel (lit by the ground, E_f max(0, u.s_f), plus a sky residue that
    # drifts over the day) fitted as an upward-facing surface of 0.26x the scene's median
    # albedo: the ground curve explains it as well as the sun fit does, so it is unknown.
    # Controls: the same data at a normal albedo (0.9x the median), and a dark pixel whose
    # fitted normal is sideways (n.u = 0.1: the sun reading is not the ground curve's), stay.
    rng = np.random.default_rng(3)
    sun = _day_sun()
    up = np.array([0.0, 0.0, 1.0])
    e = 0.6 + 0.4 * sun[:, 2]
    F, H, W = len(sun), 4, 16
    ground = e * np.clip(sun @ up, 0, None)
    n_up = np.array([0.05, -0.2, 0.98]) / np.linalg.norm([0.05, -0.2, 0.98])
    n_side = np.array([0.99, 0.0, 0.1]) / np.linalg.norm([0.99, 0.0, 0.1])
    normals = np.tile(n_up, (H, W, 1))
    normals[:, 6:8] = n_side
    albedo = np.full((H, W), 0.4)  # columns 8-15: ordinary sunlit pixels (median 0.38)
    albedo[:, :4] = 0.1  # the bounce-lit reading: 0.26x the median
    albedo[:, 4:6] = 0.36
    albedo[:, 6:8] = 0.12
    sky_residue = 0.015 * np.linspace(-1.0, 1.0, F)  # the sky left over drifts over the day
    dlum = 0.1 * ground[:, None, None] + sky_residue[:, None, None]
    dlum = dlum + rng.normal(0, 0.002, (F, H, W))
    # The sideways pixels and the ordinary ones: their own sun curves
    dlum[:, :, 6:8] = 0.12 * e[:, None, None] * np.clip(sun @ n_side, 0, None)[:, None, None]
    dlum[:, :, 8:] = 0.4 * e[:, None, None] * np.clip(sun @ n_up, 0, None)[:, None, None]
    known = np.ones((H, W), bool)
    valid = np.ones((F, H, W), bool)
    never = outdoor._no_direct_sun_evidence(
        dlum.astype(np.float32), valid, sun, e, up, albedo, known, 0.002, normals
    )
    assert never[:, :4].all()
    assert not never[:, 4:6].any()  # normal albedo: a sunlit upward surface
    assert not never[:, 6:].any()  # dark but sideways (the sun reading is the evidence), bright
    # The dark pixels are processed in chunks (bounded memory): the same verdicts in chunks of 5.
    monkeypatch.setattr(outdoor, "NEVER_LIT_CHUNK", 5)
    chunked = outdoor._no_direct_sun_evidence(
        dlum.astype(np.float32), valid, sun, e, up, albedo, known, 0.002, normals
    )
    np.testing.assert_array_equal(chunked, never)
    # Without the fitted normals only the first reading applies: a sky residue drifting over
    # the day (+-0.015, 7 noise sigma) is beyond its tolerances (3 sigma, 0.2x the spread),
    # which is the Mitsuba case the second reading is for.
    assert not outdoor._no_direct_sun_evidence(
        dlum.astype(np.float32), valid, sun, e, up, albedo, known, 0.002
    )[:, :4].any()


def test_grazing_only_fit_with_implausible_albedo_is_unknown():
    # A fit whose normal sees the sun at n.s < 0.35 at best and needs 3x the scene's 95th
    # percentile albedo is the fit trading albedo for angle: flagged. Controls: the same
    # albedo with a sun-facing normal, and a grazing-only normal with an ordinary albedo.
    sun = _day_sun()
    F, H, W = len(sun), 8, 8
    rng = np.random.default_rng(0)
    albedo = rng.uniform(0.3, 0.5, (H, W))
    normals = np.tile(np.array([0.0, 0.0, 1.0]), (H, W, 1))  # up: sun-facing at noon
    # Perpendicular to the day's mean sun direction: n.s small in every frame.
    s_mean = sun.mean(axis=0) / np.linalg.norm(sun.mean(axis=0))
    graze = np.cross(s_mean, [1.0, 0.0, 0.0])
    graze = graze / np.linalg.norm(graze)
    graze = graze + 0.2 * s_mean
    graze = graze / np.linalg.norm(graze)
    assert np.max(sun @ graze) < 0.35
    normals[0, 0] = graze
    albedo[0, 0] = 1.5  # 3x the 95th percentile (0.49)
    normals[0, 1] = graze  # grazing, ordinary albedo
    albedo[1, 1] = 1.5  # bright but sun-facing
    known = np.ones((H, W), bool)
    valid = np.ones((F, H, W), bool)
    flag = outdoor._grazing_only_evidence(normals, sun, valid, albedo, known)
    assert flag[0, 0]
    assert flag.sum() == 1
    # Only valid frames count: with the frames where it is best lit invalid, a sun-facing
    # normal that is grazing in the rest is flagged too.
    valid2 = valid.copy()
    valid2[sun @ np.array([0.0, 0.0, 1.0]) > 0.3, 1, 1] = False
    assert outdoor._grazing_only_evidence(normals, sun, valid2, albedo, known)[1, 1]
