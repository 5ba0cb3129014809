"""ARCOS codec benchmark: stream-parser throughput and per-packet encode/decode cost.

    .venv/bin/python bench/bench_codec.py [--quick]

The parser is measured on a stream of MobileSim-like SIPs (16 sonar pairs + tail, 89 bytes each)
fed one SIP per call (what a serial/TCP read delivers at 10 Hz) and in 4 KiB chunks, on a noisy
stream (junk and corrupted frames), and side by side with a conventional per-byte state-machine parser
as the baseline. Per-packet figures are the best of several timeit repeats.
Writes bench/results/codec.json.
"""

from __future__ import annotations

import argparse
import random
import sys
import time
import timeit
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.common import figure, write_results  # noqa: E402
from p3dx_rt.arcos import commands as C  # noqa: E402
from p3dx_rt.arcos import packets as P  # noqa: E402
from p3dx_rt.arcos.framing import Frame, StreamParser, checksum  # noqa: E402
from p3dx_rt.arcos.units import Odometry, sip_to_state, units_for_subclass  # noqa: E402
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig  # noqa: E402
from p3dx_rt.drivers.fake.packets_out import config_packet  # noqa: E402


def mobilesim_like_sip(i: int) -> P.Sip:
    return P.Sip(
        type=P.SIP_STOPPED,
        xpos=(i * 7) & 0x7FFF,
        ypos=-500,
        thpos=i % 4096,
        l_vel=190,
        r_vel=210,
        battery=130,
        flags=0x1F,
        sonar=tuple((k, 5000 - k) for k in range(16)),
        grip_state=0,
        anport=0,
        analog=0,
        digin=255,
        digout=255,
        battery_x10=130,
        charge_state=0,
        rotvel=32,
        fault_flags=0,
        latvel=0,
        temperature=-127,
        soc=0,
    )


class ByteStateParser:
    """Baseline: the usual per-byte state machine (ARIA-like; no restart inside a bad frame).

    It uses the same fast `checksum`, so the comparison measures the framing strategy only.
    """

    def __init__(self) -> None:
        self.state = 0
        self.count = 0
        self.pkt = bytearray()

    def feed(self, data: bytes) -> list[Frame]:
        out: list[Frame] = []
        for b in data:
            st = self.state
            if st == 0:
                if b == 0xFA:
                    self.state = 1
            elif st == 1:
                self.state = 2 if b == 0xFB else (1 if b == 0xFA else 0)
            elif st == 2:
                if 3 <= b <= 249:
                    self.count = b
                    self.pkt = bytearray()
                    self.state = 3
                else:
                    self.state = 0
            else:
                pkt = self.pkt
                pkt.append(b)
                if len(pkt) == self.count:
                    body = pkt[:-2]
                    if checksum(body) == (pkt[-2] << 8 | pkt[-1]):
                        out.append(Frame(body[0], bytes(body[1:])))
                    self.state = 0
        return out


def parse_rate(stream: bytes, chunk: int, repeats: int) -> tuple[float, int]:
    """Best seconds to parse ``stream`` in ``chunk``-byte pieces, and the frame count."""
    best = float("inf")
    frames = 0
    for _ in range(repeats):
        p = StreamParser()
        t0 = time.perf_counter()
        n = 0
        for i in range(0, len(stream), chunk):
            n += len(p.feed(stream[i : i + chunk]))
        best = min(best, time.perf_counter() - t0)
        frames = n
    return best, frames


