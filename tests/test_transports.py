"""Transports: URL parsing, a real pty as a serial port, real TCP on 127.0.0.1, the in-process fake."""

from __future__ import annotations

import asyncio
import os
import socket
import termios
import tty

import pytest

from p3dx_rt.drivers.errors import ArcosConnectionError
from p3dx_rt.drivers.transports import DEFAULT_TCP_PORT, open_transport, parse_port_url

# ---- URL parsing ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "kind", "path", "host", "port", "baud"),
    [
        ("/dev/ttyS0", "serial", "/dev/ttyS0", "", 0, 9600),
        ("/dev/ttyUSB1?baud=38400", "serial", "/dev/ttyUSB1", "", 0, 38400),
        ("serial:///dev/ttyUSB0?baud=115200", "serial", "/dev/ttyUSB0", "", 0, 115200),
        (
            "serial:///dev/serial/by-id/usb-FTDI_X-if00-port0",
            "serial",
            "/dev/serial/by-id/usb-FTDI_X-if00-port0",
            "",
            0,
            9600,
        ),
        ("tcp://127.0.0.1:8101", "tcp", "", "127.0.0.1", 8101, 9600),
        ("tcp://mobilesim.local", "tcp", "", "mobilesim.local", DEFAULT_TCP_PORT, 9600),
        ("tcp://[::1]:9000", "tcp", "", "::1", 9000, 9600),
        ("fake://", "fake", "", "", 0, 9600),
        ("fake://?subclass=p3dx&mass=12:16:90&sip_ms=100&seed=1", "fake", "", "", 0, 9600),
    ],
)
def test_parse_good_urls(url: str, kind: str, path: str, host: str, port: int, baud: int) -> None:
    spec = parse_port_url(url)
    assert (spec.kind, spec.path, spec.host, spec.port, spec.baud) == (kind, path, host, port, baud)
    assert spec.url == url


@pytest.mark.parametrize(
    ("url", "fragment"),
    [
        ("", "empty"),
        ("ttyS0", "no scheme"),
        ("udp://1.2.3.4:8101", "unknown scheme"),
        ("serial://dev/ttyUSB0", "three slashes"),
        ("serial://", "no device path"),
        ("/dev/ttyS0?baud=fast", "baud must be an integer"),
        ("/dev/ttyS0?baud=-5", "positive"),
        ("/dev/ttyS0?speed=9600", "unknown option"),
        ("tcp://:8101", "no host"),
        ("tcp://host:99999", "bad port"),
        ("tcp://host:0", "port 0"),
        ("tcp://host:8101/path", "must not have a path"),
        ("tcp://host?timeout=-1", "timeout"),
        ("fake://?subclass=amigo", "subclass"),
        ("fake://?colour=red", "unknown fake robot option"),
        ("fake://?sip_ms=abc", "sip_ms"),
        ("fake://?mass=12:x", "mass schedule"),
        ("/dev/ttyS0?baud=1&baud=2", "given twice"),
    ],
)
def test_parse_bad_urls_say_why(url: str, fragment: str) -> None:
    with pytest.raises(ValueError) as info:
        parse_port_url(url)
    assert fragment in str(info.value)


# ---- helpers ----------------------------------------------------------------------------------


class Sink:
    def __init__(self) -> None:
        self.data = bytearray()
        self.lost: list[Exception | None] = []
        self.event = asyncio.Event()

    def on_bytes(self, b: bytes) -> None:
        self.data += b
        self.event.set()

    def on_lost(self, exc: Exception | None) -> None:
        self.lost.append(exc)
        self.event.set()

    async def wait_for(self, n: int) -> bytes:
        async with asyncio.timeout(3):
            while len(self.data) < n:
                self.event.clear()
                await self.event.wait()
        return bytes(self.data)


def _read_fd(fd: int, n: int, timeout: float = 2.0) -> bytes:
    import select

    out = b""
    while len(out) < n:
        r, _, _ = select.select([fd], [], [], timeout)
        if not r:
            break
        out += os.read(fd, n - len(out))
    return out


