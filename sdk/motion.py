"""A motion this client owns: a trajectory `Run` or a `Teleop` stream, its lease and how it ended.

Both hold the lease the service returned and renew it with heartbeat queries; the `Robot` ends
them from the service's state changes (or, if those were lost, its telemetry), and each keeps the
tracking errors its telemetry showed and the collision guard's last hold, so the end names a cause.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from typing import TYPE_CHECKING

from p3dx_rt import schemas as S
from p3dx_rt.sdk.errors import MotionStopped, RobotLost, RobotRefused
from p3dx_rt.sdk.models import Outcome, RunResult, describe_stop, guard_hold
from p3dx_rt.sdk.streams import Subscription
from p3dx_rt.services.remote.client import Reply

if TYPE_CHECKING:
    from p3dx_rt.sdk.client import Robot

__all__ = ["Run", "Teleop"]


class _Motion:
    """What a Run and a Teleop share: the lease's heartbeat, the end of the motion, its cause."""

    kind = "motion"

    def __init__(self, robot: Robot, heartbeat_s: float) -> None:
        self.robot = robot
        self.heartbeat_s = heartbeat_s
        self.started_at = time.monotonic()
        self.ended_at: float | None = None
        self.ended = asyncio.Event()
        self.outcome: Outcome | None = None
        self.reason = ""
        self.we_stopped = False
        self.heartbeat_refused: str | None = None
        self._hb: asyncio.Task[None] | None = None
        self._n, self._sum_sq, self._max = 0, 0.0, 0.0  # running error figures: no list for endless runs
        self.guard_note: str | None = None  # the collision guard's last hold during the motion

    @property
    def done(self) -> bool:
        return self.ended.is_set()

    def _start_heartbeat(self) -> None:
        self._hb = asyncio.get_running_loop().create_task(self._heartbeat())

    async def _heartbeat(self) -> None:
        seq = 0
        while not self.done:
            await asyncio.sleep(self.heartbeat_s)
            seq += 1
            try:
                reply = await self.robot._call(self.robot.remote.heartbeat, seq, min(1.0, 4 * self.heartbeat_s))
            except RobotLost:
                return
            if reply is not None and not reply.ok:
                self.heartbeat_refused = reply.reason

    def _finish(self, outcome: Outcome, reason: str) -> None:
        if self.done:
            return
        if self.guard_note and outcome is not Outcome.FINISHED and "collision guard" not in reason:
            reason = f"{reason}; the cause: {self.guard_note}"  # the obstacle, not just its effect
        self.outcome, self.reason = outcome, reason
        self.ended_at = time.monotonic()
        self.ended.set()
        if self._hb is not None:
            self._hb.cancel()
        if self.robot._motion is self:
            self.robot._motion = None

    def _on_telemetry(self, msg: S.Telemetry) -> None:
        g = msg.guard
        if g is not None and g.limited:
            held = guard_hold(g, 1e-9) or guard_hold(g, -1e-9)
            if held and "holds" in held:
                self.guard_note = held
        err = msg.position_error_m  # finite and >= 0 (the schema checked it)
        if err is not None:
            self._n += 1
            self._sum_sq += err**2
            self._max = max(self._max, err)

    def result(self) -> RunResult:
        n = self._n
        return RunResult(
            outcome=self.outcome or Outcome.STOPPED,
            reason=self.reason,
            duration_s=(self.ended_at or time.monotonic()) - self.started_at,
            rms_position_error_m=math.sqrt(self._sum_sq / n) if n else None,
            max_position_error_m=self._max if n else None,
            samples=n,
        )

    async def _release(self) -> None:
        """Give the robot back: release the lease (a stop on the wire), a plain stop if unsupported."""
        self.we_stopped = True
        if self.done:
            return
        rep = await self.robot._call(self.robot.remote.release)
        if rep is not None and not rep.ok and "not supported" in rep.reason:
            await self.robot._call(self.robot.remote.simple, "stop")


