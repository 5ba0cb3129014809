"""The plugin's moving parts: a robot service on its own thread and loop, and the fake robot's handle.

`ServiceHandle` runs a `RobotService` (with its Zenoh bridge on a private loopback endpoint) on a
daemon thread with its own event loop, so sync and async tests, whatever their loop, share it.
It keeps the service's log lines and, per test, the deadline misses and wake lateness. `FakeHandle`
reaches the in-process fake robot; every hook runs on the service's loop (the fake's tick task is
there), so a test never touches the fake from another thread.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import secrets
import socket
import threading
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer
    from p3dx_rt.records import TelemetryRecord
    from p3dx_rt.services.runtime.robot_service import RobotService
    from p3dx_rt.services.zenoh.bridge import ZenohBridge

T = TypeVar("T")

__all__ = ["ServiceHandle", "FakeHandle", "TestStats", "free_port"]

_BUMPER_SEGMENTS = 5


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class TestStats:
    """One test's loop figures (from the service's per-tick telemetry)."""

    nodeid: str
    ticks: int
    misses: int
    lateness_p99_ms: float | None

    def line(self) -> str:
        p99 = "-" if self.lateness_p99_ms is None else f"{self.lateness_p99_ms:.2f} ms"
        return f"{self.nodeid}: ticks {self.ticks}, deadline misses {self.misses}, wake lateness p99 {p99}"


class _LogTap(logging.Handler):
    def __init__(self, lines: collections.deque[tuple[float, str]]) -> None:
        super().__init__(logging.INFO)
        self.lines = lines
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.lines.append((time.monotonic(), self.format(record)))
        except Exception:  # noqa: BLE001 - logging must never fail a test
            pass


class ServiceHandle:
    """A running service: `endpoint` (for `connect=`), `robot_id`, `port`, `log_lines()`."""

    def __init__(self, port: str, *, map_path: str | None = None, config_path: str | None = None) -> None:
        self.requested_port = port
        self.map_path = map_path
        self.config_path = config_path
        self.robot_id = f"pytest{secrets.token_hex(3)}"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.is_fake = port.startswith("fake:")
        self.port = port
        self._lines: collections.deque[tuple[float, str]] = collections.deque(maxlen=20_000)
        self._tap = _LogTap(self._lines)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="p3dx-test-service", daemon=True)
        self._lat: collections.deque[float] = collections.deque(maxlen=100_000)
        self._ticks = 0
        self._test_start = (time.monotonic(), 0, 0)
        #: the fake robot's truth log length when this test began (its clearance is this test's)
        self.truth_from = 0
        self._svc: RobotService | None = None
        self.server: FakeRobotServer | None = None
        self._bridge: ZenohBridge | None = None
        self._fake_config: FakeRobotConfig | None = None
        self._task: asyncio.Future[None] | None = None

    @property
    def svc(self) -> RobotService:
        """The running `RobotService` (from `start()` on)."""
        if self._svc is None:
            raise RuntimeError("the service handle is not started (call start() first)")
        return self._svc

    @property
    def bridge(self) -> ZenohBridge:
        """The service's Zenoh bridge (from `start()` on)."""
        if self._bridge is None:
            raise RuntimeError("the service handle has no Zenoh bridge yet (call start() first)")
        return self._bridge

    # ------------------------------------------------------------------ lifecycle
    def start(self, timeout: float = 20.0) -> ServiceHandle:
        log = logging.getLogger("p3dx_rt")
        log.addHandler(self._tap)
        if log.level == logging.NOTSET or log.level > logging.INFO:
            log.setLevel(logging.INFO)
        self._thread.start()
        try:
            self.call(self._start(), timeout)
        except BaseException:
            self.close()
            raise
        return self

    async def _start(self) -> None:
        from p3dx_rt.config import load_config
        from p3dx_rt.drivers import fake as fr
        from p3dx_rt.safety import ServiceState
        from p3dx_rt.services.runtime.robot_service import RobotService
        from p3dx_rt.services.runtime.sdnotify import SdNotifier
        from p3dx_rt.services.zenoh import config as zc
        from p3dx_rt.services.zenoh.bridge import attach_zenoh

        if self.is_fake:
            if self.requested_port not in ("fake:", "fake://", "fake://?"):
                raise ValueError(
                    f"--p3dx-port {self.requested_port!r}: the plugin runs its own fake; give plain fake:// "
                    "(and --p3dx-map FILE for a world)"
                )
            cfg = fr.FakeRobotConfig(map_path=self.map_path) if self.map_path else fr.FakeRobotConfig()
            self._fake_config = cfg
            self.server = fr.FakeRobotServer(fr.FakeRobot(cfg))
            fr.register(self.robot_id, self.server)
            self.port = f"fake://{self.robot_id}"
        config = load_config(self.config_path, port=self.port, robot_id=self.robot_id)
        self._svc = RobotService(config, notifier=SdNotifier({}))
        self.svc.add_record_listener("telemetry", self._on_telemetry)
        self._task = asyncio.ensure_future(self.svc.run())
        t_end = time.monotonic() + 15
        while self.svc.state is not ServiceState.IDLE:
            if self._task.done():
                self._task.result()
                raise RuntimeError(f"the service on {self.port} ended before it was IDLE")
            if time.monotonic() > t_end:
                raise RuntimeError(f"the service on {self.port} is not IDLE after 15 s (state {self.svc.state.value})")
            await asyncio.sleep(0.02)
        self._bridge = attach_zenoh(self.svc, zc.service_config([self.endpoint]), self.robot_id)

    def _on_telemetry(self, rec: TelemetryRecord) -> None:
        self._ticks += 1
        self._lat.append(rec.tick.wake_lateness)

    def close(self) -> None:
        logging.getLogger("p3dx_rt").removeHandler(self._tap)
        if not self._thread.is_alive():
            return
        try:
            self.call(self._stop(), 15)
            self.call(self._loop.shutdown_default_executor(), 10)  # no thread left inside Zenoh at exit
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5)

    async def _stop(self) -> None:
        if self._bridge is not None:
            await self._bridge.aclose()
        if self._svc is not None and self._task is not None:
            self._svc.request_shutdown()
            await asyncio.wait_for(self._task, 10)
        if self.server is not None:
            from p3dx_rt.drivers import fake as fr

            fr.unregister(self.robot_id)
            await self.server.aclose()

    def call(self, coro: Coroutine[Any, Any, T], timeout: float | None = 10.0) -> T:
        """Run `coro` on the service's loop and wait for it."""
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    def on_loop(self, fn: Callable[[], T], timeout: float = 5.0) -> T:
        async def run() -> T:
            return fn()

        return self.call(run(), timeout)

    # ------------------------------------------------------------------ per test
    @property
    def state(self) -> str:
        return str(self.svc.state.value)

    def log_lines(self, since_test: bool = True) -> list[str]:
        """The service's log lines (this test's only, by default)."""
        t0 = self._test_start[0] if since_test else -1.0
        return [line for t, line in list(self._lines) if t >= t0]

    def begin_test(self) -> None:
        self._test_start = (time.monotonic(), self.svc.stats.misses, self._ticks)
        self._lat.clear()
        server = self.server
        if server is not None:
            self.on_loop(lambda: setattr(self, "truth_from", len(server.robot.truth_history)))

    def end_test(self, nodeid: str) -> TestStats:
        _, misses0, ticks0 = self._test_start
        lat = sorted(self._lat)
        p99 = 1e3 * lat[min(len(lat) - 1, int(0.99 * len(lat)))] if lat else None
        return TestStats(nodeid, self._ticks - ticks0, self.svc.stats.misses - misses0, p99)

    def to_rest(self, timeout: float = 10.0) -> None:
        """Back to rest and IDLE for the next test: stop, wait for rest, clear latches, disarm."""
        self.call(self._to_rest(timeout), timeout + 5)

    async def _to_rest(self, timeout: float) -> None:
        from p3dx_rt.safety import ServiceState as S

        svc = self.svc
        if self.server is not None:
            self._clear_faults()
        t_end = time.monotonic() + timeout
        burst = self.bridge.limits.build_rate[1]  # the next test gets the full burst of trajectory starts
        while time.monotonic() < t_end:
            st = svc.state
            try:
                if st is S.IDLE:
                    if self.bridge.trajectory_builds_available >= burst:
                        return
                if st is S.RUNNING:
                    svc.stop()
                elif st is S.READY:
                    svc.disarm()
                elif st in (S.ESTOP, S.FAULT):
                    svc.reset()
            except Exception:  # noqa: BLE001 - not at rest yet; try again
                pass
            await asyncio.sleep(0.05)
        raise RuntimeError(f"the service did not come back to IDLE within {timeout:.0f} s (state {svc.state.value})")

    def _clear_faults(self) -> None:
        if self.server is None or self._fake_config is None:
            return
        r, cfg = self.server.robot, self._fake_config
        if r.config.battery_dv != cfg.battery_dv:
            r.set_battery(cfg.battery_dv / 10)
        if r.config.sonar_dropout != cfg.sonar_dropout:
            r.set_sonar_dropout(cfg.sonar_dropout)
        r.set_bumpers(0, 0)
        r.set_stall(False, False)
        r.faults.sips_paused = False
        if r.stop_button:
            r.release_stop_button()


