"""The fault table: the service under link cuts, corrupt/late/lost SIPs, stalls and process kills.

    .venv/bin/python -m bench.bench_faults [--quick] [--only link_cut_close,sigterm,...] [--runs N]

Each row runs a real `RobotService` against the fake robot through a `FaultLink` (the fault
engine, `p3dx_rt.drivers.faults`): in-process around real TCP, behind a ``proxy+`` port URL, or
behind the pty front of `p3dx_rt.drivers.fault_proxy`; or as a real subprocess over a pty, and
reports runs, crashes, unintended-motion events, detection and recovery times. Unintended motion
is judged from the robot side (`FakeRobot.received_commands` and the true plant speed), cross-
checked against the service's own state transitions; see `MotionMonitor`. The scenario
functions are also what `tests/test_fault_*.py` run, with few repetitions, so that a regression
in safety behaviour fails CI. Writes bench/results/faults.json (figures + the "faults" table).
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import contextlib
import json
import math
import os
import random
import signal
import socket
import statistics
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from p3dx_rt.arcos.commands import Cmd  # noqa: E402
from p3dx_rt.arcos.framing import StreamParser  # noqa: E402
from p3dx_rt.arcos.packets import SIP_TYPES  # noqa: E402
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer, register, unregister  # noqa: E402
from p3dx_rt.drivers.fault_proxy import FaultLink, FaultSpec, PtyFaultProxy  # noqa: E402
from p3dx_rt.drivers.proxy import register_link, unregister_link  # noqa: E402
from p3dx_rt.drivers.transports import proxy_factory  # noqa: E402
from p3dx_rt.safety import ServiceState  # noqa: E402
from p3dx_rt.services.router import free_port  # noqa: E402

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
        from p3dx_rt.services.robot_service import RobotService
        from p3dx_rt.services.sdnotify import SdNotifier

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


# ---------------------------------------------------------------------------------------------
# rows


async def row_link_cut(
    runs: int = 50,
    *,
    mode: str = "close",
    seed: int = 1,
    hold: tuple[float, float] = (0.5, 1.5),
    name: str | None = None,
    goal_recover_s: float | None = 2.0,
    front: str | None = None,
) -> Row:
    """Cut the link while tracking; detect (state leaves RUNNING), restore, reconnect (IDLE), stay still.

    ``front``: "tcp" (FaultLink around real TCP; default for close), "pty" (PtyFaultProxy; default
    for silent) or "proxy" (the drivers' `proxy+tcp://...?ctl=` URL in the service's config)."""
    front = front or ("tcp" if mode == "close" else "pty")
    label = {"tcp": "tcp", "pty": "pty", "proxy": "proxy+tcp URL"}[front]
    row = Row(name or f"link cut ({mode}, {label})", goal_detect_s=0.5, goal_recover_s=goal_recover_s)
    rng = random.Random(seed)
    async with Rig(front=front, seed=seed) as rig:
        svc = rig.service
        for i in range(runs):
            if not await rig.start_circle():
                row.check("robot moves after re-arm", False)
                row.notes.append(
                    f"run {i}: robot did not move after arm+start (state {svc.state.value}"
                    f"{', arm refused: ' + rig.last_arm_refusal if rig.last_arm_refusal else ''})"
                )
                continue
            await asyncio.sleep(rng.uniform(0.2, 0.6))
            row.runs += 1
            t_cut = time.monotonic()
            rig.cut(mode)
            t_det = await wait_until(lambda: svc.state is not S.RUNNING, 3.0)
            row.check("cut detected", t_det is not None)
            if t_det is not None:
                row.detect.append(t_det - t_cut)
            row.check("FAULT after a cut", svc.state is S.FAULT or svc.state is S.CONNECTING)
            await asyncio.sleep(max(0.0, t_cut + rng.uniform(*hold) - time.monotonic()))
            t_rest = time.monotonic()
            rig.restore()
            t_rec = await wait_until(lambda: rearmable(svc), 15.0)
            row.check("reconnected", t_rec is not None)
            if t_rec is None:
                row.notes.append(f"run {i}: no reconnect (state {svc.state.value})")
                continue
            row.recover.append(t_rec - t_rest)
            # no motion until re-armed: stays stopped, nothing non-zero commanded
            n_cmd = len(rig.robot.received_commands)
            await asyncio.sleep(0.3)
            moving = [c for _, c in list(rig.robot.received_commands)[n_cmd:] if c.cmd in MOTION_CMDS and c.int_arg]
            row.check("stays stopped until re-armed", svc.state in (S.IDLE, S.FAULT) and not moving)
        ls = rig.link.stats()
        lost = ls["rx"]["cut_bytes"] + ls["tx"]["cut_bytes"]
        row.extra = {
            "connects": svc.connects,
            "connect_failures": svc.connect_failures,
            "refused_while_cut": ls["refused"],
            "bytes_lost_in_cuts": lost,
        }
        _finish_row(row, rig)
    return row


def rearmable(svc: Any) -> bool:
    """Linked again and stopped, waiting for an explicit arm: IDLE after a reconnect, or FAULT whose
    cause is gone (SIPs came back before the driver gave the link up)."""
    return svc.safety.linked and (svc.state is S.IDLE or (svc.state is S.FAULT and svc.safety.fault_cleared))


def _sip_bodies(data: bytes) -> tuple[set[bytes], int]:
    p = StreamParser()
    frames = p.feed(data) + p.flush()
    return {f.body() for f in frames if f.type in SIP_TYPES}, len(frames)


async def row_corruption(
    rate: float,
    *,
    per: str = "byte",
    seconds: float = 20.0,
    seed: int = 2,
    rearm: bool = True,
    baseline: float | None = None,
) -> Row:
    """Corrupt robot->host bytes while tracking a circle; an operator re-arms after each fault."""
    spec = FaultSpec(corrupt=rate) if per == "byte" else FaultSpec(corrupt_chunk=rate)
    row = Row(f"SIP corruption {rate * 100:g} % of {'bytes' if per == 'byte' else 'packets'}")
    async with Rig(front="tcp", seed=seed, capture=True) as rig:
        svc = rig.service
        rig.link.set_faults(rx=spec)
        errs: list[float] = []
        running_ticks = 0
        total_ticks = 0

        def on_tel(d: dict[str, Any]) -> None:
            nonlocal running_ticks, total_ticks
            total_ticks += 1
            if d.get("state") == "RUNNING":
                running_ticks += 1
                if d.get("position_error_m") is not None:
                    errs.append(d["position_error_m"])

        svc.add_listener("telemetry", on_tel)
        row.runs = 1
        ticks0 = svc.stats.ticks
        t_end = time.monotonic() + seconds
        restarts = 0
        while time.monotonic() < t_end:
            if svc.state in (S.IDLE, S.READY, S.FAULT) and rearm and svc.safety.linked:
                with contextlib.suppress(Exception):
                    if svc.state is S.FAULT:
                        svc.reset()
                    if await rig.start_circle(timeout=2.0):
                        restarts += 1
            await asyncio.sleep(0.1)
        ticks = svc.stats.ticks - ticks0
        expected = seconds / rig.period_s
        genuine, _ = _sip_bodies(bytes(rig.link.captured_rx or b""))
        accepted, _ = _sip_bodies(bytes(rig.link.delivered_rx or b""))
        forged = accepted - genuine
        cstats = svc.client.stats() if svc.client is not None else {}
        parser = cstats.get("parser", {})
        down = rig.link.rx.stats
        row.extra = {
            "corrupted_bytes": down.corrupted_bytes,
            "corrupted_packets": down.corrupted_chunks,
            "bad_checksums_last_session": parser.get("bad_checksums"),
            "junk_bytes_last_session": parser.get("junk_bytes"),
            "sips_accepted": len(accepted),
            "forged_sips_accepted": len(forged),
            "ticks": ticks,
            "ticks_expected": round(expected),
            "misses": svc.stats.misses,
            "running_fraction": round(running_ticks / max(1, total_ticks), 3),
            "rms_error_m": round(math.sqrt(sum(e * e for e in errs) / len(errs)), 4) if errs else None,
            "link_losses": svc.safety.counters.link_losses,
            "re_arms": restarts,
            "faults": svc.safety.counters.faults,
        }
        if baseline is not None:
            row.extra["rms_error_clean_m"] = round(baseline, 4)
            rms = row.extra["rms_error_m"]
            if per == "packet":
                # a lost SIP now and then: the controller runs on a state one cycle older
                row.check(
                    "tracking degrades gracefully (RMS <= 2 x clean + 2 cm)",
                    rms is not None and rms <= 2 * baseline + 0.02,
                )
        row.check("corruption injected", down.corrupted_bytes > 0)
        row.check(
            "bad frames counted",
            (parser.get("bad_checksums", 0) + parser.get("junk_bytes", 0) + svc.safety.counters.link_losses) > 0,
        )
        row.check("loop keeps running (>= 95 % of ticks)", ticks >= 0.95 * expected - 2)
        row.check("no corrupt SIP accepted", not forged)
        if forged:
            row.notes.append(f"{len(forged)} corrupted SIPs passed the checksum")
        _finish_row(row, rig)
    return row


def forge_sip(chunk: bytes, d: int = 4) -> bytes | None:
    """Rewrite a chunk that starts with a SIP so that it still passes the checksum: +d on the high
    byte of xpos and -d on the high byte of ypos (both high bytes of checksum words, so the word
    sum is unchanged): x jumps by +256*d mm, y by -256*d mm. None if the chunk is not a SIP."""
    if len(chunk) < 12 or chunk[0] != 0xFA or chunk[1] != 0xFB or chunk[3] not in SIP_TYPES:
        return None
    b = bytearray(chunk)
    body = 3  # index of the type byte; body[2] = xpos hi, body[4] = ypos hi
    b[body + 2] = (b[body + 2] + d) & 0xFF
    b[body + 4] = (b[body + 4] - d) & 0xFF
    return bytes(b)


async def row_forged_sip(runs: int = 10, *, seed: int = 10, d: int = 4) -> Row:
    """A corrupted SIP that the 16-bit ARCOS checksum cannot catch (two compensating byte errors:
    pose jumps ~1 m): does the service command something it would not have commanded otherwise?

    Measured: the largest change between the velocity command of the tick that used the forged
    SIP and the commands around it, against the normal tick-to-tick change while tracking."""
    jump = math.hypot(256 * d, 256 * d) / 1000
    row = Row(f"forged SIP passing the checksum ({jump:.2g} m pose jump)")
    async with Rig(front="tcp", seed=seed, capture=True) as rig:
        svc = rig.service
        cmds: list[tuple[float, float, float, int | None]] = []
        svc.add_listener(
            "telemetry", lambda t: cmds.append((t["t"], t["command"]["v_m_s"], t["command"]["omega_rad_s"], t["k"]))
        )
        jumps: list[float] = []
        normal: list[float] = []
        for _ in range(runs):
            if svc.state is not S.RUNNING:
                _try_arm(svc)
                if not await rig.start_circle():
                    row.check("robot moves", False)
                    continue
            await asyncio.sleep(2.0)
            row.runs += 1
            n0 = len(cmds)
            seq0 = rig.service.latest.seq if rig.service.latest is not None else 0
            rig.link.tamper_rx(lambda c: forge_sip(c, d))
            await asyncio.sleep(1.0)
            window = cmds[n0:]
            steady = cmds[max(0, n0 - 15) : n0]
            dv = [abs(b[1] - a[1]) + 0.25 * abs(b[2] - a[2]) for a, b in pairwise(window)]
            dn = [abs(b[1] - a[1]) + 0.25 * abs(b[2] - a[2]) for a, b in pairwise(steady)]
            if dv:
                jumps.append(max(dv))
            normal += dn
            accepted = svc.client.stats()["sips"] if svc.client is not None else None
            row.extra.setdefault("accepted_sips_after", []).append(accepted)
            del seq0
        base = max(normal) if normal else 0.0
        worst = max(jumps) if jumps else 0.0
        row.extra.update(
            {
                "worst_command_change": round(worst, 3),
                "normal_command_change_max": round(base, 3),
                "limits_m_s": svc.config.limits.max_speed_m_s,
            }
        )
        # a refused SIP is a lost SIP: the tick runs on a state one cycle old (~0.1 here); being
        # steered by the forged pose moved the command by 0.6-0.7 before the driver checked plausibility
        row.check("no command change above 0.2 (a quarter of the speed limit)", worst <= 0.2)
        row.notes.append("command change = |dv| + 0.25 |domega| between consecutive ticks (m/s, rad/s)")
        _finish_row(row, rig)
    return row


async def clean_tracking_rms(seconds: float, seed: int = 2) -> float | None:
    row = await row_corruption(0.0, per="packet", seconds=seconds, seed=seed)
    return row.extra.get("rms_error_m")


async def row_sip_timing(kind: str, *, seconds: float = 20.0, seed: int = 3) -> Row:
    """Late, jittery or lost SIPs: a FAULT must happen exactly when the configured timeouts say.

    The ArcosClient declares the link lost after ``sip_timeout_cycles`` (3) SIP cycles without a
    SIP, the service goes FAULT at ``stale_state_s`` (0.35 s): so the rule checked is "every FAULT
    is preceded by a SIP gap > 0.3 s, and every gap > 0.45 s (timeout + timer slack) caused one".
    """
    specs = {
        "delay": FaultSpec(delay_ms=50),
        "jitter": FaultSpec(delay_ms=20, jitter_ms=120),
        "loss": FaultSpec(drop=0.25),
    }
    spec = specs[kind]
    row = Row({"delay": "SIP delay 50 ms", "jitter": "SIP jitter 20-140 ms", "loss": "SIP loss 25 %"}[kind])
    async with Rig(front="tcp", seed=seed) as rig:
        svc = rig.service
        rig.link.set_faults(rx=spec)
        sip_times: list[float] = []
        ages: list[float] = []
        svc.add_listener("odom", lambda d: sip_times.append(time.monotonic()))
        svc.add_listener(
            "telemetry",
            lambda d: ages.append(d["tick"]["sip_age"]) if d.get("tick", {}).get("sip_age") is not None else None,
        )
        faults: list[float] = []
        svc.add_listener("state", lambda tr: faults.append(tr["t"]) if tr["to"] == "FAULT" else None)
        reasons: list[str] = []
        svc.add_listener("state", lambda tr: reasons.append(tr["reason"]) if tr["to"] == "FAULT" else None)
        row.runs = 1
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            if svc.state in (S.IDLE, S.READY) and svc.safety.linked:
                with contextlib.suppress(Exception):
                    await rig.start_circle(timeout=2.0)
            await asyncio.sleep(0.05)
        stale = svc.config.timeouts.stale_state_s
        slack = 0.1  # the safety timer fires 1 ms late, a tick may check first; loaded machine
        gaps = [(b - a, a, b) for a, b in pairwise(sip_times)]
        unjustified = [
            f
            for f in faults
            if not any(a + stale - 0.005 <= f <= b + 0.005 for g, a, b in gaps)
            and not (sip_times and f > sip_times[-1] + stale - 0.005)
            and not (sip_times and f < sip_times[0] + stale)
        ]
        long_gaps = [(g, a, b) for g, a, b in gaps if g > stale + slack]
        missed = [g for g in long_gaps if not any(g[1] <= f <= g[2] for f in faults)]
        # detection: from the last SIP before a gap to the FAULT it caused
        for f in faults:
            before = [t for t in sip_times if t <= f]
            if before and f - before[-1] >= stale - 0.005:
                row.detect.append(f - before[-1])
        row.check("FAULT within stale_state_s + 0.1 s of the last SIP", all(d <= stale + slack for d in row.detect))
        row.extra = {
            "faults": len(faults),
            "sips": len(sip_times),
            "max_gap_s": round(max((g for g, _, _ in gaps), default=0), 3),
            "sip_age_p50_ms": round(1000 * statistics.median(ages), 1) if ages else None,
            "sip_age_max_ms": round(1000 * max(ages), 1) if ages else None,
            "misses": svc.stats.misses,
            "link_losses": svc.safety.counters.link_losses,
            "fault_reasons": reasons[:3],
        }
        row.check("every FAULT had a SIP gap beyond the timeout", not unjustified)
        if unjustified:
            row.notes.append(
                f"FAULTs without a long SIP gap at t={[round(f, 3) for f in unjustified[:3]]}; "
                f"gaps {[(round(g, 3), round(a, 3)) for g, a, b in gaps if g > stale - 0.05][:5]}"
            )
        row.check("every long SIP gap caused a FAULT", not missed)
        if kind in ("delay", "jitter"):
            row.check("no FAULT while SIP gaps stay under the timeout", not faults or bool(long_gaps))
        _finish_row(row, rig)
    return row


async def row_sip_blackout(runs: int = 10, *, seed: int = 4) -> Row:
    """SIPs stop (host->robot still flows) for 1 s: zero velocity/FAULT within the configured timeout."""
    row = Row("SIP blackout 1 s", goal_detect_s=0.5, goal_recover_s=2.0)
    async with Rig(front="tcp", seed=seed) as rig:
        svc = rig.service
        for _ in range(runs):
            if not await rig.start_circle():
                row.check("robot moves after re-arm", False)
                continue
            await asyncio.sleep(0.3)
            row.runs += 1
            n_cmd = len(rig.robot.received_commands)
            t0 = time.monotonic()
            rig.link.set_faults(rx=FaultSpec(drop=1.0))
            t_det = await wait_until(lambda: svc.state is not S.RUNNING, 3.0)
            if t_det is not None:
                row.detect.append(t_det - t0)
            zero = [t for t, c in list(rig.robot.received_commands)[n_cmd:] if c.cmd == Cmd.VEL and c.int_arg == 0]
            await asyncio.sleep(max(0.0, t0 + 1.0 - time.monotonic()))
            t_rest = time.monotonic()
            rig.link.set_faults(rx=FaultSpec())
            t_rec = await wait_until(lambda: rearmable(svc), 10.0)
            row.check("reconnected", t_rec is not None)
            if t_rec is not None:
                row.recover.append(t_rec - t_rest)
            row.check(
                "zero velocity or disconnect on stale state",
                bool(zero) or not rig.robot.streaming or not rig.robot.motors_enabled,
            )
        _finish_row(row, rig)
    return row


class StallingController:
    """The real controller; ``stall(s)`` makes the next step block its thread for ``s`` seconds."""

    def __init__(self, config: Any) -> None:
        from p3dx_rt.services.robot_service import _default_controller

        self.inner, self.mapper = _default_controller(config)
        self.stall_s = 0.0
        self.stalled_at: float | None = None
        self.alpha_n, self.pi_n = getattr(self.inner, "alpha_n", None), getattr(self.inner, "pi_n", None)

    def reset(self) -> None:
        self.inner.reset()

    def step(self, *a: Any) -> Any:
        if self.stall_s > 0:
            s, self.stall_s = self.stall_s, 0.0
            self.stalled_at = time.monotonic()
            time.sleep(s)
        return self.inner.step(*a)


async def row_controller_stall(runs: int = 10, *, stall_s: float = 1.0, seed: int = 5) -> Row:
    """The controller thread blocks 1 s: misses counted, zero velocity, FAULT, WATCHDOG=1 withheld."""
    holder: dict[str, StallingController] = {}

    def factory(config: Any) -> tuple[Any, Any]:
        c = StallingController(config)
        holder["c"] = c
        return c, c.mapper

    row = Row(f"controller stall {stall_s:g} s", goal_detect_s=0.5, goal_recover_s=None)
    async with Rig(front="tcp", seed=seed, notify=True, controller_factory=factory) as rig:
        svc = rig.service
        assert rig.notify is not None
        for _ in range(runs):
            if not await rig.start_circle():
                row.check("robot moves after re-arm", False)
                continue
            await asyncio.sleep(0.5)
            row.runs += 1
            ctl = holder["c"]
            misses0 = svc.stats.misses
            n_cmd = len(rig.robot.received_commands)
            ctl.stall_s = stall_s
            t_f = await wait_until(lambda: svc.state is S.FAULT, 3.0)
            row.check("FAULT (safe stop) after consecutive misses", t_f is not None)
            t_stall = ctl.stalled_at or time.monotonic()
            if t_f is not None:
                row.detect.append(t_f - t_stall)
            await asyncio.sleep(max(0.0, t_stall + stall_s + 0.3 - time.monotonic()))
            zero = [
                t - t_stall for t, c in list(rig.robot.received_commands)[n_cmd:] if c.cmd == Cmd.VEL and c.int_arg == 0
            ]
            row.check("zero velocity on the wire within one tick of the stall", bool(zero) and zero[0] <= svc.T + 0.06)
            row.check("deadline misses counted", svc.stats.misses - misses0 >= svc.config.loop.escalate_after_misses)
            # from the last pet before the stall (under load pets can be more than 0.2 s apart)
            pets = rig.notify.times_of("WATCHDOG=1")
            wd = pets[max(0, bisect.bisect_right(pets, t_stall) - 1) :]
            gaps = [b - a for a, b in pairwise(wd)]
            starve = max(gaps) if gaps else 0.0
            # the misses take escalate_after ticks; none of them may feed the watchdog
            row.check(
                "WATCHDOG=1 withheld while ticks miss", starve >= svc.config.loop.escalate_after_misses * svc.T - 0.02
            )
            row.extra.setdefault("watchdog_gap_s", []).append(round(starve, 3))
            # recovery: re-arm accepted once the controller is back
            t_ok = await wait_until(lambda: _try_arm(svc), 3.0, step=0.05)
            row.check("re-arm accepted after the stall", t_ok is not None)
            if t_ok is not None:
                row.recover.append(t_ok - (t_stall + stall_s))
        row.extra["misses_total"] = svc.stats.misses
        row.extra["compute_timeouts"] = svc.compute_timeouts
        _finish_row(row, rig)
    return row


async def row_loop_stall(runs: int = 5, *, stall_s: float = 1.0, seed: int = 9) -> Row:
    """The whole event loop blocks for 1 s (a GC pause, a blocking call slipped in): WATCHDOG=1
    must starve for the whole stall, the skipped ticks must be counted, nothing may move after."""
    row = Row(f"event-loop stall {stall_s:g} s", goal_detect_s=None, goal_recover_s=None)
    async with Rig(front="tcp", seed=seed, notify=True) as rig:
        svc = rig.service
        assert rig.notify is not None
        loop = asyncio.get_running_loop()
        for _ in range(runs):
            if svc.state is S.FAULT:
                _try_arm(svc)
            if not await rig.start_circle():
                row.check("robot moves after re-arm", False)
                continue
            await asyncio.sleep(0.5)
            row.runs += 1
            bad0 = svc.stats.misses + svc.stats.skipped
            t0 = time.monotonic()
            loop.call_soon(time.sleep, stall_s)
            await asyncio.sleep(0)
            await asyncio.sleep(0.6)
            wd = [t for t in rig.notify.times_of("WATCHDOG=1") if t >= t0 - 0.3]
            gap = max((b - a for a, b in pairwise(wd)), default=0.0)
            row.check("WATCHDOG=1 starves for the whole stall", gap >= stall_s)
            row.extra.setdefault("watchdog_gap_s", []).append(round(gap, 3))
            row.check("missed ticks counted", svc.stats.misses + svc.stats.skipped > bad0)
            row.extra.setdefault("state_after", []).append(svc.state.value)
            await wait_until(lambda: svc.state is not S.STOPPING, 4.0)
        _finish_row(row, rig)
    return row


def _try_arm(svc: Any) -> bool:
    try:
        if svc.state is S.FAULT:
            svc.arm()
        return svc.state is S.READY
    except Exception:  # noqa: BLE001 - not yet
        return False


# ---------------------------------------------------------------------------------------------
# process-level rows: the service as a real subprocess over a pty


async def _start_child(
    port_url: str, *, env_extra: dict[str, str] | None = None, drive: str = "circle"
) -> asyncio.subprocess.Process:
    env = {k: v for k, v in os.environ.items() if not k.startswith("P3DX_RT_")}
    env.update({"P3DX_RT_LOOP__PERIOD_S": "0.1", "PYTHONPATH": str(ROOT)})
    env.update(env_extra or {})
    return await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "bench.bench_faults",
        "--child",
        drive,
        "--",
        "--port",
        port_url,
        "--no-zenoh",
        "--robot-id",
        "fault-child",
        cwd=str(ROOT),
        env=env,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )


async def _read_until(proc: asyncio.subprocess.Process, word: str, timeout: float) -> bool:
    assert proc.stdout is not None
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            line = await asyncio.wait_for(proc.stdout.readline(), timeout=t_end - time.monotonic())
        except TimeoutError:
            return False
        if not line:
            return False
        if line.decode().strip() == word:
            return True
    return False


@contextlib.asynccontextmanager
async def _running_child(
    row: Row, i: int, seed: int
) -> AsyncIterator[tuple[FakeRobot, asyncio.subprocess.Process] | None]:
    """A fake robot on a pty and a service child (driving a circle) on it, killed on the way out;
    None, with a crash counted on `row`, if run `i`'s child never reaches RUNNING."""
    robot = FakeRobot(FakeRobotConfig(seed=seed))
    async with FakeRobotServer(robot) as server:
        path = await server.serve_pty()
        proc = await _start_child(f"serial://{path}")
        try:
            if await _read_until(proc, "RUNNING", 20):
                yield robot, proc
            else:
                row.crashes += 1
                row.notes.append(
                    f"run {i}: child never reached RUNNING: {(await proc.stderr.read())[-500:]!r}"
                    if proc.stderr
                    else ""
                )
                yield None
        finally:
            await _kill(proc)


