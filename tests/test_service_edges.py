"""The service at its edges, over real TCP and ptys: an e-stop at the worst moment, a task that
dies, the robot's own stop flags, infeasible or far trajectories, a tracking error that grows."""

from __future__ import annotations

import asyncio
import math
import time
from pathlib import Path

import pytest
from support import NotifyReader, free_port, service_config, start_service, wait_for

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer
from p3dx_rt.safety import CommandRejected, ServiceState
from p3dx_rt.services.runtime.robot_service import ServiceFailure
from p3dx_rt.services.runtime.sdnotify import SdNotifier

S = ServiceState
FAST_RECONNECT = {"initial_s": 0.05, "max_s": 0.2, "connect_timeout_s": 1.0}


def _estops(robot: FakeRobot) -> int:
    return sum(1 for _, c in robot.received_commands if c.cmd == Cmd.E_STOP)


@pytest.fixture
async def pty_robot():
    robot = FakeRobot(FakeRobotConfig(seed=1))
    server = FakeRobotServer(robot)
    path = await server.serve_pty()
    yield robot, server, path
    await server.aclose()


@pytest.mark.parametrize("moment", ["connecting", "link-loss fault"])
async def test_estop_at_the_worst_moment_latches_and_the_link_comes_back_under_it(tmp_path: Path, moment: str) -> None:
    """Once this wedged the service for good (illegal ESTOP -> CONNECTING, swallowed, no READY=1)."""
    port = free_port()
    notify = NotifyReader(str(tmp_path / "notify.sock"))
    notifier = SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "notify.sock"), "WATCHDOG_USEC": "1000000"})
    robot = FakeRobot(FakeRobotConfig(seed=5))
    server = FakeRobotServer(robot)
    config = service_config(f"tcp://127.0.0.1:{port}", reconnect=FAST_RECONNECT)
    try:
        if moment == "connecting":
            r = await start_service(config, notifier=notifier, until=lambda svc: svc.connect_failures >= 2)
            assert r.svc.state in (S.CONNECTING, S.DISCONNECTED)
        else:
            await server.serve_tcp("127.0.0.1", port)
            r = await start_service(config, notifier=notifier)
            svc = r.svc
            svc.arm()
            lease = svc.teleop(0.2, 0.0, owner="op")["lease"]
            await asyncio.sleep(0.2)
            svc.teleop(0.2, 0.0, owner="op", lease=lease)
            await server.aclose()
            await wait_for(lambda: svc.state is S.FAULT, timeout=3)
            server = FakeRobotServer(robot)
        svc = r.svc
        svc.estop("operator")
        assert svc.state is S.ESTOP and svc.safety.estop_latched
        await asyncio.sleep(0.3)  # the link supervisor keeps trying underneath
        assert not r.task.done() and svc.failure is None
        n_before = _estops(robot)
        await server.serve_tcp("127.0.0.1", port)
        await wait_for(lambda: svc.safety.linked, timeout=5)
        assert svc.state is S.ESTOP  # reconnected, still latched
        await wait_for(lambda: _estops(robot) > n_before, timeout=2)  # E_STOP re-sent on the new link
        await wait_for(lambda: "READY=1" in notify.lines(), timeout=2)
        with pytest.raises(CommandRejected, match="e-stop latched"):
            svc.arm()
        await wait_for(lambda: svc.safety.at_rest(), timeout=5)
        svc.reset()
        assert svc.state is S.IDLE
        await wait_for(lambda: svc.safety.still_now(), timeout=3)
        svc.arm()
        assert svc.state is S.READY
        await r.close()
    finally:
        await server.aclose()
        notify.close()


