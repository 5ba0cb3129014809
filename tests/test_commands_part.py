"""The commands on their own: a `Commands` part driven through `submit` by a scripted host, no service.

The host stands in for `RobotService` (its `CommandHost`): the wire is a list of writes, events
and ENABLEs are recorded, and there is no link (a scripted client only where odometry reset needs
one). The safety supervisor, the authority, the collision guard and the trajectory preparation are
the real ones; time is a `VirtualClock`. Every refusal is checked to change nothing: no write, no
ENABLE, the same state, the same motion.

The last test is the Zenoh front's half of the identity rule (a real service and real sessions on
loopback): what the authority compares is the name, and the front keeps a name to one live session.
"""

from __future__ import annotations

from typing import Any

import pytest
from support import service_config, wait_for
from support.clock import VirtualClock
from support.zenoh_service import zenoh_service

import p3dx_rt
from p3dx_rt import RobotRefused
from p3dx_rt.authority import LOCAL, Authority, Front, Principal, Refusal, ResetPolicy, anonymous
from p3dx_rt.collision import CollisionGuard
from p3dx_rt.safety import SafetySupervisor, ServiceState, Transition
from p3dx_rt.services.runtime import api
from p3dx_rt.services.runtime.commands import Commands
from p3dx_rt.state import RobotState

S = ServiceState
T = 0.1
LINE = {"type": "line", "speed": 0.2, "length": 2.0}

ALICE = Principal(Front.ZENOH, "alice", True, "session tag aaaaaaaa11111111")
#: a second live session under alice's name (another token tag)
ALICE2 = Principal(Front.ZENOH, "alice", True, "session tag bbbbbbbb22222222")
BOB = Principal(Front.ZENOH, "bob", True, "session tag cccccccc33333333")
#: a ROS 2 node whose id happens to spell alice: another front, another principal
ROS_ALICE = Principal(Front.ROS2, "alice", True, "node alice")
MALLORY = anonymous(Front.ZENOH, claimed="alice")


class _Client:
    """Just what odometry reset asks of a link."""

    def __init__(self) -> None:
        self.latest: RobotState | None = None
        self.resets = 0

    def reset_odometry(self) -> tuple[float, float, float]:
        self.resets += 1
        self.latest = RobotState(t=0.0, seq=99, x=0.0, y=0.0, theta=0.0, battery_v=13.0)
        return (1.5, -0.5, 0.25)


class Host:
    """`CommandHost`: every wire write, ENABLE, E_STOP and event goes into a list."""

    def __init__(self, clock: VirtualClock) -> None:
        self.clock = clock
        self.safety: SafetySupervisor | None = None
        self.latest: RobotState | None = None
        self.client: Any = None
        self.last_write_t: float | None = None
        self.writes: list[tuple[float, float]] = []
        self.enables: list[bool] = []
        self.estops = 0
        self.events: list[tuple[str, dict[str, Any]]] = []
        self.checks = 0
        self.new_motions = 0
        self.k = 0

    def write_velocity(self, v: float, w: float) -> None:
        self.writes.append((v, w))
        self.last_write_t = self.clock()

    def write_zero(self) -> None:
        assert self.safety is not None
        self.safety.limiter.reset()
        self.write_velocity(0.0, 0.0)

    def write_estop(self) -> None:
        self.estops += 1

    def send_enable(self, on: bool) -> None:
        self.enables.append(on)

    def event(self, kind: str, payload: dict[str, Any]) -> None:
        self.events.append((kind, payload))

    def schedule_check(self) -> None:
        self.checks += 1

    def new_motion(self) -> None:
        self.new_motions += 1

    def tick_index(self) -> int:
        return self.k

    def wire(self) -> tuple[int, int, list[bool], int]:
        """What reached the robot so far (writes, E_STOPs, ENABLEs, events): a refusal changes none."""
        return len(self.writes), self.estops, list(self.enables), len(self.events)


