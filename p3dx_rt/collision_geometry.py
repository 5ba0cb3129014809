"""Sonar ring and body geometry of the collision guard: what one echo means in the body frame.

Pure functions of (sonar pose, range, cone half-angle, corridor): the worst point of an echo's arc
inside the corridor the body sweeps (`free_distance`), its gap to the circle the corners sweep in
a rotation (`rotate_gap`), and the stopping curve (`stop_speed`). `p3dx_rt.collision` holds the
readings and the rule that turns these into speed caps.
"""

from __future__ import annotations

import math
from typing import Protocol

from p3dx_rt.params import P3DX_SONARS_MM_DEG


class BodyConfig(Protocol):
    """The parts of `CollisionConfig` the geometry needs."""

    @property
    def beam_half_angle_deg(self) -> float: ...
    @property
    def half_width_m(self) -> float: ...
    @property
    def side_clearance_m(self) -> float: ...
    @property
    def front_extent_m(self) -> float: ...
    @property
    def rear_extent_m(self) -> float: ...
    @property
    def max_range_m(self) -> float: ...


#: P3-DX sonar ring in base_link (x m forward, y m left, heading rad), sonar numbers 0..15.
#: Numbers from the P3-DX parameter table (shared/arcos-protocol.md section 9), in mm and degrees.
_RING_MM_DEG: tuple[tuple[float, float, float], ...] = P3DX_SONARS_MM_DEG
P3DX_SONAR_RING: tuple[tuple[float, float, float], ...] = tuple(
    (x / 1000.0, y / 1000.0, math.radians(h)) for x, y, h in _RING_MM_DEG
)

_INF = math.inf
#: |v| below this (m/s) is a rotation in place.
_ROTATE_IN_PLACE_M_S = 1e-3
#: Readings below this (m) mean "something at the transducer": the direction is blocked outright.
_MIN_VALID_RANGE_M = 0.02
#: Arc samples when neighbouring cones carve free space out of a reading's arc.
_ARC_SAMPLES = 13
#: Entries of the per-(sonar, range) cache of free distances before it starts over.
_MEMO_SIZE = 4096
#: A point counts as seen empty by a neighbour only this much inside its range (m).
_CARVE_TOL_M = 0.02


class _Geometry:
    """Precomputed per-sonar constants in the forward and the mirrored (backward) frame."""

    def __init__(self, cfg: BodyConfig, ring: tuple[tuple[float, float, float], ...]) -> None:
        self.ring = ring
        self.n = len(ring)
        self.b = math.radians(cfg.beam_half_angle_deg)
        self.W = cfg.half_width_m + cfg.side_clearance_m
        self.F = cfg.front_extent_m
        self.R = cfg.rear_extent_m
        self.r_sweep = max(math.hypot(self.F, cfg.half_width_m), math.hypot(self.R, cfg.half_width_m))
        self.max_range = cfg.max_range_m
        # (sx, sy, heading) in the frame whose +x is the direction of travel
        self.fwd = ring
        self.rev = tuple((-x, y, _wrap(math.pi - h)) for x, y, h in ring)
        self.neighbours = tuple(
            tuple(j for j in range(self.n) if j != i and abs(_wrap(ring[i][2] - ring[j][2])) < 2 * self.b)
            for i in range(self.n)
        )
        self.front_set = tuple(i for i in range(self.n) if self._sees_corridor(self.fwd[i], self.F))
        self.rear_set = tuple(i for i in range(self.n) if self._sees_corridor(self.rev[i], self.R))

    def _sees_corridor(self, pose: tuple[float, float, float], face: float) -> bool:
        """Whether any part of this sonar's cone (any range) lies in the corridor ahead of `face`."""
        return any(
            _free_distance(pose, r, self.b, self.W, face) < _INF
            for r in (0.03 * k for k in range(1, int(self.max_range / 0.03) + 1))
        )


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def _free_distance(pose: tuple[float, float, float], r: float, b: float, W: float, face: float) -> float:
    """Worst-case distance from the body face to the echo on the arc, inside the corridor; inf if none.

    The arc is {s + r u(a) : |a - h| <= b}; the corridor is |y| <= W, x >= face (the frame's +x is
    the direction of travel). Only angles |a| < 90 deg can reach x >= face, and on those x = sx +
    r cos a falls with |a|, so the minimum is at the feasible end farthest from the axis.
    """
    sx, sy, h = pose
    if abs(h) - b >= math.pi / 2:
        return _INF
    if r < _MIN_VALID_RANGE_M:
        # something at the transducer: blocking if the sonar looks into the corridor at all
        return 0.0 if abs(sy) <= W else _INF
    lo_s, hi_s = (-W - sy) / r, (W - sy) / r
    if lo_s > 1.0 or hi_s < -1.0:
        return _INF
    c0 = (face - sx) / r
    if c0 > 1.0:
        return _INF
    a_reach = math.acos(c0) if c0 > -1.0 else math.pi
    lo = max(h - b, math.asin(max(-1.0, lo_s)), -a_reach)
    hi = min(h + b, math.asin(min(1.0, hi_s)), a_reach)
    if lo > hi:
        return _INF
    return max(0.0, sx + r * math.cos(max(abs(lo), abs(hi))) - face)


def _rotate_gap(pose: tuple[float, float, float], r: float, b: float, r_sweep: float) -> float:
    """Distance from the nearest point of the echo arc to the circle the body's corners sweep."""
    sx, sy, h = pose
    ds = math.hypot(sx, sy)
    phi = math.atan2(sy, sx)
    if abs(_wrap(h - phi - math.pi)) <= b:
        worst = math.pi  # the cone looks back across the centre
    else:  # otherwise |a - phi| is largest at an end of the arc
        worst = max(abs(_wrap(h - b - phi)), abs(_wrap(h + b - phi)))
    d2 = ds * ds + r * r + 2.0 * r * ds * math.cos(worst)
    return math.sqrt(max(0.0, d2)) - r_sweep


def _stop_speed(s: float, decel: float, t_react: float) -> float:
    """Largest v with v t_react + v^2 / (2 decel) <= s."""
    if s <= 0.0:
        return 0.0
    at = decel * t_react
    return math.sqrt(at * at + 2.0 * decel * s) - at
