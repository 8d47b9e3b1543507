"""Tracking: edge alignment of event images against a map rendered into a reference view
(EVO / ES-PTAM-style inverse-compositional Lucas-Kanade on SE(3)), as a streaming tracker."""

from tracking.align import AlignConfig, AlignResult, Stage, View
from tracking.event_image import blur_normalised, event_image, splat_bilinear, undistort_events
from tracking.relocalize import RelocalizerConfig
from tracking.robust import robust_loss, robust_weights
from tracking.template import Template, build_template, render_occupancy
from tracking.tracker import EdgeTracker, TrackerConfig, TrackResult, TrackStatus

__all__ = [
    "AlignConfig",
    "AlignResult",
    "EdgeTracker",
    "RelocalizerConfig",
    "Stage",
    "Template",
    "TrackResult",
    "TrackStatus",
    "TrackerConfig",
    "View",
    "blur_normalised",
    "build_template",
    "event_image",
    "render_occupancy",
    "robust_loss",
    "robust_weights",
    "splat_bilinear",
    "undistort_events",
]
