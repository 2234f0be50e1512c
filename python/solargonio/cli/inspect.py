"""``solargonio inspect``: what solargonio reads from a timelapse folder, frame by frame.

Calls `solargonio.timelapse.load_timelapse` (metadata only, plus the first
frame's pixels) and draws two PNGs with matplotlib (Agg): the sun's path
projected over the first frame, and the sun's azimuth / elevation against
time. Holds no algorithm of its own.
"""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import numpy as np


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "inspect",
        help="per-frame times, sun position, exposure and warnings of a timelapse folder",
        description=(
            "Read FOLDER as a timelapse (frames/ or top level, scene.toml, frames.csv, "
            "EXR/EXIF metadata) and list, per frame, the UTC and local capture time and "
            "its source, the sun's azimuth and elevation, the relative exposure and where "
            "the sun projects in the image, then every warning. With --out, write "
            "sun_path.png (the sun over the first frame), sun_azel.png (azimuth and "
            "elevation against time) and inspect.json."
        ),
    )
    p.add_argument("folder", type=Path, metavar="FOLDER")
    p.add_argument("--out", type=Path, default=None, help="folder for the PNGs and inspect.json")
    p.add_argument(
        "--filename-pattern",
        default=None,
        help="time from file names, e.g. 'IMG_%%Y%%m%%d_%%H%%M%%S' (directives %%Y %%m %%d "
        "%%H %%M %%S %%f %%z %%s %%j, * = any text)",
    )
    p.add_argument(
        "--utc-offset",
        default=None,
        help="offset or zone for timestamps without one (+02:00, Europe/Berlin; "
        "write --utc-offset=-07:00 for negative offsets)",
    )
    p.add_argument(
        "--min-sun-elevation",
        type=float,
        default=5.0,
        help="skip frames with the sun lower than this [deg] (default 5)",
    )
    p.add_argument("--color", default=None, help="transfer curve: auto, linear, srgb or a gamma")
    p.add_argument("--json", action="store_true", help="print JSON on stdout")
    p.set_defaults(func=run)


def _frame_rows(tl) -> list[dict]:
    rows = []
    uv = tl.sun_pixels
    inside = tl.camera.in_image(uv) if tl.camera is not None else np.zeros(len(tl), bool)
    for i, meta in enumerate(tl.metadata):
        finite = bool(np.all(np.isfinite(uv[i])))
        rows.append(
            {
                "file": str(meta.path.relative_to(tl.folder))
                if meta.path.is_relative_to(tl.folder)
                else str(meta.path),
                "utc": np.datetime_as_string(tl.times_utc[i], unit="ms") + "Z",
                "local": tl.times[i].isoformat(timespec="milliseconds"),
                "time_source": meta.time_source,
                "sun_azimuth_deg": round(float(tl.sun_azimuth_deg[i]), 4),
                "sun_elevation_deg": round(float(tl.sun_elevation_deg[i]), 4),
                "exposure": float(tl.exposure[i]),
                "exposure_time_s": meta.exposure_time_s,
                "f_number": meta.f_number,
                "iso": meta.iso,
                "white_balance": meta.white_balance,
                "exposure_mode": meta.exposure_mode,
                "sun_pixel": [round(float(uv[i, 0]), 2), round(float(uv[i, 1]), 2)]
                if finite
                else None,
                "sun_in_image": bool(inside[i]) if finite else False,
            }
        )
    return rows


def _summary(tl, rows, outputs) -> dict:
    g = tl.path_geometry
    return {
        "folder": str(tl.folder),
        "n_frames": len(tl),
        "n_skipped": len(tl.skipped),
        "image": {"width": tl.image_shape[1], "height": tl.image_shape[0]},
        "site": {
            "latitude": tl.site.latitude,
            "longitude": tl.site.longitude,
            "altitude": tl.site.altitude,
            "source": tl.site_source,
        },
        "camera": tl.camera.to_dict() if tl.camera is not None else None,
        "color": tl.color,
        "color_encodings": sorted(set(tl.color_encodings)),
        "frames": rows,
        "skipped": [{"file": str(p), "reason": r} for p, r in tl.skipped],
        "sun_path": None
        if g is None
        else {
            "frame": "camera" if tl.camera is not None else "enu",
            "pole": [float(x) for x in g.pole],
            "offset_deg": g.offset_deg,
            "condition": g.condition,
            "offset_condition": g.offset_condition,
            "arc_deg": g.arc_deg,
            "rms_plane_residual_deg": g.rms_plane_residual_deg,
            "ambiguous": g.ambiguous,
            "offset_confounded": g.offset_confounded,
            "threshold": g.threshold,
        },
        "warnings": list(tl.warnings),
        "notes": list(tl.notes),
        "outputs": outputs,
    }


