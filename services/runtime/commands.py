"""The commands part: `Commands.submit(request) -> Reply` (the seam, api.py) and the in-process commands.

Front-ends call only `submit`: it consults the authority rules (`p3dx_rt.authority`) with the
request's principal, then the safety supervisor through the methods below, which in-process callers
(tests, the service itself) may also call directly as the trusted local principal.

`Commands` is an object `RobotService` holds (`service.commands`), built from the safety
supervisor, the authority, the collision guard, a clock and a `CommandHost`: the narrow Protocol
below through which it reads the link's state and writes to the wire. It owns the `Motion` it
decides over (the trajectory, the controller and mapper that track it, who drives), so
tests/test_commands_part.py drives it with a scripted host on virtual time, without a service.
"""

from __future__ import annotations

import math
import secrets
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, cast

from p3dx_rt.authority import LOCAL, Authority, AuthorityRefused, Front, Principal, Refusal
from p3dx_rt.collision import CollisionGuard, Reason
from p3dx_rt.safety import CommandRejected, SafetySupervisor, ServiceState
from p3dx_rt.services.runtime import api
from p3dx_rt.services.runtime.trajectory_prep import _Trajectory, prepare_trajectory

if TYPE_CHECKING:
    from p3dx_rt.config import ServiceConfig
    from p3dx_rt.control_step import Controller
    from p3dx_rt.mapping import VelocityMapper
    from p3dx_rt.reference import Trajectory
    from p3dx_rt.services.runtime.api import JSON
    from p3dx_rt.services.runtime.robot_link import RobotLink
    from p3dx_rt.state import RobotState

__all__ = ["CommandHost", "Commands", "ControllerFactory", "Motion", "default_controller"]

S = ServiceState

#: builds the controller and its velocity mapper (None: a torque plant, no velocity interface)
ControllerFactory = Callable[["ServiceConfig"], "tuple[Controller, VelocityMapper | None]"]


def default_controller(config: ServiceConfig) -> tuple[Controller, VelocityMapper | None]:
    """The configured controller preset at the loop's period, plus its velocity mapper."""
    from p3dx_rt.controller import PRESETS, ControllerConfig, SlidingModeController
    from p3dx_rt.mapping import MappingConfig, VelocityMapper

    T = config.loop.period_s
    base = PRESETS[config.controller_preset]
    # keep the preset's dimensionless error-dynamics gains delta*T when T changes
    overrides: JSON = {"T": T}
    for key in ("delta1", "delta2"):
        overrides[key] = base[key] * base["T"] / T
    ccfg = ControllerConfig.preset(config.controller_preset, **overrides)
    params = config.robot_params()  # nominal P3-DX with the config's [robot] / [servo]
    ctl = SlidingModeController(ccfg, params)
    lim = config.limits
    mcfg = MappingConfig(mode=ccfg.mapping, v_max_m_s=lim.max_speed_m_s, omega_max_deg_s=lim.max_turn_rate_deg_s)
    mapper = VelocityMapper(mcfg, T=T, alpha_n=ctl.alpha_n, pi_n=ctl.pi_n)
    return ctl, mapper


class CommandHost(Protocol):
    """What the commands read and do through their owner (`RobotService`); none of it may block."""

    #: the freshest state (None: none since the link came up); an odometry reset replaces it
    latest: RobotState | None

    @property
    def client(self) -> RobotLink | None: ...  # the attached link (None: not connected)
    @property
    def last_write_t(self) -> float | None: ...  # when a velocity last reached the wire (None: never)

    def write_velocity(self, v: float, w: float) -> None: ...  # a gated command, now
    def write_zero(self) -> None: ...  # zero velocity now (and the limiter reset)
    def write_estop(self) -> None: ...  # E_STOP bytes now, linked or not
    def send_enable(self, on: bool) -> None: ...  # the motors' ENABLE
    def event(self, kind: str, payload: JSON) -> None: ...  # to the event listeners
    def schedule_check(self) -> None: ...  # a deadline may have moved: re-arm the safety timer
    def new_motion(self) -> None: ...  # the tick forgets the last motion's per-motion state
    def tick_index(self) -> int: ...  # the scheduler's k now (0 before the first tick)


