"""Torque law -> ARCOS velocity set-points (VEL/RVEL, or per-wheel VEL2).

ARCOS takes velocities, not torques, so the controller's inputs are turned into the velocity the
model predicts one sample later (notes (d)):

    v_cmd = v(k) + T pi^ u_P(k),    omega_cmd = x6(k) + T alpha^ u_A(k)

through either the nominal (alpha_n, pi_n) or the estimated (alpha^, pi^) parameters. On the ARCOS
plant the torques are fictitious, so the estimates there measure the servo's effective gain, not
mass or inertia (docs/controller.md).

Limits are applied in this order: velocity limits, then acceleration limits relative to the
previous command (optional; the firmware ramps by itself), then the integer quantisation ARCOS
imposes (VEL in mm/s, RVEL in deg/s, VEL2 in Vel2Divisor units of 20 mm/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from p3dx_rt.arcos.commands import vel2_counts
from p3dx_rt.controller import ControlOutput
from p3dx_rt.params import RobotParams

__all__ = ["MappingConfig", "VelocityCommand", "WheelCommand", "VelocityMapper", "quantise_pair", "quantise_velocity"]

_RAD2DEG = 180.0 / math.pi


class MappingConfig(BaseModel):
    """Limits and quantisation of the velocity interface (finite numbers only: None switches a limit off)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    mode: Literal["nominal", "estimated"] = "nominal"
    v_max_m_s: float = Field(1.2, gt=0.0, description="|v| limit of the command")
    omega_max_deg_s: float = Field(300.0, gt=0.0, description="|omega| limit of the command")
    accel_m_s2: float | None = Field(None, gt=0.0, description="max change of v_cmd per second; None = off")
    rot_accel_deg_s2: float | None = Field(None, gt=0.0, description="max change of omega_cmd per second")
    quantise: bool = Field(
        True, description="the plant sees the integer mm/s, deg/s command (False: offline what-if only)"
    )
    track_m: float = Field(0.5, gt=0.0, description="wheel track used to split (v, omega) for VEL2")
    vel2_divisor_mm_s: int = Field(20, gt=0, description="mm/s per VEL2 count (P3-DX: 20)")

    @classmethod
    def from_params(
        cls, params: RobotParams, mode: Literal["nominal", "estimated"] = "nominal", **overrides: object
    ) -> MappingConfig:
        """Limits taken from the robot's parameters (speed limits, wheel track)."""
        data: dict[str, object] = dict(
            mode=mode,
            v_max_m_s=params.trans_vel_max_m_s,
            omega_max_deg_s=params.rot_vel_max_deg_s,
            track_m=params.axle_distance_m,
        )
        data.update(overrides)
        return cls(**data)  # type: ignore[arg-type]


@dataclass(frozen=True, slots=True)
class VelocityCommand:
    """A VEL + RVEL pair as sent on the wire."""

    v_mm_s: int
    omega_deg_s: int

    @property
    def v_m_s(self) -> float:
        return self.v_mm_s / 1000.0

    @property
    def omega_rad_s(self) -> float:
        return math.radians(self.omega_deg_s)


@dataclass(frozen=True, slots=True)
class WheelCommand:
    """A VEL2 command: wheel speeds in mm/s, each an exact multiple of the VEL2 divisor."""

    left_mm_s: int
    right_mm_s: int
    divisor_mm_s: int = 20

    @property
    def left_counts(self) -> int:
        return self.left_mm_s // self.divisor_mm_s

    @property
    def right_counts(self) -> int:
        return self.right_mm_s // self.divisor_mm_s


def _clamp(x: float, lim: float) -> float:
    return lim if x > lim else (-lim if x < -lim else x)


