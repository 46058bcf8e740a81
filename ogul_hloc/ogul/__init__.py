"""OGuL core: object (box) matching, homography estimation and homography-guided matching;
``match_ogul`` runs them on one pair."""

from .conf import default_conf, flat_conf, resolve_conf
from .guided import guided_matching, nn_on_remaining, similarity_matrix
from .homography import fit_homography, homography_from_quads, homography_ok, project
from .match import match_ogul
from .object_matching import BoxMatches, match_boxes

__all__ = [
    "BoxMatches",
    "default_conf",
    "flat_conf",
    "fit_homography",
    "guided_matching",
    "homography_from_quads",
    "homography_ok",
    "match_boxes",
    "match_ogul",
    "nn_on_remaining",
    "project",
    "resolve_conf",
    "similarity_matrix",
]