@dataclass(slots=True)
class Motion:
    """What the commands decide over: the trajectory, its controller and mapper, who drives."""

    traj: _Trajectory | None = None
    controller: Controller | None = None
    mapper: VelocityMapper | None = None
    by: Principal | None = None  # the principal that started the running motion


class Commands:
    """Operators' commands (CLI, Zenoh bridge, ROS 2, tests): authority first, then safety, then the wire."""

    def __init__(
        self,
        host: CommandHost,
        *,
        config: ServiceConfig,
        safety: SafetySupervisor,
        authority: Authority,
        collision: CollisionGuard,
        clock: Callable[[], float],
        controller_factory: ControllerFactory = default_controller,
    ) -> None:
        self._host = host
        self._config = config
        self.T = config.loop.period_s
        self.safety = safety
        self.authority = authority
        self.collision = collision
        self.clock = clock
        self._controller_factory = controller_factory
        self.motion = Motion()

    # ================================================================= the motion (the ticker reads it)
    @property
    def state(self) -> ServiceState:
        return self.safety.state

    def current_trajectory(self) -> _Trajectory | None:
        return self.motion.traj

    def end_trajectory(self) -> None:
        self.motion.traj = None

    def current_controller(self) -> tuple[Controller | None, VelocityMapper | None]:
        m = self.motion
        return m.controller, m.mapper

    def ensure_controller(self) -> None:
        """Build the controller (and import what it needs) if it does not exist yet."""
        m = self.motion
        if m.controller is None:
            m.controller, m.mapper = self._controller_factory(self._config)

    def reset_motion(self) -> None:
        """A new motion starts from a clean controller, mapper, limiter and step."""
        m = self.motion
        m.traj = None
        self._host.new_motion()
        if m.controller is not None:
            m.controller.reset()
        if m.mapper is not None:
            m.mapper.reset()
        self.safety.limiter.reset()

    def motion_owner(self) -> Principal | None:
        """The principal driving the robot now (None when nothing runs)."""
        if self.safety.state is not S.RUNNING or self.safety.motion is None:
            self.motion.by = None
        return self.motion.by

    def trajectory_status(self) -> JSON | None:
        """The running trajectory as status shows it (None: none runs)."""
        traj = self.motion.traj
        return None if traj is None else {"type": str(traj.type), "owner": traj.owner, "duration_s": traj.duration}

    # ================================================================= the seam
    def submit(self, request: api.Request) -> api.Reply:
        """The one way a front-end commands the robot: authority first, then the safety rules."""
        name = api.command_name(request)
        p = request.principal
        try:
            result = self._dispatch(request)
        except AuthorityRefused as exc:
            self.safety.counters.rejected += 1
            self._host.event(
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

    @staticmethod
    def _owner_name(p: Principal) -> str | None:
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
            if owner is None:  # this request started the stream
                self.motion.by = p
            return res
        if isinstance(r, api.StartTrajectory):
            auth.check_motion("start_trajectory", p, running_key, holder=owner)
            res = self.start_trajectory(r.spec, owner=self._owner_name(p))
            self.motion.by = p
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

    # ================================================================= the commands (trusted local caller)
    def arm(self) -> JSON:
        st = self.state
        res = self.safety.arm()
        if st is not S.READY:
            self._host.send_enable(True)
        self.reset_motion()
        return res

    def disarm(self) -> JSON:
        was = self.state
        res = self.safety.disarm()
        if was is S.READY:
            self._host.write_zero()
            self._host.send_enable(False)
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
        st = self._host.latest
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
        blocked = self._first_segment_blocked(prep.built, st)
        if blocked is not None:
            raise sup.reject("start_trajectory", blocked, code=Refusal.BLOCKED)
        self.ensure_controller()
        self.reset_motion()
        k0 = self._host.tick_index()
        token = secrets.token_hex(16) if owner is not None else None
        res = sup.start_trajectory(owner, token)
        traj = self.motion.traj = _Trajectory(prep.spec, prep.built, k0, owner)
        if owner is None:  # no lease guards it: the local caller holds it (`submit` names its own after)
            self.motion.by = LOCAL
        self._host.schedule_check()
        plan = prep.plan_info(st)  # as the first tick plans it from the robot's pose
        motion_s = cast("float | None", plan["duration_s"]) if plan else traj.duration
        # the run ends when the robot is seen at rest: the last tick, then `rest_hold_s` of still SIPs
        settle_s = sup.limits.rest_hold_s + self.T
        res.update(
            {
                "trajectory": str(traj.type),
                "duration_s": None if motion_s is None else motion_s + settle_s,
                "motion_s": motion_s,
                "settle_s": settle_s,
                "plan": plan,
                "lease": token,
                "lease_s": sup.timeouts.lease_s,
            }
        )
        return res

    def _first_segment_blocked(self, built: Trajectory, st: RobotState | None) -> str | None:
        """Why the collision guard would hold the trajectory at its start (None: it would not).

        Refused here, the operator learns the obstacle at once instead of from a tracking error
        a second later while the guard holds the robot still.
        """
        guard = self.collision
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
        if starting and owner is None:
            self.motion.by = LOCAL  # as in start_trajectory: no lease guards the stream
        if starting and owner is not None:
            res["lease"] = token
            res["lease_s"] = sup.timeouts.teleop_setpoint_s if timeout_s is None else timeout_s
        self.motion.traj = None
        # write at once (setpoint latency), through the same gate and limiter as the tick
        last = self._host.last_write_t
        dt = self.T if last is None else min(self.T, max(0.0, self.clock() - last))
        v, w = sup.gate(v_m_s, omega_rad_s, dt)
        self._host.write_velocity(v, w)
        self._host.schedule_check()
        return res

    def stop(self, cause: str = "operator stop", *, principal: Principal = LOCAL) -> JSON:
        """Zero velocity, latched until an explicit arm (a stream that keeps publishing is refused)."""
        res = self.safety.stop(cause, by=principal.describe())
        self._host.write_zero()
        return res

    def estop(self, source: str = "local", *, principal: Principal = LOCAL) -> JSON:
        """E_STOP on the wire first (synchronously), then latch. Works in every state."""
        self._host.write_estop()
        self.authority.on_estop(principal, source, self.clock())
        res = self.safety.estop(source, by=principal.describe())
        self.motion.traj = None
        return res

    def reset(self, *, principal: Principal = LOCAL) -> JSON:
        res = self.safety.reset()
        rec = self.authority.on_reset(principal, self.clock())
        self.motion.traj = None
        self._host.write_zero()
        self._host.send_enable(False)
        self._host.event(
            "reset", {"by": rec["by"], "latched_by": rec["latched_by"], "latch_source": rec["latch_source"]}
        )
        res["by"] = rec["by"]
        res["latched_by"] = rec["latched_by"]
        return res

    def odometry_reset(self) -> JSON:
        """The robot's present pose becomes (0, 0, 0): refused while moving or commanded to move."""
        sup = self.safety
        if sup.state in (S.RUNNING, S.STOPPING):
            raise sup.reject("odometry_reset", f"cannot reset the odometry in {sup.state.value} (stop first)")
        client = self._host.client
        if client is None or not sup.linked:
            raise sup.reject("odometry_reset", "robot not connected")
        if not sup.at_rest():
            raise sup.reject("odometry_reset", sup.not_at_rest())
        try:
            old = client.reset_odometry()
        except Exception as exc:  # noqa: BLE001 - the driver says why (no state yet)
            raise sup.reject("odometry_reset", str(exc)) from None
        self._host.latest = client.latest
        self.collision.forget()  # its readings are placed by odometry: they belonged to the old frame
        pose = {"x": old[0], "y": old[1], "theta": old[2]}
        self._host.event("odometry_reset", {"previous_pose": pose})
        return {"state": sup.state.value, "previous_pose": dict(pose)}

    def heartbeat(self, owner: str, lease: str | None = None) -> JSON:
        res = self.safety.heartbeat(owner, lease)
        self._host.schedule_check()
        return res

    def owner_lost(self, owner: str, lease: str | None = None) -> JSON:
        return self.safety.owner_lost(owner, lease)

    def release(self, lease: str | None) -> JSON:
        """The lease holder hands the robot back (stop, not latched)."""
        res = self.safety.release(lease)
        if res.get("released"):
            self._host.write_zero()
        return res


#: a first segment allowed less than this (m/s) counts as blocked at the start
_BLOCKED_M_S = 0.02