class Run(_Motion):
    """A trajectory this client started and owns. `await run.wait()` gives its `RunResult`."""

    kind = "trajectory"

    def __init__(self, robot: Robot, reply: Reply, heartbeat_s: float, duration: float | None) -> None:
        super().__init__(robot, heartbeat_s)
        self.trajectory = str(reply.result.get("trajectory", "?"))
        d = reply.result.get("duration_s")
        self.planned_s: float | None = float(d) if isinstance(d, (int, float)) else None
        self.lease_s: float | None = reply.result.get("lease_s")
        self._limit: asyncio.TimerHandle | None = None
        if duration is not None:
            self._limit = asyncio.get_running_loop().call_later(duration, self._duration_up, duration)

    def _duration_up(self, duration: float) -> None:
        async def stop() -> None:
            with contextlib.suppress(Exception):
                await self._release()
            self._finish(Outcome.FINISHED, f"duration {duration:g} s elapsed")

        self.robot._spawn(stop())

    def _finish(self, outcome: Outcome, reason: str) -> None:
        if self._limit is not None:
            self._limit.cancel()
        super()._finish(outcome, reason)

    async def wait(self, timeout: float | None = None) -> RunResult:
        """Until the run ends; its result. Raises `RobotLost` if the service went away first."""
        await asyncio.wait_for(self.robot._until(self.ended), timeout)
        return self.result()

    async def cancel(self) -> RunResult:
        """Stop the run (release the lease; the robot stops at once) and return its result."""
        await self._release()
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(self.robot._until(self.ended), self.robot.remote.timeout)
        self._finish(Outcome.STOPPED, "released by its owner")
        return self.result()

    def telemetry(self, queue_size: int = 256) -> Subscription[S.Telemetry]:
        """Telemetry while the run lasts (the iterator ends with it)."""
        return Subscription(self.robot, "telemetry", S.Telemetry, queue_size, until=self)


class Teleop(_Motion):
    """Velocity setpoints (`await t.send(v, w)`); the service's dead-man stops the robot when they stop."""

    kind = "teleop"

    def __init__(self, robot: Robot, heartbeat_s: float) -> None:
        super().__init__(robot, heartbeat_s)
        self.seq = 0
        self.sent = False
        self.v = self.w = 0.0

    async def send(self, v: float, w: float = 0.0) -> None:
        """One setpoint (m/s, rad/s). Raises `RobotRefused` for the first, `MotionStopped` (with the
        cause) once the robot stopped taking them, `RobotLost` if the service is gone."""
        finite = math.isfinite(v) and math.isfinite(w)
        if not (finite and abs(v) <= S.MAX_SPEED_M_S and abs(w) <= S.MAX_TURN_RATE_RAD_S):
            raise ValueError(
                f"setpoint v={v!r} m/s, w={w!r} rad/s refused before sending: finite, |v| <= {S.MAX_SPEED_M_S} "
                f"and |w| <= {S.MAX_TURN_RATE_RAD_S:.3g} (the robot keeps the last good setpoint until the dead-man)"
            )
        if self.done:
            raise MotionStopped(describe_stop(self.outcome or Outcome.STOPPED, self.reason), self._outcome_name())
        self.seq += 1
        self.v, self.w = float(v), float(w)
        reply = await self.robot._call(self.robot.remote.teleop, self.v, self.w, self.seq)
        if reply is None:
            raise RobotLost(self.robot._no_answer())
        if not reply.ok:
            if not self.sent:
                raise RobotRefused("teleop", reply.reason, reply.owner, reply.code)
            self._finish(self.outcome or Outcome.STOPPED, self.reason or reply.reason)
            raise MotionStopped(describe_stop(self.outcome or Outcome.STOPPED, self.reason), self._outcome_name())
        if not self.sent:
            self.sent = True
            self.started_at = time.monotonic()
            self.robot._motion = self
            self._start_heartbeat()

    def _outcome_name(self) -> str:
        return (self.outcome or Outcome.STOPPED).value

    @property
    def hold(self) -> str | None:
        """The collision guard's hold on the last setpoint, as a sentence (None when not held)."""
        tel = self.robot.latest_telemetry
        return guard_hold(None if tel is None else tel.guard, self.v)

    async def __aenter__(self) -> Teleop:
        return self

    async def __aexit__(self, *_: object) -> None:
        if self.sent and not self.done:
            with contextlib.suppress(Exception):
                await self._release()
            self._finish(Outcome.STOPPED, "released by its owner")
