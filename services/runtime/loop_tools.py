"""Loop tools for the robot service: the controller worker thread, a precise timer, the inline step guard.

The normal control step runs inline on the loop thread, right inside the SIP callback, under a
`StepGuard`: a SIGALRM wall-clock budget that aborts a step which overruns, and an interrupt that
an e-stop from another thread (Zenoh) sends to abort a step in progress so that the E_STOP bytes do
not wait for it. After an overrun the service runs its steps on the `Worker` thread for a while
(where a hung step costs a miss per tick, never the loop). `run_loop` runs the service on the
configured event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Coroutine
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    import ctypes
    from types import FrameType


__all__ = [
    "Worker",
    "PreciseTimer",
    "StepGuard",
    "StepAborted",
    "TIMED_OUT",
    "loop_factory",
    "resolve_with",
    "run_loop",
]

R = TypeVar("R")

#: what a timer sets with `resolve_with` when it ran out before the real result came
TIMED_OUT = object()


def resolve_with(fut: asyncio.Future[R], value: R) -> None:
    """Set `fut`'s result unless it has one (a timer's callback racing the real result)."""
    if not fut.done():
        fut.set_result(value)


def loop_factory(kind: str) -> Callable[[], asyncio.AbstractEventLoop] | None:
    """The event loop constructor for ``loop.event_loop`` (None: asyncio's default).

    uvloop's loop is libuv in C: from epoll's return to the protocol's ``data_received`` it takes
    about half of what asyncio's selector loop takes (bench_hotpath's wake segment), on every SIP.
    Everything the service uses works on both: ``add_reader`` (the timerfd), signal handlers,
    ``call_soon_threadsafe`` from Zenoh's threads, and Python signal handlers between bytecodes
    (the step guard)."""
    if kind == "asyncio":
        return None
    try:
        import uvloop
    except ImportError:
        if kind == "uvloop":
            raise ValueError("loop.event_loop = uvloop, but uvloop is not installed (pip install uvloop)") from None
        return None
    factory: Callable[[], asyncio.AbstractEventLoop] = uvloop.new_event_loop
    return factory


def run_loop(main: Coroutine[Any, Any, R], kind: str = "auto") -> R:
    """Run ``main`` to completion on a new event loop of ``kind`` (see `loop_factory`)."""
    try:
        factory = loop_factory(kind)
    except ValueError:
        main.close()
        raise
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(main)


class Worker:
    """One daemon thread running the controller step; results come back as loop futures.

    A daemon thread (not a ThreadPoolExecutor) so that a controller stuck for ever cannot block
    process exit after SIGTERM.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self._q: queue.SimpleQueue[tuple[Callable[[], Any], asyncio.Future[Any]] | None] = queue.SimpleQueue()
        self.busy = False
        self._thread = threading.Thread(target=self._run, name="p3dx-controller", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            fn, fut = item
            try:
                res = fn()
            except BaseException as exc:  # noqa: BLE001 - forwarded to the loop
                self.loop.call_soon_threadsafe(self._done, fut, None, exc)
            else:
                self.loop.call_soon_threadsafe(self._done, fut, res, None)

    def _done(self, fut: asyncio.Future[Any], res: Any, exc: BaseException | None) -> None:
        self.busy = False
        if fut.done():
            return
        if exc is not None:
            fut.set_exception(exc)
        else:
            fut.set_result(res)

    def submit(self, fn: Callable[[], Any]) -> asyncio.Future[Any]:
        fut = self.loop.create_future()
        self.busy = True
        self._q.put((fn, fut))
        return fut

    def close(self) -> None:
        self._q.put(None)


class PreciseTimer:
    """Wake the loop at an absolute `time.monotonic()` instant through a Linux timerfd.

    asyncio's own timers go through the epoll timeout, which CPython rounds *up* to whole
    milliseconds, so `asyncio.sleep` wakes 0.5-1 ms late on average. A timerfd armed with an
    absolute CLOCK_MONOTONIC expiry makes the loop's epoll return exactly at the deadline: one
    wake-up of the loop thread, no helper thread (an earlier helper-thread version had a worse tail
    under CPU load: two wake-ups, and the GIL could be held by a preempted helper).
    `create()` returns None where timerfd is unavailable; the tick then uses `asyncio.sleep`.
    """

    CLOCK_MONOTONIC = 1
    TFD_NONBLOCK = 0o4000
    TFD_CLOEXEC = 0o2000000
    TFD_TIMER_ABSTIME = 1

    def __init__(self, loop: asyncio.AbstractEventLoop, libc: ctypes.CDLL, fd: int) -> None:
        import ctypes

        class _Timespec(ctypes.Structure):
            _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]

        class _Itimerspec(ctypes.Structure):
            _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]

        self.loop = loop
        self._libc = libc
        self._fd = fd
        self._ts, self._its = _Timespec, _Itimerspec
        self._byref = ctypes.byref
        self._fut: asyncio.Future[None] | None = None
        loop.add_reader(fd, self._ready)

    @classmethod
    def create(cls, loop: asyncio.AbstractEventLoop) -> PreciseTimer | None:
        try:
            import ctypes
            import ctypes.util

            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            fd = libc.timerfd_create(cls.CLOCK_MONOTONIC, cls.TFD_NONBLOCK | cls.TFD_CLOEXEC)
        except (OSError, AttributeError):
            return None
        if fd < 0:
            return None
        return cls(loop, libc, fd)

    def _ready(self) -> None:
        try:
            os.read(self._fd, 8)
        except (BlockingIOError, InterruptedError):
            return
        fut = self._fut
        if fut is not None and not fut.done():
            fut.set_result(None)

    async def sleep_until(self, when: float) -> None:
        sec = int(when)
        spec = self._its(self._ts(0, 0), self._ts(sec, int((when - sec) * 1e9)))
        fut = self.loop.create_future()
        self._fut = fut
        if self._libc.timerfd_settime(self._fd, self.TFD_TIMER_ABSTIME, self._byref(spec), None) != 0:
            self._fut = None
            await asyncio.sleep(max(0.0, when - time.monotonic()))
            return
        try:
            await fut
        finally:
            self._fut = None

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.loop.remove_reader(self._fd)
        with contextlib.suppress(OSError):
            os.close(self._fd)


