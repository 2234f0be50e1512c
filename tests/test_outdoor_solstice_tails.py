"""The solstice error's tails (issue 5, target MAE <= 3 deg): pixels the data cannot determine
are unknown and flagged, not returned wrong (bench/pbr/RESULTS.md, "solstice tails").

Scenes: `solargonio.synth.sun_path_scene` with noise, sky, ground bounce, cast shadows, texture
and several body colours (48 x 64, 16 frames: the small form of the bench's scenes).
"""

from __future__ import annotations

import numpy as np
import pytest
from solargonio import sky, synth
from solargonio.normals import FitFlag
from solargonio.outdoor import (
    FLAG_NEVER_LIT,
    FLAG_PRIOR_ONLY,
    FLAG_SKY_FALLBACK,
    input_from_scene,
    run_outdoor,
)


def _scene(lat, date="2026-06-21", size=(48, 64), seed=11):
    return synth.sun_path_scene(
        latitude_deg=lat,
        longitude_deg=0.0,
        date=date,
        n_frames=16,
        size=size,
        texture=True,
        multicolor=True,
        material="shiny",
        noise=0.005,
        seed=seed,
    )


def _err(n, truth, sel):
    return np.degrees(np.arccos(np.clip(np.sum(n[sel] * truth[sel], -1), -1.0, 1.0)))


@pytest.mark.parametrize("lat", [0.0, 40.0])
def test_two_fold_pixels_on_a_solstice_path_are_unknown(lat):
    scene = _scene(lat)
    res = run_outdoor(input_from_scene(scene), mesh="none")
    assert res.geometry.ambiguous is False
    prior_only = (res.flags & FLAG_PRIOR_ONLY) != 0
    fit_flags = np.asarray(res.fit.flags).astype(np.int64)
    from_prior = scene.mask & ((fit_flags & int(FitFlag.ALBEDO_FROM_PRIOR)) != 0)
    # Exactly the pixels whose pole component the normals kernel took from its albedo prior.
    assert prior_only.any()
    np.testing.assert_array_equal(prior_only, from_prior)
    assert np.all(np.isnan(res.normals[prior_only]))
    assert np.all(np.isnan(res.albedo[prior_only]))
    assert np.all(res.confidence[prior_only] == 0)
    assert res.report["statistics"]["prior_only_pixels"] == int(prior_only.sum())
    # Why unknown is right: the fit's answer there was far worse than what is returned
    # (measured 26-32 deg against 4.5-5.3 deg on these scenes; the bound 2.5x leaves room for
    # noise while failing if the prior's readings were as good as the rest).
    fit_n = np.asarray(res.fit.normals)
    had = prior_only & np.all(np.isfinite(fit_n), -1)
    returned = scene.mask & np.all(np.isfinite(res.normals), -1)
    assert had.sum() >= 10
    assert (
        _err(fit_n, scene.normals, had).mean()
        > 2.5 * _err(res.normals, scene.normals, returned).mean()
    )


def test_equinox_path_keeps_its_two_fold_pixels_for_the_equinox_stage():
    # Near a great circle the two-fold pixels are most of the image and the albedo stage
    # decides them (its own evidence, flags AMBIGUOUS / GROUND_PRIOR): PRIOR_ONLY is not used.
    scene = _scene(40.0, date="2026-03-20", size=(32, 40))
    res = run_outdoor(input_from_scene(scene), mesh="none")
    assert res.geometry.ambiguous is True
    assert not ((res.flags & FLAG_PRIOR_ONLY) != 0).any()
    assert res.report["statistics"]["prior_only_pixels"] == 0
    assert res.report["statistics"]["borrowed_sky_pixels"] == 0


