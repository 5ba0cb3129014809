"""The shape rule: no module in p3dx_rt/, drivers/ or services/ over ~500 lines unless its docstring
says why, and none in drivers/ or services/ over 700 lines even with a reason.

A file that grows past the limit either splits into parts one can read in one sitting, or states
in a `Size:` paragraph of its module docstring why it is one piece.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIMIT = 550  # "about 500": a formatter pass must not break the build over a few lines
HARD_LIMIT = 700  # drivers/ and services/: split, whatever the reason
FOLDERS = ("p3dx_rt", "drivers", "services")
HARD_FOLDERS = ("drivers", "services")

#: Modules being split on other branches; each entry goes once its split is merged.
KNOWN_LONG: frozenset[str] = frozenset()
KNOWN_OVER_HARD: frozenset[str] = frozenset()


def _lines(path: Path) -> int:
    return path.read_text().count("\n")


def _modules(folders: tuple[str, ...], root: Path = ROOT) -> list[Path]:
    return [p for folder in folders for p in sorted((root / folder).rglob("*.py"))]


def too_long_without_reason(
    folders: tuple[str, ...], known: frozenset[str] = frozenset(), root: Path = ROOT
) -> list[str]:
    """Modules over LIMIT lines whose docstring has no `Size:` reason (those in `known` excepted)."""
    bad = []
    for path in _modules(folders, root):
        rel = path.relative_to(root).as_posix()
        text = path.read_text()
        n = text.count("\n")
        if n <= LIMIT or rel in known:
            continue
        doc = ast.get_docstring(ast.parse(text)) or ""
        if "Size:" not in doc:
            bad.append(f"{rel}: {n} lines and no 'Size:' reason in its docstring")
    return bad


def over_hard_limit(folders: tuple[str, ...], known: frozenset[str] = frozenset(), root: Path = ROOT) -> list[str]:
    out = []
    for p in _modules(folders, root):
        rel = p.relative_to(root).as_posix()
        if rel not in known and _lines(p) > HARD_LIMIT:
            out.append(f"{rel}: {_lines(p)} lines (split it: the limit is {HARD_LIMIT})")
    return out


def test_every_long_module_says_why_it_is_one_piece() -> None:
    assert too_long_without_reason(FOLDERS, KNOWN_LONG) == []


def test_no_driver_or_service_module_is_over_the_hard_limit() -> None:
    assert over_hard_limit(HARD_FOLDERS, KNOWN_OVER_HARD) == []


def test_the_rule_catches_long_modules_in_the_core_and_the_hard_limit_in_services(tmp_path: Path) -> None:
    """The checks are not vacuous: a long core module without a reason fails, one with a reason
    passes, and a services/ module over the hard limit fails even with a reason."""
    (tmp_path / "p3dx_rt").mkdir()
    (tmp_path / "services").mkdir()
    body = "x = 1\n" * (LIMIT + 5)
    (tmp_path / "p3dx_rt" / "long.py").write_text('"""No reason."""\n' + body)
    (tmp_path / "p3dx_rt" / "said.py").write_text('"""A reason.\n\nSize: one table."""\n' + body)
    (tmp_path / "services" / "huge.py").write_text('"""Size: one piece."""\n' + "x = 1\n" * (HARD_LIMIT + 1))
    assert too_long_without_reason(FOLDERS, root=tmp_path) == [
        f"p3dx_rt/long.py: {LIMIT + 6} lines and no 'Size:' reason in its docstring"
    ]
    assert over_hard_limit(HARD_FOLDERS, root=tmp_path) == [
        f"services/huge.py: {HARD_LIMIT + 2} lines (split it: the limit is {HARD_LIMIT})"
    ]
    assert over_hard_limit(HARD_FOLDERS, frozenset({"services/huge.py"}), root=tmp_path) == []


def test_known_exceptions_are_still_long() -> None:
    """An entry whose module was split (or deleted) must leave the list, so it cannot hide a new one."""
    stale = [k for k in KNOWN_LONG | KNOWN_OVER_HARD if not (ROOT / k).is_file() or _lines(ROOT / k) <= LIMIT]
    assert stale == [], f"remove from the known exceptions: {stale}"