class StepAborted(Exception):
    """An inline step was cut short: by its time budget (`overrun`) or for an e-stop (`estop`)."""

    def __init__(self, why: str) -> None:
        super().__init__(why)
        self.why = why


#: the e-stop interrupt: a signal nothing else here uses, ignored by default when not armed
INTERRUPT_SIGNAL = signal.SIGURG


class StepGuard:
    """Run a short step inline in the main thread with a wall-clock budget (SIGALRM, ITIMER_REAL).

    Python runs signal handlers in the main thread between bytecodes and interrupts blocking waits
    (sleep, lock acquire, I/O) for them, so a step that loops or waits too long is aborted with
    `StepAborted("overrun")`. `interrupt()` (any thread) aborts a running step the same way with
    `StepAborted("estop")`. A timer already armed by someone else (pytest-timeout) is kept: its
    remaining time is re-armed after each step, and an alarm outside a step goes to its handler.
    A step stuck in C code that holds the GIL cannot be aborted; the worker cannot help there either.
    """

    def __init__(self) -> None:
        self.active = False
        self._why = "overrun"
        self._prev_alarm = signal.getsignal(signal.SIGALRM)
        self._prev_int = signal.getsignal(INTERRUPT_SIGNAL)
        signal.signal(signal.SIGALRM, self._on_signal)
        signal.signal(INTERRUPT_SIGNAL, self._on_signal)
        self._main = threading.main_thread().ident
        self.overruns = 0
        self.interrupts = 0

    _shared: StepGuard | None = None
    _users = 0

    @classmethod
    def create(cls) -> StepGuard | None:
        """The process's guard (signal handlers are process-wide: services in one process share it);
        None when this thread cannot own signal handlers (not the main thread). Pair with `close()`."""
        if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "setitimer"):
            return None
        if cls._shared is None:
            cls._shared = cls()
        cls._users += 1
        return cls._shared

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        if self.active:
            self.active = False
            raise StepAborted("estop" if signum == INTERRUPT_SIGNAL else "overrun")
        prev = self._prev_alarm if signum == signal.SIGALRM else self._prev_int
        if callable(prev):
            prev(signum, frame)

    def run(self, fn: Callable[[], R], budget_s: float) -> R:
        """`fn()` with at most `budget_s` of wall time; raises StepAborted when cut short."""
        t0 = time.monotonic()
        old, _ = signal.setitimer(signal.ITIMER_REAL, max(1e-4, budget_s))
        self.active = True
        try:
            return fn()
        except StepAborted as exc:
            if exc.why == "overrun":
                self.overruns += 1
            else:
                self.interrupts += 1
            raise
        finally:
            self.active = False
            if old > 0:
                signal.setitimer(signal.ITIMER_REAL, max(1e-4, old - (time.monotonic() - t0)))
            else:
                signal.setitimer(signal.ITIMER_REAL, 0)

    def interrupt(self) -> bool:
        """Abort the step in progress (thread-safe); False when no step is running."""
        if not self.active or self._main is None:
            return False
        with contextlib.suppress(OSError, ValueError):
            signal.pthread_kill(self._main, INTERRUPT_SIGNAL)
            return True
        return False

    def close(self) -> None:
        """Release one user; the last one restores the previous handlers."""
        cls = type(self)
        if cls._shared is self:
            cls._users -= 1
            if cls._users > 0:
                return
            cls._shared = None
            cls._users = 0
        self.active = False
        with contextlib.suppress(ValueError, TypeError, OSError):
            signal.signal(signal.SIGALRM, self._prev_alarm if self._prev_alarm is not None else signal.SIG_DFL)
            signal.signal(INTERRUPT_SIGNAL, self._prev_int if self._prev_int is not None else signal.SIG_DFL)


def tune_process(switch_interval_s: float = 0.0005) -> None:
    """Process-wide settings for the service process (called by `p3dx-rt run`, not by the class).

    A shorter GIL switch interval bounds how long the controller worker thread can
    wait for the interpreter while the loop thread is busy (default 5 ms -> 0.5 ms).
    """
    import sys

    sys.setswitchinterval(switch_interval_s)
