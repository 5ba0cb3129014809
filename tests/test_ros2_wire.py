"""The ROS 2 wire format pinned with byte vectors: keys, graph tokens, QoS strings, attachment,
GIDs and CDR, for Jazzy and Humble. Expected values come from rmw_zenoh's documented examples and
rosidl's generated type hashes, not from this code."""

from __future__ import annotations

import math

import pytest
import zenoh.ext as ze

from p3dx_rt.config import ConfigError, load_config
from p3dx_rt.services.ros2 import wire as W
from p3dx_rt.services.ros2.config import Ros2Config
from p3dx_rt.services.ros2.node import decode_twist
from p3dx_rt.services.ros2.topics import endpoints, resolve

ODOM_H = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
TWIST_H = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
ZID = "59cb99d57a7592bcb620f0de3cf1e49a"


@pytest.fixture(scope="module")
def jazzy() -> W.Codec:
    return W.Codec("jazzy")


@pytest.fixture(scope="module")
def humble() -> W.Codec:
    return W.Codec("humble")


# ------------------------------------------------------------------ type hashes
def test_message_hashes_match_rosidl(jazzy: W.Codec) -> None:
    assert jazzy.type_hash("nav_msgs/msg/Odometry") == ODOM_H
    assert jazzy.type_hash("geometry_msgs/msg/Twist") == TWIST_H
    assert jazzy.type_hash("std_msgs/msg/String") == (
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    )
    assert jazzy.type_hash("tf2_msgs/msg/TFMessage").startswith("RIHS01_e369d0f0")


def test_service_hashes_match_rosidl(jazzy: W.Codec) -> None:
    # rosidl's generated std_srvs/srv/Empty description and rmw_zenoh's design doc (AddTwoInts)
    assert jazzy.type_hash("std_srvs/srv/Empty") == (
        "RIHS01_5888399dedec5ccc85ea6451949fd2c9f97bfdf963f9a588821639fcd31b5d19"
    )
    assert jazzy.type_hash("std_srvs/srv/Empty_Request") == (
        "RIHS01_458eaf200a3f63d9cc53d19436edebc0c140ef4c93ca75d5bd4ce19fd7759e35"
    )
    assert jazzy.type_hash("service_msgs/msg/ServiceEventInfo") == (
        "RIHS01_41bcbbe07a75c9b52bc96bfd5c24d7f0fc0a08c0cb7921b3373c5732345a6f45"
    )
    jazzy.store.register(W.service_typedefs("example_interfaces/srv/AddTwoInts", "int64 a\nint64 b\n", "int64 sum\n"))
    assert jazzy.store.hash_rihs01("example_interfaces/srv/AddTwoInts") == (
        "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"
    )


def test_humble_has_no_type_hash(humble: W.Codec) -> None:
    assert humble.type_hash("nav_msgs/msg/Odometry") == "TypeHashNotSupported"


def test_no_published_type_contains_char(jazzy: W.Codec) -> None:
    """rosbags hashes `char` differently from rosidl; our published closure must not contain one."""
    seen: set[str] = set()

    def walk(t: str) -> None:
        if t in seen:
            return
        seen.add(t)
        for _, (kind, rest) in jazzy.store.fielddefs[t][1]:
            sub = rest if kind == 2 else (rest[0] if kind in (3, 4) else None)
            if kind == 1:
                assert rest[0] != "char", t
            elif isinstance(sub, tuple) and sub[0] == 1:
                assert sub[1][0] != "char", t
            elif isinstance(sub, tuple) and sub[0] == 2:
                walk(sub[1])
            elif isinstance(sub, str):
                walk(sub)

    for ep in endpoints(Ros2Config()):
        if "/msg/" in ep.type_name:
            walk(ep.type_name)


# ------------------------------------------------------------------ keys
def test_data_keys_jazzy_and_humble(jazzy: W.Codec, humble: W.Codec) -> None:
    assert W.data_key("rmw_zenoh", 0, "/odom", "nav_msgs/msg/Odometry", ODOM_H) == (
        f"0/odom/nav_msgs::msg::dds_::Odometry_/{ODOM_H}"
    )
    assert W.data_key("rmw_zenoh", 0, "/cmd_vel", "geometry_msgs/msg/Twist", TWIST_H) == (
        f"0/cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_H}"
    )
    cfg = Ros2Config(namespace="/p3dx1", domain_id=3, distro="humble")
    _, rows = resolve(cfg, humble, ZID)
    keys = {r.fq_name + "|" + r.ep.type_name: r.key for r in rows}
    assert (
        keys["/p3dx1/odom|nav_msgs/msg/Odometry"] == "3/p3dx1/odom/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported"
    )
    assert (
        keys["/p3dx1/estop|std_srvs/srv/Trigger"] == "3/p3dx1/estop/std_srvs::srv::dds_::Trigger_/TypeHashNotSupported"
    )


