"""The one table of command keys: every subscriber and queryable the Zenoh bridge and the ROS 2
node really declare (both mappings, a namespace) is covered by it, and wildcards hit it."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
from support import free_port, wait_for
from support.zenoh_pair import endpoint, open_listener

from p3dx_rt.config import load_config
from p3dx_rt.drivers import fake as fr
from p3dx_rt.safety import ServiceState
from p3dx_rt.services.ros2.node import Ros2Node
from p3dx_rt.services.runtime.robot_service import RobotService
from p3dx_rt.services.runtime.sdnotify import SdNotifier
from p3dx_rt.services.zenoh.bridge import ZenohBridge
from p3dx_rt.services.zenoh.command_keys import COMMAND_KEYS, QUERY_ONLY_KEYS, commanding

pytestmark = pytest.mark.timeout(60)


class Recorder:
    """A real Zenoh session that notes every key a subscriber or queryable is declared on."""

    def __init__(self, session: Any) -> None:
        self._s = session
        self.inbound: list[tuple[str, str]] = []

    def declare_subscriber(self, key: Any, *a: Any, **kw: Any) -> Any:
        self.inbound.append(("subscriber", str(key)))
        return self._s.declare_subscriber(key, *a, **kw)

    def declare_queryable(self, key: Any, *a: Any, **kw: Any) -> Any:
        self.inbound.append(("queryable", str(key)))
        return self._s.declare_queryable(key, *a, **kw)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._s, name)


@pytest.mark.parametrize(
    "ros2",
    [
        {"mapping": "rmw_zenoh"},
        {"mapping": "rmw_zenoh", "namespace": "/lab/bot7", "domain_id": 42},
        {"mapping": "ros2dds", "namespace": "/bot2"},
    ],
)
async def test_every_key_the_bridge_and_the_ros2_node_listen_on_is_in_the_table(ros2):
    name = f"ck{free_port()}"
    server = fr.FakeRobotServer(fr.FakeRobot(fr.FakeRobotConfig(seed=1)))
    fr.register(name, server)
    config = load_config(port=f"fake://{name}", robot_id=name, loop={"period_s": 0.1}, ros2={"enabled": True, **ros2})
    svc = RobotService(config, notifier=SdNotifier({}))
    task = asyncio.create_task(svc.run())
    session = open_listener(endpoint())
    rec = Recorder(session)
    try:
        await wait_for(lambda: svc.state is ServiceState.IDLE, timeout=8)
        bridge = ZenohBridge(svc, rec, name).start()  # type: ignore[arg-type]
        node = Ros2Node(svc, rec, config.ros2).start()  # type: ignore[arg-type]
        declared = list(rec.inbound)
        await node.aclose()
        await bridge.aclose()
    finally:
        svc.request_shutdown()
        await asyncio.wait_for(task, timeout=5)
        fr.unregister(name)
        await server.aclose()
        session.close()
    assert any("cmd_vel" in k for _, k in declared) and any(f"{name}/cmd" in k for _, k in declared)
    for what, key in declared:
        if any(_covers(q, key) for q in QUERY_ONLY_KEYS):
            assert what == "queryable", (what, key)  # a query-only key is never subscribed
            continue
        assert commanding(key), f"{what} on {key!r} is not in services/zenoh/command_keys.py"


def _covers(pattern: str, key: str) -> bool:
    import zenoh

    return bool(zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(key)))


@pytest.mark.parametrize(
    "key",
    [
        "**",
        "p3dx/**",
        "p3dx/*/cmd/estop",
        "p3dx/r1/cmd/teleop",
        "p3dx/r1/cmd",
        "*/cmd_vel/**",
        "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_x",
        "0/replay/cmd_vel/geometry_msgs::msg::dds_::Twist_/*",
        "7/ns/enable_motors/std_srvs::srv::dds_::Empty_/*",
        "bot1/reset_estop",
        "rt/cmd_vel",
        "p3dx/r1/clients/alice/0011",
        "p3dx/r1/cmd/e$*",
        "0/cmd_v$*/geometry_msgs::msg::dds_::Twist_/RIHS01_x",
        "p3dx/cmd_vel/telemetry",
    ],
)
def test_these_keys_command_something(key):
    assert commanding(key)


@pytest.mark.parametrize(
    "key",
    [
        "p3dx/r1/telemetry",
        "p3dx/r1/odom",
        "p3dx/r1/state",
        "0/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_ab12",
        "0/replay/tf/tf2_msgs::msg::dds_::TFMessage_/TypeHashNotSupported",
        "elsewhere/x",
    ],
)
def test_outbound_keys_do_not(key):
    assert commanding(key) == []


@pytest.mark.parametrize("key", ["p3dx/*/state", "0/odom/nav_msgs::msg::dds_::Odometry_/*", "replay/*"])
def test_a_wildcard_chunk_can_be_a_command_name(key):
    """A put on a trailing `*` reaches a subscriber whose chunk there is `cmd_vel`: it commands."""
    assert commanding(key)


def test_a_malformed_key_is_an_error_not_a_pass():
    with pytest.raises(ValueError, match="not a valid Zenoh key"):
        commanding("a//b")


def test_the_table_names_each_row():
    assert len({r.key for r in COMMAND_KEYS}) == len(COMMAND_KEYS)
    assert all(r.what for r in COMMAND_KEYS)
