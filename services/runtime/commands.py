"""The command API: `submit(request) -> Reply` (the seam, `services/runtime/api.py`) and the in-process methods.

Front-ends call only `submit`: it consults the authority rules (`p3dx_rt.authority`) with the
request's principal, then the safety supervisor through the methods below, which in-process callers
(tests, the service itself) may also call directly as the trusted local principal.
"""

from __future__ import annotations

import logging
import math
import os
import secrets
from collections.abc import Callable
from typing import TYPE_CHECKING, cast

from p3dx_rt.authority import LOCAL, AuthorityRefused, Front, Principal, Refusal
from p3dx_rt.collision import Reason
from p3dx_rt.safety import CommandRejected, ServiceState
from p3dx_rt.services.runtime import api
from p3dx_rt.services.runtime.service_core import ServiceCore
from p3dx_rt.services.runtime.telemetry import _jsonable
from p3dx_rt.services.runtime.trajectory_prep import _Trajectory, prepare_trajectory

if TYPE_CHECKING:
    import asyncio

    from p3dx_rt.reference import Trajectory
    from p3dx_rt.services.runtime.api import JSON


log = logging.getLogger("p3dx_rt.service")
S = ServiceState


class CommandAPI(ServiceCore):
    """Mixin of `RobotService`: what operators (CLI, Zenoh bridge, tests) call."""

    # ================================================================= the seam
    @property
    def state(self) -> ServiceState:
        return self.safety.state

    def motion_owner(self) -> Principal | None:
        """The principal driving the robot now (None when nothing runs)."""
        if self.safety.state is not S.RUNNING or self.safety.motion is None:
            self._motion_by = None
        return self._motion_by

    def submit(self, request: api.Request) -> api.Reply:
        """The one way a front-end commands the robot: authority first, then the safety rules."""
        name = api.command_name(request)
        p = request.principal
        try:
            result = self._dispatch(request)
        except AuthorityRefused as exc:
            self.safety.counters.rejected += 1
            self._event(
                "rejected",
                {
                    "command": name,
                    "reason": exc.reason,
                    "rule": exc.rule,
                    "by": p.describe(),
                    "state": self.state.value,
                },
            )
            return api.Reply(False, name, self.state, {}, exc.reason, exc.rule, exc.code, exc.owner)
        except CommandRejected as exc:
            return api.Reply(False, name, self.state, {}, exc.reason, "safety", exc.code, exc.owner)
        return api.Reply(True, name, self.state, result)

    def _owner_name(self, p: Principal) -> str | None:
        """The name the safety supervisor's lease shows: a Zenoh owner's own name, else the key.

        None for the in-process caller: its motion needs no lease (nobody remote holds it)."""
        if p.anonymous or p.front is Front.LOCAL:
            return None
        return p.ident if p.front is Front.ZENOH else p.key

    def _dispatch(self, r: api.Request) -> JSON:
        auth, p = self.authority, r.principal
        owner = self.motion_owner()
        running_key = owner.key if owner is not None else None
        if isinstance(r, api.Estop):
            return self.estop(r.source, principal=p)
        if isinstance(r, api.Stop):
            return self.stop(r.cause, principal=p)
        if isinstance(r, api.Disarm):
            return self.disarm()
        if isinstance(r, api.Arm):
            auth.check_live("arm", p)
            return self.arm()
        if isinstance(r, api.Reset):
            auth.check_reset(p, self.safety.estop_latched)
            return self.reset(principal=p)
        if isinstance(r, api.OdometryReset):
            auth.check_live("odometry_reset", p)
            return self.odometry_reset()
        if isinstance(r, api.Teleop):
            auth.check_motion("teleop", p, running_key, holder=owner)
            res = self.teleop(
                r.v_m_s,
                r.omega_rad_s,
                owner=self._owner_name(p),
                lease=r.lease,
                source=r.source if r.source != "teleop" else p.front.value,
                latch_on_timeout=r.latch_on_timeout,
                timeout_s=r.timeout_s,
            )
            if owner is None:
                self._motion_by = p
            return res
        if isinstance(r, api.StartTrajectory):
            auth.check_motion("start_trajectory", p, running_key, holder=owner)
            res = self.start_trajectory(r.spec, owner=self._owner_name(p))
            self._motion_by = p
            return res
        if isinstance(r, api.Heartbeat):
            return self.heartbeat(self._owner_name(p) or "", r.lease)
        if isinstance(r, api.Release):
            return self.release(r.lease)
        if isinstance(r, api.OwnerLost):
            if owner is not None and owner.key is not None and owner.key != p.key:
                return {"stopped": False, "state": self.state.value}
            return self.owner_lost(self._owner_name(p) or "", r.lease)
        raise CommandRejected(f"unknown request {type(r).__name__}", code=Refusal.INVALID)

    # ================================================================= in-process API

    def add_listener(self, kind: str, callback: Callable[[JSON], None]) -> Callable[[], None]:
        """Subscribe to telemetry / odom / state / event; returns an unsubscribe function."""
        return self.telemetry.add_listener(kind, callback)

    def subscribe_state(self, callback: Callable[[api.StateChange], None]) -> Callable[[], None]:
        """Typed state changes (the seam's side of the `state` listener)."""

        def on(d: JSON) -> None:
            sc = api.StateChange.from_dict(d)
            if sc is not None:
                callback(sc)

        return self.add_listener("state", on)

    def subscribe_events(self, callback: Callable[[api.ServiceEvent], None]) -> Callable[[], None]:
        """Typed events: stops with their cause, e-stops and resets with who, refusals with the rule."""
        return self.add_listener("event", lambda d: callback(api.ServiceEvent.from_dict(d)))

    def request_shutdown(self) -> None:
        """Ask `run()` to stop the robot and return (safe to call from a signal handler on the loop)."""
        self._shutdown.set()

    def arm(self) -> JSON:
        st = self.state
        res = self.safety.arm()
        if st is not S.READY:
            self._send_enable(True)
        self._reset_motion()
        return res

    def disarm(self) -> JSON:
        was = self.state
        res = self.safety.disarm()
        if was is S.READY:
            self._write_zero()
            self._send_enable(False)
        return res

    def start_trajectory(self, spec: object, owner: str | None = None) -> JSON:
        """Start a trajectory; `spec` may be a `PreparedTrajectory` (built off the loop).

        Returns the lease capability when `owner` is given: only its holder can renew or release.
        """
        sup = self.safety
        # refuse on state first (cheap, clearer reason), then validate, then commit
        sup.check_can_start("start_trajectory")
        try:
            prep = prepare_trajectory(spec, sup.limits)
        except CommandRejected as e:
            raise sup.reject("start_trajectory", e.reason, code=e.code) from None
        except (ValueError, TypeError) as e:
            raise sup.reject("start_trajectory", f"invalid trajectory: {e}", code=Refusal.INVALID) from None
        st = self.latest
        if st is not None:
            sx, sy, _ = prep.start
            dist = math.hypot(sx - st.x, sy - st.y)
            if dist > sup.limits.max_start_distance_m:
                raise sup.reject(
                    "start_trajectory",
                    f"trajectory starts {dist:.2f} m from the robot (at ({sx:.2f}, {sy:.2f}); robot at "
                    f"({st.x:.2f}, {st.y:.2f})); the limit is {sup.limits.max_start_distance_m:.2f} m "
                    "(safety.max_start_distance_m)",
                    code=Refusal.INVALID,
                )
        blocked = self._first_segment_blocked(prep.built)
        if blocked is not None:
            raise sup.reject("start_trajectory", blocked, code=Refusal.BLOCKED)
        if self._controller is None:
            self._controller, self._mapper = self._controller_factory(self.config)
        self._reset_motion()
        k0 = self.scheduler.k if self.scheduler is not None else 0
        token = secrets.token_hex(16) if owner is not None else None
        res = sup.start_trajectory(owner, token)
        self._traj = _Trajectory(prep.spec, prep.built, k0, owner)
        self._schedule_check()
        plan = prep.plan_info(st)  # as the first tick plans it from the robot's pose
        motion_s = cast("float | None", plan["duration_s"]) if plan else self._traj.duration
        # the run ends when the robot is seen at rest: the last tick, then `rest_hold_s` of still SIPs
        settle_s = sup.limits.rest_hold_s + self.T
        res.update(
            {
                "trajectory": str(self._traj.type),
                "duration_s": None if motion_s is None else motion_s + settle_s,
                "motion_s": motion_s,
                "settle_s": settle_s,
                "plan": plan,
                "lease": token,
                "lease_s": sup.timeouts.lease_s,
            }
        )
        return res

    def _first_segment_blocked(self, built: Trajectory) -> str | None:
        """Why the collision guard would hold the trajectory at its start (None: it would not).

        Refused here, the operator learns the obstacle at once instead of from a tracking error
        a second later while the guard holds the robot still.
        """
        guard, st = self.collision, self.latest
        if st is None or not guard.config.enabled:
            return None
        which = 0
        for t in (0.05, 0.2, 0.5, 1.0):
            try:
                r = built.sample(t)
            except Exception:  # noqa: BLE001 - a sampler that cannot say is not refused here
                return None
            v = r.vx * math.cos(st.theta) + r.vy * math.sin(st.theta)
            if abs(v) > 1e-3:
                which = 1 if v > 0 else -1
                break
        if which == 0:
            return None
        gs = guard.evaluate(self.clock())
        d = gs.front if which > 0 else gs.rear
        if d.limit_m_s >= _BLOCKED_M_S or d.reason not in (Reason.OBSTACLE, Reason.SLOW_ZONE):
            return None
        side = "front" if which > 0 else "rear"
        near = "" if gs.nearest_sonar is None else f"; nearest echo {gs.nearest_m:.2f} m on sonar {gs.nearest_sonar}"
        return (
            f"the collision guard blocks the trajectory's first segment ({side}: obstacle {d.free_m:.2f} m from "
            f"the {side} face, sonar {d.sonar}, allowed speed {d.limit_m_s:.2f} m/s{near}); clear the path or "
            "start the trajectory where it can move"
        )

    def teleop(
        self,
        v_m_s: float,
        omega_rad_s: float,
        owner: str | None = None,
        lease: str | None = None,
        *,
        source: str = "teleop",
        latch_on_timeout: bool = True,
        timeout_s: float | None = None,
    ) -> JSON:
        """A streamed setpoint; the first one (from READY) returns the stream's lease capability."""
        sup = self.safety
        starting = sup.state is not S.RUNNING
        token = lease
        if starting and owner is not None:
            token = secrets.token_hex(16)
        res = sup.teleop(
            v_m_s, omega_rad_s, owner, token, source=source, latch_on_timeout=latch_on_timeout, timeout_s=timeout_s
        )
        if starting and owner is not None:
            res["lease"] = token
            res["lease_s"] = sup.timeouts.teleop_setpoint_s if timeout_s is None else timeout_s
        self._traj = None
        # write at once (setpoint latency), through the same gate and limiter as the tick
        now = self.clock()
        dt = self.T if self._last_cmd_t is None else min(self.T, max(0.0, now - self._last_cmd_t))
        v, w = self.safety.gate(v_m_s, omega_rad_s, dt)
        self._write_velocity(v, w)
        self._schedule_check()
        return res

    def stop(self, cause: str = "operator stop", *, principal: Principal = LOCAL) -> JSON:
        """Zero velocity, latched until an explicit arm (a stream that keeps publishing is refused)."""
        res = self.safety.stop(cause, by=principal.describe())
        self._write_zero()
        return res

    def estop(self, source: str = "local", *, principal: Principal = LOCAL) -> JSON:
        """E_STOP on the wire first (synchronously), then latch. Works in every state."""
        self._write_estop()
        self.authority.on_estop(principal, source, self.clock())
        res = self.safety.estop(source, by=principal.describe())
        self._traj = None
        return res

    def reset(self, *, principal: Principal = LOCAL) -> JSON:
        res = self.safety.reset()
        rec = self.authority.on_reset(principal, self.clock())
        self._traj = None
        self._write_zero()
        self._send_enable(False)
        self._event("reset", {"by": rec["by"], "latched_by": rec["latched_by"], "latch_source": rec["latch_source"]})
        res["by"] = rec["by"]
        res["latched_by"] = rec["latched_by"]
        return res

    def odometry_reset(self) -> JSON:
        """The robot's present pose becomes (0, 0, 0): refused while moving or commanded to move."""
        sup = self.safety
        if sup.state in (ServiceState.RUNNING, ServiceState.STOPPING):
            raise sup.reject("odometry_reset", f"cannot reset the odometry in {sup.state.value} (stop first)")
        client = self.client
        if client is None or not sup.linked:
            raise sup.reject("odometry_reset", "robot not connected")
        if not sup.at_rest():
            raise sup.reject(
                "odometry_reset", f"robot not at rest (v={sup.robot_v:.3f} m/s, omega={sup.robot_omega:.3f} rad/s)"
            )
        try:
            old = client.reset_odometry()
        except Exception as exc:  # noqa: BLE001 - the driver says why (no state yet)
            raise sup.reject("odometry_reset", str(exc)) from None
        self.latest = client.latest
        self.collision.forget()  # its readings are placed by odometry: they belonged to the old frame
        self._event("odometry_reset", {"previous_pose": {"x": old[0], "y": old[1], "theta": old[2]}})
        return {"state": sup.state.value, "previous_pose": {"x": old[0], "y": old[1], "theta": old[2]}}

    def heartbeat(self, owner: str, lease: str | None = None) -> JSON:
        res = self.safety.heartbeat(owner, lease)
        self._schedule_check()
        return res

    def owner_lost(self, owner: str, lease: str | None = None) -> JSON:
        return self.safety.owner_lost(owner, lease)

    def release(self, lease: str | None) -> JSON:
        """The lease holder hands the robot back (stop, not latched)."""
        res = self.safety.release(lease)
        if res.get("released"):
            self._write_zero()
        return res

    def status(self) -> JSON:
        st = self.latest
        now = self.clock()
        traj = self._traj
        client = self.client
        return {
            "robot_id": self.config.robot_id,
            "state": self.state.value,
            "t": now,
            "uptime_s": now - self._started_at,
            "pid": os.getpid(),
            "safety": self.safety.status(),
            "owner": self.safety.owner_status(),
            "authority": {
                **self.authority.status(),
                "motion_by": None if (mb := self.motion_owner()) is None else mb.as_dict(),
            },
            "battery_v": None if st is None else st.battery_v,
            "failure": self.failure,
            "loop": {
                "period_s": self.T,
                "phase_lock": self.config.loop.phase_lock,
                "event_loop": _loop_kind(self._loop),
                **self.stats.summary(),
                "compute_timeouts": self.compute_timeouts,
                "compute_errors": self.compute_errors,
                "inline_steps": self.inline_steps,
                "guard_corrections": self.guard_corrections,
                "worker_steps": self.worker_steps,
            },
            "connection": {
                "port": self.config.port,
                "linked": self.safety.linked,
                "connects": self.connects,
                "connect_failures": self.connect_failures,
                "identity": _jsonable(client.identity) if client is not None else None,
                "sip_age_s": None if st is None else now - st.t,
            },
            "pose": None if st is None else {"x": st.x, "y": st.y, "theta": st.theta},
            "trajectory": None
            if traj is None
            else {"type": str(traj.type), "owner": traj.owner, "duration_s": traj.duration},
            "commands": {
                "written": self.commands_written,
                "write_errors": self.write_errors,
                "estop_writes": self.estop_writes,
                "last": list(self.last_command),
            },
            "history": [t.as_dict() for t in self.safety.history[-20:]],
            "systemd": {
                "enabled": self.notifier.enabled,
                "sent": self.notifier.sent,
                "watchdog_s": self.notifier.watchdog_s,
            },
            "listener_errors": self.listener_errors,
            "config": self.config.summary(),
            **{name: _part(fn) for name, fn in self.status_parts.items()},
        }


#: a first segment allowed less than this (m/s) counts as blocked at the start
_BLOCKED_M_S = 0.02


def _part(fn: Callable[[], JSON]) -> JSON:
    """A front-end's own part of the status (its refusals); its failure must not break status."""
    try:
        return fn()
    except Exception as exc:  # noqa: BLE001
        return {"error": repr(exc)}


def _loop_kind(loop: asyncio.AbstractEventLoop | None) -> str | None:
    """Which event loop the service runs on ("uvloop" / "asyncio"), as status tells the operator."""
    if loop is None:
        return None
    return "uvloop" if type(loop).__module__.startswith("uvloop") else "asyncio"
