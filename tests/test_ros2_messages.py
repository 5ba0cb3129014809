"""Every published ROS 2 type decodes with rosbags and says something true; diagnostics levels;
the `p3dx-rt ros2 topics` and `run --ros2` command lines."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from p3dx_rt.config import load_config
from p3dx_rt.services.cli import cmd_run, main
from p3dx_rt.services.ros2 import diag
from p3dx_rt.services.ros2.messages import P3DX_SONARS, Builder, charge_fraction
from p3dx_rt.services.ros2.wire import Codec
from p3dx_rt.state import RobotState


@pytest.fixture(scope="module", params=["jazzy", "humble"])
def codec(request: pytest.FixtureRequest) -> Codec:
    return Codec(request.param)


def sip(**kw: object) -> RobotState:
    """One SIP's state as the service hands it to the node (`add_record_listener("odom")`)."""
    fields: dict = {
        "t": 0.0,
        "seq": 1,
        "battery_v": 12.5,
        "motors_enabled": True,
        **kw,
    }
    fields["sonar"] = tuple(tuple(r) for r in fields.get("sonar", ()))
    return RobotState(**fields)


def test_every_published_type_round_trips(codec: Codec) -> None:
    b = Builder(codec, "p3dx1/")
    out = b.per_sip(sip(x=1.0, sonar=[[0, 1.0], [4, 5.0], [99, 1.0], [3, math.nan]]), 10**9)
    assert set(out) == {"odom", "tf", "joint_states", "sonar"}
    for name, t in (
        ("odom", "nav_msgs/msg/Odometry"),
        ("tf", "tf2_msgs/msg/TFMessage"),
        ("joint_states", "sensor_msgs/msg/JointState"),
        ("sonar", "sensor_msgs/msg/PointCloud2"),
    ):
        m = codec.deserialize(out[name], t)
        assert codec.serialize(m, t) == out[name]
    cloud = codec.deserialize(out["sonar"], "sensor_msgs/msg/PointCloud2")
    pts = np.frombuffer(bytes(cloud.data), dtype="<f4").reshape(-1, 3)
    assert cloud.width == 1 and cloud.header.frame_id == "p3dx1/base_link"  # only sonar 0 saw an echo
    sx, sy, _ = P3DX_SONARS[0]
    assert pts[0][0] == pytest.approx(sx / 1000) and pts[0][1] == pytest.approx(sy / 1000 + 1.0)
    for payload, t in (
        (b.tf_static(0), "tf2_msgs/msg/TFMessage"),
        (b.battery(12.2, 0), "sensor_msgs/msg/BatteryState"),
        (b.motors(True), "std_msgs/msg/Bool"),
        (b.diagnostics([(1, "x", "y", {"k": 1.0})], 0), "diagnostic_msgs/msg/DiagnosticArray"),
    ):
        assert codec.serialize(codec.deserialize(payload, t), t) == payload


def test_no_echo_means_no_cloud(codec: Codec) -> None:
    assert "sonar" not in Builder(codec).per_sip(sip(sonar=[[1, 5.0], [2, 0.0]]), 0)


def test_covariance_grows_with_distance_and_turning(codec: Codec) -> None:
    b = Builder(codec)
    first = codec.deserialize(b.per_sip(sip(t=0.0), 0)["odom"], "nav_msgs/msg/Odometry").pose.covariance
    for i in range(1, 51):  # 5 m straight, then a full turn on the spot
        b.per_sip(sip(t=0.1 * i, x=0.1 * i), 0)
    straight = codec.deserialize(b.per_sip(sip(t=5.1, x=5.0), 0)["odom"], "nav_msgs/msg/Odometry").pose.covariance
    for i in range(1, 64):
        b.per_sip(sip(t=5.1 + 0.1 * i, x=5.0, theta=math.remainder(0.1 * i, 2 * math.pi)), 0)
    turned = codec.deserialize(b.per_sip(sip(t=12.0, x=5.0), 0)["odom"], "nav_msgs/msg/Odometry").pose.covariance
    assert first[0] < 1e-5 and straight[0] == pytest.approx(1e-6 + 4e-4 * 5.0, rel=0.01)
    assert turned[35] > straight[35] > first[35]
    assert turned[0] == pytest.approx(straight[0])  # turning in place does not move x/y
    assert first[14] == first[21] == first[28] == 1e6  # z, roll, pitch: unobserved


