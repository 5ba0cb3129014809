"""Byte transports chosen by a port URL: serial (pyserial-asyncio-fast), TCP, in-process fake robot.

Each backend is one small primitive that delivers received bytes to ``on_bytes`` and reports the
end of the link once through ``on_lost``; URL parsing, counters, the closed-state rules and the
error types are shared. ``write()`` is synchronous and hands the bytes to the OS (or to the
in-process fake) before it returns, because the e-stop path must not wait for a loop iteration.

URLs::

    serial:///dev/ttyUSB0?baud=115200    bare /dev/ttyS0 (9600 8N1, raw)
    tcp://127.0.0.1:8101                 tcp://host (port defaults to 8101)
    fake://?subclass=p3dx&mass=12:16:90&sip_ms=100&seed=1
    proxy+<any of the above>?drop=0.01&delay_ms=5   (fault injection, see `proxy`)
"""

from __future__ import annotations

import asyncio
import socket
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any
from urllib.parse import parse_qsl, urlsplit

from .errors import ArcosConnectionError

DEFAULT_TCP_PORT = 8101
DEFAULT_BAUD = 9600
#: Speeds a P3-DX HOST port can run at (HOSTBAUD indices 0..4).
STANDARD_BAUDS = (9600, 19200, 38400, 57600, 115200)
DEFAULT_CONNECT_TIMEOUT_S = 5.0

_SERIAL_OPTIONS = frozenset({"baud"})
_TCP_OPTIONS = frozenset({"timeout"})

OnBytes = Callable[[bytes], None]
OnLost = Callable[[Exception | None], None]


@dataclass(frozen=True, slots=True)
class PortSpec:
    """A parsed port URL. ``path`` is the device (serial) or the robot name (fake, may be empty)."""

    kind: str
    url: str
    path: str = ""
    host: str = ""
    port: int = 0
    baud: int = DEFAULT_BAUD
    options: Mapping[str, str] = field(default_factory=lambda: MappingProxyType({}))


