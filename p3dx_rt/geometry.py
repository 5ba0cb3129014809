"""Plane segment geometry, written once: closest points, distances, crossings, rays, a body rectangle.

A segment is `(x1, y1, x2, y2)` in any one length unit (the fake world works in mm, the demo and
the collision checks in m); angles are radians, counter-clockwise from +x. The fake robot's world
(sonar rays, footprint contact), the collision demo and the truth checks of the tests and benches
all use these functions, so "distance to a wall" means one thing everywhere.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

__all__ = [
    "Segment",
    "Point",
    "closest_point",
    "point_distance",
    "segments_cross",
    "closest_pair",
    "segment_distance",
    "ray_distance",
    "rectangle",
    "inside_rectangle",
    "rectangle_clearance",
]

Segment = tuple[float, float, float, float]
Point = tuple[float, float]


def closest_point(px: float, py: float, s: Segment) -> Point:
    """The point of `s` nearest to (px, py) (a zero-length segment is its one point)."""
    x1, y1, x2, y2 = s
    ex, ey = x2 - x1, y2 - y1
    ll = ex * ex + ey * ey
    t = 0.0 if ll == 0 else max(0.0, min(1.0, ((px - x1) * ex + (py - y1) * ey) / ll))
    return x1 + t * ex, y1 + t * ey


def point_distance(px: float, py: float, s: Segment) -> float:
    """Distance from (px, py) to the nearest point of `s`."""
    qx, qy = closest_point(px, py, s)
    return math.hypot(qx - px, qy - py)


def _orient(px: float, py: float, qx: float, qy: float, rx: float, ry: float) -> float:
    return (qx - px) * (ry - py) - (qy - py) * (rx - px)


def segments_cross(a: Segment, b: Segment) -> bool:
    """Whether `a` and `b` cross properly (each one's ends strictly on both sides of the other)."""
    d1 = _orient(b[0], b[1], b[2], b[3], a[0], a[1])
    d2 = _orient(b[0], b[1], b[2], b[3], a[2], a[3])
    d3 = _orient(a[0], a[1], a[2], a[3], b[0], b[1])
    d4 = _orient(a[0], a[1], a[2], a[3], b[2], b[3])
    return d1 * d2 < 0 and d3 * d4 < 0


def closest_pair(a: Segment, b: Segment) -> tuple[float, Point, Point]:
    """(distance, point on a, point on b) of the closest pair; distance 0 where they meet."""
    ax, ay, bx, by = a
    cx, cy, dx, dy = b
    ux, uy, vx, vy = bx - ax, by - ay, dx - cx, dy - cy
    den = ux * vy - uy * vx
    if abs(den) > 1e-12:
        wx, wy = cx - ax, cy - ay
        s = (wx * vy - wy * vx) / den
        t = (wx * uy - wy * ux) / den
        if 0.0 <= s <= 1.0 and 0.0 <= t <= 1.0:
            p = (ax + s * ux, ay + s * uy)
            return 0.0, p, p
    # apart (or parallel): the nearest pair has an end of one of them
    best: tuple[float, Point, Point] | None = None
    for px, py, seg, on_a in ((ax, ay, b, True), (bx, by, b, True), (cx, cy, a, False), (dx, dy, a, False)):
        q = closest_point(px, py, seg)
        d = math.hypot(q[0] - px, q[1] - py)
        if best is None or d < best[0]:
            best = (d, (px, py), q) if on_a else (d, q, (px, py))
    assert best is not None
    return best


def segment_distance(a: Segment, b: Segment) -> float:
    """Distance between two segments (0 where they meet)."""
    return closest_pair(a, b)[0]


def ray_distance(ox: float, oy: float, heading: float, segments: Iterable[Segment], max_range: float) -> float:
    """How far the ray from (ox, oy) along `heading` goes before it meets a segment, capped at `max_range`.

    A segment through the origin itself (t = 0) is not an echo; a segment along the ray is not seen.
    """
    dx, dy = math.cos(heading), math.sin(heading)
    best = max_range
    for x1, y1, x2, y2 in segments:
        ex, ey = x2 - x1, y2 - y1
        den = dx * ey - dy * ex
        if abs(den) < 1e-12:
            continue
        wx, wy = x1 - ox, y1 - oy
        t = (wx * ey - wy * ex) / den  # along the ray
        u = (wx * dy - wy * dx) / den  # along the segment
        if 0.0 <= u <= 1.0 and 0.0 < t < best:
            best = t
    return best


def rectangle(x: float, y: float, th: float, front: float, rear: float, half_width: float) -> list[Segment]:
    """The four edges of a body rectangle (`front` ahead of, `rear` behind, `half_width` beside the
    reference point) at pose (x, y, th), counter-clockwise from the front-left corner."""
    c, s = math.cos(th), math.sin(th)
    corners = ((front, half_width), (-rear, half_width), (-rear, -half_width), (front, -half_width))
    pts = [(x + px * c - py * s, y + px * s + py * c) for px, py in corners]
    return [(*pts[i], *pts[(i + 1) % 4]) for i in range(4)]


def inside_rectangle(px: float, py: float, front: float, rear: float, half_width: float) -> bool:
    """Whether (px, py), in the body's own frame, lies strictly inside the rectangle."""
    return -rear < px < front and abs(py) < half_width


def rectangle_clearance(
    pose: tuple[float, float, float], segments: Iterable[Segment], front: float, rear: float, half_width: float
) -> float:
    """Distance from the body rectangle at `pose` to the nearest segment: 0 when one touches, crosses
    or lies inside it; `inf` without segments."""
    x, y, th = pose
    body = rectangle(x, y, th, front, rear, half_width)
    c, s = math.cos(th), math.sin(th)
    best = math.inf
    for seg in segments:
        ex, ey = seg[0] - x, seg[1] - y
        if inside_rectangle(ex * c + ey * s, -ex * s + ey * c, front, rear, half_width):
            return 0.0
        for edge in body:
            d = closest_pair(edge, seg)[0]
            if d == 0.0:
                return 0.0
            best = min(best, d)
    return best
