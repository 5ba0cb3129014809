"""What the command methods (`CommandAPI`, commands.py) use of `RobotService`: declared once.

`CommandAPI` is the one mixin left on `RobotService`; the tick (`Ticker`), the telemetry
(`Telemetry`) and the link (`LinkSupervisor`) are parts the service holds. This base declares, for
the type checker only, the attributes and methods of the service that the command methods read or
call (no run-time attributes or methods are added here), and the default `ControllerFactory`.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from p3dx_rt.authority import Authority, Principal
    from p3dx_rt.collision import CollisionGuard
    from p3dx_rt.config import ServiceConfig
    from p3dx_rt.control_step import Controller
    from p3dx_rt.loopstats import LoopStats
    from p3dx_rt.mapping import VelocityMapper
    from p3dx_rt.safety import SafetySupervisor
    from p3dx_rt.schedule import TickScheduler
    from p3dx_rt.services.runtime.api import JSON
    from p3dx_rt.services.runtime.robot_link import RobotLink
    from p3dx_rt.services.runtime.telemetry import Telemetry
    from p3dx_rt.services.runtime.ticking import Notifier
    from p3dx_rt.services.runtime.trajectory_prep import _Trajectory
    from p3dx_rt.state import RobotState

__all__ = ["ControllerFactory", "ServiceCore"]


#: builds the controller and its velocity mapper (None: a torque plant, no velocity interface)
ControllerFactory = Callable[["ServiceConfig"], "tuple[Controller, VelocityMapper | None]"]


def _default_controller(config: ServiceConfig) -> tuple[Controller, VelocityMapper | None]:
    """The configured controller preset at the loop's period, plus its velocity mapper."""
    from p3dx_rt.controller import PRESETS, ControllerConfig, SlidingModeController
    from p3dx_rt.mapping import MappingConfig, VelocityMapper

    T = config.loop.period_s
    base = PRESETS[config.controller_preset]
    # keep the preset's dimensionless error-dynamics gains delta*T when T changes
    overrides: JSON = {"T": T}
    for key in ("delta1", "delta2"):
        overrides[key] = base[key] * base["T"] / T
    ccfg = ControllerConfig.preset(config.controller_preset, **overrides)
    params = config.robot_params()  # nominal P3-DX with the config's [robot] / [servo]
    ctl = SlidingModeController(ccfg, params)
    lim = config.limits
    mcfg = MappingConfig(mode=ccfg.mapping, v_max_m_s=lim.max_speed_m_s, omega_max_deg_s=lim.max_turn_rate_deg_s)
    mapper = VelocityMapper(mcfg, T=T, alpha_n=ctl.alpha_n, pi_n=ctl.pi_n)
    return ctl, mapper


class ServiceCore:
    """Declarations the command methods share with `RobotService` (see the module docstring)."""

    if TYPE_CHECKING:
        # configuration and the parts
        config: ServiceConfig
        clock: Callable[[], float]
        T: float
        notifier: Notifier
        safety: SafetySupervisor
        authority: Authority
        collision: CollisionGuard
        stats: LoopStats
        telemetry: Telemetry
        status_parts: dict[str, Callable[[], JSON]]
        # what the commands change or report
        client: RobotLink | None
        latest: RobotState | None
        commands_written: int
        write_errors: int
        estop_writes: int
        last_command: tuple[int, int]
        guard_corrections: int
        failure: str | None
        _motion_by: Principal | None
        _controller_factory: ControllerFactory
        _traj: _Trajectory | None
        _controller: Controller | None
        _mapper: VelocityMapper | None
        _loop: asyncio.AbstractEventLoop | None
        _shutdown: asyncio.Event
        _last_cmd_t: float | None
        _started_at: float

        # read-only views of the parts (RobotService's properties)
        @property
        def scheduler(self) -> TickScheduler | None: ...
        @property
        def connects(self) -> int: ...
        @property
        def connect_failures(self) -> int: ...
        @property
        def inline_steps(self) -> int: ...
        @property
        def worker_steps(self) -> int: ...
        @property
        def compute_timeouts(self) -> int: ...
        @property
        def compute_errors(self) -> int: ...
        @property
        def listener_errors(self) -> int: ...

        def _event(self, kind: str, payload: JSON) -> None: ...
        def _schedule_check(self) -> None: ...
        def _reset_motion(self) -> None: ...
        def _send_enable(self, on: bool) -> None: ...
        def _write_estop(self) -> None: ...
        def _write_velocity(self, v: float, w: float) -> None: ...
        def _write_zero(self) -> None: ...