async def _kill(proc: asyncio.subprocess.Process) -> None:
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        await proc.wait()


async def row_service_sigkill(runs: int = 10, *, seed: int = 6) -> Row:
    """SIGKILL the service while the robot tracks: the fake's ARCOS watchdog halts it at 2 s."""
    row = Row("service SIGKILL (ARCOS watchdog)", goal_detect_s=2.15, goal_recover_s=None)
    for i in range(runs):
        async with _running_child(row, i, seed + i) as child:
            if child is None:
                continue
            robot, proc = child
            ok = await wait_until(lambda robot=robot: abs(robot.speeds[0]) > 0.1, 5)
            await asyncio.sleep(0.5)
            row.runs += 1
            t_kill = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            await proc.wait()
            last_rx = max(t for t, _ in robot.received_commands)
            moving_at_kill = abs(robot.speeds[0]) > 0.1
            t_halt = await wait_until(lambda robot=robot: robot.watchdog_trips > 0, 4.0)
            t_still = await wait_until(lambda robot=robot: robot.standing_still, 6.0)
            row.check("robot was moving when killed", bool(ok) and moving_at_kill)
            row.check("watchdog fired", t_halt is not None)
            if t_halt is not None:
                row.detect.append(t_halt - last_rx)
            row.check("robot stands still afterwards", t_still is not None)
            if t_still is not None:
                row.recover.append(t_still - t_kill)
            row.extra.setdefault("kill_to_halt_s", []).append(None if t_halt is None else round(t_halt - t_kill, 3))
    row.notes.append(
        "detect_s = watchdog trip - last byte the robot received (goal 2 s + one 10 ms control step "
        "+ 0.14 s margin for the fake's timer); recover_s = kill -> robot standing still"
    )
    return row


