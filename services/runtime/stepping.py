"""`Stepper`: one tick's controller step, inline under the step guard's budget or on the worker.

The ticker's part for the step (`Ticker.step`): it owns the step guard (SIGALRM budget, e-stop
interrupt), the worker thread, the fallback after an inline overrun (the worker for the next
`FALLBACK_TICKS` ticks), the quarantine that counts a hung controller until the escalation, and
the step counters. A step whose budget is spent before it starts is skipped as a miss
(`STEP_FLOOR_S`), never aborted and blamed on the controller.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable
from functools import partial
from typing import TYPE_CHECKING, Protocol

from p3dx_rt.control_step import Controller, ControlStep, control_step, sample_refs
from p3dx_rt.loopstats import LoopStats
from p3dx_rt.safety import SafetySupervisor
from p3dx_rt.services.runtime.loop_tools import TIMED_OUT, StepAborted, StepGuard, Worker, resolve_with
from p3dx_rt.services.runtime.trajectory_prep import _Trajectory

if TYPE_CHECKING:
    from p3dx_rt.config import LoopConfig
    from p3dx_rt.mapping import VelocityMapper
    from p3dx_rt.schedule import TickTiming
    from p3dx_rt.services.runtime.api import JSON
    from p3dx_rt.state import RobotState

__all__ = ["FALLBACK_TICKS", "STEP_FLOOR_S", "CallLater", "Handle", "Stepper", "TickCtx", "make_job", "run_job"]

log = logging.getLogger("p3dx_rt.service")

#: A step with less of its budget left than this is not started: it could only be aborted.
STEP_FLOOR_S = 0.001
#: after an inline step overran, this many ticks run their step on the worker thread
FALLBACK_TICKS = 50


class Handle(Protocol):
    def cancel(self) -> None: ...


#: `call_later(delay_s, fn, *args)`: the timer source that goes with the clock (the loop's, or a virtual one)
CallLater = Callable[..., Handle]


class Stepper:
    """Runs the step a tick prepared (see the module docstring)."""

    def __init__(
        self,
        *,
        loop_config: LoopConfig,
        period_s: float,
        clock: Callable[[], float],
        stats: LoopStats,
        safety: SafetySupervisor,
        controller: Callable[[], tuple[Controller | None, VelocityMapper | None]],
        event: Callable[[str, JSON], None],
    ) -> None:
        self._lc = loop_config
        self.T = period_s
        self._clock = clock
        self.stats = stats
        self._safety = safety
        self._controller = controller
        self._event = event
        self._call_later: CallLater | None = None
        self.guard: StepGuard | None = None
        self.worker: Worker | None = None
        self.inline_steps = 0  # controller steps run inline on the loop (the normal path)
        self.worker_steps = 0  # ... and on the worker thread (after an overrun, or without a guard)
        self.compute_timeouts = 0
        self.compute_errors = 0
        self.fallback_left = 0  # ticks left on the worker after an inline overrun
        self.quarantine_left = 0  # ticks the controller still counts as hung
        self.missed = False  # the current tick counts as a miss whatever its wall time

    def start(self, loop: asyncio.AbstractEventLoop, call_later: CallLater) -> None:
        """The worker thread and (inline steps configured, on the main thread) the step guard."""
        self._call_later = call_later
        self.worker = Worker(loop)
        lc = self._lc
        if lc.controller_thread and lc.inline_step:
            self.guard = StepGuard.create()  # None off the main thread: the worker then runs every step

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
        if self.guard is not None:
            self.guard.close()
            self.guard = None

    def quarantined(self) -> bool:
        """After an inline overrun the controller counts as hung until the escalation: this tick
        is a timeout and a miss without a step."""
        if self.quarantine_left <= 0:
            return False
        self.quarantine_left -= 1
        self.compute_timeouts += 1
        self.missed = True
        return True

    def inline_ok(self) -> bool:
        """Whether this tick's step may run inline (guarded) rather than on the worker."""
        lc = self._lc
        if not lc.controller_thread:
            return True  # unguarded inline, by configuration
        if not lc.inline_step or self.guard is None:
            return False
        if self.fallback_left > 0:
            return False
        worker = self.worker
        return worker is None or not worker.busy  # a hung step may still hold the worker

    def prefetch(self, traj: _Trajectory, j: int) -> None:
        """The next tick's new reference sample, now (the hot path then only reads the cache)."""
        guard = self.guard
        try:
            if guard is not None and self._lc.controller_thread:
                guard.run(lambda: traj.prefetch(j, self.T), self.stats.error_s)
            else:
                traj.prefetch(j, self.T)
        except StepAborted:
            log.warning("reference prefetch aborted (overran or e-stop); the tick will sample itself")
        except Exception as exc:  # noqa: BLE001 - the tick samples (and reports) itself
            log.debug("reference prefetch failed: %r", exc)

    def run_inline(self, ctx: TickCtx) -> ControlStep | None:
        """The step on the loop thread, guarded by what is left of the error budget (SIGALRM)."""
        job = ctx.job
        assert job is not None
        guard = self.guard
        budget = self.stats.error_s - (self._clock() - ctx.ref_t)
        if budget < STEP_FLOOR_S:
            self._late_start(budget)
            return None
        try:
            self.inline_steps += 1
            if guard is None or not self._lc.controller_thread:
                return job()
            return guard.run(job, budget)
        except StepAborted as exc:
            if exc.why == "estop":
                ctx.estop_abort = True  # the e-stop callback is queued right behind us
                return None
            self.compute_timeouts += 1
            self.missed = True
            self.fallback_left = FALLBACK_TICKS
            # what a hung step on the worker produced: misses until the escalation's safe stop
            self.quarantine_left = max(0, self._lc.escalate_after_misses - 1)
            log.error(
                "controller step overran its budget inline: aborted; counted as hung (%d more misses, "
                "then the safe stop); worker thread for the next %d ticks",
                self.quarantine_left,
                FALLBACK_TICKS,
            )
            # an aborted step may have left the controller half-updated
            self._reset_controller()
            return None
        except Exception as exc:  # noqa: BLE001 - a controller error stops motion, not the service
            self._controller_error(exc)
            return None

    async def run_worker(self, ctx: TickCtx) -> ControlStep | None:
        """Controller step on the worker thread, bounded by what is left of the error budget."""
        worker = self.worker
        job = ctx.job
        if worker is None or job is None:
            return None
        if worker.busy:
            # the previous step is still running (a hung controller): zero this tick, count it
            self.compute_timeouts += 1
            self.missed = True
            return None
        budget = self.stats.error_s - (self._clock() - ctx.ref_t)
        if budget < STEP_FLOOR_S:
            self._late_start(budget)
            return None
        try:
            self.worker_steps += 1
            fut = worker.submit(job)
            # no wait_for/shield: each wrapper costs a loop iteration; on timeout the worker's
            # future is resolved with a sentinel and its late result dropped
            call_later = self._call_later
            handle = call_later(max(0.001, budget), resolve_with, fut, TIMED_OUT) if call_later else None
            try:
                res = await fut
            finally:
                if handle is not None:
                    handle.cancel()
            if res is TIMED_OUT:
                self.compute_timeouts += 1
                self.missed = True
                return None
            return res
        except Exception as exc:  # noqa: BLE001 - a controller error stops motion, not the service
            self._controller_error(exc)
            return None

    def _late_start(self, budget: float) -> None:
        """A step whose budget is spent before it starts (the loop was held up): a miss, not a hung
        controller. The tick writes zero; the controller keeps its state."""
        self.stats.late_starts += 1
        self.missed = True
        log.warning("tick started %.3f s past its error budget (loop held up): step skipped as a miss", -budget)

    def _controller_error(self, exc: BaseException) -> None:
        self.compute_errors += 1
        log.error("controller step failed: %r", exc)
        self._event("controller_error", {"error": repr(exc)})
        self._safety.latch_stop("controller error", detail=repr(exc))

    def _reset_controller(self) -> None:
        with contextlib.suppress(Exception):
            ctl, mapper = self._controller()
            if ctl is not None:
                ctl.reset()
            if mapper is not None:
                mapper.reset()

    def interrupt(self) -> bool:
        """Thread-safe: abort an inline controller step in progress so an e-stop need not wait for it.

        Call it from the thread that received the e-stop, before handing `estop()` to the loop.
        """
        guard = self.guard
        return guard.interrupt() if guard is not None else False


class TickCtx:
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


def make_job(
    ctl: Controller, mapper: VelocityMapper | None, traj: _Trajectory, j: int, st: RobotState, T: float
) -> Callable[[], ControlStep]:
    """The tick's step as a call without arguments (for the guard or the worker): `run_job` bound."""
    return partial(run_job, ctl, mapper, traj, j, st, T)


def run_job(
    ctl: Controller, mapper: VelocityMapper | None, traj: _Trajectory, j: int, st: RobotState, T: float
) -> ControlStep:
    """One step on `st` at tick `j` of `traj`: the cached reference samples, else sampled (and kept)."""
    c, s = math.cos(st.theta), math.sin(st.theta)
    x = (st.x, st.y, st.theta, st.v * c, st.v * s, st.omega)
    refs = traj.cached(j)
    if refs is not None:
        return control_step(ctl, mapper, x, *refs)
    r0, r1, r2 = sample_refs(traj.built, j * T, T)
    res = control_step(ctl, mapper, x, r0, r1, r2)
    traj.remember(j, (r0, r1, r2))
    return res
