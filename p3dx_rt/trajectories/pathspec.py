"""The base of every geometric path spec: a nominal timing plus the ``profile`` that says how it is driven."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from ..reference import Trajectory
from .approach import plan_path
from .base import ProfileLimits, StartPose, _Spec


class _PathSpec(_Spec):
    """A geometric path with a nominal timing; ``profile`` says how it is driven (see :func:`plan_path`)."""

    profile: Literal["smooth", "none"] = Field(
        "smooth",
        description="smooth: from rest to rest inside the limits (slowed where the path asks for more), "
        "with a turn-drive-turn approach from the robot's pose; none: the nominal (paper) reference, unramped",
    )

    def nominal(self) -> Trajectory:  # pragma: no cover - overridden
        """The path at its nominal timing (what ``profile="none"`` drives)."""
        raise NotImplementedError

    def profile_limits(self, limits: ProfileLimits) -> ProfileLimits:
        """The spec's own caps on the limits (e.g. a waypoint path's ``accel``)."""
        return limits

    def build(self, limits: ProfileLimits | None = None, start: StartPose | None = None) -> Trajectory:
        return plan_path(self, start, limits)
