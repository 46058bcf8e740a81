"""Loader and ground-truth oracle of a generated synthetic city (``synth.city`` writes it)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from .scene import Plane


def intrinsics_matrix(params: list[float], convention: str = "hloc") -> np.ndarray:
    """3×3 K of PINHOLE params (COLMAP principal point; hloc convention subtracts 0.5)."""
    fx, fy, cx, cy = params
    off = 0.5 if convention == "hloc" else 0.0
    return np.array([[fx, 0, cx - off], [0, fy, cy - off], [0, 0, 1.0]])


class City:
    """Loader and ground-truth oracle for a generated synthetic city."""

    def __init__(self, root: Path, desc: dict):
        self.root = Path(root)
        self.desc = desc
        self.conf = desc["conf"]
        self.images = desc["images"]
        self.planes = [Plane.from_dict(p) for p in desc["planes"]]
        self.windows_3d = desc["windows"]
        self.names_db = sorted(n for n, m in self.images.items() if m["kind"] == "db")
        self.names_query = sorted(n for n, m in self.images.items() if m["kind"] == "query_day")
        self.names_query += sorted(n for n, m in self.images.items() if m["kind"] == "query_night")
        self._gt_cache: dict[str, dict] = {}
        self._json_cache: dict[str, dict] = {}
        normals = np.stack([p.normal for p in self.planes])
        self._plane_n = normals
        self._plane_d = np.array([p.normal @ p.origin for p in self.planes])

    @classmethod
    def load(cls, out_dir: str | Path) -> City:
        """Load a city written by generate_city."""
        root = Path(out_dir)
        path = root / "scene.json"
        if not path.exists():
            raise FileNotFoundError(f"No synthetic city at {root}: {path} is missing.")
        return cls(root, json.loads(path.read_text()))

    def _meta(self, name: str) -> dict:
        if name not in self.images:
            raise KeyError(f"Image {name!r} is not part of the synthetic city at {self.root}.")
        return self.images[name]

    @property
    def names(self) -> list[str]:
        """All image names (db then queries)."""
        return self.names_db + self.names_query

    def camera(self, name: str) -> pycolmap.Camera:
        """PINHOLE pycolmap camera (COLMAP pixel convention) of an image."""
        c = self._meta(name)["camera"]
        return pycolmap.Camera(
            model="PINHOLE", width=c["width"], height=c["height"], params=c["params"]
        )

    def K(self, name: str) -> np.ndarray:
        """3x3 intrinsics in hloc pixel convention (principal point - 0.5)."""
        return intrinsics_matrix(self._meta(name)["camera"]["params"])

    def Rt(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """cam_from_world rotation matrix and translation."""
        m = self._meta(name)
        qw, qx, qy, qz = m["qvec"]
        R = pycolmap.Rotation3d(np.array([qx, qy, qz, qw])).matrix()
        return R, np.asarray(m["tvec"], float)

    def pose(self, name: str) -> pycolmap.Rigid3d:
        """cam_from_world pose."""
        m = self._meta(name)
        qw, qx, qy, qz = m["qvec"]
        return pycolmap.Rigid3d(
            pycolmap.Rotation3d(np.array([qx, qy, qz, qw])), np.asarray(m["tvec"], float)
        )

    def image_path(self, name: str) -> Path:
        """Path of the rendered image."""
        self._meta(name)
        return self.root / "images" / name

    def image(self, name: str) -> np.ndarray:
        """RGB uint8 image."""
        img = cv2.imread(str(self.image_path(name)), cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"Cannot read image {self.image_path(name)}.")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def _gt(self, name: str) -> dict:
        if name not in self._gt_cache:
            self._meta(name)
            path = self.root / "gt" / (name.replace("/", "-") + ".npz")
            with np.load(path) as z:
                self._gt_cache[name] = {k: z[k] for k in z.files}
        return self._gt_cache[name]

    def depth(self, name: str) -> np.ndarray:
        """(H, W) float32 z-depth, inf where there is no surface."""
        return self._gt(name)["depth"]

    def plane_id(self, name: str) -> np.ndarray:
        """(H, W) int16 facade plane id, -1 elsewhere."""
        return self._gt(name)["plane_id"]

    def surface_id(self, name: str) -> np.ndarray:
        """(H, W) int16 id of any plane (facade, ground, pole, lamp), -1 for sky."""
        return self._gt(name)["surface_id"]

    def _json(self, key: str) -> dict:
        if key not in self._json_cache:
            self._json_cache[key] = json.loads((self.root / "gt" / f"{key}.json").read_text())
        return self._json_cache[key]

    def windows(self, name: str) -> np.ndarray:
        """(M, 4, 2) float32 visible GT window quads (TL, TR, BR, BL), hloc convention."""
        self._meta(name)
        q = self._json("windows").get(name, [])
        return np.asarray(q, np.float32).reshape(-1, 4, 2)

    def window_meta(self, name: str) -> list[dict]:
        """Per visible window: id, plane, kind, visible_fraction, lit (same order as windows())."""
        return self._json("windows_meta").get(name, [])

    def vps(self, name: str) -> dict:
        """Ground-truth vanishing points of an image (see docs/design.md)."""
        self._meta(name)
        return self._json("vps")[name]

    def project(self, name: str, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (N, 3) -> hloc pixel coordinates (N, 2) and z-depth (N,)."""
        X = np.asarray(X, float).reshape(-1, 3)
        R, t = self.Rt(name)
        Xc = X @ R.T + t
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = (Xc @ self.K(name).T)[:, :2] / z[:, None]
        return xy, z

    def backproject(self, name: str, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lift hloc pixel coordinates (N, 2) to world points (N, 3) using the exact surfaces."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        depth, sid = self.depth(name), self.surface_id(name).astype(np.int64)
        h, w = depth.shape
        ix, iy = np.round(xy[:, 0]).astype(np.int64), np.round(xy[:, 1]).astype(np.int64)
        inb = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        ixc, iyc = np.clip(ix, 0, w - 1), np.clip(iy, 0, h - 1)
        s = np.where(inb, sid[iyc, ixc], -1)
        zmap = np.where(inb, depth[iyc, ixc], np.inf)
        valid = inb & (s >= 0) & np.isfinite(zmap)
        R, t = self.Rt(name)
        rays = np.c_[xy, np.ones(len(xy))] @ np.linalg.inv(self.K(name)).T  # z = 1
        sc = np.clip(s, 0, None)
        n_c = self._plane_n[sc] @ R.T
        d_c = self._plane_d[sc] + n_c @ t
        with np.errstate(divide="ignore", invalid="ignore"):
            zp = d_c / np.sum(n_c * rays, 1)
        # exact plane depth unless the nearest pixel belongs to another surface at this subpixel
        good = np.isfinite(zp) & (np.abs(zp - zmap) < 0.05 * zmap)
        z = np.where(good, zp, zmap)
        z = np.where(valid, z, np.nan)
        Xc = rays * z[:, None]
        X = (Xc - t) @ R
        return X, valid

    def gt_matches(
        self,
        name0: str,
        name1: str,
        kp0: np.ndarray,
        kp1: np.ndarray,
        thresh: float = 2.0,
        depth_tol: float = 0.03,
    ) -> np.ndarray:
        """(M, 2) indices of mutual nearest reprojections within thresh px, occlusion-checked."""
        kp0 = np.asarray(kp0, float).reshape(-1, 2)
        kp1 = np.asarray(kp1, float).reshape(-1, 2)
        if len(kp0) == 0 or len(kp1) == 0:
            return np.zeros((0, 2), np.int64)
        X, valid = self.backproject(name0, kp0)
        xy1, z1 = self.project(name1, np.where(valid[:, None], X, 0.0))
        d1 = self.depth(name1)
        h, w = d1.shape
        ix = np.round(np.nan_to_num(xy1[:, 0], nan=-1)).astype(np.int64)
        iy = np.round(np.nan_to_num(xy1[:, 1], nan=-1)).astype(np.int64)
        inb = valid & (z1 > 0) & (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        zref = np.full(len(kp0), np.inf)
        zref[inb] = d1[iy[inb], ix[inb]]
        vis = inb & np.isfinite(zref) & (np.abs(z1 - zref) < depth_tol * zref + 0.02)
        idx0 = np.nonzero(vis)[0]
        if len(idx0) == 0:
            return np.zeros((0, 2), np.int64)
        proj = xy1[idx0]
        dist, j = cKDTree(kp1).query(proj, distance_upper_bound=thresh)
        _, back = cKDTree(proj).query(kp1)
        ok = np.isfinite(dist)
        ok[ok] = back[j[ok]] == np.nonzero(ok)[0]
        return np.stack([idx0[ok], j[ok]], 1).astype(np.int64)

    def relative_pose(self, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) mapping camera-0 coordinates to camera-1 coordinates."""
        R0, t0 = self.Rt(name0)
        R1, t1 = self.Rt(name1)
        R = R1 @ R0.T
        return R, t1 - R @ t0

    def copy_conf(self) -> dict:
        """A copy of the generation conf."""
        return copy.deepcopy(self.conf)
