"""Per-tick timing statistics, the deadline budget and the miss-escalation policy.

A tick's *total* is measured from its deadline (or from the SIP that triggered it, in phase-lock
mode) to the moment the command was handed to the OS. Over `warn_s` it is a warning; over `error_s`
it is a deadline miss; a skipped deadline is a miss too. `escalate_after` consecutive misses ask the
service for a safe stop — once per streak, so a long stall does not flood the event stream.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields
from typing import Any

__all__ = ["TickStats", "Rolling", "LoopStats", "Verdict"]


@dataclass(frozen=True, slots=True)
class TickStats:
    k: int
    t: float  # when the tick started its work (monotonic)
    trigger: str  # "timer" | "sip" | "window-timeout"
    wake_lateness: float  # s, timer wake - requested wake
    sip_age: float | None  # s, tick start - arrival of the SIP used (None: no SIP yet)
    sip_seq: int | None
    compute: float  # s, controller + mapping + safety gate
    write: float  # s, transport.write of the command
    total: float  # s, reference point -> command written
    skipped_before: int = 0

    def as_dict(self) -> dict[str, Any]:
        # every field is a number, a string or None: no recursive copy (`asdict`) needed, once a tick
        return {name: getattr(self, name) for name in _TICK_FIELDS}


_TICK_FIELDS = tuple(f.name for f in fields(TickStats))


@dataclass(frozen=True, slots=True)
class Verdict:
    warn: bool
    miss: bool
    escalate: bool
    consecutive_misses: int


class Rolling:
    """Rolling window of samples with p50/p99/max, plus lifetime count and max."""

    def __init__(self, window: int = 1000) -> None:
        self._buf: deque[float] = deque(maxlen=window)
        self.count = 0
        self.lifetime_max = -math.inf

    def add(self, x: float) -> None:
        self._buf.append(x)
        self.count += 1
        if x > self.lifetime_max:
            self.lifetime_max = x

    def __len__(self) -> int:
        return len(self._buf)

    @staticmethod
    def _pct(sorted_vals: list[float], q: float) -> float:
        # nearest-rank on the sorted window: conservative (never interpolates below a real sample)
        idx = min(len(sorted_vals) - 1, max(0, math.ceil(q * len(sorted_vals)) - 1))
        return sorted_vals[idx]

    def summary(self) -> dict[str, float | int | None]:
        if not self._buf:
            return {"n": 0, "p50": None, "p99": None, "max": None, "mean": None, "lifetime_max": None}
        vals = sorted(self._buf)
        return {
            "n": len(vals),
            "p50": self._pct(vals, 0.50),
            "p99": self._pct(vals, 0.99),
            "max": vals[-1],
            "mean": sum(vals) / len(vals),
            "lifetime_max": self.lifetime_max,
        }


class LoopStats:
    FIELDS = ("wake_lateness", "sip_age", "compute", "write", "total")

    def __init__(self, *, warn_s: float, error_s: float, escalate_after: int = 3, window: int = 1000) -> None:
        if not (0 < warn_s <= error_s):
            raise ValueError(f"need 0 < warn_s <= error_s, got warn_s={warn_s}, error_s={error_s}")
        if escalate_after < 1:
            raise ValueError(f"escalate_after must be >= 1, got {escalate_after}")
        self.warn_s = warn_s
        self.error_s = error_s
        self.escalate_after = escalate_after
        self.series: dict[str, Rolling] = {f: Rolling(window) for f in self.FIELDS}
        self.ticks = 0
        self.warnings = 0
        self.misses = 0
        self.skipped = 0
        self.no_sip_ticks = 0
        self.failed = 0
        self.window_timeouts = 0
        self.consecutive_misses = 0
        self.max_consecutive_misses = 0
        self.escalations = 0
        self.late_starts = 0  # steps skipped: their tick began with the budget already spent
        self.stale_deferred = 0  # stale-state verdicts that waited for queued input to be read
        self.last: TickStats | None = None
        self._escalated_this_streak = False

    def _miss(self) -> bool:
        self.misses += 1
        self.consecutive_misses += 1
        self.max_consecutive_misses = max(self.max_consecutive_misses, self.consecutive_misses)
        if self.consecutive_misses >= self.escalate_after and not self._escalated_this_streak:
            self._escalated_this_streak = True
            self.escalations += 1
            return True
        return False

    def record_skipped(self, n: int) -> bool:
        """Deadlines that were skipped (the loop was late by more than a period): each is a miss."""
        escalate = False
        for _ in range(n):
            self.skipped += 1
            escalate = self._miss() or escalate
        return escalate

    def record(self, tick: TickStats, *, failed: bool = False) -> Verdict:
        """Account one tick; `failed` marks a tick that produced no command (e.g. controller timeout)."""
        self.ticks += 1
        self.last = tick
        for f in self.FIELDS:
            val = getattr(tick, f)
            if val is not None:
                self.series[f].add(val)
        if tick.sip_age is None:
            self.no_sip_ticks += 1
        if tick.trigger == "window-timeout":
            self.window_timeouts += 1
        escalate = self.record_skipped(tick.skipped_before)
        miss = failed or tick.total > self.error_s
        if failed:
            self.failed += 1
        warn = tick.total > self.warn_s
        if warn:
            self.warnings += 1
        if miss:
            escalate = self._miss() or escalate
        elif tick.skipped_before == 0:
            self.consecutive_misses = 0
            self._escalated_this_streak = False
        return Verdict(warn=warn, miss=miss, escalate=escalate, consecutive_misses=self.consecutive_misses)

    def summary(self) -> dict[str, Any]:
        return {
            "ticks": self.ticks,
            "warnings": self.warnings,
            "misses": self.misses,
            "skipped": self.skipped,
            "no_sip_ticks": self.no_sip_ticks,
            "failed": self.failed,
            "window_timeouts": self.window_timeouts,
            "consecutive_misses": self.consecutive_misses,
            "max_consecutive_misses": self.max_consecutive_misses,
            "escalations": self.escalations,
            "late_starts": self.late_starts,
            "stale_deferred": self.stale_deferred,
            "budget": {"warn_s": self.warn_s, "error_s": self.error_s, "escalate_after": self.escalate_after},
            **{f: self.series[f].summary() for f in self.FIELDS},
        }
