"""The closed-form paths: circle, line and figure eight (specs and exact samplers)."""

from __future__ import annotations

import math
from typing import Any, Literal, Self

import numpy as np
from pydantic import Field, model_validator

from ..model import wrap_angle
from ..reference import RefSample, TrajectoryBase
from .base import _TWO_PI, MAX_SPEED_M_S, Angle, Coord, _wrap_np
from .pathspec import _PathSpec

# ------------------------------------------------------------------------------------------------
# Circle
# ------------------------------------------------------------------------------------------------


class Circle(_PathSpec):
    """Constant-speed circle; the default is the notes' case: R = 1 m at 0.2 rad/s from (1, 0) heading +y."""

    type: Literal["circle"] = "circle"
    center_x: Coord = 0.0
    center_y: Coord = 0.0
    radius: float = Field(1.0, gt=0, le=1000.0, description="m")
    omega: float = Field(0.2, gt=0, le=10.0, description="angular rate about the centre, rad/s")
    direction: Literal["ccw", "cw"] = "ccw"
    phase: Angle = Field(0.0, description="polar angle of the start point about the centre, rad")

    @model_validator(mode="after")
    def _speed(self) -> Self:
        if self.radius * self.omega > MAX_SPEED_M_S:
            raise ValueError(f"radius*omega = {self.radius * self.omega:.3g} m/s exceeds {MAX_SPEED_M_S} m/s")
        return self

    def nominal(self) -> CircleTrajectory:
        return CircleTrajectory(self)


class CircleTrajectory(TrajectoryBase):
    duration: float | None = None

    def __init__(self, spec: Circle) -> None:
        self.spec = spec
        self._s = 1.0 if spec.direction == "ccw" else -1.0
        self._w = self._s * spec.omega
        self._half = self._s * 0.5 * math.pi

    def sample(self, t: float) -> RefSample:
        sp = self.spec
        phi = sp.phase + self._w * t
        c, s = math.cos(phi), math.sin(phi)
        rw = sp.radius * self._w
        return RefSample(
            sp.center_x + sp.radius * c,
            sp.center_y + sp.radius * s,
            wrap_angle(phi + self._half),
            -rw * s,
            rw * c,
            self._w,
        )

    def _many(self, ts: np.ndarray) -> np.ndarray:
        sp = self.spec
        phi = sp.phase + self._w * np.asarray(ts, dtype=float)
        c, s = np.cos(phi), np.sin(phi)
        rw = sp.radius * self._w
        return np.column_stack(
            [
                sp.center_x + sp.radius * c,
                sp.center_y + sp.radius * s,
                _wrap_np(phi + self._half),
                -rw * s,
                rw * c,
                np.full_like(phi, self._w),
            ]
        )


# ------------------------------------------------------------------------------------------------
# Line
# ------------------------------------------------------------------------------------------------


class Line(_PathSpec):
    """Straight line from (start_x, start_y) at ``speed``; ends at rest after ``length`` (or ``duration``
    of nominal travel), endless without either."""

    type: Literal["line"] = "line"
    start_x: Coord = 0.0
    start_y: Coord = 0.0
    heading: Angle = Field(0.0, description="direction of travel, rad")
    speed: float = Field(0.2, ge=0, le=MAX_SPEED_M_S, description="m/s")
    length: float | None = Field(None, gt=0, le=1.0e5, description="m; stop after this distance")
    duration: float | None = Field(None, gt=0, le=1.0e7, description="s; stop after this time")

    @model_validator(mode="after")
    def _ends(self) -> Self:
        if self.length is not None and self.duration is not None:
            raise ValueError("give length or duration, not both")
        if self.length is not None and self.speed == 0:
            raise ValueError("a line with a length needs a positive speed")
        return self

    def nominal(self) -> LineTrajectory:
        return LineTrajectory(self)


class LineTrajectory(TrajectoryBase):
    def __init__(self, spec: Line) -> None:
        self.spec = spec
        self._c, self._s = math.cos(spec.heading), math.sin(spec.heading)
        self._th = wrap_angle(spec.heading)
        if spec.length is not None:
            self.duration: float | None = spec.length / spec.speed
        else:
            self.duration = spec.duration

    def sample(self, t: float) -> RefSample:
        sp = self.spec
        v = sp.speed
        if self.duration is not None and t >= self.duration:
            t, v = self.duration, 0.0
        d = sp.speed * t
        return RefSample(sp.start_x + d * self._c, sp.start_y + d * self._s, self._th, v * self._c, v * self._s, 0.0)

    def _many(self, ts: np.ndarray) -> np.ndarray:
        sp = self.spec
        ts = np.asarray(ts, dtype=float)
        v = np.full_like(ts, sp.speed)
        if self.duration is not None:
            after = ts >= self.duration
            ts = np.where(after, self.duration, ts)
            v = np.where(after, 0.0, v)
        d = sp.speed * ts
        return np.column_stack(
            [
                sp.start_x + d * self._c,
                sp.start_y + d * self._s,
                np.full_like(ts, self._th),
                v * self._c,
                v * self._s,
                np.zeros_like(ts),
            ]
        )


