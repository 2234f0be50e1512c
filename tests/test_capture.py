"""Capture: schedule, durability, faults and resume, with an injected clock and fake cameras.

The clock is a VirtualClock, so a day of slots runs in milliseconds and the
frame times are exact; cameras are small fakes that write real PNG files and
fail, hang or slow down on request.
"""

from __future__ import annotations

import csv
import errno
import threading
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest
from solargonio.capture import (
    CameraBackend,
    CameraGeometry,
    FaultPolicy,
    VirtualClock,
    capture_outdoor,
    parse_duration,
    plan_outdoor,
)
from solargonio.capture.cameras import CaptureInfo, write_8bit_with_exif
from solargonio.errors import InputError

PITTSBURGH = (40.4406, -79.9959, 250.0)
UTC = timezone.utc


class FakeCamera(CameraBackend):
    """Writes a small PNG; behaviour per call decided by ``script(call_number, when)``.

    ``script`` may return None (succeed), raise, or return a number of seconds
    the capture "takes" on the virtual clock, or "hang" to block in real time.
    """

    name = "fake"
    suffix = ".png"
    instances = 0

    def __init__(self, clock, log, script=None, hang_s=1.0):
        FakeCamera.instances += 1
        self.clock = clock
        self.log = log
        self.script = script
        self.hang_s = hang_s

    def capture(self, path: Path, when: datetime) -> CaptureInfo:
        n = len(self.log)
        self.log.append(when)
        action = self.script(n, when) if self.script else None
        if action == "hang":
            time.sleep(self.hang_s)
        elif isinstance(action, int | float):
            self.clock.advance(action)
        rgb = np.full((4, 6, 3), n % 256, np.uint8)
        write_8bit_with_exif(path, rgb, when, PITTSBURGH, 0.002)
        return CaptureInfo(exposure_s=0.002)


def _rows(folder: Path, name="frames.csv"):
    with open(folder / name, newline="") as fh:
        return list(csv.DictReader(fh))


def _sun_elevation_pvlib(times, site):
    import pandas as pd
    import pvlib

    idx = pd.DatetimeIndex(times)
    return pvlib.solarposition.spa_python(idx, site[0], site[1], altitude=site[2])[
        "apparent_elevation"
    ].to_numpy()


def _run(
    folder,
    clock,
    script=None,
    start=None,
    end=None,
    every="15m",
    policy=None,
    stop=None,
    on_frame=None,
    log=None,
):
    log = [] if log is None else log
    start = start or clock.now()
    end = end or start + timedelta(days=1)
    plan, summary = capture_outdoor(
        folder,
        PITTSBURGH,
        lambda: FakeCamera(clock, log, script),
        CameraGeometry(azimuth_deg=200.0, elevation_deg=-5.0, fov_deg=50.0),
        every=every,
        start=start,
        end=end,
        clock=clock,
        stop=stop,
        policy=policy or FaultPolicy(timeout_s=5.0, retries=2, backoff_s=1.0),
        on_frame=on_frame,
    )
    return plan, summary, log


def test_parse_duration():
    assert parse_duration("15m") == timedelta(minutes=15)
    assert parse_duration("30s") == timedelta(seconds=30)
    assert parse_duration("1.5h") == timedelta(minutes=90)
    with pytest.raises(InputError, match="--every"):
        parse_duration("fast")
    with pytest.raises(InputError, match="positive"):
        parse_duration("0m")


def test_plan_matches_ephemeris_and_skips_night():
    start = datetime(2026, 6, 21, 0, 0, tzinfo=UTC)
    plan = plan_outdoor(PITTSBURGH, timedelta(minutes=15), start, start + timedelta(days=1), 5.0)
    grid = [start + timedelta(minutes=15 * k) for k in range(97)]
    el = _sun_elevation_pvlib(grid, PITTSBURGH)  # independent of solargonio.sun
    expected = [t for t, e in zip(grid, el) if e >= 5.0]
    assert plan.slots == expected
    assert all(t.minute % 15 == 0 and t.second == 0 for t in plan.slots)
    # Pittsburgh at the solstice: ~15 h of daylight, so ~9-10 h of night skipped.
    assert 50 <= len(plan.slots) <= 62
    assert 8.0 <= plan.night_slots * 0.25 <= 11.0
    assert len(plan.nights) >= 1


def test_plan_polar_night_has_no_slots_and_capture_refuses():
    start = datetime(2026, 12, 21, 0, 0, tzinfo=UTC)
    plan = plan_outdoor(
        (78.2, 15.6, 0.0), timedelta(minutes=30), start, start + timedelta(days=1), 5.0
    )
    assert plan.slots == []
    clock = VirtualClock(start)
    with pytest.raises(InputError, match="never rises"):
        capture_outdoor(
            "/nonexistent-not-created",
            (78.2, 15.6, 0.0),
            lambda: FakeCamera(clock, []),
            CameraGeometry(),
            start=start,
            clock=clock,
        )
    assert not Path("/nonexistent-not-created").exists()


