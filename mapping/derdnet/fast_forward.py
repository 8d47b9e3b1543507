"""Fast inference forward of DERD-Net (one network or an ensemble), :class:`DerdNet` to float32 round-off.

:class:`DerdNet` stays the training / checkpoint model; :class:`FastDerdNet` packs the weights of one
or more of them once and evaluates the same function with a few large GEMMs and in-place ops:

- **time-major tiles.** A tile of ``tile`` Sub-DSIs is copied once to (T, b, 2 S^2) plane pairs
  (2t, 2t+1), so every GRU step works on contiguous (b, .) row blocks.
- **conv as banded GEMMs.** The Conv3d (1 -> C, kernel 3, depth stride 2, depth padding 1) is
  linear before its ReLU: GRU step t reads planes 2t-1, 2t, 2t+1, so the pre-activation of step t is
  ``pair_t @ W_pair + odd_{t-1} @ W_prev + b`` with dense matrices built from the 27 kernel taps (the
  conv's response to unit impulses). Two GEMMs replace Conv3d with its 1-channel, 4-output-channel
  shape that vectorises badly; the feature order is already the model's flatten order c (S-2)^2 + h
  (S-2) + w.
- **GRU input projections in one GEMM per ``CHUNK_STEPS`` steps** (8 b, F) x (F, 3H) -- large
  enough for GEMM speed, small enough to be read back from cache -- with b_hr and b_hz folded into
  its bias (only b_hn sits inside ``r * (.)``).
- **the recurrence** is two GEMMs per step written in place into that projection buffer, then
  sigmoid, addcmul, tanh and ``lerp`` (h' = n + z (h - n)) -- six ops a step, no allocation.
- **tiles** keep one step's working set (h, the step's projections, W_hh) in the L2 cache; the
  members of an ensemble run on the same tile while it is cached.
- **threads over tiles, not inside ops.** On the CPU with n > 1 torch threads the tiles run on n
  worker threads while torch's intra-op threads are set to 1 (restored afterwards). The ops are
  small (a 128 x 100 x 300 GEMM, 13k-element gates), so intra-op threading would add a barrier to
  each of ~300 ops per tile, and on shared cores a descheduled team thread stalls every barrier
  (measured on 2 cores shared with other jobs: 4-30x slower than one thread).

Shapes: Sub-DSIs (B, D, S, S) float32 on the pack's device, any D >= 1 (odd D gets a zero plane at
the far end, exactly the conv's padding). Output: (B, outputs) mean of the members' RAW outputs.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from core.errors import ConfigError, InputError
from mapping.derdnet.model import DerdNet

DEFAULT_TILE = 128  # Sub-DSIs per tile: the fastest on a 2 MB-L2 AVX-512 core (64..256 within ~10 %)
DEFAULT_TILE_GPU = 16384  # a GPU wants wide GEMMs; its caches do not set the size (untested: no GPU here)
CHUNK_STEPS = 8  # GRU steps whose input projections are computed together: 128 x 8 x 300 floats = 1.2 MB

_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()
_INTRA_OP_LOCK = threading.Lock()  # one tiled call at a time changes torch's (process-wide) thread count


def _pool(workers: int) -> ThreadPoolExecutor:
    with _POOLS_LOCK:
        if workers not in _POOLS:
            _POOLS[workers] = ThreadPoolExecutor(
                workers, thread_name_prefix="derdnet", initializer=torch.set_num_threads, initargs=(1,)
            )
        return _POOLS[workers]


@dataclass(frozen=True)
class _Member:
    """One network's weights, laid out for ``x @ W`` (all float32, contiguous, on one device)."""

    w_pair: torch.Tensor  # (2 S^2, F): conv taps kd = 1 (plane 2t) stacked over kd = 2 (plane 2t + 1)
    w_prev: torch.Tensor  # (S^2, F): conv tap kd = 0 (plane 2t - 1, the previous pair's odd plane)
    b_conv: torch.Tensor  # (F,)
    w_ih: torch.Tensor  # (F, 3H), gate order r, z, n as nn.GRU
    b_i: torch.Tensor  # (3H,): b_ih + (b_hr, b_hz, 0)
    w_hh_rz: torch.Tensor  # (H, 2H)
    w_hh_n: torch.Tensor  # (H, H)
    b_hn: torch.Tensor  # (H,)
    w1: torch.Tensor  # (H, H)
    b1: torch.Tensor  # (H,)
    w2: torch.Tensor  # (H, outputs)
    b2: torch.Tensor  # (outputs,)


def conv_band_matrices(weight: torch.Tensor, side: int) -> torch.Tensor:
    """The Conv3d kernel as three dense per-plane linear maps.

    Args:
        weight: (C, 1, 3, 3, 3) Conv3d weight (out channel, in channel, kd, kh, kw).
        side: S, the Sub-DSI width.

    Returns:
        (3, S^2, C (S-2)^2): entry [kd, i S + j, c (S-2)^2 + h (S-2) + w] is the weight of input pixel
        (i, j) of the plane at depth offset kd - 1 in output feature (c, h, w); built as the 2-D
        conv's response to unit impulses, so every entry is exactly a kernel tap or zero.
    """
    pixels = side * side
    impulses = torch.eye(pixels, dtype=weight.dtype, device=weight.device).view(pixels, 1, side, side)
    maps = [F.conv2d(impulses, weight[:, :, kd]).reshape(pixels, -1) for kd in range(3)]
    return torch.stack(maps)


