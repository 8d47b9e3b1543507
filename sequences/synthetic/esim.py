"""ESIM-style event simulation: adaptive rendering of log intensity and per-pixel threshold crossings.

The model (after Rebecq et al., "ESIM: an Open Event Camera Simulator", CoRL 2018):

* Log intensity ``L(x, t)`` of every raw sensor pixel is rendered by ray casting through the camera's
  distortion model (:mod:`sequences.synthetic.render`), so events come out in raw pixel coordinates.
* Renders are spaced adaptively: from the depth of the current render and the pose change to a
  candidate time, the largest image motion of any pixel is computed exactly (points re-projected
  through the lens model); the interval shrinks until that flow is at most ``max_flow_px`` (default
  1 px). Between two renders ``L`` is taken as linear in time at every pixel.
* The bound is kept per 16 x 16 pixel tile (``EventSimConfig.per_tile_renders``, default on): each
  tile is re-rendered only when its own motion since its last render would pass the bound, so slow
  regions (far facades, sky) are sampled about as many times per pixel of motion as the fastest
  ones (the near road) rather than several times more often. Every pixel's consecutive samples are
  still at most ``max_flow_px`` of motion apart; see :class:`EventSimulator`.
* Each pixel keeps a reference level ``ref``; whenever ``L`` reaches ``ref + C_on`` (``ref - C_off``) it
  emits an ON (OFF) event at the linearly interpolated crossing time and moves ``ref`` by that
  threshold, once per crossing (a change of 3 C gives 3 events at 3 distinct times).
* Thresholds are drawn once per pixel, ``C_on ~ N(C_on, sigma)``, ``C_off ~ N(C_off, sigma)``, clipped
  to at least ``threshold_min``.
* Refractory period: a crossing less than ``refractory_us`` after the pixel's last emitted event is
  dropped; the reference still moves by the threshold, as the pixel's reset holds its reference at the
  current level while it is blind.
* Background activity: independent noise events, a Poisson process of ``noise_rate_hz`` per pixel
  (both polarities together, each with probability 1/2). They do not change the reference level.
* Everything random comes from one seeded :class:`numpy.random.Generator`: the same seed gives the
  same events, whatever the number of threads.

Times are int64 microseconds; crossing times are rounded to the nearest microsecond. Events of a
window ``[t0_us, t1_us)`` are half-open: a crossing at exactly ``t1_us`` belongs to the next window
(:meth:`EventSimulator.advance` carries it over).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from core.errors import ConfigError, InputError
from events.event_array import EventArray
from geometry.camera import CameraModel, PinholeCamera
from geometry.se3 import check_rigid, inverse
from geometry.trajectory import Trajectory, format_time_range_s
from sequences.synthetic.render import (
    TILE,
    PreparedRays,
    all_tiles,
    pixel_rays,
    prepare_rays,
    render_depth_pinhole,
    render_tiles_into,
)
from sequences.synthetic.scene import Scene

_MODEL_CODE = {"none": 0, "radtan": 1, "equidistant": 2}
_NEVER_US = np.iinfo(np.int64).min // 2  # "no event yet": far enough below any time, no overflow
# a tile is re-rendered when its motion would pass this fraction of max_flow_px by the next render time
_RESAMPLE_FRACTION = 0.95


@dataclass(frozen=True)
class EventSimConfig:
    """Parameters of the event simulator (defaults: a DSEC-like modern sensor in daylight).

    Attributes:
        contrast_threshold_on: mean ON threshold C_on (log intensity units).
        contrast_threshold_off: mean OFF threshold C_off.
        threshold_sigma: standard deviation of the per-pixel thresholds (0 = all pixels equal).
        threshold_min: lower clip of the per-pixel thresholds (keeps them positive).
        refractory_us: blind time after each event [µs]. 100 µs suppresses little at street speeds
            (an edge of 1.5 log units crossing a pixel in ~1 ms gives events ~250 µs apart) but stops
            bursts at very fast edges, as real sensors do.
        noise_rate_hz: background-activity rate per pixel [Hz] (0.1 Hz is typical of a sensor in
            good light; 640x480 pixels then give ~31 k noise events per second).
        max_flow_px: the largest optical flow [px] allowed between two consecutive renders.
        min_render_interval_us: the shortest interval between renders [µs]; the flow bound is given up
            only below it (e.g. a surface almost touching the camera).
        max_render_interval_us: the longest interval between renders [µs] (bounds the error of the
            linear-in-time model of L when the camera barely moves).
        flow_stride: the flow bound is evaluated on every ``flow_stride``-th pixel in x and y.
        per_tile_renders: re-render only the 16 x 16 pixel tiles whose own image motion since their
            last render needs a new sample (see :class:`EventSimulator`); False renders the whole
            image at every render time.
        seed: seeds the thresholds and the noise.
    """

    contrast_threshold_on: float = 0.3
    contrast_threshold_off: float = 0.3
    threshold_sigma: float = 0.03
    threshold_min: float = 0.01
    refractory_us: int = 100
    noise_rate_hz: float = 0.1
    max_flow_px: float = 1.0
    min_render_interval_us: int = 10
    max_render_interval_us: int = 5_000
    flow_stride: int = 2
    per_tile_renders: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("contrast_threshold_on", "contrast_threshold_off", "threshold_min", "max_flow_px"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"EventSimConfig.{name} must be a finite number > 0, got {v!r}")
        for name in ("threshold_sigma", "noise_rate_hz"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"EventSimConfig.{name} must be a finite number >= 0, got {v!r}")
        if int(self.refractory_us) < 0:
            raise ConfigError(f"EventSimConfig.refractory_us must be >= 0 µs, got {self.refractory_us}")
        if not 1 <= int(self.min_render_interval_us) <= int(self.max_render_interval_us):
            raise ConfigError(
                "EventSimConfig needs 1 <= min_render_interval_us <= max_render_interval_us, got "
                f"{self.min_render_interval_us} and {self.max_render_interval_us}"
            )
        if int(self.flow_stride) < 1:
            raise ConfigError(f"EventSimConfig.flow_stride must be >= 1, got {self.flow_stride}")


# --------------------------------------------------------------------------------------------------
# Per-pixel event generation


@numba.njit(cache=True, error_model="numpy")
def _count_kernel(la, lb, ta, tb, ref, c_on, c_off, last, refractory):
    """Events per pixel while L goes linearly from la (time ta) to lb (tb); changes nothing.

    Mirrors _emit_kernel exactly (same arithmetic), so the counts match what it writes.
    """
    n = la.shape[0]
    counts = np.zeros(n, np.int64)
    span = np.float64(tb - ta)
    for i in range(n):
        a = la[i]
        dl = lb[i] - a
        if dl == 0.0:
            continue
        sign = 1.0 if dl > 0.0 else -1.0
        c = sign * (c_on[i] if dl > 0.0 else c_off[i])
        r = ref[i]
        if (lb[i] - (r + c)) * sign < 0.0:
            continue  # most pixels: no crossing
        t_last = last[i]
        k = 0
        while (lb[i] - (r + c)) * sign >= 0.0:
            r += c
            te = ta + np.int64(np.floor((r - a) / dl * span + 0.5))
            if te - t_last >= refractory:
                k += 1
                t_last = te
        counts[i] = k
    return counts


@numba.njit(cache=True, error_model="numpy")
def _emit_kernel(la, lb, ta, tb, ref, c_on, c_off, last, refractory, offsets, out_t, out_i, out_p):
    """Write the events counted by _count_kernel at out_*[offsets[i]:] and update ref and last."""
    span = np.float64(tb - ta)
    for i in range(la.shape[0]):
        a = la[i]
        dl = lb[i] - a
        if dl == 0.0:
            continue
        sign = 1.0 if dl > 0.0 else -1.0
        c = sign * (c_on[i] if dl > 0.0 else c_off[i])
        r = ref[i]
        if (lb[i] - (r + c)) * sign < 0.0:
            continue
        t_last = last[i]
        pos = offsets[i]
        while (lb[i] - (r + c)) * sign >= 0.0:
            # one event per threshold crossing; the reference moves even when the event is dropped
            r += c
            te = ta + np.int64(np.floor((r - a) / dl * span + 0.5))
            if te - t_last >= refractory:
                out_t[pos] = te
                out_i[pos] = i
                out_p[pos] = np.int8(sign)
                pos += 1
                t_last = te
        ref[i] = r
        last[i] = t_last


@numba.njit(cache=True, error_model="numpy")
def _tile_count_kernel(tiles, t_ref, tb, tile, la, lb, ref, c_on, c_off, last, refractory, active, slot):
    """Find the pixels of the listed tiles whose L crosses a threshold between the tile's last sample
    (time t_ref) and tb; changes no state.

    Writes their flat indices to ``active[:n]`` and their tile's position in ``tiles`` to ``slot[:n]``
    and returns ``(n, events)``. Same arithmetic as _count_kernel (la, lb may be float32: they are
    widened exactly to float64).
    """
    h, w = la.shape
    tx = (w + tile - 1) // tile
    n = 0
    total = 0
    for kk in range(tiles.shape[0]):
        k = tiles[kk]
        j0 = (k // tx) * tile
        i0 = (k % tx) * tile
        ta = t_ref[k]
        span = np.float64(tb - ta)
        for y in range(j0, min(h, j0 + tile)):
            for x in range(i0, min(w, i0 + tile)):
                i = y * w + x
                a = np.float64(la[y, x])
                b = np.float64(lb[y, x])
                dl = b - a
                if dl == 0.0:
                    continue
                sign = 1.0 if dl > 0.0 else -1.0
                c = sign * (c_on[i] if dl > 0.0 else c_off[i])
                r = ref[i]
                if (b - (r + c)) * sign < 0.0:
                    continue  # most pixels: no crossing
                active[n] = i
                slot[n] = kk
                n += 1
                t_last = last[i]
                while (b - (r + c)) * sign >= 0.0:
                    r += c
                    te = ta + np.int64(np.floor((r - a) / dl * span + 0.5))
                    if te - t_last >= refractory:
                        total += 1
                        t_last = te
    return n, total


@numba.njit(cache=True, error_model="numpy")
def _tile_emit_kernel(
    tiles, t_ref, tb, tile, la, lb, ref, c_on, c_off, last, refractory, active, slot, n, out_t, out_i, out_p
):
    """Write the events of the ``n`` pixels found by _tile_count_kernel (in that order), update their
    ref and last, then copy lb into la and set t_ref = tb over the listed tiles."""
    h, w = la.shape
    tx = (w + tile - 1) // tile
    pos = 0
    for q in range(n):
        i = active[q]
        y = i // w
        x = i - y * w
        ta = t_ref[tiles[slot[q]]]
        span = np.float64(tb - ta)
        a = np.float64(la[y, x])
        b = np.float64(lb[y, x])
        dl = b - a
        sign = 1.0 if dl > 0.0 else -1.0
        c = sign * (c_on[i] if dl > 0.0 else c_off[i])
        r = ref[i]
        t_last = last[i]
        while (b - (r + c)) * sign >= 0.0:
            # one event per threshold crossing; the reference moves even when the event is dropped
            r += c
            te = ta + np.int64(np.floor((r - a) / dl * span + 0.5))
            if te - t_last >= refractory:
                out_t[pos] = te
                out_i[pos] = i
                out_p[pos] = np.int8(sign)
                pos += 1
                t_last = te
        ref[i] = r
        last[i] = t_last
    for kk in range(tiles.shape[0]):
        k = tiles[kk]
        j0 = (k // tx) * tile
        i0 = (k % tx) * tile
        for y in range(j0, min(h, j0 + tile)):
            for x in range(i0, min(w, i0 + tile)):
                la[y, x] = lb[y, x]
        t_ref[k] = tb


class LogIntensityEventEmitter:
    """Per-pixel event generation from a sequence of log-intensity images (the core of ESIM).

    Feed it images with :meth:`reset` then :meth:`step`; each step returns the threshold crossings
    between the previous image and the new one, with times interpolated linearly in between. No
    noise is added here (see :class:`EventSimulator`).

    Args:
        shape_hw: image shape (H, W).
        config: thresholds and refractory period (its noise and render fields are unused here).
        rng: draws the per-pixel thresholds (default: ``numpy.random.default_rng(config.seed)``).

    Attributes:
        c_on, c_off: (H, W) float64 per-pixel thresholds.
        ref: (H, W) float64 reference log level of each pixel.
    """

    def __init__(
        self, shape_hw: tuple[int, int], config: EventSimConfig, rng: np.random.Generator | None = None
    ) -> None:
        h, w = (int(v) for v in shape_hw)
        if h < 1 or w < 1:
            raise InputError(f"shape_hw must be two positive integers (H, W), got {shape_hw}")
        if not isinstance(config, EventSimConfig):
            raise InputError(f"config must be an EventSimConfig, got {type(config).__name__}")
        rng = np.random.default_rng(config.seed) if rng is None else rng
        self.shape_hw = (h, w)
        self.config = config
        n = h * w
        sig = float(config.threshold_sigma)
        lo = float(config.threshold_min)
        self._c_on = np.maximum(lo, rng.normal(config.contrast_threshold_on, sig, n)) if sig else None
        self._c_off = np.maximum(lo, rng.normal(config.contrast_threshold_off, sig, n)) if sig else None
        if self._c_on is None:
            self._c_on = np.full(n, max(lo, config.contrast_threshold_on))
            self._c_off = np.full(n, max(lo, config.contrast_threshold_off))
        self._ref = np.zeros(n)
        self._last = np.full(n, _NEVER_US, np.int64)
        self._log = None
        self._t_us = None

    @property
    def c_on(self) -> np.ndarray:
        return self._c_on.reshape(self.shape_hw)

    @property
    def c_off(self) -> np.ndarray:
        return self._c_off.reshape(self.shape_hw)

    @property
    def ref(self) -> np.ndarray:
        return self._ref.reshape(self.shape_hw)

    @property
    def t_us(self) -> int | None:
        """Time of the last image fed [µs], None before :meth:`reset`."""
        return self._t_us

    def _check(self, log_intensity: np.ndarray) -> np.ndarray:
        a = np.asarray(log_intensity)
        if a.shape != self.shape_hw:
            raise InputError(f"log_intensity must have shape {self.shape_hw} (H, W), got {a.shape}")
        a = np.ascontiguousarray(a, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(a)):
            raise InputError("log_intensity has NaN or infinite values; render finite log intensities")
        return a

    def reset(self, log_intensity: np.ndarray, t_us: int) -> None:
        """Start at image ``log_intensity`` (H, W) at time ``t_us``: references = L, no event history."""
        self._log = self._check(log_intensity)
        self._ref[:] = self._log
        self._last[:] = _NEVER_US
        self._t_us = int(t_us)

    def step(self, log_intensity: np.ndarray, t_us: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Events between the previous image and ``log_intensity`` (H, W) at ``t_us`` (> previous time).

        Returns:
            ``t_us`` (N,) int64 in [t_prev, t_us] (rounded to µs), ``pixel`` (N,) int64 flat index
            ``y * W + x`` and ``p`` (N,) int8 ±1, sorted by time (ties by pixel index).
        """
        if self._t_us is None:
            raise InputError("call reset(log_intensity, t_us) before step()")
        t_us = int(t_us)
        if t_us <= self._t_us:
            raise InputError(f"step times must increase: got t_us = {t_us} after {self._t_us}")
        lb = self._check(log_intensity)
        la = self._log
        refr = np.int64(self.config.refractory_us)
        ta, tb = np.int64(self._t_us), np.int64(t_us)
        counts = _count_kernel(la, lb, ta, tb, self._ref, self._c_on, self._c_off, self._last, refr)
        offsets = np.zeros(counts.size, np.int64)
        np.cumsum(counts[:-1], out=offsets[1:])
        total = int(offsets[-1] + counts[-1])
        out_t = np.empty(total, np.int64)
        out_i = np.empty(total, np.int64)
        out_p = np.empty(total, np.int8)
        _emit_kernel(
            la, lb, ta, tb, self._ref, self._c_on, self._c_off, self._last, refr, offsets, out_t, out_i, out_p
        )
        self._log = lb
        self._t_us = t_us
        order = np.argsort(out_t, kind="stable")  # stable: ties keep the pixel order (deterministic)
        return out_t[order], out_i[order], out_p[order]


