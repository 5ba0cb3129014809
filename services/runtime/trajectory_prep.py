"""Trajectories for the service: parse, build and check one off the loop; the started one's bookkeeping."""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, TypeGuard

from p3dx_rt.authority import Refusal
from p3dx_rt.safety import CommandRejected, SafetyLimits, ServiceState

if TYPE_CHECKING:
    from p3dx_rt.config import LimitsConfig
    from p3dx_rt.reference import RefSample, Trajectory
    from p3dx_rt.services.runtime.api import JSON
    from p3dx_rt.state import RobotState
    from p3dx_rt.trajectories import Circle, Figure8, Line, ProfileLimits, TrajectorySpec, Waypoints

    #: the service's safety limits (SI) or the configuration's (degrees)
    Limits = SafetyLimits | LimitsConfig


log = logging.getLogger("p3dx_rt.service")
#: every refusal here is about the trajectory itself: change the request, not the robot's state
INVALID = Refusal.INVALID
S = ServiceState


#: reference samples computed per vectorised prefetch
PREFETCH_BATCH = 32


class _Trajectory:
    """A started trajectory: the built sampler plus its bookkeeping."""

    def __init__(self, spec: TrajectorySpec, built: Trajectory, k0: int, owner: str | None) -> None:
        self.spec = spec
        self.built = built
        self.k0 = k0
        self.owner = owner
        dur = built.duration  # every sampler declares it (`p3dx_rt.reference.Trajectory`): None = endless
        self.duration: float | None = float(dur) if dur is not None and math.isfinite(dur) else None
        self.type: str = spec.type
        self.planned = False
        self._refs: dict[int, RefSample] = {}  # reference samples by tick index since start (j -> r(j T))

    def cached(self, j: int) -> tuple[RefSample, RefSample, RefSample] | None:
        """r(jT), r((j+1)T), r((j+2)T) when all three were sampled before (consecutive ticks)."""
        refs = self._refs
        try:
            return refs[j], refs[j + 1], refs[j + 2]
        except KeyError:
            return None

    def remember(self, j: int, samples: tuple[RefSample, ...]) -> None:
        refs = self._refs
        for i, r in enumerate(samples):
            refs[j + i] = r
        for old in [k for k in refs if k < j]:
            del refs[old]

    def prefetch(self, j: int, T: float) -> None:
        """Sample r(jT) ahead of its tick (after a write, off the critical path); when it is not
        cached yet, the next `PREFETCH_BATCH` samples in one batch (`sample_many` gives the same
        numbers as `sample`; vectorised, at about the cost of one scalar sample)."""
        refs = self._refs
        if j in refs:
            return
        # a tick at j - 3 asks for j: what is older than its next tick (j - 2) is never read again
        for old in [k for k in refs if k < j - 2]:
            del refs[old]
        import numpy as np

        from p3dx_rt.reference import RefSample

        rows = self.built.sample_many(np.arange(j, j + PREFETCH_BATCH, dtype=float) * T).tolist()
        for i, row in enumerate(rows):
            refs[j + i] = RefSample(*row)

    def plan_from(self, st: RobotState, limits: Limits) -> None:
        """Re-plan from the robot's pose at the first tick (approach segment when off the path's start),
        inside the configured limits; on any failure keep the reference built at start."""
        self.planned = True
        self._refs.clear()
        nominal = self.built.base
        spec = self.spec
        if not _smooth(spec) or nominal is self.built:
            return  # not a profiled path: nothing to re-time or approach
        from p3dx_rt import trajectories as tr

        try:
            lim = service_profile_limits(limits)
            start = tr.StartPose(st.x, st.y, st.theta, st.v)
            profiled = self.built.limits
            if profiled is not None and profiled == spec.profile_limits(lim):
                # the path was profiled off the loop inside these limits: only the approach is new
                self.built = tr.with_approach(self.built, start, profiled)
            else:
                self.built = tr.plan(self.spec, start, lim, nominal=nominal)
        except Exception as exc:  # noqa: BLE001 - a planning bug must not stop the tick
            log.warning("trajectory re-plan from the robot's pose failed, driving as built: %r", exc)
            return
        dur = self.built.duration
        self.duration = float(dur) if dur is not None and math.isfinite(dur) else None


