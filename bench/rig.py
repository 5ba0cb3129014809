"""The Zenoh benches' rig: a fake robot on a pty in this process, `p3dx-rt run` as its own process
with a loopback Zenoh config, and "how long until the robot received X" read off the fake robot's
own receive stamps (CLOCK_MONOTONIC, the same clock as this process)."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from p3dx_rt.drivers import fake as fr

__all__ = [
    "CLI",
    "ms",
    "write_toml",
    "peer_json5",
    "pty_robot",
    "start_service",
    "wait_for",
    "first_after",
    "latency_after",
]

CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]


def ms(x: float) -> float:
    """Seconds -> milliseconds, rounded to the microsecond (the results files' resolution)."""
    return round(x * 1000.0, 3)


def write_toml(path: Path, period: float) -> Path:
    """A service config file with the loop period `period`."""
    path.write_text(f"[loop]\nperiod_s = {period}\n")
    return path


def peer_json5(path: Path, endpoint: str, *, timestamping: bool = False) -> Path:
    """A Zenoh peer config listening on `endpoint` only: no multicast scouting, no gossip."""
    conf: dict[str, Any] = {"mode": "peer", "listen": {"endpoints": [endpoint]}}
    if timestamping:
        conf["timestamping"] = {"enabled": True}
    conf["scouting"] = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    path.write_text(json.dumps(conf))
    return path


async def pty_robot(seed: int) -> tuple[fr.FakeRobotServer, str]:
    """A fake robot served on a fresh pty in this process; (server, the pty's path)."""
    server = fr.FakeRobotServer(fr.FakeRobot(fr.FakeRobotConfig(seed=seed)))
    return server, await server.serve_pty()


def start_service(port: str, robot_id: str, config: Path, *extra: str) -> subprocess.Popen[bytes]:
    """`p3dx-rt run --port PORT --robot-id ID --config CONFIG EXTRA...`, output discarded."""
    return subprocess.Popen(
        [*CLI, "run", "--port", port, "--robot-id", robot_id, "--config", str(config), *extra],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


async def wait_for(pred: Callable[[], object], timeout: float, step: float = 0.0005) -> bool:
    """Poll `pred` until true (True) or `timeout` s have passed (False)."""
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            return False
        await asyncio.sleep(step)
    return True


def first_after(robot: fr.FakeRobot, t: float, code: int, arg: Any = None) -> float | None:
    """When the fake robot received the first command `code` (with int argument `arg`) at or after t."""
    for ts, c in list(robot.received_commands):
        if ts >= t and c.cmd == code and (arg is None or c.int_arg == arg):
            return float(ts)
    return None


async def latency_after(
    robot: fr.FakeRobot, t: float, code: int, arg: Any = None, timeout: float = 2.0
) -> float | None:
    """Seconds from t to the first `code` (`arg`) the robot received; None if none within `timeout`."""
    if await wait_for(lambda: first_after(robot, t, code, arg) is not None, timeout):
        ts = first_after(robot, t, code, arg)
        assert ts is not None
        return ts - t
    return None
