"""Replay: pacing logic on an injected clock, what is (never) replayed, one real-Zenoh run of
`p3dx-rt replay` whose subscriber gets the samples in order, and the live-robot refusal."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from p3dx_rt import schemas as S
from p3dx_rt.recording import Pacer, Sample, parse_rate
from p3dx_rt.services.data.record_mcap import ChannelSpec, McapSink, Record, Recording, json_channels
from p3dx_rt.services.data.replay import ReplayRefused, plan, replay
from p3dx_rt.services.zenoh.command_keys import COMMAND_KEYS

pytestmark = pytest.mark.timeout(60)
CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]


class FakeClock:
    """time.monotonic / time.sleep stand-ins; `overshoot` makes every sleep late, like a busy OS."""

    def __init__(self, overshoot: float = 0.0) -> None:
        self.now, self.overshoot, self.sleeps = 1000.0, overshoot, []

    def clock(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now += s + self.overshoot


def recording(times_s: list[float], topic: str = "p3dx/r1/telemetry") -> Recording:
    return Recording(records=[Record(topic, int(t * 1e9), 0, {"t": t, "seq": k}) for k, t in enumerate(times_s)])


def run(rec: Recording, rate: float, clk: FakeClock, **kw) -> list[tuple[float, str, dict]]:
    out: list[tuple[float, str, dict]] = []
    replay(rec, lambda k, d, e: out.append((clk.now, k, json.loads(d))), Pacer(rate, clk.clock, clk.sleep, **kw))
    return out


@pytest.mark.parametrize("rate, factor", [(1.0, 1.0), (4.0, 0.25), (0.5, 2.0)])
def test_recorded_spacing_divided_by_the_rate(rate, factor):
    clk = FakeClock()
    times = [0.0, 0.1, 0.35, 1.35, 1.4]
    out = run(recording(times), rate, clk)
    sent = [t - out[0][0] for t, _, _ in out]
    assert sent == pytest.approx([t * factor for t in times])


def test_max_rate_never_sleeps():
    clk = FakeClock()
    out = run(recording([0.0, 5.0, 600.0]), math.inf, clk)
    assert len(out) == 3 and clk.sleeps == []


def test_overshoot_does_not_accumulate():
    """Each sleep is 5 ms late; anchored pacing keeps every sample within one overshoot."""
    clk = FakeClock(overshoot=0.005)
    times = [0.1 * k for k in range(200)]
    out = run(recording(times), 1.0, clk)
    errors = [(t - out[0][0]) - rt for (t, _, _), rt in zip(out, times, strict=True)]
    assert max(errors) <= 0.0051


def test_max_gap_shortens_pauses_between_runs():
    clk = FakeClock()
    out = run(recording([0.0, 0.1, 100.1, 100.2]), 1.0, clk, max_gap_s=1.0)
    sent = [t - out[0][0] for t, _, _ in out]
    assert sent == pytest.approx([0.0, 0.1, 1.1, 1.2])


def test_out_of_order_records_go_out_in_log_time_order():
    clk = FakeClock()
    out = run(recording([0.2, 0.0, 0.1]), math.inf, clk)
    assert [d["t"] for _, _, d in out] == [0.0, 0.1, 0.2]


@pytest.mark.parametrize("text", ["0", "-1", "nan", "inf5", "", "fast-ish", "1e9"])
def test_bad_rates_are_refused(text):
    with pytest.raises(ValueError):
        parse_rate(text)


def test_rates():
    assert parse_rate("1") == 1 and parse_rate("4x") == 4 and parse_rate("MAX") == math.inf


def test_outbound_keys_are_replayed_renamed_and_ros2_channels_go_to_the_replay_namespace():
    recs = [
        Record(k, i, 0, {"robot_id": "r1", "t": 0.0})
        for i, k in enumerate(["p3dx/r1/status", "p3dx/r1/telemetry", "p3dx/r1/odom", "elsewhere/x"])
    ]
    recs.append(Record("0/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_x", 9, 0, b"\x00\x01", "cdr"))
    recs.append(Record("bot/odom", 10, 0, b"\x00", "cdr"))
    out: list[tuple[str, bytes]] = []
    stats = replay(
        Recording(records=recs),
        lambda k, d, e: out.append((k, d)),
        Pacer(math.inf, lambda: 0.0, lambda s: None),
        as_robot="sim1",
    )
    assert [k for k, _ in out] == [
        "p3dx/sim1/telemetry",
        "p3dx/sim1/odom",
        "0/replay/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_x",
        "replay/bot/odom",
    ]
    assert json.loads(out[0][1])["robot_id"] == "sim1" and stats.skipped == 2


def _instances(key: str) -> list[str]:
    """The row's own key expression and a concrete key it covers."""
    concrete = "/".join({"*": "r1", "**": "x"}.get(c, c) for c in key.split("/"))
    if key.startswith("**/"):  # a ROS 2 row: the rmw_zenoh key of that name, in a namespace
        concrete = f"0/ns/{key.split('/')[1]}/geometry_msgs::msg::dds_::Twist_/RIHS01_0"
    return [key, concrete]


