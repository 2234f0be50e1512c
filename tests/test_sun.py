"""Sun ephemeris (solargonio.sun) against NREL SPA (pvlib), the SPA paper's example,
an independent low-precision almanac formula, and the geometry of the sun's path."""

from __future__ import annotations

import datetime as dt
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd
import pvlib
import pytest
from solargonio.errors import InputError
from solargonio.sun import (
    AMBIGUITY_THRESHOLD,
    sun_path_geometry,
    sun_position,
    sun_vectors_enu,
    to_utc,
)

UTC = dt.timezone.utc


def _wrap(d):
    return (np.asarray(d) + 180.0) % 360.0 - 180.0


def _day(date, tz, step_min=15, hours=24):
    start = dt.datetime.combine(date, dt.time(0, 0), tzinfo=tz)
    return [start + dt.timedelta(minutes=step_min * i) for i in range(int(hours * 60 / step_min))]


# ----------------------------------------------------------------------------- references


def test_spa_paper_example():
    # Reda & Andreas (2004), Table A4.1 example: 2003-10-17 12:30:30 at -7 h,
    # lat 39.742476, lon -105.1786, elevation 1830.14 m, 820 mbar, 11 C,
    # delta_t 67 s => topocentric zenith 50.11162 deg, azimuth 194.34024 deg.
    # Published to 5 decimals, so the tolerance is 1e-5 deg (half an ulp + rounding).
    t = dt.datetime(2003, 10, 17, 12, 30, 30, tzinfo=dt.timezone(dt.timedelta(hours=-7)))
    pos = sun_position(
        t, 39.742476, -105.1786, 1830.14, pressure=82000.0, temperature=11.0, delta_t=67.0
    )
    assert abs(pos.zenith_deg[0] - 50.11162) < 1e-5
    assert abs(pos.azimuth_deg[0] - 194.34024) < 1e-5
    # Same example, intermediate values printed in the paper: Earth radius vector
    # R = 0.9965422974 AU, topocentric declination -9.316179 deg.
    assert abs(pos.earth_sun_distance_au[0] - 0.9965422974) < 1e-9
    assert abs(pos.declination_deg[0] - -9.316179) < 1e-6


def test_grid_against_pvlib_spa_python():
    # 40 sites spanning latitudes -89..89 and all longitudes, 25 random instants
    # each between 1950 and 2100: within 0.001 deg of pvlib's spa_python (the
    # issue's bound) for apparent and geometric elevation and for azimuth.
    rng = np.random.default_rng(3)
    lats = np.linspace(-89.0, 89.0, 40)
    lons = rng.uniform(-180.0, 180.0, 40)
    alts = rng.uniform(0.0, 3000.0, 40)
    t0 = pd.Timestamp("1950-01-01", tz="UTC").value / 1e9
    t1 = pd.Timestamp("2100-12-31", tz="UTC").value / 1e9
    worst = 0.0
    for lat, lon, alt in zip(lats, lons, alts, strict=True):
        secs = np.sort(rng.uniform(t0, t1, 25)).round()
        index = pd.to_datetime(secs, unit="s", utc=True)
        temp = float(rng.uniform(-30, 40))
        press = float(pvlib.atmosphere.alt2pres(alt))
        ref = pvlib.solarposition.spa_python(
            index, lat, lon, alt, pressure=press, temperature=temp, delta_t=None
        )
        pos = sun_position(
            list(index.to_pydatetime()), lat, lon, alt, pressure=press, temperature=temp
        )
        d_el = np.abs(pos.elevation_deg - ref["apparent_elevation"].to_numpy())
        d_el0 = np.abs(pos.geometric_elevation_deg - ref["elevation"].to_numpy())
        d_az = np.abs(_wrap(pos.azimuth_deg - ref["azimuth"].to_numpy()))
        worst = max(worst, d_el.max(), d_el0.max(), d_az.max())
    assert worst < 1e-3


