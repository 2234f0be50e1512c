"""`integrate.integrate_on_ground`: objects and the level ground integrated apart, the ground on
its plane, each object set on the ground in front of it; against the synthetic scene's truth."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import height_rms_px
from solargonio import synth
from solargonio.errors import InputError
from solargonio.integrate import integrate, integrate_on_ground
from solargonio.outdoor import input_from_scene

GROUND = 3  # object id of the composite scene's level ground


def _scene(fov_deg):
    """The composite scene (two spheres and a cylinder on level ground), 48 px, true normals."""
    sc = synth.sun_path_scene(
        latitude_deg=40.0,
        longitude_deg=0.0,
        date="2026-06-21",
        n_frames=6,
        size=(48, 48),
        texture=False,
        seed=7,
        fov_deg=fov_deg,
    )
    mask = np.all(np.isfinite(sc.normals), -1) & (sc.object_id >= 0)
    return sc, input_from_scene(sc), mask


def _depth_rms_rel(res, sc) -> float:
    z, t = np.asarray(res.depth, float), sc.depth.astype(float)
    ok = np.isfinite(z) & np.isfinite(t)
    k = np.median(t[ok] / z[ok])
    return float(np.sqrt(np.mean(((z[ok] * k - t[ok]) / np.mean(t[ok])) ** 2)))


def test_objects_on_level_ground_orthographic():
    """One solve runs the cylinder's sides and the spheres' tops into the ground behind them:
    18.9 px rms over a 110 px relief. Apart, the ground on its plane and the objects set on the
    ground in front of them: 5.2 px (what is left is the steps between the touching objects,
    which are one component). Tolerances 8 / 15 px."""
    sc, inp, mask = _scene(None)
    one = integrate(sc.normals, mask=mask, camera=inp.camera)
    res, placements, ground_tilt = integrate_on_ground(
        sc.normals, sc.object_id == GROUND, mask=mask, camera=inp.camera, ground_normal=inp.up_cam()
    )
    assert height_rms_px(one.height, sc.height) > 15.0
    assert height_rms_px(res.height, sc.height) < 8.0
    assert ground_tilt < 0.01  # the true ground reads level [deg]
    assert any(p.shift is not None for p in placements)


def test_objects_on_level_ground_pinhole():
    """The same through a 40 deg pinhole: depth rms relative to the mean depth 20.9 % with one
    solve, 5.9 % apart (tolerances 9 / 15 %)."""
    sc, inp, mask = _scene(40.0)
    one = integrate(sc.normals, mask=mask, camera=inp.camera)
    res, _, _ = integrate_on_ground(
        sc.normals, sc.object_id == GROUND, mask=mask, camera=inp.camera, ground_normal=inp.up_cam()
    )
    assert _depth_rms_rel(one, sc) > 0.15
    assert _depth_rms_rel(res, sc) < 0.09


def test_ground_pieces_are_put_on_one_plane():
    """Noisy ground normals (3 deg) and the ground cut into pieces by the objects: every ground
    pixel's height is on the plane with the given normal, whatever its own normals say."""
    sc, inp, mask = _scene(None)
    rng = np.random.default_rng(3)
    n = sc.normals + rng.normal(0.0, 0.05, sc.normals.shape).astype(np.float32)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    ground = sc.object_id == GROUND
    res, _, ground_tilt = integrate_on_ground(
        n, ground, mask=mask, camera=inp.camera, ground_normal=inp.up_cam()
    )
    up = inp.up_cam() / np.linalg.norm(inp.up_cam())
    vv, uu = np.mgrid[0:48, 0:48]
    level = res.height - (up[0] * uu + up[1] * vv) / up[2]
    on = ground & np.isfinite(res.height)
    assert on.sum() > 0.9 * ground.sum()
    assert np.ptp(level[on]) < 1e-3
    assert ground_tilt > 1.0  # the noisy ground does not read level: 3 deg noise


def test_object_without_a_front_contact_is_kept_in_front_of_the_ground_plane():
    """The ground below the objects (in front: the camera looks down) removed from the mask, as
    where a contact is never lit: no ground pixel lies nearer the camera than an object's
    border, so nothing is placed (an object's contact must be seen). The one solve of the whole
    mask puts the objects about 40 px behind the ground plane; an object is in front of the
    plane along every ray, so it is moved forward to it, which here is within 3 px of the
    truth."""
    sc, inp, mask = _scene(None)
    objects = (sc.object_id != GROUND) & (sc.object_id >= 0)
    below_an_object = np.maximum.accumulate(objects, axis=0) & ~objects
    cut = mask & ~below_an_object
    ground = (sc.object_id == GROUND) & cut
    res, placements, _ = integrate_on_ground(
        sc.normals, ground, mask=cut, camera=inp.camera, ground_normal=inp.up_cam()
    )
    assert placements and all(p.shift is None for p in placements)
    one = integrate(sc.normals, mask=cut, camera=inp.camera)
    truth = sc.height.astype(np.float64)
    on_ground = ground & np.isfinite(res.height)
    objects = cut & ~ground & np.isfinite(res.height)

    def object_error(height):
        aligned = height - np.median((height - truth)[on_ground])
        return float(np.mean((aligned - truth)[objects]))

    assert object_error(one.height) < -30.0  # the one solve: behind the plane
    assert abs(object_error(res.height)) < 3.0
    assert max(p.lifted for p in placements) > 30.0


