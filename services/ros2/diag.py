"""What `/diagnostics` says, and at which level: a pure function of a status snapshot.

Levels are diagnostic_msgs' (0 OK, 1 WARN, 2 ERROR, 3 STALE). The snapshot is taken on the loop
(cheap dict picks); the statuses are built on the output thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from p3dx_rt.config import ServiceConfig
    from p3dx_rt.state import RobotState

OK, WARN, ERROR, STALE = 0, 1, 2, 3
NOMINAL_SIP_HZ = 10.0


@dataclass(frozen=True)
class Snapshot:
    state: str
    linked: bool
    sip_age_s: float | None
    sip_hz: float | None
    loop: dict[str, Any]
    safety: dict[str, Any]
    battery_v: float | None
    battery_low_v: float
    motors_enabled: bool | None
    stall: bool
    bumpers: int
    estop_pressed: bool
    counters: dict[str, int] = field(default_factory=dict)
    last_refusal: str = ""
    owner: object = None

    @classmethod
    def take(
        cls,
        st: dict[str, Any],
        latest: RobotState | None,
        now: float,
        sips: list[float],
        counters: dict[str, int],
        last_refusal: str,
        config: ServiceConfig | None,
    ) -> Snapshot:
        recent = [t for t in sips if now - t <= 2.0]
        hz = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) >= 3 and recent[-1] > recent[0] else None
        conn = st.get("connection") or {}
        low = config.safety.battery_low_v if config is not None else 11.5
        bv = None if latest is None else latest.battery_v
        return cls(
            state=str(st.get("state", "UNKNOWN")),
            linked=bool(conn.get("linked", (st.get("safety") or {}).get("linked", False))),
            sip_age_s=conn.get("sip_age_s"),
            sip_hz=hz,
            loop=st.get("loop") or {},
            safety=st.get("safety") or {},
            battery_v=float(bv) if bv is not None and math.isfinite(bv) else None,
            battery_low_v=float(low),
            motors_enabled=None if latest is None else latest.motors_enabled,
            stall=latest is not None and latest.stalled,
            bumpers=0 if latest is None else latest.bumpers_front | (latest.bumpers_rear << 8),
            estop_pressed=latest is not None and latest.estop_pressed,
            counters=counters,
            last_refusal=last_refusal,
            owner=st.get("owner"),
        )


def _lateness_ms(loop: dict[str, Any]) -> float | None:
    p99 = (loop.get("wake_lateness") or {}).get("p99")
    return None if p99 is None else p99 * 1000.0


def statuses(s: Snapshot) -> list[tuple[int, str, str, dict[str, object]]]:
    out: list[tuple[int, str, str, dict[str, object]]] = []
    age = s.sip_age_s
    if not s.linked:
        out.append((ERROR, "link", "no link to the robot", {"state": s.state}))
    else:
        out.append((OK, "link", "linked", {"sip_age_s": "n/a" if age is None else round(age, 3)}))

    hz = s.sip_hz
    if hz is None:
        out.append((STALE if not s.linked else WARN, "sip rate", "no SIPs in the last 2 s", {}))
    else:
        lvl = OK if hz >= 0.8 * NOMINAL_SIP_HZ else WARN
        out.append((lvl, "sip rate", f"{hz:.1f} Hz", {"hz": hz, "nominal_hz": NOMINAL_SIP_HZ}))

    loop = s.loop
    misses = int(loop.get("misses") or 0)
    consec = int(loop.get("consecutive_misses") or 0)
    late = _lateness_ms(loop)
    lvl = ERROR if consec > 0 else (WARN if misses > 0 else OK)
    out.append(
        (
            lvl,
            "control loop",
            f"{misses} deadline misses ({consec} in a row)",
            {
                "misses": misses,
                "consecutive_misses": consec,
                "escalations": loop.get("escalations", 0),
                "wake_lateness_p99_ms": "n/a" if late is None else round(late, 3),
            },
        )
    )

    bv = s.battery_v
    if bv is None or bv <= 1.0:
        out.append((STALE, "battery", "no voltage reading", {}))
    else:
        lvl = ERROR if bv < s.battery_low_v - 0.5 else (WARN if bv < s.battery_low_v else OK)
        out.append((lvl, "battery", f"{bv:.2f} V", {"voltage": bv, "low_v": s.battery_low_v}))

    if s.stall:
        out.append((ERROR, "motors", "wheel stall", {"enabled": s.motors_enabled}))
    elif s.bumpers:
        out.append((WARN, "motors", f"bumper pressed (mask 0x{s.bumpers:04x})", {"enabled": s.motors_enabled}))
    else:
        out.append((OK, "motors", "enabled" if s.motors_enabled else "disabled", {"enabled": s.motors_enabled}))

    latched = bool(s.safety.get("estop_latched"))
    if latched or s.estop_pressed:
        why = "e-stop button pressed" if s.estop_pressed else f"e-stop latched ({s.safety.get('estop_source')})"
        out.append((ERROR, "e-stop", why, {"latched": latched, "button": s.estop_pressed}))
    else:
        out.append((OK, "e-stop", "clear", {"latched": False, "button": False}))

    state = s.state
    lvl = ERROR if state in ("FAULT", "ESTOP") else (WARN if state in ("CONNECTING", "UNKNOWN") else OK)
    owner = s.owner if isinstance(s.owner, dict) else None
    vals: dict[str, object] = {"state": state}
    if owner:
        vals.update({"owner": owner.get("name"), "owner_kind": owner.get("kind"), "owner_source": owner.get("source")})
    out.append((lvl, "service", state, vals))

    c = s.counters
    refused = sum(
        c.get(k, 0)
        for k in (
            "cmd_vel_refused_busy",
            "cmd_vel_refused_unarmed",
            "cmd_vel_refused_second_publisher",
            "cmd_vel_no_token",
        )
    )
    invalid = c.get("cmd_vel_invalid", 0)
    lvl = WARN if refused or invalid else OK
    keys = (
        "cmd_vel_received",
        "cmd_vel_accepted",
        "cmd_vel_refused_busy",
        "cmd_vel_refused_unarmed",
        "cmd_vel_refused_second_publisher",
        "cmd_vel_no_token",
        "cmd_vel_owner_lost",
        "cmd_vel_invalid",
        "cmd_vel_coalesced",
        "cmd_vel_idle_zero",
        "service_calls_refused",
        "service_calls_dropped",
        "published",
        "publish_errors",
        "dropped_outbound",
    )
    out.append(
        (
            lvl,
            "ros2 interface",
            f"{refused} cmd_vel refused, {invalid} invalid",
            {**{k: c.get(k, 0) for k in keys}, "last_refusal": s.last_refusal or "-"},
        )
    )
    return out
