"""Run a Zenoh router in a Python process (there is no separate zenohd in the wheel).

Why: a fleet (many robot services, operators, viewers) meets at one router; operators and viewers
are *clients* of it, because peers behind a router are not relayed to each other. The deploy
configs (`deploy/zenoh/router*.json5`) add authentication, ACLs and TLS.

    python -m p3dx_rt.services.zenoh.router [--listen tcp/127.0.0.1:7447] [--config FILE]

It prints `router ready <zid> <endpoints>` once listening and runs until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from p3dx_rt.services.zenoh.process_exit import leave


def open_router(
    config_path: str | None = None,
    listen: Sequence[str] = (),
    *,
    connect: Sequence[str] = (),
    gossip: bool = False,
):  # -> zenoh.Session
    """Open a router session from a file (its mode must be "router") or on the given endpoints.

    `gossip` (without a file): tell connected peers about each other and broker between them, as
    rmw_zenohd does; ROS 2 nodes (peers) find each other only this way.
    """
    import zenoh

    return zenoh.open(router_session_config(config_path, listen, connect=connect, gossip=gossip))


def router_session_config(
    config_path: str | None = None,
    listen: Sequence[str] = (),
    *,
    connect: Sequence[str] = (),
    gossip: bool = False,
):  # -> zenoh.Config
    """The config `open_router` opens (a separate step so its errors come before any socket)."""
    from p3dx_rt.services.zenoh import config as zc

    if config_path:
        cfg = zc.load_config(config_path, listen=list(listen) or None, connect=list(connect) or None)
        if zc._get(cfg, "mode") != "router":
            raise zc.ZenohConfigError(f'{config_path}: mode must be "router", not {zc._get(cfg, "mode")!r}')
        return cfg
    extra: dict[str, object] = {}
    if gossip:
        extra = {
            "scouting/gossip/enabled": True,
            "scouting/gossip/multihop": False,
            "routing/router/peers_failover_brokering": True,
        }
    cfg = zc.build_config("router", listen=list(listen) or [zc.DEFAULT_ENDPOINT], connect=connect, extra=extra)
    return cfg


def serve(session, endpoints: Sequence[str], stop: threading.Event | None = None) -> int:
    """Print the ready line and keep the router up until SIGTERM/SIGINT (or `stop`)."""
    stop = stop or threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print(f"router ready {session.zid()} {' '.join(endpoints)}", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (tests, fleets of local services)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class RouterProcess:
    """A router in a child process, for tests, the fleet demo and local deployments.

    `with RouterProcess(config="router.json5", cwd=deploy_dir, listen=[ep]) as r:` waits until
    the router printed its ready line and terminates it (by its own PID) on exit.
    """

    def __init__(
        self,
        *,
        listen: Sequence[str] = (),
        config: str | None = None,
        cwd: str | Path | None = None,
        ready_timeout_s: float = 10.0,
    ) -> None:
        self.listen = list(listen) or [f"tcp/127.0.0.1:{free_port()}"]
        self.config = config
        self.cwd = str(cwd) if cwd else None
        self.ready_timeout_s = ready_timeout_s
        self.proc: subprocess.Popen[str] | None = None
        self.zid: str | None = None

    @property
    def endpoint(self) -> str:
        return self.listen[0]

    def start(self) -> RouterProcess:
        cmd = [sys.executable, "-m", "p3dx_rt.services.zenoh.router"]
        if self.config:
            cmd += ["--config", self.config]
        for ep in self.listen:
            cmd += ["--listen", ep]
        self.proc = subprocess.Popen(
            cmd, cwd=self.cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ)
        )
        deadline = time.monotonic() + self.ready_timeout_s
        assert self.proc.stdout is not None
        line = ""
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if line.startswith("router ready"):
                self.zid = line.split()[2]
                return self
            if not line and self.proc.poll() is not None:
                break
        err = self.proc.stderr.read() if self.proc.poll() is not None and self.proc.stderr else ""
        self.stop()
        raise RuntimeError(f"router did not start: {line.strip()} {err.strip()}")

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        for f in (self.proc.stdout, self.proc.stderr):
            if f:
                f.close()
        self.proc = None

    def __enter__(self) -> RouterProcess:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m p3dx_rt.services.zenoh.router", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--config", help='Zenoh JSON5 config with mode: "router"')
    parser.add_argument("--listen", action="append", default=[], help="endpoint (repeatable), overrides the file's")
    args = parser.parse_args(argv)

    from p3dx_rt.services.zenoh import config as zc

    try:
        session = open_router(args.config, args.listen)
    except Exception as exc:
        print(f"router: cannot start: {exc}", file=sys.stderr)
        return 1
    eps = args.listen or (zc.endpoints(zc.load_config(args.config)) if args.config else [zc.DEFAULT_ENDPOINT])
    return serve(session, eps)


if __name__ == "__main__":
    leave(main())
