"""Loop stalls: a stall shorter than the missed-deadline rule never FAULTs a service whose SIPs queued.

The rules: staleness is judged after the queued input is read (a SIP that waited in the socket while
the loop was blocked is not missing), and a step that starts with less than the guard's floor of its
budget left is a deadline miss and is skipped, not a hung controller. A stall of 3+ periods still
FAULTs, by the missed-deadline rule. Real ones on the fake robot (TCP on loopback), then the tick's
decisions with a virtual clock.
"""

from __future__ import annotations

import asyncio
import contextlib
import queue
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from support import Running, service_config, wait_for
from support.clock import VirtualClock

from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer
from p3dx_rt.safety import ServiceState
from p3dx_rt.services.runtime.robot_service import RobotService
from p3dx_rt.services.runtime.sdnotify import SdNotifier

S = ServiceState
LINE = {"type": "line", "length": 1.0, "speed": 0.2}


@contextlib.contextmanager
def robot_thread(kind: str = "tcp") -> Iterator[tuple[FakeRobot, str]]:
    """The fake robot on TCP 127.0.0.1 in a thread with its own event loop: it keeps sending SIPs
    (which queue in the socket) while the service's loop is blocked."""
    robot = FakeRobot(FakeRobotConfig(seed=1))
    ready: queue.Queue[tuple[asyncio.AbstractEventLoop, asyncio.Event, str]] = queue.Queue()

    async def serve() -> None:
        server = FakeRobotServer(robot)
        if kind == "pty":
            url = f"serial://{await server.serve_pty()}"
        else:
            host, port = await server.serve_tcp("127.0.0.1", 0)
            url = f"tcp://{host}:{port}"
        stop = asyncio.Event()
        ready.put((asyncio.get_running_loop(), stop, url))
        await stop.wait()
        await server.aclose()

    th = threading.Thread(target=asyncio.run, args=(serve(),), daemon=True)
    th.start()
    loop, stop, url = ready.get(timeout=10)
    try:
        yield robot, url
    finally:
        loop.call_soon_threadsafe(stop.set)
        th.join(timeout=5)


class SlowFirstSteps:
    """The service's own controller, whose first steps after a start take `delay_s` (cold caches)."""

    def __init__(self, config: Any, delay_s: float, n: int = 3) -> None:
        from p3dx_rt.services.runtime.robot_service import _default_controller

        self.inner, self.mapper = _default_controller(config)
        self.delay_s, self.left = delay_s, n

    def reset(self) -> None:
        self.inner.reset()

    def step(self, *a: Any) -> Any:
        if self.left > 0:
            self.left -= 1
            time.sleep(self.delay_s)
        return self.inner.step(*a)


async def _stalled_start(
    stall_s: float, period_s: float, slow_s: float = 0.0, kind: str = "tcp", before_deadline_s: float | None = None
) -> dict[str, Any]:
    """Arm, start a trajectory, then block the loop for `stall_s` at once (as a zenoh.open on it would);
    with `before_deadline_s`, the start and the stall come that long before a tick's deadline."""
    with robot_thread(kind) as (robot, url):
        return await _stalled_run(robot, url, stall_s, period_s, slow_s, before_deadline_s)


async def _stalled_run(
    robot: FakeRobot, url: str, stall_s: float, period_s: float, slow_s: float, before: float | None
) -> dict[str, Any]:
    cfg = service_config(url, loop={"period_s": period_s})
    factory = None
    if slow_s:

        def factory(c: Any) -> tuple[Any, Any]:
            ctl = SlowFirstSteps(c, slow_s)
            return ctl, ctl.mapper

    svc = RobotService(cfg, notifier=SdNotifier({}), controller_factory=factory)
    r = Running(svc)
    faults: list[str] = []
    svc.add_listener("state", lambda d: faults.append(str(d.get("reason"))) if d["to"] == "FAULT" else None)
    try:
        await wait_for(lambda: svc.state is S.IDLE, timeout=8)
        svc.arm()
        await wait_for(lambda: robot.motors_enabled and svc.state is S.READY, timeout=3)
        if before is not None:
            sched = svc.scheduler
            assert sched is not None
            await wait_for(lambda: 0 < sched.deadline - svc.clock() <= before, timeout=3, step=0.001)
        svc.start_trajectory(LINE)
        time.sleep(stall_s)  # the loop is blocked: SIPs queue in the socket
        # over when it FAULTs, or when the loop has ticked twice since and is out of any streak of
        # misses (a healthy tick ends one): the stall's misses and stale verdicts all come before
        loop, ticks0 = svc.stats, svc.stats.ticks
        await wait_for(lambda: faults or (loop.ticks >= ticks0 + 2 and loop.consecutive_misses == 0), timeout=5)
        st = svc.status()
        return {
            "faults": faults,
            "state": svc.state,
            "loop": st["loop"],
            "stale": svc.safety.counters.stale_faults,
            "timeouts": svc.compute_timeouts,
        }
    finally:
        await r.close()


