"""Unposed photos to a model: sacre_coeur's 10 day photos (hloc's demo set) reconstructed with
pycolmap's incremental mapping, resumed, localized against, and kept quiet."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile

import numpy as np
import pycolmap
import pytest

from ogul_hloc import extract_features, localize_sfm, reconstruction
from ogul_hloc.utils.colmap_output import colmap_output
from ogul_hloc.utils.io import StoreError, write_group
from ogul_hloc.utils.parsers import write_pairs, write_queries_with_intrinsics

# upright RootSIFT as shipped, lighter for the test: 2048 features, no upsampled octave
LIGHT_SIFT = {
    "output": "feats-sift",  # the name `ogul reconstruct` resumes from
    "model": {"name": "sift", "max_num_features": 2048, "first_octave": 0},
    "preprocessing": {"grayscale": True, "resize_max": 1024},
}


@contextlib.contextmanager
def captured_fds():
    """Everything written to the stdout / stderr file descriptors (C++ included)."""
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        out: dict[str, str] = {}
        try:
            for fd in (1, 2):
                os.dup2(tmp.fileno(), fd)
            yield out
        finally:
            for fd, copy in saved.items():
                os.dup2(copy, fd)
                os.close(copy)
            tmp.seek(0)
            out["text"] = tmp.read().decode(errors="replace")


def glog_lines(text: str) -> list[str]:
    """COLMAP's glog lines ('I20261216 06:57:32.201 ... file.cc:12] ...')."""
    return [ln for ln in text.splitlines() if len(ln) > 9 and ln[0] in "IWE" and ln[1:9].isdigit()]


@pytest.fixture(scope="module")
def sacre(tmp_path_factory):
    from tests.conftest import shared_path

    images = shared_path("data", "sacre_coeur", "mapping")
    out = tmp_path_factory.mktemp("sacre")
    with captured_fds() as cap:
        rec = reconstruction.run_from_images(images, out, feature_conf=LIGHT_SIFT)
        pycolmap.logging.error("ogul-capture-probe")  # shows that glog lines are captured
    return {"images": images, "out": out, "rec": rec, "log": cap["text"]}


def test_sacre_coeur_reconstructs(sacre):
    """≥ 9 of the 10 photos registered, sub-1.5 px reprojection error, stats recorded."""
    rec = sacre["rec"]
    assert rec is not None
    assert rec.num_reg_images() >= 9, rec.summary()
    assert rec.num_points3D() > 300
    assert rec.compute_mean_reprojection_error() < 1.5
    stats = reconstruction.read_stats(sacre["out"] / "sfm")
    assert stats["num_reg_images"] == rec.num_reg_images()
    assert stats["num_points3D"] == rec.num_points3D()
    assert stats["mean_reprojection_error"] == pytest.approx(rec.compute_mean_reprojection_error())
    assert stats["num_input_images"] == 10
    assert len(stats["unregistered_images"]) == 10 - rec.num_reg_images()
    # AUTO mode: one camera per photo (they have different sizes and no EXIF focal)
    assert stats["num_cameras"] == rec.num_reg_images()
    written = pycolmap.Reconstruction(str(sacre["out"] / "sfm"))
    assert written.num_reg_images() == rec.num_reg_images()


def test_reconstruction_is_quiet(sacre):
    """Extraction, matching and mapping sent no COLMAP glog line to the terminal."""
    lines = glog_lines(sacre["log"])
    assert len(lines) == 1 and lines[0].endswith("ogul-capture-probe"), lines[:5]


def test_colmap_output_restores_and_verbose_shows():
    before = pycolmap.logging.minloglevel
    with captured_fds() as quiet:
        with colmap_output(False):
            pycolmap.logging.info("ogul-quiet-probe")
    with captured_fds() as loud:
        with colmap_output(True):
            pycolmap.logging.info("ogul-verbose-probe")
    assert "ogul-quiet-probe" not in quiet["text"]
    assert "ogul-verbose-probe" in loud["text"]
    assert pycolmap.logging.minloglevel == before


