"""The SDK's exceptions: each says what happened, in the service's own words where it gave any.

All derive from `RobotError`, so `except p3dx_rt.RobotError` catches everything the robot side can
do to a user's program; programming mistakes (a bad spec) stay `ValueError`s.
"""

from __future__ import annotations

import re

__all__ = ["RobotError", "RobotRefused", "RobotLost", "MotionStopped"]

#: the owner as the service's refusals name it: the safety supervisor's lease ("owned by 'alice'") or
#: the authority rules' principal key ("driven by zenoh:alice", "driven by ros2:<node>")
_OWNER = re.compile(r"owned by '([^']+)'|driven by (?:[a-z0-9]+):([^,;\s]+)")


class RobotError(Exception):
    """Base of every error the robot, its service or the network raise through the SDK."""


class RobotRefused(RobotError):
    """The service refused a command; nothing changed. `.reason` is its text, `.owner` who holds the
    robot when that is why (else None)."""

    def __init__(self, command: str, reason: str, owner: str | None = None) -> None:
        self.command = command
        self.reason = reason
        m = _OWNER.search(reason)
        self.owner = owner if owner is not None else (next(g for g in m.groups() if g) if m else None)
        super().__init__(reason if reason.startswith(f"{command} refused") else f"{command} refused: {reason}")


class RobotLost(RobotError):
    """The service, its host, the Zenoh router or the link is gone (no answer, token vanished,
    telemetry stale). Whatever this client started stops on the robot side by the dead-man."""


class MotionStopped(RobotError):
    """The motion this client owned was stopped by something else; `.cause` says what, `.outcome`
    is the `Outcome` name (`estopped`, `fault`, `deadman`, `preempted`, `stopped`)."""

    def __init__(self, cause: str, outcome: str = "stopped") -> None:
        self.cause = cause
        self.outcome = outcome
        super().__init__(cause)
