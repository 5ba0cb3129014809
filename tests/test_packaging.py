"""The installed layout: drivers/ and services/ must not become top-level modules in site-packages."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_has_only_the_p3dx_rt_top_level(tmp_path: Path) -> None:
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(ROOT),
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
        ],
        check=True,
        cwd=tmp_path,
    )
    (wheel,) = tmp_path.glob("p3dx_rt-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/", 1)[0] for n in names if not n.split("/", 1)[0].endswith(".dist-info")}
    assert top == {"p3dx_rt"}, top
    assert "p3dx_rt/drivers/__init__.py" in names
    assert "p3dx_rt/services/__init__.py" in names
    assert "p3dx_rt/services/cli.py" in names
    # the SDK and the pytest plugin, typed, with the plugin's entry point
    assert {"p3dx_rt/sdk/__init__.py", "p3dx_rt/sdk/py.typed", "p3dx_rt/py.typed"} <= set(names)
    assert {"p3dx_rt/testing/__init__.py", "p3dx_rt/testing/plugin.py"} <= set(names)
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry_points).decode()
    assert "p3dx-rt = p3dx_rt.services.cli:main" in text
    assert "[pytest11]" in text and "p3dx = p3dx_rt.testing.plugin" in text


def test_console_script_runs() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "p3dx_rt.services.cli", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.startswith("p3dx-rt ")


def test_every_subcommand_module_exists_and_speaks_the_cli_protocol() -> None:
    """`p3dx-rt --help` imports every module in SUBCOMMANDS: a missing or half-written one must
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
