"""UMBmark through an in-process service (`--port` of an in-process fake, real time): the measured
error and the corrected constants come out as on the simulation, and every metre went through the
service (its teleop gate wrote the VELs; the owner was calibrate).

The one real-time run of the procedure, so it is kept short: a 0.2 m square with a 6 % wheelbase
error (as visible as 3 % on 0.5 m) on a fake that accelerates briskly; the eight turns, which the
driver's deceleration profile paces, are most of its ~30 s. The procedure's numbers are checked on
simulated time in test_umbmark.py."""

from __future__ import annotations

import pytest

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.drivers import fake as fr
from p3dx_rt.services.cli import cmd_calibrate as cal

pytestmark = [pytest.mark.slow, pytest.mark.timeout(150)]


async def test_a_real_time_run_through_an_in_process_service_measures_the_wheelbase_error() -> None:
    name = "calsvc-wheelbase"
    server = fr.FakeRobotServer(
        fr.FakeRobot(fr.FakeRobotConfig(seed=3, wheelbase_error=0.06, trans_accel=1000, rot_accel=300))
    )
    fr.register(name, server)
    lines: list[str] = []
    try:
        r = await cal.umbmark_service(
            port=f"fake://{name}",
            robot_id=None,
            connect=None,
            zenoh_config=None,
            constants=None,
            side=0.2,
            runs=1,
            truth_kind="fake",
            apply=False,
            speed=0.5,
            turn_speed=120.0,
            log=lines.append,
        )
    finally:
        fr.unregister(name)
        await server.aclose()
    before = r["_before"]
    assert r["e_max_before_mm"] > 10.0, lines  # a 6 % wheelbase error is visible on a 0.2 m square
    assert r["rev_count"] > before.rev_count  # the wider wheelbase needs more ticks per turn
    vels = [c.int_arg for _, c in list(server.robot.received_commands) if c.cmd == Cmd.VEL]
    assert max(vels) > 0 and vels[-1] == 0  # it drove, and the service left it at VEL 0
    assert any("cw run 1" in s for s in lines) and any("ccw run 1" in s for s in lines)
