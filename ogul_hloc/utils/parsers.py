"""Parsers for hloc's text files: pairs, image lists, queries with intrinsics, poses."""

from __future__ import annotations

import os
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pycolmap


class ParseError(ValueError):
    """A text input file is malformed; the message names the file and line."""


def _lines(path: Path) -> Iterator[tuple[int, str]]:
    with open(path) as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            yield lineno, line


def parse_pairs(path: str | Path) -> list[tuple[str, str]]:
    """Read a pairs file ('name0 name1' per line); errors give the line number."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Pairs file does not exist: {path}")
    pairs = []
    for lineno, line in _lines(path):
        parts = line.split()
        if len(parts) != 2:
            raise ParseError(
                f"{path}:{lineno}: expected 'name0 name1', got {len(parts)} field(s): {line!r}"
            )
        pairs.append((parts[0], parts[1]))
    return pairs


def parse_retrieval(path: str | Path) -> dict[str, list[str]]:
    """Read a pairs file as a mapping query -> list of database images."""
    retrieval: dict[str, list[str]] = defaultdict(list)
    for q, r in parse_pairs(path):
        retrieval[q].append(r)
    return dict(retrieval)


def write_pairs(path: str | Path, pairs: list[tuple[str, str]]) -> Path:
    """Write a pairs file; names that a pairs file cannot hold (whitespace, empty) are refused."""
    bad = sorted({n for pair in pairs for n in pair if not n or any(c.isspace() for c in n)})
    if bad:
        raise ParseError(
            f"Cannot write {path}: {len(bad)} image names are empty or hold whitespace, which "
            f"a pairs file splits on: {bad[:5]}"
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")  # whole or absent, never cut short
    tmp.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    os.replace(tmp, path)
    return path


def parse_image_list(
    path: str | Path, with_intrinsics: bool = False
) -> list[str] | list[tuple[str, pycolmap.Camera]]:
    """Read an image list; with intrinsics each line is 'name MODEL W H params...'."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Image list does not exist: {path}")
    images = []
    for lineno, line in _lines(path):
        if not with_intrinsics:
            images.append(line.split()[0])
            continue
        parts = line.split()
        if len(parts) < 5:
            raise ParseError(f"{path}:{lineno}: expected 'name MODEL W H params...': {line!r}")
        name, model = parts[0], parts[1]
        try:
            width, height = int(parts[2]), int(parts[3])
            params = np.array(parts[4:], dtype=float)
            camera = pycolmap.Camera(model=model, width=width, height=height, params=params)
        except Exception as e:
            raise ParseError(f"{path}:{lineno}: invalid camera {line!r}: {e}") from e
        images.append((name, camera))
    return images


def write_queries_with_intrinsics(
    path: str | Path, queries: list[tuple[str, pycolmap.Camera]]
) -> Path:
    """Write 'name MODEL W H params...' lines."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    for name, cam in queries:
        params = " ".join(f"{p:.10g}" for p in cam.params)
        lines.append(f"{name} {cam.model.name} {cam.width} {cam.height} {params}\n")
    path.write_text("".join(lines))
    return path


def parse_poses(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Read 'name qw qx qy qz tx ty tz' (world-to-camera) lines into {name: (qvec, tvec)}."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Poses file does not exist: {path}")
    poses = {}
    for lineno, line in _lines(path):
        parts = line.split()
        if len(parts) != 8:
            raise ParseError(f"{path}:{lineno}: expected 'name qw qx qy qz tx ty tz': {line!r}")
        try:
            vals = np.array(parts[1:], dtype=float)
        except ValueError as e:
            raise ParseError(f"{path}:{lineno}: non-numeric pose: {line!r}") from e
        poses[parts[0]] = (vals[:4], vals[4:])
    return poses


def write_poses(path: str | Path, poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> Path:
    """Write 'name qw qx qy qz tx ty tz' lines (world-to-camera)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    for name, (q, t) in poses.items():
        vals = " ".join(f"{v:.10g}" for v in list(q) + list(t))
        lines.append(f"{name} {vals}\n")
    path.write_text("".join(lines))
    return path


def rigid_to_qt(rigid: pycolmap.Rigid3d) -> tuple[np.ndarray, np.ndarray]:
    """pycolmap Rigid3d -> (qvec wxyz, tvec)."""
    xyzw = np.asarray(rigid.rotation.quat)
    return np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]]), np.asarray(rigid.translation)


def qt_to_rigid(q: np.ndarray, t: np.ndarray) -> pycolmap.Rigid3d:
    """(qvec wxyz, tvec) -> pycolmap Rigid3d."""
    q = np.asarray(q, dtype=float)
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([q[1], q[2], q[3], q[0]])), np.asarray(t))
