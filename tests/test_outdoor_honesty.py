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
    # test); 2.0 deg leaves room for noise draws. Coverage of the well-lit pixels: 96.8 %.
    rest = sc.mask & ~few
    err, ok = _angles(res.normals, sc.normals, rest)
    assert np.median(err) < 2.0
    assert ok.mean() > 0.95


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