async def test_a_long_lived_task_that_dies_fails_the_service_loudly(tmp_path: Path, caplog) -> None:
    port = free_port()  # nobody listens: the connection task loops through on_connect_failed
    notify = NotifyReader(str(tmp_path / "n.sock"))
    notifier = SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "n.sock"), "WATCHDOG_USEC": "400000"})
    from p3dx_rt.services.runtime.robot_service import RobotService

    svc = RobotService(service_config(f"tcp://127.0.0.1:{port}", reconnect=FAST_RECONNECT), notifier=notifier)

    def bug(error: str) -> None:
        raise RuntimeError("a bug in the link supervisor")

    svc.safety.on_connect_failed = bug  # type: ignore[method-assign]
    task = asyncio.create_task(svc.run())
    try:
        with pytest.raises(ServiceFailure, match="p3dx-connection ended unexpectedly.*a bug"):
            await asyncio.wait_for(task, timeout=5)
        assert "p3dx-connection" in (svc.failure or "")
        assert any("ended unexpectedly" in r.message for r in caplog.records if r.levelname == "CRITICAL")
        t_fail = time.monotonic()
        await asyncio.sleep(0.5)
        assert not [t for t, m in notify.msgs if m == ["WATCHDOG=1"] and t > t_fail]
    finally:
        notify.close()


async def test_robot_stop_flags_refuse_arm_and_start_and_the_stop_button_latches(pty_robot) -> None:
    robot, _, path = pty_robot
    r = await start_service(service_config(f"serial://{path}"))
    svc = r.svc
    try:
        robot.press_stop_button()
        await wait_for(lambda: svc.latest is not None and svc.latest.estop_pressed, timeout=2)
        with pytest.raises(CommandRejected, match="STOP button"):
            svc.arm()
        robot.release_stop_button()
        await wait_for(lambda: not svc.latest.estop_pressed, timeout=2)
        robot.set_bumpers(front=0x04)
        await wait_for(lambda: svc.latest.bumpers_front == 0x04, timeout=2)
        svc.arm()  # allowed: a robot against a wall must be able to back off
        with pytest.raises(CommandRejected, match="bumper"):
            svc.teleop(0.1, 0.0, owner="op")  # forward, into the contact
        with pytest.raises(CommandRejected, match="bumper"):
            svc.start_trajectory({"type": "line", "speed": 0.2, "length": 0.5}, owner="op")
        robot.set_bumpers()
        await wait_for(lambda: svc.latest.bumpers_front == 0, timeout=2)
        robot.set_bumpers(rear=0x01)
        await wait_for(lambda: svc.latest.bumpers_rear == 0x01, timeout=2)
        n = len(robot.received_commands)
        with pytest.raises(CommandRejected, match="bumper"):
            svc.teleop(-0.2, 0.0, owner="op")  # backwards into the pressed rear bumper
        with pytest.raises(CommandRejected, match="bumper"):
            svc.start_trajectory({"type": "line", "speed": 0.2, "length": 0.5}, owner="op")
        assert svc.state is S.READY
        moved = [
            c
            for _, c in list(robot.received_commands)[n:]
            if c.cmd in (Cmd.VEL, Cmd.RVEL) and c.int_arg not in (0, None)
        ]
        assert moved == []  # not one non-zero set point went out
        robot.set_bumpers()
        await wait_for(lambda: svc.latest.bumpers_rear == 0, timeout=2)
        lease = svc.teleop(0.2, 0.0, owner="op")["lease"]
        await asyncio.sleep(0.3)
        svc.teleop(0.2, 0.0, owner="op", lease=lease)
        robot.press_stop_button()
        await wait_for(lambda: svc.state is not S.RUNNING, timeout=2)
        assert "STOP button" in (svc.safety.stop_latch or "")
        robot.release_stop_button()
    finally:
        await r.close()


