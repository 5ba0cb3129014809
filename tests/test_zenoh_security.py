"""The deploy configs through a real router process: authentication, ACL and mutual TLS.

Every session runs on 127.0.0.1 with explicit endpoints; the router is a child process started
with `deploy/zenoh/router*.json5` (its listen endpoint replaced by a free port).
"""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from support.zenoh_pair import ZenohPair

from p3dx_rt.services.zenoh import config as zc
from p3dx_rt.services.zenoh.router import RouterProcess, free_port

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
pytestmark = pytest.mark.timeout(60)


class RobotSide:
    """What the robot service exposes, reduced to recording what reaches it."""

    def __init__(self, session: zenoh.Session, robot: str = "r1") -> None:
        self.s = session
        self.robot = robot
        self.puts: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()
        self._ents = [
            session.declare_subscriber(f"p3dx/{robot}/cmd/**", self._on_put),
            session.declare_queryable(f"p3dx/{robot}/cmd/**", self._on_query),
            session.declare_queryable(f"p3dx/{robot}/status", self._on_query),
            session.liveliness().declare_token(f"p3dx/{robot}/alive"),
        ]

    def _on_put(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.puts.append((str(sample.key_expr), sample.payload.to_bytes()))

    def _on_query(self, query: zenoh.Query) -> None:
        with query:
            query.reply(query.key_expr, b"ok:" + str(query.key_expr).encode())

    def received(self) -> list[tuple[str, bytes]]:
        with self.lock:
            return list(self.puts)

    def publish(self, suffix: str, payload: bytes) -> None:
        self.s.put(f"p3dx/{self.robot}/{suffix}", payload)


def replies(session: zenoh.Session, selector: str) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(selector, timeout=1.0) if r.ok is not None]


def routed(client: zenoh.Session) -> bool:
    """The router has `RobotSide`'s declarations: a status query from `client` reaches it (a
    session's declarations travel in order, so its earlier subscriber is known there too)."""
    return replies(client, "p3dx/r1/status") == [b"ok:p3dx/r1/status"]


