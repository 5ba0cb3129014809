"""Unit conversion for the P3-DX subclasses, ARIA-style odometry and SIP -> `RobotState`.

Wire units: positions in DistConvFactor mm (0.485 mm on ``p3dx``, 1 mm on ``p3dx-sh``), heading
in 1/4096 of a turn, wheel speeds in mm/s, ROTVEL in 0.1 deg/s, compass in 2-degree steps, sonar
in mm, VEL2 in 20 mm/s counts. Commands (VEL, RVEL, HEAD, ...) are in mm, mm/s, degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..model import wrap_angle
from ..state import RobotState
from .packets import FLAG_ESTOP, FLAG_MOTORS_ENABLED, SIP_MOVING, Sip

#: Exact angle unit: 4096 units per turn (ARIA's 0.001534 rounds this).
ANGLE_CONV = 2 * math.pi / 4096
#: ARIA's threshold for a wrapped 15-bit position difference.
WRAP_THRESHOLD = 0x1000
POS_MODULUS = 0x8000
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, slots=True)
class RobotUnits:
    """Conversion factors of one robot subclass (the names of ARIA's parameter file in snake case)."""

    subclass: str
    dist_conv: float  # mm per position unit
    angle_conv: float = ANGLE_CONV  # rad per heading unit
    vel_conv: float = 1.0  # mm/s per wheel-velocity unit
    range_conv: float = 1.0  # mm per sonar unit
    diff_conv: float = 0.0056  # rad/s per mm/s of half the wheel-speed difference
    vel2_divisor: int = 20  # mm/s per VEL2 count
    rotvel_conv: float = 0.1  # deg/s per ROTVEL unit
    compass_conv: float = 2.0  # degrees per compass unit

    # -- robot -> SI --
    def pos_to_m(self, units: float) -> float:
        return units * self.dist_conv * 1e-3

    def heading_to_rad(self, units: int) -> float:
        return wrap_angle(units * self.angle_conv)

    def vel_to_m_s(self, units: float) -> float:
        return units * self.vel_conv * 1e-3

    def rotvel_to_rad_s(self, units: int) -> float:
        return math.radians(units * self.rotvel_conv)

    def range_to_m(self, units: int) -> float:
        return units * self.range_conv * 1e-3

    def compass_to_deg(self, units: int) -> float:
        return units * self.compass_conv

    def omega_from_wheels(self, l_vel: float, r_vel: float) -> float:
        """Rotation rate (rad/s) from wheel speeds in wire units, as ARIA does without ROTVEL."""
        return (r_vel - l_vel) * self.vel_conv / 2.0 * self.diff_conv

    # -- SI -> robot (the fake robot uses these) --
    def m_to_pos(self, metres: float) -> int:
        """Position in wire units, rounded, as int16 (the wire carries 16 bits; ARIA reads 15)."""
        u = round(metres * 1e3 / self.dist_conv)
        return ((u + 0x8000) & 0xFFFF) - 0x8000

    def rad_to_heading(self, rad: float) -> int:
        """Heading in 1/4096 turn within -2048..2047."""
        u = round(wrap_angle(rad) / self.angle_conv)
        return ((u + 2048) % 4096) - 2048

    def m_s_to_vel(self, m_s: float) -> int:
        return _clamp16(round(m_s * 1e3 / self.vel_conv))

    def rad_s_to_rotvel(self, rad_s: float) -> int:
        return _clamp16(round(math.degrees(rad_s) / self.rotvel_conv))

    def m_to_range(self, metres: float) -> int:
        return max(0, min(0xFFFF, round(metres * 1e3 / self.range_conv)))

    def deg_to_compass(self, deg: float) -> int:
        return round((deg % 360.0) / self.compass_conv) % 180


def _clamp16(v: int) -> int:
    return max(-32768, min(32767, v))


_SUBCLASSES = {
    "p3dx": RobotUnits("p3dx", dist_conv=0.485),
    "p3dx-sh": RobotUnits("p3dx-sh", dist_conv=1.0),
}


def units_for_subclass(subclass: str) -> RobotUnits:
    """Factors for a SYNC2 subclass (case-insensitive, as ARIA lower-cases it)."""
    key = subclass.strip().lower()
    try:
        return _SUBCLASSES[key]
    except KeyError:
        raise ValueError(f"unknown robot subclass {subclass!r}; known: {', '.join(sorted(_SUBCLASSES))}") from None


def _sext15(v: int) -> int:
    return v - POS_MODULUS if v & 0x4000 else v


def unwrap_delta15(new: int, old: int) -> int:
    """Difference of two 15-bit positions with ARIA's rule: a step beyond +-4096 units has wrapped."""
    d = (new & 0x7FFF) - (old & 0x7FFF)
    if d > WRAP_THRESHOLD:
        d -= POS_MODULUS
    elif d < -WRAP_THRESHOLD:
        d += POS_MODULUS
    return d


class Odometry:
    """Accumulates SIP positions into an unwrapped pose.

    The first SIP after construction or `reset` gives the starting position (its 15-bit values
    sign-extended, so a robot reporting -500 starts at -500, not at +32268); afterwards only
    ARIA-style 15-bit differences are added. Consequence (as in ARIA): never let the robot's x/y
    jump by more than 4096 units between two SIPs; after sending SETO call `reset`.
    Heading is taken from THPOS directly, normalised to (-pi, pi].
    """

    __slots__ = ("units", "_last_x", "_last_y", "x_units", "y_units", "theta", "count")

    def __init__(self, units: RobotUnits) -> None:
        self.units = units
        self.reset()

    def reset(self) -> None:
        self._last_x: int | None = None
        self._last_y = 0
        self.x_units = 0
        self.y_units = 0
        self.theta = 0.0
        self.count = 0

    def update(self, sip: Sip) -> tuple[float, float, float]:
        """Fold one SIP in; returns (x m, y m, theta rad)."""
        x15 = sip.xpos & 0x7FFF
        y15 = sip.ypos & 0x7FFF
        if self._last_x is None:
            self.x_units = _sext15(x15)
            self.y_units = _sext15(y15)
        else:
            # `unwrap_delta15` for x and y, written out: once per SIP (both values are 15-bit already)
            d = x15 - self._last_x
            self.x_units += d - POS_MODULUS if d > WRAP_THRESHOLD else (d + POS_MODULUS if d < -WRAP_THRESHOLD else d)
            d = y15 - self._last_y
            self.y_units += d - POS_MODULUS if d > WRAP_THRESHOLD else (d + POS_MODULUS if d < -WRAP_THRESHOLD else d)
        self._last_x = x15
        self._last_y = y15
        u = self.units
        a = math.fmod(sip.thpos * u.angle_conv + math.pi, _TWO_PI)  # `heading_to_rad` (wrap_angle), inline
        self.theta = (a + _TWO_PI if a <= 0.0 else a) - math.pi
        self.count += 1
        return self.x_units * u.dist_conv * 1e-3, self.y_units * u.dist_conv * 1e-3, self.theta  # `pose`

    @property
    def pose(self) -> tuple[float, float, float]:
        u = self.units
        return u.pos_to_m(self.x_units), u.pos_to_m(self.y_units), self.theta


def sip_omega(sip: Sip, units: RobotUnits) -> float:
    """Rotation rate, rad/s: ROTVEL when the robot sends it, else from the wheel speeds."""
    if sip.rotvel is not None:
        return units.rotvel_to_rad_s(sip.rotvel)
    return units.omega_from_wheels(sip.l_vel, sip.r_vel)


def sip_to_state(sip: Sip, units: RobotUnits, odometry: Odometry, t: float, seq: int) -> RobotState:
    """SIP -> `RobotState` (updates ``odometry``). ``t`` is the arrival time on the caller's clock.

    Once per SIP on the hot path, so the unit conversions and flag reads are written out here
    (the same expressions as `RobotUnits` and `Sip`'s properties, so the same floats)."""
    x, y, theta = odometry.update(sip)
    k_vel = units.vel_conv
    v_left = sip.l_vel * k_vel * 1e-3
    v_right = sip.r_vel * k_vel * 1e-3
    battery = sip.battery_x10 if sip.battery_x10 is not None else sip.battery
    rotvel = sip.rotvel
    if rotvel is not None:
        omega = math.radians(rotvel * units.rotvel_conv)
    else:
        omega = units.omega_from_wheels(sip.l_vel, sip.r_vel)
    k_range = units.range_conv * 1e-3  # as `range_to_m`, once per SIP rather than per reading
    flags, sb = sip.flags, sip.stall_bumpers
    numbers, ranges = zip(*sip.sonar, strict=True) if sip.sonar else ((), ())
    return RobotState(
        t=t,
        seq=seq,
        x=x,
        y=y,
        theta=theta,
        v=(v_left + v_right) / 2.0,
        omega=omega,
        v_left=v_left,
        v_right=v_right,
        battery_v=battery / 10.0,
        motors_enabled=bool(flags & FLAG_MOTORS_ENABLED),
        # MobileSim reports 0x32 even while driving, so the wheel speeds count too.
        moving=sip.type == SIP_MOVING or sip.l_vel != 0 or sip.r_vel != 0 or (rotvel is not None and rotvel != 0),
        stall_left=bool(sb & 0x0001),
        stall_right=bool(sb & 0x0100),
        bumpers_front=(sb >> 9) & 0x7F,
        bumpers_rear=(sb >> 1) & 0x7F,
        estop_pressed=bool(flags & FLAG_ESTOP),
        flags=flags,
        # (number, rng * k_range) per reading, without a comprehension's frame
        sonar=tuple(zip(numbers, map(k_range.__mul__, ranges), strict=True)) if sip.sonar else (),
        fault_flags=sip.fault_flags,
    )
