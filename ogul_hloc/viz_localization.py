"""Pictures of localization: a query's inlier matches to its best database images, and a
model (points + cameras) with the localized query cameras. One call each."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np
import pycolmap

from .localize_sfm import point3d_ids_of_image, read_logs
from .utils.io import read_image
from .utils.parsers import parse_poses, qt_to_rigid

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _pyplot(saving: bool) -> ModuleType:
    """pyplot (matplotlib picks a non-interactive backend by itself on a headless machine)."""
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | Path | None) -> Any:
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, bbox_inches="tight")
    return fig


def _model(reconstruction: pycolmap.Reconstruction | str | Path) -> pycolmap.Reconstruction:
    if isinstance(reconstruction, pycolmap.Reconstruction):
        return reconstruction
    if not Path(reconstruction).exists():
        raise FileNotFoundError(f"Model does not exist: {reconstruction}")
    return pycolmap.Reconstruction(str(reconstruction))


def query_inlier_matches(
    loc: Mapping[str, Any], reconstruction: pycolmap.Reconstruction
) -> list[dict[str, Any]]:
    """Per database image of a query's log: its 2D-2D matches (COLMAP coordinates), inlier flags.

    Sorted by number of inliers, most first. The database keypoint of each correspondence is
    ``keypoints_db_index`` when the log has it (ours), else found from the 3D point's track
    (as hloc's ``visualize_loc`` does).
    """
    if loc.get("covisibility_clustering", False):
        loc = loc["log_clusters"][loc["best_cluster"] or 0]
    inliers = np.asarray(loc["PnP_ret"]["inlier_mask"], bool)
    kp_q = np.asarray(loc["keypoints_query"], np.float64).reshape(-1, 2)
    p3d_ids = np.asarray(loc["points3D_ids"], np.int64)
    _, kp_to_db = loc["keypoint_index_to_db"]
    db_ids = list(loc["db"])
    # one row per (correspondence, database image it was matched in)
    corr = np.array([i for i, (_, dbs) in enumerate(kp_to_db) for _ in dbs], np.int64)
    dbi = np.array([d for _, dbs in kp_to_db for d in dbs], np.int64)
    kp_db_idx = loc.get("keypoints_db_index")
    out = []
    for d, image_id in enumerate(db_ids):
        sel = corr[dbi == d]
        if len(sel) == 0:
            continue
        image = reconstruction.images[image_id]
        xy = np.array([p.xy for p in image.points2D], np.float64).reshape(-1, 2)
        if kp_db_idx is not None and len(kp_db_idx) == len(kp_q):
            idx = np.asarray(kp_db_idx, np.int64)[sel]
        else:  # the db keypoint observing each 3D point
            ids = point3d_ids_of_image(image)
            has = np.nonzero(ids >= 0)[0]
            order = np.argsort(ids[has])
            pos = np.searchsorted(ids[has][order], p3d_ids[sel])
            idx = has[order][np.clip(pos, 0, len(has) - 1)]
        out.append(
            {
                "db_index": d,
                "image_id": int(image_id),
                "name": image.name,
                "kp_query": kp_q[sel],
                "kp_db": xy[idx],
                "inliers": inliers[sel],
            }
        )
    out.sort(key=lambda m: -int(m["inliers"].sum()))
    return out


def plot_localized_query(
    logs: str | Path | Mapping[str, Any],
    query: str,
    image_dir: str | Path,
    reconstruction: pycolmap.Reconstruction | str | Path,
    db_image_dir: str | Path | None = None,
    top_k_db: int = 2,
    path: str | Path | None = None,
    max_lines: int = 2000,
) -> Figure:
    """A query beside its top_k_db database images (most PnP inliers) with the 2D-2D matches
    behind its 2D-3D correspondences: inliers green, outliers red. ``logs``: a results file
    (its ``_logs.pkl`` is read) or the loaded logs."""
    plt = _pyplot(path is not None)
    if not isinstance(logs, Mapping):
        logs = read_logs(logs)
    if query not in logs["loc"]:
        raise KeyError(f"Query '{query}' is not in the localization logs")
    loc = logs["loc"][query]
    rec = _model(reconstruction)
    per_db = query_inlier_matches(loc, rec)[:top_k_db]
    q_img = read_image(Path(image_dir) / query)
    rows = max(1, len(per_db))
    fig, axes = plt.subplots(rows, 2, figsize=(12, 4.2 * rows), squeeze=False)
    pnp = loc["PnP_ret"]
    status = "localized" if pnp.get("success", loc.get("success")) else "NOT localized"
    fig.suptitle(
        f"{query}: {status}, {int(pnp.get('num_inliers', 0))} inliers of "
        f"{len(loc['keypoints_query'])} 2D-3D correspondences"
    )
    if not per_db:
        axes[0, 0].imshow(q_img)
        axes[0, 1].text(0.5, 0.5, "no 2D-3D correspondence", ha="center", va="center")
    rng = np.random.default_rng(0)
    for row, m in zip(axes, per_db):
        db_img = read_image(Path(db_image_dir or image_dir) / m["name"])
        row[0].imshow(q_img)
        row[1].imshow(db_img)
        n = len(m["inliers"])
        show = np.arange(n) if n <= max_lines else np.sort(rng.choice(n, max_lines, False))
        from matplotlib.patches import ConnectionPatch

        for i in show[np.argsort(m["inliers"][show])]:  # inliers drawn last, on top
            a, b = m["kp_query"][i] - 0.5, m["kp_db"][i] - 0.5  # COLMAP -> pixel centres
            color = "lime" if m["inliers"][i] else "red"
            line = ConnectionPatch(
                xyA=a,
                xyB=b,
                coordsA="data",
                coordsB="data",
                axesA=row[0],
                axesB=row[1],
                color=color,
                lw=0.6,
                alpha=0.8 if m["inliers"][i] else 0.3,
            )
            fig.add_artist(line)
        for ax, kp in ((row[0], m["kp_query"]), (row[1], m["kp_db"])):
            ax.scatter(*(kp[m["inliers"]] - 0.5).T, s=3, c="lime")
        row[0].set_title(query, fontsize=9)
        row[1].set_title(
            f"{m['name']}: {int(m['inliers'].sum())} inliers / {len(m['inliers'])}", fontsize=9
        )
    for ax in axes.ravel():
        ax.set_axis_off()
    fig.tight_layout()
    return _save(fig, path)


def camera_center(pose: pycolmap.Rigid3d) -> np.ndarray:
    """Camera centre in world coordinates of a cam_from_world pose."""
    m = np.asarray(pose.matrix())
    return -m[:, :3].T @ m[:, 3]


def view_frame(rec: pycolmap.Reconstruction, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows (e1, e2, up) and a centre for top-down views: 'up' is minus the mean image-down
    direction of the cameras (photos are taken upright), e1 the main horizontal spread."""
    mats = [np.asarray(rec.images[i].cam_from_world().matrix()) for i in rec.reg_image_ids()]
    centers = np.array([-m[:, :3].T @ m[:, 3] for m in mats]).reshape(-1, 3)
    ref = centers if len(centers) >= 2 else pts
    center = np.median(ref, 0) if len(ref) else np.zeros(3)
    if not mats:
        return np.eye(3), center
    up = -np.mean([m[1, :3] for m in mats], 0)  # row 1 of R: the image y (down) axis in world
    up /= max(np.linalg.norm(up), 1e-12)
    flat = (ref - center) - np.outer((ref - center) @ up, up)
    if len(flat) >= 2 and np.linalg.norm(flat) > 1e-9:
        e1 = np.linalg.svd(flat, full_matrices=False)[2][0]
    else:
        e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    e1 -= (e1 @ up) * up
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1), up]), center


