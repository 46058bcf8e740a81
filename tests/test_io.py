"""Stores: hloc layouts, pair keys, atomic writes, resumption and clear errors."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from ogul_hloc import extract_features, match_features
from ogul_hloc.utils import io
from ogul_hloc.utils.parsers import ParseError, parse_pairs, write_pairs


def hloc_style_get_matches(path, name0, name1):
    """An independent reader following hloc's documented layout (key lookup + reversal)."""

    def key(a, b, sep):
        return sep.join((a.replace("/", "-"), b.replace("/", "-")))

    with h5py.File(path, "r") as f:
        for a, b, rev in ((name0, name1, False), (name1, name0, True)):
            for sep in ("/", "_"):
                k = key(a, b, sep)
                if k in f:
                    m0 = f[k]["matches0"][()]
                    idx = np.where(m0 != -1)[0]
                    m = np.stack([idx, m0[idx]], -1)
                    return np.flip(m, -1) if rev else m
    raise KeyError((name0, name1))


def write_feats(path, name, n, d=16, seed=0):
    rng = np.random.default_rng(seed)
    desc = rng.normal(size=(d, n)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=0, keepdims=True) + 1e-9
    io.write_group(
        path,
        name,
        {
            "keypoints": rng.uniform(0, 100, (n, 2)).astype(np.float32),
            "descriptors": desc,
            "scores": np.ones(n, np.float32),
            "image_size": np.array([100, 100]),
        },
    )
    return desc


def test_pair_keys_both_orders_and_separators(tmp_path):
    path = tmp_path / "m.h5"
    m0 = np.array([2, -1, 0], np.int32)
    io.write_matches(path, "a/x.png", "b/y.png", m0, np.ones(3))
    with h5py.File(path, "r") as f:
        assert "a-x.png/b-y.png" in f
        assert f["a-x.png/b-y.png/matches0"].dtype == np.int32
        assert "matching_scores0" in f["a-x.png/b-y.png"]
    fwd, _ = io.get_matches(path, "a/x.png", "b/y.png")
    rev, _ = io.get_matches(path, "b/y.png", "a/x.png")
    np.testing.assert_array_equal(fwd, [[0, 2], [2, 0]])
    np.testing.assert_array_equal(rev, [[2, 0], [0, 2]])
    np.testing.assert_array_equal(hloc_style_get_matches(path, "b/y.png", "a/x.png"), rev)
    # legacy '_'-joined key written by old hloc versions
    with h5py.File(path, "a") as f:
        g = f.create_group("c.png_d.png")
        g.create_dataset("matches0", data=np.array([1, 0], np.int16))
    old, scores = io.get_matches(path, "d.png", "c.png")
    np.testing.assert_array_equal(old, [[1, 0], [0, 1]])
    assert len(scores) == 2


def test_more_than_32767_keypoints_do_not_wrap(tmp_path):
    n = 40000
    d1 = write_feats(tmp_path / "f.h5", "big1.png", n, d=8, seed=1)
    # image 0 holds copies of the last 200 keypoints of image 1 (indices > 32767)
    io.write_group(
        tmp_path / "f.h5",
        "small0.png",
        {
            "keypoints": np.zeros((200, 2), np.float32),
            "descriptors": d1[:, -200:][:, ::-1].copy(),
            "image_size": np.array([10, 10]),
        },
    )
    pairs = write_pairs(tmp_path / "pairs.txt", [("small0.png", "big1.png")])
    mp = match_features.main(
        match_features.confs["NN-mutual"], pairs, tmp_path / "f.h5", matches=tmp_path / "m.h5"
    )
    m = hloc_style_get_matches(mp, "small0.png", "big1.png")
    assert len(m) == 200 and m[:, 1].min() > 32767
    np.testing.assert_array_equal(m[:, 1], n - 1 - m[:, 0])
    rev = hloc_style_get_matches(mp, "big1.png", "small0.png")
    np.testing.assert_array_equal(rev, np.flip(m, -1))


