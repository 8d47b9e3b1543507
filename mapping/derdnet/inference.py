"""Semi-dense depth from a DSI with DERD-Net (single network or ensemble, single- or multi-pixel).

Per selected pixel: Sub-DSI (flipped near -> far, divided by its max; :mod:`mapping.derdnet.subdsi`)
-> every network -> mean of the RAW outputs (the reference's ``AveragedNetwork``) -> clip to [0, 1]
-> ``z = zmin + y (zmax - zmin)`` (normalised LINEAR depth, the checkpoint's range).

The networks run through :class:`~mapping.derdnet.fast_forward.FastDerdNet` (packed weights; on the
CPU one compiled, GIL-free call per tile of Sub-DSIs: ~3x the nn.Module forward on 2 cores, and it
keeps scaling with threads on shared cores where the module's intra-op threading collapses) unless
``fast=False`` asks for the nn.Module forward; both give the same numbers to float32 round-off.
``precision="bfloat16"`` (fast forward only) runs its conv and GRU input projections in bfloat16:
on this CPU 1.0-1.2x the float32 speed, depths within a few cm of float32 (figures in
:mod:`~mapping.derdnet.fast_forward`); float32 is the default.

:func:`predict_depth` reads the DSI once for the confidence map and the first batch of Sub-DSIs
(:func:`~mapping.derdnet.subdsi.confidence_and_sub_dsis`): the same values as the confidence pass
plus a Sub-DSI gather, without fetching every 7-float row of every block from memory on its own.

Multi-pixel networks predict the 3x3 neighbourhood of each selected pixel (outputs row-major: row
offset -1..+1 outer, column offset -1..+1 inner). Where neighbourhoods overlap we AVERAGE the
predictions; the reference code lets the last write win instead. The depth map then covers the 3x3
dilation of the selection.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numba
import numpy as np
import torch

from core.errors import ConfigError, InputError
from mapping.depth_map import SemiDenseDepth
from mapping.derdnet.checkpoints import DerdNetCheckpoint, load_checkpoint
from mapping.derdnet.fast_forward import FastDerdNet, check_precision
from mapping.derdnet.model import MULTIPIXEL_OUTPUTS, DerdNet
from mapping.derdnet.subdsi import confidence_and_sub_dsis, selected_pixels
from mapping.dsi import Dsi

DEFAULT_BATCH_SIZE = 2048  # 2048 Sub-DSIs of 100x7x7 float32 = 40 MB per chunk
CENTRE = MULTIPIXEL_OUTPUTS // 2  # index of the centre pixel among the 9 row-major outputs

# (row, col) offsets of the 9 multi-pixel outputs, row-major
NEIGHBOUR_OFFSETS = np.array([(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)], np.int64)


def resolve_device(device: str | torch.device) -> torch.device:
    """``"cpu"``, ``"cuda"`` / ``"cuda:N"`` (must be present) or ``"auto"`` (CUDA when present)."""
    if isinstance(device, str) and device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"unknown device {device!r}; use 'cpu', 'cuda', 'cuda:N' or 'auto'") from exc
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(
                f"device {device!r} was requested but CUDA is not available (torch {torch.__version__}); "
                "use device='cpu' or 'auto'"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"device {device!r}: only {torch.cuda.device_count()} CUDA device(s) present")
    elif dev.type != "cpu":
        raise ConfigError(f"unsupported device {device!r}; use 'cpu', 'cuda', 'cuda:N' or 'auto'")
    return dev


@contextmanager
def thread_limit(num_threads: int | None) -> Iterator[None]:
    """Run torch (intra-op) and numba with ``num_threads`` threads, restoring both afterwards."""
    if num_threads is None:
        yield
        return
    if not isinstance(num_threads, int) or num_threads < 1:
        raise ConfigError(f"num_threads must be a positive integer or None, got {num_threads!r}")
    old_torch, old_numba = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(num_threads)
    numba.set_num_threads(min(num_threads, numba.config.NUMBA_NUM_THREADS))
    try:
        yield
    finally:
        torch.set_num_threads(old_torch)
        numba.set_num_threads(old_numba)


def normalised_to_depth(y: np.ndarray, zmin_m: float, zmax_m: float) -> np.ndarray:
    """Clip normalised linear depth to [0, 1] and map it to metres: ``zmin + y (zmax - zmin)``."""
    return zmin_m + np.clip(y, 0.0, 1.0) * (zmax_m - zmin_m)


def depth_to_normalised(z_m: np.ndarray, zmin_m: float, zmax_m: float) -> np.ndarray:
    """The training target of depth ``z_m`` [m]: ``(z - zmin) / (zmax - zmin)`` (not clipped)."""
    return (np.asarray(z_m) - zmin_m) / (zmax_m - zmin_m)


def _as_checkpoints(models) -> list[DerdNetCheckpoint]:
    if isinstance(models, DerdNetCheckpoint | str | Path):
        models = [models]
    out = [m if isinstance(m, DerdNetCheckpoint) else load_checkpoint(m) for m in models]
    if not out:
        raise ConfigError("predict_depth needs at least one DERD-Net model")
    if any(not isinstance(m.net, DerdNet) for m in out):
        raise ConfigError("every model must hold a DerdNet")
    first = out[0].metadata
    for m in out[1:]:
        md = m.metadata
        same = (md.radius, md.outputs, md.num_planes, md.zmin_m, md.zmax_m, md.spacing) == (
            first.radius,
            first.outputs,
            first.num_planes,
            first.zmin_m,
            first.zmax_m,
            first.spacing,
        )
        if not same:
            raise ConfigError(
                f"ensemble members disagree: {out[0].source} (radius {first.radius}, {first.outputs} "
                f"outputs, D {first.num_planes}, {first.zmin_m}-{first.zmax_m} m, {first.spacing}) vs "
                f"{m.source} (radius {md.radius}, {md.outputs} outputs, D {md.num_planes}, "
                f"{md.zmin_m}-{md.zmax_m} m, {md.spacing})"
            )
    return out


def _on_device(net: DerdNet, device: torch.device) -> DerdNet:
    """The net in eval mode on ``device``; a copy when that needs changes (the caller's net is left alone)."""
    p = next(net.parameters())
    if p.device == device and not net.training:
        return net
    return copy.deepcopy(net).to(device).eval()


def ensemble_forward(nets: Sequence[DerdNet] | FastDerdNet, sub_dsis: torch.Tensor) -> torch.Tensor:
    """Mean of the raw outputs of ``nets`` (B, outputs), then clipped to [0, 1]; the reference's order.

    ``nets``: the nn.Modules (in eval mode), or a :class:`FastDerdNet` pack of them (same result).
    """
    if isinstance(nets, FastDerdNet):
        return nets(sub_dsis).clamp_(0.0, 1.0)
    total = nets[0](sub_dsis)
    for net in nets[1:]:
        total = total + net(sub_dsis)
    return (total / len(nets)).clamp_(0.0, 1.0)


def _check_batch_size(batch_size: int) -> None:
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ConfigError(f"batch_size must be a positive integer, got {batch_size!r}")


def _check_inference_settings(batch_size: int, fast: bool, precision: str) -> None:
    _check_batch_size(batch_size)
    check_precision(precision)
    if precision != "float32" and not fast:
        raise ConfigError(
            f"precision={precision!r} needs the fast forward (fast=True); the nn.Module forward "
            "(fast=False) runs in float32 only"
        )


def _networks(
    checkpoints: Sequence[DerdNetCheckpoint], device: torch.device, fast: bool, precision: str = "float32"
) -> list[DerdNet] | FastDerdNet:
    """What :func:`ensemble_forward` runs: a FastDerdNet pack (cached per net) or eval-mode nn.Modules."""
    if fast:
        return FastDerdNet([c.net for c in checkpoints], device=device, precision=precision)
    return [_on_device(c.net, device) for c in checkpoints]


def _forward_chunks(
    nets: Sequence[DerdNet] | FastDerdNet,
    sub_dsis: np.ndarray,
    out: np.ndarray,
    batch_size: int,
    device: torch.device,
) -> None:
    with torch.inference_mode():
        for start in range(0, len(sub_dsis), batch_size):
            x = torch.from_numpy(sub_dsis[start : start + batch_size]).to(device)
            out[start : start + len(x)] = ensemble_forward(nets, x).cpu().numpy()


def predict_normalised(
    sub_dsis: np.ndarray,
    models: DerdNetCheckpoint | Sequence[DerdNetCheckpoint],
    *,
    batch_size: int = DEFAULT_BATCH_SIZE,
    device: str | torch.device = "cpu",
    num_threads: int | None = None,
    fast: bool = True,
    precision: str = "float32",
) -> np.ndarray:
    """Clipped normalised depth of prepared Sub-DSIs.

    Args:
        sub_dsis: (N, D, S, S) float32 as :func:`extract_sub_dsis` makes them (near -> far, max 1).
        models: one checkpoint or an ensemble (outputs averaged raw, then clipped).
        fast: the packed fast forward (default) or, False, the nn.Module forward (same result).
        precision: ``"float32"`` (default) or ``"bfloat16"`` (fast forward only: bf16 conv and GRU
            input projections, float32 recurrence; see :mod:`~mapping.derdnet.fast_forward`).

    Returns:
        (N, outputs) float32 in [0, 1].
    """
    checkpoints = _as_checkpoints(models)
    _check_inference_settings(batch_size, fast, precision)
    dev = resolve_device(device)
    nets = _networks(checkpoints, dev, fast, precision)
    sub_dsis = np.ascontiguousarray(sub_dsis, np.float32)
    out = np.empty((len(sub_dsis), checkpoints[0].metadata.outputs), np.float32)
    with thread_limit(num_threads):
        _forward_chunks(nets, sub_dsis, out, batch_size, dev)
    return out


def merge_neighbourhoods(
    rows: np.ndarray, cols: np.ndarray, values: np.ndarray, shape_hw: tuple[int, int]
) -> np.ndarray:
    """Write multi-pixel predictions to an image, averaging where 3x3 neighbourhoods overlap.

    Args:
        rows, cols: (N,) centre pixels (at least 1 px inside the image).
        values: (N, 9) per-centre predictions, row-major over the 3x3 neighbourhood.
        shape_hw: (H, W) of the image.

    Returns:
        (H, W) float64: the mean of all predictions that cover a pixel, NaN where none does.
    """
    rr = (rows[:, None] + NEIGHBOUR_OFFSETS[:, 0]).ravel()
    cc = (cols[:, None] + NEIGHBOUR_OFFSETS[:, 1]).ravel()
    h, w = shape_hw
    flat = rr * w + cc
    total = np.bincount(flat, weights=np.asarray(values, np.float64).ravel(), minlength=h * w)
    count = np.bincount(flat, minlength=h * w)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan).reshape(h, w)


