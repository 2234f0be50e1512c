"""The outdoor pipeline's height map against the synthetic scene's true height."""

from __future__ import annotations

import numpy as np
from scenes import composite_scene, height_rms_px
from solargonio.outdoor import input_from_scene, run_outdoor


def test_objects_are_set_on_the_level_ground():
    """Three objects on the level ground, lat 40 solstice (the bench's scene, 96 px). One
    plain weighted solve is 36.8 px rms off the truth (it runs the objects' outlines into the
    ground behind them and bends the ground; the Cauchy reweighting before it, 54.5). The
    level ground on its plane and each object set on the ground in front of it: 14.0 px; the
    cylinder's cap, level and touching the far ground at its ends, goes with the cylinder by
    its colour (its own spread 0.8 px; with the ground, 54.9). Tolerances 25 / 5 px."""
    scene = composite_scene(40.0, "2026-06-21", 96)
    res = run_outdoor(input_from_scene(scene), mesh="none")
    assert np.isfinite(res.height).sum() > 0.8 * scene.mask.sum()
    assert height_rms_px(res.height, scene.height) < 25.0
    cylinder = scene.object_id == 1
    h = np.where(cylinder, res.height, np.nan)
    ok = np.isfinite(h)
    assert np.std(h[ok] - scene.height[ok]) < 5.0
    stats = {s["name"]: s for s in res.report["stages"]}["height"]["stats"]
    assert stats["robust"] is False
    assert stats["on_ground"]["applied"] is True
    assert stats["on_ground"]["placed"] >= 1


def test_ground_the_level_test_left_out_is_grown_back():
    """Lat 65 solstice (the sun stays low): the level test finds about half of the ground, too
    little to outweigh the objects it would be set against, so the height used one solve
    (38.3 px rms). Grown through the connected pixels whose normals are within 6 deg of up:
    9.4 px. Tolerance 20 px."""
    scene = composite_scene(65.0, "2026-06-21", 96)
    res = run_outdoor(input_from_scene(scene), mesh="none")
    assert height_rms_px(res.height, scene.height) < 20.0
    stats = {s["name"]: s for s in res.report["stages"]}["height"]["stats"]
    assert stats["on_ground"]["applied"] is True


def test_ground_between_the_objects_and_a_cap_in_its_own_colour():
    """Two draws of the bench scene whose height went wrong on a level piece.
    Lat 65 solstice seed 9: near-level ground between the objects, cut off from the rest of
    the ground, joined the cylinder and the small sphere into one piece with a step inside
    (22.6 px rms); taken as ground by its colour: 3.9. Lat 0 solstice seed 9: the cylinder's
    cap, in a colour of its own that no piece at the image's edge has, was set on the ground
    plane (25.5 px rms); with the cylinder: 6.4. Tolerance 12 px."""
    for lat, seed in ((65.0, 9), (0.0, 9)):
        scene = composite_scene(lat, "2026-06-21", 96, seed=seed)
        res = run_outdoor(input_from_scene(scene), mesh="none")
        assert height_rms_px(res.height, scene.height) < 12.0, (lat, seed)
