"""The hot path: the tick inside the SIP callback, the inline step's budget, the e-stop interrupt.

Real TCP to the in-process fake robot; the service runs in the test's main thread (where the step
guard can own SIGALRM), as `p3dx-rt run` does.
"""

from __future__ import annotations

import asyncio
import signal
import threading
import time
from typing import Any

import pytest
from support import service_config, start_service, wait_for

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer
from p3dx_rt.safety import ServiceState
from p3dx_rt.services.runtime.loop_tools import StepAborted, StepGuard
from p3dx_rt.services.runtime.robot_service import _default_controller

S = ServiceState
LINE = {"type": "line", "speed": 0.3, "profile": "none"}


# ------------------------------------------------------------------------------------ the guard
def test_guard_aborts_an_overrunning_step_and_keeps_an_outer_timer() -> None:
    fired: list[int] = []
    prev = signal.signal(signal.SIGALRM, lambda *_: fired.append(1))
    guard = StepGuard.create()  # chains to the handler just installed
    assert guard is not None
    try:
        signal.setitimer(signal.ITIMER_REAL, 5.0)  # someone else's alarm (pytest-timeout does this)
        t0 = time.monotonic()
        with pytest.raises(StepAborted) as exc:
            guard.run(lambda: time.sleep(2.0), 0.05)
        assert exc.value.why == "overrun" and time.monotonic() - t0 < 0.5 and guard.overruns == 1
        remaining, _ = signal.getitimer(signal.ITIMER_REAL)
        assert 4.0 < remaining <= 5.0  # the outer timer survived, minus the time spent
        assert guard.run(lambda: 42, 0.05) == 42  # a quick step returns normally
        signal.setitimer(signal.ITIMER_REAL, 0.02)  # an alarm outside any step reaches its owner
        time.sleep(0.1)
        assert fired == [1]
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        guard.close()
        signal.signal(signal.SIGALRM, prev)


def test_guard_interrupt_from_another_thread_aborts_a_blocked_step() -> None:
    guard = StepGuard.create()
    assert guard is not None
    try:
        assert guard.interrupt() is False  # nothing running: nothing to abort
        threading.Timer(0.05, guard.interrupt).start()
        ev = threading.Event()
        t0 = time.monotonic()
        with pytest.raises(StepAborted) as exc:
            guard.run(ev.wait, 5.0)  # a lock wait: interruptible
        assert exc.value.why == "estop" and time.monotonic() - t0 < 1.0 and guard.interrupts == 1
    finally:
        guard.close()


def test_services_in_one_process_share_the_guard_until_the_last_closes() -> None:
    before = signal.getsignal(signal.SIGALRM)
    a, b = StepGuard.create(), StepGuard.create()
    assert a is not None and a is b
    a.close()  # the first service stops: the second must keep its guard
    with pytest.raises(StepAborted):
        b.run(lambda: time.sleep(1.0), 0.02)
    b.close()
    assert signal.getsignal(signal.SIGALRM) == before
    c = StepGuard.create()  # a fresh one after all closed
    assert c is not None and c is not a
    c.close()


def test_guard_is_unavailable_off_the_main_thread() -> None:
    out: list[Any] = []
    th = threading.Thread(target=lambda: out.append(StepGuard.create()))
    th.start()
    th.join()
    assert out == [None]


# ------------------------------------------------------------------------------- in the service
class Gated:
    """The real controller; `block` makes steps wait on an event (a hang), `delay` sleeps."""

    def __init__(self, config: Any) -> None:
        self.inner, self.mapper = _default_controller(config)
        self.block = False
        self.delay = 0.0
        self.release = threading.Event()
        self.entered: list[float] = []
        self.returned: list[float] = []

    def reset(self) -> None:
        self.inner.reset()

    def step(self, *a: Any) -> Any:
        self.entered.append(time.monotonic())
        if self.block:
            self.release.wait()
        if self.delay:
            time.sleep(self.delay)
        out = self.inner.step(*a)
        self.returned.append(time.monotonic())
        return out


@pytest.fixture
async def tcp_robot():
    robot = FakeRobot(FakeRobotConfig(seed=3))
    server = FakeRobotServer(robot)
    host, port = await server.serve_tcp("127.0.0.1", 0)
    yield robot, f"tcp://{host}:{port}"
    await server.aclose()


async def _running(url: str, ctl: Gated) -> Any:
    r = await start_service(service_config(url), controller_factory=lambda c: (ctl, ctl.mapper))
    r.svc.arm()
    r.svc.start_trajectory(LINE)
    await asyncio.sleep(0.6)
    return r


