"""The per-pixel sky colour of the sky refinement (`outdoor._refine_sky_colour`).

Synthetic residuals with a known per-pixel, per-channel sky-scale error: the correction must
find it from the shadow frames alone and remove it from every frame; pure noise must not pass
the held-out gate.
"""

from __future__ import annotations

import numpy as np
from solargonio import outdoor


class _Term:
    """Stands in for a SkyEstimate: frame_term(f) of a given (F, H, W, 3) stack."""

    noise_sigma = 2e-4  # the residuals' noise below

    def __init__(self, stack):
        self.stack = stack
        self.term = stack.mean(axis=0)

    def frame_term(self, f):
        return self.stack[f]

    def frame_term_at(self, idx):
        def at(f, rows=None):
            t = self.stack[f].reshape(-1, 3)[idx]
            return t if rows is None else t[rows]

        return at


def _setup(seed=0, F=12, H=10, W=12):
    rng = np.random.default_rng(seed)
    # a sky term varying over the day and between pixels and channels
    profile = 0.6 + 0.6 * np.sin(np.linspace(0.2, np.pi - 0.2, F))
    base = rng.uniform(0.02, 0.08, (H, W, 3))
    sky_total = (profile[:, None, None, None] * base[None]).astype(np.float32)
    shadow = np.zeros((F, H, W), bool)
    shadow[:4] = True  # morning shadow for the left half, evening for the right
    shadow[:, :, W // 2 :] = False
    shadow[-5:, :, W // 2 :] = True
    return rng, sky_total, shadow


def test_recovers_a_per_channel_sky_scale_from_shadow_frames():
    rng, sky_total, shadow = _setup()
    F, H, W, _ = sky_total.shape
    mask = np.ones((H, W), bool)
    c_true = rng.uniform(-0.2, 0.4, (H, W, 3)).astype(np.float32)  # e.g. a coat's neutral image
    body = rng.uniform(0.1, 0.5, (F, H, W, 3)).astype(np.float32) * ~shadow[..., None]
    noise = rng.normal(0, 2e-4, (F, H, W, 3)).astype(np.float32)
    # what is left after the two sky rounds removed sky_total: the sun's light + c S + noise
    frames = (body + c_true * sky_total + noise).astype(np.float32)
    diffuse = frames.copy()
    half = _Term(sky_total * 0.5)
    est2 = _Term(sky_total * 0.5)
    stats = outdoor._refine_sky_colour(frames, diffuse, shadow, None, mask, half, est2)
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


def test_noise_alone_does_not_pass_the_gate():
    rng, sky_total, shadow = _setup(seed=1)
    F, H, W, _ = sky_total.shape
    frames = rng.normal(0, 1e-3, (F, H, W, 3)).astype(np.float32)
    before = frames.copy()
    est2 = _Term(np.zeros_like(sky_total))
    stats = outdoor._refine_sky_colour(
        frames, None, shadow, None, np.ones((H, W), bool), _Term(sky_total), est2
    )
    assert not stats["applied"] and stats["heldout_ratio"] >= outdoor.SKY_COLOUR_GATE
    np.testing.assert_array_equal(frames, before)


def test_too_few_shadow_frames_leave_a_pixel_alone():
    rng, sky_total, shadow = _setup(seed=2)
    F, H, W, _ = sky_total.shape
    shadow[:, :2] = False
    shadow[:2, :2] = True  # two shadow frames only in the first two rows
    frames = (0.3 * sky_total).astype(np.float32)
    before = frames.copy()
    outdoor._refine_sky_colour(
        frames, None, shadow, None, np.ones((H, W), bool), _Term(sky_total),
        _Term(np.zeros_like(sky_total)),
    )  # fmt: skip
    np.testing.assert_array_equal(frames[:, :2], before[:, :2])
    # the others lose 0.3 S: nothing is left
    np.testing.assert_allclose(frames[:, 2:], 0.0, atol=1e-6)


def test_never_removes_more_light_than_a_sample_shows():
    rng, sky_total, shadow = _setup(seed=3)
    F, H, W, _ = sky_total.shape
    frames = (0.3 * sky_total).astype(np.float32)  # shadow frames: 0.3 S left over
    frames[~shadow] = 0.001  # lit frames (here): almost nothing left to take
    outdoor._refine_sky_colour(
        frames, None, shadow, None, np.ones((H, W), bool), _Term(sky_total),
        _Term(np.zeros_like(sky_total)),
    )  # fmt: skip
    # 0.3 S would take lit samples to 0.001 - 0.3 S < 0: bounded at minus 3 noise sigma
    assert frames.min() >= -3 * _Term.noise_sigma - 1e-7
    np.testing.assert_allclose(frames[shadow], 0.0, atol=1e-6)