def test_vectorised_over_sites_matches_per_site():
    # One call with per-time sites equals separate calls (broadcasting is right).
    t = dt.datetime(2026, 6, 21, 12, 0, tzinfo=UTC)
    lats = np.array([-60.0, 0.0, 45.0])
    lons = np.array([-120.0, 10.0, 170.0])
    pos = sun_position([t, t, t], lats, lons, 100.0)
    for i in range(3):
        one = sun_position(t, lats[i], lons[i], 100.0)
        assert abs(pos.elevation_deg[i] - one.elevation_deg[0]) < 1e-12
        assert abs(pos.azimuth_deg[i] - one.azimuth_deg[0]) < 1e-12


def _almanac_sun(utc_seconds, lat_deg, lon_deg):
    """Astronomical Almanac low-precision solar coordinates (about 0.01 deg for
    1950-2050), geocentric, no refraction: an independent reference."""
    jd = utc_seconds / 86400.0 + 2440587.5
    n = jd - 2451545.0
    mean_lon = np.radians((280.460 + 0.9856474 * n) % 360)
    g = np.radians((357.528 + 0.9856003 * n) % 360)
    ecl_lon = mean_lon + np.radians(1.915) * np.sin(g) + np.radians(0.020) * np.sin(2 * g)
    eps = np.radians(23.439 - 0.0000004 * n)
    ra = np.arctan2(np.cos(eps) * np.sin(ecl_lon), np.cos(ecl_lon))
    dec = np.arcsin(np.sin(eps) * np.sin(ecl_lon))
    gmst_h = (18.697374558 + 24.06570982441908 * n) % 24
    hour = np.radians(gmst_h * 15 + lon_deg) - ra
    lat = np.radians(lat_deg)
    el = np.arcsin(np.sin(lat) * np.sin(dec) + np.cos(lat) * np.cos(dec) * np.cos(hour))
    az = np.arctan2(-np.sin(hour), np.tan(dec) * np.cos(lat) - np.sin(lat) * np.cos(hour))
    return np.degrees(az) % 360, np.degrees(el)


def test_against_independent_almanac_formula():
    # The almanac formula is good to ~0.01 deg over 1950-2050 (plus 0.0024 deg of
    # solar parallax it ignores): 0.03 deg catches any error in time handling
    # (1 s of time = 0.004 deg) beyond a few seconds, or in the frames.
    rng = np.random.default_rng(11)
    t0 = dt.datetime(1950, 1, 1, tzinfo=UTC).timestamp()
    t1 = dt.datetime(2050, 1, 1, tzinfo=UTC).timestamp()
    secs = rng.uniform(t0, t1, 400).round()
    lats = rng.uniform(-70, 70, 400)
    lons = rng.uniform(-180, 180, 400)
    times = [dt.datetime.fromtimestamp(s, UTC) for s in secs]
    pos = sun_position(times, lats, lons, 0.0, refraction=False)
    az, el = _almanac_sun(secs, lats, lons)
    assert np.max(np.abs(pos.elevation_deg - el)) < 0.03
    high = np.abs(el) < 85  # azimuth is ill-defined near the zenith
    assert np.max(np.abs(_wrap(pos.azimuth_deg - az))[high]) < 0.03


# ----------------------------------------------------------------------------- time handling


def test_naive_datetime_rejected_unless_offset():
    naive = dt.datetime(2026, 6, 21, 12, 0)
    with pytest.raises(InputError, match="no UTC offset"):
        sun_position(naive, 40.0, -80.0)
    with pytest.raises(InputError, match="time zone"):
        sun_position(np.datetime64("2026-06-21T12:00"), 40.0, -80.0)
    aware = dt.datetime(2026, 6, 21, 12, 0, tzinfo=dt.timezone(dt.timedelta(hours=-4)))
    ref = sun_position(aware, 40.0, -80.0)
    for offset in (-4, "-04:00", "-0400", dt.timedelta(hours=-4), "America/New_York"):
        got = sun_position(naive, 40.0, -80.0, utc_offset=offset)
        assert got.elevation_deg[0] == ref.elevation_deg[0]
    got = sun_position("2026-06-21T16:00:00Z", 40.0, -80.0)
    assert got.elevation_deg[0] == ref.elevation_deg[0]
    with pytest.raises(InputError, match="ISO 8601"):
        sun_position("21/06/2026 12:00", 40.0, -80.0)