COMMAND_ROWS = [(row.key, k) for row in COMMAND_KEYS for k in _instances(row.key)]


@pytest.mark.parametrize("encoding", ["json", "cdr"])
@pytest.mark.parametrize("row, key", COMMAND_ROWS)
def test_a_record_on_any_command_key_refuses_the_whole_file_before_publishing(row, key, encoding):
    payload = b"\x00\x01\x00\x00" if encoding == "cdr" else {"schema_version": 1, "source": "x"}
    recs = [Record("p3dx/r1/telemetry", 0, 0, {"robot_id": "r1", "t": 0.0})]  # replayable, first in time
    recs.append(Record(key, 1, 0, payload, encoding))
    out: list[str] = []
    with pytest.raises(ReplayRefused) as err:
        replay(Recording(records=recs), lambda k, d, e: out.append(k), Pacer(math.inf, lambda: 0.0, lambda s: None))
    assert out == [] and repr(key) in str(err.value) and "nothing was published" in str(err.value)


@pytest.mark.parametrize("row, key", COMMAND_ROWS)
def test_a_channel_without_records_on_a_command_key_is_refused(row, key):
    rec = Recording(records=[Record("p3dx/r1/telemetry", 0, 0, {"robot_id": "r1", "t": 0.0})])
    rec.channels["evil"] = ChannelSpec(key=key, schema_name="x", schema_text=b"", topic="evil")
    with pytest.raises(ReplayRefused, match="command key"):
        plan(rec)


@pytest.mark.parametrize("ns", ["", "a/b", "1x", "cmd vel", "**"])
def test_bad_ros2_namespaces_are_refused(ns):
    with pytest.raises(ReplayRefused, match="namespace"):
        plan(Recording(records=[]), ros2_namespace=ns)


def test_the_replay_namespace_cannot_make_a_command_out_of_a_recorded_key():
    """`cmd_vel` as the namespace puts the output keys on the table: refused like a recorded one."""
    rec = Recording(records=[Record("0/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_x", 0, 0, b"\x00", "cdr")])
    assert [k for k, _ in plan(rec).keyed] == ["0/replay/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_x"]
    with pytest.raises(ReplayRefused, match=r"replay key .*'0/cmd_vel/odom/"):
        plan(rec, ros2_namespace="cmd_vel")
    rec = Recording(records=[Record("0/estop/std_srvs::srv::dds_::Trigger_/RIHS01_x", 0, 0, b"\x00", "cdr")])
    with pytest.raises(ReplayRefused, match="estop"):
        plan(rec)


def test_a_recorded_wildcard_type_hash_is_made_concrete():
    """`record --ros2` subscribes with `*` for the hash; a put on `.../*` would reach a `cmd_vel` chunk."""
    from p3dx_rt.services.ros2 import wire as W

    key = "0/odom/nav_msgs::msg::dds_::Odometry_/*"
    rec = Recording(records=[Record("/odom", 0, 0, b"\x00", "cdr")])
    rec.channels["/odom"] = ChannelSpec(key, "nav_msgs/msg/Odometry", b"", "cdr", "ros2msg", "/odom")
    h = W.Codec("jazzy").type_hash("nav_msgs/msg/Odometry")
    assert [k for k, _ in plan(rec).keyed] == [f"0/replay/odom/nav_msgs::msg::dds_::Odometry_/{h}"]
    rec.channels["/odom"] = ChannelSpec(key, "no_such/msg/Type", b"", "cdr", "ros2msg", "/odom")
    with pytest.raises(ReplayRefused, match="unknown"):
        plan(rec)


# ------------------------------------------------------------------ real Zenoh


def _file(tmp_path: Path, n: int = 30) -> Path:
    path = tmp_path / "run.mcap"
    sink = McapSink(path, json_channels("p3dx/r1"))
    for k in range(n):
        t = 0.01 * k
        body = S.Telemetry(robot_id="r1", t=t, seq=k, state="RUNNING").to_json()
        sink.write(Sample(int(1e18) + int(t * 1e9), int(t * 1e9), "p3dx/r1/telemetry", body))
        if k % 10 == 0:
            ev = S.Event(robot_id="r1", t=t, kind="info", message=f"m{k}").to_json()
            sink.write(Sample(int(1e18) + int(t * 1e9) + 1, int(t * 1e9), "p3dx/r1/events", ev))
    sink.close()
    return path


@pytest.fixture
def peer():
    from support.zenoh_pair import endpoint, open_listener

    ep = endpoint()
    session = open_listener(ep)
    yield session, ep
    session.close()


