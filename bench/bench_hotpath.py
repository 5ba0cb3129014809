"""SIP -> command latency and CPU: the robot service against a bare Python responder (the floor).

    .venv/bin/python bench/bench_hotpath.py [--quick] [--rounds N] [--seconds S]

One interleaved run: for each round, for each link (TCP, pty) and period (T = 0.1, 0.3 s), the
floor and then the service, each as its own process, behind the same timestamping relay:

    fake robot (process) <-> relay (process: forwards bytes, stamps SIPs out, VEL in) <-> driver

- floor: a blocking-I/O Python program that does the ARCOS handshake and answers every SIP with one
  VEL + RVEL write (at T = 0.3 s, every third SIP: the same command rate as the service).
- service: `RobotService` RUNNING a circle, the Zenoh bridge attached (telemetry on), and one
  subscriber to telemetry in this process.

Latency = the SIP's last byte forwarded -> the first byte of the VEL answering it (the first VEL
within 50 ms of the SIP). CPU = user + system time of the driver process over the steady part,
RSS at its end. An ARIA row is not part of this bench (no ARIA client here); the table's ARIA
figures come from the issue. Results: bench/results/hotpath.json.
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.common import figure, pct, print_figures, until_idle, write_results  # noqa: E402
from bench.procs import proc_cpu_s, proc_rss_mb, start_robot, stop, thread_cpu_s  # noqa: E402
from bench.relay import floor_main, relay_main  # noqa: E402
from p3dx_rt.services.zenoh.router import free_port  # noqa: E402

CIRCLE = {"type": "circle", "center_x": 0.0, "center_y": 1.0, "radius": 1.0, "omega": 0.25, "phase": -math.pi / 2}
SIP_CYCLE = 0.1


# --------------------------------------------------------------------------------- service (child)
def service_main(port: str, period: float, duration: float, ep: str) -> int:
    async def go() -> None:
        from p3dx_rt.config import load_config
        from p3dx_rt.services.runtime.robot_service import RobotService, tune_process
        from p3dx_rt.services.runtime.sdnotify import SdNotifier
        from p3dx_rt.services.zenoh import config as zc
        from p3dx_rt.services.zenoh.bridge import attach_zenoh

        tune_process()
        stamps = _stamp_link() if os.environ.get("HOTPATH_STAMPS") else None
        parts = _time_parts() if os.environ.get("HOTPATH_PARTS") else None
        cfg = load_config(port=port, robot_id="hot", loop={"period_s": period, "stats_window": 100_000})
        svc = RobotService(cfg, notifier=SdNotifier({}))
        task = asyncio.create_task(svc.run())
        bridge = attach_zenoh(svc, zc.service_config([ep]), "hot") if not os.environ.get("HOTPATH_NO_BRIDGE") else None
        try:
            await until_idle(svc, task)
            svc.arm()
            svc.start_trajectory(CIRCLE)
            print("RUNNING", flush=True)
            await asyncio.sleep(duration)
            st = svc.status()
            print(
                "RESULT " + json.dumps({"loop": {k: st["loop"][k] for k in ("ticks", "misses", "compute_timeouts")}}),
                flush=True,
            )
            if stamps is not None:
                print("STAMPS " + json.dumps(stamps), flush=True)
            if parts is not None:
                print("PARTS " + json.dumps({k: pct(v, 0.5) * 1e6 for k, v in parts.items() if v}), flush=True)
        finally:
            svc.request_shutdown()
            await asyncio.wait_for(task, 5)
            if bridge is not None:
                await bridge.aclose()

    from p3dx_rt.services.runtime.loop_tools import run_loop

    # the event loop `p3dx-rt run` would pick (loop.event_loop = auto); HOTPATH_EVENT_LOOP for an A/B
    run_loop(go(), os.environ.get("HOTPATH_EVENT_LOOP", "auto"))
    return 0


def _stamp_link() -> dict[str, list[float]]:
    """Stamp, in the service, each read delivered by the link and each write handed to it (before
    and after the syscall): `segments` splits the relay's latency with them."""
    from p3dx_rt.drivers import link as L

    mono = time.monotonic
    stamps: dict[str, list[float]] = {"rx": [], "w0": [], "w1": []}
    rx, w0, w1 = stamps["rx"].append, stamps["w0"].append, stamps["w1"].append
    received, write = L.LinkProtocol.data_received, L.AsyncioTransport._write

    def data_received(self: Any, data: bytes) -> None:
        rx(mono())
        received(self, data)

    def _write(self: Any, data: bytes) -> None:
        w0(mono())
        write(self, data)
        w1(mono())

    L.LinkProtocol.data_received = data_received  # type: ignore[method-assign]
    L.AsyncioTransport._write = _write  # type: ignore[method-assign]
    return stamps


