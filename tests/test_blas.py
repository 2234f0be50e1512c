"""`solargonio._blas.single_threaded_blas`: the pipelines run NumPy's BLAS on one thread (see
the module for the measurements), and the caller's limits come back afterwards."""

from __future__ import annotations

import numpy as np
import pytest
from solargonio import outdoor
from solargonio._blas import single_threaded_blas

threadpoolctl = pytest.importorskip("threadpoolctl")


def _blas_threads() -> list[int]:
    return [p["num_threads"] for p in threadpoolctl.threadpool_info() if p["user_api"] == "blas"]


def test_one_blas_thread_inside_and_the_previous_limit_after():
    np.ones((4, 4)) @ np.ones((4, 4))  # BLAS loaded
    before = _blas_threads()
    if not before:
        pytest.skip("no BLAS library that threadpoolctl can see")
    with threadpoolctl.threadpool_limits(limits=2, user_api="blas"):
        outer = _blas_threads()
        with single_threaded_blas():
            assert _blas_threads() == [1] * len(before)
        assert _blas_threads() == outer
    assert _blas_threads() == before


def test_run_outdoor_stages_see_one_blas_thread(monkeypatch):
    """The pipeline's stages run inside the limit (the sky stage is one that calls BLAS)."""
    seen = []
    real = outdoor.sky.estimate_sky

    def spy(*args, **kwargs):
        seen.extend(_blas_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(outdoor.sky, "estimate_sky", spy)
    from solargonio import synth

    scene = synth.sun_path_scene(
        latitude_deg=40.0, date="2026-06-21", n_frames=12, size=(40, 40), noise=0.005, seed=1
    )
    outdoor.run_outdoor(outdoor.input_from_scene(scene), mesh="none")
    if not _blas_threads():
        pytest.skip("no BLAS library that threadpoolctl can see")
    assert seen and set(seen) == {1}
