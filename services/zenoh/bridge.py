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

Every command goes through the service's one seam (`services/runtime/api.py`: a typed request naming its
principal, `service.submit`); this bridge only finds the principal and parses the payload.

Ownership: starting motion returns a lease (a 128-bit capability) in the query reply; heartbeats
and later teleop setpoints must carry it. The owner token is the sender's identity (arm, reset and
motion need a live one) and the fast dead-man (it stops the robot when it vanishes); it never
renews anything, because tokens are not authenticated (see docs/zenoh.md).

Threading: Zenoh calls back on its own threads. A callback checks the size, then hands the bytes
to a bounded per-key inbox (`zenoh_inbound`); the loop drains it a few items at a time. Trajectory
parsing and building run on one worker thread. Replies, state/events and telemetry go out on
three bounded lanes (`zenoh_outbound`). The e-stop has its own subscriber and hops straight to the
loop. Nothing here blocks the loop or grows without bound.

Size: one class, the binding of one service to one session, whose parts share the owner/lease
bookkeeping; the parts live beside it (`zenoh_inbound`: the bounded inboxes, rate limits and the
command path `CommandPath`; `zenoh_outbound`: the lanes and `BridgeOutput`; `fleet_ops`: the
fleet e-stop state `FleetLatch`; `p3dx_rt.schemas`: the payloads; `remote`: the client side).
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
from typing import TYPE_CHECKING, Any, Protocol

import zenoh

from p3dx_rt import schemas as S
from p3dx_rt.authority import Refusal
from p3dx_rt.payloads import _state_name
from p3dx_rt.services.remote.fleet import FLEET_ESTOP_TOKENS, FleetLatch
from p3dx_rt.services.runtime.api import HostedService
from p3dx_rt.services.zenoh.inbound import (
    _ID,
    COMMANDS,
    QUERY_ONLY,
    CommandPath,
    Inbox,
    Leaked,
    Limits,
    Received,
    TokenBucket,
    Worker,
    _max_bytes,
)
from p3dx_rt.services.zenoh.outbound import BridgeOutput, Outbound

if TYPE_CHECKING:
    from p3dx_rt.config import ServiceConfig
    from p3dx_rt.services.runtime.api import JSON
    from p3dx_rt.services.zenoh.config import SessionPlan


__all__ = [
    "ZenohBridge",
    "DuplicateRobot",
    "attach",
    "attach_zenoh",
    "key_prefix",
    "COMMANDS",
]

log = logging.getLogger("p3dx_rt.zenoh")

#: the robot's own flags in the status reply (from the latest SIP)
_JSON = zenoh.Encoding("application/json")


class _Declared(Protocol):
    """A declared Zenoh entity (subscriber, queryable, token, listener): closing undeclares it."""

    def undeclare(self) -> None: ...


def key_prefix(robot_id: str) -> str:
    return f"p3dx/{robot_id}"


class DuplicateRobot(RuntimeError):
    """Another live service already serves this robot id; the message names it."""


