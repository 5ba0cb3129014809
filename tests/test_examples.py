"""examples/ run as a user runs them (their own process, `--connect` to a service on the fake robot)."""

from __future__ import annotations

import asyncio
import csv
import math
import sys
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
import pytest_asyncio
from support import wait_for
from support.zenoh_service import ZenohService, zenoh_service

from p3dx_rt.safety import ServiceState

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
pytestmark = [pytest.mark.asyncio(loop_scope="module"), pytest.mark.slow]


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def zs() -> AsyncIterator[ZenohService]:
    async with zenoh_service("ex", lease_s=0.6) as s:
        yield s


async def run(zs: ZenohService, script: str, *args: str, timeout: float = 60) -> tuple[int, str, str]:
    await wait_for(lambda: zs.svc.state in (ServiceState.IDLE, ServiceState.READY), timeout=10)
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        str(EXAMPLES / script),
        "--robot",
        zs.name,
        "--connect",
        zs.ep,
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    out, err = await asyncio.wait_for(proc.communicate(), timeout)
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


async def test_waypoint_follower_drives_the_file(zs: ZenohService) -> None:
    x0, y0, th0 = zs.robot.true_pose
    rc, out, err = await run(zs, "waypoint_follower.py", str(EXAMPLES / "corner.json"))
    assert rc == 0, out + err
    assert "finished: trajectory finished" in out and "position error rms" in out, out
    # it ended at the file's last point, in the frame of the start pose: (1.0, 0.3) ahead-left
    x, y, _ = zs.robot.true_pose
    gx = x0 + 1.0 * math.cos(th0) - 0.3 * math.sin(th0)
    gy = y0 + 1.0 * math.sin(th0) + 0.3 * math.cos(th0)
    assert math.hypot(x - gx, y - gy) < 0.1, ((x, y), (gx, gy))


async def test_telemetry_logger_writes_csv(zs: ZenohService, tmp_path: Path) -> None:
    out_csv = tmp_path / "t.csv"
    rc, out, err = await run(zs, "telemetry_logger.py", "--samples", "15", str(out_csv))
    assert rc == 0, out + err
    rows = list(csv.DictReader(out_csv.open()))
    assert len(rows) == 15 and "15 samples written" in out
    seqs = [int(r["seq"]) for r in rows]
    assert seqs == sorted(seqs) and all(r["state"] for r in rows)


async def test_teleop_script_moves_the_robot_and_leaves_it_stopped(zs: ZenohService) -> None:
    x0, y0, _ = zs.robot.true_pose
    rc, out, err = await run(zs, "teleop.py", "--speed", "0.2", "--leg", "1.0")
    assert rc == 0, out + err
    assert "forward for 1.0 s" in out and "moved from" in out
    await wait_for(lambda: zs.robot.standing_still, timeout=5)
    assert zs.svc.state is not ServiceState.RUNNING
    x, y, _ = zs.robot.true_pose
    assert math.hypot(x - x0, y - y0) > 0.02  # forward, turn, back: it went somewhere and came back near
