"""The fake robot's world: walls from a map file, obstacles added at run time, the footprint, sonar geometry.

Everything here is pure geometry in the map frame (mm, rad); no time, no I/O beyond reading a map.

Map files, two formats (chosen by the first meaningful line):

- ARIA/MobileSim ``.map``: a ``2D-Map`` header line, header keywords (``LineMinPos:``, ``NumLines:``,
  ``Cairn:`` ... all ignored), a ``LINES`` section of ``x1 y1 x2 y2`` wall segments and a ``DATA``
  section of ``x y`` points (laser returns; each becomes a 1 mm segment so the sonar sees it, but the
  footprint only collides with lines). Both sections end at the next keyword line.
- the fake's simple format: ``line x1 y1 x2 y2`` or ``box x1 y1 x2 y2`` per line, ``#`` comments.

Names without a path (``corridor``, ``room_box``, ``doorway``) load the example maps shipped in
``p3dx_rt/drivers/fake/maps/``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from p3dx_rt.geometry import (
    Segment,
    closest_pair,
    closest_point,
    inside_rectangle,
    point_distance,
    ray_distance,
    rectangle,
    rectangle_clearance,
)

#: what a P3-DX sonar reports when nothing echoes (mm)
SONAR_MAX_MM = 5000


MAPS_DIR = Path(__file__).with_name("maps")
EXAMPLE_MAPS = ("corridor", "room_box", "doorway")

#: P3-DX body (mm): 445 long, 393 wide; the axle (centre of rotation) sits behind the body centre by
#: ARIA's (RobotLengthRear - RobotLengthFront) / 2 = (301 - 210) / 2 mm.
BODY_LENGTH_MM = 445.0
BODY_WIDTH_MM = 393.0
AXLE_OFFSET_MM = (301.0 - 210.0) / 2
BODY_FRONT_MM = BODY_LENGTH_MM / 2 - AXLE_OFFSET_MM  # 177 mm ahead of the axle
BODY_REAR_MM = BODY_LENGTH_MM / 2 + AXLE_OFFSET_MM  # 268 mm behind it
BUMPER_SEGMENTS = 5
#: Distance (mm) within which the footprint counts as touching a wall.
CONTACT_MM = 2.0


def resolve_map(spec: str | os.PathLike[str]) -> Path:
    """A map path or an example name -> an existing file; ValueError names the choices."""
    p = Path(spec)
    if p.is_file():
        return p
    text = str(spec)
    if "/" not in text and os.sep not in text:
        for cand in (MAPS_DIR / f"{text}.map", MAPS_DIR / text):
            if cand.is_file():
                return cand
    raise ValueError(f"map {text!r}: no such file, and not an example map ({', '.join(EXAMPLE_MAPS)})")


def is_aria_map(spec: str | os.PathLike[str]) -> bool:
    """Whether the map is in the ARIA/MobileSim format (its first meaningful line is ``2D-Map``)."""
    for raw in resolve_map(spec).read_text(errors="replace").splitlines():
        line = raw.strip()
        if line and not line.startswith("#"):
            return line.split()[0] == "2D-Map"
    return False


def _box(x1: float, y1: float, x2: float, y2: float) -> list[Segment]:
    return [(x1, y1, x2, y1), (x2, y1, x2, y2), (x2, y2, x1, y2), (x1, y2, x1, y1)]


def _numbers(path: object, lineno: int, raw: str, parts: list[str], n: int) -> list[float]:
    try:
        nums = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"{path}:{lineno}: numbers expected in {raw.strip()!r}") from None
    if len(nums) != n or not all(math.isfinite(v) for v in nums):
        raise ValueError(f"{path}:{lineno}: expected {n} numbers, got {raw.strip()!r}")
    return nums


def parse_simple(text: str, path: object = "<map>") -> tuple[list[Segment], list[tuple[float, float]]]:
    segs: list[Segment] = []
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        kind = parts[0].lower()
        if kind not in ("line", "box") or len(parts) != 5:
            raise ValueError(f"{path}:{lineno}: expected 'line x1 y1 x2 y2' or 'box x1 y1 x2 y2', got {raw.strip()!r}")
        x1, y1, x2, y2 = _numbers(path, lineno, raw, parts[1:], 4)
        segs += [(x1, y1, x2, y2)] if kind == "line" else _box(x1, y1, x2, y2)
    return segs, []


def parse_aria(text: str, path: object = "<map>") -> tuple[list[Segment], list[tuple[float, float]]]:
    """ARIA/MobileSim ``.map``: ``LINES`` and ``DATA`` sections; header keywords and ``Cairn:`` ignored."""
    segs: list[Segment] = []
    points: list[tuple[float, float]] = []
    section = None
    seen_header = False
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith(";") or line.startswith("#"):
            continue
        word = line.split()[0]
        if not seen_header:
            if word != "2D-Map":
                raise ValueError(f"{path}:{lineno}: an ARIA map starts with '2D-Map', got {line!r}")
            seen_header = True
            continue
        if word in ("LINES", "DATA"):
            section = word
            continue
        if word.endswith(":") or not (word[0].isdigit() or word[0] in "+-."):
            section = None  # a header keyword (Cairn:, MapInfo:, ...) or another section
            continue
        if section == "LINES":
            x1, y1, x2, y2 = _numbers(path, lineno, raw, line.split(), 4)
            segs.append((x1, y1, x2, y2))
        elif section == "DATA":
            x, y = _numbers(path, lineno, raw, line.split(), 2)
            points.append((x, y))
        else:
            raise ValueError(f"{path}:{lineno}: numbers outside a LINES or DATA section: {line!r}")
    if not seen_header:
        raise ValueError(f"{path}: empty map file")
    return segs, points


def _meaningful(text: str) -> bool:
    return any(line.strip() and not line.strip().startswith(("#", ";")) for line in text.splitlines())


# ---------------------------------------------------------------------------------------------
# the body (the segment geometry itself is p3dx_rt.geometry)


def footprint(x: float, y: float, th: float) -> list[Segment]:
    """The body rectangle's four edges in the map frame for the axle at (x, y) mm heading th."""
    return rectangle(x, y, th, BODY_FRONT_MM, BODY_REAR_MM, BODY_WIDTH_MM / 2)


