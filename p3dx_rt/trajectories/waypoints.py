"""Waypoint paths: a chord-length natural cubic spline through the points, driven by arc length."""

from __future__ import annotations

import bisect
import math
from itertools import pairwise
from typing import Any, Literal

import numpy as np
from pydantic import Field, field_validator

from ..reference import RefSample, TrajectoryBase
from .base import MAX_SPEED_M_S, Coord, ProfileLimits
from .pathspec import _PathSpec

# 5-point Gauss-Legendre nodes/weights on [0, 1]
_GL_X = [0.5 + 0.5 * v for v in (-0.9061798459386640, -0.5384693101056831, 0.0, 0.5384693101056831, 0.9061798459386640)]
_GL_W = [
    0.5 * v
    for v in (0.2369268850561891, 0.4786286704993665, 0.5688888888888889, 0.4786286704993665, 0.2369268850561891)
]
_TABLE_PER_SEG = 32


class Waypoints(_PathSpec):
    """Smooth path through the given points, driven at ``speed`` (cruise), from rest to rest.

    Geometry: natural cubic spline through every point, chord-length parametrised, so the
    curvature is continuous along the path (C2) and zero at both ends. Timing: arc length at
    ``speed`` (the nominal path), ramped by the profile (``accel`` caps its tangential
    acceleration; the cruise is lowered where the turn-rate limits ask for it).
    """

    type: Literal["waypoints"] = "waypoints"
    points: list[tuple[Coord, Coord]] = Field(..., min_length=2, max_length=1000)
    speed: float = Field(0.3, gt=0, le=MAX_SPEED_M_S, description="cruise speed limit, m/s")
    accel: float = Field(0.3, gt=0, le=10.0, description="tangential acceleration limit of the ramps, m/s^2")

    @field_validator("points", mode="before")
    @classmethod
    def _pairs_from_lists(cls, pts: Any) -> Any:
        """JSON has no tuples: accept ``[[x, y], ...]`` from a decoded JSON document (strict mode would not)."""
        if isinstance(pts, (list, tuple)):
            return [tuple(p) if isinstance(p, list) else p for p in pts]
        return pts

    @field_validator("points")
    @classmethod
    def _distinct(cls, pts: list[tuple[float, float]]) -> list[tuple[float, float]]:
        for i, (a, b) in enumerate(pairwise(pts)):
            if math.hypot(b[0] - a[0], b[1] - a[1]) < 1e-3:
                raise ValueError(f"points {i} and {i + 1} coincide (closer than 1 mm)")
        return pts

    def nominal(self) -> WaypointsTrajectory:
        return WaypointsTrajectory(self)

    def profile_limits(self, limits: ProfileLimits) -> ProfileLimits:
        return limits.capped(max_speed_m_s=self.speed, max_accel_m_s2=self.accel)


def _natural_spline_coefs(pts: list[tuple[float, float]]) -> list[tuple[float, ...]]:
    """Per segment (ax, bx, cx, dx, ay, by, cy, dy) in u in [0, 1] of a chord-length natural cubic spline."""
    n = len(pts)
    h = [math.hypot(pts[i + 1][0] - pts[i][0], pts[i + 1][1] - pts[i][1]) for i in range(n - 1)]
    coefs: list[list[float]] = [[] for _ in range(n - 1)]
    for k in (0, 1):
        p = [q[k] for q in pts]
        m = [0.0] * n  # second derivatives at the knots (natural: zero at both ends)
        if n > 2:
            # tridiagonal system for m[1..n-2] (Thomas algorithm)
            sub = [h[i - 1] for i in range(1, n - 1)]
            dia = [2.0 * (h[i - 1] + h[i]) for i in range(1, n - 1)]
            sup = [h[i] for i in range(1, n - 1)]
            rhs = [6.0 * ((p[i + 1] - p[i]) / h[i] - (p[i] - p[i - 1]) / h[i - 1]) for i in range(1, n - 1)]
            for i in range(1, len(dia)):
                w = sub[i] / dia[i - 1]
                dia[i] -= w * sup[i - 1]
                rhs[i] -= w * rhs[i - 1]
            sol = [0.0] * len(dia)
            sol[-1] = rhs[-1] / dia[-1]
            for i in range(len(dia) - 2, -1, -1):
                sol[i] = (rhs[i] - sup[i] * sol[i + 1]) / dia[i]
            m[1 : n - 1] = sol
        for i in range(n - 1):
            hi = h[i]
            b = (p[i + 1] - p[i]) / hi - hi * (2.0 * m[i] + m[i + 1]) / 6.0
            c = 0.5 * m[i]
            d = (m[i + 1] - m[i]) / (6.0 * hi)
            coefs[i] += [p[i], b * hi, c * hi * hi, d * hi**3]
    return [tuple(c) for c in coefs]