def run(args) -> int:
    from solargonio.timelapse import load_timelapse

    tl = load_timelapse(
        args.folder,
        filename_pattern=args.filename_pattern,
        min_sun_elevation_deg=args.min_sun_elevation,
        color=args.color,
        utc_offset=args.utc_offset,
        require_camera=False,
        pixels=False,
    )
    rows = _frame_rows(tl)
    outputs: list[str] = []
    if args.out is not None:
        outputs = _write_outputs(tl, rows, args.out)
    summary = _summary(tl, rows, outputs)
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
        return 0
    _print_table(tl, rows, summary)
    return 0


def _print_table(tl, rows, summary) -> None:
    from solargonio.cli.sun import format_site

    site = tl.site
    print(f"{tl.folder}: {len(tl)} frame(s) used, {len(tl.skipped)} skipped")
    print(f"site {format_site(site.latitude, site.longitude, site.altitude)} ({tl.site_source})")
    if tl.camera is not None:
        cam = summary["camera"]
        kind = (
            f"pinhole fx {cam['fx']:.1f} px (hfov {cam['horizontal_fov_deg']:.2f} deg)"
            if cam["model"] == "pinhole"
            else f"orthographic, pixel size {cam['pixel_size']:g} scene units"
        )
        print(
            f"camera {cam['width']}x{cam['height']} {kind}; axis azimuth "
            f"{_deg(cam['azimuth_deg'])} deg, elevation {_deg(cam['elevation_deg'])} deg, "
            f"roll {_deg(cam['roll_deg'])} deg"
        )
    else:
        print("camera: none (no [camera] in scene.toml)")
    head = (
        f"{'#':>3} {'file':<24} {'UTC':<24} {'local':<30} {'source':<12} {'azimuth':>8} "
        f"{'elev':>7} {'exposure':>9} {'sun u':>8} {'sun v':>8}"
    )
    print(head)
    for i, row in enumerate(rows):
        if row["sun_pixel"] is None:
            u = v = "-"
            where = (
                " (behind camera)" if tl.camera is not None and tl.camera.model == "pinhole" else ""
            )
        else:
            u, v = (f"{x:.1f}" for x in row["sun_pixel"])
            where = "" if row["sun_in_image"] else " (outside)"
        print(
            f"{i:>3} {row['file'][-24:]:<24} {row['utc']:<24} {row['local']:<30} "
            f"{_short(row['time_source']):<12} {row['sun_azimuth_deg']:>8.3f} "
            f"{row['sun_elevation_deg']:>7.3f} {row['exposure']:>9.4g} {u:>8} {v:>8}{where}"
        )
    for path, reason in tl.skipped:
        print(f"skipped {path.name}: {reason}")
    g = summary["sun_path"]
    if g is not None:
        verdict = "two-fold ambiguous normals" if g["ambiguous"] else "unique normals"
        print(
            f"sun path: offset {g['offset_deg']:.2f} deg, arc {g['arc_deg']:.1f} deg, "
            f"condition {g['condition']:.3f} (threshold {g['threshold']:.3f}): {verdict}"
        )
    for note in tl.notes:
        print(f"note: {note}")
    for warning in tl.warnings:
        print(f"warning: {warning}")
    for out in summary["outputs"]:
        print(f"wrote {out}")


def _deg(value: float) -> str:
    return f"{round(value, 2) + 0.0:.2f}"  # + 0.0 turns -0.0 into 0.0


