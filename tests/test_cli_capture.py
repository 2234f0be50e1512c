"""`solargonio capture` end to end: the simulated camera on a virtual clock, signals, bad input."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest
from solargonio.cli import main

ENV = {**os.environ, "SOLARGONIO_NO_PROGRESS": "1"}


def _rows(path: Path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_simulated_day_is_a_timelapse_the_ingestion_reads(tmp_path, capsys):
    out = tmp_path / "tl"
    code = main(
        [
            "capture",
            "outdoor",
            "--site",
            "40.44,-79.99,250",
            "--every",
            "1h",
            "--camera",
            "sim",
            "--simulate",
            "--from",
            "2026-06-21T00:00:00+00:00",
            "--days",
            "1",
            "--size",
            "24",
            "--json",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["taken"] == summary["plan"]["frames"] > 10 and summary["missed"] == 0

    from solargonio.sun import sun_position
    from solargonio.timelapse import load_timelapse

    tl = load_timelapse(out)
    rows = _rows(out / "frames.csv")
    assert len(tl.times) == len(rows) == summary["taken"]
    # the frames' EXR metadata and frames.csv agree, and the sun the ingestion computes
    # is the sun the simulated camera rendered (its specular highlight)
    times = [datetime.fromisoformat(r["time"]) for r in rows]
    assert [t.astimezone(timezone.utc) for t in tl.times] == times
    expected = sun_position(times, 40.44, -79.99, 250.0)
    np.testing.assert_allclose(tl.sun_elevation_deg, expected.elevation_deg, atol=1e-6)
    assert tl.frames.shape[1:] == (24, 32, 3)
    assert np.isfinite(tl.frames).all() and tl.frames.max() > 0.05

    # and `solargonio inspect` accepts it with no warning
    capsys.readouterr()
    assert main(["inspect", str(out), "--out", str(tmp_path / "inspect"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert len(report["frames"]) == len(rows)
    assert not report.get("warnings")


def test_sigterm_finishes_the_frame_and_leaves_a_consistent_folder(tmp_path):
    now = datetime.now(timezone.utc)
    # put local solar noon at "now": longitude 15 deg per hour from Greenwich noon
    lon = ((12 - (now.hour + now.minute / 60)) * 15 + 180) % 360 - 180
    out = tmp_path / "live"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "solargonio",
            "capture",
            "outdoor",
            "--site",
            f"0.0,{lon:.3f}",
            "--every",
            "1s",
            "--camera",
            "sim",
            "--size",
            "16",
            "--days",
            "0.01",
            "--out",
            str(out),
        ],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if (out / "frames.csv").exists() and len(_rows(out / "frames.csv")) >= 2:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    assert "SIGTERM" in stderr
    rows = _rows(out / "frames.csv")
    files = sorted(p.name for p in (out / "frames").iterdir())
    assert len(rows) >= 2
    assert files == sorted(
        Path(r["file"]).name for r in rows
    )  # no temp file, no frame without a row
    times = [datetime.fromisoformat(r["time"]) for r in rows]
    assert times == sorted(times)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--site", "north,west"], "--site"),
        (["--site", "95,10"], "latitude"),
        (["--site", "40,-80", "--from", "2026-06-21T08:00:00"], "no UTC offset"),
        (
            [
                "--site",
                "40,-80",
                "--from",
                "2026-06-21T08:00:00+00:00",
                "--until",
                "2026-06-20T08:00:00+00:00",
            ],
            "--until",
        ),
        (["--site", "40,-80", "--every", "soon"], "--every"),
        (["--site", "78.2,15.6", "--from", "2026-12-21T00:00:00+00:00"], "never rises"),
    ],
)
def test_bad_outdoor_input_exits_2_and_writes_nothing(tmp_path, capsys, args, message):
    out = tmp_path / "never"
    code = main(["capture", "outdoor", "--camera", "sim", "--simulate", *args, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and err.count("\n") == 1
    assert not out.exists()


def test_real_camera_needs_its_orientation(tmp_path, capsys):
    code = main(
        [
            "capture",
            "outdoor",
            "--site",
            "40,-80",
            "--camera",
            "command",
            "--camera-command",
            "true {path}",
            "--out",
            str(tmp_path / "x"),
        ]
    )
    assert code == 2
    assert "--azimuth, --elevation, --fov" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_command_camera_end_to_end(tmp_path, capsys):
    # an external capture command: a tiny script that writes a JPEG, like libcamera-still -o {path}
    script = tmp_path / "cam.py"
    script.write_text(
        "import sys\nfrom PIL import Image\nImage.new('RGB', (8, 6), (200, 100, 50)).save(sys.argv[1], 'JPEG')\n"
    )
    out = tmp_path / "cmd"
    code = main(
        [
            "capture",
            "outdoor",
            "--site",
            "40.44,-79.99",
            "--every",
            "2h",
            "--simulate",
            "--from",
            "2026-06-21T00:00:00+00:00",
            "--days",
            "1",
            "--camera",
            "command",
            "--camera-command",
            f"{sys.executable} {script} {{path}}",
            "--azimuth",
            "10",
            "--elevation",
            "-5",
            "--fov",
            "60",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    rows = _rows(out / "frames.csv")
    assert len(rows) >= 6 and all(r["file"].endswith(".jpg") for r in rows)
    from PIL import Image

    assert Image.open(out / rows[0]["file"]).size == (8, 6)


def test_rig_capture_with_simulated_rig_is_an_indoor_folder(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text(
        "[light]\nstart_deg = -60.0\nstep_deg = 10.0\ncount = 13\nilluminant = [1.0, 1.0, 1.0]\n[camera]\northographic = true\n"
    )
    out = tmp_path / "rig_out"
    code = main(
        [
            "capture",
            "rig",
            "--rig",
            str(rig),
            "--camera",
            "sim",
            "--settle",
            "0",
            "--size",
            "24",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    rows = _rows(out / "frames.csv")
    assert [float(r["light_deg"]) for r in rows] == pytest.approx(np.arange(-60, 61, 10), abs=0.2)
    from solargonio.io import read_exr

    img, _ = read_exr(out / rows[6]["file"])
    assert img.shape == (24, 32, 3) and np.isfinite(img).all()
    # the indoor ingestion reads the folder: angles from the light_deg column
    from solargonio.rig import load_rig

    loaded = load_rig(out)
    np.testing.assert_allclose(loaded.angles_deg, np.arange(-60, 61, 10), atol=0.2)
    np.testing.assert_allclose(loaded.illuminant, [1 / 3, 1 / 3, 1 / 3])


def test_captured_day_runs_through_the_outdoor_pipeline(tmp_path):
    """capture outdoor --camera sim --simulate, then solargonio run: normals against the renderer's truth."""
    import tomllib
    from solargonio.capture import CameraGeometry
    from solargonio.capture.simulated import SimulatedCamera
    from solargonio.io import read_exr

    tl, out = tmp_path / "tl", tmp_path / "run"
    assert (
        main(
            [
                "capture",
                "outdoor",
                "--site",
                "40.44,-79.99,250",
                "--every",
                "30m",
                "--camera",
                "sim",
                "--simulate",
                "--from",
                "2026-06-21T00:00:00+00:00",
                "--days",
                "1",
                "--size",
                "48",
                "--out",
                str(tl),
            ]
        )
        == 0
    )
    assert main(["run", str(tl), "--out", str(out), "--json"]) == 0
    normals, _ = read_exr(out / "normals.exr")
    # the ground truth: the same synthetic scene the simulated camera rendered
    cam_table = tomllib.loads((tl / "scene.toml").read_text())["camera"]
    geometry = CameraGeometry(
        cam_table["azimuth_deg"], cam_table["elevation_deg"], cam_table["roll_deg"], None, True
    )
    truth = SimulatedCamera((40.44, -79.99, 250.0), geometry, None, size=48)._render(
        [datetime(2026, 6, 21, 16, tzinfo=timezone.utc)]
    )
    assert normals.shape == truth.normals.shape
    known = truth.mask & np.isfinite(normals).all(-1)
    assert (
        not np.isfinite(normals[~truth.mask]).all(-1).any() or known.sum() / truth.mask.sum() > 0.9
    )
    assert known.sum() / truth.mask.sum() > 0.9
    err = np.degrees(np.arccos(np.clip((normals[known] * truth.normals[known]).sum(-1), -1, 1)))
    # 48x64 composite scene with cast shadows, sky and ground bounce; the contours between
    # objects dominate the tail (measured: median 1.7, mean 4.4 deg)
    assert np.median(err) < 3.0 and err.mean() < 7.0


