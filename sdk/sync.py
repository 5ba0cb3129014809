"""`connect_sync(...)`: the SDK's API, blocking, for scripts and notebooks.

A portal: one event loop on a daemon thread runs the async SDK; every blocking call submits its
coroutine there and waits for the result. Iterators pull one message per call the same way.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable, Coroutine, Iterator
from typing import Any, Generic, TypeVar

from p3dx_rt import schemas as S
from p3dx_rt.sdk import client as C
from p3dx_rt.sdk.models import RunResult
from p3dx_rt.services.remote.client import RemoteRobot

__all__ = ["connect_sync", "SyncRobot", "SyncRun", "SyncTeleop"]

T = TypeVar("T")


class _Portal:
    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="p3dx-sdk-portal", daemon=True)
        self._thread.start()

    def call(self, coro: Coroutine[Any, Any, T], timeout: float | None = None) -> T:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def close(self) -> None:
        # wait for the executor's threads (a Zenoh query in flight, e.g. a heartbeat's): a thread
        # still inside Zenoh when the interpreter exits aborts the process
        with contextlib.suppress(Exception):
            asyncio.run_coroutine_threadsafe(self.loop.shutdown_default_executor(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(5.0)
        if not self._thread.is_alive():
            self.loop.close()


class _SyncIter(Generic[T], Iterator[T]):
    def __init__(self, portal: _Portal, sub: C.Subscription[Any]) -> None:
        self._p, self._sub = portal, sub

    def __iter__(self) -> _SyncIter[T]:
        return self

    def __next__(self) -> T:
        async def one() -> Any:
            try:
                return True, await self._sub.__anext__()
            except StopAsyncIteration:
                return False, None

        more, item = self._p.call(one())
        if not more:
            raise StopIteration
        return item  # type: ignore[no-any-return]

    @property
    def dropped(self) -> int:
        return self._sub.dropped

    def close(self) -> None:
        self._p.loop.call_soon_threadsafe(self._sub.close)

    def __enter__(self) -> _SyncIter[T]:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


class SyncRun:
    """Blocking view of a `Run`."""

    def __init__(self, portal: _Portal, run: C.Run) -> None:
        self._p, self.run = portal, run

    def wait(self, timeout: float | None = None) -> RunResult:
        return self._p.call(self.run.wait(timeout))

    def cancel(self) -> RunResult:
        return self._p.call(self.run.cancel())

    def telemetry(self, queue_size: int = 256) -> _SyncIter[S.Telemetry]:
        return _SyncIter(self._p, self._p.call(_make(lambda: self.run.telemetry(queue_size))))

    @property
    def done(self) -> bool:
        return self.run.done


class SyncTeleop:
    def __init__(self, portal: _Portal, t: C.Teleop) -> None:
        self._p, self.t = portal, t

    def send(self, v: float, w: float = 0.0) -> None:
        self._p.call(self.t.send(v, w))

    @property
    def hold(self) -> str | None:
        return self.t.hold

    @property
    def done(self) -> bool:
        return self.t.done

    @property
    def sent(self) -> bool:
        return self.t.sent

    @property
    def cause(self) -> str | None:
        """The stop's cause as a sentence once the motion ended (None while it runs)."""
        from p3dx_rt.sdk.models import describe_stop

        return describe_stop(self.t.outcome, self.t.reason) if self.t.outcome is not None else None


async def _make(fn: Callable[[], T]) -> T:
    """`fn()` on the portal's loop (a Subscription must be made on the loop it belongs to)."""
    return fn()