def _outline(step: float = 10.0) -> tuple[tuple[float, float], ...]:
    """Points every ``step`` mm around the body outline, robot frame."""
    hw = BODY_WIDTH_MM / 2
    corners = [(BODY_FRONT_MM, hw), (-BODY_REAR_MM, hw), (-BODY_REAR_MM, -hw), (BODY_FRONT_MM, -hw)]
    pts: list[tuple[float, float]] = []
    for i in range(4):
        (ax, ay), (bx, by) = corners[i], corners[(i + 1) % 4]
        n = max(1, math.ceil(math.hypot(bx - ax, by - ay) / step))
        pts += [(ax + (bx - ax) * j / n, ay + (by - ay) * j / n) for j in range(n)]
    return tuple(pts)


def _inside_body(px: float, py: float) -> bool:
    return inside_rectangle(px, py, BODY_FRONT_MM, BODY_REAR_MM, BODY_WIDTH_MM / 2)


def bumper_of(px: float, py: float) -> tuple[str, int]:
    """Which bumper segment a contact point in the robot frame (mm, x forward, y left) presses.

    Five segments per ring, each covering 36 deg of bearing from the axle, both rings numbered from
    the robot's left to its right (front: bearings +90..-90 deg; rear: +90 round the back to -90).
    """
    bearing = math.degrees(math.atan2(py, px))
    if -90.0 <= bearing <= 90.0:
        k = int((90.0 - bearing) // 36.0)
        return "front", min(BUMPER_SEGMENTS - 1, k)
    b = bearing - 90.0 if bearing > 0 else bearing + 270.0  # 0..180 from left round the back to right
    k = int(b // 36.0)
    return "rear", min(BUMPER_SEGMENTS - 1, k)


_OUTLINE = _outline()
_REACH = math.hypot(BODY_REAR_MM, BODY_WIDTH_MM / 2)


@dataclass(slots=True)
class Contact:
    """The footprint touching walls: bumper masks (bit k = segment k) and the touching segments."""

    front: int = 0
    rear: int = 0
    segments: list[Segment] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.segments)


class World:
    """Walls (from the map) plus named obstacles added at run time; all in mm, map frame."""

    def __init__(
        self,
        walls: list[Segment] | tuple[Segment, ...] = (),
        points: list[tuple[float, float]] | tuple[tuple[float, float], ...] = (),
    ) -> None:
        self.walls: tuple[Segment, ...] = tuple(walls)
        self.points: tuple[tuple[float, float], ...] = tuple(points)
        self.obstacles: dict[str, tuple[Segment, ...]] = {}
        self._all: tuple[Segment, ...] | None = None

    @classmethod
    def load(cls, spec: str | os.PathLike[str]) -> World:
        """Read a map file (either format) or an example map by name; ValueError with file:line on bad input."""
        path = resolve_map(spec)
        text = path.read_text(errors="replace")
        if not _meaningful(text):
            raise ValueError(f"{path}: empty map file")
        walls, points = (parse_aria if is_aria_map(path) else parse_simple)(text, path)
        return cls(walls, points)

    # -- run-time obstacles --------------------------------------------------------------------
    def set_box(self, name: str, x1: float, y1: float, x2: float, y2: float) -> None:
        """Put (or move) the box ``name`` with corners (x1, y1), (x2, y2) mm into the world."""
        vals = (x1, y1, x2, y2)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
            raise ValueError(f"box corners must be finite numbers (mm), got {vals!r}")
        if x1 == x2 or y1 == y2:
            raise ValueError(f"box {name!r} has no area: {vals!r}")
        self.obstacles[str(name)] = tuple(_box(min(x1, x2), min(y1, y2), max(x1, x2), max(y1, y2)))
        self._all = None

    def set_segment(self, name: str, x1: float, y1: float, x2: float, y2: float) -> None:
        vals = (x1, y1, x2, y2)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
            raise ValueError(f"segment ends must be finite numbers (mm), got {vals!r}")
        self.obstacles[str(name)] = ((x1, y1, x2, y2),)
        self._all = None

    def remove(self, name: str) -> bool:
        self._all = None
        return self.obstacles.pop(str(name), None) is not None

    @property
    def segments(self) -> tuple[Segment, ...]:
        """Everything solid: walls and obstacles (the footprint collides with these)."""
        if self._all is None:
            extra = tuple(s for segs in self.obstacles.values() for s in segs)
            self._all = self.walls + extra
        return self._all

    def __bool__(self) -> bool:
        return bool(self.segments or self.points)

    # -- sonar ---------------------------------------------------------------------------------
    def ray(self, ox: float, oy: float, heading: float, max_mm: float = SONAR_MAX_MM) -> float:
        """Distance from (ox, oy) along ``heading`` to the nearest segment, capped at ``max_mm``."""
        return ray_distance(ox, oy, heading, self.segments, max_mm)

    def cone(self, ox: float, oy: float, heading: float, half_angle: float, max_mm: float = SONAR_MAX_MM) -> float:
        """Distance to the nearest point of any segment or map point inside the beam cone, capped at max_mm.

        The cone is the wedge within ``half_angle`` (rad, < 90 deg) of ``heading``: each segment is
        clipped to the wedge's two half-planes, then its point nearest the origin is taken.
        """
        c1, s1 = math.cos(heading - half_angle), math.sin(heading - half_angle)
        c2, s2 = math.cos(heading + half_angle), math.sin(heading + half_angle)
        best = max_mm
        for x1, y1, x2, y2 in self.segments:
            ax, ay = x1 - ox, y1 - oy
            ex, ey = x2 - x1, y2 - y1
            lo, hi = 0.0, 1.0
            # left of the right edge: cross(d1, p) >= 0; right of the left edge: cross(d2, p) <= 0
            for f0, f1 in ((c1 * ay - s1 * ax, c1 * ey - s1 * ex), (-(c2 * ay - s2 * ax), -(c2 * ey - s2 * ex))):
                if abs(f1) < 1e-12:
                    if f0 < 0:
                        lo, hi = 1.0, 0.0
                    continue
                t = -f0 / f1
                if f1 > 0:
                    lo = max(lo, t)
                else:
                    hi = min(hi, t)
            if lo > hi:
                continue
            ll = ex * ex + ey * ey
            t = lo if ll == 0 else max(lo, min(hi, -(ax * ex + ay * ey) / ll))
            d = math.hypot(ax + t * ex, ay + t * ey)
            if d < best:
                best = d
        if self.points:
            for px, py in self.points:
                dx, dy = px - ox, py - oy
                d = math.hypot(dx, dy)
                if (
                    d < best
                    and abs(math.atan2(math.sin(math.atan2(dy, dx) - heading), math.cos(math.atan2(dy, dx) - heading)))
                    <= half_angle
                ):
                    best = d
        return best

    # -- footprint -----------------------------------------------------------------------------
    def contact(self, x: float, y: float, th: float, within: float = CONTACT_MM) -> Contact:
        """Segments within ``within`` mm of (or crossing) the footprint at this pose, and the bumpers they press."""
        out = Contact()
        if not self.segments or not self.touching(x, y, th, within):
            return out
        edges = footprint(x, y, th)
        reach = math.hypot(BODY_REAR_MM, BODY_WIDTH_MM / 2) + within
        c, s = math.cos(th), math.sin(th)
        for seg in self.segments:
            # cheap reject: the segment's nearest point to the axle is beyond the body's reach
            q = closest_point(x, y, seg)
            if math.hypot(q[0] - x, q[1] - y) > reach:
                continue
            best: tuple[float, tuple[float, float]] | None = None
            for e in edges:
                d, p_body, _ = closest_pair(e, seg)
                if best is None or d < best[0]:
                    best = (d, p_body)
            assert best is not None
            inside = False
            if best[0] > within:
                # a segment wholly inside the body (a box dropped onto the robot) also touches
                for ex_, ey_ in ((seg[0], seg[1]), (seg[2], seg[3])):
                    rx, ry = (ex_ - x) * c + (ey_ - y) * s, -(ex_ - x) * s + (ey_ - y) * c
                    inside = inside or _inside_body(rx, ry)
                if not inside:
                    continue
                best = (0.0, (seg[0], seg[1]))
            # every stretch of the outline that touches presses its segment (a flat wall can press several)
            limit = max(within, best[0] + 0.5)
            touching = [
                (rx, ry)
                for rx, ry in _OUTLINE
                if point_distance(x + rx * c - ry * s, y + rx * s + ry * c, seg) <= limit
            ]
            if not touching:
                px, py = best[1]
                touching = [((px - x) * c + (py - y) * s, -(px - x) * s + (py - y) * c)]
            for rx, ry in touching:
                side, k = bumper_of(rx, ry)
                if side == "front":
                    out.front |= 1 << k
                else:
                    out.rear |= 1 << k
            out.segments.append(seg)
        return out

    def clearance(self, x: float, y: float, th: float) -> float:
        """Distance (mm) from the footprint at this pose to the nearest segment; 0 in contact, inf if none."""
        return rectangle_clearance((x, y, th), self.segments, BODY_FRONT_MM, BODY_REAR_MM, BODY_WIDTH_MM / 2)

    def touching(self, x: float, y: float, th: float, within: float = 0.5) -> list[Segment]:
        """Segments crossing, within ``within`` mm of, or inside the footprint (no bumper work: the hot path)."""
        out: list[Segment] = []
        edges: list[Segment] | None = None
        reach = _REACH + within
        c, s = math.cos(th), math.sin(th)
        for seg in self.segments:
            q = closest_point(x, y, seg)
            if math.hypot(q[0] - x, q[1] - y) > reach:
                continue
            if edges is None:
                edges = footprint(x, y, th)
            if any(closest_pair(e, seg)[0] <= within for e in edges):
                out.append(seg)
                continue
            ex_, ey_ = seg[0] - x, seg[1] - y
            if _inside_body(ex_ * c + ey_ * s, -ex_ * s + ey_ * c):
                out.append(seg)
        return out
