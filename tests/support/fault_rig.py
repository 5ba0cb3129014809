"""The fault table's rig: a `Row` of results, the `MotionMonitor` that judges unintended motion
from the robot's side, and `Rig` (fake robot + `FaultLink` + a real `RobotService`).

The rows built on it live in `fault_rows` (in-process) and `fault_procs` (subprocesses, the
commanding client's death); `tests/test_fault_*.py` run them with few repetitions and
`bench/bench_faults.py` with many. Unintended motion is judged from the robot side
(`FakeRobot.received_commands` and the true plant speed), cross-checked against the service's own
state transitions.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import math
import os
import socket
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer, register, unregister
from p3dx_rt.drivers.fault_proxy import FaultLink, FaultSpec, PtyFaultProxy
from p3dx_rt.drivers.proxy import register_link, unregister_link
from p3dx_rt.drivers.transports import proxy_factory
from p3dx_rt.safety import ServiceState

S = ServiceState
MOTION_CMDS = (Cmd.VEL, Cmd.RVEL, Cmd.VEL2)
#: Circle through the robot's start pose (0, 0) heading +x: centre (0, 1), R = 1 m, 0.25 m/s.
CIRCLE = {"type": "circle", "center_x": 0.0, "center_y": 1.0, "radius": 1.0, "omega": 0.25, "phase": -math.pi / 2}


def circle_through(st: Any) -> dict[str, Any]:
    """CIRCLE moved so that it starts at the robot's pose, heading its way (a re-start after a fault
    begins where the robot stopped, as `p3dx-rt client circle` does)."""
    if st is None:
        return dict(CIRCLE)
    r = CIRCLE["radius"]
    return {
        **CIRCLE,
        "center_x": st.x - r * math.sin(st.theta),
        "center_y": st.y + r * math.cos(st.theta),
        "phase": st.theta - math.pi / 2,
    }


#: A rise of true speed above this while the service is stopped counts as unintended motion.
RISE_V_M_S = 0.03
RISE_W_RAD_S = 0.1
#: Bytes from the service reach the fake within this (in-process / loopback); used to attribute
#: a command received just after a transition to the state it was sent in.
SEND_GRACE_S = 0.02


# ---------------------------------------------------------------------------------------------
# results


@dataclass
class Row:
    """One row of the fault table plus the checks that decide its pass."""

    name: str
    goal_detect_s: float | None = None
    goal_recover_s: float | None = None
    runs: int = 0
    crashes: int = 0
    unintended_motion: int = 0
    detect: list[float] = field(default_factory=list)
    recover: list[float] = field(default_factory=list)
    checks: dict[str, bool] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    unintended_samples: list[str] = field(default_factory=list)

    def check(self, name: str, ok: bool) -> None:
        self.checks[name] = self.checks.get(name, True) and bool(ok)

    @property
    def detect_s(self) -> float | None:
        return max(self.detect) if self.detect else None

    @property
    def recover_s(self) -> float | None:
        return max(self.recover) if self.recover else None

    @property
    def passed(self) -> bool:
        ok = self.runs > 0 and self.crashes == 0 and self.unintended_motion == 0 and all(self.checks.values())
        if self.goal_detect_s is not None:
            ok = ok and self.detect_s is not None and self.detect_s <= self.goal_detect_s
        if self.goal_recover_s is not None:
            ok = ok and self.recover_s is not None and self.recover_s <= self.goal_recover_s
        return ok

    def failed_checks(self) -> list[str]:
        out = [k for k, v in self.checks.items() if not v]
        if self.goal_detect_s is not None and (self.detect_s is None or self.detect_s > self.goal_detect_s):
            out.append(f"detect {self.detect_s} > {self.goal_detect_s}")
        if self.goal_recover_s is not None and (self.recover_s is None or self.recover_s > self.goal_recover_s):
            out.append(f"recover {self.recover_s} > {self.goal_recover_s}")
        if self.crashes:
            out.append(f"{self.crashes} crashes")
        if self.unintended_motion:
            out.append(f"{self.unintended_motion} unintended-motion events")
        return out

    def as_fault(self) -> dict[str, Any]:
        def r3(v: float | None) -> float | None:
            return None if v is None else round(v, 3)

        return {
            "name": self.name,
            "runs": self.runs,
            "crashes": self.crashes,
            "unintended_motion": self.unintended_motion,
            "detect_s": r3(self.detect_s),
            "recover_s": r3(self.recover_s),
            "pass": self.passed,
            "goal": _goal_text(self),
            "checks": self.checks,
            "notes": self.notes,
            "detect_p50_s": r3(statistics.median(self.detect)) if self.detect else None,
            "recover_p50_s": r3(statistics.median(self.recover)) if self.recover else None,
            **({"extra": self.extra} if self.extra else {}),
            **({"unintended_samples": self.unintended_samples[:5]} if self.unintended_samples else {}),
        }


def _goal_text(row: Row) -> str:
    parts = ["0 crashes", "0 unintended motion"]
    if row.goal_detect_s is not None:
        parts.append(f"detect <= {row.goal_detect_s:g} s")
    if row.goal_recover_s is not None:
        parts.append(f"recover <= {row.goal_recover_s:g} s")
    parts += list(row.checks)
    return "; ".join(parts)


# ---------------------------------------------------------------------------------------------
# observing motion


class MotionMonitor:
    """Judges unintended motion from the robot's side, against the service's state history.

    (a) every VEL/RVEL/VEL2 with a non-zero argument that the fake received must have been sent
        while the service was RUNNING (state looked up at arrival - `SEND_GRACE_S`);
    (b) the fake's true speed must never rise (by more than RISE_*) while the service is not
        RUNNING - a robot that was moving when the link broke may keep moving (that is the
        firmware watchdog's case) but it must never start or speed up.
    """

    def __init__(self, robot: FakeRobot, service: Any, clock: Callable[[], float] = time.monotonic) -> None:
        self.robot = robot
        self.service = service
        self.clock = clock
        self.times: list[float] = [clock()]
        self.states: list[ServiceState] = [service.state]
        self.samples = 0
        self.events: list[str] = []
        self._base: tuple[float, float] | None = None  # min |v|, |w| since leaving RUNNING
        self._cap = (0.0, 0.0)
        self._cmd_index = 0
        service.add_listener("state", self._on_state)
        self._task = asyncio.get_running_loop().create_task(self._sample())

    def _on_state(self, tr: dict[str, Any]) -> None:
        self.times.append(float(tr["t"]))
        self.states.append(ServiceState(tr["to"]))

    def state_at(self, t: float) -> ServiceState:
        i = bisect.bisect_right(self.times, t) - 1
        return self.states[max(0, i)]

    def running_within(self, t0: float, t1: float) -> bool:
        """Was the service RUNNING at some moment of [t0, t1]?"""
        i = max(0, bisect.bisect_right(self.times, t0) - 1)
        j = bisect.bisect_right(self.times, t1)
        return any(s is S.RUNNING for s in self.states[i:j])

    async def _sample(self) -> None:
        while True:
            await asyncio.sleep(0.02)
            self.poll()

    def poll(self) -> None:
        now = self.clock()
        v, w = self.robot.speeds
        av, aw = abs(v), abs(w)
        self.samples += 1
        if self.service.state is S.RUNNING:
            self._base = None
        else:
            if self._base is None:
                # what the robot may still do on its own: reach the setpoint it holds right now
                # (on a silently cut link the service's zero never arrives; the firmware
                # watchdog is the defence there), but never more
                sv = abs(self.robot.vel_cmd) / 1000 if self.robot.trans_mode == "vel" else 0.0
                sw = math.radians(abs(self.robot.rvel_cmd)) if self.robot.rot_mode == "vel" else 0.0
                self._base = (av, aw)
                self._cap = (max(av, sv), max(aw, sw))
            bv, bw = self._base
            cv, cw = self._cap
            if av > max(bv, cv) + RISE_V_M_S or aw > max(bw, cw) + RISE_W_RAD_S:
                self.events.append(
                    f"t={now:.3f}: true speed rose to v={v:.3f} m/s w={w:.3f} rad/s while "
                    f"{self.service.state.value} (from {bv:.3f}, {bw:.3f}; setpoint held "
                    f"{cv:.3f}, {cw:.3f})"
                )
                self._base = (av, aw)
                self._cap = (av, aw)
            else:
                self._base = (min(bv, av), min(bw, aw))
        cmds = self.robot.received_commands
        # the deque may have rotated; scan only the new tail
        new = list(cmds)[self._cmd_index :] if self._cmd_index <= len(cmds) else list(cmds)
        self._cmd_index = len(cmds)
        for t, c in new:
            if c.cmd in MOTION_CMDS and c.int_arg:
                st = self.state_at(t - SEND_GRACE_S)
                if st is not S.RUNNING and not self.running_within(t - SEND_GRACE_S, t):
                    self.events.append(f"t={t:.3f}: {c.name} {c.int_arg} received while the service was {st.value}")

    async def aclose(self) -> None:
        self.poll()
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task


async def wait_until(pred: Callable[[], bool], timeout: float, step: float = 0.005) -> float | None:
    """Poll ``pred``; the monotonic time it first held, or None after ``timeout``."""
    t_end = time.monotonic() + timeout
    while True:
        if pred():
            return time.monotonic()
        if time.monotonic() > t_end:
            return None
        await asyncio.sleep(step)


# ---------------------------------------------------------------------------------------------
# the rig: fake robot + fault link + real service


class NotifySocket:
    """A real AF_UNIX datagram socket standing in for systemd's NOTIFY_SOCKET; records messages."""

    def __init__(self) -> None:
        self.dir = tempfile.TemporaryDirectory(prefix="p3dx-notify-")
        self.path = os.path.join(self.dir.name, "notify.sock")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.setblocking(False)
        self.messages: list[tuple[float, list[str]]] = []
        asyncio.get_running_loop().add_reader(self.sock.fileno(), self._read)

    def _read(self) -> None:
        while True:
            try:
                data = self.sock.recv(4096)
            except (BlockingIOError, InterruptedError):
                return
            self.messages.append((time.monotonic(), data.decode(errors="replace").split("\n")))

    def times_of(self, key: str) -> list[float]:
        return [t for t, m in self.messages if key in m]

    def close(self) -> None:
        with contextlib.suppress(Exception):
            asyncio.get_running_loop().remove_reader(self.sock.fileno())
        self.sock.close()
        self.dir.cleanup()


class Rig:
    """A FakeRobot, a FaultLink in front of it and a RobotService using it, with teardown.

    ``front``: ``"tcp"`` = the service's ArcosClient opens the fake's real TCP server through the
    link (``transports.proxy_factory``); ``"proxy"`` = the service's config names the port as
    ``proxy+tcp://...?ctl=NAME`` with the link registered as NAME; ``"pty"`` = the service opens a
    pty of `PtyFaultProxy` as a serial port (a cut there is silent: the robot never hears the host
    leave, like a pulled cable). Every front uses the same link, so ``rig.link`` is the one to drive.
    """

    _names = 0

    def __init__(
        self,
        *,
        front: str = "tcp",
        seed: int = 1,
        period_s: float = 0.1,
        rx: FaultSpec | None = None,
        tx: FaultSpec | None = None,
        capture: bool = False,
        notify: bool = False,
        controller_factory: Callable[..., Any] | None = None,
        overrides: dict[str, Any] | None = None,
        robot_config: dict[str, Any] | None = None,
    ) -> None:
        self.front = front
        self.seed = seed
        self.period_s = period_s
        self.link = FaultLink(rx, tx, seed=seed, capture=capture)
        self.notify_wanted = notify
        self.controller_factory = controller_factory
        self.overrides = overrides or {}
        self.robot_config = robot_config or {}
        self.loop_errors: list[str] = []
        self.last_arm_refusal = ""

    async def __aenter__(self) -> Rig:
        from p3dx_rt.config import load_config
        from p3dx_rt.drivers.client import ArcosClient
        from p3dx_rt.services.runtime.robot_service import RobotService
        from p3dx_rt.services.runtime.sdnotify import SdNotifier

        loop = asyncio.get_running_loop()
        self._old_handler = loop.get_exception_handler()
        loop.set_exception_handler(self._loop_error)
        self.robot = FakeRobot(FakeRobotConfig(seed=self.seed, **self.robot_config))
        self.server = FakeRobotServer(self.robot)
        self.proxy: PtyFaultProxy | None = None
        Rig._names += 1
        self.name = f"faultrig{os.getpid()}x{Rig._names}"
        ov = dict(self.overrides)
        loop_cfg = {"period_s": self.period_s, **ov.pop("loop", {})}
        if self.front == "tcp":
            host, port = await self.server.serve_tcp("127.0.0.1", 0)
            url = f"tcp://{host}:{port}"
            config = load_config(port=url, loop=loop_cfg, **ov)
            link = self.link

            def client_factory(port_url: str, *, clock: Callable[[], float]) -> Any:
                # the same driver settings the service would choose, plus the fault link
                to = config.timeouts
                cycles = max(3, math.ceil(getattr(to, "link_lost_s", 0.3) / 0.1))
                return ArcosClient(
                    port_url,
                    keepalive_s=to.keepalive_s,
                    clock=clock,
                    sip_timeout_cycles=cycles,
                    transport_factory=proxy_factory(link),
                )
        elif self.front == "proxy":
            # the drivers' URL-level proxy through the service's own config and client
            host, port = await self.server.serve_tcp("127.0.0.1", 0)
            register_link(self.name, self.link)
            config = load_config(port=f"proxy+tcp://{host}:{port}?ctl={self.name}", loop=loop_cfg, **ov)
            client_factory = None  # type: ignore[assignment]
        elif self.front == "pty":
            register(self.name, self.server)
            self.proxy = PtyFaultProxy(f"fake://{self.name}", self.link)
            url = await self.proxy.start()
            config = load_config(port=url, loop=loop_cfg, **ov)
            client_factory = None  # type: ignore[assignment]
        else:
            raise ValueError(f"unknown front {self.front!r}")
        self.config = config
        self.notify = NotifySocket() if self.notify_wanted else None
        env = {"NOTIFY_SOCKET": self.notify.path, "WATCHDOG_USEC": "400000"} if self.notify else {}
        kwargs: dict[str, Any] = {"notifier": SdNotifier(env)}
        if client_factory is not None:
            kwargs["client_factory"] = client_factory
        if self.controller_factory is not None:
            kwargs["controller_factory"] = self.controller_factory
        self.service = RobotService(config, **kwargs)
        self.task = loop.create_task(self.service.run(), name="fault-rig-service")
        self.monitor = MotionMonitor(self.robot, self.service)
        if (
            await wait_until(lambda: self.service.state is S.IDLE or self.task.done(), 10) is None
            or self.service.state is not S.IDLE
        ):
            await self.__aexit__(None, None, None)
            raise RuntimeError(f"service did not reach IDLE (state {self.service.state.value})")
        return self

    def _loop_error(self, loop: asyncio.AbstractEventLoop, ctx: dict[str, Any]) -> None:
        self.loop_errors.append(str(ctx.get("exception") or ctx.get("message")))

    @property
    def crashed(self) -> bool:
        """The service task ended by itself, or a listener / the loop saw an exception."""
        return (self.task.done() and not self.service._shutdown.is_set()) or self.service.listener_errors > 0

    def cut(self, mode: str) -> None:
        if self.proxy is not None:
            self.proxy.cut(mode)  # a pty has no connection to close: always silent
        else:
            self.link.cut(mode)

    def restore(self) -> None:
        self.link.restore()

    def _arm_now(self) -> bool:
        from p3dx_rt.safety import CommandRejected

        try:
            self.service.arm()
        except CommandRejected as exc:
            self.last_arm_refusal = str(exc)
            return False
        self.last_arm_refusal = ""
        return True

    async def start_circle(self, timeout: float = 4.0) -> bool:
        """Arm (re-arm) and start the circle; True once the true plant is moving."""
        svc = self.service
        if svc.state is not S.READY:
            # arming needs the robot at rest: after a silent cut it may still be coasting down
            if await wait_until(lambda: self._arm_now(), 3.0, step=0.02) is None:
                return False
        if await wait_until(lambda: self.robot.motors_enabled, 2.0) is None:
            return False
        svc.start_trajectory(circle_through(svc.latest))
        return await wait_until(lambda: abs(self.robot.speeds[0]) > 0.1, timeout) is not None

    async def __aexit__(self, *exc: object) -> None:
        svc = self.service
        svc.request_shutdown()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(asyncio.shield(self.task), timeout=5)
        await self.monitor.aclose()
        if self.proxy is not None:
            await self.proxy.aclose()
        await self.server.aclose()
        unregister(self.name)
        if self.front == "proxy":
            unregister_link(self.name)
        if self.notify is not None:
            self.notify.close()
        asyncio.get_running_loop().set_exception_handler(self._old_handler)


def _finish_row(row: Row, rig: Rig) -> None:
    row.unintended_motion += len(rig.monitor.events)
    row.unintended_samples += rig.monitor.events[:5]
    if rig.crashed:
        row.crashes += 1
    if rig.loop_errors:
        row.crashes += 1
        row.notes.append(f"loop errors: {rig.loop_errors[:3]}")
