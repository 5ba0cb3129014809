"""`BoundedLane`: bounded, drops counted, never blocks the producer, runs in order, stops cleanly."""

from __future__ import annotations

import threading

import pytest

from p3dx_rt.services.runtime.lanes import BoundedLane


def _blocked_lane(bound: int) -> tuple[BoundedLane, threading.Event, threading.Event]:
    """A started lane whose thread is stuck in its first item until `release` is set."""
    lane = BoundedLane("test-lane", bound)
    entered, release = threading.Event(), threading.Event()

    def hold() -> None:
        entered.set()
        release.wait(10)

    lane.start()
    assert lane.submit(hold)
    assert entered.wait(5), "the lane never ran its first item"
    return lane, entered, release


def test_runs_everything_in_submission_order() -> None:
    lane = BoundedLane("order", 100)
    lane.start()
    seen: list[int] = []
    for i in range(50):
        assert lane.submit(lambda i=i: seen.append(i))
    assert lane.stop(5)
    assert seen == list(range(50)) and lane.done == 50 and lane.dropped == 0


def test_the_bound_holds_and_every_refusal_is_counted() -> None:
    lane, _, release = _blocked_lane(bound=4)
    ran: list[int] = []
    accepted = [lane.submit(lambda i=i: ran.append(i)) for i in range(10)]
    assert accepted == [True] * 4 + [False] * 6
    assert len(lane) == 4 and lane.high_water == 4 and lane.dropped == 6
    release.set()
    assert lane.stop(5)
    assert ran == [0, 1, 2, 3]  # the accepted ones, nothing else


def test_a_stuck_consumer_never_blocks_the_producer() -> None:
    lane, _, release = _blocked_lane(bound=8)

    def produce() -> None:
        for _ in range(20_000):
            lane.submit(lambda: None)

    producer = threading.Thread(target=produce)
    producer.start()
    producer.join(10)  # a submit that waited for the consumer would still be waiting (it is stuck)
    assert not producer.is_alive()
    assert lane.dropped == 20_000 - 8 and len(lane) == 8
    release.set()
    assert lane.stop(5)


def test_undroppable_items_pass_a_full_lane() -> None:
    lane, _, release = _blocked_lane(bound=1)
    ran: list[str] = []
    assert lane.submit(lambda: ran.append("a"))
    assert not lane.submit(lambda: ran.append("dropped"))
    assert lane.submit(lambda: ran.append("must"), droppable=False)
    release.set()
    assert lane.stop(5)
    assert ran == ["a", "must"] and lane.dropped == 1


def test_a_failing_item_is_counted_and_the_lane_goes_on() -> None:
    lane = BoundedLane("errors", 10)
    lane.start()
    ran: list[int] = []

    def boom() -> None:
        raise RuntimeError("bad sample")

    lane.submit(boom)
    lane.submit(lambda: ran.append(1))
    assert lane.stop(5)
    assert lane.errors == 1 and lane.done == 1 and ran == [1]


def test_stop_runs_what_is_queued_then_refuses_new_work() -> None:
    lane, _, release = _blocked_lane(bound=10)
    ran: list[int] = []
    for i in range(3):
        lane.submit(lambda i=i: ran.append(i))
    stopper = threading.Thread(target=lane.stop, args=(5,))
    stopper.start()
    release.set()
    stopper.join(5)
    assert not lane.is_alive() and ran == [0, 1, 2]
    assert not lane.submit(lambda: ran.append(99)) and lane.dropped == 1
    assert lane.stop(1)  # again: nothing to do, still stopped


def test_stop_reports_a_consumer_that_does_not_return() -> None:
    lane, _, release = _blocked_lane(bound=2)
    assert lane.stop(0.05) is False and lane.is_alive()
    release.set()
    assert lane.stop(5) is True


def test_stop_before_start_and_a_bad_bound() -> None:
    lane = BoundedLane("never-started", 3)
    assert lane.stop(0.1) and not lane.submit(lambda: None)
    with pytest.raises(ValueError, match="bound must be >= 1"):
        BoundedLane("zero", 0)


def test_the_bridge_lanes_are_bounded_lanes() -> None:
    from p3dx_rt.services.zenoh.outbound import LANES, Outbound

    out = Outbound({"telemetry": 2})
    assert all(isinstance(lane, BoundedLane) for lane in out.lanes.values())
    assert out.lanes["telemetry"].bound == 2 and out.lanes["reliable"].bound == LANES["reliable"]
    assert out.counters()["telemetry_dropped"] == 0