def test_pixels_with_a_borrowed_sky_are_unknown():
    # Pixels the first fit gave no normal take the nearest pixel's sky term (SOURCE_NEAREST);
    # their normal is unknown (NaN, flag SKY_FALLBACK) on a well-conditioned path.
    scene = _scene(0.0, seed=7)
    res = run_outdoor(input_from_scene(scene), mesh="none")
    borrowed = scene.mask & (res.sky_estimate.source == sky.SOURCE_NEAREST)
    assert borrowed.sum() >= 20
    assert np.all(np.isnan(res.normals[borrowed]))
    assert np.all((res.flags[borrowed] & FLAG_SKY_FALLBACK) != 0)
    assert np.all(res.confidence[borrowed] == 0)
    assert res.report["statistics"]["borrowed_sky_pixels"] == int(borrowed.sum())
    # Measured on this scene: the fit's normals there 16.0 deg off against 4.8 for the
    # returned ones; the test fails if they were within 2x of the rest.
    fit_n = np.asarray(res.fit.normals)
    had = borrowed & np.all(np.isfinite(fit_n), -1)
    returned = scene.mask & np.all(np.isfinite(res.normals), -1)
    assert had.sum() >= 20
    assert (
        _err(fit_n, scene.normals, had).mean()
        > 2.0 * _err(res.normals, scene.normals, returned).mean()
    )


def test_up_reading_beside_a_ground_facing_neighbour_is_bounce_lit():
    # The same sequence read two ways (bench/pbr/RESULTS.md): a level, dark surface in the sun,
    # or a bright ground-facing one lit by the ground's bounce alone. Built directly: a level
    # striped ground (albedo 0.10 / 0.16: texture, no ground-facing neighbour: kept) and, in
    # its other half, a ground-facing object side (n.u = -0.6, albedo 0.5, sunlit: known) whose
    # lowest row the fit read as level with albedo 0.5 * 0.2 * (1 + 0.6) / 2 = 0.08.
    from solargonio.outdoor import _bounce_lit_by_neighbours

    up = np.array([0.0, -1.0, 0.0])  # camera looking horizontally: the zenith is -y
    el = np.radians(np.linspace(15, 75, 12))
    az = np.linspace(-1.2, 1.2, 12)
    # the sun behind the camera (s_z < 0), climbing from 15 to 75 deg
    sun = np.stack([np.cos(el) * np.sin(az), -np.sin(el), -np.cos(el) * np.cos(az)], 1)
    E = np.ones(12)
    H, W = 12, 16
    normals = np.zeros((H, W, 3))
    normals[:] = up
    albedo = np.where(np.arange(W)[None] % 4 < 2, 0.10, 0.16) * np.ones((H, 1))
    down = np.array([0.0, 0.6, -0.8])  # n.u = -0.6, facing the camera
    normals[:5, 8:] = down
    albedo[:5, 8:] = 0.5
    albedo[5, 8:] = 0.5 * 0.2 * (1 + 0.6) / 2  # the misread row, directly below the object
    ground_curve = np.clip(sun @ up, 0, None)  # what a level reading and the bounce both show
    lum = np.einsum("hw,f->fhw", albedo, E * ground_curve)
    lum[:, :5, 8:] = 0.5 * np.clip(sun @ down, 0, None)[:, None, None]
    assert np.clip(sun @ down, 0, None).max() > 0.2  # the side is sunlit (its normal known)
    lum += np.random.default_rng(3).normal(0.0, 0.002, lum.shape)  # sensor noise
    valid = np.ones((12, H, W), bool)
    known = np.ones((H, W), bool)
    out = _bounce_lit_by_neighbours(lum, valid, sun, E, up, albedo, known, normals)
    assert out[5, 8:].all()  # continued by the ground-facing side above
    # the striped level ground beyond the window stays; beside the object (columns 5-7) its
    # albedo 0.10 / 0.16 reads as 0.63 / 1.0 bounce-lit against the side's 0.5: flagged too
    # (the same curve: documented in `_bounce_lit_by_neighbours`)
    assert not out[:, :4].any()
    assert not out[:5, 8:].any()  # the object's sunlit side is not an up reading
    assert not out[8:, 8:].any()  # beyond the neighbour window (3 px) nothing changes