def service_profile_limits(limits: Limits) -> ProfileLimits:
    """The profile limits a plan must stay inside: the defaults capped by the service's safety limits."""
    from p3dx_rt import trajectories as tr

    if isinstance(limits, SafetyLimits):
        turn, turn_accel = limits.max_turn_rate_rad_s, limits.max_turn_accel_rad_s2
    else:  # the configuration's limits are in degrees
        turn, turn_accel = math.radians(limits.max_turn_rate_deg_s), math.radians(limits.max_turn_accel_deg_s2)

    return tr.ProfileLimits().capped(
        max_speed_m_s=limits.max_speed_m_s,
        max_accel_m_s2=limits.max_accel_m_s2,
        max_turn_rate_rad_s=float(turn),
        max_turn_accel_rad_s2=float(turn_accel),
    )


def _path(spec: TrajectorySpec) -> TypeGuard[Circle | Line | Figure8 | Waypoints]:
    """A path spec (the kinds with a `profile`: a plan re-times and approaches them)."""
    from p3dx_rt.trajectories.pathspec import _PathSpec

    return isinstance(spec, _PathSpec)


def _smooth(spec: TrajectorySpec) -> TypeGuard[Circle | Line | Figure8 | Waypoints]:
    return _path(spec) and spec.profile == "smooth"


#: a path that only fits slower than this fraction of its nominal timing is refused
MIN_TIME_SCALE = 0.05


def _build_trajectory(spec: object, limits: Limits | None = None) -> tuple[TrajectorySpec, Trajectory]:
    """Validate a TrajectorySpec (or a dict / JSON of one) and return (spec, sampler)."""
    from pydantic import ValidationError

    from p3dx_rt import trajectories as tr

    try:
        parsed: TrajectorySpec = tr.parse_trajectory(spec)
    except ValidationError as e:
        first = e.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or "(spec)"
        raise CommandRejected(f"invalid trajectory: {loc}: {first['msg']}", code=INVALID) from None
    try:
        if limits is not None and _smooth(parsed):
            built = parsed.build(limits=service_profile_limits(limits))
        else:
            built = parsed.build()
    except (ValueError, TypeError) as e:
        raise CommandRejected(f"invalid trajectory: {e}", code=INVALID) from None
    return parsed, built


class PreparedTrajectory:
    """A parsed, built and feasibility-checked trajectory, ready for `start_trajectory` on the loop."""

    __slots__ = ("spec", "built", "start", "limits", "preview")

    def __init__(self, spec: TrajectorySpec, built: Trajectory, limits: Limits | None = None) -> None:
        self.spec = spec
        self.built = built
        self.limits = limits
        r0 = built.sample(0.0)
        self.start = (float(r0.x), float(r0.y), float(r0.theta))
        #: the path's plan (time scale, what slowed it, limits that bind), computed here, off the loop
        self.preview: JSON | None = None
        if limits is not None and _path(spec):
            from p3dx_rt import trajectories as tr

            self.preview = tr.describe_plan(spec, service_profile_limits(limits))

    def plan_info(self, st: RobotState | None = None) -> JSON | None:
        """What the run will do from the robot's state ``st``, as the first tick will plan it: the
        preview with the approach's segments and duration added (cheap enough for the loop)."""
        if self.preview is None:
            return None
        info = dict(self.preview)
        spec = self.spec
        if st is None or self.limits is None or not _smooth(spec) or self.built.base is self.built:
            return info
        from p3dx_rt import trajectories as tr

        lim = spec.profile_limits(service_profile_limits(self.limits))
        planned = tr.with_approach(self.built, tr.StartPose(st.x, st.y, st.theta, st.v), lim)
        info["approach_s"] = planned.approach_s
        info["duration_s"] = planned.duration
        segs = tr.segments(planned)
        info["segments"] = [
            {"kind": s.kind, "start_s": s.start_s, "duration_s": s.duration_s, **s.detail} for s in segs
        ]
        return info


#: feasibility is checked over at most this much of an endless (or very long) reference
_FEASIBLE_HORIZON_S = 600.0
_FEASIBLE_DT = 0.05
_FEASIBLE_SLACK = 1.02  # 2 %: sampling noise, not a licence