# ---- serial over a real pty ---------------------------------------------------------------------


async def test_serial_over_pty_both_directions_and_baud_change() -> None:
    master, slave = os.openpty()
    tty.setraw(master)
    path = os.ttyname(slave)
    sink = Sink()
    try:
        tr = await open_transport(f"serial://{path}", on_bytes=sink.on_bytes, on_lost=sink.on_lost)
        assert tr.kind == "serial" and tr.baud == 9600
        # 8N1 raw, as ARCOS needs: no echo, no canonical mode, 8 data bits, no parity
        attrs = termios.tcgetattr(slave)
        assert attrs[3] & (termios.ICANON | termios.ECHO) == 0
        assert attrs[2] & termios.CSIZE == termios.CS8 and not attrs[2] & termios.PARENB
        tr.write(b"\xfa\xfb\x03\x00\x00\x00")
        # synchronous write: the bytes are in the pty before write() returns, without awaiting
        assert _read_fd(master, 6) == b"\xfa\xfb\x03\x00\x00\x00"
        os.write(master, b"\x00\x01\xfa\xfb")
        assert await sink.wait_for(4) == b"\x00\x01\xfa\xfb"
        tr.set_baud(115200)
        assert tr.baud == 115200
        assert termios.tcgetattr(slave)[5] == termios.B115200
        assert tr.bytes_out == 6 and tr.bytes_in == 4
        tr.close()
        async with asyncio.timeout(2):
            while not sink.lost:
                await asyncio.sleep(0.01)
        with pytest.raises(ArcosConnectionError):
            tr.write(b"x")
    finally:
        os.close(master)
        os.close(slave)


async def test_serial_missing_device_is_a_connection_error() -> None:
    sink = Sink()
    with pytest.raises(ArcosConnectionError, match="/dev/does-not-exist"):
        await open_transport("/dev/does-not-exist", on_bytes=sink.on_bytes, on_lost=sink.on_lost)


# ---- TCP loopback -----------------------------------------------------------------------------------


async def test_tcp_loopback_nodelay_and_peer_close() -> None:
    got = bytearray()
    peer: dict[str, asyncio.StreamWriter] = {}
    connected = asyncio.Event()

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer["w"] = writer
        connected.set()
        got.extend(await reader.readexactly(3))

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    sink = Sink()
    try:
        tr = await open_transport(f"tcp://127.0.0.1:{port}", on_bytes=sink.on_bytes, on_lost=sink.on_lost)
        assert tr.kind == "tcp" and tr.baud is None
        sock = tr._tr.get_extra_info("socket")  # noqa: SLF001 - checking the socket option
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
        with pytest.raises(ArcosConnectionError, match="no baud"):
            tr.set_baud(9600)
        await asyncio.wait_for(connected.wait(), 2)
        tr.write(b"abc")
        peer["w"].write(b"xyz")
        await peer["w"].drain()
        assert await sink.wait_for(3) == b"xyz"
        async with asyncio.timeout(2):
            while len(got) < 3:
                await asyncio.sleep(0.01)
        assert bytes(got) == b"abc"
        peer["w"].close()
        async with asyncio.timeout(2):
            while not sink.lost:
                await asyncio.sleep(0.01)
        assert tr.closed
    finally:
        server.close()
        await server.wait_closed()


async def test_tcp_refused_is_a_connection_error() -> None:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    sink = Sink()
    with pytest.raises(ArcosConnectionError, match=f"127.0.0.1:{port}"):
        await open_transport(f"tcp://127.0.0.1:{port}", on_bytes=sink.on_bytes, on_lost=sink.on_lost)


# ---- fake:// -----------------------------------------------------------------------------------


