"""`p3dx_rt.geometry`: each function against exact cases and a brute-force oracle (dense sampling)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from p3dx_rt.geometry import (
    Segment,
    closest_pair,
    closest_point,
    inside_rectangle,
    point_distance,
    ray_distance,
    rectangle,
    rectangle_clearance,
    segment_distance,
    segments_cross,
)

coord = st.floats(-5.0, 5.0, allow_nan=False)
segment = st.tuples(coord, coord, coord, coord)
F, R, HW = 0.177, 0.268, 0.1965  # the P3-DX body about its axle, m


def _samples(s: Segment, n: int = 400) -> list[tuple[float, float]]:
    x1, y1, x2, y2 = s
    return [(x1 + (x2 - x1) * k / n, y1 + (y2 - y1) * k / n) for k in range(n + 1)]


def _length(s: Segment) -> float:
    return math.hypot(s[2] - s[0], s[3] - s[1])


@settings(max_examples=200, deadline=None)
@given(px=coord, py=coord, s=segment)
def test_closest_point_is_on_the_segment_and_no_sample_is_nearer(px: float, py: float, s: Segment) -> None:
    qx, qy = closest_point(px, py, s)
    assert point_distance(qx, qy, s) < 1e-9  # on it
    d = point_distance(px, py, s)
    assert d == pytest.approx(math.hypot(qx - px, qy - py))
    assert all(d <= math.hypot(x - px, y - py) + 1e-9 for x, y in _samples(s))


def test_closest_point_of_a_degenerate_segment_is_its_point() -> None:
    assert closest_point(3.0, 4.0, (1.0, 1.0, 1.0, 1.0)) == (1.0, 1.0)
    assert point_distance(4.0, 5.0, (1.0, 1.0, 1.0, 1.0)) == pytest.approx(5.0)


@settings(max_examples=150, deadline=None)
@given(a=segment, b=segment)
def test_segment_distance_agrees_with_sampling(a: Segment, b: Segment) -> None:
    d, pa, pb = closest_pair(a, b)
    assert d == segment_distance(b, a) or d == pytest.approx(segment_distance(b, a), abs=1e-9)
    assert math.hypot(pa[0] - pb[0], pa[1] - pb[1]) == pytest.approx(d, abs=1e-9)
    assert point_distance(*pa, a) < 1e-9 and point_distance(*pb, b) < 1e-9
    sampled = min(point_distance(x, y, b) for x, y in _samples(a))
    step = _length(a) / 400
    assert d <= sampled + 1e-9 and d >= sampled - step - 1e-9


@pytest.mark.parametrize(
    ("a", "b", "cross", "dist"),
    [
        ((0, 0, 2, 2), (0, 2, 2, 0), True, 0.0),  # an X
        ((0, 0, 2, 0), (1, 0, 1, 3), False, 0.0),  # a T: touching is not a proper crossing
        ((0, 0, 2, 0), (2, 0, 3, 1), False, 0.0),  # end to end
        ((0, 0, 2, 0), (0, 1, 2, 1), False, 1.0),  # parallel
        ((0, 0, 2, 0), (3, 0, 5, 0), False, 1.0),  # collinear, apart
        ((0, 0, 1, 0), (2, -1, 2, 1), False, 1.0),  # would cross if extended
    ],
)
def test_crossings_and_distances_by_hand(a: Segment, b: Segment, cross: bool, dist: float) -> None:
    assert segments_cross(a, b) is cross and segments_cross(b, a) is cross
    assert segment_distance(a, b) == pytest.approx(dist)


def test_ray_distance() -> None:
    wall = (2.0, -1.0, 2.0, 1.0)
    assert ray_distance(0, 0, 0.0, [wall], 5.0) == pytest.approx(2.0)
    assert ray_distance(0, 0, math.pi, [wall], 5.0) == 5.0  # behind
    assert ray_distance(0, 0, math.pi / 2, [wall], 5.0) == 5.0  # beside
    assert ray_distance(0, 0, 0.0, [(1.0, 0.0, 3.0, 0.0)], 5.0) == 5.0  # along the ray: not seen
    assert ray_distance(0, 0, 0.0, [(0.0, -1.0, 0.0, 1.0), wall], 5.0) == pytest.approx(2.0)  # through the origin
    assert ray_distance(0, 0, 0.0, [wall], 1.5) == 1.5  # capped
    assert ray_distance(0, 0, 0.0, [wall, (1.0, -1.0, 1.0, 1.0)], 5.0) == pytest.approx(1.0)  # the nearest
    assert ray_distance(0, 0, math.atan2(1, 2), [wall], 5.0) == pytest.approx(math.hypot(2, 1))  # its end
    assert ray_distance(0, 0, 0.0, [], 5.0) == 5.0


def test_the_rectangle_is_a_closed_loop_of_the_body() -> None:
    for th in (0.0, 0.7, -2.5):
        edges = rectangle(1.0, -2.0, th, F, R, HW)
        assert len(edges) == 4
        for e, nxt in zip(edges, edges[1:] + edges[:1], strict=True):
            assert e[2:] == pytest.approx(nxt[:2])
        lengths = sorted(_length(e) for e in edges)
        assert lengths == pytest.approx([2 * HW, 2 * HW, F + R, F + R])
    front_left = rectangle(0.0, 0.0, 0.0, F, R, HW)[0][:2]
    assert front_left == pytest.approx((F, HW))
    assert inside_rectangle(0.0, 0.0, F, R, HW) and not inside_rectangle(F, 0.0, F, R, HW)


def test_rectangle_clearance_by_hand() -> None:
    pose = (0.0, 0.0, 0.0)
    assert rectangle_clearance(pose, [(1.0, -3.0, 1.0, 3.0)], F, R, HW) == pytest.approx(1.0 - F)
    assert rectangle_clearance(pose, [(-1.0, 0.5, 1.0, 0.5)], F, R, HW) == pytest.approx(0.5 - HW)
    assert rectangle_clearance(pose, [(0.0, -1.0, 0.0, 1.0)], F, R, HW) == 0.0  # through the body
    assert rectangle_clearance(pose, [(0.0, 0.0, 0.05, 0.05)], F, R, HW) == 0.0  # wholly inside
    assert rectangle_clearance(pose, [(F, -1.0, F, 1.0)], F, R, HW) == 0.0  # touching the front face
    assert rectangle_clearance(pose, [], F, R, HW) == math.inf
    # turned a quarter: the front face now looks along +y
    turned = (0.0, 0.0, math.pi / 2)
    assert rectangle_clearance(turned, [(-3.0, 1.0, 3.0, 1.0)], F, R, HW) == pytest.approx(1.0 - F)


@settings(max_examples=120, deadline=None)
@given(x=coord, y=coord, th=st.floats(-math.pi, math.pi), s=segment)
def test_rectangle_clearance_agrees_with_sampling_the_body(x: float, y: float, th: float, s: Segment) -> None:
    d = rectangle_clearance((x, y, th), [s], F, R, HW)
    c, sn = math.cos(th), math.sin(th)

    def body_dist(px: float, py: float) -> float:
        rx, ry = (px - x) * c + (py - y) * sn, -(px - x) * sn + (py - y) * c
        return math.hypot(max(-R - rx, 0.0, rx - F), max(abs(ry) - HW, 0.0))  # 0 inside

    sampled = min(body_dist(px, py) for px, py in _samples(s))
    step = _length(s) / 400
    assert d <= sampled + 1e-9 and d >= sampled - step - 1e-9


def test_the_fake_world_uses_this_geometry() -> None:
    from p3dx_rt.drivers.fake import World
    from p3dx_rt.drivers.fake.world import BODY_FRONT_MM, BODY_REAR_MM, BODY_WIDTH_MM, footprint

    world = World([(1000.0, -500.0, 1000.0, 500.0), (0.0, 800.0, 3000.0, 800.0)])
    for heading in (0.0, 0.3, 1.2, math.pi):
        assert world.ray(0.0, 0.0, heading) == ray_distance(0.0, 0.0, heading, world.segments, 5000)
    assert footprint(10.0, 20.0, 0.4) == rectangle(10.0, 20.0, 0.4, BODY_FRONT_MM, BODY_REAR_MM, BODY_WIDTH_MM / 2)
    gap = min(1000.0 - BODY_FRONT_MM, 800.0 - BODY_WIDTH_MM / 2)
    assert rectangle_clearance((0.0, 0.0, 0.0), world.segments, BODY_FRONT_MM, BODY_REAR_MM, BODY_WIDTH_MM / 2) == (
        pytest.approx(gap)
    )
