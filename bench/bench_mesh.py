"""A fleet on a three-router mesh on this machine: fleet e-stop to the last robot, one hop vs two
router hops, failover after a router SIGKILL, and how many robots hold 0 deadline misses.

    python -m bench.bench_mesh [--robots 20] [--rounds 20] [--quick]

Times: the bench's put/query instant against the instant each robot's service recorded its own
transition (`state` samples carry the service's CLOCK_MONOTONIC, which every process on one Linux
machine shares). The service writes E_STOP on its link before it latches, so the ESTOP transition
time is the wire time to within the write call. Results: bench/results/mesh.json.
"""

from __future__ import annotations

import argparse
import json
import secrets
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from bench.common import figure, machine, pct, write_results
from p3dx_rt.services.remote.fleet import FLEET_ESTOP_KEY, alive_robots
from p3dx_rt.services.zenoh.mesh import LocalMesh

ROUTERS = ("a", "b", "c")


def _wait(pred: Any, timeout: float, step: float = 0.1) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = pred()
        if got:
            return got
        time.sleep(step)
    raise TimeoutError("condition not reached")


def _status(s: Any, rid: str = "*") -> dict[str, dict[str, Any]]:
    out = {}
    for r in s.get(f"p3dx/{rid}/status", timeout=3.0):
        if r.ok is not None:
            d = json.loads(r.ok.payload.to_bytes())
            out[d["robot_id"]] = d
    return out


_TOKENS: dict[tuple[str, str], tuple[str, Any]] = {}


def _principal(s: Any, rid: str) -> dict[str, Any]:
    """This session's owner token for `rid` (arm and reset need a live principal)."""
    k = (str(s.zid()), rid)
    if k not in _TOKENS:
        tag = secrets.token_hex(8)
        _TOKENS[k] = (tag, s.liveliness().declare_token(f"p3dx/{rid}/clients/bench-op/{tag}"))
    return {"owner": "bench-op", "tag": _TOKENS[k][0]}


def _query(s: Any, rid: str, cmd: str, body: dict[str, Any] | None = None) -> tuple[float, dict[str, Any]]:
    who = _principal(s, rid) if cmd in ("arm", "reset") else {}
    payload = json.dumps({"schema_version": 1, **who, **(body or {})}).encode()
    t0 = time.monotonic()
    for r in s.get(f"p3dx/{rid}/cmd/{cmd}", payload=payload, timeout=3.0):
        dt = time.monotonic() - t0
        if r.ok is not None:
            return dt, json.loads(r.ok.payload.to_bytes())
        return dt, {"error": r.err.payload.to_bytes().decode()}
    return time.monotonic() - t0, {"error": "no reply"}


class StateLog:
    """Every robot's transitions as (robot, state, service time)."""

    def __init__(self, s: Any) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[str, str, float]] = []
        self.sub = s.declare_subscriber("p3dx/*/state", self._on)

    def _on(self, sample: Any) -> None:
        try:
            d = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self.lock:
            self.items.append((str(d.get("robot_id")), str(d.get("state")), float(d.get("t", 0.0))))

    def since(self, t0: float, state: str) -> dict[str, float]:
        with self.lock:
            got: dict[str, float] = {}
            for rid, st, t in self.items:
                if st == state and t >= t0 and rid not in got:
                    got[rid] = t
            return got


