"""What every reference trajectory gives its users: samples, and the facts of the plan that made it.

`Trajectory` is the interface the controller, the simulator and the service program against;
`TrajectoryBase` gives a sampler the interface's neutral facts (a nominal path at its own timing,
not profiled, no approach) and a batch from its scalar `sample`, so a new sampler only writes
`sample` (and `_many` to vectorise). Its own module so that trajectory families defined outside
`p3dx_rt.trajectories` (the identification excitation) share the types without importing it back.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, NamedTuple, NotRequired, Protocol, TypedDict

import numpy as np

if TYPE_CHECKING:
    from .trajectories.base import ProfileLimits

__all__ = ["Binding", "RefSample", "Trajectory", "TrajectoryBase"]


class RefSample(NamedTuple):
    x: float
    y: float
    theta: float
    vx: float
    vy: float
    omega: float


class Binding(TypedDict):
    """Which limit made a path slower than its nominal timing, and where (`ScaledPath.binding`)."""

    limit: str  # "speed", "accel", "turn_rate" or "turn_accel"
    nominal_peak: float  # what the nominal timing asks for there (SI)
    limit_value: float  # the limit (SI)
    at_nominal_s: float  # where, in the nominal path's time
    at_s: NotRequired[float]  # where, in the slowed path's time (a locally slowed path)
    scale: float  # the smallest rate relative to the nominal timing


class Trajectory(Protocol):
    """A reference: exact samples at any t, batches of them, and what planning did to it.

    The plan facts let the service re-plan and describe a run without asking what kind of
    sampler it holds: a sampler that no plan touched has ``base`` itself, ``limits`` None,
    ``approach_s`` 0, ``time_scale`` 1 and ``binding`` None (`TrajectoryBase` gives exactly that).
    """

    @property
    def duration(self) -> float | None:
        """Seconds until the reference is at rest for good; None for an endless one."""

    def sample(self, t: float) -> RefSample: ...

    def sample_many(self, ts: np.ndarray, unwrap: bool = False) -> np.ndarray:
        """Rows (x, y, theta, vx, vy, omega) at each t, the same numbers as `sample`."""

    @property
    def base(self) -> Trajectory:
        """The nominal path this one re-times (itself when nothing re-timed it)."""

    @property
    def limits(self) -> ProfileLimits | None:
        """The profile limits the plan stays inside (None: not profiled)."""

    @property
    def approach_s(self) -> float:
        """Seconds of approach (brake, turn, drive, turn) before the path starts."""

    @property
    def time_scale(self) -> float:
        """The slowest rate relative to the nominal timing (1: never slower)."""

    @property
    def binding(self) -> Binding | None:
        """What made it slower than nominal, when something did."""


class TrajectoryBase(ABC):
    """Base of the samplers: the neutral plan facts, and a batch built from `_many`.

    `_many` defaults to one `sample` per time; a sampler with a closed form overrides it with a
    vectorised one (rows with theta wrapped to (-pi, pi]).
    """

    duration: float | None = None
    limits: ProfileLimits | None = None
    approach_s: float = 0.0
    time_scale: float = 1.0
    binding: Binding | None = None

    @property
    def base(self) -> Trajectory:
        return self

    @abstractmethod
    def sample(self, t: float) -> RefSample: ...

    def _many(self, ts: np.ndarray) -> np.ndarray:
        return np.array([tuple(self.sample(float(t))) for t in ts], dtype=float).reshape(-1, 6)

    def sample_many(self, ts: np.ndarray, unwrap: bool = False) -> np.ndarray:
        """Rows (x, y, theta, vx, vy, omega) at each t; ``unwrap=True`` makes theta continuous."""
        out = self._many(np.asarray(ts, dtype=float).ravel())
        if unwrap and len(out):
            out[:, 2] = np.unwrap(out[:, 2])
        return out
