"""Tick scheduling on absolute deadlines, with skip-and-resync and optional phase-lock to SIPs.

Pure logic: the service asks *when* to wake and tells the scheduler *when* it woke. Deadlines are
`origin + k*T + offset`, never `last_wake + T`, so lateness does not accumulate into drift. After a
stall the scheduler skips every deadline that has already passed instead of bursting catch-up ticks.

Phase-lock: the robot sends a SIP every ~100 ms on its own clock. With `phase_lock` the tick opens a
window [deadline - W, deadline + W], runs as soon as a new SIP arrives inside it (or at the window end
without one), and nudges the grid's offset so that SIPs land on the deadline. The state used is then
~0 ms old instead of 0..100 ms old, and the command follows the SIP by only the compute time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["TickScheduler", "TickTiming"]


@dataclass(frozen=True, slots=True)
class TickTiming:
    """When tick `k` was due and how it was triggered."""

    k: int
    deadline: float  # nominal deadline (grid point incl. phase offset)
    wake_at: float  # when the timer was asked to wake
    woke: float  # when the timer actually woke
    started: float  # when the tick's work began (after a SIP in phase-lock mode)
    trigger: str  # "timer" | "sip" | "window-timeout"
    skipped_before: int  # deadlines skipped right before this tick

    @property
    def wake_lateness(self) -> float:
        """Timer lateness: how late the event loop woke us (the quantity compared with bare asyncio)."""
        return self.woke - self.wake_at

    @property
    def start_lateness(self) -> float:
        """How late the tick's work started relative to its deadline (negative: early, phase-locked)."""
        return self.started - self.deadline


class TickScheduler:
    """Absolute-deadline tick grid.

    Use: `wake_at()` -> sleep -> (phase-lock: wait for a SIP until `window_end()`) -> `begin(...)`
    -> do the work -> `finish(now)` which advances to the next deadline that is still ahead.
    """

    def __init__(
        self,
        period_s: float,
        origin: float,
        *,
        phase_lock: bool = False,
        window_s: float = 0.05,
        lock_gain: float = 0.3,
        late_tolerance_s: float | None = None,
    ) -> None:
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s must be positive and finite, got {period_s!r}")
        if phase_lock and not (0 < window_s < period_s / 2):
            raise ValueError(f"window_s must be in (0, period_s/2) for phase lock, got {window_s!r}")
        self.period = float(period_s)
        self.origin = float(origin)
        self.phase_lock = phase_lock
        self.window = float(window_s) if phase_lock else 0.0
        self.lock_gain = lock_gain
        # A deadline that passed by less than this is run late rather than skipped.
        self.late_tolerance = 0.25 * self.period if late_tolerance_s is None else float(late_tolerance_s)
        self.offset = 0.0
        self.k = 0
        self.skipped_total = 0
        self._skipped_pending = 0
        self._woke: float | None = None

    # -------------------------------------------------------------- the current tick
    @property
    def deadline(self) -> float:
        return self.origin + self.k * self.period + self.offset

    def wake_at(self) -> float:
        """When to sleep until for the current tick."""
        return self.deadline - self.window

    def window_end(self) -> float:
        """Phase-lock: stop waiting for a SIP at this time and run the tick anyway."""
        return self.deadline + self.window

    def sip_in_window(self, sip_t: float | None) -> bool:
        """Whether a SIP that arrived at `sip_t` is fresh enough to trigger the current tick."""
        return sip_t is not None and self.deadline - self.window <= sip_t <= self.deadline + self.window

    def begin(
        self,
        woke: float,
        started: float | None = None,
        *,
        sip_t: float | None = None,
        last_sip_t: float | None = None,
        sip_period: float | None = None,
        woke_for: float | None = None,
    ) -> TickTiming:
        """Record the wake; `sip_t` is the arrival time of the SIP that triggered the tick (phase-lock).

        `woke_for`: the instant the wake was for, when not `wake_at()` (a phase-locked tick waits
        for its SIP from the previous tick on, and only a window that ends without one wakes it:
        at `window_end()`); the wake lateness is measured from it.

        Without a triggering SIP, `last_sip_t` and `sip_period` let the grid *acquire* lock: the
        deadline is pulled toward the predicted next SIP, so SIPs that fall between windows at
        first end up inside them (only when T is a whole number of SIP periods).
        """
        started = woke if started is None else started
        deadline = self.deadline
        wake_at = self.wake_at() if woke_for is None else woke_for
        if not self.phase_lock:
            trigger = "timer"
        elif sip_t is not None and self.sip_in_window(sip_t):
            trigger = "sip"
            self._nudge(sip_t - deadline)
        else:
            trigger = "window-timeout"
            if last_sip_t is not None and sip_period is not None and sip_period > 0:
                ratio = self.period / sip_period
                if abs(ratio - round(ratio)) < 0.01 and round(ratio) >= 1:
                    m = round((deadline - last_sip_t) / sip_period)
                    self._nudge(last_sip_t + m * sip_period - deadline, gain=0.5)
        timing = TickTiming(
            k=self.k,
            deadline=deadline,
            wake_at=wake_at,
            woke=woke,
            started=started,
            trigger=trigger,
            skipped_before=self._skipped_pending,
        )
        self._skipped_pending = 0
        return timing

    def begin_on_sip(self, sip_t: float, started: float, deadline: float) -> TickTiming:
        """`begin(wake_at(), started, sip_t=sip_t, woke_for=wake_at())` for a SIP already known to lie
        inside the current window, with `deadline` the caller's one reading of `deadline`.

        The phase-locked hot path: one call instead of five property and helper calls; the same
        floats (tests/test_fastpath_schedule.py checks it against `begin` over random grids).
        """
        w = self.window
        half = w / 2
        self.offset += max(-half, min(half, self.lock_gain * (sip_t - deadline)))  # `_nudge`
        wake_at = deadline - w
        timing = TickTiming(self.k, deadline, wake_at, wake_at, started, "sip", self._skipped_pending)
        self._skipped_pending = 0
        return timing

    def _nudge(self, err: float, gain: float | None = None) -> None:
        """Move the grid toward SIP arrivals; bounded so one odd SIP can't yank it."""
        g = self.lock_gain if gain is None else gain
        self.offset += max(-self.window / 2, min(self.window / 2, g * err))

    def finish(self, now: float) -> int:
        """Advance to the next deadline still ahead of `now`; returns how many were skipped."""
        self.k += 1
        skipped = 0
        # A deadline is lost when even its late-tolerance has passed; skip all such (no burst).
        limit = now - self.late_tolerance
        if self.deadline < limit:
            # smallest k' with deadline(k') >= limit
            k_new = math.ceil((limit - self.origin - self.offset) / self.period)
            if k_new > self.k:
                skipped = k_new - self.k
                self.k = k_new
        self.skipped_total += skipped
        self._skipped_pending += skipped
        return skipped

    def resync(self, now: float) -> None:
        """Restart the grid at `now` (after a reconnect): the next deadline is one period ahead."""
        self.origin = now + self.period
        self.offset = 0.0
        self.k = 0
        self._skipped_pending = 0

    def trajectory_time(self, k0: int) -> float:
        """Reference time of the current tick for a trajectory started at tick `k0`."""
        return (self.k - k0) * self.period
