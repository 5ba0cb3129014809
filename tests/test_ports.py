"""The one port grammar: `p3dx-rt config check` and `p3dx-rt run` give every URL the same verdict,
bad URLs are permanent errors, and the grammar is at least as strict as each backend it feeds."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import free_port

from p3dx_rt.config import ConfigError, load_config
from p3dx_rt.drivers.errors import ArcosConnectionError, PermanentLinkError, is_permanent
from p3dx_rt.drivers.transports import open_transport
from p3dx_rt.ports import FAKE_OPTIONS, PROXY_OPTIONS, PortURLError, parse_port_url

REPO = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "p3dx_rt.services.cli"]


GOOD = [
    "fake://",
    "fake://?subclass=p3dx&sip_ms=100&seed=1",
    "fake://?mass=12:16:90&noise=2&sync=restart",
    "fake://?config=off&hostbaud=yes&battery_dv=120",
    "serial:///dev/ttyS0?baud=38400",
    "/dev/ttyUSB0",
    "tcp://127.0.0.1:8101",
    "tcp://localhost",
    "tcp://[::1]:9000?timeout=0.5",
    "proxy+fake://?drop=0.1&dir=rx&fault_seed=3",
    "proxy+tcp://127.0.0.1:8101?delay_ms=5&ctl=any_name",
]
BAD = [
    ("serial://dev/ttyUSB0", "three slashes"),
    ("tcp://h:0", "port 0"),
    ("tcp://h:99999", "bad port"),
    ("tcp://h:", "empty port"),
    ("tcp://:8101", "no host"),
    ("tcp://u:p@h:8101", "passwords"),
    ("tcp://h:8101?timeout=0", "timeout"),
    ("tcp://h:8101?timeout=nan", "timeout"),
    ("fake://?bogus=1", "unknown fake robot option"),
    ("fake://?sip_ms=5", "10..255"),
    ("fake://?subclass=amigo", "subclass"),
    ("fake://?noise=nan", "noise"),
    ("fake://?slip=-1", "slip"),
    ("fake://?seed=1&seed=2", "given twice"),
    ("fake://bot?seed=1", "registered fake robot"),
    ("fake://?seed", "key=value"),
    ("fake://?mass=12:x", "mass schedule"),
    ("/dev/ttyS0?baud=0", "positive"),
    ("/dev/ttyS0?baud=9600&parity=E", "unknown option"),
    ("http://x", "unknown scheme"),
    ("udp://1.2.3.4:8101", "unknown scheme"),
    ("ttyS0", "no scheme"),
    ("", "empty"),
    ("   ", "empty"),
    ("tcp://h:8101#x", "fragment"),
    ("tcp://h\t:8101", "control characters"),
    ("proxy+ftp://x", "unknown scheme"),
    ("proxy+proxy+fake://", "cannot wrap another proxy"),
    ("proxy+fake://?drop=2", "probability"),
    ("proxy+fake://?dir=up", "dir"),
    ("proxy+fake://?ctl=a/b", "ctl"),
    ("proxy+fake://?delay_ms=-1", "delay_ms"),
]


@pytest.mark.parametrize("url", GOOD)
def test_config_accepts_what_the_grammar_accepts(url: str) -> None:
    assert load_config(port=url).port == url.strip()


@pytest.mark.parametrize(("url", "fragment"), BAD)
def test_config_and_run_refuse_the_same_urls_with_one_message(url: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as cfg:
        load_config(port=url)
    with pytest.raises(PortURLError) as grammar:
        parse_port_url(url)
    assert fragment in str(grammar.value) and str(grammar.value) in str(cfg.value)

    async def opening() -> BaseException:
        with pytest.raises(ValueError) as info:
            await open_transport(url, on_bytes=lambda b: None, on_lost=lambda e: None)
        return info.value

    t0 = time.monotonic()
    exc = asyncio.run(opening())
    assert is_permanent(exc) and str(exc) == str(grammar.value) and time.monotonic() - t0 < 2.0


async def _open_verdict(url: str) -> str:
    """What `run`'s connect step makes of a grammatically good URL: opened, or failed (which kind)."""
    try:
        tr = await open_transport(url, on_bytes=lambda b: None, on_lost=lambda e: None)
    except ArcosConnectionError as exc:
        return "permanent" if is_permanent(exc) else "transient"
    tr.close()
    return "opened"


def test_good_urls_never_fail_as_a_bad_url_when_opened() -> None:
    free = free_port()
    cases = {
        "fake://?subclass=p3dx&sip_ms=100&seed=1&mass=12:16:90&noise=2&slip=0.1&odom_noise=0.01": "opened",
        "proxy+fake://?drop=0.1&dir=rx&fault_seed=3": "opened",
        f"tcp://127.0.0.1:{free}": "transient",  # nothing listens yet: MobileSim may start
        "/dev/p3dx-no-such-device": "permanent",  # the device does not exist
        f"proxy+tcp://127.0.0.1:{free}?delay_ms=1": "transient",
    }
    for url, want in cases.items():
        assert asyncio.run(_open_verdict(url)) == want, url


def _cli(*args: str, env_port: str | None = None, timeout: float = 20) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("P3DX_RT_")}
    if env_port is not None:
        env["P3DX_RT_PORT"] = env_port
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO)


