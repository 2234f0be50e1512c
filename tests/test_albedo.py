"""Albedo evidence on near-great-circle (equinox) sun paths: `solargonio.albedo`.

Scenes are small (64 x 64, 24 frames) renders of `solargonio.synth.sun_path_scene` with the
sensor noise, quantisation, sky (isotropic + circumsolar), ground bounce, air mass and cast
shadows on. Errors are against the renderer's ground truth; each tolerance says what was
measured when it was set and why the margin.
"""

from __future__ import annotations

import numpy as np
import pytest
from scenes import equinox_stage
from solargonio import synth
from solargonio.albedo import (
    EquinoxFlag,
    equinox_normals,
    fit_in_plane,
    material_segments,
    sky_view,
)
from solargonio.errors import InputError
from solargonio.outdoor import (
    FLAG_AMBIGUOUS,
    FLAG_LOW_MARGIN,
    clear_sky_irradiance,
    clear_sky_ratio,
    input_from_scene,
    run_outdoor,
)
from solargonio.sun import sun_path_geometry

_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


def _scene(**kw):
    args = dict(
        latitude_deg=40.0,
        longitude_deg=0.0,
        date="2026-03-20",
        n_frames=24,
        shape="sphere",
        size=(64, 64),
        material="lambertian",
        noise=0.005,
        seed=3,
    )
    args.update(kw)
    return synth.sun_path_scene(**args)


def _angles(n, truth, sel):
    d = np.clip(np.sum(n[sel] * truth[sel], axis=-1), -1.0, 1.0)
    return np.degrees(np.arccos(d))


def _mirror(n, pole):
    return n - 2.0 * (n @ pole)[..., None] * pole


def _summary(eq, scene):
    """(MAE, median, coverage, right-candidate fraction) against the truth."""
    fin = scene.mask & np.all(np.isfinite(eq.normals), -1)
    err = _angles(eq.normals, scene.normals, fin)
    two = fin & (eq.ambiguous | ((eq.flags & EquinoxFlag.BY_VISIBILITY) != 0))
    e_this = _angles(eq.normals, scene.normals, two)
    e_mirror = _angles(_mirror(eq.normals, eq.fit.pole), scene.normals, two)
    right = float(np.mean(e_this <= e_mirror)) if two.any() else float("nan")
    return float(err.mean()), float(np.median(err)), float(fin.sum() / scene.mask.sum()), right


def test_in_plane_fit_recovers_rho_n_perp_with_the_sky_in_the_frames():
    # The frames keep their sky: the per-pixel offset is identifiable at the equinox.
    scene = _scene()
    inp = input_from_scene(scene)
    pole = sun_path_geometry(inp.sun_cam).pole
    dni, _ = clear_sky_irradiance(inp.sun_elevation_deg)
    ratio = clear_sky_ratio(inp.sun_elevation_deg)
    fit = fit_in_plane(
        inp.frames @ _LUMA,
        inp.sun_cam,
        pole,
        irradiance=dni,
        sky_profile=ratio * dni / dni.mean(),
        mask=scene.mask,
        valid=~inp.saturated,
    )
    sel = scene.mask & fit.valid
    assert sel.mean() > 0.9 * scene.mask.mean()
    t = scene.normals[sel]
    t_perp = t - (t @ pole)[:, None] * pole
    m = fit.m[sel].astype(np.float64)
    assert np.max(np.abs(m @ pole)) < 1e-4  # m lies in the path plane
    cosang = np.sum(m * t_perp, 1) / (np.linalg.norm(m, axis=1) * np.linalg.norm(t_perp, axis=1))
    ang = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    # Measured: median 0.9 deg, 90th percentile 3.6 deg (ground bounce and sky-model residue
    # bend the in-plane direction of faces turned down); tolerance 2x.
    assert np.median(ang) < 2.0 and np.percentile(ang, 90) < 8.0
    # |m| = rho |n_perp| with a uniform albedo: its spread is the fit's (measured 3.4 % MAD).
    ratio_m = np.linalg.norm(m, axis=1) / np.linalg.norm(t_perp, axis=1)
    mad = np.median(np.abs(ratio_m / np.median(ratio_m) - 1))
    assert mad < 0.07, mad
    # The sky coefficient is positive where there are shadow samples.
    assert np.median(fit.sky[sel & (fit.sky_samples > 2)]) > 0


