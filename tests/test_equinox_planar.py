"""A planar segment's one answer in the path plane needs support (`albedo._unsupported_planar_answers`).

On a planar segment (its in-plane directions agree) the normal's in-plane fraction
``r = |n_perp|`` comes from the sky ratio alone; where it reaches 1 the two one-normal
hypotheses meet and the pixels are not two-fold. At 0 N the upright cylinder is "planar" (all
its in-plane directions point east-west): its segments took ``n = m/|m|`` everywhere, wrong by
tens of degrees. Where the sky failed its visibility check such answers are kept only on
segments whose in-plane direction is the zenith's (level ground); the others are unknown.
"""

from __future__ import annotations

import numpy as np
from scenes import composite_scene
from solargonio.outdoor import input_from_scene, run_outdoor

CYLINDER, GROUND = 1, 3


def test_upright_cylinder_at_the_equator_is_not_a_plane():
    sc = composite_scene(0.0, "2026-03-20", 64, seed=9)
    res = run_outdoor(input_from_scene(sc), mesh="none", html=False)
    fin = sc.mask & np.all(np.isfinite(res.normals), -1)
    err = np.degrees(np.arccos(np.clip(np.sum(res.normals * sc.normals, -1), -1.0, 1.0)))
    cyl = fin & (sc.object_id == CYLINDER)
    ground = fin & (sc.object_id == GROUND)
    # Measured before: 241 of the cylinder's 599 px returned at 26.5 deg; after: none. Bound:
    # fewer than 20 px returned, or those within 10 deg.
    assert cyl.sum() < 20 or err[cyl].mean() < 10.0, (cyl.sum(), err[cyl].mean())
    assert res.stage("albedo").stats["planar_unsupported_pixels"] > 0  # measured 241
    # The level ground keeps its answer: measured 1390 of 2261 px at 6.7 deg (1391 before);
    # with the level prior on its planar segments (`_level_planar_segments`) 1290 at 2.9.
    assert ground.sum() >= 1200, ground.sum()
    assert err[ground].mean() < 8.0, err[ground].mean()
