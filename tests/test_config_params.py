"""`[robot]`, `[servo]`, `[odometry]`: what identify and UMBmark print goes into the config and takes effect.

The snippets come from the tools' own functions (`cmd_identify.snippet`, `cmd_calibrate.config_section`)
on real fits; `config check` must accept them as they are, the service must use them (the
controller's model, the fake's servo ramps, the robot's odometry constants on connect) and
`status()["config"]` must say where each value came from.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support import start_service, wait_for
from test_identify import _servo_data, _synthetic

from p3dx_rt.config import ConfigError, load_config
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer
from p3dx_rt.identify import fit_servo, fit_torque, simulate_servo_axis
from p3dx_rt.services.cli.cmd_calibrate import config_section
from p3dx_rt.services.cli.cmd_identify import snippet

CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for k in list(os.environ):
        if k.upper().startswith("P3DX_RT_"):
            monkeypatch.delenv(k)


def _torque_snippet() -> tuple[str, object]:
    fit = fit_torque(*_synthetic(noise=0.002), wheel_radius_m=0.0825, axle_distance_m=0.5)
    return snippet(fit, "run.jsonl"), fit


def _servo_snippet() -> tuple[str, object]:
    ct, cu, mt, y = _servo_data(tau=0.07, gain=0.97)
    cw = 0.5 * np.sin(2 * np.pi * ct / 9)
    yw = simulate_servo_axis(ct, cw, mt, gain=1.0, tau=0.03, dead_time=0.0, accel=1.7, y0=0.0)
    fit = fit_servo(ct, cu, cw, mt, y, yw)
    return snippet(fit, "servo.jsonl"), fit


def _umbmark_snippet() -> str:
    result = {"e_max_before_mm": 41.2, "e_max_after_mm": 6.3, "ticks_mm": 130, "drift_factor": 27, "rev_count": 16470}
    return config_section(result, 2.0, 5)


def _check(path: Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("P3DX_RT_")}
    return subprocess.run([*CLI, "config", "check", str(path)], capture_output=True, text=True, timeout=60, env=env)


def test_config_check_accepts_exactly_what_the_tools_write(tmp_path: Path) -> None:
    robot, tfit = _torque_snippet()
    servo, sfit = _servo_snippet()
    odo = _umbmark_snippet()
    f = tmp_path / "identified.toml"
    f.write_text(robot + servo + odo)
    r = _check(f)
    assert r.returncode == 0, r.stderr
    c = load_config(f)
    assert c.robot.mass_kg == pytest.approx(tfit.m_kg, rel=1e-3)  # type: ignore[attr-defined]
    assert c.robot.inertia_kgm2 == pytest.approx(tfit.I_kg_m2, rel=1e-3)  # type: ignore[attr-defined]
    assert c.servo.v_tau_s == pytest.approx(sfit.v.tau_s, rel=1e-3)  # type: ignore[attr-defined]
    assert c.odometry.ticks_mm == 130 and c.odometry.drift_factor == 27 and c.odometry.rev_count == 16470
    assert "mass_kg = " in r.stdout and "# file" in r.stdout


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[servo]\nv_tau_s = nan\n", "servo.v_tau_s"),
        ("[robot]\nmass_kg = inf\n", "robot.mass_kg"),
        ("[robot]\nmass_kg = -3.0\n", "robot.mass_kg"),
        ("[robot]\nmass = 10.0\n", "robot.mass"),
        ("[servo]\nrot_accel_deg_s2 = 5730\n", "servo.rot_accel_deg_s2"),
        ("[odometry]\nticks_mm = 0\n", "odometry.ticks_mm"),
        ("[odometry]\ndrift_factor = 1.5\n", "odometry.drift_factor"),
        ('[servo]\napply_to_fake = "yes"\n', "servo.apply_to_fake"),
    ],
)
def test_bad_parameters_are_refused_with_the_key_named(tmp_path: Path, text: str, needle: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        load_config(f)
    assert _check(f).returncode == 2


def test_the_controller_uses_the_identified_model(tmp_path: Path) -> None:
    from p3dx_rt.services.runtime.robot_service import _default_controller

    f = tmp_path / "c.toml"
    f.write_text("[robot]\nmass_kg = 16.0\ninertia_kgm2 = 0.1\n")
    ctl, _ = _default_controller(load_config(f))
    base, _ = _default_controller(load_config())
    r, d = 0.0825, 0.5
    assert ctl.pi_n == pytest.approx(1 / (16.0 * r)) and ctl.alpha_n == pytest.approx(d / (2 * 0.1 * r))
    assert base.pi_n == pytest.approx(1 / (10.0 * r))  # the nominal P3-DX without the section


def test_the_fake_runs_with_the_servo_ramps_only_when_asked(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[servo]\ntrans_accel_m_s2 = 0.45\nrot_accel_deg_s2 = 120\n")
    assert load_config(f).port == "fake://"  # not asked: the fake keeps its own
    f.write_text("[servo]\ntrans_accel_m_s2 = 0.45\nrot_accel_deg_s2 = 120\napply_to_fake = true\n")
    c = load_config(f)
    assert "trans_accel=450" in c.port and "rot_accel=120" in c.port
    assert c.summary()["parameters"]["fake_servo"] == c.port
    # what the URL says itself wins; a real robot's port is left alone
    assert "trans_accel=200" in load_config(f, port="fake://?trans_accel=200").port
    assert load_config(f, port="tcp://127.0.0.1:8101").port == "tcp://127.0.0.1:8101"


async def test_the_in_process_fake_robot_is_built_with_the_configured_ramp(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[loop]\nperiod_s = 0.1\n[servo]\ntrans_accel_m_s2 = 0.6\napply_to_fake = true\n")
    r = await start_service(load_config(f))
    try:
        tr = r.svc.client.transport  # type: ignore[union-attr]
        assert tr.robot.config.trans_accel == 600
    finally:
        await r.close()


async def test_odometry_constants_reach_the_robot_on_connect_and_status_names_their_origin(
    tmp_path: Path, monkeypatch
) -> None:
    robot = FakeRobot(FakeRobotConfig(seed=1))
    server = FakeRobotServer(robot)
    host, port = await server.serve_tcp("127.0.0.1", 0)
    f = tmp_path / "c.toml"
    f.write_text(_torque_snippet()[0] + _umbmark_snippet() + "[loop]\nperiod_s = 0.1\n")
    monkeypatch.setenv("P3DX_RT_ODOMETRY__DRIFT_FACTOR", "-12")
    r = await start_service(load_config(f, port=f"tcp://{host}:{port}"))
    try:
        await wait_for(lambda: robot.odometry.rev_count == 16470, timeout=3)
        assert robot.odometry.ticks_mm == 130 and robot.odometry.drift_factor == -12
        p = r.svc.status()["config"]["parameters"]
        assert p["odometry"]["ticks_mm"] == {"value": 130, "from": "file"}
        assert p["odometry"]["drift_factor"] == {"value": -12, "from": "environment"}
        assert p["model"]["mass_kg"]["from"] == "file" and p["model"]["wheel_radius_m"]["from"] == "default"
        assert p["odometry_sent_on_connect"] == ["TICKSMM", "DRIFTFACTOR", "REVCOUNT"]
    finally:
        await r.close()
        await server.aclose()


async def test_without_an_odometry_section_the_robot_keeps_its_own_constants() -> None:
    robot = FakeRobot(FakeRobotConfig(seed=1))
    before = (robot.odometry.ticks_mm, robot.odometry.drift_factor, robot.odometry.rev_count)
    server = FakeRobotServer(robot)
    host, port = await server.serve_tcp("127.0.0.1", 0)
    r = await start_service(load_config(port=f"tcp://{host}:{port}", loop={"period_s": 0.1}))
    try:
        await asyncio.sleep(0.3)
        assert (robot.odometry.ticks_mm, robot.odometry.drift_factor, robot.odometry.rev_count) == before
    finally:
        await r.close()
        await server.aclose()
