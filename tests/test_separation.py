"""Goniochromatic separation (Sec 3.2-3.4): accuracy, properties, degenerate and bad inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import solargonio.io as sio
from hypothesis import given
from hypothesis import strategies as st
from solargonio import separate, synth
from solargonio.errors import InputError
from solargonio.separation import (
    FLAG_DARK,
    FLAG_FEW_SAMPLES,
    FLAG_MASKED,
    FLAG_SATURATED,
    FLAG_UNSEPARATED,
)

WARM = (1.0, 0.9, 0.75)  # a light that is not white, so K_S must really be used


def psnr(estimate, truth, select):
    """PSNR [dB] of `estimate` against `truth` over `select`, peak = max of the truth there."""
    peak = float(truth[select].max())
    mse = float(np.mean((estimate[select] - truth[select]) ** 2))
    return 10.0 * np.log10(peak**2 / mse)


@pytest.fixture(scope="module")
def textured_sphere():
    return synth.moving_light_scene(
        "sphere", (96, 96), multicolor=True, texture=True, illuminant=WARM, noise=0.005, seed=11
    )


@pytest.fixture(scope="module")
def textured_cylinder():
    return synth.moving_light_scene(
        "cylinder", (80, 96), multicolor=True, texture=True, illuminant=WARM, noise=0.005, seed=12
    )


@pytest.fixture(scope="module")
def sun_path_sphere():
    """A textured multicolour sphere under a day's sun (its colour drifts with air mass), sky
    and ground bounce off, 0.5 % noise: the per-frame illuminant tests' scene."""
    return synth.sun_path_scene(
        shape="sphere",
        size=(64, 64),
        multicolor=True,
        texture=True,
        sky=False,
        ground_bounce=False,
        n_frames=20,
        seed=3,
    )


# ------------------------------------------------------------------------------ accuracy


@pytest.mark.parametrize("scene_name", ["textured_sphere", "textured_cylinder"])
def test_diffuse_psnr_at_half_percent_noise(scene_name, request):
    sc = request.getfixturevalue(scene_name)
    sep = separate(sc.frames, sc.illuminant[0], sc.mask, saturated=sc.saturated)
    select = sc.mask[None] & ~sc.saturated
    # Issue 2 bar: diffuse PSNR >= 40 dB at 0.5 % noise. The output contains the
    # sensor noise itself (it is a split of the observation), so ~46 dB is the ceiling.
    assert psnr(sep.diffuse, sc.diffuse, select) >= 40.0
    # The specular image: error relative to the peak diffuse, same budget.
    peak = float(sc.diffuse[select].max())
    spec_rmse = float(np.sqrt(np.mean((sep.specular[select] - sc.specular[select]) ** 2)))
    assert spec_rmse <= 0.01 * peak
    # NaN only where documented: masked pixels and saturated samples.
    nan = ~np.isfinite(sep.diffuse).all(axis=-1)
    assert np.array_equal(nan, ~sc.mask[None] | sc.saturated)


def test_kd_chromaticity_matches_ground_truth(textured_sphere):
    sc = textured_sphere
    sep = separate(sc.frames, sc.illuminant[0], sc.mask, saturated=sc.saturated)
    body = sc.kd * sc.illuminant[0]  # camera colour of the body: K_D,m = kd_m * E_m
    with np.errstate(invalid="ignore"):
        truth = body / body.sum(axis=-1, keepdims=True)
    confident = sc.mask & (sep.confidence > 0.5)
    # Most object pixels are confident on this well-lit shiny scene.
    assert confident.sum() >= 0.8 * sc.mask.sum()
    err = np.abs(sep.kd - truth)[confident].max(axis=-1)
    # Chromaticity of K_D to 0.01 on 95 % of confident pixels (0.5 % noise, 29 frames).
    assert np.percentile(err, 95) < 0.01
    np.testing.assert_allclose(sep.kd[sc.mask].sum(axis=-1), 1.0, atol=1e-5)
    assert np.isnan(sep.kd[~sc.mask]).all()


