"""CI-sized dead-man rows: the real `p3dx-rt client circle` subprocess owns the motion through the
real Zenoh bridge (private loopback port, scouting off); SIGKILL -> VEL 0 on the wire within 0.5 s,
SIGSTOP -> within the heartbeat lease + 0.1 s; the stop is latched."""

from __future__ import annotations

import pytest
from support.fault_procs import row_client_death
from support.faults import assert_row


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGKILL", "SIGSTOP"])
async def test_commanding_client_death_stops_the_robot(sig: str) -> None:
    row = await row_client_death(sig, 1, seed=51)
    assert_row(row)
