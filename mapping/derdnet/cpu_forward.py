"""The DERD-Net forward on the CPU: one compiled, GIL-free call per tile of Sub-DSIs.

:class:`~mapping.derdnet.fast_forward.FastDerdNet` runs its float32 CPU tiles through
:func:`forward_tile`, and the recurrence of its bfloat16 CPU tiles through :func:`gru_steps`. The
function is that of the module's torch-op forward (the GPU path) to float32 round-off; what changes
is who drives the ~300 small steps of a tile:

- **no interpreter between the steps.** The torch-op forward issues six ops per GRU step from
  Python. On two worker threads every op takes the GIL for its dispatch, and the threads queue for
  it: two workers gave 1.36x one worker, where two processes give 2x. Here a tile (every member of
  an ensemble, the dense head too) is one ``nogil`` numba call, so workers scale like processes.
- **a direct conv** (:func:`_conv_relu`): the planes of a chunk of steps are copied pixel-major
  with the tile's Sub-DSIs last, so each output feature is 27 multiply-adds vectorised over the
  Sub-DSIs (the banded GEMM of the torch-op path multiplies 147 per output, most of them zeros).
  2.5x faster than that GEMM with its row copy.
- **GEMMs through BLAS** (``np.dot``: scipy's OpenBLAS, single-threaded while the tiles run, see
  :data:`single_threaded_blas`), as fast as torch's for these shapes: the input projections of a
  chunk of steps at once, the hidden projection of every step.
- **fused gates.** Biases, sigmoids, tanh and the state update of a step are one vectorised pass
  (4 torch ops on the torch-op path). tanh is a rational minimax approximation (|error| <= 3e-7
  against float64 tanh, tested), sigmoid(x) = (1 + tanh(x / 2)) / 2. The fast-math flags leave out
  ``nnan`` / ``ninf``, so NaN inputs give NaN outputs as in torch.

The recurrence runs feature-major (features x Sub-DSIs: the state h is (H, b), each hidden GEMM
W_hh (3H, H) x h): BLAS runs that shape at 1.5x the rate of (b, H) x (H, 3H) here (the tile 3-7 %
faster than with a row-major recurrence), and the gate pass is vectorised over the Sub-DSIs. Per
tile and core (128 random Sub-DSIs, D = 100, one thread), about 9 ms: conv with its plane copy
~1.1 ms, input projections ~3 ms, hidden projections ~2-3 ms, gates ~1.6 ms.

A Sub-DSI's output depends on the size of its tile at float32 round-off only (tested, <= 1e-6), not
bit for bit: BLAS picks its kernels by matrix size (OpenBLAS rounds a (300, 100) x (100, N)
product's columns differently for N <= 8, say). Same tiles, same bits: the thread count does not
change a result.

Weights (float32, C-contiguous, stacked over the members: leading axis M): ``tap_w`` (F, 27) and the
shared ``tap_px`` (F, 27) (:func:`conv_tap_pixels`), ``b_conv`` (F,); ``w_ih_t`` (3H, F) and
``w_hh_t`` (3H, H) in nn.GRU's ``weight`` layout, gates r, z, n, with ``b_i`` = b_ih + (b_hr, b_hz,
0); ``b_hn`` (H,); dense head ``w1`` (H, H), ``b1``, ``w2`` (H, outputs), ``b2`` in ``x @ W`` layout.
"""

from __future__ import annotations

import threading

import numba
import numpy as np

# numba's np.dot calls the BLAS that scipy ships: load it before threadpoolctl looks for libraries
import scipy.linalg.cython_blas  # noqa: F401
from threadpoolctl import ThreadpoolController

# every fast-math flag but nnan / ninf: NaN and inf keep their IEEE meaning (NaN in, NaN out)
FAST_MATH = {"nsz", "arcp", "contract", "afn", "reassoc"}

# tanh(x) ~ x P(x^2) / Q(x^2) on [-c, c] (the minimax rational of Eigen's float tanh); beyond c,
# float32 tanh is +-1 to within its round-off, so the input is clamped to c
_TANH_CLAMP = np.float32(7.90531110763549805)
_P13, _P11, _P9, _P7, _P5, _P3, _P1 = (
    np.float32(v)
    for v in (
        -2.76076847742355e-16,
        2.00018790482477e-13,
        -8.60467152213735e-11,
        5.12229709037114e-08,
        1.48572235717979e-05,
        6.37261928875436e-04,
        4.89352455891786e-03,
    )
)
_Q6, _Q4, _Q2, _Q0 = (
    np.float32(v)
    for v in (1.19825839466702e-06, 1.18534705686654e-04, 2.26843463243900e-03, 4.89352518554385e-03)
)
_HALF = np.float32(0.5)
_ZERO = np.float32(0.0)


