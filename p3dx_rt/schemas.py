"""Wire schemas of every Zenoh payload (JSON, `application/json`).

Why a module of its own: the robot service, the remote client, the recorder and the fuzzers must
agree byte for byte on what a command or a telemetry sample looks like, and a robot must never
move because a payload was half understood. Every model therefore forbids unknown fields, accepts
finite numbers only, range-checks what it can, carries a `schema_version`, and is parsed only
after its size has been checked (`parse_payload`). Pure: no Zenoh, no I/O.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, ClassVar, Final, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from p3dx_rt.authority import Refusal
from p3dx_rt.trajectories import TrajectorySpec

SCHEMA_VERSION: Final = 1
ENCODING = "application/json"
#: Default upper bound for any inbound payload; a waypoint list is the largest legitimate one.
MAX_PAYLOAD_BYTES = 64 * 1024

# Limits for inbound setpoints. The service applies its own (configured, tighter) limits too;
# these only refuse values no P3-DX could ever mean (its top speed is ~1.2 m/s).
MAX_SPEED_M_S = 2.0
MAX_TURN_RATE_RAD_S = 6.0

STATE_NAMES = ("DISCONNECTED", "CONNECTING", "IDLE", "READY", "RUNNING", "STOPPING", "ESTOP", "FAULT")
StateName = Literal["DISCONNECTED", "CONNECTING", "IDLE", "READY", "RUNNING", "STOPPING", "ESTOP", "FAULT"]

#: A client / owner id is used as one key-expression chunk (`p3dx/<robot>/clients/<owner>`), so it
#: must not contain `/`, wildcards or the verbatim/selector characters.
OwnerId = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
RobotId = OwnerId
#: The capability a motion command returns: whoever holds it commands the robot now. 128 random
#: bits as 32 lower-case hex digits. It travels only in queries and their replies, never in puts.
LeaseId = Annotated[str, Field(pattern=r"^[0-9a-f]{32}$")]
#: A client session's public tag: its owner token is `p3dx/<robot>/clients/<owner>/<tag>`.
#: Not a secret (anyone watching liveliness sees it); it tells two sessions of one name apart.
SessionTag = Annotated[str, Field(pattern=r"^[0-9a-f]{8,32}$")]
Finite = Annotated[float, Field(allow_inf_nan=False)]
ShortText = Annotated[str, Field(max_length=500)]


class PayloadError(ValueError):
    """A payload was refused; `reason` is one human-readable line, `errors` the field details,
    `code` the kind of refusal for programs (a malformed payload unless said otherwise)."""

    def __init__(
        self, reason: str, errors: list[dict[str, Any]] | None = None, *, code: Refusal = Refusal.INVALID
    ) -> None:
        super().__init__(reason)
        self.reason = reason
        self.errors = errors or []
        self.code = code


class _Payload(BaseModel):
    """Common rules: strict types, no extra fields, finite numbers, explicit schema version."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True, frozen=True)
    #: Largest accepted encoded size of this payload.
    max_bytes: ClassVar[int] = 4096

    schema_version: Literal[1] = Field(description="payload schema version; this build speaks 1")

    @field_validator("schema_version", mode="before")
    @classmethod
    def _exactly_int_one(cls, v: Any) -> Any:
        # Literal[1] alone lets `true` and `1.0` through (they compare equal to 1)
        if type(v) is not int:
            raise ValueError(f"unsupported schema_version {v!r}: must be the integer {SCHEMA_VERSION}")
        return v

    def to_json(self) -> bytes:
        return self.model_dump_json(exclude_none=False).encode()


# --------------------------------------------------------------------------------------------
# Commands (operator -> robot)


class SimpleCommand(_Payload):
    """`cmd/arm`, `cmd/disarm`, `cmd/stop`, `cmd/reset`, `cmd/odometry_reset`: nothing but who asks.

    arm, reset and odometry_reset need `owner` and `tag` of a live token `clients/<owner>/<tag>`.
    """

    owner: OwnerId | None = None
    tag: SessionTag | None = Field(None, description="the sender's session tag (its live owner token)")


