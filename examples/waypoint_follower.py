"""Follow waypoints from a file, starting where the robot stands; print how well it tracked.

    python examples/waypoint_follower.py --robot r1 --connect tcp/127.0.0.1:7447 examples/corner.json

The file is JSON: `[[x, y], ...]` or `{"points": [[x, y], ...], "speed": 0.3}` (metres, relative to
the robot's pose at the start unless `--absolute`). Exit status 0 when the path was driven to its
end, 1 when something stopped it (the reason is printed), 3 when the robot is not there.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
from pathlib import Path

import p3dx_rt
from p3dx_rt import RobotLost, RobotRefused, Waypoints


def placed(points: list[list[float]], x: float, y: float, th: float) -> list[tuple[float, float]]:
    """Points given in the robot's frame at the start -> map frame, with the start pose first."""
    c, s = math.cos(th), math.sin(th)
    out = [(x, y)]
    out += [(x + px * c - py * s, y + px * s + py * c) for px, py in points]
    return out


async def main(args: argparse.Namespace) -> int:
    raw = json.loads(Path(args.file).read_text(encoding="utf-8"))
    doc = raw if isinstance(raw, dict) else {"points": raw}
    async with p3dx_rt.connect(robot=args.robot, connect=args.connect, owner=args.owner) as robot:
        pose = (await robot.status()).service["pose"]
        pts = [tuple(p) for p in doc["points"]] if args.absolute else placed(doc["points"], **_xyth(pose))
        spec = Waypoints(points=pts, speed=float(doc.get("speed", 0.3)))
        try:
            run = await robot.start(spec)
        except RobotRefused as exc:
            print(f"refused: {exc.reason}", file=sys.stderr)
            return 1
        print(f"following {len(pts)} points ({run.planned_s or 0:.1f} s planned)", flush=True)
        res = await run.wait()
    rms = "-" if res.rms_position_error_m is None else f"{1e3 * res.rms_position_error_m:.1f} mm"
    peak = "-" if res.max_position_error_m is None else f"{1e3 * res.max_position_error_m:.1f} mm"
    print(f"{res.outcome}: {res.reason} after {res.duration_s:.1f} s; position error rms {rms}, max {peak}")
    return 0 if res.ok else 1


def _xyth(pose: dict[str, float]) -> dict[str, float]:
    return {"x": pose["x"], "y": pose["y"], "th": pose["theta"]}


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("file")
    p.add_argument("--robot", default="p3dx")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--owner", default=None)
    p.add_argument("--absolute", action="store_true", help="the points are in the map frame")
    a = p.parse_args()
    try:
        sys.exit(asyncio.run(main(a)))
    except RobotLost as exc:
        print(f"robot lost: {exc}", file=sys.stderr)
        sys.exit(3)
