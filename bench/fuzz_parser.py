"""Fuzz the ARCOS stream parser and packet decoders.

    .venv/bin/python bench/fuzz_parser.py [--n 1000000] [--seed 1] [--quick]

Inputs are random bytes and mutations (bit flips, truncation, duplication, insertion, deletion,
header injection, splicing) of real encoded streams: SIPs of every shape, the shared vectors,
commands, CONFIG/SYNC2/ENCODER/IO packets. Each input goes through `StreamParser` in random
chunks (sometimes with timestamps that trigger the inter-byte timeout) and every frame it yields
through the matching decoder; the raw input bytes are also offered to every decoder directly.
Checked: the parser never raises; decoders raise nothing but `PacketError`; and, without
timestamps, the parser's frames equal those of a deliberately simple byte-by-byte reference
parser written independently (`tests/support/arcos_fuzz.py`, differential oracle). Writes bench/results/fuzz.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
for _p in (ROOT, ROOT / "tests"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from support.arcos_fuzz import run_fuzz  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="number of inputs (default 10^6)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="20 000 inputs, results not written")
    args = ap.parse_args(argv)
    n = 20_000 if args.quick else args.n
    res = run_fuzz(n, args.seed, progress=True)
    rate = res["inputs"] / res["seconds"]
    print(f"inputs            {res['inputs']}")
    print(f"bytes             {res['bytes']}")
    print(f"frames recovered  {res['frames']}")
    print(f"decoder calls     {res['decoder_calls']} ({res['packet_errors']} PacketError)")
    print(f"exceptions        {res['exceptions']}")
    print(f"oracle mismatches {res['mismatches']}")
    print(f"time              {res['seconds']:.1f} s ({rate:.0f} inputs/s)")
    for sample in res["exception_samples"] + res["mismatch_samples"]:
        print(sample)
    if not args.quick:
        from bench.common import figure, write_results

        figs = [
            figure("fuzz inputs", "fuzz", res["inputs"], "inputs", ">= 1000000"),
            figure("unexpected exceptions (parser + decoders)", "fuzz", res["exceptions"], "count", "== 0"),
            figure("frames differing from the reference parser", "fuzz", res["mismatches"], "count", "== 0"),
            figure("frames recovered", "fuzz", res["frames"], "frames"),
            figure("bytes fuzzed", "fuzz", res["bytes"], "bytes"),
            figure("decoder calls on raw bytes", "fuzz", res["decoder_calls"], "calls"),
            figure("fuzz rate (one core)", "fuzz", round(rate), "inputs/s"),
            figure("fuzz wall time", "fuzz", round(res["seconds"], 1), "s", "<= 300"),
        ]
        extra = {k: res[k] for k in ("kinds", "corpus_size", "seed", "timed_inputs", "packet_errors")}
        path = write_results("fuzz", figs, extra)
        print(f"wrote {path}")
    return 0 if res["exceptions"] == 0 and res["mismatches"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
