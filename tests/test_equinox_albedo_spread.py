"""The equinox normals' uncertainty carries the spread of the segment albedo (`_albedo_spread`).

At the equinox a pixel's out-of-plane part ``|n_p| = sqrt(1 - r^2)``, ``r = |m| / rho``, rests
on its segment's one albedo. A texture (or highlight residue, bounce) makes the albedo vary
inside the segment, and ``|m|`` rising above the segment's albedo shows by how much. Without
that term the uncertainty held only the fit's noise (about a degree) on textured objects whose
error is 15-25 deg, the same as on the level ground's 0 deg: the confidence could not rank the
error.
"""

from __future__ import annotations

import numpy as np
from scenes import composite_scene, equinox_stage
from scipy.stats import spearmanr
from solargonio import albedo
from solargonio.albedo import ALBEDO_SPREAD_MAX, ALBEDO_SPREAD_MIN, _albedo_spread


def _ang(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))


def test_spread_reads_the_texture_above_the_albedo():
    rng = np.random.default_rng(3)
    H, W = 40, 40
    r = rng.uniform(0.3, 1.0, (H, W))
    segment = np.zeros((H, W), np.int32)
    segment[:, :20] = 1  # uniform albedo 0.5: |m| <= rho everywhere
    segment[:, 20:] = 2  # texture x 1.6 on half of its pixels (stripes), the albedo 0.5
    segment[:2, :2] = 0  # a small part of material 1
    material = np.where(segment == 2, 1, 0).astype(np.int32)
    material[:2, :2] = 1
    texture = np.where((np.arange(W)[None, :] % 6 < 3) & (segment == 2), 1.6, 1.0)
    mag = 0.5 * r * texture
    alb = np.full((H, W), 0.5)
    curved = np.ones((H, W), bool)
    curved[10, 10] = False
    s = _albedo_spread(mag, alb, curved, segment, material)
    assert s[10, 10] == 0.0  # not curved: no term
    # Uniform: no pixel above the albedo, the floor.
    assert np.allclose(s[5:, :20][curved[5:, :20]], ALBEDO_SPREAD_MIN)
    # Textured: |m| / rho = r x 1.6 on half the pixels, r ~ U(0.3, 1): a tenth of all lies
    # above 1.6 - 0.224 (0.5 (1.6 - x) / 1.12 = 0.1), so the spread is 0.376 up to sampling.
    assert 0.3 <= s[20, 30] <= 0.45, s[20, 30]
    assert s[20, 30] <= ALBEDO_SPREAD_MAX
    # The small part takes its material's (segment 2's) spread.
    assert np.isclose(s[0, 0], s[20, 30])


def test_uncertainty_ranks_the_error_on_a_textured_scene(monkeypatch):
    sc = composite_scene(40.0, "2026-03-20", 64, seed=7)

    def rank(eq):
        n = eq.normals
        fin = sc.mask & np.all(np.isfinite(n), -1)
        e = _ang(n, sc.normals)[fin]
        return float(spearmanr(eq.uncertainty_deg[fin], e).statistic), e.mean()

    after, mae_after = rank(equinox_stage(sc))
    monkeypatch.setattr(albedo, "_albedo_spread", lambda mag, *a: np.zeros(mag.shape))
    before, mae_before = rank(equinox_stage(sc))
    # The normals do not change, only their uncertainty.
    assert mae_after == mae_before
    # Measured (64 px, 40 N, seed 7, 2537 returned pixels, MAE 8.46 deg): Spearman(uncertainty,
    # error) 0.39 -> 0.74. Bounds: clearly positive and clearly better than without the term.
    assert after > 0.6, (before, after)
    assert after > before + 0.2, (before, after)


def test_height_weights_keep_the_noise_term_at_the_equinox():
    from types import SimpleNamespace

    from solargonio.outdoor import _height_weights

    unc = np.array([[20.0, 2.0, np.nan]])
    noise = np.array([[1.0, 2.0, np.nan]])
    conf = 0.5 / (1.0 + (np.nan_to_num(unc, nan=90.0) / 5.0) ** 2)  # a halved prior pixel
    # Without the equinox stage: the confidence itself.
    assert np.allclose(_height_weights(conf, unc, None), conf)
    eq = SimpleNamespace(result=SimpleNamespace(noise_uncertainty_deg=noise))
    w = _height_weights(conf, unc, eq)
    # The uncertainty term swapped for the noise's (the other factors, here 0.5, kept).
    assert np.isclose(w[0, 0], 0.5 / (1.0 + (1.0 / 5.0) ** 2))
    assert np.isclose(w[0, 1], conf[0, 1])
    assert np.isclose(w[0, 2], conf[0, 2])  # unknown uncertainty: left as it was


def test_noise_uncertainty_is_the_part_without_the_spread():
    sc = composite_scene(40.0, "2026-03-20", 48, seed=7)
    eq = equinox_stage(sc)
    u, n = eq.uncertainty_deg, eq.noise_uncertainty_deg
    fin = np.isfinite(u)
    assert np.array_equal(fin, np.isfinite(n))
    assert np.all(n[fin] <= u[fin] + 1e-4)
    # On the curved two-fold pixels the texture's spread adds to the noise: measured on this
    # 48 px scene (108 pixels) medians 6.1 -> 11.9 deg; bound 1.5x.
    curved = fin & eq.ambiguous & ((eq.flags & albedo.EquinoxFlag.PLANAR) == 0)
    assert np.median(u[curved]) > 1.5 * np.median(n[curved]), (
        np.median(n[curved]),
        np.median(u[curved]),
    )


def test_spread_without_curved_segments():
    # No curved pixel in a segment (a render where every segment is planar or the ground):
    # zeros, no error; small parts alone take the cap (no segment of their material to go by).
    segment = np.zeros((6, 6), np.int32)
    material = np.zeros((6, 6), np.int32)
    mag = np.full((6, 6), 0.3)
    alb = np.full((6, 6), 0.5)
    none = _albedo_spread(mag, alb, np.zeros((6, 6), bool), segment, material)
    assert np.all(none == 0.0)
    small = _albedo_spread(mag, alb, np.ones((6, 6), bool), segment, material)
    assert np.all(small == ALBEDO_SPREAD_MAX)