def test_bounce_lit_verdict_carries_over_the_rest_of_the_underside():
    # An underside six rows deep read as level (the bounce alone lights it: the ground's
    # curve), below a ground-facing sunlit side. The neighbour test reaches 3 rows from the
    # side; the rest of the underside is found only by carrying the verdict to neighbours that
    # read as level with a continuing albedo, never into the level ground found from its own
    # sequences (`level`), never to a reading that is not level, and not at all without `level`.
    from solargonio.outdoor import BOUNCE_GROW_STEPS, _bounce_lit_by_neighbours

    up = np.array([0.0, -1.0, 0.0])  # camera looking horizontally: the zenith is -y
    el = np.radians(np.linspace(15, 75, 12))
    az = np.linspace(-1.2, 1.2, 12)
    sun = np.stack([np.cos(el) * np.sin(az), -np.sin(el), -np.cos(el) * np.cos(az)], 1)
    E = np.ones(12)
    H, W = 16, 16
    rng = np.random.default_rng(5)
    normals = np.zeros((H, W, 3))
    normals[:] = up
    albedo = np.where(np.arange(W)[None] % 4 < 2, 0.10, 0.16) * np.ones((H, 1))  # level ground
    down = np.array([0.0, 0.6, -0.8])  # n.u = -0.6, facing the camera
    side, under = (slice(0, 5), slice(4, 12)), (slice(5, 11), slice(4, 12))
    normals[side] = down
    albedo[side] = 0.5
    # the underside's reading: 0.5 * 0.2 * (1 + 0.6) / 2 = 0.08, with +-8 % texture
    albedo[under] = 0.08 * rng.uniform(0.92, 1.08, (6, 8))
    tilted = np.array([0.0, -0.6, -0.8])  # n.u = 0.6: not a level reading
    normals[9, 7] = tilted
    ground_curve = np.clip(sun @ up, 0, None)
    lum = np.einsum("hw,f->fhw", albedo, E * ground_curve)
    lum[:, side[0], side[1]] = 0.5 * np.clip(sun @ down, 0, None)[:, None, None]
    lum += rng.normal(0.0, 0.002, lum.shape)
    valid = np.ones((12, H, W), bool)
    known = np.ones((H, W), bool)
    level = np.ones((H, W), bool)
    level[side] = level[under] = False  # the level test finds the ground, not the underside
    args = (lum, valid, sun, E, up, albedo, known, normals)
    alone = _bounce_lit_by_neighbours(*args)
    grown = _bounce_lit_by_neighbours(*args, level=level)
    assert alone[5:8, 4:12].all()  # within the neighbour window (3 px) of the side
    assert not alone[8:11, 4:12].any()  # beyond it: returned as level, 100-150 deg off
    deep = np.zeros((H, W), bool)
    deep[8:11, 4:12] = True
    deep[9, 7] = False
    assert BOUNCE_GROW_STEPS >= 3
    assert grown[deep].all()  # the rest of the underside
    assert not grown[9, 7]  # a reading that is not level is not carried to
    assert not grown[11:, :].any()  # the level ground below is not (albedo 0.10: within 1.3x)
    np.testing.assert_array_equal(grown & ~deep, alone)  # nothing else changes
    # Without the level map the ground below would be taken: that is what `level` prevents.
    no_level = _bounce_lit_by_neighbours(*args, level=np.zeros((H, W), bool))
    assert no_level[11, 4:12].any()


def test_bounce_lit_undersides_are_unknown_end_to_end():
    scene = _scene(0.0)
    res = run_outdoor(input_from_scene(scene), mesh="none")
    n_flagged = res.report["statistics"]["bounce_lit_pixels"]
    assert n_flagged >= 20
    fit_n = np.asarray(res.fit.normals)
    returned = scene.mask & np.all(np.isfinite(res.normals), -1)
    # Which pixels: NEVER_LIT, NaN, and up-facing readings of the fit
    never = scene.mask & ((res.flags & FLAG_NEVER_LIT) != 0) & np.all(np.isfinite(fit_n), -1)
    assert np.all(np.isnan(res.normals[never]))
    # Measured on this scene: the flagged pixels' fit normals 45.5 deg off against 4.5 for
    # the returned ones (the bound 4x fails if the test took good pixels)
    assert (
        _err(fit_n, scene.normals, never).mean()
        > 4.0 * _err(res.normals, scene.normals, returned).mean()
    )


