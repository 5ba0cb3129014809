"""What every trajectory module shares: the spec and sampler bases, the profile limits, the start pose."""

from __future__ import annotations

import math
from typing import Annotated, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..reference import Trajectory

#: No reference may ask for more than this (m/s); the P3-DX tops out at 1.2 m/s.
MAX_SPEED_M_S = 5.0
_COORD = 1.0e4  # |x|, |y| bound (m): a typo like 1e9 is rejected rather than silently driven at
_TWO_PI = 2.0 * math.pi


def _wrap_np(a: np.ndarray) -> np.ndarray:
    w = np.mod(a + math.pi, _TWO_PI)
    w = np.where(w <= 0.0, w + _TWO_PI, w)
    return w - math.pi


class _Spec(BaseModel):
    """Base of the trajectory specs: what remote clients send, so no type coercion ("1.0" or true
    for a number is refused) wherever the spec is validated, also when nested in another model."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, strict=True)

    def build(self) -> Trajectory:  # pragma: no cover - overridden
        raise NotImplementedError


class ProfileLimits(BaseModel):
    """What the time profile may ask of the robot (SI units). The defaults sit inside the ARCOS
    firmware's default acceleration limits (0.3 m/s^2, 100 deg/s^2) and the service's speed and
    turn-rate limits, so the firmware never has to clip the reference."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    max_speed_m_s: float = Field(0.75, gt=0, le=MAX_SPEED_M_S)
    max_accel_m_s2: float = Field(0.25, gt=0, le=10.0)
    max_turn_rate_rad_s: float = Field(1.5, gt=0, le=10.0)
    max_turn_accel_rad_s2: float = Field(1.2, gt=0, le=50.0)

    def capped(self, **caps: float | None) -> ProfileLimits:
        """These limits, each lowered to the given cap where the cap is smaller."""
        now = self.model_dump()
        upd = {k: min(now[k], float(v)) for k, v in caps.items() if v is not None}
        return self.model_copy(update=upd)

    def of(self, demand: str) -> float:
        """The limit on one kind of demand: "speed", "accel", "turn_rate" or "turn_accel" (`DEMANDS`)."""
        return {
            "speed": self.max_speed_m_s,
            "accel": self.max_accel_m_s2,
            "turn_rate": self.max_turn_rate_rad_s,
            "turn_accel": self.max_turn_accel_rad_s2,
        }[demand]


#: the kinds of demand a reference makes, in the order reports list them
DEMANDS = ("speed", "accel", "turn_rate", "turn_accel")


Coord = Annotated[float, Field(ge=-_COORD, le=_COORD)]
Angle = Annotated[float, Field(ge=-100.0, le=100.0, description="rad")]


class StartPose(NamedTuple):
    """Where the robot is when the trajectory starts: pose and signed speed along the heading."""

    x: float
    y: float
    theta: float
    v: float = 0.0


#: the robot counts as already on the path's start within these (no approach segment then)
START_TOL_M = 0.02
START_TOL_RAD = math.radians(15.0)
START_TOL_SPEED = 0.02
