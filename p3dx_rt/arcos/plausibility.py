"""SIP plausibility: refuse a SIP the robot cannot have sent, follow a real pose jump.

A corrupted SIP can pass the 16-bit checksum (two compensating byte errors), and a forged one
passes it by construction. Within one SIP cycle a P3-DX can neither move further than its speed
plus what its acceleration adds, nor exceed its top speed; a SIP that says otherwise is refused
before its pose reaches the controller. A run of mutually consistent SIPs away from the last
accepted one is a real jump (a SETO, a simulator pose reset): the caller rebases its odometry.

Pure: the caller passes the decoded `Sip`, its arrival time and the robot's units; the verdict
says what to do with it. The driver (`ArcosClient`) owns the odometry frame the rebase moves.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from p3dx_rt.arcos.packets import ConfigPacket, Sip
from p3dx_rt.arcos.units import POS_MODULUS, WRAP_THRESHOLD, RobotUnits

__all__ = ["MotionBounds", "SipPlausibility", "Verdict"]

_DEG = 180.0 / math.pi
_TWO_PI = 2.0 * math.pi


class Verdict(enum.Enum):
    """What to do with one SIP."""

    ACCEPT = "accept"
    REFUSE = "refuse"  # drop it; the link stays up
    REBASE = "rebase"  # accept it and continue the published pose from the last one
    FAULT = "fault"  # too many refused in a row: resynchronise the link (`fault_reason`)


@dataclass(frozen=True, slots=True)
class MotionBounds:
    """What a P3-DX can report: speeds (mm/s, deg/s) and accelerations (mm/s^2, deg/s^2)."""

    v: float
    w: float
    a: float
    aw: float

    @classmethod
    def from_config(cls, cfg: ConfigPacket | None) -> MotionBounds:
        """CONFIG Tops, capped at the P3-DX's absolute limits (AMRISim reports 9999 for the Tops),
        with a 1.5x margin."""

        def top(value: int | None, cap: float) -> float:
            return 1.5 * (min(value, cap) if value else cap)

        return cls(
            v=top(cfg.trans_vel_top if cfg else None, 2200),
            w=top(cfg.rot_vel_top if cfg else None, 500),
            a=top(cfg.trans_accel_top if cfg else None, 2000),
            aw=top(cfg.rot_accel_top if cfg else None, 500),
        )


#: a SIP reduced to what the check compares: x15, y15, heading units, time, fastest wheel mm/s, |turn| deg/s
_Ref = tuple[int, int, int, float, float, float]


class SipPlausibility:
    """The check for one link. ``cycle_s`` is the SIP period: bunched arrivals don't shrink it."""

    def __init__(
        self,
        units: RobotUnits,
        *,
        cycle_s: float,
        rebase_after: int = 3,
        refuse_limit: int = 5,
        bounds: MotionBounds | None = None,
    ) -> None:
        if refuse_limit < 1:
            raise ValueError(f"refuse_limit must be >= 1, got {refuse_limit}")
        self.units = units
        self.cycle_s = cycle_s
        self.rebase_after = max(1, rebase_after)
        self.refuse_limit = refuse_limit
        self.bounds = bounds or MotionBounds.from_config(None)
        self.refused = 0  # implausible SIPs, net of those a rebase accepted after all
        self.rebases = 0
        self.faults = 0
        self.fault_reason = ""
        self._ref: _Ref | None = None
        self._suspects: list[_Ref] = []
        self._run = 0  # refused in a row
        self._first = ""  # why the first of them was refused

    def forget(self) -> None:
        """Forget the last accepted SIP (a new session): the next one is judged on its own."""
        self._ref = None
        self._suspects.clear()
        self._run = 0

    def _reduce(self, sip: Sip, now: float) -> _Ref:
        u = self.units
        lv, rv = sip.l_vel, sip.r_vel
        wheels = max(abs(lv), abs(rv))
        if sip.rotvel is not None:
            w = abs(sip.rotvel * u.rotvel_conv)
        else:
            w = abs((rv - lv) * u.vel_conv / 2.0 * u.diff_conv * _DEG)
        return (sip.xpos & 0x7FFF, sip.ypos & 0x7FFF, sip.thpos, now, wheels * u.vel_conv, w)

    def _absurd(self, r: _Ref, sip: Sip) -> str | None:
        b = self.bounds
        if r[4] > b.v:
            u = self.units
            name, raw = ("left wheel", sip.l_vel) if abs(sip.l_vel) * u.vel_conv > b.v else ("right wheel", sip.r_vel)
            return f"{name} speed {raw * u.vel_conv:.0f} mm/s (raw {raw}) beyond the {b.v:.0f} mm/s limit"
        if r[5] > b.w:
            return f"turn rate {r[5]:.0f} deg/s beyond the {b.w:.0f} deg/s limit"
        return None

    def _consistent(self, r: _Ref, ref: _Ref) -> bool:
        """Could the robot have gone from ``ref`` to ``r``?"""
        u, b = self.units, self.bounds
        dt = r[3] - ref[3]
        if dt < self.cycle_s:
            dt = self.cycle_s
        # `unwrap_delta15` twice and `wrap_angle`, written out (the same operations; both are 15-bit)
        dx = r[0] - ref[0]
        dx = dx - POS_MODULUS if dx > WRAP_THRESHOLD else (dx + POS_MODULUS if dx < -WRAP_THRESHOLD else dx)
        dy = r[1] - ref[1]
        dy = dy - POS_MODULUS if dy > WRAP_THRESHOLD else (dy + POS_MODULUS if dy < -WRAP_THRESHOLD else dy)
        dist_mm = math.hypot(dx, dy) * u.dist_conv
        a = math.fmod((r[2] - ref[2]) * u.angle_conv + math.pi, _TWO_PI)
        dth = abs((a + _TWO_PI if a <= 0.0 else a) - math.pi) * _DEG
        v_max = min(b.v, ref[4] + b.a * dt + 20.0)
        w_max = min(b.w, ref[5] + b.aw * dt + 5.0)
        return dist_mm <= v_max * dt + 30.0 and dth <= w_max * dt + 5.0 and r[4] <= v_max

    def check(self, sip: Sip, now: float) -> Verdict:
        """Judge ``sip`` (arrived at ``now``) against the last accepted one."""
        # `_reduce`, written out (once per SIP)
        u = self.units
        lv, rv = sip.l_vel, sip.r_vel
        if sip.rotvel is not None:
            w = abs(sip.rotvel * u.rotvel_conv)
        else:
            w = abs((rv - lv) * u.vel_conv / 2.0 * u.diff_conv * _DEG)
        r = (sip.xpos & 0x7FFF, sip.ypos & 0x7FFF, sip.thpos, now, max(abs(lv), abs(rv)) * u.vel_conv, w)
        ref = self._ref
        b = self.bounds
        absurd = self._absurd(r, sip) if r[4] > b.v or r[5] > b.w else None
        if absurd is None and (ref is None or self._consistent(r, ref)):
            self._ref = r
            if self._run:
                self._suspects.clear()
                self._run = 0
            return Verdict.ACCEPT
        self.refused += 1
        self._run += 1
        if self._run == 1:
            self._first = absurd or "pose jump or wheel speed beyond what the robot can do since the last SIP"
        if self._run >= self.refuse_limit:
            self.faults += 1
            self.fault_reason = f"{self._run} implausible SIPs in a row (first: {self._first}); resynchronising"
            return Verdict.FAULT
        if absurd is not None:  # a value no P3-DX can have never starts a rebase
            return Verdict.REFUSE
        if self._suspects and not self._consistent(r, self._suspects[-1]):
            self._suspects.clear()
        self._suspects.append(r)
        if len(self._suspects) < self.rebase_after:
            return Verdict.REFUSE
        # the robot really is somewhere else now
        self.rebases += 1
        self.refused -= len(self._suspects)
        self._suspects.clear()
        self._run = 0
        self._ref = r
        return Verdict.REBASE

    @property
    def run(self) -> int:
        """SIPs refused in a row (0 after an accepted one)."""
        return self._run

    @property
    def first_refusal(self) -> str:
        """Why the first SIP of the current refused run was refused ("" if none is running)."""
        return self._first if self._run else ""
