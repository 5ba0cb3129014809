"""The black box: what an incident file holds, triggers that survive a flood, bounded memory and
disk, coalescing, a directory it cannot write, and a real RobotService e-stop written out."""

from __future__ import annotations

import asyncio
import math
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from support import wait_until_sync

from p3dx_rt.loopstats import TickStats
from p3dx_rt.recording import BlackboxConfig
from p3dx_rt.records import TelemetryRecord
from p3dx_rt.reference import RefSample
from p3dx_rt.services.data.blackbox import BlackBox
from p3dx_rt.services.data.record_mcap import read_recording
from p3dx_rt.state import RobotState

pytestmark = pytest.mark.timeout(60)
NS = 1_000_000_000


class FakeService:
    """The service's two listener tables: typed records for telemetry / odom, dicts for the rest."""

    def __init__(self) -> None:
        self.listeners: dict[str, list[Any]] = {k: [] for k in ("telemetry", "odom", "state", "event")}
        self.typed: set[str] = set()

    def add_listener(self, kind: str, cb: Any) -> Any:
        assert kind in ("state", "event"), f"{kind} is a typed record: add_record_listener"
        self.listeners[kind].append(cb)
        return lambda: self.listeners[kind].remove(cb)

    def add_record_listener(self, kind: str, cb: Any) -> Any:
        self.typed.add(kind)
        self.listeners[kind].append(cb)
        return lambda: self.listeners[kind].remove(cb)

    def emit(self, kind: str, d: Any) -> None:
        for cb in list(self.listeners[kind]):
            cb(d)


class Clock:
    def __init__(self) -> None:
        self.ns = 1_700_000_000 * NS

    def __call__(self) -> int:
        return self.ns


def tel(t: float, k: int) -> TelemetryRecord:
    """One tick's record as the service builds it (pose on the reference, 0.1 m/s)."""
    tick = TickStats(k=k, t=t, trigger="timer", wake_lateness=0.0, sip_age=None, sip_seq=None,
                     compute=0.0, write=0.0, total=0.001)  # fmt: skip
    st = RobotState(t=t, seq=k, x=0.01 * k)
    ref = RefSample(0.01 * k, 0.0, 0.0, 0.1, 0.0, 0.0)
    return TelemetryRecord.build(
        tick, state="RUNNING", st=st, ref=ref, out=None, command=(0.1, 0.0, 100, 0), misses=0, guard={}
    )


def make(tmp_path: Path, **kw: Any) -> tuple[BlackBox, FakeService, Clock]:
    cfg = BlackboxConfig(enabled=True, directory=tmp_path / "bb", **{"keep_s": 10.0, "post_s": 1.0, **kw})
    clk, svc = Clock(), FakeService()
    return BlackBox(cfg, "r1", clock_ns=clk).attach(svc), svc, clk


def test_an_estop_writes_the_seconds_before_and_after_it(tmp_path):
    bb, svc, clk = make(tmp_path)
    try:
        for k in range(300):  # 30 s at 10 Hz; only the last 10 s are kept
            svc.emit("telemetry", tel(0.1 * k, k))
            clk.ns += NS // 10
        svc.emit("event", {"kind": "estop", "t": 30.0, "state": "ESTOP", "source": "zenoh put"})
        svc.emit("state", {"t": 30.0, "from": "RUNNING", "to": "ESTOP", "reason": "e-stop"})
        wait_until_sync(lambda: bb.counters["samples"] == 302)
        assert bb.counters["files"] == 0  # not before post_s
        for k in range(300, 305):
            svc.emit("telemetry", tel(0.1 * k, k))
            clk.ns += NS // 4
        wait_until_sync(lambda: bb.counters["files"] == 1)
    finally:
        bb.close()
    (path,) = bb.files
    assert path.name.startswith("blackbox-r1-") and path.name.endswith("-estop.mcap")
    with path.open("rb") as fh:
        reader = make_reader(fh)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert "estop" in meta["p3dx-rt"]["reasons"]
    rec = read_recording(path)
    seqs = [d["seq"] for d in rec.payloads("telemetry")]
    assert seqs[0] >= 199 and seqs[-1] == 304 and seqs == sorted(seqs)  # 10 s before, the aftermath after
    assert rec.payloads("events")[0]["kind"] == "estop" and rec.payloads("state")[0]["state"] == "ESTOP"
    assert not list(tmp_path.glob("bb/*.part"))


