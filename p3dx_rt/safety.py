"""Safety core of the robot service: the state machine, the stop latches, leases and the limiter.

Everything here is pure: time comes in as floats from an injected clock, nothing does I/O. The
service asks this module *whether* and *what* to command; it never decides safety on its own.
The rules hold even if the controller is wrong, because every velocity goes through `gate()`.

The state machine is one table, `TABLE[(state, event)]`, with an outcome for every pair:
a target state, `STAY` (accepted, state unchanged) or `REFUSE` (a command is refused with a
reason; an observation is ignored). Link events (connect attempts, link loss, stale state) are
never refused: the link supervisor can always reconnect underneath a latched e-stop or a fault,
so no event sequence can wedge the service (tests walk the table and a stateful property test
checks recoverability).

Size: one class, the supervisor, whose rules share its latches and timers; the table and the
limiter beside it are what the rules are written in. Who may ask (principals) is apart, in
`p3dx_rt.authority`.
"""

from __future__ import annotations

import enum
import hmac
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from p3dx_rt.collision import CollisionGuard, describe_bumpers

__all__ = [
    "ServiceState",
    "Event",
    "TABLE",
    "STAY",
    "REFUSE",
    "CommandRejected",
    "IllegalTransition",
    "Transition",
    "LEGAL_TRANSITIONS",
    "SafetyLimits",
    "SafetyTimeouts",
    "SafetySupervisor",
    "VelocityLimiter",
    "StopReason",
    "Lease",
    "Counters",
    "MOTION_STATES",
    "CONNECTED_STATES",
]


class ServiceState(enum.StrEnum):
    """Service states; the string values are what status JSON and Zenoh show."""

    DISCONNECTED = "DISCONNECTED"
    CONNECTING = "CONNECTING"
    IDLE = "IDLE"  # connected, motors off
    READY = "READY"  # motors on, zero velocity, accepting a start
    RUNNING = "RUNNING"  # tracking a trajectory or a teleop stream
    STOPPING = "STOPPING"  # zero velocity commanded, waiting for the robot to stand still
    ESTOP = "ESTOP"  # latched emergency stop (the link may be up or down underneath)
    FAULT = "FAULT"  # link lost, stale state, deadline escalation ...


class Event(enum.StrEnum):
    """Everything that can happen to the state machine."""

    CONNECT = "connect"  # the link supervisor starts a connection attempt
    CONNECTED = "connected"  # link up and the first SIP arrived
    CONNECT_FAILED = "connect_failed"
    LINK_LOST = "link_lost"
    STALE = "stale"  # no SIP for stale_state_s
    ARM = "arm"
    DISARM = "disarm"
    START = "start"  # trajectory or the first teleop setpoint
    STOP = "stop"  # operator stop (not latched)
    LATCH_STOP = "latch_stop"  # stall, bumper, STOP button, lease, owner lost, tracking error...
    DONE = "done"  # trajectory finished / unlatched stream timeout
    AT_REST = "at_rest"  # STOPPING: the robot stands still (or settle timeout)
    ESCALATION = "escalation"  # N consecutive deadline misses
    ESTOP = "estop"
    RESET = "reset"
    SHUTDOWN = "shutdown"
    SHUTDOWN_DONE = "shutdown_done"


S = ServiceState
E = Event
STAY = "STAY"
REFUSE = "REFUSE"
Outcome = ServiceState | str

_CONNECTED = (S.IDLE, S.READY, S.RUNNING, S.STOPPING)


def _build_table() -> dict[tuple[ServiceState, Event], Outcome]:
    t: dict[tuple[ServiceState, Event], Outcome] = {}
    for s in S:
        for e in E:
            t[s, e] = REFUSE
    # link supervisor: never refused, never leaves ESTOP
    t[S.DISCONNECTED, E.CONNECT] = S.CONNECTING
    t[S.CONNECTING, E.CONNECT] = STAY
    t[S.FAULT, E.CONNECT] = S.CONNECTING
    t[S.ESTOP, E.CONNECT] = STAY
    for s in _CONNECTED:
        t[s, E.CONNECT] = S.CONNECTING  # a new attempt drops the old link: start over, stopped
    for s in (S.DISCONNECTED, S.CONNECTING, S.FAULT):
        t[s, E.CONNECTED] = S.IDLE  # always lands stopped, motors off
    t[S.ESTOP, E.CONNECTED] = STAY
    for s in _CONNECTED:
        t[s, E.CONNECTED] = STAY
    t[S.CONNECTING, E.CONNECT_FAILED] = S.DISCONNECTED  # (FAULT when a fault is pending)
    for s in (S.DISCONNECTED, S.FAULT, S.ESTOP, *_CONNECTED):
        t[s, E.CONNECT_FAILED] = STAY
    for s in _CONNECTED:
        t[s, E.LINK_LOST] = S.FAULT
        t[s, E.STALE] = S.FAULT
    for s in (S.DISCONNECTED, S.CONNECTING, S.FAULT, S.ESTOP):
        t[s, E.LINK_LOST] = STAY
        t[s, E.STALE] = STAY
    # operator commands
    t[S.IDLE, E.ARM] = S.READY
    t[S.READY, E.ARM] = STAY  # clears a stop latch
    t[S.FAULT, E.ARM] = S.READY  # re-arm after a cleared fault, at rest
    t[S.READY, E.DISARM] = S.IDLE
    t[S.IDLE, E.DISARM] = STAY
    t[S.READY, E.START] = S.RUNNING
    for s in S:
        t[s, E.STOP] = STAY  # stopping is always allowed and harmless
        t[s, E.ESTOP] = S.ESTOP  # from anywhere, at once
        t[s, E.LATCH_STOP] = STAY  # the latch is recorded; only RUNNING changes state
        t[s, E.DONE] = STAY
        t[s, E.AT_REST] = STAY
        t[s, E.ESCALATION] = STAY  # not moving: reported only
        t[s, E.SHUTDOWN] = S.STOPPING
        t[s, E.SHUTDOWN_DONE] = S.DISCONNECTED
    t[S.ESTOP, E.ESTOP] = STAY
    t[S.STOPPING, E.SHUTDOWN] = STAY
    t[S.DISCONNECTED, E.SHUTDOWN_DONE] = STAY
    t[S.RUNNING, E.STOP] = S.STOPPING
    t[S.RUNNING, E.LATCH_STOP] = S.STOPPING
    t[S.RUNNING, E.DONE] = S.STOPPING
    t[S.STOPPING, E.AT_REST] = S.READY
    t[S.RUNNING, E.ESCALATION] = S.FAULT
    t[S.STOPPING, E.ESCALATION] = S.FAULT
    t[S.ESTOP, E.RESET] = S.IDLE
    t[S.FAULT, E.RESET] = S.IDLE
    return t


