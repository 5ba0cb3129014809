"""Packets the fake robot sends on its own (SIP, ENCODER) and on request (CONFIG), built with the codec.

Every value goes through `p3dx_rt.arcos.units.RobotUnits` (the SI -> wire helpers the client
inverts) and `p3dx_rt.arcos.packets`' encoders, so the fake cannot drift from our own decoder.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from p3dx_rt.arcos.packets import (
    SIP_MOVING,
    SIP_STOPPED,
    ConfigPacket,
    EncoderPacket,
    Sip,
    encode_config,
    encode_encoder,
    encode_sip,
)

from .body import FakeEvent
from .config import BAUDS, MAX_RAW_STEP

if TYPE_CHECKING:
    from .core import FakeRobot


def raw_pose(r: FakeRobot) -> tuple[int, int, int]:
    """SIP x, y, th in wire units (through the codec's unit helpers), with the SETO glide."""
    x, y, th = r.pose
    u = r.units
    for i in (0, 1):  # SETO glide: at most MAX_RAW_STEP per SIP
        g = r._glide[i]
        r._glide[i] = 0.0 if abs(g) <= MAX_RAW_STEP else g - math.copysign(MAX_RAW_STEP, g)
    return (u.m_to_pos(x + u.pos_to_m(r._glide[0])), u.m_to_pos(y + u.pos_to_m(r._glide[1])), u.rad_to_heading(th))


def flags(r: FakeRobot) -> int:
    f = 1 if r.motors_enabled else 0
    if r.sonar_on:
        f |= 0b11110
    if r.stop_button:
        f |= 1 << 5
    if r.estall:
        f |= 1 << 6
    return f


def stall_bumpers(r: FakeRobot) -> int:
    front, rear = r.bumpers
    v = (front << 9) | (rear << 1)
    if r.bump_stalled or r.body.pushing:
        v |= 0x0101
    left, right = r.forced_stall
    v |= (0x0001 if left else 0) | (0x0100 if right else 0)
    r.body.pushing = False  # reported once per SIP; set again while still pushing
    return v


def sip_bytes(r: FakeRobot) -> bytes:
    u = r.units
    rx, ry, rth = raw_pose(r)
    vl, vr = r.body.reported_wheels()
    lv, rv = u.m_s_to_vel(vl), u.m_s_to_vel(vr)
    rotvel = u.rad_s_to_rotvel(r.body.reported_omega())
    moving = lv != 0 or rv != 0 or rotvel != 0
    control = u.rad_to_heading(r.head_target) if r.rot_mode == "head" else 0
    sip = Sip(
        type=SIP_MOVING if moving else SIP_STOPPED,
        xpos=rx,
        ypos=ry,
        thpos=rth,
        l_vel=lv,
        r_vel=rv,
        battery=r.config.battery_dv,
        stall_bumpers=stall_bumpers(r),
        control=control,
        flags=flags(r),
        compass=0,
        sonar=r.sonar.take(r.body._pose_mm(), r.world) if r.sonar_on else (),
        grip_state=0,
        anport=0,
        analog=0,
        digin=0xFF,
        digout=0xFF,
        battery_x10=r.config.battery_dv,
        charge_state=0,
        rotvel=rotvel,
        fault_flags=0,
        latvel=0,
        temperature=25,
        soc=100,
        uc_time=int(r._t_now * 1e6) & 0xFFFFFFFF,
    )
    pkt = encode_sip(sip)
    r.truth = r.body.truth(r._t_now)
    r.truth_history.append(r.truth)
    r._events.append(FakeEvent("truth", r._t_now, r.truth))
    r.sips_sent += 1
    r._sip_count += 1
    n = r.faults.corrupt_sip_every
    if n and r._sip_count % n == 0:
        pkt = pkt[:-1] + bytes(((pkt[-1] ^ 0x5A),))
    return pkt


def encoder_bytes(r: FakeRobot) -> bytes:
    def i32(v: float) -> int:
        return ((int(v) + 2**31) % 2**32) - 2**31

    return encode_encoder(EncoderPacket(i32(r.enc_left), i32(r.enc_right)))


def config_packet(r: FakeRobot) -> bytes:
    c, lim = r.config, r.limits
    cfg = ConfigPacket(
        robot_class=c.robot_class,
        subclass=c.subclass,
        serial_number=c.serial_number,
        rot_vel_top=c.rot_vel_top,
        trans_vel_top=c.trans_vel_top,
        rot_accel_top=c.rot_accel_top,
        trans_accel_top=c.trans_accel_top,
        pwm_max=1000,
        name=c.name,
        sip_cycle=c.sip_ms,
        host_baud=BAUDS.index(r.line_baud),
        aux1_baud=0,
        has_gripper=0,
        front_sonar=1,
        rear_sonar=1,
        low_battery=110,
        rev_count=r.odometry.rev_count,
        watchdog=c.watchdog_ms,
        normal_mpacs=0,
        stall_val=255,
        stall_count=100,
        joy_vel=300,
        joy_rot_vel=50,
        rot_vel_max=round(lim.rot_vel_max),
        trans_vel_max=round(lim.trans_vel_max),
        rot_accel=round(lim.rot_accel),
        rot_decel=round(lim.rot_decel),
        rot_kp=40,
        rot_kv=20,
        rot_ki=0,
        trans_accel=round(lim.trans_accel),
        trans_decel=round(lim.trans_decel),
        trans_kp=40,
        trans_kv=20,
        trans_ki=0,
        front_bumps=5,
        rear_bumps=5,
        has_charger=0,
        sonar_cycle=r.sonar.cycle_ms,
        auto_baud=2,
        gyro_type=0,
        drift_factor=r.odometry.drift_factor,
        aux2_baud=0,
        aux3_baud=0,
        ticks_mm=r.odometry.ticks_mm,
        shutdown_voltage=105,
        firmware_version="fake-1.0",
    )
    return encode_config(cfg)
