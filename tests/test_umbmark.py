"""UMBmark maths against hand-computed cases, the exact square kinematics, and the fake robot."""

from __future__ import annotations

import math

import pytest

from p3dx_rt.services.cli import cmd_calibrate as cal
from p3dx_rt.umbmark import (
    OdometryCalibration,
    RunError,
    arcos_parameters,
    borenstein,
    centre_of_gravity,
    e_max_syst,
    run_error,
    square_error,
)

NOMINAL = OdometryCalibration(ticks_mm=128, drift_factor=0, rev_count=25133)


def hand_case() -> list[RunError]:
    # two runs per direction averaging to cw (-0.2, -0.3), ccw (0.1, -0.1)
    return [
        RunError("cw", -0.25, -0.3),
        RunError("cw", -0.15, -0.3),
        RunError("ccw", 0.1, -0.05),
        RunError("ccw", 0.1, -0.15),
    ]


def test_centre_of_gravity_and_e_max_by_hand() -> None:
    errs = hand_case()
    assert centre_of_gravity(errs, "cw") == pytest.approx((-0.2, -0.3))
    assert centre_of_gravity(errs, "ccw") == pytest.approx((0.1, -0.1))
    assert e_max_syst(errs) == pytest.approx(math.sqrt(0.04 + 0.09))  # r_cw = 0.3606 > r_ccw = 0.1414


def test_borenstein_corrections_by_hand() -> None:
    # L = 4 m, b = 0.5 m. alpha = mean((-0.2+0.1)/-16, (-0.3+0.1)/-16) = mean(0.00625, 0.0125) = 0.009375
    # beta = mean((-0.2-0.1)/-16, (-0.3-0.1)/-16) = mean(0.01875, 0.025) = 0.021875
    # R = 2/sin(0.0109375) = 182.8607; E_d = (R+0.25)/(R-0.25) = 1.0027381; E_b = (pi/2)/(pi/2-alpha) = 1.0060041
    c = borenstein(hand_case(), 4.0, 0.5)
    assert c.alpha_rad == pytest.approx(0.009375)
    assert c.beta_rad == pytest.approx(0.021875)
    assert c.radius_m == pytest.approx(182.8607, rel=1e-6)
    assert c.e_d == pytest.approx(1.0027381, rel=1e-7)
    assert c.e_b == pytest.approx(1.0060041, rel=1e-7)
    # c_R = 2 E_d/(E_d+1) = 1.0013672: TicksMM 128/c_R = 127.83 -> 128,
    # DriftFactor 8192 (1/E_d - 1) = -22.37 -> -22, RevCount 25133 E_b/c_R = 25249.4 -> 25249
    new = arcos_parameters(c, NOMINAL)
    assert (new.ticks_mm, new.drift_factor, new.rev_count) == (128, -22, 25249)


def test_existing_drift_factor_is_composed_not_replaced() -> None:
    c = borenstein(hand_case(), 4.0, 0.5)
    new = arcos_parameters(c, NOMINAL.model_copy(update={"drift_factor": 100}))
    assert new.drift_factor == round(8192 * ((1 + 100 / 8192) / c.e_d - 1))


@pytest.mark.parametrize(("f", "e"), [(0.01, 0.0), (0.0, 0.02), (0.01, 0.02), (-0.01, -0.03)])
def test_formulas_recover_the_exact_kinematics(f: float, e: float) -> None:
    e_d, e_b = (1 + f / 2) / (1 - f / 2), 1 + e
    errs = [RunError(d, *square_error(2.0, d, e_d, e_b, 0.5)) for d in ("cw", "ccw")]
    c = borenstein(errs, 2.0, 0.5)
    assert c.e_d == pytest.approx(e_d, abs=5e-4)
    assert c.e_b == pytest.approx(e_b, abs=2e-3)
    after = [RunError(d, *square_error(2.0, d, e_d / c.e_d, e_b / c.e_b, 0.5)) for d in ("cw", "ccw")]
    assert e_max_syst(after) < e_max_syst(errs) / 15


