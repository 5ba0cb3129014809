"""ARCOS client -> robot commands: numbers, argument encoding, encoders and a tolerant decoder.

Arguments follow the command byte: nothing, ``3B lo hi`` (value >= 0), ``1B lo hi`` (value < 0, the
*magnitude* is sent: sign-magnitude, not two's complement) or ``2B L bytes...`` (string).
Two-byte commands (VEL2, DIGOUT, PTUPOS) pack ``high * 256 + low`` into a *signed* 16-bit word
and send that through the integer path, so a high byte with bit 7 set produces a 0x1B argument
carrying the negated word; `vel2_split` undoes this.
"""

from __future__ import annotations

from enum import IntEnum
from typing import NamedTuple

from .framing import Frame, StreamParser, frame

ARG_POS = 0x3B
ARG_NEG = 0x1B
ARG_STR = 0x2B

INT_MIN = -32767
INT_MAX = 32767
#: ARIA refuses string arguments of 200 characters or more.
STR_MAX = 199
#: mm/s per VEL2 count on a P3-DX (parameter Vel2Divisor).
VEL2_DIVISOR = 20

#: HOSTBAUD / AUXnBAUD index for each supported serial speed.
BAUD_INDEX: dict[int, int] = {9600: 0, 19200: 1, 38400: 2, 57600: 3, 115200: 4}


class Cmd(IntEnum):
    """ARCOS command numbers. 0-2 are SYNC0-2 during the handshake and PULSE/OPEN/CLOSE afterwards."""

    PULSE = 0
    OPEN = 1
    CLOSE = 2
    SYNC0 = 0
    SYNC1 = 1
    SYNC2 = 2
    POLLING = 3
    ENABLE = 4
    SETA = 5
    SETV = 6
    SETO = 7
    MOVE = 8
    ROTATE = 9
    SETRV = 10
    VEL = 11
    HEAD = 12
    DHEAD = 13
    SAY = 15
    JOYINFO = 17
    CONFIG = 18
    ENCODER = 19
    SETRVDIR = 20
    RVEL = 21
    DCHEAD = 22
    SETRA = 23
    SONAR = 28
    STOP = 29
    DIGOUT = 30
    VEL2 = 32
    GRIPPER = 33
    ADSEL = 35
    GRIPPERVAL = 36
    GRIPPERPACREQUEST = 37
    IOREQUEST = 40
    PTUPOS = 41
    TTY2 = 42
    GETAUX = 43
    BUMPSTALL = 44
    TCM2 = 45
    JOYDRIVE = 47
    SONARCYCLE = 48
    MOVINGBLINK = 49
    HOSTBAUD = 50
    AUX1BAUD = 51
    AUX2BAUD = 52
    AUX3BAUD = 53
    E_STOP = 55
    E_STALL = 56
    GYRO = 58
    TTY4 = 60
    GETAUX3 = 61
    BATTERYINFO = 62
    TTY3 = 66
    GETAUX2 = 67
    CHARGE = 68
    ROTKP = 82
    ROTKV = 83
    ROTKI = 84
    TRANSKP = 85
    TRANSKV = 86
    TRANSKI = 87
    REVCOUNT = 88
    DRIFTFACTOR = 89
    SOUND = 90
    PLAYLIST = 91
    SOUNDTOG = 92
    TICKSMM = 93
    LATVEL = 110
    LATACCEL = 113
    SIM_SET_POSE = 224
    SIM_RESET = 225
    SIM_LRF_ENABLE = 230
    SIM_LRF_SET_FOV_START = 231
    SIM_LRF_SET_FOV_END = 232
    SIM_LRF_SET_RES = 233
    SIM_CTRL = 236
    SIM_STAT = 237
    SIM_MESSAGE = 238
    SIM_EXIT = 239
    BATTEST = 250
    RESET = 253
    MAINTENANCE = 255


# Handshake names as plain constants (the enum members SYNC0-2 are aliases of PULSE/OPEN/CLOSE).
SYNC0 = 0
SYNC1 = 1
SYNC2 = 2