def run(n_robots: int, rounds: int, soak_s: float) -> dict[str, Any]:
    res: dict[str, Any] = {"machine": machine(), "robots": n_robots, "routers": len(ROUTERS)}
    with tempfile.TemporaryDirectory() as tmp, LocalMesh(Path(tmp), ROUTERS) as mesh:
        ids = [f"m{i:02d}" for i in range(n_robots)]
        for i, rid in enumerate(ids):
            mesh.start_service(rid, ROUTERS[i % len(ROUTERS)])
        op = mesh.session("operator", "a")
        try:
            _wait(lambda: len(alive_robots(op, 1.0)) == n_robots, timeout=120, step=0.5)
            _wait(
                lambda: all(d.get("state") == "IDLE" for d in _status(op).values()) and len(_status(op)) == n_robots,
                timeout=60,
                step=0.5,
            )
            log = StateLog(op)
            # --- fleet size: misses over a quiet interval
            before = {r: d["loop"].get("misses", 0) for r, d in _status(op).items()}
            time.sleep(soak_s)
            after = {r: d["loop"].get("misses", 0) for r, d in _status(op).items()}
            res["soak_s"] = soak_s
            res["misses_per_robot"] = {r: after[r] - before.get(r, 0) for r in sorted(after)}
            res["robots_with_misses"] = sum(1 for v in res["misses_per_robot"].values() if v)
            # --- one hop (robot on a, like the operator) vs two hops (robot on b)
            one, two = ids[0], ids[1]
            hop: dict[str, list[float]] = {"one_hop_query_ms": [], "two_hop_query_ms": []}
            for _ in range(rounds):
                for key, rid in (("one_hop_query_ms", one), ("two_hop_query_ms", two)):
                    dt, _ = _query(op, rid, "arm")
                    hop[key].append(dt * 1e3)
                    _query(op, rid, "disarm")
            for key, vals in hop.items():
                res[key] = {"p50": pct(vals, 0.5), "p99": pct(vals, 0.99), "n": len(vals)}
            # single-robot e-stop one hop vs two hops, and the fleet e-stop to the last robot
            single: dict[str, list[float]] = {"one_hop_estop_ms": [], "two_hop_estop_ms": []}
            fleet_last: list[float] = []
            fleet_lost = 0
            for _ in range(rounds):
                for key, rid in (("one_hop_estop_ms", one), ("two_hop_estop_ms", two)):
                    t0 = time.monotonic()
                    op.put(f"p3dx/{rid}/cmd/estop", b'{"schema_version": 1, "source": "bench"}')
                    got = _wait(lambda rid=rid, t0=t0: log.since(t0, "ESTOP").get(rid), timeout=3, step=0.005)
                    single[key].append((got - t0) * 1e3)
                _reset_all(op, [one, two])
                t0 = time.monotonic()
                op.put(FLEET_ESTOP_KEY, b'{"schema_version": 1, "source": "bench fleet"}')
                try:
                    _wait(lambda t0=t0: len(log.since(t0, "ESTOP")) == n_robots, timeout=5, step=0.005)
                except TimeoutError:
                    fleet_lost += n_robots - len(log.since(t0, "ESTOP"))
                got = log.since(t0, "ESTOP")
                if got:
                    fleet_last.append((max(got.values()) - t0) * 1e3)
                _reset_all(op, ids)
            for key, vals in single.items():
                res[key] = {"p50": pct(vals, 0.5), "p99": pct(vals, 0.99), "n": len(vals)}
            res["fleet_estop_last_robot_ms"] = {
                "p50": pct(fleet_last, 0.5),
                "p99": pct(fleet_last, 0.99),
                "max": max(fleet_last) if fleet_last else None,
                "n": len(fleet_last),
                "lost": fleet_lost,
                "goal_p99_ms": 10.0,
            }
            # --- failover: drive a robot on router c from an operator on a, SIGKILL router c
            victim = ids[2]
            res["failover"] = _failover(mesh, op, log, victim, [r for r in ids if r != victim])
        finally:
            op.close()
    return res


def _reset_all(op: Any, ids: list[str]) -> None:
    for rid in ids:
        _wait(
            lambda rid=rid: (
                "error" not in _query(op, rid, "reset")[1] or _status(op, rid).get(rid, {}).get("state") == "IDLE"
            ),
            timeout=10,
            step=0.05,
        )


