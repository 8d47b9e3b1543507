"""DSEC ``events/{left,right}/events.h5``: reading time windows and writing files in the same layout.

Layout (the DSEC release): ``/events/x``, ``/events/y`` (N,) uint16 raw (distorted) pixels,
``/events/p`` (N,) uint8 {0, 1}, ``/events/t`` (N,) unsigned µs relative to ``/t_offset`` (int64
scalar µs), and ``/ms_to_idx`` (M,) with ``t[ms_to_idx[ms]] >= ms * 1000 > t[ms_to_idx[ms] - 1]``,
i.e. the index of the first event at or after each millisecond. Absolute time on the DSEC clock
(shared with images, disparity and poses) is ``t + t_offset``. The datasets are Blosc/ZSTD
compressed (HDF5 filter 32001), which h5py reads only after ``import hdf5plugin``.
"""

from __future__ import annotations

import operator
import os
import re
from contextlib import ExitStack
from pathlib import Path

import h5py
import numpy as np

from core.atomic import atomic_output
from core.errors import InputError
from events.event_array import EventArray

try:  # registers the Blosc filter with HDF5 as a side effect
    import hdf5plugin
except ImportError:  # pragma: no cover - a declared dependency; reading then fails with a hint
    hdf5plugin = None

_BLOSC_FILTER_ID = 32001
_LAYOUT = (
    "<seq>/events/left/events.h5 (and <seq>/events/right/events.h5), as unzipped from "
    "<seq>_events_left.zip / <seq>_events_right.zip"
)
_EVENT_DATASETS = ("events/x", "events/y", "events/p", "events/t")
_EVENT_DTYPES = (np.uint16, np.uint16, np.uint8, np.uint32)
_REQUIRED = (*_EVENT_DATASETS, "ms_to_idx", "t_offset")
_MAX_T_REL = np.iinfo(np.uint32).max
_DEFAULT_CHUNK = 1 << 16


# What HDF5 says when a dataset's filter is not registered: it then searches its plugin folder,
# e.g. "can't open directory (/usr/local/lib/plugin)" (HDF5 2.0), "can't open directory:
# /usr/local/hdf5/lib/plugin" (1.10-1.14), or "required filter 'blosc' is not registered"
_MISSING_FILTER = re.compile(r"plugin|required filter|not registered|can't open directory", re.IGNORECASE)


def _decode_error(path: Path, name: str, exc: Exception) -> InputError:
    """Explain a failed dataset read: a missing Blosc plugin, or a damaged file."""
    if not h5py.h5z.filter_avail(_BLOSC_FILTER_ID) or _MISSING_FILTER.search(str(exc)):
        return InputError(
            f"{path}: cannot decompress '{name}' ({exc}). DSEC events are Blosc/ZSTD compressed (HDF5 "
            "filter 32001), which h5py reads only with the hdf5plugin package: run `pip install "
            "hdf5plugin` and `import hdf5plugin` before reading with h5py."
        )
    return InputError(
        f"{path}: reading '{name}' failed ({exc}); the file is truncated or corrupt. Download or "
        "extract it again."
    )


