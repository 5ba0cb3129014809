"""The fake robot's sans-I/O core, driven with an injected clock (no sleeps, no sockets)."""

from __future__ import annotations

import json
import math

import pytest

from p3dx_rt.arcos import commands as C
from p3dx_rt.arcos.framing import Frame, StreamParser, frame
from p3dx_rt.arcos.packets import (
    ENCODER_PAC,
    SIP_MOVING,
    SIP_STOPPED,
    Sip,
    decode_config,
    decode_encoder,
    decode_sip,
    decode_sync_reply,
)
from p3dx_rt.arcos.units import Odometry, units_for_subclass
from p3dx_rt.drivers.fake import Conn, FakeFaults, FakeRobot, FakeRobotConfig, SonarMap


class Harness:
    """A fake robot plus a client-side parser and a hand-driven clock."""

    def __init__(self, config: FakeRobotConfig | None = None, faults: FakeFaults | None = None) -> None:
        self.robot = FakeRobot(config or FakeRobotConfig(), faults=faults)
        self.parser = StreamParser()
        self.t = 100.0
        self.frames: list[Frame] = []
        self.robot.connect(self.t)

    def send(self, packet: bytes) -> list[Frame]:
        out = self.parser.feed(self.robot.feed(packet, self.t))
        self.frames += out
        return out

    def run(self, seconds: float, *, pulse_every: float | None = 0.5, step: float = 0.05) -> list[Sip]:
        """Advance the clock in small steps, collecting SIPs; PULSE like a live client unless None."""
        sips: list[Sip] = []
        last_pulse = self.t
        end = self.t + seconds
        while self.t < end - 1e-9:
            self.t = min(end, self.t + step)
            if pulse_every is not None and self.t - last_pulse >= pulse_every - 1e-9:
                self.send(C.pulse())
                last_pulse = self.t
            for f in self.parser.feed(self.robot.tick(self.t)):
                self.frames.append(f)
                if f.type in (SIP_STOPPED, SIP_MOVING):
                    sips.append(decode_sip(f))
        return sips

    def open(self, enable: bool = True) -> None:
        for n in range(3):
            assert self.send(C.sync(n))
        self.send(C.open_(1))
        if enable:
            self.send(C.enable(1))


def vectors() -> list:
    from pathlib import Path

    return json.loads((Path(__file__).parent / "data" / "arcos-vectors.json").read_text())


# ---- handshake ---------------------------------------------------------------------------------


def test_syncs_echoed_exactly_and_sync2_reply_identity() -> None:
    h = Harness()
    r = h.robot
    assert r.feed(C.sync(0), h.t) == bytes.fromhex("FAFB03000000")
    assert r.conn is Conn.SYNC0
    assert r.feed(C.sync(1), h.t) == bytes.fromhex("FAFB03010001")
    reply = r.feed(C.sync(2), h.t)
    # the reference's example reply, byte for byte (checksum 55 9F)
    assert reply == frame(b"\x02FakeP3DX\x00Pioneer\x00p3dx-sh\x00")
    assert reply[-2:] == b"\x55\x9f"
    ident = decode_sync_reply(StreamParser().feed(reply)[0])
    assert (ident.name, ident.robot_class, ident.subclass) == ("FakeP3DX", "Pioneer", "p3dx-sh")
    assert r.conn is Conn.SYNCED and not r.streaming


def test_junk_before_sync0_is_skipped() -> None:
    h = Harness()
    assert h.robot.feed(b"WMS2\r" + b"\x00\xfa\x13" + C.sync(0), h.t) == C.sync(0)
    assert h.robot.parser.stats.junk_bytes == 8


def test_out_of_order_syncs_follow_mode_and_restart_mode() -> None:
    h = Harness()  # AMRISim style: follow the client's number
    assert h.robot.feed(C.sync(1), h.t) == C.sync(1)
    assert h.robot.feed(C.sync(0), h.t) == C.sync(0)  # client restarted
    assert h.robot.feed(C.sync(1), h.t) == C.sync(1)
    assert h.robot.feed(C.sync(2), h.t)[3] == 0x02
    h2 = Harness(FakeRobotConfig(sync_mode="restart"))  # ARCOS style: out of order -> back to SYNC0
    assert h2.robot.feed(C.sync(1), h2.t) == b""
    assert h2.robot.conn is Conn.WAIT
    assert h2.robot.feed(C.sync(0), h2.t) == C.sync(0)
    assert h2.robot.feed(C.sync(2), h2.t) == b""
    assert h2.robot.conn is Conn.WAIT


