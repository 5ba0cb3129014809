"""Offline closed loop: the sliding-mode controller against the torque plant or the ARCOS plant.

- ``torque``: model (1) driven by the controller's wheel torques, held over each sample
  (``plant.TorquePlant``, semi-analytic integrator by default, RK4 at 1 ms on request);
- ``arcos``: the torques are turned into VEL/RVEL set-points (``mapping``), quantised to integer
  mm/s and deg/s, and sent to an ARCOS-like velocity servo with acceleration and torque limits
  (``plant.ServoPlant``) on the same dynamics; the controller sees the true state or, with
  ``measurement="odometry"``, the encoder odometry (where slip and noise show);
- ``euler``: the paper's own discrete model (4) as the plant, to check the design against the
  model it was derived for (diagnostic).

Both follow a payload ``MassSchedule``. A diverged run is a result: it stops at the first sample
where the error, the torque or the state is out of bounds and records when.

Size: over 500 lines because the run loop, its metrics and its three plants are one unit; the plants
are small adapters and splitting them out would only move the loop's private helpers around.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, SkipValidation, field_validator, model_validator

from p3dx_rt.control_step import control_step
from p3dx_rt.controller import ControllerConfig, SlidingModeController
from p3dx_rt.mapping import MappingConfig, VelocityMapper
from p3dx_rt.model import (
    PAPER_IC_PROJECTED,
    PAPER_IC_RAW,
    State,
    euler_step,
    lateral_speed,
    longitudinal_speed,
    project_nonholonomic,
    wrap_angle,
)
from p3dx_rt.params import MassSchedule, RobotParams
from p3dx_rt.plant import ServoConfig, ServoPlant, TorquePlant
from p3dx_rt.reference import Trajectory, TrajectoryBase
from p3dx_rt.trajectories import ProfileLimits, StartPose, TrajectorySpec, is_spec, plan
from p3dx_rt.trajectories.pathspec import _PathSpec

__all__ = ["SimConfig", "SimResult", "simulate", "initial_state", "compute_metrics", "as_sampler", "IC_CHOICES"]

IC_CHOICES = ("paper", "paper-raw", "reference", "reference-rest")


class SimConfig(BaseModel):
    """One simulated run. ``trajectory`` is a ``trajectories.TrajectorySpec`` or a built ``Trajectory``
    (taken as given: a spec is validated where it was made, a sampler has nothing to validate)."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    controller: ControllerConfig = Field(default_factory=lambda: ControllerConfig.preset("tuned"))
    plant: Literal["torque", "arcos", "euler"] = "torque"
    measurement: Literal["true", "odometry"] = Field("true", description="what the controller sees (arcos only)")
    trajectory: SkipValidation[TrajectorySpec | Trajectory]
    duration_s: float = Field(90.0, gt=0.0, le=24 * 3600.0)
    mass: MassSchedule = Field(default_factory=lambda: MassSchedule.constant(10.0))
    ic: str | tuple[float, float, float, float, float, float] = "paper"
    params: RobotParams = Field(default_factory=RobotParams)
    mapping: MappingConfig | None = Field(None, description="ARCOS plant only; default from the controller preset")
    servo: ServoConfig = Field(default_factory=ServoConfig)
    integrator: Literal["fast", "rk4"] = "fast"
    seed: int | None = None
    max_error_m: float = Field(50.0, gt=0.0, description="divergence: |position error| above this")
    max_torque_nm: float = Field(1.0e3, gt=0.0, description="divergence: |wheel torque| above this")
    limits: ProfileLimits = Field(
        default_factory=ProfileLimits, description="what the trajectory profile and the end-of-run brake may ask for"
    )

    @field_validator("ic")
    @classmethod
    def _check_ic(cls, v: Any) -> Any:
        if isinstance(v, str):
            if v not in IC_CHOICES:
                raise ValueError(f"ic must be one of {IC_CHOICES} or 6 numbers, got {v!r}")
            return v
        vals = tuple(float(a) for a in v)
        if len(vals) != 6 or not all(math.isfinite(a) for a in vals):
            raise ValueError(f"explicit ic must be 6 finite numbers (x, y, theta, vx, vy, omega), got {v!r}")
        return vals

    @model_validator(mode="after")
    def _check_measurement(self) -> SimConfig:
        if self.measurement == "odometry" and self.plant != "arcos":
            raise ValueError(f"measurement='odometry' needs plant='arcos' (the {self.plant} plant has no encoders)")
        return self

    @field_validator("trajectory")
    @classmethod
    def _check_traj(cls, v: Any) -> Any:
        as_sampler(v)
        return v

    def mapping_config(self) -> MappingConfig:
        if self.mapping is not None:
            return self.mapping
        return MappingConfig.from_params(self.params, self.controller.mapping)

    def summary(self, x0: Sequence[float] | None = None) -> dict[str, Any]:
        """JSON-friendly description for metrics.json."""
        traj = self.trajectory
        if isinstance(traj, BaseModel):
            traj_d: Any = traj.model_dump(mode="json")
        else:
            traj_d = repr(traj)
        return {
            "plant": self.plant,
            "duration_s": self.duration_s,
            "controller": self.controller.model_dump(mode="json"),
            "trajectory": traj_d,
            "mass": self.mass.model_dump(mode="json"),
            "ic": self.ic if isinstance(self.ic, str) else list(self.ic),
            "initial_state": list(x0 if x0 is not None else initial_state(self)),
            "params": self.params.model_dump(mode="json"),
            "mapping": self.mapping_config().model_dump(mode="json") if self.plant == "arcos" else None,
            "servo": self.servo.model_dump(mode="json") if self.plant == "arcos" else None,
            "integrator": self.integrator if self.plant == "torque" else None,
            "measurement": self.measurement,
            "seed": self.seed,
        }


