"""The contract table's rig and front-end adapters: each front-end drives a real service on an
in-process fake robot the way its real clients do (separate Zenoh sessions on 127.0.0.1), and every
row asserts on what reached the robot's link (the fake robot's received ARCOS commands).

Front-ends are a registry (`FRONTS`): a new one (replay, calibrate) subclasses `Front`, implements
the actions its clients can take, lists the rules it answers to in `rules`, and registers itself.
Actions take `who`: "A" and "B" are two live principals (each with its own session and identity),
"anon" a sender without a live identity.
"""

from __future__ import annotations

import asyncio
import json
import secrets
import threading
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Any, ClassVar

import zenoh

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.config import load_config
from p3dx_rt.drivers import fake as fr
from p3dx_rt.safety import ServiceState
from p3dx_rt.services.remote.client import RemoteRobot
from p3dx_rt.services.remote.fleet import fleet_estop
from p3dx_rt.services.ros2 import wire as W
from p3dx_rt.services.ros2.node import Ros2Node
from p3dx_rt.services.runtime.robot_service import RobotService
from p3dx_rt.services.runtime.sdnotify import SdNotifier
from p3dx_rt.services.zenoh import config as zc
from p3dx_rt.services.zenoh.bridge import ZenohBridge, attach_zenoh

from . import free_port, wait_for

__all__ = ["Rig", "rig", "Front", "FRONTS", "register", "Wire"]

S = ServiceState


# ---------------------------------------------------------------------- the wire
class Wire:
    """What the fake robot received: the only thing the contract rows assert on."""

    def __init__(self, robot: fr.FakeRobot) -> None:
        self.robot = robot

    def now(self) -> float:
        return self.robot.clock()

    def _cmds(self, since: float) -> list[Any]:
        return [c for t, c in list(self.robot.received_commands) if t >= since]

    def motion(self, since: float) -> list[int]:
        """Non-zero velocity commands (mm/s or deg/s) written since `since`."""
        return [c.int_arg for c in self._cmds(since) if c.cmd in (Cmd.VEL, Cmd.RVEL, Cmd.VEL2) and c.int_arg]

    def enables(self, since: float) -> int:
        """ENABLE 1 (motors on) commands since `since`: an arm that went through."""
        return sum(1 for c in self._cmds(since) if c.cmd == Cmd.ENABLE and c.int_arg == 1)

    def disables(self, since: float) -> int:
        """ENABLE 0 (motors off) commands since `since`: what a reset that went through writes."""
        return sum(1 for c in self._cmds(since) if c.cmd == Cmd.ENABLE and c.int_arg == 0)

    def estops(self, since: float) -> int:
        return sum(1 for c in self._cmds(since) if c.cmd == Cmd.E_STOP)

    def zero_after(self, since: float) -> bool:
        return any(c.cmd == Cmd.VEL and c.int_arg == 0 for c in self._cmds(since))


@dataclass
class Rig:
    """One robot: service + Zenoh bridge + ROS 2 node on the bridge's session, listening on `ep`."""

    svc: RobotService
    robot: fr.FakeRobot
    bridge: ZenohBridge
    node: Ros2Node
    ep: str
    name: str
    wire: Wire
    closers: list[Callable[[], None]] = field(default_factory=list)

    async def at_rest(self) -> None:
        await wait_for(self.svc.safety.at_rest, timeout=5)


async def _service(name: str) -> tuple[RobotService, fr.FakeRobotServer, asyncio.Task[None]]:
    server = fr.FakeRobotServer(fr.FakeRobot(fr.FakeRobotConfig(seed=7)))
    fr.register(name, server)
    config = load_config(
        port=f"fake://{name}",
        robot_id=name,
        loop={"period_s": 0.1},
        ros2={"enabled": True, "cmd_vel_timeout_s": 0.4},
    )
    svc = RobotService(config, notifier=SdNotifier({}))
    task = asyncio.create_task(svc.run())
    await wait_for(lambda: svc.state is S.IDLE, timeout=8)
    return svc, server, task


