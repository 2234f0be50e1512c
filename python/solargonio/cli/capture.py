"""``solargonio capture outdoor|rig``: timed outdoor capture and indoor rig control."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from solargonio.errors import InputError

EXIT_DISK_FULL = 3


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "capture",
        help="capture a timelapse outdoors or drive the indoor rig",
        description="Capture the folders `solargonio run` and `solargonio indoor` read. "
        "Exit codes: 0 done (or stopped by SIGINT/SIGTERM after the frame in flight), 2 bad input, 3 disk full.",
    )
    modes = parser.add_subparsers(dest="mode", metavar="MODE")
    modes.required = True

    outdoor = modes.add_parser(
        "outdoor", help="frames at fixed wall-clock slots while the sun is up"
    )
    outdoor.add_argument(
        "--site", required=True, help="LAT,LON[,ALT] in degrees north, degrees east, metres"
    )
    outdoor.add_argument(
        "--every", default="15m", help="period between frames, e.g. 30s, 15m, 1h (default 15m)"
    )
    outdoor.add_argument(
        "--min-sun-elevation",
        type=float,
        default=5.0,
        help="capture only with the sun at least this high [deg] (default 5)",
    )
    span = outdoor.add_mutually_exclusive_group()
    span.add_argument(
        "--days",
        type=float,
        default=None,
        help="capture for this many days from --from (default 1)",
    )
    span.add_argument("--until", default=None, help="end time, ISO 8601 with offset")
    outdoor.add_argument(
        "--from", dest="start", default=None, help="start time, ISO 8601 with offset (default now)"
    )
    outdoor.add_argument(
        "--simulate",
        action="store_true",
        help="run the schedule on a fast virtual clock (a day in seconds)",
    )
    outdoor.add_argument(
        "--azimuth",
        type=float,
        default=None,
        help="camera optical axis, clockwise from true north [deg] (required; sim: noon sun behind the camera)",
    )
    outdoor.add_argument(
        "--elevation",
        type=float,
        default=None,
        help="camera optical axis above the horizon [deg] (required; sim: -20)",
    )
    outdoor.add_argument("--roll", type=float, default=0.0, help="camera roll [deg]")
    outdoor.add_argument(
        "--fov",
        type=float,
        default=None,
        help="horizontal field of view [deg] (default 40; sim: orthographic)",
    )
    _camera_args(outdoor)
    outdoor.set_defaults(func=run_outdoor)

    rig = modes.add_parser("rig", help="step the indoor rig's light through rig.toml's angles")
    rig.add_argument(
        "--rig",
        required=True,
        help="rig.toml with [light] angles_deg (or start_deg, step_deg, count)",
    )
    rig.add_argument(
        "--rig-port",
        default="sim",
        help="serial port or pyserial URL of the rig controller, or 'sim' (default)",
    )
    rig.add_argument("--baud", type=int, default=115200)
    rig.add_argument(
        "--settle", type=float, default=0.5, help="wait after the light stops before the frame [s]"
    )
    rig.add_argument("--tolerance", type=float, default=0.2, help="accepted position error [deg]")
    _camera_args(rig)
    rig.set_defaults(func=run_rig)


def _camera_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--camera",
        required=True,
        choices=["sim", "opencv", "gphoto2", "command"],
        help="capture backend",
    )
    parser.add_argument(
        "--device", default=None, help="opencv: device index or URL (default 0); gphoto2: --port"
    )
    parser.add_argument(
        "--camera-command",
        default=None,
        help="command backend: template with {path}, e.g. 'libcamera-still -n -o {path}'",
    )
    parser.add_argument(
        "--format",
        default=None,
        choices=["png", "jpg", "exr"],
        help="frame format (default: png; sim: exr)",
    )
    parser.add_argument(
        "--exposure",
        type=float,
        default=None,
        help="opencv: manual exposure in the driver's units (locks AE and AWB)",
    )
    parser.add_argument(
        "--timeout", type=float, default=60.0, help="watchdog limit for one camera call [s]"
    )
    parser.add_argument("--retries", type=int, default=3, help="attempts per frame after the first")
    parser.add_argument(
        "--size", type=int, default=72, help="sim: image height in pixels (width is 4/3 of it)"
    )
    parser.add_argument("--out", required=True, help="the folder to write (resumed if it exists)")
    parser.add_argument(
        "--json", action="store_true", help="print a machine-readable summary on stdout"
    )


def _parse_site(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError as err:
        raise InputError(
            f"--site: cannot read {text!r}; use LAT,LON[,ALT], e.g. 40.44,-79.99,250"
        ) from err
    if len(parts) not in (2, 3):
        raise InputError(f"--site: expected LAT,LON[,ALT], got {text!r}")
    lat, lon = parts[0], parts[1]
    if not -90 <= lat <= 90 or not -180 <= lon <= 180:
        raise InputError(
            f"--site: latitude must be in [-90, 90] and longitude in [-180, 180], got {text!r}"
        )
    return lat, lon, parts[2] if len(parts) == 3 else 0.0


def _camera_factory(args, site, geometry, clock, light=None, planned=None):
    from solargonio.capture import CommandCamera, GPhoto2Camera, OpenCVCamera

    fmt = args.format
    if args.camera == "sim":
        from solargonio.capture.simulated import SimulatedCamera, SimulatedRigCamera

        if light is not None:
            return lambda: SimulatedRigCamera(light, clock, size=args.size, fmt=fmt or "exr")
        cache: dict = {}
        return lambda: SimulatedCamera(
            site, geometry, clock, size=args.size, fmt=fmt or "exr", planned=planned, cache=cache
        )
    if fmt == "exr":
        raise InputError(
            f"--format exr: only the sim camera writes EXR; --camera {args.camera} writes png or jpg"
        )
    if args.camera == "opencv":
        source = args.device if args.device is not None else "0"
        source = int(source) if source.isdigit() else source
        return lambda: OpenCVCamera(source, fmt=fmt or "png", exposure=args.exposure, site=site)
    if args.camera == "gphoto2":
        return lambda: GPhoto2Camera(port=args.device, fmt=fmt or "jpg", timeout_s=args.timeout)
    if not args.camera_command:
        raise InputError("--camera command needs --camera-command 'TEMPLATE with {path}'")
    probe = CommandCamera(args.camera_command, fmt=fmt or "jpg", timeout_s=args.timeout)
    return lambda: CommandCamera(probe.template, fmt=fmt or "jpg", timeout_s=args.timeout)


def _install_stop_handlers(stop: threading.Event) -> None:
    def handler(signum, frame):
        if not stop.is_set():
            print(
                f"solargonio: {signal.Signals(signum).name}: finishing the frame in flight, then stopping",
                file=sys.stderr,
            )
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def _finish(args, summary, extra: dict) -> int:

    result = {"out": str(args.out), **extra, **summary.as_dict()}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        line = f"captured {summary.taken} frame(s), missed {summary.missed}"
        if summary.skipped_done:
            line += f", {summary.skipped_done} already recorded (resumed)"
        print(line + f" -> {args.out}")
        if summary.missed or summary.faults:
            print(f"  see {args.out}/missed.csv and {args.out}/capture.log")
    if summary.stopped == "disk full":
        print(
            f"solargonio: error: disk full in {args.out}; free some space and run the same command again to resume",
            file=sys.stderr,
        )
        return EXIT_DISK_FULL
    return 0


def run_outdoor(args) -> int:
    from solargonio import progress
    from solargonio.capture import (
        CameraGeometry,
        FaultPolicy,
        SystemClock,
        VirtualClock,
        capture_outdoor,
    )
    from solargonio.capture.schedule import parse_time

    site = _parse_site(args.site)
    start = parse_time(args.start, "--from") if args.start else None
    end = parse_time(args.until, "--until") if args.until else None
    if args.simulate:
        from datetime import datetime, timezone

        clock = VirtualClock(start or datetime.now(timezone.utc))
    else:
        clock = SystemClock()
    if args.camera == "sim":
        from solargonio.capture.simulated import default_azimuth_deg

        azimuth = (
            args.azimuth
            if args.azimuth is not None
            else default_azimuth_deg(site, start or clock.now())
        )
        elevation = args.elevation if args.elevation is not None else -20.0
        geometry = CameraGeometry(
            azimuth, elevation, args.roll, args.fov, orthographic=args.fov is None
        )
    else:
        missing = [name for name in ("azimuth", "elevation", "fov") if getattr(args, name) is None]
        if missing:
            raise InputError(
                f"capture outdoor: give the camera's {', '.join('--' + m for m in missing)}; "
                "the pipeline needs them to know where the sun is in the image"
            )
        geometry = CameraGeometry(args.azimuth, args.elevation, args.roll, args.fov)
    planned: list = []
    factory = _camera_factory(args, site, geometry, clock, planned=planned)
    stop = threading.Event()
    _install_stop_handlers(stop)
    bar = None

    def on_plan(plan):
        nonlocal bar
        planned[:] = plan.slots
        if not args.json:
            print(plan.summary())
        bar = progress.stage_bar("capture", total=len(plan.slots), unit="frame")

    def on_frame(done, total):
        if bar is not None:
            bar.n = done
            bar.refresh()

    policy = FaultPolicy(timeout_s=args.timeout, retries=args.retries)
    color = (
        "linear" if (args.format or ("exr" if args.camera == "sim" else "png")) == "exr" else "srgb"
    )
    try:
        plan, summary = capture_outdoor(
            args.out,
            site,
            factory,
            geometry,
            every=args.every,
            start=start,
            end=end,
            days=args.days,
            min_sun_elevation_deg=args.min_sun_elevation,
            clock=clock,
            stop=stop,
            policy=policy,
            color=color,
            on_plan=on_plan,
            on_frame=on_frame,
        )
    finally:
        if bar is not None:
            bar.close()
    return _finish(args, summary, {"plan": plan.as_dict()})


def run_rig(args) -> int:
    from solargonio import progress
    from solargonio.capture import (
        FaultPolicy,
        SerialRig,
        SimulatedRig,
        SystemClock,
        capture_rig,
        load_rig_angles,
    )

    clock = SystemClock()
    angles, rig_data = load_rig_angles(args.rig)
    rig = (
        SimulatedRig(clock)
        if args.rig_port == "sim"
        else SerialRig(args.rig_port, baudrate=args.baud)
    )
    factory = _camera_factory(args, None, None, clock, light=rig)
    stop = threading.Event()
    _install_stop_handlers(stop)
    bar = progress.stage_bar("rig", total=len(angles), unit="frame")

    def on_frame(done, total):
        bar.n = done
        bar.refresh()

    color = (
        "linear" if (args.format or ("exr" if args.camera == "sim" else "png")) == "exr" else "srgb"
    )
    try:
        _, summary = capture_rig(
            args.out,
            args.rig,
            factory,
            rig,
            clock=clock,
            stop=stop,
            policy=FaultPolicy(timeout_s=args.timeout, retries=args.retries),
            settle_s=args.settle,
            tolerance_deg=args.tolerance,
            color=color,
            on_frame=on_frame,
        )
    finally:
        bar.close()
    return _finish(args, summary, {"angles": len(angles)})
