"""`outdoor._ground_materials`: which colours of the level area are the ground's, for the height
stage. A cylinder's cap is level like the ground; in a colour of its own it must not be ground."""

from __future__ import annotations

import numpy as np
from solargonio.outdoor import _ground_materials

GREY = (0.30, 0.30, 0.30)
RED = (0.50, 0.15, 0.10)
GREEN = (0.15, 0.40, 0.12)
BLUE = (0.12, 0.18, 0.45)


def _scene():
    """A 40 x 40 view: grey ground over the lower 30 rows (level), a red cylinder standing on it
    (its side not level) whose green cap is level and is seen against the background above the
    ground, and a patch of the ground's texture in another colour, inside the grey ground."""
    h = w = 40
    albedo = np.zeros((h, w, 3), np.float32)
    scene = np.zeros((h, w), bool)
    level = np.zeros((h, w), bool)
    scene[10:, :] = True  # the ground from row 10 down; background above
    albedo[10:, :] = GREY
    level[10:, :] = True
    albedo[30:35, 5:10] = BLUE  # a ground patch, level, surrounded by grey ground
    side = np.zeros((h, w), bool)
    side[12:28, 15:25] = True
    cap = np.zeros((h, w), bool)
    cap[4:12, 15:25] = True
    scene |= cap
    albedo[side] = RED
    level[side] = False
    albedo[cap] = GREEN
    level[cap] = True
    return albedo, level, scene, cap


def test_an_enclosed_cap_in_its_own_colour_is_not_ground():
    albedo, level, scene, cap = _scene()
    ground = _ground_materials(albedo, level, scene, scene)
    assert not ground[cap].any()
    assert ground[level & ~cap].all()  # the grey ground and its blue patch
    # without the scene (the colour test alone) the cap's colour, level throughout, is ground
    assert _ground_materials(albedo, level, scene)[cap].all()


def test_ground_cropped_by_the_scene_mask_is_found_by_the_mask_outside():
    """No colour reaches the image's edge (a 2 px ring outside the scene's mask): the colours
    whose level pieces meet the mask's outside are the ground's."""
    albedo, level, scene, cap = _scene()
    ring = np.ones_like(scene)
    ring[2:-2, 2:-2] = False
    scene &= ~ring
    level &= ~ring
    ground = _ground_materials(albedo, level, scene, scene)
    assert ground[level & ~cap].mean() > 0.99
