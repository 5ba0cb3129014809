"""The service's timing rules in virtual time, driven the way `RobotService` drives them: one
safety timer armed 1 ms after `SafetySupervisor.next_deadline()` (re-armed lazily, only when the
deadline moves earlier; a timer that fires early checks, finds nothing and re-arms), `check()` on
each SIP while STOPPING, and SIPs from a cycle timer. No control ticks: the timer alone must meet
every deadline. Each rule is checked at the exact instant it is due (a tick before: nothing;
at it: the stop), with no wall-clock sleeps; the real-time rows (tests/test_fault_*.py) keep a few
generous end-to-end checks over pty/TCP and subprocesses.
"""

from __future__ import annotations

import math

import pytest
from support.clock import Timer, VirtualClock

from p3dx_rt.drivers.fake import Conn, FakeRobot
from p3dx_rt.safety import CommandRejected, SafetyLimits, SafetySupervisor, SafetyTimeouts, ServiceState, StopReason

S = ServiceState
EPS = 0.001  # the service's timer margin past a deadline


class TimedSupervisor:
    """A supervisor with the service's timer discipline on a `VirtualClock`."""

    def __init__(self, clock: VirtualClock, timeouts: SafetyTimeouts | None = None, sip_cycle: float = 0.1) -> None:
        self.clock = clock
        self.sup = SafetySupervisor(SafetyLimits(), timeouts or SafetyTimeouts(), clock=clock)
        self.sip_cycle = sip_cycle
        self.v = 0.0
        self.sips_on = True
        self.checks: list[float] = []  # when the safety timer fired
        self._safety: Timer | None = None
        self._safety_at = math.inf
        self._sip: Timer | None = None

    def _rearm(self) -> None:
        at = self.sup.next_deadline()
        if at >= self._safety_at - 1e-4 and self._safety is not None:
            return
        if self._safety is not None:
            self._safety.cancel()
        self._safety_at = at
        self._safety = self.clock.call_at(max(at, self.clock()) + EPS, self._fire) if math.isfinite(at) else None

    def _fire(self) -> None:
        self._safety, self._safety_at = None, math.inf
        self.checks.append(self.clock())
        self.sup.check(self.clock())
        self._rearm()

    def sip(self) -> None:
        self.sup.on_robot_state(self.clock(), v=self.v, omega=0.0, stall=False, bumpers=0, battery_v=12.5)
        if self.sup.state is S.STOPPING and not self.sup.shutting_down:
            self.sup.check(self.clock())
        self._rearm()

    def _sip_tick(self) -> None:
        if self.sips_on:
            self.sip()
        self._sip = self.clock.call_later(self.sip_cycle, self._sip_tick)

    def start(self) -> None:
        """Link up, SIPs flowing, settled at rest: IDLE."""
        self.sup.on_connecting()
        self.sup.on_robot_state(self.clock(), v=0.0, omega=0.0, stall=False, bumpers=0, battery_v=12.5)
        self.sup.on_connected()
        self._sip = self.clock.call_later(self.sip_cycle, self._sip_tick)
        self.clock.advance(0.5)
        assert self.sup.state is S.IDLE

    def command(self, fn_name: str, *args: object, **kw: object) -> object:
        out = getattr(self.sup, fn_name)(*args, **kw)
        self._rearm()
        return out


@pytest.fixture
def rig(clock: VirtualClock) -> TimedSupervisor:
    r = TimedSupervisor(clock)
    r.start()
    return r


def test_stale_state_faults_exactly_stale_state_s_after_the_last_sip(rig: TimedSupervisor, clock: VirtualClock) -> None:
    rig.command("arm")
    rig.command("start_trajectory", "op", "tok")
    for _ in range(10):  # the owner keeps its lease; only the SIPs stop
        clock.advance(0.1)
        rig.command("heartbeat", "op", "tok")
    rig.sips_on = False
    last = rig.sup.last_sip_t
    assert last is not None
    clock.advance_to(last + 0.35)
    assert rig.sup.state is S.RUNNING
    clock.advance(EPS + 1e-6)
    assert rig.sup.state is S.FAULT and (rig.sup.fault_reason or "").startswith("stale state")
    assert rig.sup.counters.stale_faults == 1
    # detection is the rule's own number plus the timer margin, not a loaded machine's
    assert rig.checks[-1] - last == pytest.approx(0.35 + EPS, abs=1e-9)


def test_a_sip_at_the_worst_moment_postpones_the_fault_and_the_old_timer_does_nothing(
    rig: TimedSupervisor, clock: VirtualClock
) -> None:
    rig.sips_on = False
    last = rig.sup.last_sip_t
    assert last is not None
    clock.advance_to(last + 0.35 - 0.001)  # 1 ms before the fault, a SIP arrives
    rig.sip()
    late = clock()
    # the armed timer is the old one (lazy re-arm: the deadline moved later); it fires, finds the
    # fresh SIP, changes nothing and re-arms on the new deadline
    n = len(rig.checks)
    clock.advance_to(last + 0.35 + 2 * EPS)
    assert len(rig.checks) == n + 1 and rig.sup.state is S.IDLE
    clock.advance_to(late + 0.35)
    assert rig.sup.state is S.IDLE
    clock.advance(EPS + 1e-6)
    assert rig.sup.state is S.FAULT


