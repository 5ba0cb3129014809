"""The fault proxy itself: every fault does what it says, deterministically, in-process and as a
TCP / pty proxy (process mode included) between a real ArcosClient and the fake robot.
(The engine alone, with an injected clock: tests/test_faults.py.)"""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
import time

import pytest
from support import wait_for

from p3dx_rt.arcos import commands as C
from p3dx_rt.arcos.framing import StreamParser
from p3dx_rt.drivers.client import ArcosClient
from p3dx_rt.drivers.errors import ArcosConnectionError
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer
from p3dx_rt.drivers.fault_proxy import (
    FaultInjector,
    FaultLink,
    FaultSpec,
    ProxyTransport,
    PtyFaultProxy,
    TcpFaultProxy,
)
from p3dx_rt.drivers.transports import proxy_factory

STREAM = [C.vel(100 + i) for i in range(200)]


def run(inj: FaultInjector, chunks: list[bytes], t0: float = 0.0, dt: float = 0.01) -> list[tuple[float, bytes]]:
    out: list[tuple[float, bytes]] = []
    for i, c in enumerate(chunks):
        out += inj.process(c, t0 + i * dt)
    return out


def test_spec_parse_and_validation() -> None:
    spec = FaultSpec.parse("corrupt=0.01, delay_ms=50,split=1,split_max=3")
    assert spec == FaultSpec(corrupt=0.01, delay_ms=50, split=1, split_max=3) and spec.active and spec.timed
    assert not FaultSpec().active
    for bad in ("corrupt=2", "drop=-0.1", "delay_ms=nan", "split_max=1.5", "bogus=1", "drop"):
        with pytest.raises(ValueError):
            FaultSpec.parse(bad)
    # the old spellings are refused with the new one named
    for old, new in (("delay=0.05", "delay_ms"), ("jitter=0.1", "jitter_ms"), ("split=3", "split_max")):
        with pytest.raises(ValueError, match=new):
            FaultSpec.parse(old)


def test_no_faults_is_transparent_and_synchronous() -> None:
    inj = FaultInjector(FaultSpec())
    out = run(inj, STREAM)
    assert b"".join(p for _, p in out) == b"".join(STREAM)
    assert all(due == i * 0.01 for i, (due, _) in enumerate(out))


def test_same_seed_same_faults_other_seed_differs() -> None:
    spec = FaultSpec(drop=0.1, corrupt=0.02, duplicate=0.1, split=1, split_max=5, reorder=0.1, jitter_ms=50)
    a = run(FaultInjector(spec, seed=7), STREAM)
    b = run(FaultInjector(spec, seed=7), STREAM)
    c = run(FaultInjector(spec, seed=8), STREAM)
    assert a == b
    assert a != c


def test_drop_rate_and_counters() -> None:
    inj = FaultInjector(FaultSpec(drop=0.25), seed=1)
    out = run(inj, STREAM * 10)
    st = inj.stats
    assert st.chunks_in == 2000 and st.dropped_chunks + len(out) == 2000
    assert 0.2 < st.dropped_chunks / 2000 < 0.3


def test_corruption_changes_bytes_and_the_parser_rejects_them() -> None:
    inj = FaultInjector(FaultSpec(corrupt=0.05), seed=2)
    data = b"".join(p for _, p in run(inj, STREAM))
    assert len(data) == len(b"".join(STREAM))
    diff = sum(x != y for x, y in zip(data, b"".join(STREAM), strict=True))
    assert diff == inj.stats.corrupted_bytes > 0
    parser = StreamParser(known_types=None)
    frames = parser.feed(data)
    # every frame that survives is one of the genuine packets; the damaged ones are counted
    genuine = {bytes(p) for p in STREAM}
    assert 0 < len(frames) < len(STREAM)
    assert all(any(f.body() == g[3:-2] for g in genuine) for f in frames)
    assert parser.stats.bad_checksums + parser.stats.junk_bytes > 0


def test_corrupt_chunk_hits_exactly_one_byte() -> None:
    inj = FaultInjector(FaultSpec(corrupt_chunk=1.0), seed=3)
    for (_, piece), orig in zip(run(inj, STREAM), STREAM, strict=True):
        assert sum(x != y for x, y in zip(piece, orig, strict=True)) == 1


