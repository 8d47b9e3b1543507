"""The depth comparison grid of a reprojection run, drawn from its window files.

One row per pose source (``gt``, then ``tracked``), at the window in the middle of the run:
the F_orig pixel selection, MC-EMVS argmax, DERD-Net and the ground truth at DERD-Net's pixels, all
on one inverse-depth colour scale over the DSI range (near = red), black where there is no depth.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from core.errors import InputError
from slam.cli.dsi import colorize_inverse_depth

COLUMNS = ("F_orig selection", "MC-EMVS", "DERD-Net", "GT at DERD-Net pixels")


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    tile = tile.copy()
    cv2.putText(tile, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def depth_grid(windows_dir: Path, zmin_m: float, zmax_m: float) -> tuple[np.ndarray, int]:
    """(rows * H, 4 * W, 3) uint8 BGR grid and the reference time [µs] of the window shown."""
    sources = [s for s in ("gt", "tracked") if (windows_dir / s).is_dir()]
    times = [{int(p.stem) for p in (windows_dir / s).glob("*.npz")} for s in sources]
    common = sorted(set.intersection(*times)) if times else []
    if not common:
        raise InputError(f"{windows_dir} holds no window that every pose source evaluated")
    t_us = common[len(common) // 2]
    rows = []
    for source in sources:
        with np.load(windows_dir / source / f"{t_us}.npz") as w:
            derd = w["depth_derdnet_orig"]
            gt = np.where(np.isfinite(derd), w["depth_gt"], np.nan)
            selection = np.where(w["selection_orig"], 255, 0).astype(np.uint8)
            tiles = [
                cv2.cvtColor(selection, cv2.COLOR_GRAY2BGR),
                colorize_inverse_depth(w["depth_mcemvs_orig"], zmin_m, zmax_m),
                colorize_inverse_depth(derd, zmin_m, zmax_m),
                colorize_inverse_depth(gt, zmin_m, zmax_m),
            ]
        names = [f"{source} poses: {COLUMNS[0]}", *COLUMNS[1:]]
        rows.append(np.hstack([_label(t, n) for t, n in zip(tiles, names, strict=True)]))
    return np.vstack(rows), t_us


def write_depth_grid(windows_dir: Path, zmin_m: float, zmax_m: float, path: Path) -> int:
    """Write :func:`depth_grid` as a PNG; returns the window's reference time [µs]."""
    grid, t_us = depth_grid(windows_dir, zmin_m, zmax_m)
    if not cv2.imwrite(str(path), grid):
        raise OSError(f"could not write {path}")
    return t_us
