"""The pieces of the Ray engine that need no Ray: chunk scheduling (stripes, stealing, chunks
given back), pair grouping, the byte-bounded feature cache, option checks."""

from __future__ import annotations

import numpy as np
import pytest

from ogul_hloc import match_features, parallel
from ogul_hloc.match_features import ByteLRU, FeatureCache, schedule_pairs
from ogul_hloc.utils.store import StoreWriter


def test_chunks_are_handed_out_once_in_stripes_then_stolen_from_the_end():
    sched = parallel.ChunkScheduler(list(range(20)), workers=2, chunk_size=3)
    # 7 chunks: worker 0 owns [0..2] [3..5] [6..8] [9..11], worker 1 [12..14] [15..17] [18, 19]
    assert sched.next(0) == [0, 1, 2] and sched.next(1) == [12, 13, 14]
    assert sched.next(1) == [15, 16, 17] and sched.next(1) == [18, 19]
    assert sched.next(1) == [9, 10, 11]  # stolen from the end of worker 0's stripe
    sched.give_back([12, 13, 14])  # its worker died: handed out again, before anything else
    assert sched.next(0) == [12, 13, 14]
    assert sched.next(0) == [3, 4, 5] and sched.next(1) == [6, 7, 8]
    assert sched.next(0) is None and sched.next(1) is None


def test_every_item_is_scheduled_exactly_once():
    rng = np.random.default_rng(0)
    for n, workers, chunk in ((0, 1, 4), (1, 3, 4), (57, 4, 5), (100, 7, 1), (9, 2, 100)):
        sched = parallel.ChunkScheduler(list(range(n)), workers, chunk)
        seen = []
        while True:
            got = sched.next(int(rng.integers(workers)))
            if got is None:
                break
            assert 1 <= len(got) <= chunk
            seen += got
        assert sorted(seen) == list(range(n))


def test_pairs_are_grouped_by_their_first_image_in_order():
    pairs = [("q1", "a"), ("q2", "a"), ("q1", "b"), ("q3", "c"), ("q2", "b"), ("q1", "c")]
    assert schedule_pairs(pairs) == [
        ("q1", "a"),
        ("q1", "b"),
        ("q1", "c"),
        ("q2", "a"),
        ("q2", "b"),
        ("q3", "c"),
    ]


def test_chunk_size_keeps_four_chunks_per_worker_on_short_runs():
    opts = parallel.RayOptions(workers=2)
    assert parallel.chunk_size_for(opts, 10_000, 16) == 16
    assert parallel.chunk_size_for(opts, 40, 16) == 5  # 8 chunks for 2 workers
    assert parallel.chunk_size_for(opts, 3, 16) == 1
    assert parallel.chunk_size_for(parallel.RayOptions(workers=2, chunk_size=7), 3, 16) == 7


def test_byte_lru_evicts_the_least_recently_used_by_bytes():
    lru = ByteLRU(size=100, max_bytes=2500)
    for key in "abc":
        lru.put(key, {"x": np.zeros(100)})  # 800 bytes each
    assert lru.nbytes == 2400 and len(lru) == 3
    lru.get("a")  # now b is the least recently used
    lru.put("d", (np.zeros(100), np.zeros(25, np.float32)))  # 900 bytes
    assert sorted(lru.data) == ["a", "c", "d"] and lru.nbytes == 2500
    lru.put("big", np.zeros(1000))  # 8000 bytes alone: not kept, nothing evicted for it
    assert "big" not in lru and sorted(lru.data) == ["a", "c", "d"]
    lru.put("c", np.zeros(10))  # replacing a value updates the count
    assert lru.nbytes == 800 + 900 + 80


def test_feature_cache_is_bounded_in_bytes_and_counts_reads(tmp_path):
    path = tmp_path / "feats.h5"
    with StoreWriter(path, "features", {"test": 1}) as w:
        for i in range(4):  # 1000 keypoints: 8000 + 4000 + 128 000 bytes per image
            w.write(
                f"im{i}.png",
                {
                    "keypoints": np.full((1000, 2), i, np.float32),
                    "scores": np.ones(1000, np.float32),
                    "descriptors": np.ones((32, 1000), np.float32),
                },
            )
    cache = FeatureCache(size=64, max_bytes=2 * 140_000 + 1000)  # two images fit
    for name in ("im0.png", "im1.png", "im0.png", "im2.png", "im0.png", "im1.png"):
        feats, idx, n = cache.get_finite(path, name)
        assert n == 1000 and idx is None and feats["keypoints"][0, 0] == int(name[2])
    # reads: im0, im1, (im0 hit), im2 evicts im1, (im0 hit), im1 again
    assert cache.reads == 4 and cache.items.nbytes <= cache.items.max_bytes
    assert sorted(k[1] for k in cache.items.data) == ["im0.png", "im1.png"]


def test_ray_options_are_checked():
    assert parallel.ray_options(0) is None and parallel.ray_options(None) is None
    opts = parallel.ray_options(3, None, {"chunk_size": 8, "gpus_per_worker": 0.5})
    assert (opts.workers, opts.chunk_size, opts.gpus_per_worker) == (3, 8, 0.5)
    with pytest.raises(ValueError, match="whole number"):
        parallel.ray_options(-2)
    with pytest.raises(ValueError, match="Unknown Ray option"):
        parallel.ray_options(2, None, {"chunksize": 8})
    with pytest.raises(ValueError, match="needs --workers"):
        parallel.ray_options(0, "auto")
    with pytest.raises(ValueError, match="chunk_size"):
        parallel.ray_options(2, None, {"chunk_size": 0})


def test_matches_fingerprint_ignores_where_the_matcher_runs():
    nn = match_features.confs["NN-mutual"]["model"]
    a = match_features.conf_fingerprint({**nn, "device": "cuda"})
    assert a == match_features.conf_fingerprint({**nn, "device": None})
    assert "device" not in a
