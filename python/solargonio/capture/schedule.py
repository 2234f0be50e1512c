"""The outdoor capture plan: fixed wall-clock slots while the sun is high enough.

Slots are instants in UTC on a fixed grid (multiples of the period since the
Unix epoch, so ``--every 15m`` shoots on the quarter hours). Because the grid is
in UTC, daylight-saving changes cannot shift or repeat a slot; because each
slot is a fixed instant, a slow capture never shifts the later ones. The plan
is computed from the sun ephemeris before capture starts.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

import numpy as np

from solargonio.errors import InputError

_DURATION = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*(s|sec|m|min|h|hr|d)?\s*$", re.IGNORECASE)
_UNIT_S = {"s": 1, "sec": 1, "m": 60, "min": 60, "h": 3600, "hr": 3600, "d": 86400}


def parse_duration(text: str, what: str = "--every") -> timedelta:
    """Parse ``"15m"``, ``"30s"``, ``"1h"``, ``"2d"`` (a bare number is seconds)."""
    match = _DURATION.match(str(text))
    if not match:
        raise InputError(f"{what}: cannot read {text!r} as a duration; use e.g. 30s, 15m, 1h")
    value = float(match.group(1)) * _UNIT_S[(match.group(2) or "s").lower()]
    if value <= 0:
        raise InputError(f"{what}: the duration must be positive, got {text!r}")
    return timedelta(seconds=value)


def parse_time(text: str, what: str) -> datetime:
    """Parse an ISO 8601 time with an offset (naive times are refused)."""
    try:
        value = datetime.fromisoformat(text)
    except ValueError as err:
        raise InputError(
            f"{what}: cannot read {text!r} as ISO 8601, e.g. 2026-06-21T05:00:00+02:00"
        ) from err
    if value.tzinfo is None:
        raise InputError(f"{what}: {text!r} has no UTC offset; add one, e.g. {text}+00:00")
    return value.astimezone(timezone.utc)


def sun_elevation_deg(times: list[datetime], site: tuple[float, float, float]) -> np.ndarray:
    """Apparent (refracted) sun elevation [degrees] at ``times`` for ``site`` = (lat, lon, alt)."""
    from solargonio.sun import sun_position

    if not times:
        return np.zeros(0)
    latitude, longitude, altitude = site
    return np.asarray(sun_position(times, latitude, longitude, altitude).elevation_deg, dtype=float)


@dataclass
class OutdoorPlan:
    """Slots to shoot, and what was left out."""

    slots: list[datetime]
    """Instants (UTC) at which to take a frame, increasing."""
    elevation_deg: np.ndarray
    """Sun elevation at each slot [degrees]."""
    period: timedelta
    start: datetime
    end: datetime
    min_sun_elevation_deg: float
    night_slots: int
    """Slots on the grid left out because the sun was below the minimum elevation."""
    nights: list[tuple[datetime, datetime]]
    """Spans (first, last skipped slot) during which capture sleeps."""

    def summary(self) -> str:
        """A few lines for the terminal."""
        lines = [
            f"capture plan: {len(self.slots)} frames every {_fmt_td(self.period)} from {self.start.isoformat()} to {self.end.isoformat()}"
        ]
        if self.slots:
            lines.append(
                f"  first {self.slots[0].isoformat()} (sun {self.elevation_deg[0]:.1f} deg), last {self.slots[-1].isoformat()} (sun {self.elevation_deg[-1]:.1f} deg)"
            )
        hours = self.night_slots * self.period.total_seconds() / 3600
        lines.append(
            f"  {self.night_slots} slots skipped with the sun below {self.min_sun_elevation_deg:g} deg ({hours:.1f} h, {len(self.nights)} span(s))"
        )
        return "\n".join(lines)

    def as_dict(self) -> dict:
        return {
            "frames": len(self.slots),
            "period_s": self.period.total_seconds(),
            "start": self.start.isoformat(),
            "end": self.end.isoformat(),
            "first": self.slots[0].isoformat() if self.slots else None,
            "last": self.slots[-1].isoformat() if self.slots else None,
            "night_slots_skipped": self.night_slots,
            "min_sun_elevation_deg": self.min_sun_elevation_deg,
        }


def _fmt_td(td: timedelta) -> str:
    s = td.total_seconds()
    for unit, size in (("h", 3600), ("m", 60)):
        if s >= size and s % size == 0:
            return f"{int(s // size)}{unit}"
    return f"{s:g}s"


def plan_outdoor(
    site: tuple[float, float, float],
    every: timedelta,
    start: datetime,
    end: datetime,
    min_sun_elevation_deg: float = 5.0,
) -> OutdoorPlan:
    """Plan the slots between ``start`` and ``end`` (inclusive) with the sun high enough.

    Parameters
    ----------
    site : (latitude [deg], longitude [deg], altitude [m])
    every : timedelta
        The period; slots are multiples of it since 1970-01-01T00:00Z.
    start, end : datetime
        Timezone-aware bounds.
    min_sun_elevation_deg : float
        Slots with the apparent sun elevation below this are skipped [degrees].
    """
    if start.tzinfo is None or end.tzinfo is None:
        raise InputError("capture: start and end times must carry a UTC offset")
    if end <= start:
        raise InputError(
            f"capture: --until ({end.isoformat()}) must be after --from ({start.isoformat()})"
        )
    period = every.total_seconds()
    epoch = datetime(1970, 1, 1, tzinfo=timezone.utc)
    first = math.ceil((start - epoch).total_seconds() / period - 1e-9)
    last = math.floor((end - epoch).total_seconds() / period + 1e-9)
    if last - first > 2_000_000:
        raise InputError(
            f"capture: {last - first + 1} slots requested; use a longer --every or a shorter span"
        )
    grid = [epoch + timedelta(seconds=k * period) for k in range(first, last + 1)]
    elevation = sun_elevation_deg(grid, site)
    keep = elevation >= min_sun_elevation_deg
    nights: list[tuple[datetime, datetime]] = []
    run_start = None
    for slot, kept in zip(grid, keep):
        if not kept and run_start is None:
            run_start = slot
        if kept and run_start is not None:
            nights.append((run_start, slot - every))
            run_start = None
    if run_start is not None:
        nights.append((run_start, grid[-1]))
    return OutdoorPlan(
        slots=[s for s, k in zip(grid, keep) if k],
        elevation_deg=elevation[keep],
        period=every,
        start=start.astimezone(timezone.utc),
        end=end.astimezone(timezone.utc),
        min_sun_elevation_deg=float(min_sun_elevation_deg),
        night_slots=int((~keep).sum()),
        nights=nights,
    )
