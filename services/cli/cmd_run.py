"""Run the robot service (the process systemd starts); every option is optional.

`p3dx-rt run` with no port configured drives the in-process fake robot (`fake://`). SIGTERM,
SIGINT, SIGHUP (an ssh session that drops) or SIGQUIT: zero velocity, ENABLE 0, CLOSE on the
wire, exit status 0 (within ~1 s). SIGUSR1 writes the service status to the log.

Exit status: 0 stopped cleanly; 1 stopped, but the orderly stop on the wire failed; 2 bad
configuration or usage; 3 the service gave up (a permanent link error such as a bad port or a
missing device, or an internal task that died) - systemd's Restart= then decides.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import signal

    from p3dx_rt.config import ServiceConfig
    from p3dx_rt.services.runtime.robot_service import RobotService
    from p3dx_rt.services.zenoh.bridge import ZenohBridge
    from p3dx_rt.services.zenoh.config import SessionPlan

EXIT_OK, EXIT_UNCLEAN, EXIT_CONFIG, EXIT_FAILED = 0, 1, 2, 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="TOML config (default: /etc/p3dx-rt/config.toml if present)")
    parser.add_argument("--port", metavar="URL", help="fake://, tcp://host:8101, serial:///dev/x?baud=N or /dev/x")
    parser.add_argument("--robot-id", metavar="ID", help="robot id (Zenoh key space p3dx/<id>/...)")
    parser.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh JSON5 config (default: loopback only; with --ros2 an rmw_zenoh node's session, docs/ros2.md)",
    )
    parser.add_argument(
        "--zenoh-listen",
        metavar="ENDPOINT",
        help="Zenoh listen endpoint, e.g. tcp/127.0.0.1:7448 (config key zenoh_listen; replaces the config's)",
    )
    parser.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, e.g. a router at tcp/192.168.1.2:7447 (config key zenoh_connect)",
    )
    parser.add_argument("--no-zenoh", action="store_true", help="run without the Zenoh interface")
    parser.add_argument("--log-level", choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="override log_level")
    parser.add_argument("--log-file", metavar="FILE", help="also log to FILE, rotated by size (stderr/journal stays)")
    parser.add_argument(
        "--log-max-mb",
        type=_positive_mb,
        default=10.0,
        metavar="MB",
        help="rotate the log file at this size (default 10)",
    )
    parser.add_argument(
        "--log-keep", type=int, default=5, choices=range(1, 101), metavar="N", help="rotated files kept (default 5)"
    )
    parser.add_argument("--ros2", action="store_true", help="also be a ROS 2 node over Zenoh ([ros2], docs/ros2.md)")
    parser.add_argument(
        "--ros-namespace", metavar="NS", help="ROS 2 namespace, e.g. /p3dx1 (implies nothing without --ros2)"
    )
    parser.add_argument("--ros-domain", metavar="N", type=int, help="ROS_DOMAIN_ID for the ROS 2 keys")


async def _main(config: ServiceConfig, *, zenoh: bool) -> int:
    import asyncio
    import logging
    import signal
    import sys

    from p3dx_rt.services.runtime.robot_service import RobotService, ServiceFailure, tune_process

    log = logging.getLogger("p3dx_rt.run")
    tune_process()
    service = RobotService(config)
    blackbox = None
    if config.blackbox.enabled:
        from p3dx_rt.services.data.blackbox import BlackBox

        blackbox = BlackBox(config.blackbox, config.robot_id).attach(service)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGQUIT):
        loop.add_signal_handler(sig, _shutdown_on, service, sig)
    loop.add_signal_handler(signal.SIGUSR1, _log_status, service)
    handle: ZenohBridge | None = None
    if zenoh:
        from p3dx_rt.services.zenoh import bridge as zenoh_bridge

        try:
            handle = await zenoh_bridge.attach(service, config)
        except Exception as exc:  # noqa: BLE001 - a bad Zenoh config must not look like a crash
            print(f"p3dx-rt run: cannot start the Zenoh interface: {exc}", file=sys.stderr)
            return 2
    watch = None
    plan = handle.session_plan if handle is not None else None
    if handle is not None and plan is not None and plan.ros_style:
        watch = asyncio.create_task(_watch_router(handle, plan))
    ros2 = None
    if config.ros2.enabled:
        from p3dx_rt.services.ros2 import node as ros2_node

        ros2 = await ros2_node.attach(service, config, handle)
    run = asyncio.create_task(service.run())
    try:
        await run
    except ServiceFailure as exc:
        print(f"p3dx-rt run: {exc}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        if watch is not None:
            watch.cancel()
        if ros2 is not None:
            try:
                await asyncio.wait_for(ros2.aclose(), timeout=0.3)
            except Exception as exc:  # noqa: BLE001 - leaving anyway
                log.warning("ros2 shutdown: %r", exc)
        if handle is not None:
            try:
                await asyncio.wait_for(handle.aclose(), timeout=0.3)
            except Exception as exc:  # noqa: BLE001 - leaving anyway
                log.warning("zenoh shutdown: %r", exc)
        if blackbox is not None:
            await asyncio.to_thread(blackbox.close)
    fatal = handle.fatal if handle is not None else None
    if fatal:
        print(f"p3dx-rt run: {fatal}", file=sys.stderr)
        return EXIT_UNCLEAN
    return EXIT_OK if service.exit_clean is not False else EXIT_UNCLEAN


async def _watch_router(handle: ZenohBridge, plan: SessionPlan, *, first_s: float = 1.0, every_s: float = 2.0) -> None:
    """An rmw_zenoh-style session is useless to ROS nodes without a router: say so once when none
    answers after `first_s`, and say when one does (Zenoh keeps re-trying the connect endpoint)."""
    import asyncio
    import logging

    from p3dx_rt.services.zenoh import config as zc

    log = logging.getLogger("p3dx_rt.run")
    while handle.session is None:
        await asyncio.sleep(0.05)
    await asyncio.sleep(first_s)
    warned = False
    while True:
        session = handle.session
        routers = list(session.info.routers_zid()) if session is not None else []
        if routers:
            log.info("zenoh router %s reached: ROS 2 nodes on it see this robot", routers[0])
            return
        if not warned:
            log.warning("%s", zc.no_router_hint(plan.connect))
            warned = True
        await asyncio.sleep(every_s)


def _shutdown_on(service: RobotService, sig: signal.Signals) -> None:
    import logging

    logging.getLogger("p3dx_rt.run").info("%s: orderly stop", sig.name)
    service.request_shutdown()


def _log_status(service: RobotService) -> None:
    """SIGUSR1: one status line in the log (journal), the service goes on."""
    import json
    import logging

    try:
        st: dict[str, Any] = service.status()  # read as nested JSON
        brief: dict[str, object] = {k: st.get(k) for k in ("state", "owner", "battery_v", "failure")}
        brief["linked"] = st["connection"]["linked"]
        brief["loop"] = {k: st["loop"].get(k) for k in ("ticks", "misses", "lateness_p99_s") if k in st["loop"]}
        brief["fault"] = st["safety"]["fault"]
        logging.getLogger("p3dx_rt.run").warning("status: %s", json.dumps(brief, default=str))
    except Exception:  # noqa: BLE001 - a status dump must never hurt the service
        logging.getLogger("p3dx_rt.run").exception("status dump failed")


def ros2_overrides(args: argparse.Namespace) -> dict[str, object] | None:
    """`--ros2 [--ros-namespace NS] [--ros-domain N]` on top of the file's/env's [ros2] section."""
    if not args.ros2:
        return None
    from p3dx_rt.config import load_config

    base = load_config(args.config, use_default_path=True).ros2.model_dump()
    base["enabled"] = True
    if args.ros_namespace is not None:
        base["namespace"] = args.ros_namespace
    if args.ros_domain is not None:
        base["domain_id"] = args.ros_domain
    return base


def run(args: argparse.Namespace) -> int:
    import logging
    import sys

    from p3dx_rt.config import ConfigError, load_config

    try:
        ros2 = ros2_overrides(args)
        config = load_config(
            args.config,
            use_default_path=True,
            port=args.port,
            robot_id=args.robot_id,
            zenoh_config=args.zenoh_config,
            zenoh_listen=args.zenoh_listen,
            zenoh_connect=args.connect,
            log_level=args.log_level,
            ros2=ros2,
        )
    except ConfigError as e:
        print(f"p3dx-rt run: {e}", file=sys.stderr)
        return 2
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if args.log_file:
        from logging.handlers import RotatingFileHandler

        try:
            handlers.append(
                RotatingFileHandler(
                    args.log_file, maxBytes=int(args.log_max_mb * 1e6), backupCount=args.log_keep, encoding="utf-8"
                )
            )
        except OSError as e:
            print(f"p3dx-rt run: cannot write the log file {args.log_file}: {e.strerror or e}", file=sys.stderr)
            return EXIT_CONFIG
    logging.basicConfig(
        level=logging.getLevelNamesMapping()[config.log_level],
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        handlers=handlers,
    )
    from p3dx_rt.config import unknown_env

    for warning in unknown_env():
        logging.getLogger("p3dx_rt.run").warning("%s", warning)
    from p3dx_rt.services.runtime.loop_tools import loop_factory, run_loop

    try:
        loop_factory(config.loop.event_loop)  # uvloop asked for by name and missing: said before anything starts
    except ValueError as e:
        print(f"p3dx-rt run: {e}", file=sys.stderr)
        return EXIT_CONFIG
    return run_loop(_main(config, zenoh=not args.no_zenoh), config.loop.event_loop)


def _positive_mb(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected megabytes, got {text!r}") from None
    if not (0.01 <= v <= 10_000):
        raise argparse.ArgumentTypeError(f"must be within 0.01..10000 MB, got {v:g}")
    return v
