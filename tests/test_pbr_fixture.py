"""The pipeline on a timelapse from an independent physically based renderer (Mitsuba 3).

fixtures/pbr_outdoor/ was rendered by bench/pbr/render_outdoor.py (``--fixture``): latitude
40.44 N, 21 June, 14 frames of 48x64 between 10 degree sun elevations, Hosek-Wilkie sun and sky
(turbidity 3), a Lambertian ground of albedo 0.2, two spheres, a cylinder and a box in
``roughplastic`` (GGX, IOR 1.5) with multicoloured textures, path traced (interreflection,
cast shadows), then shot/read noise, 12 bits and clipping. Its ground_truth.npz holds the
normals (OpenCV camera frame), the object mask, and noiseless passes: ``pass_diffuse`` (the
same render with the specular coating off) and ``pass_sun_direct`` (direct sun only, on the
body reflection).

Nothing here needs Mitsuba except the camera-convention test, which is skipped without it.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "fixtures" / "pbr_outdoor"
LUMA = np.array([0.2126, 0.7152, 0.0722])


def _bench_module(name: str):
    spec = importlib.util.spec_from_file_location(
        f"pbr_{name}", ROOT / "bench" / "pbr" / f"{name}.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def truth():
    return dict(np.load(FIXTURE / "ground_truth.npz"))


@pytest.fixture(scope="module")
def timelapse():
    from solargonio.timelapse import load_timelapse

    return load_timelapse(FIXTURE)


def _angles(est, gt, mask):
    e, g = est[mask], gt[mask]
    ok = np.all(np.isfinite(e), -1)
    e = e[ok] / np.linalg.norm(e[ok], axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(e * g[ok], -1), -1, 1))), ok.mean()


# --------------------------------------------------------------------------- conventions


def test_mitsuba_camera_matches_solargonio_camera():
    """A known ENU point images at the same pixel through Mitsuba's sensor (rays and a
    rendered marker) and through solargonio.camera.Camera.project_points."""
    pytest.importorskip("mitsuba")
    ro = _bench_module("render_outdoor")
    try:
        mi = ro.init_mitsuba()
    except Exception as err:  # noqa: BLE001 - no working variant on this machine
        pytest.skip(f"Mitsuba has no working variant here: {err}")
    from solargonio.camera import Camera

    cam = Camera.pinhole(40, 32, fov_deg=50.0).oriented(37.0, -25.0, 8.0)  # roll: not symmetric
    pos = np.array([1.0, -2.0, 1.5])
    to_world = mi.ScalarTransform4f(ro.mitsuba_to_world(cam, pos).tolist())
    marker = pos + 5.0 * cam.camera_to_enu(cam.pixel_rays(27.3, 9.6))  # off-centre on purpose
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "direct"},
        "sensor": {"type": "perspective", "fov": 50.0, "fov_axis": "x", "to_world": to_world,
                   "film": {"type": "hdrfilm", "width": 40, "height": 32,
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "multijitter", "sample_count": 64}},
        "marker": {"type": "sphere", "center": marker.tolist(), "radius": 0.2,
                   "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}}},
    })  # fmt: skip
    # 1. ray directions through pixel centres
    sensor = scene.sensors()[0]
    uu, vv = np.meshgrid([0.0, 13.0, 39.0], [0.0, 20.0, 31.0])
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(mi.Float((uu.ravel() + 0.5) / 40),
                                                    mi.Float((vv.ravel() + 0.5) / 32)),
                               mi.Point2f(0.5, 0.5))  # fmt: skip
    d_enu = np.stack([np.array(c) for c in (ray.d.x, ray.d.y, ray.d.z)], -1)
    np.testing.assert_allclose(cam.enu_to_camera(d_enu), cam.pixel_rays(uu.ravel(), vv.ravel()),
                               atol=2e-5)  # fmt: skip
    # 2. the rendered marker's centroid is where Camera projects its centre. The 0.2 m sphere
    # at 5 m images as a ~1.7 px radius disc: pixel binning moves the centroid by < 0.01 px
    # and perspective (the image of an off-axis sphere is an ellipse shifted outward) by
    # ~(r/d)^2 x offset < 0.01 px, so 0.05 px would catch a half-pixel or flipped convention
    img = np.asarray(mi.render(scene), np.float64)[..., 0]
    v, u = np.mgrid[0:32, 0:40]
    centroid = np.array([(u * img).sum(), (v * img).sum()]) / img.sum()
    expect = cam.project_points(cam.enu_to_camera(marker - pos))
    np.testing.assert_allclose(centroid, expect, atol=0.05)
    np.testing.assert_allclose(expect, [27.3, 9.6], atol=1e-6)


def test_fixture_ground_truth_is_consistent(truth, timelapse):
    """The folder's metadata gives the renderer's sun, and the truth follows our conventions."""
    mask = truth["mask"]
    assert timelapse.frames.shape == (14, 48, 64, 3)
    assert 300 < mask.sum() < 0.6 * mask.size
    np.testing.assert_allclose(timelapse.sun_cam, truth["sun_cam"], atol=1e-5)
    n = truth["normals"][mask]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-4)
    assert (n[:, 2] < 0).all()  # facing the camera
    assert np.isnan(truth["normals"][~mask]).all()


def test_fixture_direct_sun_pass_is_nearly_lambertian(truth):
    """Lambertian least squares on the noiseless direct-sun pass, with the true lit frames and
    the true sun irradiance, recovers the true normals: the renderer, the ephemeris and the
    camera agree. Tolerance 8 deg mean: the only model error left is the roughplastic body's
    Fresnel transmission (darker at grazing incidence, ~0.6 of Lambert at cos(i) < 0.3 vs
    0.8 near normal incidence), measured at 5-7 deg by bench/pbr/evaluate.py's oracle ladder."""
    mask = truth["mask"]
    n_true = np.nan_to_num(truth["normals"].astype(np.float64))
    sun = truth["sun_cam"].astype(np.float64)
    e = truth["sun_rgb"].astype(np.float64) @ LUMA
    direct = truth["pass_sun_direct"].astype(np.float64) @ LUMA
    cos = np.einsum("hwk,fk->fhw", n_true, sun)
    alb = truth["albedo"].astype(np.float64) @ LUMA
    lit = mask[None] & (cos > 0.05) & (direct > 0.3 * alb * e[:, None, None] * cos / np.pi)
    y = np.where(lit, direct / e[:, None, None], 0.0).reshape(len(sun), -1)
    w = lit.reshape(len(sun), -1).astype(float)
    a = np.einsum("fp,fi,fj->pij", w, sun, sun)
    b = np.einsum("fp,fi->pi", y, sun)
    good = (w.sum(0) >= 4) & (np.linalg.cond(a) < 1e5) & mask.ravel()
    est = np.full((mask.size, 3), np.nan)
    est[good] = np.linalg.solve(a[good], b[good][..., None])[..., 0]
    ang, cover = _angles(est.reshape(mask.shape + (3,)), truth["normals"], mask)
    assert cover > 0.85
    assert ang.mean() < 8.0, f"mean {ang.mean():.2f} deg"
    assert np.median(ang) < 7.0