def test_per_frame_illuminant_from_sun_path(sun_path_sphere):
    # Outdoor: the sun's colour changes with air mass; K_S is given per frame.
    sc = sun_path_sphere
    frames = np.ascontiguousarray(sc.frames - sc.ambient, dtype=np.float32)
    assert np.ptp(sc.illuminant, axis=0).max() > 0.01  # the colour does drift
    per_frame = separate(frames, sc.illuminant, sc.mask, saturated=sc.saturated)
    select = sc.mask[None] & ~sc.saturated & (sc.diffuse.sum(-1) > 0)
    lit = select[..., None].repeat(3, -1)
    d_pf = np.where(lit, per_frame.diffuse, 0)
    d_gt = np.where(lit, sc.diffuse, 0)
    # 0.5 % noise, sky and ground bounce off (ground-truth ambient removed anyway).
    assert psnr(d_pf, d_gt, select) >= 40.0
    np.testing.assert_allclose(per_frame.illuminant.sum(-1), 1.0, atol=1e-6)


def test_per_frame_accuracy_on_a_reddening_sun(sun_path_sphere):
    # The sun path's sun reddens (air mass) and lights body and highlight alike, as it does
    # outdoors. Against the renderer's truth (0.5 % noise, 12 bits, sky and bounce off), both
    # per-frame models must meet the accuracy the old (fixed-body) code measured: diffuse
    # PSNR 42.2 dB, K_D chromaticity error 0.026 at the 95th percentile of the confident
    # pixels; the tinted model (default) measured 45.2 dB and 0.007.
    sc = sun_path_sphere
    frames = np.ascontiguousarray(sc.frames - sc.ambient, dtype=np.float32)
    k = sc.illuminant / sc.illuminant.sum(1, keepdims=True)
    assert np.ptp(k, axis=0).max() > 0.05  # a strong drift: ~0.1 in red and blue
    select = sc.mask[None] & ~sc.saturated & (sc.diffuse.sum(-1) > 0)
    lit = select[..., None].repeat(3, -1)
    body = sc.kd * k.mean(0)  # the body colour under the mean sun colour
    with np.errstate(invalid="ignore"):
        truth = body / body.sum(-1, keepdims=True)
    results = {}
    for model in ("tinted", "fixed"):
        sep = separate(frames, sc.illuminant, sc.mask, saturated=sc.saturated, per_frame_kd=model)
        d = np.where(lit, sep.diffuse, 0)
        results[model] = (psnr(d, np.where(lit, sc.diffuse, 0), select), sep)
    confident = sc.mask & (results["tinted"][1].confidence > 0.5)
    assert confident.sum() >= 0.3 * sc.mask.sum()  # measured 0.42
    kd_p95 = {
        m: float(np.percentile(np.abs(r[1].kd - truth)[confident].max(-1), 95))
        for m, r in results.items()
    }
    for model in ("tinted", "fixed"):
        assert results[model][0] >= 41.5, (model, results[model][0])
        assert kd_p95[model] <= 0.03, (model, kd_p95[model])
    # The tinted model fits these data: 2 dB better and half the K_D error at least.
    assert results["tinted"][0] >= results["fixed"][0] + 2.0
    assert kd_p95["tinted"] <= 0.5 * kd_p95["fixed"]
    # Its components keep their colours: specular along K_S,f, diffuse along kd * E_f.
    sep = results["tinted"][1]
    spec = sep.specular[select]
    ks_rows = np.broadcast_to(k[:, None, None], sep.specular.shape)[select]
    strong = spec.sum(-1) > 1e-3
    spec, ks_rows = spec[strong], ks_rows[strong]
    cos = (
        (spec * ks_rows).sum(-1) / np.linalg.norm(spec, axis=-1) / np.linalg.norm(ks_rows, axis=-1)
    )
    assert strong.sum() > 100 and np.all(cos > 1 - 1e-6)


