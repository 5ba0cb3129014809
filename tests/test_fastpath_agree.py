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
    wake = slow.wake_at()
    a = slow.begin(wake, started, sip_t=sip_t, last_sip_t=sip_t - 0.1, sip_period=0.1, woke_for=wake)
    b = fast.begin_on_sip(sip_t, started, d)
    assert a.trigger == "sip"
    assert bits(tuple(getattr(a, f) for f in a.__slots__)) == bits(tuple(getattr(b, f) for f in b.__slots__))
    assert bits((slow.offset, slow.k, slow._skipped_pending)) == bits((fast.offset, fast.k, fast._skipped_pending))
    assert math.isfinite(fast.offset)


# ------------------------------------------------------------------------ mapper
def _mapper_pair(mode: str, accel: float | None, rot_accel: float | None, quantise: bool) -> tuple[object, object]:
    from p3dx_rt.mapping import MappingConfig, VelocityMapper
    from p3dx_rt.params import RobotParams

    p = RobotParams()
    cfg = MappingConfig(mode=mode, accel_m_s2=accel, rot_accel_deg_s2=rot_accel, quantise=quantise)  # type: ignore[arg-type]
    return tuple(VelocityMapper(cfg, T=0.1, alpha_n=p.alpha, pi_n=p.pi) for _ in range(2))  # type: ignore[return-value]


def _output(u_A: float, u_P: float, alpha_hat: float, pi_hat: float) -> object:
    from p3dx_rt.controller import ControlOutput

    z = 0.0
    return ControlOutput(
        0, u_A, u_P, z, z, z, z, z, z, z, z, z, "robust", "robust", alpha_hat, pi_hat, z, z, z, z, z, z, z, z, z, z, 1.0
    )


SPEED = st.floats(min_value=-3.0, max_value=3.0, allow_nan=False)
GAIN = st.floats(0.01, 100.0)
STEPS = st.lists(st.tuples(SPEED, SPEED, FIN, FIN, GAIN, GAIN), min_size=1, max_size=12)


@settings(max_examples=300, deadline=None)
@given(
    mode=st.sampled_from(["nominal", "estimated"]),
    accel=st.none() | st.floats(min_value=0.01, max_value=5.0),
    rot_accel=st.none() | st.floats(min_value=1.0, max_value=500.0),
    quantise=st.booleans(),
    steps=STEPS,
)
def test_mapper_command_is_setpoint_limit_on_grid(
    mode: str, accel: float | None, rot_accel: float | None, quantise: bool, steps: list[tuple[float, ...]]
) -> None:
    """Over a run of steps (the acceleration limit and the rounding residual carry state), with
    non-finite commands refused the same way."""
    slow, fast = _mapper_pair(mode, accel, rot_accel, quantise)
    for v, w, u_A, u_P, a_hat, p_hat in steps:
        out = _output(u_A * 1e-3, u_P * 1e-3, a_hat, p_hat)
        try:
            a: object = slow.on_grid(*slow.limit(*slow.setpoint(v, w, out)))  # type: ignore[attr-defined]
        except ValueError as exc:
            a = ("refused", str(exc))
        try:
            b: object = fast.command(v, w, out)  # type: ignore[attr-defined]
        except ValueError as exc:
            b = ("refused", str(exc))
        assert bits(a) == bits(b)
        assert bits((slow._prev, slow._residual)) == bits((fast._prev, fast._residual))  # type: ignore[attr-defined]


def test_mapper_command_refuses_a_non_finite_command_and_keeps_its_state() -> None:
    slow, fast = _mapper_pair("nominal", None, None, True)
    out = _output(math.inf, 0.0, 1.0, 1.0)
    fast.command(0.2, 0.0, _output(0.0, 0.0, 1.0, 1.0))  # type: ignore[attr-defined]
    before = (fast._prev, fast._residual)  # type: ignore[attr-defined]
    try:
        fast.command(0.2, 0.0, out)  # type: ignore[attr-defined]
    except ValueError as exc:
        assert "non-finite velocity command" in str(exc)
    else:
        raise AssertionError("a non-finite command was mapped")
    assert (fast._prev, fast._residual) == before  # type: ignore[attr-defined]


