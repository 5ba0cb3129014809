"""The fake robot's body: the servo plant with its true kinematics, the firmware's odometry, and contact.

`Body` owns `p3dx_rt.plant.ServoPlant` (the paper's model (1) behind ARCOS-like wheel servos) built
with the *true* wheel diameters and wheelbase, the `FirmwareOdometry` that integrates encoder ticks
with the firmware's calibration constants, and the footprint against the `World`: a step that would
push the footprint into a segment is cut short at the wall, the wheels stall there (no encoder ticks,
speeds zeroed) and the contact's bumper bits are kept for the SIP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

from p3dx_rt.geometry import point_distance
from p3dx_rt.params import MassSchedule, RobotParams
from p3dx_rt.plant import ServoConfig, ServoPlant

from .config import DRIFT_UNIT, REVCOUNT_TICKS, TICKS_MM, FakeRobotConfig
from .world import Contact, World


def wrap_pi(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def nominal_rev_count(wheelbase_m: float, ticks_mm: int = TICKS_MM) -> int:
    """RevCount for a wheelbase: the (right - left) tick difference of a 180 deg turn, in REVCOUNT_TICKS."""
    return round(math.pi * wheelbase_m * 1000 * ticks_mm / REVCOUNT_TICKS)


class FirmwareOdometry:
    """Dead reckoning as the fake's firmware does it, from encoder ticks and its calibration.

    Per step with tick increments (tl, tr): the left count is corrected by DriftFactor,
    ``tl' = tl * (1 + DriftFactor / 8192)``; the distance is ``(tl' + tr) / 2 / TicksMM`` mm and the
    heading change ``pi * (tr - tl') / (REVCOUNT_TICKS * RevCount)`` rad (RevCount = tick difference of
    a 180 deg turn in units of 8 ticks). So TicksMM scales distance only, RevCount rotation only, and
    DriftFactor the left wheel against the right.
    """

    __slots__ = ("ticks_mm", "drift_factor", "rev_count", "x_mm", "y_mm", "theta")

    def __init__(self, ticks_mm: int, drift_factor: int, rev_count: int) -> None:
        self.ticks_mm, self.drift_factor, self.rev_count = ticks_mm, drift_factor, rev_count
        self.reset()

    def reset(self) -> None:
        self.x_mm = self.y_mm = self.theta = 0.0

    def wheel_mm(self, tl: float, tr: float) -> tuple[float, float]:
        """(left, right) wheel travel in mm for tick counts, as the firmware believes it."""
        return tl * (1.0 + self.drift_factor / DRIFT_UNIT) / self.ticks_mm, tr / self.ticks_mm

    def omega(self, tl_rate: float, tr_rate: float) -> float:
        """Rotation (rad, or rad/s for tick rates) the firmware computes from ticks."""
        tl = tl_rate * (1.0 + self.drift_factor / DRIFT_UNIT)
        return math.pi * (tr_rate - tl) / (REVCOUNT_TICKS * self.rev_count)

    def advance(self, tl: float, tr: float) -> None:
        left, right = self.wheel_mm(tl, tr)
        dd = 0.5 * (left + right)
        dth = self.omega(tl, tr)
        mid = self.theta + 0.5 * dth
        self.x_mm += dd * math.cos(mid)
        self.y_mm += dd * math.sin(mid)
        self.theta += dth

    @property
    def pose(self) -> tuple[float, float, float]:
        return self.x_mm / 1000, self.y_mm / 1000, wrap_pi(self.theta)


@dataclass(frozen=True, slots=True)
class TruthSample:
    """Ground truth at one SIP, map frame (the fields of the ``--truth-log`` JSON line)."""

    t: float
    x_m: float
    y_m: float
    theta_rad: float
    v_m_s: float
    omega_rad_s: float
    contact: bool
    bumpers_front: int
    bumpers_rear: int

    def as_dict(self) -> dict[str, Any]:
        return {
            "t": self.t,
            "x_m": self.x_m,
            "y_m": self.y_m,
            "theta_rad": self.theta_rad,
            "v_m_s": self.v_m_s,
            "omega_rad_s": self.omega_rad_s,
            "contact": self.contact,
            "bumpers_front": self.bumpers_front,
            "bumpers_rear": self.bumpers_rear,
        }


class FakeEvent(NamedTuple):
    """Something a server acts on: ``kind`` is "closed" (the client sent CLOSE) or "truth" (a SIP went out)."""

    kind: str
    t: float
    truth: TruthSample | None = None


class Body:
    """Plant + firmware odometry + world contact. ``params`` are the nominal ones the firmware assumes."""

    def __init__(self, config: FakeRobotConfig, params: RobotParams, mass: MassSchedule, world: World) -> None:
        self.config, self.params, self.world = config, params, world
        c = config
        # Encoders count wheel turns: a wheel larger than nominal reads short by its diameter ratio,
        # and the servo, holding the encoder speed, drives that wheel faster over the ground.
        d_left, d_right = 1.0 - c.wheel_diameter_mismatch / 2, 1.0 + c.wheel_diameter_mismatch / 2
        servo = ServoConfig(
            torque_loss_fraction=min(c.slip, 0.9),
            slip_left=(1.0 + min(c.slip, 0.5)) / d_left - 1.0,
            slip_right=1.0 / d_right - 1.0,
            speed_noise_std_m_s=c.odom_noise,
            seed=c.seed,
        )
        true_params = params.model_copy(update={"axle_distance_m": params.axle_distance_m * (1.0 + c.wheelbase_error)})
        sx, sy, sth = c.start
        self.plant = ServoPlant(true_params, mass, servo, state=(sx / 1000, sy / 1000, math.radians(sth), 0, 0, 0))
        self.odometry = FirmwareOdometry(
            c.ticks_mm, c.drift_factor, c.rev_count or nominal_rev_count(params.axle_distance_m)
        )
        self.tick_rates = (0.0, 0.0)
        self.enc_left = self.enc_right = 0.0
        self.contact = Contact()
        self.pushing = False  # the wheels were driven against a wall since the last SIP
        self.collisions = 0
        if c.collide and world.segments:
            self.contact = world.contact(*self._pose_mm())

    # -- commands --------------------------------------------------------------------------------
    def to_plant(self, v_mm_s: float, w_rad_s: float) -> tuple[float, float]:
        """Firmware (v, omega) -> the plant's (v m/s, omega rad/s), through encoder tick rates.

        The firmware turns mm/s into ticks/s with TicksMM and rad/s into a left/right tick-rate
        difference with RevCount (the same constants its odometry uses); the plant's wheels then move
        by their true diameters and wheelbase. DriftFactor corrects the odometry only.
        """
        odo = self.odometry
        ticks_v = v_mm_s * odo.ticks_mm
        ticks_diff = w_rad_s * REVCOUNT_TICKS * odo.rev_count / math.pi
        return ticks_v / (TICKS_MM * 1000), ticks_diff / (TICKS_MM * 1000) / self.plant.params.axle_distance_m

    def set_command(self, v_mm_s: float, w_rad_s: float) -> None:
        self.plant.set_velocity(*self.to_plant(v_mm_s, w_rad_s))

    def push_limits(
        self,
        trans_vel_max: float,
        rot_vel_max: float,
        trans_accel: float,
        trans_decel: float,
        rot_accel: float,
        rot_decel: float,
    ) -> None:
        """Firmware limits (mm/s, deg/s, mm/s^2, deg/s^2) -> the plant, scaled like the commands."""
        kv, kw = self.to_plant(1000.0, 0.0)[0], self.to_plant(0.0, 1.0)[1]
        # SETV 0 / SETRV 0 are legal (the robot may not move); the plant needs a positive bound
        tiny = 1e-9
        self.plant.set_limits(
            trans_accel=trans_accel / 1000 * kv,
            trans_decel=trans_decel / 1000 * kv,
            rot_accel=math.radians(rot_accel) * kw,
            rot_decel=math.radians(rot_decel) * kw,
            trans_vel_max=max(tiny, trans_vel_max / 1000 * kv),
            rot_vel_max=max(tiny, math.radians(rot_vel_max) * kw),
        )

    # -- read-outs -------------------------------------------------------------------------------
    def _pose_mm(self) -> tuple[float, float, float]:
        s = self.plant.state
        return float(s[0]) * 1000, float(s[1]) * 1000, float(s[2])

    @property
    def true_pose(self) -> tuple[float, float, float]:
        s = self.plant.state
        return float(s[0]), float(s[1]), float(s[2])

    @property
    def speeds(self) -> tuple[float, float]:
        return float(self.plant.v), float(self.plant.omega)

    def reported_wheels(self) -> tuple[float, float]:
        """(left, right) wheel speeds as the firmware reports them (encoder rates, its calibration), m/s."""
        left, right = self.odometry.wheel_mm(*self.tick_rates)
        return left / 1000, right / 1000

    def reported_omega(self) -> float:
        return self.odometry.omega(*self.tick_rates)

    def truth(self, t: float) -> TruthSample:
        x, y, th = self.true_pose
        v, w = self.speeds
        return TruthSample(t, x, y, th, v, w, bool(self.contact), self.contact.front, self.contact.rear)

    # -- simulation ------------------------------------------------------------------------------
    def advance(self, h: float) -> None:
        """Simulate ``h`` s in servo-sized pieces, counting every encoder increment, stopping at walls."""
        servo_dt = self.plant.config.servo_dt_s
        pieces = max(1, math.ceil(h / servo_dt - 1e-9))
        hs = h / pieces
        collide = self.config.collide and bool(self.world.segments)
        tl = tr = 0.0
        for _ in range(pieces):
            before = self._pose_mm()
            self.plant.advance(hs)
            ml, mr = self.plant.measured_wheel_speeds
            frac = self._stop_at_walls(before) if collide else 1.0
            tl += ml * hs * 1000 * TICKS_MM * frac
            tr += mr * hs * 1000 * TICKS_MM * frac
        self.enc_left += tl
        self.enc_right += tr
        self.odometry.advance(tl, tr)
        self.tick_rates = (tl / h, tr / h)
        if collide:
            self.contact = self.world.contact(*self._pose_mm())

    def _stop_at_walls(self, before: tuple[float, float, float]) -> float:
        """After a plant step: if it moved the footprint into a segment, cut it at the wall; the fraction kept."""
        after = self._pose_mm()
        if after == before or not self._moves_in(before, after):
            return 1.0
        lo, hi = 0.0, 1.0
        for _ in range(8):
            mid = 0.5 * (lo + hi)
            if self._moves_in(before, _lerp(before, after, mid)):
                hi = mid
            else:
                lo = mid
        x, y, th = _lerp(before, after, lo)
        # the wheels stall against the wall: stop the plant there (servo state cleared, time kept)
        self.plant.reset((x / 1000, y / 1000, th, 0.0, 0.0, 0.0), t0=self.plant.t)
        self.pushing = True
        self.collisions += 1
        return lo

    def _moves_in(self, before: tuple[float, float, float], after: tuple[float, float, float]) -> bool:
        """Whether going from ``before`` to ``after`` pushes the footprint into a segment.

        A segment already touching at ``before`` (e.g. a box dropped onto the robot) only blocks motion
        that brings the axle closer to it, so the robot can always back out.
        """
        new = self.world.touching(*after)
        if not new:
            return False
        old = set(self.world.touching(*before))
        for seg in new:
            if seg not in old:
                return True
            if _dist_to(after, seg) < _dist_to(before, seg) - 1e-9:
                return True
        return False


def _lerp(a: tuple[float, float, float], b: tuple[float, float, float], f: float) -> tuple[float, float, float]:
    return a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f, a[2] + wrap_pi(b[2] - a[2]) * f


def _dist_to(p: tuple[float, float, float], seg: tuple[float, float, float, float]) -> float:
    return point_distance(p[0], p[1], seg)
