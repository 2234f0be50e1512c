"""Simulated cameras: the synthetic scene rendered at the real sun for the injected clock.

`SimulatedCamera` renders `solargonio.synth.sun_path_scene` for the site at
the capture instant the clock reports, so ``solargonio capture outdoor
--camera sim --simulate`` produces, in seconds, a timelapse folder that the
outdoor pipeline can process and whose ground truth is known.
`SimulatedRigCamera` renders `solargonio.synth.moving_light_scene` at the
angle the (simulated or real) rig reports.
Frames are linear float EXR with the OpenEXR standard attributes the
ingestion reads (capDate, utcOffset, latitude, longitude, altitude, expTime).
"""

from __future__ import annotations

import zlib
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from solargonio.capture.cameras import CameraBackend, CaptureInfo, write_8bit_with_exif
from solargonio.capture.clock import Clock

BASE_EXPOSURE_S = 1 / 500
"""Exposure time recorded for a frame at relative exposure 1 [s] (synth's default)."""


def _seed(when: datetime) -> int:
    return zlib.crc32(when.astimezone(timezone.utc).isoformat().encode())


def default_azimuth_deg(site: tuple[float, float, float], day: datetime) -> float:
    """Camera azimuth with the noon sun behind the camera [degrees from north].

    That way the faces the camera sees are lit for most of the day.
    """
    from solargonio.sun import sun_position

    start = day.astimezone(timezone.utc).replace(hour=0, minute=0, second=0, microsecond=0)
    times = [start + timedelta(minutes=10 * k) for k in range(-12 * 6, 36 * 6)]
    pos = sun_position(times, *site)
    noon = int(np.argmax(pos.elevation_deg))
    return float((pos.azimuth_deg[noon] + 180.0) % 360.0)


def _write_frame(
    path: Path, rgb: np.ndarray, when: datetime, site, exposure_s: float, saturation: float
) -> None:
    if path.suffix.lower() == ".exr":
        from solargonio.io import write_exr

        local = when.astimezone(timezone.utc)
        header = {
            "capDate": local.strftime("%Y:%m:%d %H:%M:%S"),
            # OpenEXR standard: UTC = local time + utcOffset [s]; frames are stamped in UTC.
            "utcOffset": 0.0,
            "expTime": float(exposure_s),
            "saturationLevel": float(saturation),
        }
        if site is not None:
            header.update(
                {
                    "latitude": float(site[0]),
                    "longitude": float(site[1]),
                    "altitude": float(site[2]),
                }
            )
        # write_exr renames atomically onto ``path``; the capture folder then renames ``path``.
        write_exr(path, rgb.astype(np.float32), header=header)
    else:
        # 8-bit sRGB like a webcam; the clip level maps to code 255.
        from solargonio.synth import (
            _srgb_encode,
        )  # the renderer's own encoder keeps both sides consistent

        codes = np.round(np.clip(_srgb_encode(np.clip(rgb / saturation, 0, 1)), 0, 1) * 255).astype(
            np.uint8
        )
        write_8bit_with_exif(path, codes, when, site, exposure_s)


