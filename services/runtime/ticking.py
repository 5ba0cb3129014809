"""The tick: phase-locked to SIPs, run inside the SIP callback on the normal path; the safety timer.

See docs/service.md (hot path; loop stalls): a stall shorter than the missed-deadline rule never
FAULTs, because the stale verdict waits one I/O turn and a step started too late is skipped as a miss.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable
from typing import TYPE_CHECKING

from p3dx_rt.control_step import Controller, ControlOutput, ControlStep, control_step, sample_refs
from p3dx_rt.loopstats import TickStats
from p3dx_rt.safety import ServiceState, StopReason
from p3dx_rt.schedule import TickTiming
from p3dx_rt.services.runtime.loop_tools import TIMED_OUT, StepAborted, resolve_with
from p3dx_rt.services.runtime.service_core import ServiceCore
from p3dx_rt.services.runtime.trajectory_prep import _Trajectory

if TYPE_CHECKING:
    from p3dx_rt.mapping import VelocityMapper
    from p3dx_rt.reference import RefSample
    from p3dx_rt.state import RobotState

log = logging.getLogger("p3dx_rt.service")
S = ServiceState


#: A step with less of its budget left than this is not started: it could only be aborted.
STEP_FLOOR_S = 0.001
#: A stale-state verdict waits this long for the loop to read what is queued in its transports.
IO_TURN_S = 0.002


class TickLoop(ServiceCore):
    """Mixin of `RobotService`: the tick task, one tick, the controller step (inline or worker)."""

    _stale_wait: tuple[float, float] | None = None  # (last SIP time, until) of a held stale verdict

    # ================================================================= safety timer
    def _next_check(self) -> float:
        return self.safety.next_deadline()

    def _schedule_check(self) -> None:
        """Keep one timer armed at the earliest safety deadline, so timeouts don't wait for a tick."""
        if self._loop is None:
            return
        # lazily: deadlines only move later on refresh; re-arm when the new one is earlier
        at = self._next_check()
        if at >= self._check_at - 1e-4 and self._check_timer is not None:
            return
        if self._check_timer is not None:
            self._check_timer.cancel()
        self._check_at = at
        if math.isfinite(at):
            delay = max(0.0, at - self.clock()) + 0.001
            self._check_timer = self._loop.call_later(delay, self._run_check)
        else:
            self._check_timer = None

    def _run_check(self) -> None:
        self._check_timer = None
        self._check_at = math.inf
        self._check(self.clock())
        self._schedule_check()

    def _check(self, now: float) -> bool:
        """`safety.check(now)`, with the stale-state verdict held for one I/O turn; False while held."""
        sup = self.safety
        if not self._stale_waiting(now):
            sup.check(now)
            return True
        # every other timeout, as of the last instant the state was not yet stale
        sup.check(min(now, (sup.last_sip_t or now) + sup.timeouts.stale_state_s))
        return False

    def _stale_waiting(self, now: float) -> bool:
        """Whether the stale rule would fire at `now` but the transports may not have been read since
        (a timer can run before the reader callbacks of the same wake-up): the verdict waits
        `IO_TURN_S`; the check timer, armed at once for a passed deadline, gives it."""
        sup = self.safety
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
    async def _tick_task(self) -> None:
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
        timer = self._timer
        while True:
            if self._phase_locked():
                st = self.latest
                if not self._fresh(st):
                    st = await self._wait_sip(loop)
                    if self.clock() < sched.wake_at():
                        continue  # the link went down before the window opened: sleep to it first
                woke = self.clock()
                if st is not None and self._fresh(st):
                    # a SIP handed the tick over (worker fallback): lateness from the SIP's arrival
                    await self._run_tick(woke, st.t, st.t)
                else:
                    # a window-timeout tick woke for the window's end, not its opening
                    await self._run_tick(woke, None, sched.window_end())
                continue
            wake_at = sched.wake_at()
            delay = wake_at - self.clock()
            if delay > 0:
                if timer is not None:
                    await timer.sleep_until(wake_at)
                else:
                    await asyncio.sleep(delay)
            if self._phase_locked():
                continue  # linked while we slept: this window's SIP runs the tick
            await self._run_tick(self.clock(), None)

    def _phase_locked(self) -> bool:
        sched = self.scheduler
        return sched is not None and sched.phase_lock and self.client is not None and self.safety.linked

    def _fresh(self, st: RobotState | None) -> bool:
        sched = self.scheduler
        return st is not None and sched is not None and st.seq != self._last_used_seq and sched.sip_in_window(st.t)

    def _begin(self, woke: float, sip_t: float | None, woke_for: float | None = None) -> tuple[TickTiming, float]:
        sched = self.scheduler
        assert sched is not None
        started = self.clock()
        if not sched.phase_lock:
            ref_t = sched.wake_at()
        elif sip_t is not None:
            ref_t = sip_t
        else:
            ref_t = min(started, sched.window_end())
        last = self.latest
        client = self.client
        timing = sched.begin(
            woke,
            started,
            sip_t=sip_t,
            last_sip_t=None if last is None else last.t,
            sip_period=None if client is None else client.sip_cycle_s,
            woke_for=woke_for,
        )
        self._miss_flag = False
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
            self._write_zero()
        sched.finish(self.clock())

    def _tick_on_sip(self, st: RobotState) -> None:
        """The phase-locked tick, run synchronously inside the SIP callback (the hot path)."""
        sched = self.scheduler
        assert sched is not None
        wake_at = sched.wake_at()  # nothing woke: the SIP came inside the window the wait was for
        timing, ref_t = self._begin(wake_at, st.t, wake_at)
        try:
            ctx = self._tick_prepare(timing, ref_t)
            res = self._compute_inline(ctx) if ctx.job is not None else None
            self._tick_complete(ctx, res)
        except Exception:  # noqa: BLE001 - a bug in one tick must not end the loop
            log.exception("tick %d failed", timing.k)
            self._write_zero()
        sched.finish(self.clock())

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
        sched, fut, loop = self.scheduler, self._sip_waiter, self._loop
        if self._window_end_handle is not None:
            self._window_end_handle.cancel()
            self._window_end_handle = None
        if sched is None or fut is None or fut.done() or loop is None:
            return
        delay = max(0.0, sched.window_end() - self.clock())
        self._window_end_handle = loop.call_later(delay, resolve_with, fut, None)

    def _inline_ok(self) -> bool:
        """Whether this tick's step may run inline (guarded) rather than on the worker."""
        lc = self.config.loop
        if not lc.controller_thread:
            return True  # unguarded inline, by configuration
        if not lc.inline_step or self._guard is None:
            return False
        if self._fallback_left > 0:
            return False
        worker = self._worker
        return worker is None or not worker.busy  # a hung step may still hold the worker

    async def _tick(self, timing: TickTiming, ref_t: float) -> None:
        """One control step; `ref_t` is when it was due (deadline, or the triggering SIP's arrival)."""
        ctx = self._tick_prepare(timing, ref_t)
        res = None
        if ctx.job is not None:
            res = self._compute_inline(ctx) if self._inline_ok() else await self._compute_worker(ctx)
        self._tick_complete(ctx, res)

    def _tick_prepare(self, timing: TickTiming, ref_t: float) -> _TickCtx:
        sup = self.safety
        now = timing.started
        if not self._check(now):  # stale unless the queued SIPs say otherwise: a miss, zero
            self._force_miss()
            return _TickCtx(timing, ref_t, None)
        st = self.latest if sup.linked else None
        if st is not None:
            self._last_used_seq = st.seq
        if self._fallback_left > 0:
            self._fallback_left -= 1
        ctx = _TickCtx(timing, ref_t, st)
        traj = self._traj
        if sup.state is S.RUNNING and sup.motion is not None:
            if sup.motion.kind == "trajectory" and traj is not None and st is not None:
                if not traj.planned:
                    traj.plan_from(st, self.config.limits)
                tt = (timing.k - traj.k0) * self.T
                if traj.duration is not None and tt > traj.duration:
                    sup.latch_stop(StopReason.TRAJECTORY_DONE)
                    self._traj = None
                elif self._quarantine_left > 0:
                    # after an inline overrun the controller counts as hung until the escalation
                    self._quarantine_left -= 1
                    self.compute_timeouts += 1
                    self._force_miss()
                elif self._controller is not None:
                    j = timing.k - traj.k0
                    ctx.traj, ctx.j = traj, j
                    ctx.job = _make_job(self._controller, self._mapper, traj, j, st, self.T)
            elif sup.motion.kind == "teleop":
                ctx.v_cmd, ctx.w_cmd = sup.motion.v, sup.motion.omega
        return ctx

    def _tick_complete(self, ctx: _TickCtx, res: ControlStep | None) -> None:
        sup = self.safety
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
        t_c = self.clock()
        v, w = sup.gate(ctx.v_cmd, ctx.w_cmd, self.T)
        if sup.linked and not ctx.estop_abort:
            self._write_velocity(v, w)
        t_w = self.clock()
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
        verdict = self.stats.record(tick, failed=self._miss_flag)
        if verdict.escalate:
            log.error("deadline escalation: %d consecutive misses", verdict.consecutive_misses)
            faulted = sup.on_deadline_escalation(verdict.consecutive_misses)
            self._event("deadline_escalation", {"consecutive_misses": verdict.consecutive_misses, "safe_stop": faulted})
            self._write_zero()
        elif verdict.miss:
            self._event("deadline_miss", {"k": timing.k, "total_s": total, "budget_s": self.stats.error_s})
        healthy = not verdict.miss and timing.skipped_before == 0 and self._tasks_alive()
        if healthy:
            self.notifier.watchdog(t_w)
        self.notifier.status(self.state.value)
        if self._listeners["telemetry"]:
            if self._loop is not None:
                self._loop.call_soon(self._emit_telemetry, tick, st, ref, out, v, w)
            else:
                self._emit_telemetry(tick, st, ref, out, v, w)
        if ctx.traj is not None and res is not None and ctx.traj is self._traj:
            self._prefetch(ctx.traj, ctx.j + 3)

    def _prefetch(self, traj: _Trajectory, j: int) -> None:
        """The next tick's new reference sample, now (the hot path then only reads the cache)."""
        guard = self._guard
        try:
            if guard is not None and self.config.loop.controller_thread:
                guard.run(lambda: traj.prefetch(j, self.T), self.stats.error_s)
            else:
                traj.prefetch(j, self.T)
        except StepAborted:
            log.warning("reference prefetch aborted (overran or e-stop); the tick will sample itself")
        except Exception as exc:  # noqa: BLE001 - the tick samples (and reports) itself
            log.debug("reference prefetch failed: %r", exc)

    def _emit_telemetry(
        self, ts: TickStats, st: RobotState | None, ref: RefSample | None, out: ControlOutput | None, v: float, w: float
    ) -> None:
        if self._listeners["telemetry"]:
            self.last_telemetry = self._telemetry(ts, st, ref, out, v, w)
            self._publish("telemetry", self.last_telemetry)

    def _tasks_alive(self) -> bool:
        return self.failure is None and all(not t.done() for t in self._tasks)

    def _compute_inline(self, ctx: _TickCtx) -> ControlStep | None:
        """The step on the loop thread, guarded by what is left of the error budget (SIGALRM)."""
        job = ctx.job
        assert job is not None
        guard = self._guard
        budget = self.stats.error_s - (self.clock() - ctx.ref_t)
        if budget < STEP_FLOOR_S:
            self._late_start(budget)
            return None
        try:
            self.inline_steps += 1
            if guard is None or not self.config.loop.controller_thread:
                return job()
            return guard.run(job, budget)
        except StepAborted as exc:
            if exc.why == "estop":
                ctx.estop_abort = True  # the e-stop callback is queued right behind us
                return None
            self.compute_timeouts += 1
            self._force_miss()
            self._fallback_left = _FALLBACK_TICKS
            # what a hung step on the worker produced: misses until the escalation's safe stop
            self._quarantine_left = max(0, self.config.loop.escalate_after_misses - 1)
            log.error(
                "controller step overran its budget inline: aborted; counted as hung (%d more misses, "
                "then the safe stop); worker thread for the next %d ticks",
                self._quarantine_left,
                _FALLBACK_TICKS,
            )
            # an aborted step may have left the controller half-updated
            self._reset_controller()
            return None
        except Exception as exc:  # noqa: BLE001 - a controller error stops motion, not the service
            self._controller_error(exc)
            return None

    async def _compute_worker(self, ctx: _TickCtx) -> ControlStep | None:
        """Controller step on the worker thread, bounded by what is left of the error budget."""
        worker = self._worker
        job = ctx.job
        if worker is None or job is None:
            return None
        if worker.busy:
            # the previous step is still running (a hung controller): zero this tick, count it
            self.compute_timeouts += 1
            self._force_miss()
            return None
        budget = self.stats.error_s - (self.clock() - ctx.ref_t)
        if budget < STEP_FLOOR_S:
            self._late_start(budget)
            return None
        try:
            self.worker_steps += 1
            fut = worker.submit(job)
            # no wait_for/shield: each wrapper costs a loop iteration; on timeout the worker's
            # future is resolved with a sentinel and its late result dropped
            handle = self._loop.call_later(max(0.001, budget), resolve_with, fut, TIMED_OUT) if self._loop else None
            try:
                res = await fut
            finally:
                if handle is not None:
                    handle.cancel()
            if res is TIMED_OUT:
                self.compute_timeouts += 1
                self._force_miss()
                return None
            return res
        except Exception as exc:  # noqa: BLE001 - a controller error stops motion, not the service
            self._controller_error(exc)
            return None

    def _late_start(self, budget: float) -> None:
        """A step whose budget is spent before it starts (the loop was held up): a miss, not a hung
        controller. The tick writes zero; the controller keeps its state."""
        self.stats.late_starts += 1
        self._force_miss()
        log.warning("tick started %.3f s past its error budget (loop held up): step skipped as a miss", -budget)

    def _controller_error(self, exc: BaseException) -> None:
        self.compute_errors += 1
        log.error("controller step failed: %r", exc)
        self._event("controller_error", {"error": repr(exc)})
        self.safety.latch_stop("controller error", detail=repr(exc))

    def _reset_controller(self) -> None:
        with contextlib.suppress(Exception):
            if self._controller is not None:
                self._controller.reset()
            if self._mapper is not None:
                self._mapper.reset()

    def interrupt_step(self) -> bool:
        """Thread-safe: abort an inline controller step in progress so an e-stop need not wait for it.

        Call it from the thread that received the e-stop, before handing `estop()` to the loop.
        """
        guard = self._guard
        return guard.interrupt() if guard is not None else False

    def estop_threadsafe(self, source: str = "remote") -> None:
        """E-stop from any thread: abort a step in progress, then run `estop()` on the loop."""
        loop = self._loop
        if loop is not None:
            loop.call_soon_threadsafe(self.estop, source)
        self.interrupt_step()  # after queueing: the loop runs estop() as soon as the step is aborted

    def _force_miss(self) -> None:
        """Make the current tick count as a miss even if its wall time was short (no result)."""
        self._miss_flag = True


