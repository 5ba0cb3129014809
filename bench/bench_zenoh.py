"""Zenoh interface figures: e-stop and setpoint latency to the wire, dead-man times, fleet capacity.

    .venv/bin/python bench/bench_zenoh.py [--quick]

- e-stop latency: a Zenoh put on p3dx/<id>/cmd/estop -> the E_STOP packet parsed by the fake
  robot on the other end of a real pty. (a) `p3dx-rt run` as its own process, robot READY;
  (b) a service process (this script with --serve-slow) whose controller is deliberately slow
  (30 ms per step on the worker thread) and reports each step's start and end by UDP; the put is
  issued 2 ms into a step: "while a tick is in progress".
- setpoint latency: a teleop put -> the next VEL packet on the pty (`p3dx-rt run` process).
- dead-man: a `p3dx-rt client circle` process SIGKILLed / SIGSTOPped -> first VEL 0 on the wire.
- fleet: N `p3dx-rt run --port fake://` services (T = 0.3 s) on one router, all RUNNING a circle
  owned by this process, for a while; the largest N with zero deadline misses.

Timestamps are CLOCK_MONOTONIC on both ends (same machine): t_put just before `put()`, t_rx when
the fake robot's reader decoded the packet.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from bench.common import figure, pct, print_figures, write_results  # noqa: E402
from bench.procs import proc_rss_mb, stop  # noqa: E402
from bench.rig import CLI, latency_after, ms, peer_json5, pty_robot, start_service, wait_for, write_toml  # noqa: E402
from p3dx_rt.arcos.commands import Cmd  # noqa: E402
from p3dx_rt.drivers import fake as fr  # noqa: E402
from p3dx_rt.services.zenoh import config as zc  # noqa: E402
from p3dx_rt.services.zenoh.router import RouterProcess, free_port  # noqa: E402

CIRCLE = {"type": "circle", "center_x": 0.0, "center_y": 1.0, "radius": 1.0, "omega": 0.2, "phase": -math.pi / 2}


def cmd(**kw: Any) -> bytes:
    return json.dumps({"schema_version": 1, **kw}).encode()


class Link:
    """Bench-side client session to one robot, with blocking helpers run off the loop."""

    def __init__(self, endpoint: str, robot: str, owner: str = "bench") -> None:
        self.s = zenoh.open(zc.client_config([endpoint]))
        self.robot, self.owner = robot, owner
        self.pre = f"p3dx/{robot}"
        self.tag = os.urandom(8).hex()
        self.lease: str | None = None
        self.token = self.s.liveliness().declare_token(f"{self.pre}/clients/{owner}/{self.tag}")
        self.pub_estop = self.s.declare_publisher(
            f"{self.pre}/cmd/estop", express=True, priority=zenoh.Priority.REAL_TIME
        )
        self.pub_teleop = self.s.declare_publisher(f"{self.pre}/cmd/teleop", express=True)
        self._hb_stop = threading.Event()
        self._hb = threading.Thread(target=self._heartbeat, daemon=True)
        self._hb.start()

    def _heartbeat(self) -> None:
        while not self._hb_stop.wait(0.2):
            if self.lease is None:
                continue
            try:  # a query: the lease must not travel in a put
                for _ in self.s.get(
                    f"{self.pre}/cmd/heartbeat", payload=cmd(owner=self.owner, lease=self.lease), timeout=1.0
                ):
                    pass
            except Exception:  # noqa: BLE001
                return

    def q(self, name: str, body: bytes | None = None) -> tuple[bool, dict[str, Any]]:
        if body is not None and name in ("cmd/arm", "cmd/reset"):  # they need a live principal
            d = json.loads(body)
            d.setdefault("owner", self.owner)
            body = json.dumps(d).encode()
        if body is not None and name in ("cmd/trajectory", "cmd/teleop", "cmd/arm", "cmd/reset"):
            d = json.loads(body)
            if d.get("owner") == self.owner:
                d.setdefault("tag", self.tag)
                if name == "cmd/teleop" and self.lease:
                    d.setdefault("lease", self.lease)
                body = json.dumps(d).encode()
        for r in self.s.get(f"{self.pre}/{name}", payload=body, timeout=3.0):
            if r.ok is not None:
                res = json.loads(r.ok.payload.to_bytes())
                lease = res.get("result", {}).get("lease")
                if isinstance(lease, str) and len(lease) == 32:
                    self.lease = lease
                return True, res
            return False, json.loads(r.err.payload.to_bytes())
        return False, {"reason": "no reply"}

    async def aq(self, name: str, body: bytes | None = None) -> tuple[bool, dict[str, Any]]:
        return await asyncio.to_thread(self.q, name, body)

    async def state(self) -> str | None:
        ok, st = await self.aq("status")
        return st.get("state") if ok else None

    def close(self) -> None:
        self._hb_stop.set()
        self._hb.join(1)
        self.s.close()


async def until_state(link: Link, states: set[str], timeout: float = 8.0) -> str | None:
    end = time.monotonic() + timeout
    st = None
    while time.monotonic() < end:
        st = await link.state()
        if st in states:
            return st
        await asyncio.sleep(0.05)
    return st


async def connect_idle(ep: str, robot_id: str) -> Link:
    """Connect to a service that is still starting (retry for 10 s) and wait until it is IDLE."""
    for _ in range(100):
        try:
            link = Link(ep, robot_id)
            break
        except zenoh.ZError:
            await asyncio.sleep(0.1)
    else:
        raise AssertionError("service did not come up")
    assert await until_state(link, {"IDLE"}, 20) == "IDLE"
    return link


async def rearm(link: Link) -> bool:
    """ESTOP -> (wait for rest) reset -> IDLE -> arm -> READY."""
    end = time.monotonic() + 10
    while time.monotonic() < end:
        st = await link.state()
        if st == "READY":
            return True
        if st in ("ESTOP", "FAULT"):
            await link.aq("cmd/reset", cmd())
        elif st == "IDLE":
            await link.aq("cmd/arm", cmd())
        await asyncio.sleep(0.05)
    return False


# ---------------------------------------------------------------------------- (a) + setpoint


async def bench_subprocess_service(n_estop: int, n_set: int, tmp: Path) -> dict[str, list[float]]:
    server, pty = await pty_robot(seed=11)
    robot = server.robot
    ep = f"tcp/127.0.0.1:{free_port()}"
    toml = write_toml(tmp / "svc.toml", 0.3)
    proc = start_service(pty, "bench", toml, "--zenoh-config", str(peer_json5(tmp / "svc.json5", ep)))
    out: dict[str, list[float]] = {"estop": [], "setpoint": []}
    link = None
    try:
        link = await connect_idle(ep, "bench")
        for i in range(n_estop):
            if not await rearm(link):
                break
            await asyncio.sleep(0.02 + 0.05 * (i % 5) / 5)
            t_put = time.monotonic()
            link.pub_estop.put(b"")
            if (dt := await latency_after(robot, t_put, Cmd.E_STOP)) is not None:
                out["estop"].append(dt)
        # setpoint latency: teleop stream, alternating 100 / 120 mm/s
        await rearm(link)
        ok, res = await link.aq("cmd/teleop", cmd(owner="bench", v_m_s=0.1, omega_rad_s=0.0))
        assert ok, res
        for i in range(n_set):
            v = 0.12 if i % 2 else 0.10
            await asyncio.sleep(0.05)
            t_put = time.monotonic()
            await link.aq("cmd/teleop", cmd(owner="bench", v_m_s=v, omega_rad_s=0.0, seq=i + 1))
            if (dt := await latency_after(robot, t_put, Cmd.VEL, timeout=1.0)) is not None:
                out["setpoint"].append(dt)
        await link.aq("cmd/stop", cmd())
    finally:
        if link is not None:
            link.close()
        stop(proc, timeout=10)
        await server.aclose()
    return out


# ---------------------------------------------------------------------------- (b) tick in progress


def _slow_factory(notify: Any) -> Any:
    """Controller factory whose step takes 30 ms more and reports start/end (UDP datagrams)."""
    from p3dx_rt.services.runtime.robot_service import _default_controller

    class Slow:
        def __init__(self, inner: Any) -> None:
            self.inner = inner

        def __getattr__(self, name: str) -> Any:
            return getattr(self.inner, name)

        def step(self, *a: Any) -> Any:
            notify(b"s")
            time.sleep(0.03)
            out = self.inner.step(*a)
            notify(b"e")
            return out

    def factory(config: Any) -> tuple[Any, Any]:
        ctl, mapper = _default_controller(config)
        return Slow(ctl), mapper

    return factory


async def serve_slow(pty: str, ep: str, udp_port: int) -> None:
    """Child process of the mid-tick bench: service + bridge with the slow controller."""
    import socket as _s

    from p3dx_rt.config import load_config
    from p3dx_rt.services.runtime.robot_service import RobotService
    from p3dx_rt.services.runtime.sdnotify import SdNotifier
    from p3dx_rt.services.zenoh.bridge import attach_zenoh

    sock = _s.socket(_s.AF_INET, _s.SOCK_DGRAM)
    factory = _slow_factory(lambda b: sock.sendto(b, ("127.0.0.1", udp_port)))
    config = load_config(port=pty, robot_id="benchtick", loop={"period_s": 0.1})
    svc = RobotService(config, notifier=SdNotifier({}), controller_factory=factory)
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGTERM, svc.request_shutdown)
    task = asyncio.create_task(svc.run())
    bridge = attach_zenoh(svc, zc.service_config([ep]), "benchtick")
    try:
        await task
    finally:
        await bridge.aclose()


async def bench_estop_mid_tick(n: int) -> dict[str, Any]:
    """E-stop put while the (slow) controller step is computing, service in its own process."""
    import socket as _s

    server, pty = await pty_robot(seed=12)
    robot = server.robot
    udp = _s.socket(_s.AF_INET, _s.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(1.0)
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), "--serve-slow", pty, ep, str(udp.getsockname()[1])],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    lat: list[float] = []
    during = 0
    link = None
    try:
        link = await connect_idle(ep, "benchtick")
        for _ in range(n):
            if not await rearm(link):
                break
            ok, res = await link.aq("cmd/trajectory", cmd(owner="bench", trajectory=CIRCLE))
            if not ok:
                await asyncio.sleep(0.2)
                continue
            await asyncio.sleep(0.25)
            marks: dict[str, float] = {}

            def shoot(marks: dict[str, float] = marks) -> None:
                udp.setblocking(False)
                try:  # forget the datagrams of earlier steps
                    while True:
                        udp.recvfrom(16)
                except BlockingIOError:
                    pass
                udp.settimeout(1.0)
                end = time.monotonic() + 2.0
                while time.monotonic() < end:  # wait for a fresh step to start
                    try:
                        data, _ = udp.recvfrom(16)
                    except OSError:
                        return
                    if data == b"s":
                        time.sleep(0.002)  # well inside the 30 ms step
                        marks["put"] = time.monotonic()
                        link.pub_estop.put(b"")
                        break
                while time.monotonic() < end:
                    try:
                        data, _ = udp.recvfrom(16)
                    except OSError:
                        return
                    if data == b"e":
                        marks["end"] = time.monotonic()
                        return

            await asyncio.to_thread(shoot)
            if "put" not in marks:
                continue
            t_put = marks["put"]
            if (dt := await latency_after(robot, t_put, Cmd.E_STOP)) is not None:
                lat.append(dt)
                if marks.get("end", math.inf) >= t_put + dt:  # the step was still computing
                    during += 1
    finally:
        if link is not None:
            link.close()
        stop(proc, timeout=10)
        udp.close()
        await server.aclose()
    return {"lat": lat, "during": during}


# ---------------------------------------------------------------------------- dead-man


async def bench_deadman(n: int, spoof: str | None = None) -> dict[str, list[float]]:
    from p3dx_rt.config import load_config
    from p3dx_rt.services.runtime.robot_service import RobotService
    from p3dx_rt.services.runtime.sdnotify import SdNotifier
    from p3dx_rt.services.zenoh.bridge import attach_zenoh

    name = "benchdm"
    server = fr.FakeRobotServer(fr.FakeRobot(fr.FakeRobotConfig(seed=13)))
    fr.register(name, server)
    config = load_config(port=f"fake://{name}", robot_id=name, loop={"period_s": 0.1}, timeouts={"lease_s": 1.0})
    svc = RobotService(config, notifier=SdNotifier({}))
    task = asyncio.create_task(svc.run())
    ep = f"tcp/127.0.0.1:{free_port()}"
    out: dict[str, list[float]] = {"SIGKILL": [], "SIGSTOP": []}
    try:
        assert await wait_for(lambda: svc.state.value == "IDLE", 20, 0.01)
        bridge = attach_zenoh(svc, zc.service_config([ep]), name)
        robot = server.robot
        for i in range(2 * n):
            sig = signal.SIGKILL if i % 2 == 0 else signal.SIGSTOP
            await wait_for(lambda: svc.state.value in ("IDLE", "READY"), 10, 0.01)
            proc = subprocess.Popen(
                [*CLI, "client", "--robot", name, "--connect", ep, "--owner", f"dm{i}", "circle", "--quiet"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            halt = threading.Event()
            spoofer = None
            try:
                if not await wait_for(lambda: svc.state.value == "RUNNING", 20, 0.01):
                    continue
                if spoof is not None:  # it comes after the owner (a name held first is refused to others)
                    spoofer = threading.Thread(
                        target=_spoofer, args=(ep, name, f"dm{i}", spoof == "copying", halt), daemon=True
                    )
                    spoofer.start()
                await asyncio.sleep(0.6)
                t_sig = time.monotonic()
                os.kill(proc.pid, sig)
                if (dt := await latency_after(robot, t_sig, Cmd.VEL, 0, timeout=3.0)) is not None:
                    out[sig.name].append(dt)
            finally:
                halt.set()
                if spoofer is not None:
                    spoofer.join(3)
                if sig == signal.SIGSTOP:
                    os.kill(proc.pid, signal.SIGCONT)
                proc.kill()
                proc.wait(5)
            await wait_for(lambda: svc.state.value in ("READY", "IDLE"), 6, 0.01)
        await bridge.aclose()
    finally:
        svc.request_shutdown()
        await asyncio.wait_for(task, 10)
        fr.unregister(name)
        await server.aclose()
    return out


# ---------------------------------------------------------------------------- (d) flood + spoofer

FLOODER = r"""
import json, sys, time, zenoh
sys.path.insert(0, sys.argv[4])
from p3dx_rt.services.zenoh import config as zc
ep, robot, rate = sys.argv[1], sys.argv[2], float(sys.argv[3])
pts = [[0.3 * i + 0.000123456789012345, 0.2 * (i % 2) + 0.123456789012345678] for i in range(1000)]
body = json.dumps({"schema_version": 1, "owner": "flood", "trajectory": {"type": "waypoints", "points": pts}}).encode()
s = zenoh.open(zc.client_config([ep]))
key = f"p3dx/{robot}/cmd/trajectory"
pub = s.declare_publisher(key)
print(len(body), flush=True)
n, t0 = 0, time.monotonic()
while True:
    if n % 2:
        pub.put(body)
    else:
        s.get(key, payload=body, timeout=0.2, handler=zenoh.handlers.DefaultHandler())
    n += 1
    lag = t0 + n / rate - time.monotonic()
    if lag > 0:
        time.sleep(lag)
    if n % 500 == 0:
        print(n / (time.monotonic() - t0), flush=True)
