"""Run the fake P3-DX (ARCOS server with a simulated plant) over TCP or a pty.

``p3dx-rt fake-robot --listen tcp://127.0.0.1:8101`` serves one ARCOS client at a time, like
MobileSim; ``p3dx-rt fake-robot --pty`` creates a pseudo-terminal and prints its path as the first
line on stdout (nothing else goes to stdout), for clients that expect a serial port. Logs go to
stderr. SIGTERM / SIGINT stop it cleanly (exit status 0); SIGUSR1 presses / releases the robot's red
STOP button. ``--map``/``--start`` put it in a world, ``--truth-log`` records its true pose per SIP,
``--control FILE`` (a FIFO or a growing file) takes obstacle commands while it runs, one JSON object a
line: ``{"box": "b1", "at": [x1, y1, x2, y2]}`` (mm, map frame; the same name moves it) or
``{"remove": "b1"}``.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--listen",
        metavar="URL",
        default=None,
        help="tcp://HOST[:PORT] to listen on (default tcp://127.0.0.1:8101; no port = 8101; "
        "port 0 picks a free one and prints the URL on stdout)",
    )
    where.add_argument("--pty", action="store_true", help="serve on a new pty; its path is the first stdout line")
    parser.add_argument(
        "--subclass",
        choices=("p3dx-sh", "p3dx"),
        default="p3dx-sh",
        help="SYNC2 subclass: p3dx-sh reports mm, p3dx 0.485 mm units (default p3dx-sh)",
    )
    parser.add_argument("--name", default="FakeP3DX", help="robot name in the SYNC2 reply")
    parser.add_argument(
        "--mass-schedule",
        metavar="SPEC",
        default=None,
        help="payload mass in kg over wall time: '12', '12:16:90' (ramp over 90 s), '10,12@30,16@60'",
    )
    parser.add_argument("--sip-ms", type=int, default=100, help="SIP cycle in ms (default 100)")
    parser.add_argument("--watchdog-ms", type=int, default=2000, help="ARCOS watchdog in ms (default 2000)")
    parser.add_argument("--seed", type=int, default=None, help="seed for noise")
    parser.add_argument("--noise", type=float, default=0.0, metavar="MM", help="sonar range noise sigma in mm")
    parser.add_argument(
        "--odom-noise", type=float, default=0.0, metavar="M_S", help="encoder speed noise sigma in m/s (odometry drift)"
    )
    parser.add_argument(
        "--slip",
        type=float,
        default=0.0,
        metavar="FRACTION",
        help="wheel slip: torque lost and left encoder over-reading (e.g. 0.02)",
    )
    parser.add_argument(
        "--map",
        metavar="FILE",
        default=None,
        help="world: an ARIA/MobileSim .map file, the simple 'line'/'box' format, or an example "
        "map by name (corridor, room_box, doorway)",
    )
    parser.add_argument(
        "--start",
        nargs=3,
        type=float,
        metavar=("X", "Y", "TH"),
        default=None,
        help="true start pose in the map: mm, mm, deg (default 0 0 0)",
    )
    parser.add_argument(
        "--truth-log",
        metavar="FILE",
        default=None,
        help="append one JSON line of ground truth (map frame) per SIP, flushed per line",
    )
    parser.add_argument(
        "--sonar",
        choices=("auto", "ideal", "p3dx"),
        default="auto",
        help="sonar model: p3dx (firing order, +-15 deg beam; default with a .map) or ideal",
    )
    parser.add_argument(
        "--sonar-dropout",
        type=float,
        default=0.0,
        metavar="P",
        help="probability that a sonar reading is lost (reads 5000 mm)",
    )
    parser.add_argument(
        "--control",
        metavar="FILE",
        default=None,
        help="read obstacle commands (JSON lines) from this FIFO/file while running",
    )
    parser.add_argument(
        "--wheel-diameter-mismatch",
        type=float,
        default=0.0,
        metavar="F",
        help="(right - left) wheel diameter / nominal, e.g. 0.01 = 1 %% (odometry calibration error)",
    )
    parser.add_argument(
        "--wheelbase-error",
        type=float,
        default=0.0,
        metavar="F",
        help="true wheelbase / the firmware's nominal one - 1, e.g. 0.02 = 2 %%",
    )
    parser.add_argument("--trans-accel", type=int, default=300, help="mm/s^2 (default 300, MobileSim-like)")
    parser.add_argument("--rot-accel", type=int, default=100, help="deg/s^2 (default 100, MobileSim-like)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))


def _listen_address(url: str) -> tuple[str, int]:
    """``tcp://HOST[:PORT]`` -> (host, port), 8101 without a port; unlike a client URL, port 0 (any free) is allowed."""
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    try:
        port, bad_port = parts.port, False
    except ValueError:
        port, bad_port = None, True
    if parts.scheme != "tcp" or not parts.hostname or parts.path not in ("", "/") or bad_port:
        raise ValueError(f"--listen needs tcp://HOST[:PORT] (e.g. tcp://127.0.0.1:8101), got {url!r}")
    return parts.hostname, DEFAULT_PORT if port is None else port