def test_grazing_reading_far_brighter_than_its_surface_is_unknown():
    # A Lambertian fit can trade albedo for angle: a pixel read as seeing the sun only near
    # grazing (max n.s 0.35-0.5) with 3x the albedo of the surface around it. The scene-wide test
    # (max n.s < 0.35, albedo > 1.5x the 95th percentile) does not take it; the local reading
    # does, and leaves a grazing pixel of its surface's albedo and the bright sunlit ones alone.
    from solargonio.outdoor import _grazing_only_evidence

    sun = np.array([[0.0, -0.6, -0.8], [0.3, -0.5, -0.81], [-0.3, -0.5, -0.81]])
    sun /= np.linalg.norm(sun, axis=1, keepdims=True)
    H, W = 20, 20
    normals = np.zeros((H, W, 3))
    normals[:] = [0.0, -0.6, -0.8]  # facing the sun: n.s up to 1
    albedo = np.full((H, W), 0.3)
    albedo[:, 15:] = 0.9  # another, brighter material (sets the scene's 95th percentile)
    # a normal whose best n.s is 0.35-0.5: tilted away from the sun about the x axis
    t = np.arccos(0.40)
    grazing = np.array(
        [0.0, -0.6 * np.cos(t) + 0.8 * np.sin(t), -0.8 * np.cos(t) - 0.6 * np.sin(t)]
    )
    assert 0.35 < np.max(sun @ grazing) < 0.5
    normals[5, 5] = grazing
    albedo[5, 5] = 0.9  # 3x its surface
    normals[12, 5] = grazing
    albedo[12, 5] = 0.35  # its surface's albedo: a real grazing pixel
    valid = np.ones((3, H, W), bool)
    known = np.ones((H, W), bool)
    scene_wide = _grazing_only_evidence(normals, sun, valid, albedo, known)
    local = _grazing_only_evidence(normals, sun, valid, albedo, known, local=True)
    assert not scene_wide.any()
    assert local[5, 5]
    assert local.sum() == 1


def test_broad_highlight_refit_recovers_normals_a_lambertian_fit_tilts():
    # A broad, weak lobe (EQ27, sigma 0.3 rad: the bench's matte sphere) is in most lit
    # frames: no bright outlier for the Lambertian fit to reject, so its normal tilts toward
    # the half vectors. The refit with the lobe in the model (widths BROAD_LOBE_SIGMAS, the
    # true 0.3 among them) takes most of that tilt out, from the fit's start.
    from solargonio.normals import fit_normals
    from solargonio.outdoor import _broad_highlight_refit

    rng = np.random.default_rng(4)
    el = np.radians(np.linspace(12, 70, 16))
    az = np.linspace(-1.4, 1.4, 16)
    sun = np.stack([np.cos(el) * np.sin(az), -np.sin(el), -np.cos(el) * np.cos(az)], 1)
    H, W = 6, 8
    # normals facing the camera (n_z < 0) and the sky, within 35 deg of (0, -0.5, -0.87)
    base = np.array([0.0, -0.5, -0.866])
    n = base + rng.normal(0.0, 0.25, (H, W, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    v = np.array([0.0, 0.0, -1.0])  # toward the (orthographic) camera
    h = sun + v
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    alpha = np.arccos(np.clip(np.einsum("fk,hwk->fhw", h, n), -1, 1))
    cos_r = np.einsum("k,hwk->hw", v, n)
    a, b, sigma = 0.4, 0.06, 0.3
    diffuse = a * np.clip(np.einsum("fk,hwk->fhw", sun, n), 0, None)
    lum = diffuse + b * np.exp(-(alpha**2) / (2 * sigma**2)) / cos_r[None]
    lum = (lum + rng.normal(0.0, 0.002, lum.shape)).astype(np.float32)
    spec_share = (lum - diffuse) / np.maximum(lum, 1e-6)
    assert np.median(spec_share[diffuse > 0.1]) > 0.1  # broad: most lit samples carry it
    fit = fit_normals(lum, sun.astype(np.float32), irradiance=np.ones(16))
    valid = np.ones(lum.shape, bool)
    sel = np.all(np.isfinite(fit.normals), -1)

    def err(m):
        return np.degrees(np.arccos(np.clip(np.sum(m * n[sel], -1), -1, 1)))

    before = err(np.asarray(fit.normals)[sel])
    after = err(_broad_highlight_refit(fit, lum, valid, sun, None, sel, 0.002))
    # Measured: the Lambertian fit 4.9 deg off, the refit 2.0 (6 iterations per width); the
    # bounds leave room for noise and fail if the refit does not take the lobe out.
    assert before.mean() > 3.0
    assert after.mean() < 0.55 * before.mean()