class VelocityMapper:
    """Stateful mapping (it remembers the previous command for the acceleration limit)."""

    def __init__(self, config: MappingConfig, *, T: float, alpha_n: float, pi_n: float) -> None:
        if not T > 0.0:
            raise ValueError(f"T must be > 0, got {T!r}")
        self.config = config
        self.T = float(T)
        self.alpha_n = float(alpha_n)
        self.pi_n = float(pi_n)
        self._w_max = math.radians(config.omega_max_deg_s)
        self._prev: tuple[float, float] | None = None
        self._residual = (0.0, 0.0)

    def reset(self) -> None:
        self._prev = None
        self._residual = (0.0, 0.0)

    def on_grid(self, v_cmd: float, omega_cmd: float) -> tuple[float, float]:
        """The command on the wire's grid (1 mm/s, 1 deg/s), the rounding residual carried into the next one.

        Plain rounding has a dead band: a correction smaller than half a step is lost every sample,
        so a speed 1 mm/s short of the reference is held for ever and the along-track lag grows.
        Carrying the residual makes the mean command the requested one; each command stays within
        one step of the request.
        """
        if not self.config.quantise:
            return v_cmd, omega_cmd
        rv, rw = self._residual
        want_v, want_w = v_cmd * 1000.0 + rv, omega_cmd * _RAD2DEG + rw
        qv, qw = _round_half_away(want_v), _round_half_away(want_w)
        # a residual never outlives a sign change or a stop: zero stays exactly zero
        self._residual = (want_v - qv if qv * v_cmd > 0 else 0.0, want_w - qw if qw * omega_cmd > 0 else 0.0)
        return qv / 1000.0, math.radians(qw)

    def setpoint(self, v: float, omega: float, out: ControlOutput) -> tuple[float, float]:
        """Unlimited, unquantised (v_cmd m/s, omega_cmd rad/s) predicted by the model."""
        if self.config.mode == "estimated":
            alpha, pi = out.alpha_hat, out.pi_hat
        else:
            alpha, pi = self.alpha_n, self.pi_n
        return v + self.T * pi * out.u_P, omega + self.T * alpha * out.u_A

    def limit(self, v_cmd: float, omega_cmd: float) -> tuple[float, float]:
        """Velocity then acceleration limits (SI units); updates the remembered command."""
        cfg = self.config
        if not (math.isfinite(v_cmd) and math.isfinite(omega_cmd)):
            raise ValueError(f"non-finite velocity command ({v_cmd!r}, {omega_cmd!r})")
        vm, wm = cfg.v_max_m_s, self._w_max
        v = vm if v_cmd > vm else (-vm if v_cmd < -vm else v_cmd)  # _clamp, inline: once per tick
        w = wm if omega_cmd > wm else (-wm if omega_cmd < -wm else omega_cmd)
        if self._prev is not None:
            pv, pw = self._prev
            if cfg.accel_m_s2 is not None:
                v = pv + _clamp(v - pv, cfg.accel_m_s2 * self.T)
            if cfg.rot_accel_deg_s2 is not None:
                w = pw + _clamp(w - pw, math.radians(cfg.rot_accel_deg_s2) * self.T)
        self._prev = (v, w)
        return v, w

    def command(self, v: float, omega: float, out: ControlOutput) -> tuple[float, float]:
        """`on_grid(*limit(*setpoint(v, omega, out)))` in one call: the control step's mapping.

        The same operations in the same order (tests/test_fastpath_agree.py checks the results and
        the state left behind against the three calls, to the bit).
        """
        cfg = self.config
        # setpoint
        if cfg.mode == "estimated":
            alpha, pi = out.alpha_hat, out.pi_hat
        else:
            alpha, pi = self.alpha_n, self.pi_n
        v_cmd = v + self.T * pi * out.u_P
        omega_cmd = omega + self.T * alpha * out.u_A
        # limit
        if not (math.isfinite(v_cmd) and math.isfinite(omega_cmd)):
            raise ValueError(f"non-finite velocity command ({v_cmd!r}, {omega_cmd!r})")
        vm, wm = cfg.v_max_m_s, self._w_max
        v = vm if v_cmd > vm else (-vm if v_cmd < -vm else v_cmd)
        w = wm if omega_cmd > wm else (-wm if omega_cmd < -wm else omega_cmd)
        if self._prev is not None:
            pv, pw = self._prev
            if cfg.accel_m_s2 is not None:
                v = pv + _clamp(v - pv, cfg.accel_m_s2 * self.T)
            if cfg.rot_accel_deg_s2 is not None:
                w = pw + _clamp(w - pw, math.radians(cfg.rot_accel_deg_s2) * self.T)
        self._prev = (v, w)
        # on_grid
        if not cfg.quantise:
            return v, w
        rv, rw = self._residual
        want_v, want_w = v * 1000.0 + rv, w * _RAD2DEG + rw
        qv = int(math.floor(abs(want_v) + 0.5)) * (1 if want_v >= 0 else -1)  # `_round_half_away`
        qw = int(math.floor(abs(want_w) + 0.5)) * (1 if want_w >= 0 else -1)
        self._residual = (want_v - qv if qv * v > 0 else 0.0, want_w - qw if qw * w > 0 else 0.0)
        return qv / 1000.0, math.radians(qw)

    def velocity(self, v: float, omega: float, out: ControlOutput) -> VelocityCommand:
        """VEL/RVEL command (always integer: that is the wire format) for the state's ``v``, ``omega``."""
        return quantise_velocity(*self.limit(*self.setpoint(v, omega, out)))

    def wheels(self, v: float, omega: float, out: ControlOutput) -> WheelCommand:
        """VEL2 command: per-wheel speeds from the limited (v, omega), quantised to divisor units."""
        vl, wl = self.limit(*self.setpoint(v, omega, out))
        return split_wheels(vl, wl, self.config.track_m, self.config.vel2_divisor_mm_s)


