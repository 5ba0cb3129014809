"""CI-sized process rows: the real `p3dx-rt run` code path as a subprocess over a pty while the robot
tracks. SIGKILL -> the fake robot's ARCOS watchdog halts it at 2 s; SIGTERM -> VEL 0, RVEL 0,
ENABLE 0, CLOSE on the wire and exit 0 within 1 s."""

from __future__ import annotations

import pytest
from support.fault_procs import row_service_sigkill, row_service_sigterm
from support.faults import assert_row


@pytest.mark.slow
async def test_service_sigkill_arcos_watchdog_halts_the_robot() -> None:
    row = await row_service_sigkill(1, seed=41)
    assert row.runs == 1 and row.crashes == 0 and all(row.checks.values()), (row.checks, row.notes)
    # the fake's watchdog is 2 s after the last byte (exact in test_safety_timers.py); never early,
    # late only by a loaded machine's scheduling (bench: <= 2.15)
    assert 1.9 <= row.detect[0] <= 3.5, row.detect


@pytest.mark.slow
async def test_service_sigterm_while_tracking_stops_and_exits() -> None:
    assert_row(await row_service_sigterm(1, seed=42))
