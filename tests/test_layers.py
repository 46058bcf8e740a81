"""The package's layers only point down, and nothing in the core imports the benchmarks.

Every import of every module (top-level and function-level) is read with ``ast`` and mapped
to the layer of the imported module; docs/design.md states the same rules in words.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "ogul_hloc"

# top-level modules that are not stages; every other top-level module is a stage module
TOP = {"pipeline", "demo", "cli"}
ALGORITHMS = {"geometry", "detection", "ogul"}
# what each layer may import (besides itself and the package's logger in __init__)
ALLOWED = {
    "utils": {"utils"},
    "geometry": {"utils"},
    "detection": {"utils", "geometry"},
    "ogul": {"utils", "geometry"},
    "extractors": {"utils", *ALGORITHMS},
    "matchers": {"utils", *ALGORITHMS},
    "stages": {"utils", *ALGORITHMS, "extractors", "matchers", "stages"},
    "synth": {"utils", *ALGORITHMS},
    "pipeline": {"utils", *ALGORITHMS, "extractors", "matchers", "stages", "synth"},
    "demo": {"utils", *ALGORITHMS, "extractors", "matchers", "stages", "synth", "pipeline"},
    "benchmarks": {
        "utils",
        *ALGORITHMS,
        "extractors",
        "matchers",
        "stages",
        "synth",
        "pipeline",
        "demo",
    },
}


def layer(module: str) -> str | None:
    """Layer of a dotted module name under ogul_hloc (None for the package root)."""
    parts = module.split(".")
    if parts[0] != "ogul_hloc" or len(parts) == 1:
        return None
    top = parts[1]
    if (PACKAGE / top).is_dir() or top in TOP:
        return top
    return "stages"


def _module_or_parent(parent: str, name: str) -> str:
    """parent.name if that is a module or package of ogul_hloc, else parent (an attribute)."""
    path = PACKAGE.parent.joinpath(*parent.split("."), name)
    return f"{parent}.{name}" if path.with_suffix(".py").exists() or path.is_dir() else parent


def imports(source: str, package: list[str]) -> list[tuple[str, int]]:
    """Absolute ogul_hloc modules imported (at any depth) by the source of a module in package
    (e.g. ["ogul_hloc", "geometry"]), with their line numbers."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            if not node.module:  # from . import a, b: each name may be a module
                out += [(_module_or_parent(mod, a.name), node.lineno) for a in node.names]
            else:
                out.append((mod, node.lineno))
        elif isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
    return [(m, n) for m, n in out if m.startswith("ogul_hloc")]


def violations(module: str, source: str) -> list[str]:
    """Imports of a module (dotted name) that its layer may not make."""
    own = layer(module)
    if own in (None, "cli"):
        return []
    package = module.split(".")[:-1]
    bad = []
    for target, lineno in imports(source, package):
        other = layer(target)
        if other not in (None, own) and other not in ALLOWED[own]:
            bad.append(f"{module}:{lineno} ({own}) imports {target} ({other})")
    return bad


def package_modules() -> list[tuple[str, str]]:
    """(dotted name, source) of every module of the package; a package's ``__init__`` is
    ``PACKAGE.__init__``, so that the name's parent is the package it imports relative to."""
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        out.append((".".join(rel.parts), path.read_text()))
    return out


def test_layers_only_point_down():
    modules = package_modules()
    assert len(modules) > 40
    bad = []
    for name, source in modules:
        bad += violations(name, source)
    assert not bad, "\n".join(bad)


def test_upward_imports_are_caught():
    """The reader resolves relative and function-level imports to modules and layers."""
    src = (
        "import numpy\n\ndef f():\n    from ..benchmarks import wxbs\n    from .. import pipeline\n"
    )
    bad = violations("ogul_hloc.geometry.lines", src)
    assert len(bad) == 2 and "ogul_hloc.benchmarks" in bad[0] and "pipeline" in bad[1]
    assert violations("ogul_hloc.geometry.lines", "from .quads import polygon_area\n") == []
    assert violations("ogul_hloc.demo", "from .synth import City\nfrom . import pipeline\n") == []
    assert violations("ogul_hloc.utils.io", "from ..ogul import guided\n")


def test_ray_is_imported_by_the_engine_only():
    """Ray lives in ``ogul_hloc/parallel.py``; the algorithm layers and the stages never
    import it (the stages hand their workers to the engine), so nothing needs Ray but
    ``--workers``."""
    users = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module or ""]
            if any(n == "ray" or n.startswith("ray.") for n in names):
                users.append(path.relative_to(PACKAGE).as_posix())
    assert set(users) == {"parallel.py"}, users


def import_graph() -> dict[str, set[str]]:
    """Module -> the ogul_hloc modules it imports (at any depth); a package is its __init__."""
    graph = {}
    for name, source in package_modules():
        parts = name.split(".")
        module = ".".join(parts[:-1]) if parts[-1] == "__init__" else name
        graph[module] = {m for m, _ in imports(source, parts[:-1])} - {module}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in graph:
                    continue
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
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
    return out


def test_no_import_cycles_between_modules():
    """No two modules import each other, directly or around a loop (function-level imports
    included), the package root aside (every module may use its logger)."""
    graph = import_graph()
    graph = {k: v - {"ogul_hloc"} for k, v in graph.items() if k != "ogul_hloc"}
    assert len(graph) > 40
    assert cycles(graph) == []


def test_cycle_finder_finds_a_loop():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def _is_private(name: str) -> bool:
    """A ``_name`` (dunder names such as ``__version__`` are public)."""
    return name.startswith("_") and not name.startswith("__")


def private_uses(module: str, source: str) -> list[str]:
    """Private names a module (dotted name) takes from another ogul_hloc module: ``from x
    import _name`` and ``x._name`` where ``x`` is an imported ogul_hloc module."""
    package = module.split(".")[:-1]
    modules: set[str] = set()  # local names bound to ogul_hloc modules
    bad = []
    tree = ast.parse(source)
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            if not mod.startswith("ogul_hloc"):
                continue
            for a in node.names:
                if _is_private(a.name):
                    bad.append(f"{module}:{node.lineno} imports {a.name} from {mod}")
                elif _module_or_parent(mod, a.name) != mod:
                    modules.add(a.asname or a.name)
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("ogul_hloc"):
                    modules.add(a.asname or a.name.split(".")[0])
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _is_private(node.attr):
            root = node.value
            while isinstance(root, ast.Attribute):
                root = root.value
            if isinstance(root, ast.Name) and root.id in modules:
                bad.append(f"{module}:{node.lineno} uses {ast.unparse(node)}")
    return bad


def test_no_private_name_crosses_modules():
    """No module of the package imports or reads another module's ``_private`` name."""
    bad = []
    for name, source in package_modules():
        bad += private_uses(name, source)
    assert not bad, "\n".join(bad)


def test_private_uses_are_caught():
    """The scanner finds private imports and attribute reads, relative and absolute."""
    src = (
        "from .verify import project, _translation\n"
        "from .. import pipeline\n"
        "import ogul_hloc.ogul.guided as g\n"
        "import os\n\n"
        "def f():\n    os._exit(0)\n    return pipeline._run, g._x, pipeline.run\n"
    )
    bad = private_uses("ogul_hloc.ogul.refine", src)
    assert len(bad) == 3, bad
    assert "_translation" in bad[0] and "pipeline._run" in bad[1] and "g._x" in bad[2]
    assert private_uses("ogul_hloc.ogul.refine", "from .verify import __all__, project\n") == []
