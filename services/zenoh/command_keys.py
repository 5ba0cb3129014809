"""The one table of keys that command a robot: every robot's Zenoh command keys and every ROS 2
command topic and service, as wildcard key expressions.

Why one table: whatever must never *send* a command (a replayed recording above all) checks a key
against it by key-expression intersection, so `**`, `p3dx/*/cmd/estop` or an rmw_zenoh `cmd_vel`
key in any ROS namespace and domain are all caught. The rows are derived from the key sources
(`remote.Keys`, `fleet_ops.FLEET_ESTOP_KEY`, the ROS 2 endpoint table), so a command key added
there lands here; `tests/test_command_keys.py` checks that every subscriber and queryable the
bridge and the ROS 2 node declare is covered.
"""

from __future__ import annotations

from dataclasses import dataclass

import zenoh

from p3dx_rt.services.remote import fleet as fleet_ops
from p3dx_rt.services.remote.client import Keys
from p3dx_rt.services.ros2 import topics as T
from p3dx_rt.services.ros2.config import Ros2Config

__all__ = ["CommandKey", "COMMAND_KEYS", "QUERY_ONLY_KEYS", "command_keys", "commanding", "first_conflict"]


@dataclass(frozen=True, slots=True)
class CommandKey:
    """One row: the key expression (wildcards included) and what it commands."""

    key: str
    what: str

    @property
    def expr(self) -> zenoh.KeyExpr:
        return zenoh.KeyExpr(self.key)


def _ros2_rows() -> list[CommandKey]:
    """Every ROS 2 endpoint the robot listens on (subscriptions and services), in any domain,
    namespace and type: `**/<name>/**` matches the rmw_zenoh key `<domain>/<ns>/<name>/<type>/<hash>`,
    the ros2dds bridge's `<ns>/<name>` and the older `rt/<name>` alike."""
    rows: dict[str, CommandKey] = {}
    for ep in T.endpoints(Ros2Config()):
        if ep.kind in ("sub", "srv"):
            what = "ROS 2 topic" if ep.kind == "sub" else "ROS 2 service"
            key = f"**/{ep.name}/**"
            rows.setdefault(key, CommandKey(key, f"{what} /{ep.name} ({ep.type_name}) of any robot"))
    return list(rows.values())


def command_keys() -> list[CommandKey]:
    """The table, built from the key sources."""
    every = Keys("*")
    return [
        CommandKey(every.cmd("**"), "a robot's Zenoh commands (arm, teleop, trajectory, stop, estop, reset, ...)"),
        CommandKey(fleet_ops.FLEET_ESTOP_KEY, "the fleet e-stop"),
        CommandKey(every.clients(), "a robot's client (owner) tokens"),
        *_ros2_rows(),
    ]


COMMAND_KEYS: tuple[CommandKey, ...] = tuple(command_keys())

#: keys a service answers queries on that carry no command (a put there reaches no queryable)
QUERY_ONLY_KEYS: tuple[str, ...] = (Keys("*").status,)


def commanding(key: str) -> list[CommandKey]:
    """The rows `key` intersects (empty: it commands nothing). Raises ValueError for a key that is
    not a valid key expression."""
    try:
        k = zenoh.KeyExpr(key)
    except Exception as exc:  # noqa: BLE001 - zenoh raises its own error type for a malformed key
        raise ValueError(f"{key!r} is not a valid Zenoh key expression: {exc}") from exc
    return [row for row in COMMAND_KEYS if row.expr.intersects(k)]


def first_conflict(keys: list[str]) -> tuple[str, CommandKey] | None:
    """The first of `keys` that intersects a command key, with the row it hits."""
    for key in keys:
        hit = commanding(key)
        if hit:
            return key, hit[0]
    return None
