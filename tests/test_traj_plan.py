"""Previewing a plan: the pure description, the `plan` subcommand, `simulate --dry-run` and its help."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from p3dx_rt.services.cli import main
from p3dx_rt.trajectories import Circle, Line, ProfileLimits, StartPose, Waypoints, describe_plan, plan, segments


@pytest.mark.parametrize(
    "start,kinds",
    [
        (StartPose(0.0, 0.0, 0.0), ["path"]),  # on the path's start
        (StartPose(-0.5, 0.0, 0.0), ["drive", "path"]),  # 0.5 m behind, facing along it
        (StartPose(0.0, -0.3, 0.0), ["turn", "drive", "turn", "path"]),  # 0.3 m beside
        (StartPose(0.0, 0.0, math.pi), ["turn", "path"]),  # facing away
        (StartPose(0.0, 0.0, 0.0, 0.3), ["brake", "turn", "drive", "turn", "path"]),  # moving: brake first
    ],
)
def test_approach_is_turn_drive_turn_and_the_duration_adds_up(start: StartPose, kinds: list[str]) -> None:
    spec = Line(speed=0.3, length=1.0)
    d = describe_plan(spec, ProfileLimits(), start)
    assert [s["kind"] for s in d["segments"]] == kinds
    assert d["duration_s"] == pytest.approx(sum(s["duration_s"] for s in d["segments"]))
    assert d["duration_s"] == pytest.approx(plan(spec, start).duration)
    for n, f in (("speed", "max_speed_m_s"), ("accel", "max_accel_m_s2"), ("turn_rate", "max_turn_rate_rad_s")):
        assert d["peaks"][n] <= getattr(ProfileLimits(), f) * 1.02, n


def test_a_turn_in_place_keeps_the_position_and_stays_inside_the_turn_limits() -> None:
    lim = ProfileLimits(max_turn_rate_rad_s=1.0, max_turn_accel_rad_s2=0.8)
    traj = plan(Line(speed=0.2, length=1.0), StartPose(0.0, 0.0, math.pi), lim)
    t_turn = traj.approach_s
    import numpy as np

    rows = traj.sample_many(np.arange(0.0, t_turn, 0.01), unwrap=True)
    assert np.allclose(rows[:, 0:2], 0.0) and np.allclose(rows[:, 3:5], 0.0)
    assert np.abs(rows[:, 5]).max() <= 1.0 + 1e-9
    assert abs(rows[-1, 2] - rows[0, 2]) == pytest.approx(math.pi, abs=0.02)


def test_slowed_path_says_which_limit_and_by_how_much() -> None:
    spec = Circle(radius=1.0, omega=1.0)  # 1 m/s: over the 0.75 m/s limit
    d = describe_plan(spec, ProfileLimits())
    assert d["slowed"]["limit"] == "speed" and d["slowed"]["scale"] == pytest.approx(0.75, rel=1e-3)
    assert d["time_scale"] <= 0.75 + 1e-6 and "speed" in d["binding"]
    assert describe_plan(Circle(), ProfileLimits())["slowed"] is None


def test_profile_none_is_the_nominal_reference_unplanned() -> None:
    d = describe_plan(Circle(profile="none"), ProfileLimits(), StartPose(0.33, 0.33, 0.45))
    assert [s["kind"] for s in d["segments"]] == ["path"] and d["approach_s"] == 0.0


def test_plan_subcommand_prints_segments_and_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pts = tmp_path / "pts.json"
    pts.write_text(json.dumps([[-0.8, 0.0], [-0.8, 0.8]]))
    assert main(["plan", "--trajectory", "waypoints", "--waypoints", str(pts), "--pose", "0", "0", "0"]) == 0
    out = capsys.readouterr().out
    assert "turn" in out and "drive" in out and "limits that bind" in out
    assert main(["plan", "--trajectory", "circle", "--omega", "1", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["slowed"]["limit"] == "speed"
    assert main(["plan", "--trajectory", "circle", "--radius", "-1"]) == 2
    assert "radius" in capsys.readouterr().err


def test_simulate_dry_run_prints_the_plan_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sim"
    assert main(["simulate", "--dry-run", "--out", str(out)]) == 0
    assert "approach" in capsys.readouterr().out and not out.exists()


FLAGS = ("-h", "--help", "--waypoints", "--no-plots", "--quiet", "--dry-run")  # on/off switches, or required


def test_simulate_help_shows_every_default(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    entries: dict[str, str] = {}
    name = ""
    for line in capsys.readouterr().out.splitlines():
        if line.startswith("  -"):
            name = line.split()[0].rstrip(",")
            entries[name] = line
        elif name and line.startswith("    "):
            entries[name] += " " + line.strip()
    missing = [n for n, text in entries.items() if n not in FLAGS and "default" not in text]
    assert not missing  # every option says what it does when left out
    assert {"--period", "--size", "--ic"} <= set(entries)


def test_waypoints_cap_the_approach_speed() -> None:
    d = describe_plan(Waypoints(points=[(-0.8, 0.0), (-0.8, 0.8)], speed=0.2), ProfileLimits(), StartPose(0, 0, 0))
    drive = next(s for s in d["segments"] if s["kind"] == "drive")
    assert drive["peak_speed_m_s"] <= 0.2 + 1e-9


def test_a_tight_corner_is_slowed_there_and_the_straights_keep_their_speed() -> None:
    import numpy as np

    spec = Waypoints(points=[(0.0, 0.0), (2.0, 0.0), (2.0, 0.3), (0.0, 0.3)], speed=0.6)
    lim = ProfileLimits(max_turn_rate_rad_s=math.radians(100.0))
    traj = plan(spec, None, lim)
    d = describe_plan(spec, lim)
    assert d["time_scale"] < 0.8 and d["slowed"]["limit"] in ("turn_rate", "turn_accel")
    assert d["peaks"]["speed"] >= 0.95 * 0.6  # the straights at the nominal cruise, not the corner's pace
    for n, f in (("speed", "max_speed_m_s"), ("accel", "max_accel_m_s2"), ("turn_rate", "max_turn_rate_rad_s")):
        assert d["peaks"][n] <= getattr(lim.capped(max_speed_m_s=0.6, max_accel_m_s2=0.3), f) * 1.02, n
    assert d["peaks"]["turn_accel"] <= lim.max_turn_accel_rad_s2 * 1.02
    # where: the slowest stretch is at the corners (x near 2), and it is listed with its times
    rows = traj.sample_many(np.arange(0.0, traj.duration, 0.02))
    speed = np.hypot(rows[:, 3], rows[:, 4])
    inner = (rows[:, 0] > 0.5) & (rows[:, 1] < 0.15)
    assert rows[inner][np.argmin(speed[inner]), 0] > 1.6
    (stretch,) = [s for s in traj.slowed if s["from_s"] < traj.duration / 2 < s["to_s"]] or [traj.slowed[0]]
    assert 0.0 < stretch["from_s"] < stretch["to_s"] < traj.duration
    uniform = Waypoints(points=spec.points, speed=spec.speed)
    from p3dx_rt.trajectories import ProfiledTrajectory

    slow_all = ProfiledTrajectory(uniform.nominal(), uniform.profile_limits(lim))
    assert traj.duration < slow_all.duration  # slowing only the corner is faster than slowing everything


def test_only_an_undrivable_geometry_is_refused_and_the_refusal_says_what_would_fix_it() -> None:
    from p3dx_rt.safety import CommandRejected, SafetyLimits
    from p3dx_rt.services.runtime.trajectory_prep import prepare_trajectory

    lim = SafetyLimits()
    # a 1 cm zigzag at 2 m/s: its corners need 0.4 % of the nominal pace
    tight = {"type": "waypoints", "points": [[0, 0], [0.01, 0], [0.01, 0.01], [0, 0.01]], "speed": 2.0}
    with pytest.raises(CommandRejected, match="widen its tightest turn"):
        prepare_trajectory(tight, lim)
    # 2 m/s is over the 0.75 m/s limit: slowed, not refused, unless the unramped reference is asked for
    fast = {"type": "circle", "radius": 2.0, "omega": 1.0}
    prep = prepare_trajectory(fast, lim)
    info = prep.plan_info(None)
    assert info is not None and info["slowed"]["limit"] == "speed" and info["time_scale"] <= 0.375 + 1e-6
    with pytest.raises(CommandRejected, match=r"speed 2\.000 m/s .*profile 'smooth' slows"):
        prepare_trajectory(fast | {"profile": "none"}, lim)


@pytest.mark.parametrize("plant", ["torque", "arcos"])
def test_the_planned_duration_is_what_the_simulated_run_takes(plant: str) -> None:
    from p3dx_rt.controller import ControllerConfig
    from p3dx_rt.params import MassSchedule
    from p3dx_rt.sim import SimConfig, planned_sampler, simulate

    spec = Waypoints(points=[(-0.8, 0.0), (-0.8, 0.8)], speed=0.3)
    ic = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    cfg = SimConfig(
        controller=ControllerConfig.preset("tuned" if plant == "torque" else "arcos"),
        plant=plant,  # type: ignore[arg-type]
        trajectory=spec,
        duration_s=25.0,
        mass=MassSchedule.constant(12.0),
        ic=ic,
    )
    planned = planned_sampler(cfg, ic).duration
    m = simulate(cfg).metrics
    assert m["trajectory_end_s"] == pytest.approx(planned)
    assert planned + m["time_to_rest_s"] <= 1.05 * planned  # at rest within 5 % of what was said
    assert m["end_position_error_m"] <= 0.01
    assert planned <= 20.0


def test_the_first_tick_adds_only_the_approach_to_the_path_profiled_off_the_loop() -> None:
    from types import SimpleNamespace

    from p3dx_rt.safety import SafetyLimits
    from p3dx_rt.services.runtime.trajectory_prep import _Trajectory, prepare_trajectory

    lim = SafetyLimits()
    prep = prepare_trajectory({"type": "waypoints", "points": [[-0.8, 0], [-0.8, 0.8]], "speed": 0.3}, lim)
    traj = _Trajectory(prep.spec, prep.built, 0, None)
    st = SimpleNamespace(x=0.0, y=0.0, theta=0.0, v=0.0)
    traj.plan_from(st, lim)
    assert traj.built.path is prep.built  # the same profiled path, not planned again on the loop
    assert [s.kind for s in segments(traj.built)] == [
        "turn",
        "drive",
        "turn",
        "path",
    ]
    info = prep.plan_info(st)
    assert info is not None and traj.duration == pytest.approx(info["duration_s"])  # the reply's duration


def test_a_non_finite_start_pose_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match="start pose must be finite"):
        plan(Line(), StartPose(math.nan, 0.0, 0.0))
    assert main(["plan", "--pose", "nan", "0", "0"]) == 2
    assert "finite" in capsys.readouterr().err


def test_a_very_long_path_is_planned_and_previewed_quickly() -> None:
    """A remote client may send the longest line the spec allows: planning must stay cheap."""
    import time

    t0 = time.perf_counter()
    spec = Line(length=1.0e5, speed=0.01)  # 10^7 s of nominal travel
    d = describe_plan(spec, ProfileLimits(), StartPose(0.0, 0.0, 0.0))
    assert d["duration_s"] == pytest.approx(1.0e7, rel=1e-3)
    assert time.perf_counter() - t0 < 5.0


def test_a_robot_rolling_back_is_braked_first() -> None:
    d = describe_plan(Line(speed=0.3, length=1.0), ProfileLimits(), StartPose(-0.5, 0.0, 0.0, -0.3))
    assert [s["kind"] for s in d["segments"]][0] == "brake"
    brake = d["segments"][0]
    assert brake["from_speed_m_s"] == -0.3 and brake["distance_m"] < 0  # it rolls on backwards while braking
