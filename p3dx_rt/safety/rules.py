"""The supervisor's state and the rules that observe the robot: link events, SIPs, timers, latches.

`SafetySupervisor` (in `supervisor`) adds the operator commands and the gate on top. No
observation here is ever refused, and none starts a motion: they record, latch, stop or fault.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from p3dx_rt.authority import Refusal
from p3dx_rt.collision import CollisionGuard, describe_bumpers

from .limits import Counters, Lease, SafetyLimits, SafetyTimeouts, VelocityLimiter
from .stops import _UNLATCHED, StopReason
from .table import (
    CONNECTED_STATES,
    LEGAL_TRANSITIONS,
    REFUSE,
    TABLE,
    CommandRejected,
    E,
    Event,
    IllegalTransition,
    Outcome,
    S,
    ServiceState,
    Transition,
)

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


class _SupervisorRules:
    """The supervisor's state, its table moves and its observations; `SafetySupervisor` is the whole."""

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

    def reject(
        self, command: str, reason: str, *, code: Refusal = Refusal.STATE, owner: str | None = None
    ) -> CommandRejected:
        """Count and publish a refused command; returns the exception for the caller to raise."""
        self.counters.rejected += 1
        self._emit("rejected", {"command": command, "reason": reason, "state": self.state.value})
        return CommandRejected(reason, code=code, owner=owner)

    def _command(self, event: Event, command: str) -> Outcome:
        out = TABLE[self.state, event]
        if out == REFUSE:
            reason, code, owner = self._refusal(event)
            raise self.reject(command, reason, code=code, owner=owner)
        return out

    def _refusal(self, event: Event) -> tuple[str, Refusal, str | None]:
        st = self.state
        if self.estop_latched and event in (E.ARM, E.START):
            return f"e-stop latched ({self.estop_source}); reset first", Refusal.ESTOP_LATCHED, None
        if event is E.ARM:
            return f"cannot arm in {st.value}", Refusal.STATE, None
        if event is E.DISARM:
            return f"cannot disarm in {st.value} (stop first)", Refusal.STATE, None
        if event is E.START:
            if st is S.RUNNING and self.lease is not None:
                lease = self.lease
                return f"robot owned by {lease.describe(self.clock())}; stop it first", Refusal.BUSY, lease.owner
            return f"cannot start in {st.value} (arm first)", Refusal.STATE, None
        if event is E.RESET:
            return f"nothing to reset in {st.value}", Refusal.STATE, None
        return f"{event.value} not allowed in {st.value}", Refusal.STATE, None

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

    def not_at_rest(self) -> str:
        """Why `at_rest` is false, in the operator's terms: still moving, or standing still but
        not yet for `rest_hold_s` (a reset at once after a stop reads v = 0 and is refused)."""
        motion = f"v={self.robot_v:.3f} m/s, omega={self.robot_omega:.3f} rad/s"
        if self._rest_since is None or self.last_sip_t is None:
            return f"robot not at rest ({motion})"
        still, hold = self.last_sip_t - self._rest_since, self.limits.rest_hold_s
        return (
            f"robot not at rest yet ({motion}; standing still for {still:.2f} s of the {hold:.2f} s "
            "that limits.rest_hold_s requires): try again in a moment"
        )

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
            why.append(
                self.not_at_rest()
                if held_rest
                else f"robot not at rest (v={self.robot_v:.3f} m/s, omega={self.robot_omega:.3f} rad/s)"
            )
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
