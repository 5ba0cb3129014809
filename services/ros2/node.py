"""The robot service as a ROS 2 node on a Zenoh session (rmw_zenoh or zenoh-bridge-ros2dds keys).

Threading, as in the Zenoh bridge: a Zenoh callback copies (and for cmd_vel decodes and checks)
the bytes, then hops to the service's loop with `call_soon_threadsafe`; cmd_vel is coalesced to
the newest sample, so a flood costs one pending callback, not a queue. Service calls happen on
the loop. Building messages, CDR, `put` and `reply` run on this node's own output thread, behind
a bounded queue (telemetry is dropped and counted when it is full); never on the loop.

Authority: every cmd_vel sample and service call goes through the service's seam (`submit`) with a
principal: the ROS node whose live rmw_zenoh entity token (publisher `MP` of our cmd_vel, client
`SC` of our service) hashes to the GID in the attachment. No such token: anonymous, moves nothing.

Size: one class, the binding of one service to one ROS graph; its parts share the output thread,
the graph view (who is live) and the cmd_vel owner. Messages, wire format, topics and diagnostics
already live beside it.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import zenoh

from p3dx_rt.authority import Front, Principal, anonymous
from p3dx_rt.services.ros2 import diag
from p3dx_rt.services.ros2 import wire as W
from p3dx_rt.services.ros2.config import Ros2Config
from p3dx_rt.services.ros2.messages import Builder
from p3dx_rt.services.ros2.topics import Resolved, resolve
from p3dx_rt.services.runtime import api
from p3dx_rt.services.runtime.lanes import BoundedLane

if TYPE_CHECKING:
    from p3dx_rt.config import ServiceConfig
    from p3dx_rt.services.runtime.api import JSON, HostedService
    from p3dx_rt.services.zenoh.bridge import ZenohBridge
    from p3dx_rt.state import RobotState

    class Ros2Host(HostedService, Protocol):
        """What the node reads beyond `HostedService`: the configuration (diagnostics) and the
        status parts it adds its own to (refusals visible in `status`)."""

        config: ServiceConfig
        status_parts: dict[str, Callable[[], JSON]]


log = logging.getLogger("p3dx_rt.ros2")

_OUT_MAX = 500
MAX_CMD_BYTES = 4096
#: beyond these a cmd_vel is not a command but garbage (the P3-DX tops out near 1.2 m/s, 5 rad/s)
ABSURD_V_M_S = 5.0
ABSURD_W_RAD_S = 10.0
MAX_PENDING_QUERIES = 32
#: a service call whose client token has not reached us yet waits this long for it: the token goes
#: through the router, the call may come straight from the peer, so the call can overtake it
TOKEN_GRACE_S = 1.0
#: calls held for a token at once (their own bound, outside `MAX_PENDING_QUERIES`); more run at once
MAX_HELD_CALLS = 8
#: only the calls whose outcome depends on who sent them wait; a stop never waits for anything
HELD_SERVICES = frozenset({"enable_motors", "reset_estop"})
#: services that stop the robot: an arm or reset held from before one of them is refused
STOP_SERVICES = frozenset({"estop", "disable_motors"})
#: senders whose cmd_vel waits for the loop at once (newest sample each); more are dropped, counted
MAX_PENDING_SENDERS = 8
#: zenoh-bridge-ros2dds carries no sender identity: the bridge itself is the one principal
ROS2DDS = Principal(Front.ROS2, "ros2dds-bridge", True, "zenoh-bridge-ros2dds: DDS senders are not visible")


@dataclasses.dataclass(frozen=True, slots=True)
class _Held:
    """A service call held for its client's token, and how many stops had been seen then."""

    r: Resolved
    query: zenoh.Query
    att: bytes | None
    stops_seen: int  # `Ros2Node._stop_mark()` when it arrived