def quantise_velocity(v_m_s: float, omega_rad_s: float) -> VelocityCommand:
    """Round to the integer mm/s and deg/s that VEL and RVEL carry (half away from zero)."""
    return VelocityCommand(*quantise_pair(v_m_s, omega_rad_s))


def quantise_pair(v_m_s: float, omega_rad_s: float) -> tuple[int, int]:
    """`quantise_velocity` as a plain (mm/s, deg/s) pair: the one rounding on the service's write path.

    `int()` of a non-negative float is its floor, so this is `_round_half_away` inlined (ValueError
    for NaN, OverflowError for infinity, as there).
    """
    a = v_m_s * 1000.0
    b = omega_rad_s * _RAD2DEG
    return (int(a + 0.5) if a >= 0 else -int(0.5 - a)), (int(b + 0.5) if b >= 0 else -int(0.5 - b))


def split_wheels(v_m_s: float, omega_rad_s: float, track_m: float, divisor_mm_s: int = 20) -> WheelCommand:
    """Left/right wheel speeds ``v -/+ omega*track/2`` in whole VEL2 counts.

    Rounded and clamped by the codec's own ``vel2_counts`` (-128..127), so the command is exactly
    what ``commands.vel2`` will put on the wire.
    """
    half = 0.5 * omega_rad_s * track_m
    left, right = vel2_counts((v_m_s - half) * 1000.0, (v_m_s + half) * 1000.0, divisor_mm_s)
    return WheelCommand(left * divisor_mm_s, right * divisor_mm_s, divisor_mm_s)


def _round_half_away(x: float) -> int:
    return int(math.floor(abs(x) + 0.5)) * (1 if x >= 0 else -1)


def commanded_speeds(cmd: VelocityCommand | WheelCommand, track_m: float) -> tuple[float, float]:
    """(v m/s, omega rad/s) that a command asks for (the inverse of the quantisation)."""
    if isinstance(cmd, VelocityCommand):
        return cmd.v_m_s, cmd.omega_rad_s
    vl = cmd.left_mm_s / 1000.0
    vr = cmd.right_mm_s / 1000.0
    return 0.5 * (vl + vr), (vr - vl) / track_m
