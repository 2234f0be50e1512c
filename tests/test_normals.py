"""Normals from the sun's path: thesis Sec 6.5 and the robust joint fit, against ground truth.

Scenes come from `solargonio.synth.sun_path_scene` (ray-cast, air-mass irradiance
and colour, cast shadows); the input is the noiseless direct diffuse component
(what the pipeline hands over after sky and highlight removal) plus Gaussian
noise of 0.003 on the channel sum (about 0.5% of a sunlit pixel).
"""

from __future__ import annotations

import numpy as np
import pytest
from solargonio import synth
from solargonio.errors import InputError
from solargonio.normals import FitFlag, PeakFlag, fit_normals, thesis_normals

SOLSTICE = "2026-06-21"
EQUINOX = "2026-03-20"
NOISE = 0.003


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def best_of(n1, n2, truth):
    return np.minimum(angle_deg(n1, truth), angle_deg(n2, truth))


_CACHE: dict = {}


def scene(lat, date, shape="sphere", size=(48, 48), **kw):
    key = (lat, date, shape, size, tuple(sorted(kw.items())))
    if key not in _CACHE:
        _CACHE[key] = synth.sun_path_scene(
            latitude_deg=lat, date=date, shape=shape, size=size, material="matte", **kw
        )
    return _CACHE[key]


def noisy_diffuse(sc, seed=0):
    intensity = sc.diffuse.sum(-1)
    rng = np.random.default_rng(seed)
    return (intensity + rng.normal(0.0, NOISE, intensity.shape)).astype(np.float32)


def relative_irradiance(sc):
    return sc.irradiance / sc.irradiance.max()


def check_invariants(fit, mask):
    """NaN only where a documented flag says unknown; finite normals are unit."""
    nan = ~np.isfinite(fit.normals[..., 0])
    unknown_bits = (
        FitFlag.OUTSIDE_MASK | FitFlag.TOO_FEW_LIT | FitFlag.FACING_AWAY | FitFlag.ILL_CONDITIONED
    )
    assert np.all((fit.flags[nan] & unknown_bits) != 0), "NaN without an unknown flag"
    assert np.all(np.isfinite(fit.normals[~nan]))
    np.testing.assert_allclose(np.linalg.norm(fit.normals[~nan], axis=-1), 1.0, atol=1e-4)
    assert np.all(fit.flags[~mask] & FitFlag.OUTSIDE_MASK)
    assert np.all(np.isfinite(fit.uncertainty_deg[~nan]))
    assert np.all((fit.confidence >= 0) & (fit.confidence <= 1))
    assert np.all(fit.confidence[nan] == 0)
    # Ambiguous pixels carry two finite candidates.
    amb = fit.ambiguous
    assert np.all(np.isfinite(fit.n1[amb])) and np.all(np.isfinite(fit.n2[amb]))


@pytest.mark.parametrize("lat,mae_max", [(0, 3.0), (40, 3.0), (65, 2.0)])
def test_fit_solstice_unique_and_accurate(lat, mae_max):
    # Issue 5 target: MAE <= 3 deg at the solstice. The declination (23.4 deg) makes
    # the path a small circle, so the normal is unique: few pixels may be ambiguous.
    sc = scene(lat, SOLSTICE)
    fit = fit_normals(noisy_diffuse(sc), sc.light_dirs, mask=sc.mask, view=-sc.view)
    check_invariants(fit, sc.mask)
    v = fit.valid & sc.mask
    assert v.sum() >= 0.85 * sc.mask.sum(), "coverage"
    err = angle_deg(fit.normals, sc.normals)[v]
    assert err.mean() <= mae_max, f"MAE {err.mean():.2f}"
    assert fit.ambiguous[v].mean() < 0.05
    assert abs(fit.path_offset_deg + 23.4) < 0.5  # -declination (south-pole axis)
    # The irradiance profile (2.9x between 10 deg and noon here) within 3%: the
    # kd-weighted effective irradiance of a coloured surface differs from the
    # band mean by up to ~2% as the sun reddens.
    e_true = relative_irradiance(sc)
    assert e_true.min() < 0.4
    np.testing.assert_allclose(fit.irradiance, e_true, rtol=0.03)
    assert fit.irradiance_estimated


