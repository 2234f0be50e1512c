"""Ambiguity resolution by integrability (EQ51-53): synthetic candidates and real fits.

Ground truth: the sphere's normals from `solargonio.synth.sun_path_scene`; the
candidates either built exactly (truth and its mirror about a plane) or fitted
by `fit_normals` from the noisy diffuse sequence of an equinox day.
"""

from __future__ import annotations

import numpy as np
import pytest
from solargonio import synth
from solargonio.ambiguity import AmbiguityFlag, resolve_ambiguity, resolve_fit
from solargonio.errors import InputError
from solargonio.normals import fit_normals

EQUINOX = "2026-03-20"
NOISE = 0.003


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def mirror_pair(normals, pole):
    """Candidates ordered like the fits: n1 on the pole's side of the plane."""
    d = (normals @ pole)[..., None]
    mirror = normals - 2 * d * pole
    n1 = np.where(d >= 0, normals, mirror).astype(np.float32)
    n2 = np.where(d >= 0, mirror, normals).astype(np.float32)
    return n1, n2


def sphere(size=48):
    y, x = np.mgrid[0:size, 0:size]
    u = (x + 0.5) / size * 2 - 1
    v = (y + 0.5) / size * 2 - 1
    r2 = u * u + v * v
    mask = r2 < 0.8
    n = np.stack([u, v, -np.sqrt(np.clip(1 - r2, 0, None))], -1)
    n[~mask] = np.nan
    return n, mask


def right_fraction(res_normals, n1, n2, truth, sel, min_sep_deg=5.0):
    """Fraction of pixels on the better candidate, where the candidates differ."""
    sep = angle_deg(n1, n2)
    best = np.minimum(angle_deg(n1, truth), angle_deg(n2, truth))
    chosen = angle_deg(res_normals, truth)
    use = sel & (sep > min_sep_deg)
    return float((chosen[use] <= best[use] + 1e-3).mean()), int(use.sum())


@pytest.mark.parametrize("pole", [(0.3, 0.9, 0.3), (0.9, 0.2, 0.4), (0.0, 1.0, 0.0)])
def test_exact_candidates_resolved(pole):
    n, mask = sphere()
    p = np.asarray(pole) / np.linalg.norm(pole)
    n1, n2 = mirror_pair(n, p)
    res = resolve_ambiguity(n1, n2, mask)
    frac, count = right_fraction(res.normals, n1, n2, n, mask)
    assert count > 500
    # Exact candidates: everything but a few pixels at the limb must be right.
    assert frac >= 0.99, frac
    assert np.all(np.isnan(res.normals[~mask]))
    assert np.all(res.choice[~mask] == -1)
    assert set(np.unique(res.choice[mask])) <= {1, 2}
    big = res.region_table[res.region_table["pixels"] > 100]
    assert len(big) >= 1 and np.all(big["margin"] > 0.2)


def test_noisy_candidates_and_small_regions():
    # 0.25 deg of independent noise per pixel on the candidates: the region
    # decisions hold and tiny regions are flagged. (A sphere cap is close to a
    # paraboloid, z = F(x) + G(y), the method's failure case: its evidence lives
    # near the limb, and i.i.d. noise of 0.5 deg already swamps it in the smaller
    # half; the fits' errors are smoother, and the fit's data evidence helps there.)
    n, mask = sphere(64)
    p = np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3])
    rng = np.random.default_rng(0)
    noisy = n + rng.normal(0, np.radians(0.25), n.shape)
    noisy /= np.linalg.norm(noisy, axis=-1, keepdims=True)
    n1, n2 = mirror_pair(noisy, p)
    res = resolve_ambiguity(n1, n2, mask)
    decided = mask & ~res.undecided
    frac, count = right_fraction(res.normals, n1, n2, n, decided, min_sep_deg=10.0)
    assert count > 1000
    assert frac >= 0.97, frac
    weak = res.region_table[res.region_table["margin"] < 0.1]
    assert np.all(weak["undecided"] | weak["small"])
    if (res.region_table["small"]).any():
        assert np.any(res.flags & AmbiguityFlag.SMALL_REGION)


