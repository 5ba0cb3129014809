"""The collision guard demo: the fake robot in a room with a box, the service stopping it short of walls.

One process, loopback only: the fake robot serves ARCOS on a TCP port on 127.0.0.1, the robot service
connects to it with the collision guard on, and an operator script (teleop, as a person with a
joystick would) drives straight at the box, turns, drives at the wall, and backs up. The guard slows
and stops the robot; nothing in the script knows where the walls are. Writes under `--out`:
`room.png` (the map, the true path coloured by what the guard did, the sonar echoes, the stop
points), `room.json` (figures) and `room.md`, and prints the paths of the plot and summary last.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from p3dx_rt.geometry import Segment as Seg
from p3dx_rt.geometry import rectangle_clearance

if TYPE_CHECKING:
    from p3dx_rt.records import TelemetryRecord
    from p3dx_rt.state import RobotState

#: The fake robot's example map (ARIA .map): a 6 x 5 m room, a 0.6 m box 2.5 m ahead of the start.
MAP = "room_box"

#: (label, v m/s, omega rad/s, seconds). Each step ends early once the robot has stood still 0.6 s.
SCRIPT: list[tuple[str, float, float, float]] = [
    ("forward at the box", 0.5, 0.0, 10.0),
    ("turn left in place", 0.0, 0.6, math.pi / 2 / 0.6),
    ("forward at the wall", 0.6, 0.0, 10.0),
    ("turn right in place", 0.0, -0.6, math.pi / 2 / 0.6),
    ("forward past the box to the far wall", 0.75, 0.0, 10.0),
    ("back up", -0.3, 0.0, 4.0),
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo-output", help="output folder (default demo-output/)")
    parser.add_argument("--clearance", type=float, default=0.25, help="guard clearance, m (default 0.25)")
    parser.add_argument("--period", type=float, default=0.1, help="control period T, s (default 0.1)")


#: one truth sample: (t s, x m, y m, theta rad, speed m/s, the guard's verdict in the latest tick)
Truth = tuple[float, float, float, float, float, str]


@dataclass
class RoomRun:
    """What one drive through the room gave: the map, the true path, the service's typed records."""

    segs: list[Seg]
    truth: list[Truth]
    telemetry: list[TelemetryRecord]
    hits: list[tuple[float, float]]
    steps: list[dict[str, Any]]
    min_clearance_m: dict[str, float]
    clearance_m: float
    status: dict[str, Any]
    bumped: bool
    stops: list[tuple[float, float]] = field(default_factory=list)


def _verdict(telemetry: list[TelemetryRecord], key: str) -> object:
    """A field of the guard's view in the newest tick record (None before the first)."""
    return telemetry[-1].guard.get(key) if telemetry else None


def _clearance(pose: tuple[float, float, float], segs: list[Seg], front: float, rear: float, hw: float) -> float:
    """True distance body rectangle -> nearest segment (0 when touching or through)."""
    return rectangle_clearance(pose, segs, front, rear, hw)


