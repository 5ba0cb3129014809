"""systemd notification protocol (sd_notify) without libsystemd.

The protocol: newline-separated `KEY=VALUE` assignments in one datagram sent to the AF_UNIX
SOCK_DGRAM socket named by $NOTIFY_SOCKET. A leading '@' means the Linux abstract namespace
(the '@' becomes a NUL byte). Sending never blocks and never raises into the control loop: a
notifier that cannot send just counts the failure.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Mapping

__all__ = ["SdNotifier", "watchdog_interval"]


def watchdog_interval(env: Mapping[str, str] | None = None) -> float | None:
    """How often to send WATCHDOG=1: half of WATCHDOG_USEC, if the watchdog is meant for us."""
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.strip() != str(os.getpid()):
        return None
    try:
        value = int(usec)
    except ValueError:
        return None
    if value <= 0:
        return None
    return value / 1e6 / 2.0


class SdNotifier:
    """Sends READY / STATUS / WATCHDOG / STOPPING; a no-op when $NOTIFY_SOCKET is unset."""

    def __init__(
        self,
        env: Mapping[str, str] | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        env = os.environ if env is None else env
        self.address = self._address(env.get("NOTIFY_SOCKET", ""))
        self.watchdog_s = watchdog_interval(env)
        self.clock = clock
        self.sent = 0
        self.errors = 0
        self.ready_sent = False
        self.last_watchdog: float | None = None
        self.last_status: str | None = None
        self._sock: socket.socket | None = None
        if self.address is not None:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            except OSError:
                self.errors += 1
                self._sock = None

    @staticmethod
    def _address(raw: str) -> str | bytes | None:
        if not raw:
            return None
        if raw.startswith("@"):
            return b"\0" + raw[1:].encode()
        if raw.startswith("/"):
            return raw
        return None  # vsock and other forms: not supported here

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *assignments: str) -> bool:
        if self._sock is None or self.address is None:
            return False
        msg = "\n".join(assignments).encode()
        try:
            self._sock.sendto(msg, self.address)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        if self.ready_sent:
            return False
        parts = ["READY=1", f"MAINPID={os.getpid()}"]
        if status is not None:
            parts.append(f"STATUS={status}")
            self.last_status = status
        ok = self.notify(*parts)
        self.ready_sent = self.ready_sent or ok or not self.enabled
        return ok

    def status(self, text: str) -> bool:
        if text == self.last_status:
            return False
        self.last_status = text
        return self.notify(f"STATUS={text}")

    def watchdog_due(self, now: float | None = None) -> bool:
        if self.watchdog_s is None or not self.enabled:
            return False
        now = self.clock() if now is None else now
        # the tick period may not divide the interval: send when less than one tick of slack is left
        return self.last_watchdog is None or now - self.last_watchdog >= self.watchdog_s * 0.5

    def watchdog(self, now: float | None = None) -> bool:
        """Feed the watchdog; call only from a healthy loop iteration."""
        now = self.clock() if now is None else now
        if not self.watchdog_due(now):
            return False
        ok = self.notify("WATCHDOG=1")
        if ok:
            self.last_watchdog = now
        return ok

    def stopping(self, status: str | None = None) -> bool:
        parts = ["STOPPING=1"]
        if status is not None:
            parts.append(f"STATUS={status}")
        return self.notify(*parts)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
