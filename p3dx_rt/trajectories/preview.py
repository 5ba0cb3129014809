"""What a plan will do, without running it: segments, duration, time scale and the limits that bind."""

from __future__ import annotations

import math
from typing import Any

from .approach import PlannedTrajectory, segments
from .base import DEMANDS, ProfileLimits, StartPose
from .pathspec import _PathSpec
from .profile import bounded_peaks
from .registry import parse_trajectory, plan
from .timescale import ScaledPath

#: a peak within this fraction of its limit counts as binding
_BINDS = 0.98


def describe_plan(spec: object, limits: ProfileLimits | None = None, start: StartPose | None = None) -> dict[str, Any]:
    """A JSON-ready description of the trajectory ``spec`` planned from ``start`` inside ``limits``.

    ``slowed`` says which limit made the path slower than its nominal timing, where (nominal time
    of the largest demand) and by how much (the time scale); ``binding`` lists every limit the plan
    reaches. Raises what :func:`p3dx_rt.trajectories.plan` raises for a bad spec.
    """
    parsed = parse_trajectory(spec)
    lim = limits or ProfileLimits()
    built = plan(parsed, start, lim)
    dur = built.duration
    horizon = dur if dur is not None and math.isfinite(dur) else 120.0
    peaks = bounded_peaks(built, horizon)
    eff = parsed.profile_limits(lim) if isinstance(parsed, _PathSpec) else lim
    binding = [n for n in DEMANDS if peaks[n] >= _BINDS * eff.of(n)]
    path = built.path if isinstance(built, PlannedTrajectory) else built
    slowed = path.binding
    approach = built.approach_s
    stretches = path.slowed if isinstance(path, ScaledPath) else []
    return {
        "type": parsed.type,
        "profile": parsed.profile if isinstance(parsed, _PathSpec) else None,
        "duration_s": dur,
        "approach_s": approach,
        "time_scale": float(path.time_scale),
        "slowed": dict(slowed) if slowed else None,
        "slowed_stretches": [
            {**st, "from_s": st["from_s"] + approach, "to_s": st["to_s"] + approach} for st in stretches
        ],
        "segments": [
            {"kind": s.kind, "start_s": s.start_s, "duration_s": s.duration_s, **s.detail} for s in segments(built)
        ],
        "peaks": peaks,
        "limits": eff.model_dump(),
        "binding": binding,
    }


def format_plan(desc: dict[str, Any]) -> str:
    """The description as lines for a terminal."""
    dur = desc["duration_s"]
    lines = [
        f"{desc['type']} (profile {desc['profile']}): "
        + (f"{dur:.1f} s" if dur is not None else "endless")
        + (f", approach {desc['approach_s']:.1f} s" if desc["approach_s"] else "")
    ]
    for s in desc["segments"]:
        extra = ", ".join(
            f"{k} {v:.3g}" for k, v in s.items() if k not in ("kind", "start_s", "duration_s") and v is not None
        )
        d = s["duration_s"]
        lines.append(
            f"  {s['start_s']:6.1f} s  {s['kind']:<6} " + (f"{d:5.1f} s" if d is not None else "  ...  ") + f"  {extra}"
        )
    sl = desc["slowed"]
    if sl:
        lines.append(
            f"  slowed to {sl['scale'] * 100:.0f} % of the nominal pace where it binds most: {sl['limit']} "
            f"{sl['nominal_peak']:.3g} at the nominal timing > limit {sl['limit_value']:.3g} "
            f"(nominal t = {sl['at_nominal_s']:.1f} s)"
        )
    for st in desc.get("slowed_stretches", []):
        lines.append(
            f"  slower than nominal from {st['from_s']:.1f} s to {st['to_s']:.1f} s (down to {st['scale'] * 100:.0f} %)"
        )
    lines.append("  limits that bind: " + (", ".join(desc["binding"]) or "none"))
    return "\n".join(lines)
