"""The issue's closed-loop case: R = 1 m, 0.2 rad/s, 90 s, payload 12 -> 16 kg, projected paper IC.

Reference numbers are the notes' independent implementation ("oracle"); see docs/controller.md.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from p3dx_rt.controller import ControllerConfig
from p3dx_rt.mapping import MappingConfig
from p3dx_rt.params import MassSchedule, RobotParams
from p3dx_rt.sim import SimConfig, SimResult, simulate
from p3dx_rt.trajectories import Circle


def issue_case(
    preset: str,
    plant: str = "torque",
    *,
    ic: object = "paper",
    mass: str = "12:16",
    mapping_cfg: MappingConfig | None = None,
    params: RobotParams | None = None,
    profile: str = "none",
    **overrides: object,
) -> SimResult:
    cfg = SimConfig(
        controller=ControllerConfig.preset(preset, **overrides),
        plant=plant,  # type: ignore[arg-type]
        trajectory=Circle(radius=1.0, omega=0.2, profile=profile),
        duration_s=90.0,
        mass=MassSchedule.parse(mass, 90.0),
        ic=ic,  # type: ignore[arg-type]
        mapping=mapping_cfg,
        params=params or RobotParams(),
    )
    return simulate(cfg)


def test_tuned_on_torque_plant_tracks_within_3mm() -> None:
    m = issue_case("tuned").metrics
    assert not m["diverged"]
    assert m["rms_position_error_m"] <= 0.003  # oracle: 2.59 mm
    assert m["rms_position_error_m"] == pytest.approx(0.00259, rel=0.1)
    assert m["settle_time_5cm_s"] <= 3.0 and m["settle_time_1cm_s"] <= 5.0  # oracle: 2.1 / 3.6 s
    assert m["peak_wheel_torque_nm"] < 2.5  # oracle: 1.86 N m in the first samples
    assert m["rms_heading_error_rad"] < math.radians(0.05)


def test_steady_state_floor_matches_centripetal_term() -> None:
    """e_ss ~ T^2 R omega^2 / 2, the acceleration model (4) ignores (1.8 mm here, 11 mm at 0.5 rad/s)."""
    r = issue_case("tuned", estimate_only=True)
    floor = 0.3**2 * 1.0 * 0.2**2 / 2.0
    assert r.metrics["rms_position_error_m"] == pytest.approx(floor, rel=0.1)  # oracle: 1.80 mm


def test_arcos_preset_on_arcos_plant_tracks_within_10mm() -> None:
    m = issue_case("arcos", "arcos").metrics
    assert not m["diverged"]
    assert m["rms_position_error_m"] <= 0.010  # oracle: 9.6 mm
    assert m["settle_time_5cm_s"] <= 10.0


def test_rvel_quantisation_costs_nothing_with_the_residual_carried() -> None:
    """Unquantised: the oracle's 3.3 mm. Plain rounding set a floor near 1 cm (oracle: 9.6 mm); with the
    rounding residual carried into the next command the integer VEL/RVEL run tracks as well."""
    m = issue_case("arcos", "arcos", mapping_cfg=MappingConfig(quantise=False)).metrics
    assert m["rms_position_error_m"] == pytest.approx(0.0033, rel=0.1)  # oracle: 3.3 mm
    q = issue_case("arcos", "arcos").metrics
    assert q["rms_position_error_m"] == pytest.approx(m["rms_position_error_m"], rel=0.1)


def test_paper_preset_diverges() -> None:
    """The printed constants (through the corrected equations) do not track: the run diverges early."""
    m = issue_case("paper").metrics
    assert m["diverged"] is True
    assert m["diverged_at_s"] < 15.0  # oracle: ~6.6 s
    assert m["robust_fraction_A"] > 0.95  # bound 0.4 << true |dA| of 8..18: the robust branch always wins


def test_paper_needs_all_three_fixes() -> None:
    """Keeping dT = 0.999, only rho = 0.5 + bounds 20/0.5 + kappa = 1.5 together converge (notes (c))."""
    fixed = issue_case("paper", rho_A=0.5, rho_P=0.5, dA_max=20.0, dP_max=0.5, kappa=1.5).metrics
    assert not fixed["diverged"] and fixed["rms_position_error_m"] < 0.003  # oracle: 2.6 mm
    for partial in (dict(rho_A=0.5, rho_P=0.5), dict(dA_max=20.0, dP_max=0.5), dict(kappa=1.5)):
        m = issue_case("paper", **partial).metrics
        assert m["diverged"] or m["rms_position_error_m"] > 0.05, partial


def test_printed_initial_state_cannot_be_tracked() -> None:
    """The unprojected IC keeps 0.4 m/s of sideslip for ever (model (1)): faster than the reference."""
    m = issue_case("tuned", ic="paper-raw").metrics
    assert m["rms_position_error_m"] > 0.1  # oracle: 262 mm


def test_kappa_one_fails_for_a_light_robot() -> None:
    """Heading loop on the ZOH plant: kappa = 1 is marginal, a robot lighter than nominal is lost."""
    bad = issue_case("tuned", mass="8", kappa=1.0).metrics
    good = issue_case("tuned", mass="8").metrics
    assert bad["diverged"] or bad["rms_position_error_m"] > 0.1
    assert good["rms_position_error_m"] < 0.003


def test_rls_off_is_the_better_arcos_default() -> None:
    """Measured choice for the arcos preset (docs/controller.md): RLS off beats RLS on.

    With the nominal mapping the estimator fits the servo's tracking ratio and makes tracking worse;
    with the estimated mapping pi^ runs into the projection floor and settling is slower.
    """
    off = issue_case("arcos", "arcos").metrics
    on_nominal = issue_case("arcos", "arcos", p0_A=10.0, p0_P=10.0).metrics
    on_est = issue_case("arcos", "arcos", p0_A=10.0, p0_P=10.0, mapping="estimated").metrics
    assert off["rms_position_error_m"] < on_nominal["rms_position_error_m"]
    assert off["settle_time_5cm_s"] < on_est["settle_time_5cm_s"]
    assert on_est["final_pi_hat"] < 0.1 * RobotParams().pi  # next to the 5 % floor: no information about the robot
    # torque-limited servos (0.15 N m per wheel binds during the 0.3 m/s^2 ramps): same ranking
    weak = RobotParams(max_wheel_torque_nm=0.15)
    off_w = issue_case("arcos", "arcos", params=weak).metrics
    on_w = issue_case("arcos", "arcos", params=weak, p0_A=10.0, p0_P=10.0).metrics
    assert off_w["peak_wheel_torque_nm"] == pytest.approx(0.15)
    assert off_w["rms_position_error_m"] <= 0.010
    assert off_w["rms_position_error_m"] < on_w["rms_position_error_m"]


def test_cli_writes_metrics_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "p3dx_rt.services.cli",
            "simulate",
            "--preset",
            "tuned",
            "--plant",
            "torque",
            "--trajectory",
            "circle",
            "--radius",
            "1",
            "--omega",
            "0.2",
            "--duration",
            "30",
            "--mass",
            "12:16",
            "--ic",
            "paper",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    for key in (
        "rms_position_error_m",
        "max_position_error_m",
        "rms_heading_error_rad",
        "settle_time_5cm_s",
        "settle_time_1cm_s",
        "peak_wheel_torque_nm",
        "diverged",
        "diverged_at_s",
        "config",
    ):
        assert key in metrics
    assert metrics["diverged"] is False and metrics["rms_position_error_m"] < 0.003
    assert metrics["config"]["mass"]["end_mass_kg"] == 16.0 and metrics["config"]["duration_s"] == 30.0
    for name in ("path.png", "errors.png", "estimates.png", "inputs.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    assert "RMS position error" in proc.stdout


def test_cli_diverged_run_exits_zero_and_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from p3dx_rt.services.cli import main

    out = tmp_path / "paper"
    argv = ["simulate", "--preset", "paper", "--profile", "none", "--duration", "30", "--out", str(out), "--dpi", "40"]
    rc = main(argv)  # the paper's reference as printed: its constants diverge
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["diverged"] is True and m["diverged_at_s"] is not None
    assert f"DIVERGED at t = {m['diverged_at_s']:.2f} s" in capsys.readouterr().out
    for name in ("path.png", "errors.png", "estimates.png", "inputs.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG", name
    # the series (and so the plots) stop at the divergence
    assert m["samples"] == round(m["diverged_at_s"] / 0.3)


@pytest.mark.parametrize(
    "argv",
    [
        ["--trajectory", "line", "--speed", "0.3", "--heading", "0.5", "--ic", "reference-rest"],
        ["--trajectory", "figure8", "--size", "1", "--period", "40", "--ic", "reference-rest"],
        ["--trajectory", "velocity", "--v", "0.2", "--w", "0.1", "--ic", "reference"],
        ["--plant", "arcos", "--preset", "arcos", "--mass", "10", "--T", "0.2"],
    ],
)
def test_cli_trajectory_options(tmp_path: Path, argv: list[str]) -> None:
    from p3dx_rt.services.cli import main

    rc = main(["simulate", *argv, "--duration", "10", "--out", str(tmp_path), "--no-plots", "--quiet"])
    assert rc == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["diverged"] is False


def test_cli_waypoints_file(tmp_path: Path) -> None:
    from p3dx_rt.services.cli import main

    pts = tmp_path / "pts.json"
    pts.write_text(json.dumps([[0, 0], [1, 0.5], [2, 0]]))
    assert (
        main(
            [
                "simulate",
                "--trajectory",
                "waypoints",
                "--waypoints",
                str(pts),
                "--speed",
                "0.25",
                "--ic",
                "reference-rest",
                "--duration",
                "12",
                "--out",
                str(tmp_path / "a"),
                "--no-plots",
                "--quiet",
            ]
        )
        == 0
    )
    m = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert m["config"]["trajectory"]["speed"] == 0.25
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"type": "circle", "radius": 0.5, "omega": 0.3}))
    assert (
        main(
            [
                "simulate",
                "--trajectory",
                "waypoints",
                "--waypoints",
                str(spec),
                "--duration",
                "6",
                "--out",
                str(tmp_path / "b"),
                "--no-plots",
                "--quiet",
            ]
        )
        == 0
    )
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["config"]["trajectory"]["radius"] == 0.5


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--set", "mu=1.5"], "mu"),
        (["--set", "kappa"], "NAME=VALUE"),
        (["--mass", "heavy"], "mass schedule"),
        (["--ic", "1,2"], "ic"),
        (["--trajectory", "waypoints"], "--waypoints"),
        (["--radius", "-1"], "radius"),
        (["--T", "0.01"], "T"),
        (["--dpi", "0"], "--dpi"),
    ],
)
def test_cli_bad_input_is_a_clear_error(
    tmp_path: Path, argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from p3dx_rt.services.cli import main

    out = tmp_path / "never"
    rc = main(["simulate", *argv, "--duration", "5", "--out", str(out)])
    assert rc == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()  # nothing written


def test_progress_is_plain_text_when_not_a_terminal(capsys: pytest.CaptureFixture[str]) -> None:
    from p3dx_rt.services.cli.cmd_simulate import _Progress

    quiet = _Progress(enabled=True, delay_s=3600.0)  # short runs show nothing
    for f in (0.0, 0.5, 1.0):
        quiet(f)
    assert capsys.readouterr().out == ""
    shown = _Progress(enabled=True, delay_s=0.0)
    for i in range(11):
        shown(i / 10)
    shown.close()
    lines = capsys.readouterr().out.splitlines()
    assert lines == ["simulating: 0%", "simulating: 30%", "simulating: 50%", "simulating: 80%", "simulating: 100%"]