def _query(url: str, query: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for key, value in parse_qsl(query, keep_blank_values=True, strict_parsing=False):
        if key in out:
            raise ValueError(f"port URL {url!r}: option {key!r} given twice")
        out[key] = value
    return out


def _check_options(url: str, opts: Mapping[str, str], allowed: frozenset[str]) -> None:
    unknown = sorted(set(opts) - allowed)
    if unknown:
        raise ValueError(f"port URL {url!r}: unknown option(s) {', '.join(unknown)}; "
                         f"allowed: {', '.join(sorted(allowed)) or 'none'}")


def _parse_baud(url: str, text: str) -> int:
    try:
        baud = int(text)
    except ValueError:
        raise ValueError(f"port URL {url!r}: baud must be an integer, got {text!r}") from None
    if baud <= 0:
        raise ValueError(f"port URL {url!r}: baud must be positive, got {baud}")
    return baud


def parse_port_url(url: str) -> PortSpec:
    """Parse a port URL; raises ``ValueError`` saying what is wrong and what would be accepted."""
    if not isinstance(url, str) or not url.strip():
        raise ValueError("port URL is empty; use serial:///dev/ttyUSB0, /dev/ttyS0, tcp://host:8101 or fake://")
    url = url.strip()
    if url.startswith("proxy+"):
        from .proxy import controller_for

        inner, _ctl = controller_for(url)
        inner_spec = parse_port_url(inner)
        if inner_spec.kind == "proxy":
            raise ValueError(f"port URL {url!r}: a proxy cannot wrap another proxy")
        return PortSpec("proxy", url, path=inner, options=MappingProxyType({}))
    if url.startswith("/"):
        path, _, query = url.partition("?")
        opts = _query(url, query)
        _check_options(url, opts, _SERIAL_OPTIONS)
        baud = _parse_baud(url, opts["baud"]) if "baud" in opts else DEFAULT_BAUD
        return PortSpec("serial", url, path=path, baud=baud, options=MappingProxyType(opts))
    if "://" not in url:
        raise ValueError(f"port URL {url!r} has no scheme; use serial:///dev/ttyUSB0, a device path "
                         f"such as /dev/ttyS0, tcp://host:8101 or fake://")
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    opts = _query(url, parts.query)
    if parts.fragment:
        raise ValueError(f"port URL {url!r}: fragments (#...) are not allowed")
    if scheme == "serial":
        if parts.netloc:
            raise ValueError(f"serial URL {url!r} needs an absolute device path after 'serial://', "
                             f"e.g. serial:///dev/ttyUSB0 (three slashes)")
        if not parts.path.startswith("/") or len(parts.path) < 2:
            raise ValueError(f"serial URL {url!r} has no device path, e.g. serial:///dev/ttyUSB0")
        _check_options(url, opts, _SERIAL_OPTIONS)
        baud = _parse_baud(url, opts["baud"]) if "baud" in opts else DEFAULT_BAUD
        return PortSpec("serial", url, path=parts.path, baud=baud, options=MappingProxyType(opts))
    if scheme == "tcp":
        if parts.path not in ("", "/"):
            raise ValueError(f"tcp URL {url!r} must not have a path; use tcp://host:port")
        try:
            host = parts.hostname
            port = parts.port
        except ValueError as exc:
            raise ValueError(f"tcp URL {url!r}: bad port ({exc}); use tcp://host:port with port 1..65535") from None
        if not host:
            raise ValueError(f"tcp URL {url!r} has no host; use e.g. tcp://127.0.0.1:8101")
        if port == 0:
            raise ValueError(f"tcp URL {url!r}: port 0 is not connectable")
        _check_options(url, opts, _TCP_OPTIONS)
        if "timeout" in opts:
            try:
                if float(opts["timeout"]) <= 0:
                    raise ValueError
            except ValueError:
                raise ValueError(f"tcp URL {url!r}: timeout must be a positive number of seconds") from None
        return PortSpec("tcp", url, host=host, port=port or DEFAULT_TCP_PORT, options=MappingProxyType(opts))
    if scheme == "fake":
        name = (parts.netloc + parts.path).strip("/")
        # The fake robot validates its own options (names, ranges) so the list lives in one place.
        from .fake_robot import FakeRobotConfig

        FakeRobotConfig.from_options(opts, source=url)
        return PortSpec("fake", url, path=name, options=MappingProxyType(opts))
    raise ValueError(f"port URL {url!r}: unknown scheme {parts.scheme!r}; use serial, tcp or fake")


class Transport(ABC):
    """A byte link to a robot. Subclasses implement `_write`, `_close` and optionally `_set_baud`."""

    kind: str = ""

    def __init__(self, spec: PortSpec, on_bytes: OnBytes, on_lost: OnLost) -> None:
        self.spec = spec
        self.url = spec.url
        self._on_bytes = on_bytes
        self._on_lost = on_lost
        self._closed = False
        self._lost_reported = False
        self.bytes_in = 0
        self.bytes_out = 0
        self.writes = 0

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def baud(self) -> int | None:
        """Current line speed for serial links, else None."""
        return None

    def write(self, data: bytes) -> None:
        """Send ``data`` now (synchronously); raises `ArcosConnectionError` once the link is closed."""
        if self._closed:
            raise ArcosConnectionError(f"{self.url}: write on a closed transport")
        self._write(bytes(data))
        self.bytes_out += len(data)
        self.writes += 1

    def set_baud(self, baud: int) -> None:
        """Change the line speed (serial only)."""
        raise ArcosConnectionError(f"{self.url}: a {self.kind} link has no baud rate")

    def close(self) -> None:
        """Close the link; idempotent. ``on_lost`` is called with None once the link is down."""
        if self._closed:
            return
        self._closed = True
        self._close()

    # -- helpers for subclasses ------------------------------------------------------------------
    def _deliver(self, data: bytes) -> None:
        if self._closed or not data:
            return
        self.bytes_in += len(data)
        self._on_bytes(data)

    def _lost(self, exc: Exception | None) -> None:
        if self._lost_reported:
            return
        self._lost_reported = True
        self._closed = True
        self._on_lost(exc)

    @abstractmethod
    def _write(self, data: bytes) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url} {'closed' if self._closed else 'open'}>"