@pytest.mark.parametrize(
    "spec,why",
    [
        (
            {"type": "circle", "radius": 2.0, "omega": 1.0, "center_x": 0.0, "center_y": 2.0, "phase": -math.pi / 2}
            | {"profile": "none"},  # a smooth one is slowed to the limits instead
            "speed 2.000 m/s",
        ),
        (
            {"type": "circle", "radius": 1.0, "omega": 0.2, "center_x": 14000.0 / 1.4, "center_y": 0.0},
            "starts .* m from the robot",
        ),
        (
            {"type": "circle", "radius": 0.5, "omega": 3.0, "center_x": 0.0, "center_y": 0.5, "phase": -math.pi / 2}
            | {"profile": "none"},
            "turn rate 171.9 deg/s",
        ),
        ({"type": "line", "speed": 0.3, "length": 1.0, "start_x": 0.45, "start_y": 0.3}, "starts 0.54 m"),
    ],
)
async def test_infeasible_or_far_trajectories_are_refused_with_the_numbers(pty_robot, spec: dict, why: str) -> None:
    robot, _, path = pty_robot
    r = await start_service(service_config(f"serial://{path}"))
    svc = r.svc
    try:
        svc.arm()
        n = len(robot.received_commands)
        with pytest.raises(CommandRejected, match=why):
            svc.start_trajectory(spec, owner="op")
        assert svc.state is S.READY
        assert not [c for _, c in list(robot.received_commands)[n:] if c.cmd == Cmd.VEL and c.int_arg]
    finally:
        await r.close()


async def test_a_growing_tracking_error_latches_a_stop_with_its_reason(pty_robot) -> None:
    robot, _, path = pty_robot
    config = service_config(f"serial://{path}", safety={"tracking_error_m": 0.05, "tracking_hold_s": 0.3})
    r = await start_service(config)
    svc = r.svc
    try:
        svc.arm()
        # starts 0.3 m beside the robot: allowed (< 0.5 m) but 6x the configured tracking bound; the
        # paper's unramped reference (no approach segment from the robot's pose)
        lease = svc.start_trajectory(
            {"type": "line", "speed": 0.1, "length": 2.0, "start_y": 0.3, "profile": "none"}, owner="op"
        )["lease"]
        t_end = time.monotonic() + 3
        while svc.state is S.RUNNING and time.monotonic() < t_end:
            svc.heartbeat("op", lease)
            await asyncio.sleep(0.1)
        assert "tracking error" in (svc.safety.stop_latch or "")
        assert "bound 0.050" in svc.safety.stop_latch
    finally:
        await r.close()


async def test_a_trajectory_built_off_the_loop_starts_the_same(pty_robot) -> None:
    from p3dx_rt.services.runtime.robot_service import prepare_trajectory

    robot, _, path = pty_robot
    r = await start_service(service_config(f"serial://{path}"))
    svc = r.svc
    try:
        pts = [[0.002 * i, 0.0] for i in range(1000)]
        prep = await asyncio.to_thread(
            prepare_trajectory, {"type": "waypoints", "points": pts, "speed": 0.2}, svc.safety.limits
        )
        svc.arm()
        t0 = time.perf_counter()
        res = svc.start_trajectory(prep, owner="op")
        on_loop = time.perf_counter() - t0
        assert res["state"] == "RUNNING" and len(res["lease"]) == 32
        assert on_loop < 0.02, on_loop  # only state + distance checks on the loop (the build took ~0.1 s)
    finally:
        await r.close()


# ----------------------------------------------------------------------------- hot path, rooms


def test_arcos_client_is_a_robot_link() -> None:
    """The service is typed against RobotLink; the real driver must provide every member."""
    from p3dx_rt.drivers.client import ArcosClient
    from p3dx_rt.services.runtime.robot_link import RobotLink

    client = ArcosClient("tcp://127.0.0.1:9")
    assert isinstance(client, RobotLink)
    for name in ("connect", "disconnect", "set_velocity", "estop", "enable"):
        assert callable(getattr(client, name))
    assert client.sip_cycle_s > 0 and client.on_state == [] and client.on_link_lost == []


