"""A live Foxglove view of one robot: a Foxglove WebSocket server (`foxglove-sdk`) fed from Zenoh
(or from a recording), outside the robot service.

Channels (all under `/p3dx/<robot>/` on the Foxglove side):

    tf          foxglove.FrameTransform   odom -> base_link from the measured pose
    pose        foxglove.PoseInFrame      measured pose in `odom`
    reference   foxglove.PoseInFrame      reference pose in `odom`
    scene       foxglove.SceneUpdate      path and reference path (line strips), the footprint, sonar hits
    errors / command / estimates / loop / sonar   JSON, plot-ready (one number per field)
    state       JSON, the `StateChange` payload with its schema
    events      foxglove.Log              faults, e-stops, rejections (Log panel)
    telemetry   JSON, the whole `Telemetry` payload with its schema (Raw Messages panel, any plot)

View-only: a Foxglove client cannot publish or call anything (no ClientPublish / Services
capability). See docs/data.md for why teleop is not offered here.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    import zenoh

    from p3dx_rt.services.runtime.api import JSON


log = logging.getLogger("p3dx_rt.view")

#: P3-DX body (m): length, width, height; the origin is the wheel axle centre, ~ -0.04 m from the body centre.
FOOTPRINT = (0.455, 0.381, 0.237, -0.04)
PATH_POINTS = 2000
PATH_STEP_M = 0.01
PLOTS = ("errors", "command", "estimates", "loop", "sonar")


def _quat(theta: float) -> tuple[float, float, float, float]:
    return 0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2)


def _f(v: object) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def _plot_schema(title: str, fields: tuple[str, ...]) -> JSON:
    return {"title": title, "type": "object", "properties": {f: {"type": ["number", "null"]} for f in fields}}


_ERRORS = ("position_error_m", "heading_error_rad", "e1", "e2", "heading_error")
_COMMAND = ("v_cmd_m_s", "v_meas_m_s", "omega_cmd_rad_s", "omega_meas_rad_s")
_ESTIMATES = ("alpha_hat", "pi_hat", "dA_hat", "dP_hat", "S_A", "S_P")
_LOOP = ("lateness_ms", "sip_age_ms", "compute_ms", "write_ms", "total_ms", "misses")


class _HasTopic(Protocol):
    def topic(self) -> str: ...


class View:
    """Turns the robot's payloads into Foxglove messages on one `foxglove.Context`."""

    def __init__(self, robot_id: str, context: Any | None = None) -> None:
        import foxglove
        from foxglove.channels import FrameTransformChannel, LogChannel, PoseInFrameChannel, SceneUpdateChannel

        from p3dx_rt import schemas as S

        self.robot_id = robot_id
        self.context = context if context is not None else foxglove.Context()
        ctx, p = self.context, f"/p3dx/{robot_id}"
        self.tf = FrameTransformChannel(f"{p}/tf", context=ctx)
        self.pose = PoseInFrameChannel(f"{p}/pose", context=ctx)
        self.reference = PoseInFrameChannel(f"{p}/reference", context=ctx)
        self.scene = SceneUpdateChannel(f"{p}/scene", context=ctx)
        self.events = LogChannel(f"{p}/events", context=ctx)
        self.plots = {
            "errors": foxglove.Channel(f"{p}/errors", schema=_plot_schema("errors", _ERRORS), context=ctx),
            "command": foxglove.Channel(
                f"{p}/command", schema=_plot_schema("command vs measured", _COMMAND), context=ctx
            ),
            "estimates": foxglove.Channel(f"{p}/estimates", schema=_plot_schema("estimates", _ESTIMATES), context=ctx),
            "loop": foxglove.Channel(f"{p}/loop", schema=_plot_schema("loop", _LOOP), context=ctx),
            "sonar": foxglove.Channel(
                f"{p}/sonar",
                schema={
                    "type": "object",
                    "properties": {"ranges_m": {"type": "array", "items": {"type": ["number", "null"]}}},
                },
                context=ctx,
            ),
        }
        self.state = foxglove.Channel(f"{p}/state", schema=S.StateChange.model_json_schema(), context=ctx)
        self.telemetry = foxglove.Channel(f"{p}/telemetry", schema=S.Telemetry.model_json_schema(), context=ctx)
        self.path: deque[tuple[float, float]] = deque(maxlen=PATH_POINTS)
        self.ref_path: deque[tuple[float, float]] = deque(maxlen=PATH_POINTS)
        self.sonar: dict[int, float] = {}
        self._last_pose: tuple[float, float, float] | None = None
        self.counts: dict[str, int] = {}

    def topics(self) -> list[str]:
        chans: list[_HasTopic] = [
            self.tf,
            self.pose,
            self.reference,
            self.scene,
            self.events,
            self.state,
            self.telemetry,
            *self.plots.values(),
        ]
        return [c.topic() for c in chans]

    # ------------------------------------------------------------------ payloads in
    def on_payload(self, kind: str, d: dict[str, Any], log_ns: int) -> None:
        """One robot payload (`telemetry`, `odom`, `state`, `events`) received at `log_ns`."""
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if kind == "telemetry":
            self._telemetry(d, log_ns)
        elif kind == "odom":
            self._odom(d, log_ns)
        elif kind == "state":
            self.state.log(d, log_time=log_ns)
        elif kind == "events":
            self._event(d, log_ns)

    def _stamp(self, log_ns: int) -> Any:
        from foxglove.messages import Timestamp

        return Timestamp(sec=log_ns // 1_000_000_000, nsec=log_ns % 1_000_000_000)

    def _pose_msgs(self, pose: dict[str, Any], log_ns: int, channel: Any) -> tuple[float, float, float] | None:
        from foxglove.messages import Pose, PoseInFrame, Quaternion, Vector3

        x, y, th = _f(pose.get("x")), _f(pose.get("y")), _f(pose.get("theta"))
        if x is None or y is None or th is None:
            return None
        qx, qy, qz, qw = _quat(th)
        channel.log(
            PoseInFrame(
                timestamp=self._stamp(log_ns),
                frame_id="odom",
                pose=Pose(position=Vector3(x=x, y=y, z=0.0), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw)),
            ),
            log_time=log_ns,
        )
        return x, y, th

    def _telemetry(self, d: dict[str, Any], log_ns: int) -> None:
        from foxglove.messages import FrameTransform, Quaternion, Vector3

        self.telemetry.log(d, log_time=log_ns)
        pose = d.get("pose") if isinstance(d.get("pose"), dict) else None
        ref = d.get("reference") if isinstance(d.get("reference"), dict) else None
        got = self._pose_msgs(pose, log_ns, self.pose) if pose else None
        if got:
            x, y, th = got
            qx, qy, qz, qw = _quat(th)
            self.tf.log(
                FrameTransform(
                    timestamp=self._stamp(log_ns),
                    parent_frame_id="odom",
                    child_frame_id="base_link",
                    translation=Vector3(x=x, y=y, z=0.0),
                    rotation=Quaternion(x=qx, y=qy, z=qz, w=qw),
                ),
                log_time=log_ns,
            )
            self._last_pose = got
            _append(self.path, x, y)
        rgot = self._pose_msgs(ref, log_ns, self.reference) if ref else None
        if rgot:
            _append(self.ref_path, rgot[0], rgot[1])
        cmd, vel = d.get("command") or {}, d.get("velocity") or {}
        errs = {
            **(d.get("errors") or {}),
            "position_error_m": d.get("position_error_m"),
            "heading_error_rad": d.get("heading_error_rad"),
        }
        self.plots["errors"].log({k: _f(errs.get(k)) for k in _ERRORS}, log_time=log_ns)
        self.plots["command"].log(
            {
                "v_cmd_m_s": _f(cmd.get("v_m_s")),
                "v_meas_m_s": _f(vel.get("v")),
                "omega_cmd_rad_s": _f(cmd.get("omega_rad_s")),
                "omega_meas_rad_s": _f(vel.get("omega")),
            },
            log_time=log_ns,
        )
        est = {**(d.get("estimates") or {}), **(d.get("sliding") or {})}
        self.plots["estimates"].log({k: _f(est.get(k)) for k in _ESTIMATES}, log_time=log_ns)
        loop = d.get("loop") or {}
        self.plots["loop"].log({k: _f(loop.get(k)) for k in _LOOP}, log_time=log_ns)
        self._scene(log_ns)

    def _odom(self, d: dict[str, Any], log_ns: int) -> None:
        changed = False
        for item in d.get("sonar") or []:
            if isinstance(item, (list, tuple)) and len(item) == 2 and isinstance(item[0], int) and 0 <= item[0] < 16:
                r = _f(item[1])
                if r is not None:
                    self.sonar[item[0]] = r
                    changed = True
        if changed:
            self.plots["sonar"].log({"ranges_m": [self.sonar.get(i) for i in range(16)]}, log_time=log_ns)
            self._scene(log_ns)  # new echoes show at once, not at the next telemetry sample
        pose = d.get("pose")
        if self._last_pose is None and isinstance(pose, dict):  # no telemetry yet: place the robot from odom
            got = self._pose_msgs(pose, log_ns, self.pose)
            if got:
                self._last_pose = got

    def _event(self, d: dict[str, Any], log_ns: int) -> None:
        from foxglove.messages import Log, LogLevel

        kind = str(d.get("kind", "event"))
        level = {
            "fault": LogLevel.Error,
            "estop": LogLevel.Fatal,
            "deadline_escalation": LogLevel.Error,
            "warning": LogLevel.Warning,
            "rejected": LogLevel.Warning,
        }.get(kind, LogLevel.Info)
        self.events.log(
            Log(
                timestamp=self._stamp(log_ns), level=level, name=kind, message=f"{kind}: {d.get('message', '')}"[:2000]
            ),
            log_time=log_ns,
        )

    def _scene(self, log_ns: int) -> None:
        from foxglove.messages import (
            Color,
            CubePrimitive,
            LinePrimitive,
            Point3,
            Pose,
            Quaternion,
            SceneEntity,
            SceneUpdate,
            SpherePrimitive,
            Vector3,
        )

        ts = self._stamp(log_ns)
        ident = Pose(position=Vector3(x=0, y=0, z=0), orientation=Quaternion(x=0, y=0, z=0, w=1))
        ents = [
            SceneEntity(
                timestamp=ts,
                frame_id="odom",
                id="path",
                lines=[
                    LinePrimitive(
                        pose=ident,
                        thickness=0.02,
                        points=[Point3(x=x, y=y, z=0.0) for x, y in self.path],
                        color=Color(r=0.1, g=0.5, b=1.0, a=1.0),
                    )
                ],
            ),
            SceneEntity(
                timestamp=ts,
                frame_id="odom",
                id="reference_path",
                lines=[
                    LinePrimitive(
                        pose=ident,
                        thickness=0.01,
                        points=[Point3(x=x, y=y, z=0.0) for x, y in self.ref_path],
                        color=Color(r=1.0, g=0.6, b=0.1, a=1.0),
                    )
                ],
            ),
        ]
        length, width, height, dx = FOOTPRINT
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id="base_link",
                id="footprint",
                frame_locked=True,
                cubes=[
                    CubePrimitive(
                        pose=Pose(
                            position=Vector3(x=dx, y=0, z=height / 2), orientation=Quaternion(x=0, y=0, z=0, w=1)
                        ),
                        size=Vector3(x=length, y=width, z=height),
                        color=Color(r=0.8, g=0.1, b=0.1, a=0.6),
                    )
                ],
            )
        )
        hits = self._sonar_hits()
        if hits:
            ents.append(
                SceneEntity(
                    timestamp=ts,
                    frame_id="base_link",
                    id="sonar",
                    frame_locked=True,
                    spheres=[
                        SpherePrimitive(
                            pose=Pose(position=Vector3(x=x, y=y, z=0.2), orientation=Quaternion(x=0, y=0, z=0, w=1)),
                            size=Vector3(x=0.05, y=0.05, z=0.05),
                            color=Color(r=0.1, g=0.8, b=0.2, a=1.0),
                        )
                        for x, y in hits
                    ],
                )
            )
        self.scene.log(SceneUpdate(entities=ents), log_time=log_ns)

    def _sonar_hits(self) -> list[tuple[float, float]]:
        """Sonar echoes in base_link (m), from the P3-DX sonar ring geometry."""
        from p3dx_rt.drivers.fake import P3DX_SONARS, SONAR_MAX_MM

        out = []
        for i, r in self.sonar.items():
            if r <= 0 or r >= SONAR_MAX_MM / 1000.0 or i >= len(P3DX_SONARS):
                continue
            sx, sy, sdeg = P3DX_SONARS[i]
            a = math.radians(sdeg)
            out.append((sx / 1000.0 + r * math.cos(a), sy / 1000.0 + r * math.sin(a)))
        return out


