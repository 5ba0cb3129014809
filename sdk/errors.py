"""The SDK's exceptions: each says what happened, in the service's own words where it gave any.

All derive from `RobotError`, so `except p3dx_rt.RobotError` catches everything the robot side can
do to a user's program; programming mistakes (a bad spec) stay `ValueError`s.
"""

from __future__ import annotations

__all__ = ["RobotError", "RobotRefused", "RobotLost", "MotionStopped"]


class RobotError(Exception):
    """Base of every error the robot, its service or the network raise through the SDK."""


class RobotRefused(RobotError):
    """The service refused a command; nothing changed. `.reason` is its text (for people), `.code`
    the kind of refusal (`p3dx_rt.authority.Refusal`'s values: "not_owner", "busy", "anonymous",
    "estop_latched", "invalid", ...; for programs) and `.owner` who holds the robot when that is
    why (else None). Both come from the reply's own fields, never from the text."""

    def __init__(self, command: str, reason: str, owner: str | None = None, code: str | None = None) -> None:
        self.command = command
        self.reason = reason
        self.owner = owner
        self.code = code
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
