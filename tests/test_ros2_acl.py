"""The deploy ACL's ROS 2 rules through a real router process (deploy/zenoh/router.json5): a real
RobotService with its ROS 2 node (rmw_zenoh keys) on a session authenticated as `robot`, and two
sessions that behave as rmw_zenoh nodes (graph tokens, CDR with attachments, service calls as
queries), one authenticated as `operator`, one as `viewer`. Asserted on the bytes written to the
fake robot's link: the operator's enable_motors and cmd_vel move it; the viewer's are dropped at
the router; the viewer still receives /odom and sees the robot's node in the graph."""

from __future__ import annotations

import asyncio
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from support import free_port, wait_for

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.config import load_config
from p3dx_rt.drivers import fake as fr
from p3dx_rt.safety import ServiceState
from p3dx_rt.services.ros2 import wire as W
from p3dx_rt.services.ros2.node import Ros2Node
from p3dx_rt.services.runtime.robot_service import RobotService
from p3dx_rt.services.runtime.sdnotify import SdNotifier
from p3dx_rt.services.zenoh import config as zc
from p3dx_rt.services.zenoh.router import RouterProcess

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
pytestmark = pytest.mark.timeout(90)


Opener = Callable[[str], zenoh.Session]


@pytest.fixture(params=["router", "mesh"])
def open_as(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Opener]:
    """`open_as(role)`: a session authenticated as `role`. "router": deploy/zenoh/router.json5
    (usrpwd). "mesh": two routers of deploy/zenoh/mesh (mutual TLS); the robot enters at router
    a, the operator and the viewer at router b, so every rule is enforced across a router hop."""
    if request.param == "router":
        with RouterProcess(config="router.json5", cwd=DEPLOY, listen=[f"tcp/127.0.0.1:{free_port()}"]) as r:
            yield lambda who: zenoh.open(zc.load_config(DEPLOY / f"{who}.json5", connect=[r.endpoint]))
        return
    if shutil.which("openssl") is None:
        pytest.skip("openssl makes the mesh's test CA")
    from p3dx_rt.services.zenoh.mesh import LocalMesh

    with LocalMesh(tmp_path, ("a", "b"), secure=True) as m:
        yield lambda who: m.session(who, "a" if who == "robot" else "b")


class RosNode:
    """An rmw_zenoh node's wire behaviour (no ROS): node and publisher tokens, cmd_vel with the
    attachment, service calls as queries, subscriptions."""

    def __init__(self, session: zenoh.Session, robot_node: Ros2Node, name: str) -> None:
        self.s = session
        self.codec = W.Codec(robot_node.cfg.distro)
        self.keys = {(r.ep.name, r.ep.type_name): r.key for r in robot_node.resolved}
        zid = str(session.info.zid())
        twist = "geometry_msgs/msg/Twist"
        pub_token = W.entity_token(
            0, zid, 0, 1, "MP", "", name, "/cmd_vel", twist, self.codec.type_hash(twist), W.DEFAULT_QOS
        )
        self.tokens = [
            session.liveliness().declare_token(W.node_token(0, zid, 0, "", name)),
            session.liveliness().declare_token(pub_token),
        ]
        self.seq = W.Sequencer(W.gid_of(pub_token))
        self.client_gid: dict[str, bytes] = {}  # one service client (SC token) per service, as rmw_zenoh has
        for eid, ((n, t), _) in enumerate(sorted(k for k in self.keys.items() if "srv" in k[0][1]), start=2):
            tok = W.entity_token(0, zid, 0, eid, "SC", "", name, f"/{n}", t, self.codec.type_hash(t), W.DEFAULT_QOS)
            self.tokens.append(session.liveliness().declare_token(tok))
            self.client_gid[n] = W.gid_of(tok)
        self.pub = session.declare_publisher(self.key("cmd_vel", twist))
        self.got: dict[str, list[float]] = {}
        self.lock = threading.Lock()
        self.subs: list[Any] = []

    def key(self, name: str, type_name: str | None = None) -> str:
        return next(k for (n, t), k in self.keys.items() if n == name and (type_name is None or t == type_name))

    def subscribe(self, name: str) -> None:
        self.got[name] = []

        def cb(_: zenoh.Sample) -> None:
            with self.lock:
                self.got[name].append(time.monotonic())

        self.subs.append(self.s.declare_subscriber(self.key(name), cb))

    def count(self, name: str) -> int:
        with self.lock:
            return len(self.got[name])

    def send(self, v: float) -> None:
        c = self.codec
        V = c.types["geometry_msgs/msg/Vector3"]
        tw = c.msg("geometry_msgs/msg/Twist", linear=V(x=v, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.0))
        self.pub.put(c.serialize(tw, "geometry_msgs/msg/Twist"), attachment=self.seq.attachment())

    def call(self, name: str) -> int:
        """Replies received to one call of service `name` (blocking, 1 s)."""
        t = next(t for (n, t) in self.keys if n == name)
        req = self.codec.serialize(
            self.codec.msg(f"{t}_Request", structure_needs_at_least_one_member=0), f"{t}_Request"
        )
        att = W.Attachment(1, time.time_ns(), self.client_gid[name]).encode()
        return sum(r.ok is not None for r in self.s.get(self.key(name), payload=req, attachment=att, timeout=1.0))

    def graph(self) -> list[str]:
        return [str(r.ok.key_expr) for r in self.s.liveliness().get("@ros2_lv/0/**", timeout=1.0) if r.ok]

    def close(self) -> None:
        for e in [*self.subs, *self.tokens]:
            e.undeclare()
        self.s.close()


