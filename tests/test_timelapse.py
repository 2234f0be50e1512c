"""Timelapse folders (solargonio.timelapse): metadata round trips through real OpenEXR
attributes, real EXIF (with GPS and offsets) and frames.csv, source order, errors."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import OpenEXR
import piexif
import pytest
from PIL import Image
from solargonio.errors import InputError
from solargonio.sun import sun_position
from solargonio.timelapse import load_timelapse, read_frame_metadata

H, W = 16, 24
CAMERA_TOML = """
[camera]
fov_deg = 50.0
azimuth_deg = 180.0
elevation_deg = 10.0
roll_deg = 0.0
"""


def _radiance(i: int) -> np.ndarray:
    """A small textured frame whose scene radiance is known (frame-dependent)."""
    rng = np.random.default_rng(i)
    base = np.linspace(0.05, 0.4, W, dtype=np.float32)[None, :, None] * np.ones((H, 1, 3))
    return (base * (1 + 0.1 * i) + 0.01 * rng.random((H, W, 3))).astype(np.float32)


def _write_exr(path: Path, pixels: np.ndarray, attrs: dict) -> None:
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update(attrs)
    path.parent.mkdir(parents=True, exist_ok=True)
    with OpenEXR.File(header, {"RGB": pixels.astype(np.float32)}) as exr:
        exr.write(str(path))


def _rational(x: float, den: int = 10000) -> tuple[int, int]:
    return (int(round(x * den)), den)


def _dms(value: float):
    value = abs(value)
    d = int(value)
    m = int((value - d) * 60)
    s = (value - d - m / 60) * 3600
    return ((d, 1), (m, 1), _rational(s, 1000))


def _write_jpeg(path: Path, pixels8: np.ndarray, exif: dict, gps: dict | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = piexif.dump({"0th": {piexif.ImageIFD.Make: b"TestCam", piexif.ImageIFD.Model: b"TL-1"},
                        "Exif": exif, "GPS": gps or {}})  # fmt: skip
    Image.fromarray(pixels8).save(path, quality=95, exif=blob)


def _exif(local: dt.datetime, offset: str | None, subsec: str | None = None, *,
          t: float = 1 / 250, n: float = 8.0, iso: int = 100, wb: int = 1, mode: int = 1):  # fmt: skip
    tags = {piexif.ExifIFD.DateTimeOriginal: local.strftime("%Y:%m:%d %H:%M:%S").encode(),
            piexif.ExifIFD.ExposureTime: (1, round(1 / t)) if t < 1 else _rational(t),
            piexif.ExifIFD.FNumber: _rational(n, 10), piexif.ExifIFD.ISOSpeedRatings: iso,
            piexif.ExifIFD.WhiteBalance: wb, piexif.ExifIFD.ExposureMode: mode}  # fmt: skip
    if offset is not None:
        tags[piexif.ExifIFD.OffsetTimeOriginal] = offset.encode()
    if subsec is not None:
        tags[piexif.ExifIFD.SubSecTimeOriginal] = subsec.encode()
    return tags


def _gps(lat: float, lon: float, alt: float):
    return {piexif.GPSIFD.GPSLatitudeRef: b"N" if lat >= 0 else b"S",
            piexif.GPSIFD.GPSLatitude: _dms(lat),
            piexif.GPSIFD.GPSLongitudeRef: b"E" if lon >= 0 else b"W",
            piexif.GPSIFD.GPSLongitude: _dms(lon),
            piexif.GPSIFD.GPSAltitudeRef: 0 if alt >= 0 else 1,
            piexif.GPSIFD.GPSAltitude: _rational(abs(alt), 100)}  # fmt: skip


# ----------------------------------------------------------------------------- EXR


def _exr_folder(tmp_path, *, n=5, with_site=True, extra=None):
    """EXR frames at 40.44 N 79.99 W on 2026-06-21, local time UTC-4 (EDT), 09:00 + 1 h
    steps; OpenEXR's utcOffset convention: UTC = local + utcOffset => +14400 s.
    Exposure varies: t = 1/500 .. , N 8 or 11, ISO 100 or 200."""
    folder = tmp_path / "exr"
    settings = [(1 / 500, 8.0, 100.0), (1 / 250, 8.0, 100.0), (1 / 500, 11.0, 200.0),
                (1 / 1000, 8.0, 100.0), (1 / 500, 8.0, 400.0)]  # fmt: skip
    expected = []
    for i in range(n):
        t, f_number, iso = settings[i % len(settings)]
        rel = (t * iso / f_number**2) / (settings[0][0] * settings[0][2] / settings[0][1] ** 2)
        local = dt.datetime(2026, 6, 21, 9 + i, 0, 0)
        attrs = {"capDate": local.strftime("%Y:%m:%d %H:%M:%S"), "utcOffset": 14400.0,
                 "expTime": t, "aperture": f_number, "isoSpeed": iso}  # fmt: skip
        if with_site:
            attrs.update(latitude=40.44, longitude=-79.99, altitude=250.0)
        if extra:
            attrs.update(extra(i))
        _write_exr(folder / "frames" / f"f{i + 1}.exr", _radiance(i) * rel, attrs)
        expected.append((local.replace(tzinfo=dt.timezone(dt.timedelta(hours=-4))), rel))
    (folder / "scene.toml").write_text(CAMERA_TOML)
    return folder, expected


def test_exr_attributes_round_trip(tmp_path):
    folder, expected = _exr_folder(tmp_path)
    tl = load_timelapse(folder)
    assert len(tl) == 5 and tl.frames.shape == (5, H, W, 3)
    # Times: capDate local + utcOffset (UTC = local + 14400 s).
    for got, (want, _) in zip(tl.times, expected, strict=True):
        assert got == want and got.utcoffset() == dt.timedelta(hours=-4)
    assert tl.metadata[0].time_source == "EXR capDate"
    # Site from EXR latitude/longitude/altitude (stored as 32-bit floats: 1e-5 deg).
    assert tl.site_source.startswith("EXR")
    assert abs(tl.site.latitude - 40.44) < 1e-5 and abs(tl.site.longitude + 79.99) < 1e-5
    assert abs(tl.site.altitude - 250.0) < 1e-3
    # Relative exposure t ISO / N^2 (hand-computed in the fixture), and frames
    # divided by it recover the radiance written (EXR float32: 1e-6 relative).
    rel = np.array([e[1] for e in expected])
    assert np.allclose(tl.exposure, rel, rtol=1e-6)
    for i in range(5):
        assert np.allclose(tl.frames[i], _radiance(i), rtol=1e-5, atol=1e-7)
    # Sun position equals an independent call for the same instants and site.
    ref = sun_position([e[0] for e in expected], tl.site.latitude, tl.site.longitude,
                       tl.site.altitude)  # fmt: skip
    assert np.allclose(tl.sun_elevation_deg, ref.elevation_deg, atol=1e-9)
    assert np.allclose(tl.sun_azimuth_deg, ref.azimuth_deg, atol=1e-9)
    assert np.allclose(tl.sun_cam, tl.camera.enu_to_camera(tl.sun_enu))
    assert tl.path_geometry is not None and tl.path_geometry.n == 5


def test_frames_csv_wins_over_exr_and_conflict_is_warned(tmp_path):
    folder, expected = _exr_folder(tmp_path, n=4)
    # frames.csv says one hour later for every frame (as if EXR clocks were on standard time).
    rows = ["file,time"]
    for i, (when, _) in enumerate(expected):
        rows.append(f"frames/f{i + 1}.exr,{(when + dt.timedelta(hours=1)).isoformat()}")
    (folder / "frames.csv").write_text("\n".join(rows) + "\n")
    tl = load_timelapse(folder)
    assert [m.time_source for m in tl.metadata] == ["frames.csv"] * 4
    assert tl.times[0] == expected[0][0] + dt.timedelta(hours=1)
    assert any("EXR capDate disagrees with frames.csv by up to 3600 s" in w for w in tl.warnings)
    # scene.toml [site] wins over EXR latitude/longitude; 11 km apart is warned about.
    (folder / "scene.toml").write_text(
        "[site]\nlatitude = 40.54\nlongitude = -79.99\naltitude = 300\n" + CAMERA_TOML
    )
    tl = load_timelapse(folder)
    assert tl.site_source == "scene.toml" and tl.site.latitude == 40.54
    assert any("[site] is 111" in w for w in tl.warnings)


def test_exr_missing_and_malformed(tmp_path):
    folder, _ = _exr_folder(tmp_path, n=3, with_site=False)
    with pytest.raises(InputError, match=r"no site: scene.toml has no \[site\]"):
        load_timelapse(folder)
    bad = tmp_path / "bad"
    _write_exr(bad / "a.exr", _radiance(0), {"capDate": "21/06/2026 12:00", "utcOffset": 0.0})
    with pytest.raises(
        InputError, match=r"a\.exr: EXR attribute capDate '21/06/2026 12:00' is malformed"
    ):
        read_frame_metadata(bad / "a.exr")
    _write_exr(bad / "b.exr", _radiance(0), {"capDate": "2026:06:21 12:00:00"})
    with pytest.raises(
        InputError, match=r"b\.exr: EXR capDate \(no utcOffset attribute\).*no UTC offset"
    ):
        read_frame_metadata(bad / "b.exr")
    meta = read_frame_metadata(bad / "b.exr", utc_offset="+02:00")
    assert meta.time == dt.datetime(2026, 6, 21, 10, 0, tzinfo=dt.timezone.utc)
    _write_exr(bad / "c.exr", _radiance(0), {"capDate": "2026:06:21 12:00:00", "utcOffset": 0.0,
                                              "latitude": 10.0})  # fmt: skip
    with pytest.raises(InputError, match=r"c\.exr: EXR attribute longitude missing"):
        read_frame_metadata(bad / "c.exr")
    _write_exr(tmp_path / "bare" / "d.exr", _radiance(0), {})
    with pytest.raises(InputError, match=r"d\.exr: no capture time"):
        load_timelapse(tmp_path / "bare")


# ----------------------------------------------------------------------------- EXIF


def _jpeg_folder(tmp_path, *, offsets=("-03:00",) * 4, wbs=(1, 1, 1, 1), modes=(1, 1, 1, 1),
                 gps=True, scene=CAMERA_TOML):  # fmt: skip
    """JPEG frames in Buenos Aires (34.6037 S, 58.3816 W, 25 m), local UTC-3, on the
    2026 December solstice, 10:00 + 75 min steps, with subsecond times."""
    folder = tmp_path / "jpg"
    local0 = dt.datetime(2026, 12, 21, 10, 0, 0)
    for i in range(len(offsets)):
        local = local0 + dt.timedelta(minutes=75 * i)
        px = np.clip(_radiance(i) * 255 * 2, 0, 255).astype(np.uint8)
        _write_jpeg(folder / f"IMG_{i:04d}.jpg", px,
                    _exif(local, offsets[i], subsec=f"{25 + i}", t=1 / (250 * (1 + i % 2)),
                          n=5.6, iso=100, wb=wbs[i], mode=modes[i]),
                    _gps(-34.6037, -58.3816, 25.0) if gps else None)  # fmt: skip
    if scene is not None:
        (folder / "scene.toml").write_text(scene)
    return folder


def test_exif_round_trip_gps_offsets_subseconds(tmp_path):
    folder = _jpeg_folder(tmp_path)
    tl = load_timelapse(folder)
    assert len(tl) == 4
    tz = dt.timezone(dt.timedelta(hours=-3))
    for i, when in enumerate(tl.times):
        want = dt.datetime(2026, 12, 21, 10, 0, 0, 250000 + 10000 * i, tzinfo=tz) + dt.timedelta(
            minutes=75 * i
        )
        assert when == want
    assert tl.metadata[0].time_source == "EXIF DateTimeOriginal"
    # GPS: S and W become negative; DMS with seconds to 1/1000 => 1e-6 deg.
    assert tl.site_source == "EXIF GPS"
    assert abs(tl.site.latitude - -34.6037) < 1e-6 and abs(tl.site.longitude - -58.3816) < 1e-6
    assert abs(tl.site.altitude - 25.0) < 1e-9
    # Exposure: 1/250 s, then 1/500 s, ... at f/5.6, ISO 100 -> relative 1, 0.5, 1, 0.5.
    assert np.allclose(tl.exposure, [1.0, 0.5, 1.0, 0.5], rtol=1e-12)
    assert tl.metadata[0].exposure_time_source == "EXIF ExposureTime"
    assert tl.metadata[0].camera_model == "TestCam TL-1"
    assert not any("white balance" in w for w in tl.warnings)
    # Southern-hemisphere summer morning: the sun is in the east-north-east.
    assert 50 < tl.sun_azimuth_deg[0] < 110 and tl.sun_elevation_deg[0] > 30


def test_exif_white_balance_and_exposure_mode_changes_warned(tmp_path):
    folder = _jpeg_folder(tmp_path, wbs=(1, 1, 0, 1), modes=(1, 0, 1, 1))
    tl = load_timelapse(folder)
    text = " | ".join(tl.warnings)
    assert "white balance changes across frames" in text
    assert "IMG_0002.jpg: auto" in text
    assert "exposure mode changes across frames" in text
    assert "auto white balance in 1 of 4 frames" in text


def test_exif_missing_offset_and_malformed_fields(tmp_path):
    folder = _jpeg_folder(tmp_path, offsets=("-03:00", None, "-03:00", "-03:00"))
    with pytest.raises(
        InputError, match=r"IMG_0001\.jpg: EXIF DateTimeOriginal \(no OffsetTimeOriginal\)"
    ):
        load_timelapse(folder)
    tl = load_timelapse(folder, utc_offset=-3)
    assert tl.times[1].utcoffset() == dt.timedelta(hours=-3)
    bad = tmp_path / "bad"
    px = np.zeros((H, W, 3), np.uint8)
    _write_jpeg(bad / "x.jpg", px, {piexif.ExifIFD.DateTimeOriginal: b"2026-12-21 10:00:00",
                                    piexif.ExifIFD.OffsetTimeOriginal: b"-03:00"})  # fmt: skip
    with pytest.raises(
        InputError, match=r"x\.jpg: EXIF DateTimeOriginal '2026-12-21 10:00:00' is malformed"
    ):
        read_frame_metadata(bad / "x.jpg")
    _write_jpeg(bad / "y.jpg", px, _exif(dt.datetime(2026, 12, 21, 10), "-3h"))
    with pytest.raises(InputError, match=r"y\.jpg: EXIF OffsetTimeOriginal '-3h' is malformed"):
        read_frame_metadata(bad / "y.jpg")
    gps = _gps(-34.6, -58.4, 25.0)
    del gps[piexif.GPSIFD.GPSLatitudeRef]
    _write_jpeg(bad / "z.jpg", px, _exif(dt.datetime(2026, 12, 21, 10), "-03:00"), gps)
    with pytest.raises(InputError, match=r"z\.jpg: EXIF GPSLatitude without GPSLatitudeRef"):
        read_frame_metadata(bad / "z.jpg")


def test_partial_exposure_metadata_is_an_error(tmp_path):
    folder = _jpeg_folder(tmp_path)
    path = folder / "IMG_0002.jpg"
    exif = piexif.load(str(path))
    del exif["Exif"][piexif.ExifIFD.FNumber]
    piexif.insert(piexif.dump(exif), str(path))
    with pytest.raises(InputError, match=r"IMG_0002\.jpg: no f-number \(FNumber\)"):
        load_timelapse(folder)


# ----------------------------------------------------------------------------- csv, pattern, order


def _png_folder(tmp_path, names, scene):
    folder = tmp_path / "png"
    (folder / "frames").mkdir(parents=True)
    for i, name in enumerate(names):
        px = np.clip(_radiance(i) * 65535, 0, 65535).astype(np.uint16)
        import imagecodecs

        (folder / "frames" / name).write_bytes(imagecodecs.png_encode(px))
    (folder / "scene.toml").write_text(scene)
    return folder


SITE_TOML = (
    "[site]\nlatitude = 47.37\nlongitude = 8.54\naltitude = 408\n[input]\ncolor = 'linear'\n"
)


def test_filename_pattern_and_natural_order(tmp_path):
    # Natural order (frame9 before frame10) is not time order here: sorted with a warning.
    names = ["cam_frame9_20260621T0800+0200.png", "cam_frame10_20260621T0700+0200.png",
             "cam_frame11_20260621T0900+0200.png"]  # fmt: skip
    folder = _png_folder(tmp_path, names, SITE_TOML + CAMERA_TOML)
    with pytest.raises(InputError, match=r"cam_frame9_.*\.png: no capture time.*filename-pattern"):
        load_timelapse(folder)
    tl = load_timelapse(folder, filename_pattern="_%Y%m%dT%H%M%z")
    assert [p.name for p in tl.paths] == [names[1], names[0], names[2]]
    assert "not in time order" in " ".join(tl.warnings)
    assert tl.times[0] == dt.datetime(2026, 6, 21, 5, 0, tzinfo=dt.timezone.utc)
    assert tl.metadata[0].time_source == "filename pattern"
    assert "no exposure time in any frame: taken as constant" in tl.notes
    assert np.all(tl.exposure == 1.0)
    # 16-bit linear PNG: code / 65535.
    assert np.allclose(
        tl.frames[1], np.clip(_radiance(0) * 65535, 0, 65535).astype(np.uint16) / 65535
    )


def test_frames_csv_errors_and_exposure(tmp_path):
    names = ["a.png", "b.png", "c.png"]
    folder = _png_folder(tmp_path, names, SITE_TOML + CAMERA_TOML)
    (folder / "frames.csv").write_text("file,when\na.png,2026-06-21T10:00:00+02:00\n")
    with pytest.raises(InputError, match=r"frames\.csv: missing column 'time'"):
        load_timelapse(folder)
    (folder / "frames.csv").write_text("file,time\nq.png,2026-06-21T10:00:00+02:00\n")
    with pytest.raises(InputError, match=r"frames\.csv: line 2: file 'q\.png' not found"):
        load_timelapse(folder)
    (folder / "frames.csv").write_text("file,time\na.png,2026-06-21 10:00\n")
    with pytest.raises(
        InputError, match=r"frames\.csv: line 2: time 2026-06-21T10:00:00 has no UTC offset"
    ):
        load_timelapse(folder)
    (folder / "frames.csv").write_text("file,time\na.png,yesterday\n")
    with pytest.raises(InputError, match=r"frames\.csv: line 2: time 'yesterday' is not ISO 8601"):
        load_timelapse(folder)
    rows = "file,time,exposure_s\n" + "".join(
        f"frames/{n},2026-06-21T{10 + i:02d}:00:00+02:00,{0.002 * (i + 1)}\n"
        for i, n in enumerate(names)
    )
    (folder / "frames.csv").write_text(rows)
    tl = load_timelapse(folder)
    assert np.allclose(tl.exposure, [1, 2, 3])
    assert tl.metadata[2].exposure_time_source == "frames.csv"
    # A zone name in scene.toml is used for naive times and for display.
    (folder / "frames.csv").write_text(rows.replace("+02:00", ""))
    (folder / "scene.toml").write_text(SITE_TOML.replace("color", "utc_offset = 'Europe/Zurich'\ncolor")
                                       + CAMERA_TOML)  # fmt: skip
    tl = load_timelapse(folder)
    assert tl.times[0].isoformat() == "2026-06-21T10:00:00+02:00"
    assert str(tl.times[0].tzinfo) == "Europe/Zurich"


def test_low_sun_frames_skipped_and_camera_required(tmp_path):
    names = [f"{i}.png" for i in range(4)]
    folder = _png_folder(tmp_path, names, SITE_TOML + CAMERA_TOML)
    # Zurich: 04:00 local is before sunrise (about 05:30 CEST); 06:00 has the sun
    # at about 4 deg; 09:00 and 12:00 well up.
    hours = [4, 6, 9, 12]
    (folder / "frames.csv").write_text("file,time\n" + "".join(
        f"{n},2026-06-21T{h:02d}:00:00+02:00\n" for n, h in zip(names, hours, strict=True)))  # fmt: skip
    tl = load_timelapse(folder)
    assert [p.name for p in tl.paths] == ["2.png", "3.png"]
    assert [p.name for p, _ in tl.skipped] == ["0.png", "1.png"]
    assert "below min_sun_elevation_deg = 5" in tl.skipped[0][1]
    assert len(load_timelapse(folder, min_sun_elevation_deg=0.0)) == 3
    (folder / "scene.toml").write_text(SITE_TOML)
    with pytest.raises(InputError, match=r"scene\.toml: no \[camera\] table"):
        load_timelapse(folder)
    tl = load_timelapse(folder, require_camera=False)
    assert tl.camera is None and np.all(np.isnan(tl.sun_cam))
    (folder / "scene.toml").write_text(SITE_TOML + "[camera]\nfov_deg = 50\nazimuth = 3\n")
    with pytest.raises(InputError, match=r"scene\.toml: \[camera\] has unknown key\(s\) azimuth"):
        load_timelapse(folder)
    (folder / "scene.toml").write_text("[site]\nlatitude = 47.37\n" + CAMERA_TOML)
    with pytest.raises(InputError, match=r"scene\.toml: \[site\] missing longitude"):
        load_timelapse(folder)
    (folder / "scene.toml").write_text("[site\nlatitude = 47.37\n")
    with pytest.raises(InputError, match=r"scene\.toml: not valid TOML"):
        load_timelapse(folder)


def test_synthetic_timelapse_folder_contract(tmp_path):
    # The writer of solargonio.synth (the issue 3 contract) read back: sun directions
    # in the camera frame agree with the renderer's light directions. The renderer
    # computes its own SPA positions (pvlib, its own pressure and delta_t defaults):
    # 1e-3 rad (0.06 deg) allows for those defaults, far below any use.
    from solargonio import synth

    scene = synth.sun_path_scene(n_frames=6, size=(24, 32), fov_deg=40.0, seed=2,
                                 auto_exposure=True)  # fmt: skip
    folder = synth.write_timelapse_folder(scene, tmp_path / "syn", fmt="exr")
    tl = load_timelapse(folder)
    assert len(tl) == 6
    assert np.max(np.abs(tl.sun_cam - scene.light_dirs)) < 1e-3
    assert np.allclose(tl.camera.camera_from_enu, scene.camera_from_enu, atol=1e-9)
    assert np.allclose(tl.frames * tl.exposure[:, None, None, None], scene.frames, rtol=1e-5,
                       atol=1e-7)  # fmt: skip
    assert [t.isoformat() for t in tl.times] == [t.isoformat() for t in scene.times]


def test_exif_focal_length_gives_intrinsics_when_scene_has_none(tmp_path):
    # Focal plane route: f = 4.25 mm at 1000 px/mm for a PixelXDimension of 96 px;
    # our frames are 24 px wide (resized by 1/4): fx = 4.25 * 1000 * 24 / 96 = 1062.5 px.
    # 35 mm route alone (26 mm equivalent, defined on the 43.27 mm diagonal):
    # fx = 26 * hypot(24, 16) / hypot(36, 24) = 17.33 px.
    orient = "[camera]\nazimuth_deg = 180.0\nelevation_deg = 10.0\n"
    folder = _jpeg_folder(tmp_path, scene=orient)
    for path in sorted(folder.glob("*.jpg")):
        exif = piexif.load(str(path))
        exif["Exif"][piexif.ExifIFD.FocalLength] = (425, 100)
        exif["Exif"][piexif.ExifIFD.FocalPlaneXResolution] = (1000, 1)
        exif["Exif"][piexif.ExifIFD.FocalPlaneResolutionUnit] = 4
        exif["Exif"][piexif.ExifIFD.PixelXDimension] = 96
        exif["Exif"][piexif.ExifIFD.FocalLengthIn35mmFilm] = 26
        piexif.insert(piexif.dump(exif), str(path))
    tl = load_timelapse(folder)
    assert abs(tl.camera.fx - 4.25 * 1000 * 24 / 96) < 1e-9
    assert any("EXIF FocalLength 4.25 mm" in n for n in tl.notes)
    for path in folder.glob("*.jpg"):
        exif = piexif.load(str(path))
        del exif["Exif"][piexif.ExifIFD.FocalPlaneXResolution]
        piexif.insert(piexif.dump(exif), str(path))
    tl = load_timelapse(folder)
    assert abs(tl.camera.fx - 26 * np.hypot(24, 16) / np.hypot(36, 24)) < 1e-9
    # A zoom change between frames is warned about.
    path = sorted(folder.glob("*.jpg"))[2]
    exif = piexif.load(str(path))
    exif["Exif"][piexif.ExifIFD.FocalLength] = (600, 100)
    piexif.insert(piexif.dump(exif), str(path))
    assert any(
        "focal length (EXIF FocalLength) changes" in w for w in load_timelapse(folder).warnings
    )
    for path in folder.glob("*.jpg"):
        exif = piexif.load(str(path))
        for tag in (piexif.ExifIFD.FocalLength, piexif.ExifIFD.FocalLengthIn35mmFilm):
            exif["Exif"].pop(tag, None)
        piexif.insert(piexif.dump(exif), str(path))
    with pytest.raises(InputError, match=r"needs fov_deg.*no EXIF focal length"):
        load_timelapse(folder)


def test_exif_time_wins_over_filename_pattern(tmp_path):
    # File names carry a time 2 minutes off the EXIF time: EXIF (earlier in the
    # order) is used and the disagreement reported; malformed EXIF times with a
    # usable pattern fall back to the pattern, with a warning.
    folder = _jpeg_folder(tmp_path)
    for i, path in enumerate(sorted(folder.glob("IMG_*.jpg"))):
        local = dt.datetime(2026, 12, 21, 10, 2, 0) + dt.timedelta(minutes=75 * i)
        path.rename(folder / f"{path.stem}_{local:%Y%m%d-%H%M%S}-0300.jpg")
    tl = load_timelapse(folder, filename_pattern="_%Y%m%d-%H%M%S%z")
    assert all(m.time_source == "EXIF DateTimeOriginal" for m in tl.metadata)
    assert tl.times[0].minute == 0
    assert any("filename pattern disagrees with EXIF DateTimeOriginal by up to 120 s" in w
               for w in tl.warnings)  # fmt: skip
    first = sorted(folder.glob("IMG_*.jpg"))[0]
    exif = piexif.load(str(first))
    exif["Exif"][piexif.ExifIFD.DateTimeOriginal] = b"garbage"
    piexif.insert(piexif.dump(exif), str(first))
    tl = load_timelapse(folder, filename_pattern="_%Y%m%d-%H%M%S%z")
    assert tl.metadata[0].time_source == "filename pattern" and tl.times[0].minute == 2
    assert any("EXIF DateTimeOriginal unusable in 1 frame(s)" in w for w in tl.warnings)
    with pytest.raises(InputError, match=r"DateTimeOriginal 'garbage' is malformed"):
        load_timelapse(folder)
