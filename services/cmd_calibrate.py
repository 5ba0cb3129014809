"""Calibrate the robot's odometry with UMBmark, driving it directly through the ARCOS driver.

  p3dx-rt calibrate umbmark --port fake://?wheel_diameter_mismatch=0.01&wheelbase_error=0.02 --truth fake --apply
  p3dx-rt calibrate umbmark --port /dev/ttyUSB0 --size 2 --runs 5 --truth operator --apply --config cal.toml

No service is needed (and none may be connected to the robot: the driver owns the port). The robot
drives the bidirectional square by its own odometry; the true end of every run comes from the fake
robot's ground truth or from the operator, who is shown the robot's own belief. With --apply the new
TicksMM / DriftFactor / RevCount go to the robot (ARCOS commands 93, 89, 88; working values, lost at
power-off unless written to FLASH with ARCOScf) and a verification run measures E_max again.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import selectors
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

OK, FAIL, USAGE = 0, 1, 2

#: translational deceleration used by the leg profile (below the firmware's 0.3 m/s^2 ramp)
LEG_DECEL = 0.25
#: rotational deceleration of the turn profile, rad/s^2 (below the firmware's 100 deg/s^2)
TURN_DECEL = math.radians(80.0)
HEADING_GAIN = 1.5  # rad/s per rad of heading error on a leg
LATERAL_GAIN = 1.0  # rad/s per m of lateral offset on a leg
TURN_TOL = math.radians(0.25)


class CalibrationError(RuntimeError):
    """The procedure was stopped (timeout, stall, bump, operator quit); the robot has been stopped."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="method", metavar="METHOD", required=True)
    p = sub.add_parser(
        "umbmark",
        help="Borenstein's bidirectional square: TicksMM, DriftFactor, RevCount",
        description="Drive the UMBmark square both ways and correct the odometry constants.",
    )
    p.add_argument("--port", required=True, help="robot port URL (fake://..., tcp://host:8101, /dev/ttyUSB0)")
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
    p.add_argument("--yes", action="store_true", help="do not ask before the robot starts moving")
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


# ---------------------------------------------------------------------------------------------
# simulated time for the in-process fake


