"""The pytest plugin, tested the way pytest plugins are (`pytester`, each run a real pytest process):
its options, each fixture, the skips, the per-test loop lines, the service log on a failure; and the
same user test file against `fake://` and against `p3dx-rt fake-robot --listen` over TCP."""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Iterator

import pytest

pytest_plugins = ["pytester"]

# What a lab would write: motion through the SDK, truth and faults through p3dx_fake.
USER_TESTS = """
import math
import pytest
from p3dx_rt import Line, MotionStopped, RobotRefused


def line_from(status, length=0.2):
    p = status.service["pose"]
    return Line(start_x=p["x"], start_y=p["y"], heading=p["theta"], speed=0.25, length=length)


@pytest.mark.asyncio
async def test_drive_a_line(p3dx_robot, p3dx_service):
    assert p3dx_robot.robot_id == p3dx_service.robot_id
    run = await p3dx_robot.start(line_from(await p3dx_robot.status()))
    res = await run.wait(timeout=20)
    assert res.outcome == "finished", res
    assert res.max_position_error_m is not None and res.max_position_error_m < 0.1


def test_sync_robot_starts_idle(p3dx_robot_sync, p3dx_service):
    st = p3dx_robot_sync.status()
    assert st.state == "IDLE"  # the previous test left it running: the plugin brought it back
    assert p3dx_service.endpoint.startswith("tcp/127.0.0.1:")
    assert p3dx_service.port


@pytest.mark.p3dx_fake_only
def test_truth_and_a_box(p3dx_fake, p3dx_robot_sync):
    x, y, th = p3dx_fake.truth()
    assert all(math.isfinite(v) for v in (x, y, th))
    p3dx_fake.add_box(x + 1.0, y, 0.2, 0.2)
    c = p3dx_fake.min_clearance()
    assert 0.5 < c < 1.0, c


@pytest.mark.p3dx_fake_only
def test_bumper_stops_a_run(p3dx_fake, p3dx_robot_sync):
    run = p3dx_robot_sync.start(line_from(p3dx_robot_sync.status(), length=2.0))
    p3dx_fake.press_bumper(2)
    res = run.wait(timeout=10)
    assert res.outcome == "stopped" and "bumper" in res.reason, res
    with pytest.raises(MotionStopped):
        res.raise_for_outcome()


@pytest.mark.p3dx_fake_only
def test_stall_battery_dropout_cut(p3dx_fake, p3dx_robot_sync):
    p3dx_fake.set_battery(11.5)
    p3dx_fake.sonar_dropout(0.5)
    for tel in p3dx_robot_sync.telemetry():
        if tel.battery_v is not None and abs(tel.battery_v - 11.5) < 0.05:
            break
    run = p3dx_robot_sync.start(line_from(p3dx_robot_sync.status(), length=2.0))
    p3dx_fake.stall("left")
    res = run.wait(timeout=10)
    assert res.outcome == "stopped" and "stall" in res.reason, res
    p3dx_fake.stall("none")
    p3dx_fake.cut_link(0.8)
    for st in p3dx_robot_sync.events():
        if st.kind in ("fault", "link_lost", "warning") or "link" in st.message:
            break


@pytest.mark.p3dx_fake_only
def test_nothing_leaks_from_the_last_test(p3dx_fake, p3dx_robot_sync):
    assert p3dx_fake.min_clearance() == math.inf  # the box of an earlier test is gone
    for tel in p3dx_robot_sync.telemetry():
        if tel.battery_v is not None:
            assert abs(tel.battery_v - 13.0) < 0.05  # the battery is back
            break


def test_refused_while_owned(p3dx_robot_sync, p3dx_service):
    from p3dx_rt import connect_sync
    run = p3dx_robot_sync.start(line_from(p3dx_robot_sync.status(), length=1.0))
    with connect_sync(robot=p3dx_service.robot_id, connect=p3dx_service.endpoint, owner="other") as other:
        with pytest.raises(RobotRefused) as exc:
            other.start(line_from(other.status()), arm=False)
    assert exc.value.owner == "pytest" and exc.value.code == "not_owner"
    run.cancel()


@pytest.mark.p3dx_hil
def test_only_on_a_real_port(p3dx_robot_sync):
    assert p3dx_robot_sync.status().state == "IDLE"
"""

FAILING = """
def test_fails_after_arming(p3dx_robot_sync):
    p3dx_robot_sync.arm()
    assert p3dx_robot_sync.status().state == "RUNNING", "deliberately wrong"
"""


@pytest.fixture
def user_files(pytester: pytest.Pytester) -> pytest.Pytester:
    pytester.makepyfile(test_user=USER_TESTS, test_failing=FAILING)
    return pytester


