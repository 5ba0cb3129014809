"""The service's black box: a rolling recording of the last minutes, written out as an MCAP file
when something goes wrong (a fault, an e-stop, a deadline escalation), so that after an incident
the operator has the seconds before it (and `post_s` after it).

Never blocks the loop: the listener callbacks only `put_nowait` what the service hands them (the
typed `TelemetryRecord` per tick and `RobotState` per SIP, the state and event dicts) into a bounded
queue (a full queue drops the sample and counts it); converting, buffering and writing happen on
the black box's own thread. Triggers are noted outside the queue, so a flood that drops samples
cannot drop the incident. Bounded everywhere: memory (`keep_s`, `max_buffer_bytes`), disk
(`max_files`, `max_dir_bytes`), and at most one file per `min_interval_s` (a stream of e-stop puts
cannot rotate the first incident out of the directory in minutes).
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import re
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from p3dx_rt import schemas as S
from p3dx_rt.recording import TRIGGER_EVENTS, TRIGGER_STATES, BlackboxConfig, RollingBuffer, Sample
from p3dx_rt.records import RecordSource, TelemetryRecord, odom_fields
from p3dx_rt.state import RobotState

if TYPE_CHECKING:
    from p3dx_rt.services.runtime.api import JSON

    #: one queued sample: its kind, what the service handed over, and when it arrived (ns)
    Item = tuple[str, TelemetryRecord | RobotState | JSON, int]


__all__ = ["BlackBox", "BlackboxConfig"]

log = logging.getLogger("p3dx_rt.blackbox")
_KIND_TOPIC = {"telemetry": "telemetry", "odom": "odom", "state": "state", "event": "events"}
PREFIX = "blackbox-"


class BlackBoxHost(RecordSource, Protocol):
    """What the box listens to: typed telemetry and odometry, plain state changes and events (the
    two dicts the service already has; their MCAP payloads are built from those keys)."""

    def add_listener(self, kind: str, callback: Callable[[JSON], None]) -> Callable[[], None]: ...


class BlackBox:
    """A listener component: `BlackBox(cfg, robot_id).attach(service)`, `close()` at exit."""

    def __init__(self, config: BlackboxConfig, robot_id: str, *, clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.config = config
        self.robot_id = robot_id
        self.prefix = f"p3dx/{robot_id}"
        self.clock_ns = clock_ns
        self.buffer = RollingBuffer(config.keep_s, config.max_buffer_bytes)
        self._q: queue.Queue[Item | None] = queue.Queue(maxsize=config.queue_max)
        self._triggers: list[tuple[int, str]] = []
        self._tlock = threading.Lock()
        self._unsub: list[Callable[[], None]] = []
        self._thread = threading.Thread(target=self._run, name="p3dx-blackbox", daemon=True)
        self._last_write_ns: int | None = None
        self._pending_due_ns: int | None = None
        self._pending_reasons: list[str] = []
        self.files: list[Path] = []
        self.counters = {
            "samples": 0,
            "dropped": 0,
            "bad": 0,
            "triggers": 0,
            "files": 0,
            "write_errors": 0,
            "deleted": 0,
        }

    # ------------------------------------------------------------------ loop side
    def attach(self, service: BlackBoxHost) -> BlackBox:
        self._unsub += [
            service.add_record_listener("telemetry", self._sampler("telemetry")),
            service.add_record_listener("odom", self._sampler("odom")),
            service.add_listener("state", self._on_state),
            service.add_listener("event", self._on_event),
        ]
        self._thread.start()
        return self

    def _sampler(self, kind: str) -> Callable[[TelemetryRecord | RobotState | JSON], None]:
        def cb(item: TelemetryRecord | RobotState | JSON) -> None:
            self._put(kind, item, self.clock_ns())

        return cb

    def _on_state(self, d: JSON) -> None:
        now = self.clock_ns()
        if str(d.get("to")) in TRIGGER_STATES:
            self.trigger(f"state {d.get('to')}", now)
        self._put("state", d, now)

    def _on_event(self, d: JSON) -> None:
        now = self.clock_ns()
        if d.get("kind") in TRIGGER_EVENTS:
            self.trigger(str(d.get("kind")), now)
        self._put("event", d, now)

    def _put(self, kind: str, item: TelemetryRecord | RobotState | JSON, now_ns: int) -> None:
        try:
            self._q.put_nowait((kind, item, now_ns))
        except queue.Full:
            self.counters["dropped"] += 1

    def trigger(self, reason: str, now_ns: int | None = None) -> None:
        """Ask for an incident file (any thread; never blocks)."""
        with self._tlock:
            self._triggers.append((self.clock_ns() if now_ns is None else now_ns, reason))
        self.counters["triggers"] += 1

    def close(self, timeout: float = 5.0) -> None:
        """Detach, write a pending incident now, stop the thread."""
        for u in self._unsub:
            u()
        self._unsub.clear()
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join(timeout)

    # ------------------------------------------------------------------ thread side
    def _run(self) -> None:
        try:
            self.config.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            log.error("black box directory %s: %s (incidents will not be written)", self.config.directory, exc)
        while True:
            try:
                item = self._q.get(timeout=0.1)
            except queue.Empty:
                item = ()  # type: ignore[assignment]
            if item is None:
                self._take_triggers()
                if self._pending_due_ns is not None:
                    self._write(self.clock_ns())
                return
            if item:
                self._add(*item)
            self._take_triggers()
            # a sample's own receive time decides (the file then ends with the first sample past
            # the due time, whatever the thread's lag); the clock only when nothing arrives
            now = item[2] if item else self.clock_ns()
            if self._pending_due_ns is not None and now >= self._pending_due_ns:
                try:
                    self._write(now)
                except Exception:  # noqa: BLE001 - the box keeps recording whatever one write did
                    self.counters["write_errors"] += 1
                    log.exception("black box write failed")

    def _add(self, kind: str, item: TelemetryRecord | RobotState | JSON, now_ns: int) -> None:
        try:
            model, payload = _convert(kind, self.robot_id, item)
            data = model.model_validate(S.sanitize(payload)).to_json()
        except Exception:  # noqa: BLE001 - one odd sample must not stop the box
            self.counters["bad"] += 1
            return
        t = payload.get("t")
        pub = int(t * 1e9) if isinstance(t, (int, float)) and math.isfinite(t) and 0 <= t < 1e10 else now_ns
        self.buffer.add(Sample(now_ns, pub, f"{self.prefix}/{_KIND_TOPIC[kind]}", data))
        self.counters["samples"] += 1

    def _take_triggers(self) -> None:
        with self._tlock:
            got, self._triggers = self._triggers, []
        for t_ns, reason in got:
            due = t_ns + int(self.config.post_s * 1e9)
            if self._last_write_ns is not None:  # coalesce: one file per min_interval_s
                due = max(due, self._last_write_ns + int(self.config.min_interval_s * 1e9))
            self._pending_due_ns = due if self._pending_due_ns is None else min(due, self._pending_due_ns)
            if reason not in self._pending_reasons:
                self._pending_reasons.append(reason)

    def _write(self, now_ns: int) -> None:
        from p3dx_rt.services.data.record_mcap import McapSink, json_channels

        reasons = self._pending_reasons[:8]
        self._pending_due_ns, self._pending_reasons = None, []
        self._last_write_ns = now_ns
        samples = self.buffer.snapshot()
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(now_ns / 1e9))
        tag = re.sub(r"[^A-Za-z0-9_-]+", "-", reasons[0] if reasons else "incident")[:32]
        d = self.config.directory
        path = d / f"{PREFIX}{self.robot_id}-{stamp}-{now_ns % 1_000_000_000 // 1_000_000:03d}-{tag}.mcap"
        part = path.with_suffix(".mcap.part")
        try:
            sink = McapSink(
                part,
                json_channels(self.prefix, ("telemetry", "odom", "state", "events")),
                compression=self.config.compression,
                metadata={
                    "robot_id": self.robot_id,
                    "reasons": "; ".join(reasons),
                    "written_unix_ns": str(now_ns),
                    "keep_s": str(self.config.keep_s),
                },
            )
            try:
                for s in samples:
                    sink.write(s)
            finally:
                sink.close()
            part.rename(path)
        except OSError as exc:
            self.counters["write_errors"] += 1
            log.error("black box: cannot write %s: %s", path, exc)
            with contextlib.suppress(OSError):
                part.unlink(missing_ok=True)
            return
        self.files.append(path)
        self.counters["files"] += 1
        log.warning(
            "black box: %d samples (%.0f s) before %s written to %s",
            len(samples),
            (samples[-1].log_ns - samples[0].log_ns) / 1e9 if samples else 0.0,
            ", ".join(reasons),
            path,
        )
        self._rotate(keep=path)

    def _rotate(self, keep: Path) -> None:
        """Delete the oldest incident files beyond max_files / max_dir_bytes (never the newest)."""
        try:
            files = sorted(self.config.directory.glob(f"{PREFIX}*.mcap"), key=lambda p: p.stat().st_mtime)
        except OSError:
            return
        sizes = {p: _size(p) for p in files}
        total = sum(sizes.values())
        while files and (len(files) > self.config.max_files or total > self.config.max_dir_bytes):
            old = files.pop(0)
            if old == keep:
                break
            try:
                old.unlink()
                self.counters["deleted"] += 1
            except OSError:
                pass
            total -= sizes[old]

    def status(self) -> JSON:
        return {
            **self.counters,
            "buffered": len(self.buffer),
            "buffer_bytes": self.buffer.bytes,
            "queue": self._q.qsize(),
            "pending": self._pending_due_ns is not None,
        }


def _size(p: Path) -> int:
    try:
        return p.stat().st_size
    except OSError:
        return 0


def _convert(kind: str, robot_id: str, item: TelemetryRecord | RobotState | JSON) -> tuple[type[S._Outbound], JSON]:
    """What the service handed over -> (payload model, fields): the same payloads Zenoh carries
    (the record's own renderings, as the bridge uses them)."""
    if isinstance(item, TelemetryRecord):
        return S.Telemetry, item.payload(robot_id)
    if isinstance(item, RobotState):
        return S.Odom, odom_fields(robot_id, item)
    d = item
    if kind == "state":
        return S.StateChange, {
            "robot_id": robot_id,
            "t": d.get("t"),
            "state": str(d.get("to")),
            "previous": d.get("from") if d.get("from") in S.STATE_NAMES else None,
            "reason": str(d.get("reason") or "")[:500] or None,
        }
    if kind != "event":
        raise TypeError(f"a {kind} sample must be its typed record, not {type(item).__name__}")
    rest = {k: v for k, v in d.items() if k not in ("kind", "t")}
    message = str(rest.pop("reason", rest.pop("message", "")))[:2000]
    return S.Event, {
        "robot_id": robot_id,
        "t": d.get("t"),
        "kind": str(d.get("kind", "event"))[:64],
        "message": message,
        "data": S.sanitize(rest),
    }
