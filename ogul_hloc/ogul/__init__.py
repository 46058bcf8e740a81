"""OGuL core: object (box) matching, homography estimation and homography-guided matching."""

from .guided import guided_matching, nn_on_remaining, similarity_matrix
from .homography import fit_homography, homography_from_quads, homography_ok, project
from .object_matching import BoxMatches, match_boxes

__all__ = [
    "BoxMatches",
    "fit_homography",
    "guided_matching",
    "homography_from_quads",
    "homography_ok",
    "match_boxes",
    "nn_on_remaining",
    "project",
    "similarity_matrix",
]
