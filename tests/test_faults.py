"""Faults: kill -9 of extract / detect / match, a reader during a write, two writers, bad input.

The kills use the harness of ``ogul benchmark faults`` (``ogul_hloc/benchmarks/faults.py``):
children are real processes of this Python and this code (forked from a preloaded server, and
a few ``python -m ogul_hloc.cli`` ones), killed with SIGKILL at seeded random moments; after
every kill the store must open with plain h5py and hold only items equal to an uninterrupted
run's, and the resumed run must end equal to it item by item.
"""

from __future__ import annotations

import os
import shutil

import h5py
import numpy as np
import pytest

from ogul_hloc import cli
from ogul_hloc.benchmarks import faults
from ogul_hloc.utils import io, store


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("faults")


@pytest.fixture(scope="module")
def runner():
    with faults.Runner("fork") as r:
        yield r


@pytest.fixture(scope="module")
def inputs(work, runner):
    inp = faults.make_input(work, copies=1, detect_images=4)
    inp = faults.prepare_match_inputs(runner, inp, work)
    # the learning-free detector keeps the suite short (the benchmark kills windownet-raw)
    return {**inp, "store_items": 120, "detect_conf": "mser-raw"}


@pytest.fixture(scope="module")
def references(runner, inputs, work):
    """Uninterrupted runs, one per stage, made when first asked for."""
    cache = {}

    def get(stage):
        if stage not in cache:
            cache[stage] = faults.reference_run(runner, stage, inputs, work)
        return cache[stage]

    return get


def _assert_clean(r: dict, kills: int) -> None:
    assert r["kills"] == kills
    assert r["unreadable"] == 0, r["errors"]
    assert r["differs_after_kill"] == 0, r["errors"]
    assert r["resumed_different"] == 0, r["errors"]
    assert r["failed_resumes"] == 0 and not r["crashes"], r["crashes"]


# 12 + 14 + 6 kills of the three stages, 8 of the commit-heavy writer, 1 of a real `ogul`
# process: a failure of 1 in 10 kills is missed with probability 0.9 ** 41 < 2 %.
@pytest.mark.parametrize("stage,kills", [("extract", 12), ("match", 14), ("detect", 6)])
def test_kill_9_then_resume_equals_uninterrupted_run(
    runner, inputs, work, references, stage, kills
):
    r = faults.run_kills(runner, stage, inputs, work, kills, 12, references(stage))
    _assert_clean(r, kills)


def test_kill_9_during_commits(runner, inputs, work, references):
    """Kills of the commit-heavy writer, every one clean; at least one lands in a commit
    (random moments: on a loaded machine 8 kills can all miss one, so up to 3 rounds)."""
    in_commit = 0
    for seed in (12, 13, 14):
        r = faults.run_kills(runner, "store", inputs, work, 8, seed, references("store"))
        _assert_clean(r, 8)
        in_commit += r["in_commit"]
        if in_commit:
            break
    assert in_commit >= 1  # some kills landed while a commit was being written


def test_kill_9_of_the_ogul_command(inputs, work, references):
    with faults.Runner("exec") as r:  # python -m ogul_hloc.cli, with this PYTHONPATH
        res = faults.run_kills(r, "match", inputs, work / "exec", 1, 3, references("match"))
    _assert_clean(res, 1)


@pytest.fixture(scope="module")
def match_reference(references):
    return references("match")


def test_reader_polling_during_a_write(runner, inputs, work, match_reference):
    r = faults.reader_during_write(runner, inputs, work, match_reference)
    assert r["writer_status"] == 0
    assert r["reader_errors"] == [] and r["polls_with_wrong_items"] == 0
    assert r["polls"] >= 2 and not r["final_differs"]


