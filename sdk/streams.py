"""Typed, bounded async iterators of one key's messages (`Robot.telemetry()` and the others).

A Zenoh sample is decoded on its Zenoh thread and pushed here on the loop; the queue holds at most
`maxsize` messages, and when it is full the oldest is dropped and counted in `dropped` (a slow
consumer sees the newest state, never an unbounded backlog).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
from collections.abc import AsyncIterator
from typing import TYPE_CHECKING, Generic, TypeVar

from pydantic import BaseModel

from p3dx_rt.sdk.errors import RobotLost

if TYPE_CHECKING:
    from p3dx_rt.sdk.client import Robot
    from p3dx_rt.sdk.motion import Run

__all__ = ["Subscription"]

M = TypeVar("M", bound=BaseModel)


class Subscription(Generic[M], AsyncIterator[M]):
    """An async iterator of typed messages of one key, bounded (oldest dropped, counted in `dropped`).

    It ends (StopAsyncIteration) when closed or when the run it belongs to ends; it raises
    `RobotLost` when the service goes away."""

    def __init__(self, robot: Robot, kind: str, model: type[M], maxsize: int, until: Run | None = None) -> None:
        self._robot, self.kind, self._model = robot, kind, model
        self._q: collections.deque[M] = collections.deque(maxlen=maxsize)
        self._wake = asyncio.Event()
        self._closed = False
        self._until = until
        self.dropped = 0
        robot._subs[kind].append(self)

    def _push(self, msg: M) -> None:
        if len(self._q) == self._q.maxlen:
            self.dropped += 1
        self._q.append(msg)
        self._wake.set()

    def _poke(self) -> None:
        self._wake.set()

    def __aiter__(self) -> Subscription[M]:
        return self

    async def __anext__(self) -> M:
        while True:
            if self._q:
                return self._q.popleft()
            if self._closed or (self._until is not None and self._until.done):
                self.close()
                raise StopAsyncIteration
            if self._robot.lost is not None:
                raise RobotLost(self._robot.lost)
            self._wake.clear()
            await self._wake.wait()

    def close(self) -> None:
        self._closed = True
        with contextlib.suppress(ValueError):
            self._robot._subs[self.kind].remove(self)
        self._wake.set()

    async def __aenter__(self) -> Subscription[M]:
        return self

    async def __aexit__(self, *_: object) -> None:
        self.close()