# ------------------------------------------------------------------------ controller
@settings(max_examples=500, deadline=None)
@given(a=st.floats(min_value=-1e9, max_value=1e9) | st.floats(min_value=-20.0, max_value=20.0))
def test_the_controllers_written_out_wrap_is_wrap_angle(a: float) -> None:
    from p3dx_rt import controller as c
    from p3dx_rt.model import wrap_angle

    w = c._fmod(a + c._PI, c._TWO_PI)
    assert bits((w + c._TWO_PI if w <= 0.0 else w) - c._PI) == bits(wrap_angle(a))


@settings(max_examples=200, deadline=None)
@given(
    x=st.tuples(*[st.floats(min_value=-5.0, max_value=5.0)] * 6),
    refs=st.lists(st.tuples(*[st.floats(min_value=-5.0, max_value=5.0)] * 5), min_size=3, max_size=3),
    preset=st.sampled_from(["paper", "tuned", "arcos"]),
)
def test_controller_heading_error_is_wrap_angle_of_the_reference_heading(
    x: tuple[float, ...], refs: list[tuple[float, ...]], preset: str
) -> None:
    from p3dx_rt.controller import ControllerConfig, SlidingModeController
    from p3dx_rt.model import wrap_angle
    from p3dx_rt.params import RobotParams
    from p3dx_rt.reference import RefSample

    ctl = SlidingModeController(ControllerConfig.preset(preset), RobotParams())
    r = [RefSample(rx, ry, rth, rvx, rvy, 0.0) for rx, ry, rth, rvx, rvy in refs]
    for _ in range(2):
        out = ctl.step(x, r[0], r[1], r[2])
        assert bits(out.heading_error) == bits(wrap_angle(x[2] - r[0].theta))
        assert bits(out.A_k) == bits(wrap_angle(out.A_k))  # already wrapped: in (-pi, pi]


# ------------------------------------------------------------------------ safety limiter
def _apply_with_step(lim: object, v_m_s: float, omega_rad_s: float, dt: float) -> tuple[float, float]:
    """`VelocityLimiter.apply` spelled with its public `_step`, one call per axis."""
    from p3dx_rt.safety.limits import VelocityLimiter

    assert isinstance(lim, VelocityLimiter)
    if not (math.isfinite(v_m_s) and math.isfinite(omega_rad_s)):
        v_m_s, omega_rad_s = 0.0, 0.0
    L = lim.limits
    v = VelocityLimiter._step(lim.v, v_m_s, L.max_speed_m_s, L.max_accel_m_s2, dt)
    w = VelocityLimiter._step(lim.omega, omega_rad_s, L.max_turn_rate_rad_s, L.max_turn_accel_rad_s2, dt)
    if abs(v - v_m_s) > 1e-9 or abs(w - omega_rad_s) > 1e-9:
        lim.clamped += 1
    lim.v, lim.omega = v, w
    return v, w


ANY = st.floats(allow_nan=True, allow_infinity=True)
CMD = st.floats(min_value=-3.0, max_value=3.0) | st.sampled_from([0.0, -0.0]) | ANY


@settings(max_examples=500, deadline=None)
@given(steps=st.lists(st.tuples(CMD, CMD, st.floats(min_value=-0.2, max_value=0.5) | ANY), min_size=1, max_size=15))
def test_limiter_apply_is_step_per_axis(steps: list[tuple[float, float, float]]) -> None:
    from p3dx_rt.safety.limits import SafetyLimits, VelocityLimiter

    slow, fast = VelocityLimiter(SafetyLimits()), VelocityLimiter(SafetyLimits())
    for v, w, dt in steps:
        assert bits(_apply_with_step(slow, v, w, dt)) == bits(fast.apply(v, w, dt))
        assert bits((slow.v, slow.omega, slow.clamped)) == bits((fast.v, fast.omega, fast.clamped))


