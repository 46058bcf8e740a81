"""Faults: kill -9 of extract / detect / match at random moments, readers, two writers, bad input.

``ogul benchmark faults --kills N --out faults.json`` prints and writes: kills, unreadable
stores, resumed results that differ from an uninterrupted run, bad inputs tried and how each
was handled, and crashes (tracebacks). ``tests/test_faults.py`` runs the same harness with
fewer kills.

A kill chain: a stage runs on a fresh store and is killed (SIGKILL) at a random moment of the
rest of its run; after each kill the store is checked (the main file opens with plain h5py,
every item there and in the journal equals the reference item) and the stage is started again,
until a run completes; the final store must equal an uninterrupted run item by item. Children
are forked from a preloaded fork server (``--mode fork``, fast) or started as
``python -m ogul_hloc.cli`` processes (``--mode exec``); both are real processes killed with
SIGKILL.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import functools
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

from ..utils.io import StoreReader, StoreWriter
from ..utils.store import COMMIT_BYTES_ENV, COMMIT_FRACTION_ENV, WAIT_ENV, journal_path, lock_path

STAGES = ("extract", "detect", "match")
# children run from the folder that holds this package, so they import this very code
CODE_ROOT = str(Path(__file__).resolve().parents[2])
PRELOAD = ["ogul_hloc.extract_features", "ogul_hloc.match_features"]
PRELOAD += ["ogul_hloc.detect_objects"]
# small commits, so that kills land in commits as well as between them
COMMIT_BYTES = 64 << 10
EVERY_WRITE = {COMMIT_BYTES_ENV: "1", COMMIT_FRACTION_ENV: "0"}  # a commit after each write


# --------------------------------------------------------------------------------------------
# Input
# --------------------------------------------------------------------------------------------


def make_input(work: Path, copies: int = 3, detect_images: int | None = None) -> dict[str, Any]:
    """The tiny synthetic city's images (copied ``copies`` times for extraction), pairs, paths."""
    from ..synth import generate_city, tiny_conf

    work = Path(work)
    city = work / "city"
    if not (city / "images").is_dir():
        generate_city(city, copy.deepcopy(tiny_conf))
    names = sorted(p.relative_to(city / "images").as_posix() for p in city.rglob("*.png"))
    names = [n for n in names if (city / "images" / n).is_file()]
    extract_dir = work / "images-extract"
    if not extract_dir.is_dir():
        for c in range(copies):
            for n in names:
                dst = extract_dir / f"c{c}" / n
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(city / "images" / n, dst)
    detect_dir = city / "images"
    if detect_images is not None:
        detect_dir = work / "images-detect"
        if not detect_dir.is_dir():
            for n in names[:detect_images]:
                dst = detect_dir / n
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(city / "images" / n, dst)
    return {"city": city, "extract_images": extract_dir, "detect_images": detect_dir}


def stage_argv(stage: str, inputs: dict[str, Any], out: Path) -> list[str]:
    """The ``ogul`` command line of one stage writing to out ('store': the synthetic writer)."""
    if stage == "store":
        return ["@store", str(out), str(inputs.get("store_items", 300))]
    if stage == "extract":
        return ["extract", "--images", str(inputs["extract_images"]), "--out", str(out)]
    if stage == "detect":
        images = str(inputs["detect_images"])
        conf = inputs.get("detect_conf", "windownet-raw")
        return ["detect", "--images", images, "--out", str(out), "--conf", conf]
    args = ["match", "--pairs", str(inputs["pairs"]), "--features", str(inputs["features"])]
    args += ["--out", str(out), "--conf", inputs.get("match_conf", "NN-mutual")]
    if inputs.get("objects") is not None:
        args += ["--objects", str(inputs["objects"])]
    return args


# --------------------------------------------------------------------------------------------
# Children
# --------------------------------------------------------------------------------------------


def _child(argv: list[str], log: str, env: dict[str, str]) -> None:
    """Body of a forked child: run ``ogul ARGV`` with output to log, exit with its status.

    The status also goes to ``LOG.rc`` (a child killed with SIGKILL writes none).
    """
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.environ.update(env)
    code = 1
    try:
        if argv[0] == "@store":
            code = synthetic_writer(argv[1], int(argv[2]))
        else:
            code = _OGUL_MAIN(argv)
    except BaseException:
        import traceback

        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        Path(f"{log}.rc").write_text(str(code))
        os._exit(code)


def synthetic_item(i: int) -> tuple[str, dict[str, np.ndarray], dict[str, str]]:
    """One deterministic match-like item (4096 matches) of the commit-heavy writer."""
    rng = np.random.default_rng(i)
    data = {
        "matches0": rng.integers(-1, 4000, 4096).astype(np.int32),
        "matching_scores0": rng.random(4096).astype(np.float16),
    }
    name0, name1 = f"q/{i // 20:03d}.png", f"db/{i:05d}.png"
    return f"q-{i // 20:03d}.png/db-{i:05d}.png", data, {"name0": name0, "name1": name1}


def synthetic_writer(path: str, n: int) -> int:
    """Write n synthetic items through StoreWriter (one per call), resuming what is there."""
    from ..utils.store import StoreWriter

    with StoreWriter(path, "matches", {"conf": {"synthetic": n}}) as w:
        done = w.done()
        for i in range(n):
            name, data, attrs = synthetic_item(i)
            if name not in done:
                w.write(name, data, attrs)
    return 0


_OGUL_MAIN: Callable[[list[str]], int] | None = None


