"""The typed telemetry records and the `Telemetry` part, without a service.

The record's two renderings must agree with the dict path they replace: the listener dict key for
key, and the Zenoh payload byte for byte (the bridge now builds it from the record).
"""

from __future__ import annotations

import math
from typing import Any

import pytest
from support import service_config
from support.clock import VirtualClock

from p3dx_rt import schemas as S
from p3dx_rt.control_step import control_step
from p3dx_rt.loopstats import TickStats
from p3dx_rt.payloads import odom_payload, telemetry_payload
from p3dx_rt.records import TelemetryRecord, odom_fields
from p3dx_rt.reference import RefSample
from p3dx_rt.services.runtime.robot_service import _default_controller
from p3dx_rt.services.runtime.telemetry import Telemetry, state_dict
from p3dx_rt.state import RobotState

ST = RobotState(
    t=10.0,
    seq=42,
    x=0.5,
    y=-0.25,
    theta=3.1,
    v=0.2,
    omega=-0.1,
    v_left=0.19,
    v_right=0.21,
    battery_v=12.6,
    motors_enabled=True,
    moving=True,
    bumpers_front=0b101,
    flags=0x23,
    sonar=((1, 0.8), (4, 2.5)),
    fault_flags=None,
)
REF = RefSample(0.55, -0.2, -3.1, 0.1, 0.0, 0.0)
TICK = TickStats(
    k=7, t=10.01, trigger="sip", wake_lateness=0.0, sip_age=0.01, sip_seq=42, compute=2e-4, write=3e-5, total=4e-4
)
GUARD = {"enabled": True, "v_max_fwd": 0.7, "limited": False}


def _out() -> Any:
    ctl, mapper = _default_controller(service_config("fake://", loop={"period_s": 0.1}))
    x = (ST.x, ST.y, ST.theta, ST.v * math.cos(ST.theta), ST.v * math.sin(ST.theta), ST.omega)
    return control_step(ctl, mapper, x, REF, REF, REF).out


def _records() -> list[TelemetryRecord]:
    out = _out()
    cmd = (0.2, -0.1, 200, -6)
    args: list[dict[str, Any]] = [
        {"st": ST, "ref": REF, "out": out},
        {"st": ST, "ref": None, "out": None},  # teleop: no reference, no step
        {"st": None, "ref": None, "out": None},  # no state yet
        {"st": ST, "ref": REF, "out": None},
    ]
    recs = [
        TelemetryRecord.build(TICK, state="RUNNING", command=cmd, misses=3, guard=GUARD, **a)  # type: ignore[arg-type]
        for a in args
    ]
    late = TickStats(k=0, t=11.0, trigger="window-timeout", wake_lateness=0.002, sip_age=None, sip_seq=None,
                     compute=0.0, write=0.0, total=math.inf)  # fmt: skip
    recs.append(
        TelemetryRecord.build(late, state="READY", st=None, ref=None, out=None, command=cmd, misses=0, guard={})
    )
    return recs


def _wire(model: type[S._Outbound], fields: dict[str, Any]) -> bytes:
    return model.model_validate(S.sanitize(fields)).to_json()


@pytest.mark.parametrize("i", range(5))
def test_the_record_payload_is_the_same_bytes_as_the_dict_path(i: int) -> None:
    rec = _records()[i]
    assert _wire(S.Telemetry, rec.payload("r1")) == _wire(S.Telemetry, telemetry_payload("r1", rec.as_dict()))
    assert rec.payload("r1") == telemetry_payload("r1", rec.as_dict())


def test_the_listener_dict_keeps_its_keys_and_values() -> None:
    rec = _records()[0]
    d = rec.as_dict()
    assert list(d) == [
        "t", "k", "state", "pose", "velocity", "reference", "position_error_m", "command", "tick",
        "battery_v", "misses", "guard", "controller",
    ]  # fmt: skip
    assert d["t"] == TICK.t and d["k"] == 7 and d["state"] == "RUNNING"
    assert d["pose"] == {"x": 0.5, "y": -0.25, "theta": 3.1} and d["velocity"] == {"v": 0.2, "omega": -0.1}
    assert d["reference"] == {"x": 0.55, "y": -0.2, "theta": -3.1}
    assert d["position_error_m"] == pytest.approx(math.hypot(0.05, 0.05))
    assert d["command"] == {"v_m_s": 0.2, "omega_rad_s": -0.1, "v_mm_s": 200, "omega_deg_s": -6}
    assert d["tick"] == TICK.as_dict() and d["battery_v"] == 12.6 and d["misses"] == 3 and d["guard"] == GUARD
    assert all(isinstance(v, (int, float, str)) for v in d["controller"].values()) and "alpha_hat" in d["controller"]
    assert "controller" not in _records()[1].as_dict()  # no step, no controller block


