"""Regions that span an occlusion lower their pixels' confidence (`albedo._regions_spanning_jumps`).

The integrability kernel's regions are connected through the two-fold pixels, so one region
can run across an occlusion boundary onto another object and make one choice for both. Such a
region's pixels are flagged REGION_SPANS_OCCLUSION; the pipeline marks them LOW_MARGIN and
halves their confidence. Their normals do not change.
"""

from __future__ import annotations

import numpy as np
from scenes import composite_scene
from scipy.stats import spearmanr
from solargonio.outdoor import FLAG_LOW_MARGIN, input_from_scene, run_outdoor


def test_confidence_ranks_the_error_at_65_north():
    # The bench's 96 px equinox scene at 65 N (bench_outdoor.py, seed 7).
    sc = composite_scene(65.0, "2026-03-20", 96)
    res = run_outdoor(input_from_scene(sc), mesh="none", html=False)
    fin = sc.mask & np.all(np.isfinite(res.normals), -1)
    err = np.degrees(np.arccos(np.clip(np.sum(res.normals[fin] * sc.normals[fin], -1), -1.0, 1.0)))
    rho = spearmanr(res.confidence[fin], err).statistic
    # Measured: -0.41 (+0.36 before the flag: the merged regions' wrong choices carried the
    # full two-fold confidence). Bound: below -0.2.
    assert rho < -0.2, rho
    spans = res.stage("albedo").stats["region_spans_occlusion_pixels"]
    assert spans > 0  # measured 1557
    assert ((res.flags[fin] & FLAG_LOW_MARGIN) != 0).sum() >= spans