def serve(ogul_main: Callable[[list[str]], int]) -> None:
    """The fork server: preload the stages, then fork one child per request line on stdin.

    ``ogul_main``: the ``ogul`` entry point (handed over by the server's command line, so that
    this module, below the CLI, does not import it).
    """
    import importlib
    import signal

    global _OGUL_MAIN
    _OGUL_MAIN = ogul_main
    for module in PRELOAD:
        importlib.import_module(module)
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # children are reaped by the kernel
    for line in sys.stdin:
        req = json.loads(line)
        pid = os.fork()
        if pid == 0:
            try:
                _child(req["argv"], req["log"], req["env"])
            finally:
                os._exit(1)  # a child never returns to this loop
        sys.stdout.write(f"{pid}\n")
        sys.stdout.flush()


class Runner:
    """Starts ``ogul`` children: forked from a preloaded server, or ``python -m ogul_hloc.cli``.

    Both are real processes of this Python (``sys.executable``, this environment's PYTHONPATH),
    killed with SIGKILL.
    """

    def __init__(self, mode: str = "fork", env: dict[str, str] | None = None):
        if mode not in ("fork", "exec"):
            raise ValueError(f"Unknown mode {mode!r}; expected fork or exec")
        self.mode = mode
        self.env = {COMMIT_BYTES_ENV: str(COMMIT_BYTES), COMMIT_FRACTION_ENV: "0.25"}
        self.env.update(env or {})
        self.server = None
        if mode == "fork":
            code = "from ogul_hloc.benchmarks.faults import serve; import ogul_hloc.cli as c; "
            code += "serve(c.main)"
            self.server = subprocess.Popen(
                [sys.executable, "-c", code],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                env=dict(os.environ),
                cwd=CODE_ROOT,
                text=True,
            )

    def start(self, argv: list[str], log: Path, env: dict[str, str] | None = None) -> Any:
        """A started child (``poll()``, ``kill()``, ``wait()``) running ``ogul ARGV``."""
        env = {**self.env, **(env or {})}
        with contextlib.suppress(FileNotFoundError):
            Path(f"{log}.rc").unlink()
        if self.mode == "exec":
            cmd = [sys.executable, "-m", "ogul_hloc.cli", *argv]
            with open(log, "wb") as f:
                return subprocess.Popen(
                    cmd,
                    stdout=f,
                    stderr=subprocess.STDOUT,
                    env={**os.environ, **env},
                    cwd=CODE_ROOT,
                )
        req = {"argv": [str(a) for a in argv], "log": str(log), "env": env}
        self.server.stdin.write(json.dumps(req) + "\n")
        self.server.stdin.flush()
        return _Forked(int(self.server.stdout.readline()), Path(f"{log}.rc"))

    def close(self) -> None:
        """Stop the fork server."""
        if self.server is not None:
            self.server.stdin.close()
            self.server.wait()
            self.server = None

    def __enter__(self) -> Runner:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Forked:
    """A child of the fork server with Popen's poll / kill / wait (status -9 when killed)."""

    def __init__(self, pid: int, rc_file: Path):
        self.pid, self.rc_file = pid, rc_file

    def poll(self) -> int | None:
        try:
            os.kill(self.pid, 0)
            return None
        except ProcessLookupError:
            pass
        try:
            return int(self.rc_file.read_text())
        except (FileNotFoundError, ValueError):
            return -9

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, 9)

    def wait(self) -> int:
        while (rc := self.poll()) is None:
            time.sleep(0.005)
        return rc


# --------------------------------------------------------------------------------------------
# Store contents
# --------------------------------------------------------------------------------------------


def _item(grp: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    data = {k: np.asarray(grp[k][()]) for k in grp.keys() if not isinstance(grp[k], h5py.Group)}
    attrs = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in grp.attrs.items()}
    return data, attrs


def store_items(path: Path) -> dict[str, tuple[dict, dict]]:
    """Every complete item of a store (main file + journal): name -> (datasets, attrs)."""
    with StoreReader(path) as r:
        return {name: _item(r[name]) for name in sorted(r.names())}


def main_file_items(path: Path) -> dict[str, tuple[dict, dict]]:
    """The items of the main file as plain h5py (hloc) sees them."""
    out: dict[str, tuple[dict, dict]] = {}
    with h5py.File(str(path), "r") as f:
        names: set[str] = set()
        f.visititems(
            lambda n, o: names.add(n.rsplit("/", 1)[0]) if isinstance(o, h5py.Dataset) else None
        )
        for name in sorted(names):
            out[name] = _item(f[name])
    return out


def item_differences(items: dict, reference: dict, complete: bool) -> list[str]:
    """Names of items that differ from the reference (and, if complete, missing or extra)."""
    bad = []
    for name, (data, attrs) in items.items():
        ref = reference.get(name)
        if ref is None:
            bad.append(f"{name} (not in the reference)")
            continue
        same = set(data) == set(ref[0]) and attrs == ref[1]
        same = same and all(
            data[k].dtype == ref[0][k].dtype
            and data[k].shape == ref[0][k].shape
            and np.array_equal(data[k], ref[0][k], equal_nan=data[k].dtype.kind == "f")
            for k in data
        )
        if not same:
            bad.append(f"{name} (differs)")
    if complete:
        bad += [f"{n} (missing)" for n in reference if n not in items]
    return bad


# --------------------------------------------------------------------------------------------
# Kill chains
# --------------------------------------------------------------------------------------------


def _run_to_end(
    runner: Runner, argv: list[str], store: Path, log: Path, env: dict | None = None
) -> tuple[int, float]:
    """Run a child uninterrupted: (exit status, seconds from taking the store's lock to exit)."""
    p = runner.start(argv, log, env)
    t0 = _wait_for_lock(p, store)
    rc = p.wait()
    return rc, time.monotonic() - t0


def _wait_for_lock(p: Any, store: Path) -> float:
    """When the child took the store's lock (or exited)."""
    lock = lock_path(store)
    while p.poll() is None and not lock.exists():
        time.sleep(0.005)
    return time.monotonic()