async def _drive(out: Path, clearance_m: float, period_s: float, say: Callable[[str], None]) -> RoomRun:
    from p3dx_rt.collision import P3DX_SONAR_RING
    from p3dx_rt.config import load_config
    from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer
    from p3dx_rt.safety import CommandRejected, ServiceState
    from p3dx_rt.services.runtime.robot_service import RobotService
    from p3dx_rt.services.runtime.sdnotify import SdNotifier

    S = ServiceState
    robot = FakeRobot(FakeRobotConfig(seed=1, map_path=MAP, sonar_model="p3dx"))
    segs: list[Seg] = [(x1 / 1000, y1 / 1000, x2 / 1000, y2 / 1000) for x1, y1, x2, y2 in robot.world.segments]
    server = FakeRobotServer(robot)
    host, port = await server.serve_tcp("127.0.0.1", 0)
    say(f"fake robot in the {MAP!r} map (6 x 5 m room, a box ahead), ARCOS on tcp://{host}:{port}")
    config = load_config(
        port=f"tcp://{host}:{port}",
        robot_id="room",
        loop={"period_s": period_s},
        safety={"collision": {"clearance_m": clearance_m}},
    )
    gc = config.safety.collision
    svc = RobotService(config, notifier=SdNotifier({}))
    telemetry: list[TelemetryRecord] = []
    odom: list[RobotState] = []
    truth: list[Truth] = []
    svc.add_record_listener("telemetry", telemetry.append)
    svc.add_record_listener("odom", odom.append)
    task = asyncio.create_task(svc.run())

    def state() -> ServiceState:
        """Read afresh each time: arm() and the service task change it between reads."""
        return svc.state

    steps: list[dict[str, Any]] = []
    min_clear = {"driving": math.inf, "turning": math.inf}
    try:
        t_end = time.monotonic() + 10
        while state() is not S.IDLE:
            if time.monotonic() > t_end or task.done():
                raise RuntimeError("the service did not connect to the fake robot")
            await asyncio.sleep(0.05)
        svc.arm()
        await asyncio.sleep(0.6)
        t0 = time.monotonic()
        for label, v, w, dur in SCRIPT:
            if state() not in (S.READY, S.RUNNING):
                break
            if svc.safety.stop_latch is not None:
                svc.arm()  # the operator re-arms deliberately after a latched stop
            say(f"{label}: teleop v={v:+.2f} m/s omega={w:+.2f} rad/s")
            start = time.monotonic()
            moved, still_since, nxt = False, None, start
            x0, y0, _ = robot.true_pose
            while time.monotonic() - start < dur:
                now = time.monotonic()
                if now >= nxt:
                    try:
                        svc.teleop(v, w)
                    except CommandRejected as e:
                        say(f"  refused: {e.reason}")
                        break
                    nxt = now + 0.1
                pose = robot.true_pose
                sv, sw = robot.speeds
                limited = _verdict(telemetry, "limited")
                why = _verdict(telemetry, "reason_fwd" if v >= 0 else "reason_rev") if limited else "clear"
                truth.append((now - t0, *pose, sv, str(why)))
                kind = "turning" if v == 0.0 else "driving"
                min_clear[kind] = min(
                    min_clear[kind], _clearance(pose, segs, gc.front_extent_m, gc.rear_extent_m, gc.half_width_m)
                )
                moved |= abs(sv) > 0.03 or abs(sw) > 0.1
                if moved and abs(sv) < 0.005 and abs(sw) < 0.02:
                    still_since = still_since or now
                    if now - still_since > 0.6:
                        break
                else:
                    still_since = None
                await asyncio.sleep(0.02)
            svc.stop()
            for _ in range(60):
                if svc.state is S.READY:
                    break
                await asyncio.sleep(0.05)
            x1, y1, _ = robot.true_pose
            steps.append(
                {
                    "step": label,
                    "moved_m": round(math.hypot(x1 - x0, y1 - y0), 3),
                    "guard_fwd": _verdict(telemetry, "reason_fwd"),
                    "guard_rev": _verdict(telemetry, "reason_rev"),
                    "clearance_now_m": round(
                        _clearance(robot.true_pose, segs, gc.front_extent_m, gc.rear_extent_m, gc.half_width_m), 3
                    ),
                }
            )
            say(f"  moved {steps[-1]['moved_m']:.2f} m, true clearance now {steps[-1]['clearance_now_m']:.2f} m")
        status = svc.status()
    finally:
        svc.request_shutdown()
        try:
            await asyncio.wait_for(task, timeout=5)
        finally:
            await server.aclose()
    hits = []
    for st in odom:
        x, y, th = st.x, st.y, st.theta
        c, s = math.cos(th), math.sin(th)
        for num, rng in st.sonar:
            if rng >= gc.max_range_m - 1e-3 or not 0 <= num < len(P3DX_SONAR_RING):
                continue
            sx, sy, sh = P3DX_SONAR_RING[num]
            ox, oy = x + sx * c - sy * s, y + sx * s + sy * c
            hits.append((ox + rng * math.cos(th + sh), oy + rng * math.sin(th + sh)))
    return RoomRun(
        segs=segs,
        truth=truth,
        telemetry=telemetry,
        hits=hits,
        steps=steps,
        min_clearance_m=min_clear,
        clearance_m=clearance_m,
        status=status,
        bumped=any(st.bumped for st in odom) or any(t.contact for t in robot.truth_history),
    )


