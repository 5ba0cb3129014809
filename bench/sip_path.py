"""Count the calls on the SIP path: `LinkProtocol.data_received` -> the command's transport write.

    .venv/bin/python -m bench.sip_path [--seconds S] [--json] [--out NAME]

The robot service RUNNING a circle at T = 0.1 s against the fake robot (its own process, TCP on
127.0.0.1), phase-locked, the step inline. For each `data_received` that ends in a command write,
`sys.setprofile` records every call from its entry to the entry of `AsyncioTransport._write` (the
write itself not counted): Python calls and C calls (builtins such as `math.cos`, `len`,
`isinstance`) separately, and the Python functions of the project in the order they were entered.
Prints the median counts and the path of the median SIP (the one docs/architecture.md draws);
`--out NAME` also writes them to bench/results/NAME.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import statistics
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.common import until_idle  # noqa: E402
from bench.procs import start_robot, stop  # noqa: E402

CIRCLE = {"type": "circle", "center_x": 0.0, "center_y": 1.0, "radius": 1.0, "omega": 0.25, "phase": -math.pi / 2}
OURS = (str(ROOT / "p3dx_rt"), str(ROOT / "drivers"), str(ROOT / "services"))


def _label(frame: Any) -> str:
    code = frame.f_code
    return f"{Path(code.co_filename).name}:{code.co_qualname}"


def measure(seconds: float) -> dict[str, Any]:
    from p3dx_rt.config import load_config
    from p3dx_rt.drivers import link as lk
    from p3dx_rt.services.runtime.robot_service import RobotService
    from p3dx_rt.services.runtime.sdnotify import SdNotifier

    samples: list[dict[str, Any]] = []
    orig_rx = lk.LinkProtocol.data_received
    orig_write = lk.AsyncioTransport._write
    rec: dict[str, Any] | None = None

    def prof(frame: Any, event: str, arg: Any) -> None:
        if rec is None or rec["done"]:
            return
        if event == "call":
            if frame.f_code is orig_write.__code__:
                rec["done"] = True
                return
            rec["py"] += 1
            if frame.f_code.co_filename.startswith(OURS):
                rec["ours"].append(_label(frame))
        elif event == "c_call":
            rec["c"] += 1

    def data_received(self: Any, data: bytes) -> None:
        nonlocal rec
        rec = {"py": 0, "c": 0, "ours": [], "done": False}
        sys.setprofile(prof)
        try:
            orig_rx(self, data)
        finally:
            sys.setprofile(None)
            if rec["done"]:
                samples.append(rec)
            rec = None

    async def go() -> None:
        robot, where = start_robot("tcp")
        try:
            cfg = load_config(port="tcp://" + where[4:], robot_id="count", loop={"period_s": 0.1})
            svc = RobotService(cfg, notifier=SdNotifier({}))
            task = asyncio.create_task(svc.run())
            await until_idle(svc, task)
            svc.arm()
            svc.start_trajectory(CIRCLE)
            await asyncio.sleep(1.0)  # past the first ticks (plan, caches)
            lk.LinkProtocol.data_received = data_received  # type: ignore[method-assign]
            try:
                await asyncio.sleep(seconds)
            finally:
                lk.LinkProtocol.data_received = orig_rx  # type: ignore[method-assign]
            svc.request_shutdown()
            await asyncio.wait_for(task, 5)
        finally:
            stop(robot)

    asyncio.run(go())
    if not samples:
        raise SystemExit("no SIP ended in a command write: is the service RUNNING and phase-locked?")
    py = [s["py"] for s in samples]
    med = statistics.median_low(py)
    typical = next(s for s in samples if s["py"] == med)
    return {
        "sips": len(samples),
        "python_calls_p50": med,
        "python_calls_min_max": [min(py), max(py)],
        "c_calls_p50": statistics.median_low([s["c"] for s in samples]),
        "project_calls_p50": statistics.median_low([len(s["ours"]) for s in samples]),
        "path": typical["ours"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    ap.add_argument("--out", help="also write bench/results/OUT.json")
    args = ap.parse_args()
    out = measure(args.seconds)
    if args.out:
        path = ROOT / "bench" / "results" / f"{args.out}.json"
        path.write_text(json.dumps({"bench": "sip_path", "seconds": args.seconds, **out}, indent=1) + "\n")
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    for k, v in out.items():
        if k != "path":
            print(f"{k:24s} {v}")
    print("path (project functions, in order of entry):")
    for name in out["path"]:
        print("  ", name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
