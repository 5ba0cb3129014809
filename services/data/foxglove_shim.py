"""Accept both names of the Foxglove WebSocket subprotocol in front of the foxglove-sdk server.

Why: the protocol was renamed. foxglove-sdk's server (0.30) completes a WebSocket handshake only
for `foxglove.sdk.v1` and answers a bare HTTP 400 otherwise; clients built before the rename
(`@foxglove/ws-protocol`'s `FoxgloveClient` by default, older Lichtblick, roslibjs-foxglove) offer
`foxglove.websocket.v1`. The messages are the same under both names, and the SDK has no option
for a second name, so this small TCP relay rewrites the one handshake header each way and then
copies bytes untouched:

    client --(offers foxglove.websocket.v1)--> shim --(foxglove.sdk.v1)--> SDK on 127.0.0.1:<any>
    client <--(foxglove.websocket.v1 chosen)-- shim <--(foxglove.sdk.v1 chosen)-- SDK

`Sec-WebSocket-Accept` depends only on the client's key, so the rewritten handshake stays valid.
A WebSocket upgrade offering neither name gets a 400 that says which names are accepted.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from typing import Protocol

log = logging.getLogger("p3dx_rt.view")

SDK_NAME = "foxglove.sdk.v1"
CLASSIC_NAME = "foxglove.websocket.v1"
SUBPROTOCOLS = (SDK_NAME, CLASSIC_NAME)
_HEAD_MAX = 16 * 1024  # an HTTP upgrade request is a few hundred bytes
_HEAD_TIMEOUT_S = 10.0
_CHUNK = 64 * 1024
_PROTO = b"sec-websocket-protocol"


class Upstream(Protocol):
    """What the shim needs of the SDK's server: its loopback port, and stopping it."""

    @property
    def port(self) -> int: ...

    def stop(self) -> None: ...


def _split_head(head: bytes) -> tuple[bytes, list[tuple[bytes, bytes]]]:
    lines = head.split(b"\r\n")
    headers = []
    for line in lines[1:]:
        if not line:
            continue
        name, _, value = line.partition(b":")
        headers.append((name.strip(), value.strip()))
    return lines[0], headers


def _join_head(first: bytes, headers: list[tuple[bytes, bytes]]) -> bytes:
    return b"\r\n".join([first, *(n + b": " + v for n, v in headers)]) + b"\r\n\r\n"


def offered(headers: list[tuple[bytes, bytes]]) -> list[str]:
    """Subprotocol names a request offers (the header may repeat; each is comma-separated)."""
    names: list[str] = []
    for n, v in headers:
        if n.lower() == _PROTO:
            names += [p.strip() for p in v.decode("latin-1").split(",") if p.strip()]
    return names


def rewrite_request(head: bytes) -> tuple[bytes, str | None, bool]:
    """(the head to send upstream, the name to give back to the client or None, refuse?)."""
    first, headers = _split_head(head)
    upgrade = any(n.lower() == b"upgrade" and v.lower() == b"websocket" for n, v in headers)
    names = offered(headers)
    if not upgrade:
        return head, None, False
    if SDK_NAME in names:
        return head, None, False
    if CLASSIC_NAME in names:
        kept = [(n, v) for n, v in headers if n.lower() != _PROTO]
        return _join_head(first, [*kept, (b"Sec-WebSocket-Protocol", SDK_NAME.encode())]), CLASSIC_NAME, False
    return head, None, True


def rewrite_response(head: bytes, name: str) -> bytes:
    first, headers = _split_head(head)
    out = [(n, name.encode() if n.lower() == _PROTO else v) for n, v in headers]
    return _join_head(first, out)


def refusal(names: list[str]) -> bytes:
    body = (
        f"This Foxglove WebSocket server speaks subprotocol {SDK_NAME} or {CLASSIC_NAME}; "
        f"the client offered {', '.join(names) or 'none'}.\n"
    ).encode()
    return (
        b"HTTP/1.1 400 Bad Request\r\nContent-Type: text/plain; charset=utf-8\r\n"
        + f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n".encode()
        + body
    )


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    try:
        while data := await reader.read(_CHUNK):
            writer.write(data)
            await writer.drain()
    except (ConnectionError, OSError):
        pass
    finally:
        with contextlib.suppress(Exception):
            writer.close()


