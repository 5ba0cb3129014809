"""ROS 2 interface figures: cmd_vel -> VEL latency, added CPU of ROS 2 publishing, CDR cost.

    .venv/bin/python bench/bench_ros2.py [--quick]

- cmd_vel latency: `p3dx-rt run --ros2` as its own process on a real pty to the fake robot; this
  process is the ROS side (an rmw_zenoh-like session: Twist CDR + attachment on the cmd_vel key,
  `enable_motors` called as a query). t_put just before `put()`, t_rx when the fake robot decoded
  the VEL packet (CLOCK_MONOTONIC, same machine). The sender's publisher is `express` (sent at
  once); the same run without express shows what Zenoh's batching at the sender adds.
- added CPU: the same service process with and without `--ros2`, SIPs at 10 Hz,
  process CPU (utime+stime) over the same wall time (robot IDLE), side by side; and the ROS 2 work alone
  (build + CDR + put of odom/tf/joint_states/sonar per SIP, 1 Hz battery/motors/diagnostics)
  timed with thread CPU time in this process, scaled to 10 Hz.
- serialisation: rosbags CDR of one Odometry, and everything built per SIP.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from bench.common import figure, pct, write_results  # noqa: E402
from bench.procs import proc_cpu_s, stop  # noqa: E402
from bench.rig import latency_after, ms, peer_json5, pty_robot, start_service, write_toml  # noqa: E402
from p3dx_rt.arcos.commands import Cmd  # noqa: E402
from p3dx_rt.config import load_config  # noqa: E402
from p3dx_rt.drivers import fake as fr  # noqa: E402
from p3dx_rt.services.ros2 import wire as W  # noqa: E402
from p3dx_rt.services.ros2.messages import Builder  # noqa: E402
from p3dx_rt.services.ros2.topics import resolve  # noqa: E402
from p3dx_rt.services.zenoh import config as zc  # noqa: E402
from p3dx_rt.services.zenoh.router import free_port  # noqa: E402
from p3dx_rt.state import RobotState  # noqa: E402

SIP = RobotState(
    t=0.0,
    seq=1,
    x=1.2,
    y=-0.4,
    theta=0.7,
    v=0.3,
    omega=0.1,
    v_left=0.27,
    v_right=0.33,
    battery_v=12.4,
    motors_enabled=True,
    sonar=((3, 1.2), (4, 2.5), (11, 4.0)),
)


async def service(tmp: Path, ros2: bool) -> tuple[subprocess.Popen[bytes], fr.FakeRobotServer, str]:
    server, pty = await pty_robot(seed=11)
    ep = f"tcp/127.0.0.1:{free_port()}"
    zconf = peer_json5(tmp / f"svc{int(ros2)}.json5", ep, timestamping=True)
    extra = ["--zenoh-config", str(zconf)] + (["--ros2"] if ros2 else [])
    return start_service(pty, "bench", write_toml(tmp / "svc.toml", 0.1), *extra), server, ep


class Ros:
    def __init__(self, ep: str, express: bool) -> None:
        self.s = zenoh.open(zc.client_config([ep]))
        self.codec = W.Codec("jazzy")
        _, rows = resolve(load_config().ros2, self.codec, "bench")
        self.keys = {(r.ep.name, r.ep.type_name): r.key for r in rows}
        self.pub = self.s.declare_publisher(self.keys[("cmd_vel", "geometry_msgs/msg/Twist")], express=express)
        self.seq = W.Sequencer(b"\x07" * 16)
        V = self.codec.types["geometry_msgs/msg/Vector3"]
        self.twists = {
            v: self.codec.serialize(
                self.codec.msg("geometry_msgs/msg/Twist", linear=V(x=v, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.0)),
                "geometry_msgs/msg/Twist",
            )
            for v in (0.10, 0.12)
        }

    def call(self, name: str) -> bool:
        key = self.keys[(name, "std_srvs/srv/Empty")]
        req = self.codec.serialize(
            self.codec.msg("std_srvs/srv/Empty_Request", structure_needs_at_least_one_member=0),
            "std_srvs/srv/Empty_Request",
        )
        att = W.Attachment(1, time.time_ns(), b"\x07" * 16).encode()
        return any(r.ok is not None for r in self.s.get(key, payload=req, attachment=att, timeout=3.0))

    def send(self, v: float) -> None:
        self.pub.put(self.twists[v], attachment=self.seq.attachment())


async def bench_cmd_vel(n: int, tmp: Path, express: bool = True) -> list[float]:
    proc, server, ep = await service(tmp, ros2=True)
    robot = server.robot
    out: list[float] = []
    ros = None
    try:
        end = time.monotonic() + 20
        while ros is None:
            try:
                ros = Ros(ep, express)
            except zenoh.ZError:  # the service process is still starting
                if time.monotonic() > end:
                    raise
                await asyncio.sleep(0.3)
        while time.monotonic() < end and not await asyncio.to_thread(ros.call, "enable_motors"):
            await asyncio.sleep(0.3)
        await asyncio.sleep(0.5)
        for i in range(n):
            v = 0.12 if i % 2 else 0.10
            await asyncio.sleep(0.05)
            t_put = time.monotonic()
            ros.send(v)
            if (dt := await latency_after(robot, t_put, Cmd.VEL, timeout=1.0)) is not None:
                out.append(dt)
    finally:
        if ros is not None:
            ros.s.close()
        stop(proc, timeout=10)
        await server.aclose()
    return out


async def bench_cpu(seconds: float, tmp: Path) -> dict[str, float]:
    res = {}
    for ros2 in (False, True, False, True):
        proc, server, ep = await service(tmp, ros2)
        try:
            await asyncio.sleep(4.0)  # connected, IDLE, SIPs flowing, imports done
            c0, t0 = proc_cpu_s(proc.pid), time.monotonic()
            await asyncio.sleep(seconds)
            frac = (proc_cpu_s(proc.pid) - c0) / (time.monotonic() - t0)
        finally:
            stop(proc, timeout=10)
            await server.aclose()
        key = "with" if ros2 else "without"
        res[key] = min(res.get(key, 1.0), frac)  # min of two: the least disturbed run
    return res


def bench_work(n: int) -> dict[str, float]:
    """Per-SIP and per-second ROS 2 work in this process, with real puts on a real session."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    s = zenoh.open(zc.build_config("peer", listen=[ep]))
    codec = W.Codec("jazzy")
    b = Builder(codec)
    _, rows = resolve(load_config().ros2, codec, str(s.info.zid()))
    pubs = {r.ep.name: (s.declare_publisher(r.key), W.Sequencer(W.gid_of(r.token))) for r in rows if r.ep.kind == "pub"}
    t_ns = time.time_ns()
    odom = codec.deserialize(b.per_sip(SIP, t_ns)["odom"], "nav_msgs/msg/Odometry")
    t0 = time.thread_time()
    for _ in range(n):
        codec.serialize(odom, "nav_msgs/msg/Odometry")
    ser = (time.thread_time() - t0) / n
    t0 = time.thread_time()
    for i in range(n):
        d = dataclasses.replace(SIP, t=i * 0.1, x=SIP.x + i * 0.03)
        for name, payload in b.per_sip(d, t_ns).items():
            pub, seq = pubs[name]
            pub.put(payload, attachment=seq.attachment())
    per_sip = (time.thread_time() - t0) / n
    from p3dx_rt.services.ros2 import diag

    snap = diag.Snapshot.take(
        {"state": "READY", "connection": {"linked": True, "sip_age_s": 0.05}},
        SIP,
        1.0,
        [0.8, 0.9, 1.0],
        {},
        "",
        load_config(),
    )
    t0 = time.thread_time()
    for _ in range(n // 10):
        for name, payload in (
            ("battery_state", b.battery(12.4, t_ns)),
            ("motors_state", b.motors(True)),
            ("diagnostics", b.diagnostics(diag.statuses(snap), t_ns)),
        ):
            pub, seq = pubs[name]
            pub.put(payload, attachment=seq.attachment())
    per_s = (time.thread_time() - t0) / (n // 10)
    s.close()
    return {"odom_serialize_s": ser, "per_sip_s": per_sip, "per_second_s": per_s}


async def main(quick: bool) -> None:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        lat = await bench_cmd_vel(60 if quick else 300, tmp)
        lat_batched = await bench_cmd_vel(30 if quick else 100, tmp, express=False)
        cpu = await bench_cpu(5.0 if quick else 15.0, tmp)
    work = bench_work(300 if quick else 2000)
    added_work = 10 * work["per_sip_s"] + work["per_second_s"]
    figs = [
        figure("cmd_vel put->VEL on pty p50", "ros2", ms(pct(lat, 0.5)), "ms"),
        figure("cmd_vel put->VEL on pty p99", "ros2", ms(pct(lat, 0.99)), "ms", "<= 3"),
        figure("cmd_vel samples", "ros2", len(lat), "n"),
        figure(
            "cmd_vel put->VEL p50, sender publisher not express (Zenoh batching at the sender)",
            "ros2",
            ms(pct(lat_batched, 0.5)),
            "ms",
        ),
        figure("cmd_vel put->VEL p99, sender publisher not express", "ros2", ms(pct(lat_batched, 0.99)), "ms"),
        figure("service CPU without --ros2 (10 Hz SIPs, IDLE)", "ros2", round(100 * cpu["without"], 3), "% core"),
        figure("service CPU with --ros2 (10 Hz SIPs, IDLE)", "ros2", round(100 * cpu["with"], 3), "% core"),
        figure(
            "added CPU of ROS 2, process A/B",
            "ros2",
            round(100 * (cpu["with"] - cpu["without"]), 3),
            "% core",
            "<= 0.5",
        ),
        figure("added CPU of ROS 2, its work timed at 10 Hz", "ros2", round(100 * added_work, 3), "% core", "<= 0.5"),
        figure("Odometry CDR serialise (rosbags)", "ros2", round(work["odom_serialize_s"] * 1e6, 1), "us"),
        figure(
            "per-SIP build+CDR+put (odom, tf, joint_states, sonar)", "ros2", round(work["per_sip_s"] * 1e6, 1), "us"
        ),
        figure("1 Hz battery+motors+diagnostics", "ros2", round(work["per_second_s"] * 1e6, 1), "us"),
    ]
    path = write_results("ros2", figs, {"quick": quick})
    for f in figs:
        print(f"{f['name']:<58} {f['value']} {f['unit']} {f['goal'] or ''} {'' if f['pass'] is None else f['pass']}")
    print(path)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    asyncio.run(main(ap.parse_args().quick))
