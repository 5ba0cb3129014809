"""Time-scaling a finite path to the limits where it asks for more, and only there.

The path is re-timed by a rate sigma(tau) = d tau / dt (tau the nominal time): speeds scale by sigma,
tangential and turn accelerations by sigma^2 plus a term in d(sigma^2)/d tau. On a grid in tau:
the largest sigma each limit allows at each point, then forward and backward passes that bound
the slope of sigma^2 (so speeding up and slowing down respect the acceleration limits), after a
moving minimum followed by a moving average of the same
width on the pointwise bound (so a corner is slowed over a short stretch, not sample by sample), and
the smooth ramps from and to rest in time. If the sampled result still exceeds a limit the whole
construction is repeated with tighter margins.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..reference import Binding, RefSample, Trajectory, TrajectoryBase
from .base import ProfileLimits
from .profile import _T_RAMP_MIN, _smooth, _within, bounded_peaks

_DTAU = 0.01  # s of nominal time per grid step
_WINDOW_S = 1.0  # s of nominal time: width over which a corner's bound is spread
_DT = 0.01  # s, time grid of the rate profile
_MAX_GRID = 60_000  # grid points at most (a 10 min path at 10 ms)
_SMOOTH_S = 0.5  # s, moving average of the rate in time (continuous acceleration)


def _moving(a: np.ndarray, w: int, op: str) -> np.ndarray:
    """Centred moving min or mean over 2w+1 samples (the end values repeated beyond the ends)."""
    pad = np.concatenate([np.full(w, a[0]), a, np.full(w, a[-1])])
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * w + 1)
    out: np.ndarray = win.min(axis=1) if op == "min" else win.mean(axis=1)
    return out


def _rest_ramp(tau: np.ndarray, ramp_s: float) -> np.ndarray:
    """sigma^2 of the smooth 3u^2 - 2u^3 start from rest (rate 0 -> 1 over ramp_s) as a function of tau.

    Near rest sigma grows like tau^(2/3): the time to leave rest is finite and the acceleration
    starts from zero, which a sigma^2 smoothed in tau alone would not give.
    """
    u = np.linspace(0.0, 1.0, 201)
    tau_r = ramp_s * (u**3 - 0.5 * u**4)
    sig_r = _smooth(u)
    out: np.ndarray = np.interp(tau, tau_r, sig_r**2, right=1.0)
    return out


class ScaledPath(TrajectoryBase):
    """A finite nominal path slowed locally to ``limits``, from rest to rest.

    ``time_scale`` is the smallest rate (the slowest point relative to the nominal timing);
    ``binding`` says which limit asked for it and where; ``slowed`` lists the stretches driven
    slower than nominal (planned start and end time, the smallest rate there).
    """

    def __init__(self, base: Trajectory, limits: ProfileLimits, margin: float = 0.97) -> None:
        D = base.duration
        if D is None:
            raise ValueError("only a path that ends can be time-scaled locally")
        self._base = base
        self.limits = limits
        # 10 ms of nominal time, coarser on a very long path so the grid stays bounded
        tau = np.linspace(0.0, D, min(max(int(math.ceil(D / _DTAU)), 8), _MAX_GRID) + 1)
        dtau = tau[1] - tau[0]
        # the nominal demands inside (0, D): its steps from and to rest are what sigma replaces
        nom = base.sample_many(np.clip(tau, 1e-6, D - 1e-6))
        sp = np.hypot(nom[:, 3], nom[:, 4])
        om = nom[:, 5]
        dsp = np.abs(np.gradient(sp, dtau))
        dom = np.abs(np.gradient(om, dtau))
        w = max(1, int(round(0.5 * _WINDOW_S / dtau)))
        for attempt in range(8):
            m = margin * 0.9**attempt
            a, wa = m * limits.max_accel_m_s2, m * limits.max_turn_accel_rad_s2
            tiny = 1e-12
            # sigma^2 allowed pointwise: speed, turn rate, and half of each acceleration for the sigma^2 term
            caps = np.stack(
                [
                    np.ones_like(sp),
                    (m * limits.max_speed_m_s / np.maximum(sp, tiny)) ** 2,
                    (m * limits.max_turn_rate_rad_s / np.maximum(np.abs(om), tiny)) ** 2,
                    a / np.maximum(dsp, tiny),
                    wa / np.maximum(dom, tiny),
                ]
            )
            u = _moving(_moving(caps.min(axis=0), w, "min"), w, "mean")
            # the slope of sigma^2: (1/2) |d sigma^2/d tau| |v| <= a, the same for omega (where sigma^2 is at
            # its pointwise cap its slope is zero; between, the sampled check below has the last word)
            slope = 2.0 * np.minimum(a / np.maximum(sp, tiny), wa / np.maximum(np.abs(om), tiny)) * dtau
            u[0] = u[-1] = 0.0
            for i in range(1, len(u)):
                u[i] = min(u[i], u[i - 1] + slope[i - 1])
            for i in range(len(u) - 2, -1, -1):
                u[i] = min(u[i], u[i + 1] + slope[i + 1])
            # from and to rest: the smooth ramp in time (at the ramp's usual length for these limits)
            ramp = max(1.5 * float(sp.max()) / a, 1.5 * float(np.abs(om).max()) / wa, _T_RAMP_MIN)
            u = np.minimum(u, np.minimum(_rest_ramp(tau, ramp), _rest_ramp(D - tau, ramp)))
            sig = np.sqrt(np.maximum(u, 0.0))
            self._set(tau, sig)
            t_end = self._t[-1]
            if _within(bounded_peaks(self, float(t_end)), limits):
                break
        # what binds: the interior point with the lowest pointwise cap, and which limit sets it there
        cap = caps.min(axis=0)
        inner = np.where((tau > 0.0) & (tau < D), cap, np.inf)
        k = int(np.argmin(inner))
        self.time_scale = float(min(1.0, math.sqrt(cap[k])))
        names = ("speed", "turn_rate", "accel", "turn_accel")
        name = names[int(np.argmin(caps[1:, k]))]
        peak = {"speed": sp[k], "turn_rate": abs(om[k]), "accel": dsp[k], "turn_accel": dom[k]}[name]
        self.binding: Binding | None = None
        if self.time_scale < 0.999:
            self.binding = {
                "limit": name,
                "nominal_peak": float(peak),
                "limit_value": float(limits.of(name)),
                "at_nominal_s": float(tau[k]),
                "at_s": float(np.interp(tau[k], self._tau, self._t)),
                "scale": self.time_scale,
            }
        self.slowed = self._stretches()

    @property
    def base(self) -> Trajectory:
        return self._base

    def _set(self, tau: np.ndarray, sig: np.ndarray) -> None:
        """Time the rate profile, then smooth it in time so the acceleration has no steps.

        The rate is resampled on a uniform time grid, averaged over _SMOOTH_S (odd reflection at both
        ends), given a smooth envelope at the ends (zero rate and zero acceleration at rest), then
        scaled so the path's nominal time is covered exactly; tau is the exact integral of the
        piecewise-linear rate.
        """
        mid = np.maximum(0.5 * (sig[1:] + sig[:-1]), 1e-9)
        t_raw = np.concatenate([[0.0], np.cumsum(np.diff(tau) / mid)])
        n = min(max(int(math.ceil(t_raw[-1] / _DT)), 4), 4 * _MAX_GRID)
        t = np.linspace(0.0, t_raw[-1], n + 1)
        s = np.interp(t, t_raw, sig)
        w = max(1, int(round(0.5 * _SMOOTH_S / (t[1] - t[0]))))
        w = min(w, n // 2)
        pad = np.concatenate([-s[w:0:-1], s, -s[-2 : -w - 2 : -1]])
        s = np.convolve(pad, np.full(2 * w + 1, 1.0 / (2 * w + 1)), mode="valid")
        # odd reflection keeps zero rate at rest but not zero acceleration: a smooth envelope over the
        # first and last _SMOOTH_S starts and ends with zero acceleration too
        edge = np.minimum(t, t[-1] - t) / _SMOOTH_S
        s = np.maximum(s, 0.0) * _smooth(np.clip(edge, 0.0, 1.0))
        cover = float(np.sum(0.5 * (s[1:] + s[:-1]) * np.diff(t)))
        s *= tau[-1] / cover
        self._t = t
        self._sig = s
        self._tau = np.concatenate([[0.0], np.cumsum(0.5 * (s[1:] + s[:-1]) * np.diff(t))])
        self._tau[-1] = tau[-1]
        self.duration: float | None = float(t[-1])

    def _stretches(self) -> list[dict[str, float]]:
        """Where the path runs slower than 98 % of nominal, ramps from and to rest left out."""
        tau, t, sig = self._tau, self._t, self._sig
        inner = (tau > _WINDOW_S) & (tau < tau[-1] - _WINDOW_S)
        slow = inner & (sig < 0.98)
        out: list[dict[str, float]] = []
        i, n = 0, len(sig)
        while i < n:
            if slow[i]:
                j = i
                while j + 1 < n and slow[j + 1]:
                    j += 1
                out.append({"from_s": float(t[i]), "to_s": float(t[j]), "scale": float(sig[i : j + 1].min())})
                i = j + 1
            else:
                i += 1
        return out

    def warp(self, ts: Any) -> tuple[np.ndarray, np.ndarray]:
        """(tau, sigma) at times ts: sigma linear in t between grid points and tau its exact integral,
        so the sampled velocities are the derivatives of the sampled positions."""
        ts = np.asarray(ts, dtype=float)
        t, tau, sig = self._t, self._tau, self._sig
        i = np.clip(np.searchsorted(t, ts, side="right") - 1, 0, len(t) - 2)
        h = np.clip(ts - t[i], 0.0, None)
        dt = t[i + 1] - t[i]
        slope = (sig[i + 1] - sig[i]) / dt
        inside = ts < t[-1]
        s_t = np.where(inside, sig[i] + slope * np.minimum(h, dt), 0.0)
        tau_t = np.where(inside, tau[i] + sig[i] * h + 0.5 * slope * h * h, tau[-1])
        return np.where(ts <= 0.0, 0.0, tau_t), np.where(ts <= 0.0, 0.0, s_t)

    def sample(self, t: float) -> RefSample:
        return RefSample(*(float(v) for v in self._many(np.array([t]))[0]))

    def _many(self, ts: np.ndarray) -> np.ndarray:
        tau, sig = self.warp(ts)
        out: np.ndarray = self.base.sample_many(tau)
        out[:, 3:6] *= sig[:, None]
        return out
