"""The tick on its own: a `Ticker` driven on virtual time by a scripted host, with no service.

The host stands in for `RobotService` (it records the wire writes); the safety supervisor, the
loop statistics and the telemetry part are the real ones. SIPs are `RobotState`s handed to
`Ticker.offer` at virtual instants, as the service's SIP callback does.
"""

from __future__ import annotations

import asyncio
import math
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import pytest
from support import service_config, wait_for
from support.clock import VirtualClock

from p3dx_rt.loopstats import LoopStats
from p3dx_rt.mapping import quantise_pair
from p3dx_rt.safety import SafetySupervisor, ServiceState
from p3dx_rt.services.runtime.robot_service import _default_controller
from p3dx_rt.services.runtime.stepping import FALLBACK_TICKS
from p3dx_rt.services.runtime.telemetry import Telemetry
from p3dx_rt.services.runtime.ticking import IO_TURN_S, Ticker
from p3dx_rt.services.runtime.trajectory_prep import _Trajectory, prepare_trajectory
from p3dx_rt.state import RobotState

S = ServiceState
T = 0.1
LINE = {"type": "line", "speed": 0.2, "length": 5.0}


class _Notifier:
    enabled = False
    sent = 0
    watchdog_s = None

    def __init__(self) -> None:
        self.pets: list[float | None] = []

    def ready(self, status: str | None = None) -> bool:
        return True

    def status(self, text: str) -> bool:
        return True

    def watchdog(self, now: float | None = None) -> bool:
        self.pets.append(now)
        return True

    def stopping(self, status: str | None = None) -> bool:
        return True


class _Link:
    def __init__(self, sip_cycle_s: float) -> None:
        self.sip_cycle_s = sip_cycle_s


class _Controller:
    """The real controller; `hook` runs inside each step (to spend virtual time, block, or stop)."""

    def __init__(self, config: Any) -> None:
        self.inner, self.mapper = _default_controller(config)
        self.hook: Any = None
        self.steps = 0
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1
        self.inner.reset()

    def step(self, *a: Any) -> Any:
        self.steps += 1
        if self.hook is not None:
            self.hook()
        return self.inner.step(*a)


class Host:
    """The ticker's `TickHost`: the wire is a list."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.latest: RobotState | None = None
        self.client: _Link | None = _Link(rig.T)
        self.last_command = (0, 0)
        self.writes: list[tuple[float, float]] = []
        self.traj: _Trajectory | None = None

    def write_velocity(self, v: float, w: float) -> None:
        self.writes.append((v, w))
        self.last_command = quantise_pair(v, w)

    def write_zero(self) -> None:
        self.rig.safety.limiter.reset()
        self.write_velocity(0.0, 0.0)

    def current_trajectory(self) -> _Trajectory | None:
        return self.traj

    def end_trajectory(self) -> None:
        self.traj = None

    def current_controller(self) -> tuple[Any, Any]:
        return self.rig.ctl, self.rig.ctl.mapper

    def tasks_alive(self) -> bool:
        return True


class Rig:
    def __init__(self, period_s: float = T, **loop: Any) -> None:
        self.T = period_s
        self.config = service_config("fake://", loop={"period_s": period_s, "precise_timer": False, **loop})
        self.clock = VirtualClock()
        self.events: list[dict[str, Any]] = []
        self.ticks: list[dict[str, Any]] = []
        self.safety = SafetySupervisor(
            self.config.safety_limits(), self.config.safety_timeouts(), clock=self.clock, on_transition=self._on_tr
        )
        self.stats = LoopStats(warn_s=self.config.warn_s, error_s=self.config.error_s, escalate_after=3)
        self.telemetry = Telemetry(self.clock, state_name=lambda: self.safety.state.value, guard_view=dict)
        self.telemetry.add_listener("event", self.events.append)
        self.telemetry.add_listener("telemetry", lambda d: self.ticks.append(d["tick"]))
        self.ctl = _Controller(self.config)
        self.host = Host(self)
        self.notifier = _Notifier()
        self.ticker = Ticker(
            self.host,
            period_s=period_s,
            loop_config=self.config.loop,
            limits=self.config.limits,
            clock=self.clock,
            safety=self.safety,
            stats=self.stats,
            notifier=self.notifier,
            telemetry=self.telemetry,
            call_later=self.clock.call_later,
        )
        self.seq = 0

    def _on_tr(self, tr: Any) -> None:
        if tr.old is S.RUNNING and tr.new is not S.RUNNING:
            self.host.traj = None

    def deadline(self, k: int) -> float:
        sched = self.ticker.scheduler
        assert sched is not None
        return sched.origin + k * self.T

    def sip(self, t: float | None = None) -> bool:
        """A SIP at virtual time `t` (now by default), taken in as the service's SIP callback does."""
        if t is not None:
            self.clock.advance_to(t)
        self.seq += 1
        st = RobotState(t=self.clock.t, seq=self.seq, battery_v=13.0)
        self.host.latest = st
        self.safety.on_robot_state(st.t, v=0.0, omega=0.0, stall=False, bumpers=0, battery_v=13.0)
        handed = self.ticker.offer(st)
        self.ticker.schedule_check()
        return handed

    def connect_and_arm(self) -> None:
        sup = self.safety
        sup.on_connecting()
        sup.on_connected()
        sup.on_robot_state(self.clock.t, v=0.0, omega=0.0, stall=False, bumpers=0, battery_v=13.0)
        sup.arm()
        assert sup.state is S.READY

    def start_line(self) -> None:
        prep = prepare_trajectory(dict(LINE), self.safety.limits)
        sched = self.ticker.scheduler
        self.safety.start_trajectory(None, None)
        self.host.traj = _Trajectory(prep.spec, prep.built, sched.k if sched else 0, None)