@asynccontextmanager
async def rig(prefix: str = "ct", ep: str | None = None) -> AsyncIterator[Rig]:
    """A robot whose bridge listens on `ep` (a fresh loopback port when None)."""
    name = f"{prefix}{free_port()}"
    svc, server, task = await _service(name)
    listen = ep or f"tcp/127.0.0.1:{free_port()}"
    cfg = zc.service_config([listen]) if ep is None else zc.client_config([ep])
    bridge = attach_zenoh(svc, cfg, name)
    assert bridge.session is not None
    node = Ros2Node(svc, bridge.session, svc.config.ros2).start()
    r = Rig(svc, server.robot, bridge, node, listen, name, Wire(server.robot))
    try:
        yield r
    finally:
        for close in reversed(r.closers):
            try:
                close()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        await node.aclose()
        await bridge.aclose()
        svc.request_shutdown()
        await asyncio.wait_for(task, timeout=5)
        fr.unregister(name)
        await server.aclose()


# ---------------------------------------------------------------------- front-ends
class Front:
    """A front-end's clients. Subclasses implement what their clients can do; `rules` lists the
    contract rules that apply to it (the table runs each)."""

    name: ClassVar[str] = ""
    rules: ClassVar[tuple[str, ...]] = ()

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self._streams: list[tuple[threading.Event, threading.Thread]] = []

    async def setup(self) -> None:
        """Open the clients (off the loop) and wait until the service can see them."""

    def refusals(self) -> int:
        """How many requests of this front-end were refused so far (rows wait on it, not on time)."""
        return self.rig.bridge.counters["commands_rejected"] + self.rig.svc.safety.counters.rejected

    def close(self) -> None:
        for stop, th in self._streams:
            stop.set()
            th.join(2.0)

    # actions (None: this front-end has no such action)
    async def arm(self, who: str) -> None:
        raise NotImplementedError

    async def drive(self, who: str, v: float) -> None:
        """Start a setpoint stream at `v` m/s that keeps publishing until close()."""
        raise NotImplementedError

    async def stop(self, who: str) -> None:
        raise NotImplementedError

    async def estop(self, who: str) -> None:
        raise NotImplementedError

    async def reset(self, who: str) -> None:
        raise NotImplementedError

    async def vanish(self, who: str) -> None:
        """The principal's live identity goes (its process died): its token disappears."""
        raise NotImplementedError

    def _stream(self, send: Callable[[], None], hz: float = 10.0) -> None:
        stop = threading.Event()

        def run() -> None:
            while not stop.is_set():
                try:
                    send()
                except Exception:  # noqa: BLE001 - a refused or failed send is the point of some rows
                    pass
                stop.wait(1.0 / hz)

        th = threading.Thread(target=run, daemon=True)
        th.start()
        self._streams.append((stop, th))


FRONTS: dict[str, type[Front]] = {}


def register(cls: type[Front]) -> type[Front]:
    FRONTS[cls.name] = cls
    return cls


ALL_RULES = (
    "owner_gone_stops",
    "arm_needs_principal",
    "anonymous_moves_nothing",
    "owner_only",
    "stop_latches",
    "anonymous_reset_refused",
    "reset_by_latcher",
)


@register
class ZenohFront(Front):
    """Zenoh JSON clients: `RemoteRobot`s as the CLI uses them; "anon" a bare session."""

    name = "zenoh"
    rules = ALL_RULES

    async def setup(self) -> None:
        ep, rid = self.rig.ep, self.rig.name

        def open_all() -> None:
            self.r = {
                who: RemoteRobot(zenoh.open(zc.client_config([ep])), rid, owner=owner, owns_session=True)
                for who, owner in (("A", "alice"), ("B", "bob"))
            }
            for r in self.r.values():
                r.declare_token()
            self.anon = zenoh.open(zc.client_config([ep]))

        await asyncio.to_thread(open_all)
        await wait_for(lambda: {"alice", "bob"} <= self.rig.bridge.owners, timeout=5)

    def close(self) -> None:
        super().close()
        for r in self.r.values():
            r.close()
        self.anon.close()

    def _anon_query(self, command: str, body: dict[str, Any]) -> None:
        payload = json.dumps({"schema_version": 1, **body}).encode()
        for _ in self.anon.get(f"p3dx/{self.rig.name}/cmd/{command}", payload=payload, timeout=2.0):
            pass

    async def arm(self, who: str) -> None:
        if who == "anon":
            await asyncio.to_thread(self._anon_query, "arm", {"owner": "alice"})  # a name, no token
        else:
            await asyncio.to_thread(self.r[who].simple, "arm")

    async def drive(self, who: str, v: float) -> None:
        if who == "anon":
            self._stream(
                lambda: self._anon_query(
                    "teleop", {"owner": "mallory", "tag": secrets.token_hex(8), "v_m_s": v, "omega_rad_s": 0.0}
                )
            )
        else:
            r = self.r[who]
            self._stream(lambda: r.teleop(v, 0.0))

    async def stop(self, who: str) -> None:
        if who == "anon":
            await asyncio.to_thread(self._anon_query, "stop", {})
        else:
            await asyncio.to_thread(self.r[who].simple, "stop")

    async def estop(self, who: str) -> None:
        if who == "anon":
            await asyncio.to_thread(self.anon.put, f"p3dx/{self.rig.name}/cmd/estop", b"{}")
        else:
            await asyncio.to_thread(self.r[who].estop, "contract")

    async def vanish(self, who: str) -> None:
        await asyncio.to_thread(self.r[who].withdraw_token)

    async def reset(self, who: str) -> None:
        if who == "anon":
            # alice's name without her token's tag (a sender that copies a live tag is alice as far as
            # Zenoh can tell: docs/zenoh.md, "what a principal is")
            await asyncio.to_thread(self._anon_query, "reset", {"owner": "alice"})
            await asyncio.to_thread(self.anon.put, f"p3dx/{self.rig.name}/cmd/reset", b'{"schema_version": 1}')
        else:
            await asyncio.to_thread(self.r[who].simple, "reset")


