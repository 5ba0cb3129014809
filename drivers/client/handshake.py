"""Connect sequence: SYNC0/1/2 (with CLOSE recovery of a robot left open, at any baud), CONFIG,
the HOSTBAUD switch-up, and the diagnosis of a connect that timed out.
"""

from __future__ import annotations

import asyncio
import contextlib
import time

from p3dx_rt.arcos import commands as C
from p3dx_rt.arcos.framing import Frame
from p3dx_rt.arcos.packets import SIP_TYPES, SYNC2_REPLY, PacketError, decode_sync_reply
from p3dx_rt.arcos.plausibility import MotionBounds, SipPlausibility
from p3dx_rt.arcos.units import Odometry, units_for_subclass

from ..errors import ArcosHandshakeError, ArcosProtocolError, ArcosTimeoutError
from .base import Identity, log
from .commands import _Commander


class _Handshaker(_Commander):
    """SYNC0/1/2, CONFIG, the HOSTBAUD switch and what a failed connect saw."""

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
