"""The SDK against a real service (in-process fake robot, real Zenoh on loopback): results, refusals,
stop causes, the lease bound when the user's code raises, loss of the service, the sync portal."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
import pytest_asyncio
from support import free_port, wait_for
from support.zenoh_service import ZenohService, first_zero_after, zenoh_service

import p3dx_rt
from p3dx_rt import Circle, Line, MotionStopped, RobotLost, RobotRefused
from p3dx_rt import schemas as S
from p3dx_rt.safety import ServiceState
from p3dx_rt.sdk import Outcome, Subscription
from p3dx_rt.sdk.models import classify_stop, guard_disabled, guard_hold, guard_status_hold

LEASE_S = 0.6
pytestmark = pytest.mark.asyncio(loop_scope="module")


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def zs() -> AsyncIterator[ZenohService]:
    async with zenoh_service("sdk", lease_s=LEASE_S) as s:
        yield s


@pytest_asyncio.fixture(autouse=True, loop_scope="module")
async def at_rest(zs: ZenohService) -> AsyncIterator[None]:
    """Each test starts from a robot at rest, IDLE or READY, nothing latched, and the service's
    trajectory-build rate bucket refilled (it allows 2/s, burst 4)."""
    t_end = time.monotonic() + 3
    while zs.bridge.trajectory_builds_available < 2 and time.monotonic() < t_end:
        await asyncio.sleep(0.02)
    yield
    svc = zs.svc
    if svc.state is ServiceState.RUNNING:
        svc.stop()
    t_end = time.monotonic() + 5
    while svc.state is ServiceState.STOPPING and time.monotonic() < t_end:
        await asyncio.sleep(0.05)
    if svc.state in (ServiceState.ESTOP, ServiceState.FAULT):
        while time.monotonic() < t_end:
            try:
                svc.reset()
                break
            except Exception:  # noqa: BLE001 - not at rest yet
                await asyncio.sleep(0.05)


def pose_now(robot: p3dx_rt.Robot) -> tuple[float, float, float]:
    tel = robot.latest_telemetry
    pose = None if tel is None else tel.pose
    return (0.0, 0.0, 0.0) if pose is None else (pose.x, pose.y, pose.theta)


def line_here(robot: p3dx_rt.Robot, length: float = 0.3, speed: float = 0.3) -> Line:
    x, y, th = pose_now(robot)
    return Line(start_x=x, start_y=y, heading=th, speed=speed, length=length)


def circle_here(robot: p3dx_rt.Robot, radius: float = 0.4) -> Circle:
    x, y, th = pose_now(robot)
    return Circle(
        center_x=x - radius * math.sin(th),
        center_y=y + radius * math.cos(th),
        radius=radius,
        omega=0.3,
        phase=math.remainder(th - math.pi / 2, 2 * math.pi),
    )


async def wait_telemetry(robot: p3dx_rt.Robot) -> None:
    t_end = time.monotonic() + 3
    while robot.latest_telemetry is None:
        assert time.monotonic() < t_end, "no telemetry"
        await asyncio.sleep(0.02)


async def test_a_line_finishes_with_its_errors(zs: ZenohService) -> None:
    async with p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as robot:
        await wait_telemetry(robot)
        st = await robot.status()
        assert st.robot_id == zs.name and st.state in ("IDLE", "READY")
        run = await robot.start(line_here(robot))
        samples = []
        async for tel in run.telemetry():
            samples.append(tel)
        res = await run.wait(timeout=15)
    assert res.outcome is Outcome.FINISHED and res.ok, res
    assert res.reason.startswith("trajectory finished")
    assert samples and all(s.robot_id == zs.name for s in samples)
    assert res.rms_position_error_m is not None and res.max_position_error_m is not None
    assert 0 <= res.rms_position_error_m <= res.max_position_error_m < 0.1
    assert 1.0 < res.duration_s < 15
    assert (await run.wait()).duration_s == res.duration_s  # the run's length, not the time until asked


async def test_refusal_names_the_owner_and_changes_nothing(zs: ZenohService) -> None:
    async with (
        p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as alice,
        p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="bob") as bob,
    ):
        await wait_telemetry(alice)
        run = await alice.start(circle_here(alice))
        with pytest.raises(RobotRefused) as exc:
            await bob.start(circle_here(bob), arm=False)
        assert exc.value.owner == "alice" and "alice" in exc.value.reason
        assert exc.value.code == "not_owner"
        assert not run.done and zs.svc.state is ServiceState.RUNNING
        res = await run.cancel()
    assert res.outcome is Outcome.STOPPED


async def test_refusals_carry_their_code_and_owner_as_fields_over_zenoh(zs: ZenohService) -> None:
    """While alice runs: bob's start and teleop are `not_owner`, a second session under alice's name
    is `name_taken`, a forged lease is `lease_mismatch`; each names alice in the reply's own `owner`
    field (the SDK reads no text). The raw `reply_err` keeps its old fields beside the new ones and
    says which session answered."""
    async with (
        p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as alice,
        p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="bob") as bob,
    ):
        await wait_telemetry(alice)
        run = await alice.start(circle_here(alice))
        with pytest.raises(RobotRefused) as start:
            await bob.start(circle_here(bob), arm=False)
        with pytest.raises(RobotRefused) as teleop:
            async with bob.teleop(arm=False) as t:
                await t.send(0.1, 0.0)
        # the name is checked after the (rate-limited) build: wait for one
        await wait_for(lambda: zs.bridge.trajectory_builds_available >= 1, timeout=3)
        async with p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as alice2:
            with pytest.raises(RobotRefused) as taken:
                await alice2.start(circle_here(alice2), arm=False)
        assert (start.value.code, start.value.owner) == ("not_owner", "alice")
        assert (teleop.value.code, teleop.value.owner) == ("not_owner", "alice")
        assert (taken.value.code, taken.value.owner) == ("name_taken", "alice")

        forged = await asyncio.to_thread(bob.remote.command, "heartbeat", owner="bob", lease="0" * 32, seq=1)
        assert forged is not None and not forged.ok
        assert {"ok", "command", "reason", "errors"} <= set(forged.body)  # the old fields stay
        assert (forged.body["code"], forged.body["owner"]) == ("lease_mismatch", "alice")
        assert forged.replier == (await bob.status_dict())["served_by"]["zid"]
        assert not run.done and zs.svc.state is ServiceState.RUNNING  # nothing changed
        res = await run.cancel()
    assert res.outcome is Outcome.STOPPED


async def test_another_clients_stop_is_preemption(zs: ZenohService) -> None:
    async with (
        p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as alice,
        p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="bob") as bob,
    ):
        await wait_telemetry(alice)
        run = await alice.start(circle_here(alice))
        await bob.stop()
        res = await run.wait(timeout=5)
        assert res.outcome is Outcome.PREEMPTED
        with pytest.raises(MotionStopped) as exc:
            res.raise_for_outcome()
        assert exc.value.outcome == "preempted"


async def test_an_estop_says_who_sent_it(zs: ZenohService) -> None:
    async with (
        p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as alice,
        p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="bob") as bob,
    ):
        await wait_telemetry(alice)
        run = await alice.start(circle_here(alice))
        assert await bob.estop("bob-panel") == "ESTOP"
        res = await run.wait(timeout=5)
        assert res.outcome is Outcome.ESTOPPED and "bob-panel" in res.reason
        with pytest.raises(RobotRefused) as refused:  # the default policy: only who latched it resets it
            await alice.reset()
        assert "latched by zenoh 'bob'" in refused.value.reason
        assert (refused.value.code, refused.value.owner) == ("not_latcher", "bob")
        with pytest.raises(RobotRefused) as latched:
            await alice.arm()
        assert (latched.value.code, latched.value.owner) == ("estop_latched", None)
        await wait_for(zs.svc.safety.at_rest, timeout=5)  # a reset needs rest_hold_s of standing still
        await bob.reset()


async def test_a_frozen_client_is_stopped_by_the_deadman(zs: ZenohService) -> None:
    async with p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as robot:
        await wait_telemetry(robot)
        run = await robot.start(circle_here(robot))
        assert run._hb is not None
        run._hb.cancel()  # the heartbeat stops, as in a frozen process
        res = await run.wait(timeout=5)
    assert res.outcome is Outcome.DEADMAN and "lease expired" in res.reason


async def test_an_exception_inside_connect_stops_the_robot_on_the_wire(zs: ZenohService) -> None:
    """The user's program raises mid-run: the robot gets VEL 0 within the lease bound."""
    t_raise = 0.0
    with pytest.raises(ZeroDivisionError):
        async with p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as robot:
            await wait_telemetry(robot)
            await robot.start(circle_here(robot))
            await wait_for(lambda: not zs.robot.standing_still, timeout=5)  # it moves
            t_raise = time.monotonic()
            _ = 1 / 0
    t_end = time.monotonic() + LEASE_S + 1
    while first_zero_after(zs.robot, t_raise) is None and time.monotonic() < t_end:
        await asyncio.sleep(0.01)
    t0 = first_zero_after(zs.robot, t_raise)
    assert t0 is not None and t0 - t_raise < LEASE_S, t0


