"""The first fit's bounce-only mirror (issue 5, 65 deg N at the solstice).

The first normal fit carries the sky + ground-bounce model. Far north at the solstice the mirror
image of an up-facing normal about the sun's path plane faces the ground, and the sun never
reaches it; the bounce follows the ground's irradiance, which follows the sun, so that mirror
explains a dark pixel of the ground's texture as well (with a ~5x larger albedo). Read as
ambiguous, those pixels got candidates from the albedo prior, a downward normal, a sky ~6x too
large, and were lost (NEVER_LIT). Now such a mirror is no ambiguity (``mirror_min_direct``),
the pixel is flagged ``BOUNCE_MIRROR`` and its neighbours decide the reading.
"""

from __future__ import annotations

import numpy as np
import pytest
from solargonio import outdoor, synth
from solargonio.outdoor import input_from_scene, run_outdoor


def _scene():
    return synth.sun_path_scene(
        latitude_deg=65.0,
        longitude_deg=0.0,
        date="2026-06-21",
        n_frames=16,
        size=(48, 64),
        texture=True,
        multicolor=True,
        material="shiny",
        noise=0.005,
        seed=3,
    )


def _scores(res, scene):
    n, m = res.normals, scene.mask
    ok = m & np.all(np.isfinite(n), -1)
    ground = m & (scene.object_id == scene.object_id[m].max())  # the ground plane: last id
    err = np.degrees(np.arccos(np.clip(np.sum(n[ok] * scene.normals[ok], -1), -1, 1)))
    return {
        "coverage": ok.sum() / m.sum(),
        "ground_coverage": (ok & ground).sum() / ground.sum(),
        "mae": float(err.mean()),
        "median": float(np.median(err)),
    }


@pytest.fixture(scope="module")
def scene():
    return _scene()


def test_textured_ground_is_covered_at_65_north_solstice(scene):
    s = _scores(run_outdoor(input_from_scene(scene), mesh="none"), scene)
    # Measured at this size (48x64, 16 frames, seed 3): coverage 0.924, ground 0.934, MAE 4.01,
    # median 2.79 deg (rule off: 0.705, 0.637, 4.57, 3.23). Margins for the platform's
    # arithmetic; the newly covered ground is accurate, so the mean falls with it.
    assert s["ground_coverage"] >= 0.88, s
    assert s["coverage"] >= 0.88, s
    assert s["mae"] <= 4.3, s
    assert s["median"] <= 3.0, s


def test_without_the_rule_the_dark_stripes_are_lost(scene, monkeypatch):
    # The same scene with bounce-only mirrors counted as two-fold (the rule off): the dark
    # stripes of the ground's texture go NaN; measured ground coverage 0.637.
    monkeypatch.setattr(outdoor, "FIRST_PASS_MIRROR_MIN_DIRECT", 0)
    s = _scores(run_outdoor(input_from_scene(scene), mesh="none"), scene)
    assert s["ground_coverage"] <= 0.80, s
