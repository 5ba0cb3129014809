"""p3dx-rt: real-time driver service for the Pioneer 3-DX.

`p3dx_rt` is the pure core (codec, units, model, controller, safety rules): no sockets, no
serial, no Zenoh, and time is always passed in. `p3dx_rt.drivers` (repo folder `drivers/`)
turns bytes into a robot; `p3dx_rt.services` (repo folder `services/`) composes the service;
`p3dx_rt.sdk` (repo folder `sdk/`) is the Python SDK and `p3dx_rt.testing` the pytest plugin.

The SDK's names (`connect`, `connect_sync`, the trajectory specs, the exceptions) are re-exported
here for `from p3dx_rt import connect`, loaded on first use through the module `__getattr__`, so
`import p3dx_rt` itself never imports Zenoh (tests/test_import_graph.py allows this one edge).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_SDK_NAMES = frozenset(
    {
        "connect",
        "connect_sync",
        "Robot",
        "Run",
        "Teleop",
        "RunResult",
        "Outcome",
        "RobotError",
        "RobotRefused",
        "RobotLost",
        "MotionStopped",
    }
)
_SPEC_NAMES = frozenset({"Circle", "Line", "Figure8", "Waypoints", "VelocityMode"})

if TYPE_CHECKING:
    from p3dx_rt.sdk import (
        MotionStopped,
        Outcome,
        Robot,
        RobotError,
        RobotLost,
        RobotRefused,
        Run,
        RunResult,
        Teleop,
        connect,
        connect_sync,
    )
    from p3dx_rt.trajectories import Circle, Figure8, Line, VelocityMode, Waypoints


def __getattr__(name: str) -> Any:
    if name in _SPEC_NAMES:
        from p3dx_rt import trajectories

        return getattr(trajectories, name)
    if name in _SDK_NAMES:
        import p3dx_rt.sdk as sdk  # the facade's one outward import (see the module docstring)

        return getattr(sdk, name)
    raise AttributeError(f"module 'p3dx_rt' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_SDK_NAMES, *_SPEC_NAMES})


__all__ = [
    "__version__",
    "Circle",
    "Figure8",
    "Line",
    "MotionStopped",
    "Outcome",
    "Robot",
    "RobotError",
    "RobotLost",
    "RobotRefused",
    "Run",
    "RunResult",
    "Teleop",
    "VelocityMode",
    "Waypoints",
    "connect",
    "connect_sync",
]
assert set(__all__) == {"__version__", *_SDK_NAMES, *_SPEC_NAMES}