@asynccontextmanager
async def running(rig: Rig) -> AsyncIterator[asyncio.Task[None]]:
    """The ticker started on this loop and its task waiting for the first window's SIP."""
    rig.connect_and_arm()
    rig.ticker.start(asyncio.get_running_loop())
    task = asyncio.create_task(rig.ticker.run())
    await wait_for(lambda: rig.ticker._sip_waiter is not None)
    try:
        yield task
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        rig.ticker.close()


async def _settle() -> None:
    """Let the loop run what the tick queued (telemetry, a handed-over tick)."""
    for _ in range(5):
        await asyncio.sleep(0)


# ------------------------------------------------------------------ phase lock
async def test_phase_locked_ticks_run_inside_the_sip_and_the_task_sleeps_on() -> None:
    rig = Rig(controller_thread=False)
    async with running(rig):
        rig.start_line()
        waiter = rig.ticker._sip_waiter
        for k in range(6):
            n = len(rig.host.writes)
            assert rig.sip(rig.deadline(k) + 0.003) is False  # not handed over: run here
            assert len(rig.host.writes) == n + 1  # the command is written before offer() returns
        await _settle()
        assert rig.ticker._sip_waiter is waiter  # the task never resumed
        assert rig.ticker.step.inline_steps == 6 and rig.ticker.step.worker_steps == 0 and rig.ctl.steps == 6
        assert [t["trigger"] for t in rig.ticks] == ["sip"] * 6
        assert [t["k"] for t in rig.ticks] == list(range(6))
        assert all(t["wake_lateness"] == 0.0 for t in rig.ticks)
        assert any(v > 0 for v, _ in rig.host.writes)  # the line drives forward
        assert len(rig.notifier.pets) == 6 and rig.stats.misses == 0


async def test_a_sip_before_the_window_is_only_the_latest_state() -> None:
    rig = Rig(controller_thread=False)
    async with running(rig):
        w = rig.config.loop.effective_window_s
        assert rig.sip(rig.deadline(0) - w - 0.01) is False
        assert rig.host.writes == [] and rig.stats.ticks == 0
        rig.sip(rig.deadline(0) - w / 2)  # inside the window: the tick runs
        assert rig.stats.ticks == 1 and len(rig.host.writes) == 1


