"""The contract table: each authority rule x each front-end, asserted on the ARCOS commands the
fake robot received (its link), never on the service's own state.

Rows wait on conditions (a refusal counted, a command on the wire); a "nothing moved" assertion is
made after the front-end's requests were seen and refused several times, so it cannot pass by
having looked too early. Front-ends and their rules come from `support.contract.FRONTS`.

The replay and calibrate rows (further down) drive their own front-ends (front-end x rule):
- replay x "a recording never commands": an MCAP with a CDR Twist on the live robot's rmw_zenoh
  `cmd_vel` key, one with a channel on `**`, one on `p3dx/*/cmd/estop`, replayed with `--force`
  against a READY `run --ros2`-like service: refused (exit 2, key named), no motion or e-stop byte.
- calibrate x stop: SIGTERM or SIGINT of `calibrate --port tcp://...` mid-leg -> VEL 0 within 1.5 s,
  written by the service it started, nothing after;
- calibrate x dead-man: SIGSTOP of calibrate -> the child service's setpoint timeout writes VEL 0
  (< 2 s; 2.9 s of motion before); SIGKILL then frees the port (the child followed);
- calibrate x guard: the box 0.7 m ahead in room_box -> the guard holds it short of contact,
  calibrate ends naming the guard, last VEL 0;
- calibrate x e-stop: `--robot ID` on a running service, another client's Zenoh e-stop -> E_STOP on
  the wire, calibrate ends naming ESTOP;
- calibrate x no terminal: no --yes and stdin not a tty -> exit 2, not one byte to the robot.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh
from support import free_port, wait_for
from support.contract import FRONTS, Front, Rig, rig
from support.zenoh_pair import endpoint, open_listener

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.config import load_config
from p3dx_rt.drivers import fake as fr
from p3dx_rt.recording import Sample
from p3dx_rt.safety import ServiceState
from p3dx_rt.services.data.record_mcap import ChannelSpec, McapSink
from p3dx_rt.services.remote.client import RemoteRobot
from p3dx_rt.services.ros2 import wire as W
from p3dx_rt.services.ros2.node import Ros2Node
from p3dx_rt.services.runtime.robot_service import RobotService
from p3dx_rt.services.runtime.sdnotify import SdNotifier
from p3dx_rt.services.zenoh import config as zc
from p3dx_rt.services.zenoh.bridge import ZenohBridge

S = ServiceState
pytestmark = pytest.mark.timeout(120)

ROWS = [(front, rule) for front, cls in FRONTS.items() for rule in cls.rules]


async def _refused(front: Front, n0: int, more: int = 1, timeout: float = 10.0) -> None:
    await wait_for(lambda: front.refusals() >= n0 + more, timeout=timeout)


async def _armed(r: Rig, front: Front) -> None:
    t0 = r.wire.now()
    await front.arm("A")
    await wait_for(lambda: r.wire.enables(t0) >= 1, timeout=10)


async def _driving(r: Rig, front: Front, v: float) -> None:
    t0 = r.wire.now()
    await front.drive("A", v)
    await wait_for(lambda: len(r.wire.motion(t0)) >= 3, timeout=10)


async def owner_gone_stops(r: Rig, front: Front) -> None:
    await _armed(r, front)
    await _driving(r, front, 0.2)
    t_gone = r.wire.now()
    await front.vanish("A")  # the stream's sender keeps publishing; only its identity went
    await wait_for(lambda: r.wire.zero_after(t_gone), timeout=1.0)  # within the lease bound (1 s)
    t_zero = next(t for t, c in list(r.robot.received_commands) if t >= t_gone and c.cmd == Cmd.VEL and c.int_arg == 0)
    n0 = front.refusals()
    await _refused(front, n0, more=5)
    assert r.wire.motion(t_zero + 1e-6) == [], "the stream moved the robot after its owner's identity went"


async def arm_needs_principal(r: Rig, front: Front) -> None:
    t0, n0 = r.wire.now(), front.refusals()
    await front.arm("anon")
    await _refused(front, n0)
    assert r.wire.enables(t0) == 0, "an anonymous arm reached the motors"
    await _armed(r, front)  # the same request from a live principal does


async def anonymous_moves_nothing(r: Rig, front: Front) -> None:
    await _armed(r, front)
    t0, n0 = r.wire.now(), front.refusals()
    await front.drive("anon", 0.3)
    await _refused(front, n0, more=5)
    assert r.wire.motion(t0) == [], "a sender without a live identity moved the robot"


async def owner_only(r: Rig, front: Front) -> None:
    await _armed(r, front)
    await _driving(r, front, 0.1)
    t1, n0 = r.wire.now(), front.refusals()
    await front.drive("B", 0.3)
    await _refused(front, n0, more=5)
    fast = [a for a in r.wire.motion(t1) if abs(a) > 150]
    assert fast == [], f"a second principal's 0.3 m/s reached the wire while the owner drove 0.1: {fast[:5]}"


async def stop_latches(r: Rig, front: Front) -> None:
    await _armed(r, front)
    await _driving(r, front, 0.2)
    t_stop = r.wire.now()
    await front.stop("B")
    await wait_for(lambda: r.wire.zero_after(t_stop), timeout=2)
    t_zero = r.wire.now()
    # once at rest (READY: where the old code let the stream start again) the stream keeps
    # publishing and is refused, not resumed
    await wait_for(lambda: r.svc.state is S.READY, timeout=5)
    n0 = front.refusals()
    await _refused(front, n0, more=5)
    assert r.wire.motion(t_zero) == [], "a stream resumed after stop without an arm"
    t_arm = r.wire.now()
    await front.arm("A")  # the explicit arm is what lets it move again
    await wait_for(lambda: r.wire.enables(t_arm) >= 1 or len(r.wire.motion(t_arm)) >= 1, timeout=5)


async def _latched_at_rest(r: Rig, front: Front, who: str = "A") -> None:
    t0 = r.wire.now()
    await front.estop(who)
    await wait_for(lambda: r.wire.estops(t0) >= 1, timeout=3)
    await r.at_rest()


async def _reset_goes_through(r: Rig, front: Front, who: str) -> None:
    t0 = r.wire.now()
    await front.reset(who)
    await wait_for(lambda: r.wire.disables(t0) >= 1, timeout=5)
    await _armed(r, front)


async def anonymous_reset_refused(r: Rig, front: Front) -> None:
    await _latched_at_rest(r, front)
    t0, n0 = r.wire.now(), front.refusals()
    await front.reset("anon")
    await front.arm("anon")
    await _refused(front, n0, more=2)
    assert r.wire.disables(t0) == 0 and r.wire.enables(t0) == 0, "an anonymous reset cleared the e-stop"
    await _reset_goes_through(r, front, "A")


async def reset_by_latcher(r: Rig, front: Front) -> None:
    await _latched_at_rest(r, front, "A")
    t0, n0 = r.wire.now(), front.refusals()
    await front.reset("B")
    await _refused(front, n0)
    await front.arm("B")
    await _refused(front, n0, more=2)
    assert r.wire.disables(t0) == 0 and r.wire.enables(t0) == 0, "another principal cleared A's e-stop"
    await _reset_goes_through(r, front, "A")


async def fleet_reset_by_operator(r: Rig, front: Front) -> None:
    await _latched_at_rest(r, front)
    await _reset_goes_through(r, front, "A")
    t1 = r.wire.now()
    await wait_for(lambda: not r.bridge._fleet_tokens, timeout=3)  # its fleet token is dropped
    assert r.wire.estops(t1) == 0, "a reset robot re-latched on its own fleet token"


async def fleet_late_joiner(r: Rig, front: Front) -> None:
    await _latched_at_rest(r, front)
    await asyncio.to_thread(front.operator_exits)  # the fleet state outlives the client that sent it
    t_join = time.monotonic()
    async with rig("late", ep=r.ep) as late:
        # it came up latched: E_STOP on its own link, and an operator's arm does not reach the motors
        assert late.wire.estops(0.0) >= 1, "a robot that joined during a fleet e-stop did not latch"
        assert late.bridge._fleet_tokens, "the late joiner does not hold the fleet e-stop for the next one"
        op = await asyncio.to_thread(
            lambda: RemoteRobot(zenoh.open(zc.client_config([r.ep])), late.name, owner="op2", owns_session=True)
        )
        try:
            await asyncio.to_thread(op.declare_token)
            await wait_for(lambda: "op2" in late.bridge.owners, timeout=5)
            t0, n0 = late.wire.now(), late.svc.safety.counters.rejected
            rep = await asyncio.to_thread(op.simple, "arm")
            assert rep is not None and not rep.ok and "e-stop" in rep.reason and "fleet" in rep.reason, rep
            await wait_for(lambda: late.svc.safety.counters.rejected > n0, timeout=3)
            assert late.wire.enables(t0) == 0
        finally:
            await asyncio.to_thread(op.close)
    assert time.monotonic() - t_join < 30


RULES = {
    f.__name__: f
    for f in (
        owner_gone_stops,
        arm_needs_principal,
        anonymous_moves_nothing,
        owner_only,
        stop_latches,
        anonymous_reset_refused,
        reset_by_latcher,
        fleet_reset_by_operator,
        fleet_late_joiner,
    )
}


@pytest.mark.parametrize(("front", "rule"), ROWS, ids=[f"{f}-{r}" for f, r in ROWS])
async def test_contract(front: str, rule: str) -> None:
    async with rig() as r:
        fe = FRONTS[front](r)
        await fe.setup()
        try:
            await RULES[rule](r, fe)
        finally:
            await asyncio.to_thread(fe.close)


def test_every_rule_of_every_front_end_has_a_row() -> None:
    assert set(RULES) >= {rule for cls in FRONTS.values() for rule in cls.rules}
    assert {"zenoh", "ros2", "fleet"} <= set(FRONTS)


# ---------------------------------------------------------------- replay and calibrate rows

MOTION = {Cmd.VEL, Cmd.RVEL, Cmd.VEL2, Cmd.MOVE, Cmd.ROTATE, Cmd.HEAD, Cmd.DHEAD, Cmd.DCHEAD}


def motion_bytes(robot: fr.FakeRobot, since: float) -> list[tuple[float, Any]]:
    """Every command after `since` that moves the robot or e-stops it (VEL 0 / RVEL 0 do neither)."""
    out = []
    for t, c in list(robot.received_commands):
        if t < since:
            continue
        if c.cmd == Cmd.E_STOP or (c.cmd in MOTION and (c.int_arg or c.cmd in (Cmd.HEAD, Cmd.MOVE, Cmd.ROTATE))):
            out.append((t, c))
    return out


@dataclass
class LiveRos2:
    svc: RobotService
    robot: fr.FakeRobot
    ep: str
    name: str
    node: Ros2Node


@asynccontextmanager
async def live_ros2_service() -> AsyncIterator[LiveRos2]:
    """A service with its Zenoh bridge and ROS 2 node (rmw_zenoh) on one peer session, armed: READY."""
    name = f"ce{free_port()}"
    server = fr.FakeRobotServer(fr.FakeRobot(fr.FakeRobotConfig(seed=4)))
    fr.register(name, server)
    config = load_config(port=f"fake://{name}", robot_id=name, loop={"period_s": 0.1}, ros2={"enabled": True})
    svc = RobotService(config, notifier=SdNotifier({}))
    task = asyncio.create_task(svc.run())
    ep = endpoint()
    session = open_listener(ep)
    try:
        await wait_for(lambda: svc.state is ServiceState.IDLE, timeout=8)
        bridge = ZenohBridge(svc, session, name).start()
        node = Ros2Node(svc, session, config.ros2).start()
        svc.arm()
        await wait_for(lambda: svc.state is ServiceState.READY, timeout=5)
        yield LiveRos2(svc, server.robot, ep, name, node)
        await node.aclose()
        await bridge.aclose()
    finally:
        svc.request_shutdown()
        await asyncio.wait_for(task, timeout=5)
        fr.unregister(name)
        await server.aclose()
        session.close()


def _twist(codec: W.Codec, v: float) -> bytes:
    V = codec.types["geometry_msgs/msg/Vector3"]
    tw = codec.msg("geometry_msgs/msg/Twist", linear=V(x=v, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.0))
    return codec.serialize(tw, "geometry_msgs/msg/Twist")


def _mcap(path: Path, key: str, payload: bytes, encoding: str, n: int = 40) -> Path:
    """A recording of one telemetry sample, then `n` samples (20 Hz) on `key`."""
    tel = ChannelSpec("p3dx/ghost/telemetry", "p3dx_rt.Telemetry", b"{}")
    evil = ChannelSpec(key, "geometry_msgs/msg/Twist", b"", encoding, "ros2msg" if encoding == "cdr" else "jsonschema")
    sink = McapSink(path, [tel, evil])
    sink.write(Sample(10**18, 0, tel.mcap_topic, b'{"robot_id":"ghost","t":0.0,"state":"IDLE"}'))
    for k in range(n):
        sink.write(Sample(10**18 + (k + 1) * 50_000_000, 0, evil.mcap_topic, payload))
    sink.close()
    return path


@pytest.mark.parametrize("attack", ["ros2-cmd_vel", "double-star", "fleet-estop"])
async def test_replay_row_a_recording_never_moves_or_stops_a_live_robot(tmp_path, attack):
    from support.zenoh_service import CLI

    async with live_ros2_service() as live:
        codec = W.Codec(live.node.cfg.distro)
        cmd_vel = next(r.key for r in live.node.resolved if r.ep.type_name == "geometry_msgs/msg/Twist")
        key, payload, enc = {
            "ros2-cmd_vel": (cmd_vel, _twist(codec, 0.3), "cdr"),
            "double-star": ("**", _twist(codec, 0.3), "cdr"),
            "fleet-estop": ("p3dx/*/cmd/estop", b'{"schema_version":1,"source":"x"}', "json"),
        }[attack]
        path = _mcap(tmp_path / "evil.mcap", key, payload, enc)
        t0 = time.monotonic()
        proc = await asyncio.create_subprocess_exec(
            *CLI,
            "replay",
            str(path),
            "--rate",
            "4",
            "--force",
            "--connect",
            live.ep,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        out, err = await asyncio.wait_for(proc.communicate(), timeout=60)
        await asyncio.sleep(0.3)  # SIPs after the attempt: any motion would show on the link by now
        assert proc.returncode == 2, (out, err)
        assert repr(key) in err.decode() and "nothing was published" in err.decode()
        assert motion_bytes(live.robot, t0) == []
        assert live.robot.received_commands, "the link is alive (the service kept talking to the robot)"


# ------------------------------------------------------------------ calibrate rows


@asynccontextmanager
async def tcp_fake(**cfg: Any) -> AsyncIterator[tuple[fr.FakeRobot, str, fr.FakeRobotServer]]:
    """A fake robot served over loopback TCP (what calibrate --port tcp://... opens)."""
    server = fr.FakeRobotServer(fr.FakeRobot(fr.FakeRobotConfig(seed=6, **cfg)))
    host, port = await server.serve_tcp("127.0.0.1", 0)
    try:
        yield server.robot, f"tcp://{host}:{port}", server
    finally:
        await server.aclose()


def _sigint_ignored() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


async def _calibrate(
    *argv: str, stdin: bytes | None = None, sigint_ignored: bool = False
) -> asyncio.subprocess.Process:
    """`sigint_ignored`: started as a shell starts a background job (SIGINT ignored, inherited)."""
    from support.zenoh_service import CLI

    proc = await asyncio.create_subprocess_exec(
        *CLI,
        "calibrate",
        "umbmark",
        *argv,
        stdin=asyncio.subprocess.PIPE,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        preexec_fn=_sigint_ignored if sigint_ignored else None,
    )
    if stdin is not None:
        assert proc.stdin is not None
        proc.stdin.write(stdin)
        await proc.stdin.drain()
    return proc


def _moving(robot: fr.FakeRobot, since: float) -> bool:
    return any(c.cmd == Cmd.VEL and c.int_arg > 0 for t, c in list(robot.received_commands) if t >= since)


def _vel(robot: fr.FakeRobot, since: float) -> list[tuple[float, int]]:
    return [(t, c.int_arg) for t, c in list(robot.received_commands) if t >= since and c.cmd == Cmd.VEL]


def _zero_after(robot: fr.FakeRobot, t: float) -> float | None:
    return next((ts for ts, v in _vel(robot, t) if v == 0), None)


async def _finish(proc: asyncio.subprocess.Process, timeout: float = 20) -> tuple[int, str]:
    try:
        _, err = await asyncio.wait_for(proc.communicate(), timeout=timeout)
    except TimeoutError:
        alive = proc.returncode is None
        proc.kill()
        await proc.wait()
        said = b""
        if proc.stderr is not None:  # a child that inherited the pipe may hold it open: read what is there
            with contextlib.suppress(TimeoutError):
                said = await asyncio.wait_for(proc.stderr.read(), timeout=2)
        where = "calibrate itself" if alive else "a process holding its stderr (the service child)"
        raise AssertionError(
            f"not finished in {timeout} s: {where}; its stderr:\n{said.decode(errors='replace')}"
        ) from None
    return int(proc.returncode or 0), err.decode()


SQUARE = ["--size", "2", "--runs", "1", "--speed", "0.4", "--truth", "operator", "--yes"]


@pytest.mark.parametrize(
    ("sig", "ignored"),
    [(signal.SIGTERM, False), (signal.SIGINT, False), (signal.SIGINT, True)],
    ids=["sigterm", "sigint", "sigint-started-in-background"],
)
async def test_calibrate_row_sigterm_or_sigint_stops_the_robot_through_the_service(sig, ignored):
    """`ignored`: calibrate inherited SIGINT ignored, as from `p3dx-rt calibrate ... &` in a script:
    `kill -INT` must still stop the robot."""
    async with tcp_fake() as (robot, url, _):
        t0 = time.monotonic()
        proc = await _calibrate("--port", url, *SQUARE, stdin=b"\n", sigint_ignored=ignored)
        await wait_for(lambda: _moving(robot, t0), timeout=30)
        t_sig = time.monotonic()
        proc.send_signal(sig)
        rc, err = await _finish(proc)
        assert rc == 1 and "Traceback" not in err, err
        t_zero = _zero_after(robot, t_sig)
        assert t_zero is not None and t_zero - t_sig < 1.5, _vel(robot, t_sig)
        assert not any(v for ts, v in _vel(robot, t_zero + 0.05))  # nothing moves it after the stop


async def test_calibrate_row_sigstop_the_services_dead_man_stops_the_robot():
    async with tcp_fake() as (robot, url, server):
        t0 = time.monotonic()
        proc = await _calibrate("--port", url, *SQUARE, stdin=b"\n")
        try:
            await wait_for(lambda: _moving(robot, t0), timeout=30)
            t_stop = time.monotonic()
            proc.send_signal(signal.SIGSTOP)
            await wait_for(lambda: _zero_after(robot, t_stop) is not None, timeout=3)
            t_zero = _zero_after(robot, t_stop)
            assert t_zero is not None and t_zero - t_stop < 2.0  # setpoint timeout 0.5 s + a tick (+ a loaded machine)
            await asyncio.sleep(0.5)
            assert not any(v for _, v in _vel(robot, t_zero + 0.05))
        finally:
            proc.kill()  # SIGKILL works on a stopped process; its child service sees the pipe close
            await proc.wait()
        # the child service went with it: the port is free for the next client
        from p3dx_rt.drivers.client import ArcosClient

        async def reconnect() -> None:
            while True:
                try:
                    c = ArcosClient(url)
                    await c.connect()
                    await c.disconnect()
                    return
                except Exception:  # noqa: BLE001 - still held by the child: retry
                    await asyncio.sleep(0.2)

        await asyncio.wait_for(reconnect(), timeout=15)
        del server


@pytest.mark.slow
async def test_calibrate_row_a_wall_in_the_way_the_guard_stops_it_before_contact():
    """0.7 m from the box in room_box, a 2 m square: the service's collision guard holds the robot
    and calibrate ends naming the guard; the true pose never reaches the box."""
    async with tcp_fake(map_path="room_box", start=(1800.0, 0.0, 0.0)) as (robot, url, _):
        t0 = time.monotonic()
        proc = await _calibrate("--port", url, *SQUARE, stdin=b"\n")
        rc, err = await _finish(proc, timeout=60)
        assert rc == 1 and "collision guard" in err, err
        assert _moving(robot, t0)
        x, _, _ = robot.true_pose
        assert x < 2.5 - 0.25, robot.true_pose  # body radius short of the box face: no contact
        assert "Traceback" not in err
        assert _vel(robot, t0)[-1][1] == 0  # the service left it at VEL 0


async def test_calibrate_row_no_terminal_without_yes_is_refused_before_anything_moves():
    async with tcp_fake() as (robot, url, _):
        t0 = time.monotonic()
        proc = await _calibrate("--port", url, "--truth", "operator")
        proc.stdin.close()  # type: ignore[union-attr]
        rc, err = await _finish(proc)
        assert rc == 2 and "--yes" in err and "no terminal" in err and "Traceback" not in err, err
        assert not _vel(robot, t0) and not [c for t, c in robot.received_commands if t >= t0]


async def test_calibrate_row_robot_mode_is_a_client_of_the_running_service_and_obeys_its_estop():
    """`--robot ID`: calibrate drives a running service under its own owner name; a Zenoh e-stop
    from another client stops the robot (E_STOP on the wire) and ends calibrate with the reason."""
    from support.zenoh_service import remote, zenoh_service

    async with zenoh_service("calr", lease_s=1.0) as zs:
        robot = zs.robot
        t0 = time.monotonic()
        proc = await _calibrate("--robot", zs.name, "--connect", zs.ep, *SQUARE, stdin=b"\n")
        await wait_for(lambda: _moving(robot, t0), timeout=30)
        owner = (zs.svc.status().get("owner") or {}).get("name", "")
        assert owner.startswith("calibrate-"), zs.svc.status().get("owner")
        t_e = time.monotonic()
        other = remote(zs.ep, zs.name, "operator")
        try:
            await asyncio.to_thread(other.estop, "operator at the wall")
            rc, err = await _finish(proc)
        finally:
            await asyncio.to_thread(other.close)
        assert rc == 1 and "ESTOP" in err and "Traceback" not in err, err
        assert any(c.cmd == Cmd.E_STOP for t, c in list(robot.received_commands) if t >= t_e)
        t_end = _zero_after(robot, t_e)
        assert t_end is not None
        assert not any(v for _, v in _vel(robot, t_end + 0.05))


async def test_calibrate_refuses_apply_with_robot_and_bad_mixes_before_connecting():
    for argv, needle in (
        (["--robot", "r1", "--apply", "--yes"], "--apply needs --port"),
        (["--port", "tcp://127.0.0.1:9", "--connect", "tcp/127.0.0.1:1", "--yes"], "go with --robot"),
        (["--robot", "r1", "--constants", "1,2", "--yes"], "three integers"),
        (["--robot", "r1", "--truth", "fake", "--yes"], "--truth fake needs"),
    ):
        proc = await _calibrate(*argv)
        proc.stdin.close()  # type: ignore[union-attr]
        rc, err = await _finish(proc)
        assert rc == 2 and needle in err and "Traceback" not in err, (argv, err)
