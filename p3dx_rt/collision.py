"""Sonar collision guard: limits forward / backward speed so the robot can stop before an obstacle.

A guard, not a planner: it only lowers the magnitude of a command (keeping its curvature), never
changes its direction and never steers around anything. Pure: time, pose and readings are passed
in; no I/O. The service feeds every SIP's pose to `CollisionGuard.observe_pose` before its tick and
the SIP's new sonar readings to `observe_readings` once the tick's command is written (then
re-checks that command: `SafetySupervisor.regate`); every velocity passes through
`CollisionGuard.limit` (inside `SafetySupervisor.gate`, before the acceleration limiter).

The rule, per direction of travel (forward uses the front of the body, backward the rear):

- Each reading is a cone: "nothing nearer than r within +-beam_half_angle of the sonar's axis", so
  the obstacle may sit anywhere on that arc. The guard assumes the worst point of the arc that lies
  inside the corridor the body sweeps when driving straight, widened by `side_clearance_m` on each
  side, and ahead of the body's face; its distance from the face is the reading's *free distance*.
  Keeping that `clearance_m` or more keeps every echo at least min(clearance_m, side_clearance_m)
  from the body, whatever the angle of the wall (a wall at 30 deg is met by a front corner).
- Readings are aged: the odometry travel since the reading (plus the last reported speed times the
  time since the last SIP) is subtracted; a reading older than `max_age_s`, or taken before the
  robot turned more than `max_turn_deg`, is *unknown*.
- The speed cap is the largest v that stops (reaction time `reaction_s` + one control period at v,
  then `decel_m_s2`) before `clearance_m`; inside `slow_zone_m` beyond the clearance it is at most
  `slow_speed_m_s`; with any sonar of that direction unknown (stale, not yet read, sonar off) it is
  at most `unknown_speed_m_s` (a crawl).
- Rotation in place (|v| tiny) is allowed unless a reading puts an obstacle within
  `rotate_clearance_m` of the circle the body's corners sweep.
- A lost echo is not free space: a reading farther than a sonar's near echo seen within `hold_s`
  does not replace it unless the robot's motion took that echo's arc out of the sonar's cone
  (`_holds`); a kept echo still counts, aged by odometry, until its hold ends.

Size: the per-sonar reading store, the hold, the carving by neighbours and the rule that reads them
are one piece over the same arrays; the body and ring geometry is in `collision_geometry`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = [
    "CollisionConfig",
    "CollisionGuard",
    "GuardState",
    "P3DX_SONAR_RING",
    "describe_bumpers",
    "Reason",
]

from p3dx_rt.collision_geometry import (
    _ARC_SAMPLES,
    _CARVE_TOL_M,
    _INF,
    _MEMO_SIZE,
    _MIN_VALID_RANGE_M,
    _ROTATE_IN_PLACE_M_S,
    P3DX_SONAR_RING,
    _free_distance,
    _Geometry,
    _rotate_gap,
    _wrap,
)

#: Points each side of an echo's axis when asking whether the body's motion took it out of view.
_HOLD_SAMPLES = 3
#: The part of the held arc (a fraction of the half-angle each side of the axis) that must stay in view.


#: A held echo's point counts as still in the cone this far (rad) outside the nominal half-angle.
_HOLD_ANGLE_TOL = math.radians(2.0)
#: A reading farther than what a held echo predicts by more than max(this, fraction x range) is lost.
_HOLD_TOL_M = 0.1
_HOLD_TOL_FRACTION = 0.1


class Reason:
    """Why a direction is limited (the `reason` strings in status and telemetry)."""

    CLEAR = "clear"
    DISABLED = "disabled"
    OBSTACLE = "obstacle"  # the stopping-distance curve is below the configured maximum
    SLOW_ZONE = "slow_zone"
    UNKNOWN = "unknown"  # a sonar of this direction is stale or never read
    SONAR_OFF = "sonar_off"
    OFF = "guard_off"  # this direction's guard is switched off in the config


class CollisionConfig(BaseModel):
    """`[safety.collision]`: the sonar collision guard. Distances in m, speeds in m/s."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(True, description="false for a robot without sonar (the guard then passes everything)")
    front: bool = Field(True, description="guard forward motion with the front sonars")
    rear: bool = Field(True, description="guard backward motion with the rear sonars")
    clearance_m: float = Field(0.25, gt=0, le=2.0, description="stop this far from an obstacle (body to obstacle)")
    decel_m_s2: float = Field(
        0.3, gt=0, le=5.0, description="deceleration the robot is assumed to brake with (<= the firmware's TransDecel)"
    )
    reaction_s: float = Field(
        0.15, ge=0, le=2.0, description="delay from sonar echo to the robot braking, beyond one control period"
    )
    slow_zone_m: float = Field(
        0.5, ge=0, le=5.0, description="beyond the clearance: at most slow_speed_m_s inside this"
    )
    slow_speed_m_s: float = Field(0.25, gt=0, le=2.0)
    unknown_speed_m_s: float = Field(
        0.08, ge=0, le=0.5, description="cap (a crawl) when the sonar of the direction of travel is off or stale"
    )
    max_age_s: float = Field(0.6, gt=0, le=5.0, description="a reading older than this is unknown")
    max_turn_deg: float = Field(
        15.0, gt=0, le=90.0, description="a reading taken before the robot turned more is unknown"
    )
    beam_half_angle_deg: float = Field(15.0, ge=0, le=45.0, description="sonar cone half-width assumed")
    max_range_m: float = Field(5.0, gt=0.2, le=10.0, description="readings at or above this mean 'nothing in range'")
    hold_s: float = Field(
        2.0,
        ge=0,
        le=10.0,
        description="a near echo seen this recently is not erased by a farther or lost reading of the same sonar "
        "unless the robot's own motion took it out of that sonar's cone (0 = no hold)",
    )
    side_clearance_m: float = Field(
        0.1,
        ge=0,
        le=1.0,
        description="an obstacle ahead and less than this beside the body's path is kept clearance_m ahead",
    )
    rotate_clearance_m: float = Field(
        0.08, ge=0, le=1.0, description="rotation in place refused if an obstacle is this close to the swept circle"
    )
    front_extent_m: float = Field(0.177, gt=0, le=1.0, description="rotation centre to front of the body")
    rear_extent_m: float = Field(0.268, gt=0, le=1.0, description="rotation centre to rear of the body")
    half_width_m: float = Field(0.1965, gt=0, le=1.0, description="half the body width")

    @model_validator(mode="after")
    def _check(self) -> CollisionConfig:
        if self.unknown_speed_m_s > self.slow_speed_m_s:
            raise ValueError("unknown_speed_m_s must not exceed slow_speed_m_s (blind must be slower than near)")
        if self.clearance_m + self.slow_zone_m >= self.max_range_m:
            raise ValueError("clearance_m + slow_zone_m must be below max_range_m (the sonar could never clear it)")
        return self