USER_PROGRAM = """
import asyncio, math, sys
import p3dx_rt

async def main(robot_id, ep, mode):
    async with p3dx_rt.connect(robot=robot_id, connect=ep, owner="prog") as robot:
        p = (await robot.status()).service["pose"]
        r = 0.4
        spec = p3dx_rt.Circle(center_x=p["x"] - r * math.sin(p["theta"]), center_y=p["y"] + r * math.cos(p["theta"]),
                              radius=r, omega=0.3, phase=math.remainder(p["theta"] - math.pi / 2, 2 * math.pi))
        await robot.start(spec)
        async for tel in robot.telemetry():
            if tel.velocity is not None and tel.velocity.v > 0.02:
                break
        print("moving", flush=True)
        if mode == "raise":
            raise RuntimeError("the user's bug")
        await asyncio.sleep(60)

asyncio.run(main(*sys.argv[1:]))
"""


@pytest.mark.parametrize("mode", ["raise", "kill"])
async def test_a_user_program_that_raises_or_dies_leaves_the_robot_stopped(zs: ZenohService, mode: str) -> None:
    """Its own process: an uncaught exception inside `connect`, or SIGKILL; VEL 0 within the lease."""
    import sys

    await wait_telemetry_ok(zs)
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-c",
        USER_PROGRAM,
        zs.name,
        zs.ep,
        mode,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    assert proc.stdout is not None
    line = await asyncio.wait_for(proc.stdout.readline(), 20)
    assert line.strip() == b"moving", (line, await proc.stderr.read() if proc.stderr else b"")
    t_event = time.monotonic()
    assert not zs.robot.standing_still
    if mode == "kill":
        proc.kill()
    rc = await asyncio.wait_for(proc.wait(), 10)
    assert rc != 0
    t_end = time.monotonic() + LEASE_S + 1
    while first_zero_after(zs.robot, t_event) is None and time.monotonic() < t_end:
        await asyncio.sleep(0.01)
    t0 = first_zero_after(zs.robot, t_event)
    assert t0 is not None and t0 - t_event < LEASE_S + 0.2, (t0, t_event)  # the lease bound, plus one tick