def test_dst_transitions():
    ny = ZoneInfo("America/New_York")
    # Spring forward 2026-03-08 02:00 EST -> 03:00 EDT: 01:59 EST and 03:00 EDT are
    # one minute apart in UTC, so the sun moved by at most 0.25 deg of hour angle.
    before = dt.datetime(2026, 3, 8, 1, 59, tzinfo=ny)
    after = dt.datetime(2026, 3, 8, 3, 0, tzinfo=ny)
    utc = to_utc([before, after])
    assert (utc[1] - utc[0]) == np.timedelta64(60, "s")
    # A wall-clock time in the gap or in the fold is refused when naive.
    with pytest.raises(InputError, match="does not exist"):
        to_utc(dt.datetime(2026, 3, 8, 2, 30), "America/New_York")
    with pytest.raises(InputError, match="ambiguous"):
        to_utc(dt.datetime(2026, 11, 1, 1, 30), "America/New_York")
    # Local noon the day after spring forward is 16:00Z (EDT), the day before 17:00Z.
    assert to_utc(dt.datetime(2026, 3, 9, 12, 0), ny)[0] == np.datetime64("2026-03-09T16:00")
    assert to_utc(dt.datetime(2026, 3, 7, 12, 0), ny)[0] == np.datetime64("2026-03-07T17:00")
    # A day of aware local times across the fall-back fold is monotonic in UTC and
    # its positions equal those computed from the UTC instants.
    local = [dt.datetime(2026, 11, 1, 0, 0, tzinfo=ny) + dt.timedelta(minutes=20 * i)
             for i in range(12)]  # fmt: skip
    pos = sun_position(local, 40.7, -74.0)
    ref = sun_position([t.astimezone(UTC) for t in local], 40.7, -74.0)
    assert np.array_equal(pos.azimuth_deg, ref.azimuth_deg)
    assert np.all(np.diff(to_utc(local).astype(np.int64)) > 0)


def test_polar_day_and_night():
    # Longyearbyen (78.22 N): midnight sun at the June solstice, polar night at
    # the December one (the sun stays > 10 deg below the horizon all day).
    tz = dt.timezone(dt.timedelta(hours=1))
    summer = sun_position(_day(dt.date(2026, 6, 21), tz), 78.22, 15.65)
    assert np.all(summer.elevation_deg > 10.0)
    assert not summer.below_horizon.any()
    summer.check_above(5.0)
    winter = sun_position(_day(dt.date(2026, 12, 21), tz), 78.22, 15.65)
    assert np.all(winter.elevation_deg < -10.0)
    assert winter.below_horizon.all()
    with pytest.raises(InputError, match="below"):
        winter.check_above(0.0)
    # Below -0.83 deg SPA applies no refraction.
    assert np.all(winter.refraction_deg == 0.0)
    # 89 S in December: the sun circles at |declination| +- 1 deg (90 - |lat|),
    # highest at local noon, lowest at midnight.
    south = sun_position(_day(dt.date(2026, 12, 21), UTC), -89.0, 0.0, refraction=False)
    assert np.all(np.abs(south.elevation_deg - 23.43) < 1.02)
    assert south.elevation_deg.max() - south.elevation_deg.min() > 1.95


def test_noon_elevation_identity_and_southern_hemisphere():
    # At the moment of maximum elevation the hour angle is ~0 and the geometric
    # elevation is 90 - |lat - declination| (spherical astronomy).
    for lat, lon, date in [(-33.87, 151.21, dt.date(2026, 6, 21)),
                           (-33.87, 151.21, dt.date(2026, 12, 21)),
                           (51.5, -0.1, dt.date(2026, 3, 20)),
                           (-54.8, -68.3, dt.date(2026, 9, 1))]:  # fmt: skip
        times = _day(date, dt.timezone(dt.timedelta(hours=round(lon / 15))), step_min=1)
        pos = sun_position(times, lat, lon, refraction=False)
        i = int(np.argmax(pos.elevation_deg))
        assert abs(pos.hour_angle_deg[i]) < 0.3  # one minute = 0.25 deg of hour angle
        expect = 90.0 - abs(lat - pos.declination_deg[i])
        assert abs(pos.elevation_deg[i] - expect) < 1e-3
        # Southern mid-latitudes: the noon sun is due north (azimuth 0), unless
        # the sun is south of the zenith (never at these latitudes).
        if lat < -30:
            assert abs(_wrap(pos.azimuth_deg[i])) < 1.0