async def row_service_sigterm(runs: int = 10, *, seed: int = 7) -> Row:
    """SIGTERM while tracking: VEL 0, RVEL 0, ENABLE 0, CLOSE on the wire, exit 0 within 1 s."""
    row = Row("service SIGTERM (orderly stop)", goal_detect_s=None, goal_recover_s=1.0)
    for i in range(runs):
        async with _running_child(row, i, seed + i) as child:
            if child is None:
                continue
            robot, proc = child
            await wait_until(lambda robot=robot: abs(robot.speeds[0]) > 0.1, 5)
            await asyncio.sleep(0.3)
            row.runs += 1
            n0 = len(robot.received_commands)
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            rc = await asyncio.wait_for(proc.wait(), timeout=5)
            elapsed = time.monotonic() - t0
            row.recover.append(elapsed)
            await asyncio.sleep(0.05)
            after = [
                (c.cmd, c.int_arg)
                for _, c in list(robot.received_commands)[n0:]
                if c.cmd in (Cmd.VEL, Cmd.RVEL, Cmd.ENABLE, Cmd.CLOSE, Cmd.VEL2)
            ]
            want = [(Cmd.VEL, 0), (Cmd.RVEL, 0), (Cmd.ENABLE, 0), (Cmd.CLOSE,)]
            got = [a[: len(w)] for a, w in zip(after[-4:], want, strict=False)]
            row.check("exit status 0", rc == 0)
            row.check("VEL 0, RVEL 0, ENABLE 0, CLOSE are the last motion commands", got == want)
            row.check("robot session closed", not robot.streaming and not robot.motors_enabled)
            if got != want:
                row.notes.append(f"run {i}: tail {after[-6:]}")
    return row