async def wait_telemetry_ok(zs: ZenohService) -> None:
    t_end = time.monotonic() + 5
    while zs.svc.state not in (ServiceState.IDLE, ServiceState.READY) and time.monotonic() < t_end:
        await asyncio.sleep(0.02)


async def test_teleop_moves_and_stops_when_the_block_ends(zs: ZenohService) -> None:
    async with p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as robot:
        await wait_telemetry(robot)
        x0 = zs.robot.true_pose
        async with robot.teleop() as t:
            for _ in range(10):
                await t.send(0.2, 0.0)
                await asyncio.sleep(0.1)
            assert t.hold is None
            t_leave = time.monotonic()
        t_end = time.monotonic() + 2
        while first_zero_after(zs.robot, t_leave) is None and time.monotonic() < t_end:
            await asyncio.sleep(0.01)
        assert first_zero_after(zs.robot, t_leave) is not None
        assert math.hypot(zs.robot.true_pose[0] - x0[0], zs.robot.true_pose[1] - x0[1]) > 0.05


async def test_teleop_after_a_stop_raises_with_the_cause(zs: ZenohService) -> None:
    async with (
        p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as alice,
        p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="bob") as bob,
    ):
        await wait_telemetry(alice)
        async with alice.teleop() as t:
            await t.send(0.1, 0.0)
            await bob.estop("bob-panel")
            t_end = time.monotonic() + 3
            while not t.done and time.monotonic() < t_end:
                await asyncio.sleep(0.02)
            with pytest.raises(MotionStopped) as exc:
                await t.send(0.1, 0.0)
            assert exc.value.outcome == "estopped" and "bob-panel" in exc.value.cause
        # a reset is refused until the robot has stood still for rest_hold_s: on a loaded machine
        # the estop can land after it began to move (the refusal is test_zenoh_bridge's to check)
        await wait_for(lambda: zs.svc.safety.at_rest(), timeout=5)
        await bob.reset()


