"""The import graph of `gphys_jax`, read from the source (ast): no module imports itself through others
(no circles), and the package never imports `envs` or `experiments` (DESIGN.md's layering).

Every import statement counts, at module level or inside a function: a circle closed by an import
inside a function works only while nothing at import time reaches it."""

import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _modules(root: str, package: str) -> dict[str, str]:
    """{dotted module name: file path} of every .py file under root/package."""
    out = {}
    for d, _, files in os.walk(os.path.join(root, package)):
        for f in files:
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(d, f), root)[:-3].split(os.sep)
                name = ".".join(rel[:-1] if rel[-1] == "__init__" else rel)
                out[name] = os.path.join(d, f)
    return out


def import_graph(root: str, package: str) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """(edges between the package's modules, other top-level packages each module imports).

    `from X import name` is an edge to X.name where that is a module of the package, else to X."""
    mods = _modules(root, package)
    edges: dict[str, set[str]] = {m: set() for m in mods}
    outside: dict[str, set[str]] = {m: set() for m in mods}
    for m, path in mods.items():
        is_pkg = path.endswith("__init__.py")
        with open(path) as f:
            tree = ast.parse(f.read(), path)
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    parts = m.split(".") if is_pkg else m.split(".")[:-1]
                    parts = parts[:len(parts) - (node.level - 1)]
                    base = ".".join(parts + ([node.module] if node.module else []))
                else:
                    base = node.module
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            for t in targets:
                top = t.split(".")[0]
                if top != package:
                    outside[m].add(top)
                    continue
                while t not in mods and "." in t:       # `import pkg.mod.name` of a non-module name
                    t = t.rsplit(".", 1)[0]
                if t != m:
                    edges[m].add(t)
    return edges, outside


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One circle of the graph as [a, b, ..., a], or None."""
    state: dict[str, int] = {}            # 1: on the current path, 2: done
    path: list[str] = []

    def visit(n):
        state[n] = 1
        path.append(n)
        for k in sorted(edges.get(n, ())):
            if state.get(k) == 1:
                return path[path.index(k):] + [k]
            if k not in state:
                c = visit(k)
                if c:
                    return c
        path.pop()
        state[n] = 2
        return None

    for n in sorted(edges):
        if n not in state:
            c = visit(n)
            if c:
                return c
    return None


def test_find_cycle_finds_circles(tmp_path):
    """The check itself: a package whose modules import each other in a circle (one of the imports inside
    a function) is caught, and the same package without the circle passes."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from . import b\n")
    (pkg / "b.py").write_text("from .sub import c\n")
    (pkg / "sub" / "__init__.py").write_text("from . import c\n")
    (pkg / "sub" / "c.py").write_text("def f():\n    from ..a import x\n")
    edges, _ = import_graph(str(tmp_path), "pkg")
    assert edges["pkg.b"] == {"pkg.sub.c"} and edges["pkg.sub.c"] == {"pkg.a"}
    assert find_cycle(edges) == ["pkg.a", "pkg.b", "pkg.sub.c", "pkg.a"]
    (pkg / "sub" / "c.py").write_text("def f():\n    import numpy\n")
    assert find_cycle(import_graph(str(tmp_path), "pkg")[0]) is None


def test_gphys_jax_has_no_import_cycle():
    edges, _ = import_graph(ROOT, "gphys_jax")
    assert {"gphys_jax.model", "gphys_jax.unroll", "gphys_jax.nets"} <= set(edges)
    cycle = find_cycle(edges)
    assert cycle is None, "import circle: " + " -> ".join(cycle)


@pytest.mark.parametrize("package, forbidden", [("gphys_jax", {"envs", "experiments", "benchmarks", "studies"}),
                                                ("envs", {"gphys_jax", "experiments", "benchmarks", "studies"})])
def test_layering(package, forbidden):
    """gphys_jax knows arrays, envs knows MuJoCo: neither imports the other (nor anything above them)."""
    _, outside = import_graph(ROOT, package)
    bad = {m: sorted(o & forbidden) for m, o in outside.items() if o & forbidden}
    assert not bad, bad