class Rig:
    def __init__(self, reset_by: str = "latcher") -> None:
        self.config = service_config("fake://", loop={"period_s": T})
        self.clock = VirtualClock()
        self.host = Host(self.clock)
        self.transitions: list[Transition] = []
        self.collision = CollisionGuard(
            self.config.safety.collision, period_s=T, max_speed_m_s=self.config.limits.max_speed_m_s
        )
        self.safety = SafetySupervisor(
            self.config.safety_limits(),
            self.config.safety_timeouts(),
            clock=self.clock,
            on_transition=self.transitions.append,
            collision=self.collision,
        )
        self.host.safety = self.safety
        self.builds = 0
        self.commands = Commands(
            self.host,
            config=self.config,
            safety=self.safety,
            authority=Authority(ResetPolicy(reset_by)),
            collision=self.collision,
            clock=self.clock,
            controller_factory=self._factory,
        )
        self.seq = 0

    def _factory(self, config: Any) -> Any:
        from p3dx_rt.services.runtime.commands import default_controller

        self.builds += 1
        return default_controller(config)

    def sip(self, v: float = 0.0) -> None:
        """A SIP now, as the service's intake hands it to safety (the host keeps it as `latest`)."""
        self.seq += 1
        st = RobotState(t=self.clock.t, seq=self.seq, v=v, battery_v=13.0)
        self.host.latest = st
        self.safety.on_robot_state(st.t, v=v, omega=0.0, stall=False, bumpers=0, battery_v=13.0)
        if self.safety.state is S.STOPPING:
            self.safety.check(st.t)

    def rest(self) -> None:
        """Still SIPs for longer than `rest_hold_s`: the robot is at rest."""
        for _ in range(int(self.safety.limits.rest_hold_s / T) + 3):
            self.clock.advance(T)
            self.sip()

    def connect(self) -> None:
        self.safety.on_connecting()
        self.safety.on_connected()
        self.sip()

    def submit(self, request: api.Request) -> api.Reply:
        return self.commands.submit(request)

    def armed(self, by: Principal = ALICE) -> None:
        self.connect()
        reply = self.submit(api.Arm(by))
        assert reply.ok and self.safety.state is S.READY, reply

    def teleop(self, by: Principal, v: float = 0.2, lease: str | None = None) -> api.Reply:
        return self.submit(api.Teleop(by, v, 0.0, lease))

    def estopped(self, by: Principal) -> None:
        """E-stop latched by `by`, the robot at rest again (so a reset is up to the rules)."""
        assert self.submit(api.Estop(by, "panel")).ok
        self.rest()
        assert self.safety.state is S.ESTOP


@pytest.fixture
def rig() -> Rig:
    return Rig()


# ---------------------------------------------------------------- arm, teleop, stop


def test_arm_enables_and_a_teleop_writes_its_gated_setpoint_at_once(rig: Rig) -> None:
    rig.armed(ALICE)
    assert rig.host.enables == [True] and rig.host.new_motions == 1
    reply = rig.teleop(ALICE, 0.3)
    assert reply.ok and reply.lease is not None and reply.state is S.RUNNING
    assert len(rig.host.writes) == 1  # written in the call, not at the next tick
    v, w = rig.host.writes[0]
    assert 0.0 < v <= 0.3 and w == 0.0  # through the gate: acceleration-limited from rest
    assert rig.commands.motion_owner() == ALICE
    assert rig.commands.current_trajectory() is None


def test_anonymous_arm_and_teleop_are_refused_and_change_nothing(rig: Rig) -> None:
    rig.connect()
    before = rig.host.wire()
    arm = rig.submit(api.Arm(MALLORY))
    assert not arm.ok and arm.code is Refusal.ANONYMOUS and arm.rule == "arm_anonymous"
    assert "alice" in arm.reason and "liveliness token" in arm.reason  # what it refused and what to do
    assert rig.safety.state is S.IDLE
    rig.submit(api.Arm(ALICE))
    before = rig.host.wire()
    tele = rig.teleop(MALLORY)
    assert not tele.ok and tele.code is Refusal.ANONYMOUS
    assert rig.host.wire()[:3] == before[:3]  # no write, no E_STOP, no ENABLE
    assert rig.host.events[-1][0] == "rejected" and rig.host.events[-1][1]["rule"] == "teleop_anonymous"
    assert rig.safety.state is S.READY and rig.commands.motion_owner() is None


