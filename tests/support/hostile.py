"""Hostile input cases: malformed Zenoh command payloads (mutations of valid ones for every
command endpoint: wrong types, NaN/inf, huge numbers, deep nesting, oversize, wrong schema version,
unknown trajectory types, out-of-limit values, unknown and missing fields, bad owner ids, non-JSON),
the phases that send them through the schema layer and as real Zenoh queries to the real bridge of
an armed service, and mutations of an ARCOS stream captured from the fake robot through the parser
(reusing `arcos_fuzz`). `tests/test_hostile_input.py` runs them CI-sized; `bench/bench_hostile.py`
runs 10^4 payloads and 10^6 stream mutations.
"""

from __future__ import annotations

import asyncio
import json
import random
import time
import traceback
from collections import Counter
from typing import Any

from p3dx_rt import schemas as SCH

OWNER = "hostile-op"
COMMANDS = ("trajectory", "start", "teleop", "arm", "disarm", "stop", "reset", "heartbeat")
KINDS = (
    "wrong_type",
    "nan_inf",
    "huge",
    "out_of_limit",
    "deep_nesting",
    "oversize",
    "schema_version",
    "unknown_trajectory",
    "extra_field",
    "missing_field",
    "bad_owner",
    "not_json",
    "duplicate_key",
)


# ---------------------------------------------------------------------------------------------
# valid payloads and their mutations


def _trajectory(rnd: random.Random) -> dict[str, Any]:
    return rnd.choice(
        [
            {
                "type": "circle",
                "center_x": 0.0,
                "center_y": 1.0,
                "radius": 1.0,
                "omega": 0.2,
                "direction": "ccw",
                "phase": -1.5,
            },
            {"type": "line", "start_x": 0.0, "start_y": 0.0, "heading": 0.0, "speed": 0.2, "length": 1.0},
            {"type": "figure8", "shape": "gerono", "size": 1.0, "period": 60.0},
            {"type": "waypoints", "points": [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]], "speed": 0.3, "accel": 0.3},
            {"type": "velocity", "v": 0.1, "omega": 0.1, "duration": 5.0},
        ]
    )


def valid_payload(command: str, rnd: random.Random) -> dict[str, Any]:
    if command in ("trajectory", "start"):
        return {"schema_version": 1, "owner": OWNER, "trajectory": _trajectory(rnd)}
    if command == "teleop":
        return {"schema_version": 1, "owner": OWNER, "v_m_s": 0.1, "omega_rad_s": 0.1, "seq": 1}
    if command == "heartbeat":
        return {"schema_version": 1, "owner": OWNER, "lease": "0" * 32, "seq": 1}
    return {"schema_version": 1, "owner": OWNER}


def model_for(command: str) -> type[Any]:
    if command in ("trajectory", "start"):
        m = SCH.trajectory_command_model()
        assert m is not None
        return m
    return {"teleop": SCH.TeleopCommand, "heartbeat": SCH.HeartbeatCommand}.get(command, SCH.SimpleCommand)


#: keys a payload cannot do without (removing an optional one would leave it valid)
REQUIRED = {"schema_version", "owner", "trajectory", "type", "points", "v_m_s", "omega_rad_s", "lease"}


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, prefix + (i,))
    return out


def _get(node: Any, path: tuple[Any, ...]) -> Any:
    for p in path:
        node = node[p]
    return node


def _set(node: Any, path: tuple[Any, ...], value: Any) -> None:
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value


class _Raw:
    """A JSON fragment inserted verbatim (NaN, 1e400, deep nesting) by `_dumps`."""

    def __init__(self, text: str) -> None:
        self.text = text


def _dumps(obj: Any) -> str:
    if isinstance(obj, _Raw):
        return obj.text
    if isinstance(obj, dict):
        return "{" + ",".join(f"{json.dumps(str(k))}:{_dumps(v)}" for k, v in obj.items()) + "}"
    if isinstance(obj, list):
        return "[" + ",".join(_dumps(v) for v in obj) + "]"
    return json.dumps(obj)


def _numeric_paths(p: dict[str, Any]) -> list[tuple[Any, ...]]:
    return [
        q
        for q in _paths(p)
        if q and isinstance(_get(p, q), (int, float)) and not isinstance(_get(p, q), bool) and q[-1] != "schema_version"
    ]


