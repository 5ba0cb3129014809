"""`p3dx-rt client` pieces that need no robot: trajectory placement, plotting a recording, parsing."""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys

import pytest

from p3dx_rt import schemas as S
from p3dx_rt.services.cli import build_parser
from p3dx_rt.services.cli import cmd_client as cc
from p3dx_rt.trajectories import build, parse_trajectory


def parse(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(["client", *argv])


def status_at(x: float, y: float, th: float) -> dict:
    return {"state": "READY", "service": {"pose": {"x": x, "y": y, "theta": th}}}


POSES = [(0.0, 0.0, 0.0), (1.5, -2.0, 2.5), (-0.3, 0.7, -1.2)]


@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize(
    "argv",
    [
        ["circle"],
        ["circle", "--direction", "cw", "--radius", "0.5"],
        ["line"],
        ["figure8"],
        ["figure8", "--shape", "bernoulli", "--period", "80"],
    ],
)
def test_trajectories_start_where_the_robot_stands(pose, argv):
    args = parse(*argv)
    spec = cc.build_spec(args, status_at(*pose))
    # what the client sends passes the wire schema ...
    cmd = S.parse_payload(S.TrajectoryCommand, json.dumps({"schema_version": 1, "owner": "o", "trajectory": spec}))
    # ... and starts at the robot's pose, heading its way (no jump for the controller)
    r0 = build(cmd.trajectory).sample(0.0)
    assert math.hypot(r0.x - pose[0], r0.y - pose[1]) < 1e-6
    assert abs(math.remainder(r0.theta - pose[2], 2 * math.pi)) < 1e-6


def test_waypoints_file_prepends_the_current_position(tmp_path):
    f = tmp_path / "wp.json"
    f.write_text(json.dumps({"points": [[2, 0], [2, 2]], "speed": 0.25}))
    spec = cc.build_spec(parse("waypoints", str(f)), status_at(0.5, 0.5, 0.0))
    assert spec["points"] == [[0.5, 0.5], [2, 0], [2, 2]] and spec["speed"] == 0.25
    parse_trajectory(spec)
    spec = cc.build_spec(parse("waypoints", str(f), "--absolute"), status_at(0.5, 0.5, 0.0))
    assert spec["points"] == [[2, 0], [2, 2]]


def test_start_takes_any_spec_as_json_text_or_file(tmp_path):
    spec = cc.build_spec(parse("start", '{"type": "line", "speed": 0.1, "length": 2}'), None)
    assert parse_trajectory(spec).type == "line"
    f = tmp_path / "s.json"
    f.write_text('{"type": "velocity", "v": 0.1}')
    assert cc.build_spec(parse("start", str(f)), None)["type"] == "velocity"


def test_plot_a_recording(tmp_path):
    rec = tmp_path / "run.jsonl"
    lines = []
    for k in range(60):
        t = 0.1 * k
        ref = {"x": math.cos(0.2 * t), "y": math.sin(0.2 * t), "theta": 0.2 * t + math.pi / 2}
        pose = {"x": ref["x"] + 0.01, "y": ref["y"], "theta": ref["theta"] + 0.01}
        tel = S.Telemetry(
            robot_id="r1",
            t=t,
            seq=k,
            state="RUNNING",
            pose=pose,
            reference=ref,
            position_error_m=0.01,
            heading_error_rad=0.01,
        )
        lines.append(json.dumps({"t_rx": t, "key": "p3dx/r1/telemetry", "payload": json.loads(tel.to_json())}))
    lines.insert(5, "not json")  # a torn line is skipped
    lines.append(json.dumps({"t_rx": 9, "key": "p3dx/r1/state", "payload": {"state": "READY"}}))
    rec.write_text("\n".join(lines) + "\n")
    assert len(cc.load_recording(rec)) == 60
    out = subprocess.run(
        [sys.executable, "-m", "p3dx_rt.services.cli", "client", "plot", str(rec)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    png = rec.with_suffix(".png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "RMS position error 10.0 mm" in out.stdout


def test_plot_without_telemetry_is_a_usage_error(tmp_path):
    rec = tmp_path / "empty.jsonl"
    rec.write_text("")
    out = subprocess.run(
        [sys.executable, "-m", "p3dx_rt.services.cli", "client", "plot", str(rec)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "no telemetry" in out.stderr


def test_bad_ids_are_refused_before_connecting():
    out = subprocess.run(
        [sys.executable, "-m", "p3dx_rt.services.cli", "client", "--robot", "a/b", "status"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "--robot" in out.stderr


def test_teleop_keys():
    v, w = 0.0, 0.0
    for k in ["up", "up", "left"]:
        v, w = cc._apply_key(k, v, w)
    assert (v, w) == (0.1, 0.1)
    assert cc._apply_key("space", v, w) == (0.0, 0.0)
    assert cc._apply_key(None, 0.3, -0.2) == (0.3, -0.2)


def test_wildcard_robot_only_for_watch():
    out = subprocess.run(
        [sys.executable, "-m", "p3dx_rt.services.cli", "client", "--robot", "*", "estop"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "only for watch" in out.stderr


def test_heartbeat_period_follows_the_service_lease():
    st = {"service": {"config": {"timeouts": {"lease_s": 0.4}}}}
    assert cc._heartbeat_period(0.2, st) == pytest.approx(0.1)
    assert cc._heartbeat_period(0.2, {"service": {"config": {"timeouts": {"lease_s": 5.0}}}}) == 0.2
    assert cc._heartbeat_period(0.2, None) == 0.2