# --------------------------------------------------------------------------- the pipeline


def _outdoor():
    try:
        return importlib.import_module("solargonio.outdoor")
    except ImportError as err:
        pytest.skip(f"solargonio.outdoor is not on this branch yet ({err})")


@pytest.fixture(scope="module")
def outdoor_run(truth):
    """The pipeline on the fixture with the true object mask (one run for the tests below)."""
    return _outdoor().run_outdoor(FIXTURE, mask=truth["mask"], mesh="none", html=False)


def _true_sunlit_frames(truth):
    """Per pixel, frames in which the renderer's direct-sun pass shows the sun: n.s > 0.05 and
    the direct-sun body radiance above 0.3x a Lambertian surface's (not in cast shadow)."""
    n_true = np.nan_to_num(truth["normals"].astype(np.float64))
    cos = np.einsum("hwk,fk->fhw", n_true, truth["sun_cam"].astype(np.float64))
    e = truth["sun_rgb"].astype(np.float64) @ LUMA
    direct = truth["pass_sun_direct"].astype(np.float64) @ LUMA
    alb = truth["albedo"].astype(np.float64) @ LUMA
    return ((cos > 0.05) & (direct > 0.3 * alb * e[:, None, None] * cos / np.pi)).sum(axis=0)


def test_outdoor_never_sunlit_pixels_are_unknown_on_pbr_fixture(truth, outdoor_run):
    """Numerical honesty on an independent renderer: the undersides of the spheres and the
    cylinder, lit only by the ground and the sky (0-3 sunlit frames of 14), follow the ground's
    irradiance curve like a dark upward-facing surface in the sun. The pipeline must return
    them as unknown (NaN, confidence 0, flagged NEVER_LIT / FEW_LIT / GRAZING_ONLY), not as
    confident 100-150 deg errors. Measured 2026-12-13: 1 of the 39 such pixels is returned
    (main before: 11, with a mean error of 120 deg); tolerance 3, i.e. <= 8 %. And of all
    the returned object pixels at most 1 % may be more than 90 deg off (measured 1 of 590;
    before: 16 of 611)."""
    outdoor = _outdoor()
    mask = truth["mask"]
    res = outdoor_run
    never = mask & (_true_sunlit_frames(truth) <= 3)
    assert never.sum() >= 30  # the fixture has them (39): the test would be vacuous otherwise
    known = np.all(np.isfinite(res.normals), -1)
    returned = never & known
    assert returned.sum() <= 3, f"{returned.sum()} of {never.sum()} never-sunlit pixels returned"
    unknown_bits = outdoor.FLAG_NEVER_LIT | outdoor.FLAG_FEW_LIT | outdoor.FLAG_GRAZING_ONLY
    flagged = never & ~known & ((res.flags & unknown_bits) != 0)
    assert flagged.sum() >= never.sum() - 3 - returned.sum()
    assert np.all(res.confidence[never & ~known] == 0.0)
    ang, _ = _angles(res.normals, truth["normals"], mask)
    assert (ang > 90.0).mean() <= 0.01, f"{(ang > 90).sum()} of {ang.size} returned > 90 deg off"


