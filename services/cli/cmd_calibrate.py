"""Calibrate the robot's odometry with UMBmark, driving it as a client of the robot service.

  p3dx-rt calibrate umbmark --port fake://?wheel_diameter_mismatch=0.01&wheelbase_error=0.02 --truth fake --apply
  p3dx-rt calibrate umbmark --port /dev/ttyUSB0 --size 2 --runs 5 --truth operator --apply --config cal.toml
  p3dx-rt calibrate umbmark --robot r1 --connect tcp/127.0.0.1:7447 --truth operator

Every metre on a robot is driven through a service (services/remote/calib_service.py): `--robot ID` uses a
running one; `--port URL` starts one for the run (in this process for an in-process fake, else as
a child on a private loopback endpoint), so the lease, the dead-man, the collision guard and the
e-stop apply. The one exception is a plain `fake://?...` with fake truth: calibrate's own simulated
robot, which nothing else can reach, driven on simulated time. The robot drives the bidirectional
square by its own odometry; the true end of every run comes from the fake robot's ground truth or
from the operator, who is shown the robot's own belief. With --apply the new TicksMM / DriftFactor /
RevCount go to the robot (ARCOS commands 93, 89, 88, between two service runs) and a verification
run measures E_max again. They are working values: lost at power-off unless stored (see STORE_NOTE).

Size: over 500 lines because the procedure's two paths (simulation, service), the apply step
between two service runs and the CLI's refusals share one set of helpers and messages; the square
driver and the truth sources are in umbmark_drive.py.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import signal
import sys
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import TYPE_CHECKING

from p3dx_rt.services.remote.umbmark_drive import (
    CalibrationError,
    Driver,
    FakeTruth,
    OperatorTruth,
    VirtualTimeLoop,
    _current_calibration,
    _send_calibration,
    believed_wheelbase_m,
    measure,
    run_virtual,
)

if TYPE_CHECKING:
    from p3dx_rt.drivers.client import ArcosClient
    from p3dx_rt.drivers.fake import FakeRobot
    from p3dx_rt.services.runtime.api import JSON
    from p3dx_rt.umbmark import Correction, OdometryCalibration, RunError


class NotStarted(CalibrationError):
    """The run could not start (no service, no session, arm refused): the robot did not move."""


__all__ = [
    "NotStarted",
    "CalibrationError",
    "Driver",
    "FakeTruth",
    "OperatorTruth",
    "VirtualTimeLoop",
    "add_arguments",
    "believed_wheelbase_m",
    "config_section",
    "measure",
    "run",
    "run_virtual",
    "umbmark",
    "umbmark_service",
]

OK, FAIL, USAGE = 0, 1, 2


#: what every result says about the constants it changed (issue: operators lost them at power-off)
STORE_NOTE = (
    "note: TicksMM, DriftFactor and RevCount sent by --apply are the firmware's working values: they are "
    "lost at power-off or reset unless stored in the robot's FLASH with the ARCOS configuration tool "
    "(ARCOScf: set TicksMM, DriftFactor, RevCount and save). If they are not stored, the robot starts "
    "with its old constants and its odometry drifts as it did before this calibration."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="method", metavar="METHOD", required=True)
    p = sub.add_parser(
        "umbmark",
        help="Borenstein's bidirectional square: TicksMM, DriftFactor, RevCount",
        description="Drive the UMBmark square both ways and correct the odometry constants.",
    )
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument(
        "--port",
        help="robot port URL (fake://..., tcp://host:8101, /dev/ttyUSB0): a service is started on it for the run",
    )
    where.add_argument("--robot", metavar="ID", help="drive through the running service of robot ID")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", help="with --robot: Zenoh endpoint to connect to")
    p.add_argument("--zenoh-config", metavar="FILE", help="with --robot: Zenoh JSON5 config of the client session")
    p.add_argument(
        "--constants",
        metavar="TICKSMM,DRIFT,REVCOUNT",
        default=None,
        help="with --robot: the firmware's current odometry constants (the service does not report them; "
        "default: the P3-DX nominal ones)",
    )
    p.add_argument("--size", type=float, default=2.0, metavar="M", help="side of the square, m (default 2)")
    p.add_argument("--runs", type=int, default=5, metavar="N", help="runs per direction (default 5)")
    p.add_argument(
        "--truth",
        choices=("fake", "operator"),
        default=None,
        help="where the true end positions come from (default: fake for fake://, else operator)",
    )
    p.add_argument(
        "--apply",
        action="store_true",
        help="send the new constants to the robot and measure E_max again (verification run)",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the result as an [odometry] TOML section to FILE",
    )
    p.add_argument("--speed", type=float, default=0.3, metavar="M_S", help="leg speed, m/s (default 0.3)")
    p.add_argument("--turn-speed", type=float, default=40.0, metavar="DEG_S", help="turn rate, deg/s (default 40)")
    p.add_argument(
        "--yes", action="store_true", help="do not ask before the robot starts moving (needed without a terminal)"
    )
    p.add_argument(
        "--real-time",
        action="store_true",
        help="fake:// only: run in real time (by default the in-process fake runs on simulated time)",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object: e_max_before_mm, e_max_after_mm, ticks_mm, drift_factor, rev_count",
    )


def _analyse(
    errors: list[RunError], side: float, before_cal: OdometryCalibration, log: Callable[[str], None]
) -> tuple[float, Correction, OdometryCalibration]:
    from p3dx_rt.umbmark import arcos_parameters, borenstein, e_max_syst

    e_before = e_max_syst(errors)
    corr = borenstein(errors, side, believed_wheelbase_m(before_cal))
    new_cal = arcos_parameters(corr, before_cal)
    log(
        f"E_max,syst = {e_before * 1000:.1f} mm; alpha = {math.degrees(corr.alpha_rad):+.3f} deg (type A), "
        f"beta = {math.degrees(corr.beta_rad):+.3f} deg (type B): E_d = {corr.e_d:.5f}, E_b = {corr.e_b:.5f}"
    )
    log(f"new constants: TicksMM {new_cal.ticks_mm}, DriftFactor {new_cal.drift_factor}, RevCount {new_cal.rev_count}")
    return e_before, corr, new_cal


def _result(
    e_before: float,
    e_after: float | None,
    corr: Correction,
    before: OdometryCalibration,
    new_cal: OdometryCalibration,
    errors: list[RunError],
    after: list[RunError],
) -> JSON:
    return {
        "e_max_before_mm": e_before * 1000.0,
        "e_max_after_mm": None if e_after is None else e_after * 1000.0,
        "ticks_mm": new_cal.ticks_mm,
        "drift_factor": new_cal.drift_factor,
        "rev_count": new_cal.rev_count,
        "_correction": corr,
        "_before": before,
        "_errors": errors,
        "_after_errors": after,
    }


def _intro(log: Callable[[str], None], runs: int, side: float, cal: OdometryCalibration) -> None:
    b_mm = believed_wheelbase_m(cal) * 1000
    log(
        f"UMBmark: {runs} runs each way on a {side:g} m square; firmware TicksMM {cal.ticks_mm}, "
        f"DriftFactor {cal.drift_factor}, RevCount {cal.rev_count} (wheelbase {b_mm:.0f} mm)"
    )


def _after(log: Callable[[str], None], e_before: float, e_after: float) -> None:
    log(f"E_max,syst after calibration = {e_after * 1000:.1f} mm ({e_before / max(e_after, 1e-9):.1f}x smaller)")


def _fake_of(port: str, clock: Callable[[], float] | None) -> tuple[FakeRobot | None, str | None, str]:
    """(in-process fake robot or None, the name we registered it under or None, the URL to open)."""
    from p3dx_rt.drivers import fake as fr
    from p3dx_rt.drivers.transports import parse_port_url

    spec = parse_port_url(port)
    if spec.kind != "fake":
        return None, None, port
    if spec.path:
        server = fr.registered(spec.path)
        return (server.robot if server is not None else None), None, port
    cfg = fr.FakeRobotConfig.from_options(spec.options, source=port)
    robot = fr.FakeRobot(cfg) if clock is None else fr.FakeRobot(cfg, clock=clock)
    name = f"umbmark-{id(robot):x}"
    fr.register(name, fr.FakeRobotServer(robot))
    return robot, name, f"fake://{name}"


async def _drop_fake(name: str | None) -> None:
    from p3dx_rt.drivers import fake as fr

    if name is not None:
        server = fr.registered(name)
        fr.unregister(name)
        if server is not None:
            await server.aclose()


def _truth(kind: str, robot: FakeRobot | None, operator: OperatorTruth | None) -> FakeTruth | OperatorTruth:
    if kind != "fake":
        return operator or OperatorTruth()
    if robot is None:
        raise CalibrationError(
            "--truth fake needs an in-process fake robot (a fake:// port); "
            "use --truth operator for a real robot or a fake over TCP"
        )
    return FakeTruth(robot)


async def umbmark(
    port: str,
    *,
    side: float,
    runs: int,
    truth_kind: str,
    apply: bool,
    speed: float,
    turn_speed: float,
    clock: Callable[[], float],
    log: Callable[[str], None],
    operator: OperatorTruth | None = None,
) -> JSON:
    """The simulation: the procedure on calibrate's own in-process fake through the ARCOS driver
    (no service: nothing else can reach that robot, and it runs on simulated time)."""
    from p3dx_rt.drivers.client import ArcosClient

    robot, name, url = _fake_of(port, clock)
    client = None
    try:
        truth = _truth(truth_kind, robot, operator)
        client = ArcosClient(url, clock=clock)
        await client.connect()
        await client.enable_motors(True)
        before_cal = _current_calibration(client)
        driver = Driver(client, speed=speed, turn_speed=turn_speed, clock=clock)
        _intro(log, runs, side, before_cal)
        errors = await measure(driver, truth, side, runs, log)
        e_before, corr, new_cal = _analyse(errors, side, before_cal, log)
        e_after = None
        after_errors: list[RunError] = []
        if apply:
            await _send_calibration(client, new_cal)
            _check_sent(client, new_cal, log)
            log("verification run with the new constants:")
            after_errors = await measure(driver, truth, side, runs, log)
            e_after = e_max_syst_of(after_errors)
            _after(log, e_before, e_after)
        return _result(e_before, e_after, corr, before_cal, new_cal, errors, after_errors)
    finally:
        if client is not None:
            with contextlib.suppress(Exception):
                client.stop()
            await client.disconnect()
        await _drop_fake(name)


def e_max_syst_of(errors: list[RunError]) -> float:
    from p3dx_rt.umbmark import e_max_syst

    return e_max_syst(errors)


def _check_sent(client: ArcosClient, new_cal: OdometryCalibration, log: Callable[[str], None]) -> None:
    got = _current_calibration(client)
    if got != new_cal:
        log(
            f"warning: the robot reports TicksMM {got.ticks_mm}, DriftFactor {got.drift_factor}, "
            f"RevCount {got.rev_count} after the commands"
        )


async def _direct_constants(
    url: str, new_cal: OdometryCalibration | None, log: Callable[[str], None]
) -> OdometryCalibration:
    """Read (and with `new_cal` first write) the odometry constants on a link of our own while no
    service holds the port: configuration commands only, the motors stay off."""
    from p3dx_rt.drivers.client import ArcosClient

    client = ArcosClient(url)
    await client.connect()
    try:
        if new_cal is not None:
            await _send_calibration(client, new_cal)
            _check_sent(client, new_cal, log)
        return _current_calibration(client)
    finally:
        await client.disconnect()


def parse_constants(text: str | None) -> OdometryCalibration:
    """`--constants TICKSMM,DRIFT,REVCOUNT`, or the nominal P3-DX ones."""
    from p3dx_rt.drivers.fake.body import nominal_rev_count
    from p3dx_rt.drivers.fake.config import TICKS_MM
    from p3dx_rt.params import RobotParams
    from p3dx_rt.umbmark import OdometryCalibration

    if text is None:
        return OdometryCalibration(
            ticks_mm=TICKS_MM, drift_factor=0, rev_count=nominal_rev_count(RobotParams().axle_distance_m)
        )
    try:
        t, d, r = (int(x) for x in text.split(","))
        return OdometryCalibration(ticks_mm=t, drift_factor=d, rev_count=r)
    except ValueError as exc:
        raise ValueError(f"--constants {text!r}: three integers TICKSMM,DRIFT,REVCOUNT ({exc})") from None


async def umbmark_service(
    *,
    port: str | None,
    robot_id: str | None,
    connect: list[str] | None,
    zenoh_config: str | None,
    constants: OdometryCalibration,
    side: float,
    runs: int,
    truth_kind: str,
    apply: bool,
    speed: float,
    turn_speed: float,
    log: Callable[[str], None],
    operator: OperatorTruth | None = None,
) -> JSON:
    """The procedure as a client of a robot service: `robot_id`'s running one, or one started on
    `port` for each measuring run (in-process for an in-process fake, else a child process)."""
    from p3dx_rt.services.remote import calib_service as cs
    from p3dx_rt.services.remote.client import RemoteRobot

    robot, name, url = _fake_of(port, None) if port else (None, None, "")
    in_process = port is not None and (robot is not None)
    rid = robot_id or f"calibrate-{os.getpid()}"
    owner = f"calibrate-{os.getpid()}"
    try:
        truth = _truth(truth_kind, robot, operator)
        before_cal = await _direct_constants(url, None, log) if port else constants

        @contextlib.asynccontextmanager
        async def service() -> AsyncIterator[list[str] | None]:
            if port is None:
                yield connect
            elif in_process:
                async with cs.in_process_service(url, rid) as ep:
                    yield [ep]
            else:
                with cs.child_service(url, rid) as ep:
                    yield [ep]

        async def measured() -> list[RunError]:
            async with service() as eps:
                try:
                    remote = await asyncio.to_thread(
                        RemoteRobot.open,
                        rid,
                        zenoh_config=zenoh_config if port is None else None,
                        connect=eps,
                        owner=owner,
                    )
                except Exception as exc:  # noqa: BLE001 - zenoh.ZError, config errors
                    raise NotStarted(f"cannot open a Zenoh session: {exc}") from exc
                link = cs.ServiceLink(remote)
                try:
                    try:
                        await link.start()
                    except (cs.ServiceStopped, TimeoutError) as exc:
                        raise NotStarted(str(exc) or "no odometry from the service within 5 s") from exc
                    driver = Driver(link, speed=speed, turn_speed=turn_speed, clock=time.monotonic)
                    return await measure(driver, truth, side, runs, log)
                finally:
                    await asyncio.to_thread(link.close)
                    await asyncio.to_thread(remote.close)

        _intro(log, runs, side, before_cal)
        errors = await measured()
        e_before, corr, new_cal = _analyse(errors, side, before_cal, log)
        e_after = None
        after_errors: list[RunError] = []
        if apply and port is not None:
            await _direct_constants(url, new_cal, log)
            log("verification run with the new constants:")
            after_errors = await measured()
            e_after = e_max_syst_of(after_errors)
            _after(log, e_before, e_after)
        return _result(e_before, e_after, corr, before_cal, new_cal, errors, after_errors)
    except cs.ServiceStopped as exc:
        raise NotStarted(str(exc)) from exc
    finally:
        await _drop_fake(name)


def config_section(result: JSON, side: float, runs: int) -> str:
    after = result["e_max_after_mm"]
    return (
        "# p3dx-rt calibrate umbmark: "
        f"{runs} runs each way on a {side:g} m square, E_max,syst {result['e_max_before_mm']:.1f} mm"
        + (f" -> {after:.1f} mm" if after is not None else "")
        + "\n[odometry]\n"
        f"ticks_mm = {result['ticks_mm']}\ndrift_factor = {result['drift_factor']}\nrev_count = {result['rev_count']}\n"
    )


def _confirm(args: argparse.Namespace, where: str) -> int | None:
    """Ask before the robot moves; without a terminal, refuse unless --yes (None: go on)."""
    if args.yes:
        return None
    if sys.stdin is None or not sys.stdin.isatty():
        print(
            f"p3dx-rt calibrate: refused: the robot on {where} would drive and there is no terminal to confirm "
            "on; clear the area and pass --yes",
            file=sys.stderr,
        )
        return USAGE
    try:
        answer = input(
            f"The robot on {where} will drive a {args.size:g} m square {2 * args.runs * (2 if args.apply else 1)} "
            "times. Clear the area and keep the STOP button at hand. Start? [y/N] "
        )
    except EOFError:
        answer = ""
    if answer.strip().lower() not in ("y", "yes"):
        print("not started", file=sys.stderr)
        return FAIL
    return None


def run(args: argparse.Namespace) -> int:
    def bad(msg: str) -> int:
        print(f"p3dx-rt calibrate: error: {msg}", file=sys.stderr)
        return USAGE

    if not (math.isfinite(args.size) and 0.5 <= args.size <= 10.0):
        return bad(f"--size must be 0.5..10 m, got {args.size}")
    if not 1 <= args.runs <= 20:
        return bad(f"--runs must be 1..20, got {args.runs}")
    if not (math.isfinite(args.speed) and 0.05 <= args.speed <= 0.8):
        return bad(f"--speed must be 0.05..0.8 m/s, got {args.speed}")
    if not (math.isfinite(args.turn_speed) and 5 <= args.turn_speed <= 120):
        return bad(f"--turn-speed must be 5..120 deg/s, got {args.turn_speed}")
    from p3dx_rt.drivers.transports import parse_port_url

    spec = None
    if args.port is not None:
        try:
            spec = parse_port_url(args.port)
        except ValueError as exc:
            return bad(str(exc))
        if args.connect or args.zenoh_config or args.constants:
            return bad(
                "--connect, --zenoh-config and --constants go with --robot (with --port the run starts its own service)"
            )
    elif args.apply:
        return bad(
            "--apply needs --port: the constants go to the robot between two service runs. With --robot, "
            "put the printed [odometry] section into that service's config (or use ARCOScf), then run again"
        )
    try:
        constants = parse_constants(args.constants)
    except ValueError as exc:
        return bad(str(exc))
    is_fake = spec is not None and spec.kind == "fake"
    truth = args.truth or ("fake" if is_fake else "operator")
    if truth == "fake" and not is_fake:
        return bad("--truth fake needs an in-process fake robot (a fake:// port); use --truth operator")
    if truth == "operator" and args.json and sys.stdin is None:
        return bad("--truth operator needs a terminal")
    virtual = is_fake and not args.real_time and truth == "fake"
    if not virtual:
        refused = _confirm(args, args.port or f"robot {args.robot!r}")
        if refused is not None:
            return refused
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))

    async def main() -> JSON:
        if virtual:
            loop = asyncio.get_running_loop()
            return await umbmark(
                args.port,
                side=args.size,
                runs=args.runs,
                truth_kind=truth,
                apply=args.apply,
                speed=args.speed,
                turn_speed=args.turn_speed,
                clock=loop.time,
                log=log,
            )
        task = asyncio.current_task()
        assert task is not None
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, task.cancel)
        return await umbmark_service(
            port=args.port,
            robot_id=args.robot,
            connect=args.connect,
            zenoh_config=args.zenoh_config,
            constants=constants,
            side=args.size,
            runs=args.runs,
            truth_kind=truth,
            apply=args.apply,
            speed=args.speed,
            turn_speed=args.turn_speed,
            log=log,
        )

    t0 = time.monotonic()
    try:
        result = run_virtual(main) if virtual else asyncio.run(main())
    except NotStarted as exc:
        print(f"p3dx-rt calibrate: not started: {exc} (the robot did not move)", file=sys.stderr)
        return FAIL
    except CalibrationError as exc:
        print(f"p3dx-rt calibrate: stopped: {exc} (the robot was stopped)", file=sys.stderr)
        return FAIL
    except (KeyboardInterrupt, asyncio.CancelledError):
        print("p3dx-rt calibrate: interrupted; the robot was stopped", file=sys.stderr)
        return FAIL
    except (ValueError, OSError) as exc:
        print(f"p3dx-rt calibrate: error: {exc}", file=sys.stderr)
        return FAIL
    except Exception as exc:  # noqa: BLE001 - driver errors (ArcosError) end the run with a message
        print(f"p3dx-rt calibrate: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return FAIL
    if virtual:
        log(f"(simulated time on the in-process fake; {time.monotonic() - t0:.1f} s of real time)")
    if args.config is not None:
        try:
            args.config.write_text(config_section(result, args.size, args.runs))
        except OSError as exc:
            print(f"p3dx-rt calibrate: error: cannot write {args.config}: {exc.strerror or exc}", file=sys.stderr)
            return FAIL
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if not k.startswith("_")}))
    else:
        print(config_section(result, args.size, args.runs), end="")
    print(STORE_NOTE if args.apply else STORE_NOTE.replace("sent by --apply", "once sent (--apply)"), file=sys.stderr)
    return OK