def _append(path: deque[tuple[float, float]], x: float, y: float) -> None:
    if not path or math.hypot(x - path[-1][0], y - path[-1][1]) >= PATH_STEP_M:
        path.append((x, y))


class Feed(threading.Thread):
    """Hands payloads from Zenoh threads to the view on one thread (bounded queue, drop + count)."""

    def __init__(self, view: View, queue_max: int = 1000) -> None:
        super().__init__(name="p3dx-view", daemon=True)
        self.view = view
        self.q: queue.Queue[tuple[str, bytes, int] | None] = queue.Queue(maxsize=queue_max)
        self.dropped = 0
        self.bad = 0

    def submit(self, kind: str, data: bytes, log_ns: int) -> None:
        try:
            self.q.put_nowait((kind, data, log_ns))
        except queue.Full:
            self.dropped += 1

    def run(self) -> None:
        from p3dx_rt.services.data.record_mcap import strict_loads

        while True:
            item = self.q.get()
            if item is None:
                return
            kind, data, log_ns = item
            try:
                d = strict_loads(data)
                if not isinstance(d, dict):
                    raise ValueError("not an object")
                self.view.on_payload(kind, d, log_ns)
            except Exception:  # noqa: BLE001 - a bad sample must not end the view
                self.bad += 1

    def stop(self) -> None:
        self.q.put(None)
        self.join(2.0)