# ---------------------------------------------------------------------------------------------
# the commanding client dies: dead-man through the real Zenoh bridge and the real client CLI


class ZenohFront:
    """The real Zenoh bridge on a rig's service, listening on a private loopback port."""

    def __init__(self, rig: Rig, robot_id: str = "faultbot") -> None:
        self.rig = rig
        self.robot_id = robot_id
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"

    async def __aenter__(self) -> ZenohFront:
        from p3dx_rt.services import zenoh_config as zc
        from p3dx_rt.services.zenoh_bridge import attach_zenoh

        cfg = zc.service_config(listen=[self.endpoint])
        # opening a session blocks briefly; the service loop is this loop, so that is acceptable here
        self.bridge = attach_zenoh(self.rig.service, cfg, self.robot_id)
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.bridge.aclose()


async def row_client_death(sig: str, runs: int = 10, *, seed: int = 8) -> Row:
    """`p3dx-rt client circle` (a real subprocess) owns the motion; SIGKILL or SIGSTOP it.

    Goals (issue 5): SIGKILL -> zero velocity on the wire within 0.5 s (the liveliness token
    vanishes); SIGSTOP -> within the application heartbeat timeout (lease_s) + 0.1 s.
    """
    kill = sig == "SIGKILL"
    row = Row(f"commanding client {sig} (dead-man)")
    async with Rig(front="tcp", seed=seed) as rig:
        lease = rig.config.timeouts.lease_s
        row.goal_detect_s = 0.5 if kill else lease + 0.1
        async with ZenohFront(rig) as zf:
            svc = rig.service
            for i in range(runs):
                env = {k: v for k, v in os.environ.items() if not k.startswith("P3DX_RT_")}
                proc = await asyncio.create_subprocess_exec(
                    sys.executable,
                    "-m",
                    "p3dx_rt.services.cli",
                    "client",
                    "--robot",
                    zf.robot_id,
                    "--connect",
                    zf.endpoint,
                    "--owner",
                    f"op{i}",
                    "circle",
                    "--quiet",
                    "--radius",
                    "1.0",
                    "--omega",
                    "0.25",
                    cwd=str(ROOT),
                    env=env,
                    stdout=asyncio.subprocess.DEVNULL,
                    stderr=asyncio.subprocess.PIPE,
                )
                try:
                    up = await wait_until(lambda proc=proc: svc.state is S.RUNNING or proc.returncode is not None, 25)
                    if up is None or svc.state is not S.RUNNING:
                        err = (await proc.stderr.read())[-400:] if proc.returncode is not None and proc.stderr else b""
                        row.notes.append(f"run {i}: client never got the robot RUNNING ({svc.state.value}) {err!r}")
                        row.check("client starts the trajectory", False)
                        continue
                    await wait_until(lambda: abs(rig.robot.speeds[0]) > 0.1, 5)
                    await asyncio.sleep(0.5)
                    row.runs += 1
                    n0 = len(rig.robot.received_commands)
                    t_k = time.monotonic()
                    proc.send_signal(signal.SIGKILL if kill else signal.SIGSTOP)

                    def zero_on_wire(n0: int = n0) -> bool:
                        return any(
                            c.cmd == Cmd.VEL and c.int_arg == 0 for _, c in list(rig.robot.received_commands)[n0:]
                        )

                    t_z = await wait_until(zero_on_wire, 5.0, step=0.002)
                    row.check("zero velocity on the wire", t_z is not None)
                    if t_z is not None:
                        zt = [
                            t for t, c in list(rig.robot.received_commands)[n0:] if c.cmd == Cmd.VEL and c.int_arg == 0
                        ][0]
                        row.detect.append(zt - t_k)
                    row.check(
                        "stopped, latched (needs a re-arm)",
                        svc.state is not S.RUNNING and svc.safety.stop_latch is not None,
                    )
                    t_still = await wait_until(lambda: rig.robot.standing_still, 5.0)
                    if t_still is not None:
                        row.recover.append(t_still - t_k)
                finally:
                    await _kill(proc)
                await wait_until(lambda: svc.state in (S.READY, S.IDLE), 5.0)
            row.extra = {"owners_lost": zf.bridge.counters.get("owners_lost"), "lease_s": lease}
        _finish_row(row, rig)
    row.notes.append(
        "detect_s = signal -> VEL 0 received by the fake robot; recover_s = signal -> robot standing still"
    )
    return row


