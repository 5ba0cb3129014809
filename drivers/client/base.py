"""The client's shared connection state: identity, counters, the writer and link loss.

`ArcosClient` is this state plus, one module each, the receive path (`receive`), the
commands and keep-alive timers (`commands`) and the handshake (`handshake`).
"""

from __future__ import annotations

import asyncio
import collections
import enum
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from p3dx_rt.arcos.framing import Frame, StreamParser
from p3dx_rt.arcos.packets import ConfigPacket, EncoderPacket, Sip
from p3dx_rt.arcos.plausibility import SipPlausibility
from p3dx_rt.arcos.units import Odometry, RobotUnits
from p3dx_rt.state import RobotState

from ..errors import ArcosConnectionError
from ..transports import STANDARD_BAUDS, Transport, open_transport

log = logging.getLogger("p3dx_rt.client")

DEFAULT_SIP_CYCLE_S = 0.1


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


class _ClientBase:
    """The connection state every part of `ArcosClient` reads and writes, its checks and link loss."""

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

    # ------------------------------------------------------------------------------------------
    # link loss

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
    # writes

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