def test_cli_resumes_every_stage(sacre, monkeypatch, tmp_path):
    """`ogul reconstruct --images --outputs` on finished outputs recomputes nothing (its
    --conf names the fixture's features: another conf would be refused, not reused)."""

    def fail(*args, **kwargs):
        raise AssertionError("a finished stage was run again")

    conf = tmp_path / "light.json"
    conf.write_text(json.dumps({"features": LIGHT_SIFT}))
    monkeypatch.setattr(extract_features, "build_extractor", fail)
    monkeypatch.setattr(pycolmap, "incremental_mapping", fail)
    args = ["--images", str(sacre["images"]), "--outputs", str(sacre["out"]), "--conf", str(conf)]
    rec = reconstruction.cli(args)
    assert rec.num_reg_images() == sacre["rec"].num_reg_images()
    assert rec.num_points3D() == sacre["rec"].num_points3D()


def test_other_inputs_are_refused_not_reused(sacre):
    out = sacre["out"]
    with pytest.raises(RuntimeError, match="camera_mode"):
        reconstruction.main(
            out / "sfm",
            sacre["images"],
            out / "pairs-sfm.txt",
            out / "feats-sift.h5",
            out / "feats-sift_matches-NN-mutual_sfm.h5",
            camera_mode="SINGLE",
        )


def test_localize_a_photo_against_the_model(sacre, tmp_path):
    """A registered photo, localized from its matches to the others, gets its model pose."""
    rec, out = sacre["rec"], sacre["out"]
    images = {im.name: im for im in rec.images.values() if im.has_pose}
    query = sorted(images)[0]
    others = [n for n in sorted(images) if n != query]
    pairs = write_pairs(tmp_path / "pairs-loc.txt", [(query, n) for n in others])
    queries = write_queries_with_intrinsics(
        tmp_path / "q.txt", [(query, rec.cameras[images[query].camera_id])]
    )
    results = localize_sfm.main(
        rec,
        queries,
        pairs,
        out / "feats-sift.h5",
        out / "feats-sift_matches-NN-mutual_sfm.h5",
        tmp_path / "results.txt",
    )
    loc = localize_sfm.read_logs(results)["loc"][query]
    assert loc["success"] and loc["PnP_ret"]["num_inliers"] > 100
    est = loc["PnP_ret"]["cam_from_world"]
    ref = images[query].cam_from_world()
    rel = est * ref.inverse()
    angle = np.degrees(rel.rotation.angle())
    scale = np.linalg.norm(np.ptp([im.projection_center() for im in images.values()], 0))
    shift = np.linalg.norm(est.inverse().translation - ref.inverse().translation)
    assert angle < 0.5 and shift < 0.01 * scale, (angle, shift, scale)


def test_missing_features_name_the_image(tmp_path, shared):
    images = shared("data", "sacre_coeur", "mapping")
    names = sorted(p.name for p in images.iterdir())[:2]
    feats = tmp_path / "f.h5"
    write_group(
        feats,
        names[0],
        {"keypoints": np.zeros((5, 2), np.float32), "image_size": np.array([10, 10])},
    )
    pairs = write_pairs(tmp_path / "p.txt", [(names[0], names[1])])
    (tmp_path / "m.h5").write_bytes(b"")
    with pytest.raises(StoreError, match=names[1]):
        reconstruction.main(
            tmp_path / "sfm", images, pairs, feats, tmp_path / "m.h5", image_list=names
        )