@numba.njit(fastmath=FAST_MATH, error_model="numpy", inline="always", cache=True)
def tanh32(x):
    """float32 tanh, |error| <= 3e-7; vectorises (no branch but selects, no libm call). NaN -> NaN."""
    x = _TANH_CLAMP if x > _TANH_CLAMP else x
    x = -_TANH_CLAMP if x < -_TANH_CLAMP else x
    x2 = x * x
    p = ((((((_P13 * x2 + _P11) * x2 + _P9) * x2 + _P7) * x2 + _P5) * x2 + _P3) * x2 + _P1) * x
    q = ((_Q6 * x2 + _Q4) * x2 + _Q2) * x2 + _Q0
    return p / q


@numba.njit(fastmath=FAST_MATH, error_model="numpy", inline="always", cache=True)
def _sigmoid(x):
    return _HALF + _HALF * tanh32(_HALF * x)


@numba.njit(fastmath=FAST_MATH, error_model="numpy", cache=True)
def tanh32_array(x, out) -> None:
    """``out[i] = tanh32(x[i])`` for 1-D float32 arrays (for tests of the approximation)."""
    for i in range(x.size):
        out[i] = tanh32(x[i])


def conv_tap_pixels(side: int, channels: int) -> np.ndarray:
    """(F, 27) int64: the input pixel q = y S + x of each of the 27 taps of each conv output feature.

    Feature f = c (S-2)^2 + h (S-2) + w (the model's flatten order); tap k = 9 kd + 3 kh + kw reads
    pixel (h + kh, w + kw) of the plane at depth offset kd - 1.
    """
    inner = side - 2
    _, oh, ow, _, kh, kw = np.meshgrid(
        range(channels), range(inner), range(inner), range(3), range(3), range(3), indexing="ij"
    )
    return ((oh + kh) * side + ow + kw).reshape(channels * inner * inner, 27).astype(np.int64)


def conv_tap_weights(bands: np.ndarray, tap_pixels: np.ndarray) -> np.ndarray:
    """(F, 27) float32 tap weights from the conv's per-plane matrices ``bands`` (3, S^2, F), kd-major."""
    features = tap_pixels.shape[0]
    kd = np.arange(27) // 9
    return np.ascontiguousarray(bands[kd[None, :], tap_pixels, np.arange(features)[:, None]], np.float32)


@numba.njit(nogil=True, fastmath=FAST_MATH, error_model="numpy", cache=True)
def _planes_pixel_major(x, first_plane, planes) -> None:
    """planes[j, q, i] = pixel q of plane ``first_plane + j`` of Sub-DSI i (0 where the plane is absent)."""
    b, d, p = x.shape
    for j in range(planes.shape[0]):
        plane = first_plane + j
        if plane < 0 or plane >= d:
            planes[j] = _ZERO
            continue
        for i in range(b):
            src = x[i, plane]
            for q in range(p):
                planes[j, q, i] = src[q]


