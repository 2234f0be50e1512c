"""`outdoor._first_pass_blocks`, the block means the first fit and the level-ground test share.

Checked against an explicit per-block loop (the definition) and for the sharing itself: the
level-ground test given the first fit's blocks returns what it returns making its own.
"""

from __future__ import annotations

import numpy as np
from solargonio import outdoor


def _loop_blocks(lum, valid, mask, b):
    F, H, W = lum.shape
    h, w = H // b, W // b
    mean = np.zeros((F, h, w))
    allv = np.zeros((F, h, w), bool)
    allm = np.zeros((h, w), bool)
    for i in range(h):
        for j in range(w):
            sl = (slice(i * b, (i + 1) * b), slice(j * b, (j + 1) * b))
            mean[:, i, j] = lum[(slice(None), *sl)].astype(np.float64).mean(axis=(1, 2))
            allv[:, i, j] = valid[(slice(None), *sl)].all(axis=(1, 2))
            allm[i, j] = mask[sl].all()
    return mean, allv, allm


def test_first_pass_blocks_are_block_means(monkeypatch):
    # 2 x 2 blocks of a 7 x 9 image (a partial last row and column, dropped).
    monkeypatch.setattr(outdoor, "FIRST_PASS_MAX_PIXELS", 16)
    rng = np.random.default_rng(4)
    lum = rng.random((5, 7, 9)).astype(np.float32)
    valid = rng.random((5, 7, 9)) > 0.1
    mask = rng.random((7, 9)) > 0.2
    lum_b, valid_b, mask_b = outdoor._first_pass_blocks(lum, valid, mask)
    mean, allv, allm = _loop_blocks(lum, valid, mask, 2)
    assert lum_b.shape == (5, 3, 4) and lum_b.dtype == np.float32 and lum_b.flags.c_contiguous
    # float32 means of 4 values in [0, 1): within a few float32 ulps of the float64 mean
    assert np.max(np.abs(lum_b - mean)) < 1e-6
    assert np.array_equal(valid_b, allv) and np.array_equal(mask_b, allm)
    assert outdoor._first_pass_blocks(lum, None, mask)[1] is None
    monkeypatch.setattr(outdoor, "FIRST_PASS_MAX_PIXELS", 10_000)
    assert outdoor._first_pass_blocks(lum, valid, mask) is None  # small image: per pixel


def test_level_ground_with_shared_blocks_is_unchanged(monkeypatch):
    # A level plane lit by a sun path (the camera looks down): the same answer whether the
    # level test makes its blocks or is given the first fit's.
    monkeypatch.setattr(outdoor, "FIRST_PASS_MAX_PIXELS", 300)
    F, H, W = 12, 40, 48
    t = np.linspace(0.2, np.pi - 0.2, F)
    sun = np.stack([np.cos(t), 0.3 * np.ones(F), -np.sin(t)], axis=1)
    sun /= np.linalg.norm(sun, axis=1, keepdims=True)
    up = np.array([0.0, 0.0, -1.0])
    rng = np.random.default_rng(5)
    albedo = 0.4 + 0.1 * rng.random((H, W))
    k = np.full(F, 0.15)
    E = np.ones(F)
    lum = albedo[None] * (E * np.clip(sun @ up, 0, None) + 0.3 * E * k)[:, None, None]
    lum = (lum + rng.normal(0, 0.002, lum.shape)).astype(np.float32)
    valid = np.ones((F, H, W), bool)
    mask = np.ones((H, W), bool)
    args = (lum, valid, sun, E, k, up, mask, 0.002, None)
    own = outdoor._level_ground_blocks(*args)
    shared = outdoor._level_ground_blocks(
        *args, blocked=outdoor._first_pass_blocks(lum, valid, mask)
    )
    for a, b in zip(own[:3], shared[:3], strict=True):
        assert np.array_equal(a, b, equal_nan=True)
    assert own[3]["block_px"] == shared[3]["block_px"] == 3
    # every one of the 13 x 16 blocks passed the level fit (then the mask, all level ground,
    # keeps one sky model for all: pixels 0)
    assert own[3]["level_pixels"] == shared[3]["level_pixels"] == 13 * 16
    assert np.array_equal(own[3]["irradiance"], shared[3]["irradiance"])
