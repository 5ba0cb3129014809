"""The identification run's reference: a figure-eight whose speed and curvature keep changing.

Why a trajectory of its own: batch identification needs inputs that never settle. On model (1) a
constant-speed path needs no steady torque, so a circle's regressors vanish after the start-up;
and an ARCOS servo's lag only shows while its set-point moves. The Gerono figure-eight
(x = a sin p, y = a sin p cos p) reverses its curvature twice per lap (rich in u_A and RVEL steps),
and a time warp p(t) = w t + (e w / w_m) sin(w_m t) modulates the speed by +-e at the rate w_m
(rich in u_P and VEL steps). Everything is closed form, so ``sample(t)`` is exact at any t.
"""

from __future__ import annotations

import math
from typing import Any, Literal, Self

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .model import wrap_angle
from .reference import RefSample, TrajectoryBase

__all__ = ["Excite", "ExciteTrajectory"]

_MAX_SPEED = 5.0  # the same bound as every other trajectory spec
_TWO_PI = 2.0 * math.pi


class Excite(BaseModel):
    """Speed- and curvature-modulated figure-eight for identification runs (endless)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, strict=True)

    type: Literal["excite"] = "excite"
    size: float = Field(1.0, gt=0, le=100.0, description="half-width a of the figure-eight, m")
    period: float = Field(40.0, gt=1.0, le=3600.0, description="mean lap time, s")
    speed_mod: float = Field(0.6, ge=0.0, lt=1.0, description="relative speed modulation e (0 = none)")
    mod_period: float = Field(6.0, gt=0.5, le=3600.0, description="period of the speed modulation, s")
    center_x: float = Field(0.0, ge=-1.0e4, le=1.0e4)
    center_y: float = Field(0.0, ge=-1.0e4, le=1.0e4)
    orientation: float = Field(0.0, ge=-100.0, le=100.0, description="rotation of the figure, rad")

    @model_validator(mode="after")
    def _speed(self) -> Self:
        peak = self.peak_speed()
        if peak > _MAX_SPEED:
            raise ValueError(f"peak speed {peak:.3g} m/s exceeds {_MAX_SPEED} m/s (lower size or raise period)")
        return self

    def peak_speed(self) -> float:
        """Largest |v| over a lap: a sqrt(cos^2 p + cos^2 2p) <= a sqrt(2), times the fastest p'."""
        w = _TWO_PI / self.period
        return self.size * math.sqrt(2.0) * w * (1.0 + self.speed_mod)

    def build(self) -> ExciteTrajectory:
        return ExciteTrajectory(self)


class ExciteTrajectory(TrajectoryBase):
    duration: float | None = None

    def __init__(self, spec: Excite) -> None:
        self.spec = spec
        self._w = _TWO_PI / spec.period
        self._wm = _TWO_PI / spec.mod_period
        self._co, self._so = math.cos(spec.orientation), math.sin(spec.orientation)

    def _phase(self, t: Any, lib: Any) -> tuple[Any, Any, Any]:
        """p, p', p'' of the time warp."""
        w, wm, e = self._w, self._wm, self.spec.speed_mod
        p = w * t + (e * w / wm) * lib.sin(wm * t)
        pd = w * (1.0 + e * lib.cos(wm * t))
        pdd = -w * e * wm * lib.sin(wm * t)
        return p, pd, pdd

    def _rows(self, t: Any, lib: Any) -> tuple[Any, ...]:
        a = self.spec.size
        p, pd, pdd = self._phase(t, lib)
        sp, cp = lib.sin(p), lib.cos(p)
        s2, c2 = lib.sin(2 * p), lib.cos(2 * p)
        x, y = a * sp, 0.5 * a * s2
        dx, dy = a * cp, a * c2  # d/dp
        ddx, ddy = -a * sp, -2.0 * a * s2  # d2/dp2
        vx, vy = dx * pd, dy * pd
        ax, ay = ddx * pd * pd + dx * pdd, ddy * pd * pd + dy * pdd
        om = (vx * ay - vy * ax) / (vx * vx + vy * vy)
        co, so = self._co, self._so
        X = self.spec.center_x + co * x - so * y
        Y = self.spec.center_y + so * x + co * y
        VX, VY = co * vx - so * vy, so * vx + co * vy
        return X, Y, VX, VY, om

    def sample(self, t: float) -> RefSample:
        X, Y, VX, VY, om = self._rows(float(t), math)
        return RefSample(X, Y, wrap_angle(math.atan2(VY, VX)), VX, VY, om)

    def sample_many(self, ts: np.ndarray, unwrap: bool = False) -> np.ndarray:
        t = np.asarray(ts, dtype=float).ravel()
        X, Y, VX, VY, om = self._rows(t, np)
        th = np.arctan2(VY, VX)
        if unwrap and th.size:
            th = np.unwrap(th)
        return np.column_stack([X, Y, th, VX, VY, om])


def placed_at(x: float, y: float, theta: float, *, size: float = 1.0, period: float = 40.0) -> dict[str, Any]:
    """The excite spec (as a dict) that starts at (x, y) heading ``theta``: the figure's centre is the
    start point and its first tangent is 45 deg in the figure's frame."""
    return Excite(
        size=size, period=period, center_x=x, center_y=y, orientation=math.remainder(theta - math.pi / 4, _TWO_PI)
    ).model_dump(mode="json")
