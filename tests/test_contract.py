"""The contract table: each authority rule x each front-end, asserted on the ARCOS commands the
fake robot received (its link), never on the service's own state.

Rows wait on conditions (a refusal counted, a command on the wire); a "nothing moved" assertion is
made after the front-end's requests were seen and refused several times, so it cannot pass by
having looked too early. Front-ends and their rules come from `support.contract.FRONTS`.
"""

from __future__ import annotations

import asyncio
import time

import pytest
import zenoh
from support import wait_for
from support.contract import FRONTS, Front, Rig, rig

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.safety import ServiceState
from p3dx_rt.services.remote.client import RemoteRobot
from p3dx_rt.services.zenoh import config as zc

S = ServiceState
pytestmark = pytest.mark.timeout(120)

ROWS = [(front, rule) for front, cls in FRONTS.items() for rule in cls.rules]


async def _refused(front: Front, n0: int, more: int = 1, timeout: float = 10.0) -> None:
    await wait_for(lambda: front.refusals() >= n0 + more, timeout=timeout)


async def _armed(r: Rig, front: Front) -> None:
    t0 = r.wire.now()
    await front.arm("A")
    await wait_for(lambda: r.wire.enables(t0) >= 1, timeout=10)


async def _driving(r: Rig, front: Front, v: float) -> None:
    t0 = r.wire.now()
    await front.drive("A", v)
    await wait_for(lambda: len(r.wire.motion(t0)) >= 3, timeout=10)


async def owner_gone_stops(r: Rig, front: Front) -> None:
    await _armed(r, front)
    await _driving(r, front, 0.2)
    t_gone = r.wire.now()
    await front.vanish("A")  # the stream's sender keeps publishing; only its identity went
    await wait_for(lambda: r.wire.zero_after(t_gone), timeout=1.0)  # within the lease bound (1 s)
    t_zero = next(t for t, c in list(r.robot.received_commands) if t >= t_gone and c.cmd == Cmd.VEL and c.int_arg == 0)
    n0 = front.refusals()
    await _refused(front, n0, more=5)
    assert r.wire.motion(t_zero + 1e-6) == [], "the stream moved the robot after its owner's identity went"


async def arm_needs_principal(r: Rig, front: Front) -> None:
    t0, n0 = r.wire.now(), front.refusals()
    await front.arm("anon")
    await _refused(front, n0)
    assert r.wire.enables(t0) == 0, "an anonymous arm reached the motors"
    await _armed(r, front)  # the same request from a live principal does


async def anonymous_moves_nothing(r: Rig, front: Front) -> None:
    await _armed(r, front)
    t0, n0 = r.wire.now(), front.refusals()
    await front.drive("anon", 0.3)
    await _refused(front, n0, more=5)
    assert r.wire.motion(t0) == [], "a sender without a live identity moved the robot"


async def owner_only(r: Rig, front: Front) -> None:
    await _armed(r, front)
    await _driving(r, front, 0.1)
    t1, n0 = r.wire.now(), front.refusals()
    await front.drive("B", 0.3)
    await _refused(front, n0, more=5)
    fast = [a for a in r.wire.motion(t1) if abs(a) > 150]
    assert fast == [], f"a second principal's 0.3 m/s reached the wire while the owner drove 0.1: {fast[:5]}"


async def stop_latches(r: Rig, front: Front) -> None:
    await _armed(r, front)
    await _driving(r, front, 0.2)
    t_stop = r.wire.now()
    await front.stop("B")
    await wait_for(lambda: r.wire.zero_after(t_stop), timeout=2)
    t_zero = r.wire.now()
    # once at rest (READY: where the old code let the stream start again) the stream keeps
    # publishing and is refused, not resumed
    await wait_for(lambda: r.svc.state is S.READY, timeout=5)
    n0 = front.refusals()
    await _refused(front, n0, more=5)
    assert r.wire.motion(t_zero) == [], "a stream resumed after stop without an arm"
    t_arm = r.wire.now()
    await front.arm("A")  # the explicit arm is what lets it move again
    await wait_for(lambda: r.wire.enables(t_arm) >= 1 or len(r.wire.motion(t_arm)) >= 1, timeout=5)


