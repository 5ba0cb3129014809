"""`make demo` end to end (shortened): separate processes on loopback, no TTY, no input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_demo_runs_without_a_tty_and_prints_its_outputs_last(tmp_path: Path) -> None:
    out = tmp_path / "demo-output"
    proc = subprocess.run(
        [sys.executable, "-m", "p3dx_rt.services.cli", "demo", "--duration", "6", "--out", str(out)],
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=150,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    last = proc.stdout.strip().splitlines()[-2:]
    assert [Path(p) for p in last] == [out / "demo.png", out / "summary.md"]
    assert all(Path(p).stat().st_size > 0 for p in last)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["running_samples"] >= 15  # 6 s at T = 0.3 s: about 20
    assert summary["rms_position_error_m_last_half"] < 0.05
    assert isinstance(summary["deadline_misses"], int)  # counted (its value is a timing figure: bench/)
    assert "RUNNING" in proc.stdout  # plain progress lines from the client
