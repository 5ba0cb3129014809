"""The authority rules (p3dx_rt/authority.py) and the seam (`RobotService.submit`), each rule with
the request that tries to break it: pure rules first, then the seam on a service driving the
in-process fake robot, checked on the ARCOS commands the robot received."""

from __future__ import annotations

from collections.abc import AsyncIterator

import pytest
from support import free_port, start_service, wait_for

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.authority import LOCAL, Authority, AuthorityRefused, Front, Principal, ResetPolicy, anonymous
from p3dx_rt.config import load_config
from p3dx_rt.drivers import fake as fr
from p3dx_rt.safety import ServiceState
from p3dx_rt.services.runtime import api

S = ServiceState
ALICE = Principal(Front.ZENOH, "alice", True, "session tag 0011223344556677")
BOB = Principal(Front.ZENOH, "bob", True, "session tag 8899aabbccddeeff")
MALLORY = anonymous(Front.ZENOH, claimed="alice")
ROS_A = Principal(Front.ROS2, "zid1/1", True, "node a")


# ---------------------------------------------------------------------- pure rules
def test_a_claimed_name_without_a_live_token_is_anonymous_and_never_the_same_principal() -> None:
    assert MALLORY.anonymous and MALLORY.key is None and ALICE.key == "zenoh:alice"
    assert "claiming 'alice'" in MALLORY.describe()
    assert Principal(Front.ROS2, "alice", True).key != ALICE.key  # same text, another front-end


@pytest.mark.parametrize("command", ["arm", "reset", "teleop"])
def test_anonymous_may_not_arm_reset_or_move(command: str) -> None:
    auth = Authority()
    with pytest.raises(AuthorityRefused, match=f"{command} refused: it came from an anonymous zenoh sender"):
        if command == "reset":
            auth.check_reset(MALLORY, estop_latched=True)
        elif command == "arm":
            auth.check_live("arm", MALLORY)
        else:
            auth.check_motion("teleop", MALLORY, None)
    assert sum(auth.refusals.values()) == 1


def test_only_the_owner_feeds_a_running_motion() -> None:
    auth = Authority()
    auth.check_motion("teleop", ALICE, ALICE.key)
    with pytest.raises(AuthorityRefused, match="driven by zenoh:alice") as ei:
        auth.check_motion("teleop", BOB, ALICE.key)
    assert ei.value.rule == "not_owner"


def test_reset_by_latcher_and_by_operator_policy() -> None:
    auth = Authority()
    auth.on_estop(ALICE, "zenoh put (laptop)", 1.0)
    with pytest.raises(AuthorityRefused, match="latched by zenoh 'alice'"):
        auth.check_reset(BOB, estop_latched=True)
    with pytest.raises(AuthorityRefused):
        auth.check_reset(ROS_A, estop_latched=True)
    auth.check_reset(ALICE, estop_latched=True)
    auth.check_reset(LOCAL, estop_latched=True)  # the in-process host is trusted
    rec = auth.on_reset(ALICE, 2.0)
    assert rec["by"].startswith("zenoh 'alice'") and rec["latched_by"].startswith("zenoh 'alice'")
    op = Authority(ResetPolicy.OPERATOR)
    op.on_estop(ALICE, "x", 1.0)
    op.check_reset(BOB, estop_latched=True)
    with pytest.raises(AuthorityRefused):
        op.check_reset(MALLORY, estop_latched=True)  # never anonymous, whatever the policy


def test_an_estop_nobody_live_latched_is_reset_by_any_live_principal_but_never_anonymously() -> None:
    auth = Authority()
    auth.on_estop(anonymous(Front.FLEET), "fleet put", 1.0)
    auth.check_reset(BOB, estop_latched=True)
    with pytest.raises(AuthorityRefused):
        auth.check_reset(anonymous(Front.ROS2), estop_latched=True)


def test_the_first_latcher_is_kept() -> None:
    auth = Authority()
    auth.on_estop(ALICE, "a", 1.0)
    auth.on_estop(BOB, "b", 2.0)  # a second e-stop on top does not take the latch over
    with pytest.raises(AuthorityRefused):
        auth.check_reset(BOB, estop_latched=True)


# ---------------------------------------------------------------------- the seam on a service
@pytest.fixture
async def svc_robot(request) -> AsyncIterator[tuple[object, fr.FakeRobot]]:
    reset_by = getattr(request, "param", "latcher")
    name = f"au{free_port()}"
    server = fr.FakeRobotServer(fr.FakeRobot(fr.FakeRobotConfig(seed=2)))
    fr.register(name, server)
    cfg = load_config(port=f"fake://{name}", robot_id=name, loop={"period_s": 0.1}, safety={"reset_by": reset_by})
    r = await start_service(cfg)
    try:
        yield r.svc, server.robot
    finally:
        await r.close()
        fr.unregister(name)
        await server.aclose()


def _cmds(robot: fr.FakeRobot, since: float, cmd: int, arg: int | None = None) -> int:
    return sum(
        1 for t, c in list(robot.received_commands) if t >= since and c.cmd == cmd and (arg is None or c.int_arg == arg)
    )