def test_uniform_sphere_at_the_equinox():
    # One albedo: the envelope of |m| is K_D^sun (thesis Sec 6.5); shiny material, sky,
    # bounce. Measured: MAE 8.9, median 6.1 deg, coverage 0.998, right 0.975. The issue's
    # 5 deg is not reached on one day (the in-plane error near the path plane becomes a
    # sqrt-amplified error of |n_p|); tolerances 1.3x the measured.
    scene = _scene(material="shiny")
    eq = equinox_stage(scene)
    mae, med, cov, right = _summary(eq, scene)
    assert mae <= 11.5 and med <= 8.0, (mae, med)
    assert cov >= 0.95 and right >= 0.95, (cov, right)
    assert len(eq.segments) == 1 and eq.segments[0]["source"] == "envelope"


def test_uniform_sphere_at_65_deg_reaches_the_equinox_mae_target():
    # At 65 deg N the path plane is steep and the sphere's fold line long: the in-plane data
    # and the envelope give candidates of 2.6 deg (oracle choice). A gap in the boundary band
    # merged both sides into one region with the kernel's default threshold (30 deg MAE,
    # half the pixels wrong); the wider band, chosen because its field is more integrable,
    # gives MAE 3.1, median 2.1 deg, right 0.94 (the 98 % is not reached: the wrong
    # pixels are at the fold, where the two candidates nearly coincide).
    scene = _scene(latitude_deg=65.0)
    eq = equinox_stage(scene)
    mae, med, cov, right = _summary(eq, scene)
    assert mae <= 5.0 and med <= 3.0, (mae, med)
    assert cov >= 0.95 and right >= 0.9, (cov, right)
    assert eq.report["boundary"]["tau_deg"] == 20.0


def test_multi_material_sphere():
    # Five body colours: five materials, an envelope each (a segment whose normals do not
    # cross the path plane borrows its material's). Measured: MAE 15.2, median 10.2,
    # coverage 0.79, right 0.960 (at 5e73434: 14.79 / 9.75 / 0.831 / 0.951; small kernel
    # regions whose own integrals are insignificant are undecided since eqboth's
    # `_small_and_insignificant`). Tolerances: about 1.2 deg and 0.025 coverage above/below
    # the measured numbers (the bounds were 17 / 11 / 0.85 before the fold test made no-fold
    # pixels unknown).
    scene = _scene(multicolor=True)
    eq = equinox_stage(scene)
    mae, med, cov, right = _summary(eq, scene)
    assert eq.report["materials"] >= 4
    assert mae <= 16.4 and med <= 11.4, (mae, med)
    assert cov >= 0.77 and right >= 0.93, (cov, right)


def test_textured_sphere_is_worse_but_not_garbage():
    # A multiplicative texture (smooth noise, soft stripes) makes the envelope a bound, not the
    # albedo, of most pixels: measured MAE 25, median 21 deg, right 0.77. This is the limit
    # of one day's data at the equinox (|n_p| needs the albedo); the test pins it so a change
    # that makes it worse shows.
    scene = _scene(texture=True)
    eq = equinox_stage(scene)
    mae, med, cov, right = _summary(eq, scene)
    assert mae <= 32.0 and med <= 27.0, (mae, med)
    assert right >= 0.7, right


def test_plane_stays_two_fold_and_flagged():
    # A plane's mirror candidates are both planes: integrability, visibility (here) and the
    # unvalidated sky cannot choose. The answer is unknown and flagged, not a plausible plane.
    scene = _scene(shape="plane")
    eq = equinox_stage(scene)
    und = (eq.flags & EquinoxFlag.UNDECIDED) != 0
    planar = (eq.flags & EquinoxFlag.PLANAR) != 0
    assert planar[scene.mask].mean() > 0.9
    assert und[scene.mask].mean() > 0.8
    assert np.all(np.isnan(eq.normals[und]))
    row = [r for r in eq.report["region_decisions"] if r["pixels"] >= 100]
    assert row and all(r["decided_by"].startswith("undecided") for r in row)


