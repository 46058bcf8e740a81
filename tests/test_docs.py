"""The README's commands and the docs' snippets run as written, on the tiny city.

Every fenced ```bash and ```python block of README.md and docs/*.md runs, in order, in one
scratch folder per file (so a block may use what an earlier block of its file made). A block
right under ``<!-- no-test -->`` is skipped (the install, the long runs, placeholders); one
under ``<!-- needs-weights -->`` runs only where ../shared/weights is present, through
``$OGUL_WEIGHTS_DIR``. Bash blocks run in a child shell whose ``ogul`` is this checkout's;
Python blocks run in this process (one namespace per file). Also checked: the README's size
limits, the links between the docs, and that the docs the README promises exist.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import SHARED

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted((ROOT / "docs").glob("*.md"))
REQUIRED_DOCS = (
    "design.md",
    "stores.md",
    "scaling.md",
    "benchmarks.md",
    "history.md",
    "detector.md",
    "adding-a-matcher.md",
)
FENCE = re.compile(
    r"(?:^<!-- (?P<tag>[a-z-]+) -->\n)?^```(?P<lang>\w*)\n(?P<body>.*?)^```$", re.M | re.S
)


def code_blocks(path: Path) -> list[tuple[str, str, str | None, int]]:
    """(language, code, tag or None, line number) of every fenced block of a markdown file."""
    text = path.read_text()
    return [
        (m["lang"], m["body"], m["tag"], text[: m.start("body")].count("\n") + 1)
        for m in FENCE.finditer(text)
    ]


def run_blocks(path: Path, work: Path, monkeypatch) -> list[str]:
    """Run a file's bash and python blocks in work, in order; each bash block's stdout."""
    weights = SHARED / "weights"
    have_weights = (weights / "aliked").is_dir()
    shim = work / ".bin"
    shim.mkdir(parents=True, exist_ok=True)
    (shim / "ogul").write_text(f'#!/bin/sh\nexec "{sys.executable}" -m ogul_hloc.cli "$@"\n')
    (shim / "ogul").chmod(0o755)
    env = {
        **os.environ,
        "PATH": f"{shim}{os.pathsep}{os.environ.get('PATH', '')}",
        "PYTHONPATH": str(ROOT),
        "OMP_NUM_THREADS": "1",
    }
    if have_weights:
        env["OGUL_WEIGHTS_DIR"] = str(weights)
        monkeypatch.setenv("OGUL_WEIGHTS_DIR", str(weights))
    monkeypatch.chdir(work)
    namespace: dict = {"__name__": f"docs_{path.stem}"}
    outputs = []
    for lang, code, tag, line in code_blocks(path):
        where = f"{path.relative_to(ROOT)}:{line}"
        if lang not in ("bash", "python") or tag == "no-test":
            continue
        if tag == "needs-weights" and not have_weights:
            continue  # the rest of the file does not build on such a block
        if lang == "bash":
            proc = subprocess.run(
                ["bash", "-euo", "pipefail", "-c", code],
                env=env,
                cwd=work,
                capture_output=True,
                text=True,
                timeout=300,
            )
            assert proc.returncode == 0, (
                f"{where} failed:\n{proc.stdout[-2000:]}{proc.stderr[-3000:]}"
            )
            outputs.append(proc.stdout)
        else:
            exec(compile(code, where, "exec"), namespace)  # noqa: S102
    return outputs


@pytest.mark.slow
def test_readme_commands_and_snippets_run(tmp_path, monkeypatch):
    """The README's quick start on the tiny city: the demo, the CLI stages, the Python ones.

    About 55 s of CPU on the 2-core machine: the object stage runs twice (the demo's
    weight-free boxes, then ``ogul run --conf sift-ogul``'s ALIKED ones); every later stage
    resumes from those stores.
    """
    outputs = run_blocks(ROOT / "README.md", tmp_path, monkeypatch)
    demo = outputs[0]
    assert "sift+ogul" in demo and "night" in demo  # the recall table
    assert "--city tiny is a smoke test" in demo.splitlines()[-1]  # and what it is worth
    assert (tmp_path / "outputs" / "tiny" / "results.json").is_file()


@pytest.mark.parametrize("doc", [d.name for d in DOCS])
def test_doc_snippets_run(doc, tmp_path, monkeypatch):
    run_blocks(ROOT / "docs" / doc, tmp_path, monkeypatch)


def test_readme_is_a_short_guide():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    decimals = re.findall(r"\d+\.\d+", text)
    assert len(decimals) <= 40, decimals
    assert "docs/images/" in text and all(
        (ROOT / "docs" / name).is_file() for name in REQUIRED_DOCS
    )


def test_links_between_docs_resolve():
    """Every relative link of the README and the docs names a file of the checkout."""
    for path in [ROOT / "README.md", *DOCS]:
        for target in re.findall(r"\]\(([^)\s]+)\)", path.read_text()):
            if re.match(r"[a-z]+://", target) or target.startswith("#"):
                continue
            assert (path.parent / target.split("#")[0]).exists(), f"{path.name}: {target}"
