"""Fast inference forward of DERD-Net (one network or an ensemble), :class:`DerdNet` to float32 round-off.

:class:`DerdNet` stays the training / checkpoint model; :class:`FastDerdNet` packs the weights of one
or more of them once and evaluates the same function tile by tile (``tile`` Sub-DSIs), in one of
two ways:

**compiled, on the CPU (the default there).** Each float32 tile is one GIL-free numba call
(:mod:`~mapping.derdnet.cpu_forward`): a direct conv vectorised over the tile's Sub-DSIs (27
multiply-adds per output), the GRU input projections and hidden GEMMs through BLAS, the gates of a
step fused into one pass, every member of an ensemble and the dense head in the same call. With
bfloat16 the recurrence of each chunk of steps is one such call. Measured in
``benchmarks/bench_derd.py`` on 2 shared cores: 1.4-1.55x the torch-op path below, which on two
worker threads spent a third of its time queueing for the GIL (two workers gave 1.36x one worker,
two processes 2x).

**torch ops (a GPU, or** ``compiled=False`` **).** The same function as a few large GEMMs and
in-place ops:

- **time-major tiles.** A tile is copied once to (T, b, 2 S^2) plane pairs (2t, 2t+1), so every GRU
  step works on contiguous (b, .) row blocks.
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

Both ways run **threads over tiles, not inside ops**: on the CPU with n > 1 torch threads the tiles
run on n worker threads, with torch's intra-op threads and the BLAS libraries' threads set to 1
while they run (restored afterwards). The ops are small (a 128 x 100 x 300 GEMM, 13k-element gates),
so intra-op threading would add a barrier to each of ~300 ops per tile, and on shared cores a
descheduled team thread stalls every barrier (measured on 2 cores shared with other jobs: 4-30x
slower than one thread).

Shapes: Sub-DSIs (B, D, S, S) float32 on the pack's device, any D >= 1 (odd D gets a zero plane at
the far end, exactly the conv's padding), any strides (the plane-major arrays of
:func:`~mapping.derdnet.subdsi.confidence_and_sub_dsis` too). Output: (B, outputs) mean of the
members' RAW outputs.

Precision (``precision=``)
--------------------------
``"float32"`` (default) is the computation above. The compiled and the torch-op paths differ by
float32 round-off (another GEMM library, a rational tanh within 3e-7): on 3 windows of
``synthetic_street`` (the shipped weights, ``F_denser`` pixels, ~40k per ensemble) the depths of the
two differ by a median of 0, a p99 of 7.6 um and at most 61 um.

``"bfloat16"`` is opt-in. The conv and the GRU input projections (46 % of the torch-op float32 time, and
GEMMs large enough for bf16 to pay: 4x the float32 GEMM rate here, with AMX) take bfloat16 inputs
and weights, accumulate in float32 and round their outputs to bfloat16; everything that carries
state stays float32: the hidden state, the hidden GEMMs, the gate math and the dense head.

- one conv GEMM per tile, (T b, 3 S^2 + 2) x (3 S^2 + 2, F + 2): the rows hold planes 2t, 2t + 1,
  2t - 1 and two ones, written by a compiled pass that rounds to nearest even while it copies (in
  the source's order; torch's converting strided copy took twice as long); the biases ride in the
  GEMMs as bf16 high part + bf16 remainder rows read by those ones (exact to ~2^-16), so no
  separate bias op and no bias rounding;
- ReLU on the int16 bit patterns (a bf16 is negative exactly when its int16 view is; 5x torch's
  bf16 ``relu_``);
- input projections per chunk as one bf16 GEMM, widened into separate contiguous float32 r|z and
  n buffers, so the gate ops run on contiguous rows.

What was measured and left out: torch 2.13 has no float32-output bf16 GEMM on the CPU
(``torch.mm(..., out_dtype=torch.float32)`` has no CPU kernel); oneDNN's
``torch.backends.mkldnn.matmul.fp32_precision = "bf16"`` gives one, but it is a process-wide switch
and slower than explicit bf16 for these shapes. bf16 hidden GEMMs (h rounded at every step) were
10-15 % faster only with 512-Sub-DSI tiles, at 2.5x the median error. The tile stays 128 (64..1024
within noise for bf16); larger tiles would also idle a worker on small batches.

Accuracy (float32 vs bfloat16 on 3 windows of ``synthetic_street``, 640x480, D = 100, the
``F_denser`` pixels, the shipped weights, depth in metres after clipping to 4-50 m):

=================== ========= ======== ======== ========= =================================
ensemble            pixels    median   p99      max       max relative (|dz| / z)
=================== ========= ======== ======== ========= =================================
stereo              43 276    1.9 mm   12.8 cm  42 cm     3.0 %
multi-pixel         140 428   2.3 mm   15.7 cm  66 cm     4.1 %
monocular           49 337    2.9 mm   9.3 cm   259 cm    29.9 % (one pixel; the next 73 cm)
=================== ========= ======== ======== ========= =================================

(one member alone: 2.5-3.2 mm, 13-27 cm, 73-132 cm.) The rows are of earlier weights; on the windows at 2.2,
5.8 and 9.5 s (``benchmarks/bench_bf16_accuracy.py``) the shipped stereo ones (9x9, two restarts after
widening the 7x7 ones) give 1.1 mm, 10.8 cm, 91 cm and 3.3 % (30 723 pixels; the first 9x9 ones 1.1 mm,
8.4 cm, 53 cm and 2.9 % on the same pixels; the 7x7 ones before them, 24
epochs and a 6-epoch restart, 1.3 mm, 11.4 cm, 71 cm and 3.1 % on 30 898; the four stereo weights before
those: 1.2-1.4 mm, 9.7-12.2 cm, 43-70 cm, 2.0-4.3 %), the shipped multi-pixel ones (9x9, widened the same
way) 1.2 mm, 7.3 cm, 29 cm and 1.5 % (101 035 pixels; the 7x7 ones before them 1.5 mm, 13.6 cm, 61 cm and
4.6 % on 101 592), the shipped monocular ones 1.5 mm, 8.3 cm, 68 cm
and 2.8 % (42 976 pixels). The longer-trained shipped weights answer more
sharply than the 3-epoch ones (median 1.6-1.8 mm, p99 4.7-6.4 cm, max 18-35 cm), so rounding moves the
tail more; on the small 192x144 test street, off the weights' resolution, the medians are 5.5-15.5 mm.
The networks' own error against ground truth on those pixels is a median of 0.2-0.9 m.
Speed (``benchmarks/bench_derd.py``, Sapphire Rapids with AMX, 2 shared cores): on the torch-op
path bf16 is 1.4-1.7x float32; on the compiled CPU path 1.0-1.2x (23.5k against 20-24k Sub-DSIs/s),
because the float32 recurrence, the same in both, is most of the time; bf16 reaches ~10 % of the
bf16 matmul peak. On an AVX2-only EPYC (no AVX512-BF16, no AMX: oneDNN emulates bf16) bf16 is
0.14x float32 (391 against 2811 Sub-DSIs/s; a 512x512 bf16 matmul at 0.8 GFLOP/s against a float32
peak of 24.3), so :class:`FastDerdNet` warns there (:func:`cpu_has_native_bfloat16`). On a GPU the
torch ops run (a torch-op row layout instead of the compiled one); untested here for want of a GPU.
"""

