"""CI-sized fault rows for the SIP stream: corruption (packets and bytes), jitter and loss. A corrupt
SIP must never be accepted (so never steers a command), the loop keeps ticking, and FAULTs happen
exactly when the configured stale-state timeout says."""

from __future__ import annotations

import pytest
from support.fault_rows import row_corruption, row_sip_timing
from support.faults import assert_row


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


@pytest.mark.slow
@pytest.mark.parametrize("d", [4, 1], ids=["1.4m-jump", "0.36m-jump"])
async def test_checksum_valid_corruption_does_not_steer_the_robot(d: int) -> None:
    """Two compensating byte errors pass the 16-bit ARCOS checksum (measured ~1e-3 of 2-byte
    errors); the resulting pose jump must not steer the command. The driver's plausibility check
    refuses the 1.4 m jump (without it the command moved by 0.6-0.7); the 0.36 m jump is inside
    its bound (1.5 x top speed x SIP gap + 5 cm = 0.38 m) and still steers it: fails today."""
    from support.fault_rows import row_forged_sip

    row = await row_forged_sip(1, seed=23, d=d)
    assert_row(row)


def test_forged_sip_passes_the_checksum_with_a_1m_jump() -> None:
    from support.fault_rows import forge_sip

    from p3dx_rt.arcos.framing import StreamParser
    from p3dx_rt.arcos.packets import SIP_STOPPED, Sip, decode_sip, encode_sip

    sip = Sip(
        type=SIP_STOPPED,
        xpos=100,
        ypos=200,
        thpos=0,
        l_vel=0,
        r_vel=0,
        battery=130,
        stall_bumpers=0,
        control=0,
        flags=1,
        compass=0,
        sonar=(),
    )
    forged = forge_sip(encode_sip(sip), d=4)
    assert forged is not None and forged != encode_sip(sip)
    frames = StreamParser().feed(forged)
    assert len(frames) == 1
    got = decode_sip(frames[0])
    assert (got.xpos, got.ypos) == (100 + 1024, 200 - 1024)
    assert forge_sip(b"\xfa\xfb\x03\x00\x00\x00") is None
