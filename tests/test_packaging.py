"""The installed layout: drivers/ and services/ must not become top-level modules in site-packages."""

from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def built_wheel(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """One wheel build for the module: the wheel and everything the build printed (not -q, so the
    backend's warnings are in it)."""
    out_dir = tmp_path_factory.mktemp("wheel")
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation", "-v"]
        + ["-w", str(out_dir)],
        capture_output=True,
        text=True,
        cwd=out_dir,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    (wheel,) = out_dir.glob("p3dx_rt-*.whl")
    return wheel, done.stdout + done.stderr


def test_wheel_build_has_no_packaging_warning(built_wheel: tuple[Path, str]) -> None:
    """setuptools warns when a directory Python can import is missing from `packages` (it would be
    dropped from the wheel in a later setuptools); the build must be clean, the maps shipped."""
    wheel, output = built_wheel
    assert "absent from the `packages` configuration" not in output, output[-3000:]
    assert "BuildBackendWarning" not in output, output[-3000:]
    names = zipfile.ZipFile(wheel).namelist()
    shipped = {Path(n).name for n in names if n.startswith("p3dx_rt/drivers/fake/maps/")}
    assert shipped == {p.name for p in (ROOT / "drivers" / "fake" / "maps").glob("*.map")}, shipped


def test_wheel_has_only_the_p3dx_rt_top_level(built_wheel: tuple[Path, str]) -> None:
    wheel, _ = built_wheel
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/", 1)[0] for n in names if not n.split("/", 1)[0].endswith(".dist-info")}
    assert top == {"p3dx_rt"}, top
    assert "p3dx_rt/drivers/__init__.py" in names
    assert "p3dx_rt/services/__init__.py" in names
    assert "p3dx_rt/services/cli/__init__.py" in names
    # the SDK and the pytest plugin, typed, with the plugin's entry point
    assert {"p3dx_rt/sdk/__init__.py", "p3dx_rt/sdk/py.typed", "p3dx_rt/py.typed"} <= set(names)
    assert {"p3dx_rt/testing/__init__.py", "p3dx_rt/testing/plugin.py"} <= set(names)
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry_points).decode()
    assert "p3dx-rt = p3dx_rt.services.cli:entry" in text
    assert "[pytest11]" in text and "p3dx = p3dx_rt.testing.plugin" in text


def test_console_script_runs() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "p3dx_rt.services.cli", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.startswith("p3dx-rt ")


def test_every_subcommand_module_exists_and_speaks_the_cli_protocol() -> None:
    """The full parser imports every module in SUBCOMMANDS: a missing or half-written one must
    fail here, not hide its subcommand."""
    import importlib

    from p3dx_rt.services.cli import SUBCOMMANDS, build_parser

    for name, (mod, helptext) in SUBCOMMANDS.items():
        module = importlib.import_module(mod)
        assert callable(module.add_arguments) and callable(module.run), name
        assert helptext.strip(), name
    parser = build_parser()
    choices = next(a for a in parser._actions if a.dest == "command").choices
    assert set(choices) == set(SUBCOMMANDS)


def test_running_one_subcommand_imports_only_that_subcommand() -> None:
    """Every test and operator that starts `p3dx-rt router` or `p3dx-rt run` pays its start-up;
    the client command's SDK (and numpy, pydantic) are not part of it."""
    code = (
        "import sys\n"
        "from p3dx_rt.services import cli\n"
        "try:\n"
        "    cli.main(['router', '--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "print(sorted(m for m in sys.modules if m.startswith('p3dx_rt.services.cli.cmd_') or m == 'numpy'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip().splitlines()[-1] == "['p3dx_rt.services.cli.cmd_router']", out.stdout


def _setuptools_layout() -> tuple[list[str], dict[str, str]]:

    st = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    return list(st["packages"]), dict(st["package-dir"])


def _folder_of(package: str, package_dir: dict[str, str]) -> Path:
    """The repository folder setuptools takes `package` from (the longest mapped prefix wins)."""
    parts = package.split(".")
    for n in range(len(parts), 0, -1):
        prefix = ".".join(parts[:n])
        if prefix in package_dir:
            return ROOT / package_dir[prefix] / Path(*parts[n:])
    raise AssertionError(f"{package}: no package-dir entry maps it")


def test_the_package_list_matches_the_folders() -> None:
    """Every folder with an `__init__.py` under a mapped root is a listed package (a new subpackage
    left out of pyproject.toml would be missing from the wheel, though the editable install finds
    it), and every listed package is a folder that exists."""
    packages, package_dir = _setuptools_layout()
    for pkg in packages:
        assert _folder_of(pkg, package_dir).is_dir(), f"{pkg} is listed but its folder is missing"
    roots = {pkg: ROOT / folder for pkg, folder in package_dir.items() if pkg.count(".") <= 1}
    found: set[str] = set()
    for pkg, root in roots.items():
        for init in root.rglob("__init__.py"):
            rel = init.parent.relative_to(root).parts
            if "__pycache__" in rel or (pkg == "p3dx_rt" and rel and rel[0] in ("drivers", "services")):
                continue
            found.add(".".join([pkg, *rel]))
    missing = sorted(found - set(packages))
    assert missing == [], f"add to [tool.setuptools] packages in pyproject.toml: {missing}"


def test_every_service_entry_point_leaves_without_finalization() -> None:
    """A `python -m` module of services/ may hold Zenoh sessions: it ends through
    `process_exit.leave`, never `sys.exit` (a Zenoh thread during finalization aborts or hangs it)."""
    mains = []
    for path in sorted((ROOT / "services").rglob("*.py")):
        text = path.read_text()
        if 'if __name__ == "__main__":' not in text:
            continue
        block = text.split('if __name__ == "__main__":', 1)[1]
        mains.append(path.relative_to(ROOT).as_posix())
        assert "leave(" in block or "entry()" in block, f"{path}: its __main__ block does not end through leave()"
        assert "sys.exit" not in block, f"{path}: sys.exit in its __main__ block"
    assert len(mains) >= 3, mains


def test_the_calibrate_service_child_exits_at_once_when_its_parent_goes() -> None:
    """The child `calibrate --port` starts: ready on its bridge, then its stdin closed (the parent
    gone) ends it with 0, promptly, and it holds no pipe of the parent's after that."""
    import socket
    import time

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    robot = subprocess.Popen(
        [sys.executable, "-m", "p3dx_rt.services.cli", "fake-robot", "--listen", f"tcp://127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        with socket.socket() as s2:
            s2.bind(("127.0.0.1", 0))
            zport = s2.getsockname()[1]
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end:
            with socket.socket() as c:
                if c.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.05)
        child = subprocess.Popen(
            [sys.executable, "-m", "p3dx_rt.services.remote.calib_service", "--port", f"tcp://127.0.0.1:{port}"]
            + ["--robot-id", "t", "--listen", f"tcp/127.0.0.1:{zport}"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert child.stdout is not None and child.stdin is not None
        assert child.stdout.readline().strip() == "ready"
        t0 = time.monotonic()
        child.stdin.close()
        child.stdin = None  # closed by hand: communicate() only reads
        _, err = child.communicate(timeout=15)
        assert child.returncode == 0, err
        assert time.monotonic() - t0 < 10, err
    finally:
        robot.terminate()
        robot.wait(10)
