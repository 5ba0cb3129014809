"""The unit tier's selection: tests with real I/O are marked `integration` wherever they live, and
pure ones are not (so `make test-fast` neither runs a process nor skips a unit test)."""

from __future__ import annotations

import pytest

#: modules whose every test brings up ptys, TCP, Zenoh or processes
ALL_IO = ("test_integration_tcp.py", "test_integration_pty.py", "test_fault_link.py", "test_zenoh_fleet.py")
#: modules of pure cores: none of their tests may be taken for integration
ALL_PURE = ("test_arcos_units.py", "test_mapping.py", "test_schedule.py", "test_loopstats.py")


def _items(request: pytest.FixtureRequest, module: str) -> list[pytest.Item]:
    items = [i for i in request.session.items if i.path.name == module]
    if not items:
        pytest.skip(f"{module} not collected in this run")
    return items


@pytest.mark.parametrize("module", ALL_IO)
def test_io_tests_are_marked_integration(request: pytest.FixtureRequest, module: str) -> None:
    unmarked = [i.nodeid for i in _items(request, module) if i.get_closest_marker("integration") is None]
    assert unmarked == []


@pytest.mark.parametrize("module", ALL_PURE)
def test_pure_tests_stay_in_the_unit_tier(request: pytest.FixtureRequest, module: str) -> None:
    marked = [i.nodeid for i in _items(request, module) if i.get_closest_marker("integration") is not None]
    assert marked == []
