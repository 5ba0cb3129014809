"""The project's import graph: no cycles (lazy, function-level imports included) and layers that point
inward only (testing -> sdk, services -> drivers -> p3dx_rt core; the SDK sits beside services: it
wraps `services.remote`, and the CLI's client commands are built on it)."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGES = {
    "p3dx_rt": REPO / "p3dx_rt",
    "p3dx_rt.drivers": REPO / "drivers",
    "p3dx_rt.services": REPO / "services",
    "p3dx_rt.sdk": REPO / "sdk",
    "p3dx_rt.testing": REPO / "testing",
}

#: Edges still allowed although they close a cycle, each with the reason. The fake robot imports
#: `Transport` from the dispatcher module; once it imports `p3dx_rt.drivers.link` instead (the base
#: every backend uses) this entry goes.
ALLOWED_BACK_EDGES: set[tuple[str, str]] = set()

#: The one outward edge allowed: `p3dx_rt/__init__.py` re-exports the SDK's names (`from p3dx_rt
#: import connect`) through a module `__getattr__`, loaded on first use, so `import p3dx_rt` (and
#: with it every core module) stays free of Zenoh. Nothing else in the core may name the SDK.
ALLOWED_OUTWARD: set[tuple[str, str]] = {("p3dx_rt", "p3dx_rt.sdk")}


def _modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for pkg, root in PACKAGES.items():
        for f in root.rglob("*.py"):
            rel = f.relative_to(root).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            name = ".".join([pkg, *parts])
            if pkg == "p3dx_rt" and parts and parts[0] in ("drivers", "services"):
                continue
            out[name] = f
    return out


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_pkg = path.name == "__init__.py"
    base = name if is_pkg else name.rpartition(".")[0]
    found: set[str] = set()

    def target(mod: str) -> str | None:
        while mod and mod not in known:
            mod = mod.rpartition(".")[0]
        return mod or None

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                for sub in child.orelse:
                    visit(sub)
                continue
            if isinstance(child, ast.Import):
                for a in child.names:
                    if (t := target(a.name)) is not None:
                        found.add(t)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    pkg = base
                    for _ in range(child.level - 1):
                        pkg = pkg.rpartition(".")[0]
                    mod = f"{pkg}.{child.module}" if child.module else pkg
                else:
                    mod = child.module or ""
                for a in child.names:  # `from pkg import module` imports the module
                    if (t := target(f"{mod}.{a.name}")) is not None:
                        found.add(t)
            visit(child)

    visit(tree)
    found.discard(name)
    return found


@functools.cache
def _parsed() -> dict[str, frozenset[str]]:
    """Every module parsed once per test process (the files do not change during a run)."""
    mods = _modules()
    known = set(mods)
    return {m: frozenset(_imports(m, p, known)) for m, p in mods.items()}


def _graph() -> dict[str, set[str]]:
    """A fresh copy of the graph: tests plant edges in theirs."""
    return {m: set(deps) for m, deps in _parsed().items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def _layer(mod: str) -> int:
    if mod.startswith("p3dx_rt.testing"):
        return 3
    if mod.startswith(("p3dx_rt.services", "p3dx_rt.sdk")):
        return 2
    if mod.startswith("p3dx_rt.drivers"):
        return 1
    return 0


def test_the_graph_sees_lazy_imports() -> None:
    g = _graph()
    assert len(g) > 30
    # function-level imports count: the dispatcher names its backends lazily
    assert {"p3dx_rt.drivers.proxy", "p3dx_rt.drivers.fake"} <= g["p3dx_rt.drivers.transports"]
    assert "p3dx_rt.ports" in g["p3dx_rt.config"]


def test_no_import_cycles() -> None:
    g = _graph()
    for a, b in ALLOWED_BACK_EDGES:
        g.get(a, set()).discard(b)
    assert _cycles(g) == []


def test_cycle_detector_finds_a_planted_cycle() -> None:
    g = _graph()
    g["p3dx_rt.ports"] = g["p3dx_rt.ports"] | {"p3dx_rt.config"}
    assert ["p3dx_rt.config", "p3dx_rt.ports"] in _cycles(g)


def test_dependencies_point_inward() -> None:
    bad = sorted(
        (m, d) for m, deps in _graph().items() for d in deps if _layer(d) > _layer(m) and (m, d) not in ALLOWED_OUTWARD
    )
    assert bad == []


def test_the_facade_is_the_only_outward_edge_and_stays_lazy() -> None:
    """`import p3dx_rt` and the core import no Zenoh; `from p3dx_rt import connect` then works."""
    import subprocess
    import sys

    code = (
        "import sys, p3dx_rt, p3dx_rt.schemas, p3dx_rt.trajectories, p3dx_rt.safety\n"
        "assert 'zenoh' not in sys.modules and 'p3dx_rt.sdk' not in sys.modules, 'eager'\n"
        "from p3dx_rt import connect, connect_sync, Circle, Line, Figure8, Waypoints\n"
        "from p3dx_rt import RobotError, RobotRefused, RobotLost, MotionStopped\n"
        "assert issubclass(RobotRefused, RobotError) and issubclass(MotionStopped, RobotError)\n"
        "import p3dx_rt.sdk as sdk; assert connect is sdk.connect and Circle is sdk.Circle\n"
        "try:\n    p3dx_rt.no_such_name\nexcept AttributeError:\n    pass\nelse:\n    raise SystemExit('no error')\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    g = _graph()
    core_to_sdk = [m for m, deps in g.items() if _layer(m) == 0 and any(_layer(d) > 0 for d in deps)]
    assert core_to_sdk == ["p3dx_rt"]


def test_backends_do_not_import_the_dispatcher() -> None:
    g = _graph()
    for backend in ("p3dx_rt.drivers.proxy", "p3dx_rt.drivers.link", "p3dx_rt.drivers.errors"):
        assert "p3dx_rt.drivers.transports" not in g[backend], backend


def test_commands_import_no_commands() -> None:
    """A `cmd_<name>` module is one subcommand: what two commands share lives in the package it belongs
    to (cli/options, data/, remote/, ...), so editing one command never edits another."""
    g = _graph()
    cmd = "p3dx_rt.services.cli.cmd_"
    edges = sorted((a, b) for a, deps in g.items() if a.startswith(cmd) for b in deps if b.startswith(cmd) and b != a)
    assert edges == [], edges


def test_the_service_folders_are_subpackages() -> None:
    """services/ holds subpackages only (runtime, zenoh, remote, data, cli, ros2): a new module goes
    into the package of its concern, not back into one flat folder."""
    flat = sorted(p.name for p in (REPO / "services").glob("*.py") if p.name != "__init__.py")
    assert flat == [], f"move into a subpackage: {flat}"