def _short(source: str | None) -> str:
    return {
        "frames.csv": "frames.csv",
        "EXR capDate": "EXR",
        "EXIF DateTimeOriginal": "EXIF",
        "filename pattern": "file name",
    }.get(source or "", str(source))


# ----------------------------------------------------------------------------- plots


def _write_outputs(tl, rows, out: Path) -> list[str]:
    from solargonio._atomic import OutputDir

    with OutputDir(out) as staging:
        _plot_path(tl, staging / "sun_path.png")
        _plot_azel(tl, staging / "sun_azel.png")
        outputs = [str(out / n) for n in ("sun_path.png", "sun_azel.png", "inspect.json")]
        (staging / "inspect.json").write_text(
            json.dumps(_summary(tl, rows, outputs), indent=2, default=str)
        )
    return outputs


def _figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _preview(tl) -> np.ndarray:
    from solargonio.io import linear_to_srgb, read_image

    image = read_image(tl.paths[0], color=tl.color if tl.color is not None else "auto")
    pixels = np.nan_to_num(image.pixels, nan=0.0, posinf=0.0, neginf=0.0)
    white = float(np.percentile(pixels, 99.5)) or 1.0
    return np.clip(linear_to_srgb(np.clip(pixels / white, 0.0, 1.0)), 0.0, 1.0)


def _plot_path(tl, path: Path) -> None:
    from solargonio.sun import sun_position

    projectable = tl.camera is not None and tl.camera.model == "pinhole"
    aspect = tl.image_shape[0] / tl.image_shape[1]
    fig = _figure(7.0, 7.0 * aspect + 0.8) if projectable else _figure(10.0, max(4.0, 5.0 * aspect))
    ax = fig.add_subplot(1, 1, 1)
    height, width = tl.image_shape
    ax.imshow(_preview(tl), extent=(-0.5, width - 0.5, height - 0.5, -0.5), interpolation="nearest")
    ax.set_title(f"sun over {tl.paths[0].name} ({len(tl)} frames)")
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")
    if projectable:
        # The whole day's path (5 min steps, sun above the horizon), then the frames.
        t0 = tl.times[0].astimezone(dt.timezone.utc)
        day0 = dt.datetime.combine(tl.times[0].date(), dt.time(0), tzinfo=tl.times[0].tzinfo)
        day = [day0 + dt.timedelta(minutes=5 * i) for i in range(289)]
        pos = sun_position(day, *tl.site.as_tuple())
        up = pos.elevation_deg > 0
        curve = tl.camera.project_direction(pos.enu)
        curve[~up] = np.nan
        ax.plot(curve[:, 0], curve[:, 1], "--", color="orange", lw=1, label=f"{t0.date()} path")
        uv = tl.sun_pixels
        ax.scatter(uv[:, 0], uv[:, 1], c=np.arange(len(tl)), cmap="viridis", s=28,
                   edgecolors="white", linewidths=0.6, label="frames", zorder=3)  # fmt: skip
        if tl.skipped_metadata:
            skipped_times = [m.time for m in tl.skipped_metadata]
            spos = sun_position(skipped_times, *tl.site.as_tuple())
            suv = tl.camera.project_direction(spos.enu)
            ax.scatter(suv[:, 0], suv[:, 1], facecolors="none", edgecolors="red", s=28,
                       label="skipped (sun low)", zorder=3)  # fmt: skip
        finite = uv[np.all(np.isfinite(uv), axis=1)]
        lo = np.minimum([-0.5, -0.5], finite.min(axis=0) - 10) if finite.size else [-0.5, -0.5]
        hi = (np.maximum([width - 0.5, height - 0.5], finite.max(axis=0) + 10)
              if finite.size else [width - 0.5, height - 0.5])  # fmt: skip
        # Show off-frame sun positions, but not further than one image size away.
        lo = np.maximum(lo, [-width, -height])
        hi = np.minimum(hi, [2 * width, 2 * height])
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(hi[1], lo[1])
        ax.add_patch(_frame_rect(width, height))
        outside = int(np.sum(~tl.camera.in_image(uv)))
        if outside:
            ax.text(0.01, 0.01, f"{outside} of {len(tl)} sun positions outside the frame",
                    transform=ax.transAxes, color="white", fontsize=8, va="bottom")  # fmt: skip
        ax.legend(loc="upper right", fontsize=7)
    else:
        # No image position for the sun: show its path on the sky instead (polar
        # chart, north up, east right, zenith at the centre).
        reason = "no camera" if tl.camera is None else "orthographic camera"
        ax.set_position([0.05, 0.1, 0.5, 0.8])
        ax.text(0.5, 0.02, f"{reason}: the sun has no image position",
                transform=ax.transAxes, ha="center", va="bottom", color="white", fontsize=8)  # fmt: skip
        sky = fig.add_axes([0.6, 0.15, 0.37, 0.7], projection="polar")
        sky.set_theta_zero_location("N")
        sky.set_theta_direction(1)  # the chart is a view up at the sky: east on the left
        sky.set_rlim(0, 90)
        sky.set_yticks([30, 60, 90], labels=["60", "30", "0"], fontsize=7)
        sky.scatter(np.radians(tl.sun_azimuth_deg), 90 - tl.sun_elevation_deg,
                    c=np.arange(len(tl)), cmap="viridis", s=16)  # fmt: skip
        sky.set_xticks(np.radians([0, 90, 180, 270]), labels=["N", "E", "S", "W"])
        sky.set_title("sun on the sky, seen from below (elevation rings)", fontsize=9)
        return _save(fig, path)
    return _save(fig, path)


