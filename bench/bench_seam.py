"""The command seam on the wire: the stop latch and the late joiner of a fleet e-stop.

    .venv/bin/python -m bench.bench_seam [--quick]

Real services on in-process fake robots, their Zenoh bridges and ROS 2 nodes on 127.0.0.1, driven
by separate client sessions through the contract table's front-end adapters
(tests/support/contract.py). Every figure is read from the ARCOS commands the fake robot received.

1. Stop latch: a setpoint stream (Zenoh teleop at 10 Hz, or ROS 2 cmd_vel at 20 Hz) drives at
   0.3 m/s; an operator's `stop` arrives from another Zenoh client; the stream keeps publishing for
   `hold` seconds after the robot is at rest. Counted: non-zero motion commands on the wire after
   the stop's VEL 0 (goal 0), time from the stop to VEL 0, stream samples refused.
2. Owner gone: the stream's sender loses its live identity (Zenoh owner token withdrawn, ROS 2
   publisher token undeclared) while its samples keep coming: time to VEL 0, motion after (goal 0).
3. Late joiner: a fleet e-stop latches robot 1; robot 2's service starts (its bridge joins the same
   Zenoh network) while robot 1 holds the fleet state. Measured: time from the bridge's attach to
   E_STOP on robot 2's own link, and ENABLE 1 commands after an operator's arm (goal 0).

Writes bench/results/seam.json.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
for p in (ROOT, ROOT / "tests"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from bench.common import figure, pct, print_figures, write_results  # noqa: E402
from p3dx_rt.arcos.commands import Cmd  # noqa: E402


async def _drive_then(r: Any, fe: Any, act: Callable[[], Awaitable[None]]) -> tuple[float, float]:
    """A arms and drives at 0.3 m/s, then `act` runs: (when it ran, when VEL 0 reached the wire)."""
    from support import wait_for

    t0 = r.wire.now()
    await fe.arm("A")
    await wait_for(lambda: r.wire.enables(t0) >= 1, timeout=10)
    await fe.drive("A", 0.3)
    await wait_for(lambda: len(r.wire.motion(t0)) >= 5, timeout=10)
    t_act = r.wire.now()
    await act()
    await wait_for(lambda: r.wire.zero_after(t_act), timeout=3)
    zero_at = next(t for t, c in list(r.robot.received_commands) if t >= t_act and c.cmd == Cmd.VEL and c.int_arg == 0)
    return t_act, zero_at


async def _stop_latch(front_name: str, hold_s: float) -> dict[str, Any]:
    from support import wait_for
    from support.contract import FRONTS, rig

    from p3dx_rt.safety import ServiceState

    async with rig("bs") as r:
        fe = FRONTS[front_name](r)
        await fe.setup()
        try:
            t_stop, zero_at = await _drive_then(r, fe, lambda: fe.stop("B"))
            await wait_for(lambda: r.svc.state is ServiceState.READY, timeout=10)
            n0 = fe.refusals()
            t_rest = time.monotonic()
            # the stream keeps publishing for hold_s at rest; wait on the refusals it earns
            await wait_for(lambda: time.monotonic() - t_rest >= hold_s, timeout=hold_s + 5, step=0.05)
            after = r.wire.motion(zero_at + 1e-6)
            return {
                "front": front_name,
                "motion_after_stop": len(after),
                "stop_to_vel0_ms": (zero_at - t_stop) * 1000.0,
                "refused_at_rest": fe.refusals() - n0,
            }
        finally:
            await asyncio.to_thread(fe.close)


async def _owner_gone(front_name: str) -> dict[str, Any]:
    from support import wait_for
    from support.contract import FRONTS, rig

    async with rig("bo") as r:
        fe = FRONTS[front_name](r)
        await fe.setup()
        try:
            t_gone, zero_at = await _drive_then(r, fe, lambda: fe.vanish("A"))
            n0 = fe.refusals()
            await wait_for(lambda: fe.refusals() >= n0 + 5, timeout=10)
            return {"gone_to_vel0_ms": (zero_at - t_gone) * 1000.0, "motion_after": len(r.wire.motion(zero_at + 1e-6))}
        finally:
            await asyncio.to_thread(fe.close)


async def _late_joiner() -> dict[str, Any]:
    import zenoh
    from support import wait_for
    from support.contract import FRONTS, rig

    from p3dx_rt.services.remote.client import RemoteRobot
    from p3dx_rt.services.zenoh import config as zc

    async with rig("bj") as r:
        fe = FRONTS["fleet"](r)
        await fe.setup()
        try:
            t0 = r.wire.now()
            await fe.estop("A")
            await wait_for(lambda: r.wire.estops(t0) >= 1, timeout=3)
            await wait_for(lambda: bool(r.bridge._fleet_tokens), timeout=3)
            t_attach = time.monotonic()
            async with rig("bl", ep=r.ep) as late:
                # rig() returns once the bridge is attached; E_STOP is on the wire by then or soon after
                await wait_for(lambda: late.wire.estops(0.0) >= 1, timeout=5)
                t_latch = next(t for t, c in list(late.robot.received_commands) if c.cmd == Cmd.E_STOP)
                op = await asyncio.to_thread(
                    lambda: RemoteRobot(zenoh.open(zc.client_config([r.ep])), late.name, owner="opl", owns_session=True)
                )
                try:
                    await asyncio.to_thread(op.declare_token)
                    await wait_for(lambda: "opl" in late.bridge.owners, timeout=5)
                    ta = late.wire.now()
                    rep = await asyncio.to_thread(op.simple, "arm")
                    refused = rep is not None and not rep.ok
                    enables = late.wire.enables(ta)
                finally:
                    await asyncio.to_thread(op.close)
            return {
                "attach_to_estop_ms": (t_latch - t_attach) * 1000.0,
                "arm_refused": refused,
                "enables_after_arm": enables,
                "reason": rep.reason if rep is not None else None,
            }
        finally:
            await asyncio.to_thread(fe.close)


async def main_async(quick: bool) -> list[dict[str, Any]]:
    hold = 2.0 if quick else 5.0
    runs = 2 if quick else 5
    figs: list[dict[str, Any]] = []
    for front in ("zenoh", "ros2"):
        rows = [await _stop_latch(front, hold) for _ in range(runs)]
        figs.append(
            figure(
                f"stop latch ({front} stream): motion commands after stop, {runs} runs x {hold:g} s",
                "stop latch",
                sum(r["motion_after_stop"] for r in rows),
                "commands",
                "== 0",
            )
        )
        figs.append(
            figure(
                f"stop latch ({front} stream): stop -> VEL 0 on the wire, max",
                "stop latch",
                round(max(r["stop_to_vel0_ms"] for r in rows), 2),
                "ms",
            )
        )
        figs.append(
            figure(
                f"stop latch ({front} stream): stream requests refused at rest, min per run",
                "stop latch",
                min(r["refused_at_rest"] for r in rows),
                "requests",
                ">= 1",
            )
        )
    for front in ("zenoh", "ros2"):
        gone = [await _owner_gone(front) for _ in range(runs)]
        figs.append(
            figure(
                f"owner gone ({front}): its token goes -> VEL 0 on the wire, max",
                "owner gone",
                round(max(g["gone_to_vel0_ms"] for g in gone), 2),
                "ms",
                "<= 1000",
            )
        )
        figs.append(
            figure(
                f"owner gone ({front}): motion commands after, while its stream goes on",
                "owner gone",
                sum(g["motion_after"] for g in gone),
                "commands",
                "== 0",
            )
        )
    joins = [await _late_joiner() for _ in range(runs)]
    lat = [j["attach_to_estop_ms"] for j in joins]
    figs.append(
        figure("late joiner: service start -> E_STOP on its wire, p50", "late joiner", round(pct(lat, 0.5), 2), "ms")
    )
    figs.append(
        figure("late joiner: service start -> E_STOP on its wire, max", "late joiner", round(max(lat), 2), "ms")
    )
    figs.append(
        figure(
            f"late joiner: ENABLE 1 after an operator's arm, {runs} joins",
            "late joiner",
            sum(j["enables_after_arm"] for j in joins),
            "commands",
            "== 0",
        )
    )
    figs.append(
        figure("late joiner: arms refused", "late joiner", sum(1 for j in joins if j["arm_refused"]), "of " + str(runs))
    )
    return figs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 runs of each case, 2 s holds (CI)")
    args = ap.parse_args(argv)
    figs = asyncio.run(main_async(args.quick))
    path = write_results("seam", figs, {"quick": args.quick})
    print_figures(figs, path)
    return 0 if all(f["pass"] is not False for f in figs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
