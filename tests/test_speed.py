"""ogul benchmark speed on real pairs (--pairs wxbs) and the bounded image-evidence cache."""

from __future__ import annotations

import numpy as np
import pytest

from ogul_hloc.benchmarks import speed
from ogul_hloc.ogul.verify import EvidenceCache

from .conftest import run_ogul, shared_path


@pytest.mark.shared
@pytest.mark.slow
def test_wxbs_speed_benchmark_as_a_process(tmp_path):
    """One real WxBS pair with boxes (its stores built from scratch): both methods timed, the
    ratio printed, OGuL's breakdown with its image stages and refinement."""
    scene = shared_path("data", "wxbs", "WGLBS", "silasveta2")
    weights = shared_path("weights")
    (tmp_path / "root" / "WGLBS").mkdir(parents=True)
    (tmp_path / "root" / "WGLBS" / "silasveta2").symlink_to(scene)
    p = run_ogul("benchmark", "speed", "--pairs", "wxbs", "--root", tmp_path / "root",
                 "--work-dir", tmp_path / "work", "--features", "sift", "--repeats", "1",
                 "--weights-dir", weights)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    lines = p.stdout.splitlines()
    head = lines[0].split()
    row = next(line.split() for line in lines if line.split()[:1] == ["sift"])
    assert row[1] == "1"
    nn_s, ogul_s, ratio = map(float, row[2:5])
    assert nn_s > 0 and ogul_s > 0
    # the times are printed to 1 ms and the ratio to 0.01: it lies within their rounding
    lo, hi = (ogul_s - 5e-4) / (nn_s + 5e-4), (ogul_s + 5e-4) / max(nn_s - 5e-4, 1e-9)
    assert lo - 0.005 <= ratio <= hi + 0.005
    for stage in ("reading", "maps", "boxes", "verification", "refinement", "guided", "nn"):
        assert stage in head
    stage_ms = np.array(row[5:], float)
    assert len(stage_ms) == len(speed._stage_names([{"stages": dict.fromkeys(speed.STAGES)}]))
    # image reading (the first stage column) is paid on every cold run: two images read
    assert stage_ms[0] > 0 and (tmp_path / "work" / "feats-sift.h5").exists()


def test_wxbs_speed_benchmark_names_a_missing_root(tmp_path):
    p = run_ogul("benchmark", "speed", "--pairs", "wxbs", "--root", tmp_path / "nowhere")
    assert p.returncode == 2
    last = p.stderr.strip().splitlines()[-1]
    assert "nowhere" in last and "error" in last


def _draw(root, name: str, size: tuple[int, int], seed: int) -> None:
    """A textured grey image of (h, w) pixels at root/name."""
    import cv2

    rng = np.random.default_rng(seed)
    cv2.imwrite(str(root / name), rng.integers(0, 255, size, dtype=np.uint8))


def test_evidence_cache_is_bounded_in_bytes(tmp_path):
    """Three 120x160 images, room for two: each read once until evicted, least recent first,
    and the cached evidence equals a fresh one."""
    from ogul_hloc.ogul.verify import image_evidence

    for k in range(3):
        _draw(tmp_path, f"{k}.png", (120, 160), k)
    one = image_evidence(tmp_path / "0.png", 0.5).nbytes
    # uint8 full; float32 grey, complex64 field and float32 |field|²
    assert one == 120 * 160 * 1 + 60 * 80 * (4 + 8 + 4)
    cache = EvidenceCache(max_bytes=2 * one)
    a = cache.get(tmp_path, "0.png", 0.5)
    assert cache.get(tmp_path, "0.png", 0.5) is a and cache.reads == 1
    cache.get(tmp_path, "1.png", 0.5)
    cache.get(tmp_path, "0.png", 0.5)  # 0 is now the most recent: 1 goes first
    cache.get(tmp_path, "2.png", 0.5)
    assert cache.reads == 3 and cache.items.nbytes == 2 * one
    assert cache.get(tmp_path, "0.png", 0.5) is a and cache.reads == 3
    cache.get(tmp_path, "1.png", 0.5)
    assert cache.reads == 4
    fresh = image_evidence(tmp_path / "1.png", 0.5)
    got = cache.get(tmp_path, "1.png", 0.5)
    for k in ("gray", "field", "full"):
        assert np.array_equal(getattr(got, k), getattr(fresh, k))
    assert cache.get(tmp_path, "missing.png", 0.5) is None and cache.reads == 4


def test_ogul_reads_each_image_once_whatever_the_pair_order(tmp_path):
    """The adapter's images are read and mapped on their first pair only (the timings say so),
    and its matches equal a fresh matcher's on every call."""
    from ogul_hloc.matchers.ogul import OGuL
    from ogul_hloc.synth.facade_pair import make_facade_pair, matcher_data

    from .ogul_equivalence import draw_images

    pair = make_facade_pair(0, grid=(3, 4), n_points=500, n_clutter=300)
    draw_images(pair, tmp_path, ("a.png", "b.png"))
    data = matcher_data(pair)
    m = OGuL({"images": str(tmp_path)})
    outs = [m(data) for _ in range(3)]
    assert m.evidence_cache.reads == 2
    assert outs[0]["timings"]["image reading"] > 0 and outs[0]["timings"]["image maps"] > 0
    assert "image reading" not in outs[2]["timings"]
    assert outs[0]["diagnostics"]["homography_refined"].any()  # the images were used
    for out in outs:
        ref = OGuL({"images": str(tmp_path)})(data)
        assert np.array_equal(out["matches0"].numpy(), ref["matches0"].numpy())