async def test_ticks_run_inline_on_the_sip_without_the_worker(tcp_robot) -> None:
    robot, url = tcp_robot
    kind = "uvloop" if type(asyncio.get_running_loop()).__module__.startswith("uvloop") else "asyncio"
    ctl = Gated(service_config(url))
    r = await _running(url, ctl)
    svc = r.svc
    try:
        assert svc.state is S.RUNNING and svc.ticker.step.guard is not None
        loop = svc.status()["loop"]
        assert svc.inline_steps >= 4 and svc.worker_steps == 0 and svc.compute_timeouts == 0
        assert loop["inline_steps"] == svc.inline_steps and loop["worker_steps"] == 0
        assert loop["event_loop"] == kind  # status tells which loop runs the service
        assert svc.stats.ticks - svc.stats.window_timeouts >= 4  # SIP-triggered ticks
        assert robot.speeds[0] > 0.05  # it really drives
    finally:
        await r.close()


async def test_phase_locked_ticks_leave_the_tick_task_asleep_and_a_silent_window_wakes_it(tcp_robot) -> None:
    """SIP after SIP runs its tick inside `_on_sip` while the tick task sleeps on (nothing wakes at
    a window's opening); a window without a SIP wakes it at the window's end, and that tick's
    lateness is measured from there, not from the window's opening."""
    robot, url = tcp_robot
    ctl = Gated(service_config(url))
    r = await _running(url, ctl)
    svc = r.svc
    waits = 0
    real_wait = svc.ticker._wait_sip

    async def counting(loop: Any) -> Any:
        nonlocal waits
        waits += 1
        return await real_wait(loop)

    svc.ticker._wait_sip = counting  # type: ignore[method-assign]
    ticks: list[dict[str, Any]] = []
    svc.add_listener("telemetry", lambda d: ticks.append(d["tick"]))
    try:
        await asyncio.sleep(0.25)  # the task may be mid-wait (the original) when we start counting
        waits, n0, w0 = 0, svc.stats.ticks, svc.stats.window_timeouts
        await asyncio.sleep(1.0)
        sip_ticks = (svc.stats.ticks - n0) - (svc.stats.window_timeouts - w0)
        assert sip_ticks >= 8 and waits == 0  # ~10 ticks, the task never resumed
        assert all(t["wake_lateness"] == 0.0 for t in ticks if t["trigger"] == "sip")
        robot.faults.sips_paused = True  # one window without a SIP (not long enough to lose the link)
        await asyncio.sleep(0.15)
        robot.faults.sips_paused = False
        await wait_for(lambda: svc.stats.window_timeouts > w0, 1.0)
        timeouts = [t for t in ticks if t["trigger"] == "window-timeout"]
        # from the window end, not its opening (~2 W = 80 ms); uvloop's 1 ms timer may fire a little early
        assert timeouts and all(-0.002 <= t["wake_lateness"] < 0.06 for t in timeouts)
        assert svc.state is S.RUNNING and waits >= 1  # it woke for the silent window, then locked on again
        n1 = svc.stats.ticks
        await wait_for(lambda: svc.stats.ticks >= n1 + 3, 1.0)
        assert svc.stats.window_timeouts - w0 <= 3
    finally:
        await r.close()


async def test_a_hung_inline_step_costs_misses_and_a_safe_stop_not_the_loop(tcp_robot) -> None:
    robot, url = tcp_robot
    ctl = Gated(service_config(url))
    r = await _running(url, ctl)
    svc = r.svc
    try:
        misses0 = svc.stats.misses
        n0 = len(robot.received_commands)
        ctl.block = True  # the next step never returns on its own
        beats: list[float] = []
        t_hang = time.monotonic()
        while svc.state is not S.FAULT and time.monotonic() - t_hang < 3.0:
            beats.append(time.monotonic())
            await asyncio.sleep(0.02)
        assert svc.state is S.FAULT
        # the loop kept running: no gap of more than one error budget (50 ms) plus slack
        gaps = [b - a for a, b in zip(beats, beats[1:], strict=False)]
        assert max(gaps) < 0.2, max(gaps)
        assert svc.stats.misses - misses0 >= svc.config.loop.escalate_after_misses
        assert svc.compute_timeouts >= 1
        zeros = [c for _, c in list(robot.received_commands)[n0:] if c.cmd == Cmd.VEL and c.int_arg == 0]
        assert zeros
        assert svc.status()["state"] == "FAULT"  # and it still answers
    finally:
        ctl.release.set()
        await r.close()


