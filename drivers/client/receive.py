"""Receive path: bytes -> frames -> `RobotState`, in the transport callback; the odometry frame
(pose rebasing after a jump, `reset_odometry`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math

from p3dx_rt.arcos.framing import Frame
from p3dx_rt.arcos.packets import (
    CONFIG_PAC,
    ENCODER_PAC,
    RESET_PACS,
    SIP_TYPES,
    PacketError,
    Sip,
    decode_config,
    decode_encoder,
    decode_sip,
)
from p3dx_rt.arcos.plausibility import MotionBounds, Verdict
from p3dx_rt.arcos.units import sip_to_state
from p3dx_rt.model import wrap_angle
from p3dx_rt.state import RobotState

from ..errors import ArcosError
from .base import ClientState, _ClientBase, log


class _Receiver(_ClientBase):
    """The SIP intake (flood bound, plausibility, the published odometry frame)."""

    def _on_bytes(self, data: bytes) -> None:
        now = self.clock()
        limit = self.max_rx_bytes_s
        if limit is not None:
            # `_rx_flooded`'s counting, written out; it is called only when the bound is passed
            start, count = self._rx_window
            n = len(data)
            if now - start >= 1.0:
                start, count = now, 0
            if count + n <= limit:
                self._rx_window = (start, count + n)
            elif self._rx_flooded(n, now):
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
