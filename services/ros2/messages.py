"""ROS 2 messages built from the service's data: odometry, tf, joints, sonar, battery, diagnostics.

Pure functions of their inputs (plus a little state that integrates wheel angles and odometry
uncertainty), CDR through `wire.Codec`. Runs on the ROS 2 interface's worker thread, never on
the service's loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import pairwise
from typing import TYPE_CHECKING, Any

import numpy as np

from p3dx_rt.params import P3DX_SONARS_MM_DEG, RobotParams
from p3dx_rt.services.ros2.wire import Codec

if TYPE_CHECKING:
    from collections.abc import Iterable, Sequence

    from p3dx_rt.services.runtime.api import JSON
    from p3dx_rt.state import RobotState


# P3-DX geometry. Sonar poses (x, y forward/left in mm, heading in deg) are the robot's published
# table (the fake robot uses the same one); heights are the ring's approximate mounting height.
P3DX_SONARS: tuple[tuple[float, float, float], ...] = P3DX_SONARS_MM_DEG
SONAR_HEIGHT_M = 0.21
SONAR_MAX_RANGE_M = 5.0
# wheel radius and axle distance as the project's model has them (p3dx_rt.params)
WHEEL_RADIUS_M = RobotParams().wheel_radius_m
WHEEL_SEPARATION_M = RobotParams().axle_distance_m

# Odometry uncertainty model (variances; see docs/ros2.md): position grows with path length,
# heading with path length and with the angle turned; unobserved axes are "unknown".
VAR_XY_PER_M = 4e-4  # (2 cm)^2 per metre driven
VAR_YAW_PER_M = 1e-4  # (0.01 rad)^2 per metre driven
VAR_YAW_PER_RAD = 1e-3  # (0.032 rad)^2 per radian turned
VAR_FLOOR = 1e-6
VAR_UNOBSERVED = 1e6
VAR_V = 1e-4  # (1 cm/s)^2: encoder velocity, mm/s quantised, 10 Hz
VAR_W = 4e-4  # (0.02 rad/s)^2

# 12 V lead-acid (AGM/VRLA) state of charge vs rest voltage, 25 degC; under load it reads low.
LEAD_ACID_12V: tuple[tuple[float, float], ...] = (
    (10.50, 0.00),
    (11.31, 0.10),
    (11.58, 0.20),
    (11.75, 0.30),
    (11.90, 0.40),
    (12.06, 0.50),
    (12.20, 0.60),
    (12.32, 0.70),
    (12.42, 0.80),
    (12.50, 0.90),
    (12.70, 1.00),
)


def charge_fraction(volts: float | None) -> float:
    """State of charge 0..1 from the lead-acid curve; NaN when no voltage is known."""
    if volts is None or not math.isfinite(volts) or volts <= 1.0:
        return math.nan
    pts = LEAD_ACID_12V
    if volts <= pts[0][0]:
        return 0.0
    if volts >= pts[-1][0]:
        return 1.0
    for (v0, c0), (v1, c1) in pairwise(pts):
        if volts <= v1:
            return c0 + (c1 - c0) * (volts - v0) / (v1 - v0)
    return 1.0


def yaw_quaternion(theta: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(theta / 2.0), math.cos(theta / 2.0))


@dataclass
class OdomState:
    """What the builder integrates between SIPs."""

    last: tuple[float, float, float, float] | None = None  # t, x, y, theta
    path_m: float = 0.0
    turned_rad: float = 0.0
    wheel_pos: list[float] = field(default_factory=lambda: [0.0, 0.0])

    def update(self, t: float, x: float, y: float, theta: float, vl: float, vr: float) -> None:
        if self.last is not None:
            t0, x0, y0, th0 = self.last
            step = math.hypot(x - x0, y - y0)
            if step < 1.0:  # a reconnect can re-zero odometry: no credit for the jump
                self.path_m += step
            self.turned_rad += abs(math.remainder(theta - th0, 2 * math.pi))
            dt = t - t0
            if 0.0 < dt < 1.0:
                self.wheel_pos[0] += vl * dt / WHEEL_RADIUS_M
                self.wheel_pos[1] += vr * dt / WHEEL_RADIUS_M
        self.last = (t, x, y, theta)

    def pose_covariance(self) -> np.ndarray:
        var_xy = VAR_FLOOR + VAR_XY_PER_M * self.path_m
        var_yaw = VAR_FLOOR + VAR_YAW_PER_M * self.path_m + VAR_YAW_PER_RAD * self.turned_rad
        return np.diag([var_xy, var_xy, VAR_UNOBSERVED, VAR_UNOBSERVED, VAR_UNOBSERVED, var_yaw]).ravel()


TWIST_COVARIANCE = np.diag([VAR_V, VAR_FLOOR, VAR_UNOBSERVED, VAR_UNOBSERVED, VAR_UNOBSERVED, VAR_W]).ravel()


def _f(v: object, default: float = 0.0) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return default
    return float(v)


class Builder:
    """Builds CDR payloads for one node (frame prefix, distro)."""

    def __init__(self, codec: Codec, frame_prefix: str = "", node_name: str = "p3dx_driver") -> None:
        self.c = codec
        self.p = frame_prefix
        self.node_name = node_name
        self.odom = OdomState()
        self.frame_odom = f"{frame_prefix}odom"
        self.frame_base = f"{frame_prefix}base_link"
        self.joint_names = [f"{frame_prefix}left_wheel_joint", f"{frame_prefix}right_wheel_joint"]

    # ------------------------------------------------------------------ helpers
    def stamp(self, t_ns: int) -> Any:
        return self.c.msg("builtin_interfaces/msg/Time", sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)

    def header(self, t_ns: int, frame: str) -> Any:
        return self.c.msg("std_msgs/msg/Header", stamp=self.stamp(t_ns), frame_id=frame)

    def _vec(self, x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Any:
        return self.c.msg("geometry_msgs/msg/Vector3", x=x, y=y, z=z)

    def _tf(self, t_ns: int, parent: str, child: str, x: float, y: float, z: float, yaw: float) -> Any:
        qx, qy, qz, qw = yaw_quaternion(yaw)
        return self.c.msg(
            "geometry_msgs/msg/TransformStamped",
            header=self.header(t_ns, parent),
            child_frame_id=child,
            transform=self.c.msg(
                "geometry_msgs/msg/Transform",
                translation=self._vec(x, y, z),
                rotation=self.c.msg("geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=qw),
            ),
        )

    # ------------------------------------------------------------------ per SIP
    def per_sip(self, st: RobotState, t_ns: int) -> dict[str, bytes]:
        """odom, tf, joint_states and (when sonars fired) sonar, from one SIP's `RobotState`."""
        c = self.c
        x, y, th, v, w = st.x, st.y, st.theta, st.v, st.omega
        vl, vr = st.v_left, st.v_right
        self.odom.update(st.t, x, y, th, vl, vr)
        qx, qy, qz, qw = yaw_quaternion(th)
        pose = c.msg(
            "geometry_msgs/msg/Pose",
            position=c.msg("geometry_msgs/msg/Point", x=x, y=y, z=0.0),
            orientation=c.msg("geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=qw),
        )
        odom = c.msg(
            "nav_msgs/msg/Odometry",
            header=self.header(t_ns, self.frame_odom),
            child_frame_id=self.frame_base,
            pose=c.msg("geometry_msgs/msg/PoseWithCovariance", pose=pose, covariance=self.odom.pose_covariance()),
            twist=c.msg(
                "geometry_msgs/msg/TwistWithCovariance",
                twist=c.msg("geometry_msgs/msg/Twist", linear=self._vec(v), angular=self._vec(z=w)),
                covariance=TWIST_COVARIANCE.copy(),
            ),
        )
        out = {"odom": c.serialize(odom, "nav_msgs/msg/Odometry")}
        tf = c.msg(
            "tf2_msgs/msg/TFMessage", transforms=[self._tf(t_ns, self.frame_odom, self.frame_base, x, y, 0.0, th)]
        )
        out["tf"] = c.serialize(tf, "tf2_msgs/msg/TFMessage")
        js = c.msg(
            "sensor_msgs/msg/JointState",
            header=self.header(t_ns, self.frame_base),
            name=list(self.joint_names),
            position=np.array(self.odom.wheel_pos, dtype=np.float64),
            velocity=np.array([vl / WHEEL_RADIUS_M, vr / WHEEL_RADIUS_M], dtype=np.float64),
            effort=np.zeros(0, dtype=np.float64),
        )
        out["joint_states"] = c.serialize(js, "sensor_msgs/msg/JointState")
        sonar = self.sonar_cloud(st.sonar, t_ns)
        if sonar is not None:
            out["sonar"] = sonar
        return out

    def sonar_points(self, readings: Iterable[Sequence[float]]) -> np.ndarray:
        """(N, 3) float32 points in base_link for the readings that saw an echo (< max range)."""
        pts = []
        for item in readings:
            try:
                n, r = int(item[0]), float(item[1])
            except (TypeError, ValueError, IndexError):
                continue
            if not 0 <= n < len(P3DX_SONARS) or not math.isfinite(r) or not 0.0 < r < SONAR_MAX_RANGE_M:
                continue
            sx, sy, sdeg = P3DX_SONARS[n]
            a = math.radians(sdeg)
            pts.append((sx / 1000.0 + r * math.cos(a), sy / 1000.0 + r * math.sin(a), SONAR_HEIGHT_M))
        return np.asarray(pts, dtype=np.float32).reshape(-1, 3)

    def sonar_cloud(self, readings: Iterable[Sequence[float]], t_ns: int) -> bytes | None:
        pts = self.sonar_points(readings)
        if len(pts) == 0:
            return None
        c = self.c
        fields = [
            c.msg("sensor_msgs/msg/PointField", name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")
        ]
        cloud = c.msg(
            "sensor_msgs/msg/PointCloud2",
            header=self.header(t_ns, self.frame_base),
            height=1,
            width=len(pts),
            fields=fields,
            is_bigendian=False,
            point_step=12,
            row_step=12 * len(pts),
            data=np.frombuffer(pts.astype("<f4").tobytes(), dtype=np.uint8),
            is_dense=True,
        )
        return c.serialize(cloud, "sensor_msgs/msg/PointCloud2")

    # ------------------------------------------------------------------ static / slow
    def tf_static(self, t_ns: int) -> bytes:
        tfs = []
        for n, (sx, sy, sdeg) in enumerate(P3DX_SONARS):
            tfs.append(
                self._tf(
                    t_ns,
                    self.frame_base,
                    f"{self.p}sonar_{n}",
                    sx / 1000.0,
                    sy / 1000.0,
                    SONAR_HEIGHT_M,
                    math.radians(sdeg),
                )
            )
        half = WHEEL_SEPARATION_M / 2.0
        tfs.append(self._tf(t_ns, self.frame_base, f"{self.p}left_wheel", 0.0, half, WHEEL_RADIUS_M, 0.0))
        tfs.append(self._tf(t_ns, self.frame_base, f"{self.p}right_wheel", 0.0, -half, WHEEL_RADIUS_M, 0.0))
        return self.c.serialize(self.c.msg("tf2_msgs/msg/TFMessage", transforms=tfs), "tf2_msgs/msg/TFMessage")

    def battery(self, volts: float | None, t_ns: int) -> bytes:
        c = self.c
        B = c.types["sensor_msgs/msg/BatteryState"]
        present = volts is not None and math.isfinite(volts) and volts > 1.0
        tech = getattr(B, "POWER_SUPPLY_TECHNOLOGY_VRLA", B.POWER_SUPPLY_TECHNOLOGY_UNKNOWN)
        nan = math.nan
        kw: JSON = dict(
            header=self.header(t_ns, self.frame_base),
            voltage=float(volts) if present and volts is not None else nan,
            current=nan,
            charge=nan,
            capacity=nan,
            design_capacity=nan,
            percentage=charge_fraction(volts),
            power_supply_status=B.POWER_SUPPLY_STATUS_UNKNOWN,
            power_supply_health=B.POWER_SUPPLY_HEALTH_UNKNOWN,
            power_supply_technology=tech,
            present=present,
            cell_voltage=np.zeros(0, dtype=np.float32),
            cell_temperature=np.zeros(0, dtype=np.float32),
            location="",
            serial_number="",
        )
        if "temperature" in dict(c.store.fielddefs["sensor_msgs/msg/BatteryState"][1]):
            kw["temperature"] = nan
        return c.serialize(c.msg("sensor_msgs/msg/BatteryState", **kw), "sensor_msgs/msg/BatteryState")

    def motors(self, enabled: bool) -> bytes:
        return self.c.serialize(self.c.msg("std_msgs/msg/Bool", data=bool(enabled)), "std_msgs/msg/Bool")

    def diagnostics(self, statuses: list[tuple[int, str, str, JSON]], t_ns: int) -> bytes:
        """`statuses`: (level 0 OK / 1 WARN / 2 ERROR / 3 STALE, name, message, key/values)."""
        c = self.c
        items = []
        for level, name, message, values in statuses:
            kvs = [c.msg("diagnostic_msgs/msg/KeyValue", key=str(k), value=_kv(v)) for k, v in values.items()]
            items.append(
                c.msg(
                    "diagnostic_msgs/msg/DiagnosticStatus",
                    level=np.uint8(level).item(),
                    name=f"{self.node_name}: {name}",
                    message=message[:500],
                    hardware_id=self.p.rstrip("/") or "p3dx",
                    values=kvs,
                )
            )
        arr = c.msg("diagnostic_msgs/msg/DiagnosticArray", header=self.header(t_ns, ""), status=items)
        return c.serialize(arr, "diagnostic_msgs/msg/DiagnosticArray")


def _kv(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)[:200]
