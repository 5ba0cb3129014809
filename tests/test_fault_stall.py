"""CI-sized controller-stall row: a 1 s hang of the controller thread -> misses counted, zero
velocity on the wire within a tick, FAULT, and WATCHDOG=1 withheld on a real NOTIFY_SOCKET."""

from __future__ import annotations

import pytest
from support.fault_rows import row_controller_stall
from support.faults import assert_row


@pytest.mark.slow
async def test_controller_stall_safe_stop_and_watchdog_starves() -> None:
    row = await row_controller_stall(1, seed=31)
    assert_row(row)
    assert min(row.extra["watchdog_gap_s"]) >= 0.28
