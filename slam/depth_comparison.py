"""The DERD-Net paper's depth comparison on one sequence (its Tables 2/8/9 and Fig. 3, for our data).

For every window with ground truth the stereo (fused) and monocular (left) DSIs are built ONCE, then
each method is evaluated on the pixel sets of the two filters ``F_orig`` and ``F_denser``:

========================== ============================================================================
method id                  what it is
========================== ============================================================================
``argmax``                 (MC-)EMVS argmax (:func:`mapping.argmax_depth`, median filter included)
``argmax_mf``              the same grown by the 4-neighbour morphological filter ("+ MF")
``derdnet_member``         DERD-Net single-pixel, the FIRST (even) ensemble member alone ("without EL")
``derdnet``                DERD-Net single-pixel, all members averaged (the paper's default)
``derdnet_multipixel_member`` / ``derdnet_multipixel``: the same with the 3x3 multi-pixel networks
========================== ============================================================================

Estimates and ground truth are pooled over the windows per (camera setup, method, filter) and the
ten metrics are computed once on the pool (:func:`evaluation.compute_depth_metrics`: estimates are
already clipped to the checkpoint's [zmin, zmax] by the network output mapping; GT is NOT clipped).
``n_points`` is the number of pixels that received a depth, with or without GT (the paper's #Points).
Each pooled error is also split by the GT pixel's class (:mod:`evaluation.gt_classes`: smooth, at a
depth discontinuity, beside an occluder, beyond the DSI's depth range), which says where a method's
mean error comes from. Each DERD-Net row is also paired with the argmax of its filter on the pixels
both estimated (:mod:`evaluation.paired_errors`): the like-for-like error ratio.

Deviation from the reference, on purpose: a multi-pixel depth map averages overlapping 3x3
predictions and each pixel of the map is evaluated ONCE; the reference counts every one of the 9
outputs of every selected pixel as its own entry (overlapping pixels several times). Its #Points,
the size of the 3x3 dilation of the selection, equals ours.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from collections.abc import Sequence as SequenceOf
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tqdm import tqdm

from core.errors import ConfigError, InputError
from evaluation import DSEC_BAD_PIX, MVSEC_BAD_PIX, DepthMetrics, StereoConstants, compute_depth_metrics
from evaluation.depth_metrics import metric_cells
from evaluation.gt_classes import NO_GT, class_errors, class_table, gt_pixel_classes
from evaluation.paired_errors import PairedError, paired_error, pool_paired_errors
from geometry.camera import PinholeCamera
from mapping import (
    ArgmaxDepthConfig,
    DepthPlanes,
    Dsi,
    argmax_depth,
    confidence_and_argmax,
    morphological_filter,
    pixel_filter,
)
from mapping.derdnet import (
    DerdNetCheckpoint,
    confidence_and_sub_dsis,
    load_checkpoint,
    merge_neighbourhoods,
    normalised_to_depth,
    resolve_device,
    selected_pixels,
    selection_mask,
    thread_limit,
)
from mapping.derdnet.fast_forward import FastDerdNet, check_precision
from mapping.derdnet.inference import DEFAULT_BATCH_SIZE
from mapping.derdnet.shipped import shipped_checkpoint_paths
from sequences.registry import DSEC_DRIVES, MVSEC_SEQUENCES
from sequences.sequence import Sequence
from slam.window_dsi import DsiConfig, DsiVolumes, WindowDsi, WindowDsiBuilder

CameraSetup = Literal["stereo", "monocular"]
CAMERA_SETUPS: tuple[str, ...] = ("stereo", "monocular")
FILTERS: tuple[str, ...] = ("orig", "denser")
METHODS: tuple[str, ...] = (
    "argmax",
    "argmax_mf",
    "derdnet_member",
    "derdnet",
    "derdnet_multipixel_member",
    "derdnet_multipixel",
)
# The weight group each DERD-Net method needs, and whether it averages all members.
_DERD_METHODS: dict[str, tuple[str, bool]] = {
    "derdnet_member": ("single", False),
    "derdnet": ("single", True),
    "derdnet_multipixel_member": ("multi", False),
    "derdnet_multipixel": ("multi", True),
}
_EXPECTED_OUTPUTS = {"single": 1, "multi": 9}


def method_label(method: str, cameras: str) -> str:
    """The paper's name of a method (``EMVS`` is the monocular argmax, ``MC-EMVS`` the stereo one)."""
    argmax = "MC-EMVS" if cameras == "stereo" else "EMVS"
    return {
        "argmax": argmax,
        "argmax_mf": f"{argmax} + MF",
        "derdnet_member": "DERD-Net without EL",
        "derdnet": "DERD-Net",
        "derdnet_multipixel_member": "DERD-Net multi-pixel without EL",
        "derdnet_multipixel": "DERD-Net multi-pixel",
    }[method]


def modality_label(cameras: str, filter_name: str) -> str:
    """The paper's modality cell, e.g. ``stereo + F_orig``."""
    return f"{cameras} + F_{filter_name}"


