"""Where model weights come from: an explicit path, ``$OGUL_WEIGHTS_DIR``, or a download.

The one place that resolves weights paths. A loader given ``weights`` (a file, a folder
holding the expected file name, or a weights folder holding ``KIND/FILE``) uses it; else
``$OGUL_WEIGHTS_DIR/KIND/FILE`` when that variable is set (``KIND`` = ``aliked``, ``d2net``);
else the library's own pretrained download (kornia for ALIKED), as on a connected user machine.
Nothing looks beside the source checkout.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from kornia.feature import ALIKED

WEIGHTS_DIR_ENV = "OGUL_WEIGHTS_DIR"
ALIKED_MODELS = ("aliked-t16", "aliked-n16", "aliked-n16rot", "aliked-n32")


class WeightsUnavailable(OSError):
    """Weights that are neither local nor downloadable (a user error: the CLI exits 2)."""


def add_weights_option(parser: argparse.ArgumentParser, help_text: str | None = None) -> None:
    """The one ``--weights-dir`` option of a command (``--weights``: a hidden old alias)."""
    help_text = help_text or "folder holding aliked/ (or a weights file); else downloaded"
    parser.add_argument("--weights-dir", dest="weights_dir", type=Path, help=help_text)
    parser.add_argument("--weights", dest="weights_dir", type=Path, help=argparse.SUPPRESS)


def weights_file(kind: str, filename: str, weights: str | Path | None = None) -> Path | None:
    """The local weights file of a model, or None when no path and no $OGUL_WEIGHTS_DIR is set.

    A path that is given but does not hold the file raises FileNotFoundError naming it.
    """
    if weights is not None:
        path, origin = Path(weights), "the given weights path"
        if path.is_dir():
            nested = path / kind / filename  # a weights folder as --weights-dir gives it
            path = nested if nested.is_file() else path / filename
            if not path.is_file():
                path, origin = nested, "--weights-dir"
    elif os.environ.get(WEIGHTS_DIR_ENV):
        path = Path(os.environ[WEIGHTS_DIR_ENV]) / kind / filename
        origin = f"${WEIGHTS_DIR_ENV}/{kind}"
    else:
        return None
    if not path.is_file():
        raise FileNotFoundError(
            f"Weights {filename} not found at {path} ({origin}); give --weights-dir DIR with "
            f"DIR/{kind}/{filename}, or set ${WEIGHTS_DIR_ENV}=DIR"
        )
    return path


def load_aliked(model_name: str, weights: str | Path | None = None, **kwargs) -> ALIKED:
    """kornia's ALIKED in eval mode, from a local file when one is given or configured, else
    downloaded by kornia's pretrained loader."""
    import torch
    from kornia.feature import ALIKED

    if model_name not in ALIKED_MODELS:
        raise ValueError(f"Unknown ALIKED model {model_name}; expected one of {ALIKED_MODELS}")
    path = weights_file("aliked", f"{model_name}.pth", weights)
    if path is None:
        try:  # kornia's retries warn, torch's download prints: one line says it all instead
            with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
                warnings.simplefilter("ignore")
                return ALIKED.from_pretrained(model_name, **kwargs).eval()
        except Exception as e:
            raise WeightsUnavailable(_download_message(model_name, e)) from e
    model = ALIKED(model_name=model_name, **kwargs)
    try:
        model.load_state_dict(torch.load(str(path), map_location="cpu", weights_only=True))
    except Exception as e:
        raise RuntimeError(f"Cannot load ALIKED weights from {path}: {e}") from e
    return model.eval()


def _download_message(model_name: str, error: Exception) -> str:
    """What failed and how to give the weights instead (one line)."""
    reason = str(error).split("Last error:")[-1].split(". Cache path")[0].strip()
    return (
        f"Cannot download the {model_name} weights with kornia ({reason[:160]}); offline, give "
        f"--weights-dir DIR (conf 'weights_dir'), DIR holding aliked/{model_name}.pth, or set "
        f"${WEIGHTS_DIR_ENV} to such a folder"
    )


def check_aliked(model_name: str, weights: str | Path | None = None) -> None:
    """Fail now, naming the fix, when ALIKED weights are neither local, cached nor downloadable.

    A local path is only checked for the file; without one, kornia's cache is looked at and
    else the weights are downloaded (into that cache) by loading the model once.
    """
    if model_name not in ALIKED_MODELS:
        raise ValueError(f"Unknown ALIKED model {model_name}; expected one of {ALIKED_MODELS}")
    if weights_file("aliked", f"{model_name}.pth", weights) is not None:
        return
    import torch  # only here: the CLI imports this module for its option alone

    if (Path(torch.hub.get_dir()) / "checkpoints" / f"{model_name}.pth").is_file():
        return
    load_aliked(model_name)
