"""The sun as seen from a site: ephemeris, sun vectors and the geometry of the sun's path.

This module holds

* `sun_position`: topocentric azimuth / elevation of the sun's centre for
  timezone-aware times, vectorised over times (and sites), with atmospheric
  refraction computed from pressure and temperature or switched off;
* `sun_vectors_enu`: unit vectors toward the sun in the ENU world frame;
* `sun_path_geometry`: for the sun directions of a set of frames, the best-fit
  plane of the path, its declination-like offset and the conditioning numbers
  that tell the outdoor pipeline whether per-pixel normals are unique or
  two-fold ambiguous (thesis Sec 6.5 and DESIGN.md, "Note on the sun's path");
* `to_utc`: the one place where timestamps are validated (naive times are
  rejected unless an offset or zone is given).

The ephemeris is NREL's Solar Position Algorithm (SPA, Reda & Andreas 2004) as
implemented by pvlib (``pvlib.spa``). We call pvlib's SPA steps directly on
numpy arrays instead of going through ``pvlib.solarposition.spa_python`` so that
no pandas objects are built and so that the intermediate quantities we need
(declination, hour angle, Earth-sun distance) come out of the same computation.
Measured with ``bench/sun.py`` on this (shared, 2-core) machine, Python 3.11,
numpy 2.4, pvlib 0.16.1 without numba: ``import pvlib`` costs about 1.7 s (it
imports pandas and scipy), so pvlib is imported lazily on the first call, and the
pipeline's calls do not import the package at all: `sun_position` runs pvlib's
``spa.py`` loaded on its own (`_pvlib_spa`; it needs only numpy), the standard
pressure is pvlib's ``alt2pres`` formula and `clear_sky_solis` is pvlib's
simplified Solis with its defaults, the same arithmetic (bitwise equal to pvlib's,
tests/test_sun.py): 0.8-1.6 s less per ``solargonio run``. The numpy SPA then costs 15-25 us per time, the same as ``spa_python`` (0.5-1x its
time: the work is the same SPA series; we skip building a DataFrame), and agrees
with it to 1e-6 deg. pvlib's low-precision ``ephemeris`` is 7-12x faster but
0.02 deg off in azimuth and up to 0.4 deg in elevation near the horizon,
20 times the 0.001 deg this module promises, so SPA it is. Ephemeris cost is
negligible next to reading one frame.

Conventions (DESIGN.md): azimuth in degrees clockwise from true north (east =
90), elevation in degrees above the horizon, ENU world frame (x east, y north,
z up), degrees at the API, radians inside.

References
----------
.. [1] I. Reda and A. Andreas, "Solar position algorithm for solar radiation
   applications", Solar Energy 76(5), 577-589, 2004 (NREL/TP-560-34302).
.. [2] Y. Sato, "Object Shape and Reflectance Modeling from Color Image
   Sequence", CMU-RI-TR-97-06, 1997, Chapter 6.
"""

from __future__ import annotations

import datetime as _dt
import importlib.util
import numbers
import os
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np

from solargonio.errors import InputError

__all__ = [
    "SunPosition",
    "SunPathGeometry",
    "sun_position",
    "sun_vectors_enu",
    "sun_path_geometry",
    "to_utc",
    "parse_utc_offset",
    "SunEvents",
    "sun_events",
    "clear_sky_solis",
    "AMBIGUITY_THRESHOLD",
]

#: Default ``threshold`` of `sun_path_geometry` (dimensionless): 0.05 (a full day's
#: ``|sin delta|`` of about sin(2.9 deg); 24 daytime frames reach it at |delta| ~ 7 deg).
#: See `sun_path_geometry`, Notes, for the reason.
AMBIGUITY_THRESHOLD = 0.05

# SPA's apparent refraction at sunrise [deg] (pvlib's default) and the sun's
# angular radius [deg]: refraction is applied only while the geometric elevation
# is above -(radius + refraction at sunrise), as in SPA.
_SUNRISE_REFRACTION_DEG = 0.5667
_SUN_RADIUS_DEG = 0.26667

_EPOCH = _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc)


# ----------------------------------------------------------------------------- time


