"""Planar segments along the zenith's direction join the sky-tested level ground
(`albedo._level_planar_segments(require_low=False)`).

At 40 / 65 N `_ground_prior` takes the level ground pixel by pixel (in-plane direction within
3 deg of the zenith's); planar segments along that direction it left out (the cylinder's level
cap, ground pieces in the objects' shade of the sky) join it when each is one plane by the
prior's turn test. A sphere's top, whose direction also passes near the zenith's, must not.
"""

from __future__ import annotations

import numpy as np
from scenes import angle_deg, composite_scene
from solargonio.outdoor import FLAG_GROUND_PRIOR, input_from_scene, run_outdoor

GROUND = 3


def test_level_planar_segments_join_the_ground_at_65_north():
    # The bench's 96 px equinox scene at 65 N, seed 8 (bench/equinox_seeds.py).
    sc = composite_scene(65.0, "2026-03-20", 96, seed=8)
    res = run_outdoor(input_from_scene(sc), mesh="none", html=False)
    fin = sc.mask & np.all(np.isfinite(res.normals), -1)
    err = angle_deg(res.normals, sc.normals)
    prior = (res.flags & FLAG_GROUND_PRIOR) != 0
    info = res.stage("albedo").stats["ground_prior"]
    assert info["joined_planar"]["accepted"]
    # Measured: 3430 prior pixels (2995 before), none wrong: every one within 1 deg (level
    # ground and the level cap; synth's are exactly level). MAE 15.10 -> 13.94 deg.
    assert prior.sum() >= 3300, prior.sum()
    assert np.all(err[prior & sc.mask] < 1.0), np.sort(err[prior & sc.mask])[-5:]
    assert err[fin].mean() < 14.5, err[fin].mean()