def test_interrupted_write_leaves_old_or_complete_item(tmp_path, monkeypatch):
    from ogul_hloc.utils import store

    path = tmp_path / "s.h5"
    io.write_group(path, "ok.png", {"keypoints": np.zeros((3, 2), np.float32)})
    before = path.read_bytes()
    real_encode, real_write = store.encode_record, store._H5Writer.write

    def dying(*a, **k):
        raise KeyboardInterrupt("simulated interruption")

    # interrupted before its journal record is written: the item is not there at all
    monkeypatch.setattr(store, "encode_record", dying)
    with pytest.raises(KeyboardInterrupt):
        io.write_group(path, "half.png", {"keypoints": np.zeros((3, 2)), "scores": np.zeros(3)})
    monkeypatch.setattr(store, "encode_record", real_encode)
    assert io.names_in_store(path) == {"ok.png"}
    assert path.read_bytes() == before
    # interrupted while committing: the main file is untouched, the journal holds the item
    monkeypatch.setattr(store._H5Writer, "write", dying)
    with pytest.raises(KeyboardInterrupt):
        io.write_group(path, "late.png", {"keypoints": np.ones((4, 2), np.float32)})
    monkeypatch.setattr(store._H5Writer, "write", real_write)
    assert path.read_bytes() == before
    with h5py.File(path, "r") as f:  # what hloc sees: the last committed state
        assert "late.png" not in f and "ok.png" in f
    assert io.names_in_store(path) == {"ok.png", "late.png"}
    np.testing.assert_array_equal(io.get_keypoints(path, "late.png"), np.ones((4, 2)))
    # the next writer commits the journal and removes the temporary copy
    io.write_group(path, "half.png", {"keypoints": np.zeros((3, 2))})
    with h5py.File(path, "r") as f:
        assert {"ok.png", "late.png", "half.png"} <= set(f)
        assert io.TMP_ROOT not in f
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]


