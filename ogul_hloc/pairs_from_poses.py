"""Pairs of the reference images nearest in pose (for queries without retrieval)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pycolmap

from . import logger
from .utils.parsers import parse_poses, qt_to_rigid, write_pairs


def _centers_and_axes(rigids: list[pycolmap.Rigid3d]) -> tuple[np.ndarray, np.ndarray]:
    mats = np.stack([r.matrix() for r in rigids])  # cam_from_world 3x4
    R, t = mats[:, :, :3], mats[:, :, 3]
    centers = -np.einsum("nji,nj->ni", R, t)
    axes = R[:, 2, :]  # viewing direction in world
    return centers, axes


def pairs_by_pose(
    query_poses: dict[str, pycolmap.Rigid3d],
    reference: pycolmap.Reconstruction,
    num_matched: int,
    rotation_threshold: float = 45.0,
) -> list[tuple[str, str]]:
    """For each query, the num_matched reference images closest in centre within an angle."""
    ref_names = [im.name for im in reference.images.values()]
    rc, ra = _centers_and_axes([im.cam_from_world() for im in reference.images.values()])
    pairs = []
    if not query_poses:
        return pairs
    qnames = list(query_poses)
    qc, qa = _centers_and_axes([query_poses[n] for n in qnames])
    dist = np.linalg.norm(qc[:, None] - rc[None], axis=-1)
    ang = np.degrees(np.arccos(np.clip(qa @ ra.T, -1, 1)))
    dist[ang > rotation_threshold] = np.inf
    for i, q in enumerate(qnames):
        order = np.argsort(dist[i])[:num_matched]
        pairs += [(q, ref_names[j]) for j in order if np.isfinite(dist[i, j]) and ref_names[j] != q]
    return pairs


def main(
    model: str | Path | pycolmap.Reconstruction,
    output: str | Path,
    num_matched: int,
    query_poses: str | Path | None = None,
    rotation_threshold: float = 45.0,
) -> Path:
    """Pairs by pose: database-database (query_poses None) or query-database from a poses file."""
    if not isinstance(model, pycolmap.Reconstruction) and not Path(model).is_dir():
        raise FileNotFoundError(f"Model does not exist: {model}")
    rec = (
        model if isinstance(model, pycolmap.Reconstruction) else pycolmap.Reconstruction(str(model))
    )
    if query_poses is None:
        poses = {im.name: im.cam_from_world() for im in rec.images.values()}
    else:
        poses = {n: qt_to_rigid(q, t) for n, (q, t) in parse_poses(query_poses).items()}
    pairs = pairs_by_pose(poses, rec, num_matched, rotation_threshold)
    logger.info("Found %d pairs.", len(pairs))
    return write_pairs(output, pairs)


def cli(argv: list[str] | None = None) -> Path:
    """Command line of pose-based pairs."""
    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--num-matched", type=int, default=10)
    p.add_argument("--query-poses", type=Path, default=None)
    p.add_argument("--rotation-threshold", type=float, default=45.0)
    a = p.parse_args(argv)
    return main(a.model, a.output, a.num_matched, a.query_poses, a.rotation_threshold)
