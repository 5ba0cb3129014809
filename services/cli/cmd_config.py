"""Check or print the service configuration (`p3dx-rt config check FILE`, `p3dx-rt config example`).

`check` validates exactly as `p3dx-rt run` would (file + P3DX_RT_* environment) and exits 0 with the
effective configuration (as TOML, each value not a default marked with where it came from), the
values the environment changed (variable, old -> new) and the safety warnings `run` would log; or
it exits 2 with one line per bad field.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    check = sub.add_parser(
        "check", help="validate a config file and the environment overrides; print the effective config"
    )
    check.add_argument("file", metavar="FILE")
    check.add_argument("--json", action="store_true", help="print the effective configuration as JSON")
    sub.add_parser("example", help="print a complete, commented example config (the defaults)")


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from p3dx_rt.config import ConfigError, effective_toml, example_toml, load_config, unknown_env

    if args.config_command == "example":
        sys.stdout.write(example_toml())
        return 0
    try:
        cfg = load_config(args.file)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return 2
    for warning in unknown_env():
        print(f"warning: {warning}", file=sys.stderr)
    for warning in cfg.warnings():
        print(f"warning: {warning}", file=sys.stderr)
    if args.json:
        print(json.dumps(cfg.summary(), indent=2))
        return 0
    print(
        f"# {args.file}: OK (robot_id={cfg.robot_id}, port={cfg.port}, T={cfg.loop.period_s} s, "
        f"controller={cfg.controller_preset}, phase_lock={cfg.loop.phase_lock})"
    )
    changes = cfg.env_changes()
    if changes:
        print("# the environment changed:")
        for c in changes:
            print(f"#   {c.describe()}")
    else:
        print("# the environment changed nothing")
    print("# effective configuration:")
    sys.stdout.write(effective_toml(cfg))
    return 0