def _failover(mesh: LocalMesh, op: Any, log: StateLog, victim: str, others: list[str]) -> dict[str, Any]:
    """The victim runs a trajectory held by a lease; its router dies; when does it stop, when is it
    back, and does it move again by itself?"""
    import subprocess
    import sys

    misses_before = {r: d["loop"].get("misses", 0) for r, d in _status(op).items() if r in others}
    drive = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "p3dx_rt.services.cli",
            "client",
            "--robot",
            victim,
            "--owner",
            "bench-op",
            "--zenoh-config",
            str(mesh.client_file("operator", "a", "-drv")),
            "circle",
            "--radius",
            "0.5",
            "--omega",
            "0.3",
            "--duration",
            "30",
            "--quiet",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    out: dict[str, Any] = {}
    try:
        _wait(lambda: _status(op, victim).get(victim, {}).get("state") == "RUNNING", timeout=20, step=0.1)
        time.sleep(1.0)
        t_kill = time.monotonic()
        mesh.kill_router("c")
        # its state changes while it has no route reach nobody: read them from its own history later
        _wait(lambda: victim in alive_robots(op, 0.5), timeout=10, step=0.05)
        out["rerouted_after_kill_s"] = time.monotonic() - t_kill
        time.sleep(3.0)
        st = _status(op, victim).get(victim, {})
        hist = (st.get("service") or {}).get("history") or []
        after = [h for h in hist if float(h.get("t", 0.0)) >= t_kill]
        left = next((h for h in after if h.get("from") == "RUNNING"), None)
        out["stop_after_kill_s"] = None if left is None else float(left["t"]) - t_kill
        out["stop_reason"] = None if left is None else left.get("reason")
        out["resumed_by_itself"] = any(h.get("to") == "RUNNING" for h in after)
        out["state_after"] = st.get("state")
        out["stop_latch"] = (st.get("service") or {}).get("safety", {}).get("stop_latch")
        after = {r: d["loop"].get("misses", 0) for r, d in _status(op).items() if r in others}
        out["misses_on_other_routers"] = sum(after.get(r, 0) - misses_before.get(r, 0) for r in others)
        out["goal_reroute_s"] = 2.0
    finally:
        if drive.poll() is None:
            drive.terminate()
            drive.wait(10)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--soak", type=float, default=30.0, help="seconds of idle fleet for the misses count")
    ap.add_argument("--quick", action="store_true", help="6 robots, 5 rounds, 5 s (not written unless --write)")
    ap.add_argument("--write", action="store_true")
    a = ap.parse_args()
    if a.quick:
        a.robots, a.rounds, a.soak = 6, 5, 5.0
    res = run(a.robots, a.rounds, a.soak)
    print(json.dumps(res, indent=2))
    if not a.quick or a.write:
        write_results("mesh", _figures(res), {"detail": res})
    return 0


def _figures(r: dict[str, Any]) -> list[dict[str, Any]]:
    fo = r.get("failover", {})
    fe = r["fleet_estop_last_robot_ms"]
    return [
        figure("fleet e-stop put -> last robot's E_STOP, p99", "fleet", fe["p99"], "ms", "<= 10"),
        figure("fleet e-stop put -> last robot's E_STOP, p50", "fleet", fe["p50"], "ms"),
        figure("fleet e-stops not latched by every robot", "fleet", fe["lost"], "robots", "== 0"),
        figure("e-stop one router hop, p99", "hops", r["one_hop_estop_ms"]["p99"], "ms"),
        figure("e-stop two router hops, p99", "hops", r["two_hop_estop_ms"]["p99"], "ms"),
        figure("command query round trip one hop, p50", "hops", r["one_hop_query_ms"]["p50"], "ms"),
        figure("command query round trip two hops, p50", "hops", r["two_hop_query_ms"]["p50"], "ms"),
        figure("router SIGKILL -> driving robot stopped", "failover", fo.get("stop_after_kill_s"), "s"),
        figure(
            "router SIGKILL -> robot reachable via another router",
            "failover",
            fo.get("rerouted_after_kill_s"),
            "s",
            "<= 2",
        ),
        figure(
            "robot resumed motion by itself after the reroute",
            "failover",
            float(bool(fo.get("resumed_by_itself"))),
            "bool",
            "== 0",
        ),
        figure(
            "deadline misses on robots of the other routers during failover",
            "failover",
            fo.get("misses_on_other_routers"),
            "misses",
            "== 0",
        ),
        figure("robots on the mesh", "size", r["robots"], "robots", ">= 20"),
        figure(
            f"robots with deadline misses over {r['soak_s']:.0f} s", "size", r["robots_with_misses"], "robots", "== 0"
        ),
    ]


if __name__ == "__main__":
    raise SystemExit(main())
