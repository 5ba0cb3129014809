"""The Zenoh bridge end to end: a real RobotService on an in-process fake robot (`fake://name`),
the bridge on a peer session listening on 127.0.0.1, and a separate client session commanding it.

Blocking Zenoh calls of the test's client (get) run in threads: the service shares the loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.config import load_config
from p3dx_rt.drivers import fake as fr
from p3dx_rt.safety import ServiceState
from p3dx_rt.services.runtime.robot_service import RobotService
from p3dx_rt.services.runtime.sdnotify import SdNotifier
from p3dx_rt.services.zenoh import config as zc
from p3dx_rt.services.zenoh.bridge import attach_zenoh
from p3dx_rt.services.zenoh.router import free_port

S = ServiceState
pytestmark = pytest.mark.timeout(60)
# Through the start pose (0, 0) heading +x: centre (0, 1), R = 1 m, 0.2 m/s.
CIRCLE = {"type": "circle", "center_x": 0.0, "center_y": 1.0, "radius": 1.0, "omega": 0.2, "phase": -math.pi / 2}


async def wait_for(pred, timeout: float = 5.0, step: float = 0.01) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(step)


PRINCIPAL_CMDS = ("cmd/arm", "cmd/reset", "cmd/odometry_reset")


class Client:
    """A commanding client: its own session, owner token, and helpers that never block the loop."""

    def __init__(self, endpoint: str, robot: str, owner: str = "op1") -> None:
        self.session = zenoh.open(zc.client_config([endpoint]))
        self.robot, self.owner = robot, owner
        self.tag = secrets.token_hex(8)
        self.lease: str | None = None
        self.token: Any = None
        self.samples: dict[str, list[tuple[float, dict]]] = {"telemetry": [], "state": [], "events": [], "odom": []}
        self.lock = threading.Lock()
        self.subs = [self.session.declare_subscriber(f"p3dx/{robot}/{k}", self._recv(k)) for k in self.samples]

    def _recv(self, kind: str):
        def cb(sample: zenoh.Sample) -> None:
            with self.lock:
                self.samples[kind].append((time.monotonic(), json.loads(sample.payload.to_bytes())))

        return cb

    def got(self, kind: str) -> list[dict]:
        with self.lock:
            return [d for _, d in self.samples[kind]]

    def declare_owner(self) -> None:
        self.token = self.session.liveliness().declare_token(f"p3dx/{self.robot}/clients/{self.owner}/{self.tag}")

    def _get(self, suffix: str, payload: bytes | None) -> list[tuple[bool, dict]]:
        out = []
        for r in self.session.get(f"p3dx/{self.robot}/{suffix}", payload=payload, timeout=3.0):
            if r.ok is not None:
                out.append((True, json.loads(r.ok.payload.to_bytes())))
            else:
                out.append((False, json.loads(r.err.payload.to_bytes())))
        return out

    async def query(self, suffix: str, body: dict | bytes | None = None) -> tuple[bool, dict]:
        if isinstance(body, dict) and suffix in ("cmd/trajectory", "cmd/teleop") and body.get("owner") == self.owner:
            body = {"tag": self.tag, **body}
        if isinstance(body, dict) and suffix in PRINCIPAL_CMDS and "owner" not in body and self.token is not None:
            body = {"owner": self.owner, "tag": self.tag, **body}  # arm / reset need a live principal
        elif isinstance(body, dict) and suffix in PRINCIPAL_CMDS and body.get("owner") == self.owner:
            body = {"tag": self.tag, **body}
        payload = json.dumps(body).encode() if isinstance(body, dict) else body
        replies = await asyncio.to_thread(self._get, suffix, payload)
        assert len(replies) == 1, replies
        ok, res = replies[0]
        if ok and len(str(res.get("result", {}).get("lease"))) == 32:
            self.lease = res["result"]["lease"]
        return replies[0]

    def put(self, suffix: str, body: dict | bytes) -> None:
        self.session.put(f"p3dx/{self.robot}/{suffix}", json.dumps(body).encode() if isinstance(body, dict) else body)

    def close(self) -> None:
        self.session.close()


def cmd(**kw: Any) -> dict:
    return {"schema_version": 1, **kw}


class Rig:
    def __init__(
        self, svc: RobotService, robot: fr.FakeRobot, bridge, client: Client, task: asyncio.Task, ep: str
    ) -> None:
        self.svc, self.robot, self.bridge, self.client, self.task, self.ep = svc, robot, bridge, client, task, ep

    def velocity_args(self, since: float = -math.inf) -> list[tuple[int, int | None]]:
        return [
            (c.cmd, c.int_arg)
            for t, c in list(self.robot.received_commands)
            if t >= since and c.cmd in (Cmd.VEL, Cmd.RVEL, Cmd.VEL2)
        ]

    def names(self) -> list[str]:
        return [c.name if hasattr(c, "name") else str(c.cmd) for _, c in list(self.robot.received_commands)]


@pytest.fixture
async def rig():
    name = f"zb{free_port()}"
    server = fr.FakeRobotServer(fr.FakeRobot(fr.FakeRobotConfig(seed=3)))
    fr.register(name, server)
    config = load_config(port=f"fake://{name}", robot_id=name, loop={"period_s": 0.1})
    svc = RobotService(config, notifier=SdNotifier({}))
    task = asyncio.create_task(svc.run())
    await wait_for(lambda: svc.state is S.IDLE, timeout=8)
    ep = f"tcp/127.0.0.1:{free_port()}"
    bridge = attach_zenoh(svc, zc.service_config([ep]), name)
    client = Client(ep, name)
    # declarations have propagated both ways once the client's subscribers receive the bridge's puts
    await wait_for(lambda: client.got("telemetry") and client.got("odom"), timeout=5)
    yield Rig(svc, server.robot, bridge, client, task, ep)
    client.close()
    await bridge.aclose()
    svc.request_shutdown()
    await asyncio.wait_for(task, timeout=5)
    fr.unregister(name)
    await server.aclose()


async def test_circle_end_to_end_telemetry_rate_and_tracking(rig):
    c = rig.client
    c.declare_owner()
    ok, res = await c.query("cmd/arm", cmd(owner="op1"))
    assert ok and res["state"] == "READY"
    ok, res = await c.query("cmd/trajectory", cmd(owner="op1", trajectory=CIRCLE))
    assert ok, res
    assert res["state"] == "RUNNING" and res["result"]["trajectory"] == "circle"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 3.0:
        ok, hb = await c.query("cmd/heartbeat", cmd(owner="op1", lease=c.lease))
        assert ok and hb["result"]["lease"] == "renewed", hb
        await asyncio.sleep(0.2)
    tel = [(t, d) for t, d in c.samples["telemetry"] if d["state"] == "RUNNING"]
    window = [t for t, _ in tel if t0 + 1.0 <= t <= t0 + 3.0]
    rate = (len(window) - 1) / (window[-1] - window[0])
    assert 7.0 <= rate <= 13.0, rate  # T = 0.1 s
    last = tel[-1][1]
    assert last["schema_version"] == 1 and last["robot_id"] == rig.svc.config.robot_id
    assert last["reference"] is not None and last["position_error_m"] < 0.1
    x, y, _ = rig.robot.true_pose
    assert math.hypot(x, y) > 0.3  # it really moved along the circle
    assert abs(math.hypot(x, y - 1.0) - 1.0) < 0.1
    assert c.got("odom") and c.got("odom")[-1]["pose"]["x"] == pytest.approx(x, abs=0.1)
    assert c.got("state")[-1]["state"] == "RUNNING" and c.got("state")[-1]["previous"] == "READY"
    ok, res = await c.query("cmd/stop", cmd(owner="op1"))
    assert ok
    await wait_for(lambda: rig.svc.state in (S.STOPPING, S.READY))
    ok, st = await c.query("status")
    assert ok and st["state"] in ("STOPPING", "READY") and "op1" in st["owners"]
    assert st["service"]["loop"]["period_s"] == 0.1 and st["bridge"]["commands_ok"] >= 3
    # misses are counted; zero misses is a timing goal (bench/), not something a loaded CI box can promise
    assert (
        st["loop"]["ticks"] > 20
        and isinstance(st["loop"]["misses"], int)
        and st["loop"]["misses"] < st["loop"]["ticks"]
    )


BAD = [
    ("cmd/trajectory", cmd(owner="op1", trajectory=CIRCLE, extra=1), "extra: unknown field"),
    ("cmd/trajectory", cmd(owner="op1", trajectory={"type": "spiral"}), "trajectory"),
    ("cmd/trajectory", cmd(owner="op1", trajectory={**CIRCLE, "radius": -2}), "radius"),
    ("cmd/trajectory", {"owner": "op1", "trajectory": CIRCLE}, "schema_version is required"),
    ("cmd/trajectory", {"schema_version": 2, "owner": "op1", "trajectory": CIRCLE}, "unsupported schema_version"),
    ("cmd/trajectory", cmd(trajectory=CIRCLE), "needs an owner"),
    ("cmd/trajectory", cmd(owner="ghost", trajectory=CIRCLE), "no liveliness token"),
    ("cmd/teleop", b'{"schema_version": 1, "owner": "op1", "v_m_s": NaN, "omega_rad_s": 0}', "finite"),
    ("cmd/teleop", cmd(owner="op1", v_m_s=9.0, omega_rad_s=0.0), "v_m_s"),
    ("cmd/teleop", b"x" * 5000, "too large"),
    ("cmd/arm", b"not json", "Invalid JSON"),
    ("cmd/fly", cmd(), "unknown command"),
]


async def test_invalid_commands_get_reply_err_and_change_nothing(rig):
    c = rig.client
    c.declare_owner()
    ok, _ = await c.query("cmd/arm", cmd())
    assert ok and rig.svc.state is S.READY
    before = time.monotonic()
    for suffix, body, needle in BAD:
        ok, err = await c.query(suffix, body)
        assert not ok, (suffix, body)
        assert err["ok"] is False and needle in err["reason"], (needle, err)
        assert rig.svc.state is S.READY
    # the service's own refusals come back the same way
    ok, err = await c.query("cmd/reset", cmd())
    assert not ok and "nothing to reset" in err["reason"]
    # and fire-and-forget puts with bad payloads are refused on `events`
    c.put("cmd/arm", cmd(owner="op1", bogus=True))
    await wait_for(lambda: any(e["kind"] == "rejected" and "bogus" in e["message"] for e in c.got("events")))
    await asyncio.sleep(0.2)
    assert rig.svc.state is S.READY
    assert all(arg in (0, None) for _, arg in rig.velocity_args(since=rig.robot.clock() - (time.monotonic() - before)))


async def test_estop_by_put_and_by_query_and_reset_rules(rig):
    c = rig.client
    c.declare_owner()
    await c.query("cmd/arm", cmd())
    ok, _ = await c.query("cmd/trajectory", cmd(owner="op1", trajectory=CIRCLE))
    assert ok
    await wait_for(lambda: any(arg for _, arg in rig.velocity_args()), timeout=3)  # motion on the wire
    c.put("cmd/estop", b"\x00garbage, not even JSON")  # any put engages it
    await wait_for(lambda: rig.svc.state is S.ESTOP, timeout=1.0)
    assert "E_STOP" in rig.names()
    # while latched: no arm, no start
    ok, err = await c.query("cmd/arm", cmd())
    assert not ok and "e-stop latched" in err["reason"]
    ok, err = await c.query("cmd/trajectory", cmd(owner="op1", trajectory=CIRCLE))
    assert not ok and rig.svc.state is S.ESTOP
    # reset only at rest; then IDLE, never the old trajectory
    await wait_for(lambda: rig.svc.safety.at_rest(), timeout=5)
    ok, res = await c.query("cmd/reset", cmd())
    assert ok and res["state"] == "IDLE"
    await asyncio.sleep(0.3)
    assert rig.svc.state is S.IDLE and rig.svc.status()["trajectory"] is None
    # e-stop by query: answered, latched again
    ok, res = await c.query("cmd/estop", cmd(source="test"))
    assert ok and res["state"] == "ESTOP" and res["result"]["latched"] is True
    assert rig.svc.safety.estop_source == "zenoh query (test)"
    await wait_for(lambda: any(e["kind"] == "estop" for e in c.got("events")))


async def test_owner_token_lost_stops_the_robot(rig):
    c = rig.client
    c.declare_owner()
    await c.query("cmd/arm", cmd())
    ok, _ = await c.query("cmd/trajectory", cmd(owner="op1", trajectory=CIRCLE))
    assert ok and rig.svc.state is S.RUNNING
    await wait_for(lambda: any(arg for _, arg in rig.velocity_args()), timeout=3)  # motion on the wire
    t_drop = time.monotonic()
    await asyncio.to_thread(c.token.undeclare)
    await wait_for(lambda: rig.svc.state is not S.RUNNING, timeout=1.0)
    assert time.monotonic() - t_drop < 0.5
    assert rig.svc.safety.stop_latch is not None and "owner" in rig.svc.safety.stop_latch
    last = rig.velocity_args()[-2:]
    assert all(arg == 0 for _, arg in last), last
    await wait_for(lambda: any(e["kind"] == "owner_lost" for e in c.got("events")))


async def test_teleop_stream_by_queries_with_the_lease_then_silence_stops(rig):
    c = rig.client
    c.declare_owner()
    await c.query("cmd/arm", cmd())
    ok, res = await c.query("cmd/teleop", cmd(owner="op1", v_m_s=0.2, omega_rad_s=0.0))
    assert ok and c.lease, res
    for i in range(4):
        ok, res = await c.query("cmd/teleop", cmd(owner="op1", lease=c.lease, v_m_s=0.2, omega_rad_s=0.0, seq=i))
        assert ok, res
        await asyncio.sleep(0.1)
    # a setpoint without the lease (anyone else naming this owner) is refused and names the owner
    ok, err = await c.query("cmd/teleop", {"schema_version": 1, "owner": "op1", "v_m_s": 0.5, "omega_rad_s": 0.0})
    assert not ok and "op1" in err["reason"], err
    # the same setpoint as a put is refused outright (a put would show the lease to every subscriber)
    c.put("cmd/teleop", cmd(owner="op1", v_m_s=0.5, omega_rad_s=0.0))
    await asyncio.sleep(0.1)
    assert rig.svc.state is S.RUNNING
    assert any(c_ == Cmd.VEL and arg and arg > 0 for c_, arg in rig.velocity_args())
    # the stream goes silent: the service's setpoint timeout (0.5 s) stops it
    await wait_for(lambda: rig.svc.state is not S.RUNNING, timeout=1.5)
    await wait_for(lambda: rig.velocity_args()[-1][1] == 0, timeout=1.0)


async def test_bridge_close_withdraws_the_alive_token(rig):
    c = rig.client
    alive = await asyncio.to_thread(
        lambda: [str(r.ok.key_expr) for r in c.session.liveliness().get("p3dx/*/alive", timeout=1.0) if r.ok]
    )
    assert alive == [f"p3dx/{rig.svc.config.robot_id}/alive"]
    seen, gone = asyncio.Event(), asyncio.Event()
    loop = asyncio.get_running_loop()

    def on_token(s: zenoh.Sample) -> None:
        loop.call_soon_threadsafe((gone if s.kind == zenoh.SampleKind.DELETE else seen).set)

    # with history, the live token arrives first: then the subscription is known to the service's
    # side too, and the DELETE of the close cannot overtake it
    sub = c.session.liveliness().declare_subscriber("p3dx/*/alive", on_token, history=True)
    await asyncio.wait_for(seen.wait(), timeout=5.0)
    await rig.bridge.aclose()
    await asyncio.wait_for(gone.wait(), timeout=2.0)
    sub.undeclare()


async def test_telemetry_and_odom_are_built_only_while_someone_subscribes(rig):
    svc, c = rig.svc, rig.client
    await wait_for(
        lambda: svc.telemetry.wants("odom") and svc.telemetry.wants("telemetry")
    )  # the rig's client subscribes
    await wait_for(lambda: c.got("odom"))
    for sub in c.subs:
        sub.undeclare()
    c.subs = []
    # the last subscriber gone: the service no longer builds them at all (a quiet robot costs less)
    await wait_for(lambda: not svc.telemetry.wants("odom") and not svc.telemetry.wants("telemetry"))
    assert rig.bridge.counters["odom_subscribed"] == 0
    ok, st = await c.query("status")
    assert ok and st["robot"]["battery_v"] > 10 and st["robot"]["age_s"] < 1.0  # status still tells the truth
    other = zenoh.open(zc.client_config([rig.ep]))
    try:
        got: list[bytes] = []
        other.declare_subscriber(f"p3dx/{svc.config.robot_id}/odom", lambda s: got.append(s.payload.to_bytes()))
        await wait_for(lambda: got)  # a new subscriber brings it back
        assert svc.telemetry.wants("odom") and not svc.telemetry.wants("telemetry")
        assert json.loads(got[-1])["robot_id"] == svc.config.robot_id
    finally:
        other.close()
    await wait_for(lambda: not svc.telemetry.wants("odom"))  # its session closed: gone again


@pytest.mark.slow
class Child:
    """A child CLI the test ends itself: its stdout lines as they come, stderr kept for messages."""

    def __init__(self, proc: asyncio.subprocess.Process) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self.err = b""
        self.changed = asyncio.Event()
        self._reading = asyncio.gather(self._read_out(), self._read_err())

    @classmethod
    async def start(cls, *argv: str) -> Child:
        proc = await asyncio.create_subprocess_exec(
            *argv, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
        )
        return cls(proc)

    async def _read_out(self) -> None:
        assert self.proc.stdout is not None
        async for raw in self.proc.stdout:
            self.lines.append(raw.decode(errors="replace").rstrip("\n"))
            self.changed.set()
        self.changed.set()

    async def _read_err(self) -> None:
        assert self.proc.stderr is not None
        self.err = await self.proc.stderr.read()

    async def wait_line(self, pred: Callable[[str], bool], timeout: float) -> str:
        """The first stdout line matching `pred`; fails early (with what it said) if the child exits."""
        end = time.monotonic() + timeout
        while True:
            hit = next((ln for ln in self.lines if pred(ln)), None)
            if hit is not None:
                return hit
            if self.proc.stdout is not None and self.proc.stdout.at_eof():
                raise AssertionError(f"child exited without that line: {self.lines} {self.err!r}")
            if time.monotonic() > end:
                raise AssertionError(f"no such line in {timeout} s: {self.lines}")
            self.changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.changed.wait(), max(0.01, end - time.monotonic()))

    async def end(self, sig: int, timeout: float = 15.0) -> int:
        """Send `sig` (what an operator or systemd sends) and wait for the exit code."""
        self.proc.send_signal(sig)
        try:
            code = await asyncio.wait_for(self.proc.wait(), timeout)
        except TimeoutError:
            raise AssertionError(f"still running {timeout} s after signal {sig}; it said {self.lines[-3:]}") from None
        await asyncio.wait_for(self._reading, timeout)
        return code

    async def kill(self) -> None:
        if self.proc.returncode is None:
            self.proc.kill()
            await self.proc.wait()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self._reading, 5)


def recorded_keys(path: Path) -> list[str]:
    """Last key segment of each complete JSONL line written so far (the last one may be half written)."""
    if not path.exists():
        return []
    return [json.loads(ln)["key"].rsplit("/", 1)[-1] for ln in path.read_text().split("\n")[:-1] if ln]


async def test_cli_status_watch_record_against_the_service(rig, tmp_path):
    """The recorder and the watcher are up and receiving before the line starts, and the test ends
    them after it: a child that starts slowly under load only waits longer, it misses nothing."""
    import signal
    import subprocess
    import sys

    rid = rig.svc.config.robot_id
    base = [sys.executable, "-m", "p3dx_rt.services.cli", "client", "--robot", rid, "--connect", rig.ep]

    async def run(*argv: str) -> subprocess.CompletedProcess[str]:
        return await asyncio.to_thread(subprocess.run, [*base, *argv], capture_output=True, text=True, timeout=30)

    out = await run("status", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["state"] == "IDLE"
    rec = tmp_path / "r.jsonl"
    recorder = await Child.start(*base, "record", str(rec), "--flush", "0.1")
    watcher = await Child.start(*base, "watch", "--every", "0.25")
    try:
        # live: telemetry reached each child (its subscriptions are declared at the service)
        await watcher.wait_line(lambda ln: ln.startswith(f"{rid}: t="), timeout=20)  # plain lines: no TTY
        await recorder.wait_line(lambda ln: ln.startswith("recording "), timeout=20)
        await wait_for(lambda: {"telemetry", "odom"} <= set(recorded_keys(rec)), timeout=20)
        out = await run("line", "--speed", "0.2", "--length", "0.3", "--quiet")
        assert out.returncode == 0 and "line started" in out.stdout, out.stderr
        assert "trajectory finished" in out.stdout, out.stdout
        # the line's state changes were published before its CLI saw the end; the file catches up
        await wait_for(lambda: "state" in recorded_keys(rec), timeout=10)
        rec_code, watch_code = await asyncio.gather(recorder.end(signal.SIGTERM), watcher.end(signal.SIGINT))
    finally:
        await recorder.kill()
        await watcher.kill()
    assert rec_code == 0 and watch_code == 0, (recorder.err, watcher.err)
    assert recorder.lines[-1].startswith("recorded "), recorder.lines
    assert any(f"{rid}: t=" in ln and "RUNNING" in ln for ln in watcher.lines), watcher.lines
    keys = recorded_keys(rec)
    assert {"telemetry", "odom", "state"} <= set(keys)
    # the plot reads the file, the MCAP recording listens: independent, so side by side
    plot, mcap = await asyncio.gather(
        run("plot", str(rec)), run("record", str(tmp_path / "x.mcap"), "--duration", "0.5")
    )
    assert plot.returncode == 0 and rec.with_suffix(".png").exists(), plot.stderr
    assert mcap.returncode == 0 and (tmp_path / "x.mcap").read_bytes()[:8] == b"\x89MCAP0\r\n", mcap.stderr


@pytest.mark.parametrize("sub", ["record", "watch"])
async def test_cli_record_and_watch_end_on_sigterm_that_lands_during_a_status_query(tmp_path, sub):
    """systemd stops a recorder or a watcher with SIGTERM; one that arrives while a status query waits
    for its answer ends it too (it was taken for a failed query and the child ran on)."""
    import signal
    import sys

    ep = f"tcp/127.0.0.1:{free_port()}"
    service = zenoh.open(zc.service_config([ep]))
    held: list[zenoh.Query] = []  # unanswered: the child's get waits for its --timeout
    asked = threading.Event()

    def on_query(q: zenoh.Query) -> None:
        held.append(q)
        asked.set()

    queryable = service.declare_queryable("p3dx/slow1/status", on_query)
    argv = ["record", str(tmp_path / "r.jsonl")] if sub == "record" else ["watch", "--every", "0.2"]
    child = await Child.start(
        sys.executable, "-m", "p3dx_rt.services.cli", "client", "--robot", "slow1", "--connect", ep,
        "--timeout", "30", *argv,
    )  # fmt: skip
    try:
        await wait_for(asked.is_set, timeout=20)
        # within 20 s: the signal ended it, not the query's 30 s timeout
        code = await child.end(signal.SIGTERM, timeout=20)
    finally:
        await child.kill()
        queryable.undeclare()
        held.clear()
        service.close()
    assert code == 0, (child.lines, child.err)
    if sub == "record":
        assert child.lines[-1].startswith("recorded "), child.lines


async def test_attach_opens_in_background_and_retries_until_the_router_is_up(tmp_path):
    """What `p3dx-rt run` calls: returns at once; the session comes up when the router does,
    and comes back by itself when the router restarts."""
    from p3dx_rt.services.zenoh.bridge import attach
    from p3dx_rt.services.zenoh.router import RouterProcess

    class Svc:  # attach() needs the listener API and what `HostedService` adds (no robot yet)
        state = S.IDLE
        latest = None

        def request_shutdown(self):
            pass

        def interrupt_step(self):
            return False

        def add_listener(self, kind, cb):
            return lambda: None

        def add_record_listener(self, kind, cb):
            return lambda: None

        def status(self):
            return {"state": "IDLE"}

    ep = f"tcp/127.0.0.1:{free_port()}"
    cfgfile = tmp_path / "robot.json5"
    cfgfile.write_text(
        json.dumps({"mode": "client", "connect": {"endpoints": [ep]}, "scouting": {"multicast": {"enabled": False}}})
    )
    config = load_config(port="fake://", robot_id="bg1", zenoh_config=str(cfgfile))
    t0 = time.monotonic()
    bridge = await attach(Svc(), config, retry_s=0.3)
    assert time.monotonic() - t0 < 0.2 and bridge.session is None
    await asyncio.sleep(0.5)
    assert bridge.session is None  # still no router
    with RouterProcess(listen=[ep]):
        await wait_for(lambda: bridge.session is not None, timeout=5)
        watcher = zenoh.open(zc.client_config([ep]))
        try:

            def alive() -> list[str]:
                return [str(r.ok.key_expr) for r in watcher.liveliness().get("p3dx/*/alive", timeout=1.0) if r.ok]

            end = time.monotonic() + 3
            got = await asyncio.to_thread(alive)
            while got != ["p3dx/bg1/alive"] and time.monotonic() < end:
                await asyncio.sleep(0.1)
                got = await asyncio.to_thread(alive)
            assert got == ["p3dx/bg1/alive"]
        finally:
            watcher.close()
    # the router restarts: the client-mode session reconnects and re-declares by itself
    with RouterProcess(listen=[ep]):
        watcher = zenoh.open(zc.client_config([ep]))
        try:

            def status() -> list[bytes]:
                return [r.ok.payload.to_bytes() for r in watcher.get("p3dx/bg1/status", timeout=0.5) if r.ok]

            end = time.monotonic() + 10
            got_s = await asyncio.to_thread(status)
            while not got_s and time.monotonic() < end:
                await asyncio.sleep(0.2)
                got_s = await asyncio.to_thread(status)
            assert got_s and json.loads(got_s[0])["state"] == "IDLE"
        finally:
            watcher.close()
            await bridge.aclose()


async def test_hostile_payloads_are_all_answered_with_errors_and_change_nothing(rig):
    """A few hundred generated bad payloads on every command key: each query gets a reply_err."""
    import random

    rnd = random.Random(7)
    c = rig.client
    c.declare_owner()
    junk_values = [None, True, "x", -1, 1e308, [], {}, [[[[]]]], "NaN", 10**30, -0.0, "a" * 300]
    fields = ["schema_version", "owner", "v_m_s", "omega_rad_s", "trajectory", "seq", "type", "radius", "zzz"]

    def payload() -> bytes:
        kind = rnd.randrange(6)
        if kind == 0:
            return bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 64)))
        if kind == 1:
            return b"[" * rnd.randrange(1, 5000)
        if kind == 2:
            return (
                b'{"schema_version": 1, "owner": "op1", "v_m_s": '
                + rnd.choice([b"NaN", b"Infinity", b"1e999"])
                + b', "omega_rad_s": 0}'
            )
        if kind == 3:
            return json.dumps(
                {rnd.choice(fields): rnd.choice(junk_values) for _ in range(rnd.randrange(1, 5))}
            ).encode()
        if kind == 4:
            return json.dumps(
                {"schema_version": rnd.choice([0, 2, "1", None]), "owner": "op1", "trajectory": CIRCLE}
            ).encode()
        return json.dumps(
            {
                "schema_version": 1,
                "owner": "op1",
                "trajectory": {
                    "type": rnd.choice(["circle", "spiral", "line", "waypoints"]),
                    "radius": rnd.choice(junk_values),
                    "points": rnd.choice(junk_values),
                },
            }
        ).encode()

    keys = ["cmd/trajectory", "cmd/start", "cmd/teleop", "cmd/heartbeat", "cmd/arm", "cmd/reset", "cmd/nope"]
    cases = [(rnd.choice(keys), payload()) for _ in range(300)]

    def fire() -> list[tuple[str, int, int]]:
        out = []
        for key, body in cases:
            oks = errs = 0
            for r in c.session.get(f"p3dx/{rig.svc.config.robot_id}/{key}", payload=body, timeout=3.0):
                if r.ok is not None:
                    oks += 1
                else:
                    errs += 1
                    assert json.loads(r.err.payload.to_bytes())["ok"] is False
            out.append((key, oks, errs))
        return out

    results = await asyncio.to_thread(fire)
    # heartbeat with a valid owner could pass; everything else must be refused
    wrong = [(k, o, e) for k, o, e in results if e != 1 or o != 0]
    assert not wrong, wrong[:5]
    assert rig.svc.state is S.IDLE
    assert all(arg in (0, None) for _, arg in rig.velocity_args())
    assert rig.bridge.counters["payload_errors"] + rig.svc.safety.counters.rejected >= len(cases)


async def test_vel_arrow_keys_and_rich_watch_on_a_real_terminal(rig):
    """`client vel` reads arrow keys from a real pty; `client watch` draws its dashboard on one."""
    import os
    import subprocess
    import sys

    rid = rig.svc.config.robot_id
    base = [sys.executable, "-m", "p3dx_rt.services.cli", "client", "--robot", rid, "--connect", rig.ep]
    master, slave = os.openpty()
    proc = subprocess.Popen([*base, "vel"], stdin=slave, stdout=slave, stderr=subprocess.PIPE)
    os.close(slave)
    chunks: list[bytes] = []

    def drain() -> None:
        import select

        while True:
            r, _, _ = select.select([master], [], [], 0.05)
            if not r:
                return
            try:
                chunks.append(os.read(master, 4096))
            except OSError:
                return

    try:
        await wait_for(lambda: (drain() or True) and b"arrows:" in b"".join(chunks), timeout=15)
        await wait_for(lambda: rig.svc.state is S.RUNNING, timeout=5)  # the zero setpoint stream started it
        os.write(master, b"\x1b[A")
        await asyncio.sleep(0.15)
        os.write(master, b"\x1b[A")
        await wait_for(lambda: (m := rig.svc.safety.motion) is not None and abs(m.v - 0.1) < 1e-9, timeout=3)
        os.write(master, b"\x1b[D")
        await wait_for(lambda: abs(rig.svc.safety.motion.omega - 0.1) < 1e-9, timeout=3)
        assert any(c_ == Cmd.VEL and arg and arg > 0 for c_, arg in rig.velocity_args())
        os.write(master, b"q")
        rc = await asyncio.to_thread(proc.wait, 10)
        assert rc == 0, proc.stderr.read()
        await wait_for(lambda: rig.svc.state is not S.RUNNING, timeout=3)
        drain()
        assert b"v=+0.10 m/s" in b"".join(chunks)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        proc.stderr.close()
        os.close(master)
    # the dashboard on a terminal
    master, slave = os.openpty()
    proc = subprocess.Popen(
        [*base, "watch", "--duration", "1.5"], stdin=subprocess.DEVNULL, stdout=slave, stderr=subprocess.PIPE
    )
    os.close(slave)
    chunks.clear()
    try:
        end = time.monotonic() + 20
        while proc.poll() is None and time.monotonic() < end:
            drain()
            await asyncio.sleep(0.05)
        drain()
        screen = b"".join(chunks).decode(errors="replace")
        assert proc.wait(5) == 0
        assert "p3dx-rt watch" in screen and rid in screen and "position error" in screen
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        proc.stderr.close()
        os.close(master)


async def test_odd_client_tokens_do_not_break_status(rig):
    c = rig.client
    rid = rig.svc.config.robot_id
    toks = [
        c.session.liveliness().declare_token(f"p3dx/{rid}/clients/{name}")
        for name in ("-starts-with-dash", "x" * 70, "sp ace", "ok-1")
    ]
    try:
        await wait_for(lambda: "ok-1" in rig.bridge.owners)
        ok, st = await c.query("status")
        assert ok and st["owners"] == ["ok-1"], st
    finally:
        for t in toks:
            t.undeclare()