#: the hot path's functions in call order (module, qualified name), for `_time_parts`
HOT_PARTS = (
    ("p3dx_rt.drivers.link", "LinkProtocol.data_received"),
    ("p3dx_rt.drivers.client", "ArcosClient._on_bytes"),
    ("p3dx_rt.arcos.framing", "StreamParser.feed"),
    ("p3dx_rt.drivers.client", "ArcosClient._dispatch"),
    ("p3dx_rt.drivers.client.receive", "decode_sip"),
    ("p3dx_rt.arcos.plausibility", "SipPlausibility.check"),
    ("p3dx_rt.drivers.client.receive", "sip_to_state"),
    ("p3dx_rt.services.runtime.robot_service", "RobotService._on_sip"),
    ("p3dx_rt.safety", "SafetySupervisor.on_robot_state"),
    ("p3dx_rt.collision", "CollisionGuard.observe_pose"),
    ("p3dx_rt.services.runtime.ticking", "Ticker.offer"),
    ("p3dx_rt.services.runtime.ticking", "Ticker._tick_on_sip"),
    ("p3dx_rt.services.runtime.ticking", "Ticker._begin"),
    ("p3dx_rt.services.runtime.ticking", "Ticker._tick_prepare"),
    ("p3dx_rt.services.runtime.stepping", "Stepper.run_inline"),
    ("p3dx_rt.services.runtime.loop_tools", "StepGuard.run"),
    ("p3dx_rt.services.runtime.stepping", "control_step"),
    ("p3dx_rt.services.runtime.ticking", "Ticker._tick_complete"),
    ("p3dx_rt.safety", "SafetySupervisor.gate"),
    ("p3dx_rt.services.runtime.robot_service", "RobotService._write_velocity"),
    ("p3dx_rt.drivers.client", "ArcosClient.set_velocity"),
    ("p3dx_rt.drivers.link", "AsyncioTransport._write"),
    ("p3dx_rt.services.runtime.robot_service", "RobotService._after_sip"),
    ("p3dx_rt.services.runtime.ticking", "Ticker._emit_telemetry"),
)


def _wrap_timed(owner: Any, attr: str, clock: Callable[[], float], record: Callable[[float], None]) -> None:
    """Replace ``owner.attr`` by a wrapper that hands each call's inclusive time on `clock` to
    `record`. Each wrapper adds a little: read the parts as where the time goes, the stamps as what
    it adds up to."""
    f = getattr(owner, attr)

    def timed(*a: Any, **k: Any) -> Any:
        t = clock()
        try:
            return f(*a, **k)
        finally:
            record(clock() - t)

    setattr(owner, attr, timed)


def _time_parts() -> dict[str, list[float]]:
    """Each of `HOT_PARTS` timed per call (wall time, perf_counter)."""
    import importlib

    out: dict[str, list[float]] = {}
    for modname, path in HOT_PARTS:
        *owners, attr = path.split(".")
        obj: Any = importlib.import_module(modname)
        for o in owners:
            obj = getattr(obj, o)
        _wrap_timed(obj, attr, time.perf_counter, out.setdefault(path, []).append)
    return out


