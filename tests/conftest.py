"""Shared fixtures: the ../shared data folder and small generated inputs."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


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
