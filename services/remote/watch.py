"""`p3dx-rt client watch`: live rich dashboard, or plain lines without a terminal.

It tells the truth about liveness: a robot whose service token vanished, or that sent nothing for
`STALE_S`, shows as GONE within that bound (the SDK's liveness for one robot; per robot for `*`);
`--plain` prints why and exits 3, as a motion command does. A switched-off collision guard shows.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from p3dx_rt import schemas as S
from p3dx_rt.sdk.models import guard_disabled
from p3dx_rt.services.remote.motion import NO_ROBOT, OK, STALE_S, Interrupted, progress_line

if TYPE_CHECKING:
    import zenoh

    from p3dx_rt.sdk import SyncRobot


def fmt_pose(p: S.Pose | Mapping[str, Any] | None) -> str:
    """A pose from telemetry (parsed) or from a status dict (looked up by key)."""
    if isinstance(p, S.Pose):
        return f"({p.x:+.3f}, {p.y:+.3f}, {math.degrees(p.theta):+6.1f}°)"
    if not p:
        return "(-, -, -)"
    try:
        return f"({p['x']:+.3f}, {p['y']:+.3f}, {math.degrees(p['theta']):+6.1f}°)"
    except (KeyError, TypeError, ValueError):
        return "(?, ?, ?)"


#: what each key carries, parsed once on the Zenoh thread
_MODELS: dict[str, type[S.Telemetry] | type[S.StateChange] | type[S.Event]] = {
    "telemetry": S.Telemetry,
    "state": S.StateChange,
    "events": S.Event,
}


class _Latest:
    """Latest telemetry/state from subscriptions (Zenoh threads write, the main thread reads)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.telemetry: dict[str, S.Telemetry] = {}
        self.state: dict[str, str] = {}
        self.events: dict[str, list[S.Event]] = {}
        self.counts: dict[str, int] = {}
        self.invalid = 0  # samples that were not their key's message (shown nowhere else)
        self.seen: dict[str, float] = {}
        self.gone: dict[str, str] = {}
        self.guard_off: set[str] = set()
        self.changed = threading.Event()

    def on_alive(self, sample: zenoh.Sample) -> None:
        rid = str(sample.key_expr).split("/")[1]
        with self.lock:
            if sample.kind.name == "DELETE":
                self.gone[rid] = f"robot service {rid!r} is gone (its liveliness token vanished)"
            else:
                self.gone.pop(rid, None)
                self.seen[rid] = time.monotonic()
        self.changed.set()

    def check_stale(self, now: float) -> None:
        with self.lock:
            for rid, t in self.seen.items():
                if rid not in self.gone and now - t > STALE_S:
                    self.gone[rid] = (
                        f"no telemetry from robot {rid!r} for {now - t:.1f} s (service, its host or the router is gone)"
                    )

    def on(self, kind: str) -> Callable[[zenoh.Sample], None]:
        model = _MODELS[kind]

        def cb(sample: zenoh.Sample) -> None:
            try:
                msg = S.parse_payload(model, sample.payload.to_bytes())
            except S.PayloadError:
                with self.lock:
                    self.invalid += 1
                return
            rid = msg.robot_id
            with self.lock:
                self.counts[kind] = self.counts.get(kind, 0) + 1
                self.seen[rid] = time.monotonic()
                self.gone.pop(rid, None)
                if isinstance(msg, S.Telemetry):
                    self.telemetry[rid] = msg
                    self.state[rid] = msg.state
                elif isinstance(msg, S.StateChange):
                    self.state[rid] = msg.state
                else:
                    self.events.setdefault(rid, []).append(msg)
                    del self.events[rid][:-20]
            self.changed.set()

        return cb


def _dashboard(latest: _Latest, started: float) -> Any:
    """One column per robot, one row per quantity (fits a narrow terminal)."""
    from rich.table import Table

    with latest.lock:
        robots = sorted(set(latest.state) | set(latest.telemetry))
        table = Table(title=f"p3dx-rt watch  ({time.monotonic() - started:5.1f} s)", expand=False)
        table.add_column("", style="bold")
        for rid in robots or ["(waiting for telemetry)"]:
            table.add_column(rid, no_wrap=True)
        rows: dict[str, list[str]] = {
            k: []
            for k in (
                "state",
                "pose x, y, θ",
                "reference",
                "position error",
                "heading error",
                "estimates α̂ / π̂",
                "sliding S_A / S_P",
                "command v / ω",
                "wake lateness",
                "tick total",
                "deadline misses",
                "battery",
                "guard fwd / rev",
                "last event",
            )
        }
        for rid in robots:
            d = latest.telemetry.get(rid)
            loop = S.LoopStats() if d is None else d.loop
            est, sl, cmd = ({}, {}, {}) if d is None else (d.estimates, d.sliding, d.command)
            evs = latest.events.get(rid)
            ev = evs[-1] if evs else None
            err, he = (None, None) if d is None else (d.position_error_m, d.heading_error_rad)
            state = latest.state.get(rid, "?")
            if rid in latest.gone:
                state = "GONE"
            colour = {"RUNNING": "green", "ESTOP": "bold red", "FAULT": "red", "READY": "cyan", "GONE": "bold red"}.get(
                state, "white"
            )
            rows["state"].append(f"[{colour}]{state}[/]")
            rows["pose x, y, θ"].append(fmt_pose(None if d is None else d.pose))
            rows["reference"].append(fmt_pose(None if d is None else d.reference))
            rows["position error"].append("-" if err is None else f"{err * 1000:.1f} mm")
            rows["heading error"].append("-" if he is None else f"{math.degrees(he):+.2f}°")
            rows["estimates α̂ / π̂"].append(
                "-" if not est else f"{est.get('alpha_hat', math.nan):.4g} / {est.get('pi_hat', math.nan):.4g}"
            )
            rows["sliding S_A / S_P"].append(
                "-" if not sl else f"{sl.get('S_A', math.nan):+.3g} / {sl.get('S_P', math.nan):+.3g}"
            )
            rows["command v / ω"].append(
                "-"
                if not cmd
                else f"{cmd.get('v_m_s', math.nan):+.3f} m/s / {cmd.get('omega_rad_s', math.nan):+.3f} rad/s"
            )
            rows["wake lateness"].append(f"{_f(loop.lateness_ms)} ms")
            rows["tick total"].append(f"{_f(loop.total_ms)} ms")
            rows["deadline misses"].append("-" if loop.misses is None else str(loop.misses))
            bv = None if d is None else d.battery_v
            rows["battery"].append("-" if bv is None else f"{bv:.1f} V")
            rows["guard fwd / rev"].append(
                "[bold yellow]OFF (disabled)[/]"
                if rid in latest.guard_off
                else _guard_cell(None if d is None else d.guard)
            )
            last = latest.gone.get(rid) or ("" if ev is None else f"{ev.kind} {ev.message}")
            rows["last event"].append(last[:64])
        for name, cells in rows.items():
            table.add_row(name, *(cells or ["-"]))
    return table


