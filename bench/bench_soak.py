"""Soak: the real `p3dx-rt run` (fake robot, Zenoh telemetry) tracking for a long time at T = 0.1 s.

    .venv/bin/python -m bench.bench_soak [--minutes 10] [--quick]     (1 h: --minutes 60)

The service runs as a subprocess - the product's own `cmd_run`, talking to the fake robot (in
this process) over a real pty, with the real Zenoh bridge on a private loopback port; a driver
task inside it arms and keeps an endless circle running (restarting it if
anything stops it), and prints loop statistics once per interval. This process subscribes to the
telemetry (so it really flows), samples the child's RSS and CPU from /proc, and reports deadline
misses, RSS growth (MB/h, least-squares fit after a warm-up), CPU and p99 wake lateness per
interval. Goals: 0 misses, RSS growth <= 2 MB/h. Writes bench/results/soak.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
for _p in (ROOT, ROOT / "tests"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from bench.procs import proc_cpu_s  # noqa: E402

#: the service process runs at the systemd unit's priority (deploy/p3dx-rt.service: Nice=-5); --nice 0 turns it off
NICE = -5
PAGE = os.sysconf("SC_PAGE_SIZE")


def child(interval_s: float, argv: list[str]) -> int:
    """Inside the service process: keep the circle running, print one JSON stats line per interval."""
    from support.fault_procs import run_product_with_driver
    from support.fault_rig import S, circle_through

    async def driver(svc: Any) -> None:
        lateness: list[float] = []
        totals: list[float] = []
        svc.add_listener(
            "telemetry", lambda d: (lateness.append(d["tick"]["wake_lateness"]), totals.append(d["tick"]["total"]))
        )
        restarts = -1
        next_line = time.monotonic() + interval_s
        misses0 = None
        while True:
            await asyncio.sleep(0.1)
            if svc.state in (S.IDLE, S.READY) or (svc.state is S.FAULT and svc.safety.fault_cleared):
                try:
                    svc.arm()
                    await asyncio.sleep(0.3)
                    svc.start_trajectory(circle_through(svc.latest))
                    restarts += 1
                except Exception:  # noqa: BLE001 - retried next round
                    pass
            if time.monotonic() >= next_line:
                next_line += interval_s
                st = svc.stats
                if misses0 is None:
                    misses0 = st.misses
                lat = sorted(lateness)
                tot = sorted(totals)
                lateness.clear()
                totals.clear()

                def p(v: list[float], q: float) -> float | None:
                    return v[min(len(v) - 1, int(q * len(v)))] if v else None

                print(
                    json.dumps(
                        {
                            "t": time.monotonic(),
                            "state": svc.state.value,
                            "ticks": st.ticks,
                            "misses": st.misses,
                            "skipped": st.skipped,
                            "restarts": max(0, restarts),
                            "n": len(lat),
                            "lateness_p50": p(lat, 0.5),
                            "lateness_p99": p(lat, 0.99),
                            "lateness_max": lat[-1] if lat else None,
                            "total_p99": p(tot, 0.99),
                            "transitions": svc.safety.counters.transitions,
                        }
                    ),
                    flush=True,
                )

    return run_product_with_driver(driver, argv)


def _proc_sample(pid: int) -> tuple[float, float]:
    """(RSS MB, CPU seconds) of a process."""
    with open(f"/proc/{pid}/statm") as f:
        rss_pages = int(f.read().split()[1])
    return rss_pages * PAGE / 1e6, proc_cpu_s(pid)


def _slope_per_hour(ts: list[float], ys: list[float]) -> float | None:
    if len(ts) < 3:
        return None
    n = len(ts)
    mt, my = sum(ts) / n, sum(ys) / n
    den = sum((t - mt) ** 2 for t in ts)
    if den == 0:
        return None
    return sum((t - mt) * (y - my) for t, y in zip(ts, ys, strict=True)) / den * 3600.0


async def soak(minutes: float, interval_s: float, sample_s: float = 5.0) -> dict[str, Any]:
    import zenoh

    from p3dx_rt.services.zenoh import config as zc
    from p3dx_rt.services.zenoh.router import free_port

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    tmp = tempfile.TemporaryDirectory(prefix="p3dx-soak-")
    cfg_path = Path(tmp.name) / "zenoh.json5"
    cfg_path.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [endpoint]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("P3DX_RT_")}
    env.update({"P3DX_RT_LOOP__PERIOD_S": "0.1", "PYTHONPATH": str(ROOT)})
    robot_id = f"soak{os.getpid()}"
    # The fake robot lives here, not in the service: its command history (a 10^5-entry deque,
    # ~25 entries/s) would otherwise be measured as the service's RSS growth.
    from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer

    robot_server = FakeRobotServer(FakeRobot(FakeRobotConfig(seed=1)))
    pty_path = await robot_server.serve_pty()
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "bench.bench_soak",
        "--child",
        str(interval_s),
        "--",
        "--port",
        f"serial://{pty_path}",
        "--robot-id",
        robot_id,
        "--zenoh-config",
        str(cfg_path),
        "--log-level",
        "WARNING",
        cwd=str(ROOT),
        env=env,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        preexec_fn=(lambda: os.nice(NICE)) if NICE else None,
    )
    lines: list[dict[str, Any]] = []
    samples: list[tuple[float, float, float]] = []
    received = {"telemetry": 0}
    session = None
    for _ in range(60):  # the service opens its Zenoh session in the background
        try:
            session = await asyncio.to_thread(zenoh.open, zc.client_config([endpoint]))
            break
        except zenoh.ZError:
            await asyncio.sleep(0.5)
    if session is None:
        proc.kill()
        await proc.wait()
        raise RuntimeError(f"could not reach the service's Zenoh endpoint {endpoint}")

    def on_tel(_: Any) -> None:
        received["telemetry"] += 1

    sub = None
    t0 = time.monotonic()
    t_end = t0 + minutes * 60.0

    async def read_lines() -> None:
        assert proc.stdout is not None
        while True:
            line = await proc.stdout.readline()
            if not line:
                return
            try:
                lines.append(json.loads(line))
            except json.JSONDecodeError:
                pass

    reader = asyncio.create_task(read_lines())
    stderr_tail = b""
    tel_count, tel_wall, rc = 0, 1e-9, None
    try:
        await asyncio.sleep(1.0)
        sub = session.declare_subscriber(f"p3dx/{robot_id}/telemetry", on_tel)
        t_sub = time.monotonic()
        while time.monotonic() < t_end and proc.returncode is None:
            try:
                rss, cpu = _proc_sample(proc.pid)
            except (OSError, ValueError, IndexError):
                break
            samples.append((time.monotonic() - t0, rss, cpu))
            await asyncio.sleep(sample_s)
        tel_count = received["telemetry"]
        tel_wall = time.monotonic() - t_sub
        proc.send_signal(signal.SIGTERM)
        rc = await asyncio.wait_for(proc.wait(), timeout=10)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        if sub is not None:
            sub.undeclare()
        await asyncio.to_thread(session.close)
        await asyncio.wait_for(reader, 5)
        if proc.stderr is not None:
            stderr_tail = (await proc.stderr.read())[-2000:]
        await robot_server.aclose()
        tmp.cleanup()
    wall = samples[-1][0] - samples[0][0] if len(samples) > 1 else 0.0
    warm = min(60.0, 0.2 * wall)
    fit = [(t, r) for t, r, _ in samples if t >= warm]
    growth = _slope_per_hour([t for t, _ in fit], [r for _, r in fit])
    cpu_pct = 100.0 * (samples[-1][2] - samples[0][2]) / wall if wall > 0 else None
    steady = lines[1:] if len(lines) > 1 else lines
    misses = (lines[-1]["misses"] - lines[0]["misses"]) if len(lines) > 1 else None
    return {
        "minutes": minutes,
        "exit": rc,
        "samples": samples,
        "lines": lines,
        "rss_start_mb": samples[0][1] if samples else None,
        "rss_end_mb": samples[-1][1] if samples else None,
        "rss_growth_mb_h": growth,
        "cpu_pct": cpu_pct,
        "misses": misses,
        "misses_total": lines[-1]["misses"] if lines else None,
        "ticks": lines[-1]["ticks"] if lines else None,
        "restarts": lines[-1]["restarts"] if lines else None,
        "lateness_p99_ms": [None if ln["lateness_p99"] is None else 1000 * ln["lateness_p99"] for ln in steady],
        "lateness_p99_max_ms": max(
            (1000 * ln["lateness_p99"] for ln in steady if ln["lateness_p99"] is not None), default=None
        ),
        "total_p99_max_ms": max((1000 * ln["total_p99"] for ln in steady if ln["total_p99"] is not None), default=None),
        "telemetry_received": tel_count,
        "telemetry_rate_hz": tel_count / max(1e-9, tel_wall),
        "stderr_tail": stderr_tail.decode(errors="replace"),
    }


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    ts = [s[0] / 60 for s in res["samples"]]
    a1.plot(ts, [s[1] for s in res["samples"]], label="RSS")
    a1.set_ylabel("RSS (MB)")
    a1.set_title(
        f"soak {res['minutes']:g} min at T = 0.1 s: RSS growth {res['rss_growth_mb_h']:.2f} MB/h, "
        f"{res['misses']} misses"
    )
    lt = [(ln["t"] - res["lines"][0]["t"]) / 60 for ln in res["lines"][1:]]
    a2.plot(lt, res["lateness_p99_ms"], marker="o", label="p99 wake lateness per interval")
    a2.set_ylabel("p99 lateness (ms)")
    a2.set_xlabel("minutes")
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        rest = argv[2:]
        if rest[:1] == ["--"]:
            rest = rest[1:]
        return child(float(argv[1]), rest)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=None, help="duration (default 10; 1 h = 60)")
    ap.add_argument("--quick", action="store_true", help="1 minute")
    ap.add_argument("--interval", type=float, default=None, help="seconds per statistics line")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--nice", type=int, default=-5, help="the service's nice value, as the unit's Nice= (default -5)")
    ap.add_argument(
        "--write", action="store_true", help="with --quick: write the results anyway (they replace the full run's)"
    )
    ap.add_argument("--topic", default="soak", help="results file bench/results/<topic>.json (default soak)")
    args = ap.parse_args(argv)
    global NICE
    NICE = args.nice
    minutes = args.minutes if args.minutes is not None else (1.0 if args.quick else 10.0)
    interval = args.interval or (10.0 if minutes <= 2 else 30.0)
    res = asyncio.run(soak(minutes, interval))
    print(f"soak {minutes:g} min at T = 0.1 s (exit {res['exit']})")
    print(
        f"  ticks {res['ticks']}, deadline misses {res['misses']} (total {res['misses_total']}), "
        f"trajectory restarts {res['restarts']}"
    )
    print(f"  RSS {res['rss_start_mb']:.1f} -> {res['rss_end_mb']:.1f} MB, growth {res['rss_growth_mb_h']} MB/h")
    print(f"  CPU {res['cpu_pct']:.2f} % of a core (service + Zenoh; the fake robot runs in the bench process)")
    print(
        f"  p99 wake lateness per {interval:g} s: {[round(x, 2) for x in res['lateness_p99_ms'] if x is not None]} ms"
    )
    print(f"  telemetry received {res['telemetry_received']} ({res['telemetry_rate_hz']:.1f} Hz)")
    if res["exit"] != 0:
        print(res["stderr_tail"])
    ok = res["misses"] == 0 and res["rss_growth_mb_h"] is not None and res["rss_growth_mb_h"] <= 2.0
    if not args.no_write and (args.write or not args.quick):
        from bench.common import RESULTS_DIR, figure, write_results

        g = "soak" if args.topic == "soak" else f"soak ({minutes:g} min)"
        png = RESULTS_DIR / f"{args.topic}.png"
        try:
            plot(res, png)
        except Exception as exc:  # noqa: BLE001 - the numbers matter more than the picture
            print(f"plot failed: {exc}")
        figs = [
            figure("soak duration", g, minutes, "min", None),
            figure("soak deadline misses", g, res["misses"], "count", "== 0"),
            figure(
                "soak RSS growth (linear fit)",
                g,
                None if res["rss_growth_mb_h"] is None else round(res["rss_growth_mb_h"], 3),
                "MB/h",
                "<= 2",
            ),
            figure("soak RSS at end (service + Zenoh)", g, round(res["rss_end_mb"], 1), "MB"),
            figure("soak CPU (service + Zenoh)", g, round(res["cpu_pct"], 2), "% of a core"),
            figure(
                "soak p99 wake lateness, worst interval",
                g,
                None if res["lateness_p99_max_ms"] is None else round(res["lateness_p99_max_ms"], 3),
                "ms",
            ),
            figure(
                "soak p99 tick total, worst interval",
                g,
                None if res["total_p99_max_ms"] is None else round(res["total_p99_max_ms"], 3),
                "ms",
            ),
            figure("soak telemetry rate received", g, round(res["telemetry_rate_hz"], 2), "Hz", ">= 9"),
            figure("soak exit status after SIGTERM", g, res["exit"], "code", "== 0"),
        ]
        extra = {"soak": {k: v for k, v in res.items() if k not in ("stderr_tail",)}, "plot": str(png.name)}
        path = write_results(args.topic, figs, extra)
        print(f"wrote {path}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