class WaypointsTrajectory(TrajectoryBase):
    """The nominal waypoint path: arc length at constant ``speed`` from t = 0, held at the end."""

    def __init__(self, spec: Waypoints) -> None:
        self.spec = spec
        pts = [(float(x), float(y)) for x, y in spec.points]
        self._coef = _natural_spline_coefs(pts)
        # arc-length table: (s, segment, u) at _TABLE_PER_SEG sub-pieces per segment
        self._tab_s: list[float] = [0.0]
        self._tab_seg: list[int] = []
        self._tab_u: list[float] = []
        s = 0.0
        for i in range(len(pts) - 1):
            for j in range(_TABLE_PER_SEG):
                u0, u1 = j / _TABLE_PER_SEG, (j + 1) / _TABLE_PER_SEG
                s += self._arc(i, u0, u1)
                self._tab_seg.append(i)
                self._tab_u.append(u0)
                self._tab_s.append(s)
        self.length = s
        self.speed = spec.speed
        self.duration: float | None = s / spec.speed

    # -- geometry ------------------------------------------------------------------------------
    def _deriv(self, i: int, u: float) -> tuple[float, float]:
        _, bx, cx, dx, _, by, cy, dy = self._coef[i]
        return bx + u * (2 * cx + 3 * dx * u), by + u * (2 * cy + 3 * dy * u)

    def _arc(self, i: int, u0: float, u1: float) -> float:
        h = u1 - u0
        tot = 0.0
        for xg, wg in zip(_GL_X, _GL_W, strict=True):
            dx, dy = self._deriv(i, u0 + h * xg)
            tot += wg * math.sqrt(dx * dx + dy * dy)
        return tot * h

    def _locate(self, s: float) -> tuple[int, float]:
        """(segment, u) with arc length s: table bracket, then Newton on the exact arc integral."""
        k = bisect.bisect_right(self._tab_s, s) - 1
        k = min(max(k, 0), len(self._tab_seg) - 1)
        i, u_lo, s_lo = self._tab_seg[k], self._tab_u[k], self._tab_s[k]
        ds_piece = self._tab_s[k + 1] - s_lo
        u = u_lo + (s - s_lo) / ds_piece / _TABLE_PER_SEG if ds_piece > 0 else u_lo
        for _ in range(4):
            dx, dy = self._deriv(i, u)
            sp = math.sqrt(dx * dx + dy * dy)
            err = self._arc(i, u_lo, u) - (s - s_lo)
            step = err / sp
            u -= step
            if abs(step) < 1e-14:
                break
        return i, u

    def knot_lengths(self) -> list[float]:
        """Arc length at each given point (the first is 0, the last is ``length``)."""
        return [self._tab_s[i * _TABLE_PER_SEG] for i in range(len(self._coef) + 1)]

    def sample(self, t: float) -> RefSample:
        sd = self.speed if 0.0 <= t < self.duration else 0.0  # type: ignore[operator]
        s = min(max(t, 0.0) * self.speed, self.length)
        i, u = self._locate(s)
        ax, bx, cx, dx, ay, by, cy, dy = self._coef[i]
        x = ax + u * (bx + u * (cx + u * dx))
        y = ay + u * (by + u * (cy + u * dy))
        px, py = bx + u * (2 * cx + 3 * dx * u), by + u * (2 * cy + 3 * dy * u)
        qx, qy = 2 * cx + 6 * dx * u, 2 * cy + 6 * dy * u
        n2 = px * px + py * py
        n = math.sqrt(n2)
        tx, ty = px / n, py / n
        kappa = (px * qy - py * qx) / (n2 * n)
        return RefSample(x, y, math.atan2(ty, tx), sd * tx, sd * ty, kappa * sd)

    def _many(self, ts: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`sample` (same table bracket and Newton iterations, on arrays)."""
        ts = np.asarray(ts, dtype=float)
        if not hasattr(self, "_np"):
            self._np = (np.array(self._coef), np.array(self._tab_s), np.array(self._tab_seg), np.array(self._tab_u))
        coef, tab_s, tab_seg, tab_u = self._np
        sd = np.where((ts >= 0.0) & (ts < self.duration), self.speed, 0.0)
        s = np.clip(ts * self.speed, 0.0, self.length)
        k = np.clip(np.searchsorted(tab_s, s, side="right") - 1, 0, len(tab_seg) - 1)
        seg, u_lo, s_lo = tab_seg[k], tab_u[k], tab_s[k]
        piece = tab_s[k + 1] - s_lo
        u = u_lo + np.where(piece > 0, (s - s_lo) / np.where(piece > 0, piece, 1.0), 0.0) / _TABLE_PER_SEG
        c = coef[seg]
        bx, cx, dx, by, cy, dy = c[:, 1], c[:, 2], c[:, 3], c[:, 5], c[:, 6], c[:, 7]

        def speed(uu: np.ndarray) -> np.ndarray:
            px, py = bx + uu * (2 * cx + 3 * dx * uu), by + uu * (2 * cy + 3 * dy * uu)
            return np.asarray(np.sqrt(px * px + py * py))

        for _ in range(4):
            h = u - u_lo
            arc = sum(wg * speed(u_lo + h * xg) for xg, wg in zip(_GL_X, _GL_W, strict=True)) * h
            u = u - (arc - (s - s_lo)) / speed(u)
        ax, ay = c[:, 0], c[:, 4]
        x = ax + u * (bx + u * (cx + u * dx))
        y = ay + u * (by + u * (cy + u * dy))
        px, py = bx + u * (2 * cx + 3 * dx * u), by + u * (2 * cy + 3 * dy * u)
        qx, qy = 2 * cx + 6 * dx * u, 2 * cy + 6 * dy * u
        n2 = px * px + py * py
        n = np.sqrt(n2)
        tx, ty = px / n, py / n
        kappa = (px * qy - py * qx) / (n2 * n)
        return np.column_stack([x, y, np.arctan2(ty, tx), sd * tx, sd * ty, kappa * sd])
