"""Replay a recording (MCAP or JSONL) on Zenoh at the recorded timing: `p3dx-rt replay FILE`.

Republishes what the robot published (telemetry, odom, state, events on the same keys; recorded
ROS 2 CDR channels under the ROS namespace `--ros2-namespace`, `/replay` by default) at `--rate 1`
(recorded timing), `N` (N times faster) or `max`. Refuses, before opening a Zenoh session, a file
holding any key that intersects a command key of any robot or ROS 2 node (exit 2, the key named),
and refuses to publish over a robot that is alive on the same keys unless `--as-robot` renames it.
"""

from __future__ import annotations

import argparse
import re
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from p3dx_rt.services.cli.options import add_zenoh_arguments, open_session  # noqa: F401 - re-exported

if TYPE_CHECKING:
    import zenoh


OK, USAGE, NO_ANSWER, CONFLICT = 0, 2, 3, 4
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="a .mcap or .jsonl recording")
    parser.add_argument("--rate", default="1", help="1 = recorded timing, N = N times faster, max = no waiting")
    parser.add_argument("--as-robot", metavar="ID", default=None, help="publish under p3dx/<ID>/ instead")
    parser.add_argument(
        "--max-gap", type=float, default=None, metavar="S", help="shorten pauses longer than S s (e.g. between runs)"
    )
    parser.add_argument(
        "--ros2-namespace",
        default="replay",
        metavar="NS",
        help="ROS namespace the recorded ROS 2 channels are replayed under (default: replay, i.e. /replay/odom)",
    )
    parser.add_argument(
        "--ros2-distro",
        default=None,
        metavar="DISTRO",
        help="the robot's ROS 2 distro, for the type hashes of recorded ROS 2 keys (default: the config's [ros2])",
    )
    parser.add_argument(
        "--force", action="store_true", help="publish even if that robot is alive on Zenoh (never on a command key)"
    )
    parser.add_argument("--quiet", action="store_true")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from p3dx_rt.recording import Pacer, parse_rate
    from p3dx_rt.services.data.record_mcap import read_recording
    from p3dx_rt.services.data.replay import ReplayRefused, plan, replay, robots_in

    try:
        rate = parse_rate(args.rate)
    except ValueError as exc:
        print(f"p3dx-rt replay: {exc}", file=sys.stderr)
        return USAGE
    if args.as_robot is not None and not _ID.match(args.as_robot):
        print(f"p3dx-rt replay: --as-robot {args.as_robot!r}: letters, digits, _ . - only", file=sys.stderr)
        return USAGE
    if args.max_gap is not None and args.max_gap <= 0:
        print("p3dx-rt replay: --max-gap must be > 0", file=sys.stderr)
        return USAGE
    if not Path(args.file).is_file():
        print(f"p3dx-rt replay: no such file {args.file}", file=sys.stderr)
        return USAGE
    rec = read_recording(args.file)
    robots = robots_in(rec.records, rec.channels)
    if not rec.records:
        print(f"p3dx-rt replay: nothing to replay in {args.file}", file=sys.stderr)
        return USAGE
    try:
        codec = _codec(args.ros2_distro)
    except ValueError as exc:
        print(f"p3dx-rt replay: {exc}", file=sys.stderr)
        return USAGE
    try:
        planned = plan(rec, as_robot=args.as_robot, ros2_namespace=args.ros2_namespace, type_hash=codec.type_hash)
    except ReplayRefused as exc:
        print(f"p3dx-rt replay: refused {args.file}: {exc}", file=sys.stderr)
        return USAGE
    try:
        session = open_session(args)
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError / config errors
        print(f"p3dx-rt replay: cannot open a Zenoh session: {exc}", file=sys.stderr)
        return NO_ANSWER
    halt = threading.Event()
    old = signal.signal(signal.SIGTERM, lambda *_: halt.set())
    try:
        targets = {args.as_robot} if args.as_robot else robots
        if not args.force:
            live = _alive(session, targets)
            if live:
                print(
                    f"p3dx-rt replay: robot(s) {', '.join(sorted(live))} are alive on Zenoh; replaying over them "
                    "would mislead whoever watches. Use --as-robot NEW_ID (or --force).",
                    file=sys.stderr,
                )
                return CONFLICT
        pubs: dict[str, zenoh.Publisher] = {}

        def publish(key: str, data: bytes, encoding: str) -> None:
            pub = pubs.get(key)
            if pub is None:
                pub = pubs[key] = session.declare_publisher(key, encoding=encoding)
            pub.put(data)

        if not args.quiet:
            note = " (truncated file: up to its last complete chunk)" if rec.truncated else ""
            print(
                f"replaying {len(rec.records)} records of {', '.join(sorted(robots)) or '?'} at "
                f"{'max' if rate == float('inf') else f'{rate:g}x'}{note}; Ctrl-C ends",
                flush=True,
            )
        time.sleep(0.3)  # let subscribers' interest reach us before the first sample
        pacer = Pacer(rate, time.monotonic, _sleeper(halt), max_gap_s=args.max_gap)
        try:
            stats = replay(rec, publish, pacer, as_robot=args.as_robot, stop=halt.is_set, planned=planned)
        except KeyboardInterrupt:
            return OK
        time.sleep(0.2)  # let the last samples leave before the session closes
        if not args.quiet:
            print(
                f"replayed {stats.published} samples ({stats.skipped} not replayable), "
                f"max lateness {stats.max_late_s * 1000:.1f} ms",
                flush=True,
            )
        return OK
    finally:
        signal.signal(signal.SIGTERM, old)
        session.close()


def _codec(distro: str | None) -> Any:
    """The ROS 2 codec of the robot's distro (the config's `[ros2] distro` unless named)."""
    from p3dx_rt.services.ros2 import wire as W

    if distro is None:
        from p3dx_rt.config import load_config

        distro = load_config(use_default_path=True).ros2.distro
    return W.Codec(distro)


def _sleeper(halt: threading.Event) -> Any:
    def sleep(s: float) -> None:
        halt.wait(s)

    return sleep


def _alive(session: zenoh.Session, robots: set[str]) -> set[str]:
    live = set()
    for rid in robots:
        try:
            for r in session.liveliness().get(f"p3dx/{rid}/alive", timeout=0.5):
                if r.ok is not None:
                    live.add(rid)
        except Exception:  # noqa: BLE001
            pass
    return live
