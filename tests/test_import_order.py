"""Native import order: every entry point that can load pycolmap loads the system zlib and
Pillow's image core first (pycolmap 4.2.1 exports its own zlib symbols; in the other order the
first compression can abort the process), checked in fresh interpreters, as the command line
runs; and the picture-writing subcommands exit 0 with whole pictures."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import run_ogul, shared_path

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}

# after the import, everything that compresses: a matplotlib PNG (through Pillow), Pillow
# itself, Python's zlib and gzip, numpy's savez_compressed, OpenCV's PNG writer, h5py's gzip
# filter and torch.save; then each file is read back whole
CHECK = """
import sys
import {module}
import pycolmap
loaded = list(sys.modules)
assert loaded.index("PIL._imaging") < loaded.index("pycolmap"), "pycolmap loaded before Pillow"
assert loaded.index("zlib") < loaded.index("pycolmap"), "pycolmap loaded before zlib"
import gzip, zlib
import cv2, h5py, numpy as np, torch
import matplotlib.pyplot as plt
from PIL import Image
out = sys.argv[1]
fig = plt.figure(figsize=(2, 2)); plt.plot([0, 1], [1, 0]); fig.savefig(out + "/fig.png")
Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(out + "/pil.png")
assert zlib.decompress(zlib.compress(b"x" * 100000)) == b"x" * 100000
gzip.open(out + "/t.gz", "wb").write(b"y" * 100000)
np.savez_compressed(out + "/a.npz", a=np.arange(10000))
assert cv2.imwrite(out + "/cv.png", np.full((64, 64, 3), 200, np.uint8))
with h5py.File(out + "/g.h5", "w") as f:
    f.create_dataset("a", data=np.arange(10000), compression="gzip")
torch.save({{"a": torch.arange(10000)}}, out + "/t.pt")
for name in ("fig.png", "pil.png", "cv.png"):
    with Image.open(out + "/" + name) as im:
        im.load()
assert gzip.open(out + "/t.gz").read() == b"y" * 100000
assert np.load(out + "/a.npz")["a"].sum() == np.arange(10000).sum()
with h5py.File(out + "/g.h5") as f:
    assert f["a"][()].sum() == np.arange(10000).sum()
assert int(torch.load(out + "/t.pt")["a"].sum()) == int(torch.arange(10000).sum())
print("ok")
"""


@pytest.mark.parametrize(
    "module",
    ["ogul_hloc.triangulation", "ogul_hloc.localize_sfm", "ogul_hloc.pipeline", "ogul_hloc.synth"],
)
def test_pycolmap_paths_load_zlib_and_pillow_first(module, tmp_path):
    code = CHECK.format(module=module)
    p = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)], env=ENV, capture_output=True, text=True
    )
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip().endswith("ok")


def _whole_png(path: Path) -> None:
    from PIL import Image

    with Image.open(path) as im:
        im.load()  # a truncated picture raises here
        assert im.size[0] > 100 and im.size[1] > 100


def _ogul(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return run_ogul(*args, cwd=cwd, timeout=900)


def test_generate_city_writes_whole_pictures(tmp_path):
    p = _ogul("generate-city", "--out", str(tmp_path / "city"), "--size", "tiny", cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    pictures = sorted((tmp_path / "city" / "images").rglob("*.png"))
    assert len(pictures) >= 10
    for path in pictures:
        _whole_png(path)


@pytest.mark.shared
def test_run_on_photos_exits_zero_with_its_three_outputs(tmp_path):
    import numpy as np
    from PIL import Image

    photos = sorted(shared_path("data", "sacre_coeur", "mapping").glob("*.jpg"))
    weights = shared_path("weights")
    db, q = tmp_path / "db", tmp_path / "q"
    db.mkdir()
    q.mkdir()
    for path in photos:
        os.symlink(path, db / path.name)
    with Image.open(photos[3]) as im:  # the query: a day photo made night-like
        rgb = np.asarray(im.convert("RGB"), np.float32) / 255
    night = 255 * 0.45 * rgb**2.2 * np.array([0.8, 0.85, 1.0], np.float32)
    Image.fromarray(night.astype(np.uint8)).save(q / "night.jpg", quality=90)
    out = tmp_path / "run"
    p = _ogul(
        "run", "--images", str(db), "--queries", str(q), "--outputs", str(out),
        "--conf", "sift-ogul", "--weights-dir", str(weights), cwd=tmp_path,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    fields = (out / "poses.txt").read_text().split()
    assert fields[0] == "night.jpg" and len(fields) == 8  # name, qvec, tvec
    assert (out / "localization.json").stat().st_size > 0
    _whole_png(out / "model_with_queries.png")


@pytest.mark.shared
def test_geometry_benchmark_writes_whole_figures(tmp_path):
    data = shared_path("data")
    out = tmp_path / "geometry"
    p = _ogul(
        "benchmark", "geometry", "--quick", "--data", str(data), "--out", str(out), cwd=tmp_path
    )
    assert p.returncode == 0, p.stderr[-2000:]
    figures = sorted((out / "figures").glob("*.png"))
    assert len(figures) == 2
    for path in figures:
        _whole_png(path)
