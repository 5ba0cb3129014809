"""Discrete-time sliding-mode adaptive controller of the Pioneer 3-DX (Filipescu et al., IFAC 2008).

Implemented from the *corrected* equations (docs/controller.md lists every erratum of the printed
paper). One call of :meth:`SlidingModeController.step` is one sample k, computed in the fixed order
of the notes: errors, input-free predictions, the three desired velocity vectors, the angular
surface S_A, the linear surfaces S_P and St_P, both RLS updates, the compensation input, the
angular and linear inputs (robust or estimate branch), and the wheel torques.

The step uses plain floats and the ``math`` module only: it is the real-time hot path.

Size: over 500 lines because the configuration with its presets, the desired-heading law and the
step (its one-line helpers written out, once per tick) are read together against docs/controller.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from p3dx_rt.model import wrap_angle
from p3dx_rt.rls import ScalarRLS

_fmod = math.fmod
_PI = math.pi
_TWO_PI = 2.0 * math.pi

__all__ = [
    "ControllerConfig",
    "ControlOutput",
    "SlidingModeController",
    "PresetName",
    "PRESETS",
    "state_vector",
]

PresetName = Literal["paper", "tuned", "arcos"]


def state_vector(x: float, y: float, theta: float, v: float, omega: float) -> tuple[float, ...]:
    """The controller's x = (x, y, theta, vx, vy, omega) from a pose and the signed speed along it.

    A robot that reports (v, omega), like ARCOS in its SIP, satisfies constraint (5) by construction.
    """
    return (x, y, theta, v * math.cos(theta), v * math.sin(theta), omega)


class ControllerConfig(BaseModel):
    """Every constant of the controller, validated (see docs/controller.md for the meaning).

    Infinite values are refused too: kappa = inf, say, would silently zero the angular input.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    T: float = Field(0.3, ge=0.05, le=1.0, description="sampling period, s")
    delta1: float = Field(0.4 / 0.3, description="x position error gain, 1/s; delta1*T in (0, 1)")
    delta2: float = Field(0.4 / 0.3, description="y position error gain, 1/s; delta2*T in (0, 1)")
    mu: float = Field(0.0, gt=-1.0, lt=1.0, description="angular surface S_A = A(k+1) - mu A(k)")
    rho_A: float = Field(0.5, gt=-1.0, lt=1.0, description="angular reaching-law factor (robust branch)")
    rho_P: float = Field(0.5, ge=0.0, lt=1.0, description="linear reaching-law factor (robust branch)")
    dA_max: float = Field(20.0, gt=0.0, description="bound on |alpha_n - alpha|, 1/(kg m^2)")
    dP_max: float = Field(0.5, gt=0.0, description="bound on |pi_n - pi|, 1/(kg m)")
    p0_A: float = Field(10.0, ge=0.0, description="initial RLS covariance for dA; 0 disables the estimator")
    p0_P: float = Field(10.0, ge=0.0, description="initial RLS covariance for dP; 0 disables the estimator")
    lam: float = Field(0.95, gt=0.0, le=1.0, description="RLS forgetting factor")
    p_max: float = Field(1.0e3, gt=0.0, description="RLS covariance cap (against wind-up when lam < 1)")
    estimate_floor: float = Field(
        0.05, gt=0.0, lt=1.0, description="alpha^, pi^ are kept >= this fraction of their nominal value"
    )
    kappa: float = Field(1.5, gt=0.0, description="heading-gain factor: 1 = Euler model, 1.5 = ZOH torques")
    vd_max: float | None = Field(None, gt=0.0, description="saturation of |vd|, m/s; None = off (as printed)")
    heading_blend_m_s: float = Field(
        0.05,
        ge=0.0,
        le=1.0,
        description="below this |vd| (m/s) the desired heading leans on the reference's own heading, so a "
        "reference at rest or turning in place (v = 0) is tracked; 0 = atan2(vd) only, as printed",
    )
    estimate_only: bool = Field(False, description="diagnostic: never take the robust branches")
    mapping: Literal["nominal", "estimated"] = Field(
        "nominal", description="velocity-command mapping (ARCOS plant) through nominal or estimated alpha, pi"
    )

    @field_validator("delta1", "delta2")
    @classmethod
    def _delta_in_range(cls, v: float, info: ValidationInfo) -> float:
        T = info.data.get("T")
        if T is None:  # T itself failed validation; its own error is reported
            return v
        if not 0.0 < v < 1.0 / T:
            raise ValueError(f"{info.field_name} must be in (0, 1/T) = (0, {1.0 / T:.6g}) for T={T}, got {v}")
        return v

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> ControllerConfig:
        """``paper`` (printed constants, corrected equations), ``tuned`` (torque plant) or ``arcos``."""
        try:
            base = PRESETS[name]
        except KeyError:
            raise ValueError(f"unknown controller preset {name!r}; choose one of {sorted(PRESETS)}") from None
        data = dict(base)
        data.update(overrides)
        return cls(**data)

    @property
    def dT1(self) -> float:
        return self.delta1 * self.T

    @property
    def dT2(self) -> float:
        return self.delta2 * self.T


