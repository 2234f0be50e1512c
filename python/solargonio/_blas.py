"""One BLAS thread while a pipeline runs (`single_threaded_blas`).

The pipelines' NumPy products are thin: (N, 3) or (N, K <= 9) against a few columns, memory
bound, where OpenBLAS's second thread gains little on a quiet machine; and its threads spin
while they wait for work, so on a loaded machine (and beside the Rust kernels' rayon pool, which
already has every core) a call can take 20-40x as long. Measured, 24 frames x 1 MP
(`bench/bench_outdoor.py` part 2, load 5.5): (360 000, 4) @ (4, 3) float32 took 110 ms with two
BLAS threads against 4.5 ms with one; end to end 104 -> 87 s, the sky stage 11.0 -> 5.2 s, the
sky refinement 20.8 -> 11.1 s, the highlight stage 10.7 -> 6.6 s. The parallel work is the
kernels' (``--threads``), not BLAS's.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext


def single_threaded_blas() -> AbstractContextManager:
    """A context in which BLAS (NumPy's, SciPy's) runs on one thread; the previous limits come
    back on exit. Without threadpoolctl installed it changes nothing."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl is a dependency
        return nullcontext()
    return threadpool_limits(limits=1, user_api="blas")