class ReleaseCommand(_Payload):
    """`cmd/release` (query only): the lease holder gives the robot back (a stop, not latched)."""

    max_bytes: ClassVar[int] = 512
    owner: OwnerId
    lease: LeaseId


class EstopCommand(_Payload):
    """`cmd/estop`. As a put, *any* payload engages the e-stop; this only names the source."""

    source: Annotated[str, Field(max_length=64)] = "zenoh"
    owner: OwnerId | None = Field(None, description="who sends it (with tag: a live token names the latcher)")
    tag: SessionTag | None = None
    fleet: Annotated[str, Field(pattern=r"^[0-9a-f]{8,32}$")] | None = Field(
        None, description="id of a fleet e-stop (one put to every robot); latched robots hold it as a token"
    )


class TeleopCommand(_Payload):
    """`cmd/teleop`: one setpoint of a streamed velocity command (stream it at >= 5 Hz)."""

    max_bytes: ClassVar[int] = 1024
    owner: OwnerId
    tag: SessionTag | None = Field(None, description="the sender's session tag (its owner token); needed to start")
    lease: LeaseId | None = Field(None, description="the lease the first setpoint returned; needed while RUNNING")
    v_m_s: Annotated[float, Field(ge=-MAX_SPEED_M_S, le=MAX_SPEED_M_S, allow_inf_nan=False)]
    omega_rad_s: Annotated[float, Field(ge=-MAX_TURN_RATE_RAD_S, le=MAX_TURN_RATE_RAD_S, allow_inf_nan=False)]
    seq: Annotated[int, Field(ge=0, lt=2**53)] = 0


class HeartbeatCommand(_Payload):
    """`cmd/heartbeat` (query only): the lease holder is still there; renews the lease."""

    max_bytes: ClassVar[int] = 512
    owner: OwnerId
    lease: LeaseId
    seq: Annotated[int, Field(ge=0, lt=2**53)] = 0


class _Outbound(_Payload):
    """Robot -> world payloads: built from the service's Python data (lax number types, the
    version filled in), still no extra fields and finite numbers only."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=False, frozen=True)
    schema_version: Literal[1] = Field(default=SCHEMA_VERSION, description="payload schema version")


class TrajectoryCommand(_Payload):
    """`cmd/trajectory` (alias `cmd/start`): track any trajectory of `p3dx_rt.trajectories`.

    Owned by `owner` through the lease in the reply: while the sender's liveliness token
    `p3dx/<robot>/clients/<owner>/<tag>` exists and heartbeats carrying the lease arrive, the robot
    keeps going; when either stops, the robot stops (latched).
    """

    max_bytes: ClassVar[int] = MAX_PAYLOAD_BYTES
    owner: OwnerId | None = None
    tag: SessionTag | None = None
    trajectory: TrajectorySpec


# --------------------------------------------------------------------------------------------
# Replies


class CommandResult(_Outbound):
    """Reply to a command query that was accepted."""

    ok: Literal[True] = True
    command: Annotated[str, Field(max_length=32)]
    state: StateName | None = None
    result: dict[str, Any] = Field(default_factory=dict)

    @field_validator("result")
    @classmethod
    def _finite(cls, v: dict[str, Any]) -> dict[str, Any]:
        _check_finite_tree(v)
        return v


class CommandError(_Outbound):
    """Payload of a `reply_err`: why the command was refused. Nothing changed."""

    ok: Literal[False] = False
    command: Annotated[str, Field(max_length=32)]
    reason: Annotated[str, Field(max_length=2000)]
    errors: list[dict[str, Any]] = Field(default_factory=list)
    #: the kind of refusal (`p3dx_rt.authority.Refusal`): what a program branches on, not the reason's text
    code: Refusal | None = None
    #: who holds the robot when that is why (the Zenoh owner name, or a principal key such as ros2:<node>)
    owner: Annotated[str, Field(max_length=200)] | None = None


# --------------------------------------------------------------------------------------------
# Telemetry (robot -> world)


class _Part(BaseModel):
    """Nested parts of outbound payloads: same rules, no version of their own."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class Pose(_Part):
    """Planar pose (m, m, rad)."""

    x: Finite
    y: Finite
    theta: Finite


