"""The equinox stage's region graph: what the integrability kernel sees (`solargonio.albedo`).

Planar segments (their two candidate fields are both planes, equally integrable) and the level
ground are decided by their own evidence; in the kernel's regions they would sway the choice of
the curved objects next to them (one region across a contact gets one choice). Ground truth:
the composite synthetic scene at the equator on the equinox, where the ground lies in the path
plane (no level-ground prior there) and the upright cylinder's normals all share one in-plane
direction (a planar segment).
"""

from __future__ import annotations

import numpy as np
from solargonio import synth
from solargonio.outdoor import input_from_scene, run_outdoor


def test_planar_segments_do_not_sway_the_objects():
    sc = synth.sun_path_scene(
        latitude_deg=0.0,
        longitude_deg=0.0,
        date="2026-03-20",
        n_frames=24,
        size=(64, 64),
        texture=True,
        multicolor=True,
        material="shiny",
        noise=0.005,
        seed=7,
    )
    res = run_outdoor(input_from_scene(sc), mesh="none", html=False)
    ok = sc.mask & np.all(np.isfinite(res.normals), -1)
    err = np.degrees(np.arccos(np.clip(np.sum(res.normals[ok] * sc.normals[ok], -1), -1, 1)))
    # Measured 14.4 deg over 128 returned pixels, 2 (1.6 %) beyond 90 deg. With the planar
    # segments in the kernel's regions: 31.2 deg over 295, 21 (7.1 %) beyond 90 deg, 17 of them
    # cylinder pixels at 132 deg (a planar piece's choice inherited from the region) --
    # unknown is the honest answer there. Bounds about halfway.
    assert err.mean() <= 20.0, err.mean()
    assert np.mean(err > 90.0) <= 0.035
    cylinder = ok & (sc.object_id == 1)
    assert cylinder.sum() == 0 or np.median(err[cylinder[ok]]) < 45.0
