"""Indoor rig capture: the serial line protocol against a fake controller on a pty."""

from __future__ import annotations

import csv
import os
import threading
from datetime import datetime, timezone

import numpy as np
import pytest
import tomllib
from solargonio.capture import (
    FaultPolicy,
    SerialRig,
    SimulatedRig,
    SystemClock,
    VirtualClock,
    capture_rig,
    load_rig_angles,
)
from solargonio.capture.cameras import CameraBackend, CaptureInfo, write_8bit_with_exif
from solargonio.capture.rig import RigError
from solargonio.errors import InputError


class FakeController(threading.Thread):
    """A rig controller speaking the documented protocol on the master side of a pty.

    The arm moves at ``speed`` degrees per POS? poll; ``fail_at`` makes MOVE to
    that angle answer ERR.
    """

    def __init__(self, speed=7.0, fail_at=None):
        super().__init__(daemon=True)
        self.master, slave = os.openpty()
        self.port = os.ttyname(slave)
        self._slave = slave
        self.speed = speed
        self.fail_at = fail_at
        self.pos = 0.0
        self.target = 0.0
        self.commands: list[str] = []
        self.running = True

    def _reply(self, text):
        os.write(self.master, (text + "\n").encode())

    def run(self):
        buf = b""
        while self.running:
            try:
                chunk = os.read(self.master, 256)
            except OSError:
                return
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                cmd = line.decode().strip()
                self.commands.append(cmd)
                if cmd == "ID?":
                    self._reply("ID fake-arm v1")
                elif cmd.startswith("MOVE "):
                    angle = float(cmd.split()[1])
                    if self.fail_at is not None and abs(angle - self.fail_at) < 1e-6:
                        self._reply("ERR limit switch")
                    else:
                        self.target = angle
                        self._reply("OK")
                elif cmd == "POS?":
                    step = np.clip(self.target - self.pos, -self.speed, self.speed)
                    self.pos += step
                    state = "IDLE" if abs(self.target - self.pos) < 1e-9 else "MOVING"
                    self._reply(f"POS {self.pos:.4f} {state}")
                else:
                    self._reply("ERR unknown command")


class RecordingCamera(CameraBackend):
    name = "fake"
    suffix = ".png"

    def __init__(self, rig_state: list):
        self.rig_state = rig_state

    def capture(self, path, when):
        write_8bit_with_exif(path, np.zeros((4, 4, 3), np.uint8), when, None, None)
        self.rig_state.append(when)
        return CaptureInfo(exposure_s=0.01)


def _write_rig(path, light):
    lines = (
        ["[light]"]
        + [f"{k} = {v}" for k, v in light.items()]
        + ["illuminant = [1.0, 0.9, 0.8]", "[camera]", "orthographic = true"]
    )
    path.write_text("\n".join(lines) + "\n")
    return path


def test_serial_rig_steps_through_angles_and_records_positions(tmp_path):
    ctl = FakeController()
    ctl.start()
    rig_file = _write_rig(tmp_path / "rig.toml", {"angles_deg": [-30.0, -15.0, 0.0, 15.0, 30.0]})
    shots = []
    angles, summary = capture_rig(
        tmp_path / "rig_out",
        rig_file,
        lambda: RecordingCamera(shots),
        SerialRig(ctl.port, timeout_s=2.0),
        clock=SystemClock(),
        settle_s=0.0,
        tolerance_deg=0.01,
        policy=FaultPolicy(timeout_s=5.0),
    )
    assert summary.taken == 5 and summary.missed == 0
    with open(tmp_path / "rig_out" / "frames.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [float(r["light_deg"]) for r in rows] == pytest.approx(angles, abs=0.01)
    # the wire format of the documented protocol
    assert ctl.commands[0] == "ID?"
    assert "MOVE -30.0000" in ctl.commands and "POS?" in ctl.commands
    out_rig = tomllib.loads((tmp_path / "rig_out" / "rig.toml").read_text())
    assert "angles_deg" not in out_rig["light"] and out_rig["light"]["illuminant"] == [
        1.0,
        0.9,
        0.8,
    ]
    assert out_rig["camera"]["orthographic"] is True


def test_rig_error_reply_records_a_missed_frame(tmp_path):
    ctl = FakeController(fail_at=15.0)
    ctl.start()
    rig_file = _write_rig(tmp_path / "rig.toml", {"start_deg": -15.0, "step_deg": 15.0, "count": 4})
    angles, summary = capture_rig(
        tmp_path / "o",
        rig_file,
        lambda: RecordingCamera([]),
        SerialRig(ctl.port),
        clock=SystemClock(),
        settle_s=0.0,
        tolerance_deg=0.01,
    )
    assert angles == [-15.0, 0.0, 15.0, 30.0]
    assert summary.taken == 3 and summary.missed == 1
    missed = (tmp_path / "o" / "missed.csv").read_text()
    assert "limit switch" in missed and "15 deg" in missed


def test_loop_url_shows_the_wire_format():
    # pyserial's loop:// returns what was written: the driver sees its own command
    # where it expects the reply, and says so with the exact line it sent.
    rig = SerialRig("loop://", timeout_s=0.2)
    with pytest.raises(RigError, match=r"unexpected reply to 'ID\?': 'ID\?'"):
        rig.connect()


def test_simulated_rig_resume(tmp_path):
    clock = VirtualClock(datetime(2026, 1, 1, tzinfo=timezone.utc))
    rig_file = _write_rig(
        tmp_path / "rig.toml", {"angles_deg": [-20.0, -10.0, 0.0, 10.0, 20.0, 30.0]}
    )
    stop = threading.Event()

    def stop_after(done, total):
        if done == 2:
            stop.set()

    rig = SimulatedRig(clock, speed_deg_s=10.0)
    _, first = capture_rig(
        tmp_path / "o",
        rig_file,
        lambda: RecordingCamera([]),
        rig,
        clock=clock,
        stop=stop,
        settle_s=0.1,
        on_frame=stop_after,
    )
    assert first.taken == 2 and first.stopped == "signal"
    rig2 = SimulatedRig(clock, speed_deg_s=10.0)
    _, second = capture_rig(
        tmp_path / "o", rig_file, lambda: RecordingCamera([]), rig2, clock=clock, settle_s=0.1
    )
    assert second.skipped_done == 2 and second.taken == 4
    assert rig2.moves == [0.0, 10.0, 20.0, 30.0]
    with open(tmp_path / "o" / "frames.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [float(r["light_deg"]) for r in rows] == pytest.approx(
        [-20, -10, 0, 10, 20, 30], abs=0.2
    )


@pytest.mark.parametrize(
    "light, message",
    [
        ({}, "angles_deg"),
        ({"angles_deg": "[]"}, "no light angles"),
        ({"angles_deg": "[0.0, 10.0, 5.0]"}, "monotonic"),
        ({"start_deg": 0.0, "step_deg": 5.0}, "count"),
        ({"angles_deg": "[0.0, 190.0]"}, "-180, 180"),
    ],
)
def test_bad_rig_files(tmp_path, light, message):
    path = tmp_path / "rig.toml"
    path.write_text("[light]\n" + "".join(f"{k} = {v}\n" for k, v in light.items()))
    with pytest.raises(InputError, match=message) as err:
        load_rig_angles(path)
    assert str(path) in str(err.value)
