"""Zenoh session configurations: a loopback-only default, routers, and user-supplied JSON5 files.

Why this exists: Zenoh's own default listens on every interface and scouts by multicast, which
would expose a robot's command keys to whatever network the robot PC sits on. Everything built
here is explicit: listen/connect endpoints are given, multicast scouting and gossip are off.
Two commands in two terminals (`p3dx-rt run`, `p3dx-rt client ...`) meet on
`tcp/127.0.0.1:7447` with no configuration at all.

The exception is `run --ros2` without a config file: the service then opens its session the way
an rmw_zenoh node does (`ros_session_config`), because ROS nodes find each other only through the
router's gossip, and a peer that does not gossip is invisible to them.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

if TYPE_CHECKING:
    from p3dx_rt.config import ServiceConfig
    from p3dx_rt.services.runtime.api import JSON


DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"


class ZenohConfigError(ValueError):
    """A Zenoh config could not be built or loaded; the message names the file/key."""


_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_HOSTPORT = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})$")


def normalize_endpoint(ep: str, *, listen: bool = False) -> str:
    """An endpoint as Zenoh wants it (`tcp/127.0.0.1:7447`). The URL spelling `tcp://host:port`
    is accepted and rewritten; anything else that is not `<protocol>/<address>` is refused with a
    message that shows the expected form (Zenoh's own error is a Rust backtrace). Port 0 (any
    free port) is a listen endpoint only."""
    text = ep.strip()
    m = re.match(r"^([a-z-]+)://(.*)$", text)
    if m:
        text = f"{m.group(1)}/{m.group(2)}"
    proto, sep, rest = text.partition("/")
    hint = f"expected <protocol>/<host>:<port>, e.g. {DEFAULT_ENDPOINT}"
    if not sep or proto not in _PROTOCOLS or not rest:
        raise ZenohConfigError(f"zenoh endpoint {ep!r}: {hint}")
    if proto in ("tcp", "udp", "tls", "quic", "ws"):
        addr = rest.split("#", 1)[0].split("?", 1)[0]
        hp = _HOSTPORT.match(addr)
        low = 0 if listen else 1
        if not hp or not low <= int(hp.group(2)) < 65536:
            raise ZenohConfigError(f"zenoh endpoint {ep!r}: {hint} (port {low}..65535)")
    return text


def _set(cfg: zenoh.Config, key: str, value: object) -> None:
    try:
        cfg.insert_json5(key, json.dumps(value))
    except Exception as exc:  # zenoh raises ZError with the reason
        raise ZenohConfigError(f"zenoh config key {key!r} = {value!r} refused: {exc}") from exc


def build_config(
    mode: str,
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    lease_s: float | None = None,
    extra: JSON | None = None,
) -> zenoh.Config:
    """A config with explicit endpoints and no discovery.

    `lease_s` sets this session's transport lease (how long peers wait before declaring it gone
    when it goes silent, e.g. frozen or Wi-Fi lost); the application heartbeat is faster anyway.
    """
    if mode not in ("peer", "client", "router"):
        raise ZenohConfigError(f"zenoh mode must be peer, client or router, not {mode!r}")
    cfg = zenoh.Config()
    _set(cfg, "mode", mode)
    _set(cfg, "listen/endpoints", [normalize_endpoint(e, listen=True) for e in listen])
    _set(cfg, "connect/endpoints", [normalize_endpoint(e) for e in connect])
    _set(cfg, "scouting/multicast/enabled", False)
    _set(cfg, "scouting/gossip/enabled", False)
    if lease_s is not None:
        if not 0.1 <= lease_s <= 3600:
            raise ZenohConfigError(f"lease must be within 0.1..3600 s, got {lease_s}")
        _set(cfg, "transport/link/tx/lease", int(lease_s * 1000))
        # keep-alives must be several per lease or the link flaps
        _set(cfg, "transport/link/tx/keep_alive", 4)
    for key, value in (extra or {}).items():
        _set(cfg, key, value)
    return cfg


def service_config(listen: Sequence[str] = (DEFAULT_ENDPOINT,), connect: Sequence[str] = ()) -> zenoh.Config:
    """The robot service's default: a peer that clients connect to, on loopback only.

    Run as a peer rather than a router: it still routes between the clients connected to it
    (watch + commanding client at the same time), and a site router can be added later with
    `connect`.
    """
    return build_config("peer", listen=listen, connect=connect)


def client_config(connect: Sequence[str] = (DEFAULT_ENDPOINT,), *, lease_s: float | None = None) -> zenoh.Config:
    """An operator / viewer / test client connecting to the service or a router."""
    return build_config("client", connect=connect, lease_s=lease_s)


def router_config(listen: Sequence[str] = (DEFAULT_ENDPOINT,), connect: Sequence[str] = ()) -> zenoh.Config:
    """A router (the fleet's rendezvous); a Python process can run it (see `router.py`)."""
    return build_config("router", listen=listen, connect=connect)


#: config keys that name files; `load_config(files_dir=...)` resolves them against a directory
FILE_KEYS = (
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
    "transport/auth/usrpwd/dictionary_file",
)


def load_config(
    path: str | Path,
    *,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    files_dir: str | Path | None = None,
) -> zenoh.Config:
    """Load a Zenoh JSON5 config file (`--zenoh-config FILE`), with a clear error if it is bad.

    Relative file paths inside it (TLS keys and certificates, the usrpwd dictionary) are resolved
    by Zenoh against the current directory; `files_dir` resolves them against that directory
    instead. `connect` / `listen` replace the file's endpoints (tests, ad-hoc ports).
    """
    p = Path(path)
    if not p.is_file():
        raise ZenohConfigError(f"zenoh config file not found: {p}")
    try:
        p.read_text(encoding="utf-8")
        cfg = zenoh.Config.from_file(str(p))
    except UnicodeDecodeError as exc:
        raise ZenohConfigError(f"zenoh config {p} is not UTF-8 text: {exc}") from exc
    except OSError as exc:
        raise ZenohConfigError(f"zenoh config {p} cannot be read: {exc.strerror or exc}") from exc
    except Exception as exc:
        raise ZenohConfigError(f"zenoh config {p} is invalid: {exc}") from exc
    if connect is not None:
        _set(cfg, "connect/endpoints", [normalize_endpoint(e) for e in connect])
    if listen is not None:
        _set(cfg, "listen/endpoints", [normalize_endpoint(e, listen=True) for e in listen])
    if files_dir is not None:
        base = Path(files_dir)
        for key in FILE_KEYS:
            value = _get(cfg, key)
            if isinstance(value, str) and value and not Path(value).is_absolute():
                _set(cfg, key, str((base / value).resolve()))
    return cfg


def _get(cfg: zenoh.Config, key: str) -> object:
    try:
        value = cfg.get_json(key)
    except Exception:
        return None
    if isinstance(value, str):
        try:
            return json.loads(value)
        except ValueError:
            return value
    return value


def is_exposed(cfg: zenoh.Config) -> list[str]:
    """Reasons this config reaches beyond the machine (for a warning at start-up)."""
    reasons = []
    for ep in endpoints(cfg, "listen"):
        host = ep.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
        if host not in ("127.0.0.1", "localhost", "::1"):
            reasons.append(f"listens on {ep}")
    if _get(cfg, "scouting/multicast/enabled") not in (False, "false"):
        reasons.append("multicast scouting is on")
    return reasons


def from_args(path: str | Path | None, default: str = "client") -> zenoh.Config:
    """The config a command uses: the given file, else the loopback default for its role."""
    if path:
        return load_config(path)
    if default == "service":
        return service_config()
    if default == "router":
        return router_config()
    return client_config()


def mode_of(cfg: zenoh.Config) -> str:
    """The session mode a config opens ("peer" when unset, as Zenoh does)."""
    mode = _get(cfg, "mode")
    return mode if mode in ("peer", "client", "router") else "peer"


def endpoints(cfg: zenoh.Config, which: str = "listen") -> list[str]:
    """Listen or connect endpoints the session will really use (for messages and tests).

    Zenoh's default is per mode ({"router": [...], "peer": [...]}): only the entry of the config's
    own mode counts, so a client is never said to listen on the router's tcp/[::]:7447.
    """
    value = _get(cfg, f"{which}/endpoints")
    if isinstance(value, dict):
        value = value.get(mode_of(cfg), [])
    if which == "listen" and mode_of(cfg) == "client":
        return []  # a client does not listen, whatever the file says
    return [str(e) for e in value] if isinstance(value, list) else []


# ---------------------------------------------------------------------------- rmw_zenoh sessions

#: where an rmw_zenoh node looks for its router (rmw_zenohd's default port). rmw_zenoh writes
#: tcp/localhost:7447; 127.0.0.1 is used here because localhost may resolve to ::1 first, which a
#: router listening on 127.0.0.1 (`p3dx-rt router`'s default) does not answer.
ROS_ROUTER_ENDPOINT = DEFAULT_ENDPOINT
#: the environment rmw_zenoh nodes honour, honoured the same way here
ENV_SESSION_URI = "ZENOH_SESSION_CONFIG_URI"
ENV_OVERRIDE = "ZENOH_CONFIG_OVERRIDE"


def ros_default_config() -> zenoh.Config:
    """rmw_zenoh's default node session: a peer that connects to the router on this machine,
    listens on a free loopback port (so it never collides with the router or another node),
    learns of other nodes by the router's gossip (one hop) and scouts no multicast.

    Timestamping is on (rmw_zenoh leaves it off for peers): the transient-local `tf_static`
    publisher needs it, and it changes nothing a subscriber sees.
    """
    return build_config(
        "peer",
        listen=["tcp/127.0.0.1:0"],
        connect=[ROS_ROUTER_ENDPOINT],
        extra={
            "scouting/gossip/enabled": True,
            "scouting/gossip/multihop": False,
            "scouting/gossip/autoconnect": {"router": [], "peer": ["router", "peer"]},
            "timestamping/enabled": True,
        },
    )


def parse_override(text: str) -> list[tuple[str, str]]:
    """`ZENOH_CONFIG_OVERRIDE`: `key=value` pairs separated by `;`, each value JSON5, e.g.
    `mode="client";connect/endpoints=["tcp/192.168.1.2:7447"]`. A `;` or `=` inside a quoted
    string, brackets or braces belongs to the value. Empty pairs (a trailing `;`) are skipped."""
    pairs: list[str] = []
    depth, quote, start = 0, "", 0
    for i, ch in enumerate(text):
        if quote:
            if ch == quote and text[i - 1] != "\\":
                quote = ""
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == ";" and depth == 0:
            pairs.append(text[start:i])
            start = i + 1
    pairs.append(text[start:])
    out: list[tuple[str, str]] = []
    for pair in pairs:
        if not pair.strip():
            continue
        key, sep, value = pair.partition("=")
        key = key.strip().strip("/")
        if not sep or not key or not value.strip():
            raise ZenohConfigError(
                f"{ENV_OVERRIDE}: {pair.strip()!r} is not key=value; expected e.g. "
                f'{ENV_OVERRIDE}=\'connect/endpoints=["tcp/127.0.0.1:7447"];mode="peer"\''
            )
        out.append((key, value.strip()))
    return out


def apply_override(cfg: zenoh.Config, text: str) -> list[str]:
    """Apply `ZENOH_CONFIG_OVERRIDE` to `cfg` (every pair is checked before any is applied);
    returns the keys it set."""
    pairs = parse_override(text)
    probe = zenoh.Config()
    for key, value in pairs:  # a bad pair must change nothing: try them all on a scratch config first
        try:
            probe.insert_json5(key, value)
        except Exception as exc:
            raise ZenohConfigError(f"{ENV_OVERRIDE}: {key}={value} refused by Zenoh: {_reason(exc)}") from exc
    for key, value in pairs:
        cfg.insert_json5(key, value)
    return [k for k, _ in pairs]


def _reason(exc: BaseException) -> str:
    return " ".join(str(exc).split(" at /")[0].split())


@dataclass
class SessionPlan:
    """The session `p3dx-rt run` opens, and what to say about it."""

    config: zenoh.Config
    origin: str  # where it came from, for the start-up line
    ros_style: bool = False  # an rmw_zenoh-style peer that expects a router at `connect`
    notes: list[str] = field(default_factory=list)  # warnings to log at start-up

    @property
    def listen(self) -> list[str]:
        return endpoints(self.config, "listen")

    @property
    def connect(self) -> list[str]:
        return endpoints(self.config, "connect")

    def summary(self) -> str:
        mode = mode_of(self.config)
        listen = ", ".join(e + (" (a free port)" if e.endswith(":0") else "") for e in self.listen) or "nothing"
        connect = ", ".join(self.connect) or "nothing"
        return f"zenoh {mode} session ({self.origin}): listens on {listen}, connects to {connect}"


def session_plan(service_config: ServiceConfig, environ: Mapping[str, str] | None = None) -> SessionPlan:
    """The one place that decides the service's Zenoh session from its config and environment.

    - `zenoh_config` (a file): used as given; `zenoh_listen` / `zenoh_connect` replace its endpoints.
    - else with `[ros2] enabled`: as an rmw_zenoh node: `ZENOH_SESSION_CONFIG_URI` or
      `ros_default_config()`, then `ZENOH_CONFIG_OVERRIDE`, then the two flags.
    - else the loopback default (listen tcp/127.0.0.1:7447), with the two flags.
    """
    env = os.environ if environ is None else environ
    path = service_config.zenoh_config
    listen = _flag(service_config.zenoh_listen, listen=True)
    connect = _flag(service_config.zenoh_connect)
    ros2 = service_config.ros2.enabled
    notes: list[str] = []
    if path:
        cfg = load_config(path, listen=listen, connect=connect)
        plan = SessionPlan(cfg, f"file {path}")
        if ros2 and env.get(ENV_OVERRIDE):
            notes.append(f"{ENV_OVERRIDE} is set but not applied: --zenoh-config {path} is used as written")
    elif ros2:
        uri = env.get(ENV_SESSION_URI, "").strip()
        if uri:
            try:
                cfg, origin = load_config(uri), f"{ENV_SESSION_URI}={uri}"
            except ZenohConfigError as exc:
                raise ZenohConfigError(f"{ENV_SESSION_URI}={uri}: {exc} (unset it for rmw_zenoh's default)") from exc
        else:
            cfg, origin = ros_default_config(), "rmw_zenoh's default node session"
        override = env.get(ENV_OVERRIDE, "")
        if override.strip():
            keys = apply_override(cfg, override)
            origin += f" + {ENV_OVERRIDE} ({', '.join(keys)})"
        if listen is not None:
            _set(cfg, "listen/endpoints", listen)
        if connect is not None:
            _set(cfg, "connect/endpoints", connect)
        plan = SessionPlan(cfg, origin, ros_style=mode_of(cfg) != "router" and bool(endpoints(cfg, "connect")))
    else:
        cfg = service_config_for(listen, connect)
        plan = SessionPlan(cfg, "loopback default")
    for reason in is_exposed(plan.config):
        notes.append(f"{reason}; make sure authentication and ACLs are configured (docs/zenoh.md)")
    plan.notes = notes
    return plan


def service_config_for(listen: Sequence[str] | None, connect: Sequence[str] | None) -> zenoh.Config:
    return service_config(listen if listen is not None else (DEFAULT_ENDPOINT,), connect or ())


def _flag(value: str | Sequence[str] | None, *, listen: bool = False) -> list[str] | None:
    if value is None or value == "":
        return None
    return [normalize_endpoint(e, listen=listen) for e in ([value] if isinstance(value, str) else value)]


def no_router_hint(connect: Sequence[str]) -> str:
    """What to say when an rmw_zenoh-style session finds no router (ROS nodes cannot see it)."""
    where = ", ".join(connect) or ROS_ROUTER_ENDPOINT
    return (
        f"no Zenoh router answers at {where}: ROS 2 nodes will not see this robot until one does "
        "(the service keeps trying). Start one on this machine with `p3dx-rt router` "
        "(or `ros2 run rmw_zenoh_cpp rmw_zenohd`), point at another with --connect ENDPOINT, "
        "or run without a router: --zenoh-listen tcp/127.0.0.1:7447 for local p3dx-rt clients "
        "(docs/ros2.md, 'Robot PC setups')"
    )
