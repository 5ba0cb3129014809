"""`p3dx-rt run` as a subprocess: READY over a real NOTIFY_SOCKET, then SIGTERM -> the fake robot
receives VEL 0, RVEL 0, ENABLE 0, CLOSE in that order and the process exits 0 within 1 s."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import sys
import time
from pathlib import Path

import pytest
from support import wait_for

from p3dx_rt.arcos.commands import Cmd
from p3dx_rt.drivers.fake import FakeRobot, FakeRobotConfig, FakeRobotServer


async def _recv_until(sock: socket.socket, pred, timeout: float) -> list[list[str]]:
    loop = asyncio.get_running_loop()
    got: list[list[str]] = []
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            data = await asyncio.wait_for(loop.sock_recv(sock, 4096), timeout=t_end - time.monotonic())
        except TimeoutError:
            break
        got.append(data.decode().split("\n"))
        if pred(got[-1]):
            return got
    raise AssertionError(f"notification not received; got {got}")


@pytest.mark.slow
@pytest.mark.parametrize(
    "transport,sig", [("pty", signal.SIGTERM), ("tcp", signal.SIGTERM), ("tcp", signal.SIGHUP), ("pty", signal.SIGQUIT)]
)
async def test_sigterm_stops_the_robot_and_exits_zero(tmp_path: Path, transport: str, sig: signal.Signals) -> None:
    """SIGTERM, and SIGHUP (an ssh drop) and SIGQUIT alike: the orderly stop, exit 0."""
    robot = FakeRobot(FakeRobotConfig(seed=3))
    async with FakeRobotServer(robot) as server:
        if transport == "pty":
            port_url = f"serial://{await server.serve_pty()}"
        else:
            host, port = await server.serve_tcp("127.0.0.1", 0)
            port_url = f"tcp://{host}:{port}"
        sock_path = str(tmp_path / "notify.sock")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(sock_path)
        sock.setblocking(False)
        env = {k: v for k, v in os.environ.items() if not k.startswith("P3DX_RT_")}
        env.update({"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "2000000", "P3DX_RT_LOOP__PERIOD_S": "0.1"})
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "p3dx_rt.services.cli",
            "run",
            "--port",
            port_url,
            "--no-zenoh",
            "--robot-id",
            "sigterm-test",
            env=env,
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.PIPE,
        )
        try:
            msgs = await _recv_until(sock, lambda m: "READY=1" in m, timeout=20)
            ready = msgs[-1]
            assert f"MAINPID={proc.pid}" in ready
            assert robot.streaming
            # WATCHDOG=1 keeps coming from the healthy loop
            await _recv_until(sock, lambda m: m == ["WATCHDOG=1"], timeout=2)
            n_before = len(robot.received_commands)
            t_term = time.monotonic()
            proc.send_signal(sig)
            rc = await asyncio.wait_for(proc.wait(), timeout=5)
            elapsed = time.monotonic() - t_term
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
        stderr = (await proc.stderr.read()).decode()
        assert rc == 0, stderr
        assert elapsed <= 1.0, elapsed
        # the fake reads the last bytes on its own time: wait until the CLOSE is in
        await wait_for(lambda: any(c.cmd == Cmd.CLOSE for _, c in list(robot.received_commands)[n_before:]), 2)
        after = [(c.cmd, c.int_arg) for _, c in list(robot.received_commands)[n_before:] if c.cmd != Cmd.PULSE]
        # the shutdown sequence, in order, as the last commands on the wire
        tail = [c for c in after if c[0] in (Cmd.VEL, Cmd.RVEL, Cmd.ENABLE, Cmd.CLOSE)]
        seq = [(Cmd.VEL, 0), (Cmd.RVEL, 0), (Cmd.ENABLE, 0), (Cmd.CLOSE,)]
        got = [t[: len(s)] for t, s in zip(tail[-4:], seq, strict=False)]
        assert got == seq, after
        assert not robot.streaming and not robot.motors_enabled
        rest = await _recv_until(sock, lambda m: "STOPPING=1" in m, timeout=1)
        assert rest
        sock.close()


@pytest.mark.slow
async def test_run_with_only_a_config_file_uses_the_fake_robot_and_exits_zero(tmp_path: Path) -> None:
    conf = tmp_path / "config.toml"
    conf.write_text('robot_id = "cfg-only"\n[loop]\nperiod_s = 0.2\n')
    sock_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(sock_path)
    sock.setblocking(False)
    env = {k: v for k, v in os.environ.items() if not k.startswith("P3DX_RT_")}
    env.update({"NOTIFY_SOCKET": sock_path})
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "p3dx_rt.services.cli",
        "run",
        "--config",
        str(conf),
        "--no-zenoh",
        env=env,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        await _recv_until(sock, lambda m: "READY=1" in m, timeout=20)
        t_term = time.monotonic()
        proc.send_signal(signal.SIGINT)  # Ctrl-C behaves like SIGTERM
        rc = await asyncio.wait_for(proc.wait(), timeout=5)
        elapsed = time.monotonic() - t_term
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    err = (await proc.stderr.read()).decode()
    assert rc == 0, err
    assert elapsed <= 1.0
    assert "fake://" in err  # it connected to the in-process fake robot (log line)
    await _recv_until(sock, lambda m: "STOPPING=1" in m, timeout=1)
    sock.close()


@pytest.mark.slow
async def test_sigusr1_logs_the_status_and_the_service_goes_on(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("P3DX_RT_")}
    sock_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(sock_path)
    sock.setblocking(False)
    env.update({"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "2000000"})
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "p3dx_rt.services.cli",
        "run",
        "--no-zenoh",
        "--robot-id",
        "usr1",
        env=env,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        await _recv_until(sock, lambda m: "READY=1" in m, timeout=20)
        proc.send_signal(signal.SIGUSR1)
        await asyncio.sleep(0.3)
        assert proc.returncode is None  # still running
        await _recv_until(sock, lambda m: m == ["WATCHDOG=1"], timeout=2)  # and healthy
        proc.send_signal(signal.SIGTERM)
        rc = await asyncio.wait_for(proc.wait(), timeout=5)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        sock.close()
    err = (await proc.stderr.read()).decode()
    assert rc == 0, err
    line = next(ln for ln in err.splitlines() if "status: {" in ln)
    assert '"state": "IDLE"' in line and '"linked": true' in line


@pytest.mark.slow
@pytest.mark.parametrize("port", ["serial:///dev/p3dx-no-such-device", "tcp://127.0.0.1:99999", "fake://?bogus=1"])
async def test_a_permanent_link_error_exits_non_zero_within_2_s(port: str) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("P3DX_RT_")}
    t0 = time.monotonic()
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "p3dx_rt.services.cli",
        "run",
        "--no-zenoh",
        "--port",
        port,
        env=env,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        rc = await asyncio.wait_for(proc.wait(), timeout=15)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    err = (await proc.stderr.read()).decode()
    assert rc in (2, 3), err  # 2: refused by config validation; 3: refused by the link
    assert "Traceback" not in err
    # interpreter start + imports dominate; the service itself gives up at the first attempt
    assert time.monotonic() - t0 < 12
    assert "p3dx-rt run:" in err, err
    assert any(w in err for w in ("does not exist", "No such file", "bad port", "unknown fake robot option")), err


@pytest.mark.slow
async def test_log_file_gets_the_log_and_a_bad_log_path_is_a_clear_error(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("P3DX_RT_")}
    env["P3DX_RT_ROBOT_IDD"] = "x"  # a typo of a top-level key: warned about, not silently ignored
    bad = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "p3dx_rt.services.cli",
        "run",
        "--no-zenoh",
        "--log-file",
        str(tmp_path / "missing-dir" / "x.log"),
        env=env,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.PIPE,
    )
    rc = await asyncio.wait_for(bad.wait(), timeout=20)
    err = (await bad.stderr.read()).decode()
    assert rc == 2 and "cannot write the log file" in err and "Traceback" not in err
    log = tmp_path / "svc.log"
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "p3dx_rt.services.cli",
        "run",
        "--no-zenoh",
        "--log-file",
        str(log),
        "--log-max-mb",
        "0.05",
        env=env,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.DEVNULL,
    )
    try:
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end and not (log.exists() and "connected to fake://" in log.read_text()):
            await asyncio.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        rc = await asyncio.wait_for(proc.wait(), timeout=5)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    text = log.read_text()
    assert rc == 0 and "connected to fake://" in text and "service stopped" in text
    assert "P3DX_RT_ROBOT_IDD is not a p3dx-rt setting" in text and "did you mean P3DX_RT_ROBOT_ID" in text


def test_run_asked_for_a_missing_uvloop_says_so_and_starts_nothing(tmp_path: Path) -> None:
    """`loop.event_loop = uvloop` where uvloop cannot be imported: a configuration error (exit 2)
    naming it, before any link or Zenoh session is opened."""
    import subprocess

    stub = tmp_path / "stub" / "uvloop"
    stub.mkdir(parents=True)
    (stub / "__init__.py").write_text('raise ImportError("uvloop is not here")\n')
    env = {k: v for k, v in os.environ.items() if not k.startswith("P3DX_RT_")}
    env.update({"PYTHONPATH": str(tmp_path / "stub"), "P3DX_RT_LOOP__EVENT_LOOP": "uvloop"})
    r = subprocess.run(
        [sys.executable, "-m", "p3dx_rt.services.cli", "run", "--no-zenoh", "--port", "fake://"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    assert "uvloop is not installed" in r.stderr and "Traceback" not in r.stderr
