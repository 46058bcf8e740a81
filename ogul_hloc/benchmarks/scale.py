"""``ogul benchmark scale``: extract / detect / match on 1, 2, ... Ray workers.

Per stage: items per second of the single-process path and of each worker count, and
whether the distributed store equals the single-process one item for item (every dataset,
every attribute). Then the driver's ingest ceiling (items per second it writes when the
workers are instant: they replay a real item of the stage), the alternative of worker shards
merged into one store, the chunk size against throughput, and a projection for Aachen
Day-Night. The workload is generated (the synthetic city, SIFT, WindowNet with weight-free
box descriptors, OGuL and NN), so it needs no weights and runs anywhere.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import detect_objects, extract_features, logger, match_features, parallel
from ..utils.io import list_images
from ..utils.store import StoreWriter
from ..utils.threads import threads as thread_limit
from .faults import item_differences, store_items

STAGES = ("extract", "detect", "match", "match-nn")
# the paper's setting (issue 13): Aachen Day-Night, 50 retrieved db images per query and
# about 20 covisible pairs per db image
AACHEN = {"db_images": 6697, "query_images": 1015, "query_pairs": 50_750, "db_pairs": 133_940}
# per-item costs measured on one core before this benchmark (issue 13): s per pair / image
ISSUE_COSTS = {"match": 0.13, "match-nn": 0.10, "detect": 0.9}
PROJECTION_WORKERS = (1, 2, 8, 32, 128, 512, 2048)


# --------------------------------------------------------------------------------------------
# Workload
# --------------------------------------------------------------------------------------------


def _write_list(path: Path, names: list[str]) -> Path:
    path.write_text("".join(f"{n}\n" for n in names))
    return path


def _neighbour_pairs(names: list[str], k: int) -> list[tuple[str, str]]:
    """Each image with its next k images along the street (covisible, as retrieval gives)."""
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 : i + 1 + k]]


def make_workload(work: Path, n_extract: int, n_detect: int, neighbours: int) -> dict:
    """The city (generated once), image lists and pairs, and the match stages' input stores."""
    from ..synth import default_conf, generate_city
    from ..utils.parsers import write_pairs

    city = work / "city"
    if not (city / "scene.json").exists():
        generate_city(city, copy.deepcopy(default_conf))
    images = city / "images"
    db = [n for n in list_images(images) if n.startswith("db/")]
    n_extract, n_detect = min(n_extract, len(db)), min(n_detect, len(db))
    inputs = work / "inputs"
    inputs.mkdir(parents=True, exist_ok=True)
    w = {
        "images": images,
        "extract": _write_list(inputs / "extract.txt", db[:n_extract]),
        "detect": _write_list(inputs / "detect.txt", db[:n_detect]),
        "pairs": write_pairs(inputs / "pairs.txt", _neighbour_pairs(db[:n_detect], neighbours)),
        "batch_pairs": write_pairs(inputs / "pairs-all.txt", _neighbour_pairs(db, neighbours)),
        "features": inputs / "feats-sift.h5",
        "objects": inputs / "objects-windownet-raw.h5",
    }
    # inputs of the match stages (single-process, once; the objects at one thread, as workers)
    extract_features.main(
        extract_features.confs["sift"], images, image_list=db, feature_path=w["features"]
    )
    with thread_limit(1):
        detect_objects.main(
            detect_objects.confs["windownet-raw"],
            images,
            image_list=w["detect"],
            objects_path=w["objects"],
        )
    return w


def run_stage(stage: str, w: dict, out: Path, workers: int = 0, ray: dict | None = None) -> Path:
    """One run of a stage on the workload into out (overwritten)."""
    kw = {"workers": workers, "ray": ray}
    if stage == "extract":
        conf = extract_features.confs["sift"]
        return extract_features.main(
            conf, w["images"], image_list=w["extract"], feature_path=out, overwrite=True, **kw
        )
    if stage == "detect":
        conf = detect_objects.confs["windownet-raw"]
        return detect_objects.main(
            conf, w["images"], image_list=w["detect"], objects_path=out, overwrite=True, **kw
        )
    conf = copy.deepcopy(match_features.confs["ogul" if stage == "match" else "NN-mutual"])
    if stage == "match":
        conf["model"].update(objects=str(w["objects"]), images=str(w["images"]))
    pairs = w.get("pairs_override") or w["pairs"]
    return match_features.main(conf, pairs, w["features"], matches=out, overwrite=True, **kw)


