"""Where depth errors come from: ground-truth pixels split into classes that no method handles alike.

Mean errors of semi-dense event depth are dominated by a few gross errors, and a few kinds of pixels
cause most of them (on the synthetic street, the quarter of the F_orig pixels outside ``smooth``
carries three quarters of DERD-Net's mean error):

* ``beyond_range``: GT outside the DSI's depth range [zmin, zmax]. Every estimate lies inside it, so
  each such pixel errs by at least its distance to the range (``floor_m``). The paper's protocol does
  not clip test GT; street GT reaches far beyond DSEC's 50 m far plane.
* ``beside_occluder``: GT inside the range, on the far side of an occluding contour: a neighbour
  (8-neighbourhood) is nearer by at least ``jump_ratio``. The contour's rays land on both pixels
  beside it (the contour lies between pixel centres; bilinear votes split it), so the DSI shows
  this pixel the nearer surface's peak, and both methods give it about the near depth: on the
  street, 5 % of the F_orig points, a fifth of DERD-Net's mean error and a seventh of MC-EMVS's.
* ``discontinuity``: any other in-range pixel with a depth edge within its window (the largest /
  smallest finite GT depth in a ``window_px`` square, by default the 7x7 of a Sub-DSI, at least
  ``jump_ratio``): the nearer surface's rays fill part of its Sub-DSI.
* ``smooth``: the rest.

Class codes are the indices into :data:`GT_CLASSES` (run folders store them). ``beside_occluder`` has
the last code: window files of earlier versions hold its pixels as ``discontinuity``.

:func:`class_errors` gives each class's share of the points, its mean error and its contribution
to the overall mean error (the contributions add up to the MAE).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import maximum_filter, minimum_filter

from core.errors import ConfigError, InputError

GT_CLASSES = ("smooth", "discontinuity", "beyond_range", "beside_occluder")
NO_GT = -1  # class code of pixels without ground truth
SMOOTH, DISCONTINUITY, BEYOND_RANGE, BESIDE_OCCLUDER = range(4)
TABLE_ORDER = ("smooth", "discontinuity", "beside_occluder", "beyond_range")  # report columns
OBSERVABLE = ("smooth", "discontinuity")  # in range and not beside an occluder: the DSI holds their depth
WINDOW_PX = 7
JUMP_RATIO = 1.5


def gt_pixel_classes(
    gt_m: np.ndarray,
    depth_range_m: tuple[float, float],
    window_px: int = WINDOW_PX,
    jump_ratio: float = JUMP_RATIO,
) -> np.ndarray:
    """Class code (H, W) int8 of every pixel of a GT depth map (H, W) [m, NaN or <= 0 = none]:
    indices into :data:`GT_CLASSES`, :data:`NO_GT` without ground truth.

    Args:
        depth_range_m: (zmin, zmax) of the DSI [m].
        window_px: odd side of the square in which a depth edge makes a ``discontinuity``
            (``beside_occluder`` always looks at the 3x3 neighbourhood).
        jump_ratio: the largest / smallest GT depth in that square that counts as an edge (> 1).
    """
    gt = np.asarray(gt_m, np.float64)
    if gt.ndim != 2:
        raise InputError(f"GT depth must be an (H, W) map, got shape {gt.shape}")
    zmin, zmax = (float(v) for v in depth_range_m)
    if not 0 < zmin < zmax:
        raise ConfigError(f"depth_range_m must be 0 < zmin < zmax, got {depth_range_m}")
    if window_px < 1 or window_px % 2 == 0 or not jump_ratio > 1:
        raise ConfigError(f"window_px must be odd and >= 1 and jump_ratio > 1, got {window_px}, {jump_ratio}")
    valid = np.isfinite(gt) & (gt > 0)
    # pixels without GT (and the outside of the image) take part in neither the minimum nor the maximum
    finite_or_inf = np.where(valid, gt, np.inf)
    near = minimum_filter(finite_or_inf, size=window_px, mode="constant", cval=np.inf)
    far = maximum_filter(np.where(valid, gt, -np.inf), size=window_px, mode="constant", cval=-np.inf)
    nearest_neighbour = minimum_filter(finite_or_inf, size=3, mode="constant", cval=np.inf)
    classes = np.full(gt.shape, NO_GT, np.int8)
    classes[valid] = SMOOTH
    classes[valid & (far >= jump_ratio * near)] = DISCONTINUITY
    classes[valid & (gt >= jump_ratio * nearest_neighbour)] = BESIDE_OCCLUDER
    classes[valid & ((gt < zmin) | (gt > zmax))] = BEYOND_RANGE
    return classes


def class_errors(
    est_m: np.ndarray, gt_m: np.ndarray, classes: np.ndarray, depth_range_m: tuple[float, float]
) -> dict[str, dict[str, float | int]]:
    """Per class of :data:`GT_CLASSES`: ``n_points``, ``mae_m`` (mean |est - gt| of its points, NaN
    when it has none), ``contribution_m`` (its share of the overall MAE: Σ|est - gt| over the class /
    all points) and ``floor_m`` (the contribution that any estimate inside ``depth_range_m`` must
    make: the distance of the GT to the range; 0 for in-range classes).

    Args:
        est_m, gt_m, classes: (N,) estimates, GT [m] and class codes of the same pixels (finite
            estimate and GT at every point).
    """
    est = np.asarray(est_m, np.float64).ravel()
    gt = np.asarray(gt_m, np.float64).ravel()
    codes = np.asarray(classes).ravel()
    if not est.shape == gt.shape == codes.shape:
        raise InputError(f"estimates, GT and classes differ in length: {est.size}, {gt.size}, {codes.size}")
    if np.any(codes == NO_GT) or not (np.isfinite(est).all() and np.isfinite(gt).all()):
        raise InputError("class errors need a finite estimate and GT at every point")
    zmin, zmax = depth_range_m
    error = np.abs(est - gt)
    floor = np.maximum(zmin - gt, 0.0) + np.maximum(gt - zmax, 0.0)
    total = max(est.size, 1)
    out: dict[str, dict[str, float | int]] = {}
    for code, name in enumerate(GT_CLASSES):
        members = codes == code
        n = int(members.sum())
        out[name] = {
            "n_points": n,
            "mae_m": float(error[members].mean()) if n else float("nan"),
            "contribution_m": float(error[members].sum() / total),
            "floor_m": float(floor[members].sum() / total),
        }
    return out


CLASS_COLUMNS = (
    "Smooth [%]",
    "Smooth Err [{unit}]",
    "Edge [%]",
    "Edge Err [{unit}]",
    "Beside occluder [%]",
    "Beside occluder Err [{unit}]",
    "Beyond [%]",
    "Beyond Err [{unit}]",
    "Beyond floor [{unit}]",
    "Observable Err [{unit}]",
)
CLASS_LEGEND = (
    "GT pixel classes (evaluation.gt_classes): Smooth; Edge = a depth edge (largest / smallest GT "
    f"depth ≥ {JUMP_RATIO}) within the {WINDOW_PX}x{WINDOW_PX} window around the pixel; Beside occluder "
    f"= a neighbouring pixel is nearer by {JUMP_RATIO}x or more, so the DSI shows this pixel that "
    "contour's rays too (counted apart from Edge); Beyond = GT outside the DSI's depth range, where "
    "any estimate errs at least by the floor (the mean distance of the GT to the range). [%]: share "
    "of the points with GT; Err: mean error of the class; Observable Err: mean error of Smooth and Edge "
    "together, the pixels in range and not beside an occluder, whose depth the DSI can show."
)


def class_cells(split: dict[str, dict[str, float | int]], length_scale: float = 1.0) -> list[str]:
    """The :data:`CLASS_COLUMNS` cells of a :func:`class_errors` split (lengths times ``length_scale``,
    "–" where a class has no point or the split does not have it: reports written before the class,
    whose Edge pixels include those beside an occluder, so that they have no Observable Err either)."""
    total = sum(int(c["n_points"]) for c in split.values())
    cells = []
    for name in TABLE_ORDER:
        if name not in split:
            cells += ["–", "–"]
            continue
        n = int(split[name]["n_points"])
        cells.append(f"{100 * n / total:.1f}" if total else "–")
        cells.append(f"{length_scale * float(split[name]['mae_m']):.3f}" if n else "–")
    beyond = split["beyond_range"]
    n = int(beyond["n_points"])
    cells.append(f"{length_scale * float(beyond['floor_m']) * total / n:.3f}" if n else "–")
    # a split without beside_occluder (an old report) keeps those pixels in Edge: no observable error
    observed = [split[name] for name in OBSERVABLE if "beside_occluder" in split]
    n_observed = sum(int(c["n_points"]) for c in observed)
    if not n_observed:
        return [*cells, "–"]
    error_sum = sum(float(c["mae_m"]) * int(c["n_points"]) for c in observed if int(c["n_points"]))
    return [*cells, f"{length_scale * error_sum / n_observed:.3f}"]


def class_table(
    label_headers: list[str], rows: list[tuple[list[str], dict]], unit: str = "m", length_scale: float = 1.0
) -> list[str]:
    """Markdown lines of a table of :func:`class_errors` splits: the ``label_headers`` columns, then
    :data:`CLASS_COLUMNS` (lengths in ``unit``, times ``length_scale``); one row per (labels, split)."""
    columns = [*label_headers, *(c.format(unit=unit) for c in CLASS_COLUMNS)]
    lines = [
        "| " + " | ".join(columns) + " |",
        "|" + ":---|" * len(label_headers) + "---:|" * len(CLASS_COLUMNS),
    ]
    for labels, split in rows:
        lines.append("| " + " | ".join([*labels, *class_cells(split, length_scale)]) + " |")
    return lines
