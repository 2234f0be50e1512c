"""The level-ground prior at low latitudes, on planar segments (`albedo._level_planar_segments`).

Near the equator the sky cannot tell level ground from ground tilted toward the pole (the
zenith lies in the path plane), so `_ground_prior` does not run there; the planar segments'
own sky ratio decided the ground by a knife edge (coverage 0.04-0.61 across scene seeds). The
level answer is now taken on the planar segments along the zenith's in-plane direction that
hold the bottom of the image, and report.json says the tilt is assumed, not measured.
"""

from __future__ import annotations

import numpy as np
from scenes import angle_deg, composite_scene
from solargonio.outdoor import FLAG_GROUND_PRIOR, input_from_scene, run_outdoor

GROUND = 3


def test_level_ground_at_the_equator():
    # 0 N, 64 px, seed 7: before, 2.2 % of the ground was returned (at 4.4 deg).
    sc = composite_scene(0.0, "2026-03-20", 64, seed=7)
    res = run_outdoor(input_from_scene(sc), mesh="none", html=False)
    fin = sc.mask & np.all(np.isfinite(res.normals), -1)
    err = angle_deg(res.normals, sc.normals)
    ground = sc.mask & (sc.object_id == GROUND)
    # Measured: 27.8 % of the ground returned at 0.00 deg (synth's ground is level; the prior
    # gives the zenith). Bounds: 20 % and 1 deg.
    assert (fin & ground).sum() >= 0.2 * ground.sum(), (fin & ground).sum() / ground.sum()
    assert err[fin & ground].mean() < 1.0, err[fin & ground].mean()
    info = res.stage("albedo").stats["ground_prior"]
    assert info["level_assumed"]["accepted"]
    assert "tilt_gate" in info and "meridian" in info["reason"]
    # No pixel of another object is taken as level ground.
    prior = (res.flags & FLAG_GROUND_PRIOR) != 0
    assert not np.any(prior & sc.mask & (sc.object_id != GROUND))
