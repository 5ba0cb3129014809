"""Framing, checksum and stream-parser behaviour (hand cases from the reference + properties)."""

from __future__ import annotations

import random

import pytest
from hypothesis import given
from hypothesis import strategies as st
from support.arcos_fuzz import reference_parse  # an independent byte-by-byte oracle

from p3dx_rt.arcos.framing import (
    MAX_SEND_COUNT,
    ROBOT_PACKET_TYPES,
    Frame,
    StreamParser,
    checksum,
    frame,
    make_frame,
)

# Worked examples of the reference, section 3.
WORKED = [
    ("0B3B2C01", 0x373C),
    ("0F2B060A3C0A400A43", 0x910A),
    ("9040E201002EE1FFFF", 0x5491),
    ("043B0100", 0x053B),
    ("01", 0x0001),
]


@pytest.mark.parametrize(("body_hex", "expected"), WORKED)
def test_checksum_worked_examples(body_hex: str, expected: int) -> None:
    assert checksum(bytes.fromhex(body_hex)) == expected


def test_checksum_odd_byte_is_xored_not_added() -> None:
    # 0x01 0x02 0xFF: pair 0x0102, leftover 0xFF XOR -> 0x01FD (adding would give 0x0201).
    assert checksum(b"\x01\x02\xff") == 0x0102 ^ 0xFF


def test_frame_layout() -> None:
    assert frame(bytes.fromhex("0B3B2C01")) == bytes.fromhex("FAFB060B3B2C01373C")
    assert make_frame(0x01) == bytes.fromhex("FAFB03010001")


def test_frame_refuses_over_200() -> None:
    frame(bytes(MAX_SEND_COUNT - 2))  # exactly N = 200 is fine
    with pytest.raises(ValueError, match="too long"):
        frame(bytes(MAX_SEND_COUNT - 1))
    with pytest.raises(ValueError):
        frame(b"")
    with pytest.raises(ValueError):
        make_frame(256)


VEL300 = bytes.fromhex("FAFB060B3B2C01373C")
ENABLE1 = bytes.fromhex("FAFB06043B0100053B")


def test_parser_junk_and_split() -> None:
    p = StreamParser(None)
    out = p.feed(b"WMS2\r" + VEL300[:4])
    assert out == [] and p.pending == 4
    out = p.feed(VEL300[4:] + b"\x00\xfa")
    assert out == [Frame(0x0B, bytes.fromhex("3B2C01"))]
    assert p.stats.junk_bytes == 6 and p.stats.frames == 1 and p.pending == 1


def test_parser_bad_checksum_is_dropped_and_counted() -> None:
    p = StreamParser(None)
    bad = bytearray(VEL300)
    bad[-1] ^= 1
    assert p.feed(bytes(bad) + ENABLE1) == [Frame(0x04, bytes.fromhex("3B0100"))]
    assert p.stats.bad_checksums == 1 and p.stats.frames == 1
    assert p.stats.junk_bytes == len(bad)


def test_parser_finds_frame_inside_corrupt_frame() -> None:
    # A header with a count that swallows the real frame that follows; its checksum fails, and
    # the search restarts right after its FA, so the inner frame is still recovered.
    corrupt = bytes.fromhex("FAFB0C") + b"\x0b\x01" + ENABLE1 + b"\x00\x00\x00"
    p = StreamParser(None)
    frames = p.feed(corrupt)
    assert frames == [Frame(0x04, bytes.fromhex("3B0100"))]
    assert p.stats.bad_checksums == 1


def test_parser_oversize_and_undersize_counts() -> None:
    p = StreamParser(None)
    assert p.feed(b"\xfa\xfb\xfa" + ENABLE1) != []  # count 250 > 249
    assert p.feed(b"\xfa\xfb\x02" + ENABLE1) != []  # count 2 < 3
    assert p.stats.oversize == 2 and p.stats.frames == 2


def test_parser_accepts_count_249_but_max_count_configurable() -> None:
    body = bytes([0x32]) + bytes(246)
    pkt = b"\xfa\xfb" + bytes([249]) + body + bytes([checksum(body) >> 8, checksum(body) & 0xFF])
    assert len(StreamParser().feed(pkt)) == 1
    p = StreamParser(max_count=200)
    assert p.feed(pkt) == [] and p.stats.oversize == 1


def test_parser_unknown_types_counted_and_optionally_dropped() -> None:
    p = StreamParser()  # robot -> client types
    assert 0x0B not in ROBOT_PACKET_TYPES
    assert len(p.feed(VEL300)) == 1 and p.stats.unknown_types == 1
    q = StreamParser(drop_unknown=True)
    assert q.feed(VEL300) == [] and q.stats.unknown_types == 1 and q.stats.frames == 1


def test_parser_inter_byte_timeout_with_injected_time() -> None:
    p = StreamParser(None)
    assert p.feed(VEL300[:5], now=10.0) == []
    # 99 ms later the rest still completes the frame.
    assert len(p.feed(VEL300[5:], now=10.099)) == 1
    assert p.feed(VEL300[:5], now=11.0) == []
    # 150 ms of silence: the partial frame is discarded, and the tail alone is junk.
    assert p.feed(VEL300[5:] + ENABLE1, now=11.150) == [Frame(0x04, bytes.fromhex("3B0100"))]
    assert p.stats.timeouts == 1
    assert p.expire(20.0) == [] and p.stats.timeouts == 1
    p.feed(VEL300[:3], now=21.0)
    assert p.expire(21.05) == [] and p.pending == 3
    assert p.expire(21.2) == [] and p.pending == 0 and p.stats.timeouts == 2