def test_signs_type_a_is_symmetric_type_b_is_not() -> None:
    a = [RunError(d, *square_error(2.0, d, 1.0, 1.02, 0.5)) for d in ("cw", "ccw")]
    assert a[0].x == pytest.approx(a[1].x) and a[0].y == pytest.approx(-a[1].y)
    c = borenstein(a, 2.0, 0.5)
    assert c.alpha_rad > 0 and abs(c.beta_rad) < 1e-9  # wider wheelbase: under-rotates
    b = borenstein([RunError(d, *square_error(2.0, d, 1.01, 1.0, 0.5)) for d in ("cw", "ccw")], 2.0, 0.5)
    assert b.beta_rad > 0 and abs(b.alpha_rad) < 2e-3  # bigger right wheel: legs curve left


def test_run_error_uses_each_start_frame() -> None:
    # odometry frame rotated by 90 deg against the world; the robot truly ends 10 mm left of the start
    e = run_error("cw", (1.0, 1.0, math.pi / 2), (1.0, 1.0, math.pi / 2), (5.0, 0.0, 0.0), (5.0, 0.01, 0.0))
    assert (e.x, e.y) == pytest.approx((0.0, 0.01))
    with pytest.raises(ValueError, match="direction"):
        run_error("left", (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0))


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="no ccw runs"):
        borenstein([RunError("cw", 0.0, 0.0)], 2.0, 0.5)
    with pytest.raises(ValueError, match="small-angle"):
        borenstein([RunError("cw", 3.0, 0.0), RunError("ccw", 3.0, 0.0)], 2.0, 0.5)  # metres, typed as mm?
    with pytest.raises(ValueError, match="positive"):
        borenstein(hand_case(), 0.0, 0.5)
    with pytest.raises(ValueError, match="out-of-range"):
        arcos_parameters(borenstein(hand_case(), 4.0, 0.5), NOMINAL.model_copy(update={"rev_count": 65535}))


def _umbmark(seed: int, runs: int = 2, apply: bool = True, **opts: float) -> dict:
    q = "&".join(f"{k}={v}" for k, v in {"seed": seed, **opts}.items())

    async def main() -> dict:
        import asyncio

        loop = asyncio.get_running_loop()
        return await cal.umbmark(
            f"fake://?{q}",
            side=2.0,
            runs=runs,
            truth_kind="fake",
            apply=apply,
            speed=0.3,
            turn_speed=40.0,
            clock=loop.time,
            log=lambda s: None,
        )

    return cal.run_virtual(main)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fake_calibration_cuts_e_max_at_least_five_fold(seed: int) -> None:
    r = _umbmark(seed, wheel_diameter_mismatch=0.01, wheelbase_error=0.02, odom_noise=0.003)
    assert r["e_max_before_mm"] > 200
    assert r["e_max_after_mm"] * 5 <= r["e_max_before_mm"]
    assert r["drift_factor"] < 0 and r["rev_count"] > 25133  # bigger right wheel, wider true wheelbase


def test_a_calibrated_fake_is_left_alone() -> None:
    r = _umbmark(1, runs=1, apply=False)
    assert r["e_max_before_mm"] < 10 and r["e_max_after_mm"] is None
    assert abs(r["drift_factor"]) <= 3 and abs(r["rev_count"] - 25133) <= 30 and r["ticks_mm"] == 128


def test_operator_truth_reprompts_on_typos_and_quits_cleanly() -> None:
    answers = iter(["", "twelve", "99999 0", "0 0", "q"])
    asked: list[str] = []

    def ask(prompt: str) -> str:
        asked.append(prompt)
        return next(answers)

    import io

    out = io.StringIO()

    async def main() -> None:
        import asyncio

        loop = asyncio.get_running_loop()
        await cal.umbmark(
            "fake://?seed=1",
            side=1.0,
            runs=1,
            truth_kind="operator",
            apply=False,
            speed=0.3,
            turn_speed=40.0,
            clock=loop.time,
            log=lambda s: None,
            operator=cal.OperatorTruth(ask=ask, out=out),
        )

    with pytest.raises(cal.CalibrationError, match="operator"):
        cal.run_virtual(main)
    text = out.getvalue()
    assert "believes it ended" in text and "two numbers" in text and "typo" in text
    assert len(asked) == 5


