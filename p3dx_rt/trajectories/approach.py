"""Planning: the approach a differential drive would drive (turn in place, drive, turn), then the path.

From the robot's pose the plan is: brake to rest along its motion if it moves (forwards or back),
turn in place toward the path's start, drive straight to it, turn in place onto the path's
heading, then the path from rest to rest (:class:`ProfiledTrajectory`, or :class:`ScaledPath`
where a finite path asks for more than the limits). Every piece is rest-to-rest with the smooth
3u^2 - 2u^3 speed ramps inside the limits, so the reference after the approach is the path's own
profile, not a modified one. Turning in place is a reference with v = 0: the controller leans on
the reference heading when its desired velocity vanishes (``ControllerConfig.heading_blend_m_s``).
"""

from __future__ import annotations

import itertools
import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from ..reference import RefSample, Trajectory, TrajectoryBase
from .base import START_TOL_M, START_TOL_RAD, START_TOL_SPEED, ProfileLimits, StartPose, _wrap_np
from .profile import ProfiledTrajectory, _smooth
from .timescale import ScaledPath

if TYPE_CHECKING:
    from .pathspec import _PathSpec

#: a turn smaller than this is not driven; a drive shorter than this is left to the controller
_MIN_TURN_RAD = math.radians(2.0)
_MIN_DRIVE_M = 0.05


