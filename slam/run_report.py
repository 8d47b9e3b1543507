"""``report.json`` and ``report.md`` of a run (written by ``slam-run``, rebuilt by ``slam-eval run``)."""

from __future__ import annotations

from evaluation.depth_metrics import DepthMetrics
from evaluation.gt_classes import CLASS_LEGEND, class_table
from evaluation.paired_errors import PAIRED_LEGEND
from evaluation.trajectory_metrics import POORLY_CONDITIONED, TrajectoryErrors
from slam.reprojection import REPORT_FIELDS, PoseSourceDepth

REPORT_VERSION = 1
DEPTH_FIGURE = "depth_comparison.png"  # a reprojection run's depth grid (slam.cli.run_figures)


def _metrics_subset(m: DepthMetrics) -> dict:
    d = m.to_dict()
    return {key: d[key] for key in REPORT_FIELDS}


def build_report(
    sequence_name: str,
    mode: str,
    cameras: str,
    depth: PoseSourceDepth,
    errors: TrajectoryErrors,
    unaligned: TrajectoryErrors,
    timings_s: dict[str, float],
) -> dict:
    """``report.json``.

    Schema (version 1)::

        version, sequence, mode, cameras
        tracking: {ate_rmse_m, are_rmse_deg, alignment, scale, num_pairs, ate_m: {...}, are_deg: {...},
                   T_gt_est, alignment_conditioning, unaligned: {ate_rmse_m, are_rmse_deg},
                   window_us: [first, last window]}
                  (of the poses that rebuilt the DSIs, against ground truth, over the windows' span)
        depth: {<pose source>: {<method>: {<filter>: {mae_m, median_ae_m, bad_pix_pct, n_points}}},
                relative_change: {<pose source>: {<method>: {<filter>: {same keys, relative}}}}}
               pose sources "gt" and "tracked"; methods "mcemvs" (argmax) and "derdnet"
        depth_full: all ten metrics, same nesting
        depth_by_gt_class: {<pose source>: {<method>: {<filter>: {<class>: {n_points, mae_m,
                   contribution_m, floor_m}}}}}, classes smooth / discontinuity / beyond_range
                   (evaluation.gt_classes; absent in re-evaluations of runs older than it)
        depth_same_pixels: {<pose source>: {<filter>: {n_points, mae_m, reference_mae_m, ratio}}}:
                   DERD-Net (mae_m) against MC-EMVS (reference_mae_m) on the pixels both estimated
        figures: {depth_comparison: {file, t_us: the window shown}}
        timing_s: {total, <pose source>.dsi, <pose source>.argmax, <pose source>.derdnet, tracking, mapping}
                  (gt.* is part of mapping when the keyframe windows served both, see GtPoseWindows)
    """
    full = depth.to_dict()
    short = {
        source: {m: {f: _metrics_subset(v) for f, v in by_f.items()} for m, by_f in by_m.items()}
        for source, by_m in depth.metrics.items()
    }
    short["relative_change"] = full.get("relative_change", {})
    return {
        "version": REPORT_VERSION,
        "sequence": sequence_name,
        "mode": mode,
        "cameras": cameras,
        "tracking": {**errors.to_dict(), "unaligned": _unaligned(unaligned)},
        "depth": short,
        "depth_full": {k: v for k, v in full.items() if k != "relative_change"},
        **({"depth_by_gt_class": depth.by_gt_class} if depth.by_gt_class else {}),
        **({"depth_same_pixels": _paired_dict(depth)} if depth.paired else {}),
        "timing_s": timings_s,
    }


def _paired_dict(depth: PoseSourceDepth) -> dict:
    return {source: {f: p.to_dict() for f, p in by_f.items()} for source, by_f in depth.paired.items()}


def _unaligned(errors: TrajectoryErrors) -> dict:
    return {"ate_rmse_m": errors.ate_m.rmse, "are_rmse_deg": errors.are_deg.rmse}


def _errors_text(t: dict) -> str:
    """ATE / ARE with their alignment, the unaligned figures, and a warning for a loose alignment."""
    text = (
        f"ATE RMSE {t['ate_rmse_m']:.4f} m, ARE RMSE {t['are_rmse_deg']:.3f}° ({t['alignment']} alignment, "
        f"{t['num_pairs']} poses); unaligned ATE RMSE {t['unaligned']['ate_rmse_m']:.4f} m, ARE RMSE "
        f"{t['unaligned']['are_rmse_deg']:.3f}°."
    )
    if t["alignment"] != "none" and not t.get("alignment_conditioning", 1.0) >= POORLY_CONDITIONED:
        text += (
            f" The evaluated path is nearly straight (σ2/σ1 = {t['alignment_conditioning']:.3f}): the "
            "position-only alignment leaves the rotation about it free, so read the unaligned ARE."
        )
    return text


