"""Units, ARIA-style odometry (15-bit wrap) and SIP -> RobotState."""

from __future__ import annotations

import json
import math
from itertools import pairwise

import pytest
from conftest import DATA_DIR
from hypothesis import given
from hypothesis import strategies as st

from p3dx_rt.arcos import packets as p
from p3dx_rt.arcos.framing import StreamParser
from p3dx_rt.arcos.units import (
    ANGLE_CONV,
    Odometry,
    RobotUnits,
    sip_to_state,
    units_for_subclass,
    unwrap_delta15,
)
from p3dx_rt.model import wrap_angle
from p3dx_rt.state import RobotState

SH = units_for_subclass("p3dx-sh")
DX = units_for_subclass("P3DX")


def _vector_sip() -> p.Sip:
    vectors = json.loads((DATA_DIR / "arcos-vectors.json").read_text())
    (vec,) = [v for v in vectors if "xpos" in v["fields"]]
    return p.decode_sip(StreamParser(None).feed(bytes.fromhex(vec["hex"]))[0]), vec["fields"]


def test_subclass_factors() -> None:
    assert SH.dist_conv == 1.0 and DX.dist_conv == 0.485 and DX.subclass == "p3dx"
    for u in (SH, DX):
        assert u.angle_conv == pytest.approx(2 * math.pi / 4096) and u.vel2_divisor == 20
        assert u.diff_conv == 0.0056 and u.vel_conv == 1.0 and u.range_conv == 1.0
    with pytest.raises(ValueError, match="unknown robot subclass 'p3at'"):
        units_for_subclass("p3at")
    with pytest.raises(AttributeError):
        SH.dist_conv = 2.0  # type: ignore[misc]


def test_conversions() -> None:
    assert DX.pos_to_m(1000) == pytest.approx(0.485)
    assert SH.heading_to_rad(1024) == pytest.approx(math.pi / 2)
    assert SH.heading_to_rad(2048) == pytest.approx(math.pi)  # (-pi, pi]
    assert SH.heading_to_rad(-2048) == pytest.approx(math.pi)
    assert SH.heading_to_rad(3072) == pytest.approx(-math.pi / 2)  # 0..4095 range works too
    assert SH.rotvel_to_rad_s(32) == pytest.approx(math.radians(3.2))
    assert SH.compass_to_deg(45) == 90
    assert SH.omega_from_wheels(190, 210) == pytest.approx(math.radians(3.2086), abs=1e-5)
    assert DX.m_to_pos(0.485) == 1000 and DX.m_to_pos(-0.485) == -1000
    assert SH.m_to_pos(40.0) == 40000 - 65536  # int16 wrap on the wire
    assert SH.rad_to_heading(math.pi / 2) == 1024 and SH.rad_to_heading(-math.pi / 2) == -1024
    assert SH.m_s_to_vel(0.2) == 200 and SH.m_s_to_vel(100.0) == 32767
    assert SH.rad_s_to_rotvel(math.radians(3.2)) == 32
    assert SH.m_to_range(5.0) == 5000 and SH.deg_to_compass(90) == 45 and SH.deg_to_compass(359) == 0


def test_vector_sip_to_state() -> None:
    sip, f = _vector_sip()
    d = f["derived"]
    st_ = sip_to_state(sip, SH, Odometry(SH), t=12.5, seq=7)
    assert isinstance(st_, RobotState) and (st_.t, st_.seq) == (12.5, 7)
    assert st_.x == pytest.approx(1.0) and st_.y == pytest.approx(d["y_delta_from_0_after_wrap_fix"] / 1000)
    assert math.degrees(st_.theta) == pytest.approx(d["heading_deg_exact_2pi_over_4096"])
    assert st_.v == pytest.approx(d["trans_vel_mm_s"] / 1000)
    assert math.degrees(st_.omega) == pytest.approx(d["rotvel_from_field_deg_s"])
    assert (st_.v_left, st_.v_right) == (pytest.approx(0.19), pytest.approx(0.21))
    assert st_.battery_v == pytest.approx(13.0)
    assert st_.motors_enabled is d["motors_enabled"] and st_.estop_pressed is d["estop_bit5"]
    assert st_.moving and st_.flags == 31 and st_.fault_flags == 0
    assert st_.sonar == ((0, 1.5), (3, 2.5), (4, 0.65))
    assert not st_.stalled and not st_.bumped
    # Without ROTVEL, omega comes from the wheel difference and DiffConvFactor.
    from dataclasses import replace

    no_rot = replace(sip, rotvel=None, fault_flags=None)
    s2 = sip_to_state(no_rot, SH, Odometry(SH), 0.0, 0)
    assert math.degrees(s2.omega) == pytest.approx(d["rotvel_if_field_absent_deg_s"], abs=1e-4)
    assert s2.fault_flags is None
    # y delta from an earlier SIP at 0 goes through the wrap rule: -500, not +32268.
    odo = Odometry(SH)
    odo.update(p.Sip())
    assert odo.update(sip)[1] == pytest.approx(-0.5)
    assert st_.as_dict()["sonar"][0] == [0, 1.5]


