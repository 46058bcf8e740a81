"""Every pipeline subcommand as a real process, chained the way an hloc user chains them on the
tiny generated city: extract, detect, pairs, match (NN and OGuL), triangulate against the
city's reference poses, localize, evaluate; and reconstruct (the ten shared photos) and demo on
their own."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import h5py
import pytest

from .conftest import run_ogul, shared_path


def _ogul(*args: object, cwd: Path) -> subprocess.CompletedProcess:
    p = run_ogul(*args, cwd=cwd)
    assert p.returncode == 0, f"ogul {args[0]}: exit {p.returncode}\n{p.stderr[-3000:]}"
    return p


def _names(path: Path) -> set[str]:
    out: set[str] = set()
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, o: out.add(n) if isinstance(o, h5py.Group) and o.attrs else None)
        f.visititems(
            lambda n, o: (
                out.add(n.rsplit("/", 1)[0])
                if isinstance(o, h5py.Dataset) and n.endswith(("keypoints", "boxes"))
                else None
            )
        )
    return out


@pytest.fixture(scope="module")
def city(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("cli")
    _ogul("generate-city", "--out", work / "city", "--size", "tiny", cwd=work)
    return work


def test_hloc_stages_chain_as_processes(city):
    w, c = city, city / "city"
    images = c / "images"
    db = sorted(p.relative_to(images).as_posix() for p in (images / "db").glob("*.png"))
    queries = [
        line.split()[0] for line in (c / "queries_with_intrinsics.txt").read_text().splitlines()
    ]
    (w / "db.txt").write_text("\n".join(db) + "\n")
    (w / "q.txt").write_text("\n".join(queries) + "\n")
    _ogul("extract", "--images", images, "--out", w / "f.h5", "--conf", "sift", cwd=w)
    _ogul("detect", "--images", images, "--out", w / "o.h5", "--conf", "mser-raw", cwd=w)
    with h5py.File(w / "f.h5", "r") as f:
        assert all(len(f[n]["keypoints"]) > 50 for n in db + queries)
    with h5py.File(w / "o.h5", "r") as f:
        assert all(n in f for n in db + queries)
    _ogul("pairs-poses", "--model", c / "sfm_reference", "--output", w / "pdb.txt",
          "--num-matched", 3, cwd=w)  # fmt: skip
    pairs_db = (w / "pdb.txt").read_text().split("\n")
    assert len([p for p in pairs_db if p]) >= len(db)
    _ogul("match", "--pairs", w / "pdb.txt", "--features", w / "f.h5", "--out", w / "mdb.h5",
          "--conf", "ogul", "--objects", w / "o.h5", "--images", images, cwd=w)  # fmt: skip
    _ogul("triangulate", "--sfm-dir", w / "sfm", "--reference", c / "sfm_reference",
          "--images", images, "--pairs", w / "pdb.txt", "--features", w / "f.h5",
          "--matches", w / "mdb.h5", cwd=w)  # fmt: skip
    import pycolmap

    model = pycolmap.Reconstruction(str(w / "sfm"))
    assert model.num_reg_images() == len(db) and model.num_points3D() > 10  # tiny 320x240 city
    assert model.compute_mean_reprojection_error() < 2.0
    _ogul("pairs-exhaustive", "--output", w / "pq.txt", "--image-list", w / "q.txt",
          "--ref-list", w / "db.txt", cwd=w)  # fmt: skip
    assert len((w / "pq.txt").read_text().split("\n")) - 1 == len(db) * len(queries)
    _ogul("match", "--pairs", w / "pq.txt", "--features", w / "f.h5", "--out", w / "mq.h5",
          "--conf", "NN-mutual", cwd=w)  # fmt: skip
    _ogul("localize", "--reference-sfm", w / "sfm", "--queries", c / "queries_with_intrinsics.txt",
          "--retrieval", w / "pq.txt", "--features", w / "f.h5", "--matches", w / "mq.h5",
          "--results", w / "poses.txt", cwd=w)  # fmt: skip
    poses = (w / "poses.txt").read_text().splitlines()
    assert sorted(line.split()[0] for line in poses) == sorted(queries)
    assert all(len(line.split()) == 8 for line in poses)
    _ogul("evaluate", "--results", w / "poses.txt", "--gt", c / "gt_poses.txt",
          "--out", w / "eval.json", cwd=w)  # fmt: skip
    assert (w / "eval.json").stat().st_size > 0
    json.loads((w / "eval.json").read_text())


def test_run_with_a_conf_file_over_a_package_preset(city):
    """``ogul run --conf FILE.yaml``: the file's ``base:`` preset with its overrides."""
    conf = city / "mine.yaml"
    conf.write_text("base: sift+nn-mutual\nname: mine\npairs: {db_num_matched: 3}\n")
    out = city / "run-mine"
    _ogul("run", "--conf", conf, "--dataset", city / "city", "--outputs", out, cwd=city)
    (summary,) = out.glob("summary_*.json")
    res = json.loads(summary.read_text())
    assert res["name"] == "mine" and res["num_points3D"] > 0
    # the preset's stores and the override's pairs
    assert (out / "feats-sift.h5").is_file() and (out / "pairs-db-poses3.txt").is_file()