def parse_utc_offset(offset) -> _dt.tzinfo:
    """Turn an offset or zone specification into a `datetime.tzinfo`.

    Parameters
    ----------
    offset : tzinfo, timedelta, float, or str
        A tzinfo; a timedelta east of UTC; hours east of UTC (``-7`` or
        ``5.5``); a string ``"+02:00"``, ``"-0700"``, ``"UTC"``, ``"Z"``; or an
        IANA zone name (``"Europe/Berlin"``), which follows daylight saving time.

    Returns
    -------
    tzinfo

    Raises
    ------
    InputError
        When the specification is not understood or out of range.
    """
    if isinstance(offset, _dt.tzinfo):
        return offset
    if isinstance(offset, _dt.timedelta):
        if abs(offset) >= _dt.timedelta(hours=24):
            raise InputError(f"utc offset {offset} out of range; give |offset| < 24 h")
        return _dt.timezone(offset)
    if isinstance(offset, numbers.Real) and not isinstance(offset, bool):
        hours = float(offset)
        if not np.isfinite(hours) or abs(hours) >= 24:
            raise InputError(f"utc offset {offset!r} h out of range; give hours in (-24, 24)")
        return _dt.timezone(_dt.timedelta(hours=hours))
    if isinstance(offset, str):
        text = offset.strip()
        if text.upper() in ("Z", "UTC", "GMT"):
            return _dt.timezone.utc
        sign = text[:1]
        if sign in "+-" and len(text) > 1:
            body = text[1:].replace(":", "")
            if body.isdigit() and len(body) in (1, 2, 4):
                hh = int(body[:2]) if len(body) >= 2 else int(body)
                mm = int(body[2:]) if len(body) == 4 else 0
                if hh < 24 and mm < 60:
                    delta = _dt.timedelta(hours=hh, minutes=mm)
                    return _dt.timezone(-delta if sign == "-" else delta)
            raise InputError(f"utc offset {offset!r} not understood; use +HH:MM, e.g. -07:00")
        try:
            return ZoneInfo(text)
        except (ZoneInfoNotFoundError, ValueError):
            raise InputError(
                f"time zone {offset!r} unknown; give an IANA name (Europe/Berlin) or +HH:MM"
            ) from None
    raise InputError(f"utc offset {offset!r} not understood; give hours, +HH:MM or a zone name")


def _localize(naive: _dt.datetime, tz: _dt.tzinfo) -> _dt.datetime:
    """Attach ``tz`` to a naive wall-clock time, refusing times that DST makes
    non-existent (spring forward) or ambiguous (fall back)."""
    early = naive.replace(tzinfo=tz, fold=0)
    late = naive.replace(tzinfo=tz, fold=1)
    if early.utcoffset() != late.utcoffset():
        # Either a gap (wall time skipped) or a fold (wall time repeated).
        back = early.astimezone(_dt.timezone.utc).astimezone(tz).replace(tzinfo=None)
        if back != naive:
            raise InputError(
                f"time {naive.isoformat()} does not exist in {tz} (daylight saving gap); "
                "give the time with an explicit UTC offset"
            )
        raise InputError(
            f"time {naive.isoformat()} is ambiguous in {tz} (daylight saving fold); "
            "give the time with an explicit UTC offset"
        )
    return early


def to_utc(times, utc_offset=None) -> np.ndarray:
    """Validate timestamps and convert them to UTC.

    Parameters
    ----------
    times : datetime, str, pandas.Timestamp/DatetimeIndex, numpy.datetime64, or a sequence of these
        Timezone-aware times. ISO 8601 strings are parsed with
        `datetime.datetime.fromisoformat`. Naive datetimes (and numpy
        datetime64, which carries no zone) are accepted only with ``utc_offset``.
    utc_offset : optional
        Offset or zone of naive times (see `parse_utc_offset`); ignored for aware
        times. With an IANA zone, naive wall-clock times falling in a DST gap or
        fold raise `InputError`.

    Returns
    -------
    numpy.ndarray of datetime64[us], shape (N,)
        The times in UTC.

    Raises
    ------
    InputError
        For a naive time without ``utc_offset``, an unparsable string or a
        non-existent / ambiguous local time.
    """
    tz = parse_utc_offset(utc_offset) if utc_offset is not None else None
    fast = _to_utc_vectorised(times, tz)
    if fast is not None:
        return fast
    items = _as_time_list(times)
    out = np.empty(len(items), dtype="datetime64[us]")
    for i, item in enumerate(items):
        out[i] = _one_to_utc(item, tz)
    return out


def _to_utc_vectorised(times, tz) -> np.ndarray | None:
    """Whole-array conversion for tz-aware pandas indexes and for datetime64
    arrays with a fixed offset; None when the per-item path is needed."""
    if getattr(times, "tz", None) is not None and hasattr(times, "tz_convert"):
        utc = times.tz_convert("UTC").tz_localize(None).to_numpy().astype("datetime64[us]")
        if np.any(np.isnat(utc)):
            raise InputError("times: NaT (missing time) given")
        return np.atleast_1d(utc)
    if (
        isinstance(times, np.ndarray)
        and np.issubdtype(times.dtype, np.datetime64)
        and isinstance(tz, _dt.timezone)
    ):
        local = np.atleast_1d(times).ravel().astype("datetime64[us]")
        if np.any(np.isnat(local)):
            raise InputError("times: NaT (missing time) given")
        offset_us = int(tz.utcoffset(None) / _dt.timedelta(microseconds=1))
        return local - np.timedelta64(offset_us, "us")
    return None


def _as_time_list(times) -> list:
    if isinstance(times, (str, _dt.datetime, np.datetime64)):
        return [times]
    if isinstance(times, np.ndarray):
        if times.ndim == 0:
            return [times[()]]
        if np.issubdtype(times.dtype, np.datetime64):
            return list(times.astype("datetime64[us]"))
        return list(times.ravel())
    # pandas objects (DatetimeIndex is iterable of Timestamps, which are datetimes)
    if isinstance(times, Iterable):
        return list(times)
    raise InputError(f"times: expected datetimes, got {type(times).__name__}")


