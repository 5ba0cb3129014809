"""Driving the UMBmark square and the truth sources, for `p3dx-rt calibrate umbmark`.

Why a module of its own: the same closed-loop legs and turns drive calibrate's simulated fake
through the ARCOS client (on a `VirtualTimeLoop`: simulated time) and a real robot through the
service (`calib_service.ServiceLink`); both give `states()`, `latest` and `set_velocity()`.
"""

from __future__ import annotations

import asyncio
import math
import selectors
import sys
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING, Any, TextIO

from p3dx_rt.services.remote.calib_service import OdoState

if TYPE_CHECKING:
    from p3dx_rt.drivers.client import ArcosClient
    from p3dx_rt.drivers.fake import FakeRobot
    from p3dx_rt.services.remote.calib_service import ServiceLink
    from p3dx_rt.state import RobotState
    from p3dx_rt.umbmark import OdometryCalibration, RunError

#: translational deceleration used by the leg profile (below the firmware's 0.3 m/s^2 ramp)
LEG_DECEL = 0.25
#: rotational deceleration of the turn profile, rad/s^2 (below the firmware's 100 deg/s^2)
TURN_DECEL = math.radians(80.0)
HEADING_GAIN = 1.5  # rad/s per rad of heading error on a leg
LATERAL_GAIN = 1.0  # rad/s per m of lateral offset on a leg
TURN_TOL = math.radians(0.25)


class CalibrationError(RuntimeError):
    """The procedure was stopped (timeout, stall, bump, guard, service stop, operator quit); the
    robot has been stopped."""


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

    def __init__(
        self, client: ArcosClient | ServiceLink, *, speed: float, turn_speed: float, clock: Callable[[], float]
    ) -> None:
        self.client = client
        self.speed = speed
        self.turn_speed = turn_speed
        self.clock = clock

    def _check(self, st: RobotState | OdoState, deadline: float, what: str) -> None:
        stopped = st.stopped if isinstance(st, OdoState) else None  # the service's own verdict
        if stopped:
            raise CalibrationError(f"{what}: {stopped}")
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

    async def leg(self, heading: float, length: float) -> Any:
        st0 = self.client.latest
        if st0 is None:  # settle() has seen a SIP before any leg
            raise CalibrationError("leg: no odometry from the robot yet")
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
        return await self.settle()

    async def turn_to(self, heading: float, *, stop: bool = True) -> Any:
        """Turn in place to `heading`; with `stop=False` the next leg takes over at once.

        A turn that ends inside TURN_TOL is rotating at the 2 deg/s floor: stopping it moves the
        heading by hundredths of a degree, and the leg holds the heading anyway, so waiting for
        the robot to stand between a turn and a leg only idles (about 0.5 s per corner through
        the service). The stop before a turn stays: a leg ends moving forward.
        """
        wmax = math.radians(self.turn_speed)
        deadline = self.clock() + 20.0
        async for st in self.client.states():
            self._check(st, deadline, "turn")
            err = _wrap(heading - st.theta)
            if abs(err) < TURN_TOL:
                break
            w = math.copysign(max(math.radians(2.0), min(wmax, math.sqrt(2.0 * TURN_DECEL * abs(err)))), err)
            self._send(0.0, w)
        return await self.settle() if stop else st

    async def square(
        self, side: float, direction: str, settled: Any = None
    ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """One UMBmark run from `settled` (a state `settle()` just returned; without one it
        settles first); returns the odometry (start, end) poses, the end one at rest."""
        st = settled if settled is not None else await self.settle()
        start = (st.x, st.y, st.theta)
        turn = math.pi / 2 if direction == "ccw" else -math.pi / 2
        for k in range(4):
            await self.leg(start[2] + k * turn, side)
            st = await self.turn_to(start[2] + (k + 1) * turn, stop=k == 3)
        return start, (st.x, st.y, st.theta)


# ---------------------------------------------------------------------------------------------
# truth sources


class FakeTruth:
    """The in-process fake robot's true pose."""

    moves_robot = False

    def __init__(self, robot: FakeRobot) -> None:
        self.robot = robot

    async def start(self, direction: str, run: int, odo: tuple[float, float, float]) -> tuple[float, float, float]:
        return self.robot.true_pose

    async def end(
        self, direction: str, run: int, odo_start: tuple[float, float, float], odo_end: tuple[float, float, float]
    ) -> tuple[float, float, float]:
        return self.robot.true_pose


class OperatorTruth:
    """The operator measures the end position from the start mark (x forward, y left, mm)."""

    moves_robot = True  # the operator puts it on the start mark before each run

    def __init__(self, ask: Callable[[str], str] = input, out: TextIO | None = None) -> None:
        self.ask = ask
        self.out = out or sys.stderr

    async def _ask(self, prompt: str) -> str:
        try:
            answer = await asyncio.to_thread(self.ask, prompt)
        except EOFError:
            raise CalibrationError("the input ended before the operator's answer (stdin closed)") from None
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


def _current_calibration(client: ArcosClient) -> OdometryCalibration:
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


def believed_wheelbase_m(cal: OdometryCalibration) -> float:
    """The wheelbase the firmware's RevCount implies: 8 RevCount / (pi TicksMM) mm."""
    from p3dx_rt.drivers.fake.config import REVCOUNT_TICKS

    return REVCOUNT_TICKS * cal.rev_count / (math.pi * cal.ticks_mm) / 1000.0


async def measure(
    driver: Driver, truth: FakeTruth | OperatorTruth, side: float, runs: int, log: Callable[[str], None]
) -> list[RunError]:
    from p3dx_rt.umbmark import run_error

    errors = []
    for direction in ("cw", "ccw"):
        for i in range(1, runs + 1):
            st = await driver.settle()
            t0 = await truth.start(direction, i, (st.x, st.y, st.theta))
            # an operator places the robot by hand after this settle: the square reads it again
            o0, o1 = await driver.square(side, direction, None if truth.moves_robot else st)
            t1 = await truth.end(direction, i, o0, o1)
            e = run_error(direction, o0, o1, t0, t1)
            log(f"  {direction} run {i}: return error x = {e.x * 1000:+.1f} mm, y = {e.y * 1000:+.1f} mm")
            errors.append(e)
    return errors


async def _send_calibration(client: ArcosClient, cal: OdometryCalibration) -> None:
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