class FakeHandle:
    """The fake robot behind `p3dx_service` (only with `--p3dx-port fake://`). Units: m, rad, s, V."""

    def __init__(self, service: ServiceHandle) -> None:
        assert service.server is not None
        self._s = service
        self._robot = service.server.robot
        self._boxes = 0

    @property
    def robot(self) -> FakeRobot:
        """The `FakeRobot` itself (use from the service's loop: `service.on_loop`)."""
        return self._robot

    def truth(self) -> tuple[float, float, float]:
        """True pose (x m, y m, theta rad) in the map frame (not the odometry the robot reports)."""
        x, y, th = self._s.on_loop(lambda: self._robot.true_pose)
        return (float(x), float(y), float(th))

    def min_clearance(self) -> float:
        """Smallest distance (m) between the body and anything solid over this test so far (from the
        truth log; inf with nothing in the world)."""

        def calc() -> float:
            hist = list(self._robot.truth_history)[self._s.truth_from :]
            world = self._robot.world
            if not hist:
                x, y, th = self._robot.true_pose
                return float(world.clearance(1e3 * x, 1e3 * y, th)) / 1e3
            return min(world.clearance(1e3 * h.x_m, 1e3 * h.y_m, h.theta_rad) for h in hist) / 1e3

        return self._s.on_loop(calc, timeout=30)

    def cut_link(self, seconds: float) -> None:
        """No SIPs for `seconds` (the service sees the link go and come back)."""
        if not 0 < seconds <= 60:
            raise ValueError(f"cut_link({seconds!r}): 0..60 s")

        def cut() -> None:
            self._robot.faults.sips_paused = True
            self._s._loop.call_later(seconds, setattr, self._robot.faults, "sips_paused", False)

        self._s.on_loop(cut)

    def stall(self, side: str = "both") -> None:
        """Report a wheel stall: side 'left', 'right', 'both', or 'none' to clear it."""
        sides = {"left": (True, False), "right": (False, True), "both": (True, True), "none": (False, False)}
        if side not in sides:
            raise ValueError(f"stall({side!r}): one of {', '.join(sides)}")
        self._s.on_loop(lambda: self._robot.set_stall(*sides[side]))

    def press_bumper(self, segment: int, *, rear: bool = False) -> None:
        """Press bumper segment 0..4 (front unless `rear`); `release_bumpers()` lets go."""
        if not (isinstance(segment, int) and 0 <= segment < _BUMPER_SEGMENTS):
            raise ValueError(f"press_bumper({segment!r}): segment 0..{_BUMPER_SEGMENTS - 1}")
        mask = 1 << segment
        self._s.on_loop(lambda: self._robot.set_bumpers(0 if rear else mask, mask if rear else 0))

    def release_bumpers(self) -> None:
        self._s.on_loop(lambda: self._robot.set_bumpers(0, 0))

    def set_battery(self, volts: float) -> None:
        self._s.on_loop(lambda: self._robot.set_battery(volts))

    def sonar_dropout(self, fraction: float) -> None:
        """Each sonar echo is lost (reads max range) with this probability from now on."""
        self._s.on_loop(lambda: self._robot.set_sonar_dropout(fraction))

    def add_box(self, x: float, y: float, w: float, h: float, name: str | None = None) -> str:
        """A box centred at (x, y) m, w by h m (map frame); returns its name (for `remove`)."""
        if not (w > 0 and h > 0):
            raise ValueError(f"add_box: width and height must be > 0 m, got {w!r}, {h!r}")
        self._boxes += 1
        box = name or f"box{self._boxes}"
        x1, y1, x2, y2 = (1e3 * (x - w / 2), 1e3 * (y - h / 2), 1e3 * (x + w / 2), 1e3 * (y + h / 2))
        self._s.on_loop(lambda: self._robot.world.set_box(box, x1, y1, x2, y2))
        return box

    def remove(self, name: str) -> bool:
        return self._s.on_loop(lambda: self._robot.world.remove(name))

    def reset_world(self) -> None:
        """Remove every box a test added (the map's walls stay)."""
        self._s.on_loop(lambda: [self._robot.world.remove(n) for n in list(self._robot.world.obstacles)])


def map_path(value: str | None) -> str | None:
    """`--p3dx-map`: a file (checked here, so a typo fails at start) or an example map name."""
    if value is None:
        return None
    from p3dx_rt.drivers.fake.world import resolve_map

    return str(resolve_map(Path(value) if Path(value).exists() else value))
