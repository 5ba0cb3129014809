"""Offline closed-loop simulation of the sliding-mode controller; writes metrics.json and PNG plots.

Example (the paper's experiment, corrected controller):
  p3dx-rt simulate --preset tuned --plant torque --trajectory circle --radius 1 --omega 0.2 \
      --duration 90 --mass 12:16 --ic paper --out out/tuned

A diverged run is a result, not an error: it exits 0, plots up to the divergence and says so.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from p3dx_rt.services.cli.options import TRAJECTORIES, add_trajectory_arguments, build_trajectory_spec  # noqa: F401 - re-exported

if TYPE_CHECKING:
    from matplotlib.figure import Figure
    from rich.progress import Progress, TaskID

    from p3dx_rt.services.runtime.api import JSON
    from p3dx_rt.sim import SimConfig, SimResult


PRESETS = ("paper", "tuned", "arcos")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("run")
    g.add_argument("--preset", choices=PRESETS, default="tuned", help="controller constants (default: tuned)")
    g.add_argument(
        "--plant",
        choices=("torque", "arcos", "euler"),
        default="torque",
        help="torque: model (1) with held torques; arcos: velocity servo + VEL/RVEL quantisation; "
        "euler: the paper's discrete model (4), diagnostic (default torque)",
    )
    g.add_argument(
        "--measure",
        choices=("true", "odometry"),
        default="true",
        help="arcos plant: the controller sees the true state or the encoder odometry (default true)",
    )
    g.add_argument("--duration", type=float, default=90.0, help="seconds (default 90)")
    g.add_argument(
        "--mass",
        default="12:16",
        help="payload schedule: '10' constant, '12:16' ramp over the run, '12:16:60' ramp over 60 s, "
        "'10,12@30' steps (default 12:16)",
    )
    g.add_argument(
        "--ic",
        default="paper",
        help="initial state: paper (printed state projected onto the constraint), paper-raw (as printed, "
        "with 0.4 m/s sideslip), reference, reference-rest, or 'x,y,theta,vx,vy,omega' (default paper)",
    )
    g.add_argument("--T", type=float, default=None, help="sampling period, s (default: the preset's 0.3)")
    g.add_argument("--seed", type=int, default=None, help="seed for the ARCOS plant's sensor noise (default: none)")
    g.add_argument("--noise", type=float, default=0.0, help="ARCOS plant: wheel-speed noise std, m/s (default 0)")
    g.add_argument(
        "--integrator",
        choices=("fast", "rk4"),
        default="fast",
        help="torque plant integrator: fast (semi-analytic) or rk4 (1 ms reference, slow) (default fast)",
    )
    g.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a controller constant, e.g. --set kappa=1 --set vd_max=0.6 (repeatable; default: the preset's)",
    )
    g.add_argument("--out", type=Path, default=Path("sim-output"), help="output directory (default ./sim-output)")
    g.add_argument("--no-plots", action="store_true", help="write metrics.json only")
    g.add_argument("--dpi", type=int, default=100, help="plot resolution (default 100)")
    g.add_argument("--quiet", action="store_true", help="no progress or summary output")
    g.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="FILE",
        help="also write the run's samples (state, u_A, u_P, set-points) as JSONL for `p3dx-rt identify`; "
        "on the torque plant --noise adds that wheel-speed noise to the recorded speeds (default: none)",
    )
    g.add_argument(
        "--dry-run", action="store_true", help="print the plan (segments, duration, limits that bind) and exit"
    )
    add_trajectory_arguments(parser)


def _parse_value(text: str) -> float | str | None:
    low = text.strip().lower()
    if low in ("none", "null", "off"):
        return None
    try:
        return float(text)
    except ValueError:
        return text


def build_config(args: argparse.Namespace) -> SimConfig:
    """SimConfig from the command line (raises ValueError naming the bad option)."""
    from p3dx_rt.controller import ControllerConfig
    from p3dx_rt.params import MassSchedule
    from p3dx_rt.plant import ServoConfig
    from p3dx_rt.sim import IC_CHOICES, SimConfig

    if not (math.isfinite(args.duration) and args.duration > 0):
        raise ValueError(f"--duration must be a positive number of seconds, got {args.duration}")
    if args.dpi <= 0:  # checked before the run: matplotlib would fail only after metrics.json is written
        raise ValueError(f"--dpi must be a positive integer, got {args.dpi}")
    overrides: JSON = {}
    for item in args.overrides:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"--set expects NAME=VALUE, got {item!r}")
        overrides[name.strip()] = _parse_value(value)
    if args.T is not None:
        overrides["T"] = args.T
    controller = ControllerConfig.preset(args.preset, **overrides)
    mass = MassSchedule.parse(args.mass, args.duration)
    if args.ic in IC_CHOICES:
        ic: Any = args.ic  # SimConfig checks the count of an explicit state (6 numbers)
    else:
        try:
            ic = tuple(float(v) for v in args.ic.split(","))
        except ValueError:
            raise ValueError(
                f"--ic must be one of {', '.join(IC_CHOICES)} or 6 comma-separated numbers, got {args.ic!r}"
            ) from None
    servo = ServoConfig(speed_noise_std_m_s=args.noise, seed=args.seed)
    if args.measure != "true" and args.plant != "arcos":
        raise ValueError("--measure odometry needs --plant arcos")
    return SimConfig(
        controller=controller,
        plant=args.plant,
        trajectory=build_trajectory_spec(args),
        duration_s=args.duration,
        mass=mass,
        ic=ic,
        servo=servo,
        integrator=args.integrator,
        seed=args.seed,
        measurement=args.measure,
    )


class _Progress:
    """Shows progress only for runs that last: a rich bar on a terminal, plain lines otherwise."""

    def __init__(self, enabled: bool, delay_s: float = 1.0) -> None:
        self.enabled = enabled
        self.delay_s = delay_s
        self.t0 = time.monotonic()
        self.tty = sys.stdout.isatty()
        self._bar: Progress | None = None
        self._task: TaskID | None = None
        self._last_plain = -1

    def __call__(self, fraction: float) -> None:
        if not self.enabled or time.monotonic() - self.t0 < self.delay_s:
            return
        if self.tty:
            if self._bar is None:
                from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

                self._bar = Progress(
                    TextColumn("simulating"),
                    BarColumn(),
                    TextColumn("{task.percentage:>3.0f}%"),
                    TimeRemainingColumn(),
                    transient=True,
                )
                self._bar.start()
                self._task = self._bar.add_task("sim", total=1.0)
            if self._task is not None:
                self._bar.update(self._task, completed=fraction)
        else:
            step = int(fraction * 4)
            if step > self._last_plain:
                self._last_plain = step
                print(f"simulating: {fraction * 100:.0f}%", flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def write_plots(result: SimResult, out: Path, *, label: str = "", dpi: int = 100) -> list[Path]:
    """path.png (the paper's Fig. 3), errors.png, estimates.png, inputs.png; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    s = result.series
    m = result.metrics
    cfg = result.config
    t = s["t"]
    from p3dx_rt.trajectories import is_spec

    kind = cfg.trajectory.type if is_spec(cfg.trajectory) else "trajectory"
    title = (f"{label}, " if label else "") + f"{cfg.plant} plant, {kind}"
    if m["diverged"]:
        title += f" - DIVERGED at t = {m['diverged_at_s']:.1f} s"
    paths: list[Path] = []

    def save(fig: Figure, name: str) -> None:
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=dpi)
        plt.close(fig)
        paths.append(p)

    # reference as driven (planned from the initial state), over the whole run
    from p3dx_rt.sim import as_sampler, initial_state, planned_sampler

    traj = planned_sampler(cfg, initial_state(cfg, as_sampler(cfg.trajectory)))
    tt = np.linspace(0.0, cfg.duration_s, 600)
    ref = traj.sample_many(tt)[:, :2]
    fig, ax = plt.subplots(figsize=(5.5, 5.0))
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.0, label="reference")
    ax.plot(s["x"], s["y"], "C0", lw=1.2, label="robot")
    if t.size:
        ax.plot(s["x"][0], s["y"][0], "C0o", ms=5, label="start")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title, fontsize=9)
    save(fig, "path.png")

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.0, 5.0), sharex=True)
    a1.semilogy(t, np.maximum(s["e_pos"], 1e-6), "C0")
    for thr in (0.05, 0.01):
        a1.axhline(thr, color="0.6", lw=0.8, ls=":")
    a1.set_ylabel("|position error| [m]")
    rms = m["rms_position_error_m"]
    w0, w1 = m.get("rms_window_s") or (0.5 * cfg.duration_s, cfg.duration_s)
    a1.axvspan(w0, w1, color="C2", alpha=0.08, label=f"RMS window {w0:.1f}-{w1:.1f} s")
    a1.lines[0].set_label("|position error|")
    a1.set_title(
        title + (f"; RMS over t = {w0:.1f}-{w1:.1f} s: {rms * 1000:.2f} mm" if rms is not None else ""), fontsize=9
    )
    t_end = m.get("trajectory_end_s")
    for ax in (a1, a2):
        if t_end is not None and t.size and t_end < t[-1]:
            ax.axvline(t_end, color="k", lw=0.8, ls="--", label="trajectory end (stop)")
    a1.legend(fontsize=7, loc="upper right")
    a1.grid(True, which="both", alpha=0.3)
    a2.plot(t, np.degrees(s["e_heading"]), "C1", label="heading error")
    a2.legend(fontsize=7, loc="upper right")
    a2.set_ylabel("heading error [deg]")
    a2.set_xlabel("t [s]")
    a2.grid(True, alpha=0.3)
    save(fig, "errors.png")

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.0, 5.0), sharex=True)
    a1.plot(t, s["alpha_true"], "k--", lw=1.0, label="true alpha")
    a1.plot(t, s["alpha_hat"], "C0", label="alpha^ (estimate)")
    a1.set_ylabel("alpha [1/(kg m^2)]")
    a1.legend(fontsize=8)
    a1.grid(True, alpha=0.3)
    a2.plot(t, s["pi_true"], "k--", lw=1.0, label="true pi")
    a2.plot(t, s["pi_hat"], "C1", label="pi^ (estimate)")
    a2.set_ylabel("pi [1/(kg m)]")
    a2.set_xlabel("t [s]")
    a2.legend(fontsize=8)
    a2.grid(True, alpha=0.3)
    if cfg.plant == "arcos":
        why = "ARCOS plant: mass is invisible at a velocity interface; the estimates measure the servo's gain"
    elif cfg.controller.p0_A == 0.0 and cfg.controller.p0_P == 0.0:
        why = "RLS off (P(0) = 0): the estimates stay at the nominal values"
    else:
        why = (
            "the estimates converge to the controller's model (Euler design, kappa-scaled), not to the "
            "plant's values; on a steady path the torques (regressors) vanish and they freeze"
        )
    a1.set_title(title + "\n" + textwrap.fill(why, 95), fontsize=8)
    save(fig, "estimates.png")

    rows = 2 if cfg.plant == "arcos" else 1
    fig, axes = plt.subplots(rows + 1, 1, figsize=(7.0, 2.4 * (rows + 1)), sharex=True)
    axes[0].plot(t, s["tau_r"], "C0", lw=1.0, label="tau_r")
    axes[0].plot(t, s["tau_l"], "C1", lw=1.0, label="tau_l")
    axes[0].set_ylabel("controller torque [N m]")
    axes[0].legend(fontsize=8)
    axes[0].set_title(title, fontsize=9)
    axes[1].step(t, s["robust_A"] + 0.02, "C2", where="post", lw=0.8, label="S_A robust branch")
    axes[1].step(t, s["robust_P"] - 0.02, "C3", where="post", lw=0.8, label="S_P robust branch")
    axes[1].set_ylabel("robust = 1")
    axes[1].set_ylim(-0.2, 1.2)
    axes[1].legend(fontsize=8)
    if cfg.plant == "arcos":
        ax = axes[2]
        ax.plot(t, s["v_cmd"], "C0", lw=1.0, label="VEL [m/s]")
        ax2 = ax.twinx()
        ax2.plot(t, np.degrees(s["omega_cmd"]), "C1", lw=1.0, label="RVEL [deg/s]")
        ax.set_ylabel("VEL [m/s]")
        ax2.set_ylabel("RVEL [deg/s]")
        ax.legend(loc="upper left", fontsize=8)
        ax2.legend(loc="upper right", fontsize=8)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    save(fig, "inputs.png")
    return paths


