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
        ("serial:///dev/serial/by-id/usb-FTDI_X-if00-port0", "serial", "/dev/serial/by-id/usb-FTDI_X-if00-port0", "", 0, 9600),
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