class Velocity(_Part):
    v: Finite
    omega: Finite


class LoopStats(_Part):
    """Numbers of the tick that produced this sample (ms) and running counters."""

    lateness_ms: Finite | None = None
    sip_age_ms: Finite | None = None
    compute_ms: Finite | None = None
    write_ms: Finite | None = None
    total_ms: Finite | None = None
    deadline_met: bool | None = None
    ticks: Annotated[int, Field(ge=0)] | None = None
    misses: Annotated[int, Field(ge=0)] | None = None


class GuardSample(_Part):
    """The sonar collision guard's verdict in this tick (docs/collision.md)."""

    enabled: bool
    v_max_fwd: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] | None = None
    v_max_rev: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] | None = None
    free_fwd_m: Finite | None = Field(None, description="free distance ahead of the body; None = nothing seen")
    free_rev_m: Finite | None = None
    reason_fwd: Annotated[str, Field(max_length=32)] | None = None
    reason_rev: Annotated[str, Field(max_length=32)] | None = None
    rotate_ok: bool | None = None
    nearest_m: Finite | None = None
    nearest_sonar: Annotated[int, Field(ge=0, le=255)] | None = None
    limited: bool | None = Field(None, description="the guard lowered this tick's command")


class Telemetry(_Outbound):
    """`telemetry`: one sample per control tick."""

    max_bytes: ClassVar[int] = 16 * 1024
    robot_id: RobotId
    t: Finite
    seq: Annotated[int, Field(ge=0)] = 0
    state: StateName
    pose: Pose | None = Field(None, description="measured pose; None before the first SIP")
    reference: Pose | None = None
    position_error_m: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] | None = None
    heading_error_rad: Finite | None = None
    velocity: Velocity | None = None
    command: dict[str, Finite] = Field(default_factory=dict)
    estimates: dict[str, Finite] = Field(default_factory=dict, description="adaptive estimates (alpha_hat, ...)")
    sliding: dict[str, Finite] = Field(default_factory=dict, description="sliding variables S_A, S_P")
    errors: dict[str, Finite] = Field(default_factory=dict, description="controller error terms e1, e2, ...")
    battery_v: Finite | None = None
    loop: LoopStats = Field(default_factory=LoopStats)
    trajectory: Annotated[str, Field(max_length=32)] | None = None
    progress: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] | None = None
    guard: GuardSample | None = None


class Odom(_Outbound):
    """`odom`: one sample per SIP (~10 Hz)."""

    max_bytes: ClassVar[int] = 8 * 1024
    robot_id: RobotId
    t: Finite
    seq: Annotated[int, Field(ge=0)] = 0
    pose: Pose
    v: Finite
    omega: Finite
    v_left: Finite | None = None
    v_right: Finite | None = None
    battery_v: Finite | None = None
    motors_enabled: bool | None = None
    moving: bool | None = None
    stall_left: bool | None = None
    stall_right: bool | None = None
    bumpers_front: Annotated[int, Field(ge=0)] | None = None
    bumpers_rear: Annotated[int, Field(ge=0)] | None = None
    estop_pressed: bool | None = None
    flags: Annotated[int, Field(ge=0)] | None = None
    fault_flags: Annotated[int, Field(ge=0)] | None = None
    sonar: list[tuple[Annotated[int, Field(ge=0)], Finite]] = Field(default_factory=list)


class StateChange(_Outbound):
    """`state`: published on every transition (and once when the bridge starts)."""

    robot_id: RobotId
    t: Finite
    state: StateName
    previous: StateName | None = None
    reason: ShortText | None = None


