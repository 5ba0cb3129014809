"""The byte-level children of the latency benches: a timestamping relay and the floor responder.

    fake robot (process) <-> relay (process: forwards bytes, stamps SIPs out, VELs in) <-> driver

The relay does nothing but forward and timestamp, so its stamps are taken right at the driver's
link: SIP bytes toward the driver (stamped after the write), VEL bytes from it (before the write).
A header split across two reads is still stamped once. The floor is the least a driver can do: a
blocking-I/O Python program that does the ARCOS handshake and answers SIPs with VEL + RVEL.
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import sys
import time
import tty
from typing import Any

from bench.procs import set_fifo

__all__ = ["SIP_TYPES", "VEL_HDR", "open_link", "relay_main", "floor_main"]

SIP_TYPES = (0x32, 0x33)
VEL_HDR = b"\xfa\xfb\x06\x0b"  # VEL with an int argument


def open_link(where: str) -> int:
    """A blocking fd to ``tcp:host:port`` (TCP_NODELAY) or to a tty path (raw)."""
    if where.startswith("tcp:"):
        host, port = where[4:].rsplit(":", 1)
        s = socket.create_connection((host, int(port)))
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return os.dup(s.detach())
    fd = os.open(where, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    return fd


def _stamp_sips(buf: bytes, now: float, out: list[float]) -> bytes:
    """Stamp each complete SIP header in `buf`; the tail to prepend to the next read."""
    i = buf.find(b"\xfa\xfb")
    while 0 <= i and i + 3 < len(buf):
        if buf[i + 3] in SIP_TYPES:
            out.append(now)
        i = buf.find(b"\xfa\xfb", i + 2)
    return buf[-3:]


def _stamp_vels(buf: bytes, now: float, out: list[float]) -> bytes:
    """Stamp each VEL header in `buf`; the tail (shorter than a header) to prepend to the next read."""
    i = buf.find(VEL_HDR)
    while i >= 0:
        out.append(now)
        i = buf.find(VEL_HDR, i + len(VEL_HDR))
    return buf[-(len(VEL_HDR) - 1) :]


def relay_main(robot: str, front: str, rt: bool = False) -> int:
    """Forward bytes between `robot` (see `open_link`) and the driver's side, a new pty (`front`
    "pty") or a TCP listener (otherwise). Prints the driver's address first (a pty path or
    tcp:host:port), the stamps as JSON at SIGTERM. `rt`: SCHED_FIFO above the driver's."""
    if rt:
        set_fifo(30)  # the measuring instrument outranks what it measures
    rfd = open_link(robot)
    lsock = None
    if front == "pty":
        dfd, slave = os.openpty()
        tty.setraw(dfd)
        tty.setraw(slave)
        print(os.ttyname(slave), flush=True)
    else:
        lsock = socket.socket()
        lsock.bind(("127.0.0.1", 0))
        lsock.listen(1)
        print(f"tcp:127.0.0.1:{lsock.getsockname()[1]}", flush=True)
        conn, _ = lsock.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        dfd = os.dup(conn.detach())
    sips: list[float] = []
    vels: list[float] = []
    stop = False

    def on_term(*_: Any) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    sip_tail = vel_tail = b""
    while not stop:
        try:
            r, _, _ = select.select([rfd, dfd], [], [], 0.2)
        except InterruptedError:
            continue
        for fd in r:
            try:
                data = os.read(fd, 4096)
            except OSError:
                data = b""
            if not data:
                if fd == dfd and lsock is not None:
                    stop = True  # the driver hung up
                continue
            if fd == rfd:
                try:
                    os.write(dfd, data)
                except OSError:
                    continue
                sip_tail = _stamp_sips(sip_tail + data, time.monotonic(), sips)
            else:
                now = time.monotonic()
                os.write(rfd, data)
                vel_tail = _stamp_vels(vel_tail + data, now, vels)
    print("RELAY " + json.dumps({"sips": sips, "vels": vels}), flush=True)
    return 0


def _frames(buf: bytearray) -> list[int]:
    """Pop complete ARCOS frames off `buf`; return their packet types."""
    types: list[int] = []
    while True:
        i = buf.find(b"\xfa\xfb")
        if i < 0:
            del buf[:-1]
            return types
        if i:
            del buf[:i]
        if len(buf) < 3:
            return types
        n = buf[2]
        if len(buf) < 3 + n:
            return types
        if n >= 1:
            types.append(buf[3])
        del buf[: 3 + n]


def floor_main(addr: str, every: int, duration: float) -> int:
    """The floor: blocking reads, handshake, one VEL + RVEL write per `every`-th SIP."""
    from p3dx_rt.arcos import commands as C

    fd = open_link(addr)
    buf = bytearray()

    def expect(want: int, timeout: float = 2.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            r, _, _ = select.select([fd], [], [], 0.1)
            if r:
                buf.extend(os.read(fd, 4096))
                if want in _frames(buf):
                    return True
        return False

    for n in range(3):
        os.write(fd, C.sync(n))
        if not expect(n):
            print(f"floor: no SYNC{n} reply", file=sys.stderr)
            return 1
    os.write(fd, C.open_())
    os.write(fd, C.enable(1))
    print("RUNNING", flush=True)
    end = time.monotonic() + duration
    k = 0
    cmd = C.vel(300) + C.rvel(17)
    # HOTPATH_STAMPS: its own read / write stamps, as the service's (bench_hotpath.segments)
    stamps: dict[str, list[float]] | None = {"rx": [], "w0": [], "w1": []} if os.environ.get("HOTPATH_STAMPS") else None
    mono = time.monotonic
    while mono() < end:
        data = os.read(fd, 4096)
        if not data:
            break
        if stamps is not None:
            stamps["rx"].append(mono())
        buf.extend(data)
        for t in _frames(buf):
            if t in SIP_TYPES:
                if k % every == 0:
                    if stamps is not None:
                        stamps["w0"].append(mono())
                    os.write(fd, cmd)
                    if stamps is not None:
                        stamps["w1"].append(mono())
                k += 1
    os.write(fd, C.vel(0) + C.rvel(0))
    os.write(fd, C.close())
    if stamps is not None:
        print("STAMPS " + json.dumps(stamps), flush=True)
    return 0
