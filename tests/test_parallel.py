"""Ray engine (``--workers``): the distributed stores equal the single-process ones item for item
(every dataset, every attribute); a Ray worker process killed with SIGKILL mid-run is replaced
and its chunks are rerun, nothing lost or written twice; a driver killed mid-run resumes; the
workers import this checkout's code; bad addresses are one-line errors.

One local Ray (2 CPUs, 300 MB object store) serves the module; it is started without
PYTHONPATH, so the workers can find this checkout only through the runtime env that
``parallel.ray_session`` gives them.
"""

from __future__ import annotations

import copy
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from ogul_hloc import cli, detect_objects, extract_features, match_features, parallel, pipeline
from ogul_hloc.benchmarks.faults import item_differences, store_items
from ogul_hloc.pairs_from_exhaustive import main as exhaustive_pairs
from ogul_hloc.synth import generate_city, tiny_conf
from ogul_hloc.utils.io import names_in_store
from ogul_hloc.utils.parsers import parse_pairs
from ogul_hloc.utils.store import StoreWriter

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cluster():
    saved = os.environ.pop("PYTHONPATH", None)
    session = parallel.ray_session(parallel.RayOptions(workers=2, object_store_mb=300))
    try:
        ray = session.__enter__()
    finally:
        if saved is not None:
            os.environ["PYTHONPATH"] = saved
    yield ray
    session.__exit__(None, None, None)


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    """The tiny city (10 images), its SIFT features, all 45 pairs, and MSER objects for OGuL."""
    work = tmp_path_factory.mktemp("ray")
    generate_city(work / "city", copy.deepcopy(tiny_conf))
    images = work / "city" / "images"
    feats = extract_features.main(
        extract_features.confs["sift"], images, feature_path=work / "feats.h5"
    )
    pairs = exhaustive_pairs(work / "pairs.txt", features=feats)
    objects = detect_objects.main(
        detect_objects.confs["mser-raw"], images, objects_path=work / "objects.h5"
    )
    return {"work": work, "images": images, "features": feats, "pairs": pairs, "objects": objects}


def _ogul_conf(city: dict) -> dict:
    conf = copy.deepcopy(match_features.confs["ogul"])
    conf["model"].update(objects=str(city["objects"]), images=str(city["images"]))
    return conf


@pytest.fixture(scope="module")
def ogul_reference(city):
    """OGuL matches of the 45 pairs by the single-process path."""
    out = match_features.main(
        _ogul_conf(city), city["pairs"], city["features"], matches=city["work"] / "ogul-ref.h5"
    )
    return store_items(out)


def _assert_same_store(path: Path, reference: dict) -> None:
    items = store_items(path)
    assert len(items) == len(reference)
    assert item_differences(items, reference, complete=True) == []


@pytest.mark.parametrize("matcher", ["NN-mutual", "ogul"])
def test_match_on_workers_equals_single_process(cluster, city, ogul_reference, matcher):
    conf = _ogul_conf(city) if matcher == "ogul" else match_features.confs[matcher]
    if matcher == "ogul":
        reference = ogul_reference
    else:
        ref = match_features.main(
            conf, city["pairs"], city["features"], matches=city["work"] / "nn-ref.h5"
        )
        reference = store_items(ref)
    out = city["work"] / f"{matcher}-w2.h5"
    match_features.main(conf, city["pairs"], city["features"], matches=out, workers=2)
    _assert_same_store(out, reference)
    assert parallel.last_run["items"] == 45 and len(parallel.last_run["pids"]) == 2
    for info in parallel.last_run["info"]:  # two worker processes, this checkout's code
        assert info["pid"] != os.getpid() and info["device"] == "cpu"
        assert info["package"] == str(ROOT / "ogul_hloc")  # not the pip-installed /work/main
        assert info["code"] == parallel.code_id()
    # the fingerprint is the single-process one: resuming with or without workers is allowed
    match_features.main(conf, city["pairs"], city["features"], matches=out)