def test_outdoor_confidence_ranks_errors_on_pbr_fixture(truth, outdoor_run):
    """The confidence map must say where the normals are wrong: on the renderer's scene (model
    errors the pipeline does not know: the coating's highlights and sky reflection, its
    Fresnel transmission, interreflection) the more confident pixels must be the more accurate.
    Measured 2026-12-13 with the model-fit term (residual RMS vs the fit's typical residual):
    Spearman rank correlation of confidence with angular error -0.67 (-0.64 without it), mean
    error of the most confident half 5.2 deg (5.9 without; all returned pixels: 11.1); at
    1595c6e -0.67 / 5.2 deg (-0.62 / 5.9 without). Since the first fit's reliability gate reads
    residuals relative to albedo too (branch automask) the normals are better (all returned
    pixels 10.9 -> 10.1 deg, most confident half 5.2 deg as before), and with fewer large errors
    left to rank the correlation is -0.56. Tolerances -0.52 (a confidence that ranks) and
    5.6 deg (fails without the model-fit term)."""
    from scipy.stats import spearmanr

    mask = truth["mask"]
    res = outdoor_run
    known = mask & np.all(np.isfinite(res.normals), -1)
    ang, _ = _angles(res.normals, truth["normals"], known)
    conf = res.confidence[known]
    rho = spearmanr(conf, ang)[0]
    assert rho <= -0.52, f"rank correlation {rho:.3f}"
    top = conf >= np.median(conf)
    assert ang[top].mean() <= 5.6, f"most confident half: {ang[top].mean():.2f} deg"
    assert ang[top].mean() < 0.6 * ang.mean()


@pytest.mark.xfail(
    strict=False,
    reason="measured 2026-12-13 at 1595c6e (never-sunlit and grazing-only pixels unknown since "
    "bd2c172): mean 10.9 deg, median 6.85 deg, coverage 81.6 % (13.9 / 7.4 / 85.3 % before bd2c172; "
    "16.1 / 7.1 / 87.8 % at 7c25bee). "
    "Left: pixels facing the sky at 20-60 deg elevation (the sky, 24 % of the light on sunlit "
    "samples and 0.6-1.2x its day mean, is not removed exactly) and the body's Fresnel "
    "transmission; coverage: 7 % of the sunlit object pixels fit a normal facing away from the "
    "camera (bench/pbr/RESULTS.md)",
)
def test_outdoor_normals_on_pbr_fixture(truth, outdoor_run):
    """issue 5 on an independent renderer. Target: the issue's solstice MAE <= 3 deg is for
    our own synthetic data; here the body's Fresnel transmission alone costs 5-7 deg to any
    Lambertian method (see the direct-sun test), so the stated tolerance is mean <= 8 deg,
    median <= 6 deg, over >= 90 % of the object pixels (the never-sunlit 5 % excluded from
    the mean by being unknown, see the test above)."""
    mask = truth["mask"]
    res = outdoor_run
    assert res.normals.shape == mask.shape + (3,)
    ang, cover = _angles(res.normals, truth["normals"], mask)
    assert cover >= 0.90, f"coverage {cover:.1%}"
    assert ang.mean() <= 8.0, f"mean {ang.mean():.2f} deg, median {np.median(ang):.2f}"
    assert np.median(ang) <= 6.0


