"""`p3dx-rt client` motion subcommands: trajectories (circle, line, figure8, waypoints, start) and vel.

Built on the SDK (`p3dx_rt.sdk`, blocking API): the SDK's `Run` / `Teleop` hold the lease, send
the heartbeats and watch the service (its token, its telemetry, its answers); this module prints
progress and says how the motion ended with an exit code (see `EXIT_CODES`), within ~1.5 s of the
service, its host or the router going away. Every stop names its cause (`sdk.models`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from pydantic import ValidationError

from p3dx_rt import schemas as S
from p3dx_rt.sdk import MotionStopped, RobotError, RobotLost, RobotRefused, SyncRobot
from p3dx_rt.sdk.models import Outcome, describe_stop

if TYPE_CHECKING:
    from p3dx_rt.sdk.sync import SyncRun, SyncTeleop

#: renders a pose from telemetry (parsed) or a status dict (`watch.fmt_pose`)
PoseFormat = Callable[[S.Pose | Mapping[str, Any] | None], str]
#: a key and the setpoint before it -> the setpoint after it
KeyMap = Callable[[str | None, float, float], tuple[float, float]]


class KeyReader(Protocol):
    """The terminal's keys for `vel` (`cmd_client._Keys`)."""

    def read(self, timeout: float) -> str | None: ...
    def restore(self) -> None: ...


# exit codes (documented in docs/zenoh.md and `p3dx-rt client --help`)
OK, REFUSED, USAGE, NO_ROBOT, STOPPED, INTERRUPTED = 0, 1, 2, 3, 4, 130
EXIT_CODES = {
    OK: "done (finished, --duration elapsed, or q)",
    REFUSED: "refused by the robot (nothing changed); the reason names the owner",
    USAGE: "usage, file or config mistake",
    NO_ROBOT: "no robot: no answer, or the service / its host / the router went away",
    STOPPED: "motion stopped by a fault, an e-stop, the dead-man or another client",
    INTERRUPTED: "interrupted (Ctrl-C, SIGTERM); the robot was stopped",
}
#: no telemetry and no answer for this long = the service is gone (the goal: say so within 2 s)
STALE_S = 1.5


class Interrupted(Exception):
    """SIGTERM: leave like Ctrl-C does (stop the robot, withdraw the token)."""


def no_robot(r: SyncRobot, why: str | None = None) -> int:
    print(
        f"p3dx-rt client: {why or f'no answer from robot {r.robot_id!r} on {r.remote.keys.prefix}/'}"
        + ("" if why else " (is `p3dx-rt run` up, with the same --robot id and Zenoh config?)"),
        file=sys.stderr,
    )
    return NO_ROBOT


def pose_of(status: dict[str, Any] | None) -> tuple[float, float, float]:
    pose = ((status or {}).get("service") or {}).get("pose") or {}
    return float(pose.get("x", 0.0)), float(pose.get("y", 0.0)), float(pose.get("theta", 0.0))


