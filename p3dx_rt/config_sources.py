"""Where each config value came from: the environment's variables, their strict booleans, the diff.

Pure helpers over a pydantic settings model: the dotted names of its settings and sections, the
`P3DX_RT_*` variable of each, which of them an environment sets (a section may come as JSON), the
booleans refused unless `true`/`false`, and the effective configuration written back as TOML with
each non-default value marked with its origin.
"""

from __future__ import annotations

import json
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel

ENV_PREFIX = "P3DX_RT_"


@dataclass(frozen=True, slots=True)
class EnvChange:
    """One value a `P3DX_RT_*` variable changed: what file + defaults gave, and what it is now."""

    variable: str
    setting: str  # dotted, e.g. safety.collision.enabled
    old: Any
    new: Any

    def describe(self) -> str:
        return f"{self.variable}: {self.setting} {toml_value(self.old)} -> {toml_value(self.new)}"


def get(cfg: BaseModel, dotted: str) -> Any:
    obj: Any = cfg
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def flatten(d: Mapping[str, Any], prefix: str = "") -> list[str]:
    out: list[str] = []
    for k, v in d.items():
        if isinstance(v, Mapping):
            out += flatten(v, f"{prefix}{k}.")
        else:
            out.append(f"{prefix}{k}")
    return out


def _section(ann: Any) -> type[BaseModel] | None:
    return ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None


def leaves(model: type[BaseModel], prefix: str = "") -> dict[str, Any]:
    """Every setting (dotted path) of `model` -> its annotation."""
    out: dict[str, Any] = {}
    for name, field in model.model_fields.items():
        sub = _section(field.annotation)
        if sub is not None:
            out.update(leaves(sub, f"{prefix}{name}."))
        else:
            out[f"{prefix}{name}"] = field.annotation
    return out


def sections(model: type[BaseModel], prefix: str = "") -> dict[str, type[BaseModel]]:
    out: dict[str, type[BaseModel]] = {}
    for name, field in model.model_fields.items():
        sub = _section(field.annotation)
        if sub is not None:
            out[f"{prefix}{name}"] = sub
            out.update(sections(sub, f"{prefix}{name}."))
    return out


def env_name(setting: str) -> str:
    return ENV_PREFIX + setting.upper().replace(".", "__")


def our_env(model: type[BaseModel], environ: Mapping[str, str]) -> dict[str, str]:
    """The P3DX_RT_* variables (upper-cased names) that name a setting or a section of `model`."""
    known = {env_name(k) for k in leaves(model)} | {env_name(k) for k in sections(model)}
    return {k.upper(): v for k, v in environ.items() if k.upper() in known}


def setting_of(variable: str) -> str:
    return variable[len(ENV_PREFIX) :].lower().replace("__", ".")


def env_settings(model: type[BaseModel], env: Mapping[str, str]) -> dict[str, str]:
    """Settings (dotted) the environment sets -> the variable that sets them (a section's JSON counts)."""
    out: dict[str, str] = {}
    secs = sections(model)
    for var, value in sorted(env.items(), key=lambda kv: -kv[0].count("__")):
        setting = setting_of(var)
        if setting in secs:
            try:
                parsed = json.loads(value)
            except ValueError:
                continue
            if isinstance(parsed, dict):
                for k in flatten(parsed, setting + "."):
                    out.setdefault(k, var)
        else:
            out[setting] = var
    return out


def _is_bool(ann: Any) -> bool:
    args = set(typing.get_args(ann)) or {ann}
    args.discard(type(None))
    return args == {bool}


def env_bool_problems(model: type[BaseModel], env: Mapping[str, str]) -> list[str]:
    """Booleans from the environment: only true / false, so that `0`, `yes` or `off` never guess."""
    fields = leaves(model)
    secs = sections(model)
    out = []

    def refuse(var: str, setting: str, got: Any) -> None:
        out.append(
            f"  {var}: {setting} takes true or false (any case), got {got!r}; "
            "0/1, yes/no and on/off are refused so that a typo cannot switch a rule: write true or false"
        )

    for var, value in sorted(env.items()):
        setting = setting_of(var)
        if setting in secs:
            try:
                parsed = json.loads(value)
            except ValueError:
                continue  # pydantic names the bad JSON
            stack: list[tuple[str, Any]] = [(setting, parsed)]
            while stack:
                where, node = stack.pop()
                if isinstance(node, dict):
                    stack += [(f"{where}.{k}", v) for k, v in node.items()]
                elif _is_bool(fields.get(where)) and not (
                    isinstance(node, bool) or (isinstance(node, str) and node.strip().lower() in ("true", "false"))
                ):
                    refuse(var, where, node)
        elif _is_bool(fields.get(setting)) and value.strip().lower() not in ("true", "false"):
            refuse(var, setting, value)
    return out


def jsonable(v: Any) -> Any:
    return str(v) if isinstance(v, Path) else v


def toml_value(v: Any) -> str:
    """A value as it would be written in the TOML file."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "(unset)"
    if isinstance(v, (int, float)):
        return repr(v)
    return json.dumps(str(v))


def effective_toml(cfg: BaseModel, origins: Mapping[str, str], env_changes: Iterable[EnvChange]) -> str:
    """The effective configuration as TOML, each line marked with where its value came from
    unless it is the default; environment changes name the variable and the value it replaced."""
    changes = {c.setting: c for c in env_changes}
    lines: list[str] = []

    def emit(model: BaseModel, prefix: str) -> None:
        subs = []
        for name in type(model).model_fields:
            value = getattr(model, name)
            if isinstance(value, BaseModel):
                subs.append((name, value))
                continue
            setting = prefix + name
            origin = origins.get(setting, "default")
            text = f"{name} = {toml_value(value)}" if value is not None else f"# {name} = (unset)"
            note = ""
            if origin == "environment":
                c = changes.get(setting)
                var = env_name(setting)
                note = f"  # environment: {var}" + (f" (was {toml_value(c.old)})" if c is not None else "")
            elif origin != "default":
                note = f"  # {origin}"
            lines.append(text + note)
        for name, sub in subs:
            lines.append("")
            lines.append(f"[{prefix}{name}]")
            emit(sub, f"{prefix}{name}.")

    emit(cfg, "")
    return "\n".join(lines) + "\n"