async def test_estop_from_another_thread_aborts_a_slow_inline_step(tcp_robot) -> None:
    robot, url = tcp_robot
    ctl = Gated(service_config(url))
    r = await _running(url, ctl)
    svc = r.svc
    try:
        ctl.delay = 0.04  # inside the 50 ms budget: it runs inline, holding the loop 40 ms a tick
        await asyncio.sleep(0.3)
        assert svc.state is S.RUNNING
        marks: dict[str, float] = {}

        def shooter() -> None:
            n = len(ctl.entered)
            end = time.monotonic() + 2.0
            while len(ctl.entered) == n and time.monotonic() < end:
                time.sleep(0.0005)
            time.sleep(0.005)  # well inside the step
            marks["put"] = time.monotonic()
            svc.estop_threadsafe("test")

        th = threading.Thread(target=shooter)
        th.start()
        await wait_for(lambda: "put" in marks and svc.state is S.ESTOP, timeout=3)
        th.join()
        await wait_for(lambda: any(c.cmd == Cmd.E_STOP for _, c in robot.received_commands), timeout=1)
        t_wire = next(t for t, c in robot.received_commands if c.cmd == Cmd.E_STOP)
        assert t_wire - marks["put"] < 0.03  # not after the 40 ms step
        # the step that was running when the e-stop came never returned
        assert not [t for t in ctl.returned if marks["put"] < t < t_wire]
        assert svc.ticker.step.guard is not None and svc.ticker.step.guard.interrupts >= 1
    finally:
        await r.close()


async def test_estop_interrupt_when_no_step_runs_changes_nothing(tcp_robot) -> None:
    robot, url = tcp_robot
    r = await start_service(service_config(url))
    try:
        assert r.svc.interrupt_step() is False
        assert r.svc.state is S.IDLE
    finally:
        await r.close()


async def test_inline_overrun_falls_back_to_the_worker_then_returns(tcp_robot) -> None:
    robot, url = tcp_robot
    ctl = Gated(service_config(url))
    r = await _running(url, ctl)
    svc = r.svc
    try:
        ctl.delay = 0.08  # over the 50 ms budget once
        await wait_for(lambda: svc.compute_timeouts >= 1, timeout=2)
        ctl.delay = 0.0
        await wait_for(lambda: svc.state is S.FAULT, timeout=2)  # counted as hung: the safe stop
        assert svc.ticker.step.fallback_left > 0  # the worker runs steps for a while
        assert not svc.ticker.step.inline_ok()
    finally:
        await r.close()


# ------------------------------------------------------------------------- one control step
@pytest.mark.slow
def test_the_hot_path_holds_on_uvloop_too() -> None:
    """`p3dx-rt run` picks uvloop where it is installed (loop.event_loop = auto): the inline step,
    the guard's signals, the e-stop interrupt and the worker fallback must not depend on the loop.
    The tests above run on pytest's asyncio loop; here the same tests run on uvloop."""
    pytest.importorskip("uvloop")
    from p3dx_rt.services.runtime.loop_tools import run_loop

    async def each() -> None:
        for test in (
            test_ticks_run_inline_on_the_sip_without_the_worker,
            test_phase_locked_ticks_leave_the_tick_task_asleep_and_a_silent_window_wakes_it,
            test_a_hung_inline_step_costs_misses_and_a_safe_stop_not_the_loop,
            test_estop_from_another_thread_aborts_a_slow_inline_step,
            test_inline_overrun_falls_back_to_the_worker_then_returns,
        ):
            server = FakeRobotServer(FakeRobot(FakeRobotConfig(seed=3)))
            host, port = await server.serve_tcp("127.0.0.1", 0)
            try:
                await test((server.robot, f"tcp://{host}:{port}"))
            finally:
                await server.aclose()

    run_loop(each(), "uvloop")


def test_the_simulator_and_the_service_call_the_same_control_step(monkeypatch) -> None:
    """sample -> controller -> mapper -> quantise is one function (`p3dx_rt.control_step`)."""
    import p3dx_rt.control_step as cs
    import p3dx_rt.services.runtime.stepping as stepping
    import p3dx_rt.sim as sim
    from p3dx_rt.trajectories import Circle

    assert sim.control_step is cs.control_step and stepping.control_step is cs.control_step
    calls: list[bool] = []
    real = cs.control_step

    def counting(*a: Any, **k: Any) -> Any:
        calls.append(bool(k.get("quantise")))
        return real(*a, **k)

    monkeypatch.setattr(sim, "control_step", counting)
    res = sim.simulate(sim.SimConfig(trajectory=Circle(profile="none"), plant="arcos", duration_s=6.0))
    assert len(calls) >= 15 and all(calls)  # every sample, quantised as the wire is
    assert not res.diverged


def test_event_loop_choice_and_a_missing_uvloop(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    from p3dx_rt.config import ConfigError, load_config
    from p3dx_rt.services.runtime.loop_tools import loop_factory, run_loop

    assert loop_factory("asyncio") is None
    assert load_config(port="tcp://127.0.0.1:1").loop.event_loop == "auto"
    with pytest.raises(ConfigError, match="event_loop"):
        load_config(port="tcp://127.0.0.1:1", loop={"event_loop": "uv-loop"})  # a typo is refused
    monkeypatch.setitem(sys.modules, "uvloop", None)  # as if not installed
    assert loop_factory("auto") is None  # auto falls back to asyncio's own
    ran: list[bool] = []

    async def main() -> None:
        ran.append(True)

    with pytest.raises(ValueError, match="uvloop is not installed"):
        run_loop(main(), "uvloop")  # asked for by name: a clear error, nothing run
    assert not ran