# --------------------------------------------------------------------------------------------------
# Flow bound


@numba.njit(inline="always", cache=True, error_model="numpy")
def _project(model, K, d, X, Y, Z):
    """Pixel (u, v) of a camera-frame point through the lens model (model codes as _MODEL_CODE)."""
    x = X / Z
    y = Y / Z
    if model == 1:
        r2 = x * x + y * y
        radial = 1.0 + r2 * (d[0] + r2 * (d[1] + r2 * d[4]))
        xd = x * radial + 2.0 * d[2] * x * y + d[3] * (r2 + 2.0 * x * x)
        yd = y * radial + d[2] * (r2 + 2.0 * y * y) + 2.0 * d[3] * x * y
        x, y = xd, yd
    elif model == 2:
        r = np.sqrt(x * x + y * y)
        if r > 1e-12:
            th = np.arctan(r)
            t2 = th * th
            s = th * (1.0 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3])))) / r
            x *= s
            y *= s
    return K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]


@numba.njit(cache=True, error_model="numpy")
def _max_flow_kernel(rays, depth, R_ba, t_ba, model, K, d, stride):
    h, w = depth.shape
    rows = (h + stride - 1) // stride
    row_max = np.zeros(rows)
    for jj in range(rows):
        y = jj * stride
        m = 0.0
        for x in range(0, w, stride):
            rx, ry, rz = np.float64(rays[y, x, 0]), np.float64(rays[y, x, 1]), np.float64(rays[y, x, 2])
            z = np.float64(depth[y, x])
            if rz <= 1e-9:
                continue
            if np.isfinite(z):
                s = z / rz
                Xa, Ya, Za = rx * s, ry * s, z
                tx, ty, tz = t_ba[0], t_ba[1], t_ba[2]
            else:  # a point at infinity moves with the rotation only
                Xa, Ya, Za = rx, ry, rz
                tx, ty, tz = 0.0, 0.0, 0.0
            Xb = R_ba[0, 0] * Xa + R_ba[0, 1] * Ya + R_ba[0, 2] * Za + tx
            Yb = R_ba[1, 0] * Xa + R_ba[1, 1] * Ya + R_ba[1, 2] * Za + ty
            Zb = R_ba[2, 0] * Xa + R_ba[2, 1] * Ya + R_ba[2, 2] * Za + tz
            if Zb <= 1e-6:
                m = np.inf
                continue
            ua, va = _project(model, K, d, Xa, Ya, Za)
            ub, vb = _project(model, K, d, Xb, Yb, Zb)
            m = max(m, np.hypot(ub - ua, vb - va))
        row_max[jj] = m
    return row_max.max() if rows else 0.0


