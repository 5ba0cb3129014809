"""Typed Zenoh client of one robot service: key builders, commands, the lease, liveness.

Why one module: the CLI, the tests and the benches must agree on every key and on how the lease
travels (only in queries and their replies). Keys are built here and nowhere else.

    with RemoteRobot.open("r1", connect=["tcp/127.0.0.1:7447"], owner="alice") as r:
        r.declare_token()
        res = r.start_trajectory({"type": "circle", "radius": 1.0})   # stores the lease
        r.heartbeat()                                                  # carries it
"""

from __future__ import annotations

import json
import secrets
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import zenoh

from p3dx_rt import schemas as S
from p3dx_rt.schemas import SCHEMA_VERSION
from p3dx_rt.services.zenoh import config as zc

if TYPE_CHECKING:
    from p3dx_rt.services.runtime.api import JSON


ROOT = "p3dx"


class Keys:
    """Every key of robot `robot_id` (`*` for all robots where a wildcard makes sense)."""

    def __init__(self, robot_id: str) -> None:
        self.robot = robot_id
        self.prefix = f"{ROOT}/{robot_id}"

    def __getattr__(self, name: str) -> str:
        return self.of(name)

    def of(self, kind: str) -> str:
        """The key of one of the robot's outbound streams (telemetry, odom, state, events, alive, status)."""
        if kind in ("telemetry", "odom", "state", "events", "alive", "status"):
            return f"{self.prefix}/{kind}"
        raise AttributeError(kind)

    def cmd(self, name: str) -> str:
        return f"{self.prefix}/cmd/{name}"

    def client_token(self, owner: str, tag: str) -> str:
        return f"{self.prefix}/clients/{owner}/{tag}"

    def clients(self) -> str:
        return f"{self.prefix}/clients/**"


@dataclass
class Reply:
    """One reply: `ok` and its decoded body (`CommandResult`, `CommandError` or `Status`)."""

    ok: bool
    body: dict[str, Any]
    replier: str | None = None

    @property
    def reason(self) -> str:
        return str(self.body.get("reason", self.body))

    @property
    def code(self) -> str | None:
        """A refusal's kind (`CommandError.code`, e.g. "not_owner"); None when ok or not given."""
        v = self.body.get("code")
        return v if isinstance(v, str) and not self.ok else None

    @property
    def owner(self) -> str | None:
        """Who holds the robot when that is why it refused (`CommandError.owner`)."""
        v = self.body.get("owner")
        return v if isinstance(v, str) and not self.ok else None

    @property
    def result(self) -> dict[str, Any]:
        r = self.body.get("result")
        return r if isinstance(r, dict) else {}


def loads(data: bytes) -> dict[str, Any]:
    try:
        v = json.loads(data)
        return v if isinstance(v, dict) else {"value": v}
    except ValueError:
        return {"reason": data.decode(errors="replace")}


def open_session(zenoh_config: str | None = None, connect: Sequence[str] | None = None) -> zenoh.Session:
    """A client session: the given JSON5 file (endpoints replaced by `connect`), else loopback.
    Raises `ZenohConfigError` for a bad file or endpoint, `zenoh.ZError` if nothing answers."""
    eps = [zc.normalize_endpoint(e) for e in connect] if connect else None
    if zenoh_config:
        cfg = zc.load_config(zenoh_config, connect=eps)
    else:
        cfg = zc.client_config(eps or [zc.DEFAULT_ENDPOINT])
    return zenoh.open(cfg)


@dataclass
class Liveness:
    """What the client knows about the service: its token, its telemetry, its answers."""

    alive: bool | None = None
    alive_lost_at: float | None = None
    last_telemetry: float | None = None
    last_answer: float | None = None
    state: str | None = None
    telemetry: S.Telemetry | None = None  # the newest sample, parsed
    events: list[S.Event] = field(default_factory=list)
    invalid: int = 0  # samples that were not their key's message (used for nothing)


