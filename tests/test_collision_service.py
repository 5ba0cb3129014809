"""The collision guard with the service in the loop: fake robot in a map, real ARCOS bytes.

The fastest drive at a wall runs in real time over TCP (the latency between a SIP's echoes and the
next command is real there); the other cases run the same service and fake on simulated time
(`support.virtual`), where a 10 s drive takes a fraction of a second and ends the same way each run.

Each case drives the robot (teleop, as an operator would) at something and measures the *true*
clearance between the fake's footprint and the map's walls, which the service never sees: the
guard must stop the robot at >= 0.8 x the configured clearance with no bumper contact.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest
from support import wait_for
from support.virtual import now, run_virtual, virtual_service

from p3dx_rt.arcos import commands as C
from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.config import load_config
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer
from p3dx_rt.geometry import rectangle_clearance
from p3dx_rt.safety import CommandRejected, ServiceState
from p3dx_rt.services.runtime.robot_service import RobotService
from p3dx_rt.services.runtime.sdnotify import SdNotifier

pytestmark = pytest.mark.timeout(60)
S = ServiceState
Seg = tuple[float, float, float, float]  # m, map frame

CLEARANCE = 0.25
BODY_FRONT, BODY_REAR, BODY_HALF_W = 0.177, 0.268, 0.1965


# ------------------------------------------------------------------ world helpers
def write_map(path: Path, segs: list[Seg]) -> str:
    path.write_text(
        "".join(f"line {x1 * 1000:.0f} {y1 * 1000:.0f} {x2 * 1000:.0f} {y2 * 1000:.0f}\n" for x1, y1, x2, y2 in segs)
    )
    return str(path)


def clearance(pose: tuple[float, float, float], segs: list[Seg]) -> float:
    """True distance between the body rectangle and the nearest wall (0 when touching, through or inside)."""
    return rectangle_clearance(pose, segs, BODY_FRONT, BODY_REAR, BODY_HALF_W)


# ------------------------------------------------------------------ the loop
def cfg(port: str, **collision: Any):
    return load_config(port=port, loop={"period_s": 0.1}, safety={"collision": {"clearance_m": CLEARANCE, **collision}})


class Rig:
    """Fake robot (TCP) + service task + the truth recorder."""

    def __init__(
        self,
        robot: FakeRobot,
        server: FakeRobotServer,
        svc: RobotService,
        task: asyncio.Task[None] | None,
        segs: list[Seg],
    ) -> None:
        self.robot, self.server, self.svc, self.task, self.segs = robot, server, svc, task, segs
        self.min_clearance = math.inf
        self.max_speed = 0.0
        self.bumped = False
        self.telemetry: list[dict[str, Any]] = []
        svc.add_listener("telemetry", self.telemetry.append)

    def sample(self) -> None:
        r = self.robot
        self.min_clearance = min(self.min_clearance, clearance(r.true_pose, self.segs))
        self.max_speed = max(self.max_speed, abs(r.speeds[0]))
        self.bumped |= any(r.bumpers) or bool(r.contact)

    async def drive(self, v: float, omega: float = 0.0, *, until_s: float, stop_when_still: bool = True) -> float:
        """Teleop (v, omega) at 10 Hz for at most `until_s`; ends early once the robot stood still
        for 0.5 s after moving. Returns the time driven."""
        t0 = now()
        moved = False
        still_since = None
        next_cmd = t0
        while now() - t0 < until_s:
            t = now()
            if t >= next_cmd and self.svc.state in (S.READY, S.RUNNING):
                try:
                    self.svc.teleop(v, omega)
                except CommandRejected:
                    break
                next_cmd = t + 0.1
            self.sample()
            speed = abs(self.robot.speeds[0])
            moved |= speed > 0.03
            if moved and speed < 0.005:
                still_since = still_since or t
                if stop_when_still and t - still_since > 0.5:
                    break
            else:
                still_since = None
            await asyncio.sleep(0.02)
        return now() - t0

    async def close(self) -> None:
        if self.task is None:  # virtual_service shuts its own service down
            return
        self.svc.request_shutdown()
        await asyncio.wait_for(self.task, timeout=3)
        await self.server.aclose()


def _robot_config(tmp_path: Path, segs: list[Seg]) -> FakeRobotConfig:
    # the real ring's traits: +-15 deg cones, 4-6 readings per SIP in ARCOS's firing order
    far = [(30.0, -1.0, 30.0, 1.0)]  # an open floor: a map needs at least one wall, this one out of range
    return FakeRobotConfig(seed=3, map_path=write_map(tmp_path / "world.txt", segs or far), sonar_model="p3dx")


def on_virtual_time(tmp_path: Path, segs: list[Seg], case: Callable[[Rig], Awaitable[None]], **collision: Any) -> None:
    """Run `case` on a rig whose service and fake robot live on simulated time."""

    async def main() -> None:
        safety = {"collision": {"clearance_m": CLEARANCE, **collision}}
        async with virtual_service(_robot_config(tmp_path, segs), safety=safety) as (svc, robot, server):
            svc.arm()
            await asyncio.sleep(0.5)  # motors on, a full sonar ring read
            await case(Rig(robot, server, svc, None, segs))

    run_virtual(main)


async def rig(tmp_path: Path, segs: list[Seg], **collision: Any) -> Rig:
    """Real time: the fake robot on TCP, the service as a task of the test's loop."""
    robot = FakeRobot(_robot_config(tmp_path, segs))
    server = FakeRobotServer(robot)
    host, port = await server.serve_tcp("127.0.0.1", 0)
    svc = RobotService(cfg(f"tcp://{host}:{port}", **collision), notifier=SdNotifier({}))
    task = asyncio.create_task(svc.run())
    await wait_for(lambda: svc.state is S.IDLE or task.done(), timeout=8)
    assert svc.state is S.IDLE, "service did not connect"
    svc.arm()
    await asyncio.sleep(0.5)  # motors on, a full sonar ring read
    return Rig(robot, server, svc, task, segs)


