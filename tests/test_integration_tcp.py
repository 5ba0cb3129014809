"""Client <-> fake robot over real TCP on 127.0.0.1 (what MobileSim / AMRISim clients use)."""

from __future__ import annotations

import asyncio
import signal
import subprocess
import sys
from itertools import pairwise

import pytest
import support.robots
from support import wait_for
from support.robots import drive_and_check

from p3dx_rt.drivers.client import ArcosClient, ClientState
from p3dx_rt.drivers.errors import ArcosConnectionError, ArcosHandshakeError

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
async def tcp_robot():
    """The loaded P3-DX (not the default p3dx-sh) so the TCP path sees other units and mass."""
    async with support.robots.tcp_robot(subclass="p3dx", mass="12:16:90") as pair:
        yield pair


@pytest.mark.slow
async def test_tcp_handshake_drive_disconnect_and_second_connect(tcp_robot) -> None:
    server, url = tcp_robot
    robot = server.robot
    client = ArcosClient(url)
    async with asyncio.timeout(20):
        await client.connect()
        assert client.units is not None and client.units.dist_conv == 0.485  # p3dx subclass
        await drive_and_check(client, robot)
        await wait_for(lambda: not robot.connected)  # the fake closed the socket after CLOSE and waits
        second = ArcosClient(url)
        await second.connect()
        st = await second.wait_for(lambda s: True, 1.0)
        assert abs(st.x) < 0.01 and not st.motors_enabled  # new session: pose 0, motors off
        await second.disconnect()
    assert robot.sessions == 2


async def test_tcp_second_client_is_refused_while_one_is_connected(tcp_robot) -> None:
    server, url = tcp_robot
    async with asyncio.timeout(10):
        first = ArcosClient(url)
        await first.connect()
        other = ArcosClient(url, step_timeout_s=0.3, max_silent=2)
        with pytest.raises((ArcosConnectionError, ArcosHandshakeError)) as info:
            await other.connect()
        # the fake accepts and closes at once: the client sees the link drop during the handshake
        assert "link lost" in str(info.value) or "silent" in str(info.value)
        assert server.tcp_refused == 1 and first.connected
        await first.disconnect()


async def test_tcp_drop_stops_the_robot_and_waits(tcp_robot) -> None:
    server, url = tcp_robot
    robot = server.robot
    async with asyncio.timeout(10):
        client = ArcosClient(url)
        await client.connect()
        await client.enable_motors()
        client.set_velocity(300, 0)
        await client.wait_for(lambda s: s.v > 0.1, 3.0)
        client._timer_task.cancel()  # noqa: SLF001 - the client process dies: socket dropped, no CLOSE
        client.transport.close()  # type: ignore[union-attr]
        await wait_for(lambda: not robot.connected)
        assert not robot.streaming and not robot.motors_enabled
        await wait_for(lambda: robot.standing_still, 4.0)


async def test_tcp_keepalive_idle_3s_never_trips_the_watchdog(tcp_robot) -> None:
    server, url = tcp_robot
    robot = server.robot
    async with asyncio.timeout(10):
        client = ArcosClient(url)
        await client.connect()
        await client.enable_motors()
        n0 = len(robot.received_commands)
        await asyncio.sleep(3.0)
        times = [t for t, _ in list(robot.received_commands)[n0 - 1 :]]
        gaps = [b - a for a, b in pairwise(times)]
        assert robot.watchdog_trips == 0
        assert len(gaps) >= 6 and max(gaps) < 1.0  # the exact gap is a bench figure
        assert client.stats_.pulses_sent >= 6
        await client.disconnect()


async def test_tcp_edge_cases_lost_echo_junk_and_bad_checksums(tcp_robot) -> None:
    server, url = tcp_robot
    robot = server.robot
    robot.faults.drop_sync_replies = 1
    robot.faults.junk_before_reply = b"\x01\x02\xfa\x00junk"
    robot.faults.corrupt_sip_every = 4
    async with asyncio.timeout(10):
        client = ArcosClient(url, step_timeout_s=0.3)
        await client.connect()
        assert client.handshake_log[0] == "no reply to SYNC0 within 0.3 s"
        await client.wait_for(lambda _: client.stats()["parser"]["bad_checksums"] >= 2 and client.stats_.sips >= 6, 3.0)
        p = client.stats()["parser"]
        assert p["junk_bytes"] >= 8 and p["bad_checksums"] >= 2
        assert client.connected
        await client.disconnect()


async def test_link_loss_when_the_server_goes_away(tcp_robot) -> None:
    server, url = tcp_robot
    async with asyncio.timeout(10):
        client = ArcosClient(url)
        await client.connect()
        await server.aclose()
        await wait_for(lambda: client.state is ClientState.LOST)
    assert "transport closed" in str(client.lost_error) or "no SIP" in str(client.lost_error)


def test_cli_tcp_port_0_prints_url_and_serves() -> None:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "p3dx_rt.services.cli",
            "fake-robot",
            "--listen",
            "tcp://127.0.0.1:0",
            "--mass-schedule",
            "12:16:90",
            "--subclass",
            "p3dx",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        url = proc.stdout.readline().strip()  # type: ignore[union-attr]
        assert url.startswith("tcp://127.0.0.1:")

        async def use() -> None:
            client = ArcosClient(url)
            async with asyncio.timeout(10):
                await client.connect()
                assert client.identity is not None and client.identity.subclass == "p3dx"
                await client.disconnect()

        asyncio.run(use())
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_cli_rejects_bad_arguments() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "p3dx_rt.services.cli", "fake-robot", "--listen", "udp://x:1"],
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert out.returncode == 2 and "tcp://" in out.stderr
    out = subprocess.run(
        [sys.executable, "-m", "p3dx_rt.services.cli", "fake-robot", "--mass-schedule", "heavy"],
        capture_output=True,
        text=True,
        timeout=20,
    )
    assert out.returncode == 2 and "mass schedule" in out.stderr
