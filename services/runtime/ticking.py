"""`Ticker`: the tick task, one tick, the controller step (inline or on the worker), the safety timer.

An owned part of `RobotService` (`service.ticker`), built from its `TickHost` (the service: the
latest state, the link, the wire writes, the controller and the current trajectory), the safety
supervisor, the loop statistics, the notifier and the telemetry part, so it is driven on virtual
time by tests/test_ticker.py without a service. It owns the scheduler, the precise timer, the safety
check timer and the `Stepper` (stepping.py: the step guard, the worker, the step counters).

Phase-locked, the tick runs inside the SIP callback (`offer`) on the normal path. See docs/service.md
(hot path; loop stalls): a stall shorter than the missed-deadline rule never FAULTs, because the
stale verdict waits one I/O turn and a step started too late is skipped as a miss.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from functools import partial
from typing import TYPE_CHECKING, Protocol

from p3dx_rt.control_step import Controller, ControlOutput, ControlStep
from p3dx_rt.loopstats import LoopStats, TickStats
from p3dx_rt.safety import SafetySupervisor, ServiceState, StopReason
from p3dx_rt.schedule import TickScheduler, TickTiming
from p3dx_rt.services.runtime.loop_tools import PreciseTimer, resolve_with
from p3dx_rt.services.runtime.stepping import CallLater, Handle, Stepper, TickCtx, run_job
from p3dx_rt.services.runtime.trajectory_prep import _Trajectory

if TYPE_CHECKING:
    from p3dx_rt.config import LimitsConfig, LoopConfig
    from p3dx_rt.mapping import VelocityMapper
    from p3dx_rt.reference import RefSample
    from p3dx_rt.services.runtime.robot_link import RobotLink
    from p3dx_rt.services.runtime.telemetry import Telemetry
    from p3dx_rt.state import RobotState

__all__ = ["IO_TURN_S", "CallLater", "Notifier", "TickHost", "Ticker"]

log = logging.getLogger("p3dx_rt.service")
S = ServiceState


#: A stale-state verdict waits this long for the loop to read what is queued in its transports.
IO_TURN_S = 0.002


class Notifier(Protocol):
    """What the service tells its supervisor (systemd's sd_notify: `sdnotify.SdNotifier`)."""

    sent: int  # messages delivered
    watchdog_s: float | None  # systemd's WatchdogSec, None without one

    @property
    def enabled(self) -> bool: ...  # a notify socket is configured
    def ready(self, status: str | None = None) -> bool: ...
    def status(self, text: str) -> bool: ...
    def watchdog(self, now: float | None = None) -> bool: ...
    def stopping(self, status: str | None = None) -> bool: ...


class TickHost(Protocol):
    """What the tick reads and does through its owner (`RobotService`)."""

    #: the freshest state (None: none since the link came up)
    latest: RobotState | None
    #: the attached link (None: not connected)
    client: RobotLink | None
    #: the last command written, as the integers on the wire (for telemetry)
    last_command: tuple[int, int]

    def write_velocity(self, v: float, w: float) -> None: ...  # the gated command, now
    def write_zero(self) -> None: ...  # zero velocity now (and the limiter reset)
    def current_trajectory(self) -> _Trajectory | None: ...
    def end_trajectory(self) -> None: ...  # the trajectory ran its course
    def current_controller(self) -> tuple[Controller | None, VelocityMapper | None]: ...
    def tasks_alive(self) -> bool: ...  # the watchdog is fed only while every task lives


class Ticker:
    """The service's tick (see the module docstring); `run()` is the tick task."""

    def __init__(
        self,
        host: TickHost,
        *,
        period_s: float,
        loop_config: LoopConfig,
        limits: LimitsConfig,
        clock: Callable[[], float],
        safety: SafetySupervisor,
        stats: LoopStats,
        notifier: Notifier,
        telemetry: Telemetry,
        call_later: CallLater | None = None,
    ) -> None:
        self._host = host
        self.T = period_s
        self._lc = loop_config
        self._limits = limits
        self._clock = clock
        self._safety = safety
        self.stats = stats
        self._notifier = notifier
        self._telemetry = telemetry
        self._call_later = call_later
        self._loop: asyncio.AbstractEventLoop | None = None
        self.scheduler: TickScheduler | None = None
        self.timer: PreciseTimer | None = None
        self.step = Stepper(
            loop_config=loop_config,
            period_s=period_s,
            clock=clock,
            stats=stats,
            safety=safety,
            controller=host.current_controller,
            event=telemetry.event,
        )
        self._sip_waiter: asyncio.Future[RobotState | None] | None = None
        self._window_end_handle: Handle | None = None
        self._check_timer: Handle | None = None
        self._check_at = math.inf
        self._last_used_seq: int | None = None
        self._stale_wait: tuple[float, float] | None = None  # (last SIP time, until) of a held stale verdict

    # ================================================================= life
    def start(self, loop: asyncio.AbstractEventLoop, *, precise_timer: bool = False) -> None:
        """On the loop, before `run()`: the worker, the step guard, the timer and the scheduler."""
        self._loop = loop
        if self._call_later is None:
            self._call_later = loop.call_later
        self.step.start(loop, self._call_later)
        lc = self._lc
        if precise_timer:
            self.timer = PreciseTimer.create(loop)
        self.scheduler = TickScheduler(
            self.T, origin=self._clock() + self.T, phase_lock=lc.phase_lock, window_s=lc.effective_window_s
        )

    def close(self) -> None:
        """Cancel the timers, stop the worker, restore the guard's signal handlers."""
        for handle in (self._check_timer, self._window_end_handle):
            if handle is not None:
                handle.cancel()
        self._check_timer = self._window_end_handle = None
        self.step.close()
        if self.timer is not None:
            self.timer.close()

    def link_changed(self) -> None:
        """A new session: its SIP numbers start afresh."""
        self._last_used_seq = None

    def link_lost(self) -> None:
        """The link went down: a waiting tick stops waiting for a SIP."""
        waiter = self._sip_waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    def offer(self, st: RobotState) -> bool:
        """A SIP arrived (its state already taken in): run the tick it opens, or hand it to the task.

        True when the waiting tick task was handed the tick: what the SIP still has to do (odometry,
        readings) should queue behind it on the loop.
        """
        waiter = self._sip_waiter
        sched = self.scheduler
        if waiter is None or waiter.done() or sched is None:
            return False
        # the window [d - W, d + W] as `wake_at`, `sip_in_window` and `_fresh` compute it, read once
        d = sched.origin + sched.k * sched.period + sched.offset
        t = st.t
        if t < d - sched.window:
            return False  # a SIP before the window opens is only the latest state; the wait goes on
        if st.seq != self._last_used_seq and t <= d + sched.window and self.step.inline_ok():
            # the hot path: the tick runs here, the command is written before we return; the
            # tick task sleeps on, now until the end of the next window
            self._tick_on_sip(st, d)
            self._rearm_window_end()
            return False
        waiter.set_result(st)
        return self._loop is not None

    # ================================================================= safety timer
    def _next_check(self) -> float:
        return self._safety.next_deadline()

    def schedule_check(self) -> None:
        """Keep one timer armed at the earliest safety deadline, so timeouts don't wait for a tick."""
        call_later = self._call_later
        if call_later is None:
            return
        # lazily: deadlines only move later on refresh; re-arm when the new one is earlier
        at = self._next_check()
        if at >= self._check_at - 1e-4 and self._check_timer is not None:
            return
        if self._check_timer is not None:
            self._check_timer.cancel()
        self._check_at = at
        if math.isfinite(at):
            delay = max(0.0, at - self._clock()) + 0.001
            self._check_timer = call_later(delay, self.run_check)
        else:
            self._check_timer = None

    def run_check(self) -> None:
        self._check_timer = None
        self._check_at = math.inf
        self._check(self._clock())
        self.schedule_check()

    def _check(self, now: float) -> bool:
        """`safety.check(now)`, with the stale-state verdict held for one I/O turn; False while held."""
        sup = self._safety
        last = sup.last_sip_t
        # not stale (every tick on a live link): `_stale_waiting`'s first test, without the call
        if not sup.linked or last is None or now - last <= sup.timeouts.stale_state_s or not self._stale_waiting(now):
            sup.check(now)
            return True
        # every other timeout, as of the last instant the state was not yet stale
        sup.check(min(now, (sup.last_sip_t or now) + sup.timeouts.stale_state_s))
        return False

    def _stale_waiting(self, now: float) -> bool:
        """Whether the stale rule would fire at `now` but the transports may not have been read since
        (a timer can run before the reader callbacks of the same wake-up): the verdict waits
        `IO_TURN_S`; the check timer, armed at once for a passed deadline, gives it."""
        sup = self._safety
        last = sup.last_sip_t
        if not sup.linked or last is None or now - last <= sup.timeouts.stale_state_s:
            return False
        if sup.state in (S.FAULT, S.ESTOP):
            return False
        wait = self._stale_wait
        if wait is not None and wait[0] == last:
            return now < wait[1]
        self._stale_wait = (last, now + IO_TURN_S)
        self.stats.stale_deferred += 1
        return True

    # ================================================================= the tick
    async def run(self) -> None:
        """Sleep to each deadline; phase-locked, wait for the SIP that runs the tick.

        Phase-locked and linked, nothing wakes at a window's opening: the wait for the next SIP
        starts right after a tick, a SIP inside the window runs the tick within `_on_sip` (no loop
        iteration between the SIP's bytes and the command's) and moves the wait on to the next
        window, so this task sleeps through tick after tick. It resumes only when a window ends
        without a SIP (the window-timeout tick), when a SIP hands it the tick (worker fallback), or
        when the link goes down.
        """
        sched = self.scheduler
        assert sched is not None
        loop = asyncio.get_running_loop()
        timer = self.timer
        while True:
            if self._phase_locked():
                st = self._host.latest
                if not self._fresh(st):
                    st = await self._wait_sip(loop)
                    if self._clock() < sched.wake_at():
                        continue  # the link went down before the window opened: sleep to it first
                woke = self._clock()
                if st is not None and self._fresh(st):
                    # a SIP handed the tick over (worker fallback): lateness from the SIP's arrival
                    await self._run_tick(woke, st.t, st.t)
                else:
                    # a window-timeout tick woke for the window's end, not its opening
                    await self._run_tick(woke, None, sched.window_end())
                continue
            wake_at = sched.wake_at()
            delay = wake_at - self._clock()
            if delay > 0:
                if timer is not None:
                    await timer.sleep_until(wake_at)
                else:
                    await asyncio.sleep(delay)
            if self._phase_locked():
                continue  # linked while we slept: this window's SIP runs the tick
            await self._run_tick(self._clock(), None)

    def _phase_locked(self) -> bool:
        sched = self.scheduler
        return sched is not None and sched.phase_lock and self._host.client is not None and self._safety.linked

    def _fresh(self, st: RobotState | None) -> bool:
        sched = self.scheduler
        return st is not None and sched is not None and st.seq != self._last_used_seq and sched.sip_in_window(st.t)

    def _begin(self, woke: float, sip_t: float | None, woke_for: float | None = None) -> tuple[TickTiming, float]:
        sched = self.scheduler
        assert sched is not None
        started = self._clock()
        if not sched.phase_lock:
            ref_t = sched.wake_at()
        elif sip_t is not None:
            ref_t = sip_t
        else:
            ref_t = min(started, sched.window_end())
        last = self._host.latest
        client = self._host.client
        timing = sched.begin(
            woke,
            started,
            sip_t=sip_t,
            last_sip_t=None if last is None else last.t,
            sip_period=None if client is None else client.sip_cycle_s,
            woke_for=woke_for,
        )
        self.step.missed = False
        return timing, ref_t

    async def _run_tick(self, woke: float, sip_t: float | None, woke_for: float | None = None) -> None:
        sched = self.scheduler
        assert sched is not None
        timing, ref_t = self._begin(woke, sip_t, woke_for)
        try:
            await self._tick(timing, ref_t)
        except asyncio.CancelledError:
            raise
        except Exception:  # noqa: BLE001 - a bug in one tick must not end the loop
            log.exception("tick %d failed", timing.k)
            self._host.write_zero()
        sched.finish(self._clock())

    def _tick_on_sip(self, st: RobotState, deadline: float) -> None:
        """The phase-locked tick, run synchronously inside the SIP callback (the hot path).

        `deadline`: the current one, as `offer` read it. What `_begin` does for a SIP inside the
        window (nothing woke: the SIP came inside the window the wait was for), in one call.
        """
        sched = self.scheduler
        assert sched is not None
        timing = sched.begin_on_sip(st.t, self._clock(), deadline)
        self.step.missed = False
        try:
            ctx = self._tick_prepare(timing, st.t)
            res = self.step.run_inline(ctx) if ctx.job is not None else None
            self._tick_complete(ctx, res)
        except Exception:  # noqa: BLE001 - a bug in one tick must not end the loop
            log.exception("tick %d failed", timing.k)
            self._host.write_zero()
        sched.finish(self._clock())

    async def _wait_sip(self, loop: asyncio.AbstractEventLoop) -> RobotState | None:
        """Wait for a SIP in the current window (or for its end: None); `_on_sip` moves the wait on
        to the next window after each tick it runs itself (`_rearm_window_end`)."""
        fut = loop.create_future()
        self._sip_waiter = fut
        self._rearm_window_end()
        try:
            return await fut
        finally:
            self._sip_waiter = None
            self._rearm_window_end()  # no waiter: only cancels the timeout

    def _rearm_window_end(self) -> None:
        """The waiting tick's timeout: the end of the scheduler's current window (none without a
        pending waiter)."""
        sched, fut, call_later = self.scheduler, self._sip_waiter, self._call_later
        if self._window_end_handle is not None:
            self._window_end_handle.cancel()
            self._window_end_handle = None
        if sched is None or fut is None or fut.done() or call_later is None:
            return
        delay = max(0.0, sched.window_end() - self._clock())
        self._window_end_handle = call_later(delay, resolve_with, fut, None)

    async def _tick(self, timing: TickTiming, ref_t: float) -> None:
        """One control step; `ref_t` is when it was due (deadline, or the triggering SIP's arrival)."""
        ctx = self._tick_prepare(timing, ref_t)
        res = None
        if ctx.job is not None:
            res = self.step.run_inline(ctx) if self.step.inline_ok() else await self.step.run_worker(ctx)
        self._tick_complete(ctx, res)

    def _tick_prepare(self, timing: TickTiming, ref_t: float) -> TickCtx:
        sup, step = self._safety, self.step
        now = timing.started
        last = sup.last_sip_t
        if not sup.linked or last is None or now - last <= sup.timeouts.stale_state_s:
            sup.check(now)  # `_check(now)` when nothing is stale (every tick on a live link)
        elif not self._check(now):  # stale unless the queued SIPs say otherwise: a miss, zero
            step.missed = True
            return TickCtx(timing, ref_t, None)
        st = self._host.latest if sup.linked else None
        if st is not None:
            self._last_used_seq = st.seq
        if step.fallback_left > 0:
            step.fallback_left -= 1
        ctx = TickCtx(timing, ref_t, st)
        traj = self._host.current_trajectory()
        if sup.state is S.RUNNING and sup.motion is not None:
            if sup.motion.kind == "trajectory" and traj is not None and st is not None:
                if not traj.planned:
                    traj.plan_from(st, self._limits)
                tt = (timing.k - traj.k0) * self.T
                if traj.duration is not None and tt > traj.duration:
                    sup.latch_stop(StopReason.TRAJECTORY_DONE)
                    self._host.end_trajectory()
                elif not (step.quarantine_left > 0 and step.quarantined()):
                    ctl, mapper = self._host.current_controller()
                    if ctl is not None:
                        j = timing.k - traj.k0
                        ctx.traj, ctx.j = traj, j
                        ctx.job = partial(run_job, ctl, mapper, traj, j, st, self.T)  # `make_job`, without its call
            elif sup.motion.kind == "teleop":
                ctx.v_cmd, ctx.w_cmd = sup.motion.v, sup.motion.omega
        return ctx

    def _tick_complete(self, ctx: TickCtx, res: ControlStep | None) -> None:
        sup = self._safety
        st, timing = ctx.st, ctx.timing
        now = timing.started
        out = ref = None
        if res is not None and st is not None:
            out, ref = res.out, res.ref
            ctx.v_cmd, ctx.w_cmd = res.v, res.omega
            sup.track_error(
                now, math.hypot(st.x - ref.x, st.y - ref.y), math.remainder(st.theta - ref.theta, 2.0 * math.pi)
            )
            if sup.state is not S.RUNNING:
                ctx.v_cmd = ctx.w_cmd = 0.0
        t_c = self._clock()
        v, w = sup.gate(ctx.v_cmd, ctx.w_cmd, self.T)
        if sup.linked and not ctx.estop_abort:
            self._host.write_velocity(v, w)
        t_w = self._clock()
        # ---- the command is on the wire: the rest is bookkeeping
        total = t_w - ctx.ref_t
        tick = TickStats(
            k=timing.k,
            t=now,
            trigger=timing.trigger,
            wake_lateness=timing.wake_lateness,
            sip_age=None if st is None else now - st.t,
            sip_seq=None if st is None else st.seq,
            compute=t_c - now,
            write=t_w - t_c,
            total=total,
            skipped_before=timing.skipped_before,
        )
        verdict = self.stats.record(tick, failed=self.step.missed)
        if verdict.escalate:
            log.error("deadline escalation: %d consecutive misses", verdict.consecutive_misses)
            faulted = sup.on_deadline_escalation(verdict.consecutive_misses)
            self._telemetry.event(
                "deadline_escalation", {"consecutive_misses": verdict.consecutive_misses, "safe_stop": faulted}
            )
            self._host.write_zero()
        elif verdict.miss:
            self._telemetry.event("deadline_miss", {"k": timing.k, "total_s": total, "budget_s": self.stats.error_s})
        healthy = not verdict.miss and timing.skipped_before == 0 and self._host.tasks_alive()
        if healthy:
            self._notifier.watchdog(t_w)
        self._notifier.status(sup.state.value)
        if self._telemetry.wants("telemetry"):
            if self._loop is not None:
                self._loop.call_soon(self._emit_telemetry, tick, st, ref, out, v, w)
            else:
                self._emit_telemetry(tick, st, ref, out, v, w)
        if ctx.traj is not None and res is not None and ctx.traj is self._host.current_trajectory():
            self.step.prefetch(ctx.traj, ctx.j + 3)

    def _emit_telemetry(
        self, ts: TickStats, st: RobotState | None, ref: RefSample | None, out: ControlOutput | None, v: float, w: float
    ) -> None:
        v_mm, w_deg = self._host.last_command
        self._telemetry.tick(ts, st, ref, out, (v, w, v_mm, w_deg), self.stats.misses)

    def interrupt_step(self) -> bool:
        """Thread-safe: abort an inline controller step in progress so an e-stop need not wait for it."""
        return self.step.interrupt()