from __future__ import annotations

import contextlib
import threading
import warnings
import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
import torch
import torch.nn.functional as F

from core.errors import ConfigError, InputError
from mapping.derdnet import cpu_forward
from mapping.derdnet.model import DerdNet
from mapping.derdnet.workers import run_parallel, worker_pool

DEFAULT_TILE = 128  # Sub-DSIs per tile: the fastest on a 2 MB-L2 AVX-512 core (64..256 within ~10 %)
DEFAULT_TILE_GPU = 16384  # a GPU wants wide GEMMs; its caches do not set the size (untested: no GPU here)
CHUNK_STEPS = 8  # GRU steps whose input projections are computed together: 128 x 8 x 300 floats = 1.2 MB

PRECISIONS = ("float32", "bfloat16")

_INTRA_OP_LOCK = threading.Lock()  # one tiled call at a time changes torch's (process-wide) thread count


def cpu_has_native_bfloat16() -> bool:
    """Whether this CPU multiplies bfloat16 in hardware (AVX512-BF16 or AMX); unknown counts as yes.

    Without it oneDNN emulates bfloat16 GEMMs: on an AVX2-only EPYC (``benchmarks/bench_derd.py``) a
    512x512 bf16 matmul ran at 0.8 GFLOP/s against a 24.3 GFLOP/s float32 peak, and the bfloat16 fast
    forward at 391 against 2811 Sub-DSIs/s in float32.
    """
    probes = [
        getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    ]
    if any(probe is None for probe in probes):
        return True
    return any(probe() for probe in probes)