def test_battery_curve() -> None:
    assert charge_fraction(12.7) == 1.0 and charge_fraction(13.5) == 1.0
    assert charge_fraction(10.0) == 0.0
    assert charge_fraction(12.06) == pytest.approx(0.5)
    assert (
        math.isnan(charge_fraction(None)) and math.isnan(charge_fraction(0.0)) and math.isnan(charge_fraction(math.nan))
    )


def _snap(**kw) -> diag.Snapshot:
    st = {
        "state": kw.pop("state", "READY"),
        "connection": {"linked": kw.pop("linked", True), "sip_age_s": 0.05},
        "loop": kw.pop("loop", {"misses": 0}),
        "safety": kw.pop("safety", {}),
    }
    latest = sip(**kw.pop("latest", {}))
    return diag.Snapshot.take(
        st, latest, 10.0, [9.0 + 0.1 * i for i in range(11)], kw.pop("counters", {}), "", load_config()
    )


def levels(s: diag.Snapshot) -> dict[str, int]:
    return {name: lvl for lvl, name, _, _ in diag.statuses(s)}


def test_diagnostics_levels() -> None:
    ok = levels(_snap())
    assert set(ok.values()) == {diag.OK}, ok
    assert levels(_snap(linked=False))["link"] == diag.ERROR
    assert levels(_snap(latest={"battery_v": 11.2}))["battery"] == diag.WARN
    assert levels(_snap(latest={"battery_v": 10.5}))["battery"] == diag.ERROR
    assert levels(_snap(latest={"stall_left": True}))["motors"] == diag.ERROR
    assert levels(_snap(latest={"bumpers_front": 2}))["motors"] == diag.WARN
    rear = _snap(latest={"bumpers_rear": 0b100})  # a rear segment reads in the high byte
    assert levels(rear)["motors"] == diag.WARN and rear.bumpers == 0x0400
    assert levels(_snap(latest={"estop_pressed": True}))["e-stop"] == diag.ERROR
    assert levels(_snap(latest={"battery_v": math.nan}))["battery"] == diag.STALE
    assert levels(_snap(safety={"estop_latched": True, "estop_source": "x"}, state="ESTOP"))["e-stop"] == diag.ERROR
    assert levels(_snap(state="FAULT"))["service"] == diag.ERROR
    assert levels(_snap(loop={"misses": 2, "consecutive_misses": 0}))["control loop"] == diag.WARN
    assert levels(_snap(counters={"cmd_vel_refused_busy": 1}))["ros2 interface"] == diag.WARN
    slow = diag.Snapshot.take(
        {"state": "READY", "connection": {"linked": True}}, sip(), 10.0, [8.5, 9.0, 9.5, 10.0], {}, "", load_config()
    )
    assert levels(slow)["sip rate"] == diag.WARN


def test_ros2_topics_cli(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["ros2", "topics", "--ros-namespace", "/p3dx9", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    keys = {e["key"] for e in doc["endpoints"]}
    assert any(k.startswith("0/p3dx9/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_") for k in keys)
    assert main(["ros2", "topics", "--ros-namespace", "bad name"]) == 2
    assert "namespace" in capsys.readouterr().err


def test_run_flags_turn_ros2_on(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("P3DX_RT_ROS2__NAMESPACE", raising=False)
    p = argparse.ArgumentParser()
    cmd_run.add_arguments(p)
    args = p.parse_args(["--ros2", "--ros-namespace", "/p3dx4", "--ros-domain", "5"])
    over = cmd_run.ros2_overrides(args)
    cfg = load_config(ros2=over).ros2
    assert cfg.enabled and cfg.namespace == "/p3dx4" and cfg.domain_id == 5
    assert cmd_run.ros2_overrides(p.parse_args([])) is None
