"""Hostile input: malformed Zenoh command payloads and mutated captured ARCOS streams.

    .venv/bin/python -m bench.bench_hostile [--quick] [--payloads N] [--fuzz N]

1. Generates N (default 10^4) hostile command payloads - wrong types, NaN/inf, huge numbers, deep
   nesting, oversize, wrong schema version, unknown trajectory types, out-of-limit values, unknown
   and missing fields, bad owner ids, non-JSON - each a mutation of a valid payload for one of the
   command endpoints. They go (a) through the schema layer (`p3dx_rt.schemas.parse_payload`) and
   (b) as real Zenoh queries (and some puts) to the real bridge (`services/zenoh/bridge.py`) of a
   real `RobotService` that is armed (READY) with a fake robot, from a client that holds a live
   owner token - so validation is the only thing between a payload and motion. Counted: crashes,
   state changes, replies that are not errors, unanswered queries, motion commands on the wire.
2. Fuzzes the ARCOS parser and decoders with >= 10^6 (default) mutations of a SIP stream
   *captured* from the fake robot while the service drove it, reusing the mutators and the
   byte-by-byte reference parser of `tests/support/arcos_fuzz.py`.

Writes bench/results/hostile.json. The cases are the test suite's (`tests/support/hostile.py`);
this runs them large.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
for _p in (ROOT, ROOT / "tests"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from support.hostile import (  # noqa: E402
    COMMANDS,
    capture_stream,
    captured_corpus,
    checksum_escapes,
    fuzz_captured,
    generate,
    schema_phase,
    zenoh_phase,
)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2000 payloads (500 over Zenoh), 2*10^4 fuzz inputs")
    ap.add_argument("--payloads", type=int, default=None, help="hostile payloads (default 10^4)")
    ap.add_argument("--fuzz", type=int, default=None, help="captured-stream fuzz inputs (default 10^6)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument(
        "--write", action="store_true", help="with --quick: write the results anyway (they replace the full run's)"
    )
    args = ap.parse_args(argv)
    n_pay = args.payloads or (2000 if args.quick else 10_000)
    n_fuzz = args.fuzz or (20_000 if args.quick else 1_000_000)
    import logging

    logging.basicConfig(level=logging.ERROR)
    payloads = generate(n_pay, args.seed)
    print(
        f"hostile payloads: {len(payloads)} over {len(COMMANDS)} commands, "
        f"kinds {dict(Counter(k for _, k, _ in payloads))}"
    )
    many = generate(10 * n_pay, args.seed + 100)  # the schema layer is cheap: ten times as many
    sch = schema_phase(many)
    sch_strict = schema_phase(many, strict=True)
    print(
        f"schema layer: {sch['crashes']} crashes, {sch['accepted']} accepted {sch['accepted_by_kind']} "
        f"({sch['seconds']:.1f} s)"
    )
    for s in sch["accepted_samples"][:5]:
        print(f"   accepted: {s}")
    print(f"schema layer with strict nested validation: {sch_strict['accepted']} accepted")
    zen = asyncio.run(zenoh_phase(payloads))
    print(
        f"zenoh bridge: sent {zen['sent']} ({zen['queries']} queries, {zen['puts']} puts) in {zen['seconds']:.1f} s; "
        f"error replies {zen['error_replies']}, ok replies {zen['ok_replies']}, unanswered {zen['unanswered']}, "
        f"state changes {zen['state_changes']}, motion on wire {zen['motion_on_wire']}, crashes {zen['crashes']}"
    )
    for s in zen["state_change_samples"] + zen["ok_samples"]:
        print(f"   {s}")
    stream = asyncio.run(capture_stream())
    corpus = captured_corpus(stream)
    fz = fuzz_captured(corpus, n_fuzz)
    print(
        f"captured-stream fuzz: {fz['inputs']} inputs from {len(stream)} captured bytes, {fz['exceptions']} "
        f"exceptions, {fz['mismatches']} mismatches vs the reference parser ({fz['seconds']:.0f} s)"
    )
    for s in fz["exception_samples"]:
        print(s)
    esc = checksum_escapes(stream, 10_000 if args.quick else 250_000)
    print(
        "SIPs with k random byte errors that still pass the checksum: "
        + ", ".join(f"k={k[1:]}: {v['escapes']}/{v['trials']}" for k, v in esc.items() if k.startswith("k"))
    )
    ok = (
        sch["crashes"] == 0
        and zen["crashes"] == 0
        and zen["state_changes"] == 0
        and zen["ok_replies"] == 0
        and zen["unanswered"] == 0
        and zen["motion_on_wire"] == 0
        and fz["exceptions"] == 0
        and fz["mismatches"] == 0
    )
    if not args.no_write and (args.write or not args.quick):
        from bench.common import figure, write_results

        g = "hostile input"
        figs = [
            figure("hostile payloads generated (Zenoh phase)", g, len(payloads), "payloads", ">= 10000"),
            figure("hostile payloads through the schema layer", g, len(many), "payloads", ">= 10000"),
            figure("schema layer: crashes", g, sch["crashes"], "count", "== 0"),
            figure("schema layer: hostile payloads accepted", g, sch["accepted"], "count", "== 0"),
            figure("schema layer (strict nested validation): accepted", g, sch_strict["accepted"], "count", "== 0"),
            figure("zenoh: payloads sent to the real bridge", g, zen["sent"], "payloads", ">= 10000"),
            figure("zenoh: crashes", g, zen["crashes"], "count", "== 0"),
            figure("zenoh: state changes", g, zen["state_changes"], "count", "== 0"),
            figure("zenoh: queries answered with an error", g, zen["error_replies"], "replies", f">= {zen['queries']}"),
            figure("zenoh: queries answered ok", g, zen["ok_replies"], "replies", "== 0"),
            figure("zenoh: queries unanswered", g, zen["unanswered"], "count", "== 0"),
            figure("zenoh: motion commands on the wire", g, zen["motion_on_wire"], "count", "== 0"),
            figure("zenoh: hostile payload rate", g, round(zen["sent"] / zen["seconds"]), "payloads/s"),
            figure("captured-stream parser fuzz inputs", g, fz["inputs"], "inputs", ">= 1000000"),
            figure("captured-stream parser fuzz: exceptions", g, fz["exceptions"], "count", "== 0"),
            figure("captured-stream parser fuzz: reference mismatches", g, fz["mismatches"], "count", "== 0"),
        ] + [
            figure(f"corrupted SIPs ({k[1:]} byte errors) passing the checksum", g, round(v["rate"] * 1e6), "per 10^6")
            for k, v in esc.items()
            if k.startswith("k")
        ]
        extra = {
            "schema": sch,
            "schema_strict": {k: sch_strict[k] for k in ("accepted", "accepted_by_kind")},
            "zenoh": zen,
            "fuzz_captured": {k: v for k, v in fz.items() if k != "exception_samples"},
            "captured_bytes": len(stream),
            "checksum_escapes": esc,
            "quick": args.quick,
        }
        path = write_results("hostile", figs, extra)
        print(f"wrote {path}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
