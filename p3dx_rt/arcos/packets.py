"""Robot -> client packets: standard SIP, SYNC2 identity reply, CONFIG (0x20), ENCODER (0x90), IO (0xF0).

Each packet type has a frozen dataclass of *raw wire values* (no unit conversion: that is
`p3dx_rt.arcos.units`), an encoder returning a whole framed packet (the fake robot needs it) and
a decoder taking a verified `Frame`. Decoders raise `PacketError` with a message on short or
invalid data and never anything else.

Optional trailing fields are ``None`` when absent. On the wire they can only be dropped from the
end, so the encoders refuse a present field after an absent one.

Size: one piece because it is the whole robot -> client direction of the protocol, five packet
types each as record + encoder + decoder sharing `_check` and `PacketError`, read side by side
with the protocol reference; `decode_robot_packet` dispatches over all of them.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import ClassVar

from .framing import Frame, frame

SIP_STOPPED = 0x32
SIP_MOVING = 0x33
SIP_TYPES = frozenset({SIP_STOPPED, SIP_MOVING})
CONFIG_PAC = 0x20
ENCODER_PAC = 0x90
IO_PAC = 0xF0
SYNC2_REPLY = 0x02
RESET_PACS = frozenset({0xFE, 0xFF})

# FLAGS bits of the standard SIP.
FLAG_MOTORS_ENABLED = 1 << 0
FLAG_SONAR_ARRAYS = 0b1_1110
FLAG_ESTOP = 1 << 5
FLAG_ESTALL = 1 << 6
FLAG_LEDGE_FAR = 1 << 7
FLAG_LEDGE_NEAR = 1 << 8
FLAG_JOYSTICK_BUTTON = 1 << 9
FLAG_CHARGER_POWER_GOOD = 1 << 10

#: Largest sonar count a SIP may carry (ARIA reads the count as a signed byte).
MAX_SONAR_COUNT = 127


class PacketError(ValueError):
    """A robot packet that cannot be decoded (wrong type, too short, inconsistent)."""


_RANGES = {
    "B": (0, 0xFF),
    "b": (-128, 127),
    "H": (0, 0xFFFF),
    "h": (-32768, 32767),
    "I": (0, 0xFFFFFFFF),
    "i": (-(2**31), 2**31 - 1),
}


def _check(name: str, value: object, kind: str) -> None:
    lo, hi = _RANGES[kind]
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{name}={value!r} outside {lo}..{hi}")


# ---- standard SIP -----------------------------------------------------------------------------

_SIP_HEAD = struct.Struct("<HHhhhBHhHBB")  # xpos .. sonar count: 19 bytes
_SONAR = struct.Struct("<BH")

# Optional tail after the sonar readings, in ARIA's reading order. The first group is one
# all-or-nothing block (ARIA checks the remaining length once for it).
_TAIL_BLOCK = (("grip_state", "B"), ("anport", "B"), ("analog", "B"), ("digin", "B"), ("digout", "B"))
_TAIL_FIELDS = (
    ("battery_x10", "H"),
    ("charge_state", "B"),
    ("rotvel", "h"),
    ("fault_flags", "H"),
    ("latvel", "h"),
    ("temperature", "b"),
    ("soc", "b"),
    ("uc_time", "I"),
    ("flags3", "I"),
)
_TAIL_STRUCTS = {k: struct.Struct("<" + k) for k in "BbHhIi"}
#: (bytes, one struct for the block + the first k tail fields, their names), longest first: a SIP's
#: whole tail is one unpack
_TAIL_PREFIXES = tuple(
    (st.size, st, names)
    for k in range(len(_TAIL_FIELDS), -1, -1)
    for names in [tuple(n for n, _ in _TAIL_BLOCK) + tuple(n for n, _ in _TAIL_FIELDS[:k])]
    for st in [struct.Struct("<" + "".join(t for _, t in _TAIL_BLOCK) + "".join(t for _, t in _TAIL_FIELDS[:k]))]
)


@dataclass(frozen=True, slots=True)
class Sip:
    """Standard SIP (motor packet), raw wire values.

    ``xpos``/``ypos`` are the 16-bit words as int16 (the robot may send plain two's complement);
    ARIA and `units.Odometry` use only their low 15 bits (`x15`, `y15`). ``sonar`` holds
    ``(number, range)`` pairs. ``extra`` keeps unparsed trailing bytes.
    """

    type: int = SIP_STOPPED
    xpos: int = 0
    ypos: int = 0
    thpos: int = 0
    l_vel: int = 0
    r_vel: int = 0
    battery: int = 0
    stall_bumpers: int = 0
    control: int = 0
    flags: int = 0
    compass: int = 0
    sonar: tuple[tuple[int, int], ...] = ()
    grip_state: int | None = None
    anport: int | None = None
    analog: int | None = None
    digin: int | None = None
    digout: int | None = None
    battery_x10: int | None = None
    charge_state: int | None = None
    rotvel: int | None = None
    fault_flags: int | None = None
    latvel: int | None = None
    temperature: int | None = None
    soc: int | None = None
    uc_time: int | None = None
    flags3: int | None = None
    extra: bytes = b""

    # -- derived views of the raw bits --
    @property
    def moving(self) -> bool:
        return self.type == SIP_MOVING

    @property
    def x15(self) -> int:
        return self.xpos & 0x7FFF

    @property
    def y15(self) -> int:
        return self.ypos & 0x7FFF

    @property
    def motors_enabled(self) -> bool:
        return bool(self.flags & FLAG_MOTORS_ENABLED)

    @property
    def sonar_arrays(self) -> int:
        """Bit mask of enabled sonar arrays (bit 0 = array 1)."""
        return (self.flags & FLAG_SONAR_ARRAYS) >> 1

    @property
    def sonar_enabled(self) -> bool:
        return bool(self.flags & FLAG_SONAR_ARRAYS)

    @property
    def estop_pressed(self) -> bool:
        return bool(self.flags & FLAG_ESTOP)

    @property
    def estall(self) -> bool:
        return bool(self.flags & FLAG_ESTALL)

    @property
    def ledge_far(self) -> bool:
        return bool(self.flags & FLAG_LEDGE_FAR)

    @property
    def ledge_near(self) -> bool:
        return bool(self.flags & FLAG_LEDGE_NEAR)

    @property
    def joystick_button(self) -> bool:
        return bool(self.flags & FLAG_JOYSTICK_BUTTON)

    @property
    def charger_power_good(self) -> bool:
        return bool(self.flags & FLAG_CHARGER_POWER_GOOD)

    @property
    def stall_left(self) -> bool:
        return bool(self.stall_bumpers & 0x0001)

    @property
    def stall_right(self) -> bool:
        return bool(self.stall_bumpers & 0x0100)

    @property
    def bumpers_front(self) -> int:
        """Front bumper segments (bit k = segment k), from bits 9-15."""
        return (self.stall_bumpers >> 9) & 0x7F

    @property
    def bumpers_rear(self) -> int:
        """Rear bumper segments (bit k = segment k), from bits 1-7."""
        return (self.stall_bumpers >> 1) & 0x7F

    @property
    def compass_deg(self) -> int:
        return self.compass * 2

    @property
    def byte_count(self) -> int:
        """The count byte this SIP has on the wire."""
        return len(_sip_body(self)) + 2


def _sip_body(sip: Sip) -> bytes:
    if sip.type not in SIP_TYPES:
        raise ValueError(f"SIP type must be 0x32 or 0x33, got {sip.type:#x}")
    for name in ("xpos", "ypos"):
        v = getattr(sip, name)
        if isinstance(v, bool) or not isinstance(v, int) or not -32768 <= v <= 0xFFFF:
            raise ValueError(f"{name}={v!r} outside -32768..65535")
    for name, kind in (
        ("thpos", "h"),
        ("l_vel", "h"),
        ("r_vel", "h"),
        ("battery", "B"),
        ("stall_bumpers", "H"),
        ("control", "h"),
        ("flags", "H"),
        ("compass", "B"),
    ):
        _check(name, getattr(sip, name), kind)
    if len(sip.sonar) > MAX_SONAR_COUNT:
        raise ValueError(f"{len(sip.sonar)} sonar readings > {MAX_SONAR_COUNT}")
    parts = [
        bytes((sip.type,)),
        _SIP_HEAD.pack(
            sip.xpos & 0xFFFF,
            sip.ypos & 0xFFFF,
            sip.thpos,
            sip.l_vel,
            sip.r_vel,
            sip.battery,
            sip.stall_bumpers,
            sip.control,
            sip.flags,
            sip.compass,
            len(sip.sonar),
        ),
    ]
    for reading in sip.sonar:
        number, rng = reading
        _check("sonar number", number, "B")
        _check("sonar range", rng, "H")
        parts.append(_SONAR.pack(number, rng))
    block = [getattr(sip, n) for n, _ in _TAIL_BLOCK]
    tail = [(n, k, getattr(sip, n)) for n, k in _TAIL_FIELDS]
    if any(v is None for v in block):
        if any(v is not None for v in block) or any(v is not None for _, _, v in tail):
            raise ValueError(
                "SIP tail fields must be a prefix: the GRIP_STATE..DIGOUT block is all-or-nothing "
                "and is required before any later tail field"
            )
    else:
        for (n, k), v in zip(_TAIL_BLOCK, block, strict=True):
            _check(n, v, k)
        parts.append(bytes(block))
        absent_from: str | None = None
        for n, k, v in tail:
            if v is None:
                absent_from = absent_from or n
                continue
            if absent_from is not None:
                raise ValueError(f"SIP tail field {n} is present but the earlier field {absent_from} is absent")
            _check(n, v, k)
            parts.append(_TAIL_STRUCTS[k].pack(v))
    if sip.extra:
        parts.append(bytes(sip.extra))
    return b"".join(parts)


def encode_sip(sip: Sip) -> bytes:
    """Framed standard SIP; ValueError if a field is out of range or the packet exceeds N = 200."""
    return frame(_sip_body(sip))


def decode_sip(frame_: Frame) -> Sip:
    """Decode a standard SIP (types 0x32/0x33), including whichever tail fields are present."""
    if frame_.type not in SIP_TYPES:
        raise PacketError(f"not a standard SIP: packet type {frame_.type:#04x}")
    data = frame_.data
    n = len(data)
    if n < _SIP_HEAD.size:
        raise PacketError(f"SIP too short: {n} data bytes, need at least {_SIP_HEAD.size}")
    (xpos, ypos, thpos, l_vel, r_vel, battery, stall_bumpers, control, flags, compass, count) = _SIP_HEAD.unpack_from(
        data
    )
    if xpos & 0x8000:
        xpos -= 0x10000
    if ypos & 0x8000:
        ypos -= 0x10000
    if count > MAX_SONAR_COUNT:
        raise PacketError(f"SIP sonar count {count} > {MAX_SONAR_COUNT}")
    pos = _SIP_HEAD.size
    end_sonar = pos + 3 * count
    if end_sonar > n:
        raise PacketError(f"SIP truncated: {count} sonar readings need {end_sonar} data bytes, have {n}")
    sonar = tuple(_SONAR.iter_unpack(data[pos:end_sonar])) if count else ()
    pos = end_sonar
    tail: dict[str, int] = {}
    rest = n - pos
    if rest >= 5:
        for size, st, names in _TAIL_PREFIXES:
            if size <= rest:
                tail = dict(zip(names, st.unpack_from(data, pos), strict=True))
                pos += size
                break
    return Sip(
        frame_.type,
        xpos,
        ypos,
        thpos,
        l_vel,
        r_vel,
        battery,
        stall_bumpers,
        control,
        flags,
        compass,
        sonar,
        extra=bytes(data[pos:]),
        **tail,
    )


# ---- SYNC2 identity reply ---------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SyncReply:
    """The robot's answer to SYNC2: name, class (normally ``Pioneer``) and subclass (``p3dx-sh``)."""

    name: str
    robot_class: str
    subclass: str


def _ascii_field(label: str, text: str) -> bytes:
    try:
        raw = text.encode("ascii")
    except UnicodeEncodeError as exc:
        raise ValueError(f"{label} must be ASCII: {text!r}") from exc
    if b"\x00" in raw:
        raise ValueError(f"{label} must not contain NUL: {text!r}")
    return raw + b"\x00"


def encode_sync_reply(reply: SyncReply) -> bytes:
    body = bytes((SYNC2_REPLY,)) + b"".join(
        _ascii_field(label, v)
        for label, v in (("name", reply.name), ("robot_class", reply.robot_class), ("subclass", reply.subclass))
    )
    return frame(body)


def decode_sync_reply(frame_: Frame) -> SyncReply:
    """Three NUL-terminated strings; the last NUL may be missing. Non-ASCII bytes become U+FFFD."""
    if frame_.type != SYNC2_REPLY:
        raise PacketError(f"not a SYNC2 reply: packet type {frame_.type:#04x}")
    parts = bytes(frame_.data).split(b"\x00")
    if len(parts) < 3:
        raise PacketError(f"SYNC2 reply carries {len(parts)} string(s), need name, class and subclass")
    name, cls, sub = (p.decode("ascii", errors="replace") for p in parts[:3])
    return SyncReply(name, cls, sub)


# ---- CONFIG packet (0x20) ---------------------------------------------------------------------

# (attribute, kind): kind 's' = NUL-terminated string, otherwise a struct code. Order = wire order.
_CONFIG_FIELDS: tuple[tuple[str, str], ...] = (
    ("robot_class", "s"),
    ("subclass", "s"),
    ("serial_number", "s"),
    ("four_motors", "B"),
    ("rot_vel_top", "H"),
    ("trans_vel_top", "H"),
    ("rot_accel_top", "H"),
    ("trans_accel_top", "H"),
    ("pwm_max", "H"),
    ("name", "s"),
    ("sip_cycle", "B"),
    ("host_baud", "B"),
    ("aux1_baud", "B"),
    ("has_gripper", "H"),
    ("front_sonar", "H"),
    ("rear_sonar", "B"),
    ("low_battery", "H"),
    ("rev_count", "H"),
    ("watchdog", "H"),
    ("normal_mpacs", "B"),
    ("stall_val", "H"),
    ("stall_count", "H"),
    ("joy_vel", "H"),
    ("joy_rot_vel", "H"),
    ("rot_vel_max", "H"),
    ("trans_vel_max", "H"),
    ("rot_accel", "H"),
    ("rot_decel", "H"),
    ("rot_kp", "H"),
    ("rot_kv", "H"),
    ("rot_ki", "H"),
    ("trans_accel", "H"),
    ("trans_decel", "H"),
    ("trans_kp", "H"),
    ("trans_kv", "H"),
    ("trans_ki", "H"),
    ("front_bumps", "B"),
    ("rear_bumps", "B"),
    ("has_charger", "B"),
    ("sonar_cycle", "B"),
    ("auto_baud", "B"),
    ("gyro_type", "B"),
    ("drift_factor", "h"),
    ("aux2_baud", "B"),
    ("aux3_baud", "B"),
    ("ticks_mm", "H"),
    ("shutdown_voltage", "H"),
    ("firmware_version", "s"),
    ("gyro_cw", "H"),
    ("gyro_ccw", "H"),
    ("kinematics_delay", "B"),
    ("lat_vel_top", "H"),
    ("lat_accel_top", "H"),
    ("lat_vel_max", "H"),
    ("lat_accel", "H"),
    ("lat_decel", "H"),
    ("powerbot_charge_threshold", "H"),
    # Later firmware only (None = absent):
    ("pdb_port", "B"),
    ("gyro_rate_limit", "H"),
    ("high_temperature_shutdown", "b"),
    ("power_bits", "H"),
    ("battery_type", "B"),
    ("state_of_charge_low", "H"),
    ("state_of_charge_shutdown", "H"),
    ("bootloader_version", "s"),
    ("config_flags", "I"),
    ("gyro_fw_version", "h"),
)
_CONFIG_REQUIRED = 57  # fields up to powerbot_charge_threshold: what AMRISim sends


@dataclass(frozen=True, slots=True)
class ConfigPacket:
    """CONFIG packet, every field in wire order (units as sent: mm, mm/s, deg/s, ms, decivolts).

    The first 57 fields always encode (defaults 0 / ""); the newer ones are ``None`` = absent.
    ``fields_read`` tells how many fields a decoded packet actually carried (not compared).
    """

    FIELDS: ClassVar[tuple[tuple[str, str], ...]] = _CONFIG_FIELDS

    robot_class: str = "Pioneer"
    subclass: str = "p3dx-sh"
    serial_number: str = ""
    four_motors: int = 0
    rot_vel_top: int = 0
    trans_vel_top: int = 0
    rot_accel_top: int = 0
    trans_accel_top: int = 0
    pwm_max: int = 0
    name: str = ""
    sip_cycle: int = 0
    host_baud: int = 0
    aux1_baud: int = 0
    has_gripper: int = 0
    front_sonar: int = 0
    rear_sonar: int = 0
    low_battery: int = 0
    rev_count: int = 0
    watchdog: int = 0
    normal_mpacs: int = 0
    stall_val: int = 0
    stall_count: int = 0
    joy_vel: int = 0
    joy_rot_vel: int = 0
    rot_vel_max: int = 0
    trans_vel_max: int = 0
    rot_accel: int = 0
    rot_decel: int = 0
    rot_kp: int = 0
    rot_kv: int = 0
    rot_ki: int = 0
    trans_accel: int = 0
    trans_decel: int = 0
    trans_kp: int = 0
    trans_kv: int = 0
    trans_ki: int = 0
    front_bumps: int = 0
    rear_bumps: int = 0
    has_charger: int = 0
    sonar_cycle: int = 0
    auto_baud: int = 0
    gyro_type: int = 0
    drift_factor: int = 0
    aux2_baud: int = 0
    aux3_baud: int = 0
    ticks_mm: int = 0
    shutdown_voltage: int = 0
    firmware_version: str = ""
    gyro_cw: int = 0
    gyro_ccw: int = 0
    kinematics_delay: int = 0
    lat_vel_top: int = 0
    lat_accel_top: int = 0
    lat_vel_max: int = 0
    lat_accel: int = 0
    lat_decel: int = 0
    powerbot_charge_threshold: int = 0
    pdb_port: int | None = None
    gyro_rate_limit: int | None = None
    high_temperature_shutdown: int | None = None
    power_bits: int | None = None
    battery_type: int | None = None
    state_of_charge_low: int | None = None
    state_of_charge_shutdown: int | None = None
    bootloader_version: str | None = None
    config_flags: int | None = None
    gyro_fw_version: int | None = None
    fields_read: int = field(default=0, compare=False)


def encode_config(cfg: ConfigPacket) -> bytes:
    """Framed CONFIG packet: the 57 base fields plus the present prefix of the newer ones."""
    parts = [bytes((CONFIG_PAC,))]
    absent_from: str | None = None
    for idx, (name, kind) in enumerate(_CONFIG_FIELDS):
        v = getattr(cfg, name)
        if v is None:
            if idx < _CONFIG_REQUIRED:
                raise ValueError(f"CONFIG field {name} must not be None")
            absent_from = absent_from or name
            continue
        if absent_from is not None:
            raise ValueError(f"CONFIG field {name} is present but the earlier field {absent_from} is absent")
        if kind == "s":
            if not isinstance(v, str):
                raise ValueError(f"CONFIG field {name} must be a str, got {v!r}")
            parts.append(_ascii_field(f"CONFIG field {name}", v))
        else:
            _check(f"CONFIG field {name}", v, kind)
            parts.append(_TAIL_STRUCTS[kind].pack(v))
    return frame(b"".join(parts))


def decode_config(frame_: Frame) -> ConfigPacket:
    """Decode a CONFIG packet; a truncated packet is fine (missing base fields read as 0 / "", as ARIA)."""
    if frame_.type != CONFIG_PAC:
        raise PacketError(f"not a CONFIG packet: packet type {frame_.type:#04x}")
    data = bytes(frame_.data)
    n = len(data)
    pos = 0
    values: dict[str, object] = {}
    read = 0
    for name, kind in _CONFIG_FIELDS:
        if pos >= n:
            break
        if kind == "s":
            end = data.find(b"\x00", pos)
            if end < 0:
                end = n
            values[name] = data[pos:end].decode("ascii", errors="replace")
            pos = end + 1
        else:
            s = _TAIL_STRUCTS[kind]
            if n - pos < s.size:
                break
            values[name] = s.unpack_from(data, pos)[0]
            pos += s.size
        read += 1
    if read == 0:
        raise PacketError("CONFIG packet carries no data")
    for name, kind in _CONFIG_FIELDS[:_CONFIG_REQUIRED]:
        values.setdefault(name, "" if kind == "s" else 0)
    return ConfigPacket(**values, fields_read=read)  # type: ignore[arg-type]


# ---- ENCODER packet (0x90) --------------------------------------------------------------------

_ENC = struct.Struct("<ii")


@dataclass(frozen=True, slots=True)
class EncoderPacket:
    """Accumulated encoder ticks of the left and right wheel (int32 each)."""

    left: int
    right: int


def encode_encoder(pkt: EncoderPacket) -> bytes:
    _check("left", pkt.left, "i")
    _check("right", pkt.right, "i")
    return frame(bytes((ENCODER_PAC,)) + _ENC.pack(pkt.left, pkt.right))


def decode_encoder(frame_: Frame) -> EncoderPacket:
    if frame_.type != ENCODER_PAC:
        raise PacketError(f"not an ENCODER packet: packet type {frame_.type:#04x}")
    if len(frame_.data) < _ENC.size:
        raise PacketError(f"ENCODER packet too short: {len(frame_.data)} data bytes, need 8")
    left, right = _ENC.unpack_from(frame_.data)
    return EncoderPacket(left, right)


# ---- IO packet (0xF0) -------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class IoPacket:
    """IOpac: digital input bytes, digital output bytes, analog readings (uint each)."""

    digital_in: tuple[int, ...] = ()
    digital_out: tuple[int, ...] = ()
    analog: tuple[int, ...] = ()


def encode_io(pkt: IoPacket) -> bytes:
    for label, group, kind in (
        ("digital_in", pkt.digital_in, "B"),
        ("digital_out", pkt.digital_out, "B"),
        ("analog", pkt.analog, "H"),
    ):
        if len(group) > 255:
            raise ValueError(f"too many {label} values: {len(group)}")
        for v in group:
            _check(label, v, kind)
    body = (
        bytes((IO_PAC, len(pkt.digital_in)))
        + bytes(pkt.digital_in)
        + bytes((len(pkt.digital_out),))
        + bytes(pkt.digital_out)
        + bytes((len(pkt.analog),))
        + struct.pack(f"<{len(pkt.analog)}H", *pkt.analog)
    )
    return frame(body)


def decode_io(frame_: Frame) -> IoPacket:
    if frame_.type != IO_PAC:
        raise PacketError(f"not an IO packet: packet type {frame_.type:#04x}")
    data = bytes(frame_.data)
    pos = 0
    groups: list[tuple[int, ...]] = []
    for label, width in (("digital inputs", 1), ("digital outputs", 1), ("analog inputs", 2)):
        if pos >= len(data):
            raise PacketError(f"IO packet truncated before the {label} count")
        k = data[pos]
        pos += 1
        if pos + k * width > len(data):
            raise PacketError(f"IO packet truncated: {k} {label} need {k * width} bytes, have {len(data) - pos}")
        if width == 1:
            groups.append(tuple(data[pos : pos + k]))
        else:
            groups.append(struct.unpack_from(f"<{k}H", data, pos))
        pos += k * width
    return IoPacket(*groups)


def decode_robot_packet(frame_: Frame) -> Sip | SyncReply | ConfigPacket | EncoderPacket | IoPacket | None:
    """Decode any robot packet type this module knows; None for other types (sync echoes, unknown).

    Type 0x02 is decoded as a SYNC2 reply: only meaningful during the handshake.
    """
    t = frame_.type
    if t in SIP_TYPES:
        return decode_sip(frame_)
    if t == SYNC2_REPLY:
        return decode_sync_reply(frame_)
    if t == CONFIG_PAC:
        return decode_config(frame_)
    if t == ENCODER_PAC:
        return decode_encoder(frame_)
    if t == IO_PAC:
        return decode_io(frame_)
    return None
