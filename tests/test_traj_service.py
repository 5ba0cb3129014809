"""Smooth trajectories with the service in the loop: one over a real pty in real time, the others
on simulated time (`support.virtual`: the same service and fake robot, seconds of driving in a
fraction of one).

Line and short waypoint paths start at rest, stay close to their reference from the first tick,
end at the goal (<= 1 cm) and go STOPPING -> READY; the simulator's ARCOS plant ends the same spec
the same way.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import pytest
from support import Running, service_config, wait_for
from support.virtual import now, run_virtual, until, virtual_service

from p3dx_rt.controller import ControllerConfig
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer
from p3dx_rt.params import MassSchedule
from p3dx_rt.safety import ServiceState
from p3dx_rt.services.runtime.robot_service import RobotService
from p3dx_rt.services.runtime.sdnotify import SdNotifier
from p3dx_rt.sim import SimConfig, simulate
from p3dx_rt.trajectories import StartPose, parse_trajectory, plan

S = ServiceState
pytestmark = [pytest.mark.timeout(90), pytest.mark.slow]


async def _drive(spec: dict[str, Any], **safety: Any) -> dict[str, Any]:
    """Real time: the service on a fake robot behind a real pty."""
    robot = FakeRobot(FakeRobotConfig(seed=1))
    server = FakeRobotServer(robot)
    path = await server.serve_pty()
    extra: dict[str, Any] = {"safety": safety} if safety else {}
    config = service_config(f"serial://{path}", loop={"period_s": 0.3}, **extra)
    r = Running(RobotService(config, notifier=SdNotifier({})))
    try:
        await wait_for(lambda: r.svc.state is S.IDLE, timeout=8)
        return await _run(r.svc, robot, spec)
    finally:
        await r.close()
        await server.aclose()


def _drive_virtual(spec: dict[str, Any], **safety: Any) -> dict[str, Any]:
    """Simulated time (`support.virtual`): the same service, fake robot and ARCOS bytes, in well
    under a second of wall time for a 16 s path."""

    async def main() -> dict[str, Any]:
        extra: dict[str, Any] = {"safety": safety} if safety else {}
        async with virtual_service(FakeRobotConfig(seed=1), loop={"period_s": 0.3}, **extra) as (svc, robot, _):
            return await _run(svc, robot, spec)

    out: dict[str, Any] = run_virtual(main)
    return out


async def _run(svc: RobotService, robot: FakeRobot, spec: dict[str, Any]) -> dict[str, Any]:
    """Arm, start `spec`, wait for READY after STOPPING; times on the loop's clock."""
    states: list[str] = []
    errors: list[tuple[float, float]] = []

    def on_tel(tel: dict[str, Any]) -> None:
        if tel.get("state") == "RUNNING" and tel.get("reference") is not None:
            x, y, _ = robot.true_pose
            errors.append((now(), math.hypot(x - tel["reference"]["x"], y - tel["reference"]["y"])))

    svc.add_listener("state", lambda d: states.append(d["to"]))
    svc.add_listener("telemetry", on_tel)
    svc.arm()
    await until(lambda: robot.motors_enabled, timeout=2)
    t0 = now()
    reply = svc.start_trajectory(spec)
    await until(lambda: (tr := svc.current_trajectory()) is not None and tr.planned, timeout=2)
    dur = svc.status()["trajectory"]["duration_s"]  # as re-planned from the robot's pose
    await until(lambda: svc.state is S.READY and "STOPPING" in states, timeout=dur + 10.0, step=0.05)
    t_ready = now() - t0
    seen = list(states)
    await asyncio.sleep(0.5)
    pose = robot.true_pose
    await asyncio.sleep(0.5)
    drift = math.hypot(robot.true_pose[0] - pose[0], robot.true_pose[1] - pose[1])
    rel = [(t - t0, e) for t, e in errors]
    return {
        "pose": pose,
        "states": seen,
        "errors": rel,
        "t_ready": t_ready,
        "duration": dur,
        "drift": drift,
        "reply_s": reply["duration_s"],
    }


def _sim_end(spec: dict[str, Any]) -> dict[str, Any]:
    traj = parse_trajectory(spec)
    dur = plan(traj, StartPose(0.0, 0.0, 0.0)).duration + 5.0  # as the sim plans it from its initial state
    m = simulate(
        SimConfig(
            controller=ControllerConfig.preset("arcos"),
            plant="arcos",
            trajectory=traj,
            duration_s=dur,
            mass=MassSchedule.constant(10.0),
            ic=(0, 0, 0, 0, 0, 0),
        )
    ).metrics
    return m


