"""ArcosClient against the in-process fake robot (fake://) and scripted robots; timers with an injected clock."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import pytest
from support import wait_for
from support.clock import VirtualClock

from p3dx_rt.arcos import commands as C
from p3dx_rt.arcos.framing import StreamParser, frame
from p3dx_rt.arcos.packets import SyncReply, encode_sync_reply
from p3dx_rt.drivers.client import ArcosClient, ClientState
from p3dx_rt.drivers.errors import ArcosConnectionError, ArcosHandshakeError, ArcosProtocolError, ArcosTimeoutError
from p3dx_rt.drivers.fake import Conn, FakeRobot, FakeRobotServer, register, unregister
from p3dx_rt.drivers.transports import PortSpec, Transport, open_transport

pytestmark = pytest.mark.timeout(30)


async def _drained(client: ArcosClient, robot: FakeRobot) -> None:
    """With the robot's SIPs paused: wait until the client has read every SIP it sent."""
    await wait_for(lambda: client.stats_.sips >= robot.sips_sent, timeout=2)


@pytest.fixture
async def robot():
    """A registered in-process fake robot, reachable as fake://bot."""
    server = FakeRobotServer(FakeRobot())
    register("bot", server)
    yield server.robot
    unregister("bot")
    await server.aclose()


def names(robot: FakeRobot) -> list[str]:
    return robot.command_names()


# ---- the normal path -------------------------------------------------------------------------


async def test_connect_identity_config_stream_and_clean_disconnect(robot: FakeRobot) -> None:
    client = ArcosClient("fake://bot")
    async with asyncio.timeout(5):
        await client.connect()
        assert client.state is ClientState.CONNECTED
        assert client.identity is not None and client.identity.subclass == "p3dx-sh"
        assert client.identity.name == "FakeP3DX" and client.identity.robot_class == "Pioneer"
        assert client.units is not None and client.units.dist_conv == 1.0
        assert client.config is not None and client.config.trans_vel_max > 0
        assert "CONFIG received" in client.config_note
        assert robot.streaming and not robot.motors_enabled
        first = await client.wait_for(lambda s: True, 1.0)
        assert not first.motors_enabled
        await client.enable_motors(True)
        assert client.latest is not None and client.latest.motors_enabled
        client.set_velocity(300, 0)
        await client.wait_for(lambda s: s.v > 0.2, 3.0)
        await client.wait_for(lambda s: client.stats()["sips"] >= 10, 3.0)  # a stream, not the first few SIPs
        await client.disconnect()
    assert client.state is ClientState.CLOSED
    tail = names(robot)[-4:]
    assert tail == ["VEL", "RVEL", "ENABLE", "CLOSE"]
    assert robot.received_commands[-2][1].int_arg == 0  # ENABLE 0
    assert robot.conn is Conn.WAIT and not robot.connected
    s = client.stats()
    assert s["sips"] >= 10 and s["parser"]["bad_checksums"] == 0
    assert 7 <= s["sip_rate_hz"] <= 13


async def test_second_connect_after_disconnect_works(robot: FakeRobot) -> None:
    for _ in range(2):
        client = ArcosClient("fake://bot")
        async with asyncio.timeout(5):
            await client.connect()
            await client.wait_for(lambda s: True, 1.0)
            await client.disconnect()
    assert robot.sessions == 2


async def test_states_iterator_in_order_and_ends_on_disconnect(robot: FakeRobot) -> None:
    client = ArcosClient("fake://bot")
    seen: list[int] = []
    cb: list[int] = []
    client.on_state.append(lambda s: cb.append(s.seq))
    async with asyncio.timeout(5):
        await client.connect()

        async def consume() -> None:
            async for st in client.states():
                seen.append(st.seq)
                if len(seen) == 5:
                    await client.disconnect()

        await consume()
    # the loop ended by itself after disconnect (SIPs that arrived while closing may still come out)
    assert 5 <= len(seen) <= 8
    assert seen == list(range(seen[0], seen[0] + len(seen)))
    assert set(seen) <= set(cb)