async def test_fake_transport_echoes_sync_without_os_resources() -> None:
    fds_before = len(os.listdir("/proc/self/fd"))
    sink = Sink()
    tr = await open_transport("fake://?subclass=p3dx&seed=3", on_bytes=sink.on_bytes, on_lost=sink.on_lost)
    try:
        assert tr.kind == "fake"
        assert tr.robot.config.subclass == "p3dx"  # type: ignore[attr-defined]
        assert len(os.listdir("/proc/self/fd")) == fds_before
        tr.write(b"\xfa\xfb\x03\x00\x00\x00")
        assert await sink.wait_for(6) == b"\xfa\xfb\x03\x00\x00\x00"
    finally:
        tr.close()
    async with asyncio.timeout(2):
        while not sink.lost:
            await asyncio.sleep(0.01)
    assert sink.lost == [None]


# ---- fault-injecting proxy ----------------------------------------------------------------------


def test_proxy_url_splits_options_and_validates() -> None:
    from p3dx_rt.drivers.proxy import split_proxy_url

    inner, opts = split_proxy_url("proxy+fake://?subclass=p3dx&drop=0.1&seed=2&dir=rx")
    assert inner == "fake://?subclass=p3dx&seed=2" and opts == {"drop": "0.1", "dir": "rx"}
    inner, opts = split_proxy_url("proxy+/dev/ttyS0?baud=38400&delay_ms=3")
    assert inner == "/dev/ttyS0?baud=38400" and opts == {"delay_ms": "3"}
    assert parse_port_url("proxy+tcp://127.0.0.1:8101?corrupt=0.01").path == "tcp://127.0.0.1:8101"
    for bad, msg in (
        ("proxy+fake://?drop=2", "probability"),
        ("proxy+fake://?dir=up", "dir"),
        ("proxy+udp://x", "unknown scheme"),
        ("proxy+fake://?delay_ms=x", "could not convert"),
    ):
        with pytest.raises(ValueError, match=msg):
            parse_port_url(bad)


async def test_proxy_ctl_is_looked_up_at_open_not_at_parse() -> None:
    from p3dx_rt.drivers.errors import PermanentLinkError, is_permanent
    from p3dx_rt.drivers.proxy import _LINKS, FaultLink, register_link, unregister_link

    ctl = FaultLink()
    register_link("t0", ctl)
    try:
        before = (dict(_LINKS), ctl.rx.spec, ctl.tx.spec)
        spec = parse_port_url("proxy+fake://?ctl=t0&drop=0.5")
        assert spec.values["ctl"] == "t0" and spec.inner is not None and spec.inner.kind == "fake"
        assert (dict(_LINKS), ctl.rx.spec, ctl.tx.spec) == before  # parsing changed nothing
        parse_port_url("proxy+fake://?ctl=nobody")  # a name is only a name until opened
        with pytest.raises(PermanentLinkError, match="no fault link registered as 'nobody'") as info:
            await open_transport("proxy+fake://?ctl=nobody", on_bytes=lambda b: None, on_lost=lambda e: None)
        assert is_permanent(info.value)
        tr = await open_transport("proxy+fake://?ctl=t0&drop=0.5", on_bytes=lambda b: None, on_lost=lambda e: None)
        assert ctl.rx.spec.drop == ctl.tx.spec.drop == 0.5 and tr in ctl.transports  # opening applies them
        tr.close()
    finally:
        unregister_link("t0")


async def _proxy_client(url: str, **kw):
    from p3dx_rt.drivers.client import ArcosClient

    client = ArcosClient(url, **kw)
    async with asyncio.timeout(5):
        await client.connect()
    return client