def decode_twist(codec: W.Codec, data: bytes, stamped: bool) -> tuple[float, float]:
    """(v, omega) from Twist / TwistStamped CDR. ValueError for anything undecodable or absurd."""
    if not 4 < len(data) <= MAX_CMD_BYTES:
        raise ValueError(f"cmd_vel payload of {len(data)} bytes")
    type_name = "geometry_msgs/msg/TwistStamped" if stamped else "geometry_msgs/msg/Twist"
    try:
        msg = codec.deserialize(data, type_name)
    except Exception as exc:  # noqa: BLE001 - rosbags raises several kinds on truncated input
        raise ValueError(f"not a {type_name}: {exc}") from None
    tw = msg.twist if stamped else msg
    comps = (tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y, tw.angular.z)
    if not all(math.isfinite(c) for c in comps):
        raise ValueError("non-finite component")
    v, w = float(tw.linear.x), float(tw.angular.z)
    if abs(v) > ABSURD_V_M_S or abs(w) > ABSURD_W_RAD_S:
        raise ValueError(f"absurd cmd_vel v={v:.3g} m/s omega={w:.3g} rad/s")
    return v, w


class Ros2Node:
    """One `RobotService` as ROS 2 node `cfg.node_name` in `cfg.namespace` on `session`."""

    def __init__(
        self,
        service: Ros2Host,
        session: zenoh.Session,
        cfg: Ros2Config,
        *,
        loop: asyncio.AbstractEventLoop | None = None,
        owns_session: bool = False,
        clock: Callable[[], float] = time.monotonic,
        wall_ns: Callable[[], int] = time.time_ns,
        slow_period_s: float = 1.0,
    ) -> None:
        self.service, self.session, self.cfg = service, session, cfg
        self.loop = loop or asyncio.get_running_loop()
        self.owns_session = owns_session
        self.clock, self.wall_ns = clock, wall_ns
        self.slow_period_s = slow_period_s
        self.codec = W.Codec(cfg.distro)
        self.builder = Builder(self.codec, cfg.frame_prefix, cfg.node_name)
        self.rmw = cfg.mapping == "rmw_zenoh"
        self.zid = str(session.info.zid())
        self.node_token, self.resolved = resolve(cfg, self.codec, self.zid)
        self.counters: dict[str, int] = collections.defaultdict(int)
        self.last_refusal = ""
        self.lease: str | None = None
        self.lease_by: Principal | None = None  # the node whose publisher the lease was handed to
        self.lease_gid: bytes | None = None  # ... and that publisher's GID (its token going ends it)
        self.tf_static_latched = False
        self._lock = threading.Lock()
        self._pending: dict[bytes | None, tuple[float, float]] = {}
        self._scheduled = False
        #: live rmw_zenoh entities that may command this node: GID -> (kind, endpoint name, token)
        self.peers: dict[bytes, tuple[str, str, str, str]] = {}
        self._wanted: dict[tuple[str, str], str] = {}  # (kind, mangled fq name) -> endpoint name
        self._queries = 0
        #: service calls waiting for their sender's token: GID -> (grace timer, the held calls)
        self._awaiting: dict[bytes, tuple[asyncio.TimerHandle, list[_Held]]] = {}
        self._held = 0
        self._stops_seen = 0  # estop / disable_motors calls handled (a held arm/reset older than one is refused)
        self._pubs: dict[str, tuple[Any, W.Sequencer]] = {}
        self._entities: list[Any] = []
        self._unlisten: list[Callable[[], None]] = []
        self._out = BoundedLane("p3dx-ros2-out", _OUT_MAX + 1, logger=log)
        self._timer: asyncio.TimerHandle | None = None
        self._sips: collections.deque[float] = collections.deque(maxlen=64)
        self._latest: RobotState | None = None
        self._motors: bool | None = None
        self._closed = self._started = False

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Ros2Node:
        if self._started:
            return self
        self._started = True
        self._out.start()
        s = self.session
        if self.node_token is not None:
            self._entities.append(s.liveliness().declare_token(self.node_token))
        for r in self.resolved:
            kind = r.ep.kind
            if kind == "pub":
                self._pubs[r.ep.name] = (self._declare_pub(r), W.Sequencer(W.gid_of(r.token or r.key), self.wall_ns))
            elif kind == "sub":
                stamped = r.ep.type_name.endswith("TwistStamped")
                cb = self._z_cmd_vel_auto if not self.rmw else (self._z_cmd_vel_stamped if stamped else self._z_cmd_vel)
                self._entities.append(s.declare_subscriber(r.key, cb))
            else:
                self._entities.append(s.declare_queryable(r.key, self._z_query_cb(r), complete=True))
            if r.token is not None:
                self._entities.append(s.liveliness().declare_token(r.token))
        if self.rmw:
            for r in self.resolved:
                if r.ep.kind == "sub":
                    self._wanted["MP", W.mangle(r.fq_name)] = r.ep.name
                elif r.ep.kind not in ("pub", "sub"):
                    self._wanted["SC", W.mangle(r.fq_name)] = r.ep.name
            self._entities.append(
                s.liveliness().declare_subscriber(
                    f"{W.ADMIN_SPACE}/{self.cfg.domain_id}/**", self._z_on_graph, history=True
                )
            )
        self.service.status_parts["ros2"] = self._status_part  # refusals visible in `status` as well as /diagnostics
        for unsub in (
            self.service.add_record_listener("odom", self._on_odom),
            self.service.subscribe_state(self._on_state),
        ):
            if callable(unsub):
                self._unlisten.append(unsub)
        t_ns = self.wall_ns()
        self._out.submit(lambda: self._put("tf_static", self.builder.tf_static(t_ns)), droppable=False)
        self._timer = self.loop.call_later(self.slow_period_s, self._slow_tick)
        log.info(
            "ROS 2 node %s%s up (%s, %s, domain %d)",
            self.cfg.namespace or "/",
            self.cfg.node_name,
            self.cfg.mapping,
            self.cfg.distro,
            self.cfg.domain_id,
        )
        return self

    def _declare_pub(self, r: Resolved) -> Any:
        s = self.session
        if r.ep.qos.durability == 1:
            try:
                import zenoh.ext as ze

                pub = ze.declare_advanced_publisher(
                    s, r.key, cache=ze.CacheConfig(max_samples=r.ep.qos.depth), publisher_detection=True
                )
                self.tf_static_latched = True
                return pub
            except Exception as exc:  # noqa: BLE001 - ZError without timestamping
                log.warning(
                    "%s: no transient-local publisher (%s); set timestamping/enabled=true in the "
                    "Zenoh config. Re-publishing it every %.0f s instead",
                    r.fq_name,
                    exc,
                    self.slow_period_s,
                )
        drop = r.ep.qos.reliability == 2 or r.ep.name in ("tf", "odom", "joint_states", "sonar")
        return s.declare_publisher(
            r.key, congestion_control=zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK
        )

    def close(self) -> None:
        """Undeclare (tokens first), stop the output thread, close an owned session. Blocking."""
        if self._closed:
            return
        self._closed = True
        if self._timer is not None:
            self._timer.cancel()
        with self._lock:
            held, self._awaiting, self._held = list(self._awaiting.values()), {}, 0
        for timer, calls in held:
            timer.cancel()
            for h in calls:
                h.query.drop()
        for unsub in self._unlisten:
            try:
                unsub()
            except Exception:  # noqa: BLE001
                pass
        if self._started:
            self._out.stop()
        for ent in [*reversed(self._entities), *(p for p, _ in self._pubs.values())]:
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self._entities.clear()
        self._pubs.clear()
        if self.owns_session:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001
                pass

    async def aclose(self) -> None:
        await asyncio.to_thread(self.close)

    # ------------------------------------------------------------------ output thread
    def _put(self, name: str, payload: bytes) -> None:
        entry = self._pubs.get(name)
        if entry is None or self._closed:
            return
        pub, seq = entry
        if self.rmw:
            pub.put(payload, attachment=seq.attachment())
        else:
            pub.put(payload)
        self._count("published")

    # ------------------------------------------------------------------ loop: listeners
    def _on_odom(self, st: RobotState) -> None:
        now = self.clock()
        age = now - st.t if math.isfinite(st.t) else 0.0
        t_ns = self.wall_ns() - int(max(0.0, min(age, 10.0)) * 1e9)
        self._sips.append(now)
        self._latest = st
        motors = st.motors_enabled
        changed = motors != self._motors
        self._motors = motors
        b = self.builder

        def job() -> None:
            for name, payload in b.per_sip(st, t_ns).items():
                self._put(name, payload)
            if changed:
                self._put("motors_state", b.motors(motors))

        self._out.submit(job)

    def _on_state(self, sc: api.StateChange) -> None:
        if sc.new.value != "RUNNING":
            self.lease, self.lease_by, self.lease_gid = None, None, None

    # ------------------------------------------------------------------ the ROS graph: who is live
    def _z_on_graph(self, sample: zenoh.Sample) -> None:
        """Zenoh thread: an rmw_zenoh entity token came or went. Only publishers of our cmd_vel and
        clients of our services matter; their GID (XXH3 of the token) is what attachments carry."""
        key = str(sample.key_expr)
        parts = key.split("/")
        if len(parts) < 13:
            return
        name = self._wanted.get((parts[5], parts[9]))
        if name is None:
            return
        gid = W.gid_of(key)
        if sample.kind == zenoh.SampleKind.PUT:
            with self._lock:
                if len(self.peers) < 4096:
                    # the principal is the node (session zid / node id): its estop and reset_estop
                    # clients are two entities of one operator
                    self.peers[gid] = (parts[5], name, f"{parts[2]}/{parts[3]}", f"node {parts[8][:64]}")
                waiting = gid in self._awaiting
            if waiting:
                with contextlib.suppress(RuntimeError):
                    self.loop.call_soon_threadsafe(self._release_awaiting, gid)
            return
        with self._lock:
            self.peers.pop(gid, None)
        with contextlib.suppress(RuntimeError):  # the loop is closing
            self.loop.call_soon_threadsafe(self._peer_gone, gid, key)

    def _principal(self, att: bytes | None, kind: str, name: str) -> Principal:
        """The sender of a cmd_vel sample or a service call, from the GID in its attachment."""
        if not self.rmw:
            return ROS2DDS
        a = W.Attachment.decode(att)
        if a is None:
            return anonymous(Front.ROS2, detail="no rmw_zenoh attachment")
        with self._lock:
            peer = self.peers.get(a.gid)
        if peer is None or peer[0] != kind or peer[1] != name:
            return anonymous(Front.ROS2, claimed=a.gid.hex(), detail=f"no live {kind} token for {name}")
        return Principal(Front.ROS2, peer[2], True, peer[3])

    def _peer_gone(self, gid: bytes, key: str) -> None:
        """Loop: the cmd_vel owner's publisher left the graph: stop (latched, as for a Zenoh owner)."""
        by = self.lease_by
        if by is None or gid != self.lease_gid:
            return
        self._count("cmd_vel_owner_lost")
        self.service.submit(api.OwnerLost(by, self.lease))
        self.lease, self.lease_by, self.lease_gid = None, None, None

    def _slow_tick(self) -> None:
        """1 Hz on the loop: snapshot what diagnostics need; the output thread does the rest."""
        if self._closed:
            return
        self._timer = self.loop.call_later(self.slow_period_s, self._slow_tick)
        try:
            st = self.service.status()
        except Exception as exc:  # noqa: BLE001
            st = {"state": "UNKNOWN", "error": repr(exc)}
        snap = diag.Snapshot.take(
            st, self._latest, self.clock(), list(self._sips), self._counters(), self.last_refusal, self.service.config
        )
        t_ns = self.wall_ns()
        b, latched = self.builder, self.tf_static_latched

        def job() -> None:
            self._put("battery_state", b.battery(snap.battery_v, t_ns))
            self._put("motors_state", b.motors(bool(snap.motors_enabled)))
            self._put("diagnostics", b.diagnostics(diag.statuses(snap), t_ns))
            if not latched:
                self._put("tf_static", b.tf_static(t_ns))

        self._out.submit(job)

    def _status_part(self) -> JSON:
        by = self.lease_by
        with self._lock:
            peers = sum(1 for k, *_ in self.peers.values() if k == "MP")
        return {
            "counters": self._counters(),
            "last_refusal": self.last_refusal,
            "cmd_vel_owner": None if by is None else by.as_dict(),
            "live_cmd_vel_publishers": peers,
        }

    def _counters(self) -> dict[str, int]:
        with self._lock:
            c = dict(self.counters)
        c["publish_errors"] = self._out.errors
        c["dropped_outbound"] = self._out.dropped
        return c

    # ------------------------------------------------------------------ Zenoh threads: cmd_vel
    def _z_cmd_vel(self, sample: zenoh.Sample) -> None:
        self._cmd_vel_sample(sample, stamped=False)

    def _z_cmd_vel_stamped(self, sample: zenoh.Sample) -> None:
        self._cmd_vel_sample(sample, stamped=True)

    def _z_cmd_vel_auto(self, sample: zenoh.Sample) -> None:
        # zenoh-bridge-ros2dds carries whichever type the DDS side uses: a Twist is always 52 bytes
        self._cmd_vel_sample(sample, stamped=len(sample.payload) != 52)

    def _cmd_vel_sample(self, sample: zenoh.Sample, stamped: bool) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            v, w = decode_twist(self.codec, sample.payload.to_bytes(), stamped)
        except ValueError as exc:
            with self._lock:
                self.counters["cmd_vel_invalid"] += 1
                self.last_refusal = str(exc)[:200]
            return
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        a = W.Attachment.decode(att) if self.rmw else None
        sender = a.gid if a is not None else None
        with self._lock:
            self.counters["cmd_vel_received"] += 1
            if sender not in self._pending and len(self._pending) >= MAX_PENDING_SENDERS:
                self.counters["cmd_vel_dropped_senders"] += 1
                return
            if sender in self._pending:
                self.counters["cmd_vel_coalesced"] += 1
            self._pending[sender] = (v, w)  # coalesced per sender: a flooder cannot hide the owner's samples
            if self._scheduled:
                return
            self._scheduled = True
        try:
            self.loop.call_soon_threadsafe(self._apply_cmd_vel)
        except RuntimeError:  # loop closed: shutting down
            pass

    # ------------------------------------------------------------------ loop: cmd_vel
    def _apply_cmd_vel(self) -> None:
        with self._lock:
            pending, self._pending, self._scheduled = self._pending, {}, False
        if self._closed:
            return
        for sender, (v, w) in pending.items():
            att = None if sender is None else W.Attachment(0, 0, sender).encode()
            self._one_cmd_vel(self._principal(att, "MP", "cmd_vel"), v, w, sender)

    def _one_cmd_vel(self, p: Principal, v: float, w: float, gid: bytes | None = None) -> None:
        """One sender's newest setpoint through the seam. A put no live publisher token backs
        moves nothing; the first live publisher after arming owns the stream until it is gone or
        silent past the timeout; a second one is refused (counted)."""
        svc = self.service
        state = str(svc.state.value)
        if p.anonymous:
            self._refuse("cmd_vel_no_token", f"cmd_vel from {p.describe()} ({p.detail}): moves nothing")
            return
        mine = self.lease_by is not None and self.lease_by.key == p.key and gid == self.lease_gid
        zero = v == 0.0 and w == 0.0
        if zero and not (state == "RUNNING" and mine):
            self._count("cmd_vel_idle_zero")  # nav2 streams zeros while idle: not a reason to take the robot
            return
        if state == "IDLE" and self.cfg.auto_enable:
            rep = svc.submit(api.Arm(p))
            if rep.ok:
                self._count("auto_enabled")
                state = "READY"
        rep = svc.submit(
            api.Teleop(
                p,
                v,
                w,
                lease=self.lease if mine else None,
                source="ros2",
                latch_on_timeout=False,
                timeout_s=self.cfg.cmd_vel_timeout_s,
            )
        )
        if not rep.ok:
            if rep.rule == "not_owner":
                key = "cmd_vel_refused_second_publisher"
            else:
                key = "cmd_vel_refused_busy" if state in ("READY", "RUNNING") else "cmd_vel_refused_unarmed"
            self._refuse(key, rep.reason)
            return
        if rep.lease:
            self.lease, self.lease_by, self.lease_gid = rep.lease, p, gid
        self._count("cmd_vel_accepted")

    def _refuse(self, counter: str, reason: str) -> None:
        with self._lock:
            self.counters[counter] += 1
            self.last_refusal = reason[:200]

    def _count(self, key: str) -> None:
        with self._lock:
            self.counters[key] += 1

    # ------------------------------------------------------------------ services
    def _z_query_cb(self, r: Resolved) -> Callable[[zenoh.Query], None]:
        def cb(query: zenoh.Query) -> None:
            att = query.attachment.to_bytes() if query.attachment is not None else None
            with self._lock:
                if self._queries >= MAX_PENDING_QUERIES:
                    self.counters["service_calls_dropped"] += 1
                    query.drop()
                    return
                self._queries += 1
            try:
                self.loop.call_soon_threadsafe(self._handle_service, r, query, att)
            except RuntimeError:
                query.drop()

        return cb

    def _await_token(self, r: Resolved, query: zenoh.Query, att: bytes | None) -> bool:
        """Loop: hold an arm or reset from a sender whose attachment names a GID we have no token
        for yet, until the token comes or `TOKEN_GRACE_S` passes (then it is decided as what it is:
        anonymous). Stops are never held. Held calls have their own bound (`MAX_HELD_CALLS`): past
        it a call is decided at once, so a flood of tokenless calls cannot take the query slots."""
        if not self.rmw or self._closed or r.ep.name not in HELD_SERVICES:
            return False
        a = W.Attachment.decode(att)
        if a is None:
            return False
        with self._lock:
            if a.gid in self.peers or self._held >= MAX_HELD_CALLS:
                return False
            self._held += 1
            self._queries -= 1  # a held call leaves the shared slots to others
            entry = self._awaiting.get(a.gid)
            if entry is None:
                entry = self._awaiting[a.gid] = (self.loop.call_later(TOKEN_GRACE_S, self._release_awaiting, a.gid), [])
            entry[1].append(_Held(r, query, att, self._stop_mark()))
        self._count("service_calls_awaiting_token")
        return True

    def _stop_mark(self) -> int:
        """Grows with every stop from any front-end (e-stops, latched stops) and every ROS 2 stop
        call: a held arm or reset is decided only if it has not grown while the call waited."""
        c = self.service.safety.counters
        return self._stops_seen + c.estops + c.latched_stops

    def _release_awaiting(self, gid: bytes) -> None:
        """Loop: the token came, or the grace is over: decide the held calls, in their order."""
        with self._lock:
            entry = self._awaiting.pop(gid, None)
            if entry is None:
                return
            timer, calls = entry
            self._held -= len(calls)
            self._queries += len(calls)  # `_handle_service` gives each slot back
        timer.cancel()
        for h in calls:
            self._handle_service(h.r, h.query, h.att, held_since=h.stops_seen)

    def _handle_service(
        self, r: Resolved, query: zenoh.Query, att: bytes | None, held_since: int | None = None
    ) -> None:
        if held_since is None and self._await_token(r, query, att):
            return
        with self._lock:
            self._queries -= 1
        if self._closed:
            query.drop()
            return
        name, svc = r.ep.name, self.service
        p = self._principal(att, "SC", name)
        req: api.Request | None = None
        superseded = held_since is not None and held_since != self._stop_mark()
        if name in STOP_SERVICES:
            self._stops_seen += 1
        if name == "enable_motors":
            req = api.Arm(p)
        elif name == "disable_motors":
            req = api.Disarm(p)
        elif name == "estop":
            req = api.Estop(p, "ros2 estop service")
        elif name == "reset_estop":
            req = api.Reset(p)
        ok, message = True, ""
        if superseded:  # a stop came while this arm/reset waited for its token: it must not undo it
            ok, message = False, f"{name} refused: a stop came while it waited for its client's token"
            self._count("service_calls_refused")
            with self._lock:
                self.last_refusal = message[:200]
        elif req is not None:
            rep = svc.submit(req)
            ok = rep.ok
            if not rep.ok:
                message = rep.reason[:500]
                self._count("service_calls_refused")
                with self._lock:
                    self.last_refusal = f"{name}: {message}"[:200]
            elif name == "estop":
                message = "e-stop engaged"
            elif name == "reset_estop":
                message = "e-stop reset; motors disabled (call enable_motors)"
        self._count(f"service_{name}")
        resp_type = r.ep.type_name + "_Response"
        req_att = W.Attachment.decode(att)
        wall = self.wall_ns()

        def reply() -> None:
            try:
                c = self.codec
                if resp_type.endswith("Trigger_Response"):
                    body = c.msg(resp_type, success=ok, message=message)
                else:
                    body = c.msg(resp_type, structure_needs_at_least_one_member=0)
                payload = c.serialize(body, resp_type)
                if self.rmw:
                    seq = req_att.sequence_number if req_att else 0
                    gid = req_att.gid if req_att else W.gid_of(r.token or r.key)
                    query.reply(r.key, payload, attachment=W.Attachment(seq, wall, gid).encode())
                else:
                    query.reply(r.key, payload)
            finally:
                query.drop()

        self._out.submit(reply, droppable=False)


