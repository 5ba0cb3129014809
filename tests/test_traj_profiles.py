"""The default ("smooth") time profile: limits, start and end at rest, approach from the robot's
pose, tracking from the first sample, and the simulator's end of run (torque and ARCOS plants)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from p3dx_rt.controller import ControllerConfig
from p3dx_rt.params import MassSchedule
from p3dx_rt.sim import SimConfig, planned_sampler, simulate
from p3dx_rt.trajectories import (
    SPEC_TYPES,
    Circle,
    Figure8,
    Line,
    ProfileLimits,
    StartPose,
    Waypoints,
    parse_trajectory,
    plan,
    reference_peaks,
)

PATHS = [
    Line(speed=0.3, length=2.0, heading=0.5),
    Circle(radius=0.8, omega=0.25, direction="cw"),
    Figure8(size=1.0, period=40.0),
    Waypoints(points=[(0.0, 0.0), (1.0, 0.5), (2.0, 0.0), (2.5, 1.0)], speed=0.3),
    Waypoints(points=[(0, 0), (0.3, 0), (0.3, 0.3), (0, 0.3)], speed=0.5),  # tight: cruise lowered
    Figure8(size=2.0, period=20.0),  # nominally too fast: slowed to the limits
]
FLOOR = 0.0025  # m: the torque plant's steady floor at these speeds (T^2 a / 2); the "3 x" rule needs one


def _ids(s: object) -> str:
    return getattr(s, "type", "?")


def _finite_diff_peaks(traj, end: float, dt: float = 0.01) -> dict[str, float]:
    ts = np.arange(0.0, end, dt)
    a = traj.sample_many(ts)
    vx, vy = np.gradient(a[:, 0], dt), np.gradient(a[:, 1], dt)  # position differences, not the columns
    sp = np.hypot(vx, vy)[2:-2]
    om = np.gradient(np.unwrap(a[:, 2]), dt)[2:-2]
    return {
        "speed": float(sp.max()),
        "accel": float(np.abs(np.diff(sp)).max() / dt),
        "turn_rate": float(np.abs(om).max()),
        "turn_accel": float(np.abs(np.diff(om)).max() / dt),
    }


@pytest.mark.parametrize("spec", PATHS, ids=_ids)
@pytest.mark.parametrize("start", [None, StartPose(-0.4, 0.3, 2.5, 0.0)], ids=["on-path", "off-path"])
def test_reference_and_its_differences_stay_inside_the_limits(spec, start) -> None:
    lim = ProfileLimits()
    traj = plan(spec, start, lim)
    end = traj.duration if traj.duration is not None else 60.0
    slack = 1.02  # finite differences of a smooth signal, 10 ms grid
    for peaks in (reference_peaks(traj, end, 0.005), _finite_diff_peaks(traj, end)):
        assert peaks["speed"] <= lim.max_speed_m_s * slack, peaks
        assert peaks["accel"] <= lim.max_accel_m_s2 * slack, peaks
        assert peaks["turn_rate"] <= lim.max_turn_rate_rad_s * slack, peaks
        assert peaks["turn_accel"] <= lim.max_turn_accel_rad_s2 * slack, peaks
    r0 = traj.sample(0.0)
    assert math.hypot(r0.vx, r0.vy) == 0.0
    if start is not None:  # the re-planned reference starts where the robot is, facing its way
        assert (r0.x, r0.y) == pytest.approx((start.x, start.y), abs=1e-9)
        assert math.remainder(r0.theta - start.theta, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    if traj.duration is not None:
        r1 = traj.sample(traj.duration)
        assert math.hypot(r1.vx, r1.vy) < 1e-9 and r1.omega == pytest.approx(0.0, abs=1e-9)
        goal = spec.nominal().sample(1e9)
        assert (r1.x, r1.y) == pytest.approx((goal.x, goal.y), abs=1e-9)


@pytest.mark.parametrize("spec", PATHS[:4], ids=_ids)
def test_velocity_and_acceleration_are_continuous(spec) -> None:
    """No steps in velocity or acceleration anywhere (the controller samples k, k+1, k+2)."""
    traj = plan(spec, StartPose(-0.4, 0.3, 2.5, 0.0))
    end = traj.duration if traj.duration is not None else 60.0
    dt = 1e-3
    a = traj.sample_many(np.arange(0.0, end, dt))
    acc = np.diff(a[:, 3:5], axis=0) / dt
    jerk = np.linalg.norm(np.diff(acc, axis=0), axis=1) / dt
    assert np.abs(np.diff(a[:, 3:5], axis=0)).max() < 1e-3  # a velocity step would show as >= its size
    assert jerk.max() < 20.0  # an acceleration step of 0.1 m/s^2 would show as 100 m/s^3


def test_profile_none_is_the_nominal_reference() -> None:
    for spec in PATHS[:4]:
        none = spec.model_copy(update={"profile": "none"})
        ts = np.linspace(0.0, 30.0, 101)
        assert np.allclose(none.build().sample_many(ts), spec.nominal().sample_many(ts), atol=0, rtol=0)
        assert plan(none, StartPose(5.0, 5.0, 1.0)).sample(0.0) == spec.nominal().sample(0.0)  # no approach


def test_bad_profile_refused() -> None:
    with pytest.raises(ValidationError, match="profile"):
        parse_trajectory({"type": "line", "profile": "fast"})
    with pytest.raises(ValidationError):
        parse_trajectory({"type": "velocity", "profile": "none"})  # teleop has no profile
    with pytest.raises(ValidationError):
        ProfileLimits(max_accel_m_s2=0.0)


def test_registry_is_the_discriminated_union() -> None:
    kinds = {t.model_fields["type"].default for t in SPEC_TYPES}
    assert kinds == {"circle", "line", "figure8", "waypoints", "velocity", "excite"}
    for t in SPEC_TYPES:
        if t is not Waypoints:
            assert type(parse_trajectory({"type": t.model_fields["type"].default})) is t


def _run(traj, plant: str, ic, duration: float):
    preset = "tuned" if plant == "torque" else "arcos"
    return simulate(
        SimConfig(
            controller=ControllerConfig.preset(preset),
            plant=plant,
            trajectory=traj,
            duration_s=duration,
            mass=MassSchedule.parse("12:16", duration),
            ic=ic,
        )
    )


@pytest.mark.parametrize("plant", ["torque", "arcos"])
@pytest.mark.parametrize("spec", PATHS[:4], ids=_ids)
def test_first_two_seconds_within_three_times_steady_state(spec, plant: str) -> None:
    r = _run(spec, plant, "reference-rest", 40.0)
    m, s = r.metrics, r.series
    first = s["e_pos"][s["t"] <= 2.0].max()
    assert not m["diverged"]
    assert first <= 3.0 * max(m["rms_position_error_m"], FLOOR), (first, m["rms_position_error_m"])


@pytest.mark.parametrize("plant", ["torque", "arcos"])
@pytest.mark.parametrize("spec", [PATHS[0], PATHS[3]], ids=_ids)
def test_simulator_ends_at_the_goal_and_stays_there(spec, plant: str) -> None:
    r = _run(spec, plant, "reference-rest", 30.0)
    m, s = r.metrics, r.series
    t_end = m["trajectory_end_s"]
    assert t_end is not None and t_end < 30.0
    # torque plant: the decelerating ramp lags by about T^2 a / 2 and nothing but the brake acts after the end
    assert m["end_position_error_m"] <= (0.01 if plant == "arcos" else 0.02)
    assert m["time_to_rest_s"] is not None and m["time_to_rest_s"] < 6.0
    assert m["motion_after_rest_m"] < 2e-3  # "at rest" is < 1 cm/s: the braking sample may still roll v T / 2
    after = s["t"] > t_end
    assert np.all(s["tau_r"][after] == 0.0) or plant == "torque"  # the controller is no longer stepped
    assert np.all(np.abs(s["omega"][after][-10:]) < 1e-3)  # no spinning after the end
    assert m["rms_window_s"] == pytest.approx([0.5 * t_end, t_end])


@pytest.mark.parametrize("plant", ["torque", "arcos"])
def test_waypoints_behind_the_robot_follow_the_replanned_reference(plant: str) -> None:
    """The client prepends the robot's position; the next point is behind it: approach loop, then the path."""
    spec = Waypoints(points=[(0, 0), (-1, 0), (-1, 1)], speed=0.3)
    ic = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    r = _run(spec, plant, ic, 70.0)
    m = r.metrics
    assert m["max_position_error_m"] <= 0.05, m["max_position_error_m"]
    assert m["end_position_error_m"] <= 0.015
    traj = planned_sampler(r.config, ic)
    assert traj.approach_s > 0 and r.series["x_ref"][0] == 0.0


def test_issue_case_with_the_default_profile_keeps_its_accuracy() -> None:
    """R = 1 m, 0.2 rad/s, 90 s, 12 -> 16 kg, tuned, paper IC: the approach replaces the initial jump."""
    r = _run(Circle(), "torque", "paper", 90.0)
    assert r.metrics["rms_position_error_m"] <= 0.003
    assert r.metrics["max_position_error_m"] < 0.1  # the unramped reference starts 0.75 m away
