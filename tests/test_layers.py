"""The layer rule of the README's layout section, checked on the import graph of ``rigdata/``.

Every import counts, at module level or inside a function (a function-level import is a
dependency all the same). The rule: a module imports only modules of its own layer or below,
and the graph has no circles. ``__main__`` modules are entry scripts, outside the rule.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "rigdata"

#: lowest first; a module belongs to the first layer with a prefix that matches it
LAYERS: list[tuple[str, ...]] = [
    ("rigdata", "rigdata.errors", "rigdata.checks"),  # the package root holds only its version
    ("rigdata.geometry",),
    ("rigdata.io",),
    ("rigdata.viz",),
    ("rigdata.mvs", "rigdata.sfm", "rigdata.sim", "rigdata.train"),  # the algorithms
    ("rigdata.stages",),
    ("rigdata.audit", "rigdata.report", "rigdata.export", "rigdata.ingest"),
    ("rigdata.config",),
    ("rigdata.options", "rigdata.runner", "rigdata.bench"),  # entry points below the CLI
    ("rigdata.cli",),
]


def _modules() -> dict[str, Path]:
    out = {}
    for p in ROOT.rglob("*.py"):
        parts = p.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def _imports(path: Path, mods: dict[str, Path]) -> set[str]:
    """The rigdata modules ``path`` imports (``from a.b import c`` counts ``a.b.c`` when it is
    a module, else ``a.b``)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("rigdata"):
            for a in node.names:
                full = f"{node.module}.{a.name}"
                out.add(full if full in mods else node.module)
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("rigdata")}
    return out


def _layer(module: str) -> int:
    best, where = -1, None
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, where = len(p), i
    if where is None:
        raise AssertionError(f"{module} is in no layer: add it to LAYERS and the README")
    return where


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    mods = _modules()
    return {
        m: {t for t in _imports(p, mods) if t != m}
        for m, p in mods.items()
        if not m.endswith("__main__")
    }


def test_no_import_runs_up_the_layers(graph):
    bad = [
        f"{m} (layer {_layer(m)}) imports {t} (layer {_layer(t)})"
        for m, targets in sorted(graph.items())
        for t in sorted(targets)
        if _layer(t) > _layer(m)
    ]
    assert not bad, "\n".join(bad)


def test_the_import_graph_has_no_circles(graph):
    """Tarjan's strongly connected components: every component must be one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    circles: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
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
                circles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not circles, f"import circles: {circles}"


def test_every_module_is_in_a_layer(graph):
    for m in graph:
        _layer(m)


def test_every_package_says_what_it_holds_and_may_import():
    """Each package's ``__init__`` docstring states its contents and its layer."""
    for init in sorted(ROOT.rglob("__init__.py")):
        if init.parent == ROOT:
            continue
        doc = ast.get_docstring(ast.parse(init.read_text())) or ""
        assert "Layer" in doc or "layer" in doc, f"{init}: the docstring names no layer"
