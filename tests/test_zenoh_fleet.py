"""Fleet: three `p3dx-rt run` services (each with its in-process fake robot) on one router process,
seen by one `p3dx-rt client fleet` and addressed one by one. Also the `run` -> bridge hook itself.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh
from support import wait_for
from support.contract import rig

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.services.remote.client import fleet
from p3dx_rt.services.remote.fleet import fleet_estop, fleet_reset
from p3dx_rt.services.zenoh import config as zc
from p3dx_rt.services.zenoh.router import RouterProcess, free_port

pytestmark = [pytest.mark.slow, pytest.mark.timeout(90)]
CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]


def client_json5(path: Path, endpoint: str) -> Path:
    path.write_text(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [endpoint]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )
    return path


def alive_robots(session: zenoh.Session) -> set[str]:
    return {str(r.ok.key_expr).split("/")[1] for r in session.liveliness().get("p3dx/*/alive", timeout=1.0) if r.ok}


def test_three_robots_on_one_router(tmp_path):
    ids = ["fleet-a", "fleet-b", "fleet-c"]
    with RouterProcess(listen=[f"tcp/127.0.0.1:{free_port()}"]) as router:
        ep = router.endpoint
        cfg = client_json5(tmp_path / "robot.json5", ep)
        procs = [
            subprocess.Popen(
                [*CLI, "run", "--port", "fake://", "--robot-id", rid, "--zenoh-config", str(cfg)],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            for rid in ids
        ]
        watcher = zenoh.open(zc.client_config([ep]))
        try:
            end = time.monotonic() + 30
            while alive_robots(watcher) != set(ids) and time.monotonic() < end:
                time.sleep(0.2)
            assert alive_robots(watcher) == set(ids)
            # one fleet client sees all three, with their state (once each service has answered once)
            wait_fleet(watcher, lambda st: st == dict.fromkeys(ids, "IDLE"))
            rows = cli_fleet(ep)
            assert [r["robot_id"] for r in rows] == ids
            assert {r["state"] for r in rows} == {"IDLE"}
            # commands reach exactly the addressed robot
            out = subprocess.run(
                [*CLI, "client", "--connect", ep, "--robot", "fleet-b", "arm"],
                capture_output=True,
                text=True,
                timeout=30,
            )
            assert out.returncode == 0 and "state READY" in out.stdout, out.stderr
            wait_fleet(watcher, lambda st: st.get("fleet-b") == "READY")
            states = {r["robot_id"]: r["state"] for r in cli_fleet(ep)}
            assert states == {"fleet-a": "IDLE", "fleet-b": "READY", "fleet-c": "IDLE"}
            out = subprocess.run(
                [*CLI, "client", "--connect", ep, "--robot", "fleet-c", "status", "--json"],
                capture_output=True,
                text=True,
                timeout=30,
            )
            assert json.loads(out.stdout)["state"] == "IDLE"
            # a robot that stops leaves the fleet
            procs[0].send_signal(signal.SIGTERM)
            assert procs[0].wait(10) == 0
            end = time.monotonic() + 5
            while "fleet-a" in alive_robots(watcher) and time.monotonic() < end:
                time.sleep(0.1)
            assert alive_robots(watcher) == {"fleet-b", "fleet-c"}
        finally:
            watcher.close()
            for p in procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
                if p.stderr:
                    p.stderr.close()


def cli_fleet(ep: str, timeout: float = 20.0) -> list[dict[str, Any]]:
    """`p3dx-rt client fleet --json` until every robot answered (a loaded service can miss one
    query): a row carries a state it got, or says it got none."""
    end = time.monotonic() + timeout
    while True:
        cmd = [*CLI, "client", "--connect", ep, "fleet", "--json"]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, out.stderr
        rows: list[dict[str, Any]] = json.loads(out.stdout.strip().splitlines()[-1])
        for r in rows:
            assert r["answered"] or r["state"] is None, r
        if all(r["answered"] for r in rows) or time.monotonic() > end:
            return rows


def wait_fleet(session: zenoh.Session, ok: Callable[[dict[str, str | None]], bool], timeout: float = 20.0) -> None:
    """Until every robot has answered its status with the states `ok` wants (services open their
    bridge in the background, so the first queries can find a robot alive but not yet serving)."""
    end = time.monotonic() + timeout
    seen: dict[str, str | None] = {}
    while time.monotonic() < end:
        seen = {r["robot_id"]: r["state"] for r in fleet(session, timeout=2.0) if r["answered"]}
        if ok(seen):
            return
    raise AssertionError(f"fleet states not reached: {seen}")


def test_fleet_says_no_answer_for_a_robot_that_is_alive_but_does_not_answer(zenoh_pair) -> None:
    """A live token without a status reply is listed as 'no answer', never with a state."""
    token = zenoh_pair.robot.liveliness().declare_token("p3dx/ghost-1/alive")
    try:
        base = [*CLI, "client", "--connect", zenoh_pair.endpoint, "--timeout", "1", "fleet"]
        out = subprocess.run(base, capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, out.stderr
        line = next(ln for ln in out.stdout.splitlines() if "ghost-1" in ln)
        assert "no answer" in line and "?" not in line and "None" not in line
        out = subprocess.run([*base, "--json"], capture_output=True, text=True, timeout=30)
        (row,) = json.loads(out.stdout.strip().splitlines()[-1])
        assert row["robot_id"] == "ghost-1" and row["answered"] is False and row["state"] is None
    finally:
        token.undeclare()


def test_client_without_a_service_says_so(tmp_path):
    port = free_port()
    out = subprocess.run(
        [*CLI, "client", "--connect", f"tcp/127.0.0.1:{port}", "status"], capture_output=True, text=True, timeout=30
    )
    assert out.returncode == 3
    assert "cannot open a Zenoh session" in out.stderr


async def test_forged_fleet_tokens_latch_but_stay_bounded() -> None:
    """A flood of forged fleet e-stop tokens: the robot latches (fail-safe), holds at most a few
    tokens of its own and remembers a bounded number of fleet ids."""
    async with rig("ff") as r:
        s = await asyncio.to_thread(zenoh.open, zc.client_config([r.ep]))
        try:
            toks = [s.liveliness().declare_token(f"p3dx/forger/fleet_estop/{i:016x}") for i in range(50)]
            toks.append(s.liveliness().declare_token("p3dx/forger/fleet_estop/NOT-HEX"))
            await wait_for(lambda: any(c.cmd == Cmd.E_STOP for _, c in list(r.robot.received_commands)), timeout=5)
            await wait_for(lambda: len(r.bridge._fleet_seen) >= 50, timeout=5)
            assert len(r.bridge._fleet_tokens) <= 4
        finally:
            await asyncio.to_thread(s.close)


async def test_a_fleet_reset_by_an_operator_clears_every_latched_robot_and_none_re_latches() -> None:
    async with rig("fa") as r1, rig("fb", ep=r1.ep) as r2:
        op = await asyncio.to_thread(zenoh.open, zc.client_config([r1.ep]))
        try:
            await asyncio.to_thread(fleet_estop, op, source="test", bound_s=1.0)
            for r in (r1, r2):
                await wait_for(lambda r=r: any(c.cmd == Cmd.E_STOP for _, c in list(r.robot.received_commands)))
                await r.at_rest()
            t0 = (r1.wire.now(), r2.wire.now())
            res = await asyncio.to_thread(fleet_reset, op, owner="lab-op")
            assert res == {r1.name: "ok", r2.name: "ok"}, res
            for r, t in zip((r1, r2), t0, strict=True):
                assert r.wire.disables(t) >= 1  # the reset's motors-off on each robot's own link
            await wait_for(lambda: not r1.bridge._fleet_tokens and not r2.bridge._fleet_tokens, timeout=3)
            assert r1.wire.estops(t0[0]) == 0 and r2.wire.estops(t0[1]) == 0
        finally:
            await asyncio.to_thread(op.close)