def per_call_us(fn: Callable[[], object], number: int, repeats: int = 5) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeats)) / number * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller counts (results still written)")
    args = ap.parse_args(argv)
    n_sips = 5_000 if args.quick else 50_000
    number = 2_000 if args.quick else 20_000
    repeats = 2 if args.quick else 5

    packets = [P.encode_sip(mobilesim_like_sip(i)) for i in range(n_sips)]
    sip_len = len(packets[0])
    stream = b"".join(packets)
    mb = len(stream) / 1e6
    figs = []

    t_one, frames = parse_rate(stream, sip_len, repeats)
    assert frames == n_sips
    figs.append(figure("parser throughput, one SIP per feed", "parser", round(mb / t_one, 1), "MB/s", ">= 5"))
    figs.append(figure("parser rate, one SIP per feed", "parser", round(n_sips / t_one), "SIPs/s", ">= 10000"))
    t_4k, _ = parse_rate(stream, 4096, repeats)
    figs.append(figure("parser throughput, 4 KiB feeds", "parser", round(mb / t_4k, 1), "MB/s", ">= 5"))
    figs.append(figure("parser rate, 4 KiB feeds", "parser", round(n_sips / t_4k), "SIPs/s"))

    # Noisy line: junk between frames and one frame in ten corrupted.
    rnd = random.Random(5)
    noisy_parts = []
    for pkt in packets:
        noisy_parts.append(rnd.randbytes(rnd.randint(0, 8)))
        if rnd.random() < 0.1:
            b = bytearray(pkt)
            b[rnd.randrange(3, len(b))] ^= 0x10
            pkt = bytes(b)
        noisy_parts.append(pkt)
    noisy = b"".join(noisy_parts)
    t_noisy, noisy_frames = parse_rate(noisy, 512, repeats)
    figs.append(
        figure(
            "parser throughput, noisy stream (junk + 10 % corrupt)",
            "parser",
            round(len(noisy) / 1e6 / t_noisy, 1),
            "MB/s",
            ">= 2",
        )
    )
    figs.append(figure("frames recovered from the noisy stream", "parser", noisy_frames, "frames"))

    # Baseline: per-byte state machine on the same clean stream, 4 KiB feeds, same run.
    best = float("inf")
    for _ in range(repeats):
        base = ByteStateParser()
        t0 = time.perf_counter()
        n = 0
        for i in range(0, len(stream), 4096):
            n += len(base.feed(stream[i : i + 4096]))
        best = min(best, time.perf_counter() - t0)
        assert n == n_sips
    ref_rate = mb / best
    figs.append(figure("baseline per-byte state-machine parser, 4 KiB feeds", "parser", round(ref_rate, 2), "MB/s"))
    figs.append(
        figure(
            "speed-up of StreamParser over the per-byte baseline (4 KiB feeds)",
            "parser",
            round((mb / t_4k) / ref_rate, 1),
            "x",
            ">= 3",
        )
    )

    units = units_for_subclass("p3dx-sh")
    odo = Odometry(units)
    sip = mobilesim_like_sip(3)
    sip_frame = StreamParser().feed(P.encode_sip(sip))[0]
    decoded = P.decode_sip(sip_frame)
    cfg_frame = StreamParser().feed(config_packet(FakeRobot(FakeRobotConfig())))[0]
    cfg = P.decode_config(cfg_frame)  # the fake robot's own, every field set
    vel_frame = StreamParser(None).feed(C.vel(-300))[0]
    sync = P.SyncReply("FakeP3DX", "Pioneer", "p3dx-sh")
    sync_frame = StreamParser().feed(P.encode_sync_reply(sync))[0]
    body = P.encode_sip(sip)[3:-2]
    one_parser = StreamParser()
    sip_bytes = P.encode_sip(sip)

    def full_path() -> object:
        (fr,) = one_parser.feed(sip_bytes)
        return sip_to_state(P.decode_sip(fr), units, odo, 0.0, 0)

    cases: list[tuple[str, Callable[[], object], str | None]] = [
        ("SIP bytes -> RobotState (parse + decode + state)", full_path, "<= 50"),
        ("decode_sip (16 sonar + tail)", lambda: P.decode_sip(sip_frame), "<= 30"),
        ("encode_sip (16 sonar + tail)", lambda: P.encode_sip(sip), "<= 50"),
        ("sip_to_state", lambda: sip_to_state(decoded, units, odo, 0.0, 0), "<= 30"),
        ("checksum of an 84-byte body", lambda: checksum(body), None),
        ("encode_command VEL -300", lambda: C.vel(-300), "<= 10"),
        ("vel2 encode", lambda: C.vel2(-100, 100), None),
        ("decode_command", lambda: C.decode_command(vel_frame), "<= 10"),
        ("encode_config", lambda: P.encode_config(cfg), None),
        ("decode_config", lambda: P.decode_config(cfg_frame), None),
        ("encode_sync_reply", lambda: P.encode_sync_reply(sync), None),
        ("decode_sync_reply", lambda: P.decode_sync_reply(sync_frame), None),
    ]
    for name, fn, goal in cases:
        n = number // 10 if "config" in name else number
        figs.append(figure(name, "per packet", round(per_call_us(fn, n, repeats), 2), "us", goal))

    width = max(len(f["name"]) for f in figs)
    print(f"{'figure':<{width}}  {'value':>12}  unit    goal      pass")
    for f in figs:
        print(f"{f['name']:<{width}}  {f['value']:>12}  {f['unit']:<6}  {f['goal'] or '':<8}  {f['pass']}")
    path = write_results("codec", figs, {"sip_bytes": sip_len, "n_sips": n_sips, "quick": args.quick})
    print(f"wrote {path}")
    return 0 if all(f["pass"] is not False for f in figs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