def plot_model_with_queries(
    model: pycolmap.Reconstruction | str | Path,
    poses: Mapping[str, Any] | str | Path | None = None,
    path: str | Path | None = None,
    success: Mapping[str, bool] | None = None,
    max_points: int = 20000,
) -> Figure:
    """Top-down and 3D scatter of the model's 3D points, database camera centres (blue) and
    query camera centres (orange; grey crosses where ``success`` marks them failed).

    ``poses``: {name: Rigid3d cam_from_world or (qvec, tvec)} or a results file
    (``name qw qx qy qz tx ty tz``; its ``_logs.pkl``, when there, gives ``success``).
    """
    plt = _pyplot(path is not None)
    rec = _model(model)
    if isinstance(poses, (str, Path)):
        if success is None and Path(f"{poses}_logs.pkl").exists():
            success = {q: bool(v.get("success", True)) for q, v in read_logs(poses)["loc"].items()}
        poses = parse_poses(poses)
    queries = {}
    for name, pose in (poses or {}).items():
        rigid = pose if isinstance(pose, pycolmap.Rigid3d) else qt_to_rigid(*pose)
        queries[name] = camera_center(rigid)
    pts = np.array([p.xyz for p in rec.points3D.values()], np.float64).reshape(-1, 3)
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(0).choice(len(pts), max_points, replace=False)]
    db = np.array(
        [camera_center(rec.images[i].cam_from_world()) for i in rec.reg_image_ids()]
    ).reshape(-1, 3)
    q = np.array(list(queries.values()), np.float64).reshape(-1, 3)
    ok = np.array([bool((success or {}).get(n, True)) for n in queries], bool)
    vt, center = view_frame(rec, pts)

    def proj(x: np.ndarray) -> np.ndarray:
        return (x - center) @ vt.T

    fig = plt.figure(figsize=(13, 6))
    ax2 = fig.add_subplot(1, 2, 1)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    p, d, qq = proj(pts), proj(db), proj(q)
    if len(p):
        lo, hi = np.percentile(p, [1, 99], axis=0)
        keep = np.all((p >= lo - (hi - lo) * 0.1) & (p <= hi + (hi - lo) * 0.1), 1)
        p = p[keep]
    ax2.scatter(p[:, 0], p[:, 1], s=0.5, c="0.4", alpha=0.5, label=f"{len(p)} points")
    ax2.scatter(d[:, 0], d[:, 1], s=18, c="tab:blue", label=f"{len(d)} database cameras")
    if len(qq):
        ax2.scatter(*qq[ok, :2].T, s=40, c="tab:orange", marker="^", label="localized queries")
        if (~ok).any():
            ax2.scatter(*qq[~ok, :2].T, s=40, c="0.6", marker="x", label="failed queries")
        for name, xy in zip(queries, qq[:, :2]):
            ax2.annotate(Path(name).stem, xy, fontsize=6, color="tab:orange")
    # the view holds the model; queries placed far outside it (wrong poses) are counted
    ext = np.concatenate([p, d]) if len(p) else d
    lo, hi = ext.min(0), ext.max(0)
    pad = 0.15 * (hi - lo).max() + 1e-6
    lo, hi = lo - pad, hi + pad
    outside = int((~np.all((qq[:, :2] >= lo[:2]) & (qq[:, :2] <= hi[:2]), 1)).sum())
    ax2.set_xlim(lo[0], hi[0])
    ax2.set_ylim(lo[1], hi[1])
    ax2.set_aspect("equal", adjustable="box")
    title = "top-down (up = the cameras' mean up direction)"
    if outside:
        title += f"; {outside} queries outside the view"
    ax2.set_title(title, fontsize=10)
    ax2.legend(fontsize=7, loc="best")
    ax3.scatter(*p.T, s=0.3, c="0.4", alpha=0.4)
    ax3.scatter(*d.T, s=12, c="tab:blue")
    inside = np.all((qq >= lo) & (qq <= hi), 1)
    if (ok & inside).any():
        ax3.scatter(*qq[ok & inside].T, s=30, c="tab:orange", marker="^")
    if (~ok & inside).any():
        ax3.scatter(*qq[~ok & inside].T, s=30, c="0.6", marker="x")
    for axis, (a, b) in zip("xyz", zip(lo, hi)):
        getattr(ax3, f"set_{axis}lim")(a, b)
    ax3.set_title("3D")
    fig.tight_layout()
    return _save(fig, path)
