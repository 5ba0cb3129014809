"""Plants built on model (1): the paper's torque plant and an ARCOS-like velocity-servo plant.

`TorquePlant` is what the paper controls: wheel torques held constant (zero-order hold) over each
sample, the payload mass following a `MassSchedule`. It has two integrators:

- ``"rk4"``: the reference, classical RK4 at 1 ms on plain floats (slow: ~1200 RHS calls/sample);
- ``"fast"``: uses the structure of (1). With v = vx cos(th) + vy sin(th) and
  w = vx sin(th) - vy cos(th), model (1) gives dv/dt = pi(t) u_P, dw/dt = 0 and
  d(omega)/dt = alpha(t) u_A. Both alpha and pi are proportional to 1/m(t), so with
  G(t) = integral of 1/m and H(t) = integral of G, omega, theta and v are known in closed form on a
  sub-grid, and only x and y need quadrature (composite Simpson, vectorised with numpy).
  For a constant mass G and H are exact (t/m, t^2/(2m)); for a time-varying mass they are cumulative
  trapezoid sums, whose error is proportional to d^2(1/m)/dt^2 and negligible for ramps.

`ServoPlant` is what a real P3-DX's ARCOS firmware presents: velocity set-points ramped with the
acceleration limits, a per-wheel PI velocity servo producing torques clamped to the motor limit, and
the same dynamics (1) underneath, so payload mass changes the response. The wheels enforce the
non-holonomic constraint (5), so this plant carries no lateral velocity.

Size: one piece for now because the servo plant is the torque plant's dynamics (1) under a PI
loop (same gains `_gains`, same state checks) and the simulator, the fake robot and the tests
import both from here; the servo half (`ServoConfig`, `ServoPlant`, ~330 lines) is the part to
move out once `sim.py` (which imports both) has been split.
"""

from __future__ import annotations

import math
import random
from functools import lru_cache, partial
from itertools import pairwise
from typing import Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .model import State, lateral_speed, longitudinal_speed, project_nonholonomic, rk4_step, wrap_angle
from .params import MassSchedule, RobotParams

__all__ = [
    "WheelPair",
    "TorquePlant",
    "ServoConfig",
    "ServoPlant",
    "integrate_zoh",
    "integrate_zoh_rk4",
    "integrate_zoh_fast",
]


class WheelPair(NamedTuple):
    """A per-wheel quantity, always named (ARCOS lists left first, the paper right first)."""

    left: float
    right: float


# ------------------------------------------------------------------------------------------------
# Torque plant integrators
# ------------------------------------------------------------------------------------------------


def _checked_state(state: State) -> State:
    """``state`` as six floats; anything else, or a non-finite number, is a ValueError."""
    st = tuple(float(v) for v in state)
    if len(st) != 6 or not all(math.isfinite(v) for v in st):
        raise ValueError(f"state must be 6 finite numbers (x, y, theta, vx, vy, omega), got {state!r}")
    return (st[0], st[1], st[2], st[3], st[4], st[5])


def _piece_mass(schedule: MassSchedule, t0: float, T: float) -> float | None:
    """The mass if it is constant over a piece from :func:`_pieces`, else None (ramping)."""
    if schedule.kind == "ramp":
        assert schedule.duration_s is not None
        if t0 + T > schedule.start_s + 1e-12 and t0 < schedule.start_s + schedule.duration_s - 1e-12:
            return None
    # steps never change inside a piece; the midpoint avoids the jump at a piece's end
    return schedule.mass_at(t0 + 0.5 * T)


def _pieces(schedule: MassSchedule, t0: float, T: float) -> list[tuple[float, float]]:
    """Split [t0, t0+T] at the schedule's kinks/jumps so that each piece has a smooth mass."""
    t1 = t0 + T
    cuts = [b for b in schedule.breakpoints() if t0 + 1e-12 < b < t1 - 1e-12]
    if not cuts:
        return [(t0, T)]
    edges = [t0, *cuts, t1]
    return [(a, b - a) for a, b in pairwise(edges)]


class _Hold(NamedTuple):
    """What stays fixed over one zero-order-hold sample: the torques, the robot and its payload."""

    tau_r: float
    tau_l: float
    params: RobotParams
    schedule: MassSchedule
    h: float


def _gains(params: RobotParams) -> tuple[float, float]:
    """(k_a, k_p) with alpha(m) = k_a / m and pi(m) = k_p / m: model (1)'s gains per unit 1/mass."""
    k_a = params.axle_distance_m * params.mass_kg / (2.0 * params.inertia_kgm2 * params.wheel_radius_m)
    return k_a, 1.0 / params.wheel_radius_m