def test_object_cut_off_from_the_ground_is_set_to_touch_the_ground_plane():
    """A 2 px unknown band around every object: no piece touches the ground in the mask, so
    neither a contact nor the one solve of the whole mask relates it to the ground (that solve
    leaves each piece at its own mean zero: 13-25 px behind the truth here). Each is set to
    touch the ground plane below (the guess that it rests on the ground, reported as
    ``on_plane``): within 1.1 / 3.1 / 8.9 px of the truth per object (tolerance 12)."""
    from scipy import ndimage

    sc, inp, mask = _scene(None)
    objects = (sc.object_id != GROUND) & (sc.object_id >= 0) & mask
    cut = mask & ~(ndimage.binary_dilation(objects, iterations=2) & ~objects)
    ground = (sc.object_id == GROUND) & cut
    res, placements, _ = integrate_on_ground(
        sc.normals, ground, mask=cut, camera=inp.camera, ground_normal=inp.up_cam()
    )
    assert placements and all(p.shift is None and p.on_plane for p in placements)
    one = integrate(sc.normals, mask=cut, camera=inp.camera)
    truth = sc.height.astype(np.float64)

    def worst_object_error(height):
        ok = np.isfinite(height)
        aligned = height - np.median((height - truth)[ground & ok])
        ids = np.unique(sc.object_id[objects & ok])
        return max(abs(float(np.mean((aligned - truth)[objects & ok & (sc.object_id == i)])))
                   for i in ids)  # fmt: skip

    assert worst_object_error(one.height) > 12.0
    assert worst_object_error(res.height) < 12.0


def test_bad_percentile_is_refused():
    sc, inp, mask = _scene(None)
    with pytest.raises(InputError, match="contact_percentile"):
        integrate_on_ground(sc.normals, sc.object_id == GROUND, contact_percentile=20.0)


def test_ground_seen_edge_on_is_integrated_from_its_normals():
    """An orthographic camera looking along the ground plane (the plane's normal has no z
    component): its heights are no function of the pixel, so the ground's own normals are
    integrated instead, and every ground pixel still gets a height."""
    sc, inp, mask = _scene(None)
    ground = sc.object_id == GROUND
    res, _, _ = integrate_on_ground(
        sc.normals, ground, mask=mask, camera=inp.camera, ground_normal=[0.0, -1.0, 0.0]
    )
    assert np.isfinite(res.height[ground & mask]).mean() > 0.95
    assert height_rms_px(res.height, sc.height) < 15.0


def test_a_few_contact_pixels_do_not_place_a_large_object():
    """As above, but three ground pixels left right below the cylinder: three front pairs
    pass ``MIN_CONTACT_PAIRS`` but not ``CONTACT_PER_ROOT`` sqrt(size) for objects of hundreds
    of pixels, so nothing is set on so short a contact; with the size rule off, it is."""
    import importlib

    integ = importlib.import_module("solargonio.integrate")

    sc, inp, mask = _scene(None)
    objects = (sc.object_id != GROUND) & (sc.object_id >= 0)
    below_an_object = np.maximum.accumulate(objects, axis=0) & ~objects
    # three neighbouring ground pixels right below the cylinder's lowest row (one ground piece)
    rows, cols = np.nonzero(sc.object_id == 1)
    bottom = rows.max()
    centre = int(np.median(cols[rows == bottom]))
    keep = np.zeros_like(mask)
    keep[bottom + 1, centre - 1 : centre + 2] = True
    assert (sc.object_id[keep] == GROUND).all()
    cut = mask & (~below_an_object | keep)
    ground = (sc.object_id == GROUND) & cut
    args = dict(mask=cut, camera=inp.camera, ground_normal=inp.up_cam())
    _, placements, _ = integrate_on_ground(sc.normals, ground, **args)
    assert placements and all(p.shift is None for p in placements)
    old = integ.CONTACT_PER_ROOT
    try:
        integ.CONTACT_PER_ROOT = 0.0
        _, placements, _ = integrate_on_ground(sc.normals, ground, **args)
    finally:
        integ.CONTACT_PER_ROOT = old
    assert any(p.shift is not None for p in placements)
