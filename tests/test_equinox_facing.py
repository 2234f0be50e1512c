"""No returned equinox normal faces away from the camera, planar segments included.

On a planar segment (its in-plane directions agree) the equinox stage keeps both one-normal
hypotheses whatever visibility says (each side's ``|n_perp|`` comes from the sky model alone),
but where both face away, or their one answer does (``r = 1``: the normal in the path plane),
no side is possible: the pixel is unknown, flagged FACING_AWAY.
"""

from __future__ import annotations

import numpy as np
from scenes import composite_scene
from solargonio.outdoor import input_from_scene, run_outdoor


def test_planar_segments_never_return_a_normal_facing_away():
    # 0 N, seed 8, 64 px: the upright cylinder is "planar" by its in-plane directions (at the
    # equator all of them point east-west), and one of its segments' one normal faced away.
    sc = composite_scene(0.0, "2026-03-20", 64, seed=8)
    inp = input_from_scene(sc)
    res = run_outdoor(inp, mesh="none", html=False)
    facing = np.sum(res.normals * inp.camera.view_rays(), -1)
    returned = np.isfinite(facing)
    assert returned.sum() > 0.1 * sc.mask.sum()  # measured 0.23 of the mask
    # Measured before: 21 returned normals with n . ray > 0.05 (14 above 0.3, up to 0.58);
    # after: none above 0.05, the stage's facing tolerance.
    assert np.all(facing[returned] <= 0.05), np.sort(facing[returned])[-5:]
    assert res.stage("albedo").stats["facing_away"] > 0