class RemoteRobot:
    """One robot's command interface on one Zenoh session (not thread-safe except where noted)."""

    def __init__(
        self,
        session: zenoh.Session,
        robot_id: str,
        *,
        owner: str = "client",
        timeout: float = 3.0,
        owns_session: bool = False,
    ) -> None:
        self.session = session
        self.keys = Keys(robot_id)
        self.robot = robot_id
        self.owner = owner
        self.tag = secrets.token_hex(8)
        self.timeout = timeout
        self.lease: str | None = None
        self.owns_session = owns_session
        self.live = Liveness()
        self._lock = threading.Lock()
        self._token: zenoh.LivelinessToken | None = None
        self._watch: list[zenoh.Subscriber[None]] = []

    @property
    def prefix(self) -> str:
        return self.keys.prefix

    @classmethod
    def open(
        cls, robot_id: str, *, zenoh_config: str | None = None, connect: Sequence[str] | None = None, **kw: Any
    ) -> RemoteRobot:
        return cls(open_session(zenoh_config, connect), robot_id, owns_session=True, **kw)

    def __enter__(self) -> RemoteRobot:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def close(self) -> None:
        ents: list[zenoh.Subscriber[None] | zenoh.LivelinessToken] = [*self._watch]
        if self._token is not None:
            ents.append(self._token)
        for ent in ents:
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self._watch.clear()
        self._token = None
        if self.owns_session:
            self.session.close()

    # ------------------------------------------------------------------ queries
    def query(
        self, key: str, body: JSON | None = None, *, all_replies: bool = False, timeout: float | None = None
    ) -> list[Reply]:
        payload = json.dumps(body).encode() if body is not None else None
        kw: dict[str, Any] = {}
        if all_replies:
            kw = {
                "target": zenoh.QueryTarget.ALL,
                "consolidation": zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE),
            }
        out = []
        for r in self.session.get(key, payload=payload, timeout=self.timeout if timeout is None else timeout, **kw):
            # `Reply.replier_id` (an `EntityGlobalId | None`, marked unstable in zenoh's 1.10 stubs): its
            # zid is the replying session, what the service's status shows as `served_by.zid`
            rid = r.replier_id
            replier = str(rid.zid) if rid is not None else None
            if r.ok is not None:
                out.append(Reply(True, loads(r.ok.payload.to_bytes()), replier))
            elif r.err is not None:
                out.append(Reply(False, loads(r.err.payload.to_bytes()), replier))
        if out:
            self.live.last_answer = time.monotonic()
        return out

    def command(self, name: str, *, timeout: float | None = None, **fields: object) -> Reply | None:
        """One command query; None if nobody answered."""
        replies = self.query(self.keys.cmd(name), {"schema_version": SCHEMA_VERSION, **fields}, timeout=timeout)
        return replies[0] if replies else None

    def status(self) -> dict[str, Any] | None:
        replies = self.query(self.keys.status)
        return replies[0].body if replies and replies[0].ok else None

    def simple(self, name: str) -> Reply | None:
        """arm, disarm, stop, reset, odometry_reset. Sent with this session's owner token (declared
        here if it is not yet): the service accepts arm and reset only from a live principal."""
        self.declare_token()
        return self.command(name, owner=self.owner, tag=self.tag)

    def estop(self, source: str = "client") -> None:
        """A put (lowest latency; any payload engages it), highest priority, never dropped.

        It names this client (owner and tag) and declares its owner token first (a local
        declaration, queued ahead of the put on the same link), so the service records this
        owner as the principal that latched the e-stop: by default the one that may reset it."""
        self.declare_token()
        self.session.put(
            self.keys.cmd("estop"),
            json.dumps(
                {"schema_version": SCHEMA_VERSION, "source": source[:64], "owner": self.owner, "tag": self.tag}
            ).encode(),
            encoding="application/json",
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    # ------------------------------------------------------------------ ownership
    def declare_token(self) -> None:
        """The fast dead-man: while this session lives, so does the token; it never renews a lease."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(self.keys.client_token(self.owner, self.tag))

    def withdraw_token(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def _take_lease(self, reply: Reply | None) -> Reply | None:
        if reply is not None and reply.ok and isinstance(reply.result.get("lease"), str):
            with self._lock:
                self.lease = reply.result["lease"]
        return reply

    def start_trajectory(self, spec: JSON) -> Reply | None:
        return self._take_lease(self.command("trajectory", owner=self.owner, tag=self.tag, trajectory=spec))

    def teleop(self, v: float, w: float, seq: int = 0) -> Reply | None:
        with self._lock:
            lease = self.lease
        body: dict[str, Any] = {"owner": self.owner, "tag": self.tag, "v_m_s": v, "omega_rad_s": w, "seq": seq}
        if lease:
            body["lease"] = lease
        return self._take_lease(self.command("teleop", **body))

    def heartbeat(self, seq: int = 0, timeout: float = 1.0) -> Reply | None:
        """Thread-safe. Renews the lease; the reply also proves the service is there."""
        with self._lock:
            lease = self.lease
        if lease is None:
            return None
        return self.command("heartbeat", owner=self.owner, lease=lease, seq=seq, timeout=timeout)

    def release(self) -> Reply | None:
        with self._lock:
            lease, self.lease = self.lease, None
        return None if lease is None else self.command("release", owner=self.owner, lease=lease)

    # ------------------------------------------------------------------ watching
    def watch(
        self,
        on_sample: Callable[[str, S.Telemetry | S.Odom | S.StateChange | S.Event], None] | None = None,
        kinds: Sequence[str] = ("telemetry", "state", "events"),
    ) -> Liveness:
        """Track the service's token, telemetry freshness and state in `self.live` (Zenoh threads).
        Each sample is parsed once into its schema model; one that is not is counted, nothing else."""
        live = self.live

        def on_alive(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                live.alive, live.alive_lost_at = True, None
            else:
                live.alive, live.alive_lost_at = False, time.monotonic()

        models: dict[str, type[S.Telemetry] | type[S.Odom] | type[S.StateChange] | type[S.Event]] = {
            "telemetry": S.Telemetry,
            "odom": S.Odom,
            "state": S.StateChange,
            "events": S.Event,
        }

        def on(kind: str) -> Callable[[zenoh.Sample], None]:
            model = models[kind]

            def cb(sample: zenoh.Sample) -> None:
                try:
                    msg = S.parse_payload(model, sample.payload.to_bytes())
                except S.PayloadError:
                    with self._lock:
                        live.invalid += 1
                    return
                now = time.monotonic()
                with self._lock:
                    if isinstance(msg, S.Telemetry):
                        live.last_telemetry, live.telemetry = now, msg
                        live.state = msg.state
                    elif isinstance(msg, S.StateChange):
                        live.state = msg.state
                    elif isinstance(msg, S.Event):
                        live.events.append(msg)
                        del live.events[:-20]
                if on_sample is not None:
                    on_sample(kind, msg)

            return cb

        self._watch.append(self.session.liveliness().declare_subscriber(self.keys.alive, on_alive, history=True))
        self._watch += [self.session.declare_subscriber(self.keys.of(k), on(k)) for k in kinds]
        return live

    def gone(self, now: float, stale_s: float) -> str | None:
        """Why the service is unreachable (its token went, or no telemetry/answer for `stale_s`)."""
        live = self.live
        if live.alive is False:
            return f"robot service {self.robot!r} is gone (its liveliness token {self.keys.alive} vanished)"
        seen = max(x for x in (live.last_telemetry, live.last_answer, 0.0) if x is not None)
        if seen and now - seen > stale_s:
            return (
                f"no telemetry or answer from robot {self.robot!r} for {now - seen:.1f} s "
                "(service, its host or the Zenoh router is gone)"
            )
        return None


def fleet(session: zenoh.Session, timeout: float = 3.0) -> list[dict[str, Any]]:
    """Robots with a live `alive` token, their state, and conflicts (two services, one id).

    A robot whose status does not answer (even asked alone) has `answered` False and no state."""
    robots = set()
    for r in session.liveliness().get(f"{ROOT}/*/alive", timeout=timeout):
        if r.ok is not None:
            robots.add(str(r.ok.key_expr).split("/")[1])
    by_id: dict[str, list[dict[str, Any]]] = {}
    for r in session.get(
        f"{ROOT}/*/status",
        timeout=timeout,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
    ):
        if r.ok is not None:
            body = loads(r.ok.payload.to_bytes())
            if body.get("robot_id"):
                by_id.setdefault(body["robot_id"], []).append(body)
    for rid in sorted(robots - set(by_id)):
        # alive but its reply to the wildcard query was lost or late (a loaded service): ask it alone
        for r in session.get(f"{ROOT}/{rid}/status", timeout=timeout):
            if r.ok is not None:
                body = loads(r.ok.payload.to_bytes())
                if body.get("robot_id") == rid:
                    by_id.setdefault(rid, []).append(body)
    out = []
    for rid in sorted(robots | set(by_id)):
        sts = by_id.get(rid, [])
        st = sts[0] if sts else {}
        svc = st.get("service", {})
        served = [s.get("served_by") or {} for s in sts]
        out.append(
            {
                "robot_id": rid,
                "answered": bool(sts),  # False: alive but no status reply; state and pose are then None
                "state": st.get("state"),
                "pose": svc.get("pose"),
                "owner": (svc.get("owner") or {}).get("name") if isinstance(svc.get("owner"), dict) else None,
                "owners": st.get("owners", []),
                "port": (svc.get("connection") or {}).get("port"),
                "services": len(sts),
                "conflict": len(sts) > 1,
                "served_by": served,
            }
        )
    return out