def predict_depth(
    dsi: Dsi,
    mask: np.ndarray,
    models: DerdNetCheckpoint | str | Path | Sequence[DerdNetCheckpoint | str | Path],
    *,
    multipixel: bool | None = None,
    confidence: np.ndarray | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    device: str | torch.device = "cpu",
    num_threads: int | None = None,
    fast: bool = True,
    precision: str = "float32",
) -> SemiDenseDepth:
    """DERD-Net depth at the selected pixels of a DSI.

    Args:
        dsi: the DSI (our layout: plane 0 = farthest); its planes must match the checkpoint metadata
            (D, depth range, spacing) where the metadata fixes them.
        mask: (H, W) bool selection (e.g. :func:`selection_mask`); pixels closer than the Sub-DSI
            radius to the border are dropped.
        models: one checkpoint (or path) or several: an ensemble, whose raw outputs are averaged.
        multipixel: None follows the models; True needs 9-output models (3x3 neighbourhoods,
            overlaps averaged); False with 9-output models keeps only the centre output.
        confidence: the DSI's (H, W) float32 confidence map (its max over depth) as the pixel
            selection computed it (``confidence_and_argmax(dsi.votes)[0]``); given, the DSI is read
            only at the selected Sub-DSIs instead of once more in full. It must be this DSI's: it
            scales the Sub-DSIs.
        batch_size: Sub-DSIs per forward pass (memory: batch_size * D * S^2 * 4 bytes).
        device: ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``"auto"``.
        num_threads: torch / numba threads during the call (None: leave as they are).
        fast: the packed fast forward (default) or, False, the nn.Module forward (same result).
        precision: ``"float32"`` (default) or ``"bfloat16"`` (fast forward only; depth within a
            few cm of float32, see :mod:`~mapping.derdnet.fast_forward`).

    Returns:
        SemiDenseDepth with float32 depth [m] at the predicted pixels, NaN elsewhere; its confidence
        is the per-pixel maximum of the DSI over depth.

    Raises:
        InputError: mask shape, or DSI planes that the checkpoint was not trained for.
        ConfigError: models that disagree or lack a depth range, bad device / batch / thread /
            precision settings.
    """
    checkpoints = _as_checkpoints(models)
    meta = checkpoints[0].metadata
    votes = dsi.votes
    planes = dsi.grid.planes
    meta.check_planes(planes)
    if meta.zmin_m is None:
        raise ConfigError(
            f"{checkpoints[0].source} has no depth range, so its output cannot be mapped to metres; write "
            "a sidecar .json with zmin_m / zmax_m or pass metadata= to load_checkpoint"
        )
    if multipixel is None:
        multipixel = meta.multipixel
    if multipixel and not meta.multipixel:
        raise ConfigError("multipixel=True needs multi-pixel (9-output) networks; these have 1 output")
    mask = np.asarray(mask)
    if mask.shape != votes.shape[1:]:
        raise InputError(f"the mask has shape {mask.shape}, the DSI's images are (H, W) = {votes.shape[1:]}")
    if mask.dtype != bool and not np.issubdtype(mask.dtype, np.integer):
        raise InputError(f"the mask must be bool (or integer 0/1), got {mask.dtype}")
    _check_inference_settings(batch_size, fast, precision)
    dev = resolve_device(device)
    nets = _networks(checkpoints, dev, fast, precision)

    with thread_limit(num_threads):
        rows, cols = selected_pixels(mask, meta.radius)
        y = np.empty((rows.size, meta.outputs), np.float32)
        # without a confidence map, the pass that computes it over the whole DSI also gathers the first
        # batch of Sub-DSIs; with one, only the Sub-DSIs are read
        confidence, sub = confidence_and_sub_dsis(
            votes, rows[:batch_size], cols[:batch_size], meta.radius, confidence=confidence
        )
        for start in range(0, rows.size, batch_size):
            stop = start + batch_size
            if start > 0:
                _, sub = confidence_and_sub_dsis(
                    votes, rows[start:stop], cols[start:stop], meta.radius, confidence=confidence
                )
            _forward_chunks(nets, sub, y[start:stop], batch_size, dev)
    z = normalised_to_depth(y, meta.zmin_m, meta.zmax_m)
    if multipixel:
        depth = merge_neighbourhoods(rows, cols, z, confidence.shape)
    else:
        depth = np.full(confidence.shape, np.nan, np.float32)
        depth[rows, cols] = z[:, CENTRE] if meta.multipixel else z[:, 0]
    return SemiDenseDepth(
        depth.astype(np.float32, copy=False), confidence, dsi.grid.camera, dsi.grid.T_world_rv
    )
