"""`[robot]`, `[servo]` and `[odometry]`: identified and calibrated parameters that take effect.

The names are the ones `p3dx-rt identify` and `p3dx-rt calibrate umbmark` print and write, so their
snippets paste into the config as they are. An unset key keeps the nominal value (the paper's
P3-DX for the model, the fake's defaults for its servo, the firmware's own constants for odometry).

- `[robot]` (identify, torque model): the controller's model (`RobotParams`).
- `[servo]` (identify, servo model): the firmware's acceleration ramps enter the model too; with
  `apply_to_fake = true` and a `fake://` port, the fake robot runs with these ramps (the fake has
  no lag, gain or dead time to set: those are recorded and shown only).
- `[odometry]` (UMBmark): TicksMM, DriftFactor and RevCount, sent to the robot as its working
  values on every connect (they are lost at power-off unless stored in the firmware's FLASH).

Values must be finite: a fit that printed `nan` is refused with the key named.
"""

from __future__ import annotations

import math
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from p3dx_rt.params import RobotParams

__all__ = ["RobotSection", "ServoSection", "OdometrySection", "model_params", "fake_servo_options"]


class _Params(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class RobotSection(_Params):
    """`[robot]`: the model's mass and inertia (identify), and the geometry if yours differs."""

    mass_kg: float | None = Field(None, gt=0, le=200.0, description="robot mass m with its payload, kg")
    inertia_kgm2: float | None = Field(None, gt=0, le=50.0, description="yaw moment of inertia I, kg m^2")
    wheel_radius_m: float | None = Field(None, gt=0.02, le=0.3, description="drive wheel radius r, m")
    axle_distance_m: float | None = Field(None, gt=0.1, le=1.5, description="distance D between the drive wheels, m")
    max_wheel_torque_nm: float | None = Field(None, gt=0, le=50.0, description="per-wheel torque limit, N m")


class ServoSection(_Params):
    """`[servo]`: the ARCOS velocity servo as identified (gain, lag, dead time, ramps)."""

    v_gain: float | None = Field(None, gt=0.2, le=5.0, description="translational gain K (measured / commanded)")
    v_tau_s: float | None = Field(None, ge=0, le=5.0, description="translational first-order lag, s")
    w_gain: float | None = Field(None, gt=0.2, le=5.0, description="rotational gain K")
    w_tau_s: float | None = Field(None, ge=0, le=5.0, description="rotational first-order lag, s")
    dead_time_s: float | None = Field(None, ge=0, le=1.0, description="command to first motion, s")
    trans_accel_m_s2: float | None = Field(
        None, gt=0, le=2.0, description="translational acceleration ramp (firmware TransAccel; top 2 m/s^2)"
    )
    rot_accel_deg_s2: float | None = Field(
        None, gt=0, le=500.0, description="rotational acceleration ramp (firmware RotAccel; top 500 deg/s^2)"
    )
    apply_to_fake: bool = Field(False, description="with a fake:// port, run the fake robot with these ramps")


class OdometrySection(_Params):
    """`[odometry]`: UMBmark's firmware odometry constants, sent to the robot on every connect."""

    ticks_mm: int | None = Field(None, ge=1, le=0xFFFF, description="encoder ticks per mm (TicksMM)")
    drift_factor: int | None = Field(
        None, ge=-0x8000, le=0x7FFF, description="left-wheel correction in 1/8192ths (DriftFactor)"
    )
    rev_count: int | None = Field(
        None, ge=1, le=0xFFFF, description="right-left tick difference of a 180 deg turn / 8 (RevCount)"
    )

    def packets(self) -> list[bytes]:
        """The ARCOS commands that set these constants as the robot's working values."""
        from p3dx_rt.arcos.commands import Cmd, encode_command

        return [encode_command(Cmd[name], value) for name, value in self.constants()]

    def constants(self) -> list[tuple[str, int]]:
        """The (ARCOS command name, value) pairs to send, in the order UMBmark applies them."""
        out = []
        for name, value in (
            ("TICKSMM", self.ticks_mm),
            ("DRIFTFACTOR", self.drift_factor),
            ("REVCOUNT", self.rev_count),
        ):
            if value is not None:
                out.append((name, value))
        return out


def model_params(robot: RobotSection, servo: ServoSection) -> RobotParams:
    """The controller's model: the nominal P3-DX with what `[robot]` and `[servo]` set."""
    kw: dict[str, Any] = {k: v for k, v in robot.model_dump().items() if v is not None}
    if servo.trans_accel_m_s2 is not None:
        kw["trans_accel_m_s2"] = servo.trans_accel_m_s2
    if servo.rot_accel_deg_s2 is not None:
        kw["rot_accel_deg_s2"] = servo.rot_accel_deg_s2
    return RobotParams(**kw)


def fake_servo_options(servo: ServoSection) -> dict[str, str]:
    """`fake://` options for the servo's ramps (the fake's units: mm/s^2 and deg/s^2, whole numbers)."""
    out: dict[str, str] = {}
    if servo.trans_accel_m_s2 is not None:
        out["trans_accel"] = str(max(1, math.floor(servo.trans_accel_m_s2 * 1000 + 0.5)))
    if servo.rot_accel_deg_s2 is not None:
        out["rot_accel"] = str(max(1, math.floor(servo.rot_accel_deg_s2 + 0.5)))
    return out