@numba.njit(nogil=True, fastmath=FAST_MATH, error_model="numpy", cache=True)
def _conv_relu(planes, j0, tap_w, tap_px, bias, conv_fm, col0) -> None:
    """ReLU of the conv of one GRU step for b Sub-DSIs at once, feature-major.

    conv_fm[f, col0 + i] = relu(bias[f] + sum_k tap_w[f, k] planes[j0 + k // 9, tap_px[f, k], i]):
    planes j0, j0 + 1, j0 + 2 are the step's planes 2t - 1, 2t, 2t + 1 (pixel-major, Sub-DSI last).
    The nine taps of a plane are one expression, so the loop over the Sub-DSIs vectorises with the
    partial sum in a register (27 multiply-adds per output, against 147 of the banded GEMM).
    """
    b = planes.shape[2]
    for f in range(conv_fm.shape[0]):
        out = conv_fm[f, col0 : col0 + b]
        for kd in range(3):
            k = 9 * kd
            plane = planes[j0 + kd]
            r0, r1, r2 = plane[tap_px[f, k]], plane[tap_px[f, k + 1]], plane[tap_px[f, k + 2]]
            r3, r4, r5 = plane[tap_px[f, k + 3]], plane[tap_px[f, k + 4]], plane[tap_px[f, k + 5]]
            r6, r7, r8 = plane[tap_px[f, k + 6]], plane[tap_px[f, k + 7]], plane[tap_px[f, k + 8]]
            w0, w1, w2 = tap_w[f, k], tap_w[f, k + 1], tap_w[f, k + 2]
            w3, w4, w5 = tap_w[f, k + 3], tap_w[f, k + 4], tap_w[f, k + 5]
            w6, w7, w8 = tap_w[f, k + 6], tap_w[f, k + 7], tap_w[f, k + 8]
            if kd == 0:
                b_f = bias[f]
                for i in range(b):
                    out[i] = b_f + (
                        w0 * r0[i] + w1 * r1[i] + w2 * r2[i] + w3 * r3[i] + w4 * r4[i]
                        + w5 * r5[i] + w6 * r6[i] + w7 * r7[i] + w8 * r8[i]
                    )  # fmt: skip
            else:
                for i in range(b):
                    v = out[i] + (
                        w0 * r0[i] + w1 * r1[i] + w2 * r2[i] + w3 * r3[i] + w4 * r4[i]
                        + w5 * r5[i] + w6 * r6[i] + w7 * r7[i] + w8 * r8[i]
                    )  # fmt: skip
                    out[i] = (_ZERO if v < _ZERO else v) if kd == 2 else v


@numba.njit(nogil=True, fastmath=FAST_MATH, error_model="numpy", cache=True)
def _add_bias_relu(a, bias) -> None:
    """a = relu(a + bias) in place, rows of ``a`` (n, F); NaN stays NaN (as torch's relu)."""
    for i in range(a.shape[0]):
        row = a[i]
        for j in range(row.size):
            v = row[j] + bias[j]
            row[j] = _ZERO if v < _ZERO else v


@numba.njit(nogil=True, fastmath=FAST_MATH, error_model="numpy", cache=True)
def _gru_update(g, col0, hid, b_i, b_hn, h, first) -> None:
    """One GRU step in place on the feature-major state h (H, b).

    g: (3H, n) input projections, this step's in columns col0 .. col0 + b; hid = W_hh h (3H, b).
    ``first``: h is 0, so hid is 0 and is not read. nn.GRU's equations: r = s(g_r + b_r + hid_r),
    z = s(g_z + b_z + hid_z), n = tanh(g_n + b_in + r (hid_n + b_hn)), h' = n + z (h - n).
    """
    hidden, b = h.shape
    for j in range(hidden):
        gr, gz = g[j, col0 : col0 + b], g[hidden + j, col0 : col0 + b]
        gn = g[2 * hidden + j, col0 : col0 + b]
        br, bz, bn, bhn = b_i[j], b_i[hidden + j], b_i[2 * hidden + j], b_hn[j]
        hj = h[j]
        if first:
            for i in range(b):
                r = _sigmoid(gr[i] + br)
                z = _sigmoid(gz[i] + bz)
                n = tanh32(gn[i] + bn + r * bhn)
                hj[i] = n - z * n
        else:
            hr, hz, hn = hid[j], hid[hidden + j], hid[2 * hidden + j]
            for i in range(b):
                r = _sigmoid(gr[i] + br + hr[i])
                z = _sigmoid(gz[i] + bz + hz[i])
                n = tanh32(gn[i] + bn + r * (hn[i] + bhn))
                hj[i] = n + z * (hj[i] - n)


