"""Calibration runs as clients of the robot service: its lease, dead-man, collision guard and
e-stop apply to every metre a calibration drives.

Why: a procedure that opens the robot's port itself has none of the service's rules (no Zenoh
e-stop, no dead-man when the procedure hangs, no guard in front of a wall). So the procedure talks
to a service over Zenoh with `RemoteRobot`, exactly as `p3dx-rt client vel` does: owner token,
`arm`, a teleop stream with heartbeats, `release` at the end. The service is

- `--robot ID`: one already running (reached with --connect / --zenoh-config);
- `--port URL` of an in-process fake: a service in this process, on a private loopback endpoint;
- `--port URL` of a robot (serial, tcp): a child process (`python -m p3dx_rt.services.remote.calib_service`)
  in its own process group on a private loopback endpoint, so that a stopped or killed calibrate
  (SIGSTOP, Ctrl-Z, SIGKILL) leaves the service to stop the robot by its dead-man. The child ends
  when calibrate's pipe to it closes (calibrate exited, however it died).

`ServiceLink` gives the UMBmark driver what it drove the ARCOS client with: `states()` (one per
odom sample, i.e. per SIP), `latest`, `set_velocity(mm/s, deg/s)` and `stop()`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import signal
import subprocess
import sys
import threading
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from p3dx_rt.services.zenoh.process_exit import leave

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("p3dx_rt.calibrate")

__all__ = ["OdoState", "ServiceLink", "ServiceStopped", "child_service", "in_process_service", "main"]

#: how long a service may take to connect to the robot and come up IDLE
START_TIMEOUT_S = 20.0
#: the guard holding a commanded motion this long ends the run (it names the obstacle)
GUARD_HOLD_S = 1.0
#: no odometry from the service for this long ends the run
ODOM_SILENCE_S = 1.5


class ServiceStopped(RuntimeError):
    """The service could not be started or reached."""


@dataclass(frozen=True)
class OdoState:
    """What the driver needs from one SIP; `stopped` names why the service ended the motion."""

    x: float
    y: float
    theta: float
    stalled: bool = False
    bumped: bool = False
    estop_pressed: bool = False
    stopped: str | None = None


def _endpoint() -> str:
    from p3dx_rt.services.zenoh.router import free_port

    return f"tcp/127.0.0.1:{free_port()}"


class ServiceLink:
    """The UMBmark driver's robot, reached through a service as one of its clients."""

    def __init__(self, remote: Any, *, period_s: float = 0.1) -> None:
        self.r = remote
        self.period_s = period_s
        self.latest: OdoState | None = None
        self.config = None  # the firmware's CONFIG packet is not reachable through the service
        self.stop_reason: str | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._q: asyncio.Queue[OdoState] | None = None
        self._lock = threading.Lock()
        self._want: tuple[float, float] = (0.0, 0.0)
        self._moving_since: float | None = None
        self._wake = threading.Event()
        self._halt = threading.Event()
        self._sender: threading.Thread | None = None
        self._subs: list[Any] = []
        self.started = False

    # ------------------------------------------------------------------ set-up
    async def start(self) -> ServiceLink:
        """Owner token, arm (after a STOPPING settles), subscriptions; waits for the first odom."""
        self._loop = asyncio.get_running_loop()
        self._q = asyncio.Queue(maxsize=64)
        r = self.r
        await asyncio.to_thread(r.declare_token)
        s = r.session
        self._subs = [
            s.declare_subscriber(r.keys.odom, self._z_odom),
            s.declare_subscriber(r.keys.state, self._z_state),
            s.declare_subscriber(r.keys.telemetry, self._z_telemetry),
        ]
        status = await asyncio.to_thread(r.status)
        if status is None:
            raise ServiceStopped(f"no robot service {r.robot!r} answers (is it running? --connect right?)")
        t0 = time.monotonic()
        while (status or {}).get("state") == "STOPPING" and time.monotonic() - t0 < 5.0:
            await asyncio.sleep(0.1)
            status = await asyncio.to_thread(r.status)
        reply = await asyncio.to_thread(r.simple, "arm")
        if reply is None:
            raise ServiceStopped(f"robot service {r.robot!r} did not answer `arm`")
        if not reply.ok:
            raise ServiceStopped(f"robot service {r.robot!r} refused `arm`: {reply.reason}")
        first = await asyncio.wait_for(self._q.get(), timeout=5.0)
        self.latest = first
        self._sender = threading.Thread(target=self._send_loop, name="calibrate-teleop", daemon=True)
        self._sender.start()
        return self

    # ------------------------------------------------------------------ Zenoh callbacks (Zenoh threads)
    def _push(self, st: OdoState) -> None:
        q, loop = self._q, self._loop
        if q is None or loop is None:
            return

        def put() -> None:
            if q.full():
                q.get_nowait()
            q.put_nowait(st)

        loop.call_soon_threadsafe(put)

    def _z_odom(self, sample: zenoh.Sample) -> None:
        try:
            d = json.loads(sample.payload.to_bytes())
            p = d["pose"]
            st = OdoState(
                float(p["x"]),
                float(p["y"]),
                float(p["theta"]),
                stalled=bool(d.get("stall_left") or d.get("stall_right")),
            )
        except (ValueError, KeyError, TypeError):
            return
        self._push(st)

    def _z_state(self, sample: zenoh.Sample) -> None:
        try:
            d = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        state = d.get("state")
        if self.started and state in ("ESTOP", "FAULT", "STOPPING", "IDLE"):
            why = d.get("reason") or d.get("why") or ""
            self._stop_with(f"the service stopped the robot: state {state}" + (f" ({why})" if why else ""))

    def _z_telemetry(self, sample: zenoh.Sample) -> None:
        try:
            g = json.loads(sample.payload.to_bytes()).get("guard") or {}
        except (ValueError, AttributeError):
            return
        with self._lock:
            v, _ = self._want
        blocked = (v > 0 and g.get("v_max_fwd") == 0.0) or (v < 0 and g.get("v_max_rev") == 0.0)
        now = time.monotonic()
        if not blocked:
            self._moving_since = None
            return
        if self._moving_since is None:
            self._moving_since = now
        elif now - self._moving_since >= GUARD_HOLD_S:
            near = g.get("nearest_m")
            where = f"nearest echo {near:.2f} m (sonar {g.get('nearest_sonar')})" if near is not None else "an obstacle"
            side = "ahead" if v > 0 else "behind"
            self._stop_with(f"the collision guard holds the robot: {where} {side}; clear the square and run again")

    def _stop_with(self, why: str) -> None:
        with self._lock:
            if self.stop_reason is None:
                self.stop_reason = why

    # ------------------------------------------------------------------ the stream
    def _send_loop(self) -> None:
        """The teleop stream at the SIP rate (the service stops it if silent), heartbeats at 5 Hz."""
        seq = 0
        next_hb = 0.0
        while not self._halt.is_set():
            self._wake.wait(self.period_s)
            self._wake.clear()
            if self._halt.is_set() or self.stop_reason is not None:
                return
            with self._lock:
                v, w = self._want
            seq += 1
            try:
                reply = self.r.teleop(v, w, seq)
            except Exception as exc:  # noqa: BLE001 - zenoh errors end the run with a message
                self._stop_with(f"cannot reach the service: {exc}")
                return
            if reply is None:
                self._stop_with("the service did not answer a setpoint (gone, or its router)")
                return
            if not reply.ok:
                self._stop_with(f"the service refused the setpoint: {reply.reason}")
                return
            self.started = True
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 0.2
                with contextlib.suppress(Exception):
                    self.r.heartbeat(seq)

    def set_velocity(self, mm_s: int, deg_s: int) -> None:
        with self._lock:
            self._want = (mm_s / 1000.0, math.radians(deg_s))
        self._wake.set()

    async def states(self) -> AsyncIterator[OdoState]:
        assert self._q is not None
        while True:
            try:
                st = await asyncio.wait_for(self._q.get(), timeout=ODOM_SILENCE_S)
            except TimeoutError:
                self._stop_with(f"no odometry from the service for {ODOM_SILENCE_S:g} s")
                st = self.latest or OdoState(0.0, 0.0, 0.0)
            if self.stop_reason is not None:
                st = replace(st, stopped=self.stop_reason)
            self.latest = st
            yield st

    # ------------------------------------------------------------------ the end
    def stop(self) -> None:
        """Blocking: end the stream and give the robot back; the service writes VEL 0."""
        self._halt.set()
        self._wake.set()
        if self._sender is not None:
            self._sender.join(2.0)
        if not self.started:  # never drove: another client's motion is not ours to stop
            return
        with contextlib.suppress(Exception):
            rep = self.r.release()
            if rep is None or not rep.ok:
                self.r.simple("stop")

    def close(self) -> None:
        self.stop()
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        self._subs.clear()
        with contextlib.suppress(Exception):
            self.r.withdraw_token()