# ----------------------------------------------------------------------------------------- parent
class Subscriber:
    """One Zenoh subscriber to the service's telemetry (the 'telemetry on, one subscriber' case)."""

    def __init__(self, ep: str) -> None:
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", json.dumps([ep]))
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.n = 0
        self.s = zenoh.open(conf)
        self.sub = self.s.declare_subscriber("p3dx/hot/telemetry", self._on)

    def _on(self, _sample: Any) -> None:
        self.n += 1

    def close(self) -> None:
        self.sub.undeclare()
        self.s.close()


def one_run(
    driver: str,
    link: str,
    period: float,
    seconds: float,
    baseline: Path | None = None,
    stamps: bool = False,
    parts: bool = False,
) -> dict[str, Any]:
    """One driver behind the relay. ``driver`` "baseline": the service from the checkout ``baseline``
    (its own .venv and bench script), measured exactly as "service" is. `stamps`: the driver's own
    stamps too (see `segments`); `parts`: the service's per-function times (`_time_parts`)."""
    robot, where = start_robot(link)
    relay = subprocess.Popen(
        [sys.executable, __file__, "--relay", where, link], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL
    )
    assert relay.stdout is not None
    front = relay.stdout.readline().decode().strip()
    every = max(1, round(period / SIP_CYCLE))
    sub = None
    ep = f"tcp/127.0.0.1:{free_port()}"
    if driver == "floor":
        args = ["--floor", front, str(every), str(seconds + 2.5)]
    else:
        port = f"serial://{front}" if link == "pty" else "tcp://" + front[4:]
        args = ["--service", port, str(period), str(seconds + 2.5), ep]
    exe: list[str] = [sys.executable, __file__]
    if driver == "baseline":
        assert baseline is not None
        exe = [str(baseline / ".venv" / "bin" / "python"), str(baseline / "bench" / "bench_hotpath.py")]
    env = {**os.environ, "HOTPATH_STAMPS": "1"} if stamps else None
    if parts:
        env = {**os.environ, "HOTPATH_PARTS": "1"}
    child = subprocess.Popen([*exe, *args], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env)
    out = b""
    try:
        assert child.stdout is not None
        line = child.stdout.readline()
        if not line.startswith(b"RUNNING"):
            raise RuntimeError(f"{driver} over {link}: {line!r}")
        if driver != "floor":
            sub = Subscriber(ep)
        time.sleep(1.5)  # settle (phase lock converges)
        cpu0, th0, t0 = proc_cpu_s(child.pid), thread_cpu_s(child.pid), time.monotonic()
        time.sleep(seconds)
        cpu1, th1, t1 = proc_cpu_s(child.pid), thread_cpu_s(child.pid), time.monotonic()
        rss = proc_rss_mb(child.pid)
        out, _ = child.communicate(timeout=30)
    finally:
        if sub is not None:
            sub.close()
        stop(child)
        relay.send_signal(signal.SIGTERM)
        rout, _ = relay.communicate(timeout=10)
        stop(robot)
    stamps = json.loads(rout.split(b"RELAY ", 1)[1])
    sips, vels = stamps["sips"], stamps["vels"]
    lat: list[float] = []
    for s in sips:
        if not t0 <= s <= t1:
            continue
        j = bisect.bisect_right(vels, s)
        if j < len(vels) and vels[j] - s < 0.05:
            nxt = bisect.bisect_right(sips, s)
            if nxt >= len(sips) or vels[j] < sips[nxt]:
                lat.append(vels[j] - s)
    threads = {k: round(100 * (v - th0.get(k, 0.0)) / (t1 - t0), 3) for k, v in th1.items()}
    res: dict[str, Any] = {
        "lat_s": lat,
        "cpu_pct": 100 * (cpu1 - cpu0) / (t1 - t0),
        "rss_mb": rss,
        "cpu_pct_by_thread": {k: v for k, v in threads.items() if v > 0},
        "sips": sum(1 for s in sips if t0 <= s <= t1),
    }
    if b"RESULT " in out:
        res["service"] = json.loads(out.split(b"RESULT ", 1)[1].split(b"\n", 1)[0])
    if b"PARTS " in out:
        res["parts_p50_us"] = json.loads(out.split(b"PARTS ", 1)[1].split(b"\n", 1)[0])
    if b"STAMPS " in out:
        res["segments"] = segments(json.loads(out.split(b"STAMPS ", 1)[1].split(b"\n", 1)[0]), sips, vels, t0, t1)
    if sub is not None:
        res["telemetry_received"] = sub.n
    return res