def reference_run(runner: Runner, stage: str, inputs: dict, work: Path) -> dict:
    """An uninterrupted run of a stage: its items and its duration (lock to exit)."""
    out = work / f"ref-{stage}.h5"
    for p in (out, journal_path(out)):
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
    env = EVERY_WRITE if stage == "store" else None
    argv = stage_argv(stage, inputs, out)
    rc, seconds = _run_to_end(runner, argv, out, work / f"ref-{stage}.log", env)
    if rc != 0:
        raise RuntimeError(
            f"Reference {stage} run failed: {(work / f'ref-{stage}.log').read_text()[-2000:]}"
        )
    return {"path": out, "items": store_items(out), "seconds": seconds}


def check_after_kill(store: Path, reference: dict) -> dict:
    """Whether a killed writer's store is readable, and items that differ from the reference."""
    out = {"readable": True, "error": None, "differs": [], "items": 0}
    if not store.exists():
        return {**out, "no_store_yet": True}
    try:
        main = main_file_items(store)
        items = store_items(store)
    except Exception as e:  # any failure to read counts: that is what this measures
        return {**out, "readable": False, "error": f"{type(e).__name__}: {e}"}
    out["differs"] = item_differences(main, reference["items"], False)
    out["differs"] += item_differences(items, reference["items"], False)
    out["items"] = len(items)
    out["in_commit"] = any(store.parent.glob(f"{store.name}.tmp.*"))
    out["journal"] = journal_path(store).exists()
    return out


def kill_chain(
    runner: Runner,
    stage: str,
    inputs: dict,
    work: Path,
    reference: dict,
    rng: random.Random,
    max_kills: int,
    tag: str = "",
) -> dict:
    """Kill a stage at random moments until it completes (or max_kills); check every step."""
    store = work / f"chain-{stage}{tag}.h5"
    for p in work.glob(f"{store.name}*"):
        p.unlink()
    argv = stage_argv(stage, inputs, store)
    total = max(len(reference["items"]), 1)
    res = {"kills": 0, "unreadable": 0, "failed_resumes": 0, "differs": 0, "in_commit": 0}
    res.update({"errors": [], "crashes": []})
    for step in range(max_kills + 1):
        log = work / f"chain-{stage}{tag}-{step}.log"
        # every other child commits after each write, so that kills land in commits too
        every = step % 2 or stage == "store"
        p = runner.start(argv, log, EVERY_WRITE if every else None)
        _wait_for_lock(p, store)
        done = 0 if not store.exists() else _count(store)
        remaining = reference["seconds"] * max(1.0 - done / total, 0.05)
        deadline = time.monotonic() + rng.uniform(0.0, min(1.1 * remaining, 8.0))
        killed = step < max_kills and _sleep_until(p, deadline)
        if killed:
            p.kill()
        rc = p.wait()
        if not killed:
            if rc != 0:
                res["failed_resumes"] += 1
                res["crashes"].append(log.read_text()[-2000:])
            break
        res["kills"] += 1
        check = check_after_kill(store, reference)
        res["unreadable"] += not check["readable"]
        res["in_commit"] += bool(check.get("in_commit"))
        if not check["readable"]:
            res["errors"].append(check["error"])
        if check["differs"]:
            res["differs"] += 1
            res["errors"].append(f"after kill {step}: {check['differs'][:3]}")
    final = store_items(store) if store.exists() else {}
    diff = item_differences(final, reference["items"], True)
    leftovers = sorted(p.name for p in work.glob(f"{store.name}.*"))
    res.update(final_differs=bool(diff), final_diff=diff[:5], leftovers=leftovers)
    return res


def _count(store: Path) -> int:
    try:
        with StoreReader(store) as r:
            return len(r.names())
    except Exception:
        return 0


def _sleep_until(p: Any, deadline: float) -> bool:
    """Wait until the deadline; False if the child exited before it."""
    while time.monotonic() < deadline:
        if p.poll() is not None:
            return False
        time.sleep(0.002)
    return p.poll() is None


def run_kills(
    runner: Runner,
    stage: str,
    inputs: dict,
    work: Path,
    kills: int,
    seed: int = 0,
    reference: dict | None = None,
) -> dict:
    """``kills`` kills of one stage in as many chains as it takes; totals and per-chain errors.

    ``reference``: an uninterrupted run (``reference_run``), made here when not given.
    """
    work.mkdir(parents=True, exist_ok=True)
    rng = random.Random(f"{seed}-{stage}")
    if reference is None:
        reference = reference_run(runner, stage, inputs, work)
    tot = {"kills": 0, "chains": 0, "unreadable": 0, "resumed_different": 0, "in_commit": 0}
    tot.update({"differs_after_kill": 0, "failed_resumes": 0, "errors": [], "crashes": []})
    tot["reference_items"] = len(reference["items"])
    tot["reference_seconds"] = round(reference["seconds"], 2)
    while tot["kills"] < kills:
        r = kill_chain(runner, stage, inputs, work, reference, rng, kills - tot["kills"])
        tot["chains"] += 1
        for k in ("kills", "unreadable", "in_commit", "failed_resumes"):
            tot[k] += r[k]
        tot["differs_after_kill"] += r["differs"]
        tot["resumed_different"] += r["final_differs"] or bool(r["leftovers"])
        tot["errors"] += r["errors"] + [f"final: {d}" for d in r["final_diff"]]
        tot["errors"] += [f"left over: {n}" for n in r["leftovers"]]
        tot["crashes"] += r["crashes"]
    return tot


def prepare_match_inputs(runner: Runner, inputs: dict, work: Path, conf: str = "NN-mutual") -> dict:
    """Features of the city (one uninterrupted extraction) and exhaustive pairs for match."""
    from ..pairs_from_exhaustive import main as exhaustive

    feats = work / "match-features.h5"
    if not feats.exists():
        city = {"extract_images": inputs["city"] / "images"}
        rc, _ = _run_to_end(runner, stage_argv("extract", city, feats), feats, work / "mf.log")
        if rc != 0:
            raise RuntimeError((work / "mf.log").read_text()[-2000:])
    pairs = work / "match-pairs.txt"
    if not pairs.exists():
        with contextlib.redirect_stderr(None):
            exhaustive(pairs, features=feats)
    return {**inputs, "features": feats, "pairs": pairs, "match_conf": conf}


