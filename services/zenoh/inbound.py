"""The bridge's inbound path: bounded per-key queues, rate limits, and an off-loop trajectory worker.

Why: a Zenoh callback used to hop every sample onto the event loop and parse it there. A flood of
large valid payloads then filled the loop's ready queue without bound and starved the control loop
and the e-stop. Here every stage is bounded and drops (counted) instead of growing:

1. on the Zenoh thread: the size is checked before the payload is even copied; each command key
   has a small queue (`Inbox`), a full queue drops the newcomer;
2. per-key token buckets (`TokenBucket`) refuse what arrives faster than an operator could mean;
3. the loop drains a few items per callback and yields, so an e-stop hop is never behind more
   than one batch;
4. trajectory commands are parsed and built on one worker thread (`Worker`) with a queue of one.

The e-stop never enters any of this: it has its own subscriber that hops straight to the loop.

`CommandPath` is the bridge's part on the loop: it finds each command's principal (the owner name
whose liveliness token of that tag is live), parses the payload and calls the service's seam.

Size: the inbound half of one bridge, from the Zenoh thread's size check to the seam; splitting
the queues from the path they feed would leave each half unreadable on its own.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import queue
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

import zenoh

from p3dx_rt import schemas as S
from p3dx_rt.authority import Front, Principal, Refusal, anonymous
from p3dx_rt.safety import CommandRejected
from p3dx_rt.services.runtime import api
from p3dx_rt.services.zenoh.outbound import BridgeParts

if TYPE_CHECKING:
    from p3dx_rt.safety import SafetyLimits
    from p3dx_rt.services.runtime.api import JSON
    from p3dx_rt.services.runtime.trajectory_prep import PreparedTrajectory


log = logging.getLogger("p3dx_rt.zenoh")


class TokenBucket:
    """`rate` per second sustained, `burst` at once. Not thread-safe (used on one thread)."""

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.rate, self.burst, self.clock = float(rate), float(burst), clock
        self.tokens = float(burst)
        self.t = clock()

    def available(self) -> float:
        """Tokens a `take` would find now (read-only: the bucket is not touched)."""
        return min(self.burst, self.tokens + (self.clock() - self.t) * self.rate)

    def take(self) -> bool:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


@dataclass(frozen=True)
class Limits:
    """Bounds of the inbound path (defaults sized for one operator and a 10 Hz teleop stream)."""

    #: pending items per command key on the way to the loop
    depth: dict[str, int] = field(default_factory=lambda: {"trajectory": 2, "teleop": 8, "heartbeat": 8})
    default_depth: int = 8
    #: sustained rate (1/s) and burst per command key, checked before parsing
    rate: dict[str, tuple[float, float]] = field(
        default_factory=lambda: {
            "trajectory": (10.0, 10.0),
            "teleop": (100.0, 20.0),
            "heartbeat": (100.0, 20.0),
            "status": (50.0, 20.0),
        }
    )
    default_rate: tuple[float, float] = (20.0, 10.0)
    #: per owner name after parsing (a flooder under another name cannot starve this one)
    owner_rate: dict[str, tuple[float, float]] = field(
        default_factory=lambda: {"trajectory": (2.0, 6.0), "teleop": (60.0, 10.0), "heartbeat": (60.0, 10.0)}
    )
    #: trajectories that parse get built (the expensive part) at most this often (1/s, burst)
    build_rate: tuple[float, float] = (2.0, 4.0)
    #: items the loop handles per callback before it yields
    batch: int = 4


class Received(NamedTuple):
    """A command as a Zenoh callback saw it: the query (None for a put), the command, its payload."""

    query: zenoh.Query | None
    command: str
    data: bytes


class Leaked(NamedTuple):
    """A lease-carrying command that arrived as a put (everyone saw it): its lease is revoked."""

    command: str
    data: bytes


InboxItem = Received | Leaked


class Inbox:
    """Per-key bounded queues from Zenoh threads to the loop. `offer` never blocks or grows."""

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        handle: Callable[[str, InboxItem], None],
        limits: Limits,
        count: Callable[[str], None],
    ) -> None:
        self.loop, self.handle, self.limits, self.count = loop, handle, limits, count
        self._lock = threading.Lock()
        self._q: dict[str, collections.deque[InboxItem]] = {}
        self._scheduled = False

    def offer(self, key: str, item: InboxItem) -> bool:
        """Queue `item` under `key`; False (and nothing queued) when that key's queue is full."""
        with self._lock:
            q = self._q.get(key)
            if q is None:
                q = self._q[key] = collections.deque()
            if len(q) >= self.limits.depth.get(key, self.limits.default_depth):
                return False
            q.append(item)
            schedule = not self._scheduled
            self._scheduled = True
        if schedule:
            self.loop.call_soon_threadsafe(self._drain)
        return True

    def pending(self) -> int:
        with self._lock:
            return sum(len(q) for q in self._q.values())

    def _drain(self) -> None:
        """On the loop: a few items round-robin over the keys, then yield (reschedule)."""
        batch: list[tuple[str, InboxItem]] = []
        with self._lock:
            while len(batch) < self.limits.batch:
                took = False
                for key, q in self._q.items():
                    if q and len(batch) < self.limits.batch:
                        batch.append((key, q.popleft()))
                        took = True
                if not took:
                    break
            more = any(self._q.values())
            self._scheduled = more
        if more:
            self.loop.call_soon(self._drain)
        for key, item in batch:
            try:
                self.handle(key, item)
            except Exception:  # noqa: BLE001 - one bad command must not stop the inbox
                self.count("inbound_errors")
                log.exception("inbound %s failed", key)