def _cmds(robot: fr.FakeRobot, since: float, cmd: Cmd) -> list[int]:
    return [c.int_arg for t, c in list(robot.received_commands) if t >= since and c.cmd == cmd]


async def _stream(node: RosNode, v: float, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        await asyncio.to_thread(node.send, v)
        await asyncio.sleep(0.05)


@pytest.mark.slow
async def test_operator_drives_over_ros2_viewer_only_watches(open_as: Opener) -> None:
    name = f"acl{free_port()}"
    server = fr.FakeRobotServer(fr.FakeRobot(fr.FakeRobotConfig(seed=2)))
    fr.register(name, server)
    config = load_config(
        port=f"fake://{name}", robot_id=name, loop={"period_s": 0.1}, ros2={"enabled": True, "cmd_vel_timeout_s": 0.4}
    )
    svc = RobotService(config, notifier=SdNotifier({}))
    task = asyncio.create_task(svc.run())
    robot_session = open_as("robot")
    robot = server.robot
    op = vw = None
    node = None
    try:
        await wait_for(lambda: svc.state is ServiceState.IDLE, timeout=8)
        node = Ros2Node(svc, robot_session, config.ros2).start()
        op = RosNode(open_as("operator"), node, "teleop")
        vw = RosNode(open_as("viewer"), node, "rviz")
        vw.subscribe("odom")
        await wait_for(lambda: vw.count("odom") >= 3, timeout=10)  # the viewer receives /odom
        graph = await asyncio.to_thread(vw.graph)
        assert any(f"/{config.ros2.node_name}" in k for k in graph)  # ... and sees the robot's node
        assert not any("/rviz" in k for k in await asyncio.to_thread(op.graph))  # its own tokens were dropped

        t0 = time.monotonic()
        assert await asyncio.to_thread(vw.call, "enable_motors") == 0  # dropped: no reply
        await _stream(vw, 0.3, 1.0)
        await asyncio.sleep(0.3)
        assert _cmds(robot, t0, Cmd.ENABLE) == [] and not any(_cmds(robot, t0, Cmd.VEL))

        assert await asyncio.to_thread(op.call, "enable_motors") == 1
        await wait_for(lambda: 1 in _cmds(robot, t0, Cmd.ENABLE), timeout=3)
        t1 = time.monotonic()
        await _stream(vw, 0.3, 1.0)  # armed now: the viewer's stream still moves nothing
        await asyncio.sleep(0.3)
        assert not any(_cmds(robot, t1, Cmd.VEL))
        assert await asyncio.to_thread(vw.call, "estop") == 0
        assert await asyncio.to_thread(vw.call, "disable_motors") == 0
        assert _cmds(robot, t1, Cmd.E_STOP) == [] and 0 not in _cmds(robot, t1, Cmd.ENABLE)

        t2 = time.monotonic()
        await _stream(op, 0.3, 1.5)
        assert any(v > 0 for v in _cmds(robot, t2, Cmd.VEL)), dict(node.counters)  # the operator's cmd_vel drives
    finally:
        for n in (op, vw):
            if n is not None:
                n.close()
        if node is not None:
            await node.aclose()
        svc.request_shutdown()
        await asyncio.wait_for(task, timeout=5)
        fr.unregister(name)
        await server.aclose()
        robot_session.close()
