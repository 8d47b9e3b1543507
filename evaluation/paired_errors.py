"""Two depth maps' mean errors on the same pixels: the paired comparison behind "x % lower error".

Pooled tables compare each method on its own pixels. Methods that share a pixel selection still
differ at its edges: DERD-Net leaves out pixels too near the border for its Sub-DSI (a 9x9 one needs
4 px, the selection keeps 3), and an estimate can be undefined where another is not. A ratio of two
mean errors is only a like-for-like comparison on the pixels both estimated, so
:func:`paired_error` keeps exactly those: both estimates finite and the GT valid (finite, > 0, as
:func:`evaluation.compute_depth_metrics` counts it).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from core.errors import InputError

PAIRED_LEGEND = (
    "On the same pixels: each DERD-Net row against {argmax} on the pixels of its filter that both gave a "
    "depth with GT (DERD-Net leaves out the pixels nearer the border than its Sub-DSI radius); "
    "Ratio = DERD-Net / {argmax}."
)


@dataclass(frozen=True)
class PairedError:
    """Mean absolute errors [m] of an estimate and a reference over the pixels both estimated.

    Attributes:
        n_points: pixels with both estimates and valid GT.
        mae_m: the estimate's mean absolute error there (NaN when ``n_points`` is 0).
        reference_mae_m: the reference's mean absolute error on the same pixels.
    """

    n_points: int
    mae_m: float
    reference_mae_m: float

    @property
    def ratio(self) -> float:
        """``mae_m / reference_mae_m`` (NaN without pixels or with an error-free reference)."""
        if self.n_points == 0 or self.reference_mae_m == 0:
            return math.nan
        return self.mae_m / self.reference_mae_m

    def to_dict(self) -> dict[str, float | int | None]:
        """JSON-ready: NaN becomes None."""
        values = {
            "n_points": self.n_points,
            "mae_m": self.mae_m,
            "reference_mae_m": self.reference_mae_m,
            "ratio": self.ratio,
        }
        return {k: None if isinstance(v, float) and math.isnan(v) else v for k, v in values.items()}


def paired_error(estimate_m: np.ndarray, reference_m: np.ndarray, gt_m: np.ndarray) -> PairedError:
    """Both maps' mean absolute errors on the pixels where both are finite and the GT is valid.

    Args:
        estimate_m, reference_m, gt_m: depth maps [m] of one shape, e.g. (H, W); NaN = no estimate
            (no GT), GT <= 0 counts as none.
    """
    shapes = {np.shape(estimate_m), np.shape(reference_m), np.shape(gt_m)}
    if len(shapes) != 1:
        raise InputError(
            f"paired_error needs maps of one shape, got estimate {np.shape(estimate_m)}, "
            f"reference {np.shape(reference_m)}, GT {np.shape(gt_m)}"
        )
    est, ref, gt = (np.asarray(a) for a in (estimate_m, reference_m, gt_m))
    both = np.isfinite(est) & np.isfinite(ref) & (gt > 0)  # NaN > 0 is False: drops NaN GT too
    n = int(np.count_nonzero(both))
    if n == 0:
        return PairedError(0, math.nan, math.nan)
    # float64 on the selected pixels only: the maps are called per window and method
    e, r, g = (a[both].astype(np.float64) for a in (est, ref, gt))
    return PairedError(n, float(np.abs(e - g).mean()), float(np.abs(r - g).mean()))


def pool_paired_errors(parts: Iterable[PairedError]) -> PairedError:
    """The paired errors of several windows pooled as if their pixels were one set."""
    parts = [p for p in parts if p.n_points > 0]
    n = sum(p.n_points for p in parts)
    if n == 0:
        return PairedError(0, math.nan, math.nan)
    mae = sum(p.n_points * p.mae_m for p in parts) / n
    reference = sum(p.n_points * p.reference_mae_m for p in parts) / n
    return PairedError(n, mae, reference)
