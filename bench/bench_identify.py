"""Identification and odometry calibration, measured side by side (writes bench/results/identify.json).

- torque data: the simulator's torque plant on the excitation trajectory, constant 12 / 14 / 16 kg,
  three seeds of 5 mm/s wheel-speed noise each: batch m and I against the truth (goals: 5 % / 15 %),
  next to the controller's online RLS estimates at the end of the same runs; a constant-speed circle
  for the excitation verdict;
- servo data: the fake robot at 12 and 16 kg driven by 0.3 s velocity set-points through the driver:
  the fitted translational time constants and whether their 95 % intervals overlap;
- UMBmark on the fake with a 1 % wheel-diameter mismatch and a 2 % wheelbase error, three seeds:
  E_max,syst before and after calibration (goal: >= 5x smaller).

Run: .venv/bin/python -m bench.bench_identify   (about a minute; simulated time for the fake)
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import figure, write_results  # noqa: E402


def torque_rows(tmp: Path, duration: float) -> tuple[list[dict], list[dict]]:
    from p3dx_rt.excitation import Excite
    from p3dx_rt.params import MassSchedule, RobotParams
    from p3dx_rt.services.cli import cmd_identify as ci
    from p3dx_rt.sim import SimConfig, simulate
    from p3dx_rt.trajectories import Circle

    p = RobotParams()
    figs, runs = [], []
    for mass in (12.0, 14.0, 16.0):
        for seed in (1, 2, 3):
            cfg = SimConfig(
                trajectory=Excite(), duration_s=duration, mass=MassSchedule.constant(mass), ic="reference-rest"
            )
            res = simulate(cfg)
            path = tmp / f"t{mass}-{seed}.jsonl"
            ci.write_sim_record(res, path, noise_std_m_s=0.005, seed=seed)
            t0 = time.perf_counter()
            fit = ci.identify(ci.load(path))
            fit_ms = (time.perf_counter() - t0) * 1000
            i_true = p.inertia_for_mass(mass)
            a_hat, p_hat = float(res.series["alpha_hat"][-1]), float(res.series["pi_hat"][-1])
            m_rls = 1 / (p_hat * p.wheel_radius_m)
            i_rls = p.axle_distance_m / (2 * a_hat * p.wheel_radius_m)
            row = {
                "mass_kg": mass,
                "seed": seed,
                "m_batch": fit.m_kg,
                "m_ci95": fit.m_kg_ci95,
                "I_batch": fit.I_kg_m2,
                "I_ci95": fit.I_kg_m2_ci95,
                "I_true": i_true,
                "m_err_pct": 100 * (fit.m_kg / mass - 1),
                "I_err_pct": 100 * (fit.I_kg_m2 / i_true - 1),
                "m_rls": m_rls,
                "I_rls": i_rls,
                "m_rls_err_pct": 100 * (m_rls / mass - 1),
                "I_rls_err_pct": 100 * (i_rls / i_true - 1),
                "excited": fit.excited,
                "fit_ms": fit_ms,
            }
            runs.append(row)
    worst_m = max(abs(r["m_err_pct"]) for r in runs)
    worst_i = max(abs(r["I_err_pct"]) for r in runs)
    figs.append(figure("torque data: worst |m error|, batch LS (9 runs)", "identify", worst_m, "%", "<= 5"))
    figs.append(figure("torque data: worst |I error|, batch LS (9 runs)", "identify", worst_i, "%", "<= 15"))
    figs.append(
        figure(
            "torque data: worst |m error|, online RLS at run end",
            "identify",
            max(abs(r["m_rls_err_pct"]) for r in runs),
            "%",
        )
    )
    figs.append(
        figure(
            "torque data: worst |I error|, online RLS at run end",
            "identify",
            max(abs(r["I_rls_err_pct"]) for r in runs),
            "%",
        )
    )
    figs.append(
        figure("torque data: excite runs judged exciting", "identify", sum(r["excited"] for r in runs), "of 9", ">= 9")
    )
    cfg = SimConfig(trajectory=Circle(), duration_s=90.0, mass=MassSchedule.constant(14.0))
    path = tmp / "circle.jsonl"
    ci.write_sim_record(simulate(cfg), path, noise_std_m_s=0.005, seed=1)
    fit = ci.identify(ci.load(path))
    figs.append(
        figure("constant-speed circle judged exciting (paper IC, 90 s)", "identify", float(fit.excited), "bool", "== 0")
    )
    return figs, runs


async def _fake_servo(mass: float, seed: int, path: Path, duration: float) -> None:
    import json
    import math

    import numpy as np

    from p3dx_rt.drivers import fake as fr
    from p3dx_rt.drivers.client import ArcosClient

    loop = asyncio.get_running_loop()
    robot = fr.FakeRobot(fr.FakeRobotConfig(mass=str(mass), seed=seed, odom_noise=0.002), clock=loop.time)
    name = f"bench-{seed}-{mass}"
    server = fr.FakeRobotServer(robot)
    fr.register(name, server)
    lines = []
    client = ArcosClient(f"fake://{name}", clock=loop.time)
    client.on_state.append(
        lambda st: lines.append(
            json.dumps({"key": "p3dx/b/odom", "payload": {"t": st.t, "v": st.v, "omega": st.omega}})
        )
    )
    rng = np.random.default_rng(seed)
    try:
        await client.connect()
        await client.enable_motors(True)
        t0 = loop.time()
        while (tt := loop.time() - t0) < duration:
            v = round(1000 * (0.25 + 0.15 * math.sin(2 * math.pi * tt / 6) + 0.03 * rng.normal()))
            w = round(math.degrees(0.5 * math.sin(2 * math.pi * tt / 9) + 0.1 * rng.normal()))
            client.set_velocity(v, w)
            lines.append(
                json.dumps(
                    {
                        "key": "p3dx/b/telemetry",
                        "payload": {"t": loop.time(), "state": "RUNNING", "command": {"v_mm_s": v, "omega_deg_s": w}},
                    }
                )
            )
            await asyncio.sleep(0.3)
    finally:
        await client.disconnect()
        fr.unregister(name)
        await server.aclose()
    path.write_text("\n".join(lines) + "\n")


def servo_rows(tmp: Path, duration: float) -> tuple[list[dict], list[dict]]:
    from p3dx_rt.services.cli import cmd_identify as ci
    from p3dx_rt.services.cli.cmd_calibrate import run_virtual

    runs = []
    for mass in (12.0, 16.0):
        path = tmp / f"s{mass}.jsonl"
        run_virtual(functools.partial(_fake_servo, mass, 1, path, duration))
        f = ci.identify(ci.load(path))
        row = {"mass_kg": mass, **f.as_json(), "v_accel": f.v.accel, "w_accel": f.w.accel}
        runs.append({k: (None if isinstance(v, float) and v != v else v) for k, v in row.items()})  # NaN -> null
    lo, hi = runs
    gap = (hi["v_tau_s"] - hi["v_tau_s_ci95"]) - (lo["v_tau_s"] + lo["v_tau_s_ci95"])
    figs = [
        figure("servo data (fake): v_tau at 12 kg", "identify", lo["v_tau_s"] * 1000, "ms"),
        figure("servo data (fake): v_tau at 16 kg", "identify", hi["v_tau_s"] * 1000, "ms"),
        figure(
            "servo data (fake): gap between the 95 % intervals (16 kg low - 12 kg high)",
            "identify",
            gap * 1000,
            "ms",
            "> 0",
        ),
        figure("servo data (fake): w_tau 16 kg / 12 kg", "identify", hi["w_tau_s"] / lo["w_tau_s"], "ratio"),
    ]
    return figs, runs


def umbmark_rows(runs: int) -> tuple[list[dict], list[dict]]:
    from p3dx_rt.services.cli import cmd_calibrate as cal

    out = []
    for seed in (1, 2, 3):

        async def main(seed: int = seed) -> dict:
            loop = asyncio.get_running_loop()
            return await cal.umbmark(
                f"fake://?seed={seed}&wheel_diameter_mismatch=0.01&wheelbase_error=0.02&odom_noise=0.003",
                side=2.0,
                runs=runs,
                truth_kind="fake",
                apply=True,
                speed=0.3,
                turn_speed=40.0,
                clock=loop.time,
                log=lambda s: None,
            )

        t0 = time.perf_counter()
        r = cal.run_virtual(main)
        out.append(
            {
                "seed": seed,
                **{k: v for k, v in r.items() if not k.startswith("_")},
                "ratio": r["e_max_before_mm"] / r["e_max_after_mm"],
                "wall_s": time.perf_counter() - t0,
            }
        )
    figs = [
        figure(
            "UMBmark on the fake (1 % / 2 %): E_max before, worst seed",
            "calibrate",
            max(r["e_max_before_mm"] for r in out),
            "mm",
        ),
        figure(
            "UMBmark on the fake: E_max after, worst seed", "calibrate", max(r["e_max_after_mm"] for r in out), "mm"
        ),
        figure(
            "UMBmark on the fake: E_max reduction, worst seed", "calibrate", min(r["ratio"] for r in out), "x", ">= 5"
        ),
    ]
    return figs, out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0, help="torque runs, s")
    ap.add_argument("--servo-duration", type=float, default=60.0, help="fake servo runs, s")
    ap.add_argument("--runs", type=int, default=5, help="UMBmark runs per direction")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        f1, torque = torque_rows(tmp, a.duration)
        f2, servo = servo_rows(tmp, a.servo_duration)
    f3, umb = umbmark_rows(a.runs)
    path = write_results("identify", f1 + f2 + f3, {"torque_runs": torque, "servo_runs": servo, "umbmark_runs": umb})
    for f in f1 + f2 + f3:
        print(
            f"{f['name']}: {f['value']:.4g} {f['unit']}"
            + (f"  (goal {f['goal']}: {'ok' if f['pass'] else 'FAIL'})" if f["goal"] else "")
        )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