@pytest.fixture
def fake_robot_tcp() -> Iterator[str]:
    """`p3dx-rt fake-robot --listen tcp://127.0.0.1:0` in its own process; its URL."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "p3dx_rt.services.cli", "fake-robot", "--listen", "tcp://127.0.0.1:0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert proc.stdout is not None
        url = proc.stdout.readline().strip()  # port 0: it prints the URL it got first
        assert url.startswith("tcp://127.0.0.1:"), url
        yield url
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.mark.slow
def test_user_file_on_the_fake(user_files: pytest.Pytester) -> None:
    res = user_files.runpytest_subprocess("-p", "no:cacheprovider", "-rs", "test_user.py", "test_failing.py")
    res.assert_outcomes(passed=7, skipped=1, failed=1)
    out = res.stdout.str()
    assert "p3dx_hil: needs a real port" in out  # the skip says why
    # the failing test's report carries the service's log (its arm, from the service's own logger)
    fail = out[out.index("test_fails_after_arming") :]
    assert "p3dx service log" in fail and "IDLE -> READY" in fail
    # one line per test at the end with misses and lateness
    assert "p3dx service loop per test" in out
    lines = [ln for ln in out.splitlines() if "deadline misses" in ln and "wake lateness p99" in ln]
    assert len(lines) == 8, lines
    drive = next(ln for ln in lines if "test_drive_a_line: ticks" in ln)
    m = re.search(r"ticks (\d+), deadline misses \d+, wake lateness p99 ([0-9.]+) ms", drive)
    assert m is not None and int(m.group(1)) > 0, drive  # the per-tick records reached the handle


@pytest.mark.slow
def test_same_file_over_tcp_skips_the_fake_only_tests(user_files: pytest.Pytester, fake_robot_tcp: str) -> None:
    res = user_files.runpytest_subprocess(
        "-p", "no:cacheprovider", "-rs", "--p3dx-port", fake_robot_tcp, "test_user.py"
    )
    res.assert_outcomes(passed=4, skipped=4)
    out = res.stdout.str()
    assert "SKIPPED [4]" in out and "p3dx_fake_only: runs on the fake robot only (--p3dx-port is tcp://" in out


@pytest.mark.slow
def test_map_and_config_options(pytester: pytest.Pytester) -> None:
    cfg = pytester.makefile(".toml", svc="[loop]\nperiod_s = 0.05\n")
    pytester.makepyfile(
        test_opts=f"""
import math

def test_options_reach_the_service(p3dx_fake, p3dx_robot_sync, p3dx_service):
    st = p3dx_robot_sync.status()
    assert st.service["config"]["loop"]["period_s"] == 0.05
    assert p3dx_service.port.startswith("fake://")
    # room_box: a wall 1 m behind the start, a box 2.5 m ahead
    c = p3dx_fake.min_clearance()
    assert 0.5 < c < 1.0, c
    assert {str(cfg)!r}
"""
    )
    pytester.makepyfile(
        test_fresh="""
import pytest
ids = []

def test_first(p3dx_service):
    ids.append(p3dx_service.robot_id)

def test_same(p3dx_service):
    assert p3dx_service.robot_id == ids[0]  # shared by the session

@pytest.mark.p3dx_fresh
def test_fresh(p3dx_service):
    assert p3dx_service.robot_id != ids[0] and p3dx_service.state == "IDLE"
"""
    )
    res = pytester.runpytest_subprocess("-p", "no:cacheprovider", "--p3dx-map", "room_box", "--p3dx-config", str(cfg))
    res.assert_outcomes(passed=4)


def test_a_bad_map_is_a_usage_error(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_x="def test_x(p3dx_service):\n    pass\n")
    res = pytester.runpytest_subprocess("-p", "no:cacheprovider", "--p3dx-map", "no-such-map")
    assert res.ret != 0
    assert "no such file, and not an example map" in res.stdout.str() + res.stderr.str()


def test_a_fake_url_with_options_is_a_usage_error(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_x="def test_x(p3dx_service):\n    pass\n")
    res = pytester.runpytest_subprocess("-p", "no:cacheprovider", "--p3dx-port", "fake://?map=corridor")
    assert res.ret != 0 and "give plain fake://" in res.stdout.str() + res.stderr.str()


def test_options_are_in_help(pytester: pytest.Pytester) -> None:
    res = pytester.runpytest_subprocess("--help")
    out = res.stdout.str()
    for opt in ("--p3dx-port", "--p3dx-map", "--p3dx-config"):
        assert opt in out


def test_markers_are_registered(pytester: pytest.Pytester) -> None:
    res = pytester.runpytest_subprocess("--markers")
    out = res.stdout.str()
    assert "p3dx_hil" in out and "p3dx_fake_only" in out and "p3dx_fresh" in out


def test_a_handle_used_before_start_says_so() -> None:
    from p3dx_rt.testing.harness import ServiceHandle

    h = ServiceHandle("fake://")
    try:
        with pytest.raises(RuntimeError, match=r"not started \(call start\(\) first\)"):
            _ = h.svc
        with pytest.raises(RuntimeError, match=r"no Zenoh bridge yet \(call start\(\) first\)"):
            _ = h.bridge
        assert h.server is None
    finally:
        h._loop.close()