# --------------------------------------------------------------------------------------------
# Stage speed and identity
# --------------------------------------------------------------------------------------------


def _timed(fn: Callable[..., Any], *args, **kwargs) -> tuple[Any, float]:
    t = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t


def _max_abs_diff(a: dict, b: dict) -> float:
    """Largest absolute difference of same-shaped datasets of two stores' items (inf: other
    shapes or names)."""
    worst = 0.0
    for name, (data, _) in a.items():
        if name not in b:
            return float("inf")
        for k, v in data.items():
            u = b[name][0].get(k)
            if u is None or u.shape != v.shape:
                return float("inf")
            if v.size:
                worst = max(worst, float(np.abs(v.astype(np.float64) - u.astype(np.float64)).max()))
    return worst


def measure_stage(stage: str, w: dict, work: Path, workers: list[int], threads: int) -> dict:
    """Single-process runs (default threads, and the workers' thread count) and one run per
    worker count: items/s, start-up, and identity with the single-process store."""
    runs = work / "runs"
    runs.mkdir(exist_ok=True)
    ref, t_ref = _timed(run_stage, stage, w, runs / f"{stage}-single.h5")
    ref_items = store_items(ref)
    n = len(ref_items)
    res: dict[str, Any] = {
        "items": n,
        "single_process_threads": torch.get_num_threads(),
        "single_process_items_per_s": n / t_ref,
    }
    same_items = ref_items
    if torch.get_num_threads() != threads:
        with thread_limit(threads):
            same, t_same = _timed(run_stage, stage, w, runs / f"{stage}-single-{threads}t.h5")
        same_items = store_items(same)
        res[f"single_process_{threads}thread_items_per_s"] = n / t_same
    rows = {"items_per_s": [], "items_per_s_with_startup": [], "startup_s": [], "same": []}
    rows.update(same_as_default_threads=[], max_abs_diff_default_threads=[])
    for k in workers:
        out, t = _timed(run_stage, stage, w, runs / f"{stage}-w{k}.h5", k)
        items, startup = store_items(out), parallel.last_run["startup_s"]
        rows["items_per_s"].append(n / max(t - startup, 1e-9))
        rows["items_per_s_with_startup"].append(n / t)
        rows["startup_s"].append(startup)
        rows["same"].append(not item_differences(items, same_items, complete=True))
        rows["same_as_default_threads"].append(not item_differences(items, ref_items, True))
        rows["max_abs_diff_default_threads"].append(_max_abs_diff(items, ref_items))
    res.update(workers=workers, **rows, identical=all(rows["same"]))
    base = res.get(f"single_process_{threads}thread_items_per_s", res["single_process_items_per_s"])
    res["speedup_vs_single_process"] = [
        r / res["single_process_items_per_s"] for r in rows["items_per_s"]
    ]
    res[f"speedup_vs_single_process_{threads}thread"] = [r / base for r in rows["items_per_s"]]
    return res


# --------------------------------------------------------------------------------------------
# The driver's ceiling: instant workers, and the shard alternative
# --------------------------------------------------------------------------------------------


class ReplayWorker:
    """An instant worker (a no-op matcher / extractor / detector): every name of a chunk gets
    the datasets of one real item of the stage, so the driver's share is all that is left."""

    def __init__(self, datasets: dict, attrs: dict, device: str):
        self.datasets, self.attrs = datasets, attrs

    def __call__(self, names: list[str]) -> dict:
        """Store items (name, the template's datasets, its attributes)."""
        return {"items": [(n, self.datasets, self.attrs) for n in names], "bad": []}