def test_no_protocol_bytes_built_in_services() -> None:
    """Nothing in services/ encodes ARCOS commands itself (only the driver does)."""
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[1] / "services" / "runtime"
    parts = sorted(root.glob("*.py"))
    assert {p.name for p in parts} >= {"robot_service.py", "ticking.py", "commands.py", "link_supervisor.py"}
    for path in parts:
        text = path.read_text()
        assert "arcos import commands" not in text and "arcos.commands" not in text, path.name
        assert len(text.splitlines()) <= 500, path.name


async def test_odometry_reset_only_at_rest_and_not_while_moving(pty_robot) -> None:
    robot, _, path = pty_robot
    r = await start_service(service_config(f"serial://{path}"))
    svc = r.svc
    try:
        svc.arm()
        lease = svc.teleop(0.2, 0.2, owner="op")["lease"]
        for _ in range(3):
            await asyncio.sleep(0.25)
            svc.teleop(0.2, 0.2, owner="op", lease=lease)
        with pytest.raises(CommandRejected, match="RUNNING"):
            svc.odometry_reset()
        svc.stop()
        await wait_for(lambda: svc.state is S.READY, timeout=5)
        await wait_for(lambda: svc.safety.at_rest(), timeout=5)
        before = svc.latest
        assert before is not None and math.hypot(before.x, before.y) > 0.05  # it did move
        res = svc.odometry_reset()
        assert res["previous_pose"]["x"] == pytest.approx(before.x)
        n0 = svc.latest.seq
        await wait_for(lambda: svc.latest.seq > n0 + 2, timeout=2)
        st = svc.latest
        assert abs(st.x) < 2e-3 and abs(st.y) < 2e-3 and abs(st.theta) < 2e-3  # later SIPs in the new frame
        # and the frame holds while driving: a straight line from here goes along +x (the stop latched: re-arm)
        svc.arm()
        lease = svc.teleop(0.15, 0.0, owner="op")["lease"]
        for _ in range(6):
            await asyncio.sleep(0.15)
            svc.teleop(0.15, 0.0, owner="op", lease=lease)
        st = svc.latest
        assert st.x > 0.05 and abs(st.y) < 0.02, (st.x, st.y)
    finally:
        await r.close()


async def test_a_trajectory_whose_first_segment_the_guard_blocks_is_refused_at_start_naming_the_obstacle(
    tmp_path: Path,
) -> None:
    wall_x = 0.177 + 0.2  # 0.2 m ahead of the front face: inside the clearance and the slow zone
    (tmp_path / "world.txt").write_text(f"line {wall_x * 1000:.0f} -3000 {wall_x * 1000:.0f} 3000\n")
    robot = FakeRobot(FakeRobotConfig(seed=3, map_path=str(tmp_path / "world.txt"), sonar_model="p3dx"))
    server = FakeRobotServer(robot)
    host, port = await server.serve_tcp("127.0.0.1", 0)
    r = await start_service(service_config(f"tcp://{host}:{port}", safety={"collision": {"clearance_m": 0.25}}))
    svc = r.svc
    try:
        svc.arm()
        await wait_for(lambda: svc.collision.readings >= 16, timeout=5)  # a full ring read
        t0 = robot.clock()
        line = {"type": "line", "start_x": 0.0, "start_y": 0.0, "heading": 0.0, "length": 2.0, "speed": 0.3}
        with pytest.raises(CommandRejected, match=r"collision guard blocks the trajectory's first segment \(front"):
            svc.start_trajectory(line, owner="op")
        assert svc.state is S.READY
        assert not [c for t, c in list(robot.received_commands) if t >= t0 and c.cmd == Cmd.VEL and c.int_arg]
        # backwards, away from the wall, the same start is not blocked
        back = {**line, "heading": math.pi, "length": 0.3, "speed": 0.1}
        svc.start_trajectory(back, owner="op")
        assert svc.state is S.RUNNING
    finally:
        await r.close()
        await server.aclose()
