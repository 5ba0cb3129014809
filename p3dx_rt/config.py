"""Service configuration: one TOML file, environment overrides, validated with field-named errors.

Precedence (highest first): explicit overrides (CLI flags) > environment `P3DX_RT_*` (nested with
`__`, e.g. `P3DX_RT_LOOP__PERIOD_S=0.1`) > the TOML file > defaults. Unknown keys are errors, so a
typo in the file is caught at start instead of silently using a default. A boolean from the
environment is `true` or `false` (any case) and nothing else: `0`, `yes` or `off` would let a typo
switch a safety rule. Every loaded config knows where each value came from (`origins()`) and what
the environment changed (`env_changes()`), so `config check` and `status` can show it.

Size: the sections, the loader and the commented example file (about 110 lines of TOML that a test
round-trips against the models) are one piece; the origin helpers live in `config_sources`.
"""

from __future__ import annotations

import contextvars
import math
import os
import tomllib
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from p3dx_rt.collision import CollisionConfig
from p3dx_rt.config_params import OdometrySection, RobotSection, ServoSection, fake_servo_options, model_params
from p3dx_rt.config_sources import (
    ENV_PREFIX,
    EnvChange,
    env_bool_problems,
    env_name,
    env_settings,
    flatten,
    get,
    jsonable,
    leaves,
    our_env,
)
from p3dx_rt.config_sources import effective_toml as _effective_toml
from p3dx_rt.params import RobotParams
from p3dx_rt.ports import parse_port_url
from p3dx_rt.recording import BlackboxConfig
from p3dx_rt.ros2_config import Ros2Config
from p3dx_rt.safety import SafetyLimits, SafetyTimeouts

__all__ = [
    "ConfigError",
    "LoopConfig",
    "LimitsConfig",
    "TimeoutsConfig",
    "SafetyConfig",
    "ReconnectConfig",
    "ServiceConfig",
    "load_config",
    "example_toml",
    "DEFAULT_CONFIG_PATH",
    "EnvChange",
    "effective_toml",
]

DEFAULT_CONFIG_PATH = Path("/etc/p3dx-rt/config.toml")