class _RosNode:
    """What an rmw_zenoh node does on the wire, without ROS: a cmd_vel publisher with its graph
    token (when `live`), service clients with theirs, CDR payloads with the attachment."""

    def __init__(self, ep: str, node: Ros2Node, nid: int, live: bool) -> None:
        self.session = zenoh.open(zc.client_config([ep]))
        self.node, self.nid, self.live = node, nid, live
        self.codec = W.Codec(node.cfg.distro)
        self.zid = str(self.session.info.zid())
        self.res = {r.ep.name: r for r in node.resolved}
        self.tokens: list[Any] = []
        cmd = next(r for r in node.resolved if r.ep.name == "cmd_vel" and r.ep.type_name.endswith("/Twist"))
        tok = self._token("MP", cmd, 1)
        self.seq = W.Sequencer(W.gid_of(tok) if live else secrets.token_bytes(16))
        self.pub = self.session.declare_publisher(cmd.key)
        self.gids: dict[str, bytes] = {}
        for i, name in enumerate(("enable_motors", "disable_motors", "estop", "reset_estop")):
            tok = self._token("SC", self.res[name], 10 + i)  # clients declared up front, as a node does
            self.gids[name] = W.gid_of(tok) if live else secrets.token_bytes(16)

    def _token(self, kind: str, r: Any, eid: int) -> str:
        tok = W.entity_token(
            self.node.cfg.domain_id,
            self.zid,
            self.nid,
            eid,
            kind,
            "",
            f"op{self.nid}",
            r.fq_name,
            r.ep.type_name,
            r.type_hash,
            W.DEFAULT_QOS,
        )
        if self.live:
            self.tokens.append(self.session.liveliness().declare_token(tok))
        return tok

    def send(self, v: float) -> None:
        c = self.codec
        V = c.types["geometry_msgs/msg/Vector3"]
        tw = c.msg("geometry_msgs/msg/Twist", linear=V(x=v, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.0))
        self.pub.put(c.serialize(tw, "geometry_msgs/msg/Twist"), attachment=self.seq.attachment())

    def call(self, name: str) -> tuple[bool, str]:
        r = self.res[name]
        req_t = f"{r.ep.type_name}_Request"
        req = self.codec.serialize(self.codec.msg(req_t, structure_needs_at_least_one_member=0), req_t)
        att = W.Attachment(1, time.time_ns(), self.gids[name]).encode()
        for rep in self.session.get(r.key, payload=req, attachment=att, timeout=3.0):
            if rep.ok is not None:
                msg = self.codec.deserialize(rep.ok.payload.to_bytes(), f"{r.ep.type_name}_Response")
                return bool(getattr(msg, "success", True)), str(getattr(msg, "message", ""))
        return False, "no reply"

    def close(self) -> None:
        self.session.close()


