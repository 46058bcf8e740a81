"""Scene layout of the synthetic city: buildings, facade planes, windows, lamps, cameras."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import textures as tx

Z_UP = np.array([0.0, 0.0, 1.0])


@dataclass
class Plane:
    """A textured planar rectangle: X(u, v) = origin + u * ex + v * ey, u in [0, w], v in [0, h]."""

    id: int
    kind: str  # 'facade' | 'ground' | 'pole' | 'lamp'
    origin: np.ndarray
    ex: np.ndarray
    ey: np.ndarray
    size: tuple[float, float]
    tex: str  # key into the texture store
    tpm: float  # texels per metre of the texture
    building: int = -1
    wrap: bool = False
    emissive: float = 0.0  # night emission radiance (lamp glass)

    def __post_init__(self):
        self.origin = np.asarray(self.origin, float)
        self.ex = np.asarray(self.ex, float)
        self.ey = np.asarray(self.ey, float)
        self._normal = np.cross(self.ey, self.ex)

    @property
    def normal(self) -> np.ndarray:
        """Outward unit normal (ey x ex)."""
        return self._normal

    @property
    def orientation_deg(self) -> float:
        """Horizontal direction of ex, in degrees modulo 180 (facade orientation class)."""
        return float(np.degrees(np.arctan2(self.ex[1], self.ex[0])) % 180.0)

    def point(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """3D points at plane coordinates (metres)."""
        u = np.asarray(u, float)[..., None]
        v = np.asarray(v, float)[..., None]
        return self.origin + u * self.ex + v * self.ey

    def corners(self) -> np.ndarray:
        """(4, 3) corners TL, TR, BR, BL."""
        w, h = self.size
        return self.point(np.array([0, w, w, 0]), np.array([0, 0, h, h]))

    def to_dict(self) -> dict:
        """JSON-serialisable description."""
        return {
            "id": self.id,
            "kind": self.kind,
            "origin": self.origin.tolist(),
            "ex": self.ex.tolist(),
            "ey": self.ey.tolist(),
            "normal": self.normal.tolist(),
            "size": list(self.size),
            "tex": self.tex,
            "tpm": self.tpm,
            "building": self.building,
            "wrap": self.wrap,
            "emissive": self.emissive,
        }

    @staticmethod
    def from_dict(d: dict) -> Plane:
        """Inverse of to_dict."""
        return Plane(
            d["id"],
            d["kind"],
            np.asarray(d["origin"], float),
            np.asarray(d["ex"], float),
            np.asarray(d["ey"], float),
            tuple(d["size"]),
            d["tex"],
            d["tpm"],
            d.get("building", -1),
            d.get("wrap", False),
            d.get("emissive", 0.0),
        )


@dataclass
class Building:
    """Extruded footprint (CCW corners, (4, 2)) of height `height`."""

    id: int
    corners: np.ndarray
    height: float
    storeys: list[float]
    material: str
    colour: tuple
    faces: list[int] = field(default_factory=list)  # footprint edges that get facades


@dataclass
class Window:
    """A GT window: facade plane id and 3D corners TL, TR, BR, BL (seen from outside)."""

    id: int
    plane: int
    corners: np.ndarray
    kind: str
    uv: tuple[float, float, float, float]  # u0, v0, u1, v1 in plane metres (outer frame)


def box_planes(
    corners2d: np.ndarray,
    z0: float,
    z1: float,
    first_id: int,
    kind: str,
    tex: str,
    tpm: float,
    building: int = -1,
    edges: list[int] | None = None,
) -> list[Plane]:
    """Vertical planes of an extruded CCW footprint between heights z0 and z1."""
    out = []
    n = len(corners2d)
    for i in range(n) if edges is None else edges:
        a, b = corners2d[i], corners2d[(i + 1) % n]
        e = np.r_[b - a, 0.0]
        length = float(np.linalg.norm(e))
        out.append(
            Plane(
                first_id + len(out),
                kind,
                np.r_[a, z1],
                e / length,
                np.array([0.0, 0.0, -1.0]),
                (length, z1 - z0),
                tex,
                tpm,
                building,
            )
        )
    return out


def _rect(
    p0: np.ndarray,
    d: np.ndarray,
    l: np.ndarray,
    a: float,
    b: float,
    lat0: float,
    lat1: float,
) -> np.ndarray:
    """CCW rectangle spanning [a, b] along d and [lat0, lat1] along l from p0."""
    pts = [
        p0 + a * d + lat0 * l,
        p0 + b * d + lat0 * l,
        p0 + b * d + lat1 * l,
        p0 + a * d + lat1 * l,
    ]
    pts = np.array(pts)
    area = 0.5 * np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
    return pts if area > 0 else pts[::-1].copy()


def street_segments(conf: dict) -> list[tuple[np.ndarray, float, float]]:
    """(start point, heading rad, length) of each street segment (a polyline)."""
    segs = []
    p = np.zeros(2)
    for length, heading in zip(conf["segment_lengths"], conf["segment_headings_deg"]):
        th = np.radians(heading)
        segs.append((p.copy(), th, float(length)))
        p = p + length * np.array([np.cos(th), np.sin(th)])
    return segs


def make_buildings(conf: dict, rng: np.random.Generator) -> list[Building]:
    """Rows of buildings along both sides of each street segment, plus two terminating blocks."""
    hw = conf["street_width"] / 2
    blds: list[Building] = []
    segs = street_segments(conf)

    def new_building(fp: np.ndarray, front_edge: int) -> None:
        nst = int(rng.integers(conf["storeys"][0], conf["storeys"][1] + 1))
        gf = rng.uniform(3.6, 4.4)
        up = rng.uniform(2.8, 3.4)
        storeys = [gf] + [up + rng.uniform(-0.05, 0.05) for _ in range(nst - 1)]
        height = sum(storeys) + rng.uniform(0.4, 0.9)
        mat = ["brick", "plaster", "plaster", "stone"][rng.integers(4)]
        colour = tx.PALETTES[mat][rng.integers(len(tx.PALETTES[mat]))]
        # front facade and both sides; the back never faces a street
        faces = [(front_edge + k) % 4 for k in (-1, 0, 1)]
        blds.append(Building(len(blds), fp, height, storeys, mat, colour, faces))

    for si, (p0, th, length) in enumerate(segs):
        d = np.array([np.cos(th), np.sin(th)])
        lft = np.array([-d[1], d[0]])
        for side in (1, -1):
            # at a bend the inner side keeps clear of the corner, the outer side runs up to it
            turn_in = np.sign(segs[si][1] - segs[si - 1][1]) if si > 0 else 0
            turn_out = np.sign(segs[si + 1][1] - segs[si][1]) if si < len(segs) - 1 else 0
            s = 2.0 if si == 0 else (conf["corner_margin"] if turn_in == side else 0.0)
            end = length - (
                2.0 if si == len(segs) - 1 else (conf["corner_margin"] if turn_out == side else 0.0)
            )
            while s < end - 5.0:
                blen = min(rng.uniform(*conf["building_length"]), end - s)
                depth = rng.uniform(10, 14)
                fp = _rect(p0, d, lft, s, s + blen, side * hw, side * (hw + depth))
                # the front edge is the one whose outward normal points at the street centre line
                mids = (fp + np.roll(fp, -1, 0)) / 2
                lat = (mids - p0) @ lft
                front = int(np.argmin(np.abs(lat)))
                new_building(fp, front)
                s += blen
                if rng.random() < conf["alley_prob"]:
                    s += rng.uniform(4.0, 7.0)
    # terminating blocks across the street at both ends
    p0, th, _ = segs[0]
    d = np.array([np.cos(th), np.sin(th)])
    lft = np.array([-d[1], d[0]])
    fp = _rect(p0, d, lft, -14.0, -4.0, -hw - 6, hw + 6)
    new_building(fp, int(np.argmax(((fp + np.roll(fp, -1, 0)) / 2 - p0) @ d)))
    p0, th, length = segs[-1]
    d = np.array([np.cos(th), np.sin(th)])
    lft = np.array([-d[1], d[0]])
    fp = _rect(p0, d, lft, length + 4.0, length + 14.0, -hw - 6, hw + 6)
    new_building(fp, int(np.argmin(((fp + np.roll(fp, -1, 0)) / 2 - p0) @ d)))
    return blds


def make_lamps(conf: dict, rng: np.random.Generator) -> list[dict]:
    """Street lamps on the sidewalks (alternating sides)."""
    hw = conf["street_width"] / 2
    lamps = []
    for p0, th, length in street_segments(conf):
        d = np.array([np.cos(th), np.sin(th)])
        lft = np.array([-d[1], d[0]])
        s = rng.uniform(3, 8)
        side = 1
        while s < length - 2:
            base = p0 + s * d + side * (hw - 1.0) * lft
            head = base - side * 0.7 * lft
            warm = rng.random() < 0.6
            lamps.append(
                {
                    "base": base.tolist(),
                    "height": conf["lamp_height"],
                    "position": [*head.tolist(), conf["lamp_height"] - 0.2],
                    "heading": float(np.arctan2(-side * lft[1], -side * lft[0])),
                    "colour": [1.0, 0.78, 0.5] if warm else [0.95, 0.95, 1.0],
                    "intensity": float(conf["lamp_intensity"] * rng.uniform(0.8, 1.2)),
                }
            )
            s += conf["lamp_spacing"] * rng.uniform(0.85, 1.15)
            side = -side
    return lamps


def lamp_planes(lamps: list[dict], first_id: int, tpm: float) -> list[Plane]:
    """Pole (thin box) and lamp head (box with an emissive bottom) planes for each lamp."""
    out: list[Plane] = []
    for lamp in lamps:
        b = np.asarray(lamp["base"])
        r = 0.08
        sq = b + np.array([[-r, -r], [r, -r], [r, r], [-r, r]])
        out += box_planes(sq, 0.0, lamp["height"], first_id + len(out), "pole", "pole", tpm)
        c = np.asarray(lamp["position"][:2])
        h = lamp["heading"]
        d = np.array([np.cos(h), np.sin(h)])
        lf = np.array([-d[1], d[0]])
        hd = c - 0.35 * d
        fp = np.array(
            [
                hd - 0.45 * d - 0.15 * lf,
                hd + 0.45 * d - 0.15 * lf,
                hd + 0.45 * d + 0.15 * lf,
                hd - 0.45 * d + 0.15 * lf,
            ]
        )
        z1 = lamp["height"]
        z0 = z1 - 0.15
        out += box_planes(fp, z0, z1, first_id + len(out), "pole", "pole", tpm)
        # bottom face, normal -z: ex along d, ey along +lf gives ey x ex = -z
        ex = np.r_[d, 0.0]
        ey = np.r_[lf, 0.0]
        out.append(
            Plane(
                first_id + len(out),
                "lamp",
                np.r_[fp[0], z0],
                ex,
                ey,
                (0.9, 0.3),
                "lamp",
                tpm,
                emissive=1.0,
            )
        )
    return out


def ground_planes(
    buildings: list[Building], first_id: int, tile: float, tpm: float, margin: float = 40.0
) -> list[Plane]:
    """One ground plane (normal +z) covering the city; its texture is a periodic tile."""
    pts = np.concatenate([b.corners for b in buildings])
    lo = np.floor((pts.min(0) - margin) / tile) * tile
    hi = np.ceil((pts.max(0) + margin) / tile) * tile
    return [
        Plane(
            first_id,
            "ground",
            np.array([lo[0], hi[1], 0.0]),
            np.array([1.0, 0, 0]),
            np.array([0, -1.0, 0]),
            (float(hi[0] - lo[0]), float(hi[1] - lo[1])),
            "ground",
            tpm,
            wrap=True,
        )
    ]


def look_rotation(forward: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """cam_from_world rotation for a camera looking along `forward` (world z up), with roll."""
    f = forward / np.linalg.norm(forward)
    r = np.cross(f, Z_UP)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    c, s = np.cos(roll), np.sin(roll)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return Rz @ R


def _path_point(segs: list[tuple[np.ndarray, float, float]], s: float) -> tuple[np.ndarray, float]:
    for p0, th, length in segs:
        if s <= length:
            return p0 + s * np.array([np.cos(th), np.sin(th)]), th
        s -= length
    p0, th, length = segs[-1]
    return p0 + length * np.array([np.cos(th), np.sin(th)]), th


def forward_from(yaw: float, pitch: float) -> np.ndarray:
    """Unit viewing direction from yaw (around z, from +x) and pitch (up positive)."""
    return np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])


def db_cameras(conf: dict, rng: np.random.Generator) -> list[dict]:
    """Database camera centres/orientations walking along the street."""
    segs = street_segments(conf)
    total = sum(s[2] for s in segs)
    n = conf["num_db"]
    hw = conf["street_width"] / 2
    out = []
    modes = [
        "left",
        "right",
        "oblique_left",
        "oblique_right",
        "along",
        "oblique_left",
        "oblique_right",
        "back",
    ]
    ss = np.linspace(4.0, total - 4.0, n) + rng.uniform(-1, 1, n)
    for i, s in enumerate(ss):
        p, th = _path_point(segs, float(np.clip(s, 1, total - 1)))
        lft = np.array([-np.sin(th), np.cos(th)])
        mode = modes[i % len(modes)]
        lat = rng.uniform(-1.5, 1.5)
        if mode in ("left", "oblique_left"):
            lat = rng.uniform(-hw + 3.0, 0.0)  # step back across the street
        elif mode in ("right", "oblique_right"):
            lat = rng.uniform(0.0, hw - 3.0)
        yaw_rel = {
            "left": rng.uniform(70, 100),
            "right": -rng.uniform(70, 100),
            "oblique_left": rng.uniform(30, 55),
            "oblique_right": -rng.uniform(30, 55),
            "along": rng.uniform(-20, 20),
            "back": 180 + rng.uniform(-20, 20),
        }[mode]
        pitch = rng.uniform(8, 20) if mode in ("left", "right") else rng.uniform(3, 14)
        c = np.r_[p + lat * lft, rng.uniform(1.5, 1.8)]
        yaw = th + np.radians(yaw_rel)
        out.append(
            {
                "center": c,
                "yaw": yaw,
                "pitch": np.radians(pitch),
                "roll": np.radians(rng.uniform(-2, 2)),
                "mode": mode,
            }
        )
    return out


def perturb_camera(cam: dict, conf: dict, rng: np.random.Generator) -> dict:
    """Query pose near a database pose: 0.5-3 m offset and a 3-20 degree rotation."""
    segs = street_segments(conf)
    hw = conf["street_width"] / 2
    lo, hi = conf["query_offset_m"]
    dist = rng.uniform(lo, hi)
    ang = rng.uniform(0, 2 * np.pi)
    c = cam["center"] + np.r_[dist * np.cos(ang), dist * np.sin(ang), rng.uniform(-0.25, 0.25)]
    # keep the camera inside the street corridor of the nearest segment
    best = None
    for p0, th, length in segs:
        d = np.array([np.cos(th), np.sin(th)])
        lft = np.array([-d[1], d[0]])
        s = float(np.clip((c[:2] - p0) @ d, 0, length))
        lat = float((c[:2] - p0) @ lft)
        dd = np.linalg.norm(c[:2] - (p0 + s * d + lat * lft)) + max(0.0, abs(lat) - hw)
        if best is None or dd < best[0]:
            best = (dd, p0, d, lft, s, lat)
    _, p0, d, lft, s, lat = best
    lat = float(np.clip(lat, -hw + 2.5, hw - 2.5))  # keep clear of the lamp poles
    c = np.r_[p0 + s * d + lat * lft, np.clip(c[2], 1.3, 2.0)]
    rlo, rhi = conf["query_rotation_deg"]
    mag = np.radians(rng.uniform(rlo, rhi))
    # split the rotation mostly into yaw, some pitch and roll
    w = rng.normal(0, 1, 3) * np.array([1.0, 0.4, 0.2])
    w = w / np.linalg.norm(w) * mag
    pitch = float(np.clip(cam["pitch"] + w[1], np.radians(-2), np.radians(25)))
    return {
        "center": c,
        "yaw": cam["yaw"] + w[0],
        "pitch": pitch,
        "roll": cam["roll"] + w[2],
        "mode": cam["mode"],
    }


def camera_pose(cam: dict) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) cam_from_world for a camera dict."""
    R = look_rotation(forward_from(cam["yaw"], cam["pitch"]), cam["roll"])
    return R, -R @ cam["center"]


def box_shadow(
    points: np.ndarray, direction: np.ndarray, buildings: list[Building], eps: float = 0.05
) -> np.ndarray:
    """True where the ray points + s * direction (s > eps) hits a building box (vectorized)."""
    hit = np.zeros(len(points), bool)
    if len(points) == 0:
        return hit
    for b in buildings:
        c = b.corners
        e1, e2 = c[1] - c[0], c[3] - c[0]
        l1, l2 = np.linalg.norm(e1), np.linalg.norm(e2)
        a1, a2 = e1 / l1, e2 / l2
        rel = points[:, :2] - c[0]
        o = np.stack([rel @ a1, rel @ a2, points[:, 2]], 1)
        dv = np.array([direction[:2] @ a1, direction[:2] @ a2, direction[2]])
        lo = np.array([0.0, 0.0, 0.0])
        hi = np.array([l1, l2, b.height])
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(dv) < 1e-12, 1e-12, dv)
            t0 = (lo - o) * inv
            t1 = (hi - o) * inv
        tmin = np.minimum(t0, t1).max(1)
        tmax = np.maximum(t0, t1).min(1)
        hit |= tmax >= np.maximum(tmin, eps)
    return hit
