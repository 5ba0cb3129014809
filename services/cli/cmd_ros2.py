"""ROS 2 interface helpers: `p3dx-rt ros2 topics` prints the keys, types and graph tokens.

Compare its output with `ros2 topic list -t` / `ros2 service list -t` on the ROS side, or with
`z_sub -k '0/**'` on the Zenoh side. `p3dx-rt ros2 session` prints the Zenoh session `run --ros2`
would open (mode, listen and connect endpoints, where they came from, warnings). Nothing is
opened: the Zenoh id in tokens is a placeholder.
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="ros2_command", metavar="ACTION")
    p = sub.add_parser("topics", help="keys and types the service would use for a config")
    p.add_argument("--config", metavar="FILE", help="TOML config (default: /etc/p3dx-rt/config.toml if present)")
    p.add_argument("--ros-namespace", metavar="NS", help="override [ros2] namespace")
    p.add_argument("--ros-domain", metavar="N", type=int, help="override [ros2] domain_id")
    p.add_argument("--mapping", choices=["rmw_zenoh", "ros2dds"], help="override [ros2] mapping")
    p.add_argument("--distro", choices=["jazzy", "humble", "kilted", "rolling"], help="override [ros2] distro")
    p.add_argument("--tokens", action="store_true", help="also print the liveliness tokens (rmw_zenoh)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    q = sub.add_parser("session", help="the Zenoh session `run --ros2` would open, and why")
    q.add_argument("--config", metavar="FILE", help="TOML config (default: /etc/p3dx-rt/config.toml if present)")
    q.add_argument("--zenoh-config", metavar="FILE", help="as for run")
    q.add_argument("--zenoh-listen", metavar="ENDPOINT", help="as for run")
    q.add_argument("--connect", metavar="ENDPOINT", help="as for run")
    q.add_argument("--json", action="store_true", help="machine-readable output")


def run(args: argparse.Namespace) -> int:
    from p3dx_rt.config import ConfigError, load_config
    from p3dx_rt.services.ros2.topics import resolve
    from p3dx_rt.services.ros2.wire import Codec

    if args.ros2_command == "session":
        return _session(args)
    if args.ros2_command != "topics":
        print(
            "usage: p3dx-rt ros2 topics [--config FILE] [--ros-namespace NS] [--ros-domain N] ...\n"
            "       p3dx-rt ros2 session [--config FILE] [--zenoh-config FILE] [--connect EP] [--zenoh-listen EP]",
            file=sys.stderr,
        )
        return 2
    try:
        base = load_config(args.config, use_default_path=True).ros2.model_dump()
        for key, val in (
            ("namespace", args.ros_namespace),
            ("domain_id", args.ros_domain),
            ("mapping", args.mapping),
            ("distro", args.distro),
        ):
            if val is not None:
                base[key] = val
        cfg = load_config(args.config, use_default_path=True, ros2=base).ros2
    except ConfigError as e:
        print(f"p3dx-rt ros2: {e}", file=sys.stderr)
        return 2
    node_tok, rows = resolve(cfg, Codec(cfg.distro), "<zid>")
    if args.json:
        print(
            json.dumps(
                {
                    "node": f"{cfg.namespace}/{cfg.node_name}",
                    "mapping": cfg.mapping,
                    "distro": cfg.distro,
                    "node_token": node_tok,
                    "endpoints": [
                        {
                            "name": r.fq_name,
                            "type": r.ep.type_name,
                            "kind": r.ep.kind,
                            "key": r.key,
                            "rate": r.ep.rate,
                            "frames": r.ep.frames,
                            "qos": r.ep.qos.token(),
                            "token": r.token,
                        }
                        for r in rows
                    ],
                },
                indent=2,
            )
        )
        return 0
    print(f"node {cfg.namespace}/{cfg.node_name}  mapping={cfg.mapping}  distro={cfg.distro}  domain={cfg.domain_id}")
    width = max(len(r.fq_name) for r in rows)
    for r in rows:
        print(f"  {r.ep.kind:3} {r.fq_name:<{width}}  {r.ep.type_name:<38} {r.ep.rate}")
        print(f"      key: {r.key}")
        if args.tokens and r.token:
            print(f"      token: {r.token}")
    if args.tokens and node_tok:
        print(f"  node token: {node_tok}")
    return 0


def _session(args: argparse.Namespace) -> int:
    """What `run --ros2` with these options opens: the same decision (`session_plan`), not opened."""
    from p3dx_rt.config import ConfigError, load_config
    from p3dx_rt.services.zenoh import config as zc

    try:
        base = load_config(args.config, use_default_path=True).ros2.model_dump()
        base["enabled"] = True
        config = load_config(
            args.config,
            use_default_path=True,
            zenoh_config=args.zenoh_config,
            zenoh_listen=args.zenoh_listen,
            zenoh_connect=args.connect,
            ros2=base,
        )
        plan = zc.session_plan(config)
    except (ConfigError, zc.ZenohConfigError) as e:
        print(f"p3dx-rt ros2 session: {e}", file=sys.stderr)
        return 2
    mode = zc.mode_of(plan.config)
    if args.json:
        doc = {"mode": mode, "origin": plan.origin, "listen": plan.listen, "connect": plan.connect}
        print(json.dumps({**doc, "expects_router": plan.ros_style, "warnings": plan.notes}, indent=2))
        return 0
    print(plan.summary())
    if plan.ros_style:
        print(f"  ROS 2 nodes see this robot through the router at {', '.join(plan.connect)}")
    for note in plan.notes:
        print(f"  warning: {note}")
    return 0
