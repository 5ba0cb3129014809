"""Preview a trajectory's plan: segments, duration, time scale and the limits that bind, without moving anything.

Takes the same trajectory options as `simulate`, a start pose and the limits, e.g.
  p3dx-rt plan --trajectory waypoints --waypoints pts.json --pose 0 0 0 --max-turn-rate 100
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import TYPE_CHECKING

from p3dx_rt.services.cli.options import add_trajectory_arguments, build_trajectory_spec

if TYPE_CHECKING:
    from p3dx_rt.services.runtime.api import JSON


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from p3dx_rt.trajectories import ProfileLimits

    d = ProfileLimits()
    g = parser.add_argument_group("plan")
    g.add_argument(
        "--pose",
        type=float,
        nargs=3,
        metavar=("X", "Y", "THETA"),
        help="the robot's pose (m, m, rad) at rest (default: on the path's start, no approach)",
    )
    g.add_argument("--max-speed", type=float, default=d.max_speed_m_s, help="m/s (default %(default)s)")
    g.add_argument("--max-accel", type=float, default=d.max_accel_m_s2, help="m/s^2 (default %(default)s)")
    g.add_argument(
        "--max-turn-rate",
        type=float,
        default=round(math.degrees(d.max_turn_rate_rad_s), 1),
        help="deg/s (default %(default)s)",
    )
    g.add_argument(
        "--max-turn-accel",
        type=float,
        default=round(math.degrees(d.max_turn_accel_rad_s2), 1),
        help="deg/s^2 (default %(default)s)",
    )
    g.add_argument("--json", action="store_true", help="print the plan as JSON")
    add_trajectory_arguments(parser)


def _plan(args: argparse.Namespace) -> JSON:
    from p3dx_rt.trajectories import ProfileLimits, StartPose, describe_plan

    spec = build_trajectory_spec(args)
    limits = ProfileLimits(
        max_speed_m_s=args.max_speed,
        max_accel_m_s2=args.max_accel,
        max_turn_rate_rad_s=math.radians(args.max_turn_rate),
        max_turn_accel_rad_s2=math.radians(args.max_turn_accel),
    )
    start = StartPose(*args.pose) if args.pose else None
    return describe_plan(spec, limits, start)


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from p3dx_rt.trajectories import format_plan

    try:
        desc = _plan(args)
    except (ValueError, ValidationError) as exc:
        print(f"p3dx-rt plan: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(desc, indent=2, allow_nan=False, default=lambda v: None))
    else:
        print(format_plan(desc))
    return 0
