"""Joins without drift: after the approach the steady state is the `profile: none` one.

The ARCOS case drifted (27.5 mm against 8.5 mm) because plain rounding of VEL to 1 mm/s lost every
correction smaller than half a step: the robust linear branch asks for a few tenths of a mm/s more
than the measured speed, so a speed 2 mm/s short of the reference was held for ever and the lag
grew. Which speed the loop got stuck at depended on the history (the approach), not on the path.
"""

from __future__ import annotations

import pytest

from p3dx_rt.controller import ControllerConfig
from p3dx_rt.mapping import MappingConfig, VelocityMapper
from p3dx_rt.params import MassSchedule, RobotParams
from p3dx_rt.sim import SimConfig, simulate
from p3dx_rt.trajectories import Circle


def _mapper() -> VelocityMapper:
    p = RobotParams()
    return VelocityMapper(MappingConfig(), T=0.3, alpha_n=p.alpha, pi_n=p.pi)


def test_grid_commands_carry_the_rounding_residual() -> None:
    m = _mapper()
    sent = [m.on_grid(0.1983, 0.2) for _ in range(100)]
    vs = [v for v, _ in sent]
    assert all(abs(v - 0.1983) < 0.001 for v in vs)  # each command within one step of the request
    assert all(round(v * 1000) == v * 1000 for v in vs)  # on the wire's grid
    assert sum(vs) / len(vs) == pytest.approx(0.1983, abs=2e-5)  # plain rounding: 0.198 for ever
    assert sum(w for _, w in sent) / len(sent) == pytest.approx(0.2, abs=2e-4)


def test_grid_commands_keep_zero_and_forget_on_sign_change_and_reset() -> None:
    m = _mapper()
    for _ in range(3):
        m.on_grid(0.0004, 0.0)
    assert m.on_grid(0.0, 0.0) == (0.0, 0.0)  # a stop is a stop, whatever was carried
    m.on_grid(0.1004, 0.0)
    v, _ = m.on_grid(-0.1004, 0.0)
    assert v == pytest.approx(-0.100)  # the positive residual is not spent on a reverse command
    m.on_grid(0.1004, 0.0)
    m.reset()
    assert m.on_grid(0.1004, 0.0)[0] == pytest.approx(0.100)
    off = VelocityMapper(MappingConfig(quantise=False), T=0.3, alpha_n=1.0, pi_n=1.0)
    assert off.on_grid(0.12345, 0.5) == (0.12345, 0.5)


def _issue(preset: str, plant: str, profile: str, radius: float = 1.0, omega: float = 0.2) -> float:
    cfg = SimConfig(
        controller=ControllerConfig.preset(preset),
        plant=plant,  # type: ignore[arg-type]
        trajectory=Circle(radius=radius, omega=omega, profile=profile),  # type: ignore[arg-type]
        duration_s=90.0,
        mass=MassSchedule.parse("12:16", 90.0),
        ic="paper",
    )
    m = simulate(cfg).metrics
    assert not m["diverged"]
    rms: float = m["rms_position_error_m"]
    return rms


def test_arcos_issue_case_after_the_approach_equals_the_unramped_reference() -> None:
    """The issue's case: `--preset arcos --plant arcos`, R = 1, 0.2 rad/s, 90 s, 12 -> 16 kg, paper IC."""
    smooth = _issue("arcos", "arcos", "smooth")
    none = _issue("arcos", "arcos", "none")
    assert smooth <= 0.010
    assert smooth == pytest.approx(none, rel=0.1, abs=0.0005), (smooth, none)


@pytest.mark.parametrize("preset,plant", [("arcos", "arcos"), ("tuned", "torque")])
@pytest.mark.parametrize("radius,omega", [(0.5, 0.4), (2.0, 0.15)])
def test_other_radii_within_1_2x_of_the_unramped_reference(
    preset: str, plant: str, radius: float, omega: float
) -> None:
    smooth = _issue(preset, plant, "smooth", radius, omega)
    none = _issue(preset, plant, "none", radius, omega)
    assert smooth <= 1.2 * none + 0.0005, (smooth, none)


def test_torque_issue_case_after_the_approach_equals_the_unramped_reference() -> None:
    smooth = _issue("tuned", "torque", "smooth")
    none = _issue("tuned", "torque", "none")
    assert smooth <= 0.003
    assert smooth == pytest.approx(none, rel=0.1), (smooth, none)


@pytest.mark.parametrize("preset,plant", [("tuned", "euler"), ("arcos", "torque")])
def test_other_plants_and_presets_join_without_drift(preset: str, plant: str) -> None:
    smooth = _issue(preset, plant, "smooth")
    none = _issue(preset, plant, "none")
    assert smooth == pytest.approx(none, rel=0.05), (smooth, none)
