"""Crash-safe HDF5 stores: an hloc-layout main file replaced only by rename, plus a journal.

A store at ``PATH`` (e.g. ``matches.h5``) is:

- ``PATH``: a plain HDF5 file in hloc's layout (a group per item, '/' nests). It is never opened
  for writing in place: a commit copies it to ``PATH.tmp.*``, adds the journal's items there and
  renames the copy over ``PATH``, so at any instant ``PATH`` is a complete, closed file (old or
  new). Its root attribute ``ogul_store`` (JSON) holds the store's id, kind, fingerprint and
  commit generation.
- ``PATH.journal``: items written since the last commit, appended one record per
  :meth:`StoreWriter.write` / :meth:`StoreWriter.write_many` call; each record carries a CRC, so
  a record torn by a kill is ignored (it loses at most the items of that one call). The journal
  names the store id and the generation it applies to; a journal of another store, or one that
  is already in ``PATH`` (a kill between the rename and its removal), is stale and ignored.
- ``PATH.lock``: an advisory ``flock`` held by the one writer (released by the kernel on kill).

Readers (:class:`StoreReader`) take no lock: they open ``PATH`` read-only (an inode nobody
writes) and add the journal's complete records, so a polling reader never disturbs the writer
and sees only complete items. hloc's own readers see ``PATH``: every committed item.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import struct
import time
import uuid
import zlib
from collections.abc import Iterable, Iterator, KeysView, Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from h5py import h5a, h5d, h5g, h5p, h5s, h5t

STORE_ATTR = "ogul_store"
FORMAT = 1
KINDS = ("features", "objects", "matches")
LEGACY_TMP = "__ogul_tmp__"  # staging group of stores written before the journal

JOURNAL_MAGIC = b"OGULJNL1"
RECORD_MAGIC = b"OGR1"
_HEAD = struct.Struct("<4sIQI")  # magic, meta length, data length, crc32(meta + data)
_FILE_HEAD = struct.Struct("<8sII")  # magic, header length, crc32(header)

# a commit runs when the journal holds commit_fraction × the main file and at least this much
DEFAULT_COMMIT_BYTES = 64 << 20
DEFAULT_COMMIT_FRACTION = 1.0
COMMIT_BYTES_ENV = "OGUL_STORE_COMMIT_BYTES"
COMMIT_FRACTION_ENV = "OGUL_STORE_COMMIT_FRACTION"
# how long a second writer waits for the lock before it is refused
DEFAULT_WAIT_S = 10.0
WAIT_ENV = "OGUL_STORE_WAIT_S"


class StoreError(ValueError):
    """A store is unreadable, foreign, locked, refused for resume, or lacks a requested item."""


class StoreLocked(StoreError):
    """Another process is writing the store."""


def journal_path(path: str | Path) -> Path:
    """The journal file of a store."""
    return Path(f"{path}.journal")


def lock_path(path: str | Path) -> Path:
    """The lock file of a store."""
    return Path(f"{path}.lock")


# --------------------------------------------------------------------------------------------
# Store metadata and fingerprints
# --------------------------------------------------------------------------------------------


def _jsonable(value: Any) -> Any:
    """A fingerprint value as plain JSON types (tuples as lists, numpy scalars as numbers)."""
    return json.loads(json.dumps(value, sort_keys=True, default=_json_default))


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def read_meta(path: str | Path) -> dict | None:
    """The ``ogul_store`` metadata of a main file (None: HDF5 without it, e.g. hloc's own)."""
    path = Path(path)
    if not h5py.is_hdf5(str(path)):
        raise StoreError(f"Not an HDF5 file (corrupt or foreign): {path}")
    try:
        with h5py.File(str(path), "r", locking=False) as f:
            raw = f.attrs.get(STORE_ATTR)
    except OSError as e:
        raise StoreError(f"Cannot open HDF5 store {path}: {e}") from e
    if raw is None:
        return None
    try:
        meta = json.loads(raw)
    except (TypeError, ValueError) as e:
        raise StoreError(f"{path}: unreadable '{STORE_ATTR}' attribute: {e}") from e
    return meta


def store_id(path: str | Path) -> str | None:
    """The id of a store (created with it, kept across resumes; None for other HDF5 files)."""
    meta = read_meta(path) if Path(path).exists() else None
    return None if meta is None else meta.get("id")


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, Mapping) and value:
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix or "(fingerprint)": value}