#: Commands that carry a string argument.
STRING_COMMANDS = frozenset({Cmd.POLLING, Cmd.SAY, Cmd.TTY2, Cmd.TTY3, Cmd.TTY4})
#: Commands whose int argument is two packed bytes (high, low).
TWO_BYTE_COMMANDS = frozenset({Cmd.VEL2, Cmd.DIGOUT, Cmd.PTUPOS})


class Command(NamedTuple):
    """A decoded client command. ``raw`` is everything after the command byte, kept for odd cases."""

    cmd: int
    int_arg: int | None
    str_arg: bytes | None
    raw: bytes = b""

    @property
    def name(self) -> str:
        try:
            return Cmd(self.cmd).name
        except ValueError:
            return f"CMD{self.cmd}"


def _int_bytes(value: int) -> bytes:
    """Sign-magnitude argument bytes; magnitudes up to 0xFFFF are representable on the wire."""
    if value >= 0:
        return bytes((ARG_POS, value & 0xFF, value >> 8))
    m = -value
    return bytes((ARG_NEG, m & 0xFF, m >> 8))


def _check_cmd(cmd: int) -> None:
    if isinstance(cmd, bool) or not isinstance(cmd, int) or not 0 <= cmd <= 255:
        raise ValueError(f"command number must be an int within 0..255, got {cmd!r}")


def encode_command(cmd: int, arg: int | bytes | bytearray | str | None = None, *, nul: bool = False) -> bytes:
    """Encode one complete command packet.

    ``arg`` None = no argument; int = integer argument (-32767..32767); bytes/str = string
    argument. ``nul=True`` appends the extra 0x00 that ARIA's ``comStr`` writes after the string
    (not counted in the length byte, counted in the packet byte count).
    """
    _check_cmd(cmd)
    if arg is None:
        if nul:
            raise ValueError("nul=True only applies to string arguments")
        return frame(bytes((cmd,)))
    if isinstance(arg, bool):
        arg = int(arg)
    if isinstance(arg, int):
        if nul:
            raise ValueError("nul=True only applies to string arguments")
        if not INT_MIN <= arg <= INT_MAX:
            raise ValueError(f"integer argument {arg} of command {cmd} outside {INT_MIN}..{INT_MAX}")
        return frame(bytes((cmd,)) + _int_bytes(arg))
    if isinstance(arg, str):
        try:
            arg = arg.encode("ascii")
        except UnicodeEncodeError as exc:
            raise ValueError(f"string argument of command {cmd} must be ASCII: {arg!r}") from exc
    if isinstance(arg, (bytes, bytearray, memoryview)):
        payload = bytes(arg)
        if len(payload) > STR_MAX:
            raise ValueError(f"string argument of command {cmd} too long: {len(payload)} > {STR_MAX} bytes")
        body = bytes((cmd, ARG_STR, len(payload))) + payload + (b"\x00" if nul else b"")
        return frame(body)
    raise ValueError(f"unsupported argument type for command {cmd}: {type(arg).__name__}")


def encode_two_bytes(cmd: int, high: int, low: int) -> bytes:
    """ARIA's ``com2Bytes``: pack ``high*256 + low`` as a signed 16-bit word and send it as an int.

    ``high``/``low`` may be given signed (-128..127) or unsigned (0..255).
    """
    _check_cmd(cmd)
    for label, b in (("high", high), ("low", low)):
        if not -128 <= b <= 255:
            raise ValueError(f"{label} byte {b} of command {cmd} outside -128..255")
    word = ((high & 0xFF) << 8) | (low & 0xFF)
    signed = word - 0x10000 if word & 0x8000 else word
    # -32768 (0x8000) has a magnitude of 0x8000, which still fits the two magnitude bytes.
    return frame(bytes((cmd,)) + _int_bytes(signed))


def _s8(b: int) -> int:
    return b - 256 if b & 0x80 else b


def vel2_split(value: int) -> tuple[int, int]:
    """(left, right) signed counts of a decoded VEL2 int argument (value = +-magnitude)."""
    w = value & 0xFFFF
    return _s8(w >> 8), _s8(w & 0xFF)