async def test_estop_is_on_the_wire_when_the_call_returns(robot: FakeRobot) -> None:
    client = ArcosClient("fake://bot")
    async with asyncio.timeout(5):
        await client.connect()
        await client.enable_motors()
        client.set_velocity(400, 0)
        await client.wait_for(lambda s: s.v > 0.05, 2.0)
        client.estop()
        assert names(robot)[-1] == "E_STOP"  # no await in between
        assert robot.estop_hold
        n = len(robot.received_commands)
        await asyncio.sleep(1.1)  # two keep-alive periods
        after = [c for _, c in list(robot.received_commands)[n:] if c.cmd in (C.Cmd.VEL, C.Cmd.RVEL)]
        assert len(after) >= 2 and all(c.int_arg == 0 for c in after)  # refreshes zero, never the old 400
        await client.disconnect()


# ---- handshake edge cases ------------------------------------------------------------------


def factory_with(prepare: Callable[[FakeRobot, float], None]):
    async def factory(url, *, on_bytes, on_lost):
        tr = await open_transport(url, on_bytes=on_bytes, on_lost=on_lost)
        robot: FakeRobot = tr.robot  # type: ignore[attr-defined]
        prepare(robot, robot.clock())
        return tr

    return factory


async def test_robot_still_open_from_earlier_session_gets_close_and_retry(robot: FakeRobot) -> None:
    def still_open(r: FakeRobot, now: float) -> None:
        # the previous client died without CLOSE: the robot is OPEN and streaming
        for n in range(3):
            r.feed(C.sync(n), now)
        r.feed(C.open_(1), now)
        assert r.streaming

    async def factory(url, *, on_bytes, on_lost):
        tr = await factory_with(still_open)(url, on_bytes=on_bytes, on_lost=on_lost)
        await asyncio.sleep(0.35)  # SIPs are queued before the client says anything
        return tr

    client = ArcosClient("fake://bot", transport_factory=factory, close_quiet_s=0.15)
    async with asyncio.timeout(8):
        await client.connect()
    assert client.stats_.handshake_closes >= 1
    assert any("still open" in line for line in client.handshake_log)
    assert "CLOSE" in names(robot) and robot.sessions == 2
    await client.disconnect()


async def test_lost_echo_restarts_at_sync0(robot: FakeRobot) -> None:
    robot.faults.drop_sync_replies = 1
    client = ArcosClient("fake://bot", step_timeout_s=0.2)
    async with asyncio.timeout(5):
        await client.connect()
    assert client.handshake_log[0].startswith("no reply to SYNC0")
    assert client.stats_.handshake_attempts == 4
    await client.disconnect()


async def test_junk_before_the_first_echo_is_tolerated(robot: FakeRobot) -> None:
    robot.faults.junk_before_reply = b"\x00\xff\xfa\x13garbage\xfa\xfb"
    client = ArcosClient("fake://bot")
    async with asyncio.timeout(5):
        await client.connect()
    assert client.stats()["parser"]["junk_bytes"] >= 12
    assert client.stats_.handshake_attempts == 3
    await client.disconnect()


async def test_bad_checksums_mid_stream_are_counted_and_the_stream_continues(robot: FakeRobot) -> None:
    robot.faults.corrupt_sip_every = 3
    client = ArcosClient("fake://bot")
    async with asyncio.timeout(5):
        await client.connect()
        await client.wait_for(
            lambda _: client.stats()["parser"]["bad_checksums"] >= 2 and client.stats()["sips"] >= 5, 3.0
        )
        assert client.connected
        await client.disconnect()


class ScriptedTransport(Transport):
    """A robot made of one reply function (body -> reply bytes), for protocol violations."""

    kind = "fake"

    def __init__(self, reply: Callable[[int, bytes], bytes], on_bytes, on_lost) -> None:
        super().__init__(PortSpec("fake", "scripted://"), on_bytes, on_lost)
        self.reply = reply
        self.parser = StreamParser(known_types=None)
        self.sent: list[int] = []

    def _write(self, data: bytes) -> None:
        for f in self.parser.feed(data):
            self.sent.append(f.type)
            out = self.reply(f.type, f.data)
            if out:
                asyncio.get_running_loop().call_soon(self._deliver, out)

    def _close(self) -> None:
        asyncio.get_running_loop().call_soon(self._lost, None)