def mutate(command: str, rnd: random.Random, kind: str | None = None) -> tuple[str, bytes]:
    """One hostile payload for ``command``: (kind, bytes). Every kind is invalid by construction."""
    p = valid_payload(command, rnd)
    kind = kind or rnd.choice(KINDS)
    nums = _numeric_paths(p)
    strs = [q for q in _paths(p) if q and isinstance(_get(p, q), str) and q[-1] != "type"]
    objs = [q for q in _paths(p) if isinstance(_get(p, q), dict)]
    if kind in ("nan_inf", "huge", "out_of_limit", "wrong_type") and not nums and kind != "wrong_type":
        kind = "schema_version"
    if kind == "wrong_type":
        targets = nums + strs + [q for q in _paths(p) if q and isinstance(_get(p, q), (dict, list))]
        q = rnd.choice(targets)
        v = _get(p, q)
        if isinstance(v, (int, float)):
            choices: list[Any] = [str(v), True, False, [v], {"v": v}, "fast", "0x10"]
        elif isinstance(v, str):
            choices = [5, 1.5, True, [v], {"s": v}]
        else:
            choices = ["x", 3, True]
        _set(p, q, rnd.choice(choices))
    elif kind == "nan_inf":
        _set(p, rnd.choice(nums), _Raw(rnd.choice(["NaN", "Infinity", "-Infinity", "1e400", "-1e400"])))
    elif kind == "huge":
        _set(
            p,
            rnd.choice(nums),
            _Raw(rnd.choice(["1e308", "-1e308", "1" + "0" * 400, "-" + "9" * 50, "18446744073709551616", "1e999999"])),
        )
    elif kind == "out_of_limit":
        special = []
        if command == "teleop":
            special = [("v_m_s", 2.5), ("v_m_s", -7.0), ("omega_rad_s", 6.5)]
        traj = p.get("trajectory", {})
        t = traj.get("type")
        if t == "circle":
            special = [("radius", -1.0), ("radius", 0.0), ("omega", 0.0), ("radius", 100.0)]
        elif t == "waypoints":
            special = [
                ("points", [[0.0, 0.0]]),
                ("points", [[float(i), 0.0] for i in range(1001)]),
                ("speed", 0.0),
                ("accel", -1.0),
            ]
        elif t == "figure8":
            special = [("period", 0.1), ("size", 0.0)]
        elif t == "velocity":
            special = [("v", 9.0), ("omega", -11.0), ("duration", 0.0)]
        elif t == "line":
            special = [("speed", -0.1), ("length", 0.0), ("length", 1e6)]
        if special and rnd.random() < 0.6:
            key, val = rnd.choice(special)
            (p if command == "teleop" else traj)[key] = val
        else:
            _set(p, rnd.choice(nums), rnd.choice([1e8, -1e8, 2**60, -(2**60)]))
    elif kind == "deep_nesting":
        depth = rnd.choice([64, 200, 1000, 5000, 20000])
        nest = _Raw("[" * depth + "]" * depth) if rnd.random() < 0.5 else _Raw('{"a":' * depth + "1" + "}" * depth)
        if rnd.random() < 0.5 and nums:
            _set(p, rnd.choice(nums), nest)
        else:
            _get(p, rnd.choice(objs))["nested"] = nest
    elif kind == "oversize":
        limit = min(getattr(model_for(command), "max_bytes", SCH.MAX_PAYLOAD_BYTES), SCH.MAX_PAYLOAD_BYTES)
        size = rnd.choice([limit + 1, limit + 100, 2 * limit, 1_000_000])
        if rnd.random() < 0.5:
            body = _dumps(p)
            return kind, (body + " " * max(0, size - len(body))).encode()
        p["pad"] = "x" * size
    elif kind == "schema_version":
        v = rnd.choice([0, 2, -1, 99, "1", "v1", 1.5, None, [1], {"v": 1}, 2**70, "missing"])
        if v == "missing":
            del p["schema_version"]
        else:
            p["schema_version"] = v
    elif kind == "unknown_trajectory":
        if "trajectory" in p:
            v = rnd.choice(["spiral", "CIRCLE", "", "circle ", 7, None, "missing", "__proto__"])
            if v == "missing":
                del p["trajectory"]["type"]
            else:
                p["trajectory"]["type"] = v
        else:
            p["trajectory"] = {"type": "spiral"}  # a field these commands do not have
    elif kind == "extra_field":
        obj = _get(p, rnd.choice(objs))
        names = [
            n
            for n in ("extra", "__class__", "Owner", "schema_Version", "Type", "speed_override", "x" * 300)
            if n not in obj
        ]
        obj[rnd.choice(names)] = rnd.choice([1, "x", None, [], {}])
    elif kind == "missing_field":
        req = [
            q
            for q in _paths(p)
            if q
            and q[-1] in REQUIRED
            and not (q[-1] == "owner" and command in ("arm", "disarm", "stop", "reset", "trajectory", "start"))
        ]
        if not req:
            return mutate(command, rnd, "schema_version")
        q = rnd.choice(req)
        del _get(p, q[:-1])[q[-1]]
    elif kind == "bad_owner":
        p["owner"] = rnd.choice(
            ["a/b", "*", "**", "$*", "", "x" * 65, "../x", "a b", "\u00f6lf", "-lead", "owner\n", "a?b", "a#b"]
        )
    elif kind == "not_json":
        body = _dumps(p)
        choice = rnd.randrange(9)
        if choice == 0:
            return kind, rnd.randbytes(rnd.randint(1, 200))
        if choice == 1:
            return kind, body[: rnd.randint(1, max(1, len(body) - 1))].encode()
        if choice == 2:
            return kind, rnd.choice([b"[]", b"1", b'"x"', b"null", b"true", b"[{}]"])
        if choice == 3:
            return kind, b"\xff\xfe" + body.encode("utf-16-le")
        if choice == 4:
            return kind, body.replace('"', "'").encode()
        if choice == 5:
            return kind, ("// comment\n" + body).encode()
        if choice == 6:
            return kind, rnd.choice([b"", b"   ", b"\n\t"])
        if choice == 7:
            return kind, body.encode()[:-1] + b"\x00}"
        return kind, (body + body).encode()
    elif kind == "duplicate_key":
        body = _dumps(p)
        bad = rnd.choice(['"schema_version":2', '"owner":"a/b"', '"schema_version":"x"'])
        return kind, (body[:-1] + "," + bad + "}").encode()
    return kind, _dumps(p).encode()


