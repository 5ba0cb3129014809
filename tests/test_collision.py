"""The sonar collision guard (p3dx_rt.collision) on synthetic readings, with an injected clock.

Readings come from an exact cone model written here as the test's oracle: a sonar returns the
nearest point of any wall segment inside its +-15 deg cone (what a real transducer's first echo
approximates). The guard must never allow a speed from which the robot cannot stop before the
clearance, measured against the true geometry of the body and the wall.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from support.clock import VirtualClock

from p3dx_rt.collision import (
    P3DX_SONAR_RING,
    CollisionConfig,
    CollisionGuard,
    Reason,
    describe_bumpers,
)
from p3dx_rt.config import ConfigError, load_config
from p3dx_rt.safety import SafetyLimits, SafetySupervisor, SafetyTimeouts, ServiceState, StopReason

S = ServiceState
Seg = tuple[float, float, float, float]
F, R, HW = 0.177, 0.268, 0.1965


# ------------------------------------------------------------------ the oracle
def beam_range(
    pose: tuple[float, float, float], segs: list[Seg], b: float = math.radians(15), max_r: float = 5.0
) -> float:
    """Nearest point of any segment inside the cone (apex at the sonar, half-angle b), in m."""
    ox, oy, h = pose
    best = max_r

    def in_cone(px: float, py: float) -> bool:
        return (
            abs(math.atan2(math.sin(math.atan2(py - oy, px - ox) - h), math.cos(math.atan2(py - oy, px - ox) - h)))
            <= b + 1e-9
        )

    for x1, y1, x2, y2 in segs:
        cands = [(x1, y1), (x2, y2)]
        dx, dy = x2 - x1, y2 - y1
        L2 = dx * dx + dy * dy
        if L2 > 0:
            u = ((ox - x1) * dx + (oy - y1) * dy) / L2
            if 0 <= u <= 1:
                cands.append((x1 + u * dx, y1 + u * dy))
        for a in (h - b, h + b):  # where the cone's edges cross the segment
            ex, ey = math.cos(a), math.sin(a)
            den = ex * dy - ey * dx
            if abs(den) < 1e-12:
                continue
            t = ((x1 - ox) * dy - (y1 - oy) * dx) / den
            u = ((x1 - ox) * ey - (y1 - oy) * ex) / den
            if t >= 0 and 0 <= u <= 1:
                cands.append((ox + t * ex, oy + t * ey))
        for px, py in cands:
            if in_cone(px, py):
                best = min(best, math.hypot(px - ox, py - oy))
    return best


def readings(segs: list[Seg], x: float = 0.0, y: float = 0.0, th: float = 0.0) -> list[tuple[int, float]]:
    """All 16 sonars seen from the robot pose (x, y, th) in the world (walls in world m)."""
    c, s = math.cos(th), math.sin(th)
    out = []
    for i, (sx, sy, sh) in enumerate(P3DX_SONAR_RING):
        out.append((i, beam_range((x + sx * c - sy * s, y + sx * s + sy * c, th + sh), segs)))
    return out


def true_free_forward(segs: list[Seg]) -> float:
    """How far the body (rectangle -R..F x -HW..HW, base_link) can drive straight ahead before touching."""
    best = math.inf
    for x1, y1, x2, y2 in segs:
        # clip the segment to the strip |y| <= HW
        pts = []
        for ax, ay in ((x1, y1), (x2, y2)):
            if abs(ay) <= HW:
                pts.append((ax, ay))
        if y1 != y2:
            for yy in (-HW, HW):
                u = (yy - y1) / (y2 - y1)
                if 0 <= u <= 1:
                    pts.append((x1 + u * (x2 - x1), yy))
        for px, _ in pts:
            if px >= -R:
                best = min(best, max(0.0, px - F))
    return best


def _overlaps_body(segs: list[Seg]) -> bool:
    """Whether a segment enters the body rectangle (sampled finely)."""
    for x1, y1, x2, y2 in segs:
        for k in range(2001):
            u = k / 2000
            px, py = x1 + u * (x2 - x1), y1 + u * (y2 - y1)
            if -R <= px <= F and abs(py) <= HW:
                return True
    return False


def wall(distance: float, angle_deg: float, offset: float = 0.0, length: float = 6.0) -> list[Seg]:
    """A wall crossing the robot's path `distance` ahead of the front face (on the centre line
    shifted by `offset`), at `angle_deg` between the heading and the wall surface."""
    a = math.radians(angle_deg)
    cx, cy = F + distance, offset
    ux, uy = math.cos(a), math.sin(a)
    return [(cx - ux * length / 2, cy - uy * length / 2, cx + ux * length / 2, cy + uy * length / 2)]


def guard(period_s: float = 0.1, **kw) -> CollisionGuard:
    return CollisionGuard(CollisionConfig(**kw), period_s=period_s, max_speed_m_s=0.75)


def stop_distance(v: float, g: CollisionGuard) -> float:
    a = g.config.decel_m_s2
    return v * g.t_react + v * v / (2 * a)


# ------------------------------------------------------------------ geometry and the oracle itself
def test_ring_sets_front_and_rear_sonars_by_geometry() -> None:
    g = guard()
    assert g.geo.front_set == (1, 2, 3, 4, 5, 6)
    assert g.geo.rear_set == (9, 10, 11, 12, 13, 14)
    assert g.geo.r_sweep == pytest.approx(math.hypot(R, HW))


def test_oracle_returns_the_nearest_point_inside_the_cone() -> None:
    # a wall 1 m straight ahead of a sonar at the origin pointing at 30 deg: the nearest point in
    # the cone is on the 15 deg edge, not on the 30 deg axis and not the perpendicular foot
    r = beam_range((0.0, 0.0, math.radians(30)), [(1.0, -5.0, 1.0, 5.0)])
    assert r == pytest.approx(1 / math.cos(math.radians(15)))
    assert beam_range((0.0, 0.0, 0.0), [(1.0, -5.0, 1.0, 5.0)]) == pytest.approx(1.0)
    assert beam_range((0.0, 0.0, math.pi), [(1.0, -5.0, 1.0, 5.0)]) == 5.0


# ------------------------------------------------------------------ the stopping rule
@pytest.mark.parametrize("distance", [0.1, 0.25, 0.3, 0.5, 0.8, 1.2, 2.0, 3.5])
def test_wall_ahead_cap_stops_before_the_clearance(distance: float) -> None:
    g = guard(period_s=0.3)
    segs = wall(distance, 90)
    g.observe(10.0, 0, 0, 0, 0, readings(segs))
    cap = g.evaluate(10.0).front.limit_m_s
    free = true_free_forward(segs)
    assert free == pytest.approx(distance)
    if free <= g.config.clearance_m:
        assert cap == 0.0
    else:
        assert stop_distance(cap, g) <= free - g.config.clearance_m + 1e-9
    if distance >= 2.0:
        assert cap == pytest.approx(0.75)  # far away: not limited


def test_cap_is_the_stop_curve_and_the_slow_zone() -> None:
    caps = []
    for d in (0.3, 0.5, 0.7, 1.0, 1.5):
        g = guard(period_s=0.1)  # one guard per wall: a farther reading would not erase the nearer one
        g.observe(1.0, 0, 0, 0, 0, readings(wall(d, 90)))
        st = g.evaluate(1.0)
        caps.append((st.front.limit_m_s, st.front.reason))
    assert [c for c, _ in caps] == sorted(c for c, _ in caps)  # farther -> faster
    assert caps[0][0] < 0.25 and caps[0][1] == Reason.OBSTACLE
    assert caps[2] == (0.25, Reason.SLOW_ZONE)
    assert caps[-1][1] in (Reason.OBSTACLE, Reason.CLEAR) and caps[-1][0] > 0.25


@settings(max_examples=300, deadline=None)
@given(
    distance=st.floats(0.0, 3.0),
    angle=st.floats(5.0, 175.0),
    offset=st.floats(-0.6, 0.6),
    period=st.sampled_from([0.1, 0.3]),
)
def test_never_allows_a_speed_it_cannot_stop_from_any_wall(distance, angle, offset, period) -> None:
    """Property: against a straight wall at 5..175 deg to the heading, anywhere in the path."""
    g = guard(period_s=period)
    segs = wall(distance, angle, offset)
    free = true_free_forward(segs)
    assume(free > 0.0 and not _overlaps_body(segs))  # approaching, not already through the wall
    g.observe(5.0, 0, 0, 0, 0, readings(segs))
    cap = g.evaluate(5.0).front.limit_m_s
    clear = g.config.clearance_m
    assert stop_distance(cap, g) <= max(0.0, free - clear) + 1e-9, (free, cap)


def body_to_wall(shift: float, segs: list[Seg]) -> float:
    """Euclidean distance between the body moved `shift` ahead and the segments (1 mm sampling)."""
    best = math.inf
    for x1, y1, x2, y2 in segs:
        n = max(2, int(math.hypot(x2 - x1, y2 - y1) / 0.001))
        for k in range(n + 1):
            px, py = x1 + (x2 - x1) * k / n - shift, y1 + (y2 - y1) * k / n
            dx = max(-R - px, 0.0, px - F)
            dy = max(abs(py) - HW, 0.0)
            best = min(best, math.hypot(dx, dy))
    return best


@settings(max_examples=120, deadline=None)
@given(distance=st.floats(0.3, 2.0), angle=st.floats(20.0, 160.0), offset=st.floats(-0.6, 0.6))
def test_after_braking_every_wall_point_is_at_least_the_smaller_clearance_away(distance, angle, offset) -> None:
    """Euclidean, not only along the path: a wall at a shallow angle is met by a front corner."""
    g = guard(period_s=0.1)
    segs = wall(distance, angle, offset, length=3.0)
    assume(not _overlaps_body(segs) and body_to_wall(0.0, segs) > g.config.clearance_m)
    g.observe(5.0, 0, 0, 0, 0, readings(segs))
    cap = g.evaluate(5.0).front.limit_m_s
    need = min(g.config.clearance_m, g.config.side_clearance_m)
    assert body_to_wall(stop_distance(cap, g), segs) >= need - 2e-3, cap


@settings(max_examples=150, deadline=None)
@given(x=st.floats(0.25, 2.5), y=st.floats(-0.45, 0.45), size=st.floats(0.03, 0.5))
def test_never_allows_a_speed_it_cannot_stop_from_a_box(x, y, size) -> None:
    """Boxes (down to chair-leg size) in front: the cap always stops before the clearance."""
    h = size / 2
    cx = F + x + h
    segs = [
        (cx - h, y - h, cx + h, y - h),
        (cx + h, y - h, cx + h, y + h),
        (cx + h, y + h, cx - h, y + h),
        (cx - h, y + h, cx - h, y - h),
    ]
    g = guard()
    g.observe(5.0, 0, 0, 0, 0, readings(segs))
    cap = g.evaluate(5.0).front.limit_m_s
    free = true_free_forward(segs)
    assert stop_distance(cap, g) <= max(0.0, free - g.config.clearance_m) + 1e-9, (free, cap)


def test_rear_is_guarded_by_the_rear_sonars_and_can_be_switched_off() -> None:
    behind = [(-R - 0.4, -3.0, -R - 0.4, 3.0)]  # 0.4 m behind the rear face
    g = guard()
    g.observe(1.0, 0, 0, 0, 0, readings(behind))
    st = g.evaluate(1.0)
    assert st.front.limit_m_s == 0.75 and st.front.reason == Reason.CLEAR
    assert st.rear.limit_m_s < 0.25 and st.rear.sonar in g.geo.rear_set
    v, _ = g.limit(1.0, -0.5, 0.0)
    assert -0.25 < v < 0
    off = guard(rear=False)
    off.observe(1.0, 0, 0, 0, 0, readings(behind))
    assert off.limit(1.0, -0.5, 0.0) == (-0.5, 0.0)
    assert off.evaluate(1.0).rear.reason == Reason.OFF


# ------------------------------------------------------------------ fail safe
def test_no_reading_yet_stale_and_sonar_off_cap_to_a_crawl() -> None:
    g = guard()
    assert g.limit(0.0, 0.5, 0.0) == (0.08, 0.0)  # never read
    assert g.evaluate(0.0).front.reason == Reason.UNKNOWN
    g.observe(1.0, 0, 0, 0, 0, readings([]))  # all clear, fresh
    assert g.limit(1.2, 0.5, 0.0) == (0.5, 0.0)
    assert g.limit(1.59, 0.5, 0.0) == (0.5, 0.0)
    assert g.limit(1.61, 0.5, 0.0) == (0.08, 0.0)  # older than max_age_s = 0.6
    st = g.state
    assert st.front.reason == Reason.UNKNOWN and set(st.front.unknown) == set(g.geo.front_set)
    # only one front sonar refreshed: the others are still unknown -> still a crawl
    g.observe(1.7, 0, 0, 0, 0, [(3, 5.0)])
    assert g.limit(1.7, 0.5, 0.0)[0] == 0.08
    assert 3 not in g.state.front.unknown
    # sonar switched off (SONAR 0 / flags): crawl at once, even with fresh readings
    g.observe(1.8, 0, 0, 0, 0, readings([]))
    g.observe(1.9, 0, 0, 0, 0, [], sonar_on=False)
    assert g.limit(1.9, 0.5, 0.0) == (0.08, 0.0)
    assert g.state.front.reason == Reason.SONAR_OFF
    assert g.limit(1.9, -0.5, 0.0) == (-0.08, 0.0)


def test_stale_rear_does_not_slow_forward_and_vice_versa() -> None:
    g = guard()
    g.observe(1.0, 0, 0, 0, 0, [(i, 5.0) for i in range(8)])  # only the front ring reports
    assert g.limit(1.1, 0.6, 0.0) == (0.6, 0.0)
    assert g.limit(1.1, -0.6, 0.0) == (-0.08, 0.0)


def test_readings_age_with_odometry_and_a_turn_invalidates_them() -> None:
    g = guard()
    segs = wall(1.0, 90)
    g.observe(1.0, 0, 0, 0, 0, readings(segs))
    free0 = g.evaluate(1.0).front.free_m
    # the robot drove 0.3 m toward the wall since (no new readings in the SIP)
    g.observe(1.2, 0.3, 0.0, 0.0, 0.0, [])
    assert g.evaluate(1.2).front.free_m == pytest.approx(free0 - 0.3)
    # ... and is still moving at 0.4 m/s: 0.1 s after that SIP another 0.04 m
    g.observe(1.2, 0.3, 0.0, 0.0, 0.4, [])
    assert g.evaluate(1.3).front.free_m == pytest.approx(free0 - 0.34)
    # turned 20 deg since the readings: they describe another sector now
    g.observe(1.3, 0.3, 0.0, math.radians(20), 0.0, [])
    assert g.limit(1.3, 0.5, 0.0)[0] == 0.08 and g.state.front.reason == Reason.UNKNOWN


def test_forget_drops_everything() -> None:
    g = guard()
    g.observe(1.0, 0, 0, 0, 0, readings([]))
    g.forget()
    assert g.limit(1.0, 0.5, 0.0)[0] == 0.08


# ------------------------------------------------------------------ rotation and the command's shape
def test_rotation_in_place_refused_only_with_a_side_obstacle_inside_the_clearance() -> None:
    g = guard()
    g.observe(1.0, 0, 0, 0, 0, readings(wall(0.25, 90)))  # stopped at the clearance in front of a wall
    assert g.limit(1.0, 0.0, 1.0) == (0.0, 1.0)  # turning away from it stays allowed
    side = [(-1.0, 0.136 + 0.15, 1.0, 0.136 + 0.15)]  # wall 0.15 m from the left side sonar
    g.observe(1.1, 0, 0, 0, 0, readings(side))
    assert g.limit(1.1, 0.0, 1.0) == (0.0, 0.0)
    assert g.limit(1.1, 0.0, -1.0) == (0.0, 0.0)
    assert not g.state.rotate_ok and g.blocked_rotations == 2
    far_side = [(-1.0, 0.136 + 0.4, 1.0, 0.136 + 0.4)]
    g = guard()  # (a farther reading at the same pose would be taken for a lost echo: see the hold tests)
    g.observe(1.2, 0, 0, 0, 0, readings(far_side))
    assert g.limit(1.2, 0.0, 1.0) == (0.0, 1.0)
    # a corridor 0.9 m wide (0.45 m to each wall): rotation in place is fine
    g.observe(1.3, 0, 0, 0, 0, readings([(-3, 0.45, 3, 0.45), (-3, -0.45, 3, -0.45)]))
    assert g.limit(1.3, 0.0, 1.0) == (0.0, 1.0)


@settings(max_examples=300, deadline=None)
@given(
    v=st.floats(-2, 2), w=st.floats(-6, 6), rs=st.lists(st.tuples(st.integers(-3, 20), st.floats(-1, 8)), max_size=20)
)
def test_never_speeds_up_reverses_or_steers(v, w, rs) -> None:
    g = guard()
    g.observe(1.0, 0, 0, 0, 0, rs)
    ov, ow = g.limit(1.05, v, w)
    assert abs(ov) <= abs(v) and abs(ow) <= abs(w)
    assert ov * v >= 0 and ow * w >= 0
    if ov != 0 and abs(v) >= 1e-3:
        assert ow / ov == pytest.approx(w / v)  # same curvature: slower, never steered
    if ov == 0 and abs(v) >= 1e-3:
        assert ow == 0  # blocked translation does not turn into a spin


def test_skipping_the_carve_beyond_the_horizon_never_changes_a_command() -> None:
    """Echoes too far to lower a cap before they go stale are not carved: the same caps as when every
    echo is carved, for walls at any angle and place, fresh and after driving toward them."""
    checked = 0
    for distance in (0.3, 0.7, 1.1, 1.5, 1.9, 2.5, 4.0):
        for angle in range(5, 180, 15):
            for offset in (-0.6, 0.0, 0.6):
                segs = wall(distance, angle, offset, length=6.0)
                if _overlaps_body(segs):
                    continue
                fast, full = guard(), guard()
                full._carve_horizon = math.inf  # noqa: SLF001 - the reference: carve every echo
                for g in (fast, full):
                    g.observe(1.0, 0.0, 0.0, 0.0, 0.0, readings(segs))
                for travel, dt in ((0.0, 0.0), (0.44, 0.59)):
                    for g in (fast, full):
                        g.observe_pose(1.0 + dt, travel, 0.0, 0.0, 0.75)
                    a, b = fast.evaluate(1.0 + dt), full.evaluate(1.0 + dt)
                    assert (a.front.limit_m_s, a.rear.limit_m_s) == (b.front.limit_m_s, b.rear.limit_m_s), (
                        distance,
                        angle,
                        offset,
                        travel,
                    )
                    checked += 1
    assert checked > 400


def test_bad_readings_are_ignored_and_counted() -> None:
    g = guard()
    g.observe(1.0, 0, 0, 0, 0, [(99, 0.1), (-1, 0.1), (3, math.nan), (4, -0.5), ("x", 1.0), (5,), None])  # type: ignore[list-item]
    assert g.ignored_readings == 7 and g.readings == 0
    g.observe(1.0, math.nan, 0, 0, 0, [(3, 0.1)])  # broken pose: nothing learnt
    assert g.readings == 0
    g.observe(1.0, 0, 0, 0, 0, [])
    g.observe_pose(1.1, 0, math.inf, 0, 0)  # the service's two halves: a broken pose, then its readings
    g.observe_readings([(3, 0.1)])
    assert g.readings == 0
    assert g.limit(1.0, math.inf, 0.0) == (0.0, 0.0)


def test_a_flood_of_repeated_readings_costs_one_update_and_the_nearest_recent_one_stands() -> None:
    g = guard()
    g.observe(1.0, 0, 0, 0, 0, readings([]))
    g.observe(1.1, 0, 0, 0, 0, [(3, 4.0)] * 126 + [(3, 0.3)])  # 127: the most a SIP can carry
    assert g.readings == 16 + 127
    assert g.limit(1.1, 0.5, 0.0)[0] < 0.08  # the last one (0.3 m ahead) wins over the farther ones
    g = guard()
    g.observe(1.0, 0, 0, 0, 0, readings([]))
    g.observe(1.1, 0, 0, 0, 0, [(3, 0.3)] * 126 + [(3, 4.0)])
    assert g.limit(1.1, 0.5, 0.0)[0] < 0.08  # ... and a farther one after it is a lost echo, not free space
    assert g.held_readings == 1


def test_guard_telemetry_passes_the_zenoh_schema() -> None:
    from p3dx_rt.payloads import telemetry_payload
    from p3dx_rt.schemas import Telemetry

    g = guard()
    g.observe(1.0, 0, 0, 0, 0, readings(wall(0.6, 90)))
    g.limit(1.0, 0.5, 0.0)
    d = {"t": 1.0, "k": 3, "state": "RUNNING", "pose": {"x": 0.0, "y": 0.0, "theta": 0.0}, "guard": g.telemetry()}
    tel = Telemetry.model_validate({"schema_version": 1, **telemetry_payload("r1", d)})
    assert tel.guard is not None and tel.guard.limited and tel.guard.reason_fwd == Reason.SLOW_ZONE


def test_zero_range_blocks_its_direction() -> None:
    g = guard()
    g.observe(1.0, 0, 0, 0, 0, [*readings([]), (3, 0.0)])
    assert g.limit(1.0, 0.3, 0.0)[0] == 0.0
    assert g.limit(1.0, -0.3, 0.0)[0] == -0.3
    assert g.limit(1.0, 0.0, 1.0) == (0.0, 0.0)


def test_disabled_passes_everything() -> None:
    g = guard(enabled=False)
    assert g.limit(0.0, 0.7, 1.0) == (0.7, 1.0)
    assert g.telemetry() == {"enabled": False}


def test_telemetry_and_status_are_finite_and_name_the_reason() -> None:
    from p3dx_rt.schemas import GuardSample, sanitize

    g = guard()
    g.observe(1.0, 0, 0, 0, 0, readings(wall(0.5, 90)))
    g.limit(1.0, 0.6, 0.0)
    tel = g.telemetry()
    GuardSample.model_validate(tel)
    assert tel["limited"] and tel["reason_fwd"] in (Reason.OBSTACLE, Reason.SLOW_ZONE)
    assert tel["reason_rev"] == Reason.CLEAR and tel["free_rev_m"] > 4.5  # max range: free that far
    stat = g.status()
    assert sanitize(stat) == stat  # no inf / nan anywhere
    assert stat["nearest"]["sonar"] in (3, 4) and stat["front"]["sonar"] in g.geo.front_set


def test_describe_bumpers() -> None:
    assert describe_bumpers(0x0600) == "front segments 1,2 (mask 0x0600)"
    assert describe_bumpers(0x0001) == "rear segment 0 (mask 0x0001)"
    assert describe_bumpers(0x0103) == "front segment 0 + rear segments 0,1 (mask 0x0103)"


# ------------------------------------------------------------------ configuration
def test_config_defaults_and_validation(tmp_path: Path) -> None:
    cfg = load_config()
    assert cfg.safety.collision.enabled and cfg.safety.collision.clearance_m == 0.25
    bad = tmp_path / "bad.toml"
    for body, needle in [
        ("clearance_m = -0.1", "safety.collision.clearance_m"),
        ("clearence_m = 0.3", "unknown setting"),
        ("unknown_speed_m_s = 0.4\nslow_speed_m_s = 0.2", "unknown_speed_m_s must not exceed"),
        ("slow_zone_m = 4.9", "below max_range_m"),
        ("enabled = 'maybe'", "safety.collision.enabled"),
    ]:
        bad.write_text(f"[safety.collision]\n{body}\n")
        with pytest.raises(ConfigError, match=needle):
            load_config(bad)
    good = tmp_path / "good.toml"
    good.write_text("[safety.collision]\nenabled = false\nclearance_m = 0.4\n")
    c = load_config(good).safety.collision
    assert not c.enabled and c.clearance_m == 0.4


def test_env_turns_the_guard_off(monkeypatch) -> None:
    monkeypatch.setenv("P3DX_RT_SAFETY__COLLISION__ENABLED", "false")
    assert not load_config().safety.collision.enabled


# ------------------------------------------------------------------ in the safety core


def running(g: CollisionGuard) -> tuple[SafetySupervisor, VirtualClock]:
    clock = VirtualClock()
    sup = SafetySupervisor(SafetyLimits(max_accel_m_s2=100.0), SafetyTimeouts(), clock=clock, collision=g)
    sup.on_connecting()
    sup.on_connected()
    sup.on_robot_state(clock.t, v=0, omega=0, stall=False, bumpers=0, battery_v=13)
    sup.arm()
    sup.teleop(0.5, 0.0)
    return sup, clock


def test_gate_applies_the_guard_before_the_limiter() -> None:
    g = guard(hold_s=0)  # no hold: the wall's removal releases the guard at once
    sup, clock = running(g)
    g.observe(clock.t, 0, 0, 0, 0, readings(wall(0.5, 90)))
    v, _ = sup.gate(0.5, 0.0, 0.1)
    assert 0 < v <= 0.25 and g.state.limited
    # the limiter saw the guarded value: releasing the guard ramps up from there, no jump
    g.observe(clock.t, 0, 0, 0, 0, readings([]))
    sup.limits = sup.limiter.limits = SafetyLimits(max_accel_m_s2=1.0)
    v2, _ = sup.gate(0.5, 0.0, 0.1)
    assert v2 == pytest.approx(v + 0.1)
    sup.stop()
    assert sup.gate(0.5, 0.0, 0.1) == (0.0, 0.0)


def test_regate_lowers_the_command_on_the_wire_for_new_readings_and_never_raises_it() -> None:
    g = guard()
    sup, clock = running(g)
    g.observe(clock.t, 0, 0, 0, 0, readings([]))
    v, w = sup.gate(0.5, 0.2, 0.1)
    assert (v, w) == (0.5, 0.2)
    assert sup.regate(v, w) == (v, w)  # nothing new: the command stands
    g.observe_readings(readings(wall(0.6, 90)))  # this SIP's readings: a wall 0.6 m ahead
    v2, w2 = sup.regate(v, w)
    assert 0 < v2 < v and w2 / v2 == pytest.approx(w / v)  # slower on the same curve
    assert (sup.limiter.v, sup.limiter.omega) == (v2, w2)  # the next tick ramps from what is on the wire
    g.observe_readings(readings([]))  # the wall gone again: regate never speeds up
    assert sup.regate(v2, w2) == (v2, w2)
    sup.stop()
    assert sup.regate(v2, w2) == (0.0, 0.0)


def test_bumper_latch_names_the_segments_and_needs_a_re_arm() -> None:
    g = guard()
    sup, clock = running(g)
    sup.on_robot_state(clock.t, v=0, omega=0, stall=False, bumpers=0x0001, battery_v=13)
    assert sup.state is S.STOPPING
    assert sup.stop_latch == f"{StopReason.BUMPER}: rear segment 0 (mask 0x0001)"
    assert sup.status()["collision"]["contact_latch"] == sup.stop_latch
    for _ in range(5):
        clock.t += 0.1
        sup.on_robot_state(clock.t, v=0, omega=0, stall=False, bumpers=0, battery_v=13)
        sup.check(clock.t)
    assert sup.state is S.READY
    with pytest.raises(Exception, match="re-arm"):
        sup.teleop(0.1, 0.0)
    sup.arm()
    assert sup.status()["collision"]["contact_latch"] is None
    sup.teleop(0.1, 0.0)
    assert sup.state is S.RUNNING


def test_stall_latch_is_reported_as_contact() -> None:
    sup, clock = running(guard())
    sup.on_robot_state(clock.t, v=0, omega=0, stall=True, bumpers=0, battery_v=13)
    assert sup.status()["collision"]["contact_latch"] == str(StopReason.STALL)
