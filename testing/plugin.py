"""pytest plugin `p3dx` (entry point `pytest11`): run a lab's own HIL tests on the fake, MobileSim or the robot.

Options: `--p3dx-port URL` (default `fake://`; `tcp://host:8101` for MobileSim or a `fake-robot
--listen`, a serial device for the robot), `--p3dx-map FILE` (the fake's world), `--p3dx-config
FILE` (the service's TOML). Fixtures: `p3dx_service` (one service per session on a private loopback
Zenoh endpoint, back to rest and IDLE after each test; `@pytest.mark.p3dx_fresh` restarts it first),
`p3dx_robot` (an async SDK `Robot` connected to it), `p3dx_robot_sync`, `p3dx_fake` (the fake's
handle; tests using it are skipped on any other port). Markers: `p3dx_hil` (only on a non-fake
port), `p3dx_fake_only`. At the session's end one line per test gives the service's deadline misses
and wake-lateness p99; a failing test's report carries the service's log. See docs/testing.md.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Generator, Iterator
from typing import TYPE_CHECKING

import pytest

from p3dx_rt.testing.harness import FakeHandle, ServiceHandle, TestStats, map_path

if TYPE_CHECKING:
    from p3dx_rt.sdk.client import Robot
    from p3dx_rt.sdk.sync import SyncRobot

_KEY_SERVICE = pytest.StashKey[ServiceHandle | None]()
_KEY_STATS = pytest.StashKey[list[TestStats]]()
_USED = pytest.StashKey[ServiceHandle]()


def pytest_addoption(parser: pytest.Parser) -> None:
    g = parser.getgroup("p3dx", "p3dx-rt hardware-in-the-loop tests")
    g.addoption(
        "--p3dx-port",
        default="fake://",
        metavar="URL",
        help="robot port for p3dx_service: fake:// (default), tcp://HOST:8101 (MobileSim, fake-robot), /dev/ttyUSB0",
    )
    g.addoption("--p3dx-map", default=None, metavar="FILE", help="world for the fake robot (a .map file or name)")
    g.addoption("--p3dx-config", default=None, metavar="FILE", help="the service's config (TOML)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "p3dx_hil: runs only against a real port (not fake://)")
    config.addinivalue_line("markers", "p3dx_fake_only: runs only against the fake robot (fake://)")
    config.addinivalue_line("markers", "p3dx_fresh: give this test a freshly started p3dx_service")
    config.stash[_KEY_SERVICE] = None
    config.stash[_KEY_STATS] = []


def _is_fake(config: pytest.Config) -> bool:
    return str(config.getoption("--p3dx-port")).startswith("fake:")


def pytest_runtest_setup(item: pytest.Item) -> None:
    fake = _is_fake(item.config)
    port = item.config.getoption("--p3dx-port")
    if item.get_closest_marker("p3dx_hil") and fake:
        pytest.skip("p3dx_hil: needs a real port (--p3dx-port tcp://HOST:8101 or a serial device), not fake://")
    if item.get_closest_marker("p3dx_fake_only") and not fake:
        pytest.skip(f"p3dx_fake_only: runs on the fake robot only (--p3dx-port is {port})")


def _start(config: pytest.Config) -> ServiceHandle:
    port = str(config.getoption("--p3dx-port"))
    try:
        mp = map_path(config.getoption("--p3dx-map"))
    except ValueError as exc:
        raise pytest.UsageError(f"--p3dx-map: {exc}") from exc
    if mp is not None and not port.startswith("fake:"):
        raise pytest.UsageError(f"--p3dx-map is for the fake robot; --p3dx-port is {port}")
    if port.startswith("fake:") and port not in ("fake:", "fake://", "fake://?"):
        raise pytest.UsageError(
            f"--p3dx-port {port}: the plugin runs its own fake robot; give plain fake:// (and --p3dx-map FILE)"
        )
    return ServiceHandle(port, map_path=mp, config_path=config.getoption("--p3dx-config")).start()


@pytest.fixture(scope="session")
def _p3dx_session(request: pytest.FixtureRequest) -> Iterator[None]:
    yield
    svc = request.config.stash[_KEY_SERVICE]
    if svc is not None:
        svc.close()
        request.config.stash[_KEY_SERVICE] = None


@pytest.fixture
def p3dx_service(request: pytest.FixtureRequest, _p3dx_session: None) -> Iterator[ServiceHandle]:
    """The session's service (started on first use), at rest and IDLE; put back to rest after the test."""
    config = request.config
    svc = config.stash[_KEY_SERVICE]
    if svc is not None and request.node.get_closest_marker("p3dx_fresh"):
        svc.close()
        svc = None
    if svc is None:
        svc = _start(config)
        config.stash[_KEY_SERVICE] = svc
    request.node.stash[_USED] = svc
    svc.to_rest()
    svc.begin_test()
    yield svc
    config.stash[_KEY_STATS].append(svc.end_test(request.node.nodeid))
    if svc.server is not None:
        FakeHandle(svc).reset_world()
    svc.to_rest()


try:
    import pytest_asyncio

    @pytest_asyncio.fixture
    async def p3dx_robot(p3dx_service: ServiceHandle) -> AsyncIterator[Robot]:
        """An SDK `Robot` connected to `p3dx_service` (async; needs pytest-asyncio)."""
        from p3dx_rt.sdk import connect

        async with connect(robot=p3dx_service.robot_id, connect=p3dx_service.endpoint, owner="pytest") as robot:
            yield robot

except ImportError:  # pragma: no cover - without pytest-asyncio there is only the sync robot

    @pytest.fixture
    def p3dx_robot() -> None:
        pytest.skip("p3dx_robot is async and needs pytest-asyncio (pip install pytest-asyncio)")


@pytest.fixture
def p3dx_robot_sync(p3dx_service: ServiceHandle) -> Iterator[SyncRobot]:
    """A blocking SDK robot (`connect_sync`) connected to `p3dx_service`."""
    from p3dx_rt.sdk import connect_sync

    with connect_sync(robot=p3dx_service.robot_id, connect=p3dx_service.endpoint, owner="pytest") as robot:
        yield robot


@pytest.fixture
def p3dx_fake(request: pytest.FixtureRequest) -> FakeHandle:
    """The fake robot's handle (truth, faults, boxes); the test is skipped on a non-fake port."""
    if not _is_fake(request.config):
        pytest.skip(f"p3dx_fake: needs --p3dx-port fake:// (it is {request.config.getoption('--p3dx-port')})")
    svc: ServiceHandle = request.getfixturevalue("p3dx_service")
    return FakeHandle(svc)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    rep = yield
    svc = item.stash.get(_USED, None)
    if svc is not None and rep.failed:
        lines = svc.log_lines()
        rep.sections.append(("p3dx service log", "\n".join(lines[-400:]) or "(no log lines during this test)"))
    return rep


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter, exitstatus: int, config: pytest.Config) -> None:
    stats = config.stash.get(_KEY_STATS, [])
    if not stats:
        return
    terminalreporter.section("p3dx service loop per test")
    for s in stats:
        terminalreporter.write_line(s.line())
