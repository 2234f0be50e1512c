"""issue 5 between the equinox and the solstice: a day whose sun path is neither a great circle
nor well conditioned (40 N, 20 April: declination 11.7 deg, path condition 0.085).

Measured on the bench's scene at 96 px (see `solargonio.sun.sun_path_geometry`, Notes): the
equinox stage read the level ground as its mirror image there (MAE 70 deg); least squares gives
7.3 deg. Measured at this test's size (72 px): 40 N 5.34 deg (coverage 0.877), 65 N on 15 April
(condition 0.075) 9.47 deg (0.883); with the old threshold 24.1 (0.259) and 28.3 (0.295). The
tolerances are the measured values plus about 30 %.
"""

from __future__ import annotations

import numpy as np
import pytest
from scenes import composite_scene
from solargonio.outdoor import input_from_scene, run_outdoor
from solargonio.sun import AMBIGUITY_THRESHOLD, sun_path_geometry

MAE_40N = 7.0  # deg, measured 5.34
MAE_65N = 12.5  # deg, measured 9.47


def _scene(date: str, latitude: float):
    return composite_scene(latitude, date, 72)


def _errors(res, scene):
    ok = scene.mask & np.all(np.isfinite(res.normals), -1)
    dots = np.clip(np.sum(res.normals[ok] * scene.normals[ok], -1), -1, 1)
    return np.degrees(np.arccos(dots)), ok.sum() / scene.mask.sum()


@pytest.mark.parametrize(
    ("date", "latitude", "max_mae"), [("2026-04-20", 40.0, MAE_40N), ("2026-04-15", 65.0, MAE_65N)]
)
def test_april_day_is_not_read_as_an_equinox(date, latitude, max_mae):
    scene = _scene(date, latitude)
    inp = input_from_scene(scene)
    geometry = sun_path_geometry(inp.sun_cam)
    # the days the old threshold, sin 5 deg = 0.087, sent to the equinox stage
    assert AMBIGUITY_THRESHOLD < geometry.condition < np.sin(np.radians(5.0))
    res = run_outdoor(inp, mesh="none")
    err, coverage = _errors(res, scene)
    assert not res.report["statistics"]["conditioning"]["ambiguous_path"]
    assert err.mean() <= max_mae, f"MAE {err.mean():.2f} deg (coverage {coverage:.3f})"
    assert coverage >= 0.75, f"coverage {coverage:.3f}"
