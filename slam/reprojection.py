"""The paper's "reprojection" rows: depth from DSIs built with ground-truth poses against depth from the
same events back-projected with other poses (tracked ones, or any estimate such as ES-PTAM's).

For each pose source the sequence's DSIs are rebuilt along that trajectory (reference views included)
and MC-EMVS argmax and DERD-Net depth are compared with the ground-truth depth at the same times. The
relative change of each metric with respect to the ground-truth-pose run says how much the pose
errors cost in depth.

After offline tracking with DERD-Net maps the ground-truth-pose DSIs exist already: they are the
keyframes' own. :class:`GtPoseWindows`, the tracker's keyframe mapper, evaluates them as they are
built, so the ``gt`` rows cost no DSI and no network run of their own.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass, field

from core.errors import InputError
from evaluation.depth_metrics import DepthMetrics
from evaluation.paired_errors import PairedError
from geometry.trajectory import Trajectory, format_time_range_s
from mapping import DepthPlanes, SemiDenseDepth
from sequences.sequence import Sequence
from slam.depth_comparison import (
    ComparisonConfig,
    ComparisonWeights,
    DepthComparison,
    WindowEvaluator,
    WindowMaps,
    comparison_dsi_config,
    run_depth_comparison,
)
from slam.offline_tracking import MapNetworks, keyframe_depth
from slam.window_dsi import DsiConfig, WindowDsi

# report.json names of the comparison's methods (the ensemble when there is one, else the member)
REPORT_METHODS = {
    "mcemvs": ("argmax",),
    "derdnet": ("derdnet", "derdnet_member", "derdnet_multipixel", "derdnet_multipixel_member"),
}
REPORT_FIELDS = ("mae_m", "median_ae_m", "bad_pix_pct", "n_points")


@dataclass(frozen=True, eq=False)
class PoseSourceDepth:
    """Depth metrics of every pose source: ``metrics[source][method][filter]``, their errors split
    by GT pixel class, ``by_gt_class[source][method][filter][class]`` (see
    :func:`evaluation.gt_classes.class_errors`; empty for runs whose files predate it), and DERD-Net
    against MC-EMVS on the pixels both estimated, ``paired[source][filter]``."""

    comparisons: dict[str, DepthComparison]
    metrics: dict[str, dict[str, dict[str, DepthMetrics]]]
    by_gt_class: dict[str, dict[str, dict[str, dict]]] = field(default_factory=dict)
    paired: dict[str, dict[str, PairedError]] = field(default_factory=dict)

    def relative_change(self, source: str, reference: str = "gt") -> dict[str, dict[str, dict[str, float]]]:
        """(value(source) - value(reference)) / value(reference) of each report field."""
        out: dict[str, dict[str, dict[str, float]]] = {}
        for method, by_filter in self.metrics[source].items():
            for name, metrics in by_filter.items():
                base = self.metrics[reference][method][name].to_dict()
                cur = metrics.to_dict()
                out.setdefault(method, {})[name] = {
                    key: (cur[key] - base[key]) / base[key] if base[key] else float("nan")
                    for key in REPORT_FIELDS
                }
        return out

    def to_dict(self) -> dict:
        """``depth.<source>.<method>.<filter>.{metrics}`` plus ``relative_change`` per non-GT source."""
        out: dict = {
            source: {m: {f: v.to_dict() for f, v in by_f.items()} for m, by_f in by_m.items()}
            for source, by_m in self.metrics.items()
        }
        if "gt" in self.metrics:
            out["relative_change"] = {s: self.relative_change(s) for s in self.metrics if s != "gt"}
        return out


def one_ensemble(weights: ComparisonWeights) -> ComparisonWeights:
    """The ensemble the reprojection rows use: the single-pixel one when given, else the multi-pixel."""
    return dataclasses.replace(weights, multi=()) if weights.single else weights


class GtPoseWindows:
    """The ground-truth-pose rows of the reprojection experiment, made from the offline keyframes' DSIs.

    Pass it to :func:`slam.offline_tracking.run_offline_tracking` as ``keyframe_mapper`` (with
    ``dsi=gt_windows.dsi_config``): every keyframe window with ground truth is evaluated once, all
    methods and both filters, and the keyframe map is the DERD-Net depth of ``map_filter`` from that
    same network run. Then pass ``{"gt": gt_windows.evaluator}`` to :func:`depth_by_pose_source`.

    Args:
        sequence: the sequence (its own poses build the keyframe DSIs).
        weights: one DERD-Net ensemble, single-pixel (``single``) or multi-pixel (``multi``).
        config: the comparison's settings (the same as for the other pose sources).
        cameras: ``"stereo"`` or ``"monocular"``.
        map_filter: the keyframe maps' pixel filter (``"orig"`` or ``"denser"``).
        on_window: called with ("gt", maps) for every evaluated window.
    """

    def __init__(
        self,
        sequence: Sequence,
        weights: ComparisonWeights,
        *,
        config: ComparisonConfig,
        cameras: str,
        map_filter: str,
        on_window: Callable[[str, WindowMaps], None] | None = None,
    ) -> None:
        self.weights = one_ensemble(weights)
        self.dsi_config: DsiConfig = comparison_dsi_config(config, (cameras,))
        planes = DepthPlanes(*sequence.depth_range_m, config.num_planes)
        self.evaluator = WindowEvaluator(sequence, self.weights, planes, config, (cameras,))
        self.sequence, self.cameras, self.map_filter = sequence, cameras, map_filter
        self.on_window = on_window
        self.networks = MapNetworks(device=config.device, precision=config.precision)

    def __call__(self, window: WindowDsi) -> SemiDenseDepth:
        """The keyframe depth of a window (evaluated for the ``gt`` rows when it has ground truth)."""
        nets = self.weights.single or self.weights.multi
        dsi = window.fused if self.cameras == "stereo" else window.per_camera["left"]
        gt = self.evaluator.ground_truth(window.t_ref_us)
        if gt is None:
            return keyframe_depth(dsi, "derdnet", self.map_filter, self.sequence.dataset, nets, self.networks)
        self.evaluator.timings_s["dsi"] += sum(window.timings_s.values())
        maps = self.evaluator.evaluate(window, gt)
        if self.on_window is not None:
            self.on_window("gt", maps)
        method = next(
            m for m in REPORT_METHODS["derdnet"] if (self.cameras, m, self.map_filter) in maps.depth_m
        )
        depth = maps.depth_m[(self.cameras, method, self.map_filter)]
        grid = window.grid
        return SemiDenseDepth(depth, maps.confidence[self.cameras], grid.camera, grid.T_world_rv)


def _check_covers(trajectory: Trajectory, sequence: Sequence, source: str) -> None:
    t0, t1 = sequence.time_range_us
    if trajectory.end_us < t0 or trajectory.start_us > t1:
        raise InputError(
            f"the {source} poses cover {trajectory.time_range_s} but {sequence.name}'s events span "
            f"{format_time_range_s(t0, t1)}; both must be on the sequence clock"
        )


def depth_by_pose_source(
    sequence: Sequence,
    poses: dict[str, Trajectory],
    weights: ComparisonWeights,
    *,
    config: ComparisonConfig | None = None,
    cameras: str = "stereo",
    time_range_us: tuple[int, int] | None = None,
    max_windows: int | None = None,
    progress: bool = False,
    on_window: Callable[[str, WindowMaps], None] | None = None,
    evaluators: dict[str, WindowEvaluator] | None = None,
) -> PoseSourceDepth:
    """Run the depth comparison once per pose source on the windows all sources cover.

    Args:
        sequence: the sequence (its own trajectory is the ground truth).
        poses: ``T_world_left`` per source name, e.g. ``{"gt": seq.trajectory, "tracked": est}``.
        weights: DERD-Net ensembles: ``single`` gives the ``derdnet`` rows, or ``multi`` when
            ``single`` is empty (multi-pixel maps).
        cameras: ``"stereo"`` or ``"monocular"``.
        time_range_us: restrict the windows; by default the span every source covers.
        on_window: called with (pose source, maps) for every window evaluated here.
        evaluators: per pose source, an evaluator that holds some of its windows already (e.g.
            :attr:`GtPoseWindows.evaluator`); those are pooled, not rebuilt. The same ``config``,
            ``cameras`` and weights must have made it.
    """
    for source, trajectory in poses.items():
        _check_covers(trajectory, sequence, source)
    start = max(t.start_us for t in poses.values())
    end = min(t.end_us for t in poses.values())
    if time_range_us is not None:
        start, end = max(start, time_range_us[0]), min(end, time_range_us[1])
    comparisons, metrics, by_class, paired = {}, {}, {}, {}
    for source, trajectory in poses.items():
        seq = dataclasses.replace(sequence, trajectory=trajectory, pose_source=source)
        result = run_depth_comparison(
            seq,
            one_ensemble(weights),
            config=config,
            time_range_us=(start, end),
            max_windows=max_windows,
            camera_setups=(cameras,),
            progress=progress,
            on_window=None if on_window is None else functools.partial(on_window, source),
            evaluator=(evaluators or {}).get(source),
        )
        comparisons[source] = result
        by_method: dict[str, dict[str, DepthMetrics]] = {}
        for name, candidates in REPORT_METHODS.items():
            for method in candidates:
                found = {
                    f: m for (c, meth, f), m in result.metrics.items() if c == cameras and meth == method
                }
                if found:
                    by_method[name] = found
                    by_class.setdefault(source, {})[name] = {
                        f: result.by_gt_class[(cameras, method, f)]
                        for f in found
                        if (cameras, method, f) in result.by_gt_class
                    }
                    if name == "derdnet":
                        paired[source] = {f: result.paired[(cameras, method, f)] for f in found}
                    break
        metrics[source] = by_method
    return PoseSourceDepth(comparisons, metrics, by_class, paired)