def test_a_flood_drops_samples_but_never_the_incident_and_never_blocks(tmp_path):
    bb, svc, clk = make(tmp_path, queue_max=16, post_s=0.0)
    try:
        t0 = time.perf_counter()
        for k in range(20_000):
            svc.emit("telemetry", tel(0.001 * k, k))
        svc.emit("event", {"kind": "deadline_escalation", "t": 1.0, "consecutive_misses": 3})
        per_call = (time.perf_counter() - t0) / 20_001
        assert per_call < 200e-6  # a put_nowait, not a write (generous: a loaded 2-core machine)
        # 20 000 samples into a 16-slot queue: the writer cannot keep up, so drops are counted
        # (how many depends on how fast its thread runs: only that every sample is accounted for)
        assert bb.counters["dropped"] > 0
        clk.ns += NS
        wait_until_sync(lambda: bb.counters["files"] == 1)
    finally:
        bb.close()
    assert "deadline_escalation" in bb.files[0].name


def test_memory_and_disk_are_bounded_and_triggers_coalesce(tmp_path):
    bb, svc, clk = make(tmp_path, post_s=0.0, max_buffer_bytes=64 * 1024, max_files=2, min_interval_s=5.0)
    try:
        for k in range(2000):
            svc.emit("telemetry", tel(0.01 * k, k))
            clk.ns += NS // 100
        wait_until_sync(lambda: bb.counters["samples"] == 2000)
        assert bb.buffer.bytes <= 64 * 1024 and bb.buffer.evicted > 0
        for _ in range(4):  # an e-stop put every second for 20 s: one file per 5 s at most
            for _ in range(5):
                svc.emit("event", {"kind": "estop", "t": 1.0, "source": "flood"})
                clk.ns += NS
                time.sleep(0.15)
        wait_until_sync(lambda: bb.counters["files"] >= 4)
        assert bb.counters["files"] <= 5
    finally:
        bb.close()
    assert len(list((tmp_path / "bb").glob("blackbox-*.mcap"))) == 2  # max_files
    assert bb.counters["deleted"] >= 2


