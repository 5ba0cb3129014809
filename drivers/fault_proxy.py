"""Fault injection between the service and a robot: drop, delay, corrupt, duplicate, split, reorder, cut.

Why: the safety rules of the service (stale state, link loss, reconnect, "stay stopped until
re-armed", "a corrupt SIP never causes a wrong command") can only be trusted once they have been
seen to hold on a link that misbehaves on purpose. Everything here is deterministic for a given
seed and input sequence, so a failing run can be replayed.

Layers:

- `FaultSpec` says what to do to one direction of a link; `FaultInjector` is its sans-I/O core:
  ``process(data, now) -> [(due_time, piece), ...]`` plus counters.
- `FaultLink` owns the two injectors (``up`` = host -> robot, ``down`` = robot -> host), the cut
  state and a log of what it did. ``await link.open_transport(url, on_bytes=..., on_lost=...)``
  has the signature of `p3dx_rt.drivers.transports.open_transport`, so it plugs into
  ``ArcosClient(url, transport_factory=link.open_transport)`` as an in-process wrapper around any
  real transport (serial, TCP, fake://).
- `TcpFaultProxy` and `PtyFaultProxy` put a `FaultLink` between a listening TCP socket or a pty
  (what the service opens) and an upstream port URL (what the robot is); ``python -m
  p3dx_rt.drivers.fault_proxy`` runs one as a process controlled by stdin lines or signals
  (SIGUSR1 = cut, SIGUSR2 = restore).

Relation to `p3dx_rt.drivers.proxy` (the drivers' ``proxy+<url>`` transport, written at the same
time): that one is the URL-level wrapper a port string can name; this module is the reliability
harness's link. What it adds: a sans-I/O injector (time passed in), per-packet corruption, a
one-shot tamper hook (crafted corruption such as a checksum-valid SIP), capture of the raw and the
delivered robot -> host bytes, refusing new connections while a ``close`` cut lasts, and the TCP /
pty fronts with a process mode. The fronts open their upstream with `open_transport`, so an
upstream may itself be a ``proxy+...`` URL. The fault bench runs link-cut rows through both.

Ordering: like a real byte stream, delay and jitter never reorder bytes (a piece is never due
before the one queued ahead of it); only ``reorder`` does. With no delay configured, a write goes
through synchronously, so the e-stop path stays synchronous through the proxy.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import errno
import math
import os
import random
import signal
import sys
import time
import tty
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from typing import Any

from .errors import ArcosConnectionError
from .transports import OnBytes, OnLost, PortSpec, Transport, open_transport

__all__ = ["FaultSpec", "FaultInjector", "InjectorStats", "FaultLink", "FaultyTransport", "TcpFaultProxy",
           "PtyFaultProxy", "CUT_MODES", "main"]

#: ``silent``: bytes vanish both ways, the port stays open (a serial cable pulled out);
#: ``close``: open connections are closed and new ones refused (a TCP reset / unplugged adapter).
CUT_MODES = ("silent", "close")


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """Faults for one direction. Rates are probabilities in [0, 1]; times in seconds.

    ``drop``: a written chunk (one SIP on the in-process link, one TCP segment) vanishes.
    ``corrupt``: each byte is replaced by a different random byte with this probability.
    ``corrupt_chunk``: a chunk gets exactly one byte changed with this probability.
    ``duplicate``: a chunk is delivered twice. ``split``: chunks are cut into random pieces of
    1..split bytes (0 = off). ``reorder``: a chunk is held back and delivered after the next one.
    ``delay`` + uniform(0, ``jitter``): when a piece is delivered (order preserved).
    """

    drop: float = 0.0
    corrupt: float = 0.0
    corrupt_chunk: float = 0.0
    duplicate: float = 0.0
    split: int = 0
    reorder: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0

    def __post_init__(self) -> None:
        for name in ("drop", "corrupt", "corrupt_chunk", "duplicate", "reorder"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"fault {name} must be a probability in [0, 1], got {v!r}")
        for name in ("delay", "jitter"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 60.0):
                raise ValueError(f"fault {name} must be 0..60 s, got {v!r}")
        if not (isinstance(self.split, int) and 0 <= self.split <= 65536):
            raise ValueError(f"fault split must be an integer 0..65536, got {self.split!r}")

    @property
    def active(self) -> bool:
        return any(getattr(self, f.name) for f in fields(self))

    @property
    def timed(self) -> bool:
        return self.delay > 0 or self.jitter > 0

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        """``"corrupt=0.01,delay=0.05,split=3"`` -> FaultSpec; ValueError names the bad item."""
        kwargs: dict[str, Any] = {}
        names = {f.name: f for f in fields(cls)}
        for item in filter(None, (p.strip() for p in text.split(","))):
            key, sep, value = item.partition("=")
            key = key.strip()
            if not sep or key not in names:
                raise ValueError(f"fault spec item {item!r}: expected name=value with name one of "
                                 f"{', '.join(names)}")
            try:
                kwargs[key] = int(value) if key == "split" else float(value)
            except ValueError:
                raise ValueError(f"fault spec item {item!r}: {value!r} is not a number") from None
        return cls(**kwargs)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(slots=True)
class InjectorStats:
    chunks_in: int = 0
    bytes_in: int = 0
    chunks_out: int = 0
    bytes_out: int = 0
    dropped_chunks: int = 0
    dropped_bytes: int = 0
    corrupted_bytes: int = 0
    corrupted_chunks: int = 0
    duplicated_chunks: int = 0
    reordered_chunks: int = 0
    split_pieces: int = 0
    cut_bytes: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class FaultInjector:
    """Sans-I/O faults for one direction; the same seed and inputs give the same outputs."""

    def __init__(self, spec: FaultSpec | None = None, *, seed: int | None = 0) -> None:
        self.spec = spec or FaultSpec()
        self.rng = random.Random(seed)
        self.stats = InjectorStats()
        self._held: bytes | None = None       # a chunk held back by `reorder`
        self._last_due = -math.inf

    def set_spec(self, spec: FaultSpec) -> None:
        self.spec = spec

    def _mutate(self, data: bytes) -> bytes:
        spec, rng, st = self.spec, self.rng, self.stats
        buf: bytearray | None = None
        if spec.corrupt > 0:
            for i in range(len(data)):
                if rng.random() < spec.corrupt:
                    if buf is None:
                        buf = bytearray(data)
                    buf[i] ^= rng.randrange(1, 256)
                    st.corrupted_bytes += 1
        if spec.corrupt_chunk > 0 and data and rng.random() < spec.corrupt_chunk:
            if buf is None:
                buf = bytearray(data)
            buf[rng.randrange(len(buf))] ^= rng.randrange(1, 256)
            st.corrupted_bytes += 1
            st.corrupted_chunks += 1
        elif buf is not None:
            st.corrupted_chunks += 1
        return data if buf is None else bytes(buf)

    def _due(self, now: float) -> float:
        spec = self.spec
        due = now + spec.delay + (self.rng.uniform(0.0, spec.jitter) if spec.jitter > 0 else 0.0)
        due = max(due, self._last_due)         # a byte stream: never overtake what is queued
        self._last_due = due
        return due

    def process(self, data: bytes, now: float) -> list[tuple[float, bytes]]:
        """Apply the faults to one written chunk; returns (due time, bytes) pieces in delivery order."""
        spec, rng, st = self.spec, self.rng, self.stats
        data = bytes(data)
        if not data:
            return []
        st.chunks_in += 1
        st.bytes_in += len(data)
        if spec.drop > 0 and rng.random() < spec.drop:
            st.dropped_chunks += 1
            st.dropped_bytes += len(data)
            return []
        chunks = [self._mutate(data)]
        if spec.duplicate > 0 and rng.random() < spec.duplicate:
            st.duplicated_chunks += 1
            chunks.append(chunks[0])
        if spec.reorder > 0:
            if self._held is not None:
                chunks.append(self._held)
                self._held = None
            elif rng.random() < spec.reorder:
                st.reordered_chunks += 1
                self._held = chunks.pop(0)
        out: list[tuple[float, bytes]] = []
        for chunk in chunks:
            pieces = [chunk]
            if spec.split > 0 and len(chunk) > 1:
                pieces = []
                i = 0
                while i < len(chunk):
                    n = rng.randint(1, spec.split)
                    pieces.append(chunk[i:i + n])
                    i += n
                st.split_pieces += len(pieces)
            for piece in pieces:
                out.append((self._due(now), piece))
                st.chunks_out += 1
                st.bytes_out += len(piece)
        return out

    def release_held(self, now: float) -> list[tuple[float, bytes]]:
        """Deliver a chunk still held back by ``reorder`` (nothing followed it)."""
        if self._held is None:
            return []
        held, self._held = self._held, None
        self.stats.chunks_out += 1
        self.stats.bytes_out += len(held)
        return [(self._due(now), held)]


class _Pipe:
    """Delivers the due pieces of one direction in order, now or later on the loop."""

    def __init__(self, sink: Callable[[bytes], None], clock: Callable[[], float]) -> None:
        self.sink = sink
        self.clock = clock
        self.queue: collections.deque[tuple[float, bytes]] = collections.deque()
        self._timer: asyncio.TimerHandle | None = None
        self.closed = False

    def push(self, pieces: list[tuple[float, bytes]]) -> None:
        if self.closed:
            return
        now = self.clock()
        for due, piece in pieces:
            if not self.queue and due <= now:
                self.sink(piece)                 # synchronous: nothing queued ahead of it
            else:
                self.queue.append((due, piece))
        self._arm()

    def _arm(self) -> None:
        if self._timer is not None or not self.queue or self.closed:
            return
        delay = max(0.0, self.queue[0][0] - self.clock())
        self._timer = asyncio.get_running_loop().call_later(delay, self._pump)

    def _pump(self) -> None:
        self._timer = None
        now = self.clock()
        while self.queue and self.queue[0][0] <= now + 1e-4 and not self.closed:
            _, piece = self.queue.popleft()
            try:
                self.sink(piece)
            except Exception:  # noqa: BLE001 - a closed sink: the bytes are lost, as on a wire
                self.queue.clear()
        self._arm()

    def close(self) -> None:
        self.closed = True
        self.queue.clear()
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None


@dataclass(slots=True)
class LinkEvent:
    t: float
    what: str


class FaultLink:
    """Both directions of one logical link, its cut switch and its log. See the module docstring."""

    def __init__(self, up: FaultSpec | None = None, down: FaultSpec | None = None, *, seed: int = 0,
                 clock: Callable[[], float] = time.monotonic, capture: bool = False) -> None:
        self.clock = clock
        self.seed = seed
        self.up = FaultInjector(up, seed=seed * 2 + 1)
        self.down = FaultInjector(down, seed=seed * 2 + 2)
        self.cut_mode: str | None = None
        self.events: list[LinkEvent] = []
        self.transports: list[FaultyTransport] = []
        self.opens = 0
        self.refused = 0
        #: raw robot -> host bytes as the robot sent them (before faults), when ``capture`` is set
        self.captured_down: bytearray | None = bytearray() if capture else None
        #: bytes handed to the host after the faults (what its parser sees), when ``capture`` is set
        self.delivered_down: bytearray | None = bytearray() if capture else None
        self._tamper: Callable[[bytes], bytes | None] | None = None

    def tamper_down(self, fn: Callable[[bytes], bytes | None]) -> None:
        """One-shot: ``fn(chunk)`` may rewrite the next robot -> host chunk (return None to pass it
        unchanged and stay armed). For crafted corruption, e.g. a SIP that still passes the checksum."""
        self._tamper = fn

    def _apply_tamper(self, data: bytes) -> bytes:
        fn = self._tamper
        if fn is None:
            return data
        out = fn(data)
        if out is None:
            return data
        self._tamper = None
        self.log("tampered")
        return out

    @property
    def is_cut(self) -> bool:
        return self.cut_mode is not None

    def log(self, what: str) -> None:
        self.events.append(LinkEvent(self.clock(), what))

    def set_faults(self, up: FaultSpec | None = None, down: FaultSpec | None = None) -> None:
        if up is not None:
            self.up.set_spec(up)
        if down is not None:
            self.down.set_spec(down)
        self.log(f"faults up={self.up.spec.as_dict()} down={self.down.spec.as_dict()}")

    def cut(self, mode: str = "silent") -> None:
        """Cut the link: ``silent`` drops every byte, ``close`` also closes the open connections."""
        if mode not in CUT_MODES:
            raise ValueError(f"cut mode must be one of {CUT_MODES}, got {mode!r}")
        self.cut_mode = mode
        self.log(f"cut:{mode}")
        if mode == "close":
            for tr in list(self.transports):
                tr.sever(ConnectionResetError(errno.ECONNRESET, "link cut by the fault proxy"))

    def restore(self) -> None:
        if self.cut_mode is not None:
            self.cut_mode = None
            self.log("restore")

    def stats(self) -> dict[str, Any]:
        return {"up": self.up.stats.as_dict(), "down": self.down.stats.as_dict(), "cut": self.cut_mode,
                "opens": self.opens, "refused": self.refused}

    async def open_transport(self, url: str, *, on_bytes: OnBytes, on_lost: OnLost) -> Transport:
        """Open ``url`` through this link (same signature as `transports.open_transport`)."""
        if self.cut_mode == "close":
            self.refused += 1
            raise ArcosConnectionError(f"{url}: connection refused (link cut by the fault proxy)")
        tr = FaultyTransport(self, url, on_bytes, on_lost)
        inner = await open_transport(url, on_bytes=tr._from_robot, on_lost=tr._inner_lost)
        tr._attach(inner)
        self.opens += 1
        self.transports.append(tr)
        self.log(f"open:{url}")
        return tr


class FaultyTransport(Transport):
    """A `Transport` whose bytes pass a `FaultLink` on their way to and from an inner transport."""

    kind = "fault"

    def __init__(self, link: FaultLink, url: str, on_bytes: OnBytes, on_lost: OnLost) -> None:
        super().__init__(PortSpec("fault", url), on_bytes, on_lost)
        self.link = link
        self.inner: Transport | None = None
        self._to_robot = _Pipe(self._send_inner, link.clock)
        self._to_host = _Pipe(self._deliver_host, link.clock)

    def _attach(self, inner: Transport) -> None:
        self.inner = inner
        self.kind = f"fault+{inner.kind}"

    @property
    def baud(self) -> int | None:
        return self.inner.baud if self.inner is not None else None

    def set_baud(self, baud: int) -> None:
        if self.inner is None:
            raise ArcosConnectionError(f"{self.url}: not open")
        self.inner.set_baud(baud)

    # host -> robot
    def _write(self, data: bytes) -> None:
        link = self.link
        if link.is_cut:
            link.up.stats.cut_bytes += len(data)
            return
        self._to_robot.push(link.up.process(data, link.clock()))

    def _send_inner(self, piece: bytes) -> None:
        inner = self.inner
        if inner is None or inner.closed or self.link.is_cut:
            return
        inner.write(piece)

    # robot -> host
    def _from_robot(self, data: bytes) -> None:
        link = self.link
        if link.captured_down is not None:
            link.captured_down += data
        if link.is_cut:
            link.down.stats.cut_bytes += len(data)
            return
        self._to_host.push(link.down.process(link._apply_tamper(data), link.clock()))

    def _deliver_host(self, piece: bytes) -> None:
        if self.link.is_cut:
            return
        if self.link.delivered_down is not None:
            self.link.delivered_down += piece
        self._deliver(piece)

    def _inner_lost(self, exc: Exception | None) -> None:
        self._drop()
        self._lost(exc)

    def _drop(self) -> None:
        self._to_robot.close()
        self._to_host.close()
        with contextlib.suppress(ValueError):
            self.link.transports.remove(self)

    def sever(self, exc: Exception) -> None:
        """The proxy cut this connection: close the inner side and report the loss to the host."""
        self._drop()
        if self.inner is not None:
            self.inner.close()
        self._lost(exc)

    def _close(self) -> None:
        self._drop()
        if self.inner is not None:
            self.inner.close()
        # like the real transports: on_lost(None) once the link is down
        asyncio.get_running_loop().call_soon(self._lost, None)


# ---------------------------------------------------------------------------------------------
# proxies with an OS-level front end


class _TcpFront(asyncio.Protocol):
    def __init__(self, proxy: TcpFaultProxy) -> None:
        self.proxy = proxy
        self.transport: asyncio.Transport | None = None
        self.upstream: Transport | None = None
        self.pending: list[bytes] = []

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self.proxy.sessions.append(self)
        if self.proxy.link.cut_mode == "close":
            self.proxy.link.refused += 1
            transport.close()
            return
        asyncio.get_running_loop().create_task(self._connect())

    async def _connect(self) -> None:
        try:
            self.upstream = await self.proxy.link.open_transport(
                self.proxy.upstream, on_bytes=self._to_client, on_lost=self._upstream_lost)
        except (ArcosConnectionError, OSError, ValueError):
            if self.transport is not None:
                self.transport.close()
            return
        for data in self.pending:
            self.data_received(data)
        self.pending.clear()

    def _to_client(self, data: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(data)

    def _upstream_lost(self, exc: Exception | None) -> None:
        if self.transport is not None:
            self.transport.close()

    def data_received(self, data: bytes) -> None:
        up = self.upstream
        if up is None:
            self.pending.append(data)
            return
        if not up.closed:
            with contextlib.suppress(ArcosConnectionError):
                up.write(data)

    def connection_lost(self, exc: Exception | None) -> None:
        with contextlib.suppress(ValueError):
            self.proxy.sessions.remove(self)
        if self.upstream is not None:
            self.upstream.close()


class TcpFaultProxy:
    """Listen on TCP; each accepted connection is forwarded to ``upstream`` through ``link``."""

    def __init__(self, upstream: str, link: FaultLink | None = None) -> None:
        self.upstream = upstream
        self.link = link or FaultLink()
        self.sessions: list[_TcpFront] = []
        self.server: asyncio.base_events.Server | None = None
        self.address: tuple[str, int] | None = None

    async def start(self, host: str = "127.0.0.1", port: int = 0) -> str:
        """Start listening; returns the ``tcp://host:port`` URL the service should open."""
        loop = asyncio.get_running_loop()
        self.server = await loop.create_server(lambda: _TcpFront(self), host, port)
        h, p = self.server.sockets[0].getsockname()[:2]
        self.address = (h, p)
        return f"tcp://{h}:{p}"

    def cut(self, mode: str = "close") -> None:
        self.link.cut(mode)
        if mode == "close":
            for s in list(self.sessions):
                if s.transport is not None:
                    s.transport.close()

    def restore(self) -> None:
        self.link.restore()

    async def aclose(self) -> None:
        if self.server is not None:
            self.server.close()
            for s in list(self.sessions):
                if s.transport is not None:
                    s.transport.close()
            await self.server.wait_closed()
            self.server = None