def _guard_cell(g: S.GuardSample | None) -> str:
    """The collision guard's caps and reasons, red when it lowered the command."""
    if g is None:
        return "-"
    if not g.enabled:
        return "off"

    def one(cap: float | None, why: str | None) -> str:
        return f"{_f(cap)} ({why})" if why not in (None, "clear") else "clear"

    text = f"{one(g.v_max_fwd, g.reason_fwd)} / {one(g.v_max_rev, g.reason_rev)}"
    if g.rotate_ok is False:
        text += " no-turn"
    return f"[red]{text}[/]" if g.limited else text


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def _guard_flag(latest: _Latest, rid: str, tel: S.Telemetry) -> str:
    off = rid in latest.guard_off or (tel.guard is not None and not tel.guard.enabled)
    return "  guard=OFF" if off else ""


def _note_guard(latest: _Latest, rid: str, robot: SyncRobot) -> None:
    """Whether the robot's collision guard is switched off; a SIGTERM during the query still ends the watch."""
    try:
        if guard_disabled(robot.status_dict()):
            latest.guard_off.add(rid)
    except Interrupted:
        raise
    except Exception:  # noqa: BLE001 - not up yet: the dashboard waits for it
        pass


def watch(args: argparse.Namespace, robot: SyncRobot) -> int:
    """`robot`: the SDK's blocking robot (`connect_sync`); its session carries the subscriptions."""
    remote = robot.remote
    latest = _Latest()
    one = args.robot != "*"
    pre = remote.keys.prefix if one else "p3dx/*"
    subs = [remote.session.declare_subscriber(f"{pre}/{k}", latest.on(k)) for k in ("telemetry", "state", "events")]
    if not one:
        subs.append(remote.session.liveliness().declare_subscriber("p3dx/*/alive", latest.on_alive, history=True))

    noted: list[bool] = [False]

    def liveness() -> str | None:
        """The one robot's loss as the SDK saw it (once: fresh telemetry clears GONE on the
        dashboard), and per-robot staleness."""
        if one and robot.lost is not None and not noted[0]:
            noted[0] = True
            with latest.lock:
                latest.gone[args.robot] = robot.lost
            return str(robot.lost)
        latest.check_stale(time.monotonic())
        return None

    try:
        if one:
            _note_guard(latest, args.robot, robot)
        t0 = time.monotonic()
        if sys.stdout.isatty() and not args.plain:
            from rich.live import Live

            with Live(_dashboard(latest, t0), refresh_per_second=4, screen=False) as live:
                while args.duration is None or time.monotonic() - t0 < args.duration:
                    time.sleep(0.25)
                    liveness()
                    live.update(_dashboard(latest, t0))
        else:
            reported: set[str] = set()
            every = max(0.05, args.every)
            next_print = t0 + every
            while args.duration is None or time.monotonic() - t0 < args.duration:
                time.sleep(max(0.0, min(0.1, next_print - time.monotonic())))  # liveness at 10 Hz
                gone_one = liveness()
                if gone_one is not None:
                    print(f"{args.robot}: GONE: {gone_one}", flush=True)
                    print(f"p3dx-rt client watch: {gone_one}", file=sys.stderr, flush=True)
                    return NO_ROBOT
                if time.monotonic() < next_print:
                    continue
                next_print += every
                with latest.lock:
                    items = sorted(latest.telemetry.items())
                    states = dict(latest.state)
                    gone = dict(latest.gone)
                if not items and not states:
                    print(f"t={time.monotonic() - t0:6.1f} s  waiting for telemetry on {pre}/telemetry", flush=True)
                for rid, d in items:
                    if rid in gone:
                        if rid not in reported:
                            print(f"{rid}: GONE: {gone[rid]}", flush=True)
                            reported.add(rid)
                        continue
                    reported.discard(rid)
                    loop = d.loop
                    misses = "-" if loop.misses is None else loop.misses
                    print(
                        f"{rid}: {progress_line(d, t0, fmt_pose, states.get(rid))}  "
                        f"late={_f(loop.lateness_ms)} ms  misses={misses}"
                        f"{_guard_flag(latest, rid, d)}",
                        flush=True,
                    )
        return OK
    except (KeyboardInterrupt, Interrupted):
        return OK
    finally:
        for s in subs:
            s.undeclare()
