"""Deterministic day/night synthetic city with exact ground truth: the generator.

``synth.loader.City`` reads what it writes.
"""

from __future__ import annotations

import json
import time
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from tqdm import tqdm

from .. import logger
from . import textures as tx
from .loader import intrinsics_matrix
from .render import Lighting, PlaneTex, build_id_mips, build_mips, render_view, sensor, shade_map
from .scene import (
    Plane,
    Window,
    box_planes,
    camera_pose,
    db_cameras,
    ground_planes,
    lamp_planes,
    make_buildings,
    make_lamps,
    perturb_camera,
)

default_conf: dict = {
    "seed": 0,
    "num_db": 40,
    "num_queries_day": 20,
    "num_queries_night": 20,
    "width": 800,
    "height": 600,
    "focal_factor": 0.8,  # fx = fy = focal_factor * width for the database camera
    "query_focal_range": [0.9, 1.15],  # query focal = db focal * U(range)
    "segment_lengths": [70.0, 60.0],
    "segment_headings_deg": [0.0, 35.0],
    "street_width": 14.0,  # facade to facade
    "corner_margin": 10.0,
    "building_length": [8.0, 16.0],
    "alley_prob": 0.3,
    "storeys": [2, 5],
    "tpm": 48.0,  # texels per metre of facade / ground textures
    "tpm_lo": 4.0,  # texels per metre of the lighting maps
    "ground_patch": 8.0,
    "lamp_spacing": 15.0,
    "lamp_height": 5.5,
    "lamp_intensity": 0.25,  # ~ 8000 cd in units where 1.0 irradiance ~ 33 klx
    "sun_elevation_deg": 40.0,
    "sun_azimuth_deg": None,  # None: drawn from the seed
    "lit_fraction": [0.3, 0.6],
    "window_emission": [0.006, 0.02],
    "query_offset_m": [0.5, 3.0],
    "query_rotation_deg": [3.0, 20.0],
    "day_exposure_percentile": 90.0,
    "night_exposure_percentile": 97.0,
    "exposure_target": 0.85,
    "nominal_scale": 0.85,  # exposure scale of a typical day image (gain 1)
    "max_exposure_factor": 32.0,  # long exposures (night photos are often ~1/4 s)
    "max_gain": 8.0,
    "blur_sigma": 0.4,
    "night_extra_blur": 0.5,
    "full_well": 4000.0,
    "read_noise_e": 3.0,
    "window_min_visible": 0.6,  # fraction of a window's area that must be visible
    "window_min_area": 30.0,  # px^2
    "vp_min_fraction": 0.01,  # facade must cover this fraction of the image to count
}

tiny_conf: dict = {
    **default_conf,
    "num_db": 6,
    "num_queries_day": 2,
    "num_queries_night": 2,
    "width": 320,
    "height": 240,
    "segment_lengths": [40.0, 25.0],
    "tpm": 32.0,
}

# the default database with three times the queries: one query is 1.7 points, not 5
large_conf: dict = {**default_conf, "num_queries_day": 60, "num_queries_night": 60}

CITY_CONFS: dict[str, dict] = {"default": default_conf, "tiny": tiny_conf, "large": large_conf}

KINDS = {"db": 0, "query_day": 1, "query_night": 2}


def _rng(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), *[int(k) for k in keys]])


def _sun_dir(conf: dict, rng: np.random.Generator) -> np.ndarray:
    az = conf["sun_azimuth_deg"]
    az = np.radians(rng.uniform(0, 360) if az is None else az)
    el = np.radians(conf["sun_elevation_deg"])
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def _unit_h(v: np.ndarray) -> np.ndarray:
    """Unit-norm homogeneous vector with a canonical sign (last coordinate >= 0)."""
    v = np.asarray(v, float)
    v = v / np.linalg.norm(v)
    ref = v[2] if abs(v[2]) > 1e-12 else v[np.argmax(np.abs(v))]
    return v if ref >= 0 else -v