def warn_if_slow_bfloat16(precision: str, device: torch.device) -> None:
    """A RuntimeWarning when this CPU would emulate bfloat16 GEMMs (~10x slower than float32)."""
    if precision == "bfloat16" and device.type == "cpu" and not cpu_has_native_bfloat16():
        warnings.warn(
            "precision 'bfloat16' on this CPU (no AVX512-BF16 or AMX) is emulated and runs ~10x slower "
            "than 'float32'; use --precision float32 (the default) here",
            RuntimeWarning,
            stacklevel=3,
        )


def check_precision(precision: object) -> str:
    """``precision`` itself when it is one of :data:`PRECISIONS`; otherwise a ConfigError that names both."""
    if not isinstance(precision, str) or precision not in PRECISIONS:
        allowed = ", ".join(repr(p) for p in PRECISIONS)
        raise ConfigError(f"precision must be one of {allowed}, got {precision!r}")
    return precision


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


@dataclass(frozen=True)
class _MemberBf16:
    """One network for the bfloat16 path: bf16 conv and input-projection weights, float32 elsewhere.

    Biases ride in the GEMMs as two constant-one input columns whose weight rows hold a bfloat16
    high part and the bfloat16 remainder of the float32 bias, so each bias enters to ~2^-16 relative.
    """

    w_conv: torch.Tensor  # (3 S^2 + 2, F + 2) bf16: rows plane 2t, 2t + 1, 2t - 1, bias hi, bias lo;
    #                       columns the F conv features, then two features that are exactly 1
    w_ih: torch.Tensor  # (F + 2, 3H) bf16: w_ih, then b_i hi, b_i lo (read by those two 1 features)
    exact: _Member  # float32 weights of the recurrence and the dense head
    recurrent: tuple[np.ndarray, np.ndarray]  # W_hh (3H, H), b_hn (H,) as numpy, for the compiled recurrence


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


_PACKED: weakref.WeakKeyDictionary[DerdNet, tuple[tuple, dict[str, _Member | _MemberBf16]]] = (
    weakref.WeakKeyDictionary()
)


def _fingerprint(net: DerdNet, device: torch.device) -> tuple | None:
    """Changes whenever a weight is replaced or updated in place (storage or version counter).

    None for a net with inference tensors (made under ``torch.inference_mode``): they keep no version
    counter, so an in-place update could not be seen and such nets are packed afresh on every use.
    """
    params = list(net.parameters())
    if any(p.is_inference() for p in params):
        return None
    return (device, *((p.data_ptr(), p._version) for p in params))


def _pack_cached(net: DerdNet, device: torch.device, precision: str = "float32") -> _Member | _MemberBf16:
    """:func:`_pack` (and :func:`_pack_bf16`), reused while the net's weights are unchanged.

    Packing costs ~0.4 ms a net. Both precisions of a net share one entry, renewed together.
    """
    key = _fingerprint(net, device)
    hit = _PACKED.get(net) if key is not None else None
    packs = hit[1] if hit is not None and hit[0] == key else {}
    if precision not in packs:
        if "float32" not in packs:
            packs["float32"] = _pack(net, device)
        if precision == "bfloat16":
            packs[precision] = _pack_bf16(packs["float32"])
        if key is not None:
            _PACKED[net] = (key, packs)
    return packs[precision]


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


