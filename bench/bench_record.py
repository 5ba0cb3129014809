"""Recording and view benchmark: recorder CPU and write rate, MCAP size per hour, the black box's
cost in the service, the Foxglove view's CPU with one client.

    .venv/bin/python bench/bench_record.py [--quick]

A Zenoh peer in this process plays the robot: full-size `Telemetry` payloads at the service's
telemetry rate (1/T, T = 0.3 s by default, and T = 0.05 s, the fastest the config allows) and
`Odom` at 10 Hz with sonar. The real `p3dx-rt client record` and `p3dx-rt view` run as separate
processes; their CPU is read from /proc over the steady part of the run (after start-up).
Writes bench/results/record.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.common import figure, write_results  # noqa: E402
from bench.procs import proc_cpu_s  # noqa: E402
from p3dx_rt import schemas as S  # noqa: E402

CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]


def telemetry(k: int) -> bytes:
    pose = {"x": 0.5 + 0.001 * k, "y": 0.25, "theta": 0.3}
    return S.Telemetry(
        robot_id="bench",
        t=time.monotonic(),
        seq=k,
        state="RUNNING",
        pose=pose,
        reference=pose,
        position_error_m=0.0123,
        heading_error_rad=0.0021,
        velocity={"v": 0.2, "omega": 0.1},
        command={"v_m_s": 0.2, "omega_rad_s": 0.1, "v_mm_s": 200, "omega_deg_s": 6},
        estimates={"alpha_hat": 3.1, "pi_hat": 0.21, "dA_hat": 0.01, "dP_hat": 0.02},
        sliding={"S_A": 0.01, "S_P": -0.02, "St_P": 0.0},
        errors={"e1": 0.01, "e2": -0.003, "heading_error": 0.002},
        battery_v=12.6,
        loop={"lateness_ms": 0.3, "sip_age_ms": 12.0, "compute_ms": 0.4, "write_ms": 0.1, "total_ms": 0.7, "misses": 0},
        trajectory="circle",
        progress=0.5,
    ).to_json()


def odom(k: int) -> bytes:
    return S.Odom(
        robot_id="bench",
        t=time.monotonic(),
        seq=k,
        pose={"x": 0.5, "y": 0.25, "theta": 0.3},
        v=0.2,
        omega=0.1,
        v_left=0.19,
        v_right=0.21,
        battery_v=12.6,
        motors_enabled=True,
        moving=True,
        sonar=[(i, 1.0 + 0.1 * i) for i in range(k % 2 * 8, k % 2 * 8 + 8)],
    ).to_json()


class Robot:
    """Publishes telemetry at 1/T and odom at 10 Hz on p3dx/bench/... from a peer session."""

    def __init__(self, period_s: float) -> None:
        import zenoh

        from p3dx_rt.services.zenoh import config as zc
        from p3dx_rt.services.zenoh.router import free_port

        self.ep = f"tcp/127.0.0.1:{free_port()}"
        self.session = zenoh.open(zc.service_config([self.ep]))
        self.period_s = period_s
        self.sent = 0
        self.halt = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        tel = self.session.declare_publisher("p3dx/bench/telemetry")
        od = self.session.declare_publisher("p3dx/bench/odom")
        t0 = time.monotonic()
        next_tel, next_odom, k = t0, t0, 0
        while not self.halt.is_set():
            now = time.monotonic()
            if now >= next_tel:
                tel.put(telemetry(k))
                next_tel += self.period_s
                k += 1
                self.sent += 1
            if now >= next_odom:
                od.put(odom(k))
                next_odom += 0.1
                self.sent += 1
            time.sleep(max(0.0, min(next_tel, next_odom) - time.monotonic()))

    def close(self) -> None:
        self.halt.set()
        self.thread.join(2)
        self.session.close()


def bench_recorder(period_s: float, seconds: float, tmp: Path) -> dict[str, float]:
    robot = Robot(period_s)
    path = tmp / f"bench-{period_s}.mcap"
    proc = subprocess.Popen(
        [*CLI, "client", "--robot", "bench", "--connect", robot.ep, "record", str(path), "--status-every", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        proc.stdout.readline()
        time.sleep(2.0)  # imports and session set-up are not the steady state
        c0, s0, sz0, t0 = proc_cpu_s(proc.pid), robot.sent, path.stat().st_size, time.monotonic()
        time.sleep(seconds)
        c1, s1, sz1, t1 = proc_cpu_s(proc.pid), robot.sent, path.stat().st_size, time.monotonic()
        proc.terminate()
        proc.communicate(timeout=10)
    finally:
        robot.close()
    wall = t1 - t0
    final = path.stat().st_size
    return {
        "cpu_pct": 100 * (c1 - c0) / wall,
        "msgs_per_s": (s1 - s0) / wall,
        "write_bytes_per_s": (sz1 - sz0) / wall,
        "mb_per_hour": (sz1 - sz0) / wall * 3600 / 1e6,
        "file_bytes": final,
    }


def _tick_record():
    """One tick's `TelemetryRecord` as the service hands it to the black box (a controller step in it)."""
    from p3dx_rt.config import load_config
    from p3dx_rt.control_step import control_step
    from p3dx_rt.loopstats import TickStats
    from p3dx_rt.records import TelemetryRecord
    from p3dx_rt.reference import RefSample
    from p3dx_rt.services.runtime.service_core import _default_controller
    from p3dx_rt.state import RobotState

    st = RobotState(t=1.0, seq=1, x=0.5, y=0.2, theta=0.1, v=0.2, omega=0.05, battery_v=12.6, motors_enabled=True)
    ref = RefSample(0.51, 0.2, 0.1, 0.2, 0.0, 0.05)
    ctl, mapper = _default_controller(load_config(loop={"period_s": 0.1}))
    out = control_step(ctl, mapper, (st.x, st.y, st.theta, st.v, 0.0, st.omega), ref, ref, ref).out
    tick = TickStats(k=1, t=1.0, trigger="sip", wake_lateness=0.0003, sip_age=0.012, sip_seq=1,
                     compute=0.0004, write=0.0001, total=0.0007)  # fmt: skip
    return TelemetryRecord.build(
        tick, state="RUNNING", st=st, ref=ref, out=out, command=(0.2, 0.05, 200, 3), misses=0, guard={}
    )


