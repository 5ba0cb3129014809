"""ARCOS packet framing: header, byte count, checksum, and an incremental stream parser.

Wire layout: ``FA FB N body... CHK_HI CHK_LO`` where ``body`` is the command/type byte plus its
data and ``N = len(body) + 2`` (the checksum is counted, the header and ``N`` itself are not).
The checksum adds the body as *big-endian* 16-bit words and XORs an odd trailing byte into the
low byte; it is the only big-endian item of the protocol.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import NamedTuple

HEADER = b"\xfa\xfb"
HEADER_1 = 0xFA
HEADER_2 = 0xFB

#: Largest byte count we ever send (manuals: 200 data bytes for ARCOS; AMRISim warns above 200).
MAX_SEND_COUNT = 200
#: Largest byte count the parser accepts (an AROS edition allows 249; anything larger is garbage).
MAX_RECV_COUNT = 249
#: Smallest legal byte count: type byte + two checksum bytes.
MIN_COUNT = 3
#: ARIA gives up on a partial packet when no byte arrives for this long.
INTER_BYTE_TIMEOUT_S = 0.100

#: Robot -> client packet types the reference lists (sync echoes, SYNC2 reply, CONFIG, SIPs,
#: simulator, accessory, IO, encoder and reset notices).
ROBOT_PACKET_TYPES: frozenset[int] = frozenset(
    {
        0x00,
        0x01,
        0x02,
        0x20,
        0x32,
        0x33,
        0x34,
        0x60,
        0x61,
        0x62,
        0x63,
        0x66,
        0x7B,
        0x7C,
        0x90,
        0x95,
        0x98,
        0x9A,
        0xB0,
        0xB8,
        0xC0,
        0xC8,
        0xE0,
        0xF0,
        0xF8,
        0xFA,
        0xFE,
        0xFF,
    }
)

_WORDS: dict[int, struct.Struct] = {}


def _words(n: int) -> struct.Struct:
    s = _WORDS.get(n)
    if s is None:
        s = _WORDS[n] = struct.Struct(f">{n}H")
    return s


def checksum(body: bytes | bytearray | memoryview) -> int:
    """ARCOS checksum of ``body`` (type byte .. last data byte) as a 16-bit integer."""
    return _checksum_range(body, 0, len(body))


def _checksum_range(buf: bytes | bytearray | memoryview, start: int, stop: int) -> int:
    n = stop - start
    pairs = n >> 1
    total = sum(_words(pairs).unpack_from(buf, start)) & 0xFFFF if pairs else 0
    if n & 1:
        total ^= buf[stop - 1]
    return total


class Frame(NamedTuple):
    """One verified packet: ``type`` is the command number or packet type, ``data`` the bytes after it."""

    type: int
    data: bytes

    def body(self) -> bytes:
        return bytes((self.type,)) + self.data


def frame(body: bytes | bytearray) -> bytes:
    """Wrap ``body`` (type byte + data) into a complete packet with header, count and checksum."""
    n = len(body) + 2
    if len(body) < 1:
        raise ValueError("an ARCOS packet needs at least the command/type byte")
    if n > MAX_SEND_COUNT:
        raise ValueError(f"ARCOS packet too long: byte count {n} > {MAX_SEND_COUNT} ({len(body) - 1} data bytes)")
    c = checksum(body)
    return b"%b%c%b%c%c" % (HEADER, n, bytes(body), c >> 8, c & 0xFF)


def make_frame(type_: int, data: bytes = b"") -> bytes:
    """Convenience: ``frame(bytes([type_]) + data)`` with a range check on the type byte."""
    if not 0 <= type_ <= 0xFF:
        raise ValueError(f"packet type/command {type_} outside 0..255")
    return frame(bytes((type_,)) + bytes(data))


@dataclass(slots=True)
class ParserStats:
    """Counters of a `StreamParser`; every dropped byte is accounted for in exactly one counter path."""

    frames: int = 0  # frames with a valid checksum (delivered, incl. unknown types unless dropped)
    bytes_in: int = 0  # every byte fed
    junk_bytes: int = 0  # bytes skipped while searching for a header (incl. the FA of bad frames)
    bad_checksums: int = 0  # complete frames whose checksum did not match
    oversize: int = 0  # header with a count byte outside MIN_COUNT..max_count (too long or < 3)
    unknown_types: int = 0  # valid frames whose type is not in the parser's known set
    timeouts: int = 0  # partial frames discarded by the inter-byte timeout

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class StreamParser:
    """Turns bytes in arbitrary chunks into verified `Frame` objects; never raises on any input.

    Resynchronisation follows ARIA: scan for ``FA FB``, take the count, verify the checksum; on a bad
    checksum or an impossible count the search restarts at the byte after that ``FA``, so a genuine
    frame hidden inside a corrupt one is still found. With ``now`` passed to `feed`, a partial frame
    whose last byte is older than ``timeout_s`` is discarded (ARIA's 100 ms inter-byte timeout).

    ``known_types`` (default: the robot -> client types of the reference; ``None`` = accept all)
    only drives the ``unknown_types`` counter; unknown frames are still returned unless
    ``drop_unknown`` is set, because skipping them is the handler's decision.
    """

    __slots__ = ("_buf", "_last_rx", "stats", "known_types", "drop_unknown", "max_count", "timeout_s")

    def __init__(
        self,
        known_types: Iterable[int] | None = ROBOT_PACKET_TYPES,
        *,
        drop_unknown: bool = False,
        max_count: int = MAX_RECV_COUNT,
        timeout_s: float = INTER_BYTE_TIMEOUT_S,
    ) -> None:
        if not MIN_COUNT <= max_count <= 255:
            raise ValueError(f"max_count must be within {MIN_COUNT}..255, got {max_count}")
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        self._buf = bytearray()
        self._last_rx: float | None = None
        self.stats = ParserStats()
        self.known_types: frozenset[int] | None = None if known_types is None else frozenset(known_types)
        self.drop_unknown = drop_unknown
        self.max_count = max_count
        self.timeout_s = timeout_s

    @property
    def pending(self) -> int:
        """Bytes held back as the start of a frame that is not complete yet."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial frame (e.g. after a baud-rate change); counters are kept."""
        self._buf.clear()
        self._last_rx = None

    def expire(self, now: float) -> list[Frame]:
        """Apply the inter-byte timeout at time ``now``.

        If the held partial frame is older than ``timeout_s`` it is abandoned: its FA is dropped
        and the held bytes are rescanned (a short real frame may sit behind a corrupt count byte).
        Returns the frames recovered that way (usually none).
        """
        if self._buf and self._last_rx is not None and now - self._last_rx > self.timeout_s:
            self.stats.timeouts += 1
            return self.flush()
        return []

    def flush(self) -> list[Frame]:
        """End of stream: give up every partial frame, rescanning what follows each dropped FA."""
        out: list[Frame] = []
        try:
            while self._buf:
                del self._buf[:1]
                self.stats.junk_bytes += 1
                out += self.feed(b"", None)
        except Exception:  # pragma: no cover - defensive, as in feed
            self._buf.clear()
        return out

    def feed(self, data: bytes | bytearray | memoryview, now: float | None = None) -> list[Frame]:
        """Add received bytes and return every frame completed by them, in stream order.

        Any byte content is fine; only a non-bytes argument (a programming error) raises TypeError.
        Once per SIP: the scan and the checksum are written out here rather than called.
        """
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise TypeError(f"StreamParser.feed needs bytes, got {type(data).__name__}")
        try:
            stats = self.stats
            out: list[Frame] = []
            if now is not None:
                if self._buf:
                    out = self.expire(now)
                if data:
                    self._last_rx = now
            held = self._buf
            if held:
                held += data
                buf: bytes | bytearray = held
            else:
                # Common case (nothing pending): scan the caller's bytes without copying them first.
                buf = data if isinstance(data, (bytes, bytearray)) else bytes(data)
            stats.bytes_in += len(data)
            end_buf = len(buf)
            pos = 0
            known = self.known_types
            max_count = self.max_count
            junk = 0
            find = buf.find
            while True:
                i = find(0xFA, pos)
                if i < 0:
                    junk += end_buf - pos
                    pos = end_buf
                    break
                junk += i - pos
                if i + 3 > end_buf:
                    # A lone FA (or FA FB) at the very end: keep it unless the next byte already rules it out.
                    if i + 1 < end_buf and buf[i + 1] != 0xFB:
                        junk += 1
                        pos = i + 1
                        continue
                    pos = i
                    break
                if buf[i + 1] != 0xFB:
                    junk += 1
                    pos = i + 1
                    continue
                n = buf[i + 2]
                if n < MIN_COUNT or n > max_count:
                    stats.oversize += 1
                    junk += 1
                    pos = i + 1
                    continue
                end = i + 3 + n
                if end > end_buf:
                    pos = i
                    break
                body_end = end - 2
                # `_checksum_range(buf, i + 3, body_end)`, written out
                pairs = (n - 2) >> 1
                words = _WORDS.get(pairs) or _words(pairs)
                total = sum(words.unpack_from(buf, i + 3)) & 0xFFFF if pairs else 0
                if n & 1:
                    total ^= buf[body_end - 1]
                if total != (buf[body_end] << 8 | buf[body_end + 1]):
                    stats.bad_checksums += 1
                    junk += 1
                    pos = i + 1
                    continue
                ptype = buf[i + 3]
                pos = end
                stats.frames += 1
                if known is not None and ptype not in known:
                    stats.unknown_types += 1
                    if self.drop_unknown:
                        continue
                out.append(Frame(ptype, bytes(buf[i + 4 : body_end])))
            stats.junk_bytes += junk
            if buf is held:
                if pos:
                    del held[:pos]
            elif pos < end_buf:
                held += buf[pos:]
            return out
        except Exception:  # pragma: no cover - defensive: the hot path must never take the link down
            self._buf.clear()
            return []
