"""Client <-> fake robot over a real pty (os.openpty, pyserial on the slave), as over a serial cable."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys

import pytest
from support import wait_for
from support.robots import drive_and_check

from p3dx_rt.drivers.client import ArcosClient
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer

pytestmark = pytest.mark.timeout(60)


@pytest.mark.slow
async def test_pty_handshake_drive_disconnect_and_reconnect(pty_robot) -> None:
    server, path = pty_robot
    robot = server.robot
    assert path.startswith("/dev/pts/")
    client = ArcosClient(f"serial://{path}")
    async with asyncio.timeout(20):
        await client.connect()
        assert client.transport is not None and client.transport.kind == "serial"
        await drive_and_check(client, robot)
        # the pty survives the client closing it; a second session works and starts at pose 0
        again = ArcosClient(path)
        await again.connect()
        st = await again.wait_for(lambda s: True, 1.0)
        assert abs(st.x) < 0.01 and abs(st.y) < 0.01
        await again.disconnect()
    assert robot.sessions == 2


async def test_pty_client_died_without_close_then_reconnects(pty_robot) -> None:
    server, path = pty_robot
    robot = server.robot
    async with asyncio.timeout(20):
        first = ArcosClient(path)
        await first.connect()
        await first.wait_for(lambda s: True, 1.0)
        first._timer_task.cancel()  # noqa: SLF001 - the process "dies": no CLOSE, port closed
        first.transport.close()  # type: ignore[union-attr]
        await asyncio.sleep(0.3)
        assert robot.streaming  # a serial robot does not notice
        second = ArcosClient(path, close_quiet_s=0.15)
        await second.connect()
        assert second.stats_.handshake_closes >= 1
        assert any("still open" in line for line in second.handshake_log)
        await second.wait_for(lambda s: True, 1.0)
        await second.disconnect()


@pytest.mark.slow
async def test_pty_watchdog_real_time_halts_2s_after_client_goes_silent(pty_robot) -> None:
    server, path = pty_robot
    robot = server.robot
    async with asyncio.timeout(20):
        client = ArcosClient(path)
        await client.connect()
        await client.enable_motors()
        client.set_velocity(200, 0)
        await wait_for(lambda: robot.speeds[0] > 0.15, 1.2)
        client._timer_task.cancel()  # noqa: SLF001 - client alive but silent
        last_rx = robot.received_commands[-1][0]

        def halts() -> list[float]:
            return [t for t, e in robot.events if e == "watchdog:halt"]

        await wait_for(halts, 4.0)
        assert len(halts()) == 1
        # never early; the upper bound only allows for loop scheduling on a shared machine
        assert 2.0 <= halts()[0] - last_rx <= 2.5
        assert robot.watchdog_tripped
        await wait_for(lambda: robot.speeds[0] < 0.02, 1.6)  # halted (by 3.6 s after silence, as before)
        assert robot.watchdog_tripped and len(halts()) == 1
        client.transport.write(b"\xfa\xfb\x03\x00\x00\x00")  # type: ignore[union-attr]  # PULSE: packets are back
        await wait_for(lambda: not robot.watchdog_tripped, 0.3)  # resumes the commanded VEL 200, as ARCOS does
        await wait_for(lambda: robot.speeds[0] > 0.1, 1.0)
        client.transport.close()  # type: ignore[union-attr]


async def test_pty_hostbaud_switch_up_and_fall_back() -> None:
    async with asyncio.timeout(20):
        async with FakeRobotServer(FakeRobot()) as server:
            path = await server.serve_pty()
            client = ArcosClient(path, hostbaud=115200)
            await client.connect()
            assert client.stats_.baud_switch == "switched 9600 -> 115200"
            assert client.transport.baud == 115200 and server.robot.line_baud == 115200  # type: ignore[union-attr]
            n = client.stats_.sips
            await client.wait_for(lambda _, n=n: client.stats_.sips >= n + 3, 2.0)
            await client.disconnect()
            assert server.robot.line_baud == 9600  # CLOSE restores the robot's speed
        async with FakeRobotServer(FakeRobot(FakeRobotConfig(honour_hostbaud=False))) as server:
            path = await server.serve_pty()
            client = ArcosClient(path, hostbaud=115200, baud_check_s=0.5)
            await client.connect()
            assert client.stats_.baud_switch.startswith("fell back to 9600")
            assert client.transport.baud == 9600  # type: ignore[union-attr]
            n = client.stats_.sips
            await client.wait_for(lambda _, n=n: client.stats_.sips >= n + 3, 2.0)
            assert client.connected
            assert server.pty is not None and server.pty.garbled_in > 0  # the PULSE at 115200 was garbage
            await client.disconnect()


def test_cli_pty_prints_path_first_and_exits_on_sigterm() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "p3dx_rt.services.cli", "fake-robot", "--pty", "--seed", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()  # type: ignore[union-attr]
        assert line.endswith("\n")
        path = line.rstrip("\n")
        assert path.startswith("/dev/pts/") and os.path.exists(path)

        async def use() -> None:
            client = ArcosClient(path)
            async with asyncio.timeout(10):
                await client.connect()
                assert client.identity is not None and client.identity.subclass == "p3dx-sh"
                await client.wait_for(lambda s: True, 1.0)
                proc.send_signal(signal.SIGUSR1)  # press the STOP button
                st = await client.wait_for(lambda s: s.estop_pressed, 2.0)
                assert not st.motors_enabled
                await client.disconnect()

        asyncio.run(use())
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert proc.stdout.read() == ""  # type: ignore[union-attr]  # nothing else on stdout
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


async def test_pty_robot_left_at_115200_by_a_dead_client_is_recovered() -> None:
    async with asyncio.timeout(25):
        async with FakeRobotServer(FakeRobot()) as server:
            path = await server.serve_pty()
            first = ArcosClient(path, hostbaud=115200)
            await first.connect()
            assert server.robot.line_baud == 115200
            first._timer_task.cancel()  # noqa: SLF001 - dies without CLOSE, robot stays at 115200
            first.transport.close()  # type: ignore[union-attr]
            await asyncio.sleep(0.2)
            second = ArcosClient(path, step_timeout_s=0.3)  # starts at 9600: hears only garbage
            await second.connect()
            assert any("every HOST baud rate" in line for line in second.handshake_log)
            assert server.robot.line_baud == 9600 and second.transport.baud == 9600  # type: ignore[union-attr]
            await second.wait_for(lambda s: True, 1.0)
            await second.disconnect()
