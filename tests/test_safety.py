"""State machine, latches and limiter of p3dx_rt.safety, driven by an injected clock."""

from __future__ import annotations

import itertools
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from support.clock import VirtualClock

from p3dx_rt.safety import (
    LEGAL_TRANSITIONS,
    CommandRejected,
    IllegalTransition,
    SafetyLimits,
    SafetySupervisor,
    SafetyTimeouts,
    ServiceState,
    VelocityLimiter,
)

S = ServiceState


def make(**kw) -> tuple[SafetySupervisor, VirtualClock, list, list]:
    clock = VirtualClock()
    transitions: list = []
    events: list = []
    sup = SafetySupervisor(
        SafetyLimits(),
        SafetyTimeouts(),
        clock=clock,
        on_transition=transitions.append,
        on_event=lambda k, d: events.append((k, d)),
        **kw,
    )
    return sup, clock, transitions, events


def feed(sup: SafetySupervisor, clock: VirtualClock, v: float = 0.0, omega: float = 0.0, **kw) -> None:
    args = dict(v=v, omega=omega, stall=False, bumpers=0, battery_v=12.5)
    args.update(kw)
    sup.on_robot_state(clock.t, **args)


def settle(sup: SafetySupervisor, clock: VirtualClock, span: float = 0.3) -> None:
    """Zero-velocity SIPs every 0.1 s over `span` (what "at rest" needs)."""
    t_end = clock.t + span
    while clock.t < t_end:
        clock.t += 0.1
        feed(sup, clock)


def connected(**kw) -> tuple[SafetySupervisor, VirtualClock, list, list]:
    sup, clock, trs, evs = make(**kw)
    sup.on_connecting()
    feed(sup, clock)
    sup.on_connected()
    return sup, clock, trs, evs


def test_state_values_are_the_contract() -> None:
    assert [s.value for s in ServiceState] == [
        "DISCONNECTED",
        "CONNECTING",
        "IDLE",
        "READY",
        "RUNNING",
        "STOPPING",
        "ESTOP",
        "FAULT",
    ]
    assert all(s.name == s.value for s in ServiceState)
    assert str(S.RUNNING) == "RUNNING"


def test_happy_path_is_logged_with_reasons_and_times() -> None:
    sup, clock, trs, _ = connected()
    clock.t += 1
    sup.arm()
    clock.t += 1
    sup.start_trajectory(owner="op")
    assert sup.state is S.RUNNING and sup.motion_allowed
    sup.stop()
    assert sup.state is S.STOPPING
    feed(sup, clock, v=0.2)
    sup.check(clock.t)
    assert sup.state is S.STOPPING  # still moving
    feed(sup, clock, v=0.0)
    sup.check(clock.t)
    assert sup.state is S.STOPPING  # one zero SIP is not "at rest" yet (a servo may ring through zero)
    settle(sup, clock)
    sup.check(clock.t)
    assert sup.state is S.READY
    path = [(t.old, t.new) for t in trs]
    assert path == [
        (S.DISCONNECTED, S.CONNECTING),
        (S.CONNECTING, S.IDLE),
        (S.IDLE, S.READY),
        (S.READY, S.RUNNING),
        (S.RUNNING, S.STOPPING),
        (S.STOPPING, S.READY),
    ]
    assert trs[2].t == 101.0 and trs[3].t == 102.0
    assert all(t.reason for t in trs)
    assert trs[0].as_dict()["from"] == "DISCONNECTED"


@pytest.mark.parametrize(
    "old,new", [(a, b) for a, b in itertools.product(ServiceState, ServiceState) if b not in LEGAL_TRANSITIONS[a]]
)
def test_every_illegal_transition_is_refused_and_changes_nothing(old: ServiceState, new: ServiceState) -> None:
    sup, _, trs, _ = make()
    sup.state = old
    with pytest.raises(IllegalTransition) as ei:
        sup.transition(new, "test")
    assert old.value in ei.value.reason and new.value in ei.value.reason
    assert sup.state is old and trs == []


def test_no_direct_path_from_idle_or_fault_into_running() -> None:
    assert S.RUNNING not in LEGAL_TRANSITIONS[S.IDLE]
    assert S.RUNNING not in LEGAL_TRANSITIONS[S.FAULT]
    assert S.RUNNING not in LEGAL_TRANSITIONS[S.ESTOP]
    # the only way into RUNNING is from READY
    assert [a for a in ServiceState if S.RUNNING in LEGAL_TRANSITIONS[a]] == [S.READY]