def generate(n: int, seed: int) -> list[tuple[str, str, bytes]]:
    """n hostile payloads: (command, kind, bytes), kinds spread evenly."""
    rnd = random.Random(seed)
    out = []
    for i in range(n):
        command = COMMANDS[i % len(COMMANDS)]
        kind = KINDS[(i // len(COMMANDS)) % len(KINDS)]
        k, data = mutate(command, rnd, kind)
        out.append((command, k, data))
    return out


# ---------------------------------------------------------------------------------------------
# 1a. schema layer


def schema_phase(payloads: list[tuple[str, str, bytes]], *, strict: bool = False) -> dict[str, Any]:
    """Every payload through parse_payload: crashes (not PayloadError), accepted ones per kind.

    ``strict=True`` shows the effect of validating nested trajectory models strictly too
    (the change this bench proposes for `schemas.parse_payload`)."""
    crashes: list[str] = []
    accepted: Counter[str] = Counter()
    samples: list[str] = []
    t0 = time.perf_counter()
    for command, kind, data in payloads:
        model = model_for(command)
        try:
            if strict:
                _strict_parse(model, data)
            else:
                SCH.parse_payload(model, data)
        except SCH.PayloadError:
            continue
        except Exception:  # noqa: BLE001 - the point
            crashes.append(f"{command}/{kind}: {traceback.format_exc(limit=2)}")
            continue
        accepted[kind] += 1
        if len(samples) < 8:
            samples.append(f"cmd/{command} [{kind}]: {data[:200]!r}")
    return {
        "payloads": len(payloads),
        "crashes": len(crashes),
        "crash_samples": crashes[:3],
        "accepted": sum(accepted.values()),
        "accepted_by_kind": dict(accepted),
        "accepted_samples": samples,
        "seconds": time.perf_counter() - t0,
    }


def _strict_parse(model: type[Any], data: bytes) -> Any:
    from pydantic import ValidationError

    limit = min(getattr(model, "max_bytes", SCH.MAX_PAYLOAD_BYTES), SCH.MAX_PAYLOAD_BYTES)
    if len(data) > limit or not data.strip():
        raise SCH.PayloadError("size")
    try:
        return model.model_validate_json(data, strict=True)
    except ValidationError:
        raise SCH.PayloadError("invalid") from None


# ---------------------------------------------------------------------------------------------
# 1b. through the real bridge


async def zenoh_phase(
    payloads: list[tuple[str, str, bytes]], *, put_fraction: float = 0.1, seed: int = 9
) -> dict[str, Any]:
    """Send the payloads as queries (and some puts) to the real bridge of an armed service."""
    import zenoh

    from p3dx_rt.arcos.commands import Cmd
    from p3dx_rt.services.zenoh import config as zc

    from .fault_procs import ZenohFront
    from .fault_rig import Rig, S, wait_until

    rnd = random.Random(seed)
    res: dict[str, Any] = {
        "sent": 0,
        "queries": 0,
        "puts": 0,
        "error_replies": 0,
        "ok_replies": 0,
        "unanswered": 0,
        "state_changes": 0,
        "state_change_samples": [],
        "ok_samples": [],
        "crashes": 0,
    }
    async with Rig(front="tcp", seed=seed) as rig:
        svc = rig.service
        async with ZenohFront(rig, robot_id="hostilebot") as zf:
            svc.arm()
            await wait_until(lambda: rig.robot.motors_enabled, 2.0)
            assert svc.state is S.READY
            session = await asyncio.to_thread(zenoh.open, zc.client_config([zf.endpoint]))
            token = session.liveliness().declare_token(f"p3dx/{zf.robot_id}/clients/{OWNER}")
            # the bridge has seen the token: only validation is left
            assert await wait_until(lambda: OWNER in zf.bridge.owners, 5.0), "the bridge never saw the token"
            n_cmd = len(rig.robot.received_commands)
            hist0 = len(svc.safety.history)
            ok0 = zf.bridge.counters["commands_ok"]
            loop = asyncio.get_running_loop()
            changes: list[str] = []

            def put_back() -> None:
                # an accepted hostile payload moved the service: bring it back to READY
                try:
                    if svc.state is S.RUNNING:
                        svc.stop()
                    elif svc.state is S.IDLE:
                        svc.arm()
                except Exception:  # noqa: BLE001 - retried
                    pass

            def sender() -> None:
                prefix = f"p3dx/{zf.robot_id}/cmd"
                hist = hist0
                for command, kind, data in payloads:
                    key = f"{prefix}/{command}"
                    if rnd.random() < put_fraction:
                        session.put(key, data)
                        res["puts"] += 1
                        time.sleep(0.002)
                    else:
                        res["queries"] += 1
                        replies = list(session.get(key, payload=data, timeout=5.0))
                        if not replies:
                            res["unanswered"] += 1
                        for r in replies:
                            if r.ok is not None:
                                res["ok_replies"] += 1
                                if len(res["ok_samples"]) < 5:
                                    res["ok_samples"].append(f"cmd/{command} [{kind}]: {data[:160]!r}")
                            else:
                                res["error_replies"] += 1
                    res["sent"] += 1
                    if svc.state is not S.READY or len(svc.safety.history) != hist:
                        changes.append(f"cmd/{command} [{kind}] -> {svc.state.value}: {data[:160]!r}")
                        t_end = time.monotonic() + 6.0
                        while svc.state is not S.READY and time.monotonic() < t_end:
                            loop.call_soon_threadsafe(put_back)
                            time.sleep(0.3)
                        hist = len(svc.safety.history)

            t0 = time.perf_counter()
            await asyncio.to_thread(sender)
            await asyncio.sleep(0.3)  # puts still in flight are processed
            res["seconds"] = time.perf_counter() - t0
            res["state_changes"] = len(changes) + (0 if svc.state is S.READY else 1)
            res["state_change_samples"] = changes[:5]
            res["final_state"] = svc.state.value
            res["transitions"] = len(svc.safety.history) - hist0
            res["commands_ok_delta"] = zf.bridge.counters["commands_ok"] - ok0
            res["payload_errors"] = zf.bridge.counters["payload_errors"]
            res["motion_on_wire"] = sum(
                1
                for _, c in list(rig.robot.received_commands)[n_cmd:]
                if c.cmd in (Cmd.VEL, Cmd.RVEL, Cmd.VEL2) and c.int_arg
            )
            res["crashes"] = int(rig.crashed) + len(rig.loop_errors)
            res["service_alive"] = not svc_task_done(rig)
            token.undeclare()
            await asyncio.to_thread(session.close)
    return res


def svc_task_done(rig: Any) -> bool:
    return bool(rig.task.done())


# ---------------------------------------------------------------------------------------------
# 2. parser fuzz on captured streams


async def capture_stream(seconds: float = 8.0, seed: int = 10) -> bytes:
    """Real robot->host bytes (sync echoes, CONFIG, SIPs with sonar) while the service tracks a circle."""
    from .fault_rig import Rig

    async with Rig(front="tcp", seed=seed, capture=True) as rig:
        await rig.start_circle()
        await asyncio.sleep(seconds)
        return bytes(rig.link.captured_rx or b"")


def captured_corpus(stream: bytes, seed: int = 11, n: int = 400) -> list[bytes]:
    """Windows of the captured stream: packet-aligned runs of 1..6 packets and raw random slices."""
    from p3dx_rt.arcos.framing import StreamParser

    rnd = random.Random(seed)
    starts = [i for i in range(len(stream) - 1) if stream[i] == 0xFA and stream[i + 1] == 0xFB]
    frames = StreamParser(known_types=None).feed(stream)
    corpus: list[bytes] = []
    for _ in range(n):
        if rnd.random() < 0.7 and len(starts) > 7:
            a = rnd.randrange(len(starts) - 7)
            b = a + rnd.randint(1, 6)
            corpus.append(stream[starts[a] : starts[b]])
        else:
            a = rnd.randrange(max(1, len(stream) - 600))
            corpus.append(stream[a : a + rnd.randint(1, 600)])
    return [c for c in corpus if c] + [stream[:4000]] if frames else corpus


def fuzz_captured(corpus: list[bytes], n: int, seed: int = 12) -> dict[str, Any]:
    """fuzz_parser's mutators, chunked feeding and reference oracle, on the captured corpus."""
    from p3dx_rt.arcos.framing import StreamParser
    from p3dx_rt.arcos.units import Odometry, units_for_subclass

    from . import arcos_fuzz as FP

    rnd = random.Random(seed)
    odo = Odometry(units_for_subclass("p3dx-sh"))
    exceptions: list[str] = []
    mismatches = 0
    frames_total = 0
    kinds: Counter[str] = Counter()
    t0 = time.perf_counter()
    for _ in range(n):
        kind, data = FP.make_input(rnd, corpus)
        kinds[kind] += 1
        parser = StreamParser()
        try:
            frames = []
            i = 0
            while i < len(data):
                step = rnd.choice((1, 3, 8, 64, 512))
                frames += parser.feed(data[i : i + step])
                i += step
            frames += parser.flush()
            frames_total += len(frames)
            want = [f for f in FP.reference_parse(data)]
            got = [(f.type, f.data) for f in frames]
            # the client's parser knows the robot packet types; the oracle knows none, so compare
            # only frames of known types
            from p3dx_rt.arcos.framing import ROBOT_PACKET_TYPES

            if got != [w for w in want if w[0] in ROBOT_PACKET_TYPES] and got != want:
                mismatches += 1
            for fr in frames:
                if FP._decode_frame(fr, odo):
                    mismatches += 1
        except Exception:  # noqa: BLE001
            exceptions.append(traceback.format_exc(limit=3))
    return {
        "inputs": n,
        "exceptions": len(exceptions),
        "exception_samples": exceptions[:3],
        "mismatches": mismatches,
        "frames": frames_total,
        "seconds": time.perf_counter() - t0,
        "corpus_size": len(corpus),
        "kinds": dict(kinds),
    }


def checksum_escapes(stream: bytes, trials_per_k: int, seed: int = 13) -> dict[str, Any]:
    """How often does a SIP with k random byte errors still pass framing + checksum (a forged SIP)?

    The ARCOS checksum is a 16-bit sum of big-endian words: one changed byte is always caught,
    but two changes that cancel (+d and -d in bytes of the same parity) are not."""
    from p3dx_rt.arcos.framing import StreamParser
    from p3dx_rt.arcos.packets import SIP_TYPES

    rnd = random.Random(seed)
    frames = [f for f in _split_packets(stream) if len(f) > 6 and f[3] in SIP_TYPES]
    out: dict[str, Any] = {"sip_frames": len(frames)}
    if not frames:
        return out
    for k in (1, 2, 3, 4):
        escapes = 0
        for _ in range(trials_per_k):
            orig = rnd.choice(frames)
            buf = bytearray(orig)
            for i in rnd.sample(range(2, len(buf)), k):
                buf[i] = (buf[i] + rnd.randrange(1, 256)) & 0xFF
            p = StreamParser()
            got = p.feed(bytes(buf)) + p.flush()
            if any(f.type in SIP_TYPES and f.body() != orig[3:-2] for f in got):
                escapes += 1
        out[f"k{k}"] = {"trials": trials_per_k, "escapes": escapes, "rate": escapes / trials_per_k}
    return out


def _split_packets(stream: bytes) -> list[bytes]:
    """Whole valid packets (header..checksum) of a clean stream, as bytes."""
    from p3dx_rt.arcos.framing import StreamParser, frame

    return [frame(f.body()) for f in StreamParser(known_types=None).feed(stream)]


# ---------------------------------------------------------------------------------------------
