"""Ray engine of the extract / detect / match stages (``--workers N``, ``--ray-address ADDR``).

The stage's own process (the *driver*) stays the one writer of the output store (one
``StoreWriter``: same file, layout, journal, resume and fingerprint as the single-process
path). Ray actors, one per worker, build the stage's model once (on a GPU when the actor is
given one), read the input stores read-only, and turn chunks of items (images, pairs) into
store-ready items ``(name, datasets, attrs)``, which the driver writes as they come back.

Scheduling: items keep the stage's order (pairs grouped by their first image), are cut into
chunks of ``chunk_size``, and each worker works through its own contiguous stripe of chunks
(so its feature cache sees the same images again), then takes chunks from the end of the
longest stripe left. A worker process that dies (killed, out of memory) is restarted by Ray
and its chunks are run again (``max_retries``); a chunk whose worker is gone for good goes to
another one. Each chunk's items are written in one journal record, once.

Ray is imported here only, and only when workers are asked for; nothing below the stages
imports it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import logging
import os
import socket
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

from . import logger

if TYPE_CHECKING:
    from ray.actor import ActorHandle

# Ray releases that this code was written and tested against (pyproject pins the same range)
RAY_REQUIREMENT = "ray>=2.61,<3"
PACKAGE_ROOT = Path(__file__).resolve().parents[1]

# a worker's payload: built once per actor from its device, then called on chunks of items;
# returns {"items": [(name, datasets, attrs), ...], "bad": [message, ...], "stats": {...}}
WorkerFactory = Callable[[str], Callable[[list], dict]]
# the counters of the last run_chunks call of this process (benchmarks, logs)
last_run: dict[str, Any] = {}


class RayUnavailable(OSError):
    """Ray is not installed, or the cluster named by ``ray_address`` cannot be reached."""


class WorkerCodeMismatch(OSError):
    """A Ray worker imports other ogul-hloc code than the driver."""


@dataclasses.dataclass(frozen=True)
class RayOptions:
    """How a stage runs on Ray: ``workers`` actors on the cluster at ``address``.

    address None starts a local Ray on this machine, ``auto`` joins the running cluster,
    ``HOST:PORT`` / ``ray://HOST:PORT`` a given one. ``gpus_per_worker`` None gives each actor
    a GPU share when the cluster has GPUs (else 0). ``chunk_size`` None: the stage's default.
    """

    workers: int = 0
    address: str | None = None
    gpus_per_worker: float | None = None
    threads_per_worker: int = 1
    chunk_size: int | None = None
    in_flight: int = 2  # chunks queued per worker (one running, one waiting)
    max_retries: int = 3  # restarts of a dead worker, and reruns of its chunks
    object_store_mb: int | None = 512  # local Ray only
    cache_mb: float = 256.0  # per-worker feature cache (match)


def ray_options(
    workers: int | None = 0, ray_address: str | None = None, extra: dict | None = None
) -> RayOptions | None:
    """The RayOptions of a stage call, or None for the single-process path (workers 0/None)."""
    extra = dict(extra or {})
    known = {f.name for f in dataclasses.fields(RayOptions)} - {"workers", "address"}
    unknown = sorted(set(extra) - known)
    if unknown:
        raise ValueError(f"Unknown Ray option(s) {unknown}; expected some of {sorted(known)}")
    if workers is None or workers == 0:
        if ray_address is not None:
            raise ValueError("--ray-address needs --workers N (N >= 1)")
        return None
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ValueError(f"workers must be a whole number >= 0, got {workers!r}")
    opts = RayOptions(workers=workers, address=ray_address, **extra)
    if opts.threads_per_worker < 1 or opts.in_flight < 1 or opts.max_retries < 0:
        raise ValueError(f"Bad Ray options: {opts}")
    if opts.chunk_size is not None and opts.chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {opts.chunk_size}")
    if opts.address is not None:  # before the stage opens its store
        _check_address(opts.address)
    return opts


@functools.lru_cache(maxsize=1)
def code_id() -> str:
    """A hash of the ogul_hloc sources this process imports (driver and workers compare it)."""
    h = hashlib.sha1()
    pkg = Path(__file__).resolve().parent
    for path in sorted(pkg.rglob("*.py")):
        h.update(path.relative_to(pkg).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _import_ray() -> ModuleType:
    try:
        import ray
    except ImportError as e:
        raise RayUnavailable(
            f"--workers needs Ray, which is not installed ({e}); pip install '{RAY_REQUIREMENT}'"
        ) from None
    return ray


def _check_address(address: str) -> None:
    """Refuse an address that cannot be reached, at once and in one line."""
    if address in ("auto", "local"):
        return
    hostport = address.split("://", 1)[1] if "://" in address else address
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(
            f"Ray address {address!r} must be HOST:PORT, ray://HOST:PORT or 'auto' "
            "(or leave it out to start a local Ray)"
        )
    try:
        socket.create_connection((host, int(port)), timeout=5.0).close()
    except OSError as e:
        raise RayUnavailable(
            f"Cannot reach the Ray cluster at {address} ({e.strerror or e}): start one with "
            "`ray start --head`, or leave --ray-address out to start a local Ray"
        ) from None


def _runtime_env() -> dict:
    """Workers import the driver's ogul_hloc: its root goes first on their PYTHONPATH."""
    path = [str(PACKAGE_ROOT)] + [
        p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p
    ]
    return {"env_vars": {"PYTHONPATH": os.pathsep.join(dict.fromkeys(path))}}


