"""Wire schemas: every payload accepts valid input and refuses bad input with a reason."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from p3dx_rt import schemas as S
from p3dx_rt.trajectories import Circle

TRAJ = S.trajectory_command_model()

VALID_INBOUND: list[tuple[type, dict]] = [
    (S.SimpleCommand, {"schema_version": 1}),
    (S.SimpleCommand, {"schema_version": 1, "owner": "op-1"}),
    (S.EstopCommand, {"schema_version": 1, "source": "pendant"}),
    (S.TeleopCommand, {"schema_version": 1, "owner": "op-1", "v_m_s": 0.3, "omega_rad_s": -0.5, "seq": 7}),
    (S.HeartbeatCommand, {"schema_version": 1, "owner": "op.1_x", "lease": "0" * 32, "seq": 3}),
    (TRAJ, {"schema_version": 1, "owner": "op-1", "trajectory": {"type": "circle", "radius": 0.5, "omega": 0.3}}),
    (TRAJ, {"schema_version": 1, "trajectory": {"type": "line", "speed": 0.2, "length": 1.0}}),
    (TRAJ, {"schema_version": 1, "owner": "o", "trajectory": {"type": "figure8", "size": 1.0, "period": 60}}),
    (
        TRAJ,
        {"schema_version": 1, "owner": "o", "trajectory": {"type": "waypoints", "points": [[0, 0], [1, 0], [1, 1]]}},
    ),
    (TRAJ, {"schema_version": 1, "owner": "o", "trajectory": {"type": "velocity", "v": 0.1, "omega": 0.0}}),
]


def enc(d: dict) -> bytes:
    return json.dumps(d).encode()


@pytest.mark.parametrize("model,payload", VALID_INBOUND, ids=lambda x: getattr(x, "__name__", None))
def test_valid_inbound_accepted_and_round_trips(model, payload):
    m = S.parse_payload(model, enc(payload))
    again = S.parse_payload(model, m.to_json())
    assert again == m


@pytest.mark.parametrize("model,payload", VALID_INBOUND, ids=lambda x: getattr(x, "__name__", None))
def test_extra_field_rejected(model, payload):
    bad = {**payload, "surprise": 1}
    with pytest.raises(S.PayloadError) as ei:
        S.parse_payload(model, enc(bad))
    assert "surprise: unknown field" in ei.value.reason


@pytest.mark.parametrize("model,payload", VALID_INBOUND, ids=lambda x: getattr(x, "__name__", None))
@pytest.mark.parametrize("version", [0, 2, "1", None])
def test_wrong_schema_version_rejected(model, payload, version):
    with pytest.raises(S.PayloadError) as ei:
        S.parse_payload(model, enc({**payload, "schema_version": version}))
    assert "schema_version" in ei.value.reason


@pytest.mark.parametrize("model,payload", VALID_INBOUND, ids=lambda x: getattr(x, "__name__", None))
def test_missing_schema_version_rejected(model, payload):
    p = dict(payload)
    del p["schema_version"]
    with pytest.raises(S.PayloadError) as ei:
        S.parse_payload(model, enc(p))
    assert "schema_version is required" in ei.value.reason


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999"])
@pytest.mark.parametrize("field", ["v_m_s", "omega_rad_s"])
def test_teleop_non_finite_rejected(literal, field):
    body = {"schema_version": 1, "owner": "a", "v_m_s": 0.1, "omega_rad_s": 0.1}
    text = json.dumps(body).replace(f'"{field}": 0.1', f'"{field}": {literal}')
    with pytest.raises(S.PayloadError) as ei:
        S.parse_payload(S.TeleopCommand, text.encode())
    assert field in ei.value.reason and "finite" in ei.value.reason


@pytest.mark.parametrize(
    "model,patch,field",
    [
        (S.TeleopCommand, {"v_m_s": 2.5}, "v_m_s"),
        (S.TeleopCommand, {"v_m_s": -2.01}, "v_m_s"),
        (S.TeleopCommand, {"omega_rad_s": 7.0}, "omega_rad_s"),
        (S.TeleopCommand, {"seq": -1}, "seq"),
        (S.TeleopCommand, {"owner": "a/b"}, "owner"),
        (S.TeleopCommand, {"owner": "*"}, "owner"),
        (S.TeleopCommand, {"owner": ""}, "owner"),
        (S.TeleopCommand, {"owner": "x" * 65}, "owner"),
        (S.TeleopCommand, {"v_m_s": "0.1"}, "v_m_s"),  # strings are not numbers
        (S.TeleopCommand, {"v_m_s": True}, "v_m_s"),
        (S.HeartbeatCommand, {"seq": 2**60}, "seq"),
        (S.EstopCommand, {"source": "s" * 65}, "source"),
    ],
)
def test_out_of_range_and_wrong_types_rejected(model, patch, field):
    base = {
        S.TeleopCommand: {"schema_version": 1, "owner": "a", "v_m_s": 0.1, "omega_rad_s": 0.1},
        S.HeartbeatCommand: {"schema_version": 1, "owner": "a", "lease": "0" * 32},
        S.EstopCommand: {"schema_version": 1},
    }[model]
    with pytest.raises(S.PayloadError) as ei:
        S.parse_payload(model, enc({**base, **patch}))
    assert field in ei.value.reason
    assert ei.value.errors and ei.value.errors[0]["loc"][0] == field


@pytest.mark.parametrize(
    "traj,needle",
    [
        ({"type": "circle", "radius": -1}, "radius"),
        ({"type": "circle", "radius": 100, "omega": 1.0}, "exceeds"),
        ({"type": "spiral"}, "trajectory"),
        ({"type": "line", "speed": 0.2, "length": 1, "duration": 3}, "not both"),
        ({"type": "waypoints", "points": [[0, 0]]}, "points"),
        ({"type": "circle", "center_x": 1e9}, "center_x"),
        ({"type": "circle", "extra": 1}, "extra"),
        ({"type": "circle", "radius": "1.0"}, "radius"),  # no lax coercion inside the trajectory either
        ({"type": "circle", "radius": True}, "radius"),
        ({"type": "waypoints", "points": [["0", 0], [1, 1]]}, "points"),
        ({"type": "circle", "direction": 1}, "direction"),
    ],
)
def test_bad_trajectories_rejected(traj, needle):
    with pytest.raises(S.PayloadError) as ei:
        S.parse_payload(TRAJ, enc({"schema_version": 1, "owner": "o", "trajectory": traj}))
    assert needle in ei.value.reason


def test_trajectory_command_carries_a_real_spec():
    m = S.parse_payload(TRAJ, enc({"schema_version": 1, "owner": "o", "trajectory": {"type": "circle"}}))
    assert isinstance(m.trajectory, Circle)
    assert m.trajectory.build().sample(0.0).x == pytest.approx(1.0)


@pytest.mark.parametrize("model", [S.TeleopCommand, S.HeartbeatCommand, S.SimpleCommand, S.EstopCommand, TRAJ])
def test_oversize_rejected_before_parsing(model, monkeypatch):
    limit = min(model.max_bytes, S.MAX_PAYLOAD_BYTES)
    blob = b"{" + b" " * limit + b"}"  # would be a JSON error if it were parsed
    called = []
    monkeypatch.setattr(model, "model_validate_json", classmethod(lambda cls, d: called.append(d)))
    with pytest.raises(S.PayloadError) as ei:
        S.parse_payload(model, blob)
    assert "too large" in ei.value.reason and not called


@pytest.mark.parametrize(
    "raw,needle",
    [
        (b"", "empty"),
        (b"   ", "empty"),
        (b"\xff\xfe", "Invalid JSON"),
        (b"[1, 2]", "should be an object"),
        (b"null", "should be an object"),
        (b"[" * 300 + b"]" * 300, "Invalid JSON"),  # deep nesting: bounded by the parser, no crash
        (b'{"schema_version": 1, "owner": "a", "v_m_s": 1e400, "omega_rad_s": 0}', "finite"),
    ],
)
def test_garbage_rejected(raw, needle):
    with pytest.raises(S.PayloadError) as ei:
        S.parse_payload(S.TeleopCommand, raw)
    assert needle in ei.value.reason


@given(st.binary(max_size=300) | st.text(max_size=300).map(str.encode))
def test_random_bytes_never_crash(raw):
    for model in (S.TeleopCommand, S.SimpleCommand, TRAJ):
        try:
            S.parse_payload(model, raw)
        except S.PayloadError as e:
            assert e.reason


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=10),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
    max_leaves=20,
)


@given(st.dictionaries(st.sampled_from(["schema_version", "owner", "v_m_s", "omega_rad_s", "seq", "x"]), json_values))
def test_random_objects_teleop_only_accepts_valid(obj):
    raw = json.dumps(obj).encode()
    try:
        m = S.parse_payload(S.TeleopCommand, raw)
    except S.PayloadError:
        return
    assert obj.get("schema_version") == 1 and set(obj) <= {"schema_version", "owner", "v_m_s", "omega_rad_s", "seq"}
    assert math.isfinite(m.v_m_s) and abs(m.v_m_s) <= S.MAX_SPEED_M_S


def test_outbound_models_validate_and_forbid_non_finite():
    tel = S.Telemetry(
        robot_id="r1",
        t=1.0,
        state="RUNNING",
        pose={"x": 0, "y": 0, "theta": 0},
        reference={"x": 0.1, "y": 0, "theta": 0},
        position_error_m=0.1,
    )
    assert json.loads(tel.to_json())["schema_version"] == 1
    with pytest.raises(ValueError):
        S.Telemetry(robot_id="r1", t=math.nan, state="RUNNING")
    with pytest.raises(ValueError):
        S.Telemetry(robot_id="r1", t=0.0, state="FLYING")
    with pytest.raises(ValueError):
        S.Event(robot_id="r1", t=0.0, kind="x", data={"a": [1.0, math.inf]})
    with pytest.raises(ValueError):
        S.Status(robot_id="r1", t=0.0, state="IDLE", extra_field=1)


def test_sanitize_makes_service_data_json_safe():
    import enum

    class E(enum.Enum):
        A = 1

    out = S.sanitize({"a": math.nan, "b": (1, 2.5, math.inf), "c": E.A, 3: {"d": None}})
    assert out == {"a": None, "b": [1, 2.5, None], "c": "A", "3": {"d": None}}
    json.dumps(out, allow_nan=False)


def test_all_schemas_cover_every_key_and_are_json():
    schemas = S.all_schemas()
    for key in [
        "telemetry",
        "odom",
        "state",
        "events",
        "cmd/trajectory",
        "cmd/start",
        "cmd/teleop",
        "cmd/arm",
        "cmd/disarm",
        "cmd/stop",
        "cmd/estop",
        "cmd/reset",
        "cmd/heartbeat",
        "status (reply)",
    ]:
        assert key in schemas, key
        assert schemas[key].get("additionalProperties") is False
    assert "schema_version" in schemas["telemetry"]["properties"]
    json.loads(S.dumps_schemas())


@pytest.mark.parametrize(
    ("model", "raw", "key"),
    [
        (S.TeleopCommand, b'{"schema_version":1,"owner":"mallory","owner":"alice","v_m_s":0,"omega_rad_s":0}', "owner"),
        (S.SimpleCommand, b'{"schema_version":1,"schema_version":1}', "schema_version"),
        (
            S.TrajectoryCommand,
            b'{"schema_version":1,"owner":"a","trajectory":{"type":"circle","radius":1.0,"radius":50.0}}',
            "radius",
        ),
    ],
)
def test_duplicate_keys_are_refused_with_the_key_named(model, raw, key) -> None:
    with pytest.raises(S.PayloadError, match=f"duplicate key '{key}'") as ei:
        S.parse_payload(model, raw)
    assert ei.value.errors and ei.value.errors[0]["type"] == "duplicate_key"


def test_malformed_json_keeps_the_parsers_own_message() -> None:
    with pytest.raises(S.PayloadError, match="Invalid JSON"):
        S.parse_payload(S.SimpleCommand, b'{"schema_version": 1,')