class _WarpSelector:
    """A selector that, when nothing is ready, jumps the loop's clock to the next timer instead of sleeping."""

    def __init__(self, loop: VirtualTimeLoop) -> None:
        self._real = selectors.DefaultSelector()
        self._loop = loop

    def select(self, timeout: float | None = None) -> list[Any]:
        events = self._real.select(0)
        if events or timeout == 0:
            return events
        if timeout is None:  # nothing scheduled at all: only real I/O can wake us
            return self._real.select(None)
        self._loop.now += timeout
        return []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._real, name)


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An event loop whose ``time()`` advances only when every task waits: simulated time.

    Correct when every clock involved is this loop's ``time`` and nothing waits on real I/O or
    threads (the in-process fake robot and the ARCOS client qualify); it then runs as fast as the
    CPU allows and is deterministic.
    """

    def __init__(self) -> None:
        self.now = 0.0
        super().__init__(selector=_WarpSelector(self))  # type: ignore[arg-type]

    def time(self) -> float:
        return self.now


def run_virtual(coro_fn: Callable[[], Awaitable[Any]]) -> Any:
    """Run ``coro_fn()`` on a fresh VirtualTimeLoop."""
    loop = VirtualTimeLoop()
    try:
        return loop.run_until_complete(coro_fn())
    finally:
        loop.run_until_complete(loop.shutdown_asyncgens())
        loop.close()


# ---------------------------------------------------------------------------------------------
# driving the square


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


class Driver:
    """Closed-loop legs and turns on the robot's own odometry, one command per SIP."""

    def __init__(self, client: Any, *, speed: float, turn_speed: float, clock: Callable[[], float]) -> None:
        self.client = client
        self.speed = speed
        self.turn_speed = turn_speed
        self.clock = clock

    def _check(self, st: Any, deadline: float, what: str) -> None:
        if st.stalled or st.bumped:
            raise CalibrationError(f"{what}: the robot {'stalled' if st.stalled else 'bumped into something'}")
        if st.estop_pressed:
            raise CalibrationError(f"{what}: the robot's STOP button is pressed")
        if self.clock() > deadline:
            raise CalibrationError(f"{what}: not done in time (blocked wheel, or a robot that does not move?)")

    def _send(self, v_m_s: float, w_rad_s: float) -> None:
        self.client.set_velocity(round(v_m_s * 1000.0), round(math.degrees(w_rad_s)))

    async def settle(self, timeout: float = 10.0) -> Any:
        """Stop and wait until the odometry pose stays put for three SIPs in a row.

        The pose, not the reported speeds: those carry the encoders' noise even at rest.
        """
        self._send(0.0, 0.0)
        still = 0
        prev = None
        deadline = self.clock() + timeout
        async for st in self.client.states():
            if prev is not None:
                moved = math.hypot(st.x - prev.x, st.y - prev.y) < 0.001 and abs(
                    _wrap(st.theta - prev.theta)
                ) < math.radians(0.2)
                still = still + 1 if moved else 0
            prev = st
            if still >= 3:
                return st
            self._check(st, deadline, "stopping")
        raise CalibrationError("the link ended while stopping")

    async def leg(self, heading: float, length: float) -> None:
        st0 = self.client.latest
        x0, y0 = st0.x, st0.y
        ux, uy = math.cos(heading), math.sin(heading)
        deadline = self.clock() + 3.0 * length / self.speed + 10.0
        async for st in self.client.states():
            self._check(st, deadline, "leg")
            dx, dy = st.x - x0, st.y - y0
            rem = length - (dx * ux + dy * uy)
            if rem <= 0.001:
                break
            v = max(0.02, min(self.speed, math.sqrt(2.0 * LEG_DECEL * rem)))
            lateral = -dx * uy + dy * ux
            w = HEADING_GAIN * _wrap(heading - st.theta) - LATERAL_GAIN * lateral
            self._send(v, max(-0.5, min(0.5, w)))
        await self.settle()

    async def turn_to(self, heading: float) -> None:
        wmax = math.radians(self.turn_speed)
        deadline = self.clock() + 20.0
        async for st in self.client.states():
            self._check(st, deadline, "turn")
            err = _wrap(heading - st.theta)
            if abs(err) < TURN_TOL:
                break
            w = math.copysign(max(math.radians(2.0), min(wmax, math.sqrt(2.0 * TURN_DECEL * abs(err)))), err)
            self._send(0.0, w)
        await self.settle()

    async def square(
        self, side: float, direction: str
    ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """One UMBmark run; returns the odometry (start, end) poses."""
        st = await self.settle()
        start = (st.x, st.y, st.theta)
        turn = math.pi / 2 if direction == "ccw" else -math.pi / 2
        for k in range(4):
            await self.leg(start[2] + k * turn, side)
            await self.turn_to(start[2] + (k + 1) * turn)
        st = await self.settle()
        return start, (st.x, st.y, st.theta)


# ---------------------------------------------------------------------------------------------
# truth sources


class FakeTruth:
    """The in-process fake robot's true pose."""

    def __init__(self, robot: Any) -> None:
        self.robot = robot

    async def start(self, direction: str, run: int, odo: tuple[float, float, float]) -> tuple[float, float, float]:
        return tuple(self.robot.true_pose)

    async def end(
        self, direction: str, run: int, odo_start: tuple[float, float, float], odo_end: tuple[float, float, float]
    ) -> tuple[float, float, float]:
        return tuple(self.robot.true_pose)


class OperatorTruth:
    """The operator measures the end position from the start mark (x forward, y left, mm)."""

    def __init__(self, ask: Callable[[str], str] = input, out: Any = None) -> None:
        self.ask = ask
        self.out = out or sys.stderr

    async def _ask(self, prompt: str) -> str:
        answer = await asyncio.to_thread(self.ask, prompt)
        if answer.strip().lower() in ("q", "quit", "abort"):
            raise CalibrationError("stopped by the operator")
        return answer

    async def start(self, direction: str, run: int, odo: tuple[float, float, float]) -> tuple[float, float, float]:
        await self._ask(
            f"[{direction} run {run}] place the robot on the start mark, facing the start direction; "
            "press Enter to drive (q quits): "
        )
        return (0.0, 0.0, 0.0)

    async def end(
        self, direction: str, run: int, odo_start: tuple[float, float, float], odo_end: tuple[float, float, float]
    ) -> tuple[float, float, float]:
        from p3dx_rt.umbmark import _rel

        bx, by = _rel(odo_start, odo_end)
        print(
            f"[{direction} run {run}] the robot believes it ended at x = {bx * 1000:.0f} mm, y = {by * 1000:.0f} mm "
            "from the start (x forward, y left)",
            file=self.out,
            flush=True,
        )
        while True:
            text = await self._ask("  true end position 'x y' in mm from the start mark: ")
            parts = text.replace(",", " ").split()
            try:
                x, y = (float(p) for p in parts)
            except ValueError:
                print("  two numbers please, e.g. '-12 35' (q quits)", file=self.out)
                continue
            if not (math.isfinite(x) and math.isfinite(y)) or max(abs(x), abs(y)) > 5000:
                print("  that is more than 5 m from the start mark: a typo? (q quits)", file=self.out)
                continue
            return (x / 1000.0, y / 1000.0, 0.0)


# ---------------------------------------------------------------------------------------------
# the procedure


def _current_calibration(client: Any) -> Any:
    """The robot's working constants from its CONFIG packet (the fake's nominal ones if none came)."""
    from p3dx_rt.drivers.fake.body import nominal_rev_count
    from p3dx_rt.drivers.fake.config import TICKS_MM
    from p3dx_rt.params import RobotParams
    from p3dx_rt.umbmark import OdometryCalibration

    cfg = client.config
    if cfg is not None and cfg.ticks_mm > 0 and cfg.rev_count > 0:
        return OdometryCalibration(ticks_mm=cfg.ticks_mm, drift_factor=cfg.drift_factor, rev_count=cfg.rev_count)
    return OdometryCalibration(
        ticks_mm=TICKS_MM, drift_factor=0, rev_count=nominal_rev_count(RobotParams().axle_distance_m)
    )


def believed_wheelbase_m(cal: Any) -> float:
    """The wheelbase the firmware's RevCount implies: 8 RevCount / (pi TicksMM) mm."""
    from p3dx_rt.drivers.fake.config import REVCOUNT_TICKS

    return REVCOUNT_TICKS * cal.rev_count / (math.pi * cal.ticks_mm) / 1000.0


async def measure(driver: Driver, truth: Any, side: float, runs: int, log: Callable[[str], None]) -> list[Any]:
    from p3dx_rt.umbmark import run_error

    errors = []
    for direction in ("cw", "ccw"):
        for i in range(1, runs + 1):
            st = await driver.settle()
            t0 = await truth.start(direction, i, (st.x, st.y, st.theta))
            o0, o1 = await driver.square(side, direction)
            t1 = await truth.end(direction, i, o0, o1)
            e = run_error(direction, o0, o1, t0, t1)
            log(f"  {direction} run {i}: return error x = {e.x * 1000:+.1f} mm, y = {e.y * 1000:+.1f} mm")
            errors.append(e)
    return errors


async def _send_calibration(client: Any, cal: Any) -> None:
    from p3dx_rt.arcos import commands as C
    from p3dx_rt.arcos.commands import Cmd

    client.send(C.encode_command(Cmd.TICKSMM, cal.ticks_mm))
    client.send(C.encode_command(Cmd.DRIFTFACTOR, cal.drift_factor))
    client.send(C.encode_command(Cmd.REVCOUNT, cal.rev_count))
    old = client.config
    client.send(C.config_request(1))  # read back what the robot now uses
    for _ in range(20):
        await asyncio.sleep(0.05)
        if client.config is not old:
            break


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
) -> dict[str, Any]:
    """The whole procedure on ``port``; returns the result dict (JSON keys plus details)."""
    from p3dx_rt.drivers import fake as fr
    from p3dx_rt.drivers.client import ArcosClient
    from p3dx_rt.drivers.transports import parse_port_url
    from p3dx_rt.umbmark import arcos_parameters, borenstein, e_max_syst

    spec = parse_port_url(port)
    robot = None
    name = None
    url = port
    if spec.kind == "fake":
        if spec.path:
            server = fr.registered(spec.path)
            robot = server.robot if server is not None else None
        else:  # our own in-process fake on our clock, so that simulated time works
            robot = fr.FakeRobot(fr.FakeRobotConfig.from_options(spec.options, source=port), clock=clock)
            name = f"umbmark-{id(robot):x}"
            fr.register(name, fr.FakeRobotServer(robot))
            url = f"fake://{name}"
    if truth_kind == "fake" and robot is None:
        raise CalibrationError(
            "--truth fake needs an in-process fake robot (a fake:// port); "
            "use --truth operator for a real robot or a fake over TCP"
        )
    truth: Any = FakeTruth(robot) if truth_kind == "fake" else (operator or OperatorTruth())
    client = ArcosClient(url, clock=clock)
    try:
        await client.connect()
        await client.enable_motors(True)
        before_cal = _current_calibration(client)
        b = believed_wheelbase_m(before_cal)
        driver = Driver(client, speed=speed, turn_speed=turn_speed, clock=clock)
        log(
            f"UMBmark: {runs} runs each way on a {side:g} m square; firmware TicksMM {before_cal.ticks_mm}, "
            f"DriftFactor {before_cal.drift_factor}, RevCount {before_cal.rev_count} (wheelbase {b * 1000:.0f} mm)"
        )
        errors = await measure(driver, truth, side, runs, log)
        e_before = e_max_syst(errors)
        corr = borenstein(errors, side, b)
        new_cal = arcos_parameters(corr, before_cal)
        log(
            f"E_max,syst = {e_before * 1000:.1f} mm; alpha = {math.degrees(corr.alpha_rad):+.3f} deg (type A), "
            f"beta = {math.degrees(corr.beta_rad):+.3f} deg (type B): E_d = {corr.e_d:.5f}, E_b = {corr.e_b:.5f}"
        )
        log(
            f"new constants: TicksMM {new_cal.ticks_mm}, DriftFactor {new_cal.drift_factor}, "
            f"RevCount {new_cal.rev_count}"
        )
        e_after = None
        after_errors: list[Any] = []
        if apply:
            await _send_calibration(client, new_cal)
            got = _current_calibration(client)
            if got != new_cal:
                log(
                    f"warning: the robot reports TicksMM {got.ticks_mm}, DriftFactor {got.drift_factor}, "
                    f"RevCount {got.rev_count} after the commands"
                )
            log("verification run with the new constants:")
            after_errors = await measure(driver, truth, side, runs, log)
            e_after = e_max_syst(after_errors)
            log(
                f"E_max,syst after calibration = {e_after * 1000:.1f} mm ({e_before / max(e_after, 1e-9):.1f}x smaller)"
            )
        return {
            "e_max_before_mm": e_before * 1000.0,
            "e_max_after_mm": None if e_after is None else e_after * 1000.0,
            "ticks_mm": new_cal.ticks_mm,
            "drift_factor": new_cal.drift_factor,
            "rev_count": new_cal.rev_count,
            "_correction": corr,
            "_before": before_cal,
            "_errors": errors,
            "_after_errors": after_errors,
        }
    finally:
        with contextlib.suppress(Exception):
            client.stop()
        await client.disconnect()
        if name is not None:
            server = fr.registered(name)
            fr.unregister(name)
            if server is not None:
                await server.aclose()