def test_open_with_or_without_argument_starts_sips_and_motors_start_disabled() -> None:
    for open_pkt in (C.open_(), C.open_(1)):
        h = Harness()
        for n in range(3):
            h.send(C.sync(n))
        assert h.run(0.5, pulse_every=None) == []  # nothing before OPEN (a PULSE would be a SYNC0)
        h.send(open_pkt)
        sips = h.run(2.0)
        assert 19 <= len(sips) <= 21  # one per 100 ms
        assert all(not s.motors_enabled for s in sips)
        assert all(s.type == SIP_STOPPED for s in sips)


def test_close_and_extra_close_while_waiting_are_harmless() -> None:
    h = Harness()
    h.open()
    assert h.run(0.3)
    h.send(C.close(1))
    assert h.robot.conn is Conn.WAIT and not h.robot.motors_enabled
    assert h.run(0.5, pulse_every=None) == []  # SIP timer stopped
    assert h.robot.feed(C.close(1), h.t) == b""  # a CLOSE 1 in WAIT is not a SYNC2
    assert h.robot.feed(C.open_(1), h.t) == b""  # OPEN 1 "to dislodge" before syncing does nothing
    assert h.robot.conn is Conn.WAIT
    h.open()
    assert h.run(0.3)


# ---- SIP contents ------------------------------------------------------------------------------


def test_sip_fields_are_realistic_and_within_200_bytes() -> None:
    h = Harness()
    h.open()
    sips = h.run(0.5)
    s = sips[-1]
    assert s.motors_enabled and s.sonar_enabled
    assert s.battery == 130 and s.battery_x10 == 130
    assert len(s.sonar) == 16 and {n for n, _ in s.sonar} == set(range(16))
    assert all(rng == 5000 for _, rng in s.sonar)  # nothing in range without a map
    assert s.rotvel == 0 and s.fault_flags == 0 and s.digin == 0xFF
    assert s.byte_count <= 200
    for f in h.frames:
        assert len(f.data) + 3 <= 200


def test_vel_ramps_at_300_mm_s2_and_sip_type_tracks_motion() -> None:
    h = Harness()
    h.open()
    h.send(C.vel(300))
    sips = h.run(0.5)
    v_half = (sips[-1].l_vel + sips[-1].r_vel) / 2
    assert 120 <= v_half <= 165  # 0.5 s at 300 mm/s^2 (plus servo lag)
    sips = h.run(2.0)
    assert sips[-1].type == SIP_MOVING
    assert abs(sips[-1].l_vel - 300) <= 3 and abs(sips[-1].r_vel - 300) <= 3
    # distance: 0.5 m during the 1 s ramp... x = v t - v^2/(2a) for t beyond the ramp
    x_mm = h.robot.pose[0] * 1000
    expected = 300 * 2.5 - 300**2 / (2 * 300)
    assert abs(x_mm - expected) < 25
    assert abs(sips[-1].xpos - x_mm) <= 31  # the SIP lags the pose by < one cycle
    h.send(C.vel(0))
    sips = h.run(2.5)  # 1 s ramp down + the servo settling
    assert sips[-1].type == SIP_STOPPED and sips[-1].l_vel == 0


def test_p3dx_subclass_reports_positions_in_0485_mm_units() -> None:
    h = Harness(FakeRobotConfig(subclass="p3dx"))
    h.open()
    h.send(C.vel(400))
    sips = h.run(2.0)
    units = units_for_subclass("p3dx")
    x_m = sips[-1].xpos * units.dist_conv / 1000
    assert abs(x_m - h.robot.pose[0]) < 0.05
    assert sips[-1].xpos > h.robot.pose[0] * 1000 * 1.9  # ~2.06 units per mm


def test_rvel_positive_turns_counter_clockwise_and_rotvel_is_tenths_deg() -> None:
    h = Harness()
    h.open()
    h.send(C.rvel(30))
    sips = h.run(2.0)
    assert sips[-1].rotvel == pytest.approx(300, abs=8)
    assert sips[-1].r_vel > 0 > sips[-1].l_vel
    assert 0 < sips[-1].thpos < 4096 // 4
    assert math.degrees(h.robot.pose[2]) == pytest.approx(30 * 2.0 - 30**2 / (2 * 100), abs=3)


