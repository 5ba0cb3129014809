"""ROS 2 beside a router, end to end with real processes: `p3dx-rt router` (router mode, gossip, on
a random loopback port), `p3dx-rt run --ros2` (no Zenoh config: an rmw_zenoh node's session) and,
in the test, a Zenoh session that behaves as an rmw_zenoh node does: a PEER that connects to the
router, listens on a free loopback port and learns of other peers by the router's gossip. A Zenoh
*client* of the same router stands for `p3dx-rt client`.

The two robot-PC setups of docs/ros2.md are run from the doc's own command blocks.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from support import free_port, wait_until_sync

from p3dx_rt.services.ros2 import wire as W
from p3dx_rt.services.zenoh import config as zc

pytestmark = pytest.mark.timeout(120)
ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "ros2.md"
CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]


def ros_node_config(router: str) -> zenoh.Config:
    """An rmw_zenoh node's session, written out here independently of the code under test."""
    return zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "peer",
                "connect": {"endpoints": [router]},
                "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
                "scouting": {
                    "multicast": {"enabled": False},
                    "gossip": {
                        "enabled": True,
                        "multihop": False,
                        "autoconnect": {"router": [], "peer": ["router", "peer"]},
                    },
                },
            }
        )
    )


class Proc:
    """A child process started by this test, stopped by its own PID; stderr kept in a file."""

    def __init__(self, argv: list[str], tmp: Path, name: str, env: dict[str, str] | None = None) -> None:
        self.err_path = tmp / f"{name}.stderr"
        self.err = self.err_path.open("w")
        base = {k: v for k, v in os.environ.items() if k not in (zc.ENV_OVERRIDE, zc.ENV_SESSION_URI)}
        self.proc = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=self.err, text=True, env={**base, **(env or {})}, cwd=tmp
        )

    def ready_line(self, prefix: str, timeout: float = 20.0) -> str:
        assert self.proc.stdout is not None
        box: list[str] = []

        def read() -> None:
            for line in self.proc.stdout:  # type: ignore[union-attr]
                if line.startswith(prefix):
                    box.append(line)
                    return

        t = threading.Thread(target=read, daemon=True)
        t.start()
        t.join(timeout)
        assert box, f"no {prefix!r} line; stderr: {self.stderr()}"
        return box[0]

    def stderr(self) -> str:
        self.err.flush()
        return self.err_path.read_text()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self.proc.stdout:
            self.proc.stdout.close()
        self.err.close()
        return self.proc.returncode


class RosNode:
    """What an rmw_zenoh node does on the wire (no ROS): subscribe by key, read the graph, call."""

    def __init__(self, router: str) -> None:
        self.session = zenoh.open(ros_node_config(router))
        self.odom: list[bytes] = []
        self.lock = threading.Lock()

        def on_odom(s: zenoh.Sample) -> None:
            with self.lock:
                self.odom.append(s.payload.to_bytes())

        self.sub = self.session.declare_subscriber("0/odom/nav_msgs::msg::dds_::Odometry_/*", on_odom)

    def odom_count(self) -> int:
        with self.lock:
            return len(self.odom)

    def graph(self) -> list[str]:
        return [str(r.ok.key_expr) for r in self.session.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok]

    def call_empty(self, name: str) -> list[Any]:
        """Call a std_srvs/Empty service as rmw_zenoh does: node and service-client tokens first (the
        service serves only a caller a live graph token backs), the client's GID in the attachment."""
        zid = str(self.session.info.zid())
        t = "std_srvs/srv/Empty"
        client = W.entity_token(
            0, zid, 0, 1, "SC", "", "ros_peer", f"/{name}", t, W.Codec().type_hash(t), W.DEFAULT_QOS
        )
        tokens = [
            self.session.liveliness().declare_token(W.node_token(0, zid, 0, "", "ros_peer")),
            self.session.liveliness().declare_token(client),
        ]
        try:
            req = b"\x00\x01\x00\x00\x00"  # CDR header + the one-byte placeholder of an empty struct
            att = W.Attachment(1, time.time_ns(), W.gid_of(client)).encode()
            key = f"0/{name}/std_srvs::srv::dds_::Empty_/*"
            # no retry: the service holds a call that overtakes its client's token
            return list(self.session.get(key, payload=req, attachment=att, timeout=5))
        finally:
            for tok in tokens:
                tok.undeclare()

    def close(self) -> None:
        self.session.close()


def status(client: zenoh.Session, robot: str) -> dict[str, Any] | None:
    for r in client.get(f"p3dx/{robot}/status", timeout=2.0):
        if r.ok:
            return json.loads(r.ok.payload.to_bytes())
    return None


@pytest.fixture
def ports() -> Iterator[dict[str, int]]:
    yield {"router": free_port()}