def test_teleop_stops_exactly_when_the_setpoint_stream_goes_silent(rig: TimedSupervisor, clock: VirtualClock) -> None:
    rig.command("arm")
    rig.command("teleop", 0.2, 0.0, owner="pad")
    t_last = clock()
    for _ in range(5):  # a stream at 10 Hz holds the motion
        clock.advance(0.1)
        rig.command("teleop", 0.2, 0.0, owner="pad")
        t_last = clock()
    assert rig.sup.state is S.RUNNING
    clock.advance_to(t_last + 0.5)
    assert rig.sup.state is S.RUNNING
    clock.advance(EPS + 1e-6)
    assert rig.sup.state is not S.RUNNING and rig.sup.motion is None
    assert rig.sup.stop_latch is not None and rig.sup.stop_latch.startswith(str(StopReason.TELEOP_TIMEOUT))


def test_trajectory_lease_expires_exactly_lease_s_after_the_last_heartbeat(
    rig: TimedSupervisor, clock: VirtualClock
) -> None:
    rig.command("arm")
    rig.command("start_trajectory", "op", "tok")
    seen = clock()
    for _ in range(4):
        clock.advance(0.3)
        rig.command("heartbeat", "op", "tok")
        seen = clock()
    clock.advance_to(seen + 1.0)
    assert rig.sup.state is S.RUNNING
    clock.advance(EPS + 1e-6)
    assert rig.sup.state is not S.RUNNING and rig.sup.stop_latch is not None
    assert rig.sup.stop_latch.startswith(str(StopReason.LEASE_EXPIRED))


def test_a_foreign_heartbeat_does_not_hold_the_lease(rig: TimedSupervisor, clock: VirtualClock) -> None:
    rig.command("arm")
    rig.command("start_trajectory", "op", "tok")
    seen = clock()
    for _ in range(3):  # someone else keeps sending heartbeats for "op"
        clock.advance(0.3)
        with pytest.raises(CommandRejected, match="lease does not match"):
            rig.command("heartbeat", "op", "not-the-token")
    assert rig.sup.state is S.RUNNING
    clock.advance_to(seen + 1.0 + EPS + 1e-6)
    assert rig.sup.state is not S.RUNNING and (rig.sup.stop_latch or "").startswith(str(StopReason.LEASE_EXPIRED))


def test_stop_settle_gives_up_after_stop_settle_s_when_the_robot_keeps_reporting_motion(
    rig: TimedSupervisor, clock: VirtualClock
) -> None:
    rig.command("arm")
    rig.command("start_trajectory", "op", "tok")
    rig.v = 0.3  # the robot reports motion and never comes to rest
    clock.advance(0.2)
    rig.command("heartbeat", "op", "tok")
    rig.command("stop")
    t_stop = clock()
    assert rig.sup.state is S.STOPPING
    # the settle rule has no timer of its own (next_deadline() leaves it out): it is met by the
    # check on each SIP while STOPPING, so it fires on the first SIP past stop_settle_s
    clock.advance_to(t_stop + 3.0)
    assert rig.sup.state is S.STOPPING
    clock.advance(rig.sip_cycle + 1e-6)
    assert rig.sup.state is S.READY
    settled = rig.sup.history[-1]
    assert settled.new is S.READY and 3.0 < settled.t - t_stop <= 3.0 + rig.sip_cycle + 1e-6


def test_no_timer_is_armed_when_no_rule_can_fire(clock: VirtualClock) -> None:
    r = TimedSupervisor(clock)
    assert math.isinf(r.sup.next_deadline())  # disconnected: nothing is due
    r._rearm()
    assert clock.pending() == []


def test_fake_robot_watchdog_halts_exactly_2_s_after_the_last_byte_in_virtual_time(clock: VirtualClock) -> None:
    """The ARCOS watchdog the SIGKILL row relies on, driven by its own `next_deadline()` timer."""
    from p3dx_rt.arcos import commands as C

    robot = FakeRobot()
    robot.connect(clock())
    out: list[bytes] = []
    for pkt in (C.sync(0), C.sync(1), C.sync(2), C.open_(1), C.enable(1), C.vel(300)):
        out.append(robot.feed(pkt, clock()))
    assert robot.conn is Conn.OPEN
    for _ in range(4):  # a live client: PULSE twice a second while it ramps up
        clock.advance(0.5)
        out.append(robot.tick(clock()))
        out.append(robot.feed(C.pulse(), clock()))
    t_last = clock()

    def tick() -> None:
        out.append(robot.tick(clock()))
        clock.call_at(max(robot.next_deadline(), clock() + 1e-3), tick)

    clock.call_at(max(robot.next_deadline(), clock()), tick)
    clock.advance_to(t_last + 2.0 - 0.01)
    assert robot.watchdog_trips == 0 and robot.speeds[0] > 0.29
    clock.advance(0.02)
    assert robot.watchdog_trips == 1 and robot.watchdog_tripped
    trip_t = next(t for t, e in robot.events if e == "watchdog:halt")
    assert trip_t - t_last == pytest.approx(2.0, abs=1e-3)