@dataclass(frozen=True, eq=False)
class ComparisonWeights:
    """DERD-Net ensembles of the comparison: each group holds its members, the first is the "even" one.

    Attributes:
        single: single-pixel members for stereo DSIs (empty: no single-pixel rows).
        multi: multi-pixel (9-output) members for stereo DSIs (empty: no multi-pixel rows).
        single_monocular, multi_monocular: members for monocular DSIs; None uses the stereo ones
            (the report says so: the official MVSEC release has no monocular weights).

    A group with one member gives only the member ("without EL") row, not the ensemble row.
    """

    single: tuple[DerdNetCheckpoint, ...] = ()
    multi: tuple[DerdNetCheckpoint, ...] = ()
    single_monocular: tuple[DerdNetCheckpoint, ...] | None = None
    multi_monocular: tuple[DerdNetCheckpoint, ...] | None = None

    @classmethod
    def load(
        cls,
        single: SequenceOf[str | Path] = (),
        multi: SequenceOf[str | Path] = (),
        single_monocular: SequenceOf[str | Path] | None = None,
        multi_monocular: SequenceOf[str | Path] | None = None,
    ) -> ComparisonWeights:
        """Load checkpoints (official or ours, :func:`mapping.derdnet.load_checkpoint`) from paths."""

        def group(paths):
            return None if paths is None else tuple(load_checkpoint(p) for p in paths)

        return cls(group(single) or (), group(multi) or (), group(single_monocular), group(multi_monocular))

    def members(self, cameras: str, kind: str) -> tuple[DerdNetCheckpoint, ...]:
        """The members of group ``kind`` (``"single"`` / ``"multi"``) used on ``cameras`` DSIs."""
        stereo = self.single if kind == "single" else self.multi
        if cameras == "stereo":
            return stereo
        mono = self.single_monocular if kind == "single" else self.multi_monocular
        return stereo if mono is None else mono

    @property
    def empty(self) -> bool:
        return not (self.single or self.multi or self.single_monocular or self.multi_monocular)

    def sources(self) -> dict[str, list[str]]:
        """Group name -> checkpoint sources, for reports (``*_monocular`` only when given)."""
        out = {"single": [c.source for c in self.single], "multi": [c.source for c in self.multi]}
        for name in ("single_monocular", "multi_monocular"):
            group = getattr(self, name)
            if group is not None:
                out[name] = [c.source for c in group]
        return out


def default_weights() -> ComparisonWeights:
    """The weights shipped with the toolkit (trained on the synthetic street drives, D = 100, 4-50 m).

    The stereo single-pixel ensemble is required; multi-pixel and monocular ones are used when installed.

    Raises:
        ConfigError: when no stereo weights are installed, naming the flags that pass weights explicitly.
    """

    def optional(kind: str) -> list[Path] | None:
        try:
            return shipped_checkpoint_paths(kind)
        except ConfigError:
            return None

    try:
        single = shipped_checkpoint_paths("stereo")
    except ConfigError as exc:
        raise ConfigError(
            f"{exc}. Pass --weights-single EVEN ODD and/or --weights-multi EVEN ODD (any compatible "
            "checkpoints, e.g. the official DERD-Net ones), optionally --weights-single-mono EVEN ODD"
        ) from None
    return ComparisonWeights.load(
        single=single, multi=optional("multipixel") or (), single_monocular=optional("monocular")
    )


@dataclass(frozen=True)
class ComparisonConfig:
    """How the comparison builds DSIs, selects pixels and runs the networks.

    Attributes:
        num_planes: D of the DSIs (must match the checkpoints').
        voting, fusion: DSI votes and stereo fusion (:class:`slam.window_dsi.DsiConfig`).
        max_confidence: 8-bit confidence scale pin of the pixel selection (0 = per-DSI max).
        median_size: the argmax baseline's median filter window (MC-EMVS: 5).
        gt_max_dt_us: largest |t_gt - t_ref| [µs] for a window's ground truth; None = half the
            protocol's window step.
        batch_size: Sub-DSIs per forward pass.
        device: ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``"auto"``.
        num_threads: torch / numba threads during the run (None: leave as they are).
        precision: ``"float32"`` (default) or ``"bfloat16"``: the networks' arithmetic
            (:class:`~mapping.derdnet.fast_forward.FastDerdNet`; bf16 changes depths by a few cm).
    """

    num_planes: int = 100
    voting: Literal["bilinear", "nearest"] = "bilinear"
    fusion: str = "harmonic"
    max_confidence: float = 0.0
    median_size: int = 5
    gt_max_dt_us: int | None = None
    batch_size: int = DEFAULT_BATCH_SIZE
    device: str = "cpu"
    num_threads: int | None = None
    precision: str = "float32"

    def __post_init__(self) -> None:
        check_precision(self.precision)