def test_rotate_is_rvel() -> None:
    h = Harness()
    h.open()
    h.send(C.rotate(-20))
    h.run(1.0)
    assert math.degrees(h.robot.speeds[1]) == pytest.approx(-20, abs=1)


def test_vel2_sign_rule_negative_left_wheel() -> None:
    h = Harness()
    h.open()
    pkt = C.vel2(-100, 100)  # left -5 counts, right +5: ARIA sends 1B FB 04
    assert pkt[3:7] == bytes.fromhex("201BFB04")
    h.send(pkt)
    sips = h.run(2.0)
    assert sips[-1].l_vel == pytest.approx(-100, abs=4) and sips[-1].r_vel == pytest.approx(100, abs=4)
    assert h.robot.speeds[0] == pytest.approx(0, abs=0.005)
    assert h.robot.speeds[1] > 0  # in-place CCW turn


def test_setv_and_seta_limits() -> None:
    h = Harness()
    h.open()
    h.send(C.setv(200))
    h.send(C.seta(1000))
    h.send(C.vel(500))
    h.run(0.25)
    assert h.robot.plant.setpoint[0] == pytest.approx(0.2)  # SETA 1000: the ramp is done in 0.2 s
    h.run(1.0)
    assert h.robot.speeds[0] == pytest.approx(0.2, abs=0.005)  # capped by SETV
    h.send(C.seta(-100))  # deceleration only
    h.send(C.vel(0))
    h.run(1.0)
    assert h.robot.speeds[0] == pytest.approx(0.1, abs=0.02)  # 1 s at 100 mm/s^2 from 200
    h.send(C.setrv(10))
    h.send(C.setra(-50))
    h.send(C.rvel(90))
    h.run(1.5)
    assert math.degrees(h.robot.speeds[1]) == pytest.approx(10, abs=0.5)
    cfg = decode_config(h.send(C.config_request(1))[0])
    assert (cfg.trans_vel_max, cfg.trans_accel, cfg.trans_decel, cfg.rot_vel_max, cfg.rot_decel) == (
        200,
        1000,
        100,
        10,
        50,
    )
    h.send(C.setv(30000))  # capped by TransVelTop
    assert h.robot.limits.trans_vel_max == h.robot.config.trans_vel_top


def test_head_and_dhead_heading_control() -> None:
    h = Harness()
    h.open()
    h.send(C.head(90))
    sips = h.run(4.0)
    assert math.degrees(h.robot.pose[2]) == pytest.approx(90, abs=1.5)
    assert abs(h.robot.speeds[1]) < math.radians(1)
    assert sips[5].control == 1024  # heading set point in 4096ths
    h.send(C.dhead(-135))
    h.run(4.0)
    assert math.degrees(h.robot.pose[2]) == pytest.approx(-45, abs=1.5)
    h.send(C.head(-170))
    h.send(C.dhead(20))  # from the current heading (-45 ...), not the target
    h.run(0.05)
    assert math.degrees(h.robot.head_target) == pytest.approx(-25, abs=2)


def test_move_distance_control() -> None:
    h = Harness()
    h.open()
    h.send(C.move(500))
    h.run(5.0)
    assert h.robot.pose[0] * 1000 == pytest.approx(500, abs=10)
    assert abs(h.robot.speeds[0]) < 0.005
    h.send(C.move(-200))
    h.run(4.0)
    assert h.robot.pose[0] * 1000 == pytest.approx(300, abs=10)


def test_motion_ignored_until_enable_and_stop_keeps_motors_on() -> None:
    h = Harness()
    h.open(enable=False)
    h.send(C.vel(300))
    h.run(1.0)
    assert h.robot.speeds[0] == 0.0 and h.robot.ignored_commands >= 1
    h.send(C.enable(1))
    h.send(C.vel(300))
    h.run(1.5)
    assert h.robot.speeds[0] > 0.25
    h.send(C.stop())
    sips = h.run(2.5)
    assert h.robot.standing_still and sips[-1].motors_enabled