class _Move:
    """Rest-to-rest motion over ``dist`` (>= 0) with speed <= vmax and |acceleration| <= amax.

    The speed follows 3u^2 - 2u^3 up and down (peak acceleration 1.5 x the ramp's mean), with a
    cruise between when the distance allows it, else a lower peak speed.
    """

    def __init__(self, dist: float, vmax: float, amax: float) -> None:
        self.dist = dist
        v = vmax
        if dist < 1.5 * v * v / amax:  # both ramps together cover v * (1.5 v / a)
            v = math.sqrt(amax * dist / 1.5)
        self.v = v
        self.ramp = 1.5 * v / amax if v > 0 else 0.0
        self.cruise = (dist - v * self.ramp) / v if v > 0 else 0.0
        self.duration = 2.0 * self.ramp + max(self.cruise, 0.0)

    def many(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance, speed) at times t."""
        v, r, c = self.v, self.ramp, max(self.cruise, 0.0)
        if v == 0.0:
            z = np.zeros_like(t)
            return z, z
        t = np.clip(t, 0.0, self.duration)
        u1 = np.clip(t / r, 0.0, 1.0)
        u2 = np.clip((t - r - c) / r, 0.0, 1.0)
        s = np.where(
            t < r,
            v * r * (u1**3 - 0.5 * u1**4),
            np.where(t < r + c, 0.5 * v * r + v * (t - r), 0.5 * v * r + v * c + v * r * (u2 - u2**3 + 0.5 * u2**4)),
        )
        sd = np.where(t < r, v * _smooth(u1), np.where(t < r + c, v, v * (1.0 - _smooth(u2))))
        return np.minimum(s, self.dist), sd


class Segment(NamedTuple):
    """One piece of a plan, for previews and replies."""

    kind: str  # "brake", "turn", "drive", "path"
    start_s: float
    duration_s: float | None
    detail: dict[str, float]


class _Piece:
    """A sampled approach piece: rows (x, y, theta, vx, vy, omega) over [0, duration]."""

    duration: float
    kind: str
    detail: dict[str, float]

    def many(self, t: np.ndarray) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError


class _Turn(_Piece):
    kind = "turn"

    def __init__(self, x: float, y: float, th0: float, dth: float, lim: ProfileLimits) -> None:
        self.x, self.y, self.th0 = x, y, th0
        self.sign = 1.0 if dth >= 0 else -1.0
        self.move = _Move(abs(dth), lim.max_turn_rate_rad_s, lim.max_turn_accel_rad_s2)
        self.duration = self.move.duration
        self.detail = {"angle_deg": math.degrees(dth), "peak_turn_rate_deg_s": math.degrees(self.move.v)}

    def many(self, t: np.ndarray) -> np.ndarray:
        s, sd = self.move.many(t)
        z = np.zeros_like(t)
        return np.column_stack([z + self.x, z + self.y, _wrap_np(self.th0 + self.sign * s), z, z, self.sign * sd])


class _Drive(_Piece):
    """Straight from (x, y) along ``th`` over ``dist``; ``v0`` != 0 makes it a brake from that signed
    speed (negative: the robot rolls back, facing ``th``)."""

    def __init__(self, x: float, y: float, th: float, dist: float, lim: ProfileLimits, v0: float = 0.0) -> None:
        self.x, self.y, self.th = x, y, th
        self.c, self.s = math.cos(th), math.sin(th)
        self.v0 = v0
        if v0 != 0.0:
            self.kind = "brake"
            self.duration = 1.5 * abs(v0) / lim.max_accel_m_s2
            self.dist = 0.5 * v0 * self.duration
            self.detail = {"from_speed_m_s": v0, "distance_m": self.dist}
        else:
            self.kind = "drive"
            self.move = _Move(dist, lim.max_speed_m_s, lim.max_accel_m_s2)
            self.duration = self.move.duration
            self.dist = dist
            self.detail = {"distance_m": dist, "peak_speed_m_s": self.move.v}

    def many(self, t: np.ndarray) -> np.ndarray:
        if self.v0 != 0.0:
            d = self.duration
            u = np.clip(t / d, 0.0, 1.0)
            s = self.v0 * d * (u - u**3 + 0.5 * u**4)
            sd = self.v0 * (1.0 - _smooth(u))
        else:
            s, sd = self.move.many(t)
        z = np.zeros_like(t)
        return np.column_stack([self.x + s * self.c, self.y + s * self.s, z + self.th, sd * self.c, sd * self.s, z])

    def end(self) -> tuple[float, float]:
        return self.x + self.dist * self.c, self.y + self.dist * self.s


class PlannedTrajectory(TrajectoryBase):
    """Approach pieces (brake, turns, drive, each from rest to rest) followed by the profiled path."""

    def __init__(self, pieces: list[_Piece], path: Trajectory) -> None:
        self.pieces = pieces
        self.path = path
        self._starts = list(itertools.accumulate([0.0] + [p.duration for p in pieces]))
        self.approach_s = self._starts[-1]
        # the path's plan facts are this plan's: the approach is driven inside the same limits
        self.limits = path.limits
        self.time_scale = path.time_scale
        self.binding = path.binding
        self.duration = None if path.duration is None else self.approach_s + path.duration

    @property
    def base(self) -> Trajectory:
        return self.path.base

    def sample(self, t: float) -> RefSample:
        return RefSample(*(float(v) for v in self._many(np.array([t]))[0]))

    def _many(self, ts: np.ndarray) -> np.ndarray:
        ts = np.asarray(ts, dtype=float)
        out = np.empty((len(ts), 6))
        idx = np.searchsorted(self._starts, ts, side="right") - 1
        for i, piece in enumerate(self.pieces):
            m = idx == i if i > 0 else idx <= 0
            if m.any():
                out[m] = piece.many(ts[m] - self._starts[i])
        m = idx >= len(self.pieces)
        if m.any():
            out[m] = self.path.sample_many(ts[m] - self.approach_s)
        return out


def approach_pieces(start: StartPose, p1: tuple[float, float], th1: float, lim: ProfileLimits) -> list[_Piece]:
    """Brake (if moving), turn toward p1, drive to it, turn onto th1; small pieces left out."""
    pieces: list[_Piece] = []
    x, y, th = start.x, start.y, start.theta
    if abs(start.v) > START_TOL_SPEED:
        brake = _Drive(x, y, th, 0.0, lim, v0=start.v)
        pieces.append(brake)
        x, y = brake.end()
    dx, dy = p1[0] - x, p1[1] - y
    dist = math.hypot(dx, dy)
    if dist >= _MIN_DRIVE_M:
        heading = math.atan2(dy, dx)
        turn = math.remainder(heading - th, 2.0 * math.pi)
        if abs(turn) >= _MIN_TURN_RAD:
            pieces.append(_Turn(x, y, th, turn, lim))
        th = heading
        pieces.append(_Drive(x, y, th, dist, lim))
        x, y = p1
    last = math.remainder(th1 - th, 2.0 * math.pi)
    if abs(last) >= _MIN_TURN_RAD:
        pieces.append(_Turn(x, y, th, last, lim))
    return pieces


def plan_path(
    spec: _PathSpec,
    start: StartPose | None = None,
    limits: ProfileLimits | None = None,
    *,
    nominal: Trajectory | None = None,
) -> Trajectory:
    """The trajectory to drive for a path spec (see :func:`p3dx_rt.trajectories.plan`)."""
    base = nominal if nominal is not None else spec.nominal()
    if spec.profile == "none":
        return base
    lim = spec.profile_limits(limits or ProfileLimits())
    path: Trajectory = ProfiledTrajectory(base, lim)
    if path.time_scale < 1.0 and base.duration is not None:
        path = ScaledPath(base, lim)  # slowed only where the nominal timing asks for more than the limits
    return with_approach(path, start, lim)


def with_approach(path: Trajectory, start: StartPose | None, lim: ProfileLimits) -> Trajectory:
    """``path`` preceded by the approach from ``start`` (the path itself when the robot is on its start)."""
    if start is None:
        return path
    if not all(math.isfinite(v) for v in start):
        raise ValueError(f"the start pose must be finite numbers (x, y, theta, v), got {tuple(start)!r}")
    r0 = path.base.sample(0.0)
    off = math.hypot(start.x - r0.x, start.y - r0.y)
    dth = abs(math.remainder(start.theta - r0.theta, 2 * math.pi))
    if off <= START_TOL_M and dth <= START_TOL_RAD and abs(start.v) <= START_TOL_SPEED:
        return path
    pieces = approach_pieces(start, (r0.x, r0.y), r0.theta, lim)
    return PlannedTrajectory(pieces, path) if pieces else path


def segments(traj: Trajectory) -> list[Segment]:
    """The pieces of a built trajectory in order (an unplanned one is a single "path" segment)."""
    out: list[Segment] = []
    t = 0.0
    path = traj
    if isinstance(traj, PlannedTrajectory):
        for p in traj.pieces:
            out.append(Segment(p.kind, t, p.duration, dict(p.detail)))
            t += p.duration
        path = traj.path
    # a profiled path says how much slower than nominal it runs; a nominal one has nothing to say
    detail = {"time_scale": float(path.time_scale)} if path.limits is not None else {}
    out.append(Segment("path", t, path.duration, detail))
    return out


def rotate_drive_rotate_s(start: StartPose, traj: Trajectory, lim: ProfileLimits) -> float:
    """Time of the plain turn-drive-turn approach from ``start`` to the start of ``traj``'s path."""
    r0 = traj.base.sample(0.0)
    return sum(p.duration for p in approach_pieces(start, (r0.x, r0.y), r0.theta, lim))