def test_per_frame_models_on_the_pbr_fixture():
    # The same choice on an independent physically based render (Mitsuba 3, fixtures/
    # pbr_outdoor: Hosek-Wilkie sun whose chromaticity drifts 0.14 in red and blue over the
    # day, GGX roughplastic, path traced, sensor noise), with the true diffuse sky light
    # removed as the pipeline removes its sky first, against the specular-free, sky-free
    # pass. Measured: fixed body (the old code) 31.5 dB, true mean colour 32.0, tinted 33.9
    # (unseparated 27.2). Both models must meet the old code's level; the tinted one, which
    # matches how the renderer lights the body, 1.5 dB above it.
    from pathlib import Path

    from solargonio.timelapse import load_timelapse

    fixture = Path(__file__).resolve().parents[1] / "fixtures" / "pbr_outdoor"
    gt = np.load(fixture / "ground_truth.npz")
    tl = load_timelapse(fixture)
    mask = gt["mask"]
    ref = gt["pass_sun_diffuse"].astype(np.float64)
    frames = (tl.frames - np.nan_to_num(gt["pass_diffuse"] - ref)).astype(np.float32)
    sun = (gt["sun_rgb"] / gt["sun_rgb"].sum(1, keepdims=True)).astype(np.float32)

    def db(model):
        d = separate(frames, sun, mask, saturated=tl.saturated, per_frame_kd=model).diffuse
        x = d[:, mask].astype(np.float64)
        ok = np.isfinite(x)
        return 10 * np.log10(1.0 / np.mean((x[ok] - ref[:, mask][ok]) ** 2))  # peak: clip 1.0

    tinted, fixed = db("tinted"), db("fixed")
    assert fixed >= 31.0 and tinted >= 31.0, (tinted, fixed)
    assert tinted >= fixed + 1.5, (tinted, fixed)


def test_per_frame_illuminant_is_used_exactly():
    # K_S swings from warm to cool over the sequence: a pixel with one pure-diffuse frame
    # is split exactly only with the per-frame colours. The body colour stays the same in
    # every frame here: the "fixed" model's data.
    frames, n = 12, 5
    t = np.linspace(0, 1, frames)
    ks = np.stack([1.0 - 0.5 * t, 0.8 + 0 * t, 0.5 + 0.5 * t], axis=1)
    rng = np.random.default_rng(0)
    kd = np.array(
        [[0.7, 0.2, 0.1], [0.1, 0.6, 0.2], [0.2, 0.3, 0.7], [0.6, 0.5, 0.1], [0.3, 0.1, 0.5]]
    )
    gd = rng.uniform(0.2, 1.0, (frames, n))
    gs = rng.uniform(0.0, 0.8, (frames, n))
    gs[[0, -1]] = 0.0
    d = gd[..., None] * kd[None]
    s = gs[..., None] * ks[:, None]
    stack = (d + s).astype(np.float32)[:, None]
    sep = separate(stack, ks, noise_floor=0.0, saturation=None, per_frame_kd="fixed")
    np.testing.assert_allclose(sep.diffuse[:, 0], d, atol=3e-5)
    np.testing.assert_allclose(sep.specular[:, 0], s, atol=3e-5)
    assert sep.per_frame_kd == "fixed" and sep.summary()["per_frame_kd"] == "fixed"
    mean_only = separate(stack, ks.mean(0), noise_floor=0.0, saturation=None)
    assert np.abs(mean_only.diffuse[:, 0] - d).max() > 0.02
    assert mean_only.per_frame_kd is None


