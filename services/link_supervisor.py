"""The link supervisor: connect with backoff, wait for the first SIP, attach/detach, link loss.

Transient errors retry with exponential backoff; permanent ones (a bad URL, a missing device before
the first connection) end the service with a clear message and a non-zero exit (`fail`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math

from p3dx_rt.safety import ServiceState
from p3dx_rt.services.robot_link import RobotLink
from p3dx_rt.services.service_core import ServiceCore
from p3dx_rt.state import RobotState

log = logging.getLogger("p3dx_rt.service")
S = ServiceState


class LinkSupervisor(ServiceCore):
    """Mixin of `RobotService`: the connection task and the client's callbacks."""

    # ================================================================= connection
    def _make_client(self) -> RobotLink:
        if self._client_factory is not None:
            return self._client_factory(self.config.port, clock=self.clock)
        from p3dx_rt.drivers.client import ArcosClient

        to = self.config.timeouts
        # the driver's own link-loss timer is the slower backstop: stale state faults first
        cycles = max(3, math.ceil(to.link_lost_s / 0.1))
        return ArcosClient(
            self.config.port,
            keepalive_s=to.keepalive_s,
            clock=self.clock,
            sip_timeout_cycles=cycles,
            connect_timeout_s=self.config.reconnect.connect_timeout_s,
        )

    async def _connection_task(self) -> None:
        rc = self.config.reconnect
        backoff = rc.initial_s
        while not self._shutdown.is_set():
            self.safety.on_connecting()
            client = None
            try:
                client = self._make_client()
                # the driver's own connect timeout names what to check; this one is the backstop
                await asyncio.wait_for(client.connect(), timeout=rc.connect_timeout_s + 1.0)
                self._link_changed.clear()
                self._attach(client)
                first = await self._wait_first_state(client, rc.connect_timeout_s)
                if self._link_changed.is_set():
                    raise ConnectionError("link lost while waiting for the first SIP")
                if first is None:
                    raise TimeoutError("no SIP after connecting")
            except asyncio.CancelledError:
                if client is not None and self.client is not client:
                    with contextlib.suppress(Exception):
                        await asyncio.wait_for(client.disconnect(), timeout=0.2)
                raise
            except Exception as exc:  # noqa: BLE001 - any failure: back off and retry (unless permanent)
                self.connect_failures += 1
                if _is_permanent(exc, ever_connected=self.connects > 0):
                    self._detach()
                    self.safety.on_connect_failed(_describe(exc))
                    self.fail(f"cannot connect to {self.config.port}: {_describe(exc)} (permanent; not retrying)")
                    return
                self._detach()
                if client is not None:
                    with contextlib.suppress(Exception):
                        await asyncio.wait_for(client.disconnect(), timeout=0.2)
                self.safety.on_connect_failed(_describe(exc))
                self._event("connect_failed", {"error": _describe(exc), "retry_in_s": backoff})
                log.warning("connect to %s failed: %s (retry in %.2f s)", self.config.port, _describe(exc), backoff)
                await self._sleep_or_shutdown(backoff)
                backoff = min(rc.max_s, backoff * rc.factor)
                continue
            self.connects += 1
            backoff = rc.initial_s
            self.safety.on_connected()
            self._write_zero()
            self._send_enable(False)
            self._send_odometry(client)
            if self.safety.estop_latched:
                self._write_estop()
            if not self._ready_notified:
                self._ready_notified = True
                self.notifier.ready(self.state.value)
            log.info("connected to %s (%s)", self.config.port, client.identity)
            # wait for link loss (or shutdown)
            lost = asyncio.ensure_future(self._link_changed.wait())
            stop = asyncio.ensure_future(self._shutdown.wait())
            try:
                await asyncio.wait({lost, stop}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                lost.cancel()
                stop.cancel()
            if self._shutdown.is_set():
                return
            self._detach()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(client.disconnect(), timeout=0.2)
            await self._sleep_or_shutdown(backoff)
            backoff = min(rc.max_s, backoff * rc.factor)

    def _send_odometry(self, client: RobotLink) -> None:
        """The config's [odometry] constants as the robot's working values (lost at its power-off)."""
        packets = self.config.odometry.packets()
        send = getattr(client, "send", None)
        if not packets or send is None:
            return
        for packet in packets:
            send(packet)
        log.info("odometry constants sent: %s", ", ".join(f"{n} {v}" for n, v in self.config.odometry.constants()))

    async def _sleep_or_shutdown(self, delay: float) -> None:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._shutdown.wait(), timeout=delay)

    async def _wait_first_state(self, client: RobotLink, timeout: float) -> RobotState | None:
        deadline = self.clock() + timeout
        while self.clock() < deadline and not self._link_changed.is_set():
            st = client.latest
            if st is not None:
                if self.latest is None or self.latest is not st:
                    self._on_sip(st)
                return st
            await asyncio.sleep(0.01)
        return None

    def _attach(self, client: RobotLink) -> None:
        self.client = client
        self.latest = None
        self.collision.forget()  # a new session restarts odometry: old readings cannot be aged
        self._last_used_seq = None
        client.on_state.append(self._on_sip)
        client.on_link_lost.append(self._on_link_lost)

    def _detach(self) -> None:
        client = self.client
        if client is not None:
            if self._on_sip in client.on_state:
                client.on_state.remove(self._on_sip)
            if self._on_link_lost in client.on_link_lost:
                client.on_link_lost.remove(self._on_link_lost)
        self.client = None
        self.latest = None

    def _on_link_lost(self, exc: BaseException | None = None) -> None:
        if self._shutdown.is_set() or self.client is None:
            return
        self.safety.on_link_lost(_describe(exc) if exc else "connection closed")
        self.latest = None
        self._link_changed.set()
        waiter = self._sip_waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)


_MISSING = (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)


def _is_permanent(exc: BaseException, *, ever_connected: bool = False) -> bool:
    """Errors that retrying cannot fix: a bad URL or option; before the first connection also a
    missing device or no permission. After the robot was once connected, a vanished device is a
    re-plug in progress (udev names come and go with the adapter): that retries."""
    flag = getattr(exc, "permanent", None)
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


def _describe(exc: BaseException | None) -> str:
    if exc is None:
        return "closed"
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