async def _latched_at_rest(r: Rig, front: Front, who: str = "A") -> None:
    t0 = r.wire.now()
    await front.estop(who)
    await wait_for(lambda: r.wire.estops(t0) >= 1, timeout=3)
    await r.at_rest()


async def _reset_goes_through(r: Rig, front: Front, who: str) -> None:
    t0 = r.wire.now()
    await front.reset(who)
    await wait_for(lambda: r.wire.disables(t0) >= 1, timeout=5)
    await _armed(r, front)


async def anonymous_reset_refused(r: Rig, front: Front) -> None:
    await _latched_at_rest(r, front)
    t0, n0 = r.wire.now(), front.refusals()
    await front.reset("anon")
    await front.arm("anon")
    await _refused(front, n0, more=2)
    assert r.wire.disables(t0) == 0 and r.wire.enables(t0) == 0, "an anonymous reset cleared the e-stop"
    await _reset_goes_through(r, front, "A")


async def reset_by_latcher(r: Rig, front: Front) -> None:
    await _latched_at_rest(r, front, "A")
    t0, n0 = r.wire.now(), front.refusals()
    await front.reset("B")
    await _refused(front, n0)
    await front.arm("B")
    await _refused(front, n0, more=2)
    assert r.wire.disables(t0) == 0 and r.wire.enables(t0) == 0, "another principal cleared A's e-stop"
    await _reset_goes_through(r, front, "A")


async def fleet_reset_by_operator(r: Rig, front: Front) -> None:
    await _latched_at_rest(r, front)
    await _reset_goes_through(r, front, "A")
    t1 = r.wire.now()
    await wait_for(lambda: not r.bridge._fleet_tokens, timeout=3)  # its fleet token is dropped
    assert r.wire.estops(t1) == 0, "a reset robot re-latched on its own fleet token"


async def fleet_late_joiner(r: Rig, front: Front) -> None:
    await _latched_at_rest(r, front)
    await asyncio.to_thread(front.operator_exits)  # the fleet state outlives the client that sent it
    t_join = time.monotonic()
    async with rig("late", ep=r.ep) as late:
        # it came up latched: E_STOP on its own link, and an operator's arm does not reach the motors
        assert late.wire.estops(0.0) >= 1, "a robot that joined during a fleet e-stop did not latch"
        assert late.bridge._fleet_tokens, "the late joiner does not hold the fleet e-stop for the next one"
        op = await asyncio.to_thread(
            lambda: RemoteRobot(zenoh.open(zc.client_config([r.ep])), late.name, owner="op2", owns_session=True)
        )
        try:
            await asyncio.to_thread(op.declare_token)
            await wait_for(lambda: "op2" in late.bridge.owners, timeout=5)
            t0, n0 = late.wire.now(), late.svc.safety.counters.rejected
            rep = await asyncio.to_thread(op.simple, "arm")
            assert rep is not None and not rep.ok and "e-stop" in rep.reason and "fleet" in rep.reason, rep
            await wait_for(lambda: late.svc.safety.counters.rejected > n0, timeout=3)
            assert late.wire.enables(t0) == 0
        finally:
            await asyncio.to_thread(op.close)
    assert time.monotonic() - t_join < 30


RULES = {
    f.__name__: f
    for f in (
        owner_gone_stops,
        arm_needs_principal,
        anonymous_moves_nothing,
        owner_only,
        stop_latches,
        anonymous_reset_refused,
        reset_by_latcher,
        fleet_reset_by_operator,
        fleet_late_joiner,
    )
}


@pytest.mark.parametrize(("front", "rule"), ROWS, ids=[f"{f}-{r}" for f, r in ROWS])
async def test_contract(front: str, rule: str) -> None:
    async with rig() as r:
        fe = FRONTS[front](r)
        await fe.setup()
        try:
            await RULES[rule](r, fe)
        finally:
            await asyncio.to_thread(fe.close)


def test_every_rule_of_every_front_end_has_a_row() -> None:
    assert set(RULES) >= {rule for cls in FRONTS.values() for rule in cls.rules}
    assert {"zenoh", "ros2", "fleet"} <= set(FRONTS)