def test_config_check_and_run_processes_give_the_same_verdict(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('port = "serial://dev/ttyUSB0"\n')
    good = tmp_path / "good.toml"
    good.write_text('port = "fake://?sip_ms=50"\n')
    chk_bad = _cli("config", "check", str(bad))
    chk_good = _cli("config", "check", str(good))
    assert chk_good.returncode == 0, chk_good.stderr
    assert chk_bad.returncode == 2 and "three slashes" in chk_bad.stderr
    t0 = time.monotonic()
    run_bad = _cli("run", "--config", str(bad), timeout=10)
    assert run_bad.returncode == 2 and "three slashes" in run_bad.stderr
    assert time.monotonic() - t0 < 10
    run_env = _cli("run", env_port="tcp://h:99999", timeout=10)
    assert run_env.returncode == 2 and "bad port" in run_env.stderr


def test_parsing_imports_no_driver_and_registers_nothing() -> None:
    code = (
        "import sys, p3dx_rt.ports as p, p3dx_rt.config as c\n"
        "p.parse_port_url('proxy+fake://?ctl=x&drop=0.5'); c.load_config(port='fake://?seed=1')\n"
        "print(sorted(m for m in sys.modules if m.startswith(('p3dx_rt.drivers', 'p3dx_rt.services', "
        "'serial', 'zenoh'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=20, check=True)
    assert out.stdout.strip() == "[]"


# ---- the grammar is at least as strict as the backends ---------------------------------------


def _fake_accepts(opts: dict[str, str]) -> bool:
    from p3dx_rt.drivers.fake import FakeRobotConfig

    try:
        FakeRobotConfig.from_options(opts)
    except ValueError:
        return False
    return True


def test_fake_option_names_are_the_fake_robots() -> None:
    from p3dx_rt.drivers.fake import FakeRobotConfig

    with pytest.raises(ValueError) as info:
        FakeRobotConfig.from_options({"no_such_option": "1"})
    allowed = str(info.value).split("allowed: ", 1)[1]
    assert sorted(a.strip() for a in allowed.split(",")) == sorted(FAKE_OPTIONS)


_TOKENS = [
    "",
    "0",
    "1",
    "-1",
    "5",
    "10",
    "100",
    "255",
    "256",
    "2000",
    "32767",
    "99999",
    "1e9",
    "0.5",
    "-0.5",
    "nan",
    "inf",
    "-inf",
    "true",
    "off",
    "yes",
    "maybe",
    "p3dx",
    "P3DX",
    "p3dx-sh",
    "amigo",
    "follow",
    "restart",
    "12",
    "12:16:90",
    "12:x",
    "10,12@30",
    "name\x00",
    "Bot",
    "\u00e9",
]


#: file options: whether the file exists is the open's business (a permanent error there), not the grammar's
_FILE_OPTIONS = {"map", "truth_log"}


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(st.sampled_from(sorted(set(FAKE_OPTIONS) - _FILE_OPTIONS)), st.sampled_from(_TOKENS), max_size=3)
)
def test_every_fake_url_the_grammar_accepts_the_fake_accepts(opts: dict[str, str]) -> None:
    from urllib.parse import urlencode

    try:
        spec = parse_port_url("fake://?" + urlencode(opts))
    except ValueError:
        return
    assert dict(spec.options) == opts and _fake_accepts(opts), opts


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(sorted(set(PROXY_OPTIONS) - {"ctl"})), st.sampled_from(_TOKENS), max_size=4))
def test_every_proxy_option_set_the_grammar_accepts_builds_faults(opts: dict[str, str]) -> None:
    from urllib.parse import urlencode

    from p3dx_rt.drivers.proxy import link_for

    try:
        spec = parse_port_url("proxy+fake://?" + urlencode(opts))
    except ValueError:
        return
    link = link_for(spec)
    assert link.rx.spec is not None and link.tx.spec is not None


# ---- permanent vs transient -------------------------------------------------------------------


def test_errors_are_typed_permanent_or_transient(tmp_path: Path) -> None:
    from p3dx_rt.drivers.transports import _serial_error

    spec = parse_port_url("/dev/ttyUSB7")
    import errno as E

    kinds = {
        code: _serial_error(spec, OSError(code, os.strerror(code)))
        for code in (E.ENOENT, E.EACCES, E.EBUSY, E.ENOTTY, E.EIO)
    }
    assert {c: is_permanent(e) for c, e in kinds.items()} == {
        E.ENOENT: True,
        E.EACCES: True,
        E.EBUSY: True,
        E.ENOTTY: True,
        E.EIO: False,
    }
    assert "plugged in" in str(kinds[E.ENOENT]) and "dialout" in str(kinds[E.EACCES])
    assert is_permanent(PortURLError("x")) and not is_permanent(ArcosConnectionError("x"))
    assert not is_permanent(TimeoutError()) and is_permanent(PermanentLinkError("x"))
    try:
        raise TimeoutError("outer") from PermanentLinkError("inner")
    except TimeoutError as exc:
        assert is_permanent(exc)
    # a regular file is not a serial port: permanent, said at once
    f = tmp_path / "not-a-tty"
    f.write_text("x")
    assert asyncio.run(_open_verdict(str(f))) == "permanent"