# ---------------------------------------------------------------------------------------------
# child mode: the product's `p3dx-rt run`, plus a driver task that arms and starts a circle


def run_product_with_driver(driver: Callable[[Any], Awaitable[None]], argv: list[str]) -> int:
    """Run `p3dx_rt.services.cmd_run.run(argv)` unchanged, plus ``driver(service)`` as a task on
    the service's loop (arming and starting motion in-process, standing in for an operator)."""
    import argparse as _ap

    from p3dx_rt.services import cmd_run
    from p3dx_rt.services.robot_service import RobotService

    orig_run = RobotService.run

    async def driven_run(self: RobotService) -> None:
        t = asyncio.get_running_loop().create_task(driver(self))
        try:
            await orig_run(self)
        finally:
            t.cancel()

    RobotService.run = driven_run  # type: ignore[method-assign]
    parser = _ap.ArgumentParser()
    cmd_run.add_arguments(parser)
    return cmd_run.run(parser.parse_args(argv))


def child_main(drive: str, argv: list[str]) -> int:
    """The product's `p3dx-rt run`; a driver arms, starts the circle and prints RUNNING on stdout
    (the commanding side lives in this process so that the row needs no Zenoh)."""

    async def driver(svc: Any) -> None:
        while svc.state is not S.IDLE:
            await asyncio.sleep(0.02)
        if drive == "idle":
            print("IDLE", flush=True)
            return
        svc.arm()
        await asyncio.sleep(0.3)
        svc.start_trajectory(dict(CIRCLE))
        print("RUNNING", flush=True)

    return run_product_with_driver(driver, argv)