def config_section(result: dict[str, Any], side: float, runs: int) -> str:
    after = result["e_max_after_mm"]
    return (
        "# p3dx-rt calibrate umbmark: "
        f"{runs} runs each way on a {side:g} m square, E_max,syst {result['e_max_before_mm']:.1f} mm"
        + (f" -> {after:.1f} mm" if after is not None else "")
        + "\n[odometry]\n"
        f"ticks_mm = {result['ticks_mm']}\ndrift_factor = {result['drift_factor']}\nrev_count = {result['rev_count']}\n"
    )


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

    try:
        spec = parse_port_url(args.port)
    except ValueError as exc:
        return bad(str(exc))
    truth = args.truth or ("fake" if spec.kind == "fake" else "operator")
    if truth == "operator" and args.json and sys.stdin is None:
        return bad("--truth operator needs a terminal")
    if spec.kind != "fake" and not args.yes:
        answer = input(
            f"The robot on {args.port} will drive a {args.size:g} m square {2 * args.runs * (2 if args.apply else 1)} "
            "times. Clear the area and keep the STOP button at hand. Start? [y/N] "
        )
        if answer.strip().lower() not in ("y", "yes"):
            print("not started", file=sys.stderr)
            return FAIL
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))
    virtual = spec.kind == "fake" and not args.real_time and truth == "fake"

    async def main() -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        return await umbmark(
            args.port,
            side=args.size,
            runs=args.runs,
            truth_kind=truth,
            apply=args.apply,
            speed=args.speed,
            turn_speed=args.turn_speed,
            clock=loop.time if virtual else time.monotonic,
            log=log,
        )

    t0 = time.monotonic()
    try:
        result = run_virtual(main) if virtual else asyncio.run(main())
    except CalibrationError as exc:
        print(f"p3dx-rt calibrate: stopped: {exc} (the robot was stopped)", file=sys.stderr)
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
    return OK