def test_plan_across_dst_is_uniform_in_utc():
    # US DST starts 2026-03-08 02:00 local: local wall time jumps, UTC slots must not.
    from zoneinfo import ZoneInfo

    ny = ZoneInfo("America/New_York")
    start = datetime(2026, 3, 7, 12, 0, tzinfo=ny)
    plan = plan_outdoor(PITTSBURGH, timedelta(minutes=30), start, start + timedelta(days=3), -90.0)
    steps = {(b - a) for a, b in zip(plan.slots, plan.slots[1:])}
    assert steps == {timedelta(minutes=30)}
    # noon EST to noon EDT three days later is 71 hours, not 72: 142 periods, 143 slots
    assert len(set(plan.slots)) == len(plan.slots) == 71 * 2 + 1


def test_frames_at_planned_times_and_folder_contract(tmp_path):
    start = datetime(2026, 6, 21, 0, 0, tzinfo=UTC)
    clock = VirtualClock(start)
    plan, summary, log = _run(tmp_path / "tl", clock)
    assert summary.taken == len(plan.slots) and summary.missed == 0
    rows = _rows(tmp_path / "tl")
    assert [datetime.fromisoformat(r["time"]) for r in rows] == plan.slots
    assert [r["file"] for r in rows] == [f"frames/{k:06d}.png" for k in range(len(plan.slots))]
    for r in rows:
        assert (tmp_path / "tl" / r["file"]).stat().st_size > 0
        assert float(r["exposure_s"]) == pytest.approx(0.002)
    import tomllib

    scene = tomllib.loads((tmp_path / "tl" / "scene.toml").read_text())
    assert scene["site"] == {"latitude": 40.4406, "longitude": -79.9959, "altitude": 250.0}
    assert scene["camera"]["azimuth_deg"] == 200.0 and scene["camera"]["fov_deg"] == 50.0
    assert scene["input"]["color"] == "srgb"
    assert not list((tmp_path / "tl" / "frames").glob(".*"))


def test_exif_written_for_ingestion(tmp_path):
    import piexif

    clock = VirtualClock(datetime(2026, 6, 21, 0, 0, tzinfo=UTC))
    _run(tmp_path / "tl", clock, end=datetime(2026, 6, 21, 14, 0, tzinfo=UTC))
    rows = _rows(tmp_path / "tl")
    from PIL import Image

    exif = piexif.load(Image.open(tmp_path / "tl" / rows[0]["file"]).info["exif"])
    assert exif["Exif"][piexif.ExifIFD.DateTimeOriginal].decode() == datetime.fromisoformat(
        rows[0]["time"]
    ).strftime("%Y:%m:%d %H:%M:%S")
    assert exif["Exif"][piexif.ExifIFD.OffsetTimeOriginal] == b"+00:00"
    lat = exif["GPS"][piexif.GPSIFD.GPSLatitude]
    lat_deg = lat[0][0] / lat[0][1] + lat[1][0] / lat[1][1] / 60 + lat[2][0] / lat[2][1] / 3600
    assert lat_deg == pytest.approx(40.4406, abs=1e-5)
    assert exif["GPS"][piexif.GPSIFD.GPSLongitudeRef] == b"W"


def test_slow_capture_never_shifts_later_slots_and_late_slots_are_missed(tmp_path):
    start = datetime(2026, 6, 21, 0, 0, tzinfo=UTC)
    clock = VirtualClock(start)
    plan = plan_outdoor(PITTSBURGH, timedelta(minutes=15), start, start + timedelta(days=1), 5.0)
    slow_at = {5: 20 * 60, 20: 40 * 60}  # call number -> seconds the capture takes

    _, summary, log = _run(tmp_path / "tl", clock, script=lambda n, when: slow_at.get(n))
    taken = [datetime.fromisoformat(r["time"]) for r in _rows(tmp_path / "tl")]
    missed = [datetime.fromisoformat(r["slot"]) for r in _rows(tmp_path / "tl", "missed.csv")]
    # after the 20-minute capture the next slot is 5 min late (< half period): taken late, not shifted
    assert taken[6] == plan.slots[6] + timedelta(minutes=5)
    assert taken[7] == plan.slots[7]
    # after the 40-minute capture the next two slots are 25 and 10 min late: missed
    k = plan.slots.index(taken[20])
    assert missed == [plan.slots[k + 1], plan.slots[k + 2]]
    assert plan.slots[k + 3] in taken
    assert summary.taken + summary.missed == len(plan.slots)
    reasons = [r["reason"] for r in _rows(tmp_path / "tl", "missed.csv")]
    assert all("half the period" in r for r in reasons)


def test_camera_errors_retried_logged_and_missed_recorded(tmp_path):
    clock = VirtualClock(datetime(2026, 6, 21, 0, 0, tzinfo=UTC))

    def flaky(n, when):
        # every 4th call fails once; the 10th slot fails on every attempt
        if when.hour == 18 and when.minute == 0:
            raise RuntimeError("camera busy")
        if n % 4 == 1:
            raise RuntimeError("USB transfer error")
        return None

    FakeCamera.instances = 0
    plan, summary, _ = _run(tmp_path / "tl", clock, script=flaky)
    log_text = (tmp_path / "tl" / "capture.log").read_text()
    assert "USB transfer error" in log_text and "reconnecting" in log_text
    missed = _rows(tmp_path / "tl", "missed.csv")
    assert [datetime.fromisoformat(r["slot"]) for r in missed] == [
        datetime(2026, 6, 21, 18, 0, tzinfo=UTC)
    ]
    assert "camera busy" in missed[0]["reason"]
    assert summary.taken == len(plan.slots) - 1
    assert FakeCamera.instances > 2  # reconnected after faults (1 probe + reconnects)