def test_an_unwritable_directory_costs_a_counter_not_the_service(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    cfg = BlackboxConfig(enabled=True, directory=blocker / "bb", post_s=0.0)
    svc = FakeService()
    bb = BlackBox(cfg, "r1").attach(svc)
    try:
        svc.emit("telemetry", {"t": math.nan, "state": "nonsense"})  # not a record: counted, not raised
        svc.emit("event", {"kind": "fault", "t": 1.0, "reason": "link lost"})
        wait_until_sync(lambda: bb.counters["write_errors"] == 1)
    finally:
        bb.close()
    assert bb.counters["files"] == 0 and bb.counters["bad"] == 1


def test_typed_samples_are_written_as_the_bytes_the_dict_path_gave(tmp_path):
    """Telemetry and odometry arrive as the typed record and `RobotState` (never as dicts, which
    the box no longer asks for); what lands in the file is byte for byte the payload the old
    dict path (`payloads.telemetry_payload` / `odom_payload` of the listener dicts) made."""
    from p3dx_rt import schemas as S
    from p3dx_rt.payloads import odom_payload, telemetry_payload
    from p3dx_rt.services.runtime.telemetry import state_dict

    bb, svc, clk = make(tmp_path, post_s=0.0)
    st = RobotState(t=5.0, seq=9, x=0.4, y=-0.2, theta=3.0, v=0.2, omega=0.1, battery_v=12.4,
                    motors_enabled=True, bumpers_front=0b10, sonar=((2, 0.7), (5, 4.9)))  # fmt: skip
    tick = TickStats(k=9, t=5.01, trigger="sip", wake_lateness=0.001, sip_age=0.01, sip_seq=9,
                     compute=2e-4, write=3e-5, total=5e-4)  # fmt: skip
    rec = TelemetryRecord.build(
        tick,
        state="RUNNING",
        st=st,
        ref=RefSample(0.45, -0.1, -3.0, 0.2, 0.0, 0.1),
        out=None,
        command=(0.2, 0.1, 200, 6),
        misses=2,
        guard={"enabled": True, "limited": False, "v_max_fwd": 0.7},
    )
    try:
        assert svc.typed == {"telemetry", "odom"}
        svc.emit("telemetry", rec)
        svc.emit("odom", st)
        wait_until_sync(lambda: bb.counters["samples"] == 2)  # both in before the trigger
        svc.emit("event", {"kind": "estop", "t": 5.0, "source": "test"})
        clk.ns += NS
        wait_until_sync(lambda: bb.counters["files"] == 1)
    finally:
        bb.close()
    got: dict[str, bytes] = {}
    with bb.files[0].open("rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages():
            got[channel.topic.rsplit("/", 1)[-1]] = message.data
    as_before = {
        "telemetry": S.Telemetry.model_validate(S.sanitize(telemetry_payload("r1", rec.as_dict()))).to_json(),
        "odom": S.Odom.model_validate(S.sanitize(odom_payload("r1", state_dict(st)))).to_json(),
    }
    assert {k: got[k] for k in as_before} == as_before
    assert b'"heading_error_rad"' in got["telemetry"] and bb.counters["bad"] == 0


def test_config_refuses_nonsense():
    from p3dx_rt.config import ConfigError, load_config

    for bad in ({"keep_s": 0}, {"max_files": 0}, {"compression": "gzip"}, {"surprise": 1}):
        with pytest.raises(ConfigError):
            load_config(blackbox=bad)
    assert load_config(blackbox={"enabled": True, "directory": "/tmp/x"}).blackbox.enabled


async def test_real_service_estop_is_written_out(tmp_path, service):
    from support import free_port, wait_for

    from p3dx_rt.config import load_config
    from p3dx_rt.drivers import fake as fr
    from p3dx_rt.safety import ServiceState

    name = f"bb{free_port()}"
    fr.register(name, fr.FakeRobotServer(fr.FakeRobot(fr.FakeRobotConfig(seed=1))))
    config = load_config(
        port=f"fake://{name}",
        robot_id=name,
        loop={"period_s": 0.1},
        blackbox={"enabled": True, "directory": str(tmp_path / "bb"), "post_s": 0.3},
    )
    try:
        r = await service(config)
        assert r.svc.state is ServiceState.IDLE
        bb = BlackBox(config.blackbox, name).attach(r.svc)
        try:
            seen = {"telemetry": 0, "odom": 0}
            for kind in seen:
                r.svc.add_record_listener(kind, lambda _r, kind=kind: seen.__setitem__(kind, seen[kind] + 1))
            # every consumer here is typed: the service renders no per-tick or per-SIP dict at all
            assert not r.svc.telemetry._plain["telemetry"] and not r.svc.telemetry._plain["odom"]
            r.svc.arm()
            await wait_for(lambda: min(seen.values()) >= 6, timeout=5)  # history before the trigger
            r.svc.estop("test")
            await wait_for(lambda: bb.files, timeout=5, step=0.05)
        finally:
            await r.close()
            await asyncio.to_thread(bb.close)
    finally:
        fr.unregister(name)
    rec = read_recording(bb.files[0])
    assert len(rec.payloads("telemetry")) >= 5 and len(rec.payloads("odom")) >= 5
    assert any(e["kind"] == "estop" for e in rec.payloads("events"))
    assert rec.payloads("state")[-1]["state"] == "ESTOP"