#: The whole state machine: an outcome for every (state, event) pair.
TABLE: dict[tuple[ServiceState, Event], Outcome] = _build_table()

#: The edges the table can take (derived, for documentation and tests).
LEGAL_TRANSITIONS: dict[ServiceState, frozenset[ServiceState]] = {
    s: frozenset(o for (a, _), o in TABLE.items() if a is s and isinstance(o, ServiceState) and o is not s) for s in S
}

# States in which the robot may be commanded a non-zero velocity.
MOTION_STATES = frozenset({S.RUNNING})
CONNECTED_STATES = frozenset({S.IDLE, S.READY, S.RUNNING, S.STOPPING, S.ESTOP})


class CommandRejected(Exception):
    """A command was refused; `reason` says why in words an operator understands."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class IllegalTransition(CommandRejected):
    """A state change that the state machine does not allow."""


@dataclass(frozen=True, slots=True)
class Transition:
    t: float
    old: ServiceState
    new: ServiceState
    reason: str

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "from": self.old.value, "to": self.new.value, "reason": self.reason}


class StopReason(enum.StrEnum):
    """Why a latched stop (zero velocity, re-arm needed) happened."""

    OPERATOR = "operator stop"
    TELEOP_TIMEOUT = "teleop setpoint timeout"
    STREAM_TIMEOUT = "setpoint stream ended"
    LEASE_EXPIRED = "trajectory lease expired"
    OWNER_LOST = "trajectory owner lost"
    RELEASED = "released by its owner"
    STALL = "motor stall"
    BUMPER = "bumper hit"
    STOP_BUTTON = "robot STOP button pressed"
    TRACKING = "tracking error too large"
    TRAJECTORY_DONE = "trajectory finished"
    SHUTDOWN = "shutdown"


_UNLATCHED = frozenset({StopReason.TRAJECTORY_DONE, StopReason.STREAM_TIMEOUT, StopReason.RELEASED})


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    """Envelope for every command that leaves the service (SI units), and the rules to move at all."""

    max_speed_m_s: float = 0.75
    max_accel_m_s2: float = 1.0
    max_turn_rate_rad_s: float = math.radians(100.0)
    max_turn_accel_rad_s2: float = math.radians(300.0)
    # |v| and |omega| below these count as "at rest" (reset and STOPPING -> READY use them).
    rest_speed_m_s: float = 0.01
    rest_turn_rate_rad_s: float = math.radians(2.0)
    # ...and must stay below them over SIPs spanning this long (a ringing servo crosses zero).
    rest_hold_s: float = 0.25
    # no arm / start below this battery voltage (0 disables the check)
    min_battery_v: float = 11.0
    # a trajectory whose start is farther than this from the robot is refused
    max_start_distance_m: float = 0.5
    # tracking error above these for tracking_hold_s while RUNNING latches a stop (inf disables)
    tracking_error_m: float = 0.5
    tracking_heading_rad: float = math.radians(90.0)
    tracking_hold_s: float = 1.0


@dataclass(frozen=True, slots=True)
class SafetyTimeouts:
    teleop_setpoint_s: float = 0.5
    lease_s: float = 1.0  # owner heartbeat timeout for trajectories
    stale_state_s: float = 0.35  # no SIP for this long -> FAULT
    stop_settle_s: float = 3.0  # STOPPING gives up waiting for rest after this (-> READY anyway)
    battery_low_v: float = 11.5
    battery_hysteresis_v: float = 0.3


class VelocityLimiter:
    """Clamp speed and turn rate, limit how fast they *grow*.

    Decreases in magnitude are never slowed down: a stop must not be delayed by our own ramp
    (the firmware's deceleration still applies on the robot).
    """

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits
        self.v = 0.0
        self.omega = 0.0
        self.clamped = 0  # count of commands changed by the limiter

    def reset(self) -> None:
        self.v = 0.0
        self.omega = 0.0

    @staticmethod
    def _step(prev: float, want: float, vmax: float, amax: float, dt: float) -> float:
        want = max(-vmax, min(vmax, want))
        dmax = amax * max(dt, 0.0)
        if want == 0.0 or (want > 0) != (prev > 0) and prev != 0.0:
            # stopping or reversing: drop to zero at once, then grow from zero in the new direction
            return max(-dmax, min(dmax, want))
        if abs(want) <= abs(prev):
            return want  # slowing down: immediate
        return max(prev - dmax, min(prev + dmax, want))

    def apply(self, v_m_s: float, omega_rad_s: float, dt: float) -> tuple[float, float]:
        if not (math.isfinite(v_m_s) and math.isfinite(omega_rad_s)):
            v_m_s, omega_rad_s = 0.0, 0.0
        lim = self.limits
        v = self._step(self.v, v_m_s, lim.max_speed_m_s, lim.max_accel_m_s2, dt)
        w = self._step(self.omega, omega_rad_s, lim.max_turn_rate_rad_s, lim.max_turn_accel_rad_s2, dt)
        if abs(v - v_m_s) > 1e-9 or abs(w - omega_rad_s) > 1e-9:
            self.clamped += 1
        self.v, self.omega = v, w
        return v, w


@dataclass(slots=True)
class Lease:
    """Who commands the running motion. `token` is the capability; only its holder may renew."""

    owner: str | None
    token: str | None
    since: float
    last_seen: float
    kind: str = "trajectory"
    source: str = "zenoh"

    def matches(self, token: str | None) -> bool:
        if self.token is None:
            return True
        return token is not None and hmac.compare_digest(self.token, token)

    def describe(self, now: float) -> str:
        return f"{self.owner!r} (lease since {now - self.since:.1f} s)"


@dataclass(slots=True)
class Counters:
    transitions: int = 0
    rejected: int = 0
    estops: int = 0
    faults: int = 0
    latched_stops: int = 0
    deadline_escalations: int = 0
    stale_faults: int = 0
    link_losses: int = 0
    battery_warnings: int = 0
    lease_refusals: int = 0

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in self.__slots__}


Listener = Callable[[str, dict[str, Any]], None]


@dataclass(slots=True)
class _Motion:
    """What RUNNING is doing: following a trajectory or a setpoint stream."""

    kind: str  # "trajectory" | "teleop"
    owner: str | None
    started: float
    v: float = 0.0
    omega: float = 0.0
    last_setpoint: float = 0.0
    timeout_s: float | None = None  # stream silence bound (teleop)
    latch_on_timeout: bool = True
    source: str = "zenoh"


@dataclass(slots=True)
class _RobotFlags:
    stall: bool = False
    bumpers: int = 0
    stop_button: bool = False
    battery_v: float | None = None


class SafetySupervisor:
    """Owns the service state, the latches, the lease and every rule that can stop the robot.

    Callbacks: `on_transition(Transition)` and `on_event(kind, dict)`; both must not block. Commands
    raise `CommandRejected` and leave everything unchanged when refused; observations (link, SIP,
    timers) are never refused.
    """

    def __init__(
        self,
        limits: SafetyLimits | None = None,
        timeouts: SafetyTimeouts | None = None,
        *,
        clock: Callable[[], float],
        on_transition: Callable[[Transition], None] | None = None,
        on_event: Listener | None = None,
        history: int = 200,
        stop_on_stall: bool = True,
        stop_on_bumper: bool = True,
        collision: CollisionGuard | None = None,
    ) -> None:
        self.limits = limits or SafetyLimits()
        self.timeouts = timeouts or SafetyTimeouts()
        self.clock = clock
        self.state = S.DISCONNECTED
        self.limiter = VelocityLimiter(self.limits)
        self.counters = Counters()
        self.history: list[Transition] = []
        self._history_len = history
        self._on_transition = on_transition
        self._on_event = on_event
        self.estop_latched = False
        self.estop_source: str | None = None
        self.stop_latch: str | None = None  # reason of a latched stop; cleared by arm()
        self.last_stop: dict[str, Any] | None = None  # the latest stop's cause, for status and the owner
        self.fault_reason: str | None = None
        self.fault_cleared = False  # cause gone (link back, SIP fresh): re-arm / reset possible
        self.motion: _Motion | None = None
        self.lease: Lease | None = None
        self.battery_low = False
        self.shutting_down = False
        self.linked = False
        self.last_sip_t: float | None = None
        self.robot_v = 0.0
        self.robot_omega = 0.0
        self.flags = _RobotFlags()
        self._stopping_since: float | None = None
        self._rest_since: float | None = None
        self._track_bad_since: float | None = None
        self._contact_at_start = 0  # bumpers pressed when the running motion started (backing off)
        self.stop_on_stall = stop_on_stall
        self.stop_on_bumper = stop_on_bumper
        self.collision = collision  # sonar guard applied in gate(); fed by the service per SIP

    # ------------------------------------------------------------------ the table
    def _emit(self, kind: str, payload: dict[str, Any]) -> None:
        if self._on_event is not None:
            self._on_event(kind, payload)

    def outcome(self, event: Event) -> Outcome:
        return TABLE[self.state, event]

    def can_transition(self, new: ServiceState) -> bool:
        return new in LEGAL_TRANSITIONS[self.state]

    def transition(self, new: ServiceState, reason: str) -> Transition:
        """Move to `new` along an edge of the table, or raise IllegalTransition naming both states."""
        old = self.state
        if new not in LEGAL_TRANSITIONS[old]:
            raise IllegalTransition(f"illegal transition {old.value} -> {new.value} ({reason})")
        return self._go(new, reason)

    def _go(self, new: ServiceState, reason: str) -> Transition:
        old = self.state
        tr = Transition(self.clock(), old, new, reason)
        self.state = new
        self.counters.transitions += 1
        self.history.append(tr)
        if len(self.history) > self._history_len:
            del self.history[0]
        if new is not S.RUNNING:
            self.motion = None
            self._track_bad_since = None
        if new is S.STOPPING:
            self._stopping_since = tr.t
        if self._on_transition is not None:
            self._on_transition(tr)
        return tr

    def _apply(self, event: Event, reason: str) -> Outcome:
        """Take the table's outcome for an observation (never raises)."""
        out = TABLE[self.state, event]
        if isinstance(out, ServiceState) and out is not self.state:
            self._go(out, reason)
        return out

    def reject(self, command: str, reason: str) -> CommandRejected:
        """Count and publish a refused command; returns the exception for the caller to raise."""
        self.counters.rejected += 1
        self._emit("rejected", {"command": command, "reason": reason, "state": self.state.value})
        return CommandRejected(reason)

    def _command(self, event: Event, command: str) -> Outcome:
        out = TABLE[self.state, event]
        if out == REFUSE:
            raise self.reject(command, self._refusal(event))
        return out

    def _refusal(self, event: Event) -> str:
        st = self.state
        if self.estop_latched and event in (E.ARM, E.START):
            return f"e-stop latched ({self.estop_source}); reset first"
        if event is E.ARM:
            return f"cannot arm in {st.value}"
        if event is E.DISARM:
            return f"cannot disarm in {st.value} (stop first)"
        if event is E.START:
            if st is S.RUNNING and self.lease is not None:
                return f"robot owned by {self.lease.describe(self.clock())}; stop it first"
            return f"cannot start in {st.value} (arm first)"
        if event is E.RESET:
            return f"nothing to reset in {st.value}"
        return f"{event.value} not allowed in {st.value}"

    # ------------------------------------------------------------------ connection events
    def on_connecting(self) -> None:
        """A new connection attempt: whatever link there was is gone."""
        self.linked = False
        self._apply(E.CONNECT, "connecting")

    def on_connected(self) -> None:
        """Link is up and the first state arrived. Always lands stopped (IDLE, or ESTOP when latched)."""
        self.linked = True
        self.limiter.reset()
        if self.estop_latched:
            if self.state is not S.ESTOP:
                self._go(S.ESTOP, f"reconnected with e-stop latched ({self.estop_source})")
            self._emit("info", {"reason": "link up under a latched e-stop"})
            return
        self.fault_reason = None
        self._apply(E.CONNECTED, "connected")

    def on_connect_failed(self, error: str) -> None:
        self.linked = False
        if self.state is S.CONNECTING and self.fault_reason is not None:
            self._go(S.FAULT, f"reconnect failed: {error}")
            return
        self._apply(E.CONNECT_FAILED, f"connect failed: {error}")

    def on_link_lost(self, error: str) -> None:
        self.linked = False
        self.last_sip_t = None
        self._rest_since = None
        if self.shutting_down:
            return
        self.counters.link_losses += 1
        self._fault(f"link lost: {error}", E.LINK_LOST)

    def _fault(self, reason: str, event: Event) -> None:
        self.fault_reason = reason
        self.fault_cleared = False
        self.limiter.reset()
        self.lease = None
        before = self.state
        self._apply(event, reason)
        if self.state is S.FAULT and before is not S.FAULT:
            self.counters.faults += 1
        self._emit(
            "fault",
            {"reason": reason}
            if self.state is S.FAULT and before is not S.FAULT
            else {"reason": reason, "state": self.state.value},
        )

    # ------------------------------------------------------------------ robot state
    def on_robot_state(
        self,
        t: float,
        *,
        v: float,
        omega: float,
        stall: bool,
        bumpers: int,
        battery_v: float,
        estop_pressed: bool = False,
    ) -> None:
        """Feed every decoded SIP. Stall / bumper / STOP button stop the robot; low battery warns."""
        self.last_sip_t = t
        self.robot_v, self.robot_omega = v, omega
        was_pressed = self.flags.stop_button
        self.flags = _RobotFlags(
            stall=bool(stall), bumpers=int(bumpers), stop_button=bool(estop_pressed), battery_v=float(battery_v)
        )
        lim = self.limits
        if abs(v) <= lim.rest_speed_m_s and abs(omega) <= lim.rest_turn_rate_rad_s:
            if self._rest_since is None:
                self._rest_since = t
        else:
            self._rest_since = None
        if self.state is S.FAULT and self.linked and self.fault_reason and self.fault_reason.startswith("stale"):
            self.fault_cleared = True
        if self.state is S.RUNNING:
            # bumpers first: with BUMPSTALL the firmware raises the stall bits on contact as well
            if bumpers and self.stop_on_bumper and self._new_contact(bumpers):
                self.latch_stop(
                    StopReason.BUMPER,
                    detail=describe_bumpers(bumpers),
                    cause={"kind": "bumper", "mask": int(bumpers), "where": describe_bumpers(bumpers)},
                )
            elif stall and self.stop_on_stall:
                self.latch_stop(StopReason.STALL, cause={"kind": "stall"})
            elif estop_pressed:
                self.latch_stop(StopReason.STOP_BUTTON, cause={"kind": "stop_button"})
        if estop_pressed and not was_pressed and self.state in CONNECTED_STATES:
            self._emit("warning", {"reason": "robot STOP button pressed"})
        low, hyst = self.timeouts.battery_low_v, self.timeouts.battery_hysteresis_v
        if battery_v > 0:
            if not self.battery_low and battery_v < low:
                self.battery_low = True
                self.counters.battery_warnings += 1
                self._emit("warning", {"reason": "battery low", "battery_v": battery_v, "threshold_v": low})
            elif self.battery_low and battery_v > low + hyst:
                self.battery_low = False
                self._emit("info", {"reason": "battery recovered", "battery_v": battery_v})

    #: speed cap of a teleop that backs off a pressed bumper
    RECOVERY_SPEED_M_S = 0.2

    def _away_from_contact(self, v: float, omega: float) -> bool:
        front, rear = self.flags.bumpers >> 8, self.flags.bumpers & 0xFF
        if front and rear or omega != 0.0 or v == 0.0 or abs(v) > self.RECOVERY_SPEED_M_S:
            return False
        return (front and v < 0) or (rear and v > 0) or not (front or rear)

    def at_rest(self) -> bool:
        """Standing still: every SIP over the last `rest_hold_s` reported (near) zero velocity."""
        if self._rest_since is None or self.last_sip_t is None:
            return False
        return self.last_sip_t - self._rest_since >= self.limits.rest_hold_s

    def _new_contact(self, bumpers: int) -> bool:
        """A contact the running motion did not start with, or one it now drives into."""
        m = self.motion
        if bumpers & ~self._contact_at_start:
            return True
        if m is None or m.kind != "teleop":
            return True
        front, rear = bumpers >> 8, bumpers & 0xFF
        return bool((front and m.v > 0) or (rear and m.v < 0) or m.omega != 0.0)

    def still_now(self) -> bool:
        """The latest SIP reports (near) zero velocity."""
        lim = self.limits
        return abs(self.robot_v) <= lim.rest_speed_m_s and abs(self.robot_omega) <= lim.rest_turn_rate_rad_s

    def move_blockers(
        self, *, held_rest: bool = False, kind: str = "arm", v: float = 0.0, omega: float = 0.0
    ) -> list[str]:
        """Why the robot may not be armed or started now (empty: it may). From its own flags.

        A pressed bumper does not block arming, nor a teleop start that drives straight away from
        it (front pressed: backwards; rear pressed: forwards) - otherwise a robot against a wall
        could only be freed by hand. Trajectories and every other motion stay refused.
        """
        why: list[str] = []
        if not self.linked or self.last_sip_t is None:
            return ["no robot state yet"]
        f = self.flags
        if f.stall:
            why.append("motor stall flag set")
        if f.bumpers and kind != "arm" and not (kind == "teleop" and self._away_from_contact(v, omega)):
            why.append(
                f"bumper pressed (mask 0x{f.bumpers:04x}); only a slow teleop straight away from it "
                f"(|v| <= {self.RECOVERY_SPEED_M_S} m/s) may start"
            )
        if f.stop_button:
            why.append("robot STOP button pressed (release it)")
        mb = self.limits.min_battery_v
        if mb > 0 and f.battery_v is not None and f.battery_v < mb:
            why.append(f"battery {f.battery_v:.1f} V below {mb:.1f} V")
        rest = self.at_rest() if held_rest else self.still_now()
        if not rest:
            why.append(f"robot not at rest (v={self.robot_v:.3f} m/s, omega={self.robot_omega:.3f} rad/s)")
        return why

    # ------------------------------------------------------------------ periodic checks
    def check(self, now: float) -> None:
        """Evaluate every timeout; call once per tick (and whenever convenient)."""
        to = self.timeouts
        if self.state in CONNECTED_STATES or self.state is S.FAULT:
            if self.linked and self.last_sip_t is not None and now - self.last_sip_t > to.stale_state_s:
                if self.state is not S.FAULT and self.state is not S.ESTOP:
                    self.counters.stale_faults += 1
                    self._fault(f"stale state: no SIP for {now - self.last_sip_t:.3f} s", E.STALE)
        m = self.motion
        if self.state is S.RUNNING and m is not None:
            if m.kind == "teleop":
                limit = to.teleop_setpoint_s if m.timeout_s is None else m.timeout_s
                if now - m.last_setpoint > limit:
                    if m.latch_on_timeout:
                        self.latch_stop(StopReason.TELEOP_TIMEOUT, cause={"kind": "dead_man", "silent_s": limit})
                    else:
                        self.latch_stop(StopReason.STREAM_TIMEOUT, detail=f"silent for {limit:.2f} s")
            elif m.kind == "trajectory" and self.lease is not None and self.lease.owner is not None:
                if now - self.lease.last_seen > to.lease_s:
                    self.latch_stop(
                        StopReason.LEASE_EXPIRED,
                        detail=f"owner {self.lease.owner!r}",
                        cause={"kind": "dead_man", "owner": self.lease.owner},
                    )
        if self.state is S.STOPPING and not self.shutting_down and self._stopping_since is not None:
            if self.at_rest():
                self._apply(E.AT_REST, "robot at rest")
            elif now - self._stopping_since > to.stop_settle_s:
                self._apply(E.AT_REST, "stop settle timeout (robot still reports motion)")
                self._emit("warning", {"reason": "robot did not report rest within stop_settle_s"})

    def next_deadline(self) -> float:
        """The earliest instant at which `check()` could change something (inf: none)."""
        to = self.timeouts
        cands = [math.inf]
        if self.last_sip_t is not None and self.linked and self.state not in (S.FAULT, S.ESTOP):
            cands.append(self.last_sip_t + to.stale_state_s)
        m = self.motion
        if self.state is S.RUNNING and m is not None:
            if m.kind == "teleop":
                cands.append(m.last_setpoint + (to.teleop_setpoint_s if m.timeout_s is None else m.timeout_s))
            if self.lease is not None and self.lease.owner is not None and m.kind == "trajectory":
                cands.append(self.lease.last_seen + to.lease_s)
        return min(cands)

    def track_error(self, now: float, position_m: float, heading_rad: float) -> None:
        """Feed the tracking error each tick while RUNNING a trajectory; too large for too long latches."""
        if self.state is not S.RUNNING or self.motion is None or self.motion.kind != "trajectory":
            self._track_bad_since = None
            return
        lim = self.limits
        bad = not (math.isfinite(position_m) and math.isfinite(heading_rad)) or (
            position_m > lim.tracking_error_m or abs(heading_rad) > lim.tracking_heading_rad
        )
        if not bad:
            self._track_bad_since = None
            return
        if self._track_bad_since is None:
            self._track_bad_since = now
        if now - self._track_bad_since >= lim.tracking_hold_s:
            self.latch_stop(
                StopReason.TRACKING,
                detail=(
                    f"position {position_m:.3f} m (bound {lim.tracking_error_m:.3f}), heading "
                    f"{math.degrees(heading_rad):.1f} deg (bound "
                    f"{math.degrees(lim.tracking_heading_rad):.1f}) for "
                    f"{now - self._track_bad_since:.2f} s"
                )
                + self._guard_detail(),
                cause={"kind": "tracking", **self._guard_cause()},
            )

    def _guard_cause(self) -> dict[str, Any]:
        """What the collision guard was doing when a stop happened (empty: it was not limiting)."""
        g = self.collision
        st = g.state if g is not None else None
        if st is None or not st.limited:
            return {}
        d = st.front if st.front.limit_m_s <= st.rear.limit_m_s else st.rear
        return {
            "guard": {
                "side": "front" if d is st.front else "rear",
                "reason": d.reason,
                "free_m": None if math.isinf(d.free_m) else d.free_m,
                "sonar": d.sonar,
                "nearest_m": None if math.isinf(st.nearest_m) else st.nearest_m,
                "nearest_sonar": st.nearest_sonar,
            }
        }

    def _guard_detail(self) -> str:
        g = self._guard_cause().get("guard")
        if not g:
            return ""
        free = "unknown" if g["free_m"] is None else f"{g['free_m']:.2f} m"
        return f"; the collision guard held it ({g['side']}: {g['reason']}, free {free}, sonar {g['sonar']})"

    def on_deadline_escalation(self, misses: int) -> bool:
        """N consecutive misses: a safe stop (FAULT) if the robot is being moved; returns whether it faulted.

        In IDLE / READY the robot is already commanded to zero, so the escalation is only reported:
        faulting there would just force a re-arm after a stall that moved nothing.
        """
        self.counters.deadline_escalations += 1
        reason = f"deadline escalation: {misses} consecutive misses"
        if TABLE[self.state, E.ESCALATION] is not S.FAULT:
            self._emit("warning", {"reason": reason, "action": f"none (state {self.state.value}, not moving)"})
            return False
        self._fault(reason, E.ESCALATION)
        self.fault_cleared = True  # the loop is back if it got to call us; re-arm allowed (at rest)
        return True

    # ------------------------------------------------------------------ commands
    def arm(self) -> dict[str, Any]:
        """IDLE -> READY (motors on). Also the explicit re-arm after a latched stop or a cleared FAULT."""
        st = self.state
        if self.estop_latched:
            raise self.reject("arm", f"e-stop latched ({self.estop_source}); reset first")
        out = self._command(E.ARM, "arm")
        if st is S.FAULT and not (self.linked and self.fault_cleared):
            raise self.reject("arm", f"fault not cleared: {self.fault_reason}")
        if out is not STAY:
            blockers = self.move_blockers(held_rest=st is S.FAULT)
            if blockers:
                raise self.reject("arm", "cannot arm: " + "; ".join(blockers))
        cleared = self.stop_latch
        self.stop_latch = None
        self.limiter.reset()
        if out is STAY:
            return {"state": st.value, "cleared": cleared}
        self.fault_reason = None
        self._go(S.READY, "re-armed after fault" if st is S.FAULT else "armed")
        return {"state": self.state.value}

    def disarm(self) -> dict[str, Any]:
        out = self._command(E.DISARM, "disarm")
        if out is not STAY:
            self._go(S.IDLE, "disarmed")
        return {"state": self.state.value}

    def check_can_start(self, command: str, *, v: float = 0.0, omega: float = 0.0) -> None:
        if self.estop_latched:
            raise self.reject(command, f"e-stop latched ({self.estop_source}); reset first")
        self._command(E.START, command)
        if self.stop_latch is not None:
            raise self.reject(command, f"stop latched ({self.stop_latch}); re-arm first")
        kind = "teleop" if command == "teleop" else "trajectory"
        blockers = self.move_blockers(kind=kind, v=v, omega=omega)
        if blockers:
            raise self.reject(command, "cannot start: " + "; ".join(blockers))

    def start_trajectory(
        self, owner: str | None = None, token: str | None = None, *, source: str = "zenoh"
    ) -> dict[str, Any]:
        """READY -> RUNNING on a trajectory. The caller has already validated the spec."""
        self.check_can_start("start_trajectory")
        now = self.clock()
        self.lease = Lease(owner, token, now, now, "trajectory", source) if owner is not None else None
        self._go(S.RUNNING, f"trajectory started (owner {owner!r})")
        self.motion = _Motion("trajectory", owner, now, last_setpoint=now, source=source)
        return {"state": self.state.value, "owner": owner}

    def teleop(
        self,
        v_m_s: float,
        omega_rad_s: float,
        owner: str | None = None,
        token: str | None = None,
        *,
        source: str = "zenoh",
        latch_on_timeout: bool = True,
        timeout_s: float | None = None,
    ) -> dict[str, Any]:
        """A streamed setpoint. The first one starts RUNNING from READY; later ones refresh it.

        A stream started with an owner is held by its lease: later setpoints must carry its token.
        """
        if not (math.isfinite(v_m_s) and math.isfinite(omega_rad_s)):
            raise self.reject("teleop", "setpoint must be finite")
        now = self.clock()
        m = self.motion
        if self.state is S.RUNNING and m is not None:
            if m.kind != "teleop":
                who = f" (owned by {self.lease.describe(now)})" if self.lease is not None else ""
                raise self.reject("teleop", f"a trajectory is running{who}; stop it first")
            lease = self.lease
            if lease is not None and lease.token is not None:
                if not lease.matches(token):
                    self.counters.lease_refusals += 1
                    raise self.reject("teleop", f"robot owned by {lease.describe(now)}; your lease does not match")
            elif m.owner is not None and owner is not None and owner != m.owner:
                raise self.reject("teleop", f"teleop stream owned by {m.owner!r}")
        else:
            self.check_can_start("teleop", v=float(v_m_s), omega=float(omega_rad_s))
            self.lease = Lease(owner, token, now, now, "teleop", source) if owner is not None else None
            self._contact_at_start = self.flags.bumpers
            self._go(S.RUNNING, f"teleop started (owner {owner!r}, {source})")
            m = self.motion = _Motion(
                "teleop", owner, now, timeout_s=timeout_s, latch_on_timeout=latch_on_timeout, source=source
            )
        m.v, m.omega, m.last_setpoint = float(v_m_s), float(omega_rad_s), now
        if self.lease is not None:
            self.lease.last_seen = now
        return {"state": self.state.value, "v": m.v, "omega": m.omega}

    def latch_stop(self, reason: StopReason | str, detail: str = "", cause: dict[str, Any] | None = None) -> None:
        """Zero velocity and a stop that needs an explicit re-arm (except a normal end of motion).

        `cause` is the machine-readable part of why (e.g. the guard's side and distance): it goes
        into the stop event and `last_stop`, so the owner sees what stopped the robot.
        """
        text = str(reason) + (f": {detail}" if detail else "")
        if reason not in _UNLATCHED:
            self.stop_latch = text
            self.counters.latched_stops += 1
        self.lease = None
        self._apply(E.DONE if reason in _UNLATCHED else E.LATCH_STOP, text)
        self._record_stop(text, self.stop_latch is not None, cause)

    def _record_stop(self, text: str, latched: bool, cause: dict[str, Any] | None, by: str | None = None) -> None:
        self.last_stop = {"reason": text, "latched": latched, "t": self.clock(), "by": by, "cause": cause or {}}
        extra: dict[str, Any] = {"cause": cause} if cause else {}
        if by:
            extra["by"] = by
        self._emit("stop", {"reason": text, "latched": latched, **extra})

    def stop(self, reason: str = "operator stop", *, by: str | None = None) -> dict[str, Any]:
        """Operator stop: zero velocity, latched until an explicit arm. Accepted in any state.

        It latches in every state so that a stream still publishing after the stop (a ROS 2
        cmd_vel, a second client's teleop) is refused rather than resumed.
        """
        if self.state is S.RUNNING:
            self.lease = None
        text = reason + (f" (by {by})" if by else "")
        if self.state not in (S.ESTOP, S.DISCONNECTED):
            self.stop_latch = text
            self.counters.latched_stops += 1
        self._apply(E.STOP, text)
        self._record_stop(text, self.stop_latch is not None, {"kind": "operator"}, by)
        return {"state": self.state.value, "latched": self.stop_latch is not None, "cause": text}

    def estop(self, source: str, *, by: str | None = None) -> dict[str, Any]:
        """Latch the e-stop. The caller must already have written E_STOP on the wire."""
        self.counters.estops += 1
        self.estop_latched = True
        self.estop_source = source
        self.lease = None
        self.limiter.reset()
        self._apply(E.ESTOP, f"e-stop from {source}")
        self._emit("estop", {"source": source, "state": self.state.value, **({"by": by} if by else {})})
        return {"state": self.state.value, "latched": True, "source": source, "by": by}

    def reset(self) -> dict[str, Any]:
        """ESTOP/FAULT -> IDLE, only at zero velocity and with the link up. Never resumes motion."""
        st = self.state
        self._command(E.RESET, "reset")
        if not self.linked or self.last_sip_t is None:
            raise self.reject("reset", "robot not connected (the link supervisor keeps reconnecting)")
        if st is S.FAULT and not self.fault_cleared:
            raise self.reject("reset", f"fault not cleared: {self.fault_reason}")
        if not self.at_rest():
            raise self.reject(
                "reset", f"robot not at rest (v={self.robot_v:.3f} m/s, omega={self.robot_omega:.3f} rad/s)"
            )
        self.estop_latched = False
        self.estop_source = None
        self.fault_reason = None
        self.stop_latch = None
        self.motion = None
        self.lease = None
        self.limiter.reset()
        self._go(S.IDLE, "reset")
        return {"state": self.state.value}

    def heartbeat(self, owner: str, token: str | None = None) -> dict[str, Any]:
        """Renew the lease; only the holder of its token can. A name alone never renews."""
        lease = self.lease
        if lease is None or self.state is not S.RUNNING:
            return {"owner": owner, "lease": "none"}
        if lease.owner == owner and lease.matches(token):
            lease.last_seen = self.clock()
            return {"owner": owner, "lease": "renewed"}
        self.counters.lease_refusals += 1
        raise self.reject(
            "heartbeat", f"robot owned by {lease.describe(self.clock())}; this heartbeat's lease does not match"
        )

    def owner_lost(self, owner: str, token: str | None = None) -> dict[str, Any]:
        """The owner of the running motion is gone (liveliness token dropped): stop, latched."""
        lease = self.lease
        if self.state is S.RUNNING and self.motion is not None and self.motion.owner == owner:
            if lease is None or token is None or lease.matches(token):
                self.latch_stop(
                    StopReason.OWNER_LOST, detail=f"owner {owner!r}", cause={"kind": "owner_lost", "owner": owner}
                )
                return {"stopped": True, "state": self.state.value}
        return {"stopped": False, "state": self.state.value}

    def release(self, token: str | None) -> dict[str, Any]:
        """The lease holder gives the robot back: an unlatched stop."""
        lease = self.lease
        if self.state is not S.RUNNING or lease is None:
            return {"state": self.state.value, "released": False}
        if not lease.matches(token):
            self.counters.lease_refusals += 1
            raise self.reject("release", f"robot owned by {lease.describe(self.clock())}; lease does not match")
        self.latch_stop(StopReason.RELEASED, detail=f"owner {lease.owner!r}")
        return {"state": self.state.value, "released": True}

    def begin_shutdown(self) -> None:
        self.shutting_down = True
        self.lease = None
        self._apply(E.SHUTDOWN, "shutdown")

    def finish_shutdown(self) -> None:
        self.linked = False
        self._apply(E.SHUTDOWN_DONE, "shut down")

    # ------------------------------------------------------------------ the gate
    @property
    def motion_allowed(self) -> bool:
        return self.state is S.RUNNING and not self.estop_latched and self.stop_latch is None

    def gate(self, v_m_s: float, omega_rad_s: float, dt: float) -> tuple[float, float]:
        """Every velocity that leaves the service passes here: zero unless RUNNING, then limited."""
        if not self.motion_allowed:
            self.limiter.reset()
            return 0.0, 0.0
        if self.collision is not None:
            v_m_s, omega_rad_s = self.collision.limit(self.clock(), v_m_s, omega_rad_s)
        if self.flags.bumpers:
            front, rear = self.flags.bumpers >> 8, self.flags.bumpers & 0xFF
            cap = self.RECOVERY_SPEED_M_S
            v_m_s = max(-cap if not rear else 0.0, min(cap if not front else 0.0, v_m_s))
            omega_rad_s = 0.0
        return self.limiter.apply(v_m_s, omega_rad_s, dt)

    def regate(self, v_m_s: float, omega_rad_s: float) -> tuple[float, float]:
        """The command already gated (and on the wire), against what the collision guard has learned
        since: lowered if new readings ask for it, never raised. The limiter continues from it."""
        if not self.motion_allowed:
            self.limiter.reset()
            return 0.0, 0.0
        if self.collision is None:
            return v_m_s, omega_rad_s
        v, w = self.collision.limit(self.clock(), v_m_s, omega_rad_s)
        if v != v_m_s or w != omega_rad_s:
            self.limiter.v, self.limiter.omega = v, w
        return v, w

    def owner_status(self) -> dict[str, Any] | None:
        lease, m = self.lease, self.motion
        if lease is None or m is None or lease.owner is None:
            return None
        now = self.clock()
        return {
            "name": lease.owner,
            "since_s": lease.since,
            "age_s": now - lease.since,
            "lease_s": self.timeouts.lease_s,
            "kind": lease.kind,
            "source": lease.source,
        }

    def status(self) -> dict[str, Any]:
        m = self.motion
        f = self.flags
        return {
            "state": self.state.value,
            "estop_latched": self.estop_latched,
            "estop_source": self.estop_source,
            "stop_latch": self.stop_latch,
            "last_stop": self.last_stop,
            "fault": self.fault_reason,
            "fault_cleared": self.fault_cleared,
            "motion": None
            if m is None
            else {"kind": m.kind, "owner": m.owner, "started": m.started, "source": m.source},
            "owner": self.owner_status(),
            "battery_low": self.battery_low,
            "linked": self.linked,
            "robot_flags": {
                "stall": f.stall,
                "bumpers": f.bumpers,
                "stop_button": f.stop_button,
                "battery_v": f.battery_v,
            },
            "blockers": self.move_blockers() if self.state in (S.IDLE, S.READY) else [],
            "counters": self.counters.as_dict(),
            "collision": None if self.collision is None else self.collision_status(),
        }

    def collision_status(self) -> dict[str, Any]:
        """The guard's view plus the contact latch (a bumper or stall stop needs a re-arm)."""
        assert self.collision is not None
        d = self.collision.status()
        latch = self.stop_latch
        d["contact_latch"] = latch if latch and latch.startswith((StopReason.BUMPER, StopReason.STALL)) else None
        return d