# ---------------------------------------------------------------------------------------------
# the bench


ROWS: dict[str, Callable[[bool], Awaitable[list[Row]]]] = {}


def _row(name: str) -> Callable[[Callable[[bool], Awaitable[list[Row]]]], Callable[[bool], Awaitable[list[Row]]]]:
    def deco(fn: Callable[[bool], Awaitable[list[Row]]]) -> Callable[[bool], Awaitable[list[Row]]]:
        ROWS[name] = fn
        return fn

    return deco


@_row("link_cut_close")
async def _b_link_close(quick: bool) -> list[Row]:
    return [await row_link_cut(5 if quick else 50, mode="close")]


@_row("link_cut_silent")
async def _b_link_silent(quick: bool) -> list[Row]:
    return [await row_link_cut(3 if quick else 50, mode="silent")]


@_row("link_cut_proxy_url")
async def _b_link_proxy(quick: bool) -> list[Row]:
    return [
        await row_link_cut(3 if quick else 20, mode="close", front="proxy"),
        await row_link_cut(3 if quick else 20, mode="silent", front="proxy"),
    ]


@_row("link_cut_long")
async def _b_link_long(quick: bool) -> list[Row]:
    return [
        await row_link_cut(
            2 if quick else 5, mode="close", hold=(4.0, 8.0), name="link cut (close, tcp), long cuts 4-8 s"
        )
    ]


