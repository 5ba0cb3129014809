"""A fleet on a mesh of three real router processes on 127.0.0.1: robots attached to different
routers, commands and telemetry across two router hops, the fleet-wide e-stop, a router killed
under a driving robot, and the mesh's ACL (a viewer cannot send the fleet e-stop)."""

from __future__ import annotations

import contextlib
import json
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import pytest
import zenoh

from p3dx_rt.services.remote.fleet import alive_robots, fleet_estop
from p3dx_rt.services.zenoh.mesh import LocalMesh

pytestmark = [pytest.mark.slow, pytest.mark.timeout(150)]
needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the test CA")
CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]
NAMES = ("a", "b", "c")


@contextmanager
def mesh(tmp: Path, robots: dict[str, str], auth: bool = False) -> Iterator[LocalMesh]:
    m = LocalMesh(tmp, NAMES, secure=auth)
    try:
        m.start_routers()
        for rid, router in robots.items():
            m.start_service(rid, router)
        yield m
    finally:
        m.close()


def wait_until(pred, timeout: float, step: float = 0.1):  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = pred()
        if got:
            return got
        time.sleep(step)
    raise AssertionError("condition not reached in time")


def _all_alive(m: LocalMesh, op: zenoh.Session, timeout: float = 40) -> None:
    """Every robot of the mesh seen alive by `op`; on a timeout, say who was missing and what its
    service logged (a CI failure must say why)."""
    try:
        wait_until(lambda: alive_robots(op) == sorted(ROBOTS), timeout=timeout)
    except AssertionError:
        seen = alive_robots(op)
        logs = {r: m.log_of(r)[-1500:] for r in ROBOTS if r not in seen}
        raise AssertionError(f"alive: {seen}; missing robots' logs: {logs}") from None


def status(s: zenoh.Session, rid: str) -> dict:
    for r in s.get(f"p3dx/{rid}/status", timeout=2.0):
        if r.ok is not None:
            return json.loads(r.ok.payload.to_bytes())
    return {}


_TOKENS: dict[tuple[str, str], tuple[str, object]] = {}


def _principal(s: zenoh.Session, rid: str) -> dict:
    """The operator's owner token for `rid` on this session (arm and reset need a live principal)."""
    k = (str(s.zid()), rid)
    if k not in _TOKENS:
        tag = secrets.token_hex(8)
        _TOKENS[k] = (tag, s.liveliness().declare_token(f"p3dx/{rid}/clients/op/{tag}"))
    return {"owner": "op", "tag": _TOKENS[k][0]}


def query(s: zenoh.Session, rid: str, cmd: str, payload: dict | None = None) -> dict:
    who = _principal(s, rid) if cmd in ("arm", "reset", "odometry_reset") else {}
    body = json.dumps({"schema_version": 1, **who, **(payload or {})}).encode()
    for r in s.get(f"p3dx/{rid}/cmd/{cmd}", payload=body, timeout=2.0):
        if r.ok is not None:
            return json.loads(r.ok.payload.to_bytes())
        return {"error": r.err.payload.to_bytes().decode()}
    return {"error": "no reply"}


ROBOTS = {"mesh-a": "a", "mesh-b": "b", "mesh-c": "c"}


