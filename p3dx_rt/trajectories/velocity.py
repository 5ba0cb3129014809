"""Velocity (teleop) mode: the unicycle integral of the latest (v, omega) set-point."""

from __future__ import annotations

import bisect
import collections
import math
from typing import Literal

from pydantic import Field

from ..model import wrap_angle
from ..reference import RefSample, TrajectoryBase
from .base import MAX_SPEED_M_S, Angle, Coord, _Spec


class VelocityMode(_Spec):
    """Teleop: the reference is the unicycle integral of (v, omega) from the start pose.

    The built trajectory accepts new set-points with ``set_command(t, v, omega)``; the pose is
    carried over exactly (closed-form arcs), so the reference stays continuous.
    """

    type: Literal["velocity"] = "velocity"
    v: float = Field(0.0, ge=-MAX_SPEED_M_S, le=MAX_SPEED_M_S, description="m/s")
    omega: float = Field(0.0, ge=-10.0, le=10.0, description="rad/s")
    start_x: Coord = 0.0
    start_y: Coord = 0.0
    start_theta: Angle = 0.0
    duration: float | None = Field(None, gt=0, le=1.0e7, description="s; None = until replaced")

    def build(self) -> VelocityTrajectory:
        return VelocityTrajectory(self)


def _arc_pose(x: float, y: float, th: float, v: float, om: float, dt: float) -> tuple[float, float, float]:
    if abs(om * dt) < 1e-6:
        # series of sin(om dt)/om etc.: avoids 0/0 and keeps full precision for straight motion
        thm = th + 0.5 * om * dt
        d = v * dt * (1.0 - (om * dt) ** 2 / 24.0)
        return x + d * math.cos(thm), y + d * math.sin(thm), th + om * dt
    th1 = th + om * dt
    r = v / om
    return x + r * (math.sin(th1) - math.sin(th)), y - r * (math.cos(th1) - math.cos(th)), th1


class VelocityTrajectory(TrajectoryBase):
    #: how many past command segments are kept for sampling in the past
    HISTORY = 1024

    def __init__(self, spec: VelocityMode) -> None:
        self.spec = spec
        self.duration: float | None = spec.duration
        # segments: (t_start, x, y, theta_unwrapped, v, omega)
        self._seg: collections.deque[tuple[float, float, float, float, float, float]] = collections.deque(
            [(0.0, spec.start_x, spec.start_y, spec.start_theta, spec.v, spec.omega)], maxlen=self.HISTORY
        )
        self._t_starts: list[float] = [0.0]

    def set_command(self, t: float, v: float, omega: float) -> None:
        """New teleop set-point from time t on (t must not go back in time)."""
        if not (math.isfinite(t) and math.isfinite(v) and math.isfinite(omega)):
            raise ValueError(f"teleop command must be finite, got t={t!r}, v={v!r}, omega={omega!r}")
        if abs(v) > MAX_SPEED_M_S or abs(omega) > 10.0:
            raise ValueError(f"teleop command out of range: |v| <= {MAX_SPEED_M_S} m/s, |omega| <= 10 rad/s")
        last = self._seg[-1]
        if t < last[0]:
            raise ValueError(f"teleop command time {t} is before the previous one ({last[0]})")
        x, y, th = _arc_pose(last[1], last[2], last[3], last[4], last[5], t - last[0])
        self._seg.append((t, x, y, th, float(v), float(omega)))
        self._t_starts = [s[0] for s in self._seg]

    def sample(self, t: float) -> RefSample:
        if self.duration is not None and t > self.duration:
            seg = self._find(self.duration)
            x, y, th = _arc_pose(seg[1], seg[2], seg[3], seg[4], seg[5], self.duration - seg[0])
            return RefSample(x, y, wrap_angle(th), 0.0, 0.0, 0.0)
        seg = self._find(t)
        t0, x0, y0, th0, v, om = seg
        x, y, th = _arc_pose(x0, y0, th0, v, om, t - t0)
        c, s = math.cos(th), math.sin(th)
        return RefSample(x, y, wrap_angle(th), v * c, v * s, om)

    def _find(self, t: float) -> tuple[float, float, float, float, float, float]:
        k = bisect.bisect_right(self._t_starts, t) - 1
        return self._seg[max(k, 0)]
