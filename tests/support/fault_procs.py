"""Fault rows with real processes: the service killed (SIGKILL / SIGTERM) as a subprocess over a
pty, and the commanding client (`p3dx-rt client circle`) killed or stopped behind the real Zenoh
bridge; plus the child mode those rows (and the soak) start:

    python -m support.fault_procs --child {circle,idle} -- <p3dx-rt run arguments>

(with tests/ on PYTHONPATH) runs the product's `p3dx-rt run` unchanged plus a driver task that arms
and starts a circle, printing RUNNING.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import sys
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Any

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer
from p3dx_rt.services.zenoh.router import free_port

from .fault_rig import CIRCLE, Rig, Row, S, _finish_row, wait_until

ROOT = Path(__file__).resolve().parents[2]

# ---------------------------------------------------------------------------------------------
# process-level rows: the service as a real subprocess over a pty


async def _start_child(
    port_url: str, *, env_extra: dict[str, str] | None = None, drive: str = "circle"
) -> asyncio.subprocess.Process:
    env = {k: v for k, v in os.environ.items() if not k.startswith("P3DX_RT_")}
    env.update({"P3DX_RT_LOOP__PERIOD_S": "0.1", "PYTHONPATH": os.pathsep.join((str(ROOT), str(ROOT / "tests")))})
    env.update(env_extra or {})
    return await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "support.fault_procs",
        "--child",
        drive,
        "--",
        "--port",
        port_url,
        "--no-zenoh",
        "--robot-id",
        "fault-child",
        cwd=str(ROOT),
        env=env,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )


async def _read_until(proc: asyncio.subprocess.Process, word: str, timeout: float) -> bool:
    assert proc.stdout is not None
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            line = await asyncio.wait_for(proc.stdout.readline(), timeout=t_end - time.monotonic())
        except TimeoutError:
            return False
        if not line:
            return False
        if line.decode().strip() == word:
            return True
    return False


@contextlib.asynccontextmanager
async def _running_child(
    row: Row, i: int, seed: int
) -> AsyncIterator[tuple[FakeRobot, asyncio.subprocess.Process] | None]:
    """A fake robot on a pty and a service child (driving a circle) on it, killed on the way out;
    None, with a crash counted on `row`, if run `i`'s child never reaches RUNNING."""
    robot = FakeRobot(FakeRobotConfig(seed=seed))
    async with FakeRobotServer(robot) as server:
        path = await server.serve_pty()
        proc = await _start_child(f"serial://{path}")
        try:
            if await _read_until(proc, "RUNNING", 20):
                yield robot, proc
            else:
                row.crashes += 1
                row.notes.append(
                    f"run {i}: child never reached RUNNING: {(await proc.stderr.read())[-500:]!r}"
                    if proc.stderr
                    else ""
                )
                yield None
        finally:
            await _kill(proc)


async def _kill(proc: asyncio.subprocess.Process) -> None:
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        await proc.wait()


async def row_service_sigkill(runs: int = 10, *, seed: int = 6) -> Row:
    """SIGKILL the service while the robot tracks: the fake's ARCOS watchdog halts it at 2 s."""
    row = Row("service SIGKILL (ARCOS watchdog)", goal_detect_s=2.15, goal_recover_s=None)
    for i in range(runs):
        async with _running_child(row, i, seed + i) as child:
            if child is None:
                continue
            robot, proc = child
            ok = await wait_until(lambda robot=robot: abs(robot.speeds[0]) > 0.1, 5)
            await asyncio.sleep(0.5)
            row.runs += 1
            t_kill = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            await proc.wait()
            last_rx = max(t for t, _ in robot.received_commands)
            moving_at_kill = abs(robot.speeds[0]) > 0.1
            t_halt = await wait_until(lambda robot=robot: robot.watchdog_trips > 0, 4.0)
            t_still = await wait_until(lambda robot=robot: robot.standing_still, 6.0)
            row.check("robot was moving when killed", bool(ok) and moving_at_kill)
            row.check("watchdog fired", t_halt is not None)
            if t_halt is not None:
                row.detect.append(t_halt - last_rx)
            row.check("robot stands still afterwards", t_still is not None)
            if t_still is not None:
                row.recover.append(t_still - t_kill)
            row.extra.setdefault("kill_to_halt_s", []).append(None if t_halt is None else round(t_halt - t_kill, 3))
    row.notes.append(
        "detect_s = watchdog trip - last byte the robot received (goal 2 s + one 10 ms control step "
        "+ 0.14 s margin for the fake's timer); recover_s = kill -> robot standing still"
    )
    return row


