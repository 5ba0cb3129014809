"""The smooth rest-to-rest time profile of a path, and the peaks a sampled reference asks for."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..reference import Binding, RefSample, Trajectory, TrajectoryBase
from .base import ProfileLimits

_CHECK_DT = 0.02  # s, grid on which a plan's limits are verified
_T_RAMP_MIN = 2.0  # s, shortest speed ramp: keeps the ramp lag (about T^2 a / 2) near the steady floor


def _peak_time(base: Trajectory, ts: np.ndarray, name: str) -> float:
    """Nominal time of the largest demand of one kind (speed, accel, turn_rate, turn_accel)."""
    arr = base.sample_many(ts)
    if len(arr) < 2:
        return 0.0
    if name in ("speed", "accel"):
        q = np.hypot(arr[:, 3], arr[:, 4])
    else:
        q = arr[:, 5]
    if name in ("accel", "turn_accel"):
        q = np.diff(q)
    return float(ts[int(np.argmax(np.abs(q)))])


def _smooth(u: Any) -> Any:
    """3u^2 - 2u^3: the ramp shape (zero slope at both ends, so acceleration is continuous)."""
    return u * u * (3.0 - 2.0 * u)


def _peaks(arr: np.ndarray, dt: float) -> dict[str, float]:
    """Peak speed, |d speed/dt|, |omega|, |d omega/dt| of a sampled reference (rows from sample_many)."""
    if len(arr) < 2:
        return {"speed": 0.0, "accel": 0.0, "turn_rate": 0.0, "turn_accel": 0.0}
    sp = np.hypot(arr[:, 3], arr[:, 4])
    om = arr[:, 5]
    return {
        "speed": float(sp.max()),
        "accel": float(np.abs(np.diff(sp)).max() / dt),
        "turn_rate": float(np.abs(om).max()),
        "turn_accel": float(np.abs(np.diff(om)).max() / dt),
    }


def reference_peaks(traj: Trajectory, t_end: float | None = None, dt: float = _CHECK_DT) -> dict[str, float]:
    """Peaks of a built trajectory over [0, t_end] (default: its duration, or 120 s when endless)."""
    end = t_end if t_end is not None else (traj.duration if traj.duration is not None else 120.0)
    ts = np.arange(0.0, end + dt, dt)
    return _peaks(traj.sample_many(ts), dt)


#: samples per scan at most: a 10^5 m line at 0.01 m/s would otherwise be 5 * 10^8 samples
_MAX_SAMPLES = 100_000
_DENSE_S = 600.0  # s at each end of a long plan still checked on the fine grid (its ramps are there)


def bounded_peaks(traj: Trajectory, end: float) -> dict[str, float]:
    """:func:`reference_peaks` over [0, end] with a bounded number of samples: the first and last
    _DENSE_S on the fine grid, a long middle more coarsely."""
    if end <= 2.0 * _DENSE_S + _CHECK_DT:
        return reference_peaks(traj, end)
    parts = [
        _peaks(traj.sample_many(np.arange(0.0, _DENSE_S, _CHECK_DT)), _CHECK_DT),
        _peaks(traj.sample_many(np.arange(end - _DENSE_S, end + _CHECK_DT, _CHECK_DT)), _CHECK_DT),
    ]
    dt = max(_CHECK_DT, end / _MAX_SAMPLES)
    parts.append(_peaks(traj.sample_many(np.arange(_DENSE_S, end - _DENSE_S, dt)), dt))
    return {k: max(p[k] for p in parts) for k in parts[0]}


def _within(p: dict[str, float], lim: ProfileLimits, slack: float = 1.0 + 1e-6) -> bool:
    return (
        p["speed"] <= lim.max_speed_m_s * slack
        and p["accel"] <= lim.max_accel_m_s2 * slack
        and p["turn_rate"] <= lim.max_turn_rate_rad_s * slack
        and p["turn_accel"] <= lim.max_turn_accel_rad_s2 * slack
    )


class ProfiledTrajectory(TrajectoryBase):
    """A nominal path re-timed: tau(t) with d tau/dt = sigma(t) rising 0 -> c, cruise c, falling to 0.

    Position is the nominal path's at tau; velocities scale by sigma. sigma follows 3u^2 - 2u^3
    over ``ramp_s``, so speed and acceleration are continuous and the reference starts and ends
    at rest. ``c`` <= 1 slows the whole path when the nominal one is faster than the limits allow.
    """

    def __init__(self, base: Trajectory, limits: ProfileLimits) -> None:
        self._base = base
        self.limits = limits
        D = base.duration
        horizon = D if D is not None else 120.0
        dt = max(_CHECK_DT, horizon / _MAX_SAMPLES)  # a very long path is scanned more coarsely
        # the nominal path's own cruise demands (inside (0, D): its start/end steps are what the ramps replace)
        ts = np.arange(dt, horizon - dt, dt) if D is not None else np.arange(0.0, horizon + dt, dt)
        nom = _peaks(base.sample_many(ts if len(ts) > 1 else np.array([0.5 * horizon])), dt)
        v_pk, w_pk = nom["speed"], nom["turn_rate"]
        # the time scale each limit allows (speeds scale with c, accelerations with c^2)
        allow = {
            "speed": (limits.max_speed_m_s / v_pk) if v_pk > 0 else math.inf,
            "turn_rate": (limits.max_turn_rate_rad_s / w_pk) if w_pk > 0 else math.inf,
            "accel": math.sqrt(limits.max_accel_m_s2 / nom["accel"]) if nom["accel"] > 0 else math.inf,
            "turn_accel": math.sqrt(limits.max_turn_accel_rad_s2 / nom["turn_accel"])
            if nom["turn_accel"] > 0
            else math.inf,
        }
        c = min(1.0, *allow.values())
        #: what slowed the path: the limit, the nominal demand, the limit's value and where (nominal time)
        self.binding: Binding | None = None
        name = min(allow, key=lambda n: allow[n])
        if allow[name] < 1.0:
            self.binding = {
                "limit": name,
                "nominal_peak": nom[name],
                "limit_value": limits.of(name),
                "at_nominal_s": _peak_time(base, ts, name),
                "scale": allow[name],
            }
        # the 3u^2 - 2u^3 ramp peaks at 1.5 x its mean slope
        k = max(1.5 * v_pk / limits.max_accel_m_s2, 1.5 * w_pk / limits.max_turn_accel_rad_s2, 1e-9)
        for _ in range(30):
            self._set(c, max(k * c, _T_RAMP_MIN), D)
            if self.duration is None:
                check_end = self._t1 + min(horizon, 60.0)
            else:
                check_end = self.duration
            if _within(bounded_peaks(self, check_end), limits) or v_pk == 0.0:
                break
            k *= 1.2
            c *= 0.97
        self.time_scale = self.c

    @property
    def base(self) -> Trajectory:
        return self._base

    def _set(self, c: float, ramp: float, D: float | None) -> None:
        if D is not None and c * ramp > D:
            # too short to reach cruise: lower the peak (ramp length scales with it, floor _T_RAMP_MIN)
            frac = D / (c * ramp)
            c2, ramp2 = c * math.sqrt(frac), ramp * math.sqrt(frac)
            if ramp2 < _T_RAMP_MIN:
                ramp2 = _T_RAMP_MIN
                c2 = D / ramp2
            c, ramp = c2, ramp2
        self.c = c
        self.ramp_s = ramp
        self._t1 = ramp  # end of the up-ramp
        self._tau1 = 0.5 * c * ramp  # nominal time it covers
        if D is None:
            self._t2 = math.inf
            self.duration: float | None = None
        else:
            self._t2 = self._t1 + max(D - 2.0 * self._tau1, 0.0) / c
            self.duration = self._t2 + ramp
        self._D = D

    def warp(self, t: Any) -> tuple[np.ndarray, np.ndarray]:
        """(tau, sigma) at times t (arrays)."""
        t = np.asarray(t, dtype=float)
        c, R, t1, t2, tau1 = self.c, self.ramp_s, self._t1, self._t2, self._tau1
        u1 = np.clip(t / R, 0.0, 1.0)
        tau_up = c * R * (u1**3 - 0.5 * u1**4)
        sig_up = c * _smooth(u1)
        tau_cr = tau1 + c * (t - t1)
        if self._D is None:
            tau_dn = sig_dn = np.zeros_like(t)
            end = np.zeros_like(t, dtype=bool)
        else:
            u2 = np.clip((t - t2) / R, 0.0, 1.0)
            tau_dn = tau1 + c * (t2 - t1) + c * R * (u2 - u2**3 + 0.5 * u2**4)
            sig_dn = c * (1.0 - _smooth(u2))
            end = t >= t2 + R
        tau = np.select(
            [t <= 0.0, t < t1, t < t2, ~end],
            [0.0, tau_up, tau_cr, tau_dn],
            self._D if self._D is not None else 0.0,
        )
        sig = np.select([t <= 0.0, t < t1, t < t2, ~end], [0.0, sig_up, c, sig_dn], 0.0)
        if self._D is not None:
            tau = np.minimum(tau, self._D)
        return tau, sig

    def sample(self, t: float) -> RefSample:
        tau, sig = self.warp(np.array([t]))
        r = self.base.sample(float(tau[0]))
        s = float(sig[0])
        return RefSample(r.x, r.y, r.theta, r.vx * s, r.vy * s, r.omega * s)

    def _many(self, ts: np.ndarray) -> np.ndarray:
        tau, sig = self.warp(ts)
        out: np.ndarray = self.base.sample_many(tau)
        out[:, 3:6] *= sig[:, None]
        return out