def test_replay_over_zenoh_arrives_in_order(peer, tmp_path):
    session, ep = peer
    got: list[tuple[str, dict]] = []
    lock = threading.Lock()

    def cb(sample) -> None:
        with lock:
            got.append((str(sample.key_expr), json.loads(sample.payload.to_bytes())))

    sub = session.declare_subscriber("p3dx/**", cb)
    out = subprocess.run(
        [*CLI, "replay", str(_file(tmp_path)), "--rate", "4", "--connect", ep, "--as-robot", "sim"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    sub.undeclare()
    assert out.returncode == 0 and "replayed 33 samples" in out.stdout, out.stderr
    tel = [d["seq"] for k, d in got if k == "p3dx/sim/telemetry"]
    assert tel == list(range(30))
    assert [d["message"] for k, d in got if k == "p3dx/sim/events"] == ["m0", "m10", "m20"]
    assert all(d["robot_id"] == "sim" for _, d in got)


def test_replay_refuses_to_talk_over_a_live_robot(peer, tmp_path):
    session, ep = peer
    token = session.liveliness().declare_token("p3dx/r1/alive")
    try:
        out = subprocess.run(
            [*CLI, "replay", str(_file(tmp_path, 3)), "--rate", "max", "--connect", ep],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert out.returncode == 4 and "alive" in out.stderr and "--as-robot" in out.stderr
    finally:
        token.undeclare()
    out = subprocess.run([*CLI, "replay", str(tmp_path / "none.mcap")], capture_output=True, text=True, timeout=30)
    assert out.returncode == 2
    out = subprocess.run(
        [*CLI, "replay", str(_file(tmp_path, 3)), "--rate", "0"], capture_output=True, text=True, timeout=30
    )
    assert out.returncode == 2 and "rate" in out.stderr


def _evil_file(tmp_path: Path, key: str) -> Path:
    """A recording with good telemetry and one channel (JSON or CDR) on `key`."""
    cdr = not key.startswith("p3dx/")
    path = tmp_path / f"evil{abs(hash(key))}.mcap"
    evil = ChannelSpec(key, "geometry_msgs/msg/Twist" if cdr else "x", b"", "cdr" if cdr else "json")
    sink = McapSink(path, [*json_channels("p3dx/r1", ["telemetry"]), evil])
    body = S.Telemetry(robot_id="r1", t=0.0, seq=0, state="IDLE").to_json()
    sink.write(Sample(10**18, 0, "p3dx/r1/telemetry", body))
    sink.write(Sample(10**18 + 1, 0, evil.mcap_topic, b"\x00\x01\x00\x00" if cdr else b'{"schema_version":1}'))
    sink.close()
    return path


@pytest.mark.parametrize("row", [r.key for r in COMMAND_KEYS])
def test_the_cli_refuses_a_file_on_every_command_key_and_publishes_nothing(peer, tmp_path, row):
    session, ep = peer
    got: list[str] = []
    sub = session.declare_subscriber("**", lambda s: got.append(str(s.key_expr)))
    try:
        for key in _instances(row):
            out = subprocess.run(
                [*CLI, "replay", str(_evil_file(tmp_path, key)), "--rate", "max", "--force", "--connect", ep],
                capture_output=True,
                text=True,
                timeout=30,
            )
            assert out.returncode == 2, out
            assert f"refused {tmp_path}" in out.stderr and repr(key) in out.stderr and "the command key" in out.stderr
            assert "Traceback" not in out.stderr
    finally:
        sub.undeclare()
    assert got == []


@pytest.mark.parametrize("as_robot", ["cmd_vel", "estop", "enable_motors"])
def test_renaming_onto_a_command_name_is_refused(as_robot):
    """`--as-robot cmd_vel` would publish on p3dx/cmd_vel/telemetry, which a `**/cmd_vel/**` subscriber hears."""
    rec = Recording(records=[Record("p3dx/r1/telemetry", 0, 0, {"robot_id": "r1", "t": 0.0})])
    with pytest.raises(ReplayRefused, match=f"p3dx/{as_robot}/telemetry"):
        plan(rec, as_robot=as_robot)


def test_recorded_ros2_odom_reaches_a_subscriber_of_replay_odom(peer, tmp_path):
    """A `record --ros2` channel (wildcard type hash) is replayed on the concrete rmw_zenoh key of
    /replay/odom: what an rmw_zenoh node subscribed to /replay/odom declares."""
    from p3dx_rt.services.ros2 import wire as W

    session, ep = peer
    h = W.Codec("jazzy").type_hash("nav_msgs/msg/Odometry")
    got: list[bytes] = []
    sub = session.declare_subscriber(
        f"0/replay/odom/nav_msgs::msg::dds_::Odometry_/{h}", lambda s: got.append(s.payload.to_bytes())
    )
    path = tmp_path / "ros.mcap"
    key = "0/odom/nav_msgs::msg::dds_::Odometry_/*"
    spec = ChannelSpec(key, "nav_msgs/msg/Odometry", b"", "cdr", "ros2msg", "/odom")
    sink = McapSink(path, [spec])
    for k in range(5):
        sink.write(Sample(10**18 + k * 10**7, 0, "/odom", bytes([0, 1, 0, 0, k])))
    sink.close()
    out = subprocess.run(
        [*CLI, "replay", str(path), "--rate", "max", "--connect", ep, "--ros2-distro", "jazzy"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    sub.undeclare()
    assert out.returncode == 0, out.stderr
    assert got == [bytes([0, 1, 0, 0, k]) for k in range(5)]
