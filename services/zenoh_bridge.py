"""The robot service's Zenoh interface: telemetry out, validated commands in, dead-man, leases.

Key space (all under `p3dx/<robot_id>/`):

    telemetry  put, every tick               odom     put, every SIP
    state      put, on every transition      events   put, faults / e-stops / rejections
    alive      liveliness token of the service
    status     queryable: state, owner, config summary, counters, loop statistics
    cmd/<c>    a *query* gets a reply (CommandResult) or a reply_err (CommandError). Commands that
               carry or return a lease (trajectory, start, teleop, heartbeat, release) are queries
               only: a put is seen by every subscriber of the key, a query only by the queryable.
               arm, disarm, stop, reset, odometry_reset may also be puts; any put on cmd/estop
               engages the e-stop, whatever its payload.
    clients/<owner>/<tag>  liveliness tokens of commanding sessions (the fast dead-man)

Ownership: starting motion returns a lease (a 128-bit capability) in the query reply; heartbeats
and later teleop setpoints must carry it. The owner token only ever *stops* the robot (when it
vanishes); it never renews anything, because tokens are not authenticated (see docs/zenoh.md).

Threading: Zenoh calls back on its own threads. A callback checks the size, then hands the bytes
to a bounded per-key inbox (`zenoh_inbound`); the loop drains it a few items at a time. Trajectory
parsing and building run on one worker thread. Replies, state/events and telemetry go out on
three bounded lanes (`zenoh_outbound`). The e-stop has its own subscriber and hops straight to the
loop. Nothing here blocks the loop or grows without bound.

Size: one class, the binding of one service to one session, whose methods share the owner/lease
bookkeeping; the parts that stand alone already live beside it (`zenoh_inbound`: the bounded
inboxes and rate limits; `zenoh_outbound`: the lanes; `p3dx_rt.schemas`: the payloads; `remote`:
the client side and the key names).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import re
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from p3dx_rt import schemas as S
from p3dx_rt.safety import CommandRejected
from p3dx_rt.services.zenoh_inbound import Inbox, Limits, TokenBucket, Worker
from p3dx_rt.services.zenoh_outbound import Outbound, odom_payload, telemetry_payload

__all__ = [
    "ZenohBridge",
    "DuplicateRobot",
    "attach",
    "attach_zenoh",
    "key_prefix",
    "telemetry_payload",
    "odom_payload",
    "COMMANDS",
]

log = logging.getLogger("p3dx_rt.zenoh")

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
#: the robot's own flags in the status reply (from the latest SIP)
_ROBOT_FIELDS = (
    "battery_v",
    "motors_enabled",
    "stall_left",
    "stall_right",
    "bumpers_front",
    "bumpers_rear",
    "estop_pressed",
)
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
_JSON = zenoh.Encoding("application/json")
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def key_prefix(robot_id: str) -> str:
    return f"p3dx/{robot_id}"


def _max_bytes(command: str) -> int:
    return _MODELS.get(command, S.SimpleCommand).max_bytes


class DuplicateRobot(RuntimeError):
    """Another live service already serves this robot id; the message names it."""


class ZenohBridge:
    """Binds one `RobotService` to one Zenoh session under `p3dx/<robot_id>/`.

    Create on the service's event loop (it captures the running loop), then `start()`; or use
    `attach_zenoh` / `attach`. `close()` (or `await aclose()`) undeclares everything.
    """

    def __init__(
        self,
        service: Any,
        session: zenoh.Session | None,
        robot_id: str,
        *,
        loop: asyncio.AbstractEventLoop | None = None,
        owns_session: bool = False,
        require_owner: bool = True,
        owner_confirm_timeout_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
        limits: Limits | None = None,
        duplicate_check_s: float = 1.0,
    ) -> None:
        if not _ID.fullmatch(robot_id):
            raise ValueError(f"robot id {robot_id!r} is not a valid key chunk (letters, digits, _ . -)")
        self.service = service
        self.session = session
        self.robot_id = robot_id
        self.prefix = key_prefix(robot_id)
        self.loop = loop or asyncio.get_running_loop()
        self.owns_session = owns_session
        self.require_owner = require_owner
        self.owner_confirm_timeout_s = owner_confirm_timeout_s
        self.duplicate_check_s = duplicate_check_s
        self.clock = clock
        self.limits = limits or Limits()
        #: live client tokens: owner -> tags ("" for a token without a tag)
        self.tokens: dict[str, set[str]] = {}
        #: leases this bridge handed out: lease -> (owner, tag)
        self.bound: dict[str, tuple[str, str]] = {}
        self.counters: dict[str, int] = {
            k: 0
            for k in (
                "commands_ok",
                "commands_rejected",
                "payload_errors",
                "estop_puts",
                "estop_coalesced",
                "owners_lost",
                "published",
                "oversize",
                "inbox_dropped",
                "rate_limited",
                "worker_busy",
                "motion_puts_refused",
                "leases_exposed",
                "claims_refused",
                "inbound_errors",
            )
        }
        self.fatal: str | None = None
        self.session_plan: Any = None  # zenoh_config.SessionPlan when opened by attach()
        self.served_by = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(), "zid": None}
        self._entities: list[Any] = []
        self._pubs: dict[str, Any] = {}
        self._unlisten: list[Callable[[], None]] = []
        self._out = Outbound()
        self._inbox = Inbox(self.loop, self._handle, self.limits, self._count)
        self._worker = Worker(self.loop)
        self._buckets = {k: TokenBucket(*v, clock=clock) for k, v in self.limits.rate.items()}
        self._build_bucket = TokenBucket(*self.limits.build_rate, clock=clock)
        self._build_lock = threading.Lock()
        self._owner_buckets: OrderedDict[tuple[str, str], TokenBucket] = OrderedDict()
        self._event_bucket = TokenBucket(20.0, 50.0, clock=clock)
        self._estop_pending = False
        self._streams: dict[str, Callable[[], None]] = {}  # telemetry / odom listeners while subscribed
        self._closed = False
        self._pending: set[asyncio.Future[None]] = set()
        self._started = False
        self._last_state: str | None = None
        self._open_task: asyncio.Task[None] | None = None

    @property
    def owners(self) -> set[str]:
        """Owner names with a live token."""
        return set(self.tokens)

    # ------------------------------------------------------------------ lifecycle
    def check_duplicate(self) -> None:
        """Blocking: raise `DuplicateRobot` if another service already answers for this id."""
        s = self.session
        assert s is not None
        alive = [r for r in s.liveliness().get(f"{self.prefix}/alive", timeout=self.duplicate_check_s) if r.ok]
        others = []
        for r in s.get(
            f"{self.prefix}/status",
            timeout=self.duplicate_check_s,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
        ):
            if r.ok is not None:
                try:
                    others.append(json.loads(r.ok.payload.to_bytes()).get("served_by") or {})
                except ValueError:
                    others.append({})
        if alive or others:
            who = (
                "; ".join(f"pid {o.get('pid', '?')} on {o.get('host', '?')} (zid {o.get('zid', '?')})" for o in others)
                or "a service whose status does not answer"
            )
            raise DuplicateRobot(
                f"robot id {self.robot_id!r} is already served on this Zenoh network by {who}; "
                "give this service another --robot-id (or stop the other one)"
            )

    @property
    def closed(self) -> bool:
        return self._closed

    def start(self) -> ZenohBridge:
        """Declare publishers, token, subscribers and queryables; register service listeners."""
        if self._started:
            return self
        if self.session is None:
            raise RuntimeError("no Zenoh session (use attach() to open one in the background)")
        self._started = True
        self.served_by["zid"] = str(self.session.zid())
        self._out.start()
        self._worker.start()
        s, p = self.session, self.prefix
        for name in ("telemetry", "odom", "state", "events"):
            reliable = name in ("state", "events")
            self._pubs[name] = s.declare_publisher(
                f"{p}/{name}",
                encoding=_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.INTERACTIVE_HIGH if reliable else zenoh.Priority.DATA,
            )
        self._entities += [
            s.declare_subscriber(f"{p}/cmd/estop", self._z_on_estop),
            s.declare_subscriber(f"{p}/cmd/**", self._z_on_put),
            s.declare_queryable(f"{p}/cmd/**", self._z_on_query),
            s.declare_queryable(f"{p}/status", self._z_on_status),
            s.liveliness().declare_subscriber(f"{p}/clients/**", self._z_on_client, history=True),
            s.liveliness().declare_token(f"{p}/alive"),
        ]
        svc = self.service
        for kind, cb in (("state", self._on_state), ("event", self._on_event)):
            unsub = svc.add_listener(kind, cb)
            if callable(unsub):
                self._unlisten.append(unsub)
        # telemetry and odom cost the loop every tick / SIP: listen only while someone subscribes
        for kind in ("telemetry", "odom"):
            pub = self._pubs[kind]
            self._entities.append(
                pub.declare_matching_listener(lambda status, k=kind: self._z_on_matching(k, bool(status.matching)))
            )
            self._set_streaming(kind, bool(pub.matching_status.matching))
        state = _state_name(getattr(svc, "state", None))
        self._last_state = state
        if state is not None:
            self._publish(
                "state",
                S.StateChange,
                {
                    "robot_id": self.robot_id,
                    "t": self.clock(),
                    "state": state,
                    "previous": None,
                    "reason": "zenoh interface up",
                },
            )
        log.info("zenoh interface up under %s/", p)
        return self

    def _z_on_matching(self, kind: str, matching: bool) -> None:
        """Zenoh thread: a first subscriber appeared for `kind`, or the last one went."""
        with contextlib.suppress(RuntimeError):  # the loop is closing
            self.loop.call_soon_threadsafe(self._set_streaming, kind, matching)

    def _set_streaming(self, kind: str, on: bool) -> None:
        """Loop: attach or detach the service listener that feeds the `kind` publisher."""
        if self._closed:
            return
        unsub = self._streams.pop(kind, None)
        if unsub is not None:
            unsub()
        if on:
            unsub = self.service.add_listener(kind, self._on_telemetry if kind == "telemetry" else self._on_odom)
            if callable(unsub):
                self._streams[kind] = unsub
        self.counters[f"{kind}_subscribed"] = int(on)

    def close(self) -> None:
        """Undeclare (token first, so watchers see the robot go), stop the threads, close the
        session if we opened it. Blocking: from the loop prefer `await aclose()`."""
        if self._closed:
            return
        self._closed = True
        if self._open_task is not None:
            self._open_task.cancel()
        for unsub in [*self._unlisten, *self._streams.values()]:
            try:
                unsub()
            except Exception:  # noqa: BLE001
                pass
        self._unlisten.clear()
        self._streams.clear()
        if self._started:
            self._out.stop()
            self._worker.stop()
        for ent in [*reversed(self._entities), *self._pubs.values()]:
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self._entities.clear()
        self._pubs.clear()
        if self.owns_session and self.session is not None:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001
                pass

    async def aclose(self) -> None:
        await asyncio.to_thread(self.close)

    async def _open_in_background(self, config: zenoh.Config, retry_s: float) -> None:
        """Open the session off the loop; retry while the router is unreachable. A listen
        endpoint that is busy, or a robot id that is already served, ends the service."""
        loop = asyncio.get_running_loop()
        while not self._closed:
            fut = loop.run_in_executor(None, zenoh.open, config)
            try:
                session = await asyncio.shield(fut)
            except asyncio.CancelledError:
                fut.add_done_callback(_close_opened)  # closed while opening: close what it opens
                raise
            except Exception as exc:  # noqa: BLE001 - zenoh.ZError and config errors
                text = str(exc)
                if "Address already in use" in text or "Can not create a new" in text:
                    ep = re.search(r"bound to (\S+?):? \[", text)
                    self._die(
                        f"zenoh listen endpoint {ep.group(1) if ep else ''} is busy (another "
                        "`p3dx-rt run`, or a Zenoh router such as rmw_zenohd, on this machine?): give this "
                        "one --zenoh-listen tcp/127.0.0.1:<free port>, or connect to that router instead "
                        "(--connect ENDPOINT; with --ros2 no --zenoh-config is needed, docs/ros2.md)"
                    )
                    return
                log.warning("zenoh session not open (%s); retrying in %.0f s", text.split(" at /")[0], retry_s)
                await asyncio.sleep(retry_s)
                continue
            if self.closed:  # closed while the session was opening
                await asyncio.to_thread(session.close)
                return
            self.session = session
            self.owns_session = True
            try:
                await asyncio.to_thread(self.check_duplicate)
            except DuplicateRobot as exc:
                self._die(str(exc))
                return
            self.start()
            return

    def _die(self, message: str) -> None:
        """A condition under which this service must not run: say so and shut it down."""
        self.fatal = message
        log.error("%s", message)
        stop = getattr(self.service, "request_shutdown", None)
        if callable(stop):
            stop()

    # ------------------------------------------------------------------ Zenoh threads
    # These run on Zenoh's threads: size check, hand over to a bounded inbox, return.
    def _z_on_estop(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        if self._estop_pending:  # one hop in flight is enough: it latches whatever comes after
            self.counters["estop_coalesced"] += 1
            return
        self._estop_pending = True
        pl = sample.payload
        data = pl.to_bytes() if len(pl) <= 256 else b"<oversize>"
        self.loop.call_soon_threadsafe(self._estop_put, data)
        self._interrupt_step()  # queued first: the loop runs it as soon as the aborted step returns

    def _interrupt_step(self) -> None:
        """Abort a controller step running inline on the loop, so the e-stop hop need not wait for it."""
        interrupt = getattr(self.service, "interrupt_step", None)
        if callable(interrupt):
            interrupt()

    def _z_on_put(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        command = self._command_of(str(sample.key_expr))
        if command == "estop":
            return  # its own subscriber has it
        pl = sample.payload
        if command in QUERY_ONLY:
            self.counters["motion_puts_refused"] += 1
            if command != "start" and command != "trajectory" and len(pl) <= _max_bytes(command):
                self._inbox.offer("leak", (command, pl.to_bytes()))  # a lease seen in public is revoked
            return
        if len(pl) > _max_bytes(command):
            self.counters["oversize"] += 1
            return
        if not self._inbox.offer(command or "?", (None, command, pl.to_bytes())):
            self.counters["inbox_dropped"] += 1

    def _z_on_query(self, query: zenoh.Query) -> None:
        command = self._command_of(str(query.key_expr))
        pl = query.payload
        size = len(pl) if pl is not None else 0
        if command == "estop":
            self.loop.call_soon_threadsafe(self._estop_query, query, pl.to_bytes()[:256] if pl is not None else b"")
            self._interrupt_step()
            return
        if size > _max_bytes(command):
            self.counters["oversize"] += 1
            self.counters["payload_errors"] += 1
            self._reply_err(
                query,
                command,
                S.PayloadError(f"payload too large: {size} bytes > {_max_bytes(command)} allowed for cmd/{command}"),
            )
            return
        if not self._inbox.offer(command or "?", (query, command, pl.to_bytes() if pl is not None else b"")):
            self.counters["inbox_dropped"] += 1
            self._reply_err(query, command, S.PayloadError(f"busy: cmd/{command} queue full, try again"))

    def _z_on_status(self, query: zenoh.Query) -> None:
        if not self._inbox.offer("status", (query, "status", b"")):
            self.counters["inbox_dropped"] += 1

    def _z_on_client(self, sample: zenoh.Sample) -> None:
        rest = str(sample.key_expr)[len(self.prefix) + len("/clients/") :]
        alive = sample.kind == zenoh.SampleKind.PUT
        self.loop.call_soon_threadsafe(self._handle_client, rest, alive)

    # ------------------------------------------------------------------ loop: commands
    def _count(self, name: str) -> None:
        self.counters[name] = self.counters.get(name, 0) + 1

    def _estop_put(self, data: bytes) -> None:
        """Any put on cmd/estop: engage first, look at the payload afterwards."""
        self._estop_pending = False
        self.counters["estop_puts"] += 1
        try:
            self.service.estop(_estop_source("zenoh put", data))
        except Exception:  # noqa: BLE001 - the service latches before it could raise
            log.exception("estop from a Zenoh put failed")

    def _estop_query(self, query: zenoh.Query, data: bytes) -> None:
        try:
            self._ok(query, "estop", self.service.estop(_estop_source("zenoh query", data)))
        except CommandRejected as exc:
            self._reply_err(query, "estop", exc)

    def _command_of(self, key: str) -> str:
        return key[len(self.prefix) + len("/cmd/") :] if key.startswith(self.prefix + "/cmd/") else ""

    def _handle(self, key: str, item: Any) -> None:
        """One inbox item, on the loop."""
        if key == "leak":
            self._revoke_exposed(*item)
            return
        query, command, data = item
        if command == "status":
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
                    f"{self.limits.rate.get(command, self.limits.default_rate)[0]:g}/s"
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
            raise S.PayloadError(f"rate limited: cmd/{command} from owner {owner!r}")

    def _execute(self, command: str, data: bytes, query: zenoh.Query | None) -> None:
        """Validate and run one command on the loop. Raises PayloadError / CommandRejected;
        on success replies (queries) itself, possibly later (worker, owner confirmation)."""
        svc = self.service
        if command in QUERY_ONLY and query is None:
            raise S.PayloadError(f"cmd/{command} must be a query (it carries or returns the lease)")
        if command in _SIMPLE:
            S.parse_payload(S.SimpleCommand, data)
            fn = getattr(svc, command, None)
            if fn is None:
                raise S.PayloadError(f"cmd/{command} is not supported by this service")
            self._ok(query, command, fn())
            return
        if command == "heartbeat":
            hb = S.parse_payload(S.HeartbeatCommand, data)
            self._owner_ok(command, hb.owner)
            self._ok(query, command, svc.heartbeat(hb.owner, hb.lease))
            return
        if command == "release":
            rc = S.parse_payload(S.ReleaseCommand, data)
            self.bound.pop(rc.lease, None)
            self._ok(query, command, svc.release(rc.lease))
            return
        if command == "teleop":
            tc = S.parse_payload(S.TeleopCommand, data)
            self._owner_ok(command, tc.owner)
            if tc.lease is not None:
                self._ok(query, command, svc.teleop(tc.v_m_s, tc.omega_rad_s, owner=tc.owner, lease=tc.lease))
                return
            self._with_owner(
                command, tc.owner, tc.tag, query, lambda: svc.teleop(tc.v_m_s, tc.omega_rad_s, owner=tc.owner)
            )
            return
        if command in ("trajectory", "start"):
            self._prepare(command, data, query)
            return
        raise S.PayloadError(f"unknown command {command!r}; known: {', '.join(COMMANDS)}")

    def _prepare(self, command: str, data: bytes, query: zenoh.Query | None) -> None:
        """Parse and build on the worker; start (state, start distance, commit) back on the loop."""
        limits = getattr(getattr(self.service, "safety", None), "limits", None)

        def job() -> tuple[S.TrajectoryCommand, Any]:
            tr = S.parse_payload(S.TrajectoryCommand, data)
            with self._build_lock:  # parsing is ~1 ms; building a long path is ~100 ms: bounded apart
                if not self._build_bucket.take():
                    self.counters["rate_limited"] += 1
                    raise S.PayloadError(
                        f"rate limited: trajectories are built at most {self.limits.build_rate[0]:g}/s"
                    )
            return tr, _prepare_spec(tr.trajectory, limits)

        def done(res: Any, err: BaseException | None) -> None:
            if err is not None:
                if isinstance(err, (S.PayloadError, CommandRejected)):
                    self._refused(command, err, query)
                else:
                    self._refused(command, CommandRejected(f"invalid trajectory: {err}"), query)
                return
            tr, prepared = res
            try:
                if tr.owner is not None:
                    self._owner_ok(command, tr.owner)
                self._with_owner(
                    command, tr.owner, tr.tag, query, lambda: self.service.start_trajectory(prepared, owner=tr.owner)
                )
            except (S.PayloadError, CommandRejected) as exc:
                self._refused(command, exc, query)

        if not self._worker.submit(job, done):
            self.counters["worker_busy"] += 1
            raise S.PayloadError("busy: another trajectory is being prepared, try again")

    def _with_owner(
        self,
        command: str,
        owner: str | None,
        tag: str | None,
        query: zenoh.Query | None,
        run: Callable[[], dict[str, Any]],
    ) -> None:
        """Motion from rest needs a live owner token of the sending session, and the name must not
        be held by another live session. The lease in the result is bound to that token."""
        if owner is None:
            if self.require_owner:
                raise S.PayloadError(
                    f"{command} needs an owner and the tag of its liveliness token "
                    f"{self.prefix}/clients/<owner>/<tag> (the dead-man)"
                )
            self._ok(query, command, run())
            return
        tag = tag or ""
        held = self.tokens.get(owner, set()) - {tag}
        if held and self.require_owner:
            self.counters["claims_refused"] += 1
            reason = (
                f"owner name {owner!r} is held by another live session (token "
                f"{self.prefix}/clients/{owner}/{sorted(held)[0]}); pick another --owner"
            )
            self._bridge_event("claim_refused", reason, {"owner": owner, "command": command})
            raise CommandRejected(reason)
        if tag in self.tokens.get(owner, set()) or not self.require_owner:
            self._commit(command, owner, tag, query, run)
            return
        task = asyncio.ensure_future(self._confirm_owner_then(command, owner, tag, query, run))
        self._pending.add(task)  # a task nobody references can be collected before it runs
        task.add_done_callback(self._pending.discard)

    def _commit(
        self, command: str, owner: str, tag: str, query: zenoh.Query | None, run: Callable[[], dict[str, Any]]
    ) -> None:
        res = run()
        lease = res.get("lease") if isinstance(res, dict) else None
        if isinstance(lease, str):
            self.bound = {lease: (owner, tag)}  # one motion at a time: older leases are void
        self._ok(query, command, res)

    async def _confirm_owner_then(
        self, command: str, owner: str, tag: str, query: zenoh.Query | None, run: Callable[[], dict[str, Any]]
    ) -> None:
        key = f"{self.prefix}/clients/{owner}" + (f"/{tag}" if tag else "")
        live = await asyncio.to_thread(self._query_token, key)
        try:
            if not live and tag not in self.tokens.get(owner, set()):
                raise S.PayloadError(
                    f"owner {owner!r} has no liveliness token {key}; declare it before commanding (it is the dead-man)"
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
        try:
            res = self.service.owner_lost(owner, lease)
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

    def _handle_status(self, query: zenoh.Query) -> None:
        try:
            st = self.service.status()
        except Exception as exc:  # noqa: BLE001
            self._reply_err(query, "status", S.PayloadError(f"status unavailable: {exc!r}"))
            return
        data = {
            "robot_id": self.robot_id,
            "t": self.clock(),
            "state": _state_name(st.get("state")) or _state_name(self.service.state),
            "service": st,
            "loop": st.get("loop") or {},
            "bridge": self._counters(),
            "owners": sorted(self.tokens),
            "served_by": self.served_by,
            "robot": self._robot_report(),
        }
        self._out.submit("replies", lambda: self._reply_model(query, f"{self.prefix}/status", S.Status, data))

    def _robot_report(self) -> dict[str, Any]:
        st = getattr(self.service, "latest", None)
        if st is None:
            return {}
        rob = {k: getattr(st, k, None) for k in _ROBOT_FIELDS}
        rob["age_s"] = max(0.0, self.clock() - st.t)
        return rob

    # ------------------------------------------------------------------ replies
    def _ok(self, query: zenoh.Query | None, command: str, result: Any) -> None:
        self.counters["commands_ok"] += 1
        if query is None:
            return
        data = {
            "command": command,
            "state": _state_name(self.service.state),
            "result": result if isinstance(result, dict) else {"value": result},
        }
        self._out.submit(
            "replies", lambda: self._reply_model(query, f"{self.prefix}/cmd/{command}", S.CommandResult, data)
        )

    def _reply_model(self, query: zenoh.Query, key: str, model: type[S._Outbound], data: dict[str, Any]) -> None:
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
        reason = getattr(exc, "reason", str(exc))
        errors = getattr(exc, "errors", [])
        body = S.CommandError(command=command[:32] or "?", reason=reason[:2000], errors=S.sanitize(errors)).to_json()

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

    def _publish(
        self, name: str, model: type[S._Outbound], data: dict[str, Any] | Callable[[], dict[str, Any]]
    ) -> None:
        """Validate, serialise and put on the outbound lane; `data` may be a builder run there too."""
        pub = self._pubs.get(name)
        if pub is None or self._closed:
            return

        def send() -> None:
            fields = data() if callable(data) else data
            pub.put(model.model_validate(S.sanitize(fields)).to_json())
            self.counters["published"] += 1

        self._out.submit("telemetry" if name in ("telemetry", "odom") else "reliable", send)

    def _bridge_event(self, kind: str, message: str, data: dict[str, Any]) -> None:
        self._publish(
            "events",
            S.Event,
            {"robot_id": self.robot_id, "t": self.clock(), "kind": kind, "message": message[:2000], "data": data},
        )

    # the service's dicts are built fresh for each tick / SIP and never changed: the lane may read them
    def _on_telemetry(self, d: dict[str, Any]) -> None:
        self._publish("telemetry", S.Telemetry, lambda: telemetry_payload(self.robot_id, d))

    def _on_odom(self, d: dict[str, Any]) -> None:
        self._publish("odom", S.Odom, lambda: odom_payload(self.robot_id, d))

    def _on_state(self, d: dict[str, Any]) -> None:
        new = _state_name(d.get("to") or d.get("state"))
        if new is None:
            return
        prev = _state_name(d.get("from") or d.get("previous")) or self._last_state
        self._last_state = new
        if new != "RUNNING":
            self.bound.clear()  # the motion ended: its lease is void
        self._publish(
            "state",
            S.StateChange,
            {
                "robot_id": self.robot_id,
                "t": _num(d.get("t"), self.clock()),
                "state": new,
                "previous": prev,
                "reason": str(d.get("reason", ""))[:500] or None,
            },
        )

    def _on_event(self, d: dict[str, Any]) -> None:
        kind = str(d.get("kind", "event"))[:64]
        rest = {k: v for k, v in d.items() if k not in ("kind", "t")}
        message = str(rest.pop("reason", rest.pop("message", "")))[:2000]
        self._publish(
            "events",
            S.Event,
            {
                "robot_id": self.robot_id,
                "t": _num(d.get("t"), self.clock()),
                "kind": kind,
                "message": message,
                "data": rest,
            },
        )


def _estop_source(via: str, data: bytes) -> str:
    """Name the e-stop's source from its payload (at most 256 bytes: bounded cost, µs)."""
    if not data.strip() or len(data) > 256:
        return via if not data.strip() else f"{via} (unparsed payload)"
    try:
        return f"{via} ({S.parse_payload(S.EstopCommand, data).source})"
    except S.PayloadError:
        return f"{via} (unparsed payload)"


