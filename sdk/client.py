"""The async SDK: `connect(...)` gives a `Robot`; `Robot.start(spec)` a `Run`; `Robot.teleop()` a `Teleop`.

Parts: this module (the connection, commands, liveness), `motion` (`Run`, `Teleop`), `streams`
(`Subscription`), `models` (outcomes and the sentences of stops), `errors`, `sync` (`connect_sync`).

Built on `p3dx_rt.services.remote.client` (keys, queries, the lease, the owner token): the SDK adds the
asyncio side, typed messages and exceptions. Zenoh callbacks run on Zenoh threads; each sample is
parsed there, once, into its schema model (`p3dx_rt.schemas`: `Telemetry`, `Odom`, `StateChange`,
`Event`; a sample that is not one is counted in `Robot.invalid` and used for nothing), and the
model is handed to the loop with `call_soon_threadsafe`, at most 64 per key in flight
(a blocked loop: newer samples are dropped on the Zenoh thread, `Robot.dropped_on_handoff`). Every
subscriber queue is bounded (`queue_size`, default 256): when a consumer falls behind, the *oldest*
sample is dropped and `Subscription.dropped` counts it. Blocking Zenoh queries run in the loop's default executor.

Leaving `connect`'s block (normally or by an exception), cancelling the task, or the process dying
stops whatever this client started: the first two release the lease (a stop on the wire at once),
the last by the dead-man (the owner token vanishes with the session; the lease expires).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import os
import re
import socket
import threading
import time
from collections.abc import AsyncIterator, Callable, Mapping, Sequence
from typing import Any

import zenoh
from pydantic import BaseModel, ValidationError

from p3dx_rt import schemas as S
from p3dx_rt.sdk.errors import RobotLost, RobotRefused
from p3dx_rt.sdk.models import Outcome, classify_stop
from p3dx_rt.sdk.motion import Run, Teleop, _Motion
from p3dx_rt.sdk.streams import Subscription
from p3dx_rt.services.remote.client import RemoteRobot, Reply, open_session

__all__ = ["connect", "Robot", "Run", "Teleop", "Subscription", "default_owner", "STALE_S"]


#: no telemetry and no answer for this long = the service is gone
STALE_S = 1.5
#: samples of one key on their way from a Zenoh thread to the loop (see `Robot._from_zenoh`)
_HANDOFF = 64
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def default_owner() -> str:
    """host-pid, cleaned to the owner-id alphabet."""
    raw = f"{socket.gethostname()}-{os.getpid()}"
    clean = re.sub(r"[^A-Za-z0-9_.-]", "-", raw).lstrip("-_.") or "client"
    return clean[:64]


class Robot:
    """One robot service seen from this client (from `connect`; not thread-safe: use it on its loop)."""

    def __init__(self, remote: RemoteRobot, *, stale_s: float = STALE_S) -> None:
        self.remote = remote
        self.robot_id = remote.robot
        self.owner = remote.owner
        self.stale_s = stale_s
        self.lost: str | None = None
        self.state: str | None = None
        #: the newest telemetry sample, as parsed (None before the first)
        self.latest_telemetry: S.Telemetry | None = None
        self.last_events: collections.deque[S.Event] = collections.deque(maxlen=20)
        self._alive: bool | None = None
        self._found = False  # anything heard from the service yet (staleness counts only after)
        self._seen = time.monotonic()
        self._loop = asyncio.get_running_loop()
        self._subs: dict[str, list[Subscription[Any]]] = {k: [] for k in ("telemetry", "odom", "state", "events")}
        self._motion: _Motion | None = None
        self._zenoh: list[Any] = []
        self._tasks: set[asyncio.Task[Any]] = set()
        self._lost_event = asyncio.Event()
        self.invalid = 0
        # samples handed to the loop but not yet dispatched, per key: at most _HANDOFF each; beyond
        # that (a blocked loop) new samples are dropped on the Zenoh thread and counted here
        self._pending = dict.fromkeys(self._subs, 0)
        self._pending_lock = threading.Lock()
        self.dropped_on_handoff = 0

    # ------------------------------------------------------------------ plumbing
    def _spawn(self, coro: Any) -> None:
        t = self._loop.create_task(coro)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)

    async def _call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """A blocking RemoteRobot call off the loop; Zenoh errors of a closing session are `RobotLost`."""
        if self.lost is not None:
            raise RobotLost(self.lost)
        try:
            out = await self._loop.run_in_executor(None, fn, *args)
        except zenoh.ZError as exc:
            raise RobotLost(f"Zenoh session failed: {exc}") from exc
        if out is not None:
            self._seen, self._found = time.monotonic(), True
        return out

    async def _until(self, ev: asyncio.Event) -> None:
        """Wait for `ev`, raising `RobotLost` if the service goes first."""
        if ev.is_set():
            return
        w1 = self._loop.create_task(ev.wait())
        w2 = self._loop.create_task(self._lost_event.wait())
        try:
            await asyncio.wait({w1, w2}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            w1.cancel()
            w2.cancel()
        if not ev.is_set() and self.lost is not None:
            raise RobotLost(self.lost)

    def _no_answer(self) -> str:
        return f"no answer from robot {self.robot_id!r} on {self.remote.prefix}/ (is the service up, same robot id?)"

    def _from_zenoh(self, kind: str) -> Callable[[zenoh.Sample], None]:
        model = self._MODELS[kind]

        def cb(sample: zenoh.Sample) -> None:  # Zenoh thread: parse here, hand over, never block
            with self._pending_lock:
                if self._pending[kind] >= _HANDOFF:
                    self.dropped_on_handoff += 1
                    return
                self._pending[kind] += 1
            msg: BaseModel | None
            try:
                msg = S.parse_payload(model, sample.payload.to_bytes())
            except S.PayloadError:
                msg = None
            try:
                self._loop.call_soon_threadsafe(self._dispatch, kind, msg)
            except RuntimeError:  # the loop closed under a late sample
                with self._pending_lock:
                    self._pending[kind] -= 1

        return cb

    def _on_alive(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._set_alive, alive)

    def _set_alive(self, alive: bool) -> None:
        self._alive = alive
        if alive:
            self._found, self._seen = True, time.monotonic()
        elif self._found:
            self._mark_lost(
                f"robot service {self.robot_id!r} is gone (its liveliness token {self.remote.keys.alive} vanished)"
            )

    def _mark_lost(self, why: str) -> None:
        if self.lost is not None:
            return
        self.lost = why
        self._lost_event.set()
        for subs in self._subs.values():
            for s in subs:
                s._poke()

    _MODELS: dict[str, type[BaseModel]] = {
        "telemetry": S.Telemetry,
        "odom": S.Odom,
        "state": S.StateChange,
        "events": S.Event,
    }

    def _dispatch(self, kind: str, msg: BaseModel | None) -> None:
        """Loop: one parsed sample (None: it was not a valid one; counted, nothing else)."""
        with self._pending_lock:
            self._pending[kind] -= 1
        if msg is None:
            self.invalid += 1
            return
        self._seen, self._found = time.monotonic(), True
        m = self._motion
        if isinstance(msg, S.Telemetry):
            self.latest_telemetry = msg
            self.state = msg.state
            if m is not None:
                m._on_telemetry(msg)
        elif isinstance(msg, S.StateChange):
            self.state = msg.state
            if m is not None and msg.previous == "RUNNING" and msg.state != "RUNNING":
                reason = msg.reason or ""
                m._finish(classify_stop(reason, msg.state, we_stopped=m.we_stopped), reason)
        elif isinstance(msg, S.Event):
            self.last_events.append(msg)
        for s in tuple(self._subs.get(kind, ())):
            s._push(msg)

    async def _watchdog(self) -> None:
        """Liveness: the token, and telemetry/answers no older than `stale_s`; and a motion whose end
        message was lost is ended from the telemetry's state."""
        while self.lost is None:
            await asyncio.sleep(0.1)
            now = time.monotonic()
            if self._found and now - self._seen > self.stale_s:
                self._mark_lost(
                    f"no telemetry or answer from robot {self.robot_id!r} for {now - self._seen:.1f} s "
                    "(service, its host or the Zenoh router is gone)"
                )
            m = self._motion
            if m is not None and self.state not in (None, "RUNNING") and now - m.started_at > 0.5:
                last = self.last_events[-1] if self.last_events else None
                reason = (last.message if last is not None else "") or f"robot now {self.state}"
                m._finish(classify_stop(reason, self.state, we_stopped=m.we_stopped), reason)

    async def _open(self, require_service: bool = True, streams: bool = True) -> None:
        r, sess = self.remote, self.remote.session
        if self.robot_id == "*" or not streams:  # commands only (or every robot): no liveness, no token
            if require_service and (await self._call(r.status)) is None:
                raise RobotLost(self._no_answer())
            return
        self._zenoh.append(sess.liveliness().declare_subscriber(r.keys.alive, self._on_alive, history=True))
        for kind in ("telemetry", "odom", "state", "events"):
            self._zenoh.append(sess.declare_subscriber(r.keys.of(kind), self._from_zenoh(kind)))
        r.declare_token()
        if require_service:
            st = await self._call(r.status)
            if st is None:
                raise RobotLost(self._no_answer())
            self.state = st.get("state")
        self._spawn(self._watchdog())

    async def _close(self) -> None:
        m = self._motion
        if m is not None and not m.done:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(m._release(), self.remote.timeout)
            m._finish(Outcome.STOPPED, "released by its owner")
        for t in tuple(self._tasks):
            t.cancel()
        for ent in self._zenoh:
            with contextlib.suppress(Exception):
                ent.undeclare()
        self._zenoh.clear()
        await self._loop.run_in_executor(None, self.remote.close)

    # ------------------------------------------------------------------ commands
    async def status_dict(self) -> dict[str, Any]:
        """The service's status as the JSON it sent (every section, also ones this SDK does not know)."""
        st = await self._call(self.remote.status)
        if st is None:
            raise RobotLost(self._no_answer())
        self.state = st.get("state", self.state)
        return dict(st)

    async def status(self) -> S.Status:
        """The service's status, typed (`state`, `service`, `loop`, `owners`, `robot`, ...)."""
        st = await self.status_dict()
        try:
            return S.Status.model_validate(st)
        except ValidationError:  # a newer service with sections this build does not know
            return S.Status.model_construct(**st)

    async def _simple(self, name: str) -> S.CommandResult:
        reply: Reply | None = await self._call(self.remote.simple, name)
        if reply is None:
            raise RobotLost(self._no_answer())
        if not reply.ok:
            raise RobotRefused(name.replace("_", "-"), reply.reason, reply.owner, reply.code)
        return S.CommandResult.model_validate(reply.body)

    async def arm(self) -> S.CommandResult:
        """Motors on (IDLE -> READY); also the explicit re-arm after a latched stop."""
        return await self._simple("arm")

    async def disarm(self) -> S.CommandResult:
        return await self._simple("disarm")

    async def stop(self) -> S.CommandResult:
        """Stop the robot (anyone's motion; latched until re-armed)."""
        m = self._motion
        if m is not None:
            m.we_stopped = True
        return await self._simple("stop")

    async def reset(self) -> S.CommandResult:
        """Clear an e-stop or a cleared fault at rest (-> IDLE)."""
        return await self._simple("reset")

    async def odometry_reset(self) -> S.CommandResult:
        return await self._simple("odometry_reset")

    async def estop(self, source: str | None = None, *, confirm: bool = True) -> str | None:
        """E-stop (a put: lowest latency, never dropped). With `confirm`, wait until the status says
        ESTOP and return that state; raises `RobotLost` if it never does within the timeout."""
        await self._call(self.remote.estop, source or f"sdk {self.owner}")
        if not confirm:
            return None
        t_end = time.monotonic() + self.remote.timeout
        while time.monotonic() < t_end:
            if self.state == "ESTOP":
                return "ESTOP"
            st = await self._call(self.remote.status)
            if st is not None and st.get("state") == "ESTOP":
                self.state = "ESTOP"
                return "ESTOP"
            await asyncio.sleep(0.05)
        raise RobotLost(f"e-stop sent to {self.robot_id!r} but not confirmed (no status answer in ESTOP)")

    def _heartbeat_s(self, st: Mapping[str, Any] | None, wanted: float | None = None) -> float:
        wanted = 0.2 if wanted is None else wanted
        try:
            lease = float(st["service"]["config"]["timeouts"]["lease_s"])  # type: ignore[index]
        except (KeyError, TypeError, ValueError):
            return wanted
        return max(0.02, min(wanted, lease / 4.0))

    async def _ready(self, arm: bool) -> dict[str, Any]:
        if self._motion is not None and not self._motion.done:
            raise RobotRefused("start", "this client already runs a motion; cancel it first", self.owner, "busy")
        st = await self.status_dict()
        t_end = time.monotonic() + 5.0
        while st.get("state") == "STOPPING" and time.monotonic() < t_end:
            await asyncio.sleep(0.1)
            st = await self.status_dict()
        if arm and st.get("state") != "RUNNING":
            await self.arm()
        return st

    async def start(
        self, spec: Any, duration: float | None = None, *, arm: bool = True, heartbeat_s: float | None = None
    ) -> Run:
        """Start a trajectory (`Circle`, `Line`, `Figure8`, `Waypoints`, or its dict) as its owner.

        Arms first unless `arm=False`. `duration` stops it after that many seconds (outcome
        `finished`). Raises `RobotRefused` with the service's reason (nothing moved)."""
        if duration is not None and not (0 < duration < 1e7):
            raise ValueError(f"duration {duration!r}: a positive number of seconds")
        from p3dx_rt.trajectories import parse_trajectory

        parsed = spec if isinstance(spec, BaseModel) else parse_trajectory(spec)  # a bad spec: ValueError, unsent
        body = parsed.model_dump(mode="json")
        st = await self._ready(arm)
        reply: Reply | None = await self._call(self.remote.start_trajectory, body)
        if reply is None:
            raise RobotLost(self._no_answer())
        if not reply.ok:
            raise RobotRefused("start", reply.reason, reply.owner, reply.code)
        run = Run(self, reply, self._heartbeat_s(st, heartbeat_s), duration)
        self.state = "RUNNING"
        self._motion = run
        run._start_heartbeat()
        return run

    def teleop(self, *, arm: bool = True) -> _TeleopCM:
        """`async with robot.teleop() as t: await t.send(v, w)`; the dead-man applies between sends."""
        return _TeleopCM(self, arm)

    # ------------------------------------------------------------------ streams
    def telemetry(self, queue_size: int = 256) -> Subscription[S.Telemetry]:
        return Subscription(self, "telemetry", S.Telemetry, queue_size)

    def odometry(self, queue_size: int = 256) -> Subscription[S.Odom]:
        return Subscription(self, "odom", S.Odom, queue_size)

    def events(self, queue_size: int = 256) -> Subscription[S.Event]:
        return Subscription(self, "events", S.Event, queue_size)

    def states(self, queue_size: int = 64) -> Subscription[S.StateChange]:
        return Subscription(self, "state", S.StateChange, queue_size)