#: after an inline step overran, this many ticks run their step on the worker thread
_FALLBACK_TICKS = 50


class _TickCtx:
    """What one tick carries from its preparation to its write."""

    __slots__ = ("timing", "ref_t", "st", "job", "v_cmd", "w_cmd", "estop_abort", "traj", "j")

    def __init__(self, timing: TickTiming, ref_t: float, st: RobotState | None) -> None:
        self.timing = timing
        self.ref_t = ref_t
        self.st = st
        self.job: Callable[[], ControlStep] | None = None
        self.v_cmd = 0.0
        self.w_cmd = 0.0
        self.estop_abort = False
        self.traj: _Trajectory | None = None
        self.j = 0


def _make_job(
    ctl: Controller, mapper: VelocityMapper | None, traj: _Trajectory, j: int, st: RobotState, T: float
) -> Callable[[], ControlStep]:
    c, s = math.cos(st.theta), math.sin(st.theta)
    x = (st.x, st.y, st.theta, st.v * c, st.v * s, st.omega)
    refs = traj.cached(j)
    sampler = traj.built

    def job() -> ControlStep:
        r0, r1, r2 = refs if refs is not None else sample_refs(sampler, j * T, T)
        res = control_step(ctl, mapper, x, r0, r1, r2)
        if refs is None:
            traj.remember(j, (r0, r1, r2))
        return res

    return job
