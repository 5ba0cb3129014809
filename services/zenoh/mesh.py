"""A local Zenoh router mesh with robot services attached, for tests, benches and demos.

Three (or more) router processes peer with each other; each robot service (`p3dx-rt run
--port fake://`) is a client of its nearest router and lists the others after it, as
deploy/zenoh/mesh/ lays it out for a lab. With `secure=True` the deploy files themselves are used
(mutual TLS and the ACL, a test CA made with deploy/zenoh/make-test-ca.sh); otherwise plain TCP on
127.0.0.1 with random free ports. Processes are stopped by their own PIDs.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zenoh

from p3dx_rt.services.zenoh import config as zc
from p3dx_rt.services.zenoh.router import RouterProcess, free_port

__all__ = ["LocalMesh", "MESH_DIR"]

MESH_DIR = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "mesh"
_CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]


def _deploy_dir() -> Path:
    """deploy/zenoh/mesh next to the sources (a checkout), or an explicit P3DX_MESH_DIR."""
    return Path(os.environ.get("P3DX_MESH_DIR", MESH_DIR))


class LocalMesh:
    """Routers named `names`, each peering with all others; services attach with `start_service`."""

    def __init__(self, workdir: Path, names: Sequence[str] = ("a", "b", "c"), *, secure: bool = False) -> None:
        self.dir = Path(workdir)
        self.names = tuple(names)
        self.secure = secure
        self.ports = {n: free_port() for n in self.names}
        proto = "tls" if secure else "tcp"
        self.eps = {n: f"{proto}/127.0.0.1:{p}" for n, p in self.ports.items()}
        # mTLS peers dial the name the router certificate carries
        self.dial = {n: (f"tls/localhost:{p}" if secure else self.eps[n]) for n, p in self.ports.items()}
        self.routers: dict[str, RouterProcess] = {}
        self.services: dict[str, subprocess.Popen[str]] = {}
        if secure:
            deploy = _deploy_dir()
            subprocess.run(
                ["sh", str(deploy.parent / "make-test-ca.sh"), str(self.dir / "certs")],
                check=True,
                capture_output=True,
                timeout=60,
            )

    # ------------------------------------------------------------------ configs
    def router_file(self, name: str) -> Path:
        others = [self.dial[n] for n in self.names if n != name]
        if self.secure:
            cfg = zc.load_config(
                _deploy_dir() / f"router-{name}.json5", listen=[self.eps[name]], connect=others, files_dir=self.dir
            )
            text = str(cfg)
        else:
            text = json.dumps(
                {
                    "mode": "router",
                    "listen": {"endpoints": [self.eps[name]]},
                    "connect": {"endpoints": others},
                    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                }
            )
        path = self.dir / f"router-{name}.json5"
        path.write_text(text)
        return path

    def client_file(self, role: str, first: str, tag: str = "") -> Path:
        """A client config for `role` (robot, operator, viewer) whose nearest router is `first`."""
        order = [self.dial[first]] + [self.dial[n] for n in self.names if n != first]
        if self.secure:
            src = _deploy_dir() / ("robot-a.json5" if role == "robot" else f"{role}.json5")
            text = str(zc.load_config(src, connect=order, files_dir=self.dir))
        else:
            text = json.dumps(
                {
                    "mode": "client",
                    "connect": {"endpoints": order},
                    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                }
            )
        path = self.dir / f"{role}-{first}{tag}.json5"
        path.write_text(text)
        return path

    def session(self, role: str, first: str) -> zenoh.Session:
        import zenoh

        return zenoh.open(zenoh.Config.from_file(str(self.client_file(role, first, "-session"))))

    # ------------------------------------------------------------------ processes
    def start_routers(self) -> LocalMesh:
        for n in self.names:
            self.routers[n] = RouterProcess(config=str(self.router_file(n)), listen=[self.eps[n]], cwd=self.dir).start()
        return self

    def start_service(
        self, robot_id: str, router: str, *, period_s: float = 0.1, extra: Sequence[str] = (), name: str | None = None
    ) -> subprocess.Popen[str]:
        """`p3dx-rt run` for `robot_id` behind `router`; `name` (default: the id) names its log and entry."""
        name = name or robot_id
        env = {k: v for k, v in os.environ.items() if not k.startswith("P3DX_RT_")}
        env["P3DX_RT_LOOP__PERIOD_S"] = str(period_s)
        # the log goes to a file: a pipe nobody reads would fill and block the service
        with open(self.dir / f"{name}.log", "w") as log:
            proc = subprocess.Popen(
                [
                    *_CLI,
                    "run",
                    "--port",
                    "fake://",
                    "--robot-id",
                    robot_id,
                    "--zenoh-config",
                    str(self.client_file("robot", router, f"-{name}")),
                    *extra,
                ],
                stdout=subprocess.DEVNULL,
                stderr=log,
                text=True,
                env=env,
            )
        self.services[name] = proc
        return proc

    def log_of(self, name: str) -> str:
        return (self.dir / f"{name}.log").read_text(errors="replace")

    def kill_router(self, name: str) -> float:
        """SIGKILL one router (its PID only); returns `time.monotonic()` taken just before the signal.

        Time what the kill causes from that instant, not from this call's return: the routers' peers
        and clients see the link drop while this process is still waiting to reap the router, and
        under load they may have reacted (a robot stopped) before the wait returns.
        """
        proc = self.routers[name].proc
        t_sent = time.monotonic()
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            proc.wait(5)
        return t_sent

    def close(self) -> None:
        for p in self.services.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.services.values():
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        for r in self.routers.values():
            r.stop()

    def __enter__(self) -> LocalMesh:
        return self.start_routers()

    def __exit__(self, *_exc: object) -> None:
        self.close()