def test_tinted_per_frame_illuminant_is_used_exactly():
    # The default per-frame model: the light's colour tints the body too, K_D,f = K_D * E_f
    # with E_f = k_f / mean(k) (unit-sum rows). Noise-free data of that model, with one
    # pure-diffuse frame per pixel, is split exactly, and kd is the body colour under the
    # mean light colour.
    frames, n = 12, 5
    t = np.linspace(0, 1, frames)
    ks = np.stack([1.0 - 0.5 * t, 0.8 + 0 * t, 0.5 + 0.5 * t], axis=1)
    k = ks / ks.sum(1, keepdims=True)
    e = k / k.mean(0)
    rng = np.random.default_rng(1)
    kd = np.array(
        [[0.7, 0.2, 0.1], [0.1, 0.6, 0.2], [0.2, 0.3, 0.7], [0.6, 0.5, 0.1], [0.3, 0.1, 0.5]]
    )
    gd = rng.uniform(0.2, 1.0, (frames, n))
    gs = rng.uniform(0.0, 0.8, (frames, n))
    gs[[0, -1]] = 0.0
    d = gd[..., None] * kd[None] * e[:, None]
    s = gs[..., None] * ks[:, None]
    stack = (d + s).astype(np.float32)[:, None]
    sep = separate(stack, ks, noise_floor=0.0, saturation=None)
    # float32 rounding of values up to ~2 (the kernel divides by E_f and multiplies back)
    np.testing.assert_allclose(sep.diffuse[:, 0], d, atol=3e-5)
    np.testing.assert_allclose(sep.specular[:, 0], s, atol=3e-5)
    np.testing.assert_allclose(sep.kd[0], kd / kd.sum(1, keepdims=True), atol=1e-5)
    assert sep.per_frame_kd == "tinted"
    # The fixed-body model cannot split these exactly (each diffuse sample leaves the plane).
    fixed = separate(stack, ks, noise_floor=0.0, saturation=None, per_frame_kd="fixed")
    assert np.abs(fixed.diffuse[:, 0] - d).max() > 0.01
    with pytest.raises(InputError, match="per_frame_kd"):
        separate(stack, ks, per_frame_kd="both")


# ---------------------------------------------------------------------------- properties


def _nnls_kkt_violation(m, d, s, kd, ks):
    """Largest violation of the KKT conditions of min |m - a kd - b ks|, a, b >= 0."""
    r = m - d - s
    a = np.linalg.norm(d, axis=-1)
    b = np.linalg.norm(s, axis=-1)
    gkd = (r * kd).sum(-1)  # gradient (negated) along kd: <= 0 if a == 0, == 0 if a > 0
    gks = (r * ks).sum(-1)
    scale = np.linalg.norm(m, axis=-1) + 1e-6
    v = np.where(a > 1e-7 * scale, np.abs(gkd), np.maximum(gkd, 0))
    w = np.where(b > 1e-7 * scale, np.abs(gks), np.maximum(gks, 0))
    return float(np.max(np.maximum(v, w) / scale))


@given(
    frames=st.integers(1, 9),
    h=st.integers(1, 4),
    w=st.integers(1, 5),
    seed=st.integers(0, 2**31 - 1),
    dark_fraction=st.floats(0.0, 0.5),
)
def test_random_stacks_nonnegative_optimal_and_nan_free(frames, h, w, seed, dark_fraction):
    rng = np.random.default_rng(seed)
    stack = rng.uniform(0, 1, (frames, h, w, 3)).astype(np.float32)
    stack[rng.uniform(size=(frames, h, w)) < dark_fraction] = 0.0
    ks = rng.uniform(0.2, 1.0, 3).astype(np.float32)
    sep = separate(stack, ks, noise_floor=0.05, saturation=None)
    # No NaN escapes: no mask, no saturation, so only kd/angle/residual of dark pixels.
    assert np.isfinite(sep.diffuse).all() and np.isfinite(sep.specular).all()
    assert np.isfinite(sep.confidence).all()
    assert ((sep.confidence >= 0) & (sep.confidence <= 1)).all()
    dark = (sep.flags & FLAG_DARK) != 0
    assert np.isnan(sep.kd[dark]).all() and np.isfinite(sep.kd[~dark]).all()
    # Non-negativity of both components (inputs are >= 0).
    assert (sep.diffuse >= 0).all() and (sep.specular >= 0).all()
    # Unseparated pixels: diffuse = observation, specular = 0.
    un = (sep.flags & FLAG_UNSEPARATED) != 0
    np.testing.assert_array_equal(sep.diffuse[:, un], stack[:, un])
    assert (sep.specular[:, un] == 0).all()
    # Separated pixels: each sample's split is the exact non-negative least-squares
    # solution on (K_D, K_S) (KKT conditions), and lies in the dichromatic plane.
    sp = ~un
    if sp.any():
        kd = sep.kd / np.linalg.norm(sep.kd, axis=-1, keepdims=True)
        ksn = ks / np.linalg.norm(ks)
        kkt = _nnls_kkt_violation(
            stack[:, sp], sep.diffuse[:, sp], sep.specular[:, sp], kd[None, sp], ksn
        )
        assert kkt < 1e-4


