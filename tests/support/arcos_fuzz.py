"""The ARCOS parser fuzzer's parts: an independent byte-by-byte reference parser and checksum
(the differential oracle), a corpus of real encoded streams, the mutators, and `run_fuzz`.

Inputs are random bytes and mutations (bit flips, truncation, duplication, insertion, deletion,
header injection, splicing) of real encoded streams: SIPs of every shape, the shared vectors,
commands, CONFIG/SYNC2/ENCODER/IO packets. Each input goes through `StreamParser` in random
chunks (sometimes with timestamps that trigger the inter-byte timeout) and every frame it yields
through the matching decoder; the raw input bytes are also offered to every decoder directly.
Checked: the parser never raises; decoders raise nothing but `PacketError`; and, without
timestamps, the parser's frames equal those of the reference parser. The tests run it small
(`tests/test_arcos_fuzz.py`); `bench/fuzz_parser.py` runs 10^6 inputs.
"""

from __future__ import annotations

import json
import random
import sys
import time
import traceback
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any

from p3dx_rt.arcos import commands as C
from p3dx_rt.arcos import packets as P
from p3dx_rt.arcos.framing import Frame, StreamParser
from p3dx_rt.arcos.units import Odometry, sip_to_state, units_for_subclass

ROOT = Path(__file__).resolve().parents[2]
VECTORS_FILE = ROOT / "tests" / "data" / "arcos-vectors.json"


# ---- independent oracle ----------------------------------------------------------------------


def reference_checksum(body: bytes) -> int:
    """Checksum the slow way, straight from the reference's pseudo-code."""
    total = 0
    i = 0
    while i + 1 < len(body):
        total = (total + body[i] * 256 + body[i + 1]) % 65536
        i += 2
    if i < len(body):
        total ^= body[i]
    return total


def reference_parse(data: bytes, max_count: int = 249) -> list[tuple[int, bytes]]:
    """Byte-by-byte parse of a complete stream: at each offset, is a valid frame starting here?"""
    out: list[tuple[int, bytes]] = []
    i = 0
    n = len(data)
    while i < n:
        if data[i] == 0xFA and i + 2 < n and data[i + 1] == 0xFB:
            count = data[i + 2]
            end = i + 3 + count
            if 3 <= count <= max_count and end <= n:
                body = data[i + 3 : end - 2]
                if reference_checksum(body) == data[end - 2] * 256 + data[end - 1]:
                    out.append((body[0], body[1:]))
                    i = end
                    continue
        i += 1
    return out


# ---- corpus -----------------------------------------------------------------------------------


def _random_sip(rnd: random.Random) -> P.Sip:
    n_sonar = rnd.choice([0, 0, 1, 3, 8, 16, 16, 32])
    sip = P.Sip(
        type=rnd.choice([P.SIP_STOPPED, P.SIP_MOVING]),
        xpos=rnd.randint(-32768, 32767),
        ypos=rnd.randint(-32768, 32767),
        thpos=rnd.randint(-2048, 4095),
        l_vel=rnd.randint(-2000, 2000),
        r_vel=rnd.randint(-2000, 2000),
        battery=rnd.randint(0, 255),
        stall_bumpers=rnd.randint(0, 0xFFFF),
        control=rnd.randint(-2048, 2047),
        flags=rnd.randint(0, 0xFFFF),
        compass=rnd.randint(0, 255),
        sonar=tuple((rnd.randint(0, 15), rnd.randint(0, 5000)) for _ in range(n_sonar)),
    )
    tail = rnd.randint(-1, len(P._TAIL_FIELDS))
    if tail >= 0:
        sip = replace(sip, grip_state=0, anport=0, analog=rnd.randint(0, 255), digin=255, digout=0)
        values = {
            "battery_x10": rnd.randint(0, 300),
            "charge_state": rnd.randint(0, 4),
            "rotvel": rnd.randint(-3000, 3000),
            "fault_flags": rnd.randint(0, 0xFFFF),
            "latvel": rnd.randint(-100, 100),
            "temperature": rnd.randint(-128, 127),
            "soc": rnd.randint(-128, 127),
            "uc_time": rnd.randint(0, 2**32 - 1),
            "flags3": rnd.randint(0, 2**32 - 1),
        }
        sip = replace(sip, **{name: values[name] for name, _ in P._TAIL_FIELDS[:tail]})
    return sip


