"""The test support itself: virtual time fires timers in order at their own instants, and the
Zenoh pair is loopback-only with scouting off (what every test that uses them relies on)."""

from __future__ import annotations

import pytest
from support.clock import VirtualClock


def test_timers_fire_in_time_order_with_the_clock_at_each_ones_instant() -> None:
    clock = VirtualClock(10.0)
    seen: list[tuple[str, float]] = []
    clock.call_later(0.3, lambda: seen.append(("b", clock())))
    clock.call_at(10.1, lambda: seen.append(("a", clock())))
    clock.call_later(0.3, lambda: seen.append(("c", clock())))  # same instant: in scheduling order
    late = clock.call_later(0.5, lambda: seen.append(("never", clock())))
    late.cancel()
    assert clock.advance(0.2) == 1 and seen == [("a", 10.1)] and clock() == pytest.approx(10.2)
    assert clock.advance(1.0) == 2
    assert seen[1:] == [("b", pytest.approx(10.3)), ("c", pytest.approx(10.3))]
    assert clock() == pytest.approx(11.2) and clock.pending() == []


def test_a_timer_scheduled_by_a_timer_fires_in_the_same_advance_when_due() -> None:
    clock = VirtualClock(0.0)
    ticks: list[float] = []

    def tick() -> None:
        ticks.append(clock())
        clock.call_later(0.1, tick)

    clock.call_later(0.1, tick)
    clock.advance(0.55)
    assert ticks == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
    assert clock.pending() == [pytest.approx(0.6)]


def test_time_never_goes_backwards_and_sleep_advances() -> None:
    clock = VirtualClock()
    with pytest.raises(ValueError):
        clock.advance(-0.1)
    fired: list[float] = []
    clock.call_later(0.05, lambda: fired.append(clock()))
    clock.sleep(0.1)
    assert clock.sleeps == [0.1] and fired == [pytest.approx(100.05)] and clock() == pytest.approx(100.1)
    clock.advance_to(50.0)  # the past: no-op
    assert clock() == pytest.approx(100.1)


def test_the_zenoh_pair_is_loopback_only_with_scouting_off(zenoh_pair) -> None:
    import threading

    from p3dx_rt.services.zenoh import config as zc

    assert zenoh_pair.endpoint.startswith("tcp/127.0.0.1:")
    robot, client = zenoh_pair
    got: list[bytes] = []
    done = threading.Event()

    def on_sample(s) -> None:  # type: ignore[no-untyped-def]
        got.append(s.payload.to_bytes())
        done.set()

    sub = robot.declare_subscriber("p3dx/test/ping", on_sample)
    for _ in range(50):  # the client's route may take a moment to be declared
        client.put("p3dx/test/ping", b"hi")
        if done.wait(0.1):
            break
    sub.undeclare()
    assert got and got[0] == b"hi"
    assert zc.is_exposed(zc.service_config([zenoh_pair.endpoint])) == []