def test_date_line_and_longitude_wrap():
    t = dt.datetime(2026, 6, 21, 22, 0, tzinfo=UTC)
    east = sun_position(t, -17.0, 179.99)
    west = sun_position(t, -17.0, -179.99)
    # 0.02 deg of longitude moves the hour angle by 0.02 deg: positions within 0.03 deg.
    assert abs(east.elevation_deg[0] - west.elevation_deg[0]) < 0.03
    assert abs(_wrap(east.azimuth_deg[0] - west.azimuth_deg[0])) < 0.03
    a = sun_position(t, -17.0, 180.0)
    b = sun_position(t, -17.0, -180.0)
    c = sun_position(t, 10.0, 190.0)
    d = sun_position(t, 10.0, -170.0)
    assert a.azimuth_deg[0] == b.azimuth_deg[0] and c.azimuth_deg[0] == d.azimuth_deg[0]
    # Kiritimati (+14) and Honolulu (-10): the same wall clock 24 h apart in date
    # is one instant.
    kiri = dt.datetime(2026, 6, 21, 12, 0, tzinfo=ZoneInfo("Pacific/Kiritimati"))
    hono = dt.datetime(2026, 6, 20, 12, 0, tzinfo=ZoneInfo("Pacific/Honolulu"))
    assert to_utc(kiri)[0] == to_utc(hono)[0]


def test_refraction_switch_and_pressure_temperature():
    t = dt.datetime(2026, 6, 21, 10, 5, tzinfo=UTC)  # low sun at 40 N, 80 W
    base = sun_position(t, 40.0, -80.0, pressure=101000.0, temperature=10.0)
    off = sun_position(t, 40.0, -80.0, pressure=101000.0, temperature=10.0, refraction=False)
    assert off.elevation_deg[0] == base.geometric_elevation_deg[0]
    assert 0.0 < base.geometric_elevation_deg[0] < 5.0  # near the horizon: refraction ~0.2-0.5
    assert 0.15 < base.refraction_deg[0] < 0.6
    # SPA's refraction scales as P / 1010 mbar * 283 / (273 + T): doubling the
    # pressure doubles it; going from 10 C to 40 C scales it by 283/313.
    high = sun_position(t, 40.0, -80.0, pressure=202000.0, temperature=10.0)
    warm = sun_position(t, 40.0, -80.0, pressure=101000.0, temperature=40.0)
    assert abs(high.refraction_deg[0] / base.refraction_deg[0] - 2.0) < 1e-12
    assert abs(warm.refraction_deg[0] / base.refraction_deg[0] - 283.0 / 313.0) < 1e-12
    with pytest.raises(InputError, match="pressure"):
        sun_position(t, 40.0, -80.0, pressure=-5.0)
    with pytest.raises(InputError, match="latitude"):
        sun_position(t, 91.0, -80.0)


def test_sun_vectors_enu():
    v = sun_vectors_enu([0.0, 90.0, 180.0, 270.0, 45.0], [0.0, 0.0, 0.0, 0.0, 90.0])
    expect = np.array([[0, 1, 0], [1, 0, 0], [0, -1, 0], [-1, 0, 0], [0, 0, 1]], dtype=float)
    assert np.allclose(v, expect, atol=1e-15)
    assert np.allclose(np.linalg.norm(sun_vectors_enu([33.0], [12.0]), axis=1), 1.0)


# ----------------------------------------------------------------------------- path geometry


def _cone(delta_deg, hours, pole):
    """Exact one-day sun directions: s = sin(d) p + cos(d)(cos h e1 + sin h e2),
    moving westward (clockwise about p)."""
    p = pole / np.linalg.norm(pole)
    e1 = np.cross(p, [0.3, 0.1, 0.9])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(p, e1)
    h = -np.radians(hours)  # clockwise about p
    d = np.radians(delta_deg)
    return np.sin(d) * p + np.cos(d) * (np.outer(np.cos(h), e1) + np.outer(np.sin(h), e2))