def wall_ahead(distance: float, angle_deg: float = 90.0, length: float = 6.0) -> list[Seg]:
    """A wall `distance` ahead of the front face along the heading (+x), `angle_deg` to the heading."""
    a = math.radians(angle_deg)
    cx = BODY_FRONT + distance
    ux, uy = math.cos(a), math.sin(a)
    return [(cx - ux * length / 2, -uy * length / 2, cx + ux * length / 2, uy * length / 2)]


# ------------------------------------------------------------------ cases
async def _real_time(tmp_path: Path, segs: list[Seg], case: Callable[[Rig], Awaitable[None]]) -> None:
    r = await rig(tmp_path, segs)
    try:
        await case(r)
    finally:
        await r.close()


@pytest.mark.parametrize(
    ("speed", "start_gap", "real_time"),
    [(0.2, 0.9, False), (0.5, 1.6, False), pytest.param(0.75, 2.6, True, marks=pytest.mark.slow)],
)
def test_straight_at_a_wall_stops_before_the_clearance(
    tmp_path: Path, speed: float, start_gap: float, real_time: bool
) -> None:
    """The fastest approach (the longest stop) in real time over TCP, the slower ones on simulated time."""
    segs = wall_ahead(start_gap)

    async def case(r: Rig) -> None:
        await r.drive(speed, until_s=12)
        final = clearance(r.robot.true_pose, segs)
        assert r.max_speed > 0.8 * speed  # it really got going
        assert r.min_clearance >= 0.8 * CLEARANCE, r.min_clearance
        assert final < CLEARANCE + 0.15  # ... and went close, not stopped far away
        assert not r.bumped and r.svc.safety.stop_latch is None
        assert any(t.get("guard", {}).get("limited") for t in r.telemetry)

    if real_time:
        asyncio.run(_real_time(tmp_path, segs, case))
    else:
        on_virtual_time(tmp_path, segs, case)


@pytest.mark.parametrize("angle", [30.0, 60.0])
def test_angled_approach_stops_before_the_clearance(tmp_path: Path, angle: float) -> None:
    segs = wall_ahead(1.2, angle)

    async def case(r: Rig) -> None:
        await r.drive(0.5, until_s=12)
        assert r.min_clearance >= 0.8 * CLEARANCE, r.min_clearance
        assert not r.bumped
        x, _, _ = r.robot.true_pose
        assert x > 0.2  # it moved toward the wall before stopping

    on_virtual_time(tmp_path, segs, case)