def test_duplicate_split_reorder() -> None:
    dup = FaultInjector(FaultSpec(duplicate=1.0))
    assert [p for _, p in dup.process(b"abc", 0.0)] == [b"abc", b"abc"]
    sp = FaultInjector(FaultSpec(split=1, split_max=2), seed=4)
    pieces = [p for _, p in sp.process(b"abcdefghij", 0.0)]
    assert b"".join(pieces) == b"abcdefghij" and all(1 <= len(p) <= 2 for p in pieces) and len(pieces) >= 5
    ro = FaultInjector(FaultSpec(reorder=1.0))
    assert ro.process(b"A", 0.0) == []
    assert [p for _, p in ro.process(b"B", 0.1)] == [b"B", b"A"]
    assert [p for _, p in ro.process(b"C", 0.2)] == []
    assert [p for _, p in ro.release_held(0.3)] == [b"C"]


def test_delay_and_jitter_never_reorder_the_stream() -> None:
    inj = FaultInjector(FaultSpec(delay_ms=50, jitter_ms=200), seed=5)
    out = run(inj, STREAM, dt=0.001)
    dues = [d for d, _ in out]
    assert dues == sorted(dues)
    assert all(d >= i * 0.001 + 0.05 for i, d in enumerate(dues))
    assert b"".join(p for _, p in out) == b"".join(STREAM)


async def _robot_tcp() -> tuple[FakeRobot, FakeRobotServer, str]:
    robot = FakeRobot(FakeRobotConfig(seed=1))
    server = FakeRobotServer(robot)
    host, port = await server.serve_tcp("127.0.0.1", 0)
    return robot, server, f"tcp://{host}:{port}"


async def test_in_process_link_carries_a_session_and_delays_sips() -> None:
    robot, server, url = await _robot_tcp()
    link = FaultLink(rx=FaultSpec(delay_ms=80), capture=True)
    client = ArcosClient(url, transport_factory=proxy_factory(link))
    try:
        await client.connect()
        assert robot.streaming and isinstance(client.transport, ProxyTransport) and client.transport.kind == "tcp"
        n = robot.sips_sent
        st = await client.wait_for(lambda s: s.seq >= 3, 2.0)
        assert st.seq >= 3 and robot.sips_sent > n
        # the bytes reach the client 80 ms after the robot sent them
        assert link.captured_rx is not None and link.delivered_rx is not None
        mark = len(link.captured_rx) + 1
        t_sent = t_got = None
        t_end = time.monotonic() + 2
        while t_got is None and time.monotonic() < t_end:
            now = time.monotonic()
            if t_sent is None and len(link.captured_rx) >= mark:
                t_sent = now
            if len(link.delivered_rx) >= mark:
                t_got = now
            await asyncio.sleep(0.002)
        assert t_sent is not None and t_got is not None
        assert 0.06 <= t_got - t_sent <= 0.2
        # the e-stop still leaves synchronously: no up-direction delay configured
        client.estop()
        await asyncio.sleep(0.02)
        assert any(c.cmd == C.Cmd.E_STOP for _, c in robot.received_commands)
        assert link.captured_rx and link.delivered_rx
        assert link.delivered_rx in link.captured_rx or link.captured_rx.startswith(link.delivered_rx)
    finally:
        await client.disconnect()
        await server.aclose()


async def test_cut_close_severs_and_refuses_until_restored() -> None:
    robot, server, url = await _robot_tcp()
    link = FaultLink()
    client = ArcosClient(url, transport_factory=proxy_factory(link))
    try:
        await client.connect()
        link.cut("close")
        await asyncio.wait_for(client.link_lost.wait(), 1.0)
        await asyncio.sleep(0.05)
        assert not robot.connected
        with pytest.raises(ArcosConnectionError):
            await ArcosClient(url, transport_factory=proxy_factory(link)).connect()
        assert link.refused == 1
        link.restore()
        c2 = ArcosClient(url, transport_factory=proxy_factory(link))
        await c2.connect()
        assert robot.streaming
        await c2.disconnect()
        assert [e.what for e in link.events if not e.what.startswith("open")] == ["cut:close", "restore"]
    finally:
        await client.disconnect()
        await server.aclose()


