"""The equinox stage's local integrability check (`solargonio.albedo._local_integrability`).

A kernel region merged across the path plane's crossing (a gap in the boundary band: the
candidates' separation never drops below ``tau`` where the segment albedo is off) takes one
choice for both sides, so one side is on the wrong candidate. Each pixel's own window of cells,
in which no neighbour's choice enters, checks that choice; where it prefers the other candidate
with significance the pixel is flagged LOCALLY_CONTRADICTED and its confidence lowered (the
pipeline's LOW_MARGIN). Its normal is kept: measured on the bench scenes, the check alone is
not reliable enough to make pixels unknown (at 40 N most contradicted pixels were on the right
candidate with an |n_p| error; bench/pbr/RESULTS.md).
"""

from __future__ import annotations

import numpy as np
from scenes import composite_scene, equinox_stage
from solargonio.albedo import EquinoxFlag, _local_integrability
from solargonio.outdoor import input_from_scene


def _sphere_pair(size, pole):
    """A sphere cap's normals (orthographic, facing the camera) and its mirror images about
    the plane with normal ``pole``; n1 on the pole's side."""
    v, u = (np.mgrid[0:size, 0:size] + 0.5) / size * 2.0 - 1.0
    r2 = u * u + v * v
    inside = r2 < 0.8
    n = np.stack([u, v, -np.sqrt(np.clip(1.0 - r2, 0.0, None))], -1)
    n[~inside] = np.nan
    d = n @ pole
    mirror = n - 2.0 * d[..., None] * pole
    n1 = np.where((d >= 0)[..., None], n, mirror)
    n2 = np.where((d >= 0)[..., None], mirror, n)
    return n1, n2, n, inside, d


def test_local_evidence_picks_the_integrable_candidate_of_a_sphere():
    rng = np.random.default_rng(1)
    pole = np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3])
    n1, n2, truth, inside, d = _sphere_pair(64, pole)
    # 1 deg of noise on the candidates (a fit's in-plane error), kept mirror-consistent.
    noise = rng.normal(scale=np.radians(1.0), size=n1.shape)
    n1 = n1 + noise
    n1 /= np.linalg.norm(n1, axis=-1, keepdims=True)
    n2 = n1 - 2.0 * (n1 @ pole)[..., None] * pole
    two_fold = inside & (np.abs(d) > np.sin(np.radians(5.0)))
    segment = np.where(inside, 1, 0).astype(np.int32)
    sep = np.degrees(np.arccos(np.clip(np.sum(n1 * n2, -1), -1, 1)))
    choice, z, margin = _local_integrability(n1, n2, two_fold, segment, cut=sep < 10.0)
    true_choice = np.where(d >= 0, 1, 2)
    strong = two_fold & (z >= 3.0) & (margin >= 0.1)
    # The wrong set of a sphere has curl ~ x y in the pole's frame: the evidence vanishes near
    # the two axes and drowns in the noise toward the rim, so only part of the sphere is
    # decided locally (measured 23 %), but where it is, it is right (measured 100 %; with the
    # kernel's n_z^2 weighting instead of the noise variance 88 %: it prefers the more frontal
    # candidate). Bounds: 15 % of the two-fold pixels, 99 % right.
    assert strong.sum() >= 0.15 * two_fold.sum(), strong.sum() / two_fold.sum()
    assert np.mean(choice[strong] == true_choice[strong]) >= 0.99


def test_local_evidence_is_silent_on_a_separable_surface():
    # z = F(x) + G(y) mirrored about the x-z plane, (p, q) -> (p, -q): both sets are
    # integrable (Onn and Bruckstein's exception), so no window may claim significance.
    size = 48
    y, x = np.mgrid[0:size, 0:size] / size
    p, q = 0.8 * np.cos(3.0 * x), 0.6 * np.sin(2.0 * y) + 0.3
    n1 = np.stack([p, q, -np.ones_like(p)], -1)
    n1 /= np.linalg.norm(n1, axis=-1, keepdims=True)
    n2 = n1 * np.array([1.0, -1.0, 1.0])
    two_fold = np.ones((size, size), bool)
    _, z, margin = _local_integrability(n1, n2, two_fold, np.ones((size, size), np.int32))
    assert not np.any((z >= 3.0) & (margin >= 0.1))


def _equinox_65(local_check):
    # Without the span cut (`albedo._span_cut`): it re-decides this scene's region that spans
    # an occlusion (MAE 11.31 -> 5.68 deg) and leaves no pixel for the check to contradict;
    # the check is tested where a region's choice is wrong.
    sc = composite_scene(65.0, "2026-03-20", 64, realism=False)
    return sc, equinox_stage(sc, local_check=local_check, span_cut=False)


def test_contradicted_pixels_are_flagged_and_less_confident():
    sc, on = _equinox_65(True)
    _, off = _equinox_65(False)
    pole = on.fit.pole
    flagged = (on.flags & EquinoxFlag.LOCALLY_CONTRADICTED) != 0
    assert flagged.any()
    assert not ((off.flags & EquinoxFlag.LOCALLY_CONTRADICTED) != 0).any()
    # The check changes no normal.
    np.testing.assert_array_equal(on.normals, off.normals)
    # The flagged pixels are on the wrong candidate (the mirror about the path plane closer to
    # the truth) more often than the other decided two-fold pixels. Measured on this 64 px
    # lat 65 composite scene: all flagged pixels against 66 % of the rest (this small scene's
    # regions are mostly merged across the path plane). Bounds: 80 % and 0.2 above the rest.
    fin = sc.mask & np.all(np.isfinite(on.normals), -1) & on.ambiguous

    def wrong_rate(sel):
        n, t = on.normals[sel], sc.normals[sel]
        e = np.degrees(np.arccos(np.clip(np.sum(n * t, -1), -1, 1)))
        m = n - 2.0 * (n @ pole)[:, None] * pole
        em = np.degrees(np.arccos(np.clip(np.sum(m * t, -1), -1, 1)))
        return float(np.mean(em < e))

    flagged_rate, rest_rate = wrong_rate(fin & flagged), wrong_rate(fin & ~flagged)
    assert flagged_rate >= 0.8, flagged_rate
    assert flagged_rate >= rest_rate + 0.2, (flagged_rate, rest_rate)


def test_pipeline_lowers_the_confidence_of_contradicted_pixels():
    from solargonio.outdoor import FLAG_LOW_MARGIN, run_outdoor

    sc = composite_scene(65.0, "2026-03-20", 64, realism=False)
    res = run_outdoor(input_from_scene(sc), mesh="none", html=False)
    assert res.stage("albedo").stats["locally_contradicted_pixels"] > 0
    eq_flags = res.ambiguity.flags  # the equinox stage's resolution
    from solargonio.ambiguity import AmbiguityFlag

    low = (res.flags & FLAG_LOW_MARGIN) != 0
    marked = (np.asarray(eq_flags) & AmbiguityFlag.UNDECIDED) != 0
    kept = marked & np.all(np.isfinite(res.normals), -1)
    # Contradicted pixels keep their normal but are flagged LOW_MARGIN (confidence halved).
    assert kept.any() and np.all(low[kept])
