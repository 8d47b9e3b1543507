"""DERD-Net training samples from sequences: window DSIs, pixel selection, Sub-DSIs, ground-truth depth.

Per standard DSI window of a sequence (its index among the sequence's reference times is kept, so
the even/odd ensemble split and the DSEC half split work on it):

1. the fused DSI (stereo, harmonic mean) or the left DSI (monocular), built with the ground-truth poses;
2. DERD-Net's pixel selection: adaptive Gaussian threshold (``F_orig`` or ``F_denser`` of the
   sequence's protocol) of the 8-bit confidence pinned by ``max_confidence``, minus a 3-px border;
3. only pixels WITH ground truth at the centre are kept (the reference ANDs the selection with the
   centre's target mask, for single- and multi-pixel training alike);
4. Sub-DSIs via :func:`~mapping.derdnet.subdsi.extract_sub_dsis` (near -> far, each divided by its max);
5. targets: the ground-truth depth [m] at the pixel, or at its 3x3 neighbourhood in
   ``NEIGHBOUR_OFFSETS`` order (row-major; NaN where a neighbour has no ground truth).

The ground-truth map is the one nearest the reference time within half a window step; windows
without one are skipped. Samples can be cached per sequence as ``.npz`` files, keyed by everything
that determines them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from core.atomic import atomic_output
from core.errors import ConfigError, InputError
from mapping.derdnet.inference import NEIGHBOUR_OFFSETS
from mapping.derdnet.subdsi import extract_sub_dsis, selected_pixels, selection_mask
from mapping.derdnet.training import TrainingSamples
from mapping.pixel_selection import FilterName, pixel_filter
from sequences.registry import open_sequence
from sequences.sequence import Sequence
from slam.window_dsi import DsiConfig, WindowDsi, WindowDsiBuilder

log = logging.getLogger(__name__)

CACHE_VERSION = 1


@dataclass(frozen=True)
class TrainingDataConfig:
    """How training samples are made (defaults: the reference's stereo single-pixel setting).

    Attributes:
        monocular: left-camera DSIs instead of the fused stereo DSI.
        multipixel: 3x3-neighbourhood targets (9 outputs) instead of the centre pixel.
        filter: pixel selection preset, ``"orig"`` (the training notebook's default) or ``"denser"``.
        max_confidence: 8-bit confidence scale pin (0 = each DSI's own maximum); a sequence
            selection can override it (MVSEC 57.7 / 78 / 78.8, DSEC 468).
        num_planes: D.
        radius: Sub-DSI half size r (S = 2r + 1).
        depth_range_m: (zmin, zmax) [m] of the DSIs and the output; None = the sequence protocol's.
        voting: DSI vote splatting.
        max_samples_per_dsi: keep at most this many pixels per DSI (a seeded random subset, in
            row-major order); None keeps all. Bounds memory: a D = 100, 7x7 Sub-DSI is 19.6 kB.
        sample_seed: seed of that subset.
    """

    monocular: bool = False
    multipixel: bool = False
    filter: FilterName = "orig"
    max_confidence: float = 0.0
    num_planes: int = 100
    radius: int = 3
    depth_range_m: tuple[float, float] | None = None
    voting: str = "bilinear"
    max_samples_per_dsi: int | None = None
    sample_seed: int = 0

    def __post_init__(self) -> None:
        if self.filter not in ("orig", "denser"):
            raise ConfigError(f"data filter must be 'orig' or 'denser', got {self.filter!r}")
        if not isinstance(self.max_confidence, int | float) or self.max_confidence < 0:
            raise ConfigError(f"data max_confidence must be a number >= 0, got {self.max_confidence!r}")
        if not isinstance(self.num_planes, int) or self.num_planes < 2:
            raise ConfigError(f"data num_planes must be an integer >= 2, got {self.num_planes!r}")
        if not isinstance(self.radius, int) or self.radius < 1:
            raise ConfigError(f"data radius must be an integer >= 1, got {self.radius!r}")
        if self.depth_range_m is not None:
            try:
                zmin, zmax = (float(z) for z in self.depth_range_m)
            except (TypeError, ValueError) as exc:
                raise ConfigError(
                    f"data depth_range_m must be [zmin, zmax] or null, got {self.depth_range_m!r}"
                ) from exc
            if not 0 < zmin < zmax:
                raise ConfigError(f"data depth_range_m needs 0 < zmin < zmax, got {self.depth_range_m}")
            object.__setattr__(self, "depth_range_m", (zmin, zmax))
        if self.voting not in ("bilinear", "nearest"):
            raise ConfigError(f"data voting must be 'bilinear' or 'nearest', got {self.voting!r}")
        m = self.max_samples_per_dsi
        if m is not None and (not isinstance(m, int) or isinstance(m, bool) or m < 1):
            raise ConfigError(f"data max_samples_per_dsi must be null or a positive integer, got {m!r}")
        if not isinstance(self.sample_seed, int) or self.sample_seed < 0:
            raise ConfigError(f"data sample_seed must be an integer >= 0, got {self.sample_seed!r}")

    @property
    def modality(self) -> str:
        """``"monocular"``, ``"stereo"`` or ``"multipixel"`` (the official file names' word)."""
        if self.multipixel:
            return "multipixel"
        return "monocular" if self.monocular else "stereo"

    def dsi_config(self) -> DsiConfig:
        cameras = "left" if self.monocular else "stereo"
        return DsiConfig(self.num_planes, self.depth_range_m, self.voting, cameras=cameras)  # type: ignore[arg-type]


@dataclass(frozen=True)
class SequenceSelection:
    """A sequence and the part of it used.

    Attributes:
        name: registered name or DSEC-layout folder.
        dsi_range: ``(start, stop)`` indices into the sequence's standard windows, ``stop`` exclusive,
            None = to the end (the DSEC half split: ``(0, 174)`` and ``(174, None)``).
        max_confidence: overrides the data config's pin for this sequence.
    """

    name: str
    dsi_range: tuple[int, int | None] = (0, None)
    max_confidence: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"a sequence selection needs a name, got {self.name!r}")
        try:
            start, stop = self.dsi_range
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{self.name}: dsi_range must be [start, stop], got {self.dsi_range}") from exc
        if not isinstance(start, int) or start < 0 or (stop is not None and (not isinstance(stop, int))):
            raise ConfigError(f"{self.name}: dsi_range must be integers [start >= 0, stop or null]")
        if stop is not None and stop <= start:
            raise ConfigError(f"{self.name}: dsi_range stop {stop} must exceed start {start}")
        object.__setattr__(self, "dsi_range", (start, stop))
        if self.max_confidence is not None and (
            not isinstance(self.max_confidence, int | float) or self.max_confidence < 0
        ):
            raise ConfigError(f"{self.name}: max_confidence must be >= 0, got {self.max_confidence!r}")


def window_samples(
    window: WindowDsi,
    gt_depth_m: np.ndarray,
    dataset: str,
    config: TrainingDataConfig,
    *,
    dsi_index: int = 0,
    max_confidence: float | None = None,
    name: str = "",
) -> TrainingSamples:
    """The training samples of one window.

    Args:
        window: the window's DSIs (its ``fused`` DSI is used: fused stereo or the left DSI).
        gt_depth_m: (H, W) ground-truth depth [m] in the DSI frame, NaN = none.
        dataset: ``"dsec"`` or ``"mvsec"``, for the pixel filter preset.
        dsi_index: the window's index in its sequence (stored with every sample).
        max_confidence: confidence pin (None: the config's).
        name: the sequence name stored with the samples.
    """
    dsi = window.fused
    votes = dsi.votes
    if gt_depth_m.shape != votes.shape[1:]:
        raise InputError(
            f"{name}: ground-truth depth {gt_depth_m.shape} does not match the DSI images {votes.shape[1:]}"
        )
    pin = config.max_confidence if max_confidence is None else max_confidence
    mask = selection_mask(votes, pixel_filter(config.filter, dataset), max_confidence=pin)  # type: ignore[arg-type]
    rows, cols = selected_pixels(mask, config.radius)
    keep = np.isfinite(gt_depth_m[rows, cols])
    rows, cols = rows[keep], cols[keep]
    m = config.max_samples_per_dsi
    if m is not None and rows.size > m:
        # a stable per-(sequence, DSI) stream: the subset does not depend on the other sequences
        rng = np.random.default_rng([config.sample_seed, zlib.crc32(name.encode()), dsi_index])
        pick = np.sort(rng.choice(rows.size, m, replace=False))
        rows, cols = rows[pick], cols[pick]
    sub = extract_sub_dsis(votes, rows, cols, config.radius)
    if config.multipixel:
        targets = gt_depth_m[rows[:, None] + NEIGHBOUR_OFFSETS[:, 0], cols[:, None] + NEIGHBOUR_OFFSETS[:, 1]]
    else:
        targets = gt_depth_m[rows, cols][:, None]
    planes = dsi.grid.planes
    n = rows.size
    return TrainingSamples(
        sub,
        targets.astype(np.float32),
        np.full(n, dsi_index),
        np.zeros(n, np.int64),
        rows,
        cols,
        (name,),
        planes.zmin_m,
        planes.zmax_m,
        planes.spacing,
    )


def sequence_samples(
    seq: Sequence,
    config: TrainingDataConfig,
    selection: SequenceSelection | None = None,
    *,
    progress: bool = True,
) -> tuple[TrainingSamples, dict[str, Any]]:
    """All training samples of a sequence (its selected DSI range).

    Returns:
        the samples and a report ``{windows, windows_used, windows_without_gt, samples, dsi_range}``.

    Raises:
        InputError: the sequence has no ground-truth depth, or the DSI range lies outside its windows.
    """
    selection = selection or SequenceSelection(seq.name)
    if seq.depth_gt is None or len(seq.depth_gt) == 0:
        raise InputError(f"{seq.name} has no ground-truth depth; DERD-Net training needs it")
    builder = WindowDsiBuilder(seq, config.dsi_config())
    times = builder.reference_times()
    start, stop = selection.dsi_range
    stop = len(times) if stop is None else stop
    if start >= len(times) or stop > len(times):
        raise InputError(
            f"{seq.name}: dsi_range [{start}, {stop}) asks for DSIs past its {len(times)} standard windows"
        )
    max_dt = seq.dsi_windows.step_us // 2
    parts, without_gt = [], []
    bar = tqdm(range(start, stop), desc=f"samples of {seq.name}", unit="DSI", disable=not progress)
    total = 0
    for index in bar:
        found = seq.depth_gt.nearest(int(times[index]), max_dt)
        if found is None:
            without_gt.append(index)
            continue
        window = builder.build(int(times[index]))
        part = window_samples(
            window,
            found[1],
            seq.dataset,
            config,
            dsi_index=index,
            max_confidence=selection.max_confidence,
            name=seq.name,
        )
        parts.append(part)
        total += len(part)
        bar.set_postfix(samples=total)
    bar.close()
    if not parts:
        raise InputError(f"{seq.name}: none of the DSIs {start}..{stop - 1} has a ground-truth depth map")
    del part  # the list alone holds the parts, so concatenating frees each one once copied
    samples = TrainingSamples.concatenate(parts, release=True)
    # concatenate lists the name once per part: one sequence, one index
    samples = TrainingSamples(
        samples.sub_dsis,
        samples.targets_m,
        samples.dsi_index,
        np.zeros(len(samples), np.int64),
        samples.rows,
        samples.cols,
        (seq.name,),
        samples.zmin_m,
        samples.zmax_m,
        samples.spacing,
    )
    report = {
        "windows": stop - start,
        "windows_used": len(parts),
        "windows_without_gt": without_gt,
        "samples": len(samples),
        "dsi_range": [start, stop],
    }
    return samples, report


def cache_key(seq: Sequence, config: TrainingDataConfig, selection: SequenceSelection) -> str:
    """A short hash of everything that determines a sequence's samples."""
    blob = json.dumps(
        {
            "version": CACHE_VERSION,
            "sequence": seq.name,
            "time_range_us": list(seq.time_range_us),
            "pose_source": seq.pose_source,
            "config": asdict(config),
            "selection": asdict(selection),
        },
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def save_samples_npz(path: Path, samples: TrainingSamples, report: dict[str, Any]) -> None:
    """Write a sequence's samples (and its report) to ``path`` (``.npz``, written atomically)."""
    meta = {
        "sequences": list(samples.sequences),
        "zmin_m": samples.zmin_m,
        "zmax_m": samples.zmax_m,
        "spacing": samples.spacing,
        "report": report,
    }
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(
                f,
                sub_dsis=samples.sub_dsis,
                targets_m=samples.targets_m,
                dsi_index=samples.dsi_index,
                sequence_index=samples.sequence_index,
                rows=samples.rows,
                cols=samples.cols,
                meta=np.array(json.dumps(meta)),
            )


def load_samples_npz(path: Path) -> tuple[TrainingSamples, dict[str, Any]]:
    """Read what :func:`save_samples_npz` wrote."""
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            samples = TrainingSamples(
                f["sub_dsis"],
                f["targets_m"],
                f["dsi_index"],
                f["sequence_index"],
                f["rows"],
                f["cols"],
                tuple(meta["sequences"]),
                meta["zmin_m"],
                meta["zmax_m"],
                meta["spacing"],
            )
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(f"{path} is not a training-sample cache: {exc}") from exc
    return samples, meta["report"]


def build_training_samples(
    selections: list[SequenceSelection],
    config: TrainingDataConfig,
    *,
    open_fn: Callable[..., Sequence] = open_sequence,
    data_root: str | Path | None = None,
    poses: str | Path | None = None,
    cache_dir: Path | None = None,
    progress: bool = True,
) -> tuple[TrainingSamples, dict[str, Any]]:
    """The samples of several sequences, concatenated (each keeps its own sequence index).

    Args:
        selections: the sequences and their DSI ranges.
        config: how samples are made.
        open_fn: opens a sequence by name (``open_sequence``; injectable for tests).
        data_root: folder with the real datasets.
        poses: TUM file or LiDAR-IMU odometry bag with the poses (DSEC; overrides ground truth).
        cache_dir: read ``<name>-<key>.npz`` from here when present, else write it.
        progress: tqdm bars.

    Returns:
        the samples and ``{sequence name: report}`` (with ``cache`` = the file, when cached).
    """
    if not selections:
        raise ConfigError("no training sequences given")
    parts, reports = [], {}
    for selection in selections:
        seq = open_fn(selection.name, data_root=data_root, poses=poses, progress=progress)
        with seq:
            path = None
            if cache_dir is not None:
                path = Path(cache_dir) / f"{Path(seq.name).name}-{cache_key(seq, config, selection)}.npz"
            if path is not None and path.is_file():
                samples, report = load_samples_npz(path)
                log.info("%s: %d samples from the cache %s", seq.name, len(samples), path)
            else:
                samples, report = sequence_samples(seq, config, selection, progress=progress)
                if path is not None:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    save_samples_npz(path, samples, report)
            if path is not None:
                report = {**report, "cache": str(path)}
        parts.append(samples)
        reports[seq.name] = report
    del samples  # the list alone holds the parts, so concatenating frees each one once copied
    return TrainingSamples.concatenate(parts, release=True), reports
