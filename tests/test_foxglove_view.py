"""The Foxglove view, tested as a Foxglove client would: a WebSocket client offering the
`foxglove.sdk.v1` subprotocol sees serverInfo and an advertisement for every channel, subscribes,
and decodes each message per its advertised schema (protobuf descriptors or JSON Schema), with
the robot's payloads arriving over a real Zenoh session."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import logging
import math
import struct
import subprocess
import sys
import time
from collections.abc import AsyncIterator

import pytest
import websockets

from p3dx_rt import schemas as S
from p3dx_rt.services.data import foxglove_view as fv

pytestmark = pytest.mark.timeout(60)
SUBPROTOCOL = "foxglove.sdk.v1"


def decoder(ch: dict):
    """A decode function for an advertised channel, from its schema only."""
    if ch["encoding"] == "json":
        return lambda b: json.loads(b)
    assert ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf"
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(ch["schemaName"]))
    return lambda b: cls.FromString(b)


class FoxgloveClient:
    def __init__(self, ws) -> None:
        self.ws = ws
        self.channels: dict[int, dict] = {}
        self.server_info: dict | None = None
        self.by_sub: dict[int, dict] = {}
        self.messages: dict[str, list] = {}

    async def handshake(self, topics: list[str]) -> None:
        while not set(topics) <= {c["topic"] for c in self.channels.values()}:
            msg = json.loads(await asyncio.wait_for(self.ws.recv(), 5))
            if msg["op"] == "serverInfo":
                self.server_info = msg
            elif msg["op"] == "advertise":
                assert self.server_info is not None, "advertise before serverInfo"
                for ch in msg["channels"]:
                    self.channels[ch["id"]] = ch

    async def subscribe_all(self) -> None:
        subs = []
        for n, (cid, ch) in enumerate(sorted(self.channels.items()), start=1):
            self.by_sub[n] = {**ch, "decode": decoder(ch)}
            subs.append({"id": n, "channelId": cid})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def collect(self, until, timeout: float = 10.0) -> None:
        end = time.monotonic() + timeout
        while not until(self.messages):
            assert time.monotonic() < end, sorted(self.messages)
            try:
                msg = await asyncio.wait_for(self.ws.recv(), 0.5)
            except TimeoutError:
                continue
            if isinstance(msg, bytes) and msg[0] == 0x01:
                sub_id, log_ns = struct.unpack_from("<IQ", msg, 1)
                ch = self.by_sub[sub_id]
                self.messages.setdefault(ch["topic"], []).append((log_ns, ch["decode"](msg[13:])))

    async def aclose(self) -> float:
        """Close as RFC 6455 has a closing endpoint do: keep reading until the server's Close comes.
        A client that stops reading while the view still sends holds its own close: websockets pauses
        the socket once `max_queue` messages wait unread, the server's Close sits behind them, and
        `close()` gives up after `close_timeout` (10 s), direct to the SDK as through the shim.
        Returns the seconds the close took."""
        t0 = time.perf_counter()
        closing = asyncio.ensure_future(self.ws.close())
        with contextlib.suppress(websockets.ConnectionClosed):
            async for _ in self.ws:
                pass
        await closing
        return time.perf_counter() - t0


@contextlib.asynccontextmanager
async def foxglove_client(port: int, *names: str) -> AsyncIterator[FoxgloveClient]:
    """A connected `FoxgloveClient` that closes by draining (see `FoxgloveClient.aclose`)."""
    ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=list(names or [SUBPROTOCOL]))
    client = FoxgloveClient(ws)
    try:
        yield client
    finally:
        await client.aclose()


async def test_a_foxglove_client_sees_every_channel_and_decodes_the_robot(zenoh_pair):
    robot, viewer = zenoh_pair
    view = fv.View("r1")
    feed = fv.Feed(view)
    feed.start()
    server = fv.start_server(view, "127.0.0.1", 0)
    subs = fv.subscribe(viewer, "p3dx/r1", feed, time.time_ns)
    try:
        async with foxglove_client(server.port) as client:
            assert client.ws.subprotocol == SUBPROTOCOL
            await client.handshake(view.topics())
            assert client.server_info["name"] == "p3dx-rt r1"
            assert not {"clientPublish", "services", "parameters"} & set(client.server_info.get("capabilities", []))
            kinds = {c["topic"].rsplit("/", 1)[-1]: c["schemaName"] for c in client.channels.values()}
            assert kinds["tf"] == "foxglove.FrameTransform" and kinds["pose"] == "foxglove.PoseInFrame"
            assert kinds["scene"] == "foxglove.SceneUpdate" and kinds["events"] == "foxglove.Log"
            await client.subscribe_all()
            await asyncio.sleep(0.3)
            pose = {"x": 1.0, "y": 2.0, "theta": math.pi / 2}
            ref = {"x": 1.0, "y": 2.1, "theta": math.pi / 2}
            for k in range(3):
                tel = S.Telemetry(
                    robot_id="r1",
                    t=float(k),
                    seq=k,
                    state="RUNNING",
                    pose={**pose, "x": 1.0 + 0.1 * k},
                    reference=ref,
                    position_error_m=0.1,
                    heading_error_rad=0.02,
                    velocity={"v": 0.2, "omega": 0.0},
                    command={"v_m_s": 0.25, "omega_rad_s": 0.1},
                    estimates={"alpha_hat": 3.0, "pi_hat": 0.2},
                    loop={"lateness_ms": 0.4},
                )
                robot.put("p3dx/r1/telemetry", tel.to_json())
            robot.put(
                "p3dx/r1/odom",
                S.Odom(robot_id="r1", t=1.0, pose=pose, v=0.2, omega=0.0, sonar=[(3, 1.5), (4, 0.9)]).to_json(),
            )
            robot.put("p3dx/r1/state", S.StateChange(robot_id="r1", t=1.0, state="ESTOP", previous="RUNNING").to_json())
            robot.put("p3dx/r1/events", S.Event(robot_id="r1", t=1.0, kind="estop", message="zenoh put").to_json())
            robot.put("p3dx/r1/telemetry", b"{not json")  # a bad sample costs a counter, nothing else
            await client.collect(
                lambda m: (
                    len(m.get("/p3dx/r1/tf", [])) == 3
                    and "/p3dx/r1/sonar" in m
                    and "/p3dx/r1/events" in m
                    and "/p3dx/r1/state" in m
                )
            )

            def final_scene(m):  # the latest scene shows all three poses and the echoes (any arrival order)
                sc = m.get("/p3dx/r1/scene")
                if not sc:
                    return False
                ents = {e.id: e for e in sc[-1][1].entities}
                return "sonar" in ents and len(ents["path"].lines[0].points) == 3

            await client.collect(final_scene)
    finally:
        for s in subs:
            s.undeclare()
        feed.stop()
        server.stop()
    m = client.messages
    tf = m["/p3dx/r1/tf"][-1][1]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("odom", "base_link")
    assert tf.translation.x == pytest.approx(1.2) and tf.rotation.z == pytest.approx(math.sin(math.pi / 4))
    assert m["/p3dx/r1/reference"][-1][1].pose.position.y == pytest.approx(2.1)
    scene = m["/p3dx/r1/scene"][-1][1]
    ents = {e.id: e for e in scene.entities}
    assert len(ents["path"].lines[0].points) == 3 and ents["footprint"].frame_id == "base_link"
    assert len(ents["sonar"].spheres) == 2
    errs = m["/p3dx/r1/errors"][-1][1]
    assert errs["position_error_m"] == 0.1 and errs["heading_error_rad"] == 0.02
    cmd = m["/p3dx/r1/command"][-1][1]
    assert (cmd["v_cmd_m_s"], cmd["v_meas_m_s"]) == (0.25, 0.2)
    assert m["/p3dx/r1/estimates"][-1][1]["alpha_hat"] == 3.0
    assert m["/p3dx/r1/sonar"][-1][1]["ranges_m"][3:5] == [1.5, 0.9]
    assert m["/p3dx/r1/state"][-1][1]["state"] == "ESTOP"
    log = m["/p3dx/r1/events"][-1][1]
    assert log.name == "estop" and "zenoh put" in log.message
    S.Telemetry.model_validate(m["/p3dx/r1/telemetry"][-1][1])
    assert feed.bad == 1


async def test_the_view_cli_serves_a_recording(tmp_path):
    from support import free_port

    from p3dx_rt.recording import Sample
    from p3dx_rt.services.data.record_mcap import McapSink, json_channels

    path = tmp_path / "r.mcap"
    sink = McapSink(path, json_channels("p3dx/r9"))
    for k in range(5):
        tel = S.Telemetry(robot_id="r9", t=float(k), seq=k, state="RUNNING", pose={"x": 0.1 * k, "y": 0, "theta": 0})
        sink.write(Sample(10**18 + k, k, "p3dx/r9/telemetry", tel.to_json()))
    sink.close()
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "p3dx_rt.services.cli",
            "view",
            str(path),
            "--rate",
            "max",
            "--listen",
            f"127.0.0.1:{port}",
            "--duration",
            "20",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = await asyncio.to_thread(proc.stdout.readline)
        assert f"ws://127.0.0.1:{port}" in line, line + proc.stderr.read()
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL]) as ws:
            client = FoxgloveClient(ws)
            await client.handshake(["/p3dx/r9/tf", "/p3dx/r9/telemetry"])
    finally:
        proc.terminate()
        proc.wait(10)
    assert proc.returncode == 0


def test_bad_listen_addresses_are_refused():
    for bad in ("8765", "host:", ":80", "h:99999", "h:x"):
        out = subprocess.run(
            [sys.executable, "-m", "p3dx_rt.services.cli", "view", "--listen", bad],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert out.returncode == 2 and "--listen" in out.stderr, bad


def test_the_layout_only_names_channels_the_view_offers():
    from pathlib import Path

    layout = json.loads((Path(__file__).resolve().parent.parent / "deploy/foxglove/p3dx-rt.json").read_text())
    view = fv.View("p3dx")
    topics = set(view.topics())
    named = set()
    for cfg in layout["configById"].values():
        named |= {p["value"].split(".")[0] for p in cfg.get("paths", [])}
        named |= set(cfg.get("topics", {}))
        for k in ("topicPath", "topicToRender"):
            if k in cfg:
                named.add(cfg[k])
    assert named and named <= topics, named - topics
    fields = {"errors": fv._ERRORS, "command": fv._COMMAND, "estimates": fv._ESTIMATES, "loop": fv._LOOP}
    for cfg in layout["configById"].values():
        for p in cfg.get("paths", []):
            topic, field = p["value"].split(".")
            assert field in fields[topic.rsplit("/", 1)[-1]], p


# ------------------------------------------------------------------ both subprotocol names

CLASSIC = "foxglove.websocket.v1"


def _telemetry(robot: str, k: int) -> dict:
    return S.Telemetry(
        robot_id=robot, t=float(k), seq=k, state="RUNNING", pose={"x": 0.1 * k, "y": 0.0, "theta": 0.0}
    ).model_dump(mode="json")


@pytest.mark.parametrize("name", [SUBPROTOCOL, CLASSIC])
async def test_a_client_offering_either_name_gets_that_name_and_the_data(name):
    """The SDK speaks only foxglove.sdk.v1; the shim in front answers a classic client under the
    name it offered (a client closes a connection whose chosen name it did not offer)."""
    view = fv.View("r2")
    server = fv.start_server(view, "127.0.0.1", 0)
    try:
        async with foxglove_client(server.port, name) as client:
            assert client.ws.subprotocol == name
            await client.handshake(view.topics())
            assert client.server_info["name"] == "p3dx-rt r2"
            await client.subscribe_all()
            await asyncio.sleep(0.2)
            for k in range(3):
                view.on_payload("telemetry", _telemetry("r2", k), 10**18 + k)
            await client.collect(lambda m: len(m.get("/p3dx/r2/tf", [])) == 3)
        assert client.messages["/p3dx/r2/tf"][-1][1].translation.x == pytest.approx(0.2)
        assert server.renamed == (1 if name == CLASSIC else 0)
    finally:
        server.stop()


@pytest.mark.parametrize("name", [SUBPROTOCOL, CLASSIC, "direct"])
async def test_a_client_that_stopped_reading_still_closes_promptly(name):
    """A client that let a burst pile up unread until its socket paused still closes at once when it
    reads on while closing (through the shim under either name, and direct to the SDK: the hold was
    the client's, the same both ways). A plain `close()` there waits its whole `close_timeout`: the
    server hangs up after the client's Close (foxglove-sdk sends no Close of its own, so the code
    is 1006), and a paused socket never sees the hang-up."""
    view = fv.View("r6")
    server = fv.start_server(view, "127.0.0.1", 0)
    try:
        port, offer = (server.upstream_port, SUBPROTOCOL) if name == "direct" else (server.port, name)
        ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[offer], close_timeout=10)
        client = FoxgloveClient(ws)
        await client.handshake(view.topics())
        await client.subscribe_all()
        await client.collect(lambda m: True, timeout=1)  # the subscription is in before the burst
        k = 0
        end = time.monotonic() + 20
        while ws.transport.is_reading():  # a burst nobody reads, until websockets pauses the socket
            assert time.monotonic() < end, "the client never saturated"
            view.on_payload("telemetry", _telemetry("r6", k), 10**18 + k)
            k += 1
            await asyncio.sleep(0.01)  # hand the loop to the client's reader (not a wait for time)
        took = await client.aclose()
        assert ws.state is websockets.protocol.State.CLOSED
        assert took < 3.0, f"close took {took:.1f} s (a held close takes close_timeout, 10 s)"
    finally:
        server.stop()


async def test_offering_both_names_picks_the_current_one():
    view = fv.View("r3")
    server = fv.start_server(view, "127.0.0.1", 0)
    try:
        async with websockets.connect(f"ws://127.0.0.1:{server.port}", subprotocols=[CLASSIC, SUBPROTOCOL]) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            await FoxgloveClient(ws).handshake(view.topics())
    finally:
        server.stop()


async def test_a_client_offering_neither_name_is_told_which_are_accepted():
    view = fv.View("r4")
    server = fv.start_server(view, "127.0.0.1", 0)
    try:
        with pytest.raises(websockets.exceptions.InvalidStatus) as info:
            async with websockets.connect(f"ws://127.0.0.1:{server.port}", subprotocols=["chat.v2"]):
                pass
        resp = info.value.response
        assert resp.status_code == 400
        body = resp.body.decode()
        assert SUBPROTOCOL in body and CLASSIC in body and "chat.v2" in body, body
        assert server.refused == 1
        async with websockets.connect(f"ws://127.0.0.1:{server.port}", subprotocols=[CLASSIC]) as ws:
            await FoxgloveClient(ws).handshake(view.topics())  # a refusal leaves the server serving
    finally:
        server.stop()


async def test_a_client_that_sends_garbage_or_nothing_costs_nothing():
    view = fv.View("r5")
    server = fv.start_server(view, "127.0.0.1", 0)
    try:
        r, w = await asyncio.open_connection("127.0.0.1", server.port)
        w.write(b"\x00" * 70000)  # no end of head within the limit
        await w.drain()
        assert await asyncio.wait_for(r.read(), 5) == b""  # closed on it
        w.close()
        r, w = await asyncio.open_connection("127.0.0.1", server.port)
        w.close()  # connect and leave
        async with websockets.connect(f"ws://127.0.0.1:{server.port}", subprotocols=[CLASSIC]) as ws:
            await FoxgloveClient(ws).handshake(view.topics())
    finally:
        server.stop()


def test_a_busy_port_is_an_error_not_a_hang():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(OSError):
            fv.start_server(fv.View("r6"), "127.0.0.1", s.getsockname()[1])


@pytest.fixture(scope="module")
def ws_protocol_client(tmp_path_factory):
    """@foxglove/ws-protocol and ws installed into a temp dir (npm, registry only); skipped with
    the reason where node/npm or the registry is not there."""
    import shutil

    node, npm = shutil.which("node"), shutil.which("npm")
    if not node or not npm:
        pytest.skip("node/npm not installed: the @foxglove/ws-protocol client check needs them")
    d = tmp_path_factory.mktemp("npm")
    try:
        done = subprocess.run(
            [npm, "install", "--no-audit", "--no-fund", "--silent", "--prefer-offline", "@foxglove/ws-protocol", "ws"],
            cwd=d,
            capture_output=True,
            text=True,
            timeout=90,
        )
    except subprocess.TimeoutExpired:
        pytest.skip("npm install of @foxglove/ws-protocol took over 90 s (no registry?)")
    if done.returncode != 0:
        pytest.skip(f"npm install of @foxglove/ws-protocol failed (no registry?): {done.stderr.strip()[-300:]}")
    from pathlib import Path

    script = d / "client.js"
    script.write_text((Path(__file__).parent / "data" / "foxglove_ws_client.js").read_text())
    return node, script


async def test_foxglove_ws_protocol_client_connects_with_its_default_subprotocol(ws_protocol_client):
    node, script = ws_protocol_client
    view = fv.View("r7")
    server = fv.start_server(view, "127.0.0.1", 0)
    proc = await asyncio.create_subprocess_exec(
        node,
        str(script),
        f"ws://127.0.0.1:{server.port}",
        "/p3dx/r7/telemetry",
        cwd=script.parent,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        k = 0
        while proc.returncode is None:  # publish until the client has its message and leaves
            view.on_payload("telemetry", _telemetry("r7", k), 10**18 + k)
            k += 1
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(proc.wait(), 0.1)
        out, err = await proc.communicate()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        server.stop()
    events = [json.loads(line) for line in out.decode().splitlines()]
    assert proc.returncode == 0, (events, err.decode())
    info = next(e for e in events if e["event"] == "serverInfo")
    assert info["offered"] == CLASSIC and info["subprotocol"] == CLASSIC and info["name"] == "p3dx-rt r7"
    adv = next(e for e in events if e["event"] == "advertise")
    assert set(view.topics()) <= set(adv["topics"])
    msg = next(e for e in events if e["event"] == "message")
    assert msg["topic"] == "/p3dx/r7/telemetry" and msg["json"]["robot_id"] == "r7"


def test_view_help_is_complete():
    out = subprocess.run(
        [sys.executable, "-m", "p3dx_rt.services.cli", "view", "--help"], capture_output=True, text=True, timeout=30
    ).stdout
    flat = " ".join(out.split())
    assert "or of a recording: `p3dx-rt view FILE.mcap [--rate N]`." in flat, out
    assert "foxglove.sdk.v1" in flat and "foxglove.websocket.v1" in flat, out
    for opt in ("--robot ID", "--listen HOST:PORT", "--rate", "--duration S"):
        assert opt in out, opt


async def test_stopping_with_clients_connected_logs_no_traceback(caplog):
    """`stop()` cancels the relays of connected clients; each ends quietly (no asyncio callback
    traceback per client) and the clients see the connection end."""
    view = fv.View("r8")
    server = fv.start_server(view, "127.0.0.1", 0)
    clients = []
    try:
        for name in (SUBPROTOCOL, CLASSIC):
            ws = await websockets.connect(f"ws://127.0.0.1:{server.port}", subprotocols=[name], close_timeout=2)
            await FoxgloveClient(ws).handshake(view.topics())
            clients.append(ws)
    finally:
        with caplog.at_level(logging.ERROR, logger="asyncio"):
            await asyncio.to_thread(server.stop)
    for ws in clients:
        with pytest.raises(websockets.ConnectionClosed):
            await asyncio.wait_for(ws.recv(), 5)
    assert not [r for r in caplog.records if r.name == "asyncio"], [r.getMessage() for r in caplog.records]
