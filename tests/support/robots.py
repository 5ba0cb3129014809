"""Fake robots behind real transports: a pty (as a serial cable) and TCP on 127.0.0.1."""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator
from typing import Any

import pytest

from p3dx_rt.drivers.client import ClientState
from p3dx_rt.drivers.fake import Conn, FakeRobot, FakeRobotConfig, FakeRobotServer

__all__ = ["pty_robot", "tcp_robot", "drive_and_check"]


@contextlib.asynccontextmanager
async def pty_robot(**config: Any) -> AsyncIterator[tuple[Any, str]]:
    """A `FakeRobotServer` on a fresh pty; yields (server, slave path) and closes it after."""
    server = FakeRobotServer(FakeRobot(FakeRobotConfig(**config)))
    try:
        yield server, await server.serve_pty()
    finally:
        await server.aclose()


@contextlib.asynccontextmanager
async def tcp_robot(**config: Any) -> AsyncIterator[tuple[Any, str]]:
    """A `FakeRobotServer` listening on 127.0.0.1:<free port>; yields (server, tcp:// URL)."""
    server = FakeRobotServer(FakeRobot(FakeRobotConfig(**config)))
    try:
        host, port = await server.serve_tcp("127.0.0.1", 0)
        yield server, f"tcp://{host}:{port}"
    finally:
        await server.aclose()


async def drive_and_check(client: Any, robot: Any) -> dict[str, float]:
    """Handshake done: enable, drive straight, turn, stop, disconnect; the same over pty and TCP."""
    assert client.identity is not None and client.identity.subclass == robot.config.subclass
    assert robot.streaming and not robot.motors_enabled
    await client.enable_motors(True)
    assert robot.motors_enabled
    start = await client.wait_for(lambda s: True, 1.0)
    n0 = client.stats_.sips
    t0 = asyncio.get_running_loop().time()
    client.set_velocity(300, 0)
    await asyncio.sleep(1.6)  # the 1 s ramp to 300 mm/s, then cruising
    st = client.latest
    assert st is not None
    dt = st.t - start.t
    expected = 0.3 * dt - 0.3**2 / (2 * 0.3)  # v t minus what the 300 mm/s^2 ramp costs
    dist = math.hypot(st.x - start.x, st.y - start.y)
    assert abs(dist - expected) < 0.08, (dist, expected)
    assert abs(st.y - start.y) < 0.02
    assert st.v == pytest.approx(0.3, abs=0.01)
    assert abs(st.x - robot.pose[0]) < 0.04  # the client's odometry is the robot's
    client.set_velocity(0, 25)
    await asyncio.sleep(1.0)  # the ramp to 25 deg/s: about 22 deg
    st2 = client.latest
    assert st2.theta > st.theta + math.radians(10)  # + RVEL = counter-clockwise
    elapsed = asyncio.get_running_loop().time() - t0
    rate = (client.stats_.sips - n0) / elapsed
    assert 7 <= rate <= 13, rate
    assert robot.watchdog_trips == 0
    await client.disconnect()
    assert client.state is ClientState.CLOSED
    for _ in range(50):  # the fake reads the last bytes on its own time
        if robot.conn is Conn.WAIT:
            break
        await asyncio.sleep(0.02)
    assert robot.command_names()[-4:] == ["VEL", "RVEL", "ENABLE", "CLOSE"]
    assert robot.conn is Conn.WAIT and not robot.motors_enabled
    for _ in range(40):  # decelerating to a standstill after CLOSE
        if robot.standing_still:
            break
        await asyncio.sleep(0.1)
    assert robot.standing_still
    return {"sip_rate_hz": rate}
