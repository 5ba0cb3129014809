"""Recording files: MCAP (and the plain JSONL option) written off the caller's thread, read back
from either, and a truncated MCAP recovered.

Why MCAP: Foxglove, the `mcap` CLI and `ros2 bag` (rosbag2's MCAP storage) open it; it keeps a
schema with every channel, compresses per chunk and has an index for seeking. Every channel here
carries the project's JSON Schema of its payload (`p3dx_rt.schemas`), so a file explains itself.

Crash safety: the writer closes a chunk at least every `flush_s` (and when it reaches
`chunk_size`), so a recorder killed with SIGKILL leaves every chunk before the last flush intact;
only the summary and index at the end are missing. `read_recording` reads such a file up to its
last complete chunk, and `recover` writes a clean, indexed copy of what is there.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import struct
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, NoReturn, Protocol

from p3dx_rt import schemas as S
from p3dx_rt.recording import Sample

if TYPE_CHECKING:
    from mcap.writer import CompressionType

    from p3dx_rt.services.runtime.api import JSON


log = logging.getLogger("p3dx_rt.record")

#: Keys recorded by default (under `p3dx/<robot>/`) and the payload model of each.
KEYS: tuple[str, ...] = ("telemetry", "odom", "state", "events", "status")
MODELS: dict[str, type[S._Outbound]] = {
    "telemetry": S.Telemetry,
    "odom": S.Odom,
    "state": S.StateChange,
    "events": S.Event,
    "status": S.Status,
}
_ROS2 = {"cdr": "ros2msg"}
MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass(frozen=True)
class ChannelSpec:
    """One recorded channel: the Zenoh key it comes from, the MCAP topic it goes to, its schema.

    The ROS 2 output plugs in through these: `key` = the rmw_zenoh key expression, `topic` = the
    ROS topic name, `schema_encoding` "ros2msg", `message_encoding` "cdr", `schema_text` the
    message definition (with its dependencies, as rosbags' msgdef generator writes it).
    """

    key: str
    schema_name: str
    schema_text: bytes
    message_encoding: str = "json"
    schema_encoding: str = "jsonschema"
    topic: str = ""

    @property
    def mcap_topic(self) -> str:
        return self.topic or self.key

    @classmethod
    def of(cls, d: ChannelSpec | Sequence[Any]) -> ChannelSpec:
        """Accept a spec or a (key, schema_name, schema_text, encoding[, topic]) tuple."""
        if isinstance(d, ChannelSpec):
            return d
        if not 4 <= len(d) <= 5:
            raise ValueError(f"channel descriptor {d!r}: (key, schema_name, schema_text, encoding[, topic])")
        key, name, text, enc = d[0], d[1], d[2], d[3]
        topic = d[4] if len(d) == 5 else ""
        if not (isinstance(key, str) and key and isinstance(name, str) and name):
            raise ValueError(f"channel descriptor {d!r}: key and schema name must be non-empty strings")
        if enc not in ("json", "cdr"):
            raise ValueError(f"channel descriptor {key!r}: encoding {enc!r} (json or cdr)")
        data = text.encode() if isinstance(text, str) else bytes(text)
        return cls(
            key=key,
            schema_name=name,
            schema_text=data,
            message_encoding=enc,
            schema_encoding=_ROS2.get(enc, "jsonschema"),
            topic=topic,
        )


def json_channels(prefix: str, keys: Iterable[str] = KEYS) -> list[ChannelSpec]:
    """The project's own channels under `prefix` (`p3dx/<robot>`), each with its JSON Schema."""
    out = []
    for k in keys:
        if k not in MODELS:
            raise ValueError(f"unknown topic {k!r}; choose from {', '.join(KEYS)}")
        model = MODELS[k]
        schema = json.dumps(model.model_json_schema(), separators=(",", ":")).encode()
        out.append(ChannelSpec(key=f"{prefix}/{k}", schema_name=f"p3dx_rt.{model.__name__}", schema_text=schema))
    return out


def _no_constant(name: str) -> NoReturn:
    raise ValueError(f"{name} is not JSON")


def strict_loads(data: bytes | str) -> Any:
    """`json.loads` that refuses NaN / Infinity (a browser's JSON.parse would choke on them)."""
    return json.loads(data, parse_constant=_no_constant)


def stamp_ns(payload: bytes, default_ns: int) -> int:
    """The payload's own stamp `t` (s) in ns; `default_ns` if it has none."""
    try:
        t = json.loads(payload).get("t")
    except (ValueError, AttributeError):
        return default_ns
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t < 0 or t > 1e10:
        return default_ns
    return int(t * 1e9)


# ------------------------------------------------------------------------------------ sinks


class Sink(Protocol):
    def write(self, s: Sample) -> None: ...
    def flush(self) -> None: ...
    def close(self) -> None: ...


def _compression(name: str) -> CompressionType:
    from mcap.writer import CompressionType

    return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[name]


class McapSink:
    """An MCAP file: one channel per spec, chunked, compressed and indexed. Not thread-safe
    (the `Recorder` thread or the black box's writer own it)."""

    def __init__(
        self,
        path: str | Path,
        channels: Iterable[ChannelSpec],
        *,
        compression: str = "zstd",
        chunk_size: int = 256 * 1024,
        metadata: dict[str, str] | None = None,
    ) -> None:
        from mcap.writer import Writer

        self.path = Path(path)
        self._fh: BinaryIO = self.path.open("wb")
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=_compression(compression))
        self._w.start(profile="", library="p3dx-rt")
        self._ids: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.messages = 0
        if metadata:
            self._w.add_metadata("p3dx-rt", {str(k): str(v) for k, v in metadata.items()})
        for spec in channels:
            self.add_channel(spec)
        self._closed = False

    def add_channel(self, spec: ChannelSpec) -> int:
        if spec.mcap_topic in self._ids:
            return self._ids[spec.mcap_topic]
        sid = self._w.register_schema(spec.schema_name, spec.schema_encoding, spec.schema_text)
        cid = self._w.register_channel(spec.mcap_topic, spec.message_encoding, sid, metadata={"zenoh_key": spec.key})
        self._ids[spec.mcap_topic] = cid
        return cid

    def write(self, s: Sample) -> None:
        cid = self._ids.get(s.topic)
        if cid is None:
            raise KeyError(f"no channel for topic {s.topic!r}")
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._w.add_message(cid, log_time=s.log_ns, data=s.data, publish_time=s.publish_ns, sequence=seq)
        self.messages += 1

    def flush(self) -> None:
        """Close the chunk in progress and push it to the file (what a SIGKILL would keep)."""
        self._w.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._w.finish()
        self._fh.close()


