"""Print the JSON Schemas of every Zenoh payload, keyed by the key that carries it.

Keys are relative to `p3dx/<robot_id>/`; "(reply)" / "(reply_err)" are query answers.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("key", nargs="?", help="only this key's schema (e.g. telemetry, cmd/teleop)")
    parser.add_argument("--list", action="store_true", help="list the keys only")


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from p3dx_rt import schemas

    all_ = schemas.all_schemas()
    if args.list:
        for key in sorted(all_):
            print(key)
        return 0
    if args.key:
        if args.key not in all_:
            print(
                f"p3dx-rt schema: unknown key {args.key!r}; choose one of: {', '.join(sorted(all_))}", file=sys.stderr
            )
            return 2
        print(json.dumps(all_[args.key], indent=2, sort_keys=True))
        return 0
    print(schemas.dumps_schemas())
    return 0
