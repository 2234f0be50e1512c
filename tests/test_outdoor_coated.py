"""The outdoor pipeline on a glossy-coated scene (synth ``coating=True``).

The coat's image of the sky and ground and the body's grazing darkening are what separate
synth's default scenes from a physically based renderer's plastics (bench/pbr/RESULTS.md: on
the Mitsuba renders' sites the coated synth gives 11.64 / 5.58 / 8.14 deg where Mitsuba gives
10.98 / 9.03 / 11.53 and the uncoated synth 6.08 / 4.55 / 7.10). These bounds hold the pipeline
to what it measures on such a scene now, so that a change tuned to the uncoated renderer
cannot quietly lose ground on coated data.
"""

from __future__ import annotations

import numpy as np
import pytest
from solargonio import synth
from solargonio.outdoor import input_from_scene, run_outdoor


def _errors(res, scene):
    ok = scene.mask & np.all(np.isfinite(res.normals), -1)
    cos = np.clip(np.sum(res.normals[ok] * scene.normals[ok], -1), -1, 1)
    return np.degrees(np.arccos(cos)), ok.sum() / scene.mask.sum()


@pytest.fixture(scope="module")
def coated_and_plain():
    kw = dict(latitude_deg=40.0, longitude_deg=0.0, date="2026-06-21", n_frames=16,
              size=(64, 64), texture=True, multicolor=True, material="shiny", noise=0.005,
              seed=1)  # fmt: skip
    coated = synth.sun_path_scene(coating=True, **kw)
    plain = synth.sun_path_scene(**kw)
    return coated, plain


def test_pipeline_on_coated_scene_stays_within_measured_bounds(coated_and_plain):
    coated, plain = coated_and_plain
    err_c, cov_c = _errors(run_outdoor(input_from_scene(coated), mesh="none"), coated)
    err_p, cov_p = _errors(run_outdoor(input_from_scene(plain), mesh="none"), plain)
    # measured (64x64, 16 frames, seed 1): coated 7.01 / 3.92 deg (90.2 %), plain 6.95 / 4.56
    # (90.9 %); seed 2: 7.49 / 6.10 and 7.07 / 5.34 (the scene's spread). Bounds ~15 % above
    # the mean and median, coverage 5 points below.
    assert err_c.mean() < 8.1 and np.median(err_c) < 4.6 and cov_c > 0.85
    assert err_p.mean() < 8.0 and np.median(err_p) < 5.3 and cov_p > 0.86