def test_ignoring_irradiance_biases_normals():
    # A flat irradiance (what the thesis assumed) must be measurably worse than the
    # joint estimate: this is the bias toward the noon sun the issue describes.
    sc = scene(40, SOLSTICE)
    intensity = noisy_diffuse(sc)
    joint = fit_normals(intensity, sc.light_dirs, mask=sc.mask, view=-sc.view)
    flat = fit_normals(
        intensity,
        sc.light_dirs,
        irradiance=np.ones(len(sc.light_dirs)),
        mask=sc.mask,
        view=-sc.view,
    )
    assert not flat.irradiance_estimated
    v = joint.valid & flat.valid
    e_joint = angle_deg(joint.normals, sc.normals)[v].mean()
    e_flat = angle_deg(flat.normals, sc.normals)[v].mean()
    assert e_flat > 2.0 * e_joint, (e_flat, e_joint)


def test_given_irradiance_is_kept():
    sc = scene(40, SOLSTICE)
    e = relative_irradiance(sc)
    fit = fit_normals(noisy_diffuse(sc), sc.light_dirs, irradiance=e, mask=sc.mask, view=-sc.view)
    np.testing.assert_allclose(fit.irradiance, e, rtol=1e-6)
    v = fit.valid
    assert angle_deg(fit.normals, sc.normals)[v].mean() <= 3.0


@pytest.mark.parametrize("lat", [0, 40])
def test_fit_equinox_is_ambiguous_with_right_candidates(lat):
    # Near the equinox the path is (almost) a great circle: most pixels cannot be made
    # unique by one day's data; one of the two candidates must be right (albedo
    # prior: the uniform-albedo rule, true for this one-material sphere).
    sc = scene(lat, EQUINOX)
    fit = fit_normals(noisy_diffuse(sc), sc.light_dirs, mask=sc.mask, view=-sc.view)
    check_invariants(fit, sc.mask)
    v = fit.valid & sc.mask
    assert v.sum() >= 0.9 * sc.mask.sum()
    # Pixels not ambiguous were mostly resolved by visibility (one candidate faces away).
    undecided = fit.ambiguous | ((fit.flags & FitFlag.RESOLVED_BY_VISIBILITY) != 0)
    assert undecided[v].mean() > 0.9
    assert fit.ambiguous[v].mean() > 0.5
    best = best_of(fit.n1, fit.n2, sc.normals)[v]
    # Issue target: 5 deg after the ambiguity step, so the right candidate must be
    # well within it (measured ~1.3 deg at lat 0 and 40).
    assert best.mean() <= 3.0, best.mean()
    # Mirror images about the path plane: n1 on the pole's side.
    p = fit.pole_cam
    amb = fit.ambiguous
    assert np.all((fit.n1[amb] @ p) >= -1e-6) and np.all((fit.n2[amb] @ p) <= 1e-6)


def test_equinox_keeps_a_given_irradiance_prior():
    # On a near-great-circle path a given irradiance is kept (the joint estimate drifts
    # from a good prior on realistic scenes, bench_outdoor equinox); with the true
    # profile as the prior the candidates are as good as with the estimate (~1.3 deg).
    sc = scene(40, EQUINOX)
    e_true = relative_irradiance(sc)
    fit = fit_normals(noisy_diffuse(sc), sc.light_dirs, e_true, mask=sc.mask, view=-sc.view)
    assert fit.path_condition < 0.1
    assert not fit.irradiance_estimated
    np.testing.assert_allclose(fit.irradiance / fit.irradiance.mean(), e_true / e_true.mean())
    v = fit.valid & sc.mask
    assert v.sum() >= 0.9 * sc.mask.sum()
    assert best_of(fit.n1, fit.n2, sc.normals)[v].mean() <= 3.0
    # At the solstice the same prior is only the start: the data decide.
    sol = scene(40, SOLSTICE)
    fit_s = fit_normals(
        noisy_diffuse(sol),
        sol.light_dirs,
        np.ones(len(sol.light_dirs)),
        mask=sol.mask,
        view=-sol.view,
        estimate_irradiance=True,
    )
    assert fit_s.irradiance_estimated
    e_s = fit_s.irradiance / fit_s.irradiance.max()  # scale: the prior's mean
    np.testing.assert_allclose(e_s, relative_irradiance(sol), rtol=0.03)


