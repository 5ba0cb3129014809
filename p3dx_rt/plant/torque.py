"""The torque plant: what the paper controls.

`TorquePlant` holds the wheel torques constant (zero-order hold) over each sample, the payload mass
following a `MassSchedule`. It has two integrators:

- ``"rk4"``: the reference, classical RK4 at 1 ms on plain floats (slow: ~1200 RHS calls/sample);
- ``"fast"``: uses the structure of (1). With v = vx cos(th) + vy sin(th) and
  w = vx sin(th) - vy cos(th), model (1) gives dv/dt = pi(t) u_P, dw/dt = 0 and
  d(omega)/dt = alpha(t) u_A. Both alpha and pi are proportional to 1/m(t), so with
  G(t) = integral of 1/m and H(t) = integral of G, omega, theta and v are known in closed form on a
  sub-grid, and only x and y need quadrature (composite Simpson, vectorised with numpy).
  For a constant mass G and H are exact (t/m, t^2/(2m)); for a time-varying mass they are cumulative
  trapezoid sums, whose error is proportional to d^2(1/m)/dt^2 and negligible for ramps.

The servo plant (`servo`) runs model (1) under a PI loop with the same gains (`_gains`).
"""

from __future__ import annotations

import math
from functools import lru_cache, partial
from itertools import pairwise
from typing import Literal, NamedTuple

import numpy as np

from ..model import State, lateral_speed, longitudinal_speed, rk4_step, wrap_angle
from ..params import MassSchedule, RobotParams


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