def test_ros2dds_keys_have_no_type_and_no_tokens(jazzy: W.Codec) -> None:
    node, rows = resolve(Ros2Config(mapping="ros2dds", namespace="/bot1"), jazzy, ZID)
    assert node is None and all(r.token is None for r in rows)
    assert {r.key for r in rows} >= {"bot1/odom", "bot1/cmd_vel", "bot1/tf_static", "bot1/enable_motors"}
    assert [r.key for r in rows].count("bot1/cmd_vel") == 1


def test_bad_type_name_is_refused() -> None:
    with pytest.raises(ValueError):
        W.dds_type_name("nav_msgs/Odometry")
    with pytest.raises(ValueError):
        W.dds_type_name("nav_msgs/action/Odometry")


# ------------------------------------------------------------------ tokens and QoS
def test_qos_strings() -> None:
    assert W.DEFAULT_QOS.token() == "::,10:,:,:,,"
    assert W.LATCHED_QOS.token() == ":1:,1:,:,:,,"
    assert W.Qos(reliability=2, depth=5).token() == "2::,5:,:,:,,"
    assert W.Qos(depth=42).token() == "::,:,:,:,,"


def test_tokens_jazzy(jazzy: W.Codec) -> None:
    node, rows = resolve(Ros2Config(), jazzy, ZID)
    assert node == f"@ros2_lv/0/{ZID}/0/0/NN/%/%/p3dx_driver"
    odom = next(r for r in rows if r.ep.name == "odom")
    assert odom.token == (
        f"@ros2_lv/0/{ZID}/0/1/MP/%/%/p3dx_driver/%odom/nav_msgs::msg::dds_::Odometry_/{ODOM_H}/::,10:,:,:,,"
    )
    tfs = next(r for r in rows if r.ep.name == "tf_static")
    assert tfs.token.endswith(
        "/%tf_static/tf2_msgs::msg::dds_::TFMessage_/"
        "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087/:1:,1:,:,:,,"
    )
    sub = next(r for r in rows if r.ep.kind == "sub" and r.ep.type_name.endswith("/Twist"))
    assert f"/MS/%/%/p3dx_driver/%cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_H}/" in sub.token
    srv = next(r for r in rows if r.ep.name == "enable_motors")
    assert "/SS/%/%/p3dx_driver/%enable_motors/std_srvs::srv::dds_::Empty_/RIHS01_5888399d" in srv.token


def test_tokens_humble_namespaced(humble: W.Codec) -> None:
    node, rows = resolve(Ros2Config(namespace="/fleet/p3dx1", distro="humble"), humble, ZID)
    assert node == f"@ros2_lv/0/{ZID}/0/0/NN/%/%fleet%p3dx1/p3dx_driver"
    odom = next(r for r in rows if r.ep.name == "odom")
    assert odom.token == (
        f"@ros2_lv/0/{ZID}/0/1/MP/%/%fleet%p3dx1/p3dx_driver/%fleet%p3dx1%odom/"
        "nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported/::,10:,:,:,,"
    )
    assert len({r.eid for r in rows}) == len(rows)


def test_gid_is_xxh3_128_of_the_token() -> None:
    tok = f"@ros2_lv/0/{ZID}/0/1/MP/%/%/p3dx_driver/%odom/nav_msgs::msg::dds_::Odometry_/{ODOM_H}/::,10:,:,:,,"
    assert W.gid_of(tok).hex() == "23cdaf2a0c62130d65e83ea2baae1653"
    # XXH3-128 of the empty input is 99aa06d3014798d86001c324468d497f (high..low): low 64 bits first, LE
    assert W.gid_of("") == bytes.fromhex("99aa06d3014798d86001c324468d497f")[::-1]


