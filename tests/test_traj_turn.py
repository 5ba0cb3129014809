"""Turning in place and holding at rest: the controller follows a reference with v = 0.

The paper's law faces the desired velocity vd = vref - d e; with vref = 0 that is the direction of a
millimetre of position error, so a turn in place was never followed and a robot that overshot a
stop by a few millimetres spun round to chase it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from p3dx_rt.controller import ControllerConfig, SlidingModeController
from p3dx_rt.params import MassSchedule, RobotParams
from p3dx_rt.reference import RefSample
from p3dx_rt.sim import SimConfig, planned_sampler, simulate
from p3dx_rt.trajectories import Line


def _facing_away(plant: str, **overrides: object) -> tuple[object, float]:
    preset = "tuned" if plant == "torque" else "arcos"
    ic = (0.0, 0.0, math.pi, 0.0, 0.0, 0.0)  # on the line's start, facing away from it
    cfg = SimConfig(
        controller=ControllerConfig.preset(preset, **overrides),
        plant=plant,  # type: ignore[arg-type]
        trajectory=Line(speed=0.3, length=1.0),
        duration_s=14.0,
        mass=MassSchedule.parse("12:16", 14.0),
        ic=ic,
    )
    return simulate(cfg), planned_sampler(cfg, ic).approach_s


@pytest.mark.parametrize("plant", ["torque", "arcos"])
def test_turn_in_place_is_followed(plant: str) -> None:
    r, t_turn = _facing_away(plant)
    s = r.series  # type: ignore[attr-defined]
    turning = s["t"] <= t_turn + 0.6
    assert np.abs(s["e_heading"][turning]).max() < math.radians(25.0)  # follows the turn, not ahead of it
    assert np.hypot(s["x"][s["t"] <= t_turn], s["y"][s["t"] <= t_turn]).max() < 0.01  # on the spot
    assert s["e_pos"][turning].max() < 0.01
    assert r.metrics["end_position_error_m"] <= 0.012  # type: ignore[attr-defined]
    assert r.metrics["max_position_error_m"] <= 0.015  # type: ignore[attr-defined]


def test_the_paper_heading_law_does_not_turn_in_place() -> None:
    """heading_blend_m_s = 0 is atan2(vd) as printed: the same turn is not followed (fails the test above)."""
    r, t_turn = _facing_away("torque", heading_blend_m_s=0.0)
    s = r.series  # type: ignore[attr-defined]
    turning = s["t"] <= t_turn
    assert np.abs(s["e_heading"][turning]).max() > math.radians(60.0)


def _step(ctl: SlidingModeController, x: tuple[float, ...], ref: RefSample) -> tuple[float, float]:
    out = ctl.step(x, ref, ref, ref)
    return out.u_A, out.vd_norm


def test_a_small_error_behind_at_rest_is_rolled_back_not_turned_round() -> None:
    p = RobotParams()
    ctl = SlidingModeController(ControllerConfig.preset("tuned"), p)
    ref = RefSample(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # at rest at the origin, facing +x
    x = (0.008, 0.0, 0.0, 0.0, 0.0, 0.0)  # 8 mm past it, same heading
    for _ in range(3):
        u_A, target = _step(ctl, x, ref)
    assert abs(u_A) < 1e-9  # no turn
    assert target < 0.0  # a signed target speed: back
    paper = SlidingModeController(ControllerConfig.preset("tuned", heading_blend_m_s=0.0), p)
    for _ in range(3):
        u_A_paper, _ = _step(paper, x, ref)
    assert abs(u_A_paper) > 0.1  # the printed law turns round to face the error


def test_above_the_blend_speed_the_law_is_the_papers() -> None:
    p = RobotParams()
    a = SlidingModeController(ControllerConfig.preset("tuned"), p)
    b = SlidingModeController(ControllerConfig.preset("tuned", heading_blend_m_s=0.0), p)
    x = (1.01, 0.02, 1.5, -0.01, 0.2, 0.2)
    for k in range(5):
        t = 0.3 * k
        refs = [
            RefSample(
                math.cos(0.2 * tt),
                math.sin(0.2 * tt),
                0.2 * tt + math.pi / 2,
                -0.2 * math.sin(0.2 * tt),
                0.2 * math.cos(0.2 * tt),
                0.2,
            )
            for tt in (t, t + 0.3, t + 0.6)
        ]
        oa, ob = a.step(x, *refs), b.step(x, *refs)
        assert (oa.u_A, oa.u_P) == (ob.u_A, ob.u_P)


@pytest.mark.parametrize("plant", ["torque", "arcos"])
@pytest.mark.parametrize("omega", [0.0, 0.2])
def test_a_reversing_reference_is_tracked_backwards_not_turned_round(plant: str, omega: float) -> None:
    """Velocity mode with v < 0: theta is the heading the robot faces; it rolls back facing it.
    (The printed law turned the robot round and drove forwards: 1.5 m off on the torque plant.)"""
    from p3dx_rt.trajectories import VelocityMode

    preset = "tuned" if plant == "torque" else "arcos"
    cfg = SimConfig(
        controller=ControllerConfig.preset(preset),
        plant=plant,  # type: ignore[arg-type]
        trajectory=VelocityMode(v=-0.2, omega=omega),
        duration_s=20.0,
        ic="reference-rest",
    )
    r = simulate(cfg)
    s = r.series
    assert r.metrics["rms_position_error_m"] < 0.005
    assert np.abs(s["e_heading"]).max() < math.radians(10.0)  # never faces the other way
    assert np.all(s["vx"] * np.cos(s["theta"]) + s["vy"] * np.sin(s["theta"]) <= 1e-3)  # always rolling back


@pytest.mark.parametrize("plant", ["torque", "arcos"])
def test_the_paper_start_reversing_at_0_36_m_s_is_braked_along_its_motion(plant: str) -> None:
    """The printed IC moves backwards at 0.36 m/s: the approach brakes it where it rolls, then turns."""
    from p3dx_rt.trajectories import Circle

    preset = "tuned" if plant == "torque" else "arcos"
    cfg = SimConfig(
        controller=ControllerConfig.preset(preset),
        plant=plant,  # type: ignore[arg-type]
        trajectory=Circle(),
        duration_s=40.0,
        mass=MassSchedule.parse("12:16", 40.0),
        ic="paper",
    )
    from p3dx_rt.sim import initial_state
    from p3dx_rt.trajectories import segments

    kinds = [seg.kind for seg in segments(planned_sampler(cfg, initial_state(cfg)))]
    assert kinds[0] == "brake" and kinds[-1] == "path"
    m = simulate(cfg).metrics
    assert m["max_position_error_m"] < 0.02  # was 0.22 m on the ARCOS plant with no brake
