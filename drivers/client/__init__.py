"""Async ARCOS client: handshake, OPEN/CONFIG, keep-alive, the SIP stream as `RobotState`, link loss.

One `ArcosClient` owns one transport. Everything runs on the event loop: received bytes are parsed in
the transport callback, so `latest` is updated in the same loop iteration the SIP bytes arrive in.
Writes go to the transport synchronously (`estop()` does not await anything).

State machine::

    IDLE --connect()--> CONNECTING --SYNC0/1/2, OPEN, CONFIG--> CONNECTED --disconnect()--> CLOSED
                             |                                      |
                             +-- ArcosHandshakeError --> CLOSED      +-- no SIP for N cycles / transport
                                                                         lost / reset packet --> LOST

Time: ``clock`` (default `time.monotonic`) stamps states and drives the keep-alive and link-loss
timers through `check_timers(now)`. A background task calls it when `next_timer_at` says something
falls due (a keep-alive, a SIP overdue), at most ``timer_period_s`` apart, instead of polling: while
the service commands motion every tick it wakes about twice a second, not twenty times. Tests call
`check_timers` directly with an injected clock instead of sleeping. Handshake steps wait on the loop with
the configured timeouts.

One state machine over one transport, in parts that share its connection state: ``base`` (the
state, counters, writer, link loss), ``receive`` (SIP intake, odometry frame), ``commands`` (motion,
E_STOP, keep-alive and link-loss timers, waits), ``handshake`` (SYNC, CONFIG, HOSTBAUD); this module
joins them with connect and disconnect. The codec, the units, the SIP plausibility check
(`p3dx_rt.arcos.plausibility`), the transports and the errors are their own modules.
"""

from __future__ import annotations

import asyncio
import contextlib
import time

from p3dx_rt.arcos import commands as C

from ..errors import ArcosConnectionError, ArcosError, ArcosHandshakeError, ArcosProtocolError, ArcosTimeoutError
from .base import ClientState, ClientStats, Identity, log
from .handshake import _Handshaker


class ArcosClient(_Handshaker):
    """The driver the service uses. See the module docstring for the state machine."""

    # ------------------------------------------------------------------------------------------
    # connect

    async def connect(self) -> ArcosClient:
        """Open the transport and run the handshake; raises a typed `ArcosError` on failure.

        With ``connect_timeout_s`` the whole connect is bounded and a robot that never answers gives an
        `ArcosTimeoutError` naming what to check (`connect_diagnosis`), not a bare timeout.
        """
        if self.state not in (ClientState.IDLE, ClientState.CLOSED, ClientState.LOST):
            raise ArcosError(f"connect() in state {self.state.value}")
        if self.connect_timeout_s is None:
            return await self._connect()
        try:
            async with asyncio.timeout(self.connect_timeout_s) as cm:
                return await self._connect()
        except TimeoutError:
            if not cm.expired():
                raise
            raise ArcosTimeoutError(
                f"{self.url}: no connection within {self.connect_timeout_s:g} s: {self.connect_diagnosis()}"
            ) from None

    async def _connect(self) -> ArcosClient:
        self._reset_for_connect()
        t0 = time.monotonic()
        self.state = ClientState.CONNECTING
        try:
            self.transport = await self._factory(self.url, on_bytes=self._on_bytes, on_lost=self._on_transport_lost)
        except BaseException:
            self.state = ClientState.CLOSED
            raise
        self._start_baud = self.transport.baud
        try:
            self._phase = "handshake"
            await self._handshake()
            hs = time.monotonic()
            self.stats_.handshake_s = hs - t0
            self._phase = "open"
            now = self.clock()
            self._last_sip_t = now  # the link-loss timer starts at OPEN
            self._write(C.open_(1))
            await self._request_config()
            if self.hostbaud is not None and self.transport.kind == "serial":
                await self._switch_baud(self.hostbaud)
            self._check_lost()
            self.state = ClientState.CONNECTED
            self._last_sip_t = max(self._last_sip_t, self.clock() - self.sip_cycle_s)
            self.stats_.connect_s = time.monotonic() - t0
            self._timer_task = asyncio.get_running_loop().create_task(self._timer_loop(), name="arcos-timers")
            log.info("connected to %s (%s/%s/%s), %s", self.url, *self._ident_tuple(), self.config_note)
            return self
        except BaseException:
            self.state = ClientState.CLOSED
            self._phase = "idle"
            if self.transport is not None:
                self.transport.close()
            raise

    # ------------------------------------------------------------------------------------------
    # disconnect

    async def disconnect(self) -> None:
        """VEL 0, RVEL 0, ENABLE 0, (wait) CLOSE, close the transport. Safe to call in any state."""
        tr = self.transport
        if self._timer_task is not None:
            self._timer_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._timer_task
            self._timer_task = None
        if self.state is ClientState.CONNECTED and tr is not None and not tr.closed:
            self.state = ClientState.CLOSING
            try:
                self._motion = None
                self._write(C.vel(0) + C.rvel(0) + C.enable(0))
                await asyncio.sleep(self.disable_wait_s)
                self._write(C.close(1))
                if self._start_baud is not None and tr.baud != self._start_baud:
                    await asyncio.sleep(0.05)
                    tr.set_baud(self._start_baud)
            except ArcosError as exc:
                log.warning("%s: disconnect: %s", self.url, exc)
        if self.state is not ClientState.LOST:
            self.state = ClientState.CLOSING
        if tr is not None:
            tr.close()
        if self.state is not ClientState.LOST:
            self.state = ClientState.CLOSED
        self._phase = "idle"
        self._state_event.set()

    async def __aenter__(self) -> ArcosClient:
        return await self.connect()

    async def __aexit__(self, *exc: object) -> None:
        await self.disconnect()


__all__ = [
    "ArcosClient",
    "ClientState",
    "ClientStats",
    "Identity",
    "ArcosError",
    "ArcosConnectionError",
    "ArcosHandshakeError",
    "ArcosTimeoutError",
    "ArcosProtocolError",
]