def test_extraction_resumes_after_interruption(tmp_path, monkeypatch):
    import cv2

    rng = np.random.default_rng(0)
    img_dir = tmp_path / "images"
    (img_dir / "sub").mkdir(parents=True)
    for i in range(3):
        img = (rng.uniform(0, 255, (120, 160)) > 128).astype(np.uint8) * 255
        img = cv2.GaussianBlur(img, (5, 5), 1.5)
        cv2.imwrite(str(img_dir / "sub" / f"{i}.png"), img)
    fpath = tmp_path / "feats.h5"
    calls = {"n": 0}
    real = io.StoreWriter.write

    def dying(self, name, *a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(self, name, *a, **k)

    monkeypatch.setattr(io.StoreWriter, "write", dying)
    with pytest.raises(KeyboardInterrupt):
        extract_features.main(extract_features.confs["sift"], img_dir, feature_path=fpath)
    assert io.names_in_store(fpath) == {"sub/0.png"}
    done = []

    def counting(self, name, *a, **k):
        done.append(name)
        return real(self, name, *a, **k)

    monkeypatch.setattr(io.StoreWriter, "write", counting)
    extract_features.main(extract_features.confs["sift"], img_dir, feature_path=fpath)
    assert done == ["sub/1.png", "sub/2.png"]
    feats = io.read_features(fpath, "sub/0.png")
    assert feats["descriptors"].shape[0] == 128
    assert feats["keypoints"].shape[0] == feats["descriptors"].shape[1] > 10
    np.testing.assert_array_equal(feats["image_size"], [160, 120])


def test_missing_image_in_features_names_pair(tmp_path):
    write_feats(tmp_path / "f.h5", "a.png", 10)
    pairs = write_pairs(tmp_path / "pairs.txt", [("a.png", "ghost.png")])
    with pytest.raises(io.StoreError, match=r"ghost\.png.*f\.h5"):
        match_features.main(
            match_features.confs["NN-mutual"], pairs, tmp_path / "f.h5", matches=tmp_path / "m.h5"
        )
    assert not (tmp_path / "m.h5").exists()


def test_empty_image_matches_without_crash(tmp_path):
    write_feats(tmp_path / "f.h5", "a.png", 50)
    io.write_group(
        tmp_path / "f.h5",
        "empty.png",
        {
            "keypoints": np.zeros((0, 2), np.float32),
            "descriptors": np.zeros((16, 0), np.float32),
            "image_size": np.array([100, 100]),
        },
    )
    pairs = write_pairs(tmp_path / "p.txt", [("a.png", "empty.png"), ("empty.png", "a.png")])
    for conf in ("NN-mutual", "NN-ratio", "adalam"):
        mp = match_features.main(
            match_features.confs[conf], pairs, tmp_path / "f.h5", matches=tmp_path / f"{conf}.h5"
        )
        m, _ = io.get_matches(mp, "a.png", "empty.png")
        assert m.shape == (0, 2)


def test_resuming_with_another_matcher_conf_is_refused(tmp_path):
    for n, name in enumerate(("a.png", "b.png", "c.png")):
        write_feats(tmp_path / "f.h5", name, 60, seed=n)
    first = write_pairs(tmp_path / "p1.txt", [("a.png", "b.png")])
    both = write_pairs(tmp_path / "p2.txt", [("a.png", "b.png"), ("a.png", "c.png")])
    mp = tmp_path / "m.h5"
    match_features.main(match_features.confs["NN-mutual"], first, tmp_path / "f.h5", matches=mp)
    before = io.get_matches(mp, "a.png", "b.png")[0].copy()
    # the same conf resumes (only the new pair is matched)
    match_features.main(match_features.confs["NN-mutual"], both, tmp_path / "f.h5", matches=mp)
    np.testing.assert_array_equal(io.get_matches(mp, "a.png", "b.png")[0], before)
    assert io.get_matches(mp, "a.png", "c.png")[0].shape[1] == 2
    # another conf (even with every pair present) names the file and the differing key
    with pytest.raises(io.StoreError, match=r"m\.h5.*ratio_threshold"):
        match_features.main(match_features.confs["NN-ratio"], both, tmp_path / "f.h5", matches=mp)
    np.testing.assert_array_equal(io.get_matches(mp, "a.png", "b.png")[0], before)
    ratio = match_features.confs["NN-ratio"]
    match_features.main(ratio, both, tmp_path / "f.h5", matches=mp, overwrite=True)
    assert len(io.get_matches(mp, "a.png", "b.png")[0]) <= len(before)
    match_features.main(ratio, both, tmp_path / "f.h5", matches=mp)  # now labelled NN-ratio


def test_malformed_pairs_line_reports_line_number(tmp_path):
    p = tmp_path / "pairs.txt"
    p.write_text("a.png b.png\n# comment\nc.png\n")
    with pytest.raises(ParseError, match=r"pairs\.txt:3"):
        parse_pairs(p)


def test_corrupt_store_named(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"this is not hdf5")
    with pytest.raises(io.StoreError, match="bad.h5"):
        io.get_keypoints(bad, "x.png")
    with pytest.raises(io.StoreError, match="bad.h5"):
        io.write_group(bad, "x.png", {"keypoints": np.zeros((1, 2))})
    assert bad.read_bytes() == b"this is not hdf5"


def test_corrupt_image_named(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "broken.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(ValueError, match="broken.png"):
        extract_features.main(
            extract_features.confs["sift"], tmp_path / "images", feature_path=tmp_path / "f.h5"
        )


def test_nn_ratio_and_mutual_semantics():
    from ogul_hloc.utils.nn import nn_match

    torch.manual_seed(0)
    d0 = torch.nn.functional.normalize(torch.randn(32, 20), dim=0)
    # image 1: descriptors 1..19 permuted, plus two equally near copies of descriptor 0
    perm = torch.randperm(19) + 1
    e = 0.05 * torch.nn.functional.normalize(torch.randn(32, 1), dim=0)
    d1 = torch.cat([d0[:, perm], d0[:, :1] + e, d0[:, :1] - e], 1)
    expected = torch.argsort(perm)  # position of descriptor i+1 in d1
    m, s = nn_match(d0, d1, ratio_threshold=0.8)
    assert m[0] == -1  # ambiguous: fails the ratio test
    assert torch.equal(m[1:], expected)
    assert (s[1:] > 0.99).all() and s[0] == 0
    m2, _ = nn_match(d0, d1, ratio_threshold=None)
    assert m2[0] in (19, 20) and torch.equal(m2[1:], expected)
    # blockwise evaluation gives the same answer as one block
    m3, _ = nn_match(d0, d1, ratio_threshold=0.8, block=3)
    assert torch.equal(m3, m)


def test_truncated_images_are_refused_and_valid_ones_read(tmp_path):
    import cv2

    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8), (5, 5), 2)
    base = cv2.imencode(".jpg", img)[1].tobytes()
    prog = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    # an APP1 segment holding an end-of-image marker (like an EXIF thumbnail) before the scan
    app1 = b"\xff\xe1" + (2 + 6).to_bytes(2, "big") + b"\xff\xd8\x00\x00\xff\xd9"
    thumb = base[:2] + app1 + base[2:]
    ok = {"base.jpg": base, "prog.jpg": prog, "thumb.jpg": thumb, "trailer.jpg": base + b"MP4"}
    for name, data in ok.items():
        (tmp_path / name).write_bytes(data)
        assert io.read_image(tmp_path / name).shape == (60, 80, 3), name
    cut = {
        "base.jpg": base[: len(base) // 2],
        "prog.jpg": prog[: len(prog) - 10],
        "thumb.jpg": thumb[: len(thumb) - 2],
        "png.png": cv2.imencode(".png", img)[1].tobytes()[:-30],
    }
    for name, data in cut.items():
        (tmp_path / f"cut-{name}").write_bytes(data)
        with pytest.raises(io.InputError, match=f"cut-{name}"):
            io.read_image(tmp_path / f"cut-{name}")
