"""Remote client over Zenoh: command, watch, record and plot a robot service.

A trajectory command (circle, line, figure8, waypoints, start) arms the robot if needed, starts
the trajectory, stays attached as its owner (liveliness token + heartbeat queries carrying the
lease) printing progress, and stops the robot when it exits: Ctrl-C, SIGTERM, `--duration`
elapsed; if it is killed or frozen the robot stops by itself (the dead-man). It watches the
service and says so (exit 3) when the service, its host or the router goes away. Exit codes:
`EXIT_CODES` (also in `--help`). Motion: `client_motion.py`; dashboard: `client_watch.py`;
the Zenoh side: `remote.py`.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from p3dx_rt.sdk import RobotLost, SyncRobot, connect_sync
from p3dx_rt.sdk.client import default_owner
from p3dx_rt.sdk.models import guard_disabled, guard_status_hold
from p3dx_rt.services.remote.client import RemoteRobot
from p3dx_rt.services.remote.client import fleet as remote_fleet
from p3dx_rt.services.remote.motion import (
    EXIT_CODES,
    INTERRUPTED,
    NO_ROBOT,
    OK,
    REFUSED,
    STALE_S,
    USAGE,
    Interrupted,
    build_spec,
    drive,
    heartbeat_period,
    no_robot,
    owner_line,
    result_reply,
    teleop,
)
from p3dx_rt.services.remote.watch import fmt_pose, watch

if TYPE_CHECKING:
    from p3dx_rt.services.runtime.api import JSON


NO_ANSWER = NO_ROBOT
Remote = RemoteRobot
_Stop = Interrupted
_fmt_pose = fmt_pose
_heartbeat_period = heartbeat_period
__all__ = ["build_spec", "load_recording", "EXIT_CODES"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = "exit codes:\n" + "\n".join(f"  {c:>3}  {d}" for c, d in EXIT_CODES.items())
    parser.add_argument(
        "--robot", default="p3dx", metavar="ID", help="robot id (key space p3dx/<ID>/...; default p3dx)"
    )
    parser.add_argument(
        "--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (default: connect to tcp/127.0.0.1:7447)"
    )
    parser.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        help="endpoint to connect to, tcp/HOST:PORT (tcp://HOST:PORT also accepted; overrides the config's)",
    )
    parser.add_argument("--owner", default=None, help="client id used as owner of what it commands (default host-pid)")
    parser.add_argument("--timeout", type=float, default=3.0, help="query timeout, s (default 3)")
    sub = parser.add_subparsers(dest="sub", metavar="SUBCOMMAND", required=True)

    def motion(p: argparse.ArgumentParser) -> None:
        p.add_argument("--duration", type=float, default=None, metavar="S", help="stop the robot after S seconds")
        p.add_argument("--heartbeat", type=float, default=0.2, metavar="S", help="heartbeat period (default 0.2 s)")
        p.add_argument("--no-arm", action="store_true", help="do not arm the robot if it is not armed")
        p.add_argument("--quiet", action="store_true", help="no progress lines")
        p.add_argument(
            "--dry-run",
            action="store_true",
            help="print the plan from the robot's pose (segments, duration, the limits that bind); move nothing",
        )

    p = sub.add_parser("circle", help="track a circle (through the robot's current pose by default)")
    p.add_argument("--radius", type=float, default=1.0, help="m (default 1)")
    p.add_argument("--omega", type=float, default=0.2, help="rad/s about the centre (default 0.2)")
    p.add_argument("--direction", choices=["ccw", "cw"], default="ccw")
    p.add_argument("--center", type=float, nargs=2, metavar=("X", "Y"), help="centre (default: beside the robot)")
    motion(p)
    p = sub.add_parser("line", help="drive a straight line from the current pose")
    p.add_argument("--speed", type=float, default=0.2, help="m/s (default 0.2)")
    p.add_argument("--length", type=float, default=1.0, help="m (default 1)")
    p.add_argument("--heading", type=float, default=None, help="rad (default: current heading)")
    motion(p)
    p = sub.add_parser("figure8", help="track a figure eight centred on the current pose")
    p.add_argument("--size", type=float, default=1.0, help="half-width, m (default 1)")
    p.add_argument("--period", type=float, default=60.0, help="s per figure (default 60)")
    p.add_argument("--shape", choices=["gerono", "bernoulli"], default="gerono")
    motion(p)
    p = sub.add_parser("waypoints", help="follow a smooth path through points from a JSON file")
    p.add_argument("file", help='JSON: [[x, y], ...] or {"points": [[x, y], ...], "speed": .., "accel": ..}')
    p.add_argument("--speed", type=float, default=None, help="speed limit, m/s")
    p.add_argument("--accel", type=float, default=None, help="m/s^2")
    p.add_argument("--absolute", action="store_true", help="do not prepend the robot's current position")
    motion(p)
    p = sub.add_parser("start", help="start any trajectory given as JSON (text or file)")
    p.add_argument("trajectory", help='e.g. \'{"type": "circle", "radius": 0.5}\' or a .json file')
    motion(p)
    p = sub.add_parser("excite", help="identification run: speed- and curvature-modulated figure eight from here")
    p.add_argument("--size", type=float, default=1.0, help="half-width, m (default 1)")
    p.add_argument("--period", type=float, default=40.0, help="mean lap time, s (default 40)")
    motion(p)
    p = sub.add_parser("vel", help="teleop: arrow keys on a terminal, or a stream from --v/--w")
    p.add_argument("--v", type=float, default=None, help="m/s")
    p.add_argument("--w", type=float, default=None, help="rad/s")
    p.add_argument("--duration", type=float, default=None, metavar="S")
    p.add_argument("--rate", type=float, default=10.0, help="setpoints per second (default 10)")
    p.add_argument("--no-arm", action="store_true")
    for name, helptext in (
        ("arm", "motors on (IDLE -> READY)"),
        ("disarm", "motors off (READY -> IDLE)"),
        ("stop", "stop the robot (latched until re-armed)"),
        ("reset", "clear an e-stop / fault at rest (-> IDLE)"),
        ("odometry-reset", "reset the odometry to (0, 0, 0) (at rest, not RUNNING)"),
    ):
        sub.add_parser(name, help=helptext).add_argument("--json", action="store_true", help="the reply as JSON")
    p = sub.add_parser("estop", help="emergency stop (a put: lowest latency), then confirm")
    p.add_argument("--source", default="client")
    p = sub.add_parser("status", help="print the robot's status")
    p.add_argument("--json", action="store_true", help="full JSON (has at least 'state')")
    p = sub.add_parser("watch", help="live dashboard (plain lines without a terminal)")
    p.add_argument("--duration", type=float, default=None, metavar="S")
    p.add_argument("--plain", action="store_true", help="plain lines even on a terminal")
    p.add_argument("--every", type=float, default=1.0, help="plain mode: seconds between lines (default 1)")
    from p3dx_rt.services.data import record_client as cmd_record

    cmd_record.add_record_arguments(sub.add_parser("record", help="record the robot's keys to MCAP or JSONL"))
    cmd_record.add_plot_arguments(sub.add_parser("plot", help="PNG of path vs reference and errors from a recording"))
    p = sub.add_parser(
        "fleet-estop",
        help="e-stop EVERY robot on the network (one put on p3dx/*/cmd/estop), then list those that did not confirm",
    )
    p.add_argument(
        "--bound",
        type=float,
        default=1.0,
        metavar="S",
        help="seconds to wait for every robot to confirm (default 1; the stop itself never waits)",
    )
    p.add_argument("--json", action="store_true")
    p = sub.add_parser("fleet", help="robots alive on the network with their state")
    p.add_argument("--json", action="store_true")
    p.add_argument("--watch", action="store_true", help="keep listing as robots come and go")
    p.add_argument("--duration", type=float, default=None, metavar="S")


# ---------------------------------------------------------------------------- plumbing


def _on_sigterm(*_: Any) -> None:
    raise Interrupted()


def _apply_key(k: str | None, v: float, w: float) -> tuple[float, float]:
    if k == "up":
        v += 0.05
    elif k == "down":
        v -= 0.05
    elif k == "left":
        w += 0.1
    elif k == "right":
        w -= 0.1
    elif k == "space":
        v = w = 0.0
    return max(-1.0, min(1.0, round(v, 3))), max(-2.0, min(2.0, round(w, 3)))


class _Keys:
    """Raw-mode terminal key reader (arrow keys, space, q)."""

    def __init__(self) -> None:
        import termios
        import tty

        self.fd = sys.stdin.fileno()
        self._old = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)

    def read(self, timeout: float) -> str | None:
        import select

        r, _, _ = select.select([self.fd], [], [], timeout)
        if not r:
            return None
        data = os.read(self.fd, 8)
        return {
            b"\x1b[A": "up",
            b"\x1b[B": "down",
            b"\x1b[D": "left",
            b"\x1b[C": "right",
            b" ": "space",
            b"q": "q",
            b"\x1b": "q",
        }.get(data)

    def restore(self) -> None:
        import termios

        termios.tcsetattr(self.fd, termios.TCSADRAIN, self._old)


# ---------------------------------------------------------------------------- simple commands


def estop(args: argparse.Namespace, robot: SyncRobot) -> int:
    try:
        robot.estop(args.source)
    except RobotLost:
        print("e-stop sent but not confirmed (no status answer in ESTOP)", file=sys.stderr)
        return NO_ROBOT
    print("e-stop engaged (state ESTOP); `reset` at rest to clear", flush=True)
    return OK


def status_cmd(args: argparse.Namespace, robot: SyncRobot) -> int:
    try:
        st = robot.status_dict()
    except RobotLost:
        return no_robot(robot)
    if args.json:
        print(json.dumps(st, indent=2, sort_keys=True))
        return OK
    svc = st.get("service", {})
    loop = svc.get("loop", {})
    rob = st.get("robot") or {}
    traj = svc.get("trajectory")
    batt = rob.get("battery_v")
    flags = [k for k in ("stall_left", "stall_right", "estop_pressed") if rob.get(k)]
    flags += [k for k in ("bumpers_front", "bumpers_rear") if rob.get(k)]
    print(f"robot {st.get('robot_id')}: {st.get('state')}")
    print(f"  pose      {fmt_pose(svc.get('pose'))}")
    print(f"  battery   {'-' if batt is None else f'{batt:.1f} V'}{'  flags: ' + ', '.join(flags) if flags else ''}")
    print(f"  motion    {'-' if not traj else traj.get('type')}")
    print(f"  owner     {owner_line(svc)}")
    print(f"  loop      T={loop.get('period_s')} s  ticks={loop.get('ticks', '-')}  misses={loop.get('misses', '-')}")
    print(f"  clients   {', '.join(st.get('owners', [])) or '-'}")
    print(f"  guard     {_guard_line(st)}")
    return OK


def _guard_line(st: JSON) -> str:
    """The collision guard in one line: off, holding the robot (and why), or clear."""
    if guard_disabled(st):
        return "OFF (disabled in the config: nothing stops the robot short of an obstacle)"
    hold = guard_status_hold(st)
    return f"HOLDING: {hold}" if hold else "on, clear"


# ---------------------------------------------------------------------------- watch / record / fleet


def record(args: argparse.Namespace, remote: Remote) -> int:
    from p3dx_rt.services.data.record_client import record as record_impl

    return record_impl(args, remote, _Stop)


def load_recording(path: str | Path) -> list[JSON]:
    """Telemetry payloads of an MCAP or JSONL recording, in order (bad lines skipped)."""
    from p3dx_rt.services.data.record_client import load_telemetry

    return load_telemetry(path)


def plot(args: argparse.Namespace) -> int:
    from p3dx_rt.services.data.record_client import plot as plot_impl

    return plot_impl(args)


def fleet_list(remote: RemoteRobot) -> list[dict[str, Any]]:
    """Robots with a live `alive` token, each with its state, and conflicts (one id, two services)."""
    return remote_fleet(remote.session, remote.timeout)


def fleet(args: argparse.Namespace, remote: RemoteRobot) -> int:
    def show() -> list[JSON]:
        rows = fleet_list(remote)
        if args.json:
            print(json.dumps(rows), flush=True)
        else:
            print(f"{len(rows)} robot(s) alive")
            for row in rows:
                warn = ""
                if row["conflict"]:
                    who = ", ".join(f"pid {s.get('pid')} on {s.get('host')}" for s in row["served_by"])
                    warn = f"  CONFLICT: {row['services']} services answer for this id ({who})"
                if not row.get("answered", True):
                    print(f"  {row['robot_id']:<20} no answer (alive, but its status did not reply)", flush=True)
                    continue
                print(
                    f"  {row['robot_id']:<20} {row['state'] or '?':<12} {fmt_pose(row['pose'])}  "
                    f"owner: {row['owner'] or '-'}{warn}",
                    flush=True,
                )
        return rows

    if not args.watch:
        rows = show()
        return 1 if any(r["conflict"] for r in rows) else OK
    changed = threading.Event()
    sub = remote.session.liveliness().declare_subscriber("p3dx/*/alive", lambda s: changed.set())
    t0 = time.monotonic()
    try:
        show()
        while args.duration is None or time.monotonic() - t0 < args.duration:
            if changed.wait(0.2):
                changed.clear()
                time.sleep(0.1)
                show()
        return OK
    except (KeyboardInterrupt, Interrupted):
        return INTERRUPTED
    finally:
        sub.undeclare()


def fleet_estop_cmd(args: argparse.Namespace, remote: RemoteRobot) -> int:
    """Exit 0 when every robot alive on the network confirmed its latched e-stop, 1 when one did not
    (it may not have received it, or the ACL dropped our put), 3 when no robot is visible."""
    from p3dx_rt.services.remote.fleet import fleet_estop

    if not (0.05 <= args.bound <= 60):
        print(f"p3dx-rt client fleet-estop: --bound {args.bound}: 0.05..60 s", file=sys.stderr)
        return USAGE
    res = fleet_estop(remote.session, source=f"fleet e-stop by {remote.owner}", bound_s=args.bound)
    if args.json:
        print(json.dumps(res.as_dict()), flush=True)
    else:
        for rid in res.robots:
            t = res.confirmed.get(rid)
            print(f"  {rid:<20} {'ESTOP latched in %.0f ms' % (1e3 * t) if t is not None else 'NOT CONFIRMED'}")
        print(f"fleet e-stop: {len(res.confirmed)} of {len(res.robots)} robot(s) confirmed within {args.bound:g} s")
    missing = [rid for rid in res.robots if rid not in res.confirmed]
    if missing:
        print(
            f"p3dx-rt client fleet-estop: the e-stop was NOT delivered to {', '.join(missing)}: they are alive but "
            f"did not latch it within {args.bound:g} s. The likely reason is the Zenoh access rules (ACL): this "
            "client's identity may not put on p3dx/*/cmd/estop (a viewer role). Stop them another way now "
            "(their own `client estop` with an allowed identity, or the red button), then fix the ACL.",
            file=sys.stderr,
        )
    if not res.robots:
        print("p3dx-rt client fleet-estop: no robot visible on this network (the put was sent anyway)", file=sys.stderr)
        return NO_ROBOT
    return OK if res.ok else REFUSED


# ---------------------------------------------------------------------------- entry


def _checked(args: argparse.Namespace) -> int | None:
    if args.owner is not None and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", args.owner):
        print(f"p3dx-rt client: --owner {args.owner!r}: letters, digits, _ . - only (max 64)", file=sys.stderr)
        return USAGE
    if args.robot == "*" and args.sub not in ("watch", "fleet", "fleet-estop"):
        print("p3dx-rt client: --robot '*' is only for watch (commands go to one robot at a time)", file=sys.stderr)
        return USAGE
    if args.robot != "*" and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", args.robot):
        print(f"p3dx-rt client: --robot {args.robot!r}: letters, digits, _ . - only", file=sys.stderr)
        return USAGE
    if not (0.05 <= args.timeout <= 60):
        print(f"p3dx-rt client: --timeout {args.timeout}: 0.05..60 s", file=sys.stderr)
        return USAGE
    return None


def run(args: argparse.Namespace) -> int:
    """Every mistake is one line and an exit code, never a traceback (files, pipes, config)."""
    try:
        return _run(args)
    except BrokenPipeError:  # `status | head -1`: the reader left; that is not an error
        try:
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - so the interpreter's final flush is quiet
        except OSError:
            pass
        return OK
    except (OSError, UnicodeDecodeError) as exc:
        name = getattr(exc, "filename", None)
        what = getattr(exc, "strerror", None) or str(exc)
        print(f"p3dx-rt client {args.sub}: {what}{f': {name}' if name else ''}", file=sys.stderr)
        return USAGE


#: subcommands that watch the robot while they run (its liveness, telemetry and state)
_STREAMING = frozenset({"circle", "line", "figure8", "waypoints", "start", "excite", "vel", "watch"})


def _run(args: argparse.Namespace) -> int:
    if args.sub == "plot":
        return plot(args)
    if args.sub == "record":  # --recover, and bad options refused before connecting
        from p3dx_rt.services.data.record_client import precheck

        early = precheck(args)
        if early is not None:
            return early
    bad = _checked(args)
    if bad is not None:
        return bad
    try:
        robot = connect_sync(
            robot=args.robot,
            connect=args.connect,
            owner=args.owner or default_owner(),
            zenoh_config=args.zenoh_config,
            timeout=args.timeout,
            stale_s=STALE_S,
            require_service=False,  # each command says "no answer" itself; watch/fleet/record wait for robots
            streams=args.sub in _STREAMING,  # one-shot commands need no subscriptions
        )
    except ValueError as exc:
        print(f"p3dx-rt client: {exc}", file=sys.stderr)
        return USAGE
    except RobotLost as exc:
        print(
            f"p3dx-rt client: {exc}\n  (is `p3dx-rt run` or the router up? same --zenoh-config / --connect?)",
            file=sys.stderr,
        )
        return NO_ROBOT
    remote = robot.remote
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        if args.sub in ("circle", "line", "figure8", "waypoints", "start", "excite"):
            return drive(args, robot, fmt_pose)
        if args.sub == "vel":
            return teleop(args, robot, _Keys, _apply_key, fmt_pose)
        if args.sub in ("arm", "disarm", "stop", "reset", "odometry-reset"):
            return result_reply(args.sub, robot, args.json)
        if args.sub == "estop":
            return estop(args, robot)
        if args.sub == "status":
            return status_cmd(args, robot)
        if args.sub == "watch":
            return watch(args, robot)
        if args.sub == "record":
            return record(args, remote)
        if args.sub == "fleet":
            return fleet(args, remote)
        if args.sub == "fleet-estop":
            return fleet_estop_cmd(args, remote)
        print(f"p3dx-rt client: unknown subcommand {args.sub}", file=sys.stderr)
        return USAGE
    except (KeyboardInterrupt, Interrupted):
        return INTERRUPTED
    finally:
        signal.signal(signal.SIGTERM, old)
        robot.close()