def subscribe(
    session: zenoh.Session, prefix: str, feed: Feed, clock_ns: Callable[[], int]
) -> list[zenoh.Subscriber[None]]:
    """Zenoh subscribers for the robot's outbound keys, feeding `feed`."""
    subs = []
    for kind in ("telemetry", "odom", "state", "events"):

        def cb(sample: zenoh.Sample, kind: str = kind) -> None:
            feed.submit(kind, sample.payload.to_bytes(), clock_ns())

        subs.append(session.declare_subscriber(f"{prefix}/{kind}", cb))
    return subs


def start_server(view: View, host: str, port: int) -> Any:
    """The Foxglove WebSocket server for `view` (view-only: no client capabilities), on (host, port)
    for clients offering either subprotocol name: the SDK server listens on a private loopback port
    behind `foxglove_shim.SubprotocolShim` (the SDK accepts only `foxglove.sdk.v1`)."""
    import foxglove

    from p3dx_rt.services.data.foxglove_shim import SubprotocolShim

    sdk = foxglove.start_server(
        name=f"p3dx-rt {view.robot_id}", host="127.0.0.1", port=0, context=view.context, capabilities=[]
    )
    try:
        return SubprotocolShim(sdk, host, port)
    except BaseException:
        sdk.stop()
        raise