def scripted(reply: Callable[[int, bytes], bytes]):
    made: list[ScriptedTransport] = []

    async def factory(url, *, on_bytes, on_lost):
        tr = ScriptedTransport(reply, on_bytes, on_lost)
        made.append(tr)
        return tr

    return factory, made


async def test_silent_robot_gives_handshake_error_saying_so() -> None:
    factory, made = scripted(lambda t, d: b"")
    client = ArcosClient("scripted://", transport_factory=factory, step_timeout_s=0.05, max_silent=3)
    with pytest.raises(ArcosHandshakeError, match="silent.*3 SYNC packets"):
        async with asyncio.timeout(3):
            await client.connect()
    assert client.state is ClientState.CLOSED and made[0].closed


async def test_wrong_echo_restarts_and_gives_up_after_bounded_attempts() -> None:
    factory, made = scripted(lambda t, d: frame(b"\x00"))  # always answers like SYNC0
    client = ArcosClient("scripted://", transport_factory=factory, max_attempts=7)
    with pytest.raises(ArcosHandshakeError, match="instead of the SYNC1 echo"):
        async with asyncio.timeout(3):
            await client.connect()
    assert made[0].sent == [0, 1, 0, 1, 0, 1, 0]  # restart at SYNC0 after every mismatch


async def test_unknown_subclass_is_a_protocol_error() -> None:
    def reply(t: int, d: bytes) -> bytes:
        if t in (0, 1) and not d:
            return frame(bytes((t,)))
        if t == 2 and not d:
            return encode_sync_reply(SyncReply("Amy", "Pioneer", "amigo"))
        return b""

    factory, _ = scripted(reply)
    client = ArcosClient("scripted://", transport_factory=factory)
    with pytest.raises(ArcosProtocolError, match="amigo"):
        async with asyncio.timeout(3):
            await client.connect()


async def test_missing_config_is_tolerated_and_reported_or_required() -> None:
    client = ArcosClient("fake://?config=0", config_timeout_s=0.3, config_retry_s=0.1)
    async with asyncio.timeout(5):
        await client.connect()
        assert client.config is None and "no CONFIG packet within 0.3 s" in client.config_note
        assert client.transport.robot.command_names().count("CONFIG") == 3  # type: ignore[union-attr]
        assert client.sip_cycle_s == 0.1
        await client.disconnect()
    strict = ArcosClient("fake://?config=0", config_timeout_s=0.2, require_config=True)
    with pytest.raises(ArcosTimeoutError, match="no CONFIG"):
        async with asyncio.timeout(5):
            await strict.connect()


async def test_enable_timeout_when_motors_refuse(robot: FakeRobot) -> None:
    client = ArcosClient("fake://bot", confirm_timeout_s=0.3)
    async with asyncio.timeout(5):
        await client.connect()
        robot._handle_open = lambda cmd, now: b""  # type: ignore[method-assign]  # a robot ignoring ENABLE
        with pytest.raises(ArcosTimeoutError, match="motors did not turn on"):
            await client.enable_motors(True)
        await client.disconnect()


# ---- timers with an injected clock -------------------------------------------------------------


async def test_link_loss_after_three_sip_cycles_injected_clock(robot: FakeRobot) -> None:
    clock = VirtualClock(1000.0)
    client = ArcosClient("fake://bot", clock=clock)
    lost: list[Exception] = []
    client.on_link_lost.append(lost.append)
    async with asyncio.timeout(5):
        await client.connect()
        await client.wait_for(lambda s: True, 1.0)
        robot.faults.sips_paused = True
        await _drained(client, robot)  # every SIP in flight has arrived
        t_last = client._last_sip_t  # noqa: SLF001 - the reference instant
        clock.t = t_last + 0.299
        client.check_timers()
        assert client.connected and not lost
        clock.t = t_last + 0.301
        client.check_timers()
    assert client.state is ClientState.LOST and client.link_lost.is_set()
    assert len(lost) == 1 and "no SIP for 0.301 s (3 SIP cycles of 100 ms)" in str(lost[0])
    with pytest.raises(ArcosConnectionError, match="link lost"):
        async for _ in client.states():
            pass
    with pytest.raises(ArcosConnectionError):
        client.set_velocity(100, 0)


