"""Pieces of a region neither integrability nor the sky decides stay unknown (`albedo._decide`).

A piece (integrability region x segment) smaller than ``min_piece_pixels`` in a region the
kernel calls undecided used to keep the kernel's refined per-pixel guess, returned as an answer
with nothing significant behind it; on the bench's 0 N equinox scenes those guesses were mostly
the wrong candidate. Now they are unknown (NaN) and flagged UNDECIDED like the bigger pieces.
"""

from __future__ import annotations

import numpy as np
from scenes import composite_scene, equinox_stage
from solargonio.albedo import EquinoxFlag


def test_no_answer_without_a_decision_at_the_equator():
    sc = composite_scene(0.0, "2026-03-20", 64, seed=8, realism=False)
    eq = equinox_stage(sc)
    regions = {int(r["label"]): r for r in eq.resolution.region_table}
    rows = eq.report["region_decisions"]
    # No piece keeps the kernel's choice (choice 0) in a region the kernel left undecided.
    kept = [r for r in rows if r["choice"] == 0 and r["region"] > 0]
    assert all(not regions[r["region"]]["undecided"] for r in kept)
    small = [r for r in rows if r["decided_by"] == "undecided (small piece)"]
    assert sum(r["pixels"] for r in small) > 50  # this scene has such pieces (measured 314 px)
    undecided = (eq.flags & EquinoxFlag.UNDECIDED) != 0
    assert not np.any(np.isfinite(eq.normals[undecided]))
    # The returned two-fold pixels: the wrong candidate (the mirror about the path plane closer
    # to the truth by 2 deg) on 5 of 117 pixels (0.957 right); with the small pieces' guesses
    # kept, 51 of 431 (0.882). Bound: 0.92.
    pole = eq.fit.pole
    fin = sc.mask & np.all(np.isfinite(eq.normals), -1) & eq.ambiguous
    n, t = eq.normals[fin].astype(np.float64), sc.normals[fin]
    e = np.degrees(np.arccos(np.clip(np.sum(n * t, -1), -1, 1)))
    m = n - 2.0 * (n @ pole)[:, None] * pole
    em = np.degrees(np.arccos(np.clip(np.sum(m * t, -1), -1, 1)))
    assert np.mean(~(em + 2.0 < e)) >= 0.92, np.mean(~(em + 2.0 < e))


def test_small_kernel_regions_need_their_own_margin():
    # The kernel flags a region below its min_region_pixels SMALL_REGION (not UNDECIDED) and
    # leaves it to its per-pixel refinement; where the region's own integrals are not
    # significant that choice must not stand as "integrability". This 64 px scene at 40 N has
    # two such pieces (18 and 16 px, measured) that used to.
    sc = composite_scene(40.0, "2026-03-20", 64, seed=7, realism=False)
    eq = equinox_stage(sc)
    regions = {int(r["label"]): r for r in eq.resolution.region_table}
    weak = [
        r
        for r in eq.report["region_decisions"]
        if r["region"] > 0
        and regions[r["region"]]["small"]
        and (regions[r["region"]]["margin"] < 0.1 or regions[r["region"]]["significance"] < 3.0)
    ]
    assert sum(r["pixels"] for r in weak) >= 30  # the scene has them
    assert not [r for r in weak if r["decided_by"] == "integrability"]
    undecided = (eq.flags & EquinoxFlag.UNDECIDED) != 0
    assert not np.any(np.isfinite(eq.normals[undecided]))