async def test_proxy_corrupt_split_duplicate_reorder_keep_the_stream_parsable() -> None:
    from p3dx_rt.drivers.proxy import FaultLink, register_link, unregister_link

    ctl = FaultLink(seed=7)
    register_link("t1", ctl)
    try:
        # generous link-loss limit: this test is about parsing, not about stale-state handling
        client = await _proxy_client("proxy+fake://?ctl=t1", sip_timeout_cycles=10)
        ctl.set("rx", corrupt=0.001, split=0.5, duplicate=0.1, reorder=0.05)
        rx, tx = ctl.rx.stats, ctl.tx.stats
        s0 = client.stats_.sips
        # enough SIPs through the damage to have split, duplicated or reordered some
        await client.wait_for(
            lambda _: (
                client.stats_.sips >= s0 + 5 and rx.split_chunks > 0 and rx.duplicated_chunks + rx.reordered_chunks > 0
            ),
            5.0,
        )
        p = client.stats()["parser"]
        assert client.connected, client.lost_error
        assert client.stats_.sips >= 5  # damaged SIPs are lost, the rest decode
        assert p["bad_checksums"] == 0 or rx.corrupted_bytes > 0
        assert tx.split_chunks == 0  # dir=rx leaves commands alone
        await client.disconnect()
    finally:
        unregister_link("t1")


async def test_proxy_delay_adds_latency_in_order() -> None:
    from p3dx_rt.drivers.client import ArcosClient
    from p3dx_rt.drivers.faults import FaultSpec
    from p3dx_rt.drivers.proxy import FaultLink
    from p3dx_rt.drivers.transports import proxy_factory

    both = FaultSpec(delay_ms=40, jitter_ms=10)
    ctl = FaultLink(rx=both, tx=both)
    client = ArcosClient("fake://", transport_factory=proxy_factory(ctl))
    async with asyncio.timeout(5):
        await client.connect()
    # SYNC0..2 + CONFIG round trips each cost 2 x (40..50) ms
    assert client.stats_.handshake_s >= 3 * 0.08
    seqs: list[int] = []
    client.on_state.append(lambda s: seqs.append(s.seq))
    await client.wait_for(lambda _: len(seqs) >= 4, 3.0)
    assert seqs == sorted(seqs) and len(seqs) >= 4
    await client.disconnect()


async def test_proxy_silent_cut_is_detected_by_link_loss_and_restore_allows_reconnect() -> None:
    from p3dx_rt.drivers.client import ArcosClient, ClientState
    from p3dx_rt.drivers.errors import ArcosHandshakeError
    from p3dx_rt.drivers.proxy import FaultLink
    from p3dx_rt.drivers.transports import proxy_factory

    ctl = FaultLink()
    factory = proxy_factory(ctl)
    client = ArcosClient("fake://", transport_factory=factory)
    async with asyncio.timeout(5):
        await client.connect()
        ctl.cut()
        t0 = asyncio.get_running_loop().time()
        while client.state is not ClientState.LOST:
            await asyncio.sleep(0.01)
        detect = asyncio.get_running_loop().time() - t0
    assert 0.2 <= detect <= 1.0 and "no SIP" in str(client.lost_error)  # 3 cycles; upper bound: loop slack
    assert ctl.rx.stats.cut_bytes > 0
    again = ArcosClient("fake://", transport_factory=factory, step_timeout_s=0.1, max_silent=2)
    with pytest.raises(ArcosHandshakeError, match="silent"):
        async with asyncio.timeout(5):
            await again.connect()  # the cable is still out
    ctl.restore()
    again = ArcosClient("fake://", transport_factory=factory)
    async with asyncio.timeout(5):
        await again.connect()
        await again.disconnect()


async def test_proxy_cut_with_close_reports_transport_loss_and_writes_stay_synchronous() -> None:
    from p3dx_rt.drivers.client import ClientState
    from p3dx_rt.drivers.faults import FaultSpec
    from p3dx_rt.drivers.proxy import FaultLink, register_link, unregister_link

    ctl = FaultLink(rx=FaultSpec(delay_ms=5))
    register_link("t2", ctl)
    try:
        client = await _proxy_client("proxy+fake://?ctl=t2")
        robot = client.transport.inner.robot  # type: ignore[union-attr]
        client.estop()
        assert robot.command_names()[-1] == "E_STOP"  # tx untouched: still synchronous
        ctl.cut("close")
        async with asyncio.timeout(2):
            while client.state is not ClientState.LOST:
                await asyncio.sleep(0.01)
        assert "link cut by fault injection" in str(client.lost_error)
    finally:
        unregister_link("t2")
