"""``solargonio demo`` at a small size: outputs exist and demo.json's accuracy is right.

The demo's numbers are checked twice: against fixed bounds (stated with their reasons), and
against the same errors recomputed here from the files the demo wrote and a fresh render of
the same seeded scene, so a demo that reports flattering numbers fails.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from solargonio import io as sio
from solargonio.cli import main
from solargonio.demo import Stage, demo_scene, run_demo
from solargonio.errors import DegenerateSceneError

SIZE, FRAMES = 64, 24


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo"
    code = main(["demo", "--out", str(out), "--size", str(SIZE), "--frames", str(FRAMES), "--json"])
    assert code == 0
    return out, json.loads((out / "demo.json").read_text())


def test_demo_writes_input_truth_and_every_stage(demo):
    out, report = demo
    assert report["size"] == SIZE and report["frames"] == FRAMES
    frames = sio.list_frames(out / "input")
    assert len(frames) == FRAMES and all(p.suffix == ".png" for p in frames)
    assert (out / "input" / "frames.csv").is_file() and (out / "input" / "scene.toml").is_file()
    for name in ("normals.exr", "kd.exr", "height.exr", "mask.png", "truth.json"):
        assert (out / "ground_truth" / name).is_file()
    assert set(report["stages"]) >= {
        "separate_estimated",
        "separate_known",
        "shape_from_true_normals",
    }
    assert report["skipped"] == [] and report["failed"] == []
    for stage in ("separate_estimated", "separate_known"):
        assert (out / stage / "kd.exr").is_file()
        assert len(sio.list_frames(out / stage / "diffuse")) == FRAMES
    shape = out / "shape_from_true_normals"
    height, _ = sio.read_exr(shape / "height.exr")
    assert height.shape == (SIZE, SIZE)
    assert (shape / "mesh.ply").read_bytes().startswith(b"ply")
    # Default size must run in well under a minute; at 64x64 the whole demo takes seconds.
    assert report["seconds"] < 60


def _psnr(est, ref, valid, peak):
    err = np.where(np.isfinite(est), est - ref, peak)[valid]
    return 10 * np.log10(peak**2 / np.mean(err.astype(np.float64) ** 2))


def test_demo_accuracy_within_bounds(demo):
    _, report = demo
    est = report["stages"]["separate_estimated"]["ground_truth"]
    known = report["stages"]["separate_known"]["ground_truth"]
    # The sun's colour from highlights on several body colours, against the day's
    # irradiance-weighted mean colour. The frames' own colours spread by ~0.08 in rg around it
    # (air mass), so one colour for the day is judged at 0.01 (the indoor bar, for a light of
    # constant colour, is 0.005).
    assert est["illuminant_day_spread"] > 0.05  # the scene does have a changing sun colour
    assert est["illuminant_chromaticity_error"] <= 0.01
    assert "illuminant_chromaticity_error" not in known  # given, not estimated
    # Raw outdoor frames hold sky light, a third colour that the two-colour model (EQ31) does
    # not have (the thesis subtracts it first, Sec 6.3; the outdoor pipeline's job). So the
    # split is bounded loosely: diffuse within 28 dB of the truth (sky included in it), most
    # of the object split, and specular energy the right order of magnitude.
    for result in (est, known):
        assert result["diffuse_psnr_db"] >= 28.0
        assert result["separated_fraction_of_object"] >= 0.4
        assert 0.3 <= result["specular_energy_ratio"] <= 4.0


def test_demo_outdoor_diffuse_against_the_sun_diffuse_truth(demo):
    _, report = demo
    truth = report["stages"]["outdoor"]["ground_truth"]
    # run's diffuse/ frames: sky estimate removed, then separated. Measured at 64 px: 29.0 dB
    # against the true sun-diffuse light (30.0 for the sky-free frames unseparated); the sky
    # stage leaves 0.032 rms, which bounds both. The split on its own input: 36.7 dB against
    # 37.8 unseparated (it gains on highlight samples, loses a little where the sky estimate's
    # error tints the colours).
    assert truth["diffuse_psnr_db"] >= 27.0
    assert truth["separation_psnr_db"] >= 34.0
    assert truth["sky_residual_rms"] <= 0.05


def test_demo_numbers_match_an_independent_recomputation(demo):
    out, report = demo
    scene = demo_scene(SIZE, FRAMES, seed=report["seed"])  # deterministic: the same scene
    truth = json.loads((out / "ground_truth" / "truth.json").read_text())
    np.testing.assert_allclose(truth["illuminant_per_frame"], scene.illuminant, atol=1e-6)
    exposure = 1.0 if scene.exposure is None else scene.exposure[:, None, None, None]
    reference = (scene.diffuse + scene.ambient) * exposure
    stage = out / "separate_known"
    diffuse = np.stack([sio.read_exr(p)[0] for p in sio.list_frames(stage / "diffuse")])
    flags, _ = sio.read_exr(stage / "flags.exr")
    bits = json.loads((stage / "separation.json").read_text())["flag_bits"]
    separated = scene.mask & ((flags.astype(np.int64) & bits["UNSEPARATED"]) == 0)
    observed = sio.read_stack(out / "input", color="linear")
    valid = separated[None] & ~observed.saturated
    psnr = _psnr(diffuse, reference, valid, scene.saturation)
    reported = report["stages"]["separate_known"]["ground_truth"]["diffuse_psnr_db"]
    assert psnr == pytest.approx(reported, abs=0.05)
    fraction = separated.sum() / scene.mask.sum()
    assert fraction == pytest.approx(
        report["stages"]["separate_known"]["ground_truth"]["separated_fraction_of_object"], abs=1e-6
    )


def test_demo_shape_stage_within_bounds(demo):
    _, report = demo
    truth = report["stages"]["shape_from_true_normals"]["ground_truth"]
    assert truth["solved_fraction_of_object"] >= 0.95
    # Exact normals, but the objects stand in front of the ground: their occluding contours are
    # height steps that normals do not observe, so the error spreads from them. The median
    # stays within 10 % of the scene's height extent (the bulk of every surface is right).
    assert truth["height_error_median_px"] <= 0.1 * truth["height_extent_px"]


def test_a_failing_stage_is_reported_and_the_others_still_run(tmp_path):
    def impossible(ctx, out):
        raise DegenerateSceneError("no highlights on two body colours; give --illuminant R,G,B")

    def count(ctx, out):
        return {"summary": {"object_pixels": int(ctx.scene.mask.sum())}, "ground_truth": {}}

    stages = [
        Stage("impossible", "always degenerate", impossible),
        Stage("count", "counts object pixels", count),
        Stage("missing", "needs an absent module", count, requires=("solargonio.no_such_module",)),
    ]
    report = run_demo(tmp_path / "d", 32, n_frames=6, stages=stages)
    assert report["failed"] == [
        {
            "stage": "impossible",
            "error": "no highlights on two body colours; give --illuminant R,G,B",
        }
    ]
    assert report["stages"]["count"]["summary"]["object_pixels"] == report["scene"]["object_pixels"]
    assert [s["stage"] for s in report["skipped"]] == ["missing"]
    assert json.loads((tmp_path / "d" / "demo.json").read_text())["failed"] == report["failed"]
