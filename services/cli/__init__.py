"""`p3dx-rt` command line: one subcommand per module, imported only when it is used.

Each subcommand module exposes `add_arguments(parser)` and `run(args) -> int`, and keeps
heavy imports (numpy, matplotlib, zenoh) inside `run` so that `p3dx-rt --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
from collections.abc import Sequence

from p3dx_rt.services.zenoh.process_exit import leave

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "fake-robot": ("p3dx_rt.services.cli.cmd_fake_robot", "run the fake P3-DX (ARCOS server) over TCP or a pty"),
    "simulate": ("p3dx_rt.services.cli.cmd_simulate", "offline closed-loop simulation of the controller"),
    "plan": ("p3dx_rt.services.cli.cmd_plan", "preview a trajectory's plan: segments, duration, limits that bind"),
    "run": ("p3dx_rt.services.cli.cmd_run", "run the robot service"),
    "config": ("p3dx_rt.services.cli.cmd_config", "check or print the service configuration"),
    "client": ("p3dx_rt.services.cli.cmd_client", "remote client over Zenoh"),
    "schema": ("p3dx_rt.services.cli.cmd_schema", "print the JSON Schemas of every Zenoh payload"),
    "demo": ("p3dx_rt.services.cli.cmd_demo", "the README's demo on the fake robot"),
    "replay": ("p3dx_rt.services.cli.cmd_replay", "republish a recording (MCAP/JSONL) on Zenoh at its recorded timing"),
    "view": ("p3dx_rt.services.cli.cmd_view", "live Foxglove view of a robot (WebSocket server fed from Zenoh)"),
    "identify": ("p3dx_rt.services.cli.cmd_identify", "fit the torque model or the ARCOS servo to a recording"),
    "calibrate": (
        "p3dx_rt.services.cli.cmd_calibrate",
        "odometry calibration (UMBmark), driven through the robot service",
    ),
    "ros2": ("p3dx_rt.services.cli.cmd_ros2", "ROS 2 interface: the keys and types a config would use"),
    "demo-room": ("p3dx_rt.services.cli.cmd_demo_room", "the collision guard demo: the fake robot in a room"),
    "router": ("p3dx_rt.services.cli.cmd_router", "a Zenoh router for ROS 2 nodes and p3dx-rt (rmw_zenohd's part)"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole parser; with `only`, just that subcommand's module is imported and the others
    are listed by name and help line (what `main` needs: a process that runs one command
    should not pay for importing all of them, the SDK and numpy included)."""
    parser = argparse.ArgumentParser(prog="p3dx-rt", description="Pioneer 3-DX real-time driver service")
    from p3dx_rt import __version__

    parser.add_argument("--version", action="version", version=f"p3dx-rt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (mod, helptext) in SUBCOMMANDS.items():
        if only is not None and name != only:
            sub.add_parser(name, help=helptext)
            continue
        module = importlib.import_module(mod)
        p = sub.add_parser(name, help=helptext, description=_description(module.__doc__, helptext))
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _command_of(argv: Sequence[str]) -> str:
    """The subcommand `argv` names: its first word that is not an option (the top level has
    only flags), or "" when there is none."""
    return next((a for a in argv if not a.startswith("-")), "")


def _description(doc: str | None, helptext: str) -> str:
    """A subcommand's `--help` text: the first paragraph of its module docstring, whole (a first
    line alone can stop mid-sentence)."""
    first = (doc or helptext).strip().split("\n\n", 1)[0]
    return " ".join(first.split())


#: exit status after the reader of stdout went away (`p3dx-rt schema | head -1`): what a shell
#: reports for a process ended by SIGPIPE (128 + 13)
EXIT_BROKEN_PIPE = 141


def main(argv: Sequence[str] | None = None) -> int:
    try:
        words = list(sys.argv[1:] if argv is None else argv)
        parser = build_parser(only=_command_of(words))
        args = parser.parse_args(words)
        if not vars(args).get("_run"):  # no subcommand given: no subparser set it
            parser.print_help()
            return 2
        try:
            status = int(args._run(args) or 0)
        except KeyboardInterrupt:
            return 130
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit flush
        return status
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_BROKEN_PIPE


def _quiet_stdout() -> None:
    """The reader closed the pipe: point stdout at /dev/null so Python's exit flush writes
    nowhere instead of printing a second BrokenPipeError."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # stdout already closed or not a real file: nothing to quiet
        pass


def interruptible() -> None:
    """Ctrl-C and `kill -INT` stop every command, however it was started.

    A shell starts a background job (`cmd &` in a script, a test runner started that way) with
    SIGINT ignored, and Python then never raises KeyboardInterrupt: a `client vel` or a
    `calibrate` run would keep the robot moving through the signal meant to stop it. Stopping is
    the safe direction, so an inherited "ignore" is replaced by Python's usual handler."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def entry() -> None:
    """The `p3dx-rt` executable: SIGINT stops it (`interruptible`), `main`, then leave without
    the interpreter's finalization (`zenoh.process_exit` says why), with the command's own code."""
    interruptible()
    leave(main())


if __name__ == "__main__":
    entry()