@pytest.mark.shared
def test_reconstruct_from_unposed_photos_as_a_process(tmp_path):
    photos = sorted(shared_path("data", "sacre_coeur", "mapping").glob("*.jpg"))
    (tmp_path / "photos").mkdir()
    for path in photos:
        os.symlink(path, tmp_path / "photos" / path.name)
    _ogul("reconstruct", "--images", tmp_path / "photos", "--outputs", tmp_path / "rec",
          "--features", "sift", "--matcher", "NN-mutual", "--pairs", "exhaustive",
          cwd=tmp_path)  # fmt: skip
    import pycolmap

    models = sorted((tmp_path / "rec").rglob("images.bin"))
    assert models, "no model written"
    best = max(
        (pycolmap.Reconstruction(str(m.parent)) for m in models), key=lambda r: r.num_reg_images()
    )
    assert best.num_reg_images() >= 9 and best.num_points3D() > 500
    assert best.compute_mean_reprojection_error() < 2.0


def test_demo_as_a_process(tmp_path):
    """The demo with --ransac-states 2: state 0's keys as before, each state's beside them."""
    p = _ogul("demo", "--out", tmp_path, "--city", "tiny", "--methods", "sift+nn-mutual",
              "--ransac-states", 2, cwd=tmp_path)  # fmt: skip
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["ransac_states"] == 2
    m = res["methods"]["sift+nn-mutual"]
    st = m["ransac_states"]
    assert st["seeds"] == [0, 1] and "mean over PnP RANSAC seeds [0, 1]" in p.stdout
    for cond in ("day", "night"):
        assert st[cond]["recall_states"][0] == m[cond]["recall"]  # state 0: today's table
        assert st[cond]["recall"] == pytest.approx(
            [sum(r) / 2 for r in zip(*st[cond]["recall_states"])]
        )
    assert len(st["per_query"]) == 4
    for q in st["per_query"].values():
        assert len(q["errors"]) == 2 and all(f in (0.0, 0.5, 1.0) for f in q["fraction"])
    outputs = tmp_path / "outputs"
    assert len(list(outputs.glob("results_*_ransac1.txt"))) == 1
    assert not list(outputs.glob("results_*_ransac2.txt"))
    bad = run_ogul("demo", "--out", tmp_path, "--ransac-states", 0, cwd=tmp_path)
    assert bad.returncode == 2 and "--ransac-states" in bad.stderr


def test_demo_detector_weights_as_a_process(tmp_path):
    """`ogul demo --detector-weights W`: the OGuL object stage loads W into a store of its own
    (W's operating threshold in its attributes); a missing file is one line, exit 2."""
    import torch

    ckpt = Path(__file__).parents[1] / "training" / "checkpoints" / "multiclass_last.pt"
    thr = float(torch.load(ckpt, map_location="cpu", weights_only=False)["score_threshold"])
    out = tmp_path / "demo"
    _ogul("demo", "--out", out, "--city", "tiny", "--methods", "sift+ogul",
          "--detector-weights", ckpt, cwd=tmp_path)  # fmt: skip
    assert json.loads((out / "results.json").read_text())["detector_weights"] == str(ckpt)
    (store,) = (out / "outputs").glob("objects-*-multiclass_last-*.h5")
    with h5py.File(store, "r") as f:
        name = next(n for n in _names(store) if n.endswith(".png"))
        det = json.loads(f[name].attrs["detector"])
    assert det["options"]["path"] == str(ckpt.resolve())
    assert abs(det["score_threshold"] - thr) < 1e-6
    bad = run_ogul("demo", "--out", tmp_path / "bad", "--city", "tiny",
                   "--detector-weights", tmp_path / "nope.pt", cwd=tmp_path)  # fmt: skip
    lines = [line for line in bad.stderr.splitlines() if line.strip()]
    assert bad.returncode == 2 and len(lines) == 1 and "nope.pt" in lines[0]
    assert not (tmp_path / "bad").exists()


def test_reconstruct_without_a_model_is_a_one_line_error(city):
    photos = city / "city" / "images" / "db"  # 6 small views: too few verified matches
    p = run_ogul("reconstruct", "--images", photos, "--outputs", city / "rec-none",
                 "--features", "sift", "--matcher", "NN-mutual", cwd=city)  # fmt: skip
    assert p.returncode == 2, p.stderr[-2000:]
    last = p.stderr.strip().splitlines()[-1]
    assert "no model could be reconstructed" in last and str(photos) in last
    assert (city / "rec-none" / "feats-sift.h5").exists()  # what was written is kept


@pytest.mark.shared
def test_object_speed_benchmark_as_a_process(city):
    weights = shared_path("weights")
    p = _ogul("benchmark", "object-speed", "--images", city / "city" / "images" / "db",
              "--num", 1, "--long-side", 320, "--weights-dir", weights, cwd=city)  # fmt: skip
    rows = [line for line in p.stdout.splitlines() if "total_cpu=" in line]
    assert len(rows) == 1
    fields = dict(f.split("=") for f in rows[0].split()[1:])
    assert float(fields["boxes"]) > 0 and float(fields["total_cpu"]) > 0