def _one_to_utc(item, tz) -> np.datetime64:
    if isinstance(item, np.datetime64):
        if np.isnat(item):
            raise InputError("times: NaT (missing time) given")
        if tz is None:
            raise InputError(
                f"time {item} carries no time zone; give utc_offset (0 for UTC) or aware datetimes"
            )
        item = item.astype("datetime64[us]").astype(_dt.datetime)
    if isinstance(item, str):
        text = item.strip()
        if text.endswith(("Z", "z")):
            text = text[:-1] + "+00:00"
        try:
            item = _dt.datetime.fromisoformat(text)
        except ValueError:
            raise InputError(
                f"time {item!r} is not ISO 8601; write e.g. 2026-06-21T12:00:00+02:00"
            ) from None
    if isinstance(item, _dt.date) and not isinstance(item, _dt.datetime):
        raise InputError(f"time {item!r} is a date without a time of day")
    if not isinstance(item, _dt.datetime):
        raise InputError(f"times: expected datetimes, got {type(item).__name__} ({item!r})")
    if item.tzinfo is None or item.utcoffset() is None:
        if tz is None:
            raise InputError(
                f"time {item.isoformat()} has no UTC offset; give aware times or utc_offset"
            )
        item = _localize(item, tz)
    utc = item.astimezone(_dt.timezone.utc).replace(tzinfo=None)
    return np.datetime64(utc, "us")


def _unix_seconds(utc: np.ndarray) -> np.ndarray:
    """UTC datetime64[us] -> float64 seconds since 1970 (1 us resolution kept)."""
    micro = utc.astype("datetime64[us]").astype(np.int64)
    return micro / 1e6


# ----------------------------------------------------------------------------- ephemeris


@dataclass(frozen=True)
class SunPosition:
    """Topocentric position of the sun's centre, one entry per time (NREL SPA).

    All arrays have shape (N,), N the number of times (sites broadcast).
    """

    times_utc: np.ndarray
    """Times [UTC], numpy datetime64[us]."""
    azimuth_deg: np.ndarray
    """Topocentric azimuth [deg], clockwise from true north, in [0, 360)."""
    elevation_deg: np.ndarray
    """Elevation above the horizon [deg]; refracted (apparent) when ``refraction``."""
    geometric_elevation_deg: np.ndarray
    """Elevation without atmospheric refraction [deg]."""
    refraction_deg: np.ndarray
    """Refraction added to the geometric elevation [deg] (0 when switched off or below -0.83 deg)."""
    declination_deg: np.ndarray
    """Topocentric declination of the sun [deg]."""
    hour_angle_deg: np.ndarray
    """Topocentric local hour angle [deg], westward from the meridian, in (-180, 180]."""
    equation_of_time_min: np.ndarray
    """Equation of time [min] (apparent minus mean solar time)."""
    earth_sun_distance_au: np.ndarray
    """Earth-sun distance [AU] (irradiance scales with its inverse square)."""
    delta_t_s: np.ndarray
    """TT - UT1 used [s]."""
    refraction: bool = True
    """Whether ``elevation_deg`` includes refraction."""
    latitude_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Site latitude per time [deg north]."""
    longitude_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Site longitude per time [deg east]."""

    @property
    def zenith_deg(self) -> np.ndarray:
        """Zenith angle [deg] = 90 - elevation."""
        return 90.0 - self.elevation_deg

    @property
    def below_horizon(self) -> np.ndarray:
        """(N,) bool: the sun's centre is below the (apparent) horizon."""
        return self.elevation_deg < 0.0

    @property
    def enu(self) -> np.ndarray:
        """(N, 3) unit vectors toward the sun, ENU (see `sun_vectors_enu`)."""
        return sun_vectors_enu(self.azimuth_deg, self.elevation_deg)

    def __len__(self) -> int:
        return int(self.azimuth_deg.shape[0])

    def check_above(self, min_elevation_deg: float = 0.0) -> None:
        """Raise `InputError` naming the first time at which the sun is below
        ``min_elevation_deg`` [deg] (a sun below the horizon is never used silently)."""
        low = np.flatnonzero(~(self.elevation_deg >= min_elevation_deg))
        if low.size:
            i = int(low[0])
            raise InputError(
                f"sun at {self.elevation_deg[i]:.2f} deg elevation at "
                f"{np.datetime_as_string(self.times_utc[i], unit='s')}Z, below "
                f"{min_elevation_deg:g} deg ({low.size} of {len(self)} times); "
                "drop those times or lower the minimum elevation"
            )


def _check_site(latitude, longitude, altitude):
    lat = np.asarray(latitude, dtype=np.float64)
    lon = np.asarray(longitude, dtype=np.float64)
    alt = np.asarray(altitude, dtype=np.float64)
    if not np.all(np.isfinite(lat)) or np.any(np.abs(lat) > 90):
        raise InputError(f"latitude {latitude!r} out of range; give degrees north in [-90, 90]")
    if not np.all(np.isfinite(lon)) or np.any(np.abs(lon) > 360):
        raise InputError(f"longitude {longitude!r} out of range; give degrees east in [-180, 180]")
    if not np.all(np.isfinite(alt)) or np.any(alt < -500) or np.any(alt > 1e5):
        raise InputError(f"altitude {altitude!r} out of range; give metres above sea level")
    lon = (lon + 180.0) % 360.0 - 180.0
    return lat, lon, alt


