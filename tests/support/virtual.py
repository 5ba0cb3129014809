"""A robot service and its fake robot on simulated time, for scenarios that last seconds of motion.

Why: a trajectory or a drive at a wall takes 5-20 s of the robot's time; on a `VirtualTimeLoop`
(the loop calibrate's simulation runs on) the same service, the same ARCOS bytes through the
in-process `fake://` link and the same fake physics run those seconds as fast as the CPU allows,
and the same way every time. The service takes the loop's clock and the fake robot too, so
every deadline, timer and SIP is in one time. What real time adds (a pty, the scheduler's jitter)
stays with one real-time run per property.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import threading
from collections.abc import AsyncIterator, Callable
from typing import Any

from p3dx_rt.services.remote.umbmark_drive import VirtualTimeLoop, run_virtual

__all__ = ["VirtualTimeLoop", "run_virtual", "now", "until", "virtual_service"]

_names = itertools.count()


def now() -> float:
    """The running loop's time: simulated on a VirtualTimeLoop, `time.monotonic()` otherwise."""
    return asyncio.get_running_loop().time()


async def until(pred: Callable[[], object], timeout: float, step: float = 0.01) -> None:
    """Wait on the loop's own clock until `pred()`; fail after `timeout` seconds of that clock."""
    t_end = now() + timeout
    while not pred():
        if now() > t_end:
            raise AssertionError(f"condition not reached within {timeout:g} s")
        await asyncio.sleep(step)


@contextlib.asynccontextmanager
async def virtual_service(robot_config: Any = None, **config_kw: Any) -> AsyncIterator[tuple[Any, Any, Any]]:
    """(service, fake robot, fake server) on the running loop's clock, the service up and IDLE.

    `config_kw` go to `support.service_config` (sections as dicts). Run it inside `run_virtual`.
    """
    from p3dx_rt.drivers import fake as fr
    from p3dx_rt.safety import ServiceState
    from p3dx_rt.services.runtime.robot_service import RobotService
    from p3dx_rt.services.runtime.sdnotify import SdNotifier
    from support import service_config

    loop = asyncio.get_running_loop()
    if not isinstance(loop, VirtualTimeLoop):
        raise RuntimeError("virtual_service runs inside run_virtual(...)")
    if threading.current_thread() is not threading.main_thread():
        # off the main thread the controller step has no SIGALRM guard and runs on a worker
        # thread, which simulated time does not wait for: every step would time out
        raise RuntimeError("virtual_service needs the main thread: call run_virtual from a sync test")
    robot = fr.FakeRobot(robot_config or fr.FakeRobotConfig(seed=1), clock=loop.time)
    server = fr.FakeRobotServer(robot)
    name = f"virtual-{next(_names)}"
    fr.register(name, server)
    svc = RobotService(service_config(f"fake://{name}", **config_kw), clock=loop.time, notifier=SdNotifier({}))
    task = asyncio.create_task(svc.run())
    try:
        await until(lambda: svc.state is ServiceState.IDLE or task.done(), timeout=8.0)
        if task.done():
            task.result()  # the service's own error, if it ended
            raise AssertionError("the service ended before IDLE")
        yield svc, robot, server
    finally:
        svc.request_shutdown()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(task, timeout=3.0)
        fr.unregister(name)
        await server.aclose()
