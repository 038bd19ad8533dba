"""Architecture (issue #11): no import cycles among all modules, apps included; the library reaches apps
only through the registry."""

import ast
from pathlib import Path

import safefilter

ROOT = Path(safefilter.__file__).parent
#: What a library module (outside safefilter.apps) may import from the apps: the registry (and its package).
REGISTRY = {"safefilter.apps", "safefilter.apps.registry"}


def _modules():
    mods = {}
    for p in ROOT.rglob("*.py"):
        parts = p.relative_to(ROOT.parent).with_suffix("").parts
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return mods


def _graph(mods):
    """module -> modules of the package it imports (module level and inside functions)."""
    graph = {m: set() for m in mods}
    for m, p in mods.items():
        pkg = m if p.name == "__init__.py" else m.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = pkg.split(".")[:len(pkg.split(".")) - node.level + 1] if node.level else []
                target = ".".join(base + ([node.module] if node.module else []))
                names = [target] + [f"{target}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            graph[m] |= {c for c in names if c in mods and c != m}
    return graph


def _cycles(graph):
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]


def test_no_import_cycles():
    graph = _graph(_modules())
    assert "safefilter.problem" in graph["safefilter.filters.blending"]  # the graph sees relative imports
    assert "safefilter.apps.pendulum.model" in graph["safefilter.apps.pendulum"]  # ... and the apps' modules
    assert _cycles(graph) == []


def test_library_reaches_apps_only_through_the_registry():
    graph = _graph(_modules())
    for m, targets in graph.items():
        if m.startswith("safefilter.apps"):
            continue
        bad = {t for t in targets if t.startswith("safefilter.apps")} - REGISTRY
        assert not bad, f"{m} imports {sorted(bad)}: look apps up in safefilter.apps.registry instead"
    assert graph["safefilter.apps"] == set()  # the apps package imports no app (discovery is lazy)
    assert not {t for t in graph["safefilter.apps.registry"] if t.startswith("safefilter.apps.")}