def _plot(res: RoomRun, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 6.5))
    for x1, y1, x2, y2 in res.segs:
        ax.plot([x1, x2], [y1, y2], color="black", lw=2.5)
    if res.hits:
        hx, hy = zip(*res.hits, strict=True)
        ax.scatter(hx, hy, s=6, color="tab:blue", alpha=0.25, label="sonar echoes (beam centre)")
    # the path, coloured by the guard's verdict in the latest tick
    truth = res.truth
    colours = {
        "clear": "tab:green",
        "slow_zone": "gold",
        "obstacle": "tab:red",
        "unknown": "tab:purple",
        "sonar_off": "tab:purple",
        "guard_off": "tab:gray",
    }
    seen: set[str] = set()
    for k in range(1, len(truth)):
        _, x, y, _, _, lbl = truth[k]
        ax.plot(
            [truth[k - 1][1], x],
            [truth[k - 1][2], y],
            color=colours.get(lbl, "tab:green"),
            lw=3,
            label=None if lbl in seen else f"path: {'not limited' if lbl == 'clear' else 'guard: ' + lbl}",
        )
        seen.add(lbl)
    for sx, sy in res.stops:
        ax.plot(sx, sy, marker="X", color="tab:red", ms=11, ls="none")
    if res.stops:
        ax.plot([], [], marker="X", color="tab:red", ms=11, ls="none", label="stopped by the guard")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    mc = res.min_clearance_m
    ax.set_title(
        f"collision guard: clearance {res.clearance_m:.2f} m; smallest true clearance "
        f"{mc['driving']:.3f} m driving, {mc['turning']:.3f} m turning in place"
    )
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)

    def say(msg: str) -> None:
        print(f"[demo-room] {msg}", flush=True)

    res = asyncio.run(_drive(out, args.clearance, args.period, say))
    # where the guard stopped the robot: it came to rest while the guard was limiting
    truth = res.truth
    res.stops = [
        (truth[k][1], truth[k][2])
        for k in range(1, len(truth))
        if abs(truth[k - 1][4]) > 0.005 >= abs(truth[k][4]) and truth[k][5] != "clear"
    ]
    png = out / "room.png"
    _plot(res, png)
    limited = sum(1 for rec in res.telemetry if rec.guard.get("limited"))
    summary = {
        "clearance_m": res.clearance_m,
        "min_true_clearance_driving_m": round(res.min_clearance_m["driving"], 4),
        "min_true_clearance_turning_m": round(res.min_clearance_m["turning"], 4),
        "bumper_contact": res.bumped,
        "telemetry_samples": len(res.telemetry),
        "guard_limited_ticks": limited,
        "sonar_echoes": len(res.hits),
        "steps": res.steps,
        "final_state": res.status["state"],
    }
    (out / "room.json").write_text(json.dumps(summary, indent=2) + "\n")
    lines = [
        "# p3dx-rt collision guard demo",
        "",
        f"- configured clearance {summary['clearance_m']:.2f} m; smallest true clearance "
        f"{summary['min_true_clearance_driving_m']:.3f} m while driving, "
        f"{summary['min_true_clearance_turning_m']:.3f} m while turning in place (rotate_clearance_m "
        "applies there); bumper contact: " + ("yes" if summary["bumper_contact"] else "no"),
        f"- the guard lowered {limited} of {summary['telemetry_samples']} commands",
        "",
    ]
    lines += [
        f"- {s['step']}: moved {s['moved_m']:.2f} m, guard ahead/behind: {s['guard_fwd']}/{s['guard_rev']}, "
        f"true clearance {s['clearance_now_m']:.2f} m"
        for s in res.steps
    ]
    lines.append("")
    md = out / "room.md"
    md.write_text("\n".join(lines))
    print("\n".join(lines[2:-1]))
    print(png)
    print(md)
    ok = not summary["bumper_contact"] and summary["min_true_clearance_driving_m"] > 0.0
    return 0 if ok else 1