async def test_seam_refusals_change_nothing_on_the_wire_and_say_why(svc_robot) -> None:
    svc, robot = svc_robot
    assert isinstance(svc, api.ServiceAPI)
    t0 = robot.clock()
    rep = svc.submit(api.Arm(MALLORY))
    assert not rep.ok and rep.rule == "arm_anonymous" and "no live session token" in rep.reason
    assert svc.submit(api.Teleop(MALLORY, 0.3, 0.0)).ok is False
    assert _cmds(robot, t0, Cmd.ENABLE, 1) == 0
    assert svc.submit(api.Arm(ALICE)).ok
    await wait_for(lambda: _cmds(robot, t0, Cmd.ENABLE, 1) == 1)
    rep = svc.submit(api.Teleop(ALICE, 0.2, 0.0))
    assert rep.ok and rep.lease
    rep = svc.submit(api.Teleop(BOB, 0.5, 0.0))
    assert not rep.ok and rep.rule == "not_owner" and "zenoh:alice" in rep.reason
    assert svc.status()["authority"]["motion_by"]["ident"] == "alice"
    assert svc.status()["authority"]["refusals"]["not_owner"] == 1


async def test_stop_latches_until_an_explicit_arm_and_names_who_stopped(svc_robot) -> None:
    svc, robot = svc_robot
    svc.submit(api.Arm(ALICE))
    lease = svc.submit(api.Teleop(ALICE, 0.2, 0.0)).lease
    rep = svc.submit(api.Stop(BOB))
    assert rep.ok and rep.result["latched"] and "bob" in rep.result["cause"]
    await wait_for(lambda: svc.state is S.READY, timeout=5)
    t1 = robot.clock()
    for who, lz in ((ALICE, lease), (ALICE, None), (BOB, None)):
        rep = svc.submit(api.Teleop(who, 0.2, 0.0, lz))
        assert not rep.ok and "stop latched" in rep.reason and "re-arm" in rep.reason
    assert svc.status()["safety"]["last_stop"]["by"].startswith("zenoh 'bob'")
    assert not [c for t, c in list(robot.received_commands) if t >= t1 and c.cmd == Cmd.VEL and c.int_arg]
    assert svc.submit(api.Arm(ALICE)).ok
    assert svc.submit(api.Teleop(ALICE, 0.2, 0.0)).ok


async def test_reset_names_who_latched_and_who_reset(svc_robot) -> None:
    svc, robot = svc_robot
    events: list[dict] = []
    svc.add_listener("event", events.append)
    svc.submit(api.Estop(ALICE, "zenoh put (laptop)"))
    await wait_for(svc.safety.at_rest, timeout=5)
    t0 = robot.clock()
    rep = svc.submit(api.Reset(BOB))
    assert not rep.ok and rep.rule == "reset_not_latcher"
    assert _cmds(robot, t0, Cmd.ENABLE) == 0
    assert svc.submit(api.Reset(ALICE)).ok
    reset = next(e for e in events if e["kind"] == "reset")
    assert reset["by"].startswith("zenoh 'alice'") and reset["latched_by"].startswith("zenoh 'alice'")
    estop = next(e for e in events if e["kind"] == "estop")
    assert estop["by"].startswith("zenoh 'alice'")


@pytest.mark.parametrize("svc_robot", ["operator"], indirect=True)
async def test_reset_by_operator_lets_another_live_principal_reset(svc_robot) -> None:
    svc, _ = svc_robot
    svc.submit(api.Estop(ALICE, "x"))
    await wait_for(svc.safety.at_rest, timeout=5)
    assert not svc.submit(api.Reset(MALLORY)).ok
    assert svc.submit(api.Reset(BOB)).ok and svc.state is S.IDLE


# ---------------------------------------------------------------------- every stop names its cause
def _running_sup():
    from support.clock import VirtualClock

    from p3dx_rt.safety import SafetySupervisor

    clock = VirtualClock()
    events: list[tuple[str, dict]] = []
    sup = SafetySupervisor(clock=clock, on_event=lambda k, d: events.append((k, d)))
    sup.on_connecting()
    sup.on_connected()
    sup.on_robot_state(clock.t, v=0.0, omega=0.0, stall=False, bumpers=0, battery_v=12.5)
    sup.arm()
    sup.teleop(0.2, 0.0, "op")
    return sup, clock, events


@pytest.mark.parametrize(
    ("cause", "kind"),
    [("bumper", "bumper"), ("stall", "stall"), ("silence", "dead_man"), ("owner", "owner_lost"), ("stop", "operator")],
)
def test_every_stop_names_its_cause_in_the_event_and_in_status(cause: str, kind: str) -> None:
    sup, clock, events = _running_sup()
    clock.t += 0.1
    if cause == "bumper":
        sup.on_robot_state(clock.t, v=0.2, omega=0.0, stall=False, bumpers=0x0100, battery_v=12.5)
    elif cause == "stall":
        sup.on_robot_state(clock.t, v=0.2, omega=0.0, stall=True, bumpers=0, battery_v=12.5)
    elif cause == "silence":
        for _ in range(8):  # SIPs keep coming; the setpoints do not
            clock.t += 0.1
            sup.on_robot_state(clock.t, v=0.2, omega=0.0, stall=False, bumpers=0, battery_v=12.5)
            sup.check(clock.t)
    elif cause == "owner":
        sup.owner_lost("op")
    else:
        sup.stop(by="zenoh 'bob'")
    stop = [d for k, d in events if k == "stop"][-1]
    assert stop["cause"]["kind"] == kind and stop["latched"]
    assert sup.status()["last_stop"]["cause"]["kind"] == kind
    if cause == "stop":
        assert stop["by"] == "zenoh 'bob'" and sup.status()["last_stop"]["by"] == "zenoh 'bob'"


async def test_the_local_caller_drives_without_a_lease_and_remote_principals_cannot_take_over(svc_robot) -> None:
    svc, _ = svc_robot
    assert svc.submit(api.Arm()).ok  # LOCAL by default
    rep = svc.submit(api.Teleop(v_m_s=0.1))
    assert rep.ok and rep.lease is None
    rep = svc.submit(api.Teleop(ALICE, 0.3, 0.0))
    assert not rep.ok and rep.rule == "not_owner"