def _save(fig, path: Path) -> None:
    if not any(a.name == "polar" for a in fig.axes):  # hand-placed axes stay as they are
        fig.tight_layout()
    fig.savefig(path)


def _frame_rect(width, height):
    from matplotlib.patches import Rectangle

    return Rectangle((-0.5, -0.5), width, height, fill=False, edgecolor="white", lw=0.8)


def _plot_azel(tl, path: Path) -> None:
    from solargonio.sun import sun_position

    fig = _figure(7.5, 5.0)
    ax_az = fig.add_subplot(2, 1, 1)
    ax_el = fig.add_subplot(2, 1, 2, sharex=ax_az)
    tz = tl.times[0].tzinfo
    local = [t.astimezone(tz).replace(tzinfo=None) for t in tl.times]
    # The continuous path from the first to the last frame (2 min steps) behind the frames.
    first, last = tl.times[0], tl.times[-1]
    n_steps = max(2, int((last - first).total_seconds() // 120) + 1)
    span = [first + (last - first) * (k / (n_steps - 1)) for k in range(n_steps)]
    if (last - first).total_seconds() <= 3 * 86400:
        cont = sun_position(span, *tl.site.as_tuple())
        clocal = [t.astimezone(tz).replace(tzinfo=None) for t in span]
        ax_az.plot(clocal, cont.azimuth_deg, "-", color="0.7", lw=1, label="sun")
        ax_el.plot(clocal, cont.elevation_deg, "-", color="0.7", lw=1, label="sun")
    ax_az.plot(local, tl.sun_azimuth_deg, "o", ms=3, label="frames")
    ax_el.plot(local, tl.sun_elevation_deg, "o", ms=3, label="frames")
    if tl.skipped_metadata:
        times = [m.time for m in tl.skipped_metadata]
        spos = sun_position(times, *tl.site.as_tuple())
        slocal = [t.astimezone(tz).replace(tzinfo=None) for t in times]
        ax_az.plot(slocal, spos.azimuth_deg, "x", color="red", label="skipped")
        ax_el.plot(slocal, spos.elevation_deg, "x", color="red", label="skipped")
    ax_el.axhline(0.0, color="grey", lw=0.8)
    ax_az.set_ylabel("azimuth [deg from N]")
    ax_el.set_ylabel("elevation [deg]")
    ax_el.set_xlabel(f"local time (UTC{tl.times[0].strftime('%z')})")
    ax_az.set_title(f"sun at {tl.site.latitude:.4f}, {tl.site.longitude:.4f}")
    ax_az.legend(fontsize=7)
    ax_az.grid(alpha=0.3)
    ax_el.grid(alpha=0.3)
    fig.autofmt_xdate()
    fig.tight_layout()
    fig.savefig(path)