def sun_position(
    times,
    latitude,
    longitude,
    altitude=0.0,
    *,
    pressure=None,
    temperature=12.0,
    refraction: bool = True,
    delta_t=None,
    utc_offset=None,
) -> SunPosition:
    """Topocentric sun position (NREL SPA via pvlib), vectorised over times.

    Parameters
    ----------
    times : datetime or sequence of datetimes (see `to_utc`)
        Timezone-aware times; naive ones only together with ``utc_offset``.
    latitude : float or array broadcastable to (N,)
        Site latitude [deg north], in [-90, 90].
    longitude : float or array broadcastable to (N,)
        Site longitude [deg east]; wrapped to [-180, 180).
    altitude : float or array, default 0
        Site altitude above sea level [m].
    pressure : float or array, optional
        Local air pressure [Pa], used for refraction. Default: the standard
        atmosphere at ``altitude`` (`pvlib.atmosphere.alt2pres`).
    temperature : float or array, default 12
        Local air temperature [deg C], used for refraction.
    refraction : bool, default True
        Add atmospheric refraction to the elevation (SPA's formula, applied
        while the geometric elevation is above -0.83 deg).
    delta_t : float or array, optional
        TT - UT1 [s]. Default: pvlib's polynomial of year and month (Espenak &
        Meeus), within about a second of the observed value for 1950-2025.
    utc_offset : optional
        Offset or zone for naive ``times`` (see `parse_utc_offset`).

    Returns
    -------
    SunPosition

    Raises
    ------
    InputError
        Naive time without offset, site out of range, non-positive pressure.

    Notes
    -----
    Times are taken as UT1 (UTC - UT1 is below 0.9 s, i.e. below 0.004 deg of
    hour angle). The sun's azimuth and elevation are those of its centre.
    A sun below the horizon is reported in ``below_horizon``; callers that need
    a lit scene use `SunPosition.check_above` or filter on ``elevation_deg``.
    """
    utc = to_utc(times, utc_offset)
    lat, lon, alt = _check_site(latitude, longitude, altitude)
    if pressure is None:
        pressure = _standard_pressure_pa(alt)
    press = np.asarray(pressure, dtype=np.float64)
    temp = np.asarray(temperature, dtype=np.float64)
    if not np.all(np.isfinite(press)) or np.any(press <= 0):
        raise InputError(f"pressure {pressure!r} must be positive [Pa]")
    if not np.all(np.isfinite(temp)) or np.any(temp <= -273.15):
        raise InputError(f"temperature {temperature!r} must be above absolute zero [deg C]")
    n = utc.shape[0]
    try:
        lat, lon, alt, press, temp = (
            np.broadcast_to(a, (n,)).astype(np.float64) for a in (lat, lon, alt, press, temp)
        )
    except ValueError:
        raise InputError(
            f"site and atmosphere arrays must be scalars or have one value per time ({n})"
        ) from None
    unixtime = _unix_seconds(utc)
    if delta_t is None:
        delta_t = _delta_t(utc)
    dt = np.broadcast_to(np.asarray(delta_t, dtype=np.float64), (n,)).astype(np.float64)
    result = _spa(unixtime, lat, lon, alt, press / 100.0, temp, dt, refraction)
    return SunPosition(times_utc=utc, delta_t_s=dt, refraction=bool(refraction),
                       latitude_deg=lat, longitude_deg=lon, **result)  # fmt: skip


def _standard_pressure_pa(altitude):
    """Air pressure of the standard atmosphere at ``altitude`` [m] -> [Pa]:
    ``pvlib.atmosphere.alt2pres``'s formula and constants (the same arithmetic), without
    importing pvlib (see `_pvlib_spa`)."""
    return 100 * ((44331.514 - altitude) / 11880.516) ** (1 / 0.1902632)


_SPA_MODULE = None


def _pvlib_spa():
    """pvlib's SPA module (``pvlib/spa.py``), loaded on its own when pvlib is not imported yet.

    ``from pvlib import spa`` runs pvlib's ``__init__``, which imports every pvlib module and
    with them pandas and scipy.integrate (0.8-1.6 s on this machine, as long as decoding a
    24-frame 1 MP timelapse); ``spa.py`` itself needs only numpy. The file is pvlib's own (the
    same code and tables; found by ``importlib.util.find_spec`` without executing the package)
    executed once under a private module name. When pvlib is imported already, or its file
    cannot be loaded, pvlib's ``spa`` module is used as it is.
    """
    global _SPA_MODULE
    if _SPA_MODULE is None:
        module = sys.modules.get("pvlib.spa")
        if module is None and "pvlib" not in sys.modules:
            module = _load_pvlib_spa_alone()
        if module is None:
            from pvlib import spa as module
        _SPA_MODULE = module
    return _SPA_MODULE