# --------------------------------------------------------------------------------------------
# A reader during a write, two writers
# --------------------------------------------------------------------------------------------


def reader_during_write(runner: Runner, inputs: dict, work: Path, reference: dict) -> dict:
    """Poll a store (our reader and plain h5py) while match writes it; errors on either side."""
    store = work / "polled.h5"
    for p in work.glob(f"{store.name}*"):
        p.unlink()
    # a commit after every write: more states to read, and a write that lasts, however fast
    p = runner.start(stage_argv("match", inputs, store), work / "polled.log", EVERY_WRITE)
    polls, errors, differs, seen = 0, [], 0, set()
    while p.poll() is None or polls == 0:
        if store.exists():
            try:
                items = store_items(store)
                hloc_view = main_file_items(store)
                differs += bool(item_differences(items, reference["items"], False))
                differs += bool(item_differences(hloc_view, reference["items"], False))
                seen.add(len(items))
                polls += 1
            except Exception as e:
                errors.append(f"{type(e).__name__}: {e}")
        time.sleep(0.01)
    rc = p.wait()
    final = item_differences(store_items(store), reference["items"], True)
    return {
        "writer_status": rc,
        "polls": polls,
        "distinct_sizes_seen": len(seen),
        "reader_errors": errors[:5],
        "polls_with_wrong_items": differs,
        "final_differs": bool(final),
    }


def two_writers(runner: Runner, inputs: dict, work: Path, reference: dict) -> dict:
    """Two match runs on one store at once: one waits or is refused; the store stays right."""
    out = {}
    for wait in ("0", "120"):
        store = work / f"two-{wait}.h5"
        for p in work.glob(f"{store.name}*"):
            p.unlink()
        argv = stage_argv("match", inputs, store)
        first = runner.start(argv, work / f"two-{wait}-a.log", {WAIT_ENV: wait})
        _wait_for_lock(first, store)
        # the first is stopped while it holds the lock, so that the second meets a writer in
        # the middle of its run however fast matching is (a stopped writer keeps its lock)
        held = first.poll() is None
        if held:
            os.kill(first.pid, signal.SIGSTOP)
        try:
            second = runner.start(argv, work / f"two-{wait}-b.log", {WAIT_ENV: wait})
            if wait != "0":  # the second waits for the lock: let the first finish meanwhile
                time.sleep(1.0)
                _resume(first, held)
            rc_second = second.wait()
        finally:  # never leave the first stopped
            _resume(first, held)
        rcs = [rc_second, first.wait()]
        msg = (work / f"two-{wait}-b.log").read_text().strip().splitlines()
        final = item_differences(store_items(store), reference["items"], True)
        out[f"wait_{wait}s"] = {
            "statuses": rcs,
            "second_message": msg[-1] if msg else "",
            "final_differs": bool(final),
            "first_held_the_lock": held,
        }
    out["lock_held_wait_0s"] = _writer_while_locked(runner, inputs, work, reference)
    return out


def _resume(p: Any, stopped: bool) -> None:
    """Let a child stopped with SIGSTOP go on (running or gone already: nothing changes)."""
    if stopped:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p.pid, signal.SIGCONT)


def _writer_while_locked(runner: Runner, inputs: dict, work: Path, reference: dict) -> dict:
    """A match run while this process holds the store's lock (the other writer, however fast
    the child starts): refused at once, nothing written; then a run completes it."""
    from ..utils.store import StoreLock

    store = work / "locked.h5"
    for p in work.glob(f"{store.name}*"):
        p.unlink()
    argv = stage_argv("match", inputs, store)
    lock = StoreLock(store, 0.0)
    lock.acquire()
    try:
        rc = runner.start(argv, work / "locked.log", {WAIT_ENV: "0"}).wait()
    finally:
        lock.release()
    msg = (work / "locked.log").read_text().strip().splitlines()
    written = store.exists()
    rc2 = runner.start(argv, work / "locked-2.log").wait()
    final = item_differences(store_items(store), reference["items"], True)
    return {
        "statuses": [rc, rc2],
        "second_message": msg[-1] if msg else "",
        "written_while_locked": written,
        "final_differs": bool(final),
    }


# --------------------------------------------------------------------------------------------
# Bad inputs
# --------------------------------------------------------------------------------------------


def _feats(n: int, d: int = 16, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    desc = rng.normal(size=(d, n)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=0, keepdims=True)
    return {
        "keypoints": rng.uniform(0, 100, (n, 2)).astype(np.float32),
        "descriptors": desc,
        "scores": np.ones(n, np.float32),
        "image_size": np.array([100, 100]),
    }


def _h5(path: Path, groups: dict[str, dict[str, np.ndarray]]) -> Path:
    """A hand-made store (plain h5py, as another tool would write it)."""
    with h5py.File(str(path), "w") as f:
        for name, data in groups.items():
            g = f.create_group(name)
            for k, v in data.items():
                g.create_dataset(k, data=v)
    return path


def _pairs(path: Path, pairs: list[tuple[str, str]]) -> Path:
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return path


def _image_dir(work: Path, names: list[str], src: Path) -> Path:
    d = work / "images"
    for n in names:
        (d / n).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, d / n)
    return d