def test_commands_refused_with_reason_in_wrong_states() -> None:
    sup, clock, trs, evs = make()
    for cmd in (sup.arm, lambda: sup.start_trajectory("x"), lambda: sup.teleop(0.1, 0), sup.reset):
        with pytest.raises(CommandRejected):
            cmd()
    assert sup.state is S.DISCONNECTED and trs == []
    assert [k for k, _ in evs] == ["rejected"] * 4
    sup, clock, trs, evs = connected()
    with pytest.raises(CommandRejected, match="arm first"):
        sup.start_trajectory("x")
    with pytest.raises(CommandRejected, match="nothing to reset"):
        sup.reset()
    sup.arm()
    sup.start_trajectory("x")
    with pytest.raises(CommandRejected, match="stop first"):
        sup.disarm()
    with pytest.raises(CommandRejected, match="trajectory is running"):
        sup.teleop(0.1, 0.0)
    assert sup.counters.rejected == 4


def test_gate_is_zero_unless_running_and_limits_when_running() -> None:
    sup, clock, _, _ = connected()
    assert sup.gate(0.5, 0.5, 0.3) == (0.0, 0.0)
    sup.arm()
    assert sup.gate(0.5, 0.5, 0.3) == (0.0, 0.0)
    sup.teleop(5.0, 5.0)
    v, w = sup.gate(5.0, 5.0, 0.3)
    assert v == pytest.approx(0.3)  # accel 1 m/s^2 over 0.3 s
    for _ in range(10):
        v, w = sup.gate(5.0, 5.0, 0.3)
    assert v == pytest.approx(0.75) and w == pytest.approx(math.radians(100))
    assert sup.gate(float("nan"), 0.0, 0.3) == (0.0, 0.0)


def test_estop_latches_and_reset_requires_rest_and_never_resumes() -> None:
    sup, clock, trs, evs = connected()
    sup.arm()
    sup.start_trajectory("op")
    feed(sup, clock, v=0.4)
    r = sup.estop("test")
    assert r["latched"] and sup.state is S.ESTOP and not sup.motion_allowed
    assert sup.gate(0.4, 0.0, 0.3) == (0.0, 0.0)
    for cmd in (sup.arm, lambda: sup.start_trajectory("op"), lambda: sup.teleop(0.1, 0.0)):
        with pytest.raises(CommandRejected, match="e-stop latched"):
            cmd()
    with pytest.raises(CommandRejected, match="not at rest"):
        sup.reset()
    assert sup.state is S.ESTOP and sup.estop_latched
    feed(sup, clock, v=0.0)
    with pytest.raises(CommandRejected, match="not at rest"):
        sup.reset()  # crossing zero once is not rest
    feed(sup, clock, v=-0.05)
    settle(sup, clock, 0.2)
    with pytest.raises(CommandRejected, match="not at rest"):
        sup.reset()
    settle(sup, clock, 0.1)
    sup.reset()
    assert sup.state is S.IDLE and not sup.estop_latched and sup.motion is None
    # the old trajectory is gone: a reset lands in IDLE (motors off) and needs arm + a new start
    assert not sup.motion_allowed
    assert ("estop", {"source": "test", "state": "ESTOP"}) in evs


def test_a_reset_while_standing_still_but_not_yet_long_enough_says_so() -> None:
    """Right after a stop the robot reads v = 0 before it has stood for rest_hold_s: the refusal
    must say how long it has stood and what it needs, not just print zeros."""
    sup, clock, _, _ = connected()
    sup.arm()
    feed(sup, clock, v=0.4)
    sup.estop("test")
    feed(sup, clock, v=0.0)
    feed(sup, clock, v=0.0)
    with pytest.raises(CommandRejected) as refused:
        sup.reset()
    hold = sup.limits.rest_hold_s
    assert "not at rest yet" in refused.value.reason and f"of the {hold:.2f} s" in refused.value.reason
    assert "rest_hold_s" in refused.value.reason and sup.state is S.ESTOP
    settle(sup, clock, hold + 0.1)
    sup.reset()
    assert not sup.estop_latched


def test_estop_survives_link_loss_and_reconnect() -> None:
    sup, clock, trs, _ = connected()
    sup.estop("zenoh")
    sup.on_link_lost("pty closed")
    # the latch dominates what the operator sees; the link state is reported beside it
    assert sup.state is S.ESTOP and sup.estop_latched and not sup.linked
    assert "link lost" in sup.fault_reason
    with pytest.raises(CommandRejected, match="not connected"):
        sup.reset()
    sup.on_connecting()  # the link supervisor reconnects underneath the latch
    assert sup.state is S.ESTOP
    feed(sup, clock)
    sup.on_connected()
    assert sup.state is S.ESTOP and sup.linked  # still latched after reconnecting
    with pytest.raises(CommandRejected):
        sup.arm()
    settle(sup, clock)
    sup.reset()
    assert sup.state is S.IDLE


