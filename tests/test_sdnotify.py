"""sd_notify over a real AF_UNIX datagram socket (path and abstract namespace)."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from p3dx_rt.services.runtime.sdnotify import SdNotifier, watchdog_interval


class Receiver:
    def __init__(self, address: str | bytes) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.settimeout(1.0)

    def get(self) -> list[str]:
        return self.sock.recv(4096).decode().split("\n")

    def pending(self) -> list[list[str]]:
        out = []
        self.sock.setblocking(False)
        try:
            while True:
                out.append(self.sock.recv(4096).decode().split("\n"))
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(1.0)
        return out


@pytest.fixture
def path_receiver(tmp_path: Path):
    path = str(tmp_path / "notify.sock")
    r = Receiver(path)
    yield path, r
    r.sock.close()


def test_ready_status_watchdog_stopping_on_a_path_socket(path_receiver) -> None:
    path, rx = path_receiver
    now = [0.0]
    n = SdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"}, clock=lambda: now[0])
    assert n.enabled and n.watchdog_s == 1.0
    assert n.ready("IDLE")
    msg = rx.get()
    assert msg[0] == "READY=1" and f"MAINPID={os.getpid()}" in msg and "STATUS=IDLE" in msg
    assert not n.ready("IDLE")  # only once
    assert not n.status("IDLE")  # unchanged status is not resent
    assert n.status("RUNNING") and rx.get() == ["STATUS=RUNNING"]
    assert n.watchdog() and rx.get() == ["WATCHDOG=1"]
    now[0] = 0.3
    assert not n.watchdog()  # not due yet
    now[0] = 0.5
    assert n.watchdog() and rx.get() == ["WATCHDOG=1"]
    assert n.stopping("STOPPING") and rx.get() == ["STOPPING=1", "STATUS=STOPPING"]
    assert rx.pending() == []
    assert n.sent == 5 and n.errors == 0
    n.close()


def test_abstract_namespace_socket() -> None:
    name = f"p3dx-rt-test-{os.getpid()}"
    rx = Receiver(b"\0" + name.encode())
    try:
        n = SdNotifier({"NOTIFY_SOCKET": "@" + name})
        assert n.notify("STATUS=hello")
        assert rx.get() == ["STATUS=hello"]
    finally:
        rx.sock.close()


def test_disabled_without_socket_and_survives_a_dead_socket(tmp_path: Path) -> None:
    n = SdNotifier({})
    assert not n.enabled and not n.notify("READY=1") and not n.watchdog()
    n = SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock"), "WATCHDOG_USEC": "1000000"})
    assert n.enabled
    assert not n.notify("READY=1")  # nobody listening: counted, not raised
    assert n.errors == 1


@pytest.mark.parametrize(
    "env,expected",
    [
        ({}, None),
        ({"WATCHDOG_USEC": "3000000"}, 1.5),
        ({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "1"}, None),
        ({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid())}, 1.5),
        ({"WATCHDOG_USEC": "junk"}, None),
        ({"WATCHDOG_USEC": "0"}, None),
    ],
)
def test_watchdog_interval(env: dict, expected: float | None) -> None:
    assert watchdog_interval(env) == expected
