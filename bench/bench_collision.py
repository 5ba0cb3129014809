"""Collision guard benchmark: stopping clearance over randomised approaches, and the guard's cost.

    .venv/bin/python -m bench.bench_collision [--quick] [--n N] [--seed S]

- Approaches: the fake robot's sans-I/O core (real ARCOS bytes both ways, its sonar model, its
  footprint) in a closed loop with the service's safety core on a simulated clock: SIPs are decoded
  with the driver's codec, every command passes `SafetySupervisor.gate()` (guard, then the
  acceleration limiter), one tick per SIP at T = 0.1 s or every third SIP at T = 0.3 s (phase
  locked, as the service runs). Each run picks a speed (0.2 .. 0.75 m/s), an angle to the wall
  (30 .. 90 deg), a distance and one of the maps (a wall, a box, a corridor end, a doorway jamb) and
  drives straight at it until the robot stands still. Figures: min / p5 / median of the true
  clearance (footprint to nearest wall), contacts (bumper bits or footprint touching).
- Cost: microseconds per `limit()` (one per tick) and per `observe()` (one per SIP) with a full ring
  of readings in the guard, timed over many calls.

Writes bench/results/collision.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.common import figure, pct, write_results  # noqa: E402
from p3dx_rt.arcos import commands as C  # noqa: E402
from p3dx_rt.arcos.framing import StreamParser  # noqa: E402
from p3dx_rt.arcos.packets import SIP_MOVING, SIP_STOPPED, decode_sip  # noqa: E402
from p3dx_rt.arcos.units import Odometry, sip_to_state, units_for_subclass  # noqa: E402
from p3dx_rt.collision import CollisionConfig, CollisionGuard  # noqa: E402
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig  # noqa: E402
from p3dx_rt.geometry import rectangle_clearance  # noqa: E402
from p3dx_rt.mapping import quantise_velocity  # noqa: E402
from p3dx_rt.safety import SafetyLimits, SafetySupervisor, SafetyTimeouts  # noqa: E402

Seg = tuple[float, float, float, float]
BODY_FRONT, BODY_REAR, BODY_HALF_W = 0.177, 0.268, 0.1965


# ------------------------------------------------------------------ truth geometry
def true_clearance(pose: tuple[float, float, float], segs: list[Seg]) -> float:
    """Distance between the body rectangle and the nearest segment; 0 when touching, through or inside."""
    return rectangle_clearance(pose, segs, BODY_FRONT, BODY_REAR, BODY_HALF_W)


# ------------------------------------------------------------------ worlds (robot starts at 0,0 heading +x)
def world(kind: str, gap: float, angle_deg: float, rng: random.Random) -> list[Seg]:
    """`gap` from the front face to the first thing on the centre line; `angle_deg` wall to heading."""
    a = math.radians(angle_deg)
    cx = BODY_FRONT + gap
    ux, uy = math.cos(a), math.sin(a)
    if kind == "wall":
        return [(cx - 3 * ux, -3 * uy, cx + 3 * ux, 3 * uy)]
    if kind == "box":
        h = rng.uniform(0.15, 0.4)  # half-size; offset so the robot hits it off-centre
        oy = rng.uniform(-0.25, 0.25)
        pts = [(-h, -h), (h, -h), (h, h), (-h, h)]
        rot = [(cx + h + px * ux - py * uy, oy + px * uy + py * ux) for px, py in pts]
        return [(*rot[i], *rot[(i + 1) % 4]) for i in range(4)]
    if kind == "corridor_end":  # a 1.2 m corridor closed by a wall
        w = 0.6
        return [(-1.0, w, cx + 1.0, w), (-1.0, -w, cx + 1.0, -w), (cx - 0.6 * ux, -0.6 * uy, cx + 0.6 * ux, 0.6 * uy)]
    if kind == "jamb":  # a door whose jamb overlaps half the robot's width
        oy = rng.choice((-1, 1)) * rng.uniform(0.0, 0.15)
        return [(cx, oy, cx, oy + rng.choice((-1, 1)) * 3.0)]
    raise ValueError(kind)


def _write_map(segs: list[Seg], folder: Path, n: int) -> str:
    p = folder / f"world{n}.txt"
    p.write_text(
        "".join(f"line {x1 * 1000:.1f} {y1 * 1000:.1f} {x2 * 1000:.1f} {y2 * 1000:.1f}\n" for x1, y1, x2, y2 in segs)
    )
    return str(p)


def _robot_config(map_path: str, seed: int, dropout: float = 0.0) -> FakeRobotConfig:
    names = {f.name for f in dataclasses.fields(FakeRobotConfig)}
    kw: dict[str, Any] = {"map_path": map_path, "seed": seed}
    if dropout:
        kw["sonar_dropout"] = dropout
    if "sonar_model" in names:  # the ring's firing order and cone model, where the fake has them
        kw["sonar_model"] = "p3dx"
    return FakeRobotConfig(**kw)


class ClosedLoop:
    """Fake robot core + codec + safety core on one simulated clock."""

    def __init__(self, robot_cfg: FakeRobotConfig, period_s: float, guard_cfg: CollisionConfig) -> None:
        self.t = 1000.0
        self.robot = FakeRobot(robot_cfg, clock=lambda: self.t)
        self.parser = StreamParser()
        self.units = units_for_subclass(robot_cfg.subclass)
        self.odo = Odometry(self.units)
        self.guard = CollisionGuard(guard_cfg, period_s=period_s, max_speed_m_s=0.75)
        self.sup = SafetySupervisor(SafetyLimits(), SafetyTimeouts(), clock=lambda: self.t, collision=self.guard)
        self.period = period_s
        self.sips = 0
        self.seq = 0
        self.latest: Any = None
        self.robot.connect(self.t)
        for n in range(3):
            self._send(C.sync(n))
        self._send(C.open_(1))
        self._send(C.enable(1))
        self.sup.on_connecting()
        self.run(0.5)
        self.sup.on_connected()
        self.sup.arm()
        self.run(0.4)  # a full sonar ring

    def _send(self, packet: bytes) -> None:
        self.parser.feed(self.robot.feed(packet, self.t))

    def run(self, seconds: float, v_cmd: float | None = None, dt: float = 0.01) -> None:
        end = self.t + seconds
        sips_per_tick = max(1, round(self.period / 0.1))
        while self.t < end - 1e-9:
            self.t += dt
            for f in self.parser.feed(self.robot.tick(self.t)):
                if f.type not in (SIP_STOPPED, SIP_MOVING):
                    continue
                st = sip_to_state(decode_sip(f), self.units, self.odo, self.t, self.seq)
                self.seq += 1
                self.latest = st
                self.sup.on_robot_state(
                    st.t,
                    v=st.v,
                    omega=st.omega,
                    stall=st.stalled,
                    bumpers=(st.bumpers_front << 8) | st.bumpers_rear,
                    battery_v=st.battery_v,
                )
                self.guard.observe(
                    st.t, st.x, st.y, st.theta, st.v, st.sonar, sonar_on=bool(st.sonar) or bool(st.flags & 0b11110)
                )
                self.sips += 1
                if v_cmd is not None and self.sips % sips_per_tick == 0:
                    if self.sup.state.value == "READY" and self.sup.stop_latch is None:
                        self.sup.teleop(v_cmd, 0.0)
                    elif self.sup.motion is not None:
                        self.sup.teleop(v_cmd, 0.0)
                    v, w = self.sup.gate(v_cmd, 0.0, self.period)
                    q = quantise_velocity(v, w)
                    self._send(C.vel(q.v_mm_s))
                    self._send(C.rvel(q.omega_deg_s))


def approach(n: int, rng: random.Random, folder: Path, dropout: float = 0.0) -> dict[str, Any]:
    kind = rng.choice(("wall", "wall", "box", "corridor_end", "jamb"))
    speed = rng.uniform(0.2, 0.75)
    angle = rng.uniform(30.0, 90.0) * rng.choice((1, -1))
    period = rng.choice((0.1, 0.3))
    # far enough to reach the speed (fake accel 0.3 m/s^2) and then brake
    gap = speed * speed / 0.6 + speed * speed / 0.6 + 0.6 + rng.uniform(0.0, 0.8)
    segs = world(kind, gap, angle % 180.0, rng)
    loop = ClosedLoop(_robot_config(_write_map(segs, folder, n), n, dropout), period, CollisionConfig())
    robot = loop.robot
    min_clear = true_clearance(robot.true_pose, segs)
    top = 0.0
    contact = False
    still = 0.0
    for _ in range(int(30 / 0.1)):
        loop.run(0.1, v_cmd=speed)
        pose = robot.true_pose
        min_clear = min(min_clear, true_clearance(pose, segs))
        v = abs(robot.speeds[0])
        top = max(top, v)
        contact |= bool(any(robot.bumpers)) or bool(getattr(robot, "contact", False)) or min_clear <= 0.0
        still = still + 0.1 if v < 0.005 and top > 0.05 else 0.0
        if still >= 0.5:
            break
    return {
        "kind": kind,
        "speed_m_s": round(speed, 3),
        "angle_deg": round(angle, 1),
        "period_s": period,
        "start_gap_m": round(gap, 3),
        "top_speed_m_s": round(top, 3),
        "min_clearance_m": round(min_clear, 4),
        "contact": contact,
        "guard_limited": loop.guard.limited_commands,
    }


def guard_cost(n_calls: int) -> dict[str, float]:
    """Per-call cost of limit() and observe() with a full, fresh ring (typical tick)."""
    g = CollisionGuard(CollisionConfig(), period_s=0.1)
    rng = random.Random(7)
    ring = [(i, rng.uniform(0.3, 5.0)) for i in range(16)]
    t = 10.0
    g.observe(t, 0.0, 0.0, 0.0, 0.3, ring)
    lim, obs = [], []
    few = ring[:5]
    for k in range(n_calls):
        t += 0.001
        a = time.perf_counter_ns()
        g.limit(t, 0.5, 0.1)
        b = time.perf_counter_ns()
        g.observe(t, 0.001 * k, 0.0, 0.0, 0.3, few)  # a SIP of the firing ring carries ~5 readings
        c = time.perf_counter_ns()
        lim.append((b - a) / 1000)
        obs.append((c - b) / 1000)
    return {
        "limit_p50_us": statistics.median(lim),
        "limit_p99_us": pct(lim, 0.99),
        "limit_max_us": max(lim),
        "observe5_p50_us": statistics.median(obs),
        "observe5_p99_us": pct(obs, 0.99),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--quick", action="store_true", help="12 approaches, fewer timing calls (not written unless --write)"
    )
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument(
        "--dropout", type=float, default=0.0, help="fake sonar dropout probability (results: collision_dropoutNN)"
    )
    args = ap.parse_args(argv)
    n = 12 if args.quick else args.n
    rng = random.Random(args.seed)
    runs = []
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as d:
        for k in range(n):
            r = approach(k, rng, Path(d), args.dropout)
            runs.append(r)
            print(
                f"[{k + 1:3d}/{n}] {r['kind']:12s} v={r['speed_m_s']:.2f} angle={r['angle_deg']:+6.1f} "
                f"T={r['period_s']} top={r['top_speed_m_s']:.2f} clearance={r['min_clearance_m']:.3f} m"
                f"{'  CONTACT' if r['contact'] else ''}",
                flush=True,
            )
    wall_s = time.monotonic() - t0
    clear = [r["min_clearance_m"] for r in runs]
    contacts = sum(r["contact"] for r in runs)
    cfg = CollisionConfig()
    cost = guard_cost(2000 if args.quick else 20000)
    figs = [
        figure("approaches", "clearance", n, "runs", ">= 50"),
        figure("contacts", "clearance", contacts, "runs", "== 0"),
        figure("min true clearance", "clearance", min(clear), "m"),
        figure("p5 true clearance", "clearance", pct(clear, 0.05), "m", f">= {0.8 * cfg.clearance_m:.3f}"),
        figure("median true clearance", "clearance", statistics.median(clear), "m"),
        figure("guard limit() per tick p50", "cost", cost["limit_p50_us"], "us", "<= 50"),
        figure("guard limit() per tick p99", "cost", cost["limit_p99_us"], "us", "<= 50"),
        figure("guard observe() per SIP (5 readings) p50", "cost", cost["observe5_p50_us"], "us"),
        figure("guard observe() per SIP (5 readings) p99", "cost", cost["observe5_p99_us"], "us"),
    ]
    for f in figs:
        print(
            f"{f['name']:45s} {f['value']:10.4g} {f['unit']:5s} {f['goal'] or '':>8s} "
            f"{'' if f['pass'] is None else ('pass' if f['pass'] else 'FAIL')}"
        )
    if not args.quick or args.write:
        sonar = (
            "p3dx cone + firing order"
            if "sonar_model" in {f.name for f in dataclasses.fields(FakeRobotConfig)}
            else "centre ray, all 16 per SIP"
        )
        path = write_results(
            "collision" if not args.dropout else f"collision_dropout{round(args.dropout * 100):02d}",
            figs,
            {
                "configured_clearance_m": cfg.clearance_m,
                "sonar_dropout": args.dropout,
                "fake_sonar": sonar,
                "wall_s": round(wall_s, 1),
                "cost_detail_us": cost,
                "runs": runs,
            },
        )
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
