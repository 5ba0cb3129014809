"""The README's demo: fake robot, service, Zenoh and a remote client, all on loopback.

It starts the pieces as separate processes, exactly as a lab would run them: the fake robot
serving ARCOS over TCP, `p3dx-rt run` driving it and serving Zenoh on a private loopback port,
a recorder, and `p3dx-rt client circle` commanding a circle as its owner (on a terminal the live
dashboard runs beside it). Afterwards it writes a plot and a summary under `demo-output/` and
prints their paths as the last lines. Every process it started is stopped by PID.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=40.0, help="seconds of circle tracking (default 40)")
    parser.add_argument("--out", default="demo-output", help="output folder (default demo-output/)")
    parser.add_argument("--radius", type=float, default=1.0, help="circle radius, m (default 1)")
    parser.add_argument("--omega", type=float, default=0.2, help="angular rate about the centre, rad/s (default 0.2)")
    parser.add_argument("--mass-schedule", default="12:16:90", help="fake robot payload schedule (default 12:16:90)")
    parser.add_argument("--plain", action="store_true", help="plain progress lines even on a terminal")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Procs:
    """The processes this demo started, stopped in reverse order by PID (never by name)."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: list[tuple[str, subprocess.Popen[bytes]]] = []

    def start(self, name: str, argv: list[str], *, stdout: Any = None) -> subprocess.Popen[bytes]:
        log = (self.log_dir / f"{name}.log").open("wb")
        proc = subprocess.Popen(
            argv, stdout=stdout if stdout is not None else log, stderr=log, stdin=subprocess.DEVNULL
        )
        self.procs.append((name, proc))
        return proc

    def stop(self, proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM, timeout: float = 5.0) -> int | None:
        if proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(2)
        return proc.returncode

    def stop_all(self) -> None:
        for _, proc in reversed(self.procs):
            self.stop(proc)


def _client(zenoh_endpoint: str, *args: str) -> list[str]:
    return CLI + ["client", "--robot", "demo", "--connect", zenoh_endpoint, *args]


def _status(zenoh_endpoint: str) -> dict[str, Any] | None:
    out = subprocess.run(
        _client(zenoh_endpoint, "--timeout", "2", "status", "--json"),
        capture_output=True,
        text=True,
        timeout=20,
        stdin=subprocess.DEVNULL,
    )
    if out.returncode != 0:
        return None
    try:
        return json.loads(out.stdout)
    except ValueError:
        return None