def test_a_doorway_0_9_m_wide_is_passable_at_a_crawl(tmp_path: Path) -> None:
    door_x = 1.0
    segs = [(door_x, 0.45, door_x, 3.0), (door_x, -0.45, door_x, -3.0)]  # 0.9 m opening on the centre line

    async def case(r: Rig) -> None:
        await r.drive(0.3, until_s=10, stop_when_still=True)
        x, y, _ = r.robot.true_pose
        assert x > door_x + BODY_REAR + 0.1, (x, y)  # the whole body is through
        assert r.min_clearance > 0.1 and not r.bumped

    on_virtual_time(tmp_path, segs, case)


def test_sonar_off_caps_the_speed_to_a_crawl(tmp_path: Path) -> None:
    async def case(r: Rig) -> None:
        r.svc.client.send(C.sonar(0))  # over the wire: no readings, FLAGS bits clear
        await asyncio.sleep(0.3)
        await r.drive(0.5, until_s=2.0, stop_when_still=False)
        assert 0.04 < r.max_speed <= 0.08 + 0.01
        tel = r.telemetry[-1]["guard"]
        assert tel["reason_fwd"] == "sonar_off" and tel["v_max_fwd"] == pytest.approx(0.08)
        assert r.svc.status()["safety"]["collision"]["sonar_on"] is False

    on_virtual_time(tmp_path, [], case)


def test_stale_sonar_caps_the_speed_to_a_crawl(tmp_path: Path) -> None:
    async def case(r: Rig) -> None:
        # the slowest firing cycle: each sonar is read every 8 x 255 ms, older than max_age_s most of the time
        r.svc.client.send(C.encode_command(Cmd.SONARCYCLE, 255))
        await asyncio.sleep(0.8)
        await r.drive(0.5, until_s=2.0, stop_when_still=False)
        assert 0.04 < r.max_speed <= 0.09
        assert r.telemetry[-1]["guard"]["reason_fwd"] == "unknown"

    on_virtual_time(tmp_path, [], case)


def test_a_box_appearing_in_front_stops_the_robot(tmp_path: Path) -> None:
    async def case(r: Rig) -> None:
        drive = asyncio.create_task(r.drive(0.4, until_s=10))
        t_end = now() + 5
        while r.robot.true_pose[0] < 0.3:
            assert now() < t_end
            await asyncio.sleep(0.02)
        x, _, _ = r.robot.true_pose
        bx = x + BODY_FRONT + 1.2
        box = [
            (bx, -0.3, bx, 0.3),
            (bx, 0.3, bx + 0.4, 0.3),
            (bx + 0.4, 0.3, bx + 0.4, -0.3),
            (bx + 0.4, -0.3, bx, -0.3),
        ]
        r.robot.world.set_box("box", bx * 1000, -300, (bx + 0.4) * 1000, 300)
        r.segs = box
        await drive
        assert r.min_clearance >= 0.8 * CLEARANCE and not r.bumped
        assert clearance(r.robot.true_pose, box) < CLEARANCE + 0.2
        # each SIP's readings arrive after its command is written; nearer echoes corrected it at once
        assert r.svc.guard_corrections >= 1

    on_virtual_time(tmp_path, [], case)


def test_backing_into_a_wall_with_the_rear_guard_off_latches_a_stop_with_its_reason(tmp_path: Path) -> None:
    segs = [(-BODY_REAR - 0.4, -3.0, -BODY_REAR - 0.4, 3.0)]  # 0.4 m behind the rear face

    async def case(r: Rig) -> None:
        events: list[dict[str, Any]] = []
        r.svc.add_listener("event", events.append)
        await r.drive(-0.3, until_s=6)
        assert r.bumped  # the wall was hit: the guard was told not to look behind
        await asyncio.sleep(0.3)
        latch = r.svc.safety.stop_latch
        assert latch is not None and latch.startswith("bumper hit: rear segment"), latch
        assert r.svc.status()["safety"]["collision"]["contact_latch"] == latch
        assert any(e["kind"] == "stop" and e["reason"] == latch for e in events)
        assert r.svc.state is S.READY
        with pytest.raises(CommandRejected, match="re-arm"):
            r.svc.teleop(0.1, 0.0)
        # a deliberate re-arm, then driving away from the wall is allowed again
        r.svc.arm()
        r.svc.teleop(0.15, 0.0)
        assert r.svc.state is S.RUNNING

    on_virtual_time(tmp_path, segs, case, rear=False)