def two_bytes_split(value: int) -> tuple[int, int]:
    """(high, low) as unsigned bytes of a decoded two-byte argument (DIGOUT: mask, values)."""
    w = value & 0xFFFF
    return w >> 8, w & 0xFF


def _round_half_away(x: float) -> int:
    return int(x + 0.5) if x >= 0 else -int(-x + 0.5)


def vel2_counts(left_mm_s: float, right_mm_s: float, divisor: float = VEL2_DIVISOR) -> tuple[int, int]:
    """Wheel speeds to VEL2 counts: rounded, clamped to -128..127 (not ARIA's +128 that wraps)."""
    if divisor <= 0:
        raise ValueError(f"VEL2 divisor must be positive, got {divisor}")
    out = []
    for v in (left_mm_s, right_mm_s):
        if v != v:  # NaN
            raise ValueError("VEL2 wheel speed is NaN")
        c = _round_half_away(max(-1e9, min(1e9, v)) / divisor)
        out.append(max(-128, min(127, c)))
    return out[0], out[1]


def decode_command(frame_: Frame) -> Command:
    """Decode a client command frame; never raises on a verified frame.

    Extra bytes after an argument (ARIA habits, AMRISim's three-int SETO) are kept in ``raw``.
    A truncated or unknown argument type gives ``int_arg = str_arg = None``.
    """
    data = bytes(frame_.data)
    int_arg: int | None = None
    str_arg: bytes | None = None
    if len(data) >= 3 and data[0] in (ARG_POS, ARG_NEG):
        m = data[1] | (data[2] << 8)
        int_arg = m if data[0] == ARG_POS else -m
    elif len(data) >= 2 and data[0] == ARG_STR:
        n = data[1]
        str_arg = data[2 : 2 + n]
    return Command(frame_.type, int_arg, str_arg, data)


def int_args(command: Command) -> list[int]:
    """All consecutive typed ints in a command's data (e.g. AMRISim's ``SETO x y th``)."""
    data = command.raw
    out: list[int] = []
    i = 0
    while i + 3 <= len(data) and data[i] in (ARG_POS, ARG_NEG):
        m = data[i + 1] | (data[i + 2] << 8)
        out.append(m if data[i] == ARG_POS else -m)
        i += 3
    return out


# ---- convenience encoders -------------------------------------------------------------------


def pulse() -> bytes:
    """Keep-alive (also SYNC0 on the wire)."""
    return encode_command(Cmd.PULSE)


def sync(n: int) -> bytes:
    """Handshake packet SYNC0, SYNC1 or SYNC2 (bare)."""
    if n not in (0, 1, 2):
        raise ValueError(f"sync step must be 0, 1 or 2, got {n}")
    return encode_command(n)


def open_(arg: int | None = None) -> bytes:
    """OPEN: start the servers and the SIP stream. ARIA sends ``arg=1``; the manual none."""
    return encode_command(Cmd.OPEN, arg)


def close(arg: int | None = None) -> bytes:
    """CLOSE: stop and return to the sync wait state. ARIA sends ``arg=1``."""
    return encode_command(Cmd.CLOSE, arg)


def enable(on: bool | int = True) -> bytes:
    """ENABLE 1/0: motors on/off."""
    return encode_command(Cmd.ENABLE, 1 if on else 0)


def config_request(arg: int | None = None) -> bytes:
    """CONFIG: ask for one CONFIG packet (0x20). ARIA sends ``arg=1``."""
    return encode_command(Cmd.CONFIG, arg)


def estop(arg: int | None = None) -> bytes:
    """E_STOP: stop as fast as possible."""
    return encode_command(Cmd.E_STOP, arg)


def stop() -> bytes:
    """STOP: decelerated stop, motors stay enabled."""
    return encode_command(Cmd.STOP)


def seto() -> bytes:
    """SETO: reset the robot's odometry to (0, 0, 0)."""
    return encode_command(Cmd.SETO)


