"""The fake's odometry calibration errors and the ARCOS calibration commands (TICKSMM, DRIFTFACTOR, REVCOUNT)."""

from __future__ import annotations

import argparse
import math

import pytest

from p3dx_rt.arcos import commands as C
from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.arcos.framing import StreamParser
from p3dx_rt.arcos.packets import SIP_MOVING, SIP_STOPPED, decode_config, decode_sip
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig

NOMINAL_REV = round(math.pi * 500 * 128 / 8)  # the fake's 0.5 m wheelbase, 128 ticks/mm


class Bot:
    def __init__(self, **cfg: object) -> None:
        self.r = FakeRobot(FakeRobotConfig(**cfg))  # type: ignore[arg-type]
        self.t = 10.0
        self.parser = StreamParser()
        self.r.connect(self.t)
        for n in range(3):
            self.r.feed(C.sync(n), self.t)
        self.r.feed(C.open_(1), self.t)
        self.send(C.enable(1))

    def send(self, pkt: bytes) -> bytes:
        return self.r.feed(pkt, self.t)

    def run(self, seconds: float) -> list:
        sips = []
        end = self.t + seconds
        while self.t < end - 1e-9:
            self.t = min(end, self.t + 0.1)
            self.r.feed(C.pulse(), self.t)
            for f in self.parser.feed(self.r.tick(self.t)):
                if f.type in (SIP_STOPPED, SIP_MOVING):
                    sips.append(decode_sip(f))
        return sips

    def config(self):
        return decode_config(StreamParser().feed(self.send(C.config_request(1)))[0])

    def calib(self, cmd: int, value: int) -> None:
        self.send(C.encode_command(cmd, value))


def test_no_error_odometry_matches_truth() -> None:
    b = Bot()
    b.send(C.vel(300))
    b.send(C.rvel(15))
    b.run(6.0)
    (x, y, th), (tx, ty, tth) = b.r.pose, b.r.true_pose
    assert math.hypot(x - tx, y - ty) < 0.002 and abs(th - tth) < math.radians(0.1)


def test_wheel_diameter_mismatch_curves_the_true_path_while_odometry_stays_straight() -> None:
    b = Bot(wheel_diameter_mismatch=0.02)
    b.send(C.vel(300))
    sips = b.run(6.0)
    assert abs(b.r.pose[2]) < math.radians(0.05) and abs(b.r.pose[1]) < 0.002  # the robot believes: straight
    assert sips[-1].l_vel == sips[-1].r_vel == 300
    # right wheel 1 % bigger, left 1 % smaller: turn rate v * F / b
    dist = b.r.pose[0]
    assert b.r.true_pose[2] == pytest.approx(dist * 0.02 / 0.5, rel=0.05)
    assert b.r.true_pose[2] > 0  # counter-clockwise


def test_driftfactor_corrects_the_mismatch_and_config_reports_it() -> None:
    f = 0.02
    b = Bot(wheel_diameter_mismatch=f)
    df = round(8192 * ((1 - f / 2) / (1 + f / 2) - 1))
    b.calib(Cmd.DRIFTFACTOR, df)
    assert b.config().drift_factor == df
    b.send(C.vel(300))
    b.run(6.0)
    # the odometry now sees the curve the robot still drives (the servo is not corrected)
    assert b.r.true_pose[2] > math.radians(3)
    assert b.r.pose[2] == pytest.approx(b.r.true_pose[2], abs=math.radians(0.05))
    assert b.r.pose[0] == pytest.approx(b.r.true_pose[0] / (1 + f / 2), rel=0.001)  # left-only: scale low
    b.calib(Cmd.TICKSMM, round(128 / (1 + f / 2)))  # ... which TicksMM absorbs
    x0, tx0 = b.r.pose[0], b.r.true_pose[0]
    b.run(2.0)
    assert b.r.pose[0] - x0 == pytest.approx(b.r.true_pose[0] - tx0, rel=0.005)


