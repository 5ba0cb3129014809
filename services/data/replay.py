"""Replay a recording on Zenoh: the same keys, the recorded spacing at 1x, Nx or as fast as possible.

Why: a dashboard, the Foxglove view or a ROS 2 tool can be developed against a recording without a
robot. Only what a robot *publishes* is replayed: its telemetry, odom, state and events (under the
replayed robot's keys) and the CDR channels of the ROS 2 output (under a replay ROS namespace,
`/replay/odom` by default). A recording never commands: before anything is published, every
channel and record key, and every key replay would publish on, is checked against the one table
of command keys (`command_keys`) by key-expression intersection; one hit refuses the whole file.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from p3dx_rt.recording import Pacer
from p3dx_rt.services.data.record_mcap import Record, Recording
from p3dx_rt.services.zenoh.command_keys import commanding

if TYPE_CHECKING:
    from p3dx_rt.services.data.record_mcap import ChannelSpec


_OUTBOUND = re.compile(r"^p3dx/([A-Za-z0-9][A-Za-z0-9_.-]{0,63})/(telemetry|odom|state|events)$")
#: a ROS namespace chunk for replayed ROS 2 channels
ROS2_NAMESPACE = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,63}$")
DEFAULT_ROS2_NAMESPACE = "replay"


class ReplayRefused(ValueError):
    """The recording holds a key that commands a robot (or is not a key at all); nothing was published."""


@dataclass
class ReplayStats:
    published: int = 0
    skipped: int = 0
    max_late_s: float = 0.0
    first_ns: int = 0
    last_ns: int = 0


@dataclass
class Plan:
    """What a replay would publish, decided before the first sample goes out."""

    keyed: list[tuple[str, Record]] = field(default_factory=list)
    skipped: int = 0


def _rmw_shaped(chunks: list[str]) -> bool:
    return len(chunks) >= 4 and chunks[0].isdigit() and "::" in chunks[-2]


def resolved_key(key: str, type_name: str | None, type_hash: Callable[[str], str]) -> str:
    """A recorded rmw_zenoh key with its type-hash chunk left as a wildcard (how `record --ros2`
    subscribes) made concrete: a put on a trailing `*` would reach any subscriber whose last chunk
    matches, command topics included. Other keys are returned as they are."""
    chunks = key.split("/")
    if not (_rmw_shaped(chunks) and chunks[-1] == "*"):
        return key
    if not type_name:
        raise ReplayRefused(f"channel {key!r} has a wildcard type hash and no type name to resolve it from")
    try:
        h = type_hash(type_name)
    except Exception as exc:  # noqa: BLE001 - rosbags raises its own errors for an unknown type
        raise ReplayRefused(f"channel {key!r}: type {type_name!r} is unknown to the ROS 2 codec ({exc})") from exc
    return "/".join([*chunks[:-1], h])


def _jazzy_hash(type_name: str) -> str:
    from p3dx_rt.services.ros2 import wire as W

    return W.Codec("jazzy").type_hash(type_name)


def ros2_key(key: str, namespace: str) -> str:
    """A recorded ROS 2 key moved into ROS namespace `namespace`: the rmw_zenoh key
    `<domain>/<name...>/<type>/<hash>` becomes `<domain>/<namespace>/<name...>/<type>/<hash>`,
    a ros2dds-style key `<name...>` becomes `<namespace>/<name...>`."""
    chunks = key.split("/")
    if _rmw_shaped(chunks):
        return "/".join([chunks[0], namespace, *chunks[1:]])
    return f"{namespace}/{key}"


def replay_key(rec: Record, key: str, as_robot: str | None, ros2_namespace: str = DEFAULT_ROS2_NAMESPACE) -> str | None:
    """The key a record goes out on, or None when it is not replayed (status, anything that is not
    a robot's outbound key or a recorded CDR channel). Command keys are refused before this runs."""
    m = _OUTBOUND.match(key)
    if m:
        return f"p3dx/{as_robot}/{m.group(2)}" if as_robot else key
    if rec.encoding == "cdr" and not key.startswith("p3dx/"):
        return ros2_key(key, ros2_namespace)
    return None


def _refuse_commands(keys: Iterable[tuple[str, str]]) -> None:
    for key, where in keys:
        try:
            hits = commanding(key)
        except ValueError as exc:
            raise ReplayRefused(f"{where} {key!r} is not a Zenoh key ({exc}); nothing was published") from exc
        if hits:
            raise ReplayRefused(
                f"{where} {key!r} intersects the command key {hits[0].key!r} ({hits[0].what}): "
                "a recording never commands, so nothing was published. Remove that channel from the file "
                "(e.g. `mcap filter --exclude-topic-regex ...`) and replay again."
            )


def plan(
    recording: Recording,
    *,
    as_robot: str | None = None,
    ros2_namespace: str = DEFAULT_ROS2_NAMESPACE,
    type_hash: Callable[[str], str] = _jazzy_hash,
) -> Plan:
    """Every record's output key, after refusing (ReplayRefused) any key that could command a robot:
    the channels' keys and topics, the records' keys, and the keys they would go out on.

    `type_hash(type_name)` resolves a recorded rmw_zenoh key's wildcard hash (the robot's distro).
    """
    if not ROS2_NAMESPACE.match(ros2_namespace):
        raise ReplayRefused(f"ROS 2 namespace {ros2_namespace!r}: a letter, then letters, digits or _ (one level)")
    resolved: dict[str, str] = {}
    for spec in recording.channels.values():
        resolved[spec.key] = resolved_key(spec.key, spec.schema_name, type_hash)
    _refuse_commands(
        [(resolved[spec.key], f"channel {topic!r} key") for topic, spec in recording.channels.items()]
        + [(topic, "channel topic") for topic in recording.channels if not topic.startswith("/")]
    )
    out = Plan()
    seen: set[str] = set()
    for r in recording.records:
        ch = recording.channels.get(r.topic)
        src = resolved.get(ch.key, ch.key) if ch else r.topic
        if src not in seen:
            seen.add(src)
            _refuse_commands([(src, "record key")])
        key = replay_key(r, src, as_robot, ros2_namespace)
        if key is None:
            out.skipped += 1
            continue
        if key not in seen:
            seen.add(key)
            _refuse_commands([(key, f"replay key (from {src!r})")])
        out.keyed.append((key, r))
    out.keyed.sort(key=lambda kr: kr[1].log_ns)  # stable: file order among equal times
    return out


def encode(rec: Record, as_robot: str | None) -> bytes:
    if isinstance(rec.payload, (bytes, bytearray)):
        return bytes(rec.payload)
    payload = rec.payload
    if as_robot and isinstance(payload, dict) and "robot_id" in payload:
        payload = {**payload, "robot_id": as_robot}
    return json.dumps(payload, separators=(",", ":")).encode()


def replay(
    recording: Recording,
    publish: Callable[[str, bytes, str], None],
    pacer: Pacer,
    *,
    as_robot: str | None = None,
    ros2_namespace: str = DEFAULT_ROS2_NAMESPACE,
    type_hash: Callable[[str], str] = _jazzy_hash,
    stop: Callable[[], bool] = lambda: False,
    planned: Plan | None = None,
) -> ReplayStats:
    """Publish every replayable record in log-time order at the pacer's timing.

    `publish(key, payload, encoding)`; `stop()` is polled between samples (Ctrl-C, SIGTERM).
    Raises ReplayRefused, having published nothing, when a key could command a robot.
    """
    p = planned or plan(recording, as_robot=as_robot, ros2_namespace=ros2_namespace, type_hash=type_hash)
    stats = ReplayStats(skipped=p.skipped)
    if p.keyed:
        stats.first_ns, stats.last_ns = p.keyed[0][1].log_ns, p.keyed[-1][1].log_ns
    for key, r in p.keyed:
        if stop():
            break
        late = pacer.wait(r.log_ns)
        stats.max_late_s = max(stats.max_late_s, late)
        publish(key, encode(r, as_robot), "application/json" if r.encoding == "json" else "application/cdr")
        stats.published += 1
    return stats


def robots_in(records: Iterable[Record], channels: Mapping[str, ChannelSpec]) -> set[str]:
    """Robot ids whose keys the recording holds."""
    out = set()
    for r in records:
        spec = channels.get(r.topic)
        m = _OUTBOUND.match(spec.key if spec else r.topic)
        if m:
            out.add(m.group(1))
    return out
