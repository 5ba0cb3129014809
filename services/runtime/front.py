"""`ServiceFront`: the service's public command and listener names, each a call into the part that answers it.

`RobotService` (robot_service.py) inherits these thin, typed delegates so its own file holds only
what ties its parts together. They read two attributes, the parts themselves (`commands`, a
`Commands`; `telemetry`, a `Telemetry`); the parts keep all the state and never see this class.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from p3dx_rt.authority import LOCAL, Principal
from p3dx_rt.services.runtime import api

if TYPE_CHECKING:
    from p3dx_rt.control_step import Controller
    from p3dx_rt.mapping import VelocityMapper
    from p3dx_rt.safety import ServiceState
    from p3dx_rt.services.runtime.api import JSON
    from p3dx_rt.services.runtime.commands import Commands
    from p3dx_rt.services.runtime.telemetry import Telemetry
    from p3dx_rt.services.runtime.trajectory_prep import _Trajectory

__all__ = ["ServiceFront"]


class ServiceFront:
    """The seam (`ServiceAPI`), the in-process commands and the listeners, delegated to the parts."""

    commands: Commands
    telemetry: Telemetry

    # ================================================================= the seam and the commands
    @property
    def state(self) -> ServiceState:
        return self.commands.state

    def submit(self, request: api.Request) -> api.Reply:
        """The one way a front-end commands the robot (`Commands.submit`)."""
        return self.commands.submit(request)

    def motion_owner(self) -> Principal | None:
        """The principal driving the robot now (None when nothing runs)."""
        return self.commands.motion_owner()

    def arm(self) -> JSON:
        return self.commands.arm()

    def disarm(self) -> JSON:
        return self.commands.disarm()

    def start_trajectory(self, spec: object, owner: str | None = None) -> JSON:
        return self.commands.start_trajectory(spec, owner)

    def teleop(
        self,
        v_m_s: float,
        omega_rad_s: float,
        owner: str | None = None,
        lease: str | None = None,
        *,
        source: str = "teleop",
        latch_on_timeout: bool = True,
        timeout_s: float | None = None,
    ) -> JSON:
        return self.commands.teleop(
            v_m_s, omega_rad_s, owner, lease, source=source, latch_on_timeout=latch_on_timeout, timeout_s=timeout_s
        )

    def stop(self, cause: str = "operator stop", *, principal: Principal = LOCAL) -> JSON:
        return self.commands.stop(cause, principal=principal)

    def estop(self, source: str = "local", *, principal: Principal = LOCAL) -> JSON:
        return self.commands.estop(source, principal=principal)

    def reset(self, *, principal: Principal = LOCAL) -> JSON:
        return self.commands.reset(principal=principal)

    def odometry_reset(self) -> JSON:
        return self.commands.odometry_reset()

    def heartbeat(self, owner: str, lease: str | None = None) -> JSON:
        return self.commands.heartbeat(owner, lease)

    def owner_lost(self, owner: str, lease: str | None = None) -> JSON:
        return self.commands.owner_lost(owner, lease)

    def release(self, lease: str | None) -> JSON:
        return self.commands.release(lease)

    # ================================================================= listeners (the telemetry part)
    def add_listener(self, kind: str, callback: Callable[[JSON], None]) -> Callable[[], None]:
        """Subscribe to telemetry / odom / state / event; returns an unsubscribe function."""
        return self.telemetry.add_listener(kind, callback)

    def subscribe_state(self, callback: Callable[[api.StateChange], None]) -> Callable[[], None]:
        """Typed state changes (the seam's side of the `state` listener)."""

        def on(d: JSON) -> None:
            sc = api.StateChange.from_dict(d)
            if sc is not None:
                callback(sc)

        return self.add_listener("state", on)

    def subscribe_events(self, callback: Callable[[api.ServiceEvent], None]) -> Callable[[], None]:
        """Typed events: stops with their cause, e-stops and resets with who, refusals with the rule."""
        return self.add_listener("event", lambda d: callback(api.ServiceEvent.from_dict(d)))

    # ================================================================= the motion, as the ticker reads it
    def current_trajectory(self) -> _Trajectory | None:
        return self.commands.motion.traj

    def end_trajectory(self) -> None:
        self.commands.end_trajectory()

    def current_controller(self) -> tuple[Controller | None, VelocityMapper | None]:
        m = self.commands.motion  # read here, not through a second call: the step asks every tick
        return m.controller, m.mapper

    def _reset_motion(self) -> None:
        self.commands.reset_motion()

    @property
    def listener_errors(self) -> int:
        return self.telemetry.listener_errors

    @property
    def last_telemetry(self) -> JSON | None:
        """The newest tick's telemetry dict (None before the first tick anyone listened to)."""
        rec = self.telemetry.last
        return None if rec is None else rec.as_dict()

    def add_record_listener(self, kind: str, callback: Callable[[Any], None]) -> Callable[[], None]:
        """Typed records: `TelemetryRecord` per tick ("telemetry"), `RobotState` per SIP ("odom")."""
        return self.telemetry.add_record_listener(kind, callback)