class ConfigError(ValueError):
    """Invalid configuration; the message names the file and every bad field."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class LoopConfig(_Section):
    period_s: float = Field(0.3, ge=0.05, le=1.0, description="control period T, s")
    phase_lock: bool = Field(True, description="run ticks on SIP arrival inside a window around each deadline")
    sip_window_s: float = Field(0.05, gt=0, le=0.2, description="phase-lock window half-width, s")
    precise_timer: bool = Field(True, description="wake ticks through a timerfd (asyncio rounds to 1 ms)")
    event_loop: Literal["auto", "uvloop", "asyncio"] = Field(
        "auto",
        description="the service's event loop: uvloop (libuv, in C: wakes on a SIP in about half the time), "
        "asyncio's own, or auto = uvloop where it is installed",
    )
    controller_thread: bool = Field(
        True, description="run the controller step on a worker thread, bounded by the error budget"
    )
    inline_step: bool = Field(
        True,
        description="with controller_thread: run the step inline on the SIP under a SIGALRM budget; "
        "the worker takes over for a while after an overrun",
    )
    budget_warn_fraction: float = Field(0.1, gt=0, le=1.0, description="tick total over this x T: warning")
    budget_error_fraction: float = Field(0.5, gt=0, le=1.0, description="tick total over this x T: deadline miss")
    escalate_after_misses: int = Field(3, ge=1, le=1000, description="consecutive misses -> safe stop (FAULT)")
    stats_window: int = Field(1000, ge=10, le=100_000, description="ticks in the rolling statistics")

    @model_validator(mode="after")
    def _check(self) -> LoopConfig:
        if self.budget_warn_fraction > self.budget_error_fraction:
            raise ValueError("budget_warn_fraction must not exceed budget_error_fraction")
        return self

    @property
    def effective_window_s(self) -> float:
        """The phase-lock window actually used: never more than 0.4 T, so windows never overlap."""
        return min(self.sip_window_s, 0.4 * self.period_s)


class LimitsConfig(_Section):
    max_speed_m_s: float = Field(0.75, gt=0, le=2.0)
    max_accel_m_s2: float = Field(1.0, gt=0, le=5.0)
    max_turn_rate_deg_s: float = Field(100.0, gt=0, le=360.0)
    max_turn_accel_deg_s2: float = Field(300.0, gt=0, le=2000.0)
    rest_speed_m_s: float = Field(0.01, ge=0, le=0.1, description="|v| below this counts as standing still")
    rest_turn_rate_deg_s: float = Field(2.0, ge=0, le=10.0)
    rest_hold_s: float = Field(0.25, ge=0, le=5.0, description="...for SIPs spanning this long")

    def to_safety(self) -> SafetyLimits:
        return SafetyLimits(
            max_speed_m_s=self.max_speed_m_s,
            max_accel_m_s2=self.max_accel_m_s2,
            max_turn_rate_rad_s=math.radians(self.max_turn_rate_deg_s),
            max_turn_accel_rad_s2=math.radians(self.max_turn_accel_deg_s2),
            rest_speed_m_s=self.rest_speed_m_s,
            rest_turn_rate_rad_s=math.radians(self.rest_turn_rate_deg_s),
            rest_hold_s=self.rest_hold_s,
        )


class TimeoutsConfig(_Section):
    teleop_setpoint_s: float = Field(0.5, gt=0, le=10.0, description="teleop stream silent -> latched stop")
    lease_s: float = Field(1.0, gt=0, le=60.0, description="trajectory owner heartbeat timeout -> latched stop")
    stale_state_s: float = Field(0.35, gt=0, le=10.0, description="no SIP for this long -> zero velocity, FAULT")
    link_lost_s: float = Field(1.0, gt=0, le=30.0, description="no SIP for this long -> link lost, reconnect")
    stop_settle_s: float = Field(3.0, gt=0, le=30.0, description="STOPPING waits at most this long for rest")
    keepalive_s: float = Field(0.5, gt=0, le=1.5, description="driver PULSE interval (firmware watchdog is 2 s)")
    shutdown_s: float = Field(0.6, gt=0, le=5.0, description="budget for the orderly stop on SIGTERM")

    @model_validator(mode="after")
    def _check(self) -> TimeoutsConfig:
        if self.link_lost_s <= self.stale_state_s:
            raise ValueError("link_lost_s must exceed stale_state_s (stale state faults first, then reconnect)")
        return self


class ReconnectConfig(_Section):
    initial_s: float = Field(0.2, gt=0, le=10.0, description="first reconnect delay")
    max_s: float = Field(1.0, gt=0, le=120.0, description="backoff cap (reconnect <= this after the robot is back)")
    factor: float = Field(2.0, ge=1.0, le=10.0)
    connect_timeout_s: float = Field(3.0, gt=0, le=60.0)

    @model_validator(mode="after")
    def _check(self) -> ReconnectConfig:
        if self.initial_s > self.max_s:
            raise ValueError("initial_s must not exceed max_s")
        return self


class SafetyConfig(_Section):
    stop_on_stall: bool = True
    stop_on_bumper: bool = True
    battery_low_v: float = Field(11.5, ge=0, le=30.0)
    battery_hysteresis_v: float = Field(0.3, ge=0, le=5.0)
    min_battery_v: float = Field(11.0, ge=0, le=30.0, description="no arm/start below this (0: no check)")
    max_start_distance_m: float = Field(
        0.5, gt=0, le=100.0, description="a trajectory starting farther from the robot is refused"
    )
    tracking_error_m: float = Field(0.5, gt=0, le=100.0, description="position error bound while running")
    tracking_heading_deg: float = Field(90.0, gt=0, le=180.0, description="heading error bound while running")
    tracking_hold_s: float = Field(1.5, gt=0, le=60.0, description="error above a bound this long: latched stop")
    collision: CollisionConfig = CollisionConfig()
    reset_by: Literal["latcher", "operator"] = Field(
        "latcher",
        description="who may reset an e-stop: 'latcher' (the principal that latched it) or 'operator' (any live one)",
    )


_toml_data: contextvars.ContextVar[dict[str, Any]] = contextvars.ContextVar("p3dx_rt_toml_data")
_read_env: contextvars.ContextVar[bool] = contextvars.ContextVar("p3dx_rt_read_env", default=True)


class _TomlDictSource(PydanticBaseSettingsSource):
    """Feeds the already-parsed TOML (set by `load_config`) into pydantic-settings."""

    def get_field_value(self, field: Any, field_name: str) -> tuple[Any, str, bool]:  # pragma: no cover - unused
        return _toml_data.get({}).get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(_toml_data.get({}))


class ServiceConfig(BaseSettings):
    """Everything `p3dx-rt run` needs. See `p3dx-rt config example` for a commented file."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX,
        env_nested_delimiter="__",
        extra="forbid",
        frozen=True,
        case_sensitive=False,
    )

    robot_id: str = Field("p3dx", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    port: str = Field("fake://", description="fake://, tcp://host:8101, serial:///dev/x?baud=N or /dev/x")
    controller_preset: Literal["paper", "tuned", "arcos"] = "arcos"
    zenoh_config: Path | None = Field(None, description="Zenoh JSON5 config file; none = loopback-only default")
    zenoh_listen: str | None = Field(
        None,
        pattern=r"^[a-z-]+(/|://)\S+$",
        description="Zenoh listen endpoint (tcp/127.0.0.1:7447); replaces the config's",
    )
    zenoh_connect: str | None = Field(
        None,
        pattern=r"^[a-z-]+(/|://)\S+$",
        description="Zenoh endpoint to connect to, e.g. a router (tcp/192.168.1.2:7447); replaces the config's",
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    loop: LoopConfig = LoopConfig()
    limits: LimitsConfig = LimitsConfig()
    timeouts: TimeoutsConfig = TimeoutsConfig()
    reconnect: ReconnectConfig = ReconnectConfig()
    safety: SafetyConfig = SafetyConfig()
    blackbox: BlackboxConfig = BlackboxConfig()
    ros2: Ros2Config = Ros2Config()
    robot: RobotSection = RobotSection()
    servo: ServoSection = ServoSection()
    odometry: OdometrySection = OdometrySection()

    @field_validator("port")
    @classmethod
    def _port_url(cls, v: str) -> str:
        # the drivers open a port with this same parser, so `config check` means what `run` will do
        return parse_port_url(v).url

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        if not _read_env.get():
            return (init_settings, _TomlDictSource(settings_cls))
        return (init_settings, env_settings, _TomlDictSource(settings_cls))

    _origins: dict[str, str] = PrivateAttr(default_factory=dict)
    _env_changes: tuple[EnvChange, ...] = PrivateAttr(default=())

    def __eq__(self, other: object) -> bool:
        # the value only: where it came from (private attributes) does not make two configs differ
        return type(other) is type(self) and self.__dict__ == other.__dict__

    __hash__ = None  # type: ignore[assignment]  # (mutable dict fields: never hashable)

    # -------------------------------------------------------------- provenance
    def origins(self) -> dict[str, str]:
        """Every setting (dotted) -> "default", "file", "environment" or "override" (a CLI flag)."""
        return {k: self._origins.get(k, "default") for k in leaves(type(self))}

    def env_changes(self) -> tuple[EnvChange, ...]:
        """The values the environment changed, with what they would be without it."""
        return self._env_changes

    def warnings(self) -> list[str]:
        """What an operator must hear at start: safety rules switched off, and by what."""
        out = []
        col = self.safety.collision
        switches = [("enabled", "the sonar collision guard is OFF: nothing stops the robot before an obstacle")]
        if col.enabled:
            switches += [
                ("front", "the collision guard does not watch forward motion (safety.collision.front = false)"),
                ("rear", "the collision guard does not watch backward motion (safety.collision.rear = false)"),
            ]
        for key, text in switches:
            if not getattr(col, key):
                setting = f"safety.collision.{key}"
                out.append(f"{text} (set by {self._describe_origin(setting)}); set it true to guard the robot")
        return out

    def _describe_origin(self, setting: str) -> str:
        origin = self._origins.get(setting, "default")
        if origin == "environment":
            return env_name(setting)
        if origin == "file":
            return f"the config file ({setting})"
        return f"{origin} ({setting})"

    # -------------------------------------------------------------- derived
    @property
    def period_s(self) -> float:
        return self.loop.period_s

    @property
    def warn_s(self) -> float:
        return self.loop.budget_warn_fraction * self.loop.period_s

    @property
    def error_s(self) -> float:
        return self.loop.budget_error_fraction * self.loop.period_s

    def robot_params(self) -> RobotParams:
        """The controller's model: nominal P3-DX with `[robot]` and the `[servo]` ramps."""
        return model_params(self.robot, self.servo)

    def parameters(self) -> dict[str, Any]:
        """The identified / calibrated parameters in effect, each with where it came from."""
        origins = self.origins()
        params = self.robot_params()
        model: dict[str, Any] = {}
        for name in type(params).model_fields:
            section = next((sec for sec, m in _PARAM_SECTIONS if name in m.model_fields), None)
            setting = f"{section}.{name}" if section else None
            origin = origins.get(setting, "default") if setting else "default"
            model[name] = {"value": getattr(params, name), "from": origin, "setting": setting}

        def listed(section: str, obj: BaseModel) -> dict[str, Any]:
            return {k: {"value": getattr(obj, k), "from": origins[f"{section}.{k}"]} for k in type(obj).model_fields}

        servo, odo = listed("servo", self.servo), listed("odometry", self.odometry)
        return {
            "model": model,
            "servo": servo,
            "fake_servo": self.port if self.servo.apply_to_fake and self.port.startswith("fake://") else None,
            "odometry": odo,
            "odometry_sent_on_connect": [name for name, _ in self.odometry.constants()],
        }

    def safety_limits(self) -> SafetyLimits:
        """The limiter envelope plus the rules to move at all (preconditions, feasibility, tracking)."""
        import dataclasses

        sc = self.safety
        return dataclasses.replace(
            self.limits.to_safety(),
            min_battery_v=sc.min_battery_v,
            max_start_distance_m=sc.max_start_distance_m,
            tracking_error_m=sc.tracking_error_m,
            tracking_heading_rad=math.radians(sc.tracking_heading_deg),
            tracking_hold_s=sc.tracking_hold_s,
        )

    def safety_timeouts(self) -> SafetyTimeouts:
        t = self.timeouts
        return SafetyTimeouts(
            teleop_setpoint_s=t.teleop_setpoint_s,
            lease_s=t.lease_s,
            stale_state_s=t.stale_state_s,
            stop_settle_s=t.stop_settle_s,
            battery_low_v=self.safety.battery_low_v,
            battery_hysteresis_v=self.safety.battery_hysteresis_v,
        )

    def summary(self) -> dict[str, Any]:
        """The JSON-safe view published in status: the values, then `origins` (every setting that is
        not a default -> file / environment / override), `environment` (what P3DX_RT_* changed:
        variable, setting, old, new) and `warnings` (safety rules switched off)."""
        d = self.model_dump(mode="json")
        d["origins"] = {k: v for k, v in self.origins().items() if v != "default"}
        d["environment"] = [
            {"variable": c.variable, "setting": c.setting, "old": jsonable(c.old), "new": jsonable(c.new)}
            for c in self._env_changes
        ]
        d["warnings"] = self.warnings()
        d["parameters"] = self.parameters()
        return d


def with_fake_servo(port: str, servo: ServoSection) -> str:
    """`port` with the servo's ramps as fake robot options, when asked and the port is `fake://`
    (options the URL sets itself win: the URL is the more specific statement)."""
    from urllib.parse import urlencode

    spec = parse_port_url(port)
    extra = fake_servo_options(servo) if servo.apply_to_fake else {}
    add = {k: v for k, v in extra.items() if k not in spec.options}
    if spec.kind != "fake" or spec.path or not add:  # a registered fake takes no options
        return port
    return parse_port_url(f"fake://{spec.path}?{urlencode({**spec.options, **add})}").url


def _format_validation(err: ValidationError, source: str) -> str:
    lines = [f"invalid configuration ({source}):"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown setting (typo?)"
        got = e.get("input")
        got_s = "" if isinstance(got, dict) or e["type"] == "missing" else f" (got {got!r})"
        lines.append(f"  {loc}: {msg}{got_s}")
    return "\n".join(lines)


def load_config(path: str | Path | None = None, *, use_default_path: bool = False, **overrides: Any) -> ServiceConfig:
    """Read TOML (if any), apply env and explicit overrides, validate. Raises ConfigError.

    `use_default_path` reads /etc/p3dx-rt/config.toml when it exists and no path is given.
    Overrides whose value is None are ignored (unset CLI flags).
    """
    if path is None and use_default_path and DEFAULT_CONFIG_PATH.is_file():
        path = DEFAULT_CONFIG_PATH
    data: dict[str, Any] = {}
    source = "defaults + environment"
    if path is not None:
        p = Path(path)
        source = str(p)
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {p}") from None
        except UnicodeDecodeError as e:
            raise ConfigError(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{p}: not valid TOML: {e}") from None
        except OSError as e:
            raise ConfigError(f"{p}: cannot read: {e}") from None
    problems = _strict_types(ServiceConfig, data, "")
    env = our_env(ServiceConfig, os.environ)
    env_problems = env_bool_problems(ServiceConfig, env)
    if problems or env_problems:
        lines = [f"invalid configuration ({source}):", *problems] if problems else []
        if env_problems:
            lines += ["invalid environment override (P3DX_RT_*):", *env_problems]
        raise ConfigError("\n".join(lines))
    clean = {k: v for k, v in overrides.items() if v is not None}
    token = _toml_data.set(data)
    try:
        cfg = ServiceConfig(**clean)
    except ValidationError as e:
        raise ConfigError(_format_validation(e, source)) from None
    finally:
        _toml_data.reset(token)
    from_env = env_settings(ServiceConfig, env)
    origins = {k: "file" for k in flatten(data)}
    origins.update({k: "environment" for k in from_env})
    origins.update({k: "override" for k in flatten(clean)})
    port = with_fake_servo(cfg.port, cfg.servo)
    if port != cfg.port:
        cfg = cfg.model_copy(update={"port": port})
    cfg._origins = origins
    changed = [k for k in from_env if origins.get(k) == "environment"]
    if changed:
        cfg._env_changes = _env_changes(cfg, data, clean, changed, from_env)
    return cfg


def _env_changes(
    cfg: ServiceConfig, data: dict[str, Any], clean: dict[str, Any], changed: list[str], from_env: dict[str, str]
) -> tuple[EnvChange, ...]:
    """What each environment-set value would be from the file and defaults alone."""
    token, no_env = _toml_data.set(data), _read_env.set(False)
    try:
        base: ServiceConfig | None = ServiceConfig(**clean)
    except ValidationError:
        base = None  # the file alone does not validate: the environment completes it
    finally:
        _toml_data.reset(token)
        _read_env.reset(no_env)
    out = []
    for k in changed:
        new = get(cfg, k)
        old = get(base, k) if base is not None else "(invalid without the environment)"
        if old != new:
            out.append(EnvChange(from_env[k], k, old, new))
    return tuple(out)


_PARAM_SECTIONS: tuple[tuple[str, type[BaseModel]], ...] = (("robot", RobotSection), ("servo", ServoSection))


def effective_toml(cfg: ServiceConfig) -> str:
    """`p3dx-rt config check`'s view: the effective config as TOML with each value's origin."""
    return _effective_toml(cfg, cfg.origins(), cfg.env_changes())


def env_names(model: type[BaseModel] = None, prefix: str = ENV_PREFIX) -> list[str]:  # type: ignore[assignment]
    """Every environment variable name the config reads (upper case)."""
    model = model or ServiceConfig
    out: list[str] = []
    for name, field in model.model_fields.items():
        ann = field.annotation
        key = f"{prefix}{name.upper()}"
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out += env_names(ann, key + "__")
        else:
            out.append(key)
    return out


def unknown_env(environ: Mapping[str, str] | None = None) -> list[str]:
    """Warnings for `P3DX_RT_*` variables that set nothing (a typo is otherwise silently ignored)."""
    import difflib
    import os

    env = os.environ if environ is None else environ
    known = set(env_names())
    out = []
    for name in sorted(env):
        up = name.upper()
        if not up.startswith(ENV_PREFIX) or up in known:
            continue
        # matched without the prefix every name shares, which alone would make any typo "close"
        rest = {k[len(ENV_PREFIX) :]: k for k in known}
        close = difflib.get_close_matches(up[len(ENV_PREFIX) :], rest, n=1, cutoff=0.6)
        hint = f"; did you mean {rest[close[0]]}?" if close else ""
        out.append(f"environment variable {name} is not a p3dx-rt setting (ignored){hint}")
    return out


def _strict_types(model: type[BaseModel], data: dict[str, Any], prefix: str) -> list[str]:
    """TOML values must have the field's own type: `true` is not a speed, `"0.1"` is not a period.

    (pydantic's lax mode would coerce them; environment overrides are text and stay lax.)
    """

    out: list[str] = []
    for name, value in data.items():
        field = model.model_fields.get(name)
        if field is None:
            continue  # unknown keys: pydantic reports them
        loc = f"{prefix}{name}"
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            if isinstance(value, dict):
                out += _strict_types(ann, value, loc + ".")
            continue
        args = set(typing.get_args(ann)) or {ann}
        args.discard(type(None))
        if value is None:
            continue
        ok = True
        if args <= {float}:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        elif args <= {int}:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif args <= {bool}:
            ok = isinstance(value, bool)
        elif args <= {str} or typing.get_origin(ann) is typing.Literal:
            ok = isinstance(value, str)
        elif args <= {Path, type(None)} or Path in args:
            ok = isinstance(value, str)
        if not ok:
            want = ", ".join(sorted(getattr(a, "__name__", str(a)) for a in args))
            out.append(f"  {loc}: must be {want} (got {type(value).__name__} {value!r})")
    return out


def example_toml() -> str:
    """A complete, commented config whose values are the defaults (it round-trips)."""
    return _EXAMPLE


_EXAMPLE = """\
# p3dx-rt service configuration (/etc/p3dx-rt/config.toml).
# Every key is optional; the values shown are the defaults. Environment variables override the file:
# P3DX_RT_<KEY> for top-level keys, P3DX_RT_<SECTION>__<KEY> inside sections
# (e.g. P3DX_RT_PORT=tcp://127.0.0.1:8101, P3DX_RT_LOOP__PERIOD_S=0.1).

robot_id = "p3dx"                 # Zenoh key space p3dx/<robot_id>/...
port = "fake://"                  # fake:// | tcp://host:8101 | serial:///dev/p3dx?baud=9600 | /dev/p3dx
controller_preset = "arcos"       # paper | tuned | arcos
# zenoh_config = "/etc/p3dx-rt/zenoh.json5"   # unset: loopback-only default (tcp/127.0.0.1:7447)
# zenoh_listen = "tcp/127.0.0.1:7447"         # the service's listen endpoint (replaces the file's)
# zenoh_connect = "tcp/192.168.1.2:7447"      # a router to connect to (replaces the file's)
log_level = "INFO"

[loop]
period_s = 0.3                    # control period T, 0.05 .. 1.0 s
phase_lock = true                 # tick on SIP arrival within +-sip_window_s of each deadline
sip_window_s = 0.05                # (capped at 0.4 T)
precise_timer = true              # wake through a timerfd: ~0.2 ms late instead of asyncio's ~0.8 ms
controller_thread = true          # controller on a worker: a hung step costs one budget, not the loop
inline_step = true                # ...run inline on the SIP under a budget; the worker after an overrun
budget_warn_fraction = 0.1        # tick total > 0.1 T: warning
budget_error_fraction = 0.5       # tick total > 0.5 T (or a skipped tick): deadline miss
escalate_after_misses = 3         # consecutive misses -> zero velocity, FAULT
stats_window = 1000

[limits]
max_speed_m_s = 0.75
max_accel_m_s2 = 1.0
max_turn_rate_deg_s = 100.0
max_turn_accel_deg_s2 = 300.0
rest_speed_m_s = 0.01
rest_turn_rate_deg_s = 2.0
rest_hold_s = 0.25                # "at rest" = below both for SIPs spanning this long

[timeouts]
teleop_setpoint_s = 0.5           # teleop stream silent -> zero velocity, latched stop
lease_s = 1.0                     # trajectory owner heartbeat missing -> zero velocity, latched stop
stale_state_s = 0.35              # no SIP -> zero velocity, FAULT
link_lost_s = 1.0                 # still no SIP -> the link is declared lost, reconnect with backoff
stop_settle_s = 3.0
keepalive_s = 0.5                 # PULSE interval; the firmware watchdog (2 s) must never fire
shutdown_s = 0.6

[reconnect]
initial_s = 0.2
max_s = 1.0                       # a returning robot is picked up within ~1 s
factor = 2.0
connect_timeout_s = 3.0

[safety]
stop_on_stall = true
stop_on_bumper = true
battery_low_v = 11.5
battery_hysteresis_v = 0.3
min_battery_v = 11.0              # arm / start refused below this voltage (0: no check)
max_start_distance_m = 0.5        # a trajectory that starts farther from the robot is refused
tracking_error_m = 0.5            # while running: position error above this ...
tracking_heading_deg = 90.0       # ... or heading error above this ...
tracking_hold_s = 1.5             # ... for this long latches a stop with its reason

[blackbox]                        # rolling recording written out (MCAP) on fault / e-stop / escalation
enabled = false
directory = "/var/lib/p3dx-rt/blackbox"
keep_s = 300.0                    # history kept in memory
post_s = 5.0                      # seconds after the incident included
max_buffer_bytes = 33554432       # memory bound (32 MiB)
min_interval_s = 30.0             # one file per 30 s at most (an e-stop flood cannot rotate the first out)
max_files = 20                    # incident files kept; the oldest go
max_dir_bytes = 536870912         # disk bound (512 MiB)
queue_max = 4096                  # samples waiting for the writer thread; more are dropped and counted
compression = "zstd"              # zstd | lz4 | none

[ros2]                            # ROS 2 over Zenoh (docs/ros2.md); `p3dx-rt run --ros2` turns it on
enabled = false
domain_id = 0                     # ROS_DOMAIN_ID
namespace = ""                    # "" = /odom, /cmd_vel...; "/p3dx1" for a fleet
node_name = "p3dx_driver"
mapping = "rmw_zenoh"             # rmw_zenoh | ros2dds (zenoh-bridge-ros2dds keys, no attachment)
distro = "jazzy"                  # jazzy | humble | kilted | rolling (type hashes in the keys)
frame_prefix = ""                 # e.g. "p3dx1/" -> p3dx1/odom, p3dx1/base_link
cmd_vel_timeout_s = 0.5           # cmd_vel silent -> zero velocity (not latched)
auto_enable = false               # arm on the first non-zero cmd_vel when IDLE

[safety.collision]                # sonar collision guard (docs/collision.md)
enabled = true                    # false for a robot without sonar
front = true                      # guard forward motion with the front sonars
rear = true                       # guard backward motion with the rear sonars
clearance_m = 0.25                # stop this far from an obstacle (body to obstacle)
decel_m_s2 = 0.3                  # braking assumed; keep <= the robot's TransDecel
reaction_s = 0.15                 # echo -> braking delay beyond one control period
slow_zone_m = 0.5                 # beyond the clearance: at most slow_speed_m_s in here
slow_speed_m_s = 0.25
unknown_speed_m_s = 0.08          # crawl while the sonar of the direction of travel is off or stale
max_age_s = 0.6                   # older readings are unknown
max_turn_deg = 15.0               # readings taken before turning more than this are unknown
hold_s = 2.0                      # a near echo is not erased by a lost (max-range) reading for this long
beam_half_angle_deg = 15.0
max_range_m = 5.0
side_clearance_m = 0.1            # obstacles ahead and this close beside the path count as in the path
rotate_clearance_m = 0.08         # rotation in place refused if an obstacle is this close to the swept circle
front_extent_m = 0.177            # body (445 x 393 mm): rotation centre to front / rear, half width
rear_extent_m = 0.268
half_width_m = 0.1965

# Identified and calibrated parameters (docs/identify.md). Paste the snippets that
# `p3dx-rt identify` and `p3dx-rt calibrate umbmark` print; an unset key keeps the nominal value.
[robot]                           # the controller's model (identify, torque model)
# mass_kg = 10.0                  # with the payload
# inertia_kgm2 = 0.0624
# wheel_radius_m = 0.0825
# axle_distance_m = 0.5
# max_wheel_torque_nm = 2.5

[servo]                           # the ARCOS velocity servo (identify, servo model)
# v_gain = 1.0
# v_tau_s = 0.05
# w_gain = 1.0
# w_tau_s = 0.05
# dead_time_s = 0.02
# trans_accel_m_s2 = 0.3          # also the model's ramp
# rot_accel_deg_s2 = 100.0
apply_to_fake = false             # true: a fake:// robot runs with these ramps

[odometry]                        # UMBmark: sent to the robot as working values on every connect
# ticks_mm = 128                  # (lost at the robot's power-off unless stored in its FLASH)
# drift_factor = 0
# rev_count = 16570
"""