@pytest.mark.parametrize("argv", [["--size", "0"], ["--runs", "0"], ["--speed", "5"], ["--size", "nan"]])
def test_cli_refuses_bad_options_before_connecting(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    from p3dx_rt.services.cli import main

    assert main(["calibrate", "umbmark", "--port", "fake://", *argv]) == 2
    assert "error" in capsys.readouterr().err


def test_cli_fake_truth_needs_an_in_process_fake(capsys: pytest.CaptureFixture[str]) -> None:
    from p3dx_rt.services.cli import main

    assert main(["calibrate", "umbmark", "--port", "tcp://127.0.0.1:9", "--truth", "fake", "--yes"]) == 2
    assert "in-process fake" in capsys.readouterr().err


def test_cli_json_keys(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from p3dx_rt.services.cli import main

    assert (
        main(
            [
                "calibrate",
                "umbmark",
                "--port",
                "fake://?seed=4&wheelbase_error=0.02",
                "--runs",
                "1",
                "--apply",
                "--json",
            ]
        )
        == 0
    )
    cap = capsys.readouterr()
    d = json.loads(cap.out)
    assert set(d) == {"e_max_before_mm", "e_max_after_mm", "ticks_mm", "drift_factor", "rev_count"}
    assert d["e_max_after_mm"] * 5 < d["e_max_before_mm"]
    # the constants it sent do not survive a power-off unless stored, and it says how and what then
    assert "lost at power-off" in cap.err and "ARCOScf" in cap.err and "old constants" in cap.err


def test_the_robot_stands_only_after_each_leg_and_at_the_end_of_each_run() -> None:
    """A run stops where UMBmark needs the robot at rest (before each turn, to read the end pose)
    and nowhere else: after a turn the next leg takes over at once. On simulated time the stops
    are counted from the fake's true speeds; a settle after every turn makes 8 per square, not 5."""
    import asyncio

    from p3dx_rt.drivers import fake as fr

    async def main() -> tuple[int, float]:
        loop = asyncio.get_running_loop()
        robot = fr.FakeRobot(fr.FakeRobotConfig(seed=3, wheelbase_error=0.03), clock=loop.time)
        server = fr.FakeRobotServer(robot)
        fr.register("umbmark-stops", server)
        stops, moving, done = 0, False, False

        async def watch() -> None:
            nonlocal stops, moving
            while not done:
                v, w = robot.speeds
                if abs(v) > 0.01 or abs(w) > math.radians(3.0):
                    moving = True
                elif moving and abs(v) < 0.002 and abs(w) < math.radians(0.5):
                    stops, moving = stops + 1, False
                await asyncio.sleep(0.02)

        watcher = asyncio.create_task(watch())
        t0 = loop.time()
        try:
            r = await cal.umbmark(
                "fake://umbmark-stops",
                side=0.5,
                runs=1,
                truth_kind="fake",
                apply=False,
                speed=0.5,
                turn_speed=120.0,
                clock=loop.time,
                log=lambda s: None,
            )
        finally:
            done = True
            await watcher
            fr.unregister("umbmark-stops")
            await server.aclose()
        assert r["e_max_before_mm"] > 10.0  # it measured the 3 % wheelbase error all the same
        return stops, loop.time() - t0

    stops, took = cal.run_virtual(main)
    assert stops == 2 * 5, stops  # per square: after each of the 4 legs, and after the last turn
    assert took < 47.0, took  # 49.4 s of robot time with a settle after every turn