def test_extract_and_detect_on_workers_equal_single_process(cluster, city):
    work, images = city["work"], city["images"]
    out = extract_features.main(
        extract_features.confs["sift"], images, feature_path=work / "f-w2.h5", workers=2
    )
    _assert_same_store(out, store_items(city["features"]))
    # WindowNet: the workers run torch with one thread; so does the reference (a thread count
    # changes float results in the last bits)
    names = ["db/0000.png", "db/0003.png", "query/night/0001.png"]
    conf = detect_objects.confs["windownet-raw"]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ref = detect_objects.main(conf, images, image_list=names, objects_path=work / "o-ref.h5")
    finally:
        torch.set_num_threads(threads)
    out = detect_objects.main(
        conf, images, image_list=names, objects_path=work / "o-w2.h5", workers=2
    )
    reference = store_items(ref)
    assert sum(len(d["boxes"]) for d, _ in reference.values()) > 10  # real detections compared
    _assert_same_store(out, reference)


def _ray_worker_pids() -> list[tuple[int, str]]:
    """(pid, title) of the Ray worker processes running a StageActor under this process."""
    children: dict[int, list[int]] = {}
    titles = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            titles[int(entry)] = Path(f"/proc/{entry}/cmdline").read_text().strip("\0")
        except OSError:
            continue
        children.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append(int(entry))
    out, stack = [], [os.getpid()]
    while stack:
        for child in children.get(stack.pop(), []):
            stack.append(child)
            if titles.get(child, "").startswith("ray::StageActor"):
                out.append((child, titles[child]))
    return out


class _CountingWriter:
    """A StoreWriter that counts every item name written through it."""

    def __init__(self, writer: StoreWriter):
        self.writer, self.names = writer, []

    def write_many(self, items) -> None:
        items = list(items)
        self.names += [name for name, _, _ in items]
        self.writer.write_many(items)


def _kill_a_busy_worker_once_written(counting: _CountingWriter, killed: list) -> None:
    """SIGKILL a worker busy with a chunk, once the first chunk has been written."""
    deadline = time.monotonic() + 60
    while not counting.names and time.monotonic() < deadline:
        time.sleep(0.02)
    pids = _ray_worker_pids()
    busy = [pid for pid, title in pids if title.startswith("ray::StageActor.run")]
    victim = (busy or [pid for pid, _ in pids])[0]
    os.kill(victim, signal.SIGKILL)
    killed.append(victim)


@pytest.mark.parametrize("max_retries", [3, 0])
def test_killed_worker_loses_nothing(cluster, city, ogul_reference, max_retries):
    """max_retries 3: Ray restarts the worker and reruns its chunks; 0: its chunks go to the
    other worker. Either way every pair is written exactly once, equal to the reference."""
    conf = _ogul_conf(city)
    fp = match_features.matches_fingerprint(
        match_features.build_matcher(conf).conf, city["features"], city["features"], city["objects"]
    )
    todo = parse_pairs(city["pairs"])
    opts = parallel.RayOptions(workers=2, chunk_size=2, max_retries=max_retries)
    out = city["work"] / f"killed-{max_retries}.h5"
    killed: list[int] = []
    with StoreWriter(out, "matches", fp) as writer:
        counting = _CountingWriter(writer)
        killer = threading.Thread(target=_kill_a_busy_worker_once_written, args=(counting, killed))
        killer.start()
        stats = match_features._match_parallel(
            conf, todo, city["features"], city["features"], counting, opts
        )
        killer.join()
    assert len(killed) == 1 and not Path(f"/proc/{killed[0]}").exists()
    assert len(counting.names) == len(set(counting.names)) == 45  # 0 lost, 0 duplicated
    if max_retries:
        assert stats["restarts"] == 1 and stats["reassigned"] == 0
        started = {i["pid"] for i in stats["info"]}
        assert killed[0] in started  # a worker of this run was killed ...
        assert {p for pids in stats["pids"].values() for p in pids} - started  # ... and replaced
    else:
        assert stats["restarts"] == 0 and stats["reassigned"] >= 1
    _assert_same_store(out, ogul_reference)