"""


async def bench_flood_estop(seconds: float, rate: float, tmp: Path) -> dict[str, Any]:
    """E-stop put -> E_STOP on the pty of a `p3dx-rt run` process while flooders (separate
    processes) send `rate`/s large valid trajectory commands (half puts, half queries)."""
    server, pty = await pty_robot(seed=17)
    robot = server.robot
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = start_service(pty, "flood", write_toml(tmp / "flood.toml", 0.1), "--zenoh-listen", ep)
    out: dict[str, Any] = {"lat": [], "lost": 0, "payload_bytes": None, "achieved_rate": []}
    floods: list[subprocess.Popen[str]] = []
    link = None
    try:
        link = await connect_idle(ep, "flood")
        await rearm(link)
        rss0 = proc_rss_mb(proc.pid)
        floods = [
            subprocess.Popen(
                [sys.executable, "-c", FLOODER, ep, "flood", str(rate / 2), str(ROOT)],
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                text=True,
            )
            for _ in range(2)
        ]
        out["payload_bytes"] = int(floods[0].stdout.readline())
        await asyncio.sleep(1.0)
        t_end = time.monotonic() + seconds
        rss_max = rss0
        while time.monotonic() < t_end:
            if not await rearm(link):
                await asyncio.sleep(0.1)
                continue
            await asyncio.sleep(0.05)
            t_put = time.monotonic()
            link.pub_estop.put(b"")
            if (dt := await latency_after(robot, t_put, Cmd.E_STOP)) is not None:
                out["lat"].append(dt)
            else:
                out["lost"] += 1
            rss_max = max(rss_max, proc_rss_mb(proc.pid))
        for f in floods:
            f.terminate()
        for f in floods:
            f.wait(5)
            rates = [float(x) for x in f.stdout.read().split()]
            out["achieved_rate"].append(rates[-1] if rates else None)
        await asyncio.sleep(1.0)
        out["rss_start_mb"], out["rss_max_mb"], out["rss_end_mb"] = rss0, rss_max, proc_rss_mb(proc.pid)
        ok, st = await link.aq("status")
        out["bridge"] = st.get("bridge") if ok else None
        out["service_alive"] = proc.poll() is None and ok
    finally:
        for f in floods:
            if f.poll() is None:
                f.kill()
            f.wait(5)
            f.stdout and f.stdout.close()
        if link is not None:
            link.close()
        stop(proc, timeout=10)
        await server.aclose()
    return out


def _spoofer(ep: str, robot: str, owner: str, copy_tokens: bool, halt: threading.Event) -> None:
    """A second session naming the owner: a bare-name token (and copies of every token it can
    see, if `copy_tokens`), heartbeats with guessed leases as queries and as puts."""
    s = zenoh.open(zc.client_config([ep]))
    toks = [s.liveliness().declare_token(f"p3dx/{robot}/clients/{owner}")]
    seen: set[str] = set()
    try:
        while not halt.wait(0.05):
            if copy_tokens:
                for r in s.liveliness().get(f"p3dx/{robot}/clients/{owner}/*", timeout=0.2):
                    if r.ok is not None and str(r.ok.key_expr) not in seen:
                        seen.add(str(r.ok.key_expr))
                        toks.append(s.liveliness().declare_token(str(r.ok.key_expr)))
            body = cmd(owner=owner, lease=os.urandom(16).hex())
            s.get(f"p3dx/{robot}/cmd/heartbeat", payload=body, timeout=0.2, handler=zenoh.handlers.DefaultHandler())
            s.put(f"p3dx/{robot}/cmd/heartbeat", body)
    finally:
        for t in toks:
            t.undeclare()
        s.close()


# ---------------------------------------------------------------------------- fleet


def fleet_step(n: int, run_s: float, tmp: Path) -> dict[str, Any]:
    """n services (T = 0.3 s, fake://) on one router, all RUNNING; misses summed over the run."""
    with RouterProcess() as router:
        ep = router.endpoint
        cfg = tmp / "fleet.json5"
        cfg.write_text(
            json.dumps(
                {
                    "mode": "client",
                    "connect": {"endpoints": [ep]},
                    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                }
            )
        )
        ids = [f"fl{i:02d}" for i in range(n)]
        procs = [
            subprocess.Popen(
                [*CLI, "run", "--port", "fake://", "--robot-id", rid, "--zenoh-config", str(cfg)],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            for rid in ids
        ]
        s = zenoh.open(zc.client_config([ep]))
        tokens = []
        stop_hb = threading.Event()
        try:
            end = time.monotonic() + 30 + n

            def states() -> dict[str, dict[str, Any]]:
                got = {}
                for r in s.get(
                    "p3dx/*/status",
                    target=zenoh.QueryTarget.ALL,
                    timeout=3.0,
                    consolidation=zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE),
                ):
                    if r.ok is not None:
                        d = json.loads(r.ok.payload.to_bytes())
                        got[d["robot_id"]] = d
                return got

            while time.monotonic() < end:
                st = states()
                if len(st) == n and all(d["state"] == "IDLE" for d in st.values()):
                    break
                time.sleep(0.3)
            else:
                st = states()
                return {
                    "n": n,
                    "up": len(st),
                    "misses": None,
                    "running": 0,
                    "not_idle_after_start": sorted({d["state"] for d in st.values()} - {"IDLE"}),
                }
            tag = os.urandom(8).hex()
            for rid in ids:
                tokens.append(s.liveliness().declare_token(f"p3dx/{rid}/clients/bench"))
                tokens.append(s.liveliness().declare_token(f"p3dx/{rid}/clients/bench/{tag}"))

            def hb() -> None:
                while not stop_hb.wait(0.2):
                    for rid in ids:
                        s.put(f"p3dx/{rid}/cmd/heartbeat", cmd(owner="bench"))

            threading.Thread(target=hb, daemon=True).start()
            time.sleep(0.2)
            for rid in ids:
                for _ in s.get(f"p3dx/{rid}/cmd/arm", payload=cmd(owner="bench", tag=tag), timeout=3.0):
                    pass
                for _ in s.get(
                    f"p3dx/{rid}/cmd/trajectory", payload=cmd(owner="bench", trajectory=CIRCLE), timeout=3.0
                ):
                    pass
            before = {rid: d["service"]["loop"]["misses"] for rid, d in states().items()}
            lateness: list[float] = []
            sub = s.declare_subscriber(
                "p3dx/*/telemetry",
                lambda smp: lateness.append(
                    (json.loads(smp.payload.to_bytes()).get("loop") or {}).get("lateness_ms") or 0.0
                ),
            )
            time.sleep(run_s)
            sub.undeclare()
            after = states()
            running = sum(1 for d in after.values() if d["state"] == "RUNNING")
            misses = sum(after[rid]["service"]["loop"]["misses"] - before.get(rid, 0) for rid in after)
            return {
                "n": n,
                "up": len(after),
                "running": running,
                "misses": misses,
                "ticks_seen": len(lateness),
                "wake_lateness_p99_ms": round(pct(lateness, 0.99), 3) if lateness else None,
                "wake_lateness_max_ms": round(max(lateness), 3) if lateness else None,
            }
        finally:
            stop_hb.set()
            for t in tokens:
                t.undeclare()
            s.close()
            stop(*procs, timeout=15)


# ---------------------------------------------------------------------------- main


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions, smaller fleet")
    ap.add_argument("--no-fleet", action="store_true")
    ap.add_argument("--flood-rate", type=float, default=2000.0, help="flood: commands per second (default 2000)")
    ap.add_argument("--serve-slow", nargs=3, metavar=("PTY", "EP", "UDP"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve_slow:
        from p3dx_rt.services.runtime.loop_tools import run_loop

        pty, ep, udp_port = args.serve_slow
        run_loop(serve_slow(pty, ep, int(udp_port)), "auto")  # the loop `p3dx-rt run` would pick
        return 0
    import logging

    logging.basicConfig(level=logging.ERROR)  # the in-process services log every e-stop
    q = args.quick
    figs: list[dict[str, Any]] = []
    extra: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        print("e-stop / setpoint latency through a p3dx-rt run process ...", flush=True)
        a = asyncio.run(bench_subprocess_service(30 if q else 200, 40 if q else 300, tmp))
        e, sp = a["estop"], a["setpoint"]
        figs += [
            figure("estop put->E_STOP on pty p50 (READY)", "zenoh", ms(pct(e, 0.5)), "ms"),
            figure("estop put->E_STOP on pty p99 (READY)", "zenoh", ms(pct(e, 0.99)), "ms", "<= 3"),
            figure("estop samples (READY)", "zenoh", len(e), "count"),
            figure("setpoint query->VEL on pty p50", "zenoh", ms(pct(sp, 0.5)), "ms"),
            figure("setpoint query->VEL on pty p99", "zenoh", ms(pct(sp, 0.99)), "ms"),
        ]
        print("e-stop while a (30 ms) controller step is computing ...", flush=True)
        b = asyncio.run(bench_estop_mid_tick(12 if q else 100))
        figs += [
            figure("estop put->E_STOP p50 (tick in progress)", "zenoh", ms(pct(b["lat"], 0.5)), "ms"),
            figure("estop put->E_STOP p99 (tick in progress)", "zenoh", ms(pct(b["lat"], 0.99)), "ms", "<= 3"),
            figure("estop samples landing mid-tick", "zenoh", b["during"], f"of {len(b['lat'])}"),
        ]
        print("dead-man: SIGKILL / SIGSTOP of a commanding client process ...", flush=True)
        d = asyncio.run(bench_deadman(2 if q else 5))
        for sig, goal in (("SIGKILL", "<= 0.5"), ("SIGSTOP", "<= 1.1")):
            xs = d[sig]
            figs.append(figure(f"dead-man {sig} -> VEL 0 max", "zenoh", round(max(xs), 4) if xs else None, "s", goal))
            figs.append(
                figure(f"dead-man {sig} -> VEL 0 median", "zenoh", round(statistics.median(xs), 4) if xs else None, "s")
            )
        extra["deadman_samples_s"] = {k: [round(x, 4) for x in v] for k, v in d.items()}
        for mode in ("naive", "copying"):
            print(f"dead-man with a {mode} spoofing session present ...", flush=True)
            d2 = asyncio.run(bench_deadman(2 if q else 5, spoof=mode))
            for sig, goal in (("SIGKILL", "<= 0.5"), ("SIGSTOP", "<= 1.1")):
                xs = d2[sig]
                figs.append(
                    figure(
                        f"dead-man {sig} -> VEL 0 max, {mode} spoofer",
                        "zenoh",
                        round(max(xs), 4) if xs else None,
                        "s",
                        goal,
                    )
                )
            extra[f"deadman_{mode}_spoofer_samples_s"] = {k: [round(x, 4) for x in v] for k, v in d2.items()}
        print(f"e-stop under a flood of large valid trajectory commands ({args.flood_rate:g}/s) ...", flush=True)
        f = asyncio.run(bench_flood_estop(3.0 if q else 10.0, args.flood_rate, tmp))
        lat = f["lat"]
        figs += [
            figure("flood: estop put->E_STOP p50", "zenoh", ms(pct(lat, 0.5)) if lat else None, "ms"),
            figure("flood: estop put->E_STOP p99", "zenoh", ms(pct(lat, 0.99)) if lat else None, "ms", "<= 3"),
            figure("flood: estops lost", "zenoh", f["lost"], "count", "<= 0"),
            figure(
                "flood: service RSS growth (max - start)",
                "zenoh",
                round(f["rss_max_mb"] - f["rss_start_mb"], 1),
                "MB",
                "<= 50",
            ),
            figure(
                "flood: achieved rate (sum of flooders)",
                "zenoh",
                round(sum(x for x in f["achieved_rate"] if x), 0),
                "1/s",
            ),
            figure("flood: payload size", "zenoh", f["payload_bytes"], "bytes"),
        ]
        extra["flood"] = {**f, "lat": [ms(x) for x in lat]}
        extra["estop_samples_ms"] = {"ready": [ms(x) for x in e], "mid_tick": [ms(x) for x in b["lat"]]}
        if not args.no_fleet:
            steps = [4] if q else [10, 20, 30]
            best = 0
            rows = []
            for n in steps:
                print(f"fleet: {n} robot+fake services, T = 0.3 s ...", flush=True)
                r = fleet_step(n, 10.0 if q else 20.0, tmp)
                rows.append(r)
                print(f"   {r}", flush=True)
                if r["misses"] == 0 and r["running"] == n:
                    best = n
                else:
                    break
            extra["fleet_steps"] = rows
            figs.append(
                figure(
                    "fleet: robot+fake pairs at T=0.3 s with 0 misses", "zenoh", best, "pairs", None if q else ">= 20"
                )
            )
            at_best = next((r for r in rows if r["n"] == best), None)
            if at_best:
                figs.append(
                    figure(
                        f"fleet: wake lateness p99 over all {best} robots",
                        "zenoh",
                        at_best["wake_lateness_p99_ms"],
                        "ms",
                    )
                )
    path = write_results("zenoh", figs, extra)
    print_figures(figs, path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
