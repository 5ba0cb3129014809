"""Fault rows run in-process: link cuts, corrupt / forged / late / lost SIPs, controller and loop
stalls, each against a `Rig` (see `fault_rig`). Each returns a `Row`; CI asserts it passes
(`support.faults.assert_row`), the bench (`bench/bench_faults.py`) tabulates many runs."""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import math
import random
import statistics
import time
from itertools import pairwise
from typing import Any

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.arcos.framing import StreamParser
from p3dx_rt.arcos.packets import SIP_TYPES
from p3dx_rt.drivers.fault_proxy import FaultSpec

from .fault_rig import MOTION_CMDS, Rig, Row, S, _finish_row, wait_until

# ---------------------------------------------------------------------------------------------
# rows


async def row_link_cut(
    runs: int = 50,
    *,
    mode: str = "close",
    seed: int = 1,
    hold: tuple[float, float] = (0.5, 1.5),
    name: str | None = None,
    goal_recover_s: float | None = 2.0,
    front: str | None = None,
) -> Row:
    """Cut the link while tracking; detect (state leaves RUNNING), restore, reconnect (IDLE), stay still.

    ``front``: "tcp" (FaultLink around real TCP; default for close), "pty" (PtyFaultProxy; default
    for silent) or "proxy" (the drivers' `proxy+tcp://...?ctl=` URL in the service's config)."""
    front = front or ("tcp" if mode == "close" else "pty")
    label = {"tcp": "tcp", "pty": "pty", "proxy": "proxy+tcp URL"}[front]
    row = Row(name or f"link cut ({mode}, {label})", goal_detect_s=0.5, goal_recover_s=goal_recover_s)
    rng = random.Random(seed)
    async with Rig(front=front, seed=seed) as rig:
        svc = rig.service
        for i in range(runs):
            if not await rig.start_circle():
                row.check("robot moves after re-arm", False)
                row.notes.append(
                    f"run {i}: robot did not move after arm+start (state {svc.state.value}"
                    f"{', arm refused: ' + rig.last_arm_refusal if rig.last_arm_refusal else ''})"
                )
                continue
            await asyncio.sleep(rng.uniform(0.2, 0.6))
            row.runs += 1
            t_cut = time.monotonic()
            rig.cut(mode)
            t_det = await wait_until(lambda: svc.state is not S.RUNNING, 3.0)
            row.check("cut detected", t_det is not None)
            if t_det is not None:
                row.detect.append(t_det - t_cut)
            row.check("FAULT after a cut", svc.state is S.FAULT or svc.state is S.CONNECTING)
            await asyncio.sleep(max(0.0, t_cut + rng.uniform(*hold) - time.monotonic()))
            t_rest = time.monotonic()
            rig.restore()
            t_rec = await wait_until(lambda: rearmable(svc), 15.0)
            row.check("reconnected", t_rec is not None)
            if t_rec is None:
                row.notes.append(f"run {i}: no reconnect (state {svc.state.value})")
                continue
            row.recover.append(t_rec - t_rest)
            # no motion until re-armed: stays stopped, nothing non-zero commanded
            n_cmd = len(rig.robot.received_commands)
            await asyncio.sleep(0.3)
            moving = [c for _, c in list(rig.robot.received_commands)[n_cmd:] if c.cmd in MOTION_CMDS and c.int_arg]
            row.check("stays stopped until re-armed", svc.state in (S.IDLE, S.FAULT) and not moving)
        ls = rig.link.stats()
        lost = ls["rx"]["cut_bytes"] + ls["tx"]["cut_bytes"]
        row.extra = {
            "connects": svc.connects,
            "connect_failures": svc.connect_failures,
            "refused_while_cut": ls["refused"],
            "bytes_lost_in_cuts": lost,
        }
        _finish_row(row, rig)
    return row


def rearmable(svc: Any) -> bool:
    """Linked again and stopped, waiting for an explicit arm: IDLE after a reconnect, or FAULT whose
    cause is gone (SIPs came back before the driver gave the link up)."""
    return svc.safety.linked and (svc.state is S.IDLE or (svc.state is S.FAULT and svc.safety.fault_cleared))


def _sip_bodies(data: bytes) -> tuple[set[bytes], int]:
    p = StreamParser()
    frames = p.feed(data) + p.flush()
    return {f.body() for f in frames if f.type in SIP_TYPES}, len(frames)


