"""Teleop from a script (the blocking API): forward, turn, back, at 10 setpoints per second.

    python examples/teleop.py --robot r1 --connect tcp/127.0.0.1:7447 --speed 0.2

Each leg is a stream of setpoints; between setpoints the service's dead-man applies, so if this
script hangs or dies the robot stops by itself. If the collision guard holds the robot, the script
says so; if something stops the motion (an e-stop, a bumper, another client), it prints why and
exits 1.
"""

from __future__ import annotations

import argparse
import sys
import time

import p3dx_rt
from p3dx_rt import MotionStopped, RobotLost, RobotRefused

RATE_HZ = 10.0


def drive(t: object, v: float, w: float, seconds: float) -> None:
    said = None
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        t.send(v, w)  # type: ignore[attr-defined]
        hold = t.hold  # type: ignore[attr-defined]
        if hold and hold != said:
            print(hold, flush=True)
        said = hold
        time.sleep(1.0 / RATE_HZ)


def main(args: argparse.Namespace) -> int:
    with p3dx_rt.connect_sync(robot=args.robot, connect=args.connect, owner=args.owner) as robot:
        start = robot.status().service["pose"]
        try:
            with robot.teleop() as t:
                for name, v, w in (("forward", args.speed, 0.0), ("turn", 0.0, 0.6), ("back", -args.speed, 0.0)):
                    print(f"{name} for {args.leg:.1f} s", flush=True)
                    drive(t, v, w, args.leg)
        except RobotRefused as exc:
            print(f"refused: {exc.reason}", file=sys.stderr)
            return 1
        except MotionStopped as exc:
            print(f"stopped: {exc.cause}", file=sys.stderr)
            return 1
        end = robot.status().service["pose"]
    print(f"moved from ({start['x']:+.2f}, {start['y']:+.2f}) to ({end['x']:+.2f}, {end['y']:+.2f})")
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robot", default="p3dx")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--owner", default=None)
    p.add_argument("--speed", type=float, default=0.2)
    p.add_argument("--leg", type=float, default=1.0, help="seconds per leg")
    a = p.parse_args()
    try:
        sys.exit(main(a))
    except RobotLost as exc:
        print(f"robot lost: {exc}", file=sys.stderr)
        sys.exit(3)
