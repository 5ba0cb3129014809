"""What the SDK hands back: how a run ended (`Outcome`, `RunResult`) and the sentences that say why.

The wire messages themselves are the service's schemas (`p3dx_rt.schemas`: `Telemetry`, `Odom`,
`StateChange`, `Event`, `Status`); this module adds only what a client derives from them. The stop
and guard sentences live here so that the SDK and the CLI say the same thing about the same stop.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from pydantic import ValidationError

from p3dx_rt import schemas as S

__all__ = [
    "Outcome",
    "RunResult",
    "classify_stop",
    "guard_hold",
    "guard_disabled",
    "guard_status_hold",
]


class Outcome(enum.StrEnum):
    """How a motion ended."""

    FINISHED = "finished"  # the trajectory (or the requested duration) ran to its end
    STOPPED = "stopped"  # this client stopped it, or a safety rule did (bumper, stall, tracking, guard)
    ESTOPPED = "estopped"  # an e-stop (anyone's, fleet e-stop included)
    FAULT = "fault"  # the robot or its link failed
    DEADMAN = "deadman"  # the lease or the client's token lapsed (a frozen or cut-off client)
    PREEMPTED = "preempted"  # another client stopped it


@dataclass(frozen=True)
class RunResult:
    """The end of one run: `outcome`, the service's `reason`, and what the telemetry showed."""

    outcome: Outcome
    reason: str
    duration_s: float
    rms_position_error_m: float | None
    max_position_error_m: float | None
    samples: int = 0

    @property
    def ok(self) -> bool:
        return self.outcome is Outcome.FINISHED

    def raise_for_outcome(self) -> RunResult:
        """This result if the run finished, else `MotionStopped` with the cause."""
        from p3dx_rt.sdk.errors import MotionStopped

        if not self.ok:
            raise MotionStopped(self.reason, self.outcome.value)
        return self


_DEADMAN = ("trajectory lease expired", "trajectory owner lost", "teleop setpoint timeout", "setpoint stream ended")


def classify_stop(reason: str, new_state: str | None, *, we_stopped: bool = False) -> Outcome:
    """The outcome of a transition out of RUNNING, from the service's reason and the new state."""
    r = (reason or "").strip()
    if new_state == "ESTOP" or r.startswith("e-stop"):
        return Outcome.ESTOPPED
    if new_state in ("FAULT", "DISCONNECTED", "CONNECTING"):
        return Outcome.FAULT
    if r.startswith("trajectory finished"):
        return Outcome.FINISHED
    if r.startswith(_DEADMAN):
        return Outcome.DEADMAN
    if r.startswith("released by its owner"):
        return Outcome.STOPPED
    if r.startswith("operator stop"):
        return Outcome.STOPPED if we_stopped else Outcome.PREEMPTED
    return Outcome.STOPPED


def describe_stop(outcome: Outcome, reason: str) -> str:
    """One sentence for a stop, naming its cause."""
    r = reason or "no reason given"
    if outcome is Outcome.ESTOPPED:
        src = r.removeprefix("e-stop from ").strip()
        return f"stopped by an e-stop from {src}" if src and src != r else f"stopped by an e-stop ({r})"
    if outcome is Outcome.FAULT:
        return f"stopped by a fault: {r}"
    if outcome is Outcome.DEADMAN:
        return f"stopped by the dead-man: {r}"
    if outcome is Outcome.PREEMPTED:
        return "stopped by another client (operator stop)"
    if outcome is Outcome.FINISHED:
        return "trajectory finished"
    return f"motion stopped: {r}"


#: a speed cap at or below this is a hold (the robot stands), above it a slow-down
HOLD_M_S = 0.02


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def guard_hold(guard: S.GuardSample | Mapping[str, Any] | None, v_cmd: float) -> str | None:
    """Why the collision guard holds a command of speed `v_cmd` back (telemetry's `guard`, as parsed;
    a plain mapping is read as one): "holds" when it stands the robot, "slows" when it caps it below
    half the command; None otherwise (and for a mapping that is not a guard sample)."""
    if isinstance(guard, Mapping):
        try:
            guard = S.GuardSample.model_validate({"enabled": True, **guard})
        except ValidationError:
            return None
    if guard is None or not guard.enabled or not guard.limited:
        return None
    fwd = v_cmd >= 0
    cap = guard.v_max_fwd if fwd else guard.v_max_rev
    if cap is None or (abs(v_cmd) > 0 and cap >= 0.5 * abs(v_cmd)):
        return None
    side = "ahead" if fwd else "behind"
    why = (guard.reason_fwd if fwd else guard.reason_rev) or "obstacle"
    free = guard.free_fwd_m if fwd else guard.free_rev_m
    near, sonar = guard.nearest_m, guard.nearest_sonar
    verb = "holds the robot" if cap <= HOLD_M_S else "slows the robot"
    parts = [f"collision guard {verb}: {why.replace('_', ' ')} {side}"]
    if free is not None:
        parts.append(f"free {free:.2f} m")
    if near is not None:
        parts.append(f"nearest echo {near:.2f} m" + (f" (sonar {sonar})" if sonar is not None else ""))
    parts.append(f"speed capped at {cap:.2f} m/s")
    return ", ".join(parts)


def _dig(d: Any, *path: str) -> Any:
    for k in path:
        if not isinstance(d, Mapping):
            return None
        d = d.get(k)
    return d


def guard_disabled(status: Mapping[str, Any] | None) -> bool:
    """True when the status says the collision guard is switched off (looked up by key wherever a
    service version puts it: the live safety view, the config, or top-level sections)."""
    for path in (
        ("service", "safety", "collision", "enabled"),
        ("safety", "collision", "enabled"),
        ("service", "config", "safety", "collision", "enabled"),
        ("config", "safety", "collision", "enabled"),
        ("safety", "collision_enabled"),
        ("config", "collision_enabled"),
    ):
        v = _dig(status, *path)
        if v is False:
            return True
    return False


def guard_status_hold(status: Mapping[str, Any] | None) -> str | None:
    """`status`: the guard's hold from the live safety view, one line, or None when nothing is held."""
    col = _dig(status, "service", "safety", "collision") or _dig(status, "safety", "collision")
    if not isinstance(col, Mapping) or not col.get("enabled", True):
        return None
    latch = col.get("contact_latch")
    held = []
    for side, name in (("front", "ahead"), ("rear", "behind")):
        d = col.get(side)
        if not isinstance(d, Mapping):
            continue
        cap, why = _num(d.get("limit_m_s")), d.get("reason")
        if why in (None, "clear", "guard_off") or cap is None or cap > HOLD_M_S:
            continue
        free = _num(d.get("free_m"))
        txt = f"{str(why).replace('_', ' ')} {name}"
        if free is not None:
            txt += f" (free {free:.2f} m"
            txt += f", sonar {d['sonar']})" if isinstance(d.get("sonar"), int) else ")"
        held.append(txt)
    if latch:
        held.append(f"latched: {latch}")
    return "; ".join(held) if held else None