# ------------------------------------------------------------------ real stalls on the fake robot
@pytest.mark.slow
@pytest.mark.parametrize("loop", ["asyncio", "uvloop"])
def test_a_0_3_s_stall_right_after_start_with_a_slow_first_step_never_faults(loop: str) -> None:
    """The stall ends past the tick's whole budget and the first step is slow (5 ms, cold): the
    step is skipped as a miss instead of aborted as a hung controller (which FAULTed 4 of 4)."""
    run: Any = asyncio.run
    if loop == "uvloop":
        uvloop = pytest.importorskip("uvloop")
        run = uvloop.run
    for _ in range(3):
        r = run(_stalled_start(0.3, 0.3, slow_s=0.005, before_deadline_s=0.08))
        assert r["faults"] == [] and r["state"] is S.RUNNING, r
        assert r["timeouts"] == 0 and r["loop"]["late_starts"] >= 1 and 1 <= r["loop"]["misses"] < 3


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["tcp", "pty"])
def test_a_0_3_s_stall_right_after_start_at_any_phase_never_faults(kind: str) -> None:
    for _ in range(3):
        r = asyncio.run(_stalled_start(0.3, 0.3, kind=kind))
        assert r["faults"] == [] and r["state"] is S.RUNNING and r["stale"] == 0, r


def test_a_stall_of_more_than_3_periods_still_faults_by_the_missed_deadline_rule() -> None:
    r = asyncio.run(_stalled_start(0.45, 0.1))
    assert r["faults"] and r["faults"][0].startswith("deadline escalation"), r
    assert r["stale"] == 0  # the queued SIPs were read: it was the deadlines, not the link


# ------------------------------------------------------------------ the rules, on a virtual clock
def _service(clock: VirtualClock) -> RobotService:
    svc = RobotService(service_config("fake://", loop={"period_s": 0.1}), clock=clock, notifier=SdNotifier({}))
    sup = svc.safety
    sup.on_connecting()
    sup.on_connected()
    sup.on_robot_state(clock.t, v=0.0, omega=0.0, stall=False, bumpers=0, battery_v=13.0)
    sup.arm()
    assert sup.state is S.READY
    return svc


def _sip(svc: RobotService, clock: VirtualClock) -> None:
    svc.safety.on_robot_state(clock.t, v=0.0, omega=0.0, stall=False, bumpers=0, battery_v=13.0)


def test_a_stale_verdict_waits_for_the_queued_sips_to_be_read() -> None:
    clock = VirtualClock()
    svc = _service(clock)
    clock.advance(0.37)  # the loop was held 0.37 s; its check timer runs before the socket is read
    svc.ticker.run_check()
    assert svc.safety.state is S.READY and svc.stats.stale_deferred == 1
    clock.advance(0.0005)
    _sip(svc, clock)  # the SIPs that queued meanwhile: the state is fresh
    clock.advance(0.002)
    svc.ticker.run_check()
    assert svc.safety.state is S.READY and svc.safety.counters.stale_faults == 0


def test_a_link_that_is_really_silent_still_faults_one_io_turn_later() -> None:
    from p3dx_rt.services.runtime.ticking import IO_TURN_S

    clock = VirtualClock()
    svc = _service(clock)
    clock.advance(0.37)
    svc.ticker.run_check()
    assert svc.safety.state is S.READY
    clock.advance(IO_TURN_S / 2)
    svc.ticker.run_check()
    assert svc.safety.state is S.READY  # still within the turn
    clock.advance(IO_TURN_S)
    svc.ticker.run_check()
    assert svc.safety.state is S.FAULT and "stale state" in (svc.safety.fault_reason or "")


def test_a_tick_that_finds_the_state_stale_before_the_read_is_a_miss_not_a_fault() -> None:
    from p3dx_rt.schedule import TickTiming

    clock = VirtualClock()
    svc = _service(clock)
    clock.advance(0.4)
    timing = TickTiming(
        k=5, deadline=clock.t - 0.3, wake_at=clock.t, woke=clock.t, started=clock.t, trigger="timer", skipped_before=0
    )
    ctx = svc.ticker._tick_prepare(timing, clock.t - 0.3)
    assert ctx.job is None and ctx.st is None and svc.ticker.step.missed
    assert svc.safety.state is S.READY


def test_a_step_that_starts_with_its_budget_spent_is_skipped_not_aborted() -> None:
    from p3dx_rt.services.runtime.loop_tools import StepGuard
    from p3dx_rt.services.runtime.stepping import STEP_FLOOR_S, TickCtx

    clock = VirtualClock()
    svc = _service(clock)
    svc.ticker.step.guard = StepGuard.create()
    assert svc.ticker.step.guard is not None
    calls: list[float] = []

    def slow_job() -> Any:
        calls.append(clock.t)
        time.sleep(0.005)  # longer than any floor: the old rule aborted it and blamed the controller
        raise AssertionError("not reached")

    try:
        for left in (0.0, STEP_FLOOR_S / 2, -0.2):
            ctx = TickCtx(None, clock.t - svc.stats.error_s + left, None)  # type: ignore[arg-type]
            ctx.job = slow_job
            assert svc.ticker.step.run_inline(ctx) is None
        assert (
            calls == []
            and svc.compute_timeouts == 0
            and svc.ticker.step.quarantine_left == 0
            and svc.ticker.step.fallback_left == 0
        )
        assert svc.ticker.step.missed and svc.stats.late_starts == 3
        # with the floor left the step runs
        ctx = TickCtx(None, clock.t - svc.stats.error_s + 0.05, None)  # type: ignore[arg-type]
        ctx.job = lambda: "stepped"
        assert svc.ticker.step.run_inline(ctx) == "stepped"
    finally:
        svc.ticker.step.guard.close()