def _template(path: Path) -> tuple[dict, dict]:
    """The item of median size of a store (its datasets and attributes)."""
    items = store_items(path)
    names = sorted(items, key=lambda n: sum(v.nbytes for v in items[n][0].values()))
    data, attrs = items[names[len(names) // 2]]
    return data, {k: v for k, v in attrs.items() if isinstance(v, (str, int, float))}


def _ingest_names(kind: str, n: int) -> list[str]:
    """n item names shaped like the stage's: pair keys grouped by query, or image names."""
    if kind == "matches":
        return [f"ingest-q{i // 50:05d}.png/ingest-db{i:07d}.png" for i in range(n)]
    return [f"ingest/{i:07d}.png" for i in range(n)]


def measure_ingest(
    kind: str, template: Path, n: int, opts: parallel.RayOptions, out: Path
) -> float:
    """Items per second the driver writes into one store (journal + commits, all of them
    included) when its workers return a copy of a real item instantly."""
    import functools

    data, attrs = _template(template)
    factory = functools.partial(ReplayWorker, data, attrs)
    names = _ingest_names(kind, n)
    t = time.perf_counter()
    with StoreWriter(out, kind, {"benchmark": "ingest"}, overwrite=True) as writer:
        parallel.run_chunks(factory, names, opts, lambda r: writer.write_many(r["items"]))
        startup = parallel.last_run["startup_s"]
    return n / (time.perf_counter() - t - startup)


def measure_shard_merge(kind: str, template: Path, n: int, out_dir: Path) -> float:
    """Items per second of the serial step of the other design: worker shards (written
    untimed, as each worker would write its own store) merged into one store atomically:
    copy of the main file, HDF5's own object copy (H5Ocopy) of every shard group, rename."""
    import h5py
    from h5py import h5o, h5p

    data, attrs = _template(template)
    names = _ingest_names(kind, n)
    shards = [out_dir / f"shard-{kind}-{k}.h5" for k in (0, 1)]
    for k, shard in enumerate(shards):
        with StoreWriter(shard, kind, {"benchmark": "shard"}, overwrite=True) as w:
            w.write_many((name, data, attrs) for name in names[k::2])
    main = out_dir / f"merged-{kind}.h5"
    with StoreWriter(main, kind, {"benchmark": "merged"}, overwrite=True):
        pass
    lcpl = h5p.create(h5p.LINK_CREATE)
    lcpl.set_create_intermediate_group(True)
    t = time.perf_counter()
    tmp = main.with_suffix(".tmp")
    shutil.copyfile(main, tmp)
    with h5py.File(tmp, "a") as dst:
        for k, shard in enumerate(shards):
            with h5py.File(shard, "r") as src:
                for name in names[k::2]:
                    h5o.copy(src.id, name.encode(), dst.id, name.encode(), lcpl=lcpl)
    fd = os.open(tmp, os.O_RDONLY)
    os.fsync(fd)
    os.close(fd)
    os.replace(tmp, main)
    return n / (time.perf_counter() - t)


def measure_driver(work: Path, refs: dict, n_items: int, chunks: list[int], workers: int) -> dict:
    """Ingest ceilings per item shape and chunk size, and the shard merge rate."""
    out = work / "ingest"
    out.mkdir(exist_ok=True)
    pair_chunks = chunks or [match_features.DEFAULT_CHUNK_PAIRS]
    shapes = {  # (store kind, a store holding real items of that shape, items, chunk sizes)
        "matches-ogul": ("matches", refs.get("match"), n_items, pair_chunks),
        "matches-nn": ("matches", refs.get("match-nn"), n_items, pair_chunks),
        "objects": ("objects", refs.get("detect"), n_items // 2, [1, 16]),
        "features": ("features", refs.get("extract"), max(n_items // 20, 50), [4, 16]),
    }
    res: dict[str, Any] = {"ingest": {}, "shard_merge": {}}
    for shape, (kind, template, n, shape_chunks) in shapes.items():
        if template is None:
            continue
        rates = {}
        for c in shape_chunks:
            opts = parallel.RayOptions(workers=workers, chunk_size=c)
            rates[c] = measure_ingest(kind, template, n, opts, out / f"ingest-{shape}.h5")
            logger.info("Driver ingest %s, chunk %d: %.0f items/s", shape, c, rates[c])
        res["ingest"][shape] = {"items": n, "items_per_s": rates}
        res["shard_merge"][shape] = measure_shard_merge(kind, template, n, out)
        for p in out.glob("*.h5*"):
            p.unlink()
    return res


# --------------------------------------------------------------------------------------------
# Batching, projection
# --------------------------------------------------------------------------------------------


def measure_batching(w: dict, work: Path, chunks: list[int], workers: int) -> dict:
    """NN matching of every covisible db pair on the workers at several chunk sizes: pairs/s,
    and feature reads per pair (cache misses summed over the workers)."""
    wb = {**w, "pairs_override": w["batch_pairs"]}
    images = len(set(Path(w["batch_pairs"]).read_text().split()))
    out: dict[str, Any] = {"workers": workers, "stage": "match-nn", "images": images, "chunks": {}}
    for c in chunks:
        path = work / "runs" / f"batch-c{c}.h5"
        _, t = _timed(run_stage, "match-nn", wb, path, workers, {"chunk_size": c})
        last = parallel.last_run
        reads = sum(s.get("feature_reads", 0) for s in last["worker_stats"].values())
        out["chunks"][c] = {
            "pairs": last["items"],
            "items_per_s": last["items"] / max(t - last["startup_s"], 1e-9),
            "feature_reads_per_pair": reads / max(last["items"], 1),
        }
    return out


def _ceiling_for(stage: str, driver: dict) -> float | None:
    shape = {"extract": "features", "detect": "objects", "match": "matches-ogul"}.get(stage)
    shape = shape or "matches-nn"
    rates = driver["ingest"].get(shape, {}).get("items_per_s", {})
    return max(rates.values()) if rates else None


def projection(stages: dict, driver: dict) -> dict:
    """Aachen Day-Night: CPU-hours and wall hours on N workers, per stage and for the whole
    extract + detect + match (OGuL), from the measured per-item costs and the issue's."""
    images = AACHEN["db_images"] + AACHEN["query_images"]
    pairs = AACHEN["query_pairs"] + AACHEN["db_pairs"]
    counts = {"extract": images, "detect": images, "match": pairs, "match-nn": pairs}
    out: dict[str, Any] = {
        "workload": {**AACHEN, "images": images, "pairs": pairs},
        "formula": "CPU-hours = n*t/3600; wall(N) = max(n*t/N, n/R) per stage (t: worker-"
        "seconds per item, R: the driver's ingest ceiling for the stage's items); the driver "
        "binds beyond N* = R*t workers",
    }
    for source in ("measured", "issue"):
        per: dict[str, Any] = {}
        for stage, n in counts.items():
            r1 = stages.get(stage, {}).get("items_per_s", [None])[0]
            t = (1.0 / r1 if r1 else None) if source == "measured" else ISSUE_COSTS.get(stage)
            ceiling = _ceiling_for(stage, driver)
            if t is None or ceiling is None:
                continue
            per[stage] = {
                "seconds_per_item": t,
                "driver_ceiling_items_per_s": ceiling,
                "cpu_hours": n * t / 3600,
                "driver_binds_beyond_workers": ceiling * t,
                "wall_hours": {k: max(n * t / k, n / ceiling) / 3600 for k in PROJECTION_WORKERS},
            }
        pipeline = [s for s in ("extract", "detect", "match") if s in per]
        if pipeline:
            per["extract+detect+match"] = {
                "cpu_hours": sum(per[s]["cpu_hours"] for s in pipeline),
                "wall_hours": {
                    k: sum(per[s]["wall_hours"][k] for s in pipeline) for k in PROJECTION_WORKERS
                },
                "stages": pipeline,
            }
        out[source] = per
    return out


# --------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------


def _summary(res: dict) -> str:
    """The figures as lines of text."""
    lines = [f"machine: {res['machine']}"]
    for stage, r in res["stages"].items():
        lines.append(
            f"{stage}: {r['items']} items; single process {r['single_process_items_per_s']:.2f}/s "
            f"({r['single_process_threads']} threads); workers {r['workers']}: "
            + ", ".join(f"{v:.2f}/s" for v in r["items_per_s"])
            + f"; identical {r['identical']}"
        )
    lines.append(f"driver ingest ceiling: {res['driver_ingest_items_per_s']:.0f} items/s")
    for shape, v in res["driver"]["ingest"].items():
        rates = ", ".join(f"chunk {c}: {r:.0f}/s" for c, r in v["items_per_s"].items())
        merge = res["driver"]["shard_merge"][shape]
        lines.append(f"  {shape}: {rates}; shard merge {merge:.0f}/s")
    for c, v in res.get("batching", {}).get("chunks", {}).items():
        lines.append(
            f"batching chunk {c}: {v['items_per_s']:.2f} pairs/s, "
            f"{v['feature_reads_per_pair']:.2f} feature reads per pair"
        )
    for source in ("measured", "issue"):
        total = res["projection"].get(source, {}).get("extract+detect+match")
        if total:
            wall = ", ".join(f"{k}: {h:.2f} h" for k, h in total["wall_hours"].items())
            lines.append(
                f"Aachen ({source} costs, {'+'.join(total['stages'])}): "
                f"{total['cpu_hours']:.1f} CPU-hours; wall on N workers {wall}"
            )
    return "\n".join(lines)


def main(
    out: Path,
    workers: list[int],
    stages: list[str],
    work: Path,
    sizes: dict,
    chunks: list[int],
    threads: int = 1,
) -> dict:
    """Run the scale benchmark; writes and returns the JSON report."""
    bad = sorted(set(stages) - set(STAGES))
    if bad:
        raise ValueError(f"Unknown stages {bad}; expected some of {list(STAGES)}")
    work.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    w = make_workload(work, sizes["extract_images"], sizes["detect_images"], sizes["neighbours"])
    res: dict[str, Any] = {"stages": {}}
    opts = parallel.RayOptions(workers=max(workers), threads_per_worker=threads)
    refs: dict[str, Path] = {}
    with parallel.ray_session(opts):
        for stage in stages:
            logger.info("Scale benchmark: stage %s", stage)
            res["stages"][stage] = measure_stage(stage, w, work, workers, threads)
            refs[stage] = work / "runs" / f"{stage}-single.h5"
        driver = measure_driver(work, refs, sizes["ingest_items"], chunks, max(workers))
        if chunks:
            res["batching"] = measure_batching(w, work, chunks, max(workers))
    rates = driver["ingest"].get("matches-ogul") or next(iter(driver["ingest"].values()), {})
    rates = rates.get("items_per_s", {0: 0.0})  # at the match stage's default chunk size
    res["driver_ingest_items_per_s"] = rates.get(
        match_features.DEFAULT_CHUNK_PAIRS, max(rates.values())
    )
    res["driver"] = driver
    res["projection"] = projection(res["stages"], driver)
    res["machine"] = {
        "cpus": os.cpu_count(),
        "load_before": [round(x, 2) for x in load0],
        "load_after": [round(x, 2) for x in os.getloadavg()],
        "torch_threads": torch.get_num_threads(),
        "worker_threads": threads,
    }
    res["workload"] = {k: str(v) for k, v in w.items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2, default=str))
    print(_summary(res))
    return res


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def cli(argv: list[str] | None = None) -> dict:
    """ogul benchmark scale --out scale.json [--workers 1,2] [--stage extract,detect,match]."""
    p = argparse.ArgumentParser(prog="ogul benchmark scale", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--workers", default="1,2", help="worker counts, comma-separated")
    p.add_argument("--stage", default="extract,detect,match", help=f"some of {','.join(STAGES)}")
    p.add_argument("--work", type=Path, default=None, help="workload folder (default: beside out)")
    p.add_argument("--extract-images", type=int, default=24)
    p.add_argument("--detect-images", type=int, default=16, help="their pairs are matched")
    p.add_argument("--neighbours", type=int, default=4, help="pairs per image along the street")
    p.add_argument("--ingest-items", type=int, default=4000, help="items of the ingest ceiling")
    p.add_argument("--chunk-sizes", default="1,4,16,64", help="'' skips the batching runs")
    p.add_argument(
        "--threads", type=int, default=1, help="threads per worker (torch, OpenCV, BLAS each)"
    )
    a = p.parse_args(argv)
    workers = _ints(a.workers)
    if not workers or min(workers) < 1:
        p.error("--workers: worker counts >= 1, e.g. 1,2")
    sizes = {
        "extract_images": a.extract_images,
        "detect_images": a.detect_images,
        "neighbours": a.neighbours,
        "ingest_items": a.ingest_items,
    }
    work = a.work or a.out.parent / f"{a.out.stem}-work"
    stages = [s for s in a.stage.split(",") if s]
    return main(a.out, workers, stages, work, sizes, _ints(a.chunk_sizes), a.threads)