@register
class Ros2Front(Front):
    """ROS 2 nodes over rmw_zenoh keys: "A" and "B" two live nodes, "anon" a session that puts on
    the same keys with no graph token (not a ROS node). A stop comes from a Zenoh operator (ROS 2
    has no stop service): the rule is that a ROS stream does not resume after it."""

    name = "ros2"
    rules = ALL_RULES

    async def setup(self) -> None:
        ep, node = self.rig.ep, self.rig.node

        def open_all() -> None:
            self.n = {
                "A": _RosNode(ep, node, 1, True),
                "B": _RosNode(ep, node, 2, True),
                "anon": _RosNode(ep, node, 3, False),
            }
            self.op = RemoteRobot(zenoh.open(zc.client_config([ep])), self.rig.name, owner="op", owns_session=True)
            self.op.declare_token()

        await asyncio.to_thread(open_all)
        live = [g for w in ("A", "B") for g in (self.n[w].seq.gid, *self.n[w].gids.values())]
        await wait_for(lambda: all(g in node.peers for g in live), timeout=5)
        await wait_for(lambda: all(n.pub.matching_status.matching for n in self.n.values()), timeout=5)
        await wait_for(lambda: "op" in self.rig.bridge.owners, timeout=5)

    def close(self) -> None:
        super().close()
        for n in self.n.values():
            n.close()
        self.op.close()

    def refusals(self) -> int:
        c = self.rig.node._counters()
        return super().refusals() + sum(v for k, v in c.items() if "refused" in k or k == "cmd_vel_no_token")

    async def arm(self, who: str) -> None:
        await asyncio.to_thread(self.n[who].call, "enable_motors")

    async def drive(self, who: str, v: float) -> None:
        n = self.n[who]
        self._stream(lambda: n.send(v), hz=20.0)

    async def stop(self, who: str) -> None:
        await asyncio.to_thread(self.op.simple, "stop")

    async def estop(self, who: str) -> None:
        await asyncio.to_thread(self.n[who].call, "estop")

    async def reset(self, who: str) -> None:
        await asyncio.to_thread(self.n[who].call, "reset_estop")

    async def vanish(self, who: str) -> None:
        tok = self.n[who].tokens[0]  # the cmd_vel publisher's graph token (declared first)
        await asyncio.to_thread(tok.undeclare)


@register
class FleetFront(Front):
    """The fleet e-stop (`fleet_estop`, one put on p3dx/*/cmd/estop) and per-robot resets by
    Zenoh operators. Its latch has no live latcher: any live operator may reset it, nobody
    anonymous may."""

    name = "fleet"
    rules = ("anonymous_reset_refused", "fleet_reset_by_operator", "fleet_late_joiner")

    async def setup(self) -> None:
        ep, rid = self.rig.ep, self.rig.name

        def open_all() -> None:
            self.fleet: Any = zenoh.open(zc.client_config([ep]))
            self.r = RemoteRobot(zenoh.open(zc.client_config([ep])), rid, owner="op", owns_session=True)
            self.r.declare_token()
            self.anon = zenoh.open(zc.client_config([ep]))

        await asyncio.to_thread(open_all)
        await wait_for(lambda: "op" in self.rig.bridge.owners, timeout=5)

    def operator_exits(self) -> None:
        """The session that sent the fleet e-stop closes (its process exited)."""
        if self.fleet is not None:
            self.fleet.close()
            self.fleet = None

    def close(self) -> None:
        super().close()
        self.operator_exits()
        self.r.close()
        self.anon.close()

    def _fleet_query(self, command: str) -> None:
        """A wildcard query on every robot's command key, with no identity."""
        for _ in self.anon.get(f"p3dx/*/cmd/{command}", payload=b'{"schema_version": 1}', timeout=1.0):
            pass

    async def estop(self, who: str) -> None:
        await asyncio.to_thread(fleet_estop, self.fleet, source="contract fleet", bound_s=1.0)

    async def arm(self, who: str) -> None:
        if who == "anon":
            await asyncio.to_thread(self.anon.put, f"p3dx/{self.rig.name}/cmd/arm", b'{"schema_version": 1}')
        else:
            await asyncio.to_thread(self.r.simple, "arm")

    async def reset(self, who: str) -> None:
        if who == "anon":
            await asyncio.to_thread(self.anon.put, f"p3dx/{self.rig.name}/cmd/reset", b'{"schema_version": 1}')
            await asyncio.to_thread(self._fleet_query, "reset")
        else:
            await asyncio.to_thread(self.r.simple, "reset")
