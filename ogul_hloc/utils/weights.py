"""Where model weights come from: an explicit path, ``$OGUL_WEIGHTS_DIR``, or a download.

The one place that resolves weights paths. A loader given ``weights`` (a file, or a folder
holding the expected file name) uses it; else ``$OGUL_WEIGHTS_DIR/KIND/FILE`` when that
variable is set (``KIND`` = ``aliked``, ``d2net``); else the library's own pretrained download
(kornia for ALIKED), as on a connected user machine. Nothing looks beside the source checkout.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

WEIGHTS_DIR_ENV = "OGUL_WEIGHTS_DIR"
ALIKED_MODELS = ("aliked-t16", "aliked-n16", "aliked-n16rot", "aliked-n32")


def weights_file(kind: str, filename: str, weights: str | Path | None = None) -> Path | None:
    """The local weights file of a model, or None when no path and no $OGUL_WEIGHTS_DIR is set.

    A path that is given but does not hold the file raises FileNotFoundError naming it.
    """
    if weights is not None:
        path, origin = Path(weights), "the given weights path"
        if path.is_dir():
            path = path / filename
    elif os.environ.get(WEIGHTS_DIR_ENV):
        path = Path(os.environ[WEIGHTS_DIR_ENV]) / kind / filename
        origin = f"${WEIGHTS_DIR_ENV}/{kind}"
    else:
        return None
    if not path.is_file():
        raise FileNotFoundError(f"Weights {filename} not found at {path} ({origin})")
    return path


def load_aliked(model_name: str, weights: str | Path | None = None, **kwargs):
    """kornia's ALIKED in eval mode, from a local file when one is given or configured, else
    downloaded by kornia's pretrained loader."""
    from kornia.feature import ALIKED

    if model_name not in ALIKED_MODELS:
        raise ValueError(f"Unknown ALIKED model {model_name}; expected one of {ALIKED_MODELS}")
    path = weights_file("aliked", f"{model_name}.pth", weights)
    if path is None:
        try:
            return ALIKED.from_pretrained(model_name, **kwargs).eval()
        except Exception as e:
            raise RuntimeError(
                f"Cannot download the {model_name} weights with kornia ({e}); offline, pass a "
                f"local path (conf 'weights', --weights-dir) or set ${WEIGHTS_DIR_ENV} to a "
                f"folder holding aliked/{model_name}.pth"
            ) from e
    model = ALIKED(model_name=model_name, **kwargs)
    try:
        model.load_state_dict(torch.load(str(path), map_location="cpu", weights_only=True))
    except Exception as e:
        raise RuntimeError(f"Cannot load ALIKED weights from {path}: {e}") from e
    return model.eval()
