"""The link supervisor: connect with backoff, wait for the first SIP, attach/detach, link loss.

`LinkSupervisor` is its own object, built from a link factory, a set of callbacks and a clock
(with the timer source that goes with it), so reconnection is tested against a scripted link on
virtual time (tests/test_link_supervisor.py) without a whole service. It owns the reconnect state:
the phase, the backoff, the counters and the attached link. `RobotService` holds one and turns its
callbacks into safety transitions, wire writes and events.

Transient errors retry with exponential backoff; permanent ones (a bad URL, a missing device before
the first connection) end the supervisor: `connect_failed(why, None)` tells the service, which exits
non-zero with the message.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, TypeVar

from p3dx_rt.services.runtime.robot_link import RobotLink
from p3dx_rt.state import RobotState

if TYPE_CHECKING:
    from p3dx_rt.config import ReconnectConfig, ServiceConfig

__all__ = ["LinkCallbacks", "LinkPhase", "LinkSupervisor", "arcos_link_factory", "describe_error"]

log = logging.getLogger("p3dx_rt.service")
_T = TypeVar("_T")


class LinkPhase(enum.Enum):
    """Where the supervisor is; `STOPPED` and `FAILED` are final."""

    IDLE = "idle"  # built, `run()` not started
    CONNECTING = "connecting"  # `connect()` (open + handshake) in progress
    WAITING_SIP = "waiting_sip"  # handshake done, link attached, no state yet
    CONNECTED = "connected"  # the first state arrived: the robot is up
    BACKOFF = "backoff"  # waiting before the next attempt
    STOPPED = "stopped"  # `stop()` (shutdown): never connects again
    FAILED = "failed"  # a permanent error: never connects again


class _Handle(Protocol):
    def cancel(self) -> None: ...


#: `call_later(delay_s, fn)`: the timer source that goes with the clock (the loop's, or a virtual one)
CallLater = Callable[[float, Callable[[], None]], _Handle]


def _noop(*_args: object) -> None:
    return None


@dataclass(frozen=True, slots=True)
class LinkCallbacks:
    """What the supervisor tells its owner, all called on the loop (none may block).

    `attach` comes right after the handshake (before any state is routed to `state`); `detach`
    before a link is closed; `connected` once the first state arrived (`first` on the first
    connection of the run); `connect_failed(why, retry_in_s)` with `retry_in_s=None` for a
    permanent error; `lost(why)` when an attached link goes down.
    """

    state: Callable[[RobotState], None] = _noop
    attach: Callable[[RobotLink], None] = _noop
    detach: Callable[[], None] = _noop
    connecting: Callable[[], None] = _noop
    connected: Callable[[RobotLink, bool], None] = _noop
    connect_failed: Callable[[str, float | None], None] = _noop
    lost: Callable[[str], None] = _noop


class LinkSupervisor:
    """One robot connection kept up: connect, back off, reconnect, until `stop()` or a permanent error."""

    def __init__(
        self,
        factory: Callable[[], RobotLink],
        callbacks: LinkCallbacks,
        policy: ReconnectConfig,
        *,
        clock: Callable[[], float],
        call_later: CallLater | None = None,
    ) -> None:
        self._factory = factory
        self._cb = callbacks
        self.policy = policy
        self.clock = clock
        self._call_later = call_later
        self.phase = LinkPhase.IDLE
        self.backoff = policy.initial_s
        self.connects = 0
        self.connect_failures = 0
        self.link: RobotLink | None = None  # the attached link (WAITING_SIP, CONNECTED)
        self._stop: asyncio.Future[None] | None = None
        self._lost: asyncio.Future[None] | None = None
        self._first: asyncio.Future[None] | None = None
        self._running = False

    # ------------------------------------------------------------------ control
    def stop(self) -> None:
        """Stop reconnecting (shutdown); an attached link stays attached for the orderly disconnect."""
        if self.phase is not LinkPhase.FAILED:
            self.phase = LinkPhase.STOPPED
        if self._stop is not None and not self._stop.done():
            self._stop.set_result(None)

    def ended(self) -> bool:
        """Stopped or failed: it will not connect again."""
        return self.phase in (LinkPhase.STOPPED, LinkPhase.FAILED)

    async def run(self) -> None:
        """Keep the link up until `stop()` (returns) or a permanent error (returns, phase FAILED)."""
        if self._running:
            raise RuntimeError("LinkSupervisor.run() is already running: one supervisor keeps one link")
        self._running = True
        loop = asyncio.get_running_loop()
        if self._call_later is None:
            self._call_later = loop.call_later
        self._stop = loop.create_future()
        if self.ended():
            return
        while not self.ended():
            if not await self._session(loop):
                return
            if self.ended():
                return
            self.phase = LinkPhase.BACKOFF
            await self._wait(self.backoff)
            if self.ended():
                return
            self.backoff = min(self.policy.max_s, self.backoff * self.policy.factor)

    async def _session(self, loop: asyncio.AbstractEventLoop) -> bool:
        """One connection from attempt to loss; False when the supervisor must end."""
        pol = self.policy
        self.phase = LinkPhase.CONNECTING
        self._cb.connecting()
        link: RobotLink | None = None
        try:
            link = self._factory()
            # the driver's own connect timeout names what to check; this one is the backstop
            await self._within(link.connect(), pol.connect_timeout_s + 1.0, "connect")
            self._lost = loop.create_future()
            self._first = loop.create_future()
            self._attach(link)
            self.phase = LinkPhase.WAITING_SIP
            if link.latest is not None:
                self._cb.state(link.latest)  # a state that came with the handshake is this session's first
            else:
                await self._wait(pol.connect_timeout_s, self._first, self._lost)
            if self.ended():
                return False
            if self._lost.done():
                raise ConnectionError("link lost while waiting for the first SIP")
            if link.latest is None:
                raise TimeoutError("no SIP after connecting")
        except asyncio.CancelledError:
            if link is not None and self.link is not link:
                await _close(link)
            raise
        except _Stopped:
            if link is not None:
                await _close(link)
            return False
        except Exception as exc:  # noqa: BLE001 - any failure: back off and retry (unless permanent)
            self.connect_failures += 1
            why = describe_error(exc)
            self._detach()
            if is_permanent_error(exc, ever_connected=self.connects > 0):
                self.phase = LinkPhase.FAILED
                self._cb.connect_failed(why, None)
                return False
            if link is not None:
                await _close(link)
            if self.ended():
                return False
            self.phase = LinkPhase.BACKOFF
            self._cb.connect_failed(why, self.backoff)
            return True
        self.connects += 1
        self.backoff = pol.initial_s
        self.phase = LinkPhase.CONNECTED
        self._cb.connected(link, self.connects == 1)
        await self._wait(None, self._lost)
        if self.ended():
            return False
        self._detach()
        await _close(link)
        return True

    # ------------------------------------------------------------------ link callbacks
    def _attach(self, link: RobotLink) -> None:
        self.link = link
        self._cb.attach(link)
        link.on_state.append(self._cb.state)
        link.on_state.append(self._on_state)
        link.on_link_lost.append(self._on_lost)

    def _detach(self) -> None:
        link = self.link
        if link is None:
            return
        for lst, cb in ((link.on_state, self._cb.state), (link.on_state, self._on_state)):
            with contextlib.suppress(ValueError):
                lst.remove(cb)
        with contextlib.suppress(ValueError):
            link.on_link_lost.remove(self._on_lost)
        self.link = None
        self._cb.detach()

    def _on_state(self, _st: RobotState) -> None:
        fut = self._first
        if fut is not None and not fut.done():
            fut.set_result(None)

    def _on_lost(self, exc: BaseException | None = None) -> None:
        fut = self._lost
        if self.link is None or fut is None or fut.done():
            return
        fut.set_result(None)
        if not self.ended():
            self._cb.lost(describe_error(exc) if exc else "connection closed")

    # ------------------------------------------------------------------ timing on the given clock
    async def _wait(self, delay: float | None, *futs: asyncio.Future[None]) -> None:
        """Until `delay` passed (None: forever), one of `futs` resolved, or `stop()`."""
        loop = asyncio.get_running_loop()
        done: asyncio.Future[None] = loop.create_future()

        def wake(_f: object = None) -> None:
            if not done.done():
                done.set_result(None)

        watched = [f for f in (self._stop, *futs) if f is not None]
        if any(f.done() for f in watched):
            return
        for f in watched:
            f.add_done_callback(wake)
        handle = None
        if delay is not None:
            assert self._call_later is not None
            handle = self._call_later(max(0.0, delay), wake)
        try:
            await done
        finally:
            if handle is not None:
                handle.cancel()
            for f in watched:
                f.remove_done_callback(wake)

    async def _within(self, aw: Awaitable[_T], timeout: float, what: str) -> _T:
        """`aw`, cut off after `timeout` (TimeoutError) or by `stop()` (`_Stopped`)."""
        task = asyncio.ensure_future(aw)
        why: list[str] = []

        def cut(reason: str) -> None:
            if not task.done():
                why.append(reason)
                task.cancel()

        def on_stop(_f: object) -> None:
            cut("stop")

        assert self._call_later is not None
        handle = self._call_later(timeout, lambda: cut("timeout"))
        stop = self._stop
        if stop is not None:
            stop.add_done_callback(on_stop)
        try:
            return await task
        except asyncio.CancelledError:
            if why[:1] == ["timeout"]:
                raise TimeoutError(f"{what} did not finish within {timeout:g} s") from None
            if why[:1] == ["stop"]:
                raise _Stopped from None
            raise
        finally:
            handle.cancel()
            if stop is not None:
                stop.remove_done_callback(on_stop)


class _Stopped(Exception):
    """`stop()` cut a connection attempt short."""


async def _close(link: RobotLink) -> None:
    with contextlib.suppress(Exception):
        await asyncio.wait_for(link.disconnect(), timeout=0.2)


def arcos_link_factory(config: ServiceConfig, clock: Callable[[], float]) -> Callable[[], RobotLink]:
    """The production factory: an `ArcosClient` on the configured port with the service's timeouts."""

    def make() -> RobotLink:
        from p3dx_rt.drivers.client import ArcosClient

        to = config.timeouts
        # the driver's own link-loss timer is the slower backstop: stale state faults first
        cycles = max(3, math.ceil(to.link_lost_s / 0.1))
        return ArcosClient(
            config.port,
            keepalive_s=to.keepalive_s,
            clock=clock,
            sip_timeout_cycles=cycles,
            connect_timeout_s=config.reconnect.connect_timeout_s,
        )

    return make


_MISSING = (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)


def is_permanent_error(exc: BaseException, *, ever_connected: bool = False) -> bool:
    """Errors that retrying cannot fix: a bad URL or option; before the first connection also a
    missing device or no permission. After the robot was once connected, a vanished device is a
    re-plug in progress (udev names come and go with the adapter): that retries."""
    flag = getattr(exc, "permanent", None)  # an exception's own verdict (foreign type: probed)
    if isinstance(flag, bool):
        return flag
    from p3dx_rt.drivers.errors import is_permanent

    if is_permanent(exc):
        return not (ever_connected and _caused_by(exc, _MISSING))
    if type(exc) is ValueError:
        return True
    return not ever_connected and _caused_by(exc, _MISSING)


def _caused_by(exc: BaseException, kinds: tuple[type[BaseException], ...]) -> bool:
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, kinds):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def describe_error(exc: BaseException | None) -> str:
    """`Type: message` (or the type alone) for logs, events and the failure text."""
    if exc is None:
        return "closed"
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