class DsecEventFile:
    """An open DSEC ``events.h5`` that reads absolute-time windows without loading the whole file.

    Use as a context manager (``with DsecEventFile(path) as f: ev = f.read(t0_us, t1_us)``) or call
    :meth:`close`.

    Args:
        path: the ``events.h5`` file.
        sensor_wh: (W, H) of the sensor, not stored in the file; DSEC's Prophesee Gen3.1 is 640x480.

    Raises:
        InputError: the file is missing, not HDF5, truncated or corrupt, lacks a dataset of the
            layout, or cannot be decompressed (hdf5plugin missing).
    """

    def __init__(self, path: str | os.PathLike, sensor_wh: tuple[int, int] = (640, 480)) -> None:
        self.path = Path(path)
        self._sensor_wh = (int(sensor_wh[0]), int(sensor_wh[1]))
        if min(self._sensor_wh) <= 0:
            raise InputError(f"sensor_wh must be two positive integers (W, H), got {sensor_wh}")
        self._file = self._open(self.path)
        try:
            self._load_header()
        except BaseException:
            self._file.close()
            raise

    @staticmethod
    def _open(path: Path) -> h5py.File:
        if not path.is_file():
            what = "is a folder" if path.is_dir() else "not found"
            raise InputError(f"DSEC events file {what}: {path}. Expected the layout {_LAYOUT}.")
        try:
            return h5py.File(path, "r")
        except OSError as exc:
            raise InputError(
                f"Cannot open {path} as HDF5 ({exc}); the file is truncated, corrupt or not an events.h5. "
                "Download or extract it again."
            ) from exc

    def _load_header(self) -> None:
        f = self._file
        missing = [name for name in _REQUIRED if not isinstance(f.get(name), h5py.Dataset)]
        if missing:
            raise InputError(
                f"{self.path} lacks the dataset(s) {missing} of the DSEC layout (/events/{{x,y,p,t}}, "
                f"/ms_to_idx, /t_offset); it has {sorted(f.keys())}. Is it a DSEC events.h5?"
            )
        self._x, self._y, self._p, self._t = (f[name] for name in _EVENT_DATASETS)
        self._ms_to_idx = f["ms_to_idx"]
        lengths = {name: f[name].shape for name in _EVENT_DATASETS}
        if len(set(lengths.values())) != 1 or len(self._t.shape) != 1 or len(self._ms_to_idx.shape) != 1:
            raise InputError(f"{self.path}: the event datasets must be 1-D of one length, got {lengths}.")
        for name in ("events/t", "ms_to_idx", "t_offset"):
            if not np.issubdtype(f[name].dtype, np.integer):
                raise InputError(f"{self.path}: '{name}' must hold integers, got dtype {f[name].dtype}.")
        if f["t_offset"].shape not in ((), (1,)):
            raise InputError(f"{self.path}: 't_offset' must be a scalar, got shape {f['t_offset'].shape}.")
        self._t_offset = int(self._read("t_offset", f["t_offset"], ()).reshape(-1)[0])
        self._n = int(self._t.shape[0])
        if self._n:
            self._t_first = int(self._read("events/t", self._t, 0))
            self._t_last = int(self._read("events/t", self._t, self._n - 1))

    def _read(self, name: str, dset: h5py.Dataset, index) -> np.ndarray:
        if not self._file.id.valid:
            raise InputError(f"{self.path} has been closed; read inside its `with` block.")
        try:
            return np.asarray(dset[index])
        except OSError as exc:
            raise _decode_error(self.path, name, exc) from exc

    # -- context manager ------------------------------------------------------------------------

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> DsecEventFile:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"DsecEventFile({str(self.path)!r}, {self._n} events)"

    # -- properties -----------------------------------------------------------------------------

    @property
    def t_offset_us(self) -> int:
        """``/t_offset`` [µs]: add it to the stored ``t`` for the DSEC clock."""
        return self._t_offset

    @property
    def num_events(self) -> int:
        return self._n

    @property
    def sensor_wh(self) -> tuple[int, int]:
        return self._sensor_wh

    @property
    def time_range_us(self) -> tuple[int, int]:
        """Absolute times [µs] of the first and the last event (both inclusive).

        Raises:
            InputError: the file has no events.
        """
        if not self._n:
            raise InputError(f"{self.path} holds no events, so it has no time range.")
        return self._t_first + self._t_offset, self._t_last + self._t_offset

    # -- reading --------------------------------------------------------------------------------

    def _ms_index(self, ms: int) -> int:
        return int(self._read("ms_to_idx", self._ms_to_idx, ms))

    def _bracket(self, rel0: int, rel1: int) -> tuple[int, int]:
        """Index range [lo, hi) that contains every event with rel0 <= t < rel1 (relative µs).

        ``ms_to_idx[floor(rel0 / 1000)]`` is the first event at or after a time <= rel0, and
        ``ms_to_idx[ceil(rel1 / 1000)]`` the first at or after a time >= rel1. Beyond the table's
        end the bounds are clamped to its last entry and to N, which stay valid bounds.
        """
        n_ms = int(self._ms_to_idx.shape[0])
        ms0, ms1 = rel0 // 1000, -(-rel1 // 1000)
        lo = self._ms_index(min(ms0, n_ms - 1)) if ms0 > 0 and n_ms else 0
        hi = self._ms_index(ms1) if ms1 < n_ms else self._n
        if not 0 <= lo <= hi <= self._n:
            raise InputError(
                f"{self.path}: '/ms_to_idx' gives the index range [{lo}, {hi}) for N = {self._n} events; "
                "the table is corrupt. Rewrite it (ms_to_idx[ms] = first index with t >= ms*1000)."
            )
        return lo, hi

    def read(self, t0_us: int, t1_us: int) -> EventArray:
        """Events with ``t0_us <= t < t1_us`` (absolute µs on the DSEC clock).

        Only the slices of the window are read and decompressed: ``/ms_to_idx`` brackets the window
        to whole milliseconds, and a binary search on that chunk of ``t`` refines it. The result
        takes 13 bytes per event (its ``t_us`` is a view of the bracket, at most ~2 ms of events
        longer); the read allocates about 1.8x that in all (EventArray's sort check included), and
        HDF5 adds its chunk cache (1 MiB per dataset). benchmarks/bench_dsec_slice.py measures it.

        Returns:
            EventArray with absolute int64 ``t_us``, uint16 ``x``/``y``, polarity ±1; empty when
            the window holds no events (also outside the recording).
        """
        try:
            t0_us, t1_us = operator.index(t0_us), operator.index(t1_us)
        except TypeError as exc:
            raise InputError(
                f"read({t0_us!r}, {t1_us!r}): window bounds must be integer µs; convert seconds with "
                "round(t_s * 1e6)."
            ) from exc
        if t1_us < t0_us:
            raise InputError(f"read({t0_us}, {t1_us}): the window end lies before its start; swap them.")
        rel0, rel1 = t0_us - self._t_offset, t1_us - self._t_offset
        if not self._n or rel0 == rel1 or rel1 <= self._t_first or rel0 > self._t_last:
            return EventArray.empty(self._sensor_wh)
        lo, hi = self._bracket(rel0, rel1)
        # HDF5 converts uint32 -> int64 while reading (no uint32 copy); absolute times in place
        t = self._read("events/t", self._t.astype(np.int64), slice(lo, hi))
        t += self._t_offset
        i0, i1 = (lo + int(i) for i in np.searchsorted(t, [t0_us, t1_us], side="left"))
        window = slice(i0, i1)
        p = self._read("events/p", self._p, window)
        if p.size and (p.max() > 1 or p.min() < 0):
            bad = int(p.max()) if p.max() > 1 else int(p.min())
            raise InputError(f"{self.path}: '/events/p' holds {bad}; DSEC polarities are 0 or 1.")
        polarity = p.view(np.int8) if p.dtype.itemsize == 1 else p.astype(np.int8)
        polarity *= 2
        polarity -= 1  # 0/1 -> -1/+1 in place, one byte per event
        try:
            # t is a view of the bracket, at most ~2 ms of events longer than the window
            return EventArray(
                t[i0 - lo : i1 - lo],
                self._read("events/x", self._x, window),
                self._read("events/y", self._y, window),
                polarity,
                self._sensor_wh,
            )
        except InputError as exc:
            raise InputError(f"{self.path}: {exc} (sensor_wh = {self._sensor_wh})") from exc