def _doc_block(title: str) -> list[str]:
    """The command lines of the sh block under the heading `title` in docs/ros2.md."""
    text = DOC.read_text()
    at = text.index(title)
    block = re.search(r"```sh\n(.*?)```", text[at:], re.S)
    assert block, f"no sh block under {title!r}"
    lines = [ln.split("#", 1)[0].strip() for ln in block.group(1).splitlines()]
    return [ln for ln in lines if ln]


def _argv(line: str, *, port: str, router_ep: str) -> list[str]:
    """A doc line as argv for this test: `p3dx-rt` is this interpreter's CLI, the robot is the fake
    one, the router is the test's, and a trailing `&` is dropped (the test keeps the process)."""
    words = line.rstrip("&").split()
    assert words[0] == "p3dx-rt", line
    out: list[str] = []
    for w in words[1:]:
        w = w.replace("/dev/ttyUSB0", port).replace("tcp/LAPTOP_IP:7447", router_ep)
        out.append(w)
    return [*CLI, *out]


def _check_ros_and_json(
    tmp: Path, router_ep: str, run_argv: list[str], robot: str, env: dict[str, str], local: str | None = None
) -> str:
    """Start the service; a ROS-style peer on the router gets /odom, the graph and /enable_motors;
    a Zenoh client of the router (and of `local`, the service's own listener, when given) reads
    the JSON status. Returns the service's stderr."""
    node = RosNode(router_ep)
    client = zenoh.open(zc.client_config([router_ep]))
    svc = Proc([*run_argv, "--robot-id", robot], tmp, "run", env)
    try:
        wait_until_sync(lambda: node.odom_count() >= 3 or svc.proc.poll() is not None, timeout=30)
        assert svc.proc.poll() is None, svc.stderr()
        assert node.odom_count() >= 3, svc.stderr()
        graph: list[str] = []

        def has_graph() -> bool:
            graph[:] = node.graph()
            return any("%enable_motors" in k for k in graph)

        wait_until_sync(has_graph, timeout=10, step=0.2)
        assert any("/MP/%/%/p3dx_driver/%odom/nav_msgs::msg::dds_::Odometry_/" in k for k in graph), graph
        assert any("/SS/%/%/p3dx_driver/%enable_motors/std_srvs::srv::dds_::Empty_/" in k for k in graph), graph
        st = status(client, robot)
        assert st is not None and st["state"] == "IDLE", st
        replies = node.call_empty("enable_motors")
        assert len(replies) == 1 and replies[0].ok is not None, replies
        try:
            wait_until_sync(lambda: (status(client, robot) or {}).get("state") == "READY", timeout=10)
        except AssertionError:
            st = status(client, robot) or {}
            raise AssertionError(f"not READY: {st.get('service', {}).get('authority')}; {svc.stderr()}") from None
        if local is not None:
            near = zenoh.open(zc.client_config([local]))
            try:
                assert (status(near, robot) or {}).get("state") == "READY"
            finally:
                near.close()
        return svc.stderr()
    finally:
        rc = svc.stop()
        assert rc == 0, svc.stderr()
        client.close()
        node.close()


def test_doc_setup_service_beside_a_router(tmp_path: Path, ports: dict[str, int]) -> None:
    """docs/ros2.md's first robot-PC setup, as written: a router, then `run --ros2` with no Zenoh
    config. Only the router's port is the test's, given the way a ROS user gives it to every node
    (ZENOH_CONFIG_OVERRIDE), so nothing can collide with a real router on 7447."""
    lines = _doc_block("### Robot PC: the service beside a router")
    assert len(lines) == 2 and lines[0].startswith("p3dx-rt router") and "run --ros2" in lines[1], lines
    router_ep = f"tcp/127.0.0.1:{ports['router']}"
    router = Proc([*_argv(lines[0], port="", router_ep=router_ep), "--listen", router_ep], tmp_path, "router")
    try:
        router.ready_line("router ready")
        env = {zc.ENV_OVERRIDE: f'connect/endpoints=["{router_ep}"]'}
        run_argv = _argv(lines[1], port="fake://", router_ep=router_ep)
        err = _check_ros_and_json(tmp_path, router_ep, run_argv, "ros1", env)
        assert "is busy" not in err
        assert "no Zenoh router answers" not in err, err
        assert "rmw_zenoh's default node session" in err and "ZENOH_CONFIG_OVERRIDE" in err, err
        assert "make sure authentication and ACLs" not in err, err  # it listens on loopback only
    finally:
        router.stop()


