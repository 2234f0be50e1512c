"""Cameras: intrinsics, orientation in the ENU world, view rays, projection of the sun.

This module holds `Camera` (pinhole or orthographic) and the rotations between
the world and camera frames:

* world frame ENU: x east, y north, z up;
* camera frame OpenCV: x right, y down, z forward (along the optical axis);
* pixel coordinates (u, v) = (column, row), the centre of the top-left pixel at
  (0, 0); the default principal point is the image centre ((W-1)/2, (H-1)/2);
* optional lens distortion: OpenCV's radial-tangential model (k1, k2, p1, p2,
  k3), so calibrations from ``cv2.calibrateCamera`` apply unchanged.

Orientation is given as azimuth (of the optical axis, degrees clockwise from
true north), elevation (degrees above the horizon) and roll (degrees, positive
turns the camera clockwise as seen from behind it, so the image's right edge
goes down), or as a look-at target through `solargonio.geo.look_at`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from solargonio.errors import InputError

__all__ = [
    "Camera",
    "rotation_from_azimuth_elevation_roll",
    "azimuth_elevation_roll_from_rotation",
]


def rotation_from_azimuth_elevation_roll(
    azimuth_deg: float, elevation_deg: float, roll_deg: float = 0.0
) -> np.ndarray:
    """Rotation ``camera_from_enu`` (3, 3) for an optical axis and a roll.

    Parameters
    ----------
    azimuth_deg : float
        Optical axis azimuth [deg], clockwise from true north.
    elevation_deg : float
        Optical axis elevation [deg] above the horizon, in [-90, 90].
    roll_deg : float, default 0
        Rotation about the optical axis [deg]; positive turns the camera
        clockwise as seen from behind (its x axis tilts toward down).

    Returns
    -------
    numpy.ndarray (3, 3)
        Rows are the camera's x (right), y (down), z (forward) axes in ENU,
        so ``v_cam = R @ v_enu``.

    Notes
    -----
    With zero roll the camera's x axis is horizontal, ``(cos az, -sin az, 0)``,
    also when looking straight up or down (then the image's bottom edge faces
    the azimuth).
    """
    az, el, roll = (np.radians(float(a)) for a in (azimuth_deg, elevation_deg, roll_deg))
    if not all(np.isfinite([az, el, roll])):
        raise InputError("camera orientation: azimuth, elevation and roll must be finite numbers")
    if abs(float(elevation_deg)) > 90:
        raise InputError(
            f"camera elevation_deg {elevation_deg!r} out of range; give [-90, 90] degrees"
        )
    forward = np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])
    right0 = np.array([np.cos(az), -np.sin(az), 0.0])
    down0 = np.cross(forward, right0)
    right = np.cos(roll) * right0 + np.sin(roll) * down0
    down = -np.sin(roll) * right0 + np.cos(roll) * down0
    return np.stack([right, down, forward])


def azimuth_elevation_roll_from_rotation(camera_from_enu) -> tuple[float, float, float]:
    """Inverse of `rotation_from_azimuth_elevation_roll`: (azimuth, elevation, roll) [deg]."""
    r = np.asarray(camera_from_enu, dtype=np.float64)
    right, down, forward = r
    el = float(np.degrees(np.arcsin(np.clip(forward[2], -1.0, 1.0))))
    horizontal = np.hypot(forward[0], forward[1])
    if horizontal > 1e-9:
        az = float(np.degrees(np.arctan2(forward[0], forward[1])) % 360.0)
        right0 = np.array([np.cos(np.radians(az)), -np.sin(np.radians(az)), 0.0])
    else:
        # Looking straight up/down: azimuth and roll are one freedom; report
        # roll 0 and the azimuth whose zero-roll x axis is the camera's x axis.
        az = float(np.degrees(np.arctan2(-right[1], right[0])) % 360.0)
        return az, el, 0.0
    down0 = np.cross(forward, right0)
    roll = float(np.degrees(np.arctan2(right @ down0, right @ right0)))
    return az, el, roll


def _check_rotation(r) -> np.ndarray:
    r = np.asarray(r, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise InputError(f"camera_from_enu must be a finite (3, 3) matrix, got shape {r.shape}")
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise InputError("camera_from_enu must be a proper rotation (orthonormal, det +1)")
    return r


@dataclass(frozen=True)
class Camera:
    """A camera: pinhole or orthographic intrinsics plus its orientation in ENU.

    Build one with `Camera.pinhole`, `Camera.orthographic` or
    `Camera.from_config`; change orientation with `Camera.oriented` or
    `Camera.looking_at`.
    """

    width: int
    """Image width [pixels]."""
    height: int
    """Image height [pixels]."""
    model: str = "pinhole"
    """``"pinhole"`` or ``"orthographic"``."""
    fx: float = float("nan")
    """Focal length along x [pixels] (pinhole)."""
    fy: float = float("nan")
    """Focal length along y [pixels] (pinhole)."""
    cx: float = float("nan")
    """Principal point x [pixels]."""
    cy: float = float("nan")
    """Principal point y [pixels]."""
    pixel_size: float = 1.0
    """Orthographic: scene units (metres) per pixel."""
    camera_from_enu: np.ndarray = field(default_factory=lambda: np.eye(3))
    """(3, 3) rotation, ``v_cam = camera_from_enu @ v_enu``."""
    distortion: tuple = ()
    """Pinhole lens distortion, OpenCV's (k1, k2, p1, p2[, k3]) (radial k, tangential p);
    empty = none. Applied to normalised coordinates x = X/Z, y = Y/Z."""

    def __post_init__(self):
        if int(self.width) < 1 or int(self.height) < 1:
            raise InputError(f"camera size {self.width}x{self.height} must be positive")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        if self.model not in ("pinhole", "orthographic"):
            raise InputError(f"camera model {self.model!r} unknown; use pinhole or orthographic")
        cx = (self.width - 1) / 2.0 if not np.isfinite(self.cx) else float(self.cx)
        cy = (self.height - 1) / 2.0 if not np.isfinite(self.cy) else float(self.cy)
        object.__setattr__(self, "cx", cx)
        object.__setattr__(self, "cy", cy)
        if self.model == "pinhole":
            for name in ("fx", "fy"):
                val = float(getattr(self, name))
                if not np.isfinite(val) or val <= 0:
                    raise InputError(f"camera {name} = {val!r}: give a positive focal length [px]")
        elif not np.isfinite(self.pixel_size) or self.pixel_size <= 0:
            raise InputError(f"camera pixel_size {self.pixel_size!r} must be positive")
        r = _check_rotation(self.camera_from_enu)
        r.setflags(write=False)
        object.__setattr__(self, "camera_from_enu", r)
        dist = tuple(float(k) for k in (self.distortion or ()))
        if dist and len(dist) not in (4, 5):
            raise InputError(
                f"camera distortion {self.distortion!r}: give (k1, k2, p1, p2) or (k1, k2, p1, p2, k3)"
            )
        if dist and not all(np.isfinite(dist)):
            raise InputError(f"camera distortion {self.distortion!r} must be finite")
        if dist and self.model != "pinhole":
            raise InputError("camera distortion applies to pinhole cameras only")
        if dist and not any(dist):
            dist = ()
        object.__setattr__(self, "distortion", dist)

    # ---------------------------------------------------------------- constructors

    @classmethod
    def pinhole(
        cls,
        width: int,
        height: int,
        *,
        fov_deg: float | None = None,
        fx: float | None = None,
        fy: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        camera_from_enu=None,
        distortion=(),
    ) -> Camera:
        """Pinhole camera from a horizontal field of view or from fx, fy [, cx, cy].

        Parameters
        ----------
        width, height : int
            Image size [pixels].
        fov_deg : float, optional
            Horizontal field of view [deg] across the full width (edge to edge),
            in (0, 180). Square pixels: fy = fx.
        fx, fy : float, optional
            Focal lengths [pixels] (fy defaults to fx).
        cx, cy : float, optional
            Principal point [pixels]; default the image centre.
        camera_from_enu : (3, 3), optional
            Orientation; default identity.
        distortion : sequence of 4 or 5 floats, optional
            OpenCV lens distortion (k1, k2, p1, p2[, k3]), e.g. from
            ``cv2.calibrateCamera``; default none. ``fov_deg`` then describes
            the undistorted focal length.
        """
        if fov_deg is not None and fx is not None:
            raise InputError("camera: give either fov_deg or fx/fy, not both")
        if fov_deg is not None:
            fov = float(fov_deg)
            if not 0 < fov < 180:
                raise InputError(f"camera fov_deg {fov_deg!r} out of range; give (0, 180) degrees")
            fx = (width / 2.0) / np.tan(np.radians(fov) / 2.0)
        if fx is None:
            raise InputError("camera: give fov_deg or fx (focal length in pixels)")
        fy = fx if fy is None else fy
        return cls(
            width, height, "pinhole", float(fx), float(fy),
            float("nan") if cx is None else float(cx),
            float("nan") if cy is None else float(cy),
            camera_from_enu=np.eye(3) if camera_from_enu is None else camera_from_enu,
            distortion=tuple(distortion or ()),
        )  # fmt: skip

    @classmethod
    def orthographic(
        cls, width: int, height: int, *, pixel_size: float = 1.0, camera_from_enu=None
    ) -> Camera:
        """Orthographic camera: every pixel looks along +z_cam; ``pixel_size`` [m/pixel]."""
        return cls(
            width, height, "orthographic", pixel_size=float(pixel_size),
            camera_from_enu=np.eye(3) if camera_from_enu is None else camera_from_enu,
        )  # fmt: skip

    def oriented(self, azimuth_deg: float, elevation_deg: float, roll_deg: float = 0.0) -> Camera:
        """A copy pointed along azimuth/elevation [deg] with roll [deg]."""
        return self._with_rotation(
            rotation_from_azimuth_elevation_roll(azimuth_deg, elevation_deg, roll_deg)
        )

    def looking_at(
        self, camera_site, target_site, roll_deg: float = 0.0, refraction_coefficient=0.0
    ) -> Camera:
        """A copy whose optical axis points from ``camera_site`` at ``target_site``
        (each latitude [deg], longitude [deg], altitude [m]; see `solargonio.geo.look_at`)."""
        from solargonio.geo import look_at

        la = look_at(camera_site, target_site, refraction_coefficient=refraction_coefficient)
        return self.oriented(la.azimuth_deg, la.elevation_deg, roll_deg)

    def _with_rotation(self, r) -> Camera:
        return Camera(
            self.width, self.height, self.model, self.fx, self.fy, self.cx, self.cy,
            self.pixel_size, np.asarray(r, dtype=np.float64), self.distortion,
        )  # fmt: skip

    @classmethod
    def from_config(cls, table: dict, width: int, height: int, *, site=None,
                    source: str = "scene.toml") -> Camera:  # fmt: skip
        """Camera from a ``[camera]`` table (the timelapse folder contract).

        Keys: ``fov_deg``, or ``fx`` [``fy``, ``cx``, ``cy``] in pixels (optional
        ``distortion = [k1, k2, p1, p2, k3]``, OpenCV's coefficients), or
        ``orthographic = true`` [``pixel_size``]; then ``azimuth_deg``,
        ``elevation_deg``, ``roll_deg`` or ``look_at = {latitude, longitude,
        altitude}`` (needs ``site``, the camera's position).
        """
        table = dict(table or {})
        known = {"fov_deg", "fx", "fy", "cx", "cy", "orthographic", "pixel_size", "distortion",
                 "azimuth_deg", "elevation_deg", "roll_deg", "look_at"}  # fmt: skip
        unknown = sorted(set(table) - known)
        if unknown:
            raise InputError(
                f"{source}: [camera] has unknown key(s) {', '.join(unknown)}; "
                f"known: {', '.join(sorted(known))}"
            )

        def number(key, default=None):
            if key not in table:
                return default
            val = table[key]
            if isinstance(val, bool) or not isinstance(val, (int, float)):
                raise InputError(f"{source}: [camera] {key} = {val!r} must be a number")
            return float(val)

        ortho = table.get("orthographic", False)
        if not isinstance(ortho, bool):
            raise InputError(f"{source}: [camera] orthographic must be true or false")
        try:
            if ortho:
                cam = cls.orthographic(width, height, pixel_size=number("pixel_size", 1.0))
            elif "fov_deg" in table or "fx" in table:
                if "fov_deg" in table and "fx" in table:
                    raise InputError(f"{source}: [camera] give fov_deg or fx, not both")
                dist = table.get("distortion", ())
                if not isinstance(dist, (list, tuple)) or not all(
                    isinstance(k, (int, float)) and not isinstance(k, bool) for k in dist
                ):
                    raise InputError(
                        f"{source}: [camera] distortion must be [k1, k2, p1, p2] or "
                        "[k1, k2, p1, p2, k3] (numbers, OpenCV order)"
                    )
                cam = cls.pinhole(
                    width, height, fov_deg=number("fov_deg"), fx=number("fx"),
                    fy=number("fy"), cx=number("cx"), cy=number("cy"), distortion=tuple(dist),
                )  # fmt: skip
            else:
                raise InputError(
                    f"{source}: [camera] needs fov_deg, or fx (pixels), or orthographic = true "
                    "(the frames carry no EXIF focal length)"
                )
            if "look_at" in table:
                if any(k in table for k in ("azimuth_deg", "elevation_deg")):
                    raise InputError(
                        f"{source}: [camera] give look_at or azimuth_deg/elevation_deg, not both"
                    )
                if site is None:
                    raise InputError(
                        f"{source}: [camera] look_at needs the camera's site ([site] or GPS)"
                    )
                target = table["look_at"]
                if not isinstance(target, dict):
                    raise InputError(
                        f"{source}: [camera] look_at must be {{latitude, longitude, altitude}}"
                    )
                return cam.looking_at(site, target, number("roll_deg", 0.0))
            missing = [k for k in ("azimuth_deg", "elevation_deg") if k not in table]
            if missing:
                raise InputError(
                    f"{source}: [camera] missing {' and '.join(missing)} (or give look_at)"
                )
            return cam.oriented(
                number("azimuth_deg"), number("elevation_deg"), number("roll_deg", 0.0)
            )
        except InputError as err:
            msg = str(err)
            raise InputError(
                msg if msg.startswith(source) else f"{source}: [camera] {msg}"
            ) from None

    # ---------------------------------------------------------------- frames

    @property
    def enu_from_camera(self) -> np.ndarray:
        """(3, 3) rotation camera -> ENU (transpose of ``camera_from_enu``)."""
        return self.camera_from_enu.T

    @property
    def orientation_deg(self) -> tuple[float, float, float]:
        """(azimuth, elevation, roll) [deg] of the optical axis."""
        return azimuth_elevation_roll_from_rotation(self.camera_from_enu)

    @property
    def horizontal_fov_deg(self) -> float:
        """Horizontal field of view [deg] of the undistorted pinhole (NaN for orthographic)."""
        if self.model != "pinhole":
            return float("nan")
        return float(np.degrees(2.0 * np.arctan(self.width / (2.0 * self.fx))))

    def enu_to_camera(self, v) -> np.ndarray:
        """Rotate vectors (..., 3) from ENU to the camera frame."""
        return np.asarray(v, dtype=np.float64) @ self.camera_from_enu.T

    def camera_to_enu(self, v) -> np.ndarray:
        """Rotate vectors (..., 3) from the camera frame to ENU."""
        return np.asarray(v, dtype=np.float64) @ self.camera_from_enu

    # ---------------------------------------------------------------- rays

    def pixel_rays(self, u, v) -> np.ndarray:
        """Unit rays (..., 3), camera frame, through pixel coordinates (u, v) [px].

        Rays point from the camera into the scene (the thesis's viewing
        direction v, surface toward camera, is the negative). Orthographic: +z.
        With lens distortion the distortion model is inverted by fixed-point
        iteration; pixels where it does not converge (outside the region where
        the model is invertible) get NaN rays.
        """
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        u, v = np.broadcast_arrays(u, v)
        if self.model == "orthographic":
            rays = np.zeros(u.shape + (3,))
            rays[..., 2] = 1.0
            return rays
        xd = (u - self.cx) / self.fx
        yd = (v - self.cy) / self.fy
        x, y = self._undistort(xd, yd) if self.distortion else (xd, yd)
        rays = np.stack([x, y, np.ones_like(x)], -1)
        return rays / np.linalg.norm(rays, axis=-1, keepdims=True)

    def _distort(self, x, y):
        k1, k2, p1, p2, k3 = (tuple(self.distortion) + (0.0,))[:5]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return xd, yd

    def _undistort(self, xd, yd):
        """Invert `_distort` (as OpenCV's undistortPoints: fixed-point iteration),
        then check the forward model reproduces the input to 1e-3 px."""
        k1, k2, p1, p2, k3 = (tuple(self.distortion) + (0.0,))[:5]
        x, y = xd.copy(), yd.copy()
        with np.errstate(all="ignore"):
            for _ in range(100):
                r2 = x * x + y * y
                radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
                dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
                x = (xd - dx) / radial
                y = (yd - dy) / radial
            fx_, fy_ = self._distort(x, y)
            err = np.hypot((fx_ - xd) * self.fx, (fy_ - yd) * self.fy)
        bad = ~(err < 1e-3)
        x = np.where(bad, np.nan, x)
        y = np.where(bad, np.nan, y)
        return x, y

    def view_rays(self, frame: str = "camera") -> np.ndarray:
        """Per-pixel unit view rays, shape (H, W, 3) float32, C-contiguous.

        Parameters
        ----------
        frame : {"camera", "enu"}
            Frame of the returned rays.
        """
        if frame not in ("camera", "enu"):
            raise ValueError(f"frame must be 'camera' or 'enu', got {frame!r}")
        vv, uu = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        rays = self.pixel_rays(uu, vv)
        if frame == "enu":
            rays = self.camera_to_enu(rays)
        return np.ascontiguousarray(rays, dtype=np.float32)

    # ---------------------------------------------------------------- projection

    def project_points(self, points_cam) -> np.ndarray:
        """Project camera-frame points (..., 3) to pixels (..., 2) [px].

        Pinhole: NaN for points at or behind the camera (z <= 0).
        Orthographic: ``(x / pixel_size + cx, y / pixel_size + cy)``.
        """
        p = np.asarray(points_cam, dtype=np.float64)
        if self.model == "orthographic":
            return np.stack(
                [p[..., 0] / self.pixel_size + self.cx, p[..., 1] / self.pixel_size + self.cy], -1
            )
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(z > 0, p[..., 0] / z, np.nan)
            y = np.where(z > 0, p[..., 1] / z, np.nan)
            if self.distortion:
                x, y = self._distort(x, y)
        return np.stack([self.fx * x + self.cx, self.fy * y + self.cy], -1)

    def project_direction(self, v_enu) -> np.ndarray:
        """Pixel (u, v) [px] where a direction (a point at infinity, e.g. the sun) images.

        Parameters
        ----------
        v_enu : array_like (..., 3)
            Directions in ENU (need not be unit).

        Returns
        -------
        numpy.ndarray (..., 2)
            Pixel coordinates; may lie outside the image (see `in_image`). NaN
            when the direction is behind the camera, and always for an
            orthographic camera (a direction has no image point there).
        """
        d = self.enu_to_camera(v_enu)
        if self.model == "orthographic":
            return np.full(d.shape[:-1] + (2,), np.nan)
        return self.project_points(d)

    def in_image(self, uv) -> np.ndarray:
        """(...,) bool: pixel coordinates fall inside the image (pixel edges included)."""
        uv = np.asarray(uv, dtype=np.float64)
        u, v = uv[..., 0], uv[..., 1]
        with np.errstate(invalid="ignore"):
            return (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)

    def to_dict(self) -> dict:
        """JSON-ready description (intrinsics, orientation [deg], rotation)."""
        az, el, roll = self.orientation_deg
        out = {"model": self.model, "width": self.width, "height": self.height,
               "cx": self.cx, "cy": self.cy}  # fmt: skip
        if self.model == "pinhole":
            out.update(fx=self.fx, fy=self.fy, horizontal_fov_deg=self.horizontal_fov_deg,
                       distortion=list(self.distortion))  # fmt: skip
        else:
            out.update(pixel_size=self.pixel_size)
        out.update(azimuth_deg=az, elevation_deg=el, roll_deg=roll,
                   camera_from_enu=self.camera_from_enu.tolist())  # fmt: skip
        return out

    def __eq__(self, other) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            (self.width, self.height, self.model) == (other.width, other.height, other.model)
            and np.allclose(
                [self.fx, self.fy, self.cx, self.cy, self.pixel_size],
                [other.fx, other.fy, other.cx, other.cy, other.pixel_size],
                equal_nan=True,
            )  # fmt: skip
            and np.allclose(self.camera_from_enu, other.camera_from_enu)
            and self.distortion == other.distortion
        )

    __hash__ = None  # type: ignore[assignment]
