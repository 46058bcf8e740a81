"""The evaluation notebooks run top to bottom on a small configuration (so they never rot)."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

from .conftest import SHARED

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def run_notebook(path: Path, tmp_path: Path, env: dict[str, str]) -> nbformat.NotebookNode:
    """Execute a notebook in its folder with extra environment variables."""
    nb = nbformat.read(path, as_version=4)
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        NotebookClient(
            nb,
            timeout=600,
            kernel_name="python3",
            resources={"metadata": {"path": str(path.parent)}},
        ).execute()
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return nb


def test_city_notebook_runs(tmp_path):
    env = {"OGUL_NB_SMALL": "1", "OGUL_NB_OUT": str(tmp_path / "city")}
    nb = run_notebook(NOTEBOOKS / "city_localization.ipynb", tmp_path, env)
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "sift+nn-mutual" in text and "sift+ogul" in text
    assert (tmp_path / "city" / "recall.png").exists()


def test_wxbs_notebook_runs(tmp_path):
    if not (SHARED / "data" / "wxbs").exists():
        pytest.skip(f"needs ../shared data ({SHARED / 'data' / 'wxbs'} is absent)")
    env = {
        "OGUL_NB_SMALL": "1",
        "OGUL_NB_OUT": str(tmp_path / "wxbs"),
        "OGUL_WXBS_ROOT": str(SHARED / "data" / "wxbs"),
        "OGUL_WEIGHTS_DIR": str(SHARED / "weights"),
    }
    run_notebook(NOTEBOOKS / "wxbs_comparison.ipynb", tmp_path, env)
    assert (tmp_path / "wxbs" / "recall_curves.png").exists()
    assert (tmp_path / "wxbs" / "wxbs.json").exists()
    assert (tmp_path / "wxbs" / "matches.png").exists()


def test_own_photos_notebook_runs(tmp_path):
    photos = SHARED / "data" / "sacre_coeur" / "mapping"
    if not photos.exists():
        pytest.skip(f"needs ../shared data ({photos} is absent)")
    env = {
        "OGUL_NB_SMALL": "1",
        "OGUL_NB_OUT": str(tmp_path / "own"),
        "OGUL_PHOTOS": str(photos),
        "OGUL_WEIGHTS_DIR": str(SHARED / "weights"),
    }
    nb = run_notebook(NOTEBOOKS / "own_photos.ipynb", tmp_path, env)
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "9 / 9 registered" in text or "8 / 9 registered" in text, text[-2000:]
    assert text.count("success True") == 2  # NN and OGuL localize the held-out photo
    figures = [
        o for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {})
    ]
    assert len(figures) >= 3  # inline: model, matches, model with the query
    assert (tmp_path / "own" / "model_with_query.png").exists()
