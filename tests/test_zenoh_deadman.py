"""Dead-man: the commanding client is a real `p3dx-rt client circle` process; kill or freeze it.

SIGKILL: its liveliness token vanishes at once -> owner_lost -> zero velocity (limit 0.5 s).
SIGSTOP: the token lives on for the Zenoh lease (10 s), but the heartbeats stop -> the service's
trajectory lease (1 s here) expires -> zero velocity (limit lease + 0.1 s; the bench records the
exact figures, the asserts here leave room for a loaded CI machine).
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import subprocess
import time

import pytest
from support import wait_for
from support.zenoh_service import client_argv, first_zero_after, zenoh_service

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.safety import ServiceState

S = ServiceState
LEASE_S = 1.0
pytestmark = [pytest.mark.slow, pytest.mark.timeout(90)]


@pytest.fixture
async def service():
    async with zenoh_service("dm", lease_s=LEASE_S) as z:
        yield z.svc, z.robot, z.ep, z.name


async def start_client(ep: str, robot_id: str, owner: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        client_argv(ep, robot_id, "--owner", owner, "circle", "--radius", "1.0", "--omega", "0.25", "--quiet"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


@pytest.mark.parametrize("sig,limit", [(signal.SIGKILL, 0.5), (signal.SIGSTOP, LEASE_S + 0.1)])
async def test_killed_or_frozen_client_stops_the_robot(service, sig, limit):
    svc, robot, ep, name = service
    proc = await start_client(ep, name, owner=f"victim-{sig.name.lower()}")
    try:
        await wait_for(lambda: svc.state is S.RUNNING or proc.poll() is not None, timeout=15)
        assert svc.state is S.RUNNING, proc.communicate(timeout=5)

        def vels() -> list[int | None]:
            return [c.int_arg for _, c in list(robot.received_commands) if c.cmd == Cmd.VEL]

        # it is really driving: several forward set points in a row on the wire
        await wait_for(lambda: len(v := vels()) >= 3 and all(x and x > 0 for x in v[-3:]), timeout=5)
        t_sig = time.monotonic()
        os.kill(proc.pid, sig)
        await wait_for(lambda: first_zero_after(robot, t_sig) is not None, timeout=limit + 1.0)
        dt = first_zero_after(robot, t_sig) - t_sig
        # generous margin for a loaded CI machine; exact figures: bench/bench_zenoh.py
        assert dt <= limit + 0.3, f"{sig.name}: zero velocity after {dt:.3f} s (limit {limit} s)"
        assert svc.state is not S.RUNNING and svc.safety.stop_latch is not None
        reason = svc.safety.stop_latch
        assert ("owner" in reason) if sig == signal.SIGKILL else ("lease" in reason), reason
        # nothing moves again by itself
        await asyncio.sleep(0.3)
        later = [c.int_arg for ts, c in list(robot.received_commands) if ts > t_sig + dt and c.cmd == Cmd.VEL]
        assert all(v == 0 for v in later), later
        assert math.isfinite(dt)
    finally:
        if proc.poll() is None:
            if sig == signal.SIGSTOP:
                os.kill(proc.pid, signal.SIGCONT)
            proc.kill()
        proc.wait(5)
        for f in (proc.stdout, proc.stderr):
            f and f.close()


async def test_client_exit_after_duration_stops_and_releases(service):
    svc, robot, ep, name = service
    proc = subprocess.Popen(
        client_argv(ep, name, "line", "--speed", "0.2", "--length", "5", "--duration", "1.5"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        out, err = await asyncio.to_thread(proc.communicate, timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "line started" in out and "duration 1.5 s elapsed" in out and "robot stopped" in out
    assert svc.state in (S.STOPPING, S.READY)
    assert [c.int_arg for _, c in list(robot.received_commands) if c.cmd == Cmd.VEL][-1] == 0
