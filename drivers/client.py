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

Size: one state machine over one transport - the handshake, CONFIG, the SIP intake and pose
rebasing, keep-alive, link loss and the odometry frame all read and write the same connection
state. The codec, the units, the SIP plausibility check (`p3dx_rt.arcos.plausibility`), the
transports and the errors are their own modules.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import enum
import functools
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from p3dx_rt.arcos import commands as C
from p3dx_rt.arcos.framing import Frame, StreamParser
from p3dx_rt.arcos.packets import (
    CONFIG_PAC,
    ENCODER_PAC,
    RESET_PACS,
    SIP_TYPES,
    SYNC2_REPLY,
    ConfigPacket,
    EncoderPacket,
    PacketError,
    Sip,
    decode_config,
    decode_encoder,
    decode_sip,
    decode_sync_reply,
)
from p3dx_rt.arcos.plausibility import MotionBounds, SipPlausibility, Verdict
from p3dx_rt.arcos.units import (
    Odometry,
    RobotUnits,
    sip_to_state,
    units_for_subclass,
)
from p3dx_rt.model import wrap_angle
from p3dx_rt.state import RobotState

from .errors import ArcosConnectionError, ArcosError, ArcosHandshakeError, ArcosProtocolError, ArcosTimeoutError
from .transports import STANDARD_BAUDS, Transport, open_transport

log = logging.getLogger("p3dx_rt.client")

DEFAULT_SIP_CYCLE_S = 0.1
INT16_MAX = 32767


class ClientState(enum.Enum):
    IDLE = "idle"
    CONNECTING = "connecting"
    CONNECTED = "connected"
    CLOSING = "closing"
    CLOSED = "closed"
    LOST = "lost"


@dataclass(frozen=True, slots=True)
class Identity:
    """What the robot said after SYNC2."""

    name: str
    robot_class: str
    subclass: str


@dataclass(slots=True)
class ClientStats:
    """Stream counters; `ArcosClient.stats()` adds the parser's and the transport's."""

    sips: int = 0
    sip_decode_errors: int = 0
    config_packets: int = 0
    encoder_packets: int = 0
    reset_packets: int = 0
    other_packets: int = 0
    pulses_sent: int = 0
    motion_refreshes: int = 0
    handshake_attempts: int = 0
    handshake_closes: int = 0
    handshake_s: float = 0.0
    connect_s: float = 0.0
    max_sip_gap_s: float = 0.0
    max_tx_gap_s: float = 0.0
    callback_errors: int = 0
    implausible_sips: int = 0
    implausible_faults: int = 0
    rx_floods: int = 0
    pose_rebases: int = 0
    baud_switch: str = "not tried"


@functools.lru_cache(maxsize=1024)
def _vel_rvel(v: int, w: int) -> bytes:
    """VEL + RVEL in one write (set points change slowly: most ticks repeat a recent pair)."""
    return C.vel(v) + C.rvel(w)


def _clamp16(v: float) -> int:
    if not math.isfinite(v):
        raise ValueError(f"command value must be finite, got {v!r}")
    return max(-INT16_MAX, min(INT16_MAX, round(v)))


