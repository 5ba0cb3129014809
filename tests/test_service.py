"""RobotService end to end against the fake robot over a real pty (and TCP for link loss)."""

from __future__ import annotations

import asyncio
import json
import math
import socket
import time
from pathlib import Path
from typing import Any

import pytest
from support import NotifyReader, wait_for

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.config import load_config
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer
from p3dx_rt.safety import CommandRejected, ServiceState
from p3dx_rt.services.runtime.robot_service import RobotService, _default_controller
from p3dx_rt.services.runtime.sdnotify import SdNotifier

S = ServiceState

# Circle through the robot's start pose (0, 0) heading +x: centre (0, 1), R = 1 m, 0.25 m/s.
CIRCLE = {"type": "circle", "center_x": 0.0, "center_y": 1.0, "radius": 1.0, "omega": 0.25, "phase": -math.pi / 2}


def cfg(port: str, **kw: Any):
    loop = {"period_s": 0.1, **kw.pop("loop", {})}
    return load_config(port=port, loop=loop, **kw)


class Running:
    """A RobotService task with its teardown."""

    def __init__(self, svc: RobotService) -> None:
        self.svc = svc
        self.task = asyncio.create_task(svc.run())

    async def close(self) -> None:
        self.svc.request_shutdown()
        await asyncio.wait_for(self.task, timeout=3)


@pytest.fixture
async def pty_robot():
    robot = FakeRobot(FakeRobotConfig(seed=1))
    server = FakeRobotServer(robot)
    path = await server.serve_pty()
    yield robot, server, path
    await server.aclose()


async def start(config, **kw) -> Running:
    kw.setdefault("notifier", SdNotifier({}))
    r = Running(RobotService(config, **kw))
    await wait_for(lambda: r.svc.state is S.IDLE or r.task.done(), timeout=8)
    assert r.svc.state is S.IDLE
    return r


def vel_commands(robot: FakeRobot, since: float = -math.inf) -> list[tuple[float, str, int | None]]:
    return [
        (t, c.name if hasattr(c, "name") else str(c.cmd), c.int_arg)
        for t, c in robot.received_commands
        if t >= since and c.cmd in (Cmd.VEL, Cmd.RVEL, Cmd.VEL2)
    ]


class SlowController:
    """The real controller, made deliberately slow; records when each step runs (worker thread)."""

    def __init__(self, config, delay: float) -> None:
        self.inner, self.mapper = _default_controller(config)
        self.delay = delay
        self.entered: list[float] = []
        self.returned: list[float] = []
        self.on_enter: Any = None

    def reset(self) -> None:
        self.inner.reset()

    def step(self, *a: Any) -> Any:
        self.entered.append(time.monotonic())
        if self.on_enter is not None:
            self.on_enter()
        time.sleep(self.delay)
        out = self.inner.step(*a)
        self.returned.append(time.monotonic())
        return out


# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
async def test_connects_arms_and_tracks_a_circle_over_a_pty(pty_robot) -> None:
    robot, _, path = pty_robot
    r = await start(cfg(f"serial://{path}"))
    svc = r.svc
    telemetry: list[dict] = []
    states: list[dict] = []
    odom: list[dict] = []
    svc.add_listener("telemetry", telemetry.append)
    svc.add_listener("state", states.append)
    svc.add_listener("odom", odom.append)
    try:
        assert svc.arm()["state"] == "READY"
        await wait_for(lambda: robot.motors_enabled, timeout=2)
        res = svc.start_trajectory(CIRCLE, owner=None)
        assert res["state"] == "RUNNING" and res["trajectory"] == "circle"
        t0 = time.monotonic()
        errors = []
        while time.monotonic() - t0 < 6.0:
            await asyncio.sleep(0.1)
            tel = telemetry[-1]
            if tel["reference"] is not None:
                x, y, _ = robot.true_pose
                errors.append(math.hypot(x - tel["reference"]["x"], y - tel["reference"]["y"]))
        assert svc.state is S.RUNNING
        # the true pose followed the circle: it went ~1.5 m along the arc and stayed close to it
        x, y, th = robot.true_pose
        assert math.hypot(x, y) > 0.8
        assert abs(math.hypot(x, y - 1.0) - 1.0) < 0.1, (x, y)
        assert max(errors[len(errors) // 2 :]) < 0.15, max(errors)
        assert telemetry[-1]["position_error_m"] < 0.15
        st = svc.status()
        json.dumps(st)
        loop = st["loop"]
        assert loop["ticks"] >= 50 and loop["escalations"] == 0
        for f in ("wake_lateness", "sip_age", "compute", "write", "total"):
            assert loop[f]["n"] > 40 and loop[f]["p99"] is not None, f
        assert loop["sip_age"]["p50"] < 0.02  # phase-locked: the state used is fresh
        assert odom and {"x", "y", "theta", "battery_v"} <= set(odom[-1])
        svc.stop()
        await wait_for(lambda: svc.state is S.READY, timeout=4)
        assert vel_commands(robot)[-1][2] == 0
        assert [s["to"] for s in states][:2] == ["READY", "RUNNING"]
        # the service's writes (ticks + driver keep-alive) never let the firmware watchdog fire
        assert robot.watchdog_trips == 0
    finally:
        await r.close()
    assert svc.state is S.DISCONNECTED


async def test_slow_controller_misses_are_counted_and_escalate_to_a_safe_stop(pty_robot, tmp_path: Path) -> None:
    robot, _, path = pty_robot
    sock_path = str(tmp_path / "notify.sock")
    rx = NotifyReader(sock_path)
    config = cfg(f"serial://{path}")
    slow = SlowController(config, delay=0.0)
    notifier = SdNotifier({"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "400000"})
    msgs = rx.msgs

    r = await start(config, notifier=notifier, controller_factory=lambda c: (slow, slow.mapper))
    svc = r.svc
    events: list[dict] = []
    svc.add_listener("event", events.append)
    try:
        # the reader thread stamps datagrams as they arrive: under load it may lag the service
        await wait_for(lambda: any("READY=1" in m for _, m in msgs), timeout=2)
        ready = [m for _, m in msgs if "READY=1" in m]
        assert "STATUS=IDLE" in ready[0]
        assert svc.connects == 1
        svc.arm()
        svc.start_trajectory(CIRCLE)
        t_run = time.monotonic()
        # every ~0.1 s while healthy
        await wait_for(lambda: len([t for t, m in msgs if m == ["WATCHDOG=1"] and t > t_run]) >= 4, timeout=3)
        assert svc.state is S.RUNNING and svc.stats.escalations == 0
        misses_before = svc.stats.misses
        # now the controller takes 0.25 s per step at T = 0.1 s (error budget 0.05 s)
        slow.delay = 0.25
        t_slow = time.monotonic()
        await wait_for(lambda: svc.state is S.FAULT, timeout=3)
        t_fault = time.monotonic()
        assert svc.stats.misses - misses_before >= 3 and svc.stats.escalations == 1
        assert "deadline escalation" in svc.safety.fault_reason
        assert any(e["kind"] == "deadline_escalation" for e in events)
        assert any(e["kind"] == "deadline_miss" for e in events)
        assert t_fault - t_slow < 0.8
        await asyncio.sleep(0.5)
        # zero velocity on the wire, and the watchdog starved while the loop was unhealthy
        assert vel_commands(robot)[-1][2] == 0
        assert all(arg == 0 for _, _, arg in vel_commands(robot, since=t_fault + 0.05))
        # no WATCHDOG=1 while the ticks were missing their deadlines; healthy (stopped) ticks resume it
        starved = [t for t, m in msgs if m == ["WATCHDOG=1"] and t_slow + 0.15 < t < t_fault]
        assert starved == [], starved
        assert [t for t, m in msgs if m == ["WATCHDOG=1"] and t > t_fault]
        assert "STATUS=FAULT" in [ln for _, m in msgs for ln in m]
        # re-arm after the controller is healthy again
        slow.delay = 0.0
        await wait_for(lambda: svc.safety.fault_cleared and svc.safety.at_rest(), timeout=3)
        svc.arm()
        assert svc.state is S.READY
        t_armed = time.monotonic()
        await wait_for(lambda: [t for t, m in msgs if m == ["WATCHDOG=1"] and t > t_armed], timeout=1)
    finally:
        await r.close()
        await asyncio.sleep(0.1)
        rx.close()
    assert any("STOPPING=1" in m for _, m in msgs)


async def test_watchdog_stops_when_the_event_loop_is_stalled(pty_robot, tmp_path: Path) -> None:
    robot, _, path = pty_robot
    sock_path = str(tmp_path / "n.sock")
    rx = NotifyReader(sock_path)
    r = await start(
        cfg(f"serial://{path}"), notifier=SdNotifier({"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "400000"})
    )
    # marks through the same socket bracket the stall in the reader's arrival order (datagrams
    # on one socket keep their order): a ping sent during the stall lands between them, however
    # late a loaded machine lets the reader stamp what was sent before it
    mark = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        await asyncio.sleep(0.5)
        mark.sendto(b"TEST=stall-begins", sock_path)
        t_block = time.monotonic()
        time.sleep(0.8)  # the whole loop is stuck (a blocking call on it)
        t_unblock = time.monotonic()
        mark.sendto(b"TEST=stall-ends", sock_path)
        await asyncio.sleep(0.6)
    finally:
        mark.close()
        await r.close()
        await asyncio.sleep(0.1)
        rx.close()
    got = [(t, "\n".join(m)) for t, m in rx.msgs]
    order = [m for _, m in got]
    begins, ends = order.index("TEST=stall-begins"), order.index("TEST=stall-ends")
    dogs = [t for t, m in got if m == "WATCHDOG=1"]
    assert any(t < t_block for t in dogs)
    assert "WATCHDOG=1" not in order[begins:ends], order[begins : ends + 1]
    # the stall skipped deadlines (counted as misses); the first tick after it is not "healthy",
    # later healthy ticks feed the watchdog again
    assert r.svc.stats.skipped >= 5
    assert any(t > t_unblock + 0.15 for t in dogs)
    assert any(m.startswith("STOPPING=1") for _, m in got)


async def test_estop_goes_on_the_wire_while_a_tick_is_in_progress_and_reset_rules(pty_robot) -> None:
    robot, _, path = pty_robot
    config = cfg(f"serial://{path}")
    slow = SlowController(config, delay=0.0)
    r = await start(config, controller_factory=lambda c: (slow, slow.mapper))
    svc = r.svc
    loop = asyncio.get_running_loop()
    try:
        svc.arm()
        svc.teleop(0.3, 0.0)
        await asyncio.sleep(0.1)
        svc.stop()
        await wait_for(lambda: svc.state is S.READY, timeout=4)
        svc.arm()
        svc.start_trajectory({"type": "line", "speed": 0.3, "profile": "none"})
        await wait_for(lambda: robot.speeds[0] > 0.15, timeout=3)
        slow.delay = 0.04
        in_tick = asyncio.Event()
        slow.on_enter = lambda: loop.call_soon_threadsafe(in_tick.set)
        await in_tick.wait()
        # a tick is computing on the worker right now: e-stop from the command path
        t_cmd = time.monotonic()
        svc.estop("test")
        slow.on_enter = None
        assert svc.state is S.ESTOP
        await wait_for(lambda: any(c.cmd == Cmd.E_STOP for _, c in robot.received_commands), timeout=1)
        t_wire = next(t for t, c in robot.received_commands if c.cmd == Cmd.E_STOP and t >= t_cmd)
        returned_after = [t for t in slow.returned if t > t_cmd]
        assert t_wire - t_cmd < 0.05
        # the E_STOP bytes reached the robot before the in-progress tick's step returned
        assert not returned_after or t_wire < returned_after[0]
        # reset: refused while the robot still reports motion, allowed at rest, resumes nothing
        with pytest.raises(CommandRejected, match="not at rest"):
            svc.reset()
        assert svc.state is S.ESTOP
        for cmd in (svc.arm, lambda: svc.start_trajectory(CIRCLE), lambda: svc.teleop(0.1, 0.0)):
            with pytest.raises(CommandRejected, match="e-stop latched"):
                cmd()
        # retry until the robot reports rest: every refusal must be "not at rest"
        t_end = time.monotonic() + 4
        while True:
            try:
                t_reset = time.monotonic()
                assert svc.reset()["state"] == "IDLE"
                break
            except CommandRejected as e:
                assert "not at rest" in e.reason
                assert time.monotonic() < t_end
                await asyncio.sleep(0.05)
        assert abs(svc.latest.v) <= 0.01
        await asyncio.sleep(0.5)
        assert svc.state is S.IDLE and svc.status()["trajectory"] is None
        assert all(arg == 0 for _, _, arg in vel_commands(robot, since=t_reset))
        assert robot.standing_still and not robot.motors_enabled
        # a fresh start needs arm + a new trajectory
        with pytest.raises(CommandRejected, match="arm first"):
            svc.start_trajectory(CIRCLE)
        svc.arm()
        assert svc.state is S.READY
    finally:
        await r.close()


async def test_teleop_timeout_writes_zero_without_waiting_for_a_tick(pty_robot) -> None:
    robot, _, path = pty_robot
    r = await start(cfg(f"serial://{path}", loop={"period_s": 1.0}))
    svc = r.svc
    try:
        svc.arm()
        t0 = time.monotonic()
        svc.teleop(0.2, 0.1, owner="op")
        with pytest.raises(CommandRejected, match="owned by"):
            svc.teleop(0.2, 0.1, owner="intruder")
        await wait_for(lambda: svc.state is not S.RUNNING, timeout=2)
        t_stop = time.monotonic()
        assert 0.5 <= t_stop - t0 < 0.7  # teleop_setpoint_s = 0.5, not rounded up to the 1.0 s tick
        assert "teleop setpoint timeout" in svc.safety.stop_latch
        await asyncio.sleep(0.05)
        zero = [t for t, _, a in vel_commands(robot, since=t0 + 0.45) if a == 0]
        assert zero and zero[0] - t0 < 0.7
        await wait_for(lambda: svc.state is S.READY, timeout=4)
        with pytest.raises(CommandRejected, match="re-arm"):
            svc.teleop(0.1, 0.0)
    finally:
        await r.close()


async def test_stale_state_faults_and_needs_rearm(pty_robot) -> None:
    robot, _, path = pty_robot
    r = await start(cfg(f"serial://{path}"))
    svc = r.svc
    try:
        svc.arm()
        svc.teleop(0.1, 0.0)
        robot.faults.sips_paused = True
        t0 = time.monotonic()
        await wait_for(lambda: svc.state is S.FAULT, timeout=2)
        assert time.monotonic() - t0 < 0.5
        assert "stale state" in svc.safety.fault_reason
        await asyncio.sleep(0.05)
        assert vel_commands(robot)[-1][2] == 0
        with pytest.raises(CommandRejected):
            svc.arm()
        robot.faults.sips_paused = False
        await wait_for(lambda: svc.safety.fault_cleared, timeout=2)
        assert svc.state is S.FAULT  # stays stopped until re-armed
        # re-arm only at rest (the robot may still be rolling after the stale-state fault)
        await wait_for(lambda: svc.safety.at_rest(), timeout=4)
        svc.arm()
        assert svc.state is S.READY
    finally:
        await r.close()


@pytest.mark.slow
async def test_link_loss_faults_reconnects_and_stays_stopped_until_rearmed() -> None:
    robot = FakeRobot(FakeRobotConfig(seed=2))
    server = FakeRobotServer(robot)
    host, port = await server.serve_tcp("127.0.0.1", 0)
    config = cfg(f"tcp://{host}:{port}", reconnect={"initial_s": 0.1, "max_s": 0.4})
    r = await start(config)
    svc = r.svc
    states: list[str] = []
    svc.add_listener("state", lambda d: states.append(d["to"]))
    try:
        svc.arm()
        svc.teleop(0.3, 0.0)
        await wait_for(lambda: robot.speeds[0] > 0.05, timeout=2)
        await server.aclose()  # the robot end goes away (socket closed, server gone)
        t_cut = time.monotonic()
        await wait_for(lambda: svc.state in (S.FAULT, S.CONNECTING, S.DISCONNECTED), timeout=1)
        assert time.monotonic() - t_cut < 0.5
        assert "FAULT" in states
        await asyncio.sleep(0.8)  # reconnect attempts fail while the robot is away
        assert svc.connect_failures >= 1 and svc.state is not S.IDLE
        server = FakeRobotServer(robot)
        await server.serve_tcp("127.0.0.1", port)
        t_back = time.monotonic()
        await wait_for(lambda: svc.state is S.IDLE, timeout=3)
        assert time.monotonic() - t_back < 2.0
        assert svc.connects == 2
        await asyncio.sleep(0.5)
        assert svc.state is S.IDLE and not robot.motors_enabled
        assert all(a == 0 for _, _, a in vel_commands(robot, since=t_back))
        with pytest.raises(CommandRejected):
            svc.teleop(0.3, 0.0)
        svc.arm()
        await wait_for(lambda: robot.motors_enabled, timeout=2)
        assert svc.state is S.READY
    finally:
        await r.close()
        await server.aclose()


async def test_default_fake_url_runs_in_process() -> None:
    config = load_config()  # every default: fake://, T = 0.3 s
    assert config.port == "fake://"
    r = await start(config)
    svc = r.svc
    try:
        robot = svc.client.transport.robot  # the in-process fake behind fake://
        svc.arm()
        lease = svc.teleop(0.2, 0.0, owner="kbd")["lease"]
        for _ in range(4):
            await asyncio.sleep(0.2)
            svc.teleop(0.2, 0.0, owner="kbd", lease=lease)
        assert robot.speeds[0] > 0.1
        assert svc.status()["connection"]["identity"]["name"]
        svc.stop()
        await wait_for(lambda: svc.state is S.READY, timeout=4)
        svc.disarm()
        assert svc.state is S.IDLE
        await wait_for(lambda: not robot.motors_enabled, timeout=2)
        assert robot.watchdog_trips == 0
    finally:
        await r.close()


@pytest.mark.slow
async def test_pty_closed_faults_and_reconnects_through_a_stable_name(tmp_path: Path) -> None:
    """Like udev's /dev/p3dx: the service opens a symlink; the pty behind it dies and comes back."""
    robot = FakeRobot(FakeRobotConfig(seed=4))
    server = FakeRobotServer(robot)
    link = tmp_path / "p3dx"
    link.symlink_to(await server.serve_pty())
    r = await start(cfg(f"serial://{link}", reconnect={"initial_s": 0.1, "max_s": 0.3}))
    svc = r.svc
    try:
        svc.arm()
        svc.teleop(0.2, 0.0)
        await wait_for(lambda: robot.speeds[0] > 0.05, timeout=2)
        await server.aclose()  # the pty master closes: the device is gone
        t_cut = time.monotonic()
        await wait_for(lambda: svc.state is not S.RUNNING and svc.connects == 1 and not svc.safety.linked, timeout=2)
        assert time.monotonic() - t_cut < 0.5
        assert "FAULT" in [h["to"] for h in svc.status()["history"]]
        server = FakeRobotServer(robot)
        link.unlink()
        link.symlink_to(await server.serve_pty())
        await wait_for(lambda: svc.state is S.IDLE and svc.connects == 2, timeout=4)
        await asyncio.sleep(0.3)
        assert svc.state is S.IDLE and not robot.motors_enabled
        svc.arm()
        assert svc.state is S.READY
    finally:
        await r.close()
        await server.aclose()


async def test_trajectory_lease_needs_heartbeats(pty_robot) -> None:
    robot, _, path = pty_robot
    r = await start(cfg(f"serial://{path}", loop={"period_s": 0.3}, timeouts={"lease_s": 0.4}))
    svc = r.svc
    try:
        svc.arm()
        lease = svc.start_trajectory({"type": "line", "speed": 0.2}, owner="op")["lease"]
        for _ in range(6):  # alive for 0.9 s: 3 lease periods
            await asyncio.sleep(0.15)
            assert svc.heartbeat("op", lease)["lease"] == "renewed"
        assert svc.state is S.RUNNING
        t_last = time.monotonic()
        await wait_for(lambda: svc.state is not S.RUNNING, timeout=2)
        # stopped within the lease (+ timer slack), not at the next 0.3 s tick boundary
        assert 0.4 <= time.monotonic() - t_last < 0.65
        assert "lease expired" in svc.safety.stop_latch
        await asyncio.sleep(0.05)
        assert vel_commands(robot)[-1][2] == 0
    finally:
        await r.close()