def _fmt(v: float | None, scale: float = 1.0, unit: str = "") -> str:
    return "-" if v is None else f"{v * scale:.4g}{unit}"


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    try:
        cfg = build_config(args)
    except (ValueError, ValidationError) as exc:
        print(f"p3dx-rt simulate: error: {exc}", file=sys.stderr)
        return 2
    if args.dry_run:
        from p3dx_rt.sim import as_sampler, initial_state, start_pose
        from p3dx_rt.trajectories import describe_plan, format_plan

        x0 = initial_state(cfg, as_sampler(cfg.trajectory))
        print(format_plan(describe_plan(cfg.trajectory, cfg.limits, start_pose(cfg, x0))))
        return 0
    from p3dx_rt.sim import simulate

    out: Path = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"p3dx-rt simulate: error: cannot create {out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    progress = _Progress(enabled=not args.quiet)
    try:
        result = simulate(cfg, progress=progress)
    finally:
        progress.close()
    metrics = dict(result.metrics)
    metrics["preset"] = args.preset
    (out / "metrics.json").write_text(json.dumps(_json_safe(metrics), indent=2, allow_nan=False) + "\n")
    plots = [] if args.no_plots else write_plots(result, out, label=f"preset {args.preset}", dpi=args.dpi)
    if args.record is not None:
        from p3dx_rt.services.data.identify_records import write_sim_record

        if not write_sim_record(result, args.record, noise_std_m_s=args.noise, seed=args.seed, preset=args.preset):
            return 2
    if not args.quiet:
        m = metrics
        if m["diverged"]:
            print(f"DIVERGED at t = {m['diverged_at_s']:.2f} s (a result, not an error); plots stop there")
        print(f"preset {args.preset}, {cfg.plant} plant, {args.trajectory}, {cfg.duration_s:g} s, mass {args.mass}")
        w0, w1 = m["rms_window_s"]
        print(f"  RMS position error (t = {w0:.1f}-{w1:.1f} s): {_fmt(m['rms_position_error_m'], 1000, ' mm')}")
        print(f"  max position error:             {_fmt(m['max_position_error_m'], 1000, ' mm')}")
        print(f"  RMS heading error (same window): {_fmt(m['rms_heading_error_rad'], 180 / math.pi, ' deg')}")
        if m["trajectory_end_s"] is not None:
            print(
                f"  trajectory end at {m['trajectory_end_s']:.1f} s: final position error "
                f"{_fmt(m['end_position_error_m'], 1000, ' mm')}, at rest after {_fmt(m['time_to_rest_s'], 1, ' s')}"
            )
        print(
            f"  settle 5 cm / 1 cm:             {_fmt(m['settle_time_5cm_s'], 1, ' s')} / "
            f"{_fmt(m['settle_time_1cm_s'], 1, ' s')}"
        )
        print(
            f"  peak wheel torque:              {_fmt(m['peak_wheel_torque_nm'], 1, ' N m')}"
            + (
                f" (servo; the controller asked for {_fmt(m['peak_controller_torque_nm'], 1, ' N m')})"
                if cfg.plant == "arcos"
                else ""
            )
        )
        print(f"  speed: {_fmt(m['real_time_factor'], 1, 'x')} real time")
        print(f"wrote {out / 'metrics.json'}" + (f" and {len(plots)} plots" if plots else ""))
    return 0