@dataclass(frozen=True, eq=False)
class WindowMaps:
    """Everything one window contributed, kept for figures (only for the windows asked for).

    Attributes:
        t_ref_us: reference time.
        T_world_rv: (4, 4) pose of the reference view (from the poses that built the DSI).
        camera: the DSI's virtual pinhole.
        gt_m: (H, W) float32 ground-truth depth [m], NaN = none.
        gt_class: (H, W) int8 class of each GT pixel (:func:`evaluation.gt_classes.gt_pixel_classes`).
        depth_range_m: (zmin, zmax) of the DSI [m], which the classes were made for.
        confidence: setup -> (H, W) float32 ray-density maximum of its DSI.
        selection: (setup, filter) -> (H, W) bool DERD-Net pixel selection.
        depth_m: (setup, method, filter) -> (H, W) float32 depth [m], NaN = no estimate.
    """

    t_ref_us: int
    T_world_rv: np.ndarray
    camera: PinholeCamera
    gt_m: np.ndarray
    gt_class: np.ndarray
    depth_range_m: tuple[float, float]
    confidence: dict[str, np.ndarray]
    selection: dict[tuple[str, str], np.ndarray]
    depth_m: dict[tuple[str, str, str], np.ndarray]


@dataclass(frozen=True, eq=False)
class DepthComparison:
    """The comparison's result.

    Attributes:
        sequence, dataset: the sequence name and its protocol (``"dsec"`` / ``"mvsec"``).
        planes: the DSIs' depth planes.
        config: the run's configuration.
        bad_pix: baseline and focal length used by bad-pix.
        windows_us: reference times [µs] of the evaluated windows.
        skipped_us: reference times of windows without ground truth (not evaluated, not counted).
        metrics: (setup, method, filter) -> metrics pooled over the windows, in METHODS order.
        by_gt_class: (setup, method, filter) -> GT class -> the error split of
            :func:`evaluation.gt_classes.class_errors` (n_points, mae_m, contribution_m, floor_m).
        paired: (setup, DERD-Net method, filter) -> its error and the argmax's of the same filter on
            the pixels both estimated (:class:`evaluation.paired_errors.PairedError`).
        weights: the checkpoint sources per weight group.
        maps: per-window maps of the windows asked for (figures).
        timings_s: wall-clock seconds per stage.
    """

    sequence: str
    dataset: str
    planes: DepthPlanes
    config: ComparisonConfig
    bad_pix: StereoConstants
    windows_us: tuple[int, ...]
    skipped_us: tuple[int, ...]
    metrics: dict[tuple[str, str, str], DepthMetrics]
    weights: dict[str, list[str]]
    by_gt_class: dict[tuple[str, str, str], dict[str, dict[str, float | int]]] = field(default_factory=dict)
    paired: dict[tuple[str, str, str], PairedError] = field(default_factory=dict)
    maps: tuple[WindowMaps, ...] = ()
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def length_unit(self) -> str:
        """The paper's unit of mean / median error: cm for MVSEC-like data, m for DSEC-like."""
        return "cm" if self.dataset == "mvsec" else "m"

    @property
    def camera_setups(self) -> tuple[str, ...]:
        return tuple(s for s in CAMERA_SETUPS if any(k[0] == s for k in self.metrics))

    def rows(self, cameras: str) -> list[tuple[str, str, DepthMetrics]]:
        """(method, filter, metrics) of one setup, methods in METHODS order, F_orig before F_denser."""
        return [
            (m, f, self.metrics[(cameras, m, f)])
            for m in METHODS
            for f in FILTERS
            if (cameras, m, f) in self.metrics
        ]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready content (NaN metrics become None, so the file is strict JSON)."""
        results = []
        for (cameras, method, filter_name), m in self.metrics.items():
            values = {
                k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in m.to_dict().items()
            }
            results.append(
                {
                    "cameras": cameras,
                    "method": method,
                    "filter": filter_name,
                    "label": method_label(method, cameras),
                    "modality": modality_label(cameras, filter_name),
                    "metrics": values,
                    "by_gt_class": _json_classes(self.by_gt_class.get((cameras, method, filter_name), {})),
                    **_json_paired(self.paired.get((cameras, method, filter_name))),
                }
            )
        filters = {f: pixel_filter(f, self.dataset) for f in FILTERS}
        return {
            "sequence": self.sequence,
            "dataset": self.dataset,
            "length_unit": self.length_unit,
            "metric_units": "SI: metres, percent 0..100, SILog and log RMSE unscaled (not x100)",
            "dsi": {
                "num_planes": self.planes.num_planes,
                "zmin_m": self.planes.zmin_m,
                "zmax_m": self.planes.zmax_m,
                "spacing": self.planes.spacing,
                "voting": self.config.voting,
                "fusion": self.config.fusion,
            },
            "pixel_filters": {
                f"F_{k}": {"block_size": v.block_size, "c": v.c, "max_confidence": self.config.max_confidence}
                for k, v in filters.items()
            },
            "argmax_median_size": self.config.median_size,
            "bad_pix": {"baseline_m": self.bad_pix.baseline_m, "focal_px": self.bad_pix.focal_px},
            "windows_us": list(self.windows_us),
            "skipped_no_gt_us": list(self.skipped_us),
            "weights": self.weights,
            "timings_s": self.timings_s,
            "results": results,
        }


def _json_paired(paired: PairedError | None) -> dict[str, dict[str, float | int | None]]:
    """A DERD-Net record's ``same_pixels_as_argmax`` entry (none for the argmax rows)."""
    return {} if paired is None else {"same_pixels_as_argmax": paired.to_dict()}