class JsonlSink:
    """The plain-text option: one `{"t_rx", "key", "payload"}` object per line."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fh = self.path.open("w", encoding="utf-8")
        self.messages = 0

    def add_channel(self, spec: ChannelSpec) -> int:
        return 0

    def write(self, s: Sample) -> None:
        try:
            payload: Any = json.loads(s.data)
        except ValueError:
            payload = {"raw_hex": s.data.hex()}  # a CDR channel in a JSONL file
        self._fh.write(
            json.dumps({"t_rx": s.log_ns / 1e9, "key": s.topic, "payload": payload}, separators=(",", ":")) + "\n"
        )
        self.messages += 1

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


def open_sink(path: str | Path, channels: Iterable[ChannelSpec], **kw: Any) -> McapSink | JsonlSink:
    """By suffix: `.mcap` -> MCAP, `.jsonl` / `.json` -> JSONL. ValueError for anything else."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".mcap":
        return McapSink(p, channels, **kw)
    if suffix in (".jsonl", ".json", ".ndjson"):
        return JsonlSink(p)
    raise ValueError(f"{p}: unknown format {suffix or '(no suffix)'!r}; use .mcap or .jsonl")


# ------------------------------------------------------------------------------------ recorder


class Recorder(threading.Thread):
    """Writes samples handed over by any thread (`submit` never blocks: a full queue drops and
    counts). Closes a chunk at least every `flush_s`."""

    def __init__(
        self,
        sink: McapSink | JsonlSink,
        *,
        queue_max: int = 10_000,
        flush_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(name="p3dx-recorder", daemon=True)
        self.sink, self.flush_s, self.clock = sink, flush_s, clock
        self.q: queue.Queue[tuple[str, bytes, int, bool] | None] = queue.Queue(maxsize=queue_max)
        self.dropped = 0
        self.bad = 0
        self.errors = 0
        self._stamp: dict[str, bool] = {}

    def submit(self, topic: str, data: bytes, log_ns: int | None = None, *, json_stamp: bool = True) -> None:
        """From a Zenoh thread: copy in, return at once."""
        try:
            self.q.put_nowait((topic, data, time.time_ns() if log_ns is None else log_ns, json_stamp))
        except queue.Full:
            self.dropped += 1

    def run(self) -> None:
        last_flush = self.clock()
        while True:
            try:
                item = self.q.get(timeout=max(0.01, self.flush_s / 4))
            except queue.Empty:
                item = ()  # type: ignore[assignment]
            if item is None:
                break
            if item:
                self._write(*item)
            if self.clock() - last_flush >= self.flush_s:
                last_flush = self.clock()
                try:
                    self.sink.flush()
                except Exception:  # noqa: BLE001 - a full disk must not kill the thread silently
                    self.errors += 1
                    log.exception("recording flush failed")

    def _write(self, topic: str, data: bytes, log_ns: int, json_stamp: bool) -> None:
        if json_stamp:
            try:
                obj = strict_loads(data)
            except ValueError:
                self.bad += 1  # not JSON on a JSON channel: a reader could not decode it
                return
            if not isinstance(obj, dict):
                self.bad += 1
                return
            t = obj.get("t")
            if isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t) and 0 <= t < 1e10:
                pub = int(t * 1e9)
            else:
                pub = log_ns
        else:
            pub = log_ns
        try:
            self.sink.write(Sample(log_ns, pub, topic, data))
        except Exception:  # noqa: BLE001
            self.errors += 1
            log.exception("recording write failed")

    def close(self, timeout: float = 5.0) -> None:
        """Drain, write the summary and index, close the file."""
        self.q.put(None)
        self.join(timeout)
        self.sink.close()


