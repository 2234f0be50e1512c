"""The ``solargonio sun`` and ``solargonio inspect`` commands: output values against
ground truth, exit codes, atomically written plots."""

from __future__ import annotations

import datetime as dt
import json
from zoneinfo import ZoneInfo

import numpy as np
import pytest
from PIL import Image
from solargonio.cli import main
from solargonio.sun import sun_position


def _json(capsys, argv):
    code = main(argv)
    out = capsys.readouterr().out
    assert code == 0
    return json.loads(out)


# ----------------------------------------------------------------------------- sun


def test_sun_json_rows_match_ephemeris_and_dst_day_length(capsys):
    argv = ["sun", "--lat", "40.44", "--lon", "-79.99", "--date", "2026-03-08", "--every", "1h",
            "--tz", "America/New_York", "--all", "--json"]  # fmt: skip
    res = _json(capsys, argv)
    # 2026-03-08 in New York has 23 hours (spring forward): 23 hourly rows, in UTC
    # from 05:00Z (00:00 EST) to 03:00Z next day.
    rows = res["rows"]
    assert len(rows) == 23
    assert rows[0]["utc"] == "2026-03-08T05:00:00Z" and rows[0]["time"].endswith("-05:00")
    assert rows[-1]["time"].endswith("-04:00")
    times = [dt.datetime.fromisoformat(r["utc"].replace("Z", "+00:00")) for r in rows]
    ref = sun_position(times, 40.44, -79.99)
    assert np.allclose([r["elevation_deg"] for r in rows], ref.elevation_deg, atol=1e-4)
    assert np.allclose([r["azimuth_deg"] for r in rows], ref.azimuth_deg, atol=1e-4)
    # Sunrise / sunset: by definition the sun's centre is at -0.8333 deg geometric
    # elevation (refraction 34' + radius 16'); SPA's event times are good to seconds,
    # i.e. within 0.01 deg of that.
    for key in ("sunrise", "sunset"):
        t = dt.datetime.fromisoformat(res[key])
        geo = sun_position(t, 40.44, -79.99, refraction=False).elevation_deg[0]
        assert abs(geo - -0.8333) < 0.01
    fall = _json(capsys, argv[:6] + ["2026-11-01"] + argv[7:])
    assert len(fall["rows"]) == 25  # fall back: 25 hours


def test_sun_table_hides_night_and_reports_polar_cases(capsys):
    assert main(["sun", "--lat", "40.44", "--lon", "-79.99", "--date", "2026-06-21",
                 "--every", "30m", "--tz=-04:00"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.startswith("2026-06-21T")]
    # Day length at 40.44 N on the solstice is about 15 h: ~30 half-hour rows with the sun up.
    assert 28 <= len(lines) <= 32
    assert "sunrise 05:4" in out  # 05:49 EDT
    res = _json(capsys, ["sun", "--lat", "78.22", "--lon", "15.65", "--date", "2026-12-21",
                         "--tz", "Europe/Oslo", "--json"])  # fmt: skip
    assert res["polar"] == "night" and res["rows"] == [] and res["sunrise"] is None
    res = _json(capsys, ["sun", "--lat", "-78.22", "--lon", "15.65", "--date", "2026-12-21",
                         "--every", "2h", "--json"])  # fmt: skip
    assert res["polar"] == "day" and len(res["rows"]) == 12


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--every", "5x"], "--every"),
        (["--tz", "Mars/Olympus"], "time zone"),
        (["--lat", "95"], "latitude"),
    ],
)
def test_sun_bad_arguments_exit_2(capsys, extra, message):
    argv = ["sun", "--lat", "40", "--lon", "-80", "--date", "2026-06-21"] + extra
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert main(["sun", "--lat", "40", "--lon", "-80", "--date", "21.06.2026"]) == 2


# ----------------------------------------------------------------------------- inspect


@pytest.fixture(scope="module")
def synthetic_folder(tmp_path_factory):
    from solargonio import synth

    scene = synth.sun_path_scene(n_frames=8, size=(48, 64), fov_deg=60.0, seed=4,
                                 camera_azimuth_deg=100.0, camera_elevation_deg=35.0)  # fmt: skip
    folder = synth.write_timelapse_folder(scene, tmp_path_factory.mktemp("syn") / "tl", fmt="exr")
    return folder, scene