# ------------------------------------------------------------------------ the driver's write
async def test_set_velocity_writes_what_clamp16_says_for_every_kind_of_value() -> None:
    """Integers in range skip `_clamp16`'s call; everything else (floats, bools, out of range,
    NaN) takes it as before: the same bytes and the same remembered motion, a refusal changing nothing."""
    import asyncio

    from p3dx_rt.arcos import commands as C
    from p3dx_rt.drivers.client import ArcosClient
    from p3dx_rt.drivers.client.commands import _clamp16
    from p3dx_rt.drivers.errors import ArcosConnectionError
    from p3dx_rt.drivers.fake import FakeRobot, FakeRobotServer, register, unregister

    server = FakeRobotServer(FakeRobot())
    register("fastpath", server)
    client = ArcosClient("fake://fastpath")
    try:
        async with asyncio.timeout(5):
            await client.connect()
        tr = client.transport
        assert tr is not None
        sent: list[bytes] = []
        real = tr.write
        tr.write = lambda data: (sent.append(bytes(data)), real(data))[1]  # type: ignore[method-assign]
        values: list[float] = [0, 1, -1, 300, -300, 32767, -32767, 32768, -32768, 10**6, -(10**6), True, False]
        values += [0.0, -0.0, 0.4999, 0.5, -0.5, 1.5, 2.5, 32767.4, 32767.6, -40000.0, 1e300]
        for v in values:
            for w in (0, -7, 7.5, 40000):
                sent.clear()
                client.set_velocity(v, w)
                want = (_clamp16(v), _clamp16(w))
                assert client._motion == ("vel", *want)
                assert sent == [C.vel(want[0]) + C.rvel(want[1])]
                assert all(type(x) is int for x in client._motion[1:])
        before = client._motion
        for bad in (math.nan, math.inf, -math.inf):
            sent.clear()
            try:
                client.set_velocity(bad, 0)
            except ValueError as exc:
                assert "must be finite" in str(exc)
            else:
                raise AssertionError(f"set_velocity({bad}) was written")
            assert sent == [] and client._motion == before
        await client.disconnect()
        try:
            client.set_velocity(100, 0)
        except ArcosConnectionError as exc:
            assert "not connected" in str(exc)
        else:
            raise AssertionError("a velocity was accepted on a closed client")
    finally:
        unregister("fastpath")
        await server.aclose()


# ------------------------------------------------------------------------ SIP intake
I16 = st.integers(min_value=-32768, max_value=32767)
SIPS = st.lists(
    st.tuples(I16, I16, st.integers(-2048, 2047), I16, I16, st.none() | I16, st.floats(0.0, 0.3)),
    min_size=1,
    max_size=15,
)


def _sip(x: int, y: int, th: int, lv: int, rv: int, rot: int | None) -> object:
    from p3dx_rt.arcos.packets import Sip

    return Sip(xpos=x, ypos=y, thpos=th, l_vel=lv, r_vel=rv, rotvel=rot)


@settings(max_examples=300, deadline=None)
@given(sips=SIPS)
def test_odometry_update_is_unwrap_delta15_and_wrap_angle(sips: list[tuple]) -> None:  # type: ignore[type-arg]
    from p3dx_rt.arcos.units import Odometry, _sext15, units_for_subclass, unwrap_delta15
    from p3dx_rt.model import wrap_angle

    u = units_for_subclass("p3dx")
    odo = Odometry(u)
    xu = yu = 0
    last: tuple[int, int] | None = None
    for x, y, th, lv, rv, rot, _ in sips:
        got = odo.update(_sip(x, y, th, lv, rv, rot))  # type: ignore[arg-type]
        x15, y15 = x & 0x7FFF, y & 0x7FFF
        if last is None:
            xu, yu = _sext15(x15), _sext15(y15)
        else:
            xu += unwrap_delta15(x15, last[0])
            yu += unwrap_delta15(y15, last[1])
        last = (x15, y15)
        want = (xu * u.dist_conv * 1e-3, yu * u.dist_conv * 1e-3, wrap_angle(th * u.angle_conv))
        assert bits(got) == bits(want)
        assert (odo.x_units, odo.y_units) == (xu, yu)


def _consistent_slow(p: object, r: tuple, ref: tuple) -> bool:  # type: ignore[type-arg]
    """`SipPlausibility._consistent` spelled with `unwrap_delta15` and `wrap_angle`."""
    from p3dx_rt.arcos.units import unwrap_delta15
    from p3dx_rt.model import wrap_angle

    u, b = p.units, p.bounds  # type: ignore[attr-defined]
    dt = max(r[3] - ref[3], p.cycle_s)  # type: ignore[attr-defined]
    dist_mm = math.hypot(unwrap_delta15(r[0], ref[0]), unwrap_delta15(r[1], ref[1])) * u.dist_conv
    dth = abs(wrap_angle((r[2] - ref[2]) * u.angle_conv)) * (180.0 / math.pi)
    v_max = min(b.v, ref[4] + b.a * dt + 20.0)
    w_max = min(b.w, ref[5] + b.aw * dt + 5.0)
    return dist_mm <= v_max * dt + 30.0 and dth <= w_max * dt + 5.0 and r[4] <= v_max