class ZenohBridge(CommandPath, FleetLatch, BridgeOutput):
    """Binds one `RobotService` to one Zenoh session under `p3dx/<robot_id>/`.

    Create on the service's event loop (it captures the running loop), then `start()`; or use
    `attach_zenoh` / `attach`. `close()` (or `await aclose()`) undeclares everything.
    """

    def __init__(
        self,
        service: HostedService,
        session: zenoh.Session | None,
        robot_id: str,
        *,
        loop: asyncio.AbstractEventLoop | None = None,
        owns_session: bool = False,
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
        self.session_plan: SessionPlan | None = None  # set when opened by attach()
        self.served_by = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(), "zid": None}
        self._entities: list[_Declared] = []
        self._pubs: dict[str, zenoh.Publisher] = {}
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
        self._fleet_found: list[str] = []  # fleet e-stop tokens seen before start()
        self._fleet_seen: set[str] = set()  # fleet e-stop ids this robot has latched (or reset) already
        #: fid -> the token this robot holds while latched by it
        self._fleet_tokens: dict[str, zenoh.LivelinessToken] = {}

    @property
    def owners(self) -> set[str]:
        """Owner names with a live token."""
        return set(self.tokens)

    @property
    def trajectory_builds_available(self) -> float:
        """Trajectory builds the rate limit would allow right now (up to `limits.build_rate`'s burst):
        a test harness waits on it so its next test starts with the full burst."""
        return self._build_bucket.available()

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
            s.liveliness().declare_subscriber(FLEET_ESTOP_TOKENS, self._z_on_fleet_token, history=True),
            s.liveliness().declare_token(f"{p}/alive"),
        ]
        svc = self.service
        for unsub in (svc.subscribe_state(self._on_state), svc.subscribe_events(self._on_event)):
            if callable(unsub):
                self._unlisten.append(unsub)
        # telemetry and odom cost the loop every tick / SIP: listen only while someone subscribes
        for kind in ("telemetry", "odom"):
            # zenoh's stub types matching_status as a bool; at run time it is a MatchingStatus
            pub: Any = self._pubs[kind]
            self._entities.append(
                pub.declare_matching_listener(lambda status, k=kind: self._z_on_matching(k, bool(status.matching)))
            )
            self._set_streaming(kind, bool(pub.matching_status.matching))
        state = _state_name(svc.state)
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
        for key in self._fleet_found:  # a fleet e-stop in force: come up latched, saying why
            self._fleet_token_seen(key)
        self._fleet_found.clear()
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
            unsub = self.service.add_record_listener(kind, self._on_telemetry if kind == "telemetry" else self._on_odom)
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
        self._release_fleet_tokens()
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
            await asyncio.to_thread(self._query_fleet)
            self.start()
            return

    def _die(self, message: str) -> None:
        """A condition under which this service must not run: say so and shut it down."""
        self.fatal = message
        log.error("%s", message)
        self.service.request_shutdown()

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
        self.loop.call_soon_threadsafe(self._estop_put, data, str(sample.key_expr))
        self._interrupt_step()  # queued first: the loop runs it as soon as the aborted step returns

    def _interrupt_step(self) -> None:
        """Abort a controller step running inline on the loop, so the e-stop hop need not wait for it."""
        self.service.interrupt_step()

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
                self._inbox.offer("leak", Leaked(command, pl.to_bytes()))  # a lease seen in public is revoked
            return
        if len(pl) > _max_bytes(command):
            self.counters["oversize"] += 1
            return
        if not self._inbox.offer(command or "?", Received(None, command, pl.to_bytes())):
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
        if not self._inbox.offer(command or "?", Received(query, command, pl.to_bytes() if pl is not None else b"")):
            self.counters["inbox_dropped"] += 1
            self._reply_err(
                query, command, S.PayloadError(f"busy: cmd/{command} queue full, try again", code=Refusal.RATE_LIMITED)
            )

    def _z_on_status(self, query: zenoh.Query) -> None:
        if not self._inbox.offer("status", Received(query, "status", b"")):
            self.counters["inbox_dropped"] += 1

    def _z_on_client(self, sample: zenoh.Sample) -> None:
        rest = str(sample.key_expr)[len(self.prefix) + len("/clients/") :]
        alive = sample.kind == zenoh.SampleKind.PUT
        self.loop.call_soon_threadsafe(self._handle_client, rest, alive)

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

    def _robot_report(self) -> JSON:
        st = self.service.latest
        if st is None:
            return {}
        return {
            "battery_v": st.battery_v,
            "motors_enabled": st.motors_enabled,
            "stall_left": st.stall_left,
            "stall_right": st.stall_right,
            "bumpers_front": st.bumpers_front,
            "bumpers_rear": st.bumpers_rear,
            "estop_pressed": st.estop_pressed,
            "age_s": max(0.0, self.clock() - st.t),
        }


def _close_opened(fut: asyncio.Future[zenoh.Session]) -> None:
    if not fut.cancelled() and fut.exception() is None:
        fut.result().close()


def _num(v: object, default: float | None = None) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return default
    import math

    return float(v) if math.isfinite(v) else default


# ---------------------------------------------------------------------- entry points


def attach_zenoh(
    service: HostedService,
    session_or_config: zenoh.Session | zenoh.Config | str | os.PathLike[str] | None,
    robot_id: str,
    *,
    check_duplicate: bool = True,
    **kw: Any,
) -> ZenohBridge:
    """Bind `service` to Zenoh now, on the running loop (blocking briefly to open a session).

    `session_or_config`: an open `zenoh.Session` (not closed by the bridge), a `zenoh.Config`,
    a path to a JSON5 file, or None for the loopback default (listen on tcp/127.0.0.1:7447).
    Raises `zenoh.ZError` if the session cannot be opened, `DuplicateRobot` if the id is served.
    """
    from p3dx_rt.services.zenoh import config as zc

    if isinstance(session_or_config, zenoh.Session):
        bridge = ZenohBridge(service, session_or_config, robot_id, **kw)
        if check_duplicate:
            bridge.check_duplicate()
        bridge._query_fleet()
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
        bridge._query_fleet()
        return bridge.start()
    except Exception:
        session.close()
        raise


async def attach(service: HostedService, config: ServiceConfig, *, retry_s: float = 2.0) -> ZenohBridge:
    """The hook `p3dx-rt run` calls: `config` is the `ServiceConfig` (robot_id, zenoh_config,
    zenoh_listen). Returns at once; the session is opened off the loop and re-tried while it
    cannot be (e.g. the router is not up yet). A busy listen endpoint or a robot id that another
    service already serves sets `bridge.fatal` and shuts the service down. `await bridge.aclose()`.
    """
    from p3dx_rt.services.zenoh import config as zc

    plan = zc.session_plan(config)  # file, rmw_zenoh-style (--ros2) or loopback default; flags on top
    log.info("%s", plan.summary())
    for note in plan.notes:
        log.warning("zenoh: %s", note)
    bridge = ZenohBridge(service, None, config.robot_id)
    bridge.session_plan = plan
    bridge._open_task = asyncio.ensure_future(bridge._open_in_background(plan.config, retry_s))
    return bridge