# ------------------------------------------------------------------------------------ reading


@dataclass
class Record:
    """One message read back: MCAP topic, times (ns), payload (dict for JSON, bytes otherwise)."""

    topic: str
    log_ns: int
    publish_ns: int
    payload: Any
    encoding: str = "json"
    schema_name: str = ""


@dataclass
class Recording:
    """Everything read from a file, in file order; `truncated` when it ended mid-record."""

    records: list[Record] = field(default_factory=list)
    channels: dict[str, ChannelSpec] = field(default_factory=dict)
    truncated: bool = False
    error: str = ""

    def payloads(self, suffix: str) -> list[JSON]:
        return [r.payload for r in self.records if r.topic.endswith("/" + suffix) and isinstance(r.payload, dict)]


_TRUNCATION: tuple[type[BaseException], ...] = (EOFError, struct.error, ValueError, KeyError, OSError)


def _mcap_records(fh: BinaryIO, out: Recording, raw: list[tuple[Any, Any]] | None = None) -> None:
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    stops: tuple[type[BaseException], ...] = (McapError, *_TRUNCATION)

    schemas: dict[int, Any] = {}
    chans: dict[int, Any] = {}
    try:
        for rec in StreamReader(fh, record_size_limit=1 << 30).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                chans[rec.id] = rec
                sc = schemas.get(rec.schema_id)
                out.channels[rec.topic] = ChannelSpec(
                    key=rec.metadata.get("zenoh_key", rec.topic),
                    schema_name=sc.name if sc else "",
                    schema_text=sc.data if sc else b"",
                    message_encoding=rec.message_encoding,
                    schema_encoding=sc.encoding if sc else "",
                    topic=rec.topic,
                )
            elif isinstance(rec, Message):
                ch = chans.get(rec.channel_id)
                if ch is None:
                    continue
                data = bytes(rec.data)
                payload: Any = data
                if ch.message_encoding == "json":
                    try:
                        payload = json.loads(data)
                    except ValueError:
                        continue
                out.records.append(
                    Record(
                        ch.topic,
                        rec.log_time,
                        rec.publish_time,
                        payload,
                        ch.message_encoding,
                        out.channels[ch.topic].schema_name,
                    )
                )
                if raw is not None:
                    raw.append((ch.topic, rec))
    except stops as exc:  # a killed writer: keep what was complete
        out.truncated = True
        out.error = f"{type(exc).__name__}: {exc}"
    except Exception as exc:  # noqa: BLE001 - zstd/lz4 errors on a torn chunk
        out.truncated = True
        out.error = f"{type(exc).__name__}: {exc}"


def read_recording(path: str | Path) -> Recording:
    """Read an MCAP or JSONL recording (by its first bytes, not its name). A truncated MCAP is
    read up to its last complete chunk (`truncated` set); torn JSONL lines are skipped."""
    p = Path(path)
    out = Recording()
    with p.open("rb") as fh:
        head = fh.read(8)
        fh.seek(0)
        if head == MCAP_MAGIC:
            _mcap_records(fh, out)
            return out
        for line in fh:
            try:
                rec = json.loads(line)
            except ValueError:
                out.truncated = out.truncated or not line.endswith(b"\n")
                continue
            if not isinstance(rec, dict) or not isinstance(rec.get("key"), str):
                continue
            t = rec.get("t_rx")
            log_ns = int(t * 1e9) if isinstance(t, (int, float)) and math.isfinite(t) else 0
            payload = rec.get("payload")
            pub = stamp_ns(json.dumps(payload).encode(), log_ns) if isinstance(payload, dict) else log_ns
            out.records.append(Record(rec["key"], log_ns, pub, payload))
    return out


def recover(src: str | Path, dst: str | Path, *, compression: str = "zstd") -> tuple[int, bool]:
    """Copy every complete message of a (possibly truncated) MCAP into a new, indexed file.
    Returns (messages copied, whether the source was truncated)."""
    got = Recording()
    raw: list[tuple[Any, Any]] = []
    with Path(src).open("rb") as fh:
        if fh.read(8) != MCAP_MAGIC:
            raise ValueError(f"{src}: not an MCAP file")
        fh.seek(0)
        _mcap_records(fh, got, raw)
    sink = McapSink(
        dst,
        got.channels.values(),
        compression=compression,
        metadata={"recovered_from": str(src), "truncated": str(got.truncated)},
    )
    try:
        for topic, m in raw:
            sink.write(Sample(m.log_time, m.publish_time, topic, bytes(m.data)))
    finally:
        sink.close()
    return len(raw), got.truncated