DEFAULT_PORT = 8101


def apply_control(robot: object, line: str) -> str:
    """One ``--control`` line -> the world changed; ValueError (and no change) on bad input."""
    import json

    try:
        msg = json.loads(line)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON: {exc.msg}") from None
    world = robot.world  # type: ignore[attr-defined]
    if isinstance(msg, dict) and set(msg) == {"box", "at"} and isinstance(msg["at"], list) and len(msg["at"]) == 4:
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in msg["at"]):
            raise ValueError("'at' must be four numbers (mm)")
        world.set_box(str(msg["box"]), *msg["at"])
        return f"box {msg['box']} at {msg['at']}"
    if isinstance(msg, dict) and set(msg) == {"remove"}:
        return f"removed {msg['remove']}" if world.remove(str(msg["remove"])) else f"no obstacle {msg['remove']!r}"
    raise ValueError('expected {"box": NAME, "at": [x1, y1, x2, y2]} or {"remove": NAME}')


def run(args: argparse.Namespace) -> int:
    import asyncio
    import logging
    import signal
    import sys

    from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer

    logging.basicConfig(
        stream=sys.stderr,
        level=logging.getLevelNamesMapping()[args.log_level],
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    log = logging.getLogger("p3dx_rt.fake_robot")
    try:
        config = FakeRobotConfig(
            name=args.name,
            subclass=args.subclass,
            sip_ms=args.sip_ms,
            watchdog_ms=args.watchdog_ms,
            mass=args.mass_schedule,
            seed=args.seed,
            sonar_noise_mm=args.noise,
            slip=args.slip,
            odom_noise=args.odom_noise,
            map_path=args.map,
            trans_accel=args.trans_accel,
            start=tuple(args.start) if args.start else (0.0, 0.0, 0.0),
            truth_log=args.truth_log,
            sonar_model=args.sonar,
            sonar_dropout=args.sonar_dropout,
            trans_decel=args.trans_accel,
            rot_accel=args.rot_accel,
            rot_decel=args.rot_accel,
            wheel_diameter_mismatch=args.wheel_diameter_mismatch,
            wheelbase_error=args.wheelbase_error,
        )
        host, port = "127.0.0.1", 8101
        if not args.pty and args.listen is not None:
            host, port = _listen_address(args.listen)
    except (ValueError, OSError) as exc:
        print(f"p3dx-rt fake-robot: {exc}", file=sys.stderr)
        return 2

    async def main() -> int:
        robot = FakeRobot(config)
        server = FakeRobotServer(robot)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)

        def toggle_stop_button() -> None:
            if robot.stop_button:
                robot.release_stop_button()
            else:
                robot.press_stop_button()
            log.warning("STOP button %s", "pressed" if robot.stop_button else "released")

        loop.add_signal_handler(signal.SIGUSR1, toggle_stop_button)
        control_task = None
        if args.control:
            control_task = loop.create_task(_follow_control(args.control, robot, log, stop))
        try:
            if args.pty:
                path = await server.serve_pty()
                sys.stdout.write(path + "\n")
                sys.stdout.flush()
                log.info("fake robot %s (%s) on pty %s", config.name, config.subclass, path)
            else:
                h, p = await server.serve_tcp(host, port)
                if port == 0:
                    sys.stdout.write(f"tcp://{h}:{p}\n")
                    sys.stdout.flush()
                log.info("fake robot %s (%s) listening on tcp://%s:%d", config.name, config.subclass, h, p)
        except OSError as exc:
            log.error("cannot start: %s", exc)
            await server.aclose()
            return 1
        try:
            while not stop.is_set():
                try:
                    await asyncio.wait_for(stop.wait(), 10.0)
                except TimeoutError:
                    s = robot.stats()
                    log.info(
                        "sessions=%d sips=%d watchdog_trips=%d mass=%.2f kg state=%s",
                        s["sessions"],
                        s["sips_sent"],
                        s["watchdog_trips"],
                        robot.plant.mass_kg,
                        s["conn"],
                    )
        finally:
            log.info("stopping")
            if control_task is not None:
                control_task.cancel()
            await server.aclose()
        return 0

    return asyncio.run(main())


async def _follow_control(path: str, robot: object, log: object, stop: object) -> None:
    """Apply ``--control`` lines as they appear (a FIFO or an appended file), without blocking the loop."""
    import asyncio
    import os

    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    buf = b""
    try:
        while True:
            try:
                chunk = os.read(fd, 4096)
            except BlockingIOError:
                chunk = b""
            if not chunk:
                await asyncio.sleep(0.02)
                continue
            buf += chunk
            if len(buf) > 65536:  # a runaway line: drop it rather than grow without bound
                buf = b""
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                if line.strip():
                    try:
                        log.info("control: %s", apply_control(robot, line.decode(errors="replace")))  # type: ignore[attr-defined]
                    except ValueError as exc:
                        log.warning("control: ignored %r: %s", line[:80], exc)  # type: ignore[attr-defined]
    finally:
        os.close(fd)
