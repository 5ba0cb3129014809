"""The one command seam: typed requests in, typed replies out, every one naming its principal.

Every front-end (the Zenoh JSON bridge, the ROS 2 node, the fleet e-stop, and whatever comes later:
replay, calibration) builds a request with the `Principal` it could verify and calls
`ServiceAPI.submit`. The service consults its `Authority` (p3dx_rt/authority.py) and its safety
supervisor for every request, so the rules live in one place and no front-end can forget one.

A refused request raises nothing across the seam: the `Reply` says `ok=False`, which rule refused
it, and the reason in words an operator can act on. Nothing changes on a refusal.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from p3dx_rt.authority import LOCAL, Front, Principal, Refusal, anonymous
from p3dx_rt.safety import SafetySupervisor, ServiceState
from p3dx_rt.state import RobotState

JSON = dict[str, object]
"""A JSON object as the service hands it around (status, replies, payloads): read it through a schema."""

__all__ = [
    "JSON",
    "Principal",
    "Front",
    "Refusal",
    "LOCAL",
    "anonymous",
    "Arm",
    "Disarm",
    "Stop",
    "Estop",
    "Reset",
    "Teleop",
    "StartTrajectory",
    "Heartbeat",
    "Release",
    "OwnerLost",
    "OdometryReset",
    "Request",
    "Reply",
    "StateChange",
    "ServiceEvent",
    "ServiceAPI",
]


@dataclass(frozen=True, slots=True)
class _Req:
    principal: Principal = LOCAL


@dataclass(frozen=True, slots=True)
class Arm(_Req):
    pass


@dataclass(frozen=True, slots=True)
class Disarm(_Req):
    pass


@dataclass(frozen=True, slots=True)
class Stop(_Req):
    cause: str = "operator stop"


@dataclass(frozen=True, slots=True)
class Estop(_Req):
    source: str = "local"


@dataclass(frozen=True, slots=True)
class Reset(_Req):
    pass


@dataclass(frozen=True, slots=True)
class OdometryReset(_Req):
    pass


@dataclass(frozen=True, slots=True)
class Teleop(_Req):
    v_m_s: float = 0.0
    omega_rad_s: float = 0.0
    lease: str | None = None
    source: str = "teleop"
    latch_on_timeout: bool = True
    timeout_s: float | None = None


@dataclass(frozen=True, slots=True)
class StartTrajectory(_Req):
    spec: object = None  # a spec dict / model, or a PreparedTrajectory built off the loop


@dataclass(frozen=True, slots=True)
class Heartbeat(_Req):
    lease: str | None = None


@dataclass(frozen=True, slots=True)
class Release(_Req):
    lease: str | None = None


@dataclass(frozen=True, slots=True)
class OwnerLost(_Req):
    """A front-end saw the principal's session token vanish."""

    lease: str | None = None


Request = (
    Arm | Disarm | Stop | Estop | Reset | OdometryReset | Teleop | StartTrajectory | Heartbeat | Release | OwnerLost
)


@dataclass(frozen=True, slots=True)
class Reply:
    """What the service answers. `result` is the command's own data (JSON-able).

    A refusal says which rule refused it (`rule`), the kind of refusal for programs (`code`, a
    `Refusal`) and, when someone holding the robot is why, who (`owner`: the Zenoh owner name or
    the principal's key). The `reason` is for people."""

    ok: bool
    command: str
    state: ServiceState
    result: JSON = field(default_factory=dict)
    reason: str = ""
    rule: str | None = None  # which rule refused it (None when ok)
    code: Refusal | None = None  # None when ok
    owner: str | None = None

    @property
    def lease(self) -> str | None:
        v = self.result.get("lease")
        return v if isinstance(v, str) else None


@dataclass(frozen=True, slots=True)
class StateChange:
    """A transition of the service's state machine."""

    t: float
    new: ServiceState
    old: ServiceState | None
    reason: str

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> StateChange | None:
        try:
            new = ServiceState(str(d.get("to") or d.get("state")))
        except ValueError:
            return None
        old_v = d.get("from") or d.get("previous")
        try:
            old = ServiceState(str(old_v)) if old_v is not None else None
        except ValueError:
            old = None
        t = d.get("t")
        return cls(float(t) if isinstance(t, (int, float)) else 0.0, new, old, str(d.get("reason", "")))


@dataclass(frozen=True, slots=True)
class ServiceEvent:
    """Something the owner and the log must know: a stop and its cause, an e-stop and who sent it,
    a refusal and its rule, a reset and who did it, a fault, a warning."""

    kind: str
    t: float
    message: str
    data: Mapping[str, object]

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> ServiceEvent:
        rest = {k: v for k, v in d.items() if k not in ("kind", "t")}
        message = str(rest.pop("reason", rest.pop("message", "")))
        t = d.get("t")
        return cls(str(d.get("kind", "event")), float(t) if isinstance(t, (int, float)) else 0.0, message, rest)


@runtime_checkable
class ServiceAPI(Protocol):
    """The only way anything outside the service commands the robot, and how it learns what happened.

    Telemetry and odometry stay plain per-tick dicts (`add_listener`): they are data, not commands.
    """

    @property
    def state(self) -> ServiceState: ...

    def submit(self, request: Request) -> Reply: ...

    def status(self) -> JSON: ...

    def subscribe_state(self, callback: Callable[[StateChange], None]) -> Callable[[], None]: ...

    def subscribe_events(self, callback: Callable[[ServiceEvent], None]) -> Callable[[], None]: ...

    def add_listener(self, kind: str, callback: Callable[[JSON], None]) -> Callable[[], None]: ...


class HostedService(ServiceAPI, Protocol):
    """What a front-end hosted in the service's own process (the Zenoh bridge) may use beyond the seam:
    the latest robot state (status reports), the limits a plan must fit (planned off the loop), a hold
    of the e-stop hop (abort an inline step), shutdown, and the typed telemetry records (a
    `TelemetryRecord` per tick, a `RobotState` per SIP). None of it commands the robot."""

    latest: RobotState | None
    safety: SafetySupervisor

    def request_shutdown(self) -> None: ...

    def interrupt_step(self) -> bool: ...

    def add_record_listener(self, kind: str, callback: Callable[[Any], None]) -> Callable[[], None]: ...


def command_name(request: Request) -> str:
    """The wire name of a request type (`StartTrajectory` -> `start_trajectory`)."""
    out = []
    for i, ch in enumerate(type(request).__name__):
        if ch.isupper() and i:
            out.append("_")
        out.append(ch.lower())
    return "".join(out)