def fingerprint_diff(old: Any, new: Any, ignore: tuple[str, ...] = ()) -> list[str]:
    """Dotted keys whose values differ between two fingerprints (nested dicts flattened),
    less the ``ignore`` keys."""
    a, b = _flatten(_jsonable(old)), _flatten(_jsonable(new))
    keys = (set(a) | set(b)) - set(ignore)
    return sorted(k for k in keys if a.get(k, "<absent>") != b.get(k, "<absent>"))


# --------------------------------------------------------------------------------------------
# Journal records
# --------------------------------------------------------------------------------------------


def _contiguous(value: Any) -> np.ndarray:
    """A C-contiguous array of value, keeping 0-d arrays 0-d (np.ascontiguousarray does not)."""
    arr = np.asarray(value)
    return arr if arr.flags.c_contiguous else arr.copy(order="C")


def _encode_attr(value: Any) -> Any:
    if isinstance(value, (bytes, np.bytes_)):
        return {"s": bytes(value).decode("utf-8", "surrogateescape")}
    if isinstance(value, (str, bool, int, float)):
        return value
    arr = np.asarray(value)
    if arr.dtype.kind in "biuf":
        return {"nd": arr.dtype.str, "shape": list(arr.shape), "v": arr.ravel().tolist()}
    return str(value)


def _decode_attr(value: Any) -> Any:
    if isinstance(value, dict):
        if "nd" in value:
            arr = np.array(value["v"], dtype=np.dtype(value["nd"])).reshape(value["shape"])
            return arr[()] if arr.ndim == 0 else arr
        return value.get("s", "")
    return value


def check_item_name(name: str) -> str:
    """An item name as stored: non-empty '/'-separated components, no '.', '..' or ''."""
    if not isinstance(name, str) or not name:
        raise StoreError(f"Invalid item name {name!r}: empty")
    parts = name.split("/")
    if any(p in ("", ".", "..") for p in parts):
        raise StoreError(f"Invalid item name {name!r}: empty, '.' or '..' path component")
    if name.startswith(LEGACY_TMP):
        raise StoreError(f"Invalid item name {name!r}: reserved")
    return name


def encode_record(
    items: Iterable[tuple[str, Mapping[str, Any], Mapping[str, Any] | None]],
) -> bytes:
    """One journal record (bytes) holding complete items (name, datasets, attrs)."""
    metas, chunks, offset = [], [], 0
    for name, datasets, attrs in items:
        check_item_name(name)
        dsets = []
        for key, value in datasets.items():
            arr = _contiguous(value)
            if arr.dtype.kind not in "biuf":
                raise StoreError(
                    f"Item '{name}': dataset '{key}' has unsupported dtype {arr.dtype}"
                )
            buf = arr.tobytes()
            dsets.append([str(key), arr.dtype.str, list(arr.shape), offset, len(buf)])
            chunks.append(buf)
            offset += len(buf)
        enc = {str(k): _encode_attr(v) for k, v in (attrs or {}).items()}
        metas.append({"name": name, "datasets": dsets, "attrs": enc})
    meta = json.dumps({"items": metas}, separators=(",", ":")).encode()
    data = b"".join(chunks)
    crc = zlib.crc32(data, zlib.crc32(meta))
    return b"".join((_HEAD.pack(RECORD_MAGIC, len(meta), len(data), crc), meta, data))


class JournalItem:
    """One item of a journal record: where its datasets lie in the journal file."""

    __slots__ = ("name", "datasets", "attrs", "data_offset")

    def __init__(self, name: str, datasets: list, attrs: dict, data_offset: int):
        self.name, self.datasets, self.attrs, self.data_offset = name, datasets, attrs, data_offset

    def read(self, fd: int) -> dict[str, np.ndarray]:
        """The item's datasets, read from an open journal file descriptor."""
        out = {}
        for key, dtype, shape, off, nbytes in self.datasets:
            buf = os.pread(fd, nbytes, self.data_offset + off)
            out[key] = np.frombuffer(buf, dtype=np.dtype(dtype)).reshape(shape).copy()
        return out

    def decoded_attrs(self) -> dict[str, Any]:
        """The item's attributes with their HDF5 types restored."""
        return {k: _decode_attr(v) for k, v in self.attrs.items()}