# delta is given as dT/T so that the presets read as the notes' dT values.
PRESETS: dict[str, dict[str, Any]] = {
    # The paper's Sec. 6 constants as printed (delta = 3.33 -> dT = 0.999), run through the corrected
    # equations. Known to diverge on the 12 -> 16 kg circle (docs/controller.md).
    "paper": dict(
        T=0.3,
        delta1=3.33,
        delta2=3.33,
        mu=0.001,
        rho_A=0.99,
        rho_P=0.99,
        dA_max=0.4,
        dP_max=0.033,
        p0_A=10.0,
        p0_P=10.0,
        lam=1.0,
        kappa=1.0,
        vd_max=None,
        heading_blend_m_s=0.0,
        mapping="nominal",
    ),
    # Torque plant: recommended gains of the notes (c).
    "tuned": dict(
        T=0.3,
        delta1=0.4 / 0.3,
        delta2=0.4 / 0.3,
        mu=0.0,
        rho_A=0.5,
        rho_P=0.5,
        dA_max=20.0,
        dP_max=0.5,
        p0_A=10.0,
        p0_P=10.0,
        lam=0.95,
        kappa=1.5,
        vd_max=None,
        mapping="nominal",
    ),
    # Velocity-command (ARCOS) variant of the notes (d): slower error dynamics and reaching law to
    # respect the firmware's acceleration limits, nominal mapping, RLS off (measured: enabling it does
    # not help on the ARCOS plant, see docs/controller.md).
    "arcos": dict(
        T=0.3,
        delta1=0.25 / 0.3,
        delta2=0.25 / 0.3,
        mu=0.0,
        rho_A=0.8,
        rho_P=0.8,
        dA_max=20.0,
        dP_max=0.5,
        p0_A=0.0,
        p0_P=0.0,
        lam=0.95,
        kappa=1.5,
        vd_max=None,
        mapping="nominal",
    ),
}


def _desired(vx: float, vy: float, ref: Any, vh: float) -> tuple[float, float]:
    """(desired heading, desired signed speed along it) from the desired velocity vd = (vx, vy).

    The paper's law is (atan2(vd), |vd|): the robot always faces vd. As |vd| vanishes (a reference at
    rest or turning in place, v = 0), atan2(vd) is the direction of a millimetre of position error
    and the robot would spin to chase it. Below ``vh`` the heading is drawn toward the reference's
    own heading (interpolated by |vd|/vh, facing vd or away from it, whichever is nearer) and the
    speed is vd's signed projection on that heading, so a small error behind is taken out by
    rolling back, not by turning round. At |vd| >= vh it is the paper's law.

    A reference that reverses (its velocity against its own heading, as a braking approach or a
    velocity-mode reference with v < 0) is tracked backwards: the same law with vd and the
    reference heading turned round, the robot's rear facing vd and the target speed negative.
    """
    th = getattr(ref, "theta", None)
    if th is None:
        return math.atan2(vy, vx), math.hypot(vx, vy)
    if ref.vx * math.cos(th) + ref.vy * math.sin(th) < -_REVERSING_M_S:
        # a virtual robot facing the other way drives vd forwards; the real one faces away from it
        thd, spd = _forward(vx, vy, th + math.pi, vh)
        return thd + math.pi, -spd
    n = math.hypot(vx, vy)
    if n >= vh:  # `_forward`'s first case (the common one), without the call
        return math.atan2(vy, vx), n
    return _forward(vx, vy, th, vh)


