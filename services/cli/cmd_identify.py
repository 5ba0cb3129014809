"""Identify the robot's model from a recording: the torque model (m, I) or the ARCOS velocity servo.

  p3dx-rt simulate --trajectory excite --mass 14 --duration 120 --record run.jsonl --noise 0.005 --seed 1
  p3dx-rt identify run.jsonl                 # torque data -> alpha, pi, m, I
  p3dx-rt client --robot r1 record run.mcap  # while `client --robot r1 excite` drives
  p3dx-rt identify run.mcap --json           # ARCOS data -> servo gain, time constant, dead time

Which model is fitted follows from the data: a simulator record of the torque plant carries the
inputs u_A, u_P; a service recording carries only the velocity set-points, from which m and I are
not identifiable (the firmware's servo absorbs the force a payload needs).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from p3dx_rt.services.data.identify_records import (  # noqa: F401 - re-exported for callers of the command
    SIM_RECORD,
    DataError,
    _running_mask,
    load,
    write_sim_record,
)

OK, FAIL, USAGE = 0, 1, 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="a .jsonl or .mcap recording, or a `simulate --record` file")
    parser.add_argument(
        "--model",
        choices=("auto", "torque", "servo"),
        default="auto",
        help="which model to fit (default: torque if the data carry u_A/u_P, else servo)",
    )
    parser.add_argument(
        "--wheel-radius",
        type=float,
        default=None,
        metavar="M",
        help="wheel radius r used for m = 1/(pi r) (default: the record's, else 0.0825)",
    )
    parser.add_argument(
        "--axle-distance",
        type=float,
        default=None,
        metavar="M",
        help="wheel distance D used for I = D/(2 alpha r) (default: the record's, else 0.5)",
    )
    parser.add_argument(
        "--snippet",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the config snippet to FILE (it is always printed without --json)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object (see docs/identify.md)")


# ---------------------------------------------------------------------------------------------
# writing simulator records


# ---------------------------------------------------------------------------------------------
# reading


# ---------------------------------------------------------------------------------------------
# fitting and reporting


def identify(
    data: dict[str, Any], *, model: str = "auto", wheel_radius: float | None = None, axle_distance: float | None = None
) -> Any:
    """Fit the model the data support; returns a TorqueFit or a ServoFit (raises IdentifyError)."""
    from p3dx_rt import identify as ident
    from p3dx_rt.params import RobotParams

    header = data.get("header") or {}
    params = header.get("params")
    params = params if isinstance(params, dict) else {}
    nominal = RobotParams()
    r = wheel_radius if wheel_radius is not None else float(params.get("wheel_radius_m", nominal.wheel_radius_m))
    d = axle_distance if axle_distance is not None else float(params.get("axle_distance_m", nominal.axle_distance_m))
    has_torque = data["kind"] == "sim" and header.get("plant") in ("torque", "euler")
    if model == "auto":
        model = "torque" if has_torque else "servo"
    if model == "torque":
        if not has_torque:
            raise ident.IdentifyError(
                "the torque model needs the wheel torques, which this recording does not carry: it is "
                + (
                    "an ARCOS-plant simulation"
                    if data["kind"] == "sim"
                    else "a service recording (velocity set-points)"
                )
                + "; m and I are not identifiable from velocity set-points. Use --model servo, or record a "
                "`p3dx-rt simulate --plant torque --record FILE` run"
            )
        return ident.fit_torque(
            data["t"], data["v"], data["omega"], data["u_A"], data["u_P"], wheel_radius_m=r, axle_distance_m=d
        )
    if data["kind"] == "sim":
        return ident.fit_servo(data["t"], data["v_cmd"], data["omega_cmd"], data["t"], data["v"], data["omega"])
    mt, mv, mw = _running_mask(data)
    return ident.fit_servo(data["cmd_t"], data["cmd_v"], data["cmd_w"], mt, mv, mw)


def snippet(fit: Any, source: str) -> str | None:
    """TOML lines to paste into a config (`[robot]` for the torque model, `[servo]` otherwise), or
    None for a run that is not excited: its numbers are not worth configuring."""
    if not fit.excited:
        return None
    if hasattr(fit, "m_kg"):
        return (
            f"# p3dx-rt identify {source}: torque model, {fit.samples} samples, excited run\n[robot]\n"
            f"mass_kg = {fit.m_kg:.4g}          # +- {fit.m_kg_ci95:.2g} (95 %)\n"
            f"inertia_kgm2 = {fit.I_kg_m2:.4g}   # +- {fit.I_kg_m2_ci95:.2g} (95 %)\n"
        )
    return (
        f"# p3dx-rt identify {source}: ARCOS velocity servo, {fit.samples} samples, excited run\n[servo]\n"
        f"v_gain = {fit.v.gain:.4g}\nv_tau_s = {fit.v.tau_s:.4g}\n"
        f"w_gain = {fit.w.gain:.4g}\nw_tau_s = {fit.w.tau_s:.4g}\n"
        f"dead_time_s = {fit.dead_time_s:.4g}\n"
        f"trans_accel_m_s2 = {fit.v.accel:.4g}\nrot_accel_deg_s2 = {math.degrees(fit.w.accel):.4g}\n"
    )


def no_snippet(fit: Any) -> str:
    """Why a not-excited run gets no snippet, and which run would."""
    from p3dx_rt.identify import EXCITE_ADVICE_SERVO, EXCITE_ADVICE_TORQUE

    section, advice = ("[robot]", EXCITE_ADVICE_TORQUE) if hasattr(fit, "m_kg") else ("[servo]", EXCITE_ADVICE_SERVO)
    why = "; ".join(n for n in fit.notes if not n.startswith("not exciting enough")) or "the data are not informative"
    return (
        f"no {section} snippet: this run is not excited ({why}), so its numbers would only be a guess. "
        f"To get one, {advice}."
    )


def _pm(value: float, ci: float, unit: str = "", scale: float = 1.0) -> str:
    return f"{value * scale:.4g} +- {ci * scale:.2g}{unit}"


def report(fit: Any, data: dict[str, Any]) -> str:
    lines: list[str] = []
    if hasattr(fit, "m_kg"):
        lines += [
            "model: torque (inputs u_A, u_P known): omega(k+1) - omega(k) = T alpha u_A, v(k+1) - v(k) = T pi u_P",
            f"  alpha = {_pm(fit.alpha, fit.alpha_ci95, ' 1/(kg m^2)')}     "
            f"pi = {_pm(fit.pi, fit.pi_ci95, ' 1/(kg m)')}",
            f"  m     = {_pm(fit.m_kg, fit.m_kg_ci95, ' kg')}     I  = {_pm(fit.I_kg_m2, fit.I_kg_m2_ci95, ' kg m^2')}",
            f"  residual {fit.residual:.3g} (fraction of the speed changes left unexplained; RMS "
            f"{fit.rms_omega_rad_s:.3g} rad/s, {fit.rms_v_m_s:.3g} m/s), {fit.samples} samples",
        ]
        hd = data.get("header") or {}
        ah = [a for a in data.get("alpha_hat", []) if math.isfinite(a)]
        ph = [p for p in data.get("pi_hat", []) if math.isfinite(p)]
        if ah and ph and hd:
            pr = hd.get("params", {})
            r = float(pr.get("wheel_radius_m", 0.0825))
            d = float(pr.get("axle_distance_m", 0.5))
            lines.append(
                f"  online RLS at the end of the run: alpha^ = {ah[-1]:.4g}, pi^ = {ph[-1]:.4g} "
                f"(m = {1 / (ph[-1] * r):.4g} kg, I = {d / (2 * ah[-1] * r):.4g} kg m^2)"
            )
    else:
        lines += [
            "model: ARCOS velocity servo per axis: speed = lag(tau) of ramp(accel) of gain x set-point(t - dead time)",
            f"  v: gain {_pm(fit.v.gain, fit.v.gain_ci95)}, tau {_pm(fit.v.tau_s, fit.v.tau_s_ci95, ' s')}, "
            f"accel {_pm(fit.v.accel, fit.v.accel_ci95, ' m/s^2')}",
            f"  w: gain {_pm(fit.w.gain, fit.w.gain_ci95)}, tau {_pm(fit.w.tau_s, fit.w.tau_s_ci95, ' s')}, "
            f"accel {_pm(fit.w.accel, fit.w.accel_ci95, ' deg/s^2', 180 / math.pi)}",
            f"  dead time {_pm(fit.dead_time_s, fit.dead_time_s_ci95, ' s')}",
            f"  residual {fit.residual:.3g} (RMS {fit.v.rms:.3g} m/s, {fit.w.rms:.3g} rad/s), {fit.samples} samples"
            + (f", speeds from {data['measured_from']}" if "measured_from" in data else ""),
        ]
    lines.append("excited: " + ("yes" if fit.excited else "NO"))
    lines += [f"  note: {n}" for n in fit.notes]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from p3dx_rt.identify import IdentifyError

    for name, v in (("wheel_radius", args.wheel_radius), ("axle_distance", args.axle_distance)):
        if v is not None and not (math.isfinite(v) and 0 < v < 10):
            print(
                f"p3dx-rt identify: error: --{name.replace('_', '-')} must be a length in metres (0..10), got {v}",
                file=sys.stderr,
            )
            return USAGE
    try:
        data = load(args.file)
        fit = identify(data, model=args.model, wheel_radius=args.wheel_radius, axle_distance=args.axle_distance)
    except (DataError, IdentifyError) as exc:
        print(f"p3dx-rt identify: error: {exc}", file=sys.stderr)
        return FAIL
    except OSError as exc:
        print(f"p3dx-rt identify: error: cannot read {args.file}: {exc.strerror or exc}", file=sys.stderr)
        return FAIL
    text = snippet(fit, args.file.name)
    if text is None:
        if args.json:
            out = {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in fit.as_json().items()}
            print(json.dumps(out))
        else:
            print(report(fit, data))
        print(f"p3dx-rt identify: {no_snippet(fit)}", file=sys.stderr)
        if args.snippet is not None:
            print(f"p3dx-rt identify: {args.snippet} was not written", file=sys.stderr)
            return FAIL
        return OK
    if args.snippet is not None:
        try:
            args.snippet.write_text(text)
        except OSError as exc:
            print(f"p3dx-rt identify: error: cannot write {args.snippet}: {exc.strerror or exc}", file=sys.stderr)
            return FAIL
    if args.json:
        out = {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in fit.as_json().items()}
        print(json.dumps(out))
    else:
        print(report(fit, data))
        print()
        print(text, end="")
    return OK