@contextlib.contextmanager
def ray_session(opts: RayOptions) -> Iterator[Any]:
    """Ray, initialised for this stage (a Ray already running in this process is reused).

    A local Ray started here (no address) gets at least ``workers × threads_per_worker`` CPUs
    and is shut down at the end; a joined cluster is left running.
    """
    ray = _import_ray()
    if opts.address not in (None, "local"):
        _check_address(opts.address)
    if ray.is_initialized():
        yield ray
        return
    kwargs: dict[str, Any] = {
        "runtime_env": _runtime_env(),
        "logging_level": logging.WARNING,
        "log_to_driver": True,
    }
    if opts.address in (None, "local"):
        cpus = max(os.cpu_count() or 1, opts.workers * opts.threads_per_worker)
        kwargs.update(address="local", num_cpus=cpus, include_dashboard=False)
        if opts.object_store_mb:
            kwargs["object_store_memory"] = int(opts.object_store_mb) << 20
    else:
        kwargs["address"] = opts.address
    try:
        ray.init(**kwargs)
    except ConnectionError as e:
        message = " ".join(str(e).split())
        raise RayUnavailable(f"Cannot join the Ray cluster at {opts.address}: {message}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


@contextlib.contextmanager
def maybe_session(kwargs: dict) -> Iterator[Any]:
    """One Ray session around several stage calls with these ``workers`` / ``ray_address`` /
    ``ray`` arguments (the stages reuse it); nothing when they ask for no workers."""
    opts = ray_options(kwargs.get("workers"), kwargs.get("ray_address"), kwargs.get("ray"))
    if opts is None:
        yield None
        return
    with ray_session(opts) as ray:
        yield ray


def chunk_size_for(opts: RayOptions, n_items: int, default: int) -> int:
    """Items per task: as asked, else the stage's default, made smaller for short runs so that
    each worker gets at least 4 chunks (the last chunks do not leave workers idle)."""
    if opts.chunk_size is not None:
        return opts.chunk_size
    return max(1, min(default, -(-n_items // (4 * max(opts.workers, 1)))))


class ChunkScheduler:
    """Chunks of items in order, a contiguous stripe of them per worker, stealing at the end.

    ``next(w)``: a chunk given back (its worker died) first, else the next chunk of w's own
    stripe, else the last chunk of the longest stripe left; None when nothing is left.
    """

    def __init__(self, items: Sequence, workers: int, chunk_size: int):
        chunks = [list(items[i : i + chunk_size]) for i in range(0, len(items), chunk_size)]
        self.total = len(items)
        self.stripes: list[deque] = []
        start = 0
        for w in range(workers):
            stop = round(len(chunks) * (w + 1) / workers)
            self.stripes.append(deque(chunks[start:stop]))
            start = stop
        self.returned: deque = deque()

    def next(self, w: int) -> list | None:
        """The next chunk for worker w (None: all handed out)."""
        if self.returned:
            return self.returned.popleft()
        if self.stripes[w]:
            return self.stripes[w].popleft()
        victim = max(range(len(self.stripes)), key=lambda v: len(self.stripes[v]))
        return self.stripes[victim].pop() if self.stripes[victim] else None

    def give_back(self, chunk: list) -> None:
        """A chunk whose worker is gone: handed out again before any other."""
        self.returned.append(chunk)


class StageActor:
    """The body of a Ray worker: its payload is built once (lazily, again after a restart)."""

    def __init__(self, factory: WorkerFactory, threads: int, device: str):
        from .utils.threads import set_threads

        set_threads(threads)
        self.factory, self.device, self.worker = factory, device, None

    def setup(self) -> dict:
        """Build the payload (model loading errors surface here) and describe this worker."""
        self._ensure()
        return self.info()

    def _ensure(self) -> None:
        if self.worker is None:
            self.worker = self.factory(self.device)

    def run(self, chunk: list) -> dict:
        """The payload's result on one chunk of items (and the pid of this process)."""
        self._ensure()
        return {**self.worker(chunk), "pid": os.getpid()}

    def info(self) -> dict:
        """pid, host, device and the identity of the ogul_hloc code this worker imports."""
        import ogul_hloc

        return {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "device": self.device,
            "code": code_id(),
            "package": str(Path(ogul_hloc.__file__).resolve().parent),
        }


def _gpus_per_worker(ray: Any, opts: RayOptions) -> float:
    """The actors' GPU share: as asked, else 1 (or an equal share) when the cluster has GPUs."""
    if opts.gpus_per_worker is not None:
        return float(opts.gpus_per_worker)
    total = float(ray.cluster_resources().get("GPU", 0.0))
    return 0.0 if total <= 0 else min(1.0, total / opts.workers)


def _check_resources(ray: Any, opts: RayOptions, gpus: float) -> None:
    res = ray.cluster_resources()
    cpus, have_gpus = res.get("CPU", 0.0), res.get("GPU", 0.0)
    need_cpus, need_gpus = opts.workers * opts.threads_per_worker, opts.workers * gpus
    if need_cpus > cpus or need_gpus > have_gpus + 1e-9:
        raise ValueError(
            f"{opts.workers} workers × {opts.threads_per_worker} CPU (+{gpus:g} GPU) need "
            f"{need_cpus} CPUs and {need_gpus:g} GPUs; the Ray cluster has {cpus:g} CPUs and "
            f"{have_gpus:g} GPUs"
        )


def start_workers(ray: Any, factory: WorkerFactory, opts: RayOptions) -> tuple[list, list[dict]]:
    """The actors, ready (payload built), and their info; refuses workers importing other code."""
    gpus = _gpus_per_worker(ray, opts)
    _check_resources(ray, opts, gpus)
    cls = ray.remote(StageActor).options(
        num_cpus=opts.threads_per_worker,
        num_gpus=gpus,
        max_restarts=opts.max_retries,
        max_task_retries=opts.max_retries,
    )
    device = "cuda" if gpus > 0 else "cpu"
    actors = [cls.remote(factory, opts.threads_per_worker, device) for _ in range(opts.workers)]
    try:
        infos = [_get(ray, a.setup.remote()) for a in actors]
        for info in infos:
            if info["code"] != code_id():
                raise WorkerCodeMismatch(
                    f"Ray worker pid {info['pid']} on {info['host']} imports ogul_hloc from "
                    f"{info['package']}, whose code differs from the driver's ({PACKAGE_ROOT}): "
                    "install the same ogul-hloc on every node, or share this checkout"
                )
    except BaseException:
        for a in actors:
            ray.kill(a, no_restart=True)
        raise
    logger.info(
        "%d Ray workers ready on %s (device %s)",
        len(actors),
        ", ".join(sorted({i["host"] for i in infos})),
        device,
    )
    return actors, infos


def _get(ray: Any, ref: Any) -> Any:
    """ray.get that raises a worker's own exception (one line in the CLI), not Ray's wrapper."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as e:
        cause = getattr(e, "cause", None)
        if isinstance(cause, Exception):
            raise cause from None
        raise


def run_chunks(
    factory: WorkerFactory,
    items: Sequence,
    opts: RayOptions,
    write: Callable[[dict], None],
    desc: str = "items",
    unit: str = "it",
    default_chunk: int = 1,
) -> dict:
    """Run the payload of ``factory`` over items on ``opts.workers`` Ray actors.

    Items go in chunks of ``opts.chunk_size``, else of ``chunk_size_for(..., default_chunk)``.
    ``write`` is called in this process with each chunk's result, as results come back.
    Returns timings and counters: ``startup_s`` (actors ready), ``wall_s``, ``restarts``
    (worker processes replaced by Ray), ``reassigned`` chunks (their worker gone for good),
    ``pids`` (per worker, the process of each chunk), the workers' ``info`` and last ``stats``.
    """
    opts = dataclasses.replace(opts, chunk_size=chunk_size_for(opts, len(items), default_chunk))
    t0 = time.perf_counter()
    with ray_session(opts) as ray:
        actors, infos = start_workers(ray, factory, opts)
        startup = time.perf_counter() - t0
        sched = ChunkScheduler(items, len(actors), opts.chunk_size)
        try:
            stats = _drive(ray, actors, sched, opts, write, desc, unit)
        finally:
            for a in actors:
                ray.kill(a, no_restart=True)
    pids = stats["pids"]
    restarts = sum(len(set(pids.get(w, [])) | {i["pid"]}) - 1 for w, i in enumerate(infos))
    stats.update(startup_s=startup, wall_s=time.perf_counter() - t0, info=infos, restarts=restarts)
    last_run.clear()
    last_run.update(stats, items=len(items), chunk_size=opts.chunk_size)
    if restarts or stats["reassigned"]:
        logger.info(
            "Ray: %d worker processes restarted, %d chunks moved to another worker; every "
            "item written once",
            restarts,
            stats["reassigned"],
        )
    return stats


def run_image_chunks(
    factory: WorkerFactory,
    images: Sequence[str],
    opts: RayOptions,
    store: Any,
    default_chunk: int,
    desc: str,
) -> list[str]:
    """``run_chunks`` for an image stage whose payload returns {"items", "bad"}: each chunk's
    items go to ``store.write_many`` here, its unreadable images are logged; returns them."""
    bad: list[str] = []

    def write(result: dict) -> None:
        store.write_many(result["items"])
        for message in result["bad"]:
            logger.error("%s", message)
        bad.extend(result["bad"])

    run_chunks(factory, images, opts, write, desc=desc, unit="img", default_chunk=default_chunk)
    return bad


def _drive(
    ray: ModuleType,
    actors: list[ActorHandle],
    sched: ChunkScheduler,
    opts: RayOptions,
    write: Callable[[dict], None],
    desc: str,
    unit: str,
) -> dict:
    """The driver loop: keep ``in_flight`` chunks per live worker, write results as they come."""
    pending: dict[Any, tuple[int, list]] = {}
    live = set(range(len(actors)))
    busy = [0] * len(actors)
    stats: dict[str, Any] = {"reassigned": 0, "worker_stats": {}, "pids": {}}

    def fill(w: int) -> None:
        while w in live and busy[w] < opts.in_flight:
            chunk = sched.next(w)
            if chunk is None:
                return
            pending[actors[w].run.remote(chunk)] = (w, chunk)
            busy[w] += 1

    for w in range(len(actors)):
        fill(w)
    with tqdm(total=sched.total, desc=desc, unit=unit) as bar:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            w, chunk = pending.pop(ref)
            busy[w] -= 1
            try:
                result = _get(ray, ref)
            except ray.exceptions.RayActorError as e:
                _worker_gone(w, chunk, live, sched, stats, e)
                for v in list(live):
                    fill(v)
                continue
            write(result)
            stats["worker_stats"][w] = result.get("stats", {})
            stats["pids"].setdefault(w, []).append(result["pid"])
            bar.update(len(chunk))
            fill(w)
    if sched.returned or any(sched.stripes):
        raise RuntimeError(f"{desc}: every Ray worker died; rerun to resume")
    return stats


def _worker_gone(
    w: int, chunk: list, live: set, sched: ChunkScheduler, stats: dict, e: Exception
) -> None:
    """Worker w died for good (its restarts are spent): its chunk goes to another worker."""
    if w in live:
        live.discard(w)
        logger.warning(
            "Ray worker %d died and cannot be restarted (%s); %d workers left",
            w,
            " ".join(str(e).split())[:200],
            len(live),
        )
    sched.give_back(chunk)
    stats["reassigned"] += 1
    if not live:
        raise RuntimeError(
            "Every Ray worker died (last error: "
            f"{' '.join(str(e).split())[:300]}); what was written is kept: rerun to resume"
        )


def add_cli_options(parser: Any) -> None:
    """Add ``--workers``, ``--ray-address``, ``--gpus-per-worker``, ``--chunk-size`` to a parser."""
    g = parser.add_argument_group("Ray (run on N workers; the stage's process writes the store)")
    g.add_argument("--workers", type=int, default=0, help="Ray workers (default 0: one process)")
    g.add_argument(
        "--ray-address",
        default=None,
        help="none: start a local Ray; auto: join the running cluster; HOST:PORT; ray://HOST:PORT",
    )
    g.add_argument("--gpus-per-worker", type=float, default=None, help="default: 1 if GPUs")
    g.add_argument("--chunk-size", type=int, default=None, help="items per Ray task")


def cli_kwargs(args: Any) -> dict:
    """The stage main()'s workers / ray_address / ray arguments from parsed CLI options."""
    extra = {}
    if args.gpus_per_worker is not None:
        extra["gpus_per_worker"] = args.gpus_per_worker
    if args.chunk_size is not None:
        extra["chunk_size"] = args.chunk_size
    return {"workers": args.workers, "ray_address": args.ray_address, "ray": extra or None}