def build_spec(args: argparse.Namespace, status: dict[str, Any] | None) -> dict[str, Any]:
    """The trajectory the subcommand asks for, placed relative to the robot's current pose."""
    x, y, th = pose_of(status)
    if args.sub == "circle":
        s = 1.0 if args.direction == "ccw" else -1.0
        if args.center:
            cx, cy = args.center
            phase = math.atan2(y - cy, x - cx)
        else:  # centre on the robot's left (ccw) or right (cw): the circle starts where it stands
            cx, cy = x - s * args.radius * math.sin(th), y + s * args.radius * math.cos(th)
            phase = th - s * math.pi / 2
        return {
            "type": "circle",
            "center_x": cx,
            "center_y": cy,
            "radius": args.radius,
            "omega": args.omega,
            "direction": args.direction,
            "phase": math.remainder(phase, 2 * math.pi),
        }
    if args.sub == "line":
        return {
            "type": "line",
            "start_x": x,
            "start_y": y,
            "heading": th if args.heading is None else args.heading,
            "speed": args.speed,
            "length": args.length,
        }
    if args.sub == "figure8":
        # gerono starts at its centre heading +45 deg in its own frame; bernoulli at (a, 0) heading +y
        if args.shape == "gerono":
            return {
                "type": "figure8",
                "shape": "gerono",
                "size": args.size,
                "period": args.period,
                "center_x": x,
                "center_y": y,
                "orientation": math.remainder(th - math.pi / 4, 2 * math.pi),
            }
        ori = th - math.pi / 2
        return {
            "type": "figure8",
            "shape": "bernoulli",
            "size": args.size,
            "period": args.period,
            "center_x": x - args.size * math.cos(ori),
            "center_y": y - args.size * math.sin(ori),
            "orientation": math.remainder(ori, 2 * math.pi),
        }
    if args.sub == "waypoints":
        raw = json.loads(Path(args.file).read_text(encoding="utf-8"))
        spec: dict[str, Any] = {"type": "waypoints", **(raw if isinstance(raw, dict) else {"points": raw})}
        spec.pop("schema_version", None)
        spec["type"] = "waypoints"
        if args.speed is not None:
            spec["speed"] = args.speed
        if args.accel is not None:
            spec["accel"] = args.accel
        pts = [list(p) for p in spec.get("points", [])]
        if not args.absolute and pts and math.hypot(pts[0][0] - x, pts[0][1] - y) > 0.05:
            pts.insert(0, [x, y])
        spec["points"] = pts
        return spec
    if args.sub == "excite":
        from p3dx_rt.excitation import placed_at

        return placed_at(x, y, th, size=args.size, period=args.period)
    if args.sub == "start":
        text = args.trajectory
        if not text.lstrip().startswith("{") and Path(text).is_file():
            text = Path(text).read_text(encoding="utf-8")
        spec = json.loads(text)
        if not isinstance(spec, dict):
            raise ValueError("the trajectory must be a JSON object")
        return spec
    raise ValueError(args.sub)


def heartbeat_period(wanted: float, status: dict[str, Any] | None) -> float:
    """At least four heartbeats per service lease, whatever the lease is configured to."""
    try:
        lease = float(status["service"]["config"]["timeouts"]["lease_s"])  # type: ignore[index]
    except (KeyError, TypeError, ValueError):
        return wanted
    return max(0.02, min(wanted, lease / 4.0))


def progress_line(tel: S.Telemetry, t0: float, fmt_pose: PoseFormat, state: str | None = None) -> str:
    """One progress line from a telemetry sample (`state`: a newer state than the sample's)."""
    err = tel.position_error_m
    err_s = "-" if err is None else f"{err * 1000:6.1f} mm"
    return (
        f"t={time.monotonic() - t0:6.1f} s  {state or tel.state:<8} pose={fmt_pose(tel.pose)}  "
        f"ref={fmt_pose(tel.reference)}  err={err_s}"
    )


def _end_message(run: SyncRun) -> tuple[int, str]:
    """(exit code, sentence) for a run that ended."""
    res = run.run.result()
    if res.outcome is Outcome.FINISHED:
        return OK, f"trajectory finished (robot now {run.run.robot.state})"
    return STOPPED, describe_stop(res.outcome, res.reason)


def _leave_run(robot: SyncRobot, run: SyncRun | None) -> None:
    """Give the robot back if this client still holds it (release = a stop on the wire)."""
    if run is None or run.done:
        return
    try:
        run.cancel()
        print(f"robot stopped (state {robot.state})", flush=True)
    except RobotError:  # the token going away stops it anyway
        pass


def _errors(exc: ValueError) -> str:
    """A validation error in one line: each field's path and what is wrong with it."""
    if isinstance(exc, ValidationError):
        return "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())[:600]
    return str(exc)


def _start_failed(args: argparse.Namespace, robot: SyncRobot, exc: RobotError) -> int:
    if isinstance(exc, RobotLost):
        return no_robot(robot)
    assert isinstance(exc, RobotRefused)
    if exc.command == "arm":
        print(f"cannot arm: {exc.reason}", file=sys.stderr)
    else:
        print(f"{args.sub} refused: {exc.reason}", file=sys.stderr)
    return REFUSED


def dry_run(spec: dict[str, Any], status: dict[str, Any] | None) -> int:
    """The plan the service would make from the robot's pose inside its limits, printed; nothing sent."""
    from p3dx_rt.config import LimitsConfig
    from p3dx_rt.services.runtime.trajectory_prep import service_profile_limits
    from p3dx_rt.trajectories import StartPose, describe_plan, format_plan

    svc = (status or {}).get("service") or {}
    given = (svc.get("config") or {}).get("limits")
    try:
        limits = LimitsConfig.model_validate(given) if isinstance(given, dict) else LimitsConfig()
        desc = describe_plan(spec, service_profile_limits(limits), StartPose(*pose_of(status)))
    except (ValidationError, ValueError) as exc:
        print(f"dry run: the service would refuse this trajectory: {exc}", file=sys.stderr)
        return REFUSED
    print(format_plan(desc))
    if not isinstance(given, dict):
        print("(the service did not report its limits: planned inside the default ones)")
    print("dry run: nothing was sent to the robot")
    return OK