async def attach(
    service: Ros2Host, config: ServiceConfig, bridge: ZenohBridge | None = None, *, wait_s: float = 0.05
) -> Ros2Node | _Pending:
    """The hook `p3dx-rt run --ros2` calls. Shares the Zenoh bridge's session (opened in the
    background); without a bridge it opens its own session the same way the bridge would."""
    return _Pending(service, config, bridge, wait_s)


class _Pending:
    """Handle returned at once: the node starts as soon as a session is there."""

    def __init__(self, service: Ros2Host, config: ServiceConfig, bridge: ZenohBridge | None, wait_s: float) -> None:
        self.node: Ros2Node | None = None
        self._task = asyncio.ensure_future(self._run(service, config, bridge, wait_s))

    async def _run(self, service: Ros2Host, config: ServiceConfig, bridge: ZenohBridge | None, wait_s: float) -> None:
        if bridge is not None:
            while (shared := bridge.session) is None:
                await asyncio.sleep(wait_s)
            session, owns = shared, False
        else:
            from p3dx_rt.services.zenoh import config as zc

            zcfg = zc.session_plan(config).config  # the session the bridge would have opened
            session, owns = await asyncio.to_thread(zenoh.open, zcfg), True
        node = Ros2Node(service, session, config.ros2, owns_session=owns)
        self.node = node.start()  # on the loop, like the bridge: declarations do not wait for the network

    async def aclose(self) -> None:
        self._task.cancel()
        if self.node is not None:
            await self.node.aclose()