def check_feasible(built: Trajectory, limits: SafetyLimits) -> None:
    """Refuse (with the numbers) a reference whose speed, turn rate or acceleration exceeds the limits.

    Samples the reference every 50 ms over its duration (at most 10 min). The steps from rest at
    t = 0 and to rest at the end are not counted: the velocity limiter ramps the first, the
    service's stop handles the last, and the tracking-error rule watches both.
    """
    import numpy as np

    dur = built.duration
    horizon = _FEASIBLE_HORIZON_S if dur is None or not math.isfinite(dur) else min(float(dur), _FEASIBLE_HORIZON_S)
    n = max(2, int(horizon / _FEASIBLE_DT) + 1)
    ts = np.linspace(0.0, horizon, n)
    arr = built.sample_many(ts)
    if not np.all(np.isfinite(arr)):
        raise CommandRejected("infeasible trajectory: the reference is not finite everywhere", code=INVALID)
    speed = np.hypot(arr[:, 3], arr[:, 4])
    omega = arr[:, 5]
    problems = []
    vmax, wmax = limits.max_speed_m_s, limits.max_turn_rate_rad_s
    i = int(np.argmax(speed))
    if speed[i] > vmax * _FEASIBLE_SLACK:
        problems.append(f"speed {speed[i]:.3f} m/s at t={ts[i]:.1f} s exceeds the limit {vmax:.3f} m/s")
    j = int(np.argmax(np.abs(omega)))
    if abs(omega[j]) > wmax * _FEASIBLE_SLACK:
        problems.append(
            f"turn rate {math.degrees(abs(omega[j])):.1f} deg/s at t={ts[j]:.1f} s exceeds the limit "
            f"{math.degrees(wmax):.1f} deg/s"
        )
    if n > 3:
        # steps from rest at the start and to rest at the end are what the limiter and the stop handle
        dt = ts[1] - ts[0]
        speed, omega, ts = speed[1:-1], omega[1:-1], ts[1:-1]
        acc = np.abs(np.diff(speed)) / dt
        k = int(np.argmax(acc))
        amax = limits.max_accel_m_s2
        if acc[k] > amax * _FEASIBLE_SLACK:
            problems.append(f"acceleration {acc[k]:.2f} m/s^2 at t={ts[k]:.1f} s exceeds the limit {amax:.2f} m/s^2")
        wacc = np.abs(np.diff(omega)) / dt
        k = int(np.argmax(wacc))
        wamax = limits.max_turn_accel_rad_s2
        if wacc[k] > wamax * _FEASIBLE_SLACK:
            problems.append(
                f"turn acceleration {math.degrees(wacc[k]):.0f} deg/s^2 at t={ts[k]:.1f} s exceeds "
                f"the limit {math.degrees(wamax):.0f} deg/s^2"
            )
    if problems:
        raise CommandRejected("infeasible trajectory: " + "; ".join(problems), code=INVALID)


def prepare_trajectory(spec: object, limits: SafetyLimits | None = None) -> PreparedTrajectory:
    """Parse, build and check a trajectory. Thread-safe, pure CPU: run it off the event loop.

    `limits` (a `SafetyLimits`) plans a smooth path inside them (slowed where its nominal timing asks
    for more) and checks what will run; raises CommandRejected only when the path cannot be driven.
    """
    if isinstance(spec, PreparedTrajectory):
        return spec
    spec, built = _build_trajectory(spec, limits)
    if limits is not None:
        scale = built.time_scale
        if scale < MIN_TIME_SCALE:
            why = built.binding
            what = (
                f" ({why['limit']} {why['nominal_peak']:.3g} against {why['limit_value']:.3g} at nominal "
                f"t = {why['at_nominal_s']:.1f} s)"
                if why is not None
                else ""
            )
            raise CommandRejected(
                f"infeasible trajectory: the path fits the limits only at {scale * 100:.1f} % of its nominal "
                f"timing{what}; widen its tightest turn or lengthen its period",
                code=INVALID,
            )
        try:
            # a smooth path is slowed to the limits where its nominal timing asks for more, so what is
            # checked is what will run; an unramped (profile none) reference is checked as given
            check_feasible(built, limits)
        except CommandRejected as e:
            hint = " (profile 'smooth' slows a path to the limits)" if _path(spec) and spec.profile == "none" else ""
            raise CommandRejected(e.reason + hint, code=INVALID) from None
    return PreparedTrajectory(spec, built, limits)