def _separation_psnr(truth, timelapse):
    """PSNR [dB] (peak = saturation 1.0, over the mask) of the separation core's diffuse on
    the frames with the true diffuse sky light removed, against the specular-free, sky-free
    render (``pass_sun_diffuse``: direct sun + its bounce), and of the unseparated frames."""
    try:
        separation = importlib.import_module("solargonio.separation")
    except ImportError as err:
        pytest.skip(f"solargonio.separation is not on this branch yet ({err})")
    mask = truth["mask"]
    ref = truth["pass_sun_diffuse"].astype(np.float64)
    sky = np.nan_to_num(truth["pass_diffuse"].astype(np.float64) - ref)
    frames = (timelapse.frames - sky).astype(np.float32)
    sep = separation.separate(frames, mask=mask, saturated=timelapse.saturated)

    def psnr(x):
        x = np.asarray(x, np.float64)[:, mask]
        ok = np.isfinite(x)
        return 10 * np.log10(1.0 / np.mean((x[ok] - ref[:, mask][ok]) ** 2))

    return psnr(sep.diffuse), psnr(frames)


def test_separation_removes_highlights_on_pbr_fixture(truth, timelapse):
    """With the sky term removed first (the thesis's order, Sec 6.3 before 6.4) the separation
    core, estimating the sun's colour itself, must remove the GGX highlights: at least 3 dB
    better than leaving the frames unseparated. (On the raw frames, with the blue sky as a
    third colour, it gains nothing: 27.2 -> 27.2 dB, see bench/pbr/evaluate.py.)"""
    sep_db, raw_db = _separation_psnr(truth, timelapse)
    assert sep_db >= raw_db + 3.0, f"separated {sep_db:.1f} dB vs unseparated {raw_db:.1f} dB"


@pytest.mark.xfail(
    strict=False,
    reason="measured ~32 dB: the GGX highlights also mirror the blue sky, so K_S is not the "
    "sun's colour alone, and the sun reddens from frame to frame; the dichromatic model "
    "(two colours per pixel) cannot represent either",
)
def test_separation_reaches_target_on_pbr_fixture(truth, timelapse):
    """Target 38 dB: the noise floor here is ~48 dB (sensor sigma ~0.004, Monte Carlo
    ~0.003), so what is left is the model's; issue 2 asks 40 dB of synthetic data."""
    sep_db, _ = _separation_psnr(truth, timelapse)
    assert sep_db >= 38.0, f"separated {sep_db:.1f} dB"


def test_automatic_mask_keeps_the_objects_shadow_frames_on_pbr_fixture(truth, monkeypatch):
    """issue 5 as a user runs it, no mask: the automatic mask takes in the Lambertian ground
    (albedo 0.2), whose first-pass fit is far closer than the coated objects'. The objects'
    first fits must still count as reliable for their shadow frames (the sky stage's evidence):
    judged against the mask's typical residual in absolute terms only, 47 % of the object
    pixels passed with the ground in the mask (94 % without it) and the objects came back
    16.0 deg off; with the residual relative to albedo as the second reading, 72 % pass
    (measured 2026-12-13) and 15.6 deg. Tolerance: >= 65 % (fails with the absolute test)."""
    outdoor = _outdoor()
    seen = {}
    reliable_first_fit = outdoor._reliable_first_fit

    def spy(*args):
        seen["reliable"] = reliable_first_fit(*args)
        return seen["reliable"]

    monkeypatch.setattr(outdoor, "_reliable_first_fit", spy)
    res = outdoor.run_outdoor(FIXTURE, mask=None, mesh="none", html=False)
    mask = truth["mask"]
    assert res.stage("mask").stats["source"] == "automatic"
    share = seen["reliable"][mask].mean()
    assert share >= 0.65, f"{share:.1%} of the object pixels reliable for shadow frames"
