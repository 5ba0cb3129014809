"""Batch identification: known answers on synthetic data, the simulator's torque runs, the fake's servo."""

from __future__ import annotations

import asyncio
import functools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from p3dx_rt.excitation import Excite
from p3dx_rt.identify import IdentifyError, fit_servo, fit_torque, linear_ls, participation, simulate_servo_axis
from p3dx_rt.params import MassSchedule, RobotParams
from p3dx_rt.services.cli import cmd_identify as ci
from p3dx_rt.services.cli import main
from p3dx_rt.sim import SimConfig, simulate
from p3dx_rt.trajectories import Circle, parse_trajectory

P = RobotParams()
TORQUE_KEYS = {
    "model",
    "m_kg",
    "m_kg_ci95",
    "I_kg_m2",
    "I_kg_m2_ci95",
    "alpha",
    "alpha_ci95",
    "pi",
    "pi_ci95",
    "residual",
    "excited",
    "samples",
}
SERVO_KEYS = {
    "model",
    "v_gain",
    "v_gain_ci95",
    "v_tau_s",
    "v_tau_s_ci95",
    "w_gain",
    "w_gain_ci95",
    "w_tau_s",
    "w_tau_s_ci95",
    "dead_time_s",
    "dead_time_s_ci95",
    "residual",
    "excited",
    "samples",
}


def test_linear_ls_known_answer_and_refusals() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=500)
    fit = linear_ls(x, 3.0 * x + 0.01 * rng.normal(size=500))
    assert fit.theta[0] == pytest.approx(3.0, abs=3 * fit.ci95[0]) and fit.ci95[0] < 0.01
    with pytest.raises(IdentifyError, match="never moved"):
        linear_ls(np.zeros(50), np.ones(50))
    with pytest.raises(IdentifyError, match="too few"):
        linear_ls([1.0, 2.0], [1.0, 2.0])
    with pytest.raises(IdentifyError, match="non-finite"):
        linear_ls([1.0, math.nan, 2.0, 3.0], [1.0, 2.0, 3.0, 4.0])


def test_participation_tells_a_transient_from_a_persistent_signal() -> None:
    assert participation(np.sin(np.linspace(0, 60, 600))) > 350
    assert participation(np.r_[np.ones(5), 1e-4 * np.ones(595)]) < 6


