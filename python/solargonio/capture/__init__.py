"""Acquisition: timed outdoor capture under the sun and indoor rig control.

Capture writes exactly the folders the pipelines read: `solargonio run` and
`solargonio inspect` for outdoor timelapses (frames/, frames.csv, scene.toml),
`solargonio indoor` for the rig (frames/, frames.csv with ``light_deg``,
rig.toml). It never loses a frame: see `solargonio.capture.store` (atomic,
resumable folder) and `solargonio.capture.runner` (watchdog, retries,
missed-slot records, clean stops).

Entry points: `capture_outdoor` and `capture_rig`.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import tomli_w

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from solargonio.capture.cameras import CameraBackend, CommandCamera, GPhoto2Camera, OpenCVCamera
from solargonio.capture.clock import Clock, SystemClock, VirtualClock
from solargonio.capture.rig import RigDriver, SerialRig, SimulatedRig
from solargonio.capture.runner import (
    CaptureSummary,
    FaultPolicy,
    run_outdoor_capture,
    run_rig_capture,
)
from solargonio.capture.schedule import OutdoorPlan, parse_duration, parse_time, plan_outdoor
from solargonio.capture.store import CaptureFolder
from solargonio.errors import InputError

__all__ = [
    "CameraBackend",
    "CameraGeometry",
    "CaptureSummary",
    "Clock",
    "CommandCamera",
    "FaultPolicy",
    "GPhoto2Camera",
    "OpenCVCamera",
    "OutdoorPlan",
    "RigDriver",
    "SerialRig",
    "SimulatedRig",
    "SystemClock",
    "VirtualClock",
    "capture_outdoor",
    "capture_rig",
    "load_rig_angles",
    "parse_duration",
    "parse_time",
    "plan_outdoor",
]

log = logging.getLogger("solargonio.capture")


@dataclass
class CameraGeometry:
    """The camera's pose and optics as scene.toml records them (issue 3 contract)."""

    azimuth_deg: float = 180.0
    """Optical axis, clockwise from true north [degrees]."""
    elevation_deg: float = 0.0
    """Optical axis above the horizon [degrees]."""
    roll_deg: float = 0.0
    fov_deg: float | None = 40.0
    """Horizontal field of view [degrees]; None with ``orthographic``."""
    orthographic: bool = False

    def as_toml(self) -> dict:
        table: dict = {
            "azimuth_deg": self.azimuth_deg,
            "elevation_deg": self.elevation_deg,
            "roll_deg": self.roll_deg,
        }
        if self.orthographic:
            table["orthographic"] = True
        elif self.fov_deg is not None:
            table["fov_deg"] = self.fov_deg
        return table


