"""Image retrieval without downloadable weights: a vocabulary tree (pycolmap's VisualIndex)
trained on the database's own SIFT descriptors, or global descriptors of an hloc-layout file.

``main`` has the shape of hloc's ``pairs_from_retrieval.main``: a descriptors file, the output
pairs file, the number of retrieved images, and query / database selections by prefix, list
or model. A features file of local SIFT descriptors (``features.h5``) is retrieved with the
vocabulary tree; a file of ``global_descriptor`` datasets (hloc's NetVLAD / OpenIBL layout) by
cosine similarity.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
from tqdm import tqdm

from . import logger
from .utils.base_model import merge_confs
from .utils.colmap_output import colmap_output, native_output_silenced
from .utils.io import StoreError, list_h5_names, open_h5
from .utils.parsers import parse_image_list, parse_retrieval, write_pairs

default_vocab_conf: dict[str, Any] = {
    # None: about one word per 100 training descriptors, a power of two in [256, 65536]
    "num_visual_words": None,
    "num_iterations": 10,  # k-means iterations per level
    "num_rounds": 1,  # k-means restarts
    "max_training_descriptors": 500_000,  # random subset of the database's descriptors
    "num_checks": 64,  # nearest-word search effort (build, index and query)
    "num_nearest_neighbors": 5,  # visual words per query descriptor
    "num_verify": 50,  # top images re-ranked by spatial verification (0: off)
    "max_num_features": -1,  # per query image, largest scales first (-1: all)
    "num_threads": -1,
    "seed": 0,
}
SIFT_DIM = 128
# the extract_features preset whose descriptors the vocabulary tree is trained on
TREE_FEATURES = "sift"
EMBEDDING_DIM = 64  # Hamming-embedding bits of pycolmap's VisualIndex
# database images are indexed under ids from here on: a query's own id (1) never collides
DB_ID_OFFSET = 1 << 24


def sift_to_uint8(descriptors: np.ndarray) -> np.ndarray:
    """N×128 L2-normalised (Root)SIFT as COLMAP's uint8 SIFT (×512, clipped at 255)."""
    return np.clip(np.round(np.asarray(descriptors, np.float32) * 512.0), 0, 255).astype(np.uint8)


def _select(
    names: list[str],
    prefix: str | Iterable[str] | None,
    image_list: str | Path | Iterable[str] | None,
    what: str,
    source: Path,
) -> list[str]:
    if image_list is not None:
        wanted = (
            parse_image_list(image_list)
            if isinstance(image_list, (str, Path))
            else [str(n) for n in image_list]
        )
        present = set(names)
        missing = [n for n in wanted if n not in present]
        if missing:
            raise StoreError(
                f"{len(missing)} {what} images are missing from {source}: {missing[:10]}"
            )
        return list(dict.fromkeys(wanted))
    if prefix is not None:
        prefixes = (prefix,) if isinstance(prefix, str) else tuple(prefix)
        out = [n for n in names if n.startswith(prefixes)]
        if not out:
            raise ValueError(f"No {what} image of {source} starts with {prefixes}")
        return out
    return list(names)


def _file_kind(path: Path) -> str:
    """'global' for global_descriptor stores, 'local' for features stores."""
    with open_h5(path) as f:
        for name in sorted(f.names()):
            if "global_descriptor" in f[name]:
                return "global"
            if "descriptors" in f[name]:
                return "local"
    raise StoreError(f"{path} holds neither 'descriptors' nor 'global_descriptor' datasets")