def test_estop_while_disconnected_latches_for_the_next_connection() -> None:
    sup, clock, trs, _ = make()
    sup.estop("local")
    assert sup.state is S.ESTOP and sup.estop_latched and not sup.linked
    sup.on_connecting()
    feed(sup, clock)
    sup.on_connected()
    assert sup.state is S.ESTOP


def test_teleop_setpoint_timeout_is_a_latched_stop() -> None:
    sup, clock, _, evs = connected()
    sup.arm()
    sup.teleop(0.2, 0.0, owner="op")
    clock.t += 0.4
    sup.teleop(0.2, 0.0, owner="op")
    clock.t += 0.4
    feed(sup, clock, v=0.2)
    sup.check(clock.t)
    assert sup.state is S.RUNNING  # refreshed 0.4 s ago
    clock.t += 0.11
    sup.check(clock.t)
    assert sup.state is S.STOPPING and sup.stop_latch.startswith("teleop setpoint timeout")
    assert sup.gate(0.2, 0.0, 0.3) == (0.0, 0.0)
    settle(sup, clock)
    sup.check(clock.t)
    assert sup.state is S.READY
    with pytest.raises(CommandRejected, match="re-arm"):
        sup.teleop(0.2, 0.0)
    assert sup.arm()["cleared"].startswith("teleop")
    sup.teleop(0.2, 0.0)
    assert sup.state is S.RUNNING


def test_trajectory_lease_and_owner_lost() -> None:
    sup, clock, _, _ = connected()
    sup.arm()
    sup.start_trajectory(owner="op", token="t0k3n")
    for _ in range(5):
        clock.t += 0.9
        feed(sup, clock)
        assert sup.heartbeat("op", "t0k3n")["lease"] == "renewed"
        sup.check(clock.t)
    assert sup.state is S.RUNNING
    # neither another name nor the owner's name without its capability renews the lease
    for who, tok in (("intruder", None), ("op", None), ("op", "guess"), ("intruder", "t0k3n")):
        with pytest.raises(CommandRejected, match="owned by 'op'"):
            sup.heartbeat(who, tok)
    assert sup.counters.lease_refusals == 4
    clock.t += 1.01
    feed(sup, clock, v=0.2)
    sup.check(clock.t)
    assert sup.state is S.STOPPING and "lease" in sup.stop_latch
    # owner_lost
    sup, clock, _, _ = connected()
    sup.arm()
    sup.start_trajectory(owner="op")
    assert sup.owner_lost("someone-else")["stopped"] is False
    assert sup.state is S.RUNNING
    assert sup.owner_lost("op")["stopped"] is True
    assert sup.state is S.STOPPING and "owner lost" in sup.stop_latch


def test_trajectory_without_owner_has_no_lease() -> None:
    sup, clock, _, _ = connected()
    sup.arm()
    sup.start_trajectory(owner=None)
    clock.t += 0.3
    feed(sup, clock)
    sup.check(clock.t)
    assert sup.state is S.RUNNING


def test_stale_state_faults_and_rearm_needs_fresh_sip() -> None:
    sup, clock, trs, evs = connected()
    sup.arm()
    sup.start_trajectory()
    clock.t += 0.34
    sup.check(clock.t)
    assert sup.state is S.RUNNING
    clock.t += 0.02
    sup.check(clock.t)
    assert sup.state is S.FAULT and "stale" in sup.fault_reason
    assert sup.gate(0.3, 0, 0.3) == (0.0, 0.0)
    with pytest.raises(CommandRejected, match="fault not cleared"):
        sup.arm()
    feed(sup, clock)
    sup.arm()
    assert sup.state is S.READY and sup.motion is None
    assert sup.counters.stale_faults == 1


def test_link_loss_faults_and_reconnect_lands_idle() -> None:
    sup, clock, trs, evs = connected()
    sup.arm()
    sup.start_trajectory()
    sup.on_link_lost("EOF")
    assert sup.state is S.FAULT and sup.fault_reason == "link lost: EOF"
    with pytest.raises(CommandRejected):
        sup.arm()
    with pytest.raises(CommandRejected, match="not connected"):
        sup.reset()
    sup.transition(S.CONNECTING, "reconnect")
    sup.on_connect_failed("refused")
    assert sup.state is S.FAULT
    sup.transition(S.CONNECTING, "reconnect")
    feed(sup, clock)
    sup.on_connected()
    assert sup.state is S.IDLE and not sup.motion_allowed
    assert ("fault", {"reason": "link lost: EOF"}) in evs


