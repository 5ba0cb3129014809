"""CI-sized fault rows for the SIP stream: corruption (packets and bytes), jitter and loss. A corrupt
SIP must never be accepted (so never steers a command), the loop keeps ticking, and FAULTs happen
exactly when the configured stale-state timeout says."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.bench_faults import row_corruption, row_sip_timing  # noqa: E402
from test_fault_link import assert_row  # noqa: E402


@pytest.mark.slow
@pytest.mark.parametrize(("per", "rate"), [("packet", 0.10), ("byte", 0.01)])
async def test_corrupt_sips_are_counted_and_never_accepted(per: str, rate: float) -> None:
    row = await row_corruption(rate, per=per, seconds=3.0, seed=21)
    assert_row(row)
    assert row.extra["forged_sips_accepted"] == 0
    assert row.extra["corrupted_bytes"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["jitter", "loss"])
async def test_late_and_lost_sips_follow_the_configured_timeouts(kind: str) -> None:
    row = await row_sip_timing(kind, seconds=4.0, seed=22)
    assert_row(row)