def test_doc_setup_service_alone(tmp_path: Path, ports: dict[str, int]) -> None:
    """The second setup: no router on the robot PC; the service connects to the operator's router
    (`--connect`) and listens on loopback for local clients (`--zenoh-listen`)."""
    lines = _doc_block("### Robot PC: the service alone")
    assert len(lines) == 1 and "--connect tcp/LAPTOP_IP:7447" in lines[0], lines
    router_ep = f"tcp/127.0.0.1:{ports['router']}"
    laptop = Proc([*CLI, "router", "--listen", router_ep], tmp_path, "laptop-router")
    local = f"tcp/127.0.0.1:{free_port()}"
    try:
        laptop.ready_line("router ready")
        argv = [a.replace("tcp/127.0.0.1:7447", local) for a in _argv(lines[0], port="fake://", router_ep=router_ep)]
        err = _check_ros_and_json(tmp_path, router_ep, argv, "ros2", {}, local=local)
        assert "no Zenoh router answers" not in err, err
    finally:
        laptop.stop()


def test_no_router_says_so_and_how_to_start_one(tmp_path: Path) -> None:
    """`run --ros2` with nothing at the router's address: the service runs (local JSON clients are
    unaffected) and says that ROS nodes cannot see it, and what to do."""
    nobody = f"tcp/127.0.0.1:{free_port()}"
    svc = Proc(
        [*CLI, "run", "--ros2", "--port", "fake://", "--robot-id", "ros3"],
        tmp_path,
        "run",
        {zc.ENV_OVERRIDE: f'connect/endpoints=["{nobody}"]'},
    )
    try:
        wait_until_sync(lambda: "no Zenoh router answers" in svc.stderr() or svc.proc.poll() is not None, timeout=30)
        err = svc.stderr()
        assert svc.proc.poll() is None, err
        assert f"no Zenoh router answers at {nobody}" in err, err
        assert "p3dx-rt router" in err and "rmw_zenohd" in err, err
    finally:
        assert svc.stop() == 0


def test_bad_override_is_refused_before_anything_starts(tmp_path: Path) -> None:
    svc = Proc(
        [*CLI, "run", "--ros2", "--port", "fake://", "--robot-id", "ros4"],
        tmp_path,
        "run",
        {zc.ENV_OVERRIDE: 'connect/endpoints=["tcp/127.0.0.1:7447"];scouting/nosuch=1'},
    )
    rc = svc.proc.wait(60)
    err = svc.stderr()
    svc.stop()
    assert rc == 2, err
    assert "ZENOH_CONFIG_OVERRIDE" in err and "scouting/nosuch" in err, err
    assert "Traceback" not in err


@pytest.mark.slow
def test_router_started_after_the_service_is_found(tmp_path: Path, ports: dict[str, int]) -> None:
    """The wrong order on a robot PC: the service first (it warns), the router a few seconds
    later; Zenoh keeps trying the connect endpoint and ROS nodes then see the robot."""
    router_ep = f"tcp/127.0.0.1:{ports['router']}"
    svc = Proc(
        [*CLI, "run", "--ros2", "--port", "fake://", "--robot-id", "ros5"],
        tmp_path,
        "run",
        {zc.ENV_OVERRIDE: f'connect/endpoints=["{router_ep}"]'},
    )
    router = None
    node = None
    try:
        wait_until_sync(lambda: "no Zenoh router answers" in svc.stderr() or svc.proc.poll() is not None, timeout=30)
        assert svc.proc.poll() is None, svc.stderr()
        router = Proc([*CLI, "router", "--listen", router_ep], tmp_path, "router")
        router.ready_line("router ready")
        node = RosNode(router_ep)
        wait_until_sync(lambda: node.odom_count() >= 3, timeout=40, step=0.1)
        wait_until_sync(lambda: "zenoh router" in svc.stderr() and "reached" in svc.stderr(), timeout=10)
    finally:
        if node is not None:
            node.close()
        assert svc.stop() == 0, svc.stderr()
        if router is not None:
            router.stop()


def test_a_client_mode_config_claims_no_listener(tmp_path: Path, ports: dict[str, int]) -> None:
    """The issue's hand-written workaround, `mode: "client"` through the router: it works, and the
    start-up log no longer says it listens on tcp/[::]:7447 (a client listens on nothing)."""
    router_ep = f"tcp/127.0.0.1:{ports['router']}"
    cfg = tmp_path / "client.json5"
    cfg.write_text(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [router_ep]},
                "scouting": {"multicast": {"enabled": False}},
                "timestamping": {"enabled": True},
            }
        )
    )
    router = Proc([*CLI, "router", "--listen", router_ep], tmp_path, "router")
    try:
        router.ready_line("router ready")
        argv = [*CLI, "run", "--ros2", "--port", "fake://", "--zenoh-config", str(cfg)]
        err = _check_ros_and_json(tmp_path, router_ep, argv, "ros6", {})
        assert "listens on nothing" in err, err
        assert "tcp/[::]" not in err and "make sure authentication and ACLs" not in err, err
    finally:
        router.stop()
