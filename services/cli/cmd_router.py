"""A Zenoh router in this process: `p3dx-rt router [--listen ENDPOINT]... [--connect ENDPOINT]...`.

Why: on a robot PC without ROS 2 installed there is no `rmw_zenohd`, yet ROS 2 nodes elsewhere and
the robot service (`run --ros2`, an rmw_zenoh-style peer) meet only through a router. This one
does what rmw_zenohd does for them: router mode, gossip to its peers (one hop) and brokering
between peers that cannot reach each other, multicast scouting off. Unlike rmw_zenohd it listens
on loopback by default (tcp/127.0.0.1:7447): give --listen tcp/0.0.0.0:7447 (with the ACLs of
docs/zenoh.md) for other machines. Prints `router ready <zid> <endpoints>` and runs until
SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import sys

EXIT_OK, EXIT_START, EXIT_USAGE = 0, 1, 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447); replaces the --config file's",
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another router to connect to, e.g. tcp/192.168.1.2:7447 (repeatable)",
    )
    parser.add_argument(
        "--config",
        metavar="FILE",
        help='Zenoh JSON5 router config (mode: "router"), e.g. deploy/zenoh/router.json5 with ACLs',
    )
    parser.add_argument(
        "--no-gossip",
        action="store_true",
        help="do not tell peers about each other (ROS 2 nodes then cannot find each other); ignored with --config",
    )


def run(args: argparse.Namespace) -> int:
    from p3dx_rt.services.zenoh import config as zc
    from p3dx_rt.services.zenoh import router as R

    try:
        listen = [zc.normalize_endpoint(e, listen=True) for e in args.listen]
        connect = [zc.normalize_endpoint(e) for e in args.connect]
        cfg = R.router_session_config(args.config, listen, connect=connect, gossip=not args.no_gossip)
    except zc.ZenohConfigError as exc:
        print(f"p3dx-rt router: {exc}", file=sys.stderr)
        return EXIT_USAGE
    eps = zc.endpoints(cfg, "listen")
    import zenoh

    try:
        session = zenoh.open(cfg)
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError: a busy port, a bad TLS file
        text = " ".join(str(exc).split(" at /")[0].split())
        hint = ""
        if "Address already in use" in text or "Can not create a new" in text:
            hint = (
                f"; {', '.join(eps)} is taken (rmw_zenohd or another router already running? then use that one, "
                "or give --listen tcp/127.0.0.1:<free port>)"
            )
        print(f"p3dx-rt router: cannot start: {text}{hint}", file=sys.stderr)
        return EXIT_START
    print(
        f"p3dx-rt router: listening on {', '.join(eps)}; run the service beside it with `p3dx-rt run --ros2`",
        file=sys.stderr,
        flush=True,
    )
    return R.serve(session, eps)