def test_timeout_recovers_frame_behind_corrupt_count() -> None:
    # A corrupt header claims 200 bytes; the real ENABLE frame after it is complete but held
    # back. When the line goes quiet for > 100 ms the stale header is given up and the frame found.
    p = StreamParser(None)
    assert p.feed(b"\xfa\xfb\xc8" + ENABLE1, now=1.0) == []
    assert p.feed(b"", now=1.05) == []
    assert p.feed(VEL300, now=1.2) == [Frame(0x04, bytes.fromhex("3B0100")), Frame(0x0B, bytes.fromhex("3B2C01"))]
    assert p.stats.timeouts == 1 and p.pending == 0


def test_flush_at_end_of_stream() -> None:
    p = StreamParser(None)
    assert p.feed(b"\xfa\xfb\xc8" + ENABLE1 + b"\xfa") == []
    assert p.flush() == [Frame(0x04, bytes.fromhex("3B0100"))]
    assert p.pending == 0 and p.stats.junk_bytes == 4 and p.stats.timeouts == 0


def test_parser_without_now_never_times_out() -> None:
    p = StreamParser(None)
    p.feed(VEL300[:5])
    assert len(p.feed(VEL300[5:])) == 1 and p.stats.timeouts == 0


def test_parser_rejects_non_bytes_and_accepts_memoryview() -> None:
    p = StreamParser(None)
    with pytest.raises(TypeError):
        p.feed("FAFB")  # type: ignore[arg-type]
    assert p.feed(memoryview(bytearray(VEL300))) == [Frame(0x0B, bytes.fromhex("3B2C01"))]
    assert p.feed(bytearray(VEL300[:4])) == [] and p.feed(memoryview(VEL300[4:])) != []


def test_parser_config_validation() -> None:
    with pytest.raises(ValueError):
        StreamParser(max_count=2)
    with pytest.raises(ValueError):
        StreamParser(timeout_s=0)


def test_parser_many_fa_bytes_then_frame() -> None:
    p = StreamParser(None)
    assert p.feed(b"\xfa" * 1000 + b"\xfa\xfb" + ENABLE1) == [Frame(0x04, bytes.fromhex("3B0100"))]
    assert p.stats.junk_bytes == 1002


bodies = st.binary(min_size=1, max_size=MAX_SEND_COUNT - 2)


@given(bodies)
def test_frame_then_parse_round_trip(body: bytes) -> None:
    assert StreamParser(None).feed(frame(body)) == [Frame(body[0], body[1:])]


@given(st.lists(bodies, min_size=1, max_size=6), st.lists(st.binary(max_size=40), min_size=7, max_size=7))
def test_frames_embedded_in_junk_are_recovered(frames_: list[bytes], junks: list[bytes]) -> None:
    # Junk must not accidentally contain FA, otherwise it may legitimately start a frame that
    # swallows ours until its checksum fails (that case is covered by the parser resync test).
    junks = [j.replace(b"\xfa", b"\x00") for j in junks]
    stream = junks[0] + b"".join(frame(b) + j for b, j in zip(frames_, junks[1:], strict=False))
    out = StreamParser(None).feed(stream)
    assert out == [Frame(b[0], b[1:]) for b in frames_]


@given(st.lists(bodies, min_size=1, max_size=4), st.binary(max_size=300))
def test_frames_after_arbitrary_junk_are_recovered(frames_: list[bytes], junk: bytes) -> None:
    # Arbitrary junk (may contain FA FB): once the parser is past it, every frame is recovered,
    # as long as the junk cannot claim the frames' bytes (its last FA is followed by < 252 bytes).
    p = StreamParser(None)
    p.feed(junk + b"\x00" * 260)
    out = p.feed(b"".join(frame(b) for b in frames_))
    assert out == [Frame(b[0], b[1:]) for b in frames_]


@given(st.binary(max_size=2000), st.integers(0, 2**32))
def test_chunking_does_not_change_frames(stream: bytes, seed: int) -> None:
    rnd = random.Random(seed)
    stream = stream + frame(b"\x32" + stream[:50])
    whole = StreamParser(None)
    expected = whole.feed(stream)
    chunked = StreamParser(None)
    got: list[Frame] = []
    i = 0
    while i < len(stream):
        n = rnd.randint(0, 64)
        got += chunked.feed(stream[i : i + n])
        i += n
    assert got == expected
    assert chunked.stats == whole.stats


@given(st.lists(st.binary(max_size=300), max_size=10))
def test_parser_never_raises(chunks: list[bytes]) -> None:
    p = StreamParser()
    for k, c in enumerate(chunks):
        for f in p.feed(c, now=k * 0.07):
            assert isinstance(f, Frame)
    s = p.stats
    assert s.bytes_in == sum(map(len, chunks))
    assert p.pending <= 3 + 249


@given(bodies, st.binary(max_size=300), st.binary(max_size=300), st.integers(1, 64))
def test_frame_in_arbitrary_junk_matches_oracle_and_is_found(
    body: bytes, before: bytes, after: bytes, chunk: int
) -> None:
    # Junk on both sides may contain FA FB and count bytes. Compared with the independent
    # byte-by-byte oracle of the fuzzer; the embedded frame itself must be among the frames
    # (unless junk happens to form a valid frame overlapping it: chance ~2^-16 per header).
    stream = before + frame(body) + after
    p = StreamParser(None)
    got: list[Frame] = []
    for i in range(0, len(stream), chunk):
        got += p.feed(stream[i : i + chunk])
    got += p.flush()
    assert [(f.type, f.data) for f in got] == reference_parse(stream)
    assert Frame(body[0], body[1:]) in got
