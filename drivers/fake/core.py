"""The fake robot's sans-I/O ARCOS core: bytes and time in, bytes and events out; no server, no file.

``feed(data, now) -> bytes`` takes client bytes and returns the immediate replies (sync echoes, CONFIG);
``tick(now) -> bytes`` advances the body and the timers (SIP cycle, watchdog, sonar firing) and
returns what the robot sends on its own. Things a server must act on come out of `take_events`
(the client's CLOSE, one ground-truth sample per SIP). Time is always passed in, so tests drive it
with an injected clock; the servers in `servers.py` use ``clock``.

Size: the ARCOS command table and the connection state machine of the firmware are one piece
(every command reads and writes the same connection and motion state); the body, the world, the
sonar, the packet encoding and the servers are their own modules.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from p3dx_rt.arcos import commands as C
from p3dx_rt.arcos.commands import Cmd, Command, decode_command
from p3dx_rt.arcos.framing import StreamParser, frame
from p3dx_rt.arcos.packets import SyncReply, encode_sync_reply
from p3dx_rt.arcos.units import units_for_subclass
from p3dx_rt.params import MassSchedule, RobotParams

from . import packets_out
from .body import Body, FakeEvent, TruthSample, wrap_pi
from .config import BAUDS, CONTROL_DT, Conn, FakeFaults, FakeRobotConfig
from .sonar import SonarRing
from .world import Contact, World


@dataclass(slots=True)
class _Limits:
    trans_vel_max: float
    rot_vel_max: float
    trans_accel: float
    trans_decel: float
    rot_accel: float
    rot_decel: float


class FakeRobot:
    """ARCOS server core + body. ``clock`` is used only by the servers; the core takes ``now``.

    World API (for tests and the collision guard): `world` (`World`: ``set_box``, ``set_segment``,
    ``remove``), `true_pose`, `truth` (the last `TruthSample`), `truth_history`, `contact`.
    """

    def __init__(
        self,
        config: FakeRobotConfig | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        faults: FakeFaults | None = None,
        history: int = 100_000,
    ) -> None:
        self.config = config or FakeRobotConfig()
        self.clock = clock
        self.faults = faults or FakeFaults()
        self.rng = random.Random(self.config.seed)
        self.world = World.load(self.config.map_path) if self.config.map_path else World()
        self.units = units_for_subclass(self.config.subclass)
        c = self.config
        self.params = RobotParams(
            trans_accel_m_s2=c.trans_accel / 1000,
            trans_decel_m_s2=c.trans_decel / 1000,
            rot_accel_deg_s2=c.rot_accel,
            rot_decel_deg_s2=c.rot_decel,
            trans_vel_max_m_s=c.trans_vel_top / 1000,
            rot_vel_max_deg_s=c.rot_vel_top,
        )
        self.mass_schedule = MassSchedule.parse(c.mass) if c.mass else MassSchedule.constant(self.params.mass_kg)
        self.body = Body(c, self.params, self.mass_schedule, self.world)
        self.plant = self.body.plant
        self.odometry = self.body.odometry
        self.sonar = SonarRing(c, self.rng)
        self.truth: TruthSample | None = None
        self.truth_history: collections.deque[TruthSample] = collections.deque(maxlen=history)
        self._events: collections.deque[FakeEvent] = collections.deque(maxlen=10_000)
        self._was_bump_stalled = False
        self.parser = StreamParser(known_types=None)
        self.received_commands: collections.deque[tuple[float, Command]] = collections.deque(maxlen=history)
        self.unknown_commands = 0
        self.ignored_commands = 0
        self.sips_sent = 0
        self.watchdog_trips = 0
        self.sessions = 0
        self.events: collections.deque[tuple[float, str]] = collections.deque(maxlen=1000)
        self.line_baud = c.serial_baud
        self._t: float | None = None
        self._next_sip = math.inf
        self._last_rx = -math.inf
        self._t_now = 0.0
        self._pending_junk = b""
        self.connected = False
        self.stop_button = False  # the red STOP button is pressed
        self.estall = False  # motors cut by the button; cleared by ENABLE 1 after release
        self.forced_bumpers = (0, 0)  # (front, rear) masks set from Python, bit k = segment k
        self.forced_stall = (False, False)  # (left, right) wheel stall bits set from Python
        self._glide = [0.0, 0.0]
        self._reset_session_state()

    def _push_limits(self) -> None:
        lim = self.limits
        self.body.push_limits(
            lim.trans_vel_max, lim.rot_vel_max, lim.trans_accel, lim.trans_decel, lim.rot_accel, lim.rot_decel
        )

    # -- session state -------------------------------------------------------------------------
    def _reset_session_state(self) -> None:
        c = self.config
        self.conn = Conn.WAIT
        self.motors_enabled = False
        self.limits = _Limits(c.trans_vel_max, c.rot_vel_max, c.trans_accel, c.trans_decel, c.rot_accel, c.rot_decel)
        self.trans_mode = "vel"  # "vel" | "move"
        self.vel_cmd = 0.0  # mm/s
        self.move_remaining = 0.0  # mm
        self.rot_mode = "vel"  # "vel" | "head"
        self.rvel_cmd = 0.0  # deg/s
        self.head_target = 0.0  # rad, odometry frame
        self.estop_hold = False
        self.watchdog_tripped = False
        self.sonar_on = True
        self.encoder_mode = 0
        self.bumpstall = 0
        self.sonar.reset()
        self._sip_count = 0
        self._push_limits()

    def _reset_odometry(self) -> None:
        """Reported odometry back to (0, 0, 0) (each new session, like MobileSim)."""
        self.odometry.reset()
        self._glide = [0.0, 0.0]
        self.body.enc_left = self.body.enc_right = 0.0

    @property
    def streaming(self) -> bool:
        return self.conn is Conn.OPEN

    @property
    def pose(self) -> tuple[float, float, float]:
        """Encoder odometry the robot reports (m, m, rad; slip, noise and calibration errors included),
        without the SETO glide."""
        return self.odometry.pose

    @property
    def true_pose(self) -> tuple[float, float, float]:
        """Pose in the world (map) frame, m, m, rad."""
        return self.body.true_pose

    @property
    def speeds(self) -> tuple[float, float]:
        """True (v m/s, omega rad/s)."""
        return self.body.speeds

    @property
    def standing_still(self) -> bool:
        v, w = self.body.speeds
        return abs(v) < 0.002 and abs(w) < math.radians(0.5)

    @property
    def enc_left(self) -> float:
        return self.body.enc_left

    @property
    def enc_right(self) -> float:
        return self.body.enc_right

    @property
    def contact(self) -> Contact:
        """The footprint's current contact with the world (bumper masks, touching segments)."""
        return self.body.contact

    @property
    def bumpers(self) -> tuple[int, int]:
        """(front, rear) bumper masks: world contact plus any set with `set_bumpers`."""
        c = self.body.contact
        return c.front | self.forced_bumpers[0], c.rear | self.forced_bumpers[1]

    def take_events(self) -> list[FakeEvent]:
        """Events since the last call (bounded: the oldest are dropped if nobody takes them)."""
        out = list(self._events)
        self._events.clear()
        return out

    # -- physical inputs (tests, demos) --------------------------------------------------------
    def press_stop_button(self) -> None:
        """The red STOP button: motors cut at once (E-stall), FLAGS bits 5 and 6 set."""
        self.stop_button = True
        self.estall = True
        self.motors_enabled = False
        self._zero_setpoints()
        self.estop_hold = True
        self.plant.estop()
        self.events.append((self._t or 0.0, "stop button pressed"))

    def release_stop_button(self) -> None:
        """Bit 5 clears; the motors stay off (bit 6) until the client sends ENABLE 1."""
        self.stop_button = False
        self.events.append((self._t or 0.0, "stop button released"))

    def set_bumpers(self, front: int = 0, rear: int = 0) -> None:
        """Bumper contact as segment masks (5 segments on a P3-DX). With BUMPSTALL enabled for that
        side, contact halts the robot and sets both stall bits until it clears."""
        for label, m in (("front", front), ("rear", rear)):
            if not 0 <= m <= 0x7F:
                raise ValueError(f"{label} bumper mask must be 0..0x7F (bit k = segment k), got {m}")
        self.forced_bumpers = (front, rear)
        self._check_bumpstall()

    def set_stall(self, left: bool = False, right: bool = False) -> None:
        """Report a wheel stall (the SIP's stall bits) on the given sides, as an overloaded motor would."""
        self.forced_stall = (bool(left), bool(right))

    def set_battery(self, volts: float) -> None:
        """The battery voltage the SIPs report from now on (0.1 V resolution, as the firmware's)."""
        if not (isinstance(volts, (int, float)) and 0 <= volts <= 25.5):
            raise ValueError(f"battery voltage must be 0..25.5 V, got {volts!r}")
        self.config = dataclasses.replace(self.config, battery_dv=round(volts * 10))

    def set_sonar_dropout(self, fraction: float) -> None:
        """From now on each sonar reading is lost (reads max range) with this probability."""
        if not (isinstance(fraction, (int, float)) and 0 <= fraction <= 1):
            raise ValueError(f"sonar dropout must be a probability 0..1, got {fraction!r}")
        self.config = dataclasses.replace(self.config, sonar_dropout=float(fraction))
        self.sonar.config = self.config

    @property
    def bump_stalled(self) -> bool:
        front, rear = self._stalled_sides()
        return front or rear

    def _stalled_sides(self) -> tuple[bool, bool]:
        front, rear = self.bumpers
        return bool(front and self.bumpstall & 1), bool(rear and self.bumpstall & 2)

    def _check_bumpstall(self) -> None:
        """BUMPSTALL: contact on an enabled side halts the robot (motion away from it stays allowed)."""
        stalled = self.bump_stalled
        if stalled and not self._was_bump_stalled:
            self._zero_setpoints()
            self.plant.stop()
            self.events.append((self._t or 0.0, "bumpstall"))
        self._was_bump_stalled = stalled

    def command_names(self) -> list[str]:
        return [cmd.name for _, cmd in self.received_commands]

    def stats(self) -> dict[str, Any]:
        return {
            "conn": self.conn.value,
            "connected": self.connected,
            "motors_enabled": self.motors_enabled,
            "sips_sent": self.sips_sent,
            "watchdog_trips": self.watchdog_trips,
            "unknown_commands": self.unknown_commands,
            "sessions": self.sessions,
            "parser": self.parser.stats.as_dict(),
            "line_baud": self.line_baud,
        }

    # -- connection events (called by the servers) ---------------------------------------------
    def connect(self, now: float) -> None:
        """A new client link (TCP accept, in-process attach, pty created): wait for SYNC0."""
        self._advance_to(now)
        self.connected = True
        self.parser.reset()
        self._end_session(now, "connect")
        self._last_rx = now

    def disconnect(self, now: float) -> None:
        """The client link went away (TCP drop, detach): stop and wait for the next client."""
        self._advance_to(now)
        self.connected = False
        self._end_session(now, "disconnect")

    def _end_session(self, now: float, why: str) -> None:
        was_open = self.conn is Conn.OPEN
        if was_open:
            self.events.append((now, f"close:{why}"))
        self._reset_session_state()
        if was_open and why == "CLOSE":
            self._events.append(FakeEvent("closed", now))
        self.line_baud = self.config.serial_baud
        self._next_sip = math.inf

    # -- bytes in --------------------------------------------------------------------------------
    def feed(self, data: bytes, now: float) -> bytes:
        """Process client bytes; returns the immediate replies (sync echoes, CONFIG packets)."""
        self._advance_to(now)
        out: list[bytes] = []
        for fr in self.parser.feed(data, now):
            self._last_rx = now
            if self.watchdog_tripped:
                self.watchdog_tripped = False
                self.events.append((now, "watchdog:resume"))
            cmd = decode_command(fr)
            self.received_commands.append((now, cmd))
            reply = self._handle(cmd, now)
            if reply:
                out.append(reply)
        return b"".join(out)

    def _sync_reply(self, n: int) -> bytes:
        if self.faults.drop_sync_replies > 0:
            self.faults.drop_sync_replies -= 1
            self.events.append((0.0, f"dropped sync{n} reply"))
            return b""
        junk, self.faults.junk_before_reply = self.faults.junk_before_reply, b""
        if n < 2:
            return junk + frame(bytes((n,)))
        c = self.config
        return junk + encode_sync_reply(SyncReply(c.name, c.robot_class, c.subclass))

    def _handle(self, cmd: Command, now: float) -> bytes:
        n = cmd.cmd
        bare = not cmd.raw
        if self.conn is not Conn.OPEN:
            return self._handle_unopened(cmd, bare, now)
        if n == Cmd.PULSE:
            return b""
        if n == Cmd.CLOSE:
            self._end_session(now, "CLOSE")
            return b""
        if n == Cmd.OPEN:
            return b""  # already open
        return self._handle_open(cmd, now)

    def _handle_unopened(self, cmd: Command, bare: bool, now: float) -> bytes:
        n = cmd.cmd
        if n in (0, 1, 2) and bare:
            expected = {Conn.WAIT: 0, Conn.SYNC0: 1, Conn.SYNC1: 2, Conn.SYNCED: 3}[self.conn]
            if n != expected and self.config.sync_mode == "restart" and not (n == 2 and self.conn is Conn.SYNCED):
                # real ARCOS: an out-of-order sync restarts the handshake at SYNC0
                self.conn = Conn.WAIT
                if n != 0:
                    return b""
            if n == 1 and self.conn is Conn.SYNCED:
                return self._open(now)  # bare OPEN after SYNC2 (the manual's form)
            self.conn = (Conn.SYNC0, Conn.SYNC1, Conn.SYNCED)[n]
            return self._sync_reply(n)
        if n == Cmd.OPEN and self.conn is Conn.SYNCED:
            return self._open(now)  # ARIA's OPEN with int 1
        # CLOSE 1 from a client that thinks we are still open, OPEN 1 "to dislodge", anything else
        self.ignored_commands += 1
        return b""

    def _open(self, now: float) -> bytes:
        self._reset_session_state()
        self.conn = Conn.OPEN
        self.sessions += 1
        self._reset_odometry()
        self._next_sip = now + self.config.sip_ms / 1000
        self.events.append((now, "open"))
        return b""

    def _motion_allowed(self, v_mm_s: float = 0.0) -> bool:
        """No motion while E_STOP holds; no translation toward a bumper side that BUMPSTALL halted."""
        front, rear = self._stalled_sides()
        return (
            not self.estop_hold and not (front and v_mm_s >= 0) and not (rear and v_mm_s <= 0)
            if (front or rear)
            else not self.estop_hold
        )

    def _handle_open(self, cmd: Command, now: float) -> bytes:
        n, arg = cmd.cmd, cmd.int_arg
        lim, c = self.limits, self.config
        if n == Cmd.ENABLE:
            on = bool(arg)
            if on and self.stop_button:
                self.ignored_commands += 1  # the button cuts the motors until it is released
                return b""
            if on:
                self.estall = False
            if on != self.motors_enabled:
                self.motors_enabled = on
                self._zero_setpoints()
        elif n in (Cmd.VEL, Cmd.MOVE, Cmd.RVEL, Cmd.ROTATE, Cmd.VEL2, Cmd.HEAD, Cmd.DHEAD, Cmd.DCHEAD):
            v_req = float(arg or 0) if n in (Cmd.VEL, Cmd.MOVE) else 0.0
            if n == Cmd.VEL2 and arg is not None:
                v_req = sum(C.vel2_split(arg)) / 2
            if arg is None or not self.motors_enabled or not self._motion_allowed(v_req):
                self.ignored_commands += 1
                return b""
            if n == Cmd.VEL:
                self.trans_mode, self.vel_cmd = "vel", float(arg)
            elif n == Cmd.MOVE:
                self.trans_mode, self.move_remaining = "move", float(arg)
            elif n in (Cmd.RVEL, Cmd.ROTATE):
                self.rot_mode, self.rvel_cmd = "vel", float(arg)
            elif n == Cmd.VEL2:
                left, right = C.vel2_split(arg)
                vl, vr = left * C.VEL2_DIVISOR, right * C.VEL2_DIVISOR
                self.trans_mode, self.vel_cmd = "vel", (vl + vr) / 2
                self.rot_mode = "vel"
                self.rvel_cmd = math.degrees((vr - vl) / (self.params.axle_distance_m * 1000))
            else:
                th = self.pose[2]
                if n == Cmd.HEAD:
                    target = math.radians(arg)
                elif n == Cmd.DHEAD:
                    target = th + math.radians(arg)
                else:  # DCHEAD: relative to the last heading set point
                    base = self.head_target if self.rot_mode == "head" else th
                    target = base + math.radians(arg)
                self.rot_mode, self.head_target = "head", wrap_pi(target)
        elif n == Cmd.SETV and arg is not None:
            lim.trans_vel_max = float(min(abs(arg), c.trans_vel_top))
        elif n == Cmd.SETRV and arg is not None:
            lim.rot_vel_max = float(min(abs(arg), c.rot_vel_top))
        elif n == Cmd.SETA and arg:
            if arg > 0:
                lim.trans_accel = float(min(arg, c.trans_accel_top))
            else:
                lim.trans_decel = float(min(-arg, c.trans_accel_top))
        elif n == Cmd.SETRA and arg:
            if arg > 0:
                lim.rot_accel = float(min(arg, c.rot_accel_top))
            else:
                lim.rot_decel = float(min(-arg, c.rot_accel_top))
        elif n == Cmd.STOP:
            self._zero_setpoints()
            self.plant.stop()
        elif n == Cmd.E_STOP:
            self._zero_setpoints()
            self.estop_hold = True
            self.plant.estop()
        elif n == Cmd.SETO:
            self._seto()
        elif n == Cmd.SONAR and arg is not None:
            self.sonar_on = arg != 0
            self.sonar.set_enabled(self.sonar_on)
        elif n == Cmd.SONARCYCLE and arg is not None:
            if not self.sonar.set_cycle(arg):
                self.ignored_commands += 1
        elif n == Cmd.ENCODER and arg is not None:
            self.encoder_mode = max(0, arg)
        elif n == Cmd.BUMPSTALL and arg is not None:
            self.bumpstall = arg
        elif n == Cmd.CONFIG:
            return packets_out.config_packet(self) if c.answer_config else b""
        elif n in (Cmd.TICKSMM, Cmd.DRIFTFACTOR, Cmd.REVCOUNT):
            self._calibrate(n, arg, now)
        elif n == Cmd.HOSTBAUD and arg is not None:
            if c.honour_hostbaud and 0 <= arg < len(BAUDS):
                self.line_baud = BAUDS[arg]
                self.events.append((now, f"hostbaud:{self.line_baud}"))
        elif n in (
            Cmd.POLLING,
            Cmd.SAY,
            Cmd.SOUNDTOG,
            Cmd.IOREQUEST,
            Cmd.DIGOUT,
            Cmd.JOYINFO,
            Cmd.JOYDRIVE,
            Cmd.E_STALL,
            Cmd.ADSEL,
            Cmd.BATTEST,
            Cmd.GYRO,
        ):
            pass  # accepted, no visible effect in this emulation
        else:
            self.unknown_commands += 1
        if n in (Cmd.SETV, Cmd.SETRV, Cmd.SETA, Cmd.SETRA):
            self._push_limits()
        return b""

    def _calibrate(self, n: int, arg: int | None, now: float) -> None:
        """TICKSMM / DRIFTFACTOR / REVCOUNT: new working odometry constants (out of range: ignored)."""
        odo = self.odometry
        if arg is None or (n != Cmd.DRIFTFACTOR and arg <= 0):
            self.ignored_commands += 1
            return
        if n == Cmd.TICKSMM:
            odo.ticks_mm = arg
        elif n == Cmd.DRIFTFACTOR:
            odo.drift_factor = arg
        else:
            odo.rev_count = arg
        self._push_limits()
        self.events.append((now, f"calibration:{Cmd(n).name}={arg}"))

    def _zero_setpoints(self) -> None:
        self.trans_mode, self.vel_cmd, self.move_remaining = "vel", 0.0, 0.0
        self.rot_mode, self.rvel_cmd = "vel", 0.0

    def _seto(self) -> None:
        """SETO: odometry back to (0, 0, 0); raw x/y glide home in <= MAX_RAW_STEP steps (see docs)."""
        x, y, _ = self.pose
        conv = self.config.dist_conv
        gx = self._glide[0] + x * 1000 / conv
        gy = self._glide[1] + y * 1000 / conv
        self.odometry.reset()
        self._glide = [gx, gy]
        if self.rot_mode == "head":
            self.rot_mode, self.rvel_cmd = "vel", 0.0

    # -- time ----------------------------------------------------------------------------------
    def next_deadline(self) -> float:
        """The next time `tick` has something to do (SIP, watchdog) - at most one control step away while moving."""
        nxt = self._next_sip
        if self.conn is Conn.OPEN and not self.watchdog_tripped:
            nxt = min(nxt, self._last_rx + self.config.watchdog_ms / 1000)
        return nxt

    def tick(self, now: float) -> bytes:
        """Advance plant and timers to ``now``; returns SIPs (and ENCODER packets) that fell due."""
        self._advance_to(now)
        self._t_now = now
        out: list[bytes] = []
        if self.conn is Conn.OPEN:
            if (
                not self.watchdog_tripped
                and not self.faults.ignore_watchdog
                and now - self._last_rx >= self.config.watchdog_ms / 1000
            ):
                self.watchdog_tripped = True
                self.watchdog_trips += 1
                self.events.append((now, "watchdog:halt"))
            if now >= self._next_sip:
                if not self.faults.sips_paused:
                    out.append(packets_out.sip_bytes(self))
                    if self.encoder_mode:
                        out.append(packets_out.encoder_bytes(self))
                        if self.encoder_mode == 1:
                            self.encoder_mode = 0
                cycle = self.config.sip_ms / 1000
                self._next_sip += cycle
                if self._next_sip <= now:  # fell behind (slow host): do not burst
                    self._next_sip = now + cycle
        junk, self._pending_junk = self._pending_junk, b""
        return junk + b"".join(out)

    def _advance_to(self, now: float) -> None:
        if self._t is None:
            self._t = now
            return
        dt_total = now - self._t
        if dt_total <= 0:
            return
        if dt_total > 10.0:  # a clock jump: do not spend seconds simulating it
            self._t = now - 10.0
            dt_total = 10.0
        steps = max(1, math.ceil(dt_total / CONTROL_DT - 1e-9))
        h = dt_total / steps
        t0 = self._t
        for k in range(steps):
            self._control_step(h, t0 + (k + 1) * h)
        self._t = now

    def _control_step(self, h: float, t_end: float) -> None:
        """ARCOS's position/heading modes turn into (v, omega) commands; the plant ramps and servos them."""
        lim = self.limits
        active = self.conn is Conn.OPEN and self.motors_enabled and not self.watchdog_tripped
        if self.estop_hold:
            v, w = self.body.speeds
            if self.plant.setpoint == (0.0, 0.0) and abs(v) < 0.005 and abs(w) < math.radians(1):
                self.estop_hold = False
        else:
            v_des = w_des = 0.0
            if active:
                if self.trans_mode == "vel":
                    v_des = max(-lim.trans_vel_max, min(lim.trans_vel_max, self.vel_cmd))
                else:
                    rem = self.move_remaining
                    if abs(rem) < 2.0:
                        self.trans_mode, self.vel_cmd = "vel", 0.0
                    else:
                        v_des = math.copysign(min(lim.trans_vel_max, math.sqrt(2 * lim.trans_decel * abs(rem))), rem)
                if self.rot_mode == "vel":
                    w_des = max(-lim.rot_vel_max, min(lim.rot_vel_max, self.rvel_cmd))
                else:
                    err = math.degrees(wrap_pi(self.head_target - self.pose[2]))
                    if abs(err) >= 0.5:
                        w_des = math.copysign(min(lim.rot_vel_max, math.sqrt(2 * lim.rot_decel * abs(err))), err)
            front, rear = self._stalled_sides()
            if (front and v_des > 0) or (rear and v_des < 0):
                v_des = 0.0
            self.body.set_command(v_des, math.radians(w_des))
        x0, y0, th0 = self.pose
        self.body.advance(h)
        self._check_bumpstall()
        self.sonar.fire_due(t_end, self.body._pose_mm(), self.world)
        if self.trans_mode == "move":
            x1, y1, _ = self.pose
            self.move_remaining -= ((x1 - x0) * math.cos(th0) + (y1 - y0) * math.sin(th0)) * 1000