def _read_journal_header(fd: int) -> tuple[dict, int] | None:
    head = os.pread(fd, _FILE_HEAD.size, 0)
    if len(head) < _FILE_HEAD.size:
        return None
    magic, hlen, crc = _FILE_HEAD.unpack(head)
    if magic != JOURNAL_MAGIC or hlen > 1 << 20:
        return None
    raw = os.pread(fd, hlen, _FILE_HEAD.size)
    if len(raw) < hlen or zlib.crc32(raw) != crc:
        return None
    return json.loads(raw), _FILE_HEAD.size + hlen


def scan_records(fd: int, start: int, end: int) -> tuple[list[JournalItem], int]:
    """Complete records between start and end: their items, and where the last one ends."""
    items: list[JournalItem] = []
    pos = start
    while pos + _HEAD.size <= end:
        magic, mlen, dlen, crc = _HEAD.unpack(os.pread(fd, _HEAD.size, pos))
        stop = pos + _HEAD.size + mlen + dlen
        if magic != RECORD_MAGIC or stop > end:
            break
        body = os.pread(fd, mlen + dlen, pos + _HEAD.size)
        if len(body) < mlen + dlen or zlib.crc32(body) != crc:
            break
        meta = json.loads(body[:mlen])
        data_offset = pos + _HEAD.size + mlen
        for m in meta["items"]:
            items.append(JournalItem(m["name"], m["datasets"], m["attrs"], data_offset))
        pos = stop
    return items, pos


class Journal:
    """The complete items of a store's journal that apply to a given main-file generation.

    ``ahead`` is set when the journal belongs to a later generation than the main file that
    was opened (a commit happened in between: open both again).
    """

    def __init__(self, path: Path, sid: str | None, generation: int):
        self.path, self.end, self.fd = path, 0, None
        self.items: dict[str, JournalItem] = {}
        self.order: list[JournalItem] = []
        self.ahead = False
        try:
            self.fd = os.open(str(path), os.O_RDONLY)
        except FileNotFoundError:
            return
        head = _read_journal_header(self.fd)
        if head is None or head[0].get("id") != sid or head[0].get("generation") != generation:
            # torn header, another store's journal, or one already committed into the main file
            self.ahead = head is not None and head[0].get("id") == sid
            self.ahead = self.ahead and head[0].get("generation", -1) > generation
            self.close()
            return
        self.order, self.end = scan_records(self.fd, head[1], os.fstat(self.fd).st_size)
        for it in self.order:
            self.items[it.name] = it

    def close(self) -> None:
        """Close the journal file."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


# --------------------------------------------------------------------------------------------
# Readers
# --------------------------------------------------------------------------------------------


class MemGroup:
    """A journal item seen like an h5py group: ``grp[key][()]``, ``key in grp``, ``.attrs``."""

    def __init__(self, name: str, datasets: dict[str, np.ndarray], attrs: dict[str, Any]):
        self.name, self._datasets, self.attrs = "/" + name, datasets, attrs

    def __contains__(self, key: str) -> bool:
        return key in self._datasets

    def __getitem__(self, key: str) -> np.ndarray:
        return self._datasets[key]

    def keys(self) -> KeysView[str]:
        """Dataset names."""
        return self._datasets.keys()


def _leaf_names(f: h5py.File) -> set[str]:
    """Names of groups that hold datasets ('/'-joined), as hloc's list_h5_names finds them."""
    names: set[str] = set()

    def visit(name: str, obj: Any) -> None:
        if isinstance(obj, h5py.Dataset) and not name.startswith(LEGACY_TMP):
            names.add(name.rsplit("/", 1)[0] if "/" in name else "")

    f.visititems(visit)
    return names