def _load_pvlib_spa_alone():
    try:
        spec = importlib.util.find_spec("pvlib")
    except (ImportError, ValueError):
        return None
    for folder in (spec.submodule_search_locations or []) if spec is not None else []:
        spa_spec = importlib.util.spec_from_file_location(
            "solargonio._pvlib_spa", os.path.join(folder, "spa.py")
        )
        if spa_spec is None or spa_spec.loader is None:
            continue
        module = importlib.util.module_from_spec(spa_spec)
        try:
            spa_spec.loader.exec_module(module)
        except (OSError, ImportError):
            continue
        return module
    return None


def clear_sky_solis(apparent_elevation_deg) -> dict[str, np.ndarray]:
    """Clear-sky irradiance by the simplified Solis model (Ineichen 2008), pvlib's defaults.

    ``pvlib.clearsky.simplified_solis(apparent_elevation_deg)`` (aerosol optical depth 0.1 at
    700 nm, 1 cm precipitable water, 101325 Pa, 1364 W/m^2 extraterrestrial) with its
    arithmetic in its order and on its types, so the same bits (tests/test_sun.py compares
    them), without importing pvlib: the package's import is as long as decoding a 24-frame
    1 MP timelapse (see `_pvlib_spa`).

    Parameters
    ----------
    apparent_elevation_deg : array_like
        The sun's apparent elevation [deg].

    Returns
    -------
    dict
        ``"ghi"``, ``"dni"``, ``"dhi"`` [W/m^2], float64 arrays of the input's shape; a sun at
        or below the horizon gives (nearly) 0.

    References
    ----------
    .. [1] P. Ineichen, "A broadband simplified version of the Solis clear sky model",
       Solar Energy 82, 758-762, 2008.
    """
    aod700, p, p0, i0 = 0.1, 101325.0, 101325.0, 1364.0
    w = np.maximum(1.0, 0.2)  # precipitable water [cm]; the model holds from 0.2 cm
    log_w, log_p = np.log(w), np.log(p / p0)
    i0p = i0 * (
        0.12 * w**0.56 * aod700**2 + 0.97 * w**0.032 * aod700 + 1.08 * w**0.0051 + 0.071 * log_p
    )
    taub = (
        (1.82 + 0.056 * log_w + 0.0071 * log_w**2) * aod700
        + (0.33 + 0.045 * log_w + 0.0096 * log_w**2)
        + (0.0089 * w + 0.13) * log_p
    )
    b = (0.00925 * aod700**2 + 0.0148 * aod700 - 0.0172) * log_w + (
        -0.7565 * aod700**2 + 0.5057 * aod700 + 0.4557
    )
    taug = (
        (1.24 + 0.047 * log_w + 0.0061 * log_w**2) * aod700
        + (0.27 + 0.043 * log_w + 0.0090 * log_w**2)
        + (0.0079 * w + 0.1) * log_p
    )
    g = -0.0147 * log_w - 0.3079 * aod700**2 + 0.2846 * aod700 + 0.3798
    # pvlib evaluates taud on one-element arrays (numpy's array power may differ from the
    # scalar's in the last bit): the coefficients of aod700 >= 0.05, on the same types.
    wa, aa = np.array([w]), np.array([aod700])
    taud = (
        (-0.21 * wa + 11.6) * aa**4
        + (0.27 * wa - 20.7) * aa**3
        + (-0.134 * wa + 15.5) * aa**2
        + (0.0554 * wa - 5.71) * aa
        + (0.0057 * wa + 2.94)
        + (-0.71 * (1 + aa) ** (-15.0)) * log_p
    )[0]
    d = -0.337 * aod700**2 + 0.63 * aod700 + 0.116 + 1 / (18 + 152 * aod700) * log_p
    sin_elev = np.maximum(1.0e-30, np.sin(np.radians(np.asarray(apparent_elevation_deg))))
    return {
        "ghi": i0p * np.exp(-taug / sin_elev**g) * sin_elev,
        "dni": i0p * np.exp(-taub / sin_elev**b),
        "dhi": i0p * np.exp(-taud / sin_elev**d),
    }


def _delta_t(utc: np.ndarray) -> np.ndarray:
    spa = _pvlib_spa()

    years = utc.astype("datetime64[Y]").astype(np.int64) + 1970
    months = utc.astype("datetime64[M]").astype(np.int64) % 12 + 1
    return np.asarray(spa.calculate_deltat(years, months), dtype=np.float64)