def test_wheelbase_error_scales_turns_and_revcount_corrects_it() -> None:
    e = 0.05
    b = Bot(wheelbase_error=e)
    assert b.config().rev_count == NOMINAL_REV
    b.send(C.head(90))
    b.run(4.0)
    assert math.degrees(b.r.pose[2]) == pytest.approx(90, abs=1.0)  # believed
    assert math.degrees(b.r.true_pose[2]) == pytest.approx(90 / (1 + e), abs=1.0)  # under-turned
    b.calib(Cmd.REVCOUNT, round(NOMINAL_REV * (1 + e)))
    assert b.config().rev_count == round(NOMINAL_REV * (1 + e))
    th0, tth0 = b.r.pose[2], b.r.true_pose[2]
    b.send(C.rvel(20))
    b.run(3.0)
    b.send(C.rvel(0))
    b.run(1.0)
    assert b.r.pose[2] - th0 == pytest.approx(b.r.true_pose[2] - tth0, abs=math.radians(0.2))


def test_ticksmm_scales_distance() -> None:
    b = Bot()
    b.calib(Cmd.TICKSMM, 64)  # believes a tick is 2 mm
    b.send(C.move(400))  # so MOVE drives half the distance
    sips = b.run(5.0)
    assert b.r.pose[0] == pytest.approx(0.4, abs=0.01)
    assert b.r.true_pose[0] == pytest.approx(0.2, abs=0.01)
    assert b.config().ticks_mm == 64
    assert sips[-1].xpos == pytest.approx(400, abs=10)
    b.send(C.vel(100))
    sips = b.run(2.0)
    assert sips[-1].l_vel == pytest.approx(100, abs=3)  # believed ...
    assert b.r.speeds[0] == pytest.approx(0.05, abs=0.003)  # ... and true: the servo counts ticks by TicksMM


def test_bad_calibration_commands_change_nothing() -> None:
    b = Bot()
    before = b.config()
    ignored = b.r.ignored_commands
    for cmd, value in ((Cmd.TICKSMM, 0), (Cmd.TICKSMM, -5), (Cmd.REVCOUNT, 0), (Cmd.REVCOUNT, -100)):
        b.calib(cmd, value)
    b.send(C.encode_command(Cmd.DRIFTFACTOR))  # no argument
    after = b.config()
    assert (after.ticks_mm, after.rev_count, after.drift_factor) == (before.ticks_mm, before.rev_count, 0)
    assert b.r.ignored_commands == ignored + 5


def test_calibration_survives_a_new_session() -> None:
    b = Bot()
    b.calib(Cmd.REVCOUNT, 26000)
    b.r.disconnect(b.t)
    b.r.connect(b.t)
    for n in range(3):
        b.r.feed(C.sync(n), b.t)
    b.r.feed(C.open_(1), b.t)
    assert b.config().rev_count == 26000


def test_options_and_cli_flags() -> None:
    cfg = FakeRobotConfig.from_options(
        {
            "wheel_diameter_mismatch": "0.01",
            "wheelbase_error": "-0.02",
            "ticks_mm": "130",
            "drift_factor": "-80",
            "rev_count": "25000",
        }
    )
    assert (cfg.wheel_diameter_mismatch, cfg.wheelbase_error) == (0.01, -0.02)
    assert (cfg.ticks_mm, cfg.drift_factor, cfg.rev_count) == (130, -80, 25000)
    for bad in (
        {"wheelbase_error": "0.5"},
        {"wheel_diameter_mismatch": "nan"},
        {"wheelbase_error": "2%"},
        {"ticks_mm": "0"},
        {"rev_count": "70000"},
        {"drift_factor": "40000"},
    ):
        with pytest.raises(ValueError, match="fake://"):
            FakeRobotConfig.from_options(bad)
    from p3dx_rt.services.cli import cmd_fake_robot

    parser = argparse.ArgumentParser()
    cmd_fake_robot.add_arguments(parser)
    args = parser.parse_args(["--wheel-diameter-mismatch", "0.01", "--wheelbase-error", "0.02"])
    assert (args.wheel_diameter_mismatch, args.wheelbase_error) == (0.01, 0.02)


def test_setv_zero_and_setrv_zero_are_accepted_and_hold_the_robot() -> None:
    b = Bot()
    b.send(C.setv(0))
    b.send(C.setrv(0))
    b.send(C.vel(300))
    b.send(C.rvel(30))
    b.run(1.0)
    assert b.r.standing_still
    assert (b.config().trans_vel_max, b.config().rot_vel_max) == (0, 0)
