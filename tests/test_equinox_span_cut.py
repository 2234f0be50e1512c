"""Regions that span an occlusion are cut there and decided again (`albedo._span_cut`).

The integrability kernel's regions are connected through the two-fold pixels, so one region
can run across an occlusion boundary onto another object and make one choice for both
(`albedo._regions_spanning_jumps`). `equinox_normals(span_cut=True)` runs the kernel again with
such a region's direction-jump pixels cut out of its mask: the surfaces on either side become
regions of their own; the cut pixels are unknown (UNDECIDED). Regions that span nothing are
left as they were (none spans on the Mitsuba equinox renders, where cutting every jump made
the automatic mask worse).
"""

from __future__ import annotations

import numpy as np
from scenes import composite_scene, equinox_stage
from solargonio.albedo import EquinoxFlag
from solargonio.outdoor import input_from_scene, run_outdoor


def _ang(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


def _scores(eq, sc):
    """MAE [deg] over the returned mask pixels and the share of the returned two-fold pixels
    (candidates > 5 deg apart) on the candidate nearer the truth."""
    n = eq.normals
    fin = sc.mask & np.all(np.isfinite(n), -1)
    n1, n2 = np.nan_to_num(eq.n1), np.nan_to_num(eq.n2)
    truth_is_1 = np.sum(n1 * sc.normals, -1) >= np.sum(n2 * sc.normals, -1)
    chose_1 = np.sum(np.nan_to_num(n) * n1, -1) >= np.sum(np.nan_to_num(n) * n2, -1)
    sel = eq.ambiguous & fin & (_ang(n1, n2) > 5.0)
    return float(_ang(n, sc.normals)[fin].mean()), float((truth_is_1 == chose_1)[sel].mean())


def test_cut_regions_choose_better_at_65_north():
    sc = composite_scene(65.0, "2026-03-20", 64, seed=11)
    before = equinox_stage(sc, span_cut=False)
    after = equinox_stage(sc, span_cut=True)
    mae0, right0 = _scores(before, sc)
    mae1, right1 = _scores(after, sc)
    info = after.report["span_cut"]
    assert info["regions"] >= 1 and info["cut_pixels"] > 0, info  # measured 2 regions, 60 px
    # Measured: MAE 37.54 -> 32.07 deg, right 0.684 -> 0.766 (the cut regions' surfaces take
    # their own choice). Bounds: 2 deg and 0.04 better, well above the noise of a 64 px scene
    # (these are deterministic runs; the bounds leave room for small changes elsewhere).
    assert mae1 < mae0 - 2.0, (mae0, mae1)
    assert right1 > right0 + 0.04, (right0, right1)
    # The cut pixels are unknown and flagged, never a guess.
    two_fold_unknown = after.ambiguous & ~np.all(np.isfinite(after.normals), -1)
    undecided = (after.flags & EquinoxFlag.UNDECIDED) != 0
    assert np.all(undecided[two_fold_unknown])


def test_nothing_changes_where_no_region_spans():
    # At 0 N (64 px, seed 7) no region spans an occlusion: the cut must not run.
    sc = composite_scene(0.0, "2026-03-20", 64, seed=7)
    before = equinox_stage(sc, span_cut=False)
    after = equinox_stage(sc, span_cut=True)
    assert after.report["span_cut"]["cut_pixels"] == 0
    np.testing.assert_array_equal(before.normals, after.normals)
    np.testing.assert_array_equal(before.flags, after.flags)


def test_pipeline_right_share_at_65_north_seed_11():
    # The bench's 96 px equinox scene at 65 N, seed 11 (bench/equinox_seeds.py): the seed
    # whose regions spanned the most (right 0.817 before the cut).
    sc = composite_scene(65.0, "2026-03-20", 96, seed=11)
    res = run_outdoor(input_from_scene(sc), mesh="none", html=False)
    pole = np.asarray(res.geometry.pole, np.float64)
    n = np.asarray(res.normals, np.float64)
    fin = sc.mask & np.all(np.isfinite(n), -1)
    mirrored = n - 2.0 * (n @ pole)[..., None] * pole
    err, err_mirror = _ang(n, sc.normals), _ang(mirrored, sc.normals)
    sel = np.asarray(res.fit.ambiguous) & fin
    # As bench/equinox_seeds.py: right unless the mirror is nearer and > 5 deg away.
    right = float(((err <= err_mirror) | (_ang(n, mirrored) <= 5.0))[sel].mean())
    # Measured 0.899 (0.817 without the cut). Bound: 0.87.
    assert right > 0.87, right
