"""Fleet-wide operations over Zenoh, whichever router of a mesh each robot is attached to.

The fleet e-stop is one put on `p3dx/*/cmd/estop`: Zenoh routes a put on a key expression with a
wildcard to every subscriber it intersects, across router hops, so every robot service (each
subscribes `p3dx/<id>/cmd/**`) engages its e-stop from the same sample. Who may send it is the
ACL's business (operators may put on `p3dx/*/cmd/**`, viewers may not; a denied put is dropped at
the router where the sender entered the mesh). Confirmation is separate and never delays the stop:
the robots alive on the mesh (liveliness `p3dx/*/alive`) are expected to show ESTOP on their
`state` key or in their status, within a bound; those that do not are listed.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import secrets
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import zenoh

from p3dx_rt.authority import Front, anonymous
from p3dx_rt.services.runtime import api
from p3dx_rt.services.zenoh.outbound import BridgeParts

if TYPE_CHECKING:
    from p3dx_rt.services.runtime.api import JSON


log = logging.getLogger("p3dx_rt.zenoh")

__all__ = [
    "FLEET_ESTOP_KEY",
    "FLEET_ESTOP_TOKENS",
    "FleetEstopResult",
    "FleetLatch",
    "fleet_estop",
    "fleet_reset",
    "alive_robots",
]

#: every service honours a put here (documented in docs/zenoh.md)
FLEET_ESTOP_KEY = "p3dx/*/cmd/estop"
#: liveliness tokens `p3dx/<robot>/fleet_estop/<fleet id>`: held by every robot a fleet e-stop latched
FLEET_ESTOP_TOKENS = "p3dx/*/fleet_estop/*"


_FID = re.compile(r"[0-9a-f]{8,64}")
_MAX_HELD = 4  # fleet e-stop tokens one robot holds at once
_MAX_FLEET_IDS = 1024


class FleetLatch(BridgeParts):
    """The bridge's part that makes a fleet e-stop a state: every robot it latched holds the
    liveliness token `p3dx/<robot>/fleet_estop/<fleet id>` until it is reset; a service that starts
    (or whose session reconnects) and sees such a token of a fleet id it has not seen latches too.

    Why tokens: they live exactly as long as a latched robot's session, need no router storage,
    and survive the operator's client exiting; a robot that is reset drops its token.
    """

    # ------------------------------------------------------------------ the fleet e-stop as a state
    def _query_fleet(self) -> None:
        """Blocking, before `start()`: the fleet e-stops in force (tokens other robots hold)."""
        s = self.session
        if s is None:
            return
        try:
            for r in s.liveliness().get(f"{FLEET_ESTOP_TOKENS}", timeout=self.duplicate_check_s):
                if r.ok is not None:
                    self._fleet_found.append(str(r.ok.key_expr))
        except Exception:  # noqa: BLE001 - no answer: the liveliness subscriber still sees them
            log.exception("fleet e-stop query failed")

    def _z_on_fleet_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with contextlib.suppress(RuntimeError):
                self.loop.call_soon_threadsafe(self._fleet_token_seen, str(sample.key_expr))

    def _fleet_token_seen(self, key: str) -> None:
        """Loop: a robot holds a fleet e-stop token. One we have not seen latches this robot too."""
        parts = key.split("/")
        if len(parts) != 4 or self._closed:
            return
        rid, fid = parts[1], parts[3]
        if fid in self._fleet_seen:
            return
        if len(self._fleet_seen) < _MAX_FLEET_IDS:
            self._fleet_seen.add(fid)
        if rid == self.robot_id and fid in self._fleet_tokens:
            return
        source = f"fleet e-stop {fid} in force (held by robot {rid!r}); reset this robot to clear it here"
        self.counters["fleet_latched"] = self.counters.get("fleet_latched", 0) + 1
        try:
            self._submit(api.Estop(anonymous(Front.FLEET, detail=key), source))
        except Exception:  # noqa: BLE001 - the service latches before it could raise
            log.exception("estop from a fleet token failed")
        self._hold_fleet_estop(fid, source)

    def _hold_fleet_estop(self, fid: str, source: str) -> None:
        """While latched by fleet e-stop `fid`, hold the token that tells late joiners it is in force.

        Bounded: a flood of forged fleet tokens latches the robot (fail-safe) but never makes it
        declare more than a few tokens of its own, nor remember more than `_MAX_FLEET_IDS` ids."""
        if len(self._fleet_seen) < _MAX_FLEET_IDS:
            self._fleet_seen.add(fid)
        if not _FID.fullmatch(fid) or len(self._fleet_tokens) >= _MAX_HELD:
            return
        if fid in self._fleet_tokens or self.session is None or self._closed:
            return
        try:
            self._fleet_tokens[fid] = self.session.liveliness().declare_token(f"{self.prefix}/fleet_estop/{fid}")
        except Exception:  # noqa: BLE001
            log.exception("cannot declare the fleet e-stop token")
            return
        self._bridge_event("fleet_estop", source, {"fleet": fid})

    def _release_fleet_tokens(self) -> None:
        for tok in self._fleet_tokens.values():
            with contextlib.suppress(Exception):
                tok.undeclare()
        self._fleet_tokens.clear()


@dataclass
class FleetEstopResult:
    """Who latched, when (seconds after the put), and who did not confirm within the bound."""

    robots: list[str] = field(default_factory=list)
    confirmed: dict[str, float] = field(default_factory=dict)
    unconfirmed: list[str] = field(default_factory=list)
    sent_at: float = 0.0
    bound_s: float = 0.0
    fleet_id: str = ""

    @property
    def ok(self) -> bool:
        return not self.unconfirmed and bool(self.robots)

    def as_dict(self) -> JSON:
        return {
            "robots": self.robots,
            "confirmed_s": self.confirmed,
            "unconfirmed": self.unconfirmed,
            "bound_s": self.bound_s,
            "fleet_id": self.fleet_id,
            "ok": self.ok,
        }


def _robot_of(key: str) -> str | None:
    parts = key.split("/")
    return parts[1] if len(parts) >= 3 and parts[0] == "p3dx" and parts[1] not in ("*", "**") else None


def alive_robots(session: zenoh.Session, timeout_s: float = 0.5) -> list[str]:
    """Robot ids whose service liveliness token is visible from this session (any router)."""
    ids = set()
    for r in session.liveliness().get("p3dx/*/alive", timeout=timeout_s):
        if r.ok is not None:
            rid = _robot_of(str(r.ok.key_expr))
            if rid:
                ids.add(rid)
    return sorted(ids)


def fleet_estop(
    session: zenoh.Session, *, source: str = "fleet", bound_s: float = 1.0, schema_version: int = 1
) -> FleetEstopResult:
    """Send the fleet e-stop, then collect confirmations for up to `bound_s` seconds.

    The put goes out first, before any discovery, so nothing delays the stop itself.
    """
    confirmed: dict[str, float] = {}
    fleet_id = ""
    lock = threading.Lock()
    t_sent = [0.0]

    def on_state(sample: zenoh.Sample) -> None:
        rid = _robot_of(str(sample.key_expr))
        if rid is None:
            return
        try:
            d = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if d.get("state") == "ESTOP":
            with lock:
                confirmed.setdefault(rid, time.monotonic() - t_sent[0])

    sub = session.declare_subscriber("p3dx/*/state", on_state)
    try:
        fleet_id = secrets.token_hex(8)  # every robot holds a token named by it while latched
        payload = json.dumps({"schema_version": schema_version, "source": source[:64], "fleet": fleet_id}).encode()
        t_sent[0] = time.monotonic()
        session.put(
            FLEET_ESTOP_KEY,
            payload,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=True,
        )
        robots = alive_robots(session, timeout_s=min(0.5, bound_s))
        deadline = t_sent[0] + bound_s
        while True:
            with lock:
                missing = [r for r in robots if r not in confirmed]
            if not missing or time.monotonic() >= deadline:
                break
            for rid, d in _status_of(session, missing, timeout_s=max(0.05, min(0.3, deadline - time.monotonic()))):
                svc = d.get("service") or {}
                latched = (svc.get("safety") or {}).get("estop_latched") or d.get("state") == "ESTOP"
                if latched:
                    with lock:
                        confirmed.setdefault(rid, time.monotonic() - t_sent[0])
            time.sleep(0.02)
    finally:
        sub.undeclare()
    with lock:
        got = dict(confirmed)
    return FleetEstopResult(
        fleet_id=fleet_id,
        robots=robots,
        confirmed={r: got[r] for r in sorted(got)},
        unconfirmed=[r for r in robots if r not in got],
        sent_at=t_sent[0],
        bound_s=bound_s,
    )


def fleet_reset(session: zenoh.Session, *, owner: str = "operator", timeout_s: float = 3.0) -> dict[str, str]:
    """Reset every robot alive on the network as operator `owner` (a deliberate fleet reset).

    Each reset is a query with this session's owner token for that robot (a live principal: the
    services refuse anonymous resets), so it only clears what such a principal may clear: a fleet
    e-stop, or an e-stop `owner` latched. Returns robot -> "ok" or the refusal's reason.
    """
    from p3dx_rt.services.remote.client import RemoteRobot

    out: dict[str, str] = {}
    for rid in alive_robots(session, timeout_s=min(0.5, timeout_s)):
        r = RemoteRobot(session, rid, owner=owner, timeout=timeout_s)
        try:
            rep = r.simple("reset")
            out[rid] = "no answer" if rep is None else ("ok" if rep.ok else rep.reason)
        finally:
            r.close()
    return out


def _status_of(session: zenoh.Session, robots: list[str], timeout_s: float) -> list[tuple[str, dict[str, Any]]]:
    out = []
    for r in session.get("p3dx/*/status", timeout=timeout_s):
        if r.ok is None:
            continue
        rid = _robot_of(str(r.ok.key_expr))
        if rid not in robots:
            continue
        try:
            out.append((rid, json.loads(r.ok.payload.to_bytes())))
        except ValueError:
            continue
    return out