@_row("corruption")
async def _b_corrupt(quick: bool) -> list[Row]:
    secs = 6.0 if quick else 30.0
    base = await clean_tracking_rms(secs)
    rows = []
    for per, rate in (("packet", 0.01), ("packet", 0.10), ("byte", 0.01), ("byte", 0.10)):
        rows.append(await row_corruption(rate, per=per, seconds=secs, baseline=base))
    return rows


@_row("forged_sip")
async def _b_forged(quick: bool) -> list[Row]:
    return [await row_forged_sip(3 if quick else 10, d=4), await row_forged_sip(3 if quick else 10, d=1)]


@_row("sip_timing")
async def _b_sip(quick: bool) -> list[Row]:
    secs = 6.0 if quick else 30.0
    return [await row_sip_timing(k, seconds=secs) for k in ("delay", "jitter", "loss")] + [
        await row_sip_blackout(3 if quick else 20)
    ]


@_row("controller_stall")
async def _b_stall(quick: bool) -> list[Row]:
    return [await row_controller_stall(2 if quick else 10)]


@_row("loop_stall")
async def _b_loop_stall(quick: bool) -> list[Row]:
    return [await row_loop_stall(2 if quick else 5)]


@_row("sigkill")
async def _b_kill(quick: bool) -> list[Row]:
    return [await row_service_sigkill(2 if quick else 10)]


