"""The Zenoh side of the safety contract under attack: a spoofing session, a second claim on an owner
name, lease secrets in puts, floods that must stay bounded, two services with one robot id, a
busy listen endpoint, and a client that must notice its service dying. Real sessions, real
`p3dx-rt` processes where the case involves them.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from support import free_port, wait_for
from support.zenoh_service import CLI, client_argv, first_zero_after, remotes, zenoh_service

from p3dx_rt.safety import ServiceState
from p3dx_rt.services.remote.client import RemoteRobot
from p3dx_rt.services.runtime.api import ServiceEvent
from p3dx_rt.services.runtime.robot_service import RobotService
from p3dx_rt.services.zenoh import config as zc
from p3dx_rt.services.zenoh.router import RouterProcess

S = ServiceState
LEASE_S = 0.6
pytestmark = pytest.mark.timeout(90)
CIRCLE = {"type": "circle", "center_x": 0.0, "center_y": 0.5, "radius": 0.5, "omega": 0.3, "phase": -1.5707963}


@pytest.fixture
async def svc_ep():
    async with zenoh_service("zs", lease_s=LEASE_S) as z:
        yield z.svc, z.robot, z.ep, z.name, z.bridge


async def started(svc: RobotService, r: RemoteRobot, spec: dict = CIRCLE) -> None:
    r.declare_token()
    await asyncio.to_thread(r.simple, "arm")
    rep = await asyncio.to_thread(r.start_trajectory, spec)
    assert rep is not None and rep.ok, rep
    assert r.lease and len(r.lease) == 32 and svc.state is S.RUNNING


async def test_a_spoofing_session_cannot_keep_a_frozen_owner_alive(svc_ep):
    """Case 1: the spoofer holds the owner's token name and heartbeats naming the owner (with
    guessed leases, by query and by put); the real owner goes silent: the lease still expires."""
    svc, robot, ep, name, _ = svc_ep
    with remotes(ep, name, "alice", "alice") as (owner, spoof):
        await started(svc, owner)
        # the spoofer copies every token it can see (the owner's exact key included)
        keys = [
            str(r.ok.key_expr) for r in spoof.session.liveliness().get(f"p3dx/{name}/clients/**", timeout=1) if r.ok
        ]
        toks = [spoof.session.liveliness().declare_token(k) for k in keys]
        toks.append(spoof.session.liveliness().declare_token(f"p3dx/{name}/clients/alice"))
        halt = threading.Event()

        def spoofing() -> None:
            while not halt.wait(0.05):
                spoof.lease = os.urandom(16).hex()
                spoof.heartbeat()
                spoof.session.put(
                    spoof.keys.cmd("heartbeat"),
                    json.dumps({"schema_version": 1, "owner": "alice", "lease": spoof.lease}),
                )

        th = threading.Thread(target=spoofing, daemon=True)
        th.start()
        for _ in range(4):  # the real owner renews for a while: still RUNNING
            rep = await asyncio.to_thread(owner.heartbeat)
            assert rep is not None and rep.ok, rep
            await asyncio.sleep(0.15)
        assert svc.state is S.RUNNING
        t_freeze = time.monotonic()  # the owner freezes (no more heartbeats; its token stays)
        await wait_for(lambda: first_zero_after(robot, t_freeze) is not None, timeout=LEASE_S + 1.0)
        dt = first_zero_after(robot, t_freeze) - t_freeze
        halt.set()
        th.join(2)
        assert dt <= LEASE_S + 0.3, dt
        assert "lease" in (svc.safety.stop_latch or ""), svc.safety.stop_latch
        for t in toks:
            t.undeclare()


async def test_the_owners_token_loss_stops_even_while_a_spoofer_holds_the_bare_name(svc_ep):
    svc, robot, ep, name, bridge = svc_ep
    with remotes(ep, name, "bob", "bob") as (owner, spoof):
        await started(svc, owner)
        tok = spoof.session.liveliness().declare_token(f"p3dx/{name}/clients/bob")
        await wait_for(lambda: len(bridge.tokens.get("bob", ())) >= 2, timeout=5)  # the bridge sees both
        t0 = time.monotonic()
        await asyncio.to_thread(owner.withdraw_token)
        await wait_for(lambda: first_zero_after(robot, t0) is not None, timeout=1.0)
        assert first_zero_after(robot, t0) - t0 < 0.3
        assert "owner" in (svc.safety.stop_latch or "")
        tok.undeclare()


async def test_a_second_claim_on_a_live_owner_name_is_refused_and_names_it(svc_ep):
    svc, robot, ep, name, bridge = svc_ep
    with remotes(ep, name, "carol", "carol") as (first, second):
        first.declare_token()
        await wait_for(lambda: "carol" in bridge.owners, timeout=5)
        await asyncio.to_thread(first.simple, "arm")  # arm too needs the name uncontested
        assert svc.state is S.READY
        second.declare_token()
        await wait_for(lambda: len(bridge.tokens.get("carol", ())) >= 2, timeout=5)
        rep = await asyncio.to_thread(second.start_trajectory, CIRCLE)
        assert rep is not None and not rep.ok and "carol" in rep.reason and "another live session" in rep.reason
        assert svc.state is S.READY and bridge.counters["claims_refused"] == 1
        second.withdraw_token()
        await wait_for(lambda: len(bridge.tokens.get("carol", ())) == 1, timeout=5)
        await started(svc, first)
        # while carol drives, teleop from anyone without her lease is refused and names her
        with remotes(ep, name, "dave") as (other,):
            other.declare_token()
            await wait_for(lambda: "dave" in bridge.owners, timeout=5)
            rep = await asyncio.to_thread(other.teleop, 0.5, 0.0)
            assert rep is not None and not rep.ok and "carol" in rep.reason, rep
            st = await asyncio.to_thread(other.status)
            assert st["service"]["owner"]["name"] == "carol"
            assert first.lease not in json.dumps(st)


async def test_a_lease_sent_in_a_put_is_revoked(svc_ep):
    svc, robot, ep, name, bridge = svc_ep
    with remotes(ep, name, "erin") as (r,):
        await started(svc, r)
        r.session.put(r.keys.cmd("heartbeat"), json.dumps({"schema_version": 1, "owner": "erin", "lease": r.lease}))
        await wait_for(lambda: svc.state is not S.RUNNING, timeout=1.0)
        assert bridge.counters["leases_exposed"] == 1


async def test_floods_of_large_valid_commands_stay_bounded_and_estop_gets_through(svc_ep):
    """Case 2 (the bench measures it at 2000/s for 10 s): puts and queries of a large valid
    trajectory; queues never grow, the e-stop put still latches at once."""
    svc, robot, ep, name, bridge = svc_ep
    pts = [[0.3 * i + 0.000123456789012345, 0.2 * (i % 2) + 0.123456789012345] for i in range(1000)]
    body = json.dumps({"schema_version": 1, "owner": "flood", "trajectory": {"type": "waypoints", "points": pts}})
    assert len(body) > 30_000
    s = zenoh.open(zc.client_config([ep]))
    try:
        svc.arm()
        halt = threading.Event()
        sent = [0]

        def flood() -> None:
            key = f"p3dx/{name}/cmd/trajectory"
            while not halt.is_set():
                s.put(key, body)
                s.get(key, payload=body, timeout=0.5, handler=zenoh.handlers.DefaultHandler())
                sent[0] += 2

        ths = [threading.Thread(target=flood, daemon=True) for _ in range(2)]
        for th in ths:
            th.start()
        high = 0
        for _ in range(20):
            await asyncio.sleep(0.05)
            high = max(high, bridge._inbox.pending())
        t0 = time.monotonic()
        s.put(f"p3dx/{name}/cmd/estop", b"")
        await wait_for(lambda: svc.state is S.ESTOP, timeout=1.0)
        dt = time.monotonic() - t0
        halt.set()
        for th in ths:
            th.join(3)
        assert dt < 0.2, dt
        assert high <= 2 + 8, high  # the trajectory inbox holds 2; nothing else grows
        c = bridge.counters
        assert sent[0] > 100 and c["motion_puts_refused"] > 0
        assert c["inbox_dropped"] + c["rate_limited"] + c["worker_busy"] > 0, c
    finally:
        s.close()


def test_two_services_with_one_robot_id_the_second_exits_naming_the_first(tmp_path):
    with RouterProcess(listen=[f"tcp/127.0.0.1:{free_port()}"]) as router:
        cfg = tmp_path / "robot.json5"
        cfg.write_text(
            json.dumps(
                {
                    "mode": "client",
                    "connect": {"endpoints": [router.endpoint]},
                    "scouting": {"multicast": {"enabled": False}},
                }
            )
        )
        first = subprocess.Popen(
            [*CLI, "run", "--robot-id", "twin", "--zenoh-config", str(cfg)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            s = zenoh.open(zc.client_config([router.endpoint]))
            try:
                end = time.monotonic() + 20
                while not [r for r in s.liveliness().get("p3dx/twin/alive", timeout=0.5) if r.ok]:
                    assert time.monotonic() < end
                    time.sleep(0.2)
            finally:
                s.close()
            second = subprocess.run(
                [*CLI, "run", "--robot-id", "twin", "--zenoh-config", str(cfg)],
                capture_output=True,
                text=True,
                timeout=30,
            )
            assert second.returncode != 0
            assert "already served" in second.stderr and f"pid {first.pid}" in second.stderr, second.stderr
            assert first.poll() is None  # the first keeps running
            out = subprocess.run(
                client_argv(router.endpoint, None, "fleet"), capture_output=True, text=True, timeout=30
            )
            assert out.returncode == 0 and "twin" in out.stdout and "CONFLICT" not in out.stdout, out
        finally:
            first.terminate()
            first.wait(10)


def test_busy_listen_endpoint_exits_with_a_clear_message():
    port = free_port()
    holder = zenoh.open(zc.service_config([f"tcp/127.0.0.1:{port}"]))
    try:
        out = subprocess.run(
            [*CLI, "run", "--robot-id", "busy", "--zenoh-listen", f"tcp://127.0.0.1:{port}"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert out.returncode == 1 and "is busy" in out.stderr and "--zenoh-listen" in out.stderr, out.stderr
        assert "Traceback" not in out.stderr
    finally:
        holder.close()


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--connect", "127.0.0.1:7447", "status"], "expected <protocol>/<host>:<port>"),
        (["--connect", "tcp/127.0.0.1:99999", "status"], "port 1..65535"),
        (["--zenoh-config", "/nonexistent.json5", "status"], "not found"),
        (["waypoints", "/nonexistent.json"], None),
    ],
)
def test_client_mistakes_are_one_line_no_traceback(argv, needle):
    out = subprocess.run([*CLI, "client", "--timeout", "0.3", *argv], capture_output=True, text=True, timeout=30)
    assert out.returncode in (2, 3) and "Traceback" not in out.stderr, out.stderr
    if needle:
        assert needle in out.stderr and out.returncode == 2


async def test_client_sees_its_service_killed_and_exits_3_within_2_s(tmp_path):
    """Case 7: SIGKILL the `p3dx-rt run` process under a driving `client circle`."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    svc = subprocess.Popen(
        [*CLI, "run", "--robot-id", "victim", "--zenoh-listen", ep],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    cli = None
    try:
        end = time.monotonic() + 20
        while True:
            st = subprocess.run(
                client_argv(ep, "victim", "--timeout", "0.5", "status"),
                capture_output=True,
                text=True,
                timeout=30,
            )
            if st.returncode == 0 and "IDLE" in st.stdout:
                break
            assert time.monotonic() < end, st.stderr
            await asyncio.sleep(0.3)
        cli = subprocess.Popen(
            client_argv(ep, "victim", "circle", "--radius", "0.5", "--quiet"),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        end = time.monotonic() + 15
        while "started" not in (line := cli.stdout.readline()):
            assert time.monotonic() < end and line, cli.stderr.read()
        await asyncio.sleep(1.0)
        t_kill = time.monotonic()
        svc.send_signal(signal.SIGKILL)
        rc = await asyncio.to_thread(cli.wait, 10)
        dt = time.monotonic() - t_kill
        err = cli.stderr.read()
        assert rc == 3, (rc, err)
        assert dt < 2.0, dt
        assert "gone" in err and "Traceback" not in err, err
    finally:
        for p in (cli, svc):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(5)
        if cli is not None:
            cli.stdout.close()
            cli.stderr.close()


def test_status_into_a_closed_pipe_is_quiet():
    out = subprocess.run(
        f"{sys.executable} -m p3dx_rt.services.cli client --connect tcp/127.0.0.1:{free_port()} "
        "--timeout 0.3 status --json | head -c 0",
        shell=True,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert "Traceback" not in out.stderr, out.stderr


async def test_a_subscriber_that_blocks_does_not_stall_telemetry_and_state_still_arrives(svc_ep):
    """A viewer whose callback blocks for 1 s per event (its session stops reading) during an event
    burst: telemetry keeps flowing to everyone else, and a state change is seen promptly."""
    svc, robot, ep, name, bridge = svc_ep
    slow = zenoh.open(zc.client_config([ep]))
    healthy = zenoh.open(zc.client_config([ep]))
    tel: list[float] = []
    states: list[tuple[float, str]] = []
    # the slow callbacks block 1 s each until the test ends, then return at once: a backlog of
    # blocked callbacks would otherwise hold the interpreter's exit for minutes
    done = threading.Event()
    subs = [
        slow.declare_subscriber(f"p3dx/{name}/events", lambda s: done.wait(1.0)),
        slow.declare_subscriber(f"p3dx/{name}/state", lambda s: done.wait(1.0)),
        healthy.declare_subscriber(f"p3dx/{name}/telemetry", lambda s: tel.append(time.monotonic())),
        healthy.declare_subscriber(
            f"p3dx/{name}/state", lambda s: states.append((time.monotonic(), json.loads(s.payload.to_bytes())["state"]))
        ),
    ]
    try:
        await asyncio.sleep(0.5)
        burst = time.monotonic()
        for _ in range(2000):  # ~4 MB of events on the reliable lane: more than the slow reader's buffers
            bridge._on_event(
                ServiceEvent.from_dict(
                    {
                        "kind": "rejected",
                        "t": svc.clock(),
                        "state": svc.state.value,
                        "command": "arm",
                        "reason": "burst " + "x" * 1900,
                    }
                )
            )
        svc.arm()
        t_arm = time.monotonic()
        await asyncio.sleep(3.0)
        window = [t for t in tel if t > burst]
        gaps = [b - a for a, b in zip(window, window[1:], strict=False)]
        assert len(window) >= 20, len(window)  # ~10 Hz for 3 s
        assert max(gaps) < 0.5, max(gaps)
        seen = [t for t, st in states if st == "READY" and t >= t_arm]
        assert seen and seen[0] - t_arm < 1.0, states[-5:]
        assert svc.stats.misses < 3
        c = bridge._counters()
        assert c["events_dropped"] == 0 and c["reliable_high_water"] > 100  # the burst queued, nothing lost
    finally:
        done.set()
        for s in subs:
            s.undeclare()
        slow.close()
        healthy.close()