def int_packet(cmd: Cmd, value: int) -> bytes:
    """`encode_command(cmd, value)` for a known command and an int, in one step: the motion
    commands go out every SIP, and the general path costs eight calls a packet."""
    if not INT_MIN <= value <= INT_MAX:
        raise ValueError(f"integer argument {value} of command {int(cmd)} outside {INT_MIN}..{INT_MAX}")
    arg, m = (ARG_POS, value) if value >= 0 else (ARG_NEG, -value)
    lo, hi = m & 0xFF, m >> 8
    c = ((cmd << 8 | arg) + (lo << 8 | hi)) & 0xFFFF  # the body's two big-endian words
    return bytes((0xFA, 0xFB, 6, cmd, arg, lo, hi, c >> 8, c & 0xFF))


_VEL, _RVEL = int(Cmd.VEL), int(Cmd.RVEL)


def vel_rvel(mm_s: int, deg_s: int) -> bytes:
    """`vel(mm_s) + rvel(deg_s)` in one call (the command written every tick): the same bytes and
    the same refusal as `int_packet` for each (tests/test_fastpath_agree.py)."""
    out = bytearray()
    for cmd, value in ((_VEL, int(mm_s)), (_RVEL, int(deg_s))):
        if not INT_MIN <= value <= INT_MAX:
            raise ValueError(f"integer argument {value} of command {cmd} outside {INT_MIN}..{INT_MAX}")
        arg, m = (ARG_POS, value) if value >= 0 else (ARG_NEG, -value)
        lo, hi = m & 0xFF, m >> 8
        c = ((cmd << 8 | arg) + (lo << 8 | hi)) & 0xFFFF
        out += bytes((0xFA, 0xFB, 6, cmd, arg, lo, hi, c >> 8, c & 0xFF))
    return bytes(out)


def vel(mm_s: int) -> bytes:
    """VEL: translational velocity, mm/s, + forward."""
    return int_packet(Cmd.VEL, int(mm_s))


def rvel(deg_s: int) -> bytes:
    """RVEL: rotational velocity, deg/s, + counter-clockwise."""
    return int_packet(Cmd.RVEL, int(deg_s))


def rotate(deg_s: int) -> bytes:
    """ROTATE: rotational velocity, deg/s (same as RVEL)."""
    return int_packet(Cmd.ROTATE, int(deg_s))


def vel2(left_mm_s: float, right_mm_s: float, divisor: float = VEL2_DIVISOR) -> bytes:
    """VEL2: independent wheel speeds (mm/s), quantised to ``divisor`` mm/s, signed-word encoded."""
    left, right = vel2_counts(left_mm_s, right_mm_s, divisor)
    return encode_two_bytes(Cmd.VEL2, left, right)


def head(deg: int) -> bytes:
    """HEAD: turn to an absolute heading, degrees, + CCW."""
    return encode_command(Cmd.HEAD, int(deg))


def dhead(deg: int) -> bytes:
    """DHEAD: turn relative to the current heading, degrees, + CCW."""
    return encode_command(Cmd.DHEAD, int(deg))


def dchead(deg: int) -> bytes:
    """DCHEAD: adjust the heading set point, degrees."""
    return encode_command(Cmd.DCHEAD, int(deg))


def move(mm: int) -> bytes:
    """MOVE: translate this many mm at the SETV speed."""
    return encode_command(Cmd.MOVE, int(mm))


def seta(mm_s2: int) -> bytes:
    """SETA: translational acceleration (> 0) or deceleration (< 0, magnitude), mm/s^2."""
    return encode_command(Cmd.SETA, int(mm_s2))


def setv(mm_s: int) -> bytes:
    """SETV: maximum translational speed, mm/s."""
    return encode_command(Cmd.SETV, int(mm_s))


def setra(deg_s2: int) -> bytes:
    """SETRA: rotational acceleration (> 0) or deceleration (< 0), deg/s^2."""
    return encode_command(Cmd.SETRA, int(deg_s2))