def test_a_stop_from_anyone_writes_zero_at_once_and_latches(rig: Rig) -> None:
    rig.armed(ALICE)
    lease = rig.teleop(ALICE, 0.3).lease
    n = len(rig.host.writes)
    stop = rig.submit(api.Stop(MALLORY, "panel"))  # stopping needs nobody's permission
    assert stop.ok and rig.safety.state is not S.RUNNING
    assert len(rig.host.writes) == n + 1 and rig.host.writes[-1] == (0.0, 0.0)
    # the stream keeps publishing with its own lease: refused while stopping and once stopped
    again = rig.teleop(ALICE, 0.3, lease)
    assert not again.ok and again.code is Refusal.STATE and rig.safety.state is S.STOPPING
    rig.rest()
    assert rig.safety.state is S.READY and rig.safety.stop_latch is not None
    for _ in range(3):
        rig.clock.advance(T)
        again = rig.teleop(ALICE, 0.3, lease)
        assert not again.ok and again.code is Refusal.STOP_LATCHED and "arm" in again.reason
    assert len(rig.host.writes) == n + 1
    assert rig.commands.motion_owner() is None
    # only an explicit arm clears the latch
    assert rig.submit(api.Arm(ALICE)).ok and rig.teleop(ALICE, 0.1).ok


def test_a_second_principal_cannot_take_or_feed_a_running_motion(rig: Rig) -> None:
    rig.armed(ALICE)
    assert rig.teleop(ALICE, 0.2).ok
    before = rig.host.wire()
    for who in (BOB, ROS_ALICE):  # another name; the same name on another front
        r = rig.teleop(who, 0.5)
        assert not r.ok and r.code is Refusal.NOT_OWNER and r.owner == "alice", r
        start = rig.submit(api.StartTrajectory(who, dict(LINE)))
        assert not start.ok and start.code is Refusal.NOT_OWNER
    assert rig.host.wire()[:3] == before[:3]
    assert rig.commands.motion_owner() == ALICE and rig.safety.state is S.RUNNING


@pytest.mark.parametrize("kind", ["teleop", "trajectory"])
def test_a_motion_started_in_process_belongs_to_the_local_caller(rig: Rig, kind: str) -> None:
    """The in-process methods act as the local principal (the demo room drives `teleop` directly):
    a remote principal can neither feed nor take over the lease-less stream they started. (Named
    with an owner, the motion is that owner's lease's: see the next test.)"""
    rig.armed(ALICE)
    if kind == "teleop":
        rig.commands.teleop(0.2, 0.0)
    else:
        rig.commands.start_trajectory(dict(LINE))
    assert rig.commands.motion_owner() == LOCAL
    before = rig.host.wire()
    r = rig.teleop(ALICE, 0.5)
    assert not r.ok and r.code is Refusal.NOT_OWNER and r.owner == "local:local", r
    assert rig.host.wire()[:3] == before[:3] and rig.commands.motion_owner() == LOCAL


def test_an_in_process_motion_named_for_an_owner_is_held_by_its_lease(rig: Rig) -> None:
    rig.armed(ALICE)
    lease = rig.commands.teleop(0.2, 0.0, owner="op")["lease"]
    assert isinstance(lease, str)
    before = rig.host.wire()
    r = rig.teleop(ALICE, 0.5)
    assert not r.ok and r.code is Refusal.LEASE_MISMATCH and r.owner == "op", r
    assert rig.host.wire()[:3] == before[:3]


def test_a_second_session_of_the_same_name_cannot_feed_the_motion_without_its_lease(rig: Rig) -> None:
    """The authority compares names (ident): alice's second session passes it, and the stream's
    lease stops it. The Zenoh front refuses such a session before (`name_taken`): the core holds too."""
    rig.armed(ALICE)
    lease = rig.teleop(ALICE, 0.2).lease
    n = len(rig.host.writes)
    for forged in (None, "0" * 32):
        r = rig.teleop(ALICE2, 0.5, forged)
        assert not r.ok and r.code is Refusal.LEASE_MISMATCH and r.owner == "alice", r
        hb = rig.submit(api.Heartbeat(ALICE2, forged))
        assert not hb.ok and hb.code is Refusal.LEASE_MISMATCH
        rel = rig.submit(api.Release(ALICE2, forged))
        assert not rel.ok and rel.code is Refusal.LEASE_MISMATCH
    assert len(rig.host.writes) == n and rig.safety.state is S.RUNNING
    # the lease is the capability: its holder feeds the stream
    rig.clock.advance(T)
    assert rig.teleop(ALICE, 0.2, lease).ok and len(rig.host.writes) == n + 1