class StoreReader:
    """Read-only view of a store: the main file plus the journal's complete items.

    Takes no lock and never modifies anything, so it is safe while a writer runs.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.filename = str(self.path)
        self.h5: h5py.File | None = None
        self.meta: dict | None = None
        self.journal: Journal | None = None

    def __enter__(self) -> StoreReader:
        for _ in range(50):
            ino = self._inode()
            self._open_main()
            gen = int((self.meta or {}).get("generation", 0))
            sid = (self.meta or {}).get("id")
            self.journal = Journal(journal_path(self.path), sid, gen) if sid else None
            if (self.journal is None or not self.journal.ahead) and self._inode() == ino:
                return self
            self.close()  # a commit replaced the main file while it was opened: again
            time.sleep(0.01)
        raise StoreError(f"{self.path}: the store kept changing while it was opened")

    def _inode(self) -> int:
        try:
            return os.stat(self.path).st_ino
        except FileNotFoundError:
            return -1

    def _open_main(self) -> None:
        try:
            self.h5 = h5py.File(str(self.path), "r", locking=False)
        except OSError as e:
            if not self.path.exists():
                raise StoreError(f"HDF5 store does not exist: {self.path}") from None
            if not h5py.is_hdf5(str(self.path)):
                raise StoreError(f"Not an HDF5 file (corrupt or foreign): {self.path}") from None
            raise StoreError(f"Cannot open HDF5 store {self.path}: {e}") from e
        raw = self.h5.attrs.get(STORE_ATTR)
        self.meta = json.loads(raw) if raw is not None else None

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Close the files."""
        if self.journal is not None:
            self.journal.close()
        if self.h5 is not None:
            self.h5.close()
            self.h5 = None

    @property
    def attrs(self) -> Any:
        """The main file's root attributes."""
        return self.h5.attrs

    def names(self) -> set[str]:
        """Names of every complete item (groups holding datasets)."""
        names = _leaf_names(self.h5)
        if self.journal is not None:
            names |= set(self.journal.items)
        return names

    def __contains__(self, name: str) -> bool:
        if self.journal is not None and name in self.journal.items:
            return True
        return name in self.h5

    def __getitem__(self, name: str) -> Any:
        if self.journal is not None and name in self.journal.items:
            it = self.journal.items[name]
            return MemGroup(name, it.read(self.journal.fd), it.decoded_attrs())
        return self.h5[name]

    def is_group(self, name: str) -> bool:
        """Whether name is an item or group (not a dataset)."""
        if self.journal is not None and name in self.journal.items:
            return True
        return name in self.h5 and isinstance(self.h5[name], h5py.Group)


