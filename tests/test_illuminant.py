"""Illuminant colour from chromaticity lines (Sec 3.3.2): accuracy, degenerate scenes, inputs."""

from __future__ import annotations

import numpy as np
import pytest
from solargonio import estimate_illuminant, separate, synth
from solargonio.errors import DegenerateSceneError, InputError
from solargonio.illuminant import parse_illuminant


def chromaticity_error(estimate, scene):
    light = scene.illuminant.mean(axis=0)
    truth = light[:2] / light.sum()
    return float(np.hypot(*(estimate.chromaticity - truth)))


@pytest.mark.parametrize(
    "shape, light, seed",
    [
        ("sphere", (1.0, 0.9, 0.75), 21),  # warm lamp
        ("cylinder", (0.8, 0.9, 1.0), 22),  # cool light
        ("composite", (1.0, 1.0, 1.0), 23),  # white, with a grey backdrop and cast shadows
    ],
)
def test_automatic_estimate_is_accurate(shape, light, seed):
    sc = synth.moving_light_scene(
        shape, (96, 96), multicolor=True, texture=True, illuminant=light, noise=0.005, seed=seed
    )
    est = estimate_illuminant(sc.frames, sc.mask, sc.saturated)
    err = chromaticity_error(est, sc)
    # Issue 2 bar: chromaticity error <= 0.005 at 0.5 % noise.
    assert err <= 0.005
    # The stated uncertainty is honest: the error is within 4 of its sigmas (plus the
    # 0.001 model floor of each line's distance).
    assert err <= 4 * est.uncertainty + 0.001
    assert est.inliers >= 50
    np.testing.assert_allclose(est.rgb.sum(), 1.0)
    assert (est.rgb > 0).all()
    assert est.lines.shape == (est.inliers, 4)
    rows, cols = est.line_pixels.T
    assert sc.mask[rows, cols].all()  # lines come from object pixels only


def test_estimate_from_8bit_srgb_frames():
    sc = synth.moving_light_scene(
        "sphere",
        (96, 96),
        multicolor=True,
        texture=True,
        illuminant=(1.0, 0.85, 0.7),
        bit_depth=8,
        encoding="srgb",
        seed=24,
    )
    # synth's frames are linear radiance decoded from the 8-bit codes (quantized).
    est = estimate_illuminant(sc.frames, sc.mask, sc.saturated)
    assert chromaticity_error(est, sc) <= 0.005


def test_separate_without_illuminant_estimates_it():
    sc = synth.moving_light_scene(
        "sphere", (64, 64), multicolor=True, texture=True, illuminant=(1.0, 0.9, 0.75), seed=25
    )
    sep = separate(sc.frames, None, sc.mask, saturated=sc.saturated)
    assert sep.illuminant_estimate is not None
    assert chromaticity_error(sep.illuminant_estimate, sc) <= 0.005
    np.testing.assert_allclose(sep.illuminant[0], sep.illuminant_estimate.rgb, rtol=1e-6)
    assert sep.summary()["illuminant_source"] == "estimated"


def test_one_body_colour_is_refused():
    sc = synth.moving_light_scene("sphere", (64, 64), material="shiny", seed=26)
    with pytest.raises(DegenerateSceneError, match=r"--illuminant R,G,B"):
        estimate_illuminant(sc.frames, sc.mask, sc.saturated)


def test_no_highlights_is_refused():
    sc = synth.moving_light_scene(
        "sphere", (64, 64), material="lambertian", multicolor=True, seed=27
    )
    with pytest.raises(DegenerateSceneError, match="no highlights.*--illuminant R,G,B"):
        estimate_illuminant(sc.frames, sc.mask, sc.saturated)


def test_single_frame_is_refused():
    sc = synth.moving_light_scene("sphere", (32, 32), multicolor=True, angles_deg=[5.0], seed=28)
    with pytest.raises(DegenerateSceneError, match="frame"):
        estimate_illuminant(sc.frames, sc.mask)
    with pytest.raises(DegenerateSceneError, match="--illuminant"):
        separate(sc.frames, None, sc.mask)


def test_given_colour_is_validated_and_normalised():
    np.testing.assert_allclose(parse_illuminant("2,1,1"), [0.5, 0.25, 0.25])
    np.testing.assert_allclose(parse_illuminant([1, 1, 2]), [0.25, 0.25, 0.5])
    per_frame = parse_illuminant(np.array([[1, 1, 1], [2, 1, 1]]), frames=2)
    np.testing.assert_allclose(per_frame.sum(axis=1), 1.0)
    for bad, msg in [
        ("1,0,1", "finite and positive"),
        ("1,-1,1", "finite and positive"),
        ("inf,1,1", "finite and positive"),
        ("1,1", "three parts"),
        ("red", "not three numbers"),
    ]:
        with pytest.raises(InputError, match=msg):
            parse_illuminant(bad)


def test_bad_stack_inputs():
    with pytest.raises(InputError, match=r"stack: expected shape"):
        estimate_illuminant(np.ones((4, 5, 5), np.float32))
    stack = np.full((6, 4, 4, 3), 0.3, np.float32)
    stack[3, 2, 1, 1] = np.nan
    with pytest.raises(InputError, match=r"frame 3, pixel \(row 2, column 1\)"):
        estimate_illuminant(stack)
    with pytest.raises(InputError, match="mask: expected shape"):
        estimate_illuminant(np.ones((6, 4, 4, 3), np.float32), mask=np.ones((3, 3), bool))