def _objects_store(work: Path, mutate: Callable[[Any], None]) -> Path:
    """An objects store of two images (3 boxes each) written by our writer, then mutated."""
    from ..utils.io import objects_item, write_group

    path = work / "objects.h5"
    rng = np.random.default_rng(0)
    for name in ("a.png", "b.png"):
        boxes = np.array([[[x, 10], [x + 20, 10], [x + 20, 40], [x, 40]] for x in (5, 40, 75)])
        desc = rng.normal(size=(8, 3)).astype(np.float32)
        data, attrs = objects_item(name, boxes, np.ones(3), np.ones(3, np.uint8), desc)
        write_group(path, name, data, attrs)
    with h5py.File(str(path), "a") as f:
        mutate(f)
    return path


def _stored(path: Path, name: str, key: str) -> np.ndarray:
    with StoreReader(path) as r:
        return np.asarray(r[name][key][()])


def _case_dirs(work: Path, name: str) -> Path:
    d = work / "bad" / name
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    return d


CASES: dict[str, Callable[[Path, Path], dict]] = {}


def _case(fn: Callable[[Path, Path], dict]) -> Callable[[Path, Path], dict]:
    """Register a bad-input case under its name ('_case_a_b' -> 'a-b')."""
    CASES[fn.__name__.removeprefix("_case_").replace("_", "-")] = fn
    return fn


def bad_input_cases(city_image: Path | None) -> dict[str, Callable[[Path], dict]]:
    """Each case: a function of a fresh folder returning ``{"argv": [...], "expect": [...]}``.

    Nothing is read or written before a case runs. ``expect``: strings the one-line error must
    hold (status 2), or ``"ok"`` with a ``check`` function for documented handling (status 0).
    ``city_image``: an image the cases copy.
    """
    return {name: functools.partial(fn, image=city_image) for name, fn in CASES.items()}


