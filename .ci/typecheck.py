"""Run mypy on the installed package layout: p3dx_rt, p3dx_rt.drivers, p3dx_rt.services.

The repository keeps drivers/ and services/ at the top level but installs them as
p3dx_rt.drivers and p3dx_rt.services (pyproject [tool.setuptools.package-dir]); the editable
install resolves that through an import hook mypy cannot follow. So this script builds a tree
of symlinks with the installed shape under build/typecheck/, runs mypy there on the package
names, and maps the reported paths back to the repository's own (drivers/x.py, not
p3dx_rt/drivers/x.py), so editors and CI logs point at real files. Exit status is mypy's.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

from mypy import api

ROOT = Path(__file__).resolve().parent.parent
TREE = ROOT / "build" / "typecheck"
# package folder inside the installed p3dx_rt -> repository folder
MOUNTS = {
    "drivers": ROOT / "drivers",
    "services": ROOT / "services",
    "sdk": ROOT / "sdk",
    "testing": ROOT / "testing",
}


def build_tree() -> Path:
    """Recreate build/typecheck/p3dx_rt as symlinks: the core's entries plus the two mounts."""
    pkg = TREE / "p3dx_rt"
    if pkg.exists():
        shutil.rmtree(pkg)
    pkg.mkdir(parents=True)
    for entry in (ROOT / "p3dx_rt").iterdir():
        if entry.name == "__pycache__" or entry.name in MOUNTS:
            continue
        (pkg / entry.name).symlink_to(entry)
    for name, target in MOUNTS.items():
        (pkg / name).symlink_to(target)
    return TREE


def to_repo_path(line: str) -> str:
    """p3dx_rt/drivers/x.py:3: ... -> drivers/x.py:3: ... (other lines unchanged)."""
    for name in MOUNTS:
        prefix = f"p3dx_rt{os.sep}{name}{os.sep}"
        if line.startswith(prefix):
            return f"{name}{os.sep}{line[len(prefix) :]}"
    return line


def main(argv: list[str]) -> int:
    tree = build_tree()
    os.chdir(tree)
    args = ["--config-file", str(ROOT / "pyproject.toml"), "--cache-dir", str(tree / ".mypy_cache")]
    stdout, stderr, status = api.run([*args, *(argv or ["-p", "p3dx_rt"])])
    sys.stdout.write("".join(to_repo_path(line) for line in stdout.splitlines(keepends=True)))
    sys.stderr.write(stderr)
    return status


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