def wait_until(pred, timeout: float = 2.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


@pytest.fixture(scope="module")
def usrpwd_router() -> Iterator[RouterProcess]:
    with RouterProcess(config="router.json5", cwd=DEPLOY, listen=[f"tcp/127.0.0.1:{free_port()}"]) as r:
        yield r


def open_as(who: str, endpoint: str, **kw) -> zenoh.Session:
    return zenoh.open(zc.load_config(DEPLOY / f"{who}.json5", connect=[endpoint], **kw))


@pytest.fixture(scope="module")
def parties(usrpwd_router):
    ep = usrpwd_router.endpoint
    robot = open_as("robot", ep)
    operator = open_as("operator", ep)
    viewer = open_as("viewer", ep)
    side = RobotSide(robot)
    assert wait_until(lambda: routed(operator), timeout=5)  # declarations propagate through the router
    yield side, operator, viewer
    for s in (operator, viewer, robot):
        s.close()


def test_operator_commands_arrive_viewer_commands_are_dropped(parties):
    side, operator, viewer = parties
    viewer.put("p3dx/r1/cmd/estop", b"viewer")
    viewer.put("p3dx/r1/cmd/teleop", b"viewer")
    operator.put("p3dx/r1/cmd/estop", b"operator")
    assert wait_until(lambda: ("p3dx/r1/cmd/estop", b"operator") in side.received())
    time.sleep(0.2)
    assert all(p != b"viewer" for _, p in side.received())
    # queries on command keys: the operator gets the robot's answer, the viewer nothing at all
    assert replies(operator, "p3dx/r1/cmd/arm") == [b"ok:p3dx/r1/cmd/arm"]
    assert replies(viewer, "p3dx/r1/cmd/arm") == []


def test_viewer_reads_telemetry_state_and_status(parties):
    side, operator, viewer = parties
    got: dict[str, list[bytes]] = {"viewer": [], "operator": []}
    subs = [
        viewer.declare_subscriber("p3dx/r1/telemetry", lambda s: got["viewer"].append(s.payload.to_bytes())),
        viewer.declare_subscriber("p3dx/r1/state", lambda s: got["viewer"].append(s.payload.to_bytes())),
        operator.declare_subscriber("p3dx/r1/telemetry", lambda s: got["operator"].append(s.payload.to_bytes())),
    ]

    def arrived() -> bool:
        """Published until the new subscribers' declarations have reached the router."""
        side.publish("telemetry", b"tel-1")
        side.publish("state", b"state-1")
        return {b"tel-1", b"state-1"} <= set(got["viewer"]) and b"tel-1" in got["operator"]

    assert wait_until(arrived)
    assert replies(viewer, "p3dx/r1/status") == [b"ok:p3dx/r1/status"]
    alive = [str(r.ok.key_expr) for r in viewer.liveliness().get("p3dx/*/alive", timeout=1.0) if r.ok]
    assert alive == ["p3dx/r1/alive"]
    for s in subs:
        s.undeclare()


def test_only_the_robot_may_publish_telemetry(usrpwd_router, parties):
    side, operator, viewer = parties
    got: list[bytes] = []
    sub = side.s.declare_subscriber("p3dx/r1/telemetry", lambda s: got.append(s.payload.to_bytes()))
    # the subscriber is routed once a probe from a second robot session arrives through the router
    # (the robot's own puts reach its own subscriber inside the session)
    prober = open_as("robot", usrpwd_router.endpoint)
    try:
        assert wait_until(lambda: prober.put("p3dx/r1/telemetry", b"probe") or b"probe" in got, timeout=5)
    finally:
        prober.close()
    viewer.put("p3dx/r1/telemetry", b"forged-by-viewer")
    operator.put("p3dx/r1/telemetry", b"forged-by-operator")
    side.publish("telemetry", b"genuine")
    assert wait_until(lambda: b"genuine" in got)
    time.sleep(0.2)
    assert [g for g in got if g != b"probe"] == [b"genuine"]
    sub.undeclare()


def test_only_operators_may_declare_owner_tokens(parties):
    side, operator, viewer = parties
    tok_v = viewer.liveliness().declare_token("p3dx/r1/clients/viewer-1")
    tok_o = operator.liveliness().declare_token("p3dx/r1/clients/operator-1")

    def seen() -> list[str]:
        return [str(r.ok.key_expr) for r in side.s.liveliness().get("p3dx/r1/clients/**", timeout=1.0) if r.ok]

    assert wait_until(lambda: "p3dx/r1/clients/operator-1" in seen())
    time.sleep(0.2)  # two sessions' tokens travel apart: a window for the viewer's, were it let through
    assert seen() == ["p3dx/r1/clients/operator-1"]
    tok_v.undeclare()
    tok_o.undeclare()


def test_owner_tokens_are_hidden_from_other_clients_so_none_can_copy_one(usrpwd_router, parties):
    """A token copied onto the owner's exact key would hide the owner's death from the dead-man (Zenoh
    delivers no DELETE while one holder remains). Under the deploy ACL another operator cannot see
    the key: neither a liveliness subscriber nor a liveliness query shows it; the robot does."""
    side, operator, viewer = parties
    spy = open_as("operator", usrpwd_router.endpoint)
    seen_live: list[str] = []
    sub = spy.liveliness().declare_subscriber("p3dx/**", lambda s: seen_live.append(str(s.key_expr)), history=True)
    tok = operator.liveliness().declare_token("p3dx/r1/clients/alice/0123456789abcdef")
    try:
        assert wait_until(
            lambda: any(
                "clients/alice" in str(r.ok.key_expr)
                for r in side.s.liveliness().get("p3dx/r1/clients/**", timeout=0.5)
                if r.ok
            )
        )
        time.sleep(0.3)
        for who in (spy, viewer):
            got = [str(r.ok.key_expr) for r in who.liveliness().get("p3dx/**", timeout=0.5) if r.ok]
            assert not [k for k in got if "/clients/" in k], got
        assert not [k for k in seen_live if "/clients/" in k], seen_live
        # the robots' alive tokens stay visible (what `fleet` and the client's watch need)
        assert [str(r.ok.key_expr) for r in spy.liveliness().get("p3dx/*/alive", timeout=0.5) if r.ok] == [
            "p3dx/r1/alive"
        ]
    finally:
        tok.undeclare()
        sub.undeclare()
        spy.close()


def test_wrong_password_and_no_credentials_cannot_connect(usrpwd_router, parties):
    side, *_ = parties
    ep = usrpwd_router.endpoint
    cfg = zc.load_config(DEPLOY / "operator.json5", connect=[ep])
    cfg.insert_json5("transport/auth/usrpwd/password", '"not-the-password"')
    with pytest.raises(zenoh.ZError):
        zenoh.open(cfg)
    with pytest.raises(zenoh.ZError):
        zenoh.open(zc.client_config([ep]))
    # and the robot never saw anything from them
    time.sleep(0.1)
    assert all(p in (b"operator",) for _, p in side.received())


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is needed to make the test CA")
def test_mutual_tls_with_acl_by_common_name(tmp_path):
    subprocess.run(
        ["sh", str(DEPLOY / "make-test-ca.sh"), str(tmp_path / "certs")], check=True, capture_output=True, timeout=30
    )
    port = free_port()
    ep = f"tls/localhost:{port}"
    with RouterProcess(config=str(DEPLOY / "router-tls.json5"), cwd=tmp_path, listen=[f"tls/127.0.0.1:{port}"]):

        def open_tls(who: str) -> zenoh.Session:
            return zenoh.open(zc.load_config(DEPLOY / f"{who}-tls.json5", connect=[ep], files_dir=tmp_path))

        robot, operator, viewer = open_tls("robot"), open_tls("operator"), open_tls("viewer")
        try:
            side = RobotSide(robot)
            assert wait_until(lambda: routed(operator), timeout=5)
            viewer.put("p3dx/r1/cmd/estop", b"viewer")
            operator.put("p3dx/r1/cmd/estop", b"operator")
            assert wait_until(lambda: ("p3dx/r1/cmd/estop", b"operator") in side.received())
            time.sleep(0.2)
            assert [p for _, p in side.received()] == [b"operator"]
            assert replies(viewer, "p3dx/r1/status") == [b"ok:p3dx/r1/status"]
            # no client certificate: the handshake fails
            nocert = zc.load_config(DEPLOY / "operator-tls.json5", connect=[ep], files_dir=tmp_path)
            nocert.insert_json5("transport/link/tls/connect_certificate", '""')
            nocert.insert_json5("transport/link/tls/connect_private_key", '""')
            with pytest.raises(zenoh.ZError):
                zenoh.open(nocert)
        finally:
            for s in (operator, viewer, robot):
                s.close()


def test_real_service_obeys_only_the_operator(usrpwd_router, tmp_path):
    """`p3dx-rt run` with deploy/zenoh/robot.json5: viewer/anonymous e-stop puts do nothing, the operator's do."""
    import json
    import signal
    import sys

    ep = usrpwd_router.endpoint
    cfg = tmp_path / "robot.json5"
    cfg.write_text((DEPLOY / "robot.json5").read_text().replace("tcp/127.0.0.1:7447", ep))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "p3dx_rt.services.cli",
            "run",
            "--port",
            "fake://",
            "--robot-id",
            "sec1",
            "--zenoh-config",
            str(cfg),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    operator = open_as("operator", ep)
    viewer = open_as("viewer", ep)

    def state(session: zenoh.Session) -> str | None:
        got = replies(session, "p3dx/sec1/status")
        return json.loads(got[0])["state"] if got else None

    try:
        assert wait_until(lambda: state(viewer) == "IDLE", timeout=20), proc.poll()
        viewer.put("p3dx/sec1/cmd/estop", b"")
        viewer.put("p3dx/sec1/cmd/arm", b'{"schema_version": 1}')
        time.sleep(0.5)
        assert state(viewer) == "IDLE"
        operator.put("p3dx/sec1/cmd/estop", b"")
        assert wait_until(lambda: state(viewer) == "ESTOP", timeout=3)
    finally:
        operator.close()
        viewer.close()
        proc.send_signal(signal.SIGTERM)
        try:
            assert proc.wait(10) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.stderr and proc.stderr.close()


def test_a_sample_and_a_query_tell_the_receiver_nothing_verifiable_about_their_sender() -> None:
    """What docs/zenoh.md ("What a principal is") rests on: zenoh 1.10 fills in no sender identity
    for a put or a query (`source_info` is None unless the sender sets it, and then it is a claim;
    queries carry no querier id). So the principal is a live owner token, not a zid."""
    pair = ZenohPair()
    robot, client = pair
    got: list[object] = []
    queried: list[object] = []
    done = threading.Event()

    def on_query(q: zenoh.Query) -> None:
        queried.append(q.source_info)
        q.reply("who/q", b"1")

    try:
        sub = robot.declare_subscriber("who/put", lambda s: (got.append(s.source_info), done.set()))
        qbl = robot.declare_queryable("who/q", on_query)
        pub = client.declare_publisher("who/put")
        deadline = time.monotonic() + 5
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        client.put("who/put", b"x")
        assert done.wait(5)
        replies = list(client.get("who/q", timeout=3.0))
        assert replies and replies[0].ok is not None
        assert got == [None] and queried == [None]
        sub.undeclare()
        qbl.undeclare()
    finally:
        pair.close()