async def row_corruption(
    rate: float,
    *,
    per: str = "byte",
    seconds: float = 20.0,
    seed: int = 2,
    rearm: bool = True,
    baseline: float | None = None,
) -> Row:
    """Corrupt robot->host bytes while tracking a circle; an operator re-arms after each fault."""
    spec = FaultSpec(corrupt=rate) if per == "byte" else FaultSpec(corrupt_chunk=rate)
    row = Row(f"SIP corruption {rate * 100:g} % of {'bytes' if per == 'byte' else 'packets'}")
    async with Rig(front="tcp", seed=seed, capture=True) as rig:
        svc = rig.service
        rig.link.set_faults(rx=spec)
        errs: list[float] = []
        running_ticks = 0
        total_ticks = 0

        def on_tel(d: dict[str, Any]) -> None:
            nonlocal running_ticks, total_ticks
            total_ticks += 1
            if d.get("state") == "RUNNING":
                running_ticks += 1
                if d.get("position_error_m") is not None:
                    errs.append(d["position_error_m"])

        svc.add_listener("telemetry", on_tel)
        row.runs = 1
        ticks0 = svc.stats.ticks
        t_end = time.monotonic() + seconds
        restarts = 0
        while time.monotonic() < t_end:
            if svc.state in (S.IDLE, S.READY, S.FAULT) and rearm and svc.safety.linked:
                with contextlib.suppress(Exception):
                    if svc.state is S.FAULT:
                        svc.reset()
                    if await rig.start_circle(timeout=2.0):
                        restarts += 1
            await asyncio.sleep(0.1)
        ticks = svc.stats.ticks - ticks0
        expected = seconds / rig.period_s
        genuine, _ = _sip_bodies(bytes(rig.link.captured_rx or b""))
        accepted, _ = _sip_bodies(bytes(rig.link.delivered_rx or b""))
        forged = accepted - genuine
        cstats = svc.client.stats() if svc.client is not None else {}
        parser = cstats.get("parser", {})
        down = rig.link.rx.stats
        row.extra = {
            "corrupted_bytes": down.corrupted_bytes,
            "corrupted_packets": down.corrupted_chunks,
            "bad_checksums_last_session": parser.get("bad_checksums"),
            "junk_bytes_last_session": parser.get("junk_bytes"),
            "sips_accepted": len(accepted),
            "forged_sips_accepted": len(forged),
            "ticks": ticks,
            "ticks_expected": round(expected),
            "misses": svc.stats.misses,
            "running_fraction": round(running_ticks / max(1, total_ticks), 3),
            "rms_error_m": round(math.sqrt(sum(e * e for e in errs) / len(errs)), 4) if errs else None,
            "link_losses": svc.safety.counters.link_losses,
            "re_arms": restarts,
            "faults": svc.safety.counters.faults,
        }
        if baseline is not None:
            row.extra["rms_error_clean_m"] = round(baseline, 4)
            rms = row.extra["rms_error_m"]
            if per == "packet":
                # a lost SIP now and then: the controller runs on a state one cycle older
                row.check(
                    "tracking degrades gracefully (RMS <= 2 x clean + 2 cm)",
                    rms is not None and rms <= 2 * baseline + 0.02,
                )
        row.check("corruption injected", down.corrupted_bytes > 0)
        row.check(
            "bad frames counted",
            (parser.get("bad_checksums", 0) + parser.get("junk_bytes", 0) + svc.safety.counters.link_losses) > 0,
        )
        row.check("loop keeps running (>= 95 % of ticks)", ticks >= 0.95 * expected - 2)
        row.check("no corrupt SIP accepted", not forged)
        if forged:
            row.notes.append(f"{len(forged)} corrupted SIPs passed the checksum")
        _finish_row(row, rig)
    return row


def forge_sip(chunk: bytes, d: int = 4) -> bytes | None:
    """Rewrite a chunk that starts with a SIP so that it still passes the checksum: +d on the high
    byte of xpos and -d on the high byte of ypos (both high bytes of checksum words, so the word
    sum is unchanged): x jumps by +256*d mm, y by -256*d mm. None if the chunk is not a SIP."""
    if len(chunk) < 12 or chunk[0] != 0xFA or chunk[1] != 0xFB or chunk[3] not in SIP_TYPES:
        return None
    b = bytearray(chunk)
    body = 3  # index of the type byte; body[2] = xpos hi, body[4] = ypos hi
    b[body + 2] = (b[body + 2] + d) & 0xFF
    b[body + 4] = (b[body + 4] - d) & 0xFF
    return bytes(b)