# ---------------------------------------------------------------------------------------------
# where the service comes from


@contextlib.asynccontextmanager
async def in_process_service(port: str, robot_id: str, listen: str | None = None) -> AsyncIterator[str]:
    """A service on `port` in this process, its bridge on `listen` (default: a free loopback port),
    the endpoint yielded."""
    from p3dx_rt.config import load_config
    from p3dx_rt.safety import ServiceState
    from p3dx_rt.services.runtime.robot_service import RobotService
    from p3dx_rt.services.runtime.sdnotify import SdNotifier
    from p3dx_rt.services.zenoh import config as zc
    from p3dx_rt.services.zenoh.bridge import attach_zenoh

    svc = RobotService(load_config(use_default_path=True, port=port, robot_id=robot_id), notifier=SdNotifier({}))
    task = asyncio.create_task(svc.run())
    bridge = None
    try:
        t_end = time.monotonic() + START_TIMEOUT_S
        while svc.state is not ServiceState.IDLE:
            if task.done() or time.monotonic() > t_end:
                raise ServiceStopped(f"the service did not come up on {port} (state {svc.state.value})")
            await asyncio.sleep(0.02)
        ep = listen or _endpoint()
        bridge = attach_zenoh(svc, zc.service_config([ep]), robot_id, check_duplicate=False)
        yield ep
    finally:
        if bridge is not None:
            await bridge.aclose()
        svc.request_shutdown()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(task, timeout=5)