def test_owner_lost_of_another_principal_does_not_stop_the_motion(rig: Rig) -> None:
    rig.armed(ALICE)
    lease = rig.teleop(ALICE, 0.2).lease
    r = rig.submit(api.OwnerLost(BOB, None))
    assert r.ok and r.result["stopped"] is False and rig.safety.state is S.RUNNING
    gone = rig.submit(api.OwnerLost(ALICE, lease))
    assert gone.ok and rig.safety.state is not S.RUNNING


# ---------------------------------------------------------------- e-stop and reset


def test_estop_writes_estop_first_and_only_the_latcher_resets_it(rig: Rig) -> None:
    rig.armed(ALICE)
    rig.teleop(ALICE, 0.2)
    rig.estopped(ALICE)
    assert rig.host.estops == 1
    before = rig.host.wire()
    for who in (BOB, ROS_ALICE, MALLORY):
        r = rig.submit(api.Reset(who))
        assert not r.ok and rig.safety.state is S.ESTOP, who
        assert r.code in (Refusal.NOT_LATCHER, Refusal.ANONYMOUS)
    refused = rig.submit(api.Reset(BOB))
    assert refused.owner == "alice" and "reset_by" in refused.reason  # who may, and what else to do
    assert rig.host.wire()[:3] == before[:3]  # no write, no ENABLE
    ok = rig.submit(api.Reset(ALICE))
    assert ok.ok and rig.safety.state is S.IDLE
    assert rig.host.writes[-1] == (0.0, 0.0) and rig.host.enables[-1] is False
    assert ok.result["latched_by"] == ALICE.describe()
    assert rig.host.events[-1][0] == "reset"


def test_the_same_owner_name_from_another_session_may_reset_its_estop(rig: Rig) -> None:
    """By identity, not by session: `p3dx-rt client estop` and `client reset` are two processes (two
    token tags) of one operator. Two live sessions cannot share a name (the Zenoh front's `name_taken`),
    so the second one is the operator coming back."""
    rig.armed(ALICE)
    rig.estopped(ALICE)
    r = rig.submit(api.Reset(ALICE2))
    assert r.ok and rig.safety.state is S.IDLE


def test_an_estop_nobody_live_latched_is_reset_by_any_live_principal_never_anonymous(rig: Rig) -> None:
    rig.armed(ALICE)
    rig.estopped(MALLORY)  # a bare put
    assert not rig.submit(api.Reset(MALLORY)).ok
    assert rig.submit(api.Reset(BOB)).ok


def test_operator_policy_lets_any_live_principal_reset() -> None:
    rig = Rig(reset_by="operator")
    rig.armed(ALICE)
    rig.estopped(ALICE)
    assert not rig.submit(api.Reset(MALLORY)).ok
    assert rig.submit(api.Reset(BOB)).ok


def test_reset_while_moving_is_refused_and_the_local_caller_is_trusted(rig: Rig) -> None:
    rig.armed(ALICE)
    rig.estopped(ALICE)
    rig.sip(v=0.2)  # still rolling
    before = rig.host.wire()
    r = rig.submit(api.Reset(ALICE))
    assert not r.ok and r.code is Refusal.STATE and "not at rest" in r.reason
    assert rig.host.wire()[:3] == before[:3] and rig.safety.state is S.ESTOP
    rig.rest()
    assert rig.submit(api.Reset(LOCAL)).ok  # the in-process host, whoever latched it


def test_estop_works_in_every_state_and_keeps_its_first_latcher(rig: Rig) -> None:
    assert rig.submit(api.Estop(BOB, "before link")).ok  # not even connected
    assert rig.host.estops == 1 and rig.safety.state is S.ESTOP
    assert rig.submit(api.Estop(ALICE, "again")).ok and rig.host.estops == 2
    assert rig.commands.authority.latch is not None and rig.commands.authority.latch.by == BOB


# ---------------------------------------------------------------- trajectories


@pytest.mark.parametrize(
    ("spec", "code"),
    [
        ({"type": "nope"}, Refusal.INVALID),
        ({"type": "line", "speed": float("nan"), "length": 2.0}, Refusal.INVALID),
        ({"type": "line", "speed": 0.2, "length": 2.0, "start_x": 50.0}, Refusal.INVALID),  # too far away
        ("not a spec", Refusal.INVALID),
        (None, Refusal.INVALID),
    ],
)
def test_a_bad_spec_is_refused_and_changes_nothing(rig: Rig, spec: object, code: Refusal) -> None:
    rig.armed(ALICE)
    before = rig.host.wire()
    r = rig.submit(api.StartTrajectory(ALICE, spec))
    assert not r.ok and r.code is code and r.reason, r
    assert rig.host.wire()[:3] == before[:3]
    assert rig.safety.state is S.READY
    assert rig.commands.current_trajectory() is None and rig.commands.motion_owner() is None
    assert rig.builds == 0  # the controller is built only for a trajectory that starts


