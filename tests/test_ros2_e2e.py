"""ROS 2 interface end to end: a real RobotService on the in-process fake robot, its Ros2Node on a
peer session listening on 127.0.0.1, and a separate Zenoh session that behaves like an rmw_zenoh
node (CDR payloads with a correct attachment, liveliness tokens, service calls as queries).

Blocking Zenoh calls of the ROS-side session (get) run in threads: the service shares the loop.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from typing import Any

import pytest
import zenoh
import zenoh.ext as ze
from support import free_port, wait_for
from support.zenoh_pair import endpoint, open_client, open_listener

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.config import load_config
from p3dx_rt.drivers import fake as fr
from p3dx_rt.safety import ServiceState
from p3dx_rt.services.ros2 import diag
from p3dx_rt.services.ros2 import wire as W
from p3dx_rt.services.ros2.node import Ros2Node
from p3dx_rt.services.runtime.robot_service import RobotService
from p3dx_rt.services.runtime.sdnotify import SdNotifier

S = ServiceState
pytestmark = pytest.mark.timeout(90)
CIRCLE = {"type": "circle", "center_x": 0.0, "center_y": 1.0, "radius": 1.0, "omega": 0.2, "phase": -math.pi / 2}


class RosPeer:
    """What an rmw_zenoh node on an operator laptop does on the wire, without ROS."""

    def __init__(self, endpoint: str, node: Ros2Node, nid: int = 0, live: bool = True) -> None:
        self.session_endpoint = endpoint
        self.session = open_client(endpoint)
        self.node = node
        self.codec = W.Codec(node.cfg.distro)
        self.keys = {(r.ep.name, r.ep.type_name): r.key for r in node.resolved}
        self.lock = threading.Lock()
        self.samples: dict[str, list[tuple[float, bytes, bytes | None]]] = {}
        self.subs: list[Any] = []
        tok = W.entity_token(
            0,
            str(self.session.info.zid()),
            nid,
            1,
            "MP",
            "",
            "teleop",
            next(r.fq_name for r in node.resolved if r.ep.name == "cmd_vel"),
            "geometry_msgs/msg/Twist",
            self.codec.type_hash("geometry_msgs/msg/Twist"),
            W.DEFAULT_QOS,
        )
        self.seq = W.Sequencer(W.gid_of(tok))
        self.cmd_pub = self.session.declare_publisher(self.key("cmd_vel", "geometry_msgs/msg/Twist"))
        # the graph token that makes this publisher a live principal (what rmw_zenoh declares)
        self.tokens = [self.session.liveliness().declare_token(tok)] if node.rmw and live else []
        self.client_gids: dict[str, bytes] = {}
        self.live_calls = True  # False: calls with a GID no live client token backs (anonymous)

    def client_token(self, name: str, eid: int) -> str:
        """The graph token of a service client entity of this peer for `name` (not declared)."""
        r = next(r for r in self.node.resolved if r.ep.name == name)
        return W.entity_token(
            0,
            str(self.session.info.zid()),
            0,
            eid,
            "SC",
            "",
            "teleop",
            r.fq_name,
            r.ep.type_name,
            r.type_hash,
            W.DEFAULT_QOS,
        )

    def client_gid(self, name: str) -> bytes:
        """A service client entity of this peer for `name`: its token is declared once, its GID returned."""
        if name not in self.client_gids:
            tok = self.client_token(name, 10 + len(self.client_gids))
            self.tokens.append(self.session.liveliness().declare_token(tok))
            self.client_gids[name] = W.gid_of(tok)
        return self.client_gids[name]

    def key(self, name: str, type_name: str | None = None) -> str:
        return next(k for (n, t), k in self.keys.items() if n == name and (type_name is None or t == type_name))

    def subscribe(self, name: str) -> None:
        self.samples[name] = []

        def cb(s: zenoh.Sample) -> None:
            att = s.attachment.to_bytes() if s.attachment is not None else None
            with self.lock:
                self.samples[name].append((time.monotonic(), s.payload.to_bytes(), att))

        self.subs.append(self.session.declare_subscriber(self.key(name), cb))

    def got(self, name: str) -> list[tuple[float, bytes, bytes | None]]:
        with self.lock:
            return list(self.samples[name])

    def twist(self, v: float, w: float, stamped: bool = False) -> bytes:
        c = self.codec
        V = c.types["geometry_msgs/msg/Vector3"]
        tw = c.msg("geometry_msgs/msg/Twist", linear=V(x=v, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=w))
        if not stamped:
            return c.serialize(tw, "geometry_msgs/msg/Twist")
        hdr = c.msg(
            "std_msgs/msg/Header", stamp=c.msg("builtin_interfaces/msg/Time", sec=0, nanosec=0), frame_id="base_link"
        )
        return c.serialize(
            c.msg("geometry_msgs/msg/TwistStamped", header=hdr, twist=tw), "geometry_msgs/msg/TwistStamped"
        )

    def send(self, v: float, w: float) -> None:
        self.cmd_pub.put(self.twist(v, w), attachment=self.seq.attachment() if self.node.rmw else None)

    def _call(self, name: str, seq: int) -> list[tuple[bytes, bytes | None]]:
        req = self.codec.serialize(
            self.codec.msg(f"{self._srv_type(name)}_Request", structure_needs_at_least_one_member=0),
            f"{self._srv_type(name)}_Request",
        )
        gid = self.client_gid(name) if self.live_calls else b"\x42" * 16
        att = W.Attachment(seq, time.time_ns(), gid).encode()
        out = []
        for r in self.session.get(self.key(name), payload=req, attachment=att, timeout=3.0):
            assert r.ok is not None, r.err
            out.append((r.ok.payload.to_bytes(), r.ok.attachment.to_bytes() if r.ok.attachment else None))
        return out

    def _srv_type(self, name: str) -> str:
        return next(t for (n, t) in self.keys if n == name)

    async def call(self, name: str, seq: int = 7) -> tuple[Any, W.Attachment | None]:
        replies = await asyncio.to_thread(self._call, name, seq)
        assert len(replies) == 1, replies
        payload, att = replies[0]
        return self.codec.deserialize(payload, f"{self._srv_type(name)}_Response"), W.Attachment.decode(att)

    def close(self) -> None:
        self.session.close()


class Rig:
    def __init__(self, svc: RobotService, robot: fr.FakeRobot, node: Ros2Node, peer: RosPeer) -> None:
        self.svc, self.robot, self.node, self.peer = svc, robot, node, peer

    def vel(self, since: float = -math.inf) -> list[tuple[float, int]]:
        return [(t, c.int_arg) for t, c in list(self.robot.received_commands) if t >= since and c.cmd == Cmd.VEL]


async def make_rig(ep: str, session: zenoh.Session, stack: list, **ros2: Any) -> Rig:
    name = f"r2{free_port()}"
    server = fr.FakeRobotServer(fr.FakeRobot(fr.FakeRobotConfig(seed=3)))
    fr.register(name, server)
    config = load_config(
        port=f"fake://{name}",
        robot_id=name,
        loop={"period_s": 0.1},
        ros2={"enabled": True, "cmd_vel_timeout_s": 0.4, **ros2},
    )
    svc = RobotService(config, notifier=SdNotifier({}))
    task = asyncio.create_task(svc.run())
    await wait_for(lambda: svc.state is S.IDLE, timeout=8)
    node = Ros2Node(svc, session, config.ros2).start()
    peer = RosPeer(ep, node)
    stack.append((name, server, svc, task, node, peer))
    # the client's cmd_vel puts reach the node once its publisher sees the node's subscriber
    await wait_for(lambda: peer.cmd_pub.matching_status.matching, timeout=5)
    if node.rmw:  # ... and its publisher is a live principal once the node has seen its graph token
        await wait_for(lambda: peer.seq.gid in node.peers, timeout=5)
    return Rig(svc, server.robot, node, peer)


@pytest.fixture
async def net():
    ep = endpoint()
    session = open_listener(ep, **{"timestamping/enabled": True})
    stack: list = []
    yield ep, session, stack
    for name, server, svc, task, node, peer in stack:
        peer.close()
        await node.aclose()
        svc.request_shutdown()
        await asyncio.wait_for(task, timeout=5)
        fr.unregister(name)
        await server.aclose()
    session.close()


@pytest.fixture
async def rig(net):
    return await make_rig(*net)


async def stream(peer: RosPeer, v: float, w: float, seconds: float, hz: float = 20.0) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        await asyncio.to_thread(peer.send, v, w)
        await asyncio.sleep(1.0 / hz)


async def test_cmd_vel_drives_odom_follows_and_silence_stops(rig: Rig) -> None:
    p = rig.peer
    p.subscribe("odom")
    p.subscribe("tf")
    resp, att = await p.call("enable_motors", seq=11)
    assert rig.svc.state is S.READY
    assert att is not None and att.sequence_number == 11 and att.gid == p.client_gid("enable_motors")
    await stream(p, 0.2, 0.0, 2.0)
    assert rig.svc.state is S.RUNNING
    assert rig.svc.status()["owner"]["source"] == "ros2"
    assert any(arg and arg > 0 for _, arg in rig.vel())
    # the node (like the bridge) takes each SIP's RobotState: no per-SIP dict is rendered for it
    assert rig.svc.telemetry.wants("odom") and not rig.svc.telemetry._plain["odom"]
    odom = p.got("odom")
    window = [t for t, _, _ in odom if t >= odom[0][0] + 0.5]
    rate = (len(window) - 1) / (window[-1] - window[0])
    assert 7.0 <= rate <= 13.0, rate  # one per SIP (10 Hz)
    atts = [W.Attachment.decode(a) for _, _, a in odom]
    assert all(a is not None for a in atts)
    seqs = [a.sequence_number for a in atts]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and seqs[0] >= 1  # +1 per message, no gaps
    odom_tok = next(r.token for r in rig.node.resolved if r.ep.name == "odom")
    assert {a.gid for a in atts} == {W.gid_of(odom_tok)}
    t_stop = time.monotonic()
    await asyncio.sleep(0.25)  # let the last SIPs land
    msg = p.codec.deserialize(p.got("odom")[-1][1], "nav_msgs/msg/Odometry")
    x, y, th = rig.robot.pose
    assert x > 0.1 and msg.pose.pose.position.x == pytest.approx(x, abs=0.05)
    assert msg.pose.pose.position.y == pytest.approx(y, abs=0.02)
    assert msg.header.frame_id == "odom" and msg.child_frame_id == "base_link"
    assert msg.pose.covariance[0] > 1e-5 and msg.pose.covariance[14] >= 1e5  # grown; z unobserved
    tf = p.codec.deserialize(p.got("tf")[-1][1], "tf2_msgs/msg/TFMessage")
    assert tf.transforms[0].child_frame_id == "base_link"
    # the dead-man: silence -> VEL 0 within the timeout, then READY without a latch
    await wait_for(lambda: any(arg == 0 for t, arg in rig.vel(since=t_stop)), timeout=2.0)
    first_zero = min(t for t, arg in rig.vel(since=t_stop) if arg == 0)
    assert first_zero - t_stop <= 0.4 + 0.25
    await wait_for(lambda: rig.svc.state is S.READY, timeout=4.0)
    await stream(p, 0.1, 0.0, 0.3)  # not latched: the next cmd_vel drives again
    assert rig.svc.state is S.RUNNING


async def test_unarmed_cmd_vel_changes_nothing(rig: Rig) -> None:
    t0 = time.monotonic()
    await stream(rig.peer, 0.3, 0.2, 0.6)
    assert rig.svc.state is S.IDLE
    vels = rig.vel(since=t0)
    assert vels and all(arg == 0 for _, arg in vels)  # the service kept writing, and only zeros
    assert rig.node.counters["cmd_vel_refused_unarmed"] >= 5
    assert rig.node.counters["cmd_vel_accepted"] == 0


async def test_cmd_vel_during_trajectory_is_refused_and_counted(rig: Rig) -> None:
    rig.svc.arm()
    res = rig.svc.start_trajectory(CIRCLE, owner="op")
    assert rig.svc.state is S.RUNNING
    await stream(rig.peer, -0.5, 1.0, 0.5)
    assert rig.svc.state is S.RUNNING and rig.svc.status()["owner"]["kind"] == "trajectory"
    assert rig.node.counters["cmd_vel_refused_busy"] >= 3 and rig.node.counters["cmd_vel_accepted"] == 0
    assert "trajectory" in rig.node.last_refusal
    vels = rig.vel()
    assert vels and all(arg is None or arg >= 0 for _, arg in vels)  # never the -0.5 m/s
    rig.svc.release(res["lease"])


async def test_invalid_cmd_vel_dropped_and_counted(rig: Rig) -> None:
    rig.svc.arm()
    key = rig.peer.key("cmd_vel", "geometry_msgs/msg/Twist")
    for payload in (rig.peer.twist(math.nan, 0.0), rig.peer.twist(100.0, 0.0), b"\x00\x01\x00\x00junk", b""):
        rig.peer.session.put(key, payload)
    await wait_for(lambda: rig.node.counters["cmd_vel_invalid"] >= 4, timeout=2.0)
    await asyncio.sleep(0.05)  # nothing more is counted
    assert rig.node.counters["cmd_vel_invalid"] == 4
    assert rig.svc.state is S.READY


async def test_twist_stamped_drives(rig: Rig) -> None:
    rig.svc.arm()
    pub = rig.peer.session.declare_publisher(rig.peer.key("cmd_vel", "geometry_msgs/msg/TwistStamped"))
    for _ in range(5):
        pub.put(rig.peer.twist(0.15, 0.0, stamped=True), attachment=rig.peer.seq.attachment())
        await asyncio.sleep(0.05)
    assert rig.svc.state is S.RUNNING and rig.node.counters["cmd_vel_accepted"] >= 1


async def test_estop_and_reset_services(rig: Rig) -> None:
    p = rig.peer
    resp, att = await p.call("estop", seq=3)
    assert resp.success and rig.svc.state is S.ESTOP and att.sequence_number == 3
    await wait_for(rig.svc.safety.at_rest, timeout=2.0)
    resp, _ = await p.call("reset_estop")
    assert resp.success, resp.message
    assert rig.svc.state is S.IDLE
    await p.call("enable_motors")
    assert rig.svc.state is S.READY
    await p.call("disable_motors")
    assert rig.svc.state is S.IDLE


async def test_graph_tokens_and_latched_tf_static(rig: Rig) -> None:
    s = rig.peer.session
    replies = await asyncio.to_thread(
        lambda: [str(r.ok.key_expr) for r in s.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok]
    )
    mine = [k for k in replies if f"/{rig.node.zid}/" in k]
    assert rig.node.node_token in mine
    assert {r.token for r in rig.node.resolved} <= set(mine)
    got: list[bytes] = []
    sub = ze.declare_advanced_subscriber(
        s,
        rig.peer.key("tf_static"),
        lambda smp: got.append(smp.payload.to_bytes()),
        history=ze.HistoryConfig(detect_late_publishers=True),
    )
    await wait_for(lambda: bool(got), timeout=3.0)
    tfs = rig.peer.codec.deserialize(got[0], "tf2_msgs/msg/TFMessage")
    assert rig.node.tf_static_latched and len(tfs.transforms) == 18
    assert {t.child_frame_id for t in tfs.transforms} >= {"sonar_0", "sonar_15", "left_wheel", "right_wheel"}
    sub.undeclare()


async def test_namespaces_isolate_and_prefix_frames(net) -> None:
    a = await make_rig(*net, namespace="/p3dx1", frame_prefix="p3dx1/")
    b = await make_rig(*net, namespace="/p3dx2", frame_prefix="p3dx2/")
    a.svc.arm()
    b.svc.arm()
    a.peer.subscribe("odom")
    await stream(a.peer, 0.2, 0.0, 0.6)
    assert a.svc.state is S.RUNNING and b.svc.state is S.READY
    assert b.node.counters["cmd_vel_received"] == 0
    msg = a.peer.codec.deserialize(a.peer.got("odom")[-1][1], "nav_msgs/msg/Odometry")
    assert msg.header.frame_id == "p3dx1/odom" and msg.child_frame_id == "p3dx1/base_link"


async def test_ros2dds_mapping_plain_cdr_no_attachment(net) -> None:
    r = await make_rig(*net, mapping="ros2dds", namespace="/bot1")
    p = r.peer
    assert p.key("odom") == "bot1/odom" and p.key("cmd_vel") == "bot1/cmd_vel"
    p.subscribe("odom")
    await p.call("enable_motors")
    assert r.svc.state is S.READY
    await stream(p, 0.2, 0.0, 0.8)
    assert r.svc.state is S.RUNNING
    got = p.got("odom")
    assert got and all(att is None for _, _, att in got)
    p.codec.deserialize(got[-1][1], "nav_msgs/msg/Odometry")


async def test_a_second_publisher_is_refused_counted_and_the_owners_token_going_stops(rig: Rig) -> None:
    p = rig.peer
    await p.call("enable_motors")
    owner = asyncio.create_task(stream(p, 0.15, 0.0, 30.0))  # the owner streams throughout
    await wait_for(lambda: rig.svc.state is S.RUNNING, timeout=3)
    # a second live ROS node publishes on the same cmd_vel: refused, counted, visible
    other = RosPeer(rig.peer.session_endpoint, rig.node, nid=5)
    try:
        await wait_for(lambda: other.seq.gid in rig.node.peers, timeout=5)
        t1 = time.monotonic()
        await stream(other, 0.6, 0.0, 0.5)
        assert rig.node.counters["cmd_vel_refused_second_publisher"] >= 3
        assert not [a for t, a in rig.vel(since=rig.robot.clock() - (time.monotonic() - t1)) if a and a > 300]
        st = rig.svc.status()
        assert st["ros2"]["counters"]["cmd_vel_refused_second_publisher"] >= 3
        assert st["authority"]["refusals"]["not_owner"] >= 3
        snap = diag.Snapshot.take(st, None, time.monotonic(), [], rig.node._counters(), rig.node.last_refusal, None)
        ros = next(s for s in diag.statuses(snap) if s[1] == "ros2 interface")
        assert ros[0] == diag.WARN and ros[3]["cmd_vel_refused_second_publisher"] >= 3
    finally:
        other.close()
    # the owner's publisher leaves the graph (its token goes) while it was streaming: VEL 0, latched
    t_gone = rig.robot.clock()
    for tok in p.tokens[:1]:
        tok.undeclare()
    try:
        await wait_for(lambda: any(a == 0 for t, a in rig.vel(since=t_gone)), timeout=1.0)
        assert rig.node.counters["cmd_vel_owner_lost"] == 1
        assert "owner" in (rig.svc.safety.stop_latch or "")
        # its samples keep coming, now from no live publisher: they move nothing
        n0 = rig.node.counters["cmd_vel_no_token"]
        await wait_for(lambda: rig.node.counters["cmd_vel_no_token"] >= n0 + 3, timeout=3)
        assert not [a for t, a in rig.vel(since=t_gone + 0.3) if a]
    finally:
        owner.cancel()


async def test_a_put_without_a_graph_token_moves_nothing(rig: Rig) -> None:
    await rig.peer.call("enable_motors")
    ghost = RosPeer(rig.peer.session_endpoint, rig.node, nid=6, live=False)
    try:
        t0 = rig.robot.clock()
        await stream(ghost, 0.3, 0.0, 0.5)
        assert rig.node.counters["cmd_vel_no_token"] >= 3 and rig.svc.state is S.READY
        assert not [a for _, a in rig.vel(since=t0) if a]
        # nor does a service call whose GID no live client token backs
        ghost.live_calls = False
        resp, _ = await ghost.call("reset_estop")
        assert not resp.success and "anonymous" in resp.message
    finally:
        ghost.close()


async def test_an_anonymous_enable_motors_is_refused(rig: Rig) -> None:
    t0 = rig.robot.clock()
    rig.peer.live_calls = False
    await rig.peer.call("enable_motors")  # std_srvs/Empty: the refusal shows in the counters
    assert rig.node.counters["service_calls_refused"] == 1 and "arm refused" in rig.node.last_refusal
    assert not [c for t, c in list(rig.robot.received_commands) if t >= t0 and c.cmd == Cmd.ENABLE and c.int_arg]


def late_client(peer: RosPeer, name: str, eid: int) -> str:
    """A client entity of `peer` for service `name` whose token is not declared yet: its calls
    carry its GID from now on; returns the token, for the test to declare when it wants."""
    tok = peer.client_token(name, eid)
    peer.client_gids[name] = W.gid_of(tok)
    return tok


async def test_a_call_that_overtakes_its_client_token_waits_for_it(rig: Rig) -> None:
    """Through a router the client's token can arrive after the call itself (the call may come
    straight from the peer). The node holds such a call until the token comes, so the operator's
    first `enable_motors` arms, instead of being refused as anonymous and saying nothing."""
    peer = rig.peer
    tok = late_client(peer, "enable_motors", 99)
    call = asyncio.create_task(peer.call("enable_motors"))
    await wait_for(lambda: rig.node.counters["service_calls_awaiting_token"] == 1, timeout=3)
    assert rig.svc.state is S.IDLE and not call.done()
    peer.tokens.append(peer.session.liveliness().declare_token(tok))
    await asyncio.wait_for(call, timeout=3)
    assert rig.svc.state is S.READY and rig.node.counters["service_calls_refused"] == 0


async def test_an_estop_from_a_tokenless_client_is_not_held(rig: Rig) -> None:
    """Only an arm or a reset waits for its sender's token: a stop is never delayed."""
    await rig.peer.call("enable_motors")
    late_client(rig.peer, "estop", 98)  # its token never comes
    t0 = rig.robot.clock()
    resp, _ = await rig.peer.call("estop")
    assert resp.success and rig.svc.state is S.ESTOP
    assert rig.node.counters["service_calls_awaiting_token"] == 0
    estops = [t for t, c in list(rig.robot.received_commands) if t >= t0 and c.cmd == Cmd.E_STOP]
    assert estops and estops[0] - t0 < 0.5  # not after the 1 s grace


