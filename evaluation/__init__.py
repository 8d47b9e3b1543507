"""Evaluation layer: depth-accuracy metrics of the DERD-Net paper and their Markdown table."""

from evaluation.depth_metrics import (
    DSEC_BAD_PIX,
    MVSEC_BAD_PIX,
    DepthMetrics,
    StereoConstants,
    compute_depth_metrics,
    format_metrics_table,
)

__all__ = [
    "DSEC_BAD_PIX",
    "MVSEC_BAD_PIX",
    "DepthMetrics",
    "StereoConstants",
    "compute_depth_metrics",
    "format_metrics_table",
]
