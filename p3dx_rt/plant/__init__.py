"""Plants built on model (1): the paper's torque plant and an ARCOS-like velocity-servo plant.

`TorquePlant` (module ``torque``) is what the paper controls: wheel torques held constant over each
sample, the payload mass following a `MassSchedule`, with a reference RK4 and a fast closed-form
integrator. `ServoPlant` (module ``servo``) is what a real P3-DX's ARCOS firmware presents: ramped
velocity set-points and a per-wheel PI servo over the same dynamics, so payload mass changes the
response. The simulator, the fake robot and the tests import both from here.
"""

from __future__ import annotations

from .servo import ServoConfig, ServoPlant
from .torque import TorquePlant, WheelPair, integrate_zoh, integrate_zoh_fast, integrate_zoh_rk4

__all__ = [
    "WheelPair",
    "TorquePlant",
    "ServoConfig",
    "ServoPlant",
    "integrate_zoh",
    "integrate_zoh_rk4",
    "integrate_zoh_fast",
]
