"""Log a robot's telemetry to CSV: time, state, pose, reference, position error, loop lateness.

    python examples/telemetry_logger.py --robot r1 --connect tcp/127.0.0.1:7447 --samples 100 run.csv

Stops after `--samples` samples or `--duration` seconds (whichever first; Ctrl-C also stops it).
If the logger falls behind, the SDK drops the oldest samples; the count is printed at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import sys
import time

import p3dx_rt
from p3dx_rt import RobotLost

COLUMNS = ["t", "seq", "state", "x", "y", "theta", "ref_x", "ref_y", "error_m", "lateness_ms", "battery_v"]


async def main(args: argparse.Namespace) -> int:
    n = 0
    t_end = time.monotonic() + args.duration
    async with p3dx_rt.connect(robot=args.robot, connect=args.connect, owner=args.owner) as robot:
        with open(args.out, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(COLUMNS)
            async with robot.telemetry() as samples:
                async for tel in samples:
                    pose, ref = tel.pose, tel.reference
                    w.writerow(
                        [
                            tel.t,
                            tel.seq,
                            tel.state,
                            *(("", "", "") if pose is None else (pose.x, pose.y, pose.theta)),
                            *(("", "") if ref is None else (ref.x, ref.y)),
                            "" if tel.position_error_m is None else tel.position_error_m,
                            "" if tel.loop.lateness_ms is None else tel.loop.lateness_ms,
                            "" if tel.battery_v is None else tel.battery_v,
                        ]
                    )
                    n += 1
                    if n >= args.samples or time.monotonic() > t_end:
                        break
                dropped = samples.dropped
    print(f"{n} samples written to {args.out} ({dropped} dropped)")
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--robot", default="p3dx")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--owner", default=None)
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--duration", type=float, default=60.0)
    a = p.parse_args()
    try:
        sys.exit(asyncio.run(main(a)))
    except RobotLost as exc:
        print(f"robot lost: {exc}", file=sys.stderr)
        sys.exit(3)
    except KeyboardInterrupt:
        sys.exit(130)
