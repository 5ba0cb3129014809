"""Typed per-tick telemetry: the record the service builds once per tick, and its two renderings.

`TelemetryRecord` is built by the service's telemetry part after the command is written. Typed
listeners get the record itself; `as_dict()` is the plain dict that `add_listener("telemetry")`
callbacks have always received, and `payload(robot_id)` the `Telemetry` schema's fields, worked
out from the typed fields (the heading error once, here) instead of from the dict. Odometry's
record is `RobotState` itself; `odom_fields` is its `Odom` payload. Both renderings agree field for
field with `payloads.telemetry_payload` / `payloads.odom_payload` of the dicts
(tests/test_telemetry_records.py), so the JSON on the wire is the same bytes either way.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, Protocol, overload

from p3dx_rt.payloads import _ERRORS, _ESTIMATES, _ODOM_FIELDS, _SLIDING, _ms, _num, _state_name

if TYPE_CHECKING:
    from p3dx_rt.controller import ControlOutput
    from p3dx_rt.loopstats import TickStats
    from p3dx_rt.reference import RefSample
    from p3dx_rt.state import RobotState

__all__ = ["RecordSource", "TelemetryRecord", "odom_fields"]

JSON = dict[str, Any]


@dataclass(frozen=True, slots=True)
class TelemetryRecord:
    """One tick as the operator sees it: the state used, the reference, the command, the timing."""

    t: float
    k: int
    state: str  # the service state's name when the record was built
    st: RobotState | None  # the SIP the tick used (None: no state)
    ref: RefSample | None  # the reference sample at k (None: no trajectory step ran)
    v_m_s: float  # the gated command (SI)
    omega_rad_s: float
    v_mm_s: int  # ... as written (VEL, RVEL)
    omega_deg_s: int
    tick: TickStats
    misses: int
    guard: JSON  # the collision guard's compact view
    out: ControlOutput | None  # the controller's output (None: no step); immutable, read when rendered
    position_error_m: float | None
    heading_error_rad: float | None

    @classmethod
    def build(
        cls,
        tick: TickStats,
        *,
        state: str,
        st: RobotState | None,
        ref: RefSample | None,
        out: ControlOutput | None,
        command: tuple[float, float, int, int],
        misses: int,
        guard: JSON,
    ) -> TelemetryRecord:
        err = head = None
        if st is not None and ref is not None:
            err = math.hypot(st.x - ref.x, st.y - ref.y)
            head = math.remainder(_num(st.theta, 0.0) - _num(ref.theta, 0.0), 2 * math.pi)
        v, w, v_mm, w_deg = command
        return cls(tick.t, tick.k, state, st, ref, v, w, v_mm, w_deg, tick, misses, guard, out, err, head)

    @property
    def controller(self) -> JSON | None:
        """The controller output's scalar fields (None: no step), as the listener dict carries them."""
        out = self.out
        if out is None:
            return None
        return {k: v for k, v in out.as_dict().items() if isinstance(v, (int, float, str))}

    def as_dict(self) -> JSON:
        """The listener dict (`add_listener("telemetry")`), key for key as it has always been."""
        st, ref = self.st, self.ref
        d: JSON = {
            "t": self.t,
            "k": self.k,
            "state": self.state,
            "pose": None if st is None else {"x": st.x, "y": st.y, "theta": st.theta},
            "velocity": None if st is None else {"v": st.v, "omega": st.omega},
            "reference": None if ref is None else {"x": ref.x, "y": ref.y, "theta": ref.theta},
            "position_error_m": self.position_error_m,
            "command": {
                "v_m_s": self.v_m_s,
                "omega_rad_s": self.omega_rad_s,
                "v_mm_s": self.v_mm_s,
                "omega_deg_s": self.omega_deg_s,
            },
            "tick": self.tick.as_dict(),
            "battery_v": None if st is None else st.battery_v,
            "misses": self.misses,
            "guard": self.guard,
        }
        ctl = self.controller
        if ctl is not None:
            d["controller"] = ctl
        return d

    def payload(self, robot_id: str) -> JSON:
        """The `Telemetry` schema's fields, from the typed fields (no dict round trip)."""
        st, ref, tick = self.st, self.ref, self.tick
        ctl = {} if self.out is None else self.out.as_dict()
        command = {"v_m_s": self.v_m_s, "omega_rad_s": self.omega_rad_s, "v_mm_s": self.v_mm_s}
        command["omega_deg_s"] = self.omega_deg_s
        return {
            "robot_id": robot_id,
            "t": _num(self.t, 0.0),
            "seq": int(self.k or tick.k or 0),
            "state": _state_name(self.state) or "FAULT",
            "pose": None if st is None else {"x": st.x, "y": st.y, "theta": st.theta},
            "reference": None if ref is None else {"x": ref.x, "y": ref.y, "theta": ref.theta},
            "position_error_m": _num(self.position_error_m),
            "heading_error_rad": self.heading_error_rad,
            "velocity": None if st is None else {"v": st.v, "omega": st.omega},
            "command": {k: v for k, v in command.items() if _num(v) is not None},
            "estimates": {k: ctl[k] for k in _ESTIMATES if _num(ctl.get(k)) is not None},
            "sliding": {k: ctl[k] for k in _SLIDING if _num(ctl.get(k)) is not None},
            "errors": {k: ctl[k] for k in _ERRORS if _num(ctl.get(k)) is not None},
            "battery_v": None if st is None else _num(st.battery_v),
            "loop": {
                "lateness_ms": _ms(tick.wake_lateness),
                "sip_age_ms": _ms(tick.sip_age),
                "compute_ms": _ms(tick.compute),
                "write_ms": _ms(tick.write),
                "total_ms": _ms(tick.total),
                "misses": self.misses if isinstance(self.misses, int) else None,
            },
            "guard": self.guard or None,
        }


def odom_fields(robot_id: str, st: RobotState) -> JSON:
    """The `Odom` schema's fields of one state (as `payloads.odom_payload` of its dict)."""
    out: JSON = {
        "robot_id": robot_id,
        "t": _num(st.t, 0.0),
        "seq": int(st.seq or 0),
        "pose": {"x": st.x, "y": st.y, "theta": st.theta},
        "v": st.v,
        "omega": st.omega,
        "sonar": [list(r)[:2] for r in st.sonar],
    }
    for k in _ODOM_FIELDS:
        value = getattr(st, k)
        if value is not None:
            out[k] = value
    return out


class RecordSource(Protocol):
    """What hands out the typed records (the service, or a test's stand-in): a consumer subscribes
    to the kind it wants and reads fields; the returned callable unsubscribes."""

    @overload
    def add_record_listener(
        self, kind: Literal["telemetry"], callback: Callable[[TelemetryRecord], None]
    ) -> Callable[[], None]: ...
    @overload
    def add_record_listener(
        self, kind: Literal["odom"], callback: Callable[[RobotState], None]
    ) -> Callable[[], None]: ...