def test_two_writers(runner, inputs, work, match_reference):
    r = faults.two_writers(runner, inputs, work, match_reference)
    refused = r["wait_0s"]
    assert refused["first_held_the_lock"] and r["wait_120s"]["first_held_the_lock"]
    assert refused["statuses"] == [2, 0]
    assert "being written by another process" in refused["second_message"]
    assert refused["second_message"].count("\n") == 0
    assert r["wait_120s"]["statuses"] == [0, 0]  # waited, then found nothing left to do
    assert not refused["final_differs"] and not r["wait_120s"]["final_differs"]
    held = r["lock_held_wait_0s"]
    assert held["statuses"] == [2, 0] and not held["written_while_locked"]
    assert "being written by another process" in held["second_message"]
    assert not held["final_differs"]


@pytest.fixture(scope="module")
def cases(inputs):
    return faults.bad_input_cases(inputs["city"] / "images" / "db" / "0000.png")


CASE_NAMES = list(faults.bad_input_cases(None))  # building the cases reads nothing


@pytest.mark.parametrize("name", CASE_NAMES)
def test_bad_input_gives_one_line_error_or_documented_handling(cases, work, runner, name):
    r = faults.run_bad_input(name, cases[name], work, runner)
    assert r["traceback"] is None, r["traceback"]
    assert r["ok"], r


def test_debug_shows_the_traceback(cases, work, capsys):
    d = work / "debug"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir()
    case = cases["missing-features-file"](d)
    assert cli.main(case["argv"]) == 2
    with pytest.raises(FileNotFoundError, match="nope.h5"):
        cli.main([*case["argv"], "--debug"])


# ---------------------------------------------------------------------------------------------
# The store's mechanism, instant by instant
# ---------------------------------------------------------------------------------------------


def _items(n):
    return [faults.synthetic_item(i) for i in range(n)]


def test_torn_journal_record_is_ignored_and_recovered(tmp_path):
    path = tmp_path / "m.h5"
    items = _items(3)
    w = store.StoreWriter(path, "matches", {"c": 1}, commit_bytes=1 << 40).__enter__()
    for it in items:
        w.write(*it)
    # the state of a writer killed now (nothing committed): copy it, then tear the last record
    crash = tmp_path / "crash"
    crash.mkdir()
    for p in (path, store.journal_path(path)):
        shutil.copyfile(p, crash / p.name)
    w.close()
    j = crash / "m.h5.journal"
    j.write_bytes(j.read_bytes()[:-100])
    cp = crash / "m.h5"
    with h5py.File(cp, "r") as f:  # hloc's view: the last commit (empty)
        assert len(f) == 0
    names = {it[0] for it in items[:2]}
    assert io.names_in_store(cp) == names
    m, _ = io.get_matches(cp, "q/000.png", "db/00001.png")
    ref = items[1][1]["matches0"]
    np.testing.assert_array_equal(m[:, 1], ref[ref >= 0])
    with store.StoreWriter(cp, "matches", {"c": 1}) as w2:  # recovers: commits the 2 complete
        assert w2.done() == names
    with h5py.File(cp, "r") as f:
        assert {f"{a}/{b}" for a in f for b in f[a]} == names
    assert sorted(p.name for p in crash.iterdir()) == ["m.h5"]


def test_journal_already_committed_is_ignored(tmp_path):
    path = tmp_path / "m.h5"
    items = _items(2)
    with store.StoreWriter(path, "matches", {"c": 1}) as w:
        w.write(*items[0])
        jcopy = store.journal_path(path).read_bytes()
    # a kill after the commit's rename but before the journal's removal
    store.journal_path(path).write_bytes(jcopy)
    assert io.names_in_store(path) == {items[0][0]}
    with store.StoreWriter(path, "matches", {"c": 1}) as w:
        assert w.done() == {items[0][0]}
        w.write(*items[1])
    assert io.names_in_store(path) == {items[0][0], items[1][0]}
    assert not store.journal_path(path).exists()