def test_features_of_other_sized_images_are_refused(tmp_path, shared):
    src = shared("data", "sacre_coeur", "mapping")
    name = sorted(p.name for p in src.iterdir())[0]
    images = tmp_path / "images"
    images.mkdir()
    shutil.copy(src / name, images / name)
    feats = tmp_path / "f.h5"
    write_group(
        feats,
        name,
        {"keypoints": np.zeros((5, 2), np.float32), "image_size": np.array([640, 480])},
    )
    pairs = tmp_path / "p.txt"
    pairs.write_text("")
    (tmp_path / "m.h5").write_bytes(b"")
    with pytest.raises(StoreError, match=name):
        reconstruction.main(tmp_path / "sfm", images, pairs, feats, tmp_path / "m.h5")


def test_camera_mode_names():
    assert reconstruction.camera_mode_of("per_folder") == pycolmap.CameraMode.PER_FOLDER
    with pytest.raises(ValueError, match="PER_IMAGE"):
        reconstruction.camera_mode_of("per-camera")
    assert json.loads(json.dumps(list(reconstruction.CAMERA_MODES))) == [
        "AUTO",
        "SINGLE",
        "PER_FOLDER",
        "PER_IMAGE",
    ]


def test_ogul_run_localizes_a_held_out_photo(sacre, tmp_path):
    """`ogul run --images --queries`: 9 photos reconstructed, the 10th localized; its rotation
    relative to every database camera agrees with the 10-photo model (a gauge-free check);
    poses.txt / localization.json / figure written; a second run resumes every stage."""
    from ogul_hloc.cli import main as cli_main
    from ogul_hloc.utils.parsers import parse_poses

    full = sacre["rec"]
    by_name = {im.name: im for im in full.images.values()}
    query = sorted(by_name)[-1]
    db, qdir = tmp_path / "db", tmp_path / "q"
    db.mkdir()
    qdir.mkdir()
    for name in by_name:
        shutil.copy(sacre["images"] / name, (qdir if name == query else db) / name)
    conf = tmp_path / "light.json"
    conf.write_text(json.dumps({"features": LIGHT_SIFT, "matcher": "NN-mutual"}))
    args = ["run", "--conf", str(conf), "--images", str(db), "--queries", str(qdir)]
    args += ["--outputs", str(tmp_path / "out")]
    assert cli_main(args) == 0
    out = tmp_path / "out"
    report = json.loads((out / "localization.json").read_text())
    assert set(report) == {query} and report[query]["success"]
    assert report[query]["num_inliers"] >= 50 and report[query]["num_matches"] >= 50
    q, t = parse_poses(out / "poses.txt")[query]
    R_q = pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])).matrix()
    model = pycolmap.Reconstruction(str(out / "sfm"))
    angles = []
    for im in model.images.values():
        R_db = im.cam_from_world().rotation.matrix()
        R_full = by_name[im.name.removeprefix("db/")].cam_from_world().rotation.matrix()
        R_fq = by_name[query].cam_from_world().rotation.matrix()
        rel = (R_q @ R_db.T) @ (R_fq @ R_full.T).T
        angles.append(np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1))))
    assert len(angles) >= 8 and np.median(angles) < 2.0, angles
    assert (out / "model_with_queries.png").stat().st_size > 0
    mtime = (out / "sfm" / "images.bin").stat().st_mtime
    assert cli_main(args) == 0  # resumes: the model is reused, not rebuilt
    assert (out / "sfm" / "images.bin").stat().st_mtime == mtime


def test_one_import_matches_names_the_pair_and_the_image(tmp_path):
    """reconstruction and triangulation share one import_matches: a pair naming an image that
    is not in the database is one InputError naming the pairs file, the pair and the image."""
    from ogul_hloc import triangulation
    from ogul_hloc.utils.io import InputError

    assert reconstruction.import_matches is triangulation.import_matches
    database = tmp_path / "database.db"
    reconstruction.create_empty_db(database)
    pairs = write_pairs(tmp_path / "pairs.txt", [("a.png", "b.png")])
    with pytest.raises(InputError, match=r"pairs.txt: pair \(a.png, b.png\).*'a.png'.*the model"):
        triangulation.import_matches({}, database, pairs, tmp_path / "m.h5", where="the model")
