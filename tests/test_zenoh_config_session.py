"""Which Zenoh session `p3dx-rt run` opens (`zenoh_config.session_plan`), and what it says about it.

No sockets here: these check the config that would be opened; tests/test_ros2_router.py opens it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from p3dx_rt.config import load_config
from p3dx_rt.services.zenoh import config as zc

CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]
NO_MCAST = ", scouting: { multicast: { enabled: false } }"


def plan(env: dict[str, str] | None = None, **over: object) -> zc.SessionPlan:
    return zc.session_plan(load_config(None, **over), env or {})


def get(cfg: zenoh.Config, key: str) -> object:
    return json.loads(cfg.get_json(key))


# ------------------------------------------------------------------ ZENOH_CONFIG_OVERRIDE syntax


def test_override_pairs_split_on_semicolons_outside_values() -> None:
    text = (
        'mode="client";connect/endpoints=["tcp/10.0.0.2:7447", "tcp/a;b:1"];'
        'scouting/gossip/autoconnect={router:[],peer:["peer"]};'
    )
    assert zc.parse_override(text) == [
        ("mode", '"client"'),
        ("connect/endpoints", '["tcp/10.0.0.2:7447", "tcp/a;b:1"]'),
        ("scouting/gossip/autoconnect", '{router:[],peer:["peer"]}'),
    ]


@pytest.mark.parametrize("bad", ["modepeer", "=1", "mode=", " ; =x"])
def test_override_without_key_or_value_is_refused_with_the_form(bad: str) -> None:
    with pytest.raises(zc.ZenohConfigError, match="is not key=value; expected e.g."):
        zc.parse_override(bad)


def test_a_refused_pair_changes_nothing() -> None:
    """The second pair is bad: the first must not have been applied either."""
    cfg = zc.ros_default_config()
    with pytest.raises(zc.ZenohConfigError, match=r"scouting/nosuch=1 refused by Zenoh"):
        zc.apply_override(cfg, 'connect/endpoints=["tcp/127.0.0.1:9999"];scouting/nosuch=1')
    assert zc.endpoints(cfg, "connect") == [zc.ROS_ROUTER_ENDPOINT]


def test_a_bad_json5_value_is_one_line() -> None:
    with pytest.raises(zc.ZenohConfigError) as info:
        zc.apply_override(zc.ros_default_config(), "connect/endpoints=nope")
    assert "\n" not in str(info.value) and "connect/endpoints=nope" in str(info.value)


# ------------------------------------------------------------------ the plan


def test_without_ros2_the_loopback_default_is_unchanged() -> None:
    p = plan({zc.ENV_OVERRIDE: 'mode="client"'})  # rmw_zenoh's variable is not ours without --ros2
    assert zc.mode_of(p.config) == "peer" and p.listen == [zc.DEFAULT_ENDPOINT] and p.connect == []
    assert not p.ros_style and p.notes == []


def test_ros2_without_a_file_is_an_rmw_zenoh_node() -> None:
    p = plan(ros2={"enabled": True})
    cfg = p.config
    assert zc.mode_of(cfg) == "peer" and p.ros_style
    assert p.connect == ["tcp/127.0.0.1:7447"]
    assert p.listen == ["tcp/127.0.0.1:0"]  # a free port: never busy beside the router
    assert get(cfg, "scouting/multicast/enabled") is False
    assert get(cfg, "scouting/gossip/enabled") is True and get(cfg, "scouting/gossip/multihop") is False
    assert get(cfg, "scouting/gossip/autoconnect") == {"router": [], "peer": ["router", "peer"]}
    assert get(cfg, "timestamping/enabled") is True
    assert "rmw_zenoh's default node session" in p.summary() and p.notes == []


def test_ros2_applies_the_override_then_the_flags() -> None:
    env = {zc.ENV_OVERRIDE: 'connect/endpoints=["tcp/127.0.0.1:17447"];listen/endpoints=["tcp/127.0.0.1:17448"]'}
    p = plan(env, ros2={"enabled": True})
    assert p.connect == ["tcp/127.0.0.1:17447"] and p.listen == ["tcp/127.0.0.1:17448"]
    assert "ZENOH_CONFIG_OVERRIDE (connect/endpoints, listen/endpoints)" in p.origin
    p = plan(env, ros2={"enabled": True}, zenoh_connect="tcp://127.0.0.1:27447", zenoh_listen="tcp/127.0.0.1:0")
    assert p.connect == ["tcp/127.0.0.1:27447"] and p.listen == ["tcp/127.0.0.1:0"]


def test_ros2_reads_zenoh_session_config_uri(tmp_path: Path) -> None:
    f = tmp_path / "node.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:17000"] }' + NO_MCAST + " }")
    p = plan({zc.ENV_SESSION_URI: str(f)}, ros2={"enabled": True})
    assert zc.mode_of(p.config) == "client" and p.connect == ["tcp/127.0.0.1:17000"]
    assert p.listen == [] and p.notes == []  # a client listens on nothing, and nobody says otherwise
    assert f"ZENOH_SESSION_CONFIG_URI={f}" in p.summary() and "listens on nothing" in p.summary()


def test_a_missing_session_config_uri_names_the_variable(tmp_path: Path) -> None:
    with pytest.raises(zc.ZenohConfigError, match=r"ZENOH_SESSION_CONFIG_URI=.*not found.*unset it"):
        plan({zc.ENV_SESSION_URI: str(tmp_path / "nope.json5")}, ros2={"enabled": True})


def test_a_client_file_is_never_said_to_listen(tmp_path: Path) -> None:
    """The issue's false warning: a client config was reported as listening on tcp/[::]:7447."""
    f = tmp_path / "client.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:17001"] }' + NO_MCAST + " }")
    p = plan(zenoh_config=str(f), ros2={"enabled": True})
    assert p.listen == [] and not any("listens" in n for n in p.notes), p.notes
    assert zc.is_exposed(p.config) == []