async def test_link_loss_cycles_configurable(robot: FakeRobot) -> None:
    clock = VirtualClock(1000.0)
    client = ArcosClient("fake://bot", clock=clock, sip_timeout_cycles=5)
    async with asyncio.timeout(5):
        await client.connect()
        robot.faults.sips_paused = True
        await _drained(client, robot)  # every SIP in flight has arrived
        t_last = client._last_sip_t  # noqa: SLF001
        clock.t = t_last + 0.45
        client.check_timers()
        assert client.connected
        clock.t = t_last + 0.51
        client.check_timers()
        assert client.state is ClientState.LOST


async def test_keepalive_pulses_when_idle_and_refreshes_motion(robot: FakeRobot) -> None:
    clock = VirtualClock(1000.0)
    # link loss is kept out of this test: the frozen clock makes real SIPs look old
    client = ArcosClient("fake://bot", clock=clock, timer_period_s=0.05, sip_timeout_cycles=10_000)
    async with asyncio.timeout(5):
        await client.connect()
        n0 = len(robot.received_commands)
        t0 = client._last_tx  # noqa: SLF001
        clock.t = t0 + 0.40
        client.check_timers()
        assert len(robot.received_commands) == n0  # not yet
        clock.t = t0 + 0.46
        client.check_timers()
        assert names(robot)[-1] == "PULSE" and client.stats_.pulses_sent == 1
        await client.enable_motors()
        client.set_velocity(150, -10)
        clock.t += 0.46
        client.check_timers()
        assert names(robot)[-2:] == ["VEL", "RVEL"]
        assert robot.received_commands[-1][1].int_arg == -10
        assert client.stats_.motion_refreshes == 1 and client.stats_.pulses_sent == 1
        client.set_wheels(-100, 100)
        clock.t += 0.46
        client.check_timers()
        assert names(robot)[-1] == "VEL2"
        await client.disconnect()


def test_next_timer_at_is_the_earliest_of_sip_timeout_and_keepalive() -> None:
    client = ArcosClient("fake://bot", keepalive_s=0.5, sip_timeout_cycles=3)
    client._last_sip_t, client._last_tx = 10.0, 10.2  # noqa: SLF001
    assert client.next_timer_at() == pytest.approx(10.3)  # 3 SIP cycles of 100 ms
    client._last_sip_t = 10.45  # noqa: SLF001
    assert client.next_timer_at() == pytest.approx(10.2 + 0.5 - 0.05)  # a PULSE on a silent link
    client._motion, client._last_motion_tx = ("vel", 100, 0), 10.1  # noqa: SLF001
    assert client.next_timer_at() == pytest.approx(10.1 + 0.45)  # the motion refresh, from its own send


