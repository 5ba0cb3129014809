"""Command-line options more than one subcommand takes: the Zenoh session options (replay, view) and the
trajectory options (simulate, plan), with what turns them into a session or a validated spec."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import zenoh
    from pydantic import BaseModel

    from p3dx_rt.trajectories import TrajectorySpec


TRAJECTORIES = ("circle", "line", "figure8", "waypoints", "velocity", "excite")


def _d(model: type[BaseModel], name: str) -> str:
    """' (default X)' from a spec model's field default, so the help says what an omitted option means."""
    return f" (default {model.model_fields[name].default})"


def add_trajectory_arguments(parser: argparse.ArgumentParser) -> None:
    """The trajectory options shared by `simulate` and `plan`."""
    from p3dx_rt import trajectories as tr

    C, L, F, W = tr.Circle, tr.Line, tr.Figure8, tr.Waypoints
    t = parser.add_argument_group("trajectory")
    t.add_argument("--trajectory", choices=TRAJECTORIES, default="circle", help="(default circle)")
    t.add_argument(
        "--profile",
        choices=("smooth", "none"),
        default=None,
        help="smooth (default): from rest to rest inside the limits (slowed where the path asks for more), "
        "approach by turning in place, driving and turning from the initial state; none: the paper's "
        "unramped reference",
    )
    t.add_argument("--radius", type=float, help="circle radius, m" + _d(C, "radius"))
    t.add_argument("--omega", type=float, help="circle angular rate, rad/s" + _d(C, "omega"))
    t.add_argument("--center", type=float, nargs=2, metavar=("X", "Y"), help="circle/figure8 centre, m (default 0 0)")
    t.add_argument("--direction", choices=("ccw", "cw"), help="circle direction" + _d(C, "direction"))
    t.add_argument("--phase", type=float, help="circle/figure8 phase, rad" + _d(C, "phase"))
    t.add_argument(
        "--speed",
        type=float,
        help=f"line speed (default {L.model_fields['speed'].default}) / waypoints speed limit"
        f" (default {W.model_fields['speed'].default}), m/s",
    )
    t.add_argument("--heading", type=float, help="line heading, rad" + _d(L, "heading"))
    t.add_argument(
        "--start", type=float, nargs=2, metavar=("X", "Y"), help="line/velocity start point, m (default 0 0)"
    )
    t.add_argument("--size", type=float, help="figure8 half-width, m" + _d(F, "size"))
    t.add_argument("--period", type=float, help="figure8 period, s" + _d(F, "period"))
    t.add_argument("--shape", choices=("gerono", "bernoulli"), help="figure8 shape" + _d(F, "shape"))
    t.add_argument(
        "--waypoints", type=Path, metavar="FILE", help="JSON: a list of [x, y] points, or a full trajectory spec object"
    )
    t.add_argument("--v", type=float, help="velocity mode: linear speed, m/s (default 0)")
    t.add_argument("--w", type=float, help="velocity mode: angular speed, rad/s (default 0)")


def _given(**kw: Any) -> dict[str, Any]:
    return {k: v for k, v in kw.items() if v is not None}


def build_trajectory_spec(args: argparse.Namespace) -> TrajectorySpec:
    """The validated trajectory spec the options describe (raises ValueError on bad input)."""

    spec = _trajectory_spec(args)
    profile = args.profile
    if profile is not None:
        if "profile" not in type(spec).model_fields:
            raise ValueError(f"--profile does not apply to --trajectory {args.trajectory}")
        spec = spec.model_copy(update={"profile": profile})
        spec = type(spec).model_validate(spec.model_dump())
    return spec


def _trajectory_spec(args: argparse.Namespace) -> Any:
    from p3dx_rt import trajectories as tr
    from p3dx_rt.excitation import Excite

    kind = args.trajectory
    cx, cy = args.center if args.center else (None, None)
    sx, sy = args.start if args.start else (None, None)
    if kind == "circle":
        return tr.Circle(
            **_given(
                radius=args.radius,
                omega=args.omega,
                center_x=cx,
                center_y=cy,
                direction=args.direction,
                phase=args.phase,
            )
        )
    if kind == "line":
        return tr.Line(**_given(speed=args.speed, heading=args.heading, start_x=sx, start_y=sy))
    if kind == "figure8":
        return tr.Figure8(
            **_given(size=args.size, period=args.period, shape=args.shape, center_x=cx, center_y=cy, phase=args.phase)
        )
    if kind == "velocity":
        return tr.VelocityMode(**_given(v=args.v, omega=args.w, start_x=sx, start_y=sy))
    if kind == "excite":
        return Excite(**_given(size=args.size, period=args.period, center_x=cx, center_y=cy))
    if args.waypoints is None:
        raise ValueError("--trajectory waypoints needs --waypoints FILE")
    try:
        data = json.loads(args.waypoints.read_text())
    except OSError as exc:
        raise ValueError(f"cannot read {args.waypoints}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{args.waypoints} is not valid JSON: {exc}") from None
    if isinstance(data, list):
        return tr.Waypoints(points=data, **_given(speed=args.speed))
    if isinstance(data, dict):
        return tr.parse_trajectory(data)
    raise ValueError(f"{args.waypoints}: expected a list of [x, y] points or a trajectory spec object")


def add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (default: connect to tcp/127.0.0.1:7447)")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", help="endpoint to connect to")
    p.add_argument(
        "--zenoh-listen",
        dest="zenoh_listen",
        metavar="ENDPOINT",
        action="append",
        help="be a Zenoh peer listening here instead (when no service or router is up)",
    )


def open_session(args: argparse.Namespace) -> zenoh.Session:
    """A Zenoh session from --zenoh-config / --connect / --listen (loopback client by default)."""
    import zenoh

    from p3dx_rt.services.zenoh import config as zc

    if args.zenoh_config:
        cfg = zc.load_config(args.zenoh_config, connect=args.connect)
    elif args.zenoh_listen:
        cfg = zc.service_config(args.zenoh_listen, args.connect or ())
    else:
        cfg = zc.client_config(args.connect or [zc.DEFAULT_ENDPOINT])
    return zenoh.open(cfg)
