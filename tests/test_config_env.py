"""The environment's part of the config: strict booleans, what it changed, and the guard switched off.

A tired operator's `export P3DX_RT_SAFETY__COLLISION__ENABLED=0` (meaning "keep it"? "off"?) must
not guess; a guard turned off must be heard at start, seen in `status` and in `config check`.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from support import wait_for

from p3dx_rt.config import ConfigError, effective_toml, load_config

CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]
GUARD = "P3DX_RT_SAFETY__COLLISION__ENABLED"


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for k in list(os.environ):
        if k.upper().startswith("P3DX_RT_"):
            monkeypatch.delenv(k)


@pytest.mark.parametrize("text", ["0", "1", "yes", "no", "on", "off", "", " ", "ture", "t", "disabled"])
def test_an_environment_boolean_other_than_true_or_false_is_refused(monkeypatch, text: str) -> None:
    monkeypatch.setenv(GUARD, text)
    with pytest.raises(ConfigError) as e:
        load_config()
    msg = str(e.value)
    assert GUARD in msg and "safety.collision.enabled" in msg and "true or false" in msg and repr(text) in msg


@pytest.mark.parametrize(("text", "value"), [("false", False), ("FALSE", False), ("False", False), ("true", True)])
def test_true_and_false_in_any_case_are_accepted(monkeypatch, text: str, value: bool) -> None:
    monkeypatch.setenv(GUARD, text)
    assert load_config().safety.collision.enabled is value


def test_a_lower_case_variable_name_is_held_to_the_same_rule(monkeypatch) -> None:
    monkeypatch.setenv(GUARD.lower(), "no")
    with pytest.raises(ConfigError, match="true or false"):
        load_config()


@pytest.mark.parametrize("payload", ['{"collision": {"enabled": 0}}', '{"collision": {"enabled": "yes"}}'])
def test_a_section_given_as_json_is_held_to_the_same_rule(monkeypatch, payload: str) -> None:
    monkeypatch.setenv("P3DX_RT_SAFETY", payload)
    with pytest.raises(ConfigError, match="safety.collision.enabled takes true or false"):
        load_config()


def test_other_booleans_are_strict_too(monkeypatch) -> None:
    monkeypatch.setenv("P3DX_RT_LOOP__PHASE_LOCK", "1")
    with pytest.raises(ConfigError, match="P3DX_RT_LOOP__PHASE_LOCK"):
        load_config()


def test_what_the_environment_changed_is_recorded_with_old_and_new(tmp_path: Path, monkeypatch) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[loop]\nperiod_s = 0.2\n[safety.collision]\nclearance_m = 0.3\n")
    monkeypatch.setenv(GUARD, "false")
    monkeypatch.setenv("P3DX_RT_LOOP__PERIOD_S", "0.1")
    monkeypatch.setenv("P3DX_RT_ROBOT_ID", "p3dx")  # the default again: set, but changes nothing
    c = load_config(f)
    got = {ch.variable: (ch.setting, ch.old, ch.new) for ch in c.env_changes()}
    assert got == {
        GUARD: ("safety.collision.enabled", True, False),
        "P3DX_RT_LOOP__PERIOD_S": ("loop.period_s", 0.2, 0.1),
    }
    o = c.origins()
    assert o["loop.period_s"] == "environment" and o["safety.collision.clearance_m"] == "file"
    assert o["limits.max_speed_m_s"] == "default" and o["robot_id"] == "environment"
    assert load_config(f, robot_id="r2").origins()["robot_id"] == "override"


def test_the_guard_off_shows_in_the_summary_that_status_publishes(monkeypatch) -> None:
    monkeypatch.setenv(GUARD, "false")
    s = load_config().summary()
    json.dumps(s)
    assert s["safety"]["collision"]["enabled"] is False
    assert s["origins"]["safety.collision.enabled"] == "environment"
    assert s["environment"] == [{"variable": GUARD, "setting": "safety.collision.enabled", "old": True, "new": False}]
    assert len(s["warnings"]) == 1 and "collision guard is OFF" in s["warnings"][0] and GUARD in s["warnings"][0]
    # on by default: no warning, nothing from the environment
    monkeypatch.delenv(GUARD)
    s = load_config().summary()
    assert s["warnings"] == [] and s["environment"] == [] and s["origins"] == {}


def test_one_direction_off_in_the_file_is_a_warning_naming_the_file(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[safety.collision]\nrear = false\n")
    (w,) = load_config(f).warnings()
    assert "backward" in w and "config file" in w


def test_effective_toml_loads_back_to_the_same_config(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv(GUARD, "false")
    c = load_config()
    text = effective_toml(c)
    assert f"enabled = false  # environment: {GUARD} (was true)" in text
    tomllib.loads(text)
    monkeypatch.delenv(GUARD)
    f = tmp_path / "eff.toml"
    f.write_text(text)
    assert load_config(f) == c


def _check(path: Path, **env: str) -> subprocess.CompletedProcess[str]:
    e = {k: v for k, v in os.environ.items() if not k.upper().startswith("P3DX_RT_")} | env
    return subprocess.run([*CLI, "config", "check", str(path)], capture_output=True, text=True, timeout=60, env=e)


def test_config_check_prints_the_effective_config_and_what_the_environment_changed(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[loop]\nperiod_s = 0.2\n")
    r = _check(f, P3DX_RT_SAFETY__COLLISION__ENABLED="false", P3DX_RT_LOOP__PERIOD_S="0.1")
    assert r.returncode == 0, r.stderr
    assert f"{GUARD}: safety.collision.enabled true -> false" in r.stdout
    assert "P3DX_RT_LOOP__PERIOD_S: loop.period_s 0.2 -> 0.1" in r.stdout
    assert "[safety.collision]" in r.stdout and "period_s = 0.1  # environment" in r.stdout
    assert "collision guard is OFF" in r.stderr
    r = _check(f, P3DX_RT_SAFETY__COLLISION__ENABLED="0")
    assert r.returncode == 2 and "true or false" in r.stderr and r.stdout == ""
    r = _check(f)
    assert r.returncode == 0 and "the environment changed nothing" in r.stdout and "warning" not in r.stderr


async def test_the_service_logs_the_guard_off_at_start_and_status_shows_it(monkeypatch, caplog) -> None:
    from p3dx_rt.services.runtime.robot_service import RobotService
    from p3dx_rt.services.runtime.sdnotify import SdNotifier

    monkeypatch.setenv(GUARD, "FALSE")
    cfg = load_config(port="fake://", loop={"period_s": 0.1})
    svc = RobotService(cfg, notifier=SdNotifier({}))
    with caplog.at_level(logging.WARNING, logger="p3dx_rt.service"):
        task = asyncio.create_task(svc.run())
        try:
            await wait_for(lambda: any("collision guard is OFF" in r.getMessage() for r in caplog.records), 5)
            st = svc.status()
            assert st["config"]["safety"]["collision"]["enabled"] is False
            assert any(GUARD in w for w in st["config"]["warnings"])
        finally:
            svc.request_shutdown()
            await asyncio.wait_for(task, 5)
