"""Clocks for unattended capture: the real one and an injectable virtual one.

The capture loop never calls `time` or `datetime` directly: it asks a `Clock`.
`SystemClock` is the machine's clock; `VirtualClock` is a wall clock that only
advances when the loop sleeps or a camera call "takes time", so a whole day of
15-minute slots runs in seconds (``--simulate``) and tests can inject clock
steps (NTP corrections, DST has no effect since slots are in UTC).
"""

from __future__ import annotations

import threading
import time
from datetime import datetime, timedelta, timezone


class Clock:
    """What the capture loop needs of time.

    ``now()`` is the wall clock (timezone-aware, UTC), which decides the slots
    (the sun cares about wall time); ``monotonic()`` [s] never jumps and measures
    durations and timeouts; ``sleep(seconds, stop)`` returns early, with True,
    when ``stop`` is set.
    """

    def now(self) -> datetime:
        raise NotImplementedError

    def monotonic(self) -> float:
        raise NotImplementedError

    def sleep(self, seconds: float, stop: threading.Event | None = None) -> bool:
        raise NotImplementedError

    @property
    def is_virtual(self) -> bool:
        return False


class SystemClock(Clock):
    """The machine's clock."""

    def now(self) -> datetime:
        return datetime.now(timezone.utc)

    def monotonic(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float, stop: threading.Event | None = None) -> bool:
        seconds = max(0.0, float(seconds))
        if stop is None:
            time.sleep(seconds)
            return False
        return stop.wait(seconds)


class VirtualClock(Clock):
    """A wall clock that advances only when asked: sleeping returns at once.

    Parameters
    ----------
    start : datetime
        Initial wall time (timezone-aware).

    Notes
    -----
    `advance` moves both the wall and the monotonic clock (time passing);
    `step_wall` moves only the wall clock (an NTP step or a user setting the
    clock), which the capture loop must survive.
    """

    def __init__(self, start: datetime):
        if start.tzinfo is None:
            raise ValueError("VirtualClock start must be timezone-aware")
        self._wall = start.astimezone(timezone.utc)
        self._mono = 0.0
        self._lock = threading.Lock()

    @property
    def is_virtual(self) -> bool:
        return True

    def now(self) -> datetime:
        with self._lock:
            return self._wall

    def monotonic(self) -> float:
        with self._lock:
            return self._mono

    def advance(self, seconds: float) -> None:
        """Let ``seconds`` of time pass."""
        with self._lock:
            self._wall += timedelta(seconds=seconds)
            self._mono += seconds

    def step_wall(self, seconds: float) -> None:
        """Step the wall clock only (positive: forward)."""
        with self._lock:
            self._wall += timedelta(seconds=seconds)

    def sleep(self, seconds: float, stop: threading.Event | None = None) -> bool:
        if stop is not None and stop.is_set():
            return True
        self.advance(max(0.0, float(seconds)))
        return bool(stop is not None and stop.is_set())
