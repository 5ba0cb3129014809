"""`p3dx-rt router`: refusals say what and why; a running one routes ROS-style peers (gossip)."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import zenoh
from support import free_port, wait_until_sync

from p3dx_rt.services.cli.cmd_router import EXIT_START
from p3dx_rt.services.zenoh import config as zc
from p3dx_rt.services.zenoh import router as R

CLI = [sys.executable, "-m", "p3dx_rt.services.cli", "router"]


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=60)


def test_a_taken_port_is_refused_with_the_likely_holder() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        done = _run("--listen", f"tcp/127.0.0.1:{port}")
    assert done.returncode == EXIT_START, done.stderr
    assert f"tcp/127.0.0.1:{port} is taken" in done.stderr and "rmw_zenohd" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr


def test_bad_endpoints_and_configs_are_usage_errors(tmp_path: Path) -> None:
    done = _run("--listen", "127.0.0.1:7447")
    assert done.returncode == 2 and "expected <protocol>/<host>:<port>" in done.stderr, done.stderr
    done = _run("--connect", "tcp/127.0.0.1:0")
    assert done.returncode == 2 and "port 1..65535" in done.stderr, done.stderr
    peer = tmp_path / "peer.json5"
    peer.write_text('{ mode: "peer" }')
    done = _run("--config", str(peer))
    assert done.returncode == 2 and 'mode must be "router"' in done.stderr, done.stderr
    done = _run("--config", str(tmp_path / "missing.json5"))
    assert done.returncode == 2 and "not found" in done.stderr, done.stderr


def test_the_default_router_gossips_and_brokers_like_rmw_zenohd() -> None:
    cfg = R.router_session_config(None, [f"tcp/127.0.0.1:{free_port()}"], gossip=True)
    assert zc.mode_of(cfg) == "router"
    assert zc._get(cfg, "scouting/gossip/enabled") is True
    assert zc._get(cfg, "scouting/multicast/enabled") is False
    assert zc._get(cfg, "routing/router/peers_failover_brokering") is True
    assert zc._get(R.router_session_config(None, [], gossip=False), "scouting/gossip/enabled") is False


def test_two_gossiping_peers_find_each_other_through_it() -> None:
    """What ROS nodes rely on: two peers that only know the router exchange data."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = R.open_router(None, [ep], gossip=True)
    peers = []
    try:
        for _ in range(2):
            cfg = zc.ros_default_config()
            cfg.insert_json5("connect/endpoints", f'["{ep}"]')
            peers.append(zenoh.open(cfg))
        got: list[bytes] = []
        sub = peers[0].declare_subscriber("0/chatter/**", lambda s: got.append(s.payload.to_bytes()))

        def delivered() -> bool:
            peers[1].put("0/chatter/x", b"hi")
            return bool(got)

        wait_until_sync(delivered, timeout=10, step=0.1)
        sub.undeclare()
    finally:
        for p in peers:
            p.close()
        router.close()
