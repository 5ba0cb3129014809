"""The recordings identification reads and the simulator writes for it: `simulate --record` JSONL
(a header, then one line per controller sample) and service recordings (MCAP or JSONL telemetry and
odometry), loaded into the arrays `p3dx_rt.identify` fits."""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any


class DataError(ValueError):
    """The file cannot be read as a recording; the message says what was expected."""


SIM_RECORD = "p3dx-rt/simulate"


def write_sim_record(
    result: Any, path: Path, *, noise_std_m_s: float = 0.0, seed: int | None = None, preset: str | None = None
) -> bool:
    """One JSONL file per `simulate` run: a header line, then one line per controller sample.

    On the torque plant, ``noise_std_m_s`` adds white noise to each recorded wheel speed (the torque
    plant has no sensor model, so this is where its "sensors" are); the arcos plant's own encoder
    noise is already in its state. Returns False (and says why on stderr) if the file cannot be written.
    """
    import numpy as np

    cfg = result.config
    s = result.series
    p = cfg.params
    n = int(s["t"].size)
    v = s["vx"] * np.cos(s["theta"]) + s["vy"] * np.sin(s["theta"])
    w = s["omega"].copy()
    if cfg.plant != "arcos" and noise_std_m_s > 0:
        rng = np.random.default_rng(seed)
        half = 0.5 * p.axle_distance_m
        vl = v - half * w + rng.normal(0.0, noise_std_m_s, n)
        vr = v + half * w + rng.normal(0.0, noise_std_m_s, n)
        v, w = 0.5 * (vl + vr), (vr - vl) / p.axle_distance_m

    def num(x: Any) -> float | None:
        x = float(x)
        return x if math.isfinite(x) else None

    header = {
        "record": SIM_RECORD,
        "version": 1,
        "plant": cfg.plant,
        "T": cfg.controller.T,
        "preset": preset,
        "params": p.model_dump(mode="json"),
        "mass": cfg.mass.model_dump(mode="json"),
        "noise_std_m_s": noise_std_m_s if cfg.plant != "arcos" else cfg.servo.speed_noise_std_m_s,
        "seed": seed,
        "samples": n,
    }
    try:
        with Path(path).open("w", encoding="utf-8") as fh:
            fh.write(json.dumps(header, separators=(",", ":")) + "\n")
            for k in range(n):
                row = {
                    "t": num(s["t"][k]),
                    "x": num(s["x"][k]),
                    "y": num(s["y"][k]),
                    "theta": num(s["theta"][k]),
                    "v": num(v[k]),
                    "omega": num(w[k]),
                    "u_A": num(s["u_A"][k]),
                    "u_P": num(s["u_P"][k]),
                    "v_cmd": num(s["v_cmd"][k]),
                    "omega_cmd": num(s["omega_cmd"][k]),
                    "alpha_hat": num(s["alpha_hat"][k]),
                    "pi_hat": num(s["pi_hat"][k]),
                    "mass_kg": num(s["mass"][k]),
                }
                fh.write(json.dumps(row, separators=(",", ":")) + "\n")
    except OSError as exc:
        print(f"p3dx-rt simulate: error: cannot write {path}: {exc.strerror or exc}", file=sys.stderr)
        return False
    return True


def _jsonl(path: Path) -> Iterator[tuple[int, Any]]:
    with path.open(encoding="utf-8", errors="replace") as fh:
        for i, line in enumerate(fh, 1):
            line = line.strip()
            if not line:
                continue
            try:
                yield i, json.loads(line)
            except ValueError:
                yield i, None


def _topic_kind(topic: str) -> str:
    """'p3dx/r1/telemetry' or 'telemetry' -> 'telemetry'."""
    return topic.rstrip("/").rsplit("/", 1)[-1]


def _mcap_messages(path: Path) -> Iterator[tuple[str, Any]]:
    """(kind, decoded JSON payload) for every JSON message of an MCAP file."""
    try:
        from mcap.reader import make_reader
    except ImportError:
        raise DataError("reading .mcap needs the `mcap` package (pip install mcap)") from None
    with path.open("rb") as fh:
        reader = make_reader(fh)
        try:
            for _schema, channel, message in reader.iter_messages():
                if channel.message_encoding != "json":
                    continue
                try:
                    yield _topic_kind(channel.topic), json.loads(message.data)
                except ValueError:
                    continue
        except Exception as exc:  # noqa: BLE001 - a truncated file: use what was read, say so
            if not isinstance(exc, DataError):
                print(
                    f"identify: warning: {path}: stopped reading at a damaged part ({type(exc).__name__}: {exc})",
                    file=sys.stderr,
                )


