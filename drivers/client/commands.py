"""Send path and timers: motion commands (re-sent by the keep-alive until changed), E_STOP, motor
enable, the link-loss and keep-alive checks, and waiting on states.
"""

from __future__ import annotations

import asyncio
import collections
import functools
import math
from collections.abc import AsyncIterator, Callable

from p3dx_rt.arcos import commands as C
from p3dx_rt.state import RobotState

from ..errors import ArcosConnectionError, ArcosError, ArcosTimeoutError
from .base import ClientState
from .receive import _Receiver

INT16_MAX = 32767


@functools.lru_cache(maxsize=1024)
def _vel_rvel(v: int, w: int) -> bytes:
    """VEL + RVEL in one write (set points change slowly: most ticks repeat a recent pair)."""
    return C.vel_rvel(v, w)


def _clamp16(v: float) -> int:
    if not math.isfinite(v):
        raise ValueError(f"command value must be finite, got {v!r}")
    return max(-INT16_MAX, min(INT16_MAX, round(v)))


class _Commander(_Receiver):
    """Commands, their keep-alive and the state waits."""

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
        """VEL + RVEL now; re-sent by the keep-alive until changed (mm/s, deg/s, + = forward / CCW).

        Once per tick: the integers the service quantised pass without `_clamp16`'s call, and
        `_require_open` and `_send_motion` are written out (their effect unchanged)."""
        if self.state is not ClientState.CONNECTED:
            self._require_open()
        v: int | float = v_mm_s  # an int for the service's quantised command
        w: int | float = omega_deg_s
        if not (v.__class__ is int and -INT16_MAX <= v <= INT16_MAX):
            v = _clamp16(v)
        if not (w.__class__ is int and -INT16_MAX <= w <= INT16_MAX):
            w = _clamp16(w)
        self._motion = ("vel", v, w)
        self._write(_vel_rvel(v, w))
        self._last_motion_tx = self._last_tx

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
