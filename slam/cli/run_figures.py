"""The depth comparison grid of a reprojection run, drawn from its window files.

One row per pose source (``gt``, then ``tracked``), at the window in the middle of the run:
the F_orig pixel selection, MC-EMVS argmax, DERD-Net and the ground truth at DERD-Net's pixels, all
on one inverse-depth colour scale over the DSI range (near = red), black where there is no depth;
then the GT class of DERD-Net's pixels (:mod:`evaluation.gt_classes`, the report's error split:
grey smooth, orange at a depth edge, red beside an occluder, blue beyond the depth range), when the
window files hold it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from core.errors import InputError
from evaluation.gt_classes import BESIDE_OCCLUDER, BEYOND_RANGE, DISCONTINUITY, SMOOTH
from slam.cli.dsi import colorize_inverse_depth

COLUMNS = (
    "F_orig selection",
    "MC-EMVS",
    "DERD-Net",
    "GT at DERD-Net pixels",
    "GT class: grey smooth, orange edge, red occluder, blue beyond",
)
CLASS_BGR = {
    SMOOTH: (160, 160, 160),
    DISCONTINUITY: (0, 165, 255),
    BESIDE_OCCLUDER: (40, 40, 230),
    BEYOND_RANGE: (255, 128, 0),
}


def colorize_gt_classes(classes: np.ndarray, shown: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR tile of the GT classes (H, W) at the ``shown`` pixels (CLASS_BGR), black
    elsewhere and where there is no GT."""
    tile = np.zeros((*classes.shape, 3), np.uint8)
    for code, bgr in CLASS_BGR.items():
        tile[shown & (classes == code)] = bgr
    return tile


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    tile = tile.copy()
    cv2.putText(tile, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def _has_classes(path: Path) -> bool:
    with np.load(path) as w:
        return "gt_class" in w.files


def depth_grid(windows_dir: Path, zmin_m: float, zmax_m: float) -> tuple[np.ndarray, int]:
    """(rows * H, columns * W, 3) uint8 BGR grid and the reference time [µs] of the window shown (five
    columns, four for window files without ``gt_class``)."""
    sources = [s for s in ("gt", "tracked") if (windows_dir / s).is_dir()]
    times = [{int(p.stem) for p in (windows_dir / s).glob("*.npz")} for s in sources]
    common = sorted(set.intersection(*times)) if times else []
    if not common:
        raise InputError(f"{windows_dir} holds no window that every pose source evaluated")
    t_us = common[len(common) // 2]
    rows = []
    files = [windows_dir / source / f"{t_us}.npz" for source in sources]
    with_classes = all(_has_classes(path) for path in files)
    for source, path in zip(sources, files, strict=True):
        with np.load(path) as w:
            derd = w["depth_derdnet_orig"]
            gt = np.where(np.isfinite(derd), w["depth_gt"], np.nan)
            selection = np.where(w["selection_orig"], 255, 0).astype(np.uint8)
            tiles = [
                cv2.cvtColor(selection, cv2.COLOR_GRAY2BGR),
                colorize_inverse_depth(w["depth_mcemvs_orig"], zmin_m, zmax_m),
                colorize_inverse_depth(derd, zmin_m, zmax_m),
                colorize_inverse_depth(gt, zmin_m, zmax_m),
            ]
            if with_classes:
                tiles.append(colorize_gt_classes(w["gt_class"], np.isfinite(derd)))
        names = [f"{source} poses: {COLUMNS[0]}", *COLUMNS[1 : len(tiles)]]
        rows.append(np.hstack([_label(t, n) for t, n in zip(tiles, names, strict=True)]))
    return np.vstack(rows), t_us


def write_depth_grid(windows_dir: Path, zmin_m: float, zmax_m: float, path: Path) -> int:
    """Write :func:`depth_grid` as a PNG; returns the window's reference time [µs]."""
    grid, t_us = depth_grid(windows_dir, zmin_m, zmax_m)
    if not cv2.imwrite(str(path), grid):
        raise OSError(f"could not write {path}")
    return t_us