def test_captured_rig_runs_through_the_indoor_pipeline(tmp_path):
    """capture rig --camera sim, then solargonio indoor: in-plane normal angle against the truth."""
    from solargonio import synth
    from solargonio.io import read_exr

    rig = tmp_path / "rig.toml"
    rig.write_text(
        "[light]\nstart_deg = -60.0\nstep_deg = 5.0\ncount = 25\nilluminant = [1.0, 1.0, 1.0]\n[camera]\northographic = true\n"
    )
    folder, out = tmp_path / "rig_out", tmp_path / "indoor"
    assert (
        main(
            [
                "capture",
                "rig",
                "--rig",
                str(rig),
                "--camera",
                "sim",
                "--settle",
                "0",
                "--size",
                "32",
                "--out",
                str(folder),
            ]
        )
        == 0
    )
    assert main(["indoor", str(folder), "--out", str(out), "--json"]) == 0
    normals, _ = read_exr(out / "normals.exr")
    truth = synth.moving_light_scene(shape="cylinder", size=(32, 43), angles_deg=[0.0])
    known = truth.mask & np.isfinite(normals).all(-1)
    assert known.sum() / truth.mask.sum() > 0.8
    # the rig's light moves in x-z: compare the in-plane angle atan2(n_x, -n_z)
    est = np.degrees(np.arctan2(normals[known][:, 0], -normals[known][:, 2]))
    ref = np.degrees(np.arctan2(truth.normals[known][:, 0], -truth.normals[known][:, 2]))
    assert np.median(np.abs(est - ref)) < 1.0