def drive(args: argparse.Namespace, robot: SyncRobot, fmt_pose: PoseFormat) -> int:
    """Arm, start, stay attached as owner (the SDK's `Run`), stop on the way out."""
    run = None
    try:
        try:
            status = robot.status_dict()
        except RobotLost:
            return no_robot(robot)
        try:
            spec = build_spec(args, status)
        except (OSError, ValueError) as exc:
            print(f"p3dx-rt client {args.sub}: {exc}", file=sys.stderr)
            return USAGE
        if args.dry_run:
            return dry_run(spec, status)
        try:
            run = robot.start(spec, arm=not args.no_arm, heartbeat_s=heartbeat_period(args.heartbeat, status))
        except RobotError as exc:
            return _start_failed(args, robot, exc)
        except ValueError as exc:  # the spec failed its schema here: nothing was sent
            print(f"p3dx-rt client {args.sub}: invalid trajectory, nothing sent: {_errors(exc)}", file=sys.stderr)
            return USAGE
        dur = run.run.planned_s
        print(
            f"{args.sub} started on {robot.robot_id} as owner {robot.owner}"
            f" ({'endless' if dur is None else f'{dur:.1f} s'}"
            f"{'' if args.duration is None else f', stopping after {args.duration:.1f} s'}); Ctrl-C stops",
            flush=True,
        )
        t0 = time.monotonic()
        next_print = t0 + 1.0
        while True:
            time.sleep(0.05)
            now = time.monotonic()
            tel = robot.latest_telemetry
            if now >= next_print and tel and not args.quiet:
                print(progress_line(tel, t0, fmt_pose), flush=True)
                next_print += 1.0
            if robot.lost is not None:
                print(robot.lost, file=sys.stderr, flush=True)
                return NO_ROBOT  # nothing to stop: it is not there
            if run.done:
                code, msg = _end_message(run)
                print(msg, file=sys.stderr if code else sys.stdout, flush=True)
                return code
            if run.run.heartbeat_refused and now - t0 > 0.3:
                print(f"the robot no longer takes this client's lease: {run.run.heartbeat_refused}", file=sys.stderr)
                return STOPPED
            if args.duration is not None and now - t0 >= args.duration:
                print(f"duration {args.duration:.1f} s elapsed", flush=True)
                return OK
    except (KeyboardInterrupt, Interrupted):
        print("interrupted", flush=True)
        return INTERRUPTED
    finally:
        if robot.lost is None:
            _leave_run(robot, run)


def _vel_line(
    t: SyncTeleop | None,
    now: float,
    t0: float,
    args: argparse.Namespace,
    v: float,
    w: float,
    robot: SyncRobot,
    fmt_pose: PoseFormat,
) -> str:
    total = "" if args.duration is None else f"/{args.duration:.1f}"
    tel = robot.latest_telemetry
    hold = t.hold if t is not None else None
    label = "HELD" if hold and "holds" in hold else "LIMITED"
    pose = None if tel is None else tel.pose
    what = f"{label}: {hold}" if hold else f"{robot.state or '?':<8} pose={fmt_pose(pose)}"
    return f"t={now - t0:5.1f}{total} s  v={v:+.2f} m/s  w={w:+.2f} rad/s  {what}"


def teleop(
    args: argparse.Namespace,
    robot: SyncRobot,
    keys_cls: Callable[[], KeyReader],
    apply_key: KeyMap,
    fmt_pose: PoseFormat,
) -> int:
    """Setpoints through the SDK's `Teleop`; says at once why the robot does not move (the guard's
    hold, repeated while it lasts) and why it stopped."""
    interactive = args.v is None and args.w is None
    if interactive and not sys.stdin.isatty():
        print("vel: give --v/--w (no terminal for arrow keys)", file=sys.stderr)
        return USAGE
    v, w = args.v or 0.0, args.w or 0.0
    try:
        try:
            robot.status_dict()
        except RobotLost:
            return no_robot(robot)
        try:
            cm = robot.teleop(arm=not args.no_arm)
            t = cm.__enter__()
        except RobotError as exc:
            return _start_failed(args, robot, exc)
        try:
            return _teleop_loop(args, robot, t, (keys_cls, apply_key, fmt_pose), v, w, interactive)
        finally:
            if robot.lost is None:
                with contextlib.suppress(RobotError):
                    cm.__exit__(None, None, None)
    except (KeyboardInterrupt, Interrupted):
        return INTERRUPTED


