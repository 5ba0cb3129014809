"""`RobotState`: one decoded SIP in SI units, the value every layer above the driver consumes."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class RobotState:
    """Robot state at the arrival of one SIP.

    Units: s, m, rad, m/s, rad/s, V. ``theta`` is wrapped to (-pi, pi]; ``x``/``y`` are the
    unwrapped odometry (they do not jump at the robot's 15-bit position wrap). ``bumpers_front``/
    ``bumpers_rear`` are segment bit masks (bit k = segment k). ``sonar`` holds
    ``(sonar number, range_m)`` for the readings new in this SIP. ``fault_flags`` is None when the
    robot does not send the field.
    """

    t: float
    seq: int
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    v: float = 0.0
    omega: float = 0.0
    v_left: float = 0.0
    v_right: float = 0.0
    battery_v: float = 0.0
    motors_enabled: bool = False
    moving: bool = False
    stall_left: bool = False
    stall_right: bool = False
    bumpers_front: int = 0
    bumpers_rear: int = 0
    estop_pressed: bool = False
    flags: int = 0
    sonar: tuple[tuple[int, float], ...] = ()
    fault_flags: int | None = None

    @property
    def stalled(self) -> bool:
        return self.stall_left or self.stall_right

    @property
    def bumped(self) -> bool:
        return bool(self.bumpers_front or self.bumpers_rear)

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (sonar as lists) for JSON telemetry."""
        d = asdict(self)
        d["sonar"] = [list(r) for r in self.sonar]
        return d