async def test_timer_task_wakes_when_something_is_due_not_twenty_times_a_second(robot: FakeRobot) -> None:
    """Commanding every 100 ms, the keep-alive never falls due; the timer then wakes about every
    0.4 s (the next possible refresh), and still refreshes motion and detects a silent robot."""
    client = ArcosClient("fake://bot")
    checks = 0
    real = client.check_timers

    def counting(now: float | None = None) -> None:
        nonlocal checks
        checks += 1
        real(now)

    client.check_timers = counting  # type: ignore[method-assign]
    async with asyncio.timeout(10):
        await client.connect()
        await client.enable_motors()
        c0, t0 = checks, asyncio.get_running_loop().time()
        for _ in range(15):
            client.set_velocity(100, 0)
            await asyncio.sleep(0.1)
        elapsed = asyncio.get_running_loop().time() - t0  # 1.5 s, longer on a loaded machine
        assert checks - c0 <= elapsed / 0.4 + 3, (checks - c0, elapsed)  # a 20 Hz poll: 20 per second
        assert client.stats_.motion_refreshes == 0
        # the host goes quiet: the refresh still goes out before the keep-alive period ends
        refreshes = client.stats_.motion_refreshes
        await asyncio.sleep(0.6)
        assert client.stats_.motion_refreshes == refreshes + 1
        assert client.stats_.max_tx_gap_s < client.keepalive_s
        # the robot goes quiet: the link is declared lost at its timeout (slack for a loaded machine)
        robot.faults.sips_paused = True
        t0 = client._last_sip_t  # noqa: SLF001
        await client.link_lost.wait()
        assert client.clock() - t0 < client.sip_timeout_s + 0.1
    await client.disconnect()


async def test_reset_packet_and_transport_loss_drop_the_link(robot: FakeRobot) -> None:
    client = ArcosClient("fake://bot")
    async with asyncio.timeout(5):
        await client.connect()
        client.transport._deliver(frame(b"\xff"))  # type: ignore[union-attr]  # noqa: SLF001
    assert client.state is ClientState.LOST and "controller-reset packet (type 0xff)" in str(client.lost_error)
    assert client.stats_.reset_packets == 1
    client2 = ArcosClient("fake://bot")
    async with asyncio.timeout(5):
        await client2.connect()
        client2.transport._lost(OSError("cable pulled"))  # type: ignore[union-attr]  # noqa: SLF001
    assert client2.state is ClientState.LOST and "cable pulled" in str(client2.lost_error)


def test_constructor_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError, match="sip_timeout_cycles"):
        ArcosClient("fake://", sip_timeout_cycles=0)
    with pytest.raises(ValueError, match="keepalive_s"):
        ArcosClient("fake://", keepalive_s=0)
    with pytest.raises(ValueError, match="hostbaud"):
        ArcosClient("fake://", hostbaud=12345)


async def test_bad_url_is_a_value_error_and_changes_nothing() -> None:
    client = ArcosClient("nonsense")
    with pytest.raises(ValueError, match="no scheme"):
        await client.connect()
    assert client.state is ClientState.CLOSED and client.transport is None


# ---- SIP plausibility ------------------------------------------------------------------------------


async def test_checksum_valid_forged_sip_is_refused_and_a_real_jump_is_absorbed(robot: FakeRobot) -> None:
    from p3dx_rt.arcos.packets import SIP_MOVING, Sip, encode_sip

    clock = VirtualClock(1000.0)
    client = ArcosClient("fake://bot", clock=clock, sip_timeout_cycles=10_000)
    async with asyncio.timeout(5):
        await client.connect()
        robot.faults.sips_paused = True
        await _drained(client, robot)  # every SIP in flight has arrived
    deliver = client.transport._deliver  # type: ignore[union-attr]  # noqa: SLF001

    def sip(x: int, y: int = 0, th: int = 0) -> None:
        clock.t += 0.1
        deliver(encode_sip(Sip(type=SIP_MOVING, xpos=x, ypos=y, thpos=th, l_vel=100, r_vel=100, battery=130, flags=1)))

    for x in (0, 10, 20):
        sip(x)
    assert client.latest.x == pytest.approx(0.020)
    sip(30 + 1024, -1024)  # two compensating byte errors: a 1.4 m jump
    assert client.latest.x == pytest.approx(0.020) and client.stats_.implausible_sips == 1
    sip(40)
    assert client.latest.x == pytest.approx(0.040) and client.latest.y == 0.0
    # a real discontinuity (SETO / simulator reset): three consistent SIPs elsewhere -> accepted,
    # the published pose continues from where the robot was instead of jumping
    sip(2000, 0, 1024)
    sip(2010, 0, 1024)
    assert client.latest.x == pytest.approx(0.040)
    sip(2020, 0, 1024)
    assert client.stats_.pose_rebases == 1 and client.stats_.implausible_sips == 1
    assert client.latest.x == pytest.approx(0.040, abs=1e-9) and client.latest.theta == pytest.approx(0.0, abs=1e-9)
    sip(2020, 10, 1024)  # +10 mm along the robot's y axis = its heading now
    assert client.latest.x == pytest.approx(0.050, abs=1e-6) and client.latest.y == pytest.approx(0.0, abs=1e-6)
    sip(2020, 20, 1024)
    wild = Sip(type=SIP_MOVING, xpos=2020, ypos=20, thpos=1024, l_vel=9000, r_vel=9000, battery=130, flags=1)
    clock.t += 0.1
    deliver(encode_sip(wild))  # wheel speed beyond any P3-DX
    assert client.stats_.implausible_sips == 2
    await client.disconnect()