def test_deadline_escalation_is_a_fault_rearmable() -> None:
    sup, clock, _, _ = connected()
    sup.arm()
    sup.start_trajectory()
    assert sup.on_deadline_escalation(3) is True
    assert sup.state is S.FAULT and "deadline" in sup.fault_reason
    assert sup.gate(0.3, 0.0, 0.3) == (0.0, 0.0)
    settle(sup, clock)  # re-arm after a fault only at rest
    sup.arm()
    assert sup.state is S.READY


@pytest.mark.parametrize("armed", [False, True])
def test_deadline_escalation_while_not_moving_is_reported_only(armed: bool) -> None:
    sup, clock, trs, evs = connected()
    if armed:
        sup.arm()
    before = sup.state
    assert sup.on_deadline_escalation(3) is False
    assert sup.state is before and sup.counters.deadline_escalations == 1
    assert any(k == "warning" and "deadline escalation" in d["reason"] for k, d in evs)


@pytest.mark.parametrize("kw,reason", [({"stall": True}, "stall"), ({"bumpers": 0x0004}, "bumper")])
def test_stall_and_bumper_stop(kw: dict, reason: str) -> None:
    sup, clock, _, _ = connected()
    sup.arm()
    sup.start_trajectory()
    feed(sup, clock, **kw)
    assert sup.state is S.STOPPING and reason in sup.stop_latch


def test_stall_stop_can_be_disabled() -> None:
    sup, clock, _, _ = connected(stop_on_stall=False)
    sup.arm()
    sup.start_trajectory()
    feed(sup, clock, stall=True)
    assert sup.state is S.RUNNING


def test_battery_warning_with_hysteresis() -> None:
    sup, clock, _, evs = connected()
    for v in (12.0, 11.4, 11.3, 11.6, 11.9):
        feed(sup, clock, battery_v=v)
    warnings = [d for k, d in evs if k == "warning"]
    assert len(warnings) == 1 and warnings[0]["battery_v"] == 11.4
    assert not sup.battery_low  # recovered above 11.8
    assert sup.counters.battery_warnings == 1


def test_stopping_settle_timeout() -> None:
    sup, clock, _, evs = connected()
    sup.arm()
    sup.start_trajectory()
    sup.stop()
    feed(sup, clock, v=0.3)
    clock.t += 3.1
    feed(sup, clock, v=0.3)
    sup.check(clock.t)
    assert sup.state is S.READY
    assert any(k == "warning" for k, _ in evs)


def test_shutdown_path() -> None:
    sup, clock, trs, _ = connected()
    sup.arm()
    sup.start_trajectory()
    sup.begin_shutdown()
    assert sup.state is S.STOPPING
    feed(sup, clock)
    sup.check(clock.t)
    assert sup.state is S.STOPPING  # shutting down: does not go back to READY
    sup.finish_shutdown()
    assert sup.state is S.DISCONNECTED


@given(st.lists(st.tuples(st.floats(-10, 10), st.floats(-10, 10)), min_size=1, max_size=40), st.floats(0.05, 1.0))
def test_limiter_invariants(cmds: list[tuple[float, float]], dt: float) -> None:
    lim = SafetyLimits()
    vl = VelocityLimiter(lim)
    pv = pw = 0.0
    for v, w in cmds:
        ov, ow = vl.apply(v, w, dt)
        assert abs(ov) <= lim.max_speed_m_s + 1e-12
        assert abs(ow) <= lim.max_turn_rate_rad_s + 1e-12
        # growth bounded by the accel limit; shrinking toward zero is never slowed
        if ov * pv < 0:
            assert abs(ov) <= lim.max_accel_m_s2 * dt + 1e-9
        elif abs(ov) > abs(pv):
            assert abs(ov - pv) <= lim.max_accel_m_s2 * dt + 1e-9
        if ow * pw < 0:
            assert abs(ow) <= lim.max_turn_accel_rad_s2 * dt + 1e-9
        elif abs(ow) > abs(pw):
            assert abs(ow - pw) <= lim.max_turn_accel_rad_s2 * dt + 1e-9
        if v == 0.0:
            assert ov == 0.0
        if w == 0.0:
            assert ow == 0.0
        pv, pw = ov, ow