def test_the_heading_error_is_worked_out_once_and_wrapped() -> None:
    rec = _records()[0]
    # 3.1 - (-3.1) = 6.2 rad wraps to 6.2 - 2 pi
    assert rec.heading_error_rad == pytest.approx(6.2 - 2 * math.pi)
    assert rec.payload("r")["heading_error_rad"] == rec.heading_error_rad
    assert _records()[1].heading_error_rad is None and _records()[1].payload("r")["heading_error_rad"] is None


@pytest.mark.parametrize(
    "st", [ST, RobotState(t=1.0, seq=0), RobotState(t=2.0, seq=3, fault_flags=5, sonar=((0, 5.0),))]
)
def test_odom_fields_are_the_same_bytes_as_the_dict_path(st: RobotState) -> None:
    assert odom_fields("r1", st) == odom_payload("r1", st.as_dict()) == odom_payload("r1", state_dict(st))
    assert _wire(S.Odom, odom_fields("r1", st)) == _wire(S.Odom, odom_payload("r1", st.as_dict()))


# ------------------------------------------------------------------ the part
class _Views:
    def __init__(self) -> None:
        self.state = "RUNNING"
        self.guard_calls = 0

    def guard(self) -> dict[str, Any]:
        self.guard_calls += 1
        return dict(GUARD)


def _part(clock: VirtualClock | None = None) -> tuple[Telemetry, _Views]:
    views = _Views()
    return Telemetry(clock or VirtualClock(), state_name=lambda: views.state, guard_view=views.guard), views


def test_nothing_is_built_for_nobody() -> None:
    tel, views = _part()
    assert tel.tick(TICK, ST, REF, None, (0.0, 0.0, 0, 0), 0) is None
    assert views.guard_calls == 0 and tel.last is None and not tel.wants("telemetry")
    unsub = tel.add_listener("odom", lambda d: None)
    assert tel.wants("odom") and not tel.wants("telemetry")
    unsub()
    unsub()  # twice is harmless
    assert not tel.wants("odom")


def test_one_record_per_tick_shared_by_every_listener() -> None:
    tel, views = _part()
    typed: list[Any] = []
    plain: list[list[Any]] = [[], [], []]
    tel.add_record_listener("telemetry", typed.append)
    for box in plain:
        tel.add_listener("telemetry", box.append)
    rec = tel.tick(TICK, ST, REF, None, (0.1, 0.0, 100, 0), 2)
    assert rec is not None and typed == [rec] and tel.last is rec and views.guard_calls == 1
    d = plain[0][0]
    assert all(box == [d] and box[0] is d for box in plain)  # rendered once, the same dict for all
    assert d == rec.as_dict() and d["state"] == "RUNNING" and d["misses"] == 2


def test_odometry_goes_typed_as_is_and_plain_as_its_dict() -> None:
    tel, _ = _part()
    typed: list[Any] = []
    plain: list[Any] = []
    tel.add_record_listener("odom", typed.append)
    tel.odom(ST)
    assert typed == [ST] and typed[0] is ST and plain == []
    tel.add_listener("odom", plain.append)
    tel.odom(ST)
    assert plain == [state_dict(ST)] == [ST.as_dict()]


def test_a_listener_that_raises_is_counted_and_the_others_still_get_it() -> None:
    tel, _ = _part()
    got: list[Any] = []

    def bad(_: Any) -> None:
        raise RuntimeError("listener bug")

    tel.add_listener("state", bad)
    tel.add_listener("state", got.append)
    tel.add_record_listener("telemetry", bad)
    tel.add_record_listener("telemetry", got.append)
    tel.publish("state", {"to": "READY"})
    rec = tel.tick(TICK, ST, None, None, (0.0, 0.0, 0, 0), 0)
    assert got == [{"to": "READY"}, rec] and tel.listener_errors == 2


def test_unknown_kinds_are_refused_with_the_choices() -> None:
    tel, _ = _part()
    with pytest.raises(ValueError, match=r"unknown listener kind 'odometry'.*telemetry"):
        tel.add_listener("odometry", lambda d: None)
    with pytest.raises(ValueError, match=r"no typed record for 'state'.*odom"):
        tel.add_record_listener("state", lambda d: None)
    assert not any(tel.wants(k) for k in ("telemetry", "odom", "state", "event"))


def test_an_event_carries_its_kind_the_time_and_the_state() -> None:
    clock = VirtualClock(5.0)
    tel, views = _part(clock)
    got: list[Any] = []
    tel.add_listener("event", got.append)
    views.state = "FAULT"
    tel.event("deadline_miss", {"k": 3})
    assert got == [{"kind": "deadline_miss", "t": 5.0, "state": "FAULT", "k": 3}]