#: a reference counts as reversing when its speed along its own heading is below minus this
_REVERSING_M_S = 1e-3


def _forward(vx: float, vy: float, th: float, vh: float) -> tuple[float, float]:
    n = math.hypot(vx, vy)
    if n >= vh:
        return math.atan2(vy, vx), n
    if n == 0.0:
        return th, 0.0
    off = wrap_angle(math.atan2(vy, vx) - th)
    if abs(off) > 0.5 * math.pi:  # vd points behind the reference heading: face away from it
        off = wrap_angle(off + math.pi)
    thd = th + (n / vh) * off
    return thd, vx * math.cos(thd) + vy * math.sin(thd)


class RefLike(Protocol):
    """What the controller needs of a reference sample (``trajectories.RefSample`` fits; read-only)."""

    @property
    def x(self) -> float: ...
    @property
    def y(self) -> float: ...
    @property
    def vx(self) -> float: ...
    @property
    def vy(self) -> float: ...


class ParamsLike(Protocol):
    """Nominal parameters (``params.RobotParams`` fits): alpha_n = D/(2 I r), pi_n = 1/(m r)."""

    @property
    def alpha(self) -> float: ...

    @property
    def pi(self) -> float: ...


Branch = Literal["robust", "estimate"]


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """Everything computed at one sample, for the plant/mapping and for telemetry.

    ``A_k``/``A_k1`` are A(k) and A(k+1); ``heading_error`` is wrap(theta - theta_ref(k)) against the
    reference's own heading; ``v`` the measured signed speed; ``vd_x``, ``vd_y`` are vd(k) and
    ``vd_norm``, ``vd1_norm`` the target speeds at k and k+1 (|vd|, or below ``heading_blend_m_s`` vd's
    signed projection on the desired heading); ``c`` = cos(T x6). Estimates are those after this step's update.
    """

    k: int
    u_A: float
    u_P: float
    tau_r: float
    tau_l: float
    S_A: float
    S_P: float
    St_P: float
    A_k: float
    A_k1: float
    u_comp: float
    u_sm: float
    branch_A: Branch
    branch_P: Branch
    alpha_hat: float
    pi_hat: float
    dA_hat: float
    dP_hat: float
    e1: float
    e2: float
    heading_error: float
    v: float
    vd_x: float
    vd_y: float
    vd_norm: float
    vd1_norm: float
    c: float

    def as_dict(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.__slots__}

    def telemetry_groups(self) -> dict[str, dict[str, float]]:
        """The numbers grouped as the telemetry payload carries them (estimates, sliding, errors, command)."""
        return {
            "estimates": {
                "alpha_hat": self.alpha_hat,
                "pi_hat": self.pi_hat,
                "dA_hat": self.dA_hat,
                "dP_hat": self.dP_hat,
            },
            "sliding": {
                "S_A": self.S_A,
                "S_P": self.S_P,
                "St_P": self.St_P,
                "robust_A": float(self.branch_A == "robust"),
                "robust_P": float(self.branch_P == "robust"),
            },
            "errors": {"e1": self.e1, "e2": self.e2, "heading": self.heading_error, "A": self.A_k, "vd": self.vd_norm},
            "command": {
                "u_A": self.u_A,
                "u_P": self.u_P,
                "u_comp": self.u_comp,
                "u_sm": self.u_sm,
                "tau_r": self.tau_r,
                "tau_l": self.tau_l,
            },
        }