_PACKED: weakref.WeakKeyDictionary[DerdNet, tuple[tuple, _Member]] = weakref.WeakKeyDictionary()


def _fingerprint(net: DerdNet, device: torch.device) -> tuple:
    """Changes whenever a weight is replaced or updated in place (storage or version counter)."""
    return (device, *((p.data_ptr(), p._version) for p in net.parameters()))


def _pack_cached(net: DerdNet, device: torch.device) -> _Member:
    """:func:`_pack`, reused while the net's weights are unchanged (packing costs ~0.4 ms a net)."""
    key = _fingerprint(net, device)
    hit = _PACKED.get(net)
    if hit is not None and hit[0] == key:
        return hit[1]
    member = _pack(net, device)
    _PACKED[net] = (key, member)
    return member


def _pack(net: DerdNet, device: torch.device) -> _Member:
    sd = {k: v.detach().to(device=device, dtype=torch.float32) for k, v in net.state_dict().items()}
    hidden, inner = net.hidden, net.side - 2
    band = conv_band_matrices(sd["conv3d.0.weight"], net.side)
    b_ih, b_hh = sd["gru.bias_ih_l0"], sd["gru.bias_hh_l0"]
    b_i = b_ih.clone()
    b_i[: 2 * hidden] += b_hh[: 2 * hidden]
    w_hh = sd["gru.weight_hh_l0"].t()
    c = lambda t: t.contiguous()  # noqa: E731
    return _Member(
        w_pair=c(torch.cat([band[1], band[2]])),
        w_prev=c(band[0]),
        b_conv=c(sd["conv3d.0.bias"].repeat_interleave(inner * inner)),
        w_ih=c(sd["gru.weight_ih_l0"].t()),
        b_i=b_i,
        w_hh_rz=c(w_hh[:, : 2 * hidden]),
        w_hh_n=c(w_hh[:, 2 * hidden :]),
        b_hn=c(b_hh[2 * hidden :]),
        w1=c(sd["dense_output.0.weight"].t()),
        b1=sd["dense_output.0.bias"],
        w2=c(sd["dense_output.3.weight"].t()),
        b2=sd["dense_output.3.bias"],
    )


class FastDerdNet:
    """Inference-only packed copy of one DerdNet or an ensemble (raw outputs averaged, not clipped).

    The packed weights are a snapshot: this instance does not see later changes to the nets (a new
    instance re-packs a net whose weights changed). Dropout is ignored (eval-mode semantics),
    whatever mode the nets are in.

    Args:
        nets: one DerdNet or several with the same radius, outputs, channels and hidden size.
        device: where the packed weights live and the forward runs (default: the first net's).
        tile: Sub-DSIs per tile (see module docstring); None: ``DEFAULT_TILE`` on the CPU,
            ``DEFAULT_TILE_GPU`` elsewhere.
    """

    def __init__(
        self,
        nets: DerdNet | Sequence[DerdNet],
        *,
        device: str | torch.device | None = None,
        tile: int | None = None,
    ) -> None:
        nets = [nets] if isinstance(nets, DerdNet) else list(nets)
        if not nets or any(not isinstance(n, DerdNet) for n in nets):
            raise ConfigError("FastDerdNet needs one or more DerdNet instances")
        arch = {(n.radius, n.outputs, n.channels, n.hidden) for n in nets}
        if len(arch) != 1:
            raise ConfigError(f"members differ in (radius, outputs, channels, hidden): {sorted(arch)}")
        if tile is not None and (not isinstance(tile, int) or tile < 1):
            raise ConfigError(f"tile must be a positive integer or None, got {tile!r}")
        self.radius, self.outputs, self.channels, self.hidden = arch.pop()
        self.side = 2 * self.radius + 1
        self.device = torch.device(device) if device is not None else next(nets[0].parameters()).device
        if tile is None:
            tile = DEFAULT_TILE if self.device.type == "cpu" else DEFAULT_TILE_GPU
        self.tile = tile
        with torch.no_grad():
            self._members = [_pack_cached(n, self.device) for n in nets]

    def __len__(self) -> int:
        return len(self._members)

    def __call__(self, sub_dsis: torch.Tensor) -> torch.Tensor:
        """Mean raw output of the members.

        Args:
            sub_dsis: (B, D, S, S) float32 on ``self.device``, planes near -> far, each Sub-DSI
                divided by its maximum.

        Returns:
            (B, outputs) float32, unclipped normalised linear depth (the members' mean).
        """
        x = sub_dsis
        if x.ndim != 4 or x.shape[2:] != (self.side, self.side) or x.shape[1] < 1:
            raise InputError(
                f"DERD-Net (radius {self.radius}) takes Sub-DSIs (B, D, {self.side}, {self.side}), "
                f"got {tuple(x.shape)}"
            )
        if x.dtype != torch.float32:
            raise InputError(f"Sub-DSIs must be float32, got {x.dtype}")
        if x.device != self.device:
            raise InputError(f"Sub-DSIs are on {x.device}, the packed network on {self.device}")
        batch = x.shape[0]
        out = x.new_empty(batch, self.outputs)
        starts = range(0, batch, self.tile)

        def run_tile(start: int) -> None:
            with torch.inference_mode():  # thread-local: set in each worker
                tile = _time_major_pairs(x[start : start + self.tile])
                acc = out[start : start + tile.shape[1]]
                acc.copy_(_member_forward(self._members[0], tile))
                for m in self._members[1:]:
                    acc.add_(_member_forward(m, tile))
                if len(self._members) > 1:
                    acc.div_(len(self._members))

        workers = min(torch.get_num_threads(), len(starts)) if self.device.type == "cpu" else 1
        if workers <= 1:
            for start in starts:
                run_tile(start)
            return out
        with _INTRA_OP_LOCK:
            old = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                list(_pool(workers).map(run_tile, starts))
            finally:
                torch.set_num_threads(old)
        return out