async def row_service_sigterm(runs: int = 10, *, seed: int = 7) -> Row:
    """SIGTERM while tracking: VEL 0, RVEL 0, ENABLE 0, CLOSE on the wire, exit 0 within 1 s."""
    row = Row("service SIGTERM (orderly stop)", goal_detect_s=None, goal_recover_s=1.0)
    for i in range(runs):
        async with _running_child(row, i, seed + i) as child:
            if child is None:
                continue
            robot, proc = child
            await wait_until(lambda robot=robot: abs(robot.speeds[0]) > 0.1, 5)
            await asyncio.sleep(0.3)
            row.runs += 1
            n0 = len(robot.received_commands)
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            rc = await asyncio.wait_for(proc.wait(), timeout=5)
            elapsed = time.monotonic() - t0
            row.recover.append(elapsed)
            await asyncio.sleep(0.05)
            after = [
                (c.cmd, c.int_arg)
                for _, c in list(robot.received_commands)[n0:]
                if c.cmd in (Cmd.VEL, Cmd.RVEL, Cmd.ENABLE, Cmd.CLOSE, Cmd.VEL2)
            ]
            want = [(Cmd.VEL, 0), (Cmd.RVEL, 0), (Cmd.ENABLE, 0), (Cmd.CLOSE,)]
            got = [a[: len(w)] for a, w in zip(after[-4:], want, strict=False)]
            row.check("exit status 0", rc == 0)
            row.check("VEL 0, RVEL 0, ENABLE 0, CLOSE are the last motion commands", got == want)
            row.check("robot session closed", not robot.streaming and not robot.motors_enabled)
            if got != want:
                row.notes.append(f"run {i}: tail {after[-6:]}")
    return row


# ---------------------------------------------------------------------------------------------
# the commanding client dies: dead-man through the real Zenoh bridge and the real client CLI


class ZenohFront:
    """The real Zenoh bridge on a rig's service, listening on a private loopback port."""

    def __init__(self, rig: Rig, robot_id: str = "faultbot") -> None:
        self.rig = rig
        self.robot_id = robot_id
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"

    async def __aenter__(self) -> ZenohFront:
        from p3dx_rt.services.zenoh import config as zc
        from p3dx_rt.services.zenoh.bridge import attach_zenoh

        cfg = zc.service_config(listen=[self.endpoint])
        # opening a session blocks briefly; the service loop is this loop, so that is acceptable here
        self.bridge = attach_zenoh(self.rig.service, cfg, self.robot_id)
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.bridge.aclose()


