"""All pairs of an image list, or all query x database pairs."""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

from . import logger
from .utils.parsers import parse_image_list, write_pairs


def _names(
    image_list: str | Path | list[str] | None, features: str | Path | None = None
) -> list[str]:
    if image_list is None and features is not None:
        from .utils.io import list_h5_names

        return list_h5_names(features)
    if isinstance(image_list, (str, Path)):
        return parse_image_list(image_list)
    return list(image_list or [])


def _path(value: str | Path | list[str] | None) -> Path | None:
    return Path(value) if isinstance(value, (str, Path)) else None


def main(
    output: str | Path,
    image_list: str | Path | list[str] | None = None,
    features: str | Path | None = None,
    ref_list: str | Path | list[str] | None = None,
    ref_features: str | Path | None = None,
) -> Path:
    """Write every pair within a list, or every (query, reference) pair when refs are given."""
    from .utils.io import check_output_path

    check_output_path(output, {"image list": _path(image_list), "features": features})
    check_output_path(output, {"ref list": _path(ref_list), "ref features": ref_features})
    names_q = _names(image_list, features)
    if ref_list is not None or ref_features is not None:
        names_r = _names(ref_list, ref_features)
        pairs = [(q, r) for q in names_q for r in names_r if q != r]
    else:
        pairs = list(itertools.combinations(names_q, 2))
    logger.info("Found %d pairs.", len(pairs))
    return write_pairs(output, pairs)


def cli(argv: list[str] | None = None) -> Path:
    """Command line of exhaustive pairs."""
    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--output", type=Path, required=True)
    p.add_argument("--image-list", type=Path)
    p.add_argument("--features", type=Path)
    p.add_argument("--ref-list", type=Path)
    p.add_argument("--ref-features", type=Path)
    a = p.parse_args(argv)
    return main(a.output, a.image_list, a.features, a.ref_list, a.ref_features)
