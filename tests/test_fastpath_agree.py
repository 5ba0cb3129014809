"""The hot path's fused methods agree with the public ones they stand beside, to the bit.

Each fused method (one call on the SIP path instead of a chain of small ones) is run beside the
slow, public spelling on two copies of the same object over random inputs; results and the state
left behind must be equal as floats (`==` on the bit patterns, NaN and -0.0 included).
"""

from __future__ import annotations

import copy
import math
import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from p3dx_rt.schedule import TickScheduler

FIN = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


def bits(x: object) -> object:
    """Floats as their bit patterns (so -0.0 != 0.0 and NaN == NaN), recursively through tuples."""
    if isinstance(x, float):
        return struct.pack("<d", x)
    if isinstance(x, tuple | list):
        return tuple(bits(v) for v in x)
    return x


# ------------------------------------------------------------------------ scheduler
@settings(max_examples=400, deadline=None)
@given(
    period=st.floats(min_value=0.02, max_value=1.0),
    origin=FIN,
    frac=st.floats(min_value=0.01, max_value=0.49),
    gain=st.floats(min_value=0.0, max_value=1.0),
    k=st.integers(min_value=0, max_value=10**6),
    offset=st.floats(min_value=-0.05, max_value=0.05),
    where=st.floats(min_value=-1.0, max_value=1.0),
    late=st.floats(min_value=0.0, max_value=0.01),
    pending=st.integers(min_value=0, max_value=5),
)
def test_begin_on_sip_is_begin_for_a_sip_inside_the_window(
    period: float,
    origin: float,
    frac: float,
    gain: float,
    k: int,
    offset: float,
    where: float,
    late: float,
    pending: int,
) -> None:
    slow = TickScheduler(period, origin, phase_lock=True, window_s=frac * period, lock_gain=gain)
    slow.k, slow.offset, slow._skipped_pending = k, offset, pending
    fast = copy.copy(slow)
    d = slow.deadline
    sip_t = d + where * slow.window
    if not slow.sip_in_window(sip_t):
        return  # rounding put it just outside: the fast path is never asked
    started = sip_t + late
    a = slow.begin(slow.wake_at(), started, sip_t=sip_t, last_sip_t=sip_t - 0.1, sip_period=0.1, woke_for=slow.wake_at())
    b = fast.begin_on_sip(sip_t, started, d)
    assert a.trigger == "sip"
    assert bits(tuple(getattr(a, f) for f in a.__slots__)) == bits(tuple(getattr(b, f) for f in b.__slots__))
    assert bits((slow.offset, slow.k, slow._skipped_pending)) == bits((fast.offset, fast.k, fast._skipped_pending))
    assert math.isfinite(fast.offset)
