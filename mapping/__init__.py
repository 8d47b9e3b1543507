"""Mapping: DSIs from events and poses, fusion, pixel selection and depth."""

from mapping.depth_from_dsi import ArgmaxDepthConfig, argmax_depth, masked_lower_median, morphological_filter
from mapping.depth_map import SemiDenseDepth, point_cloud, radius_outlier_mask
from mapping.depth_planes import DepthPlanes
from mapping.dsi import (
    Dsi,
    DsiGrid,
    PosedCamera,
    accumulate_dsi,
    accumulate_multi_camera,
    reference_view_pose,
)
from mapping.fusion import fuse, fuse_two
from mapping.pixel_selection import (
    PixelFilter,
    adaptive_threshold_mask,
    confidence_and_argmax,
    confidence_to_u8,
    pixel_filter,
)

__all__ = [
    "ArgmaxDepthConfig",
    "DepthPlanes",
    "Dsi",
    "DsiGrid",
    "PixelFilter",
    "PosedCamera",
    "SemiDenseDepth",
    "accumulate_dsi",
    "accumulate_multi_camera",
    "adaptive_threshold_mask",
    "argmax_depth",
    "confidence_and_argmax",
    "confidence_to_u8",
    "fuse",
    "fuse_two",
    "masked_lower_median",
    "morphological_filter",
    "pixel_filter",
    "point_cloud",
    "radius_outlier_mask",
    "reference_view_pose",
]
