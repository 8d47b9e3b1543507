"""Depth-accuracy metrics of the DERD-Net paper (NeurIPS 2025) and a Markdown writer for its table.

The ten metrics follow the reference ``compute_metrics`` of DERD-Net, which is identical to
dvs_mcemvs ``scripts/depth_metrics.py``. :class:`DepthMetrics` stores them in SI / raw units
(metres, unitless, percent 0..100); :func:`format_metrics_table` converts to the paper's print units
(cm or m, ×100 for SILog and log RMSE, million points).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from core.errors import InputError

__all__ = [
    "DSEC_BAD_PIX",
    "MVSEC_BAD_PIX",
    "DepthMetrics",
    "StereoConstants",
    "compute_depth_metrics",
    "format_metrics_table",
]

# The reference adds this to estimate and GT after masking so that logs and divisions stay finite.
_EPS = 1e-11
# bad-pix thresholds: disparity error in px and relative disparity error (fraction).
_BAD_PIX_DISP_PX = 5.0
_BAD_PIX_REL = 0.05
_DELTA_BASE = 1.25


@dataclass(frozen=True)
class StereoConstants:
    """Stereo rig used to turn an inverse-depth error into a disparity error for bad-pix.

    Attributes:
        baseline_m: stereo baseline b in metres (> 0).
        focal_px: focal length f in pixels (> 0).
        name: short label, e.g. ``"mvsec"``.
    """

    baseline_m: float
    focal_px: float
    name: str

    def __post_init__(self) -> None:
        for field_name in ("baseline_m", "focal_px"):
            value = getattr(self, field_name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise InputError(f"StereoConstants.{field_name} must be a finite number > 0, got {value!r}")


# MVSEC left/right DAVIS: baseline from the MVSEC calibration; f is fx of the intrinsic matrix K,
# not of the rectified projection P (199.65 px), because that is what the reference evaluation uses.
MVSEC_BAD_PIX = StereoConstants(0.09988137641750752, 226.38018519795807, "mvsec")
# DSEC cam0/cam1: 0.6 m baseline; f is fx of cv2.getOptimalNewCameraMatrix for DSEC cam0, as used by
# MC-EMVS' evaluation (and hence by DERD-Net's numbers).
DSEC_BAD_PIX = StereoConstants(0.6, 557.2412109375, "dsec")


@dataclass(frozen=True)
class DepthMetrics:
    """The paper's ten depth metrics in SI / raw units.

    Attributes:
        mae_m: mean absolute depth error, metres.
        median_ae_m: lower median of the absolute depth error, metres.
        bad_pix_pct: percentage (0..100) of entries with disparity error > 5 px and relative
            disparity error > 5 %.
        silog: scale-invariant log error, mean(d²) − mean(d)², unitless (not ×100, no sqrt).
        aerr_rel_pct: mean of |ẑ − z| / ẑ (relative to the *estimate*), percent 0..100.
        log_rmse: sqrt(mean((ln z − ln ẑ)²)), unitless (not ×100).
        delta1_pct, delta2_pct, delta3_pct: percentage (0..100) of entries with
            max(ẑ/z, z/ẑ) < 1.25, 1.25², 1.25³.
        n_points: number of pixels that received a depth, including those without GT.
        n_valid: number of entries the metrics were computed on (estimate and GT both valid).
    """

    mae_m: float
    median_ae_m: float
    bad_pix_pct: float
    silog: float
    aerr_rel_pct: float
    log_rmse: float
    delta1_pct: float
    delta2_pct: float
    delta3_pct: float
    n_points: int
    n_valid: int

    def to_dict(self) -> dict[str, float | int]:
        """Field name -> Python ``float`` (metrics) or ``int`` (counts).

        Undefined metrics stay ``float('nan')``; ``json.dumps`` writes them as ``NaN``.
        """
        return {
            f.name: int(getattr(self, f.name)) if f.name in _COUNT_FIELDS else float(getattr(self, f.name))
            for f in dataclasses.fields(self)
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DepthMetrics:
        """Inverse of :meth:`to_dict`; ``None`` is read as NaN (strict JSON has no NaN)."""
        names = [f.name for f in dataclasses.fields(cls)]
        missing = [n for n in names if n not in data]
        unknown = sorted(set(data) - set(names))
        if missing or unknown:
            raise InputError(
                f"DepthMetrics.from_dict: data must have exactly the keys {names}; "
                f"missing {missing}, unknown {unknown}"
            )
        values: dict[str, float | int] = {}
        for name in names:
            raw = data[name]
            try:
                if name in _COUNT_FIELDS:
                    values[name] = int(raw)
                else:
                    values[name] = math.nan if raw is None else float(raw)
            except (TypeError, ValueError) as exc:
                raise InputError(
                    f"DepthMetrics.from_dict: data[{name!r}] must be a number, got {raw!r}"
                ) from exc
        return cls(**values)


_COUNT_FIELDS = frozenset({"n_points", "n_valid"})


def compute_depth_metrics(
    estimate_m: np.ndarray,
    gt_m: np.ndarray,
    stereo: StereoConstants,
    n_points: int | None = None,
) -> DepthMetrics:
    """Compute the paper's ten depth metrics exactly as the DERD-Net reference does.

    Args:
        estimate_m: estimated depth ẑ, metres, any shape; NaN marks "no estimate".
        gt_m: ground-truth depth z, metres, same shape; NaN (or a value <= 0) marks "no GT".
        stereo: baseline and focal length for bad-pix (:data:`MVSEC_BAD_PIX`, :data:`DSEC_BAD_PIX`).
        n_points: pixels that received a depth, including those without GT (the paper's #Points,
            the reference's ``pixel_count``). ``None`` uses the number of valid entries.

    Returns:
        :class:`DepthMetrics`. An entry is used only where gt is not NaN, gt > 0 and the estimate is
        not NaN; after masking 1e-11 is added to both, as the reference does. With ẑ the estimate and
        z the GT, over the n valid entries:

        - MAE = mean|ẑ − z|; MedAE = the *lower* median of |ẑ − z| (torch.median semantics);
        - bad-pix = % with e = |1/ẑ − 1/z|·b·f > 5 px AND |1/ẑ − 1/z|·z > 0.05;
        - SILog = mean(d²) − mean(d)², d = ln z − ln ẑ (no square root);
        - AErrR = mean(|ẑ − z| / ẑ) × 100 — divided by the ESTIMATE ẑ, not the GT;
        - log RMSE = sqrt(mean(d²));
        - δ_k = % with max(ẑ/z, z/ẑ) < 1.25^k, k = 1, 2, 3.

        With no valid entry every metric is NaN, ``n_valid`` is 0 and a ``RuntimeWarning`` is issued.

    Raises:
        InputError: shapes differ, values are not numeric, a used entry is infinite or has a
            negative estimate, or ``n_points`` is not a non-negative integer.
    """
    est = _as_float64(estimate_m, "estimate_m")
    gt = _as_float64(gt_m, "gt_m")
    if est.shape != gt.shape:
        raise InputError(
            f"estimate_m and gt_m must have the same shape, got estimate_m {est.shape} and gt_m {gt.shape}"
        )
    if not isinstance(stereo, StereoConstants):
        raise InputError(
            f"stereo must be a StereoConstants (e.g. MVSEC_BAD_PIX), got {type(stereo).__name__}"
        )
    n_points = _check_n_points(n_points)

    # NaN is the reference's "no GT" marker; gt <= 0 is the raw files' marker; a NaN estimate is a
    # pixel the method left empty.
    # (NaN > 0 is False, so this also drops NaN GT.)
    valid = (gt > 0) & ~np.isnan(est)
    est_v = est[valid]
    gt_v = gt[valid]
    _check_used_values(est_v, gt_v)

    n_valid = int(est_v.size)
    if n_valid == 0:
        warnings.warn(
            "compute_depth_metrics: no entry has both a valid estimate and GT > 0; metrics are NaN",
            RuntimeWarning,
            stacklevel=2,
        )
        return _nan_metrics(n_points if n_points is not None else 0)

    est_v = est_v + _EPS
    gt_v = gt_v + _EPS
    abs_err = np.abs(est_v - gt_v)
    log_diff = np.log(gt_v) - np.log(est_v)
    return DepthMetrics(
        mae_m=float(abs_err.mean()),
        median_ae_m=_lower_median(abs_err),
        bad_pix_pct=_bad_pix_pct(est_v, gt_v, stereo),
        silog=float(np.mean(log_diff**2) - np.mean(log_diff) ** 2),
        aerr_rel_pct=100.0 * float(np.mean(abs_err / est_v)),
        log_rmse=float(np.sqrt(np.mean(log_diff**2))),
        delta1_pct=_delta_pct(est_v, gt_v, 1),
        delta2_pct=_delta_pct(est_v, gt_v, 2),
        delta3_pct=_delta_pct(est_v, gt_v, 3),
        n_points=n_points if n_points is not None else n_valid,
        n_valid=n_valid,
    )


def _as_float64(values: Any, name: str) -> np.ndarray:
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be a numeric array of depths in metres: {exc}") from exc


def _check_n_points(n_points: Any) -> int | None:
    if n_points is None:
        return None
    # bool is an int subclass but never a meaningful count.
    if isinstance(n_points, bool) or not isinstance(n_points, int | np.integer) or n_points < 0:
        raise InputError(
            f"n_points must be a non-negative int (pixels that received a depth) or None, got {n_points!r}"
        )
    return int(n_points)


def _check_used_values(est_v: np.ndarray, gt_v: np.ndarray) -> None:
    # Infinite or negative values would silently turn every metric into inf/NaN.
    if not np.all(np.isfinite(gt_v)):
        raise InputError("gt_m must be finite where it is not NaN; mark missing GT with NaN or 0")
    if not np.all(np.isfinite(est_v)):
        raise InputError("estimate_m must be finite where it is not NaN; mark missing estimates with NaN")
    if np.any(est_v < 0):
        raise InputError("estimate_m must be >= 0 metres where GT is valid; mark missing estimates with NaN")


def _lower_median(values: np.ndarray) -> float:
    """Lower median of a 1-D array (for even n the smaller middle value), like ``torch.median``."""
    k = (values.size - 1) // 2
    return float(np.partition(values, k)[k])


def _bad_pix_pct(est_v: np.ndarray, gt_v: np.ndarray, stereo: StereoConstants) -> float:
    inv_err = np.abs(1.0 / est_v - 1.0 / gt_v)
    disp_err_px = inv_err * stereo.baseline_m * stereo.focal_px
    rel_disp_err = inv_err * gt_v  # = disp_err / true disparity b·f/z
    bad = (disp_err_px > _BAD_PIX_DISP_PX) & (rel_disp_err > _BAD_PIX_REL)
    return 100.0 * float(np.mean(bad))


def _delta_pct(est_v: np.ndarray, gt_v: np.ndarray, k: int) -> float:
    ratio = np.maximum(est_v / gt_v, gt_v / est_v)
    return 100.0 * float(np.mean(ratio < _DELTA_BASE**k))


def _nan_metrics(n_points: int) -> DepthMetrics:
    nan = math.nan
    return DepthMetrics(nan, nan, nan, nan, nan, nan, nan, nan, nan, n_points=n_points, n_valid=0)


# (header, field, scale) in the paper's column order; None scale marks the length columns.
_COLUMNS: tuple[tuple[str, str, float | None], ...] = (
    ("Mean Err [{unit}]", "mae_m", None),
    ("Median Err [{unit}]", "median_ae_m", None),
    ("bad-pix [%]", "bad_pix_pct", 1.0),
    ("SILog Err [×100]", "silog", 100.0),
    ("AErrR [%]", "aerr_rel_pct", 1.0),
    ("log RMSE [×100]", "log_rmse", 100.0),
    ("δ<1.25 [%]", "delta1_pct", 1.0),
    ("δ<1.25² [%]", "delta2_pct", 1.0),
    ("δ<1.25³ [%]", "delta3_pct", 1.0),
)
_LENGTH_SCALE = {"cm": 100.0, "m": 1.0}
_MISSING = "–"


def format_metrics_table(
    rows: Mapping[str, DepthMetrics] | Sequence[tuple[str, DepthMetrics]],
    *,
    length_unit: Literal["cm", "m"] = "m",
    title: str | None = None,
) -> str:
    """Render metrics as a GitHub Markdown table in the paper's column order and print units.

    Args:
        rows: method name -> metrics, as a mapping or a sequence of ``(name, metrics)`` pairs;
            the order is kept.
        length_unit: unit of Mean/Median Err: ``"cm"`` (the paper's MVSEC) or ``"m"`` (DSEC).
        title: optional bold line printed above the table.

    Returns:
        The table text, ending with a newline. Values have 2 decimals, #Points is in million with
        4 decimals, SILog and log RMSE are ×100, NaN prints as "–".
    """
    if length_unit not in _LENGTH_SCALE:
        raise InputError(f"length_unit must be 'cm' or 'm', got {length_unit!r}")
    items = _row_items(rows)
    headers = ["Method", *(h.format(unit=length_unit) for h, _, _ in _COLUMNS), "#Points [million]"]
    lines = [] if title is None else [f"**{title}**", ""]
    lines.append(_md_row(headers))
    lines.append("|" + "|".join([":---", *["---:"] * (len(headers) - 1)]) + "|")
    for name, metrics in items:
        lines.append(_md_row([_escape_cell(name), *_metric_cells(metrics, _LENGTH_SCALE[length_unit])]))
    return "\n".join(lines) + "\n"


def _row_items(rows: Any) -> list[tuple[str, DepthMetrics]]:
    items = list(rows.items()) if isinstance(rows, Mapping) else list(rows)
    for i, item in enumerate(items):
        if not (isinstance(item, tuple) and len(item) == 2 and isinstance(item[1], DepthMetrics)):
            raise InputError(
                "rows must map method names to DepthMetrics or be (name, DepthMetrics) pairs; "
                f"row {i} is {item!r}"
            )
    return [(str(name), metrics) for name, metrics in items]


def metric_cells(metrics: DepthMetrics, length_unit: Literal["cm", "m"]) -> list[str]:
    """The ten metrics and #Points of one row as table cells, in the paper's order and units."""
    if length_unit not in _LENGTH_SCALE:
        raise InputError(f"length_unit must be 'cm' or 'm', got {length_unit!r}")
    return _metric_cells(metrics, _LENGTH_SCALE[length_unit])


def _metric_cells(metrics: DepthMetrics, length_scale: float) -> list[str]:
    cells = []
    for _, field_name, scale in _COLUMNS:
        value = getattr(metrics, field_name) * (length_scale if scale is None else scale)
        cells.append(_fmt(value, 2))
    cells.append(_fmt(metrics.n_points / 1e6, 4))
    return cells


def _fmt(value: float, decimals: int) -> str:
    return _MISSING if math.isnan(value) else f"{value:.{decimals}f}"


def _escape_cell(text: str) -> str:
    # A bare '|' would split the cell in GitHub Markdown.
    return text.replace("|", "\\|")


def _md_row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"
