"""The sampler interface (`p3dx_rt.reference.Trajectory`): every core sampler states its plan facts,
so the service re-plans and describes a run without asking what kind of sampler it holds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from p3dx_rt import trajectories as tr
from p3dx_rt.excitation import Excite
from p3dx_rt.reference import RefSample, Trajectory, TrajectoryBase
from p3dx_rt.safety import SafetyLimits
from p3dx_rt.services.runtime.trajectory_prep import _Trajectory, check_feasible, prepare_trajectory

NOMINAL = [
    tr.Circle(radius=1.0, omega=0.2, profile="none"),
    tr.Line(speed=0.3, length=1.0, profile="none"),
    tr.Figure8(size=1.0, period=60.0, profile="none"),
    tr.Waypoints(points=[(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)], profile="none"),
    tr.VelocityMode(v=0.2, omega=0.1),
    Excite(),
]
SMOOTH = [
    tr.Circle(radius=1.0, omega=0.2),
    tr.Line(speed=0.3, length=1.0),
    tr.Figure8(size=1.0, period=60.0),
    tr.Waypoints(points=[(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)]),
]


def _facts(t: Trajectory) -> tuple[object, ...]:
    """Read every member of the interface through the Protocol's type (what mypy checks)."""
    return t.duration, t.base, t.limits, t.approach_s, t.time_scale, t.binding


@pytest.mark.parametrize("spec", NOMINAL, ids=lambda s: s.type)
def test_a_sampler_no_plan_touched_states_the_neutral_facts(spec: object) -> None:
    built = tr.build(spec)
    assert isinstance(built, TrajectoryBase)
    _, base, limits, approach, scale, binding = _facts(built)
    assert base is built and limits is None and approach == 0.0 and scale == 1.0 and binding is None
    ts = np.linspace(0.0, 5.0, 11)
    assert np.allclose(built.sample_many(ts), [tuple(built.sample(float(t))) for t in ts])


@pytest.mark.parametrize("spec", SMOOTH, ids=lambda s: s.type)
def test_a_profiled_path_names_its_nominal_and_its_limits(spec: tr.Circle) -> None:
    lim = tr.ProfileLimits()
    built = tr.plan(spec, None, lim)
    assert built.base is not built and built.base.base is built.base  # the nominal is nominal
    assert built.limits == spec.profile_limits(lim)
    assert built.approach_s == 0.0 and 0.0 < built.time_scale <= 1.0
    r0, n0 = built.sample(0.0), built.base.sample(0.0)
    assert (r0.x, r0.y) == pytest.approx((n0.x, n0.y))


def test_a_planned_run_carries_its_paths_facts() -> None:
    """Approach + a locally slowed path: the plan says what slowed the path (the binding is the
    path's, not lost behind the approach) and how long the approach takes."""
    spec = tr.Waypoints(points=[(0.0, 0.0), (1.0, 0.0), (1.0, 0.3), (0.0, 0.3)], speed=0.5)
    lim = tr.ProfileLimits(max_turn_rate_rad_s=0.5)
    path = tr.plan(spec, None, lim)
    assert path.binding is not None and path.time_scale < 1.0
    planned = tr.with_approach(path, tr.StartPose(-1.0, -1.0, math.pi, 0.0), spec.profile_limits(lim))
    assert isinstance(planned, tr.PlannedTrajectory)
    assert planned.approach_s > 0.0 and planned.base is path.base
    assert planned.binding == path.binding and planned.time_scale == path.time_scale
    assert planned.limits == path.limits
    assert planned.duration == pytest.approx(planned.approach_s + (path.duration or 0.0))
    kinds = [s.kind for s in tr.segments(planned)]
    assert kinds[-1] == "path" and "drive" in kinds
    assert tr.segments(planned)[-1].detail == {"time_scale": path.time_scale}
    assert tr.segments(tr.build(NOMINAL[0]))[-1].detail == {}  # a nominal path has no time scale to state


class _OnlySample(TrajectoryBase):
    """A test double that writes nothing but `sample`: a slow line along x at 0.1 m/s for 5 s."""

    duration = 5.0

    def sample(self, t: float) -> RefSample:
        tc = min(max(t, 0.0), 5.0)
        v = 0.1 if 0.0 <= t < 5.0 else 0.0
        return RefSample(0.1 * tc, 0.0, 0.0, v, 0.0, 0.0)


def test_a_sampler_that_writes_only_sample_gets_batches_and_the_neutral_facts() -> None:
    s = _OnlySample()
    rows = s.sample_many(np.array([0.0, 1.0, 2.5, 9.0]))
    assert rows.shape == (4, 6) and np.allclose(rows[:, 0], [0.0, 0.1, 0.25, 0.5])
    assert s.base is s and s.limits is None and s.binding is None and s.time_scale == 1.0
    check_feasible(s, SafetyLimits())  # the service's checks read only the interface
    traj = _Trajectory(tr.Line(speed=0.1, length=0.5, profile="none"), s, 0, None)
    traj.prefetch(0, 0.1)
    assert traj.cached(0) == (s.sample(0.0), s.sample(0.1), s.sample(0.2))


def test_a_path_slowed_below_the_floor_is_refused_with_what_binds() -> None:
    """The refusal reads the sampler's `binding` (limit, nominal demand, limit value, where)."""
    spec = {"type": "waypoints", "points": [[0, 0], [1, 0], [1, 0.01], [0, 0.01]], "speed": 1.0, "accel": 1.0}
    tight = SafetyLimits(max_turn_rate_rad_s=0.02)
    with pytest.raises(Exception, match=r"fits the limits only at .* \(turn_rate .* against .* at nominal t = "):
        prepare_trajectory(spec, tight)


def test_the_simulator_takes_a_spec_or_a_built_sampler_and_names_what_else_it_wants() -> None:
    from p3dx_rt.sim import SimConfig, as_sampler, planned_sampler

    assert isinstance(as_sampler(tr.Circle()), tr.ProfiledTrajectory)
    s = _OnlySample()
    assert as_sampler(s) is s and planned_sampler(SimConfig(trajectory=s), (0.0,) * 6) is s

    class Duck:  # has `sample` but is no Trajectory: refused, with the base to derive from
        def sample(self, t: float) -> RefSample:
            return RefSample(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    for bad in (Duck(), {"type": "circle"}, 42):
        with pytest.raises(ValueError, match="a trajectory spec or a built trajectory .*TrajectoryBase"):
            SimConfig(trajectory=bad)
