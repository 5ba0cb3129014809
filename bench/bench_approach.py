"""Approach benchmark: every path type x start x plant, through the one planner the service uses.

Starts, relative to the path's start point and heading: on the path, 0.3 m beside (to the left),
0.5 m behind, and on it facing away. Plants: torque (preset tuned) and ARCOS (preset arcos), payload
12 -> 16 kg. For each case: the planned approach time against the plain turn-drive-turn time
(goal: <= 1.3 x), the largest and the steady-state position error (RMS over the second half of the
path after the approach), and for paths that end, the error at the goal. Also the issue's circle
cases (paper IC, 90 s) with the default profile against ``profile: none``.

Run: ``.venv/bin/python bench/bench_approach.py [--quick]``; writes bench/results/approach.json.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from bench.common import figure, write_results  # noqa: E402
from p3dx_rt.controller import ControllerConfig  # noqa: E402
from p3dx_rt.params import MassSchedule  # noqa: E402
from p3dx_rt.sim import SimConfig, planned_sampler, simulate  # noqa: E402
from p3dx_rt.trajectories import (  # noqa: E402
    Circle,
    Figure8,
    Line,
    ProfileLimits,
    StartPose,
    Waypoints,
    rotate_drive_rotate_s,
)

GROUP = "approach"
PATHS: dict[str, Any] = {
    "circle": Circle(),
    "line": Line(speed=0.3, length=2.0),
    "figure8": Figure8(),
    "waypoints": Waypoints(points=[(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)], speed=0.3),
}


def starts(spec: Any) -> dict[str, tuple[float, float, float]]:
    r0 = spec.nominal().sample(0.0)
    c, s = math.cos(r0.theta), math.sin(r0.theta)
    return {
        "on the path": (r0.x, r0.y, r0.theta),
        "0.3 m beside": (r0.x - 0.3 * s, r0.y + 0.3 * c, r0.theta),
        "0.5 m behind": (r0.x - 0.5 * c, r0.y - 0.5 * s, r0.theta),
        "facing away": (r0.x, r0.y, r0.theta + math.pi),
    }


def run_case(spec: Any, pose: tuple[float, float, float], plant: str, endless_s: float) -> dict[str, Any]:
    preset = "tuned" if plant == "torque" else "arcos"
    ic = (pose[0], pose[1], pose[2], 0.0, 0.0, 0.0)
    probe = SimConfig(controller=ControllerConfig.preset(preset), plant=plant, trajectory=spec, ic=ic)
    traj = planned_sampler(probe, ic)
    approach = float(getattr(traj, "approach_s", 0.0))
    rdr = rotate_drive_rotate_s(StartPose(*pose), traj, spec.profile_limits(ProfileLimits()))
    finite = traj.duration is not None
    duration = (traj.duration + 6.0) if finite else approach + endless_s
    cfg = probe.model_copy(update={"duration_s": duration, "mass": MassSchedule.parse("12:16", duration)})
    r = simulate(cfg)
    m, s = r.metrics, r.series
    t, e = s["t"], s["e_pos"]
    t_end = traj.duration if finite else duration
    w = (t >= approach + 0.5 * (t_end - approach)) & (t <= t_end)
    return {
        "planned_s": approach,
        "rdr_s": rdr,
        "ratio": (approach / rdr) if rdr > 0 else None,
        "duration_s": traj.duration,
        "max_mm": float(np.max(e)) * 1000,
        "steady_mm": float(np.sqrt(np.mean(e[w] ** 2))) * 1000,
        "end_mm": None if m["end_position_error_m"] is None else m["end_position_error_m"] * 1000,
        "diverged": m["diverged"],
    }


def circle_case(preset: str, plant: str, profile: str, radius: float, omega: float) -> float:
    cfg = SimConfig(
        controller=ControllerConfig.preset(preset),
        plant=plant,  # type: ignore[arg-type]
        trajectory=Circle(radius=radius, omega=omega, profile=profile),  # type: ignore[arg-type]
        duration_s=90.0,
        mass=MassSchedule.parse("12:16", 90.0),
        ic="paper",
    )
    return float(simulate(cfg).metrics["rms_position_error_m"]) * 1000


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="30 s of an endless path after the approach (not 60 s)")
    args = ap.parse_args(argv)
    endless = 30.0 if args.quick else 60.0
    figs: list[dict[str, Any]] = []
    table: list[dict[str, Any]] = []
    for pname, spec in PATHS.items():
        for sname, pose in starts(spec).items():
            for plant in ("torque", "arcos"):
                row = run_case(spec, pose, plant, endless)
                row.update({"path": pname, "start": sname, "plant": plant})
                table.append(row)
                label = f"{pname}, {sname}, {plant}"
                if row["ratio"] is not None:
                    figs.append(figure(f"{label}: approach / turn-drive-turn", GROUP, row["ratio"], "x", "<= 1.3"))
                figs.append(figure(f"{label}: steady error", GROUP, round(row["steady_mm"], 2), "mm"))
                if row["end_mm"] is not None:
                    figs.append(figure(f"{label}: end error", GROUP, round(row["end_mm"], 2), "mm", "<= 10"))
    circles: list[dict[str, Any]] = []
    for preset, plant, radius, omega, goal in (
        ("tuned", "torque", 1.0, 0.2, "<= 3"),
        ("arcos", "arcos", 1.0, 0.2, "<= 10"),
        ("arcos", "arcos", 0.5, 0.4, None),
        ("arcos", "arcos", 2.0, 0.15, None),
        ("tuned", "torque", 0.5, 0.4, None),
        ("tuned", "torque", 2.0, 0.15, None),
    ):
        smooth = circle_case(preset, plant, "smooth", radius, omega)
        none = circle_case(preset, plant, "none", radius, omega)
        circles.append({"preset": preset, "plant": plant, "radius": radius, "omega": omega, "smooth_mm": smooth})
        circles[-1]["none_mm"] = none
        label = f"circle R={radius:g} {omega:g} rad/s, {preset}/{plant}, paper IC"
        figs.append(figure(f"{label}: RMS smooth", "circle", round(smooth, 2), "mm", goal))
        figs.append(figure(f"{label}: smooth / none", "circle", round(smooth / none, 3), "x", "<= 1.2"))
    path = write_results("approach", figs, {"quick": args.quick, "table": table, "circles": circles})
    print(
        f"{'path':<10} {'start':<13} {'plant':<6} {'plan s':>7} {'tdt s':>7} {'ratio':>6} {'max mm':>8} "
        f"{'steady mm':>9} {'end mm':>7}"
    )
    for r in table:
        ratio = "-" if r["ratio"] is None else f"{r['ratio']:.2f}"
        end = "-" if r["end_mm"] is None else f"{r['end_mm']:.1f}"
        print(
            f"{r['path']:<10} {r['start']:<13} {r['plant']:<6} {r['planned_s']:7.1f} {r['rdr_s']:7.1f} {ratio:>6} "
            f"{r['max_mm']:8.1f} {r['steady_mm']:9.2f} {end:>7}"
        )
    for c in circles:
        print(
            f"circle R={c['radius']:g} {c['preset']}/{c['plant']}: smooth {c['smooth_mm']:.2f} mm, "
            f"none {c['none_mm']:.2f} mm"
        )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
