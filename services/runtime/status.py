"""`status()`: every part of a `RobotService` as the operator sees it, in one JSON object.

Apart from robot_service.py so the service's file stays the place its parts meet; it reads the
service and its parts through their declared attributes (the type checker sees the class).
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import Callable
from typing import TYPE_CHECKING

from p3dx_rt.services.runtime.telemetry import _jsonable

if TYPE_CHECKING:
    from p3dx_rt.services.runtime.api import JSON
    from p3dx_rt.services.runtime.robot_service import RobotService

__all__ = ["service_status"]


def service_status(svc: RobotService, *, started_at: float, loop: asyncio.AbstractEventLoop | None) -> JSON:
    """The status object; `started_at` and `loop` are the service's run facts (uptime, loop kind)."""
    st = svc.latest
    now = svc.clock()
    client = svc.client
    step = svc.ticker.step
    return {
        "robot_id": svc.config.robot_id,
        "state": svc.state.value,
        "t": now,
        "uptime_s": now - started_at,
        "pid": os.getpid(),
        "safety": svc.safety.status(),
        "owner": svc.safety.owner_status(),
        "authority": {
            **svc.authority.status(),
            "motion_by": None if (mb := svc.commands.motion_owner()) is None else mb.as_dict(),
        },
        "battery_v": None if st is None else st.battery_v,
        "failure": svc.failure,
        "loop": {
            "period_s": svc.T,
            "phase_lock": svc.config.loop.phase_lock,
            "event_loop": _loop_kind(loop),
            **svc.stats.summary(),
            "compute_timeouts": step.compute_timeouts,
            "compute_errors": step.compute_errors,
            "inline_steps": step.inline_steps,
            "guard_corrections": svc.guard_corrections,
            "worker_steps": step.worker_steps,
        },
        "connection": {
            "port": svc.config.port,
            "linked": svc.safety.linked,
            "connects": svc.link.connects,
            "connect_failures": svc.link.connect_failures,
            "identity": _jsonable(client.identity) if client is not None else None,
            "sip_age_s": None if st is None else now - st.t,
        },
        "pose": None if st is None else {"x": st.x, "y": st.y, "theta": st.theta},
        "trajectory": svc.commands.trajectory_status(),
        "commands": {
            "written": svc.commands_written,
            "write_errors": svc.write_errors,
            "estop_writes": svc.estop_writes,
            "last": list(svc.last_command),
        },
        "history": [t.as_dict() for t in svc.safety.history[-20:]],
        "systemd": {
            "enabled": svc.notifier.enabled,
            "sent": svc.notifier.sent,
            "watchdog_s": svc.notifier.watchdog_s,
        },
        "listener_errors": svc.telemetry.listener_errors,
        "config": svc.config.summary(),
        **{name: _part(fn) for name, fn in svc.status_parts.items()},
    }


def _part(fn: Callable[[], JSON]) -> JSON:
    """A front-end's own part of the status (its refusals); its failure must not break status."""
    try:
        return fn()
    except Exception as exc:  # noqa: BLE001
        return {"error": repr(exc)}


def _loop_kind(loop: asyncio.AbstractEventLoop | None) -> str | None:
    """Which event loop the service runs on ("uvloop" / "asyncio"), as status tells the operator."""
    if loop is None:
        return None
    return "uvloop" if type(loop).__module__.startswith("uvloop") else "asyncio"