async def test_plausibility_check_can_be_switched_off(robot: FakeRobot) -> None:
    from p3dx_rt.arcos.packets import SIP_MOVING, Sip, encode_sip

    client = ArcosClient("fake://bot", plausibility=False)
    async with asyncio.timeout(5):
        await client.connect()
        robot.faults.sips_paused = True
        await _drained(client, robot)  # every SIP in flight has arrived
    client.transport._deliver(encode_sip(Sip(type=SIP_MOVING, xpos=2000, battery=130, flags=1)))  # type: ignore[union-attr]  # noqa: SLF001,E501
    assert client.latest.x == pytest.approx(2.0) and client.stats_.implausible_sips == 0
    await client.disconnect()


# ---- absurd SIPs: one clear fault, then a resync -------------------------------------------------


async def test_absurd_sips_fault_the_link_once_with_one_warning_and_a_reconnect_resyncs(
    robot: FakeRobot, caplog: pytest.LogCaptureFixture
) -> None:
    import logging

    from p3dx_rt.arcos.packets import SIP_MOVING, Sip, encode_sip

    clock = VirtualClock(1000.0)
    client = ArcosClient("fake://bot", clock=clock, sip_timeout_cycles=10_000)
    async with asyncio.timeout(5):
        await client.connect()
        robot.faults.sips_paused = True
        await _drained(client, robot)  # every SIP in flight has arrived
    deliver = client.transport._deliver  # type: ignore[union-attr]  # noqa: SLF001
    before = client.latest
    lost: list[ArcosConnectionError] = []
    client.on_link_lost.append(lost.append)
    caplog.set_level(logging.INFO, logger="p3dx_rt.client")
    for i in range(50):  # the robot keeps sending it, 10 Hz
        clock.t += 0.1
        deliver(encode_sip(Sip(type=SIP_MOVING, xpos=10 * i, l_vel=32767, r_vel=32767, battery=130, flags=1)))
    assert client.latest is before  # never published
    assert client.state is ClientState.LOST and len(lost) == 1 and client.stats_.implausible_faults == 1
    msg = str(lost[0])
    assert "5 implausible SIPs in a row" in msg and "32767" in msg and "resynchronising" in msg
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "implausible" in warnings[0].getMessage()
    await client.disconnect()
    robot.faults.sips_paused = False
    again = ArcosClient("fake://bot")  # the resync: a fresh handshake, plausible SIPs again
    async with asyncio.timeout(5):
        await again.connect()
        st = await again.wait_for(lambda s: True, 1.0)
    assert st is not None and again.stats_.implausible_sips == 0
    await again.disconnect()


