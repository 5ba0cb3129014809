"""Process helpers shared by the benches: CPU and RSS from /proc, SCHED_FIFO, the fake robot as a
process, stopping what a bench started.

The /proc readers are the one definition of "CPU seconds" and "RSS" for every bench, so that their
figures compare.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

__all__ = ["proc_cpu_s", "thread_cpu_s", "proc_rss_mb", "set_fifo", "set_fifo_possible", "start_robot", "stop"]


def _stat_fields(text: str) -> list[str]:
    """The fields of a /proc/<pid>/stat line after the command name (which may hold spaces)."""
    return text.rsplit(")", 1)[1].split()


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds a process has used so far."""
    fields = _stat_fields(Path(f"/proc/{pid}/stat").read_text())
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds per thread name (the loop is the process's main thread; Zenoh's threads are named)."""
    out: dict[str, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            text = (task / "stat").read_text()
        except OSError:
            continue
        name = text.split("(", 1)[1].rsplit(")", 1)[0]
        name = "main (loop)" if task.name == str(pid) else name.rstrip("0123456789-_")
        f = _stat_fields(text)
        out[name] = out.get(name, 0.0) + (int(f[11]) + int(f[12])) / tick
    return out


def proc_rss_mb(pid: int) -> float:
    """Resident set size in MiB (VmRSS); NaN if the kernel does not report it."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return math.nan


def set_fifo(priority: int = 20) -> bool:
    """SCHED_FIFO for this process (what the unit's optional CPUSchedulingPolicy=fifo gives)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (OSError, AttributeError):
        return False


def set_fifo_possible() -> bool:
    """Whether this machine lets us use SCHED_FIFO (tried in a throw-away child)."""
    r = subprocess.run(
        [sys.executable, "-c", "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"],
        capture_output=True,
    )
    return r.returncode == 0


def start_robot(link: str = "pty", seed: int = 1) -> tuple[subprocess.Popen[bytes], str]:
    """`p3dx-rt fake-robot` as its own process on a pty or on TCP; (process, where to reach it):
    the pty path, or ``tcp:127.0.0.1:<port>``."""
    args = [sys.executable, "-m", "p3dx_rt.services.cli", "fake-robot", "--seed", str(seed)]
    args += ["--pty"] if link == "pty" else ["--listen", "tcp://127.0.0.1:0"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    assert proc.stdout is not None
    line = proc.stdout.readline().decode().strip()
    if link == "pty" and line.startswith("/dev/"):
        return proc, line
    if link != "pty" and "://" in line:
        return proc, "tcp:" + line.split("://", 1)[1]
    stop(proc)
    raise RuntimeError(f"fake robot did not print where it is ({link}): {line!r}")


def stop(*procs: subprocess.Popen[bytes] | subprocess.Popen[str], timeout: float = 5.0) -> None:
    """SIGTERM every one still running, then wait up to `timeout` s each; SIGKILL one that stays."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