def bench_blackbox(n: int) -> dict[str, float]:
    from p3dx_rt.recording import BlackboxConfig
    from p3dx_rt.services.data.blackbox import BlackBox

    class Svc:
        def __init__(self) -> None:
            self.cbs: dict[str, list] = {}

        def add_listener(self, kind, cb):
            self.cbs.setdefault(kind, []).append(cb)
            return lambda: None

        add_record_listener = add_listener

    rec = _tick_record()
    with tempfile.TemporaryDirectory() as d:
        bb = BlackBox(BlackboxConfig(enabled=True, directory=Path(d), queue_max=n + 10), "bench")
        svc = Svc()
        bb.attach(svc)
        cb = svc.cbs["telemetry"][0]
        p0 = time.perf_counter()
        for _ in range(n):
            cb(rec)
        listener_us = (time.perf_counter() - p0) / n * 1e6
        c0 = time.process_time()
        w0 = time.perf_counter()
        while bb.counters["samples"] + bb.counters["bad"] < n:
            time.sleep(0.01)
        c1 = time.process_time()
        per_sample_us = (c1 - c0) / n * 1e6
        wall_us = (time.perf_counter() - w0) / n * 1e6
        bb.close()
        from p3dx_rt.services.data.record_mcap import McapSink, json_channels

        samples = bb.buffer.snapshot()
        t = time.perf_counter()
        sink = McapSink(Path(d) / "dump.mcap", json_channels("p3dx/bench"))
        for smp in samples:
            sink.write(smp)
        sink.close()
        dump_ms = (time.perf_counter() - t) * 1000
    return {
        "listener_us": listener_us,
        "thread_us_per_sample": max(per_sample_us, wall_us),
        "dump_ms": dump_ms,
        "samples": n,
        "dump_samples": len(samples),
    }


