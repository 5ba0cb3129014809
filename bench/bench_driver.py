"""Driver benchmark: SIP rate and jitter, handshake time and SIP latency over a pty and TCP.

    .venv/bin/python bench/bench_driver.py [--quick]

The fake robot runs as a separate process (``p3dx-rt fake-robot``), as MobileSim would. Figures:

- handshake / connect time of `ArcosClient.connect()` (SYNC0..2; connect adds OPEN and the CONFIG reply);
- SIP rate and interval jitter seen by the client (arrival stamps on the client's monotonic clock);
- end-to-end latency: the fake stamps each SIP with its CLOCK_MONOTONIC in the ``uC time`` tail field
  at the tick that produces it (so the fake's own encode time is included); the client's clock at
  the moment ``latest`` is updated minus that stamp (both processes share CLOCK_MONOTONIC);
- in-process cost: bytes handed to the client's receive callback -> ``latest`` updated.

Writes bench/results/driver.json.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import statistics
import subprocess
import sys
import time
from itertools import pairwise
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.common import figure, pct, write_results  # noqa: E402
from p3dx_rt.drivers.client import ArcosClient  # noqa: E402


def start_fake(*args: str) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "p3dx_rt.services.cli", "fake-robot", "--log-level", "WARNING", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    addr = proc.stdout.readline().strip()  # type: ignore[union-attr]
    if not addr:
        raise RuntimeError("fake robot did not start")
    return proc, addr


def stop_fake(proc: subprocess.Popen[str]) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


async def measure(url: str, seconds: float, handshakes: int) -> dict[str, list[float]]:
    hs: list[float] = []
    conn: list[float] = []
    for _ in range(handshakes):
        c = ArcosClient(url)
        await c.connect()
        hs.append(c.stats_.handshake_s)
        conn.append(c.stats_.connect_s)
        await c.disconnect()
        await asyncio.sleep(0.3)  # TCP: the fake closes the socket and waits; pty: just settle

    client = ArcosClient(url)
    arrivals: list[float] = []
    e2e: list[float] = []
    gen: list[int] = []
    proc_cost: list[float] = []

    def on_state(st) -> None:  # noqa: ANN001
        arrivals.append(st.t)
        sip = client.latest_sip
        if sip is not None and sip.uc_time is not None:
            now_us = int(time.monotonic() * 1e6) & 0xFFFFFFFF
            e2e.append(((now_us - sip.uc_time) & 0xFFFFFFFF) / 1e6)
            gen.append(sip.uc_time)

    client.on_state.append(on_state)
    await client.connect()
    orig = client._on_bytes  # noqa: SLF001 - instrumenting the receive callback the transport calls
    inner = client.transport._on_bytes  # type: ignore[union-attr]  # noqa: SLF001

    def timed(data: bytes) -> None:
        before = client.stats_.sips
        t0 = time.perf_counter()
        inner(data)
        if client.stats_.sips != before:
            proc_cost.append(time.perf_counter() - t0)

    assert inner == orig
    client.transport._on_bytes = timed  # type: ignore[union-attr]  # noqa: SLF001
    await client.enable_motors()
    client.set_velocity(200, 10)
    await asyncio.sleep(seconds)
    tx_gap = client.stats_.max_tx_gap_s
    await client.disconnect()
    intervals = [b - a for a, b in pairwise(arrivals)]
    gen_iv = [((b - a) & 0xFFFFFFFF) / 1e6 for a, b in pairwise(gen)]
    return {
        "handshake": hs,
        "connect": conn,
        "intervals": intervals,
        "e2e": e2e,
        "proc": proc_cost,
        "gen_intervals": gen_iv,
        "tx_gap": [tx_gap],
    }


def figures_for(kind: str, m: dict[str, list[float]]) -> list[dict]:
    iv = m["intervals"]
    rate = len(iv) / sum(iv) if iv else 0.0
    jitter = statistics.pstdev(iv) * 1e3 if len(iv) > 1 else float("nan")
    worst = max(abs(x - 0.1) for x in iv) * 1e3 if iv else float("nan")
    g = f"driver-{kind}"
    return [
        figure(f"{kind}: SIP rate", g, round(rate, 3), "Hz", ">= 9.5"),
        figure(f"{kind}: SIP interval jitter (std)", g, round(jitter, 3), "ms", "<= 5"),
        figure(f"{kind}: worst SIP interval deviation from 100 ms", g, round(worst, 3), "ms", "<= 30"),
        figure(
            f"{kind}: fake robot's own SIP generation jitter (std, uC time)",
            g,
            round(statistics.pstdev(m["gen_intervals"]) * 1e3, 3) if len(m["gen_intervals"]) > 1 else None,
            "ms",
        ),
        figure(
            f"{kind}: handshake SYNC0..2 (median of {len(m['handshake'])})",
            g,
            round(statistics.median(m["handshake"]) * 1e3, 3),
            "ms",
            "<= 100",
        ),
        figure(
            f"{kind}: connect incl. OPEN + CONFIG (median)",
            g,
            round(statistics.median(m["connect"]) * 1e3, 3),
            "ms",
            "<= 250",
        ),
        figure(
            f"{kind}: SIP written by fake -> client latest, median",
            g,
            round(pct(m["e2e"], 0.50) * 1e3, 3),
            "ms",
            "<= 5",
        ),
        figure(
            f"{kind}: SIP written by fake -> client latest, p99", g, round(pct(m["e2e"], 0.99) * 1e3, 3), "ms", "<= 20"
        ),
        figure(
            f"{kind}: bytes in -> latest updated (parse+decode), median",
            g,
            round(pct(m["proc"], 0.50) * 1e6, 2),
            "us",
            "<= 200",
        ),
        figure(f"{kind}: bytes in -> latest updated, p99", g, round(pct(m["proc"], 0.99) * 1e6, 2), "us", "<= 1000"),
        figure(
            f"{kind}: largest gap between packets the client sent (keep-alive)",
            g,
            round(m["tx_gap"][0] * 1e3, 1),
            "ms",
            "<= 500",
        ),
        figure(f"{kind}: SIPs measured", g, len(iv) + 1, "count"),
    ]


async def hot_loop(n: int = 5000) -> float:
    """Receive path with a warm cache: the same SIP bytes fed ``n`` times into a connected client."""
    from p3dx_rt.arcos import commands as C
    from p3dx_rt.drivers.fake import FakeRobot

    robot = FakeRobot()
    robot.connect(0.0)
    for k in range(3):
        robot.feed(C.sync(k), 0.0)
    robot.feed(C.open_(1), 0.0)
    sip = robot.tick(0.2)
    client = ArcosClient("fake://")
    await client.connect()
    on_bytes = client.transport._on_bytes  # type: ignore[union-attr]  # noqa: SLF001
    t0 = time.perf_counter()
    for _ in range(n):
        on_bytes(sip)
    dt = (time.perf_counter() - t0) / n
    await client.disconnect()
    return dt


async def main_async(seconds: float, handshakes: int) -> list[dict]:
    figs: list[dict] = [
        figure(
            "in-process: bytes in -> latest updated, warm loop",
            "driver",
            round(await hot_loop() * 1e6, 2),
            "us",
            "<= 100",
        )
    ]
    for kind, args in (("pty", ("--pty",)), ("tcp", ("--listen", "tcp://127.0.0.1:0"))):
        proc, addr = start_fake(*args)
        try:
            m = await measure(addr, seconds, handshakes)
        finally:
            stop_fake(proc)
        figs += figures_for(kind, m)
    return figs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 s per transport instead of 20 s")
    args = ap.parse_args()
    seconds, handshakes = (3.0, 3) if args.quick else (20.0, 10)
    load_before = os.getloadavg()
    figs = asyncio.run(main_async(seconds, handshakes))
    load_after = os.getloadavg()
    width = max(len(f["name"]) for f in figs)
    for f in figs:
        ok = {True: "ok", False: "MISS", None: ""}[f["pass"]]
        print(f"{f['name']:<{width}}  {f['value']:>10} {f['unit']:<6} {f['goal'] or '':<8} {ok}")
    print(f"load average before/after: {load_before[0]:.2f} / {load_after[0]:.2f} (2-core machine shared by the team)")
    path = write_results(
        "driver",
        figs,
        {
            "seconds_per_transport": seconds,
            "quick": args.quick,
            "loadavg_1min_before_after": [round(load_before[0], 2), round(load_after[0], 2)],
        },
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