def integrate_zoh(
    state: State,
    tau_r: float,
    tau_l: float,
    t0: float,
    T: float,
    params: RobotParams,
    schedule: MassSchedule,
    h: float = 1e-3,
    *,
    method: Literal["fast", "rk4"] = "fast",
) -> State:
    """Model (1) over [t0, t0+T] with (tau_r, tau_l) held and the mass following ``schedule``.

    The sample is first split at mass-schedule breakpoints (a step change is then exact).
    ``"rk4"``: the reference, RK4 with step ~h, mass evaluated at each stage. ``"fast"``: the
    semi-analytic integration (see module docstring); ``h`` is then the width of one Simpson panel
    (nodes every h/2, 2*ceil(T/h)+1 of them); theta, omega and v are exact at every node for a
    constant mass, so only the x/y quadrature approximates.
    """
    piece = _fast_piece if method == "fast" else _rk4_piece
    hold = _Hold(tau_r, tau_l, params, schedule, h)
    for ta, Ta in _pieces(schedule, t0, T):
        state = piece(state, ta, Ta, hold)
    return state


integrate_zoh_rk4 = partial(integrate_zoh, method="rk4")
integrate_zoh_fast = partial(integrate_zoh, method="fast")


def _rk4_piece(state: State, t0: float, T: float, hold: _Hold) -> State:
    tau_r, tau_l, params, schedule, h = hold
    n = max(1, int(round(T / h)))
    hs = T / n
    m = _piece_mass(schedule, t0, T)
    if m is not None:
        a, p = params.alpha_for_mass(m), params.pi_for_mass(m)
        for _ in range(n):
            state = rk4_step(state, tau_r, tau_l, a, p, hs)
        return state
    af, pf = params.alpha_for_mass, params.pi_for_mass
    for i in range(n):
        ts = t0 + i * hs
        m0, mm, m1 = schedule.mass_at(ts), schedule.mass_at(ts + 0.5 * hs), schedule.mass_at(ts + hs)
        state = rk4_step(state, tau_r, tau_l, af(m0), pf(m0), hs, (af(mm), pf(mm)), (af(m1), pf(m1)))
    return state


