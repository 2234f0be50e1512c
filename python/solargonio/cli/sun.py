"""``solargonio sun``: the sun's azimuth and elevation over one day at a site.

Calls `solargonio.sun.sun_position` and `solargonio.sun.sun_events`; holds no
algorithm of its own.
"""

from __future__ import annotations

import datetime as dt
import json
import re

import numpy as np

from solargonio.errors import InputError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "sun",
        help="table of the sun's azimuth and elevation over a day (NREL SPA)",
        description=(
            "Print the topocentric sun azimuth (degrees clockwise from true north) and "
            "elevation (degrees above the horizon, refraction included unless "
            "--no-refraction) every --every over the local day --date, with sunrise, "
            "solar noon and sunset. Rows with the sun below the horizon are left out "
            "unless --all."
        ),
    )
    p.add_argument("--lat", type=float, required=True, help="latitude [deg north]")
    p.add_argument("--lon", type=float, required=True, help="longitude [deg east]")
    p.add_argument("--alt", type=float, default=0.0, help="altitude [m] (default 0)")
    p.add_argument("--date", required=True, help="local date, YYYY-MM-DD")
    p.add_argument("--every", default="15m", help="step: e.g. 15m, 1h, 30s, 2.5m (default 15m)")
    p.add_argument(
        "--tz",
        default="UTC",
        help="time zone of the day and the table: IANA name (America/New_York) or +HH:MM "
        "(write --tz=-04:00 for negative offsets) "
        "(default UTC)",
    )
    p.add_argument("--pressure", type=float, default=None, help="air pressure [Pa] for refraction")
    p.add_argument("--temperature", type=float, default=12.0, help="air temperature [C]")
    p.add_argument("--no-refraction", action="store_true", help="geometric elevation")
    p.add_argument("--all", action="store_true", help="also list times with the sun down")
    p.add_argument("--json", action="store_true", help="print JSON on stdout")
    p.set_defaults(func=run)


def parse_step(text: str) -> dt.timedelta:
    """'15m' / '1h' / '30s' / '2.5m' / '90' (minutes) -> timedelta; InputError otherwise."""
    match = re.fullmatch(r"\s*(\d+(?:\.\d*)?|\.\d+)\s*([smh]?)\s*", str(text).lower())
    if not match:
        raise InputError(f"--every {text!r} not understood; write e.g. 15m, 1h or 30s")
    value = float(match.group(1))
    seconds = value * {"s": 1, "m": 60, "": 60, "h": 3600}[match.group(2)]
    if not 1 <= seconds <= 86400:
        raise InputError(f"--every {text!r} must be between 1 s and 24 h")
    return dt.timedelta(seconds=seconds)


def _iso(t: dt.datetime | None) -> str | None:
    return None if t is None else t.isoformat(timespec="seconds")


def run(args) -> int:
    from solargonio.sun import parse_utc_offset, sun_events, sun_position

    tz = parse_utc_offset(args.tz)
    try:
        day = dt.date.fromisoformat(args.date.strip())
    except ValueError:
        raise InputError(f"--date {args.date!r} is not YYYY-MM-DD") from None
    step = parse_step(args.every)
    start = dt.datetime.combine(day, dt.time(0, 0), tzinfo=tz)
    # Step in UTC so that a DST change inside the day neither skips nor repeats times.
    start_utc = start.astimezone(dt.timezone.utc)
    end_utc = dt.datetime.combine(day + dt.timedelta(days=1), dt.time(0, 0), tzinfo=tz)
    end_utc = end_utc.astimezone(dt.timezone.utc)
    n = int((end_utc - start_utc) / step)
    times_utc = [start_utc + i * step for i in range(n + 1) if start_utc + i * step < end_utc]
    pos = sun_position(
        times_utc, args.lat, args.lon, args.alt,
        pressure=args.pressure, temperature=args.temperature,
        refraction=not args.no_refraction,
    )  # fmt: skip
    events = sun_events(day, args.lat, args.lon, tz)
    rows = []
    for i, t in enumerate(times_utc):
        up = bool(pos.elevation_deg[i] >= 0)
        if not (up or args.all):
            continue
        rows.append(
            {
                "time": _iso(t.astimezone(tz)),
                "utc": t.strftime("%Y-%m-%dT%H:%M:%SZ"),
                "azimuth_deg": round(float(pos.azimuth_deg[i]), 4),
                "elevation_deg": round(float(pos.elevation_deg[i]), 4),
                "below_horizon": not up,
            }
        )
    summary = {
        "site": {"latitude": args.lat, "longitude": args.lon, "altitude": args.alt},
        "date": day.isoformat(),
        "tz": str(args.tz),
        "every_s": step.total_seconds(),
        "refraction": not args.no_refraction,
        "sunrise": _iso(events.sunrise),
        "transit": _iso(events.transit),
        "sunset": _iso(events.sunset),
        "polar": events.polar,
        "max_elevation_deg": round(float(np.max(pos.elevation_deg)), 4),
        "declination_deg": round(float(np.mean(pos.declination_deg)), 4),
        "rows": rows,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(
        f"sun at {format_site(args.lat, args.lon, args.alt)} on {day} ({args.tz}); "
        f"declination {summary['declination_deg']:.2f} deg"
    )
    if events.polar:
        print(f"polar {events.polar}: no sunrise or sunset; solar noon {_clock(events.transit)}")
    else:
        print(
            f"sunrise {_clock(events.sunrise)}  solar noon {_clock(events.transit)}  "
            f"sunset {_clock(events.sunset)}  (max elevation {summary['max_elevation_deg']:.2f} deg)"
        )
    if not rows:
        print("the sun stays below the horizon all day (use --all to list it)")
        return 0
    print(f"{'local time':<26} {'UTC':<21} {'azimuth':>9} {'elevation':>10}")
    for row in rows:
        mark = "  (below horizon)" if row["below_horizon"] else ""
        print(
            f"{row['time']:<26} {row['utc']:<21} {row['azimuth_deg']:>9.3f} "
            f"{row['elevation_deg']:>10.3f}{mark}"
        )
    return 0


def format_site(lat: float, lon: float, alt: float) -> str:
    """'40.4400 N, 79.9900 W, 250 m'."""
    return (
        f"{abs(lat):.4f} {'N' if lat >= 0 else 'S'}, {abs(lon):.4f} {'E' if lon >= 0 else 'W'}, "
        f"{alt:g} m"
    )


def _clock(t: dt.datetime | None) -> str:
    return "-" if t is None else t.strftime("%H:%M:%S")
