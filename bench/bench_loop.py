"""Control-loop timing of the robot service vs a bare asyncio floor, SIP->command latency, CPU and RSS.

    .venv/bin/python bench/bench_loop.py [--quick]

1. Wake lateness (timer wake - requested wake) of the service's tick on its timer (`phase_lock`
   off: phase-locked, a SIP runs the tick and nothing wakes), side by side with a bare
   `asyncio.sleep`-until loop at the same period, in alternating blocks of the same run (so that
   background load hits both alike); idle and with both cores loaded by CPU-hog processes.
   The service runs in this process, RUNNING a circle, against a fake robot in its own process (pty).
2. SIP bytes in -> command bytes out at the service's pty: fake robot (process) <-> a relay process
   that only forwards bytes and timestamps SIPs going in and VEL packets coming out <-> the service
   (process). With the tick phase-locked to SIPs (the default: the step inline in the SIP callback
   under its budget), on a free-running timer, unguarded inline, on the worker thread (the earlier
   design), and (where allowed) with the service and
   the relay under SCHED_FIFO as the unit's optional RT setting gives; plus the SIP age at tick.
3. CPU % of one core and RSS of that service process at T = 0.1 s.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.common import figure, pct, print_figures, until_idle, write_results  # noqa: E402
from bench.procs import proc_cpu_s, proc_rss_mb, set_fifo, set_fifo_possible, start_robot, stop  # noqa: E402
from bench.relay import relay_main  # noqa: E402

PERIOD = 0.1
CIRCLE = {"type": "circle", "center_x": 0.0, "center_y": 1.0, "radius": 1.0, "omega": 0.25, "phase": -math.pi / 2}


def summary_ms(vals: list[float]) -> dict[str, float]:
    return {"n": len(vals), "p50": pct(vals, 0.5) * 1e3, "p99": pct(vals, 0.99) * 1e3, "max": max(vals) * 1e3}


# ------------------------------------------------------------------------------------------ pieces
async def bare_loop(duration: float, period: float = PERIOD) -> list[float]:
    """The floor: absolute deadlines and asyncio.sleep, nothing else on the loop."""
    out = []
    t0 = time.monotonic() + period
    k = 0
    while True:
        due = t0 + k * period
        if due > t0 + duration:
            return out
        delay = due - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        out.append(time.monotonic() - due)
        k += 1


async def service_block(port: str, duration: float, *, phase_lock: bool = True) -> dict[str, Any]:
    """Run the real service (RUNNING a circle) for `duration`; return its wake lateness samples."""
    from p3dx_rt.config import load_config
    from p3dx_rt.services.runtime.robot_service import RobotService
    from p3dx_rt.services.runtime.sdnotify import SdNotifier

    cfg = load_config(port=port, loop={"period_s": PERIOD, "phase_lock": phase_lock, "stats_window": 100_000})
    svc = RobotService(cfg, notifier=SdNotifier({}))
    task = asyncio.create_task(svc.run())
    await until_idle(svc, task)
    svc.arm()
    svc.start_trajectory(CIRCLE)
    n0 = svc.stats.ticks
    lat: list[float] = []
    svc.add_listener("telemetry", lambda d: lat.append(d["tick"]["wake_lateness"]))
    await asyncio.sleep(duration)
    misses = svc.stats.misses
    svc.request_shutdown()
    await asyncio.wait_for(task, 3)
    return {"lateness": lat, "ticks": svc.stats.ticks - n0, "misses": misses}


def start_hogs(n: int) -> list[subprocess.Popen[bytes]]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def lateness_comparison(block_s: float, blocks: int, hogs: int) -> dict[str, Any]:
    robot, path = start_robot("pty")
    hog_procs = start_hogs(hogs) if hogs else []
    bare: list[float] = []
    svc: list[float] = []
    misses = 0
    try:
        time.sleep(0.5)
        for _ in range(blocks):
            bare += asyncio.run(bare_loop(block_s))
            res = asyncio.run(service_block(f"serial://{path}", block_s, phase_lock=False))
            svc += res["lateness"]
            misses += res["misses"]
    finally:
        stop(*hog_procs, timeout=3)
        stop(robot, timeout=3)
    return {"bare": summary_ms(bare), "service": summary_ms(svc), "misses": misses}


# ------------------------------------------------------------------------------------------ child
def child_main(
    port: str, phase_lock: bool, duration: float, thread: bool = True, rt: bool = False, inline: bool = True
) -> int:
    """The service as its own process (for SIP->command latency and CPU/RSS)."""
    if rt and not set_fifo(20):
        print("no SCHED_FIFO here", file=sys.stderr)

    async def go() -> dict[str, Any]:
        from p3dx_rt.config import load_config
        from p3dx_rt.services.runtime.robot_service import RobotService, tune_process
        from p3dx_rt.services.runtime.sdnotify import SdNotifier

        tune_process()  # as `p3dx-rt run` does

        cfg = load_config(
            port=port,
            loop={
                "period_s": PERIOD,
                "phase_lock": phase_lock,
                "stats_window": 100_000,
                "controller_thread": thread,
                "inline_step": inline,
            },
        )
        svc = RobotService(cfg, notifier=SdNotifier({}))
        task = asyncio.create_task(svc.run())
        await until_idle(svc, task)
        svc.arm()
        svc.start_trajectory(CIRCLE)
        errs: list[float] = []
        t_start = time.monotonic()
        svc.add_listener(
            "telemetry",
            lambda d: (
                d["position_error_m"] is not None
                and time.monotonic() - t_start > 3.0
                and errs.append(d["position_error_m"])
            ),
        )
        print("RUNNING", flush=True)
        await asyncio.sleep(duration)
        st = svc.status()
        svc.request_shutdown()
        await asyncio.wait_for(task, 3)
        return {
            "sip_age": st["loop"]["sip_age"],
            "total": st["loop"]["total"],
            "compute": st["loop"]["compute"],
            "write": st["loop"]["write"],
            "misses": st["loop"]["misses"],
            "ticks": st["loop"]["ticks"],
            "window_timeouts": st["loop"]["window_timeouts"],
            "rms_error_m": math.sqrt(sum(e * e for e in errs) / len(errs)) if errs else None,
        }

    res = asyncio.run(go())
    print("RESULT " + json.dumps(res), flush=True)
    return 0


async def latency_run(
    phase_lock: bool, duration: float, thread: bool = True, rt: bool = False, inline: bool = True
) -> dict[str, Any]:
    """Fake robot -> relay (stamps) -> service child; match each VEL to the SIP just before it."""
    import bisect

    robot, robot_tty = start_robot("pty")
    relay = subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), "--relay", robot_tty, "--rt", "1" if rt else "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    try:
        assert relay.stdout is not None
        svc_tty = relay.stdout.readline().decode().strip()
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            str(Path(__file__).resolve()),
            "--child",
            f"serial://{svc_tty}",
            "--phase-lock",
            "1" if phase_lock else "0",
            "--duration",
            str(duration),
            "--thread",
            "1" if thread else "0",
            "--rt",
            "1" if rt else "0",
            "--inline",
            "1" if inline else "0",
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.DEVNULL,
        )
        assert proc.stdout is not None
        line = await asyncio.wait_for(proc.stdout.readline(), 30)
        if not line.startswith(b"RUNNING"):
            raise RuntimeError(f"child: {line!r}")
        t_run = time.monotonic()
        await asyncio.sleep(1.0)  # settle: phase lock converges
        cpu0, w0 = proc_cpu_s(proc.pid), time.monotonic()
        await asyncio.sleep(max(1.0, duration - 2.5))
        cpu1, w1 = proc_cpu_s(proc.pid), time.monotonic()
        rss = proc_rss_mb(proc.pid)
        out = await asyncio.wait_for(proc.stdout.read(), 30)
        await proc.wait()
    finally:
        os.kill(relay.pid, signal.SIGTERM)
        rout, _ = relay.communicate(timeout=10)
        stop(robot, timeout=3)
    stamps = json.loads(rout.split(b"RELAY ", 1)[1])
    result = json.loads(out.split(b"RESULT ", 1)[1])
    sips = stamps["sips"]
    lat = []
    for t in stamps["vels"]:
        if t < t_run + 1.0 or t > w1:  # steady part only: not the start, not the shutdown's VEL 0
            continue
        i = bisect.bisect_right(sips, t) - 1
        if i >= 0:
            lat.append(t - sips[i])
    return {
        "sip_to_cmd": summary_ms(lat),
        "sip_age": result["sip_age"],
        "child": result,
        "cpu_pct": 100 * (cpu1 - cpu0) / (w1 - w0),
        "rss_mb": rss,
    }


# ------------------------------------------------------------------------------------------ main
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short blocks (a smoke run)")
    ap.add_argument("--child", metavar="PORT", help=argparse.SUPPRESS)
    ap.add_argument("--phase-lock", default="1", help=argparse.SUPPRESS)
    ap.add_argument("--duration", type=float, default=10.0, help=argparse.SUPPRESS)
    ap.add_argument("--thread", default="1", help=argparse.SUPPRESS)
    ap.add_argument("--relay", metavar="TTY", help=argparse.SUPPRESS)
    ap.add_argument("--rt", default="0", help=argparse.SUPPRESS)
    ap.add_argument("--inline", default="1", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.relay:
        return relay_main(args.relay, "pty", args.rt == "1")
    if args.child:
        return child_main(
            args.child, args.phase_lock == "1", args.duration, args.thread == "1", args.rt == "1", args.inline == "1"
        )

    block, blocks, lat_s = (3.0, 1, 6.0) if args.quick else (5.0, 6, 25.0)
    idle = lateness_comparison(block, blocks, hogs=0)
    loaded = lateness_comparison(block, blocks, hogs=os.cpu_count() or 2)
    locked = asyncio.run(latency_run(True, lat_s))
    timer = asyncio.run(latency_run(False, lat_s))
    inline = asyncio.run(latency_run(True, lat_s, thread=False))
    worker = asyncio.run(latency_run(True, lat_s, inline=False))
    can_fifo = set_fifo_possible()
    fifo = asyncio.run(latency_run(True, lat_s, rt=True)) if can_fifo else None
    fifo_inline = asyncio.run(latency_run(True, lat_s, thread=False, rt=True)) if can_fifo else None

    figs = []
    for name, res in (("idle", idle), ("loaded", loaded)):
        b, s = res["bare"], res["service"]
        for q in ("p50", "p99", "max"):
            figs.append(figure(f"wake lateness {q}, bare asyncio floor ({name})", "loop", round(b[q], 3), "ms"))
            figs.append(figure(f"wake lateness {q}, service loop ({name})", "loop", round(s[q], 3), "ms"))
        ratio = s["p99"] / b["p99"] if b["p99"] > 0 else math.nan
        figs.append(figure(f"wake lateness p99 ratio service/bare ({name})", "loop", round(ratio, 2), "x", "<= 1.5"))
        figs.append(figure(f"deadline misses during lateness runs ({name})", "loop", res["misses"], "count", "== 0"))
    runs = [
        ("phase-locked", locked),
        ("timer", timer),
        ("phase-locked, controller inline unguarded", inline),
        ("phase-locked, controller on the worker (the earlier design)", worker),
    ]
    if fifo is not None and fifo_inline is not None:
        runs.append(("phase-locked, SCHED_FIFO", fifo))
        runs.append(("phase-locked, SCHED_FIFO, controller inline", fifo_inline))
    for name, res in runs:
        lat = res["sip_to_cmd"]
        goal = "<= 1" if name == "phase-locked" else None
        figs.append(figure(f"SIP->command latency p50, pty ({name})", "loop", round(lat["p50"], 3), "ms"))
        figs.append(figure(f"SIP->command latency p99, pty ({name})", "loop", round(lat["p99"], 3), "ms", goal))
        figs.append(figure(f"SIP->command latency max, pty ({name})", "loop", round(lat["max"], 3), "ms"))
        if res["child"].get("rms_error_m") is not None:
            figs.append(
                figure(
                    f"circle RMS position error after 3 s ({name})",
                    "loop",
                    round(res["child"]["rms_error_m"] * 1e3, 2),
                    "mm",
                )
            )
        sa = res["sip_age"]
        figs.append(figure(f"SIP age at tick p50 ({name})", "loop", round(sa["p50"] * 1e3, 3), "ms"))
        figs.append(figure(f"SIP age at tick p99 ({name})", "loop", round(sa["p99"] * 1e3, 3), "ms"))
    figs.append(
        figure(
            "service CPU at T=0.1 s (phase-locked, RUNNING)", "loop", round(locked["cpu_pct"], 2), "% of a core", "<= 2"
        )
    )
    figs.append(figure("service RSS at T=0.1 s", "loop", round(locked["rss_mb"], 1), "MB", "<= 60"))
    figs.append(figure("service CPU at T=0.1 s (timer, RUNNING)", "loop", round(timer["cpu_pct"], 2), "% of a core"))

    note = (
        "machine shared with other engineers' test runs while this ran; "
        f"{'quick smoke run' if args.quick else f'{blocks}x{block:g} s blocks per mode, {lat_s:g} s latency runs'}"
    )
    path = write_results(
        "loop",
        figs,
        {
            "note": note,
            "period_s": PERIOD,
            "raw": {
                "idle": idle,
                "loaded": loaded,
                "phase_locked": locked,
                "timer": timer,
                "inline": inline,
                "worker": worker,
                "fifo": fifo,
                "fifo_inline": fifo_inline,
            },
        },
    )
    print_figures(figs, path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
