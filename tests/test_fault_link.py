"""CI-sized fault rows for the link: cut (TCP close and silent pty), SIP blackout. The scenarios of
`tests/support/fault_rows.py` (which `bench/bench_faults.py` runs many times) with few repetitions;
any unintended motion, crash, late detection or missing reconnect fails the test."""

from __future__ import annotations

import pytest
from support.fault_rows import row_link_cut, row_sip_blackout
from support.faults import assert_row


@pytest.mark.slow
async def test_link_cut_tcp_close_detects_reconnects_and_stays_stopped() -> None:
    row = await row_link_cut(2, mode="close", seed=11)
    assert_row(row)
    # EOF is seen at once; the bound is for a loaded machine (the figure itself is bench/)
    assert row.detect_s is not None and row.detect_s <= 2.0
    assert row.extra["connects"] == 3  # the first connect plus one per cut


@pytest.mark.slow
async def test_link_cut_silent_serial_detects_by_stale_state() -> None:
    row = await row_link_cut(2, mode="silent", seed=12)
    assert_row(row)
    # a silent cut can only be seen by the missing SIPs (stale_state_s = 0.35 s, exact in
    # test_safety_timers.py): never early; late only by a loaded machine's scheduling
    assert row.detect and all(0.2 <= d <= 1.5 for d in row.detect), row.detect


@pytest.mark.slow
async def test_sip_blackout_faults_within_the_stale_timeout() -> None:
    assert_row(await row_sip_blackout(1, seed=13))


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["close", "silent"])
async def test_link_cut_through_the_drivers_proxy_url(mode: str) -> None:
    """The same row through `drivers/proxy.py` (`proxy+tcp://...?ctl=`), the URL-level proxy."""
    row = await row_link_cut(1, mode=mode, seed=14, front="proxy")
    assert_row(row)
    assert row.extra["bytes_lost_in_cuts"] > 0 or mode == "close"
