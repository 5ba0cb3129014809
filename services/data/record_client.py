"""`p3dx-rt client record` and `p3dx-rt client plot`: record a robot's keys to MCAP or JSONL,
recover a truncated MCAP, plot a recording (runs separated by a pause are drawn apart).

`cmd_client` keeps the parser and the Zenoh session and delegates here.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from itertools import pairwise
from pathlib import Path
from typing import TYPE_CHECKING, Any

from p3dx_rt.services.data.record_mcap import KEYS, ChannelSpec

if TYPE_CHECKING:
    from collections.abc import Callable

    import zenoh

    from p3dx_rt.services.data.record_mcap import Recorder
    from p3dx_rt.services.remote.client import RemoteRobot
    from p3dx_rt.services.runtime.api import JSON


OK, REFUSED, USAGE, NO_ANSWER = 0, 1, 2, 3


def add_record_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="output .mcap or .jsonl (format from the suffix); with --recover: the broken .mcap")
    p.add_argument("--duration", type=float, default=None, metavar="S")
    p.add_argument(
        "--topics",
        default=",".join(KEYS),
        metavar="LIST",
        help=f"comma-separated keys to record (default {','.join(KEYS)})",
    )
    p.add_argument(
        "--status-every",
        type=float,
        default=5.0,
        metavar="S",
        help="query `status` every S seconds into the status channel (0: once at start)",
    )
    p.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd", help="MCAP chunk compression")
    p.add_argument(
        "--flush",
        type=float,
        default=1.0,
        metavar="S",
        help="close an MCAP chunk at least every S s (what a killed recorder can lose)",
    )
    p.add_argument("--ros2", action="store_true", help="also record the ROS 2 CDR channels of the ROS 2 output")
    p.add_argument(
        "--recover",
        action="store_true",
        help="FILE is a truncated .mcap (killed recorder): write an indexed copy (see --out)",
    )
    p.add_argument("--out", default=None, help="--recover: output path (default FILE.recovered.mcap)")


def add_plot_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="a .mcap or .jsonl recording")
    p.add_argument("--out", default=None, help="PNG path (default: next to the recording)")
    p.add_argument(
        "--gap",
        type=float,
        default=None,
        metavar="S",
        help="a pause longer than S s between samples starts a new run (default: 5 x the median period, >= 1 s)",
    )


def _check(args: argparse.Namespace) -> str | None:
    keys = [k.strip() for k in args.topics.split(",") if k.strip()]
    if not keys or any(k not in KEYS for k in keys):
        return f"--topics {args.topics!r}: choose from {','.join(KEYS)}"
    if args.flush <= 0 or (args.duration is not None and args.duration <= 0) or args.status_every < 0:
        return "--flush and --duration must be > 0, --status-every >= 0"
    if Path(args.file).suffix.lower() not in (".mcap", ".jsonl", ".json", ".ndjson"):
        return f"{args.file}: unknown format; use .mcap or .jsonl"
    return None


def precheck(args: argparse.Namespace) -> int | None:
    """Before a Zenoh session is opened: run --recover, or refuse bad options (exit 2)."""
    if args.recover:
        return recover_cmd(args)
    problem = _check(args)
    if problem:
        print(f"record: {problem}", file=sys.stderr)
        return USAGE
    return None


def recover_cmd(args: argparse.Namespace) -> int:
    from p3dx_rt.services.data.record_mcap import recover

    src = Path(args.file)
    dst = Path(args.out) if args.out else src.with_suffix(".recovered.mcap")
    if not src.is_file():
        print(f"record --recover: no such file {src}", file=sys.stderr)
        return USAGE
    if dst.resolve() == src.resolve():
        print("record --recover: --out must differ from the input", file=sys.stderr)
        return USAGE
    try:
        n, truncated = recover(src, dst)
    except ValueError as exc:
        print(f"record --recover: {exc}", file=sys.stderr)
        return USAGE
    state = "was truncated" if truncated else "was complete"
    print(f"recovered {n} messages from {src} ({state}) into {dst}")
    return OK


def _ros2_channels(robot: str) -> list[ChannelSpec] | str:
    from p3dx_rt.services.ros2 import recording_channels

    try:
        return [ChannelSpec.of(d) for d in recording_channels(robot)]
    except Exception as exc:  # noqa: BLE001 - a channel error is a usage error here
        return f"ROS 2 channels unavailable: {exc}"


def record(args: argparse.Namespace, remote: RemoteRobot, stop_exc: type[BaseException]) -> int:
    """Subscribe to the robot's keys and write them until Ctrl-C / SIGTERM / --duration."""
    from p3dx_rt.services.data.record_mcap import Recorder, json_channels, open_sink

    path = Path(args.file)
    problem = _check(args)
    if problem:
        print(f"record: {problem}", file=sys.stderr)
        return USAGE
    keys = [k.strip() for k in args.topics.split(",") if k.strip()]
    channels = json_channels(remote.prefix, keys)
    extra: list[ChannelSpec] = []
    if args.ros2:
        got = _ros2_channels(remote.robot)
        if isinstance(got, str):
            print(f"record: --ros2: {got}", file=sys.stderr)
            return USAGE
        extra = got
    meta = {
        "robot_id": remote.robot,
        "started_unix_s": f"{time.time():.3f}",
        "keys": ",".join(keys),
        "log_time": "recorder receive time (Unix ns)",
        "publish_time": "payload stamp t (service clock, ns)",
    }
    try:
        if path.suffix.lower() == ".mcap":
            sink = open_sink(path, [*channels, *extra], compression=args.compression, metadata=meta)
        else:
            sink = open_sink(path, [*channels, *extra])
    except (ValueError, OSError) as exc:
        print(f"record: {exc}", file=sys.stderr)
        return USAGE
    rec = Recorder(sink, flush_s=args.flush)
    rec.start()

    def on(topic: str, json_stamp: bool = True) -> Callable[[zenoh.Sample], None]:
        def cb(sample: zenoh.Sample) -> None:
            rec.submit(topic, sample.payload.to_bytes(), json_stamp=json_stamp)

        return cb

    live = [k for k in keys if k != "status"]
    subs = [remote.session.declare_subscriber(f"{remote.prefix}/{k}", on(f"{remote.prefix}/{k}")) for k in live]
    subs += [remote.session.declare_subscriber(c.key, on(c.mcap_topic, json_stamp=False)) for c in extra]
    print(
        f"recording {remote.prefix}/{{{','.join(keys)}}}{' + ROS 2' if extra else ''} to {path}; Ctrl-C ends",
        flush=True,
    )
    if path.suffix.lower() == ".mcap":
        print(
            f"  if this recorder is killed, {path} stays readable up to its last chunk (<= {args.flush:g} s lost);"
            f" index it again with `p3dx-rt client record --recover {path}` (or `mcap recover {path} -o fixed.mcap`)",
            flush=True,
        )
    t0 = time.monotonic()
    next_status = t0
    try:
        while args.duration is None or time.monotonic() - t0 < args.duration:
            if "status" in keys and time.monotonic() >= next_status:
                _record_status(remote, rec, stop_exc)
                next_status = math.inf if args.status_every == 0 else time.monotonic() + args.status_every
            time.sleep(0.05)
    except (KeyboardInterrupt, stop_exc):
        pass
    finally:
        for s in subs:
            s.undeclare()
        rec.close()
    extra_txt = f", {rec.dropped} dropped" if rec.dropped else ""
    bad_txt = f", {rec.bad} not JSON (skipped)" if rec.bad else ""
    print(f"recorded {sink.messages} samples to {path}{extra_txt}{bad_txt}", flush=True)
    return OK