def build_corpus(seed: int = 12345) -> list[bytes]:
    """Real encoded streams: vector packets, SIP streams, command sequences, other packets."""
    rnd = random.Random(seed)
    vectors = [bytes.fromhex(v["hex"]) for v in json.loads(VECTORS_FILE.read_text())]
    corpus: list[bytes] = list(vectors)
    corpus.append(b"".join(vectors))
    for _ in range(200):
        corpus.append(b"".join(P.encode_sip(_random_sip(rnd)) for _ in range(rnd.randint(1, 4))))
    cmds = [
        C.open_(1),
        C.enable(True),
        C.vel(300),
        C.vel(-300),
        C.rvel(-15),
        C.vel2(-100, 100),
        C.pulse(),
        C.polling(b"\x01\x02\x03\x04"),
        C.say([(10, 60), (10, 64)]),
        C.digout(0xFF, 0x0F),
        C.hostbaud(2),
        C.estop(1),
        C.close(1),
        C.config_request(1),
        C.head(-90),
        C.move(500),
        C.seta(-300),
    ]
    for _ in range(50):
        corpus.append(b"".join(rnd.choice(cmds) for _ in range(rnd.randint(1, 6))))
    cfg = P.ConfigPacket(
        robot_class="Pioneer",
        subclass="p3dx-sh",
        serial_number="FAKE0001",
        rot_vel_top=500,
        trans_vel_top=2200,
        name="FakeP3DX",
        sip_cycle=100,
        watchdog=2000,
        trans_vel_max=1500,
        pdb_port=1,
        gyro_rate_limit=300,
    )
    corpus += [
        P.encode_config(cfg),
        P.encode_sync_reply(P.SyncReply("MobileSim", "Pioneer", "p3dx")),
        P.encode_encoder(P.EncoderPacket(-5, 2**31 - 1)),
        P.encode_io(P.IoPacket((1, 2), (3,), (1023, 7))),
    ]
    return corpus


# ---- mutators ---------------------------------------------------------------------------------


def _bitflip(rnd: random.Random, b: bytearray) -> None:
    for _ in range(rnd.randint(1, 4)):
        if b:
            i = rnd.randrange(len(b))
            b[i] ^= 1 << rnd.randrange(8)


def _truncate(rnd: random.Random, b: bytearray) -> None:
    if b:
        cut = rnd.randrange(len(b))
        if rnd.random() < 0.5:
            del b[cut:]
        else:
            del b[:cut]


def _duplicate(rnd: random.Random, b: bytearray) -> None:
    if b:
        i = rnd.randrange(len(b))
        j = min(len(b), i + rnd.randint(1, 100))
        b[j:j] = b[i:j] * rnd.randint(1, 3)


def _insert(rnd: random.Random, b: bytearray) -> None:
    i = rnd.randint(0, len(b))
    b[i:i] = rnd.randbytes(rnd.randint(1, 20))


def _delete(rnd: random.Random, b: bytearray) -> None:
    if b:
        i = rnd.randrange(len(b))
        del b[i : i + rnd.randint(1, 10)]


def _header(rnd: random.Random, b: bytearray) -> None:
    i = rnd.randint(0, len(b))
    b[i:i] = rnd.choice([b"\xfa", b"\xfa\xfb", b"\xfa\xfb" + bytes([rnd.randint(0, 255)]), b"\xfa\xfa\xfb\xfb"])


def _byte_set(rnd: random.Random, b: bytearray) -> None:
    for _ in range(rnd.randint(1, 3)):
        if b:
            b[rnd.randrange(len(b))] = rnd.choice([0x00, 0xFF, 0xFA, 0xFB, 0x7F, 0x80, rnd.randint(0, 255)])


MUTATORS = {
    "bitflip": _bitflip,
    "truncate": _truncate,
    "duplicate": _duplicate,
    "insert": _insert,
    "delete": _delete,
    "header": _header,
    "byte_set": _byte_set,
}


def make_input(rnd: random.Random, corpus: list[bytes]) -> tuple[str, bytes]:
    r = rnd.random()
    if r < 0.15:
        return "random", rnd.randbytes(rnd.randint(0, 300))
    b = bytearray(rnd.choice(corpus))
    if r < 0.25:
        other = rnd.choice(corpus)
        b[rnd.randint(0, len(b)) : 0] = other[rnd.randint(0, len(other)) :]
        label = "splice"
    else:
        names = rnd.sample(list(MUTATORS), rnd.randint(1, 3))
        for name in names:
            MUTATORS[name](rnd, b)
        label = "+".join(sorted(names)) if len(names) == 1 else "multi"
    return label, bytes(b)


