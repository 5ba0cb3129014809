"""Refusal codes, at the source and on the wire: every kind of refusal the SDK tells apart (`.code`,
`.owner`) is set where the rule refuses, not guessed from the text, and a refusal changes nothing.
The same over real Zenoh is in test_sdk.py (`test_refusals_carry_their_code_and_owner_as_fields_*`)."""

from __future__ import annotations

import json
import math
from collections.abc import Callable

import pytest
from support.clock import VirtualClock

from p3dx_rt import schemas as S
from p3dx_rt.authority import LOCAL, Authority, AuthorityRefused, Front, Principal, Refusal, anonymous
from p3dx_rt.safety import CommandRejected, SafetyLimits, SafetySupervisor, SafetyTimeouts, ServiceState
from p3dx_rt.sdk.errors import RobotRefused
from p3dx_rt.services.remote.client import Reply
from p3dx_rt.services.runtime.trajectory_prep import prepare_trajectory
from p3dx_rt.services.zenoh.outbound import refusal_body

ALICE = Principal(Front.ZENOH, "alice", True, "session tag a")
BOB = Principal(Front.ZENOH, "bob", True, "session tag b")
NODE = Principal(Front.ROS2, "/teleop", True, "gid 01")


def _ready() -> tuple[SafetySupervisor, VirtualClock]:
    clock = VirtualClock()
    sup = SafetySupervisor(SafetyLimits(), SafetyTimeouts(), clock=clock)
    sup.on_connecting()
    sup.on_robot_state(clock.t, v=0.0, omega=0.0, stall=False, bumpers=0, battery_v=12.5)
    sup.on_connected()
    for _ in range(4):
        clock.t += 0.1
        sup.on_robot_state(clock.t, v=0.0, omega=0.0, stall=False, bumpers=0, battery_v=12.5)
    sup.arm()
    return sup, clock


def _refused(fn: Callable[[], object], sup: SafetySupervisor) -> CommandRejected:
    before = (sup.state, sup.lease, sup.stop_latch, sup.estop_latched)
    with pytest.raises(CommandRejected) as ei:
        fn()
    assert (sup.state, sup.lease, sup.stop_latch, sup.estop_latched) == before, "a refusal changed something"
    return ei.value


def test_a_running_motion_refuses_with_busy_or_lease_mismatch_and_names_its_holder() -> None:
    sup, _ = _ready()
    sup.start_trajectory("alice", "t" * 32)
    for fn, code in [
        (lambda: sup.start_trajectory("alice", "u" * 32), Refusal.BUSY),
        (lambda: sup.teleop(0.1, 0.0, "alice", "t" * 32), Refusal.BUSY),
        (lambda: sup.heartbeat("alice", "forged"), Refusal.LEASE_MISMATCH),
        (lambda: sup.heartbeat("mallory", None), Refusal.LEASE_MISMATCH),
        (lambda: sup.release("forged"), Refusal.LEASE_MISMATCH),
    ]:
        exc = _refused(fn, sup)
        assert (exc.code, exc.owner) == (code, "alice"), exc.reason


def test_latches_blockers_state_and_bad_setpoints_have_their_own_codes() -> None:
    sup, clock = _ready()
    assert _refused(lambda: sup.teleop(math.nan, 0.0, "alice", "t"), sup).code is Refusal.INVALID
    sup.on_robot_state(clock.t, v=0.0, omega=0.0, stall=False, bumpers=0x0100, battery_v=12.5)
    assert _refused(lambda: sup.start_trajectory("alice", "t"), sup).code is Refusal.BLOCKED
    sup.on_robot_state(clock.t, v=0.0, omega=0.0, stall=False, bumpers=0, battery_v=12.5)
    sup.stop("operator")
    assert _refused(lambda: sup.start_trajectory("alice", "t"), sup).code is Refusal.STOP_LATCHED
    sup.estop("panel")
    for fn in (sup.arm, lambda: sup.start_trajectory("alice", "t")):
        exc = _refused(fn, sup)
        assert (exc.code, exc.owner) == (Refusal.ESTOP_LATCHED, None)
    assert sup.state is ServiceState.ESTOP
    assert _refused(sup.disarm, sup).code is Refusal.STATE


