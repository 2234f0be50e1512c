"""Indoor rig drivers: move the light to an angle, ask where it is.

The serial backend speaks a small line protocol that a stepper-arm or
turntable controller (Arduino, GRBL-style board, ...) can implement in a few
lines. ASCII, one command per line, ``\\n``-terminated; 115200 baud 8N1 by
default::

    host -> ID?            device -> ID <free text>            (who are you)
    host -> MOVE <deg>     device -> OK   |  ERR <message>     (start moving; returns at once)
    host -> POS?           device -> POS <deg> MOVING|IDLE     (where the light is now)
    host -> STOP           device -> OK                        (stop moving)

Angles are the light angle of rig.toml: degrees between the direction toward
the camera and toward the light, positive toward the image's +x. The host
polls ``POS?`` until the rig reports IDLE within the tolerance of the target,
then waits the settle time before the frame is taken.
"""

from __future__ import annotations

import threading

from solargonio.capture.clock import Clock
from solargonio.errors import InputError


class RigError(RuntimeError):
    """The rig did not do what it was asked (error reply, timeout, wrong position)."""


class RigDriver:
    """Interface of a rig driver."""

    name = "rig"

    def connect(self) -> None:
        """Open the connection (again)."""

    def move_to(self, angle_deg: float) -> None:
        """Start moving the light to ``angle_deg``; returns without waiting."""
        raise NotImplementedError

    def position(self) -> tuple[float, bool]:
        """(current angle [deg], still moving)."""
        raise NotImplementedError

    def close(self) -> None:
        """Close the connection."""

    def move_and_settle(
        self,
        angle_deg: float,
        clock: Clock,
        tolerance_deg: float,
        settle_s: float,
        timeout_s: float,
    ) -> float:
        """Move to ``angle_deg``, wait until idle within tolerance, then ``settle_s``; return the angle reached."""
        self.move_to(angle_deg)
        start = clock.monotonic()
        while True:
            where, moving = self.position()
            if not moving and abs(where - angle_deg) <= tolerance_deg:
                break
            if not moving:
                raise RigError(f"rig stopped at {where:.3f} deg, asked for {angle_deg:.3f} deg")
            if clock.monotonic() - start > timeout_s:
                raise RigError(
                    f"rig still moving after {timeout_s:g} s (at {where:.3f} deg, target {angle_deg:.3f} deg)"
                )
            clock.sleep(0.05)
        clock.sleep(settle_s)
        return float(self.position()[0])


class SerialRig(RigDriver):
    """A rig on a serial port (pyserial URL: ``/dev/ttyACM0``, ``socket://host:port``, ``loop://``)."""

    name = "serial"

    def __init__(self, url: str, baudrate: int = 115200, timeout_s: float = 2.0):
        self.url = url
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self._port = None
        self._lock = threading.Lock()
        self.ident = ""

    def connect(self) -> None:
        import serial

        self.close()
        try:
            self._port = serial.serial_for_url(
                self.url, baudrate=self.baudrate, timeout=self.timeout_s
            )
        except (serial.SerialException, ValueError) as err:
            raise InputError(f"--rig-port {self.url}: cannot open the serial port ({err})") from err
        self._port.reset_input_buffer()
        self.ident = self.command("ID?", "ID")

    def command(self, line: str, expect: str) -> str:
        """Send ``line``; return the rest of the reply that starts with ``expect``."""
        if self._port is None:
            raise RigError("rig not connected")
        with self._lock:
            self._port.write((line + "\n").encode("ascii"))
            self._port.flush()
            reply = self._port.readline().decode("ascii", errors="replace").strip()
        if not reply:
            raise RigError(f"no reply to {line!r} within {self.timeout_s:g} s")
        if reply.startswith("ERR"):
            raise RigError(f"rig refused {line!r}: {reply[3:].strip() or 'no message'}")
        word, _, rest = reply.partition(" ")
        if word != expect:
            raise RigError(f"unexpected reply to {line!r}: {reply!r}")
        return rest.strip()

    def move_to(self, angle_deg: float) -> None:
        self.command(f"MOVE {angle_deg:.4f}", "OK")

    def position(self) -> tuple[float, bool]:
        rest = self.command("POS?", "POS").split()
        if len(rest) != 2 or rest[1] not in ("MOVING", "IDLE"):
            raise RigError(f"malformed POS reply: {' '.join(rest)!r}")
        try:
            return float(rest[0]), rest[1] == "MOVING"
        except ValueError as err:
            raise RigError(f"malformed POS angle {rest[0]!r}") from err

    def close(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            finally:
                self._port = None


class SimulatedRig(RigDriver):
    """A rig that moves at ``speed_deg_s`` on the given clock (for tests and dry runs)."""

    name = "simulated"

    def __init__(self, clock: Clock, speed_deg_s: float = 90.0, start_deg: float = 0.0):
        self.clock = clock
        self.speed = speed_deg_s
        self._from = start_deg
        self._to = start_deg
        self._t0 = clock.monotonic()
        self.moves: list[float] = []

    def move_to(self, angle_deg: float) -> None:
        self._from = self.position()[0]
        self._to = float(angle_deg)
        self._t0 = self.clock.monotonic()
        self.moves.append(self._to)

    def position(self) -> tuple[float, bool]:
        travelled = self.speed * (self.clock.monotonic() - self._t0)
        span = self._to - self._from
        if travelled >= abs(span):
            return self._to, False
        return self._from + travelled * (1 if span > 0 else -1), True