def test_inspect_json_sun_pixels_against_renderer(capsys, synthetic_folder, tmp_path):
    folder, scene = synthetic_folder
    out = tmp_path / "report"
    res = _json(capsys, ["inspect", str(folder), "--out", str(out), "--json"])
    assert res["n_frames"] == 8 and res["site"]["source"] == "scene.toml"
    # Ground truth: the renderer's own light directions (camera frame) through the
    # pinhole model written in scene.toml: u = fx x/z + cx, fx = (W/2)/tan(hfov/2).
    # The renderer's SPA call uses its own pressure/delta_t defaults (< 1e-3 rad),
    # i.e. < 0.06 px at fx = 55 px.
    fx = 32.0 / np.tan(np.radians(30.0))
    for row, s, t in zip(res["frames"], scene.light_dirs, scene.times, strict=True):
        assert row["local"].startswith(t.isoformat()[:19])
        if s[2] <= 0:
            assert row["sun_pixel"] is None
            continue
        u, v = fx * s[0] / s[2] + 31.5, fx * s[1] / s[2] + 23.5
        assert abs(row["sun_pixel"][0] - u) < 0.06 and abs(row["sun_pixel"][1] - v) < 0.06
        assert row["sun_in_image"] == bool(-0.5 <= u <= 63.5 and -0.5 <= v <= 47.5)
    assert sum(r["sun_in_image"] for r in res["frames"]) >= 1  # the test sees an in-frame sun
    for name in ("sun_path.png", "sun_azel.png", "inspect.json"):
        assert (out / name).is_file()
    with Image.open(out / "sun_path.png") as im:
        assert im.format == "PNG" and im.size[0] > 300
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".report.staging")]
    assert json.loads((out / "inspect.json").read_text())["n_frames"] == 8


def test_inspect_table_lists_times_exposure_warnings(capsys, tmp_path):
    import piexif

    folder = tmp_path / "jpg"
    folder.mkdir()
    tz = ZoneInfo("Europe/Berlin")
    for i in range(3):
        local = dt.datetime(2026, 6, 21, 10 + 2 * i, 0, tzinfo=tz)
        exif = {
            piexif.ExifIFD.DateTimeOriginal: local.strftime("%Y:%m:%d %H:%M:%S").encode(),
            piexif.ExifIFD.OffsetTimeOriginal: b"+02:00",
            piexif.ExifIFD.ExposureTime: (1, 500 if i else 250),
            piexif.ExifIFD.FNumber: (8, 1),
            piexif.ExifIFD.ISOSpeedRatings: 100,
            piexif.ExifIFD.WhiteBalance: 1 if i < 2 else 0,
        }
        gps = {piexif.GPSIFD.GPSLatitudeRef: b"N", piexif.GPSIFD.GPSLatitude: ((52, 1), (31, 1), (0, 1)),
               piexif.GPSIFD.GPSLongitudeRef: b"E", piexif.GPSIFD.GPSLongitude: ((13, 1), (24, 1), (0, 1))}  # fmt: skip
        px = np.full((12, 16, 3), 60 + 40 * i, np.uint8)
        Image.fromarray(px).save(folder / f"p{i}.jpg", exif=piexif.dump({"Exif": exif, "GPS": gps}))
    assert main(["inspect", str(folder), "--out", str(tmp_path / "rep")]) == 0
    out = capsys.readouterr().out
    # Without a camera the path plot shows the sun on a sky chart instead.
    with Image.open(tmp_path / "rep" / "sun_path.png") as im:
        assert im.format == "PNG"
    assert "52.5167 N, 13.4000 E" in out and "EXIF GPS" in out
    assert "2026-06-21T08:00:00.000Z" in out and "2026-06-21T10:00:00.000+02:00" in out
    assert "camera: none" in out
    assert "warning: white balance changes across frames" in out
    # Relative exposure 1/250 -> 1/500: 1, 0.5, 0.5.
    rows = [ln.split() for ln in out.splitlines() if ln.strip().startswith(("0 ", "1 ", "2 "))]
    assert [float(r[7]) for r in rows] == [1.0, 0.5, 0.5]


def test_inspect_bad_metadata_exit_2(capsys, tmp_path):
    import piexif

    folder = tmp_path / "bad"
    folder.mkdir()
    exif = {piexif.ExifIFD.DateTimeOriginal: b"2026:06:21 10:00:00"}  # no offset
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(
        folder / "a.jpg", exif=piexif.dump({"Exif": exif})
    )
    (folder / "scene.toml").write_text("[site]\nlatitude = 52.5\nlongitude = 13.4\n")
    out = tmp_path / "never"
    assert main(["inspect", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "a.jpg: EXIF DateTimeOriginal (no OffsetTimeOriginal)" in err
    assert not out.exists()
    assert main(["inspect", str(folder), "--utc-offset", "Europe/Berlin", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["frames"][0]["utc"] == "2026-06-21T08:00:00.000Z"
    assert main(["inspect", str(tmp_path / "missing")]) == 2
    assert "no such folder" in capsys.readouterr().err