def _spa(unixtime, lat, lon, elev, pressure_mbar, temp, delta_t, refraction) -> dict:
    """NREL SPA, step by step with pvlib.spa's functions (the same sequence as
    ``pvlib.spa.solar_position_numpy``), keeping the intermediate values."""
    spa = _pvlib_spa()

    n = unixtime.shape[0]
    if n == 0:
        empty = np.zeros(0)
        return dict(
            azimuth_deg=empty, elevation_deg=empty, geometric_elevation_deg=empty,
            refraction_deg=empty, declination_deg=empty, hour_angle_deg=empty,
            equation_of_time_min=empty, earth_sun_distance_au=empty,
        )  # fmt: skip
    jd = spa.julian_day(unixtime)
    jde = spa.julian_ephemeris_day(jd, delta_t)
    jc = spa.julian_century(jd)
    jce = spa.julian_ephemeris_century(jde)
    jme = spa.julian_ephemeris_millennium(jce)
    radius = spa.heliocentric_radius_vector(jme)
    theta = spa.geocentric_longitude(spa.heliocentric_longitude(jme))
    beta = spa.geocentric_latitude(spa.heliocentric_latitude(jme))
    x0 = spa.mean_elongation(jce)
    x1 = spa.mean_anomaly_sun(jce)
    x2 = spa.mean_anomaly_moon(jce)
    x3 = spa.moon_argument_latitude(jce)
    x4 = spa.moon_ascending_longitude(jce)
    nutation = np.empty((2, n))
    spa.longitude_obliquity_nutation(jce, x0, x1, x2, x3, x4, nutation)
    delta_psi, delta_eps = nutation
    epsilon = spa.true_ecliptic_obliquity(spa.mean_ecliptic_obliquity(jme), delta_eps)
    lamd = spa.apparent_sun_longitude(theta, delta_psi, spa.aberration_correction(radius))
    v = spa.apparent_sidereal_time(spa.mean_sidereal_time(jd, jc), delta_psi, epsilon)
    alpha = spa.geocentric_sun_right_ascension(lamd, epsilon, beta)
    delta = spa.geocentric_sun_declination(lamd, epsilon, beta)
    eot = spa.equation_of_time(spa.sun_mean_longitude(jme), alpha, delta_psi, epsilon)
    hour = spa.local_hour_angle(v, lon, alpha)
    xi = spa.equatorial_horizontal_parallax(radius)
    u = spa.uterm(lat)
    x = spa.xterm(u, lat, elev)
    y = spa.yterm(u, lat, elev)
    delta_alpha = spa.parallax_sun_right_ascension(x, xi, hour, delta)
    delta_prime = spa.topocentric_sun_declination(delta, x, y, xi, delta_alpha, hour)
    hour_prime = spa.topocentric_local_hour_angle(hour, delta_alpha)
    e0 = spa.topocentric_elevation_angle_without_atmosphere(lat, delta_prime, hour_prime)
    if refraction:
        applies = e0 >= -(_SUN_RADIUS_DEG + _SUNRISE_REFRACTION_DEG)
        # Evaluate only where SPA applies it: the formula has a pole at e0 = -5.11 deg.
        e0_safe = np.where(applies, e0, 45.0)
        delta_e = np.where(
            applies,
            spa.atmospheric_refraction_correction(
                pressure_mbar, temp, e0_safe, _SUNRISE_REFRACTION_DEG
            ),
            0.0,
        )
    else:
        delta_e = np.zeros_like(e0)
    elevation = spa.topocentric_elevation_angle(e0, delta_e)
    gamma = spa.topocentric_astronomers_azimuth(hour_prime, delta_prime, lat)
    azimuth = spa.topocentric_azimuth_angle(gamma)
    hour_signed = (np.asarray(hour_prime) + 180.0) % 360.0 - 180.0
    return dict(
        azimuth_deg=np.asarray(azimuth, dtype=np.float64),
        elevation_deg=np.asarray(elevation, dtype=np.float64),
        geometric_elevation_deg=np.asarray(e0, dtype=np.float64),
        refraction_deg=np.asarray(delta_e, dtype=np.float64),
        declination_deg=np.asarray(delta_prime, dtype=np.float64),
        hour_angle_deg=hour_signed,
        equation_of_time_min=np.asarray(eot, dtype=np.float64),
        earth_sun_distance_au=np.asarray(radius, dtype=np.float64),
    )


@dataclass(frozen=True)
class SunEvents:
    """Sunrise, transit and sunset of one local day (SPA, Reda & Andreas 2004, Appendix A.2)."""

    date: _dt.date
    """The local date."""
    sunrise: _dt.datetime | None
    """Sunrise (upper limb on the horizon with standard refraction, -0.8333 deg), or None."""
    transit: _dt.datetime | None
    """Local solar noon (sun on the meridian)."""
    sunset: _dt.datetime | None
    """Sunset, or None."""
    polar: str | None
    """``"day"`` (sun up all day), ``"night"`` (down all day) or None."""