def report_markdown(report: dict) -> str:
    """report.md: the depth table in the paper's reprojection layout, ATE/ARE and the plots."""
    t = report["tracking"]
    lines = [
        f"# {report['sequence']}: {report['mode']} ({report['cameras']})",
        "",
        f"Poses that rebuilt the DSIs: {_errors_text(t)}",
        "",
        "| Poses | Method | Pixels | Mean Err [m] | Median Err [m] | bad-pix [%] | #Points | Δ Mean "
        "| Δ Median |",
        "|:---|:---|:---|---:|---:|---:|---:|---:|---:|",
    ]
    names = {"mcemvs": "MC-EMVS" if report["cameras"] == "stereo" else "EMVS", "derdnet": "DERD-Net"}
    change = report["depth"].get("relative_change", {})
    for source in ("gt", "tracked"):
        for method, by_f in report["depth"][source].items():
            for f, m in by_f.items():
                rel = change.get(source, {}).get(method, {}).get(f)
                d_mean = f"{100 * rel['mae_m']:+.1f} %" if rel else "–"
                d_median = f"{100 * rel['median_ae_m']:+.1f} %" if rel else "–"
                lines.append(
                    f"| {source} | {names[method]} | F_{f} | {m['mae_m']:.3f} | {m['median_ae_m']:.3f} | "
                    f"{m['bad_pix_pct']:.2f} | {m['n_points']} | {d_mean} | {d_median} |"
                )
    lines += _paired_table(report, names)
    lines += _class_table(report, names)
    figure = report.get("figures", {}).get("depth_comparison")
    if figure is not None:
        lines += [
            "",
            f"Depth at {figure['t_us'] / 1e6:.6f} s (rows: GT poses, tracked poses; inverse "
            "depth, near = red"
            + ("; last column: the GT class of DERD-Net's pixels" if "depth_by_gt_class" in report else "")
            + "):",
            "",
            f"![depth comparison]({figure['file']})",
        ]
    lines += [
        "",
        "![trajectory](trajectory_top_view.png)",
        "",
        "![errors](trajectory_errors.png)",
        "",
    ]
    return "\n".join(lines)


def _paired_table(report: dict, names: dict[str, str]) -> list[str]:
    """DERD-Net against the argmax on the pixels both estimated (none for old runs)."""
    paired = report.get("depth_same_pixels")
    if not paired:
        return []
    argmax = names["mcemvs"]
    lines = [
        "",
        PAIRED_LEGEND.format(argmax=argmax),
        "",
        f"| Poses | Pixels | #Points | DERD-Net Mean Err [m] | {argmax} Mean Err [m] | Ratio |",
        "|:---|:---|---:|---:|---:|---:|",
    ]
    for source, by_f in paired.items():
        for f, p in by_f.items():
            if p["n_points"]:
                lines.append(
                    f"| {source} | F_{f} | {p['n_points']} | {p['mae_m']:.3f} | {p['reference_mae_m']:.3f} "
                    f"| {'–' if p['ratio'] is None else format(p['ratio'], '.3f')} |"
                )
    return lines


def _class_table(report: dict, names: dict[str, str]) -> list[str]:
    """Where the mean errors come from: the depth rows split by GT pixel class (none for old runs)."""
    split = report.get("depth_by_gt_class")
    if not split:
        return []
    rows = [
        ([source, names[method], f"F_{f}"], classes)
        for source, by_method in split.items()
        for method, by_f in by_method.items()
        for f, classes in by_f.items()
    ]
    table = class_table(["Poses", "Method", "Pixels"], rows)
    return ["", "Where the mean errors come from. " + CLASS_LEGEND, "", *table]


def tracking_report(
    sequence_name: str,
    mode: str,
    cameras: str,
    map_source: str,
    errors: TrajectoryErrors,
    unaligned: TrajectoryErrors,
) -> dict:
    """``report.json`` of an offline / online run.

    Schema (version 1)::

        version, sequence, mode, cameras, map_source
        tracking: {ate_rmse_m, are_rmse_deg, alignment, scale, num_pairs, ate_m, are_deg, T_gt_est,
                   alignment_conditioning, unaligned: {ate_rmse_m, are_rmse_deg},
                   frames, lost, relocalizations, relocalize_attempts, relocalize_s, realtime_factor,
                   tracking_s, mapping_s[, online: keyframes, loop_realtime_factor, mapping_wait_s,
                   bootstrap_s]}
        timing_s: {total, tracking, mapping}

    The run starts at the GT pose, so the unaligned errors are meaningful too; on a nearly straight
    drive a position-only alignment barely constrains the roll about the driving direction
    (``alignment_conditioning``, see :class:`evaluation.trajectory_metrics.TrajectoryErrors`).
    """
    return {
        "version": REPORT_VERSION,
        "sequence": sequence_name,
        "mode": mode,
        "cameras": cameras,
        "map_source": map_source,
        "tracking": {**errors.to_dict(), "unaligned": _unaligned(unaligned)},
    }


def tracking_markdown(report: dict) -> str:
    """report.md of an offline / online run."""
    t, r = report["tracking"], report
    title = f"# {r['sequence']}: {r['mode']} tracking ({r['cameras']}, {r['map_source']} maps)"
    text = f"{title}\n\n{_errors_text(t)}"
    if "frames" in t:
        text += f" {t['lost']} of {t['frames']} frames LOST; real-time factor {t['realtime_factor']:.2f}"
        if "loop_realtime_factor" in t:
            # runs made before bootstrap_s was reported have none
            bootstrap = f", after a {t['bootstrap_s']:.1f} s bootstrap" if "bootstrap_s" in t else ""
            loop = t["loop_realtime_factor"]
            text += f" (tracking), {loop:.2f} (whole loop, {t['keyframes']} keyframes{bootstrap})."
        else:
            text += " (tracking)."
    return text + "\n\n![trajectory](trajectory_top_view.png)\n\n![errors](trajectory_errors.png)\n"