# ---- the run ----------------------------------------------------------------------------------

_DECODERS = (P.decode_sip, P.decode_sync_reply, P.decode_config, P.decode_encoder, P.decode_io)
_UNITS = (units_for_subclass("p3dx"), units_for_subclass("p3dx-sh"))


def _decode_frame(fr: Frame, odo: Odometry) -> str | None:
    """Run the decoders a client and the fake robot would run; PacketError is an accepted outcome.

    Returns a message if a decoded SIP does not re-encode to the very same bytes (the SIP
    decoder is lossless: unparsed trailing bytes are kept in ``extra``).
    """
    C.decode_command(fr)
    try:
        pkt = P.decode_robot_packet(fr)
    except P.PacketError:
        return None
    if isinstance(pkt, P.Sip):
        sip_to_state(pkt, odo.units, odo, 0.0, 0)
        if pkt.byte_count <= 200 and P.encode_sip(pkt)[3:-2] != fr.body():
            return f"SIP re-encode differs for {fr.body().hex()}"
    return None


def run_fuzz(n: int, seed: int = 1, *, differential_every: int = 1, progress: bool = False) -> dict[str, Any]:
    """Fuzz ``n`` inputs; returns counts (inputs, exceptions, mismatches, frames, ...)."""
    rnd = random.Random(seed)
    corpus = build_corpus(seed)
    kinds: Counter[str] = Counter()
    exceptions: list[str] = []
    mismatches: list[str] = []
    frames_total = 0
    bytes_total = 0
    decoder_calls = 0
    packet_errors = 0
    timed_inputs = 0
    odo = Odometry(_UNITS[1])
    t0 = time.perf_counter()
    for k in range(n):
        kind, data = make_input(rnd, corpus)
        kinds[kind] += 1
        bytes_total += len(data)
        timed = rnd.random() < 0.2
        parser = StreamParser(None if rnd.random() < 0.5 else P_KNOWN)
        try:
            frames: list[Frame] = []
            i = 0
            now = 0.0
            while i < len(data):
                step = rnd.choice((1, 3, 8, 64, 512))
                if timed:
                    now += rnd.choice((0.001, 0.01, 0.2))
                    frames += parser.feed(data[i : i + step], now=now)
                else:
                    frames += parser.feed(data[i : i + step])
                i += step
            frames += parser.flush()
            frames_total += len(frames)
            if timed:
                timed_inputs += 1
            elif k % differential_every == 0:
                want = reference_parse(data)
                got = [(f.type, f.data) for f in frames]
                if got != want:
                    mismatches.append(data.hex())
            for fr in frames:
                problem = _decode_frame(fr, odo)
                if problem:
                    mismatches.append(problem)
        except Exception:  # noqa: BLE001 - the point is to catch anything
            exceptions.append(f"parser/decoder on {data.hex()}: {traceback.format_exc(limit=3)}")
        # Raw bytes straight into every decoder, as if they were a verified frame's data.
        ptype = data[0] if data and rnd.random() < 0.3 else rnd.choice((0x32, 0x33, 0x02, 0x20, 0x90, 0xF0))
        fr = Frame(ptype, data[1:] if rnd.random() < 0.5 else data)
        for dec in _DECODERS:
            decoder_calls += 1
            try:
                dec(fr)
            except P.PacketError:
                packet_errors += 1
            except Exception:  # noqa: BLE001
                exceptions.append(f"{dec.__name__} on {fr!r}: {traceback.format_exc(limit=3)}")
        try:
            C.decode_command(fr)
        except Exception:  # noqa: BLE001
            exceptions.append(f"decode_command on {fr!r}: {traceback.format_exc(limit=3)}")
        if progress and k and k % 100_000 == 0:
            print(f"  {k} inputs, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    elapsed = time.perf_counter() - t0
    return {
        "inputs": n,
        "exceptions": len(exceptions),
        "mismatches": len(mismatches),
        "exception_samples": exceptions[:5],
        "mismatch_samples": mismatches[:5],
        "frames": frames_total,
        "bytes": bytes_total,
        "decoder_calls": decoder_calls,
        "packet_errors": packet_errors,
        "timed_inputs": timed_inputs,
        "seconds": elapsed,
        "kinds": dict(sorted(kinds.items())),
        "corpus_size": len(corpus),
        "seed": seed,
    }


P_KNOWN = frozenset({0x02, 0x20, 0x32, 0x33, 0x90, 0xF0})
