"""Torque law -> ARCOS velocity set-points: model prediction, limits, quantisation, VEL2."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from p3dx_rt.controller import ControllerConfig, ControlOutput, SlidingModeController
from p3dx_rt.mapping import (
    MappingConfig,
    VelocityCommand,
    VelocityMapper,
    WheelCommand,
    commanded_speeds,
    quantise_pair,
    quantise_velocity,
    split_wheels,
)
from p3dx_rt.params import RobotParams

P = RobotParams()
T = 0.3


class _R:
    def __init__(self, x: float, y: float, vx: float, vy: float) -> None:
        self.x, self.y, self.vx, self.vy, self.theta = x, y, vx, vy, math.atan2(vy, vx)


def _out(u_A: float, u_P: float, alpha_hat: float = P.alpha, pi_hat: float = P.pi) -> ControlOutput:
    ctl = SlidingModeController(ControllerConfig.preset("arcos"), P)
    base = ctl.step((0.0, 0.0, 0.0, 0.2, 0.0, 0.0), _R(0, 0, 0.2, 0), _R(0.06, 0, 0.2, 0), _R(0.12, 0, 0.2, 0))
    return dataclasses.replace(base, u_A=u_A, u_P=u_P, alpha_hat=alpha_hat, pi_hat=pi_hat)


def mapper(**kw: object) -> VelocityMapper:
    return VelocityMapper(MappingConfig(**kw), T=T, alpha_n=P.alpha, pi_n=P.pi)  # type: ignore[arg-type]


def test_nominal_mapping_predicts_next_velocity() -> None:
    m = mapper()
    out = _out(u_A=0.01, u_P=0.5)
    v, w = m.setpoint(0.2, 0.1, out)
    assert v == pytest.approx(0.2 + T * P.pi * 0.5)  # 0.2 + 0.3*1.212*0.5 = 0.3818
    assert w == pytest.approx(0.1 + T * P.alpha * 0.01)  # 0.1 + 0.3*48.56*0.01 = 0.2457
    cmd = m.velocity(0.2, 0.1, out)
    assert cmd == VelocityCommand(round(1000 * v), round(math.degrees(w)))
    assert isinstance(cmd.v_mm_s, int) and isinstance(cmd.omega_deg_s, int)


def test_estimated_mapping_uses_the_estimates() -> None:
    m = mapper(mode="estimated")
    out = _out(u_A=0.01, u_P=0.5, alpha_hat=30.0, pi_hat=0.9)
    v, w = m.setpoint(0.2, 0.1, out)
    assert v == pytest.approx(0.2 + T * 0.9 * 0.5) and w == pytest.approx(0.1 + T * 30.0 * 0.01)


def test_estimate_branch_estimates_cancel() -> None:
    """In the estimate branches v_cmd = |vd(k+1)| cos(T x6) and omega_cmd = x6 + T alpha_n u_comp (notes d)."""
    cfg = ControllerConfig.preset("arcos", p0_A=10.0, p0_P=10.0, mapping="estimated", rho_A=0.5)
    ctl = SlidingModeController(cfg, P)
    ctl.rls_A.delta, ctl.rls_P.delta = 7.0, 0.3
    th = -T * 0.05  # heading such that x3(k+1) = thd(k+1): S_A = 0, estimate branch
    x = (0.0, 0.0, th, 0.2 * math.cos(th), 0.2 * math.sin(th), 0.05)
    out = ctl.step(x, _R(0, 0, 0.2, 0), _R(0.06, 0, 0.2, 0), _R(0.12, 0, 0.2, 0))
    assert out.branch_A == "estimate" and out.branch_P == "estimate"
    v, w = mapper(mode="estimated").setpoint(out.v, x[5], out)
    assert v == pytest.approx(out.vd1_norm * math.cos(T * x[5]))
    assert w == pytest.approx(x[5] + T * P.alpha * out.u_comp)


def test_velocity_limits() -> None:
    m = mapper(v_max_m_s=0.5, omega_max_deg_s=90.0)
    cmd = m.velocity(0.4, 0.0, _out(u_A=1.0, u_P=10.0))
    assert cmd == VelocityCommand(500, 90)
    cmd = m.velocity(-0.4, 0.0, _out(u_A=-1.0, u_P=-10.0))
    assert cmd == VelocityCommand(-500, -90)


def test_acceleration_limits_relative_to_previous_command() -> None:
    m = mapper(accel_m_s2=0.3, rot_accel_deg_s2=100.0)
    first = m.velocity(0.0, 0.0, _out(u_A=0.0, u_P=0.0))
    assert first == VelocityCommand(0, 0)
    # ask for +1 m/s and +2 rad/s at once: at most 0.09 m/s and 30 deg/s per 0.3 s sample
    cmd = m.velocity(0.0, 0.0, _out(u_A=2.0 / (T * P.alpha), u_P=1.0 / (T * P.pi)))
    assert cmd == VelocityCommand(90, 30)
    cmd = m.velocity(0.0, 0.0, _out(u_A=2.0 / (T * P.alpha), u_P=1.0 / (T * P.pi)))
    assert cmd == VelocityCommand(180, 60)
    m.reset()
    assert m.velocity(0.0, 0.0, _out(u_A=0.0, u_P=1.0 / (T * P.pi))) == VelocityCommand(1000, 0)


def test_quantisation_rounds_half_away_from_zero() -> None:
    assert quantise_velocity(0.2004, math.radians(11.49)) == VelocityCommand(200, 11)
    assert quantise_velocity(0.2005, math.radians(11.5)) == VelocityCommand(201, 12)
    assert quantise_velocity(-0.2005, -math.radians(11.5)) == VelocityCommand(-201, -12)
    # 0.2 rad/s = 11.459 deg/s: the circle of the issue is commanded as 11 deg/s (the 1 cm error floor)
    assert quantise_velocity(0.2, 0.2).omega_deg_s == 11


def test_vel2_split_and_quantisation() -> None:
    w = split_wheels(0.2, 0.2, track_m=0.5)
    # left 0.2 - 0.05 = 150 mm/s -> 7.5 counts -> 8 -> 160; right 250 mm/s -> 12.5 -> 13 -> 260
    assert w == WheelCommand(160, 260, 20)
    assert (w.left_counts, w.right_counts) == (8, 13)
    assert split_wheels(-0.2, 0.0, 0.5) == WheelCommand(-200, -200, 20)
    assert split_wheels(5.0, 0.0, 0.5) == WheelCommand(2540, 2540, 20)  # clamped to +127 counts
    assert split_wheels(-5.0, 0.0, 0.5).left_counts == -128  # the VEL2 encoder's range
    v, om = commanded_speeds(w, 0.5)
    assert v == pytest.approx(0.21) and om == pytest.approx(0.2)
    m = mapper(track_m=0.357)
    wc = m.wheels(0.2, 0.0, _out(u_A=0.0, u_P=0.0))
    assert wc == WheelCommand(200, 200, 20)


def test_non_finite_command_is_rejected_and_changes_nothing() -> None:
    m = mapper(accel_m_s2=0.3)
    m.velocity(0.1, 0.0, _out(0.0, 0.0))
    with pytest.raises(ValueError, match="non-finite"):
        m.velocity(float("nan"), 0.0, _out(0.0, 0.0))
    assert m._prev == (pytest.approx(0.1), 0.0)


def test_mapping_config_validation() -> None:
    with pytest.raises(ValidationError, match="v_max_m_s"):
        MappingConfig(v_max_m_s=0.0)
    with pytest.raises(ValidationError, match="accel_m_s2"):
        MappingConfig(accel_m_s2=math.inf)  # None, not inf, switches the limit off
    with pytest.raises(ValidationError, match="mode"):
        MappingConfig(mode="torque")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="T must be"):
        VelocityMapper(MappingConfig(), T=0.0, alpha_n=1.0, pi_n=1.0)


def test_mapping_config_from_params() -> None:
    params = RobotParams(trans_vel_max_m_s=0.8, rot_vel_max_deg_s=120.0, axle_distance_m=0.357)
    m = MappingConfig.from_params(params, "estimated", accel_m_s2=0.3)
    assert (m.mode, m.v_max_m_s, m.omega_max_deg_s, m.track_m, m.accel_m_s2) == ("estimated", 0.8, 120.0, 0.357, 0.3)


# ---- the write path's one rounding and the mapper's clamp, inlined: the same numbers as the formulas


def _half_away(x: float) -> int:
    """The reference rounding: half away from zero, written the plain way."""
    return int(math.floor(abs(x) + 0.5)) * (1 if x >= 0 else -1)


_speeds = st.floats(-2000.0, 2000.0, allow_nan=False)


@settings(max_examples=400, deadline=None)
@given(v=_speeds, w=_speeds)
def test_quantise_pair_is_round_half_away_from_zero(v: float, w: float) -> None:
    q = quantise_pair(v / 1000.0, w)
    assert q == (_half_away((v / 1000.0) * 1000.0), _half_away(w * (180.0 / math.pi)))
    assert q == (quantise_velocity(v / 1000.0, w).v_mm_s, quantise_velocity(v / 1000.0, w).omega_deg_s)


@pytest.mark.parametrize("mm_s", [0.5, 1.5, 2.5, -0.5, -1.5, -2.5, 0.49999999999999994, -0.0, 0.0, 999.5, -999.5])
def test_quantise_pair_at_the_halves(mm_s: float) -> None:
    assert quantise_pair(mm_s / 1000.0, 0.0)[0] == _half_away((mm_s / 1000.0) * 1000.0)


def test_quantise_pair_refuses_what_has_no_integer() -> None:
    with pytest.raises(ValueError):
        quantise_pair(math.nan, 0.0)
    with pytest.raises(OverflowError):
        quantise_pair(0.0, math.inf)


@settings(max_examples=300, deadline=None)
@given(v=st.floats(-5.0, 5.0), w=st.floats(-20.0, 20.0))
def test_limit_clamps_as_the_plain_formula(v: float, w: float) -> None:
    m = mapper(v_max_m_s=1.2, omega_max_deg_s=300.0)
    wm = math.radians(300.0)
    assert m.limit(v, w) == (max(-1.2, min(1.2, v)), max(-wm, min(wm, w)))