def test_cast_shadows_rejected():
    # Composite scene: spheres and a cylinder on the ground cast shadows on each other
    # and the ground. Frames in cast shadow must be rejected, not fitted.
    sc = scene(40, SOLSTICE, shape="composite", size=(64, 64))
    fit = fit_normals(noisy_diffuse(sc), sc.light_dirs, mask=sc.mask, view=-sc.view)
    check_invariants(fit, sc.mask)
    lit = np.einsum("hwc,fc->fhw", sc.normals, sc.light_dirs) > 0.1
    cast = (sc.shadow & lit).any(0) & sc.mask
    v = fit.valid & cast
    assert v.sum() > 300
    assert ((fit.flags & FitFlag.CAST_SHADOW) != 0)[v].mean() > 0.9
    err = angle_deg(fit.normals, sc.normals)[v]
    # Measured 2.01 deg with the cast runs grown in time (3.04 without).
    assert err.mean() <= 2.5, err.mean()


def test_cast_shadow_runs_grow_in_time():
    # A cast shadow covers consecutive frames. Its frames next to the terminator are
    # dark but barely below a model that tilts its terminator onto the shadow's edge;
    # kept as inliers they drag the normal. Growing the run over dark neighbouring frames
    # removes that pull (measured on this scene, cast-shadow pixels valid in both fits:
    # 2.39 -> 1.99 deg).
    sc = scene(40, SOLSTICE, shape="composite", size=(64, 64))
    lit = np.einsum("hwc,fc->fhw", sc.normals, sc.light_dirs) > 0.1
    cast = (sc.shadow & lit).any(0) & sc.mask
    intensity = noisy_diffuse(sc)
    grown = fit_normals(intensity, sc.light_dirs, mask=sc.mask, view=-sc.view)
    plain = fit_normals(
        intensity,
        sc.light_dirs,
        mask=sc.mask,
        view=-sc.view,
        cast_grow_sigmas=np.inf,
        cast_dark_sigmas=np.inf,
    )
    check_invariants(plain, sc.mask)
    v = grown.valid & plain.valid & cast
    assert v.sum() > 300
    e_grown = angle_deg(grown.normals, sc.normals)[v].mean()
    e_plain = angle_deg(plain.normals, sc.normals)[v].mean()
    assert e_grown <= e_plain - 0.25, (e_grown, e_plain)
    # Pixels without a cast shadow lose nothing (they only see the joint irradiance move).
    none = sc.mask & ~(sc.shadow & lit).any(0) & grown.valid & plain.valid
    e_none_grown = angle_deg(grown.normals, sc.normals)[none].mean()
    e_none_plain = angle_deg(plain.normals, sc.normals)[none].mean()
    assert e_none_grown <= e_none_plain + 0.1, (e_none_grown, e_none_plain)


def test_saturated_samples_excluded():
    sc = scene(40, SOLSTICE)
    intensity = noisy_diffuse(sc)
    clip = 0.8 * np.nanmax(intensity)
    clipped = np.minimum(intensity, clip)
    valid = intensity < clip
    assert (~valid).sum() > 200
    fit = fit_normals(clipped, sc.light_dirs, mask=sc.mask, valid=valid, view=-sc.view)
    naive = fit_normals(clipped, sc.light_dirs, mask=sc.mask, view=-sc.view)
    touched = (~valid).any(0) & fit.valid & naive.valid
    e_fit = angle_deg(fit.normals, sc.normals)[touched].mean()
    e_naive = angle_deg(naive.normals, sc.normals)[touched].mean()
    assert e_fit <= 3.0 and e_fit < e_naive, (e_fit, e_naive)
    assert np.all(fit.flags[(~valid).any(0) & sc.mask] & FitFlag.INVALID_SAMPLES)


