"""The weak normal component pooled over agreeing neighbours (issue 5, the solstice):
`normals.NormalsFit.weak_axis`, `normals.pool_weak_component`, `outdoor._pool_weak_components`.

Over one day ``p . s_f = sin(delta)`` for every sun direction (DESIGN.md, the sun-path note), so
each pixel's own frames fix its normal's component along the pole's tangent direction far worse
than across it: on the 96 px bench's lat 40 ground the per-pixel pole sd was 3.75 deg, 2.32
without sensor noise (bench/pbr/RESULTS.md, sol4). The tests render planes under a solstice day
with noise, fit them with the normals kernel and check that (1) the kernel's weak axis is where
the error is, (2) pooling cuts the weak error by about the pooling factor and reports an
uncertainty that matches the error it leaves, (3) creases stay sharp, whether the planes differ
across the weak axis (the strong gate) or along it (the robust gate), and (4) in the pipeline
the pooled pixels are flagged, no pixel becomes known that was not, and the error falls.
"""

from __future__ import annotations

import numpy as np
import pytest
import scenes
from scenes import CAM_NORTH_30_FROM_ENU, angle_deg, turned
from solargonio import normals as normals_mod
from solargonio import outdoor
from solargonio.errors import InputError
from solargonio.outdoor import input_from_scene, run_outdoor

CAM_FROM_ENU = CAM_NORTH_30_FROM_ENU  # looking north, 30 deg down
UP = CAM_FROM_ENU @ np.array([0.0, 0.0, 1.0])
SUN, POLE = scenes.solstice_day(CAM_FROM_ENU)
E = 0.6 + 0.4 * np.sin(np.linspace(0.15, np.pi - 0.15, len(SUN)))  # a clear day's shape


