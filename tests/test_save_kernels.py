"""The fast paths of `OutdoorResult.save` against their definitions.

`_core.specular_frame` (one pass per frame for specular/NNNN.exr and the report's specular
energy) against the NumPy expressions it replaced, on hand-made frames with NaN, infinite and
order-sensitive values and on a pipeline result; `write_exr`'s interleaved RGB path against
the plane-by-plane one (the same file bytes).
"""

from __future__ import annotations

import numpy as np
import pytest
from solargonio import _core, synth
from solargonio.io import read_exr, write_exr
from solargonio.outdoor import input_from_scene, run_outdoor


def _numpy_specular(no_sky, diffuse, mask, separated):
    """The definition (the NumPy code of `OutdoorResult.save` before the kernel)."""
    d = no_sky - np.nan_to_num(diffuse, nan=0.0)
    energy = np.nansum(d, axis=-1)
    d[~mask] = np.nan
    if not separated:
        d[mask] = 0.0
    return d.astype(np.float32), energy


def _frames(seed=0, shape=(48, 64)):
    rng = np.random.default_rng(seed)
    no_sky = rng.normal(0.2, 0.3, (*shape, 3)).astype(np.float32)
    diffuse = (no_sky - np.abs(rng.normal(0, 0.05, no_sky.shape))).astype(np.float32)
    diffuse[rng.random(shape) < 0.1] = np.nan  # unknown diffuse pixels
    diffuse[rng.random(no_sky.shape) < 0.02] = np.nan  # single samples (saturated)
    no_sky[rng.random(no_sky.shape) < 0.01] = np.nan
    diffuse[0, 0] = [np.inf, -np.inf, np.nan]
    # Sums whose float32 result depends on the order of the three additions.
    no_sky[1, :3] = [[1e8, -1e8, 1.0], [1.0, 1e8, -1e8], [-1e8, 1.0, 1e8]]
    diffuse[1, :3] = 0.0
    mask = rng.random(shape) < 0.7
    return no_sky, diffuse, mask


@pytest.mark.parametrize("separated", [True, False])
@pytest.mark.parametrize("seed", [0, 1])
def test_specular_frame_equals_the_numpy_definition(seed, separated):
    no_sky, diffuse, mask = _frames(seed)
    spec, energy = _core.specular_frame(no_sky, diffuse, mask, separated)
    ref_spec, ref_energy = _numpy_specular(no_sky, diffuse, mask, separated)
    assert spec.dtype == np.float32 and energy.dtype == np.float32
    # The same IEEE operations in the same order: equal values (NaN where NaN), tolerance 0.
    assert np.array_equal(spec, ref_spec, equal_nan=True)
    assert np.array_equal(energy, ref_energy)
    assert np.isfinite(energy).all()


def test_specular_frame_rejects_bad_shapes():
    no_sky, diffuse, mask = _frames()
    with pytest.raises(ValueError, match="diffuse"):
        _core.specular_frame(no_sky, diffuse[:, :-1], mask, True)
    with pytest.raises(ValueError, match="mask"):
        _core.specular_frame(no_sky, diffuse, mask[None], True)


def test_pipeline_frames_kernel_equals_numpy():
    scene = synth.sun_path_scene(
        latitude_deg=40.0,
        longitude_deg=0.0,
        date="2026-06-21",
        n_frames=8,
        size=(32, 40),
        texture=True,
        multicolor=True,
        material="shiny",
        noise=0.005,
        seed=2,
    )
    res = run_outdoor(input_from_scene(scene), mesh="none", spill=False)
    assert res.separation is not None  # a shiny scene: the separated branch
    for f in range(res.diffuse.shape[0]):
        no_sky, diffuse = res.frame_of("frames_no_sky", f), res.frame_of("diffuse", f)
        spec, energy = res._specular_and_energy(no_sky, diffuse)
        ref_spec, ref_energy = res._specular_and_energy_numpy(no_sky.copy(), diffuse)
        assert np.array_equal(spec, ref_spec, equal_nan=True)
        assert np.array_equal(energy, ref_energy)
        # and the public per-frame accessor gives the same component
        assert np.array_equal(res.specular_frame(f), spec, equal_nan=True)


def test_write_exr_interleaved_rgb_same_bytes(tmp_path):
    rng = np.random.default_rng(3)
    rgb = rng.normal(0.0, 1.0, (20, 30, 3)).astype(np.float32)
    rgb[2, 3] = np.nan
    for comp in ("rle", "zip"):
        fast = write_exr(tmp_path / f"fast_{comp}.exr", rgb, compression=comp)
        planes = {c: rgb[..., i] for i, c in enumerate("RGB")}  # a mapping: plane by plane
        slow = write_exr(tmp_path / f"planes_{comp}.exr", planes, compression=comp)
        assert fast.read_bytes() == slow.read_bytes()
        back, _ = read_exr(fast)
        assert np.array_equal(back, rgb, equal_nan=True)