def as_sampler(spec: object) -> Trajectory:
    """The sampler a run drives before planning: a spec's build, or an already built trajectory."""
    if is_spec(spec):
        return spec.build()
    if isinstance(spec, TrajectoryBase):
        return spec
    raise ValueError(
        "trajectory must be a trajectory spec or a built trajectory (a p3dx_rt.reference.TrajectoryBase), "
        f"got {type(spec).__name__}"
    )


def _state6(values: Sequence[float]) -> State:
    """A six-number state (x, y, theta, vx, vy, omega) from any sequence; a wrong length is an error."""
    x = tuple(float(v) for v in values)
    if len(x) != 6:
        raise ValueError(f"a state has 6 numbers (x, y, theta, vx, vy, omega), got {len(x)}")
    return (x[0], x[1], x[2], x[3], x[4], x[5])


def initial_state(cfg: SimConfig, trajectory: Any = None) -> State:
    """``paper``: the printed state projected onto (5); ``paper-raw``: as printed (0.4 m/s sideslip);
    ``reference``: on the reference with its velocity; ``reference-rest``: on it, at rest."""
    ic = cfg.ic
    if not isinstance(ic, str):
        return _state6(ic)
    if ic == "paper":
        return _state6(PAPER_IC_PROJECTED)
    if ic == "paper-raw":
        return _state6(PAPER_IC_RAW)
    r = (trajectory if trajectory is not None else as_sampler(cfg.trajectory)).sample(0.0)
    if ic == "reference":
        return (r.x, r.y, r.theta, r.vx, r.vy, r.omega)
    return (r.x, r.y, r.theta, 0.0, 0.0, 0.0)


_SERIES = (
    "t",
    "x",
    "y",
    "theta",
    "vx",
    "vy",
    "omega",
    "x_ref",
    "y_ref",
    "theta_ref",
    "e1",
    "e2",
    "e_pos",
    "e_heading",
    "u_A",
    "u_P",
    "tau_r",
    "tau_l",
    "S_A",
    "S_P",
    "St_P",
    "alpha_hat",
    "pi_hat",
    "alpha_true",
    "pi_true",
    "mass",
    "robust_A",
    "robust_P",
    "v_cmd",
    "omega_cmd",
    "tau_applied_max",
)


@dataclass
class SimResult:
    """Metrics (JSON-ready), the run's time series (numpy arrays, one entry per sample) and timing."""

    config: SimConfig
    metrics: dict[str, Any]
    series: dict[str, np.ndarray] = field(repr=False)
    wall_s: float = 0.0

    @property
    def diverged(self) -> bool:
        return bool(self.metrics["diverged"])


def _settle_time(t: np.ndarray, e: np.ndarray, thr: float) -> float | None:
    """First sample time after which |e| stays below ``thr`` to the end; None if it never does."""
    if e.size == 0 or e[-1] >= thr:
        return None
    above = np.nonzero(e >= thr)[0]
    if above.size == 0:
        return float(t[0])
    return float(t[above[-1] + 1])


