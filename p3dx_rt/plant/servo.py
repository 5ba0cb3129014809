"""The ARCOS-like velocity-servo plant.

`ServoPlant` is what a real P3-DX's ARCOS firmware presents: velocity set-points ramped with the
acceleration limits, a per-wheel PI velocity servo producing torques clamped to the motor limit, and
the same dynamics (1) underneath, so payload mass changes the response. The wheels enforce the
non-holonomic constraint (5), so this plant carries no lateral velocity.

It shares the torque plant's gains (`_gains`) and state check; its servo step integrates model (1)
exactly with the torques held.
"""

from __future__ import annotations

import math
import random

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..model import State, longitudinal_speed, project_nonholonomic, wrap_angle
from ..params import MassSchedule, RobotParams
from .torque import WheelPair, _checked_state, _gains


class ServoConfig(BaseModel):
    """Wheel-servo, slip and sensor options of :class:`ServoPlant`."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    servo_dt_s: float = Field(0.005, gt=0, le=0.05, description="servo / integration step")
    kp_nm_per_m_s: float = Field(5.0, gt=0, description="per-wheel proportional gain (N m per m/s)")
    ki_nm_per_m: float = Field(20.0, ge=0, description="per-wheel integral gain (N m per m)")
    accel_feedforward: bool = Field(
        True,
        description="add the set-point acceleration times the nominal inertia to the PI torque; without it "
        "the integrator must store the ramp torque and the wheels overshoot (and briefly reverse) at every ramp end",
    )
    estop_decel_m_s2: float = Field(
        5.0, gt=0, description="set-point decel after E-stop (torque clamp usually binds first)"
    )
    estop_rot_decel_deg_s2: float = Field(1000.0, gt=0)
    torque_loss_fraction: float = Field(0.0, ge=0, lt=1, description="fraction of wheel torque lost to slip")
    slip_left: float = Field(0.0, ge=-0.5, le=0.5, description="encoder over-reading of the left wheel (1+s)")
    slip_right: float = Field(0.0, ge=-0.5, le=0.5, description="encoder over-reading of the right wheel (1+s)")
    speed_noise_std_m_s: float = Field(0.0, ge=0, description="white noise on each measured wheel speed")
    seed: int | None = Field(None, description="RNG seed for the noise (None = fresh entropy)")


def _ramp(current: float, target: float, accel: float, decel: float, dt: float) -> float:
    """Move ``current`` toward ``target``: away from zero at ``accel``, toward zero at ``decel``.

    A sign reversal stops at zero for the step in which it crosses (then accelerates), which costs
    at most one servo step and keeps the two limits separate.
    """
    if target > current:
        if current >= 0.0:
            return min(current + accel * dt, target)
        nxt = current + decel * dt
        return min(nxt, target) if nxt <= 0.0 or target <= 0.0 else 0.0
    if target < current:
        if current <= 0.0:
            return max(current - accel * dt, target)
        nxt = current - decel * dt
        return max(nxt, target) if nxt >= 0.0 or target >= 0.0 else 0.0
    return current


def _mode_spectral_radius(b_true: float, b_nom: float, kp: float, ki: float, dt: float) -> float:
    """Spectral radius of one servo mode (speed s, integrator z) with the implicit P term."""
    c = 1.0 + kp * dt * b_nom
    # s' = s + dt b tau,  z' = z - s dt,  tau = (-kp s + ki z') / c
    a11 = 1.0 + dt * b_true * (-kp - ki * dt) / c
    a12 = dt * b_true * ki / c
    a21, a22 = -dt, 1.0
    eig = np.linalg.eigvals(np.array([[a11, a12], [a21, a22]]))
    return float(np.max(np.abs(eig)))


class ServoPlant:
    """ARCOS-like robot: ramped velocity set-points, per-wheel PI servo, torque clamp, model (1).

    Per servo step (``config.servo_dt_s``): (1) the set-point profile (v, omega) moves toward the
    command at the acceleration/deceleration limits (E-stop: command zeroed, high decel); (2) each
    wheel's PI servo compares its set-point with the encoder speed (slip scale + noise) and outputs a
    torque clamped to ``max_wheel_torque_nm``; (3) model (1) is integrated exactly over the step with
    the torques held; (4) encoder odometry integrates the measured wheel speeds.

    The PI's proportional term acts on the predicted end-of-step error using the *nominal* model
    (what firmware tuned for the bare robot would assume); this keeps the coarse 5-10 ms step stable
    without hiding the true mass, which only enters the dynamics.
    """

    def __init__(
        self,
        params: RobotParams | None = None,
        mass: MassSchedule | None = None,
        config: ServoConfig | None = None,
        state: State = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        t0: float = 0.0,
    ) -> None:
        self.params = params if params is not None else RobotParams()
        self.mass = mass if mass is not None else MassSchedule.constant(self.params.mass_kg)
        self.config = config if config is not None else ServoConfig()
        p, c = self.params, self.config
        self._half_d = 0.5 * p.axle_distance_m
        self._k_a, self._k_p = _gains(p)
        # implicit-P denominators with nominal gains: sum mode b = 2 pi_n, difference mode b = D alpha_n
        self._c_sum = 1.0 + c.kp_nm_per_m_s * c.servo_dt_s * 2.0 * p.pi
        self._c_diff = 1.0 + c.kp_nm_per_m_s * c.servo_dt_s * p.axle_distance_m * p.alpha
        # nominal inverse gains for the feed-forward: u_P = m_n a_v / k_p, u_A = m_n a_om / k_a
        self._ff_p = p.mass_kg / self._k_p
        self._ff_a = p.mass_kg / self._k_a
        m_min = self.mass.min_mass()
        for name, b_true, b_nom in (
            ("translation", 2.0 * p.pi_for_mass(m_min), 2.0 * p.pi),
            ("rotation", p.axle_distance_m * p.alpha_for_mass(m_min), p.axle_distance_m * p.alpha),
        ):
            rho = _mode_spectral_radius(b_true, b_nom, c.kp_nm_per_m_s, c.ki_nm_per_m, c.servo_dt_s)
            if rho >= 0.999:
                raise ValueError(
                    f"wheel servo would be unstable in {name} at {m_min:g} kg (spectral radius {rho:.3f}); "
                    "reduce servo_dt_s or kp_nm_per_m_s/ki_nm_per_m"
                )
        self._rng = random.Random(c.seed)
        # mutable firmware limits (SETA/SETRA/SETV/SETRV change them at run time)
        self.trans_accel = p.trans_accel_m_s2
        self.trans_decel = p.trans_decel
        self.rot_accel = p.rot_accel_rad_s2
        self.rot_decel = p.rot_decel_rad_s2
        self.trans_vel_max = p.trans_vel_max_m_s
        self.rot_vel_max = p.rot_vel_max_rad_s
        self.enabled = True
        self.reset(state, t0)

    # ---- set-up --------------------------------------------------------------------------------
    def reset(self, state: State = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), t0: float = 0.0) -> None:
        """Place the robot; any lateral velocity in ``state`` is removed (the wheels forbid it)."""
        st = project_nonholonomic(_checked_state(state))
        self._t = float(t0)
        self._x, self._y, self._th = st[0], st[1], st[2]
        self._v = longitudinal_speed(st)
        self._om = st[5]
        self._cmd_v, self._cmd_om = self._v, self._om
        self._sp_v, self._sp_om = self._v, self._om
        self._sp_prev_v = self._sp_last_v = self._sp_v
        self._sp_prev_om = self._sp_last_om = self._sp_om
        self._estop = False
        self._z_l = self._z_r = 0.0
        self._tau_l = self._tau_r = 0.0
        self._sat_l = self._sat_r = False
        vl, vr = self._v - self._half_d * self._om, self._v + self._half_d * self._om
        self._meas_l = vl * (1.0 + self.config.slip_left)
        self._meas_r = vr * (1.0 + self.config.slip_right)
        self._odo = [self._x, self._y, self._th]

    def reset_odometry(self, x: float = 0.0, y: float = 0.0, theta: float = 0.0) -> None:
        """SETO-like: restart the encoder odometry at the given pose (the true pose is untouched)."""
        self._odo = [float(x), float(y), float(theta)]

    def set_limits(
        self,
        *,
        trans_accel: float | None = None,
        trans_decel: float | None = None,
        rot_accel: float | None = None,
        rot_decel: float | None = None,
        trans_vel_max: float | None = None,
        rot_vel_max: float | None = None,
    ) -> None:
        """Change firmware limits (SI: m/s^2, rad/s^2, m/s, rad/s). All checked before any is applied."""
        vals = dict(
            trans_accel=trans_accel,
            trans_decel=trans_decel,
            rot_accel=rot_accel,
            rot_decel=rot_decel,
            trans_vel_max=trans_vel_max,
            rot_vel_max=rot_vel_max,
        )
        for k, v in vals.items():
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be a positive finite number, got {v!r}")
        for k, v in vals.items():
            if v is not None:
                setattr(self, k, float(v))

    # ---- commands ------------------------------------------------------------------------------
    def set_velocity(self, v_m_s: float, omega_rad_s: float) -> None:
        """VEL + RVEL: new translational and rotational commands (clamped to the max speeds)."""
        self.set_v(v_m_s)
        self.set_omega(omega_rad_s)

    def set_v(self, v_m_s: float) -> None:
        if not math.isfinite(v_m_s):
            raise ValueError(f"velocity must be finite, got {v_m_s!r}")
        self._estop = False
        self._cmd_v = min(self.trans_vel_max, max(-self.trans_vel_max, float(v_m_s)))

    def set_omega(self, omega_rad_s: float) -> None:
        if not math.isfinite(omega_rad_s):
            raise ValueError(f"rotational velocity must be finite, got {omega_rad_s!r}")
        self._estop = False
        self._cmd_om = min(self.rot_vel_max, max(-self.rot_vel_max, float(omega_rad_s)))

    def set_wheels(self, v_left_m_s: float, v_right_m_s: float) -> None:
        """VEL2: per-wheel speeds, turned into (v, omega) commands ramped like VEL/RVEL."""
        if not (math.isfinite(v_left_m_s) and math.isfinite(v_right_m_s)):
            raise ValueError(f"wheel speeds must be finite, got {v_left_m_s!r}, {v_right_m_s!r}")
        self.set_velocity(0.5 * (v_left_m_s + v_right_m_s), (v_right_m_s - v_left_m_s) / (2.0 * self._half_d))

    def stop(self) -> None:
        """STOP: command zero speed, decelerating at the normal limits."""
        self._cmd_v = self._cmd_om = 0.0

    def estop(self) -> None:
        """E_STOP: zero the command and brake at the (high) E-stop deceleration until a new command."""
        self._cmd_v = self._cmd_om = 0.0
        self._estop = True

    def set_enabled(self, enabled: bool) -> None:
        """Motor power. Disabled: no torque (model (1) then coasts), servo state cleared."""
        self.enabled = bool(enabled)
        if not self.enabled:
            self._z_l = self._z_r = 0.0
            self._tau_l = self._tau_r = 0.0
        self._cmd_v, self._cmd_om = (self._cmd_v, self._cmd_om) if enabled else (0.0, 0.0)
        self._sp_v, self._sp_om = self._v, self._om
        self._sp_prev_v = self._sp_last_v = self._sp_v
        self._sp_prev_om = self._sp_last_om = self._sp_om

    # ---- simulation ----------------------------------------------------------------------------
    def advance(self, dt: float) -> None:
        """Simulate ``dt`` seconds in servo steps (a final partial step keeps time exact)."""
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt must be a non-negative finite number, got {dt!r}")
        h = self.config.servo_dt_s
        n = int(dt / h + 1e-9)
        rest = dt - n * h
        for _ in range(n):
            self._servo_step(h)
        if rest > 1e-12:
            self._servo_step(rest)

    def _servo_step(self, h: float) -> None:
        c = self.config
        # 1. set-point profile
        sp_v0, sp_om0 = self._sp_v, self._sp_om
        self._sp_last_v, self._sp_last_om = self._sp_prev_v, self._sp_prev_om
        self._sp_prev_v, self._sp_prev_om = sp_v0, sp_om0
        if self._estop:
            self._sp_v = _ramp(self._sp_v, 0.0, c.estop_decel_m_s2, c.estop_decel_m_s2, h)
            er = math.radians(c.estop_rot_decel_deg_s2)
            self._sp_om = _ramp(self._sp_om, 0.0, er, er, h)
        else:
            self._sp_v = _ramp(self._sp_v, self._cmd_v, self.trans_accel, self.trans_decel, h)
            self._sp_om = _ramp(self._sp_om, self._cmd_om, self.rot_accel, self.rot_decel, h)
        if self._sp_v == 0.0 and self._sp_om == 0.0 and (sp_v0 != 0.0 or sp_om0 != 0.0):
            # arriving at standstill: drop the stored ramp torque, as motor firmware resets its
            # integrators on a stop, so that a heavy payload does not creep backwards afterwards
            self._z_l = self._z_r = 0.0
        hd = self._half_d
        # 2. per-wheel PI on the measured speeds
        if self.enabled:
            kp, ki = c.kp_nm_per_m_s, c.ki_nm_per_m
            if c.accel_feedforward:
                # the feed-forward supplies this step's acceleration, so the PI only corrects the
                # error over the window the measurement covers (the last step), without ramp lead
                ref_v, ref_om = 0.5 * (self._sp_last_v + sp_v0), 0.5 * (self._sp_last_om + sp_om0)
            else:
                ref_v, ref_om = self._sp_v, self._sp_om
            e_l = (ref_v - hd * ref_om) - self._meas_l
            e_r = (ref_v + hd * ref_om) - self._meas_r
            if self._estop:
                # E-stop brakes on the proportional term alone: no stored torque, no reversal
                z_l = z_r = 0.0
            else:
                z_l = self._z_l + e_l * h
                z_r = self._z_r + e_r * h
            # the implicit P term is diagonal in the sum/difference modes of the two wheels
            raw_s = kp * (e_r + e_l) + ki * (z_r + z_l)
            raw_d = kp * (e_r - e_l) + ki * (z_r - z_l)
            ts, td = raw_s / self._c_sum, raw_d / self._c_diff
            if c.accel_feedforward:
                # torque that gives the set-point's acceleration on the nominal (bare) robot
                ts += (self._sp_v - sp_v0) / h * self._ff_p
                td += (self._sp_om - sp_om0) / h * self._ff_a
            tr, tl = 0.5 * (ts + td), 0.5 * (ts - td)
            lim = self.params.max_wheel_torque_nm
            self._sat_r = abs(tr) > lim
            self._sat_l = abs(tl) > lim
            if self._sat_r:
                tr = math.copysign(lim, tr)
                if e_r * tr > 0:  # anti-windup: stop integrating into the limit
                    z_r = self._z_r
            if self._sat_l:
                tl = math.copysign(lim, tl)
                if e_l * tl > 0:
                    z_l = self._z_l
            self._z_l, self._z_r = z_l, z_r
            self._tau_l, self._tau_r = tl, tr
        else:
            tl = tr = 0.0
            self._sat_l = self._sat_r = False
        # 3. dynamics (1) with torques held over h, exact for v, omega, theta; Simpson for x, y
        keep = 1.0 - c.torque_loss_fraction
        u_a, u_p = keep * (tr - tl), keep * (tr + tl)
        m = self.mass.mass_at(self._t + 0.5 * h)
        acc_om = self._k_a * u_a / m
        acc_v = self._k_p * u_p / m
        v0, om0, th0 = self._v, self._om, self._th
        hh = 0.5 * h
        th_m = th0 + om0 * hh + 0.5 * acc_om * hh * hh
        th1 = th0 + om0 * h + 0.5 * acc_om * h * h
        v_m = v0 + acc_v * hh
        v1 = v0 + acc_v * h
        om1 = om0 + acc_om * h
        h6 = h / 6.0
        self._x += h6 * (v0 * math.cos(th0) + 4.0 * v_m * math.cos(th_m) + v1 * math.cos(th1))
        self._y += h6 * (v0 * math.sin(th0) + 4.0 * v_m * math.sin(th_m) + v1 * math.sin(th1))
        self._th, self._v, self._om = th1, v1, om1
        self._t += h
        # 4. encoders: distance over the step (wheel speeds are linear within it), slip scale, noise
        d_l = hh * ((v0 - hd * om0) + (v1 - hd * om1)) * (1.0 + c.slip_left)
        d_r = hh * ((v0 + hd * om0) + (v1 + hd * om1)) * (1.0 + c.slip_right)
        meas_l, meas_r = d_l / h, d_r / h
        if c.speed_noise_std_m_s > 0.0:
            meas_l += self._rng.gauss(0.0, c.speed_noise_std_m_s)
            meas_r += self._rng.gauss(0.0, c.speed_noise_std_m_s)
        self._meas_l, self._meas_r = meas_l, meas_r
        ox, oy, oth = self._odo
        dd = 0.5 * (meas_l + meas_r) * h
        dth = (meas_r - meas_l) * h / (2.0 * hd)
        mid = oth + 0.5 * dth
        self._odo = [ox + dd * math.cos(mid), oy + dd * math.sin(mid), oth + dth]

    # ---- read-outs -----------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self._t

    @property
    def state(self) -> State:
        """True state (x, y, theta wrapped, vx, vy, omega); vx, vy always along the heading."""
        return (
            self._x,
            self._y,
            wrap_angle(self._th),
            self._v * math.cos(self._th),
            self._v * math.sin(self._th),
            self._om,
        )

    @property
    def theta_unwrapped(self) -> float:
        return self._th

    @property
    def v(self) -> float:
        return self._v

    @property
    def omega(self) -> float:
        return self._om

    @property
    def wheel_speeds(self) -> WheelPair:
        """True ground speeds of the wheels (m/s)."""
        return WheelPair(self._v - self._half_d * self._om, self._v + self._half_d * self._om)

    @property
    def measured_wheel_speeds(self) -> WheelPair:
        """What the encoders report (slip scale and noise included), as the servo and odometry see it."""
        return WheelPair(self._meas_l, self._meas_r)

    @property
    def odometry(self) -> tuple[float, float, float]:
        """Encoder odometry pose (x, y, theta wrapped) integrated from the measured wheel speeds."""
        return (self._odo[0], self._odo[1], wrap_angle(self._odo[2]))

    @property
    def applied_torques(self) -> WheelPair:
        """Servo output torques of the last step after the clamp (before any slip loss)."""
        return WheelPair(self._tau_l, self._tau_r)

    @property
    def saturated(self) -> WheelPair:
        """Whether each wheel's torque hit the limit in the last step (a stall hint)."""
        return WheelPair(self._sat_l, self._sat_r)

    @property
    def setpoint(self) -> tuple[float, float]:
        """The firmware's ramped (v, omega) set-point."""
        return (self._sp_v, self._sp_om)

    @property
    def command(self) -> tuple[float, float]:
        """The last commanded (v, omega) target."""
        return (self._cmd_v, self._cmd_om)

    @property
    def estopped(self) -> bool:
        return self._estop

    @property
    def moving(self) -> bool:
        return abs(self._v) > 1e-3 or abs(self._om) > 1e-3 or self._sp_v != 0.0 or self._sp_om != 0.0

    @property
    def mass_kg(self) -> float:
        return self.mass.mass_at(self._t)
