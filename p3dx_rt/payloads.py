"""Telemetry and odometry payloads from the service's per-tick and per-SIP dicts.

Pure transformations into the `Telemetry` / `Odom` schema fields, shared by every consumer (the
Zenoh bridge's outbound lane, the black box), so a payload is built one way and nothing downstream
recomputes a field (the heading error is worked out here, once).
"""

from __future__ import annotations

import math
from typing import Any, overload

from p3dx_rt import schemas as S

__all__ = ["telemetry_payload", "odom_payload"]

_ESTIMATES = ("alpha_hat", "pi_hat", "dA_hat", "dP_hat")
_SLIDING = ("S_A", "S_P", "St_P")
_ERRORS = ("e1", "e2", "heading_error")


@overload
def _num(v: Any, default: float) -> float: ...
@overload
def _num(v: Any, default: None = None) -> float | None: ...
def _num(v: Any, default: float | None = None) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return default
    return float(v) if math.isfinite(v) else default


def _ms(v: Any) -> float | None:
    x = _num(v)
    return None if x is None else x * 1000.0


def _state_name(v: Any) -> str | None:
    if v is None:
        return None
    name = getattr(v, "value", v)
    name = str(name)
    return name if name in S.STATE_NAMES else None


def telemetry_payload(robot_id: str, d: dict[str, Any]) -> dict[str, Any]:
    """The service's per-tick dict -> `Telemetry` fields."""
    tick = d.get("tick") or {}
    ctl = d.get("controller") or {}
    ref = d.get("reference")
    heading_err = None
    pose = d.get("pose")
    if pose and ref:
        heading_err = math.remainder(_num(pose.get("theta"), 0.0) - _num(ref.get("theta"), 0.0), 2 * math.pi)
    total = _num(tick.get("total"))
    return {
        "robot_id": robot_id,
        "t": _num(d.get("t"), 0.0),
        "seq": int(d.get("k") or tick.get("k") or 0),
        "state": _state_name(d.get("state")) or "FAULT",
        "pose": pose,
        "reference": ref,
        "position_error_m": _num(d.get("position_error_m")),
        "heading_error_rad": heading_err,
        "velocity": d.get("velocity"),
        "command": {k: v for k, v in (d.get("command") or {}).items() if _num(v) is not None},
        "estimates": {k: ctl[k] for k in _ESTIMATES if _num(ctl.get(k)) is not None},
        "sliding": {k: ctl[k] for k in _SLIDING if _num(ctl.get(k)) is not None},
        "errors": {k: ctl[k] for k in _ERRORS if _num(ctl.get(k)) is not None},
        "battery_v": _num(d.get("battery_v")),
        "loop": {
            "lateness_ms": _ms(tick.get("wake_lateness")),
            "sip_age_ms": _ms(tick.get("sip_age")),
            "compute_ms": _ms(tick.get("compute")),
            "write_ms": _ms(tick.get("write")),
            "total_ms": _ms(total),
            "misses": d.get("misses") if isinstance(d.get("misses"), int) else None,
        },
        "guard": d.get("guard") or None,
    }


_ODOM_FIELDS = (
    "v_left",
    "v_right",
    "battery_v",
    "motors_enabled",
    "moving",
    "stall_left",
    "stall_right",
    "bumpers_front",
    "bumpers_rear",
    "estop_pressed",
    "flags",
    "fault_flags",
)


def odom_payload(robot_id: str, d: dict[str, Any]) -> dict[str, Any]:
    """A `RobotState.as_dict()` -> `Odom` fields."""
    out: dict[str, Any] = {
        "robot_id": robot_id,
        "t": _num(d.get("t"), 0.0),
        "seq": int(d.get("seq") or 0),
        "pose": {"x": d.get("x"), "y": d.get("y"), "theta": d.get("theta")},
        "v": d.get("v"),
        "omega": d.get("omega"),
        "sonar": [list(r)[:2] for r in (d.get("sonar") or [])],
    }
    for k in _ODOM_FIELDS:
        if d.get(k) is not None:
            out[k] = d[k]
    return out