class PtyFaultProxy:
    """A pty whose slave the service opens as its serial port, forwarded to ``upstream``.

    A serial line has no connection to close, so every cut is silent here; the upstream is
    (re)opened when the proxy starts and whenever it was lost and the link is whole.
    """

    def __init__(self, upstream: str, link: FaultLink | None = None) -> None:
        self.upstream = upstream
        self.link = link or FaultLink()
        self.master = -1
        self.slave = -1
        self.path = ""
        self.up: Transport | None = None
        self._reopen: asyncio.Task[None] | None = None
        self.dropped_out = 0

    async def start(self) -> str:
        self.master, self.slave = os.openpty()
        for fd in (self.master, self.slave):
            tty.setraw(fd)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        asyncio.get_running_loop().add_reader(self.master, self._readable)
        await self._open_upstream()
        return f"serial://{self.path}"

    async def _open_upstream(self) -> None:
        self.up = await self.link.open_transport(self.upstream, on_bytes=self._to_host, on_lost=self._lost)

    def _lost(self, exc: Exception | None) -> None:
        self.up = None
        if self.master >= 0 and (self._reopen is None or self._reopen.done()):
            self._reopen = asyncio.get_running_loop().create_task(self._reopen_later())

    async def _reopen_later(self) -> None:
        while self.master >= 0 and self.up is None:
            await asyncio.sleep(0.1)
            if self.link.cut_mode == "close":
                continue
            with contextlib.suppress(ArcosConnectionError, OSError):
                await self._open_upstream()

    def _readable(self) -> None:
        try:
            data = os.read(self.master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            if exc.errno == errno.EIO:
                return
            raise
        if data and self.up is not None and not self.up.closed:
            with contextlib.suppress(ArcosConnectionError):
                self.up.write(data)

    def _to_host(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except OSError:
            self.dropped_out += len(data)

    def cut(self, mode: str = "silent") -> None:
        self.link.cut("silent")

    def restore(self) -> None:
        self.link.restore()

    async def aclose(self) -> None:
        if self._reopen is not None:
            self._reopen.cancel()
        if self.up is not None:
            self.up.close()
        if self.master >= 0:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self.master)
            for fd in (self.master, self.slave):
                with contextlib.suppress(OSError):
                    os.close(fd)
            self.master = self.slave = -1


# ---------------------------------------------------------------------------------------------
# process mode


def _handle_command(line: str, proxy: TcpFaultProxy | PtyFaultProxy) -> str:
    """One control line: ``cut [silent|close]``, ``restore``, ``up SPEC``, ``down SPEC``, ``stats``."""
    parts = line.strip().split(None, 1)
    if not parts:
        return ""
    verb, arg = parts[0].lower(), (parts[1] if len(parts) > 1 else "")
    try:
        if verb == "cut":
            proxy.cut(arg.strip() or ("close" if isinstance(proxy, TcpFaultProxy) else "silent"))
        elif verb == "restore":
            proxy.restore()
        elif verb in ("up", "down"):
            spec = FaultSpec.parse(arg)
            proxy.link.set_faults(**{verb: spec})
        elif verb == "stats":
            return f"STATS {proxy.link.stats()}"
        else:
            return f"ERROR unknown command {verb!r} (cut, restore, up SPEC, down SPEC, stats)"
    except ValueError as exc:
        return f"ERROR {exc}"
    return f"OK {verb}"


async def _serve(args: argparse.Namespace) -> int:
    link = FaultLink(FaultSpec.parse(args.up), FaultSpec.parse(args.down), seed=args.seed)
    proxy: TcpFaultProxy | PtyFaultProxy
    if args.pty:
        proxy = PtyFaultProxy(args.upstream, link)
        where = await proxy.start()
    else:
        host, _, port = args.listen.rpartition(":")
        proxy = TcpFaultProxy(args.upstream, link)
        where = await proxy.start(host or "127.0.0.1", int(port or 0))
    print(f"LISTEN {where}", flush=True)
    loop = asyncio.get_running_loop()
    done = asyncio.Event()
    loop.add_signal_handler(signal.SIGTERM, done.set)
    loop.add_signal_handler(signal.SIGINT, done.set)
    loop.add_signal_handler(signal.SIGUSR1, lambda: proxy.cut("close" if not args.pty else "silent"))
    loop.add_signal_handler(signal.SIGUSR2, proxy.restore)

    def _stdin() -> None:
        line = sys.stdin.readline()
        if not line:
            loop.remove_reader(sys.stdin.fileno())
            return
        reply = _handle_command(line, proxy)
        if reply:
            print(reply, flush=True)

    with contextlib.suppress(Exception):
        loop.add_reader(sys.stdin.fileno(), _stdin)
    await done.wait()
    await proxy.aclose()
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m p3dx_rt.drivers.fault_proxy",
                                 description="Fault-injecting proxy between an ARCOS client and a robot port.")
    ap.add_argument("--upstream", required=True, help="robot port URL (tcp://..., serial://..., fake://)")
    front = ap.add_mutually_exclusive_group()
    front.add_argument("--listen", default="127.0.0.1:0", help="HOST:PORT to listen on (default 127.0.0.1:0)")
    front.add_argument("--pty", action="store_true", help="offer a pty instead of a TCP port")
    ap.add_argument("--up", default="", help="host->robot faults, e.g. drop=0.1,delay=0.02")
    ap.add_argument("--down", default="", help="robot->host faults, e.g. corrupt=0.01,split=4")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    try:
        FaultSpec.parse(args.up)
        FaultSpec.parse(args.down)
    except ValueError as exc:
        ap.error(str(exc))
    return asyncio.run(_serve(args))


if __name__ == "__main__":
    raise SystemExit(main())