def test_fleet_on_a_mesh_commands_and_telemetry_cross_two_hops_and_the_fleet_estop_latches_all(tmp_path):
    with mesh(tmp_path, ROBOTS) as m, ExitStack() as stack:
        op = m.session("operator", "c")
        stack.callback(op.close)
        _all_alive(m, op)
        wait_until(lambda: all(status(op, r).get("state") == "IDLE" for r in ROBOTS), timeout=20)
        # telemetry from the robot on router a reaches a client on router c (a -> c: two router hops)
        got: list[float] = []
        sub = op.declare_subscriber("p3dx/mesh-a/odom", lambda s: got.append(time.monotonic()))
        stack.callback(sub.undeclare)
        wait_until(lambda: len(got) >= 5, timeout=5)
        # a command crosses the same way and reaches exactly its robot
        assert query(op, "mesh-a", "arm").get("state") == "READY"
        assert status(op, "mesh-b")["state"] == "IDLE"
        # the fleet view sees all three, whichever router they use
        out = subprocess.run(
            [*CLI, "client", "--zenoh-config", str(m.client_file("operator", "b", "-cli")), "fleet", "--json"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert out.returncode == 0, out.stderr
        rows = json.loads(out.stdout.strip().splitlines()[-1])
        assert sorted(r["robot_id"] for r in rows) == sorted(ROBOTS)
        # one put stops them all; each confirms
        res = fleet_estop(op, source="test", bound_s=2.0)
        assert res.ok, res.as_dict()
        assert sorted(res.confirmed) == sorted(ROBOTS)
        assert max(res.confirmed.values()) < 1.0
        for r in ROBOTS:
            st = status(op, r)
            assert st["state"] == "ESTOP" and st["service"]["safety"]["estop_latched"]
        # resetting stays per robot, deliberate
        wait_until(lambda: "error" not in query(op, "mesh-b", "reset"), timeout=5)
        assert status(op, "mesh-b")["state"] == "IDLE"
        assert status(op, "mesh-a")["state"] == "ESTOP"


def test_killing_a_router_stops_its_driving_robot_which_fails_over_and_stays_stopped(tmp_path):
    with mesh(tmp_path, ROBOTS) as m, ExitStack() as stack:
        op = m.session("operator", "c")
        stack.callback(op.close)
        _all_alive(m, op)
        wait_until(lambda: all(status(op, r).get("state") == "IDLE" for r in ROBOTS), timeout=20)
        misses_before = {r: status(op, r)["loop"].get("misses", 0) for r in ("mesh-b", "mesh-c")}
        drive = subprocess.Popen(
            [
                *CLI,
                "client",
                "--robot",
                "mesh-a",
                "--owner",
                "meshop",
                "--zenoh-config",
                str(m.client_file("operator", "c", "-drive")),
                "circle",
                "--radius",
                "0.5",
                "--omega",
                "0.3",
                "--duration",
                "30",
                "--quiet",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        stack.callback(lambda: drive.poll() is None and (drive.send_signal(signal.SIGINT), drive.wait(10)))
        wait_until(lambda: status(op, "mesh-a").get("state") == "RUNNING", timeout=20)
        # transitions (robot's time, from, to, reason) as published: the robot stamps them with the host's
        # monotonic clock, as its status history does; the arrival time would add the failover's delay
        states: list[tuple[float, str, str, str]] = []

        def on_state(s: zenoh.Sample) -> None:
            d = json.loads(s.payload.to_bytes())
            states.append((d["t"], d.get("previous") or "", d["state"], d.get("reason") or ""))

        sub = op.declare_subscriber("p3dx/mesh-a/state", on_state)
        stack.callback(sub.undeclare)
        # SIGKILL: robot mesh-a loses its router. t_kill is the instant the signal went out: the robot
        # may stop before the kill call returns (it does under load), and that stop is the kill's
        t_kill = m.kill_router("a")
        # it stops by the dead-man rules (its owner's token vanished with the route) ...
        stops = ("STOPPING", "READY", "FAULT")

        def stop_after_kill() -> tuple[float, str, str] | None:
            """The robot's first move out of RUNNING at or after the kill: (t, to, reason).

            Seen on the state topic, or (when the transitions all happened while the robot was cut
            off, so their messages were lost) in its own history once it is back."""
            seen = next(
                ((t, to, r) for t, fr, to, r in states if fr == "RUNNING" and to in stops and t >= t_kill), None
            )
            if seen is not None:
                return seen
            hist = status(op, "mesh-a").get("service", {}).get("history", [])
            return next(
                (
                    (h["t"], h["to"], h["reason"])
                    for h in hist
                    if h["from"] == "RUNNING" and h["to"] in stops and h["t"] >= t_kill
                ),
                None,
            )

        try:
            t_stop, to, reason = wait_until(stop_after_kill, timeout=10)
        except AssertionError:
            st = status(op, "mesh-a")
            hist = [(round(h["t"] - t_kill, 3), h["to"], h["reason"]) for h in st.get("service", {}).get("history", [])]
            raise AssertionError(
                f"no stop seen within 10 s of the kill (times from the kill): "
                f"states {[(round(t - t_kill, 3), s, r) for t, _, s, r in states]}; alive {alive_robots(op)}; "
                f"state {st.get('state')}; history {hist}; log {m.log_of('mesh-a')[-3000:]}"
            ) from None
        assert t_stop - t_kill <= 1.5, (t_stop - t_kill, to, reason)
        assert to == "FAULT" or reason.startswith(("trajectory owner lost", "trajectory lease expired")), (to, reason)
        # ... reconnects through router b ...
        wait_until(lambda: "mesh-a" in alive_robots(op), timeout=5)
        # ... and does not resume by itself, though the route is back and its client may retry
        time.sleep(2.0)
        st = status(op, "mesh-a")
        assert st["state"] != "RUNNING", st["state"]
        assert st["service"]["safety"]["stop_latch"] or st["state"] in ("FAULT", "ESTOP")
        # robots on the other routers never missed a tick
        for r, before in misses_before.items():
            assert status(op, r)["loop"].get("misses", 0) == before


def test_kill_router_returns_the_instant_before_the_signal_so_its_effects_are_never_timed_before_it(tmp_path):
    """What a router's death causes can reach its peers before `kill_router` has reaped it; the
    instant it returns must come before any such effect, or a test drops the effect as "earlier".
    The effect watched here is the first one any peer sees: its TCP connection to the router ends."""
    with LocalMesh(tmp_path, ("a",)) as m:
        conn = socket.create_connection(("127.0.0.1", m.ports["a"]), timeout=30)
        ended: list[float] = []

        def watch() -> None:
            with contextlib.suppress(OSError):
                while conn.recv(4096):
                    pass
            ended.append(time.monotonic())

        reader = threading.Thread(target=watch, daemon=True)
        reader.start()
        before = time.monotonic()
        t_sent = m.kill_router("a")
        after = time.monotonic()
        reader.join(30)
        conn.close()
        assert m.routers["a"].proc is not None and m.routers["a"].proc.poll() is not None
        assert before <= t_sent <= after
        assert ended, "the connection to the killed router did not end"
        assert t_sent <= ended[0], (t_sent, ended[0])


@needs_openssl
def test_mesh_acl_viewer_cannot_send_the_fleet_estop_operator_can(tmp_path):
    robots = {"acl-a": "a", "acl-b": "b"}
    with mesh(tmp_path, robots, auth=True) as m, ExitStack() as stack:
        viewer = m.session("viewer", "c")
        stack.callback(viewer.close)
        assert wait_until(lambda: alive_robots(viewer) == sorted(robots), timeout=40)
        wait_until(lambda: all(status(viewer, r).get("state") == "IDLE" for r in robots), timeout=20)
        out = subprocess.run(
            [*CLI, "client", "--zenoh-config", str(m.client_file("viewer", "c", "-cli")), "fleet-estop", "--json"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 1, out.stdout + out.stderr  # sent, dropped by the ACL, nobody confirmed
        res = json.loads(out.stdout.strip().splitlines()[-1])
        assert sorted(res["unconfirmed"]) == sorted(robots) and not res["confirmed_s"]
        for r in robots:
            assert status(viewer, r)["state"] == "IDLE"  # the put was dropped by the ACL
        op = m.session("operator", "c")
        stack.callback(op.close)
        out = subprocess.run(
            [
                *CLI,
                "client",
                "--zenoh-config",
                str(m.client_file("operator", "c", "-cli")),
                "fleet-estop",
                "--bound",
                "2",
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 0 and "2 of 2 robot(s) confirmed" in out.stdout, out.stdout + out.stderr
        # the lease protocol works through the ACL'd mesh: an operator on router c drives a robot on a
        wait_until(lambda: "error" not in query(op, "acl-a", "reset"), timeout=10)
        drive = subprocess.run(
            [
                *CLI,
                "client",
                "--robot",
                "acl-a",
                "--owner",
                "aclop",
                "--zenoh-config",
                str(m.client_file("operator", "c", "-drive")),
                "line",
                "--speed",
                "0.2",
                "--length",
                "0.1",
                "--quiet",
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert drive.returncode == 0, drive.stdout + drive.stderr
        # a second service with a robot id already served behind another router is refused
        dup = m.start_service("acl-a", "b", name="acl-a-twin")
        assert dup.wait(40) != 0
        assert "already served" in m.log_of("acl-a-twin"), m.log_of("acl-a-twin")[-2000:]
        assert status(op, "acl-a").get("state") in ("READY", "STOPPING", "IDLE")  # the first keeps running