@_case
def _case_truncated_jpeg(d: Path, image: Path) -> dict:
    images = _image_dir(d, ["good.png"], image)
    jpeg = cv2.imencode(".jpg", cv2.imread(str(image)))[1].tobytes()
    (images / "cut.jpg").write_bytes(jpeg[: len(jpeg) // 2])
    out = d / "f.h5"
    return {
        "argv": ["extract", "--images", str(images), "--out", str(out)],
        "expect": ["cut.jpg", "truncated"],
        "check": lambda: _names(out) == {"good.png"},
    }


@_case
def _case_corrupt_png(d: Path, image: Path) -> dict:
    images = _image_dir(d, ["good.png"], image)
    (images / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    return {
        "argv": ["extract", "--images", str(images), "--out", str(d / "f.h5")],
        "expect": ["broken.png"],
    }


@_case
def _case_name_with_space(d: Path, image: Path) -> dict:
    images = _image_dir(d, ["a b.png", "c.png"], image)
    return {
        "argv": ["extract", "--images", str(images), "--out", str(d / "f.h5")],
        "expect": ["'a b.png'", "whitespace"],
        "check": lambda: not (d / "f.h5").exists(),
    }


@_case
def _case_dotdot_name(d: Path, image: Path) -> dict:
    images = _image_dir(d, ["a.png"], image)
    shutil.copyfile(image, d / "outside.png")
    (d / "list.txt").write_text("a.png\n../outside.png\n")
    argv = ["extract", "--images", str(images), "--image-list", str(d / "list.txt")]
    return {"argv": argv + ["--out", str(d / "f.h5")], "expect": ["../outside.png", ".."]}


@_case
def _case_absolute_name(d: Path, image: Path) -> dict:
    images = _image_dir(d, ["a.png"], image)
    (d / "list.txt").write_text(f"{(images / 'a.png').resolve()}\n")
    argv = ["extract", "--images", str(images), "--image-list", str(d / "list.txt")]
    return {"argv": argv + ["--out", str(d / "f.h5")], "expect": ["absolute"]}


@_case
def _case_pairs_of_names_with_space(d: Path, image: Path) -> dict:
    feats = _h5(d / "f.h5", {"a b.png": _feats(5), "c.png": _feats(5)})
    out = d / "pairs.txt"
    return {
        "argv": ["pairs-exhaustive", "--output", str(out), "--features", str(feats)],
        "expect": ["a b.png", "whitespace"],
        "check": lambda: not out.exists(),
    }


@_case
def _case_keypoint_descriptor_count(d: Path, image: Path) -> dict:
    bad = _feats(10)
    bad["descriptors"] = bad["descriptors"][:, :7]
    feats = _h5(d / "f.h5", {"a.png": _feats(10, seed=1), "b.png": bad})
    return _match_case(d, feats, [("a.png", "b.png")], ["b.png", "10 keypoints", "7 desc"])


@_case
def _case_nan_keypoints(d: Path, image: Path) -> dict:
    bad = _feats(30, seed=1)
    bad["keypoints"][:4] = np.nan
    feats = _h5(d / "f.h5", {"a.png": bad, "b.png": _feats(30, seed=1)})
    out = d / "m.h5"

    def check() -> bool:
        m0 = _stored(out, "a.png/b.png", "matches0")
        return bool((m0[:4] == -1).all() and (m0[4:] >= 0).sum() > 20)

    return {**_match_case(d, feats, [("a.png", "b.png")], "ok"), "check": check}


@_case
def _case_nan_descriptors(d: Path, image: Path) -> dict:
    bad = _feats(30, seed=2)
    bad["descriptors"][:] = np.nan
    feats = _h5(d / "f.h5", {"a.png": _feats(30), "b.png": bad})
    out = d / "m.h5"
    return {
        **_match_case(d, feats, [("a.png", "b.png")], "ok"),
        "check": lambda: bool((_stored(out, "a.png/b.png", "matches0") == -1).all()),
    }


@_case
def _case_descriptor_dimension(d: Path, image: Path) -> dict:
    feats = _h5(d / "f.h5", {"a.png": _feats(10, 16), "b.png": _feats(10, 32)})
    return _match_case(d, feats, [("a.png", "b.png")], ["(a.png, b.png)", "16", "32"])


def _box_case(d: Path, mutate: Callable[[Any], None], expect: Any) -> dict:
    feats = _h5(d / "f.h5", {"a.png": _feats(40), "b.png": _feats(40, seed=3)})
    objects = _objects_store(d, mutate)
    return _match_case(d, feats, [("a.png", "b.png")], expect, "ogul", objects)


def _set_dataset(name: str, key: str, fn: Callable[[np.ndarray], np.ndarray]) -> Callable:
    def mutate(f: h5py.File) -> None:
        value = fn(f[name][key][()])
        del f[name][key]
        f[name].create_dataset(key, data=value)

    return mutate


@_case
def _case_nan_box_descriptors(d: Path, image: Path) -> dict:
    return _box_case(
        d, _set_dataset("b.png", "box_descriptors", lambda v: v * np.nan), ["b.png", "NaN/Inf"]
    )


@_case
def _case_inf_boxes(d: Path, image: Path) -> dict:
    mutate = _set_dataset("a.png", "boxes", lambda v: np.where(v > 50, np.inf, v))
    return _box_case(d, mutate, ["a.png", "NaN/Inf"])


@_case
def _case_box_descriptor_dimension(d: Path, image: Path) -> dict:
    return _box_case(
        d,
        _set_dataset("b.png", "box_descriptors", lambda v: np.tile(v, (2, 1))),
        ["(a.png, b.png)", "8", "16"],
    )


@_case
def _case_pair_key_collision(d: Path, image: Path) -> dict:
    feats = _h5(
        d / "f.h5",
        {"x/y.png": _feats(9), "x-y.png": _feats(9, seed=1), "z.png": _feats(9, seed=2)},
    )
    pairs = [("x/y.png", "z.png"), ("x-y.png", "z.png")]
    return _match_case(
        d,
        feats,
        pairs,
        ["x/y.png", "x-y.png", "same hloc key"],
        check=lambda: not (d / "m.h5").exists() or _names(d / "m.h5") == set(),
    )


@_case
def _case_pair_key_collision_with_stored(d: Path, image: Path) -> dict:
    from ..match_features import confs, main

    feats = _h5(
        d / "f.h5",
        {"x/y.png": _feats(9), "x-y.png": _feats(9, seed=1), "z.png": _feats(9, seed=2)},
    )
    main(
        confs["NN-mutual"],
        _pairs(d / "p0.txt", [("x/y.png", "z.png")]),
        feats,
        matches=d / "m.h5",
    )
    return _match_case(d, feats, [("x-y.png", "z.png")], ["x-y.png", "x/y.png", "hloc key"])


@_case
def _case_resume_with_another_extract_conf(d: Path, image: Path) -> dict:
    from ..extract_features import confs, main

    images = _image_dir(d, ["a.png", "b.png"], image)
    main(confs["sift"], images, image_list=["a.png"], feature_path=d / "f.h5")
    argv = ["extract", "--images", str(images), "--out", str(d / "f.h5"), "--conf", "sift-8k"]
    return {
        "argv": argv,
        "expect": ["f.h5", "max_num_features"],
        "check": lambda: _names(d / "f.h5") == {"a.png"},
    }


@_case
def _case_resume_with_another_detect_conf(d: Path, image: Path) -> dict:
    from ..detect_objects import confs, main

    images = _image_dir(d, ["a.png", "b.png"], image)
    c = copy.deepcopy(confs["mser-raw"])
    main(c, images, image_list=["a.png"], objects_path=d / "o.h5")
    argv = ["detect", "--images", str(images), "--out", str(d / "o.h5")]
    return {"argv": argv + ["--conf", "windownet-raw"], "expect": ["o.h5", "conf.detector"]}


@_case
def _case_resume_with_another_features_store(d: Path, image: Path) -> dict:
    from ..match_features import confs, main
    from ..utils.io import write_group

    feats = d / "f.h5"
    for name, seed in (("a.png", 0), ("b.png", 1), ("c.png", 2)):
        write_group(feats, name, _feats(20, seed=seed))
    main(
        confs["NN-mutual"],
        _pairs(d / "p0.txt", [("a.png", "b.png")]),
        feats,
        matches=d / "m.h5",
    )
    feats.unlink()  # the same names in a new store
    for name, seed in (("a.png", 5), ("b.png", 6), ("c.png", 7)):
        write_group(feats, name, _feats(20, seed=seed))
    return _match_case(
        d, feats, [("a.png", "b.png"), ("a.png", "c.png")], ["m.h5", "inputs.features"]
    )


@_case
def _case_overwrite_replaces_whole_store(d: Path, image: Path) -> dict:
    from ..match_features import confs, main

    feats = _h5(d / "f.h5", {n: _feats(20, seed=i) for i, n in enumerate("abc")})
    main(
        confs["NN-mutual"],
        _pairs(d / "p0.txt", [("a", "b"), ("a", "c")]),
        feats,
        matches=d / "m.h5",
    )
    case = _match_case(d, feats, [("b", "c")], "ok", "NN-ratio")
    case["argv"].append("--overwrite")
    case["check"] = lambda: _names(d / "m.h5") == {"b/c"}
    return case


@_case
def _case_store_without_fingerprint(d: Path, image: Path) -> dict:
    feats = _h5(d / "f.h5", {"a.png": _feats(10), "b.png": _feats(10, seed=1)})
    _h5(d / "m.h5", {"a.png/b.png": {"matches0": -np.ones(10, np.int32)}})
    return _match_case(d, feats, [("a.png", "b.png")], ["m.h5", "no store fingerprint"])


@_case
def _case_missing_features_file(d: Path, image: Path) -> dict:
    return _match_case(d, d / "nope.h5", [("a.png", "b.png")], ["nope.h5", "does not exist"])


@_case
def _case_corrupt_store(d: Path, image: Path) -> dict:
    (d / "f.h5").write_bytes(b"not an hdf5 file at all")
    return _match_case(d, d / "f.h5", [("a.png", "b.png")], ["f.h5", "Not an HDF5"])


@_case
def _case_truncated_store(d: Path, image: Path) -> dict:
    feats = _h5(d / "f.h5", {"a.png": _feats(500), "b.png": _feats(500, seed=1)})
    raw = feats.read_bytes()
    feats.write_bytes(raw[: len(raw) // 2])
    return _match_case(d, feats, [("a.png", "b.png")], ["f.h5"])


@_case
def _case_output_equals_features(d: Path, image: Path) -> dict:
    feats = _h5(d / "f.h5", {"a.png": _feats(10), "b.png": _feats(10, seed=1)})
    before = feats.read_bytes()
    case = _match_case(d, feats, [("a.png", "b.png")], ["f.h5", "also the input"])
    case["argv"][case["argv"].index("--out") + 1] = str(feats)
    case["check"] = lambda: feats.read_bytes() == before
    return case


@_case
def _case_extract_into_a_matches_store(d: Path, image: Path) -> dict:
    from ..match_features import confs, main

    feats = _h5(d / "f.h5", {"a.png": _feats(10), "b.png": _feats(10, seed=1)})
    main(
        confs["NN-mutual"],
        _pairs(d / "p0.txt", [("a.png", "b.png")]),
        feats,
        matches=d / "m.h5",
    )
    images = _image_dir(d, ["a.png"], image)
    return {
        "argv": ["extract", "--images", str(images), "--out", str(d / "m.h5")],
        "expect": ["m.h5", "matches store"],
    }


@_case
def _case_triangulate_into_reference(d: Path, image: Path) -> dict:
    ref = d / "ref"
    ref.mkdir()
    (ref / "cameras.bin").write_bytes(b"reference model")
    feats = _h5(d / "f.h5", {"a.png": _feats(10)})
    args = [
        "triangulate",
        "--sfm-dir",
        str(ref),
        "--reference",
        str(ref),
        "--images",
        str(d),
        "--pairs",
        str(_pairs(d / "p.txt", [])),
        "--features",
        str(feats),
        "--matches",
        str(feats),
    ]
    return {
        "argv": args,
        "expect": ["--reference", "another output"],
        "check": lambda: sorted(p.name for p in ref.iterdir()) == ["cameras.bin"],
    }


@_case
def _case_localize_results_over_queries(d: Path, image: Path) -> dict:
    q = d / "queries.txt"
    q.write_text("a.png PINHOLE 100 100 50 50 50 50\n")
    args = [
        "localize",
        "--reference-sfm",
        str(d),
        "--queries",
        str(q),
        "--retrieval",
        str(_pairs(d / "p.txt", [])),
        "--features",
        str(d / "f.h5"),
        "--matches",
        str(d / "m.h5"),
        "--results",
        str(q),
    ]
    return {"argv": args, "expect": ["queries.txt", "also the input"]}


def _names(path: Path) -> set[str]:
    from ..utils.io import names_in_store

    return names_in_store(path)


def _match_case(
    d: Path,
    feats: Path,
    pairs: list[tuple[str, str]],
    expect: str | list[str],
    conf: str = "NN-mutual",
    objects: Path | None = None,
    check: Callable[[], bool] | None = None,
) -> dict:
    argv = ["match", "--pairs", str(_pairs(d / "pairs.txt", pairs)), "--features", str(feats)]
    argv += ["--out", str(d / "m.h5"), "--conf", conf]
    if objects is not None:
        argv += ["--objects", str(objects)]
    return {"argv": argv, "expect": expect, "check": check}


def run_bad_input(name: str, fn: Callable[[Path], dict], work: Path, runner: Runner) -> dict:
    """Run one case as an ``ogul`` process: status, message, whether it is handled right."""
    d = _case_dirs(work, name)
    case = fn(d)
    log = d / "ogul.log"
    rc = runner.start(case["argv"], log).wait()
    text = log.read_text(errors="replace")
    lines = [ln for ln in text.splitlines() if ln.startswith("ogul ")]
    message = lines[-1] if lines else ""
    if case["expect"] == "ok":
        ok = rc == 0
    else:
        ok = rc == 2 and all(s in message for s in case["expect"]) and len(lines) == 1
    if ok and case.get("check") is not None:
        ok = bool(case["check"]())
    return {
        "case": name,
        "status": rc,
        "ok": ok,
        "handling": "documented" if case["expect"] == "ok" else "error",
        "message": message,
        "traceback": text[text.index("Traceback") :][-3000:] if "Traceback" in text else None,
    }


# --------------------------------------------------------------------------------------------
# Ingest rate of one writer
# --------------------------------------------------------------------------------------------


def ingest(work: Path, n: int = 5000, batch: int = 100, repeats: int = 2) -> dict:
    """Items/s of one StoreWriter for small match groups (4096 matches) written back to back.

    ``write`` / ``write_many`` (the journal: what a driver pays per result) and the commit
    into HDF5 at the end are timed apart; the best of ``repeats`` runs each.
    """
    items = [synthetic_item(i) for i in range(n)]
    out: dict[str, Any] = {"items": n, "batch": batch}
    for label, size in (("write", 1), (f"write_many({batch})", batch)):
        best = None
        for _ in range(repeats):
            path = work / "ingest.h5"
            for p in work.glob(f"{path.name}*"):
                p.unlink()
            t0 = time.perf_counter()
            with StoreWriter(path, "matches", {"conf": "ingest"}, commit_bytes=1 << 40) as w:
                for i in range(0, n, size):
                    if size == 1:
                        w.write(*items[i])
                    else:
                        w.write_many(items[i : i + size])
                t1 = time.perf_counter()
            t2 = time.perf_counter()
            run = {"ingest_items_per_s": n / (t1 - t0), "commit_items_per_s": n / (t2 - t1)}
            run["end_to_end_items_per_s"] = n / (t2 - t0)
            if best is None or run["end_to_end_items_per_s"] > best["end_to_end_items_per_s"]:
                best = run
        out[label] = {k: round(v) for k, v in best.items()}
    return out


# --------------------------------------------------------------------------------------------
# The benchmark
# --------------------------------------------------------------------------------------------


def run(work: Path, kills: int, seed: int = 0, mode: str = "fork", store_kills: int = 30) -> dict:
    """Kills spread over extract / detect / match (and the commit-heavy writer), a polling
    reader, two writers, and every bad input."""
    work = Path(work).resolve()  # children run in another folder
    work.mkdir(parents=True, exist_ok=True)
    with Runner(mode) as runner:
        return _run(runner, work, kills, seed, store_kills)


def _run(runner: Runner, work: Path, kills: int, seed: int, store_kills: int) -> dict:
    inputs = make_input(work)
    inputs = prepare_match_inputs(runner, inputs, work)
    per = {s: kills // 3 + (1 if i < kills % 3 else 0) for i, s in enumerate(STAGES[::-1])}
    per["store"] = store_kills
    result: dict[str, Any] = {"mode": runner.mode, "seed": seed, "stages": {}}
    for stage in [*STAGES, "store"] if store_kills else STAGES:
        t = time.time()
        r = run_kills(runner, stage, inputs, work, per[stage], seed)
        r["seconds"] = round(time.time() - t, 1)
        result["stages"][stage] = r
    reference = reference_run(runner, "match", inputs, work)
    result["reader_during_write"] = reader_during_write(runner, inputs, work, reference)
    result["two_writers"] = two_writers(runner, inputs, work, reference)
    city_image = inputs["city"] / "images" / "db" / "0000.png"
    cases = [run_bad_input(n, fn, work, runner) for n, fn in bad_input_cases(city_image).items()]
    result["bad_inputs"] = cases
    result["ingest"] = ingest(work)
    st = [r for k, r in result["stages"].items() if k in STAGES]
    store = result["stages"].get("store", {})
    result["summary"] = {
        "kills": sum(r["kills"] for r in st),
        "unreadable_stores": sum(r["unreadable"] for r in st),
        "resumed_different": sum(r["resumed_different"] + r["differs_after_kill"] for r in st),
        "failed_resumes": sum(r["failed_resumes"] for r in st),
        "kills_during_a_commit": sum(r["in_commit"] for r in st),
        "store_writer_kills": store.get("kills", 0),
        "store_writer_unreadable": store.get("unreadable", 0),
        "store_writer_different": store.get("resumed_different", 0)
        + store.get("differs_after_kill", 0),
        "store_writer_kills_during_a_commit": store.get("in_commit", 0),
        "bad_inputs_tried": len(cases),
        "bad_inputs_handled": sum(c["ok"] for c in cases),
        "crashes": sum(c["traceback"] is not None for c in cases)
        + sum(len(r["crashes"]) for r in result["stages"].values()),
    }
    return result


def print_table(result: dict) -> None:
    """The figures as text tables."""
    print(f"\nkill -9 ({result['mode']} children, seed {result['seed']})")
    print(
        f"{'stage':8} {'kills':>6} {'chains':>6} {'in commit':>9} {'unreadable':>10} "
        f"{'differs':>8} {'failed resumes':>14}"
    )
    for stage, r in result["stages"].items():
        differs = r["resumed_different"] + r["differs_after_kill"]
        print(
            f"{stage:8} {r['kills']:6d} {r['chains']:6d} {r['in_commit']:9d} "
            f"{r['unreadable']:10d} {differs:8d} {r['failed_resumes']:14d}"
        )
    rd = result["reader_during_write"]
    print(
        f"\nreader polling during match: {rd['polls']} polls, {len(rd['reader_errors'])} reader "
        f"errors, {rd['polls_with_wrong_items']} with wrong items, writer status "
        f"{rd['writer_status']}"
    )
    for k, v in result["two_writers"].items():
        print(
            f"two writers ({k}): statuses {v['statuses']}, final differs {v['final_differs']}: "
            f"{v['second_message'][:110]}"
        )
    print(f"\n{'bad input':38} {'status':>6} {'ok':>3}  message")
    for c in result["bad_inputs"]:
        print(
            f"{c['case']:38} {c['status']!s:>6} {'yes' if c['ok'] else 'NO':>3}  "
            f"{c['message'][:150]}"
        )
    ing = result.get("ingest")
    if ing:
        print(f"\none writer, {ing['items']} match groups of 4096 matches (items/s):")
        for label in ("write", f"write_many({ing['batch']})"):
            r = ing[label]
            print(
                f"  {label:16} journal {r['ingest_items_per_s']:7d}  commit "
                f"{r['commit_items_per_s']:6d}  end to end {r['end_to_end_items_per_s']:6d}"
            )
    print("\n" + json.dumps(result["summary"], indent=1))


def cli(argv: list[str] | None = None) -> dict:
    """ogul benchmark faults --kills N --out faults.json [--work DIR] [--seed S] [--mode M]."""
    p = argparse.ArgumentParser(prog="ogul benchmark faults", description=__doc__.splitlines()[0])
    p.add_argument("--kills", type=int, default=100, help="kills of extract / detect / match")
    p.add_argument("--store-kills", type=int, default=30, help="kills of the commit-heavy writer")
    p.add_argument("--out", type=Path, default=None, help="JSON file of the figures")
    p.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temp dir)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mode", choices=("fork", "exec"), default="fork")
    a = p.parse_args(argv)
    import tempfile

    with tempfile.TemporaryDirectory(prefix="ogul-faults-") as tmp:
        result = run(a.work or Path(tmp), a.kills, a.seed, a.mode, a.store_kills)
    print_table(result)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(result, indent=1, default=str))
    return result