@settings(max_examples=300, deadline=None)
@given(sips=SIPS, small=st.booleans())
def test_plausibility_check_reduces_and_compares_as_its_helpers_do(sips: list[tuple], small: bool) -> None:  # type: ignore[type-arg]
    """The reduced SIP it keeps is `_reduce`'s, the verdict `_absurd`'s and `_consistent`'s: run
    against a reference built from the helpers (small steps: mostly consistent; any: mostly not)."""
    from p3dx_rt.arcos.plausibility import SipPlausibility, Verdict
    from p3dx_rt.arcos.units import units_for_subclass

    p = SipPlausibility(units_for_subclass("p3dx"), cycle_s=0.1, refuse_limit=100)
    t = 0.0
    prev: tuple[int, int] | None = None
    for x, y, th, lv, rv, rot, dt in sips:
        if small and prev is not None:
            x, y = prev[0] + x % 50, prev[1] - y % 50
            lv, rv, rot = lv % 300, rv % 300, None
        prev = (x, y)
        t += dt
        sip = _sip(x, y, th, lv, rv, rot)
        r = p._reduce(sip, t)  # type: ignore[arg-type]
        ref = p._ref
        want_accept = p._absurd(r, sip) is None and (ref is None or _consistent_slow(p, r, ref))  # type: ignore[arg-type]
        if ref is not None:
            assert p._consistent(r, ref) == _consistent_slow(p, r, ref)
        verdict = p.check(sip, t)  # type: ignore[arg-type]
        assert (verdict is Verdict.ACCEPT) == want_accept
        if want_accept:
            assert bits(p._ref) == bits(r)


# ------------------------------------------------------------------------ the command's bytes
@settings(max_examples=500, deadline=None)
@given(v=st.integers(-40000, 40000), w=st.integers(-40000, 40000))
def test_vel_rvel_is_vel_then_rvel(v: int, w: int) -> None:
    from p3dx_rt.arcos import commands as C

    def both(f: object, *a: int) -> object:
        try:
            return f(*a)  # type: ignore[operator]
        except ValueError as exc:
            return ("refused", str(exc))

    slow = both(lambda a, b: C.vel(a) + C.rvel(b), v, w)
    assert both(C.vel_rvel, v, w) == slow


@settings(max_examples=200, deadline=None)
@given(readings=st.lists(st.tuples(st.integers(0, 15), st.integers(0, 0xFFFF)), max_size=16))
def test_sip_to_state_sonar_is_each_reading_times_the_range_factor(readings: list[tuple[int, int]]) -> None:
    from p3dx_rt.arcos.packets import Sip
    from p3dx_rt.arcos.units import Odometry, sip_to_state, units_for_subclass

    for sub in ("p3dx", "p3dx-sh"):
        u = units_for_subclass(sub)
        st_ = sip_to_state(Sip(sonar=tuple(readings)), u, Odometry(u), 0.0, 1)
        assert bits(st_.sonar) == bits(tuple((n, r * (u.range_conv * 1e-3)) for n, r in readings))
        assert all(type(p) is tuple for p in st_.sonar)


@settings(max_examples=400, deadline=None)
@given(
    vx=st.floats(-2.0, 2.0),
    vy=st.floats(-2.0, 2.0),
    ref=st.tuples(*[st.floats(-4.0, 4.0)] * 5),
    vh=st.floats(0.001, 1.0),
    tiny=st.booleans(),
)
def test_the_steps_written_out_desired_is_desired(
    vx: float, vy: float, ref: tuple[float, ...], vh: float, tiny: bool
) -> None:
    """The common case `step` writes out gives what `_desired` gives, and it is taken only there."""
    from p3dx_rt import controller as c
    from p3dx_rt.reference import RefSample

    if tiny:
        vx, vy = vx * 1e-3, vy * 1e-3  # below vh: the blend
    r = RefSample(*ref, 0.0)
    n = math.hypot(vx, vy)
    common = n >= vh and r.vx * math.cos(r.theta) + r.vy * math.sin(r.theta) >= -c._REVERSING_M_S
    if common:
        assert bits((math.atan2(vy, vx), n)) == bits(c._desired(vx, vy, r, vh))