def segments(
    own: dict[str, list[float]], sips: list[float], vels: list[float], t0: float, t1: float
) -> dict[str, list[float]]:
    """Split each SIP -> command latency at the driver's own stamps (one clock: CLOCK_MONOTONIC):
    wake (relay wrote the SIP -> the driver's read returned), in-process (read -> write call), the
    write syscall, and out (write returned -> relay read the VEL; negative when the relay's read
    finishes before the writer's syscall returns). SIPs that took more than one read are left out."""
    rx, w0, w1 = own["rx"], own["w0"], own["w1"]
    seg: dict[str, list[float]] = {"wake": [], "in-process": [], "write syscall": [], "out": []}
    for s in sips:
        if not t0 <= s <= t1:
            continue
        i = bisect.bisect_left(rx, s)
        if i >= len(rx) or rx[i] - s > 0.05:
            continue
        j = bisect.bisect_left(w0, rx[i])
        if j >= len(w0) or w0[j] - rx[i] > 0.05 or (i + 1 < len(rx) and rx[i + 1] < w0[j]):
            continue
        k = bisect.bisect_left(vels, w0[j])
        if k >= len(vels) or vels[k] - w0[j] > 0.05:
            continue
        seg["wake"].append(rx[i] - s)
        seg["in-process"].append(w0[j] - rx[i])
        seg["write syscall"].append(w1[j] - w0[j])
        seg["out"].append(vels[k] - w1[j])
    return seg


