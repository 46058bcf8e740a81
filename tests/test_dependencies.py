"""Declared dependencies: every third-party module the package imports is installed and comes
from a distribution that pyproject.toml names (a fresh `pip install -e .` must give each one)."""

from __future__ import annotations

import ast
import importlib.metadata as md
import importlib.util
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
tomllib = pytest.importorskip("tomllib", reason="tomllib needs Python 3.11")


def _norm(name: str) -> str:
    """A distribution name in PEP 503 normal form."""
    return re.sub(r"[-_.]+", "-", name).lower()


def _declared() -> set[str]:
    """Distribution names in pyproject's dependencies and optional extras."""
    proj = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(proj["dependencies"])
    for extra in proj.get("optional-dependencies", {}).values():
        reqs += extra
    return {_norm(re.match(r"[A-Za-z0-9_.\-]+", r).group(0)) for r in reqs}


def _imported_modules() -> dict[str, str]:
    """Top-level names of absolute imports in ogul_hloc, each with one file importing it."""
    found: dict[str, str] = {}
    for path in sorted((ROOT / "ogul_hloc").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for n in names:
                found.setdefault(n.split(".")[0], str(path.relative_to(ROOT)))
    return found


def test_every_imported_package_is_declared():
    """No module of the package needs a distribution that pyproject.toml leaves out."""
    declared = _declared()
    owners = md.packages_distributions()
    problems = []
    for mod, where in _imported_modules().items():
        if mod in sys.stdlib_module_names or mod == "ogul_hloc":
            continue
        if importlib.util.find_spec(mod) is None:
            problems.append(f"{mod} (imported in {where}) is not installed")
            continue
        dists = {_norm(d) for d in owners.get(mod, [])}
        if not dists & declared:
            problems.append(f"{mod} (imported in {where}) comes from {sorted(dists)}, not declared")
    assert not problems, "; ".join(problems)


def test_the_scan_finds_the_imports():
    """The scan sees imports at any depth (a scan that finds none would pass the check above)."""
    mods = _imported_modules()
    assert {"threadpoolctl", "PIL", "cv2", "torch", "numba", "h5py"} <= set(mods)
    assert mods["threadpoolctl"] == "ogul_hloc/utils/threads.py"