def _prepare_spec(spec: Any, limits: Any) -> Any:
    """Parse + build + feasibility, off the loop (the service's `prepare_trajectory` if it has one)."""
    try:
        from p3dx_rt.services.robot_service import prepare_trajectory
    except ImportError:
        return spec
    return prepare_trajectory(spec, limits)


def _close_opened(fut: asyncio.Future[Any]) -> None:
    if not fut.cancelled() and fut.exception() is None:
        fut.result().close()


def _num(v: Any, default: float | None = None) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return default
    import math

    return float(v) if math.isfinite(v) else default


def _state_name(v: Any) -> str | None:
    if v is None:
        return None
    name = str(getattr(v, "value", v))
    return name if name in S.STATE_NAMES else None


# ---------------------------------------------------------------------- entry points


def attach_zenoh(
    service: Any, session_or_config: Any, robot_id: str, *, check_duplicate: bool = True, **kw: Any
) -> ZenohBridge:
    """Bind `service` to Zenoh now, on the running loop (blocking briefly to open a session).

    `session_or_config`: an open `zenoh.Session` (not closed by the bridge), a `zenoh.Config`,
    a path to a JSON5 file, or None for the loopback default (listen on tcp/127.0.0.1:7447).
    Raises `zenoh.ZError` if the session cannot be opened, `DuplicateRobot` if the id is served.
    """
    from p3dx_rt.services import zenoh_config as zc

    if isinstance(session_or_config, zenoh.Session):
        bridge = ZenohBridge(service, session_or_config, robot_id, **kw)
        if check_duplicate:
            bridge.check_duplicate()
        return bridge.start()
    if session_or_config is None:
        cfg = zc.service_config()
    elif isinstance(session_or_config, zenoh.Config):
        cfg = session_or_config
    else:
        cfg = zc.load_config(Path(session_or_config))
    session = zenoh.open(cfg)
    try:
        bridge = ZenohBridge(service, session, robot_id, owns_session=True, **kw)
        if check_duplicate:
            bridge.check_duplicate()
        return bridge.start()
    except Exception:
        session.close()
        raise


async def attach(service: Any, config: Any, *, retry_s: float = 2.0) -> ZenohBridge:
    """The hook `p3dx-rt run` calls: `config` is the `ServiceConfig` (robot_id, zenoh_config,
    zenoh_listen). Returns at once; the session is opened off the loop and re-tried while it
    cannot be (e.g. the router is not up yet). A busy listen endpoint or a robot id that another
    service already serves sets `bridge.fatal` and shuts the service down. `await bridge.aclose()`.
    """
    from p3dx_rt.services import zenoh_config as zc

    plan = zc.session_plan(config)  # file, rmw_zenoh-style (--ros2) or loopback default; flags on top
    log.info("%s", plan.summary())
    for note in plan.notes:
        log.warning("zenoh: %s", note)
    bridge = ZenohBridge(service, None, config.robot_id)
    bridge.session_plan = plan
    bridge._open_task = asyncio.ensure_future(bridge._open_in_background(plan.config, retry_s))
    return bridge
