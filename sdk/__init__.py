"""p3dx-rt's Python SDK: command a robot service from your own code (async first; `connect_sync` blocks).

    async with p3dx_rt.connect(robot="r1", connect="tcp/127.0.0.1:7447") as robot:
        run = await robot.start(p3dx_rt.Circle(radius=0.5))
        result = await run.wait()

Why a package of its own (repository folder `sdk/`, installed as `p3dx_rt.sdk`): the SDK needs
Zenoh and the service's client (`p3dx_rt.services.remote.client`), so it cannot live in the pure core
`p3dx_rt/`; it sits beside `services/` in the import layers (it uses `services.remote`, the CLI uses
it). `import p3dx_rt` stays free of Zenoh: the names re-exported there load this package lazily.
See docs/sdk.md.
"""

from p3dx_rt.sdk.client import STALE_S, Robot, Run, Subscription, Teleop, connect, default_owner
from p3dx_rt.sdk.errors import MotionStopped, RobotError, RobotLost, RobotRefused
from p3dx_rt.sdk.models import Outcome, RunResult
from p3dx_rt.sdk.sync import SyncRobot, SyncRun, SyncTeleop, connect_sync
from p3dx_rt.trajectories import Circle, Figure8, Line, VelocityMode, Waypoints

__all__ = [
    "connect",
    "connect_sync",
    "Robot",
    "Run",
    "Teleop",
    "Subscription",
    "SyncRobot",
    "SyncRun",
    "SyncTeleop",
    "RunResult",
    "Outcome",
    "RobotError",
    "RobotRefused",
    "RobotLost",
    "MotionStopped",
    "Circle",
    "Line",
    "Figure8",
    "Waypoints",
    "VelocityMode",
    "STALE_S",
    "default_owner",
]
