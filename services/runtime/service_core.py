"""What every part of `RobotService` may use of the others: its state, declared once.

`RobotService` is composed of mixins (commands, ticking, link supervision, telemetry) that share
one object. This base declares the attributes `RobotService.__init__` creates and the methods one
part calls on another, so each part type-checks on its own; the declarations exist only for the
type checker (no run-time attributes or methods are added here).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from p3dx_rt.authority import Authority, Principal
    from p3dx_rt.collision import CollisionGuard
    from p3dx_rt.config import ServiceConfig
    from p3dx_rt.control_step import Controller, ControlOutput
    from p3dx_rt.loopstats import LoopStats, TickStats
    from p3dx_rt.mapping import VelocityMapper
    from p3dx_rt.reference import RefSample
    from p3dx_rt.safety import SafetySupervisor, ServiceState, Transition
    from p3dx_rt.schedule import TickScheduler
    from p3dx_rt.services.runtime.api import JSON
    from p3dx_rt.services.runtime.link_supervisor import LinkSupervisor
    from p3dx_rt.services.runtime.loop_tools import PreciseTimer, StepGuard, Worker
    from p3dx_rt.services.runtime.robot_link import RobotLink
    from p3dx_rt.services.runtime.trajectory_prep import _Trajectory
    from p3dx_rt.state import RobotState

__all__ = ["ControllerFactory", "Notifier", "ServiceCore"]


class Notifier(Protocol):
    """What the service tells its supervisor (systemd's sd_notify: `sdnotify.SdNotifier`)."""

    sent: int  # messages delivered
    watchdog_s: float | None  # systemd's WatchdogSec, None without one

    @property
    def enabled(self) -> bool: ...  # a notify socket is configured
    def ready(self, status: str | None = None) -> bool: ...
    def status(self, text: str) -> bool: ...
    def watchdog(self, now: float | None = None) -> bool: ...
    def stopping(self, status: str | None = None) -> bool: ...


#: builds the controller and its velocity mapper (None: a torque plant, no velocity interface)
ControllerFactory = Callable[["ServiceConfig"], "tuple[Controller, VelocityMapper | None]"]


class ServiceCore:
    """Declarations shared by the parts of `RobotService` (see the module docstring)."""

    if TYPE_CHECKING:
        config: ServiceConfig
        clock: Callable[[], float]
        T: float
        notifier: Notifier
        safety: SafetySupervisor
        authority: Authority
        _motion_by: Principal | None
        status_parts: dict[str, Callable[[], JSON]]
        collision: CollisionGuard
        stats: LoopStats
        scheduler: TickScheduler | None
        client: RobotLink | None
        latest: RobotState | None
        link: LinkSupervisor
        commands_written: int
        write_errors: int
        estop_writes: int
        last_command: tuple[int, int]
        last_telemetry: JSON | None
        listener_errors: int
        compute_timeouts: int
        compute_errors: int
        inline_steps: int
        guard_corrections: int
        _wire: tuple[float, float]
        worker_steps: int
        exit_clean: bool | None
        failure: str | None
        _controller_factory: ControllerFactory
        _listeners: dict[str, list[Callable[[JSON], None]]]
        _traj: _Trajectory | None
        _controller: Controller | None
        _mapper: VelocityMapper | None
        _loop: asyncio.AbstractEventLoop | None
        _worker: Worker | None
        _timer: PreciseTimer | None
        _guard: StepGuard | None
        _fallback_left: int
        _quarantine_left: int
        _window_end_handle: asyncio.TimerHandle | None
        _shutdown: asyncio.Event
        _sip_waiter: asyncio.Future[RobotState | None] | None
        _last_used_seq: int | None
        _last_cmd_t: float | None
        _check_timer: asyncio.TimerHandle | None
        _check_at: float
        _started_at: float
        _miss_flag: bool
        _tasks: list[asyncio.Task[None]]

        @property
        def state(self) -> ServiceState: ...
        @property
        def connects(self) -> int: ...
        @property
        def connect_failures(self) -> int: ...
        def estop(self, source: str = "local", *, principal: Principal = ...) -> JSON: ...
        def fail(self, why: str, exc: BaseException | None = None) -> None: ...
        def _event(self, kind: str, payload: JSON) -> None: ...
        def _publish(self, kind: str, payload: JSON) -> None: ...
        def _telemetry(
            self,
            tick: TickStats,
            st: RobotState | None,
            ref: RefSample | None,
            out: ControlOutput | None,
            v: float,
            w: float,
        ) -> JSON: ...
        def _on_transition(self, tr: Transition) -> None: ...
        def _on_safety_event(self, kind: str, payload: JSON) -> None: ...
        def _on_sip(self, st: RobotState) -> None: ...
        def _schedule_check(self) -> None: ...
        def _reset_motion(self) -> None: ...
        def _send_enable(self, on: bool) -> None: ...
        def _write_estop(self) -> None: ...
        def _write_velocity(self, v: float, w: float) -> None: ...
        def _write_zero(self) -> None: ...
        def _tasks_alive(self) -> bool: ...
        def _force_miss(self) -> None: ...