@pytest.mark.parametrize("delta", [23.44, 10.0, 2.0, -15.0])
def test_path_geometry_exact_cone(delta):
    # Full circle sampled uniformly: S^T S / N = sin^2(d) p p^T + cos^2(d)/2 (I - p p^T),
    # so condition = min(|sin d|, cos d / sqrt 2) exactly (analytic ground truth).
    pole = np.array([0.2, 0.7, 0.6])
    dirs = _cone(delta, np.arange(0, 360, 5.0), pole)
    g = sun_path_geometry(dirs)
    d = np.radians(delta)
    assert np.allclose(g.pole, pole / np.linalg.norm(pole), atol=1e-12)
    assert abs(g.offset_deg - delta) < 1e-9
    assert abs(g.condition - min(abs(np.sin(d)), np.cos(d) / np.sqrt(2))) < 1e-12
    assert g.offset_condition < 1e-12  # [S, 1] has the null vector (p, -sin d)
    assert g.offset_confounded
    assert g.ambiguous == (abs(np.sin(d)) < AMBIGUITY_THRESHOLD)
    assert g.rms_plane_residual_deg < 1e-9
    assert abs(g.arc_deg - 355.0) < 1e-9


def test_path_geometry_from_ephemeris():
    # A solstice day at 40 N: the pole is the north celestial pole (0, cos 40, sin 40)
    # in ENU and the offset the declination (23.44). Geometric directions (no
    # refraction) lie on the cone up to the day's 0.01 deg change of declination.
    tz = dt.timezone(dt.timedelta(hours=-5))
    pos = sun_position(_day(dt.date(2026, 6, 21), tz, 10), 40.0, -75.0, refraction=False)
    up = pos.elevation_deg > 5
    g = sun_path_geometry(sun_vectors_enu(pos.azimuth_deg[up], pos.elevation_deg[up]))
    lat = np.radians(40.0)
    assert np.degrees(np.arccos(g.pole @ [0, np.cos(lat), np.sin(lat)])) < 0.05
    assert abs(g.offset_deg - pos.declination_deg[up].mean()) < 0.05
    assert not g.ambiguous
    # Southern hemisphere: the pole is still the north celestial pole (below the horizon).
    pos = sun_position(_day(dt.date(2026, 6, 21), UTC, 10), -33.9, 18.4, refraction=False)
    up = pos.elevation_deg > 5
    g = sun_path_geometry(sun_vectors_enu(pos.azimuth_deg[up], pos.elevation_deg[up]))
    lat = np.radians(-33.9)
    assert np.degrees(np.arccos(g.pole @ [0, np.cos(lat), np.sin(lat)])) < 0.05
    # The equinox: directions on (nearly) a great circle -> ambiguous.
    pos = sun_position(_day(dt.date(2026, 3, 20), UTC, 10), 45.0, 0.0, refraction=False)
    up = pos.elevation_deg > 5
    g = sun_path_geometry(sun_vectors_enu(pos.azimuth_deg[up], pos.elevation_deg[up]))
    assert abs(g.offset_deg) < 0.5 and g.ambiguous


def test_path_geometry_short_arc_and_several_days():
    # One hour of a solstice day: far from the full-day conditioning (short arc).
    tz = UTC
    full = sun_position(_day(dt.date(2026, 6, 21), tz, 10), 40.0, 0.0, refraction=False)
    up = full.elevation_deg > 5
    g_full = sun_path_geometry(full.enu[up])
    times = [dt.datetime(2026, 6, 21, 12, 0, tzinfo=tz) + dt.timedelta(minutes=5 * i)
             for i in range(13)]  # fmt: skip
    g_short = sun_path_geometry(sun_position(times, 40.0, 0.0).enu)
    assert g_short.condition < 0.1 * g_full.condition and g_short.ambiguous
    # Frames from three months at the same clock time: off one plane, and a free
    # offset is no longer confounded with the normal.
    many = [dt.datetime(2026, m, 10, h, 0, tzinfo=tz) for m in (3, 4, 5, 6) for h in (9, 12, 15)]
    g_many = sun_path_geometry(sun_position(many, 40.0, 0.0).enu)
    assert g_many.rms_plane_residual_deg > 1.0
    assert g_many.offset_condition > 100 * g_full.offset_condition
    with pytest.raises(InputError, match="at least 3"):
        sun_path_geometry(np.array([[0, 0, 1.0], [0, 1.0, 0]]))


