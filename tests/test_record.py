"""MCAP recording: channels and schemas as the mcap reader sees them, times, compression, bad input,
a SIGKILLed / SIGTERMed `p3dx-rt client record` process, recovery, ROS 2 CDR channels, plotting."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from support import wait_until_sync

from p3dx_rt import schemas as S
from p3dx_rt.recording import Sample
from p3dx_rt.services.data import record_client as cmd_record
from p3dx_rt.services.data.record_mcap import (
    KEYS,
    ChannelSpec,
    McapSink,
    Recorder,
    json_channels,
    open_sink,
    read_recording,
)

pytestmark = pytest.mark.timeout(60)
CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]


def telemetry(k: int, t: float, robot: str = "r1") -> bytes:
    pose = {"x": 0.01 * k, "y": 0.0, "theta": 0.0}
    return S.Telemetry(
        robot_id=robot, t=t, seq=k, state="RUNNING", pose=pose, reference=pose, position_error_m=0.0
    ).to_json()


def test_channels_schemas_and_times_as_the_mcap_reader_sees_them(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    rec = Recorder(open_sink(path, json_channels("p3dx/r1"), compression="lz4"), flush_s=0.05)
    rec.start()
    base = 1_700_000_000_000_000_000
    for k in range(50):
        rec.submit("p3dx/r1/telemetry", telemetry(k, 100.0 + 0.1 * k), log_ns=base + k * 100_000_000)
    odom = S.Odom(robot_id="r1", t=7.5, pose={"x": 1, "y": 2, "theta": 0.5}, v=0.1, omega=0.0).to_json()
    rec.submit("p3dx/r1/odom", odom, log_ns=base + 5)
    rec.close()
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 51
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {f"p3dx/r1/{k}" for k in KEYS}
        for key, model in (
            ("telemetry", S.Telemetry),
            ("odom", S.Odom),
            ("state", S.StateChange),
            ("events", S.Event),
            ("status", S.Status),
        ):
            ch = topics[f"p3dx/r1/{key}"]
            sc = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "json" and sc.encoding == "jsonschema"
            assert json.loads(sc.data) == model.model_json_schema() and sc.name == f"p3dx_rt.{model.__name__}"
        assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {"lz4"}
        got = [(ch.topic, m.log_time, m.publish_time, json.loads(m.data)) for _, ch, m in reader.iter_messages()]
    tel = [g for g in got if g[0].endswith("telemetry")]
    assert [g[1] - base for g in tel] == [k * 100_000_000 for k in range(50)]  # log time = receive time
    assert tel[3][2] == int((100.0 + 0.3) * 1e9)  # publish time = the payload's stamp
    assert [g for g in got if g[0].endswith("odom")][0][2] == 7_500_000_000
    S.Telemetry.model_validate(tel[0][3])  # the payload still is what the schema says


def test_garbage_is_skipped_and_a_flood_drops_without_blocking(tmp_path: Path) -> None:
    rec = Recorder(open_sink(tmp_path / "g.mcap", json_channels("p3dx/r1")), queue_max=100)
    # not started: the queue fills; submit must still return at once
    t0 = time.perf_counter()
    for _ in range(10_000):
        rec.submit("p3dx/r1/telemetry", telemetry(0, 1.0))
    assert time.perf_counter() - t0 < 2.0
    assert rec.dropped == 9_900
    rec.start()
    for bad in (b"not json", b"[1, 2]", b"\xff\xfe", b'{"t": NaN}'):
        rec.submit("p3dx/r1/events", bad)
    rec.submit("p3dx/r1/events", b'{"t": "yesterday"}')  # JSON without a usable stamp: kept, log time used
    rec.close()
    assert rec.bad == 4
    out = read_recording(tmp_path / "g.mcap")
    assert not out.truncated and len(out.records) == 101
    last = out.records[-1]
    assert last.publish_ns == last.log_ns


def test_format_from_suffix(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="use .mcap or .jsonl"):
        open_sink(tmp_path / "x.bag", [])
    s = open_sink(tmp_path / "x.jsonl", json_channels("p3dx/r1"))
    s.write(Sample(2_000_000_000, 1, "p3dx/r1/telemetry", telemetry(1, 1.0)))
    s.close()
    line = json.loads((tmp_path / "x.jsonl").read_text())
    assert line["t_rx"] == 2.0 and line["key"] == "p3dx/r1/telemetry" and line["payload"]["seq"] == 1


def test_channel_descriptors_are_checked() -> None:
    spec = ChannelSpec.of(("rt/cmd_vel", "geometry_msgs/msg/Twist", "float64 x", "cdr", "/cmd_vel"))
    assert spec.schema_encoding == "ros2msg" and spec.mcap_topic == "/cmd_vel" and spec.schema_text == b"float64 x"
    for bad in (("k", "n", "t"), ("", "n", "t", "cdr"), ("k", "n", "t", "protobuf"), ("k", 3, "t", "json")):
        with pytest.raises(ValueError):
            ChannelSpec.of(bad)
    got = cmd_record._ros2_channels("r1")  # the ROS 2 node's published topics, as CDR channels
    assert not isinstance(got, str), got
    odom = next(c for c in got if c.schema_name == "nav_msgs/msg/Odometry")
    assert odom.message_encoding == "cdr" and odom.schema_encoding == "ros2msg" and odom.mcap_topic == "/odom"
    assert odom.key.startswith("0/odom/nav_msgs::msg::dds_::Odometry_/") and b"geometry_msgs/" in odom.schema_text
    assert {c.schema_name for c in got} >= {"tf2_msgs/msg/TFMessage", "sensor_msgs/msg/BatteryState"}


def test_ros2_cdr_channel_round_trips_a_twist_serialised_by_rosbags(tmp_path: Path) -> None:
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    name = "geometry_msgs/msg/Twist"
    text, _ = ts.generate_msgdef(name, ros_version=2)
    spec = ChannelSpec.of(("0/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_x", name, text, "cdr", "/cmd_vel"))
    twist_t, vec = ts.types[name], ts.types["geometry_msgs/msg/Vector3"]
    msgs = [twist_t(linear=vec(x=0.1 * k, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=-0.5)) for k in range(5)]
    path = tmp_path / "ros.mcap"
    rec = Recorder(McapSink(path, [*json_channels("p3dx/r1", ("telemetry",)), spec]))
    rec.start()
    for k, m in enumerate(msgs):
        rec.submit("/cmd_vel", bytes(ts.serialize_cdr(m, name)), log_ns=1000 + k, json_stamp=False)
    rec.close()
    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
        ch = next(c for c in summary.channels.values() if c.topic == "/cmd_vel")
        sc = summary.schemas[ch.schema_id]
        assert (ch.message_encoding, sc.encoding, sc.name) == ("cdr", "ros2msg", name)
        assert ch.metadata["zenoh_key"].startswith("0/cmd_vel/")
        fh.seek(0)
        got = [ts.deserialize_cdr(m.data, name) for _, c, m in make_reader(fh).iter_messages(topics=["/cmd_vel"])]
    assert [g.linear.x for g in got] == [m.linear.x for m in msgs] and got[0].angular.z == -0.5
    # the stored definition is one rosbags (and so ros2 bag) can build the type from
    from rosbags.typesys import get_types_from_msg

    assert name in get_types_from_msg(sc.data.decode().split("=" * 80)[0], name)


# ------------------------------------------------------------------ the real CLI, killed


class Publisher:
    """A robot stand-in: a Zenoh peer listening on loopback, putting telemetry at ~100 Hz."""

    def __init__(self, robot: str = "r1") -> None:
        from support.zenoh_pair import endpoint, open_listener

        self.ep = endpoint()
        self.session = open_listener(self.ep)
        self.robot, self.sent = robot, 0
        self.halt = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        pub = self.session.declare_publisher(f"p3dx/{self.robot}/telemetry")
        while not self.halt.wait(0.01):
            pub.put(telemetry(self.sent, time.monotonic(), self.robot))
            self.sent += 1

    def close(self) -> None:
        self.halt.set()
        self.thread.join(2)
        self.session.close()


@pytest.fixture
def publisher():
    p = Publisher()
    yield p
    p.close()


def _start_recorder(publisher: Publisher, path: Path, *extra: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [
            *CLI,
            "client",
            "--robot",
            "r1",
            "--connect",
            publisher.ep,
            "record",
            str(path),
            "--flush",
            "0.2",
            "--status-every",
            "0",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    first = proc.stdout.readline()
    assert "recording p3dx/r1/" in first, first + proc.stderr.read() if proc.poll() is not None else first
    hint = proc.stdout.readline()
    assert f"p3dx-rt client record --recover {path}" in hint and "mcap recover" in hint
    return proc


def test_sigkilled_recorder_leaves_a_file_readable_up_to_its_last_chunk(publisher, tmp_path):
    path = tmp_path / "killed.mcap"
    proc = _start_recorder(publisher, path)

    def chunked() -> int:
        """Messages in the file's complete chunks so far (0 while there is no readable chunk)."""
        try:
            return len(read_recording(path).records) if path.exists() and path.stat().st_size >= 4000 else 0
        except Exception:  # noqa: BLE001 - a file caught mid-write: try again
            return 0

    wait_until_sync(lambda: chunked() > 20, timeout=10)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(5)
    with path.open("rb") as fh:  # the footer and summary are missing
        with pytest.raises(Exception):  # noqa: B017 - the plain mcap reader gives up on such a file
            list(make_reader(fh).iter_messages())
    got = read_recording(path)
    assert got.truncated
    seqs = [r.payload["seq"] for r in got.records]
    assert len(seqs) > 20 and seqs == sorted(seqs)
    # index it again: the mcap reader now reads it whole, summary included
    out = subprocess.run([*CLI, "client", "record", "--recover", str(path)], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and f"recovered {len(seqs)} messages" in out.stdout, out.stderr
    fixed = path.with_suffix(".recovered.mcap")
    with fixed.open("rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary().statistics.message_count == len(seqs)
        assert [json.loads(m.data)["seq"] for _, _, m in reader.iter_messages()] == seqs


def test_sigterm_closes_the_file_cleanly(publisher, tmp_path):
    path = tmp_path / "term.mcap"
    proc = _start_recorder(publisher, path, "--compression", "zstd")
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    n = int(out.split("recorded ")[1].split()[0])
    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics.message_count == n > 20
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert not read_recording(path).truncated


def test_recover_refuses_what_it_cannot_do(tmp_path):
    def rec(*a: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*CLI, "client", "record", "--recover", *a], capture_output=True, text=True, timeout=30)

    assert rec(str(tmp_path / "missing.mcap")).returncode == 2
    (tmp_path / "x.jsonl").write_text("{}\n")
    out = rec(str(tmp_path / "x.jsonl"), "--out", str(tmp_path / "y.mcap"))
    assert out.returncode == 2 and "not an MCAP" in out.stderr
    out = subprocess.run(
        [*CLI, "client", "record", str(tmp_path / "x.mcap"), "--topics", "telemetry,cmd/estop"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 2 and "--topics" in out.stderr


# ------------------------------------------------------------------ plot


def _two_runs(path: Path) -> None:
    sink = McapSink(path, json_channels("p3dx/r1"))
    base = 1_700_000_000_000_000_000
    for start in (0.0, 40.0):  # a 36 s pause between two 4 s runs
        for k in range(40):
            t = start + 0.1 * k
            sink.write(Sample(base + int(t * 1e9), int(t * 1e9), "p3dx/r1/telemetry", telemetry(k, t)))
    sink.close()


def test_plot_reads_mcap_and_draws_runs_apart(tmp_path):
    path = tmp_path / "two.mcap"
    _two_runs(path)
    tel = cmd_record.load_telemetry(path)
    times = [d["t"] for d in tel]
    assert cmd_record.runs(times) == [(0, 40), (40, 80)]
    fig, rms, n = cmd_record.make_figure(tel, times)
    ys = fig.axes[1].lines[0].get_ydata()
    assert n == 2 and len(ys) == 81 and math.isnan(ys[40])  # a NaN between runs: matplotlib leaves a gap
    xs = fig.axes[0].lines[0].get_xdata()
    assert math.isnan(xs[40])
    out = subprocess.run([*CLI, "client", "plot", str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "2 run(s)" in out.stdout, out.stderr
    assert path.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"


def test_runs_split_rules():
    assert cmd_record.runs([]) == []
    assert cmd_record.runs([0.0, 0.1, 0.2, 0.3]) == [(0, 4)]
    assert cmd_record.runs([0.0, 0.1, 0.2, 0.1, 0.2]) == [(0, 3), (3, 5)]  # time went backwards
    assert cmd_record.runs([0.0, 0.1, 0.2, 2.0], gap_s=5.0) == [(0, 4)]
