"""Shared fixtures: the ../shared data folder and small generated inputs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


def run_ogul(
    *args: object, cwd: Path | None = None, env: dict | None = None, timeout: float = 600
) -> subprocess.CompletedProcess:
    """``python -m ogul_hloc.cli ARGS`` in a fresh process on this checkout (one torch thread,
    no display); the completed process, its output captured."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg",
           **(env or {})}  # fmt: skip
    argv = [sys.executable, "-m", "ogul_hloc.cli", *map(str, args)]
    return subprocess.run(argv, env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)


def shared_path(*parts: str) -> Path:
    """A path under ../shared, skipping the test with a clear reason when absent."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"needs ../shared data ({path} is absent)")
    return path


@pytest.fixture
def shared():
    """Callable giving paths under ../shared (skips when absent)."""
    return shared_path