def setrv(deg_s: int) -> bytes:
    """SETRV: maximum rotational speed, deg/s."""
    return encode_command(Cmd.SETRV, int(deg_s))


def sonar(on: bool | int = True) -> bytes:
    """SONAR: 1 = all sonar on, 0 = off (other small ints select an array)."""
    value = int(on)
    if not 0 <= value <= 4:
        raise ValueError(f"SONAR argument must be 0..4, got {value}")
    return encode_command(Cmd.SONAR, value)


def polling(sequence: bytes | bytearray | list[int], *, nul: bool = True) -> bytes:
    """POLLING: sonar firing sequence (one sonar number per byte), ARIA ``comStr`` style by default."""
    return encode_command(Cmd.POLLING, bytes(sequence), nul=nul)


def say(tones: bytes | bytearray | list[tuple[int, int]], *, nul: bool = False) -> bytes:
    """SAY: up to 20 (duration in 20 ms units, tone) pairs, sent without NUL (binary payload)."""
    if isinstance(tones, (bytes, bytearray)):
        payload = bytes(tones)
    else:
        flat: list[int] = []
        for duration, tone in tones:
            flat += [duration, tone]
        if any(not 0 <= b <= 255 for b in flat):
            raise ValueError("SAY durations and tones must be bytes 0..255")
        payload = bytes(flat)
    if len(payload) % 2:
        raise ValueError(f"SAY needs (duration, tone) pairs: odd payload length {len(payload)}")
    if len(payload) > 40:
        raise ValueError(f"SAY takes at most 20 tone pairs, got {len(payload) // 2}")
    return encode_command(Cmd.SAY, payload, nul=nul)


def _mode(cmd: Cmd, mode: int) -> bytes:
    if not 0 <= mode <= 255:
        raise ValueError(f"{cmd.name} mode must be 0..255, got {mode}")
    return encode_command(cmd, int(mode))


def encoder(mode: int) -> bytes:
    """ENCODER: encoder packets 0 = stop, 1 = one, >= 2 continuous."""
    return _mode(Cmd.ENCODER, mode)


def iorequest(mode: int) -> bytes:
    """IOREQUEST: IO packets 0 = stop, 1 = one, >= 2 continuous."""
    return _mode(Cmd.IOREQUEST, mode)


def hostbaud(rate_or_index: int) -> bytes:
    """HOSTBAUD: index 0..4 or a baud rate in {9600, 19200, 38400, 57600, 115200}."""
    index = BAUD_INDEX.get(rate_or_index, rate_or_index)
    if index not in BAUD_INDEX.values():
        raise ValueError(f"HOSTBAUD needs an index 0..4 or one of {sorted(BAUD_INDEX)}, got {rate_or_index}")
    return encode_command(Cmd.HOSTBAUD, index)


def bumpstall(mode: int) -> bytes:
    """BUMPSTALL: stall on bumper contact, 0 off, 1 front, 2 rear, 3 both."""
    if mode not in (0, 1, 2, 3):
        raise ValueError(f"BUMPSTALL mode must be 0..3, got {mode}")
    return encode_command(Cmd.BUMPSTALL, mode)


def soundtog(on: bool | int) -> bytes:
    """SOUNDTOG: 0 mutes the buzzer, 1 enables it."""
    return encode_command(Cmd.SOUNDTOG, 1 if on else 0)


def digout(mask: int, values: int) -> bytes:
    """DIGOUT: high byte = mask of outputs to change, low byte = their new states."""
    for label, b in (("mask", mask), ("values", values)):
        if not 0 <= b <= 255:
            raise ValueError(f"DIGOUT {label} must be 0..255, got {b}")
    return encode_two_bytes(Cmd.DIGOUT, mask, values)


def decode(packet: bytes) -> Command:
    """Decode one complete packet given as bytes (tests, tools); raises ValueError if it is not one."""
    frames = StreamParser(None).feed(packet)
    if len(frames) != 1:
        raise ValueError(f"expected exactly one valid packet, found {len(frames)}")
    return decode_command(frames[0])