@given(
    frames=st.integers(1, 9),
    w=st.integers(1, 11),
    seed=st.integers(0, 2**31 - 1),
    drift=st.floats(0.0, 0.3),
)
def test_random_stacks_per_frame_tinted(frames, w, seed, drift):
    # The tinted per-frame path on random stacks and random per-frame light colours: the
    # same properties, with the optimality (KKT) of the split holding in the frame of the
    # mean light colour (each sample divided by E_f = k_f / mean(k)).
    rng = np.random.default_rng(seed)
    stack = rng.uniform(0, 1, (frames, 1, w, 3)).astype(np.float32)
    ks = rng.uniform(0.2, 1.0, 3) * (1 + drift * rng.uniform(-1, 1, (frames, 3)))
    sep = separate(stack, ks, noise_floor=0.05, saturation=None)
    assert np.isfinite(sep.diffuse).all() and np.isfinite(sep.specular).all()
    assert ((sep.confidence >= 0) & (sep.confidence <= 1)).all()
    assert (sep.diffuse >= 0).all() and (sep.specular >= 0).all()
    un = (sep.flags & FLAG_UNSEPARATED) != 0
    np.testing.assert_array_equal(sep.diffuse[:, un], stack[:, un])  # the camera's values
    assert (sep.specular[:, un] == 0).all()
    sp = ~un
    if sp.any():
        k = ks / ks.sum(1, keepdims=True)
        e = (k / k.mean(0))[:, None, :]
        ref = k.mean(0) / np.linalg.norm(k.mean(0))
        kd = sep.kd / np.linalg.norm(sep.kd, axis=-1, keepdims=True)
        kkt = _nnls_kkt_violation(
            stack[:, sp] / e, sep.diffuse[:, sp] / e, sep.specular[:, sp] / e, kd[None, sp], ref
        )
        assert kkt < 1e-4


@given(
    frames=st.integers(4, 12),
    seed=st.integers(0, 2**31 - 1),
)
def test_exact_dichromatic_stacks_are_reconstructed(frames, seed):
    """M inside the plane with one pure-diffuse sample: D and S are recovered exactly."""
    rng = np.random.default_rng(seed)
    n = 6
    ks = rng.uniform(0.3, 1.0, 3)
    kd = rng.uniform(0.05, 1.0, (n, 3))
    cosang = (kd @ ks) / np.linalg.norm(kd, axis=1) / np.linalg.norm(ks)
    kd[cosang > np.cos(np.radians(8))] *= np.array([1.0, 0.3, 0.1])  # keep K_D off K_S
    gd = rng.uniform(0.05, 1.0, (frames, n))
    gs = rng.uniform(0.0, 1.0, (frames, n)) * (rng.uniform(size=(frames, n)) < 0.5)
    gs[0] = 0.0  # frame 0 is pure diffuse at every pixel
    d = gd[..., None] * kd[None]
    s = gs[..., None] * ks[None, None]
    stack = (d + s).astype(np.float32).reshape(frames, 1, n, 3)
    sep = separate(stack, ks, noise_floor=0.0, saturation=None)
    assert not (sep.flags & FLAG_UNSEPARATED).any()
    np.testing.assert_allclose(sep.diffuse.reshape(frames, n, 3), d, atol=2e-5)
    np.testing.assert_allclose(sep.specular.reshape(frames, n, 3), s, atol=2e-5)
    np.testing.assert_allclose(sep.diffuse + sep.specular, stack, atol=2e-5)
    assert (sep.residual < 1e-8).all()


