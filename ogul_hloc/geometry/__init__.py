"""Urban geometry: line segments, vanishing points, VP-aligned boxes and rectified planes."""

from .boxes import align_boxes, box_vp_votes, default_align_conf
from .lines import detect_line_segments
from .planes import (
    RectifiedPlane,
    apply_homography,
    column_votes,
    default_plane_conf,
    rectification_residuals,
    rectify_planes,
    rectifying_homography,
    segment_planes,
)
from .plot import plot_geometry
from .quads import boxes_to_quads, polygon_area, quad_iou, quads_to_boxes
from .scene import analyze_image, default_geometry_conf
from .types import SceneGeometry
from .vanishing import (
    VanishingPoints,
    default_vp_conf,
    estimate_vanishing_points,
    segment_vp_residuals,
)

__all__ = [
    "RectifiedPlane",
    "SceneGeometry",
    "VanishingPoints",
    "align_boxes",
    "analyze_image",
    "apply_homography",
    "box_vp_votes",
    "boxes_to_quads",
    "column_votes",
    "default_align_conf",
    "default_geometry_conf",
    "default_plane_conf",
    "default_vp_conf",
    "detect_line_segments",
    "estimate_vanishing_points",
    "plot_geometry",
    "polygon_area",
    "quad_iou",
    "quads_to_boxes",
    "rectification_residuals",
    "rectify_planes",
    "rectifying_homography",
    "segment_planes",
    "segment_vp_residuals",
]