def _blosc_zstd(clevel: int) -> dict:
    if hdf5plugin is None:  # pragma: no cover - a declared dependency
        raise InputError("Writing DSEC events.h5 needs the Blosc filter: run `pip install hdf5plugin`.")
    return dict(hdf5plugin.Blosc(cname="zstd", clevel=clevel, shuffle=hdf5plugin.Blosc.SHUFFLE))


def _create(
    f: h5py.File, name: str, data: np.ndarray, chunk: int, compression: dict, resizable: bool = False
) -> h5py.Dataset:
    """A chunked, compressed 1-D dataset; ``resizable`` (or empty ``data``) makes it growable."""
    n = len(data)
    grow = resizable or n == 0
    return f.create_dataset(
        name,
        data=data,
        chunks=(chunk if grow else min(chunk, n),),
        maxshape=(None,) if grow else (n,),
        **compression,
    )


def ms_to_idx_table(t_rel_us: np.ndarray) -> np.ndarray:
    """``ms_to_idx`` (floor(t_last / 1000) + 1,) uint64 of sorted relative times (N,) [µs]: the
    first index with ``t >= ms * 1000`` for every millisecond up to the last event's."""
    if not len(t_rel_us):
        return np.zeros(0, np.uint64)
    ms = np.arange(int(t_rel_us[-1]) // 1000 + 1, dtype=np.int64) * 1000
    return np.searchsorted(t_rel_us, ms, side="left").astype(np.uint64)


class _Abort(Exception):
    """Thrown into the atomic-output context to discard the temporary file."""


class DsecEventWriter:
    """Write a DSEC ``events.h5`` block by block, in memory bounded by the block size, atomically.

    ``with DsecEventWriter(path, t_offset_us) as w: w.append(block)`` for consecutive time-sorted
    :class:`EventArray` blocks. The datasets grow as blocks arrive; ``/ms_to_idx`` is built
    incrementally (a few bytes per millisecond of recording) and written, with ``/t_offset``, at
    :meth:`close`. Whole HDF5 chunks are compressed as soon as they fill, so the file is
    byte-for-byte the same however the events are split into blocks, and the same as
    :func:`write_dsec_events` of all events at once.

    The events go to a temporary file next to ``path`` that replaces ``path`` only on a successful
    :meth:`close` (the end of a ``with`` block without an exception); :meth:`abort`, or an exception
    inside the ``with`` block, removes it and leaves ``path`` untouched (a writer that is never
    closed leaves its ``.events.tmp-*.h5`` behind: use the ``with`` form).

    Args:
        path: output file; its folder must exist.
        t_offset_us: stored as ``/t_offset`` [µs]; every ``t_us - t_offset_us`` must fit uint32
            (0 .. ~71.6 min).
        clevel: Blosc ZSTD level (1-9).
        chunk_events: HDF5 chunk length (events) of ``/events/*``.

    Raises:
        InputError: ``t_offset_us`` is not an integer, ``chunk_events`` < 1, or the folder is missing.
    """

    _SLICE_EVENTS = 1 << 20  # converted and compressed per step, bounding the temporaries

    def __init__(
        self,
        path: str | os.PathLike,
        t_offset_us: int,
        clevel: int = 5,
        chunk_events: int = _DEFAULT_CHUNK,
    ) -> None:
        self.path = Path(path)
        try:
            self._t_offset = operator.index(t_offset_us)
        except TypeError as exc:
            raise InputError(f"t_offset_us must be an integer number of µs, got {t_offset_us!r}") from exc
        self._chunk = operator.index(chunk_events)
        if self._chunk < 1:
            raise InputError(f"chunk_events must be >= 1, got {chunk_events}")
        self._compression = _blosc_zstd(clevel)
        self._n = 0  # events appended
        self._last_rel = 0  # relative time [µs] of the last appended event
        self._ms_parts: list[np.ndarray] = []  # ms_to_idx entries, in order
        self._n_ms = 0  # ms_to_idx entries so far: floor(last_rel / 1000) + 1 once events exist
        # Per dataset, the < chunk_events events not yet written
        self._pending = {
            name: np.empty(0, dtype) for name, dtype in zip(_EVENT_DATASETS, _EVENT_DTYPES, strict=True)
        }
        self._stack = ExitStack()
        tmp = self._stack.enter_context(atomic_output(self.path))
        try:
            self._file = self._stack.enter_context(h5py.File(tmp, "w"))
            self._dsets = {
                name: _create(self._file, name, empty, self._chunk, self._compression, resizable=True)
                for name, empty in self._pending.items()
            }
        except BaseException:
            self._discard()
            raise
        self._open = True

    @property
    def num_events(self) -> int:
        """Events appended so far."""
        return self._n

    def __enter__(self) -> DsecEventWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def __repr__(self) -> str:
        state = "open" if self._open else "closed"
        return f"DsecEventWriter({str(self.path)!r}, {self._n} events, {state})"

    def append(self, events: EventArray) -> None:
        """Append ``events`` (absolute ``t_us`` [µs]); their first time must not precede the last one
        appended. An empty block is a no-op.

        Raises:
            InputError: the writer is closed, ``events`` is not an EventArray, a time lies before the
                previous block's last event, or ``t_us - t_offset_us`` leaves uint32. The file is then
                still open; the caller's ``with`` block decides whether to keep what was written.
        """
        if not self._open:
            raise InputError(f"DsecEventWriter for {self.path} is closed; append inside its `with` block.")
        if not isinstance(events, EventArray):
            raise InputError(f"append() takes an EventArray, got {type(events).__name__}.")
        if not len(events):
            return
        t_us, offset = events.t_us, np.int64(self._t_offset)
        first, last = int(t_us[0]) - self._t_offset, int(t_us[-1]) - self._t_offset
        if first < 0 or last > _MAX_T_REL:
            raise InputError(
                f"Cannot write {self.path}: event times relative to t_offset_us = {self._t_offset} span "
                f"[{first}, {last}] µs, outside uint32 [0, {_MAX_T_REL}]. Choose t_offset_us <= the first "
                "event's time and split recordings longer than 71 minutes."
            )
        if self._n and first < self._last_rel:
            raise InputError(
                f"Cannot write {self.path}: the block starts at {first + self._t_offset} µs, before the "
                f"previous block's last event at {self._last_rel + self._t_offset} µs; append blocks in "
                "time order."
            )
        # ms_to_idx[ms] for the milliseconds first reached by this block: n_ms * 1000 > the previous
        # block's last time, so the first event at or after ms * 1000 lies in this block
        ms_us = np.arange(self._n_ms, last // 1000 + 1, dtype=np.int64) * 1000 + offset
        self._ms_parts.append((self._n + np.searchsorted(t_us, ms_us, side="left")).astype(np.uint64))
        self._n_ms = last // 1000 + 1
        for i in range(0, len(t_us), self._SLICE_EVENTS):
            sl = slice(i, i + self._SLICE_EVENTS)
            self._push(
                {
                    "events/x": events.x[sl],
                    "events/y": events.y[sl],
                    "events/p": (events.p[sl] > 0).astype(np.uint8),
                    "events/t": (t_us[sl] - offset).astype(np.uint32),
                }
            )
        self._n += len(t_us)
        self._last_rel = last

    def _push(self, columns: dict[str, np.ndarray]) -> None:
        """Write the whole chunks of pending + ``columns``; keep the rest (< one chunk) pending."""
        for name, data in columns.items():
            buf = np.concatenate([self._pending[name], data]) if len(self._pending[name]) else data
            whole = len(buf) // self._chunk * self._chunk
            if whole:
                self._write(name, buf[:whole])
            self._pending[name] = buf[whole:].copy()

    def _write(self, name: str, data: np.ndarray) -> None:
        dset = self._dsets[name]
        n0 = dset.shape[0]
        dset.resize((n0 + len(data),))
        dset[n0:] = data

    def close(self) -> None:
        """Write the last partial chunk, ``/ms_to_idx`` and ``/t_offset``, then move the file to ``path``.

        Closing twice is a no-op.
        """
        if not self._open:
            return
        try:
            for name, data in self._pending.items():
                if len(data):
                    self._write(name, data)
            ms_to_idx = np.concatenate(self._ms_parts) if self._ms_parts else np.zeros(0, np.uint64)
            _create(self._file, "ms_to_idx", ms_to_idx, self._chunk, self._compression)
            self._file.create_dataset("t_offset", data=np.int64(self._t_offset))
        except BaseException:
            self._discard()
            raise
        self._open = False
        self._stack.close()  # closes the HDF5 file, then renames it onto path

    def abort(self) -> None:
        """Discard the temporary file; ``path`` keeps what it held before. A no-op once closed."""
        if self._open:
            self._discard()

    def _discard(self) -> None:
        self._open = False
        self._stack.__exit__(_Abort, _Abort(), None)


def write_dsec_events(
    path: str | os.PathLike,
    events: EventArray,
    t_offset_us: int,
    clevel: int = 5,
    chunk_events: int = _DEFAULT_CHUNK,
) -> None:
    """Write ``events`` as a DSEC ``events.h5`` (layout in the module docstring), atomically.

    The same file as one :meth:`DsecEventWriter.append` of all events, which converts and compresses
    them in steps of 2^20 events: the temporary memory on top of ``events`` is a few tens of MiB
    whatever N. Use :class:`DsecEventWriter` for recordings that do not fit in memory at once.

    Args:
        path: output file; written to a temporary file first and renamed, so a failure never
            leaves a partial file behind.
        events: events with absolute ``t_us`` [µs].
        t_offset_us: stored as ``/t_offset``; ``t_us - t_offset_us`` must fit uint32 (0 .. ~71.6 min).
            ``events.start_us`` (or a little earlier) is a natural choice.
        clevel: Blosc ZSTD level (1-9).
        chunk_events: HDF5 chunk length (events).

    Raises:
        InputError: a relative time does not fit uint32, or the folder does not exist.
    """
    with DsecEventWriter(path, t_offset_us, clevel=clevel, chunk_events=chunk_events) as writer:
        writer.append(events)