class SubprotocolShim:
    """Listens on (host, port) and relays every connection to the SDK server on 127.0.0.1:`upstream_port`.

    Runs its own asyncio loop on a daemon thread (the view is threads, not asyncio). `.port` is the
    port it listens on; `.stop()` also stops the SDK server given as `upstream`.
    """

    def __init__(self, upstream: Upstream, host: str, port: int) -> None:
        self.upstream = upstream
        self.upstream_port = int(upstream.port)
        self.host = host
        self.loop = asyncio.new_event_loop()
        self._server: asyncio.Server | None = None
        self.port = 0
        self.renamed = 0  # handshakes answered under the classic name
        self.refused = 0
        self._tasks: set[asyncio.Task[None]] = set()
        ready = threading.Event()
        failure: list[BaseException] = []
        self._thread = threading.Thread(
            target=self._run, args=(host, port, ready, failure), name="p3dx-view-shim", daemon=True
        )
        self._thread.start()
        ready.wait(10)
        if failure:
            self._thread.join(2)
            raise failure[0]

    def _run(self, host: str, port: int, ready: threading.Event, failure: list[BaseException]) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            self._server = self.loop.run_until_complete(asyncio.start_server(self._handle, host, port, limit=_HEAD_MAX))
            self.port = int(self._server.sockets[0].getsockname()[1])
        except BaseException as exc:  # noqa: BLE001 - handed to the caller (a busy port, a bad host)
            failure.append(exc)
            ready.set()
            self.loop.close()
            return
        ready.set()
        try:
            self.loop.run_forever()
        finally:
            self.loop.close()

    async def _handle(self, creader: asyncio.StreamReader, cwriter: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._tasks.add(task)
        try:
            await self._relay(creader, cwriter)
        except (ConnectionError, OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, TimeoutError):
            pass
        except asyncio.CancelledError:
            # only `stop()` cancels a relay; ending normally keeps asyncio's connection callback
            # (which asks a cancelled task for its exception) from logging a traceback per client
            pass
        finally:
            with contextlib.suppress(Exception):
                cwriter.close()
            if task is not None:
                self._tasks.discard(task)

    async def _relay(self, creader: asyncio.StreamReader, cwriter: asyncio.StreamWriter) -> None:
        head = await asyncio.wait_for(_read_head(creader), _HEAD_TIMEOUT_S)
        up_head, alias, refuse = rewrite_request(head)
        if refuse:
            self.refused += 1
            cwriter.write(refusal(offered(_split_head(head)[1])))
            await cwriter.drain()
            return
        ureader, uwriter = await asyncio.open_connection("127.0.0.1", self.upstream_port, limit=_HEAD_MAX)
        try:
            uwriter.write(up_head)
            await uwriter.drain()
            resp = await asyncio.wait_for(_read_head(ureader), _HEAD_TIMEOUT_S)
            if alias is not None and resp.split(b"\r\n", 1)[0].split(b" ")[1:2] == [b"101"]:
                resp = rewrite_response(resp, alias)
                self.renamed += 1
            cwriter.write(resp)
            await cwriter.drain()
            await asyncio.gather(_pipe(creader, uwriter), _pipe(ureader, cwriter))
        finally:
            with contextlib.suppress(Exception):
                uwriter.close()

    def stop(self) -> None:
        def shut() -> None:
            if self._server is not None:
                self._server.close()
            for t in list(self._tasks):
                t.cancel()
            self.loop.call_later(0.05, self.loop.stop)

        if self._thread.is_alive():
            self.loop.call_soon_threadsafe(shut)
            self._thread.join(5)
        self.upstream.stop()


async def _read_head(reader: asyncio.StreamReader) -> bytes:
    head = await reader.readuntil(b"\r\n\r\n")
    if len(head) > _HEAD_MAX:
        raise ConnectionError("handshake head too large")
    return head