def _json_classes(split: dict[str, dict[str, float | int]]) -> dict[str, dict[str, float | int | None]]:
    return {
        name: {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in fields.items()}
        for name, fields in split.items()
    }


def bad_pix_constants(sequence: Sequence) -> StereoConstants:
    """bad-pix's b and f: the paper's constants for the real benchmark sequences, else the rig's.

    The paper's MVSEC f is the intrinsic fx (not the DSI pinhole's), so the real sequences use the
    published constants; other (synthetic, custom) sequences use the rig baseline and the DSI fx, as
    ``slam-dsi`` does (a monocular rig gets a nominal 1 mm baseline).
    """
    if sequence.name in MVSEC_SEQUENCES:
        return MVSEC_BAD_PIX
    if sequence.name in DSEC_DRIVES:
        return DSEC_BAD_PIX
    fx = float(sequence.rig.dsi_camera.fx)
    return StereoConstants(max(sequence.rig.baseline_m, 1e-3), fx, sequence.name)


def check_weights(weights: ComparisonWeights, planes: DepthPlanes, setups: SequenceOf[str]) -> None:
    """Refuse weights that cannot run on these DSIs, before any DSI is built.

    Raises:
        ConfigError: a single-pixel group with 9-output nets (or the reverse), members that disagree,
            a checkpoint without a depth range.
        InputError: a checkpoint trained for another D, depth range or plane spacing.
    """
    for cameras in setups:
        for kind in ("single", "multi"):
            members = weights.members(cameras, kind)
            own_mono = cameras == "monocular" and getattr(weights, f"{kind}_monocular") is not None
            flag = f"{kind}-pixel weights (--weights-{kind}{'-mono' if own_mono else ''})"
            for ckpt in members:
                meta = ckpt.metadata
                if meta.outputs != _EXPECTED_OUTPUTS[kind]:
                    raise ConfigError(
                        f"{flag}: {ckpt.source} has {meta.outputs} output(s), {kind}-pixel networks have "
                        f"{_EXPECTED_OUTPUTS[kind]}"
                    )
                if meta.zmin_m is None:
                    raise ConfigError(
                        f"{flag}: {ckpt.source} has no depth range, so its output cannot be mapped to "
                        "metres; write a sidecar .json with zmin_m / zmax_m next to it"
                    )
                try:
                    meta.check_planes(planes)
                except InputError as exc:
                    raise InputError(f"{flag}: {ckpt.source}: {exc}") from None
            first = members[0].metadata if members else None
            for ckpt in members[1:]:
                md = ckpt.metadata
                if (md.radius, md.zmin_m, md.zmax_m) != (first.radius, first.zmin_m, first.zmax_m):
                    raise ConfigError(
                        f"{flag}: ensemble members disagree: {members[0].source} (radius {first.radius}, "
                        f"{first.zmin_m:g}-{first.zmax_m:g} m) vs {ckpt.source} (radius {md.radius}, "
                        f"{md.zmin_m:g}-{md.zmax_m:g} m)"
                    )


