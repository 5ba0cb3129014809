"""Reference trajectories: validated specs (what remote clients send) and fast exact samplers.

Every spec is a pydantic model with a ``type`` discriminator, extra fields forbidden and only finite
numbers accepted; :data:`TrajectorySpec` is their union and :func:`parse_trajectory` validates a
dict or JSON text. ``spec.build()`` (or :func:`build`) gives a :class:`Trajectory`:

- ``sample(t) -> RefSample(x, y, theta, vx, vy, omega)`` exact at any t (the controller needs k, k+1
  and k+2), in plain floats, a few microseconds per call;
- ``sample_many(ts) -> ndarray (n, 6)`` with the same columns, for the simulator and plots;
- ``duration``: seconds, or ``None`` for an endless reference;
- the plan's facts: ``base`` (the nominal path it re-times), ``limits``, ``approach_s``,
  ``time_scale`` and ``binding`` (:class:`Trajectory`; :class:`TrajectoryBase` gives a sampler
  the neutral ones and batches from ``sample``).

theta is the direction of travel, atan2(vy, vx), wrapped to (-pi, pi]; where the reference is at rest
(start/end of a waypoint path, a zero-speed line) it is the path's tangent, so it never jumps to 0.
For VelocityMode with v < 0 theta is the heading the robot faces (the opposite of its travel).
omega is d(theta)/dt. Time t = 0 is the start of the trajectory.

Modules: ``base`` (spec and sampler bases, limits, start pose), ``paths`` (circle, line, figure
eight), ``waypoints``, ``velocity``, ``profile`` (the rest-to-rest time profile and time scale),
``approach`` (turn-drive-turn approach and the planned trajectory), ``preview`` (what a plan does,
without running it), ``registry`` (the spec types, parsing, planning).
"""

from __future__ import annotations

from ..reference import Binding, RefSample, Trajectory, TrajectoryBase
from .approach import PlannedTrajectory, Segment, rotate_drive_rotate_s, segments, with_approach
from .base import MAX_SPEED_M_S, START_TOL_M, START_TOL_RAD, START_TOL_SPEED, ProfileLimits, StartPose
from .paths import Circle, CircleTrajectory, Figure8, Figure8Trajectory, Line, LineTrajectory
from .preview import describe_plan, format_plan
from .profile import ProfiledTrajectory, reference_peaks
from .registry import SPEC_TYPES, TrajectorySpec, build, is_spec, parse_trajectory, plan, trajectory_json_schema
from .velocity import VelocityMode, VelocityTrajectory
from .waypoints import Waypoints, WaypointsTrajectory

__all__ = [
    "RefSample",
    "Trajectory",
    "TrajectoryBase",
    "Binding",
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
    "is_spec",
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