def _synthetic(n: int = 400, alpha: float = 35.0, pi: float = 0.85, noise: float = 0.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    T = 0.3
    ua, up = 0.02 * rng.normal(size=n), 0.1 * rng.normal(size=n)
    w = np.concatenate([[0.0], np.cumsum(T * alpha * ua[:-1])])
    v = np.concatenate([[0.2], 0.2 + np.cumsum(T * pi * up[:-1])])
    return T * np.arange(n), v + noise * rng.normal(size=n), w + noise * rng.normal(size=n), ua, up


def test_torque_fit_exact_data_gives_the_parameters() -> None:
    f = fit_torque(*_synthetic(), wheel_radius_m=P.wheel_radius_m, axle_distance_m=P.axle_distance_m)
    assert f.alpha == pytest.approx(35.0, rel=1e-9) and f.pi == pytest.approx(0.85, rel=1e-9)
    assert f.m_kg == pytest.approx(1 / (0.85 * P.wheel_radius_m))
    assert f.I_kg_m2 == pytest.approx(P.axle_distance_m / (2 * 35.0 * P.wheel_radius_m))
    assert f.excited and f.residual < 1e-9 and set(f.as_json()) == TORQUE_KEYS


def test_torque_intervals_cover_the_truth_under_noise() -> None:
    hits = 0
    for seed in range(20):
        f = fit_torque(*_synthetic(noise=0.004, seed=seed), wheel_radius_m=0.0825, axle_distance_m=0.5)
        hits += abs(f.pi - 0.85) <= f.pi_ci95
    assert hits >= 16  # 95 % intervals, HAC on differenced noise: not wildly optimistic


def test_torque_fit_refuses_bad_data() -> None:
    t, v, w, ua, up = _synthetic()
    with pytest.raises(IdentifyError, match="same length"):
        fit_torque(t, v[:-1], w, ua, up, wheel_radius_m=0.0825, axle_distance_m=0.5)
    with pytest.raises(IdentifyError, match="not positive"):
        fit_torque(t, v, w, -ua, up, wheel_radius_m=0.0825, axle_distance_m=0.5)
    with pytest.raises(IdentifyError, match="usable"):
        fit_torque(t[:5], v[:5], w[:5], ua[:5], up[:5], wheel_radius_m=0.0825, axle_distance_m=0.5)


def _sim_record(tmp_path: Path, traj: object, mass: float, seed: int, duration: float = 120.0) -> Path:
    cfg = SimConfig(trajectory=traj, duration_s=duration, mass=MassSchedule.constant(mass), ic="reference-rest")
    path = tmp_path / f"run{mass}-{seed}.jsonl"
    assert ci.write_sim_record(simulate(cfg), path, noise_std_m_s=0.005, seed=seed)
    return path


@pytest.mark.parametrize(("mass", "seed"), [(12.0, 1), (16.0, 2)])
def test_simulator_excite_run_gives_mass_and_inertia(tmp_path: Path, mass: float, seed: int) -> None:
    f = ci.identify(ci.load(_sim_record(tmp_path, Excite(), mass, seed)))
    assert f.excited
    assert f.m_kg == pytest.approx(mass, rel=0.05)
    assert f.I_kg_m2 == pytest.approx(P.inertia_for_mass(mass), rel=0.15)


def test_constant_speed_circle_is_not_exciting_and_says_what_to_drive(tmp_path: Path) -> None:
    f = ci.identify(ci.load(_sim_record(tmp_path, Circle(), 14.0, 3, duration=90.0)))
    assert not f.excited
    assert any("excite" in n for n in f.notes) and any("interval" in n for n in f.notes)


def test_torque_model_is_refused_for_velocity_set_point_data(tmp_path: Path) -> None:
    path = tmp_path / "svc.jsonl"
    path.write_text(
        "".join(
            json.dumps(
                {
                    "t_rx": 0,
                    "key": "p3dx/r1/telemetry",
                    "payload": {"t": 0.3 * k, "state": "RUNNING", "command": {"v_mm_s": 100, "omega_deg_s": 0}},
                }
            )
            + "\n"
            for k in range(5)
        )
    )
    with pytest.raises(IdentifyError, match="not identifiable from velocity set-points"):
        ci.identify(ci.load(path), model="torque")


def _servo_data(seed: int = 0, tau: float = 0.07, gain: float = 1.0, accel: float = 0.3):
    rng = np.random.default_rng(seed)
    ct = np.arange(0, 35, 0.3)
    cu = np.round(1000 * (0.3 + 0.2 * np.sin(2 * np.pi * ct / 7) + 0.05 * rng.normal(size=ct.size))) / 1000
    mt = np.arange(0.05, 35, 0.1)
    y = simulate_servo_axis(ct, cu, mt, gain=gain, tau=tau, dead_time=0.0, accel=accel, y0=0.0)
    return ct, cu, mt, y + 0.002 * rng.normal(size=mt.size)


def test_servo_fit_recovers_gain_lag_and_ramp() -> None:
    ct, cu, mt, y = _servo_data(tau=0.07, gain=0.97)
    cw = 0.5 * np.sin(2 * np.pi * ct / 9)
    yw = simulate_servo_axis(ct, cw, mt, gain=1.0, tau=0.03, dead_time=0.0, accel=1.7, y0=0.0)
    f = fit_servo(ct, cu, cw, mt, y, yw)
    assert f.v.gain == pytest.approx(0.97, abs=0.005)
    assert f.v.tau_s == pytest.approx(0.07, abs=0.02)
    assert f.v.accel == pytest.approx(0.3, rel=0.03)
    assert set(f.as_json()) == SERVO_KEYS
    assert any("not identifiable" in n for n in f.notes)


def test_servo_fit_refuses_a_constant_set_point() -> None:
    ct, cu, mt, y = _servo_data()
    with pytest.raises(IdentifyError, match="never changes"):
        fit_servo(ct, np.full_like(cu, 0.3), cu, mt, y, y)


async def _drive_fake(mass: float, seed: int, path: Path, duration: float) -> None:
    """Velocity set-points every 0.3 s (as the service writes them), recorded like `client record`."""
    from p3dx_rt.drivers import fake as fr
    from p3dx_rt.drivers.client import ArcosClient

    loop = asyncio.get_running_loop()
    robot = fr.FakeRobot(fr.FakeRobotConfig(mass=str(mass), seed=seed, odom_noise=0.002), clock=loop.time)
    name = f"ident-{seed}-{mass}"
    server = fr.FakeRobotServer(robot)
    fr.register(name, server)
    lines: list[str] = []

    def put(kind: str, payload: dict) -> None:
        lines.append(json.dumps({"t_rx": 0.0, "key": f"p3dx/r1/{kind}", "payload": payload}))

    client = ArcosClient(f"fake://{name}", clock=loop.time)
    client.on_state.append(lambda st: put("odom", {"t": st.t, "v": st.v, "omega": st.omega}))
    rng = np.random.default_rng(seed)
    try:
        await client.connect()
        await client.enable_motors(True)
        t0 = loop.time()
        while (tt := loop.time() - t0) < duration:
            v = round(1000 * (0.25 + 0.15 * math.sin(2 * math.pi * tt / 6) + 0.03 * rng.normal()))
            w = round(math.degrees(0.5 * math.sin(2 * math.pi * tt / 9) + 0.1 * rng.normal()))
            client.set_velocity(v, w)
            put("telemetry", {"t": loop.time(), "state": "RUNNING", "command": {"v_mm_s": v, "omega_deg_s": w}})
            await asyncio.sleep(0.3)
    finally:
        await client.disconnect()
        fr.unregister(name)
        await server.aclose()
    path.write_text("\n".join(lines) + "\n")


def test_fake_robot_servo_lag_grows_with_payload(tmp_path: Path) -> None:
    from p3dx_rt.services.cli.cmd_calibrate import run_virtual

    fits = {}
    for mass in (12.0, 16.0):
        path = tmp_path / f"fake{mass}.jsonl"
        # 20 s of simulated driving: the intervals already stand apart by more than their widths
        # (tau 0.021 +- 0.002 s against 0.036 +- 0.005 s); a longer run costs CPU, not certainty
        run_virtual(functools.partial(_drive_fake, mass, 1, path, 20.0))
        fits[mass] = ci.identify(ci.load(path))
        assert fits[mass].v.gain == pytest.approx(1.0, abs=0.02)
    light, heavy = fits[12.0].v, fits[16.0].v
    assert heavy.tau_s > light.tau_s
    assert heavy.tau_s - heavy.tau_s_ci95 > light.tau_s + light.tau_s_ci95  # intervals do not overlap


def test_cli_identify_json_and_snippet(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = tmp_path / "run.jsonl"
    assert (
        main(
            [
                "simulate",
                "--trajectory",
                "excite",
                "--mass",
                "14",
                "--duration",
                "60",
                "--ic",
                "reference-rest",
                "--record",
                str(rec),
                "--noise",
                "0.005",
                "--seed",
                "1",
                "--no-plots",
                "--quiet",
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 0
    )
    snip = tmp_path / "snip.toml"
    assert main(["identify", str(rec), "--json", "--snippet", str(snip)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert set(d) == TORQUE_KEYS and d["model"] == "torque"
    assert d["m_kg"] == pytest.approx(14.0, rel=0.05)
    import tomllib

    assert tomllib.loads(snip.read_text())["robot"]["mass_kg"] == pytest.approx(d["m_kg"], rel=1e-3)


@pytest.mark.parametrize("content", ["", "not json\n", '{"key": "p3dx/r1/odom", "payload": {"t": 1}}\n'])
def test_cli_identify_bad_files_fail_cleanly(tmp_path: Path, content: str, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "bad.jsonl"
    p.write_text(content)
    assert main(["identify", str(p)]) == 1
    assert "no telemetry" in capsys.readouterr().err
    assert main(["identify", str(tmp_path / "missing.jsonl")]) == 1
    assert main(["identify", str(p), "--wheel-radius", "-1"]) == 2


def test_excite_trajectory_is_consistent_and_validated() -> None:
    tr = Excite(size=0.8, period=30.0).build()
    ts = np.linspace(0.0, 60.0, 6001)
    s = tr.sample_many(ts, unwrap=True)
    h = ts[1] - ts[0]
    assert np.max(np.abs(np.gradient(s[:, 0], h) - s[:, 3])[2:-2]) < 1e-4
    assert np.max(np.abs(np.gradient(s[:, 2], h) - s[:, 5])[2:-2]) < 1e-3
    one = tr.sample(12.34)
    assert np.allclose(one, tr.sample_many([12.34])[0])
    speed = np.hypot(s[:, 3], s[:, 4])
    assert speed.min() > 0.02 and speed.max() <= Excite(size=0.8, period=30.0).peak_speed() + 1e-9
    assert parse_trajectory({"type": "excite"}) == Excite()
    for bad in (
        {"type": "excite", "size": "1"},
        {"type": "excite", "size": 20, "period": 2},
        {"type": "excite", "speed_mod": 1.0},
        {"type": "excite", "wobble": 1},
    ):
        with pytest.raises(ValueError):
            parse_trajectory(bad)


def test_mcap_recording_is_read_by_topic(tmp_path: Path) -> None:
    from mcap.writer import Writer

    ct, cu, mt, y = _servo_data(seed=3, tau=0.05)
    cw = 0.4 * np.sin(2 * np.pi * ct / 8)
    yw = simulate_servo_axis(ct, cw, mt, gain=1.0, tau=0.02, dead_time=0.0, accel=1.7, y0=0.0)
    path = tmp_path / "run.mcap"
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("Telemetry", "jsonschema", b"{}")
        tel = w.register_channel("telemetry", "json", sid)
        odo = w.register_channel("p3dx/r1/odom", "json", sid)
        skip = w.register_channel("events", "json", sid)
        msgs = [
            (
                t,
                tel,
                {"t": t, "state": "RUNNING", "command": {"v_mm_s": round(1000 * u), "omega_deg_s": math.degrees(u2)}},
            )
            for t, u, u2 in zip(ct, cu, cw, strict=True)
        ]
        msgs += [(t, odo, {"t": t, "v": v, "omega": om}) for t, v, om in zip(mt, y, yw, strict=True)]
        msgs.append((1.0, skip, {"t": 1.0, "kind": "note"}))
        for t, ch, d in sorted(msgs, key=lambda m: m[0]):
            ns = int(t * 1e9)
            w.add_message(ch, log_time=ns, data=json.dumps(d).encode(), publish_time=ns)
        w.finish()
    data = ci.load(path)
    assert data["measured_from"] == "odom"
    f = ci.identify(data)
    assert f.v.gain == pytest.approx(1.0, abs=0.01) and f.v.tau_s == pytest.approx(0.05, abs=0.02)


@pytest.mark.parametrize(("x", "y", "th"), [(0.0, 0.0, 0.0), (1.5, -2.0, 2.5), (-3.0, 1.0, -3.1)])
def test_client_excite_starts_where_the_robot_stands(x: float, y: float, th: float) -> None:
    import argparse

    from p3dx_rt.services.cli import cmd_client as cc

    p = argparse.ArgumentParser()
    cc.add_arguments(p)
    args = p.parse_args(["excite", "--duration", "60", "--size", "0.8"])
    spec = cc.build_spec(args, {"service": {"pose": {"x": x, "y": y, "theta": th}}})
    r = parse_trajectory(spec).build().sample(0.0)
    assert (r.x, r.y) == pytest.approx((x, y), abs=1e-9)
    assert math.remainder(r.theta - th, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_cli_prints_no_snippet_for_a_run_it_calls_not_excited(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A constant-speed circle: the report says `excited: NO`; no `[robot]` section is printed or
    written; stderr says why and which run would excite the model."""
    rec = _sim_record(tmp_path, Circle(), 14.0, 3, duration=90.0)
    assert main(["identify", str(rec)]) == 0
    out, err = capsys.readouterr()
    assert "excited: NO" in out and "[robot]" not in out and "mass_kg" not in out
    assert "no [robot] snippet" in err and "interval" in err and "--trajectory excite" in err
    snip = tmp_path / "snip.toml"
    assert main(["identify", str(rec), "--snippet", str(snip)]) == 1
    assert not snip.exists() and "was not written" in capsys.readouterr().err
    assert main(["identify", str(rec), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["excited"] is False


def _servo_fit(excited: bool) -> object:
    from p3dx_rt.identify import AxisFit, ServoFit

    def axis(name: str) -> AxisFit:
        return AxisFit(name, 1.0, 0.01, 0.05, float("nan"), 0.0, float("nan"), 1.7, 0.1, 0.01, 100, 3.0, True)

    notes = [] if excited else ["v: the set-point changed substantially only ~3 times", "not exciting enough: ..."]
    return ServoFit(axis("v"), axis("w"), 0.0, float("nan"), 0.1, 200, excited, notes)


def test_servo_snippet_is_withheld_when_not_excited() -> None:
    """No `rot_accel_deg_s2 = 5730` / `tau ... +- nan` from a run that says `excited: NO`."""
    assert ci.snippet(_servo_fit(excited=False), "x") is None
    assert "[servo]" in (ci.snippet(_servo_fit(excited=True), "x") or "")
    why = ci.no_snippet(_servo_fit(excited=False))
    assert "no [servo] snippet" in why and "only ~3 times" in why and "client --robot ID excite" in why