def read_sift(paths: list[Path], name: str) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP keypoints (x+0.5, y+0.5, scale, orientation) and uint8 SIFT (N×128) of an image."""
    for path in paths:
        with open_h5(path) as f:
            if name not in f or "descriptors" not in f[name]:
                continue
            g = f[name]
            if "scales" not in g or "oris" not in g:
                raise StoreError(
                    f"Image '{name}' in {path} has no SIFT scales / oris: the vocabulary tree "
                    "needs SIFT features (extract_features conf 'sift')"
                )
            desc = g["descriptors"][()]
            if desc.ndim != 2 or desc.shape[0] != SIFT_DIM:
                raise StoreError(
                    f"Image '{name}' in {path} has descriptors of shape {desc.shape}; the "
                    f"vocabulary tree works on {SIFT_DIM}-D SIFT (D×N)"
                )
            kp = np.asarray(g["keypoints"][()], np.float32).reshape(-1, 2) + 0.5
            geom = np.concatenate(
                [kp, np.asarray(g["scales"][()], np.float32)[:, None]]
                + [np.asarray(g["oris"][()], np.float32)[:, None]],
                1,
            )
            return np.ascontiguousarray(geom), np.ascontiguousarray(sift_to_uint8(desc.T))
    raise StoreError(
        f"Image '{name}' is missing from the features file(s) {[str(p) for p in paths]}"
    )


def auto_num_words(num_descriptors: int) -> int:
    """A vocabulary size for a training set: ~1 word per 100 descriptors, power of two."""
    k = 2 ** int(np.round(np.log2(max(num_descriptors, 1) / 100.0)))
    return int(np.clip(k, 256, 65536))


def _meta_path(index_path: Path) -> Path:
    return index_path.with_name(index_path.name + ".json")


def build_vocab_tree(
    features: str | Path,
    db_names: list[str],
    index_path: str | Path,
    conf: dict | None = None,
    overwrite: bool = False,
) -> Path:
    """Train a vocabulary tree on the SIFT of db_names, index those images, write index_path.

    The file holds the tree and the inverted file of the database images (ids from
    ``DB_ID_OFFSET`` in db_names order, listed in the ``.json`` next to it). A file already
    there for the same features, images and conf is reused.
    """
    conf = merge_confs(default_vocab_conf, conf or {})
    features, index_path = Path(features), Path(index_path)
    keys = ("num_visual_words", "num_iterations", "num_rounds", "num_checks")
    meta = {
        "features": features.name,  # a name: the outputs folder may move
        "images": hashlib.sha1("\n".join(db_names).encode()).hexdigest(),
        "conf": {k: conf[k] for k in (*keys, "max_training_descriptors", "seed")},
        "id_offset": DB_ID_OFFSET,
        "names": list(db_names),
    }
    meta_path = _meta_path(index_path)
    if not overwrite and index_path.exists() and meta_path.exists():
        if json.loads(meta_path.read_text()) == meta:
            logger.info("Reusing the vocabulary tree %s", index_path)
            return index_path
    if not db_names:
        raise ValueError("No database images to train a vocabulary tree on")
    feats = [read_sift([features], n) for n in tqdm(db_names, desc="read SIFT", unit="img")]
    data = np.concatenate([d for _, d in feats])
    if len(data) < 1000:
        raise ValueError(
            f"Only {len(data)} SIFT descriptors in the {len(db_names)} database images of "
            f"{features}: too few to train a vocabulary tree"
        )
    rng = np.random.default_rng(conf["seed"])
    train = data
    if len(train) > conf["max_training_descriptors"]:
        train = train[rng.choice(len(train), conf["max_training_descriptors"], replace=False)]
    words = int(min(conf["num_visual_words"] or auto_num_words(len(train)), len(train) // 4))
    build = pycolmap.VisualIndex.BuildOptions()
    build.num_visual_words = words
    build.num_iterations = int(conf["num_iterations"])
    build.num_rounds = int(conf["num_rounds"])
    build.num_checks = int(conf["num_checks"])
    build.num_threads = int(conf["num_threads"])
    logger.info(
        "Training a vocabulary tree of %d words on %d SIFT of %d images",
        words,
        len(train),
        len(db_names),
    )
    index = pycolmap.VisualIndex.create(SIFT_DIM, EMBEDDING_DIM)
    sift = pycolmap.FeatureExtractorType.SIFT
    add = pycolmap.VisualIndex.IndexOptions()
    add.num_neighbors = 1  # as COLMAP indexes database images
    add.num_checks = int(conf["num_checks"])
    add.num_threads = int(conf["num_threads"])
    with colmap_output(False), native_output_silenced():  # faiss warns on small sets
        index.build(build, pycolmap.FeatureDescriptorsFloat(sift, train.astype(np.float32)))
    with colmap_output(False):
        for i, (geom, desc) in enumerate(tqdm(feats, desc="index database", unit="img")):
            if len(desc):
                index.add(
                    add,
                    DB_ID_OFFSET + i,
                    pycolmap.keypoints_from_matrix(geom),
                    pycolmap.FeatureDescriptorsFloat(sift, desc.astype(np.float32)),
                )
    index_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = index_path.with_name(index_path.name + ".tmp")
    index.write(str(tmp))
    tmp.replace(index_path)
    meta_path.write_text(json.dumps(meta))
    return index_path


def vocab_tree_retrieval(
    features: str | Path,
    query_names: list[str],
    index_path: str | Path,
    num_matched: int,
    conf: dict | None = None,
) -> dict[str, list[str]]:
    """Top num_matched database images of an indexed vocabulary tree per query, best first.

    pycolmap's ``VisualIndex.query`` cannot hand its scores back to Python, so each query goes
    through ``VocabTreePairGenerator`` over a one-image COLMAP database; the database images
    come pre-indexed in the tree file, so queries never rank each other and answers do not
    depend on which other queries are asked. The query itself is dropped from its answer.
    With ``num_verify`` the top images are re-ranked by spatial verification.
    """
    conf = merge_confs(default_vocab_conf, conf or {})
    index_path = Path(index_path)
    meta_path = _meta_path(index_path)
    if not meta_path.exists():
        raise FileNotFoundError(f"{meta_path} (the image list of the index) is absent")
    meta = json.loads(meta_path.read_text())
    db_names, offset = meta["names"], int(meta["id_offset"])
    options = pycolmap.VocabTreePairingOptions()
    options.vocab_tree_path = str(index_path)
    # COLMAP verifies all num_images candidates, then keeps num_images_after_verification;
    # +1: the query may rank itself (when it is a database image too)
    options.num_images = max(num_matched, int(conf["num_verify"])) + 1
    options.num_nearest_neighbors = int(conf["num_nearest_neighbors"])
    options.num_checks = int(conf["num_checks"])
    if conf["num_verify"] > 0:
        options.num_images_after_verification = options.num_images
    options.max_num_features = int(conf["max_num_features"])
    options.num_threads = 1  # one query per database: parallel threads would idle
    out: dict[str, list[str]] = {}
    with tempfile.TemporaryDirectory(prefix="ogul_retrieval_") as tmp:
        for name in tqdm(list(dict.fromkeys(query_names)), desc="retrieve", unit="query"):
            geom, desc = read_sift([Path(features)], name)
            if len(desc) == 0:
                logger.warning("Image '%s' has no keypoints: nothing is retrieved for it", name)
                out[name] = []
                continue
            database_path = Path(tmp) / "query.db"
            database_path.unlink(missing_ok=True)
            db = pycolmap.Database.open(str(database_path))
            try:
                w, h = np.ceil(geom[:, :2].max(0)).astype(int) + 1
                cam = pycolmap.Camera(
                    model="SIMPLE_PINHOLE", width=int(w), height=int(h), params=[w, w / 2, h / 2]
                )
                image_id = db.write_image(pycolmap.Image(name=name, camera_id=db.write_camera(cam)))
                db.write_keypoints(image_id, geom)
                db.write_descriptors(
                    image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, desc)
                )
                with colmap_output(False):
                    generator = pycolmap.VocabTreePairGenerator(options, db, [image_id])
                    ranked = generator.next()
            finally:
                db.close()
            hits = [db_names[j - offset] for _, j in ranked if j >= offset]
            out[name] = [n for n in hits if n != name][:num_matched]
            if not out[name]:
                logger.warning("Nothing retrieved for query image '%s'", name)
    return {q: out[q] for q in query_names}


def _read_global(path: Path, names: list[str]) -> np.ndarray:
    with open_h5(path) as f:
        out = []
        for n in names:
            if n not in f or "global_descriptor" not in f[n]:
                raise StoreError(f"Image '{n}' has no 'global_descriptor' in {path}")
            out.append(np.asarray(f[n]["global_descriptor"][()], np.float32).ravel())
    return np.stack(out) if out else np.zeros((0, 0), np.float32)


def global_retrieval(
    descriptors: str | Path,
    query_names: list[str],
    db_names: list[str],
    num_matched: int,
    db_descriptors: str | Path | None = None,
) -> dict[str, list[str]]:
    """Top num_matched database images per query by cosine similarity of global descriptors."""
    q = _read_global(Path(descriptors), query_names)
    d = _read_global(Path(db_descriptors or descriptors), db_names)
    if q.shape[1] != d.shape[1]:
        raise StoreError(
            f"Global descriptors of queries ({q.shape[1]}-D) and database ({d.shape[1]}-D) differ"
        )
    q /= np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    sim = q @ d.T
    sim[np.asarray(query_names)[:, None] == np.asarray(db_names)[None]] = -np.inf
    k = min(num_matched, len(db_names))
    top = np.argsort(-sim, axis=1, kind="stable")[:, :k]
    return {
        qn: [db_names[j] for j in top[i] if np.isfinite(sim[i, j])]
        for i, qn in enumerate(query_names)
    }


def _answers_all(output: Path, queries: list[str], db_names: list[str], k: int) -> bool:
    """Whether a pairs file holds exactly these queries, each with k of these database images
    (fewer where the database has fewer other images)."""
    if not output.exists():
        return False
    try:
        old = parse_retrieval(output)
    except (OSError, ValueError):
        return False
    db = set(db_names)
    if set(old) != set(queries):
        return False
    for q in queries:
        want = min(k, len(db - {q}))
        if len(old[q]) != want or not set(old[q]) <= db - {q}:
            return False
    return True


def main(
    descriptors: str | Path,
    output: str | Path,
    num_matched: int,
    query_prefix: str | Iterable[str] | None = None,
    query_list: str | Path | Iterable[str] | None = None,
    db_prefix: str | Iterable[str] | None = None,
    db_list: str | Path | Iterable[str] | None = None,
    db_model: str | Path | pycolmap.Reconstruction | None = None,
    db_descriptors: str | Path | None = None,
    index_path: str | Path | None = None,
    conf: dict | None = None,
    overwrite: bool = False,
) -> Path:
    """Write the num_matched retrieved database images of every query as a pairs file.

    ``descriptors``: a features file (SIFT; vocabulary tree trained on the database images
    and saved to ``index_path``, default next to ``output``) or a global-descriptor file.
    Queries: ``query_list`` / ``query_prefix`` (default all images of the file); database:
    ``db_list`` / ``db_prefix`` / the images of ``db_model`` (default all images of the file
    or of ``db_descriptors``). An image is never paired with itself. An existing ``output``
    that already answers every query with ``num_matched`` of these database images is kept
    (a resumed run, or the next method of a comparison, sees the same pairs: pycolmap's
    vocabulary tree may order near-ties differently from one run to the next); ``overwrite``
    retrieves again.
    """
    descriptors = Path(descriptors)
    output = Path(output)
    db_source = Path(db_descriptors) if db_descriptors is not None else descriptors
    all_q = list_h5_names(descriptors)
    all_db = all_q if db_source == descriptors else list_h5_names(db_source)
    if db_model is not None:
        rec = (
            db_model
            if isinstance(db_model, pycolmap.Reconstruction)
            else pycolmap.Reconstruction(str(db_model))
        )
        db_list = sorted(im.name for im in rec.images.values())
    queries = _select(all_q, query_prefix, query_list, "query", descriptors)
    db_names = _select(all_db, db_prefix, db_list, "database", db_source)
    if not db_names:
        raise ValueError("No database images to retrieve from")
    if not overwrite and _answers_all(output, queries, db_names, num_matched):
        logger.info("Skipping retrieval: all %d queries are in %s", len(queries), output)
        return output
    kind = _file_kind(descriptors)
    if kind == "global":
        retrieved = global_retrieval(descriptors, queries, db_names, num_matched, db_descriptors)
    else:
        if index_path is None:
            index_path = output.with_name(output.stem + ".vocab_tree.bin")
        build_vocab_tree(db_source, db_names, index_path, conf, overwrite=overwrite)
        retrieved = vocab_tree_retrieval(descriptors, queries, index_path, num_matched, conf)
    pairs = [(q, r) for q in queries for r in retrieved[q]]
    logger.info("Found %d pairs (%s retrieval).", len(pairs), kind)
    return write_pairs(output, pairs)


def retrieval_recall(
    retrieved: Mapping[str, list[str]] | str | Path,
    reference: Mapping[str, list[str]] | str | Path,
    ks: Iterable[int] = (1, 5, 10),
    groups: Iterable[str] = ("day", "night"),
) -> dict[str, dict[str, float]]:
    """Recall@k: share of queries with at least one reference (e.g. pose-based) image in the
    top k retrieved; overall and per group (queries whose name holds '/GROUP/')."""
    if not isinstance(retrieved, Mapping):
        retrieved = parse_retrieval(retrieved)
    if not isinstance(reference, Mapping):
        reference = parse_retrieval(reference)
    queries = sorted(q for q in reference if reference[q])
    ks = list(ks)
    hits = np.array(
        [[bool(set(retrieved.get(q, [])[:k]) & set(reference[q])) for k in ks] for q in queries],
        dtype=bool,
    ).reshape(len(queries), len(ks))
    out: dict[str, dict[str, float]] = {}
    selections = {"all": np.ones(len(queries), bool)}
    for g in groups:
        selections[g] = np.array([f"/{g}/" in f"/{q}" for q in queries], bool)
    for key, sel in selections.items():
        if sel.any():
            out[key] = {f"R@{k}": float(hits[sel, i].mean()) for i, k in enumerate(ks)}
            out[key]["num"] = int(sel.sum())
    return out


def cli(argv: list[str] | None = None) -> Path:
    """Command line of retrieval pairs."""
    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--descriptors", type=Path, required=True, help="features or global .h5")
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--num-matched", type=int, required=True)
    p.add_argument("--query-prefix", nargs="+", default=None)
    p.add_argument("--query-list", type=Path, default=None)
    p.add_argument("--db-prefix", nargs="+", default=None)
    p.add_argument("--db-list", type=Path, default=None)
    p.add_argument("--db-model", type=Path, default=None)
    p.add_argument("--db-descriptors", type=Path, default=None)
    p.add_argument("--index", type=Path, default=None, help="vocabulary tree file")
    p.add_argument("--num-verify", type=int, default=default_vocab_conf["num_verify"])
    p.add_argument(
        "--overwrite", action="store_true", help="retrieve again (and rebuild the index)"
    )
    a = p.parse_args(argv)
    return main(
        a.descriptors,
        a.output,
        a.num_matched,
        query_prefix=a.query_prefix,
        query_list=a.query_list,
        db_prefix=a.db_prefix,
        db_list=a.db_list,
        db_model=a.db_model,
        db_descriptors=a.db_descriptors,
        index_path=a.index,
        conf={"num_verify": a.num_verify},
        overwrite=a.overwrite,
    )


if __name__ == "__main__":
    cli()
