"""Geodesy on the WGS84 ellipsoid: where a target lies as seen from a camera.

This module holds

* `look_at`: azimuth (GeographicLib's geodesic inverse problem), elevation
  (through Earth-centred coordinates, so the Earth's curvature is included) and
  distances from an observer to a target, each given as latitude, longitude,
  altitude;
* `geodetic_to_ecef`, `enu_rotation`, `enu_offset`: the exact conversions behind it;
* `geodesic_distance`: the distance along the ellipsoid (GeographicLib).

Refraction: elevations are geometric (straight line of sight) unless a
terrestrial refraction coefficient ``k`` is given, in which case the apparent
elevation is raised by ``k * s / (2 R)`` [rad] (s the surface distance, R the
Earth's mean radius; k = 0.13 is the conventional value near the ground, it
varies from below 0 to 0.5 with the temperature gradient). At 10 km k = 0.13
adds 0.006 deg.

References
----------
.. [1] C. F. F. Karney, "Algorithms for geodesics", J. Geodesy 87, 43-55, 2013
   (GeographicLib).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from geographiclib.constants import Constants
from geographiclib.geodesic import Geodesic

from solargonio.errors import InputError

__all__ = [
    "Site",
    "LookAt",
    "look_at",
    "geodetic_to_ecef",
    "enu_rotation",
    "enu_offset",
    "geodesic_distance",
    "EARTH_MEAN_RADIUS_M",
]

_A = Constants.WGS84_a
_F = Constants.WGS84_f
_E2 = _F * (2.0 - _F)
#: Mean radius of the WGS84 ellipsoid, (2a + b)/3 [m].
EARTH_MEAN_RADIUS_M = _A * (3.0 - _F) / 3.0


@dataclass(frozen=True)
class Site:
    """A place on the WGS84 ellipsoid."""

    latitude: float
    """Latitude [deg north], in [-90, 90]."""
    longitude: float
    """Longitude [deg east], in [-180, 180)."""
    altitude: float = 0.0
    """Height above the ellipsoid [m] (the difference to height above sea level,
    the geoid undulation, is below 110 m and cancels in nearby look-ats)."""

    def __post_init__(self):
        lat, lon, alt = (float(self.latitude), float(self.longitude), float(self.altitude))
        if not np.isfinite(lat) or abs(lat) > 90:
            raise InputError(f"latitude {self.latitude!r} out of range; give degrees in [-90, 90]")
        if not np.isfinite(lon) or abs(lon) > 360:
            raise InputError(f"longitude {self.longitude!r} out of range; give degrees east")
        if not np.isfinite(alt) or not -1e4 < alt < 1e7:
            raise InputError(f"altitude {self.altitude!r} out of range; give metres")
        object.__setattr__(self, "latitude", lat)
        object.__setattr__(self, "longitude", (lon + 180.0) % 360.0 - 180.0)
        object.__setattr__(self, "altitude", alt)

    @classmethod
    def coerce(cls, value, what: str = "site") -> Site:
        """A `Site` from a Site, a (lat, lon[, alt]) sequence or a mapping with
        ``latitude``, ``longitude`` [, ``altitude``] keys."""
        if isinstance(value, Site):
            return value
        if isinstance(value, dict):
            missing = [k for k in ("latitude", "longitude") if k not in value]
            if missing:
                raise InputError(f"{what}: missing {', '.join(missing)}")
            try:
                return cls(
                    float(value["latitude"]),
                    float(value["longitude"]),
                    float(value.get("altitude", 0.0)),
                )
            except (TypeError, ValueError):
                raise InputError(f"{what}: latitude/longitude/altitude must be numbers") from None
        try:
            parts = [float(x) for x in value]
        except (TypeError, ValueError):
            raise InputError(f"{what}: expected (latitude, longitude[, altitude])") from None
        if len(parts) not in (2, 3):
            raise InputError(f"{what}: expected (latitude, longitude[, altitude])")
        return cls(*parts)

    def as_tuple(self) -> tuple[float, float, float]:
        """(latitude [deg], longitude [deg], altitude [m])."""
        return (self.latitude, self.longitude, self.altitude)

    def __iter__(self):
        """Unpack as ``lat, lon, alt = site``."""
        return iter(self.as_tuple())


@dataclass(frozen=True)
class LookAt:
    """Direction and distance from an observer to a target."""

    azimuth_deg: float
    """Azimuth of the geodesic at the observer [deg], clockwise from true north, [0, 360)."""
    elevation_deg: float
    """Elevation of the line of sight above the observer's horizon [deg]
    (Earth's curvature included; refraction as requested)."""
    geometric_elevation_deg: float
    """Elevation of the straight chord, without refraction [deg]."""
    slant_distance_m: float
    """Straight-line distance [m]."""
    surface_distance_m: float
    """Distance along the ellipsoid (geodesic) [m]."""
    back_azimuth_deg: float
    """Azimuth at the target looking back toward the observer [deg]."""
    enu: np.ndarray
    """(3,) target minus observer in the observer's ENU frame [m]."""


def geodetic_to_ecef(latitude, longitude, altitude=0.0) -> np.ndarray:
    """Earth-centred, Earth-fixed coordinates (WGS84) [m], shape (..., 3)."""
    lat = np.radians(np.asarray(latitude, dtype=np.float64))
    lon = np.radians(np.asarray(longitude, dtype=np.float64))
    h = np.asarray(altitude, dtype=np.float64)
    sin_lat = np.sin(lat)
    prime_vertical = _A / np.sqrt(1.0 - _E2 * sin_lat**2)
    x = (prime_vertical + h) * np.cos(lat) * np.cos(lon)
    y = (prime_vertical + h) * np.cos(lat) * np.sin(lon)
    z = (prime_vertical * (1.0 - _E2) + h) * sin_lat
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def enu_rotation(latitude, longitude) -> np.ndarray:
    """(3, 3) rotation taking ECEF vectors to the local ENU frame at a point."""
    lat, lon = np.radians(float(latitude)), np.radians(float(longitude))
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    return np.array(
        [
            [-so, co, 0.0],
            [-sl * co, -sl * so, cl],
            [cl * co, cl * so, sl],
        ]
    )


def enu_offset(observer, target) -> np.ndarray:
    """Target minus observer in the observer's ENU frame [m], shape (3,)."""
    obs = Site.coerce(observer, "observer")
    tgt = Site.coerce(target, "target")
    d = geodetic_to_ecef(*tgt.as_tuple()) - geodetic_to_ecef(*obs.as_tuple())
    return enu_rotation(obs.latitude, obs.longitude) @ d


def geodesic_distance(observer, target) -> float:
    """Distance along the WGS84 ellipsoid between two sites [m] (altitudes ignored)."""
    obs = Site.coerce(observer, "observer")
    tgt = Site.coerce(target, "target")
    return float(
        Geodesic.WGS84.Inverse(obs.latitude, obs.longitude, tgt.latitude, tgt.longitude)["s12"]
    )


def look_at(observer, target, *, refraction_coefficient: float = 0.0) -> LookAt:
    """Azimuth, elevation and distances from ``observer`` to ``target``.

    Parameters
    ----------
    observer, target : Site, (lat, lon[, alt]) or mapping
        Latitude [deg north], longitude [deg east], altitude [m].
    refraction_coefficient : float, default 0
        Terrestrial refraction coefficient k; 0 gives the geometric line of
        sight. The apparent elevation is the geometric one plus ``k s / (2R)``.

    Returns
    -------
    LookAt

    Raises
    ------
    InputError
        If observer and target coincide (no direction).

    Notes
    -----
    The azimuth is ``azi1`` of GeographicLib's inverse geodesic problem; the
    elevation is that of the chord in the observer's ENU frame, which contains
    the curvature drop (about s^2 / (2R): 7.8 m at 10 km). The azimuth of that
    chord (normal-section azimuth) differs from the geodesic azimuth by far less
    than 1e-4 deg below 100 km.
    """
    obs = Site.coerce(observer, "observer")
    tgt = Site.coerce(target, "target")
    enu = enu_offset(obs, tgt)
    slant = float(np.linalg.norm(enu))
    if slant < 1e-6:
        raise InputError("look_at: target coincides with the camera position; give another target")
    inverse = Geodesic.WGS84.Inverse(obs.latitude, obs.longitude, tgt.latitude, tgt.longitude)
    horizontal = float(np.hypot(enu[0], enu[1]))
    if inverse["s12"] < 1e-3:
        # Target straight above/below: the geodesic has no azimuth; use north.
        azimuth = 0.0
        back = 0.0
    else:
        azimuth = float(inverse["azi1"]) % 360.0
        back = (float(inverse["azi2"]) + 180.0) % 360.0
    geometric = float(np.degrees(np.arctan2(enu[2], horizontal)))
    lift = np.degrees(refraction_coefficient * inverse["s12"] / (2.0 * EARTH_MEAN_RADIUS_M))
    return LookAt(
        azimuth_deg=azimuth,
        elevation_deg=float(min(90.0, geometric + lift)),
        geometric_elevation_deg=geometric,
        slant_distance_m=slant,
        surface_distance_m=float(inverse["s12"]),
        back_azimuth_deg=back,
        enu=enu,
    )
