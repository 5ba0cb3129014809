"""The SIP plausibility check on its own: pure, time passed in (the client's use is in test_client)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from p3dx_rt.arcos.packets import ConfigPacket, Sip
from p3dx_rt.arcos.plausibility import MotionBounds, SipPlausibility, Verdict
from p3dx_rt.arcos.units import units_for_subclass

U = units_for_subclass("p3dx-sh")  # 1 mm per position unit, 1 mm/s per wheel unit


def sip(x: int = 0, y: int = 0, th: int = 0, lv: int = 0, rv: int = 0, rotvel: int | None = None) -> Sip:
    return Sip(xpos=x, ypos=y, thpos=th, l_vel=lv, r_vel=rv, rotvel=rotvel)


def checker(**kw: object) -> SipPlausibility:
    return SipPlausibility(U, cycle_s=0.1, **kw)  # type: ignore[arg-type]


def test_a_robot_driving_at_its_speed_is_accepted_every_cycle() -> None:
    p = checker()
    for k in range(100):  # 500 mm/s straight ahead
        assert p.check(sip(x=50 * k, lv=500, rv=500), 0.1 * k) is Verdict.ACCEPT
    assert p.refused == 0 and p.run == 0


def test_a_teleport_is_refused_and_the_link_stays_up() -> None:
    p = checker()
    assert p.check(sip(x=0), 0.0) is Verdict.ACCEPT
    assert p.check(sip(x=3000), 0.1) is Verdict.REFUSE  # 3 m in 100 ms from rest
    assert p.refused == 1 and p.run == 1 and "pose jump" in p.first_refusal
    assert p.check(sip(x=10), 0.2) is Verdict.ACCEPT  # judged against the last accepted SIP
    assert p.run == 0 and p.first_refusal == ""


def test_a_turn_beyond_what_the_robot_can_do_is_refused() -> None:
    p = checker()
    p.check(sip(th=0), 0.0)
    assert p.check(sip(th=1024), 0.1) is Verdict.REFUSE  # 90 deg in 100 ms from rest


@pytest.mark.parametrize(
    ("bad", "why"),
    [
        (sip(lv=-32768), "left wheel speed"),
        (sip(rv=5000), "right wheel speed"),
        (sip(rotvel=30000), "turn rate"),
    ],
)
def test_a_value_no_p3dx_can_report_is_refused_even_as_the_first_sip(bad: Sip, why: str) -> None:
    p = checker()
    assert p.check(bad, 0.0) is Verdict.REFUSE
    assert why in p.first_refusal


def test_consistent_sips_away_from_the_last_one_are_a_real_jump_rebased_after_three() -> None:
    p = checker(rebase_after=3)
    p.check(sip(x=0), 0.0)
    assert p.check(sip(x=5000), 0.1) is Verdict.REFUSE
    assert p.check(sip(x=5000), 0.2) is Verdict.REFUSE
    assert p.check(sip(x=5000), 0.3) is Verdict.REBASE
    assert p.rebases == 1 and p.refused == 0  # the three were the robot's, after all
    assert p.check(sip(x=5010), 0.4) is Verdict.ACCEPT


def test_inconsistent_suspects_start_over_and_absurd_values_never_rebase() -> None:
    p = checker(rebase_after=3, refuse_limit=100)
    p.check(sip(x=0), 0.0)
    for k, x in enumerate((5000, 9000, 13000, 17000)):  # each far from the one before
        assert p.check(sip(x=x), 0.1 * (k + 1)) is Verdict.REFUSE
    for k in range(10):
        assert p.check(sip(x=20000, lv=-32768), 1.0 + 0.1 * k) is Verdict.REFUSE
    assert p.rebases == 0


def test_a_run_of_refused_sips_faults_once_with_the_first_reason() -> None:
    p = checker(refuse_limit=5)
    p.check(sip(), 0.0)
    verdicts = [p.check(sip(lv=9999), 0.1 * (k + 1)) for k in range(5)]
    assert verdicts == [Verdict.REFUSE] * 4 + [Verdict.FAULT]
    assert p.faults == 1 and "5 implausible SIPs in a row" in p.fault_reason and "left wheel" in p.fault_reason


def test_forget_judges_the_next_sip_on_its_own() -> None:
    p = checker()
    p.check(sip(x=0), 0.0)
    p.forget()
    assert p.check(sip(x=20000), 0.1) is Verdict.ACCEPT


def test_bunched_arrivals_do_not_shrink_the_interval() -> None:
    p = checker()
    p.check(sip(x=0, lv=500, rv=500), 0.0)
    # two SIPs 1 ms apart on our side (OS buffering) still left the robot one cycle apart
    assert p.check(sip(x=50, lv=500, rv=500), 0.001) is Verdict.ACCEPT


def test_bounds_come_from_config_tops_capped_with_a_margin() -> None:
    b = MotionBounds.from_config(ConfigPacket(trans_vel_top=1000, rot_vel_top=9999, trans_accel_top=0))
    assert (b.v, b.w, b.a) == (1500.0, 750.0, 3000.0)  # 1000 x 1.5; 500 cap x 1.5; unknown -> cap
    p = checker(bounds=b)
    assert p.check(sip(lv=1400, rv=1400), 0.0) is Verdict.ACCEPT
    assert p.check(sip(x=140, lv=1600, rv=1600), 0.1) is Verdict.REFUSE


def test_refuse_limit_is_validated() -> None:
    with pytest.raises(ValueError, match="refuse_limit"):
        checker(refuse_limit=0)


@settings(max_examples=150, deadline=None)
@given(
    accel=st.lists(st.floats(-1.5, 1.5), min_size=5, max_size=60),
    turn=st.lists(st.floats(-3.0, 3.0), min_size=5, max_size=60),
    jitter=st.lists(st.floats(0.0, 0.03), min_size=5, max_size=60),
)
def test_any_drivable_motion_is_always_accepted(accel: list[float], turn: list[float], jitter: list[float]) -> None:
    """A robot within its limits (|v| <= 1.5 m/s, |a| <= 1.5 m/s^2, |w| <= 200 deg/s) is never refused,
    whatever the OS does to arrival times; wraparound of the 15-bit position words included."""
    p = checker()
    x = y = th = v = w = 0.0
    x, y = 32000.0, -32000.0  # near the 15-bit wrap
    for k in range(min(len(accel), len(turn), len(jitter))):
        v = max(-1500.0, min(1500.0, v + 1000.0 * accel[k] * 0.1))
        w = max(-3.4, min(3.4, w + turn[k] * 0.1))
        th += w * 0.1
        x += v * 0.1 * math.cos(th)
        y += v * 0.1 * math.sin(th)
        wheel = round(v)
        s = Sip(
            xpos=int(round(x)) & 0xFFFF,
            ypos=int(round(y)) & 0xFFFF,
            thpos=round(th / U.angle_conv) % 4096,
            l_vel=wheel,
            r_vel=wheel,
            rotvel=round(math.degrees(w) / U.rotvel_conv),
        )
        assert p.check(s, 0.1 * k + jitter[k]) is Verdict.ACCEPT, (k, v, w)
