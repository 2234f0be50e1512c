"""The broad-highlight refit's Rust kernel (`solargonio._core.broad_lobe_normals_core`, via
`solargonio.outdoor._broad_lobe_fit`) against its NumPy reference
(`solargonio.outdoor._broad_lobe_fit_numpy`): the same math (EQ27's lobe, robust LM per lobe
width), f64 throughout, so the same normals up to the order of the sums.
"""

from __future__ import annotations

import types

import numpy as np
import pytest
from solargonio.outdoor import _broad_lobe_fit, _broad_lobe_fit_numpy


def _lobe_set(rng, H=16, W=20, F=18):
    el = np.radians(np.linspace(10, 72, F))
    az = np.linspace(-1.5, 1.5, F)
    sun = np.stack([np.cos(el) * np.sin(az), -np.sin(el), -np.cos(el) * np.cos(az)], 1)
    sun *= rng.uniform(0.8, 1.2, (F, 1))  # the kernel normalises them, as the reference does
    base = np.array([0.0, -0.5, -0.866])
    n = base + rng.normal(0.0, 0.3, (H, W, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    # perspective rays (into the scene, z forward), 40 deg field of view
    ys, xs = np.mgrid[0:H, 0:W]
    rays = np.stack([(xs - W / 2) / W * 0.7, (ys - H / 2) / W * 0.7, np.ones((H, W))], -1)
    rays = (rays / np.linalg.norm(rays, axis=-1, keepdims=True)).astype(np.float32)
    v = -rays.astype(np.float64)
    h = sun[:, None, None, :] / np.linalg.norm(sun, axis=1)[:, None, None, None] + v[None]
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    alpha = np.arccos(np.clip(np.einsum("fhwk,hwk->fhw", h, n), -1, 1))
    cos_r = np.maximum(np.einsum("hwk,hwk->hw", v, n), 0.05)
    E = rng.uniform(0.9, 1.1, F)
    s_unit = sun / np.linalg.norm(sun, axis=1, keepdims=True)
    a = rng.uniform(0.2, 0.6, (H, W))
    b = rng.uniform(0.0, 0.1, (H, W))
    sigma = rng.choice([0.15, 0.3], (H, W))
    lum = a * E[:, None, None] * np.clip(np.einsum("fk,hwk->fhw", s_unit, n), 0, None)
    lum += b * E[:, None, None] * np.exp(-(alpha**2) / (2 * sigma**2)) / cos_r
    lum += rng.normal(0.0, 0.003, lum.shape)
    cast = rng.random(lum.shape) < 0.08  # cast shadows: the refit leaves them out
    lum[cast] *= 0.1
    lum = lum.astype(np.float32)
    valid = rng.random(lum.shape) > 0.05
    # the fit's start: the true normal tilted by a few degrees, its albedo off by 10 %
    n_fit = n + rng.normal(0.0, 0.06, n.shape)
    n_fit /= np.linalg.norm(n_fit, axis=-1, keepdims=True)
    albedo = (a * rng.uniform(0.9, 1.1, a.shape)).astype(np.float32)
    albedo[0, :3] = 0.0  # no signal to refit: the fit's normal comes back
    lum[:, 0, :3] = 0.0
    fit = types.SimpleNamespace(
        normals=n_fit.astype(np.float32), albedo=albedo, irradiance=E * 1.05
    )
    return fit, lum, valid, sun, rays


@pytest.mark.parametrize("with_view", [True, False])
def test_rust_kernel_matches_the_numpy_reference(with_view):
    rng = np.random.default_rng(21)
    fit, lum, valid, sun, rays = _lobe_set(rng)
    view = rays if with_view else None
    idx = np.flatnonzero(np.ones(lum.shape[1:], bool))
    ref = _broad_lobe_fit_numpy(fit, lum, valid, sun, view, idx, 0.003)
    got = _broad_lobe_fit(fit, lum, valid, sun, view, idx, 0.003)
    assert got.shape == ref.shape == (idx.size, 3) and got.dtype == np.float32
    start = np.asarray(fit.normals).reshape(-1, 3)
    moved = np.degrees(np.arccos(np.clip(np.sum(ref * start, -1), -1, 1)))
    assert np.median(moved) > 0.5  # the reference refits: the comparison is not start vs start
    np.testing.assert_array_equal(got[:3], start[:3])  # the failure fallback, exactly
    # the angle from the cross product (arccos of a float32 dot near 1 reads 3e-4 rad)
    g64, r64 = got.astype(np.float64), ref.astype(np.float64)
    ang = np.arctan2(np.linalg.norm(np.cross(g64, r64), axis=-1), np.sum(g64 * r64, -1))
    # f64 throughout, the sums in another order: the same normals up to float32 rounding of
    # the output (~6e-8 rad); 1e-6 rad leaves room for the 4x4 solve's rounding.
    assert ang.max() < 1e-6, ang.max()


@pytest.mark.parametrize("spilled", [False, True])
def test_broad_highlight_counts_match_the_numpy_reference(spilled, tmp_path, monkeypatch):
    # A highlight in some frames of a diffuse sequence: the counts (bright frames, and those
    # with a separated specular above BROAD_SPECULAR_LEVEL of the luminance) from the Rust
    # kernel must be the NumPy frame loop's. Both compute the same float32 values (the
    # kernel's luminance is numpy's float32 matmul, one fused multiply-add per term), so
    # equal counts are expected; a value at a threshold to the last bit could flip one
    # count, so at most 0.1 % of the pixels may differ, by one.
    from solargonio import outdoor
    from solargonio._spill import SpilledStack

    rng = np.random.default_rng(5)
    F, H, W = 16, 40, 52
    shade = np.clip(np.sin(np.linspace(0.1, np.pi - 0.1, F))[:, None, None]
                    * rng.uniform(0.2, 1.0, (1, H, W)), 0, None)  # fmt: skip
    colour = rng.uniform(0.2, 0.9, (H, W, 3))
    diffuse = (shade[..., None] * colour).astype(np.float32)
    spec = np.zeros((F, H, W), np.float32)
    lobe = rng.random((H, W)) < 0.5
    t0 = rng.integers(0, F, (H, W))
    width = rng.integers(1, 9, (H, W))  # broad (most bright frames) or brief highlights
    f = np.arange(F)[:, None, None]
    spec[(np.abs(f - t0) < width) & lobe] = 0.3
    frames = diffuse + spec[..., None] + rng.normal(0, 0.004, diffuse.shape).astype(np.float32)
    diffuse[:, :3, :5] = np.nan  # outside the mask: NaN diffuse, read as 0
    valid = rng.random((F, H, W)) > 0.05
    dlum, dvalid = outdoor._masked_luminance(frames.astype(np.float32), valid)
    want = outdoor._broad_highlight_counts_numpy(dlum, dvalid, diffuse)
    if spilled:
        monkeypatch.setattr("solargonio._spill.DEFAULT_BLOCK_BYTES", 7 * W * 3 * 4 * F)
        got = outdoor._broad_highlight_counts(
            dlum, dvalid, SpilledStack.from_array(diffuse, tmp_path)
        )
    else:
        got = outdoor._broad_highlight_counts(dlum, dvalid, diffuse)
    for g, w in zip(got, want, strict=True):
        assert g.shape == (H, W) and g.dtype == np.int32
        assert np.abs(g - w).max() <= 1 and np.mean(g != w) <= 1e-3
    # and they find what was rendered: broad highlights (width >= 6) in most bright frames
    share = got[1] / np.maximum(got[0], 1)
    broad = lobe & (width >= 6)
    assert np.mean(share[broad] > 0.3) > 0.9 and np.mean(share[~lobe] > 0.3) < 0.02
