"""RobotParams validation and derived values; MassSchedule evaluation and parsing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from p3dx_rt.params import MassSchedule, RobotParams


def test_nominal_alpha_pi_match_the_notes() -> None:
    p = RobotParams()
    assert p.mass_kg == 10 and p.inertia_kgm2 == 0.0624 and p.wheel_radius_m == 0.0825 and p.axle_distance_m == 0.5
    assert p.alpha == pytest.approx(0.5 / (2 * 0.0624 * 0.0825))
    assert round(p.alpha, 2) == 48.56
    assert round(p.pi, 3) == 1.212
    assert p.trans_decel == p.trans_accel_m_s2 == 0.3
    assert p.rot_accel_rad_s2 == pytest.approx(math.radians(100))
    assert p.rot_decel_rad_s2 == pytest.approx(math.radians(100))
    assert p.rot_vel_max_rad_s == pytest.approx(math.radians(300))
    assert 2.0 <= p.max_wheel_torque_nm <= 4.0


@pytest.mark.parametrize(
    "field", ["mass_kg", "inertia_kgm2", "wheel_radius_m", "axle_distance_m", "max_wheel_torque_nm", "trans_accel_m_s2"]
)
@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_non_positive_or_non_finite_rejected_with_field_name(field: str, bad: float) -> None:
    with pytest.raises(ValidationError) as ei:
        RobotParams(**{field: bad})
    assert field in str(ei.value)


def test_extra_fields_rejected() -> None:
    with pytest.raises(ValidationError, match="mass_kgg"):
        RobotParams(mass_kgg=3)  # type: ignore[call-arg]


def test_with_mass_scales_inertia_and_alpha_pi() -> None:
    p = RobotParams()
    q = p.with_mass(16.0)
    assert q.mass_kg == 16.0
    assert q.inertia_kgm2 == pytest.approx(0.0624 * 1.6)
    assert q.alpha == pytest.approx(p.alpha * 10 / 16)
    assert q.pi == pytest.approx(p.pi * 10 / 16)
    assert p.alpha_for_mass(16.0) == pytest.approx(q.alpha)
    assert p.pi_for_mass(16.0) == pytest.approx(q.pi)
    # the notes' Sec. 6 erratum: dA in [8.09, 18.21], dP in [0.202, 0.455] for 12 -> 16 kg
    assert p.alpha - p.alpha_for_mass(12) == pytest.approx(8.09, abs=0.01)
    assert p.alpha - p.alpha_for_mass(16) == pytest.approx(18.21, abs=0.01)
    assert p.pi - p.pi_for_mass(12) == pytest.approx(0.202, abs=0.001)
    assert p.pi - p.pi_for_mass(16) == pytest.approx(0.455, abs=0.001)
    with pytest.raises(ValueError, match="positive"):
        p.with_mass(-1)
    assert p.mass_kg == 10  # unchanged (frozen)


def test_constant_ramp_steps_values() -> None:
    c = MassSchedule.parse("10")
    assert c.kind == "constant" and c.mass_at(0) == 10 and c.mass_at(1e6) == 10
    r = MassSchedule.parse("12:16", duration=90)
    assert r.kind == "ramp"
    assert r.mass_at(0) == 12 and r.mass_at(45) == pytest.approx(14) and r.mass_at(90) == 16 and r.mass_at(200) == 16
    r2 = MassSchedule.parse("12:16:90")
    assert r2 == r
    assert MassSchedule.parse(" 12 : 16 : 90 ") == r
    s = MassSchedule.parse("10, 12@30, 16@60")
    assert s.kind == "steps"
    assert [s.mass_at(t) for t in (0, 29.99, 30, 59, 60, 1000)] == [10, 10, 12, 12, 16, 16]
    ts = np.linspace(-1, 100, 1001)
    for sched in (c, r, s):
        assert np.allclose(sched.mass_many(ts), [sched.mass_at(t) for t in ts])
    a, p_ = r.alpha_pi_at(RobotParams(), 45.0)
    assert a == pytest.approx(RobotParams().alpha * 10 / 14) and p_ == pytest.approx(RobotParams().pi * 10 / 14)
    assert r.params_at(RobotParams(), 90).inertia_kgm2 == pytest.approx(0.0624 * 1.6)
    assert r.min_mass() == 12 and s.min_mass() == 10


@pytest.mark.parametrize(
    ("text", "msg"),
    [
        ("", "not understood"),
        ("abc", "not understood"),
        ("12:16", "duration"),
        ("12:16:0", "duration_s"),
        ("-3", "mass_kg"),
        ("0", "mass_kg"),
        ("12:-16:90", "end_mass_kg"),
        ("10,12@30,11@20", "increasing"),
        ("10,12-30", "bad step"),
        ("1:2:3:4", "not understood"),
        ("nan", "not understood"),
    ],
)
def test_bad_schedule_text_gives_clear_value_error(text: str, msg: str) -> None:
    with pytest.raises(ValueError, match=msg) as ei:
        MassSchedule.parse(text, duration=None)
    assert repr(text) in str(ei.value)


def test_inconsistent_schedule_fields_rejected() -> None:
    with pytest.raises(ValidationError, match="needs end_mass_kg"):
        MassSchedule(kind="ramp", mass_kg=12)
    with pytest.raises(ValidationError, match="only apply"):
        MassSchedule(kind="constant", mass_kg=12, end_mass_kg=16)
    with pytest.raises(ValidationError, match="positive"):
        MassSchedule.stepwise(10, [(1.0, -2.0)])