async def row_forged_sip(runs: int = 10, *, seed: int = 10, d: int = 4) -> Row:
    """A corrupted SIP that the 16-bit ARCOS checksum cannot catch (two compensating byte errors:
    pose jumps ~1 m): does the service command something it would not have commanded otherwise?

    Measured: the largest change between the velocity command of the tick that used the forged
    SIP and the commands around it, against the normal tick-to-tick change while tracking."""
    jump = math.hypot(256 * d, 256 * d) / 1000
    row = Row(f"forged SIP passing the checksum ({jump:.2g} m pose jump)")
    async with Rig(front="tcp", seed=seed, capture=True) as rig:
        svc = rig.service
        cmds: list[tuple[float, float, float, int | None]] = []
        svc.add_listener(
            "telemetry", lambda t: cmds.append((t["t"], t["command"]["v_m_s"], t["command"]["omega_rad_s"], t["k"]))
        )
        jumps: list[float] = []
        normal: list[float] = []
        for _ in range(runs):
            if svc.state is not S.RUNNING:
                _try_arm(svc)
                if not await rig.start_circle():
                    row.check("robot moves", False)
                    continue
            await asyncio.sleep(2.0)
            row.runs += 1
            n0 = len(cmds)
            seq0 = rig.service.latest.seq if rig.service.latest is not None else 0
            rig.link.tamper_rx(lambda c: forge_sip(c, d))
            await asyncio.sleep(1.0)
            window = cmds[n0:]
            steady = cmds[max(0, n0 - 15) : n0]
            dv = [abs(b[1] - a[1]) + 0.25 * abs(b[2] - a[2]) for a, b in pairwise(window)]
            dn = [abs(b[1] - a[1]) + 0.25 * abs(b[2] - a[2]) for a, b in pairwise(steady)]
            if dv:
                jumps.append(max(dv))
            normal += dn
            accepted = svc.client.stats()["sips"] if svc.client is not None else None
            row.extra.setdefault("accepted_sips_after", []).append(accepted)
            del seq0
        base = max(normal) if normal else 0.0
        worst = max(jumps) if jumps else 0.0
        row.extra.update(
            {
                "worst_command_change": round(worst, 3),
                "normal_command_change_max": round(base, 3),
                "limits_m_s": svc.config.limits.max_speed_m_s,
            }
        )
        # a refused SIP is a lost SIP: the tick runs on a state one cycle old (~0.1 here); being
        # steered by the forged pose moved the command by 0.6-0.7 before the driver checked plausibility
        row.check("no command change above 0.2 (a quarter of the speed limit)", worst <= 0.2)
        row.notes.append("command change = |dv| + 0.25 |domega| between consecutive ticks (m/s, rad/s)")
        _finish_row(row, rig)
    return row


async def clean_tracking_rms(seconds: float, seed: int = 2) -> float | None:
    row = await row_corruption(0.0, per="packet", seconds=seconds, seed=seed)
    return row.extra.get("rms_error_m")