def _summary(telemetry: list[dict[str, Any]], status: dict[str, Any] | None, duration: float) -> dict[str, Any]:
    running = [d for d in telemetry if d.get("state") == "RUNNING" and d.get("position_error_m") is not None]
    errs = [float(d["position_error_m"]) for d in running]
    half = errs[len(errs) // 2 :]
    last_loop = (telemetry[-1].get("loop") or {}) if telemetry else {}
    loop_status = (status or {}).get("loop") or {}
    misses = loop_status.get("misses")
    if misses is None:
        misses = last_loop.get("misses")
    return {
        "duration_s": duration,
        "telemetry_samples": len(telemetry),
        "running_samples": len(running),
        "rms_position_error_m_last_half": math.sqrt(sum(e * e for e in half) / len(half)) if half else None,
        # the plot's title is over every RUNNING sample: say that figure too, under its own name
        "rms_position_error_m_whole_run": math.sqrt(sum(e * e for e in errs) / len(errs)) if errs else None,
        "max_position_error_m": max(errs) if errs else None,
        "final_position_error_m": errs[-1] if errs else None,
        "deadline_misses": misses,
        "ticks": loop_status.get("ticks") if loop_status.get("ticks") is not None else last_loop.get("ticks"),
        "final_state": (status or {}).get("state"),
    }


def run(args: argparse.Namespace) -> int:
    from p3dx_rt.services.data.record_client import load_telemetry as load_recording

    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    tty = sys.stdout.isatty() and not args.plain
    zport = _free_port()
    zenoh_endpoint = f"tcp/127.0.0.1:{zport}"
    zcfg = out / "zenoh-service.json5"
    zcfg.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [zenoh_endpoint]},
                "connect": {"endpoints": []},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            },
            indent=2,
        )
    )
    procs = _Procs(logs)

    def say(msg: str) -> None:
        print(f"[demo] {msg}", flush=True)

    try:
        fake = procs.start(
            "fake-robot",
            CLI + ["fake-robot", "--listen", "tcp://127.0.0.1:0", "--mass-schedule", args.mass_schedule],
            stdout=subprocess.PIPE,
        )
        assert fake.stdout is not None
        url = fake.stdout.readline().decode().strip()
        if not url.startswith("tcp://"):
            say(f"fake robot did not start (see {logs / 'fake-robot.log'})")
            return 1
        say(f"fake robot (ARCOS over TCP) at {url}, payload {args.mass_schedule} kg")
        service = procs.start(
            "service", CLI + ["run", "--port", url, "--robot-id", "demo", "--zenoh-config", str(zcfg)]
        )
        say(f"service started (pid {service.pid}), Zenoh on {zenoh_endpoint}")
        deadline = time.monotonic() + 30
        status = None
        while time.monotonic() < deadline:
            if service.poll() is not None:
                say(f"service exited with {service.returncode} (see {logs / 'service.log'})")
                return 1
            status = _status(zenoh_endpoint)
            if status and status.get("state") == "IDLE":
                break
            time.sleep(0.3)
        else:
            say(f"service did not reach IDLE (last status {status}); see {logs / 'service.log'}")
            return 1
        say(f"service is {status['state']}; robot connected")
        recording = out / "recording.jsonl"
        recorder = procs.start("recorder", _client(zenoh_endpoint, "record", str(recording)))
        time.sleep(0.5)
        say(f"commanding a circle r={args.radius} m, omega={args.omega} rad/s for {args.duration:.0f} s")
        circle_argv = _client(
            zenoh_endpoint,
            "--owner",
            "demo-operator",
            "circle",
            "--radius",
            str(args.radius),
            "--omega",
            str(args.omega),
            "--duration",
            str(args.duration),
        )
        if tty:
            circle = procs.start("circle", circle_argv + ["--quiet"])
            watch = subprocess.Popen(
                _client(zenoh_endpoint, "watch", "--duration", str(args.duration + 2)), stdin=subprocess.DEVNULL
            )
            procs.procs.append(("watch", watch))
            rc = circle.wait(args.duration + 60)
            procs.stop(watch, signal.SIGINT)
        else:
            circle = subprocess.Popen(circle_argv, stdin=subprocess.DEVNULL)
            procs.procs.append(("circle", circle))
            rc = circle.wait(args.duration + 60)
        say(f"client finished (exit {rc}); the robot was stopped by its owner")
        status = _status(zenoh_endpoint)
        settle = time.monotonic() + 5.0
        while status and status.get("state") == "STOPPING" and time.monotonic() < settle:
            time.sleep(0.3)  # braking to rest; the service then holds READY with zero velocity
            status = _status(zenoh_endpoint)
        procs.stop(recorder, signal.SIGINT)
        svc_rc = procs.stop(service, signal.SIGTERM)
        procs.stop(fake, signal.SIGTERM)
        say(f"service stopped with exit {svc_rc}")
        telemetry = load_recording(recording)
        summary = _summary(telemetry, status, args.duration)
        plot_path = out / "demo.png"
        subprocess.run(
            CLI + ["client", "plot", str(recording), "--out", str(plot_path)],
            check=False,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
        )
        summary_path = out / "summary.json"
        summary_path.write_text(json.dumps(summary, indent=2) + "\n")
        rms = summary["rms_position_error_m_last_half"]
        lines = [
            "# p3dx-rt demo summary",
            "",
            f"- circle r = {args.radius} m, omega = {args.omega} rad/s, {args.duration:.0f} s, "
            f"payload {args.mass_schedule} kg",
            f"- telemetry samples: {summary['telemetry_samples']} ({summary['running_samples']} while RUNNING)",
            (
                f"- RMS tracking error over the last half of RUNNING: {rms * 1000:.1f} mm; over all of RUNNING: "
                f"{summary['rms_position_error_m_whole_run'] * 1000:.1f} mm (the plot's title gives both)"
            )
            if rms is not None
            else "- RMS tracking error: n/a",
            f"- deadline misses: {summary['deadline_misses']} of {summary['ticks']} ticks",
            f"- final state: {summary['final_state']}",
            "",
        ]
        (out / "summary.md").write_text("\n".join(lines))
        print("\n".join(lines[2:-1]))
        ok = rc == 0 and plot_path.exists() and summary["running_samples"] > 0
        print(plot_path if plot_path.exists() else f"(no plot: see {logs})")
        print(out / "summary.md")
        return 0 if ok else 1
    finally:
        procs.stop_all()