# -------------------------------------------------------------------------- degenerate


def test_grey_object_under_white_light_is_left_unseparated():
    grey = synth.Material(kd=(0.5, 0.5, 0.5), ks=0.5, sigma_alpha=0.1)
    sc = synth.moving_light_scene("sphere", (48, 48), material=grey, illuminant=(1, 1, 1), seed=1)
    sep = separate(sc.frames, (1, 1, 1), sc.mask, saturated=sc.saturated)
    inside = sc.mask & (sep.valid_count >= 3)
    flagged = (sep.flags & FLAG_UNSEPARATED) != 0
    assert flagged[inside].mean() > 0.99  # K_D parallel to K_S: no invented split
    assert (sep.confidence[flagged & sc.mask] == 0).all()
    ok = sc.mask[None] & ~sc.saturated
    np.testing.assert_array_equal(sep.diffuse[ok], sc.frames[ok])
    assert (sep.specular[ok] == 0).all()


def test_dark_pixels_and_saturated_highlights():
    sc = synth.moving_light_scene(
        "sphere", (64, 64), multicolor=True, texture=True, irradiance=1.6, illuminant=WARM, seed=4
    )
    assert sc.saturated.sum() > 100  # the highlights clip
    frames = sc.frames.copy()
    frames[:, :8, :8] = 0.0  # a never-lit corner inside the mask
    mask = sc.mask.copy()
    mask[:8, :8] = True
    sep = separate(frames, WARM, mask, saturated=sc.saturated)
    corner = sep.flags[:8, :8]
    assert ((corner & FLAG_DARK) != 0).all() and ((corner & FLAG_UNSEPARATED) != 0).all()
    assert np.isnan(sep.kd[:8, :8]).all() and (sep.confidence[:8, :8] == 0).all()
    assert (sep.diffuse[:, :8, :8] == 0).all()  # unseparated: the (zero) observation
    # Clipped samples: unknown in both components, flagged, never used for K_D.
    assert np.isnan(sep.diffuse[sc.saturated]).all() and np.isnan(sep.specular[sc.saturated]).all()
    assert ((sep.flags[sc.saturated.any(0)] & FLAG_SATURATED) != 0).all()
    select = sc.mask[None] & ~sc.saturated
    assert psnr(sep.diffuse, sc.diffuse, select) >= 40.0


def test_saturation_detected_automatically_without_a_mask():
    sc = synth.moving_light_scene("sphere", (48, 48), multicolor=True, irradiance=1.6, seed=4)
    sep = separate(sc.frames, sc.illuminant[0], sc.mask)  # no saturated= given
    assert sep.saturation_level == pytest.approx(sc.saturation)
    clipped = sc.saturated & sc.mask[None]
    assert np.isnan(sep.diffuse[clipped]).all()


def test_single_frame_is_all_diffuse_and_flagged():
    sc = synth.moving_light_scene("sphere", (32, 32), multicolor=True, angles_deg=[10.0], seed=2)
    sep = separate(sc.frames, (1, 1, 1), sc.mask, saturated=sc.saturated)
    inside = sc.mask & ~sc.saturated[0]
    assert ((sep.flags[inside] & FLAG_FEW_SAMPLES) != 0).all()
    assert (sep.confidence[inside] == 0).all()
    np.testing.assert_allclose(sep.diffuse[0][inside], sc.frames[0][inside], rtol=1e-5, atol=1e-6)
    # An (H, W, 3) image is a one-frame stack.
    one = separate(sc.frames[0], (1, 1, 1), sc.mask)
    assert one.diffuse.shape == (1, 32, 32, 3)