def _session_pids(sid: int) -> list[int]:
    """Processes of a session (the killed driver's local Ray, if any is left)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) == sid and fields[0] != "Z":
                out.append(int(entry))
    return out


def test_killed_driver_resumes(cluster, city, ogul_reference):
    out = city["work"] / "driver-killed.h5"
    argv = [sys.executable, "-m", "ogul_hloc.cli", "match", "--pairs", str(city["pairs"])]
    argv += ["--features", str(city["features"]), "--out", str(out), "--conf", "ogul"]
    argv += ["--objects", str(city["objects"]), "--images", str(city["images"])]
    argv += ["--workers", "2", "--chunk-size", "2"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with open(city["work"] / "driver.log", "w") as log:
        p = subprocess.Popen(argv, env=env, stdout=log, stderr=log, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while p.poll() is None and time.monotonic() < deadline:
            if out.exists() and len(names_in_store(out)) >= 4:
                break
            time.sleep(0.05)
        assert p.poll() is None, (city["work"] / "driver.log").read_text()[-2000:]
    finally:
        os.killpg(p.pid, signal.SIGKILL)  # the driver and the local Ray it started
        p.wait()
    deadline = time.monotonic() + 20
    while _session_pids(p.pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    for pid in _session_pids(p.pid):  # nothing of it may outlive it
        os.kill(pid, signal.SIGKILL)
    written = len(names_in_store(out))
    assert 4 <= written < 45
    match_features.main(_ogul_conf(city), city["pairs"], city["features"], matches=out, workers=2)
    assert parallel.last_run["items"] == 45 - written  # only the rest was matched
    _assert_same_store(out, ogul_reference)


def test_pipeline_runs_its_stages_on_workers(cluster, city, monkeypatch, tmp_path):
    calls = []
    real = parallel.run_chunks

    def spy(factory, items, opts, write, desc="items", unit="it", **kwargs):
        calls.append((desc, opts.workers))
        return real(factory, items, opts, write, desc, unit, **kwargs)

    monkeypatch.setattr(parallel, "run_chunks", spy)
    conf = {"features": "sift", "matcher": "NN-mutual", "workers": 2}
    summary = pipeline.run(conf, city["work"] / "city", tmp_path)
    assert calls == [("extract", 2), ("match", 2), ("match", 2)]
    assert summary["num_points3D"] > 0 and Path(summary["results"]).exists()
    _assert_same_store(tmp_path / "feats-sift.h5", store_items(city["features"]))


def test_bad_ray_addresses_are_one_line_errors(city, capsys):
    base = ["match", "--pairs", str(city["pairs"]), "--features", str(city["features"])]
    base += ["--out", str(city["work"] / "never.h5"), "--workers", "1"]
    for address, words in (("127.0.0.1:1", "Cannot reach"), ("nohost", "HOST:PORT")):
        assert cli.main(base + ["--ray-address", address]) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and len(err.splitlines()) == 1
    assert not (city["work"] / "never.h5").exists()  # refused before the store is opened
    assert cli.main(base[:-2] + ["--ray-address", "auto"]) == 2  # without --workers
    assert "needs --workers" in capsys.readouterr().err


def test_workers_load_zlib_and_pillow_before_pycolmap(cluster, tmp_path):
    def factory(device):  # pickled by value: the worker imports pycolmap only through it
        def work(chunk):
            import sys
            import zlib

            import numpy as np
            import pycolmap  # noqa: F401
            from PIL import Image

            loaded = list(sys.modules)
            path = f"{tmp_path}/w{chunk[0]}.png"
            Image.fromarray(np.full((32, 32, 3), chunk[0], np.uint8)).save(path)
            text = zlib.decompress(zlib.compress(b"ogul" * 5000))
            order = loaded.index("PIL._imaging") < loaded.index("pycolmap")
            return {"safe_order": order, "png": path, "zlib": len(text)}

        return work

    results = []
    opts = parallel.RayOptions(workers=2, chunk_size=1)
    parallel.run_chunks(factory, [7, 9], opts, results.append, desc="import order")
    assert len(results) == 2
    for r in results:  # Pillow's core was loaded when the actor imported ogul_hloc.parallel
        assert r["safe_order"] and r["zlib"] == 20000
        from PIL import Image

        with Image.open(r["png"]) as im:
            im.load()  # a truncated PNG raises here


def test_scale_benchmark_as_a_process(tmp_path):
    """``ogul benchmark scale`` on a tiny workload: a worker's NN matches are the single
    process's, and the report says each worker ran one thread."""
    import json

    from .conftest import run_ogul

    out = tmp_path / "scale.json"
    p = run_ogul(
        "benchmark", "scale", "--out", out, "--workers", "1", "--stage", "match-nn",
        "--extract-images", "4", "--detect-images", "4", "--neighbours", "1",
        "--ingest-items", "50", "--chunk-sizes", "", "--threads", "1", timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(out.read_text())
    stage = res["stages"]["match-nn"]
    assert stage["identical"] and stage["items"] > 0 and min(stage["items_per_s"]) > 0
    assert res["machine"]["worker_threads"] == 1
    assert "match-nn" in p.stdout and "identical True" in p.stdout
