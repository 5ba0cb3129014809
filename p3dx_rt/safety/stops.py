"""Why a stop happened, and which stops end a motion normally instead of latching."""

from __future__ import annotations

import enum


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
