"""Helpers shared by the bench scripts: machine description and the results file format."""

from __future__ import annotations

import asyncio
import datetime as _dt
import json
import math
import os
import platform
import time
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def machine() -> str:
    """A one-line description of the machine the numbers were taken on."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, Python {platform.python_version()}"
    )


def pct(values: list[float], q: float) -> float:
    """Nearest-rank percentile, ``q`` as a fraction (0.99 = p99); NaN for no values.

    One definition for every benchmark, so that p99 figures of different scripts compare.
    """
    s = sorted(values)
    if not s:
        return math.nan
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))]


def figure(
    name: str, group: str, value: float | None, unit: str, goal: str | None = None, passed: bool | None = None
) -> dict[str, Any]:
    """One row of a results file; `goal` is text such as '<= 20'."""
    if passed is None and goal is not None and value is not None:
        passed = check_goal(value, goal)
    return {"name": name, "group": group, "value": value, "unit": unit, "goal": goal, "pass": passed}


def check_goal(value: float, goal: str) -> bool | None:
    """Evaluate a goal of the form '<= x', '>= x', '< x', '> x', '== x'."""
    goal = goal.strip()
    for op in ("<=", ">=", "==", "<", ">"):
        if goal.startswith(op):
            try:
                target = float(goal[len(op) :].strip().split()[0])
            except ValueError:
                return None
            return {
                "<=": value <= target,
                ">=": value >= target,
                "==": value == target,
                "<": value < target,
                ">": value > target,
            }[op]
    return None


def write_results(topic: str, figures: list[dict[str, Any]], extra: dict[str, Any] | None = None) -> Path:
    """Write bench/results/<topic>.json in the shared format and return its path."""
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    doc: dict[str, Any] = {
        "machine": machine(),
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "figures": figures,
    }
    if extra:
        doc.update(extra)
    path = RESULTS_DIR / f"{topic}.json"
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def print_figures(figs: list[dict[str, Any]], path: Path | None = None) -> None:
    """The figures as a table on stdout (value, unit, goal, PASS/FAIL), then where they were written."""
    w = max((len(f["name"]) for f in figs), default=0)
    for f in figs:
        mark = "" if f["pass"] is None else ("  PASS" if f["pass"] else "  FAIL")
        goal = f" (goal {f['goal']})" if f["goal"] else ""
        print(f"{f['name']:<{w}}  {f['value']!s:>10} {f['unit']}{goal}{mark}")
    if path is not None:
        print(f"wrote {path}")


async def until_idle(svc: Any, task: asyncio.Task[Any], timeout: float = 10.0) -> None:
    """Wait for an in-process `RobotService` to connect (IDLE); RuntimeError if it ends or times out."""
    t_end = time.monotonic() + timeout
    while svc.state.value != "IDLE":
        if task.done() or time.monotonic() > t_end:
            raise RuntimeError(f"service did not connect: {svc.state}")
        await asyncio.sleep(0.02)