def test_mask_and_requested_outputs(textured_sphere):
    sc = textured_sphere
    full = separate(sc.frames, sc.illuminant[0], sc.mask, saturated=sc.saturated)
    only_d = separate(
        sc.frames, sc.illuminant[0], sc.mask, saturated=sc.saturated, outputs=("diffuse",)
    )
    assert only_d.specular is None
    np.testing.assert_array_equal(only_d.diffuse, full.diffuse)
    np.testing.assert_array_equal(only_d.kd, full.kd)
    assert (full.flags[~sc.mask] == FLAG_MASKED).all()
    assert np.isnan(full.diffuse[:, ~sc.mask]).all() and np.isnan(full.confidence[~sc.mask]).all()


def test_caller_buffers_give_the_allocating_result(textured_sphere):
    sc = textured_sphere
    args = (sc.frames, sc.illuminant[0], sc.mask)
    fresh = separate(*args, saturated=sc.saturated)
    # Garbage in the buffers first: every element must be overwritten.
    d_buf = np.full(sc.frames.shape, 7.0, np.float32)
    s_buf = np.full(sc.frames.shape, -3.0, np.float32)
    for _ in range(2):  # reused: the second call writes over the first's results
        reused = separate(*args, saturated=sc.saturated, diffuse_out=d_buf, specular_out=s_buf)
        assert reused.diffuse is d_buf and reused.specular is s_buf
        # Same kernel, same inputs: bit-identical (NaN where the fresh result is NaN).
        np.testing.assert_array_equal(reused.diffuse, fresh.diffuse)
        np.testing.assert_array_equal(reused.specular, fresh.specular)
        np.testing.assert_array_equal(reused.kd, fresh.kd)
        np.testing.assert_array_equal(reused.flags, fresh.flags)
    # One buffer only; the other component allocated or skipped.
    only = separate(*args, saturated=sc.saturated, outputs=("specular",), specular_out=s_buf)
    assert only.diffuse is None and only.specular is s_buf
    np.testing.assert_array_equal(s_buf, fresh.specular)
    mixed = separate(*args, saturated=sc.saturated, diffuse_out=d_buf)
    np.testing.assert_array_equal(mixed.specular, fresh.specular)


def test_bad_caller_buffers_are_rejected_by_name():
    stack = np.full((4, 3, 5, 3), 0.5, np.float32)
    good = np.empty_like(stack)
    cases = [
        ({"diffuse_out": np.empty(stack.shape, np.float64)}, "diffuse_out: expected dtype float32"),
        ({"specular_out": np.empty((4, 3, 5), np.float32)}, "specular_out: expected shape"),
        ({"diffuse_out": np.empty((4, 5, 3, 3), np.float32).transpose(0, 2, 1, 3)}, "C-contiguous"),
        ({"diffuse_out": stack.tolist()}, "diffuse_out: expected a numpy array"),
        ({"diffuse_out": stack}, "diffuse_out: overlaps the input stack"),
        ({"diffuse_out": good, "specular_out": good}, "specular_out: overlaps diffuse_out"),
        ({"specular_out": good, "outputs": ("diffuse",)}, "specular_out: given, but"),
    ]
    ro = np.empty_like(stack)
    ro.flags.writeable = False
    cases.append(({"diffuse_out": ro}, "diffuse_out: array is read-only"))
    for kwargs, message in cases:
        with pytest.raises(InputError) as info:
            separate(stack, (1, 1, 1), **kwargs)
        assert message in str(info.value), (kwargs.keys(), str(info.value))
    # The compiled function checks too (it is public in _core).
    from solargonio import _core

    ks = np.ones(3, np.float32)
    with pytest.raises(ValueError, match=r"diffuse_out: expected shape \(4, 3, 5, 3\)"):
        _core.separate_stack(stack, ks, diffuse_out=np.empty((4, 3, 5, 2), np.float32))
    with pytest.raises(ValueError, match="specular_out: array must be C-contiguous"):
        _core.separate_stack(stack, ks, specular_out=np.empty((4, 3, 5, 6), np.float32)[..., ::2])
    with pytest.raises(ValueError, match="diffuse_out: given, but"):
        _core.separate_stack(stack, ks, want_diffuse=False, diffuse_out=good)


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "illuminant, message",
    [
        ((1.0, 0.0, 1.0), "finite and positive"),
        ((1.0, -0.2, 1.0), "finite and positive"),
        ((1.0, float("nan"), 1.0), "finite and positive"),
        ((1.0, 1.0), "three parts"),
        ("1,x,2", "not three numbers"),
        (np.ones((5, 3)), "per-frame colours for a stack of 4 frames"),
    ],
)
def test_bad_illuminant(illuminant, message):
    stack = np.full((4, 3, 3, 3), 0.5, np.float32)
    with pytest.raises(InputError, match="illuminant") as info:
        separate(stack, illuminant)
    assert message in str(info.value)