def _teleop_loop(
    args: argparse.Namespace,
    robot: SyncRobot,
    t: SyncTeleop,
    ui: tuple[Callable[[], KeyReader], KeyMap, PoseFormat],
    v: float,
    w: float,
    interactive: bool,
) -> int:
    keys_cls, apply_key, fmt_pose = ui
    period = 1.0 / max(1.0, min(50.0, args.rate))
    t0 = time.monotonic()
    next_print = t0 + 1.0
    said_hold: str | None = None
    keys = keys_cls() if interactive else None
    if keys:
        print("arrows: up/down speed, left/right turn, space: zero, q: quit", flush=True)
    try:
        while args.duration is None or time.monotonic() - t0 < args.duration:
            if keys:
                k = keys.read(period)
                if k == "q":
                    break
                v, w = apply_key(k, v, w)
                print(f"\r{_vel_line(t, time.monotonic(), t0, args, v, w, robot, fmt_pose)}", end="", flush=True)
            else:
                time.sleep(period)
            try:
                t.send(v, w)
            except RobotRefused as exc:
                print(f"vel refused: {exc.reason}", file=sys.stderr)
                return REFUSED
            except MotionStopped as exc:
                print(("\n" if keys else "") + exc.cause, file=sys.stderr, flush=True)
                return STOPPED
            except RobotLost as exc:
                print(("\n" if keys else "") + f"p3dx-rt client: {exc}", file=sys.stderr, flush=True)
                return NO_ROBOT
            now = time.monotonic()
            if robot.lost is not None:
                print(("\n" if keys else "") + robot.lost, file=sys.stderr, flush=True)
                return NO_ROBOT
            if t.done:
                print(("\n" if keys else "") + (t.cause or "motion stopped"), file=sys.stderr, flush=True)
                return STOPPED
            hold = t.hold
            kind = hold.split(",")[0] if hold else None  # what holds it and where, not the distances
            if kind and kind != said_hold and not keys:  # at once, not at the next progress line
                print(f"vel: {hold}", file=sys.stderr, flush=True)
            said_hold = kind
            if not keys and now >= next_print:
                print(_vel_line(t, now, t0, args, v, w, robot, fmt_pose), flush=True)
                next_print += 1.0
    finally:
        if keys:
            keys.restore()
            print()
    return OK


def owner_line(svc: dict[str, Any]) -> str:
    """`status`: who commands the robot now, and since when."""
    o = svc.get("owner")
    if not isinstance(o, dict) or not o.get("name"):
        traj = svc.get("trajectory") or {}
        return f"{traj.get('owner')}" if traj.get("owner") else "-"
    age = o.get("age_s")
    return f"{o['name']} ({o.get('kind', '?')}, for {age:.1f} s)" if isinstance(age, (int, float)) else str(o["name"])


def result_reply(name: str, robot: SyncRobot, as_json: bool = False) -> int:
    """A simple command as a sentence (its JSON only with --json)."""
    commands = {
        "arm": robot.arm,
        "disarm": robot.disarm,
        "stop": robot.stop,
        "reset": robot.reset,
        "odometry-reset": robot.odometry_reset,
    }
    try:
        res = commands[name]()
    except RobotLost:
        return no_robot(robot)
    except RobotRefused as exc:
        print(f"{name} refused: {exc.reason}", file=sys.stderr)
        return REFUSED
    if as_json:
        print(json.dumps(res.model_dump(mode="json"), sort_keys=True))
        return OK
    extra = ""
    cleared = res.result.get("cleared")
    if cleared:
        extra = f"; cleared the latched stop ({cleared})"
    pose = res.result.get("previous_pose")
    if isinstance(pose, dict):
        extra += f"; the pose was ({pose.get('x', 0):+.3f}, {pose.get('y', 0):+.3f})"
    print(f"{name}: ok, state {res.state or res.result.get('state') or '?'}{extra}")
    return OK