class Worker(threading.Thread):
    """One thread for the CPU-heavy part of trajectory commands (parse, build, feasibility).

    Queue of one: while it works, further jobs are refused (`submit` returns False) rather than
    piling up; each job's result goes back to the loop with `call_soon_threadsafe`.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        super().__init__(name="p3dx-zenoh-prep", daemon=True)
        self.loop = loop
        self.q: queue.Queue[tuple[Callable[[], Any], Callable[[Any, BaseException | None], None]] | None] = queue.Queue(
            maxsize=1
        )
        self.busy = False

    def submit(self, job: Callable[[], Any], done: Callable[[Any, BaseException | None], None]) -> bool:
        try:
            self.q.put_nowait((job, done))
            return True
        except queue.Full:
            return False

    def run(self) -> None:
        while True:
            item = self.q.get()
            if item is None:
                return
            job, done = item
            res: Any = None
            err: BaseException | None = None
            self.busy = True
            try:
                res = job()
            except Exception as exc:  # noqa: BLE001 - handed to the loop as the refusal
                err = exc
            finally:
                self.busy = False
            try:
                self.loop.call_soon_threadsafe(done, res, err)
            except RuntimeError:  # loop closed: shutting down
                return

    def stop(self, timeout: float = 1.0) -> None:
        try:
            while True:
                self.q.get_nowait()
        except queue.Empty:
            pass
        try:
            self.q.put_nowait(None)
        except queue.Full:
            pass
        self.join(timeout)


# ---------------------------------------------------------------------- the command path

COMMANDS = (
    "trajectory",
    "start",
    "teleop",
    "arm",
    "disarm",
    "stop",
    "estop",
    "reset",
    "heartbeat",
    "release",
    "odometry_reset",
)
_SIMPLE = {"arm", "disarm", "stop", "reset", "odometry_reset"}
_SIMPLE_REQUESTS: dict[str, Callable[[Principal], api.Request]] = {
    "arm": api.Arm,
    "disarm": api.Disarm,
    "stop": api.Stop,
    "reset": api.Reset,
    "odometry_reset": api.OdometryReset,
}
#: commands that need a live principal (the owner token is confirmed first)
_NEEDS_PRINCIPAL = {"arm", "reset", "odometry_reset"}
#: carry or return a lease: refused as puts (a put would show the lease to every subscriber)
QUERY_ONLY = {"trajectory", "start", "teleop", "heartbeat", "release"}
_MODELS: dict[str, type[S._Payload]] = {
    "trajectory": S.TrajectoryCommand,
    "start": S.TrajectoryCommand,
    "teleop": S.TeleopCommand,
    "heartbeat": S.HeartbeatCommand,
    "release": S.ReleaseCommand,
    "estop": S.EstopCommand,
}
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def _max_bytes(command: str) -> int:
    return _MODELS.get(command, S.SimpleCommand).max_bytes


class CommandPath(BridgeParts):
    """The bridge's inbound commands on the loop: principal, payload, then the seam (`submit`)."""

    limits: Limits

    # ------------------------------------------------------------------ loop: commands
    def _count(self, name: str) -> None:
        self.counters[name] = self.counters.get(name, 0) + 1

    def _estop_put(self, data: bytes, key: str = "") -> None:
        """Any put on cmd/estop: engage first, look at the payload afterwards."""
        self._estop_pending = False
        self.counters["estop_puts"] += 1
        fleet = "*" in key
        source, p, fleet_id = _estop_origin("fleet put" if fleet else "zenoh put", data, self._principal)
        if fleet or fleet_id is not None:
            p = anonymous(Front.FLEET, claimed=p.ident or p.claimed, detail=key)
        try:
            self._submit(api.Estop(p, source))
        except Exception:  # noqa: BLE001 - the service latches before it could raise
            log.exception("estop from a Zenoh put failed")
        if fleet or fleet_id is not None:
            self._hold_fleet_estop(fleet_id or _fleet_id_of(data), source)

    def _estop_query(self, query: zenoh.Query, data: bytes) -> None:
        source, p, _ = _estop_origin("zenoh query", data, self._principal)
        try:
            self._ok(query, "estop", self._submit(api.Estop(p, source)))
        except CommandRejected as exc:
            self._reply_err(query, "estop", exc)

    def _command_of(self, key: str) -> str:
        return key[len(self.prefix) + len("/cmd/") :] if key.startswith(self.prefix + "/cmd/") else ""

    def _handle(self, key: str, item: InboxItem) -> None:
        """One inbox item, on the loop."""
        if isinstance(item, Leaked):
            self._revoke_exposed(item.command, item.data)
            return
        query, command, data = item
        if command == "status" and query is not None:  # a put on cmd/status is an unknown command
            self._handle_status(query)
            return
        try:
            bucket = self._buckets.get(command)
            if bucket is None:
                bucket = self._buckets[command] = TokenBucket(*self.limits.default_rate, clock=self.clock)
            if not bucket.take():
                self.counters["rate_limited"] += 1
                raise S.PayloadError(
                    f"rate limited: cmd/{command} arrives faster than "
                    f"{self.limits.rate.get(command, self.limits.default_rate)[0]:g}/s",
                    code=Refusal.RATE_LIMITED,
                )
            self._execute(command, data, query)
        except (S.PayloadError, CommandRejected) as exc:
            self._refused(command, exc, query)

    def _refused(self, command: str, exc: Exception, query: zenoh.Query | None) -> None:
        self._rejected(command, exc, via="query" if query is not None else "put")
        if query is not None:
            self._reply_err(query, command, exc)

    def _owner_ok(self, command: str, owner: str) -> None:
        key = (command, owner)
        b = self._owner_buckets.get(key)
        if b is None:
            rate = self.limits.owner_rate.get(command)
            if rate is None:
                return
            b = self._owner_buckets[key] = TokenBucket(*rate, clock=self.clock)
            while len(self._owner_buckets) > 256:
                self._owner_buckets.popitem(last=False)
        if not b.take():
            self.counters["rate_limited"] += 1
            raise S.PayloadError(f"rate limited: cmd/{command} from owner {owner!r}", code=Refusal.RATE_LIMITED)

    def _principal(self, owner: str | None, tag: str | None) -> Principal:
        """Who sent it, as far as this bridge can tell: a name backed by a live token of that tag.

        Zenoh tells a subscriber or queryable nothing verifiable about the sender (a sample's
        `source_info` is empty unless the sender fills it in, and then it is the sender's claim),
        so the principal is the owner name whose liveliness token `clients/<owner>/<tag>` is live.
        """
        if owner is not None and tag is not None and tag in self.tokens.get(owner, set()):
            return Principal(Front.ZENOH, owner, True, f"session tag {tag}")
        return anonymous(Front.ZENOH, claimed=owner)

    def _bound_principal(self, lease: str | None) -> Principal | None:
        """The principal a lease was handed to (live while its token is: a lost token unbinds it)."""
        if lease is None or lease not in self.bound:
            return None
        owner, tag = self.bound[lease]
        return Principal(Front.ZENOH, owner, True, f"session tag {tag}")

    def _submit(self, request: api.Request) -> JSON:
        """Through the seam; a refusal becomes the CommandRejected the reply path expects."""
        reply = self.service.submit(request)
        if not reply.ok:
            raise CommandRejected(reply.reason, code=reply.code or Refusal.STATE, owner=reply.owner)
        return reply.result

    def _execute(self, command: str, data: bytes, query: zenoh.Query | None) -> None:
        """Validate and run one command on the loop. Raises PayloadError / CommandRejected;
        on success replies (queries) itself, possibly later (worker, owner confirmation)."""
        if command in QUERY_ONLY and query is None:
            raise S.PayloadError(f"cmd/{command} must be a query (it carries or returns the lease)")
        if command in _SIMPLE:
            sc = S.parse_payload(S.SimpleCommand, data)
            make = _SIMPLE_REQUESTS[command]
            if command in _NEEDS_PRINCIPAL:
                self._with_owner(command, sc.owner, sc.tag, query, lambda p: self._submit(make(p)))
            else:
                self._ok(query, command, self._submit(make(self._principal(sc.owner, sc.tag))))
            return
        if command == "heartbeat":
            hb = S.parse_payload(S.HeartbeatCommand, data)
            self._owner_ok(command, hb.owner)
            p = self._bound_principal(hb.lease) or anonymous(Front.ZENOH, claimed=hb.owner)
            self._ok(query, command, self._submit(api.Heartbeat(p, hb.lease)))
            return
        if command == "release":
            rc = S.parse_payload(S.ReleaseCommand, data)
            p = self._bound_principal(rc.lease) or anonymous(Front.ZENOH, claimed=rc.owner)
            self.bound.pop(rc.lease, None)
            self._ok(query, command, self._submit(api.Release(p, rc.lease)))
            return
        if command == "teleop":
            tc = S.parse_payload(S.TeleopCommand, data)
            self._owner_ok(command, tc.owner)
            bound = self._bound_principal(tc.lease)
            if tc.lease is not None and bound is not None:
                req = api.Teleop(bound, tc.v_m_s, tc.omega_rad_s, tc.lease, source="zenoh")
                self._ok(query, command, self._submit(req))
                return
            self._with_owner(
                command,
                tc.owner,
                tc.tag,
                query,
                lambda p: self._submit(api.Teleop(p, tc.v_m_s, tc.omega_rad_s, tc.lease, source="zenoh")),
            )
            return
        if command in ("trajectory", "start"):
            self._prepare(command, data, query)
            return
        raise S.PayloadError(f"unknown command {command!r}; known: {', '.join(COMMANDS)}")

    def _prepare(self, command: str, data: bytes, query: zenoh.Query | None) -> None:
        """Parse and build on the worker; start (state, start distance, commit) back on the loop."""
        limits = self.service.safety.limits

        def job() -> tuple[S.TrajectoryCommand, PreparedTrajectory]:
            tr = S.parse_payload(S.TrajectoryCommand, data)
            with self._build_lock:  # parsing is ~1 ms; building a long path is ~100 ms: bounded apart
                if not self._build_bucket.take():
                    self.counters["rate_limited"] += 1
                    raise S.PayloadError(
                        f"rate limited: trajectories are built at most {self.limits.build_rate[0]:g}/s",
                        code=Refusal.RATE_LIMITED,
                    )
            return tr, _prepare_spec(tr.trajectory, limits)

        def done(res: tuple[S.TrajectoryCommand, PreparedTrajectory] | None, err: BaseException | None) -> None:
            if err is not None:
                if isinstance(err, (S.PayloadError, CommandRejected)):
                    self._refused(command, err, query)
                else:
                    self._refused(command, CommandRejected(f"invalid trajectory: {err}", code=Refusal.INVALID), query)
                return
            assert res is not None  # no error: the job returned its pair
            tr, prepared = res
            try:
                if tr.owner is not None:
                    self._owner_ok(command, tr.owner)
                self._with_owner(
                    command, tr.owner, tr.tag, query, lambda p: self._submit(api.StartTrajectory(p, prepared))
                )
            except (S.PayloadError, CommandRejected) as exc:
                self._refused(command, exc, query)

        if not self._worker.submit(job, done):
            self.counters["worker_busy"] += 1
            raise S.PayloadError("busy: another trajectory is being prepared, try again", code=Refusal.RATE_LIMITED)

    def _with_owner(
        self,
        command: str,
        owner: str | None,
        tag: str | None,
        query: zenoh.Query | None,
        run: Callable[[Principal], JSON],
    ) -> None:
        """Motion from rest, arm and reset need a live owner token of the sending session, and the
        name must not be held by another live session. The lease in the result is bound to that token."""
        if owner is not None and tag is None:
            raise S.PayloadError(
                f"{command} from {owner!r} names no liveliness token: give `tag`, the tag of your live token "
                f"{self.prefix}/clients/{owner}/<tag> (the dead-man and the sender's identity)",
                code=Refusal.ANONYMOUS,
            )
        if owner is None or tag is None:
            raise S.PayloadError(
                f"{command} needs an owner and the tag of its liveliness token "
                f"{self.prefix}/clients/<owner>/<tag> (the dead-man and the sender's identity)",
                code=Refusal.ANONYMOUS,
            )
        held = self.tokens.get(owner, set()) - {tag}
        if held:
            self.counters["claims_refused"] += 1
            reason = (
                f"owner name {owner!r} is held by another live session (token "
                f"{self.prefix}/clients/{owner}/{sorted(held)[0]}); pick another --owner"
            )
            self._bridge_event("claim_refused", reason, {"owner": owner, "command": command})
            raise CommandRejected(reason, code=Refusal.NAME_TAKEN, owner=owner)
        if tag in self.tokens.get(owner, set()):
            self._commit(command, owner, tag, query, run)
            return
        task = asyncio.ensure_future(self._confirm_owner_then(command, owner, tag, query, run))
        self._pending.add(task)  # a task nobody references can be collected before it runs
        task.add_done_callback(self._pending.discard)

    def _commit(
        self, command: str, owner: str, tag: str, query: zenoh.Query | None, run: Callable[[Principal], JSON]
    ) -> None:
        res = run(self._principal(owner, tag))
        lease = res.get("lease") if isinstance(res, dict) else None
        if isinstance(lease, str):
            self.bound = {lease: (owner, tag)}  # one motion at a time: older leases are void
        self._ok(query, command, res)

    async def _confirm_owner_then(
        self, command: str, owner: str, tag: str, query: zenoh.Query | None, run: Callable[[Principal], JSON]
    ) -> None:
        key = f"{self.prefix}/clients/{owner}/{tag}"
        live = await asyncio.to_thread(self._query_token, key)
        try:
            if not live and tag not in self.tokens.get(owner, set()):
                raise S.PayloadError(
                    f"owner {owner!r} has no liveliness token {key}; declare it before commanding (it is the dead-man)",
                    code=Refusal.ANONYMOUS,
                )
            self.tokens.setdefault(owner, set()).add(tag)
            self._commit(command, owner, tag, query, run)
        except (S.PayloadError, CommandRejected) as exc:
            self._refused(command, exc, query)

    def _query_token(self, key: str) -> bool:
        session = self.session
        if session is None or self._closed:
            return False
        try:
            return any(r.ok is not None for r in session.liveliness().get(key, timeout=self.owner_confirm_timeout_s))
        except Exception:  # noqa: BLE001
            return False

    def _revoke_exposed(self, command: str, data: bytes) -> None:
        """A lease-carrying command arrived as a put: every subscriber saw it. Revoke it."""
        try:
            d = json.loads(data)
        except ValueError:
            d = None
        lease = d.get("lease") if isinstance(d, dict) else None
        if isinstance(lease, str) and lease in self.bound:
            owner, _ = self.bound.pop(lease)
            self.counters["leases_exposed"] += 1
            self._lost(
                owner,
                lease,
                f"lease of {owner!r} was sent in a put on cmd/{command} (visible to any "
                "subscriber): revoked, robot stopped",
            )
        if self._event_bucket.take():
            self._bridge_event(
                "rejected",
                f"cmd/{command} must be a query (it carries or returns the lease)",
                {"command": command, "via": "put"},
            )

    def _lost(self, owner: str, lease: str | None, message: str) -> None:
        self.counters["owners_lost"] += 1
        gone = Principal(Front.ZENOH, owner, True, "token vanished")
        try:
            res = self.service.submit(api.OwnerLost(gone, lease)).result
        except Exception:  # noqa: BLE001 - must not kill the callback chain
            log.exception("owner_lost(%r) failed", owner)
            return
        if isinstance(res, dict) and res.get("stopped"):
            self._bridge_event("owner_lost", message, {"owner": owner})

    def _handle_client(self, rest: str, alive: bool) -> None:
        owner, _, tag = rest.partition("/")
        if not _ID.fullmatch(owner) or (tag and not re.fullmatch(r"[0-9a-f]{8,32}", tag)):
            return  # such a token can own nothing (commands validate owner ids and tags)
        if alive:
            tags = self.tokens.setdefault(owner, set())
            if len(tags) < 16:
                tags.add(tag)
            return
        tags = self.tokens.get(owner, set())
        tags.discard(tag)
        if not tags:
            self.tokens.pop(owner, None)
        leases = [lease for lease, (o, t) in self.bound.items() if o == owner and t == tag]
        for lease in leases:
            self.bound.pop(lease, None)
            self._lost(owner, lease, f"commanding client {owner!r} disappeared: robot stopped")


