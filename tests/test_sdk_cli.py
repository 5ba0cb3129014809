"""`p3dx-rt client` on the SDK, as an operator sees it (real client processes, real Zenoh on loopback):
every stop says why, the guard's hold is printed at once and while it lasts, text `status` shows the
guard, `watch` shows a dead service as GONE within the bound, replies read as sentences."""

from __future__ import annotations

import asyncio
import json
import sys
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import pytest
import zenoh
from support import free_port, wait_for
from support.zenoh_service import ZenohService, client_argv

from p3dx_rt import schemas as S
from p3dx_rt.config import load_config
from p3dx_rt.drivers import fake as fr
from p3dx_rt.safety import ServiceState
from p3dx_rt.services.runtime.robot_service import RobotService
from p3dx_rt.services.runtime.sdnotify import SdNotifier
from p3dx_rt.services.zenoh import config as zc
from p3dx_rt.services.zenoh.bridge import attach_zenoh

pytestmark = pytest.mark.slow


@asynccontextmanager
async def service(prefix: str, **overrides: Any) -> AsyncIterator[ZenohService]:
    """A service at T = 0.1 s on an in-process fake (ideal sonar), its bridge on a free port."""
    name = f"{prefix}{free_port()}"
    server = fr.FakeRobotServer(fr.FakeRobot(fr.FakeRobotConfig(seed=3, sonar_model="ideal")))
    fr.register(name, server)
    config = load_config(port=f"fake://{name}", robot_id=name, loop={"period_s": 0.1}, **overrides)
    svc = RobotService(config, notifier=SdNotifier({}))
    task = asyncio.create_task(svc.run())
    await wait_for(lambda: svc.state is ServiceState.IDLE, timeout=8)
    ep = f"tcp/127.0.0.1:{free_port()}"
    bridge = attach_zenoh(svc, zc.service_config([ep]), name)
    try:
        yield ZenohService(svc, server.robot, ep, name, bridge)
    finally:
        await bridge.aclose()
        svc.request_shutdown()
        await asyncio.wait_for(task, timeout=5)
        fr.unregister(name)
        await server.aclose()


async def cli(zs: ZenohService, *args: str, timeout: float = 30) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        *client_argv(zs.ep, zs.name, *args), stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    out, err = await asyncio.wait_for(proc.communicate(), timeout)
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


class Lines:
    """A client process whose stdout and stderr lines arrive, stamped, as the test runs."""

    def __init__(self, proc: asyncio.subprocess.Process) -> None:
        self.proc = proc
        self.lines: list[tuple[float, str, str]] = []
        self._tasks = [
            asyncio.create_task(self._read(proc.stdout, "out")),
            asyncio.create_task(self._read(proc.stderr, "err")),
        ]

    async def _read(self, stream: Any, name: str) -> None:
        while line := await stream.readline():
            self.lines.append((time.monotonic(), name, line.decode().rstrip()))

    def find(self, needle: str) -> list[tuple[float, str, str]]:
        return [ln for ln in self.lines if needle in ln[2]]

    async def wait(self, timeout: float = 20) -> int:
        rc = await asyncio.wait_for(self.proc.wait(), timeout)
        await asyncio.gather(*self._tasks)
        return rc

    def text(self) -> str:
        return "\n".join(f"{n}: {t}" for _, n, t in self.lines)