def test_bad_shapes_and_values():
    stack = np.full((4, 3, 5, 3), 0.5, np.float32)
    with pytest.raises(InputError, match=r"stack: expected shape \(F, H, W, 3\)"):
        separate(np.ones((4, 3, 5, 4), np.float32), (1, 1, 1))
    with pytest.raises(InputError, match=r"mask: expected shape \(3, 5\)"):
        separate(stack, (1, 1, 1), np.ones((5, 3), bool))
    with pytest.raises(InputError, match="saturated: expected shape"):
        separate(stack, (1, 1, 1), saturated=np.zeros((3, 3, 5), bool))
    with pytest.raises(InputError, match="outputs: unknown"):
        separate(stack, (1, 1, 1), outputs=("difuse",))
    with pytest.raises(InputError, match="min_angle_deg"):
        separate(stack, (1, 1, 1), min_angle_deg=-1)
    bad = stack.copy()
    bad[2, 1, 3, 0] = np.nan
    with pytest.raises(InputError, match=r"frame 2, pixel \(row 1, column 3\)"):
        separate(bad, (1, 1, 1))
    bad[2, 1, 3, 0] = np.inf
    with pytest.raises(InputError, match="non-finite"):
        separate(bad, (1, 1, 1))


# -------------------------------------------------------------------------------- save


def test_save_writes_everything_and_reads_back(tmp_path, textured_sphere):
    sc = textured_sphere
    sep = separate(sc.frames[:6], sc.illuminant[0], sc.mask, saturated=sc.saturated[:6])
    out = sep.save(tmp_path / "sep", previews=2)
    kd, _ = sio.read_exr(out / "kd.exr")
    np.testing.assert_array_equal(kd, sep.kd)  # NaN where unknown survives
    d3, _ = sio.read_exr(out / "diffuse" / "frame_0003.exr")
    np.testing.assert_array_equal(d3, sep.diffuse[3])
    flags, _ = sio.read_exr(out / "flags.exr")
    np.testing.assert_array_equal(flags.astype(np.uint8), sep.flags)
    assert len(list((out / "specular").glob("*.exr"))) == 6
    assert len(list((out / "preview").glob("diffuse_*.png"))) == 2
    summary = json.loads((out / "separation.json").read_text())
    assert summary["flag_bits"]["UNSEPARATED"] == FLAG_UNSEPARATED
    assert summary["pixels"] == int(sc.mask.sum())


def test_failed_save_leaves_nothing(tmp_path, textured_sphere, monkeypatch):
    sc = textured_sphere
    sep = separate(sc.frames[:4], sc.illuminant[0], sc.mask, saturated=sc.saturated[:4])
    with pytest.raises(InputError, match="frame_names"):
        sep.save(tmp_path / "a", frame_names=["x", "x", "y", "z"])
    assert not (tmp_path / "a").exists()
    calls = {"n": 0}
    real = sio.write_exr

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 5:
            raise OSError("disk full")
        return real(*args, **kwargs)

    monkeypatch.setattr(sio, "write_exr", failing)
    with pytest.raises(OSError, match="disk full"):
        sep.save(tmp_path / "b")
    assert not (tmp_path / "b").exists()