def test_sky_view_and_segments():
    up = np.array([0.0, -1.0, 0.0])
    assert sky_view(up, up, 0.2) == pytest.approx(1.0)
    assert sky_view(np.array([1.0, 0.0, 0.0]), up, 0.2) == pytest.approx(0.6)
    assert sky_view(-up, up, 0.2) == pytest.approx(0.2)
    chroma = np.zeros((8, 8, 3))
    chroma[:, :4] = (0.7, 0.2, 0.1)
    chroma[:, 4:] = (0.1, 0.3, 0.6)
    chroma[0, 0] = (0.1, 0.3, 0.6)  # a one-pixel part: too small for a segment
    mat, seg = material_segments(chroma, np.ones((8, 8), bool), min_pixels=4)
    assert len(np.unique(mat)) == 2
    assert seg[0, 0] == 0 and len(np.unique(seg[seg > 0])) == 2


def test_bad_inputs_name_the_argument():
    scene = _scene(size=(16, 16), n_frames=8)
    inp = input_from_scene(scene)
    with pytest.raises(InputError, match="pole"):
        fit_in_plane(inp.frames, inp.sun_cam, [0.0, 0.0, 0.0])
    with pytest.raises(InputError, match="sun_cam"):
        fit_in_plane(inp.frames, inp.sun_cam[:3], [0.0, 1.0, 0.0])
    with pytest.raises(InputError, match="mask"):
        equinox_normals(inp.frames, inp.sun_cam, mask=np.ones((3, 3), bool))


def test_pipeline_runs_the_albedo_stage_and_reports_the_evidence():
    scene = _scene(material="shiny")
    res = run_outdoor(input_from_scene(scene), mesh="none")
    st = res.stage("albedo")
    assert st.status == "run"
    assert res.stage("ambiguity").status == "skipped"
    assert "albedo stage" in res.stage("ambiguity").reason
    # report.json: the evidence used per segment (material) and per region, with margins.
    segs = st.stats["segments"]
    assert segs and all("source" in s and "material" in s and "envelope" in s for s in segs)
    pieces = st.stats["pieces"]
    assert pieces and all("decided_by" in p and "integrability_margin" in p for p in pieces)
    # Accuracy through the pipeline as in the stage alone (measured: MAE 8.9 deg, coverage
    # 0.998; with five body colours 21.7 deg / 0.965); tolerance 1.3x.
    fin = scene.mask & np.all(np.isfinite(res.normals), -1)
    err = _angles(res.normals, scene.normals, fin)
    assert err.mean() <= 11.5 and fin.sum() >= 0.95 * scene.mask.sum(), (err.mean(), fin.mean())
    # Undecided pixels: unknown and flagged (two-fold, low margin); no unknown goes unflagged.
    nan = res.mask & ~np.all(np.isfinite(res.normals), -1)
    assert np.all(res.flags[nan] != 0)
    low = (res.flags & (FLAG_AMBIGUOUS | FLAG_LOW_MARGIN)) == (FLAG_AMBIGUOUS | FLAG_LOW_MARGIN)
    assert low[nan].sum() >= st.stats["undecided_pixels"]


def test_several_days_make_the_path_unique():
    # Frames of two days a month apart: the directions leave the plane (condition > sin 5 deg),
    # the least-squares fit is unique, the albedo stage is skipped. Measured: MAE 2.4 deg,
    # coverage 0.98 (Feb 20 + Mar 20), 3.0 deg / 0.92 (Mar 20 + Apr 20).
    scene = _scene(date=["2026-02-20", "2026-03-20"], n_frames=12, material="shiny")
    res = run_outdoor(input_from_scene(scene), mesh="none")
    assert not res.geometry.ambiguous
    assert res.stage("albedo").status == "skipped"
    fin = scene.mask & np.all(np.isfinite(res.normals), -1)
    err = _angles(res.normals, scene.normals, fin)
    assert err.mean() <= 4.0 and fin.sum() >= 0.9 * scene.mask.sum(), (err.mean(), fin.mean())