def test_separable_surface_flagged_undecided():
    # z = F(x) + G(y) with the mirror (p, q) -> (p, -q): both sets integrable,
    # the method's stated failure case; the margin must be tiny and flagged.
    size = 40
    y, x = np.mgrid[0:size, 0:size] / size
    p = 0.8 * np.cos(3 * x)
    q = 0.6 * np.sin(2 * y) + 0.3
    n = np.stack([p, q, -np.ones_like(p)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    m = np.stack([p, -q, -np.ones_like(p)], -1)
    m /= np.linalg.norm(m, axis=-1, keepdims=True)
    res = resolve_ambiguity(n.astype(np.float32), m.astype(np.float32), refine=False)
    big = res.region_table[res.region_table["pixels"] > 50]
    assert len(big) >= 1
    assert np.all(big["undecided"]) and np.all(big["margin"] < 0.1)
    assert res.undecided.mean() > 0.5


def test_fixed_pixels_are_kept():
    n, mask = sphere()
    p = np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3])
    n1, n2 = mirror_pair(n, p)
    amb = mask.copy()
    amb[:, :20] = False  # left part known
    known = np.where(amb[..., None], np.nan, n).astype(np.float32)
    res = resolve_ambiguity(n1, n2, mask, ambiguous=amb, normals=known)
    fixed = mask & ~amb
    np.testing.assert_allclose(res.normals[fixed], n[fixed], atol=1e-6)
    assert np.all(res.choice[fixed] == 0)
    assert np.all(res.flags[fixed] & AmbiguityFlag.FIXED)


@pytest.mark.parametrize("lat", [0, 40, 65])
def test_equinox_fit_then_resolve(lat):
    # Issue target: MAE <= 5 deg at the equinox with >= 98% of pixels on the right
    # candidate (counted where the candidates differ by > 5 deg).
    sc = synth.sun_path_scene(
        latitude_deg=lat, date=EQUINOX, shape="sphere", size=(64, 64), material="matte"
    )
    intensity = sc.diffuse.sum(-1)
    intensity = intensity + np.random.default_rng(0).normal(0, NOISE, intensity.shape)
    fit = fit_normals(intensity, sc.light_dirs, mask=sc.mask, view=-sc.view)
    assert fit.ambiguous[fit.valid].mean() > 0.5
    res = resolve_fit(fit)
    v = np.isfinite(res.normals[..., 0]) & sc.mask
    assert v.sum() >= 0.95 * sc.mask.sum()
    err = angle_deg(res.normals, sc.normals)[v]
    assert err.mean() <= 5.0, err.mean()
    frac, count = right_fraction(res.normals, fit.n1, fit.n2, sc.normals, v & fit.ambiguous)
    assert count > 500
    assert frac >= 0.98, frac


def test_thesis_candidates_with_irradiance_resolved():
    # The thesis pipeline: peak candidates (irradiance given) + integrability, at the
    # solstice (lat 40) where the fit says the normal is unique: the resolution must
    # reach the candidates' own accuracy on most pixels.
    from solargonio.normals import thesis_normals

    sc = synth.sun_path_scene(
        latitude_deg=40, date="2026-06-21", shape="sphere", size=(64, 64), material="matte"
    )
    intensity = sc.diffuse.sum(-1) + np.random.default_rng(1).normal(0, NOISE, sc.diffuse.shape[:3])
    th = thesis_normals(
        intensity, sc.light_dirs, mask=sc.mask, view=-sc.view, irradiance=sc.irradiance
    )
    res = resolve_fit(th)
    v = np.isfinite(res.normals[..., 0]) & sc.mask
    best = np.minimum(angle_deg(th.n1, sc.normals), angle_deg(th.n2, sc.normals))
    err = angle_deg(res.normals, sc.normals)
    on_best = (err <= best + 0.5)[v]
    assert on_best.mean() >= 0.9, on_best.mean()
    assert np.median(err[v]) <= 2.0


def test_bad_input():
    n, mask = sphere(16)
    n1 = n.astype(np.float32)
    with pytest.raises(InputError, match="n2"):
        resolve_ambiguity(n1, n1[:-1], mask)
    with pytest.raises(InputError, match="mask"):
        resolve_ambiguity(n1, n1, mask[:-1])
    with pytest.raises(InputError, match="tau_deg"):
        resolve_ambiguity(n1, n1, mask, tau_deg=0)
    with pytest.raises(InputError, match="n1"):
        resolve_ambiguity(n1[..., :2], n1, mask)
    # Degenerate but valid: one-pixel mask, identical candidates, all NaN.
    one = np.zeros_like(mask)
    one[8, 8] = True
    res = resolve_ambiguity(n1, n1, one)
    assert np.isfinite(res.normals[8, 8]).all() and np.isnan(res.normals[0, 0]).all()
    res = resolve_ambiguity(np.full_like(n1, np.nan), np.full_like(n1, np.nan))
    assert np.all(res.choice == -1)
