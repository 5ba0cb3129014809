"""Tick statistics, budget thresholds and miss escalation."""

from __future__ import annotations

import pytest

from p3dx_rt.loopstats import LoopStats, Rolling, TickStats


def tick(k: int, total: float, *, skipped: int = 0, sip_age: float | None = 0.01, trigger: str = "timer") -> TickStats:
    return TickStats(
        k=k,
        t=k * 0.3,
        trigger=trigger,
        wake_lateness=0.0002,
        sip_age=sip_age,
        sip_seq=k,
        compute=total / 2,
        write=0.00005,
        total=total,
        skipped_before=skipped,
    )


def test_rolling_percentiles() -> None:
    r = Rolling(window=100)
    for i in range(1, 201):
        r.add(float(i))
    s = r.summary()
    assert s["n"] == 100 and s["max"] == 200 and s["lifetime_max"] == 200
    assert s["p50"] == 150 and s["p99"] == 199
    assert r.count == 200
    assert Rolling().summary()["p50"] is None


def test_warn_and_miss_thresholds() -> None:
    ls = LoopStats(warn_s=0.03, error_s=0.15, escalate_after=3)
    v = ls.record(tick(0, 0.001))
    assert not v.warn and not v.miss
    v = ls.record(tick(1, 0.05))
    assert v.warn and not v.miss
    v = ls.record(tick(2, 0.2))
    assert v.warn and v.miss and not v.escalate and v.consecutive_misses == 1
    s = ls.summary()
    assert (s["ticks"], s["warnings"], s["misses"]) == (3, 2, 1)
    assert s["total"]["max"] == 0.2 and s["wake_lateness"]["n"] == 3


def test_escalates_once_per_streak_of_consecutive_misses() -> None:
    ls = LoopStats(warn_s=0.03, error_s=0.15, escalate_after=3)
    verdicts = [ls.record(tick(k, 0.2)) for k in range(6)]
    assert [v.escalate for v in verdicts] == [False, False, True, False, False, False]
    ls.record(tick(6, 0.001))  # streak broken
    assert ls.consecutive_misses == 0
    verdicts = [ls.record(tick(k, 0.2)) for k in range(7, 10)]
    assert verdicts[-1].escalate and ls.escalations == 2 and ls.max_consecutive_misses == 6


def test_misses_separated_by_good_ticks_never_escalate() -> None:
    ls = LoopStats(warn_s=0.03, error_s=0.15, escalate_after=2)
    for k in range(20):
        assert not ls.record(tick(k, 0.2 if k % 2 else 0.001)).escalate
    assert ls.misses == 10 and ls.escalations == 0


def test_skipped_deadlines_count_as_misses_and_escalate() -> None:
    ls = LoopStats(warn_s=0.03, error_s=0.15, escalate_after=3)
    v = ls.record(tick(4, 0.001, skipped=3))  # a 1 s stall at T = 0.3: three lost deadlines
    assert v.escalate and ls.skipped == 3 and ls.misses == 3
    # a good tick after the skip resets the streak only on the next tick
    assert ls.record(tick(5, 0.001)).consecutive_misses == 0


def test_no_sip_and_window_timeouts_counted() -> None:
    ls = LoopStats(warn_s=0.03, error_s=0.15)
    ls.record(tick(0, 0.001, sip_age=None, trigger="window-timeout"))
    s = ls.summary()
    assert s["no_sip_ticks"] == 1 and s["window_timeouts"] == 1 and s["sip_age"]["n"] == 0


@pytest.mark.parametrize(
    "kw",
    [
        {"warn_s": 0.2, "error_s": 0.1},
        {"warn_s": 0, "error_s": 0.1},
        {"warn_s": 0.1, "error_s": 0.1, "escalate_after": 0},
    ],
)
def test_bad_budget_rejected(kw: dict) -> None:
    with pytest.raises(ValueError):
        LoopStats(**kw)


def test_failed_tick_is_a_miss_even_when_short() -> None:
    ls = LoopStats(warn_s=0.03, error_s=0.15, escalate_after=2)
    assert ls.record(tick(0, 0.001), failed=True).miss
    v = ls.record(tick(1, 0.001), failed=True)
    assert v.escalate and ls.failed == 2 and ls.summary()["failed"] == 2


def test_late_starts_and_deferred_stale_verdicts_are_in_the_summary() -> None:
    s = LoopStats(warn_s=0.01, error_s=0.05)
    assert s.summary()["late_starts"] == 0 and s.summary()["stale_deferred"] == 0
    s.late_starts += 2
    s.stale_deferred += 1
    assert s.summary()["late_starts"] == 2 and s.summary()["stale_deferred"] == 1