def cold_cost(n: int = 60) -> dict[str, float]:
    """What idling costs the next piece of Python on this machine: framing + decoding one SIP in a
    tight loop, right after a 100 ms sleep (the service's life between SIPs), and after 0.1 ms."""
    from p3dx_rt.arcos.framing import StreamParser
    from p3dx_rt.arcos.packets import Sip, decode_sip, encode_sip

    data = encode_sip(
        Sip(xpos=1200, ypos=-300, thpos=1024, l_vel=300, r_vel=310, battery=125, sonar=((0, 900), (1, 850)))
    )
    parser = StreamParser()
    pc = time.perf_counter

    def one() -> float:
        t = pc()
        for fr in parser.feed(data, 0.0):
            decode_sip(fr)
        return pc() - t

    for _ in range(2000):
        one()
    warm = sorted(one() for _ in range(2000))[1000]
    out = {"warm_us": warm * 1e6}
    for gap in (0.1, 0.0001):
        xs = []
        for _ in range(n):
            time.sleep(gap)
            xs.append(one())
        out[f"after_sleep_{gap * 1e3:g}ms_us"] = sorted(xs)[n // 2] * 1e6
    return out


# ------------------------------------------------------------------------------ CPU per part
def cpu_parts(seconds: float) -> dict[str, Any]:
    """The service's main-thread CPU split by part (thread_time around each function), in this
    process: T = 0.1 s, circle running, the Zenoh bridge attached (telemetry on), TCP fake robot."""
    import collections

    tt = time.thread_time
    acc: collections.Counter[str] = collections.Counter()
    calls: collections.Counter[str] = collections.Counter()

    def wrap(owner: Any, attr: str, name: str) -> None:
        def record(dt: float) -> None:
            acc[name] += dt
            calls[name] += 1

        _wrap_timed(owner, attr, tt, record)

    async def go() -> dict[str, Any]:
        import p3dx_rt.collision as co
        import p3dx_rt.drivers.client as cl
        import p3dx_rt.services.runtime.robot_service as rs
        import p3dx_rt.services.runtime.ticking as tk
        import p3dx_rt.services.runtime.trajectory_prep as tp
        import p3dx_rt.services.zenoh.bridge as zb
        from p3dx_rt.config import load_config
        from p3dx_rt.services.runtime.sdnotify import SdNotifier
        from p3dx_rt.services.zenoh import config as zc

        wrap(cl.ArcosClient, "_on_bytes", "SIP intake, all (framing .. command write)")
        wrap(rs.RobotService, "_on_sip", "  _on_sip (safety, collision, the tick)")
        wrap(co.CollisionGuard, "observe_readings", "  collision guard: the SIP's sonar readings (after the write)")
        wrap(tk.Ticker, "_tick_on_sip", "    the tick (step, gate, write, stats)")
        wrap(tp._Trajectory, "prefetch", "      reference prefetch")
        wrap(tk.Ticker, "_emit_telemetry", "telemetry record + hand-out to the bridge")
        wrap(rs.RobotService, "_after_sip", "after the write: readings, guard re-check, odom, safety timer")
        wrap(cl.ArcosClient, "check_timers", "driver keep-alive timer")
        robot, where = start_robot("tcp")
        try:
            cfg = load_config(port="tcp://" + where[4:], robot_id="hot", loop={"period_s": 0.1})
            svc = rs.RobotService(cfg, notifier=SdNotifier({}))
            task = asyncio.create_task(svc.run())
            ep = f"tcp/127.0.0.1:{free_port()}"
            bridge = zb.attach_zenoh(svc, zc.service_config([ep]), "hot")
            await until_idle(svc, task)
            # one telemetry subscriber, as in the latency runs; opened off the loop (zenoh.open blocks)
            sub = await asyncio.to_thread(Subscriber, ep)
            svc.arm()
            svc.start_trajectory(CIRCLE)
            await asyncio.sleep(1.0)
            acc.clear()
            calls.clear()
            t0, w0 = tt(), time.monotonic()
            await asyncio.sleep(seconds)
            total, wall = tt() - t0, time.monotonic() - w0
            svc.request_shutdown()
            await asyncio.wait_for(task, 5)
            sub.close()
            await bridge.aclose()
        finally:
            stop(robot)
        out = {"main thread, all": round(100 * total / wall, 3)}
        for k in sorted(acc, key=lambda n: -acc[n]):
            out[k] = round(100 * acc[k] / wall, 3)
        out["per call us"] = {k: round(1e6 * acc[k] / max(1, calls[k]), 1) for k in acc}
        return out

    return asyncio.run(go())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--estop", type=int, default=0, metavar="N", help="also N e-stops (READY and mid-step)")
    ap.add_argument(
        "--baseline",
        type=Path,
        metavar="TREE",
        help="also run the service of another checkout (with its own .venv) in the same interleaved run",
    )
    ap.add_argument("--out", default="hotpath", help="results name (bench/results/NAME.json)")
    ap.add_argument("--cases", default="tcp:0.1,tcp:0.3,pty:0.1,pty:0.3", help="link:T pairs to run")
    ap.add_argument("--relay", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--floor", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--service", nargs=4, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.relay:
        return relay_main(*a.relay)
    if a.floor:
        return floor_main(a.floor[0], int(a.floor[1]), float(a.floor[2]))
    if a.service:
        return service_main(a.service[0], float(a.service[1]), float(a.service[2]), a.service[3])
    rounds, seconds = (1, 6.0) if a.quick else (a.rounds, a.seconds)
    cases = [(c.split(":")[0], float(c.split(":")[1])) for c in a.cases.split(",")]
    drivers = ("floor", "service", "baseline") if a.baseline else ("floor", "service")
    raw: dict[str, dict[str, Any]] = {}
    for r in range(rounds):
        for link, T in cases:
            for driver in drivers:
                key = f"{driver} {link} T={T:g}"
                res = one_run(driver, link, T, seconds, a.baseline)
                acc = raw.setdefault(key, {"lat_s": [], "cpu_pct": [], "rss_mb": [], "runs": []})
                acc["lat_s"] += res.pop("lat_s")
                acc["cpu_pct"].append(res["cpu_pct"])
                acc["rss_mb"].append(res["rss_mb"])
                acc["runs"].append(res)
                print(
                    f"round {r + 1} {key}: n={len(acc['lat_s'])} cpu={res['cpu_pct']:.2f}% {res['cpu_pct_by_thread']}",
                    flush=True,
                )
    figs = []
    table = []
    for link, T in cases:
        fl, sv = raw[f"floor {link} T={T:g}"], raw[f"service {link} T={T:g}"]
        f50, f99 = pct(fl["lat_s"], 0.5) * 1e3, pct(fl["lat_s"], 0.99) * 1e3
        s50, s99 = pct(sv["lat_s"], 0.5) * 1e3, pct(sv["lat_s"], 0.99) * 1e3
        tag = f"{link}, T={T:g} s"
        figs += [
            figure(f"SIP->command p50, floor ({tag})", "hotpath", round(f50, 3), "ms"),
            figure(f"SIP->command p99, floor ({tag})", "hotpath", round(f99, 3), "ms"),
            figure(f"SIP->command p50, service ({tag})", "hotpath", round(s50, 3), "ms"),
            figure(f"SIP->command p99, service ({tag})", "hotpath", round(s99, 3), "ms"),
            figure(f"SIP->command p50 service - floor ({tag})", "hotpath", round(s50 - f50, 3), "ms", "<= 0.1"),
            figure(f"SIP->command p99 ratio service/floor ({tag})", "hotpath", round(s99 / f99, 2), "x", "<= 1.2"),
            figure(f"CPU floor ({tag})", "hotpath", round(sum(fl["cpu_pct"]) / len(fl["cpu_pct"]), 2), "% of a core"),
            figure(
                f"CPU service, telemetry + 1 subscriber ({tag})",
                "hotpath",
                round(sum(sv["cpu_pct"]) / len(sv["cpu_pct"]), 2),
                "% of a core",
                "<= 1" if T == 0.1 else None,
            ),
            figure(f"RSS service ({tag})", "hotpath", round(max(sv["rss_mb"]), 1), "MB"),
            figure(f"samples service ({tag})", "hotpath", len(sv["lat_s"]), "count"),
        ]
        if a.baseline:
            bl = raw[f"baseline {link} T={T:g}"]
            b50, b99 = pct(bl["lat_s"], 0.5) * 1e3, pct(bl["lat_s"], 0.99) * 1e3
            figs += [
                figure(f"SIP->command p50, baseline ({tag})", "hotpath", round(b50, 3), "ms"),
                figure(f"SIP->command p99, baseline ({tag})", "hotpath", round(b99, 3), "ms"),
                figure(
                    f"CPU baseline ({tag})", "hotpath", round(sum(bl["cpu_pct"]) / len(bl["cpu_pct"]), 2), "% of a core"
                ),
            ]
        table.append(
            {
                "link": link,
                "T": T,
                "floor_p50_ms": f50,
                "floor_p99_ms": f99,
                "service_p50_ms": s50,
                "service_p99_ms": s99,
                "floor_cpu": fl["cpu_pct"],
                "service_cpu": sv["cpu_pct"],
            }
        )
    estop: dict[str, Any] = {}
    if a.estop:
        # the e-stop guarantees, with bench_zenoh's own scenarios (READY, and mid-step of a 30 ms controller)
        import logging
        import tempfile

        from bench import bench_zenoh as bz

        logging.basicConfig(level=logging.ERROR)
        with tempfile.TemporaryDirectory() as td:
            e = asyncio.run(bz.bench_subprocess_service(a.estop, 10, Path(td)))["estop"]
        b = asyncio.run(bz.bench_estop_mid_tick(a.estop))
        figs += [
            figure("estop put->E_STOP p50 (READY)", "hotpath", round(pct(e, 0.5) * 1e3, 3), "ms"),
            figure("estop put->E_STOP p99 (READY)", "hotpath", round(pct(e, 0.99) * 1e3, 3), "ms", "<= 3"),
            figure(
                "estop put->E_STOP p50 (30 ms step in progress)", "hotpath", round(pct(b["lat"], 0.5) * 1e3, 3), "ms"
            ),
            figure(
                "estop put->E_STOP p99 (30 ms step in progress)",
                "hotpath",
                round(pct(b["lat"], 0.99) * 1e3, 3),
                "ms",
                "<= 3",
            ),
            figure("estop samples landing mid-step", "hotpath", b["during"], f"of {len(b['lat'])}"),
        ]
        estop = {"ready_ms": [x * 1e3 for x in e], "mid_step_ms": [x * 1e3 for x in b["lat"]]}
    # where the time goes: each driver's own stamps split its latency (a separate, shorter run, so the
    # stamping itself stays out of the table above); and what idling costs Python on this machine
    seg_out: dict[str, Any] = {}
    for link in dict.fromkeys(link for link, _ in cases):
        for driver in ("floor", "service"):
            sg = one_run(driver, link, 0.1, 6.0 if a.quick else 12.0, stamps=True).get("segments", {})
            seg_out[f"{driver} {link}"] = {
                k: {"p50_us": pct(v, 0.5) * 1e6, "p99_us": pct(v, 0.99) * 1e6} for k, v in sg.items() if v
            }
            for k, v in sg.items():
                if v:
                    figs.append(
                        figure(f"{driver} {link} T=0.1 s: {k} p50", "hotpath", round(pct(v, 0.5) * 1e6, 1), "us")
                    )
    cold = cold_cost()
    figs += [
        figure("framing + decode of one SIP, warm (tight loop)", "hotpath", round(cold["warm_us"], 1), "us"),
        figure(
            "framing + decode of one SIP, after a 100 ms sleep", "hotpath", round(cold["after_sleep_100ms_us"], 1), "us"
        ),
        figure(
            "framing + decode of one SIP, after a 0.1 ms sleep", "hotpath", round(cold["after_sleep_0.1ms_us"], 1), "us"
        ),
    ]
    parts_pct = cpu_parts(8.0 if a.quick else 20.0)
    for k, v in parts_pct.items():
        if isinstance(v, float):
            figs.append(figure(f"main-thread CPU: {k.strip()} (T=0.1 s, bridge on)", "hotpath", v, "% of a core"))
    load = os.getloadavg()
    note = (
        f"{rounds} round(s) x {seconds:g} s per driver and case, interleaved; load average at the end "
        f"{load[0]:.2f}" + (f"; baseline: the service of {a.baseline}" if a.baseline else "")
    )
    for v in raw.values():
        v["lat_ms_summary"] = {
            "n": len(v["lat_s"]),
            "p50": pct(v["lat_s"], 0.5) * 1e3 if v["lat_s"] else None,
            "p99": pct(v["lat_s"], 0.99) * 1e3 if v["lat_s"] else None,
        }
        del v["lat_s"]
    path = write_results(
        a.out,
        figs,
        {
            "note": note,
            "table": table,
            "raw": raw,
            "estop": estop,
            "cpu_parts": parts_pct,
            "segments": seg_out,
            "cold_cost_us": cold,
        },
    )
    print_figures(figs, path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