def _save_npz(path: Path, **arrays: np.ndarray) -> None:
    """np.savez with fast (level 1) deflate compression."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for k, a in arrays.items():
            info = zipfile.ZipInfo(k + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            # float depth barely compresses: store it; id maps deflate very well
            info.compress_type = zipfile.ZIP_STORED if a.dtype.kind == "f" else zipfile.ZIP_DEFLATED
            for attr in ("compress_level", "_compresslevel"):  # name differs across Pythons
                if hasattr(info, attr):
                    setattr(info, attr, 1)
            with zf.open(info, "w", force_zip64=True) as fd:
                np.lib.format.write_array(fd, np.ascontiguousarray(a), allow_pickle=False)


def build_scene(conf: dict) -> dict:
    """Build the full scene (geometry, windows, lamps, textures, lighting maps)."""
    seed = conf["seed"]
    rng = _rng(seed, 1)
    buildings = make_buildings(conf, rng)
    lamps = make_lamps(conf, _rng(seed, 2))
    light = Lighting(sun_dir=_sun_dir(conf, _rng(seed, 3)))
    tpm = conf["tpm"]
    planes: list[Plane] = []
    textures: dict[str, tuple] = {}
    windows: list[Window] = []
    for b in buildings:
        for e in b.faces:
            p = box_planes(
                b.corners, 0.0, b.height, len(planes), "facade", "", tpm, b.id, edges=[e]
            )[0]
            p.tex = f"facade{p.id}"
            trng = _rng(seed, 100, b.id, e)
            front = e == b.faces[1]
            rgba, wid, specs = tx.facade_texture(
                p.size[0],
                p.size[1],
                tpm,
                trng,
                b.storeys,
                b.material,
                b.colour,
                with_ground_floor=front,
                window_density=1.0 if front else 0.7,
            )
            gid = np.where(wid >= 0, wid + len(windows), -1).astype(np.int16)
            for s in specs:
                c = p.point(np.array([s.u0, s.u1, s.u1, s.u0]), np.array([s.v0, s.v0, s.v1, s.v1]))
                windows.append(Window(len(windows), p.id, c, s.kind, (s.u0, s.v0, s.u1, s.v1)))
            textures[p.tex] = (rgba, gid)
            planes.append(p)
    num_facades = len(planes)
    planes += lamp_planes(lamps, len(planes), tpm)
    n_tile = int(round(conf["ground_patch"] * tpm))
    planes += ground_planes(buildings, len(planes), n_tile / tpm, tpm)
    textures["ground"] = (tx.ground_tile(n_tile, tpm, _rng(seed, 4)), None)
    textures["pole"] = (tx.metal_texture(64, 64, _rng(seed, 5)), None)
    textures["lamp"] = (tx.metal_texture(16, 16, _rng(seed, 6), (230, 230, 220)), None)
    # render-ready layers
    mip_cache: dict[str, tuple] = {}
    for key, (rgba, gid) in textures.items():
        mips = build_mips(rgba, wrap=key == "ground")
        mip_cache[key] = (mips, build_id_mips(gid, len(mips)) if gid is not None else None)
    texs = []
    mrng = _rng(seed, 7)
    for p in planes:
        mod = None
        tpm_lo = conf["tpm_lo"]
        if p.kind == "ground":
            tpm_lo = 2.0
            shape = (int(np.ceil(p.size[1] * tpm_lo)), int(np.ceil(p.size[0] * tpm_lo)))
            mod = (1 + 0.2 * tx.value_noise(shape, mrng, cell=8, octaves=3)).astype(np.float32)
        mips, idm = mip_cache[p.tex]
        texs.append(
            PlaneTex(
                mips,
                idm,
                shade_map(p, tpm_lo, light, lamps, buildings, False, mod),
                shade_map(p, tpm_lo, light, lamps, buildings, True, mod),
                tpm_lo,
            )
        )
    return {
        "buildings": buildings,
        "lamps": lamps,
        "light": light,
        "planes": planes,
        "texs": texs,
        "windows": windows,
        "num_facades": num_facades,
    }


def _image_gt(
    scene: dict,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    depth: np.ndarray,
    sid: np.ndarray,
    conf: dict,
) -> tuple[list, list, dict]:
    """Visible window quads (with ids / visibility) and vanishing points for one view."""
    h, w = depth.shape
    nf = scene["num_facades"]
    planes = scene["planes"]
    counts = np.bincount(sid[(sid >= 0) & (sid < nf)].ravel(), minlength=nf)
    visible = np.nonzero(counts > 0)[0]
    quads, meta = [], []
    g = (np.arange(6) + 0.5) / 6
    gu, gv = np.meshgrid(g, g)
    for win in scene["windows"]:
        if counts[win.plane] == 0:
            continue
        p = planes[win.plane]
        u0, v0, u1, v1 = win.uv
        X = p.point(u0 + gu.ravel() * (u1 - u0), v0 + gv.ravel() * (v1 - v0))
        Xc = X @ R.T + t
        if (Xc[:, 2] <= 0.05).any():
            continue
        xy = (Xc @ K.T)[:, :2] / Xc[:, 2:3]
        ix, iy = np.round(xy[:, 0]).astype(int), np.round(xy[:, 1]).astype(int)
        inb = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        ok = np.zeros(len(X), bool)
        ok[inb] = (sid[iy[inb], ix[inb]] == win.plane) & (
            np.abs(depth[iy[inb], ix[inb]] - Xc[inb, 2]) < 1e-3 * Xc[inb, 2] + 1e-3
        )
        frac = ok.mean()
        if frac < conf["window_min_visible"]:
            continue
        Cc = win.corners @ R.T + t
        q = (Cc @ K.T)[:, :2] / Cc[:, 2:3]
        area = 0.5 * abs(np.sum(q[:, 0] * np.roll(q[:, 1], -1) - np.roll(q[:, 0], -1) * q[:, 1]))
        if area < conf["window_min_area"]:
            continue
        quads.append(q.tolist())
        meta.append(
            {"id": win.id, "plane": win.plane, "kind": win.kind, "visible_fraction": float(frac)}
        )
    big = [int(i) for i in visible if counts[i] >= conf["vp_min_fraction"] * w * h]
    groups: list[tuple[float, list[int]]] = []
    for i in big:
        o = planes[i].orientation_deg
        for go, ids in groups:
            if min(abs(o - go), 180 - abs(o - go)) < 1.0:
                ids.append(i)
                break
        else:
            groups.append((o, [i]))
    vps = {
        "vertical": _unit_h(K @ R @ np.array([0.0, 0.0, 1.0])).tolist(),
        "horizontal": [_unit_h(K @ R @ planes[ids[0]].ex).tolist() for _, ids in groups],
        "horizontal_plane_ids": [ids for _, ids in groups],
        "orientations_deg": [round(go, 6) for go, _ in groups],
        "plane_ids": [int(i) for i in visible],
    }
    return quads, meta, vps


def render_image(
    scene: dict,
    conf: dict,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    kind: str,
    index: int,
    night: bool | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
    """Render one view -> (RGB uint8, depth, surface id, lit window ids, exposure info).

    `kind`/`index` seed the per-image randomness (lit windows, noise); `night` overrides the
    lighting (default: night for 'query_night'), e.g. to render the day twin of a night query.
    """
    night = kind == "query_night" if night is None else night
    nwin = len(scene["windows"])
    irng = _rng(conf["seed"], 20, KINDS[kind], index)
    emission = np.zeros((nwin, 3), np.float32)
    lit = np.zeros(0, int)
    if night:
        frac = irng.uniform(*conf["lit_fraction"])
        lit = np.nonzero(irng.random(nwin) < frac)[0]
        cols = np.array([[1.0, 0.72, 0.42], [1.0, 0.85, 0.65], [0.85, 0.9, 1.0]])
        which = irng.choice(3, size=len(lit), p=[0.5, 0.35, 0.15])
        emission[lit] = cols[which] * irng.uniform(*conf["window_emission"], len(lit))[:, None]
    interior = _rng(conf["seed"], 13).uniform(0.02, 0.08, nwin)
    table = {"interior": interior, "emission": emission}
    rad, depth, sid = render_view(
        scene["planes"],
        scene["texs"],
        K,
        R,
        t,
        conf["width"],
        conf["height"],
        night,
        scene["light"],
        table,
    )
    img, expo = sensor(rad, irng, night, conf)
    return img, depth, sid, lit, expo


def _views(conf: dict, cams: list[dict], db_params: list[float]) -> list[tuple]:
    """(name, kind, camera, PINHOLE params, reference db image) of every image to render."""
    seed, W, H = conf["seed"], conf["width"], conf["height"]
    views = [(f"db/{i:04d}.png", "db", c, db_params, None) for i, c in enumerate(cams)]
    for kind, n, key in (
        ("query_day", conf["num_queries_day"], 11),
        ("query_night", conf["num_queries_night"], 12),
    ):
        r = _rng(seed, key)
        for i in range(n):
            ref = int(r.integers(len(cams)))
            c = perturb_camera(cams[ref], conf, r)
            f = db_params[0] * r.uniform(*conf["query_focal_range"])
            sub = "day" if kind == "query_day" else "night"
            views.append(
                (f"query/{sub}/{i:04d}.png", kind, c, [f, f, W / 2, H / 2], f"db/{ref:04d}.png")
            )
    return views


def _render_to_disk(out: Path, scene: dict, conf: dict, view: tuple, vi: int) -> dict:
    """Render one view, write its image and depth / id maps; its metadata and GT windows / VPs.

    The view index keys the per-image randomness.
    """
    name, kind, cam, params, ref = view
    R, t = camera_pose(cam)
    K = intrinsics_matrix(params)
    img, depth, sid, lit, expo = render_image(scene, conf, K, R, t, kind, vi)
    path = out / "images" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    nf = scene["num_facades"]
    plane_id = np.where((sid >= 0) & (sid < nf), sid, -1).astype(np.int16)
    _save_npz(
        out / "gt" / (name.replace("/", "-") + ".npz"),
        depth=depth,
        plane_id=plane_id,
        surface_id=sid.astype(np.int16),
    )
    quads, wmeta, vps = _image_gt(scene, K, R, t, depth, sid, conf)
    lit_set = set(lit.tolist())
    for m in wmeta:
        m["lit"] = m["id"] in lit_set
    q = pycolmap.Rotation3d(R).quat  # xyzw
    W, H = conf["width"], conf["height"]
    meta = {
        "kind": kind,
        "camera": {
            "model": "PINHOLE",
            "width": W,
            "height": H,
            "params": [float(x) for x in params],
        },
        "qvec": [float(q[3]), float(q[0]), float(q[1]), float(q[2])],
        "tvec": [float(x) for x in t],
        "center": [float(x) for x in cam["center"]],
        "mode": cam["mode"],
        "ref_db": ref,
        "lit_windows": lit.tolist(),
        "index": vi,
        "exposure": expo,
    }
    return {"meta": meta, "windows": quads, "windows_meta": wmeta, "vps": vps}


def _write_reference(out: Path, images_meta: dict, conf: dict, db_params: list[float]) -> None:
    """The COLMAP model of the database images (known poses, one PINHOLE camera, no points)."""
    rec = pycolmap.Reconstruction()
    cam_db = pycolmap.Camera(
        model="PINHOLE", width=conf["width"], height=conf["height"], params=db_params, camera_id=1
    )
    rec.add_camera_with_trivial_rig(cam_db)
    img_id = 1
    for name, m in images_meta.items():
        if m["kind"] != "db":
            continue
        qw, qx, qy, qz = m["qvec"]
        pose = pycolmap.Rigid3d(
            pycolmap.Rotation3d(np.array([qx, qy, qz, qw])), np.asarray(m["tvec"])
        )
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=name, camera_id=1, image_id=img_id), pose
        )
        img_id += 1
    (out / "sfm_reference").mkdir(parents=True, exist_ok=True)
    rec.write(str(out / "sfm_reference"))


def _write_queries(out: Path, images_meta: dict) -> None:
    """queries_with_intrinsics.txt and gt_poses.txt (world-to-camera) of the query images."""
    queries = [(n, m) for n, m in images_meta.items() if m["kind"] != "db"]
    with open(out / "queries_with_intrinsics.txt", "w") as fd:
        for n, m in queries:
            c = m["camera"]
            fd.write(
                f"{n} PINHOLE {c['width']} {c['height']} "
                + " ".join(f"{x:.10g}" for x in c["params"])
                + "\n"
            )
    with open(out / "gt_poses.txt", "w") as fd:
        for n, m in queries:
            fd.write(n + " " + " ".join(f"{x:.12g}" for x in m["qvec"] + m["tvec"]) + "\n")


def _scene_description(scene: dict, conf: dict, images_meta: dict) -> dict:
    """The content of scene.json: conf, planes, buildings, windows, lamps, light, images."""
    return {
        "conf": conf,
        "num_facades": scene["num_facades"],
        "planes": [p.to_dict() for p in scene["planes"]],
        "buildings": [
            {
                "id": b.id,
                "corners": b.corners.tolist(),
                "height": b.height,
                "storeys": b.storeys,
                "material": b.material,
                "colour": list(b.colour),
                "faces": b.faces,
            }
            for b in scene["buildings"]
        ],
        "windows": [
            {
                "id": w.id,
                "plane": w.plane,
                "corners": w.corners.tolist(),
                "kind": w.kind,
                "uv": list(w.uv),
            }
            for w in scene["windows"]
        ],
        "lamps": scene["lamps"],
        "sun_dir": scene["light"].sun_dir.tolist(),
        "images": images_meta,
        "pixel_convention": "queries/model: COLMAP (+0.5); gt json/npz: hloc (pixel centre = 0)",
        "depth": "z-depth in the camera frame (metres)",
    }


def generate_city(out_dir: str | Path, conf: dict | None = None) -> Path:
    """Generate the synthetic city (images, reference model, ground truth) into out_dir."""
    conf = {**default_conf, **(conf or {})}
    out = Path(out_dir)
    t_start = time.time()
    scene = build_scene(conf)
    f_db = conf["focal_factor"] * conf["width"]
    db_params = [f_db, f_db, conf["width"] / 2, conf["height"] / 2]  # COLMAP principal point
    views = _views(conf, db_cameras(conf, _rng(conf["seed"], 10)), db_params)
    (out / "gt").mkdir(parents=True, exist_ok=True)
    gt: dict[str, dict] = {"meta": {}, "windows": {}, "windows_meta": {}, "vps": {}}
    for vi, view in enumerate(tqdm(views, desc="rendering city")):
        for key, value in _render_to_disk(out, scene, conf, view, vi).items():
            gt[key][view[0]] = value
    _write_reference(out, gt["meta"], conf, db_params)
    _write_queries(out, gt["meta"])
    for key in ("windows", "windows_meta", "vps"):
        (out / "gt" / f"{key}.json").write_text(json.dumps(gt[key]))
    desc = _scene_description(scene, conf, gt["meta"])
    (out / "scene.json").write_text(json.dumps(desc))
    logger.info(
        "Generated synthetic city (%d images) in %s in %.1f s.",
        len(views),
        out,
        time.time() - t_start,
    )
    return out