def test_estop_zeroes_fast_and_ignores_motion_until_stopped() -> None:
    h = Harness()
    h.open()
    h.send(C.vel(600))
    h.run(2.5)
    assert h.robot.speeds[0] > 0.55
    x0 = h.robot.pose[0]
    h.send(C.estop())
    h.send(C.vel(600))  # ignored: not stopped yet
    assert h.robot.estop_hold
    while h.robot.speeds[0] > 0.0:
        h.run(0.01, pulse_every=None, step=0.01)
    # braking distance far below the 0.6 m a normal 300 mm/s^2 stop from 600 mm/s needs
    assert h.robot.pose[0] - x0 < 0.15
    h.run(1.5, step=0.01)
    assert h.robot.standing_still
    assert not h.robot.estop_hold and h.robot.motors_enabled
    h.run(0.5)
    assert h.robot.standing_still  # the VEL sent during the hold was not stored
    h.send(C.vel(200))
    h.run(1.0)
    assert h.robot.speeds[0] > 0.15


def test_seto_resets_odometry_without_confusing_a_delta_tracking_client() -> None:
    h = Harness()
    h.open()
    h.send(C.setv(1200))
    h.send(C.seta(2000))
    h.send(C.vel(1200))
    sips = h.run(9.0)
    units = units_for_subclass("p3dx-sh")
    odo = Odometry(units)
    for s in sips:
        odo.update(s)
    x_before = odo.pose[0]
    assert x_before > 9.0  # far beyond 4096 mm
    h.send(C.vel(0))
    h.run(2.0)
    h.send(C.seto())
    assert h.robot.pose[0] == pytest.approx(0, abs=1e-9)
    prev = None
    for s in h.run(1.0):
        if prev is not None:
            assert abs(((s.xpos - prev.xpos + 0x4000) & 0x7FFF) - 0x4000) <= 4096
        prev = s
        odo.update(s)
    # the ARIA-style delta odometry followed the reset home instead of reading a +22 m jump
    assert abs(odo.pose[0] - h.robot.pose[0]) < 0.05


def test_sonar_map_ray_cast_and_sonar_off(tmp_path) -> None:
    m = tmp_path / "room.map"
    m.write_text("# a wall 1 m ahead\nline 1000 -3000 1000 3000\nbox -3000 2000 3000 2500\n")
    h = Harness(FakeRobotConfig(map_path=str(m)))
    h.open()
    s = h.run(0.3)[-1]
    ranges = dict(s.sonar)
    assert ranges[3] == pytest.approx((1000 - 166) / math.cos(math.radians(10)), abs=3)  # 10 deg sonar at x 166
    assert ranges[4] == ranges[3]
    assert ranges[2] == pytest.approx((1000 - 148) / math.cos(math.radians(30)), abs=3)
    assert ranges[0] == pytest.approx(2000 - 136, abs=3)  # left side sonar hits the box
    assert ranges[8] == 5000 and ranges[11] == 5000  # nothing behind / right
    h.send(C.sonar(0))
    s = h.run(0.3)[-1]
    assert s.sonar == () and not s.sonar_enabled
    with pytest.raises(ValueError, match="room2.map:1"):
        (tmp_path / "room2.map").write_text("circle 1 2 3\n")
        SonarMap.load(tmp_path / "room2.map")


def test_encoder_packets_after_each_sip() -> None:
    h = Harness()
    h.open()
    h.send(C.encode_command(C.Cmd.ENCODER, 2))
    h.send(C.vel(200))
    h.frames.clear()
    h.run(1.0)
    types = [f.type for f in h.frames]
    sip_idx = [i for i, t in enumerate(types) if t in (SIP_STOPPED, SIP_MOVING)]
    assert all(types[i + 1] == ENCODER_PAC for i in sip_idx[:-1])
    encs = [decode_encoder(f) for f in h.frames if f.type == ENCODER_PAC]
    assert encs[-1].left > encs[0].left > 0
    h.send(C.encode_command(C.Cmd.ENCODER, 0))
    h.frames.clear()
    h.run(0.5)
    assert ENCODER_PAC not in [f.type for f in h.frames]
    h.send(C.encode_command(C.Cmd.ENCODER, 1))
    h.frames.clear()
    h.run(0.5)
    assert [f.type for f in h.frames].count(ENCODER_PAC) == 1


