"""Shared test support: the one place for fixtures' building blocks and helpers.

Imported by test files as `from support import ...` (pytest puts tests/ on sys.path); the fixtures
built from these live in `tests/conftest.py`. Modules: `clock` (virtual time and fired timers),
`robots` (fake robot over a pty / TCP), `zenoh_pair` (loopback sessions, scouting off), `faults`
(the fault-row check), the scenarios `bench/` also runs: `fault_rig`, `fault_rows`, `fault_procs`
(the fault table), `hostile` (hostile payloads and streams), `arcos_fuzz` (the parser fuzzer and
its oracle). This module: waiting, free ports, service configs and runners, sd_notify.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

__all__ = ["wait_for", "wait_until_sync", "NotifyReader", "Running", "start_service", "free_port", "service_config"]


async def wait_for(pred: Callable[[], object], timeout: float = 5.0, step: float = 0.01) -> None:
    """Poll `pred` on the loop until it is true; fail with a clear message after `timeout`."""
    t_end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > t_end:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(step)


def wait_until_sync(pred: Callable[[], object], timeout: float = 5.0, step: float = 0.01) -> None:
    """`wait_for` for threads and subprocess tests that have no event loop."""
    t_end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > t_end:
            raise AssertionError("condition not reached in time")
        time.sleep(step)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def service_config(port: str, **kw: Any) -> Any:
    """A service config at T = 0.1 s (tests are quicker) with overrides per section."""
    from p3dx_rt.config import load_config

    loop = {"period_s": 0.1, **kw.pop("loop", {})}
    return load_config(port=port, loop=loop, **kw)


class NotifyReader:
    """A real NOTIFY_SOCKET receiver on its own thread, stamping datagrams on arrival."""

    def __init__(self, path: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.05)
        self.msgs: list[tuple[float, list[str]]] = []
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            self.msgs.append((time.monotonic(), data.decode().split("\n")))

    def lines(self) -> list[str]:
        return [ln for _, m in self.msgs for ln in m]

    def close(self) -> None:
        self._stop.set()
        self._th.join()
        self.sock.close()


class Running:
    """A RobotService task with its teardown."""

    def __init__(self, svc: Any) -> None:
        self.svc = svc
        self.task = asyncio.create_task(svc.run())

    async def close(self) -> None:
        self.svc.request_shutdown()
        try:
            await asyncio.wait_for(self.task, timeout=3)
        except Exception:  # noqa: BLE001 - a failed service raises ServiceFailure; the test checks it
            pass


async def start_service(
    config: Any, *, until: Callable[[Any], bool] | None = None, timeout: float = 8.0, **kw: Any
) -> Running:
    """Start a RobotService and wait until `until(svc)` (default: IDLE)."""
    from p3dx_rt.safety import ServiceState
    from p3dx_rt.services.runtime.robot_service import RobotService
    from p3dx_rt.services.runtime.sdnotify import SdNotifier

    kw.setdefault("notifier", SdNotifier({}))
    r = Running(RobotService(config, **kw))
    cond = until or (lambda svc: svc.state is ServiceState.IDLE)
    await wait_for(lambda: cond(r.svc) or r.task.done(), timeout=timeout)
    return r
