"""Numerical stability of the outdoor pipeline (issue 5, "Numerical stability").

Each case is a hard scene: a near-great-circle sun path, a grazing sun, near-black pixels,
saturated highlights, K_D parallel to K_S, regions of a few pixels, a single day of 6 frames.
For every one the pipeline must not crash and must keep its contract: NaN only as the unknown
marker (every NaN normal is flagged, every finite one is a unit vector), confidence finite in
[0, 1] inside the mask and NaN outside, and the difficulty visible in the flags or confidence.
"""

from __future__ import annotations

import numpy as np
import pytest
from solargonio import synth
from solargonio.outdoor import (
    FLAG_AMBIGUOUS,
    FLAG_DARK,
    FLAG_FEW_LIT,
    FLAG_FIT_FAILED,
    FLAG_NEVER_LIT,
    FLAG_OUTSIDE,
    FLAG_SATURATED,
    FLAG_UNSEPARATED,
    input_from_scene,
    run_outdoor,
)

UNKNOWN = FLAG_OUTSIDE | FLAG_FIT_FAILED | FLAG_FEW_LIT | FLAG_NEVER_LIT | FLAG_DARK


def _scene(**kw):
    args = dict(
        latitude_deg=40.0,
        longitude_deg=0.0,
        date="2026-06-21",
        n_frames=12,
        size=(32, 40),
        texture=True,
        multicolor=True,
        material="shiny",
        noise=0.005,
        seed=21,
    )
    args.update(kw)
    return synth.sun_path_scene(**args)


def _check_contract(res, mask=None):
    n = res.normals
    flags = res.flags.astype(np.int64)
    conf = res.confidence
    nan = ~np.all(np.isfinite(n), axis=-1)
    some_nan = np.any(~np.isfinite(n), axis=-1)
    assert np.array_equal(nan, some_nan), "partly-NaN normal vectors"
    assert np.all(flags[nan] != 0), "a NaN normal without a flag saying why"
    assert np.all(nan[(flags & UNKNOWN) != 0]), "a flagged-unknown pixel with a normal"
    np.testing.assert_allclose(np.linalg.norm(n[~nan], axis=-1), 1.0, atol=1e-4)
    inside = (flags & FLAG_OUTSIDE) == 0
    assert np.all(np.isfinite(conf[inside])), "NaN confidence inside the mask"
    assert np.all((conf[inside] >= 0) & (conf[inside] <= 1))
    assert np.all(np.isnan(conf[~inside]))
    assert np.all(conf[nan & inside] == 0)
    alb = res.albedo
    assert np.all(np.isnan(alb[nan]))
    assert np.all(np.isfinite(alb[~nan]))
    if res.height is not None:
        assert np.all(np.isnan(res.height[nan]))
    if mask is not None:
        assert np.all(nan[~mask])
    for arr in (res.sky, res.diffuse):
        assert not np.any(np.isinf(arr))
    return nan


def test_near_great_circle_path():
    # Equator at the equinox: the sun crosses the zenith, its path is a great circle.
    scene = _scene(latitude_deg=0.0, date="2026-03-20")
    res = run_outdoor(scene, mesh="none")
    _check_contract(res)
    assert res.geometry.ambiguous
    # Two-fold pixels are resolved by integrability, or (without that stage) flagged.
    amb = (res.flags & FLAG_AMBIGUOUS) != 0
    assert amb.any()


def test_grazing_sun():
    # Winter sun low all day at 60 deg N, frames from 2 deg elevation.
    scene = _scene(latitude_deg=60.0, date="2026-12-10", min_elevation_deg=2.0)
    res = run_outdoor(scene, mesh="none", min_sun_elevation_deg=1.0)
    _check_contract(res)
    # A grazing sun lights most faces for a few frames only: uncertainty must show.
    assert np.nanmedian(res.confidence[res.mask]) < 0.95


def test_near_black_pixels_are_flagged():
    black = synth.Material(kd=(0.004, 0.004, 0.004), ks=0.02, sigma_alpha=0.2)
    scene = _scene(material=black, multicolor=False, texture=False)
    res = run_outdoor(scene, mesh="none")
    nan = _check_contract(res)
    obj = scene.mask & (scene.object_id == 0) if scene.object_id is not None else scene.mask
    # The near-black object: unknown (flagged) or low confidence, never confident garbage.
    flagged = nan | (res.confidence < 0.5)
    assert flagged[obj].mean() > 0.5


def test_saturated_highlights():
    # Saturation level low: the highlights clip.
    scene = _scene(saturation=0.35)
    assert scene.saturated.any()
    res = run_outdoor(scene, mesh="none")
    _check_contract(res)
    sat_px = scene.saturated.any(axis=0) & scene.mask
    # Pixels with clipped lit frames carry the flag or lost confidence.
    hit = ((res.flags & FLAG_SATURATED) != 0) | (res.confidence < 1.0)
    assert hit[sat_px].mean() > 0.5


def test_kd_parallel_to_ks():
    grey = synth.Material(kd=(0.5, 0.5, 0.5), ks=0.5, sigma_alpha=0.1)
    scene = _scene(material=grey, multicolor=False)
    res = run_outdoor(scene, mesh="none", illuminant=(1.0, 1.0, 1.0))
    _check_contract(res)
    if res.separation is not None:
        assert ((res.flags & FLAG_UNSEPARATED) != 0).any()


def test_regions_of_a_few_pixels():
    scene = _scene()
    rng = np.random.default_rng(0)
    mask = np.zeros_like(scene.mask)
    ys, xs = np.nonzero(scene.mask)
    pick = rng.choice(len(ys), size=12, replace=False)
    for y, x in zip(ys[pick], xs[pick], strict=True):
        mask[y : y + 2, x : x + 1] = True  # islands of 1-2 pixels
    mask &= scene.mask
    inp = input_from_scene(scene, with_mask=False)
    res = run_outdoor(inp, mask=mask, mesh="grid")
    _check_contract(res, mask=mask)


def test_single_day_of_six_frames():
    scene = _scene(n_frames=6)
    res = run_outdoor(scene, mesh="grid")
    nan = _check_contract(res)
    assert (~nan & scene.mask).sum() > 0.3 * scene.mask.sum()


@pytest.mark.parametrize("sky_model", ["none", "per-pixel", "normal-model"])
def test_every_sky_model_keeps_the_contract(sky_model):
    res = run_outdoor(_scene(size=(24, 32), n_frames=8), mesh="none", sky_model=sky_model)
    _check_contract(res)
    assert res.report["statistics"]["sky_model"] in (sky_model, "none")