async def _one_client(port: int, seconds: float) -> int:
    import websockets

    got = 0
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
        chans: dict[int, str] = {}
        end = time.monotonic() + 5
        while len(chans) < 12 and time.monotonic() < end:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
            if msg["op"] == "advertise":
                chans.update({c["id"]: c["topic"] for c in msg["channels"]})
        await ws.send(
            json.dumps(
                {"op": "subscribe", "subscriptions": [{"id": i + 1, "channelId": c} for i, c in enumerate(chans)]}
            )
        )
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                m = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            got += isinstance(m, bytes)
    return got


def bench_view(period_s: float, seconds: float) -> dict[str, float]:
    from p3dx_rt.services.zenoh.router import free_port

    robot = Robot(period_s)
    port = free_port()
    proc = subprocess.Popen(
        [*CLI, "view", "--robot", "bench", "--connect", robot.ep, "--listen", f"127.0.0.1:{port}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        proc.stdout.readline()
        time.sleep(1.5)
        result: dict[str, float] = {}

        def measure() -> None:
            time.sleep(2.0)
            c0, t0 = proc_cpu_s(proc.pid), time.monotonic()
            time.sleep(seconds)
            result["cpu_pct"] = 100 * (proc_cpu_s(proc.pid) - c0) / (time.monotonic() - t0)

        th = threading.Thread(target=measure)
        th.start()
        got = asyncio.run(_one_client(port, seconds + 2.5))
        th.join()
        result["client_msgs_per_s"] = got / (seconds + 2.5)
        proc.terminate()
        proc.communicate(timeout=10)
    finally:
        robot.close()
    return result


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    secs = 8.0 if args.quick else 30.0
    figs = []
    extra: dict[str, object] = {}
    with tempfile.TemporaryDirectory() as d:
        for period, label in ((0.3, "T=0.3 s (default)"), (0.05, "T=0.05 s (fastest)")):
            r = bench_recorder(period, secs, Path(d))
            extra[f"recorder_T{period}"] = r
            figs.append(
                figure(
                    f"recorder CPU, {label}, {r['msgs_per_s']:.1f} msg/s",
                    "record",
                    round(r["cpu_pct"], 2),
                    "% of a core",
                    "<= 1" if period == 0.3 else None,
                )
            )
            figs.append(
                figure(f"recorder write rate, {label}", "record", round(r["write_bytes_per_s"] / 1024, 2), "KiB/s")
            )
            figs.append(figure(f"MCAP size per hour (zstd), {label}", "record", round(r["mb_per_hour"], 1), "MB/h"))
    b = bench_blackbox(2000 if args.quick else 10000)
    extra["blackbox"] = b
    figs.append(
        figure(
            "black box listener call on the service loop (put_nowait)",
            "record",
            round(b["listener_us"], 2),
            "us per sample",
        )
    )
    figs.append(
        figure(
            "black box thread cost (convert + validate + buffer)",
            "record",
            round(b["thread_us_per_sample"], 1),
            "us per sample",
        )
    )
    figs.append(
        figure(
            "black box thread CPU at T=0.3 s (3.3 telemetry + 10 odom /s)",
            "record",
            round(b["thread_us_per_sample"] * 13.3 / 1e4, 3),
            "% of a core",
            "<= 1",
        )
    )
    figs.append(
        figure(f"black box incident file write ({b['dump_samples']} samples)", "record", round(b["dump_ms"], 1), "ms")
    )
    for period, label in ((0.3, "T=0.3 s"), (0.05, "T=0.05 s")):
        v = bench_view(period, secs)
        extra[f"view_T{period}"] = v
        figs.append(
            figure(
                f"view server CPU, one client subscribed to all channels, {label}",
                "view",
                round(v["cpu_pct"], 2),
                "% of a core",
            )
        )
        figs.append(figure(f"view messages to the client, {label}", "view", round(v["client_msgs_per_s"], 1), "msg/s"))
    path = write_results("record", figs, extra)
    for f in figs:
        print(
            f"{f['name']:<80} {f['value']:>10} {f['unit']}  {f['goal'] or ''} {'' if f['pass'] is None else f['pass']}"
        )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
