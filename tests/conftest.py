"""Shared test configuration: the hypothesis profile for CI, shared paths, and the fixtures built
from `tests/support/` (a fake robot on a pty or on TCP, a running service, a Zenoh pair, virtual
time). Helpers that are not fixtures are imported straight from `support`.

The unit tier (`make test-fast`): every test that starts a process, opens a socket, a pty or a
Zenoh session, or runs a real service gets the `integration` marker here (from its fixtures and its
own source, see `_is_integration`), so the tier does not depend on which file a test sits in.
"""

from __future__ import annotations

import inspect
import os
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, settings
from support import Running, start_service
from support import robots as _robots
from support.clock import VirtualClock
from support.zenoh_pair import ZenohPair

settings.register_profile("ci", max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))

TESTS_DIR = Path(__file__).resolve().parent
DATA_DIR = TESTS_DIR / "data"

#: fixtures that bring up real I/O (a fake robot on a pty or TCP, a service, Zenoh sessions)
IO_FIXTURES = frozenset({"pty_robot", "tcp_robot", "service", "zenoh_pair"})
#: words in a test's own source that mean real processes, sockets, ptys, Zenoh or wall-clock waits
IO_WORDS = (
    "subprocess",
    "Popen",
    "zenoh",
    "Zenoh",
    "serve_pty",
    "serve_tcp",
    "openpty",
    "socket",
    "start_service",
    "RobotService(",
    "Rig(",
    "row_",
    "pty_robot",
    "tcp_robot",
    "time.sleep(",
    "asyncio.sleep(",
    "wait_for(",
    "wait_until",
    "run_cli",
    "capture_stream",
    "Thread(",
    "FakeRobotServer",
    "ArcosClient",
    "open_link",
    "connect(",
)


def _is_integration(item: pytest.Item) -> bool:
    """Real I/O by fixture, or by what the test's own code (or its module, for a coroutine test
    in a module that does I/O at all) calls; when in doubt, integration."""
    if IO_FIXTURES & set(getattr(item, "fixturenames", ())):
        return True
    fn = getattr(item, "function", None)
    if fn is None:
        return True
    try:
        src = inspect.getsource(fn)
        mod_src = inspect.getsource(inspect.getmodule(fn))  # type: ignore[arg-type]
    except (OSError, TypeError):
        return True
    if any(w in src for w in IO_WORDS):
        return True
    return inspect.iscoroutinefunction(fn) and any(w in mod_src for w in IO_WORDS)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "integration: real processes, sockets, ptys, Zenoh or a running service (set by conftest)"
    )


def _tier(item: pytest.Item) -> int:
    return 0 if item.get_closest_marker("slow") else 1 if item.get_closest_marker("integration") else 2


def _deal(items: list[pytest.Item], n: int, long: Callable[[pytest.Item], bool]) -> list[pytest.Item]:
    """`items` (long ones first) laid out over the n blocks that xdist's worksteal gives its workers.

    worksteal hands worker i the i-th contiguous block of the list (sized as below) and an idle
    worker later steals from the tail of the longest queue. Sorted alone, every long test sat in
    worker 0's block, run one after another while the others ran unit tests. Here each block
    starts with its share of the long tests (dealt round) and goes on with a contiguous run of the
    others, so a module's tests still share its module-scoped fixtures on one worker."""
    sizes, left = [], len(items)
    for i in range(n):
        sizes.append(left // (n - i))
        left -= sizes[-1]
    longs = [it for it in items if long(it)]
    if -(-len(longs) // n) > min(sizes):  # more long tests than a block holds: leave the order
        return items
    rest = iter([it for it in items if not long(it)])
    out: list[pytest.Item] = []
    for i, size in enumerate(sizes):
        share = longs[i::n][:size]
        out += share
        out += [next(rest) for _ in range(size - len(share))]
    return out


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark the integration tests, then run the long ones first: the xdist workers start on the
    multi-second scenarios and fill the end with unit tests, instead of one worker finishing
    alone on a slow test (a stable sort keeps each tier in file order)."""
    for item in items:
        if _is_integration(item):
            item.add_marker(pytest.mark.integration)
    items.sort(key=_tier)
    winput = getattr(config, "workerinput", {})
    if int(winput.get("workercount", 0)) > 1 and _dist_of(winput.get("mainargv", [])) == "worksteal":
        items[:] = _deal(items, int(winput["workercount"]), lambda it: _tier(it) == 0)


def _dist_of(argv: list[str]) -> str | None:
    """The controller's --dist (a worker's own option reads "no")."""
    for i, a in enumerate(argv):
        if a == "--dist" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--dist="):
            return a.split("=", 1)[1]
    return None


@pytest.fixture
def clock() -> VirtualClock:
    """Virtual monotonic time at t = 100 s; move it with `advance`, which fires due timers."""
    return VirtualClock()


@pytest.fixture
async def pty_robot() -> AsyncIterator[tuple[Any, str]]:
    """(FakeRobotServer, slave path) of a default fake P3-DX on a fresh pty."""
    async with _robots.pty_robot() as pair:
        yield pair


@pytest.fixture
async def tcp_robot() -> AsyncIterator[tuple[Any, str]]:
    """(FakeRobotServer, tcp://127.0.0.1:<port>) of a default fake P3-DX."""
    async with _robots.tcp_robot() as pair:
        yield pair


@pytest.fixture
async def service() -> AsyncIterator[Callable[..., Awaitable[Running]]]:
    """Factory: `await service(config, **RobotService kwargs)` starts a RobotService (waits for IDLE
    unless `until=` says otherwise); every one started is shut down at teardown."""
    started: list[Running] = []

    async def make(config: Any, **kw: Any) -> Running:
        r = await start_service(config, **kw)
        started.append(r)
        return r

    yield make
    for r in reversed(started):
        await r.close()
    assert all(r.task.done() for r in started), "a service did not shut down within 3 s"


@pytest.fixture
def zenoh_pair() -> Iterator[ZenohPair]:
    """A listening peer and a client connected to it on tcp/127.0.0.1:<free port>, scouting off."""
    pair = ZenohPair()
    yield pair
    pair.close()