class ArcosClient:
    """The driver the service uses. See the module docstring for the state machine."""

    def __init__(
        self,
        url: str,
        *,
        sip_timeout_cycles: int = 3,
        keepalive_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
        step_timeout_s: float = 1.0,
        max_attempts: int = 12,
        max_silent: int = 6,
        close_quiet_s: float = 0.25,
        config_timeout_s: float = 1.0,
        config_retry_s: float = 0.2,
        require_config: bool = False,
        hostbaud: int | None = None,
        baud_check_s: float = 1.0,
        disable_wait_s: float = 0.1,
        confirm_timeout_s: float = 1.0,
        timer_period_s: float | None = None,
        state_queue: int = 64,
        plausibility: bool = True,
        rebase_after: int = 3,
        baud_recovery: bool = True,
        implausible_limit: int = 5,
        connect_timeout_s: float | None = None,
        max_rx_bytes_s: int | None = 32768,
        transport_factory: Callable[..., Awaitable[Transport]] = open_transport,
    ) -> None:
        if sip_timeout_cycles < 1:
            raise ValueError(f"sip_timeout_cycles must be >= 1, got {sip_timeout_cycles}")
        for name, v in (
            ("keepalive_s", keepalive_s),
            ("step_timeout_s", step_timeout_s),
            ("config_timeout_s", config_timeout_s),
            ("config_retry_s", config_retry_s),
            ("baud_check_s", baud_check_s),
            ("confirm_timeout_s", confirm_timeout_s),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
        if connect_timeout_s is not None and not (math.isfinite(connect_timeout_s) and connect_timeout_s > 0):
            raise ValueError(f"connect_timeout_s must be a positive number of seconds, got {connect_timeout_s!r}")
        if max_rx_bytes_s is not None and max_rx_bytes_s < 1024:
            raise ValueError(f"max_rx_bytes_s must be >= 1024 (an ARCOS robot sends ~1-3 KB/s), got {max_rx_bytes_s}")
        if max_attempts < 1 or max_silent < 1 or implausible_limit < 1:
            raise ValueError("max_attempts, max_silent and implausible_limit must be >= 1")
        if hostbaud is not None and hostbaud not in STANDARD_BAUDS:
            raise ValueError(f"hostbaud must be one of {STANDARD_BAUDS}, got {hostbaud}")
        self.url = url
        self.sip_timeout_cycles = sip_timeout_cycles
        self.keepalive_s = keepalive_s
        self.clock = clock
        self.step_timeout_s = step_timeout_s
        self.max_attempts = max_attempts
        self.max_silent = max_silent
        self.close_quiet_s = close_quiet_s
        self.config_timeout_s = config_timeout_s
        self.config_retry_s = config_retry_s
        self.require_config = require_config
        self.hostbaud = hostbaud
        self.baud_check_s = baud_check_s
        self.disable_wait_s = disable_wait_s
        self.confirm_timeout_s = confirm_timeout_s
        self.keepalive_margin_s = min(0.05, keepalive_s / 10)
        self.timer_period_s = timer_period_s if timer_period_s is not None else keepalive_s
        self._factory = transport_factory
        self.plausibility = plausibility
        self.baud_recovery = baud_recovery
        self.rebase_after = max(1, rebase_after)
        self.implausible_limit = implausible_limit
        self.connect_timeout_s = connect_timeout_s
        self.max_rx_bytes_s = max_rx_bytes_s

        self.state = ClientState.IDLE
        self.transport: Transport | None = None
        self.identity: Identity | None = None
        self.units: RobotUnits | None = None
        self.config: ConfigPacket | None = None
        self.config_note = "not requested"
        self.latest: RobotState | None = None
        self.latest_sip: Sip | None = None  # raw wire fields of the last SIP (diagnostics)
        self.latest_encoder: EncoderPacket | None = None
        self.on_state: list[Callable[[RobotState], None]] = []
        self.on_link_lost: list[Callable[[ArcosConnectionError], None]] = []
        self.link_lost = asyncio.Event()
        self.lost_error: ArcosConnectionError | None = None
        self.handshake_log: list[str] = []
        self.stats_ = ClientStats()

        self._parser = StreamParser()
        self._odometry: Odometry | None = None
        self._seq = 0
        self._phase = "idle"  # idle | handshake | open
        self._hs_frames: asyncio.Queue[Frame] = asyncio.Queue()
        self._any_frame = asyncio.Event()
        self._config_event = asyncio.Event()
        self._state_event = asyncio.Event()
        self._queues: list[collections.deque[RobotState]] = []
        self._queue_len = state_queue
        self._timer_task: asyncio.Task[None] | None = None
        self._last_tx = -math.inf
        self._last_motion_tx = -math.inf
        self._last_sip_t = -math.inf
        self._motion: tuple[str, int, int] | None = None  # ("vel", v, w) or ("vel2", l, r)
        self._sip_times: collections.deque[float] = collections.deque(maxlen=51)
        self._start_baud: int | None = None
        self._plaus: SipPlausibility | None = None  # made with the units, at connect
        self._frame: tuple[float, float, float] | None = None  # pose continuity after a rebase
        self._rx_window = (-math.inf, 0)  # (window start, bytes in it)

    # ------------------------------------------------------------------------------------------
    # properties

    @property
    def connected(self) -> bool:
        return self.state is ClientState.CONNECTED

    @property
    def sip_cycle_s(self) -> float:
        """The robot's SIP cycle (CONFIG ``SipCycle``), 100 ms when unknown."""
        if self.config is not None and self.config.sip_cycle > 0:
            return self.config.sip_cycle / 1000
        return DEFAULT_SIP_CYCLE_S

    @property
    def sip_timeout_s(self) -> float:
        return self.sip_timeout_cycles * self.sip_cycle_s

    def stats(self) -> dict[str, Any]:
        """Counters, SIP rate over the last 50 SIPs, parser counters, transport bytes."""
        s = self.stats_
        out: dict[str, Any] = {k: getattr(s, k) for k in s.__slots__}
        out["sip_rate_hz"] = self.sip_rate_hz()
        out["parser"] = self._parser.stats.as_dict()
        tr = self.transport
        out["transport"] = (
            {"kind": tr.kind, "bytes_in": tr.bytes_in, "bytes_out": tr.bytes_out, "writes": tr.writes, "baud": tr.baud}
            if tr
            else None
        )
        out["state"] = self.state.value
        out["config"] = self.config_note
        return out

    def sip_rate_hz(self) -> float:
        ts = self._sip_times
        if len(ts) < 2 or ts[-1] <= ts[0]:
            return 0.0
        return (len(ts) - 1) / (ts[-1] - ts[0])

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

    def connect_diagnosis(self) -> str:
        """What the last connect attempt saw and what to check, for a connect that timed out."""
        tr = self.transport
        if tr is None:
            return "the port did not open in time"
        seen = "; ".join(self.handshake_log[-4:])
        spec = tr.spec.inner if tr.spec.inner is not None else tr.spec  # through a proxy: the real port
        got = f"{tr.bytes_in} bytes received, {self._parser.stats.frames} valid packets"
        if tr.kind == "serial":
            hint = (
                f"check that the robot is powered on, the serial cable is in its HOST port, the port "
                f"({spec.path}) is the right one and the baud rate ({tr.baud}) matches the robot's "
                f"(ARCOS default 9600)"
            )
            if tr.bytes_in and not self._parser.stats.frames:
                hint = "bytes arrive but none is an ARCOS packet: wrong baud rate or another device? " + hint
        elif tr.kind == "tcp":
            hint = (
                f"connected to {spec.host}:{spec.port} but no ARCOS answer: is MobileSim/AMRISim "
                f"(or the robot's serial-to-TCP bridge) running on that port, and is it a robot at all?"
            )
        else:
            hint = "the robot does not answer the ARCOS handshake"
        return f"{hint} ({got}{'; saw: ' + seen if seen else ''})"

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

    def _ident_tuple(self) -> tuple[str, str, str]:
        i = self.identity
        return (i.name, i.robot_class, i.subclass) if i else ("?", "?", "?")

    def _reset_for_connect(self) -> None:
        self.identity = self.units = self.config = None
        self.latest = None
        self.lost_error = None
        self.link_lost = asyncio.Event()
        self.handshake_log = []
        self.stats_ = ClientStats()
        self._parser = StreamParser()
        self._hs_frames = asyncio.Queue()
        self._seq = 0
        self._motion = None
        self._sip_times.clear()
        self._plaus = None
        self._frame = None
        self._rx_window = (-math.inf, 0)
        self.config_note = "not requested"

    async def _next_frame(self, timeout: float) -> Frame | None:
        try:
            async with asyncio.timeout(timeout):
                return await self._hs_frames.get()
        except TimeoutError:
            return None

    async def _drain_until_quiet(self, quiet_s: float, max_s: float) -> int:
        """Discard handshake input until nothing arrived for ``quiet_s`` (bounded by ``max_s``)."""
        n = 0
        deadline = time.monotonic() + max_s
        while time.monotonic() < deadline:
            f = await self._next_frame(min(quiet_s, max(0.0, deadline - time.monotonic())))
            if f is None:
                break
            n += 1
        return n

    async def _handshake(self) -> None:
        while not self._hs_frames.empty():  # flush what arrived before we spoke
            self._hs_frames.get_nowait()
        step = 0
        silent = 0
        seen = self.handshake_log
        attempts = 0
        while True:
            self._check_lost()
            if attempts >= self.max_attempts:
                raise ArcosHandshakeError(
                    f"{self.url}: no handshake after {attempts} SYNC packets; saw: " + "; ".join(seen[-8:])
                )
            attempts += 1
            self.stats_.handshake_attempts = attempts
            self._write(C.sync(step))
            fr = await self._next_frame(self.step_timeout_s)
            self._check_lost()
            if fr is None:
                silent += 1
                seen.append(f"no reply to SYNC{step} within {self.step_timeout_s:g} s")
                if silent >= self.max_silent:
                    raise ArcosHandshakeError(
                        f"{self.url}: robot silent: {silent} SYNC packets in a row got no "
                        f"reply: {self.connect_diagnosis()}"
                    )
                step = 0
                if (
                    silent == 2
                    and self.baud_recovery
                    and self.transport is not None
                    and self.transport.kind == "serial"
                ):
                    await self._close_at_every_baud()
                    seen.append("sent CLOSE 1 at every HOST baud rate (robot left at another speed?)")
                continue
            silent = 0
            if fr.type in SIP_TYPES:
                seen.append(
                    f"SIP (type {fr.type:#04x}) instead of the SYNC{step} echo: robot still open "
                    f"from an earlier session, sent CLOSE"
                )
                self.stats_.handshake_closes += 1
                self._write(C.close(1))
                await self._drain_until_quiet(self.close_quiet_s, 4 * self.close_quiet_s + 1.0)
                step = 0
                continue
            if step < 2:
                if fr.type == step and not fr.data:
                    step += 1
                    continue
                seen.append(
                    f"packet type {fr.type:#04x} with {len(fr.data)} data bytes instead of the SYNC{step} "
                    f"echo; restarting at SYNC0"
                )
                step = 0
                continue
            if fr.type == SYNC2_REPLY and fr.data:
                try:
                    reply = decode_sync_reply(fr)
                except PacketError as exc:
                    seen.append(f"unusable SYNC2 reply ({exc}); restarting")
                    step = 0
                    continue
                self.identity = Identity(reply.name, reply.robot_class, reply.subclass.lower())
                try:
                    self.units = units_for_subclass(self.identity.subclass)
                except ValueError as exc:
                    raise ArcosProtocolError(
                        f"{self.url}: robot {reply.name!r} reports subclass {reply.subclass!r}: {exc}"
                    ) from None
                self._odometry = Odometry(self.units)
                if self.plausibility:
                    self._plaus = SipPlausibility(
                        self.units,
                        cycle_s=self.sip_cycle_s,
                        rebase_after=self.rebase_after,
                        refuse_limit=self.implausible_limit,
                        bounds=MotionBounds.from_config(self.config),
                    )
                seen.append(f"SYNC2 reply: {reply.name}/{reply.robot_class}/{reply.subclass}")
                return
            seen.append(f"packet type {fr.type:#04x} instead of the SYNC2 reply; restarting at SYNC0")
            step = 0

    async def _close_at_every_baud(self) -> None:
        """A robot left open at a higher speed by a client that died hears nothing at ours: like ARIA,
        send CLOSE 1 at each HOST speed (ARCOS returns to its default speed on CLOSE), then go back."""
        tr = self.transport
        assert tr is not None
        start = tr.baud
        for baud in (9600, 38400, 115200, 19200, 57600):
            if tr.closed:
                return
            tr.set_baud(baud)
            self._write(C.close(1))
            await asyncio.sleep(0.03)  # let the 9 bytes leave at this speed
        if start is not None and not tr.closed:
            tr.set_baud(start)
        self._parser.reset()
        while not self._hs_frames.empty():
            self._hs_frames.get_nowait()

    async def _request_config(self) -> None:
        """CONFIG with a 1 s wait, re-requested every 200 ms; absence is tolerated and reported."""
        self._config_event.clear()
        start = time.monotonic()
        deadline = start + self.config_timeout_s
        while self.config is None:
            self._check_lost()
            now = time.monotonic()
            if now >= deadline:
                break
            self._write(C.config_request(1))
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(min(self.config_retry_s, deadline - now)):
                    await self._config_event.wait()
        if self.config is None:
            self.config_note = f"no CONFIG packet within {self.config_timeout_s:g} s (using defaults)"
            if self.require_config:
                raise ArcosTimeoutError(f"{self.url}: {self.config_note}")
            log.warning("%s: %s", self.url, self.config_note)
        else:
            self.config_note = f"CONFIG received after {time.monotonic() - start:.3f} s"

    async def _switch_baud(self, target: int) -> None:
        """HOSTBAUD switch-up; falls back if no packet arrives at the new speed within ``baud_check_s``."""
        tr = self.transport
        assert tr is not None
        old = tr.baud
        if old is None or old >= target:
            self.stats_.baud_switch = f"not needed (at {old})"
            return
        self._write(C.hostbaud(target))
        await asyncio.sleep(0.05)  # let HOSTBAUD leave the UART at the old speed
        tr.set_baud(target)
        self._parser.reset()
        self._any_frame.clear()
        self._write(C.pulse())
        try:
            async with asyncio.timeout(self.baud_check_s):
                await self._any_frame.wait()
            self.stats_.baud_switch = f"switched {old} -> {target}"
        except TimeoutError:
            tr.set_baud(old)
            self._parser.reset()
            self._write(C.pulse())
            self.stats_.baud_switch = f"fell back to {old}: nothing received at {target} within {self.baud_check_s:g} s"
            log.warning("%s: %s", self.url, self.stats_.baud_switch)

    # ------------------------------------------------------------------------------------------
    # receive path

    def _on_bytes(self, data: bytes) -> None:
        now = self.clock()
        if self.max_rx_bytes_s is not None and self._rx_flooded(len(data), now):
            return
        for fr in self._parser.feed(data, now):
            self._any_frame.set()
            if self._phase == "handshake":
                self._hs_frames.put_nowait(fr)
            elif self._phase == "open":
                self._dispatch(fr, now)

    def _rx_flooded(self, n: int, now: float) -> bool:
        """Bound the work a flood can cause: more bytes per second than a robot can send ends the link
        (one message) instead of costing a core for ever; the service then reconnects with backoff."""
        start, count = self._rx_window
        if now - start >= 1.0:
            start, count = now, 0
        count += n
        self._rx_window = (start, count)
        limit = self.max_rx_bytes_s
        assert limit is not None
        if count <= limit or self.state in (ClientState.LOST, ClientState.CLOSED):
            return count > limit
        ps = self._parser.stats
        self.stats_.rx_floods += 1
        self._lose(
            f"link flooded: {count} bytes within {now - start:.2f} s (limit {limit} B/s; an ARCOS robot "
            f"sends ~1-3 KB/s); {ps.junk_bytes} junk bytes, {ps.frames} valid packets so far: another "
            f"device or program writing to this port, a wrong baud rate, or line noise?"
        )
        return True

    def _dispatch(self, fr: Frame, now: float) -> None:
        t = fr.type
        if t in SIP_TYPES:
            try:
                sip = decode_sip(fr)
            except (PacketError, ValueError):
                self.stats_.sip_decode_errors += 1
                return
            assert self.units is not None and self._odometry is not None
            if self.stats_.sips:
                self.stats_.max_sip_gap_s = max(self.stats_.max_sip_gap_s, now - self._last_sip_t)
            self._last_sip_t = now  # the link is alive even if this SIP is refused below
            plaus = self._plaus
            if plaus is not None:
                verdict = plaus.check(sip, now)
                if verdict is not Verdict.ACCEPT:
                    st_ = self.stats_
                    st_.implausible_sips, st_.pose_rebases = plaus.refused, plaus.rebases
                    if verdict is Verdict.REBASE:
                        self._rebase(sip)
                    elif verdict is Verdict.FAULT:
                        st_.implausible_faults = plaus.faults
                        self._lose(plaus.fault_reason)
                        return
                    else:
                        if plaus.run == 1:
                            log.info("%s: implausible SIP refused: %s", self.url, plaus.first_refusal)
                        return
            self._seq += 1
            st = sip_to_state(sip, self.units, self._odometry, now, self._seq)
            if self._frame is not None:
                st = self._in_frame(st)
            self.stats_.sips += 1
            self._sip_times.append(now)
            self.latest = st
            self.latest_sip = sip
            for q in self._queues:
                q.append(st)
            self._state_event.set()
            for cb in list(self.on_state):
                try:
                    cb(st)
                except Exception:  # a listener must not take the link down
                    self.stats_.callback_errors += 1
                    log.exception("on_state callback failed")
        elif t == CONFIG_PAC:
            try:
                self.config = decode_config(fr)
                if self._plaus is not None:
                    self._plaus.bounds = MotionBounds.from_config(self.config)
                    self._plaus.cycle_s = self.sip_cycle_s
                self.stats_.config_packets += 1
                self._config_event.set()
            except (PacketError, ValueError):
                self.stats_.other_packets += 1
        elif t == ENCODER_PAC:
            with contextlib.suppress(PacketError, ValueError):
                self.latest_encoder = decode_encoder(fr)
                self.stats_.encoder_packets += 1
        elif t in RESET_PACS:
            self.stats_.reset_packets += 1
            self._lose(f"robot sent a controller-reset packet (type {t:#04x})")
        else:
            self.stats_.other_packets += 1

    def _rebase(self, sip: Sip) -> None:
        """The robot really is somewhere else now (a SETO, a simulator reset): continue the published
        pose from the last one by moving the odometry frame."""
        assert self._odometry is not None
        last = self.latest
        self._odometry.reset()
        raw = self._odometry.update(sip)
        self._odometry.reset()
        if last is not None:
            ox, oy, oth = last.x, last.y, last.theta
            dth = oth - raw[2]
            c, s_ = math.cos(dth), math.sin(dth)
            self._frame = (ox - (c * raw[0] - s_ * raw[1]), oy - (s_ * raw[0] + c * raw[1]), dth)
        log.warning("%s: robot pose jumped (SETO or reset?); odometry continued from the last pose", self.url)

    def _in_frame(self, st: RobotState) -> RobotState:
        fx, fy, fth = self._frame  # type: ignore[misc]
        c, s_ = math.cos(fth), math.sin(fth)
        return dataclasses.replace(
            st, x=fx + c * st.x - s_ * st.y, y=fy + s_ * st.x + c * st.y, theta=wrap_angle(st.theta + fth)
        )

    def _on_transport_lost(self, exc: Exception | None) -> None:
        if self.state in (ClientState.CLOSING, ClientState.CLOSED):
            return
        self._lose(f"transport closed ({exc or 'by the peer'})")

    def _lose(self, reason: str) -> None:
        if self.state in (ClientState.LOST, ClientState.CLOSED):
            return
        err = ArcosConnectionError(f"{self.url}: link lost: {reason}")
        log.warning("%s", err)
        self.lost_error = err
        self.state = ClientState.LOST
        self._phase = "idle"
        self.link_lost.set()
        self._state_event.set()
        self._config_event.set()
        self._any_frame.set()
        self._hs_frames.put_nowait(Frame(-1, b""))  # wake a waiting handshake step
        if self._timer_task is not None and self._timer_task is not asyncio.current_task():
            self._timer_task.cancel()
        if self.transport is not None:
            self.transport.close()
        for cb in list(self.on_link_lost):
            try:
                cb(err)
            except Exception:
                self.stats_.callback_errors += 1
                log.exception("on_link_lost callback failed")

    def _check_lost(self) -> None:
        if self.lost_error is not None:
            raise self.lost_error

    # ------------------------------------------------------------------------------------------
    # timers

    def check_timers(self, now: float | None = None) -> None:
        """Link-loss and keep-alive checks at ``now`` (the injected clock); called by the timer task."""
        if self.state is not ClientState.CONNECTED:
            return
        now = self.clock() if now is None else now
        if now - self._last_sip_t > self.sip_timeout_s:
            self._lose(
                f"no SIP for {now - self._last_sip_t:.3f} s ({self.sip_timeout_cycles} SIP cycles of "
                f"{self.sip_cycle_s * 1000:g} ms)"
            )
            return
        margin = self.keepalive_margin_s
        if self._motion is not None and now - self._last_motion_tx >= self.keepalive_s - margin:
            self._send_motion()
            self.stats_.motion_refreshes += 1
        elif now - self._last_tx >= self.keepalive_s - margin:
            self._write(C.pulse())
            self.stats_.pulses_sent += 1

    def next_timer_at(self) -> float:
        """The earliest instant (on ``clock``) at which `check_timers` would act: the SIP timeout
        or the next keep-alive (the motion refresh, or a PULSE on an otherwise silent link)."""
        last = self._last_motion_tx if self._motion is not None else self._last_tx
        return min(self._last_sip_t + self.sip_timeout_s, last + self.keepalive_s - self.keepalive_margin_s)

    async def _timer_loop(self) -> None:
        try:
            while self.state is ClientState.CONNECTED:
                delay = self.next_timer_at() - self.clock() + 0.0005
                await asyncio.sleep(min(self.timer_period_s, max(0.005, delay)))
                self.check_timers()
        except asyncio.CancelledError:
            pass
        except ArcosError as exc:  # a write failed: the link is gone
            self._lose(str(exc))

    # ------------------------------------------------------------------------------------------
    # send path

    def _write(self, data: bytes) -> None:
        tr = self.transport
        if tr is None or tr.closed:
            raise ArcosConnectionError(f"{self.url}: not connected")
        now = self.clock()
        if self.state is ClientState.CONNECTED and self._last_tx > -math.inf:
            self.stats_.max_tx_gap_s = max(self.stats_.max_tx_gap_s, now - self._last_tx)
        tr.write(data)
        self._last_tx = now

    def _require_open(self) -> None:
        if self.state is not ClientState.CONNECTED:
            if self.lost_error is not None:
                raise self.lost_error
            raise ArcosConnectionError(f"{self.url}: not connected (state {self.state.value})")

    def send(self, packet: bytes) -> None:
        """Write a ready-made packet (from `p3dx_rt.arcos.commands`) now."""
        self._require_open()
        self._write(packet)

    def _send_motion(self) -> None:
        m = self._motion
        if m is None:
            return
        if m[0] == "vel":
            self._write(_vel_rvel(m[1], m[2]))
        else:
            self._write(C.encode_two_bytes(C.Cmd.VEL2, m[1], m[2]))
        self._last_motion_tx = self._last_tx

    def set_velocity(self, v_mm_s: float, omega_deg_s: float) -> None:
        """VEL + RVEL now; re-sent by the keep-alive until changed (mm/s, deg/s, + = forward / CCW)."""
        self._require_open()
        self._motion = ("vel", _clamp16(v_mm_s), _clamp16(omega_deg_s))
        self._send_motion()

    def set_wheels(self, left_mm_s: float, right_mm_s: float) -> None:
        """VEL2 (20 mm/s steps, clamped to +-127 counts); re-sent by the keep-alive until changed."""
        self._require_open()
        if not (math.isfinite(left_mm_s) and math.isfinite(right_mm_s)):
            raise ValueError("wheel speeds must be finite")
        divisor = self.units.vel2_divisor if self.units else C.VEL2_DIVISOR
        left, right = C.vel2_counts(left_mm_s, right_mm_s, divisor)
        self._motion = ("vel2", left, right)
        self._send_motion()

    def stop(self) -> None:
        """Decelerated stop as ARIA does it: VEL 0 + RVEL 0 (kept refreshed)."""
        self.set_velocity(0, 0)

    def estop(self) -> None:
        """E_STOP on the wire before returning; the keep-alive then only refreshes zero velocity."""
        tr = self.transport
        if tr is None or tr.closed:
            raise self.lost_error or ArcosConnectionError(f"{self.url}: not connected")
        self._motion = ("vel", 0, 0) if self.state is ClientState.CONNECTED else None
        self._write(C.estop())
        self._last_motion_tx = self._last_tx

    def reset_odometry(self) -> tuple[float, float, float]:
        """Make the robot's present pose the origin of the published odometry; returns the pose it had.

        The firmware's counters are left alone (a SETO would look like a pose jump to the
        plausibility check, which would carry the old pose on); the published frame moves instead,
        so every later `RobotState` is relative to here. Call only with the robot at rest.
        """
        st = self.latest
        if st is None:
            raise ArcosError("no robot state yet: cannot reset the odometry")
        fx, fy, fth = self._frame if self._frame is not None else (0.0, 0.0, 0.0)
        # the raw (firmware-frame) pose of now, then the frame that maps it to (0, 0, 0)
        c, s_ = math.cos(fth), math.sin(fth)
        rx, ry = st.x - fx, st.y - fy
        raw_x, raw_y, raw_th = c * rx + s_ * ry, -s_ * rx + c * ry, wrap_angle(st.theta - fth)
        nth = -raw_th
        cn, sn = math.cos(nth), math.sin(nth)
        self._frame = (-(cn * raw_x - sn * raw_y), -(sn * raw_x + cn * raw_y), nth)
        self.latest = self._in_frame(dataclasses.replace(st, x=raw_x, y=raw_y, theta=raw_th))
        return (st.x, st.y, st.theta)

    def enable(self, on: bool) -> None:
        """ENABLE 1/0 now, without waiting for a SIP to show it (`enable_motors` waits)."""
        self._require_open()
        self._write(C.enable(1 if on else 0))

    async def enable_motors(self, on: bool = True) -> None:
        """ENABLE 1/0, then wait until a SIP shows the motor flag; `ArcosTimeoutError` if it never does."""
        self._require_open()
        self._write(C.enable(1 if on else 0))
        try:
            await self.wait_for(lambda s: s.motors_enabled == bool(on), self.confirm_timeout_s)
        except ArcosTimeoutError:
            raise ArcosTimeoutError(
                f"{self.url}: motors did not turn {'on' if on else 'off'} within "
                f"{self.confirm_timeout_s:g} s (e-stop button pressed?)"
            ) from None

    async def wait_for(self, predicate: Callable[[RobotState], bool], timeout: float) -> RobotState:
        """Wait for a state that satisfies ``predicate`` (the latest one counts)."""
        try:
            async with asyncio.timeout(timeout):
                while True:
                    self._check_lost()
                    st = self.latest
                    if st is not None and predicate(st):
                        return st
                    self._state_event.clear()
                    await self._state_event.wait()
        except TimeoutError:
            raise ArcosTimeoutError(f"{self.url}: condition not met within {timeout:g} s") from None

    async def states(self) -> AsyncIterator[RobotState]:
        """Every SIP as a `RobotState` (oldest dropped if the consumer lags behind by ``state_queue``).

        Ends after `disconnect()`; raises `ArcosConnectionError` when the link is lost.
        """
        q: collections.deque[RobotState] = collections.deque(maxlen=self._queue_len)
        self._queues.append(q)
        try:
            while True:
                while q:
                    yield q.popleft()
                if self.lost_error is not None:
                    raise self.lost_error
                if self.state not in (ClientState.CONNECTED, ClientState.CONNECTING):
                    return
                self._state_event.clear()
                await self._state_event.wait()
        finally:
            self._queues.remove(q)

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
