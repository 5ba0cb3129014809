"""Safety core of the robot service: the state machine, the stop latches, leases and the limiter.

Everything here is pure: time comes in as floats from an injected clock, nothing does I/O. The
service asks this package *whether* and *what* to command; it never decides safety on its own.
The rules hold even if the controller is wrong, because every velocity goes through `gate()`.

The state machine is one table, `TABLE[(state, event)]`, with an outcome for every pair:
a target state, `STAY` (accepted, state unchanged) or `REFUSE` (a command is refused with a
reason; an observation is ignored). Link events (connect attempts, link loss, stale state) are
never refused: the link supervisor can always reconnect underneath a latched e-stop or a fault,
so no event sequence can wedge the service (tests walk the table and a stateful property test
checks recoverability).

Modules: ``table`` (states, events, the table, transitions, refusals), ``stops`` (stop reasons),
``limits`` (limits, timeouts, the velocity limiter, leases, counters), ``rules`` (the
supervisor's state and its observations: link, SIPs, timers, latches) and ``supervisor`` (the
commands, the gate and the status). Who may ask (principals) is apart, in `p3dx_rt.authority`.
"""

from __future__ import annotations

from .limits import Counters, Lease, SafetyLimits, SafetyTimeouts, VelocityLimiter
from .stops import StopReason
from .supervisor import SafetySupervisor
from .table import (
    CONNECTED_STATES,
    LEGAL_TRANSITIONS,
    MOTION_STATES,
    REFUSE,
    STAY,
    TABLE,
    CommandRejected,
    Event,
    IllegalTransition,
    ServiceState,
    Transition,
)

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
