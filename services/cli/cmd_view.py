"""A live Foxglove view of a robot: `p3dx-rt view --robot ID [--listen 127.0.0.1:8765]`, or of a
recording: `p3dx-rt view FILE.mcap [--rate N]`. Open Foxglove, "Open connection", Foxglove
WebSocket, ws://127.0.0.1:8765, and load deploy/foxglove/p3dx-rt.json as the layout. Clients may
offer either subprotocol name, `foxglove.sdk.v1` (Foxglove, current Lichtblick) or
`foxglove.websocket.v1` (`@foxglove/ws-protocol`, older Lichtblick, roslibjs-foxglove).

A separate process rather than part of the service: the service's loop carries no WebSocket server
and no per-client encoding, the view reaches the robot through Zenoh like `watch` (so the Zenoh ACL's
viewer role applies), and it can run on the operator's machine. View-only.
"""

from __future__ import annotations

import argparse
import ipaddress
import re
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

OK, USAGE, NO_ANSWER = 0, 2, 3
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from p3dx_rt.services.cli.options import add_zenoh_arguments

    parser.add_argument(
        "file", nargs="?", default=None, help="serve a recording (.mcap/.jsonl) instead of a live robot"
    )
    parser.add_argument("--robot", default="p3dx", metavar="ID", help="robot id (default p3dx)")
    parser.add_argument(
        "--listen",
        default="127.0.0.1:8765",
        metavar="HOST:PORT",
        help="Foxglove WebSocket address (default 127.0.0.1:8765; port 0 = any free port)",
    )
    parser.add_argument("--rate", default="1", help="with FILE: replay speed, 1 (recorded timing), N times or max")
    parser.add_argument(
        "--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: until Ctrl-C/SIGTERM)"
    )
    add_zenoh_arguments(parser)


def parse_listen(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--listen {text!r}: HOST:PORT, e.g. 127.0.0.1:8765")
    return host.strip("[]"), int(port)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def run(args: argparse.Namespace) -> int:
    from p3dx_rt.services.data import foxglove_view as fv

    try:
        host, port = parse_listen(args.listen)
    except ValueError as exc:
        print(f"p3dx-rt view: {exc}", file=sys.stderr)
        return USAGE
    if not _ID.match(args.robot):
        print(f"p3dx-rt view: --robot {args.robot!r}: letters, digits, _ . - only", file=sys.stderr)
        return USAGE
    if args.file is not None and not Path(args.file).is_file():
        print(f"p3dx-rt view: no such file {args.file}", file=sys.stderr)
        return USAGE
    if not _is_loopback(host):
        print(
            f"p3dx-rt view: warning: listening on {host}: anyone who reaches it sees the robot's data "
            "(the Foxglove WebSocket has no authentication)",
            file=sys.stderr,
        )
    halt = threading.Event()
    old = signal.signal(signal.SIGTERM, lambda *_: halt.set())
    try:
        if args.file:
            return _serve_file(args, fv, host, port, halt)
        return _serve_live(args, fv, host, port, halt)
    except KeyboardInterrupt:
        return OK
    finally:
        signal.signal(signal.SIGTERM, old)


def _start(fv: Any, view: Any, host: str, port: int) -> Any:
    server = fv.start_server(view, host, port)
    print(
        f"Foxglove view of {view.robot_id} on ws://{host}:{server.port} "
        f"(subprotocol foxglove.sdk.v1 or foxglove.websocket.v1); channels: {', '.join(view.topics())}",
        flush=True,
    )
    return server


def _serve_live(args: argparse.Namespace, fv: Any, host: str, port: int, halt: threading.Event) -> int:
    from p3dx_rt.services.cli.options import open_session

    try:
        session = open_session(args)
    except Exception as exc:  # noqa: BLE001
        print(f"p3dx-rt view: cannot open a Zenoh session: {exc}", file=sys.stderr)
        return NO_ANSWER
    view = fv.View(args.robot)
    feed = fv.Feed(view)
    feed.start()
    try:
        server = _start(fv, view, host, port)
    except Exception as exc:  # noqa: BLE001 - port in use
        session.close()
        print(f"p3dx-rt view: cannot listen on {host}:{port}: {exc}", file=sys.stderr)
        return USAGE
    subs = fv.subscribe(session, f"p3dx/{args.robot}", feed, time.time_ns)
    t0 = time.monotonic()
    try:
        while not halt.wait(0.2):
            if args.duration is not None and time.monotonic() - t0 >= args.duration:
                break
    finally:
        for s in subs:
            s.undeclare()
        feed.stop()
        server.stop()
        session.close()
    return OK


def _serve_file(args: argparse.Namespace, fv: Any, host: str, port: int, halt: threading.Event) -> int:
    from p3dx_rt.recording import Pacer, parse_rate
    from p3dx_rt.services.data.record_mcap import read_recording
    from p3dx_rt.services.data.replay import _OUTBOUND

    try:
        rate = parse_rate(args.rate)
    except ValueError as exc:
        print(f"p3dx-rt view: {exc}", file=sys.stderr)
        return USAGE
    rec = read_recording(args.file)
    items = []
    for r in sorted(rec.records, key=lambda r: r.log_ns):
        spec = rec.channels.get(r.topic)
        m = _OUTBOUND.match(spec.key if spec else r.topic)
        if m and isinstance(r.payload, dict):
            items.append((m.group(1), m.group(2), r))
    robots = sorted({rid for rid, _, _ in items})
    if not items:
        print(f"p3dx-rt view: no robot data in {args.file}", file=sys.stderr)
        return USAGE
    robot = args.robot if args.robot in robots else robots[0]
    view = fv.View(robot)
    server = _start(fv, view, host, port)
    pacer = Pacer(rate, time.monotonic, lambda s: halt.wait(s))
    try:
        time.sleep(0.5)  # a client that is already waiting gets the first samples
        for rid, kind, r in items:
            if halt.is_set():
                break
            if rid != robot:
                continue
            pacer.wait(r.log_ns)
            view.on_payload(kind, r.payload, r.log_ns)
        print(f"served {sum(view.counts.values())} samples of {robot}; Ctrl-C ends", flush=True)
        t0 = time.monotonic()
        while not halt.wait(0.2):
            if args.duration is not None and time.monotonic() - t0 >= args.duration:
                break
    finally:
        server.stop()
    return OK