def test_config_answer_has_nonzero_limits() -> None:
    h = Harness()
    h.open()
    cfg = decode_config(h.send(C.config_request(1))[0])
    assert cfg.trans_vel_top > 0 and cfg.rot_vel_top > 0 and cfg.trans_vel_max > 0 and cfg.rot_vel_max > 0
    assert (cfg.trans_accel, cfg.trans_decel, cfg.rot_accel, cfg.rot_decel) == (300, 300, 100, 100)
    assert cfg.sip_cycle == 100 and cfg.watchdog == 2000 and cfg.subclass == "p3dx-sh"
    assert decode_config(h.send(C.config_request())[0]).name == "FakeP3DX"


def test_unknown_and_passive_commands() -> None:
    h = Harness()
    h.open()
    h.send(C.encode_command(199, 5))
    h.send(C.encode_command(C.Cmd.BUMPSTALL, 3))
    h.send(C.pulse())
    h.send(C.encode_command(C.Cmd.SOUNDTOG, 0))
    assert h.robot.unknown_commands == 1 and h.robot.bumpstall == 3
    assert [c.cmd for _, c in h.robot.received_commands][-4:] == [199, 44, 0, 92]
    # a packet with a broken checksum is dropped and counted
    bad = bytearray(C.vel(300))
    bad[-1] ^= 1
    h.send(bytes(bad))
    assert h.robot.parser.stats.bad_checksums == 1 and h.robot.vel_cmd == 0


def test_watchdog_halts_after_2s_silence_and_resumes_on_packets() -> None:
    h = Harness()
    h.open()
    h.send(C.vel(300))
    h.run(2.0)  # pulsing: no trip
    assert h.robot.watchdog_trips == 0
    last = h.t
    h.run(1.9, pulse_every=None, step=0.01)
    assert h.robot.watchdog_trips == 0 and h.robot.speeds[0] > 0.29
    h.run(0.15, pulse_every=None, step=0.01)
    assert h.robot.watchdog_trips == 1 and h.robot.watchdog_tripped
    trip_t = [t for t, e in h.robot.events if e == "watchdog:halt"][0]
    assert 2.0 <= trip_t - last <= 2.0 + 0.011
    h.run(1.2, pulse_every=None)
    assert h.robot.speeds[0] < 0.01  # halted with the normal deceleration
    h.run(1.0, pulse_every=None)
    assert h.robot.standing_still
    h.send(C.pulse())  # packets return -> commanded motion resumes
    assert not h.robot.watchdog_tripped
    h.run(1.5)
    assert h.robot.speeds[0] == pytest.approx(0.3, abs=0.01)


def test_new_session_resets_pose_and_limits() -> None:
    h = Harness()
    h.open()
    h.send(C.setv(100))
    h.send(C.vel(300))
    h.run(2.0)
    assert h.robot.pose[0] > 0.1
    h.send(C.close(1))
    h.run(2.5, pulse_every=None)
    assert h.robot.standing_still
    h.robot.disconnect(h.t)
    h.robot.connect(h.t)
    h.open()
    assert h.robot.pose == (0.0, 0.0, 0.0)
    assert h.robot.limits.trans_vel_max == h.robot.config.trans_vel_max
    assert h.robot.sessions == 2


def test_faults_corrupt_sips_and_pause() -> None:
    h = Harness(faults=FakeFaults(corrupt_sip_every=4))
    h.open()
    sips = h.run(2.0)
    assert len(sips) == 15 and h.parser.stats.bad_checksums == 5
    h.robot.faults.sips_paused = True
    assert h.run(1.0) == []
    assert h.robot.streaming


def test_heavier_payload_responds_slower_when_torque_limited() -> None:
    times = {}
    for mass in ("10", "60"):
        h = Harness(FakeRobotConfig(mass=mass))
        h.open()
        h.send(C.seta(2000))
        h.send(C.setv(1000))
        h.send(C.vel(1000))
        t0 = h.t
        while h.robot.speeds[0] < 0.95 and h.t - t0 < 5:
            h.run(0.02, pulse_every=None, step=0.01)
        times[mass] = h.t - t0
    assert times["60"] > 1.5 * times["10"]