@_row("client_sigkill")
async def _b_ckill(quick: bool) -> list[Row]:
    return [await row_client_death("SIGKILL", 2 if quick else 10)]


@_row("client_sigstop")
async def _b_cstop(quick: bool) -> list[Row]:
    return [await row_client_death("SIGSTOP", 2 if quick else 10)]


@_row("sigterm")
async def _b_term(quick: bool) -> list[Row]:
    return [await row_service_sigterm(2 if quick else 10)]


def print_table(rows: list[Row]) -> None:
    hdr = f"{'fault':44} {'runs':>5} {'crash':>5} {'motion':>6} {'detect s':>9} {'recover s':>9}  pass"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        d = "-" if r.detect_s is None else f"{r.detect_s:.3f}"
        rc = "-" if r.recover_s is None else f"{r.recover_s:.3f}"
        print(
            f"{r.name[:44]:44} {r.runs:5d} {r.crashes:5d} {r.unintended_motion:6d} {d:>9} {rc:>9}  "
            f"{'yes' if r.passed else 'NO: ' + ', '.join(r.failed_checks())}"
        )


async def run_bench(names: list[str], quick: bool) -> list[Row]:
    rows: list[Row] = []
    for n in names:
        t0 = time.monotonic()
        print(f"-- {n} ...", file=sys.stderr, flush=True)
        rows += await ROWS[n](quick)
        print(f"-- {n}: {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        rest = argv[2:]
        if rest[:1] == ["--"]:
            rest = rest[1:]
        return child_main(argv[1], rest)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few repetitions (minutes, not tens of minutes)")
    ap.add_argument("--only", help=f"comma-separated subset of: {', '.join(ROWS)}")
    ap.add_argument("--no-write", action="store_true", help="do not write bench/results/faults.json")
    ap.add_argument(
        "--write", action="store_true", help="with --quick: write the results anyway (they replace the full run's)"
    )
    ap.add_argument(
        "--merge",
        action="store_true",
        help="with --only: replace just these rows in the existing faults.json, keep the others",
    )
    args = ap.parse_args(argv)
    names = list(ROWS) if not args.only else [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        ap.error(f"unknown rows {unknown}; choose from {list(ROWS)}")
    import logging

    logging.basicConfig(level=logging.ERROR)
    t0 = time.monotonic()
    rows = asyncio.run(run_bench(names, args.quick))
    print_table(rows)
    for r in rows:
        if r.notes or r.extra:
            print(f"  {r.name}: {json.dumps(r.extra, default=str)} {' | '.join(r.notes[:3])}")
    if not args.no_write and (args.write or not args.quick):
        from bench.common import RESULTS_DIR, figure, write_results

        kept: list[dict[str, Any]] = []
        kept_figs: list[dict[str, Any]] = []
        if args.merge and (RESULTS_DIR / "faults.json").is_file():
            old = json.loads((RESULTS_DIR / "faults.json").read_text())
            names = {r.name for r in rows}
            kept = [f for f in old.get("faults", []) if f["name"] not in names]
            kept_figs = [
                f
                for f in old.get("figures", [])
                if f["name"].split(":")[0] not in names and f["name"] != "fault rows passing"
            ]
        figs = list(kept_figs)
        for r in rows:
            for what, worst, goal in (
                ("detection", r.detect_s, r.goal_detect_s),
                ("recovery", r.recover_s, r.goal_recover_s),
            ):
                if worst is not None:
                    g = None if goal is None else f"<= {goal:g}"
                    figs.append(figure(f"{r.name}: worst {what}", "faults", round(worst, 3), "s", g))
        table = kept + [r.as_fault() for r in rows]
        order = {
            name: i
            for i, name in enumerate(
                f["name"]
                for f in (
                    json.loads((RESULTS_DIR / "faults.json").read_text()).get("faults", [])
                    if args.merge and (RESULTS_DIR / "faults.json").is_file()
                    else []
                )
            )
        }
        table.sort(key=lambda f: order.get(f["name"], len(order)))
        figs.append(
            figure("fault rows passing", "faults", sum(bool(f["pass"]) for f in table), "rows", f">= {len(table)}")
        )
        if not args.merge:
            figs.append(figure("fault bench wall time", "faults", round(time.monotonic() - t0, 1), "s"))
        path = write_results(
            "faults",
            figs,
            {"faults": table, "quick": args.quick, **({"merged_rows": [r.name for r in rows]} if args.merge else {})},
        )
        print(f"wrote {path}")
    return 0 if all(r.passed for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
