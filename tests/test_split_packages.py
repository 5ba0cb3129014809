"""The modules split into packages keep their public names where callers import them from.

`drivers/client.py`, `p3dx_rt/safety.py` and `p3dx_rt/plant.py` became packages; every name they
exported before must still import from the old path, be listed in its `__all__`, and be the very
object its part module defines (not a copy that would drift, e.g. a second `ServiceState` enum).
"""

from __future__ import annotations

import importlib

import pytest

#: What each module exported (its ``__all__``) before it became a package.
EXPORTED_BEFORE = {
    "p3dx_rt.drivers.client": [
        "ArcosClient",
        "ClientState",
        "ClientStats",
        "Identity",
        "ArcosError",
        "ArcosConnectionError",
        "ArcosHandshakeError",
        "ArcosTimeoutError",
        "ArcosProtocolError",
    ],
    "p3dx_rt.safety": [
        "ServiceState",
        "Event",
        "TABLE",
        "STAY",
        "REFUSE",
        "CommandRejected",
        "IllegalTransition",
        "Transition",
        "LEGAL_TRANSITIONS",
        "SafetyLimits",
        "SafetyTimeouts",
        "SafetySupervisor",
        "VelocityLimiter",
        "StopReason",
        "Lease",
        "Counters",
        "MOTION_STATES",
        "CONNECTED_STATES",
    ],
    "p3dx_rt.plant": [
        "WheelPair",
        "TorquePlant",
        "ServoConfig",
        "ServoPlant",
        "integrate_zoh",
        "integrate_zoh_rk4",
        "integrate_zoh_fast",
    ],
}


@pytest.mark.parametrize("module", sorted(EXPORTED_BEFORE))
def test_every_name_exported_before_the_split_still_imports_from_the_old_path(module: str) -> None:
    mod = importlib.import_module(module)
    assert mod.__path__, f"{module} is expected to be a package now"
    missing = [n for n in EXPORTED_BEFORE[module] if not hasattr(mod, n)]
    assert missing == [], f"{module} lost {missing}"
    assert set(EXPORTED_BEFORE[module]) <= set(mod.__all__)


@pytest.mark.parametrize("module", sorted(EXPORTED_BEFORE))
def test_reexported_names_are_the_objects_of_the_part_modules(module: str) -> None:
    """A class defined twice (once in a part, once in the package) would make isinstance checks and
    enum comparisons fail across callers; each name has exactly one home inside the package."""
    mod = importlib.import_module(module)
    checked = 0
    for name in EXPORTED_BEFORE[module]:
        obj = getattr(mod, name)
        home = getattr(obj, "__module__", None)
        if not isinstance(home, str) or not home.startswith(module + "."):
            continue  # errors, constants and partials live elsewhere or have no home module
        assert getattr(importlib.import_module(home), name) is obj, f"{module}.{name} is not {home}.{name}"
        checked += 1
    assert checked >= 3, f"{module}: its classes should be defined in its part modules"
