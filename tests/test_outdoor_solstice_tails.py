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
