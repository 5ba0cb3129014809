"""Batch parameter identification on the controller's discrete model (pure numpy, no I/O).

Two fits, chosen by what the data contains:

- **torque** (the inputs u_A, u_P are known, e.g. a simulator run): rows 4-6 of model (4) in the
  form the invariants of model (1) give under a zero-order hold, on the signed speed v:

      omega(k+1) - omega(k) = T_k alpha u_A(k)          v(k+1) - v(k) = T_k pi u_P(k)

  Ordinary least squares, one scalar each, so alpha = D/(2 I r) and pi = 1/(m r), hence
  m = 1/(pi r) and I = D/(2 alpha r). On the ZOH plant both rows are exact; the residual is then
  the sensor noise. Intervals use a Newey-West (HAC) variance, because differencing a noisy speed
  makes neighbouring residuals correlated and the plain OLS formula would be too optimistic.
- **servo** (only velocity set-points go in, e.g. a recording of the service driving ARCOS): per
  axis, the set-point is delayed by a dead time L, scaled by a static gain K, rate-limited at an
  acceleration limit a (the firmware's ramp), and followed by a first-order lag tau (the wheel
  servo). Nonlinear least squares (Levenberg-Marquardt, finite-difference Jacobian) on the measured
  speeds. The payload's mass only shows through tau and the lag; m and I themselves are not
  identifiable from velocity set-points: the firmware's servo absorbs the force that a mass change
  needs, so no measured quantity is proportional to 1/m.

"Excited" means the regressors carry information throughout the run, not only in a start-up
transient: a constant-speed circle needs no torque on model (1), so after settling u_A, u_P -> 0
and the data say nothing about alpha or pi however long the run is.

Size: over 500 lines because both fits, their shared interval estimates (HAC variance,
Levenberg-Marquardt with its Jacobian) and the excitation tests belong to one model of the data.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "Z95",
    "LinearFit",
    "TorqueFit",
    "AxisFit",
    "ServoFit",
    "IdentifyError",
    "linear_ls",
    "participation",
    "fit_torque",
    "simulate_servo_axis",
    "fit_servo_axis",
    "fit_servo",
    "EXCITE_ADVICE_TORQUE",
    "EXCITE_ADVICE_SERVO",
]

#: two-sided 95 % normal quantile
Z95 = 1.959963984540054

#: below this many informative samples (participation ratio) a regressor is "a transient only"
MIN_INFORMATIVE = 20.0

EXCITE_ADVICE_TORQUE = (
    "drive a run whose speed and curvature keep changing, e.g. `p3dx-rt simulate --trajectory excite "
    "--record FILE` (a constant-speed circle needs no torque once settled, so it carries no information)"
)
EXCITE_ADVICE_SERVO = (
    "drive the excitation trajectory on the robot (`p3dx-rt client --robot ID excite --duration 120`) "
    "while recording, so that both VEL and RVEL keep stepping"
)


class IdentifyError(ValueError):
    """The data cannot be fitted (too few samples, no input, non-finite values); says why."""


@dataclass(frozen=True)
class LinearFit:
    """theta of y = Phi theta with its HAC covariance, residuals and sample count."""

    theta: np.ndarray
    cov: np.ndarray
    residuals: np.ndarray
    samples: int

    @property
    def ci95(self) -> np.ndarray:
        return Z95 * np.sqrt(np.maximum(np.diag(self.cov), 0.0))

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals**2))) if self.residuals.size else math.nan


def linear_ls(phi: np.ndarray, y: np.ndarray, *, hac_lags: int = 3) -> LinearFit:
    """OLS with a Newey-West (Bartlett kernel) covariance over ``hac_lags`` lags.

    ``phi`` is (n, p) or (n,). The HAC covariance stays valid when the residuals are correlated,
    as they are for differenced noisy measurements (MA(1)); with white residuals it reduces to the
    usual sigma^2 (Phi'Phi)^-1 up to the small-sample factor.
    """
    x = np.asarray(phi, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    yv = np.asarray(y, dtype=float).ravel()
    n, p = x.shape
    if yv.size != n:
        raise IdentifyError(f"regressor has {n} rows but the response has {yv.size}")
    if n <= p + 1:
        raise IdentifyError(f"{n} samples are too few to fit {p} parameter(s)")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(yv))):
        raise IdentifyError("non-finite values in the data")
    xtx = x.T @ x
    if np.linalg.cond(xtx) > 1e14 or not np.any(xtx):
        raise IdentifyError("the regressor is zero or degenerate: the input never moved")
    theta = np.linalg.solve(xtx, x.T @ yv)
    e = yv - x @ theta
    g = x * e[:, None]
    s = g.T @ g
    for lag in range(1, min(hac_lags, n - 1) + 1):
        w = 1.0 - lag / (hac_lags + 1.0)
        gl = g[lag:].T @ g[:-lag]
        s += w * (gl + gl.T)
    inv = np.linalg.inv(xtx)
    cov = inv @ s @ inv * (n / (n - p))
    return LinearFit(theta, cov, e, n)


def participation(phi: np.ndarray) -> float:
    """Effective number of samples carrying the regressor's energy, (sum phi^2)^2 / sum phi^4.

    n for a constant-magnitude signal, about 2n/3 for a sinusoid, about 1 for one impulse: a
    start-up transient followed by silence scores low however long the run is.
    """
    p2 = np.asarray(phi, dtype=float) ** 2
    s4 = float(np.sum(p2**2))
    return float(np.sum(p2)) ** 2 / s4 if s4 > 0 else 0.0


# ---------------------------------------------------------------------------------------------
# torque model


@dataclass(frozen=True)
class TorqueFit:
    """alpha, pi and the m, I they imply, each with a 95 % half-width; the fit's quality."""

    alpha: float
    alpha_ci95: float
    pi: float
    pi_ci95: float
    m_kg: float
    m_kg_ci95: float
    I_kg_m2: float
    I_kg_m2_ci95: float
    residual: float
    rms_omega_rad_s: float
    rms_v_m_s: float
    samples: int
    informative_A: float
    informative_P: float
    late_rel_ci_alpha: float
    late_rel_ci_pi: float
    excited: bool
    notes: list[str] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        """Exactly the keys of ``p3dx-rt identify --json`` for the torque model."""
        return {
            "model": "torque",
            "m_kg": self.m_kg,
            "m_kg_ci95": self.m_kg_ci95,
            "I_kg_m2": self.I_kg_m2,
            "I_kg_m2_ci95": self.I_kg_m2_ci95,
            "alpha": self.alpha,
            "alpha_ci95": self.alpha_ci95,
            "pi": self.pi,
            "pi_ci95": self.pi_ci95,
            "residual": self.residual,
            "excited": self.excited,
            "samples": self.samples,
        }


def _steps(t: np.ndarray, max_gap_factor: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """Indices k with a regular step k -> k+1, and the step lengths."""
    dt = np.diff(t)
    if dt.size == 0:
        return np.zeros(0, dtype=int), dt
    med = float(np.median(dt[dt > 0])) if np.any(dt > 0) else 0.0
    ok = (dt > 0) & (dt <= max_gap_factor * med)
    return np.nonzero(ok)[0], dt


def fit_torque(
    t: Sequence[float],
    v: Sequence[float],
    omega: Sequence[float],
    u_a: Sequence[float],
    u_p: Sequence[float],
    *,
    wheel_radius_m: float,
    axle_distance_m: float,
    hac_lags: int = 3,
    max_rel_ci_alpha: float = 0.10,
    max_rel_ci_pi: float = 0.05,
) -> TorqueFit:
    """Fit alpha and pi from sampled speeds and the held inputs (u(k) acts over [t_k, t_k+1]).

    A sample gap (more than 1.5 median periods) breaks the difference there; non-finite rows are
    dropped with their neighbours. ``excited`` needs both regressors informative over at least
    ``MIN_INFORMATIVE`` samples and both relative intervals below the given fractions.
    """
    if not (wheel_radius_m > 0 and axle_distance_m > 0):
        raise IdentifyError("wheel radius and axle distance must be positive")
    arr = [np.asarray(a, dtype=float).ravel() for a in (t, v, omega, u_a, u_p)]
    n = arr[0].size
    if any(a.size != n for a in arr):
        raise IdentifyError("t, v, omega, u_A and u_P must have the same length")
    tt, vv, ww, ua, up = arr
    good = np.all(np.isfinite(np.vstack(arr)), axis=0)
    idx, dt = _steps(tt)
    idx = idx[good[idx] & good[idx + 1]]
    if idx.size < 10:
        raise IdentifyError(f"only {idx.size} usable sample steps (need at least 10)")
    h = dt[idx]
    y_w, x_w = ww[idx + 1] - ww[idx], h * ua[idx]
    y_v, x_v = vv[idx + 1] - vv[idx], h * up[idx]
    notes: list[str] = []
    fa = linear_ls(x_w, y_w, hac_lags=hac_lags)
    fp = linear_ls(x_v, y_v, hac_lags=hac_lags)
    alpha, a_ci = float(fa.theta[0]), float(fa.ci95[0])
    pi, p_ci = float(fp.theta[0]), float(fp.ci95[0])
    if not (alpha > 0 and pi > 0):
        raise IdentifyError(
            f"fitted alpha = {alpha:.4g}, pi = {pi:.4g}: not positive, so the data do not "
            "follow the torque model (wrong inputs, or the inputs are not torques)"
        )
    r = wheel_radius_m
    m = 1.0 / (pi * r)
    inertia = axle_distance_m / (2.0 * alpha * r)

    def var_y(y: np.ndarray) -> float:
        return float(np.sum(y**2))

    frac = [float(np.sum(f.residuals**2)) / var_y(y) if var_y(y) > 0 else 1.0 for f, y in ((fa, y_w), (fp, y_v))]
    residual = math.sqrt(0.5 * (frac[0] + frac[1]))
    inf_a, inf_p = participation(x_w), participation(x_v)
    rel_a, rel_p = a_ci / alpha, p_ci / pi
    # Persistent excitation: the second half of the run alone must still pin both parameters down,
    # which a start-up transient followed by a settled circle cannot do.
    late = slice(idx.size // 2, None)
    try:
        la = linear_ls(x_w[late], y_w[late], hac_lags=hac_lags)
        lp = linear_ls(x_v[late], y_v[late], hac_lags=hac_lags)
        late_a = float(la.ci95[0]) / alpha
        late_p = float(lp.ci95[0]) / pi
    except IdentifyError:
        late_a = late_p = math.inf
    excited = max(rel_a, late_a) <= max_rel_ci_alpha and max(rel_p, late_p) <= max_rel_ci_pi
    for name, rel, lrel, lim in (("alpha", rel_a, late_a, max_rel_ci_alpha), ("pi", rel_p, late_p, max_rel_ci_pi)):
        if rel > lim:
            notes.append(f"{name}'s 95 % interval is {100 * rel:.0f} % of the estimate (wanted <= {100 * lim:.0f} %)")
        elif lrel > lim:
            notes.append(
                f"{name} is determined only by the first half of the run (a transient): from the second "
                f"half alone its interval would be {100 * lrel:.3g} % (wanted <= {100 * lim:.0f} %)"
            )
    if not excited:
        notes.append("not exciting enough: " + EXCITE_ADVICE_TORQUE)
    return TorqueFit(
        alpha=alpha,
        alpha_ci95=a_ci,
        pi=pi,
        pi_ci95=p_ci,
        m_kg=m,
        m_kg_ci95=m * rel_p,
        I_kg_m2=inertia,
        I_kg_m2_ci95=inertia * rel_a,
        residual=residual,
        rms_omega_rad_s=fa.rms,
        rms_v_m_s=fp.rms,
        samples=int(idx.size),
        informative_A=inf_a,
        informative_P=inf_p,
        late_rel_ci_alpha=late_a,
        late_rel_ci_pi=late_p,
        excited=bool(excited),
        notes=notes,
    )


# ---------------------------------------------------------------------------------------------
# velocity-servo model

#: fine simulation step of the servo model (s)
SERVO_DT = 0.005


@dataclass(frozen=True)
class AxisFit:
    """One axis of the servo model: y = lag_tau( ramp_a( K u(t - L) ) )."""

    axis: str
    gain: float
    gain_ci95: float
    tau_s: float
    tau_s_ci95: float
    dead_time_s: float
    dead_time_s_ci95: float
    accel: float
    accel_ci95: float
    rms: float
    samples: int
    informative: float
    converged: bool


@dataclass(frozen=True)
class ServoFit:
    v: AxisFit
    w: AxisFit
    dead_time_s: float
    dead_time_s_ci95: float
    residual: float
    samples: int
    excited: bool
    notes: list[str] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        """Exactly the keys of ``p3dx-rt identify --json`` for the servo model."""
        return {
            "model": "servo",
            "v_gain": self.v.gain,
            "v_gain_ci95": self.v.gain_ci95,
            "v_tau_s": self.v.tau_s,
            "v_tau_s_ci95": self.v.tau_s_ci95,
            "w_gain": self.w.gain,
            "w_gain_ci95": self.w.gain_ci95,
            "w_tau_s": self.w.tau_s,
            "w_tau_s_ci95": self.w.tau_s_ci95,
            "dead_time_s": self.dead_time_s,
            "dead_time_s_ci95": self.dead_time_s_ci95,
            "residual": self.residual,
            "excited": self.excited,
            "samples": self.samples,
        }


def _zoh_integral(tc: np.ndarray, uc: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Integral from tc[0] to tq of the zero-order-hold signal (tc, uc), held at both ends."""
    seg = np.diff(tc) * uc[:-1]
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k = np.clip(np.searchsorted(tc, tq, side="right") - 1, 0, tc.size - 1)
    return np.asarray(cum[k] + (tq - tc[k]) * uc[k])


def simulate_servo_axis(
    cmd_t: np.ndarray,
    cmd_u: np.ndarray,
    t_out: np.ndarray,
    *,
    gain: float,
    tau: float,
    dead_time: float,
    accel: float,
    y0: float,
    dt: float = SERVO_DT,
) -> np.ndarray:
    """The servo model's speed at ``t_out`` for the held command (cmd_t, cmd_u), from rest at y0.

    The command is averaged over each fine step (exact for a ZOH input), so the output is
    continuous in the dead time too, which the finite-difference Jacobian needs.
    """
    t0, t1 = float(t_out[0]), float(t_out[-1])
    n = max(2, int(math.ceil((t1 - t0) / dt)) + 1)
    grid = t0 + dt * np.arange(n)
    a = _zoh_integral(cmd_t, cmd_u, grid - dead_time)
    target = gain * np.diff(a, append=a[-1] + dt * cmd_u[-1]) / dt
    step = accel * dt
    decay = math.exp(-dt / tau) if tau > 0 else 0.0
    s = y = y0
    out = np.empty(n)
    for j in range(n):
        out[j] = y
        d = target[j] - s
        s += step if d > step else (-step if d < -step else d)
        y = s + (y - s) * decay
    return np.asarray(np.interp(t_out, grid, out))


def _lm(
    fun: Any,
    p0: np.ndarray,
    *,
    lo: np.ndarray,
    hi: np.ndarray,
    iters: int = 100,
    rel_step: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Box-bounded Levenberg-Marquardt; returns (p, residuals, Jacobian at p, converged)."""
    p = np.clip(np.asarray(p0, dtype=float), lo, hi)
    r = fun(p)
    cost = float(r @ r)
    lam = 1e-3
    converged = False

    def jac(pv: np.ndarray, rv: np.ndarray) -> np.ndarray:
        j = np.empty((rv.size, pv.size))
        for i in range(pv.size):
            h = rel_step * max(abs(pv[i]), 1e-3)
            q = pv.copy()
            q[i] = pv[i] + h if pv[i] + h <= hi[i] else pv[i] - h
            j[:, i] = (fun(q) - rv) / (q[i] - pv[i])
        return j

    jm = jac(p, r)
    for _ in range(iters):
        a = jm.T @ jm
        g = jm.T @ r
        improved = False
        for _try in range(8):
            step = np.linalg.solve(a + lam * np.diag(np.diag(a) + 1e-12), -g)
            q = np.clip(p + step, lo, hi)
            rq = fun(q)
            cq = float(rq @ rq)
            if cq < cost:
                done = cost - cq <= 1e-10 * cost or np.all(np.abs(q - p) <= 1e-7 * (np.abs(p) + 1e-6))
                p, r, cost = q, rq, cq
                lam = max(lam / 3.0, 1e-9)
                improved = True
                break
            lam *= 4.0
        if not improved:
            converged = True
            break
        jm = jac(p, r)
        if done:
            converged = True
            break
    return p, r, jm, converged


def _segments(t: np.ndarray, max_gap_s: float) -> list[np.ndarray]:
    """Index arrays of the runs of ``t`` without a gap longer than ``max_gap_s``."""
    if t.size == 0:
        return []
    cut = np.nonzero(np.diff(t) > max_gap_s)[0] + 1
    return [s for s in np.split(np.arange(t.size), cut) if s.size >= 5]


def fit_servo_axis(
    cmd_t: Sequence[float],
    cmd_u: Sequence[float],
    meas_t: Sequence[float],
    meas_y: Sequence[float],
    *,
    axis: str,
    accel_guess: float,
    max_gap_s: float = 1.0,
    hac_lags: int = 3,
) -> AxisFit:
    """Fit (K, tau, L, a) of one axis; every contiguous stretch starts from its first measurement."""
    ct = np.asarray(cmd_t, dtype=float).ravel()
    cu = np.asarray(cmd_u, dtype=float).ravel()
    mt = np.asarray(meas_t, dtype=float).ravel()
    my = np.asarray(meas_y, dtype=float).ravel()
    if ct.size != cu.size or mt.size != my.size:
        raise IdentifyError(f"{axis}: times and values differ in length")
    keep = np.isfinite(ct) & np.isfinite(cu)
    ct, cu = ct[keep], cu[keep]
    keep = np.isfinite(mt) & np.isfinite(my)
    mt, my = mt[keep], my[keep]
    if ct.size < 3:
        raise IdentifyError(f"{axis}: fewer than 3 set-points in the data")
    order = np.argsort(ct, kind="stable")
    ct, cu = ct[order], cu[order]
    order = np.argsort(mt, kind="stable")
    mt, my = mt[order], my[order]
    inside = (mt >= ct[0]) & (mt <= ct[-1] + 1.0)
    mt, my = mt[inside], my[inside]
    segs = _segments(mt, max_gap_s)
    n = int(sum(s.size - 1 for s in segs))
    if n < 20:
        raise IdentifyError(f"{axis}: only {n} measured speeds overlap the set-points (need at least 20)")
    if float(np.ptp(cu)) <= 0.0:
        raise IdentifyError(f"{axis}: the set-point never changes, so nothing can be fitted")

    def resid(p: np.ndarray) -> np.ndarray:
        k, ltau, dead, lacc = p
        out = []
        for s in segs:
            ys = simulate_servo_axis(
                ct, cu, mt[s], gain=k, tau=math.exp(ltau), dead_time=dead, accel=math.exp(lacc), y0=float(my[s[0]])
            )
            out.append(ys[1:] - my[s[1:]])
        return np.concatenate(out)

    lo = np.array([0.2, math.log(1e-3), 0.0, math.log(1e-3)])
    hi = np.array([5.0, math.log(5.0), 1.0, math.log(100.0)])
    best: tuple[float, Any] | None = None
    for tau0 in (0.05, 0.3):
        p0 = np.array([1.0, math.log(tau0), 0.02, math.log(accel_guess)])
        res = _lm(resid, p0, lo=lo, hi=hi)
        c = float(res[1] @ res[1])
        if best is None or c < best[0]:
            best = (c, res)
    assert best is not None
    p, r, jm, converged = best[1]
    # HAC covariance of the linearised problem: the residuals of a sampled servo are correlated
    jtj = jm.T @ jm
    g = jm * r[:, None]
    s = g.T @ g
    for lag in range(1, min(hac_lags, r.size - 1) + 1):
        w = 1.0 - lag / (hac_lags + 1.0)
        gl = g[lag:].T @ g[:-lag]
        s += w * (gl + gl.T)
    # a parameter held at its bound (typically a dead time of 0) is fixed for the covariance:
    # its interval is reported as unknown (NaN) rather than read off a one-sided Jacobian
    free = (p > lo + 1e-9) & (p < hi - 1e-9)
    sd = np.full(p.size, math.nan)
    if np.any(free):
        inv = np.linalg.pinv(jtj[np.ix_(free, free)])
        cov = inv @ s[np.ix_(free, free)] @ inv * (r.size / max(1, r.size - int(free.sum())))
        sd[free] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    tau, acc = math.exp(p[1]), math.exp(p[3])
    return AxisFit(
        axis=axis,
        gain=float(p[0]),
        gain_ci95=float(Z95 * sd[0]),
        tau_s=tau,
        tau_s_ci95=float(Z95 * sd[1] * tau),  # delta method through the log
        dead_time_s=float(p[2]),
        dead_time_s_ci95=float(Z95 * sd[2]),
        accel=acc,
        accel_ci95=float(Z95 * sd[3] * acc),
        rms=float(np.sqrt(np.mean(r**2))),
        samples=int(r.size),
        informative=participation(np.diff(cu)),
        converged=bool(converged),
    )


def fit_servo(
    cmd_t: Sequence[float],
    cmd_v: Sequence[float],
    cmd_w: Sequence[float],
    meas_t: Sequence[float],
    meas_v: Sequence[float],
    meas_w: Sequence[float],
    *,
    accel_guess_v: float = 0.3,
    accel_guess_w: float = math.radians(100.0),
    max_rel_ci_tau: float = 0.5,
    min_steps: float = MIN_INFORMATIVE,
) -> ServoFit:
    """Both axes; the dead time is the inverse-variance mean of the two axes' (one link, one delay)."""
    fv = fit_servo_axis(cmd_t, cmd_v, meas_t, meas_v, axis="v", accel_guess=accel_guess_v)
    fw = fit_servo_axis(cmd_t, cmd_w, meas_t, meas_w, axis="w", accel_guess=accel_guess_w)
    known = [f for f in (fv, fw) if math.isfinite(f.dead_time_s_ci95) and f.dead_time_s_ci95 > 0]
    if known:
        wts = [1.0 / f.dead_time_s_ci95**2 for f in known]
        dead = sum(w * f.dead_time_s for w, f in zip(wts, known, strict=True)) / sum(wts)
        dead_ci = 1.0 / math.sqrt(sum(wts))
    else:
        dead, dead_ci = 0.5 * (fv.dead_time_s + fw.dead_time_s), math.nan
    yv = np.asarray(meas_v, dtype=float)
    yw = np.asarray(meas_w, dtype=float)
    sv, sw = float(np.nanstd(yv)), float(np.nanstd(yw))
    frac = [(f.rms / s) ** 2 if s > 0 else 1.0 for f, s in ((fv, sv), (fw, sw))]
    residual = math.sqrt(0.5 * sum(frac))
    notes: list[str] = []
    excited = True
    for f, unit in ((fv, "m/s"), (fw, "rad/s")):
        rel = f.tau_s_ci95 / f.tau_s if f.tau_s > 0 and math.isfinite(f.tau_s_ci95) else math.inf
        if f.informative < min_steps:
            excited = False
            notes.append(f"{f.axis}: the set-point changed substantially only ~{f.informative:.0f} times")
        if rel > max_rel_ci_tau:
            excited = False
            notes.append(f"{f.axis}: tau's 95 % interval is {100 * rel:.0f} % of the estimate")
        if not f.converged:
            notes.append(f"{f.axis}: the fit stopped at its iteration limit")
        if not math.isfinite(f.dead_time_s_ci95):
            notes.append(
                f"{f.axis}: the dead time sits at its bound ({f.dead_time_s:g} s): shorter than the data "
                "resolve, so no interval is given"
            )
        del unit
    notes.append(
        "m and I are not identifiable from velocity set-points: the firmware's servo absorbs the force a "
        "payload needs; only the servo's lag (tau) shows the payload"
    )
    if not excited:
        notes.append("not exciting enough: " + EXCITE_ADVICE_SERVO)
    return ServoFit(
        v=fv,
        w=fw,
        dead_time_s=float(dead),
        dead_time_s_ci95=float(dead_ci),
        residual=residual,
        samples=fv.samples + fw.samples,
        excited=excited,
        notes=notes,
    )
