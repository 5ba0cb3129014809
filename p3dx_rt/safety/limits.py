"""The envelope every command passes (limits, timeouts, the velocity limiter), motion leases and counters."""

from __future__ import annotations

import hmac
import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    """Envelope for every command that leaves the service (SI units), and the rules to move at all."""

    max_speed_m_s: float = 0.75
    max_accel_m_s2: float = 1.0
    max_turn_rate_rad_s: float = math.radians(100.0)
    max_turn_accel_rad_s2: float = math.radians(300.0)
    # |v| and |omega| below these count as "at rest" (reset and STOPPING -> READY use them).
    rest_speed_m_s: float = 0.01
    rest_turn_rate_rad_s: float = math.radians(2.0)
    # ...and must stay below them over SIPs spanning this long (a ringing servo crosses zero).
    rest_hold_s: float = 0.25
    # no arm / start below this battery voltage (0 disables the check)
    min_battery_v: float = 11.0
    # a trajectory whose start is farther than this from the robot is refused
    max_start_distance_m: float = 0.5
    # tracking error above these for tracking_hold_s while RUNNING latches a stop (inf disables)
    tracking_error_m: float = 0.5
    tracking_heading_rad: float = math.radians(90.0)
    tracking_hold_s: float = 1.0


@dataclass(frozen=True, slots=True)
class SafetyTimeouts:
    teleop_setpoint_s: float = 0.5
    lease_s: float = 1.0  # owner heartbeat timeout for trajectories
    stale_state_s: float = 0.35  # no SIP for this long -> FAULT
    stop_settle_s: float = 3.0  # STOPPING gives up waiting for rest after this (-> READY anyway)
    battery_low_v: float = 11.5
    battery_hysteresis_v: float = 0.3


class VelocityLimiter:
    """Clamp speed and turn rate, limit how fast they *grow*.

    Decreases in magnitude are never slowed down: a stop must not be delayed by our own ramp
    (the firmware's deceleration still applies on the robot).
    """

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits
        self.v = 0.0
        self.omega = 0.0
        self.clamped = 0  # count of commands changed by the limiter

    def reset(self) -> None:
        self.v = 0.0
        self.omega = 0.0

    @staticmethod
    def _step(prev: float, want: float, vmax: float, amax: float, dt: float) -> float:
        want = max(-vmax, min(vmax, want))
        dmax = amax * max(dt, 0.0)
        if want == 0.0 or (want > 0) != (prev > 0) and prev != 0.0:
            # stopping or reversing: drop to zero at once, then grow from zero in the new direction
            return max(-dmax, min(dmax, want))
        if abs(want) <= abs(prev):
            return want  # slowing down: immediate
        return max(prev - dmax, min(prev + dmax, want))

    def apply(self, v_m_s: float, omega_rad_s: float, dt: float) -> tuple[float, float]:
        if not (math.isfinite(v_m_s) and math.isfinite(omega_rad_s)):
            v_m_s, omega_rad_s = 0.0, 0.0
        lim = self.limits
        # `_step` for v, then for omega, written out (once per tick; the same operations)
        dt = max(dt, 0.0)
        prev, vmax = self.v, lim.max_speed_m_s
        want = max(-vmax, min(vmax, v_m_s))
        dmax = lim.max_accel_m_s2 * dt
        if want == 0.0 or (want > 0) != (prev > 0) and prev != 0.0:
            v = max(-dmax, min(dmax, want))
        elif abs(want) <= abs(prev):
            v = want
        else:
            v = max(prev - dmax, min(prev + dmax, want))
        prev, vmax = self.omega, lim.max_turn_rate_rad_s
        want = max(-vmax, min(vmax, omega_rad_s))
        dmax = lim.max_turn_accel_rad_s2 * dt
        if want == 0.0 or (want > 0) != (prev > 0) and prev != 0.0:
            w = max(-dmax, min(dmax, want))
        elif abs(want) <= abs(prev):
            w = want
        else:
            w = max(prev - dmax, min(prev + dmax, want))
        if abs(v - v_m_s) > 1e-9 or abs(w - omega_rad_s) > 1e-9:
            self.clamped += 1
        self.v, self.omega = v, w
        return v, w


@dataclass(slots=True)
class Lease:
    """Who commands the running motion. `token` is the capability; only its holder may renew."""

    owner: str | None
    token: str | None
    since: float
    last_seen: float
    kind: str = "trajectory"
    source: str = "zenoh"

    def matches(self, token: str | None) -> bool:
        if self.token is None:
            return True
        return token is not None and hmac.compare_digest(self.token, token)

    def describe(self, now: float) -> str:
        return f"{self.owner!r} (lease since {now - self.since:.1f} s)"


@dataclass(slots=True)
class Counters:
    transitions: int = 0
    rejected: int = 0
    estops: int = 0
    faults: int = 0
    latched_stops: int = 0
    deadline_escalations: int = 0
    stale_faults: int = 0
    link_losses: int = 0
    battery_warnings: int = 0
    lease_refusals: int = 0

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in self.__slots__}
