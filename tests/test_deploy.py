"""deploy/: the systemd unit (content always; `systemd-analyze verify` when the tool exists),
the udev rule, the example config and the install script."""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from p3dx_rt.config import load_config

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
UNIT = DEPLOY / "p3dx-rt.service"


def unit_sections() -> dict[str, dict[str, list[str]]]:
    """Parse the unit by hand: systemd allows repeated keys (DeviceAllow=...)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for raw in UNIT.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            out.setdefault(section, {})
            continue
        assert section is not None, f"key outside a section: {line}"
        key, _, value = line.partition("=")
        out[section].setdefault(key.strip(), []).append(value.strip())
    return out


def test_unit_content() -> None:
    u = unit_sections()
    svc = u["Service"]
    assert svc["Type"] == ["notify"]
    assert svc["Restart"] == ["on-failure"]
    wd = svc["WatchdogSec"][0]
    assert wd.isdigit() and int(wd) >= 2  # >= 2 x the longest loop period (1 s)
    assert svc["User"] == ["p3dx-rt"] and "dialout" in svc["SupplementaryGroups"][0].split()
    assert svc["NoNewPrivileges"] == ["yes"] and svc["ProtectSystem"] == ["strict"]
    assert svc["DevicePolicy"] == ["closed"]
    assert "/dev/p3dx rw" in svc["DeviceAllow"]
    assert svc["ExecStart"][0].split()[1:3] == ["run", "--config"]
    assert svc["KillSignal"] == ["SIGTERM"]
    assert int(svc["TimeoutStopSec"][0]) >= 2
    assert u["Install"]["WantedBy"] == ["multi-user.target"]
    text = UNIT.read_text()
    # optional RT scheduling is documented in the unit, off by default
    assert "#CPUSchedulingPolicy=fifo" in text and "#LimitRTPRIO=" in text


def test_unit_verifies_with_systemd_analyze_or_content_is_complete(tmp_path: Path) -> None:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        # no systemd here: the unit must at least parse as INI with the sections systemd needs
        cp = configparser.ConfigParser(strict=False, interpolation=None)
        cp.read_string(UNIT.read_text())
        assert {"Unit", "Service", "Install"} <= set(cp.sections())
        return
    # verify checks that ExecStart exists: point it at this venv's entry point
    exe = Path(sys.executable).parent / "p3dx-rt"
    assert exe.exists()
    unit = tmp_path / "p3dx-rt.service"
    unit.write_text(UNIT.read_text().replace("/opt/p3dx-rt/venv/bin/p3dx-rt", str(exe)))
    r = subprocess.run([tool, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    problems = [ln for ln in (r.stdout + r.stderr).splitlines() if "p3dx-rt.service" in ln]
    assert problems == [], problems


def test_udev_rule_gives_a_stable_name() -> None:
    rules = [
        ln for ln in (DEPLOY / "99-p3dx-rt.rules").read_text().splitlines() if ln.strip() and not ln.startswith("#")
    ]
    assert rules
    for ln in rules:
        assert 'SUBSYSTEM=="tty"' in ln and 'SYMLINK+="p3dx"' in ln and 'GROUP="dialout"' in ln


def test_example_config_is_valid_and_targets_the_udev_name() -> None:
    cfg = load_config(DEPLOY / "config.example.toml")
    assert cfg.port.startswith("serial:///dev/p3dx")


def test_install_script_dry_run() -> None:
    r = subprocess.run(
        ["bash", str(DEPLOY / "install.sh"), "--dry-run", "--no-start"], capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 0, r.stderr
    out = r.stdout
    for step in ("useradd", "dialout", "config check", "99-p3dx-rt.rules", "systemctl enable p3dx-rt.service"):
        assert step in out, step
    assert "--now" not in out


def test_config_cli_check_and_example(tmp_path: Path) -> None:
    exe = [sys.executable, "-m", "p3dx_rt.services.cli"]
    ex = subprocess.run([*exe, "config", "example"], capture_output=True, text=True, timeout=30)
    assert ex.returncode == 0 and "[loop]" in ex.stdout
    good = tmp_path / "good.toml"
    good.write_text(ex.stdout)
    ok = subprocess.run([*exe, "config", "check", str(good)], capture_output=True, text=True, timeout=30)
    assert ok.returncode == 0 and "OK" in ok.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop]\nperiod_s = 3\n[limits]\nmax_sped = 1\n")
    r = subprocess.run([*exe, "config", "check", str(bad)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert "loop.period_s" in r.stderr and "limits.max_sped" in r.stderr


@pytest.mark.parametrize("path", ["install.sh"])
def test_scripts_are_executable(path: str) -> None:
    assert (DEPLOY / path).stat().st_mode & 0o111


def test_the_mesh_configs_are_what_make_mesh_writes_from_the_single_router() -> None:
    """The mesh keeps the single router's ACL: a rule changed there and not re-generated here fails."""
    import importlib.util

    mesh = Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "mesh"
    spec = importlib.util.spec_from_file_location("make_mesh", mesh / "make-mesh.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    for name, text in mod.files().items():
        assert (mesh / name).read_text() == text, f"{name} is stale: run deploy/zenoh/mesh/make-mesh.py"


def _acl(name: str) -> dict:
    import json

    import zenoh

    return json.loads(str(zenoh.Config.from_file(str(DEPLOY / "zenoh" / name))))["access_control"]


def test_usrpwd_and_tls_routers_have_one_acl_and_it_names_every_ros2_command() -> None:
    """router.json5 and router-tls.json5 differ only in how subjects are matched; the operator's
    ROS 2 rules cover exactly the ROS 2 command topics and services of the command-key table, and
    the viewer's policy has none of them."""
    from p3dx_rt.services.zenoh.command_keys import COMMAND_KEYS

    a, b = _acl("router.json5"), _acl("router-tls.json5")
    assert a["rules"] == b["rules"] and a["policies"] == b["policies"]
    rules = {r["id"]: r for r in a["rules"]}
    ros2_names = {row.key.split("/")[1] for row in COMMAND_KEYS if row.key.startswith("**/")}
    granted = {k.split("/")[2] for rid in ("ros2-send-cmd-vel", "ros2-call-services") for k in rules[rid]["key_exprs"]}
    assert granted == ros2_names
    viewer = next(p for p in a["policies"] if p["id"] == "viewer-policy")["rules"]
    for rid in viewer:
        r = rules[rid]
        assert r["flows"] != ["ingress"] or not {"put", "query", "liveliness_token"} & set(r["messages"]), rid