class Event(_Outbound):
    """`events`: faults, e-stops, rejected commands, dead-man trips."""

    robot_id: RobotId
    t: Finite
    kind: Annotated[str, Field(max_length=64)]
    message: Annotated[str, Field(max_length=2000)] = ""
    data: dict[str, Any] = Field(default_factory=dict)

    @field_validator("data")
    @classmethod
    def _finite(cls, v: dict[str, Any]) -> dict[str, Any]:
        _check_finite_tree(v)
        return v


class Status(_Outbound):
    """Reply of the `status` queryable."""

    max_bytes: ClassVar[int] = 64 * 1024
    robot_id: RobotId
    t: Finite
    state: StateName
    service: dict[str, Any] = Field(default_factory=dict, description="the service's own status()")
    loop: dict[str, Any] = Field(default_factory=dict, description="loop statistics (= service.loop), for convenience")
    bridge: dict[str, int] = Field(default_factory=dict, description="Zenoh bridge counters")
    owners: list[OwnerId] = Field(default_factory=list, description="clients with a live token")
    robot: dict[str, Any] = Field(
        default_factory=dict, description="the robot's own last report: battery_v, stall/bumper/STOP flags, age_s"
    )
    served_by: dict[str, Any] = Field(
        default_factory=dict, description="who serves this robot id: pid, host, zid, started (wall clock)"
    )

    @field_validator("service", "loop", "robot", "served_by")
    @classmethod
    def _finite(cls, v: dict[str, Any]) -> dict[str, Any]:
        _check_finite_tree(v)
        return v


# --------------------------------------------------------------------------------------------
# Helpers

M = TypeVar("M", bound=BaseModel)


def _check_finite_tree(value: Any, depth: int = 0) -> None:
    """Reject non-finite floats and absurd nesting inside free-form dicts."""
    if depth > 32:
        raise ValueError("nested too deeply")
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError("non-finite number")
    elif isinstance(value, Mapping):
        for k, v in value.items():
            if not isinstance(k, str):
                raise ValueError("keys must be strings")
            _check_finite_tree(v, depth + 1)
    elif isinstance(value, (list, tuple)):
        for v in value:
            _check_finite_tree(v, depth + 1)
    elif value is not None and not isinstance(value, (str, int, bool)):
        raise ValueError(f"not JSON data: {type(value).__name__}")