@contextlib.contextmanager
def child_service(port: str, robot_id: str) -> Iterator[str]:
    """`python -m p3dx_rt.services.remote.calib_service` on `port` in its own process group; yields its
    private endpoint once it reports ready. Closing our end of its stdin ends it."""
    ep = _endpoint()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "p3dx_rt.services.remote.calib_service",
            "--port",
            port,
            "--robot-id",
            robot_id,
            "--listen",
            ep,
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert proc.stdout is not None
        line = _readline(proc.stdout, START_TIMEOUT_S)
        if line.strip() != "ready":
            raise ServiceStopped(f"the service for {port} did not start (exit {proc.poll()}); see its messages above")
        yield ep
    finally:
        if proc.stdin is not None:
            with contextlib.suppress(OSError):
                proc.stdin.close()
        try:
            proc.wait(8.0)
        except subprocess.TimeoutExpired:
            proc.terminate()
            try:
                proc.wait(3.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()


def _readline(stream: Any, timeout_s: float) -> str:
    out: list[str] = []
    t = threading.Thread(target=lambda: out.append(stream.readline()), daemon=True)
    t.start()
    t.join(timeout_s)
    return out[0] if out else ""


# ---------------------------------------------------------------------------------------------
# the child


def main(argv: list[str] | None = None) -> int:
    """The child: run the service until stdin closes (the parent is gone) or SIGTERM."""
    p = argparse.ArgumentParser(prog="python -m p3dx_rt.services.remote.calib_service")
    p.add_argument("--port", required=True)
    p.add_argument("--robot-id", required=True)
    p.add_argument("--listen", required=True)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="service: %(message)s", stream=sys.stderr)

    async def run() -> int:
        loop = asyncio.get_running_loop()
        done = asyncio.Event()
        loop.add_signal_handler(signal.SIGTERM, done.set)
        loop.add_signal_handler(signal.SIGINT, lambda: None)  # Ctrl-C is calibrate's: it stops the run

        def watch_stdin() -> None:
            with contextlib.suppress(Exception):
                while sys.stdin.readline():
                    pass
            loop.call_soon_threadsafe(done.set)

        threading.Thread(target=watch_stdin, daemon=True).start()
        try:
            async with in_process_service(args.port, args.robot_id, args.listen):
                print("ready", flush=True)
                await done.wait()
        except ServiceStopped as exc:
            print(f"service: {exc}", file=sys.stderr, flush=True)
            return 1
        return 0

    return asyncio.run(run())


if __name__ == "__main__":
    leave(main())