async def row_sip_timing(kind: str, *, seconds: float = 20.0, seed: int = 3) -> Row:
    """Late, jittery or lost SIPs: a FAULT must happen exactly when the configured timeouts say.

    The ArcosClient declares the link lost after ``sip_timeout_cycles`` (3) SIP cycles without a
    SIP, the service goes FAULT at ``stale_state_s`` (0.35 s): so the rule checked is "every FAULT
    is preceded by a SIP gap > 0.3 s, and every gap > 0.45 s (timeout + timer slack) caused one".
    """
    specs = {
        "delay": FaultSpec(delay_ms=50),
        "jitter": FaultSpec(delay_ms=20, jitter_ms=120),
        "loss": FaultSpec(drop=0.25),
    }
    spec = specs[kind]
    row = Row({"delay": "SIP delay 50 ms", "jitter": "SIP jitter 20-140 ms", "loss": "SIP loss 25 %"}[kind])
    async with Rig(front="tcp", seed=seed) as rig:
        svc = rig.service
        rig.link.set_faults(rx=spec)
        sip_times: list[float] = []
        ages: list[float] = []
        svc.add_listener("odom", lambda d: sip_times.append(time.monotonic()))
        svc.add_listener(
            "telemetry",
            lambda d: ages.append(d["tick"]["sip_age"]) if d.get("tick", {}).get("sip_age") is not None else None,
        )
        faults: list[float] = []
        svc.add_listener("state", lambda tr: faults.append(tr["t"]) if tr["to"] == "FAULT" else None)
        reasons: list[str] = []
        svc.add_listener("state", lambda tr: reasons.append(tr["reason"]) if tr["to"] == "FAULT" else None)
        row.runs = 1
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            if svc.state in (S.IDLE, S.READY) and svc.safety.linked:
                with contextlib.suppress(Exception):
                    await rig.start_circle(timeout=2.0)
            await asyncio.sleep(0.05)
        stale = svc.config.timeouts.stale_state_s
        slack = 0.1  # the safety timer fires 1 ms late, a tick may check first; loaded machine
        gaps = [(b - a, a, b) for a, b in pairwise(sip_times)]
        unjustified = [
            f
            for f in faults
            if not any(a + stale - 0.005 <= f <= b + 0.005 for g, a, b in gaps)
            and not (sip_times and f > sip_times[-1] + stale - 0.005)
            and not (sip_times and f < sip_times[0] + stale)
        ]
        long_gaps = [(g, a, b) for g, a, b in gaps if g > stale + slack]
        missed = [g for g in long_gaps if not any(g[1] <= f <= g[2] for f in faults)]
        # detection: from the last SIP before a gap to the FAULT it caused
        for f in faults:
            before = [t for t in sip_times if t <= f]
            if before and f - before[-1] >= stale - 0.005:
                row.detect.append(f - before[-1])
        row.check("FAULT within stale_state_s + 0.1 s of the last SIP", all(d <= stale + slack for d in row.detect))
        row.extra = {
            "faults": len(faults),
            "sips": len(sip_times),
            "max_gap_s": round(max((g for g, _, _ in gaps), default=0), 3),
            "sip_age_p50_ms": round(1000 * statistics.median(ages), 1) if ages else None,
            "sip_age_max_ms": round(1000 * max(ages), 1) if ages else None,
            "misses": svc.stats.misses,
            "link_losses": svc.safety.counters.link_losses,
            "fault_reasons": reasons[:3],
        }
        row.check("every FAULT had a SIP gap beyond the timeout", not unjustified)
        if unjustified:
            row.notes.append(
                f"FAULTs without a long SIP gap at t={[round(f, 3) for f in unjustified[:3]]}; "
                f"gaps {[(round(g, 3), round(a, 3)) for g, a, b in gaps if g > stale - 0.05][:5]}"
            )
        row.check("every long SIP gap caused a FAULT", not missed)
        if kind in ("delay", "jitter"):
            row.check("no FAULT while SIP gaps stay under the timeout", not faults or bool(long_gaps))
        _finish_row(row, rig)
    return row


async def row_sip_blackout(runs: int = 10, *, seed: int = 4) -> Row:
    """SIPs stop (host->robot still flows) for 1 s: zero velocity/FAULT within the configured timeout."""
    row = Row("SIP blackout 1 s", goal_detect_s=0.5, goal_recover_s=2.0)
    async with Rig(front="tcp", seed=seed) as rig:
        svc = rig.service
        for _ in range(runs):
            if not await rig.start_circle():
                row.check("robot moves after re-arm", False)
                continue
            await asyncio.sleep(0.3)
            row.runs += 1
            n_cmd = len(rig.robot.received_commands)
            t0 = time.monotonic()
            rig.link.set_faults(rx=FaultSpec(drop=1.0))
            t_det = await wait_until(lambda: svc.state is not S.RUNNING, 3.0)
            if t_det is not None:
                row.detect.append(t_det - t0)
            zero = [t for t, c in list(rig.robot.received_commands)[n_cmd:] if c.cmd == Cmd.VEL and c.int_arg == 0]
            await asyncio.sleep(max(0.0, t0 + 1.0 - time.monotonic()))
            t_rest = time.monotonic()
            rig.link.set_faults(rx=FaultSpec())
            t_rec = await wait_until(lambda: rearmable(svc), 10.0)
            row.check("reconnected", t_rec is not None)
            if t_rec is not None:
                row.recover.append(t_rec - t_rest)
            row.check(
                "zero velocity or disconnect on stale state",
                bool(zero) or not rig.robot.streaming or not rig.robot.motors_enabled,
            )
        _finish_row(row, rig)
    return row


class StallingController:
    """The real controller; ``stall(s)`` makes the next step block its thread for ``s`` seconds."""

    def __init__(self, config: Any) -> None:
        from p3dx_rt.services.runtime.robot_service import _default_controller

        self.inner, self.mapper = _default_controller(config)
        self.stall_s = 0.0
        self.stalled_at: float | None = None
        self.alpha_n, self.pi_n = getattr(self.inner, "alpha_n", None), getattr(self.inner, "pi_n", None)

    def reset(self) -> None:
        self.inner.reset()

    def step(self, *a: Any) -> Any:
        if self.stall_s > 0:
            s, self.stall_s = self.stall_s, 0.0
            self.stalled_at = time.monotonic()
            time.sleep(s)
        return self.inner.step(*a)