@pytest.mark.parametrize(
    "spec,goal,real_time",
    [
        ({"type": "line", "speed": 0.25, "length": 1.0}, (1.0, 0.0), True),
        ({"type": "waypoints", "points": [[0, 0], [0.6, 0], [1.0, 0.4]], "speed": 0.25}, (1.0, 0.4), False),
    ],
    ids=["line-pty-real-time", "waypoints-virtual-time"],
)
def test_path_ends_at_goal_at_rest_like_the_simulator(
    spec: dict[str, Any], goal: tuple[float, float], real_time: bool
) -> None:
    """The line over a real pty in real time (the reply's duration against the wall clock); the
    waypoints on simulated time, where the same checks hold exactly as in real time."""
    out = asyncio.run(_drive(spec)) if real_time else _drive_virtual(spec)
    x, y, _ = out["pose"]
    end_err = math.hypot(x - goal[0], y - goal[1])
    assert end_err <= 0.01, out["pose"]
    assert out["states"][-2:] == ["STOPPING", "READY"], out["states"]
    assert out["drift"] < 0.002  # no motion after the end
    # the reply's duration is what the run took, short runs included (+/- 5 %)
    assert 0.95 * out["reply_s"] <= out["t_ready"] <= 1.05 * out["reply_s"], (out["t_ready"], out["reply_s"])
    errs = out["errors"]
    first = max(e for t, e in errs if t <= 2.0)
    steady = math.sqrt(sum(e * e for t, e in errs if t > 2.0) / max(1, sum(1 for t, _ in errs if t > 2.0)))
    assert first <= 3.0 * max(steady, 0.0025), (first, steady)
    # the simulator ends the same spec the same way: at rest, at the goal, within a cm of the service
    m = _sim_end(spec)
    assert m["end_position_error_m"] <= 0.01 and m["time_to_rest_s"] is not None and m["time_to_rest_s"] < 2.0
    assert m["motion_after_rest_m"] < 0.002
    assert abs(m["end_position_error_m"] - end_err) < 0.01


def test_waypoints_behind_the_robot_turn_drive_turn_within_20s() -> None:
    """Robot at the origin facing +x; the path starts 0.8 m behind it: turn, drive, turn, path, at
    rest (on simulated time: 16 s of the robot's time)."""
    spec = {"type": "waypoints", "points": [[-0.8, 0.0], [-0.8, 0.8]], "speed": 0.3}
    out = _drive_virtual(spec, max_start_distance_m=1.0)  # the default refuses starts over 0.5 m away
    x, y, _ = out["pose"]
    assert math.hypot(x + 0.8, y - 0.8) <= 0.01, out["pose"]
    assert out["states"][-2:] == ["STOPPING", "READY"], out["states"]
    assert out["drift"] < 0.002
    assert out["t_ready"] <= 20.0, out["t_ready"]
    # what the service said is what the run took, the stop after the end included (+/- 5 %)
    assert 0.95 * out["reply_s"] <= out["t_ready"] <= 1.05 * out["reply_s"], (out["t_ready"], out["reply_s"])
    assert max(e for _, e in out["errors"]) <= 0.05  # no loop away from the path: it turns in place


async def test_infeasible_corners_are_slowed_not_refused() -> None:
    """The issue's waypoints at 0.3 m/s asked 122 deg/s at a corner: now slowed there, and the reply says so."""
    from p3dx_rt.safety import SafetyLimits
    from p3dx_rt.services.runtime.trajectory_prep import prepare_trajectory

    spec = {"type": "waypoints", "points": [[0.5, 0], [0.5, 0.5], [0, 0.5]], "speed": 0.3}
    lim = SafetyLimits(max_turn_rate_rad_s=math.radians(100.0))
    prep = prepare_trajectory(spec, lim)
    info = prep.plan_info(None)
    assert info is not None and info["time_scale"] < 1.0
    assert info["slowed"]["limit"] in ("turn_rate", "turn_accel")
    assert info["peaks"]["turn_rate"] <= math.radians(100.0) * 1.02


def test_a_path_slowed_at_its_corners_takes_what_the_reply_said() -> None:
    """The issue's waypoints at 0.3 m/s were refused (122 deg/s at a corner); now slowed there and
    driven (on simulated time)."""
    spec = {"type": "waypoints", "points": [[0.5, 0.0], [0.5, 0.5], [0.0, 0.5]], "speed": 0.3}
    out = _drive_virtual(spec)
    x, y, _ = out["pose"]
    assert math.hypot(x, y - 0.5) <= 0.01, out["pose"]
    assert out["states"][-2:] == ["STOPPING", "READY"], out["states"]
    assert 0.95 * out["reply_s"] <= out["t_ready"] <= 1.05 * out["reply_s"], (out["t_ready"], out["reply_s"])
