"""Listeners and what they get: state changes, events, odometry and per-tick telemetry."""

from __future__ import annotations

import contextlib
import logging
import math
from typing import TYPE_CHECKING

from p3dx_rt.controller import ControlOutput
from p3dx_rt.loopstats import TickStats
from p3dx_rt.reference import RefSample
from p3dx_rt.safety import ServiceState, Transition
from p3dx_rt.services.runtime.service_core import ServiceCore
from p3dx_rt.state import RobotState

if TYPE_CHECKING:
    from p3dx_rt.services.runtime.api import JSON


log = logging.getLogger("p3dx_rt.service")
S = ServiceState

LISTENER_KINDS = ("telemetry", "odom", "state", "event")


class TelemetryPublisher(ServiceCore):
    """Mixin of `RobotService`: listeners, events and the telemetry record."""

    # ================================================================= publishing
    def _on_transition(self, tr: Transition) -> None:
        log.info("state %s -> %s (%s)", tr.old.value, tr.new.value, tr.reason)
        if tr.old is S.RUNNING and tr.new is not S.RUNNING:
            self._traj = None
            if tr.new is not S.ESTOP:
                self._write_zero()  # now, not at the next tick
        self._publish("state", tr.as_dict())
        with contextlib.suppress(Exception):
            self.notifier.status(tr.new.value)

    def _on_safety_event(self, kind: str, payload: JSON) -> None:
        if kind in ("fault", "estop", "warning"):
            log.warning("%s: %s", kind, payload)
        self._event(kind, payload)

    def _event(self, kind: str, payload: JSON) -> None:
        self._publish("event", {"kind": kind, "t": self.clock(), "state": self.state.value, **payload})

    def _publish(self, kind: str, payload: JSON) -> None:
        for cb in tuple(self._listeners[kind]):
            try:
                cb(payload)
            except Exception:  # noqa: BLE001 - a listener bug must not hurt the loop
                self.listener_errors += 1
                log.exception("%s listener failed", kind)

    def _telemetry(
        self,
        tick: TickStats,
        st: RobotState | None,
        ref: RefSample | None,
        out: ControlOutput | None,
        v: float,
        w: float,
    ) -> JSON:
        pose = None if st is None else {"x": st.x, "y": st.y, "theta": st.theta}
        reference = None if ref is None else {"x": ref.x, "y": ref.y, "theta": ref.theta}
        err = None
        if st is not None and ref is not None:
            err = math.hypot(st.x - ref.x, st.y - ref.y)
        d: JSON = {
            "t": tick.t,
            "k": tick.k,
            "state": self.state.value,
            "pose": pose,
            "velocity": None if st is None else {"v": st.v, "omega": st.omega},
            "reference": reference,
            "position_error_m": err,
            "command": {
                "v_m_s": v,
                "omega_rad_s": w,
                "v_mm_s": self.last_command[0],
                "omega_deg_s": self.last_command[1],
            },
            "tick": tick.as_dict(),
            "battery_v": None if st is None else st.battery_v,
            "misses": self.stats.misses,
            "guard": self.collision.telemetry(),
        }
        if out is not None:
            d["controller"] = {k: out_v for k, out_v in out.as_dict().items() if isinstance(out_v, (int, float, str))}
        return d


def _jsonable(obj: object) -> object:
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    if hasattr(obj, "_asdict"):
        return {k: _jsonable(v) for k, v in obj._asdict().items()}
    if hasattr(obj, "__dataclass_fields__"):
        return {k: _jsonable(getattr(obj, k)) for k in obj.__dataclass_fields__}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    return str(obj)


_STATE_FIELDS: tuple[str, ...] = ()


def state_dict(st: RobotState) -> JSON:
    """`RobotState.as_dict()` without its recursive copy (every field is immutable): once per SIP."""
    global _STATE_FIELDS
    if not _STATE_FIELDS:
        import dataclasses

        _STATE_FIELDS = tuple(f.name for f in dataclasses.fields(st))
    d = {name: getattr(st, name) for name in _STATE_FIELDS}
    d["sonar"] = [list(r) for r in st.sonar]
    return d