# ------------------------------------------------------------------------------------------------
# Figure eight
# ------------------------------------------------------------------------------------------------


class Figure8(_PathSpec):
    """Lemniscate traced once per ``period``.

    gerono:    x = a sin(p),             y = a sin(p) cos(p)        (starts at the centre, crossing)
    bernoulli: x = a cos(p)/(1+sin^2 p), y = a sin(p)cos(p)/(1+sin^2 p)  (starts at (a, 0), heading +y)

    with p = 2 pi t / period + phase, then rotated by ``orientation`` and shifted to the centre.
    """

    type: Literal["figure8"] = "figure8"
    shape: Literal["gerono", "bernoulli"] = "gerono"
    size: float = Field(1.0, gt=0, le=1000.0, description="half-width a of the lemniscate, m")
    period: float = Field(60.0, ge=0.5, le=1.0e6, description="s per full figure")
    center_x: Coord = 0.0
    center_y: Coord = 0.0
    orientation: Angle = 0.0
    phase: Angle = 0.0

    @model_validator(mode="after")
    def _speed(self) -> Self:
        # peak speed: gerono at p = 0 is a w sqrt(2); bernoulli at p = 0 is a w
        w = _TWO_PI / self.period
        peak = self.size * w * (math.sqrt(2.0) if self.shape == "gerono" else 1.0)
        if peak > MAX_SPEED_M_S:
            raise ValueError(f"peak speed {peak:.3g} m/s exceeds {MAX_SPEED_M_S} m/s; increase period or reduce size")
        return self

    def nominal(self) -> Figure8Trajectory:
        return Figure8Trajectory(self)


class Figure8Trajectory(TrajectoryBase):
    duration: float | None = None

    def __init__(self, spec: Figure8) -> None:
        self.spec = spec
        self._w = _TWO_PI / spec.period
        self._co, self._so = math.cos(spec.orientation), math.sin(spec.orientation)

    def _local(self, p: Any, lib: Any) -> tuple[Any, Any, Any, Any, Any, Any]:
        """Position and first/second derivatives with respect to p, in the lemniscate's frame."""
        a = self.spec.size
        s, c = lib.sin(p), lib.cos(p)
        if self.spec.shape == "gerono":
            s2, c2 = 2.0 * s * c, c * c - s * s
            return a * s, 0.5 * a * s2, a * c, a * c2, -a * s, -2.0 * a * s2
        d = 1.0 + s * s
        d2, d3 = d * d, d * d * d
        x, y = a * c / d, a * s * c / d
        dx = -a * s * (3.0 - s * s) / d2
        dy = a * (1.0 - 3.0 * s * s) / d2
        ddx = -a * c * (3.0 - 12.0 * s * s + s**4) / d3
        ddy = 2.0 * a * c * s * (3.0 * s * s - 5.0) / d3
        return x, y, dx, dy, ddx, ddy

    def sample(self, t: float) -> RefSample:
        sp = self.spec
        w = self._w
        x, y, dx, dy, ddx, ddy = self._local(sp.phase + w * t, math)
        vx, vy = dx * w, dy * w
        om = w * (dx * ddy - dy * ddx) / (dx * dx + dy * dy)
        co, so = self._co, self._so
        rvx, rvy = co * vx - so * vy, so * vx + co * vy
        return RefSample(
            sp.center_x + co * x - so * y, sp.center_y + so * x + co * y, math.atan2(rvy, rvx), rvx, rvy, om
        )

    def _many(self, ts: np.ndarray) -> np.ndarray:
        sp = self.spec
        w = self._w
        x, y, dx, dy, ddx, ddy = self._local(sp.phase + w * np.asarray(ts, dtype=float), np)
        vx, vy = dx * w, dy * w
        om = w * (dx * ddy - dy * ddx) / (dx * dx + dy * dy)
        co, so = self._co, self._so
        rvx, rvy = co * vx - so * vy, so * vx + co * vy
        return np.column_stack(
            [sp.center_x + co * x - so * y, sp.center_y + so * x + co * y, np.arctan2(rvy, rvx), rvx, rvy, om]
        )