class SyncRobot:
    """Blocking view of a `Robot` (same methods, same exceptions). A context manager; or call
    `close()` yourself (a notebook: `robot = connect_sync(...)` ... `robot.close()`)."""

    def __init__(self, portal: _Portal, robot: C.Robot, acm: Any = None) -> None:
        self._p, self.robot, self._acm = portal, robot, acm
        self.robot_id, self.owner = robot.robot_id, robot.owner

    def close(self, *exc: Any) -> None:
        """Stop what this client started, close the session and the portal (idempotent)."""
        acm, self._acm = self._acm, None
        if acm is None:
            return
        try:
            self._p.call(acm.__aexit__(*(exc or (None, None, None))), timeout=30)
        finally:
            self._p.close()

    def __enter__(self) -> SyncRobot:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close(*exc)

    @property
    def state(self) -> str | None:
        return self.robot.state

    @property
    def lost(self) -> str | None:
        """Why the service is gone (None while it is there)."""
        return self.robot.lost

    @property
    def remote(self) -> RemoteRobot:
        """The underlying `RemoteRobot` (its Zenoh session: recording, fleet queries)."""
        return self.robot.remote

    @property
    def latest_telemetry(self) -> S.Telemetry | None:
        return self.robot.latest_telemetry

    def status(self) -> S.Status:
        return self._p.call(self.robot.status())

    def status_dict(self) -> dict[str, Any]:
        return self._p.call(self.robot.status_dict())

    def arm(self) -> S.CommandResult:
        return self._p.call(self.robot.arm())

    def disarm(self) -> S.CommandResult:
        return self._p.call(self.robot.disarm())

    def stop(self) -> S.CommandResult:
        return self._p.call(self.robot.stop())

    def reset(self) -> S.CommandResult:
        return self._p.call(self.robot.reset())

    def odometry_reset(self) -> S.CommandResult:
        return self._p.call(self.robot.odometry_reset())

    def estop(self, source: str | None = None, *, confirm: bool = True) -> str | None:
        return self._p.call(self.robot.estop(source, confirm=confirm))

    def start(
        self, spec: Any, duration: float | None = None, *, arm: bool = True, heartbeat_s: float | None = None
    ) -> SyncRun:
        return SyncRun(self._p, self._p.call(self.robot.start(spec, duration, arm=arm, heartbeat_s=heartbeat_s)))

    @contextlib.contextmanager
    def teleop(self, *, arm: bool = True) -> Iterator[SyncTeleop]:
        cm = self.robot.teleop(arm=arm)
        t = self._p.call(cm.__aenter__())
        try:
            yield SyncTeleop(self._p, t)
        finally:
            self._p.call(cm.__aexit__(None, None, None))

    def telemetry(self, queue_size: int = 256) -> _SyncIter[S.Telemetry]:
        return _SyncIter(self._p, self._p.call(_make(lambda: self.robot.telemetry(queue_size))))

    def odometry(self, queue_size: int = 256) -> _SyncIter[S.Odom]:
        return _SyncIter(self._p, self._p.call(_make(lambda: self.robot.odometry(queue_size))))

    def events(self, queue_size: int = 256) -> _SyncIter[S.Event]:
        return _SyncIter(self._p, self._p.call(_make(lambda: self.robot.events(queue_size))))

    def states(self, queue_size: int = 64) -> _SyncIter[S.StateChange]:
        return _SyncIter(self._p, self._p.call(_make(lambda: self.robot.states(queue_size))))


def connect_sync(
    robot: str = "p3dx",
    connect: str | list[str] | None = None,
    owner: str | None = None,
    *,
    zenoh_config: str | None = None,
    timeout: float = 3.0,
    stale_s: float = C.STALE_S,
    require_service: bool = True,
    streams: bool = True,
) -> SyncRobot:
    """`with connect_sync(robot="r1", connect="tcp/127.0.0.1:7447") as robot:` a `SyncRobot` (or
    `robot = connect_sync(...)` and `robot.close()` at the end). Same arguments as `connect`."""
    kw: dict[str, Any] = dict(
        robot=robot,
        connect=connect,
        owner=owner,
        zenoh_config=zenoh_config,
        timeout=timeout,
        stale_s=stale_s,
        require_service=require_service,
        streams=streams,
    )
    portal = _Portal()
    try:
        acm = portal.call(_make(lambda: C.connect(**kw)))
        return SyncRobot(portal, portal.call(acm.__aenter__()), acm)
    except BaseException:
        portal.close()
        raise
