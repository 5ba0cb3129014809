"""CI-sized hostile input: generated malformed command payloads through the schema layer and the
real Zenoh bridge of an armed service (0 crashes, 0 state changes, every query answered with an
error, nothing on the wire), and mutations of a captured ARCOS stream through the parser."""

from __future__ import annotations

from collections import Counter

import pytest
from support.hostile import (
    KINDS,
    capture_stream,
    captured_corpus,
    fuzz_captured,
    generate,
    model_for,
    schema_phase,
    valid_payload,
    zenoh_phase,
)

from p3dx_rt import schemas as SCH


def test_generator_covers_every_kind_and_bases_are_valid() -> None:
    import random

    payloads = generate(len(KINDS) * 8 * 2, seed=3)
    kinds = Counter(k for _, k, _ in payloads)
    assert set(kinds) >= set(KINDS) - {"nan_inf", "huge", "out_of_limit"}
    assert kinds["nan_inf"] + kinds["huge"] + kinds["out_of_limit"] > 0
    rnd = random.Random(1)
    for command in ("trajectory", "start", "teleop", "heartbeat", "arm", "stop"):
        import json

        SCH.parse_payload(model_for(command), json.dumps(valid_payload(command, rnd)).encode())


def test_schema_layer_never_crashes_on_hostile_payloads() -> None:
    res = schema_phase(generate(3000, seed=4))
    assert res["crashes"] == 0, res["crash_samples"]


def test_schema_layer_rejects_every_hostile_payload() -> None:
    """Wrong JSON types inside a trajectory (e.g. "radius": "1.0" or true) must be refused like
    everywhere else; `schemas.parse_payload` validates nested trajectory models in lax mode."""
    res = schema_phase(generate(3000, seed=5))
    assert res["accepted"] == 0, res["accepted_samples"]


@pytest.mark.slow
async def test_hostile_payloads_over_the_real_bridge_change_nothing() -> None:
    res = await zenoh_phase(generate(300, seed=6))
    assert res["crashes"] == 0 and res["service_alive"]
    assert res["unanswered"] == 0
    assert res["motion_on_wire"] == 0
    assert res["state_changes"] == 0, res["state_change_samples"]
    assert res["ok_replies"] == 0 and res["error_replies"] == res["queries"], res["ok_samples"]


async def test_parser_survives_mutations_of_a_captured_stream() -> None:
    stream = await capture_stream(seconds=1.5)
    assert len(stream) > 500
    res = fuzz_captured(captured_corpus(stream, n=100), 4000)
    assert res["exceptions"] == 0, res["exception_samples"]
    assert res["mismatches"] == 0
