"""The supervisor: the operator commands (arm, start, teleop, stop, e-stop, reset, leases), the
velocity gate and the status, on top of the observing rules of `rules`.
"""

from __future__ import annotations

import math
from typing import Any

from p3dx_rt.authority import Refusal

from .limits import Lease
from .rules import _Motion, _SupervisorRules
from .stops import StopReason
from .table import STAY, E, S


class SafetySupervisor(_SupervisorRules):
    """Owns the service state, the latches, the lease and every rule that can stop the robot.

    Callbacks: `on_transition(Transition)` and `on_event(kind, dict)`; both must not block. Commands
    raise `CommandRejected` and leave everything unchanged when refused; observations (link, SIP,
    timers) are never refused.
    """

    # ------------------------------------------------------------------ commands
    def arm(self) -> dict[str, Any]:
        """IDLE -> READY (motors on). Also the explicit re-arm after a latched stop or a cleared FAULT."""
        st = self.state
        if self.estop_latched:
            raise self.reject("arm", f"e-stop latched ({self.estop_source}); reset first", code=Refusal.ESTOP_LATCHED)
        out = self._command(E.ARM, "arm")
        if st is S.FAULT and not (self.linked and self.fault_cleared):
            raise self.reject("arm", f"fault not cleared: {self.fault_reason}")
        if out is not STAY:
            blockers = self.move_blockers(held_rest=st is S.FAULT)
            if blockers:
                raise self.reject("arm", "cannot arm: " + "; ".join(blockers), code=Refusal.BLOCKED)
        cleared = self.stop_latch
        self.stop_latch = None
        self.limiter.reset()
        if out is STAY:
            return {"state": st.value, "cleared": cleared}
        self.fault_reason = None
        self._go(S.READY, "re-armed after fault" if st is S.FAULT else "armed")
        return {"state": self.state.value}

    def disarm(self) -> dict[str, Any]:
        out = self._command(E.DISARM, "disarm")
        if out is not STAY:
            self._go(S.IDLE, "disarmed")
        return {"state": self.state.value}

    def check_can_start(self, command: str, *, v: float = 0.0, omega: float = 0.0) -> None:
        if self.estop_latched:
            raise self.reject(command, f"e-stop latched ({self.estop_source}); reset first", code=Refusal.ESTOP_LATCHED)
        self._command(E.START, command)
        if self.stop_latch is not None:
            raise self.reject(command, f"stop latched ({self.stop_latch}); re-arm first", code=Refusal.STOP_LATCHED)
        kind = "teleop" if command == "teleop" else "trajectory"
        blockers = self.move_blockers(kind=kind, v=v, omega=omega)
        if blockers:
            raise self.reject(command, "cannot start: " + "; ".join(blockers), code=Refusal.BLOCKED)

    def start_trajectory(
        self, owner: str | None = None, token: str | None = None, *, source: str = "zenoh"
    ) -> dict[str, Any]:
        """READY -> RUNNING on a trajectory. The caller has already validated the spec."""
        self.check_can_start("start_trajectory")
        now = self.clock()
        self.lease = Lease(owner, token, now, now, "trajectory", source) if owner is not None else None
        self._go(S.RUNNING, f"trajectory started (owner {owner!r})")
        self.motion = _Motion("trajectory", owner, now, last_setpoint=now, source=source)
        return {"state": self.state.value, "owner": owner}

    def teleop(
        self,
        v_m_s: float,
        omega_rad_s: float,
        owner: str | None = None,
        token: str | None = None,
        *,
        source: str = "zenoh",
        latch_on_timeout: bool = True,
        timeout_s: float | None = None,
    ) -> dict[str, Any]:
        """A streamed setpoint. The first one starts RUNNING from READY; later ones refresh it.

        A stream started with an owner is held by its lease: later setpoints must carry its token.
        """
        if not (math.isfinite(v_m_s) and math.isfinite(omega_rad_s)):
            raise self.reject("teleop", "setpoint must be finite", code=Refusal.INVALID)
        now = self.clock()
        m = self.motion
        if self.state is S.RUNNING and m is not None:
            if m.kind != "teleop":
                holder = self.lease.owner if self.lease is not None else m.owner
                who = f" (owned by {self.lease.describe(now)})" if self.lease is not None else ""
                raise self.reject(
                    "teleop", f"a trajectory is running{who}; stop it first", code=Refusal.BUSY, owner=holder
                )
            lease = self.lease
            if lease is not None and lease.token is not None:
                if not lease.matches(token):
                    self.counters.lease_refusals += 1
                    raise self.reject(
                        "teleop",
                        f"robot owned by {lease.describe(now)}; your lease does not match",
                        code=Refusal.LEASE_MISMATCH,
                        owner=lease.owner,
                    )
            elif m.owner is not None and owner is not None and owner != m.owner:
                raise self.reject("teleop", f"teleop stream owned by {m.owner!r}", code=Refusal.BUSY, owner=m.owner)
        else:
            self.check_can_start("teleop", v=float(v_m_s), omega=float(omega_rad_s))
            self.lease = Lease(owner, token, now, now, "teleop", source) if owner is not None else None
            self._contact_at_start = self.flags.bumpers
            self._go(S.RUNNING, f"teleop started (owner {owner!r}, {source})")
            m = self.motion = _Motion(
                "teleop", owner, now, timeout_s=timeout_s, latch_on_timeout=latch_on_timeout, source=source
            )
        m.v, m.omega, m.last_setpoint = float(v_m_s), float(omega_rad_s), now
        if self.lease is not None:
            self.lease.last_seen = now
        return {"state": self.state.value, "v": m.v, "omega": m.omega}

    def stop(self, reason: str = "operator stop", *, by: str | None = None) -> dict[str, Any]:
        """Operator stop: zero velocity, latched until an explicit arm. Accepted in any state.

        It latches in every state so that a stream still publishing after the stop (a ROS 2
        cmd_vel, a second client's teleop) is refused rather than resumed.
        """
        if self.state is S.RUNNING:
            self.lease = None
        text = reason + (f" (by {by})" if by else "")
        if self.state not in (S.ESTOP, S.DISCONNECTED):
            self.stop_latch = text
            self.counters.latched_stops += 1
        self._apply(E.STOP, text)
        self._record_stop(text, self.stop_latch is not None, {"kind": "operator"}, by)
        return {"state": self.state.value, "latched": self.stop_latch is not None, "cause": text}

    def estop(self, source: str, *, by: str | None = None) -> dict[str, Any]:
        """Latch the e-stop. The caller must already have written E_STOP on the wire."""
        self.counters.estops += 1
        self.estop_latched = True
        self.estop_source = source
        self.lease = None
        self.limiter.reset()
        self._apply(E.ESTOP, f"e-stop from {source}")
        self._emit("estop", {"source": source, "state": self.state.value, **({"by": by} if by else {})})
        return {"state": self.state.value, "latched": True, "source": source, "by": by}

    def reset(self) -> dict[str, Any]:
        """ESTOP/FAULT -> IDLE, only at zero velocity and with the link up. Never resumes motion."""
        st = self.state
        self._command(E.RESET, "reset")
        if not self.linked or self.last_sip_t is None:
            raise self.reject("reset", "robot not connected (the link supervisor keeps reconnecting)")
        if st is S.FAULT and not self.fault_cleared:
            raise self.reject("reset", f"fault not cleared: {self.fault_reason}")
        if not self.at_rest():
            raise self.reject("reset", self.not_at_rest())
        self.estop_latched = False
        self.estop_source = None
        self.fault_reason = None
        self.stop_latch = None
        self.motion = None
        self.lease = None
        self.limiter.reset()
        self._go(S.IDLE, "reset")
        return {"state": self.state.value}

    def heartbeat(self, owner: str, token: str | None = None) -> dict[str, Any]:
        """Renew the lease; only the holder of its token can. A name alone never renews."""
        lease = self.lease
        if lease is None or self.state is not S.RUNNING:
            return {"owner": owner, "lease": "none"}
        if lease.owner == owner and lease.matches(token):
            lease.last_seen = self.clock()
            return {"owner": owner, "lease": "renewed"}
        self.counters.lease_refusals += 1
        raise self.reject(
            "heartbeat",
            f"robot owned by {lease.describe(self.clock())}; this heartbeat's lease does not match",
            code=Refusal.LEASE_MISMATCH,
            owner=lease.owner,
        )

    def owner_lost(self, owner: str, token: str | None = None) -> dict[str, Any]:
        """The owner of the running motion is gone (liveliness token dropped): stop, latched."""
        lease = self.lease
        if self.state is S.RUNNING and self.motion is not None and self.motion.owner == owner:
            if lease is None or token is None or lease.matches(token):
                self.latch_stop(
                    StopReason.OWNER_LOST, detail=f"owner {owner!r}", cause={"kind": "owner_lost", "owner": owner}
                )
                return {"stopped": True, "state": self.state.value}
        return {"stopped": False, "state": self.state.value}

    def release(self, token: str | None) -> dict[str, Any]:
        """The lease holder gives the robot back: an unlatched stop."""
        lease = self.lease
        if self.state is not S.RUNNING or lease is None:
            return {"state": self.state.value, "released": False}
        if not lease.matches(token):
            self.counters.lease_refusals += 1
            raise self.reject(
                "release",
                f"robot owned by {lease.describe(self.clock())}; lease does not match",
                code=Refusal.LEASE_MISMATCH,
                owner=lease.owner,
            )
        self.latch_stop(StopReason.RELEASED, detail=f"owner {lease.owner!r}")
        return {"state": self.state.value, "released": True}

    def begin_shutdown(self) -> None:
        self.shutting_down = True
        self.lease = None
        self._apply(E.SHUTDOWN, "shutdown")

    def finish_shutdown(self) -> None:
        self.linked = False
        self._apply(E.SHUTDOWN_DONE, "shut down")

    # ------------------------------------------------------------------ the gate
    @property
    def motion_allowed(self) -> bool:
        return self.state is S.RUNNING and not self.estop_latched and self.stop_latch is None

    def gate(self, v_m_s: float, omega_rad_s: float, dt: float) -> tuple[float, float]:
        """Every velocity that leaves the service passes here: zero unless RUNNING, then limited."""
        if not (self.state is S.RUNNING and not self.estop_latched and self.stop_latch is None):  # motion_allowed
            self.limiter.reset()
            return 0.0, 0.0
        if self.collision is not None:
            v_m_s, omega_rad_s = self.collision.limit(self.clock(), v_m_s, omega_rad_s)
        if self.flags.bumpers:
            front, rear = self.flags.bumpers >> 8, self.flags.bumpers & 0xFF
            cap = self.RECOVERY_SPEED_M_S
            v_m_s = max(-cap if not rear else 0.0, min(cap if not front else 0.0, v_m_s))
            omega_rad_s = 0.0
        return self.limiter.apply(v_m_s, omega_rad_s, dt)

    def regate(self, v_m_s: float, omega_rad_s: float) -> tuple[float, float]:
        """The command already gated (and on the wire), against what the collision guard has learned
        since: lowered if new readings ask for it, never raised. The limiter continues from it."""
        if not self.motion_allowed:
            self.limiter.reset()
            return 0.0, 0.0
        if self.collision is None:
            return v_m_s, omega_rad_s
        v, w = self.collision.limit(self.clock(), v_m_s, omega_rad_s)
        if v != v_m_s or w != omega_rad_s:
            self.limiter.v, self.limiter.omega = v, w
        return v, w

    def owner_status(self) -> dict[str, Any] | None:
        lease, m = self.lease, self.motion
        if lease is None or m is None or lease.owner is None:
            return None
        now = self.clock()
        return {
            "name": lease.owner,
            "since_s": lease.since,
            "age_s": now - lease.since,
            "lease_s": self.timeouts.lease_s,
            "kind": lease.kind,
            "source": lease.source,
        }

    def status(self) -> dict[str, Any]:
        m = self.motion
        f = self.flags
        return {
            "state": self.state.value,
            "estop_latched": self.estop_latched,
            "estop_source": self.estop_source,
            "stop_latch": self.stop_latch,
            "last_stop": self.last_stop,
            "fault": self.fault_reason,
            "fault_cleared": self.fault_cleared,
            "motion": None
            if m is None
            else {"kind": m.kind, "owner": m.owner, "started": m.started, "source": m.source},
            "owner": self.owner_status(),
            "battery_low": self.battery_low,
            "linked": self.linked,
            "robot_flags": {
                "stall": f.stall,
                "bumpers": f.bumpers,
                "stop_button": f.stop_button,
                "battery_v": f.battery_v,
            },
            "blockers": self.move_blockers() if self.state in (S.IDLE, S.READY) else [],
            "counters": self.counters.as_dict(),
            "collision": None if self.collision is None else self.collision_status(),
        }

    def collision_status(self) -> dict[str, Any]:
        """The guard's view plus the contact latch (a bumper or stall stop needs a re-arm)."""
        assert self.collision is not None
        d = self.collision.status()
        latch = self.stop_latch
        d["contact_latch"] = latch if latch and latch.startswith((StopReason.BUMPER, StopReason.STALL)) else None
        return d