async def test_a_held_reset_does_not_undo_a_stop_that_came_while_it_waited(rig: Rig) -> None:
    """reset_estop (token late, held), then estop (token known): the held reset, decided after the
    e-stop, must not clear it, though the same node sent both."""
    peer = rig.peer
    await peer.call("estop")
    await wait_for(rig.svc.safety.at_rest, timeout=2.0)
    tok = late_client(peer, "reset_estop", 97)
    held = asyncio.create_task(peer.call("reset_estop"))
    await wait_for(lambda: rig.node.counters["service_calls_awaiting_token"] == 1, timeout=3)
    resp, _ = await peer.call("estop")  # a newer stop, from a client whose token is known
    assert resp.success
    peer.tokens.append(peer.session.liveliness().declare_token(tok))
    resp, _ = await asyncio.wait_for(held, timeout=3)
    assert not resp.success and "a stop came" in resp.message
    assert rig.svc.state is S.ESTOP


async def test_a_flood_of_tokenless_calls_holds_a_bounded_few_and_stops_still_pass(
    rig: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a grace the flood's arrival cannot outlast, even on a loaded machine: a held call released
    # while the last ones still arrive would make room for one more
    monkeypatch.setattr("p3dx_rt.services.ros2.node.TOKEN_GRACE_S", 3.0)
    peer = rig.peer
    await peer.call("enable_motors")
    # that call may itself have waited for the peer's token (under load it overtakes it): count from here
    held0, refused0 = (rig.node.counters[k] for k in ("service_calls_awaiting_token", "service_calls_refused"))
    late_client(peer, "enable_motors", 96)  # never declared
    req = peer.codec.serialize(
        peer.codec.msg("std_srvs/srv/Empty_Request", structure_needs_at_least_one_member=0),
        "std_srvs/srv/Empty_Request",
    )
    key, gid = peer.key("enable_motors"), peer.client_gids["enable_motors"]
    flood = [  # sent at once, replies read later
        peer.session.get(key, payload=req, attachment=W.Attachment(i, time.time_ns(), gid).encode(), timeout=5.0)
        for i in range(12)
    ]
    await wait_for(lambda: rig.node.counters["service_calls_awaiting_token"] - held0 >= 8, timeout=3)
    await wait_for(lambda: rig.node.counters["service_calls_refused"] - refused0 >= 4, timeout=3)  # past the bound
    assert rig.node.counters["service_calls_awaiting_token"] - held0 == 8
    resp, _ = await peer.call("estop")  # the held calls take no query slots
    assert resp.success and rig.svc.state is S.ESTOP
    replies = await asyncio.to_thread(lambda: [list(h) for h in flood])  # the grace ends: each is answered
    assert all(len(r) == 1 and r[0].ok is not None for r in replies), replies