def load(path: Path) -> dict[str, Any]:
    """The data of a recording as plain lists: {"kind": "sim"|"service", ...}."""
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    if path.suffix == ".mcap":
        return _service_data(_mcap_messages(path), path)
    first = next(iter(_jsonl(path)), (0, None))[1]
    if isinstance(first, dict) and first.get("record") == SIM_RECORD:
        return _sim_data(path, first)

    def service_lines() -> Iterator[tuple[str, Any]]:
        for _i, rec in _jsonl(path):
            if isinstance(rec, dict) and isinstance(rec.get("payload"), dict):
                yield _topic_kind(str(rec.get("key", ""))), rec["payload"]

    return _service_data(service_lines(), path)


def _sim_data(path: Path, header: dict[str, Any]) -> dict[str, Any]:
    cols: dict[str, list[float]] = {
        k: [] for k in ("t", "v", "omega", "u_A", "u_P", "v_cmd", "omega_cmd", "alpha_hat", "pi_hat")
    }
    bad = 0
    for i, rec in _jsonl(path):
        if i == 1:
            continue
        if not isinstance(rec, dict):
            bad += 1
            continue
        for k, col in cols.items():
            x = rec.get(k)
            col.append(float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else math.nan)
    if bad:
        print(f"identify: warning: {path}: skipped {bad} unreadable line(s)", file=sys.stderr)
    return {"kind": "sim", "header": header, **cols}


def _service_data(messages: Iterator[tuple[str, Any]], path: Path) -> dict[str, Any]:
    cmd_t: list[float] = []
    cmd_v: list[float] = []
    cmd_w: list[float] = []
    tel_t: list[float] = []
    tel_v: list[float] = []
    tel_w: list[float] = []
    od_t: list[float] = []
    od_v: list[float] = []
    od_w: list[float] = []
    running: list[tuple[float, bool]] = []
    seen = 0

    def f(x: object) -> float | None:
        return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None

    for kind, d in messages:
        seen += 1
        if not isinstance(d, dict):
            continue
        t = f(d.get("t"))
        if t is None:
            continue
        if kind == "telemetry":
            running.append((t, d.get("state") == "RUNNING"))
            c = d.get("command")
            c = c if isinstance(c, dict) else {}
            v = f(c.get("v_mm_s"))
            w = f(c.get("omega_deg_s"))
            v = v / 1000.0 if v is not None else f(c.get("v_m_s"))
            w = math.radians(w) if w is not None else f(c.get("omega_rad_s"))
            if v is not None and w is not None:
                cmd_t.append(t)
                cmd_v.append(v if d.get("state") == "RUNNING" else 0.0)
                cmd_w.append(w if d.get("state") == "RUNNING" else 0.0)
            vel = d.get("velocity")
            vel = vel if isinstance(vel, dict) else {}
            mv, mw = f(vel.get("v")), f(vel.get("omega"))
            if mv is not None and mw is not None:
                tel_t.append(t)
                tel_v.append(mv)
                tel_w.append(mw)
        elif kind == "odom":
            v, w = f(d.get("v")), f(d.get("omega"))
            if v is not None and w is not None:
                od_t.append(t)
                od_v.append(v)
                od_w.append(w)
    if not cmd_t:
        raise DataError(
            f"{path}: no telemetry with set-points found ({seen} messages read); expected a "
            "`p3dx-rt client record` file (JSONL or MCAP) or a `p3dx-rt simulate --record` file"
        )
    use_odom = len(od_t) >= 20
    return {
        "kind": "service",
        "cmd_t": cmd_t,
        "cmd_v": cmd_v,
        "cmd_w": cmd_w,
        "meas_t": od_t if use_odom else tel_t,
        "meas_v": od_v if use_odom else tel_v,
        "meas_w": od_w if use_odom else tel_w,
        "measured_from": "odom" if use_odom else "telemetry",
        "running": running,
    }


def _running_mask(data: dict[str, Any]) -> tuple[list[float], list[float], list[float]]:
    """Measurements taken while the service was RUNNING (the set-points are only its own then)."""
    import numpy as np

    rt = np.array([t for t, _ in data["running"]])
    rr = np.array([r for _, r in data["running"]], dtype=bool)
    mt = np.asarray(data["meas_t"], dtype=float)
    if rt.size == 0:
        return data["meas_t"], data["meas_v"], data["meas_w"]
    k = np.clip(np.searchsorted(rt, mt, side="right") - 1, 0, rt.size - 1)
    keep = rr[k] & (mt >= rt[0])
    return (list(mt[keep]), list(np.asarray(data["meas_v"])[keep]), list(np.asarray(data["meas_w"])[keep]))
