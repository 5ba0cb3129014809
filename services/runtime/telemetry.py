"""`Telemetry`: the service's listeners and what they get (state changes, events, odometry, ticks).

An owned part of `RobotService` (`service.telemetry`), built from a clock and two readers (the
service state's name, the guard's compact view) so it is tested on its own
(tests/test_telemetry_records.py). It holds the listener tables and builds each tick's
`TelemetryRecord` once: typed listeners (`add_record_listener`) get the record or the
`RobotState`; plain listeners (`add_listener`) get the dicts they always had, rendered once per
tick or SIP and shared by all of them. A listener that raises is counted (`listener_errors`) and
logged; it never reaches the loop.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal, overload

from p3dx_rt.records import TelemetryRecord
from p3dx_rt.state import RobotState

if TYPE_CHECKING:
    from p3dx_rt.controller import ControlOutput
    from p3dx_rt.loopstats import TickStats
    from p3dx_rt.reference import RefSample
    from p3dx_rt.services.runtime.api import JSON


log = logging.getLogger("p3dx_rt.service")

__all__ = ["LISTENER_KINDS", "RECORD_KINDS", "Telemetry", "state_dict"]

LISTENER_KINDS = ("telemetry", "odom", "state", "event")
#: kinds with a typed record: "telemetry" -> `TelemetryRecord`, "odom" -> `RobotState`
RECORD_KINDS = ("telemetry", "odom")


class Telemetry:
    """Listener tables, `publish`/`event`, and the per-tick record (see the module docstring)."""

    def __init__(
        self,
        clock: Callable[[], float],
        *,
        state_name: Callable[[], str],
        guard_view: Callable[[], JSON],
    ) -> None:
        self._clock = clock
        self._state_name = state_name
        self._guard_view = guard_view
        self._plain: dict[str, list[Callable[[JSON], None]]] = {k: [] for k in LISTENER_KINDS}
        self._typed: dict[str, list[Callable[[Any], None]]] = {k: [] for k in RECORD_KINDS}
        self.listener_errors = 0
        self.last: TelemetryRecord | None = None  # the newest tick record built

    # ------------------------------------------------------------------ subscriptions
    def add_listener(self, kind: str, callback: Callable[[JSON], None]) -> Callable[[], None]:
        """Plain dicts of `kind` (telemetry / odom / state / event); returns the unsubscribe."""
        if kind not in self._plain:
            raise ValueError(f"unknown listener kind {kind!r}; choose one of {LISTENER_KINDS}")
        return _subscribe(self._plain[kind], callback)

    @overload
    def add_record_listener(
        self, kind: Literal["telemetry"], callback: Callable[[TelemetryRecord], None]
    ) -> Callable[[], None]: ...
    @overload
    def add_record_listener(
        self, kind: Literal["odom"], callback: Callable[[RobotState], None]
    ) -> Callable[[], None]: ...
    @overload
    def add_record_listener(self, kind: str, callback: Callable[[Any], None]) -> Callable[[], None]: ...
    def add_record_listener(self, kind: str, callback: Callable[[Any], None]) -> Callable[[], None]:
        """Typed records: `TelemetryRecord` per tick ("telemetry"), `RobotState` per SIP ("odom")."""
        if kind not in self._typed:
            raise ValueError(f"no typed record for {kind!r}; choose one of {RECORD_KINDS}")
        return _subscribe(self._typed[kind], callback)

    def wants(self, kind: str) -> bool:
        """Whether anyone listens to `kind` (plain or typed): nothing is built for nobody."""
        return bool(self._plain[kind]) or bool(self._typed.get(kind))

    # ------------------------------------------------------------------ publishing
    def publish(self, kind: str, payload: JSON) -> None:
        """`payload` to every plain listener of `kind`."""
        self._deliver(kind, self._plain[kind], payload)

    def event(self, kind: str, payload: JSON) -> None:
        """An event: its kind, the time and the service state, then the payload's fields."""
        self.publish("event", {"kind": kind, "t": self._clock(), "state": self._state_name(), **payload})

    def odom(self, st: RobotState) -> None:
        """One SIP's state: typed listeners get it as is, plain ones its dict."""
        self._deliver("odom", self._typed["odom"], st)
        if self._plain["odom"]:
            self.publish("odom", state_dict(st))

    def tick(
        self,
        tick: TickStats,
        st: RobotState | None,
        ref: RefSample | None,
        out: ControlOutput | None,
        command: tuple[float, float, int, int],
        misses: int,
    ) -> TelemetryRecord | None:
        """Build the tick's record once (None when nobody listens) and hand it out."""
        if not self.wants("telemetry"):
            return None
        rec = TelemetryRecord.build(
            tick,
            state=self._state_name(),
            st=st,
            ref=ref,
            out=out,
            command=command,
            misses=misses,
            guard=self._guard_view(),
        )
        self.last = rec
        self._deliver("telemetry", self._typed["telemetry"], rec)
        if self._plain["telemetry"]:
            self.publish("telemetry", rec.as_dict())
        return rec

    def _deliver(self, kind: str, listeners: list[Callable[[Any], None]], payload: object) -> None:
        for cb in tuple(listeners):
            try:
                cb(payload)
            except Exception:  # noqa: BLE001 - a listener bug must not hurt the loop
                self.listener_errors += 1
                log.exception("%s listener failed", kind)


def _subscribe(table: list[Callable[[Any], None]], callback: Callable[[Any], None]) -> Callable[[], None]:
    table.append(callback)

    def unsubscribe() -> None:
        if callback in table:
            table.remove(callback)

    return unsubscribe


def jsonable(obj: object) -> object:
    """A value as plain JSON types (named tuples and dataclasses as dicts, anything else as str)."""
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    if hasattr(obj, "_asdict"):
        return {k: jsonable(v) for k, v in obj._asdict().items()}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    return str(obj)


_jsonable = jsonable
_STATE_FIELDS = tuple(f.name for f in dataclasses.fields(RobotState))


def state_dict(st: RobotState) -> JSON:
    """`RobotState.as_dict()` without its recursive copy (every field is immutable): once per SIP."""
    d = {name: getattr(st, name) for name in _STATE_FIELDS}
    d["sonar"] = [list(r) for r in st.sonar]
    return d