async def test_bad_specs_and_setpoints_are_refused_before_sending(zs: ZenohService) -> None:
    async with p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as robot:
        before = zs.svc.state
        for bad in ({"type": "circle", "radius": -1.0}, {"type": "warp"}, {"type": "line", "speed": float("nan")}):
            with pytest.raises(ValueError):
                await robot.start(bad)
        assert zs.svc.state is before  # not even armed
        async with robot.teleop() as t:
            await t.send(0.1, 0.0)
            for v, w in ((float("nan"), 0.0), (5.0, 0.0), (0.0, 1e9)):
                with pytest.raises(ValueError, match="refused before sending"):
                    await t.send(v, w)
            await t.send(0.1, 0.0)  # the stream goes on
            assert not t.done


async def test_events_and_odometry_are_typed(zs: ZenohService) -> None:
    async with p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as robot:
        odo = robot.odometry()
        o = await asyncio.wait_for(odo.__anext__(), 3)
        assert o.robot_id == zs.name and isinstance(o.pose.x, float)
        odo.close()
        async with robot.events() as ev:
            with pytest.raises(RobotRefused):
                await robot.reset()  # refused at rest in IDLE/READY: the service says so in an event too
            e = await asyncio.wait_for(ev.__anext__(), 3)
            assert e.kind == "rejected"


async def test_a_sample_that_is_not_its_keys_message_changes_nothing(zs: ZenohService) -> None:
    """Every sample is parsed once, on arrival, into its schema model; one that is not (not JSON,
    a field missing, a forged stop without robot id or time) is counted in `invalid` and used for
    nothing: it neither sets the state, nor ends the motion, nor reaches a subscription, nor keeps
    a hand-off slot. (Before, the raw dict set `state` and a forged RUNNING -> ESTOP ended the run.)"""
    from p3dx_rt.services.remote.client import open_session

    session = await asyncio.to_thread(open_session, None, [zs.ep])
    try:
        async with p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as robot:
            await wait_telemetry(robot)
            run = await robot.start(line_here(robot, length=1.0, speed=0.2))
            sub = robot.telemetry()
            base, prefix = robot.invalid, f"p3dx/{zs.name}"
            forged = [
                ("state", b'{"state": "ESTOP", "previous": "RUNNING", "reason": "e-stop from nobody"}'),
                ("telemetry", b'{"state": "FAULT", "seq": 1}'),
                ("telemetry", b"{not json"),
                ("events", b'{"kind": "estop", "message": "forged", "t": "soon"}'),
            ]
            for kind, data in forged:
                session.put(f"{prefix}/{kind}", data)
            await wait_for(lambda: robot.invalid - base == len(forged), timeout=3)
            seq = robot.latest_telemetry.seq if robot.latest_telemetry else 0
            await wait_for(lambda: robot.latest_telemetry is not None and robot.latest_telemetry.seq > seq, timeout=3)
            assert not run.done and robot.state == "RUNNING", (run.outcome, run.reason)
            assert not any(e.message == "forged" for e in robot.last_events)
            assert robot._pending == dict.fromkeys(robot._pending, 0) or max(robot._pending.values()) <= 2
            got = [sub._q.popleft() for _ in range(len(sub._q))]
            assert got and all(isinstance(m, S.Telemetry) and m.robot_id == zs.name for m in got)
            tel = robot.latest_telemetry
            assert tel is not None and tel.state == "RUNNING" and tel.heading_error_rad is not None
            res = await run.cancel()
        assert res.outcome is Outcome.STOPPED
    finally:
        await asyncio.to_thread(session.close)


