"""`BoundedLane`: a bounded queue of callables and the one thread that runs them in order.

Zenoh puts and ROS 2 publishes may block (a reliable put to a slow subscriber waits); the event
loop and the Zenoh callback threads must not. So they hand the work to a lane: `submit` only
appends to a bounded deque under a short lock and returns at once; when the lane is full the new
item is dropped and counted (a lane for messages that must not be lost submits them with
`droppable=False`, which only a stop refuses). One lane per class of traffic, so a slow consumer
delays its own lane and never another.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable

__all__ = ["BoundedLane"]


class BoundedLane:
    """At most `bound` pending callables, run in submission order on one daemon thread.

    Counters (read from any thread): `done`, `errors` (a callable raised: logged, the lane goes
    on), `dropped` (refused: full, or submitted after `stop`), `high_water` (the longest queue).
    """

    def __init__(self, name: str, bound: int, *, logger: logging.Logger | None = None) -> None:
        if bound < 1:
            raise ValueError(f"lane {name!r}: bound must be >= 1, got {bound}")
        self.name = name
        self.bound = bound
        self._log = logger or logging.getLogger("p3dx_rt.lanes")
        self._q: collections.deque[Callable[[], None]] = collections.deque()
        self._cv = threading.Condition()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.dropped = 0
        self.errors = 0
        self.done = 0
        self.high_water = 0

    def start(self) -> None:
        self._thread.start()

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def __len__(self) -> int:
        return len(self._q)

    def submit(self, fn: Callable[[], None], *, droppable: bool = True) -> bool:
        """Queue `fn`; False (counted in `dropped`) when the lane is full or stopping. Never blocks."""
        with self._cv:
            if self._stopping or (droppable and len(self._q) >= self.bound):
                self.dropped += 1
                return False
            self._q.append(fn)
            if len(self._q) > self.high_water:
                self.high_water = len(self._q)
            self._cv.notify()
        return True

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._q and not self._stopping:
                    self._cv.wait()
                if not self._q:
                    return
                fn = self._q.popleft()
            try:
                fn()
                self.done += 1
            except Exception:  # noqa: BLE001 - one bad item must not stop the lane
                self.errors += 1
                self._log.exception("lane %s: a queued call failed", self.name)

    def stop(self, timeout: float = 1.0) -> bool:
        """Refuse new work, run what is queued, end the thread; True when it ended within `timeout`."""
        with self._cv:
            self._stopping = True
            self._cv.notify()
        if self._thread.is_alive():
            self._thread.join(timeout)
        return not self._thread.is_alive()