def test_hung_camera_is_abandoned_and_reconnected(tmp_path):
    clock = VirtualClock(datetime(2026, 6, 21, 10, 0, tzinfo=UTC))
    FakeCamera.instances = 0
    plan, summary, _ = _run(
        tmp_path / "tl",
        clock,
        script=lambda n, when: "hang" if n == 2 else None,
        end=datetime(2026, 6, 21, 12, 0, tzinfo=UTC),
        policy=FaultPolicy(timeout_s=0.2, retries=1, backoff_s=1.0),
    )
    assert summary.taken == len(plan.slots) and summary.missed == 0
    assert "hung" in (tmp_path / "tl" / "capture.log").read_text()
    assert FakeCamera.instances >= 3  # probe, first session, reconnect after the hang


def test_wall_clock_steps_do_not_repeat_or_shift_slots(tmp_path):
    start = datetime(2026, 6, 21, 12, 0, tzinfo=UTC)
    clock = VirtualClock(start)

    def stepper(n, when):
        if n == 3:
            clock.step_wall(3600)  # NTP jumps forward an hour
        if n == 8:
            clock.step_wall(-1800)  # and back half an hour
        return None

    plan, summary, _ = _run(
        tmp_path / "tl", clock, script=stepper, start=start, end=start + timedelta(hours=5)
    )
    taken = [datetime.fromisoformat(r["time"]) for r in _rows(tmp_path / "tl")]
    missed = [datetime.fromisoformat(r["slot"]) for r in _rows(tmp_path / "tl", "missed.csv")]
    assert taken == sorted(taken) and len(set(taken)) == len(taken)
    # the forward step at 12:45 makes 13:00, 13:15, 13:30 late by more than half the period
    assert missed == [
        datetime(2026, 6, 21, h, m, tzinfo=UTC) for h, m in ((13, 0), (13, 15), (13, 30))
    ]
    assert set(missed).isdisjoint(taken)
    assert summary.taken + summary.missed == len(plan.slots)
    assert all(t in plan.slots for t in taken)


def test_stop_then_resume_without_duplicates(tmp_path):
    start = datetime(2026, 6, 21, 0, 0, tzinfo=UTC)
    clock = VirtualClock(start)
    stop = threading.Event()

    def after_frame(done, total):
        if done >= 12:
            stop.set()

    plan, first, _ = _run(tmp_path / "tl", clock, start=start, stop=stop, on_frame=after_frame)
    assert first.stopped == "signal"
    n_first = len(_rows(tmp_path / "tl"))
    assert 0 < n_first < len(plan.slots)
    # the process restarts later in the day: slots passed while it was down are missed
    clock.advance(3600)
    plan2, second, _ = _run(tmp_path / "tl", clock, start=start)
    rows = _rows(tmp_path / "tl")
    times = [datetime.fromisoformat(r["time"]) for r in rows]
    files = [r["file"] for r in rows]
    assert len(set(files)) == len(files) and len(set(times)) == len(times)
    assert second.skipped_done == n_first
    missed = [datetime.fromisoformat(r["slot"]) for r in _rows(tmp_path / "tl", "missed.csv")]
    assert len(rows) + len(missed) == len(plan.slots)
    assert sorted(p.name for p in (tmp_path / "tl" / "frames").iterdir()) == sorted(
        Path(f).name for f in files
    )


def test_disk_full_stops_cleanly(tmp_path):
    clock = VirtualClock(datetime(2026, 6, 21, 10, 0, tzinfo=UTC))

    def full(n, when):
        if n == 4:
            raise OSError(errno.ENOSPC, "No space left on device")
        return None

    plan, summary, _ = _run(tmp_path / "tl", clock, script=full)
    assert summary.stopped == "disk full"
    assert summary.taken == 4
    rows = _rows(tmp_path / "tl")
    assert len(rows) == 4 and all((tmp_path / "tl" / r["file"]).exists() for r in rows)
    assert not list((tmp_path / "tl" / "frames").glob(".*"))
    assert "disk full" in (tmp_path / "tl" / "capture.log").read_text()


def test_resume_refuses_another_site(tmp_path):
    clock = VirtualClock(datetime(2026, 6, 21, 10, 0, tzinfo=UTC))
    _run(tmp_path / "tl", clock, end=datetime(2026, 6, 21, 11, 0, tzinfo=UTC))
    with pytest.raises(InputError, match="scene.toml"):
        capture_outdoor(
            tmp_path / "tl",
            (10.0, 10.0, 0.0),
            lambda: FakeCamera(clock, []),
            CameraGeometry(),
            clock=clock,
        )