# --------------------------------------------------------------------------------------------
# The writer
# --------------------------------------------------------------------------------------------


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(str(path), os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


class _H5Writer:
    """Writes items into an open h5py file through the low-level API (about 3× h5py's groups).

    Type and dataspace ids are cached per (dtype, shape); attributes other than str, int,
    float and bool go through h5py's high-level API.
    """

    def __init__(self, f: h5py.File):
        self.f = f
        self.lcpl = h5p.create(h5p.LINK_CREATE)
        self.lcpl.set_create_intermediate_group(True)
        self.spaces: dict[tuple, Any] = {}
        self.types: dict[str, Any] = {}
        self.str_type = h5t.py_create(h5py.string_dtype("utf-8"), logical=True)
        self.scalar = h5s.create(h5s.SCALAR)

    def _space(self, shape: tuple) -> Any:
        if shape not in self.spaces:
            self.spaces[shape] = h5s.create_simple(shape) if shape else h5s.create(h5s.SCALAR)
        return self.spaces[shape]

    def _type(self, dtype: np.dtype) -> Any:
        if dtype.str not in self.types:
            self.types[dtype.str] = h5t.py_create(dtype)
        return self.types[dtype.str]

    def write(self, name: str, datasets: Mapping[str, np.ndarray], attrs: Mapping) -> None:
        """Create the group name (replacing one already there) with its datasets and attrs."""
        if name in self.f:
            del self.f[name]
        gid = h5g.create(self.f.id, name.encode(), lcpl=self.lcpl)
        try:
            for key, value in datasets.items():
                arr = _contiguous(value)
                did = h5d.create(gid, key.encode(), self._type(arr.dtype), self._space(arr.shape))
                if arr.size:
                    did.write(h5s.ALL, h5s.ALL, arr)
                did.close()
            other = {}
            for key, value in attrs.items():
                if isinstance(value, str):
                    aid = h5a.create(gid, key.encode(), self.str_type, self.scalar)
                    buf = np.empty((), dtype=h5py.string_dtype("utf-8"))
                    buf[()] = value
                    aid.write(buf)
                    aid.close()
                elif isinstance(value, (bool, int, float, np.number, np.bool_)):
                    arr = np.asarray(value)
                    aid = h5a.create(gid, key.encode(), self._type(arr.dtype), self.scalar)
                    aid.write(_contiguous(arr))
                    aid.close()
                else:
                    other[key] = value
            if other:
                grp = h5py.Group(gid)
                for key, value in other.items():
                    grp.attrs[key] = value
        finally:
            gid.close()


class StoreLock:
    """An exclusive advisory lock on PATH.lock (fcntl.flock), waited for up to wait_s."""

    def __init__(self, store: Path, wait_s: float):
        self.path, self.store, self.wait_s, self.fd = lock_path(store), store, wait_s, None

    def acquire(self) -> None:
        """Take the lock, waiting up to wait_s (then StoreLocked)."""
        deadline = time.monotonic() + max(self.wait_s, 0.0)
        while True:
            fd = os.open(str(self.path), os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                if time.monotonic() >= deadline:
                    raise StoreLocked(self._busy_message()) from None
                time.sleep(0.05)
                continue
            try:  # the file may have been unlinked by the previous holder: lock the live one
                same = os.fstat(fd).st_ino == os.stat(str(self.path)).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            self.fd = fd
            return

    def _busy_message(self) -> str:
        try:
            pid = self.path.read_text().strip() or "?"
        except OSError:
            pid = "?"
        return (
            f"{self.store} is being written by another process (pid {pid}, lock {self.path}); "
            f"waited {self.wait_s:g} s. Wait for it to finish or write to another file"
        )

    def release(self) -> None:
        """Remove the lock file and release the lock; no-op if not held."""
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(str(self.path))
        os.close(self.fd)
        self.fd = None


class StoreWriter:
    """The one writer of a store: ``with StoreWriter(path, kind, fingerprint) as w: w.write(...)``.

    On entry it takes the store's lock (waiting up to ``wait_s``, then :class:`StoreLocked`),
    removes what a killed writer left (temporary copies; a torn journal tail), commits a
    complete journal left by a killed writer, and checks the store: a file of another kind, or
    one whose fingerprint differs from ``fingerprint``, is refused with a :class:`StoreError`
    naming the file and the differing keys (``overwrite=True`` replaces the whole store; a file
    without a fingerprint is refused unless ``fingerprint`` is None, an unchecked low-level write).
    ``ignore``: dotted fingerprint keys that are recorded but not compared (where a file lies,
    say, when its bytes do not change the items).
    Each :meth:`write` / :meth:`write_many` call is atomic (one journal record); the journal is
    committed into the main file when it outgrows ``commit_fraction`` × the main file (and
    ``commit_bytes``), and on exit, also after an exception.
    """

    def __init__(
        self,
        path: str | Path,
        kind: str | None = None,
        fingerprint: Mapping[str, Any] | None = None,
        overwrite: bool = False,
        *,
        wait_s: float | None = None,
        commit_bytes: int | None = None,
        commit_fraction: float | None = None,
        ignore: tuple[str, ...] = (),
    ):
        if kind is not None and kind not in KINDS:
            raise ValueError(f"Unknown store kind {kind!r}; expected one of {KINDS}")
        self.path = Path(path)
        self.kind = kind
        self.fingerprint = None if fingerprint is None else _jsonable(fingerprint)
        self.ignore = tuple(ignore)
        self.overwrite = overwrite
        env = os.environ.get(COMMIT_BYTES_ENV)
        default = int(env) if env else DEFAULT_COMMIT_BYTES
        self.commit_bytes = default if commit_bytes is None else int(commit_bytes)
        if commit_fraction is None:
            env = os.environ.get(COMMIT_FRACTION_ENV)
            commit_fraction = float(env) if env else DEFAULT_COMMIT_FRACTION
        self.commit_fraction = commit_fraction
        if wait_s is None:
            wait_s = float(os.environ.get(WAIT_ENV) or DEFAULT_WAIT_S)
        self._lock = StoreLock(self.path, wait_s)
        self.meta: dict = {}
        self._listed: set[str] | None = None  # names in the main file, listed once
        self._written: set[str] = set()  # names written by this writer
        self._jfd: int | None = None
        self._pending = 0
        self._main_size = 0
        self.commits = 0

    # -- lifecycle ---------------------------------------------------------------------------

    def __enter__(self) -> StoreWriter:
        if self.path.is_dir():
            raise StoreError(f"Store path is a directory: {self.path}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock.acquire()
        try:
            self._remove_tmp_files()
            if self.overwrite or not self.path.exists():
                self._create()
            else:
                self._open_existing()
            self._recover_journal()
        except BaseException:
            self._lock.release()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Commit what is pending and release the lock."""
        if self._lock.fd is None:
            return
        try:
            self.commit()
        finally:
            self._close_journal()
            self._lock.release()

    @property
    def store_id(self) -> str:
        """The store's id (input identity for the stores built from it)."""
        return self.meta["id"]

    def _remove_tmp_files(self) -> None:
        for p in self.path.parent.glob(f"{self.path.name}.tmp.*"):
            with contextlib.suppress(OSError):
                p.unlink()

    def _new_meta(self) -> dict:
        return {
            "format": FORMAT,
            "id": uuid.uuid4().hex,
            "kind": self.kind,
            "fingerprint": self.fingerprint,
            "generation": 0,
        }

    def _create(self) -> None:
        self.meta = self._new_meta()
        self._replace_main(None, [])
        with contextlib.suppress(FileNotFoundError):
            os.unlink(journal_path(self.path))
        self._listed = set()

    def _open_existing(self) -> None:
        meta = read_meta(self.path)
        if meta is None:
            if self.fingerprint is not None:
                raise StoreError(
                    f"{self.path} has no store fingerprint (written by another tool or before "
                    "ogul-hloc recorded them), so resuming it cannot be checked; pass "
                    "overwrite=True "
                    "(--overwrite) to replace the whole store, or write to a new file"
                )
            self.meta = {**self._new_meta(), "kind": self.kind}
            self._replace_main(self.path, [])  # adopt it: label it, nothing else changes
            return
        if self.kind is not None and meta.get("kind") not in (None, self.kind):
            raise StoreError(
                f"{self.path} is a {meta.get('kind')} store, not a {self.kind} store; "
                "give another output path"
            )
        old, keys = meta.get("fingerprint"), []
        if self.fingerprint is not None and old != self.fingerprint:
            keys = (
                ["(none)"] if old is None else fingerprint_diff(old, self.fingerprint, self.ignore)
            )
        if keys:
            what = "another conf or input" if old is not None else "no fingerprint"
            raise StoreError(
                f"{self.path} was written with {what} (differs in: {', '.join(keys)}); "
                "resuming it is refused: pass overwrite=True (--overwrite) to replace the whole "
                "store, or write to a new file"
            )
        self.meta = meta
        self._main_size = self.path.stat().st_size

    def _recover_journal(self) -> None:
        jp = journal_path(self.path)
        if not jp.exists():
            return
        journal = Journal(jp, self.meta["id"], int(self.meta["generation"]))
        try:
            if journal.order:
                self._commit_journal(journal)
        finally:
            journal.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(jp)

    # -- reading what is there ---------------------------------------------------------------

    def done(self) -> set[str]:
        """Names of the complete items in the store (committed or written by this writer)."""
        if self._listed is None:
            with h5py.File(str(self.path), "r", locking=False) as f:
                self._listed = _leaf_names(f)
        return self._listed | self._written

    def __contains__(self, name: str) -> bool:
        return name in self.done()

    def item_attrs(self, name: str) -> dict[str, Any]:
        """Attributes of a stored item (committed or pending)."""
        with StoreReader(self.path) as r:
            if name not in r:
                raise StoreError(f"Item '{name}' is not in {self.path}")
            return dict(r[name].attrs)

    # -- writing -----------------------------------------------------------------------------

    def write(
        self,
        name: str,
        datasets: Mapping[str, Any],
        attrs: Mapping[str, Any] | None = None,
    ) -> None:
        """Write one item (a group of datasets and attributes) atomically."""
        self.write_many([(name, datasets, attrs)])

    def write_many(
        self, items: Iterable[tuple[str, Mapping[str, Any], Mapping[str, Any] | None]]
    ) -> None:
        """Write several items in one atomic journal record (all or none survive a kill)."""
        if self._lock.fd is None:
            raise StoreError(f"StoreWriter of {self.path} is not open (use it as a context)")
        items = list(items)
        if not items:
            return
        record = encode_record(items)
        if self._jfd is None:
            self._open_journal()
        view = memoryview(record)
        while view:
            n = os.write(self._jfd, view)
            view = view[n:]
        self._pending += len(record)
        self._written.update(name for name, _, _ in items)
        if self._pending >= max(self.commit_bytes, self.commit_fraction * self._main_size):
            self.commit()

    def _open_journal(self) -> None:
        header = json.dumps({"id": self.meta["id"], "generation": self.meta["generation"]})
        raw = header.encode()
        jp = journal_path(self.path)
        tmp = Path(f"{self.path}.tmp.j{os.getpid()}.{uuid.uuid4().hex[:8]}")
        with open(tmp, "wb") as f:
            f.write(_FILE_HEAD.pack(JOURNAL_MAGIC, len(raw), zlib.crc32(raw)) + raw)
        os.replace(tmp, jp)
        self._jfd = os.open(str(jp), os.O_WRONLY | os.O_APPEND)

    def _close_journal(self) -> None:
        if self._jfd is not None:
            os.close(self._jfd)
            self._jfd = None

    def commit(self) -> None:
        """Move the journal's items into the main file (copy, add, rename); no-op if none."""
        if self._jfd is None or not self._pending:
            return
        self._close_journal()
        jp = journal_path(self.path)
        journal = Journal(jp, self.meta["id"], int(self.meta["generation"]))
        try:
            self._commit_journal(journal)
        finally:
            journal.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(jp)
        self._pending = 0

    def _commit_journal(self, journal: Journal) -> None:
        last: dict[str, JournalItem] = {}
        for it in journal.order:  # a later write of a name replaces an earlier one
            last.pop(it.name, None)
            last[it.name] = it
        items = ((it.name, it.read(journal.fd), it.decoded_attrs()) for it in last.values())
        self.meta = {**self.meta, "generation": int(self.meta["generation"]) + 1}
        self._replace_main(self.path, items)
        self.commits += 1

    def _replace_main(self, base: Path | None, items: Iterable) -> None:
        """Write base + items to a temporary copy, then rename it over the main file."""
        tmp = Path(f"{self.path}.tmp.{os.getpid()}.{uuid.uuid4().hex[:8]}")
        try:
            if base is not None:
                shutil.copyfile(base, tmp)
            with h5py.File(str(tmp), "a" if base is not None else "w", locking=False) as f:
                if LEGACY_TMP in f:
                    del f[LEGACY_TMP]
                writer = _H5Writer(f)
                for name, datasets, attrs in items:
                    writer.write(name, datasets, attrs)
                f.attrs[STORE_ATTR] = json.dumps(self.meta, sort_keys=True)
            fd = os.open(str(tmp), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, self.path)
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise
        _fsync_dir(self.path.parent)
        self._main_size = self.path.stat().st_size


@contextlib.contextmanager
def open_store(path: str | Path) -> Iterator[StoreReader]:
    """A :class:`StoreReader` as a context manager (main file + complete journal items)."""
    with StoreReader(path) as r:
        yield r