@lru_cache(maxsize=32)
def _simpson_grid(n_intervals: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised nodes s in [0, 1] (n_intervals even) and composite Simpson weights summing to 1."""
    s = np.linspace(0.0, 1.0, n_intervals + 1)
    w = np.ones(n_intervals + 1)
    w[1:-1:2] = 4.0
    w[2:-1:2] = 2.0
    w /= 3.0 * n_intervals
    s.setflags(write=False)
    w.setflags(write=False)
    return s, w


def _fast_piece(state: State, t0: float, T: float, hold: _Hold) -> State:
    tau_r, tau_l, params, schedule, h = hold
    x0, y0, th0, vx0, vy0, om0 = state
    c0, s0 = math.cos(th0), math.sin(th0)
    v0 = vx0 * c0 + vy0 * s0
    w = vx0 * s0 - vy0 * c0
    u_a, u_p = tau_r - tau_l, tau_r + tau_l
    k_a, k_p = _gains(params)
    n = 2 * max(1, int(math.ceil(T / h - 1e-9)))
    s, wts = _simpson_grid(n)
    tau = s * T
    m_const = _piece_mass(schedule, t0, T)
    if m_const is not None:
        g = 1.0 / m_const
        G = tau * g
        H = (0.5 * g) * tau * tau
        G1, H1 = T * g, 0.5 * g * T * T
    else:
        gi = 1.0 / schedule.mass_many(t0 + tau)
        dt = T / n
        G = np.empty_like(tau)
        G[0] = 0.0
        np.cumsum(0.5 * dt * (gi[1:] + gi[:-1]), out=G[1:])
        H = np.empty_like(tau)
        H[0] = 0.0
        np.cumsum(0.5 * dt * (G[1:] + G[:-1]), out=H[1:])
        # Euler-Maclaurin end correction of the trapezoid rule (G' = g): makes H fourth order
        H -= (dt * dt / 12.0) * (gi - gi[0])
        G1, H1 = float(G[-1]), float(H[-1])
    th = th0 + om0 * tau + (u_a * k_a) * H
    v = v0 + (u_p * k_p) * G
    c, sn = np.cos(th), np.sin(th)
    if w == 0.0:
        fx, fy = v * c, v * sn
    else:
        fx, fy = v * c + w * sn, v * sn - w * c
    x1 = x0 + T * float(wts @ fx)
    y1 = y0 + T * float(wts @ fy)
    th1 = th0 + om0 * T + u_a * k_a * H1
    om1 = om0 + u_a * k_a * G1
    v1 = v0 + u_p * k_p * G1
    c1, s1 = math.cos(th1), math.sin(th1)
    return (x1, y1, th1, v1 * c1 + w * s1, v1 * s1 - w * c1, om1)


class TorquePlant:
    """Model (1) driven by wheel torques held over each sample (the paper's physical plant).

    ``state`` reports theta wrapped to (-pi, pi]; ``theta_unwrapped`` keeps the continuous angle.
    An optional per-wheel torque clamp (``clamp_torque=True``) applies ``params.max_wheel_torque_nm``.
    """

    def __init__(
        self,
        params: RobotParams | None = None,
        mass: MassSchedule | None = None,
        state: State = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        t0: float = 0.0,
        *,
        method: Literal["fast", "rk4"] = "fast",
        h: float = 1e-3,
        clamp_torque: bool = False,
    ) -> None:
        if method not in ("fast", "rk4"):
            raise ValueError(f"method must be 'fast' or 'rk4', got {method!r}")
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"integration step h must be positive, got {h!r}")
        self.params = params if params is not None else RobotParams()
        self.mass = mass if mass is not None else MassSchedule.constant(self.params.mass_kg)
        self.method = method
        self.h = float(h)
        self.clamp_torque = clamp_torque
        self.reset(state, t0)

    def reset(self, state: State, t0: float = 0.0) -> None:
        self._x: State = _checked_state(state)
        self._t = float(t0)
        self._tau = WheelPair(0.0, 0.0)

    def step(self, tau_r: float, tau_l: float, T: float) -> State:
        """Hold (tau_r, tau_l) for T seconds; returns the new ``state``. Paper order: right first."""
        if not (math.isfinite(tau_r) and math.isfinite(tau_l)):
            raise ValueError(f"torques must be finite, got tau_r={tau_r!r}, tau_l={tau_l!r}")
        if not (math.isfinite(T) and T > 0):
            raise ValueError(f"sample length T must be positive, got {T!r}")
        if self.clamp_torque:
            lim = self.params.max_wheel_torque_nm
            tau_r = min(lim, max(-lim, tau_r))
            tau_l = min(lim, max(-lim, tau_l))
        self._x = integrate_zoh(self._x, tau_r, tau_l, self._t, T, self.params, self.mass, self.h, method=self.method)
        self._t += T
        self._tau = WheelPair(left=tau_l, right=tau_r)
        return self.state

    def step_inputs(self, u_a: float, u_p: float, T: float) -> State:
        """Same as :meth:`step` with the paper's inputs u_A = tau_r - tau_l, u_P = tau_r + tau_l."""
        return self.step(0.5 * (u_p + u_a), 0.5 * (u_p - u_a), T)

    @property
    def state(self) -> State:
        x, y, th, vx, vy, om = self._x
        return (x, y, wrap_angle(th), vx, vy, om)

    @property
    def theta_unwrapped(self) -> float:
        return self._x[2]

    @property
    def t(self) -> float:
        return self._t

    @property
    def applied_torques(self) -> WheelPair:
        """Torques applied over the last sample (after the optional clamp)."""
        return self._tau

    @property
    def wheel_speeds(self) -> WheelPair:
        """Ground speed of each wheel contact, v -/+ (D/2) omega (lateral slip ignored)."""
        v = longitudinal_speed(self._x)
        half = 0.5 * self.params.axle_distance_m * self._x[5]
        return WheelPair(left=v - half, right=v + half)

    @property
    def v(self) -> float:
        return longitudinal_speed(self._x)

    @property
    def lateral_speed(self) -> float:
        return lateral_speed(self._x)

    @property
    def mass_kg(self) -> float:
        return self.mass.mass_at(self._t)

    @property
    def alpha(self) -> float:
        return self.params.alpha_for_mass(self.mass_kg)

    @property
    def pi(self) -> float:
        return self.params.pi_for_mass(self.mass_kg)


# ------------------------------------------------------------------------------------------------
# ARCOS-like servo plant
# ------------------------------------------------------------------------------------------------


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
