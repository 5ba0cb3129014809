"""Zenoh sessions for tests: loopback only, explicit endpoints, multicast scouting off.

The configs come from `p3dx_rt.services.zenoh.config` (the same ones the service and the CLI use),
so a test talks to the bridge the way a real client does.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from . import free_port

__all__ = ["endpoint", "ZenohPair", "open_listener", "open_client"]


def endpoint() -> str:
    """`tcp/127.0.0.1:<port that was free a moment ago>`."""
    return f"tcp/127.0.0.1:{free_port()}"


def open_listener(ep: str, **extra: Any) -> Any:
    """A peer session listening on `ep` (what the robot service opens)."""
    import zenoh

    from p3dx_rt.services.zenoh import config as zc

    if extra:
        return zenoh.open(zc.build_config("peer", listen=[ep], extra=extra))
    return zenoh.open(zc.service_config([ep]))


def open_client(ep: str) -> Any:
    """A client session connected to `ep` (what an operator's `p3dx-rt client` opens)."""
    import zenoh

    from p3dx_rt.services.zenoh import config as zc

    return zenoh.open(zc.client_config([ep]))


class ZenohPair:
    """A listening peer ("robot" side) and a client connected to it, on one private port."""

    def __init__(self) -> None:
        self.endpoint = endpoint()
        self.robot = open_listener(self.endpoint)
        try:
            self.client = open_client(self.endpoint)
        except Exception:
            self.robot.close()
            raise

    def __iter__(self) -> Iterator[Any]:
        """`robot, client = pair`."""
        return iter((self.robot, self.client))

    def close(self) -> None:
        for s in (self.client, self.robot):
            try:
                s.close()
            except Exception:  # noqa: BLE001 - a session already closed by the test
                pass