async def test_a_vanished_service_is_robot_lost() -> None:
    async with zenoh_service("sdklost", lease_s=LEASE_S) as s:
        robot_cm = p3dx_rt.connect(robot=s.name, connect=s.ep, owner="alice")
        robot = await robot_cm.__aenter__()
        try:
            await wait_telemetry(robot)
            run = await robot.start(circle_here(robot))
            t_kill = time.monotonic()
            await s.bridge.aclose()  # the service's Zenoh side goes: token, telemetry, answers
            with pytest.raises(RobotLost):
                await run.wait(timeout=5)
            assert time.monotonic() - t_kill < 2.5
        finally:
            await robot_cm.__aexit__(None, None, None)


async def test_nothing_to_connect_to_is_robot_lost() -> None:
    with pytest.raises(RobotLost, match="no answer|cannot open"):
        async with p3dx_rt.connect(robot="nobody", connect=f"tcp/127.0.0.1:{free_port()}", timeout=0.3):
            pass


async def test_bad_arguments_are_refused_before_connecting() -> None:
    for kw in ({"robot": "a/b"}, {"owner": "x y"}, {"timeout": 0.0}):
        with pytest.raises(ValueError):
            async with p3dx_rt.connect(**kw):  # type: ignore[arg-type]
                pass


async def test_a_zenoh_config_file_or_a_bad_one(zs: ZenohService, tmp_path: Path) -> None:
    cfg = tmp_path / "client.json5"
    cfg.write_text('{mode: "client", connect: {endpoints: ["' + zs.ep + '"]}, scouting: {multicast: {enabled: false}}}')
    async with p3dx_rt.connect(robot=zs.name, zenoh_config=cfg, owner="filecfg") as robot:
        assert (await robot.status()).robot_id == zs.name
    bad = tmp_path / "bad.json5"
    bad.write_text("{mode: ")
    with pytest.raises(ValueError):
        async with p3dx_rt.connect(robot=zs.name, zenoh_config=bad):
            pass
    with pytest.raises(ValueError):
        async with p3dx_rt.connect(robot=zs.name, zenoh_config=tmp_path / "missing.json5"):
            pass


async def test_connect_sync_same_api(zs: ZenohService) -> None:
    def script() -> tuple[str, Outcome, list[float]]:
        with p3dx_rt.connect_sync(robot=zs.name, connect=zs.ep, owner="carol") as robot:
            state = robot.status().state
            robot.arm()
            tel = robot.telemetry()
            xs = [next(tel).t for _ in range(3)]
            tel.close()
            p = robot.status().service["pose"]
            run = robot.start(Line(start_x=p["x"], start_y=p["y"], heading=p["theta"], speed=0.2), arm=False)
            res = run.cancel()
            return state, res.outcome, xs

    state, outcome, ts = await asyncio.to_thread(script)
    assert state in ("IDLE", "READY") and outcome is Outcome.STOPPED and ts == sorted(ts)

    def notebook() -> str:
        robot = p3dx_rt.connect_sync(robot=zs.name, connect=zs.ep, owner="nb")  # no `with`
        try:
            return robot.status().state
        finally:
            robot.close()
            robot.close()  # twice is harmless

    assert await asyncio.to_thread(notebook) in ("IDLE", "READY", "STOPPING")