# ------------------------------------------------------------------ attachment
def test_attachment_bytes_and_zenoh_ext_agree() -> None:
    gid = bytes(range(16))
    att = W.Attachment(1, 1_700_000_000_123_456_789, gid).encode()
    assert att.hex() == "010000000000000015cd853dfe9c971710" + gid.hex()
    assert att == ze.z_serialize((ze.Int64(1), ze.Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    assert W.Attachment.decode(att) == W.Attachment(1, 1_700_000_000_123_456_789, gid)


@pytest.mark.parametrize("bad", [None, b"", b"\x00" * 32, b"\x00" * 34, b"\x00" * 16 + b"\x0f" + b"\x00" * 16])
def test_attachment_decode_refuses_other_layouts(bad: bytes | None) -> None:
    assert W.Attachment.decode(bad) is None


def test_sequencer_counts_from_one() -> None:
    s = W.Sequencer(b"\x01" * 16, clock_ns=lambda: 5)
    assert [W.Attachment.decode(s.attachment()).sequence_number for _ in range(3)] == [1, 2, 3]


# ------------------------------------------------------------------ CDR vectors
def _twist(c: W.Codec, vx: float, wz: float) -> bytes:
    V = c.types["geometry_msgs/msg/Vector3"]
    return c.serialize(
        c.msg("geometry_msgs/msg/Twist", linear=V(x=vx, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=wz)),
        "geometry_msgs/msg/Twist",
    )


def test_twist_cdr_vector(jazzy: W.Codec, humble: W.Codec) -> None:
    expect = bytes.fromhex("00010000333333333333d33f" + "00" * 32 + "000000000000e03f")
    assert _twist(jazzy, 0.3, 0.5) == expect == _twist(humble, 0.3, 0.5)
    assert len(expect) == 52
    assert decode_twist(jazzy, expect, stamped=False) == (0.3, 0.5)


def test_odometry_cdr_vector(jazzy: W.Codec) -> None:
    from p3dx_rt.services.ros2.messages import Builder
    from p3dx_rt.state import RobotState

    b = Builder(jazzy)
    out = b.per_sip(RobotState(t=0.0, seq=0, x=1.0, y=-2.0, theta=math.pi / 2, v=0.25, omega=0.0), 1_500_000_000)
    data = out["odom"]
    assert len(data) == 724
    head = bytes.fromhex("00010000010000000065cd1d05000000") + b"odom\x00"
    assert data.startswith(head)
    child = data.index(b"base_link\x00")
    assert data[child - 4 : child] == (10).to_bytes(4, "little")
    m = jazzy.deserialize(data, "nav_msgs/msg/Odometry")
    assert (m.pose.pose.position.x, m.pose.pose.position.y) == (1.0, -2.0)
    assert m.pose.pose.orientation.z == pytest.approx(math.sqrt(0.5))
    assert m.twist.twist.linear.x == 0.25


@pytest.mark.parametrize("payload", [b"", b"\x00\x01\x00\x00", b"\x00\x01\x00\x00" + b"\x00" * 10, b"\xff" * 5000])
def test_decode_twist_refuses_garbage(jazzy: W.Codec, payload: bytes) -> None:
    with pytest.raises(ValueError):
        decode_twist(jazzy, payload, stamped=False)
    with pytest.raises(ValueError):
        decode_twist(jazzy, payload, stamped=True)


@pytest.mark.parametrize("vx,wz", [(math.nan, 0.0), (0.0, math.inf), (50.0, 0.0), (0.0, -100.0)])
def test_decode_twist_refuses_nan_inf_absurd(jazzy: W.Codec, vx: float, wz: float) -> None:
    with pytest.raises(ValueError):
        decode_twist(jazzy, _twist(jazzy, vx, wz), stamped=False)


# ------------------------------------------------------------------ config
def test_config_validates_names() -> None:
    assert Ros2Config(namespace="p3dx1/").namespace == "/p3dx1"
    assert Ros2Config(frame_prefix="p3dx1").frame_prefix == "p3dx1/"
    for bad in (
        {"namespace": "/1x"},
        {"namespace": "/a b"},
        {"node_name": "a/b"},
        {"frame_prefix": "a b/"},
        {"mapping": "dds"},
        {"distro": "iron"},
        {"cmd_vel_timeout_s": 0},
        {"domain_id": 300},
    ):
        with pytest.raises(ConfigError):
            load_config(ros2=bad)


def test_config_env_override(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("P3DX_RT_ROS2__NAMESPACE", "/p3dx7")
    monkeypatch.setenv("P3DX_RT_ROS2__ENABLED", "true")
    cfg = load_config().ros2
    assert cfg.enabled and cfg.namespace == "/p3dx7"