def compute_metrics(
    series: dict[str, np.ndarray],
    duration_s: float,
    diverged_at: float | None,
    trajectory_end_s: float | None = None,
    rest: tuple[float, float] = (0.01, math.radians(2.0)),
) -> dict[str, Any]:
    """Error metrics on the sampled run. RMS figures are over the last half of the tracking window:
    [0, planned duration], or [0, trajectory end] when the trajectory ends earlier."""
    t, e = series["t"], series["e_pos"]
    diverged = diverged_at is not None
    window_end = duration_s if trajectory_end_s is None else min(duration_s, trajectory_end_s)
    half = (t >= 0.5 * window_end) & (t <= window_end)
    if diverged or not half.any():
        rms_pos: float | None = None
        rms_head: float | None = None
    else:
        rms_pos = float(np.sqrt(np.mean(e[half] ** 2)))
        rms_head = float(np.sqrt(np.mean(series["e_heading"][half] ** 2)))
    taus = np.concatenate([np.abs(series["tau_r"]), np.abs(series["tau_l"])])
    applied = series["tau_applied_max"]
    finite = taus[np.isfinite(taus)]
    return {
        "rms_position_error_m": rms_pos,
        "max_position_error_m": float(np.max(e)) if e.size else None,
        "final_position_error_m": float(e[-1]) if e.size else None,
        "rms_heading_error_rad": rms_head,
        "settle_time_5cm_s": None if diverged else _settle_time(t, e, 0.05),
        "settle_time_1cm_s": None if diverged else _settle_time(t, e, 0.01),
        # what the wheels got: the controller's torques on the torque plant, the servo's on the ARCOS plant
        "peak_wheel_torque_nm": float(np.nanmax(applied)) if np.isfinite(applied).any() else None,
        "peak_controller_torque_nm": float(np.max(finite)) if finite.size else None,
        "robust_fraction_A": float(np.mean(series["robust_A"])) if t.size else None,
        "robust_fraction_P": float(np.mean(series["robust_P"])) if t.size else None,
        "final_alpha_hat": float(series["alpha_hat"][-1]) if t.size else None,
        "final_pi_hat": float(series["pi_hat"][-1]) if t.size else None,
        "final_alpha_true": float(series["alpha_true"][-1]) if t.size else None,
        "final_pi_true": float(series["pi_true"][-1]) if t.size else None,
        "diverged": diverged,
        "diverged_at_s": diverged_at,
        "samples": int(t.size),
        "rms_window_s": [0.5 * window_end, window_end],
        **_end_metrics(series, trajectory_end_s, rest),
    }


def _end_metrics(series: dict[str, np.ndarray], t_end: float | None, rest: tuple[float, float]) -> dict[str, Any]:
    """How the trajectory's end went: error at the last sample (against the held goal), when the
    robot came to rest after the end, and how far it moved after that (should be ~0)."""
    t = series["t"]
    out: dict[str, Any] = {
        "trajectory_end_s": t_end,
        "end_position_error_m": None,
        "time_to_rest_s": None,
        "motion_after_rest_m": None,
    }
    if t_end is None or t.size == 0 or t[-1] <= t_end:
        return out
    speed = np.hypot(series["vx"], series["vy"])
    still = (speed < rest[0]) & (np.abs(series["omega"]) < rest[1]) & (t > t_end)
    out["end_position_error_m"] = float(series["e_pos"][-1])
    idx = np.nonzero(still)[0]
    if idx.size:
        k = int(idx[0])
        out["time_to_rest_s"] = float(t[k] - t_end)
        out["motion_after_rest_m"] = float(np.sum(np.hypot(np.diff(series["x"][k:]), np.diff(series["y"][k:]))))
    return out


