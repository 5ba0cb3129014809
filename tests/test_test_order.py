"""The suite's own scheduling: worksteal's blocks each start with their share of the long tests
and keep the other tests in file order (a module's tests stay together, sharing its fixtures)."""

from __future__ import annotations

from typing import Any

from conftest import _deal, _dist_of


def _blocks(items: list[Any], n: int) -> list[list[Any]]:
    """The blocks xdist's worksteal hands its n idle workers at the start (its own arithmetic)."""
    out, rest = [], list(items)
    for i in range(n):
        k = len(rest) // (n - i)
        out.append(rest[:k])
        rest = rest[k:]
    return out


def test_every_worker_starts_on_long_tests_and_the_rest_stays_in_order() -> None:
    items = [("slow", i) for i in range(7)] + [("unit", i) for i in range(50)]  # sorted long first
    for n in (2, 3, 4):
        blocks = _blocks(_deal(items, n, lambda it: it[0] == "slow"), n)  # type: ignore[arg-type]
        assert sorted(x for b in blocks for x in b) == sorted(items)  # nothing lost or doubled
        for b in blocks:
            assert b[0][0] == "slow" and b[-1][0] == "unit", (n, b)
        counts = [sum(1 for kind, _ in b if kind == "slow") for b in blocks]
        assert max(counts) - min(counts) <= 1, (n, counts)
        units = [i for b in blocks for kind, i in b if kind == "unit"]
        assert units == sorted(units)  # contiguous runs, in file order


def test_too_many_long_tests_for_the_blocks_leave_the_order_alone() -> None:
    items = [("slow", i) for i in range(7)] + [("unit", 0)]  # blocks of 2, 3, 3: 3 long ones in each
    assert _deal(items, 3, lambda it: it[0] == "slow") == items  # type: ignore[arg-type]


def test_the_controllers_dist_option_is_read_from_its_argv() -> None:
    assert _dist_of(["tests", "-n", "3", "--dist", "worksteal"]) == "worksteal"
    assert _dist_of(["tests", "--dist=load"]) == "load"
    assert _dist_of(["tests", "-n", "3"]) is None
