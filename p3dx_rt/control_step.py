"""One control step: reference samples -> controller -> velocity mapper -> (optionally) quantise.

The service's tick and the offline simulator (`p3dx_rt.sim`) both call `control_step`, so what
is simulated is what the robot runs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple, Protocol

from p3dx_rt.controller import ControlOutput, RefLike
from p3dx_rt.mapping import VelocityMapper, quantise_velocity
from p3dx_rt.reference import RefSample

__all__ = ["Controller", "ControlOutput", "ControlStep", "Sampler", "control_step", "sample_refs"]


class Controller(Protocol):
    """What a step needs of a controller (`SlidingModeController` is one; a test double may be)."""

    def step(self, x: Sequence[float], ref_k: RefLike, ref_k1: RefLike, ref_k2: RefLike) -> ControlOutput: ...

    def reset(self) -> None: ...


class Sampler(Protocol):
    """A reference trajectory as far as one step samples it."""

    def sample(self, t: float) -> RefSample: ...


class ControlStep(NamedTuple):
    """The controller's output, the reference at this sample and the (v m/s, omega rad/s) command."""

    out: ControlOutput
    ref: RefSample
    v: float
    omega: float


def sample_refs(sampler: Sampler, t: float, T: float) -> tuple[RefSample, RefSample, RefSample]:
    """The reference at t, t+T and t+2T (the controller's one-step look-ahead needs all three)."""
    return sampler.sample(t), sampler.sample(t + T), sampler.sample(t + 2.0 * T)


def control_step(
    controller: Controller,
    mapper: VelocityMapper | None,
    x: Sequence[float],
    r0: RefSample,
    r1: RefSample,
    r2: RefSample,
    *,
    quantise: bool = False,
) -> ControlStep:
    """Step the controller on state `x` = (x, y, theta, xdot, ydot, omega) and map it to a command.

    Without a mapper (torque plant) or with a non-finite torque the command is NaN; the caller
    decides what that means (the simulator records a divergence, the service never gets here
    with a non-finite state).
    """
    out = controller.step(x, r0, r1, r2)
    if mapper is None or not (math.isfinite(out.tau_r) and math.isfinite(out.tau_l)):
        return ControlStep(out, r0, math.nan, math.nan)
    v, w = mapper.command(out.v, x[5], out)  # on_grid(limit(setpoint(...))), one call
    if quantise:
        q = quantise_velocity(v, w)
        v, w = q.v_m_s, q.omega_rad_s
    return ControlStep(out, r0, v, w)
