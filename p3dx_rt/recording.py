"""Pure pieces of recording and replay: the black-box config, its rolling buffer, replay pacing.

Why here (the pure core) and not in services/: `ServiceConfig` carries the black-box settings, and
the core may not import services. The buffer and the pacer take time as arguments, so their logic
is tested with an injected clock; the threads, files and Zenoh live in `services/data/blackbox.py`,
`services/data/record_mcap.py` and `services/data/replay.py`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["BlackboxConfig", "Sample", "RollingBuffer", "Pacer", "parse_rate", "TRIGGER_EVENTS", "TRIGGER_STATES"]

#: Event kinds (service `event` listener) that make the black box write a file.
TRIGGER_EVENTS = frozenset({"fault", "estop", "deadline_escalation"})
#: Entering one of these states does too (a fault raised without an event of its own).
TRIGGER_STATES = frozenset({"FAULT", "ESTOP"})


class BlackboxConfig(BaseModel):
    """`[blackbox]` of the service config: a rolling recording written out on an incident."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(False, description="keep a rolling recording and write it out on fault / e-stop / escalation")
    directory: Path = Field(Path("/var/lib/p3dx-rt/blackbox"), description="where incident files go")
    keep_s: float = Field(300.0, gt=0, le=3600, description="seconds of history kept in memory")
    post_s: float = Field(5.0, ge=0, le=60, description="seconds after the incident included before writing")
    max_buffer_bytes: int = Field(
        32 * 1024 * 1024,
        ge=64 * 1024,
        le=1024**3,
        description="memory bound of the rolling buffer (oldest samples go first)",
    )
    min_interval_s: float = Field(
        30.0, ge=0, le=3600, description="at most one incident file per this many seconds (triggers coalesce)"
    )
    max_files: int = Field(20, ge=1, le=10_000, description="incident files kept (oldest deleted)")
    max_dir_bytes: int = Field(512 * 1024 * 1024, ge=1024 * 1024, description="disk bound of the directory")
    queue_max: int = Field(
        4096, ge=16, le=1_000_000, description="samples waiting for the writer thread; more are dropped"
    )
    compression: Literal["zstd", "lz4", "none"] = "zstd"


@dataclass(frozen=True, slots=True)
class Sample:
    """One recorded message: receive time and payload stamp in ns, the topic, the encoded bytes."""

    log_ns: int
    publish_ns: int
    topic: str
    data: bytes


class RollingBuffer:
    """Samples of the last `keep_s` seconds, at most `max_bytes` of payload; oldest go first."""

    def __init__(self, keep_s: float, max_bytes: int) -> None:
        self.keep_ns = int(keep_s * 1e9)
        self.max_bytes = max_bytes
        self._q: deque[Sample] = deque()
        self.bytes = 0
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._q)

    def add(self, s: Sample) -> None:
        self._q.append(s)
        self.bytes += len(s.data)
        self._prune(s.log_ns)

    def _prune(self, now_ns: int) -> None:
        q = self._q
        while q and (self.bytes > self.max_bytes or q[0].log_ns < now_ns - self.keep_ns):
            old = q.popleft()
            self.bytes -= len(old.data)
            self.evicted += 1

    def snapshot(self, since_ns: int | None = None) -> list[Sample]:
        """A copy, oldest first (what an incident file gets)."""
        if since_ns is None:
            return list(self._q)
        return [s for s in self._q if s.log_ns >= since_ns]


def parse_rate(text: str) -> float:
    """`1`, `2.5`, `4x` -> that factor; `max` -> inf (as fast as possible). ValueError otherwise."""
    t = text.strip().lower()
    if t in ("max", "inf", "fast"):
        return math.inf
    t = t.removesuffix("x")
    try:
        r = float(t)
    except ValueError:
        raise ValueError(f"rate {text!r}: a positive number (1, 2, 0.5, 4x) or 'max'") from None
    if not math.isfinite(r) or r <= 0 or r > 1000:
        raise ValueError(f"rate {text!r}: must be > 0 and <= 1000, or 'max'")
    return r


class Pacer:
    """Releases recorded samples at their recorded spacing divided by `rate`.

    Anchored once at the first sample (not sample to sample), so sleep overshoot does not add up
    over a long file; a sample that is already late goes out at once. `clock` and `sleep` are
    injected: the tests drive a fake clock, replay passes `time.monotonic` / `time.sleep`.
    """

    def __init__(
        self, rate: float, clock: Callable[[], float], sleep: Callable[[float], object], max_gap_s: float | None = None
    ) -> None:
        if not rate > 0:
            raise ValueError("rate must be > 0")
        self.rate, self.clock, self.sleep = rate, clock, sleep
        self.max_gap_s = max_gap_s
        self._t0_wall: float | None = None
        self._t0_rec = 0
        self._skipped_ns = 0
        self._last_ns: int | None = None

    def due(self, log_ns: int) -> float:
        """Wall-clock time at which a sample recorded at `log_ns` is due."""
        if self._t0_wall is None:
            self._t0_wall, self._t0_rec = self.clock(), log_ns
        if self._last_ns is not None and self.max_gap_s is not None:
            gap = log_ns - self._last_ns
            if gap > self.max_gap_s * 1e9:  # a pause between runs: do not wait it out
                self._skipped_ns += gap - int(self.max_gap_s * 1e9)
        self._last_ns = log_ns if self._last_ns is None else max(self._last_ns, log_ns)
        if math.isinf(self.rate):
            return self._t0_wall
        return self._t0_wall + (log_ns - self._t0_rec - self._skipped_ns) / 1e9 / self.rate

    def wait(self, log_ns: int) -> float:
        """Sleep until the sample is due; returns how late it went out (s, >= 0)."""
        due = self.due(log_ns)
        now = self.clock()
        if due > now:
            self.sleep(due - now)
            now = self.clock()
        return max(0.0, now - due)