def sun_events(date, latitude, longitude, utc_offset="UTC") -> SunEvents:
    """Sunrise, solar noon and sunset for a local date (pvlib's SPA implementation).

    Parameters
    ----------
    date : datetime.date or str (YYYY-MM-DD)
        The local calendar day.
    latitude, longitude : float
        Site [deg north, deg east].
    utc_offset : default "UTC"
        The zone the day and the results are in (see `parse_utc_offset`).

    Returns
    -------
    SunEvents
        Times tz-aware in that zone; sunrise/sunset None in polar day or night.
    """
    import pandas as pd
    from pvlib.solarposition import sun_rise_set_transit_spa

    if isinstance(date, str):
        try:
            date = _dt.date.fromisoformat(date.strip())
        except ValueError:
            raise InputError(f"date {date!r} is not YYYY-MM-DD") from None
    if isinstance(date, _dt.datetime):
        date = date.date()
    tz = parse_utc_offset(utc_offset)
    lat, lon, _ = _check_site(latitude, longitude, 0.0)
    # Wall-clock midnight of that day (a zone that skips midnight resolves it forward).
    midnight = _dt.datetime.combine(date, _dt.time(0, 0), tzinfo=tz)
    index = pd.DatetimeIndex([pd.Timestamp(midnight)])
    year = np.array([date.year])
    month = np.array([date.month])
    from pvlib import spa

    delta_t = float(spa.calculate_deltat(year, month)[0])
    frame = sun_rise_set_transit_spa(index, float(lat), float(lon), delta_t=delta_t)

    def get(column):
        value = frame[column].iloc[0]
        if pd.isna(value):
            return None
        return value.floor("us").to_pydatetime().astimezone(tz)

    sunrise, sunset, transit = get("sunrise"), get("sunset"), get("transit")
    polar = None
    if sunrise is None or sunset is None:
        noon = transit or midnight + _dt.timedelta(hours=12)
        el = sun_position(noon, lat, lon).elevation_deg[0]
        polar = "day" if el > 0 else "night"
    return SunEvents(date=date, sunrise=sunrise, transit=transit, sunset=sunset, polar=polar)


# ----------------------------------------------------------------------------- vectors


def sun_vectors_enu(azimuth_deg, elevation_deg) -> np.ndarray:
    """Unit vectors toward the sun in the ENU frame.

    Parameters
    ----------
    azimuth_deg : array_like, shape (N,)
        Azimuth [deg], clockwise from true north (east = 90).
    elevation_deg : array_like, shape (N,)
        Elevation above the horizon [deg].

    Returns
    -------
    numpy.ndarray, shape (N, 3), float64
        ``(sin az cos el, cos az cos el, sin el)``: x east, y north, z up.
    """
    az = np.radians(np.atleast_1d(np.asarray(azimuth_deg, dtype=np.float64)))
    el = np.radians(np.atleast_1d(np.asarray(elevation_deg, dtype=np.float64)))
    az, el = np.broadcast_arrays(az, el)
    cos_el = np.cos(el)
    return np.stack([np.sin(az) * cos_el, np.cos(az) * cos_el, np.sin(el)], axis=-1)


def azimuth_elevation_from_enu(vectors) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `sun_vectors_enu`: (azimuth [deg] in [0, 360), elevation [deg])."""
    v = np.atleast_2d(np.asarray(vectors, dtype=np.float64))
    norm = np.linalg.norm(v, axis=-1)
    az = np.degrees(np.arctan2(v[..., 0], v[..., 1])) % 360.0
    el = np.degrees(np.arcsin(np.clip(v[..., 2] / norm, -1.0, 1.0)))
    return az, el


# ----------------------------------------------------------------------------- path geometry


@dataclass(frozen=True)
class SunPathGeometry:
    """Geometry of a set of sun directions (thesis Sec 6.5; DESIGN.md note on the path).

    Over one day the sun's directions lie on a cone ``pole . s = sin(delta)``
    around the celestial pole. This object holds the least-squares plane
    ``pole . s = sin(offset)`` through the directions and numbers that say how
    well per-pixel normals are determined by them.
    """

    pole: np.ndarray
    """(3,) unit normal of the best-fit plane, in the frame of the directions given.
    Signed so that the sun moves clockwise about it (westward), i.e. it is the
    north celestial pole for ephemeris directions of one day in time order."""
    offset_deg: float
    """Declination-like offset [deg]: asin of the plane's distance from the
    origin, ``pole . mean(s)``; equals the sun's declination for one day."""
    condition: float
    """sigma_min(S) / sqrt(N), S = the (N,3) matrix of unit directions: the RMS
    component of the directions along their weakest axis (dimensionless, in
    [0, 1/sqrt(3)]). Small => a per-pixel normal is not unique from I = rho n.s."""
    offset_condition: float
    """sigma_min([S, 1]) / sqrt(N): the same for the model I = rho n.s + c with a
    free per-pixel offset c (sky term). Zero (up to refraction and noise) for
    any single day, whatever the declination: the offset is confounded with the
    normal's component along the pole."""
    singular_values: np.ndarray
    """(3,) singular values of S / sqrt(N), largest first."""
    centred_singular_values: np.ndarray
    """(3,) singular values of the centred directions / sqrt(N): spread along
    the path, across it in the plane, and off the plane (planarity)."""
    rms_plane_residual_deg: float
    """RMS angular distance of the directions from the fitted plane [deg]
    (about 0 for one day; larger for frames from several days)."""
    arc_deg: float
    """Angle swept about the pole between first and last direction [deg]."""
    ambiguous: bool
    """``condition < threshold``: per-pixel normals from these directions are
    (close to) two-fold ambiguous, mirror images about the path's plane, and
    need the integrability test (thesis EQ51-53)."""
    offset_confounded: bool
    """``offset_condition < threshold``: a per-pixel free offset cannot be fit
    together with the normal; the sky term must be modelled or removed first."""
    threshold: float
    """The threshold used (dimensionless)."""
    n: int
    """Number of directions."""


