"""The outdoor pipeline's height map against the synthetic scene's true height."""

from __future__ import annotations

import numpy as np
from scenes import composite_scene
from solargonio.outdoor import input_from_scene, run_outdoor


def _height_rms_px(height, truth) -> float:
    """RMS height error [px] over pixels known in both, after the one free offset."""
    ok = np.isfinite(height) & np.isfinite(truth)
    d = np.asarray(height, float)[ok] - np.asarray(truth, float)[ok]
    return float(np.sqrt(np.mean((d - np.median(d)) ** 2)))


def test_height_is_not_bent_by_robust_reweighting():
    """Three objects on the level ground, lat 40 solstice (the bench's scene, 96 px): the one
    plain weighted solve is 36.8 px rms off the truth; the Cauchy reweighting it replaced cut
    the ground's strips beside the objects and was 54.5 px off (with the true normals the
    plain solve is 38.1, the reweighted 43.9). Tolerance 45 px: between the two."""
    scene = composite_scene(40.0, "2026-06-21", 96)
    res = run_outdoor(input_from_scene(scene), mesh="none")
    rms = _height_rms_px(res.height, scene.height)
    assert np.isfinite(res.height).sum() > 0.8 * scene.mask.sum()
    assert rms < 45.0, rms
    heights = {s["name"]: s for s in res.report["stages"]}["height"]["stats"]
    assert heights["robust"] is False