@numba.njit(parallel=True, cache=True, error_model="numpy")
def _project_rays(rays, model, K, d):
    """Pixel (u, v) (H, W, 2) of every ray through the lens model: where each pixel's point is at pose a."""
    h, w = rays.shape[0], rays.shape[1]
    out = np.empty((h, w, 2))
    for y in numba.prange(h):
        for x in range(w):
            rz = np.float64(rays[y, x, 2])
            if rz > 1e-9:
                out[y, x, 0], out[y, x, 1] = _project(
                    model, K, d, np.float64(rays[y, x, 0]), np.float64(rays[y, x, 1]), rz
                )
            else:
                out[y, x, 0], out[y, x, 1] = np.nan, np.nan
    return out


@numba.njit(cache=True, error_model="numpy")
def _tile_flow_kernel(rays, uv_a, depth, T_b_a, model, K, d, stride, tile):
    """Per tile, the largest image motion [px] of its pixels' points (every stride-th pixel from the
    tile's corner) when the camera moves from the tile's own last render pose to pose b.

    ``T_b_a`` (n_tiles, 4, 4): pose b relative to each tile's render pose; ``uv_a`` (H, W, 2): where
    the points are at their render pose (the projection of the rays, see _project_rays).
    """
    h, w = depth.shape
    tx = (w + tile - 1) // tile
    n_tiles = T_b_a.shape[0]
    out = np.zeros(n_tiles)
    for k in range(n_tiles):  # serial: on shared cores, small parallel loops lose to their barriers
        j0 = (k // tx) * tile
        i0 = (k % tx) * tile
        r00, r01, r02, t0 = T_b_a[k, 0, 0], T_b_a[k, 0, 1], T_b_a[k, 0, 2], T_b_a[k, 0, 3]
        r10, r11, r12, t1 = T_b_a[k, 1, 0], T_b_a[k, 1, 1], T_b_a[k, 1, 2], T_b_a[k, 1, 3]
        r20, r21, r22, t2 = T_b_a[k, 2, 0], T_b_a[k, 2, 1], T_b_a[k, 2, 2], T_b_a[k, 2, 3]
        m2 = 0.0  # squared flow: one square root per tile
        for y in range(j0, min(h, j0 + tile), stride):
            for x in range(i0, min(w, i0 + tile), stride):
                rx, ry, rz = np.float64(rays[y, x, 0]), np.float64(rays[y, x, 1]), np.float64(rays[y, x, 2])
                z = np.float64(depth[y, x])
                if rz <= 1e-9:
                    continue
                if np.isfinite(z):
                    sc = z / rz
                    Xa, Ya, Za = rx * sc, ry * sc, z
                    Xb = r00 * Xa + r01 * Ya + r02 * Za + t0
                    Yb = r10 * Xa + r11 * Ya + r12 * Za + t1
                    Zb = r20 * Xa + r21 * Ya + r22 * Za + t2
                else:  # a point at infinity moves with the rotation only
                    Xb = r00 * rx + r01 * ry + r02 * rz
                    Yb = r10 * rx + r11 * ry + r12 * rz
                    Zb = r20 * rx + r21 * ry + r22 * rz
                if Zb <= 1e-6:
                    m2 = np.inf
                    continue
                ub, vb = _project(model, K, d, Xb, Yb, Zb)
                du = ub - uv_a[y, x, 0]
                dv = vb - uv_a[y, x, 1]
                m2 = max(m2, du * du + dv * dv)
        out[k] = np.sqrt(m2)
    return out


def max_flow_px(
    camera: CameraModel,
    rays: np.ndarray | PreparedRays,
    depth: np.ndarray,
    T_world_cam_a: np.ndarray,
    T_world_cam_b: np.ndarray,
    stride: int = 1,
) -> float:
    """The largest image motion [px] of the points seen at pose a when the camera moves to pose b.

    Args:
        camera: the sensor camera (its lens model projects the moved points).
        rays: (H, W, 3) pixel rays of ``camera`` (:func:`pixel_rays`) or their :class:`PreparedRays`.
        depth: (H, W) depth Z [m] at pose a; ``inf`` marks points at infinity (rotation only).
        T_world_cam_a, T_world_cam_b: (4, 4) poses.
        stride: evaluate every ``stride``-th pixel in x and y.
    """
    r = rays.rays if isinstance(rays, PreparedRays) else np.asarray(rays, dtype=np.float32)
    depth = np.asarray(depth)
    if r.shape[:2] != depth.shape or r.shape[:2] != camera.shape_hw:
        raise InputError(
            f"rays {r.shape[:2]}, depth {depth.shape} and the camera {camera.shape_hw} must share (H, W)"
        )
    T_b_a = inverse(check_rigid(T_world_cam_b, name="T_world_cam_b")) @ check_rigid(
        T_world_cam_a, name="T_world_cam_a"
    )
    d = np.zeros(5)
    d[: camera.distortion.size] = camera.distortion
    return float(
        _max_flow_kernel(
            r,
            depth,
            np.ascontiguousarray(T_b_a[:3, :3]),
            np.ascontiguousarray(T_b_a[:3, 3]),
            _MODEL_CODE[camera.model],
            np.ascontiguousarray(camera.K),
            d,
            int(stride),
        )
    )


# --------------------------------------------------------------------------------------------------
# The simulator


@dataclass(frozen=True, eq=False)
class EventSimResult:
    """Output of :func:`simulate`.

    Attributes:
        events: the events of ``[t0_us, t1_us)``.
        render_times_us: (R,) int64 times of the renders, ``t0_us`` first and ``t1_us`` last.
        max_flow_px: (R - 1,) float64 flow bound estimated for each interval between renders.
    """

    events: EventArray
    render_times_us: np.ndarray
    max_flow_px: np.ndarray


class EventSimulator:
    """ESIM over a scene along a camera trajectory, in consecutive chunks of time.

    ``reset(trajectory, t0_us)`` renders the first image; each ``advance(trajectory, t_end_us)``
    returns the events of ``[t_prev, t_end_us)`` and keeps the per-pixel state (references, thresholds,
    refractory clocks), so a long sequence can be simulated chunk by chunk in bounded memory. The
    result matches one long run statistically, not bit for bit: a render falls on every chunk end and
    the noise is drawn per chunk.

    Rendering is adaptive per 16 x 16 pixel tile (``config.per_tile_renders``, the default): the
    simulator steps through *render times* spaced so that no tile's image motion since its own last
    render exceeds ``config.max_flow_px``, and at each render time it re-renders only the tiles that
    would exceed the bound before the next one (every tile on a chunk end). So each pixel's log
    intensity is sampled, and linearly interpolated, at most about ``max_flow_px`` of motion apart —
    the ESIM criterion, applied to each pixel rather than to the fastest pixel of the image. On a
    street drive the near road needs about 5 times more samples than the facades and the sky, so
    this renders about a fifth of the pixels per render time. With ``per_tile_renders=False`` every
    tile is rendered at every render time (the classic global ESIM step).

    Args:
        scene: the scene.
        camera: the sensor camera; rays go through its distortion model (raw pixels).
        config: simulator parameters.
        rng: the random generator (default ``numpy.random.default_rng(config.seed)``).

    Attributes:
        render_times_us: the render times (at least one tile rendered), the reset time first.
        interval_flows_px: per interval between render times, the largest motion [px] of any tile
            since its own last render (the bound that was enforced).
        tiles_rendered: the number of tile renders so far (``len(render_times_us)`` times the number
            of tiles without per-tile rendering).
    """

    def __init__(
        self,
        scene: Scene,
        camera: CameraModel,
        config: EventSimConfig | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        if not isinstance(scene, Scene):
            raise InputError(f"scene must be a Scene, got {type(scene).__name__}")
        if not isinstance(camera, CameraModel):
            raise InputError(
                f"camera must be a geometry.camera.CameraModel, got {type(camera).__name__}; wrap a "
                "pinhole as CameraModel(K, (), 'none', resolution_wh)"
            )
        self.config = EventSimConfig() if config is None else config
        if not isinstance(self.config, EventSimConfig):
            raise InputError(f"config must be an EventSimConfig, got {type(self.config).__name__}")
        self.scene = scene
        self.camera = camera
        self._rng = np.random.default_rng(self.config.seed) if rng is None else rng
        self.rays = prepare_rays(pixel_rays(camera))
        self.emitter = LogIntensityEventEmitter(camera.shape_hw, self.config, self._rng)
        d = np.zeros(5)
        d[: camera.distortion.size] = camera.distortion
        self._lens = (_MODEL_CODE[camera.model], np.ascontiguousarray(camera.K, dtype=np.float64), d)
        self._uv_a = _project_rays(self.rays.rays, *self._lens)
        self._all_tiles = all_tiles(self.rays)
        n_tiles = self._all_tiles.size
        h, w = camera.shape_hw
        self._log = np.empty((h, w), np.float32)  # each pixel's last sample of L
        self._log_new = np.empty((h, w), np.float32)  # render target of the tiles being re-sampled
        self._depth = np.empty((h, w), np.float32)  # depth of each pixel at its tile's last render
        self._tile_pose = np.empty((n_tiles, 4, 4))  # T_world_cam of each tile's last render
        self._tile_t = np.zeros(n_tiles, np.int64)  # time of each tile's last render
        self._active = np.empty(h * w, np.int64)  # pixels with a threshold crossing in a step
        self._slot = np.empty(h * w, np.int64)  # their tile's position in the step's tile list
        self._dt_guess = int(self.config.max_render_interval_us)
        self._pending: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._t_us: int | None = None
        self.render_times_us: list[int] = []
        self.interval_flows_px: list[float] = []
        self.tiles_rendered = 0

    @property
    def t_us(self) -> int | None:
        return self._t_us

    def _pose_at(self, trajectory: Trajectory, t_us: int) -> np.ndarray:
        return trajectory.interpolate(np.int64(t_us))

    def reset(self, trajectory: Trajectory, t0_us: int) -> None:
        """Render the first image at ``t0_us`` and set every pixel's reference to it."""
        _check_trajectory(trajectory, int(t0_us), int(t0_us))
        pose = self._pose_at(trajectory, t0_us)
        render_tiles_into(self.scene, self.rays, inverse(pose), self._all_tiles, self._log, self._depth, True)
        self.emitter.reset(self._log, int(t0_us))
        self._tile_pose[:] = pose
        self._tile_t[:] = int(t0_us)
        self._t_us = int(t0_us)
        self._pending = None
        self.render_times_us = [int(t0_us)]
        self.interval_flows_px = []
        self.tiles_rendered = self._all_tiles.size

    def _tile_flows(self, pose: np.ndarray) -> np.ndarray:
        """Per tile, the largest motion [px] of its points from its last render pose to ``pose``."""
        T_b_a = np.matmul(inverse(pose), self._tile_pose)
        return _tile_flow_kernel(
            self.rays.rays, self._uv_a, self._depth, T_b_a, *self._lens, int(self.config.flow_stride), TILE
        )

    def _next_interval(
        self, trajectory: Trajectory, t: int, t_end: int
    ) -> tuple[int, np.ndarray, np.ndarray]:
        """The next render time's step dt, pose and per-tile flows (all within the bound)."""
        cfg = self.config
        lo, hi = int(cfg.min_render_interval_us), int(cfg.max_render_interval_us)
        dt = min(max(self._dt_guess, lo), hi, t_end - t)
        while True:
            pose = self._pose_at(trajectory, t + dt)
            flows = self._tile_flows(pose)
            flow = float(flows.max())
            if flow <= cfg.max_flow_px or dt <= lo:
                break
            # flow grows about linearly with dt: aim 10 % below the bound so one retry suffices
            dt = max(lo, min(dt - 1, int(dt * 0.9 * cfg.max_flow_px / flow)))
        return dt, pose, flows

    def _update_guess(self, dt: int, rate: float) -> None:
        """Next step: the interval in which the fastest tile reaches 90 % of the bound, at most 2 dt."""
        cfg = self.config
        lo, hi = int(cfg.min_render_interval_us), int(cfg.max_render_interval_us)
        if not np.isfinite(rate):
            return
        grow = 2 * dt if rate <= 1e-12 else int(0.9 * cfg.max_flow_px / rate)
        self._dt_guess = int(min(hi, max(lo, min(2 * dt, grow))))

    def advance(self, trajectory: Trajectory, t_end_us: int) -> EventArray:
        """Simulate from the current time to ``t_end_us``; the events of ``[t_current, t_end_us)``."""
        if self.t_us is None:
            raise InputError("call reset(trajectory, t0_us) before advance()")
        t_start = self.t_us
        t_end = int(t_end_us)
        if t_end <= t_start:
            raise InputError(f"t_end_us ({t_end}) must be after the simulator's current time ({t_start})")
        _check_trajectory(trajectory, t_start, t_end)
        cfg = self.config
        w, h = self.camera.resolution_wh
        em = self.emitter
        refr = np.int64(cfg.refractory_us)
        chunks_t, chunks_i, chunks_p = [], [], []
        if self._pending is not None:
            chunks_t.append(self._pending[0])
            chunks_i.append(self._pending[1])
            chunks_p.append(self._pending[2])
            self._pending = None
        t = t_start
        while t < t_end:
            dt, pose, flows = self._next_interval(trajectory, t, t_end)
            t_new = t + dt
            age = (t_new - self._tile_t).astype(np.float64)
            rates = flows / age  # px per µs of each tile since its last render
            rate = float(rates.max())
            self._update_guess(dt, rate)
            if t_new >= t_end or not cfg.per_tile_renders or not np.isfinite(rate):
                tiles = self._all_tiles
            else:
                # re-sample the tiles that would pass the bound before the next render time
                reach = flows + rates * min(self._dt_guess, t_end - t_new)
                tiles = np.flatnonzero(reach > _RESAMPLE_FRACTION * cfg.max_flow_px)
            if tiles.size:
                render_tiles_into(
                    self.scene, self.rays, inverse(pose), tiles, self._log_new, self._depth, True
                )
                args = (tiles, self._tile_t, np.int64(t_new), TILE, self._log, self._log_new)
                state = (em._ref, em._c_on, em._c_off, em._last, refr, self._active, self._slot)
                n_active, total = _tile_count_kernel(*args, *state)
                out_t = np.empty(total, np.int64)
                out_i = np.empty(total, np.int64)
                out_p = np.empty(total, np.int8)
                _tile_emit_kernel(*args, *state, n_active, out_t, out_i, out_p)
                self._tile_pose[tiles] = pose
                self.tiles_rendered += tiles.size
                chunks_t.append(out_t)
                chunks_i.append(out_i)
                chunks_p.append(out_p)
            t = t_new
            self.render_times_us.append(t)
            self.interval_flows_px.append(float(flows.max()))
        self._t_us = t
        em._t_us = t
        em._log = self._log.reshape(-1).astype(np.float64)
        et = np.concatenate(chunks_t)
        ei = np.concatenate(chunks_i)
        ep = np.concatenate(chunks_p)
        # tiles emit their own intervals: sort by time, ties by pixel (stable: deterministic)
        order = np.argsort(et * np.int64(w * h) + ei, kind="stable")
        et, ei, ep = et[order], ei[order], ep[order]
        at_end = et >= t_end  # crossings exactly at t_end belong to the next window
        if np.any(at_end):
            self._pending = (et[at_end], ei[at_end], ep[at_end])
            et, ei, ep = et[~at_end], ei[~at_end], ep[~at_end]
        nt, ni, np_ = self._noise(t_start, t_end)
        if nt.size:
            et = np.concatenate([et, nt])
            ei = np.concatenate([ei, ni])
            ep = np.concatenate([ep, np_])
            order = np.argsort(et, kind="stable")
            et, ei, ep = et[order], ei[order], ep[order]
        return EventArray(
            et, (ei % w).astype(np.uint16), (ei // w).astype(np.uint16), ep, self.camera.resolution_wh
        )

    def _noise(self, t0: int, t1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rate = float(self.config.noise_rate_hz)
        w, h = self.camera.resolution_wh
        n = int(self._rng.poisson(rate * w * h * (t1 - t0) * 1e-6)) if rate > 0 else 0
        t = np.sort(self._rng.integers(t0, t1, size=n, dtype=np.int64))
        i = self._rng.integers(0, w * h, size=n, dtype=np.int64)
        p = np.where(self._rng.random(n) < 0.5, 1, -1).astype(np.int8)
        return t, i, p


def _check_trajectory(trajectory: Trajectory, t0_us: int, t1_us: int) -> None:
    if not isinstance(trajectory, Trajectory):
        raise InputError(
            f"trajectory must be a geometry.trajectory.Trajectory, got {type(trajectory).__name__}"
        )
    if not trajectory.covers(t0_us, t1_us):
        raise InputError(
            f"the trajectory covers {trajectory.time_range_s} but the simulation needs "
            f"{format_time_range_s(t0_us, t1_us)}; pass t0_us/t1_us inside the trajectory or extend it"
        )


def simulate(
    scene: Scene,
    camera: CameraModel,
    trajectory: Trajectory,
    t0_us: int,
    t1_us: int,
    config: EventSimConfig | None = None,
    rng: np.random.Generator | None = None,
) -> EventSimResult:
    """Simulate the events of ``camera`` moving along ``trajectory`` (``T_world_cam``) in ``[t0_us, t1_us)``.

    Returns the events with the render times and the flow bound of each interval.
    """
    t0_us, t1_us = int(t0_us), int(t1_us)
    if t1_us <= t0_us:
        raise InputError(f"t1_us ({t1_us}) must be greater than t0_us ({t0_us})")
    sim = EventSimulator(scene, camera, config, rng)
    sim.reset(trajectory, t0_us)
    events = sim.advance(trajectory, t1_us)
    return EventSimResult(
        events, np.asarray(sim.render_times_us, np.int64), np.asarray(sim.interval_flows_px, np.float64)
    )


def simulate_events(
    scene: Scene,
    camera: CameraModel,
    trajectory: Trajectory,
    t0_us: int,
    t1_us: int,
    config: EventSimConfig | None = None,
) -> EventArray:
    """Events (raw pixels, int64 µs, sorted) of ``camera`` along ``trajectory`` (``T_world_cam``) in [t0, t1).

    Reproducible: the same ``config.seed`` gives identical events. See :func:`simulate` for the
    render times.
    """
    return simulate(scene, camera, trajectory, t0_us, t1_us, config).events


def stereo_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent generators of the left and right cameras (left: the same as ``default_rng(seed)``)."""
    return np.random.default_rng(seed), np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])


def simulate_stereo(
    scene: Scene,
    left: CameraModel,
    right: CameraModel,
    T_left_right: np.ndarray,
    trajectory_left: Trajectory,
    t0_us: int,
    t1_us: int,
    config: EventSimConfig | None = None,
) -> tuple[EventArray, EventArray]:
    """Events of a stereo rig: the left camera along ``trajectory_left`` (``T_world_left``) and the
    right one at ``T_world_right = T_world_left @ T_left_right`` (applied at the knots).

    The left events equal :func:`simulate_events` with the same config; the right camera gets its own
    thresholds and noise from an independent generator derived from ``config.seed``.
    """
    config = EventSimConfig() if config is None else config
    T_left_right = check_rigid(T_left_right, name="T_left_right")
    if T_left_right.shape != (4, 4):
        raise InputError(f"T_left_right must be one (4, 4) transform, got shape {T_left_right.shape}")
    if not isinstance(trajectory_left, Trajectory):
        raise InputError(
            f"trajectory_left must be a geometry.trajectory.Trajectory, got {type(trajectory_left).__name__}"
        )
    rng_l, rng_r = stereo_rngs(int(config.seed))
    ev_l = simulate(scene, left, trajectory_left, t0_us, t1_us, config, rng_l).events
    ev_r = simulate(
        scene, right, trajectory_left.right_multiply(T_left_right), t0_us, t1_us, config, rng_r
    ).events
    return ev_l, ev_r


def ground_truth_depth(
    scene: Scene, camera: PinholeCamera, trajectory: Trajectory, times_us: np.ndarray
) -> np.ndarray:
    """Metric depth maps (N, H, W) float32 [m] of an undistorted pinhole view at ``times_us`` (N,).

    Use the DSI's virtual camera (``geometry.camera.dsi_virtual_camera(P, resolution_wh)``) with the
    left camera's trajectory to get ground truth in the DSI frame. NaN where nothing is hit.
    """
    if not isinstance(camera, PinholeCamera):
        raise InputError(
            f"camera must be a PinholeCamera (e.g. dsi_virtual_camera(P, resolution_wh)), got "
            f"{type(camera).__name__}"
        )
    times = np.atleast_1d(np.asarray(times_us, dtype=np.int64))
    if times.ndim != 1:
        raise InputError(f"times_us must be a 1-D array of µs, got shape {np.shape(times_us)}")
    if times.size:
        _check_trajectory(trajectory, int(times.min()), int(times.max()))
    rays = prepare_rays(camera.pixel_rays())
    out = np.empty((times.size, *camera.shape_hw), np.float32)
    for k, t in enumerate(times):
        out[k] = render_depth_pinhole(scene, camera, trajectory.interpolate(t), rays=rays)
    return out