class SlidingModeController:
    """The corrected sliding-mode adaptive controller; one instance per run (call :meth:`reset`)."""

    def __init__(self, config: ControllerConfig, params: ParamsLike) -> None:
        self.config = config
        self.alpha_n = float(params.alpha)
        self.pi_n = float(params.pi)
        if not (self.alpha_n > 0.0 and self.pi_n > 0.0):
            raise ValueError(f"nominal alpha and pi must be > 0, got {self.alpha_n}, {self.pi_n}")
        c = config
        self._T = c.T
        self._d1 = c.delta1
        self._d2 = c.delta2
        self._mu = c.mu
        self._rho_A = c.rho_A
        self._rho_P = c.rho_P
        self._dA_max = c.dA_max
        self._dP_max = c.dP_max
        self._kT2 = c.kappa * c.T * c.T
        self._vd_max = c.vd_max
        self._vh = c.heading_blend_m_s
        self._robust_ok = not c.estimate_only
        self.rls_A = ScalarRLS(self.alpha_n, p0=c.p0_A, lam=c.lam, p_max=c.p_max, floor=c.estimate_floor * self.alpha_n)
        self.rls_P = ScalarRLS(self.pi_n, p0=c.p0_P, lam=c.lam, p_max=c.p_max, floor=c.estimate_floor * self.pi_n)
        self.reset()

    def reset(self) -> None:
        """Forget the history: the next step is k = 0."""
        self.k = 0
        self._e1_prev = 0.0
        self._e2_prev = 0.0
        self._uA_prev = 0.0
        self._usm_prev = 0.0
        self._uP_prev = 0.0
        self._StP_prev = 0.0
        self._c_prev = 1.0
        self.rls_A.reset()
        self.rls_P.reset()

    def _sat(self, vx: float, vy: float) -> tuple[float, float]:
        vmax = self._vd_max
        if vmax is None:
            return vx, vy
        n = math.hypot(vx, vy)
        if n > vmax:
            s = vmax / n
            return vx * s, vy * s
        return vx, vy

    def step(self, x: Sequence[float], ref_k: RefLike, ref_k1: RefLike, ref_k2: RefLike) -> ControlOutput:
        """Sample k: ``x = (x, y, theta, vx, vy, omega)`` measured now; references at k, k+1, k+2.

        A non-finite state raises ValueError before anything is touched: one NaN would otherwise
        stay in the RLS estimates for good.
        """
        x1, x2, x3, x4, x5, x6 = x
        if not math.isfinite(x1 + x2 + x3 + x4 + x5 + x6):  # one check: NaN/inf in any term
            raise ValueError(f"controller state must be finite, got {tuple(x)!r}")
        T = self._T
        d1 = self._d1
        d2 = self._d2
        mu = self._mu
        kT2 = self._kT2
        alpha_n = self.alpha_n
        pi_n = self.pi_n
        k = self.k

        # 1. errors
        e1 = x1 - ref_k.x
        e2 = x2 - ref_k.y
        if k == 0:
            e1m, e2m = e1, e2
        else:
            e1m, e2m = self._e1_prev, self._e2_prev
        # 2. input-free predictions from rows 1-3 of (4)
        x3p = x3 + T * x6
        e1p = x1 + T * x4 - ref_k1.x
        e2p = x2 + T * x5 - ref_k1.y
        # 3. desired velocity vectors, each from the error one sample older
        vdx0 = ref_k.vx - d1 * e1m
        vdy0 = ref_k.vy - d2 * e2m
        vdx1 = ref_k1.vx - d1 * e1
        vdy1 = ref_k1.vy - d2 * e2
        vdx2 = ref_k2.vx - d1 * e1p
        vdy2 = ref_k2.vy - d2 * e2p
        if self._vd_max is not None:
            vdx0, vdy0 = self._sat(vdx0, vdy0)
            vdx1, vdy1 = self._sat(vdx1, vdy1)
            vdx2, vdy2 = self._sat(vdx2, vdy2)
        vh = self._vh
        if vh > 0.0:
            # `_desired`'s common case (a forward reference, |vd| >= vh) without its call, each sample
            n = math.hypot(vdx0, vdy0)
            th = getattr(ref_k, "theta", None)
            if n >= vh and th is not None and ref_k.vx * math.cos(th) + ref_k.vy * math.sin(th) >= -_REVERSING_M_S:
                thd0, vd0n = math.atan2(vdy0, vdx0), n
            else:
                thd0, vd0n = _desired(vdx0, vdy0, ref_k, vh)
            n = math.hypot(vdx1, vdy1)
            th = getattr(ref_k1, "theta", None)
            if n >= vh and th is not None and ref_k1.vx * math.cos(th) + ref_k1.vy * math.sin(th) >= -_REVERSING_M_S:
                thd1, vd1n = math.atan2(vdy1, vdx1), n
            else:
                thd1, vd1n = _desired(vdx1, vdy1, ref_k1, vh)
            n = math.hypot(vdx2, vdy2)
            th = getattr(ref_k2, "theta", None)
            if n >= vh and th is not None and ref_k2.vx * math.cos(th) + ref_k2.vy * math.sin(th) >= -_REVERSING_M_S:
                thd2 = math.atan2(vdy2, vdx2)
            else:
                thd2, _ = _desired(vdx2, vdy2, ref_k2, vh)
        else:
            thd0, vd0n = math.atan2(vdy0, vdx0), math.hypot(vdx0, vdy0)
            thd1, vd1n = math.atan2(vdy1, vdx1), math.hypot(vdx1, vdy1)
            thd2 = math.atan2(vdy2, vdx2)
        # 4. angular surface; `wrap_angle` written out here and below (the same operations)
        w = _fmod(x3 - thd0 + _PI, _TWO_PI)
        A0 = (w + _TWO_PI if w <= 0.0 else w) - _PI
        w = _fmod(x3p - thd1 + _PI, _TWO_PI)
        A1 = (w + _TWO_PI if w <= 0.0 else w) - _PI
        S_A = A1 - mu * A0
        # 5. linear surfaces
        c = math.cos(T * x6)
        v = x4 * math.cos(x3) + x5 * math.sin(x3)
        S_P = v - vd0n
        St_P = v / c - vd1n
        # 6. RLS with the corrected innovations (9) and (43); skipped at k = 0
        rls_A = self.rls_A
        rls_P = self.rls_P
        # (an estimator with p = 0, switched off, leaves its estimate alone: `update` not called)
        if k > 0:
            if rls_A.p != 0.0:
                phi = self._uA_prev
                dA_old = rls_A.delta
                rls_A.update(phi, alpha_n * self._usm_prev - S_A / kT2 - phi * dA_old)
            if rls_P.p != 0.0:
                phi = T * self._uP_prev / self._c_prev
                dP_old = rls_P.delta
                rls_P.update(phi, self._StP_prev + (pi_n - dP_old) * phi - S_P)
        dA_hat = rls_A.delta
        dP_hat = rls_P.delta
        # 7. compensation input (18), corrected
        w = _fmod(thd2 + mu * A1 - x3p - T * x6 + _PI, _TWO_PI)
        u_comp = ((w + _TWO_PI if w <= 0.0 else w) - _PI) / (kT2 * alpha_n)
        # 8. angular sliding component
        band = abs(S_A) / kT2 - self._dA_max * abs(u_comp)
        if band > 0.0 and self._robust_ok:
            branch_A: Branch = "robust"
            u_sm = self._rho_A * (1.0 if S_A >= 0.0 else -1.0) * band / (alpha_n + self._dA_max)
        else:
            branch_A = "estimate"
            u_sm = dA_hat * u_comp / (alpha_n - dA_hat)
        u_A = u_comp + u_sm
        # 9. linear input
        aSP = abs(S_P)
        aSt = abs(St_P)
        if aSP > aSt and self._robust_ok:
            branch_P: Branch = "robust"
            u_P = -(1.0 if St_P >= 0.0 else -1.0) * self._rho_P * (aSP - aSt) * abs(c) / (T * (pi_n + self._dP_max))
        else:
            branch_P = "estimate"
            u_P = -St_P * c / (T * (pi_n - dP_hat))
        # 10. torques, then store for k+1
        tau_r = 0.5 * (u_P + u_A)
        tau_l = 0.5 * (u_P - u_A)
        self._e1_prev = e1
        self._e2_prev = e2
        self._uA_prev = u_A
        self._usm_prev = u_sm
        self._uP_prev = u_P
        self._StP_prev = St_P
        self._c_prev = c
        self.k = k + 1
        theta_ref = getattr(ref_k, "theta", thd0)
        w = _fmod(x3 - theta_ref + _PI, _TWO_PI)
        return ControlOutput(
            k,
            u_A,
            u_P,
            tau_r,
            tau_l,
            S_A,
            S_P,
            St_P,
            A0,
            A1,
            u_comp,
            u_sm,
            branch_A,
            branch_P,
            alpha_n - dA_hat,
            pi_n - dP_hat,
            dA_hat,
            dP_hat,
            e1,
            e2,
            (w + _TWO_PI if w <= 0.0 else w) - _PI,  # wrap_angle(x3 - theta_ref)
            v,
            vdx0,
            vdy0,
            vd0n,
            vd1n,
            c,
        )
