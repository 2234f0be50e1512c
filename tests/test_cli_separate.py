"""``solargonio separate`` end to end: outputs right against ground truth; bad input exits 2.

The good-input tests render a textured multicoloured sphere under the thesis's indoor rig
(`solargonio.synth.moving_light_scene`), write it as a 16-bit linear PNG rig folder, run the
CLI in-process and compare the written EXR files with the renderer's ground truth.
"""

from __future__ import annotations

import json

import numpy as np
import OpenEXR
import pytest
from PIL import Image
from solargonio import io as sio
from solargonio import synth
from solargonio.cli import main

H, W = 48, 64


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """A 48x64 textured multicoloured sphere, 29 light angles, 0.5 % noise; PNG rig folder."""
    scene = synth.moving_light_scene(
        "sphere", size=(H, W), multicolor=True, texture=True, noise=0.005, seed=3
    )
    folder = tmp_path_factory.mktemp("rig") / "scene"
    synth.write_rig_folder(scene, folder, fmt="png")
    return scene, folder


def _run(argv, capsys):
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _psnr(est, ref, valid, peak):
    err = np.where(np.isfinite(est), est - ref, peak)[valid]
    return 10 * np.log10(peak**2 / np.mean(err.astype(np.float64) ** 2))


def _angle_deg(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))


def _read_frames(folder):
    files = (
        sio.list_frames(folder) if (folder / "frames").is_dir() else sorted(folder.glob("*.exr"))
    )
    return np.stack([sio.read_exr(p)[0] for p in files])


# ----------------------------------------------------------------------------- good input


def test_separate_known_illuminant_matches_ground_truth(rig, tmp_path, capsys):
    scene, folder = rig
    out = tmp_path / "out"
    code, stdout, stderr = _run(
        ["separate", str(folder), "--out", str(out), "--illuminant", "2,2,2", "--json"], capsys
    )
    assert code == 0, stderr
    summary = json.loads(stdout)
    assert summary["frames"] == scene.n_frames and (summary["width"], summary["height"]) == (W, H)
    assert summary["illuminant"]["source"] == "given"
    np.testing.assert_allclose(summary["illuminant"]["rgb"], [1 / 3] * 3, atol=1e-6)
    assert summary["color_encodings"] == ["linear"]  # from rig.toml [input] color
    assert json.loads((out / "summary.json").read_text())["frames"] == scene.n_frames

    diffuse = _read_frames(out / "diffuse")
    specular = _read_frames(out / "specular")
    assert diffuse.shape == scene.diffuse.shape == specular.shape
    valid = scene.mask[None] & ~scene.saturated & ~scene.shadow
    # Truth: the noiseless diffuse term. 0.5 % noise + 16-bit quantization bound the PSNR
    # near 46 dB for a perfect split; 38 dB leaves room for K_D estimation noise while a
    # failed split (highlights left in) scores far lower: see the unseparated baseline.
    psnr = _psnr(diffuse, scene.diffuse, valid, scene.saturation)
    baseline = _psnr(scene.frames, scene.diffuse, valid, scene.saturation)
    assert psnr >= 40.0, (psnr, baseline)  # the bar at 0.5 % noise
    assert psnr > baseline + 10.0
    true_spec = scene.specular.sum(-1)
    got_spec = np.nansum(specular, axis=-1)
    # In the highlights (true specular R+G+B > 0.05) the recovered specular energy is within
    # 10 % of the truth; away from them (truth 0) what leaks in stays at the noise level
    # (0.5 % of a signal of about 0.5 per channel, i.e. < 0.01 on R+G+B).
    highlight = valid & (true_spec > 0.05)
    assert highlight.sum() > 500
    ratio = got_spec[highlight].sum() / true_spec[highlight].sum()
    assert 0.9 <= ratio <= 1.1, ratio
    assert got_spec[valid & (true_spec == 0)].mean() < 0.01

    kd, _ = sio.read_exr(out / "kd.exr")
    lit = scene.mask & (scene.kd.sum(-1) > 0.05)
    # Body colour direction within 2 degrees at the median (hue is what GSA recovers).
    assert np.nanmedian(_angle_deg(kd[lit], scene.kd[lit])) < 2.0
    for name in ("kd.png", "confidence.png"):
        assert Image.open(out / "preview" / name).size == (W, H)


