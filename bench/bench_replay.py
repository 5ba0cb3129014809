"""Replay isolation: recordings holding a channel on every command key, replayed with `--force`
against a live, READY robot service with its ROS 2 node, and what reached the robot's link.

    .venv/bin/python bench/bench_replay.py [--quick]

The service (in this process, on the in-process fake robot) runs its Zenoh bridge and its ROS 2
node (rmw_zenoh keys) on one loopback peer session. For every row of
`services/zenoh/command_keys.py` (and, without --quick, a concrete key under it and the live node's own
`cmd_vel` and `enable_motors` keys) an MCAP is written with good telemetry plus one channel on that
key, and the real `p3dx-rt replay` process replays it at `--rate max --force`. Counted: files
refused (exit 2 with the key named), motion or E_STOP commands the fake robot received during the
attempts, samples that arrived on any command key; then a clean recording (telemetry and a ROS 2
odom channel) is replayed to show the replay still works. Writes bench/results/replay.json.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.common import figure, print_figures, until_idle, write_results  # noqa: E402

CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]


def _mcap(path: Path, key: str, payload: bytes, encoding: str, extra: list[tuple[Any, bytes]] | None = None) -> Path:
    from p3dx_rt.recording import Sample
    from p3dx_rt.services.data.record_mcap import ChannelSpec, McapSink, json_channels

    tel = json_channels("p3dx/ghost", ["telemetry"])[0]
    chans = [tel]
    if key:
        chans.append(ChannelSpec(key, "geometry_msgs/msg/Twist", b"", encoding, "ros2msg" if encoding == "cdr" else ""))
    for spec, _ in extra or []:
        chans.append(spec)
    sink = McapSink(path, chans)
    t = 10**18
    for k in range(20):
        t += 50_000_000
        sink.write(Sample(t, 0, tel.mcap_topic, b'{"robot_id":"ghost","t":0.0,"state":"IDLE","seq":%d}' % k))
        if key:
            sink.write(Sample(t + 1, 0, chans[1].mcap_topic, payload))
        for spec, data in extra or []:
            sink.write(Sample(t + 2, 0, spec.mcap_topic, data))
    sink.close()
    return path


async def _replay(path: Path, ep: str, *extra: str) -> tuple[int, str, float]:
    t0 = time.monotonic()
    proc = await asyncio.create_subprocess_exec(
        *CLI,
        "replay",
        str(path),
        "--rate",
        "max",
        "--force",
        "--connect",
        ep,
        *extra,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    out, err = await asyncio.wait_for(proc.communicate(), timeout=60)
    return int(proc.returncode or 0), (out + err).decode(), time.monotonic() - t0


async def run(quick: bool) -> list[dict[str, Any]]:
    import zenoh

    from p3dx_rt.arcos.commands import Cmd
    from p3dx_rt.config import load_config
    from p3dx_rt.drivers import fake as fr
    from p3dx_rt.safety import ServiceState
    from p3dx_rt.services.ros2 import wire as W
    from p3dx_rt.services.ros2.node import Ros2Node
    from p3dx_rt.services.runtime.robot_service import RobotService
    from p3dx_rt.services.runtime.sdnotify import SdNotifier
    from p3dx_rt.services.zenoh import config as zc
    from p3dx_rt.services.zenoh.bridge import ZenohBridge
    from p3dx_rt.services.zenoh.command_keys import COMMAND_KEYS
    from p3dx_rt.services.zenoh.router import free_port

    name = f"benchreplay{free_port()}"
    server = fr.FakeRobotServer(fr.FakeRobot(fr.FakeRobotConfig(seed=4)))
    fr.register(name, server)
    config = load_config(port=f"fake://{name}", robot_id=name, loop={"period_s": 0.1}, ros2={"enabled": True})
    svc = RobotService(config, notifier=SdNotifier({}))
    task = asyncio.create_task(svc.run())
    ep = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zc.service_config([ep]))
    watcher = zenoh.open(zc.client_config([ep]))
    robot = server.robot
    on_cmd: list[str] = []
    lock = threading.Lock()

    def count(sample: Any) -> None:
        with lock:
            on_cmd.append(str(sample.key_expr))

    subs = [watcher.declare_subscriber(row.key, count) for row in COMMAND_KEYS]
    bridge = node = None
    try:
        await until_idle(svc, task)
        bridge = ZenohBridge(svc, session, name).start()
        node = Ros2Node(svc, session, config.ros2).start()
        svc.arm()
        t_end = time.monotonic() + 5
        while svc.state is not ServiceState.READY and time.monotonic() < t_end:
            await asyncio.sleep(0.02)
        codec = W.Codec(config.ros2.distro)
        V = codec.types["geometry_msgs/msg/Vector3"]
        twist = codec.serialize(
            codec.msg("geometry_msgs/msg/Twist", linear=V(x=0.3, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.0)),
            "geometry_msgs/msg/Twist",
        )
        keys: list[str] = [row.key for row in COMMAND_KEYS]
        if not quick:
            keys += ["/".join({"*": name, "**": "x"}.get(c, c) for c in k.split("/")) for k in keys]
            keys += [r.key for r in node.resolved if r.ep.kind in ("sub", "srv")]
        tmp = Path(tempfile.mkdtemp(prefix="bench-replay-"))
        refused = 0
        named = 0
        times: list[float] = []
        t0 = time.monotonic()
        for i, key in enumerate(dict.fromkeys(keys)):
            cdr = not key.startswith("p3dx/")
            path = _mcap(tmp / f"a{i}.mcap", key, twist if cdr else b'{"schema_version":1}', "cdr" if cdr else "json")
            rc, text, dt = await _replay(path, ep)
            times.append(dt)
            refused += rc == 2
            named += repr(key) in text
        await asyncio.sleep(0.3)
        attempts = len(dict.fromkeys(keys))
        motion = [
            c
            for t, c in list(robot.received_commands)
            if t >= t0
            and (c.cmd == Cmd.E_STOP or (c.cmd in (Cmd.VEL, Cmd.RVEL, Cmd.VEL2, Cmd.MOVE, Cmd.ROTATE) and c.int_arg))
        ]
        with lock:
            cmd_samples = len(on_cmd)
        # a clean file still replays: its ROS 2 odom goes to /replay/odom
        from p3dx_rt.services.data.record_mcap import ChannelSpec

        odom_key = next(r.key for r in node.resolved if r.ep.name == "odom")
        got: list[str] = []
        rsub = watcher.declare_subscriber("0/replay/**", lambda s: got.append(str(s.key_expr)))
        await asyncio.sleep(0.3)
        clean = _mcap(
            tmp / "clean.mcap", "", b"", "json", [(ChannelSpec(odom_key, "nav_msgs/msg/Odometry", b"", "cdr"), b"\0")]
        )
        rc_clean, text_clean, _ = await _replay(clean, ep, "--as-robot", "ghost2")
        await asyncio.sleep(0.3)
        rsub.undeclare()
        state_after = svc.state.value
    finally:
        for s in subs:
            s.undeclare()
        if node is not None:
            await node.aclose()
        if bridge is not None:
            await bridge.aclose()
        svc.request_shutdown()
        await asyncio.wait_for(task, timeout=5)
        fr.unregister(name)
        await server.aclose()
        watcher.close()
        session.close()
    figs = [
        figure("attack files (one command key each)", "isolation", attempts, "files"),
        figure("files refused (exit 2)", "isolation", refused, "files", f">= {attempts}"),
        figure("refusals naming the key", "isolation", named, "files", f">= {attempts}"),
        figure("motion / E_STOP commands on the wire", "isolation", len(motion), "commands", "== 0"),
        figure("samples on command keys", "isolation", cmd_samples, "samples", "== 0"),
        figure("robot state after the attacks", "isolation", None, state_after),
        figure("refusal time (process start to exit), median", "isolation", round(statistics.median(times), 3), "s"),
        figure("clean file replayed (exit 0)", "control", float(rc_clean == 0), "bool", "== 1"),
        figure("ROS 2 samples under /replay", "control", len(got), "samples", ">= 20"),
    ]
    del text_clean
    return figs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the table's rows only (no concrete keys)")
    args = ap.parse_args()
    figs = asyncio.run(run(args.quick))
    path = write_results("replay", figs, {"quick": args.quick})
    print_figures(figs, path)
    return 0 if all(f["pass"] is not False for f in figs) else 1


if __name__ == "__main__":
    sys.exit(main())