class SimulatedCamera(CameraBackend):
    """The synthetic outdoor scene as seen at the clock's time.

    Parameters
    ----------
    site : (lat [deg], lon [deg], alt [m])
    geometry : CameraGeometry
        Optical axis azimuth/elevation/roll and field of view (orthographic if None).
    clock : Clock
        Its ``now()`` is the instant rendered.
    size : int
        Image height [px]; the width is 4/3 of it.
    capture_s : float
        Seconds each capture takes on a virtual clock (a real camera is not instant).
    planned : list of datetime, optional
        The plan's slots. Rendering shares its per-scene work (ray casts, sky
        visibility) across frames, so frames at planned slots are rendered in
        batches of ``batch`` ahead of time (1 s per frame alone, ~0.1 s in a
        batch, measured at 72x96); a capture off the plan renders alone.
    cache : dict, optional
        Shared by the instances a factory makes, so a reconnect keeps the batch.
    """

    name = "sim"

    def __init__(
        self,
        site,
        geometry,
        clock: Clock,
        size: int = 72,
        fmt: str = "exr",
        capture_s: float = 2.0,
        planned: list[datetime] | None = None,
        cache: dict | None = None,
        batch: int = 48,
        **scene_options,
    ):
        self.site = site
        self.geometry = geometry
        self.clock = clock
        self.size = (int(size), int(round(size * 4 / 3)))
        self.suffix = "." + fmt.lower().lstrip(".")
        self.capture_s = capture_s
        self.planned = planned if planned is not None else []
        self.cache = cache if cache is not None else {}
        self.batch = batch
        self.scene_options = scene_options

    def _render(self, times: list[datetime]):
        from solargonio import synth

        return synth.sun_path_scene(
            *self.site,
            times=times,
            size=self.size,
            camera_azimuth_deg=self.geometry.azimuth_deg,
            camera_elevation_deg=self.geometry.elevation_deg,
            camera_roll_deg=self.geometry.roll_deg,
            fov_deg=None if self.geometry.orthographic else self.geometry.fov_deg,
            seed=_seed(times[0]),
            min_elevation_deg=-90.0,  # the capture plan already chose the instants
            **self.scene_options,
        )

    @staticmethod
    def _exposure_s(scene, k: int) -> float:
        if scene.exposure_s is not None:
            return float(scene.exposure_s[k])
        return BASE_EXPOSURE_S * float(scene.exposure[k])

    def _frame(self, when: datetime) -> tuple[np.ndarray, float, float]:
        key = when.astimezone(timezone.utc).replace(microsecond=0)
        if key not in self.cache and key in self.planned:
            ahead = [t for t in self.planned if t >= key][: self.batch]
            scene = self._render(ahead)
            self.cache.clear()
            for k, t in enumerate(ahead):
                self.cache[t] = (
                    scene.frames[k],
                    self._exposure_s(scene, k),
                    float(scene.saturation),
                )
        if key in self.cache:
            return self.cache.pop(key)
        scene = self._render([when])
        return scene.frames[0], self._exposure_s(scene, 0), float(scene.saturation)

    def capture(self, path: Path, when: datetime) -> CaptureInfo:
        rgb, exposure, saturation = self._frame(when)
        _write_frame(path, rgb, when, self.site, exposure, saturation)
        if self.clock.is_virtual:
            self.clock.advance(self.capture_s)
        return CaptureInfo(exposure_s=exposure, metadata={"white_balance": "fixed"})

    def settings(self) -> dict:
        return {
            "backend": self.name,
            "exposure": "locked",
            "white_balance": "locked",
            "height_px": self.size[0],
            "width_px": self.size[1],
        }


class SimulatedRigCamera(CameraBackend):
    """The synthetic indoor scene lit from the angle the rig reports now.

    Parameters
    ----------
    rig : RigDriver
        Asked for its position at each capture.
    shape, material, ... : passed to `solargonio.synth.moving_light_scene`.
    """

    name = "sim"

    def __init__(self, rig, clock: Clock, size: int = 96, fmt: str = "exr", **scene_options):
        self.rig = rig
        self.clock = clock
        self.size = (int(size), int(round(size * 4 / 3)))
        self.suffix = "." + fmt.lower().lstrip(".")
        self.scene_options = {"shape": "cylinder", **scene_options}

    def capture(self, path: Path, when: datetime) -> CaptureInfo:
        from solargonio import synth

        angle = float(self.rig.position()[0])
        scene = synth.moving_light_scene(
            size=self.size, angles_deg=[angle], seed=_seed(when), **self.scene_options
        )
        _write_frame(path, scene.frames[0], when, None, 1 / 60, scene.saturation)
        return CaptureInfo(exposure_s=1 / 60, metadata={"light_deg": angle})
