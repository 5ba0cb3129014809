"""The robot service: one asyncio loop that owns the link, the tick, the safety state and systemd.

`RobotService` holds its parts, each an object with its own tests: the `Ticker` (ticking.py: the
tick task, the step, the safety timer), the `Telemetry` (telemetry.py: listeners, events, the
per-tick record), the `LinkSupervisor` (link_supervisor.py: connect and reconnect) and the
`Commands` (commands.py: `submit`, the commands, the motion they decide over). It answers their
callbacks (it is the ticker's `TickHost` and the commands' `CommandHost`); its public command and
listener names are `ServiceFront`'s delegates (front.py) and `status()` is status.py's. This file
holds what ties them together: construction, `run()` and the shutdown, SIP intake, state changes
and the wire writes.

Concurrency model (docs/service.md has the full story)
- One event loop owns all state. SIPs arrive as transport callbacks (`_on_sip`); commands arrive as
  plain method calls on the loop (Zenoh callbacks hop over with `call_soon_threadsafe`).
- Phase-locked, the tick runs inside `_on_sip` (`Ticker.offer`); the controller step runs inline under a SIGALRM
  budget (`StepGuard`), on the worker thread after an overrun. An e-stop from another thread
  interrupts a step in progress (`interrupt_step`) so its E_STOP bytes never wait for it.
- Every velocity passes `SafetySupervisor.gate()`; every transition out of RUNNING writes zero
  velocity immediately, not at the next tick.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import gc
import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from p3dx_rt.authority import Authority, ResetPolicy
from p3dx_rt.collision import CollisionGuard
from p3dx_rt.config import ServiceConfig
from p3dx_rt.loopstats import LoopStats
from p3dx_rt.mapping import quantise_pair
from p3dx_rt.safety import (
    CommandRejected,
    SafetySupervisor,
    ServiceState,
    Transition,
)
from p3dx_rt.schedule import TickScheduler
from p3dx_rt.services.runtime.commands import Commands, ControllerFactory, default_controller
from p3dx_rt.services.runtime.front import ServiceFront
from p3dx_rt.services.runtime.link_supervisor import LinkCallbacks, LinkSupervisor, arcos_link_factory, describe_error
from p3dx_rt.services.runtime.loop_tools import tune_process
from p3dx_rt.services.runtime.robot_link import RobotLink
from p3dx_rt.services.runtime.status import service_status
from p3dx_rt.services.runtime.telemetry import LISTENER_KINDS, Telemetry
from p3dx_rt.services.runtime.ticking import Notifier, Ticker
from p3dx_rt.services.runtime.trajectory_prep import (
    PreparedTrajectory,
    check_feasible,
    prepare_trajectory,
)
from p3dx_rt.state import RobotState

if TYPE_CHECKING:
    from p3dx_rt.services.runtime.api import JSON


__all__ = [
    "RobotService",
    "CommandRejected",
    "ServiceState",
    "LISTENER_KINDS",
    "tune_process",
    "PreparedTrajectory",
    "prepare_trajectory",
    "check_feasible",
    "ServiceFailure",
]

log = logging.getLogger("p3dx_rt.service")

S = ServiceState


class ServiceFailure(RuntimeError):
    """The service cannot go on (a permanent link error, a crashed task): the process must exit non-zero."""


#: the default controller factory under the name the tests and benches import
_default_controller = default_controller


class RobotService(ServiceFront):
    """Loop + safety + driver + controller + systemd notify for one robot.

    Commands (`arm`, `disarm`, `start_trajectory`, `teleop`, `stop`, `estop`, `reset`, `heartbeat`,
    `owner_lost`) are synchronous, must be called on the service's event loop, return a small dict
    and raise `CommandRejected(reason)` when refused (nothing changes then).
    """

    def __init__(
        self,
        config: ServiceConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        controller_factory: ControllerFactory | None = None,
        client_factory: Callable[..., RobotLink] | None = None,
        notifier: Notifier | None = None,
    ) -> None:
        self.config = config
        self.clock = clock
        self.T = config.loop.period_s
        if notifier is None:
            from p3dx_rt.services.runtime.sdnotify import SdNotifier

            notifier = SdNotifier(clock=clock)
        self.notifier = notifier
        self.collision = CollisionGuard(
            config.safety.collision, period_s=self.T, max_speed_m_s=config.limits.max_speed_m_s
        )
        self.telemetry = Telemetry(
            clock, state_name=lambda: self.safety.state.value, guard_view=self.collision.telemetry
        )
        self.safety = SafetySupervisor(
            config.safety_limits(),
            config.safety_timeouts(),
            clock=clock,
            on_transition=self._on_transition,
            on_event=self._on_safety_event,
            stop_on_stall=config.safety.stop_on_stall,
            stop_on_bumper=config.safety.stop_on_bumper,
            collision=self.collision,
        )
        self.authority = Authority(ResetPolicy(config.safety.reset_by))
        self.status_parts: dict[str, Callable[[], JSON]] = {}  # front-ends' parts of status()
        self.stats = LoopStats(
            warn_s=config.warn_s,
            error_s=config.error_s,
            escalate_after=config.loop.escalate_after_misses,
            window=config.loop.stats_window,
        )
        self.client: RobotLink | None = None
        self.latest: RobotState | None = None
        self.commands_written = 0
        self.write_errors = 0
        self.estop_writes = 0
        self.last_command: tuple[int, int] = (0, 0)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._shutdown = asyncio.Event()
        self.last_write_t: float | None = None  # when a velocity last reached the wire
        self._started_at = clock()
        self.guard_corrections = 0  # commands lowered after the write by the same SIP's sonar readings
        self._wire: tuple[float, float] = (0.0, 0.0)  # the last gated command written (m/s, rad/s)
        self.exit_clean: bool | None = None
        self.failure: str | None = None  # why the service gave up (non-zero exit)
        self._tasks: list[asyncio.Task[None]] = []
        if client_factory is None:
            factory = arcos_link_factory(config, clock)
        else:
            factory = functools.partial(client_factory, config.port, clock=clock)
        self.commands = Commands(
            self,
            config=config,
            safety=self.safety,
            authority=self.authority,
            collision=self.collision,
            clock=clock,
            controller_factory=controller_factory or default_controller,
        )
        self.link = LinkSupervisor(factory, self._link_callbacks(), config.reconnect, clock=clock)
        self.ticker = Ticker(
            self,
            period_s=self.T,
            loop_config=config.loop,
            limits=config.limits,
            clock=clock,
            safety=self.safety,
            stats=self.stats,
            notifier=notifier,
            telemetry=self.telemetry,
        )

    # ================================================================= views of the parts (read-only)
    @property
    def connects(self) -> int:
        return self.link.connects

    @property
    def connect_failures(self) -> int:
        return self.link.connect_failures

    @property
    def scheduler(self) -> TickScheduler | None:
        return self.ticker.scheduler

    @property
    def inline_steps(self) -> int:
        return self.ticker.step.inline_steps

    @property
    def worker_steps(self) -> int:
        return self.ticker.step.worker_steps

    @property
    def compute_timeouts(self) -> int:
        return self.ticker.step.compute_timeouts

    @property
    def compute_errors(self) -> int:
        return self.ticker.step.compute_errors

    def interrupt_step(self) -> bool:
        """Thread-safe: abort an inline step in progress (call it before handing `estop()` to the loop)."""
        return self.ticker.interrupt_step()

    def estop_threadsafe(self, source: str = "remote") -> None:
        """E-stop from any thread: abort a step in progress, then run `estop()` on the loop."""
        loop = self._loop
        if loop is not None:
            loop.call_soon_threadsafe(self.estop, source)
        self.interrupt_step()  # after queueing: the loop runs estop() as soon as the step is aborted

    def tasks_alive(self) -> bool:
        return self.failure is None and all(not t.done() for t in self._tasks)

    def schedule_check(self) -> None:
        self.ticker.schedule_check()

    def event(self, kind: str, payload: JSON) -> None:
        self.telemetry.event(kind, payload)

    def new_motion(self) -> None:
        self.ticker.step.quarantine_left = 0  # a new motion does not inherit a hung-controller count

    def tick_index(self) -> int:
        sched = self.ticker.scheduler
        return sched.k if sched is not None else 0

    def request_shutdown(self) -> None:
        """Ask `run()` to stop the robot and return (safe to call from a signal handler on the loop)."""
        self._shutdown.set()

    # ================================================================= state changes
    def _on_transition(self, tr: Transition) -> None:
        log.info("state %s -> %s (%s)", tr.old.value, tr.new.value, tr.reason)
        if tr.old is S.RUNNING and tr.new is not S.RUNNING:
            self.commands.end_trajectory()
            if tr.new is not S.ESTOP:
                self._write_zero()  # now, not at the next tick
        self.telemetry.publish("state", tr.as_dict())
        with contextlib.suppress(Exception):
            self.notifier.status(tr.new.value)

    def _on_safety_event(self, kind: str, payload: JSON) -> None:
        if kind in ("fault", "estop", "warning"):
            log.warning("%s: %s", kind, payload)
        self.event(kind, payload)

    # ================================================================= run
    async def run(self) -> None:
        """Connect (and reconnect), tick, until `request_shutdown()`; then stop the robot cleanly."""
        self._loop = asyncio.get_running_loop()
        for warning in self.config.warnings():
            log.warning("%s", warning)
        # build the controller (and import numpy/pydantic models) now, not inside the first command
        self.commands.ensure_controller()
        import p3dx_rt.drivers.client  # noqa: F401 - import everything before the first tick
        import p3dx_rt.mapping  # noqa: F401 - (the write path)
        import p3dx_rt.trajectories  # noqa: F401

        # what exists now (modules, models, the controller) lives for the whole run: take it out
        # of the cyclic GC's generations so later collections stay short; done before any tick
        gc.collect()
        gc.freeze()
        # the precise timer needs our clock to be the real monotonic clock it sleeps on
        precise = self.config.loop.precise_timer and self.clock is time.monotonic
        self.ticker.start(self._loop, precise_timer=precise)
        conn = asyncio.create_task(self.link.run(), name="p3dx-connection")
        tick = asyncio.create_task(self.ticker.run(), name="p3dx-tick")
        self._tasks = [conn, tick]
        for task in self._tasks:
            task.add_done_callback(self._task_ended)
        try:
            await self._shutdown.wait()
        finally:
            await self._shutdown_sequence(conn, tick)
        if self.failure is not None:
            raise ServiceFailure(self.failure)

    def _task_ended(self, task: asyncio.Task[None]) -> None:
        """A long-lived task must not end before shutdown: if it does, fail loudly and exit non-zero."""
        if self._shutdown.is_set() or task.cancelled():
            return
        exc = task.exception()
        why = f"task {task.get_name()} ended unexpectedly: {describe_error(exc) if exc else 'returned'}"
        self.fail(why, exc)

    def fail(self, why: str, exc: BaseException | None = None) -> None:
        """Give up: zero velocity, a FAULT, no more watchdog pets, and a non-zero exit (systemd restarts us)."""
        if self.failure is not None:
            return
        self.failure = why
        log.critical("%s", why, exc_info=exc if exc is not None else None)
        with contextlib.suppress(Exception):
            self._write_zero()
        with contextlib.suppress(Exception):
            self.event("service_failure", {"reason": why})
        self._shutdown.set()

    async def _shutdown_sequence(self, conn: asyncio.Task[None], tick: asyncio.Task[None]) -> None:
        t0 = self.clock()
        budget = self.config.timeouts.shutdown_s
        self.link.stop()
        self.safety.begin_shutdown()
        self.notifier.stopping(self.state.value)
        for task in (tick, conn):
            task.cancel()
        for task in (tick, conn):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await asyncio.wait_for(task, timeout=max(0.05, budget / 4))
        clean = True
        client = self.client
        if client is not None and self.safety.linked:
            try:
                # VEL 0, RVEL 0, ENABLE 0, CLOSE (the driver's disconnect does exactly this order)
                await asyncio.wait_for(client.disconnect(), timeout=max(0.05, budget - (self.clock() - t0)))
            except Exception as exc:  # noqa: BLE001 - we are leaving anyway; say why
                clean = False
                log.error("orderly disconnect failed: %r", exc)
        elif client is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(client.disconnect(), timeout=0.1)
        self.safety.finish_shutdown()
        self.ticker.close()
        self.exit_clean = clean
        log.info("service stopped in %.3f s (clean=%s)", self.clock() - t0, clean)

    # ================================================================= the link's callbacks
    def _link_callbacks(self) -> LinkCallbacks:
        return LinkCallbacks(
            state=self._on_sip,
            attach=self._link_attached,
            detach=self._link_detached,
            connecting=self.safety.on_connecting,
            connected=self._link_connected,
            connect_failed=self._link_failed,
            lost=self._link_lost,
        )

    def _link_attached(self, client: RobotLink) -> None:
        self.client = client
        self.latest = None
        self.collision.forget()  # a new session restarts odometry: old readings cannot be aged
        self.ticker.link_changed()

    def _link_detached(self) -> None:
        self.client = None
        self.latest = None

    def _link_connected(self, client: RobotLink, first: bool) -> None:
        self.safety.on_connected()
        self._write_zero()
        self._send_enable(False)
        self._send_odometry(client)
        if self.safety.estop_latched:
            self._write_estop()
        if first:
            self.notifier.ready(self.state.value)
        log.info("connected to %s (%s)", self.config.port, client.identity)

    def _send_odometry(self, client: RobotLink) -> None:
        """The config's [odometry] constants as the robot's working values (lost at its power-off)."""
        packets = self.config.odometry.packets()
        if not packets:
            return
        for packet in packets:
            client.send(packet)
        log.info("odometry constants sent: %s", ", ".join(f"{n} {v}" for n, v in self.config.odometry.constants()))

    def _link_failed(self, why: str, retry_in_s: float | None) -> None:
        self.safety.on_connect_failed(why)
        if retry_in_s is None:
            self.fail(f"cannot connect to {self.config.port}: {why} (permanent; not retrying)")
            return
        self.event("connect_failed", {"error": why, "retry_in_s": retry_in_s})
        log.warning("connect to %s failed: %s (retry in %.2f s)", self.config.port, why, retry_in_s)

    def _link_lost(self, why: str) -> None:
        if self._shutdown.is_set():
            return
        self.safety.on_link_lost(why)
        self.latest = None
        self.ticker.link_lost()

    # ================================================================= SIPs
    def _on_sip(self, st: RobotState) -> None:
        """Every decoded SIP: update safety, publish odom, release a phase-locked tick."""
        self.latest = st
        sup = self.safety
        # RobotState's fields are already typed (bools, ints, floats): no conversions here
        sup.on_robot_state(
            st.t,
            v=st.v,
            omega=st.omega,
            stall=st.stall_left or st.stall_right,
            bumpers=(st.bumpers_front << 8) | st.bumpers_rear,  # SafetySupervisor keeps one packed mask
            battery_v=st.battery_v,
            estop_pressed=st.estop_pressed,
        )
        # the pose ages the guard's readings now; this SIP's readings join after the command is written
        self.collision.observe_pose(st.t, st.x, st.y, st.theta, st.v, sonar_on=bool(st.sonar or st.flags & 0b11110))
        if sup.state is S.STOPPING and not sup.shutting_down:
            sup.check(st.t)
        if self.ticker.offer(st) and self._loop is not None:
            # the waiting tick resumes first; odom publishing (JSON, Zenoh) queues behind it
            self._loop.call_soon(self._after_sip, st)
            return
        self._after_sip(st)

    def _after_sip(self, st: RobotState) -> None:
        """What a SIP teaches that the command just written did not need to wait for."""
        if st.sonar:
            self.collision.observe_readings(st.sonar)
            self._recheck_command()
        if self.telemetry.wants("odom"):
            self.telemetry.odom(st)
        self.ticker.schedule_check()

    def _recheck_command(self) -> None:
        """Lower the command on the wire at once if the readings that just arrived ask for it.

        The tick gated it against the readings up to the previous SIP (aged by odometry to this
        one); a nearer echo in this SIP corrects it within the same SIP cycle, not the next tick.
        """
        v, w = self._wire
        if (v or w) and self.safety.state is S.RUNNING:
            v2, w2 = self.safety.regate(v, w)
            if v2 != v or w2 != w:
                self.guard_corrections += 1
                self._write_velocity(v2, w2)

    # ================================================================= wire
    def _write_velocity(self, v: float, w: float) -> None:
        cmd = quantise_pair(v, w)  # the one rounding: the driver gets the integers it writes
        client = self.client
        if client is None or not self.safety.linked:
            return
        try:
            client.set_velocity(*cmd)
        except Exception as exc:  # noqa: BLE001 - the link-loss path handles the rest
            self.write_errors += 1
            log.warning("velocity write failed: %r", exc)
            return
        self.commands_written += 1
        self._wire = (v, w)
        self.last_command = cmd
        self.last_write_t = self.clock()

    def _write_zero(self) -> None:
        self.safety.limiter.reset()
        self._write_velocity(0.0, 0.0)

    # the hosts' names for the wire writes (`TickHost`, `CommandHost`): no extra hop on the hot path
    write_velocity = _write_velocity
    write_zero = _write_zero

    def _write_estop(self) -> None:
        client = self.client
        if client is None:
            return
        try:
            client.estop()
            self.estop_writes += 1
        except Exception as exc:  # noqa: BLE001
            self.write_errors += 1
            log.error("E_STOP write failed: %r", exc)

    def _send_enable(self, on: bool) -> None:
        client = self.client
        if client is None or not self.safety.linked:
            return
        try:
            client.enable(on)
        except Exception as exc:  # noqa: BLE001
            self.write_errors += 1
            log.warning("ENABLE %d write failed: %r", int(on), exc)

    write_estop = _write_estop
    send_enable = _send_enable

    # ================================================================= status
    def status(self) -> JSON:
        """Every part's state for the operator (`status` on the seam; the schema is `ServiceStatus`)."""
        return service_status(self, started_at=self._started_at, loop=self._loop)
