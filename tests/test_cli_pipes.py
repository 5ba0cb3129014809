"""A reader that goes away (`p3dx-rt schema | head -1`) ends a command quietly: no traceback.

Each case runs the real console entry in a child process whose stdout is a real pipe; the test
closes the read end before the child writes, so every write the child makes meets EPIPE.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from p3dx_rt.services.cli import EXIT_BROKEN_PIPE

CASES = [
    ["schema"],
    ["schema", "--list"],
    ["ros2", "topics", "--tokens"],
    ["ros2", "topics", "--json"],
    ["config", "example"],
    ["--help"],
    ["view", "--help"],
]


def _run_into_closed_pipe(args: list[str]) -> subprocess.CompletedProcess[bytes]:
    read_end, write_end = os.pipe()
    os.close(read_end)  # nobody will ever read: the first write fails with EPIPE
    try:
        return subprocess.run(
            [sys.executable, "-m", "p3dx_rt.services.cli", *args],
            stdout=write_end,
            stderr=subprocess.PIPE,
            timeout=60,
        )
    finally:
        os.close(write_end)


@pytest.mark.parametrize("args", CASES, ids=" ".join)
def test_closed_pipe_ends_without_a_traceback(args: list[str]) -> None:
    done = _run_into_closed_pipe(args)
    err = done.stderr.decode(errors="replace")
    assert "Traceback" not in err, err
    assert "BrokenPipeError" not in err, err
    # argparse's help printer swallows the write error itself and exits 0
    expected = {0, EXIT_BROKEN_PIPE} if "--help" in args else {EXIT_BROKEN_PIPE}
    assert done.returncode in expected, (done.returncode, err)


def test_head_closing_early_in_a_shell_pipeline() -> None:
    """The issue's own case: the schema output (~60 KiB) is more than `head -c 1` takes, so the
    writer meets the closed pipe in the middle of its output."""
    writer = subprocess.Popen(
        [sys.executable, "-m", "p3dx_rt.services.cli", "schema"], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    assert writer.stdout is not None and writer.stderr is not None
    head = subprocess.run(["head", "-c", "1"], stdin=writer.stdout, capture_output=True, timeout=60)
    writer.stdout.close()
    err = writer.stderr.read().decode(errors="replace")
    writer.stderr.close()
    rc = writer.wait(60)
    assert head.stdout == b"{"
    assert "Traceback" not in err, err
    assert rc in (0, EXIT_BROKEN_PIPE), (rc, err)


def test_a_reader_that_stays_gets_everything_and_status_0() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "p3dx_rt.services.cli", "schema", "--list"], capture_output=True, timeout=60
    )
    assert done.returncode == 0 and b"telemetry" in done.stdout


def test_every_subcommand_help_ends_its_first_sentence() -> None:
    """`--help` shows the module docstring's first paragraph whole, never a line cut mid-sentence."""
    from p3dx_rt.services.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, p in sub.choices.items():
        assert p.description and p.description.rstrip("`)").endswith("."), (name, p.description)