def test_a_trajectory_starts_at_the_tick_index_with_its_lease(rig: Rig) -> None:
    rig.armed(ALICE)
    rig.host.k = 42
    r = rig.submit(api.StartTrajectory(ALICE, dict(LINE)))
    assert r.ok and r.lease is not None and r.result["trajectory"] == "line"
    traj = rig.commands.current_trajectory()
    assert traj is not None and traj.k0 == 42 and traj.owner == "alice"
    assert rig.builds == 1 and rig.commands.current_controller()[0] is not None
    assert rig.commands.motion_owner() == ALICE
    assert rig.commands.trajectory_status() == {"type": "line", "owner": "alice", "duration_s": traj.duration}
    # a second start, even by its owner, waits for the first to end
    again = rig.submit(api.StartTrajectory(ALICE, dict(LINE)))
    assert not again.ok and rig.commands.current_trajectory() is traj
    # a stop ends it; the next start rebuilds nothing and resets the controller
    assert rig.submit(api.Stop(BOB)).ok
    rig.commands.end_trajectory()  # the service's transition out of RUNNING does this
    rig.rest()
    assert rig.submit(api.Arm(ALICE)).ok and rig.submit(api.StartTrajectory(ALICE, dict(LINE))).ok
    assert rig.builds == 1


def test_estop_ends_the_trajectory(rig: Rig) -> None:
    rig.armed(ALICE)
    assert rig.submit(api.StartTrajectory(ALICE, dict(LINE))).ok
    assert rig.submit(api.Estop(MALLORY)).ok
    assert rig.commands.current_trajectory() is None and rig.host.estops == 1


# ---------------------------------------------------------------- odometry reset


def test_odometry_reset_needs_a_link_rest_and_no_motion(rig: Rig) -> None:
    rig.armed(ALICE)
    r = rig.submit(api.OdometryReset(ALICE))
    assert not r.ok and "not connected" in r.reason  # no link attached
    client = rig.host.client = _Client()
    rig.teleop(ALICE, 0.2)
    r = rig.submit(api.OdometryReset(ALICE))
    assert not r.ok and "stop first" in r.reason and client.resets == 0
    assert not rig.submit(api.OdometryReset(MALLORY)).ok
    rig.submit(api.Stop(ALICE))
    rig.rest()
    ok = rig.submit(api.OdometryReset(ALICE))
    assert ok.ok and client.resets == 1
    assert ok.result["previous_pose"] == {"x": 1.5, "y": -0.5, "theta": 0.25}
    assert rig.host.latest is client.latest  # the new frame's state, before the next SIP
    assert rig.host.events[-1][0] == "odometry_reset"


# ---------------------------------------------------------------- the front's half of the identity rule


async def test_over_zenoh_a_second_live_session_of_a_name_cannot_reset_until_the_first_is_gone() -> None:
    """What the authority leaves to the Zenoh front (p3dx_rt/authority.py): while alice's first session
    lives, a second session under her name is refused (`name_taken`) and the e-stop stays; once the
    first session's token is gone, the second one is alice coming back and may reset it."""
    async with zenoh_service("cmdpart", lease_s=0.6) as zs:
        svc, tokens = zs.svc, zs.bridge.tokens
        async with p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as second:
            async with p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as first:
                await wait_for(lambda: len(tokens.get("alice", ())) == 2, timeout=5)
                assert await first.estop("panel") == "ESTOP"
                latch = svc.authority.latch
                assert latch is not None and latch.by.ident == "alice" and not latch.by.anonymous
                await wait_for(svc.safety.at_rest, timeout=5)
                with pytest.raises(RobotRefused) as taken:
                    await second.reset()
                assert (taken.value.code, taken.value.owner) == ("name_taken", "alice")
                assert svc.state is S.ESTOP and svc.safety.estop_latched
            await wait_for(lambda: len(tokens.get("alice", ())) == 1, timeout=5)
            await second.reset()
            assert svc.state is S.IDLE