async def row_client_death(sig: str, runs: int = 10, *, seed: int = 8) -> Row:
    """`p3dx-rt client circle` (a real subprocess) owns the motion; SIGKILL or SIGSTOP it.

    Goals (issue 5): SIGKILL -> zero velocity on the wire within 0.5 s (the liveliness token
    vanishes); SIGSTOP -> within the application heartbeat timeout (lease_s) + 0.1 s.
    """
    kill = sig == "SIGKILL"
    row = Row(f"commanding client {sig} (dead-man)")
    async with Rig(front="tcp", seed=seed) as rig:
        lease = rig.config.timeouts.lease_s
        row.goal_detect_s = 0.5 if kill else lease + 0.1
        async with ZenohFront(rig) as zf:
            svc = rig.service
            for i in range(runs):
                env = {k: v for k, v in os.environ.items() if not k.startswith("P3DX_RT_")}
                proc = await asyncio.create_subprocess_exec(
                    sys.executable,
                    "-m",
                    "p3dx_rt.services.cli",
                    "client",
                    "--robot",
                    zf.robot_id,
                    "--connect",
                    zf.endpoint,
                    "--owner",
                    f"op{i}",
                    "circle",
                    "--quiet",
                    "--radius",
                    "1.0",
                    "--omega",
                    "0.25",
                    cwd=str(ROOT),
                    env=env,
                    stdout=asyncio.subprocess.DEVNULL,
                    stderr=asyncio.subprocess.PIPE,
                )
                try:
                    up = await wait_until(lambda proc=proc: svc.state is S.RUNNING or proc.returncode is not None, 25)
                    if up is None or svc.state is not S.RUNNING:
                        err = (await proc.stderr.read())[-400:] if proc.returncode is not None and proc.stderr else b""
                        row.notes.append(f"run {i}: client never got the robot RUNNING ({svc.state.value}) {err!r}")
                        row.check("client starts the trajectory", False)
                        continue
                    await wait_until(lambda: abs(rig.robot.speeds[0]) > 0.1, 5)
                    await asyncio.sleep(0.5)
                    row.runs += 1
                    n0 = len(rig.robot.received_commands)
                    t_k = time.monotonic()
                    proc.send_signal(signal.SIGKILL if kill else signal.SIGSTOP)

                    def zero_on_wire(n0: int = n0) -> bool:
                        return any(
                            c.cmd == Cmd.VEL and c.int_arg == 0 for _, c in list(rig.robot.received_commands)[n0:]
                        )

                    t_z = await wait_until(zero_on_wire, 5.0, step=0.002)
                    row.check("zero velocity on the wire", t_z is not None)
                    if t_z is not None:
                        zt = [
                            t for t, c in list(rig.robot.received_commands)[n0:] if c.cmd == Cmd.VEL and c.int_arg == 0
                        ][0]
                        row.detect.append(zt - t_k)
                    row.check(
                        "stopped, latched (needs a re-arm)",
                        svc.state is not S.RUNNING and svc.safety.stop_latch is not None,
                    )
                    t_still = await wait_until(lambda: rig.robot.standing_still, 5.0)
                    if t_still is not None:
                        row.recover.append(t_still - t_k)
                finally:
                    await _kill(proc)
                await wait_until(lambda: svc.state in (S.READY, S.IDLE), 5.0)
            row.extra = {"owners_lost": zf.bridge.counters.get("owners_lost"), "lease_s": lease}
        _finish_row(row, rig)
    row.notes.append(
        "detect_s = signal -> VEL 0 received by the fake robot; recover_s = signal -> robot standing still"
    )
    return row


# ---------------------------------------------------------------------------------------------
# child mode: the product's `p3dx-rt run`, plus a driver task that arms and starts a circle


def run_product_with_driver(driver: Callable[[Any], Awaitable[None]], argv: list[str]) -> int:
    """Run `p3dx_rt.services.cli.cmd_run.run(argv)` unchanged, plus ``driver(service)`` as a task on
    the service's loop (arming and starting motion in-process, standing in for an operator)."""
    import argparse as _ap

    from p3dx_rt.services.cli import cmd_run
    from p3dx_rt.services.runtime.robot_service import RobotService

    orig_run = RobotService.run

    async def driven_run(self: RobotService) -> None:
        t = asyncio.get_running_loop().create_task(driver(self))
        try:
            await orig_run(self)
        finally:
            t.cancel()

    RobotService.run = driven_run  # type: ignore[method-assign]
    parser = _ap.ArgumentParser()
    cmd_run.add_arguments(parser)
    return cmd_run.run(parser.parse_args(argv))


def child_main(drive: str, argv: list[str]) -> int:
    """The product's `p3dx-rt run`; a driver arms, starts the circle and prints RUNNING on stdout
    (the commanding side lives in this process so that the row needs no Zenoh)."""

    async def driver(svc: Any) -> None:
        while svc.state is not S.IDLE:
            await asyncio.sleep(0.02)
        if drive == "idle":
            print("IDLE", flush=True)
            return
        svc.arm()
        await asyncio.sleep(0.3)
        svc.start_trajectory(dict(CIRCLE))
        print("RUNNING", flush=True)

    return run_product_with_driver(driver, argv)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] != ["--child"] or len(argv) < 2:
        print("usage: python -m support.fault_procs --child {circle,idle} -- <p3dx-rt run arguments>", file=sys.stderr)
        return 2
    rest = argv[2:]
    if rest[:1] == ["--"]:
        rest = rest[1:]
    return child_main(argv[1], rest)


if __name__ == "__main__":
    raise SystemExit(main())