def describe_bumpers(mask: int) -> str:
    """`(front << 8) | rear` segment masks as an operator reads them: 'front 1,2 (mask 0x0600)'."""
    front, rear = (mask >> 8) & 0xFF, mask & 0xFF
    parts = []
    for name, m in (("front", front), ("rear", rear)):
        if m:
            parts.append(
                f"{name} segment{'s' if m & (m - 1) else ''} " + ",".join(str(k) for k in range(8) if m >> k & 1)
            )
    return (" + ".join(parts) or "none") + f" (mask 0x{mask & 0xFFFF:04x})"


@dataclass(slots=True)
class DirectionState:
    """One direction's verdict at the last `limit` call."""

    limit_m_s: float
    free_m: float  # free distance from the body's face (inf = nothing seen), after ageing
    reason: str
    sonar: int | None  # the sonar that set free_m / made it unknown
    unknown: tuple[int, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return {
            "limit_m_s": self.limit_m_s,
            "free_m": None if math.isinf(self.free_m) else self.free_m,
            "reason": self.reason,
            "sonar": self.sonar,
            "unknown": list(self.unknown),
        }


@dataclass(slots=True)
class GuardState:
    """What the guard decided at the last `limit` call (status, telemetry, dashboard)."""

    t: float
    front: DirectionState
    rear: DirectionState
    rotate_ok: bool
    rotate_gap_m: float
    rotate_sonar: int | None
    limited: bool  # the last command was lowered
    nearest_m: float  # smallest fresh range reading (from the transducer)
    nearest_sonar: int | None
    nearest_xy: tuple[float, float] | None  # that echo's centre point in base_link


class CollisionGuard:
    """Holds the latest reading of each sonar and turns them into per-direction speed caps.

    `period_s` is the control period: a command stays on the wire up to that long, so it is part of
    the reaction time. `max_speed_m_s` is the service's own speed limit (a direction with nothing in
    range is capped there, and reports "clear").
    """

    def __init__(
        self,
        config: CollisionConfig | None = None,
        *,
        period_s: float = 0.1,
        max_speed_m_s: float = 0.75,
        ring: tuple[tuple[float, float, float], ...] = P3DX_SONAR_RING,
    ) -> None:
        self.config = cfg = config or CollisionConfig()
        if not (math.isfinite(period_s) and period_s >= 0) or not (math.isfinite(max_speed_m_s) and max_speed_m_s > 0):
            raise ValueError("period_s must be >= 0 and max_speed_m_s > 0")
        self.period_s = period_s
        self.max_speed = max_speed_m_s
        self.geo = g = _Geometry(cfg, ring)
        n = g.n
        self.t_react = cfg.reaction_s + period_s
        self._max_turn = math.radians(cfg.max_turn_deg)
        # beyond this free distance an echo cannot lower a cap before it is read again or goes stale
        # (stopping distance from top speed, the slow zone, plus the travel toward it while it ages),
        # so carving it (which only ever raises a free distance) cannot change a command
        v = max_speed_m_s
        d_stop = v * self.t_react + v * v / (2.0 * cfg.decel_m_s2)
        self._memo: dict[tuple[int, float], tuple[float, float, float]] = {}
        self._carve_horizon = cfg.clearance_m + max(cfg.slow_zone_m, d_stop) + v * cfg.max_age_s + 0.05
        # per-sonar latest reading: time, odometry pose at that SIP, derived free distances
        self._t = [-_INF] * n
        self._px = [0.0] * n
        self._py = [0.0] * n
        self._pth = [0.0] * n
        self._pc = [1.0] * n
        self._ps = [0.0] * n
        self._range = [_INF] * n
        self._fwd = [_INF] * n
        self._rev = [_INF] * n
        self._gap = [_INF] * n
        self._near = [False] * n  # the stored reading is an echo (below max range), which a hold may keep
        self._lost_t = [-_INF] * n  # when this sonar last lost an echo (a reading the hold refused)
        self._wx = [0.0] * n  # each reading's cone apex and heading in the odometry frame
        self._wy = [0.0] * n
        self._wh = [0.0] * n
        # latest odometry (last SIP)
        self._sip_t: float | None = None
        self._pose_ok = False  # the last SIP's pose was usable (its readings may be placed at it)
        self._x = self._y = self._th = 0.0
        self._v = 0.0
        self.sonar_on = True
        self.ignored_readings = 0
        self.held_readings = 0  # farther / lost readings that did not erase a recent near echo
        self.readings = 0
        self.limited_commands = 0
        self.blocked_rotations = 0
        self._state: GuardState | None = None
        self._pending: tuple[float, bool] | None = None  # (time, limited) of the last `limit`

    # ------------------------------------------------------------------ input
    def observe(
        self,
        t: float,
        x: float,
        y: float,
        theta: float,
        v: float,
        readings: Iterable[tuple[int, float]],
        *,
        sonar_on: bool = True,
    ) -> None:
        """Feed one SIP: its time and odometry pose, and the sonar readings new in it ((number, m))."""
        if self.observe_pose(t, x, y, theta, v, sonar_on=sonar_on):
            self.observe_readings(readings)

    def observe_pose(self, t: float, x: float, y: float, theta: float, v: float, *, sonar_on: bool = True) -> bool:
        """The first half of `observe`: the SIP's time, pose and speed, which age every reading.

        Cheap, so that the service can run it before the tick and leave `observe_readings` (the
        expensive part) until the command is on the wire. True when readings may follow (a usable
        pose and the sonar on).
        """
        self._pose_ok = all(map(math.isfinite, (t, x, y, theta, v)))
        if not self._pose_ok:
            return False  # a broken SIP teaches nothing (nor do its readings); the old ones age out
        self._sip_t, self._x, self._y, self._th, self._v = t, x, y, theta, v
        self.sonar_on = bool(sonar_on)
        return self.sonar_on

    def observe_readings(self, readings: Iterable[tuple[int, float]]) -> None:
        """The second half of `observe`: the SIP's new readings, placed at the pose `observe_pose` got."""
        t = self._sip_t
        if t is None or not self.sonar_on or not self._pose_ok:
            return
        x, y, theta = self._x, self._y, self._th
        g = self.geo
        b, W, F, R, rs = g.b, g.W, g.F, g.R, g.r_sweep
        horizon = self._carve_horizon
        hold = self.config.hold_s
        c, s = math.cos(theta), math.sin(theta)
        fresh: dict[int, None] = {}
        held: dict[int, None] = {}
        for item in readings:
            try:
                i, r = int(item[0]), float(item[1])
            except (TypeError, ValueError, IndexError):
                self.ignored_readings += 1
                continue
            if not 0 <= i < g.n or not (r >= 0.0 and math.isfinite(r)):
                self.ignored_readings += 1
                continue
            r = min(r, g.max_range)
            self.readings += 1
            if self._near[i] and t - self._t[i] < hold and r > self._range[i] and self._holds(i, r, x, y, theta):
                self.held_readings += 1
                self._lost_t[i] = t
                held[i] = None
                continue
            self._near[i] = r < g.max_range
            self._t[i], self._px[i], self._py[i], self._pth[i], self._pc[i], self._ps[i] = t, x, y, theta, c, s
            self._range[i] = r
            sx, sy, h = g.ring[i]
            self._wx[i], self._wy[i], self._wh[i] = x + sx * c - sy * s, y + sx * s + sy * c, theta + h
            fresh[i] = None
        # each sonar once, however many times a (hostile) SIP repeats it; after storing the whole
        # SIP, so that its neighbours count for each other
        memo = self._memo
        for i in fresh:
            r = self._range[i]
            # what one echo means in the body frame depends only on (sonar, range): ranges come from
            # the wire in whole units, so a steady scene repeats them
            got = memo.get((i, r))
            if got is None:
                if len(memo) >= _MEMO_SIZE:
                    memo.clear()
                got = memo[(i, r)] = (
                    _free_distance(g.fwd[i], r, b, W, F),
                    _free_distance(g.rev[i], r, b, W, R),
                    _rotate_gap(g.ring[i], r, b, rs) if r >= _MIN_VALID_RANGE_M else -_INF,
                )
            fwd, rev, self._gap[i] = got
            if (fwd < horizon or rev < horizon) and r >= _MIN_VALID_RANGE_M:
                fwd, rev = self._carve(i, fwd, rev)
            self._fwd[i], self._rev[i] = fwd, rev
        # a kept echo is carved again by its neighbours' newer readings (never made nearer): what they
        # see empty now, it cannot be in (a door jamb the robot is passing)
        for i in held:
            if i in fresh or self._range[i] < _MIN_VALID_RANGE_M:
                continue
            r = self._range[i]
            fwd0 = _free_distance(g.fwd[i], r, b, W, F)
            rev0 = _free_distance(g.rev[i], r, b, W, R)
            if fwd0 < horizon or rev0 < horizon:
                fwd, rev = self._carve(i, fwd0, rev0, t)
                self._fwd[i], self._rev[i] = max(self._fwd[i], fwd), max(self._rev[i], rev)

    def _carve(self, i: int, fwd: float, rev: float, t_ref: float | None = None) -> tuple[float, float]:
        """Re-do the worst case on the arc without the parts a neighbouring cone saw to be empty.

        Neighbouring cones overlap by ~10 deg: where cone j (read within max_age_s, placed by
        odometry) has nothing nearer than its range, the echo of cone i cannot be. The arc is
        sampled (plus the corridor-edge angles); the result is lowered by the sampling error.
        """
        g, cfg = self.geo, self.config
        r = self._range[i]
        sx, sy, h = g.ring[i]
        b, W = g.b, g.W
        angles = [h - b + 2 * b * k / (_ARC_SAMPLES - 1) for k in range(_ARC_SAMPLES)]
        for edge in (-W, W):  # where the arc crosses the corridor's edges
            q = (edge - sy) / r
            if -1.0 < q < 1.0:
                for a in (math.asin(q), math.pi - math.asin(q)):
                    a = h + _wrap(a - h)
                    if abs(a - h) <= b:
                        angles.append(a)
        t0 = self._t[i] if t_ref is None else t_ref
        nbrs = [j for j in g.neighbours[i] if abs(t0 - self._t[j]) <= cfg.max_age_s]
        wx0, wy0, c0, s0 = self._px[i], self._py[i], self._pc[i], self._ps[i]
        slack = r * (b / (_ARC_SAMPLES - 1)) + 1e-3  # half a sample step of arc length
        best_f = best_r = _INF
        for a in angles:
            px, py = sx + r * math.cos(a), sy + r * math.sin(a)
            if abs(py) > W:
                continue
            if nbrs:
                qx, qy = wx0 + px * c0 - py * s0, wy0 + px * s0 + py * c0
                seen_empty = False
                for j in nbrs:
                    dx, dy = qx - self._wx[j], qy - self._wy[j]
                    if (
                        math.hypot(dx, dy) < self._range[j] - _CARVE_TOL_M
                        and abs(_wrap(math.atan2(dy, dx) - self._wh[j])) <= b
                    ):
                        seen_empty = True
                        break
                if seen_empty:
                    continue
            if px >= g.F - slack:
                best_f = min(best_f, px - g.F)
            if -px >= g.R - slack:
                best_r = min(best_r, -px - g.R)
        best_f = max(0.0, best_f - slack) if best_f < _INF else _INF
        best_r = max(0.0, best_r - slack) if best_r < _INF else _INF
        # never less cautious than a sample can justify, never more than the plain worst case needs
        return (max(fwd, best_f) if fwd < _INF else _INF), (max(rev, best_r) if rev < _INF else _INF)

    def _holds(self, i: int, r: float, x: float, y: float, theta: float) -> bool:
        """Whether reading `r` of sonar `i` at pose (x, y, theta) leaves its stored near echo standing.

        The stored echo lies somewhere on its arc, fixed in the odometry frame. If the robot's motion
        took every point of that arc out of the sonar's cone now (turned away, drove past), a farther
        reading is what the sonar should see, and it replaces the echo. Otherwise the echo may still
        be there: a reading farther than the farthest of its points the cone still covers (plus the
        tolerance) is a lost echo, not free space.
        """
        g = self.geo
        b = g.b
        if abs(_wrap(theta - self._pth[i])) > self._max_turn:
            return False
        sx, sy, h = g.ring[i]
        c, s = math.cos(theta), math.sin(theta)
        ax, ay, ah = x + sx * c - sy * s, y + sx * s + sy * c, theta + h
        r0, wx, wy, wh = self._range[i], self._wx[i], self._wy[i], self._wh[i]
        far = -1.0
        for k in range(-_HOLD_SAMPLES, _HOLD_SAMPLES + 1):
            a = wh + b * k / _HOLD_SAMPLES
            dx, dy = wx + r0 * math.cos(a) - ax, wy + r0 * math.sin(a) - ay
            d = math.hypot(dx, dy)
            if d < g.max_range and abs(_wrap(math.atan2(dy, dx) - ah)) <= b + _HOLD_ANGLE_TOL:
                far = max(far, d)
        return far >= 0.0 and r > far + max(_HOLD_TOL_M, _HOLD_TOL_FRACTION * far)

    def forget(self) -> None:
        """Drop every reading (link lost / reconnect): everything is unknown until read again."""
        n = self.geo.n
        self._t = [-_INF] * n
        self._near = [False] * n
        self._lost_t = [-_INF] * n
        self._sip_t = None

    # ------------------------------------------------------------------ the rule
    def _direction(self, now: float, which: int) -> DirectionState:
        cfg, g = self.config, self.geo
        enabled = cfg.front if which > 0 else cfg.rear
        if not enabled:
            return DirectionState(self.max_speed, _INF, Reason.OFF, None)
        idx = g.front_set if which > 0 else g.rear_set
        dist = self._fwd if which > 0 else self._rev
        if not self.sonar_on or self._sip_t is None:
            return DirectionState(
                min(self.max_speed, cfg.unknown_speed_m_s),
                _INF,
                Reason.SONAR_OFF if not self.sonar_on else Reason.UNKNOWN,
                None,
                idx,
            )
        x, y, th = self._x, self._y, self._th
        # travel toward the obstacles since the last SIP (speed reported then, signed per direction)
        extra = max(0.0, which * self._v) * max(0.0, now - self._sip_t)
        max_age, max_turn, hold = cfg.max_age_s, self._max_turn, cfg.hold_s
        free = _INF
        who: int | None = None
        unknown: list[int] = []
        for i in idx:
            turn = th - self._pth[i]
            if abs(math.atan2(math.sin(turn), math.cos(turn))) > max_turn:  # `_wrap`, inline: per SIP x sonars
                unknown.append(i)
                continue
            age = now - self._t[i]
            if self._near[i] and max_age < age <= hold and self._lost_t[i] >= self._t[i]:
                pass  # an echo the hold kept (its sonar lost it since) counts, placed by odometry, until the hold ends
            elif age > max_age:
                unknown.append(i)
                continue
            d = dist[i]
            if d == _INF:
                continue
            d -= which * ((x - self._px[i]) * self._pc[i] + (y - self._py[i]) * self._ps[i]) + extra
            if d < free:
                free, who = d, i
        lim = self.max_speed
        reason = Reason.CLEAR
        if free < _INF:
            s = free - cfg.clearance_m
            if s <= 0.0:  # `_stop_speed(s, decel, t_react)`, written out: once per tick
                v_stop = 0.0
            else:
                decel = cfg.decel_m_s2
                at = decel * self.t_react
                v_stop = math.sqrt(at * at + 2.0 * decel * s) - at
            if v_stop < lim:
                lim, reason = v_stop, Reason.OBSTACLE
            if s < cfg.slow_zone_m and cfg.slow_speed_m_s < lim:
                lim, reason = cfg.slow_speed_m_s, Reason.SLOW_ZONE
        if unknown and cfg.unknown_speed_m_s < lim:
            lim, reason = cfg.unknown_speed_m_s, Reason.UNKNOWN
            if who is None:
                who = unknown[0]
        return DirectionState(lim, free, reason, who, tuple(unknown))

    def _rotation_gap(self, now: float) -> float:
        """The smallest gap between a fresh echo and the circle the corners sweep (m)."""
        gap = _INF
        if self.sonar_on and self._sip_t is not None:
            x, y, th, max_age, max_turn = self._x, self._y, self._th, self.config.max_age_s, self._max_turn
            for i in range(self.geo.n):
                if now - self._t[i] > max_age or abs(_wrap(th - self._pth[i])) > max_turn:
                    continue
                gap = min(gap, self._gap[i] - math.hypot(x - self._px[i], y - self._py[i]))
        return gap

    def evaluate(self, now: float) -> GuardState:
        """The caps at `now` (also stored as `state`)."""
        front = self._direction(now, +1)
        rear = self._direction(now, -1)
        gap, gap_sonar = _INF, None
        near, near_sonar = _INF, None
        if self.sonar_on and self._sip_t is not None:
            x, y, th, max_age, max_turn = self._x, self._y, self._th, self.config.max_age_s, self._max_turn
            for i in range(self.geo.n):
                if now - self._t[i] > max_age or abs(_wrap(th - self._pth[i])) > max_turn:
                    continue
                gi = self._gap[i] - math.hypot(x - self._px[i], y - self._py[i])
                if gi < gap:
                    gap, gap_sonar = gi, i
                if self._range[i] < near:
                    near, near_sonar = self._range[i], i
        xy = None
        if near_sonar is not None:
            sx, sy, h = self.geo.ring[near_sonar]
            xy = (sx + near * math.cos(h), sy + near * math.sin(h))
        rotate_ok = gap >= self.config.rotate_clearance_m
        st = GuardState(now, front, rear, rotate_ok, gap, gap_sonar, False, near, near_sonar, xy)
        self._state = st
        self._pending = None
        return st

    @property
    def state(self) -> GuardState | None:
        """The caps at the last `limit` (or `evaluate`), built when asked for: `limit` itself only
        works out the one direction the command needs."""
        pending = self._pending
        if pending is not None:
            st = self.evaluate(pending[0])
            st.limited = pending[1]
        return self._state

    def limit(self, now: float, v: float, omega: float) -> tuple[float, float]:
        """The command lowered to what the guard allows at `now`. Never raises, never reverses."""
        if not self.config.enabled:
            return v, omega
        if not (math.isfinite(v) and math.isfinite(omega)):
            return 0.0, 0.0
        out_v, out_w = v, omega
        if abs(v) < _ROTATE_IN_PLACE_M_S:
            if omega != 0.0 and self._rotation_gap(now) < self.config.rotate_clearance_m:
                out_w = 0.0
                self.blocked_rotations += 1
        else:
            cap = self._direction(now, +1 if v > 0 else -1).limit_m_s
            if abs(v) > cap:
                k = cap / abs(v)
                out_v, out_w = math.copysign(cap, v), omega * k  # same curvature: slower, not steered
        limited = out_v != v or out_w != omega
        if limited:
            self.limited_commands += 1
        self._pending = (now, limited)
        return out_v, out_w

    # ------------------------------------------------------------------ reporting
    def telemetry(self) -> dict[str, Any]:
        """Compact per-tick view (finite numbers or None only)."""
        st = self.state
        if not self.config.enabled:
            return {"enabled": False}
        if st is None:
            return {"enabled": True}
        return {
            "enabled": True,
            "v_max_fwd": st.front.limit_m_s,
            "v_max_rev": st.rear.limit_m_s,
            "free_fwd_m": _fin(st.front.free_m),
            "free_rev_m": _fin(st.rear.free_m),
            "reason_fwd": st.front.reason,
            "reason_rev": st.rear.reason,
            "rotate_ok": st.rotate_ok,
            "nearest_m": _fin(st.nearest_m),
            "nearest_sonar": st.nearest_sonar,
            "limited": st.limited,
        }

    def status(self) -> dict[str, Any]:
        """Full view for the status query: config switches, both directions, rotation, counters."""
        cfg = self.config
        st = self.state
        d: dict[str, Any] = {
            "enabled": cfg.enabled,
            "front_enabled": cfg.front,
            "rear_enabled": cfg.rear,
            "clearance_m": cfg.clearance_m,
            "sonar_on": self.sonar_on,
            "readings": self.readings,
            "ignored_readings": self.ignored_readings,
            "held_readings": self.held_readings,
            "hold_s": cfg.hold_s,
            "limited_commands": self.limited_commands,
            "blocked_rotations": self.blocked_rotations,
        }
        if st is not None and cfg.enabled:
            d.update(
                {
                    "t": st.t,
                    "front": st.front.as_dict(),
                    "rear": st.rear.as_dict(),
                    "rotate": {"allowed": st.rotate_ok, "gap_m": _fin(st.rotate_gap_m), "sonar": st.rotate_sonar},
                    "nearest": None
                    if st.nearest_sonar is None
                    else {
                        "sonar": st.nearest_sonar,
                        "range_m": st.nearest_m,
                        "x_m": st.nearest_xy[0] if st.nearest_xy else None,
                        "y_m": st.nearest_xy[1] if st.nearest_xy else None,
                    },
                    "limited": st.limited,
                }
            )
        return d


def _fin(v: float) -> float | None:
    return v if math.isfinite(v) else None