# ------------------------------------------------------------------ missed deadlines
async def test_a_window_without_a_sip_wakes_the_task_for_a_window_timeout_tick() -> None:
    rig = Rig(controller_thread=False)
    async with running(rig):
        rig.sip(rig.deadline(0))
        w = rig.config.loop.effective_window_s
        rig.clock.advance_to(rig.deadline(1) + w + 0.001)  # window 1 ends without a SIP
        await wait_for(lambda: rig.stats.ticks == 2)
        assert rig.stats.window_timeouts == 1 and rig.host.writes[-1] == (0.0, 0.0)
        await _settle()
        assert [t["trigger"] for t in rig.ticks] == ["sip", "window-timeout"]


async def test_steps_over_budget_are_misses_and_three_in_a_row_stop_the_robot() -> None:
    rig = Rig(controller_thread=False)
    async with running(rig):
        rig.start_line()
        rig.sip(rig.deadline(0))
        assert rig.stats.misses == 0 and rig.safety.state is S.RUNNING
        # each step holds the loop past its budget (time moves; the timers can only run after it)
        rig.ctl.hook = lambda: setattr(rig.clock, "t", rig.clock.t + rig.stats.error_s + 0.01)
        for k in (1, 2):
            rig.sip(rig.deadline(k))
            assert rig.safety.state is S.RUNNING and rig.stats.misses == k
            await _settle()
        await _settle()
        assert [e["kind"] for e in rig.events] == ["deadline_miss", "deadline_miss"]
        assert rig.events[0]["budget_s"] == rig.stats.error_s and rig.events[0]["total_s"] > rig.stats.error_s
        rig.sip(rig.deadline(3))
        assert rig.safety.state is S.FAULT and rig.host.writes[-1] == (0.0, 0.0)
        await _settle()
        assert rig.events[-1]["kind"] == "deadline_escalation" and rig.events[-1]["safe_stop"] is True
        assert len(rig.notifier.pets) == 1  # only the healthy first tick fed the watchdog


# ------------------------------------------------------------------ the stale verdict
def test_the_stale_verdict_waits_one_io_turn_for_the_queued_sips() -> None:
    rig = Rig()
    rig.connect_and_arm()
    stale = rig.safety.timeouts.stale_state_s
    rig.clock.advance(stale + 0.05)  # the loop was held; its check timer runs before the reads
    rig.ticker.run_check()
    assert rig.safety.state is S.READY and rig.stats.stale_deferred == 1
    rig.safety.on_robot_state(rig.clock.t, v=0.0, omega=0.0, stall=False, bumpers=0, battery_v=13.0)  # read now
    rig.clock.advance(IO_TURN_S)
    rig.ticker.run_check()
    assert rig.safety.state is S.READY and rig.safety.counters.stale_faults == 0
    # a link that is really silent: the check timer (armed at the rule's instant) holds the verdict
    # one turn, then faults
    last = rig.safety.last_sip_t
    assert last is not None
    rig.clock.advance_to(last + stale + 0.0015)
    assert rig.safety.state is S.READY and rig.stats.stale_deferred == 2
    rig.clock.advance(IO_TURN_S)
    assert rig.safety.state is S.FAULT and "stale state" in (rig.safety.fault_reason or "")
    assert rig.clock.t - last < stale + 0.0015 + IO_TURN_S + 1e-9


async def test_the_check_timer_is_armed_at_the_safety_deadline() -> None:
    rig = Rig(controller_thread=False)
    async with running(rig):
        rig.sip(rig.deadline(0))
        due = rig.safety.next_deadline()
        assert math.isfinite(due) and min(rig.clock.pending()) <= due + 0.002
        rig.clock.advance_to(due + 0.01 + IO_TURN_S)  # silence: the timer (and its one-turn wait) fires
        assert rig.safety.state is S.FAULT and "stale state" in (rig.safety.fault_reason or "")