async def start(zs: ZenohService, *args: str) -> Lines:
    proc = await asyncio.create_subprocess_exec(
        *client_argv(zs.ep, zs.name, *args), stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    return Lines(proc)


async def test_vel_into_a_box_says_the_guard_holds_it_at_once_and_while_it_lasts() -> None:
    async with service("vguard") as zs:
        x, y, _ = zs.robot.true_pose
        zs.robot.world.set_box("b", 1e3 * x + 500, 1e3 * y - 300, 1e3 * x + 900, 1e3 * y + 300)
        vel = await start(zs, "vel", "--v", "0.3", "--duration", "6")
        await wait_for(lambda: vel.find("vel: collision guard holds the robot"), timeout=10)
        t_held = vel.find("vel: collision guard holds the robot")[0][0]
        # while held, text status shows the guard's hold (not just READY/RUNNING)
        rc, out, err = await cli(zs, "status")
        assert rc == 0 and "guard     HOLDING: obstacle ahead" in out, out + err
        rc = await vel.wait()
        text = vel.text()
        held_lines = [ln for ln in vel.find("HELD: collision guard holds the robot") if ln[0] > t_held]
        assert len(held_lines) >= 2, text  # it keeps saying so on every progress line
        assert not [ln for ln in vel.lines if ln[0] > t_held + 1.0 and "RUNNING" in ln[2]], text
        assert "ahead" in held_lines[-1][2] and "nearest echo" in held_lines[-1][2], text
        assert rc == 0, text
        # the robot stopped short of the box
        assert zs.robot.true_pose[0] < x + 0.5 - 0.17


async def test_a_line_into_a_box_is_refused_naming_the_obstacle() -> None:
    """The guard blocks the path from the start: the start is refused naming the guard and the obstacle
    (not accepted and ended later by a tracking error), and nothing moved."""
    async with service("vline") as zs:
        x, y, _ = zs.robot.true_pose
        zs.robot.world.set_box("b", 1e3 * x + 450, 1e3 * y - 300, 1e3 * x + 900, 1e3 * y + 300)
        rc, out, err = await cli(zs, "line", "--length", "1.5", "--speed", "0.3")
        assert rc == 1, out + err
        assert "collision guard blocks the trajectory's first segment" in out + err, out + err
        assert "obstacle" in out + err and "sonar" in out + err, out + err
        assert zs.svc.state is ServiceState.READY


async def test_a_circle_stopped_by_a_fleet_estop_names_it() -> None:
    async with service("vfleet") as zs:
        circle = await start(zs, "--owner", "alice", "circle", "--radius", "0.5")
        await wait_for(lambda: circle.find("circle started"), timeout=15)
        rc, out, err = await cli(zs, "--owner", "bob", "fleet-estop", "--bound", "2")
        assert rc == 0 and "1 of 1 robot(s) confirmed" in out, out + err
        assert await circle.wait() == 4
        line = circle.find("stopped by an e-stop")
        assert line and "fleet e-stop by bob" in line[0][2], circle.text()
        assert "unknown command" not in circle.text()


async def test_vel_stopped_by_an_estop_says_so_at_once() -> None:
    async with service("vestop") as zs:
        vel = await start(zs, "--owner", "alice", "vel", "--v", "0.1", "--duration", "20")
        await wait_for(lambda: zs.svc.state is ServiceState.RUNNING, timeout=15)
        rc, out, err = await cli(zs, "--owner", "bob", "estop", "--source", "bob-panel")
        assert rc == 0, out + err
        t_estop = time.monotonic()
        assert await vel.wait() == 4, vel.text()
        line = vel.find("stopped by an e-stop from")
        assert line and "bob-panel" in line[0][2] and line[0][0] - t_estop < 1.5, vel.text()


def test_the_dashboard_shows_gone_and_a_disabled_guard() -> None:
    from rich.console import Console

    from p3dx_rt.services.remote.watch import _dashboard, _Latest

    latest = _Latest()
    latest.telemetry = {
        "r1": S.Telemetry(robot_id="r1", t=1.0, state="RUNNING", guard=S.GuardSample(enabled=True)),
        "r2": S.Telemetry(robot_id="r2", t=1.0, state="READY"),
    }
    latest.state = {"r1": "RUNNING", "r2": "READY"}
    latest.gone["r1"] = "robot service 'r1' is gone (its liveliness token vanished)"
    latest.guard_off.add("r2")
    console = Console(record=True, width=200)
    console.print(_dashboard(latest, time.monotonic()))
    text = console.export_text()
    assert "GONE" in text and "RUNNING" not in text and "is gone" in text
    assert "OFF (disabled)" in text
    # a parsed sample's fields, as the service sent them (nothing recomputed on this side)
    latest.telemetry["r3"] = S.Telemetry(
        robot_id="r3",
        t=2.0,
        state="RUNNING",
        pose=S.Pose(x=1.0, y=-0.5, theta=0.0),
        position_error_m=0.0123,
        heading_error_rad=0.01,
        loop=S.LoopStats(lateness_ms=0.4, misses=2),
        guard=S.GuardSample(enabled=True, limited=True, v_max_fwd=0.0, reason_fwd="obstacle"),
    )
    latest.state["r3"] = "RUNNING"
    console = Console(record=True, width=200)
    console.print(_dashboard(latest, time.monotonic()))
    text = console.export_text()
    assert "12.3 mm" in text and "+0.57°" in text and "0.00 (obstacle)" in text and "+1.000, -0.500" in text


async def test_fleet_estop_not_delivered_says_the_acl_is_the_likely_reason() -> None:
    """A robot is alive (its token) but never latches the e-stop: as when the ACL drops the put."""
    async with service("vacl") as zs:
        ghost = f"ghost{free_port()}"
        sess = zenoh.open(zc.client_config([zs.ep]))
        try:
            token = sess.liveliness().declare_token(f"p3dx/{ghost}/alive")
            rc, out, err = await cli(zs, "fleet-estop", "--bound", "0.5")
            token.undeclare()
        finally:
            sess.close()
        assert rc == 1, out + err
        assert f"{ghost}" in out and "NOT CONFIRMED" in out
        assert f"NOT delivered to {ghost}" in err and "access rules (ACL)" in err, err
        assert zs.svc.state is ServiceState.ESTOP  # the real robot got it


async def test_watch_plain_shows_a_dead_service_gone_and_exits_3() -> None:
    async with service("vwatch") as zs:
        watch = await start(zs, "watch", "--plain", "--every", "0.5")
        await wait_for(lambda: watch.find(f"{zs.name}: t="), timeout=15)
        t_gone = time.monotonic()
        await zs.bridge.aclose()  # token, telemetry and answers go at once, as when the process dies
        assert await watch.wait(10) == 3, watch.text()
        gone = watch.find("GONE")
        assert gone and gone[0][0] - t_gone < 2.5, watch.text()
        # nothing fresh-looking after it said so
        assert not [ln for ln in watch.lines if ln[0] > gone[0][0] and " t=" in ln[2]], watch.text()


async def test_status_and_watch_show_a_disabled_guard() -> None:
    async with service("voff", safety={"collision": {"enabled": False}}) as zs:
        rc, out, err = await cli(zs, "status")
        assert rc == 0 and "guard     OFF (disabled in the config" in out, out + err
        rc, out, err = await cli(zs, "watch", "--plain", "--every", "0.3", "--duration", "1.2")
        assert rc == 0 and "guard=OFF" in out, out + err


async def test_replies_read_as_sentences_json_only_with_the_flag() -> None:
    async with service("vjson") as zs:
        rc, out, err = await cli(zs, "arm")
        assert rc == 0 and out.strip() == "arm: ok, state READY", out + err
        rc, out, err = await cli(zs, "disarm", "--json")
        assert rc == 0 and json.loads(out)["state"] == "IDLE", out + err
        rc, out, err = await cli(zs, "reset")
        assert rc == 1 and out == "" and err.startswith("reset refused: "), out + err


async def test_an_invalid_trajectory_is_refused_before_sending() -> None:
    async with service("vbad") as zs:
        rc, out, err = await cli(zs, "start", '{"type": "circle", "radius": -1}')
        assert rc == 2 and "invalid trajectory, nothing sent" in err and "radius" in err, out + err
        assert "Traceback" not in err and zs.svc.state is ServiceState.IDLE


def test_fleet_estop_help_and_exit_codes_unchanged() -> None:
    import subprocess

    out = subprocess.run(
        [sys.executable, "-m", "p3dx_rt.services.cli", "client", "--help"], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0 and "exit codes:" in out.stdout and "130" in out.stdout


async def test_a_dry_run_prints_the_plan_and_moves_nothing() -> None:
    """`--dry-run` plans from the robot's pose inside the service's limits (segments, duration, the
    limits that bind) and sends nothing: no ENABLE, no motion command, the robot stays IDLE."""
    from p3dx_rt.arcos.commands import Cmd

    async with service("vdry") as zs:
        n0 = len(zs.robot.received_commands)
        rc, out, err = await cli(zs, "waypoints", "--absolute", "--dry-run", str(_behind(zs)))
        assert rc == 0, out + err
        assert "nothing was sent" in out and "s" in out, out
        assert "turn" in out.lower() or "rotate" in out.lower(), out  # a path behind the robot: it turns first
        moved = [c for _, c in list(zs.robot.received_commands)[n0:] if c.cmd in (Cmd.VEL, Cmd.RVEL, Cmd.ENABLE)]
        assert [c for c in moved if c.int_arg != 0] == [], moved
        assert zs.svc.state is ServiceState.IDLE


def _behind(zs: ZenohService) -> Any:
    import tempfile
    from pathlib import Path

    x, y, _ = zs.robot.true_pose
    f = Path(tempfile.mkdtemp()) / "behind.json"
    f.write_text(json.dumps([[x - 0.8, y], [x - 0.8, y + 0.8]]))
    return f