@numba.njit(nogil=True, fastmath=FAST_MATH, error_model="numpy", cache=True)
def gru_steps(proj_fm, b_i, w_hh_t, b_hn, h, from_zero, hid) -> None:
    """GRU steps in place on the feature-major state h (H, b) over input projections ``proj_fm``.

    proj_fm: (3H, c b), column s b + i = step s of Sub-DSI i. w_hh_t: (3H, H), nn.GRU's weight_hh.
    ``from_zero``: h is 0 before the first of these steps (no hidden GEMM for it). ``hid``: (3H, b)
    scratch. One hidden GEMM (BLAS) and one fused gate pass per step.
    """
    b = h.shape[1]
    for s in range(proj_fm.shape[1] // b):
        first = from_zero and s == 0
        if not first:
            np.dot(w_hh_t, h, hid)
        _gru_update(proj_fm, s * b, hid, b_i, b_hn, h, first)


@numba.njit(nogil=True, fastmath=FAST_MATH, error_model="numpy", cache=True)
def dense_head(h_fm, w1, b1, w2, b2, out, add) -> None:
    """out (b, outputs) = (or += when ``add``) relu(h W1 + b1) W2 + b2 for the feature-major state h (H, b).

    w1 (H, H) and w2 (H, outputs) in ``x @ W`` layout, as the torch-op path: h is transposed to rows
    (b, H) once, then two small GEMMs.
    """
    hidden, b = h_fm.shape
    h = np.ascontiguousarray(h_fm.T)
    dense = np.empty((b, hidden), np.float32)
    np.dot(h, w1, dense)
    _add_bias_relu(dense, b1)
    head = np.empty(out.shape, np.float32)
    np.dot(dense, w2, head)
    for i in range(b):
        for j in range(out.shape[1]):
            v = head[i, j] + b2[j]
            out[i, j] = out[i, j] + v if add else v


@numba.njit(nogil=True, fastmath=FAST_MATH, error_model="numpy", cache=True)
def forward_tile(
    x, tap_w, tap_px, b_conv, w_ih_t, b_i, w_hh_t, b_hn, w1, b1, w2, b2, chunk_steps, out
) -> None:
    """Mean raw output of M members on one tile of Sub-DSIs.

    Args:
        x: (b, D, P) float32 Sub-DSIs, P = S^2 pixels, planes near -> far (any strides).
        tap_w: (M, F, 27) conv tap weights; tap_px: (F, 27) their pixels (:func:`conv_tap_pixels`).
        b_conv ... b2: the members' other weights (module docstring), each with a leading axis M.
        chunk_steps: GRU steps whose conv and input projections are computed together.
        out: (b, outputs) float32, written.
    """
    b, d, p = x.shape
    members, features, _ = tap_w.shape
    hidden = w_hh_t.shape[2]
    steps = (d + 1) // 2
    chunk = min(chunk_steps, steps)
    planes = np.empty((2 * chunk + 1, p, b), np.float32)
    conv_fm = np.empty((features, chunk * b), np.float32)
    proj_fm = np.empty((3 * hidden, chunk * b), np.float32)
    hid = np.empty((3 * hidden, b), np.float32)  # W_hh h of a step
    h = np.zeros((members, hidden, b), np.float32)  # feature-major states
    for t0 in range(0, steps, chunk):
        c = min(chunk, steps - t0)
        n = c * b
        if c < chunk:  # the last, shorter chunk: GEMM operands must be whole contiguous matrices
            conv_fm = np.empty((features, n), np.float32)
            proj_fm = np.empty((3 * hidden, n), np.float32)
        _planes_pixel_major(x, 2 * t0 - 1, planes[: 2 * c + 1])  # planes 2 t0 - 1 ... 2 (t0 + c) - 1
        for m in range(members):
            for s in range(c):
                _conv_relu(planes, 2 * s, tap_w[m], tap_px, b_conv[m], conv_fm, s * b)
            np.dot(w_ih_t[m], conv_fm, proj_fm)  # column s b + i: step t0 + s of Sub-DSI i
            gru_steps(proj_fm, b_i[m], w_hh_t[m], b_hn[m], h[m], t0 == 0, hid)
    for m in range(members):
        dense_head(h[m], w1[m], b1[m], w2[m], b2[m], out, m > 0)
    if members > 1:
        scale = np.float32(1.0 / members)
        for i in range(b):
            for j in range(out.shape[1]):
                out[i, j] *= scale


class _SingleThreadedBlas:
    """Re-entrant, thread-safe: the first caller in sets the limit, the last one out restores it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._users = 0
        self._controller: ThreadpoolController | None = None
        self._limiter = None

    def __enter__(self) -> None:
        with self._lock:
            if self._users == 0:
                if self._controller is None:
                    self._controller = ThreadpoolController().select(user_api="blas")
                self._limiter = self._controller.limit(limits=1)
            self._users += 1

    def __exit__(self, *exc: object) -> None:
        with self._lock:
            self._users -= 1
            if self._users == 0:
                self._limiter.restore_original_limits()
                self._limiter = None


single_threaded_blas = _SingleThreadedBlas()
"""``with single_threaded_blas:`` the process's BLAS libraries run one thread per call.

The tiles already run on one worker thread per core; a BLAS that threads each call too (OpenBLAS
does above ~0.3 M multiply-adds) would oversubscribe the cores. Process-wide while it lasts;
restored when the last of concurrent users leaves.
"""