def test_cold_runs_read_the_images_again_and_warm_runs_do_not(tmp_path):
    """The WxBS timing loop: cold runs (the default) pay the images every run, warm ones once."""
    from ogul_hloc.matchers.ogul import OGuL
    from ogul_hloc.synth.facade_pair import make_facade_pair, matcher_data

    from .ogul_equivalence import draw_images

    pair = make_facade_pair(1, grid=(3, 4), n_points=300, n_clutter=200)
    draw_images(pair, tmp_path, ("a.png", "b.png"))
    data = matcher_data(pair)
    for cold, reads in ((True, 2 + 2 * 2), (False, 2)):
        m = OGuL({"images": str(tmp_path)})
        _, stages = speed._time_pair([m], data, repeats=2, cold=cold)
        assert m.evidence_cache.reads == reads
        assert (stages[0].get("image reading", 0.0) > 0) == cold


def test_a_pair_without_boxes_makes_the_top_lists_once_under_top_k(monkeypatch):
    """Without a box candidate, NN's top-2 lists are made once, and charged to "top-k" (not to
    the NN pass that uses them)."""
    from ogul_hloc.match_features import build_matcher, confs
    from ogul_hloc.ogul import match

    calls = []
    real = match.topk_rows_cols
    monkeypatch.setattr(match, "topk_rows_cols", lambda *a: calls.append(1) or real(*a))
    out = build_matcher(confs["ogul"])(speed.synthetic_pair(600, 0))
    assert len(calls) == 1
    t = out["timings"]
    assert t["top-k"] > 0 and "boxes" in t and (out["matches0"] >= 0).sum() > 50


def test_one_thread_count_for_torch_opencv_and_blas():
    """``threads(n)`` holds torch, OpenCV and numpy's BLAS at n inside the block and restores
    them after it (timings at one thread are one core's, whichever library computes)."""
    import cv2
    import torch
    from threadpoolctl import threadpool_info

    from ogul_hloc.utils.threads import threads

    def blas() -> set[int]:
        return {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}

    np.ones((4, 4)) @ np.ones((4, 4))  # numpy's BLAS is loaded
    before = (torch.get_num_threads(), cv2.getNumThreads(), blas())
    with threads(2):
        assert (torch.get_num_threads(), cv2.getNumThreads(), blas()) == (2, 2, {2})
        with threads(1):
            assert (torch.get_num_threads(), cv2.getNumThreads(), blas()) == (1, 1, {1})
        assert (torch.get_num_threads(), cv2.getNumThreads(), blas()) == (2, 2, {2})
    assert (torch.get_num_threads(), cv2.getNumThreads(), blas()) == before


def test_ogul_reads_each_images_objects_once_and_cold_runs_read_them_again(tmp_path, monkeypatch):
    """Objects from the store are read on an image's first pair only (cold timing runs clear
    them); every call gets its own arrays, and the matches equal a fresh matcher's."""
    from ogul_hloc.matchers import ogul as adapter
    from ogul_hloc.synth.facade_pair import make_facade_pair, matcher_data
    from ogul_hloc.utils import io

    pair = make_facade_pair(2, grid=(3, 4), n_points=400, n_clutter=200)
    data = matcher_data(pair)
    store = tmp_path / "objects.h5"
    for i, name in enumerate(("a.png", "b.png")):
        obj = pair[f"objects{i}"]
        m = len(np.asarray(obj["boxes"]).reshape(-1, 4, 2))
        desc = np.asarray(obj["box_descriptors"], np.float32).reshape(-1, m)
        io.write_objects(store, name, obj["boxes"], np.ones(m), np.zeros(m, np.uint8), desc)
    data = {k: v for k, v in data.items() if not k.startswith("objects")}
    data["name0"], data["name1"] = ["a.png"], ["b.png"]
    reads = []
    real = io.read_objects
    monkeypatch.setattr(io, "read_objects", lambda p, n: reads.append(n) or real(p, n))
    m = adapter.OGuL({"objects": str(store)})
    outs = [m(data) for _ in range(3)]
    assert sorted(reads) == ["a.png", "b.png"]
    assert outs[0]["diagnostics"]["homographies"].shape[0] > 0  # the boxes were used
    got = m._objects(data, 0)
    got["boxes"][:] = 0  # the caller's copy: the cache keeps the store's values
    assert np.array_equal(m._objects(data, 0)["boxes"], real(store, "a.png")["boxes"])
    ref = adapter.OGuL({"objects": str(store)})(data)
    for out in outs:
        assert np.array_equal(out["matches0"].numpy(), ref["matches0"].numpy())
    reads.clear()
    speed._time_pair([m], data, repeats=2, cold=True)
    assert len(reads) == 2 * 2  # each cold run reads both (the warm-up run found them cached)
