"""Make the README's figure: a WxBS night/day pair, its box homographies and OGuL's matches.

Run from the repository root (about a minute on a CPU; ALIKED weights for the box
descriptors come from --weights-dir, $OGUL_WEIGHTS_DIR or kornia's download):

    python3 docs/make_figure.py --wxbs ../shared/data/wxbs --weights-dir ../shared/weights

The pair goes through the same stage confs as ``ogul benchmark wxbs`` (method sift+ogul):
SIFT, WindowNet boxes with ALIKED box descriptors, OGuL with the images. The top panel
shows the box pairs coloured by homography, the bottom one the guided matches (green) that
those homographies gave; OGuL's other (NN) matches are left out of the picture.
"""

from __future__ import annotations

# isort: off
# pycolmap exports zlib symbols: load zlib and PIL's C module before it is imported
import zlib  # noqa: F401
import PIL._imaging  # noqa: F401

# isort: on

import argparse
import io as bytes_io
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import h5py
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ogul_hloc import detect_objects, extract_features, match_features  # noqa: E402
from ogul_hloc.benchmarks.wxbs import method_stage_confs  # noqa: E402
from ogul_hloc.ogul.viz import plot_box_matches, plot_matches  # noqa: E402
from ogul_hloc.utils.io import find_pair, get_keypoints, read_image, read_objects  # noqa: E402
from ogul_hloc.utils.parsers import write_pairs  # noqa: E402

if TYPE_CHECKING:
    from matplotlib.figure import Figure

DEFAULT_OUT = ROOT / "docs" / "images" / "ogul-night-day.jpg"


def match_pair(root: Path, a: str, b: str, weights_dir: Path | None, work: Path) -> dict:
    """Features, objects and OGuL matches of one pair, as the WxBS benchmark makes them."""
    confs = method_stage_confs("sift+ogul", weights_dir)
    fconf, mconf, oconf = confs["features"], confs["matcher"], confs["objects"]
    feats = extract_features.main(fconf, root, image_list=[a, b], feature_path=work / "f.h5")
    objects = detect_objects.main(oconf, root, image_list=[a, b], objects_path=work / "o.h5")
    mconf["model"].update(objects=str(objects), images=str(root))
    pairs = write_pairs(work / "pairs.txt", [(a, b)])
    matches = match_features.main(mconf, pairs, feats, matches=work / "m.h5")
    with h5py.File(matches, "r") as f:
        key, reverse = find_pair(f, a, b)
        assert not reverse, "the pair was stored in the other order"
        group = {k: v[()] for k, v in f[key].items()}
    return {
        "kp0": get_keypoints(feats, a),
        "kp1": get_keypoints(feats, b),
        "boxes0": read_objects(objects, a)["boxes"],
        "boxes1": read_objects(objects, b)["boxes"],
        **group,
    }


def figure_array(fig: Figure) -> np.ndarray:
    """A matplotlib figure rendered to an RGB array (then closed)."""
    buf = bytes_io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, bbox_inches="tight")
    plt.close(fig)
    return np.asarray(Image.open(buf).convert("RGB"))


def make_figure(root: Path, pair: str, weights_dir: Path | None, out: Path) -> Path:
    """Render the two panels of one pair (night image first) into one JPEG at out."""
    a, b = f"{pair}/01.png", f"{pair}/02.png"
    with tempfile.TemporaryDirectory() as tmp:
        r = match_pair(root, a, b, weights_dir, Path(tmp))
    img0, img1 = read_image(root / a), read_image(root / b)
    top = figure_array(plot_box_matches(img0, img1, r["boxes0"], r["boxes1"], r["ogul_box_pairs"]))
    guided = np.where(r["ogul_match_source"] == 1, r["matches0"], -1)  # the NN ones left out
    bottom = figure_array(
        plot_matches(img0, img1, r["kp0"], r["kp1"], guided, r["ogul_match_source"])
    )
    width = max(top.shape[1], bottom.shape[1])
    panels = [np.pad(p, ((0, 0), (0, width - p.shape[1]), (0, 0)), constant_values=255)
              for p in (top, bottom)]  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(panels, 0)).save(out, quality=85, optimize=True)
    return out


def main(argv: list[str] | None = None) -> Path:
    """Command line of the figure script."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--wxbs", type=Path, required=True, help="the WxBS root (CATEGORY/SCENE/)")
    p.add_argument("--pair", default="WGLBS/church", help="CATEGORY/SCENE of a night/day pair")
    p.add_argument("--weights-dir", type=Path, default=None, help="folder holding aliked/")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    a = p.parse_args(argv)
    out = make_figure(a.wxbs, a.pair, a.weights_dir, a.out)
    print(f"{out} ({out.stat().st_size // 1024} kB)")
    return out


if __name__ == "__main__":
    main()
