"""Long runs hold bounded memory: what the tick caches per trajectory does not grow with its age.

An endless circle at T = 0.1 s is 36 000 ticks an hour; a structure that keeps one entry per tick
is the RSS slope the soak measures (`bench/bench_soak.py`). These drive the tick's own calls (the
job `_make_job` builds, then the prefetch after the write) for thousands of ticks, with no clock.
"""

from __future__ import annotations

import math

import pytest

from p3dx_rt.config import load_config
from p3dx_rt.reference import RefSample, Trajectory, TrajectoryBase
from p3dx_rt.services.runtime.robot_service import _default_controller
from p3dx_rt.services.runtime.stepping import make_job as _make_job
from p3dx_rt.services.runtime.trajectory_prep import PREFETCH_BATCH, _build_trajectory, _Trajectory
from p3dx_rt.state import RobotState

T = 0.1
CIRCLE = {"type": "circle", "center_x": 0.0, "center_y": 1.0, "radius": 1.0, "omega": 0.25, "phase": -math.pi / 2}
#: what the next three ticks read plus one vectorised batch ahead
BOUND = PREFETCH_BATCH + 3


class _ScalarOnly(TrajectoryBase):
    """A sampler that writes only `sample` (its batches are the base's one `sample` per time)."""

    def __init__(self, built: Trajectory) -> None:
        self._built = built

    def sample(self, t: float) -> RefSample:
        return self._built.sample(t)


def _run_ticks(traj: _Trajectory, n: int, *, skip_every: int = 0) -> tuple[int, int]:
    """Tick j: the step's job (cache or sample), then the prefetch of j + 3 as `_tick_complete` does;
    every `skip_every`-th window is skipped (j jumps), as a late SIP makes it. Returns the largest
    cache seen and how many ticks found their references not cached (the cache must still serve)."""
    ctl, mapper = _default_controller(load_config(port="fake://", loop={"period_s": T}))
    st = RobotState(t=0.0, seq=0)
    worst, misses, j = 0, 0, 0
    for k in range(n):
        misses += traj.cached(j) is None
        _make_job(ctl, mapper, traj, j, st, T)()
        traj.prefetch(j + 3, T)
        worst = max(worst, len(traj._refs))
        j += 2 if skip_every and k % skip_every == skip_every - 1 else 1
    return worst, misses


@pytest.mark.parametrize("skip_every", [0, 7])
def test_the_reference_cache_of_an_endless_circle_stays_bounded(skip_every: int) -> None:
    spec, built = _build_trajectory(dict(CIRCLE))
    traj = _Trajectory(spec, built, 0, None)
    worst, misses = _run_ticks(traj, 5000, skip_every=skip_every)
    assert worst <= BOUND, f"the reference cache grew to {worst} entries over 5000 ticks (bound {BOUND})"
    assert misses == 1, f"{misses} ticks sampled themselves (only the first should)"


def test_a_scalar_only_samplers_prefetch_is_bounded_too() -> None:
    spec, built = _build_trajectory(dict(CIRCLE))
    traj = _Trajectory(spec, _ScalarOnly(built), 0, None)
    worst, misses = _run_ticks(traj, 3000)
    assert worst <= BOUND, f"the scalar sampler's cache grew to {worst} entries"
    assert misses == 1


async def test_a_running_service_keeps_its_reference_cache_bounded() -> None:
    """The same through the real tick: a service on TCP to the fake robot (SIPs every 50 ms, T =
    0.05 s) tracks a circle for 2 batches of prefetch; the started trajectory's cache stays bounded."""
    from support import service_config, start_service, wait_for
    from support.robots import tcp_robot

    from p3dx_rt.safety import ServiceState

    async with tcp_robot(sip_ms=50) as (_server, url):
        r = await start_service(service_config(url, loop={"period_s": 0.05}))
        try:
            svc = r.svc
            svc.arm()
            svc.start_trajectory(dict(CIRCLE))
            traj = svc.current_trajectory()
            assert traj is not None
            k0 = svc.stats.ticks
            worst = 0

            def enough() -> bool:
                nonlocal worst
                worst = max(worst, len(traj._refs))
                return svc.stats.ticks >= k0 + 2 * PREFETCH_BATCH

            await wait_for(enough, timeout=15, step=0.02)
            assert svc.state is ServiceState.RUNNING and svc.current_trajectory() is traj
            assert worst <= BOUND, f"{worst} cached samples after {svc.stats.ticks - k0} ticks"
        finally:
            await r.close()
