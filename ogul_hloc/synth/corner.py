"""A building corner rendered with exact vanishing points, window quads and plane columns.

One small image per call (the city is ``synth.city``), for the geometry tests and benchmark.
World frame: X, Z horizontal, Y down (gravity). A box-shaped building with two visible faces
(plane z=0 spanned by X, plane x=0 spanned by Z) is seen from a camera at its corner.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["SyntheticRender", "render_corner", "rotation_from_angles"]


@dataclass
class SyntheticRender:
    """One render and its exact ground truth."""

    image: np.ndarray  # (H, W) uint8
    K: np.ndarray  # (3, 3)
    R: np.ndarray  # world -> camera rotation
    vp_vertical: np.ndarray  # (3,) pixel homogeneous, unit norm
    vp_horizontal: np.ndarray  # (P, 3), one per visible face
    windows: np.ndarray  # (M, 4, 2) TL, TR, BR, BL
    window_face: np.ndarray  # (M,) index into vp_horizontal
    plane_id: np.ndarray  # (H, W) int16, face index or -1
    column_gt: np.ndarray  # (W,) face index per column (majority of plane_id) or -1


def rotation_from_angles(yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """World->camera rotation for a camera turned by yaw (about Y), pitch (about X), roll."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    cam_to_world = ry @ rx @ rz
    return cam_to_world.T


def _unit(v: np.ndarray) -> np.ndarray:
    v = v / np.linalg.norm(v)
    return v * (-1 if (v[2] < 0 if abs(v[2]) > 1e-12 else v[0] < 0) else 1)


def render_corner(
    width: int = 640,
    height: int = 480,
    focal: float = 500.0,
    yaw: float = 45.0,
    pitch: float = -8.0,
    roll: float = 0.0,
    distance: float = 14.0,
    faces: tuple[int, ...] = (0, 1),
    noise: float = 3.0,
    seed: int = 0,
) -> SyntheticRender:
    """Render a building corner with window grids on the visible faces; exact GT returned."""
    rng = np.random.default_rng(seed)
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]])
    R = rotation_from_angles(yaw, pitch, roll)
    # camera centre: look along the yaw direction toward the corner at the origin
    fwd = R.T @ np.array([0, 0, 1.0])
    centre = -distance * fwd
    centre[1] = -6.0  # eye 6 m above the ground
    t = -R @ centre

    def project(X: np.ndarray) -> np.ndarray:
        x = (K @ (R @ X.T + t[:, None])).T
        return x[:, :2] / x[:, 2:3]

    height_m, length_m = 18.0, 16.0
    axes = [np.array([1.0, 0, 0]), np.array([0, 0, 1.0])]  # face 0 along X, face 1 along Z
    img = np.full((height, width), 200, np.float32)
    # sky gradient, ground
    img[:] = np.linspace(225, 185, height, dtype=np.float32)[:, None]
    plane_id = np.full((height, width), -1, np.int16)
    windows, wface = [], []
    for fi in faces:
        quads = _draw_face(img, plane_id, project, axes[fi], fi, length_m, height_m)
        windows += quads
        wface += [fi] * len(quads)
    img += rng.normal(0, noise, img.shape).astype(np.float32)
    img = cv2.GaussianBlur(img, (3, 3), 0.7)
    image = np.clip(img, 0, 255).astype(np.uint8)

    windows = np.asarray(windows, np.float64).reshape(-1, 4, 2)
    windows = _order_quads(windows).astype(np.float32)
    vv = _unit(K @ R @ np.array([0, 1.0, 0]))
    vh = np.array([_unit(K @ R @ axes[fi]) for fi in faces])
    inside = (
        (windows[..., 0] >= 0).all(1)
        & (windows[..., 0] <= width - 1).all(1)
        & (windows[..., 1] >= 0).all(1)
        & (windows[..., 1] <= height - 1).all(1)
    )
    col_gt = np.full(width, -1, np.int64)
    for j, fi in enumerate(faces):
        col_gt[(plane_id == fi).sum(0) > 0] = j
    pid = plane_id.copy()
    for j, fi in enumerate(faces):
        pid[plane_id == fi] = j
    face_idx = np.array([faces.index(f) for f in wface], np.int64)
    return SyntheticRender(
        image=image,
        K=K,
        R=R,
        vp_vertical=vv,
        vp_horizontal=vh,
        windows=windows[inside],
        window_face=face_idx[inside],
        plane_id=pid,
        column_gt=col_gt,
    )


def _draw_face(
    img: np.ndarray,
    plane_id: np.ndarray,
    project: Callable[[np.ndarray], np.ndarray],
    a: np.ndarray,
    fi: int,
    length_m: float,
    height_m: float,
) -> list[np.ndarray]:
    """Draw face fi (along axis a) with its 5 x 6 window grid and floor bands into img and
    plane_id (anti-aliased, 1/16 px); returns the projected window corners (world order)."""
    sh = 4
    scale = 1 << sh
    corners = np.array(
        [np.zeros(3), a * length_m, a * length_m + [0, -height_m, 0], [0, -height_m, 0]]
    )
    pts = np.round(project(corners) * scale).astype(np.int32)
    shade = 120 + 40 * fi
    cv2.fillPoly(img, [pts], float(shade), lineType=cv2.LINE_AA, shift=sh)
    cv2.fillPoly(plane_id, [pts], int(fi), shift=sh)
    windows = []
    for row in range(5):
        y0, y1 = -2.5 - row * 3.2, -2.5 - row * 3.2 - 1.8
        for col in range(6):
            s0 = 1.4 + col * 2.4
            s1 = s0 + 1.3
            q = np.array(
                [a * s0 + [0, y1, 0], a * s1 + [0, y1, 0], a * s1 + [0, y0, 0], a * s0 + [0, y0, 0]]
            )
            qi = project(q)  # TL, TR, BR, BL in world order; the caller fixes the image order
            cv2.fillPoly(
                img,
                [np.round(qi * scale).astype(np.int32)],
                45.0 + 10 * fi,
                lineType=cv2.LINE_AA,
                shift=sh,
            )
            windows.append(qi)
    for row in range(6):  # floor bands
        yb = -1.2 - row * 3.2
        seg = project(np.array([[0, yb, 0], a * length_m + [0, yb, 0]]))
        cv2.line(
            img,
            tuple(np.round(seg[0] * scale).astype(int)),
            tuple(np.round(seg[1] * scale).astype(int)),
            float(shade - 35),
            2,
            cv2.LINE_AA,
            shift=sh,
        )
    return windows


def _order_quads(q: np.ndarray) -> np.ndarray:
    """Reorder 4-point quads to TL, TR, BR, BL (by image position)."""
    c = q.mean(1, keepdims=True)
    ang = np.arctan2(q[..., 1] - c[..., 1], q[..., 0] - c[..., 0])  # y down: clockwise order
    o = np.argsort(ang, axis=1)
    q = np.take_along_axis(q, o[..., None], axis=1)  # starts near angle -pi: left/top-left
    # rotate so that the first corner is the one with the smallest x + y (top-left)
    first = np.argmin(q[..., 0] + q[..., 1], axis=1)
    idx = (first[:, None] + np.arange(4)[None]) % 4
    return np.take_along_axis(q, idx[..., None], axis=1)
