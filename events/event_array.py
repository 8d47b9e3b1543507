"""The validated event container (struct of arrays).

An :class:`EventArray` holds time-sorted events of one camera. Arrays are read-only; slicing returns
views, never copies, and never mutates the input. Validation is one compiled pass over the events
(sorted times, pixels inside the sensor, polarities ±1); slices and :meth:`EventArray.concatenate`
of validated arrays skip it, because what they hold is valid by construction.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numba
import numpy as np

from core.errors import InputError

_VALID, _UNSORTED, _OUTSIDE, _POLARITY = 0, 1, 2, 3


@numba.njit(nogil=True, cache=True)
def _first_invalid(t, x, y, p, w, h):
    """(what, index) of the first invalid event: what is one of _UNSORTED, _OUTSIDE, _POLARITY, or
    _VALID with index -1. One pass instead of NumPy's temporary per check (a tracker frame's events
    are validated at every read)."""
    for i in range(t.shape[0]):
        if i > 0 and t[i] < t[i - 1]:
            return _UNSORTED, i
        if x[i] >= w or y[i] >= h:
            return _OUTSIDE, i
        if p[i] != 1 and p[i] != -1:
            return _POLARITY, i
    return _VALID, -1


def _readonly(a: np.ndarray) -> np.ndarray:
    a = a.view()
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class EventArray:
    """Time-sorted events of one camera.

    Attributes:
        t_us: (N,) int64 timestamps [µs], non-decreasing.
        x: (N,) uint16 raw (distorted) pixel column.
        y: (N,) uint16 raw pixel row.
        p: (N,) int8 polarity, +1 or -1.
        sensor_wh: (W, H) of the sensor; every event satisfies x < W and y < H.
    """

    t_us: np.ndarray
    x: np.ndarray
    y: np.ndarray
    p: np.ndarray
    sensor_wh: tuple[int, int]

    def __post_init__(self) -> None:
        n = len(self.t_us)
        for name in ("x", "y", "p"):
            if len(getattr(self, name)) != n:
                raise InputError(
                    f"event arrays differ in length: t_us has {n}, {name} has {len(getattr(self, name))}"
                )
        w, h = (int(v) for v in self.sensor_wh)
        if w <= 0 or h <= 0:
            raise InputError(f"sensor_wh must be positive (W, H), got {self.sensor_wh}")
        t = self._as(self.t_us, np.int64, "t_us")
        x = self._as(self.x, np.uint16, "x")
        y = self._as(self.y, np.uint16, "y")
        p = self._as(self.p, np.int8, "p")
        what, i = _first_invalid(t, x, y, p, w, h) if n else (_VALID, -1)
        if what == _UNSORTED:
            raise InputError(
                f"event timestamps must be sorted: t_us[{i}] = {t[i]} < t_us[{i - 1}] = {t[i - 1]}; "
                "sort the events by time (stable sort) before building an EventArray"
            )
        if what == _OUTSIDE:
            raise InputError(
                f"event {i} at (x={x[i]}, y={y[i]}) lies outside the {w}x{h} sensor; "
                "check the sensor resolution or drop out-of-sensor events"
            )
        if what == _POLARITY:
            raise InputError("event polarity must be +1 or -1; use EventArray.from_raw() for 0/1 polarities")
        object.__setattr__(self, "t_us", _readonly(t))
        object.__setattr__(self, "x", _readonly(x))
        object.__setattr__(self, "y", _readonly(y))
        object.__setattr__(self, "p", _readonly(p))
        object.__setattr__(self, "sensor_wh", (w, h))

    @staticmethod
    def _as(a: np.ndarray, dtype: type, name: str) -> np.ndarray:
        a = np.asarray(a)
        if a.ndim != 1:
            raise InputError(f"event array {name} must be 1-D, got shape {a.shape}")
        if a.dtype == dtype:
            return a
        if a.size and (np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a))):
            raise InputError(f"event array {name} contains NaN or infinite values")
        info = np.iinfo(dtype)
        if a.size and (a.min() < info.min or a.max() > info.max or np.any(a != np.round(a))):
            raise InputError(f"event array {name} has values that do not fit {np.dtype(dtype).name}")
        return a.astype(dtype)

    @classmethod
    def _valid(cls, t_us, x, y, p, sensor_wh: tuple[int, int]) -> EventArray:
        """Wrap arrays known to be valid (typed, sorted, inside the sensor) without checking them."""
        out = object.__new__(cls)
        for name, a in (("t_us", t_us), ("x", x), ("y", y), ("p", p)):
            object.__setattr__(out, name, _readonly(a))
        object.__setattr__(out, "sensor_wh", sensor_wh)
        return out

    @classmethod
    def concatenate(cls, chunks: list[EventArray]) -> EventArray:
        """Consecutive event arrays of one sensor joined in time order (a copy; the chunk itself when
        there is one). Each chunk is valid, so only the joins are checked."""
        if not chunks:
            raise InputError("EventArray.concatenate needs at least one event array")
        if len(chunks) == 1:
            return chunks[0]
        wh = chunks[0].sensor_wh
        if any(c.sensor_wh != wh for c in chunks):
            raise InputError(f"cannot join events of different sensors: {[c.sensor_wh for c in chunks]}")
        full = [c for c in chunks if len(c)]
        for a, b in itertools.pairwise(full):
            if b.t_us[0] < a.t_us[-1]:
                raise InputError(
                    f"event arrays to join overlap in time: one ends at {a.t_us[-1]} µs, the next starts "
                    f"at {b.t_us[0]} µs; join them in time order"
                )
        return cls._valid(
            *(np.concatenate([getattr(c, name) for c in chunks]) for name in ("t_us", "x", "y", "p")), wh
        )

    @classmethod
    def from_raw(cls, t_us, x, y, p, sensor_wh: tuple[int, int]) -> EventArray:
        """Build from file arrays whose polarity is 0/1 (or bool) instead of -1/+1."""
        p = np.asarray(p)
        return cls(t_us, x, y, np.where(p > 0, 1, -1).astype(np.int8), sensor_wh)

    @classmethod
    def empty(cls, sensor_wh: tuple[int, int]) -> EventArray:
        return cls(
            np.empty(0, np.int64),
            np.empty(0, np.uint16),
            np.empty(0, np.uint16),
            np.empty(0, np.int8),
            sensor_wh,
        )

    def __len__(self) -> int:
        return len(self.t_us)

    @property
    def start_us(self) -> int:
        """Timestamp of the first event; raises on an empty array."""
        if not len(self):
            raise InputError("an empty event array has no time range")
        return int(self.t_us[0])

    @property
    def end_us(self) -> int:
        """Timestamp of the last event (inclusive)."""
        if not len(self):
            raise InputError("an empty event array has no time range")
        return int(self.t_us[-1])

    def slice_count(self, start: int, stop: int) -> EventArray:
        """Events with index in [start, stop) (a view)."""
        sl = slice(start, stop)
        return EventArray._valid(self.t_us[sl], self.x[sl], self.y[sl], self.p[sl], self.sensor_wh)

    def slice_time(self, t0_us: int, t1_us: int) -> EventArray:
        """Events with t0_us <= t_us < t1_us (a view)."""
        if t1_us < t0_us:
            raise InputError(f"time slice end {t1_us} µs lies before its start {t0_us} µs")
        i0, i1 = np.searchsorted(self.t_us, [t0_us, t1_us], side="left")
        return self.slice_count(int(i0), int(i1))

    def last_n(self, n: int, end_us: int | None = None) -> EventArray:
        """The ``n`` latest events with t_us < end_us (all events when end_us is None)."""
        stop = len(self) if end_us is None else int(np.searchsorted(self.t_us, end_us, side="left"))
        return self.slice_count(max(0, stop - n), stop)
