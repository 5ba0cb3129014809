"""Command encoding/decoding: argument forms, range checks, VEL2/DIGOUT sign rule, tolerance."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from p3dx_rt.arcos import commands as c
from p3dx_rt.arcos.commands import Cmd, Command, decode, decode_command, encode_command, vel2_split
from p3dx_rt.arcos.framing import Frame, StreamParser


def test_command_numbers() -> None:
    assert (Cmd.PULSE, Cmd.OPEN, Cmd.CLOSE) == (0, 1, 2)
    assert Cmd.SYNC0 is Cmd.PULSE and Cmd.SYNC2 is Cmd.CLOSE and c.SYNC1 == 1
    assert (Cmd.VEL, Cmd.RVEL, Cmd.VEL2, Cmd.E_STOP, Cmd.HOSTBAUD, Cmd.SOUNDTOG, Cmd.MAINTENANCE) == (
        11,
        21,
        32,
        55,
        50,
        92,
        255,
    )


def test_int_argument_forms() -> None:
    assert encode_command(Cmd.VEL, 300)[3:7] == bytes.fromhex("0B3B2C01")
    assert encode_command(Cmd.VEL, -300)[3:7] == bytes.fromhex("0B1B2C01")
    assert encode_command(Cmd.VEL, 0)[3:7] == bytes.fromhex("0B3B0000")
    assert encode_command(Cmd.VEL, 32767)[4:7] == bytes.fromhex("3BFF7F")
    assert encode_command(Cmd.VEL, -32767)[4:7] == bytes.fromhex("1BFF7F")


@pytest.mark.parametrize("bad", [32768, -32768, 10**6])
def test_int_range_is_validated(bad: int) -> None:
    with pytest.raises(ValueError, match="-32767..32767"):
        encode_command(Cmd.VEL, bad)


def test_bad_command_and_args() -> None:
    for bad_cmd in (-1, 256, 1.5):
        with pytest.raises(ValueError):
            encode_command(bad_cmd)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        encode_command(Cmd.VEL, 1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        encode_command(Cmd.VEL, 5, nul=True)
    with pytest.raises(ValueError, match="too long"):
        encode_command(Cmd.TTY2, b"x" * 200)
    with pytest.raises(ValueError, match="byte count"):
        encode_command(Cmd.TTY2, b"x" * 196)  # L=196 fits 199 but N = 201 > 200
    with pytest.raises(ValueError, match="ASCII"):
        encode_command(Cmd.TTY2, "é")


def test_string_with_and_without_nul() -> None:
    plain = encode_command(Cmd.POLLING, b"\x01\x02")
    with_nul = encode_command(Cmd.POLLING, b"\x01\x02", nul=True)
    assert plain[2] == 7 and plain[3:8] == bytes.fromhex("032B020102")
    assert with_nul[2] == 8 and with_nul[3:9] == bytes.fromhex("032B02010200")
    # Both decode to the same L bytes: the robot trusts L.
    assert decode(plain).str_arg == decode(with_nul).str_arg == b"\x01\x02"


def test_vel2_sign_rule() -> None:
    assert c.vel2(200, 100)[3:7] == bytes.fromhex("203B050A")
    pkt = c.vel2(-100, 100)
    assert pkt[3:7] == bytes.fromhex("201BFB04")
    cmd = decode(pkt)
    assert cmd.int_arg == -1275 and vel2_split(cmd.int_arg) == (-5, 5)
    # Clamped to -128..127 counts (ARIA's +128 would wrap to full reverse).
    assert vel2_split(decode(c.vel2(5000, -5000)).int_arg) == (127, -128)
    # Extreme corner: left -128, right 0 is the word 0x8000 (magnitude 32768 still fits).
    assert vel2_split(decode(c.vel2(-5000, 0)).int_arg) == (-128, 0)
    # Rounding is half away from zero: 30 mm/s -> 2 counts, -30 -> -2, 29 -> 1.
    assert c.vel2_counts(30, -30) == (2, -2) and c.vel2_counts(29, -29) == (1, -1)
    with pytest.raises(ValueError):
        c.vel2(float("nan"), 0)


def test_digout_and_two_bytes() -> None:
    assert c.digout(0x01, 0x01)[3:7] == bytes.fromhex("1E3B0101")
    cmd = decode(c.digout(0xFF, 0x0F))
    assert cmd.int_arg is not None and cmd.int_arg < 0
    assert c.two_bytes_split(cmd.int_arg) == (0xFF, 0x0F)
    with pytest.raises(ValueError):
        c.digout(256, 0)


def test_convenience_encoders() -> None:
    assert c.pulse() == c.sync(0) == bytes.fromhex("FAFB03000000")
    assert c.open_() == c.sync(1) and c.close() == c.sync(2)
    assert c.open_(1) == bytes.fromhex("FAFB06013B0100023B")
    assert c.enable(True) == bytes.fromhex("FAFB06043B0100053B")
    assert c.enable(False) == bytes.fromhex("FAFB06043B0000043B")
    assert decode(c.config_request(1)) == Command(18, 1, None, b"\x3b\x01\x00")
    assert decode(c.estop()).cmd == Cmd.E_STOP and decode(c.stop()).cmd == Cmd.STOP
    assert decode(c.seto()) == Command(Cmd.SETO, None, None, b"")
    for fn, cmd in [
        (c.vel, Cmd.VEL),
        (c.rvel, Cmd.RVEL),
        (c.rotate, Cmd.ROTATE),
        (c.head, Cmd.HEAD),
        (c.dhead, Cmd.DHEAD),
        (c.dchead, Cmd.DCHEAD),
        (c.move, Cmd.MOVE),
        (c.seta, Cmd.SETA),
        (c.setv, Cmd.SETV),
        (c.setra, Cmd.SETRA),
        (c.setrv, Cmd.SETRV),
    ]:
        assert decode(fn(-123))[:3] == (cmd, -123, None)
        assert decode(fn(456))[:3] == (cmd, 456, None)
    assert decode(c.sonar(True))[:2] == (Cmd.SONAR, 1)
    assert decode(c.sonar(0))[:2] == (Cmd.SONAR, 0)
    assert decode(c.encoder(2))[:2] == (Cmd.ENCODER, 2)
    assert decode(c.iorequest(2))[:2] == (Cmd.IOREQUEST, 2)
    assert decode(c.hostbaud(38400))[:2] == (Cmd.HOSTBAUD, 2) == decode(c.hostbaud(2))[:2]
    assert decode(c.bumpstall(3))[:2] == (Cmd.BUMPSTALL, 3)
    assert decode(c.soundtog(False))[:2] == (Cmd.SOUNDTOG, 0)
    assert decode(c.say([(10, 60), (10, 64)])).str_arg == bytes([10, 60, 10, 64])
    assert decode(c.polling([1, 2, 3])).str_arg == b"\x01\x02\x03"
    for bad in (
        lambda: c.hostbaud(4800),
        lambda: c.bumpstall(4),
        lambda: c.sonar(9),
        lambda: c.sync(3),
        lambda: c.encoder(-1),
        lambda: c.say(b"\x01"),
        lambda: c.say([(1, 2)] * 21),
        lambda: c.say([(300, 1)]),
    ):
        with pytest.raises(ValueError):
            bad()


def test_decoder_tolerance() -> None:
    # ARIA's extra int argument on OPEN/CLOSE/E_STOP, trailing garbage, truncated args.
    assert decode_command(Frame(1, b"\x3b\x01\x00\x99\x98")) == Command(1, 1, None, b"\x3b\x01\x00\x99\x98")
    assert decode_command(Frame(11, b"\x3b\x01")) == Command(11, None, None, b"\x3b\x01")
    assert decode_command(Frame(11, b"\x77\x01\x00"))[:3] == (11, None, None)
    assert decode_command(Frame(3, b"\x2b\x05\x01\x02")).str_arg == b"\x01\x02"  # L beyond data
    assert decode_command(Frame(3, b"\x2b")).str_arg is None
    # AMRISim-style SETO with three ints.
    seto3 = Frame(7, b"\x3b\x10\x00\x1b\x20\x00\x3b\x5a\x00")
    assert c.int_args(decode_command(seto3)) == [16, -32, 90]
    assert decode_command(Frame(200, b"")).name == "CMD200"
    with pytest.raises(ValueError):
        decode(b"\x00\x01")


@given(st.integers(0, 255), st.integers(-32767, 32767))
def test_int_command_round_trip(cmd: int, value: int) -> None:
    assert decode(encode_command(cmd, value))[:3] == (cmd, value, None)


@given(st.integers(0, 255), st.binary(max_size=194), st.booleans())
def test_string_command_round_trip(cmd: int, payload: bytes, nul: bool) -> None:
    assert decode(encode_command(cmd, payload, nul=nul))[:3] == (cmd, None, payload)


@given(st.integers(-128, 127), st.integers(-128, 127))
def test_vel2_round_trip(left: int, right: int) -> None:
    cmd = decode(c.vel2(left * 20, right * 20))
    assert cmd.cmd == Cmd.VEL2 and vel2_split(cmd.int_arg) == (left, right)


@given(st.floats(-5000, 5000), st.floats(-5000, 5000))
def test_vel2_quantisation_error_bounded(left: float, right: float) -> None:
    lc, rc = vel2_split(decode(c.vel2(left, right)).int_arg)
    for v, k in ((left, lc), (right, rc)):
        clamped = max(-128 * 20, min(127 * 20, v))
        assert abs(k * 20 - clamped) <= 10 + 1e-9


@given(st.integers(0, 255), st.binary(max_size=30))
def test_decode_command_never_raises(cmd: int, data: bytes) -> None:
    out = decode_command(Frame(cmd, data))
    assert out.cmd == cmd and out.raw == data


def test_parser_with_commands() -> None:
    stream = c.open_(1) + c.enable(True) + c.vel(-300) + c.vel2(-100, 100) + c.pulse()
    frames = StreamParser(None).feed(stream)
    assert [decode_command(f)[:2] for f in frames] == [(1, 1), (4, 1), (11, -300), (32, -1275), (0, None)]


@given(st.sampled_from([Cmd.VEL, Cmd.RVEL, Cmd.ROTATE, Cmd.HEAD, Cmd.SETV]), st.integers(-32767, 32767))
def test_the_one_step_int_packet_is_the_general_encoders_bytes(cmd: Cmd, value: int) -> None:
    assert c.int_packet(cmd, value) == encode_command(cmd, value)


@pytest.mark.parametrize("bad", [32768, -32768, 10**6])
def test_the_one_step_int_packet_refuses_what_the_general_one_refuses(bad: int) -> None:
    with pytest.raises(ValueError, match="outside"):
        c.int_packet(Cmd.VEL, bad)
    with pytest.raises(ValueError, match="outside"):
        c.vel(bad)
