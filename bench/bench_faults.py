"""The fault table: the service under link cuts, corrupt/late/lost SIPs, stalls and process kills.

    .venv/bin/python -m bench.bench_faults [--quick] [--only link_cut_close,sigterm,...] [--runs N]

The scenarios are the test suite's (`tests/support/fault_rig.py`, `fault_rows.py`,
`fault_procs.py`): each row runs a real `RobotService` against the fake robot through a
`FaultLink` (the fault engine, `p3dx_rt.drivers.faults`) or as a real subprocess over a pty, and
reports runs, crashes, unintended-motion events, detection and recovery times. CI runs them with
few repetitions (`tests/test_fault_*.py`); this runs them with many and writes
bench/results/faults.json (figures + the "faults" table).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
for _p in (ROOT, ROOT / "tests"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from support.fault_procs import row_client_death, row_service_sigkill, row_service_sigterm  # noqa: E402
from support.fault_rig import Row  # noqa: E402
from support.fault_rows import (  # noqa: E402
    clean_tracking_rms,
    row_controller_stall,
    row_corruption,
    row_forged_sip,
    row_link_cut,
    row_loop_stall,
    row_sip_blackout,
    row_sip_timing,
)

# ---------------------------------------------------------------------------------------------
# the bench


ROWS: dict[str, Callable[[bool], Awaitable[list[Row]]]] = {}


def _row(name: str) -> Callable[[Callable[[bool], Awaitable[list[Row]]]], Callable[[bool], Awaitable[list[Row]]]]:
    def deco(fn: Callable[[bool], Awaitable[list[Row]]]) -> Callable[[bool], Awaitable[list[Row]]]:
        ROWS[name] = fn
        return fn

    return deco


@_row("link_cut_close")
async def _b_link_close(quick: bool) -> list[Row]:
    return [await row_link_cut(5 if quick else 50, mode="close")]


@_row("link_cut_silent")
async def _b_link_silent(quick: bool) -> list[Row]:
    return [await row_link_cut(3 if quick else 50, mode="silent")]


@_row("link_cut_proxy_url")
async def _b_link_proxy(quick: bool) -> list[Row]:
    return [
        await row_link_cut(3 if quick else 20, mode="close", front="proxy"),
        await row_link_cut(3 if quick else 20, mode="silent", front="proxy"),
    ]


@_row("link_cut_long")
async def _b_link_long(quick: bool) -> list[Row]:
    return [
        await row_link_cut(
            2 if quick else 5, mode="close", hold=(4.0, 8.0), name="link cut (close, tcp), long cuts 4-8 s"
        )
    ]


@_row("corruption")
async def _b_corrupt(quick: bool) -> list[Row]:
    secs = 6.0 if quick else 30.0
    base = await clean_tracking_rms(secs)
    rows = []
    for per, rate in (("packet", 0.01), ("packet", 0.10), ("byte", 0.01), ("byte", 0.10)):
        rows.append(await row_corruption(rate, per=per, seconds=secs, baseline=base))
    return rows


@_row("forged_sip")
async def _b_forged(quick: bool) -> list[Row]:
    return [await row_forged_sip(3 if quick else 10, d=4), await row_forged_sip(3 if quick else 10, d=1)]


@_row("sip_timing")
async def _b_sip(quick: bool) -> list[Row]:
    secs = 6.0 if quick else 30.0
    return [await row_sip_timing(k, seconds=secs) for k in ("delay", "jitter", "loss")] + [
        await row_sip_blackout(3 if quick else 20)
    ]


@_row("controller_stall")
async def _b_stall(quick: bool) -> list[Row]:
    return [await row_controller_stall(2 if quick else 10)]


@_row("loop_stall")
async def _b_loop_stall(quick: bool) -> list[Row]:
    return [await row_loop_stall(2 if quick else 5)]


@_row("sigkill")
async def _b_kill(quick: bool) -> list[Row]:
    return [await row_service_sigkill(2 if quick else 10)]


@_row("client_sigkill")
async def _b_ckill(quick: bool) -> list[Row]:
    return [await row_client_death("SIGKILL", 2 if quick else 10)]


@_row("client_sigstop")
async def _b_cstop(quick: bool) -> list[Row]:
    return [await row_client_death("SIGSTOP", 2 if quick else 10)]


@_row("sigterm")
async def _b_term(quick: bool) -> list[Row]:
    return [await row_service_sigterm(2 if quick else 10)]


def print_table(rows: list[Row]) -> None:
    hdr = f"{'fault':44} {'runs':>5} {'crash':>5} {'motion':>6} {'detect s':>9} {'recover s':>9}  pass"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        d = "-" if r.detect_s is None else f"{r.detect_s:.3f}"
        rc = "-" if r.recover_s is None else f"{r.recover_s:.3f}"
        print(
            f"{r.name[:44]:44} {r.runs:5d} {r.crashes:5d} {r.unintended_motion:6d} {d:>9} {rc:>9}  "
            f"{'yes' if r.passed else 'NO: ' + ', '.join(r.failed_checks())}"
        )


async def run_bench(names: list[str], quick: bool) -> list[Row]:
    rows: list[Row] = []
    for n in names:
        t0 = time.monotonic()
        print(f"-- {n} ...", file=sys.stderr, flush=True)
        rows += await ROWS[n](quick)
        print(f"-- {n}: {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few repetitions (minutes, not tens of minutes)")
    ap.add_argument("--only", help=f"comma-separated subset of: {', '.join(ROWS)}")
    ap.add_argument("--no-write", action="store_true", help="do not write bench/results/faults.json")
    ap.add_argument(
        "--write", action="store_true", help="with --quick: write the results anyway (they replace the full run's)"
    )
    ap.add_argument(
        "--merge",
        action="store_true",
        help="with --only: replace just these rows in the existing faults.json, keep the others",
    )
    args = ap.parse_args(argv)
    names = list(ROWS) if not args.only else [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        ap.error(f"unknown rows {unknown}; choose from {list(ROWS)}")
    import logging

    logging.basicConfig(level=logging.ERROR)
    t0 = time.monotonic()
    rows = asyncio.run(run_bench(names, args.quick))
    print_table(rows)
    for r in rows:
        if r.notes or r.extra:
            print(f"  {r.name}: {json.dumps(r.extra, default=str)} {' | '.join(r.notes[:3])}")
    if not args.no_write and (args.write or not args.quick):
        from bench.common import RESULTS_DIR, figure, write_results

        kept: list[dict[str, Any]] = []
        kept_figs: list[dict[str, Any]] = []
        if args.merge and (RESULTS_DIR / "faults.json").is_file():
            old = json.loads((RESULTS_DIR / "faults.json").read_text())
            names = {r.name for r in rows}
            kept = [f for f in old.get("faults", []) if f["name"] not in names]
            kept_figs = [
                f
                for f in old.get("figures", [])
                if f["name"].split(":")[0] not in names and f["name"] != "fault rows passing"
            ]
        figs = list(kept_figs)
        for r in rows:
            for what, worst, goal in (
                ("detection", r.detect_s, r.goal_detect_s),
                ("recovery", r.recover_s, r.goal_recover_s),
            ):
                if worst is not None:
                    g = None if goal is None else f"<= {goal:g}"
                    figs.append(figure(f"{r.name}: worst {what}", "faults", round(worst, 3), "s", g))
        table = kept + [r.as_fault() for r in rows]
        order = {
            name: i
            for i, name in enumerate(
                f["name"]
                for f in (
                    json.loads((RESULTS_DIR / "faults.json").read_text()).get("faults", [])
                    if args.merge and (RESULTS_DIR / "faults.json").is_file()
                    else []
                )
            )
        }
        table.sort(key=lambda f: order.get(f["name"], len(order)))
        figs.append(
            figure("fault rows passing", "faults", sum(bool(f["pass"]) for f in table), "rows", f">= {len(table)}")
        )
        if not args.merge:
            figs.append(figure("fault bench wall time", "faults", round(time.monotonic() - t0, 1), "s"))
        path = write_results(
            "faults",
            figs,
            {"faults": table, "quick": args.quick, **({"merged_rows": [r.name for r in rows]} if args.merge else {})},
        )
        print(f"wrote {path}")
    return 0 if all(r.passed for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