def test_p3dx_scaling_of_state() -> None:
    sip = p.Sip(xpos=2000, ypos=-1000, l_vel=-100, r_vel=100, battery=125, sonar=((2, 700),))
    s = sip_to_state(sip, DX, Odometry(DX), 0.0, 0)
    assert s.x == pytest.approx(0.97) and s.y == pytest.approx(-0.485)
    assert s.v == 0.0 and s.omega == pytest.approx(100 * 0.0056) and s.battery_v == pytest.approx(12.5)
    assert s.moving and not s.motors_enabled


def test_odometry_wraps_across_15_bits() -> None:
    odo = Odometry(SH)
    xs = []
    # Drive forward from 32000 to 33600 in 400-unit steps; the wire wraps at 32768 (15 bits).
    for x in range(32000, 34000, 400):
        xs.append(odo.update(p.Sip(xpos=x & 0xFFFF))[0])
    assert xs[0] == pytest.approx(_sext_m(32000))
    assert [round((b - a) * 1000) for a, b in pairwise(xs)] == [400] * 4
    # Backwards through zero with int16 two's-complement positions.
    odo.reset()
    ys = [odo.update(p.Sip(ypos=y))[1] for y in (300, 0, -300, -600)]
    assert ys == pytest.approx([0.3, 0.0, -0.3, -0.6])
    assert odo.count == 4


def _sext_m(v: int) -> float:
    v &= 0x7FFF
    return (v - 0x8000 if v & 0x4000 else v) / 1000


def test_unwrap_rule_matches_aria_threshold() -> None:
    assert unwrap_delta15(100, 32700) == 168
    assert unwrap_delta15(32700, 100) == -168
    assert unwrap_delta15(4096, 0) == 4096  # exactly 4096: not wrapped
    assert unwrap_delta15(4097, 0) == 4097 - 32768  # a jump > 4096 is read as a wrap (the SETO trap)


@given(st.integers(-30000, 30000), st.lists(st.integers(-4096, 4096), max_size=40))
def test_odometry_tracks_any_path_with_small_steps(start: int, steps: list[int]) -> None:
    odo = Odometry(SH)
    true_x = max(-16000, min(16000, start))  # first SIP is read as a signed 15-bit value
    odo.update(p.Sip(xpos=true_x))
    for s in steps:
        true_x += s
        x, _, _ = odo.update(p.Sip(xpos=((true_x + 0x8000) & 0xFFFF) - 0x8000))
        assert x == pytest.approx(true_x / 1000)


@given(st.floats(-50, 50))
def test_heading_round_trip(rad: float) -> None:
    back = SH.heading_to_rad(SH.rad_to_heading(rad))
    assert abs(wrap_angle(back - rad)) <= ANGLE_CONV / 2 + 1e-9
    assert -math.pi < back <= math.pi


def test_robot_state_is_frozen_and_slotted() -> None:
    s = RobotState(t=0.0, seq=0)
    with pytest.raises(AttributeError):
        s.x = 1.0  # type: ignore[misc]
    assert not hasattr(s, "__dict__")
    u = RobotUnits("x", 1.0)
    with pytest.raises(AttributeError):
        u.dist_conv = 2.0  # type: ignore[misc]
    assert not hasattr(u, "__dict__")


@given(
    st.sampled_from([0x32, 0x33]),
    st.integers(-32768, 32767),
    st.integers(-32768, 32767),
    st.integers(0, 4095),
    st.integers(-1500, 1500),
    st.integers(-1500, 1500),
    st.integers(0, 0xFFFF),
    st.integers(0, 0xFFFF),
    st.one_of(st.none(), st.integers(-3000, 3000)),
    st.sampled_from(["p3dx-sh", "p3dx"]),
)
def test_sip_to_state_agrees_with_the_units_and_the_sips_own_properties(
    kind: int, x: int, y: int, th: int, lv: int, rv: int, sb: int, flags: int, rotvel: int | None, sub: str
) -> None:
    """The hot path writes the conversions out; every field must be what the named ones give."""
    from p3dx_rt.arcos.packets import Sip
    from p3dx_rt.arcos.units import Odometry, sip_to_state, units_for_subclass
    from p3dx_rt.model import wrap_angle

    u = units_for_subclass(sub)
    sip = Sip(
        type=kind,
        xpos=x,
        ypos=y,
        thpos=th,
        l_vel=lv,
        r_vel=rv,
        battery=120,
        stall_bumpers=sb,
        flags=flags,
        rotvel=rotvel,
        sonar=((0, 1200), (5, 300)),
    )
    s = sip_to_state(sip, u, Odometry(u), 1.0, 1)
    odo = Odometry(u)
    odo.update(sip)
    ex, ey, eth = odo.pose
    assert (s.x, s.y, s.theta) == (ex, ey, eth) and eth == wrap_angle(u.heading_to_rad(th))
    assert (s.v_left, s.v_right) == (u.vel_to_m_s(lv), u.vel_to_m_s(rv))
    omega = u.rotvel_to_rad_s(rotvel) if rotvel is not None else u.omega_from_wheels(lv, rv)
    assert s.omega == omega
    assert (s.motors_enabled, s.stall_left, s.stall_right, s.estop_pressed) == (
        sip.motors_enabled,
        sip.stall_left,
        sip.stall_right,
        sip.estop_pressed,
    )
    assert (s.bumpers_front, s.bumpers_rear) == (sip.bumpers_front, sip.bumpers_rear)
    assert s.moving == (sip.moving or lv != 0 or rv != 0 or bool(rotvel))
    assert s.sonar == tuple((n, u.range_to_m(r)) for n, r in sip.sonar)