def test_flat_envelope_of_a_cone_about_the_pole_is_no_albedo():
    """The front of a vertical cylinder seen from the pole's side at 40 N (azimuths +-20 deg
    about the view: ``|n_perp|`` 0.64-0.69, one angle to the path plane nearly everywhere) has
    no fold: its envelope is ``rho |n_perp|``, and taken as the albedo it put every normal
    into the path plane, 38.7 deg off (measured before `FOLD_MIN_DROP`; Mitsuba's cylinder
    front at the equinox: 55 deg). Now it is no albedo: unknown, not garbage."""
    sc = synth.sun_path_scene(
        latitude_deg=40.0, longitude_deg=0.0, date="2026-03-20", n_frames=24, size=(8, 8), seed=1
    )
    inp = input_from_scene(sc)
    sun, up = np.asarray(inp.sun_cam, float), inp.up_cam()
    el = np.degrees(np.arcsin(np.clip(sc.sun_enu[:, 2], -1.0, 1.0)))
    e = clear_sky_irradiance(el)[0]
    e, k = e / e.mean(), clear_sky_ratio(el)
    pole = sun_path_geometry(sun).pole
    north = pole - (pole @ up) * up
    north /= np.linalg.norm(north)
    facing = north if north[2] < 0 else -north  # toward the camera (n . ray < 0)
    side = np.cross(up, facing)
    h, w = 40, 48
    yy, xx = np.mgrid[0:h, 0:w]
    a = np.radians((xx - (w - 1) / 2) / ((w - 1) / 2) * 20.0)
    n = np.cos(a)[..., None] * facing + np.sin(a)[..., None] * side
    rho = 0.45 * (1.0 + 0.08 * np.sin(xx / 2.0) * np.cos(yy / 3.0))
    shade = np.clip(np.einsum("fk,hwk->fhw", sun, n), 0.0, None)
    y = e[:, None, None] * rho * shade + (k * e)[:, None, None] * rho * sky_view(n, up, 0.2)
    y = y + np.random.default_rng(0).normal(0.0, 0.003, y.shape)
    r = equinox_normals(y.astype(np.float32), sun, up_cam=up, irradiance=e, sky_profile=k * e)
    assert [row["source"] for row in r.segments] == [
        "none (no fold, no folded segment of its material)"
    ]
    assert r.segments[0]["flat"] and r.segments[0]["ridge_inside"]
    fin = np.isfinite(r.normals[..., 0])
    err = np.degrees(np.arccos(np.clip(np.sum(r.normals[fin] * n[fin], -1), -1.0, 1.0)))
    assert not (err > 20.0).any()
    assert (r.flags[~fin] & EquinoxFlag.NO_ALBEDO).all()


def test_equinox_outputs_remove_the_sky_the_normals_saw():
    """At the equinox the normals see the frames less the equinox stage's own sky ``c g_f``; the
    outputs must agree: frames_no_sky has that luminance, sky.exr is its day mean, and the
    specular component (frames_no_sky - diffuse) is the separation's. Before, frames_no_sky and
    diffuse/ kept the sky stage's sky while sky.exr held the equinox stage's (on this scene
    their day means differed by up to 0.07, 30 % of the sky)."""
    import solargonio.albedo as albedo_mod

    scene = _scene(material="shiny", size=(48, 48))
    inp = input_from_scene(scene)
    frames_in = np.array(inp.frames, dtype=np.float64)
    seen = {}
    stage = albedo_mod.equinox_stage

    def spy(*a, **k):
        seen["eq"] = out = stage(*a, **k)
        return out

    albedo_mod.equinox_stage = spy
    try:
        res = run_outdoor(inp, mesh="none")
    finally:
        albedo_mod.equinox_stage = stage
    eq = seen["eq"]
    sel = np.isfinite(eq.sky_luminance) & res.mask
    assert sel.sum() > 0.8 * res.mask.sum()
    no_sky = np.asarray(res.frames_no_sky, np.float64)
    removed = (frames_in - no_sky) @ _LUMA.astype(np.float64)  # (F, H, W)
    c, g = eq.result.fit.sky, eq.result.fit.sky_profile
    want = c[None] * g[:, None, None]
    # float32 frames: the luminance agrees to rounding (1e-5 of a unit signal).
    assert np.abs(removed[:, sel] - want[:, sel]).max() < 1e-4
    sky_l = np.asarray(res.sky, np.float64) @ _LUMA.astype(np.float64)
    assert np.abs(removed.mean(0)[sel] - sky_l[sel]).max() < 1e-4