def test_colour_stack_gives_channel_albedo():
    sc = scene(40, SOLSTICE)
    rng = np.random.default_rng(1)
    stack = sc.diffuse + rng.normal(0, NOISE / 3, sc.diffuse.shape).astype(np.float32)
    fit = fit_normals(stack, sc.light_dirs, mask=sc.mask, view=-sc.view)
    assert fit.albedo.shape == sc.kd.shape
    v = fit.valid
    # Albedo per unit E (max 1): kd * E_max(band); the ratios between channels are
    # the body colour's up to the sun's colour at the brightest frame (within 5%).
    ratio = fit.albedo[v] / fit.albedo[v].sum(-1, keepdims=True)
    kd = sc.kd[v] / sc.kd[v].sum(-1, keepdims=True)
    sun = sc.illuminant[np.argmax(sc.irradiance)]
    expect = kd * sun / (kd * sun).sum(-1, keepdims=True)
    np.testing.assert_allclose(np.median(ratio, axis=0), np.median(expect, axis=0), rtol=0.05)


def test_thesis_method_and_its_irradiance_bias():
    sc = scene(40, SOLSTICE)
    intensity = noisy_diffuse(sc)
    plain = thesis_normals(intensity, sc.light_dirs, mask=sc.mask, view=-sc.view)
    given = thesis_normals(
        intensity, sc.light_dirs, mask=sc.mask, view=-sc.view, irradiance=sc.irradiance
    )
    for res in (plain, given):
        nan = ~res.valid
        assert np.all(
            res.flags[nan] & (PeakFlag.OUTSIDE_MASK | PeakFlag.TOO_FEW_LIT | PeakFlag.PEAK_AT_END)
        )
        np.testing.assert_allclose(np.linalg.norm(res.n1[res.valid], axis=-1), 1, atol=1e-4)
    b_plain = best_of(plain.n1, plain.n2, sc.normals)[plain.valid]
    b_given = best_of(given.n1, given.n2, sc.normals)[given.valid]
    # Measured: ~1.3 deg with the irradiance given, ~7.5 deg with it assumed flat
    # (the peak of E_f cos(theta_f) moves toward noon).
    assert b_given.mean() <= 2.5, b_given.mean()
    assert b_plain.mean() > 2.0 * b_given.mean()
    assert given.valid.sum() >= 0.8 * sc.mask.sum()
    # Pixels whose peak is at the first or last frame are flagged, not guessed.
    assert (given.flags & PeakFlag.PEAK_AT_END).any()


def test_thesis_kd_from_brightest_pixels():
    sc = scene(40, SOLSTICE)
    res = thesis_normals(sc.diffuse[..., 1], sc.light_dirs, mask=sc.mask, irradiance=sc.irradiance)
    # Green band: kd_g * E_g / E_mean at a surface facing the sun, E_g/E_mean ~ 1.
    kd_g = float(np.median(sc.kd[sc.mask][:, 1]))
    assert abs(res.kd_sun - kd_g) / kd_g < 0.05, (res.kd_sun, kd_g)
    assert np.nanmax(res.phi_deg) > 45


def test_thesis_sequence_evidence_resolves_solstice_candidates():
    # At the solstice the mirror image about the great circle through s* is lit in other
    # frames: the whole sequence prefers the right candidate. On a noisy sphere (uniform
    # albedo, irradiance given) the resolved thesis normals must be as good as the best
    # of the two candidates (measured: 1.3 deg both, decisive on ~90 % of the pixels);
    # before the evidence, integrability alone left flat stretches on n1 (~20 deg).
    from solargonio.ambiguity import resolve_fit

    sc = scene(40, SOLSTICE)
    res = thesis_normals(
        noisy_diffuse(sc), sc.light_dirs, mask=sc.mask, view=-sc.view, irradiance=sc.irradiance
    )
    ok = res.valid
    e1 = angle_deg(res.n1, sc.normals)[ok]
    e2 = angle_deg(res.n2, sc.normals)[ok]
    ev = res.evidence[ok]
    far = np.abs(e1 - e2) > 10.0  # candidates apart: a wrong choice would cost > 10 deg
    assert np.mean((ev[far] > 0) == (e1[far] < e2[far])) >= 0.97
    assert np.isfinite(res.evidence_sigma) and res.evidence_sigma > 0
    resolved = np.asarray(resolve_fit(res).normals)
    err = angle_deg(resolved, sc.normals)[ok]
    best = np.minimum(e1, e2)
    # 0.5 deg above the best choice: a few boundary pixels may still go wrong.
    assert err.mean() <= best.mean() + 0.5, (err.mean(), best.mean())
    assert err.mean() <= 2.5