def _setup_log(folder: Path) -> logging.Handler:
    handler = logging.FileHandler(folder / "capture.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    return handler


def _check_same(existing: dict, new: dict, path: Path, table: str) -> None:
    old = existing.get(table)
    if old is not None and old != new:
        raise InputError(
            f"{path}: [{table}] differs from this run's ({old} vs {new}); resume with the same settings or use another --out"
        )


def capture_outdoor(
    out: str | Path,
    site: tuple[float, float, float],
    camera_factory,
    camera_geometry: CameraGeometry,
    every: str = "15m",
    start: datetime | None = None,
    end: datetime | None = None,
    days: float | None = None,
    min_sun_elevation_deg: float = 5.0,
    clock: Clock | None = None,
    stop: threading.Event | None = None,
    policy: FaultPolicy | None = None,
    color: str = "srgb",
    on_plan=None,
    on_frame=None,
) -> tuple[OutdoorPlan, CaptureSummary]:
    """Plan and shoot an outdoor timelapse into ``out`` (resuming if it exists).

    Parameters
    ----------
    out : path
        The timelapse folder (frames/, frames.csv, missed.csv, scene.toml, capture.log).
    site : (latitude [deg], longitude [deg], altitude [m])
    camera_factory : callable
        Returns a new, unopened `CameraBackend` (called again to reconnect).
    camera_geometry : CameraGeometry
        Written to scene.toml for the pipeline.
    every : str
        Period, e.g. "15m".
    start, end : datetime, optional
        Timezone-aware span; ``start`` defaults to the clock's now, ``end`` to
        ``start + days`` (default one day).
    min_sun_elevation_deg : float
        Capture only while the sun is at least this high [degrees].
    clock : Clock
        `SystemClock` by default; a `VirtualClock` for ``--simulate`` and tests.
    stop : threading.Event
        Set it (e.g. from a signal handler) to finish the frame in flight and stop.
    color : str
        The frames' encoding for scene.toml [input] ("srgb" for 8-bit cameras, "linear" for EXR).
    """
    from datetime import timedelta

    clock = clock or SystemClock()
    stop = stop or threading.Event()
    lat, lon, alt = site
    if not (-90 <= lat <= 90) or not (-180 <= lon <= 360):
        raise InputError(f"--site: latitude {lat} or longitude {lon} out of range")
    period = parse_duration(every)
    start = start or clock.now()
    if end is None:
        end = start + timedelta(days=days if days is not None else 1.0)
    plan = plan_outdoor(site, period, start, end, min_sun_elevation_deg)
    if on_plan is not None:
        on_plan(plan)
    if not plan.slots:
        raise InputError(
            f"capture: the sun never rises above {min_sun_elevation_deg:g} deg between {plan.start.isoformat()} and {plan.end.isoformat()} at this site"
        )

    root = Path(out)
    scene_path = root / "scene.toml"
    scene = {
        "site": {"latitude": float(lat), "longitude": float(lon), "altitude": float(alt)},
        "camera": camera_geometry.as_toml(),
        "input": {"color": color},
    }
    if scene_path.exists():
        try:
            existing = tomllib.loads(scene_path.read_text())
        except tomllib.TOMLDecodeError as err:
            raise InputError(
                f"{scene_path}: not valid TOML ({err}); fix it or use another --out"
            ) from err
        _check_same(existing, scene["site"], scene_path, "site")
    folder = CaptureFolder(root)
    folder.open()
    handler = _setup_log(root)
    try:
        probe = camera_factory()
        scene["capture"] = {k: v for k, v in probe.settings().items() if v is not None}
        scene["capture"]["every_s"] = period.total_seconds()
        scene["capture"]["min_sun_elevation_deg"] = float(min_sun_elevation_deg)
        folder.write_text("scene.toml", tomli_w.dumps(scene))
        log.info("start: %s", plan.summary().replace("\n", "; "))
        summary = run_outdoor_capture(
            plan, folder, camera_factory, clock, stop, policy, on_frame=on_frame
        )
        log.info("end: %s", summary.as_dict())
    finally:
        log.removeHandler(handler)
        handler.close()
    return plan, summary


def load_rig_angles(path: str | Path) -> tuple[list[float], dict]:
    """Light angles [deg] to visit, and the rig.toml tables, from a rig description.

    The file is the indoor rig.toml (validated by `solargonio.rig.parse_rig`),
    where ``[light]`` gives ``angles_deg = [...]``, or ``start_deg`` and
    ``step_deg`` plus, for capture only, ``count`` (the indoor reader takes
    the count from the frames; capture removes it from the rig.toml it writes).
    """
    from solargonio.rig import parse_rig

    path = Path(path)
    try:
        text = path.read_text()
        data = tomllib.loads(text)
    except FileNotFoundError as err:
        raise InputError(f"--rig {path}: file not found") from err
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{path}: malformed TOML ({err}); fix the syntax") from err
    light = data.get("light")
    count = None
    if isinstance(light, dict) and "count" in light:
        count = light.pop("count")
        if not isinstance(count, int) or isinstance(count, bool) or count < 1:
            raise InputError(f"{path}: [light] count must be a positive integer")
    if (
        isinstance(light, dict)
        and "angles_deg" not in light
        and "start_deg" in light
        and count is None
    ):
        raise InputError(
            f"{path}: [light] start_deg + step_deg needs count = N (the number of frames to capture)"
        )
    rig = parse_rig(tomli_w.dumps(data), path=path, n_frames=count)
    return [float(a) for a in rig.angles_deg], data


def capture_rig(
    out: str | Path,
    rig_file: str | Path,
    camera_factory,
    rig: RigDriver,
    clock: Clock | None = None,
    stop: threading.Event | None = None,
    policy: FaultPolicy | None = None,
    settle_s: float = 0.5,
    tolerance_deg: float = 0.2,
    color: str = "srgb",
    on_frame=None,
) -> tuple[list[float], CaptureSummary]:
    """Step the rig's light through rig.toml's angles and capture the indoor folder.

    Writes ``out``/frames/, frames.csv (``file,time,exposure_s,light_deg`` with the
    angle the rig reported after settling), missed.csv, capture.log and a
    rig.toml whose [light] keeps the illuminant but takes the angles from the
    ``light_deg`` column (so missed frames cannot shift them).
    """
    clock = clock or SystemClock()
    stop = stop or threading.Event()
    angles, data = load_rig_angles(rig_file)
    out_rig = {k: v for k, v in data.items() if k != "light"}
    out_rig["light"] = {
        k: v for k, v in data["light"].items() if k not in ("angles_deg", "start_deg", "step_deg")
    }
    out_rig.setdefault("input", {"color": color})
    root = Path(out)
    folder = CaptureFolder(root, extra_columns=("light_deg",))
    folder.open()
    handler = _setup_log(root)
    try:
        folder.write_text("rig.toml", tomli_w.dumps(out_rig))
        summary = run_rig_capture(
            angles,
            folder,
            camera_factory,
            rig,
            clock,
            stop,
            policy,
            settle_s,
            tolerance_deg,
            on_frame=on_frame,
        )
        log.info("end: %s", summary.as_dict())
    finally:
        log.removeHandler(handler)
        handler.close()
    return angles, summary