async def test_cut_silent_starves_the_client_and_the_robot() -> None:
    robot, server, url = await _robot_tcp()
    link = FaultLink()
    client = ArcosClient(url, sip_timeout_cycles=3, transport_factory=proxy_factory(link))
    try:
        await client.connect()
        rx = len(robot.received_commands)
        link.cut("silent")
        t0 = time.monotonic()
        await asyncio.wait_for(client.link_lost.wait(), 2.0)
        assert 0.25 < time.monotonic() - t0 < 1.0
        assert len(robot.received_commands) == rx  # the keep-alive never got through
        assert link.rx.stats.cut_bytes > 0
    finally:
        await client.disconnect()
        await server.aclose()


async def test_tcp_proxy_with_corruption_counts_bad_frames() -> None:
    robot, server, url = await _robot_tcp()
    proxy = TcpFaultProxy(url, FaultLink(rx=FaultSpec(corrupt_chunk=0.3, split=1, split_max=7), seed=3))
    front = await proxy.start()
    client = ArcosClient(front, sip_timeout_cycles=10)
    try:
        await client.connect()

        def seen() -> bool:
            st = client.stats()
            damaged = st["parser"]["bad_checksums"] + st["parser"]["junk_bytes"] > 0
            rx = proxy.link.rx.stats
            return st["sips"] >= 5 and damaged and rx.corrupted_chunks > 0 and rx.split_pieces > 0

        with contextlib.suppress(AssertionError):  # within the 1.2 s as before; the asserts say what is missing
            await wait_for(seen, timeout=1.2)
        st = client.stats()
        assert st["sips"] >= 5
        assert st["parser"]["bad_checksums"] + st["parser"]["junk_bytes"] > 0
        assert proxy.link.rx.stats.corrupted_chunks > 0 and proxy.link.rx.stats.split_pieces > 0
        proxy.cut("close")
        await asyncio.wait_for(client.link_lost.wait(), 1.0)
    finally:
        await client.disconnect()
        await proxy.aclose()
        await server.aclose()


async def test_pty_proxy_keeps_the_robot_side_open_across_client_sessions() -> None:
    robot = FakeRobot(FakeRobotConfig(seed=2))
    server = FakeRobotServer(robot)
    host, port = await server.serve_tcp("127.0.0.1", 0)
    proxy = PtyFaultProxy(f"tcp://{host}:{port}")
    path = await proxy.start()
    try:
        c1 = ArcosClient(path)
        await c1.connect()
        await c1.wait_for(lambda s: s.seq >= 2, 2.0)
        proxy.cut()
        await asyncio.wait_for(c1.link_lost.wait(), 2.0)
        assert robot.streaming  # a pulled serial cable: the robot did not notice
        proxy.restore()
        c2 = ArcosClient(path)
        await c2.connect()  # the handshake closes the robot's stale session first
        assert c2.stats()["handshake_closes"] >= 1
        await c2.disconnect()
        await c1.disconnect()
    finally:
        await proxy.aclose()
        await server.aclose()


@pytest.mark.slow
async def test_process_mode_with_stdin_control() -> None:
    robot, server, url = await _robot_tcp()
    env = {**os.environ}
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "p3dx_rt.drivers.fault_proxy",
        "--upstream",
        url,
        "--rx",
        "drop=0.0",
        "--seed",
        "1",
        stdin=asyncio.subprocess.PIPE,
        stdout=asyncio.subprocess.PIPE,
        env=env,
    )
    try:
        assert proc.stdout is not None and proc.stdin is not None
        line = (await asyncio.wait_for(proc.stdout.readline(), 20)).decode().split()
        assert line[0] == "LISTEN" and line[1].startswith("tcp://127.0.0.1:")
        client = ArcosClient(line[1])
        await client.connect()
        assert robot.streaming
        proc.stdin.write(b"rx bogus=1\n")
        assert (await proc.stdout.readline()).startswith(b"ERROR")
        proc.stdin.write(b"down drop=0.5\n")
        assert b"'rx'" in (await proc.stdout.readline())  # the old verb names the new one
        proc.stdin.write(b"rx drop=0\n")
        assert (await proc.stdout.readline()).strip() == b"OK rx"
        proc.stdin.write(b"cut close\n")
        assert (await proc.stdout.readline()).strip() == b"OK cut"
        await asyncio.wait_for(client.link_lost.wait(), 2.0)
        proc.stdin.write(b"restore\n")
        assert (await proc.stdout.readline()).strip() == b"OK restore"
        c2 = ArcosClient(line[1])
        await c2.connect()
        await c2.disconnect()
        await client.disconnect()
        proc.terminate()
        assert await asyncio.wait_for(proc.wait(), 5) == 0
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        await server.aclose()