def test_write_many_is_one_atomic_record(tmp_path):
    path = tmp_path / "m.h5"
    w = store.StoreWriter(path, "matches", {"c": 1}, commit_bytes=1 << 40).__enter__()
    w.write_many(_items(3))
    size = os.path.getsize(store.journal_path(path))
    crash = tmp_path / "crash"
    crash.mkdir()
    shutil.copyfile(path, crash / "m.h5")
    shutil.copyfile(store.journal_path(path), crash / "m.h5.journal")
    w.close()
    with open(crash / "m.h5.journal", "r+b") as f:
        f.truncate(size - 1)  # torn anywhere in the record: none of its items
    assert io.names_in_store(crash / "m.h5") == set()


def test_stored_pair_names_disambiguate_colliding_keys(tmp_path):
    path = tmp_path / "m.h5"
    io.write_matches(path, "x/y.png", "z.png", np.array([1, -1], np.int32), np.ones(2))
    with h5py.File(path, "r") as f:  # hloc's layout and key
        assert "x-y.png/z.png" in f and f["x-y.png/z.png"].attrs["name0"] == "x/y.png"
    np.testing.assert_array_equal(io.get_matches(path, "z.png", "x/y.png")[0], [[1, 0]])
    with pytest.raises(io.StoreError, match=r"x-y\.png/z\.png.*x/y\.png"):
        io.get_matches(path, "x-y.png", "z.png")


def test_writer_api_fingerprint_and_overwrite(tmp_path):
    path = tmp_path / "f.h5"
    with store.StoreWriter(path, "features", {"conf": {"n": 1}}) as w:
        sid = w.store_id
        w.write("a.png", {"keypoints": np.zeros((2, 2), np.float32)})
    assert io.store_id(path) == sid
    with pytest.raises(io.StoreError, match=r"f\.h5.*conf\.n"):
        store.StoreWriter(path, "features", {"conf": {"n": 2}}).__enter__()
    with pytest.raises(io.StoreError, match="features store, not a matches store"):
        store.StoreWriter(path, "matches", {"conf": {"n": 1}}).__enter__()
    with store.StoreWriter(path, "features", {"conf": {"n": 2}}, overwrite=True) as w:
        assert w.done() == set() and w.store_id != sid
    assert io.names_in_store(path) == set()


def test_nan_keypoints_left_unmatched_in_store_indices_with_ogul(tmp_path):
    from ogul_hloc import match_features

    a = faults._feats(40, seed=0)
    a["keypoints"][:3] = np.nan
    b = faults._feats(40, seed=0)  # the same descriptors: every finite keypoint matches
    feats = faults._h5(tmp_path / "f.h5", {"a.png": a, "b.png": b})
    objects = faults._objects_store(tmp_path, lambda f: None)
    conf = match_features.merge_confs(match_features.confs["ogul"], {})
    conf["model"]["objects"] = str(objects)
    pairs = faults._pairs(tmp_path / "p.txt", [("a.png", "b.png")])
    mp = match_features.main(conf, pairs, feats, matches=tmp_path / "m.h5")
    with io.StoreReader(mp) as r:
        g = r["a.png/b.png"]
        m0, source = g["matches0"][()], g["ogul_match_source"][()]
        hom = g["ogul_match_homography"][()]
    assert len(m0) == len(source) == len(hom) == 40
    assert (m0[:3] == -1).all() and (source[:3] == 0).all() and (hom[:3] == -1).all()
    np.testing.assert_array_equal(m0[3:], np.arange(3, 40))  # store indices, not subset ones


def test_done_counts_pending_and_committed_items(tmp_path):
    path = tmp_path / "m.h5"
    items = _items(4)
    with store.StoreWriter(path, "matches", {"c": 1}) as w:
        w.write(*items[0])
    with store.StoreWriter(path, "matches", {"c": 1}, commit_bytes=1 << 40) as w:
        w.write(*items[1])  # pending in the journal when done() first lists the store
        assert w.done() == {items[0][0], items[1][0]}
        assert items[1][0] in w
        w.write_many(items[2:])
        assert w.done() == {it[0] for it in items}
