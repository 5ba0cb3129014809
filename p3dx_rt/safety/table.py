"""The service state machine as one table: states, events, and an outcome for every pair.

`TABLE[(state, event)]` is a target state, `STAY` (accepted, state unchanged) or `REFUSE` (a
command is refused with a reason; an observation is ignored). Link events are never refused, so
no event sequence can wedge the service.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any

from p3dx_rt.authority import Refusal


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
    """A command was refused; `reason` says why in words an operator understands, `code` the kind
    of refusal for programs, `owner` who holds the robot when that is why."""

    def __init__(self, reason: str, *, code: Refusal = Refusal.STATE, owner: str | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.code = code
        self.owner = owner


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
