"""`RobotLink`: exactly what the robot service needs from a robot driver, and nothing more.

`p3dx_rt.drivers.client.ArcosClient` implements it (checked by a test); a test double or another
driver (a simulator bridge) only has to provide these members. The service never builds protocol
bytes itself: every write goes through one of these methods.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from p3dx_rt.state import RobotState

if TYPE_CHECKING:
    from p3dx_rt.drivers.client import Identity
    from p3dx_rt.drivers.errors import ArcosConnectionError

__all__ = ["RobotLink"]


@runtime_checkable
class RobotLink(Protocol):
    """One robot connection as the service drives it (all methods are called on the loop)."""

    #: called with every accepted state (one per SIP), in order, on the loop
    on_state: list[Callable[[RobotState], None]]
    #: called once when the link is lost (the exception says why)
    on_link_lost: list[Callable[[ArcosConnectionError], None]]
    #: the freshest state, None before the first SIP
    latest: RobotState | None
    #: who answered the handshake (name, class, subclass), for status
    identity: Identity | None

    @property
    def sip_cycle_s(self) -> float:
        """The robot's SIP period (from its CONFIG packet, else the ARCOS default)."""
        ...

    async def connect(self) -> object:
        """Open the port and do the handshake; raises on failure (permanent errors say so)."""
        ...

    async def disconnect(self) -> None:
        """Orderly close: zero velocity, motors off, CLOSE."""
        ...

    def set_velocity(self, v_mm_s: int, omega_deg_s: int) -> None:
        """Translational (mm/s) and rotational (deg/s) velocity, written now in one write.

        The service passes the quantised command (`mapping.quantise_pair`): the integers VEL and
        RVEL carry, so nothing is rounded twice."""
        ...

    def estop(self) -> None:
        """E_STOP on the wire before returning."""
        ...

    def enable(self, on: bool) -> None:
        """Motors on/off now (ENABLE), without waiting for a SIP to confirm it."""
        ...

    def send(self, packet: bytes) -> None:
        """One encoded ARCOS command packet, written now (the config's odometry constants)."""
        ...

    def reset_odometry(self) -> tuple[float, float, float]:
        """The present pose becomes the origin of the published odometry; returns the pose it had."""
        ...