class _TeleopCM:
    def __init__(self, robot: Robot, arm: bool) -> None:
        self.robot, self.arm = robot, arm
        self.t: Teleop | None = None

    async def __aenter__(self) -> Teleop:
        st = await self.robot._ready(self.arm)
        self.t = Teleop(self.robot, self.robot._heartbeat_s(st))
        return self.t

    async def __aexit__(self, *exc: object) -> None:
        if self.t is not None:
            await self.t.__aexit__(*exc)


@contextlib.asynccontextmanager
async def connect(
    robot: str = "p3dx",
    connect: str | Sequence[str] | None = None,
    owner: str | None = None,
    *,
    zenoh_config: str | os.PathLike[str] | None = None,
    timeout: float = 3.0,
    stale_s: float = STALE_S,
    require_service: bool = True,
    streams: bool = True,
) -> AsyncIterator[Robot]:
    """`async with connect(robot="r1", connect="tcp/127.0.0.1:7447") as r:` a `Robot`.

    `connect`: endpoint(s) (tcp/HOST:PORT; default tcp/127.0.0.1:7447, or the `zenoh_config` file's).
    Raises `RobotLost` when no session opens or the service does not answer (with `require_service`;
    without it the robot may come later, and `robot="*"` watches every robot), `ValueError` for a bad
    robot id, owner or config file. `streams=False`: commands and queries only (no subscriptions,
    no owner token, no liveness watch), for one-shot tools."""
    from p3dx_rt.services.zenoh.config import ZenohConfigError

    if not _ID.fullmatch(robot) and not (robot == "*" and not require_service):
        raise ValueError(f"robot id {robot!r}: letters, digits, _ . - only (max 64)")
    owner = owner or default_owner()
    if not _ID.fullmatch(owner):
        raise ValueError(f"owner {owner!r}: letters, digits, _ . - only (max 64)")
    if not (0.05 <= timeout <= 60):
        raise ValueError(f"timeout {timeout!r}: 0.05..60 s")
    eps = [connect] if isinstance(connect, str) else (list(connect) if connect else None)
    loop = asyncio.get_running_loop()
    try:
        session = await loop.run_in_executor(
            None, open_session, None if zenoh_config is None else os.fspath(zenoh_config), eps
        )
    except ZenohConfigError as exc:
        raise ValueError(str(exc)) from exc
    except zenoh.ZError as exc:
        raise RobotLost(f"cannot open a Zenoh session: {str(exc).split(' at /')[0]}") from exc
    remote = RemoteRobot(session, robot, owner=owner, timeout=timeout, owns_session=True)
    r = Robot(remote, stale_s=stale_s)
    try:
        await r._open(require_service, streams)
    except BaseException:
        await r._close()
        raise
    try:
        yield r
    finally:
        await asyncio.shield(r._close())
