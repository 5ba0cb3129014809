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

import asyncio
import logging
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import TYPE_CHECKING

import zenoh

from p3dx_rt import schemas as S
from p3dx_rt.authority import Refusal
from p3dx_rt.payloads import _num, _state_name
from p3dx_rt.records import TelemetryRecord, odom_fields
from p3dx_rt.safety import CommandRejected
from p3dx_rt.services.runtime.lanes import BoundedLane

if TYPE_CHECKING:
    from p3dx_rt.authority import Principal
    from p3dx_rt.services.runtime.api import JSON, HostedService, Request, ServiceEvent, StateChange
    from p3dx_rt.services.zenoh.inbound import Inbox, Limits, TokenBucket, Worker
    from p3dx_rt.state import RobotState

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


class BridgeParts:
    """What the bridge's parts (inbound commands, outbound lanes, the fleet latch) share: declared
    once for the type checker; `ZenohBridge.__init__` creates them (nothing is added at run time)."""

    if TYPE_CHECKING:
        service: HostedService
        session: zenoh.Session | None
        robot_id: str
        prefix: str
        loop: asyncio.AbstractEventLoop
        clock: Callable[[], float]
        limits: Limits
        counters: dict[str, int]
        tokens: dict[str, set[str]]
        bound: dict[str, tuple[str, str]]
        owner_confirm_timeout_s: float
        duplicate_check_s: float
        _out: Outbound
        _inbox: Inbox
        _worker: Worker
        _pubs: dict[str, zenoh.Publisher]
        _closed: bool
        _pending: set[asyncio.Future[None]]
        _buckets: dict[str, TokenBucket]
        _build_bucket: TokenBucket
        _build_lock: threading.Lock
        _owner_buckets: OrderedDict[tuple[str, str], TokenBucket]
        _event_bucket: TokenBucket
        _estop_pending: bool
        _last_state: str | None
        _fleet_found: list[str]
        _fleet_seen: set[str]
        _fleet_tokens: dict[str, zenoh.LivelinessToken]

        def _ok(self, query: zenoh.Query | None, command: str, result: object) -> None: ...
        def _refused(self, command: str, exc: Exception, query: zenoh.Query | None) -> None: ...
        def _reply_err(self, query: zenoh.Query, command: str, exc: Exception) -> None: ...
        def _bridge_event(self, kind: str, message: str, data: JSON) -> None: ...
        def _submit(self, request: Request) -> JSON: ...
        def _handle_status(self, query: zenoh.Query) -> None: ...
        def _hold_fleet_estop(self, fid: str, source: str) -> None: ...
        def _principal(self, owner: str | None, tag: str | None) -> Principal: ...
        def _rejected(self, command: str, exc: Exception, via: str) -> None: ...
        def _release_fleet_tokens(self) -> None: ...


_JSON = zenoh.Encoding("application/json")


def refusal_body(command: str, exc: Exception) -> S.CommandError:
    """The `reply_err` payload of a refusal: the reason for people, `code` and `owner` for programs."""
    errors: list[dict[str, object]] = []
    code: Refusal | None = None
    owner: str | None = None
    if isinstance(exc, CommandRejected):
        reason, code, owner = exc.reason, exc.code, exc.owner
    elif isinstance(exc, S.PayloadError):
        reason, errors, code = exc.reason, exc.errors, exc.code
    else:
        reason = str(exc)
    return S.CommandError(
        command=command[:32] or "?",
        reason=reason[:2000],
        errors=S.sanitize(errors),
        code=code,
        owner=None if owner is None else owner[:200],
    )