def simulate(cfg: SimConfig, progress: Callable[[float], None] | None = None) -> SimResult:
    """Run the closed loop; ``progress(fraction)`` is called every few percent."""
    p = cfg.params
    ctl_cfg = cfg.controller
    T = ctl_cfg.T
    traj = as_sampler(cfg.trajectory)
    x0 = initial_state(cfg, traj)
    traj = planned_sampler(cfg, x0, traj)
    t_end: float | None = traj.duration
    n = int(round(cfg.duration_s / T))
    refs = [traj.sample(k * T) for k in range(n + 2)]
    ctl = SlidingModeController(ctl_cfg, p)
    sched = cfg.mass
    torque = cfg.plant != "arcos"  # the controller's torques drive the plant directly
    odometry = cfg.measurement == "odometry"
    if cfg.plant == "torque":
        plant: Any = TorquePlant(p, sched, x0, method=cfg.integrator)
        mapper = None
        quantise = False
    elif cfg.plant == "euler":
        plant = _EulerPlant(p, sched, x0)
        mapper = None
        quantise = False
    else:
        servo = (
            cfg.servo
            if cfg.seed is None or cfg.servo.seed is not None
            else cfg.servo.model_copy(update={"seed": cfg.seed})
        )
        plant = ServoPlant(p, sched, servo, x0)
        mcfg = cfg.mapping_config()
        mapper = VelocityMapper(mcfg, T=T, alpha_n=p.alpha, pi_n=p.pi)
        quantise = mcfg.quantise
    cols: dict[str, list[float]] = {k: [] for k in _SERIES}
    ap = {k: v.append for k, v in cols.items()}
    max_e = cfg.max_error_m
    max_tau = cfg.max_torque_nm
    diverged_at: float | None = None
    every = max(1, n // 50)
    last_hat = (p.alpha, p.pi)
    t_wall = time.perf_counter()
    for k in range(n):
        t = round(k * T, 9)
        x = plant.state
        r0 = refs[k]
        e1, e2 = x[0] - r0.x, x[1] - r0.y
        e_pos = math.hypot(e1, e2)
        if not all(math.isfinite(v) for v in x) or not e_pos <= max_e:
            diverged_at = t
            break
        if t_end is not None and t > t_end:
            # the trajectory is over: stop as the service does (zero command, braking under the limits)
            applied = _brake(plant, cfg, torque, t)
            _record(
                ap,
                t,
                x,
                r0,
                _Stopped(last_hat),
                sched,
                p,
                0.0 if not torque else math.nan,
                0.0 if not torque else math.nan,
                applied,
            )
            continue
        xm = _odometry_state(plant) if odometry else x
        out, _, v_step, w_step = control_step(
            ctl, None if torque else mapper, xm, r0, refs[k + 1], refs[k + 2], quantise=quantise
        )
        last_hat = (out.alpha_hat, out.pi_hat)
        tr, tl = out.tau_r, out.tau_l
        if not (abs(tr) <= max_tau and abs(tl) <= max_tau):
            diverged_at = t
            big = max(abs(tr), abs(tl)) if torque else math.nan  # non-finite compares as not <= max_tau
            _record(ap, t, x, r0, out, sched, p, math.nan, math.nan, big)
            break
        if torque:
            plant.step(tr, tl, T)
            v_cmd = w_cmd = math.nan
            applied = max(abs(tr), abs(tl))
        else:
            v_cmd, w_cmd = v_step, w_step
            plant.set_velocity(v_cmd, w_cmd)
            applied = _servo_sample(plant, T)
        _record(ap, t, x, r0, out, sched, p, v_cmd, w_cmd, applied)
        if progress is not None and k % every == 0:
            progress(k / n)
    wall = time.perf_counter() - t_wall
    if progress is not None:
        progress(1.0)
    series = {k: np.asarray(v, dtype=float) for k, v in cols.items()}
    metrics = compute_metrics(series, cfg.duration_s, diverged_at, t_end)
    sim_time = (series["t"][-1] + T) if series["t"].size else 0.0
    metrics["wall_time_s"] = wall
    metrics["real_time_factor"] = (sim_time / wall) if wall > 0 else None
    metrics["initial_lateral_speed_m_s"] = lateral_speed(x0)
    metrics["config"] = cfg.summary(x0)
    return SimResult(cfg, metrics, series, wall)


def planned_sampler(cfg: SimConfig, x0: Sequence[float], traj: Trajectory | None = None) -> Trajectory:
    """The reference the run drives: a path spec with the smooth profile is planned from the
    initial state (approach segment if the robot is off the path's start), as the service does."""
    spec = cfg.trajectory
    traj = traj if traj is not None else as_sampler(spec)
    if not (isinstance(spec, _PathSpec) and spec.profile == "smooth"):
        return traj
    return plan(spec, start_pose(cfg, x0), cfg.limits)


def start_pose(cfg: SimConfig, x0: Sequence[float]) -> StartPose:
    """The planner's start from a simulator state: pose and the signed speed along the heading."""
    return StartPose(x0[0], x0[1], x0[2], x0[3] * math.cos(x0[2]) + x0[4] * math.sin(x0[2]))


class _Stopped:
    """The record of a sample after the trajectory's end (no controller step)."""

    u_A = u_P = tau_r = tau_l = S_A = S_P = St_P = 0.0
    branch_A = branch_P = "stopped"

    def __init__(self, hats: tuple[float, float]) -> None:
        self.alpha_hat, self.pi_hat = hats


def _brake(plant: Any, cfg: SimConfig, torque: bool, t: float = 0.0) -> float:
    """One sample of braking to rest; returns the peak applied wheel torque.

    ARCOS plant: VEL 0 / RVEL 0, the servo decelerates under its own limits (as the firmware does
    after the service's zero command). Torque and Euler plants: the torques that remove the speed
    and turn rate within one sample, capped at the profile's accelerations (a brake knows its
    robot: the true mass of the moment).
    """
    T = cfg.controller.T
    if not torque:
        plant.set_velocity(0.0, 0.0)
        return _servo_sample(plant, T)
    x = plant.state
    v = longitudinal_speed(x)
    lim = cfg.limits
    dv = -math.copysign(min(abs(v), lim.max_accel_m_s2 * T), v)
    dw = -math.copysign(min(abs(x[5]), lim.max_turn_accel_rad_s2 * T), x[5])
    p = cfg.params
    m = cfg.mass.mass_at(t)
    u_P = dv / (T * p.pi_for_mass(m))
    u_A = dw / (T * p.alpha_for_mass(m))
    tr, tl = 0.5 * (u_P + u_A), 0.5 * (u_P - u_A)
    plant.step(tr, tl, T)
    return max(abs(tr), abs(tl))


def _servo_sample(plant: ServoPlant, T: float) -> float:
    """Advance the ARCOS plant one controller sample in servo-sized pieces; the peak applied wheel torque."""
    n_servo = max(1, int(round(T / plant.config.servo_dt_s)))
    applied = 0.0
    for _ in range(n_servo):
        plant.advance(T / n_servo)
        a = plant.applied_torques
        applied = max(applied, abs(a[0]), abs(a[1]))
    return applied


def _record(
    ap: dict[str, Callable[[float], None]],
    t: float,
    x: Sequence[float],
    r: Any,
    out: Any,
    sched: MassSchedule,
    p: RobotParams,
    v_cmd: float,
    w_cmd: float,
    applied: float,
) -> None:
    m = sched.mass_at(t)
    ap["t"](t)
    ap["x"](x[0])
    ap["y"](x[1])
    ap["theta"](x[2])
    ap["vx"](x[3])
    ap["vy"](x[4])
    ap["omega"](x[5])
    ap["x_ref"](r.x)
    ap["y_ref"](r.y)
    ap["theta_ref"](r.theta)
    e1, e2 = x[0] - r.x, x[1] - r.y  # true errors (the controller may have seen odometry)
    ap["e1"](e1)
    ap["e2"](e2)
    ap["e_pos"](math.hypot(e1, e2))
    ap["e_heading"](wrap_angle(x[2] - r.theta))
    ap["u_A"](out.u_A)
    ap["u_P"](out.u_P)
    ap["tau_r"](out.tau_r)
    ap["tau_l"](out.tau_l)
    ap["S_A"](out.S_A)
    ap["S_P"](out.S_P)
    ap["St_P"](out.St_P)
    ap["alpha_hat"](out.alpha_hat)
    ap["pi_hat"](out.pi_hat)
    ap["alpha_true"](p.alpha_for_mass(m))
    ap["pi_true"](p.pi_for_mass(m))
    ap["mass"](m)
    ap["robust_A"](1.0 if out.branch_A == "robust" else 0.0)  # "stopped" counts as not robust
    ap["robust_P"](1.0 if out.branch_P == "robust" else 0.0)
    ap["v_cmd"](v_cmd)
    ap["omega_cmd"](w_cmd)
    ap["tau_applied_max"](applied)


def _odometry_state(plant: ServoPlant) -> tuple[float, ...]:
    """What a robot reports: encoder pose and the speeds of its measured wheel velocities."""
    ox, oy, oth = plant.odometry
    vl, vr = plant.measured_wheel_speeds
    v = 0.5 * (vl + vr)
    return (ox, oy, oth, v * math.cos(oth), v * math.sin(oth), (vr - vl) / plant.params.axle_distance_m)


class _EulerPlant:
    """Model (4) as a plant: the model the paper's controller was designed on (diagnostic)."""

    def __init__(self, params: RobotParams, mass: MassSchedule, x0: Sequence[float]) -> None:
        self.params = params
        self.mass = mass
        self._x: State = _state6(x0)
        self._t = 0.0

    @property
    def state(self) -> tuple[float, ...]:
        x = self._x
        return (x[0], x[1], wrap_angle(x[2]), x[3], x[4], x[5])

    def step(self, tau_r: float, tau_l: float, T: float) -> None:
        m = self.mass.mass_at(self._t)
        p = self.params
        self._x = project_nonholonomic(
            euler_step(self._x, tau_r - tau_l, tau_r + tau_l, p.alpha_for_mass(m), p.pi_for_mass(m), T)
        )
        self._t += T