def sanitize(value: Any, depth: int = 0) -> Any:
    """Make service-side data JSON-safe for publishing: non-finite floats -> None, tuples -> lists,
    enums -> their name, unknown objects -> str. Outbound only; inbound data is never sanitised."""
    if depth > 32:
        return None
    if isinstance(value, bool) or value is None or isinstance(value, (int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): sanitize(v, depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [sanitize(v, depth + 1) for v in value]
    name = getattr(value, "name", None)
    if isinstance(name, str):  # enums
        return name
    try:  # numpy scalars
        return sanitize(value.item(), depth + 1)
    except AttributeError:
        return str(value)


def _describe(errors: Sequence[Mapping[str, Any]]) -> str:
    parts = []
    for e in errors[:5]:
        loc = ".".join(str(p) for p in e.get("loc", ())) or "payload"
        msg = str(e.get("msg", "invalid")).removeprefix("Value error, ")
        if e.get("type") == "extra_forbidden":
            msg = "unknown field"
        elif e.get("type") == "literal_error" and e.get("loc", ())[-1:] == ("schema_version",):
            msg = f"unsupported schema_version {e.get('input')!r} (this service speaks {SCHEMA_VERSION})"
        elif e.get("type") == "missing" and e.get("loc", ())[-1:] == ("schema_version",):
            msg = f"schema_version is required (this service speaks {SCHEMA_VERSION})"
        parts.append(f"{loc}: {msg}")
    more = f" (+{len(errors) - 5} more)" if len(errors) > 5 else ""
    return "; ".join(parts) + more


def parse_payload(model: type[M], data: bytes | bytearray | memoryview | str, *, max_bytes: int | None = None) -> M:
    """Validate one inbound payload. The size is checked before any parsing, so an oversize
    payload costs nothing. Raises `PayloadError` with a one-line reason."""
    if isinstance(data, str):
        data = data.encode()
    data = bytes(data)
    limit = max_bytes if max_bytes is not None else getattr(model, "max_bytes", MAX_PAYLOAD_BYTES)
    limit = min(limit, MAX_PAYLOAD_BYTES)
    if len(data) > limit:
        raise PayloadError(f"payload too large: {len(data)} bytes > {limit} allowed for {model.__name__}")
    if not data.strip():
        raise PayloadError(f"empty payload; expected a JSON {model.__name__} object")
    _refuse_duplicate_keys(data, model.__name__)
    try:
        # strict all the way down: the nested trajectory models are lax on their own ("1.0" -> 1.0)
        return model.model_validate_json(data, strict=True)
    except ValidationError as exc:
        errors = exc.errors(include_url=False, include_context=False, include_input=False)
        # keep `input` only for the schema-version message
        raw = exc.errors(include_url=False, include_context=False)
        for e, r in zip(errors, raw, strict=True):
            if r.get("type") == "literal_error":
                e["input"] = r.get("input")
        clean = [{k: sanitize(v) for k, v in e.items()} for e in errors]
        raise PayloadError(f"invalid {model.__name__}: {_describe(errors)}", clean) from None


class _DuplicateKey(ValueError):
    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key


def _unique_pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


def _refuse_duplicate_keys(data: bytes, name: str) -> None:
    """A key given twice is refused: "last one wins" let `owner` "mallory" then "alice" run as alice.

    Malformed JSON passes through here and is refused by the model's own parser with its message.
    """
    try:
        json.loads(data, object_pairs_hook=_unique_pairs)
    except _DuplicateKey as exc:
        raise PayloadError(
            f"invalid {name}: duplicate key {exc.key[:64]!r} in a JSON object; give each key once "
            "(the payload was refused as a whole, nothing was done)",
            [{"type": "duplicate_key", "loc": [exc.key[:64]], "msg": "duplicate key"}],
        ) from None
    except (ValueError, RecursionError):
        return


def encode(model: BaseModel) -> bytes:
    """Encode an outbound payload (JSON bytes)."""
    return model.model_dump_json().encode()


def all_schemas() -> dict[str, dict[str, Any]]:
    """JSON Schemas of every payload, keyed by the key-expression suffix that carries it."""
    out: dict[str, dict[str, Any]] = {}
    for key, model in payload_models().items():
        out[key] = model.model_json_schema()
    return out


def payload_models() -> dict[str, type[BaseModel]]:
    """Key suffix (after `p3dx/<robot_id>/`) -> payload model."""
    models: dict[str, type[BaseModel]] = {
        "telemetry": Telemetry,
        "odom": Odom,
        "state": StateChange,
        "events": Event,
        "status (reply)": Status,
        "cmd/* (reply)": CommandResult,
        "cmd/* (reply_err)": CommandError,
        "cmd/arm": SimpleCommand,
        "cmd/disarm": SimpleCommand,
        "cmd/stop": SimpleCommand,
        "cmd/reset": SimpleCommand,
        "cmd/odometry_reset": SimpleCommand,
        "cmd/release": ReleaseCommand,
        "cmd/estop": EstopCommand,
        "cmd/teleop": TeleopCommand,
        "cmd/heartbeat": HeartbeatCommand,
    }
    models["cmd/trajectory"] = TrajectoryCommand
    models["cmd/start"] = TrajectoryCommand
    return models


def trajectory_command_model() -> type[_Payload]:
    """The model of `cmd/trajectory` (kept as a function for callers that look it up by key)."""
    return TrajectoryCommand


def dumps_schemas(indent: int = 2) -> str:
    return json.dumps(all_schemas(), indent=indent, sort_keys=True)