def _estop_source(via: str, data: bytes) -> str:
    """Name the e-stop's source from its payload (at most 256 bytes: bounded cost, µs)."""
    return _estop_origin(via, data, lambda o, t: anonymous(Front.ZENOH, claimed=o))[0]


def _estop_origin(
    via: str, data: bytes, principal: Callable[[str | None, str | None], Principal]
) -> tuple[str, Principal, str | None]:
    """(source text, principal, fleet id) of an e-stop payload; any payload engages it regardless."""
    if not data.strip() or len(data) > 256:
        return (via if not data.strip() else f"{via} (unparsed payload)"), principal(None, None), None
    try:
        ec = S.parse_payload(S.EstopCommand, data)
    except S.PayloadError:
        return f"{via} (unparsed payload)", principal(None, None), None
    return f"{via} ({ec.source})", principal(ec.owner, ec.tag), ec.fleet


def _fleet_id_of(data: bytes) -> str:
    """A fleet e-stop without an id (an older client, a bare put): the same bytes give the same id."""
    import hashlib

    return hashlib.sha256(data).hexdigest()[:16]


def _prepare_spec(spec: object, limits: SafetyLimits) -> PreparedTrajectory:
    """Parse + build + feasibility, off the loop (the service's `prepare_trajectory`)."""
    from p3dx_rt.services.runtime.trajectory_prep import prepare_trajectory

    return prepare_trajectory(spec, limits)
