"""`LinkSupervisor` on its own: a scripted `RobotLink` whose connect, SIPs and loss the test fires,
on the virtual clock (tests/support/clock.py). Nothing here sleeps: the supervisor's timers are the
virtual clock's, the test moves time and lets the loop run the woken coroutine.

Size: one piece because the sequences, the (phase, event) table and the hypothesis model all
drive the same scripted link and rig, and the table and the model must agree with each other.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as hs
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule

from p3dx_rt.config import ReconnectConfig
from p3dx_rt.drivers.errors import PermanentLinkError
from p3dx_rt.services.runtime.link_supervisor import LinkCallbacks, LinkPhase, LinkSupervisor
from p3dx_rt.services.runtime.robot_link import RobotLink
from p3dx_rt.state import RobotState
from tests.support.clock import VirtualClock

P = LinkPhase
POLICY = ReconnectConfig(initial_s=0.2, max_s=1.0, factor=2.0, connect_timeout_s=3.0)


class ScriptedLink:
    """A `RobotLink` whose every event the test fires: `accept`/`refuse` end the pending connect,
    `sip` delivers a state, `lose` reports link loss; every call the supervisor makes is logged."""

    sip_cycle_s = 0.1
    identity = "scripted"

    def __init__(self, clock: VirtualClock) -> None:
        self.clock = clock
        self.on_state: list[Callable[[RobotState], None]] = []
        self.on_link_lost: list[Callable[[BaseException | None], None]] = []
        self.latest: RobotState | None = None
        self.calls: list[Any] = []
        self.pending: asyncio.Future[None] | None = None
        self.seq = 0

    async def connect(self) -> None:
        self.calls.append("connect")
        self.pending = asyncio.get_running_loop().create_future()
        await self.pending

    async def disconnect(self) -> None:
        self.calls.append("disconnect")

    def set_velocity(self, v_mm_s: float, omega_deg_s: float) -> None:
        self.calls.append(("vel", v_mm_s, omega_deg_s))

    def estop(self) -> None:
        self.calls.append("estop")

    def enable(self, on: bool) -> None:
        self.calls.append(("enable", on))

    def send(self, packet: bytes) -> None:
        self.calls.append(("send", packet))

    def reset_odometry(self) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)

    # ---- the test's side
    @property
    def connecting(self) -> bool:
        return self.pending is not None and not self.pending.done()

    def accept(self) -> None:
        if self.connecting:
            assert self.pending is not None
            self.pending.set_result(None)

    def refuse(self, exc: BaseException) -> None:
        if self.connecting:
            assert self.pending is not None
            self.pending.set_exception(exc)

    def sip(self) -> RobotState:
        self.seq += 1
        st = RobotState(t=self.clock(), seq=self.seq)
        self.latest = st
        for cb in list(self.on_state):
            cb(st)
        return st

    def lose(self, exc: BaseException | None = None) -> None:
        for cb in list(self.on_link_lost):
            cb(exc)


async def settle(rounds: int = 30) -> None:
    """Let the loop run what the last event woke (no time passes: everything here is in-loop)."""
    for _ in range(rounds):
        await asyncio.sleep(0)


class Rig:
    """A supervisor over scripted links, recording every callback in order."""

    def __init__(self, policy: ReconnectConfig = POLICY, factory_error: BaseException | None = None) -> None:
        self.clock = VirtualClock()
        self.links: list[ScriptedLink] = []
        self.log: list[tuple[Any, ...]] = []
        self.factory_error = factory_error
        cb = LinkCallbacks(
            state=lambda st: self.log.append(("state", st.seq)),
            attach=lambda link: self.log.append(("attach", link)),
            detach=lambda: self.log.append(("detach",)),
            connecting=lambda: self.log.append(("connecting",)),
            connected=lambda link, first: self.log.append(("connected", first)),
            connect_failed=lambda why, retry: self.log.append(("failed", why, retry)),
            lost=lambda why: self.log.append(("lost", why)),
        )
        self.sup = LinkSupervisor(self._make, cb, policy, clock=self.clock, call_later=self.clock.call_later)
        self.task: asyncio.Task[None] | None = None

    def _make(self) -> RobotLink:
        if self.factory_error is not None:
            raise self.factory_error
        link = ScriptedLink(self.clock)
        self.links.append(link)
        return link

    @property
    def link(self) -> ScriptedLink:
        return self.links[-1]

    async def start(self) -> None:
        self.task = asyncio.create_task(self.sup.run())
        await settle()

    async def advance(self, dt: float) -> None:
        self.clock.advance(dt)
        await settle()

    async def connect(self) -> ScriptedLink:
        """From CONNECTING: handshake and first SIP."""
        link = self.link
        link.accept()
        await settle()
        link.sip()
        await settle()
        assert self.sup.phase is P.CONNECTED
        return link

    def kinds(self, kind: str) -> list[tuple[Any, ...]]:
        return [e for e in self.log if e[0] == kind]

    async def close(self) -> None:
        self.sup.stop()
        await settle()
        if self.task is not None and not self.task.done():
            self.task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await self.task


# ----------------------------------------------------------------------------- the sequences


async def test_connect_attach_first_sip_then_connected() -> None:
    rig = Rig()
    assert rig.sup.phase is P.IDLE
    await rig.start()
    assert rig.sup.phase is P.CONNECTING and rig.link.calls == ["connect"]
    rig.link.accept()
    await settle()
    assert rig.sup.phase is P.WAITING_SIP and rig.sup.link is rig.link
    assert [e[0] for e in rig.log] == ["connecting", "attach"]
    rig.link.sip()
    await settle()
    assert rig.sup.phase is P.CONNECTED and rig.sup.connects == 1
    assert [e[0] for e in rig.log] == ["connecting", "attach", "state", "connected"]
    assert rig.kinds("connected") == [("connected", True)]
    await rig.close()
    assert rig.task is not None and rig.task.done()
    assert "disconnect" not in rig.link.calls  # an attached link is the owner's to close in order


async def test_a_state_that_came_with_the_handshake_counts_as_the_first() -> None:
    rig = Rig()
    await rig.start()
    rig.link.sip()  # before attach: no callback yet, but `latest` is set
    rig.link.accept()
    await settle()
    assert rig.sup.phase is P.CONNECTED and rig.log[-2:] == [("state", 1), ("connected", True)]
    await rig.close()


async def test_backoff_grows_by_the_factor_up_to_the_cap_and_waits_each_delay() -> None:
    rig = Rig()
    await rig.start()
    retries = []
    for _ in range(6):
        link = rig.link
        link.refuse(ConnectionRefusedError("refused"))
        await settle()
        assert rig.sup.phase is P.BACKOFF and "disconnect" in link.calls
        retry = rig.kinds("failed")[-1][2]
        retries.append(retry)
        n = len(rig.links)
        await rig.advance(retry - 1e-3)
        assert len(rig.links) == n, "reconnected before the backoff elapsed"
        await rig.advance(2e-3)
        assert len(rig.links) == n + 1 and rig.sup.phase is P.CONNECTING
    assert retries == pytest.approx([0.2, 0.4, 0.8, 1.0, 1.0, 1.0])
    assert rig.sup.connect_failures == 6 and rig.sup.connects == 0
    assert rig.kinds("failed")[0][1] == "ConnectionRefusedError: refused"
    await rig.close()


async def test_a_connection_resets_the_backoff_and_a_loss_reconnects_after_it() -> None:
    rig = Rig()
    await rig.start()
    for _ in range(3):
        rig.link.refuse(OSError("no route"))
        await settle()
        await rig.advance(rig.sup.backoff)
    assert rig.sup.backoff == pytest.approx(1.0)
    first = await rig.connect()
    assert rig.sup.backoff == pytest.approx(0.2)
    first.lose(ConnectionResetError("peer reset"))
    await settle()
    assert rig.sup.phase is P.BACKOFF and rig.sup.link is None
    assert rig.kinds("lost") == [("lost", "ConnectionResetError: peer reset")]
    assert first.calls[-1] == "disconnect" and first.on_state == [] and first.on_link_lost == []
    await rig.advance(0.2)
    second = rig.link
    assert second is not first and rig.sup.phase is P.CONNECTING
    await rig.connect()
    assert rig.kinds("connected") == [("connected", True), ("connected", False)]
    # the old link is detached: its late events reach nobody
    n = len(rig.log)
    first.sip()
    first.lose()
    await settle()
    assert len(rig.log) == n and rig.sup.phase is P.CONNECTED
    await rig.close()


async def test_no_sip_after_the_handshake_is_a_failure_at_the_connect_timeout() -> None:
    rig = Rig()
    await rig.start()
    rig.link.accept()
    await settle()
    await rig.advance(POLICY.connect_timeout_s - 0.01)
    assert rig.sup.phase is P.WAITING_SIP
    await rig.advance(0.02)
    assert rig.sup.phase is P.BACKOFF
    assert rig.kinds("failed") == [("failed", "TimeoutError: no SIP after connecting", 0.2)]
    assert rig.log[-2:] == [("detach",), rig.kinds("failed")[0]]
    assert rig.link.calls[-1] == "disconnect"
    await rig.close()


async def test_a_hanging_handshake_is_cut_off_one_second_after_the_connect_timeout() -> None:
    rig = Rig()
    await rig.start()
    await rig.advance(POLICY.connect_timeout_s + 0.99)
    assert rig.sup.phase is P.CONNECTING
    await rig.advance(0.02)
    assert rig.sup.phase is P.BACKOFF
    assert rig.kinds("failed")[0][1] == "TimeoutError: connect did not finish within 4 s"
    assert rig.kinds("attach") == []
    await rig.close()


async def test_link_lost_while_waiting_for_the_first_sip_retries() -> None:
    rig = Rig()
    await rig.start()
    rig.link.accept()
    await settle()
    rig.link.lose(EOFError())
    await settle()
    assert rig.sup.phase is P.BACKOFF and rig.sup.connects == 0
    assert rig.kinds("failed")[0][1] == "ConnectionError: link lost while waiting for the first SIP"
    await rig.close()


@pytest.mark.parametrize(
    "exc",
    [PermanentLinkError("no such device /dev/ttyUSB9"), ValueError("bad option"), FileNotFoundError("/dev/ttyX")],
)
async def test_a_permanent_error_ends_the_supervisor_and_says_so(exc: BaseException) -> None:
    rig = Rig()
    await rig.start()
    rig.link.refuse(exc)
    await settle()
    assert rig.sup.phase is P.FAILED and rig.task is not None and rig.task.done()
    (failed,) = rig.kinds("failed")
    assert failed[2] is None and str(exc) in failed[1]
    await rig.advance(100.0)
    assert len(rig.links) == 1  # never tried again
    rig.sup.stop()
    assert rig.sup.phase is P.FAILED  # stop does not hide why it ended


async def test_a_bad_url_from_the_factory_is_permanent() -> None:
    rig = Rig(factory_error=PermanentLinkError("unknown scheme 'foo'"))
    await rig.start()
    assert rig.sup.phase is P.FAILED
    assert rig.kinds("failed") == [("failed", "PermanentLinkError: unknown scheme 'foo'", None)]


async def test_a_vanished_device_after_a_connection_is_a_replug_and_retries() -> None:
    rig = Rig()
    await rig.start()
    link = await rig.connect()
    link.lose(OSError("device gone"))
    await settle()
    await rig.advance(0.2)
    rig.link.refuse(FileNotFoundError("/dev/ttyUSB0"))
    await settle()
    assert rig.sup.phase is P.BACKOFF and rig.kinds("failed")[-1][2] == pytest.approx(0.4)  # grown after the loss
    await rig.close()


async def test_stop_during_connect_closes_the_half_open_link_and_ends() -> None:
    rig = Rig()
    await rig.start()
    link = rig.link
    rig.sup.stop()
    await settle()
    assert rig.sup.phase is P.STOPPED and rig.task is not None and rig.task.done()
    assert link.calls == ["connect", "disconnect"] and rig.kinds("attach") == []
    assert rig.kinds("failed") == []  # shutting down is not a connect failure
    await rig.advance(100.0)
    assert len(rig.links) == 1


async def test_cancelling_the_run_during_connect_closes_the_half_open_link() -> None:
    rig = Rig()
    await rig.start()
    assert rig.task is not None
    rig.task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await rig.task
    assert rig.link.calls == ["connect", "disconnect"]


async def test_stop_during_backoff_ends_at_once_and_a_loss_after_stop_is_not_reported() -> None:
    rig = Rig()
    await rig.start()
    rig.link.refuse(ConnectionRefusedError())
    await settle()
    rig.sup.stop()
    await settle()
    assert rig.sup.phase is P.STOPPED and rig.task is not None and rig.task.done()
    rig2 = Rig()
    await rig2.start()
    link = await rig2.connect()
    rig2.sup.stop()
    await settle()
    link.lose()
    await settle()
    assert rig2.kinds("lost") == [] and rig2.sup.link is link  # left attached for the orderly close


async def test_a_second_run_is_refused_and_changes_nothing() -> None:
    rig = Rig()
    await rig.start()
    with pytest.raises(RuntimeError, match="already running"):
        await rig.sup.run()
    assert rig.sup.phase is P.CONNECTING and len(rig.links) == 1
    await rig.close()


# ----------------------------------------------------------------------------- the service's wiring


def _service(clock: VirtualClock, link: ScriptedLink) -> Any:
    from p3dx_rt.services.runtime.robot_service import RobotService
    from tests.support import service_config

    svc = RobotService(service_config("tcp://127.0.0.1:9"), clock=clock, client_factory=lambda port, clock: link)
    svc.link = LinkSupervisor(
        lambda: link, svc._link_callbacks(), svc.config.reconnect, clock=clock, call_later=clock.call_later
    )
    return svc


def test_the_production_factory_builds_a_fresh_arcos_client_per_attempt() -> None:
    from p3dx_rt.config import load_config
    from p3dx_rt.drivers.client import ArcosClient
    from p3dx_rt.services.runtime.link_supervisor import arcos_link_factory

    cfg = load_config(port="tcp://127.0.0.1:9", timeouts={"link_lost_s": 0.45}, reconnect={"connect_timeout_s": 2.5})
    clock = VirtualClock()
    make = arcos_link_factory(cfg, clock)
    a, b = make(), make()
    assert isinstance(a, ArcosClient) and a is not b and isinstance(a, RobotLink)
    assert a.url == "tcp://127.0.0.1:9" and a.clock is clock and a.connect_timeout_s == 2.5
    assert a.sip_timeout_cycles == 5  # ceil(0.45 / 0.1): the driver's backstop after the service's stale-state fault
    assert a.keepalive_s == cfg.timeouts.keepalive_s


async def test_estop_during_connect_is_written_as_soon_as_the_robot_answers() -> None:
    from p3dx_rt.safety import ServiceState

    clock = VirtualClock()
    link = ScriptedLink(clock)
    svc = _service(clock, link)
    task = asyncio.create_task(svc.link.run())
    await settle()
    assert svc.link.phase is P.CONNECTING
    svc.estop("operator")  # nothing to write to yet: it latches
    assert svc.state is ServiceState.ESTOP and link.calls == ["connect"]
    link.accept()
    await settle()
    link.sip()
    await settle()
    assert svc.link.phase is P.CONNECTED and svc.client is link
    assert link.calls[1:] == [("vel", 0, 0), ("enable", False), "estop"]
    assert svc.state is ServiceState.ESTOP  # still latched: reconnecting does not clear it
    link.lose(ConnectionResetError())
    await settle()
    assert svc.client is None and svc.latest is None and svc.state is ServiceState.ESTOP
    svc.link.stop()
    await settle()
    assert task.done() and svc.connects == 1


async def test_the_service_hands_the_link_the_quantised_integers() -> None:
    clock = VirtualClock()
    link = ScriptedLink(clock)
    svc = _service(clock, link)
    task = asyncio.create_task(svc.link.run())
    await settle()
    link.accept()
    await settle()
    link.sip()
    await settle()
    svc._write_velocity(0.1235, 0.0505)  # 123.5 mm/s rounds away from zero; 2.89 deg/s
    svc._write_velocity(-0.1235, -0.0505)
    assert link.calls[-2:] == [("vel", 124, 3), ("vel", -124, -3)]
    assert all(type(x) is int for call in link.calls[-2:] for x in call[1:])
    assert svc.last_command == (-124, -3)
    svc.link.stop()
    await settle()
    assert task.done()


async def test_the_service_counts_and_reports_what_the_supervisor_counts() -> None:
    clock = VirtualClock()
    link = ScriptedLink(clock)
    svc = _service(clock, link)
    events: list[dict[str, Any]] = []
    svc.add_listener("event", events.append)
    task = asyncio.create_task(svc.link.run())
    await settle()
    link.refuse(ConnectionRefusedError("refused"))
    await settle()
    assert svc.connect_failures == 1 and svc.connects == 0
    assert [(e["kind"], e["retry_in_s"]) for e in events] == [("connect_failed", 0.2)]
    link.refuse(PermanentLinkError("gone for good"))  # no pending connect: ignored
    clock.advance(0.2)
    await settle()
    link.refuse(PermanentLinkError("gone for good"))
    await settle()
    assert task.done() and svc.failure is not None and "permanent; not retrying" in svc.failure
    assert "gone for good" in svc.failure


# ----------------------------------------------------------------------------- the state machine

EVENTS = ("accept", "refuse", "refuse_permanent", "sip", "lose", "advance", "stop")
#: (phase, event) -> phase after it: every pair, none left to chance
TABLE: dict[tuple[LinkPhase, str], LinkPhase] = {
    (P.CONNECTING, "accept"): P.WAITING_SIP,
    (P.CONNECTING, "refuse"): P.BACKOFF,
    (P.CONNECTING, "refuse_permanent"): P.FAILED,
    (P.CONNECTING, "sip"): P.CONNECTING,
    (P.CONNECTING, "lose"): P.CONNECTING,
    (P.CONNECTING, "advance"): P.BACKOFF,
    (P.CONNECTING, "stop"): P.STOPPED,
    (P.WAITING_SIP, "accept"): P.WAITING_SIP,
    (P.WAITING_SIP, "refuse"): P.WAITING_SIP,
    (P.WAITING_SIP, "refuse_permanent"): P.WAITING_SIP,
    (P.WAITING_SIP, "sip"): P.CONNECTED,
    (P.WAITING_SIP, "lose"): P.BACKOFF,
    (P.WAITING_SIP, "advance"): P.BACKOFF,
    (P.WAITING_SIP, "stop"): P.STOPPED,
    (P.CONNECTED, "accept"): P.CONNECTED,
    (P.CONNECTED, "refuse"): P.CONNECTED,
    (P.CONNECTED, "refuse_permanent"): P.CONNECTED,
    (P.CONNECTED, "sip"): P.CONNECTED,
    (P.CONNECTED, "lose"): P.BACKOFF,
    (P.CONNECTED, "advance"): P.CONNECTED,
    (P.CONNECTED, "stop"): P.STOPPED,
    (P.BACKOFF, "accept"): P.BACKOFF,
    (P.BACKOFF, "refuse"): P.BACKOFF,
    (P.BACKOFF, "refuse_permanent"): P.BACKOFF,
    (P.BACKOFF, "sip"): P.BACKOFF,
    (P.BACKOFF, "lose"): P.BACKOFF,
    (P.BACKOFF, "advance"): P.CONNECTING,
    (P.BACKOFF, "stop"): P.STOPPED,
    **{(P.STOPPED, e): P.STOPPED for e in EVENTS},
    **{(P.FAILED, e): P.FAILED for e in EVENTS},
}
#: "advance" moves past every timer a phase has: the handshake's cut-off is the longest
ADVANCE_S = POLICY.connect_timeout_s + 1.0 + 0.01


def test_the_table_covers_every_pair() -> None:
    assert set(TABLE) == {(p, e) for p in P if p is not P.IDLE for e in EVENTS}


async def _reach(rig: Rig, phase: LinkPhase) -> None:
    await rig.start()
    if phase is P.CONNECTING:
        pass
    elif phase is P.WAITING_SIP:
        rig.link.accept()
    elif phase is P.CONNECTED:
        await rig.connect()
    elif phase is P.BACKOFF:
        rig.link.refuse(ConnectionRefusedError())
    elif phase is P.STOPPED:
        rig.sup.stop()
    elif phase is P.FAILED:
        rig.link.refuse(PermanentLinkError("bad"))
    await settle()
    assert rig.sup.phase is phase


async def _fire(rig: Rig, event: str) -> None:
    link = rig.link
    if event == "accept":
        link.accept()
    elif event == "refuse":
        link.refuse(ConnectionRefusedError())
    elif event == "refuse_permanent":
        link.refuse(PermanentLinkError("bad"))
    elif event == "sip":
        link.sip()
    elif event == "lose":
        link.lose(EOFError())
    elif event == "advance":
        rig.clock.advance(ADVANCE_S)
    elif event == "stop":
        rig.sup.stop()
    await settle()


@pytest.mark.parametrize(("phase", "event"), sorted(TABLE, key=lambda k: (k[0].value, k[1])))
async def test_transition_table(phase: LinkPhase, event: str) -> None:
    rig = Rig()
    await _reach(rig, phase)
    await _fire(rig, event)
    assert rig.sup.phase is TABLE[(phase, event)]
    ended = rig.sup.phase in (P.STOPPED, P.FAILED)
    assert rig.task is not None and rig.task.done() == ended
    await rig.close()


async def test_stop_before_run_never_connects() -> None:
    rig = Rig()
    rig.sup.stop()
    await rig.start()
    assert rig.sup.phase is P.STOPPED and rig.links == [] and rig.task is not None and rig.task.done()


class SupervisorMachine(RuleBasedStateMachine):
    """Random event sequences against a model with the same timers: phase, backoff and counters
    must agree after every step, and at most the attached link may hold the supervisor's callbacks."""

    def __init__(self) -> None:
        super().__init__()
        self.loop = asyncio.new_event_loop()
        self.rig = Rig()
        self.loop.run_until_complete(self.rig.start())
        self.phase = P.CONNECTING
        self.deadline = self.rig.clock() + (POLICY.connect_timeout_s + 1.0)
        self.backoff = POLICY.initial_s
        self.connects = 0
        self.failures = 0
        self.early_state = False  # a SIP before the handshake returned (the link's `latest`)

    def _run(self, event: str, dt: float = 0.0) -> None:
        rig = self.rig

        async def go() -> None:
            if event == "advance":
                rig.clock.advance(dt)
                await settle()
            else:
                await _fire(rig, event)

        self.loop.run_until_complete(go())

    def _fail(self) -> None:
        self.failures += 1
        self.phase = P.BACKOFF
        self.deadline = self.rig.clock() + self.backoff

    def _expect(self, event: str, dt: float = 0.0) -> None:
        now = self.rig.clock()
        p = self.phase
        if event == "advance":
            if p in (P.CONNECTING, P.WAITING_SIP, P.BACKOFF) and self.deadline <= now:
                if p is P.BACKOFF:
                    self.backoff = min(POLICY.max_s, self.backoff * POLICY.factor)
                    self.phase = P.CONNECTING
                    self.early_state = False
                    self.deadline = now + (POLICY.connect_timeout_s + 1.0)
                else:
                    self._fail()
            return
        if event == "stop" and p is not P.FAILED:
            self.phase = P.STOPPED
            return
        nxt = TABLE[(p, event)]
        if (p, event) == (P.CONNECTING, "sip"):
            self.early_state = True
        if (p, event) == (P.CONNECTING, "accept") and self.early_state:
            nxt = P.CONNECTED  # that state is the session's first
        if (p, nxt) == (P.CONNECTING, P.WAITING_SIP):
            self.deadline = now + POLICY.connect_timeout_s
        elif nxt is P.CONNECTED and p is not P.CONNECTED:
            self.connects += 1
            self.backoff = POLICY.initial_s
        elif nxt is P.FAILED and p is not P.FAILED:
            self.failures += 1
        elif nxt is P.BACKOFF and p is P.CONNECTED:
            self.deadline = now + self.backoff
        elif nxt is P.BACKOFF and p is not P.BACKOFF:
            self._fail()
            return
        self.phase = nxt

    # one rule per event, so a sequence such as refuse, advance, accept, sip is likely; the two
    # final events (a permanent error, stop) fire on one draw in eight so runs go on long enough
    def _step(self, event: str) -> None:
        self._run(event)
        self._expect(event)

    @rule()
    def accept(self) -> None:
        self._step("accept")

    @rule()
    def refuse(self) -> None:
        self._step("refuse")

    @rule()
    def sip(self) -> None:
        self._step("sip")

    @rule()
    def lose(self) -> None:
        self._step("lose")

    @rule(draw=hs.integers(0, 7))
    def refuse_permanent(self, draw: int) -> None:
        if draw == 0:
            self._step("refuse_permanent")

    @rule(draw=hs.integers(0, 7))
    def stop(self, draw: int) -> None:
        if draw == 0:
            self._step("stop")

    @rule(dt=hs.sampled_from([0.05, 0.1, 0.2, 0.4, 0.8, 1.0, 2.9, 3.0, 4.0]))
    def advance(self, dt: float) -> None:
        self._run("advance", dt)
        self._expect("advance", dt)

    @invariant()
    def agrees_with_the_model(self) -> None:
        sup = self.rig.sup
        assert sup.phase is self.phase
        assert sup.backoff == pytest.approx(self.backoff)
        assert (sup.connects, sup.connect_failures) == (self.connects, self.failures)
        assert len(self.rig.kinds("connected")) == self.connects
        assert len(self.rig.kinds("failed")) == self.failures
        attached = len(self.rig.kinds("attach")) - len(self.rig.kinds("detach"))
        assert attached == (0 if sup.link is None else 1)  # every attach is undone exactly once

    @invariant()
    def only_the_attached_link_is_wired(self) -> None:
        sup = self.rig.sup
        wired = [lk for lk in self.rig.links if lk.on_link_lost]
        assert wired == ([] if sup.link is None else [sup.link])
        if sup.phase in (P.CONNECTING, P.BACKOFF, P.FAILED):
            assert sup.link is None
        for lk in self.rig.links:
            if lk is not sup.link and not lk.connecting:
                assert "disconnect" in lk.calls or self.phase is P.FAILED

    def teardown(self) -> None:
        self.loop.run_until_complete(self.rig.close())
        self.loop.close()


SupervisorMachine.TestCase.settings = settings(
    max_examples=150, stateful_step_count=40, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
test_supervisor_state_machine = SupervisorMachine.TestCase