# ------------------------------------------------------------------ overrun -> worker
async def test_an_inline_step_that_overruns_is_aborted_and_the_next_steps_go_to_the_worker() -> None:
    rig = Rig(controller_thread=True, inline_step=True)
    release = threading.Event()
    async with running(rig):
        assert rig.ticker.step.guard is not None  # the SIGALRM guard (the test runs on the main thread)
        rig.start_line()
        rig.ctl.hook = lambda: release.wait(5.0)  # a hang: only the guard's budget ends it
        rig.sip(rig.deadline(0))
        step = rig.ticker.step
        assert step.compute_timeouts == 1 and step.fallback_left == FALLBACK_TICKS and rig.ctl.resets >= 1
        assert rig.host.writes[-1] == (0.0, 0.0) and rig.stats.misses == 1
        rig.ctl.hook = None
        # the controller counts as hung until the escalation; the SIP hands the tick to the task
        assert rig.sip(rig.deadline(1)) is True
        await wait_for(lambda: rig.stats.ticks == 2)
        rig.sip(rig.deadline(2))
        await wait_for(lambda: rig.stats.ticks == 3)
        assert rig.safety.state is S.FAULT and step.inline_steps == 1 and step.worker_steps == 0
        # re-armed, the fallback still holds: the steps run on the worker thread, not inline
        rig.safety.reset()
        rig.safety.arm()
        rig.start_line()
        for k in (3, 4, 5):
            assert rig.sip(rig.deadline(k)) is True
            await wait_for(lambda k=k: rig.stats.ticks == k + 1)
        assert step.worker_steps == 3 and step.inline_steps == 1 and rig.safety.state is S.RUNNING
        assert step.fallback_left == FALLBACK_TICKS - 5
        assert any(v > 0 for v, _ in rig.host.writes[-3:])  # the worker's commands reached the wire
    release.set()


# ------------------------------------------------------------------ stop and e-stop
async def test_a_stop_that_lands_during_the_step_writes_zero_not_the_steps_command() -> None:
    rig = Rig(controller_thread=False)
    async with running(rig):
        rig.start_line()
        for k in range(3):
            rig.sip(rig.deadline(k))
        assert rig.host.writes[-1][0] > 0
        rig.ctl.hook = lambda: rig.safety.stop("operator stop")
        rig.sip(rig.deadline(3))
        assert rig.ctl.steps == 4 and rig.safety.state is S.STOPPING
        assert rig.host.writes[-1] == (0.0, 0.0)
        rig.ctl.hook = None
        rig.sip(rig.deadline(4))  # and every tick after it
        assert rig.host.writes[-1] == (0.0, 0.0) and rig.ctl.steps == 4


async def test_an_estop_interrupts_the_step_in_progress_and_nothing_is_written_after_it() -> None:
    """The interrupt lands while the step is blocked (sent from the step itself, so no thread has to
    be scheduled in time; tests/test_hot_path.py sends it from another thread to a real service)."""
    rig = Rig(controller_thread=True, inline_step=True)
    release = threading.Event()

    def hang() -> None:
        assert rig.ticker.interrupt_step() is True  # a step is running: the guard takes it
        release.wait(5.0)

    async with running(rig):
        rig.start_line()
        assert rig.ticker.interrupt_step() is False  # no step in progress: nothing to abort
        rig.sip(rig.deadline(0))
        n = len(rig.host.writes)
        rig.ctl.hook = hang
        rig.sip(rig.deadline(1))
        step = rig.ticker.step
        assert len(rig.host.writes) == n  # the aborted tick wrote nothing: the E_STOP bytes stand
        assert step.guard is not None and step.guard.interrupts == 1 and step.guard.overruns == 0
        assert step.compute_timeouts == 0 and step.fallback_left == 0  # an e-stop is not an overrun
        assert rig.ctl.resets == 0  # nor a half-updated controller to reset
    release.set()


def test_a_new_motion_does_not_inherit_the_quarantine_of_an_earlier_overrun() -> None:
    """An overrun quarantines the next ticks; if that motion ends (a stop, an e-stop, the end of
    the path) the next arm or start begins with a clean count, not with quarantined ticks."""
    from p3dx_rt.config import load_config
    from p3dx_rt.services.runtime.robot_service import RobotService
    from p3dx_rt.services.runtime.sdnotify import SdNotifier

    svc = RobotService(load_config(port="fake://quarantine"), notifier=SdNotifier({}))
    svc.ticker.step.quarantine_left = 2
    svc._reset_motion()  # what arm() and start_trajectory() run
    assert svc.ticker.step.quarantine_left == 0