class _LinkProtocol(asyncio.Protocol):
    """Shared asyncio protocol for the serial and TCP backends."""

    def __init__(self) -> None:
        self.owner: Transport | None = None

    def data_received(self, data: bytes) -> None:
        if self.owner is not None:
            self.owner._deliver(data)

    def connection_lost(self, exc: Exception | None) -> None:
        if self.owner is not None:
            self.owner._lost(exc)


class _AsyncioTransport(Transport):
    """Serial and TCP share this: an asyncio transport whose ``write`` tries the OS first."""

    def __init__(self, spec: PortSpec, on_bytes: OnBytes, on_lost: OnLost,
                 transport: asyncio.BaseTransport, protocol: _LinkProtocol) -> None:
        super().__init__(spec, on_bytes, on_lost)
        self._tr: Any = transport
        protocol.owner = self

    def _write(self, data: bytes) -> None:
        if self._tr.is_closing():
            raise ArcosConnectionError(f"{self.url}: link is closing")
        self._tr.write(data)

    def _close(self) -> None:
        self._tr.close()


class SerialTransport(_AsyncioTransport):
    kind = "serial"

    @property
    def baud(self) -> int | None:
        ser = self._tr.serial
        return int(ser.baudrate) if ser is not None else None

    def set_baud(self, baud: int) -> None:
        if baud <= 0:
            raise ValueError(f"baud must be positive, got {baud}")
        ser = self._tr.serial
        if ser is None or self._closed:
            raise ArcosConnectionError(f"{self.url}: cannot change baud on a closed port")
        ser.baudrate = baud


class TcpTransport(_AsyncioTransport):
    kind = "tcp"


async def _open_serial(spec: PortSpec, on_bytes: OnBytes, on_lost: OnLost) -> Transport:
    import serial
    import serial_asyncio_fast

    loop = asyncio.get_running_loop()
    proto = _LinkProtocol()
    try:
        tr, _ = await serial_asyncio_fast.create_serial_connection(
            loop, lambda: proto, spec.path, baudrate=spec.baud, bytesize=serial.EIGHTBITS,
            parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE, xonxoff=False, rtscts=False,
            dsrdtr=False)
    except (OSError, serial.SerialException, ValueError) as exc:
        raise ArcosConnectionError(f"cannot open serial port {spec.path} at {spec.baud} baud: {exc}") from exc
    return SerialTransport(spec, on_bytes, on_lost, tr, proto)


async def _open_tcp(spec: PortSpec, on_bytes: OnBytes, on_lost: OnLost) -> Transport:
    loop = asyncio.get_running_loop()
    proto = _LinkProtocol()
    timeout = float(spec.options.get("timeout", DEFAULT_CONNECT_TIMEOUT_S))
    try:
        async with asyncio.timeout(timeout):
            tr, _ = await loop.create_connection(lambda: proto, spec.host, spec.port)
    except TimeoutError as exc:
        raise ArcosConnectionError(f"TCP connect to {spec.host}:{spec.port} timed out after {timeout:g} s") from exc
    except OSError as exc:
        raise ArcosConnectionError(f"cannot connect to {spec.host}:{spec.port}: {exc}") from exc
    sock = tr.get_extra_info("socket")
    if sock is not None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return TcpTransport(spec, on_bytes, on_lost, tr, proto)


async def _open_fake(spec: PortSpec, on_bytes: OnBytes, on_lost: OnLost) -> Transport:
    from .fake_robot import open_in_process

    return await open_in_process(spec, on_bytes, on_lost)


_BACKENDS = {"serial": _open_serial, "tcp": _open_tcp, "fake": _open_fake}


async def open_transport(url: str, *, on_bytes: OnBytes, on_lost: OnLost) -> Transport:
    """Open the link named by ``url``. Bad URLs raise ``ValueError``; I/O failures `ArcosConnectionError`."""
    spec = parse_port_url(url)
    if spec.kind == "proxy":
        from .proxy import open_proxy

        return await open_proxy(url, on_bytes=on_bytes, on_lost=on_lost)
    return await _BACKENDS[spec.kind](spec, on_bytes, on_lost)
