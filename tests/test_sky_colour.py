"""The per-pixel sky colour of the sky refinement (`outdoor._refine_sky_colour`).

Synthetic residuals with a known per-pixel, per-channel sky-scale error: the correction must
find it from the shadow frames alone and remove it from every frame; pure noise must not pass
the held-out gate. Each of these runs on the Rust kernel and on its NumPy reference
(`_refine_sky_colour_numpy`); the kernel's own test compares the two on a sky with a
normal-dependent model, the residual round and a diffuse component on disk.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from solargonio import outdoor, sky
from solargonio._spill import SpilledStack

NOISE = 2e-4  # the residuals' noise below


def _estimate(profile, base, noise_sigma=NOISE) -> sky.SkyEstimate:
    """A per-pixel sky ``profile[f] * base[p]`` (no normal model)."""
    H, W, _ = base.shape
    return sky.SkyEstimate(
        model="per-pixel",
        profile=np.repeat(np.asarray(profile, np.float32)[:, None], 3, axis=1),
        term=np.asarray(base, np.float32),
        source=np.full((H, W), sky.SOURCE_OWN_SHADOW, np.uint8),
        noise_sigma=noise_sigma,
    )


def _setup(seed=0, F=12, H=10, W=12):
    rng = np.random.default_rng(seed)
    # a sky term varying over the day and between pixels and channels
    profile = (0.6 + 0.6 * np.sin(np.linspace(0.2, np.pi - 0.2, F))).astype(np.float32)
    base = rng.uniform(0.02, 0.08, (H, W, 3)).astype(np.float32)
    sky_total = profile[:, None, None, None] * base[None]  # float32, as the estimate's
    shadow = np.zeros((F, H, W), bool)
    shadow[:4] = True  # morning shadow for the left half, evening for the right
    shadow[:, :, W // 2 :] = False
    shadow[-5:, :, W // 2 :] = True
    return rng, profile, base, sky_total, shadow


IMPLEMENTATIONS = {
    "kernel": outdoor._refine_sky_colour,
    "numpy": outdoor._refine_sky_colour_numpy,
}


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
def test_recovers_a_per_channel_sky_scale_from_shadow_frames(impl):
    rng, profile, base, sky_total, shadow = _setup()
    F, H, W, _ = sky_total.shape
    mask = np.ones((H, W), bool)
    c_true = rng.uniform(-0.2, 0.4, (H, W, 3)).astype(np.float32)  # e.g. a coat's neutral image
    body = rng.uniform(0.1, 0.5, (F, H, W, 3)).astype(np.float32) * ~shadow[..., None]
    noise = rng.normal(0, NOISE, (F, H, W, 3)).astype(np.float32)
    # what is left after the two sky rounds removed sky_total: the sun's light + c S + noise
    frames = (body + c_true * sky_total + noise).astype(np.float32)
    diffuse = frames.copy()
    half = _estimate(profile, 0.5 * base)
    est2 = _estimate(profile, 0.5 * base)
    stats = IMPLEMENTATIONS[impl](frames, diffuse, shadow, None, mask, half, est2)
    assert stats["applied"] and stats["pixels"] == H * W
    assert stats["heldout_ratio"] < 0.2  # the error dominates the noise here
    # every frame, lit or not, loses c S: what is left is the sun's light + noise
    # (tolerance: 5 noise sigmas of a 4-5 frame least-squares fit, times S)
    np.testing.assert_allclose(frames, body + noise, atol=5e-4)
    np.testing.assert_allclose(diffuse, frames, atol=1e-7)
    # and the residual sky term the refit and the report see includes it (same tolerance:
    # c's noise error, ~5 sigma / (S sqrt(4)), times S)
    np.testing.assert_allclose(est2.term, sky_total.mean(0) * 0.5 + (c_true * sky_total).mean(0),
                               atol=5e-4)  # fmt: skip


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
def test_noise_alone_does_not_pass_the_gate(impl):
    rng, profile, base, sky_total, shadow = _setup(seed=1)
    F, H, W, _ = sky_total.shape
    frames = rng.normal(0, 1e-3, (F, H, W, 3)).astype(np.float32)
    before = frames.copy()
    est2 = _estimate(profile, np.zeros_like(base))
    stats = IMPLEMENTATIONS[impl](
        frames, None, shadow, None, np.ones((H, W), bool), _estimate(profile, base), est2
    )
    assert not stats["applied"] and stats["heldout_ratio"] >= outdoor.SKY_COLOUR_GATE
    np.testing.assert_array_equal(frames, before)


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
def test_too_few_shadow_frames_leave_a_pixel_alone(impl):
    rng, profile, base, sky_total, shadow = _setup(seed=2)
    F, H, W, _ = sky_total.shape
    shadow[:, :2] = False
    shadow[:2, :2] = True  # two shadow frames only in the first two rows
    frames = (0.3 * sky_total).astype(np.float32)
    before = frames.copy()
    IMPLEMENTATIONS[impl](
        frames, None, shadow, None, np.ones((H, W), bool), _estimate(profile, base),
        _estimate(profile, np.zeros_like(base)),
    )  # fmt: skip
    np.testing.assert_array_equal(frames[:, :2], before[:, :2])
    # the others lose 0.3 S: nothing is left
    np.testing.assert_allclose(frames[:, 2:], 0.0, atol=1e-6)


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
def test_never_removes_more_light_than_a_sample_shows(impl):
    rng, profile, base, sky_total, shadow = _setup(seed=3)
    F, H, W, _ = sky_total.shape
    frames = (0.3 * sky_total).astype(np.float32)  # shadow frames: 0.3 S left over
    frames[~shadow] = 0.001  # lit frames (here): almost nothing left to take
    IMPLEMENTATIONS[impl](
        frames, None, shadow, None, np.ones((H, W), bool), _estimate(profile, base),
        _estimate(profile, np.zeros_like(base)),
    )  # fmt: skip
    # 0.3 S would take lit samples to 0.001 - 0.3 S < 0: bounded at minus 3 noise sigma
    assert frames.min() >= -3 * NOISE - 1e-7
    np.testing.assert_allclose(frames[shadow], 0.0, atol=1e-6)


def _model_estimate(rng, F, H, W, level, order, noise_sigma):
    """A sky estimate with a normal-dependent model at most pixels (own scale at some), the
    rank-1 term at the others: what `sky.estimate_sky` returns for a first or second round."""
    K = {1: 4, 2: 9}[order]
    n = rng.normal(0, 0.4, (H, W, 3))
    n[..., 2] = -1.0
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    coeffs = level * rng.uniform(-0.3, 0.3, (F, K, 3))
    coeffs[:, 0] = level * rng.uniform(0.8, 1.2, (F, 3))
    albedo = rng.uniform(0.1, 0.8, (H, W, 3)).astype(np.float32)
    source = rng.choice(
        [sky.SOURCE_NORMAL_MODEL, sky.SOURCE_OWN_SHADOW, sky.SOURCE_CONSTANT], (H, W), p=[0.5, 0.3, 0.2]
    ).astype(np.uint8)  # fmt: skip
    term = (level * rng.uniform(0.5, 1.5, (H, W, 3))).astype(np.float32)
    term[0, 0] = np.nan  # unknown: read as 0
    return sky.SkyEstimate(
        model="per-pixel",
        profile=rng.uniform(0.5, 1.5, (F, 3)).astype(np.float32),
        term=term,
        source=source,
        normal_model=sky.NormalSkyModel(coeffs.astype(np.float32), order, 0.0),
        scale=rng.uniform(0.5, 1.5, (H, W)).astype(np.float32),
        noise_sigma=noise_sigma,
        _normals=n.astype(np.float32),
        _albedo=albedo,
    )


@pytest.mark.parametrize("order", [1, 2])
def test_kernel_matches_the_numpy_reference(order, tmp_path, monkeypatch):
    # The two rounds as the pipeline runs them (residual round, colour correction, diffuse on
    # disk) against the NumPy reference (the residual round by SkyEstimate.subtract_residual,
    # then `_refine_sky_colour_numpy`). The kernel evaluates the sky model in float64 and sums
    # in float64 where NumPy uses a float32 basis and float32 sums: the values agree to float32
    # rounding of the ~0.05 sky terms (~1e-8) times the scale's relative error (~1e-6).
    rng = np.random.default_rng(40 + order)
    F, H, W = 14, 48, 64
    first = _model_estimate(rng, F, H, W, 0.05, order, 1e-3)
    second = _model_estimate(rng, F, H, W, 0.005, order, 1e-3)
    shadow = rng.uniform(size=(F, H, W)) < 0.35
    saturated = rng.uniform(size=(F, H, W)) < 0.03
    mask = np.ones((H, W), bool)
    mask[:5] = False
    mask[-3:, :20] = False
    S = np.stack([first.frame_term(f) + second.frame_term(f) for f in range(F)])
    c_true = rng.uniform(-0.2, 0.5, (H, W, 3)).astype(np.float32)
    sun = rng.uniform(0.1, 0.6, (F, H, W, 3)) * ~shadow[..., None]
    frames = (sun + (1 + c_true) * S + rng.normal(0, 1e-3, sun.shape)).astype(np.float32)
    frames -= np.stack([first.frame_term(f) for f in range(F)])  # the first round, removed
    frames[2, 10, 10] = -0.2  # a sample the bounds act on
    diffuse = (frames - 0.01 * rng.uniform(size=frames.shape)).astype(np.float32)

    ref_frames, ref_diffuse, ref_second = frames.copy(), diffuse.copy(), copy.deepcopy(second)
    ref_second.subtract_residual(ref_frames, first, extra=ref_diffuse)
    ref_stats = outdoor._refine_sky_colour_numpy(
        ref_frames, ref_diffuse, shadow, saturated, mask, first, ref_second
    )
    disk = SpilledStack.from_array(diffuse, tmp_path)
    monkeypatch.setattr(outdoor, "RESIDUAL_BLOCK_BYTES", 5 * W * 3 * 4 * F)  # 5-row blocks
    stats = outdoor._refine_sky_colour(
        frames, disk, [shadow], saturated, mask, first, second, residual=True
    )
    assert ref_stats["applied"] and stats["applied"]
    assert stats["pixels"] == ref_stats["pixels"] > 0.5 * mask.sum()
    assert abs(stats["heldout_ratio"] - ref_stats["heldout_ratio"]) <= 1e-4
    np.testing.assert_allclose(stats["median_scale"], ref_stats["median_scale"], atol=1e-4)
    np.testing.assert_allclose(frames, ref_frames, rtol=0, atol=2e-6)
    np.testing.assert_allclose(disk.read_all(), ref_diffuse, rtol=0, atol=2e-6)
    np.testing.assert_allclose(second.term, ref_second.term, rtol=0, atol=1e-6)
    assert np.array_equal(np.isnan(second.term), np.isnan(ref_second.term))
    # and the correction worked: shadow samples are left with their noise (5 sigma of 1e-3,
    # plus what the 3-sigma bounds and the fit's noise leave)
    keep = shadow & mask[None] & ~saturated
    assert np.sqrt(np.mean(frames[keep] ** 2)) < 5e-3 < np.sqrt(np.mean((c_true * S)[keep] ** 2))


def test_the_residual_round_alone_is_subtract_residual_bit_for_bit(tmp_path):
    # A gate that rejects the correction (no colour left over: noise only) leaves the residual
    # round, which must be SkyEstimate.subtract_residual's to the bit, in memory and on disk.
    rng = np.random.default_rng(3)
    F, H, W = 10, 40, 50
    first = _model_estimate(rng, F, H, W, 0.05, 1, 1e-3)
    second = _model_estimate(rng, F, H, W, 0.005, 1, 1e-3)
    shadow = rng.uniform(size=(F, H, W)) < 0.4
    frames = rng.normal(0.0, 1e-3, (F, H, W, 3)).astype(np.float32)
    frames += np.stack([second.frame_term(f) for f in range(F)])  # exactly the residual sky
    diffuse = (frames + 0.1).astype(np.float32)
    want, want_d = frames.copy(), diffuse.copy()
    second.subtract_residual(want, first, extra=want_d)
    mask = np.ones((H, W), bool)
    got, got_d = frames.copy(), diffuse.copy()
    stats = outdoor._refine_sky_colour(got, got_d, shadow, None, mask, first, second, residual=True)
    assert not stats["applied"] and stats["heldout_ratio"] >= outdoor.SKY_COLOUR_GATE
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got_d, want_d)
    disk = SpilledStack.from_array(diffuse, tmp_path)
    got = frames.copy()
    outdoor._refine_sky_colour(got, disk, shadow, None, mask, first, second, residual=True)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(disk.read_all(), want_d)
