"""The import graph: no circle between modules, and no import from a lower layer to a higher one.

Layers, bottom to top (README "Layout"): the knowledge base (`kbs`), the records layer
(`kbs.records`: journal, quads, recorder, stores, SPARQL), then `rl` and `explain` (explain never
imports the training loop). Imports inside functions count too: a lazy import is still a
dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("kbs", "rl", "explain")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules `name` imports (resolved to the longest known module name)."""
    is_pkg = path.name == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                stem = base[: len(base) - node.level + 1]
                mod = ".".join(stem + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" for a in node.names] + [mod]
        for t in targets:
            parts = t.split(".")
            for k in range(len(parts), 0, -1):
                cand = ".".join(parts[:k])
                if cand in known:
                    if cand != name:
                        found.add(cand)
                    break
    return found


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {m: imports_of(m, p, known) for m, p in mods.items()}


def layer(module: str) -> int:
    if module == "kbs.records" or module.startswith("kbs.records."):
        return 1
    if module.split(".")[0] == "kbs":
        return 0
    return 2


def _cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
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
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def _is_package_init(module: str) -> bool:
    return (ROOT / Path(*module.split(".")) / "__init__.py").exists()


def test_no_import_cycles():
    g = graph()
    # a package's __init__ re-exporting its modules is not a circle through the package
    g = {m: {d for d in deps if not (_is_package_init(d) and m.startswith(d + "."))} for m, deps in g.items()}
    assert _cycles(g) == []


def test_no_import_from_a_lower_layer_to_a_higher_one():
    bad = sorted(
        f"{m} (layer {layer(m)}) imports {d} (layer {layer(d)})"
        for m, deps in graph().items()
        for d in deps
        if layer(d) > layer(m)
    )
    assert bad == []


def test_explain_never_imports_the_training_loop():
    bad = sorted(
        f"{m} imports {d}" for m, deps in graph().items() if m.startswith("explain") for d in deps if d.startswith("rl")
    )
    assert bad == []


def test_the_graph_sees_lazy_imports():
    # kbs.cli imports its commands module at the top and the kb module inside a function
    g = graph()
    assert "kbs.commands" in g["kbs.cli"] and "kbs.kb" in g["kbs.cli"]
