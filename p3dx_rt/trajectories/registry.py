"""The one list of spec types, and the entry points on it: parse, plan, build, JSON Schema."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any, TypeGuard, Union

from pydantic import BaseModel, Field, TypeAdapter

from ..excitation import Excite
from ..reference import Trajectory
from .approach import plan_path
from .base import ProfileLimits, StartPose
from .paths import Circle, Figure8, Line
from .pathspec import _PathSpec
from .velocity import VelocityMode
from .waypoints import Waypoints


def plan(
    spec: object,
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
    parsed = parse_trajectory(spec)
    if not isinstance(parsed, _PathSpec):
        return parsed.build()
    return plan_path(parsed, start, limits, nominal=nominal)


# ------------------------------------------------------------------------------------------------
# Union, parsing, building
# ------------------------------------------------------------------------------------------------

#: every spec type; a new one is a ``_Spec`` (or ``_PathSpec``) subclass with a unique ``type``
#: literal, added here (and its CLI options in services/cli/cmd_simulate.py if it should be simulated)
SPEC_TYPES: tuple[type[BaseModel], ...] = (Circle, Line, Figure8, Waypoints, VelocityMode, Excite)
# Union over the runtime tuple SPEC_TYPES (the one list of types): `|` cannot spell that.
if TYPE_CHECKING:  # the checker wants the members spelled out; at run time the union is built from the table
    TrajectorySpec = Annotated[Circle | Line | Figure8 | Waypoints | VelocityMode | Excite, Field(discriminator="type")]
else:
    TrajectorySpec = Annotated[Union[SPEC_TYPES], Field(discriminator="type")]  # noqa: UP007
_ADAPTER: TypeAdapter[TrajectorySpec] = TypeAdapter(TrajectorySpec)


def is_spec(obj: object) -> TypeGuard[TrajectorySpec]:
    """True for a trajectory spec (one of `SPEC_TYPES`), not a built sampler or a dict of one."""
    return isinstance(obj, SPEC_TYPES)


def parse_trajectory(obj: object) -> TrajectorySpec:
    """Validate a dict (or JSON str/bytes, or an existing spec) into a trajectory spec.

    Raises ``pydantic.ValidationError`` (a ``ValueError``) naming the offending field.
    """
    if is_spec(obj):
        return obj
    if isinstance(obj, (str, bytes, bytearray)):
        return _ADAPTER.validate_json(obj)
    return _ADAPTER.validate_python(obj)


def trajectory_json_schema() -> dict[str, Any]:
    """JSON schema of :data:`TrajectorySpec` (for clients and the ``schema`` command)."""
    return _ADAPTER.json_schema()


def build(spec: object) -> Trajectory:
    """Build a sampler from a spec (or anything :func:`parse_trajectory` accepts)."""
    return parse_trajectory(spec).build()
