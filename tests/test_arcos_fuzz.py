"""CI-sized run of the parser/decoder fuzzer (bench/fuzz_parser.py runs 10^6 inputs)."""

from __future__ import annotations

from support.arcos_fuzz import build_corpus, reference_checksum, reference_parse, run_fuzz

from p3dx_rt.arcos.framing import StreamParser, checksum


def test_fuzz_20k_inputs_no_exceptions_no_oracle_mismatch() -> None:
    res = run_fuzz(20_000, seed=7)
    assert res["inputs"] == 20_000
    assert res["exceptions"] == 0, res["exception_samples"]
    assert res["mismatches"] == 0, res["mismatch_samples"]
    # The corpus is real traffic, so mutated inputs still yield plenty of frames to decode.
    assert res["frames"] > 10_000 and res["packet_errors"] > 0
    assert len(res["kinds"]) >= 8


def test_oracle_agrees_on_the_clean_corpus() -> None:
    for data in build_corpus(3):
        p = StreamParser(None)
        got = [(f.type, f.data) for f in p.feed(data) + p.flush()]
        assert got == reference_parse(data) and got
        assert all(reference_checksum(b) == checksum(b) for b in (data[:7], data[:8], data))