def test_separate_estimated_illuminant_and_human_summary(rig, tmp_path, capsys):
    scene, folder = rig
    out = tmp_path / "est"
    code, stdout, stderr = _run(
        ["separate", str(folder), "--out", str(out), "--estimate-illuminant"], capsys
    )
    assert code == 0, stderr
    assert f"separated {scene.n_frames} frames of {W}x{H}" in stdout
    assert "illuminant (unit sum)" in stdout and "estimated" in stdout
    summary = json.loads((out / "summary.json").read_text())
    rgb = np.asarray(summary["illuminant"]["rgb"])
    truth = scene.illuminant[0] / scene.illuminant[0].sum()
    # rg-chromaticity within 0.005 of the truth: the bar for the automatic estimator.
    assert np.hypot(*(rgb - truth)[:2]) < 0.005, rgb
    assert summary["illuminant"]["inliers"] >= 6
    # Most of the object is split (the rest: never lit by the +-70 degree rig, or too dark).
    assert summary["separated_pixels"] >= 0.8 * scene.mask.sum(), summary


def test_separate_with_mask(rig, tmp_path, capsys):
    scene, folder = rig
    mask = np.zeros((H, W), np.uint8)
    mask[: H // 2] = 255
    Image.fromarray(mask).save(tmp_path / "mask.png")
    out = tmp_path / "masked"
    code, stdout, stderr = _run(
        [
            "separate",
            str(folder),
            "--out",
            str(out),
            "--illuminant",
            "1,1,1",
            "--mask",
            str(tmp_path / "mask.png"),
            "--json",
        ],
        capsys,
    )
    assert code == 0, stderr
    summary = json.loads(stdout)
    assert summary["pixels"] == H // 2 * W
    kd, _ = sio.read_exr(out / "kd.exr")
    assert np.isnan(kd[H // 2 :]).all()  # outside the mask: unknown, not zero


# ----------------------------------------------------------------------------- bad input


def _good_folder(root, n=4, size=(16, 20)):
    folder = root / "frames_in"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        Image.fromarray(rng.integers(10, 200, (*size, 3), dtype=np.uint8)).save(
            folder / f"f{i}.png"
        )
    return folder


def _assert_bad(argv, capsys, out, *needles):
    code, stdout, stderr = _run(argv, capsys)
    assert code == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr  # one line
    assert lines[0].startswith("solargonio: error: ")
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}*"))  # no staging left behind
    assert stdout == ""


def test_bad_empty_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    out = tmp_path / "out"
    _assert_bad(
        ["separate", str(tmp_path / "empty"), "--out", str(out)],
        capsys,
        out,
        "empty",
        "no image frames",
    )


def test_bad_missing_folder(tmp_path, capsys):
    out = tmp_path / "out"
    _assert_bad(
        ["separate", str(tmp_path / "nope"), "--out", str(out)],
        capsys,
        out,
        "nope",
        "no such folder",
    )


def test_bad_mixed_sizes(tmp_path, capsys):
    folder = _good_folder(tmp_path)
    Image.fromarray(np.full((18, 20, 3), 50, np.uint8)).save(folder / "f2.png")
    out = tmp_path / "out"
    _assert_bad(
        ["separate", str(folder), "--out", str(out)], capsys, out, "f2.png", "20x18", "20x16"
    )


def test_bad_grey_frame(tmp_path, capsys):
    folder = _good_folder(tmp_path)
    Image.fromarray(np.full((16, 20), 50, np.uint8)).save(folder / "f1.png")
    out = tmp_path / "out"
    _assert_bad(["separate", str(folder), "--out", str(out)], capsys, out, "f1.png", "greyscale")


def test_bad_rgba_frame(tmp_path, capsys):
    folder = _good_folder(tmp_path)
    rgba = np.full((16, 20, 4), 50, np.uint8)
    rgba[..., 3] = 100
    Image.fromarray(rgba).save(folder / "f3.png")
    out = tmp_path / "out"
    _assert_bad(
        ["separate", str(folder), "--out", str(out)], capsys, out, "f3.png", "RGBA", "non-opaque"
    )


def test_bad_nan_exr(tmp_path, capsys):
    folder = tmp_path / "exr"
    folder.mkdir()
    for i in range(3):
        rgb = np.full((16, 20, 3), 0.3, np.float32)
        if i == 1:
            rgb[2, 3, 0] = np.inf
        OpenEXR.File({}, {"RGB": rgb}).write(str(folder / f"{i}.exr"))
    out = tmp_path / "out"
    _assert_bad(
        ["separate", str(folder), "--out", str(out)], capsys, out, "1.exr", "NaN or infinite"
    )


@pytest.mark.parametrize("kind", ["truncated", "garbage"])
def test_bad_unreadable_frame(tmp_path, capsys, kind):
    folder = _good_folder(tmp_path)
    target = folder / "f2.png"
    if kind == "truncated":
        target.write_bytes(target.read_bytes()[:200])
    else:
        target.write_bytes(b"definitely not a png")
    out = tmp_path / "out"
    what = "truncated or corrupt PNG" if kind == "truncated" else "not a PNG, TIFF, JPEG or OpenEXR"
    _assert_bad(["separate", str(folder), "--out", str(out)], capsys, out, "f2.png", what)


@pytest.mark.parametrize(
    "value,needle",
    [
        ("1,0,1", "> 0"),
        ("1,-0.5,1", "> 0"),
        ("1,1", "three numbers"),
        ("a,b,c", "three numbers"),
        ("1,nan,1", "finite"),
    ],
)
def test_bad_illuminant(tmp_path, capsys, value, needle):
    folder = _good_folder(tmp_path)
    out = tmp_path / "out"
    _assert_bad(
        ["separate", str(folder), "--out", str(out), f"--illuminant={value}"],
        capsys,
        out,
        "--illuminant",
        needle,
    )


def test_bad_mask(tmp_path, capsys):
    folder = _good_folder(tmp_path)
    Image.fromarray(np.full((10, 10), 255, np.uint8)).save(tmp_path / "mask.png")
    out = tmp_path / "out"
    _assert_bad(
        ["separate", str(folder), "--out", str(out), "--mask", str(tmp_path / "mask.png")],
        capsys,
        out,
        "--mask",
        "mask.png",
        "10x10",
        "20x16",
    )
    _assert_bad(
        ["separate", str(folder), "--out", str(out), "--mask", str(tmp_path / "missing.png")],
        capsys,
        out,
        "missing.png",
        "no such file",
    )
    Image.fromarray(np.zeros((16, 20), np.uint8)).save(tmp_path / "zero.png")
    _assert_bad(
        ["separate", str(folder), "--out", str(out), "--mask", str(tmp_path / "zero.png")],
        capsys,
        out,
        "zero.png",
        "selects no pixel",
    )


def test_bad_color_argument(tmp_path, capsys):
    folder = _good_folder(tmp_path)
    out = tmp_path / "out"
    _assert_bad(
        ["separate", str(folder), "--out", str(out), "--color", "rec2020"], capsys, out, "color="
    )


def test_unestimable_illuminant_says_to_give_it(tmp_path, capsys):
    """One body colour, matte: no chromaticity lines to intersect -> exit 2, no output."""
    scene = synth.moving_light_scene("sphere", size=(32, 32), material="matte", seed=1)
    folder = tmp_path / "matte"
    synth.write_rig_folder(scene, folder, fmt="png")
    out = tmp_path / "out"
    _assert_bad(
        ["separate", str(folder), "--out", str(out), "--estimate-illuminant"],
        capsys,
        out,
        "--illuminant",
    )


def test_rig_toml_illuminant_is_used_by_default(tmp_path, capsys):
    scene = synth.moving_light_scene(
        "sphere", size=(32, 32), multicolor=True, illuminant=(1.0, 0.9, 0.7), seed=2
    )
    folder = tmp_path / "warm"
    synth.write_rig_folder(scene, folder, fmt="exr")
    out = tmp_path / "out"
    code, stdout, stderr = _run(["separate", str(folder), "--out", str(out), "--json"], capsys)
    assert code == 0, stderr
    ill = json.loads(stdout)["illuminant"]
    assert ill["source"] == "rig.toml [light] illuminant"
    np.testing.assert_allclose(ill["rgb"], np.array([1.0, 0.9, 0.7]) / 2.6, atol=1e-6)


def test_bad_rig_toml_illuminant(tmp_path, capsys):
    folder = _good_folder(tmp_path)
    (folder / "rig.toml").write_text("[light]\nilluminant = [1.0, 0.0, 1.0]\n")
    out = tmp_path / "out"
    _assert_bad(["separate", str(folder), "--out", str(out)], capsys, out, "rig.toml", "> 0")


def test_bad_output_path(tmp_path, capsys):
    folder = _good_folder(tmp_path)
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    code, _, stderr = _run(["separate", str(folder), "--out", str(blocker)], capsys)
    assert code == 2 and "file.txt: exists and is not a directory" in stderr
    assert blocker.read_text() == "x"
    before = sorted(p.name for p in folder.iterdir())
    code, _, stderr = _run(["separate", str(folder), "--out", str(folder)], capsys)
    assert code == 2 and "is the input folder" in stderr
    assert sorted(p.name for p in folder.iterdir()) == before