class BridgeOutput(BridgeParts):
    """The bridge's replies, events and publications (a part of `ZenohBridge`)."""

    # ------------------------------------------------------------------ replies
    def _ok(self, query: zenoh.Query | None, command: str, result: object) -> None:
        self.counters["commands_ok"] += 1
        if query is None:
            return
        data: JSON = {
            "command": command,
            "state": _state_name(self.service.state),
            "result": result if isinstance(result, dict) else {"value": result},
        }
        self._out.submit(
            "replies", lambda: self._reply_model(query, f"{self.prefix}/cmd/{command}", S.CommandResult, data)
        )

    def _reply_model(self, query: zenoh.Query, key: str, model: type[S._Outbound], data: JSON) -> None:
        """Reply on our concrete key (the query's may be a wildcard such as p3dx/*/status)."""
        try:
            try:
                payload = model.model_validate(S.sanitize(data)).to_json()
            except ValueError as exc:  # our own data broke the schema: say so rather than time out
                err = S.CommandError(command=key.rsplit("/", 1)[-1][:32], reason=f"reply not encodable: {exc}"[:2000])
                query.reply_err(err.to_json(), encoding=_JSON)
                return
            query.reply(key, payload, encoding=_JSON)
        finally:
            query.drop()

    def _reply_err(self, query: zenoh.Query, command: str, exc: Exception) -> None:
        body = refusal_body(command, exc).to_json()

        def send() -> None:
            try:
                query.reply_err(body, encoding=_JSON)
            finally:
                query.drop()

        self._out.submit("replies", send)

    def _rejected(self, command: str, exc: Exception, via: str) -> None:
        """Count a refusal; payload errors are published here (the service publishes its own)."""
        self.counters["commands_rejected"] += 1
        if isinstance(exc, S.PayloadError):
            self.counters["payload_errors"] += 1
            if self._event_bucket.take():
                self._bridge_event(
                    "rejected", exc.reason, {"command": command[:64], "via": via, "reason": exc.reason[:500]}
                )

    # ------------------------------------------------------------------ outbound
    def _counters(self) -> dict[str, int]:
        return {**self.counters, **self._out.counters(), "inbox_pending": self._inbox.pending()}

    def _publish(self, name: str, model: type[S._Outbound], data: JSON | Callable[[], JSON]) -> None:
        """Validate, serialise and put on the outbound lane; `data` may be a builder run there too."""
        pub = self._pubs.get(name)
        if pub is None or self._closed:
            return

        def send() -> None:
            fields = data() if callable(data) else data
            pub.put(model.model_validate(S.sanitize(fields)).to_json())
            self.counters["published"] += 1

        self._out.submit("telemetry" if name in ("telemetry", "odom") else "reliable", send)

    def _bridge_event(self, kind: str, message: str, data: JSON) -> None:
        self._publish(
            "events",
            S.Event,
            {"robot_id": self.robot_id, "t": self.clock(), "kind": kind, "message": message[:2000], "data": data},
        )

    # the service's records are immutable: the lane builds the payload from them, off the loop
    def _on_telemetry(self, rec: TelemetryRecord) -> None:
        self._publish("telemetry", S.Telemetry, lambda: rec.payload(self.robot_id))

    def _on_odom(self, st: RobotState) -> None:
        self._publish("odom", S.Odom, lambda: odom_fields(self.robot_id, st))

    def _on_state(self, sc: StateChange) -> None:
        """A typed `StateChange` from the seam: publish it; a motion's end voids its lease."""
        new = sc.new.value
        prev = sc.old.value if sc.old is not None else self._last_state
        self._last_state = new
        if new != "RUNNING":
            self.bound.clear()  # the motion ended: its lease is void
        if self._fleet_tokens and new not in ("ESTOP", "DISCONNECTED"):
            self._release_fleet_tokens()  # reset: this robot no longer holds the fleet e-stop
        self._publish(
            "state",
            S.StateChange,
            {
                "robot_id": self.robot_id,
                "t": _num(sc.t, self.clock()),
                "state": new,
                "previous": prev,
                "reason": sc.reason[:500] or None,
            },
        )

    def _on_event(self, ev: ServiceEvent) -> None:
        """A typed `ServiceEvent` from the seam, published on `events`."""
        self._publish(
            "events",
            S.Event,
            {
                "robot_id": self.robot_id,
                "t": _num(ev.t, self.clock()),
                "kind": ev.kind[:64],
                "message": ev.message[:2000],
                "data": dict(ev.data),
            },
        )