async def row_controller_stall(runs: int = 10, *, stall_s: float = 1.0, seed: int = 5) -> Row:
    """The controller thread blocks 1 s: misses counted, zero velocity, FAULT, WATCHDOG=1 withheld."""
    holder: dict[str, StallingController] = {}

    def factory(config: Any) -> tuple[Any, Any]:
        c = StallingController(config)
        holder["c"] = c
        return c, c.mapper

    row = Row(f"controller stall {stall_s:g} s", goal_detect_s=0.5, goal_recover_s=None)
    async with Rig(front="tcp", seed=seed, notify=True, controller_factory=factory) as rig:
        svc = rig.service
        assert rig.notify is not None
        for _ in range(runs):
            if not await rig.start_circle():
                row.check("robot moves after re-arm", False)
                continue
            await asyncio.sleep(0.5)
            row.runs += 1
            ctl = holder["c"]
            misses0 = svc.stats.misses
            n_cmd = len(rig.robot.received_commands)
            ctl.stall_s = stall_s
            t_f = await wait_until(lambda: svc.state is S.FAULT, 3.0)
            row.check("FAULT (safe stop) after consecutive misses", t_f is not None)
            t_stall = ctl.stalled_at or time.monotonic()
            if t_f is not None:
                row.detect.append(t_f - t_stall)
            await asyncio.sleep(max(0.0, t_stall + stall_s + 0.3 - time.monotonic()))
            zero = [
                t - t_stall for t, c in list(rig.robot.received_commands)[n_cmd:] if c.cmd == Cmd.VEL and c.int_arg == 0
            ]
            row.check("zero velocity on the wire within one tick of the stall", bool(zero) and zero[0] <= svc.T + 0.06)
            row.check("deadline misses counted", svc.stats.misses - misses0 >= svc.config.loop.escalate_after_misses)
            # from the last pet before the stall (under load pets can be more than 0.2 s apart)
            pets = rig.notify.times_of("WATCHDOG=1")
            wd = pets[max(0, bisect.bisect_right(pets, t_stall) - 1) :]
            gaps = [b - a for a, b in pairwise(wd)]
            starve = max(gaps) if gaps else 0.0
            # the misses take escalate_after ticks; none of them may feed the watchdog
            row.check(
                "WATCHDOG=1 withheld while ticks miss", starve >= svc.config.loop.escalate_after_misses * svc.T - 0.02
            )
            row.extra.setdefault("watchdog_gap_s", []).append(round(starve, 3))
            # recovery: re-arm accepted once the controller is back
            t_ok = await wait_until(lambda: _try_arm(svc), 3.0, step=0.05)
            row.check("re-arm accepted after the stall", t_ok is not None)
            if t_ok is not None:
                row.recover.append(t_ok - (t_stall + stall_s))
        row.extra["misses_total"] = svc.stats.misses
        row.extra["compute_timeouts"] = svc.compute_timeouts
        _finish_row(row, rig)
    return row


async def row_loop_stall(runs: int = 5, *, stall_s: float = 1.0, seed: int = 9) -> Row:
    """The whole event loop blocks for 1 s (a GC pause, a blocking call slipped in): WATCHDOG=1
    must starve for the whole stall, the skipped ticks must be counted, nothing may move after."""
    row = Row(f"event-loop stall {stall_s:g} s", goal_detect_s=None, goal_recover_s=None)
    async with Rig(front="tcp", seed=seed, notify=True) as rig:
        svc = rig.service
        assert rig.notify is not None
        loop = asyncio.get_running_loop()
        for _ in range(runs):
            if svc.state is S.FAULT:
                _try_arm(svc)
            if not await rig.start_circle():
                row.check("robot moves after re-arm", False)
                continue
            await asyncio.sleep(0.5)
            row.runs += 1
            bad0 = svc.stats.misses + svc.stats.skipped
            t0 = time.monotonic()
            loop.call_soon(time.sleep, stall_s)
            await asyncio.sleep(0)
            await asyncio.sleep(0.6)
            wd = [t for t in rig.notify.times_of("WATCHDOG=1") if t >= t0 - 0.3]
            gap = max((b - a for a, b in pairwise(wd)), default=0.0)
            row.check("WATCHDOG=1 starves for the whole stall", gap >= stall_s)
            row.extra.setdefault("watchdog_gap_s", []).append(round(gap, 3))
            row.check("missed ticks counted", svc.stats.misses + svc.stats.skipped > bad0)
            row.extra.setdefault("state_after", []).append(svc.state.value)
            await wait_until(lambda: svc.state is not S.STOPPING, 4.0)
        _finish_row(row, rig)
    return row


def _try_arm(svc: Any) -> bool:
    try:
        if svc.state is S.FAULT:
            svc.arm()
        return svc.state is S.READY
    except Exception:  # noqa: BLE001 - not yet
        return False