# ------------------------------------------------------------- without importing pvlib

_NO_PVLIB_CHILD = r"""
import datetime as dt, json, sys
import numpy as np
from solargonio import sun
from solargonio.outdoor import clear_sky_irradiance, clear_sky_ratio
times = [dt.datetime(2026, 6, 21, 3, tzinfo=dt.timezone.utc) + dt.timedelta(minutes=37 * i)
         for i in range(30)]
pos = sun.sun_position(times, 40.0, 13.0, 250.0)
el = np.concatenate([np.linspace(-5.0, 90.0, 191), [1e-3, 0.5, 89.99]])
cs = sun.clear_sky_solis(el)
dni, dhi = clear_sky_irradiance(el)
print(json.dumps({
    "pvlib_imported": "pvlib" in sys.modules or "pandas" in sys.modules,
    "spa_file": sun._pvlib_spa().__file__,
    "elevation": pos.elevation_deg.tolist(), "azimuth": pos.azimuth_deg.tolist(),
    "declination": pos.declination_deg.tolist(),
    "cs": {k: v.tolist() for k, v in cs.items()},
    "prior": [dni.tolist(), dhi.tolist()], "ratio": clear_sky_ratio(el).tolist(),
}))
"""


def test_pipeline_sun_and_clear_sky_without_pvlib_are_pvlib_bitwise():
    # The pipeline's ephemeris and clear-sky prior run pvlib's own spa.py loaded alone and
    # pvlib's simplified Solis arithmetic (no `import pvlib`: 0.8-1.6 s): the same bits as
    # pvlib's package (json floats round-trip exactly), and neither pvlib nor pandas imported.
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    import solargonio
    from solargonio.outdoor import clear_sky_irradiance, clear_sky_ratio

    # the child imports the same solargonio as this process (the source tree with a dev build,
    # or the installed package, whose source tree has no compiled extension)
    env = dict(os.environ, PYTHONPATH=str(Path(solargonio.__file__).resolve().parents[1]))
    env.pop("PVLIB_USE_NUMBA", None)
    res = subprocess.run(
        [sys.executable, "-c", _NO_PVLIB_CHILD], capture_output=True, text=True, env=env
    )
    assert res.returncode == 0, res.stderr[-2000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert not got["pvlib_imported"]
    assert Path(got["spa_file"]).resolve() == Path(pvlib.spa.__file__).resolve()
    times = [
        dt.datetime(2026, 6, 21, 3, tzinfo=UTC) + dt.timedelta(minutes=37 * i) for i in range(30)
    ]
    # in this process pvlib is imported: sun_position uses pvlib.spa itself
    pos = sun_position(times, 40.0, 13.0, 250.0, pressure=pvlib.atmosphere.alt2pres(250.0))
    assert got["elevation"] == pos.elevation_deg.tolist()
    assert got["azimuth"] == pos.azimuth_deg.tolist()
    assert got["declination"] == pos.declination_deg.tolist()
    el = np.concatenate([np.linspace(-5.0, 90.0, 191), [1e-3, 0.5, 89.99]])
    ref = pvlib.clearsky.simplified_solis(el)
    for k in ("ghi", "dni", "dhi"):
        assert got["cs"][k] == np.asarray(ref[k]).tolist(), k
    ref_c = pvlib.clearsky.simplified_solis(np.clip(el, 0.5, 90.0))
    dni = np.where(el > 0, ref_c["dni"], 0.0)
    dhi = np.where(el > 0, ref_c["dhi"], 0.0)
    assert got["prior"][0] == np.nan_to_num(dni / dni.mean()).tolist()
    assert got["prior"][1] == np.nan_to_num(dhi / dhi.mean()).tolist()
    assert got["ratio"] == clear_sky_ratio(el).tolist()
    assert got["prior"] == [v.tolist() for v in clear_sky_irradiance(el)]