def sun_path_geometry(dirs, threshold: float = AMBIGUITY_THRESHOLD) -> SunPathGeometry:
    """Best-fit plane of the sun's path, its offset and conditioning.

    Parameters
    ----------
    dirs : array_like, shape (N, 3)
        Unit vectors toward the sun in time order, any right-handed frame (ENU
        or camera); N >= 3. Rows are normalised.
    threshold : float, default `AMBIGUITY_THRESHOLD` (0.05)
        Below this ``condition`` the normals are called ambiguous.

    Returns
    -------
    SunPathGeometry

    Raises
    ------
    InputError
        Fewer than three finite directions.

    Notes
    -----
    Per pixel the shading model is ``I_i = rho n . s_i`` (thesis EQ48), linear
    in ``m = rho n`` with design matrix S = [s_i] (N x 3). For one day,
    ``s_i = sin(delta) p + cos(delta) (cos h_i e1 + sin h_i e2)``, so the component
    of S along the pole p is the constant sin(delta): S's weakest singular value
    is about ``sqrt(N) |sin delta|`` when the path spans a long arc, and smaller
    still when the arc is short (both in-plane directions must be spread too).
    ``condition = sigma_min(S)/sqrt(N)`` is therefore the RMS component of the sun
    directions along the least-sampled axis; a systematic model error epsilon
    (relative to rho) becomes a normal error of about epsilon / condition [rad]
    along that axis.

    Why 0.05: the two mirror candidates n1, n2 (thesis Sec 6.5) predict
    intensities that differ by ``2 rho sin(delta) (n . p)``. Below condition 0.05
    that is below ~5% of rho for a typical ``|n . p| = 0.5``, within the residual
    errors left by sky subtraction and air-mass irradiance normalisation outdoors;
    the least-squares answer then picks a candidate by noise, so the pipeline
    treats normals as two-fold (its equinox stage). Above it the data decide, and
    the equinox stage, whose per-pixel sky offset then also takes up
    ``rho sin(delta) (n . p)``, is the worse choice: measured on the synthetic
    bench scenes at 40 N (`bench/bench_outdoor.py`'s scene, 96 px), MAE of the
    equinox stage / of least squares at condition 0.056, 0.071, 0.085 (10, 15,
    20 April): 15.3 / 10.5, 28.5 / 9.3, 70.2 / 7.3 deg (the level ground read
    as its mirror image); 65 N at 0.075: 32.3 / 9.8; below 0.05 the equinox stage
    wins (40 N at 0.042: 10.1 / 12.9). At 0 N it stays better up to 0.08 (5.2 /
    6.5 deg: the level ground has no pole component there). The old sin(5 deg)
    (0.087) sent those April days to the equinox stage.

    A free per-pixel offset c adds the column of ones: [S, 1] has the exact
    null vector (p, -sin delta) for any day, which is what ``offset_condition``
    measures (it grows only with directions from several declinations).
    """
    s = np.asarray(dirs, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 3:
        raise InputError(f"sun directions: expected shape (N, 3), got {s.shape}")
    s = s[np.all(np.isfinite(s), axis=1)]
    norms = np.linalg.norm(s, axis=1)
    s = s[norms > 0] / norms[norms > 0, None]
    n = s.shape[0]
    if n < 3:
        raise InputError(f"sun path: need at least 3 finite sun directions, got {n}")
    root_n = np.sqrt(n)
    sv = np.linalg.svd(s, compute_uv=False) / root_n
    sv_offset = np.linalg.svd(np.hstack([s, np.ones((n, 1))]), compute_uv=False) / root_n
    mean = s.mean(axis=0)
    _, sv_centred, vt = np.linalg.svd(s - mean, full_matrices=False)
    pole = vt[-1].copy()
    # Sign: the sun moves westward, clockwise about the north celestial pole,
    # so successive directions satisfy (s_i x s_{i+1}) . pole < 0.
    turn = np.cross(s[:-1], s[1:]).sum(axis=0)
    if float(turn @ pole) > 0:
        pole = -pole
    d = float(np.clip(pole @ mean, -1.0, 1.0))
    off_plane = s @ pole - d
    rms_residual = float(np.degrees(np.sqrt(np.mean(np.arcsin(np.clip(off_plane, -1, 1)) ** 2))))
    # Angle swept about the pole, summed step by step (paths over 180 deg: polar day).
    proj = s - np.outer(s @ pole, pole)
    steps = np.arctan2(np.einsum("ij,j->i", np.cross(proj[1:], proj[:-1]), pole),
                       np.einsum("ij,ij->i", proj[:-1], proj[1:]))  # fmt: skip
    arc = float(np.degrees(np.abs(steps.sum())))
    condition = float(sv[-1])
    offset_condition = float(sv_offset[-1])
    return SunPathGeometry(
        pole=pole,
        offset_deg=float(np.degrees(np.arcsin(d))),
        condition=condition,
        offset_condition=offset_condition,
        singular_values=sv,
        centred_singular_values=sv_centred / root_n,
        rms_plane_residual_deg=rms_residual,
        arc_deg=arc,
        ambiguous=bool(condition < threshold),
        offset_confounded=bool(offset_condition < threshold),
        threshold=float(threshold),
        n=n,
    )
