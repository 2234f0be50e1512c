"""Benchmark: solargonio.sun.sun_position against the baselines it replaces.

Baselines, run in the same process on the same times:
* ``pvlib.solarposition.spa_python`` (NREL SPA through pandas) - the reference;
* ``pvlib.solarposition.ephemeris`` (pvlib's cheaper low-precision algorithm).

Prints the median of several runs for each, the ratio to spa_python and the
maximum deviation from spa_python in azimuth and elevation, and the import
cost of pvlib (paid once, lazily, on the first sun_position call).

Run: ``PYTHONPATH=python python bench/sun.py``
"""

from __future__ import annotations

import datetime as dt
import statistics
import subprocess
import sys
import time

import numpy as np


def _median_time(fn, repeats=5):
    times = []
    result = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def _import_cost() -> float:
    code = "import time; t = time.perf_counter(); import pvlib; print(time.perf_counter() - t)"
    costs = []
    for _ in range(3):
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        )
        costs.append(float(out.stdout))
    return statistics.median(costs)


def main() -> None:
    import pandas as pd
    import pvlib
    from solargonio.sun import sun_position

    lat, lon, alt = 40.44, -79.99, 250.0
    pressure = float(pvlib.atmosphere.alt2pres(alt))
    print(f"pvlib {pvlib.__version__}, numba used by pvlib.spa: {pvlib.spa.USE_NUMBA}")
    print(f"import pvlib (fresh interpreter, median of 3): {_import_cost() * 1e3:.0f} ms")
    print(f"{'N':>7} {'method':<26} {'median [ms]':>12} {'us/time':>8} {'vs spa_python':>14} "
          f"{'max |d az| [deg]':>17} {'max |d el| [deg]':>17}")  # fmt: skip
    rng = np.random.default_rng(0)
    for n in (100, 10_000, 100_000):
        start = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc).timestamp()
        secs = np.sort(rng.uniform(start, start + 365 * 86400, n)).round(3)
        index = pd.to_datetime(secs, unit="s", utc=True)
        times64 = index.tz_localize(None).to_numpy().astype("datetime64[us]")

        def ours(times64=times64):
            return sun_position(times64, lat, lon, alt, pressure=pressure, utc_offset=0)

        def spa_python(index=index):
            return pvlib.solarposition.spa_python(
                index, lat, lon, alt, pressure=pressure, delta_t=None
            )

        def ephemeris(index=index):
            return pvlib.solarposition.ephemeris(index, lat, lon, pressure=pressure)

        repeats = 5 if n <= 10_000 else 3
        t_ref, ref = _median_time(spa_python, repeats)
        ref_az = ref["azimuth"].to_numpy()
        ref_el = ref["apparent_elevation"].to_numpy()
        for name, fn, az_key, el_key in (
            ("pvlib spa_python (pandas)", None, None, None),
            ("solargonio sun_position", ours, "azimuth_deg", "elevation_deg"),
            ("pvlib ephemeris", ephemeris, "azimuth", "apparent_elevation"),
        ):
            if fn is None:
                t, d_az, d_el = t_ref, 0.0, 0.0
            else:
                t, res = _median_time(fn, repeats)
                az = getattr(res, az_key) if hasattr(res, az_key) else res[az_key].to_numpy()
                el = getattr(res, el_key) if hasattr(res, el_key) else res[el_key].to_numpy()
                up = ref_el > -1.0  # ephemeris' refraction differs below the horizon
                d_az = float(np.max(np.abs((np.asarray(az) - ref_az + 180) % 360 - 180)[up]))
                d_el = float(np.max(np.abs(np.asarray(el) - ref_el)[up]))
            print(f"{n:>7} {name:<26} {t * 1e3:>12.2f} {t / n * 1e6:>8.2f} "
                  f"{t / t_ref:>13.2f}x {d_az:>17.2e} {d_el:>17.2e}")  # fmt: skip


if __name__ == "__main__":
    main()
