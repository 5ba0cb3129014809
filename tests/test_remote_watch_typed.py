"""`RemoteRobot.watch` and the `client watch` dashboard's subscriptions, over a real Zenoh pair:
each sample is parsed once into its schema model and read by field; a sample that is not its key's
message is counted and changes nothing (not the state, not the latest telemetry, not the events)."""

from __future__ import annotations

import threading
import time

from support import wait_until_sync

from p3dx_rt import schemas as S
from p3dx_rt.services.remote.client import RemoteRobot
from p3dx_rt.services.remote.watch import _Latest

FORGED = (
    ("state", b'{"state": "ESTOP", "previous": "RUNNING"}'),  # no robot id, no time
    ("telemetry", b"{not json"),
    ("telemetry", b'{"robot_id": "w1", "t": 1.0, "state": "SPINNING"}'),  # not a state name
    ("events", b'{"robot_id": "w1", "t": 1.0, "kind": "estop", "surprise": 1}'),  # unknown field
)


def _telemetry(seq: int) -> bytes:
    return S.Telemetry(
        robot_id="w1",
        t=float(seq),
        seq=seq,
        state="RUNNING",
        pose=S.Pose(x=0.1 * seq, y=0.0, theta=0.0),
        position_error_m=0.01,
        heading_error_rad=-0.02,
    ).to_json()


def test_remote_watch_keeps_parsed_samples_and_counts_the_rest(zenoh_pair) -> None:
    robot, client = zenoh_pair
    remote = RemoteRobot(client, "w1")
    seen: list[tuple[str, object]] = []
    lock, arrived = threading.Lock(), threading.Event()

    def on_sample(kind: str, msg: object) -> None:
        with lock:
            seen.append((kind, msg))
        arrived.set()

    live = remote.watch(on_sample)
    try:
        put = robot.declare_publisher("p3dx/w1/telemetry")
        deadline = time.monotonic() + 5
        while live.telemetry is None:  # the subscription is up once a sample arrives
            assert time.monotonic() < deadline, "no telemetry through the pair"
            put.put(_telemetry(1))
            arrived.wait(0.05)
        for kind, data in FORGED:
            robot.put(f"p3dx/w1/{kind}", data)
        robot.put("p3dx/w1/events", S.Event(robot_id="w1", t=2.0, kind="info", message="real").to_json())
        put.put(_telemetry(7))
        wait_until_sync(lambda: live.invalid == len(FORGED) and live.telemetry is not None and live.telemetry.seq == 7)
        wait_until_sync(lambda: bool(live.events))
        tel = live.telemetry
        assert isinstance(tel, S.Telemetry) and tel.heading_error_rad == -0.02 and tel.pose is not None
        assert live.state == "RUNNING"  # the forged ESTOP and SPINNING changed nothing
        assert [e.message for e in live.events] == ["real"]
        with lock:
            kinds = {k for k, _ in seen}
            assert kinds == {"telemetry", "events"}
            assert all(isinstance(m, (S.Telemetry, S.Event)) for _, m in seen)
    finally:
        remote.close()


def test_the_dashboard_feed_parses_once_and_counts_the_rest(zenoh_pair) -> None:
    robot, client = zenoh_pair
    latest = _Latest()
    subs = [client.declare_subscriber(f"p3dx/*/{k}", latest.on(k)) for k in ("telemetry", "state", "events")]
    try:
        deadline = time.monotonic() + 5
        while "w1" not in latest.telemetry:
            assert time.monotonic() < deadline, "no telemetry through the pair"
            robot.put("p3dx/w1/telemetry", _telemetry(1))
            latest.changed.wait(0.05)
        for kind, data in FORGED:
            robot.put(f"p3dx/w1/{kind}", data)
        robot.put("p3dx/w1/telemetry", _telemetry(9))
        wait_until_sync(lambda: latest.invalid == len(FORGED) and latest.telemetry["w1"].seq == 9)
        assert latest.state == {"w1": "RUNNING"} and not latest.events
        assert latest.telemetry["w1"].position_error_m == 0.01
    finally:
        for s in subs:
            s.undeclare()