def test_thesis_kd_per_material():
    # Two body colours of different brightness: one K_D^sun (the brighter's) makes the dark
    # half's phi too large; per material (labels from the chromaticity) each half gets its
    # own (within 5 % of its true value x the green band's irradiance share, as above).
    from solargonio.normals import material_labels

    sc = scene(40, SOLSTICE)
    h, w = sc.mask.shape
    dark = np.zeros((h, w), bool)
    dark[:, : w // 2] = True
    tint = np.where(dark[..., None], [0.25, 0.5, 1.0], [1.0, 0.9, 0.8]).astype(np.float32)
    diffuse = sc.diffuse * tint[None]
    labels = material_labels(diffuse, sc.mask)
    lit = sc.mask & (labels >= 0)  # -1: never lit (no colour to see)
    assert lit.sum() >= 0.8 * sc.mask.sum()
    assert len(np.unique(labels[lit])) == 2
    assert np.all(labels[lit & dark] == labels[lit & dark][0])
    g = diffuse[..., 1]
    one = thesis_normals(g, sc.light_dirs, mask=sc.mask, irradiance=sc.irradiance)
    per = thesis_normals(g, sc.light_dirs, mask=sc.mask, irradiance=sc.irradiance, materials=labels)
    kd_g = float(np.median(sc.kd[sc.mask][:, 1]))
    lab_dark = labels[lit & dark][0]
    assert abs(per.kd_labels[lab_dark] - 0.5 * kd_g) / (0.5 * kd_g) < 0.05, per.kd_labels
    assert abs(per.kd_labels[1 - lab_dark] - 0.9 * kd_g) / (0.9 * kd_g) < 0.05, per.kd_labels
    sel_one = one.valid & dark
    sel_per = per.valid & dark
    b_one = best_of(one.n1, one.n2, sc.normals)[sel_one].mean()
    b_per = best_of(per.n1, per.n2, sc.normals)[sel_per].mean()
    # Measured: ~1 deg per material vs tens of degrees with the bright half's K_D^sun.
    assert b_per <= 3.0 and b_one >= 3.0 * b_per, (b_per, b_one)


def test_stress_six_frames_grazing_dark_and_tiny():
    # A single day of 6 frames from 3 deg elevation, near-black pixels, a 3-pixel mask.
    sc = synth.sun_path_scene(
        latitude_deg=40,
        date=SOLSTICE,
        shape="sphere",
        size=(32, 32),
        n_frames=6,
        min_elevation_deg=3.0,
        material="matte",
    )
    intensity = noisy_diffuse(sc)
    intensity[:, :8, :] *= 1e-3  # near-black rows
    fit = fit_normals(intensity, sc.light_dirs, mask=sc.mask, view=-sc.view)
    check_invariants(fit, sc.mask)
    dark = np.zeros_like(sc.mask)
    dark[:8] = True
    dark &= sc.mask
    # Dark pixels: unknown or flagged low-signal / low-confidence, never confident garbage.
    d_ok = fit.valid & dark
    assert np.all(
        (fit.flags[d_ok] & (FitFlag.LOW_SIGNAL | FitFlag.ILL_CONDITIONED | FitFlag.AMBIGUOUS))
        | (fit.uncertainty_deg[d_ok] > 1.0)
    )
    tiny = np.zeros_like(sc.mask)
    ys, xs = np.nonzero(sc.mask)
    tiny[ys[:3], xs[:3]] = True
    fit_tiny = fit_normals(intensity, sc.light_dirs, mask=tiny, view=-sc.view)
    check_invariants(fit_tiny, tiny)
    th = thesis_normals(intensity, sc.light_dirs, mask=sc.mask)
    assert np.all(np.isfinite(th.n1[th.valid]))


def test_never_lit_pixels_are_unknown():
    sc = scene(40, SOLSTICE)
    intensity = noisy_diffuse(sc)
    intensity[:, 20:28, 20:28] = np.random.default_rng(3).normal(0, NOISE, (24, 8, 8))
    fit = fit_normals(intensity, sc.light_dirs, mask=sc.mask, view=-sc.view)
    check_invariants(fit, sc.mask)
    block = fit.flags[20:28, 20:28]
    assert np.mean(~fit.valid[20:28, 20:28] | ((block & FitFlag.LOW_SIGNAL) != 0)) > 0.95


def test_ground_bounce_model_reduces_error():
    # Direct sun + light bounced off the ground (no sky): faces turned from the sky get
    # up to ~20% extra. Measured cost of ignoring it, on the directly lit pixels:
    # ~5.4 deg MAE; with the model rho E max(0, u.s) (1 - n.u)/2: ~1.6 deg.
    sc = scene(40, SOLSTICE, sky=False, ground_bounce=True)
    m = sc.mask
    up = sc.camera_from_enu @ np.array([0.0, 0.0, 1.0])
    # Effective ground reflectance of the renderer's bounce, from its ground truth:
    # ambient / (kd E max(0, u.s) (1 - n.u)/2) (kd-weighted bands, ground occlusion).
    nu = sc.normals @ up
    model = (
        sc.kd.sum(-1)[None]
        * sc.irradiance[:, None, None]
        * np.maximum(sc.light_dirs @ up, 0)[:, None, None]
        * (1 - nu[None])
        / 2
    )
    sel = m[None] & (model > 0.002)
    rho = float(np.median(sc.ambient.sum(-1)[sel] / model[sel]))
    assert 0.1 < rho < 0.4
    intensity = (sc.diffuse + sc.ambient).sum(-1)
    intensity = intensity + np.random.default_rng(0).normal(0, NOISE, intensity.shape)
    e = relative_irradiance(sc)
    plain = fit_normals(intensity, sc.light_dirs, irradiance=e, mask=m, view=-sc.view)
    bounce = fit_normals(
        intensity, sc.light_dirs, irradiance=e, mask=m, view=-sc.view, up_cam=up, ground_albedo=rho
    )
    # Pixels the sun lights directly in >= 4 frames: a face lit only by the ground
    # is indistinguishable from a dark face turned up (documented limitation).
    lit = (np.einsum("hwc,fc->fhw", sc.normals, sc.light_dirs) > 0.1).sum(0) >= 4
    v = plain.valid & bounce.valid & lit
    assert v.sum() > 0.9 * (m & lit).sum()
    e_plain = angle_deg(plain.normals, sc.normals)[v].mean()
    e_bounce = angle_deg(bounce.normals, sc.normals)[v].mean()
    assert e_bounce <= 2.5 and e_bounce < 0.5 * e_plain, (e_bounce, e_plain)


def test_bad_input_is_reported():
    sc = scene(40, SOLSTICE)
    intensity = noisy_diffuse(sc)
    with pytest.raises(InputError, match="sun_cam"):
        fit_normals(intensity, sc.light_dirs[:-1], mask=sc.mask)
    with pytest.raises(InputError, match="mask"):
        fit_normals(intensity, sc.light_dirs, mask=sc.mask[:-1])
    with pytest.raises(InputError, match="irradiance"):
        fit_normals(intensity, sc.light_dirs, irradiance=-np.ones(len(sc.light_dirs)))
    with pytest.raises(InputError, match="up_cam"):
        fit_normals(intensity, sc.light_dirs, ground_albedo=0.2)
    with pytest.raises(InputError, match="intensity"):
        fit_normals(intensity[:2], sc.light_dirs[:2])
    with pytest.raises(InputError, match="intensity"):
        thesis_normals(intensity[..., 0], sc.light_dirs)
    with pytest.raises(InputError, match="mask"):
        fit_normals(intensity, sc.light_dirs, mask=np.zeros_like(sc.mask))
    with pytest.raises(InputError, match="view"):
        fit_normals(intensity, sc.light_dirs, mask=sc.mask, view=sc.view)  # toward the camera


def test_joint_irradiance_fit_is_reproducible_run_to_run():
    # The per-frame irradiance system is summed over pixels in parallel; the sum must not
    # depend on how the threads split the work, or thresholds flip in a few pixels from one
    # run to the next. Five runs on the same input must agree to the bit.
    sc = scene(40, SOLSTICE, size=(64, 64))
    intensity = noisy_diffuse(sc)
    runs = [fit_normals(intensity, sc.light_dirs, mask=sc.mask, view=-sc.view) for _ in range(5)]
    for other in runs[1:]:
        np.testing.assert_array_equal(other.irradiance, runs[0].irradiance)
        np.testing.assert_array_equal(other.normals, runs[0].normals)
