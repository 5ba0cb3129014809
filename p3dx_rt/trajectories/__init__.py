"""Reference trajectories: validated specs (what remote clients send) and fast exact samplers.

Every spec is a pydantic model with a ``type`` discriminator, extra fields forbidden and only finite
numbers accepted; :data:`TrajectorySpec` is their union and :func:`parse_trajectory` validates a
dict or JSON text. ``spec.build()`` (or :func:`build`) gives a :class:`Trajectory`:

- ``sample(t) -> RefSample(x, y, theta, vx, vy, omega)`` exact at any t (the controller needs k, k+1
  and k+2), in plain floats, a few microseconds per call;
- ``sample_many(ts) -> ndarray (n, 6)`` with the same columns, for the simulator and plots;
- ``duration``: seconds, or ``None`` for an endless reference.

theta is the direction of travel, atan2(vy, vx), wrapped to (-pi, pi]; where the reference is at rest
(start/end of a waypoint path, a zero-speed line) it is the path's tangent, so it never jumps to 0.
For VelocityMode with v < 0 theta is the heading the robot faces (the opposite of its travel).
omega is d(theta)/dt. Time t = 0 is the start of the trajectory.

Modules: ``base`` (spec and sampler bases, limits, start pose), ``paths`` (circle, line, figure
eight), ``waypoints``, ``velocity``, ``profile`` (the rest-to-rest time profile and time scale),
``approach`` (turn-drive-turn approach and the planned trajectory), ``preview`` (what a plan does,
without running it).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any, Union

from pydantic import BaseModel, Field, TypeAdapter

from ..excitation import Excite
from ..reference import RefSample, Trajectory
from .approach import PlannedTrajectory, Segment, plan_path, rotate_drive_rotate_s, segments, with_approach
from .base import MAX_SPEED_M_S, START_TOL_M, START_TOL_RAD, START_TOL_SPEED, ProfileLimits, StartPose
from .paths import Circle, CircleTrajectory, Figure8, Figure8Trajectory, Line, LineTrajectory
from .pathspec import _PathSpec
from .preview import describe_plan, format_plan
from .profile import ProfiledTrajectory, reference_peaks
from .velocity import VelocityMode, VelocityTrajectory
from .waypoints import Waypoints, WaypointsTrajectory

__all__ = [
    "RefSample",
    "Trajectory",
    "Circle",
    "Line",
    "Figure8",
    "Waypoints",
    "VelocityMode",
    "ProfileLimits",
    "StartPose",
    "plan",
    "reference_peaks",
    "SPEC_TYPES",
    "TrajectorySpec",
    "parse_trajectory",
    "build",
    "MAX_SPEED_M_S",
    "START_TOL_M",
    "START_TOL_RAD",
    "START_TOL_SPEED",
    "CircleTrajectory",
    "LineTrajectory",
    "Figure8Trajectory",
    "WaypointsTrajectory",
    "VelocityTrajectory",
    "ProfiledTrajectory",
    "PlannedTrajectory",
    "Segment",
    "segments",
    "rotate_drive_rotate_s",
    "trajectory_json_schema",
    "describe_plan",
    "with_approach",
    "format_plan",
]


def plan(
    spec: Any,
    start: StartPose | None = None,
    limits: ProfileLimits | None = None,
    *,
    nominal: Trajectory | None = None,
) -> Trajectory:
    """The trajectory to drive: the spec's profile applied, started from ``start`` if given.

    ``profile="none"``: the nominal reference as the paper defines it (no ramp, no approach).
    ``"smooth"``: from rest to rest inside ``limits`` (the whole path slowed by one time scale where
    its nominal timing asks for more); a robot not at the path's start (more than START_TOL_M /
    START_TOL_RAD away, or moving) first brakes, turns in place toward the start, drives to it
    and turns onto the path's heading. Pass ``nominal`` (the spec's already built nominal path) to
    avoid rebuilding it.
    """
    spec = parse_trajectory(spec)
    if not isinstance(spec, _PathSpec):
        built: Trajectory = spec.build()
        return built
    return plan_path(spec, start, limits, nominal=nominal)


# ------------------------------------------------------------------------------------------------
# Union, parsing, building
# ------------------------------------------------------------------------------------------------

#: every spec type; a new one is a ``_Spec`` (or ``_PathSpec``) subclass with a unique ``type``
#: literal, added here (and its CLI options in services/cmd_simulate.py if it should be simulated)
SPEC_TYPES: tuple[type[BaseModel], ...] = (Circle, Line, Figure8, Waypoints, VelocityMode, Excite)
# Union over the runtime tuple SPEC_TYPES (the one list of types): `|` cannot spell that.
if TYPE_CHECKING:  # the checker wants the members spelled out; at run time the union is built from the table
    TrajectorySpec = Annotated[Circle | Line | Figure8 | Waypoints | VelocityMode | Excite, Field(discriminator="type")]
else:
    TrajectorySpec = Annotated[Union[SPEC_TYPES], Field(discriminator="type")]  # noqa: UP007
_ADAPTER: TypeAdapter[Any] = TypeAdapter(TrajectorySpec)


def parse_trajectory(obj: Any) -> Any:
    """Validate a dict (or JSON str/bytes, or an existing spec) into a trajectory spec.

    Raises ``pydantic.ValidationError`` (a ``ValueError``) naming the offending field.
    """
    if isinstance(obj, SPEC_TYPES):
        return obj
    if isinstance(obj, (str, bytes, bytearray)):
        return _ADAPTER.validate_json(obj)
    return _ADAPTER.validate_python(obj)


def trajectory_json_schema() -> dict[str, Any]:
    """JSON schema of :data:`TrajectorySpec` (for clients and the ``schema`` command)."""
    return _ADAPTER.json_schema()


def build(spec: Any) -> Trajectory:
    """Build a sampler from a spec (or anything :func:`parse_trajectory` accepts)."""
    built: Trajectory = parse_trajectory(spec).build()
    return built