async def test_an_absurd_first_sip_is_refused_and_a_lone_one_does_not_fault(robot: FakeRobot) -> None:
    from p3dx_rt.arcos.packets import SIP_MOVING, Sip, encode_sip

    clock = VirtualClock(1000.0)
    client = ArcosClient("fake://bot", clock=clock, sip_timeout_cycles=10_000)
    async with asyncio.timeout(5):
        await client.connect()
        robot.faults.sips_paused = True
        await _drained(client, robot)  # every SIP in flight has arrived
    deliver = client.transport._deliver  # type: ignore[union-attr]  # noqa: SLF001
    assert client._plaus is not None  # noqa: SLF001
    client._plaus.forget()  # noqa: SLF001 - as if this were the first SIP
    client.latest = None
    for i in range(40):  # every other SIP absurd: refused, never a fault
        clock.t += 0.1
        wild = i % 2 == 0
        deliver(encode_sip(Sip(type=SIP_MOVING, xpos=i, l_vel=-32768 if wild else 0, r_vel=0, battery=130, flags=1)))
        if i == 0:
            assert client.latest is None
    assert client.state is ClientState.CONNECTED and client.stats_.implausible_sips == 20
    assert client.latest is not None and client.latest.v == 0.0
    await client.disconnect()


# ---- a flood of bytes costs bounded work ----------------------------------------------------------


async def test_a_byte_flood_ends_the_link_once_and_stops_parsing(robot: FakeRobot) -> None:
    clock = VirtualClock(1000.0)
    client = ArcosClient("fake://bot", clock=clock, sip_timeout_cycles=10_000, max_rx_bytes_s=16384)
    async with asyncio.timeout(5):
        await client.connect()
        robot.faults.sips_paused = True
        await _drained(client, robot)  # every SIP in flight has arrived
    deliver = client.transport._deliver  # type: ignore[union-attr]  # noqa: SLF001
    junk = bytes(range(256)) * 16  # 4 KB, FA FB headers included
    for _ in range(3):  # 12 KB per second for 3 s: under the limit
        for _ in range(3):
            deliver(junk)
        clock.t += 1.0
    assert client.state is ClientState.CONNECTED
    parsed = client._parser.stats.junk_bytes  # noqa: SLF001
    for _ in range(5):  # 20 KB within one second: over it
        deliver(junk)
    assert client.state is ClientState.LOST and client.stats_.rx_floods == 1
    assert "link flooded" in str(client.lost_error) and "16384" in str(client.lost_error)
    after = client._parser.stats.junk_bytes  # noqa: SLF001
    assert after - parsed <= 4 * len(junk)  # the chunk that tripped the limit was not parsed
    client._on_bytes(junk * 100)  # noqa: SLF001 - late bytes after the fault: ignored
    assert client._parser.stats.junk_bytes == after  # noqa: SLF001
    await client.disconnect()


def test_flood_limit_is_validated() -> None:
    with pytest.raises(ValueError, match="max_rx_bytes_s"):
        ArcosClient("fake://", max_rx_bytes_s=10)
    with pytest.raises(ValueError, match="connect_timeout_s"):
        ArcosClient("fake://", connect_timeout_s=0)


# ---- a robot that never answers: the error says what to check -----------------------------------


async def test_silent_serial_robot_names_power_cable_port_and_baud() -> None:
    import os

    master, slave = os.openpty()
    path = os.ttyname(slave)
    try:
        client = ArcosClient(f"serial://{path}", connect_timeout_s=0.8, step_timeout_s=0.2, baud_recovery=False)
        with pytest.raises(ArcosTimeoutError) as info:
            await client.connect()
    finally:
        os.close(master)
        os.close(slave)
    msg = str(info.value)
    for word in ("powered on", "HOST port", path, "baud rate (9600)", "0 valid packets", "no reply to SYNC0"):
        assert word in msg, (word, msg)
    assert client.state is ClientState.CLOSED


async def test_silent_tcp_peer_names_mobilesim_and_the_port() -> None:
    server = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        client = ArcosClient(f"tcp://127.0.0.1:{port}", connect_timeout_s=0.5, step_timeout_s=0.2)
        with pytest.raises(ArcosTimeoutError, match=f"127.0.0.1:{port} but no ARCOS answer: is MobileSim"):
            await client.connect()
    finally:
        server.close()


async def test_connect_timeout_leaves_outer_cancellation_alone() -> None:
    server = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        client = ArcosClient(f"tcp://127.0.0.1:{port}", connect_timeout_s=5, step_timeout_s=0.2)
        task = asyncio.ensure_future(client.connect())
        await asyncio.sleep(0.3)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    finally:
        server.close()