async def test_the_handoff_from_zenoh_threads_is_bounded(zs: ZenohService) -> None:
    """A blocked loop: at most 64 samples per key wait for it; newer ones are dropped and counted."""
    import json

    class _Payload:
        def __init__(self, seq: int) -> None:
            self.data = json.dumps({"kind": "info", "message": f"m{seq}", "robot_id": zs.name, "t": 1.0}).encode()

        def to_bytes(self) -> bytes:
            return self.data

    class _Sample:
        def __init__(self, seq: int) -> None:
            self.payload = _Payload(seq)

    async with p3dx_rt.connect(robot=zs.name, connect=zs.ep, owner="alice") as robot:
        cb = robot._from_zenoh("events")
        async with robot.events() as ev:
            base = robot.dropped_on_handoff
            for k in range(100):  # the loop does not run between these: it is "blocked"
                cb(_Sample(k))  # type: ignore[arg-type]
            assert robot.dropped_on_handoff - base >= 100 - 64
            got = []
            while len(got) < 64:
                e = await asyncio.wait_for(ev.__anext__(), 3)
                if e.message.startswith("m"):
                    got.append(int(e.message[1:]))
            assert got == list(range(64))  # those in flight were kept, the newest dropped
            assert robot._pending["events"] <= 1


async def test_a_full_queue_drops_the_oldest() -> None:
    class _R:
        lost = None
        _subs: dict[str, list[object]] = {"telemetry": []}

    sub: Subscription[int] = Subscription(_R(), "telemetry", int, 3)  # type: ignore[arg-type,type-var]
    for k in range(5):
        sub._push(k)
    assert sub.dropped == 2 and [await sub.__anext__() for _ in range(3)] == [2, 3, 4]


async def test_stop_classification_table() -> None:
    assert classify_stop("trajectory finished", "STOPPING") is Outcome.FINISHED
    assert classify_stop("e-stop from zenoh put (x)", "ESTOP") is Outcome.ESTOPPED
    assert classify_stop("trajectory lease expired: owner 'a'", "STOPPING") is Outcome.DEADMAN
    assert classify_stop("trajectory owner lost", "STOPPING") is Outcome.DEADMAN
    assert classify_stop("operator stop", "STOPPING") is Outcome.PREEMPTED
    assert classify_stop("operator stop", "STOPPING", we_stopped=True) is Outcome.STOPPED
    assert classify_stop("link lost", "FAULT") is Outcome.FAULT
    assert classify_stop("bumper hit: front 2", "STOPPING") is Outcome.STOPPED


async def test_guard_sentences() -> None:
    g = {"enabled": True, "limited": True, "v_max_fwd": 0.0, "reason_fwd": "obstacle", "free_fwd_m": 0.26}
    g |= {"nearest_m": 0.43, "nearest_sonar": 3}
    text = guard_hold(g, 0.5)
    assert text is not None and "ahead" in text and "0.43 m" in text and "sonar 3" in text
    assert guard_hold(g, -0.2) is None  # reversing is not held by what is ahead
    assert guard_hold({**g, "limited": False}, 0.5) is None
    assert guard_disabled({"service": {"config": {"safety": {"collision": {"enabled": False}}}}})
    assert guard_disabled({"safety": {"collision_enabled": False}})
    assert not guard_disabled({"service": {"safety": {"collision": {"enabled": True}}}})
    st = {"service": {"safety": {"collision": {"enabled": True, "front": {"limit_m_s": 0.0, "reason": "obstacle"}}}}}
    assert guard_status_hold(st) == "obstacle ahead"