def _render_and_fit(normals: np.ndarray, seed: int, noise: float = 0.004):
    """``a E_f max(0, n.s_f)`` with striped albedo (0.15 / 0.25, the texture must not matter)
    plus Gaussian noise, fitted with the known irradiance."""
    rng = np.random.default_rng(seed)
    h, w, _ = normals.shape
    albedo = np.where((np.arange(w) // 3) % 2 == 0, 0.15, 0.25)[None, :].repeat(h, 0)
    direct = np.clip(np.einsum("fk,hwk->fhw", SUN, normals), 0, None)
    lum = albedo[None] * E[:, None, None] * direct + rng.normal(0.0, noise, direct.shape)
    return normals_mod.fit_normals(
        lum.astype(np.float32),
        SUN.astype(np.float32),
        irradiance=E,
        estimate_irradiance=False,
        noise_sigma=noise,
        min_lit=4,
    )


def _weak_error_deg(n: np.ndarray, truth: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Signed error along the unit tangent ``axis`` [deg] (gnomonic, per pixel)."""
    return np.degrees(np.sum(n * axis, -1) / np.sum(n * truth, -1))


def _pool(fit, **options):
    kw = dict(outdoor.WEAK_POOL_OPTIONS, radius=outdoor.WEAK_POOL_RADIUS)
    kw.update(options)
    return normals_mod.pool_weak_component(
        fit.normals, fit.weak_axis, fit.uncertainty_deg, fit.strong_uncertainty_deg, **kw
    )


def _tangent(axis: np.ndarray, n: np.ndarray) -> np.ndarray:
    t = axis - (axis @ n) * n
    return t / np.linalg.norm(t)


def test_weak_axis_is_where_the_error_is_and_pooling_cuts_it_honestly():
    """A level plane, 48 x 48 px, 0.4 % noise (albedo 0.15-0.25: SNR 40-60 at noon). The fit's
    weak axis is the pole's tangent direction (within 3 deg) and the error along it is over
    twice that across it. Pooled (9 x 9 window: 80 neighbours), the weak error's rms drops by
    more than 3.5x in the interior (ideal sqrt(81) = 9, capped by the prior's 0.5 deg
    tolerance: sqrt(sd^2 / 80 + 0.5^2) for the pool), the strong component is untouched, and
    the reported weak sd is within 1.5x of the rms error it leaves (an honest uncertainty)."""
    h = w = 48
    truth = np.broadcast_to(UP, (h, w, 3)).copy()
    fit = _render_and_fit(truth, seed=1)
    inner = np.zeros((h, w), bool)
    inner[5:-5, 5:-5] = True
    weak_true = _tangent(POLE, UP)
    strong_true = np.cross(UP, weak_true)
    axis_off = angle_deg(np.abs(np.sum(fit.weak_axis * weak_true, -1))[..., None], np.ones(1))
    assert np.median(axis_off[inner]) < 3.0, np.median(axis_off[inner])
    weak_before = _weak_error_deg(fit.normals, truth, weak_true)[inner]
    strong_before = _weak_error_deg(fit.normals, truth, strong_true)[inner]
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    assert rms(weak_before) > 2.0 * rms(strong_before), (rms(weak_before), rms(strong_before))

    pool = _pool(fit)
    assert pool.pooled[inner].mean() > 0.98
    weak_after = _weak_error_deg(pool.normals, truth, weak_true)[inner]
    strong_after = _weak_error_deg(pool.normals, truth, strong_true)[inner]
    assert rms(weak_after) < rms(weak_before) / 3.5, (rms(weak_before), rms(weak_after))
    assert abs(rms(strong_after) - rms(strong_before)) < 0.03 * rms(strong_before)
    reported = float(np.median(pool.weak_sd_deg[inner]))
    assert reported < float(np.median(fit.uncertainty_deg[inner])) / 3.0
    assert rms(weak_after) / 1.5 < reported < 1.5 * rms(weak_after), (reported, rms(weak_after))
    assert np.mean(pool.prior_share[inner] > 0.5) > 0.97  # (the inconsistent ones keep theirs)


@pytest.mark.parametrize(
    "turn_axis, label",
    [("weak", "across the weak axis (the strong gate)"), ("strong", "along it (the robust gate)")],
)
def test_crease_stays_sharp(turn_axis, label):
    """Two planes meeting at a vertical crease, the right one turned 30 deg from level: about
    the weak axis (so they differ across it, in the strong component) or about the strong axis
    (they differ only along the weak axis, which no strong-component gate sees). Within 2 px of
    the crease the pooled normals stay on their own plane (mean error no worse than before, and
    the mean signed weak error within 0.5 deg: a blur would pull each side ~15 deg toward the
    other), and the weak error there still falls."""
    h, w = 40, 48
    weak_true = _tangent(POLE, UP)
    strong_true = np.cross(UP, weak_true)
    right = turned(UP, 30.0, weak_true if turn_axis == "weak" else strong_true)
    truth = np.where((np.arange(w) < w // 2)[None, :, None], UP, right)
    truth = np.broadcast_to(truth, (h, w, 3)).copy()
    fit = _render_and_fit(truth, seed=2)
    pool = _pool(fit)
    crease = np.zeros((h, w), bool)
    crease[5:-5, w // 2 - 2 : w // 2 + 2] = True
    crease &= np.isfinite(fit.normals[..., 0])
    assert crease.sum() > 100
    before = angle_deg(fit.normals, truth)[crease]
    after = angle_deg(pool.normals, truth)[crease]
    assert after.mean() <= before.mean(), (label, before.mean(), after.mean())
    for side in (np.arange(w) < w // 2, np.arange(w) >= w // 2):
        sel = crease & side[None, :]
        t = truth[sel][0]
        axis = _tangent(POLE, t)
        signed = _weak_error_deg(pool.normals[sel], truth[sel], axis)
        assert abs(signed.mean()) < 0.5, (label, signed.mean())
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    left = crease & (np.arange(w) < w // 2)[None, :]
    wb = _weak_error_deg(fit.normals[left], truth[left], _tangent(POLE, UP))
    wa = _weak_error_deg(pool.normals[left], truth[left], _tangent(POLE, UP))
    assert rms(wa) < rms(wb) / 1.5, (label, rms(wb), rms(wa))


def test_unknown_stays_unknown_and_inputs_are_checked():
    """NaN normals are copied and never pooled from; an inactive pixel keeps its reading; a
    wrong shape is an InputError naming the argument."""
    h = w = 24
    truth = np.broadcast_to(UP, (h, w, 3)).copy()
    fit = _render_and_fit(truth, seed=3)
    n = np.array(fit.normals, copy=True)
    n[10:14, 10:14] = np.nan
    active = np.ones((h, w), bool)
    active[0, :] = False
    pool = normals_mod.pool_weak_component(
        n, fit.weak_axis, fit.uncertainty_deg, fit.strong_uncertainty_deg, active
    )
    assert np.isnan(pool.normals[10:14, 10:14]).all()
    assert not pool.pooled[10:14, 10:14].any()
    np.testing.assert_array_equal(pool.normals[0], n[0])
    assert not pool.pooled[0].any()
    with pytest.raises(InputError, match="weak_axis"):
        normals_mod.pool_weak_component(
            n, fit.weak_axis[:, :5], fit.uncertainty_deg, fit.strong_uncertainty_deg
        )
    with pytest.raises(InputError, match="radius"):
        normals_mod.pool_weak_component(
            n, fit.weak_axis, fit.uncertainty_deg, fit.strong_uncertainty_deg, radius=0
        )


def test_pipeline_pools_flags_and_keeps_coverage(monkeypatch):
    """`run_outdoor` on the bench's composite scene at 40 N, solstice, 64 px: the pooling step
    (report.json ``stages.confidence.weak_pool``) flags pixels WEAK_POOLED, makes no unknown
    pixel known, raises no pooled pixel's uncertainty, and lowers the mean error (measured
    3.15 -> 2.6 deg on this scene; asserted: by more than 0.2 deg)."""
    scene = scenes.composite_scene(40.0, "2026-06-21", 64, seed=8)
    inp = input_from_scene(scene)
    monkeypatch.setattr(outdoor, "WEAK_POOL", False)
    off = run_outdoor(inp, mesh="none")
    monkeypatch.setattr(outdoor, "WEAK_POOL", True)
    on = run_outdoor(inp, mesh="none")
    known_off = np.isfinite(off.normals[..., 0])
    known_on = np.isfinite(on.normals[..., 0])
    np.testing.assert_array_equal(known_on, known_off)
    flagged = (on.flags & outdoor.FLAG_WEAK_POOLED) != 0
    assert flagged.sum() > 0.3 * known_on.sum()
    assert not flagged[~known_on].any()
    assert not ((off.flags & outdoor.FLAG_WEAK_POOLED) != 0).any()
    stats = next(s for s in on.report["stages"] if s["name"] == "confidence")["stats"]["weak_pool"]
    assert stats["pooled_pixels"] >= flagged.sum()
    assert stats["median_weak_sd_deg_after"] < stats["median_weak_sd_deg_before"]
    assert np.all(on.confidence[known_on] >= off.confidence[known_on] - 1e-6)
    sel = known_on & scene.mask
    e_off = angle_deg(off.normals[sel], scene.normals[sel]).mean()
    e_on = angle_deg(on.normals[sel], scene.normals[sel]).mean()
    assert e_on < e_off - 0.2, (e_off, e_on)
