"""TorquePlant (fast vs RK4 reference, exact cases) and ServoPlant behaviour."""

from __future__ import annotations

import math
import random

import pytest

from p3dx_rt.model import PAPER_IC_PROJECTED, PAPER_IC_RAW, lateral_speed
from p3dx_rt.params import MassSchedule, RobotParams
from p3dx_rt.plant import ServoConfig, ServoPlant, TorquePlant, integrate_zoh_fast, integrate_zoh_rk4

P = RobotParams()
T = 0.3


def _closed_ish_loop(plant: TorquePlant, seed: int, n: int = 300) -> list[tuple[float, ...]]:
    """Random speed targets tracked by a crude feedback plus random torque noise."""
    rng = random.Random(seed)
    out = []
    v_t = om_t = 0.0
    for k in range(n):
        if k % 10 == 0:
            v_t, om_t = rng.uniform(-0.5, 0.5), rng.uniform(-1.0, 1.0)
        _, _, _, _, _, om = plant.state
        u_p = 2.0 * (v_t - plant.v) + rng.gauss(0, 0.2)
        u_a = 0.05 * (om_t - om) + rng.gauss(0, 0.01)
        plant.step_inputs(u_a, u_p, T)
        out.append(plant._x)
    return out


@pytest.mark.parametrize("mass", ["12:16:90", "10", "10,12@30.05,16@60.2"])
def test_fast_matches_rk4_reference_over_90s(mass: str) -> None:
    sched = MassSchedule.parse(mass)
    fast = TorquePlant(P, sched, PAPER_IC_PROJECTED, method="fast")
    ref = TorquePlant(P, sched, PAPER_IC_PROJECTED, method="rk4")
    a = _closed_ish_loop(fast, 7)
    b = _closed_ish_loop(ref, 7)
    pos_err = max(math.hypot(p[0] - q[0], p[1] - q[1]) for p, q in zip(a, b))
    other_err = max(abs(u - v) for p, q in zip(a, b) for u, v in zip(p[2:], q[2:]))
    # the brief's goal is 1e-6 m; measured ~1e-12 on this loop
    assert pos_err < 1e-8
    assert other_err < 1e-8
    assert fast.t == pytest.approx(90.0) and ref.t == pytest.approx(90.0)
    # the run really moved: not a trivial agreement
    assert max(math.hypot(p[0] - a[0][0], p[1] - a[0][1]) for p in a) > 1.0


def test_fast_is_exact_for_constant_mass_closed_forms() -> None:
    sched = MassSchedule.constant(12.0)
    # pure translation with constant u_P: x = x0 + v0 t + pi u_P t^2 / 2 along the heading
    th = 0.7
    s = integrate_zoh_fast((1.0, 2.0, th, 0.1 * math.cos(th), 0.1 * math.sin(th), 0.0), 0.4, 0.4, 0.0, T, P, sched)
    d = 0.1 * T + 0.5 * P.pi_for_mass(12) * 0.8 * T * T
    assert s[0] == pytest.approx(1.0 + d * math.cos(th), abs=1e-14)
    assert s[1] == pytest.approx(2.0 + d * math.sin(th), abs=1e-14)
    # torque-free turning: exact circle
    v, om = 0.4, 1.5
    s = integrate_zoh_fast((0.0, 0.0, 0.0, v, 0.0, om), 0.0, 0.0, 0.0, T, P, sched)
    assert s[0] == pytest.approx(v / om * math.sin(om * T), abs=1e-12)
    assert s[1] == pytest.approx(v / om * (1 - math.cos(om * T)), abs=1e-12)
    assert s[2] == pytest.approx(om * T, abs=1e-15)


def test_fast_and_rk4_single_sample_with_sideslip_and_ramp() -> None:
    sched = MassSchedule.ramp(12, 16, 90)
    a = integrate_zoh_fast(PAPER_IC_RAW, 1.3, -0.8, 40.0, T, P, sched)
    b = integrate_zoh_rk4(PAPER_IC_RAW, 1.3, -0.8, 40.0, T, P, sched, h=1e-4)
    assert max(abs(u - v) for u, v in zip(a, b)) < 1e-10
    assert lateral_speed(a) == pytest.approx(lateral_speed(PAPER_IC_RAW), abs=1e-12)


def test_plant_state_readouts_and_validation() -> None:
    pl = TorquePlant(P, MassSchedule.parse("12:16:90"), PAPER_IC_PROJECTED)
    assert pl.mass_kg == 12 and pl.alpha == pytest.approx(P.alpha * 10 / 12) and pl.pi == pytest.approx(P.pi / 1.2)
    before = pl.state
    with pytest.raises(ValueError, match="finite"):
        pl.step(float("nan"), 0.0, T)
    with pytest.raises(ValueError, match="positive"):
        pl.step(0.0, 0.0, 0.0)
    assert pl.state == before and pl.t == 0.0
    pl.step(0.5, 0.1, T)
    assert pl.t == pytest.approx(T)
    assert pl.applied_torques.right == 0.5 and pl.applied_torques.left == 0.1
    wl, wr = pl.wheel_speeds
    assert (wl + wr) / 2 == pytest.approx(pl.v) and (wr - wl) / P.axle_distance_m == pytest.approx(pl.state[5])
    assert -math.pi < pl.state[2] <= math.pi
    with pytest.raises(ValueError, match="6 finite"):
        TorquePlant(state=(0, 0, 0))
    with pytest.raises(ValueError, match="method"):
        TorquePlant(method="euler")  # type: ignore[arg-type]


def test_theta_keeps_unwrapped_and_torque_clamp_optional() -> None:
    pl = TorquePlant(P, state=(0, 0, 3.0, 0, 0, 2.0))
    pl.step(0, 0, 1.0)
    assert pl.theta_unwrapped == pytest.approx(5.0)
    assert pl.state[2] == pytest.approx(5.0 - 2 * math.pi)
    cl = TorquePlant(P, clamp_torque=True)
    cl.step(10.0, -10.0, T)
    assert cl.applied_torques == (-P.max_wheel_torque_nm, P.max_wheel_torque_nm)