def test_a_file_with_ros2_ignores_the_override_and_says_so(tmp_path: Path) -> None:
    f = tmp_path / "peer.json5"
    f.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:17002"] }' + NO_MCAST + " }")
    p = plan({zc.ENV_OVERRIDE: 'mode="client"'}, zenoh_config=str(f), ros2={"enabled": True})
    assert zc.mode_of(p.config) == "peer" and p.listen == ["tcp/127.0.0.1:17002"]
    assert any("ZENOH_CONFIG_OVERRIDE is set but not applied" in n for n in p.notes), p.notes


def test_a_real_listener_off_loopback_is_still_warned_about(tmp_path: Path) -> None:
    p = plan(zenoh_listen="tcp/0.0.0.0:7447")
    assert any("listens on tcp/0.0.0.0:7447" in n and "ACLs" in n for n in p.notes), p.notes


def test_default_zenoh_config_per_mode_listen_is_read_for_the_mode() -> None:
    cfg = zenoh.Config()  # Zenoh's own default: {"router": ["tcp/[::]:7447"], "peer": ["tcp/[::]:0"]}
    assert zc.endpoints(cfg) == ["tcp/[::]:0"]
    cfg.insert_json5("mode", '"router"')
    assert zc.endpoints(cfg) == ["tcp/[::]:7447"]
    cfg.insert_json5("mode", '"client"')
    assert zc.endpoints(cfg) == []


def test_port_zero_is_a_listen_endpoint_only() -> None:
    assert zc.normalize_endpoint("tcp/127.0.0.1:0", listen=True) == "tcp/127.0.0.1:0"
    with pytest.raises(zc.ZenohConfigError, match="port 1..65535"):
        zc.normalize_endpoint("tcp/127.0.0.1:0")


# ------------------------------------------------------------------ run's plain flags


def test_run_connect_flag_is_the_config_key(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('zenoh_connect = "tcp/127.0.0.1:17003"\n')
    assert plan(None, **{"ros2": {"enabled": True}}).connect == ["tcp/127.0.0.1:7447"]
    cfg = load_config(f)
    assert zc.session_plan(cfg, {}).connect == ["tcp/127.0.0.1:17003"]


@pytest.mark.parametrize(
    ("flag", "value", "says"),
    [
        ("--connect", "tcp/127.0.0.1:0", "port 1..65535"),
        ("--connect", "127.0.0.1:7447", "zenoh_connect"),
        ("--zenoh-listen", "tcp/no-port", "expected <protocol>/<host>:<port>"),
    ],
)
def test_run_refuses_a_bad_endpoint_flag_before_starting(flag: str, value: str, says: str) -> None:
    done = subprocess.run(
        [*CLI, "run", "--port", "fake://", "--robot-id", "flagtest", flag, value],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2, done.stderr
    assert says in done.stderr and "Traceback" not in done.stderr, done.stderr


def test_run_help_names_both_flags() -> None:
    out = subprocess.run([*CLI, "run", "--help"], capture_output=True, text=True, timeout=60).stdout
    assert "--connect ENDPOINT" in out and "--zenoh-listen ENDPOINT" in out and "--zenoh-config FILE" in out


# ------------------------------------------------------------------ p3dx-rt ros2 session


def _session_cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    import os

    base = {k: v for k, v in os.environ.items() if k not in (zc.ENV_OVERRIDE, zc.ENV_SESSION_URI)}
    return subprocess.run(
        [*CLI, "ros2", "session", *args], capture_output=True, text=True, timeout=60, env={**base, **(env or {})}
    )


def test_ros2_session_prints_what_run_would_open() -> None:
    done = _session_cli(env={zc.ENV_OVERRIDE: 'connect/endpoints=["tcp/127.0.0.1:17447"]'})
    assert done.returncode == 0, done.stderr
    assert "zenoh peer session (rmw_zenoh's default node session + ZENOH_CONFIG_OVERRIDE" in done.stdout
    assert "listens on tcp/127.0.0.1:0 (a free port), connects to tcp/127.0.0.1:17447" in done.stdout
    js = json.loads(_session_cli("--json", "--connect", "tcp/127.0.0.1:17449").stdout)
    assert js["mode"] == "peer" and js["connect"] == ["tcp/127.0.0.1:17449"] and js["expects_router"] is True


def test_ros2_session_of_a_client_file_claims_no_listener(tmp_path: Path) -> None:
    f = tmp_path / "client.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:17001"] } }')
    done = _session_cli("--zenoh-config", str(f))
    assert done.returncode == 0, done.stderr
    assert "listens on nothing" in done.stdout and "tcp/[::]" not in done.stdout, done.stdout


def test_ros2_session_refuses_a_bad_override_with_the_form() -> None:
    done = _session_cli(env={zc.ENV_OVERRIDE: "mode"})
    assert done.returncode == 2 and "is not key=value" in done.stderr and "Traceback" not in done.stderr