def _net_on(net: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    """The net in eval mode on ``device``; a copy when that needs changes (the caller's is left alone)."""
    p = next(net.parameters())
    return net if p.device == device and not net.training else copy.deepcopy(net).to(device).eval()


def _raw_outputs(
    votes: np.ndarray,
    confidence: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    radius: int,
    nets: SequenceOf[torch.nn.Module],
    batch_size: int,
    device: torch.device,
    precision: str = "float32",
) -> list[np.ndarray]:
    """RAW (unclipped) outputs (N, outputs) of each net, Sub-DSIs extracted once per chunk for all nets.

    Raw outputs let one forward pass per member serve both the member row and the ensemble row
    (the ensemble averages raw outputs before clipping, as the reference's AveragedNetwork).
    """
    outs = [np.empty((rows.size, net.outputs), np.float32) for net in nets]
    # float32: same outputs as net(x) to 1e-5, faster
    fast = [FastDerdNet(net, device=device, precision=precision) for net in nets]
    with torch.inference_mode():
        for start in range(0, rows.size, batch_size):
            stop = start + batch_size
            # plane by plane: 2x a gather of one Sub-DSI at a time for 2048 Sub-DSIs of a 640x480 DSI
            _, sub = confidence_and_sub_dsis(
                votes, rows[start:stop], cols[start:stop], radius, confidence=confidence
            )
            x = torch.from_numpy(sub).to(device)
            for net, out in zip(fast, outs, strict=True):
                out[start:stop] = net(x).cpu().numpy()
    return outs


def _ensemble_mean(raw: SequenceOf[np.ndarray]) -> np.ndarray:
    # the same float32 operation order as mapping.derdnet.ensemble_forward: ((r0 + r1) + ...) / n
    total = raw[0]
    for r in raw[1:]:
        total = total + r
    return total / np.float32(len(raw))


def _derdnet_maps(
    dsi: Dsi,
    confidence: np.ndarray,
    masks: dict[str, np.ndarray],
    groups: dict[str, tuple[DerdNetCheckpoint, ...]],
    config: ComparisonConfig,
    device_nets: dict[int, torch.nn.Module],
) -> dict[str, dict[str, np.ndarray]]:
    """DERD-Net depth maps (H, W) float32 [m] of one DSI, per pixel selection and DERD-Net method id.

    The networks run once on the union of the selections (a pixel's output depends on its Sub-DSI
    only; F_orig is mostly inside F_denser), and each selection takes its own pixels from there.
    ``confidence`` is the DSI's (H, W) maximum over depth, which scales the Sub-DSIs. ``device_nets``
    caches each network on the device (by ``id`` of the checkpoint's net) across calls.
    """
    device = resolve_device(config.device)
    union = np.logical_or.reduce(list(masks.values()))
    shape = union.shape
    maps: dict[str, dict[str, np.ndarray]] = {name: {} for name in masks}
    # group the networks by Sub-DSI radius so each radius's Sub-DSIs are extracted once
    by_radius: dict[int, list[tuple[str, int, DerdNetCheckpoint]]] = {}
    for kind, members in groups.items():
        for i, ckpt in enumerate(members):
            by_radius.setdefault(ckpt.metadata.radius, []).append((kind, i, ckpt))
    raw: dict[str, list[np.ndarray]] = {kind: [None] * len(m) for kind, m in groups.items()}
    centres: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for radius, items in by_radius.items():
        rows, cols = selected_pixels(union, radius)
        for _, _, ckpt in items:
            if id(ckpt.net) not in device_nets:
                device_nets[id(ckpt.net)] = _net_on(ckpt.net, device)
        nets = [device_nets[id(ckpt.net)] for _, _, ckpt in items]
        outs = _raw_outputs(
            dsi.votes, confidence, rows, cols, radius, nets, config.batch_size, device, config.precision
        )
        for (kind, i, _), out in zip(items, outs, strict=True):
            raw[kind][i] = out
            centres[kind] = (rows, cols)
    for method, (kind, ensemble) in _DERD_METHODS.items():
        members = groups.get(kind, ())
        if not members or (ensemble and len(members) < 2):
            continue
        meta = members[0].metadata
        y = _ensemble_mean(raw[kind]) if ensemble else raw[kind][0]
        z_all = normalised_to_depth(y, meta.zmin_m, meta.zmax_m)  # clips to [0, 1] first
        rows_all, cols_all = centres[kind]
        for name, mask in masks.items():
            keep = mask[rows_all, cols_all]
            rows, cols, z = rows_all[keep], cols_all[keep], z_all[keep]
            if kind == "multi":
                depth = merge_neighbourhoods(rows, cols, z, shape)
            else:
                depth = np.full(shape, np.nan)
                depth[rows, cols] = z[:, 0]
            maps[name][method] = depth.astype(np.float32)
    return maps


def _window_times(
    builder: WindowDsiBuilder, time_range_us: tuple[int, int] | None, max_windows: int | None
) -> np.ndarray:
    seq = builder.sequence
    if max_windows is not None and (not isinstance(max_windows, int) or max_windows < 1):
        raise ConfigError(f"max_windows must be a positive integer or None, got {max_windows!r}")
    if time_range_us is None:
        times = builder.reference_times()
    else:
        t0, t1 = (int(t) for t in time_range_us)
        if t1 <= t0:
            raise ConfigError(f"the time range must have T0 < T1, got {t0 / 1e6:.6f} s, {t1 / 1e6:.6f} s")
        times = builder.reference_times(t0, t1)
    if len(times) == 0:
        s0, s1 = seq.time_range_us
        where = "" if time_range_us is None else f" between {t0 / 1e6:.6f} s and {t1 / 1e6:.6f} s"
        raise InputError(
            f"{seq.name}: no full {seq.dsi_windows.duration_us / 1e6:g} s DSI window{where} (events and "
            f"poses cover {s0 / 1e6:.6f}-{s1 / 1e6:.6f} s on the sequence clock)"
        )
    return times if max_windows is None else times[:max_windows]


class WindowEvaluator:
    """Evaluates the comparison's methods on window DSIs one at a time and pools them on request.

    :func:`run_depth_comparison` builds the DSIs and feeds them in; the reprojection experiment also
    feeds the offline tracker's own keyframe DSIs (:class:`slam.reprojection.GtPoseWindows`), so a DSI
    built for a keyframe map is never built again for the depth table.

    Args:
        sequence: a sequence with ground-truth depth.
        weights: the DERD-Net ensembles (groups left empty give no rows).
        planes: the DSIs' depth planes (the weights are checked against them here).
        config: selection and inference settings.
        setups: camera setups to evaluate (``"stereo"`` reads the fused DSI, ``"monocular"`` the left).
        bad_pix: override of :func:`bad_pix_constants`.

    Attributes:
        timings_s: wall-clock seconds per stage (``dsi`` is added by whoever builds the DSIs).
    """

    def __init__(
        self,
        sequence: Sequence,
        weights: ComparisonWeights,
        planes: DepthPlanes,
        config: ComparisonConfig,
        setups: SequenceOf[str],
        bad_pix: StereoConstants | None = None,
    ) -> None:
        if sequence.depth_gt is None or len(sequence.depth_gt) == 0:
            raise InputError(f"{sequence.name} has no ground-truth depth; the comparison needs it")
        check_weights(weights, planes, setups)
        self.sequence, self.weights, self.planes, self.config = sequence, weights, planes, config
        self.setups = tuple(setups)
        self.constants = bad_pix or bad_pix_constants(sequence)
        half_step = sequence.dsi_windows.step_us // 2
        self.max_dt_us = config.gt_max_dt_us if config.gt_max_dt_us is not None else half_step
        self._argmax_configs = {
            f: ArgmaxDepthConfig(pixel_filter(f, sequence.dataset), config.max_confidence, config.median_size)
            for f in FILTERS
        }
        self._device_nets: dict[int, torch.nn.Module] = {}
        # reference time -> (setup, method, filter) -> (estimates, GT and GT class at them): the pool
        self._pooled: dict[int, dict[tuple[str, str, str], tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        # reference time -> (setup, DERD-Net method, filter) -> paired with that filter's argmax
        self._paired: dict[int, dict[tuple[str, str, str], PairedError]] = {}
        self.timings_s = {"dsi": 0.0, "argmax": 0.0, "derdnet": 0.0}

    def ground_truth(self, t_ref_us: int) -> tuple[int, np.ndarray] | None:
        """(t_gt, (H, W) float32 GT depth [m]) of a window, None when no GT lies within ``max_dt_us``."""
        found = self.sequence.depth_gt.nearest(int(t_ref_us), self.max_dt_us)
        return None if found is None else (int(found[0]), np.asarray(found[1], np.float32))

    def evaluated(self, t_ref_us: int) -> bool:
        return int(t_ref_us) in self._pooled

    @property
    def windows_us(self) -> tuple[int, ...]:
        """Reference times of every window evaluated so far, in time order."""
        return tuple(sorted(self._pooled))

    def evaluate(self, window: WindowDsi, gt: tuple[int, np.ndarray]) -> WindowMaps:
        """Every method on one window (pooled under its reference time) and the window's maps.

        Raises:
            InputError: DSIs on other planes than the evaluator's, GT of another size.
        """
        a, b = window.grid.planes, self.planes
        if (a.zmin_m, a.zmax_m, a.num_planes, a.spacing) != (b.zmin_m, b.zmax_m, b.num_planes, b.spacing):
            raise InputError(
                f"{self.sequence.name}: the window at {window.t_ref_us / 1e6:.6f} s has "
                f"{window.grid.planes}, the comparison {self.planes}"
            )
        t_gt, gt_m = gt
        if gt_m.shape != window.grid.camera.shape_hw:
            raise InputError(
                f"{self.sequence.name}: ground truth at {t_gt / 1e6:.6f} s is {gt_m.shape}, the DSI images "
                f"are (H, W) = {window.grid.camera.shape_hw}"
            )
        config = self.config
        dsis = {"stereo": window.fused, "monocular": window.per_camera["left"]}
        depth_range = (self.planes.zmin_m, self.planes.zmax_m)
        gt_class = gt_pixel_classes(gt_m, depth_range)
        grid = window.grid
        maps = WindowMaps(
            int(window.t_ref_us), grid.T_world_rv, grid.camera, gt_m, gt_class, depth_range, {}, {}, {}
        )
        pooled = self._pooled.setdefault(int(window.t_ref_us), {})
        paired = self._paired.setdefault(int(window.t_ref_us), {})
        for cameras in self.setups:
            dsi = dsis[cameras]
            groups = {k: self.weights.members(cameras, k) for k in ("single", "multi")}
            t0 = time.perf_counter()
            by_filter, masks = {}, {}
            confidence, index = confidence_and_argmax(dsi.votes)  # the one pass over the DSI's planes
            maps.confidence[cameras] = confidence
            for f in FILTERS:
                argmax = argmax_depth(dsi, self._argmax_configs[f], confidence_and_index=(confidence, index))
                by_filter[f] = {"argmax": argmax.depth_m, "argmax_mf": morphological_filter(argmax).depth_m}
                masks[f] = selection_mask(
                    dsi.votes,
                    self._argmax_configs[f].pixel_filter,
                    max_confidence=config.max_confidence,
                    confidence=confidence,
                )
                maps.selection[(cameras, f)] = masks[f]
            t1 = time.perf_counter()
            derdnet = _derdnet_maps(dsi, confidence, masks, groups, config, self._device_nets)
            for f, derd in derdnet.items():
                by_filter[f].update(derd)
            self.timings_s["argmax"] += t1 - t0
            self.timings_s["derdnet"] += time.perf_counter() - t1
            for f in FILTERS:
                for method in METHODS:
                    if method in by_filter[f]:
                        depth = by_filter[f][method]
                        has = np.isfinite(depth)
                        pooled[(cameras, method, f)] = (depth[has], gt_m[has], gt_class[has])
                        maps.depth_m[(cameras, method, f)] = depth
                        if method in _DERD_METHODS:
                            paired[(cameras, method, f)] = paired_error(depth, by_filter[f]["argmax"], gt_m)
        return maps

    def result(
        self, windows_us: SequenceOf[int], skipped_us: SequenceOf[int] = (), maps: SequenceOf[WindowMaps] = ()
    ) -> DepthComparison:
        """The metrics pooled over ``windows_us`` (each evaluated before), in that order.

        Raises:
            InputError: no window; ConfigError: a window that was never evaluated.
        """
        missing = [t for t in windows_us if int(t) not in self._pooled]
        if missing:
            raise ConfigError(f"windows at {[t / 1e6 for t in missing]} s were never evaluated")
        if not windows_us:
            raise InputError(f"{self.sequence.name}: no window with ground truth to evaluate")
        order = [(c, m, f) for c in self.setups for m in METHODS for f in FILTERS]
        metrics, by_class, paired = {}, {}, {}
        depth_range = (self.planes.zmin_m, self.planes.zmax_m)
        for key in order:
            pairs = [self._paired[int(t)][key] for t in windows_us if key in self._paired[int(t)]]
            if pairs:
                paired[key] = pool_paired_errors(pairs)
            parts = [self._pooled[int(t)][key] for t in windows_us if key in self._pooled[int(t)]]
            if parts:
                estimates, truths, classes = (np.concatenate([p[i] for p in parts]) for i in range(3))
                metrics[key] = compute_depth_metrics(estimates, truths, self.constants, int(estimates.size))
                with_gt = classes != NO_GT
                by_class[key] = class_errors(
                    estimates[with_gt], truths[with_gt], classes[with_gt], depth_range
                )
        return DepthComparison(
            sequence=self.sequence.name,
            dataset=self.sequence.dataset,
            planes=self.planes,
            config=self.config,
            bad_pix=self.constants,
            windows_us=tuple(int(t) for t in windows_us),
            skipped_us=tuple(int(t) for t in skipped_us),
            metrics=metrics,
            weights=self.weights.sources(),
            by_gt_class=by_class,
            paired=paired,
            maps=tuple(maps),
            timings_s=dict(self.timings_s),
        )


def comparison_dsi_config(config: ComparisonConfig, setups: SequenceOf[str]) -> DsiConfig:
    """The window DSIs the comparison evaluates (fused stereo when ``"stereo"`` is among the setups)."""
    return DsiConfig(
        num_planes=config.num_planes,
        voting=config.voting,
        fusion=config.fusion,
        cameras="stereo" if "stereo" in setups else "left",
    )


def comparison_setups(sequence: Sequence, camera_setups: SequenceOf[str] | None) -> tuple[str, ...]:
    """The requested camera setups the rig supports (all by default)."""
    setups = tuple(camera_setups) if camera_setups is not None else CAMERA_SETUPS
    if not sequence.rig.is_stereo:
        setups = tuple(s for s in setups if s != "stereo")
    unknown = sorted(set(setups) - set(CAMERA_SETUPS))
    if unknown or not setups:
        raise ConfigError(f"camera setups must be a non-empty subset of {CAMERA_SETUPS}, got {setups!r}")
    return setups


def run_depth_comparison(
    sequence: Sequence,
    weights: ComparisonWeights,
    *,
    config: ComparisonConfig | None = None,
    time_range_us: tuple[int, int] | None = None,
    max_windows: int | None = None,
    camera_setups: SequenceOf[str] | None = None,
    keep_maps: int = 0,
    bad_pix: StereoConstants | None = None,
    progress: bool = False,
    on_window: Callable[[WindowMaps], None] | None = None,
    evaluator: WindowEvaluator | None = None,
) -> DepthComparison:
    """Evaluate the paper's methods on the protocol windows of a sequence.

    Args:
        sequence: a sequence with ground-truth depth.
        weights: the DERD-Net ensembles (groups left empty give no rows; argmax rows always appear).
        config: DSI, selection and inference settings.
        time_range_us: only windows inside [T0, T1] [µs, sequence clock]; None = all.
        max_windows: at most this many windows (the first ones).
        camera_setups: subset of ``("stereo", "monocular")``; None = all the rig supports.
        keep_maps: number of windows, evenly spread over the selected ones, whose maps are kept (for
            figures; a chosen window without GT keeps nothing).
        bad_pix: override of :func:`bad_pix_constants`.
        progress: show a progress bar over windows.
        on_window: called with every evaluated window's maps as soon as they are made (e.g. to write
            them to disk), whether or not they are kept.
        evaluator: one made for this sequence, weights, config and setups that has evaluated some
            windows already (their DSIs built with the sequence's poses); those windows are pooled as
            they are, not built again, and neither kept nor passed to ``on_window``.

    Returns:
        the pooled metrics of every (setup, method, filter) and the kept maps.

    Raises:
        InputError: no ground truth, no window, checkpoints trained for other DSIs, GT of another size.
        ConfigError: invalid settings or weights.
    """
    config = config or ComparisonConfig()
    setups = comparison_setups(sequence, camera_setups)
    resolve_device(config.device)
    builder = WindowDsiBuilder(sequence, comparison_dsi_config(config, setups))
    if evaluator is None:
        evaluator = WindowEvaluator(sequence, weights, builder.planes, config, setups, bad_pix)
    times = _window_times(builder, time_range_us, max_windows)
    if not isinstance(keep_maps, int) or keep_maps < 0:
        raise ConfigError(f"keep_maps must be a non-negative integer, got {keep_maps!r}")
    keep = {int(i) for i in np.linspace(0, len(times) - 1, min(keep_maps, len(times))).round()}
    evaluated, skipped, kept = [], [], []
    volumes = DsiVolumes()  # a window's DSIs are done with once its maps are made
    with thread_limit(config.num_threads):
        bar = tqdm(times, desc=f"depth comparison {sequence.name}", unit="window", disable=not progress)
        for index, t_ref in enumerate(bar):
            t_ref = int(t_ref)
            gt = evaluator.ground_truth(t_ref)
            if gt is None:
                skipped.append(t_ref)
                continue
            evaluated.append(t_ref)
            if evaluator.evaluated(t_ref):
                continue
            t0 = time.perf_counter()
            window = builder.build(t_ref, volumes=volumes)
            evaluator.timings_s["dsi"] += time.perf_counter() - t0
            maps = evaluator.evaluate(window, gt)
            if on_window is not None:
                on_window(maps)
            if index in keep:
                kept.append(maps)
    if not evaluated:
        raise InputError(
            f"{sequence.name}: none of the {len(times)} window(s) has ground truth within "
            f"{evaluator.max_dt_us / 1e6:g} s of its reference time"
        )
    return evaluator.result(evaluated, skipped, kept)


# The paper's column headers (Tables 2, 8, 9), in evaluation.metric_cells' order.
_HEADERS = (
    "Mean Err [{unit}]",
    "Median Err [{unit}]",
    "bad-pix [%]",
    "SILog Err [×100]",
    "AErrR [%]",
    "log RMSE [×100]",
    "δ < 1.25 [%]",
    "δ < 1.25² [%]",
    "δ < 1.25³ [%]",
    "#Points [million]",
)


def comparison_table(result: DepthComparison, cameras: str) -> str:
    """One setup's table in the paper's layout: Algorithm | Modality | ten metrics, paper units.

    Mean / median error in cm (MVSEC-like) or m (DSEC-like), bad-pix, AErrR and deltas in %, SILog
    and log RMSE x100, #Points in million; "–" where a metric is undefined (no pixel with GT).
    """
    unit = result.length_unit
    headers = ["Algorithm", "Modality", *(h.format(unit=unit) for h in _HEADERS)]
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join([":---", ":---", *["---:"] * 10]) + "|"]
    for method, f, m in result.rows(cameras):
        cells = [method_label(method, cameras), modality_label(cameras, f), *metric_cells(m, unit)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def gt_class_table(result: DepthComparison, cameras: str) -> str:
    """One setup's rows split by GT pixel class (:data:`evaluation.gt_classes.CLASS_COLUMNS`), lengths
    in the paper's unit of the dataset; empty when the result has no split."""
    split = result.by_gt_class
    rows = [
        ([method_label(m, cameras), modality_label(cameras, f)], split[(cameras, m, f)])
        for m, f, _ in result.rows(cameras)
        if (cameras, m, f) in split
    ]
    if not rows:
        return ""
    unit = result.length_unit
    lines = class_table(["Algorithm", "Modality"], rows, unit, 100.0 if unit == "cm" else 1.0)
    return "\n".join(lines) + "\n"


def paired_table(result: DepthComparison, cameras: str) -> str:
    """One setup's DERD-Net rows against the argmax of their filter on the pixels both estimated
    (lengths in the dataset's paper unit); empty when the result has no DERD-Net rows."""
    rows = [
        (m, f, result.paired[(cameras, m, f)])
        for m, f, _ in result.rows(cameras)
        if (cameras, m, f) in result.paired and result.paired[(cameras, m, f)].n_points
    ]
    if not rows:
        return ""
    unit = result.length_unit
    scale = 100.0 if unit == "cm" else 1.0
    argmax = method_label("argmax", cameras)
    lines = [
        f"| Algorithm | Modality | #Points | Mean Err [{unit}] | {argmax} Mean Err [{unit}] | Ratio |",
        "|:---|:---|---:|---:|---:|---:|",
    ]
    for method, f, p in rows:
        lines.append(
            f"| {method_label(method, cameras)} | {modality_label(cameras, f)} | {p.n_points} | "
            f"{p.mae_m * scale:.3f} | {p.reference_mae_m * scale:.3f} | "
            + ("–" if math.isnan(p.ratio) else f"{p.ratio:.3f}")
            + " |"
        )
    return "\n".join(lines) + "\n"