def test_the_authority_rules_name_the_holder() -> None:
    auth = Authority()
    with pytest.raises(AuthorityRefused) as anon:
        auth.check_motion("teleop", anonymous(Front.ZENOH, claimed="alice"), None)
    assert (anon.value.code, anon.value.owner) == (Refusal.ANONYMOUS, None)
    for holder, name in [(ALICE, "alice"), (NODE, "ros2:/teleop"), (LOCAL, "local:local")]:
        with pytest.raises(AuthorityRefused) as other:
            auth.check_motion("start_trajectory", BOB, holder.key, holder=holder)
        assert (other.value.rule, other.value.code, other.value.owner) == ("not_owner", Refusal.NOT_OWNER, name)
    auth.on_estop(ALICE, "zenoh query", 0.0)
    with pytest.raises(AuthorityRefused) as latcher:
        auth.check_reset(BOB, estop_latched=True)
    assert (latcher.value.code, latcher.value.owner) == (Refusal.NOT_LATCHER, "alice")


@pytest.mark.parametrize(
    "spec",
    [
        {"type": "spiral"},
        {"type": "circle", "radius": -1.0},
        {"type": "line", "speed": 4.0, "profile": "none"},  # beyond the service's speed limit
    ],
)
def test_a_bad_or_infeasible_trajectory_is_invalid(spec: dict[str, object]) -> None:
    with pytest.raises(CommandRejected) as ei:
        prepare_trajectory(spec, SafetyLimits())
    assert ei.value.code is Refusal.INVALID and ei.value.owner is None


def test_the_wire_body_keeps_the_old_fields_and_adds_code_and_owner() -> None:
    busy = json.loads(
        refusal_body(
            "trajectory", CommandRejected("robot owned by 'alice'", code=Refusal.BUSY, owner="alice")
        ).to_json()
    )
    assert {k: busy[k] for k in ("ok", "command", "reason", "errors", "code", "owner")} == {
        "ok": False,
        "command": "trajectory",
        "reason": "robot owned by 'alice'",
        "errors": [],
        "code": "busy",
        "owner": "alice",
    }
    bad = json.loads(refusal_body("teleop", S.PayloadError("v_m_s: not a number", [{"loc": ["v_m_s"]}])).to_json())
    assert (bad["code"], bad["owner"], bad["errors"]) == ("invalid", None, [{"loc": ["v_m_s"]}])
    long = refusal_body("x", CommandRejected("r", code=Refusal.NOT_OWNER, owner="o" * 500))
    assert long.owner == "o" * 200  # bounded like every other field
    assert refusal_body("status", RuntimeError("boom")).code is None  # not a refusal the service classified
    S.CommandError.model_validate(busy)  # what the service sends, its own schema accepts


def test_the_sdk_reads_the_fields_never_the_text() -> None:
    """A reason that names someone in the old wording yields no owner without the field, and the
    field wins over any text."""
    text_only = Reply(False, {"ok": False, "command": "trajectory", "reason": "robot owned by 'alice' (lease 1 s)"})
    assert (text_only.code, text_only.owner) == (None, None)
    fields = Reply(False, {"reason": "driven by zenoh:alice", "code": "not_owner", "owner": "bob"})
    exc = RobotRefused("start", fields.reason, fields.owner, fields.code)
    assert (exc.code, exc.owner) == ("not_owner", "bob")
    ok = Reply(True, {"ok": True, "result": {}, "code": "busy", "owner": "x"})
    assert (ok.code, ok.owner) == (None, None)  # an accepted command has no refusal fields