def test_mass_schedule_ramp_changes_plant_mass() -> None:
    h = Harness(FakeRobotConfig(mass="12:16:90"))
    assert h.robot.plant.mass_kg == pytest.approx(12)
    h.open()
    h.run(45.0, step=0.5)
    assert h.robot.plant.mass_kg == pytest.approx(14, abs=0.05)


def test_config_validation_messages() -> None:
    with pytest.raises(ValueError, match="subclass"):
        FakeRobotConfig(subclass="amigo")
    with pytest.raises(ValueError, match="sip_ms"):
        FakeRobotConfig(sip_ms=1000)
    with pytest.raises(ValueError, match="mass schedule"):
        FakeRobotConfig(mass="heavy")
    cfg = FakeRobotConfig.from_options({"subclass": "p3dx", "mass": "12:16:90", "sip_ms": "50", "seed": "1"})
    assert (cfg.subclass, cfg.sip_ms, cfg.seed) == ("p3dx", 50, 1)
    with pytest.raises(ValueError, match="config="):
        FakeRobotConfig.from_options({"config": "maybe"})


def test_shared_vectors_handshake_bytes_and_every_command_vector_is_understood() -> None:
    vec = {v["name"]: bytes.fromhex(v["hex"]) for v in vectors()}
    h = Harness()
    r = h.robot
    assert (
        r.feed(vec["SYNC0 (client->robot; robot echoes identical bytes)"], h.t)
        == vec["SYNC0 (client->robot; robot echoes identical bytes)"]
    )
    assert (
        r.feed(vec["SYNC1 (client->robot; robot echoes identical bytes)"], h.t)
        == vec["SYNC1 (client->robot; robot echoes identical bytes)"]
    )
    assert r.feed(vec["SYNC2 (client->robot)"], h.t) == vec["SYNC2 reply (robot->client) with name/class/subclass"]
    r.feed(vec["OPEN as ARIA sends it (int argument 1)"], h.t)
    assert r.streaming
    for v in vectors():
        d = v.get("fields", {})
        if (
            not isinstance(d, dict)
            or d.get("direction") in ("robot->client", "both")
            or not isinstance(d.get("id"), int)
        ):
            continue
        if d["id"] in (1, 2):  # OPEN/CLOSE would end this session
            continue
        n_before = len(r.received_commands)
        r.feed(bytes.fromhex(v["hex"]), h.t)
        assert len(r.received_commands) == n_before + 1, v["name"]
        assert r.received_commands[-1][1].cmd == d["id"], v["name"]
    assert r.unknown_commands == 0
    assert r.parser.stats.bad_checksums == 0


def test_stop_button_cuts_motors_until_released_and_reenabled() -> None:
    h = Harness()
    h.open()
    h.send(C.vel(300))
    h.run(1.5)
    h.robot.press_stop_button()
    s = h.run(0.3)[-1]
    assert s.estop_pressed and s.estall and not s.motors_enabled
    h.send(C.enable(1))  # refused while the button is down
    h.send(C.vel(300))
    h.run(1.5)
    assert not h.robot.motors_enabled and h.robot.standing_still
    h.robot.release_stop_button()
    s = h.run(0.2)[-1]
    assert not s.estop_pressed and s.estall and not s.motors_enabled
    h.send(C.enable(1))
    s = h.run(0.2)[-1]
    assert s.motors_enabled and not s.estall


def test_bumpers_reported_and_bumpstall_halts() -> None:
    h = Harness()
    h.open()
    h.robot.set_bumpers(front=0b00100)
    s = h.run(0.2)[-1]
    assert s.bumpers_front == 0b00100 and s.bumpers_rear == 0 and not s.stall_left
    h.robot.set_bumpers()
    h.send(C.bumpstall(1))  # stall on front contact
    h.send(C.vel(300))
    h.run(1.5)
    h.robot.set_bumpers(front=0b00001)
    h.send(C.vel(300))  # refused while stalled
    s = h.run(2.5)[-1]
    assert s.stall_left and s.stall_right and h.robot.standing_still
    h.robot.set_bumpers(rear=0b10000)  # rear contact does not stall with BUMPSTALL 1
    assert not h.robot.bump_stalled
    with pytest.raises(ValueError, match="front bumper mask"):
        h.robot.set_bumpers(front=0x100)