def _w_hh_t(m: _Member) -> torch.Tensor:
    """(3H, H) hidden weights of gates r, z, n in nn.GRU's ``weight_hh`` layout (the compiled kernels')."""
    return torch.cat([m.w_hh_rz, m.w_hh_n], dim=1).t()


def _bf16_split(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(hi, lo) bfloat16 with hi + lo = t to ~2^-16 relative (lo: the rounding remainder of hi)."""
    hi = t.to(torch.bfloat16)
    return hi, (t - hi.float()).to(torch.bfloat16)


def _pack_bf16(m: _Member) -> _MemberBf16:
    pixels, features = m.w_prev.shape
    three_h = m.w_ih.shape[1]
    w_conv = m.w_pair.new_zeros(3 * pixels + 2, features + 2)
    w_conv[: 2 * pixels, :features] = m.w_pair
    w_conv[2 * pixels : 3 * pixels, :features] = m.w_prev
    hi, lo = _bf16_split(m.b_conv)
    w_conv[3 * pixels, :features], w_conv[3 * pixels + 1, :features] = hi.float(), lo.float()
    w_conv[3 * pixels, features] = w_conv[3 * pixels + 1, features + 1] = 1.0  # the two 1 features
    w_ih = m.w_ih.new_zeros(features + 2, three_h)
    w_ih[:features] = m.w_ih
    hi, lo = _bf16_split(m.b_i)
    w_ih[features], w_ih[features + 1] = hi.float(), lo.float()
    bf16 = torch.bfloat16
    recurrent = (_w_hh_t(m).contiguous().cpu().numpy(), m.b_hn.cpu().numpy())
    return _MemberBf16(w_conv.to(bf16).contiguous(), w_ih.to(bf16).contiguous(), m, recurrent)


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
        precision: ``"float32"`` (default) or ``"bfloat16"``: bf16 conv and GRU input projections
            with a float32 recurrence (see the module docstring for its speed and accuracy).
        compiled: CPU only: run each float32 tile as one compiled call, and each bfloat16 chunk's
            recurrence (:mod:`~mapping.derdnet.cpu_forward`), or, False, everything as torch ops
            (the GPU path; the same function to float32 round-off). None (default): compiled on the CPU.
    """

    def __init__(
        self,
        nets: DerdNet | Sequence[DerdNet],
        *,
        device: str | torch.device | None = None,
        tile: int | None = None,
        precision: str = "float32",
        compiled: bool | None = None,
    ) -> None:
        nets = [nets] if isinstance(nets, DerdNet) else list(nets)
        if not nets or any(not isinstance(n, DerdNet) for n in nets):
            raise ConfigError("FastDerdNet needs one or more DerdNet instances")
        arch = {(n.radius, n.outputs, n.channels, n.hidden) for n in nets}
        if len(arch) != 1:
            raise ConfigError(f"members differ in (radius, outputs, channels, hidden): {sorted(arch)}")
        if tile is not None and (not isinstance(tile, int) or tile < 1):
            raise ConfigError(f"tile must be a positive integer or None, got {tile!r}")
        self.precision = check_precision(precision)
        self.radius, self.outputs, self.channels, self.hidden = arch.pop()
        self.side = 2 * self.radius + 1
        self.device = torch.device(device) if device is not None else next(nets[0].parameters()).device
        if tile is None:
            tile = DEFAULT_TILE if self.device.type == "cpu" else DEFAULT_TILE_GPU
        self.tile = tile
        on_cpu = self.device.type == "cpu"
        if compiled and not on_cpu:
            raise ConfigError(f"compiled=True runs on the CPU only, not on {self.device}; use compiled=None")
        self.compiled = on_cpu if compiled is None else bool(compiled)
        warn_if_slow_bfloat16(self.precision, self.device)
        with torch.no_grad():
            self._members = [_pack_cached(n, self.device, self.precision) for n in nets]
        float32_compiled = self.compiled and self.precision == "float32"
        self._cpu_weights = _cpu_weights_cached(self._members) if float32_compiled else None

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
        starts = range(0, batch, self.tile)
        if self._cpu_weights is not None:
            return self._forward_cpu(x, starts)
        out = x.new_empty(batch, self.outputs)

        if self.precision == "bfloat16":
            layout = _time_major_bf16

            def forward(m: _MemberBf16, tile: torch.Tensor) -> torch.Tensor:
                return _member_forward_bf16(m, tile, compiled=self.compiled)
        else:
            layout, forward = _time_major_pairs, _member_forward

        def run_tile(start: int) -> None:
            with torch.inference_mode():  # thread-local: set in each worker
                tile = layout(x[start : start + self.tile])
                acc = out[start : start + tile.shape[1]]
                acc.copy_(forward(self._members[0], tile))
                for m in self._members[1:]:
                    acc.add_(forward(m, tile))
                if len(self._members) > 1:
                    acc.div_(len(self._members))

        workers = min(torch.get_num_threads(), len(starts)) if self.device.type == "cpu" else 1
        blas = cpu_forward.single_threaded_blas if self.compiled else contextlib.nullcontext()
        if workers <= 1:
            with blas:
                for start in starts:
                    run_tile(start)
            return out
        with _INTRA_OP_LOCK, blas:
            old = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                list(worker_pool(workers).map(run_tile, starts))
            finally:
                torch.set_num_threads(old)
        return out

    def _forward_cpu(self, x: torch.Tensor, starts: range) -> torch.Tensor:
        """The float32 CPU forward: one compiled call per tile (:mod:`~mapping.derdnet.cpu_forward`)."""
        batch, planes, side = x.shape[0], x.shape[1], self.side
        x = x.detach()
        if batch and (x.stride(3) != 1 or x.stride(2) != side):
            x = x.contiguous()
        # (b, D, S^2) view without a copy: C-contiguous and plane-major inputs alike
        planes_px = torch.as_strided(x, (batch, planes, side * side), (*x.stride()[:2], 1)).numpy()
        out = np.empty((batch, self.outputs), np.float32)

        def run_tile(start: int) -> None:
            stop = start + self.tile
            cpu_forward.forward_tile(planes_px[start:stop], *self._cpu_weights, CHUNK_STEPS, out[start:stop])

        with cpu_forward.single_threaded_blas:
            run_parallel(run_tile, starts, torch.get_num_threads())
        return torch.from_numpy(out)


_CPU_WEIGHTS: dict[tuple[int, ...], tuple[tuple[_Member, ...], tuple[np.ndarray, ...]]] = {}
_CPU_WEIGHTS_LOCK = threading.Lock()
CPU_WEIGHTS_KEPT = 8  # ensembles whose stacked weights are kept (~0.5 MB a member)


def _cpu_weights_cached(members: Sequence[_Member]) -> tuple[np.ndarray, ...]:
    """:func:`_cpu_weights`, reused for the same packed members (the same objects while the nets'
    weights are unchanged, :func:`_pack_cached`): stacking costs ~0.8 ms, a 500-pixel map ~25 ms."""
    key = tuple(id(m) for m in members)  # the entry holds the members, so their ids stay theirs
    with _CPU_WEIGHTS_LOCK:
        hit = _CPU_WEIGHTS.get(key)
        if hit is None:
            if len(_CPU_WEIGHTS) >= CPU_WEIGHTS_KEPT:
                del _CPU_WEIGHTS[next(iter(_CPU_WEIGHTS))]  # the oldest
            hit = _CPU_WEIGHTS[key] = (tuple(members), _cpu_weights(members))
        return hit[1]


def _cpu_weights(members: Sequence[_Member]) -> tuple[np.ndarray, ...]:
    """The members' weights stacked (leading axis M) in the layout of :func:`cpu_forward.forward_tile`."""

    def stack(part) -> np.ndarray:
        return np.ascontiguousarray(torch.stack([part(m) for m in members]).cpu().numpy())

    pixels, features = members[0].w_prev.shape
    side = round(pixels**0.5)
    tap_px = cpu_forward.conv_tap_pixels(side, features // (side - 2) ** 2)
    bands = stack(lambda m: torch.stack([m.w_prev, m.w_pair[:pixels], m.w_pair[pixels:]]))  # kd = 0, 1, 2
    tap_w = np.stack([cpu_forward.conv_tap_weights(b, tap_px) for b in bands])
    return (  # the recurrence runs feature-major (features x Sub-DSIs): W_ih and W_hh as nn.GRU's
        tap_w,
        tap_px,
        stack(lambda m: m.b_conv),
        stack(lambda m: m.w_ih.t()),
        stack(lambda m: m.b_i),
        stack(_w_hh_t),
        stack(lambda m: m.b_hn),
        stack(lambda m: m.w1),
        stack(lambda m: m.b1),
        stack(lambda m: m.w2),
        stack(lambda m: m.b2),
    )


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


def _time_major_bf16(x: torch.Tensor) -> torch.Tensor:
    """(b, D, S, S) float32 -> (T, b, 3 S^2 + 2) bfloat16 conv rows of the bfloat16 path.

    Row [t, i] holds planes 2t, 2t + 1 and 2t - 1 of Sub-DSI i (zero where a plane is missing: the
    conv's depth padding) and two ones (the bias inputs), so one GEMM gives the conv pre-activation.
    On the CPU one compiled pass in the source's order (half the time of torch's converting strided
    copy); elsewhere torch ops; both round to nearest even, as ``Tensor.to(torch.bfloat16)``.
    """
    b, d, s, _ = x.shape
    steps, pixels = (d + 1) // 2, s * s
    if x.device.type != "cpu":
        return _time_major_bf16_torch(x)
    x = x.detach()
    if b and (x.stride(3) != 1 or x.stride(2) != s):
        x = x.contiguous()
    # the kernel reads a 1-D span of the storage (contiguous typed, so its pixel loops vectorise)
    # with the Sub-DSI and plane strides: C-contiguous and plane-major inputs alike, without a copy
    si, sd = x.stride(0), x.stride(1)
    span = ((b - 1) * si + (d - 1) * sd + pixels) if b else 0
    flat = torch.as_strided(x, (span,), (1,)).view(torch.int32).numpy()
    out = x.new_empty(steps, b, 3 * pixels + 2, dtype=torch.bfloat16)
    _bf16_rows_kernel(flat, si, sd, d, pixels, out.view(torch.int16).numpy(), _BF16_ONE)
    return out


def _time_major_bf16_torch(x: torch.Tensor) -> torch.Tensor:
    """:func:`_time_major_bf16` with torch ops (any device)."""
    b, d, s, _ = x.shape
    steps, pixels = (d + 1) // 2, s * s
    out = x.new_empty(steps, b, 3 * pixels + 2, dtype=torch.bfloat16)
    xb = x.to(torch.bfloat16)  # contiguous cast first: the strided copies below then move 2 bytes
    if d % 2 == 0:
        out[:, :, : 2 * pixels].unflatten(2, (2, pixels)).copy_(
            xb.reshape(b, steps, 2, pixels).transpose(0, 1)
        )
    else:
        flat = xb.reshape(b, d, pixels)
        out[:, :, :pixels].copy_(flat[:, 0::2].transpose(0, 1))
        out[:-1, :, pixels : 2 * pixels].copy_(flat[:, 1::2].transpose(0, 1))
        out[-1, :, pixels : 2 * pixels].zero_()
    out[1:, :, 2 * pixels : 3 * pixels].copy_(out[:-1, :, pixels : 2 * pixels])
    out[0, :, 2 * pixels : 3 * pixels].zero_()
    out[:, :, 3 * pixels :].fill_(1.0)
    return out


_BF16_ONE = np.int16(0x3F80)  # 1.0 in bfloat16


@numba.njit(nogil=True, cache=True)
def _bf16_rows_kernel(flat, si, sd, d, p, out, one) -> None:
    """``out`` (T, b, 3P + 2) int16 bfloat16 patterns of float32 Sub-DSIs read from ``flat`` (int32 bits).

    Pixel q of plane k of Sub-DSI i is ``flat[i si + k sd + q]``. Round to nearest even on the bit
    patterns, as torch; NaN -> the quiet NaN 0x7FC0. The loops follow the source: Sub-DSI by Sub-DSI
    when each is contiguous, plane by plane when the planes of consecutive Sub-DSIs are (the
    plane-major arrays of :func:`~mapping.derdnet.subdsi.confidence_and_sub_dsis`).
    """
    steps, b, _ = out.shape
    if sd > si:
        for t in range(steps):
            for i in range(b):
                _bf16_row(flat, si, sd, d, p, i, t, out)
    else:
        for i in range(b):
            for t in range(steps):
                _bf16_row(flat, si, sd, d, p, i, t, out)
    for t in range(steps):
        for i in range(b):
            out[t, i, 3 * p] = one
            out[t, i, 3 * p + 1] = one


@numba.njit(nogil=True, cache=True)
def _bf16_row(flat, si, sd, d, p, i, t, out) -> None:
    """Planes 2t, 2t + 1, 2t - 1 of Sub-DSI i (zero where absent) -> out[t, i, :3P]."""
    row = out[t, i]
    for k in range(3):
        plane = 2 * t + k if k < 2 else 2 * t - 1
        if plane < 0 or plane >= d:
            row[k * p : (k + 1) * p] = 0
            continue
        src = flat[i * si + plane * sd : i * si + plane * sd + p]
        dst = row[k * p : (k + 1) * p]
        for q in range(p):
            v = np.uint32(src[q])
            if (v & np.uint32(0x7FFFFFFF)) > np.uint32(0x7F800000):
                r = np.uint32(0x7FC0)
            else:
                r = (v + np.uint32(0x7FFF) + ((v >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16)
            dst[q] = np.int16(np.uint16(r))


def _gru_steps(
    m: _Member, rz_in: torch.Tensor, n_in: torch.Tensor, h: torch.Tensor | None, h_n: torch.Tensor
) -> torch.Tensor:
    """GRU steps over float32 input projections (r z: (steps, b, 2H), n: (steps, b, H)) from h (None: 0).

    The steps write into ``rz_in`` and ``n_in`` (views of one buffer, or two buffers); the returned
    h is a view of ``n_in``. ``h_n``: a (b, H) scratch buffer.
    """
    hidden = h_n.shape[1]
    # per-step views made once per chunk (unbind): view ops cost as much dispatch as math ops
    rz_s, n_s = rz_in.unbind(0), n_in.unbind(0)
    r_s, z_s = rz_in[:, :, :hidden].unbind(0), rz_in[:, :, hidden:].unbind(0)
    for t in range(n_in.shape[0]):
        if h is None:  # step 0 from h = 0: no hidden GEMM; n = tanh(i_n + r b_hn), h = n - z n
            n = n_s[t].addcmul_(rz_s[t].sigmoid_()[:, :hidden], m.b_hn).tanh_()
            h = n.addcmul_(n, z_s[t], value=-1.0)
        else:
            rz_s[t].addmm_(h, m.w_hh_rz).sigmoid_()
            torch.addmm(m.b_hn, h, m.w_hh_n, out=h_n)
            # n = tanh(i_n + r (W_hn h + b_hn)); h' = n + z (h - n), written over i_n
            h = n_s[t].addcmul_(r_s[t], h_n).tanh_().lerp_(h, z_s[t])
    return h


def _dense_head(m: _Member, h: torch.Tensor) -> torch.Tensor:
    return torch.addmm(m.b2, torch.addmm(m.b1, h, m.w1).relu_(), m.w2)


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
        h = _gru_steps(m, g[:, :, : 2 * hidden], g[:, :, 2 * hidden :], h, h_n)
        if t1 < steps:
            h = h.clone()  # it lives in the buffer that the next chunk overwrites
    return _dense_head(m, h)


def _member_forward_bf16(
    m: _MemberBf16, rows3: torch.Tensor, chunk_steps: int = CHUNK_STEPS, compiled: bool = False
) -> torch.Tensor:
    """:func:`_member_forward` with bf16 conv and input-projection GEMMs on :func:`_time_major_bf16` rows.

    The GEMMs accumulate in float32 and round their outputs to bfloat16; the gate inputs are
    widened back to float32 for a float32 recurrence (hidden GEMMs, gates, state) and dense head.
    ``compiled`` (CPU): the recurrence of each chunk is one GIL-free call of
    :func:`cpu_forward.gru_steps` instead of six torch ops a step.
    """
    steps, b, k = rows3.shape
    e = m.exact
    hidden = e.w_hh_n.shape[0]
    conv = torch.mm(rows3.view(steps * b, k), m.w_conv)  # bias included; the last 2 columns are 1
    # ReLU on the bit patterns: a bfloat16 is negative exactly when its int16 view is, and int16 0
    # is +0.0 (5x faster than bfloat16 relu_ on the CPU)
    conv.view(torch.int16).clamp_min_(0)
    chunk = min(chunk_steps, steps)
    if compiled:
        return _dense_head(e, _compiled_recurrence_bf16(m, conv, steps, b, chunk))
    projected = conv.new_empty(chunk, b, 3 * hidden)
    # r z and n in separate float32 buffers: the gate ops then run on contiguous rows
    rz_buffer = rows3.new_empty(chunk, b, 2 * hidden, dtype=torch.float32)
    n_buffer = rows3.new_empty(chunk, b, hidden, dtype=torch.float32)
    h_n = rows3.new_empty(b, hidden, dtype=torch.float32)
    h = None
    for t0 in range(0, steps, chunk):
        t1 = min(t0 + chunk, steps)
        c = t1 - t0
        torch.mm(conv[t0 * b : t1 * b], m.w_ih, out=projected[:c].view(c * b, 3 * hidden))  # b_i included
        rz = rz_buffer[:c].copy_(projected[:c, :, : 2 * hidden])
        n = n_buffer[:c].copy_(projected[:c, :, 2 * hidden :])
        h = _gru_steps(e, rz, n, h, h_n)
        if t1 < steps:
            h = h.clone()
    return _dense_head(e, h)


def _compiled_recurrence_bf16(
    m: _MemberBf16, conv: torch.Tensor, steps: int, b: int, chunk: int
) -> torch.Tensor:
    """The float32 GRU state (b, H) after all steps, each chunk's recurrence one compiled call.

    The chunk's bf16 input projections are computed feature-major, (3H, c b) = W_ih^T conv^T, and
    widened to float32 for the kernel's feature-major recurrence.
    """
    hidden = m.exact.w_hh_n.shape[0]
    projected = torch.empty(3 * hidden, chunk * b, dtype=torch.bfloat16)
    widened = torch.empty(3 * hidden, chunk * b)
    h = np.zeros((hidden, b), np.float32)
    hid = np.empty((3 * hidden, b), np.float32)
    no_bias = np.zeros(3 * hidden, np.float32)  # b_i is in the bf16 GEMM already
    w_hh_t, b_hn = m.recurrent
    for t0 in range(0, steps, chunk):
        n = (min(t0 + chunk, steps) - t0) * b
        if n < chunk * b:  # the last, shorter chunk: whole contiguous matrices
            projected = torch.empty(3 * hidden, n, dtype=torch.bfloat16)
            widened = torch.empty(3 * hidden, n)
        torch.mm(m.w_ih.t(), conv[t0 * b : t0 * b + n].t(), out=projected)  # b_i included
        widened.copy_(projected)
        cpu_forward.gru_steps(widened.numpy(), no_bias, w_hh_t, b_hn, h, t0 == 0, hid)
    return torch.from_numpy(np.ascontiguousarray(h.T))