def _record_status(remote: RemoteRobot, rec: Recorder, stop_exc: type[BaseException]) -> None:
    """One status query into the recording; a SIGTERM that lands during it still ends the recording."""
    try:
        for r in remote.session.get(f"{remote.prefix}/status", timeout=remote.timeout):
            if r.ok is not None:
                rec.submit(f"{remote.prefix}/status", r.ok.payload.to_bytes())
    except stop_exc:
        raise
    except Exception:  # noqa: BLE001 - a missing status is not worth stopping the recording
        pass


# ------------------------------------------------------------------------------------ plot


def load_telemetry(path: str | Path) -> list[JSON]:
    """Telemetry payloads of an MCAP or JSONL recording, in order (bad lines skipped)."""
    from p3dx_rt.services.data.record_mcap import read_recording

    return [
        r.payload
        for r in read_recording(path).records
        if r.topic.endswith("/telemetry") and isinstance(r.payload, dict)
    ]


def runs(times: list[float], gap_s: float | None = None) -> list[tuple[int, int]]:
    """Index ranges [a, b) of `times` with no pause longer than the gap between neighbours.

    Default gap: 5 x the median sample period, at least 1 s. Time going backwards also splits.
    """
    if not times:
        return []
    dts = sorted(b - a for a, b in pairwise(times) if b > a)
    gap = gap_s if gap_s is not None else max(1.0, 5.0 * (dts[len(dts) // 2] if dts else 0.0))
    out, start = [], 0
    for i in range(1, len(times)):
        dt = times[i] - times[i - 1]
        if dt > gap or dt < 0:
            out.append((start, i))
            start = i
    out.append((start, len(times)))
    return out


def _broken(values: list[float], spans: list[tuple[int, int]]) -> list[float]:
    """`values` with a NaN between runs, so matplotlib leaves a gap instead of a straight line."""
    out: list[float] = []
    for n, (a, b) in enumerate(spans):
        if n:
            out.append(math.nan)
        out.extend(values[a:b])
    return out


def make_figure(tel: list[JSON], times: list[float], gap_s: float | None = None) -> tuple[Any, float, int]:
    """Path vs reference and the errors; returns (figure, RMS position error mm, number of runs)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spans = runs(times, gap_s)
    t0 = times[0]
    ts = _broken([t - t0 for t in times], spans)
    nan = math.nan

    def col(fn: Any) -> list[float]:
        return _broken([fn(d) for d in tel], spans)

    fig, (ax_p, ax_e) = plt.subplots(1, 2, figsize=(12, 5.5))
    ax_p.plot(col(lambda d: d["pose"]["x"]), col(lambda d: d["pose"]["y"]), label="robot", lw=1.5)
    if any(d.get("reference") for d in tel):
        ax_p.plot(
            col(lambda d: (d.get("reference") or {}).get("x", nan)),
            col(lambda d: (d.get("reference") or {}).get("y", nan)),
            "--",
            label="reference",
            lw=1,
        )
    ax_p.set_aspect("equal", adjustable="datalim")
    ax_p.set_xlabel("x [m]")
    ax_p.set_ylabel("y [m]")
    runs_txt = f", {len(spans)} runs" if len(spans) > 1 else ""
    ax_p.set_title(f"path vs reference ({tel[0].get('robot_id', '')}{runs_txt})")
    ax_p.legend()
    ax_p.grid(True, alpha=0.3)

    def num(v: object, scale: float) -> float:
        return v * scale if isinstance(v, (int, float)) and not isinstance(v, bool) else nan

    pe = col(lambda d: num(d.get("position_error_m"), 1000.0))
    lines = ax_e.plot(ts, pe, label="position error [mm]")
    he = col(lambda d: num(d.get("heading_error_rad"), 180.0 / math.pi))
    if any(not math.isnan(v) for v in he):
        ax_h = ax_e.twinx()
        lines += ax_h.plot(ts, he, color="tab:orange", lw=0.8, label="heading error [deg]")
        ax_h.set_ylabel("heading error [deg]")
    ax_e.legend(lines, [ln.get_label() for ln in lines], loc="upper right")  # both axes' curves in one legend
    ax_e.set_xlabel("t [s]")
    ax_e.set_ylabel("position error [mm]")
    vals = [v for v in pe if not math.isnan(v)]
    rms = math.sqrt(sum(v * v for v in vals) / len(vals)) if vals else math.nan
    half = vals[len(vals) // 2 :]
    rms_half = math.sqrt(sum(v * v for v in half) / len(half)) if half else math.nan
    # the window is named: the demo's summary quotes both figures with the same names
    ax_e.set_title(
        f"tracking error RMS: {rms:.1f} mm (all samples with a reference), {rms_half:.1f} mm (last half)", fontsize=10
    )
    ax_e.grid(True, alpha=0.3)
    fig.tight_layout()
    return fig, rms, len(spans)


def plot(args: argparse.Namespace) -> int:
    from p3dx_rt.services.data.record_mcap import read_recording

    try:
        rec = read_recording(args.file)
    except OSError as exc:
        print(f"plot: {exc}", file=sys.stderr)
        return USAGE
    pairs = [
        (r, r.payload)
        for r in rec.records
        if r.topic.endswith("/telemetry") and isinstance(r.payload, dict) and isinstance(r.payload.get("pose"), dict)
    ]
    if not pairs:
        print(f"plot: no telemetry with a pose in {args.file}", file=sys.stderr)
        return USAGE
    tel = [d for _, d in pairs]
    # receive time orders runs of different service processes; a file without it uses the stamps
    times = [r.log_ns / 1e9 if r.log_ns else float(d.get("t", 0.0)) for r, d in pairs]
    fig, rms, n_runs = make_figure(tel, times, args.gap)
    out = Path(args.out) if args.out else Path(args.file).with_suffix(".png")
    import matplotlib.pyplot as plt

    fig.savefig(out, dpi=110)
    plt.close(fig)
    note = " (truncated file: read up to its last complete chunk)" if rec.truncated else ""
    print(f"wrote {out} ({len(tel)} samples, {n_runs} run(s), RMS position error {rms:.1f} mm){note}")
    return OK
