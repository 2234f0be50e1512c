"""The capture loops: outdoor timelapse slots and indoor rig angles.

Both share one fault policy (`FaultPolicy`): every camera call runs under the
watchdog; a failed or hung call is logged, the camera is closed and reopened,
and the call is retried with exponential backoff while the slot is still
worth taking; a frame that could not be taken is recorded in missed.csv, never
silently dropped. A full disk stops the run cleanly (`DiskFullError`). A stop
request (SIGINT/SIGTERM sets ``stop``) lets the frame in flight finish and ends
the loop before the next one.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime

from solargonio.capture.cameras import CameraBackend
from solargonio.capture.clock import Clock
from solargonio.capture.schedule import OutdoorPlan
from solargonio.capture.store import CaptureFolder, DiskFullError, FrameRecord, is_disk_full
from solargonio.capture.watchdog import CallTimeout, call_with_timeout

log = logging.getLogger("solargonio.capture")


@dataclass
class FaultPolicy:
    """How hard to try for one frame."""

    timeout_s: float = 60.0
    """Watchdog limit for one camera (or rig) call [s]."""
    retries: int = 3
    """Attempts per frame after the first."""
    backoff_s: float = 2.0
    """First wait between attempts [s]; doubles each time."""
    max_backoff_s: float = 60.0


@dataclass
class CaptureSummary:
    """What a run did."""

    taken: int = 0
    missed: int = 0
    skipped_done: int = 0
    """Slots or angles already recorded by an earlier run (resume)."""
    stopped: str | None = None
    """Why the run ended early: "signal", "disk full", or None when it completed."""
    faults: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "taken": self.taken,
            "missed": self.missed,
            "already_recorded": self.skipped_done,
            "stopped": self.stopped,
            "faults": len(self.faults),
        }


class CameraSession:
    """A camera that reconnects itself: opened lazily, dropped after a fault."""

    def __init__(
        self,
        factory: Callable[[], CameraBackend],
        policy: FaultPolicy,
        clock: Clock,
        summary: CaptureSummary,
    ):
        self.factory = factory
        self.policy = policy
        self.clock = clock
        self.summary = summary
        self.camera: CameraBackend | None = None

    def _fault(self, message: str) -> None:
        log.warning(message)
        self.summary.faults.append(message)

    def drop(self) -> None:
        """Forget the camera after a fault; close it under the watchdog (it may hang too)."""
        camera, self.camera = self.camera, None
        if camera is None:
            return
        try:
            call_with_timeout(camera.close, min(self.policy.timeout_s, 15.0), "camera close")
        except Exception as err:  # closing a broken camera may fail; reconnecting is what matters
            log.info("closing the camera after a fault failed too: %s", err)

    def ensure_open(self) -> CameraBackend:
        if self.camera is None:
            camera = self.factory()
            call_with_timeout(camera.open, self.policy.timeout_s, "camera open")
            self.camera = camera
            log.info("camera connected (%s)", camera.name)
        return self.camera

    def take(
        self,
        folder: CaptureFolder,
        record: Callable[[datetime, float | None], FrameRecord],
        deadline_mono: float | None,
        stop: threading.Event,
        label: str,
    ) -> tuple[bool, str]:
        """Try to take one frame; returns (taken, reason if not)."""
        wait = self.policy.backoff_s
        reason = "not attempted"
        for attempt in range(self.policy.retries + 1):
            index = folder.next_index()
            tmp = None
            try:
                camera = self.ensure_open()
                tmp = folder.temp_path(index, camera.suffix)
                when = self.clock.now()
                info = call_with_timeout(
                    lambda cam=camera, path=tmp, t=when: cam.capture(path, t),
                    self.policy.timeout_s,
                    "camera capture",
                )
                folder.commit_frame(tmp, index, record(when, info.exposure_s))
                return True, ""
            except DiskFullError:
                raise
            except CallTimeout as err:
                reason = f"camera hung: {err}"
                self._fault(f"{label}: attempt {attempt + 1}: {reason}; reconnecting")
                self.drop()
            except OSError as err:
                if is_disk_full(err):
                    raise DiskFullError(err.errno, f"disk full while capturing {label}") from err
                reason = f"{type(err).__name__}: {err}"
                self._fault(f"{label}: attempt {attempt + 1}: {reason}; reconnecting")
                self.drop()
            except Exception as err:  # any backend failure is retried; the reason is kept
                reason = f"{type(err).__name__}: {err}"
                self._fault(f"{label}: attempt {attempt + 1}: {reason}; reconnecting")
                self.drop()
            finally:
                if tmp is not None and tmp.exists():
                    tmp.unlink()
            if attempt == self.policy.retries or stop.is_set():
                break
            if deadline_mono is not None and self.clock.monotonic() + wait > deadline_mono:
                reason += " (no time left in this slot for another attempt)"
                break
            self.clock.sleep(wait, stop)
            wait = min(wait * 2, self.policy.max_backoff_s)
        return False, reason


def run_outdoor_capture(
    plan: OutdoorPlan,
    folder: CaptureFolder,
    camera_factory: Callable[[], CameraBackend],
    clock: Clock,
    stop: threading.Event,
    policy: FaultPolicy | None = None,
    on_frame: Callable[[int, int], None] | None = None,
    max_sleep_s: float = 30.0,
) -> CaptureSummary:
    """Shoot the plan's slots into ``folder``; resumes after its last recorded slot.

    Waits are cut into pieces of at most ``max_sleep_s`` and the wall clock is
    read again after each, so a clock step (NTP, a user) moves the wait with
    it; slots are taken in increasing order only, so a backward step never
    repeats one. A slot reached more than half a period late is recorded as
    missed.
    """
    policy = policy or FaultPolicy()
    summary = CaptureSummary()
    session = CameraSession(camera_factory, policy, clock, summary)
    half_period = plan.period.total_seconds() / 2
    last_recorded = folder.last_slot
    try:
        for number, slot in enumerate(plan.slots):
            if last_recorded is not None and slot <= last_recorded:
                summary.skipped_done += 1
                continue
            if stop.is_set():
                summary.stopped = "signal"
                break
            while not stop.is_set():
                wait = (slot - clock.now()).total_seconds()
                if wait <= 0:
                    break
                chunk = wait if clock.is_virtual else min(wait, max_sleep_s)
                if wait > 600:
                    log.info("sleeping until %s (%.1f h)", slot.isoformat(), wait / 3600)
                clock.sleep(chunk, stop)
            if stop.is_set():
                summary.stopped = "signal"
                break
            late = (clock.now() - slot).total_seconds()
            label = f"slot {slot.isoformat()}"
            if late > half_period:
                folder.record_missed(slot, f"late by {late:.0f} s, more than half the period")
                summary.missed += 1
                log.warning("%s: missed (late by %.0f s)", label, late)
                continue
            deadline = clock.monotonic() + (half_period - late)
            ok, reason = session.take(
                folder,
                lambda when, exp: FrameRecord(file="", time=when, exposure_s=exp),
                deadline,
                stop,
                label,
            )
            if ok:
                summary.taken += 1
            else:
                folder.record_missed(slot, reason)
                summary.missed += 1
                log.error("%s: missed: %s", label, reason)
            if on_frame is not None:
                on_frame(number + 1, len(plan.slots))
    except DiskFullError as err:
        summary.stopped = "disk full"
        log.error(
            "%s; stopping. Free some space and run the same command again to resume.", err.strerror
        )
    finally:
        session.drop()
    if stop.is_set() and summary.stopped is None:
        summary.stopped = "signal"
    return summary


def run_rig_capture(
    angles_deg: list[float],
    folder: CaptureFolder,
    camera_factory: Callable[[], CameraBackend],
    rig,
    clock: Clock,
    stop: threading.Event,
    policy: FaultPolicy | None = None,
    settle_s: float = 0.5,
    tolerance_deg: float = 0.2,
    on_frame: Callable[[int, int], None] | None = None,
) -> CaptureSummary:
    """Step the light through ``angles_deg``, wait for it to settle, capture each.

    Resumes after the angles already in frames.csv (matched in order). The
    ``light_deg`` column holds the angle the rig reported after settling.
    """
    from solargonio.capture.rig import RigError

    policy = policy or FaultPolicy()
    summary = CaptureSummary()
    session = CameraSession(camera_factory, policy, clock, summary)
    done = len(folder.records) + len(folder.missed)
    try:
        call_with_timeout(rig.connect, policy.timeout_s, "rig connect")
        for number, angle in enumerate(angles_deg):
            if number < done:
                summary.skipped_done += 1
                continue
            if stop.is_set():
                summary.stopped = "signal"
                break
            label = f"light {angle:g} deg"
            try:
                position = call_with_timeout(
                    lambda a=angle: rig.move_and_settle(
                        a, clock, tolerance_deg, settle_s, policy.timeout_s
                    ),
                    policy.timeout_s * 2,
                    "rig move",
                )
            except (RigError, CallTimeout) as err:
                folder.record_missed(clock.now(), f"{label}: rig: {err}")
                summary.missed += 1
                summary.faults.append(f"{label}: rig: {err}")
                log.error("%s: rig fault: %s", label, err)
                continue
            ok, reason = session.take(
                folder,
                lambda when, exp, pos=position: FrameRecord(
                    file="", time=when, exposure_s=exp, light_deg=pos
                ),
                None,
                stop,
                label,
            )
            if ok:
                summary.taken += 1
            else:
                folder.record_missed(clock.now(), f"{label}: {reason}")
                summary.missed += 1
            if on_frame is not None:
                on_frame(number + 1, len(angles_deg))
    except DiskFullError as err:
        summary.stopped = "disk full"
        log.error(
            "%s; stopping. Free some space and run the same command again to resume.", err.strerror
        )
    finally:
        session.drop()
        try:
            rig.close()
        except Exception as err:  # best effort on the way out
            log.info("rig close failed: %s", err)
    return summary
