"""The collision guard against lost echoes: a far or missing reading does not erase a recent near one.

Unit cases on synthetic readings (times passed in), then closed loops of the fake robot's core in the
`room_box` map with its `sonar_dropout` (real ARCOS bytes, the service's safety core, a simulated
clock): the approach at the box must end without contact at 70 % dropout, where it used to hit.
"""

from __future__ import annotations

import math

import pytest
from test_collision import readings, wall

from bench.bench_collision import ClosedLoop, true_clearance
from p3dx_rt.collision import CollisionConfig, CollisionGuard, Reason
from p3dx_rt.drivers.fake import FakeRobotConfig

HOLD = 2.0  # the default; with 0 (a lost echo is free space) the service case hits the box
LOST = 5.0  # what a sonar reports for a lost echo: its maximum range


def guard(**kw: float) -> CollisionGuard:
    return CollisionGuard(CollisionConfig(**kw), period_s=0.1, max_speed_m_s=0.75)


def test_a_lost_echo_does_not_erase_a_recent_near_one() -> None:
    g = guard()
    g.observe(1.0, 0, 0, 0, 0, readings(wall(0.4, 90)))
    cap = g.limit(1.0, 0.5, 0.0)[0]
    assert cap < 0.25
    g.observe(1.1, 0, 0, 0, 0, [(i, LOST) for i in range(16)])  # every echo lost at once
    assert g.limit(1.1, 0.5, 0.0)[0] == pytest.approx(cap)
    assert g.state.front.reason == Reason.OBSTACLE and g.held_readings >= 4
    assert g.status()["held_readings"] == g.held_readings
    # a reading farther than the wall but short of max range is refused the same way
    g.observe(1.2, 0, 0, 0, 0, [(3, 2.0), (4, 2.0)])
    assert g.limit(1.2, 0.5, 0.0)[0] == pytest.approx(cap)


def test_the_kept_echo_ages_with_odometry_and_stops_the_robot_after_it_went_stale() -> None:
    g = guard()
    g.observe(1.0, 0, 0, 0, 0, readings(wall(1.0, 90)))
    # the robot drives 0.7 m toward the wall; every reading since is lost, the last echo is 1.5 s old
    for k in range(1, 16):
        g.observe(1.0 + 0.1 * k, 0.7 * k / 15, 0, 0, 0.0, [(i, LOST) for i in range(16)])
    v, _ = g.limit(2.5, 0.5, 0.0)
    st = g.state
    assert st.front.free_m < 0.35 and st.front.reason == Reason.OBSTACLE
    assert v < 0.05  # ~5 cm left before the clearance: nearly stopped, not a crawl into it


def test_the_hold_ends_after_hold_s_and_a_nearer_reading_always_counts() -> None:
    g = guard(hold_s=1.0)
    g.observe(1.0, 0, 0, 0, 0, readings(wall(0.4, 90)))
    g.observe(1.5, 0, 0, 0, 0, readings([]))  # within the hold: kept
    assert g.limit(1.5, 0.5, 0.0)[0] < 0.25
    g.observe(2.1, 0, 0, 0, 0, readings([]))  # past it: the obstacle went away
    assert g.limit(2.1, 0.5, 0.0) == (0.5, 0.0)
    g.observe(2.2, 0, 0, 0, 0, readings(wall(0.3, 90)))
    assert g.limit(2.2, 0.5, 0.0)[0] < 0.1


def test_the_bodys_own_motion_explains_a_far_reading() -> None:
    """An echo the robot drove away from sideways (out of that sonar's cone) is replaced at once."""
    post = [(0.177 + 0.5 - 0.05, -0.05, 0.177 + 0.5 + 0.05, -0.05)]  # a post 0.5 m ahead, on the axis
    g = guard()
    g.observe(1.0, 0, 0, 0, 0, readings(post))
    assert g.limit(1.0, 0.5, 0.0)[0] < 0.25
    # the robot is now 1 m to the left (a long arc that odometry followed): the post is out of view
    g.observe(1.1, 0, 1.0, 0, 0, readings(post, y=1.0))
    assert g.limit(1.1, 0.5, 0.0) == (0.5, 0.0)
    assert g.held_readings == 0


def test_a_turn_beyond_max_turn_releases_the_echo() -> None:
    g = guard()
    g.observe(1.0, 0, 0, 0, 0, readings(wall(0.4, 90)))
    th = math.radians(40)
    g.observe(1.1, 0, 0, th, 0, readings(wall(0.4, 90), th=th))
    assert g.held_readings == 0 or g.evaluate(1.1).front.free_m > 0.4


def _approach(dropout: float, seed: int, hold_s: float | None = None) -> tuple[bool, float]:
    """Teleop at 0.75 m/s from the start of `room_box` at the box 2.3 m ahead until the robot stands."""
    kw = {} if hold_s is None else {"hold_s": hold_s}
    cfg = FakeRobotConfig(map_path="room_box", seed=seed, sonar_model="p3dx", sonar_dropout=dropout)
    loop = ClosedLoop(cfg, 0.1, CollisionConfig(**kw))
    segs = [(x1 / 1000, y1 / 1000, x2 / 1000, y2 / 1000) for x1, y1, x2, y2 in loop.robot.world.segments]
    least, contact, still, top = math.inf, False, 0.0, 0.0
    for _ in range(200):
        loop.run(0.1, v_cmd=0.75)
        least = min(least, true_clearance(loop.robot.true_pose, segs))
        speed = abs(loop.robot.speeds[0])
        top = max(top, speed)
        contact |= any(loop.robot.bumpers) or bool(loop.robot.contact) or least <= 0.0
        still = still + 0.1 if speed < 0.005 and top > 0.05 else 0.0
        if still >= 0.5:
            break
    return contact, least


@pytest.mark.parametrize("seed", range(6))
def test_room_box_approach_at_70_percent_dropout_ends_without_contact(seed: int) -> None:
    contact, least = _approach(0.7, seed)
    assert not contact and least > 0.15, least


def test_without_the_hold_the_same_approach_hits_the_box() -> None:
    """The rule is what stops it: with hold_s = 0 (a lost echo counts as free space) it hits."""
    hits = sum(_approach(0.7, seed, hold_s=0.0)[0] for seed in range(6))
    assert hits >= 4


def test_the_service_stops_short_of_the_box_at_70_percent_dropout() -> None:
    """The same approach with the service in the loop, teleop at 0.75 m/s: the in-process fake and
    the service on simulated time (the real-time path is test_collision_service's 0.75 m/s case)."""
    import asyncio

    from support.virtual import run_virtual, virtual_service
    from test_collision_service import CLEARANCE, Rig

    async def main() -> None:
        rc = FakeRobotConfig(seed=5, map_path="room_box", sonar_model="p3dx", sonar_dropout=0.7)
        safety = {"collision": {"clearance_m": CLEARANCE, "hold_s": HOLD}}
        async with virtual_service(rc, safety=safety) as (svc, robot, server):
            segs = [(x1 / 1000, y1 / 1000, x2 / 1000, y2 / 1000) for x1, y1, x2, y2 in robot.world.segments]
            svc.arm()
            await asyncio.sleep(0.5)  # simulated: motors on, a full sonar ring read
            r = Rig(robot, server, svc, None, segs)
            await r.drive(0.75, until_s=12)
            assert not r.bumped and r.min_clearance > 0.15, r.min_clearance
            assert r.max_speed > 0.3  # it did drive at the box
            assert svc.collision.held_readings > 0

    run_virtual(main)
