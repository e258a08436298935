"""The package structure: the import graph of sim/, liquidctl/ and gui/ has no cycles and keeps the layers
sim ← liquidctl ← gui (each imports only from itself and the layers below).

Imports are read with ``ast`` (no module is executed), including imports inside functions: a lazy import
is still a dependency, and one taken to dodge a cycle hides the cycle rather than removing it.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sim", "liquidctl", "gui")
LAYER = {"sim": 0, "liquidctl": 1, "gui": 2}
# The one sanctioned upward edge: ``liquidctl gui`` is the console script's way into the editor, imported
# only inside that sub-command (nothing in gui/ imports the CLI back).
ENTRY_POINTS = {("liquidctl.cli", "gui.app")}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, modules: set[str]) -> set[str]:
    """The project modules ``path`` imports (resolving relative imports; ``from pkg import mod`` names the
    module when ``mod`` is one)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module or ""
            targets = [f"{stem}.{a.name}" if f"{stem}.{a.name}" in modules else stem for a in node.names]
        else:
            continue
        for t in targets:
            # the longest project module the name lies in (``sim.scene.Scene`` → ``sim.scene``)
            while t and t not in modules:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def import_graph() -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))]
    modules = {module_name(p) for p in files}
    return {module_name(p): imports_of(p, modules) for p in files}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a list of modules (first == last), or None (iterative depth-first search)."""
    state: dict[str, int] = {}                  # 1: on the current path, 2: finished
    for root in sorted(graph):
        if root in state:
            continue
        path, stack = [root], [iter(sorted(graph[root]))]
        state[root] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            elif nxt not in state:
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph.get(nxt, ()))))
    return None


def test_cycle_finder_finds_and_clears():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"a"}}) == ["a", "a"]


def test_imports_are_resolved(tmp_path):
    graph = import_graph()
    # relative, absolute, function-level and ``from package import module`` imports are all seen
    assert "liquidctl.simulate" in graph["liquidctl.render_sequence"]
    assert "liquidctl.lift" in graph["liquidctl.edit"]            # imported inside controls_for
    assert "liquidctl.controls" in graph["liquidctl.edit"]        # from . import controls as ctl
    assert "sim.scene" in graph["liquidctl.cli"]
    assert "liquidctl.lift" in graph["gui.actions"]               # from liquidctl import lift


def test_import_graph_has_no_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


@pytest.mark.parametrize("pkg", PACKAGES)
def test_layers_import_downward_only(pkg):
    graph = import_graph()
    up = sorted((m, t) for m, targets in graph.items() if m.split(".")[0] == pkg for t in targets
                if LAYER[t.split(".")[0]] > LAYER[pkg] and (m, t) not in ENTRY_POINTS)
    assert not up, f"{pkg} imports from a layer above it: {up}"


def test_the_command_line_starts_without_torch():
    """``liquidctl -h``, ``scenes`` and a bad flag answer without loading torch (about 1.5 s of a
    2-core machine's start-up): the CLI module imports only torch-free modules at its top."""
    import subprocess
    import sys

    code = ("import sys\nfrom liquidctl.cli import main\nrc = main(['scenes'])\n"
            "assert rc == 0 and 'torch' not in sys.modules, sorted(m for m in sys.modules if 'torch' in m)[:3]\n")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-1500:]
    assert "washer" in run.stdout and "dam3d" in run.stdout