def _time_major_pairs(x: torch.Tensor) -> torch.Tensor:
    """(b, D, S, S) -> (T, b, 2 S^2): entry [t, i, k S^2 + p] = plane 2t + k of Sub-DSI i, pixel p.

    T = ceil(D / 2); for odd D the missing far plane is zero, exactly the conv's depth padding. One
    copy, so that each GRU step's rows are contiguous (the step loop then works on (b, .) blocks).
    """
    b, d, s, _ = x.shape
    steps, pixels = (d + 1) // 2, s * s
    out = x.new_empty(steps, b, 2, pixels)
    if d % 2 == 0:
        out.copy_(x.reshape(b, steps, 2, pixels).transpose(0, 1))
    else:
        flat = x.reshape(b, d, pixels)
        out[:, :, 0].copy_(flat[:, 0::2].transpose(0, 1))
        out[:-1, :, 1].copy_(flat[:, 1::2].transpose(0, 1))
        out[-1, :, 1].zero_()
    return out.view(steps, b, 2 * pixels)


def _member_forward(m: _Member, pairs: torch.Tensor, chunk_steps: int = CHUNK_STEPS) -> torch.Tensor:
    """One network on one tile: (T, b, 2 S^2) time-major plane pairs -> (b, outputs) raw output."""
    steps, b, two_p = pairs.shape
    hidden = m.w_hh_n.shape[0]
    rows = pairs.view(steps * b, two_p)
    # conv pre-activation of step t: pair_t @ W_pair + odd plane of pair t-1 @ W_prev + b; step 0
    # has no previous plane (the conv's zero padding). Time-major rows make the shift b rows.
    conv = torch.addmm(m.b_conv, rows, m.w_pair)
    if steps > 1:
        conv[b:].addmm_(rows[:-b, two_p // 2 :], m.w_prev)
    conv.relu_()
    # input projections, chunk_steps steps at a time so that the chunk is still cached when read
    chunk = min(chunk_steps, steps)
    buffer = pairs.new_empty(chunk * b, 3 * hidden)
    h_n = pairs.new_empty(b, hidden)
    h = None
    for t0 in range(0, steps, chunk):
        t1 = min(t0 + chunk, steps)
        gates = torch.addmm(m.b_i, conv[t0 * b : t1 * b], m.w_ih, out=buffer[: (t1 - t0) * b])
        g = gates.view(t1 - t0, b, 3 * hidden)
        # per-step views made once per chunk (unbind): view ops cost as much dispatch as math ops
        rz_s, r_s = g[:, :, : 2 * hidden].unbind(0), g[:, :, :hidden].unbind(0)
        z_s, n_s = g[:, :, hidden : 2 * hidden].unbind(0), g[:, :, 2 * hidden :].unbind(0)
        for t in range(t1 - t0):
            if h is None:  # step 0 from h = 0: no hidden GEMM; n = tanh(i_n + r b_hn), h = n - z n
                n = n_s[t].addcmul_(rz_s[t].sigmoid_()[:, :hidden], m.b_hn).tanh_()
                h = n.addcmul_(n, z_s[t], value=-1.0)
            else:
                rz_s[t].addmm_(h, m.w_hh_rz).sigmoid_()
                torch.addmm(m.b_hn, h, m.w_hh_n, out=h_n)
                # n = tanh(i_n + r (W_hn h + b_hn)); h' = n + z (h - n), written over i_n
                h = n_s[t].addcmul_(r_s[t], h_n).tanh_().lerp_(h, z_s[t])
        if t1 < steps:
            h = h.clone()  # it lives in the buffer that the next chunk overwrites
    return torch.addmm(m.b2, torch.addmm(m.b1, h, m.w1).relu_(), m.w2)
