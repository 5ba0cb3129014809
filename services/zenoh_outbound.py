"""The bridge's outbound path: prioritised lanes to Zenoh, and the payload adapters.

Why lanes: one output thread used to carry replies, state changes, events and telemetry. A
reliable (congestion BLOCK) put to a subscriber whose callback blocks can wait for seconds, and
everything behind it waited too. Now each class of traffic has its own bounded lane and thread:

- `replies`: answers to queries (the operator is waiting);
- `reliable`: state changes and events, congestion BLOCK, never dropped while the lane has room
  (the bound is far above any burst the service makes; overflow is counted as `events_dropped`);
- `telemetry`: telemetry and odometry, congestion DROP, a short lane: when it is full the newest
  sample is dropped and counted (`telemetry_dropped`) rather than waiting.

A slow subscriber can delay the lane it is on; never the others, and never the event loop:
`submit` only appends to a bounded deque (`lanes.BoundedLane`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any, overload

from p3dx_rt import schemas as S
from p3dx_rt.services.lanes import BoundedLane

log = logging.getLogger("p3dx_rt.zenoh")

LANES: dict[str, int] = {"replies": 1024, "reliable": 8192, "telemetry": 64}


class Outbound:
    """The three lanes; `counters()` for the status reply."""

    def __init__(self, bounds: dict[str, int] | None = None) -> None:
        self.lanes = {
            name: BoundedLane(f"p3dx-zenoh-{name}", n, logger=log) for name, n in {**LANES, **(bounds or {})}.items()
        }

    def start(self) -> None:
        for lane in self.lanes.values():
            lane.start()

    def stop(self, timeout: float = 1.0) -> None:
        for lane in self.lanes.values():
            if lane.is_alive():
                lane.stop(timeout)

    def submit(self, lane: str, fn: Callable[[], None]) -> bool:
        return self.lanes[lane].submit(fn)

    def counters(self) -> dict[str, int]:
        ln = self.lanes
        return {
            "publish_errors": sum(x.errors for x in ln.values()),
            "telemetry_dropped": ln["telemetry"].dropped,
            "events_dropped": ln["reliable"].dropped,
            "replies_dropped": ln["replies"].dropped,
            "reliable_high_water": ln["reliable"].high_water,
        }


# ---------------------------------------------------------------------- payload adapters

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
