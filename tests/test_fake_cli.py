"""``p3dx-rt fake-robot`` with a world: --listen defaults, --map/--start/--truth-log and --control, as a process."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from types import SimpleNamespace

import pytest

from p3dx_rt.arcos import commands as C
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig
from p3dx_rt.services.cli.cmd_fake_robot import _listen_address, apply_control


def test_listen_without_a_port_defaults_to_8101_and_bad_urls_are_refused() -> None:
    assert _listen_address("tcp://127.0.0.1") == ("127.0.0.1", 8101)
    assert _listen_address("tcp://localhost:0") == ("localhost", 0)
    for bad in ("tcp://h:port", "udp://h:1", "tcp://", "tcp://h:1/x"):
        with pytest.raises(ValueError, match="tcp://HOST"):
            _listen_address(bad)


def test_control_lines_move_obstacles_and_bad_lines_change_nothing() -> None:
    robot = FakeRobot(FakeRobotConfig())
    assert apply_control(robot, '{"box": "b1", "at": [1000, -200, 1400, 200]}').startswith("box b1")
    assert len(robot.world.segments) == 4
    for bad in (
        "nope",
        '{"box": "b2"}',
        '{"box": "b2", "at": [1, 2, 3]}',
        '{"box": "b2", "at": [1, 2, 3, "x"]}',
        '{"box": "b2", "at": [0, 0, 0, 5]}',
        "[1, 2]",
        '{"remove": "b1", "extra": 1}',
    ):
        with pytest.raises(ValueError):
            apply_control(robot, bad)
    assert list(robot.world.obstacles) == ["b1"]
    assert apply_control(robot, '{"remove": "b1"}') == "removed b1" and not robot.world.segments
    assert "no obstacle" in apply_control(SimpleNamespace(world=robot.world), '{"remove": "b1"}')


def test_process_with_map_start_truth_log_and_control(tmp_path) -> None:
    truth, control = tmp_path / "truth.jsonl", tmp_path / "control.jsonl"
    control.write_text("")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "p3dx_rt.services.cli",
            "fake-robot",
            "--listen",
            "tcp://127.0.0.1:0",
            "--map",
            "corridor",
            "--start",
            "500",
            "0",
            "0",
            "--truth-log",
            str(truth),
            "--control",
            str(control),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        url = proc.stdout.readline().strip()  # type: ignore[union-attr]
        host, port = url.removeprefix("tcp://").rsplit(":", 1)
        with socket.create_connection((host, int(port)), timeout=5) as s:
            for pkt in (C.sync(0), C.sync(1), C.sync(2), C.open_(1), C.enable(1), C.vel(300)):
                s.sendall(pkt)
                time.sleep(0.05)
            with control.open("a") as f:
                f.write('{"box": "ahead", "at": [1200, -300, 1500, 300]}\nnot json\n')
            deadline = time.monotonic() + 15
            rec = {}
            while time.monotonic() < deadline:
                s.sendall(C.pulse())
                time.sleep(0.2)
                lines = truth.read_text().splitlines() if truth.exists() else []
                if lines:
                    rec = json.loads(lines[-1])
                    if rec["contact"]:
                        break
            assert rec.get("contact") is True and rec["bumpers_front"]  # stopped by the box from --control
            assert rec["x_m"] == pytest.approx(1.2 - 0.1775, abs=0.005)  # front at the box, map frame
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0
    assert "control: box ahead" in err and "control: ignored" in err
