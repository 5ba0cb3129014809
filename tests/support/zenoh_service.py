"""A robot service on an in-process fake robot with its Zenoh bridge listening on loopback, and the
helpers the Zenoh safety tests share: the `p3dx-rt` command line, client sessions, "when did the
robot get VEL 0".

Used by the dead-man and the safety-under-attack tests, which drive the same service set-up with
real client processes and real sessions.
"""

from __future__ import annotations

import asyncio
import sys
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, contextmanager
from dataclasses import dataclass

import zenoh

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.config import load_config
from p3dx_rt.drivers import fake as fr
from p3dx_rt.safety import ServiceState
from p3dx_rt.services.remote.client import RemoteRobot
from p3dx_rt.services.runtime.robot_service import RobotService
from p3dx_rt.services.runtime.sdnotify import SdNotifier
from p3dx_rt.services.zenoh import config as zc
from p3dx_rt.services.zenoh.bridge import ZenohBridge, attach_zenoh

from . import free_port, wait_for

__all__ = ["CLI", "ZenohService", "zenoh_service", "client_argv", "first_zero_after", "remote", "remotes"]

CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]


@dataclass(frozen=True)
class ZenohService:
    """What a test gets: the service, the fake robot it drives, the bridge's endpoint and robot id."""

    svc: RobotService
    robot: fr.FakeRobot
    ep: str
    name: str
    bridge: ZenohBridge


@asynccontextmanager
async def zenoh_service(prefix: str, *, lease_s: float, seed: int = 5) -> AsyncIterator[ZenohService]:
    """A service at T = 0.1 s with trajectory lease `lease_s`, IDLE, its bridge on a free port.

    The robot id (and the fake robot's registry name) is `prefix` plus a free port number, so that
    two tests never share one.
    """
    name = f"{prefix}{free_port()}"
    server = fr.FakeRobotServer(fr.FakeRobot(fr.FakeRobotConfig(seed=seed)))
    fr.register(name, server)
    config = load_config(port=f"fake://{name}", robot_id=name, loop={"period_s": 0.1}, timeouts={"lease_s": lease_s})
    svc = RobotService(config, notifier=SdNotifier({}))
    task = asyncio.create_task(svc.run())
    await wait_for(lambda: svc.state is ServiceState.IDLE, timeout=8)
    ep = f"tcp/127.0.0.1:{free_port()}"
    bridge = attach_zenoh(svc, zc.service_config([ep]), name)
    yield ZenohService(svc, server.robot, ep, name, bridge)
    await bridge.aclose()
    svc.request_shutdown()
    await asyncio.wait_for(task, timeout=5)
    fr.unregister(name)
    await server.aclose()


def client_argv(ep: str, robot_id: str | None, *args: str) -> list[str]:
    """`p3dx-rt client [--robot ID] --connect EP ARGS...` as an argv for a subprocess."""
    robot = ["--robot", robot_id] if robot_id is not None else []
    return [*CLI, "client", *robot, "--connect", ep, *args]


def first_zero_after(robot: fr.FakeRobot, t: float) -> float | None:
    """Time of the first VEL 0 the fake robot received at or after t (robot clock = time.monotonic)."""
    for ts, c in list(robot.received_commands):
        if ts >= t and c.cmd == Cmd.VEL and c.int_arg == 0:
            return float(ts)
    return None


def remote(ep: str, name: str, owner: str) -> RemoteRobot:
    """A `RemoteRobot` for robot `name` as `owner`, on its own client session to `ep`."""
    return RemoteRobot(zenoh.open(zc.client_config([ep])), name, owner=owner, owns_session=True)


@contextmanager
def remotes(ep: str, name: str, *owners: str) -> Iterator[list[RemoteRobot]]:
    """One `remote` per owner name (a name may repeat: two sessions claiming one owner); all closed
    on the way out, also when a later one fails to open."""
    opened: list[RemoteRobot] = []
    try:
        for owner in owners:
            opened.append(remote(ep, name, owner))
        yield opened
    finally:
        for r in opened:
            r.close()
